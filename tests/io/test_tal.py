"""tal HDF5: the Z scene, exact save/load round trips, tal compatibility, legs, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
import yaml

import nlosjax as nj
from nlosjax.io import FormatError, read_tal, save
from nlosjax.io.tal import H_FORMATS, TAL_FIELDS

Z = "tal/Z-scene.hdf5"


def _first_bins(m):
    d = np.asarray(m.data)
    first = np.argmax(d > 0, axis=1)
    return np.where(d.max(axis=1) > 0, first, -1)


def _mesh_distances(shared_data, pts):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(shared_data("tal/Z.obj"), force="mesh")
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts)
    return mesh, dist


@pytest.mark.data
def test_z_scene_fields(shared_data):
    m = nj.load(shared_data(Z))
    assert m.metadata["format"] == "tal" and m.metadata["H_format"] == "T_Sx_Sy"
    assert m.scan.kind == "confocal" and m.scan.grid_shape == (32, 32)
    assert m.data.shape == (1024, 256)
    # the file's values rounded to float32 (the default dtype), exactly
    assert float(m.time.bin_width) == float(np.float32(0.05)) and m.time.n_bins == 256
    # t_start = 0 is the centre of bin 0
    assert float(m.time.t0) == float(np.float32(-0.025))
    # pixel centres of a 2 m x 2 m wall in z = 0, x-major
    np.testing.assert_allclose(np.asarray(m.scan.sensor_points), nj.Scan.grid((0, 0), 2.0,
                                                                               (32, 32)),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(m.scan.sensor_normals), np.tile([0, 0, 1.0],
                                                                          (1024, 1)))
    with h5py.File(shared_data(Z)) as f:
        np.testing.assert_array_equal(np.asarray(m.grid_data()),
                                      f["H"][()].transpose(1, 2, 0))
    assert "Z.obj" in m.metadata["scene_info"]


@pytest.mark.data
def test_z_scene_first_returns_match_mesh(shared_data):
    """The first non-zero bin of every pixel holds the round trip to the nearest point of
    Z.obj (front face at z = 0.496 m): bin 20 in front of the letter."""
    m = nj.load(shared_data(Z))
    pts = np.asarray(m.scan.sensor_points)
    _, dist = _mesh_distances(shared_data, pts)
    first = _first_bins(m)
    lit = first >= 0
    pred = np.floor((2 * dist - float(m.time.t0)) / float(m.time.bin_width)).astype(int)
    assert np.mean(pred[lit] == first[lit]) > 0.95
    front = dist < 0.4961
    assert front.sum() > 20 and np.all(first[front] == 20)
    # reading t_start as the start of bin 0 (tal.reconstruct.bp's indexing) fits far worse
    ms = read_tal(shared_data(Z), t_start_convention="start")
    assert float(ms.time.t0) == 0.0
    pred_s = np.floor((2 * dist - 0.0) / 0.05).astype(int)
    assert np.mean(pred_s[lit] == first[lit]) < 0.6


@pytest.mark.data
def test_z_scene_fbp_smoke(shared_data):
    m = nj.load(shared_data(Z))
    grid = nj.VolumeGrid([-1, -1, 0.3], [1, 1, 0.8], (32, 32, 20))
    vol = np.asarray(nj.reconstruct(m, grid, method="fbp").albedo)[:, :, 1:-1]
    xs, ys, zs = (np.asarray(a) for a in grid.axes())
    zs = zs[1:-1]
    mesh, _ = _mesh_distances(shared_data, np.zeros((1, 3)))
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    origins = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], -1)
    inside = mesh.ray.intersects_any(origins, np.tile([0, 0, 1.0], (X.size, 1)))
    inside = inside.reshape(X.shape)
    mip = vol.max(axis=2)
    top = mip >= np.quantile(mip, 0.98)
    # the letter covers ~5 % of the wall; most of the brightest MIP pixels fall on it
    assert inside.mean() < 0.06
    assert (top & inside).sum() / top.sum() > 0.5
    assert 0.45 < np.median(zs[vol.argmax(axis=2)][top]) < 0.55


def test_round_trip_exact(tmp_path, make_measurement, assert_same_measurement, scan_name):
    for dtype in (np.float64, np.float32):
        m = make_measurement(scan_name, dtype=dtype)
        p = save(tmp_path / f"{scan_name}.hdf5", m)
        back = nj.load(p)
        assert_same_measurement(m, back)


def test_written_file_is_tal_shaped(tmp_path, make_measurement):
    m = make_measurement("confocal_grid")
    p = save(tmp_path / "c.hdf5", m)
    with h5py.File(p) as f:
        assert set(f.keys()) <= set(TAL_FIELDS)  # tal refuses any other root dataset
        assert h5py.check_enum_dtype(f["H_format"].dtype) == H_FORMATS
        assert int(f["H_format"][0]) == H_FORMATS["T_Sx_Sy"]
        assert f["H"].shape == (7, 3, 4)
        np.testing.assert_array_equal(f["H"][()], np.asarray(m.data).T.reshape(7, 3, 4))
        assert f["sensor_grid_xyz"].shape == (3, 4, 3)
        assert float(f["t_start"][()]) == pytest.approx(0.1234567 + 0.0123456789 / 2)
        assert bool(f["t_accounts_first_and_last_bounces"][()]) is False
        info = yaml.safe_load(f["scene_info"][()])
        assert info["nlosjax"]["metadata"]["note"] == "a b; c"
        assert f.attrs["nlosjax_kind"] == "confocal"
    # written with the "start" convention, t_start is t0 and still reads back exactly
    p2 = save(tmp_path / "s.hdf5", m, t_start_convention="start")
    with h5py.File(p2) as f:  # the float32 t0 of m, exactly
        assert float(f["t_start"][()]) == float(np.float32(0.1234567))
    assert float(nj.load(p2).time.t0) == float(np.float32(0.1234567))


def _tal_file(path, H, hfmt, s_grid, l_grid, **extra):
    with h5py.File(path, "w") as f:
        f["H"] = H
        f["H_format"] = np.array([hfmt], np.int32)
        f["sensor_grid_xyz"] = s_grid
        f["laser_grid_xyz"] = l_grid
        for who, g in (("sensor", s_grid), ("laser", l_grid)):
            f[f"{who}_grid_normals"] = np.broadcast_to([0.0, 0.0, 1.0], np.shape(g))
        f["delta_t"] = 0.01
        f["t_start"] = 0.0
        f["t_accounts_first_and_last_bounces"] = extra.pop("legs", False)
        for k, v in extra.items():
            f[k] = v


def test_foreign_layouts(tmp_path):
    rng = np.random.default_rng(0)
    g = nj.Scan.grid((0, 0), 1.0, (3, 2)).reshape(3, 2, 3)
    one = np.array([[0.2, 0.1, 0.0]])
    # T_Sx_Sy with one laser point
    H = rng.random((5, 3, 2))
    _tal_file(tmp_path / "a.h5", H, 1, g, one)
    m = nj.load(tmp_path / "a.h5")
    assert m.scan.kind == "exhaustive" and m.scan.n_lasers == 1 and m.scan.grid_shape == (3, 2)
    np.testing.assert_array_equal(np.asarray(m.data), H.reshape(5, 6).T.astype(np.float32))
    # T_Sx_Sy with the grid's first axis along y: reordered to x-major pairs
    gt = g.transpose(1, 0, 2)
    Ht = H.transpose(0, 2, 1)
    _tal_file(tmp_path / "b.h5", Ht, 1, gt, gt)
    mb = nj.load(tmp_path / "b.h5")
    assert mb.scan.kind == "confocal" and mb.scan.grid_shape == (3, 2)
    np.testing.assert_array_equal(np.asarray(mb.data), H.reshape(5, 6).T.astype(np.float32))
    np.testing.assert_allclose(np.asarray(mb.scan.sensor_points), g.reshape(-1, 3))
    # T_Lx_Ly_Sx_Sy
    H5 = rng.random((4, 2, 1, 3, 2))
    lg = np.array([[[0.1, 0, 0]], [[-0.1, 0, 0]]])
    _tal_file(tmp_path / "c.h5", H5, 2, g, lg)
    mc = nj.load(tmp_path / "c.h5")
    assert mc.scan.kind == "exhaustive" and mc.scan.grid_shape == (2, 1, 3, 2)
    np.testing.assert_array_equal(np.asarray(mc.data)[7], H5[:, 1, 0, 0, 1].astype(np.float32))
    # T_Li_Si
    H4 = rng.random((4, 2, 6))
    _tal_file(tmp_path / "d.h5", H4, 4, g.reshape(-1, 3), lg.reshape(-1, 3))
    md = nj.load(tmp_path / "d.h5")
    assert md.scan.kind == "exhaustive" and md.scan.grid_shape is None
    np.testing.assert_array_equal(np.asarray(md.data)[6 + 4], H4[:, 1, 4].astype(np.float32))


def test_times_with_legs_are_rectified(tmp_path):
    """t_accounts_first_and_last_bounces: each transient moves |laser_xyz - l| +
    |s - sensor_xyz| earlier; a spike put at rectified bin 12 comes back there."""
    g = nj.Scan.grid((0, 0), 1.0, (3, 3)).reshape(3, 3, 3)
    laser, sensor = np.array([-0.5, 0.0, 0.25]), np.array([0.4, 0.1, 0.3])
    pts = g.reshape(-1, 3)
    legs = np.linalg.norm(pts - laser, axis=1) + np.linalg.norm(pts - sensor, axis=1)
    n_t = 300
    H = np.zeros((n_t, 9))
    for p in range(9):
        H[int(np.round(12 + legs[p] / 0.01)), p] = 1.0
    _tal_file(tmp_path / "legs.h5", H.reshape(n_t, 3, 3), 1, g, g, legs=True,
              laser_xyz=laser, sensor_xyz=sensor)
    m = read_tal(tmp_path / "legs.h5", leg_shift="nearest")
    assert m.time.n_bins == n_t - int(np.ceil(legs.max() / 0.01))
    np.testing.assert_array_equal(_first_bins(m), 12)
    assert "removed device-to-wall legs" in m.metadata["conversions"]
    with h5py.File(tmp_path / "legs.h5", "a") as f:
        del f["laser_xyz"]
    with pytest.raises(FormatError, match="laser_xyz"):
        nj.load(tmp_path / "legs.h5")


def test_edited_file_is_refused(tmp_path, make_measurement):
    p = save(tmp_path / "e.hdf5", make_measurement("confocal_grid"))
    with h5py.File(p, "a") as f:
        f["t_start"][()] = 0.5
    with pytest.raises(FormatError, match="t_start") as e:
        nj.load(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("edit, field", [
    (lambda f: f.__delitem__("H_format"), "H_format"),
    (lambda f: f["H_format"].__setitem__(0, 9), "H_format"),
    (lambda f: f.__delitem__("t_accounts_first_and_last_bounces"),
     "t_accounts_first_and_last_bounces"),
    (lambda f: (f.__delitem__("sensor_grid_xyz"), f.create_dataset("sensor_grid_xyz",
                                                                   data=np.zeros((2, 2, 3)))),
     "sensor_grid_xyz"),
    (lambda f: f["sensor_grid_normals"].__setitem__((0, 0), [0, 0, -1.0]),
     "sensor_grid_normals"),
    (lambda f: f.__delitem__("laser_grid_normals"), "laser_grid_normals"),
])
def test_bad_tal_fields(tmp_path, make_measurement, edit, field):
    m = make_measurement("confocal_grid")
    p = save(tmp_path / "b.hdf5", m)
    with h5py.File(p, "a") as f:
        for k in list(f.attrs):  # a foreign tal file: no nlosjax attributes
            del f.attrs[k]
        edit(f)
    with pytest.raises(FormatError) as e:
        nj.load(p)
    assert e.value.field == field and str(p) in str(e.value)


# -- interoperability with tal itself (optional extra: pip install y-tal) ---------------------
_TAL_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from tal.io import read_capture, write_capture
    from tal.io.capture_data import NLOSCaptureData
    from tal.enums import HFormat, GridFormat
    out = {}
    for name in sys.argv[2:]:
        d = read_capture(name)
        out[name] = {"H": d.H.tolist(), "H_format": d.H_format.name,
                     "sensor_grid_xyz": np.asarray(d.sensor_grid_xyz).tolist(),
                     "delta_t": float(d.delta_t), "t_start": float(d.t_start),
                     "legs": bool(d.t_accounts_first_and_last_bounces),
                     "confocal": bool(d.is_confocal())}
    c = NLOSCaptureData()
    x = np.linspace(-0.5, 0.5, 3, dtype=np.float32)
    X, Y = np.meshgrid(x, x[:2], indexing="ij")
    grid = np.stack([X, Y, np.zeros_like(X)], -1)
    c.H = np.arange(4 * 3 * 2, dtype=np.float32).reshape(4, 3, 2)
    c.H_format = HFormat.T_Sx_Sy
    c.sensor_grid_xyz = grid
    c.laser_grid_xyz = grid
    c.sensor_grid_normals = np.tile(np.float32([0, 0, 1]), (3, 2, 1))
    c.laser_grid_normals = c.sensor_grid_normals
    c.sensor_grid_format = GridFormat.X_Y_3
    c.laser_grid_format = GridFormat.X_Y_3
    c.delta_t = 0.01
    c.t_start = 0.2
    c.t_accounts_first_and_last_bounces = False
    c.scene_info = {"original_format": "HDF5_TAL"}
    write_capture(sys.argv[1], c)
    print(json.dumps(out))
""")


