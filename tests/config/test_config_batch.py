"""``nlosjax run``: a tiny batch end to end, failures, restarts after interruptions and kills."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from config_helpers import TINY, temp_files, write

import nlosjax as nj
from nlosjax import cli, planning, reconstruction
from nlosjax.cli import ExitCode
from nlosjax.config import batch, schema

PNG = b"\x89PNG\r\n\x1a\n"


def tiny(tmp_path, methods="[bp, {method: fbp, sweep: {filter: [laplacian, depth]}}]",
         extra="", name="tiny.yaml") -> Path:
    return write(tmp_path, TINY + f"methods: {methods}\n" + extra, name)


def count_reconstructions(monkeypatch):
    calls = []
    real = planning.reconstruct

    def counting(meas, grid=None, method="fbp", **kw):
        calls.append(method)
        return real(meas, grid, method, **kw)

    monkeypatch.setattr(planning, "reconstruct", counting)
    return calls


def test_tiny_batch_end_to_end(tmp_path):
    cfg = tiny(tmp_path)
    out = tmp_path / "out"
    res = batch.run_batch([cfg], out, quiet=True)
    assert res.exit_code == 0 and res.n_failed == 0 and not res.interrupted
    assert [r.status for r in res.runs] == ["ok"] * 3
    runs = schema.expand(schema.load_config(cfg))
    for run in runs:
        folder = out / "tiny" / run.run_id
        assert batch.is_finished(folder)
        result = json.loads((folder / "result.json").read_text())
        assert result["status"] == "ok" and set(result["files"]) == set(batch.OUTPUT_FILES) - {
            "result.json"}
        with h5py.File(folder / "albedo.h5", "r") as f:
            albedo = f["albedo"][...]
            assert albedo.shape == (8, 8, 8) and albedo.dtype == np.float32
            assert np.all(np.isfinite(albedo)) and albedo.max() > 0
            np.testing.assert_allclose(f.attrs["lo"], [-0.3, -0.3, 0.2])
            np.testing.assert_allclose(f.attrs["hi"], [0.3, 0.3, 0.6])
            assert f.attrs["method"] == run.method.method
        # the one reconstruction writer: nj.load gives the volume back with its grid and run
        back = nj.load(folder / "albedo.h5")
        assert isinstance(back, reconstruction.Reconstruction)
        np.testing.assert_array_equal(back.albedo, albedo)
        assert back.grid.shape == (8, 8, 8) and back.info["method"] == run.method.method
        assert back.info["provenance"] == {"run_id": run.run_id}
        for view in ("xy", "xz", "yz"):
            png = (folder / f"mip_{view}.png").read_bytes()
            assert png[:8] == PNG and len(png) > 2000
        depth = (folder / "depth.png").read_bytes()
        assert depth[:8] == PNG and len(depth) > 2000
        rec = json.loads((folder / "metrics.json").read_text())
        m = rec["metrics"]
        for k in ("depth_mean", "depth_median", "depth_rmse", "iou", "mip_psnr", "volume_error",
                  "chamfer"):
            assert np.isfinite(m[k]), k
        assert 0 <= m["depth_mean"] <= m["depth_rmse"] + 1e-12 and 0 <= m["iou"] <= 1
        t = rec["timings"]
        assert t["time_total_s"] > 0 and t["time_warm_s"] > 0 and t["time_apply_s"] > 0
        assert rec["params"] == run.params and rec["grid"]["shape"] == [8, 8, 8]
        prov = json.loads((folder / "provenance.json").read_text())
        assert prov["resolved"]["method"] == run.method.method
        assert prov["resolved"]["data"]["simulate"]["scan_points"] == 6
        assert prov["config_sha256"] == schema.load_config(cfg).sha256
        assert prov["versions"]["numpy"] == np.__version__
        assert prov["versions"]["nlosjax"] is not None
        # the precision the run used: float32, the suite's (and JAX's) default
        assert prov["device"]["platform"] == "cpu" and prov["device"]["x64"] is False
        assert "revision" in prov["git"] and prov["started"] <= prov["finished"]
    # the depth filter sweep really ran two different filters
    fbp = [r for r in runs if r.method.method == "fbp"]
    vols = [h5py.File(out / "tiny" / r.run_id / "albedo.h5", "r")["albedo"][...] for r in fbp]
    assert not np.allclose(vols[0], vols[1])
    index = json.loads((out / "batch.json").read_text())
    assert index["counts"] == {"ok": 3, "skipped": 0, "failed": 0}
    assert {r["run_id"] for r in index["runs"]} == {r.run_id for r in runs}
    md = (out / "report.md").read_text()
    assert all(r.run_id in md for r in runs) and "★" in md and "depth RMSE (mm)" in md
    assert (out / "report.png").read_bytes()[:8] == PNG
    assert not temp_files(out)


def test_finished_runs_are_skipped_and_damaged_ones_redone(tmp_path, monkeypatch):
    cfg = tiny(tmp_path)
    out = tmp_path / "out"
    assert batch.run_batch([cfg], out, quiet=True, report=False).exit_code == 0
    calls = count_reconstructions(monkeypatch)
    res = batch.run_batch([cfg], out, quiet=True, report=False)
    assert [r.status for r in res.runs] == ["skipped"] * 3 and calls == []
    # a finished run that lost one of its files is not finished any more
    victim = res.runs[1].folder
    (victim / "mip_xz.png").unlink()
    res = batch.run_batch([cfg], out, quiet=True, report=False)
    assert [r.status for r in res.runs] == ["skipped", "ok", "skipped"]
    assert calls == ["fbp", "fbp"]  # the redone run, and its warm timing call
    assert (victim / "mip_xz.png").read_bytes()[:8] == PNG
    # force reruns everything
    calls.clear()
    res = batch.run_batch([cfg], out, quiet=True, report=False, force=True)
    assert [r.status for r in res.runs] == ["ok"] * 3 and len(calls) == 6


def test_a_failing_run_does_not_stop_the_batch(tmp_path, capsys):
    cfg = tiny(tmp_path, methods="[{method: fbp, sweep: {filter: [laplacian, no-such-filter, "
                                 "depth]}}]")
    out = tmp_path / "out"
    rc = cli.main(["run", str(cfg), "--out", str(out)])
    assert rc == ExitCode.FAILED  # any failed run; how many is printed
    captured = capsys.readouterr()
    assert "2 of 3 runs finished" in captured.out and "FAILED" not in captured.out
    assert "FAILED" in captured.err and "nlosjax run: error: 1 of 3 runs failed" in captured.err
    index = json.loads((out / "batch.json").read_text())
    assert [r["status"] for r in index["runs"]] == ["ok", "failed", "ok"]
    failed = out / index["runs"][1]["folder"]
    res = json.loads((failed / "result.json").read_text())
    assert res["status"] == "failed" and res["stage"] == "reconstruct"
    assert "filter: expected one of" in res["error"] and "Traceback" in res["traceback"]
    assert not (failed / "albedo.h5").exists() and not batch.is_finished(failed)
    md = (out / "report.md").read_text()
    assert "Failed runs" in md and "no-such-filter" in md
    # run again: the failure is retried (and fails again), the finished runs are skipped
    rc = cli.main(["run", str(cfg), "--out", str(out), "--no-report"])
    assert rc == ExitCode.FAILED
    index = json.loads((out / "batch.json").read_text())
    assert [r["status"] for r in index["runs"]] == ["skipped", "failed", "skipped"]


def test_an_invalid_config_does_not_stop_the_others(tmp_path, capsys):
    good = tiny(tmp_path, methods="[bp]")
    bad = write(tmp_path, "grid: {shap: [8, 8, 8]}\n", "bad.yaml")
    out = tmp_path / "out"
    rc = cli.main(["run", str(bad), str(good), str(tmp_path / "absent.yaml"), "--out",
                   str(out), "--no-report"])
    assert rc == ExitCode.DATA  # two configs did not validate (no run failed): bad input
    captured = capsys.readouterr()
    assert "grid.shap: unknown key" in captured.err and "shap" not in captured.out
    assert "2 configs invalid" in captured.err
    index = json.loads((out / "batch.json").read_text())
    assert [r["status"] for r in index["runs"]] == ["ok"]
    assert len(index["config_errors"]) == 2
    # two configs of one name would share a folder: the second is refused
    twin = tiny(tmp_path, methods="[fbp]", name="twin.yaml")
    res = batch.run_batch([good, twin], out, quiet=True, report=False)
    assert res.n_failed == 1 and "already the name" in res.config_errors[0][1]


def test_interrupted_run_leaves_no_partial_output_and_is_redone(tmp_path, monkeypatch):
    """Ctrl-C in the middle of writing a run's files: finished runs stay, the run is redone."""
    cfg = tiny(tmp_path)
    out = tmp_path / "out"
    real = batch._write_mips
    seen = []

    def interrupted(folder, *a, **k):
        seen.append(folder)
        if len(seen) == 2:  # the second run: its albedo is written, the images are not
            raise KeyboardInterrupt
        return real(folder, *a, **k)

    monkeypatch.setattr(batch, "_write_mips", interrupted)
    res = batch.run_batch([cfg], out, quiet=True)
    assert res.interrupted and res.exit_code == 130
    assert [r.status for r in res.runs] == ["ok"]
    first, second = seen
    assert batch.is_finished(first) and not batch.is_finished(second)
    assert not (second / "result.json").exists() and not temp_files(out)
    assert (out / "report.md").exists()  # the finished run is reported
    monkeypatch.setattr(batch, "_write_mips", real)
    calls = count_reconstructions(monkeypatch)
    res = batch.run_batch([cfg], out, quiet=True)
    assert [r.status for r in res.runs] == ["skipped", "ok", "ok"]
    assert calls == ["fbp"] * 4  # the interrupted run and the one never started (+ warm calls)
    assert batch.is_finished(second)


