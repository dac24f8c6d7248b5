"""Command-line conventions: --version, python -m nlosjax, errors on stderr, one table of exit
codes (documented where users look), usage checked before the capture is read, --read."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import nlosjax as nj
from nlosjax import cli
from nlosjax.cli import ExitCode, main

ROOT = Path(__file__).resolve().parents[1]
GRID_ARGS = ["--grid", "-0.2", "-0.2", "0.2", "0.2", "0.2", "0.5", "4", "4", "4"]


@pytest.fixture
def capture(tmp_path):
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.6, (6, 6)), grid_shape=(6, 6))
    time = nj.TimeAxis(0.0, 0.01, 100)
    data = np.random.default_rng(0).random((36, 100)).astype(np.float32)
    return nj.save(tmp_path / "c.h5", nj.Measurement(scan, time, data))


def test_version_and_python_m(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"nlosjax {nj.__version__}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "nlosjax", "--version"], capture_output=True,
                       text=True, timeout=120, env=env, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == f"nlosjax {nj.__version__}"
    # (one interpreter is enough: argparse's usage error, in process, is exit 2 on stderr)
    with pytest.raises(SystemExit) as exc:
        main(["reconstruct"])
    out = capsys.readouterr()
    assert exc.value.code == ExitCode.USAGE and "required" in out.err and out.out == ""


def test_exit_codes_are_distinct_and_documented_everywhere(capsys):
    codes = list(ExitCode)
    assert len({int(c) for c in codes}) == len(codes)
    assert (ExitCode.OK, ExitCode.FAILED, ExitCode.USAGE, ExitCode.DATA, ExitCode.MEMORY) == (
        0, 1, 2, 3, 4)
    with pytest.raises(SystemExit):
        main(["--help"])
    helptext = capsys.readouterr().out
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Command line"):]
    for c in codes:
        assert re.search(rf"^{int(c)} +{c.name} ", cli.__doc__, re.M), c
        assert f"{int(c):>3}  {c.name.lower()}" in helptext, c
        assert f"| {int(c):<4} | `{c.name}`" in section, c


def test_exceptions_map_to_their_exit_codes():
    from nlosjax.budget import memory_budget
    from nlosjax.config.schema import ConfigError
    from nlosjax.device import DeviceError
    from nlosjax.io import FormatError
    from nlosjax.memory import MemoryPlanError

    plan = memory_budget(nj.Scan.confocal(np.zeros((1, 3))), nj.TimeAxis(0, 0.01, 8),
                         nj.VolumeGrid([0, 0, 1], [1, 1, 2], (2, 2, 2)), "bp", limit=1)
    cases = [(MemoryPlanError(plan), ExitCode.MEMORY), (FormatError("f", "x", "bad"),
                                                        ExitCode.DATA),
             (ConfigError("grid", "bad"), ExitCode.DATA), (FileNotFoundError("f"), ExitCode.DATA),
             (ValueError("snr: expected"), ExitCode.USAGE),
             (DeviceError("no unit"), ExitCode.UNAVAILABLE),
             (ModuleNotFoundError("no dask"), ExitCode.UNAVAILABLE),
             (cli.CLIError("x", ExitCode.DATA), ExitCode.DATA), (RuntimeError("bug"),
                                                                  ExitCode.INTERNAL)]
    for exc, code in cases:
        assert cli.exit_code_for(exc) is code, exc


def test_unknown_method_and_options_are_usage_errors_before_the_file_is_read(tmp_path, capsys):
    absent = str(tmp_path / "absent.h5")  # never opened: the command line is checked first
    out = str(tmp_path / "v.h5")
    assert main(["reconstruct", absent, "--method", "nope", "--out", out]) == ExitCode.USAGE
    err = capsys.readouterr().err
    assert err.startswith("nlosjax reconstruct: error: --method: method: expected one of ")
    for name in ("bp", "fbp", "gram-wiener", "lct", "fk"):
        assert name in err
    assert main(["reconstruct", absent, "-o", "nosuch=1", "--out", out]) == ExitCode.USAGE
    # without --method: the library's default method (gram-wiener) is the one checked
    assert ("--option: options: method 'gram-wiener' does not take ['nosuch']"
            in capsys.readouterr().err)
    assert main(["reconstruct", absent, "-o", "filter", "--out", out]) == ExitCode.USAGE
    assert "--option: expected KEY=VALUE, got 'filter'" in capsys.readouterr().err
    assert main(["reconstruct", absent, "--read", "=3", "--out", out]) == ExitCode.USAGE
    assert "--read: expected KEY=VALUE" in capsys.readouterr().err
    assert main(["reconstruct", absent, "--out", out, "--grid", "0", "0", "0.1", "1", "1", "1",
                 "2.5", "2", "2"]) == ExitCode.USAGE
    assert "--grid: NX NY NZ must be positive integers" in capsys.readouterr().err
    # and only then the file: missing is a data error
    assert main(["reconstruct", absent, "--out", out]) == ExitCode.DATA
    captured = capsys.readouterr()
    assert "no such file" in captured.err and captured.out == ""


def test_read_options_reach_the_reader(capture, tmp_path, capsys):
    out = tmp_path / "v.h5"
    rc = main(["reconstruct", str(capture), "--method", "bp", "--out", str(out), *GRID_ARGS,
               "--read", "format=tal", "--read", "keep_tail=true"])
    assert rc == 0 and "bp: albedo (4, 4, 4)" in capsys.readouterr().out
    with h5py.File(out) as f:
        assert f["albedo"].shape == (4, 4, 4)
    rc = main(["reconstruct", str(capture), "--out", str(out), "--method", "bp",
               "--read", "bin_factor=2"])
    assert rc == ExitCode.USAGE
    err = capsys.readouterr().err
    assert "--read:" in err and "the tal reader does not take ['bin_factor']; it takes" in err
    assert "keep_tail" in err
    # nlosjax info takes --read too (and -o, as before)
    assert main(["info", str(capture), "--read", "keep_tail=true"]) == 0
    assert "format:   tal" in capsys.readouterr().out
    assert main(["info", str(capture), "--read", "bin_factor=2"]) == ExitCode.USAGE
    assert "--read: " in capsys.readouterr().err


def test_a_rejected_option_value_is_a_usage_error_on_stderr(capture, tmp_path, capsys):
    rc = main(["reconstruct", str(capture), "--out", str(tmp_path / "v.h5"), *GRID_ARGS,
               "--method", "fbp", "-o", "filter=sharpen"])
    assert rc == ExitCode.USAGE
    captured = capsys.readouterr()
    assert "nlosjax reconstruct: error: filter: expected one of" in captured.err
    assert captured.out == ""


def test_an_incomplete_acquisition_is_a_partial_failure(tmp_path, capsys, monkeypatch):
    import dataclasses

    from nlosjax.device import _acquire

    real = _acquire.acquire

    def stopped_early(*args, **kwargs):  # as if --max-seconds had stopped the scan
        return dataclasses.replace(real(*args, **kwargs), complete=False)

    monkeypatch.setattr(_acquire, "acquire", stopped_early)
    rc = main(["acquire", "--emulate", "--grid", "4", "4", "--photons", "5e3", "--quiet",
               "--out", str(tmp_path / "a.h5")])
    assert rc == ExitCode.FAILED and (tmp_path / "a.h5").exists()
    assert "nlosjax acquire: error: the scan is incomplete" in capsys.readouterr().err


def test_backprojection_and_time_binning_reach_reconstruct(capture, tmp_path, capsys):
    import json

    out = tmp_path / "v.h5"
    rc = main(["reconstruct", str(capture), "--method", "bp", "--out", str(out), *GRID_ARGS,
               "--backprojection", "voxel", "--time-binning", "5"])
    assert rc == 0
    with h5py.File(out) as f:
        info = json.loads(f.attrs["info"])
    assert info["time_binning"]["factor"] == 5 and info["backprojection"] == "voxel"
    # a bad value is a usage error found before the capture is read
    rc = main(["reconstruct", str(tmp_path / "absent.h5"), "--out", str(out),
               "--time-binning", "fine"])
    assert rc == ExitCode.USAGE
    assert "--time-binning: expected a positive integer or 'grid'" in capsys.readouterr().err
