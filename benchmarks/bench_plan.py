"""``nj.plan`` on real captures and on bare confocal points: its choices, first call and warm
apply beside LCT, f-k and one voxel backprojection, measured in one run on this machine.

For each capture: the plan (host side: lattice, backprojection, kernel calibration, compile)
and its warm apply (another capture of the same geometry: the data scaled and shifted), LCT and
f-k warm, and ``reconstruct(method="bp")`` warm (the voxel-driven backprojection). Writes the
x-y MIPs (max over depth) of the plan's default (gram-wiener), bp, LCT and f-k to
``benchmarks/figures/plan_<name>.png``.

Run:  python benchmarks/bench_plan.py [--out benchmarks/figures]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np
from readme_figures import captures  # benchmarks/ is the script's folder

import nlosjax as nj
from nlosjax._platform import cpu_count, cpu_model


def _timed(fn, *args, **kw):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kw))
    return out, time.perf_counter() - t


def bare_points(n=64):
    """A confocal 64×64 scan given as bare points (no grid_shape), a point target."""
    g = np.asarray(nj.Scan.grid((0, 0), 1.0, (n, n)), np.float64)
    g = g[np.random.default_rng(0).permutation(len(g))]
    scan = nj.Scan.confocal(g)
    time_axis = nj.TimeAxis(0.0, 0.02, 256)
    grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 1.3], (64, 64, 64))
    rho = np.zeros(grid.shape)
    rho[20:40, 30, 20] = 1.0
    rho[44, 10:50, 40] = 1.0
    data = nj.forward(scan, time_axis, grid, rho, falloff=True)
    return nj.Measurement(scan, time_axis, data), grid


def run(name, m, grid, out):
    other = m.with_data(m.data * 1.5 + 0.01 * float(np.asarray(m.data).max()))
    p, t_plan = _timed(nj.plan, m, grid)
    a, t_first = _timed(p, m)
    a, t_warm = _timed(p, other)
    rows = {"plan (host, kernel, λ rule)": t_plan, "apply first (compile)": t_first,
            "apply warm (another capture)": t_warm}
    vols = {"plan: " + p.method: a}
    for method in ("lct", "fk", "bp"):
        r = nj.reconstruct(m, grid, method)
        r, t = _timed(nj.reconstruct, other, grid, method)
        rows[f"{method} warm"] = t
        vols[method] = r.albedo
    print(f"\n{name}: grid {grid.shape}, {m.scan.n_pairs} pairs; plan chose "
          f"{p.info['backprojection']} ({p.info['backprojection_reason']}), kernel "
          f"{p.info.get('kernel')} (predicted error {p.info.get('kernel_error')}), "
          f"{p.info.get('lambda_rule')}")
    for k, v in rows.items():
        print(f"  {k:32s} {v:8.3f} s")
    print(f"  ratio apply warm / lct warm      {t_warm / rows['lct warm']:8.2f}")
    print(f"  ratio apply warm / bp warm       {t_warm / rows['bp warm']:8.2f}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(vols), figsize=(3 * len(vols), 3.2))
    for ax, (k, v) in zip(axes, vols.items(), strict=True):
        ax.imshow(np.maximum(np.asarray(v), 0).max(axis=2).T, origin="lower", cmap="gray")
        ax.set_title(k, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"plan_{name}.png", dpi=80)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "figures")
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {cpu_count()} cores, jax {jax.__version__}, "
          f"{jax.devices()[0].platform}")
    m, grid = bare_points()
    run("bare_points_64", m, grid, args.out)
    for name, (m, grid, _) in captures(demo=False).items():
        run(name, m, grid, args.out)


if __name__ == "__main__":
    main()
