"""Render time of the simulator: a 64×64 confocal scan of a 10⁵-sample Stanford bunny.

Prints the machine (CPU model, cores, JAX device), the compile time and the run time (best of
``--repeat``) apart, and the throughput in sample-pair updates per second. Optional cases: an
exhaustive 16²×16² scan and the visibility (self-occlusion) pass.

Run:  python benchmarks/bench_render.py [--samples 100000] [--chunk 4] [--exhaustive]
                                        [--visibility] [--float64]
The bunny is read from ../shared/data/meshes/bun_zipper_res4.ply (or $NLOSJAX_DATA).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax
import numpy as np

import nlosjax as nj
from nlosjax import simulate as sim
from nlosjax._platform import describe


def machine() -> str:
    return describe(jax_device=True)


def timeit(fn, repeat):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return first - min(runs), min(runs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--scan", type=int, default=64)
    ap.add_argument("--bins", type=int, default=512)
    ap.add_argument("--chunk", type=int, default=None, help="pair_chunk (library default)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--exhaustive", action="store_true", help="also a 16²×16² 5D scan")
    ap.add_argument("--visibility", action="store_true", help="also the self-occlusion pass")
    ap.add_argument("--float64", action="store_true")
    args = ap.parse_args()
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    data = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared"
                               / "data"))
    bunny = sim.place_mesh(sim.load_mesh(data / "meshes" / "bun_zipper_res4.ply"),
                           center=(0.0, 0.0, 0.45), size=0.3, rotation=(0, 180, 0))
    s = sim.sample_surface(bunny, args.samples, seed=0)
    dtype = np.float64 if args.float64 else np.float32
    pts, nrm = s.points.astype(dtype), s.normals.astype(dtype)
    alb, area = s.albedo.astype(dtype), s.area.astype(dtype)
    time_axis = nj.TimeAxis(0.0, 0.0048, args.bins)
    n = args.scan
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.5, (n, n)).astype(dtype),
                            grid_shape=(n, n))
    print(f"machine: {machine()}")
    print(f"bunny: {len(bunny.faces)} faces, {len(s)} samples, {time_axis.n_bins} bins of "
          f"{float(time_axis.bin_width) * 1e3:.1f} mm, dtype {np.dtype(dtype).name}")
    print(f"{'case':<28}{'compile s':>10}{'run s':>9}{'updates/s':>12}")

    def report(name, fn, n_pairs):
        c, r = timeit(fn, args.repeat)
        print(f"{name:<28}{c:>10.2f}{r:>9.3f}{n_pairs * len(s) / r:>12.3e}", flush=True)

    for cos in (True, False):
        report(f"confocal {n}x{n} cos={cos}", lambda cos=cos: sim.render_points(
            scan, time_axis, pts, nrm, alb, area, cosines=cos, pair_chunk=args.chunk),
            scan.n_pairs)
    if args.exhaustive:
        g = nj.Scan.grid((0.0, 0.0), 0.5, (16, 16)).astype(dtype)
        ex = nj.Scan.exhaustive(g, g, grid_shape=(16, 16, 16, 16))
        report("exhaustive 16^2 x 16^2", lambda: sim.render_points(
            ex, time_axis, pts, nrm, alb, area, pair_chunk=args.chunk), ex.n_pairs)
    if args.visibility:
        small = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.5, (16, 16)).astype(dtype))
        t0 = time.perf_counter()
        jax.block_until_ready(sim.render_points(small, time_axis, pts, nrm, alb, area,
                                                visibility=True, occluder=bunny))
        dt = time.perf_counter() - t0
        import trimesh.ray

        engine = "embree" if trimesh.ray.has_embree else "trimesh ray_triangle (rtree)"
        rate = small.n_pairs * len(s) / dt
        print(f"{'visibility confocal 16x16':<28}{'':>10}{dt:>9.3f}{rate:>12.3e}  ({engine})")


if __name__ == "__main__":
    main()
