"""Preprocessing utilities: binning, cropping, zeroing, downsampling, background, legs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import nlosjax as nj
from nlosjax.io import (
    bin_time,
    crop_time,
    downsample_grid,
    remove_legs,
    subtract_background,
    zero_bins,
)
from nlosjax.io._common import shift_bins


def _meas(n_x=4, n_y=6, n_t=10, seed=0, kind="confocal"):
    rng = np.random.default_rng(seed)
    pts = nj.Scan.grid((0.0, 0.0), (0.8, 1.2), (n_x, n_y))
    if kind == "confocal":
        scan = nj.Scan.confocal(pts, grid_shape=(n_x, n_y))
    elif kind == "single":
        scan = nj.Scan.single_laser(np.array([0.3, 0.0, 0.0]), pts, grid_shape=(n_x, n_y))
    else:
        scan = nj.Scan.pairs(pts[::-1], pts, grid_shape=(n_x, n_y))
    return nj.Measurement(scan, nj.TimeAxis(0.5, 0.01, n_t), rng.random((scan.n_pairs, n_t)),
                          {"format": "test"})


def test_bin_time():
    m = _meas(n_t=10)
    b = bin_time(m, 3)
    assert b.time.n_bins == 3 and float(b.time.bin_width) == pytest.approx(0.03)
    assert float(b.time.t0) == 0.5
    np.testing.assert_allclose(np.asarray(b.data), np.asarray(m.data)[:, :9].reshape(-1, 3, 3)
                               .sum(-1))
    assert "binned time x3 (dropped the last 1 bins)" in b.metadata["conversions"]
    assert bin_time(m, 1) is m
    for bad in (0, 11, 2.0, True):
        with pytest.raises(ValueError, match="factor"):
            bin_time(m, bad)


def test_crop_and_zero():
    m = _meas(n_t=10)
    c = crop_time(m, 2, 7)
    assert c.time.n_bins == 5 and float(c.time.t0) == pytest.approx(0.52)
    np.testing.assert_array_equal(np.asarray(c.data), np.asarray(m.data)[:, 2:7])
    # by path length: every bin overlapping [0.525, 0.561) -> bins 2 .. 6
    c2 = crop_time(m, t_min=0.525, t_max=0.561)
    assert (c2.time.n_bins, float(c2.time.t0)) == (5, pytest.approx(0.52))
    with pytest.raises(ValueError, match="not both"):
        crop_time(m, 1, t_max=0.6)
    with pytest.raises(ValueError, match="keeps no bin"):
        crop_time(m, 5, 5)
    z = zero_bins(m, 3)
    assert np.all(np.asarray(z.data)[:, :3] == 0)
    np.testing.assert_array_equal(np.asarray(z.data)[:, 3:], np.asarray(m.data)[:, 3:])
    z2 = zero_bins(m, t_max=0.5301)  # bins starting before 0.5301 m: 0, 1, 2, 3
    assert np.all(np.asarray(z2.data)[:, :4] == 0) and np.all(np.asarray(z2.data)[:, 4] > 0)
    assert np.asarray(m.data)[:, :3].min() > 0  # the input is untouched


@pytest.mark.parametrize("kind", ["confocal", "single", "pairs"])
def test_downsample_2d_grids(kind):
    m = _meas(n_x=5, n_y=6, kind=kind)
    d = downsample_grid(m, 2)
    assert d.scan.grid_shape == (2, 3) and d.scan.kind == m.scan.kind
    g, gd = np.asarray(m.grid_data()), np.asarray(d.grid_data())
    np.testing.assert_allclose(gd[1, 2], g[2:4, 4:6].sum(axis=(0, 1)))  # x row 4 dropped
    p = np.asarray(m.scan.sensor_points).reshape(5, 6, 3)
    np.testing.assert_allclose(np.asarray(d.scan.sensor_points).reshape(2, 3, 3)[1, 2],
                               p[2:4, 4:6].mean(axis=(0, 1)))
    mean = downsample_grid(m, (1, 3), reduce="mean")
    assert mean.scan.grid_shape == (5, 2)
    np.testing.assert_allclose(np.asarray(mean.grid_data())[0, 1], g[0, 3:6].mean(axis=0))
    assert "downsampled grid (5, 6) -> (2, 3)" in d.metadata["conversions"]


def test_downsample_5d():
    lasers = nj.Scan.grid((0, 0), 0.4, (2, 2))
    sensors = nj.Scan.grid((0, 0), 0.8, (4, 4))
    scan = nj.Scan.exhaustive(lasers, sensors, grid_shape=(2, 2, 4, 4))
    data = np.random.default_rng(2).random((64, 5))
    m = nj.Measurement(scan, nj.TimeAxis(0.0, 0.01, 5), data)
    d = downsample_grid(m, 2)
    assert d.scan.grid_shape == (1, 1, 2, 2)
    np.testing.assert_allclose(np.asarray(d.data)[3], data.reshape(2, 2, 4, 4, 5)[:, :, 2:, 2:]
                               .sum(axis=(0, 1, 2, 3)))
    with pytest.raises(ValueError, match="grid_shape"):
        downsample_grid(nj.Measurement(nj.Scan.confocal(sensors), m.time, data[:16]), 2)
    with pytest.raises(ValueError, match="exceeds"):
        downsample_grid(_meas(n_x=2, n_y=2), 3)


def test_background():
    m = _meas()
    d = np.asarray(m.data)
    a = subtract_background(m, bins=(0, 4), clip=False)
    # float32 differences: rounding of a few eps32 of max|d|, not of the (small) results
    np.testing.assert_allclose(np.asarray(a.data), d - d[:, :4].mean(axis=1, keepdims=True),
                               atol=4 * float(np.finfo(np.float32).eps) * np.abs(d).max())
    b = subtract_background(m, 0.5)
    np.testing.assert_allclose(np.asarray(b.data), np.maximum(d - 0.5, 0))
    bg = m.with_data(0.25 * d)
    np.testing.assert_allclose(np.asarray(subtract_background(m, bg).data), 0.75 * d)
    other = nj.Measurement(m.scan, nj.TimeAxis(0.0, 0.01, 10), d)
    with pytest.raises(ValueError, match="same scan and time axis"):
        subtract_background(m, other)
    with pytest.raises(ValueError, match="broadcast"):
        subtract_background(m, np.ones(3))
    with pytest.raises(ValueError, match="background or bins"):
        subtract_background(m)


def test_remove_legs_integer_bins():
    pts = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])
    scan = nj.Scan.confocal(pts)
    dev = np.array([0.0, 0.0, -0.05])  # legs: 2 * 0.05 = 0.1 m and 2 * 0.502 = 1.00 m
    legs = 2 * np.linalg.norm(pts - dev, axis=1)
    data = np.zeros((2, 200))
    data[0, 3 + 10] = 1
    data[1, 7 + int(round(legs[1] / 0.01))] = 2
    m = nj.Measurement(scan, nj.TimeAxis(0.0, 0.01, 200), data)
    r = remove_legs(m, dev, dev, method="nearest")
    assert r.time.n_bins == 200 - int(np.ceil(legs.max() / 0.01))
    assert np.argmax(np.asarray(r.data)[0]) == 3 and np.argmax(np.asarray(r.data)[1]) == 7
    assert np.asarray(r.data).sum() == 3


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(-5, 12), min_size=1, max_size=6), st.integers(1, 10 ** 6))
def test_shift_bins_integer_shifts_are_exact(shifts, seed):
    data = np.random.default_rng(seed).random((len(shifts), 16))
    for method in ("linear", "nearest", "floor"):
        out = shift_bins(data, np.array(shifts, float), method=method)
        for p, s in enumerate(shifts):
            want = np.zeros(16)
            src = np.arange(16) + s
            ok = (src >= 0) & (src < 16)
            want[ok] = data[p, src[ok]]
            np.testing.assert_array_equal(out[p], want)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 6.0), st.integers(1, 10 ** 6))
def test_shift_bins_linear_conserves_counts(shift, seed):
    data = np.zeros((1, 32))
    data[0, 10:20] = np.random.default_rng(seed).random(10)
    out = shift_bins(data, [shift], method="linear")
    assert out.sum() == pytest.approx(data.sum())
    # the centre of mass moves by the shift
    k = np.arange(32)
    com = lambda a: (a * k).sum() / a.sum()  # noqa: E731
    assert com(out[0]) == pytest.approx(com(data[0]) - shift)
