"""Proposition 1's infinite-wall kernel (nlosjax.analytic) against the sampled kernel (issue 5c).

For confocal and 5-D scans on walls from the benchmark's 0.5 m up to 4 m, it prints how the
analytic kernel (no PSFs; seconds) compares with the sampled SVD kernel of the same geometry
(27 exact PSFs through the operators): normalised correlation, relative L2 difference, the ratio
of their sums, and the share of the direction weight the finite wall covers (the zeroth-order
prediction of that ratio), and the error of each kernel in the operator sense,
``‖AᵀA p − f ∗ (z⁻ᵖ p)‖ / ‖AᵀA p‖`` over four random sparse probe volumes ``p``.

Run:  python benchmarks/bench_analytic_kernel.py [--quick] [--kinds confocal,5d] [--walls 0.5,1,2,4]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import nlosjax as nj
from nlosjax._platform import describe
from nlosjax.kernels import _probes, analytic_kernel, sampled_kernel

jax.config.update("jax_enable_x64", True)

C = 0.299792458  # m per ns


def geometry(kind, wall, quick):
    if kind == "confocal":
        m = 32 if quick else 64
        pts = nj.Scan.grid((0, 0), wall, (m, m))
        scan = nj.Scan.confocal(pts, grid_shape=(m, m))
        width = 0.008 * C
    else:
        m = 8 if quick else 16
        pts = nj.Scan.grid((0, 0), wall, (m, m))
        scan = nj.Scan.exhaustive(pts, pts, grid_shape=(m, m, m, m))
        width = 0.016 * C
    n = 16 if quick else 32
    grid = nj.VolumeGrid([-0.15, -0.15, 0.2], [0.15, 0.15, 0.5], (n, n, n))
    far = 2 * np.hypot(np.hypot(wall / 2 + 0.15, wall / 2 + 0.15), 0.5)
    return scan, nj.TimeAxis(0.0, width, int(np.ceil(far / width))), grid


def corr(a, b):
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--walls", default="0.5,1,2,4")
    ap.add_argument("--kinds", default="confocal,5d")
    args = ap.parse_args()
    print(f"machine: {describe(jax_device=True)}")
    print(f"{'scan':<10}{'wall m':>7}{'share':>7}{'analytic s':>11}{'sampled s':>10}"
          f"{'corr':>7}{'rel L2':>8}{'sum a/s':>8}{'1/share':>8}"
          f"{'  operator error: sampled':>26}{'analytic':>9}{'analytic+wall':>14}")
    for kind in args.kinds.split(","):
        for wall in map(float, args.walls.split(",")):
            scan, t, grid = geometry("confocal" if kind == "confocal" else "5d", wall, args.quick)
            t0 = time.perf_counter()
            A = analytic_kernel(scan, t, grid, falloff=False if kind == "confocal" else True)
            ta = time.perf_counter() - t0
            t0 = time.perf_counter()
            S = sampled_kernel(scan, t, grid, falloff=kind != "confocal", cache=False)
            ts = time.perf_counter() - t0
            a, s = np.asarray(A.values, np.float64), np.asarray(S.values, np.float64)
            share = A.info["wall_weight_fraction"]
            fo = kind != "confocal"
            Af = analytic_kernel(scan, t, grid, falloff=fo, finite_wall=True)
            probes = _probes(grid, 4, 0.002, jax.random.PRNGKey(0), jnp.float64)
            exact = [nj.backproject_data(scan, t, nj.forward(scan, t, grid, p, falloff=True),
                                         grid, falloff=fo) for p in probes]
            errs = []
            for k in (S, A, Af):
                G = k.operator(grid, dtype=jnp.float64)
                errs.append(np.sqrt(sum(float(jnp.sum((G(p) - e) ** 2)) for p, e in
                                        zip(probes, exact, strict=True)) /
                                    sum(float(jnp.sum(e ** 2)) for e in exact)))
            print(f"{kind:<10}{wall:>7.2f}{share:>7.3f}{ta:>11.2f}{ts:>10.1f}{corr(a, s):>7.3f}"
                  f"{np.linalg.norm(a - s) / np.linalg.norm(s):>8.3f}{a.sum() / s.sum():>8.3f}"
                  f"{1 / share:>8.3f}{errs[0]:>26.3f}{errs[1]:>9.3f}{errs[2]:>14.3f}")


if __name__ == "__main__":
    main()
