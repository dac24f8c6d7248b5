"""conv_nlos ``NLOSDATA`` reader: the paper's bunny and toy files, synthetic 5D and v7.3 files."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

import nlosjax as nj
from nlosjax.io import FormatError, paper_grid, read_conv_nlos, suggested_grid

# the readers hand back float32 (the default dtype): file values rounded to float32 exactly;
# axes computed in float32 from float32 ends are off by ≲ 2 ulps of their largest value
EPS32 = float(np.finfo(np.float32).eps)


def _struct(path):
    return scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)["NLOSDATA"]


def _synthetic(n_x=3, n_y=4, n_t=9, confocal=True, y_major=False, seed=0):
    """A small NLOSDATA struct in the file's own frame (wall at z = target_dist)."""
    rng = np.random.default_rng(seed)
    td, delta = 0.4, 0.01
    xs, ys = np.linspace(-0.2, 0.2, n_x), np.linspace(-0.3, 0.3, n_y)
    X, Y = np.meshgrid(xs, ys, indexing="xy" if y_major else "ij")
    l = np.stack([X.ravel(), Y.ravel(), np.full(X.size, td)], -1)
    d = {"obj_name": "synth", "is_confocal": 1.0 if confocal else 0.0, "l": l,
         "times": 0.0012 + delta * np.arange(n_t), "delta": delta, "target_dist": td,
         "x": np.linspace(-0.25, 0.25, 5), "y": np.linspace(-0.25, 0.25, 5),
         "z": np.linspace(-0.1, 0.1, 3)}
    if confocal:
        shape = (n_y, n_x, n_t) if y_major else (n_x, n_y, n_t)
        d["s"] = l.copy()
    else:
        s = l[: n_x * n_y - 1].copy()
        d["s"] = s
        shape = (l.shape[0], s.shape[0], n_t)
    d["transient"] = rng.random(shape)
    return d


@pytest.mark.data
def test_bunny_shapes_time_and_frame(shared_data):
    path = shared_data("conv_nlos/bunny_transient.mat")
    m = nj.load(path)
    raw = _struct(path)
    assert m.scan.kind == "confocal" and m.scan.grid_shape == (64, 64)
    assert m.data.shape == (4096, 300)
    # README: 300 bins of 4.8 mm starting at 0.0012 m (bin centres): t0 = 0.0012 - 0.0024
    assert float(m.time.bin_width) == pytest.approx(0.0048)
    assert float(m.time.t0) == pytest.approx(0.0012 - 0.0024)
    np.testing.assert_allclose(np.asarray(m.time.centers()), raw.times,
                               atol=2 * EPS32 * np.abs(raw.times).max())
    pts = np.asarray(m.scan.sensor_points)
    # wall moved from z = target_dist = 0.4 to z = 0; lateral coordinates kept
    np.testing.assert_array_equal(pts[:, 2], 0.0)
    np.testing.assert_array_equal(pts[:, :2], raw.l[:, :2].astype(np.float32))
    # x-major: x constant along a grid row, y runs over linspace(-0.25, 0.25, 64)
    g = pts.reshape(64, 64, 3)
    np.testing.assert_allclose(g[:, 0, 0], np.linspace(-0.25, 0.25, 64))
    np.testing.assert_allclose(g[0, :, 1], np.linspace(-0.25, 0.25, 64))
    # pair p holds transient[i, j] with p = i*64 + j, the order of NLOSDATA.l
    np.testing.assert_array_equal(np.asarray(m.grid_data()), raw.transient.astype(np.float32))
    meta = m.metadata
    assert meta["format"] == "conv_nlos" and meta["obj_name"] == "bunny"
    assert "target_dist" in meta["conversions"]


@pytest.mark.data
def test_bunny_paper_grid_in_nlosjax_frame(shared_data):
    path = shared_data("conv_nlos/bunny_transient.mat")
    raw = _struct(path)
    g = paper_grid(path)
    assert g.shape == (105, 105, 53)
    xs, ys, zs = (np.asarray(a) for a in g.axes())
    np.testing.assert_allclose(xs, raw.x, atol=2 * EPS32 * 0.5)  # |x|, |y|, z' ≤ 0.5 m
    np.testing.assert_allclose(ys, raw.y, atol=2 * EPS32 * 0.5)
    # depth towards the wall in the file becomes depth away from the wall: z' = 0.4 - z
    np.testing.assert_allclose(zs, (0.4 - raw.z)[::-1], atol=2 * EPS32 * 0.5)
    g2 = suggested_grid(nj.load(path))
    np.testing.assert_allclose(np.asarray(g2.lo), np.asarray(g.lo))
    assert g2.shape == g.shape


@pytest.mark.data
def test_toy_real_counts(shared_data):
    m = nj.load(shared_data("conv_nlos/toy_transient.mat"))
    assert m.scan.grid_shape == (26, 26) and m.data.shape == (676, 223)
    assert float(m.time.bin_width) == pytest.approx(0.0192)
    d = np.asarray(m.data)
    assert np.issubdtype(d.dtype, np.floating) and d.max() == 214.0  # uint8 counts as floats
    pts = np.asarray(m.scan.sensor_points)
    assert pts[:, 0].min() == -0.5 and pts[:, 0].max() == 0.5


