"""``nlosjax demo``: simulate a scene, reconstruct it with every method, score and plot.

The scene is shipped as code (no data file): the paper's S, a sphere and a small square at
three depths behind a 0.6 m wall scanned confocally. It is rendered with the three-bounce
renderer, passed through the SPAD noise model, reconstructed with every method registered in
:data:`nlosjax.reconstruction.METHODS` on one voxel grid, and scored with the paper's Fig. 5
depth metrics (mean / median / RMS error of the MIP surface) plus the MIP footprint IoU and
MIP PSNR. Outputs: ``table.txt`` (the printed table), ``metrics.json``, one MIP image and one
depth map with a colour bar (``depth_<method>.png``) per method, and ``summary.png``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from .. import metrics
from .._platform import cpu_count, cpu_model
from ..geometry import Scan, TimeAxis, VolumeGrid
from ..io.atomic import write_text_atomic
from ..io.figures import save_png, write_depth_png
from .noise import SpadNoise
from .render import simulate_measurement
from .scenes import Scene, letter_s, plane, sphere

__all__ = ["DemoConfig", "demo_scene", "demo_setup", "run_demo", "format_table"]


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo (defaults: well under a minute on 2 CPU cores).

    Attributes
    ----------
    scan_points : int
        Confocal scan of ``scan_points × scan_points`` pixel centres.
    wall_width : float
        Side of the scanned square on the wall (m).
    bin_width : float
        Time bin (m of path); 0.01 m ≈ 33 ps.
    grid_shape : tuple
        Reconstruction voxels (x, y, z).
    z_range : tuple
        Depth range of the grid (m).
    n_samples : int
        Surface samples of the scene.
    noise : SpadNoise or None
        The SPAD model; None renders a clean transient.
    seed : int
        Seed of sampling and noise.
    """

    scan_points: int = 32
    wall_width: float = 0.6
    bin_width: float = 0.01
    grid_shape: tuple[int, int, int] = (32, 32, 32)
    z_range: tuple[float, float] = (0.2, 0.6)
    n_samples: int = 60_000
    noise: SpadNoise | None = SpadNoise(photons=2e6, dark=0.02, ambient=0.02,
                                        jitter_sigma=0.006)
    seed: int = 0


def demo_scene() -> Scene:
    """The S (0.3 m tall) 0.35 m deep, a sphere (r 6 cm) at 0.40 m and a square at 0.45 m."""
    return Scene.from_parts(
        (letter_s((-0.1, 0.0, 0.35), 0.3), 1.0),
        (sphere((0.13, 0.1, 0.40), 0.06, subdivisions=3), 1.0),
        (plane((0.13, -0.12, 0.45), 0.1), 1.0),
        name="S + sphere + square",
    )


def demo_setup(cfg: DemoConfig = DemoConfig()):
    """Scene, scan, time axis and grid of the demo."""
    n = int(cfg.scan_points)
    pts = Scan.grid((0.0, 0.0), cfg.wall_width, (n, n))
    scan = Scan.confocal(pts, grid_shape=(n, n))
    half = cfg.wall_width / 2
    z0, z1 = cfg.z_range
    # the farthest path: a corner of the scan to a far corner of the grid and back
    far = 2.0 * np.sqrt((2 * half) ** 2 * 2 + z1**2)
    n_bins = int(np.ceil(far / cfg.bin_width)) + 4
    time_axis = TimeAxis(0.0, cfg.bin_width, n_bins)
    grid = VolumeGrid([-half, -half, z0], [half, half, z1], tuple(cfg.grid_shape))
    return demo_scene(), scan, time_axis, grid


#: the depth maps show the columns whose MIP reaches this fraction of its maximum
DEPTH_THRESHOLD = 0.2

# iteration caps that keep the whole demo under two minutes on 2 CPU cores; every other option
# is the method's default (the table is a quick look, not a converged benchmark)
DEMO_OPTIONS = {
    "full-cg": {"max_steps": 20},
    "full-fista": {"max_steps": 15},
    "full-poisson": {"max_steps": 20},
}


# what the demo runs by default: the methods at about the cost of a backprojection (the
# paper's P1/P2 solves by a Wiener or LSMR deconvolution, and the baselines), ~25 s in all on
# 2 cores; methods="all" adds the iterative ones (priors, full least squares: ~100 s)
DEFAULT_METHODS = ("bp", "fbp", "gram-wiener", "gram-cg", "lct", "fk", "phasor")


def _methods(names=None):
    from .. import reconstruction

    reconstruction._load_methods()
    available = list(reconstruction.METHODS)
    if names is None:
        return [m for m in DEFAULT_METHODS if m in available]
    if names == "all" or list(names) == ["all"]:
        return available
    unknown = [m for m in names if m not in available]
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; available: {available}")
    return list(names)


