"""Beyond one device: sharded operators and solvers, memory planning, multi-host start-up.

* :mod:`~nlosjax.distributed.operators`: :func:`forward` / :func:`backproject` sharded over
  scan pairs, over x-slabs of the volume, or both, on a :class:`jax.sharding.Mesh`
  (``shard_map`` around the single-device operators, one ``psum``);
* :mod:`~nlosjax.distributed.fft` and :mod:`~nlosjax.distributed.gram`: slab-decomposed
  3-D FFTs (real and complex, one ``all_to_all`` per transform), the Gram operator and the
  FISTA/ADMM solvers on x-sharded volumes;
* :mod:`~nlosjax.distributed.baselines`: :func:`lct` and :func:`fk` with their padded
  ``2N × 2N × 2T`` grids sharded over a mesh axis (distributed FFTs, the per-column steps where
  the columns are); ``nlosjax.baselines.lct`` / ``fk`` dispatch there for a measurement
  sharded over pairs;
* :mod:`~nlosjax.distributed.memory`: per-device peak memory of a run, from XLA's compiled
  memory analysis, and a refusal with a suggested chunking or sharding when it does not fit
  (operators, Gram solves, LCT and f-k);
* :mod:`~nlosjax.distributed.multihost`: ``jax.distributed.initialize`` from the environment
  (SLURM or an explicit coordinator); see ``launch/README.md``.

Importing this package does not import JAX until a name is used.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "make_mesh": "operators", "shard_measurement": "operators", "data_pair_axis": "operators",
    "choose_strategy": "operators", "forward": "operators", "backproject": "operators",
    "backproject_data": "operators", "pair_operators": "operators",
    "rfftn": "fft", "irfftn": "fft", "fftn": "fft", "ifftn": "fft",
    "lct": "baselines", "fk": "baselines",
    "ShardedGram": "gram", "ShardedADMM": "gram", "shard_volume": "gram", "solve": "gram",
    "wiener": "gram",
    "MemoryPlan": "memory", "MemoryPlanError": "memory", "plan_backproject": "memory",
    "plan_forward": "memory", "plan_gram": "memory", "plan_lct": "memory", "plan_fk": "memory",
    "device_memory_limit": "memory",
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
