"""Small simulated captures shared by the baseline tests (kept small: 2-core CI)."""

from __future__ import annotations

import pytest
from baseline_helpers import POINT, WALL, confocal_scan, grid_axes, peak_position, render_points  # noqa: F401,E501

import nlosjax as nj
from nlosjax import simulate as sim


@pytest.fixture(scope="module")
def point_capture():
    """A point 0.40 m behind a 0.5 m wall, confocal 24 x 24, 150 bins of 1 cm."""
    scan = confocal_scan(24)
    time = nj.TimeAxis(0.0, 0.01, 150)
    return render_points(scan, time, POINT), POINT


@pytest.fixture(scope="module")
def plane_capture():
    """A 0.2 m square facing the wall at z = 0.35 m (cosines on), confocal 24 x 24."""
    scan = confocal_scan(24)
    time = nj.TimeAxis(0.0, 0.01, 150)
    scene = sim.Scene.from_parts((sim.plane((0.0, 0.0, 0.35), 0.2), 1.0), name="plane")
    data = sim.render_mesh(scan, time, scene, 8000, cosines=True)
    return nj.Measurement(scan, time, data), scene