def _fmt(v, scale=1.0, digits=1):
    return "-" if v is None or not np.isfinite(v) else f"{v * scale:.{digits}f}"


def format_table(rows) -> str:
    """The demo's table: method, wall times, depth errors (mm), IoU, MIP PSNR (dB).

    ``first s`` is the wall time of the first call (JIT compilation included), ``warm s`` that
    of a second call.
    """
    head = (f"{'method':<14}{'first s':>8}{'warm s':>8}{'mean mm':>9}{'median mm':>11}"
            f"{'RMSE mm':>9}{'IoU':>6}{'PSNR dB':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r.get("error"):
            lines.append(f"{r['method']:<14}  failed: {r['error']}")
            continue
        lines.append(
            f"{r['method']:<14}{_fmt(r['time_s'], 1, 2):>8}{_fmt(r.get('warm_s'), 1, 2):>8}"
            f"{_fmt(r['depth_mean'], 1e3):>9}{_fmt(r['depth_median'], 1e3):>11}"
            f"{_fmt(r['depth_rmse'], 1e3):>9}{_fmt(r['iou'], 1, 2):>6}"
            f"{_fmt(r['mip_psnr'], 1, 1):>9}")
    return "\n".join(lines)


def _extent(grid):
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    return (lo[0], hi[0], lo[1], hi[1])


def _save_png(fig, path):
    save_png(fig, path, dpi=110)


def _plot_mip(ax, img, grid, title):
    ax.imshow(np.asarray(img).T, origin="lower", extent=_extent(grid), cmap="gray")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)


