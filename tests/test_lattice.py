"""Lattice inference from the scan points: any order, handedness, float32 rounding."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj
from nlosjax.baselines import confocal_lattice, fast_confocal_backproject, lct
from nlosjax.lattice import find_lattice, infer_lattice


def _grid_points(nx=12, ny=9, x0=-0.3, y0=-0.2, pitch=(0.05, 0.04), z=0.0):
    xs = x0 + pitch[0] * np.arange(nx)
    ys = y0 + pitch[1] * np.arange(ny)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)]), xs, ys


@pytest.mark.parametrize("case", ["x-major", "y-major", "shuffled", "mirrored", "float32"])
def test_lattice_inferred_from_points(case):
    pts, xs, ys = _grid_points()
    rng = np.random.default_rng(0)
    if case == "y-major":
        pts = pts.reshape(12, 9, 3).transpose(1, 0, 2).reshape(-1, 3)
    elif case == "shuffled":
        pts = pts[rng.permutation(len(pts))]
    elif case == "mirrored":
        pts = pts.reshape(12, 9, 3)[::-1, ::-1].reshape(-1, 3)
    elif case == "float32":
        # linspace in float32 leaves the spacing uneven at the 1e-7 level
        X, Y = np.meshgrid(np.linspace(10.0, 10.55, 12, dtype=np.float32),
                           np.linspace(-0.2, 0.12, 9, dtype=np.float32), indexing="ij")
        pts = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size, np.float32)])
        xs, ys = np.linspace(10.0, 10.55, 12), np.linspace(-0.2, 0.12, 9)
    wl = infer_lattice(pts)
    assert wl.shape == (12, 9) and all(wl.uniform)
    np.testing.assert_allclose(wl.xs, xs, atol=1e-6)
    np.testing.assert_allclose(wl.ys, ys, atol=1e-6)
    node = pts[wl.order]  # x-major, both coordinates increasing
    np.testing.assert_allclose(node[:, 0].reshape(12, 9), np.repeat(wl.xs[:, None], 9, 1),
                               atol=1e-6)
    np.testing.assert_allclose(node[:, 1].reshape(12, 9), np.repeat(wl.ys[None], 12, 0),
                               atol=1e-6)
    assert wl.is_identity == (case in ("x-major", "float32"))


def test_not_a_lattice_says_why():
    pts, _, _ = _grid_points()
    rng = np.random.default_rng(1)
    jit = pts + np.column_stack([rng.uniform(-0.01, 0.01, (len(pts), 2)), np.zeros(len(pts))])
    with pytest.raises(ValueError, match="scan points: the 108 points are not a complete lattice"):
        infer_lattice(jit)
    assert find_lattice(jit) is None
    with pytest.raises(ValueError, match="not a complete lattice"):
        infer_lattice(np.concatenate([pts[:-1], pts[:1]]))
    bent = pts.copy()
    bent[:, 2] = 0.01 * bent[:, 0] ** 2
    with pytest.raises(ValueError, match="not planar"):
        infer_lattice(bent)
    uneven = pts.copy()
    uneven[:, 0] = uneven[:, 0] ** 3
    wl = infer_lattice(uneven)  # a tensor grid, not evenly spaced
    assert wl.uniform == (False, True)
    with pytest.raises(ValueError, match="not evenly spaced along x"):
        confocal_lattice(nj.Scan.confocal(uneven), "scan")


def _capture(order):
    """A confocal capture of one point, its pairs listed in ``order`` (no grid_shape)."""
    pts, _, _ = _grid_points(16, 16, -0.3, -0.3, (0.04, 0.04))
    time = nj.TimeAxis(0.0, 0.02, 96)
    grid = nj.VolumeGrid([-0.32, -0.32, 0.3], [0.32, 0.32, 0.8], (16, 16, 12))
    alb = np.zeros(grid.shape, np.float32)
    alb[7, 9, 5] = 1.0
    scan = nj.Scan.confocal(pts[order].astype(np.float32))
    data = nj.forward(scan, time, grid, alb)
    return nj.Measurement(scan, time, data), grid


def test_grid_methods_take_bare_points_in_any_order():
    n = 256
    ref, grid = _capture(np.arange(n))
    perm = np.random.default_rng(2).permutation(n)
    shuf, _ = _capture(perm)
    assert shuf.scan.grid_shape is None
    for f in (lct,):  # f-k shares the lattice code (tests/baselines: bare points, both)
        a = np.asarray(f(ref, grid))
        b = np.asarray(f(shuf, grid))
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * np.abs(a).max())
    a = np.asarray(fast_confocal_backproject(ref, grid))
    b = np.asarray(fast_confocal_backproject(shuf, grid))
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * np.abs(a).max())
    # and it is the backprojection of the shuffled capture
    exact = np.asarray(nj.backproject(shuf, grid, falloff=False, interp="linear"))
    assert np.linalg.norm(b - exact) < 0.05 * np.linalg.norm(exact)


def test_default_grid_on_the_lattice_columns_when_asked():
    from nlosjax.grids import default_grid

    pts = np.asarray(nj.Scan.grid((0.1, -0.05), 0.6, (12, 9)), np.float32)
    pts = pts[np.random.default_rng(3).permutation(len(pts))]
    pts[:, 0] = -pts[:, 0]  # mirrored, shuffled, float32: still the lattice
    scan = nj.Scan.confocal(pts)
    time = nj.TimeAxis(0.0, 0.01, 200)
    g = default_grid(scan, time, columns="lattice")
    assert g.shape[:2] == (12, 9)
    cx, cy = (np.asarray(a, np.float64) for a in g.axes()[:2])
    np.testing.assert_allclose(cx, np.unique(np.round(pts[:, 0].astype(np.float64), 6)),
                               atol=1e-6)
    np.testing.assert_allclose(cy, np.unique(np.round(pts[:, 1].astype(np.float64), 6)),
                               atol=1e-6)
    # more columns than max_shape: every k-th column, voxels of k pitches on the columns
    c = default_grid(scan, time, columns="lattice", max_shape=(6, 4, 128))
    assert c.shape[:2] == (6, 3)
    np.testing.assert_allclose(np.asarray(c.axes()[0]), cx[::2], atol=1e-6)
    # the default is the footprint, finer than the columns (the time bins resolve more)
    assert default_grid(scan, time).shape[0] > 12
    jittered = pts.copy()
    jittered[:, :2] += np.random.default_rng(4).uniform(-0.01, 0.01, (len(pts), 2))
    with pytest.raises(ValueError, match="columns='lattice'"):
        default_grid(nj.Scan.confocal(jittered), time, columns="lattice")


def test_a_lattice_with_micrometre_noise_is_the_lattice():
    # as the ZNLOS 64² capture's points: deviations of 5.6 µm on a 9.5 mm pitch
    pts, xs, ys = _grid_points()
    noisy = pts.copy()
    noisy[:, :2] += np.random.default_rng(2).uniform(-5e-4, 5e-4, (len(pts), 2)) * 0.04
    wl = infer_lattice(noisy.astype(np.float32))
    assert wl.shape == (12, 9) and all(wl.uniform)
    np.testing.assert_allclose(wl.xs, xs, atol=5e-5)
    assert wl.max_deviation < 1e-3 * 0.04


@pytest.mark.data
def test_the_znlos_capture_is_a_lattice(shared_data):
    path = shared_data("znlos/T_confocal_64x64.hdf5")
    m = nj.load(path)
    assert find_lattice(m.scan.sensor_points).shape == (64, 64)
