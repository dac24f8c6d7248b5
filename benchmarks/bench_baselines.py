"""The baselines side by side: LCT, f-k, BP, FBP and the Gram methods; the fast BP; Fig. 4c.

Cases (``--cases``, comma separated; all by default):

* ``fastbp``: the fast confocal backprojection against the exact voxel-driven
  ``nlosjax.backproject(falloff=False)`` on a confocal 64×64 scan of a 0.5 m wall, 512 bins of
  5 mm, into 64³ voxels (z ∈ [0.2, 0.8] m): relative L2 error and speed-up for uniform noise,
  white noise and a simulated scene (letters + plane, SPAD noise), per ``oversample``;
* ``su``, ``toy``, ``bunny``: the public captures (``data_s_u.mat``, ``toy_transient.mat``,
  ``bunny_transient.mat`` in ../shared/data; skipped when absent) through every method: time
  and MIP images (no ground truth);
* ``sim``: the ``nlosjax demo`` scene (S, sphere, square; SPAD noise) with ground truth: time,
  MIP depth errors (paper Fig. 5 metrics) and MIP IoU;
* ``fig4c``: the paper's Fig. 4c claim — a coarse confocal scan (64×64 on a 0.5 m wall, 8 ps
  bins) of fine features (block letters and a bar chart with bars of 4–12 mm, below to above the
  7.8 mm scan pitch), reconstructed by LCT on its native lattice and by the Gram methods on a
  voxel lattice 3× finer: MIP IoU with the letters and the bar contrast per bar width.

Outputs under ``--out``: ``<case>/mip_<method>.png``, ``<case>/summary.png``, ``results.json``.
The Gram kernels (27 PSFs, each a voxel-driven forward model and backprojection) are cached on
disk (``NLOSJAX_CACHE``); their one-off cost is reported separately (``kernel s``): on 2 cores
with a cold cache about 7 min for ``su``, 3 min for ``bunny`` and ``fig4c``, seconds once cached;
every other step of a case takes seconds. ``--quick`` shrinks every case (scans pooled 2×2,
coarser grids, one PSF for the fig4c kernel): about 4 min in all on 2 cores with a cold
kernel cache, about 1 min with a warm one.
The MIP images are in the nlosjax frame (x right, y up); on ``data_s_u.mat`` that is the LCT
reference display turned by 180°.

Run:  python benchmarks/bench_baselines.py [--quick] [--cases fastbp,sim,fig4c] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import nlosjax as nj
from nlosjax import metrics
from nlosjax import simulate as sim
from nlosjax._platform import describe
from nlosjax.baselines import (
    fast_backprojection_applies,
    fast_backprojector,
    lattice_grid,
)

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[1].parent / "shared"
                           / "data"))
METHODS = [("bp", {}), ("fbp", {}), ("gram-wiener", {}),
           ("gram-wiener", {"snr": 1e5, "label": "gram-wiener-1e5"}), ("gram-cg", {}),
           ("lct", {}), ("fk", {})]


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def machine() -> str:
    return describe()


def best_time(fn, *args, repeat=3):
    """(first call s, best of ``repeat`` later calls s, result)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first, min(runs), out


def rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def extent(grid):
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    return (lo[0], hi[0], lo[1], hi[1])


