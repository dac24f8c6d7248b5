"""Batch runs of YAML configs: ``nlosjax run CONFIG [CONFIG ...] --out DIR``.

Every config is validated first (a config that does not validate is reported and counted as a
failure; the others still run), then expanded into its runs (:func:`nlosjax.config.schema.expand`)
and the runs are executed one after the other. Each run writes, into
``DIR/<config name>/<run id>/``:

=====================  ==========================================================================
``albedo.h5``          the volume, a reconstruction file (:mod:`nlosjax.io.volume`, written by
                       the one writer ``nlosjax reconstruct`` and ``nj.save`` use): dataset
                       ``albedo`` [x, y, z], attributes ``lo``, ``hi`` (m), ``method``,
                       ``options`` and ``info`` (JSON), ``run_id``; ``nj.load`` reads it back
``mip_xy.png`` ...     maximum-intensity projections x-y (over z), x-z (over y), y-z (over x)
``depth.png``          depth map: z (m) of the brightest voxel of each x-y column where the MIP
                       reaches 20 % of its maximum, with a colour bar in cm or m
``metrics.json``       scores (simulations: MIP depth errors in m, IoU, MIP PSNR in dB, volume
                       error, Chamfer distance in m; with a reference reconstruction:
                       ``ref_volume_error``, ``ref_mip_psnr``), timings (``time_*_s``: first call
                       with compilation, ``time_warm_s`` a second call), solver info
``provenance.json``    the resolved run config, the config file and its sha256, package
                       versions, the device, the git revision, the command line, time stamps
``result.json``        written last: ``status`` ``ok`` (the run is finished) or ``failed`` with
                       the error and its traceback
=====================  ==========================================================================

Every file is written atomically (a temporary file renamed into place), so an interrupted run
leaves complete files or none. A run is *finished* when its ``result.json`` says ``ok`` and the
files it lists exist; finished runs are skipped when the batch is run again (``force`` reruns
them), every other run is redone from a clean folder (left-over temporary files of a killed
process are removed). The run id hashes everything that determines the result (data, grid,
method, options, metrics settings) but not the ``outputs`` section: an edited config reruns
exactly the runs it changed; ``force`` rewrites the outputs of unchanged ones. A run that
fails records its error and the batch goes on. At the end the batch writes ``DIR/batch.json``
(every config and run with its status) and the report (:mod:`nlosjax.config.report`). Runs
that share their data (methods and method sweeps of one data point) share one loaded or
simulated measurement.

:func:`nlosjax.config.cluster.run_batch_cluster` (``nlosjax run --cluster``) runs the same
batch on Dask workers: the planning, skipping, one-run code (:func:`_attempt`) and the end
(:func:`_finish`) are shared, only the loop over the runs differs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from .._json import to_jsonable as _jsonable
from .._platform import cpu_model
from ..io.atomic import is_temp_name, write_text_atomic
from ..progress import progress
from . import schema as S

__all__ = ["run_batch", "BatchResult", "RunResult", "run_folder", "is_finished", "environment",
           "OUTPUT_FILES", "MIP_VIEWS"]

#: the files a run may write; ``result.json`` is always written last
OUTPUT_FILES = ("albedo.h5", "mip_xy.png", "mip_xz.png", "mip_yz.png", "depth.png",
                "metrics.json", "provenance.json", "result.json")
#: projection name -> (axis projected over, horizontal axis, vertical axis)
MIP_VIEWS = {"xy": (2, 0, 1), "xz": (1, 0, 2), "yz": (0, 1, 2)}
#: ``depth.png`` shows the columns whose MIP reaches this fraction of its maximum
DEPTH_THRESHOLD = 0.2


@dataclasses.dataclass
class RunResult:
    """What happened to one run: ``status`` is ``ok``, ``failed`` or ``skipped`` (finished
    before), ``error`` the message of a failure."""

    name: str
    run_id: str
    method: str
    params: dict
    status: str
    folder: Path
    error: str | None = None
    elapsed_s: float = 0.0


@dataclasses.dataclass
class BatchResult:
    """The outcome of :func:`run_batch`.

    Attributes
    ----------
    out : Path
    runs : list of RunResult
    config_errors : list of (str, str)
        ``(config file, message)`` of the configs that did not validate.
    interrupted : bool
        The batch was stopped by Ctrl-C (KeyboardInterrupt) before its end.
    report : list of Path
        The report files written.
    """

    out: Path
    runs: list
    config_errors: list
    interrupted: bool = False
    report: list = dataclasses.field(default_factory=list)

    @property
    def n_failed(self) -> int:
        """Failed runs plus configs that did not validate."""
        return sum(r.status == "failed" for r in self.runs) + len(self.config_errors)

    @property
    def n_runs_failed(self) -> int:
        """Runs that failed (configs that did not validate not counted)."""
        return sum(r.status == "failed" for r in self.runs)

    @property
    def exit_code(self) -> int:
        """The exit status of ``nlosjax run`` (:class:`nlosjax.cli.ExitCode`): 0 when every run
        finished; 1 (``FAILED``) when any run failed; else 3 (``DATA``) when a config did not
        validate; 130 when interrupted. How many failed is in :attr:`n_failed` and the
        summary line, not in the status."""
        from ..cli import ExitCode

        if self.interrupted:
            return int(ExitCode.INTERRUPTED)
        if self.n_runs_failed:
            return int(ExitCode.FAILED)
        if self.config_errors:
            return int(ExitCode.DATA)
        return int(ExitCode.OK)

    def failure_summary(self) -> str | None:
        """``"2 of 5 runs failed, 1 config invalid"`` (``None`` when nothing failed)."""
        parts = []
        if self.n_runs_failed:
            parts.append(f"{self.n_runs_failed} of {len(self.runs)} runs failed")
        if self.config_errors:
            n = len(self.config_errors)
            parts.append(f"{n} config{'s' if n > 1 else ''} invalid")
        return ", ".join(parts) or None


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
def _write_json(path: Path, obj) -> None:
    write_text_atomic(path, json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def run_folder(out, run: S.Run) -> Path:
    """``out/<config name>/<run id>``."""
    return Path(out) / run.name / run.run_id


def _read_result(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "result.json").read_text())
    except (OSError, ValueError):
        return None


def is_finished(folder) -> bool:
    """Whether the run in ``folder`` finished: ``result.json`` says ok and its files exist."""
    folder = Path(folder)
    res = _read_result(folder)
    if not isinstance(res, dict) or res.get("status") != "ok":
        return False
    files = res.get("files")
    if not isinstance(files, list):
        return False
    return all((folder / f).is_file() and (folder / f).stat().st_size > 0 for f in files)


def _clean(folder: Path) -> None:
    """Make ``folder`` ready for a fresh attempt: status first, then outputs and temp files."""
    folder.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        (folder / "result.json").unlink()
    for p in folder.iterdir():
        if p.is_file() and (p.name in OUTPUT_FILES or is_temp_name(p.name)):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()


# ---------------------------------------------------------------------------------------------
# provenance
# ---------------------------------------------------------------------------------------------
_PACKAGES = ("nlosjax", "jax", "jaxlib", "numpy", "scipy", "equinox", "lineax", "optimistix",
             "jaxopt", "h5py", "trimesh", "matplotlib", "PyYAML", "tqdm")


def _versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _git() -> dict:
    """Revision of the checkout nlosjax is imported from (read-only git calls, no locks)."""
    import nlosjax

    root = Path(nlosjax.__file__).resolve().parents[1]
    out: dict[str, Any] = {"root": str(root), "revision": None, "dirty": None}

    def git(*args):
        r = subprocess.run(["git", "--no-optional-locks", "-C", str(root), *args],
                           capture_output=True, text=True, timeout=10)
        return r.stdout.strip() if r.returncode == 0 else None

    try:
        rev = git("rev-parse", "HEAD")
        if rev:
            out["revision"] = rev
            status = git("status", "--porcelain")
            if status is not None:
                lines = [ln for ln in status.splitlines() if ln.strip()]
                out["dirty"] = bool(lines)
                out["changed_files"] = sum(not ln.startswith("??") for ln in lines)
                out["untracked_files"] = sum(ln.startswith("??") for ln in lines)
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def environment() -> dict:
    """Package versions, device, git revision, host and command line (once per batch)."""
    import jax

    dev = jax.devices()[0]
    return {
        "versions": _versions(),
        "device": {"device": str(dev), "platform": dev.platform,
                   "kind": getattr(dev, "device_kind", None), "count": jax.device_count(),
                   "cpu": cpu_model(),
                   "cores": (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                             else os.cpu_count()),
                   "x64": bool(jax.config.jax_enable_x64)},
        "git": _git(),
        "platform": platform.platform(),
        "host": platform.node(),
        "command": list(sys.argv),
    }


# ---------------------------------------------------------------------------------------------
# data, grids, ground truth, references (shared between runs)
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Prepared:
    measurement: Any
    scene: Any
    info: dict


class _Cache:
    """The last few prepared items by key; a failure is cached too (re-raised for each run)."""

    def __init__(self, size: int = 2):
        self.size = size
        self.items: dict[str, Any] = {}

    def get(self, key, make):
        if key not in self.items:
            try:
                value = ("ok", make())
            except Exception as exc:  # cached so that every run of this data fails the same way
                value = ("error", exc)
            self.items[key] = value
            while len(self.items) > self.size:
                self.items.pop(next(iter(self.items)))
        kind, value = self.items[key]
        if kind == "error":
            raise value
        return value


def _prepare_data(run: S.Run) -> _Prepared:
    from .. import io
    from ..geometry import Scan, TimeAxis

    t_start = time.perf_counter()
    data = run.config.data
    if data.simulate is not None:
        from ..simulate.render import simulate_measurement

        sim = data.simulate
        scene = S.build_scene(sim, run.base_dir)
        t0, w, n = S.simulation_time(sim, run.config.grid, scene.bounds)
        k = sim.scan_points
        scan = Scan.confocal(Scan.grid((0.0, 0.0), sim.wall_width, (k, k)), grid_shape=(k, k))
        meas = simulate_measurement(scan, TimeAxis(t0, w, n), scene, sim.n_samples,
                                    noise=None if sim.noise is None else sim.noise.to_spad(),
                                    seed=sim.seed, visibility=sim.visibility)
        info = {"kind": "simulate", "scene": scene.name, "n_bins": n,
                "counts": float(np.sum(np.asarray(meas.data)))}
    else:
        cap = data.capture
        path = S.resolve_path(cap.path, run.base_dir, "data.capture.path")
        meas = io.load_measurement(path, format=cap.format, **cap.options)
        if cap.downsample > 1:
            meas = io.downsample_grid(meas, cap.downsample)
        if cap.time_binning > 1:
            meas = io.bin_time(meas, cap.time_binning)
        scene = None
        info = {"kind": "capture", "file": str(path), "format": meas.metadata.get("format"),
                "sha256": _file_sha256(path)}
    info["data_shape"] = list(np.shape(meas.data))
    info["time_prepare_s"] = time.perf_counter() - t_start
    return _Prepared(meas, scene, info)


def _file_sha256(path: Path) -> str | None:
    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _make_grid(run: S.Run, meas):
    from .. import io
    from ..geometry import VolumeGrid
    from ..grids import find_wall_return
    from ..reconstruction import derived_grid

    g = run.config.grid
    sim = run.config.data.simulate
    if g.lo is not None or (sim is not None and g.kind in ("default", "box")):
        lo, hi = S.simulation_grid_box(sim, g) if sim is not None else (g.lo, g.hi)
        return VolumeGrid(lo, hi, tuple(g.shape))
    grid = None
    if g.kind in ("file", "default"):
        grid = io.suggested_grid(meas)
        if grid is None and g.kind == "file":
            raise ValueError("grid.kind: file: the capture suggests no grid (only conv_nlos files "
                             "carry one); use kind auto or box")
    if grid is None:  # what reconstruct derives (after the wall return, as it excludes it)
        wall = find_wall_return(meas.scan, meas.time, meas.data)
        grid, _ = derived_grid(meas, wall, tuple(g.max_shape))
    if g.shape is not None and tuple(g.shape) != tuple(grid.shape):
        grid = VolumeGrid(grid.lo, grid.hi, tuple(g.shape))
    return grid


@dataclasses.dataclass
class _Truth:
    depth: Any
    mask: Any
    occupancy: Any
    points: Any


def _ground_truth(run: S.Run, scene, grid) -> _Truth:
    depth, mask = scene.depth_map(grid)
    occ = scene.voxelize(grid, mode="occupancy")
    n = run.config.metrics.gt_points
    pts = scene.sample(n, seed=run.config.data.simulate.seed + 1).points if n else None
    return _Truth(depth, mask, occ, pts)


def _reference_folder(run: S.Run, out: Path) -> Path:
    """``<name>/_reference/<method>-<hash of data, grid and reference>``."""
    ref = run.config.metrics.reference
    key = S._hash({"grid": run.grid_key, "ref": S.to_plain(ref)})[:12]
    return Path(out) / run.name / "_reference" / f"{ref.method}-{key}"


def _reference(run: S.Run, prepared: _Prepared, grid, out: Path):
    """The reference volume (computed once, stored under ``<name>/_reference/``)."""
    import h5py

    from ..planning import reconstruct

    ref = run.config.metrics.reference
    folder = _reference_folder(run, out)
    if is_finished(folder):
        with h5py.File(folder / "albedo.h5", "r") as f:
            return np.asarray(f["albedo"][...], np.float64)
    _clean(folder)
    res = reconstruct(prepared.measurement, grid, method=ref.method, **ref.options)
    albedo = np.asarray(res.albedo, np.float64)
    if not np.all(np.isfinite(albedo)):
        raise ValueError(f"metrics.reference: {ref.method} returned non-finite voxels")
    _write_albedo(folder / "albedo.h5", res, ref.options, "reference", "float64")
    _write_json(folder / "metrics.json", {"method": ref.method, "options": ref.options,
                                          "info": res.info})
    _write_json(folder / "result.json", {"status": "ok", "files": ["albedo.h5", "metrics.json"],
                                         "finished": _now()})
    return albedo


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def _write_albedo(path: Path, res, options, run_id: str, dtype) -> None:
    """``albedo.h5`` through nlosjax's one reconstruction writer; ``options`` stand in for a
    method that reports none in its info, ``run_id`` is kept as provenance."""
    from ..io.volume import write_reconstruction

    info = {**res.info, "options": res.info.get("options", options)}
    write_reconstruction(path, dataclasses.replace(res, info=info), dtype=dtype,
                         provenance={"run_id": run_id})


def _write_mips(folder: Path, albedo, grid, title: str) -> list[str]:
    """The three MIP images and the depth map (``depth.png``); returns the file names."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..io.figures import save_png, write_depth_png

    a = np.maximum(np.asarray(albedo, np.float64), 0.0)
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    names = []
    for view, (axis, h, v) in MIP_VIEWS.items():
        img = a.max(axis=axis)  # remaining axes in order: the horizontal one first
        fig = Figure(figsize=(3.6, 3.3))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        ax.imshow(img.T, origin="lower", extent=(lo[h], hi[h], lo[v], hi[v]), cmap="gray",
                  aspect="equal" if view == "xy" else "auto", interpolation="nearest")
        ax.set_xlabel(f"{'xyz'[h]} (m)", fontsize=8)
        ax.set_ylabel(f"{'xyz'[v]} (m)", fontsize=8)
        ax.set_title(f"{title}\n{view[0]}-{view[1]} MIP", fontsize=8)
        ax.tick_params(labelsize=7)
        fig.tight_layout()
        name = f"mip_{view}.png"
        save_png(fig, folder / name, dpi=100)
        names.append(name)
    write_depth_png(folder / "depth.png", a, grid, threshold=DEPTH_THRESHOLD, title=title)
    names.append("depth.png")
    return names


