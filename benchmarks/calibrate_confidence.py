"""Fit the second pass's confidence model (:mod:`pm3opt.detect.confidence`) (slow).

Renders tuning scenes of the project's own simulator only (``--generator project`` of
``hard_detection_study.py``, seed 7 and arc numbers from 50: none of them is used by the
reported studies, which use seeds 0 and 1 and arcs from 0), runs the first and second
pass, and fits the logistic model of "within 1 px in u and v" by maximum likelihood.
Prints the coefficients (to be copied into ``COEFFICIENTS``) and the calibration table
(confidence bin against the fraction within 1 px) on the tuning scenes.

Run: ``nice -n 10 python benchmarks/calibrate_confidence.py [--arcs 4]``
"""

from __future__ import annotations

import argparse

import numpy as np
from hard_detection_study import arc_images

from pm3opt.detect import identify_endpoints
from pm3opt.detect.confidence import FEATURES, calibrated_confidence, end_features, fit_logistic
from pm3opt.detect.tracking import reidentify_arc
from pm3opt.geometry import Geometry
from pm3opt.simulate import simulate
from pm3opt.simulate.images import random_marker_pair


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arcs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    geometry = Geometry()
    rng = np.random.default_rng(args.seed)
    features, within = [], []
    for arc in range(args.arcs):
        ref = random_marker_pair(rng)
        trace = "lujan" if arc % 2 == 0 else "liver"
        start = float(rng.uniform(0, 360))
        sim = simulate("TRM", reference_mm=ref, n_frames=100, interval_s=0.6, gantry_start_deg=start, trace=trace)
        phi = sim.problem.kv_source_deg
        images = list(arc_images("project", geometry, sim, arc + 50, rng))
        first = [identify_endpoints(im, geometry, ref, phi[k]) for k, im in enumerate(images)]
        first_px, first_conf = np.stack([d.pixels for d in first]), np.stack([d.confidence for d in first])
        result = reidentify_arc([lambda im=im: im for im in images], geometry, ref, first_px, first_conf,
                                sim.problem.time_s, sim.problem.gantry_deg, phi)  # fmt: skip
        f = end_features(result.pixels, result.sd_px, result.predicted, first_px, first_conf, result.snr)
        features.append(f.reshape(-1, len(FEATURES)))
        err = np.abs(np.nan_to_num(result.pixels - sim.pixels_exact, nan=99.0))
        within.append(np.all(err <= 1.0, axis=-1).ravel())
        print(f"arc {arc + 1}/{args.arcs}: second pass within 1 px {100 * within[-1].mean():.1f}%", flush=True)
    f, ok = np.concatenate(features), np.concatenate(within)
    coef = fit_logistic(f, ok)
    print("COEFFICIENTS = np.array([" + ", ".join(f"{c:.4f}" for c in coef) + "])  # intercept, " + ", ".join(FEATURES))
    p = calibrated_confidence(f, coef)
    for lo in np.arange(0.0, 1.0, 0.1):
        m = (p >= lo) & (p < lo + 0.1 + (1e-9 if lo >= 0.9 else 0.0))
        share = ok[m].mean() if m.any() else np.nan
        print(f"confidence {lo:.1f}-{lo + 0.1:.1f}: {m.sum():5d} ends, within 1 px {share:.3f}")


if __name__ == "__main__":
    main()
