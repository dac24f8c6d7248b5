"""Helpers of the baseline tests (a module of its own: ``conftest`` is not importable by name
when several test folders have one)."""

from __future__ import annotations

import numpy as np

import nlosjax as nj
from nlosjax import simulate as sim

WALL = 0.5  # m, side of the scanned square
POINT = np.array([0.04, -0.05, 0.40])


def confocal_scan(n=24, width=WALL):
    pts = nj.Scan.grid((0.0, 0.0), width, (n, n))
    return nj.Scan.confocal(pts, grid_shape=(n, n))


def render_points(scan, time, positions):
    s = sim.point_targets(np.atleast_2d(positions))
    return nj.Measurement(scan, time, sim.render_points(scan, time, s.points, s.normals,
                                                        s.albedo, s.area, cosines=False))


def peak_position(albedo, grid):
    a = np.asarray(albedo)
    i = np.unravel_index(np.argmax(a), a.shape)
    return np.array([ax[j] for ax, j in zip(grid_axes(grid), i, strict=True)]), i


def grid_axes(grid):
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    return [lo[a] + (np.arange(n) + 0.5) * (hi[a] - lo[a]) / n for a, n in enumerate(grid.shape)]