def _scores(albedo, grid, truth: _Truth | None, reference) -> dict:
    from .. import metrics

    out: dict[str, Any] = {}
    if truth is not None:
        out.update(metrics.score(albedo, grid, truth.depth, truth.mask,
                                 reference=truth.occupancy, gt_points=truth.points))
    if reference is not None:
        out["ref_volume_error"] = metrics.normalized_volume_error(albedo, reference)
        out["ref_mip_psnr"] = metrics.mip_psnr(albedo, reference)
    return out


# ---------------------------------------------------------------------------------------------
# one run
# ---------------------------------------------------------------------------------------------
class _RunError(Exception):
    def __init__(self, stage, exc):
        self.stage, self.exc = stage, exc
        super().__init__(f"{stage}: {type(exc).__name__}: {exc}")


def _execute(run: S.Run, folder: Path, ctx: dict) -> dict:
    """Reconstruct, score and write one run; returns the metrics dict."""
    import jax

    from ..planning import reconstruct

    stage = "data"
    try:
        prepared = ctx["data"].get(run.data_key, lambda: _prepare_data(run))
        stage = "grid"
        grid = ctx["grids"].get(run.grid_key, lambda: _make_grid(run, prepared.measurement))
        stage = "reconstruct"
        spec = run.method
        res = reconstruct(prepared.measurement, grid, method=spec.method, **spec.options)
        albedo = np.asarray(res.albedo)
        first = float(res.info.get("time_total_s", float("nan")))
        timings = {k: float(v) for k, v in res.info.items()
                   if k.startswith("time_") and k.endswith("_s")}
        timings["time_first_s"] = first
        m = run.config.metrics
        if m.warm and first <= m.warm_max_s:
            stage = "reconstruct (warm)"
            t1 = time.perf_counter()
            res2 = reconstruct(prepared.measurement, grid, method=spec.method, **spec.options)
            jax.block_until_ready(res2.albedo)
            timings["time_warm_s"] = time.perf_counter() - t1
        bad = int(np.sum(~np.isfinite(albedo)))
        if bad:
            raise ValueError(f"{spec.method} returned {bad} non-finite voxels of {albedo.size}")
        stage = "write"
        files = []
        title = f"{run.name}: {spec.name}" + (
            " (" + ", ".join(f"{k.split('.')[-1]}={S._slug_value(v)}"
                             for k, v in run.params.items()) + ")" if run.params else "")
        if run.config.outputs.albedo:
            _write_albedo(folder / "albedo.h5", res, spec.options, run.run_id,
                          run.config.outputs.dtype)
            files.append("albedo.h5")
        if run.config.outputs.mips:
            files += _write_mips(folder, albedo, res.grid, title)
        stage = "metrics"
        truth = None
        if prepared.scene is not None:
            truth = ctx["truth"].get(run.grid_key, lambda: _ground_truth(run, prepared.scene,
                                                                         res.grid))
        reference = None
        if run.config.metrics.reference is not None:
            stage = "reference"
            reference = ctx["refs"].get(
                run.grid_key + S._hash(S.to_plain(run.config.metrics.reference)),
                lambda: _reference(run, prepared, res.grid, ctx["out"]))
            stage = "metrics"
        scores = _scores(np.asarray(albedo, np.float64), res.grid, truth, reference)
        stage = "write"
        info = {k: v for k, v in res.info.items()
                if not (k.startswith("time_") and k.endswith("_s"))}
        record = {"name": run.name, "run_id": run.run_id, "method": spec.method,
                  "label": spec.name, "params": run.params, "options": spec.options,
                  "metrics": scores, "timings": timings, "info": info,
                  "grid": {"lo": np.asarray(res.grid.lo, float),
                           "hi": np.asarray(res.grid.hi, float), "shape": list(res.grid.shape)},
                  "data": prepared.info}
        _write_json(folder / "metrics.json", record)
        files.append("metrics.json")
        prov = {"run_id": run.run_id, "config_file": None if run.source is None else
                str(Path(run.source).resolve()), "config_sha256": ctx["sha256"].get(run.name),
                "base_dir": str(run.base_dir), "resolved": run.resolved(),
                "data": prepared.info, **ctx["environment"], "started": ctx["started_run"],
                "finished": _now()}
        _write_json(folder / "provenance.json", prov)
        files.append("provenance.json")
    except Exception as exc:
        raise _RunError(stage, exc) from exc
    return {"record": _jsonable(record), "files": files}