def test_write_interrupted_midway_leaves_no_file(tmp_path, monkeypatch):
    """An exception half-way through writing the HDF5 file leaves no file, not a broken one."""
    cfg = tiny(tmp_path, methods="[bp]")
    out = tmp_path / "out"
    real = h5py.Group.create_dataset

    def half_written(self, name, *a, **k):
        real(self, name, *a, **k)  # the data is in the temporary file ...
        raise KeyboardInterrupt  # ... when the process is stopped

    monkeypatch.setattr(h5py.Group, "create_dataset", half_written)
    res = batch.run_batch([cfg], out, quiet=True, report=False)
    assert res.interrupted and res.runs == []
    folder = next((out / "tiny").iterdir())
    assert not (folder / "albedo.h5").exists() and not temp_files(out)
    assert not (folder / "result.json").exists()
    monkeypatch.setattr(h5py.Group, "create_dataset", real)
    # a stale temporary file of a killed process and a truncated output are cleaned up
    (folder / ".albedo.h5.x1y2.h5.tmp").write_bytes(b"\x89HDF partial")
    (folder / "albedo.h5").write_bytes(b"\x89HDF\r\n\x1a\n truncated")
    res = batch.run_batch([cfg], out, quiet=True, report=False)
    assert [r.status for r in res.runs] == ["ok"] and not temp_files(out)
    with h5py.File(folder / "albedo.h5", "r") as f:
        assert f["albedo"].shape == (8, 8, 8)


