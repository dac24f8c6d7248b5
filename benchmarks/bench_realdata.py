"""The Gram methods on the paper's own captures: times, iterations, a sharpness figure, MIPs.

Captures (in ../shared/data, or ``$NLOSJAX_DATA``; a missing file is skipped with a message):

* ``bunny``: ``conv_nlos/bunny_transient.mat`` — Ahn et al.'s simulated bunny, confocal 64×64,
  300 bins of 4.8 mm; reconstructed on the file's own box at 64×64×32 voxels;
* ``toy``: ``conv_nlos/toy_transient.mat`` — their real SPAD capture, confocal 26×26, 223 bins
  of 19.2 mm; the file's box at 52×52×52 voxels;
* ``su``: ``stanford_lct/data_s_u.mat`` — the LCT paper's "SU" capture, confocal 64×64, read
  with the LCT reference preprocessing (``LCT_REFERENCE``: 4 ps bins summed to 16 ps, the first
  600 native bins zeroed); the scan lattice, z ∈ [0.4, 1.2] m, 64×64×64 voxels.

(The grids of ``bench_baselines.py``, so the two share the cached kernels.) Every capture is
loaded with ``nlosjax.load`` and reconstructed with ``nlosjax.reconstruct`` by bp, fbp,
gram-wiener (default ``boundary="edge"``; also the zero-padded variant of before issue 5,
``gram-wiener-zero``), gram-cg and, with ``--full``, full-cg at ``--full-steps`` iterations (a
forward model and a backprojection per iteration: slow). Each method runs twice — the first
call compiles and calibrates (kernel time, cached on disk under ``$NLOSJAX_CACHE``), the second
is the one timed — and the table lists the times of ``result.info``: backprojection, the
deconvolution / filter / solve, the total of ``reconstruct``, the iterations, and two
sharpness figures without ground truth, both on the MIP along z with negatives clipped to 0:

* ``top5%``: the share of the MIP's energy (Σ mip²) in its brightest 5 % of pixels — 0.05 for
  a flat image, 1 when all the energy is in a few pixels (a concentrated, sharp image);
* ``lapvar``: the variance of the 5-point Laplacian of the MIP scaled to peak 1 (edge
  sharpness; rewards noise too, so read it with the images).

With ``--out DIR``: ``DIR/<capture>_mips.png``, the MIPs side by side (written atomically).
``--quick``: the scans pooled 2×2 and coarser grids (a smoke test).

Run:  python benchmarks/bench_realdata.py [--captures bunny,toy,su] [--full] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import nlosjax as nj
from nlosjax import metrics

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared" /
                           "data"))
CAPTURES = {
    "bunny": "conv_nlos/bunny_transient.mat",
    "toy": "conv_nlos/toy_transient.mat",
    "su": "stanford_lct/data_s_u.mat",
}


def load_capture(name, quick):
    """``(measurement, grid)`` for a capture (the grids of ``bench_baselines.py``), or
    ``None`` when its file is absent."""
    from bench_baselines import _load  # same folder: run as ``python benchmarks/...``

    loaded = _load(name, quick)
    if loaded is None:
        return None
    m, grid, _ = loaded
    return m.with_data(jnp.asarray(m.data, jnp.float32)), grid


def sharpness(albedo):
    """``(top5%, lapvar)`` of the z-MIP (negatives clipped), see the module docstring."""
    mip = metrics.mip(np.maximum(np.asarray(albedo, np.float64), 0.0))
    e = np.sort(mip.ravel() ** 2)[::-1]
    total = e.sum()
    k = max(1, int(np.ceil(0.05 * e.size)))
    top = float(e[:k].sum() / total) if total > 0 else 0.0
    peak = mip.max()
    img = mip / peak if peak > 0 else mip
    lap = (img[2:, 1:-1] + img[:-2, 1:-1] + img[1:-1, 2:] + img[1:-1, :-2]
           - 4 * img[1:-1, 1:-1])
    return top, float(np.var(lap))


def methods(args):
    out = [("bp", "bp", {}), ("fbp", "fbp", {}), ("gram-wiener", "gram-wiener", {}),
           ("gram-wiener-zero", "gram-wiener", {"boundary": "zero"}),
           ("gram-cg", "gram-cg", {})]
    if args.full:
        out.append(("full-cg", "full-cg", {"max_steps": args.full_steps}))
    return out


def run_capture(name, args):
    loaded = load_capture(name, args.quick)
    if loaded is None:
        print(f"\n== {name}: {DATA / CAPTURES[name]} not found, skipped")
        return None
    m, grid = loaded
    print(f"\n== {name}: {CAPTURES[name]}, scan {m.scan.grid_shape}, {m.time.n_bins} bins of "
          f"{float(m.time.bin_width) * 1e3:.2f} mm, grid {grid.shape} (voxel "
          f"{' x '.join(f'{v * 1e3:.1f}' for v in np.asarray(grid.voxel_size))} mm)")
    head = (f"{'method':<18}{'BP s':>8}{'deconv s':>10}{'total s':>9}{'kernel s':>10}"
            f"{'iters':>7}{'top5%':>8}{'lapvar':>10}")
    print(head)
    print("-" * len(head))
    rows = []
    for label, method, opts in methods(args):
        first = nj.reconstruct(m, grid, method=method, **opts)
        r = first if method == "full-cg" else nj.reconstruct(m, grid, method=method, **opts)
        albedo = np.asarray(jax.block_until_ready(r.albedo))
        i = r.info
        dec = i.get("time_deconvolution_s", i.get("time_filter_s", i.get("time_solve_s", 0.0)))
        top, lv = sharpness(albedo)
        # a planned method runs as one program (time_apply_s): backprojection and deconvolution
        row = {"method": label, "bp_s": i.get("time_backprojection_s", i.get("time_apply_s", 0.0)),
               "deconv_s": dec,
               "total_s": i["time_total_s"], "kernel_s": first.info.get("time_kernel_s"),
               "iterations": i.get("iterations"), "top5": top, "lapvar": lv,
               "albedo": albedo}
        rows.append(row)
        ks = "" if row["kernel_s"] is None else f"{row['kernel_s']:.2f}"
        it = "" if row["iterations"] is None else str(row["iterations"])
        print(f"{label:<18}{row['bp_s']:>8.3f}{dec:>10.3f}{row['total_s']:>9.3f}{ks:>10}"
              f"{it:>7}{top:>8.3f}{lv:>10.2e}", flush=True)
    if args.out is not None:
        path = args.out / f"{name}_mips.png"
        plot(path, name, grid, rows)
        print(f"wrote {path}")
    return rows


def plot(path, name, grid, rows):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from nlosjax._atomic import atomic_path

    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    n = len(rows)
    fig = Figure(figsize=(2.6 * n, 3.0))
    FigureCanvasAgg(fig)
    for k, r in enumerate(rows):
        ax = fig.add_subplot(1, n, k + 1)
        ax.imshow(metrics.mip(np.maximum(r["albedo"], 0.0)).T, origin="lower", cmap="gray",
                  extent=(lo[0], hi[0], lo[1], hi[1]))
        ax.set_title(f"{r['method']}\ntop5% {r['top5']:.2f}", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"{name}: MIP along z (nlosjax frame, x right, y up)", fontsize=9)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--captures", default="bunny,toy,su")
    ap.add_argument("--full", action="store_true", help="also full-cg (slow)")
    ap.add_argument("--full-steps", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="pooled scans, coarse grids")
    ap.add_argument("--out", type=Path, default=None, help="folder for the MIP PNGs")
    args = ap.parse_args()
    from nlosjax._platform import describe

    print(f"machine: {describe()}; data: {DATA}")
    for name in args.captures.split(","):
        if name not in CAPTURES:
            raise SystemExit(f"unknown capture {name!r}; expected some of {sorted(CAPTURES)}")
        run_capture(name, args)


if __name__ == "__main__":
    main()
