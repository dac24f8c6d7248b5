"""Phasor-field datasets' .mat layout (``dataset`` struct, as tal reads it): synthetic files
written with scipy.io.savemat in the dataset's layout, read back into the nlosjax frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.io

import nlosjax as nj
from nlosjax.io import FormatError, detect_format, read_phasor_mat, suggested_grid

DT = 0.004  # m of path per bin
T0 = 0.02  # m, start of bin 0
N_T = 800
XS = np.linspace(-0.35, 0.35, 8)  # first wall coordinate (8 points)
VS = np.linspace(-0.25, 0.25, 6)  # second wall coordinate (6 points)

# per wall: the file's geometry and the frame mapping the reader must apply (wall on z' = 0,
# normal to +z', the file's up axis +z towards +y' where the wall is vertical)
WALLS = {
    # a vertical wall y = 0.3 facing -y, like the dataset: x' = x, y' = z, z' = 0.3 - y
    "y": {"point": lambda a, b: (a, 0.3, b), "normal": (0.0, -1.0, 0.0),
          "frame": lambda p: np.stack([p[..., 0], p[..., 2], 0.3 - p[..., 1]], axis=-1),
          "hidden": (0.05, -0.2, 0.1), "laser_origin": (0.4, -0.7, 0.1),
          "camera": (-0.1, 0.3, 0.05), "camera_device": (-0.2, -0.1, 0.1)},
    # the wall already on z = 0 facing +z: the identity
    "z": {"point": lambda a, b: (a, b, 0.0), "normal": (0.0, 0.0, 1.0),
          "frame": lambda p: np.asarray(p, np.float64),
          "hidden": (0.05, 0.1, 0.5), "laser_origin": (0.4, 0.1, 0.7),
          "camera": (-0.1, 0.05, 0.0), "camera_device": (-0.2, 0.1, 0.4)},
}


def _layout(wall="y", order="shuffled", *, jitter=0.0, camera_leg=False, seed=0):
    """The ``dataset`` struct (and top-level extras) of a one-point hidden scene.

    Laser points on an 8 x 6 lattice of the wall, listed in ``order`` ("shuffled", "ymajor"
    = second coordinate outer, or "xmajor"); one count per laser point at the bin of the FULL
    path |laserOrigin - l| + |x - l| + |x - c| (+ |camera_device - c| with ``camera_leg``).
    """
    w = WALLS[wall]
    rng = np.random.default_rng(seed)
    ab = [(a, b) for b in VS for a in XS] if order == "ymajor" else \
        [(a, b) for a in XS for b in VS]
    ab = np.array(ab, np.float64)
    if order == "shuffled":
        ab = ab[rng.permutation(len(ab))]
    if jitter:
        ab = ab + rng.uniform(-jitter, jitter, ab.shape)
    las = np.array([w["point"](a, b) for a, b in ab])  # (n_l, 3)
    x, o, c = (np.asarray(w[k], np.float64) for k in ("hidden", "laser_origin", "camera"))
    path = (np.linalg.norm(o - las, axis=1) + np.linalg.norm(x - las, axis=1)
            + np.linalg.norm(x - c))
    if camera_leg:
        path = path + np.linalg.norm(np.asarray(w["camera_device"]) - c)
    data = np.zeros((N_T, 1, len(las)))
    data[np.floor((path - T0) / DT).astype(int), 0, np.arange(len(las))] = 1.0
    ds = {"data": data, "t": float(N_T), "deltat": DT, "t0": T0, "laserPos": las.T,
          "laserNorm": np.tile(np.reshape(w["normal"], (3, 1)), (1, len(las))),
          "laserOrigin": np.reshape(o, (3, 1)), "cameraPos": np.reshape(c, (1, 3)),
          "cameraNormal": np.reshape(w["normal"], (1, 3))}
    return ds, las


def _write(tmp_path, ds, name="scene.mat", **top):
    p = tmp_path / name
    scipy.io.savemat(p, {"dataset": ds, **top})
    return p


def _check_paths(m, wall):
    """Every pair's rectified peak sits at |x' - l'| + |x' - s'| to within a bin."""
    x = WALLS[wall]["frame"](np.asarray(WALLS[wall]["hidden"]))
    lasers, sensors = np.asarray(m.scan.lasers), np.asarray(m.scan.sensors)
    want = np.linalg.norm(x - lasers, axis=1) + np.linalg.norm(x - sensors, axis=1)
    d = np.asarray(m.data)
    assert np.all(d.max(axis=1) > 0.4)  # every count survived the shift
    got = float(m.time.t0) + (d.argmax(axis=1) + 0.5) * float(m.time.bin_width)
    np.testing.assert_array_less(np.abs(got - want), 1.0001 * DT)
    return got - want


