"""Cramér-Rao bound of a marker end's image position, from each generator's image model.

For one marker at a time (markers apart, projected longer than 15 px, no bend), the
expected image ``lambda`` (detected quanta per pixel: blurred gold bar, anatomy, scatter;
:func:`~pm3opt.simulate.images.expected_projection`,
:func:`~pm3opt.simulate.independent.expected_independent`) is differentiated numerically
with respect to the parameters

    both ends' (col, row), the marker's strength (gold attenuation), and a local
    background ``lambda exp(c0 + c1 x + c2 y)``  (8 parameters),

over the pixels within 6 px of the marker. The Fisher information is ``D^T C^-1 D`` with
``C`` the generator's noise covariance there: Poisson (``lambda + (sigma_e / gain)^2``,
diagonal) for the project's simulator; for the independent generator quantum noise of
variance ``lambda / Swank`` with its correlated part, the gain pattern, column stripes
and electronic noise (``pm3opt.simulate.independent.NOISE_MODEL``). The bound of an end
is the (col, row) block of ``F^-1`` (the other parameters are unknown nuisances); its
implication for "within 1 px in u and v" is the probability of the bivariate normal with
that covariance inside the square ``|du|, |dv| <= 1`` px (an unbiased, efficient
estimator). Both doses scale ``lambda`` exactly (the demo's and a quarter of it), so one
set of derivatives serves both.

Run::

    nice -n 10 python benchmarks/endpoint_bound.py --configs 8 --noise-free 40 --out bound.json

``--noise-free N`` also runs the detector on N noise-free scenes per generator (markers
apart): its error there is what photon noise does not explain (anatomical clutter at the
marker's scale, which the bound's smooth background leaves out, and any mismatch between
the detector's end model and the renderer).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from pm3opt.geometry import Geometry
from pm3opt.simulate.images import Anatomy, ImageSettings, expected_projection, random_marker_pair
from pm3opt.simulate.independent import NOISE_MODEL, IndependentScene, expected_independent

DOSES = {"project": (40000.0, 10000.0), "independent": (700.0, 175.0)}


def _renderer(generator: str, geometry: Geometry, config: int):  # type: ignore[no-untyped-def]
    """``render(points_mm, phi, strength) -> lambda`` at the demo's dose for one scene."""
    if generator == "project":
        anatomy = Anatomy.near_markers(2000 + config)

        def render(points, phi, strength=1.0):  # type: ignore[no-untyped-def]
            settings = ImageSettings(i0_quanta=DOSES["project"][0], mu_gold_per_mm=6.0 * strength)
            return expected_projection(geometry, points, phi, anatomy=anatomy, settings=settings)

        return render
    scene = IndependentScene(seed=3000 + config, quanta=DOSES["independent"][0])

    def render(points, phi, strength=1.0):  # type: ignore[no-untyped-def]
        return expected_independent(geometry, points, phi, replace(scene, marker_radius_mm=0.14 * strength))

    return render


def _shift_directions(geometry: Geometry, point: np.ndarray, phi: float) -> np.ndarray:
    """3D displacements (mm, rows) that move the projected point by one pixel in col, row."""
    jac = np.empty((2, 3))
    for k in range(3):
        step = np.zeros(3)
        step[k] = 1e-3
        jac[:, k] = (geometry.project(point + step, phi) - geometry.project(point - step, phi)) / 2e-3
    return np.linalg.pinv(jac).T


