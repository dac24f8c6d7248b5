"""nlosjax.reconstruct: methods bp/fbp, the derived grid, time cropping, errors."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj
from nlosjax import filters
from nlosjax.grids import default_grid, reachable_bins

SCAN = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.6, (12, 12)), grid_shape=(12, 12))
TIME = nj.TimeAxis(0.0, 0.01, 160)
GRID = nj.VolumeGrid([-0.3, -0.3, 0.2], [0.3, 0.3, 0.6], (12, 12, 16))
EPS32 = float(np.finfo(np.float32).eps)


def _point_scene(ix=5, iy=7, iz=9, time=TIME, grid=GRID):
    rho = np.zeros(grid.shape)
    rho[ix, iy, iz] = 1.0
    data = nj.forward(SCAN, time, grid, rho, falloff=True, interp="linear")
    return nj.Measurement(SCAN, time, data)


def test_bp_and_fbp_match_their_definitions():
    m = _point_scene()
    # the exact (voxel-driven) operator; "auto" takes the fast confocal one on this lattice
    bp = nj.reconstruct(m, GRID, method="bp", crop_time=False, backprojection="voxel")
    np.testing.assert_allclose(bp.albedo, nj.backproject(m, GRID, falloff=False), rtol=1e-12)
    fbp = nj.reconstruct(m, GRID, method="fbp", falloff=True, crop_time=False,
                         backprojection="voxel")
    np.testing.assert_allclose(
        fbp.albedo, filters.laplacian(nj.backproject(m, GRID, falloff=True)), rtol=1e-12)
    for r in (bp, fbp):
        assert r.albedo.shape == GRID.shape and r.grid is GRID
        assert r.info["time_apply_s"] > 0 and r.info["time_total_s"] > 0
        assert r.info["options"]["interp"] == "linear"


@pytest.mark.parametrize("filt", ["laplacian", "depth", "log"])
def test_fbp_puts_a_point_where_it_is(filt):
    m = _point_scene(5, 7, 9)
    r = nj.reconstruct(m, GRID, method="fbp", filter=filt, falloff=True)
    idx = np.unravel_index(int(np.argmax(np.asarray(r.albedo))), GRID.shape)
    assert abs(idx[0] - 5) <= 1 and abs(idx[1] - 7) <= 1 and abs(idx[2] - 9) <= 1


def test_time_cropping_changes_nothing_but_the_work():
    # a longer time axis whose extra bins no voxel of GRID can reach
    long_t = nj.TimeAxis(0.0, 0.01, 400)
    m = _point_scene(time=long_t)
    start, stop = reachable_bins(SCAN, long_t, GRID)
    assert 0 <= start and stop < 400
    a = nj.reconstruct(m, GRID, method="bp", crop_time=True)
    b = nj.reconstruct(m, GRID, method="bp", crop_time=False)
    assert a.info["time_bins"] == (start, stop) and a.info["time_binning"]["factor"] == 1
    # the cropped axis starts at t0 + start·w, rounded in float32: bin positions of paths
    # (≤ 1.5 m, 1 cm bins) move by ≲ 2·eps32·1.5/0.01 ≈ 4e-5 bins, that fraction of a weight
    # between neighbouring bins (measured 1e-5 of the largest voxel)
    a, b = np.asarray(a.albedo), np.asarray(b.albedo)
    np.testing.assert_allclose(a, b, rtol=0, atol=2 * EPS32 * 1.5 / 0.01 * np.abs(b).max())


def test_reachable_bins_bound_is_conservative():
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.4], (4, 4, 4))
    scan = nj.Scan.exhaustive(nj.Scan.grid((0, 0), 0.6, (3, 3)),
                              nj.Scan.grid((0.1, 0), 0.4, (2, 2)))
    t = nj.TimeAxis(0.0, 0.005, 400)
    start, stop = reachable_bins(scan, t, grid)
    c = np.asarray(grid.centers()).reshape(-1, 3)
    path = (np.linalg.norm(c[None] - np.asarray(scan.lasers)[:, None], axis=-1)
            + np.linalg.norm(c[None] - np.asarray(scan.sensors)[:, None], axis=-1))
    k = np.floor(path / 0.005)
    assert start <= k.min() - 1 and k.max() + 1 < stop


def test_derived_grid_spans_footprint_and_reachable_depths():
    g = default_grid(SCAN, TIME)
    pts = np.asarray(SCAN.sensor_points)
    np.testing.assert_allclose(np.asarray(g.lo)[:2], pts[:, :2].min(axis=0))
    np.testing.assert_allclose(np.asarray(g.hi)[:2], pts[:, :2].max(axis=0))
    assert np.isclose(float(g.hi[2]), float(TIME.t_end) / 2)  # confocal: deepest = t_end / 2
    assert float(g.lo[2]) > 0
    fine = default_grid(SCAN, TIME, max_shape=(512, 512, 512))
    assert 0.00495 < float(fine.voxel_size[2]) <= 0.005  # half a bin of path, rounded to fit
    assert float(g.voxel_size[2]) > 0.005 and g.shape[2] == 128  # capped by max_shape
    capped = default_grid(SCAN, TIME, max_shape=(8, 8, 8))
    assert capped.shape == (8, 8, 8)
    # the time window decides the depth range: a late window starts deeper
    late = default_grid(SCAN, nj.TimeAxis(0.8, 0.01, 40))
    assert np.isclose(float(late.lo[2]), 0.4) and np.isclose(float(late.hi[2]), 0.6)
    with pytest.raises(ValueError, match="voxel_size"):
        default_grid(SCAN, TIME, voxel_size=0.0)


def test_reconstruct_without_grid_finds_the_point():
    m = _point_scene(5, 7, 9)
    r = nj.reconstruct(m, method="fbp", falloff=True, max_shape=(24, 24, 48))
    assert r.info["grid_derived"] and r.albedo.shape == r.grid.shape
    idx = np.unravel_index(int(np.argmax(np.asarray(r.albedo))), r.grid.shape)
    found = np.asarray(r.grid.centers())[idx]
    truth = np.asarray(GRID.centers())[5, 7, 9]
    assert np.linalg.norm(found - truth) < 0.06


def test_reconstruct_errors():
    m = _point_scene()
    with pytest.raises(ValueError, match="method"):
        nj.reconstruct(m, GRID, method="magic")
    with pytest.raises(ValueError, match="options"):
        nj.reconstruct(m, GRID, method="bp", filter="log")
    with pytest.raises(ValueError, match="filter"):
        nj.reconstruct(m, GRID, method="fbp", filter="sobel")
    with pytest.raises(ValueError, match="measurement"):
        nj.reconstruct(np.zeros(3), GRID)
    with pytest.raises(ValueError, match="grid"):
        nj.reconstruct(m, "grid")
