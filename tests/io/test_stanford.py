"""Stanford LCT (data_s_u.mat) and f-k (synthetic files in the documented layout) readers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

import nlosjax as nj
from nlosjax.io import LCT_REFERENCE, C, FormatError, read_stanford_fk, read_stanford_lct

LCT = "stanford_lct/data_s_u.mat"


@pytest.mark.data
def test_lct_shapes_axes_and_time(shared_data):
    path = shared_data(LCT)
    m = nj.load(path)
    raw = scipy.io.loadmat(path)["rect_data"]
    assert m.metadata["format"] == "stanford_lct"
    assert m.scan.kind == "confocal" and m.scan.grid_shape == (64, 64)
    assert m.data.shape == (4096, 2048)
    assert float(m.time.t0) == 0.0
    assert float(m.time.bin_width) == pytest.approx(4e-12 * C)
    g = np.asarray(m.scan.sensor_points).reshape(64, 64, 3)
    # width = 0.35 is the HALF width: points at linspace(-0.35, 0.35, 64) along x and y
    np.testing.assert_allclose(g[:, 0, 0], np.linspace(-0.35, 0.35, 64))
    np.testing.assert_allclose(g[0, :, 1], np.linspace(-0.35, 0.35, 64))
    np.testing.assert_array_equal(g[..., 2], 0.0)
    # axes (x, y, t): pair (i, j) is rect_data[i, j, :]
    np.testing.assert_array_equal(np.asarray(m.grid_data()), raw)
    # rectified: the direct wall return peaks in the first bins at every point
    assert np.quantile(raw.argmax(axis=2), 0.95) < 5


@pytest.mark.data
def test_lct_reference_preprocessing(shared_data):
    path = shared_data(LCT)
    m = nj.load(path, **LCT_REFERENCE)
    raw = scipy.io.loadmat(path)["rect_data"].astype(np.float64)
    raw[:, :, :600] = 0
    want = raw.reshape(4096, 512, 4).sum(-1)
    assert m.data.shape == (4096, 512)
    assert float(m.time.bin_width) == pytest.approx(16e-12 * C)
    np.testing.assert_array_equal(np.asarray(m.data), want)
    assert np.all(np.asarray(m.data)[:, :150] == 0)
    assert "zeroed the first 600" in m.metadata["conversions"]


@pytest.mark.data
def test_lct_fbp_puts_letters_where_they_are(shared_data):
    """FBP of data_s_u.mat after the reference preprocessing, on a coarse 32x32x64 grid.

    In nlosjax's frame the "S" stands about 0.6 m from the wall at x ~ +0.05 m and the "U"
    about 1 m away at x ~ -0.15 m: the two letters are apart along x, the file's FIRST axis,
    and side by side in y. Swapping the file's x and y axes, losing the 4x binning (a wrong
    bin width) or the direct-return zeroing breaks these checks.
    """
    m = nj.load(shared_data(LCT), **LCT_REFERENCE)
    grid = nj.VolumeGrid([-0.35, -0.35, 0.4], [0.35, 0.35, 1.2], (32, 32, 64))
    vol = np.asarray(nj.reconstruct(m, grid, method="fbp").albedo)[1:-1, 1:-1, 1:-1]
    xs, ys, zs = (np.asarray(a)[1:-1] for a in grid.axes())
    X, Y = np.meshgrid(xs, ys, indexing="ij")

    def letter(z_lo, z_hi):
        sel = (zs >= z_lo) & (zs < z_hi)
        slab = vol[:, :, sel]
        mip = slab.max(axis=2)
        bright = mip > 0.5 * mip.max()
        depth = zs[sel][slab.argmax(axis=2)][bright]
        return X[bright], Y[bright], np.median(depth), mip.max()

    sx, sy, s_depth, s_peak = letter(0.45, 0.8)
    ux, uy, u_depth, u_peak = letter(0.85, 1.15)
    # the near letter is the brightest thing in the volume
    assert s_peak == pytest.approx(vol.max())
    assert 0.55 < s_depth < 0.75 and 0.9 < u_depth < 1.1
    assert -0.05 < sx.mean() < 0.12 and -0.05 < sy.mean() < 0.2
    assert np.ptp(sx) > 0.15 and np.ptp(sy) > 0.15  # a letter, not a speck
    assert ux.mean() < -0.1
    dx, dy = sx.mean() - ux.mean(), sy.mean() - uy.mean()
    assert dx > 0.15 and abs(dx) > 2 * abs(dy)


@pytest.mark.data
def test_lct_v73_copy(shared_data, tmp_path, write_mat73, assert_same_measurement):
    path = shared_data(LCT)
    raw = scipy.io.loadmat(path)
    p73 = tmp_path / "su_v73.mat"
    write_mat73(p73, {"rect_data": raw["rect_data"][:8, :16, :64], "width": 0.35})
    a = nj.load(p73)
    assert a.scan.grid_shape == (8, 16)
    np.testing.assert_array_equal(np.asarray(a.grid_data()), raw["rect_data"][:8, :16, :64])
    scipy.io.savemat(tmp_path / "su_v5.mat", {"rect_data": raw["rect_data"][:8, :16, :64],
                                              "width": 0.35})
    assert_same_measurement(nj.load(tmp_path / "su_v5.mat"), a, meta=False)


def test_lct_options_checked(tmp_path):
    scipy.io.savemat(tmp_path / "l.mat", {"rect_data": np.ones((2, 2, 8)), "width": 0.5})
    with pytest.raises(FormatError, match="bin_factor"):
        read_stanford_lct(tmp_path / "l.mat", bin_factor=0)
    with pytest.raises(FormatError, match="zero_bins"):
        read_stanford_lct(tmp_path / "l.mat", zero_bins=9)
    with pytest.raises(FormatError, match="bin_width_ps"):
        read_stanford_lct(tmp_path / "l.mat", bin_width_ps=-4)
    m = read_stanford_lct(tmp_path / "l.mat", bin_factor=3, width=0.25)
    assert m.time.n_bins == 2 and "dropped the last 2" in m.metadata["conversions"]
    assert float(np.asarray(m.scan.sensor_points)[:, 0].max()) == 0.25
    with pytest.raises(ValueError, match="does not take"):
        nj.load(tmp_path / "l.mat", tofgrid="x")


# -- f-k ------------------------------------------------------------------------------------
def _fk_files(tmp_path, n_y=3, n_x=4, n_t=40, tof_in_file=False):
    """meas (y, x, t) with one spike per point at bin 5 + 3*ix + iy after rectification, and
    a tofgrid (ps) whose floor(tofgrid / 32) is 2*iy + ix bins, with a fractional remainder."""
    meas = np.zeros((n_y, n_x, n_t))
    tof = np.zeros((n_y, n_x))
    for iy in range(n_y):
        for ix in range(n_x):
            shift = 2 * iy + ix
            tof[iy, ix] = 32.0 * shift + 10.0 * (ix % 2)
            meas[iy, ix, 5 + 3 * ix + iy + shift] = 100 + 10 * iy + ix
    d = {"meas": meas}
    if tof_in_file:
        d["tofgrid"] = tof
    scipy.io.savemat(tmp_path / "meas_10min.mat", d)
    scipy.io.savemat(tmp_path / "tof.mat", {"tofgrid": tof})
    return tmp_path / "meas_10min.mat", tmp_path / "tof.mat", meas, tof


@pytest.mark.parametrize("tof_in_file", [False, True])
def test_fk_rectify_transpose_and_units(tmp_path, tof_in_file):
    mp, tp, meas, tof = _fk_files(tmp_path, tof_in_file=tof_in_file)
    m = nj.load(mp, **({} if tof_in_file else {"tofgrid": tp}))
    assert m.metadata["format"] == "stanford_fk"
    assert m.scan.grid_shape == (4, 3)  # (N_x, N_y): the file's (y, x) axes transposed
    assert float(m.time.bin_width) == pytest.approx(32e-12 * C)
    max_shift = int(np.ceil((tof / 32).max()))
    assert m.time.n_bins == 40 - max_shift
    g = np.asarray(m.grid_data())
    pts = np.asarray(m.scan.sensor_points).reshape(4, 3, 3)
    np.testing.assert_allclose(pts[:, 0, 0], np.linspace(-1, 1, 4))  # 2 m wall
    np.testing.assert_allclose(pts[0, :, 1], np.linspace(-1, 1, 3))
    for ix in range(4):
        for iy in range(3):
            k = int(np.argmax(g[ix, iy]))
            assert k == 5 + 3 * ix + iy, (ix, iy)
            assert g[ix, iy, k] == 100 + 10 * iy + ix


def test_fk_reference_crop_and_linear_shift(tmp_path):
    mp, tp, meas, tof = _fk_files(tmp_path)
    m = read_stanford_fk(mp, tofgrid=tp, crop=20)
    assert m.time.n_bins == 20
    lin = read_stanford_fk(mp, tofgrid=tp, shift="linear")
    g = np.asarray(lin.grid_data())
    # ix = 1 has 10 ps (0.3125 bin) more delay than the floor shift removes: its spike is
    # split between two bins, counts conserved
    k = 5 + 3 * 1 + 0
    assert g[1, 0, k - 1] == pytest.approx(101 * 0.3125)
    assert g[1, 0, k] == pytest.approx(101 * 0.6875)
    assert g[1, 0].sum() == pytest.approx(101)


def test_fk_needs_tofgrid_or_rectified(tmp_path):
    mp, tp, meas, tof = _fk_files(tmp_path)
    with pytest.raises(FormatError, match="tofgrid") as e:
        nj.load(mp)
    assert str(mp) in str(e.value) and "rectified=True" in str(e.value)
    m = nj.load(mp, rectified=True)
    np.testing.assert_array_equal(np.asarray(m.grid_data()), meas.transpose(1, 0, 2))
    with pytest.raises(FormatError, match="tofgrid"):
        nj.load(mp, tofgrid=np.ones((2, 2)))
    with pytest.raises(FormatError, match="rectified"):
        nj.load(mp, tofgrid=tp, rectified=True)
    with pytest.raises(FormatError, match="calibration file"):
        nj.load(tp)


def test_fk_interactive_frames(tmp_path):
    frames = np.random.default_rng(1).random((3, 2, 2, 16))
    scipy.io.savemat(tmp_path / "meas_32.mat", {"meas": frames})
    with pytest.raises(FormatError, match="frame="):
        nj.load(tmp_path / "meas_32.mat", rectified=True)
    m = nj.load(tmp_path / "meas_32.mat", rectified=True, frame=2)
    np.testing.assert_array_equal(np.asarray(m.grid_data()),
                                  frames[2].transpose(1, 0, 2).astype(np.float32))
    with pytest.raises(FormatError, match="frame"):
        nj.load(tmp_path / "meas_32.mat", rectified=True, frame=3)
