"""Fit the second pass's confidence model (:mod:`pm3opt.detect.confidence`) (slow once).

On the tuning scenes only (those of ``tune_detection.py``: the project's simulator, seed 7,
arc numbers 50-53, rendered once into ``--cache``; none of them is used by the reported
studies, which use seeds 0 and 1 and arcs from 0): the default first pass, the second pass
with the default :class:`~pm3opt.detect.tracking.ReidentifySettings` (or ``--second-set``
changes), and the logistic model of "within 1 px in u and v" fitted by maximum
likelihood on all features (or the first ``--features``). Prints the coefficients (to be
copied into ``COEFFICIENTS``), the calibration table (confidence bin against the
fraction within 1 px) on the tuning scenes, and how many ends the final reconstruction's
cap (``FINAL_Z_CAP`` on ``z_final``) flags besides.

Run: ``nice -n 10 python benchmarks/calibrate_confidence.py --cache tuning-cache``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from hard_detection_study import settings_from, within
from tune_detection import first_pass, second_pass_arcs, tuning_arcs

from pm3opt.detect.confidence import FEATURES, FINAL_Z_CAP, FLAG_THRESHOLD, calibrated_confidence, fit_logistic
from pm3opt.detect.tracking import ReidentifySettings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="folder for the rendered tuning images")
    parser.add_argument("--arcs", type=int, default=4)
    parser.add_argument("--features", type=int, default=len(FEATURES), help="fit the first N features only")
    parser.add_argument("--second-set", action="append", default=[], metavar="NAME=VALUE",
                        help="a ReidentifySettings field of the second pass")  # fmt: skip
    args = parser.parse_args()
    settings = ReidentifySettings(**settings_from(args.second_set, ReidentifySettings, parser))  # type: ignore[arg-type]
    done = second_pass_arcs(first_pass(args.cache, tuning_arcs(args.cache, args.arcs)), settings)
    f = np.concatenate([a["features"].reshape(-1, len(FEATURES)) for a in done])[:, : args.features]
    ok = np.concatenate([within(np.nan_to_num(a["second"] - a["truth"], nan=99.0), 1.0).ravel() for a in done])
    coef = fit_logistic(f, ok)
    names = ", ".join(FEATURES[: args.features])
    print("COEFFICIENTS = np.array([" + ", ".join(f"{c:.4f}" for c in coef) + "])  # intercept, " + names)
    p = calibrated_confidence(f, coef)
    for lo in np.arange(0.0, 1.0, 0.1):
        m = (p >= lo) & (p < lo + 0.1 + (1e-9 if lo >= 0.9 else 0.0))
        share = ok[m].mean() if m.any() else np.nan
        print(f"confidence {lo:.1f}-{lo + 0.1:.1f}: {m.sum():5d} ends, within 1 px {share:.3f}")
    z_final = np.concatenate([a["features"].reshape(-1, len(FEATURES)) for a in done])[:, FEATURES.index("z_final")]
    found = np.concatenate([np.all(np.isfinite(a["second"]), axis=-1).ravel() for a in done])
    far = found & (z_final > FINAL_Z_CAP) & (p >= FLAG_THRESHOLD)
    print(f"z_final above {FINAL_Z_CAP:g} (flagged by the cap) of ends otherwise kept at {FLAG_THRESHOLD:g}: "
          f"{far.sum()}, of them within 1 px {ok[far].sum()}")  # fmt: skip
    t98 = float(np.quantile(p, 0.02))
    print(f"threshold keeping 98 %: {t98:.3f}, within 1 px of those kept {100 * ok[p >= t98].mean():.1f} %")


if __name__ == "__main__":
    main()
