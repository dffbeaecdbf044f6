"""Simulation of the paper's scenarios: motion, projections, ground truth."""

from .motion import liver_trace_mm, lujan_breathing_mm, oscillation_angles_deg, rotations_from_angles
from .scenarios import (
    PAPER_NOISE_MM,
    PAPER_REFERENCE_MM,
    SCENARIOS,
    Scenario,
    Simulation,
    scenario,
    simulate,
    simulate_problem,
)

__all__ = [
    "PAPER_NOISE_MM",
    "PAPER_REFERENCE_MM",
    "SCENARIOS",
    "Scenario",
    "Simulation",
    "liver_trace_mm",
    "lujan_breathing_mm",
    "oscillation_angles_deg",
    "rotations_from_angles",
    "scenario",
    "simulate",
    "simulate_problem",
]
