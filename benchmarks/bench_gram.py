"""Speed against error of the paper's methods (issues 5 and 6) on simulated scenes.

For each setup (confocal 64×64 with 8 ps bins; 5D 16²×16²) and scene (the Stanford bunny mesh
from ../shared/data when present, the procedural S) it renders a transient with SPAD noise,
reconstructs with bp, fbp, gram-wiener, gram-cg, full-cg (and the regularised gram methods
with --priors) and prints: the backprojection time, the deconvolution (or solve) time, the
kernel calibration time (once per geometry, cached on disk), iterations, and the MIP depth
errors (mean / median / RMSE, mm) with the best-threshold IoU of the MIP footprint.

Run:  python benchmarks/bench_gram.py [--quick] [--setups confocal,5d] [--scenes s,bunny]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import nlosjax as nj
from nlosjax import metrics
from nlosjax._platform import describe
from nlosjax.simulate import SpadNoise, simulate_measurement
from nlosjax.simulate.scenes import Scene, letter_s, load_mesh, place_mesh

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared" /
                           "data"))


def machine() -> str:
    return describe(jax_device=True)


def scene(name):
    if name == "s":
        return Scene.from_parts((letter_s((0.0, 0.0, 0.35), 0.25), 1.0), name="S")
    path = DATA / "meshes" / "bun_zipper_res4.ply"
    if not path.exists():
        return None
    mesh = place_mesh(load_mesh(path), center=(0.0, 0.0, 0.35), size=0.25,
                      rotation=(0.0, 180.0, 0.0))  # y up, facing the wall (−z)
    return Scene.from_parts((mesh, 1.0), name="bunny")


def noisy_captures(scan, t, grid, photon_levels, n_samples, *, seed=0, names=("s", "bunny")):
    """``(scene name, photons, measurement, ground-truth depth, mask)`` for each scene found
    and photon budget: rendered with SPAD noise (dark and ambient 0.01, 4 mm jitter)."""
    for name in names:
        sc = scene(name)
        if sc is None:
            continue
        gt_depth, mask = sc.depth_map(grid)
        for photons in photon_levels:
            m = simulate_measurement(scan, t, sc, n_samples, seed=seed,
                                     noise=SpadNoise(photons=photons, dark=0.01, ambient=0.01,
                                                     jitter_sigma=0.004))
            yield name, photons, m, gt_depth, mask


def setup(name, quick):
    c = 0.299792458  # m per ns
    if name == "confocal":
        n = 32 if quick else 64
        scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (n, n)), grid_shape=(n, n))
        w = 0.008 * c  # 8 ps of path
        grid = nj.VolumeGrid([-0.15, -0.15, 0.2], [0.15, 0.15, 0.5],
                             (32, 32, 32) if quick else (64, 64, 64))
    else:
        n = 8 if quick else 16
        wall = nj.Scan.grid((0, 0), 0.5, (n, n))
        scan = nj.Scan.exhaustive(wall, wall, grid_shape=(n, n, n, n))
        w = 0.016 * c
        grid = nj.VolumeGrid([-0.15, -0.15, 0.2], [0.15, 0.15, 0.5],
                             (24, 24, 24) if quick else (32, 32, 32))
    far = 2 * np.sqrt(2 * 0.4**2 + 0.5**2)
    t = nj.TimeAxis(0.0, w, int(np.ceil(far / w)))
    return scan, t, grid


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--setups", default="confocal,5d")
    ap.add_argument("--scenes", default="s,bunny")
    ap.add_argument("--priors", action="store_true", help="also gram-fista and gram-admm")
    ap.add_argument("--full-steps", type=int, default=30)
    ap.add_argument("--photons", type=float, default=1e7)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    methods = [("bp", {}), ("fbp", {}), ("gram-wiener", {}), ("gram-cg", {"max_steps": 30}),
               ("full-cg", {"max_steps": args.full_steps})]
    if args.priors:
        methods += [("gram-fista", {"l1": 1e-3, "max_steps": 100}),
                    ("gram-admm", {"l1": 1e-3, "tv": 1e-4, "max_steps": 300})]
    for sname in args.setups.split(","):
        scan, t, grid = setup(sname, args.quick)
        for scname in args.scenes.split(","):
            sc = scene(scname)
            if sc is None:
                print(f"[{scname}: mesh not found under {DATA}, skipped]")
                continue
            t0 = time.perf_counter()
            meas = simulate_measurement(scan, t, sc, 50_000, seed=0,
                                        noise=SpadNoise(photons=args.photons, dark=0.01,
                                                        ambient=0.01, jitter_sigma=0.004))
            t_render = time.perf_counter() - t0
            gt_depth, mask = sc.depth_map(grid)
            print(f"\n== {sname} ({scan.n_pairs} pairs, {t.n_bins} bins of "
                  f"{float(t.bin_width) * 1e3:.2f} mm) / {scname}, grid {grid.shape}; rendered in "
                  f"{t_render:.1f} s")
            print(f"{'method':<12}{'bp s':>8}{'deconv s':>10}{'kernel s':>10}{'iters':>7}"
                  f"{'mean mm':>9}{'median mm':>11}{'rmse mm':>9}{'IoU':>6}")
            for name, opts in methods:
                # warm-up run (compilation, kernel calibration cached), then the timed run;
                # the full solve runs once (its compile time is a small part of it)
                first = nj.reconstruct(meas, grid, method=name, **opts)
                r = first if name.startswith("full") else nj.reconstruct(meas, grid, method=name,
                                                                         **opts)
                s = metrics.score(np.asarray(r.albedo, np.float64), grid, gt_depth, mask)
                i = r.info
                dec = i.get("time_deconvolution_s", i.get("time_filter_s", i.get("time_solve_s",
                                                                                  0.0)))
                bp_s = i.get("time_backprojection_s", i.get("time_apply_s", 0.0))  # planned: all
                print(f"{name:<12}{bp_s:>8.3f}{dec:>10.3f}"
                      f"{first.info.get('time_kernel_s', 0.0):>10.3f}"
                      f"{i.get('iterations', ''):>7}"
                      f"{s['depth_mean'] * 1e3:>9.2f}{s['depth_median'] * 1e3:>11.2f}"
                      f"{s['depth_rmse'] * 1e3:>9.2f}{s['iou']:>6.2f}")


if __name__ == "__main__":
    main()
