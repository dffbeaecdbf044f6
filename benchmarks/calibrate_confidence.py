"""Fit the second pass's confidence model (:mod:`pm3opt.detect.confidence`) (slow once).

On the tuning scenes only (those of ``tune_detection.py``: the project's simulator, seed 7,
arc numbers 50-53, rendered once into ``--cache``; none of them is used by the reported
studies, which use seeds 0 and 1 and arcs from 0): the default first pass (or ``--first
placement``, :func:`~pm3opt.detect.pipeline.placement_detector`), the second pass
with the default :class:`~pm3opt.detect.tracking.ReidentifySettings` (or ``--second-set``
changes), and the logistic model of "within 1 px in u and v" fitted by maximum
likelihood on all features (or the first ``--features``; ``--with-check`` adds the
leave-out check's ``z_frame`` and ``z_end``, :func:`~pm3opt.detect.tracking.leave_out_check`).
Prints the coefficients (to be copied into ``COEFFICIENTS``), the calibration table
(confidence bin against the fraction within 1 px) on the tuning scenes, and how many ends
the final reconstruction's cap (``FINAL_Z_CAP`` on ``z_final``) flags besides. With
``--leave-arc-out``, also the flag figures of the second pass's own confidence, of the
re-fitted coefficients in sample, and of each arc scored by the coefficients fitted on the
other three (out of sample).

Run: ``nice -n 10 python benchmarks/calibrate_confidence.py --cache tuning-cache [--with-check --leave-arc-out]
[--first placement]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from hard_detection_study import settings_from, within
from tune_detection import FIRST_PASSES, first_pass, second_pass_arcs, tuning_arcs

from pm3opt.detect.confidence import (
    FEATURES,
    FINAL_Z_CAP,
    FLAG_THRESHOLD,
    calibrated_confidence,
    cap_above,
    cap_by_final,
    fit_logistic,
)
from pm3opt.detect.tracking import ReidentifySettings


def flag_figures(p: np.ndarray, ok: np.ndarray, gross: np.ndarray) -> str:
    """Unflagged ends beyond 3 px, kept at the flag threshold and their share within 1 px, the
    threshold keeping 98 % and the share within 1 px of those kept."""
    kept = p >= FLAG_THRESHOLD
    t98 = float(np.quantile(p, 0.02))
    return (f"beyond 3 px unflagged {int(np.sum(gross & kept))} of {int(gross.sum())}; at {FLAG_THRESHOLD:g} kept "
            f"{100 * kept.mean():.1f} %, within 1 px {100 * ok[kept].mean():.1f} %; threshold keeping 98 % "
            f"{t98:.3f}, within 1 px of those kept {100 * ok[p >= t98].mean():.1f} %")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="folder for the rendered tuning images")
    parser.add_argument("--arcs", type=int, default=4)
    parser.add_argument("--features", type=int, default=len(FEATURES), help="fit the first N features only")
    parser.add_argument("--with-check", action="store_true", help="add the leave-out check's z_frame and z_end")
    parser.add_argument("--leave-arc-out", action="store_true", help="also score each arc by a fit to the others")
    parser.add_argument("--second-set", action="append", default=[], metavar="NAME=VALUE",
                        help="a ReidentifySettings field of the second pass")  # fmt: skip
    parser.add_argument("--first", choices=tuple(FIRST_PASSES), default="default",
                        help="the first pass the second starts from ('placement': placement_detector(), "
                        "cached as tuning_first_placement_NNN.npz)")  # fmt: skip
    args = parser.parse_args()
    settings = ReidentifySettings(**settings_from(args.second_set, ReidentifySettings, parser))  # type: ignore[arg-type]
    done = second_pass_arcs(first_pass(args.cache, tuning_arcs(args.cache, args.arcs), args.first), settings)
    base = np.concatenate([a["features"].reshape(-1, len(FEATURES)) for a in done])
    f = base[:, : args.features]
    names = list(FEATURES[: args.features])
    if args.with_check:
        extra = [np.concatenate([np.nan_to_num(a[k], nan=10.0).ravel() for a in done]) for k in ("z_frame", "z_end")]
        f = np.column_stack([f, *extra])
        names += ["z_frame", "z_end"]
    err = [np.nan_to_num(a["second"] - a["truth"], nan=99.0) for a in done]
    ok = np.concatenate([within(e, 1.0).ravel() for e in err])
    gross = np.concatenate([(np.abs(e).max(axis=-1) > 3.0).ravel() for e in err])
    coef = fit_logistic(f, ok)
    print("COEFFICIENTS = np.array([" + ", ".join(f"{c:.4f}" for c in coef) + "])  # intercept, " + ", ".join(names))
    p = calibrated_confidence(f, coef)
    for lo in np.arange(0.0, 1.0, 0.1):
        m = (p >= lo) & (p < lo + 0.1 + (1e-9 if lo >= 0.9 else 0.0))
        share = ok[m].mean() if m.any() else np.nan
        print(f"confidence {lo:.1f}-{lo + 0.1:.1f}: {m.sum():5d} ends, within 1 px {share:.3f}")
    z_final = base[:, FEATURES.index("z_final")]
    found = np.concatenate([np.all(np.isfinite(a["second"]), axis=-1).ravel() for a in done])
    far = found & (z_final > FINAL_Z_CAP) & (p >= FLAG_THRESHOLD)
    print(f"z_final above {FINAL_Z_CAP:g} (flagged by the cap) of ends otherwise kept at {FLAG_THRESHOLD:g}: "
          f"{far.sum()}, of them within 1 px {ok[far].sum()}")  # fmt: skip
    t98 = float(np.quantile(p, 0.02))
    print(f"threshold keeping 98 %: {t98:.3f}, within 1 px of those kept {100 * ok[p >= t98].mean():.1f} %")
    if args.leave_arc_out:
        arc = np.concatenate([np.full(a["second"].shape[:2], i).ravel() for i, a in enumerate(done)])
        held = np.empty_like(p)
        for i in range(len(done)):
            held[arc == i] = calibrated_confidence(f[arc == i], fit_logistic(f[arc != i], ok[arc != i]))
        own = np.nan_to_num(np.concatenate([a["conf2"].ravel() for a in done]), nan=0.0)
        z_end = np.concatenate([a["z_end"].ravel() for a in done])

        def capped(c: np.ndarray) -> np.ndarray:  # the second pass's caps, as on its own confidence
            c = cap_by_final(c.reshape(-1, 1), base.reshape(-1, 1, len(FEATURES))).ravel()
            return np.where(found, cap_above(c, z_end, settings.end_z_cap), 0.0)

        print("the second pass's confidence:", flag_figures(own, ok, gross))
        print("re-fitted, in sample, the same caps:", flag_figures(capped(p), ok, gross))
        print("re-fitted, each arc from the other three, the same caps:", flag_figures(capped(held), ok, gross))


if __name__ == "__main__":
    main()
