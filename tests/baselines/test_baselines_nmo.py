"""Normal moveout: non-confocal scans to confocal-like ones that LCT and f-k can focus."""

from __future__ import annotations

import numpy as np
import pytest
from baseline_helpers import POINT, peak_position, render_points

import nlosjax as nj
from nlosjax.baselines import fk, lattice_grid, lct, nmo_to_confocal


@pytest.fixture(scope="module")
def five_d():
    """Exhaustive 8x8 lasers x 8x8 sensors (4096 pairs) on a 0.5 m wall, a point target."""
    g = nj.Scan.grid((0.0, 0.0), 0.5, (8, 8))
    scan = nj.Scan.exhaustive(g, g, grid_shape=(8, 8, 8, 8))
    time = nj.TimeAxis(0.0, 0.01, 140)
    return render_points(scan, time, POINT)


def test_5d_midpoint_lattice(five_d):
    c = nmo_to_confocal(five_d)
    assert c.scan.kind == "confocal" and c.scan.grid_shape == (15, 15)
    pts = np.asarray(c.scan.sensor_points).reshape(15, 15, 3)
    pitch = 0.5 / 8
    np.testing.assert_allclose(np.diff(pts[:, 0, 0]), pitch / 2, rtol=1e-9)
    np.testing.assert_allclose(pts[0, 0, :2], [-0.25 + pitch / 2] * 2, atol=1e-12)
    assert c.time is five_d.time
    assert "normal moveout" in c.metadata["conversions"]
    # the centre midpoint is shared by the 64 symmetric pairs, a corner by one
    assert c.metadata["nmo_pairs_per_midpoint"].startswith("min 1, max 64")


@pytest.mark.parametrize("f", [lct, fk])
def test_5d_nmo_then_lct_fk_focus_on_the_point(five_d, f):
    c = nmo_to_confocal(five_d)
    grid = lattice_grid(c.scan, c.time, z_range=(0.1, 0.7), voxel_size=0.005)
    pos, _ = peak_position(f(c, grid), grid)
    pitch = 0.5 / 16
    assert np.all(np.abs(pos[:2] - POINT[:2]) <= pitch), pos
    assert abs(pos[2] - POINT[2]) <= 0.0101, pos
    # the same through nmo=True and reconstruct()
    r = nj.reconstruct(five_d, grid, method=f.__name__, nmo=True)
    np.testing.assert_allclose(peak_position(r.albedo, grid)[0], pos, atol=1e-9)


def test_moveout_is_exact_below_the_midpoint():
    """A pair symmetric about the point's column sees it at the confocal time after NMO."""
    z = 0.4
    lasers = np.array([[-0.15, 0.0, 0.0]])
    sensors = np.array([[0.15, 0.0, 0.0]])
    scan = nj.Scan.pairs(lasers, sensors)
    time = nj.TimeAxis(0.0, 0.005, 300)
    meas = render_points(scan, time, [0.0, 0.0, z])
    raw_peak = time.centers()[int(np.argmax(np.asarray(meas.data[0])))]
    assert abs(raw_peak - 2 * np.hypot(z, 0.15)) < 0.005
    c = nmo_to_confocal(meas)
    assert c.scan.grid_shape == (1, 1)
    np.testing.assert_allclose(np.asarray(c.scan.sensor_points), [[0.0, 0.0, 0.0]], atol=1e-12)
    peak = float(time.centers()[int(np.argmax(np.asarray(c.data[0])))])
    assert abs(peak - 2 * z) <= 0.005, peak


def test_single_laser_shrinks_the_sensor_grid():
    laser = np.array([0.1, 0.05, 0.0])
    sensors = nj.Scan.grid((0.0, 0.0), 0.5, (12, 12))
    scan = nj.Scan.single_laser(laser, sensors, grid_shape=(1, 1, 12, 12))
    time = nj.TimeAxis(0.0, 0.01, 140)
    meas = render_points(scan, time, POINT)
    c = nmo_to_confocal(meas)
    assert c.scan.grid_shape == (12, 12)
    # midpoints of float32 points (≤ 0.35 m): ≤ 1 ulp ≈ 3e-8 m off (measured 1.8e-8)
    np.testing.assert_allclose(np.asarray(c.scan.sensor_points),
                               0.5 * (sensors + laser[None]), atol=float(np.finfo(np.float32).eps))
    grid = lattice_grid(c.scan, c.time, z_range=(0.1, 0.7), voxel_size=0.005)
    for f in (lct, fk):
        pos, _ = peak_position(f(c, grid), grid)
        assert np.all(np.abs(pos[:2] - POINT[:2]) <= 0.5 / 12), (f.__name__, pos)
        assert abs(pos[2] - POINT[2]) <= 0.0101, (f.__name__, pos)


def test_falloff_amplitude_option(five_d):
    a = nmo_to_confocal(five_d)
    b = nmo_to_confocal(five_d, amplitude="falloff")
    ra = np.asarray(a.data)
    rb = np.asarray(b.data)
    assert np.all(rb >= ra - 1e-12 * np.abs(ra).max())  # (t_nc / t_c)^4 >= 1
    assert rb.sum() > ra.sum()


def test_confocal_is_returned_unchanged(point_capture):
    meas, _ = point_capture
    assert nmo_to_confocal(meas) is meas


def test_bad_input_raises(five_d):
    pts = np.asarray(five_d.scan.sensor_points).copy()
    pts[:, 2] = 0.02 * pts[:, 1]
    scan = nj.Scan.exhaustive(five_d.scan.laser_points, pts, grid_shape=(8, 8, 8, 8))
    with pytest.raises(ValueError, match="not planar"):
        nmo_to_confocal(nj.Measurement(scan, five_d.time, five_d.data))
    rng = np.random.default_rng(0)
    lasers = np.c_[rng.uniform(-0.2, 0.2, (50, 2)), np.zeros(50)]
    sensors = np.c_[rng.uniform(-0.2, 0.2, (50, 2)), np.zeros(50)]
    scan = nj.Scan.pairs(lasers, sensors)
    meas = nj.Measurement(scan, five_d.time, np.zeros((50, five_d.time.n_bins)))
    with pytest.raises(ValueError, match="spacing"):
        nmo_to_confocal(meas)
    c = nmo_to_confocal(meas, spacing=0.05)  # with a pitch it bins to the nearest midpoint
    assert c.scan.kind == "confocal"
    with pytest.raises(ValueError, match="amplitude"):
        nmo_to_confocal(five_d, amplitude="cosine")