def _patch(geometry: Geometry, ends_px: np.ndarray, reach: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    lo = np.floor(ends_px.min(axis=0) - reach).astype(int)
    hi = np.ceil(ends_px.max(axis=0) + reach).astype(int)
    rows, cols = np.mgrid[
        max(lo[1], 0) : min(hi[1], geometry.rows - 1) + 1, max(lo[0], 0) : min(hi[0], geometry.columns - 1) + 1
    ]
    d = ends_px[1] - ends_px[0]
    rel = np.stack([cols - ends_px[0, 0], rows - ends_px[0, 1]], axis=-1)
    t = np.clip(rel @ d / float(d @ d), 0, 1)
    dist = np.linalg.norm(rel - t[..., None] * d, axis=-1)
    keep = dist <= reach
    return rows[keep], cols[keep]


def _derivatives(
    render, geometry: Geometry, points: np.ndarray, phi: float, j: int, rows, cols
) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """lambda and its derivatives (n pixels, 8 parameters) for marker j."""
    h = 0.25  # px
    base = render(points, phi)
    lam = base[rows, cols]
    columns = []
    for e in (2 * j, 2 * j + 1):
        for direction in _shift_directions(geometry, points[e], phi):
            plus, minus = points.copy(), points.copy()
            plus[e] += h * direction
            minus[e] -= h * direction
            columns.append((render(plus, phi)[rows, cols] - render(minus, phi)[rows, cols]) / (2 * h))
    columns.append((render(points, phi, 1.05)[rows, cols] - render(points, phi, 0.95)[rows, cols]) / 0.1)
    x, y = cols - cols.mean(), rows - rows.mean()
    columns += [lam, lam * x / 10, lam * y / 10]
    return lam, np.column_stack(columns)


def _covariance(generator: str, lam: np.ndarray, rows, cols, quanta_scale: float, quanta: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Noise covariance of the pixels (quanta) at a dose (lambda already scaled)."""
    if generator == "project":
        s = ImageSettings()
        return np.diag(lam + (s.electronic_noise / s.gain) ** 2)
    m = NOISE_MODEL
    sd = np.sqrt(lam / m["swank"])
    d2 = (rows[:, None] - rows[None, :]) ** 2 + (cols[:, None] - cols[None, :]) ** 2
    sig = m["correlated_sigma_px"]
    blur_cov = np.exp(-d2 / (4 * sig**2)) / (4 * np.pi * sig**2)  # of white noise blurred by sig
    cov = np.outer(sd, sd) * (m["white"] ** 2 * np.eye(lam.size) + m["correlated"] ** 2 * blur_cov)
    cov += np.diag((m["gain_sd"] * lam) ** 2 + m["electronic_sd"] ** 2)
    cov += (m["stripe_sd"] * quanta) ** 2 * (cols[:, None] == cols[None, :])
    return cov


def within_square(cov: np.ndarray, rng: np.random.Generator, n: int = 200_000) -> float:
    """P(|x|, |y| <= 1) for a zero-mean bivariate normal of covariance ``cov``."""
    z = rng.multivariate_normal(np.zeros(2), cov, size=n)
    return float(np.mean(np.all(np.abs(z) <= 1.0, axis=1)))


def bound_config(generator: str, geometry: Geometry, config: int, rng: np.random.Generator) -> list[dict]:
    """Bounds of the four ends of one random marker pair at one random angle."""
    render = _renderer(generator, geometry, config)
    while True:
        points = random_marker_pair(rng)
        phi = float(rng.uniform(0, 360))
        px = geometry.project(points, phi)
        lengths = np.linalg.norm(px[[1, 3]] - px[[0, 2]], axis=1)
        d = np.linalg.norm(px[:2].mean(0) - px[2:].mean(0))
        if lengths.min() >= 15 and d > 0.5 * lengths.sum() + 12:
            break
    out = []
    for j in range(2):
        rows, cols = _patch(geometry, px[2 * j : 2 * j + 2])
        lam, deriv = _derivatives(render, geometry, points, phi, j, rows, cols)
        axis = (px[2 * j + 1] - px[2 * j]) / lengths[j]
        rot = np.array([axis, [-axis[1], axis[0]]])
        for dose, quanta in zip(("demo", "quarter"), DOSES[generator]):
            scale = quanta / DOSES[generator][0]
            cov = _covariance(generator, lam * scale, rows, cols, scale, DOSES["independent"][0] * scale)
            fisher = (deriv * scale).T @ np.linalg.solve(cov, deriv * scale)
            inv = np.linalg.inv(fisher)
            for e in range(2):
                c = inv[2 * e : 2 * e + 2, 2 * e : 2 * e + 2]
                along = rot @ c @ rot.T
                out.append({
                    "config": config, "marker": j, "end": e, "dose": dose, "phi_deg": phi,
                    "length_px": float(lengths[j]), "sd_col_px": float(np.sqrt(c[0, 0])),
                    "sd_row_px": float(np.sqrt(c[1, 1])), "sd_along_px": float(np.sqrt(along[0, 0])),
                    "sd_across_px": float(np.sqrt(along[1, 1])), "p_within_1px": within_square(c, rng),
                    "background_quanta": float(np.median(lam * scale)),
                })  # fmt: skip
    return out


def summarise(sel: list[dict]) -> dict:
    """Medians of the ends' standard deviations and the implied fraction within 1 px."""

    def col(name: str) -> np.ndarray:
        return np.array([r[name] for r in sel])

    out: dict = {"ends": len(sel)}
    for k in ("sd_along_px", "sd_across_px", "sd_col_px", "sd_row_px"):
        out[f"{k}_median"] = float(np.median(col(k)))
    out["sd_along_px_p90"] = float(np.percentile(col("sd_along_px"), 90))
    out["p_within_1px_mean_pct"] = 100 * float(np.mean(col("p_within_1px")))
    out["p_within_1px_min_pct"] = 100 * float(np.min(col("p_within_1px")))
    return out


def noise_free_errors(generator: str, geometry: Geometry, configs: int, seed: int) -> dict:
    """The detector's along/across errors on noise-free images (markers apart, projected
    longer than 12 px): the part of its error that is not photon noise (anatomical clutter
    at the marker's scale, and any mismatch between its end model and the renderer)."""
    from pm3opt.detect import identify_endpoints
    from pm3opt.simulate.images import render_projection
    from pm3opt.simulate.independent import render_independent

    rng = np.random.default_rng([seed, 99, len(generator)])
    errors = []
    for c in range(configs):
        points, phi = random_marker_pair(rng), float(rng.uniform(0, 360))
        px = geometry.project(points, phi)
        lengths = np.linalg.norm(px[[1, 3]] - px[[0, 2]], axis=1)
        if lengths.min() < 12 or np.linalg.norm(px[:2].mean(0) - px[2:].mean(0)) < 0.5 * lengths.sum() + 8:
            continue
        if generator == "project":
            image = render_projection(geometry, points, phi, anatomy=Anatomy.near_markers(5000 + c), noise=False)
        else:
            image = render_independent(geometry, points, phi, IndependentScene(seed=5000 + c), noise=False)
        found = identify_endpoints(image, geometry, points, phi).pixels
        for i in range(4):
            j = i // 2
            outward = (px[2 * j + 1] - px[2 * j]) / lengths[j] * (1 if i % 2 else -1)
            e = found[i] - px[i]
            errors.append((float(e @ outward), float(e @ np.array([-outward[1], outward[0]]))))
    err = np.array(errors)
    ok = np.all(np.isfinite(err), axis=1)
    good = ok & (np.abs(err[:, 0]) <= 3)
    return {
        "ends": len(err), "missing_or_beyond_3px": int(np.sum(~good)),
        "along_mean_px": float(err[good, 0].mean()), "along_sd_px": float(err[good, 0].std()),
        "across_sd_px": float(err[good, 1].std()),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", type=int, default=12, help="scenes (random pair and angle) per generator")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--out", type=Path, default=Path("endpoint_bound.json"))
    parser.add_argument("--noise-free", type=int, default=0, metavar="N",
                        help="also score the detector on N noise-free scenes per generator")  # fmt: skip
    args = parser.parse_args()
    geometry = Geometry()
    rows = []
    for generator in ("project", "independent"):
        rng = np.random.default_rng([args.seed, len(generator)])
        for config in range(args.configs):
            rows += [dict(r, generator=generator) for r in bound_config(generator, geometry, config, rng)]
    summary = {}
    for generator in ("project", "independent"):
        for dose in ("demo", "quarter"):
            sel = [r for r in rows if r["generator"] == generator and r["dose"] == dose]
            key = f"{generator}_{dose}"
            summary[key] = summarise(sel)
            s = summary[key]
            print(
                f"{key:22s} ends {s['ends']:3d} sd along {s['sd_along_px_median']:.3f} (p90 {s['sd_along_px_p90']:.3f})"
                f"  across {s['sd_across_px_median']:.3f}  P(within 1 px) mean {s['p_within_1px_mean_pct']:.2f}%"
                f"  min {s['p_within_1px_min_pct']:.2f}%"
            )
    if args.noise_free:
        for generator in ("project", "independent"):
            summary[f"{generator}_noise_free_detector"] = nf = noise_free_errors(
                generator, geometry, args.noise_free, args.seed
            )
            print(
                f"{generator}: detector on noise-free images, {nf['ends']} ends,"
                f" along mean {nf['along_mean_px']:+.3f} sd {nf['along_sd_px']:.3f},"
                f" across sd {nf['across_sd_px']:.3f}, missing or > 3 px {nf['missing_or_beyond_3px']}"
            )
    args.out.write_text(json.dumps({"summary": summary, "ends": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