# ---------------------------------------------------------------------------------------------
# the batch
# ---------------------------------------------------------------------------------------------
def _load_all(configs, say):
    loaded, errors, names = [], [], {}
    for c in configs:
        try:
            lc = c if isinstance(c, S.LoadedConfig) else S.load_config(c)
            if lc.name in names:
                raise S.ConfigError("name", f"{lc.name!r} is already the name of "
                                            f"{names[lc.name]}; give each config its own name",
                                    None if lc.source is None else str(lc.source))
            runs = S.expand(lc)
            names[lc.name] = str(lc.source or lc.name)
            loaded.append((lc, runs))
        except S.ConfigError as exc:
            src = str(getattr(c, "source", None) or c)
            errors.append((src, str(exc)))
            say.error(f"config error: {exc}")
    return loaded, errors


def _plan(configs, out, say) -> tuple[list, list, list]:
    """Load and expand the configs: ``(loaded, config_errors, runs)`` in batch order."""
    loaded, config_errors = _load_all(list(configs), say)
    return loaded, config_errors, [r for _, rs in loaded for r in rs]


def _context(out: Path, sha256: dict, env: dict) -> dict:
    """What :func:`_attempt` needs besides the run: caches of shared data (one process's),
    the config hashes (by config name) and the environment for the provenance."""
    return {"data": _Cache(1), "grids": _Cache(4), "truth": _Cache(2), "refs": _Cache(2),
            "out": Path(out), "environment": env, "sha256": dict(sha256)}


