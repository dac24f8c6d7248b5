"""Reconstructions as files: ``nj.save`` / ``nj.load`` of a Reconstruction, one writer for the
CLI and the batch runs, clear errors where a capture is needed."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.cli import ExitCode, main
from nlosjax.io import (
    FormatError,
    describe,
    detect_format,
    load_measurement,
    read_reconstruction,
)
from nlosjax.io.volume import FORMAT_VERSION, write_reconstruction
from nlosjax.reconstruction import Reconstruction

GRID = ((-0.2, -0.2, 0.05), (0.2, 0.2, 0.3), (4, 4, 5))


def _measurement(make_measurement):
    return make_measurement("confocal_grid", dtype=np.float32, n_bins=40)


@pytest.fixture
def recon(make_measurement):
    """A real FBP reconstruction of a small capture (float32 albedo, info from reconstruct)."""
    return nj.reconstruct(_measurement(make_measurement), nj.VolumeGrid(*GRID), method="fbp",
                          falloff=False, interp="linear")


def test_round_trip(tmp_path, recon):
    p = nj.save(tmp_path / "r.h5", recon)
    assert detect_format(p) == "reconstruction"
    back = nj.load(p)
    assert isinstance(back, Reconstruction)
    a = np.asarray(recon.albedo)
    np.testing.assert_array_equal(back.albedo, a)
    assert back.albedo.dtype == a.dtype and back.albedo.shape == (4, 4, 5)
    assert back.grid.shape == recon.grid.shape
    np.testing.assert_array_equal(np.asarray(back.grid.lo), np.asarray(recon.grid.lo))
    np.testing.assert_array_equal(np.asarray(back.grid.hi), np.asarray(recon.grid.hi))
    assert back.info["method"] == "fbp"
    assert back.info["options"]["filter"] == "laplacian"
    assert back.info["options"]["falloff"] is False
    assert back.info["time_bins"] == list(recon.info["time_bins"])  # JSON: tuples as lists
    assert back.info["time_total_s"] == pytest.approx(recon.info["time_total_s"])
    # saved again, the file says the same
    p2 = nj.save(tmp_path / "r2.h5", back)
    again = nj.load(p2)
    np.testing.assert_array_equal(again.albedo, back.albedo)
    assert again.info == back.info


def test_file_layout(tmp_path, recon):
    p = nj.save(tmp_path / "r.h5", recon, provenance={"source": "cap.h5", "run_id": "abc"})
    with h5py.File(p, "r") as f:
        assert list(f.keys()) == ["albedo"]
        a = f.attrs
        assert a["nlosjax_file"] == "reconstruction"
        assert a["nlosjax_file_version"] == FORMAT_VERSION
        np.testing.assert_allclose(a["lo"], GRID[0], rtol=1e-6)
        np.testing.assert_allclose(a["hi"], GRID[1], rtol=1e-6)
        assert a["lo"].dtype == np.float64 and list(a["shape"]) == [4, 4, 5]
        np.testing.assert_allclose(a["voxel_size"], [0.1, 0.1, 0.05], rtol=1e-6)
        assert a["units"] == "m" and a["axes"] == "x,y,z" and a["method"] == "fbp"
        assert json.loads(a["options"])["filter"] == "laplacian"
        assert json.loads(a["info"])["method"] == "fbp"
        assert a["source"] == "cap.h5" and a["run_id"] == "abc"
    back = nj.load(p)
    assert back.info["provenance"] == {"source": "cap.h5", "run_id": "abc"}
    # provenance read back is written back as attributes, not into the info JSON
    nj.save(tmp_path / "again.h5", back)
    with h5py.File(tmp_path / "again.h5", "r") as f:
        assert f.attrs["source"] == "cap.h5" and "provenance" not in json.loads(f.attrs["info"])


def test_info_with_non_json_values_writes(tmp_path):
    grid = nj.VolumeGrid(*GRID)
    info = {"method": "gram-cg", "options": {"tol": np.float32(1e-3), "shape": (4, 4)},
            "residuals": np.array([1.0, 0.5, np.nan]), "ok": np.bool_(True),
            "solver": object(), "jax": nj.VolumeGrid(*GRID).lo, 3: "int key"}
    r = Reconstruction(np.zeros(grid.shape, np.float32), grid, info)
    back = nj.load(nj.save(tmp_path / "r.h5", r))
    i = back.info
    assert i["options"] == {"tol": pytest.approx(1e-3), "shape": [4, 4]}
    assert i["residuals"] == [1.0, 0.5, None]  # strict JSON: no NaN
    assert i["ok"] is True and i["solver"].startswith("<object object")
    assert i["jax"] == pytest.approx(list(GRID[0]), rel=1e-6) and i["3"] == "int key"


def test_dtype_option_and_float64(tmp_path):
    grid = nj.VolumeGrid(*GRID)
    a = np.random.default_rng(0).random(grid.shape)  # float64 numpy stays float64
    r = Reconstruction(a, grid, {"method": "bp"})
    assert nj.load(nj.save(tmp_path / "a.h5", r)).albedo.dtype == np.float64
    small = nj.load(nj.save(tmp_path / "b.h5", r, dtype="float32"))
    assert small.albedo.dtype == np.float32
    np.testing.assert_allclose(small.albedo, a, rtol=1e-6)
    with pytest.raises(ValueError, match="dtype: expected a float"):
        nj.save(tmp_path / "c.h5", r, dtype="int16")


def test_writer_refuses_bad_input(tmp_path):
    grid = nj.VolumeGrid(*GRID)
    with pytest.raises(ValueError, match=r"reconstruction.albedo: expected shape grid.shape"):
        nj.save(tmp_path / "x.h5", Reconstruction(np.zeros((4, 4, 4)), grid, {}))
    with pytest.raises(ValueError, match="provenance: \\['lo'\\] are attributes of the layout"):
        nj.save(tmp_path / "x.h5", Reconstruction(np.zeros(grid.shape), grid, {}),
                provenance={"lo": 1})
    with pytest.raises(ValueError, match="save: expected a nlosjax.Measurement .* or a "
                                         "nlosjax.Reconstruction .*, got ndarray"):
        nj.save(tmp_path / "x.h5", np.zeros(3))
    with pytest.raises(ValueError, match="reconstruction: expected a nlosjax.Reconstruction"):
        write_reconstruction(tmp_path / "x.h5", {"albedo": 1})
    assert not list(tmp_path.iterdir())


def test_measurements_still_save_as_tal(tmp_path, make_measurement, assert_same_measurement):
    m = make_measurement("confocal_grid", dtype=np.float32)
    p = nj.save(tmp_path / "m.h5", m)
    assert detect_format(p) == "tal"
    assert_same_measurement(m, nj.load(p))
    assert_same_measurement(m, load_measurement(p))


def test_a_reconstruction_where_a_capture_is_needed(tmp_path, recon, capsys):
    p = nj.save(tmp_path / "vol.h5", recon)
    with pytest.raises(FormatError, match=r"vol.h5: field 'albedo': this is a nlosjax "
                                          r"reconstruction file .* not a capture"):
        load_measurement(p)
    with pytest.raises(ValueError, match="got a Reconstruction"):
        nj.reconstruct(nj.load(p), recon.grid)
    with pytest.raises(FormatError, match="not a capture"):
        describe(p)
    assert main(["reconstruct", str(p), "--out", str(tmp_path / "o.h5")]) == ExitCode.DATA
    err = capsys.readouterr().err
    assert "nlosjax reconstruct: error:" in err and "reconstruction file" in err
    assert not (tmp_path / "o.h5").exists()
    with pytest.raises(ValueError, match="takes no reader keywords"):
        nj.load(p, bin_factor=2)


def test_cli_writes_through_the_one_writer(tmp_path, make_measurement):
    cap = nj.save(tmp_path / "c.hdf5", _measurement(make_measurement))
    out = tmp_path / "vol.h5"
    lo, hi, shape = GRID
    assert main(["reconstruct", str(cap), "--method", "bp", "--out", str(out), "--grid",
                 *map(str, lo), *map(str, hi), *map(str, shape), "-o", "falloff=true"]) == 0
    back = nj.load(out)
    assert back.info["method"] == "bp" and back.info["options"]["falloff"] is True
    assert back.info["provenance"] == {"source": str(cap)}
    assert back.grid.shape == (4, 4, 5)
    ref = nj.reconstruct(nj.load(cap), nj.VolumeGrid(*GRID), method="bp", falloff=True)
    np.testing.assert_allclose(back.albedo, np.asarray(ref.albedo), rtol=1e-5, atol=1e-6)


def test_older_albedo_files_load(tmp_path):
    # what nlosjax reconstruct / nlosjax run wrote before the reconstruction layout
    p = tmp_path / "old.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("albedo", data=np.ones((2, 3, 4), np.float32))
        f.attrs["lo"] = np.array([-0.1, -0.1, 0.1])
        f.attrs["hi"] = np.array([0.1, 0.2, 0.5])
        f.attrs["method"] = "fbp"
        f.attrs["options"] = json.dumps({"filter": "log"})
        f.attrs["run_id"] = "r1"
    assert detect_format(p) == "reconstruction"
    r = nj.load(p)
    assert r.grid.shape == (2, 3, 4) and r.albedo.dtype == np.float32
    assert r.info == {"method": "fbp", "options": {"filter": "log"},
                      "provenance": {"run_id": "r1"}}


def _edit(path, **attrs):
    with h5py.File(path, "r+") as f:
        for k, v in attrs.items():
            if v is None:
                del f.attrs[k]
            else:
                f.attrs[k] = v


@pytest.mark.parametrize("edit, field, message", [
    ({"nlosjax_file_version": FORMAT_VERSION + 1}, "nlosjax_file_version", "newer nlosjax"),
    ({"nlosjax_file_version": None}, "nlosjax_file_version", "missing"),
    ({"lo": np.array([0.0, 0.0])}, "lo", r"expected shape \(3\)"),
    ({"hi": np.array([np.nan, 1.0, 1.0])}, "hi", "non-finite"),
    ({"hi": np.array([-1.0, 1.0, 1.0])}, "lo/hi", "expected lo < hi"),
    ({"shape": np.array([4, 4, 4])}, "shape", "does not match"),
    ({"info": "{not json"}, "info", "expected JSON text"),
    ({"options": "[1, 2]"}, "options", "expected a JSON dict"),
    ({"units": "mm"}, "units", "expected 'm'"),
    ({"nlosjax_file": "capture"}, "nlosjax_file", "not a reconstruction file"),
])
def test_bad_fields_are_named(tmp_path, recon, edit, field, message):
    p = nj.save(tmp_path / "r.h5", recon)
    _edit(p, **edit)
    with pytest.raises(FormatError, match=message) as e:
        read_reconstruction(p)
    assert e.value.field == field


def test_not_hdf5(tmp_path):
    p = tmp_path / "x.h5"
    p.write_bytes(b"not hdf5")
    with pytest.raises(FormatError, match="could not open as HDF5"):
        read_reconstruction(p)
