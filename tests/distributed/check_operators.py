"""Sharded vs single-device forward model and backprojection (run by test_sharded.py).

Prints one JSON line: relative errors, output shardings and the collectives found in the
compiled HLO of each sharded program.
"""

import json
import os
import re

assert "device_count" in os.environ.get("XLA_FLAGS", ""), "run with XLA_FLAGS set"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import nlosjax as nj  # noqa: E402
from nlosjax import distributed as D  # noqa: E402
from nlosjax.distributed import operators as DO  # noqa: E402

COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute", "reduce-scatter")


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def collectives(lowered):
    """The collective ops in the compiled (partitioned) HLO, e.g. ``all-reduce(``."""
    txt = lowered.compile().as_text()
    return sorted(c for c in COLLECTIVES if re.search(rf"\b{c}(-start)?\(", txt))


out = {"n_devices": len(jax.devices())}
rng = np.random.default_rng(0)
pts = nj.Scan.grid((0, 0), 1.0, (4, 4))
time = nj.TimeAxis(0.5, 0.02, 48)
grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (8, 6, 5))  # n_x divides by 4
mesh = D.make_mesh(4)
scans = {"confocal": nj.Scan.confocal(pts),  # 16 pairs: divide by 4
         "exhaustive": nj.Scan.exhaustive(pts[:6], pts)}  # 6 lasers: padded to 8
for kind, scan in scans.items():
    data = jnp.asarray(rng.random((scan.n_pairs, time.n_bins)))
    alb = jnp.asarray(rng.random(grid.shape))
    ref_bp = nj.backproject_data(scan, time, data, grid)
    ref_fw = nj.forward(scan, time, grid, alb)
    for s in ("pairs", "voxels"):
        bp = D.backproject_data(scan, time, data, grid, mesh=mesh, strategy=s)
        fw = D.forward(scan, time, grid, alb, mesh=mesh, strategy=s)
        out[f"bp_{kind}_{s}"] = rel(bp, ref_bp)
        out[f"fw_{kind}_{s}"] = rel(fw, ref_fw)
        out[f"bp_{kind}_{s}_spec"] = str(bp.sharding.spec)

# 2-D mesh: pairs over one axis, voxels over the other, non-dividing x (7 rows)
grid7 = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (7, 6, 5))
scan = scans["confocal"]
data = jnp.asarray(rng.random((scan.n_pairs, time.n_bins)))
mesh2 = D.make_mesh(8, ("pairs", "voxels"), (4, 2))
out["bp_2d"] = rel(D.backproject_data(scan, time, data, grid7, mesh=mesh2),
                   nj.backproject_data(scan, time, data, grid7))
alb7 = jnp.asarray(rng.random(grid7.shape))
out["fw_2d"] = rel(D.forward(scan, time, grid7, alb7, mesh=mesh2),
                   nj.forward(scan, time, grid7, alb7))

# a sharded Measurement runs sharded with no further argument, through reconstruct too
meas = D.shard_measurement(nj.Measurement(scan, time, data), mesh)
out["meas_spec"] = str(meas.data.sharding.spec)
out["meas_axis"] = D.data_pair_axis(meas.data)[1]
bp = D.backproject(meas, grid)
out["bp_meas"] = rel(bp, nj.backproject_data(scan, time, data, grid))

# the compiled programs are partitioned: one all-reduce for the pair split, none needed for
# the voxel split (each device fills its slab) — and the output stays sharded over x
opts = (True, "linear", False, 1, None)
out["hlo_bp_pairs"] = collectives(DO._bp_sharded.lower(scan, time, meas.data, grid, mesh, "d",
                                                       None, opts))
out["hlo_bp_voxels"] = collectives(DO._bp_sharded.lower(scan, time, data, grid, mesh, None,
                                                        "d", opts))
alb = jnp.asarray(rng.random(grid.shape))
out["hlo_fw_voxels"] = collectives(DO._fwd_sharded.lower(scan, time, grid, alb, mesh, None, "d",
                                                         (True, "linear", False, 8, None)))
out["choose_big_data"] = list(D.choose_strategy(scans["exhaustive"], time, grid, mesh))
out["choose_big_volume"] = list(D.choose_strategy(
    scan, time, nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (32, 32, 32)), mesh))
# memory planning with 8 devices: a one-device run that does not fit is refused with a
# sharding that does, and the sharded plan holds only its block of the data
from nlosjax.distributed import memory as M  # noqa: E402

big = nj.Scan.exhaustive(nj.Scan.grid((0, 0), 1.0, (4, 4)), nj.Scan.grid((0, 0), 1.0, (8, 8)))
tb = nj.TimeAxis(0.5, 0.01, 256)
one = M.plan_backproject(big, tb, grid, limit="10GB")
lim = int(one.peak_bytes * 0.6)
refused = M.plan_backproject(big, tb, grid, limit=lim)
out["plan_refused"] = [refused.fits, refused.suggestion]
sharded = M.plan_backproject(big, tb, grid, mesh=D.make_mesh(8), strategy="pairs", limit=lim)
out["plan_sharded"] = [sharded.fits, sharded.arguments_bytes, one.arguments_bytes]

# nj.plan's pure apply with inputs sharded over pairs: the data, and the data and the points
pm = nj.Measurement(scan, time, data)
p_bp = nj.plan(pm, grid, "bp", backprojection="voxel")
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

sp = jax.device_put(scan.sensor_points, NamedSharding(mesh, P("d", None)))
pm2 = nj.Measurement(nj.Scan.confocal(sp), time, meas.data)
ref = p_bp(pm)
out["plan_data_sharded"] = rel(p_bp(meas), ref)
out["plan_data_points_sharded"] = rel(p_bp(pm2), ref)
out["plan_jit_sharded"] = rel(jax.jit(p_bp)(pm2), ref)
print(json.dumps(out))
