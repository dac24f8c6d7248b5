"""One process of the two-process localhost test (run by test_multihost.py).

argv: port process_id. Each process has 2 CPU devices; the global mesh has 4. The
data is built identically in both processes; each passes only its block of pairs.
"""

import os
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ["NLOSJAX_COORDINATOR"] = f"127.0.0.1:{sys.argv[1]}"
os.environ["NLOSJAX_NUM_PROCESSES"] = "2"
os.environ["NLOSJAX_PROCESS_ID"] = sys.argv[2]

from nlosjax.distributed import multihost  # noqa: E402

spec = multihost.initialize(initialization_timeout=60)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

import nlosjax as nj  # noqa: E402
from nlosjax import distributed as D  # noqa: E402

assert jax.process_count() == 2 and len(jax.devices()) == 4, (jax.process_count(),
                                                              jax.devices())
rng = np.random.default_rng(0)
pts = nj.Scan.grid((0, 0), 1.0, (4, 4))
scan = nj.Scan.confocal(pts)
time = nj.TimeAxis(0.5, 0.02, 48)
grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (6, 5, 4))
data = rng.random((scan.n_pairs, time.n_bins)).astype(np.float32)  # float32, as users run
mesh = D.make_mesh()
sl = multihost.local_pairs(scan.n_pairs)
garr = jax.make_array_from_process_local_data(NamedSharding(mesh, P("d", None)), data[sl],
                                              data.shape)
# (nj.Measurement checks its data's values, which a multi-host global array cannot give;
# the raw-data entry point takes the global array as it is)
vol = D.backproject_data(scan, time, garr, grid)  # mesh and pair axis read from the sharding
assert vol.sharding.mesh.size == 4
vol = np.asarray(multihost_utils.process_allgather(vol, tiled=True))
ref = np.asarray(nj.backproject_data(scan, time, jnp.asarray(data), grid))
err = float(np.max(np.abs(vol - ref)) / np.max(np.abs(ref)))
import json  # noqa: E402

print(json.dumps({"source": spec.source, "process": jax.process_index(),
                  "global_devices": len(jax.devices()), "local_devices":
                  len(jax.local_devices()), "error": err}), flush=True)
jax.distributed.shutdown()