@pytest.mark.parametrize("wall,order", [("y", "shuffled"), ("z", "ymajor"), ("y", "xmajor")])
def test_frame_order_and_legs(tmp_path, wall, order):
    ds, las = _layout(wall, order)
    m = read_phasor_mat(_write(tmp_path, ds))
    w = WALLS[wall]
    assert m.metadata["format"] == "phasor_mat"
    # reciprocity: one laser (the SPAD point) and the 48 scanned points as sensors
    assert m.scan.kind == "exhaustive" and m.scan.n_lasers == 1 and m.scan.n_sensors == 48
    assert m.data.shape == (48, m.time.n_bins)
    np.testing.assert_allclose(np.asarray(m.scan.laser_points)[0],
                               w["frame"](np.asarray(w["camera"])), atol=1e-6)
    # the frame: the wall on z = 0, normals +z, the hidden point in front (z > 0)
    pts = np.asarray(m.scan.sensor_points, np.float64)
    np.testing.assert_array_equal(pts[:, 2], 0.0)
    np.testing.assert_allclose(np.asarray(m.scan.sensor_normals), np.tile([0, 0, 1.0], (48, 1)),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(m.scan.laser_normals), [[0, 0, 1.0]], atol=1e-6)
    assert w["frame"](np.asarray(w["hidden"]))[2] > 0.3
    # x'-major lattice with both coordinates increasing, whatever the file's order
    assert m.scan.grid_shape == (8, 6)
    g = pts.reshape(8, 6, 3)
    np.testing.assert_allclose(g[:, 0, 0], XS, atol=1e-6)
    np.testing.assert_allclose(g[0, :, 1], VS, atol=1e-6)
    # the points are the file's points moved into the frame (same set)
    want = w["frame"](las)
    key = np.lexsort((want[:, 1], want[:, 0]))
    np.testing.assert_allclose(pts, want[key], atol=1e-6)
    # time axis: t0 and deltat as metres; the bins every pair measured after the laser legs
    assert float(m.time.t0) == pytest.approx(T0) and float(m.time.bin_width) == pytest.approx(DT)
    legs = np.linalg.norm(las - np.asarray(w["laser_origin"]), axis=1)
    assert m.time.n_bins == N_T - int(np.ceil(legs.max() / DT))
    _check_paths(m, wall)  # data moved with its points, legs removed
    conv = m.metadata["conversions"]
    for word in ("reciprocity", "frame", "laserOrigin", "x'-major", "metres"):
        assert word in conv, word


def test_irregular_points_keep_file_order(tmp_path):
    ds, las = _layout("y", "shuffled", jitter=0.01)
    m = read_phasor_mat(_write(tmp_path, ds), keep_tail=True)
    assert m.scan.grid_shape is None and m.time.n_bins == N_T
    np.testing.assert_allclose(np.asarray(m.scan.sensor_points), WALLS["y"]["frame"](las),
                               atol=1e-6)
    _check_paths(m, "y")


