"""Confocal points jittered around a lattice: the plan calibrates the sampled kernel on that
lattice (fast PSFs) instead of the points themselves. Measured in one run on this machine:

* quality: gram-wiener with the points' own sampled kernel against the lattice's, depth RMSE
  and MIP IoU on noisy simulations (32² points jittered by ±¼ and ±0.45 pitch; the letter S
  and the bunny; 10⁴ and 10⁶ photons);
* cost: the first call (fresh process, empty kernel cache) of ``nj.plan`` + its apply on 64²
  jittered points into 64³, against one voxel backprojection in the same process
  (``--exact`` also times the points' own kernel: minutes).

Run:  python benchmarks/bench_jittered.py [--skip-quality] [--exact]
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

import numpy as np

HERE = Path(__file__).resolve().parent


def jittered(n, fraction, seed=0):
    """``n × n`` confocal points of a 1 m (0.5 m for ``n ≤ 32``) wall, each moved by up to
    ``fraction`` of the pitch along x and y, shuffled."""
    import nlosjax as nj

    width = 0.5 if n <= 32 else 1.0
    g = np.asarray(nj.Scan.grid((0, 0), width, (n, n)), np.float64)
    rng = np.random.default_rng(seed)
    g[:, :2] += rng.uniform(-fraction, fraction, (len(g), 2)) * width / n
    return g[rng.permutation(len(g))]


def quality():
    from bench_priors import _scene

    import nlosjax as nj
    from nlosjax import kernels, metrics
    from nlosjax.simulate import SpadNoise, simulate_measurement

    t = nj.TimeAxis(0.0, 0.0048, 300)
    grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (32, 32, 24))
    for fraction in (0.25, 0.45):
        scan = nj.Scan.confocal(jittered(32, fraction))
        k_own = kernels.sampled_kernel(scan, t, grid, cache=False)
        p = nj.plan(nj.Measurement(scan, t, np.zeros((scan.n_pairs, t.n_bins), np.float32)),
                    grid, "gram-wiener", kernel_options={"cache": False})
        print(f"\n±{fraction} pitch: {p.info['kernel_scan']['why'][:60]}...; max deviation "
              f"{p.info['kernel_scan']['max_deviation_pitches']:.2f} pitch")
        for name in ("S", "bunny"):
            sc = _scene(name)
            if sc is None:
                continue
            gt, mask = sc.depth_map(grid)
            for photons in (1e4, 1e6):
                meas = simulate_measurement(scan, t, sc, 40_000, seed=1, noise=SpadNoise(
                    photons=photons, dark=0.05, ambient=0.05, jitter_sigma=0.004))
                own = nj.reconstruct(meas, grid, "gram-wiener", kernel=k_own)
                lat = nj.reconstruct(meas, grid, "gram-wiener")
                s = [metrics.score(np.asarray(r.albedo, np.float64), grid, gt, mask)
                     for r in (own, lat)]
                print(f"  {name:<6}{photons:.0e}: own kernel rmse {s[0]['depth_rmse'] * 1e3:6.2f}"
                      f" mm IoU {s[0]['iou']:.3f} | lattice's rmse "
                      f"{s[1]['depth_rmse'] * 1e3:6.2f} mm IoU {s[1]['iou']:.3f}", flush=True)


CHILD = """
import json, sys, time
sys.path.insert(0, {here!r})
import jax, jax.numpy as jnp, numpy as np
import nlosjax as nj
from bench_jittered import jittered
scan = nj.Scan.confocal(jittered(64, 0.25))
t = nj.TimeAxis(0.0, 0.02, 256)
grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 1.3], (64, 64, 64))
rho = np.zeros(grid.shape, np.float32); rho[32, 32, 32] = 1.0; rho[28, 35, 27] = 1.0
m = nj.Measurement(scan, t, nj.forward(scan, t, grid, jnp.asarray(rho)))
jax.block_until_ready(m.data)
def timed(fn):
    s = time.perf_counter(); jax.block_until_ready(fn()); return time.perf_counter() - s
bp1 = timed(lambda: nj.backproject(m, grid))
# warm figures: the best of three (this machine's speed moves by tens of % between calls)
bpw = min(timed(lambda: nj.backproject(m, grid)) for _ in range(3))
s = time.perf_counter()
p = nj.plan(m, grid, kernel_options={{"lattice_proxy": {proxy}}})
jax.block_until_ready(p(m)); first = time.perf_counter() - s
m2 = m.with_data(m.data * 1.3)
warm = min(timed(lambda: p(m2)) for _ in range(3))
# the deconvolution's own cost: the apply against a plan of the backprojection alone (the
# same jitted backprojection inside; the eager call above is not jitted as one program)
pb = nj.plan(m, grid, method="bp")
jax.block_until_ready(pb(m))
bp_plan = min(timed(lambda: pb(m2)) for _ in range(3))
print(json.dumps({{"bp_first": bp1, "bp_warm": bpw, "first": first, "warm": warm,
                  "bp_plan": bp_plan,
                  "kernel_s": p.info["time_kernel_s"]}}))
"""


def first_call(proxy: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NLOSJAX_CACHE": tmp}
        out = subprocess.run([sys.executable, "-c", CHILD.format(here=str(HERE), proxy=proxy)],
                             check=True, env=env, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])


def main():
    from nlosjax._platform import cpu_count, cpu_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-quality", action="store_true")
    ap.add_argument("--exact", action="store_true", help="also the points' own kernel")
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {cpu_count()} cores")
    if not args.skip_quality:
        quality()
    print("\n64² points jittered by ±¼ pitch → 64³, fresh process, empty kernel cache")
    for proxy in (True, False) if args.exact else (True,):
        t = time.perf_counter()
        r = first_call(proxy)
        print(f"  kernel on {'the lattice' if proxy else 'the points'}: plan + first apply "
              f"{r['first']:.1f} s (kernel {r['kernel_s']:.1f} s), warm apply {r['warm']:.2f} s;"
              f" one voxel backprojection {r['bp_warm']:.2f} s warm ({r['bp_first']:.2f} s "
              f"first; warm: best of 3): first call {r['first'] / r['bp_warm']:.1f}× a "
              f"backprojection, deconvolution "
              f"{(r['warm'] - r['bp_plan']) / r['bp_plan'] * 100:.0f} % of one (a plan of bp, "
              f"warm: {r['bp_plan']:.2f} s) [{time.perf_counter() - t:.0f} s]", flush=True)


if __name__ == "__main__":
    main()
