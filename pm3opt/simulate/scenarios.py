"""The paper's simulation scenarios by name, with ground truth.

Scenario names (docs: reproduce, "What is run"):

| name | motion |
| --- | --- |
| ``TM`` | translation only (breathing trace, range 3.5/7/8 mm lr/ap/si) |
| ``RM-lr`` | rotation only, oscillation of amplitude 14 deg about lr |
| ``RM-ap`` | ... about ap |
| ``RM-si`` | ... about si |
| ``RM-all`` | rotation about all three axes, amplitudes 12/10/20 deg |
| ``TRM-ap`` | translation and rotation about ap |
| ``TRM-si`` | translation and rotation about si |
| ``TRM`` | translation and rotation about all three (alias ``TRM-all``) |
| ``TM-0.3s`` | translation only, one projection every 0.3 s (Simulation III, range 1/6/8 mm) |

By default one projection every 3 s with the gantry turning 6 deg/s (18 deg between
projections), 40 projections; Simulation III keeps the 120 s arc with 400 projections.
2D noise is Gaussian on the detector, ``noise_mm`` standard deviation along u and v.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Geometry
from ..io import DETECTIONS_COLUMNS, write_csv, write_reference, write_trajectory
from ..problem import Problem
from .motion import PAPER_RANGE_MM, liver_trace_mm, lujan_breathing_mm, oscillation_angles_deg, rotations_from_angles

__all__ = [
    "PAPER_NOISE_MM",
    "PAPER_REFERENCE_MM",
    "SCENARIOS",
    "Scenario",
    "Simulation",
    "simulate",
    "simulate_problem",
]

FloatArray = NDArray[np.float64]

#: The paper's reference marker endpoints, mm (lr, ap, si).
PAPER_REFERENCE_MM = np.array([[-4.0, 0.0, 0.0], [6.0, 0.0, 0.0], [2.0, -2.0, -4.0], [-1.5, 6.0, 1.0]])
#: The paper's 2D noise levels (standard deviation, mm on the detector).
PAPER_NOISE_MM = (0.22, 0.388, 0.44, 0.776)


@dataclass(frozen=True)
class Scenario:
    """One motion scenario of the protocol."""

    name: str
    translation: bool
    rotation_amplitude_deg: tuple[float, float, float]
    interval_s: float = 3.0
    n_frames: int = 40
    range_mm: tuple[float, float, float] = PAPER_RANGE_MM
    description: str = ""


#: The paper's scenarios by name (see the module docstring).
SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        Scenario("TM", True, (0, 0, 0), description="translation only"),
        Scenario("RM-lr", False, (14, 0, 0), description="rotation about lr, amplitude 14 deg"),
        Scenario("RM-ap", False, (0, 14, 0), description="rotation about ap, amplitude 14 deg"),
        Scenario("RM-si", False, (0, 0, 14), description="rotation about si, amplitude 14 deg"),
        Scenario("RM-all", False, (12, 10, 20), description="rotation about lr/ap/si, 12/10/20 deg"),
        Scenario("TRM-ap", True, (0, 14, 0), description="translation + rotation about ap"),
        Scenario("TRM-si", True, (0, 0, 14), description="translation + rotation about si"),
        Scenario("TRM", True, (12, 10, 20), description="translation + rotation about all three axes"),
        Scenario(
            "TM-0.3s",
            True,
            (0, 0, 0),
            interval_s=0.3,
            n_frames=400,
            range_mm=(1.0, 6.0, 8.0),
            description="translation only, 0.3 s between projections (Simulation III)",
        ),
    ]
}
_ALIASES = {"TRM-all": "TRM"}


def scenario(name: str) -> Scenario:
    """Look up a scenario by name (case-insensitive)."""
    lookup = {k.lower(): v for k, v in SCENARIOS.items()}
    lookup.update({k.lower(): SCENARIOS[v] for k, v in _ALIASES.items()})
    try:
        return lookup[name.lower()]
    except KeyError:
        raise InputError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}") from None


@dataclass(frozen=True, eq=False)
class Simulation:
    """A simulated arc: geometry, reference, detections and the ground truth.

    Attributes
    ----------
    problem : Problem
        Built from the (noisy, possibly incomplete) pixel detections.
    truth_points_mm : ndarray, shape (N, n, 3)
    truth_rotations : ndarray, shape (N, 3, 3)
    truth_translations_mm : ndarray, shape (N, 3)
    pixels_exact : ndarray, shape (N, n, 2)
        Noise-free projections of the true points.
    """

    scenario: Scenario
    geometry: Geometry
    problem: Problem
    truth_points_mm: FloatArray
    truth_rotations: FloatArray
    truth_translations_mm: FloatArray
    pixels_exact: FloatArray
    settings: dict[str, Any] = field(default_factory=dict)

    def write(self, out_dir: str | Path) -> None:
        """Write ``geometry.toml``, ``reference.csv``, ``detections.csv``, ``truth.csv``."""
        from ..io import atomic_writer, write_json

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        p = self.problem
        with atomic_writer(out / "geometry.toml") as handle:
            handle.write(self.geometry.to_toml())
        write_reference(out / "reference.csv", p.reference_mm)
        assert p.pixels is not None
        rows = []
        for k in range(p.n_frames):
            found = False
            for i in range(p.n_points):
                if p.mask[k, i]:
                    found = True
                    rows.append((int(p.frame[k]), p.time_s[k], p.gantry_deg[k], i, *p.pixels[k, i]))
            if not found:  # keep the frame in the temporal chain: a row with empty pixels
                rows.append((int(p.frame[k]), p.time_s[k], p.gantry_deg[k], "", None, None))
        write_csv(out / "detections.csv", DETECTIONS_COLUMNS, rows)
        write_trajectory(out / "truth.csv", p.frame, p.time_s, p.gantry_deg, self.truth_points_mm)
        write_json(out / "simulation.json", {"scenario": self.scenario.name, **self.settings})


#: Largest 2D noise (mm on the detector) :func:`simulate` adds: beyond it the projections
#: leave the detector (about 400 mm wide) and the numbers overflow.
MAX_NOISE_MM = 50.0

#: Longest time between projections (s) :func:`simulate` accepts (an hour; a kV arc takes about a minute).
MAX_INTERVAL_S = 3600.0

#: Largest number of projections :func:`simulate` makes (a sanity limit, 10 times a long arc).
MAX_FRAMES = 100_000


def _check_settings(
    sc: Scenario, noise_mm: float, missing_fraction: float, trace: str, n_frames: int | None, interval_s: float | None
) -> tuple[int, float]:
    """Check :func:`simulate`'s settings; the number of frames and the interval (s) to use."""
    if not (np.isfinite(noise_mm) and 0 <= noise_mm <= MAX_NOISE_MM):
        raise InputError(f"noise_mm must be in [0, {MAX_NOISE_MM:g}] mm, got {noise_mm!r}")
    if not (np.isfinite(missing_fraction) and 0 <= missing_fraction < 1):
        raise InputError(f"missing_fraction must be in [0, 1), got {missing_fraction!r}")
    if trace not in ("lujan", "liver"):
        raise InputError(f"trace must be 'lujan' or 'liver', got {trace!r}")
    n = sc.n_frames if n_frames is None else int(n_frames)
    dt = sc.interval_s if interval_s is None else float(interval_s)
    if n < 2:
        raise InputError(f"n_frames: need at least 2 frames, got {n}")
    if n > MAX_FRAMES:
        raise InputError(f"n_frames: at most {MAX_FRAMES} frames, got {n}")
    if not (np.isfinite(dt) and 0 < dt <= MAX_INTERVAL_S):
        raise InputError(f"interval_s must be in (0, {MAX_INTERVAL_S:g}] s, got {dt!r}")
    return n, dt


