"""LCT and f-k migration: depth and focus on simulated targets, reconstruct(), bad input."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from baseline_helpers import POINT, confocal_scan, grid_axes, peak_position, render_points

import nlosjax as nj
from nlosjax import metrics
from nlosjax.baselines import fk, lattice_grid, lct

PITCH = 0.5 / 24
METHODS = {"lct": lct, "fk": fk}


def _native(meas):
    return lattice_grid(meas.scan, meas.time, z_range=(0.1, 0.7), voxel_size=0.005)


@pytest.mark.parametrize("name", sorted(METHODS))
@pytest.mark.parametrize("interp", ["linear", "nearest"])
def test_point_at_the_right_place(point_capture, name, interp):
    meas, p = point_capture
    grid = _native(meas)
    albedo = METHODS[name](meas, grid, interp=interp)
    assert albedo.shape == grid.shape
    pos, _ = peak_position(albedo, grid)
    # laterally the nearest lattice column, in depth within a voxel (5 mm) of the point
    assert np.all(np.abs(pos[:2] - p[:2]) <= 0.5 * PITCH + 1e-9), pos
    assert abs(pos[2] - p[2]) <= 0.0051, pos


def test_fk_focuses_on_the_point(point_capture):
    """Most of the f-k energy lies in a small ball around the point (BP spreads it out)."""
    meas, p = point_capture
    grid = _native(meas)
    vol = np.asarray(fk(meas, grid))
    X, Y, Z = np.meshgrid(*grid_axes(grid), indexing="ij")
    r = np.sqrt((X - p[0]) ** 2 + (Y - p[1]) ** 2 + (Z - p[2]) ** 2)
    near = vol[r < 0.04].sum() / vol.sum()
    bp = np.asarray(nj.backproject(meas, grid, falloff=False))
    near_bp = bp[r < 0.04].sum() / bp.sum()
    assert near > 0.5, near
    assert near > 5 * near_bp, (near, near_bp)
    # lateral profile through the peak: half maximum within 1.5 pitches
    _, (i, j, k) = peak_position(vol, grid)
    row = vol[:, j, k] / vol[i, j, k]
    assert row[max(i - 2, 0)] < 0.5 and row[min(i + 2, len(row) - 1)] < 0.5


@pytest.mark.parametrize("name", sorted(METHODS))
def test_plane_depth(plane_capture, name):
    meas, scene = plane_capture
    grid = nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.5], (24, 24, 60))
    albedo = METHODS[name](meas, grid)
    depth, mask = scene.depth_map(grid)
    mean, median, _ = metrics.mip_depth_errors(albedo, grid, depth, mask)
    assert median <= 0.006, (name, mean, median)
    assert mean <= 0.015, (name, mean, median)


def test_resampled_onto_any_grid(point_capture):
    """An off-lattice grid (default_grid) gets the same peak, within a voxel and a pitch."""
    meas, p = point_capture
    grid = nj.default_grid(meas.scan, meas.time, max_shape=(40, 40, 80))
    for f in (lct, fk):
        pos, _ = peak_position(f(meas, grid), grid)
        vox = np.asarray(grid.voxel_size)
        assert np.all(np.abs(pos[:2] - p[:2]) <= PITCH + vox[:2]), (f.__name__, pos)
        assert abs(pos[2] - p[2]) <= vox[2] + 0.005, (f.__name__, pos)


def test_lattice_grid_is_identity_laterally(point_capture):
    meas, _ = point_capture
    grid = _native(meas)
    xs = grid_axes(grid)[0]
    pts = np.asarray(meas.scan.sensor_points).reshape(24, 24, 3)
    np.testing.assert_allclose(xs, pts[:, 0, 0], atol=1e-12)


def test_lct_options_change_the_result(point_capture):
    meas, p = point_capture
    grid = _native(meas)
    a = np.asarray(lct(meas, grid, snr=0.1))
    b = np.asarray(lct(meas, grid, snr=10.0))
    c = np.asarray(lct(meas, grid, falloff=False))
    d = np.asarray(lct(meas, grid, radiometric="retroreflective", snr=0.8))
    for other in (b, c, d):
        assert not np.allclose(a / a.max(), other / other.max(), atol=1e-3)
        pos, _ = peak_position(other, grid)
        assert abs(pos[2] - p[2]) <= 0.0051


@pytest.mark.float64  # compares the float64 result with the float32 one
def test_float64_matches_float32(point_capture):
    meas, _ = point_capture
    grid = _native(meas)
    for f in (lct, fk):
        a32 = np.asarray(f(meas, grid))
        a64 = f(meas, grid, dtype=jnp.float64)
        assert a64.dtype == jnp.float64 and a32.dtype == np.float32
        a64 = np.asarray(a64)
        assert np.linalg.norm(a64 - a32) / np.linalg.norm(a64) < 1e-3


def test_time_origin_does_not_move_the_point():
    """A window starting later (t0 > 0, cropped) or off the bin lattice gives the same depth."""
    scan = confocal_scan(16)
    for t0 in (0.3, 0.0033, -0.004):
        time = nj.TimeAxis(t0, 0.01, 100 if t0 < 0.1 else 70)
        meas = render_points(scan, time, POINT)
        grid = lattice_grid(scan, time, z_range=(0.25, 0.6), voxel_size=0.005)
        for f in (lct, fk):
            pos, _ = peak_position(f(meas, grid), grid)
            assert abs(pos[2] - POINT[2]) <= 0.0051, (f.__name__, t0, pos)


@pytest.mark.parametrize("method", ["lct", "fk"])
def test_reconstruct_method(point_capture, method):
    meas, p = point_capture
    grid = _native(meas)
    r = nj.reconstruct(meas, grid, method=method, falloff=True, interp="linear")
    assert r.albedo.shape == grid.shape
    assert r.info["method"] == method and r.info["time_apply_s"] > 0
    assert r.info["options"]["interp"] == "linear"
    pos, _ = peak_position(r.albedo, grid)
    assert abs(pos[2] - p[2]) <= 0.0051
    r2 = nj.reconstruct(meas, method=method)  # derived grid, cropped time
    assert r2.albedo.shape == r2.grid.shape
    with pytest.raises(ValueError, match="does not take"):
        nj.reconstruct(meas, grid, method=method, bogus=1)


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def _exhaustive_capture():
    g = nj.Scan.grid((0.0, 0.0), 0.5, (4, 4))
    scan = nj.Scan.exhaustive(g, g, grid_shape=(4, 4, 4, 4))
    time = nj.TimeAxis(0.0, 0.02, 60)
    return render_points(scan, time, POINT)


@pytest.mark.parametrize("f", [lct, fk])
def test_non_confocal_without_nmo_raises(f):
    meas = _exhaustive_capture()
    with pytest.raises(ValueError, match="not confocal.*nmo"):
        f(meas)
    with pytest.raises(ValueError, match="not confocal"):
        nj.reconstruct(meas, method=f.__name__)


@pytest.mark.parametrize("f", [lct, fk])
def test_scan_without_grid_shape_is_inferred(point_capture, f):
    meas, _ = point_capture
    scan = nj.Scan.confocal(meas.scan.sensor_points)  # bare points: the lattice is inferred
    got = np.asarray(f(nj.Measurement(scan, meas.time, meas.data)))
    np.testing.assert_array_equal(got, np.asarray(f(meas)))


@pytest.mark.parametrize("f", [lct, fk])
def test_irregular_lattice_raises(point_capture, f):
    meas, _ = point_capture
    pts = np.asarray(meas.scan.sensor_points).copy()
    pts[5, 0] += 0.003
    scan = nj.Scan.confocal(pts, grid_shape=(24, 24))
    with pytest.raises(ValueError, match="scan.sensor_points: the 576 points are not a complete"):
        f(nj.Measurement(scan, meas.time, meas.data))


@pytest.mark.parametrize("f", [lct, fk])
def test_non_planar_wall_raises(point_capture, f):
    meas, _ = point_capture
    pts = np.asarray(meas.scan.sensor_points).copy()
    pts[:, 2] = 0.05 * pts[:, 0] ** 2
    scan = nj.Scan.confocal(pts, grid_shape=(24, 24))
    with pytest.raises(ValueError, match="not planar"):
        f(nj.Measurement(scan, meas.time, meas.data))


def test_bad_options_raise(point_capture):
    meas, _ = point_capture
    with pytest.raises(ValueError, match="snr"):
        lct(meas, snr=0.0)
    with pytest.raises(ValueError, match="falloff"):
        lct(meas, falloff="lambertian")
    with pytest.raises(ValueError, match="interp"):
        fk(meas, interp="cubic")
    with pytest.raises(ValueError, match="grid"):
        lct(meas, grid="native")


# ---------------------------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------------------------
@pytest.mark.data
def test_stanford_su_depths(shared_data):
    """On data_s_u.mat the S (~0.6 m) and the U (~1.0 m) come out at their depths."""
    from nlosjax.io.stanford import LCT_REFERENCE, read_stanford_lct

    meas = read_stanford_lct(shared_data("stanford_lct/data_s_u.mat"), **LCT_REFERENCE)
    grid = lattice_grid(meas.scan, meas.time, z_range=(0.3, 1.3), voxel_size=0.01)
    z = grid_axes(grid)[2]
    for f, kw in ((lct, dict(radiometric="retroreflective", snr=0.8)), (fk, {})):
        vol = np.asarray(f(meas, grid, **kw))
        mip = vol.max(axis=2)
        bright = mip > 0.3 * mip.max()
        depth = z[np.argmax(vol, axis=2)][bright]
        in_s = np.abs(depth - 0.6) < 0.1
        in_u = np.abs(depth - 1.0) < 0.1
        assert in_s.mean() > 0.05 and in_u.mean() > 0.05, f.__name__
        assert (in_s | in_u).mean() > 0.8, (f.__name__, np.histogram(depth, 10))