def save_png(fig, path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def plot_mips(out: Path, title: str, grid, results, gt=None):
    from matplotlib.figure import Figure

    panels = ([("ground truth", gt)] if gt is not None else []) + [
        (r["method"], r["albedo"]) for r in results]
    for name, vol in panels:
        fig = Figure(figsize=(3.4, 3.2))
        ax = fig.add_subplot()
        ax.imshow(metrics.mip(np.maximum(vol, 0)).T, origin="lower", extent=extent(grid),
                  cmap="gray")
        ax.set_title(f"{name} (MIP)", fontsize=9)
        fig.tight_layout()
        save_png(fig, out / f"mip_{name.replace(' ', '_')}.png")
    n = len(panels)
    fig = Figure(figsize=(2.7 * n, 3.0))
    for i, (name, vol) in enumerate(panels):
        ax = fig.add_subplot(1, n, i + 1)
        ax.imshow(metrics.mip(np.maximum(vol, 0)).T, origin="lower", extent=extent(grid),
                  cmap="gray")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_png(fig, out / "summary.png")


def timings(info):
    return {k: float(v) for k, v in info.items()
            if k.startswith("time_") and k.endswith("_s") and np.isscalar(v)}


def run_methods(case, meas, grid, out: Path, methods=METHODS, gt=None, extra=None):
    """Every method on one capture and grid; returns rows (printed and saved)."""
    rows = []
    for name, opts in methods:
        label = name if not opts.get("label") else opts["label"]
        opts = {k: v for k, v in opts.items() if k != "label"}
        t0 = time.perf_counter()
        try:
            r = nj.reconstruct(meas, grid, method=name, **opts)
            albedo = np.asarray(jax.block_until_ready(r.albedo))
        except Exception as exc:  # report and carry on with the other methods
            rows.append({"method": label, "error": f"{type(exc).__name__}: {exc}"})
            print(f"  {label:<13} failed: {type(exc).__name__}: {exc}")
            continue
        row = {"method": label, "time_s": time.perf_counter() - t0, **timings(r.info),
               "albedo": albedo}
        if gt is not None:
            depth, mask = gt
            row["depth_mean"], row["depth_median"], row["depth_rmse"] = \
                metrics.mip_depth_errors(albedo, grid, depth, mask)
            row["iou"] = metrics.mip_iou(np.maximum(albedo, 0), mask)[0]
        if extra is not None:
            row.update(extra(albedo))
        rows.append(row)
        print("  " + fmt_row(row))
    plot_mips(out / case, case, grid, [r for r in rows if "albedo" in r],
              None if gt is None else gt_volume(gt, grid))
    return rows


def gt_volume(gt, grid):
    depth, mask = gt
    z = np.asarray(grid.lo[2]) + (np.arange(grid.shape[2]) + 0.5) * float(grid.voxel_size[2])
    return (np.abs(z[None, None, :] - np.where(mask, depth, -1.0)[..., None])
            <= 0.5 * float(grid.voxel_size[2])).astype(float)


def fmt_row(r):
    s = f"{r['method']:<13}{r['time_s']:>8.2f} s"
    k = r.get("time_kernel_s")
    s += f"  (kernel {k:6.2f} s)" if k is not None else " " * 20
    for key, scale, unit in (("depth_mean", 1e3, "mm"), ("depth_median", 1e3, "mm"),
                             ("depth_rmse", 1e3, "mm")):
        if key in r:
            s += f"  {key[6:]} {r[key] * scale:6.1f} {unit}"
    if "iou" in r:
        s += f"  IoU {r['iou']:.2f}"
    if "iou_letters" in r:
        s += f"  IoU(letters) {r['iou_letters']:.2f}"
    for key in sorted((k for k in r if k.startswith("contrast_")),
                      key=lambda k: float(k[9:-2])):
        s += f"  {key[9:]} {r[key]:+.2f}"
    return s


def fastbp_row(meas, grid):
    """The fast BP beside the voxel-driven one on the cropped capture the methods saw."""
    if not fast_backprojection_applies(meas.scan, grid):
        return None
    b = nj.reachable_bins(meas.scan, meas.time, grid)
    m = meas.crop_time(*b) if b != (0, meas.time.n_bins) else meas
    m = m.with_data(jnp.asarray(m.data, jnp.float32))
    _, t_exact, exact = best_time(lambda: nj.backproject(m, grid, falloff=False), repeat=1)
    plan = fast_backprojector(m.scan, m.time, grid)
    _, t_fast, fast = best_time(plan, m.data, repeat=2)
    row = {"exact_bp_s": t_exact, "fast_bp_s": t_fast, "speedup": t_exact / t_fast,
           "rel_error": rel(fast, exact)}
    print(f"  fast BP: exact {t_exact:.2f} s, fast {t_fast:.3f} s ({row['speedup']:.1f}x), "
          f"relative error {row['rel_error']:.2e}")
    return row


# ---------------------------------------------------------------------------------------------
# cases
# ---------------------------------------------------------------------------------------------
def case_fastbp(args):
    n, nt, nv = (32, 256, 32) if args.quick else (64, 512, 64)
    pts = nj.Scan.grid((0.0, 0.0), 0.5, (n, n))
    scan = nj.Scan.confocal(pts, grid_shape=(n, n))
    t = nj.TimeAxis(0.0, 0.005 * 512 / nt, nt)
    grid = nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.8], (nv, nv, nv))
    rng = np.random.default_rng(0)
    scene = sim.Scene.from_parts((sim.text_mesh("NLOS", (0.0, 0.05, 0.4), 0.08), 1.0),
                                 (sim.plane((0.0, -0.12, 0.6), 0.15), 1.0))
    clean = np.asarray(sim.render_mesh(scan, t, scene, 20000 if args.quick else 40000,
                                       cosines=True))
    noisy = sim.SpadNoise(photons=2e6, dark=0.01, ambient=0.01, jitter_sigma=0.006).apply(
        clean, t, seed=0)
    data = {"uniform U(0,1)": rng.random((n * n, nt)),
            "white noise N(0,1)": rng.standard_normal((n * n, nt)),
            "scene (SPAD)": noisy}
    overs = (0.5, 1.0, 2.0) if args.quick else (0.5, 1.0, 2.0, 4.0)
    rows = []
    print(f"  confocal {n}x{n}, {nt} bins into {grid.shape}, float32")
    for interp in ("linear", "nearest"):
        for dname, d in data.items():
            d = jnp.asarray(d, jnp.float32)
            m = nj.Measurement(scan, t, d)
            _, t_exact, exact = best_time(
                lambda m=m, interp=interp: nj.backproject(m, grid, falloff=False, interp=interp),
                repeat=1 if args.quick else 2)
            for ov in overs:
                t0 = time.perf_counter()
                plan = fast_backprojector(scan, t, grid, interp=interp, oversample=ov,
                                          cache=False)
                t_plan = time.perf_counter() - t0
                first, t_fast, fast = best_time(plan, d, repeat=3)
                row = {"interp": interp, "data": dname, "oversample": ov, "exact_s": t_exact,
                       "fast_s": t_fast, "fast_first_s": first + t_plan,
                       "speedup": t_exact / t_fast,
                       "speedup_incl_plan": t_exact / (first + t_plan),
                       "rel_error": rel(fast, exact),
                       "max_error": float(np.abs(np.asarray(fast) - np.asarray(exact)).max()
                                          / np.abs(np.asarray(exact)).max()),
                       "ladder_nodes": plan.stats["ladder_nodes"]}
                rows.append(row)
                print(f"  {interp:<8}{dname:<20} ov {ov:<4} L {row['ladder_nodes']:>5}  "
                      f"err {row['rel_error']:.2e} (max {row['max_error']:.1e})  exact "
                      f"{t_exact:.2f} s  fast {t_fast:.3f} s  {row['speedup']:5.1f}x  "
                      f"(first call + plan {first + t_plan:.2f} s)")
    return {"grid": list(grid.shape), "scan": [n, n], "bins": nt, "rows": rows}


