"""Throughput of the core operators: voxel-pair updates per second, compile vs run time, memory.

Cases (issue 2):
  (a) confocal 64×64 scan, 512 bins, into 64³ voxels;
  (b) exhaustive 5D 16²×16² into 32³;
  (c) exhaustive 5D 16²×16² into 64³ (the memory case: must stay under 2 GB peak);
each for nearest and linear interpolation, backprojection and forward model. The baseline
(case a) is the naive form: a plain ``lax.scan`` over scan points gathering one bin per voxel,
with three separate coordinate arrays (the faster of the naive layouts).

Run:  python benchmarks/bench_operators.py [--quick] [--cases a,b,c]
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

import nlosjax as nj
from nlosjax._platform import describe


def machine() -> str:
    return describe(jax_device=True)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timeit(fn, *args, repeat=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    run = min(runs)
    return first - run, run


def naive_confocal_bp(points, t0, w, n_bins, data, grid):
    """Baseline: lax.scan over scan points, nearest bin, falloff, three coordinate arrays."""
    X, Y, Z = jnp.meshgrid(*grid.axes(), indexing="ij")

    def step(acc, xs):
        p, d = xs
        r2 = (X - p[0]) ** 2 + (Y - p[1]) ** 2 + (Z - p[2]) ** 2
        k = jnp.floor((2 * jnp.sqrt(r2) - t0) / w).astype(jnp.int32)
        ok = (k >= 0) & (k < n_bins)
        return acc + jnp.where(ok, d[jnp.clip(k, 0, n_bins - 1)], 0.0) / (r2 * r2), None

    acc, _ = jax.lax.scan(step, jnp.zeros(X.shape, data.dtype), (points, data))
    return acc


def case(name):
    rng = np.random.default_rng(0)
    if name == "a":
        pts = nj.Scan.grid((0.0, 0.0), 0.5, (64, 64))
        scan = nj.Scan.confocal(pts, grid_shape=(64, 64))
        t = nj.TimeAxis(0.0, 0.005, 512)
        grid = nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.8], (64, 64, 64))
    else:
        lasers = nj.Scan.grid((0.0, 0.0), 0.5, (16, 16))
        sensors = nj.Scan.grid((0.0, 0.0), 0.5, (16, 16))
        scan = nj.Scan.exhaustive(lasers, sensors, grid_shape=(16, 16, 16, 16))
        t = nj.TimeAxis(0.0, 0.01, 256)
        n = 32 if name == "b" else 64
        grid = nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.8], (n, n, n))
    data = jnp.asarray(rng.random((scan.n_pairs, t.n_bins), dtype=np.float32))
    rho = jnp.asarray(rng.random(grid.shape, dtype=np.float32))
    return scan, t, grid, data, rho


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="a,b,c")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=None,
                    help="pair_chunk (default: the library default)")
    ap.add_argument("--skip-forward", action="store_true")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    print(f"{'case':<5}{'op':<10}{'interp':<9}{'compile s':>10}{'run s':>9}{'updates/s':>12}"
          f"{'peak RSS MB':>13}")
    for name in args.cases.split(","):
        scan, t, grid, data, rho = case(name)
        updates = scan.n_pairs * grid.n_voxels
        if name == "a":
            naive = jax.jit(naive_confocal_bp, static_argnums=(3,))
            c, r = timeit(naive, scan.sensor_points, t.t0, t.bin_width, t.n_bins, data, grid,
                          repeat=args.repeat)
            print(f"{name:<5}{'naive-bp':<10}{'nearest':<9}{c:>10.2f}{r:>9.3f}{updates / r:>12.3e}"
                  f"{peak_rss_mb():>13.0f}")
        for interp in ("nearest", "linear"):
            def bp(d, interp=interp, scan=scan, t=t, grid=grid):
                return nj.backproject_data(scan, t, d, grid, falloff=True, interp=interp,
                                           pair_chunk=args.chunk)

            c, r = timeit(bp, data, repeat=args.repeat)
            print(f"{name:<5}{'bp':<10}{interp:<9}{c:>10.2f}{r:>9.3f}{updates / r:>12.3e}"
                  f"{peak_rss_mb():>13.0f}")
            if args.skip_forward:
                continue

            def fwd(x, interp=interp, scan=scan, t=t, grid=grid):
                return nj.forward(scan, t, grid, x, falloff=True, interp=interp,
                                  pair_chunk=args.chunk)

            c, r = timeit(fwd, rho, repeat=args.repeat)
            print(f"{name:<5}{'forward':<10}{interp:<9}{c:>10.2f}{r:>9.3f}{updates / r:>12.3e}"
                  f"{peak_rss_mb():>13.0f}")


if __name__ == "__main__":
    main()
