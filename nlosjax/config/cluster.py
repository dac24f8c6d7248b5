"""Batch runs fanned out on Dask distributed: ``nlosjax run CONFIG ... --cluster ADDRESS``.

:func:`run_batch_cluster` is :func:`nlosjax.config.batch.run_batch` with the runs executed by
the workers of a Dask cluster instead of one after the other in this process. Everything else
is the same code: the configs are validated and expanded here, finished runs are skipped here
(``force`` reruns them), and each remaining run becomes one Dask task that runs the local
runner's one-run code (:func:`nlosjax.config.batch._attempt`: clean folder, reconstruct,
score, write every file atomically, ``result.json`` last) in the worker's process. The results
come back here as they finish and go into the same :class:`~nlosjax.config.batch.BatchResult`,
``batch.json`` and report as a local batch, with the same exit status.

**The output folder must be on a filesystem that this process and every worker see under the
same path** (NFS, Lustre, GPFS, a laptop's disk for a local cluster): workers write their runs'
folders themselves. It is checked: this process writes ``OUT/.cluster.json`` and every worker
must see it (a worker that does not gets a :class:`ClusterError` naming the folder and
itself). Relative paths (the output folder, the configs' folders for data files) are made
absolute here first.

What Dask does, not this module (no scheduler of our own):

* a task per run, key ``nlosjax-run-<batch>/<config name>/<run id>``, ``pure=False``;
* a worker that dies (killed, out of memory, its machine gone) loses its runs, and the
  scheduler reruns them on other workers, up to ``distributed.scheduler.allowed-failures``
  deaths (default 3) before the run is given up with ``KilledWorker`` (recorded as failed);
* an exception outside the run itself (the shared folder not visible, a filesystem error
  writing ``result.json``) is retried ``retries`` times (``Client.submit(retries=...)``);
* a run that fails in its own code (a bad option, a solver error, non-finite voxels) is
  *not* an exception for Dask: it writes its failed ``result.json`` exactly as locally and
  is not retried (the next batch retries it, as locally);
* a reference volume (``metrics.reference``) that is not stored yet is one task of its own,
  and the runs scored against it depend on it (computed once, not by every worker at once).

Each worker process keeps the measurement and grids of the runs it ran, as the local runner
does, so runs sharing data reuse them when they land on the same worker; the others
simulate or load the data again.

A run killed part-way leaves complete files or none and no ``result.json`` (atomic writes), so
its rerun starts from a clean folder, as after a killed local batch; a batch stopped here
(Ctrl-C, exit status 130) cancels its tasks and the next one skips the finished runs.

JAX in the workers: a local cluster (``address="local"``) starts worker processes with
``XLA_PYTHON_CLIENT_PREALLOCATE=false`` (no worker grabs most of a GPU's memory) and
``JAX_PLATFORMS=cpu`` unless this process sets ``JAX_PLATFORMS`` (``worker_env`` overrides
either); the tasks set ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` too where JAX has not started
yet, and switch double precision on or off as it is in this process. Workers started by hand
should be started with the variables set, one thread each, and nlosjax installed at the same
version::

    dask scheduler                                   # on one machine: tcp://HOST:8786
    XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=cpu \\
        dask worker tcp://HOST:8786 --nworkers 4 --nthreads 1   # on each machine
    nlosjax run sweep.yaml --out /shared/runs --cluster tcp://HOST:8786

On SLURM, PBS and the like, ``dask-jobqueue`` starts the workers as jobs; pass its client
(or its scheduler address) here.

``dask[distributed]`` is an optional dependency (``pip install nlosjax[cluster]``); it is
imported only here, and only when a cluster batch is run.
"""

from __future__ import annotations

import contextlib
import os
import platform
import sys
import threading
import time
import uuid
from pathlib import Path

from ..progress import progress
from . import batch as B
from . import schema as S

__all__ = ["run_batch_cluster", "start_local_cluster", "worker_env", "ClusterError", "MARKER"]

#: written into the output folder before the runs are sent; every worker must see it
MARKER = ".cluster.json"


class ClusterError(RuntimeError):
    """The cluster cannot be used: the scheduler cannot be reached, Dask is not installed,
    a worker does not see the output folder."""


def _distributed():
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise ClusterError("--cluster needs Dask distributed: pip install 'nlosjax[cluster]' "
                           "(or 'dask[distributed]')") from exc
    return distributed