def _hashes(loaded) -> dict:
    return {lc.name: lc.sha256 for lc, _ in loaded}


def _skip(run: S.Run, folder: Path) -> RunResult:
    return RunResult(run.name, run.run_id, run.method.method, run.params, "skipped", folder)


def _attempt(run: S.Run, folder: Path, ctx: dict) -> tuple[RunResult, str]:
    """Run one run from a clean folder and write its ``result.json`` (``ok`` or ``failed``).

    The one code path of a run, in the local batch and on a cluster worker. Returns the
    result and the line to print. An interruption (KeyboardInterrupt, a killed process) leaves
    no ``result.json``, so the run is redone next time.
    """
    rr = RunResult(run.name, run.run_id, run.method.method, run.params, "ok", folder)
    t0 = time.perf_counter()
    _clean(folder)
    ctx["started_run"] = _now()
    try:
        done = _execute(run, folder, ctx)
        rr.elapsed_s = time.perf_counter() - t0
        _write_json(folder / "result.json", {
            "status": "ok", "name": run.name, "run_id": run.run_id,
            "method": run.method.method, "label": run.method.name,
            "params": run.params, "files": done["files"], "elapsed_s": rr.elapsed_s,
            "finished": _now()})
        rec = done["record"]
        t = rec["timings"].get("time_warm_s", rec["timings"].get("time_total_s"))
        err = rec["metrics"].get("depth_rmse", rec["metrics"].get("ref_volume_error"))
        extra = "" if err is None else (
            f", depth RMSE {err * 1e3:.1f} mm" if "depth_rmse" in rec["metrics"]
            else f", ref. error {err:.3f}")
        line = f"ok in {rr.elapsed_s:.1f} s (reconstruction {t:.2f} s{extra})"
    except _RunError as exc:
        rr.status, rr.error = "failed", str(exc)
        rr.elapsed_s = time.perf_counter() - t0
        _write_failed(run, folder, exc.stage, exc.exc, rr.elapsed_s)
        line = f"FAILED ({exc})"
    return rr, line