KILL_SCRIPT = """
import sys
from nlosjax.cli import main
sys.exit(main(["run", sys.argv[1], "--out", sys.argv[2], "--no-report"]))
"""


@pytest.mark.slow  # 16-38 s: a batch process killed mid-run and restarted (the interrupted-run
# and damaged-output tests of this module stay in the default suite)
def test_restart_after_a_killed_batch(tmp_path):
    """SIGKILL a batch process while it writes its second run: the restart skips the first run
    and redoes the second from a clean folder."""
    cfg = tiny(tmp_path, methods="[{method: bp, sweep: {interp: [linear, nearest], falloff: "
                                 "[false, true]}}]")
    out = tmp_path / "out"
    runs = schema.expand(schema.load_config(cfg))
    folders = [batch.run_folder(out, r) for r in runs]
    env = {**os.environ, "NLOSJAX_PROGRESS": "0"}
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(cfg), str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        # the second run has written its volume and is writing its images
        while not ((folders[1] / "albedo.h5").exists() or batch.is_finished(folders[1])):
            if proc.poll() is not None:
                pytest.fail(f"the batch ended before it could be killed: "
                            f"{proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("the second run did not start writing within 120 s")
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    finished = [f for f in folders if batch.is_finished(f)]
    assert batch.is_finished(folders[0]) and len(finished) < len(folders)
    assert finished == folders[: len(finished)]
    stamp = (folders[0] / "result.json").stat().st_mtime_ns
    for f in folders[len(finished):]:
        # no status, so not finished; what is there is complete (atomic writes)
        assert not (f / "result.json").exists()
        if (f / "albedo.h5").exists():
            with h5py.File(f / "albedo.h5", "r") as h:
                assert h["albedo"].shape == (8, 8, 8)
    res = batch.run_batch([cfg], out, quiet=True, report=False)
    assert res.exit_code == 0
    assert [r.status for r in res.runs] == ["skipped"] * len(finished) + ["ok"] * (
        len(folders) - len(finished))
    assert (folders[0] / "result.json").stat().st_mtime_ns == stamp
    assert all(batch.is_finished(f) for f in folders) and not temp_files(out)
    for f in folders:
        with h5py.File(f / "albedo.h5", "r") as h:
            assert np.all(np.isfinite(h["albedo"][...]))


def test_capture_with_a_reference(tmp_path):
    """A capture file (relative path), a derived grid, scores against a reference."""
    from nlosjax.simulate import demo, simulate_measurement

    cfg0 = schema.loads_config(TINY).config.data.simulate
    scene, scan, time_axis, _ = demo.demo_setup(demo.DemoConfig(scan_points=6))
    meas = simulate_measurement(scan, time_axis, scene, cfg0.n_samples, seed=0)
    (tmp_path / "data").mkdir()
    nj.save(tmp_path / "data" / "cap.h5", meas)
    cfg = write(tmp_path, """
        name: cap
        data: {capture: {path: data/cap.h5}}
        grid: {kind: auto, shape: [8, 8, 10]}
        methods: [bp, {method: fbp, options: {filter: depth}}]
        metrics: {reference: {method: bp, options: {falloff: true}}, warm: false}
        outputs: {mips: false, dtype: float64}
    """, "cap.yaml")
    out = tmp_path / "out"
    res = batch.run_batch([cfg], out, quiet=True)
    assert res.exit_code == 0
    for r in res.runs:
        rec = json.loads((r.folder / "metrics.json").read_text())
        assert "depth_rmse" not in rec["metrics"]  # no ground truth for a capture
        assert 0 < rec["metrics"]["ref_volume_error"] <= 1 and rec["grid"]["shape"] == [8, 8, 10]
        assert "time_warm_s" not in rec["timings"]
        assert rec["data"]["kind"] == "capture" and rec["data"]["sha256"]
        assert not (r.folder / "mip_xy.png").exists()
        with h5py.File(r.folder / "albedo.h5", "r") as f:
            assert f["albedo"].dtype == np.float64
    refs = list((out / "cap" / "_reference").iterdir())
    assert len(refs) == 1 and batch.is_finished(refs[0])
    md = (out / "report.md").read_text()
    assert "`ref_volume_error`" in md and refs[0].name not in md


def test_one_measurement_for_the_runs_that_share_it(tmp_path, monkeypatch):
    cfg = tiny(tmp_path, methods="[bp, fbp]", extra="sweep: {data.simulate.seed: [0, 1]}\n")
    made = []
    real = batch._prepare_data

    def counting(run):
        made.append(run.config.data.simulate.seed)
        return real(run)

    monkeypatch.setattr(batch, "_prepare_data", counting)
    res = batch.run_batch([cfg], tmp_path / "out", quiet=True, report=False)
    assert len(res.runs) == 4 and res.exit_code == 0
    assert made == [0, 1]


def test_run_dry_run_and_config_commands(tmp_path, capsys):
    cfg = tiny(tmp_path, methods="[bp]")
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "o"), "--dry-run"]) == 0
    assert "would run" in capsys.readouterr().out and not (tmp_path / "o").exists()
    assert cli.main(["config", "check", str(cfg), "-v"]) == 0
    assert "1 run(s)" in capsys.readouterr().out
    bad = write(tmp_path, "methods: [nope]\n", "bad.yaml")
    assert cli.main(["config", "check", str(bad), str(cfg)]) == ExitCode.DATA
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "o"), "--dry-run"]) == ExitCode.DATA