def _run_tal(tmp_path, files):
    """Run the tal script in-process when tal imports here, else in NLOSJAX_TAL_PYTHON."""
    out_file = tmp_path / "from_tal.hdf5"
    try:
        import tal.io  # noqa: F401
        in_process = True
    except Exception:  # tal needs numpy < 2 (nptyping), which jax >= 0.10 does not allow
        in_process = False
    if in_process:
        script = tmp_path / "tal_script.py"
        script.write_text(_TAL_SCRIPT)
        cmd = [sys.executable, str(script)]
    else:
        py = os.environ.get("NLOSJAX_TAL_PYTHON")
        if not py:
            pytest.skip("tal is not importable here and NLOSJAX_TAL_PYTHON is not set (tal "
                        "needs numpy < 2; point the variable at a Python that has y-tal)")
        cmd = [py, "-c", _TAL_SCRIPT]
    res = subprocess.run(cmd + [str(out_file)] + [str(f) for f in files], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1]), out_file


def test_interop_with_tal(tmp_path, make_measurement):
    names = ["confocal_grid", "single_grid", "exhaustive_grid", "exhaustive_list", "pairs_list"]
    files = []
    for n in names:
        files.append(save(tmp_path / f"{n}.hdf5", make_measurement(n)))
    seen, from_tal = _run_tal(tmp_path, files)
    want = {"confocal_grid": ("T_Sx_Sy", True), "single_grid": ("T_Sx_Sy", False),
            "exhaustive_grid": ("T_Lx_Ly_Sx_Sy", False), "exhaustive_list": ("T_Li_Si", False),
            "pairs_list": ("T_Si", False)}
    for n, f in zip(names, files, strict=True):
        d = seen[str(f)]
        m = make_measurement(n)
        assert (d["H_format"], d["confocal"]) == want[n]
        assert d["delta_t"] == float(m.time.bin_width)
        assert d["t_start"] == pytest.approx(float(m.time.t0) + float(m.time.bin_width) / 2)
        assert d["legs"] is False
        H = np.asarray(d["H"])
        np.testing.assert_array_equal(H.reshape(H.shape[0], -1).T, np.asarray(m.data))
    # and the other way round: a capture tal wrote
    m = nj.load(from_tal)
    assert m.scan.kind == "confocal" and m.scan.grid_shape == (3, 2)
    assert float(m.time.t0) == pytest.approx(0.2 - 0.005)
    np.testing.assert_array_equal(np.asarray(m.data),
                                  np.arange(24, dtype=np.float32).reshape(4, 6).T)