def test_camera_position_removes_the_spad_leg(tmp_path):
    ds, _ = _layout("y", camera_leg=True)
    p = _write(tmp_path, ds)
    w = WALLS["y"]
    m = read_phasor_mat(p, camera_position=w["camera_device"], leg_shift="nearest")
    _check_paths(m, "y")
    leg = np.linalg.norm(np.subtract(w["camera_device"], w["camera"]))
    assert "camera_position" in m.metadata["conversions"]
    # without it (tal's reading) every peak is late by that leg
    plain = read_phasor_mat(p, keep_tail=True)
    x = w["frame"](np.asarray(w["hidden"]))
    want = (np.linalg.norm(x - np.asarray(plain.scan.lasers), axis=1)
            + np.linalg.norm(x - np.asarray(plain.scan.sensors), axis=1))
    got = T0 + (np.asarray(plain.data).argmax(axis=1) + 0.5) * DT
    np.testing.assert_allclose(got - want, leg, atol=1.0001 * DT)
    with pytest.raises(FormatError, match="camera_position") as e:
        read_phasor_mat(p, camera_position=[1.0, 2.0])
    assert e.value.field == "camera_position"


def test_suggested_volume_converted(tmp_path):
    ds, _ = _layout("y")
    p = _write(tmp_path, ds, minimalpos=np.array([[-0.3], [-0.4], [-0.2]]),
               maximalpos=np.array([[0.3], [0.0], [0.2]]), sampling_grid_spacing=0.05)
    m = read_phasor_mat(p)
    meta = m.metadata
    # voxel centres -0.3:0.05:0.3 (x), -0.2:0.05:0.2 (z -> y'), 0.3 - (0:-0.05:-0.4) (z')
    np.testing.assert_allclose(json.loads(meta["minimalpos"]), [-0.3, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(json.loads(meta["maximalpos"]), [0.3, 0.2, 0.7], atol=1e-12)
    assert float(meta["sampling_grid_spacing"]) == 0.05
    g = suggested_grid(m)
    assert tuple(g.shape) == (13, 9, 9)
    np.testing.assert_allclose(np.asarray(g.lo), [-0.325, -0.225, 0.275], atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.hi), [0.325, 0.225, 0.725], atol=1e-6)
    c = np.asarray(g.centers())
    np.testing.assert_allclose(c[0, 0, 0], [-0.3, -0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(c[-1, -1, -1], [0.3, 0.2, 0.7], atol=1e-6)
    assert "suggested volume" in meta["conversions"]
    assert "suggested_grid" not in read_phasor_mat(_write(tmp_path, ds, "b.mat")).metadata


def test_load_detects_the_format_v5_and_v73(tmp_path, write_mat73, assert_same_measurement):
    ds, _ = _layout("z", "ymajor")
    p = _write(tmp_path, ds)
    assert detect_format(p) == "phasor_mat"
    m = nj.load(p)
    assert_same_measurement(m, read_phasor_mat(p))
    p73 = tmp_path / "scene_v73.mat"
    write_mat73(p73, {"dataset": ds})
    assert detect_format(p73) == "phasor_mat"
    assert_same_measurement(nj.load(p73), m, meta=False)
    with pytest.raises(ValueError, match="does not take"):
        nj.load(p, channel=1)


def test_backprojection_finds_the_hidden_point(tmp_path):
    ds, _ = _layout("y")
    m = nj.load(_write(tmp_path, ds))
    x = WALLS["y"]["frame"](np.asarray(WALLS["y"]["hidden"]))
    h = 0.04
    grid = nj.VolumeGrid(x - 4.5 * h, x + 4.5 * h, (9, 9, 9))  # x at the centre of voxel 4
    vol = np.asarray(nj.backproject(m, grid, falloff=False, interp="linear"))
    peak = np.unravel_index(np.argmax(vol), vol.shape)
    assert np.max(np.abs(np.subtract(peak, 4))) <= 1, peak


def _mutations():
    """(name, change to the struct / top level / keywords, the field the error must name)."""
    def ds_set(key, value):
        return lambda ds, top, kw: ds.__setitem__(key, value)

    def ds_del(key):
        return lambda ds, top, kw: ds.pop(key)

    def nonplanar(ds, top, kw):
        las = ds["laserPos"].copy()
        las[1, 5] += 0.05  # one point 5 cm off the wall y = 0.3
        ds["laserPos"] = las

    def bent_normals(ds, top, kw):
        n = ds["laserNorm"].copy()
        n[:, :10] = np.array([[0.3], [-0.95], [0.0]])
        ds["laserNorm"] = n

    def nan(key, index):
        def f(ds, top, kw):
            a = np.array(ds[key], np.float64)
            a[index] = np.nan
            ds[key] = a
        return f

    return [
        ("missing_laserOrigin", ds_del("laserOrigin"), "dataset.laserOrigin"),
        ("missing_t0", ds_del("t0"), "dataset.t0"),
        ("empty_cameraPos", ds_set("cameraPos", np.zeros((0, 0))), "dataset.cameraPos"),
        ("two_spad_points", lambda ds, top, kw: ds.__setitem__(
            "data", np.repeat(ds["data"], 2, axis=1)), "dataset.data"),
        ("data_2d", lambda ds, top, kw: ds.__setitem__("data", ds["data"][:, 0]),
         "dataset.data"),
        ("t_mismatch", ds_set("t", float(N_T - 1)), "dataset.t"),
        ("t_vector", ds_set("t", np.arange(N_T) * DT), "dataset.t"),
        ("laserPos_shape", lambda ds, top, kw: ds.__setitem__(
            "laserPos", ds["laserPos"][:, :-1]), "dataset.laserPos"),
        ("laserNorm_shape", ds_set("laserNorm", np.ones((2, 48))), "dataset.laserNorm"),
        ("laserOrigin_2vec", ds_set("laserOrigin", np.array([1.0, 2.0])),
         "dataset.laserOrigin"),
        ("cameraNormal_4vec", ds_set("cameraNormal", np.ones(4)), "dataset.cameraNormal"),
        ("cameraNormal_backwards", ds_set("cameraNormal", np.array([0.0, 1.0, 0.0])),
         "dataset.cameraNormal"),
        ("nan_data", nan("data", (3, 0, 2)), "dataset.data"),
        ("nan_laserPos", nan("laserPos", (0, 7)), "dataset.laserPos"),
        ("inf_t0", ds_set("t0", np.inf), "dataset.t0"),
        ("deltat_zero", ds_set("deltat", 0.0), "dataset.deltat"),
        ("deltat_negative", ds_set("deltat", -DT), "dataset.deltat"),
        ("deltat_seconds", ds_set("deltat", 4e-12), "dataset.deltat"),
        ("nonplanar", nonplanar, "dataset.laserPos"),
        ("normals_differ", bent_normals, "dataset.laserNorm"),
        ("camera_off_wall", ds_set("cameraPos", np.array([0.0, 0.1, 0.0])),
         "dataset.cameraPos"),
        ("legs_exceed_window", ds_set("laserOrigin", np.array([0.0, -30.0, 0.0])),
         "dataset.laserOrigin"),
        ("half_volume", lambda ds, top, kw: top.__setitem__("minimalpos", np.zeros(3)),
         "maximalpos"),
        ("bad_spacing", lambda ds, top, kw: top.update(
            minimalpos=np.zeros(3), maximalpos=np.ones(3), sampling_grid_spacing=-1.0),
         "sampling_grid_spacing"),
        ("leg_shift", lambda ds, top, kw: kw.__setitem__("leg_shift", "cubic"), "leg_shift"),
    ]


MUTATIONS = _mutations()


@pytest.mark.parametrize("change,field", [m[1:] for m in MUTATIONS],
                         ids=[m[0] for m in MUTATIONS])
def test_format_errors_name_the_field(tmp_path, change, field):
    ds, _ = _layout("y", "xmajor")
    top, kw = {}, {}
    change(ds, top, kw)
    p = _write(tmp_path, ds, **top)
    with pytest.raises(FormatError) as e:
        read_phasor_mat(p, **kw)
    assert e.value.field == field, str(e.value)
    assert field in str(e.value)


def test_missing_dataset_and_not_a_struct(tmp_path):
    p = tmp_path / "other.mat"
    scipy.io.savemat(p, {"dataset_x": np.ones(3)})
    with pytest.raises(FormatError, match="dataset") as e:
        read_phasor_mat(p)
    assert e.value.field == "dataset" and "dataset_x" in str(e.value)
    scipy.io.savemat(p, {"dataset": np.ones(3)})
    with pytest.raises(FormatError, match="struct") as e:
        read_phasor_mat(p)
    assert e.value.field == "dataset"
