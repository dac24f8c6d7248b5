"""Fixtures of the device tests."""

from __future__ import annotations

import pytest
from device_helpers import small_rates

import nlosjax.device as dev


@pytest.fixture(scope="session")
def small_scan():
    """48 points x 600 ticks, about 12 000 photons, line markers every 8 points."""
    return dev.SimulatedScan(small_rates(), dwell=5000, seed=1, points_per_line=8)
