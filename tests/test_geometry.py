"""Construction and validation of TimeAxis, Scan, VolumeGrid and Measurement."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj

PTS = nj.Scan.grid((0.0, 0.0), 0.5, (4, 3))
GRID = nj.VolumeGrid([-0.2, -0.2, 0.1], [0.2, 0.2, 0.5], (4, 4, 4))
TIME = nj.TimeAxis(0.0, 0.01, 50)


def test_time_axis_bins():
    t = nj.TimeAxis(0.1, 0.02, 5)
    np.testing.assert_allclose(t.edges(), [0.1, 0.12, 0.14, 0.16, 0.18, 0.2])
    np.testing.assert_allclose(t.centers(), [0.11, 0.13, 0.15, 0.17, 0.19])
    np.testing.assert_allclose(float(t.t_end), 0.2)
    c = t.crop(1, 3)
    assert c.n_bins == 2 and np.isclose(float(c.t0), 0.12)


def test_scan_grid_points_are_pixel_centres_x_major():
    pts = nj.Scan.grid((0.0, 0.0), 1.0, (2, 4))
    assert pts.shape == (8, 3)
    np.testing.assert_allclose(pts[:4, 0], -0.25)
    np.testing.assert_allclose(pts[:4, 1], [-0.375, -0.125, 0.125, 0.375])


def test_scan_kinds_and_pairs():
    c = nj.Scan.confocal(PTS, grid_shape=(4, 3))
    assert c.n_pairs == 12 and c.laser_points is None
    np.testing.assert_array_equal(c.lasers, c.sensors)
    e = nj.Scan.exhaustive(PTS[:2], PTS[2:5])
    assert e.n_pairs == 6 and e.lasers.shape == (6, 3)
    # the scan stores its points in float32: exactly the float32 values of the inputs
    np.testing.assert_array_equal(e.lasers[3], np.float32(PTS[1]))
    np.testing.assert_array_equal(e.sensors[3], np.float32(PTS[2]))
    s = nj.Scan.single_laser(PTS[0], PTS[1:], grid_shape=(11,))
    assert s.kind == "exhaustive" and s.n_pairs == 11
    p = nj.Scan.pairs(PTS[:5], PTS[5:10])
    assert p.n_pairs == 5
    np.testing.assert_allclose(np.linalg.norm(np.asarray(p.sensor_normals), axis=1), 1.0)


def test_grid_centres_follow_convention():
    g = nj.VolumeGrid([0, 0, 0.1], [1, 2, 0.5], (2, 4, 4))
    c = np.asarray(g.centers())
    assert c.shape == (2, 4, 4, 3)
    np.testing.assert_allclose(c[0, 0, 0], [0.25, 0.25, 0.15])
    np.testing.assert_allclose(c[1, 3, 3], [0.75, 1.75, 0.45])


def test_modules_are_pytrees_usable_under_jit():
    scan = nj.Scan.confocal(PTS)
    leaves = jax.tree_util.tree_leaves(scan)
    assert all(isinstance(x, jax.Array) for x in leaves)
    f = jax.jit(lambda s, t: s.sensor_points.sum() + t.t0)
    assert np.isfinite(float(f(scan, TIME)))


@pytest.mark.parametrize(
    "build,field",
    [
        (lambda: nj.TimeAxis(0.0, -0.01, 10), "TimeAxis.bin_width"),
        (lambda: nj.TimeAxis(0.0, 0.0, 10), "TimeAxis.bin_width"),
        (lambda: nj.TimeAxis(np.nan, 0.01, 10), "TimeAxis.t0"),
        (lambda: nj.TimeAxis(0.0, 0.01, 0), "TimeAxis.n_bins"),
        (lambda: nj.TimeAxis(0.0, 0.01, 2.5), "TimeAxis.n_bins"),
        (lambda: nj.TimeAxis([0.0, 1.0], 0.01, 3), "TimeAxis.t0"),
        (lambda: nj.Scan.confocal(np.zeros((5, 2))), "Scan.sensor_points"),
        (lambda: nj.Scan.confocal(np.zeros((0, 3))), "Scan.sensor_points"),
        (lambda: nj.Scan.confocal(np.full((2, 3), np.nan)), "Scan.sensor_points"),
        (lambda: nj.Scan.confocal(np.array([["a", "b", "c"]])), "Scan.sensor_points"),
        (lambda: nj.Scan.pairs(PTS[:3], PTS[:4]), "Scan.pairs"),
        (lambda: nj.Scan.confocal(PTS, normals=[0, 0, -1]), "Scan.sensor_normals"),
        (lambda: nj.Scan.confocal(PTS, normals=np.zeros((12, 3))), "Scan.sensor_normals"),
        (lambda: nj.Scan.confocal(PTS, grid_shape=(5, 5)), "Scan.grid_shape"),
        (lambda: nj.Scan("radial", None, PTS), "Scan.kind"),
        (lambda: nj.Scan.single_laser(PTS[:2], PTS), "Scan.laser"),
        (lambda: nj.VolumeGrid([0, 0, 0.5], [1, 1, 0.1], (2, 2, 2)), "VolumeGrid"),
        (lambda: nj.VolumeGrid([0, 0, -0.2], [1, 1, 0.1], (2, 2, 2)), "VolumeGrid.lo"),
        (lambda: nj.VolumeGrid([0, 0], [1, 1, 0.1], (2, 2, 2)), "VolumeGrid.lo"),
        (lambda: nj.VolumeGrid([0, 0, 0.1], [1, 1, np.inf], (2, 2, 2)), "VolumeGrid.hi"),
        (lambda: nj.VolumeGrid([0, 0, 0.1], [1, 1, 1], (2, 2)), "VolumeGrid.shape"),
        (lambda: nj.VolumeGrid([0, 0, 0.1], [1, 1, 1], (2, 0, 2)), "VolumeGrid.shape"),
        (lambda: nj.Measurement(nj.Scan.confocal(PTS), TIME, np.zeros((12, 49))),
         "Measurement.data"),
        (lambda: nj.Measurement(nj.Scan.confocal(PTS), TIME, np.zeros((50, 12))),
         "swapped"),
        (lambda: nj.Measurement(nj.Scan.confocal(PTS), TIME, np.zeros((4, 3, 50))),
         "Measurement.data"),
        (lambda: nj.Measurement(nj.Scan.confocal(PTS), TIME, np.full((12, 50), np.nan)),
         "non-finite"),
        (lambda: nj.Measurement(PTS, TIME, np.zeros((12, 50))), "Measurement.scan"),
        (lambda: nj.Measurement(nj.Scan.confocal(PTS), 0.01, np.zeros((12, 50))),
         "Measurement.time"),
    ],
)
def test_bad_input_raises_value_error_naming_it(build, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        build()


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(interp="cubic"), "interp"),
        (dict(falloff="yes"), "falloff"),
        (dict(pair_chunk=0), "pair_chunk"),
        (dict(voxel_chunk=-1), "voxel_chunk"),
        (dict(dtype=jnp.int32), "dtype"),
    ],
)
def test_operator_option_errors(kwargs, field):
    scan = nj.Scan.confocal(PTS)
    with pytest.raises(ValueError, match=field):
        nj.forward(scan, TIME, GRID, np.zeros(GRID.shape), **kwargs)


def test_operator_shape_and_geometry_errors():
    scan = nj.Scan.confocal(PTS)
    with pytest.raises(ValueError, match="albedo"):
        nj.forward(scan, TIME, GRID, np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="data"):
        nj.backproject_data(scan, TIME, np.zeros((12, 3)), GRID)
    with pytest.raises(ValueError, match="grid"):
        nj.forward(scan, TIME, "grid", np.zeros(GRID.shape))
    # a volume whose first voxels are not in front of the wall points
    raised = PTS.copy()
    raised[:, 2] = 0.2
    with pytest.raises(ValueError, match="in front of"):
        nj.forward(nj.Scan.confocal(raised), TIME, GRID, np.zeros(GRID.shape))
    with pytest.raises(ValueError, match="measurement"):
        nj.backproject(np.zeros((12, 50)), GRID)


def test_measurement_metadata_and_crop():
    m = nj.Measurement(nj.Scan.confocal(PTS), TIME, np.arange(600.0).reshape(12, 50),
                       meta={"source": "x.h5", "binning": 2})
    assert m.metadata == {"binning": "2", "source": "x.h5"}
    c = m.crop_time(10, 20)
    assert c.data.shape == (12, 10) and np.isclose(float(c.time.t0), 0.1)
    np.testing.assert_array_equal(c.data[0], np.arange(10.0, 20.0))
    with pytest.raises(ValueError, match="grid_shape"):
        m.grid_data()
    g = nj.Measurement(nj.Scan.confocal(PTS, grid_shape=(4, 3)), TIME, m.data).grid_data()
    assert g.shape == (4, 3, 50)
