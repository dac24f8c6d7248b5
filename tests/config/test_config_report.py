"""The speed-against-error report: Pareto front, table, plot."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nlosjax.config import report


def test_pareto_front_keeps_the_non_dominated_points():
    speed = [1.0, 2.0, 3.0, 0.5, 2.0, np.nan]
    error = [5.0, 3.0, 3.5, 9.0, 3.0, 0.1]
    front = report.pareto_front(speed, error)
    # 3 is dominated by 1 (faster and better); 1 and 4 tie exactly and neither dominates
    assert front.tolist() == [True, True, False, True, True, False]
    # higher is better: the same points with the error negated
    assert report.pareto_front(speed, -np.asarray(error), higher_is_better=True).tolist() == \
        front.tolist()
    assert report.pareto_front([1.0], [1.0]).tolist() == [True]
    assert report.pareto_front([], []).tolist() == []
    with pytest.raises(ValueError, match="one length"):
        report.pareto_front([1.0, 2.0], [1.0])


def fake_run(out, name, run_id, method, status="ok", params=None, metrics=None, timings=None,
             error=None):
    folder = out / name / run_id
    folder.mkdir(parents=True)
    res = {"status": status, "name": name, "run_id": run_id, "method": method,
           "label": method, "params": params or {}, "files": []}
    if status == "failed":
        res["error"] = error
    (folder / "result.json").write_text(json.dumps(res))
    if status == "ok":
        (folder / "metrics.json").write_text(json.dumps({"metrics": metrics or {},
                                                         "timings": timings or {}}))


def test_report_marks_the_front_and_lists_failures(tmp_path):
    fake_run(tmp_path, "exp", "bp-1", "bp", metrics={"depth_rmse": 0.030, "iou": 0.4},
             timings={"time_total_s": 1.0, "time_warm_s": 0.1})
    fake_run(tmp_path, "exp", "slow-2", "full-cg", metrics={"depth_rmse": 0.010, "iou": 0.6},
             timings={"time_total_s": 9.0})
    fake_run(tmp_path, "exp", "bad-3", "gram-wiener", params={"snr": 10.0},
             metrics={"depth_rmse": 0.050, "iou": 0.3},
             timings={"time_total_s": 2.0, "time_warm_s": 0.5})
    fake_run(tmp_path, "exp", "err-4", "fbp", status="failed", error="ValueError: boom | x")
    fake_run(tmp_path, "other", "a-1", "bp", metrics={"ref_volume_error": 0.5},
             timings={"time_warm_s": 0.2})
    (tmp_path / "exp" / "_reference").mkdir()
    rows = report.collect(tmp_path)
    assert {r["run_id"] for r in rows} == {"bp-1", "slow-2", "bad-3", "err-4", "a-1"}
    assert report.choose_error([r for r in rows if r["name"] == "exp"]) == "depth_rmse"
    assert report.choose_error([r for r in rows if r["name"] == "other"]) == "ref_volume_error"
    md_path, png_path = report.write_report(tmp_path)
    md = md_path.read_text()
    lines = {ln.split("`")[1]: ln for ln in md.splitlines() if ln.startswith("| ") and "`" in ln}
    assert lines["bp-1"].startswith("| ★ |") and lines["slow-2"].startswith("| ★ |")
    assert lines["bad-3"].startswith("|  |")  # slower and worse than bp-1
    assert "9 †" in lines["slow-2"] and "0.1 " in lines["bp-1"]  # warm time where measured
    assert "| 30.0 |" in lines["bp-1"]  # depth errors in mm
    assert "snr=10" in lines["bad-3"]
    assert "Failed runs" in md and "boom \\| x" in lines["err-4"]
    assert "## exp" in md and "## other" in md and "`ref_volume_error`" in md
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # another metric: higher IoU is better, so bad-3 stays off the front
    md = report.write_report(tmp_path, error="iou")[0].read_text()
    lines = {ln.split("`")[1]: ln for ln in md.splitlines() if ln.startswith("| ") and "`" in ln}
    assert lines["slow-2"].startswith("| ★ |") and lines["bad-3"].startswith("|  |")
    with pytest.raises(ValueError, match="no run has the metric"):
        report.write_report(tmp_path, error="nonsense")


def test_report_command(tmp_path, capsys):
    from nlosjax import cli

    fake_run(tmp_path, "exp", "bp-1", "bp", metrics={"depth_rmse": 0.03},
             timings={"time_total_s": 1.0})
    assert cli.main(["report", str(tmp_path), "--speed", "time_total_s"]) == 0
    assert "report.md" in capsys.readouterr().out
    assert "| ★ | `bp-1`" in (tmp_path / "report.md").read_text()