def _load(name, quick):
    from nlosjax.io.conv_nlos import paper_grid, read_conv_nlos
    from nlosjax.io.stanford import LCT_REFERENCE, read_stanford_lct
    from nlosjax.io.utils import downsample_grid

    if name == "su":
        path = DATA / "stanford_lct" / "data_s_u.mat"
        if not path.exists():
            return None
        m = read_stanford_lct(path, **LCT_REFERENCE)
        if quick:
            m = downsample_grid(m, 2)
        grid = lattice_grid(m.scan, m.time, z_range=(0.4, 1.2),
                            voxel_size=0.8 / (32 if quick else 64))
        methods = [(n, o) for n, o in METHODS if n != "lct"] + [
            ("lct", {"radiometric": "retroreflective", "snr": 0.8})]  # the reference's SU setting
        return m, grid, methods
    path = DATA / "conv_nlos" / f"{name}_transient.mat"
    if not path.exists():
        return None
    m = read_conv_nlos(path)
    pg = paper_grid(path)
    if name == "bunny":
        if quick:
            m = downsample_grid(m, 2)
        shape = (32, 32, 24) if quick else (64, 64, 32)
    else:
        shape = (26, 26, 32) if quick else (52, 52, 52)
    return m, nj.VolumeGrid(pg.lo, pg.hi, shape), METHODS