def worker_env(extra: dict | None = None) -> dict:
    """Environment of the worker processes of a local cluster: JAX on the CPU (unless this
    process sets ``JAX_PLATFORMS``), no GPU memory preallocation, this process's precision."""
    import jax

    env = {"JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS") or "cpu",
           "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
           "JAX_ENABLE_X64": "1" if jax.config.jax_enable_x64 else "0",
           "NLOSJAX_PROGRESS": "0"}
    env.update({k: str(v) for k, v in (extra or {}).items()})
    return env


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def start_local_cluster(n_workers: int | None = None, threads_per_worker: int = 1,
                        env: dict | None = None, **kwargs):
    """A Dask ``LocalCluster`` of worker *processes* (a killed worker really loses its
    process), ``threads_per_worker`` threads each, the JAX environment of :func:`worker_env`
    (``env`` adds or overrides variables), its dashboard on a free port. ``n_workers``
    defaults to the cores available (each worker's XLA uses several threads: on one machine a
    few workers are usually as fast as many). Other keyword arguments go to
    ``LocalCluster``."""
    distributed = _distributed()
    n = n_workers if n_workers is not None else _cores()
    if n < 1 or threads_per_worker < 1:
        raise ValueError(f"n_workers and threads_per_worker must be >= 1, got {n} and "
                         f"{threads_per_worker}")
    kwargs.setdefault("dashboard_address", ":0")  # a free port: no clash, no warning
    return distributed.LocalCluster(n_workers=n, threads_per_worker=threads_per_worker,
                                    processes=True, env=worker_env(env), **kwargs)


@contextlib.contextmanager
def _connect(address, *, n_workers, threads_per_worker, timeout, env):
    """Yields ``(client, description)``; closes what it opened."""
    distributed = _distributed()
    if isinstance(address, distributed.Client):
        yield address, f"the Dask client of {address.scheduler.address}"
        return
    if address is None:
        try:
            client = distributed.default_client()
        except ValueError:  # there is none
            client = None
        if client is not None:
            yield client, f"the default Dask client of {client.scheduler.address}"
            return
        import dask

        address = dask.config.get("scheduler-address", None) or "local"
    if timeout is None:
        import dask
        from dask.utils import parse_timedelta

        timeout = parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), "s")
    if address == "local":
        with start_local_cluster(n_workers, threads_per_worker, env) as cluster, \
                distributed.Client(cluster, timeout=timeout) as client:
            yield client, (f"a local Dask cluster of {len(cluster.workers)} worker processes "
                           f"({threads_per_worker} thread(s) each)")
        return
    if not isinstance(address, str):
        raise TypeError(f"address: expected a scheduler address, 'local', None or a "
                        f"distributed.Client, got {type(address).__name__}")
    try:
        client = distributed.Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(
            f"cannot reach the Dask scheduler at {address!r} within {timeout:g} s "
            f"({type(exc).__name__}: {exc}); start one with `dask scheduler` (and workers with "
            f"`dask worker {address}`), or use --cluster local") from exc
    with client:
        yield client, f"the Dask scheduler at {address}"


# ---------------------------------------------------------------------------------------------
# the worker side
# ---------------------------------------------------------------------------------------------
_STATE: dict = {}  # (batch token, thread) -> context, per worker process
_STATE_LOCK = threading.Lock()


def _sees(marker: str) -> bool:
    return Path(marker).is_file()


def _check_shared(out: Path) -> None:
    marker = out / MARKER
    for _ in range(20):  # a network filesystem may take a moment to show a new file
        if marker.is_file():
            return
        time.sleep(0.1)
    raise ClusterError(f"worker on {platform.node()} (pid {os.getpid()}) does not see the "
                       f"output folder {out} (no {MARKER} in it): the output folder must be on "
                       f"a filesystem shared by the client and every worker, under the same "
                       f"path")


