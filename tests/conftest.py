"""Shared fixtures: small simulated problems with known truth (seeded)."""

from __future__ import annotations

import numpy as np
import pytest

from pm3opt.simulate import simulate


@pytest.fixture(scope="session")
def trm_sim():
    """Noise-free TRM arc, 40 projections, moderate weights (the alternation converges)."""
    return simulate("TRM", temporal_weight=0.1, rigid_weight=1.0)


@pytest.fixture(scope="session")
def noisy_sim():
    """TRM with 0.388 mm noise and 20% of the detections removed."""
    return simulate("TRM", noise_mm=0.388, seed=3, missing_fraction=0.2, temporal_weight=0.1, rigid_weight=1.0)


@pytest.fixture()
def rng():
    return np.random.default_rng(12345)