def case_data(name, args):
    loaded = _load(name, args.quick)
    if loaded is None:
        print(f"  data file for {name!r} not found under {DATA}: skipped")
        return None
    m, grid, methods = loaded
    print(f"  scan {m.scan.grid_shape}, {m.time.n_bins} bins of {float(m.time.bin_width):.4g} m"
          f", grid {grid.shape}")
    rows = run_methods(name, m.with_data(jnp.asarray(m.data, jnp.float32)), grid, args.out,
                       methods)
    return {"grid": list(grid.shape), "rows": strip(rows), "fast_bp": fastbp_row(m, grid)}


def case_sim(args):
    from nlosjax.simulate.demo import DemoConfig, demo_setup

    cfg = DemoConfig(scan_points=24 if args.quick else 32,
                     grid_shape=(24, 24, 24) if args.quick else (32, 32, 32))
    scene, scan, t, grid = demo_setup(cfg)
    m = sim.simulate_measurement(scan, t, scene, cfg.n_samples, noise=cfg.noise, seed=cfg.seed)
    m = m.with_data(jnp.asarray(m.data, jnp.float32))
    depth, mask = scene.depth_map(grid)
    print(f"  {scene.name}: scan {scan.grid_shape}, {t.n_bins} bins, grid {grid.shape}")
    rows = run_methods("sim", m, grid, args.out, METHODS, gt=(depth, mask))
    return {"grid": list(grid.shape), "rows": strip(rows), "fast_bp": fastbp_row(m, grid)}


def _chart_bars(center, widths):
    """Vertical bars and gaps of ``resolution_chart``: per width, x centres (m) and y range."""
    gap = max(widths)
    rects, groups, x = [], [], 0.0
    for w in widths:
        bars = [(x + 2 * b * w, x + (2 * b + 1) * w) for b in range(3)]
        groups.append((w, bars, (gap / 2, gap / 2 + 5 * w)))
        for b in range(3):
            rects.append((x + 2 * b * w, gap / 2, x + (2 * b + 1) * w, gap / 2 + 5 * w))
            y1 = -gap / 2 - 2 * b * w
            rects.append((x, y1 - w, x + 5 * w, y1))
        x += 5 * w + gap
    r = np.asarray(rects)
    off = 0.5 * (np.r_[r[:, 0].min(), r[:, 1].min()] + np.r_[r[:, 2].max(), r[:, 3].max()])
    out = []
    for w, bars, (y0, y1) in groups:
        xb = [0.5 * (a + b) - off[0] + center[0] for a, b in bars]
        xg = [0.5 * (xb[i] + xb[i + 1]) for i in range(2)]
        out.append((w, xb, xg, (y0 - off[1] + center[1], y1 - off[1] + center[1])))
    return out