@pytest.mark.data
def test_v73_copy_reads_identically(shared_data, tmp_path, write_mat73, assert_same_measurement):
    path = shared_data("conv_nlos/toy_transient.mat")
    raw = _struct(path)
    d = {k: getattr(raw, k) for k in raw._fieldnames}
    p73 = tmp_path / "toy_v73.mat"
    write_mat73(p73, {"NLOSDATA": d})
    a, b = nj.load(path), nj.load(p73)
    assert b.metadata["source_file"] == str(p73)
    assert_same_measurement(a, b, meta=False, dtype=False)
    assert paper_grid(p73).shape == paper_grid(path).shape


def test_y_major_file_is_transposed(tmp_path):
    d = _synthetic(y_major=True)
    scipy.io.savemat(tmp_path / "y.mat", {"NLOSDATA": d})
    m = read_conv_nlos(tmp_path / "y.mat")
    assert m.scan.grid_shape == (3, 4)
    g = np.asarray(m.scan.sensor_points).reshape(3, 4, 3)
    np.testing.assert_allclose(g[:, 0, 0], np.linspace(-0.2, 0.2, 3))
    np.testing.assert_allclose(g[0, :, 1], np.linspace(-0.3, 0.3, 4))
    # transient[j, i] of the y-major file is pair (i, j)
    np.testing.assert_array_equal(np.asarray(m.grid_data()),
                                  d["transient"].transpose(1, 0, 2).astype(np.float32))
    assert "transposed" in m.metadata["conversions"]


def test_5d_file_is_exhaustive_laser_major(tmp_path):
    d = _synthetic(confocal=False)
    scipy.io.savemat(tmp_path / "5d.mat", {"NLOSDATA": d})
    m = nj.load(tmp_path / "5d.mat")
    assert m.scan.kind == "exhaustive"
    assert (m.scan.n_lasers, m.scan.n_sensors) == (12, 11)
    # l is a full 3x4 lattice, s is not
    assert m.scan.grid_shape is None
    n_t = d["transient"].shape[2]
    np.testing.assert_array_equal(np.asarray(m.data),
                                  d["transient"].reshape(-1, n_t).astype(np.float32))
    # pair p = i_l * n_s + i_s: its sensor is s[p % n_s]
    np.testing.assert_allclose(np.asarray(m.scan.sensors)[13, :2], d["s"][2, :2])
    np.testing.assert_allclose(np.asarray(m.scan.lasers)[13, :2], d["l"][1, :2])


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("times"), "NLOSDATA.times"),
    (lambda d: d.pop("delta"), "NLOSDATA.delta"),
    (lambda d: d.update(times=d["times"] ** 2), "NLOSDATA.times"),
    (lambda d: d.update(delta=-0.01), "NLOSDATA.delta"),
    (lambda d: d.update(l=d["l"] + [0, 0, 0.1]), "NLOSDATA.l"),
    (lambda d: d.update(transient=d["transient"][..., 0]), "NLOSDATA.transient"),
    (lambda d: d.update(s=d["s"][::-1]), "NLOSDATA.s"),
    (lambda d: d["transient"].__setitem__((0, 0, 0), np.nan), "NLOSDATA.transient"),
    (lambda d: d.update(target_dist="far"), "NLOSDATA.target_dist"),
])
def test_bad_fields_are_named(tmp_path, mutate, field):
    d = _synthetic()
    mutate(d)
    scipy.io.savemat(tmp_path / "bad.mat", {"NLOSDATA": d})
    with pytest.raises(FormatError) as e:
        read_conv_nlos(tmp_path / "bad.mat")
    assert str(tmp_path / "bad.mat") in str(e.value) and field in str(e.value)
    assert e.value.field == field


@pytest.mark.data
@pytest.mark.parametrize("name, depth, lateral", [("bunny", (0.30, 0.45), 0.15),
                                                  ("toy", (0.85, 1.25), None)])
def test_fbp_smoke_object_where_expected(shared_data, name, depth, lateral):
    """FBP on a coarse grid: the brightest voxels sit at the object's depth (around the
    origin of the file's frame, z' = target_dist); the simulated bunny is centred."""
    m = nj.load(shared_data(f"conv_nlos/{name}_transient.mat"))
    half = 0.25 if name == "bunny" else 0.5
    td = float(m.metadata["target_dist"])
    grid = nj.VolumeGrid([-half, -half, td - half], [half, half, td + half], (24, 24, 32))
    vol = np.asarray(nj.reconstruct(m, grid, method="fbp").albedo)
    # the Laplacian filter rings on the outermost voxels: judge the interior
    vol = vol[2:-2, 2:-2, 2:-2]
    xs, ys, zs = (np.asarray(a)[2:-2] for a in grid.axes())
    top = np.argwhere(vol >= np.quantile(vol, 0.999))
    assert depth[0] < np.median(zs[top[:, 2]]) < depth[1]
    if lateral is not None:
        assert np.all(np.abs(xs[top[:, 0]]) < lateral)
        assert np.all(np.abs(ys[top[:, 1]]) < lateral)
