"""Bad input: unknown formats, truncated files, dropped and retyped fields.

Every corruption must end in a clean :class:`nlosjax.io.FormatError` (a ``ValueError``) that
names the file, or — when the damage does not touch what the reader uses — in exactly the
Measurement of the intact file. Never another exception, never a different result.
"""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import nlosjax as nj
from nlosjax.io import FormatError, UnknownFormatError, detect_format, save, write_exr

SETTINGS = settings(max_examples=20, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])
MUTATIONS = ("drop", "string", "vector", "nan")


# -- small valid files of every format ----------------------------------------------------------
def _conv_nlos_vars():
    xs = np.linspace(-0.2, 0.2, 3)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    l = np.stack([X.ravel(), Y.ravel(), np.full(9, 0.4)], -1)
    rng = np.random.default_rng(0)
    return {"NLOSDATA": {"obj_name": "t", "is_confocal": 1.0, "transient": rng.random((3, 3, 8)),
                         "l": l, "s": l.copy(), "times": 0.0012 + 0.01 * np.arange(8),
                         "delta": 0.01, "target_dist": 0.4, "x": np.linspace(-0.2, 0.2, 4),
                         "y": np.linspace(-0.2, 0.2, 4), "z": np.linspace(-0.1, 0.1, 3)}}


def _lct_vars():
    return {"rect_data": np.random.default_rng(1).integers(0, 50, (3, 4, 16)).astype(np.uint16),
            "width": 0.3}


def _fk_vars():
    rng = np.random.default_rng(2)
    return {"meas": rng.random((3, 2, 20)), "tofgrid": 32.0 * rng.integers(0, 4, (3, 2))}


def _pf_vars():
    xs = np.linspace(-0.2, 0.2, 3)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    pos = np.stack([X.ravel(), Y.ravel(), np.zeros(9)])  # (3, n_l) on the wall z = 0
    rng = np.random.default_rng(3)
    return {"dataset": {"data": rng.random((120, 1, 9)), "t": 120.0, "deltat": 0.01, "t0": 0.0,
                        "laserPos": pos, "laserNorm": np.array([0.0, 0.0, 1.0]),
                        "laserOrigin": np.array([0.3, 0.0, 0.05]),
                        "cameraPos": np.array([0.05, 0.05, 0.0]),
                        "cameraNormal": np.array([0.0, 0.0, 1.0])}}


def _write_mat(path, variables, v73, write_mat73):
    if v73:
        write_mat73(path, variables)
    else:
        scipy.io.savemat(path, variables)


def _write_tal(path, make_measurement, foreign=False):
    save(path, make_measurement("confocal_grid"))
    if foreign:
        with h5py.File(path, "a") as f:
            for k in list(f.attrs):
                del f.attrs[k]


def _write_znlos(path):
    n = 3
    a, b = np.meshgrid(np.linspace(-0.1, 0.1, n), np.linspace(-0.1, 0.1, n))
    grid = np.stack([a.ravel(), np.zeros(n * n), b.ravel()])
    data = np.zeros((60, 2, n, n), np.float32)
    data[40:45, 1] = 1.0
    with h5py.File(path, "w") as f:
        f["data"] = data
        f["deltaT"] = 0.01
        f["t0"] = 0
        f["isConfocal"] = np.array([1])
        f["cameraGridPositions"] = grid
        f["laserGridPositions"] = grid
        f["cameraGridNormals"] = np.tile([[0.0], [-1.0], [0.0]], (1, n * n))
        f["laserGridNormals"] = np.tile([[0.0], [-1.0], [0.0]], (1, n * n))
        f["cameraPosition"] = np.array([[0.0], [-0.1], [0.0]])
        f["laserPosition"] = np.array([[0.0], [-0.1], [0.0]])


@pytest.fixture
def make_file(tmp_path, make_measurement, write_mat73):
    """``make_file(kind, dest=None) -> path`` of a small valid capture of ``kind``."""

    def make(kind, dest=None):
        ext = {"tal": ".hdf5", "tal_foreign": ".hdf5", "znlos": ".hdf5", "exr": ".exr"}.get(
            kind, ".mat")
        p = dest or tmp_path / f"{kind}{ext}"
        if kind in ("conv_nlos", "conv_nlos_v73"):
            _write_mat(p, _conv_nlos_vars(), kind.endswith("v73"), write_mat73)
        elif kind in ("lct", "lct_v73"):
            _write_mat(p, _lct_vars(), kind.endswith("v73"), write_mat73)
        elif kind == "fk":
            _write_mat(p, _fk_vars(), False, write_mat73)
        elif kind == "phasor_mat":
            _write_mat(p, _pf_vars(), False, write_mat73)
        elif kind in ("tal", "tal_foreign"):
            _write_tal(p, make_measurement, foreign=kind == "tal_foreign")
        elif kind == "znlos":
            _write_znlos(p)
        elif kind == "exr":
            write_exr(p, make_measurement("confocal_grid", dtype=np.float32), multipart=True)
        return p

    return make


