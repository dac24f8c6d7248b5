"""``nlosjax info`` and ``nlosjax reconstruct`` on files of the io formats."""

from __future__ import annotations

import json

import h5py
import numpy as np
import scipy.io

from nlosjax.cli import ExitCode, main
from nlosjax.io import describe, save


def test_info_text(tmp_path, make_measurement, capsys):
    p = save(tmp_path / "c.hdf5", make_measurement("confocal_grid"))
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "format:   tal" in out
    assert "confocal, 12 pairs (12 wall points), grid (3, 4)" in out
    assert "(12, 7) (n_pairs, n_bins)" in out
    assert "t0 = 0.123457 m, bin width = 0.0123457 m" in out and "7 bins" in out
    assert "x [-0.1567, 0.1767] m, y [-0.2075, 0.1675] m, z [0, 0] m" in out


def test_info_json_and_options(tmp_path, capsys):
    scipy.io.savemat(tmp_path / "l.mat", {"rect_data": np.ones((2, 3, 16)), "width": 0.5})
    assert main(["info", str(tmp_path / "l.mat"), "--json", "-o", "bin_factor=4"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["format"] == "stanford_lct" and d["time"]["n_bins"] == 4
    # from the float32 bin width (m): to a few eps32
    assert abs(d["time"]["bin_width_ps"] - 16.0) < 16.0 * 4 * float(np.finfo(np.float32).eps)
    assert d["wall"]["x_m"] == [-0.5, 0.5] and d["grid_shape"] == [2, 3]
    assert describe(tmp_path / "l.mat")["n_pairs"] == 6


def test_info_errors_are_clean(tmp_path, capsys):
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"not a capture")
    assert main(["info", str(bad)]) == ExitCode.DATA
    err = capsys.readouterr().err
    assert "nlosjax info: error:" in err and str(bad) in err
    assert main(["info", str(tmp_path / "absent.h5")]) == ExitCode.DATA
    assert "no such file" in capsys.readouterr().err


def test_reconstruct_reads_any_format(tmp_path, make_measurement):
    p = save(tmp_path / "c.hdf5", make_measurement("confocal_grid", n_bins=40))
    out = tmp_path / "vol.h5"
    rc = main(["reconstruct", str(p), "--method", "bp", "--out", str(out),
               "--grid", "-0.2", "-0.2", "0.05", "0.2", "0.2", "0.3", "4", "4", "4"])
    assert rc == 0
    with h5py.File(out) as f:
        assert f["albedo"].shape == (4, 4, 4) and np.all(np.isfinite(f["albedo"][()]))