def case_fig4c(args):
    n = 64
    w = 8e-12 * 299_792_458.0  # 8 ps of path
    pts = nj.Scan.grid((0.0, 0.0), 0.5, (n, n))
    scan = nj.Scan.confocal(pts, grid_shape=(n, n))
    depth = 0.4
    t0 = 2 * depth - 0.1
    n_bins = int(np.ceil((2 * np.sqrt(2 * 0.25**2 + (depth + 0.05) ** 2) + 0.05 - t0) / w))
    t = nj.TimeAxis(t0, w, n_bins)
    widths = (0.004, 0.006, 0.008, 0.012)
    chart_c = (0.0, -0.05, depth)
    scene = sim.Scene.from_parts(
        (sim.text_mesh("NLOS", (0.0, 0.045, depth), 0.05), 1.0),
        (sim.resolution_chart(chart_c, widths), 1.0), name="letters + bar chart")
    n_samples = 60_000 if args.quick else 150_000
    m = sim.simulate_measurement(scan, t, scene, n_samples, seed=0, cosines=True)
    m = m.with_data(jnp.asarray(m.data, jnp.float32))
    pitch = 0.5 / n
    f = 2 if args.quick else 3
    h = pitch / f
    nx, ny = int(round(0.22 / h)), int(round(0.18 / h))
    lo = np.array([-nx * h / 2, -0.01 - ny * h / 2, depth - 0.02])
    hi = np.array([nx * h / 2, -0.01 + ny * h / 2, depth + 0.02])
    nz = int(round(0.04 / (w / 2)))
    grid = nj.VolumeGrid(lo, hi, (nx, ny, nz))
    gdepth, mask = scene.depth_map(grid)
    xs = np.asarray(lo[0]) + (np.arange(nx) + 0.5) * h
    ys = np.asarray(lo[1]) + (np.arange(ny) + 0.5) * h
    text_rows = ys > 0.02
    bars = _chart_bars(chart_c, widths)

    def extra(albedo):
        mip = metrics.mip(np.maximum(albedo, 0))
        out = {"iou_letters": metrics.mip_iou(mip[:, text_rows],
                                              mask[:, text_rows])[0]}
        for wb, xb, xg, (y0, y1) in bars:
            sel = (ys > y0 + 0.2 * (y1 - y0)) & (ys < y1 - 0.2 * (y1 - y0))
            prof = mip[:, sel].mean(axis=1)
            b, g = np.interp(xb, xs, prof).mean(), np.interp(xg, xs, prof).mean()
            out[f"contrast_{wb * 1e3:.0f}mm"] = float((b - g) / (b + g)) if b + g > 0 else 0.0
        return out

    print(f"  {scene.name}: scan {n}x{n} on 0.5 m (pitch {pitch * 1e3:.2f} mm), "
          f"{n_bins} bins of 8 ps ({w * 1e3:.2f} mm), grid {grid.shape} (pitch "
          f"{h * 1e3:.2f} mm = scan pitch / {f})")
    # one PSF (the grid centre) for the Gram kernel in --quick: 27 PSFs of a 64x64 scan cost
    # minutes with the voxel-driven operators
    ko = {"kernel_options": {"n_samples": 1}} if args.quick else {}
    methods = [("lct", {}), ("fk", {}), ("bp", {}), ("fbp", {}),
               ("gram-wiener", {"snr": 1e4, "label": "gram-wiener-1e4", **ko}),
               ("gram-wiener", {"snr": 1e5, "label": "gram-wiener-1e5", **ko}),
               ("gram-cg", ko), ("gram-cg", {"max_steps": 200, "label": "gram-cg-200", **ko})]
    if args.quick:
        methods = [m for m in methods if m[0] in ("lct", "gram-wiener", "gram-cg")]
    rows = run_methods("fig4c", m, grid, args.out, methods, gt=(gdepth, mask), extra=extra)
    # LCT at its native lattice (what it really reconstructs), same metrics on its own grid
    lg = lattice_grid(m.scan, m.time, z_range=(float(lo[2]), float(hi[2])), voxel_size=w / 2)
    return {"grid": list(grid.shape), "voxel_pitch_m": h, "scan_pitch_m": pitch,
            "rows": strip(rows), "lct_lattice_grid": list(lg.shape),
            "fast_bp": fastbp_row(m, grid)}


def strip(rows):
    return [{k: v for k, v in r.items() if k != "albedo"} for r in rows]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="fastbp,su,toy,bunny,sim,fig4c")
    ap.add_argument("--quick", action="store_true", help="smaller cases (a few minutes)")
    ap.add_argument("--out", type=Path, default=Path("bench-baselines"))
    args = ap.parse_args()
    print(f"machine: {machine()}")
    print(f"quick: {args.quick}   output: {args.out}")
    results = {"machine": machine(), "quick": args.quick}
    for case in args.cases.split(","):
        print(f"\n== {case} ==")
        t0 = time.perf_counter()
        if case == "fastbp":
            res = case_fastbp(args)
        elif case in ("su", "toy", "bunny"):
            res = case_data(case, args)
        elif case == "sim":
            res = case_sim(args)
        elif case == "fig4c":
            res = case_fig4c(args)
        else:
            raise SystemExit(f"unknown case {case!r}")
        results[case] = res
        print(f"  ({time.perf_counter() - t0:.0f} s)")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