def _figures(out: Path, results, gt_occ, grid, gt_depth, mask):
    from matplotlib.figure import Figure

    ok = [r for r in results if r["albedo"] is not None]
    for r in ok:
        fig = Figure(figsize=(3.4, 3.2))
        _plot_mip(fig.add_subplot(), metrics.mip(np.maximum(r["albedo"], 0)), r["grid"],
                  f"{r['method']} (MIP)")
        fig.tight_layout()
        _save_png(fig, out / f"mip_{r['method']}.png")
        write_depth_png(out / f"depth_{r['method']}.png", r["albedo"], r["grid"],
                        threshold=DEPTH_THRESHOLD, title=r["method"], dpi=110)
    n = len(ok) + 2
    fig = Figure(figsize=(2.6 * n, 5.2))
    ax = fig.add_subplot(2, n, 1)
    _plot_mip(ax, metrics.mip(gt_occ), grid, "ground truth (MIP)")
    ax = fig.add_subplot(2, n, n + 1)
    im = ax.imshow(np.where(mask, gt_depth, np.nan).T, origin="lower", extent=_extent(grid),
                   cmap="viridis")
    ax.set_title("ground-truth depth (m)", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    lim = 4.0 * float(grid.voxel_size[2])
    for i, r in enumerate(ok):
        _plot_mip(fig.add_subplot(2, n, i + 2), metrics.mip(np.maximum(r["albedo"], 0)),
                  r["grid"], r["method"])
        ax = fig.add_subplot(2, n, n + i + 2)
        if r["error_map"] is not None:
            # one colour scale for every method (±4 voxels in depth) so the maps compare
            im = ax.imshow(r["error_map"].T, origin="lower", extent=_extent(r["grid"]),
                           cmap="coolwarm", vmin=-lim, vmax=lim)
            fig.colorbar(im, ax=ax, fraction=0.046, extend="both")
        ax.set_title(f"{r['method']} depth error (m)", fontsize=9)
    fig.tight_layout()
    _save_png(fig, out / "summary.png")


def run_demo(out="nlosjax-demo", cfg: DemoConfig = DemoConfig(), methods=None, *,
             warm: bool = True, warm_max_s: float = 10.0, plots: bool = True,
             verbose: bool = True) -> dict:
    """Simulate, reconstruct with each method, score, write the table and the images.

    Parameters
    ----------
    out : path
        Output folder (created).
    cfg : DemoConfig
    methods : list of str or "all", optional
        Subset of ``METHODS``; default :data:`DEFAULT_METHODS` (those at about the cost of one
        backprojection); ``"all"``: every registered method.
    warm : bool
        Time a second, compiled run of every method as well ...
    warm_max_s : float
        ... of those whose first run took at most this long (s); for slower methods the
        compile time is a small part and the second run would only lengthen the demo.
    plots : bool
        Write the PNG images.
    verbose : bool
        Print progress and the table.

    Returns
    -------
    dict with ``rows`` (one per method: timings and scores; ``error`` when a method failed),
    ``table`` (text), ``out`` (Path) and ``setup`` (a description).
    """
    from ..planning import reconstruct

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = _methods(methods)
    scene, scan, time_axis, grid = demo_setup(cfg)
    say = print if verbose else (lambda *a, **k: None)
    say(f"nlosjax demo: {scene.name}; confocal {cfg.scan_points}x{cfg.scan_points} on a "
        f"{cfg.wall_width} m wall, {time_axis.n_bins} bins of {cfg.bin_width * 1e3:.0f} mm, grid "
        f"{grid.shape}; device {jax.devices()[0].platform}")
    t0 = time.perf_counter()
    meas = simulate_measurement(scan, time_axis, scene, cfg.n_samples, noise=cfg.noise,
                                seed=cfg.seed)
    t_render = time.perf_counter() - t0
    counts = float(np.sum(np.asarray(meas.data)))
    say(f"rendered {cfg.n_samples} samples + noise in {t_render:.2f} s "
        f"({counts:.3g} counts in total)")
    gt_occ = scene.voxelize(grid, mode="occupancy")
    gt_samples = scene.sample(20_000, seed=cfg.seed + 1).points
    rows, results = [], []
    for name in names:
        row = {"method": name}
        res = None
        try:
            res = reconstruct(meas, grid, method=name, **DEMO_OPTIONS.get(name, {}))
            row["time_s"] = float(res.info.get("time_total_s", np.nan))
            if warm and row["time_s"] <= warm_max_s:
                t1 = time.perf_counter()
                res = reconstruct(meas, grid, method=name, **DEMO_OPTIONS.get(name, {}))
                jax.block_until_ready(res.albedo)
                row["warm_s"] = time.perf_counter() - t1
            albedo = np.asarray(res.albedo, np.float64)
            bad = int(np.sum(~np.isfinite(albedo)))
            if bad:
                extra = {k: res.info[k] for k in ("iterations", "converged", "relative_residual")
                         if k in res.info}
                raise ValueError(f"returned {bad} non-finite voxels of {albedo.size} "
                                 f"(dtype {res.albedo.dtype}; {extra})")
            rgrid = res.grid
            gt_depth, mask = scene.depth_map(rgrid)
            score = metrics.score(albedo, rgrid, gt_depth, mask, gt_points=gt_samples)
            ref = gt_occ if tuple(rgrid.shape) == tuple(grid.shape) else scene.voxelize(
                rgrid, mode="occupancy")
            score["mip_psnr"] = metrics.mip_psnr(albedo, ref)
            row.update(score)
            results.append({"method": name, "albedo": albedo, "grid": rgrid,
                            "error_map": metrics.depth_error_map(albedo, rgrid, gt_depth, mask)})
        except Exception as exc:  # a failing method is reported in the table, not fatal
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
        say(f"  {name}: " + (row["error"] if "error" in row else f"{row['time_s']:.2f} s"))
    table = format_table(rows)
    gt_depth, mask = scene.depth_map(grid)
    if plots:
        _figures(out, results, gt_occ, grid, gt_depth, mask)
    setup = {
        "scene": scene.name, "scan": f"confocal {cfg.scan_points}x{cfg.scan_points}",
        "wall_width_m": cfg.wall_width, "bin_width_m": cfg.bin_width,
        "n_bins": time_axis.n_bins, "grid_lo_m": np.asarray(grid.lo, float).tolist(),
        "grid_hi_m": np.asarray(grid.hi, float).tolist(), "grid_shape": list(grid.shape),
        "n_samples": cfg.n_samples, "noise": repr(cfg.noise), "seed": cfg.seed,
        "render_s": t_render, "device": str(jax.devices()[0]), "cpu": cpu_model(),
        "cores": cpu_count(),
    }
    total = time.perf_counter() - t_start
    text = (f"nlosjax demo ({scene.name}); wall times in s (first call with compilation, "
            f"then warm); depth errors of the MIP surface in mm over {int(mask.sum())} object "
            f"columns; total {total:.1f} s on {setup['device']} ({setup['cpu']}, "
            f"{setup['cores']} cores)\n{table}\n")
    write_text_atomic(out / "table.txt", text)
    write_text_atomic(out / "metrics.json", json.dumps(
        {"setup": setup, "rows": rows, "total_s": total}, indent=2, default=float))
    say(table)
    rest = [m for m in _methods("all") if m not in names]
    if methods is None and rest:
        say(f"not run by default (iterative, minutes in all): {', '.join(rest)}; "
            "nlosjax demo --methods all runs them too")
    say(f"wrote {out}/table.txt, metrics.json"
        + (", summary.png, mip_*.png and depth_*.png" if plots else "")
        + f" ({total:.1f} s in all)")
    return {"rows": rows, "table": table, "out": out, "setup": setup}