def _worker_context(spec: dict) -> dict:
    key = (spec["token"], threading.get_ident())
    with _STATE_LOCK:
        ctx = _STATE.get(key)
        if ctx is None:
            for k in [k for k in _STATE if k[0] != spec["token"]]:
                del _STATE[k]  # the caches of an earlier batch
            env = B.environment()
            env["command"] = spec["command"]
            env["cluster"] = {"scheduler": spec["scheduler"], "worker": _worker_address()}
            ctx = _STATE[key] = B._context(Path(spec["out"]), spec["sha256"], env)
    return ctx


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def _reference_on_worker(run: S.Run, spec: dict) -> str | None:
    """The reference volume of ``run``'s data and grid, once for the runs that share it
    (they depend on this task and then read it). A failure is returned, not raised: each run
    then tries again and records the error itself, as in a local batch."""
    _setup_jax(spec)
    _check_shared(Path(spec["out"]))
    ctx = _worker_context(spec)
    try:
        prepared = ctx["data"].get(run.data_key, lambda: B._prepare_data(run))
        grid = ctx["grids"].get(run.grid_key, lambda: B._make_grid(run, prepared.measurement))
        B._reference(run, prepared, grid, ctx["out"])
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def _setup_jax(spec: dict) -> None:
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # if JAX is not started
    import jax

    jax.config.update("jax_enable_x64", spec["x64"])


def _run_on_worker(run: S.Run, folder: str, spec: dict, reference=None) -> dict:
    """One Dask task: one run, written into its folder by this worker (the batch's code).
    ``reference``: the result of the run's reference task (Dask runs that task first)."""
    _setup_jax(spec)
    folder = Path(folder)
    _check_shared(Path(spec["out"]))
    where = {"worker": _worker_address(), "pid": os.getpid()}
    if not spec["force"] and B.is_finished(folder):
        # an earlier attempt of this task finished the run; its worker died before reporting
        res = B._read_result(folder) or {}
        rr = B.RunResult(run.name, run.run_id, run.method.method, run.params, "ok", folder,
                         elapsed_s=float(res.get("elapsed_s") or 0.0))
        return {"result": rr, "line": "ok (finished by an earlier attempt)", **where}
    rr, line = B._attempt(run, folder, _worker_context(spec))
    return {"result": rr, "line": line, **where}


# ---------------------------------------------------------------------------------------------
# the client side
# ---------------------------------------------------------------------------------------------
def _absolute(run: S.Run) -> S.Run:
    """The run with absolute paths (workers do not share this process's working folder)."""
    import dataclasses

    return dataclasses.replace(
        run, base_dir=Path(run.base_dir).resolve(),
        source=None if run.source is None else Path(run.source).resolve())


