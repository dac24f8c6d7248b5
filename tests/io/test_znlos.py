"""ZNLOS HDF5: the T render (frame, legs, axis order), a synthetic 5D render, errors."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.io import FormatError, read_znlos
from nlosjax.io._common import shift_bins

T = "znlos/T_confocal_64x64.hdf5"


@pytest.mark.data
def test_wall_on_z0_and_object_in_front(shared_data):
    m = nj.load(shared_data(T))
    assert m.metadata["format"] == "znlos" and m.metadata["channel"] == "[1]"
    assert m.scan.kind == "confocal" and m.scan.grid_shape == (64, 64)
    pts = np.asarray(m.scan.sensor_points)
    np.testing.assert_array_equal(pts[:, 2], 0.0)
    np.testing.assert_allclose(np.asarray(m.scan.sensor_normals), np.tile([0, 0, 1.0],
                                                                          (4096, 1)))
    g = pts.reshape(64, 64, 3)
    # x-major: the dataset's x is x, its z (up) is y; 0.6 m between the outer points
    np.testing.assert_allclose(g[:, 0, 0], np.linspace(-0.3, 0.3, 64), atol=1e-5)
    np.testing.assert_allclose(g[0, :, 1], np.linspace(-0.3, 0.3, 64), atol=1e-5)
    assert float(m.time.bin_width) == float(np.float32(0.0025)) and float(m.time.t0) == 0.0
    # legs of 0.25 .. 0.88 m removed: 1024 - ceil(0.8846 / 0.0025) bins measured everywhere
    assert m.time.n_bins == 1024 - 354
    # the hidden T (the dataset's y = -0.5) now lies in front of the wall, z ~ +0.5
    d = np.asarray(m.data)
    first = np.argmax(d > 0.05 * d.max(), axis=1)[d.max(axis=1) > 0.05 * d.max()]
    z_first = (first.min() + 0.5) * 0.0025 / 2
    assert 0.45 < z_first < 0.52


@pytest.mark.data
def test_pair_order_and_leg_removal(shared_data):
    path = shared_data(T)
    m = read_znlos(path)
    with h5py.File(path) as f:
        raw = f["data"][:, 1]  # (t, grid b, grid a)
        cam = f["cameraGridPositions"][()].T
        las = f["laserGridPositions"][()].T
        dev = f["cameraPosition"][()].ravel()
    for ia, ib in [(10, 50), (63, 0), (31, 32)]:
        p_file = ib * 64 + ia  # positions: first coordinate fastest
        legs = np.linalg.norm(cam[p_file] - dev) + np.linalg.norm(las[p_file] - dev)
        want = shift_bins(raw[:, ib, ia][None].astype(np.float64), [legs / 0.0025])[0]
        p = ia * 64 + ib  # nlosjax pair: x-major
        np.testing.assert_allclose(np.asarray(m.data)[p], want[: m.time.n_bins], rtol=1e-6)
        np.testing.assert_allclose(np.asarray(m.scan.sensor_points)[p, :2],
                                   [cam[p_file, 0], cam[p_file, 2]], atol=1e-6)


@pytest.mark.data
def test_channels(shared_data):
    path = shared_data(T)

    def total(channel):
        return float(np.asarray(read_znlos(path, channel=channel, keep_tail=True).data).sum())

    one, two, both = total(1), total(2), total([1, 2])
    assert both == pytest.approx(one + two, rel=1e-6) and two > 0
    everything = read_znlos(path, channel="all", keep_tail=True)
    assert everything.time.n_bins == 1024
    assert float(np.asarray(everything.data).sum()) > both
    assert "summed" in everything.metadata["conversions"]
    for bad in (6, -1, "direct", [], True):
        with pytest.raises(FormatError, match="channel"):
            read_znlos(path, channel=bad)


@pytest.mark.data
def test_fbp_shows_an_upright_t(shared_data):
    """The T's bar is wide at the top (+y, the dataset's up axis), its stem narrow below."""
    m = nj.load(shared_data(T))
    grid = nj.VolumeGrid([-0.3, -0.3, 0.35], [0.3, 0.3, 0.65], (32, 32, 24))
    vol = np.asarray(nj.reconstruct(m, grid, method="fbp").albedo)[1:-1, 1:-1, 1:-1]
    xs, ys, zs = (np.asarray(a)[1:-1] for a in grid.axes())
    mip = vol.max(axis=2)
    bright = mip > 0.5 * mip.max()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    bar = bright & (Y > 0.12) & (Y < 0.22)
    stem = bright & (Y > -0.15) & (Y < 0.05)
    assert np.ptp(X[bar]) > 0.25  # the bar spans ~0.34 m
    assert np.all(np.abs(X[stem]) < 0.06)  # the stem is ~0.05 m wide around x = 0
    assert stem.sum() >= 5
    assert 0.44 < np.median(zs[vol.argmax(axis=2)][bright]) < 0.52


def _znlos_5d(path, n_t=120):
    """A 5D render (t, bounce, s_b, s_a, l_b, l_a) on the wall y = 0, spike at a known bin."""
    sa, sb, la, lb = 3, 2, 2, 1
    rng = np.random.default_rng(3)

    def grid(na, nb):
        a, b = np.meshgrid(np.linspace(-0.2, 0.2, na), np.linspace(-0.1, 0.1, nb))
        return np.stack([a.ravel(), np.zeros(a.size), b.ravel()])  # (3, n), a fastest

    cam, las = grid(sa, sb), grid(la, lb)
    dev = np.array([0.0, -0.3, 0.0])
    data = np.zeros((n_t, 2, sb, sa, lb, la), np.float32)
    truth = {}
    for ib in range(sb):
        for ia in range(sa):
            for jb in range(lb):
                for ja in range(la):
                    k = int(rng.integers(5, 30))
                    legs = (np.linalg.norm(cam[:, ib * sa + ia] - dev)
                            + np.linalg.norm(las[:, jb * la + ja] - dev))
                    data[k + int(round(legs / 0.01)), 1, ib, ia, jb, ja] = 1.0
                    truth[(ja, jb, ia, ib)] = k
    with h5py.File(path, "w") as f:
        f["data"] = data
        f["deltaT"] = 0.01
        f["t0"] = 0
        f["isConfocal"] = np.array([0])
        f["cameraGridPositions"], f["laserGridPositions"] = cam, las
        f["cameraGridNormals"] = np.tile([[0.0], [-1.0], [0.0]], (1, cam.shape[1]))
        f["cameraPosition"] = dev.reshape(3, 1)
        f["laserPosition"] = dev.reshape(3, 1)
    return truth


def test_5d_render_laser_major(tmp_path):
    truth = _znlos_5d(tmp_path / "z5.hdf5")
    m = read_znlos(tmp_path / "z5.hdf5", leg_shift="nearest")
    assert m.scan.kind == "exhaustive" and m.scan.grid_shape == (2, 1, 3, 2)
    g = np.asarray(m.grid_data())
    lasers = np.asarray(m.scan.laser_points).reshape(2, 1, 3)
    sensors = np.asarray(m.scan.sensor_points).reshape(3, 2, 3)
    np.testing.assert_allclose(lasers[:, 0, 0], [-0.2, 0.2])
    np.testing.assert_allclose(sensors[:, 0, 0], [-0.2, 0.0, 0.2])
    np.testing.assert_allclose(sensors[0, :, 1], [-0.1, 0.1])  # the dataset's z is y
    for (ja, jb, ia, ib), k in truth.items():
        assert int(np.argmax(g[ja, jb, ia, ib])) == k


@pytest.mark.parametrize("edit, field", [
    (lambda f: f.__delitem__("deltaT"), "deltaT"),
    (lambda f: f["data"].__setitem__((3, 1, 0, 0, 0, 0), np.nan), "data"),
    (lambda f: f["isConfocal"].__setitem__(0, 1), "isConfocal"),
    (lambda f: f["cameraGridNormals"].__setitem__((2, 0), 0.9), "cameraGridNormals"),
    (lambda f: f.__delitem__("cameraPosition"), "cameraPosition"),
    (lambda f: (f.__delitem__("cameraGridPositions"),
                f.create_dataset("cameraGridPositions", data=np.zeros((3, 5)))),
     "cameraGridPositions"),
])
def test_bad_znlos_fields(tmp_path, edit, field):
    p = tmp_path / "bad.hdf5"
    _znlos_5d(p)
    with h5py.File(p, "a") as f:
        edit(f)
    with pytest.raises(FormatError) as e:
        nj.load(p)
    assert e.value.field == field and str(p) in str(e.value)
