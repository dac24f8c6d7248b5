"""Fixtures of the io tests: small synthetic captures, a MAT v7.3 writer, exact comparison."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj


def _write_mat73(path, variables: dict):
    """Write ``variables`` the way MATLAB's ``save -v7.3`` does (enough for the readers).

    A 512-byte user block with the MAT text header, then HDF5: every array stored with its axes
    reversed (MATLAB is column-major) and a ``MATLAB_class`` attribute; structs as groups;
    strings as uint16 char arrays; scalars and vectors at least 2-D.
    """
    import h5py

    def mclass(a):
        if a.dtype == np.bool_:
            return "logical"
        return {"f": {4: "single", 8: "double"}, "i": {1: "int8", 2: "int16", 4: "int32",
                                                        8: "int64"},
                "u": {1: "uint8", 2: "uint16", 4: "uint32", 8: "uint64"}}[a.dtype.kind][
            a.dtype.itemsize]

    def put(group, name, value):
        if isinstance(value, dict):
            g = group.create_group(name)
            g.attrs["MATLAB_class"] = np.bytes_("struct")
            for k, v in value.items():
                put(g, k, v)
            return
        if isinstance(value, str):
            arr = np.array([ord(c) for c in value], np.uint16).reshape(1, -1)
            ds = group.create_dataset(name, data=arr.T)
            ds.attrs["MATLAB_class"] = np.bytes_("char")
            ds.attrs["MATLAB_int_decode"] = np.int32(2)
            return
        arr = np.asarray(value)
        if arr.dtype == np.uint8 and arr.ndim == 0:
            arr = arr.astype(np.float64)
        if arr.ndim < 2:
            arr = arr.reshape((1,) * (2 - arr.ndim) + arr.shape)
        ds = group.create_dataset(name, data=np.ascontiguousarray(arr.T))
        ds.attrs["MATLAB_class"] = np.bytes_(mclass(arr))

    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in variables.items():
            put(f, k, v)
    head = (b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 "
            b"HDF5 schema 1.00 .").ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM"
    with open(path, "r+b") as f:
        f.write(head.ljust(512, b"\x00"))


@pytest.fixture
def write_mat73():
    """``write_mat73(path, {name: value})``: a MATLAB v7.3 (HDF5) .mat file."""
    return _write_mat73


def _assert_same(a: nj.Measurement, b: nj.Measurement, *, dtype=True, meta=True):
    assert a.scan.kind == b.scan.kind
    assert a.scan.grid_shape == b.scan.grid_shape
    for f in ("laser_points", "sensor_points", "laser_normals", "sensor_normals"):
        x, y = getattr(a.scan, f), getattr(b.scan, f)
        assert (x is None) == (y is None), f
        if x is not None:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f)
    assert float(a.time.t0) == float(b.time.t0)
    assert float(a.time.bin_width) == float(b.time.bin_width)
    assert a.time.n_bins == b.time.n_bins
    np.testing.assert_array_equal(np.asarray(a.data), np.asarray(b.data))
    if dtype:
        assert a.data.dtype == b.data.dtype
    if meta:
        assert a.metadata == b.metadata


@pytest.fixture
def assert_same_measurement():
    """Exact equality of two Measurements (scan, time axis, data, metadata)."""
    return _assert_same


def _scans():
    g = nj.Scan.grid((0.01, -0.02), 0.5, (3, 4))
    tilt = np.tile([0.1, 0.2, 0.97], (12, 1))
    return {
        "confocal_grid": nj.Scan.confocal(g, tilt, grid_shape=(3, 4)),
        "confocal_list": nj.Scan.confocal(g),
        "single_grid": nj.Scan.single_laser(np.array([0.1, 0.0, 0.0]), g, grid_shape=(3, 4)),
        "single_list": nj.Scan.single_laser(np.array([0.1, 0.0, 0.0]), g),
        "exhaustive_grid": nj.Scan.exhaustive(nj.Scan.grid((0, 0), 0.2, (2, 1)), g,
                                              grid_shape=(2, 1, 3, 4)),
        "exhaustive_list": nj.Scan.exhaustive(g[:5], g),
        "exhaustive_other_shape": nj.Scan.exhaustive(g[:2], g[:6], grid_shape=(2, 6)),
        "pairs_grid": nj.Scan.pairs(g[::-1], g, grid_shape=(3, 4)),
        "pairs_list": nj.Scan.pairs(g[::-1], g),
        "pairs_coincident": nj.Scan.pairs(g, g),
    }


SCAN_NAMES = tuple(_scans())


@pytest.fixture(params=SCAN_NAMES)
def scan_name(request):
    """Every scan pattern of :func:`make_measurement` in turn."""
    return request.param


@pytest.fixture
def make_measurement():
    """``make_measurement(name, dtype=float64, n_bins=7, seed=0)`` over :data:`SCAN_NAMES`."""

    def make(name="confocal_grid", dtype=np.float64, n_bins=7, seed=0):
        s = _scans()[name]
        rng = np.random.default_rng(seed)
        data = rng.random((s.n_pairs, n_bins)).astype(dtype)
        return nj.Measurement(s, nj.TimeAxis(0.1234567, 0.0123456789, n_bins), data,
                              {"source_file": "synthetic", "note": "a b; c"})

    return make
