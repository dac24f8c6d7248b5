"""The demo pipeline and the ``nlosjax demo`` command, at a small size."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from nlosjax import cli, reconstruction
from nlosjax.simulate import demo

SMALL = dataclasses.replace(demo.DemoConfig(), scan_points=12, grid_shape=(16, 16, 16),
                            n_samples=8000)


@pytest.mark.slow  # every method end to end, 40-55 s on 2 cores (the cheap demo tests stay)
def test_demo_runs_every_method_and_writes_outputs(tmp_path):
    out = demo.run_demo(tmp_path / "d", SMALL, "all", verbose=False)
    reconstruction._load_methods()
    names = [r["method"] for r in out["rows"]]
    assert names == list(reconstruction.METHODS) and {"bp", "fbp"} <= set(names)
    for r in out["rows"]:
        assert "error" not in r, r
        assert r["time_s"] > 0 and r.get("warm_s", 1.0) > 0
        assert np.isfinite([r["depth_mean"], r["depth_median"], r["depth_rmse"]]).all()
        assert 0 <= r["depth_mean"] <= r["depth_rmse"] + 1e-12  # mean |e| <= RMS e (Jensen)
        assert (tmp_path / "d" / f"mip_{r['method']}.png").stat().st_size > 1000
        assert (tmp_path / "d" / f"depth_{r['method']}.png").read_bytes()[:4] == b"\x89PNG"
    # backprojection finds the surface of most object columns within a few voxels (2.5 cm)
    bp = next(r for r in out["rows"] if r["method"] == "bp")
    assert bp["depth_median"] < 0.05
    table = (tmp_path / "d" / "table.txt").read_text()
    for name in names:
        assert f"\n{name} " in table
    assert "mean mm" in table and "RMSE mm" in table
    saved = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert [r["method"] for r in saved["rows"]] == names
    assert (tmp_path / "d" / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_is_reproducible(tmp_path):
    cfg = dataclasses.replace(SMALL, scan_points=6, grid_shape=(8, 8, 8), n_samples=2000)
    a = demo.run_demo(tmp_path / "a", cfg, ["bp"], warm=True, plots=False, verbose=False)
    b = demo.run_demo(tmp_path / "b", cfg, ["bp"], warm=False, plots=False, verbose=False)
    keys = ("depth_mean", "depth_median", "depth_rmse", "iou", "mip_psnr")
    assert [a["rows"][0][k] for k in keys] == [b["rows"][0][k] for k in keys]
    assert a["rows"][0]["warm_s"] > 0 and "warm_s" not in b["rows"][0]
    with pytest.raises(ValueError, match="unknown"):
        demo.run_demo(tmp_path / "c", cfg, ["no-such-method"], verbose=False)


def test_demo_command(tmp_path, capsys):
    rc = cli.main(["demo", "--out", str(tmp_path / "cli"), "--scan", "6", "--grid", "8",
                   "--samples", "2000", "--methods", "bp,fbp", "--no-plots", "--no-warm"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "method" in printed and "\nbp " in printed and "\nfbp " in printed
    assert (tmp_path / "cli" / "table.txt").exists()
    assert not list((tmp_path / "cli").glob("*.png"))


def test_default_methods_are_the_backprojection_cost_ones_and_all_is_every_method():
    reconstruction._load_methods()
    assert demo._methods() == list(demo.DEFAULT_METHODS)
    assert set(demo.DEFAULT_METHODS) < set(reconstruction.METHODS)
    assert demo._methods("all") == demo._methods(["all"]) == list(reconstruction.METHODS)
    assert demo._methods(["lct", "bp"]) == ["lct", "bp"]


@pytest.mark.slow  # the default demo at its full size (its time: benchmarks/bench_demo.py)
def test_default_demo_runs_its_default_methods(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path / "full")]) == 0
    rows = json.loads((tmp_path / "full" / "metrics.json").read_text())["rows"]
    assert [r["method"] for r in rows] == list(demo.DEFAULT_METHODS)
    assert "--methods all" in capsys.readouterr().out