KINDS = ("conv_nlos", "conv_nlos_v73", "lct", "lct_v73", "fk", "phasor_mat", "tal",
         "tal_foreign", "znlos", "exr")


def _same(a, b):
    if a.scan.kind != b.scan.kind or a.scan.grid_shape != b.scan.grid_shape:
        return False
    if a.data.shape != b.data.shape or a.time.n_bins != b.time.n_bins:
        return False
    return (np.array_equal(np.asarray(a.data), np.asarray(b.data))
            and np.array_equal(np.asarray(a.scan.sensors), np.asarray(b.scan.sensors))
            and np.array_equal(np.asarray(a.scan.lasers), np.asarray(b.scan.lasers))
            and float(a.time.t0) == float(b.time.t0)
            and float(a.time.bin_width) == float(b.time.bin_width))


def _load_or_error(path, original):
    """Load ``path``: a FormatError naming it, or the original Measurement exactly."""
    try:
        m = nj.load(path)
    except FormatError as exc:
        assert str(path) in str(exc) or str(path.parent) in str(exc)
        return exc
    assert _same(m, original), "a damaged file loaded as a different measurement"
    return None


# -- detection ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind, fmt", [("conv_nlos", "conv_nlos"), ("conv_nlos_v73", "conv_nlos"),
                                       ("lct", "stanford_lct"), ("lct_v73", "stanford_lct"),
                                       ("fk", "stanford_fk"), ("phasor_mat", "phasor_mat"),
                                       ("tal", "tal"), ("znlos", "znlos"),
                                       ("exr", "exr")])
def test_detects_by_content_not_extension(tmp_path, make_file, kind, fmt):
    p = make_file(kind)
    assert detect_format(p) == fmt
    renamed = tmp_path / "renamed.dat"
    shutil.copy(p, renamed)
    assert detect_format(renamed) == fmt
    assert nj.load(renamed).data.shape == nj.load(p).data.shape


@pytest.mark.parametrize("content, match", [
    (b"", "empty"),
    (b"hello, this is not a capture\n" * 10, "not a MATLAB"),
    (bytes(range(256)) * 4, "not a MATLAB"),
])
def test_unknown_formats(tmp_path, content, match):
    p = tmp_path / "x.hdf5"
    p.write_bytes(content)
    with pytest.raises(UnknownFormatError, match=match) as e:
        nj.load(p)
    assert str(p) in str(e.value) and isinstance(e.value, ValueError)


def test_unknown_variables_and_datasets(tmp_path):
    scipy.io.savemat(tmp_path / "a.mat", {"foo": np.ones(3)})
    with pytest.raises(UnknownFormatError, match="foo"):
        nj.load(tmp_path / "a.mat")
    with h5py.File(tmp_path / "b.h5", "w") as f:
        f["bar"] = np.ones(3)
    with pytest.raises(UnknownFormatError, match="bar"):
        nj.load(tmp_path / "b.h5")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(UnknownFormatError, match="folder"):
        nj.load(tmp_path / "empty_dir")
    with pytest.raises(FileNotFoundError):
        nj.load(tmp_path / "missing.mat")
    with pytest.raises(ValueError, match="format"):
        nj.load(tmp_path / "a.mat", format="dicom")


def test_nan_data_is_refused(tmp_path):
    v = _lct_vars()
    v["rect_data"] = v["rect_data"].astype(float)
    v["rect_data"][1, 2, 3] = np.nan
    scipy.io.savemat(tmp_path / "nan.mat", v)
    with pytest.raises(FormatError, match="non-finite") as e:
        nj.load(tmp_path / "nan.mat")
    assert e.value.field == "rect_data"


# -- truncation -------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
@SETTINGS
@given(frac=st.floats(0.0, 0.9999))
def test_truncated_files(tmp_path, make_file, kind, frac):
    p = make_file(kind)
    original = nj.load(p)
    raw = p.read_bytes()
    cut = tmp_path / f"cut_{kind}{p.suffix}"
    cut.write_bytes(raw[: int(frac * len(raw))])
    _load_or_error(cut, original)


# -- dropped and retyped fields -----------------------------------------------------------------
def _mutated(value, how):
    if how == "string":
        return "bogus"
    if how == "vector":
        return np.arange(7.0) - 3.0
    try:
        shape = np.shape(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):  # text: replace by a number that is not one
        shape = ()
    return np.full(shape, np.nan)


MAT_FIELDS = {
    "conv_nlos": ("NLOSDATA", ["transient", "l", "s", "times", "delta", "is_confocal",
                               "target_dist", "x", "y", "z", "obj_name"]),
    "lct": (None, ["rect_data", "width"]),
    "fk": (None, ["meas", "tofgrid"]),
    "phasor_mat": ("dataset", ["data", "t", "deltat", "t0", "laserPos", "laserNorm",
                               "laserOrigin", "cameraPos", "cameraNormal"]),
}


