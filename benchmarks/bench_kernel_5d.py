"""The 5-D kernel from histogram PSFs against the exact (voxel-driven) one, in one run.

Setup: bench_gram's 5D (16²×16² pairs, 32³ grid, 16 ps bins). Calibrates the sampled kernel
both ways (cache off): the time of each, the kernels' relative difference and their
convolutional errors (1 − energy); then, for the S and the bunny (SPAD noise, 10⁵ and 10⁷
photons), gram-wiener with each kernel (the same backprojection and GCV λ rule): MIP depth
RMSE and IoU. Last, the first call of ``nj.plan`` + its apply in a fresh process (empty kernel
cache, compilation included) beside one warm voxel backprojection of this process. The exact
calibration takes ~5 minutes on 2 cores.

Run:  python benchmarks/bench_kernel_5d.py [--quick] [--first-call]
(--quick: 8²×8² into 16³; --first-call: only the first call and the warm BP)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from bench_gram import machine, noisy_captures, setup  # benchmarks/ is the script's folder

import nlosjax as nj
from nlosjax import kernels, metrics
from nlosjax.backends import psf_windows_for


def _timed(fn, *a, **kw):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*a, **kw))
    return out, time.perf_counter() - t


CHILD = """
import json, sys, time
sys.path.insert(0, {here!r})
import jax, numpy as np
from bench_gram import setup
import nlosjax as nj
scan, t, grid = setup("5d", {quick!r})
rho = np.zeros(grid.shape, np.float32)
rho[grid.shape[0] // 3: grid.shape[0] // 2, grid.shape[1] // 2, grid.shape[2] // 3] = 1.0
m = nj.Measurement(scan, t, jax.block_until_ready(nj.forward(scan, t, grid, rho)))
t1 = time.perf_counter()
p = nj.plan(m, grid)
jax.block_until_ready(p(m))
print(json.dumps({{"seconds": time.perf_counter() - t1, "psfs": p.info.get("kernel_psfs"),
                  "kernel_s": p.info.get("time_kernel_s")}}))
"""


def first_call(quick: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NLOSJAX_CACHE": tmp}
        here = str(Path(__file__).resolve().parent)
        out = subprocess.run([sys.executable, "-c", CHILD.format(here=here, quick=quick)],
                             check=True, env=env, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--first-call", action="store_true",
                    help="only the warm backprojection and the fresh-process first call")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    scan, t, grid = setup("5d", args.quick)
    bp_probe = nj.Measurement(scan, t, np.zeros((scan.n_pairs, t.n_bins), np.float32))
    nj.reconstruct(bp_probe, grid, "bp")
    _, t_bp = _timed(lambda: nj.reconstruct(bp_probe, grid, "bp").albedo)
    print(f"5D {scan.n_pairs} pairs -> {grid.shape}; one voxel backprojection (warm): "
          f"{t_bp:.2f} s")
    if not args.first_call:
        kernels_and_scores(scan, t, grid, t_bp, args.quick)
    fc = first_call(args.quick)
    print(f"first call (fresh process, empty cache): plan + apply {fc['seconds']:.1f} s "
          f"(kernel {fc['kernel_s']:.1f} s, by {fc['psfs']} PSFs) = {fc['seconds'] / t_bp:.2f}× "
          f"one warm voxel backprojection ({t_bp:.2f} s)")


def kernels_and_scores(scan, t, grid, t_bp, quick):
    fast, t_fast = _timed(kernels.sampled_kernel, scan, t, grid, cache=False,
                          windows=psf_windows_for("auto"))
    exact, t_exact = _timed(kernels.sampled_kernel, scan, t, grid, cache=False)
    a, b = np.asarray(fast.values), np.asarray(exact.values)
    diff = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    print(f"kernel: histogram {t_fast:.1f} s ({t_fast / t_bp:.1f} BPs), exact {t_exact:.1f} s "
          f"({t_exact / t_bp:.1f} BPs); relative difference {diff:.4f}; 1 − energy: "
          f"histogram {1 - fast.info['energy_fraction']:.4f}, exact "
          f"{1 - exact.info['energy_fraction']:.4f}; PSFs computed "
          f"{fast.info['n_psfs_computed']} of {fast.info['n_psfs']}")
    print(f"{'scene':<8}{'photons':>9}{'kernel':>11}{'rmse mm':>9}{'IoU':>6}")
    for name, photons, m, gt_depth, mask in noisy_captures(
            scan, t, grid, (1e5, 1e7), 20_000 if quick else 50_000):
        for label, k in (("histogram", fast), ("exact", exact)):
            r = nj.reconstruct(m, grid, "gram-wiener", kernel=k)
            s = metrics.score(np.asarray(r.albedo, np.float64), grid, gt_depth, mask)
            print(f"{name:<8}{photons:>9.0e}{label:>11}{s['depth_rmse'] * 1e3:>9.2f}"
                  f"{s['iou']:>6.3f}")


if __name__ == "__main__":
    main()