def _write_failed(run: S.Run, folder: Path, stage: str, exc: BaseException,
                  elapsed_s: float) -> None:
    _write_json(folder / "result.json", {
        "status": "failed", "name": run.name, "run_id": run.run_id,
        "method": run.method.method, "label": run.method.name,
        "params": run.params, "stage": stage,
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": "".join(traceback.format_exception(exc)),
        "elapsed_s": elapsed_s, "finished": _now()})


class _Say:
    """Per-run lines: to ``log``, through the progress bar while one is attached, or printed;
    errors (:meth:`error`: failed runs, invalid configs) on standard error, the rest on
    standard output."""

    def __init__(self, quiet: bool, log):
        self.quiet, self.log, self.bar = quiet, log, None

    def __call__(self, text: str, file=None) -> None:
        if self.quiet:
            return
        file = sys.stdout if file is None else file
        if self.log is not None:
            self.log(text)
        elif self.bar is not None:
            self.bar.write(text, file=file)
        else:
            print(text, file=file, flush=True)

    def error(self, text: str) -> None:
        self(text, file=sys.stderr)

    def run_line(self, rr, text: str) -> None:
        """The line of one run: on standard error when it failed."""
        (self.error if rr.status == "failed" else self)(text)


def _finish(out: Path, started: str, loaded, config_errors, runs, results, interrupted: bool,
            report: bool, say, extra: dict | None = None) -> BatchResult:
    """``batch.json``, the report and the summary line (both runners)."""
    result = BatchResult(out, results, config_errors, interrupted)
    _write_json(out / "batch.json", {
        "started": started, "finished": _now(), "interrupted": interrupted,
        **(extra or {}),
        "configs": [{"name": lc.name, "source": None if lc.source is None else str(lc.source),
                     "sha256": lc.sha256, "runs": len(rs)} for lc, rs in loaded],
        "config_errors": [{"source": s, "error": e} for s, e in config_errors],
        "runs": [{"name": r.name, "run_id": r.run_id, "method": r.method, "params": r.params,
                  "status": r.status, "error": r.error,
                  "folder": os.path.relpath(r.folder, out), "elapsed_s": r.elapsed_s}
                 for r in results],
        "counts": {s: sum(r.status == s for r in results) for s in ("ok", "skipped", "failed")},
    })
    if report and any(r.status in ("ok", "skipped") for r in results):
        from .report import write_report

        try:
            result.report = write_report(out)
        except Exception as exc:  # the report is a view of the results; they are safe
            say.error(f"report failed: {type(exc).__name__}: {exc}")
    n_ok = sum(r.status in ("ok", "skipped") for r in results)
    say(f"{n_ok} of {len(runs)} runs finished ({sum(r.status == 'skipped' for r in results)} "
        f"before), {sum(r.status == 'failed' for r in results)} failed"
        + (f", {len(config_errors)} config(s) invalid" if config_errors else "")
        + (" (interrupted)" if interrupted else "") + f"; results in {out}")
    return result


