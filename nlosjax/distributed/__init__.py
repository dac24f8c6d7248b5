"""Beyond one device: sharded operators and solvers, memory planning, multi-host start-up.

* :mod:`~nlosjax.distributed.operators`: :func:`forward` / :func:`backproject` sharded over
  scan pairs, over x-slabs of the volume, or both, on a :class:`jax.sharding.Mesh`
  (``shard_map`` around the single-device operators, one ``psum``);
* :mod:`~nlosjax.distributed.fft` and :mod:`~nlosjax.distributed.gram`: a slab-decomposed
  3-D real FFT (``all_to_all`` transposes), the Gram operator and the FISTA/ADMM solvers on
  x-sharded volumes;
* :mod:`~nlosjax.distributed.memory`: per-device peak memory of a run, from XLA's compiled
  memory analysis, and a refusal with a suggested chunking or sharding when it does not fit;
* :mod:`~nlosjax.distributed.multihost`: ``jax.distributed.initialize`` from the environment
  (SLURM or an explicit coordinator); see ``launch/README.md``.

Importing this package does not import JAX until a name is used.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "make_mesh": "operators", "shard_measurement": "operators", "data_pair_axis": "operators",
    "choose_strategy": "operators", "forward": "operators", "backproject": "operators",
    "backproject_data": "operators",
    "rfftn": "fft", "irfftn": "fft",
    "ShardedGram": "gram", "ShardedADMM": "gram", "shard_volume": "gram", "solve": "gram",
    "wiener": "gram",
    "MemoryPlan": "memory", "MemoryPlanError": "memory", "plan_backproject": "memory",
    "plan_forward": "memory", "plan_gram": "memory", "device_memory_limit": "memory",
    "initialize": "multihost", "cluster_from_env": "multihost",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        mod = importlib.import_module(f"{__name__}.{_EXPORTS[name]}")
        value = getattr(mod, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
