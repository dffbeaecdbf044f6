"""Evidence for future work: would a second-order (constant-velocity) pose prior reach Table 3?

Not a model of the package, and not used by any command: a measurement that says which
prior is worth building into the final problem. On Simulation II's TRM (tuning seeds 100
onwards only, never a reported case) each frame is fitted alone as a rigid body (temporal
weight 1e-6, rigid weight 1e4, the fast solver), and its 6-DoF pose with its Laplace
covariance (:func:`pm3opt.uncertainty.pose_covariances`, at the residual noise level) is
taken as a measurement. A Rauch-Tung-Striebel smoother then joins the frames under one of
two motion models, with the process noise per block (rotation, translation) chosen per arc
by maximum marginal likelihood on a grid (no truth used):

- ``rw``: a random walk of the pose (first order: the statistical model's walk);
- ``cv``: an integrated random walk (white acceleration: constant velocity between frames).

The rotations are smoothed as small angles about the patient axes (TRM stays below 20 deg).
Prints the mean absolute angle errors per axis (lr, ap, si; the paper's Table 3 reading)
beside the statistical model's on the same arcs.

Usage (from the repository root)::

    python benchmarks/prior_order_evidence.py [--noise 0.22 0.388 0.44 0.776] [--seeds 10]
"""

from __future__ import annotations

import argparse

import numpy as np

from pm3opt.metrics import angle_differences_deg
from pm3opt.pm3 import solve_pm3
from pm3opt.simulate import simulate
from pm3opt.so3 import angles_deg_from_matrix, matrix_from_angles_deg
from pm3opt.solvers import run
from pm3opt.statistical import fit_model, residual_noise_mm
from pm3opt.uncertainty import pose_covariances

FloatArray = np.ndarray
TABLE_3 = {0.22: (0.65, 0.49, 0.59), 0.388: (1.10, 1.20, 0.90), 0.44: (1.10, 1.10, 1.10), 0.776: (2.51, 1.90, 1.93)}


def rts_smoother(z: FloatArray, cov: FloatArray, order: int, q_rot: float, q_tr: float) -> tuple[FloatArray, float]:
    """Smoothed 6-vectors (N, 6) and the log marginal likelihood of ``z`` (N, 6) with covariances ``cov``."""
    q = np.diag(np.r_[np.full(3, q_rot), np.full(3, q_tr)])
    d = 6 * order
    f = np.eye(d)
    h = np.zeros((6, d))
    h[:, :6] = np.eye(6)
    if order == 1:
        qn = q
        x, p = z[0].copy(), 10 * cov[0]
    else:
        f[:6, 6:] = np.eye(6)
        qn = np.block([[q / 3, q / 2], [q / 2, q]])
        x = np.r_[z[0], np.zeros(6)]
        p = np.diag(np.r_[10 * np.diag(cov[0]), np.full(3, 1e-2), np.full(3, 10.0)])
    n = len(z)
    xf, pf, xp, pp = np.zeros((n, d)), np.zeros((n, d, d)), np.zeros((n, d)), np.zeros((n, d, d))
    loglik = 0.0
    for k in range(n):
        if k > 0:
            x, p = f @ x, f @ p @ f.T + qn
        xp[k], pp[k] = x, p
        s = h @ p @ h.T + cov[k]
        r = z[k] - h @ x
        s_inv = np.linalg.inv(s)
        gain = p @ h.T @ s_inv
        loglik -= 0.5 * (r @ s_inv @ r + np.linalg.slogdet(s)[1])
        x, p = x + gain @ r, p - gain @ h @ p
        xf[k], pf[k] = x, p
    xs = xf.copy()
    for k in range(n - 2, -1, -1):
        g = pf[k] @ f.T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + g @ (xs[k + 1] - xp[k + 1])
    return xs[:, :6], loglik


def smooth_by_likelihood(z: FloatArray, cov: FloatArray, order: int) -> FloatArray:
    """:func:`rts_smoother` at the grid point of (rotation, translation) process noise of largest likelihood."""
    grid = [(qr, qt) for qr in np.logspace(-8, -1, 15) for qt in np.logspace(-3, 2, 11)]
    liks = [rts_smoother(z, cov, order, qr, qt)[1] for qr, qt in grid]
    return rts_smoother(z, cov, order, *grid[int(np.argmax(liks))])[0]


def arc_errors(noise_mm: float, seed: int) -> dict[str, FloatArray]:
    """Mean absolute angle errors (lr, ap, si) deg of the statistical model and the two smoothers on one arc."""
    sim = simulate("TRM", noise_mm=noise_mm, seed=seed)
    out = {"statistical": fit_model(sim.problem, "statistical").result.rotations}
    rigid = sim.problem.with_options(temporal_weight=1e-6, rigid_weight=1e4)
    frames = run("fast", rigid, initial=solve_pm3(rigid))
    cov = pose_covariances(rigid, frames, residual_noise_mm(rigid, frames))
    z = np.concatenate([np.radians(angles_deg_from_matrix(frames.rotations)), frames.translations_mm], axis=1)
    for name, order in (("rw", 1), ("cv", 2)):
        out[name] = matrix_from_angles_deg(np.degrees(smooth_by_likelihood(z, cov, order)[:, :3]))
    return {k: np.mean(np.abs(angle_differences_deg(r, sim.truth_rotations)), axis=0) for k, r in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", type=float, nargs="+", default=[0.22, 0.388, 0.44, 0.776], help="2D noise, mm")
    parser.add_argument("--seeds", type=int, default=10, help="tuning seeds from 100 (default 10)")
    args = parser.parse_args()
    print("mean absolute angle error lr / ap / si deg, TRM, tuning seeds from 100")
    print(f"{'noise mm':>9} | {'statistical':>18} | {'rw smoother':>18} | {'cv smoother':>18} | {'paper Table 3':>18}")
    for noise in args.noise:
        errs = [arc_errors(noise, seed) for seed in range(100, 100 + args.seeds)]
        mean = {k: np.mean([e[k] for e in errs], axis=0) for k in errs[0]}
        cells = [" / ".join(f"{v:.2f}" for v in mean[k]) for k in ("statistical", "rw", "cv")]
        paper = " / ".join(f"{v:.2f}" for v in TABLE_3.get(noise, (np.nan,) * 3))
        print(f"{noise:>9g} | " + " | ".join(f"{c:>18}" for c in cells) + f" | {paper:>18}", flush=True)


if __name__ == "__main__":
    main()
