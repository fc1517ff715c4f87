"""Shared test settings: deterministic hypothesis runs and a seeded RNG that prints its seed."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# Derandomized so every run tries the same examples; no example database on disk.
settings.register_profile(
    "zswarm",
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("zswarm")


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A generator seeded from the test's name, so a failure reproduces; prints its seed."""
    seed = zlib.crc32(request.node.nodeid.encode())
    print(f"rng seed = {seed}")
    return np.random.default_rng(seed)