def run_batch_cluster(configs, out, *, address=None, n_workers: int | None = None,
                      threads_per_worker: int = 1, retries: int = 2, force: bool = False,
                      report: bool = True, show_progress: bool | None = None,
                      quiet: bool = False, log=None, timeout: float | None = None,
                      worker_env: dict | None = None) -> B.BatchResult:
    """Run configs and their sweeps on a Dask cluster; see the module docstring.

    Parameters
    ----------
    configs, out, force, report, show_progress, quiet, log
        As :func:`nlosjax.config.batch.run_batch`. ``out`` must be on a filesystem shared
        with every worker (same path).
    address : str, distributed.Client or None
        ``"tcp://host:port"`` of a running scheduler; ``"local"`` starts a local cluster of
        ``n_workers`` processes for this batch (:func:`start_local_cluster`); a
        ``distributed.Client`` is used as it is (and left open); ``None``: the default Dask
        client if there is one, else the ``scheduler-address`` of the Dask config, else
        ``"local"``.
    n_workers, threads_per_worker, worker_env
        Of a local cluster only: worker processes (default: the cores available), threads
        per worker (1: JAX uses several threads itself), extra environment variables.
    retries : int
        Dask retries of a task that raised outside the run itself (a run's own failure is
        recorded, not retried; a dead worker's runs are rerun by the scheduler anyway).
    timeout : float, optional
        Seconds to wait for the scheduler (default: Dask's ``distributed.comm.timeouts.connect``,
        30 s unless configured, e.g. ``DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s``).

    Returns
    -------
    BatchResult
        As :func:`~nlosjax.config.batch.run_batch`; ``exit_code`` 0 when every run finished.

    Raises
    ------
    ClusterError
        The scheduler cannot be reached, Dask is not installed, or a worker does not see the
        output folder; nothing has run then.
    """
    out = Path(out).resolve()
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    started = B._now()
    say = B._Say(quiet, log)
    distributed = _distributed()
    with _connect(address, n_workers=n_workers, threads_per_worker=threads_per_worker,
                  timeout=timeout, env=worker_env) as (client, where):
        out.mkdir(parents=True, exist_ok=True)
        loaded, config_errors, runs = B._plan(configs, out, say)
        runs = [_absolute(r) for r in runs]
        import jax

        token = uuid.uuid4().hex[:8]
        scheduler = client.scheduler.address
        B._write_json(out / MARKER, {"batch": token, "scheduler": scheduler,
                                     "started": started, "host": platform.node(),
                                     "pid": os.getpid()})
        try:
            seen = client.run(_sees, str(out / MARKER))
        except Exception as exc:  # a worker that cannot even import nlosjax, say
            raise ClusterError(f"cannot run nlosjax on the workers of {scheduler} "
                               f"({type(exc).__name__}: {exc}); install nlosjax (the same "
                               f"version) on every worker") from exc
        blind = [w for w, ok in seen.items() if not ok]
        if blind:
            raise ClusterError(
                f"the worker(s) {', '.join(sorted(blind))} do not see the output folder {out}: "
                f"it must be on a filesystem shared by the client and every worker, under the "
                f"same path")
        spec = {"token": token, "out": str(out), "force": force, "scheduler": scheduler,
                "x64": bool(jax.config.jax_enable_x64), "sha256": B._hashes(loaded),
                "command": list(sys.argv)}
        n_workers_now = len(client.scheduler_info().get("workers", {}))
        say(f"{len(runs)} run(s) on {where} ({n_workers_now} worker(s) now); results in {out}")
        results: dict[int, B.RunResult] = {}
        futures = {}
        references: dict = {}  # reference folder -> its task
        interrupted = False
        bar = progress(total=len(runs), desc="nlosjax run", unit="run",
                       enabled=False if quiet else show_progress)
        say.bar = bar
        try:
            for i, run in enumerate(runs):
                folder = B.run_folder(out, run)
                if not force and B.is_finished(folder):
                    results[i] = B._skip(run, folder)
                    say(f"[{i + 1}/{len(runs)}] {run.name}/{run.run_id}: finished before, "
                        f"skipped")
                    bar.update()
                    continue
                ref = None
                if run.config.metrics.reference is not None:
                    ref_folder = B._reference_folder(run, out)
                    if not B.is_finished(ref_folder):
                        if ref_folder not in references:  # one task for the runs sharing it
                            references[ref_folder] = client.submit(
                                _reference_on_worker, run, spec, pure=False, retries=retries,
                                key=f"nlosjax-ref-{token}/{run.name}/{ref_folder.name}")
                        ref = references[ref_folder]
                fut = client.submit(_run_on_worker, run, str(folder), spec, ref, pure=False,
                                    retries=retries,
                                    key=f"nlosjax-run-{token}/{run.name}/{run.run_id}")
                futures[fut] = i
            for fut in distributed.as_completed(list(futures)):
                i = futures.pop(fut)
                run = runs[i]
                folder = B.run_folder(out, run)
                try:
                    done = fut.result()
                    rr, line = done["result"], f"{done['line']} [{done['worker']}]"
                except Exception as exc:  # raised `retries` + 1 times, or KilledWorker
                    rr = B.RunResult(run.name, run.run_id, run.method.method, run.params,
                                     "failed", folder,
                                     error=f"cluster: {type(exc).__name__}: {exc}")
                    if B._read_result(folder) is None:  # no attempt recorded anything
                        folder.mkdir(parents=True, exist_ok=True)
                        B._write_failed(run, folder, "cluster", exc, 0.0)
                    line = f"FAILED on the cluster ({type(exc).__name__}: {exc})"
                results[i] = rr
                say.run_line(rr, f"[{i + 1}/{len(runs)}] {run.name}/{run.run_id}: {line}")
                bar.update()
        except KeyboardInterrupt:
            interrupted = True
            client.cancel(list(futures) + list(references.values()))
            say("interrupted: finished runs are kept; run the same command again to go on")
        finally:
            bar.close()
            say.bar = None
    ordered = [results[i] for i in sorted(results)]
    return B._finish(out, started, loaded, config_errors, runs, ordered, interrupted, report,
                     say, extra={"cluster": {"scheduler": scheduler, "batch": token}})
