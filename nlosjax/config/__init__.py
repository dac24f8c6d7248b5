"""YAML run configs, batch runs and speed-against-error reports.

* :mod:`~nlosjax.config.schema`: the typed, frozen config (:class:`RunConfig`), loading with
  errors that name the key (:func:`load_config`), sweeps expanded into runs (:func:`expand`);
* :mod:`~nlosjax.config.template`: the commented template that ``nlosjax config new`` writes;
* :mod:`~nlosjax.config.batch`: ``nlosjax run`` (:func:`run_batch`): per-run albedo, MIP images,
  metrics, timings and provenance, atomic and restartable;
* :mod:`~nlosjax.config.cluster`: ``nlosjax run --cluster`` (:func:`run_batch_cluster`): the same
  batch with its runs as tasks on Dask distributed workers (optional ``nlosjax[cluster]``);
* :mod:`~nlosjax.config.report`: the table and the plot of speed against error with the Pareto
  front (:func:`write_report`).

The names are loaded lazily, so the command line can register its sub-commands without JAX.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ConfigError": "schema",
    "RunConfig": "schema",
    "Run": "schema",
    "LoadedConfig": "schema",
    "load_config": "schema",
    "loads_config": "schema",
    "expand": "schema",
    "write_template": "template",
    "run_batch": "batch",
    "BatchResult": "batch",
    "run_batch_cluster": "cluster",
    "write_report": "report",
    "collect": "report",
    "pareto_front": "report",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