def run_batch(configs, out, *, force: bool = False, report: bool = True,
              show_progress: bool | None = None, quiet: bool = False, log=None) -> BatchResult:
    """Run configs and their sweeps; see the module docstring for what is written.

    Parameters
    ----------
    configs : list of path or LoadedConfig
        YAML files (or configs already loaded with :func:`nlosjax.config.load_config`).
    out : path
        Output folder (created); runs go to ``out/<config name>/<run id>/``.
    force : bool
        Rerun finished runs too.
    report : bool
        Write the report (``report.md``, ``report.png``) at the end.
    show_progress : bool, optional
        Progress bar: by default shown when standard error is a terminal
        (:func:`nlosjax.progress.progress_enabled`).
    quiet : bool
        Print nothing (no per-run lines, no bar).
    log : callable, optional
        Where the per-run lines go (``print`` by default, through the bar when it is shown).

    Returns
    -------
    BatchResult
        ``exit_code``: 0 when every run finished, 1 when any run failed, 3 when only configs
        did not validate, 130 when interrupted (:class:`nlosjax.cli.ExitCode`); ``n_failed``
        counts them.

    See Also
    --------
    nlosjax.config.cluster.run_batch_cluster : the same batch fanned out on Dask workers.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = _now()
    say = _Say(quiet, log)
    loaded, config_errors, runs = _plan(configs, out, say)
    ctx = _context(out, _hashes(loaded), environment())
    results: list[RunResult] = []
    interrupted = False
    bar = progress(total=len(runs), desc="nlosjax run", unit="run",
                   enabled=False if quiet else show_progress)
    say.bar = bar
    try:
        for i, run in enumerate(runs):
            folder = run_folder(out, run)
            tag = f"[{i + 1}/{len(runs)}] {run.name}/{run.run_id}"
            if not force and is_finished(folder):
                results.append(_skip(run, folder))
                say(f"{tag}: finished before, skipped")
                bar.update()
                continue
            bar.set_postfix_str(run.run_id[:40])
            rr, line = _attempt(run, folder, ctx)
            say.run_line(rr, f"{tag}: {line}")
            results.append(rr)
            bar.update()
    except KeyboardInterrupt:
        interrupted = True
        say("interrupted: finished runs are kept; run the same command again to go on")
    finally:
        bar.close()
        say.bar = None
    return _finish(out, started, loaded, config_errors, runs, results, interrupted, report, say)
