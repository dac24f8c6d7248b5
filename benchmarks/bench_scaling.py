"""Strong and weak scaling of the sharded 5D backprojection and Gram solve over host devices.

Each device count runs in its own interpreter with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (N = 1, 2, 4, 8). Host "devices" are
XLA:CPU partitions of one machine: they share its physical cores (the machine is printed;
the development box has 2), so speed-up past the core count measures partitioning overhead,
not extra compute. On a GPU box run with --platform gpu to use real devices.

* 5D backprojection: exhaustive scan, pairs sharded (whole lasers per device), one psum.
  strong: 8×8 lasers × 8×8 sensors into 32³; weak: 8·N lasers.
* Gram solve: ADMM (40 iterations, no early stop) on an x-sharded 32×32×32 volume with a
  63×63×33 kernel (distributed FFT); weak: n_x = 16·N.
* LCT and f-k (strong): a 64×64 confocal scan × 256 bins (padded grids 128×128×512; quick:
  32×32 × 128), the whole call (``nlosjax.baselines.lct`` / ``fk`` on one device,
  ``nlosjax.distributed.lct`` / ``fk`` with the padded grids sharded over N devices), and the
  per-device peak memory of its compiled core (XLA memory analysis,
  ``nlosjax.distributed.memory.plan_lct`` / ``plan_fk``).

Run:  python benchmarks/bench_scaling.py [--devices 1,2,4,8] [--repeat 3] [--quick]
                                         [--parts bp,gram,lct]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time


def machine() -> str:
    # the parent never imports jax (the children set XLA_FLAGS before importing it)
    from nlosjax._platform import describe

    return f"{describe(jax_device=False)} | {platform.system()} {platform.release()}"


def _grid_methods(n, mesh, best, quick, res):
    import jax.numpy as jnp
    import numpy as np

    import nlosjax as nj
    from nlosjax import distributed as D
    from nlosjax.baselines import fk, lct
    from nlosjax.distributed import memory as M

    side, nb = (32, 128) if quick else (64, 256)
    pts = nj.Scan.grid((0.0, 0.0), 1.0, (side, side))
    scan = nj.Scan.confocal(pts, grid_shape=(side, side))
    time_ax = nj.TimeAxis(0.0, 0.01, nb)
    data = jnp.asarray(np.random.default_rng(0).random((scan.n_pairs, nb)), jnp.float32)
    meas = nj.Measurement(scan, time_ax, data)
    for name, single, sharded, plan in (("lct", lct, D.lct, M.plan_lct),
                                        ("fk", fk, D.fk, M.plan_fk)):
        if n == 1:
            t = best(lambda m, f=single: f(m), meas)
            p = plan(scan, time_ax, limit="1TB")
        else:  # data sharded over pairs = lattice rows, as a sharded capture arrives
            t = best(lambda m, f=sharded: f(m, mesh=mesh), D.shard_measurement(meas, mesh))
            p = plan(scan, time_ax, mesh=mesh, limit="1TB")
        res[f"{name}_s"] = t
        res[f"{name}_mib"] = p.peak_bytes / 2**20
        res[f"{name}_shape"] = list(M.padded_array_bytes(name, scan, time_ax)["padded_shape"])


def _child(n: int, repeat: int, quick: bool, parts=("bp", "gram", "lct")) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import nlosjax as nj
    from nlosjax import distributed as D
    from nlosjax.distributed.fft import fft_shape_for
    from nlosjax.gram import GramOperator
    from nlosjax.solvers import ADMM, LeastSquares

    assert len(jax.devices()) >= n
    mesh = D.make_mesh(n)
    rng = np.random.default_rng(0)
    res = {"n": n, "device": str(jax.devices()[0].device_kind)}

    def best(fn, *a):
        jax.block_until_ready(fn(*a))  # compile
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*a))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    if "lct" in parts:
        _grid_methods(n, mesh, best, quick, res)
    side = 4 if quick else 8
    nb = 128 if quick else 256
    vox = (16, 16, 16) if quick else (32, 32, 32)
    sensors = nj.Scan.grid((0, 0), 1.0, (side, side))
    time_ax = nj.TimeAxis(0.5, 0.01, nb)
    grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], vox)
    for mode, n_las in (("strong", side * side), ("weak", side * n * side)):
        if "bp" not in parts:
            break
        lx = int(np.sqrt(n_las)) if mode == "strong" else side
        ly = n_las // lx
        lasers = nj.Scan.grid((0, 0), 1.0, (lx, ly))
        scan = nj.Scan.exhaustive(lasers, sensors)
        data = jnp.asarray(rng.random((scan.n_pairs, nb)), jnp.float32)
        if n == 1:
            t = best(lambda d, s=scan: nj.backproject_data(s, time_ax, d, grid), data)
        else:
            t = best(lambda d, s=scan: D.backproject_data(s, time_ax, d, grid, mesh=mesh,
                                                          strategy="pairs"), data)
        res[f"bp_{mode}_s"] = t
        res[f"bp_{mode}_pairs"] = scan.n_pairs
    steps = 10 if quick else 40
    for mode, nx in (("strong", vox[0]), ("weak", vox[0] // 2 * n)):
        if "gram" not in parts:
            break
        vs = (nx, vox[1], vox[2])
        ks = (2 * vox[0] - 1, 2 * vox[1] - 1, vox[2] + 1)
        need = tuple(a + b - 1 for a, b in zip(vs, ks, strict=True))
        ker = jnp.asarray(rng.random(ks), jnp.float32)
        G = GramOperator(ker, vs, fft_shape=fft_shape_for(need, n))
        b = G(jnp.asarray(rng.random(vs), jnp.float32))
        solver = ADMM(max_steps=steps, rtol=0.0)
        if n == 1:
            from nlosjax.solvers import solve
            run = jax.jit(lambda g, b, so=solver: solve(so, LeastSquares(g, b)).value)
            t = best(run, G, b)
        else:
            SG = D.ShardedGram(G, mesh)
            t = best(lambda b, so=solver, g=SG: D.solve(so, LeastSquares(g, b)).value, b)
        res[f"gram_{mode}_s"] = t
        res[f"gram_{mode}_shape"] = list(vs)
    return res


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--devices", default="1,2,4,8")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="smaller problems")
    p.add_argument("--platform", default="cpu", help="cpu (host devices) or gpu")
    p.add_argument("--parts", default="bp,gram,lct",
                   help="comma-separated: bp (5D backprojection), gram, lct (LCT and f-k)")
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child is not None:
        print(json.dumps(_child(a.child, a.repeat, a.quick, tuple(a.parts.split(",")))))
        return 0
    print(f"machine: {machine()}")
    print("host devices share these cores: past the physical core count, speed-up measures "
          "partitioning overhead, not added compute")
    rows = []
    for n in [int(x) for x in a.devices.split(",")]:
        env = dict(os.environ, JAX_PLATFORMS=a.platform)
        if a.platform == "cpu":
            env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n}"
        cmd = [sys.executable, __file__, "--child", str(n), "--repeat", str(a.repeat),
               "--parts", a.parts]
        out = subprocess.run(cmd + (["--quick"] if a.quick else []), env=env,
                             capture_output=True, text=True)
        if out.returncode:
            print(f"N={n}: failed\n{out.stderr[-2000:]}")
            continue
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    if not rows:
        return 1
    base = rows[0]
    print(f"device kind: {base['device']}")
    if "bp_strong_s" in base and "gram_strong_s" in base:
        print(f"{'N':>3} | {'5D BP strong s':>14} {'speed-up':>8} | {'5D BP weak s':>12} "
              f"{'eff.':>5} | {'Gram strong s':>13} {'speed-up':>8} | {'Gram weak s':>11} "
              f"{'eff.':>5}")
        for r in rows:
            print(f"{r['n']:>3} | {r['bp_strong_s']:14.4f} "
                  f"{base['bp_strong_s'] / r['bp_strong_s']:8.2f}"
                  f" | {r['bp_weak_s']:12.4f} {base['bp_weak_s'] / r['bp_weak_s']:5.2f} | "
                  f"{r['gram_strong_s']:13.4f} "
                  f"{base['gram_strong_s'] / r['gram_strong_s']:8.2f} | "
                  f"{r['gram_weak_s']:11.4f} {base['gram_weak_s'] / r['gram_weak_s']:5.2f}")
        print(f"strong: fixed 5D {base['bp_strong_pairs']} pairs, Gram "
              f"{base['gram_strong_shape']}; weak: per-device share fixed (efficiency = t1/tN, 1 "
              "is ideal)")
    if "lct_s" in base:
        print(f"{'N':>3} | {'LCT s':>8} {'speed-up':>8} {'MiB/device':>10} | {'f-k s':>8} "
              f"{'speed-up':>8} {'MiB/device':>10}")
        for r in rows:
            print(f"{r['n']:>3} | {r['lct_s']:8.4f} {base['lct_s'] / r['lct_s']:8.2f} "
                  f"{r['lct_mib']:10.2f} | {r['fk_s']:8.4f} {base['fk_s'] / r['fk_s']:8.2f} "
                  f"{r['fk_mib']:10.2f}")
        print(f"LCT / f-k strong: padded grids {base['lct_shape']} / {base['fk_shape']} "
              "(float32); MiB/device: peak of the compiled core (XLA memory analysis)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