@pytest.mark.parametrize("kind", ["conv_nlos", "lct", "fk", "phasor_mat"])
@pytest.mark.parametrize("v73", [False, True])
@SETTINGS
@given(data=st.data())
def test_mat_fields_dropped_or_retyped(tmp_path, make_file, write_mat73, kind, v73, data):
    struct, fields = MAT_FIELDS[kind]
    name = data.draw(st.sampled_from(fields))
    how = data.draw(st.sampled_from(MUTATIONS))
    original = nj.load(make_file(kind))
    variables = {"conv_nlos": _conv_nlos_vars, "lct": _lct_vars, "fk": _fk_vars,
                 "phasor_mat": _pf_vars}[kind]()
    target = variables[struct] if struct else variables
    if how == "drop":
        del target[name]
    else:
        target[name] = _mutated(target[name], how)
    p = tmp_path / f"m_{kind}_{v73}.mat"
    _write_mat(p, variables, v73, write_mat73)
    err = _load_or_error(p, original)
    if err is not None and how == "drop" and name not in ("x", "y", "z"):
        assert name in str(err)


TAL_FIELDS = ["H", "H_format", "delta_t", "t_start", "t_accounts_first_and_last_bounces",
              "sensor_grid_xyz", "laser_grid_xyz", "sensor_grid_normals", "laser_grid_normals",
              "sensor_grid_format", "scene_info"]
TAL_ATTRS = ["nlosjax_kind", "nlosjax_grid_shape", "nlosjax_t0", "nlosjax_bin_width",
             "nlosjax_meta", "nlosjax_t_start_convention"]
ZNLOS_FIELDS = ["data", "deltaT", "t0", "isConfocal", "cameraGridPositions",
                "laserGridPositions", "cameraGridNormals", "cameraPosition", "laserPosition"]


def _mutate_h5(path, name, how, attr=False):
    with h5py.File(path, "a") as f:
        if attr:
            if how == "drop":
                del f.attrs[name]
            else:
                v = _mutated(f.attrs[name], how)
                f.attrs[name] = v
            return
        old = f[name][()]
        del f[name]
        if how != "drop":
            v = _mutated(old, how)
            if isinstance(v, str):
                f.create_dataset(name, data=v, dtype=h5py.string_dtype())
            else:
                f[name] = v


@pytest.mark.parametrize("kind", ["tal", "tal_foreign", "znlos"])
@SETTINGS
@given(data=st.data())
def test_hdf5_fields_dropped_or_retyped(make_file, kind, data):
    fields = ZNLOS_FIELDS if kind == "znlos" else TAL_FIELDS
    choices = [(f, False) for f in fields] + ([(a, True) for a in TAL_ATTRS]
                                              if kind == "tal" else [])
    name, attr = data.draw(st.sampled_from(choices))
    how = data.draw(st.sampled_from(MUTATIONS))
    p = make_file(kind)
    original = nj.load(p)
    _mutate_h5(p, name, how, attr=attr)
    err = _load_or_error(p, original)
    if err is not None and how == "drop":
        assert name in str(err)


def test_tal_without_nlosjax_version_reads_as_plain_tal(make_file):
    p = make_file("tal")
    original = nj.load(p)
    with h5py.File(p, "a") as f:
        del f.attrs["nlosjax_format_version"]
    m = nj.load(p)
    assert m.metadata["format"] == "tal"
    np.testing.assert_array_equal(np.asarray(m.data), np.asarray(original.data))
    assert float(m.time.t0) == pytest.approx(float(original.time.t0), abs=1e-15)
    with h5py.File(p, "a") as f:
        f.attrs["nlosjax_format_version"] = 99
    with pytest.raises(FormatError, match="version"):
        nj.load(p)


@SETTINGS
@given(name=st.sampled_from(["nlosjax", "nlosjax_geometry", "nlosjax_slice"]),
       how=st.sampled_from(["drop", "string"]))
def test_exr_header_dropped_or_retyped(tmp_path, make_file, name, how):
    import OpenEXR

    p = make_file("exr")
    original = nj.load(p)
    f = OpenEXR.File(str(p), separate_channels=True)
    parts = []
    for i, part in enumerate(f.parts):
        h = {k: v for k, v in part.header.items()
             if k.startswith("nlosjax") or k == "compression"}
        if i == 0 and name in h:
            if how == "drop":
                del h[name]
            else:
                h[name] = "bogus"
        parts.append(OpenEXR.Part(h, {"Y": part.channels["Y"].pixels}, f"p{i}"))
    out = tmp_path / f"bad_{name}_{how}.exr"
    OpenEXR.File(parts).write(str(out))
    err = _load_or_error(out, original)
    assert err is not None
