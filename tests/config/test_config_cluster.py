"""``nlosjax run --cluster``: a small sweep on a local Dask cluster of two worker processes,
the same results as the local runner, a worker killed part-way, resume, a bad address."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest

pytest.importorskip("distributed")  # in the dev extra: this runs in CI

from config_helpers import TINY, temp_files, write  # noqa: E402

from nlosjax import cli  # noqa: E402
from nlosjax.cli import ExitCode  # noqa: E402
from nlosjax.config import batch, cluster, schema  # noqa: E402

#: scored against a reference volume too (one task of its own on the cluster)
TINY_REF = TINY.replace("metrics: {gt_points: 500}",
                        "metrics: {gt_points: 500, reference: {method: bp, options: {falloff: "
                        "true}}}")
#: 6 runs of a cheap method; the two with ``snr = -1`` fail in their own code (an option of
#: the right type, which the config accepts, refused where the run checks it)
SWEEP = ("methods: [{method: lct, sweep: {snr: [0.1, 1.0, -1.0], "
         "falloff: [false, true]}}]\n")
#: 4 runs that all finish
GOOD = "methods: [{method: bp, sweep: {interp: [linear, nearest], falloff: [false, true]}}]\n"


@pytest.fixture(scope="module")
def client():
    """One local cluster of two worker processes (one thread each) for the module."""
    import cloudpickle
    from distributed import Client

    # the hooks below are sent to the workers with client.run: by value, so the workers need
    # not import this test module (whatever pytest's import mode)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])

    with cluster.start_local_cluster(2) as lc, Client(lc) as c:
        c.wait_for_workers(2, timeout=60)
        yield c
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, client):
    """The sweep run locally and on the cluster, into two folders."""
    root = tmp_path_factory.mktemp("sweep")
    cfg = write(root, TINY_REF + SWEEP, "tiny.yaml")
    t0 = time.perf_counter()
    local = batch.run_batch([cfg], root / "local", quiet=True)
    t_local = time.perf_counter() - t0
    t0 = time.perf_counter()
    dist = cluster.run_batch_cluster([cfg], root / "cluster", address=client, quiet=True)
    t_cluster = time.perf_counter() - t0
    print(f"\nsweep of 6 runs: local {t_local:.1f} s, 2-worker cluster {t_cluster:.1f} s")
    return cfg, root, local, dist


@pytest.mark.slow  # the 6-run sweep locally and on the cluster: 25-34 s on 2 cores
def test_cluster_sweep_gives_the_local_results(sweep):
    cfg, root, local, dist = sweep
    # the two snr = -1 runs, recorded not raised: exit status 1 (FAILED), whatever their number
    assert local.exit_code == dist.exit_code == ExitCode.FAILED
    assert local.n_failed == dist.n_failed == 2
    assert [(r.run_id, r.status) for r in dist.runs] == [(r.run_id, r.status)
                                                        for r in local.runs]
    assert sorted(r.status for r in dist.runs) == ["failed"] * 2 + ["ok"] * 4
    for lr, cr in zip(local.runs, dist.runs, strict=True):
        lf, cf = lr.folder, cr.folder
        assert cf == root / "cluster" / "tiny" / lr.run_id
        lres = json.loads((lf / "result.json").read_text())
        cres = json.loads((cf / "result.json").read_text())
        assert cres["status"] == lres["status"]
        if lr.status == "failed":
            # failed in the run's own code on the worker: written exactly as locally
            assert cres["stage"] == lres["stage"] == "reconstruct"
            assert cres["error"] == lres["error"] and "Traceback" in cres["traceback"]
            assert cr.error == lr.error and not (cf / "albedo.h5").exists()
            continue
        assert batch.is_finished(cf) and cres["files"] == lres["files"]
        with h5py.File(lf / "albedo.h5", "r") as a, h5py.File(cf / "albedo.h5", "r") as b:
            np.testing.assert_allclose(b["albedo"][...], a["albedo"][...], rtol=1e-9,
                                       atol=1e-12)
            assert b["albedo"].dtype == a["albedo"].dtype
        lm = json.loads((lf / "metrics.json").read_text())
        cm = json.loads((cf / "metrics.json").read_text())
        assert cm["metrics"].keys() == lm["metrics"].keys()
        assert "ref_volume_error" in lm["metrics"]
        for k, v in lm["metrics"].items():
            if v is None:  # not finite (the run that is the reference: MIP PSNR = inf)
                assert cm["metrics"][k] is None, k
                continue
            assert cm["metrics"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
        assert cm["params"] == lm["params"] and cm["grid"] == lm["grid"]
        prov = json.loads((cf / "provenance.json").read_text())
        # the workers ran in this process's precision: float32, the suite's default
        assert prov["device"]["platform"] == "cpu" and prov["device"]["x64"] is False
        assert prov["cluster"]["worker"].startswith("tcp://")
        assert prov["config_sha256"] == schema.load_config(cfg).sha256
        assert prov["config_file"] == str(cfg.resolve())
        for view in ("xy", "xz", "yz"):
            assert (cf / f"mip_{view}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the one reference volume, computed once on a worker, equal to the local one
    (lref,) = (root / "local" / "tiny" / "_reference").iterdir()
    (cref,) = (root / "cluster" / "tiny" / "_reference").iterdir()
    assert cref.name == lref.name and batch.is_finished(cref)
    with h5py.File(lref / "albedo.h5", "r") as a, h5py.File(cref / "albedo.h5", "r") as b:
        np.testing.assert_allclose(b["albedo"][...], a["albedo"][...], rtol=1e-9, atol=1e-12)
    index = json.loads((root / "cluster" / "batch.json").read_text())
    assert index["counts"] == {"ok": 4, "skipped": 0, "failed": 2}
    assert index["cluster"]["scheduler"].startswith("tcp://")
    assert [r["run_id"] for r in index["runs"]] == [r.run_id for r in local.runs]
    md = (root / "cluster" / "report.md").read_text()
    assert all(r.run_id in md for r in local.runs) and "Failed runs" in md
    assert not temp_files(root)


@pytest.mark.slow  # needs the sweep (the default suite keeps the retried-error cluster run)
def test_a_second_cluster_batch_skips_finished_runs(sweep, client):
    cfg, root, _, first = sweep
    out = root / "cluster"
    ok = [r for r in first.runs if r.status == "ok"]
    stamps = {r.run_id: (r.folder / "result.json").stat().st_mtime_ns for r in ok}
    # a finished run that lost a file is redone, the others are skipped
    victim = ok[1].folder
    (victim / "mip_xz.png").unlink()
    res = cluster.run_batch_cluster([cfg], out, address=client, quiet=True, report=False)
    status = {r.run_id: r.status for r in res.runs}
    assert status[ok[1].run_id] == "ok" and batch.is_finished(victim)
    assert [status[r.run_id] for r in ok if r is not ok[1]] == ["skipped"] * 3
    assert sorted(v for k, v in status.items() if k not in stamps) == ["failed"] * 2  # retried
    for r in ok:
        if r is not ok[1]:
            assert (r.folder / "result.json").stat().st_mtime_ns == stamps[r.run_id]
    assert res.exit_code == ExitCode.FAILED


@pytest.mark.slow  # 9 s: starts its own local cluster (the sweep test keeps one in the default)
def test_cli_cluster_local(sweep, capsys):
    """``nlosjax run --cluster local --workers 1``: a cluster of its own for the batch (every
    run finished before: skipped, so the worker runs no JAX, a cheap test)."""
    cfg, root, _, _ = sweep
    good = write(root / "good", TINY.replace("name: tiny", "name: good") + GOOD, "good.yaml")
    out = root / "cli"
    batch.run_batch([good], out, quiet=True, report=False)
    rc = cli.main(["run", str(good), "--out", str(out), "--cluster", "local", "--workers", "1",
                   "--no-report"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "local Dask cluster of 1 worker" in printed and "4 of 4 runs finished (4 before)" \
        in printed
    index = json.loads((out / "batch.json").read_text())
    assert index["counts"] == {"ok": 0, "skipped": 4, "failed": 0}
    assert cli.main(["run", str(good), "--out", str(out), "--workers", "2"]) == ExitCode.USAGE
    assert "--workers needs --cluster local" in capsys.readouterr().err


def test_dask_is_imported_only_for_a_cluster_batch():
    code = ("import sys, nlosjax, nlosjax.cli, nlosjax.config.batch, nlosjax.config.report; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    cfg = write(tmp_path, TINY + GOOD, "tiny.yaml")
    address = "tcp://127.0.0.1:9"  # the discard port: nothing listens there
    with pytest.raises(cluster.ClusterError, match=r"cannot reach the Dask scheduler at "
                                                   r"'tcp://127\.0\.0\.1:9'"):
        cluster.run_batch_cluster([cfg], tmp_path / "out", address=address, timeout=1)
    assert not (tmp_path / "out").exists()  # nothing ran, nothing was written
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        rc = cli.main(["run", str(cfg), "--out", str(tmp_path / "out"), "--cluster", address])
    assert rc == ExitCode.UNAVAILABLE
    err = capsys.readouterr().err
    assert "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'" in err and "dask scheduler" \
        in err


# ---------------------------------------------------------------------------------------------
# a worker killed part-way
# ---------------------------------------------------------------------------------------------
def _install_gate(lock: str, pid_file: str, target: str) -> None:
    """On a worker: the first attempt of the run into ``target`` (on any worker) stops after
    writing its volume, before its images, and waits to be killed; later attempts pass."""
    import os
    import time

    from nlosjax.config import batch

    real = getattr(batch._write_mips, "real", batch._write_mips)

    def gated(folder, *a, **k):
        if str(folder) == target:
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass  # stopped once already: this is the rerun
            else:
                os.close(fd)
                with open(pid_file + ".part", "w") as f:
                    f.write(str(os.getpid()))
                os.replace(pid_file + ".part", pid_file)
                time.sleep(120)  # until SIGKILL
        return real(folder, *a, **k)

    gated.real = real
    batch._write_mips = gated


def _remove_gate() -> None:
    from nlosjax.config import batch

    batch._write_mips = getattr(batch._write_mips, "real", batch._write_mips)


@pytest.mark.slow  # 10 s: kills a worker and waits for Dask to reschedule
def test_sweep_completes_when_a_worker_is_killed(tmp_path, client):
    cfg = write(tmp_path, TINY + GOOD, "tiny.yaml")
    out = tmp_path / "out"
    runs = schema.expand(schema.load_config(cfg))
    target = batch.run_folder(out, runs[1])
    lock, pid_file = tmp_path / "gate.lock", tmp_path / "gate.pid"
    client.run(_install_gate, str(lock), str(pid_file), str(target))
    box: dict = {}

    def sweep():
        try:
            box["result"] = cluster.run_batch_cluster([cfg], out, address=client, quiet=True)
        except BaseException as exc:  # noqa: B036 - handed to the test thread
            box["error"] = exc

    thread = threading.Thread(target=sweep, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 90
        while not pid_file.exists():
            assert thread.is_alive(), box
            assert time.monotonic() < deadline, "the gated run did not start within 90 s"
            time.sleep(0.02)
        pid = int(pid_file.read_text())
        assert pid in client.run(os.getpid).values()  # one of this cluster's workers
        # part-way: the run's volume is written, its images and result.json are not
        assert (target / "albedo.h5").exists() and not (target / "result.json").exists()
        killed_at = time.time()
        os.kill(pid, signal.SIGKILL)
        thread.join(120)
        assert not thread.is_alive(), "the sweep did not finish after the kill"
    finally:
        client.run(_remove_gate)
    assert "error" not in box, box
    res = box["result"]
    assert res.exit_code == 0 and [r.status for r in res.runs] == ["ok"] * len(runs)
    assert pid not in client.run(os.getpid).values()  # the nanny started a new process
    # the killed run was redone from a clean folder, on another worker or the restarted one
    assert (target / "result.json").stat().st_mtime > killed_at
    for r in runs:
        folder = batch.run_folder(out, r)
        assert batch.is_finished(folder)
        result = json.loads((folder / "result.json").read_text())
        assert result["status"] == "ok"
        for name in result["files"]:
            if name.endswith(".json"):
                json.loads((folder / name).read_text())
        with h5py.File(folder / "albedo.h5", "r") as f:
            assert f["albedo"].shape == (8, 8, 8) and np.all(np.isfinite(f["albedo"][...]))
    assert not temp_files(out)
    index = json.loads((out / "batch.json").read_text())
    assert index["counts"] == {"ok": 4, "skipped": 0, "failed": 0}


def _install_broken_attempt(target: str, attempts: str) -> None:
    """On a worker: the run into ``target`` raises outside its own code (as a filesystem error
    writing its ``result.json`` would); every attempt appends a line to ``attempts``."""
    from nlosjax.config import batch

    real = getattr(batch._attempt, "real", batch._attempt)

    def broken(run, folder, ctx):
        if str(folder) == target:
            with open(attempts, "a") as f:
                f.write("attempt\n")
            raise OSError("disk on fire")
        return real(run, folder, ctx)

    broken.real = real
    batch._attempt = broken


def _remove_broken_attempt() -> None:
    from nlosjax.config import batch

    batch._attempt = getattr(batch._attempt, "real", batch._attempt)


@pytest.mark.slow  # 11 s of retries on a local Dask cluster
def test_an_error_outside_the_run_is_retried_then_recorded(tmp_path, client):
    cfg = write(tmp_path, TINY + "methods: [{method: bp, sweep: {falloff: [false, true]}}]\n",
                "tiny.yaml")
    out = tmp_path / "out"
    runs = schema.expand(schema.load_config(cfg))
    target = batch.run_folder(out, runs[0])
    attempts = tmp_path / "attempts.txt"
    client.run(_install_broken_attempt, str(target), str(attempts))
    try:
        res = cluster.run_batch_cluster([cfg], out, address=client, quiet=True, report=False,
                                        retries=1)
    finally:
        client.run(_remove_broken_attempt)
    assert attempts.read_text().count("attempt") == 2  # the first try and one Dask retry
    assert res.exit_code == 1 and [r.status for r in res.runs] == ["failed", "ok"]
    assert "OSError: disk on fire" in res.runs[0].error
    result = json.loads((target / "result.json").read_text())
    assert result["status"] == "failed" and result["stage"] == "cluster"
    assert "disk on fire" in result["error"] and batch.is_finished(res.runs[1].folder)
