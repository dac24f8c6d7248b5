"""OpenEXR stacks: exact round trips, the image orientation, foreign stacks and their keywords."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

import nlosjax as nj
from nlosjax.io import C, FormatError, read_exr, write_exr


@pytest.mark.parametrize("layout", ["frames", "streak"])
@pytest.mark.parametrize("multipart", [False, True])
@pytest.mark.parametrize("name", ["confocal_grid", "single_grid", "pairs_grid"])
def test_round_trip(tmp_path, make_measurement, assert_same_measurement, layout, multipart,
                    name):
    m = make_measurement(name, dtype=np.float32)
    p = tmp_path / ("stack.exr" if multipart else "stack")
    write_exr(p, m, layout=layout, multipart=multipart)
    back = nj.load(p)
    assert_same_measurement(m, back)
    if not multipart:
        n = m.time.n_bins if layout == "frames" else m.scan.grid_shape[1]
        assert len(list(p.glob("*.exr"))) == n


def test_float64_data_comes_back_as_float32(tmp_path, make_measurement):
    m = make_measurement("confocal_grid", dtype=np.float64)
    back = nj.load(write_exr(tmp_path / "s", m))
    np.testing.assert_array_equal(np.asarray(back.data), np.asarray(m.data).astype(np.float32))


def _foreign_frames(folder, n_x=4, n_y=3, n_t=6, hot=((2, 1, 0), (5, 0, 3)), rgb=False):
    """Frames with one hot pixel each: (bin k, image row r, image column c)."""
    folder.mkdir()
    for k in range(n_t):
        img = np.zeros((n_y, n_x), np.float32)
        for kk, r, c in hot:
            if kk == k:
                img[r, c] = 10.0 + k
        chans = {"R": img, "G": 2 * img, "B": 0 * img} if rgb else {"Y": img}
        OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, chans).write(
            str(folder / f"render_{k}.exr"))


def test_foreign_frames_orientation_and_keywords(tmp_path):
    _foreign_frames(tmp_path / "f")
    kw = dict(layout="frames", t0=0.1, bin_width_ps=10.0, wall_width=1.2, rectified=True)
    m = read_exr(tmp_path / "f", **kw)
    assert m.scan.kind == "confocal" and m.scan.grid_shape == (4, 3)
    assert float(m.time.bin_width) == pytest.approx(10e-12 * C) and m.time.n_bins == 6
    g = np.asarray(m.grid_data())
    # image column c is x index c; image row r is y index n_y - 1 - r (top row = highest y)
    assert g[0, 3 - 1 - 1, 2] == 12.0 and g[3, 3 - 1 - 0, 5] == 15.0
    assert g.sum() == 27.0
    pts = np.asarray(m.scan.sensor_points).reshape(4, 3, 3)
    assert pts[0, 0, 0] < pts[1, 0, 0] and pts[0, 0, 1] < pts[0, 1, 1]
    np.testing.assert_allclose(pts[:, 0, 0], [-0.45, -0.15, 0.15, 0.45])  # pixel centres
    for missing in ("layout", "t0", "wall_width", "rectified"):
        with pytest.raises(FormatError) as e:
            read_exr(tmp_path / "f", **{k: v for k, v in kw.items() if k != missing})
        assert e.value.field == missing
    with pytest.raises(FormatError, match="bin_width"):
        read_exr(tmp_path / "f", **kw, bin_width=0.003)


def test_foreign_streaks_and_single_laser(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    n_x, n_y, n_t = 4, 2, 5
    for j in range(n_y):
        img = np.zeros((n_t, n_x), np.float32)  # rows = time bins, columns = x
        img[j + 1, 3] = 7.0 + j
        OpenEXR.File({}, {"Y": img}).write(str(folder / f"row{j:03d}.exr"))
    m = read_exr(folder, layout="streak", t0=0.0, bin_width=0.01, wall_width=(1.0, 0.5),
                 laser=[0.1, 0.0, 0.0], rectified=True)
    assert m.scan.kind == "exhaustive" and m.scan.n_lasers == 1
    g = np.asarray(m.grid_data())
    # streak slice j is image row j of the frames: y index n_y - 1 - j
    assert g[3, 1, 1] == 7.0 and g[3, 0, 2] == 8.0 and g.sum() == 15.0


def test_channels_and_legs(tmp_path):
    _foreign_frames(tmp_path / "rgb", rgb=True)
    kw = dict(layout="frames", t0=0.0, bin_width=0.01, wall_width=1.0, rectified=True)
    with pytest.raises(FormatError, match="channel") as e:
        read_exr(tmp_path / "rgb", **kw)
    assert "['B', 'G', 'R']" in str(e.value)
    g = np.asarray(read_exr(tmp_path / "rgb", channel="G", **kw).grid_data())
    assert g.sum() == 54.0
    s = np.asarray(read_exr(tmp_path / "rgb", channel="sum", **kw).grid_data())
    assert s.sum() == 81.0
    kw.update(rectified=False, wall_width=0.1, bin_width=0.05)
    with pytest.raises(FormatError, match="laser_position"):
        read_exr(tmp_path / "rgb", channel="R", **kw)
    m = read_exr(tmp_path / "rgb", channel="R", laser_position=[0, 0, -0.005],
                 sensor_position=[0, 0, -0.005], leg_shift="nearest", **kw)
    assert "removed device-to-wall legs" in m.metadata["conversions"]
    assert m.time.n_bins < 6


def test_write_refusals(tmp_path, make_measurement):
    with pytest.raises(ValueError, match="grid_shape"):
        write_exr(tmp_path / "a", make_measurement("confocal_list"))
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    with pytest.raises(ValueError, match="exists"):
        write_exr(tmp_path / "full", make_measurement("confocal_grid"))
    with pytest.raises(ValueError, match="layout"):
        write_exr(tmp_path / "b", make_measurement("confocal_grid"), layout="video")


def test_bad_stacks(tmp_path, make_measurement):
    _foreign_frames(tmp_path / "f")
    (tmp_path / "f" / "render_x.exr").write_bytes((tmp_path / "f" / "render_0.exr").read_bytes())
    kw = dict(layout="frames", t0=0.0, bin_width=0.01, wall_width=1.0, rectified=True)
    with pytest.raises(FormatError, match="index"):
        read_exr(tmp_path / "f", **kw)
    (tmp_path / "f" / "render_x.exr").unlink()
    OpenEXR.File({}, {"Y": np.zeros((2, 2), np.float32)}).write(str(tmp_path / "f" /
                                                                     "render_9.exr"))
    with pytest.raises(FormatError, match="shape"):
        read_exr(tmp_path / "f", **kw)
    # a slice of an nlosjax stack gone missing
    p = write_exr(tmp_path / "own", make_measurement("confocal_grid"))
    sorted(p.glob("*.exr"))[-1].unlink()
    with pytest.raises(FormatError, match="slices"):
        nj.load(p)
