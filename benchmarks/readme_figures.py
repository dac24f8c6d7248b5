"""The figures of README.md: one scene and two real captures, five methods side by side.

``benchmarks/figures/<name>.png`` holds the x-y MIPs (max over depth, negatives clipped) of
``bp``, ``fbp``, ``lct``, ``fk`` and ``gram-wiener`` with their default options, for

* ``demo``: the scene of ``nlosjax demo`` (an S, a sphere and a square behind a 0.6 m wall,
  confocal 32×32, SPAD noise), with its ground truth as the first panel;
* ``data_s_u``: the LCT paper's real "SU" capture, read with the LCT reference preprocessing;
* ``toy``: Ahn et al.'s real toy scene

(the real captures from ``../shared/data`` or ``$NLOSJAX_DATA``, skipped when absent). Each
panel's title gives the wall-clock time of the method's second call (the first compiles, and
calibrates the Gram kernel).

Run:  python benchmarks/readme_figures.py [--out benchmarks/figures] [--skip-demo]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import nlosjax as nj
from nlosjax._platform import cpu_count, cpu_model

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared" /
                           "data"))
METHODS = ("bp", "fbp", "lct", "fk", "gram-wiener")


def captures(demo=True):
    """``name -> (measurement, grid, ground-truth MIP or None)``: the demo scene and the real
    captures present."""
    from nlosjax.baselines import lattice_grid
    from nlosjax.io import LCT_REFERENCE, paper_grid

    out = {}
    if demo:
        from nlosjax.simulate.demo import DemoConfig, demo_setup
        from nlosjax.simulate.render import simulate_measurement

        cfg = DemoConfig()
        scene, scan, time_axis, grid = demo_setup(cfg)
        m = simulate_measurement(scan, time_axis, scene, cfg.n_samples, noise=cfg.noise,
                                 seed=cfg.seed)
        gt = np.asarray(scene.voxelize(grid, mode="occupancy"), np.float32)
        out["demo"] = (m, grid, gt)
    su = DATA / "stanford_lct" / "data_s_u.mat"
    if su.exists():
        m = nj.load(su, **LCT_REFERENCE)
        out["data_s_u"] = (m, lattice_grid(m.scan, m.time, z_range=(0.4, 1.2),
                                           voxel_size=0.8 / 64), None)
    toy = DATA / "conv_nlos" / "toy_transient.mat"
    if toy.exists():
        pg = paper_grid(toy)
        out["toy"] = (nj.load(toy), nj.VolumeGrid(pg.lo, pg.hi, (52, 52, 52)), None)
    return out


def mip_figure(path, name, results, grid):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nlosjax.io.figures import save_png

    fig, axes = plt.subplots(1, len(results), figsize=(2.6 * len(results), 2.9))
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    for ax, (method, (albedo, seconds)) in zip(axes, results.items(), strict=True):
        mip = np.clip(np.asarray(albedo), 0, None).max(axis=2)
        ax.imshow(mip.T, origin="lower", cmap="gray",
                  extent=(lo[0], hi[0], lo[1], hi[1]))
        ax.set_title(method + ("" if seconds is None else f"\n{seconds:.2f} s"), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{name}: x-y MIPs, default options", fontsize=10)
    fig.tight_layout()
    save_png(fig, path, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "figures"))
    ap.add_argument("--skip-demo", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {cpu_model()}, {cpu_count()} cores")
    for name, (m, grid, gt) in captures(not args.skip_demo).items():
        results = {} if gt is None else {"ground truth": (gt, None)}
        for method in METHODS:
            nj.reconstruct(m, grid, method=method)  # compile, calibrate
            t = time.perf_counter()
            r = nj.reconstruct(m, grid, method=method)
            results[method] = (r.albedo, time.perf_counter() - t)
            print(f"{name:9s} {method:12s} {results[method][1]:7.2f} s")
        mip_figure(out / f"{name}.png", name, results, grid)


if __name__ == "__main__":
    main()
