"""Sharded LCT / f-k and the sharded full-operator solves vs one device (run by
test_dist_baselines.py as two processes side by side: ``grid`` and ``solve``).

Prints one JSON line: relative errors, output shardings, the collectives of the compiled
sharded programs, their per-device memory against the single-device program's, and the
memory planner's reports (``grid``); the full-operator solves (``solve``).
"""

import importlib
import json
import os
import re
import sys

assert "device_count" in os.environ.get("XLA_FLAGS", ""), "run with XLA_FLAGS set"

import jax  # noqa: E402

PART = sys.argv[1] if len(sys.argv) > 1 else "grid"
# "grid" compares float64 results, by name, next to the float32 default: x64 on there; the
# full-operator solves ("solve") run in float32, as users run them
jax.config.update("jax_enable_x64", PART == "grid")
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import nlosjax as nj  # noqa: E402
from nlosjax import distributed as D  # noqa: E402
from nlosjax import simulate as sim  # noqa: E402
from nlosjax.baselines import fk, lattice_grid, lct  # noqa: E402
from nlosjax.baselines._lattice import confocal_lattice  # noqa: E402
from nlosjax.distributed import memory as M  # noqa: E402

lct_setup = importlib.import_module("nlosjax.baselines.lct").lct_setup
fk_setup = importlib.import_module("nlosjax.baselines.fk").fk_setup

COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute", "reduce-scatter")


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def spec(x):
    return str(getattr(x.sharding, "spec", x.sharding))


def capture(nx, ny, n_bins=64):
    pts = nj.Scan.grid((0.0, 0.0), 0.5, (nx, ny))
    scan = nj.Scan.confocal(pts, grid_shape=(nx, ny))
    time = nj.TimeAxis(0.0, 0.012, n_bins)
    s = sim.point_targets(np.array([[0.03, -0.04, 0.25], [-0.1, 0.08, 0.3]]))
    data = sim.render_points(scan, time, s.points, s.normals, s.albedo, s.area, cosines=False)
    return nj.Measurement(scan, time, data)


def collectives(compiled):
    """``{collective: count}`` in the compiled (partitioned) HLO."""
    txt = compiled.as_text()
    found = {c: len(re.findall(rf"\b{c}(?:-start)?\(", txt)) for c in COLLECTIVES}
    return {c: k for c, k in found.items() if k}


def check_grid(out, mesh):
    meas = capture(16, 16)  # 16 x 16 confocal, 64 bins: padded grids 32 x 32 x 128
    ms = D.shard_measurement(meas, mesh)
    native = lattice_grid(meas.scan, meas.time)
    other = nj.VolumeGrid([-0.25, -0.25, 0.1], [0.25, 0.25, 0.4], (12, 12, 20))  # off-lattice

    # float32 (the default), through reconstruct: a sharded measurement dispatches by itself
    for method in ("lct", "fk"):
        r1 = nj.reconstruct(meas, native, method)
        r8 = nj.reconstruct(ms, native, method)
        out[f"{method}_f32"] = rel(r8.albedo, r1.albedo)
        out[f"{method}_spec"] = spec(r8.albedo)
        out[f"{method}_devices"] = r8.info[method].get("devices")
    # float64, every option that changes the per-column code, an off-lattice grid, and lattice
    # rows that do not divide the devices (12 x 10 on 8; the spectrum's y-rows padded)
    odd = capture(12, 10)
    out["lct_f64"] = rel(D.lct(odd, other, mesh=mesh, dtype=jnp.float64, interp="nearest",
                               radiometric="retroreflective", snr=0.8),
                         lct(odd, other, dtype=jnp.float64, interp="nearest",
                             radiometric="retroreflective", snr=0.8))
    out["fk_f64"] = rel(D.fk(odd, other, mesh=mesh, dtype=jnp.float64, interp="nearest"),
                        fk(odd, other, dtype=jnp.float64, interp="nearest"))
    # the compiled programs: partitioned (one all-to-all per 3-D transform, no all-gather) and
    # 1/n of the single-device memory per device; the planner's reports and refusals
    lat = confocal_lattice(meas.scan)
    for method, plan in (("lct", M.plan_lct), ("fk", M.plan_fk)):
        st = (lct_setup if method == "lct" else fk_setup)(meas.scan, meas.time, lat, None)
        out[f"{method}_hlo"] = collectives(M.compile_grid_method(method, st, mesh, "d"))
        one = plan(meas.scan, meas.time, limit="10GB")
        eight = plan(meas.scan, meas.time, mesh=mesh, limit="10GB")
        out[f"{method}_mem"] = [one.peak_bytes, eight.peak_bytes]
        out[f"{method}_plan_text"] = eight.report()
        refused = plan(meas.scan, meas.time, limit=one.peak_bytes // 2)
        out[f"{method}_refused"] = [refused.fits, refused.suggestion]
    big = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 1.0, (512, 512)), grid_shape=(512, 512))
    out["fk_512"] = M.padded_array_bytes("fk", big, nj.TimeAxis(0.0, 0.01, 512))


def check_solve(out, mesh):
    # the full-operator solves on a pair-sharded measurement: same iterates as one device
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 1.0, (4, 4)))
    time = nj.TimeAxis(0.5, 0.02, 48)
    grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (8, 6, 5))
    rng = np.random.default_rng(0)
    data = nj.forward(scan, time, grid, jnp.asarray(rng.random(grid.shape)))
    data = data + 0.01 * jnp.asarray(rng.random((scan.n_pairs, time.n_bins)))
    m1 = nj.Measurement(scan, time, data)
    m8 = D.shard_measurement(m1, mesh)
    for method, opts in (("full-cg", {"max_steps": 15}), ("full-fista", {"max_steps": 15})):
        a = nj.reconstruct(m1, grid, method, crop_time=False, **opts)
        b = nj.reconstruct(m8, grid, method, crop_time=False, **opts)
        out[method] = rel(b.albedo, a.albedo)
        out[method + "_iters"] = [b.info["iterations"], a.info["iterations"]]
    from nlosjax import deconv

    # the solve runs the pair-sharded operators (their psum inside the shard_map bodies)
    low = deconv._full_run.lower(scan, time, grid, m8.data, None, 1e-4, interp="linear",
                                 max_steps=15, pair_chunk=None, solver="lsmr",
                                 operators=D.pair_operators(mesh, "d")).as_text()
    out["full_cg_lowered"] = [k for k in ("all_reduce", "manual_computation") if k in low]


out = {"n_devices": len(jax.devices())}
(check_grid if PART == "grid" else check_solve)(out, D.make_mesh(8))
print(json.dumps(out))