def _true_motion(sc: Scenario, time_s: NDArray[Any], trace: str) -> tuple[FloatArray, FloatArray]:
    """The scenario's true translations (N, 3) and rotations (N, 3, 3) at ``time_s``."""
    n = time_s.shape[0]
    if sc.translation:
        translations = (
            lujan_breathing_mm(time_s, sc.range_mm) if trace == "lujan" else liver_trace_mm(time_s, sc.range_mm)
        )
    else:
        translations = np.zeros((n, 3))
    # The rotation steps are per projection (the paper's 2 deg per frame).
    return translations, rotations_from_angles(oscillation_angles_deg(n, sc.rotation_amplitude_deg))


def simulate(
    name: str = "TRM",
    *,
    noise_mm: float = 0.0,
    seed: int = 0,
    trace: str = "lujan",
    n_frames: int | None = None,
    interval_s: float | None = None,
    gantry_speed_deg_s: float = 6.0,
    gantry_start_deg: float = 0.0,
    missing_fraction: float = 0.0,
    reference_mm: FloatArray | None = None,
    geometry: Geometry | None = None,
    temporal_weight: float = 1.0,
    rigid_weight: float = 1e-6,
) -> Simulation:
    """Simulate one arc of a named scenario.

    Parameters
    ----------
    name : str
        A key of :data:`SCENARIOS`.
    noise_mm : float
        Standard deviation of the Gaussian 2D noise on the detector, along u and v.
    seed : int
        Seed of the noise and of the removed detections.
    trace : {"lujan", "liver"}
        Breathing model, or the built-in real liver trace (scaled to the scenario's range).
    n_frames, interval_s : optional
        Override the scenario's number of projections and time between them.
    gantry_speed_deg_s, gantry_start_deg : float
        Gantry speed (deg/s) and gantry angle of the first projection (deg).
    missing_fraction : float
        Fraction of (frame, point) detections removed at random.
    reference_mm : ndarray, shape (n, 3), optional
        Reference points ``x_i``; the paper's four (:data:`PAPER_REFERENCE_MM`) by default.
    geometry : Geometry, optional
        Imager geometry; the contract's example geometry (``Geometry()``) by default.
    temporal_weight, rigid_weight : float
        Weights ``w_t`` and ``w_r`` of the returned problem.

    Returns
    -------
    Simulation
        The problem built from the (noisy, possibly incomplete) pixel detections, with
        the true points ``(N, n, 3)``, rotations ``(N, 3, 3)`` and translations ``(N, 3)``.
    """
    sc = scenario(name)
    n, dt = _check_settings(sc, noise_mm, missing_fraction, trace, n_frames, interval_s)
    geometry = geometry or Geometry()
    x = PAPER_REFERENCE_MM if reference_mm is None else np.asarray(reference_mm, float)
    time_s = np.arange(n) * dt
    gantry = (gantry_start_deg + gantry_speed_deg_s * time_s) % 360.0
    translations, rotations = _true_motion(sc, time_s, trace)
    truth = np.einsum("kab,ib->kia", rotations, x) + translations[:, None, :]
    phi = gantry + geometry.kv_offset_deg
    uv = geometry.project_to_detector_mm(truth, phi[:, None])
    pixels_exact = geometry.detector_mm_to_pixels(uv)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise InputError(f"seed must be an integer in [0, 2^63), got {seed!r}")
    rng = np.random.default_rng(seed)
    if noise_mm > 0:
        uv = uv + rng.normal(0.0, noise_mm, size=uv.shape)
    pixels = geometry.detector_mm_to_pixels(uv)
    if missing_fraction > 0:
        drop = rng.random(pixels.shape[:2]) < missing_fraction
        pixels = np.where(drop[..., None], np.nan, pixels)
    problem = Problem.from_detections(
        geometry, x, pixels, time_s, gantry,
        temporal_weight=temporal_weight, rigid_weight=rigid_weight,
    )  # fmt: skip
    settings = {
        "noise_mm": noise_mm, "seed": seed, "trace": trace, "n_frames": n, "interval_s": dt,
        "gantry_speed_deg_s": gantry_speed_deg_s, "missing_fraction": missing_fraction,
    }  # fmt: skip
    return Simulation(sc, geometry, problem, truth, rotations, translations, pixels_exact, settings)


def simulate_problem(name: str = "TRM", **kwargs: Any) -> Simulation:
    """Alias of :func:`simulate` (reads better in examples)."""
    return simulate(name, **kwargs)
