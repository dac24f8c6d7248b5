"""nlosjax: differentiable JAX operators and solvers for non-line-of-sight imaging.

The public names are loaded lazily (PEP 562), so that the JAX-free edges of the package
(``nlosjax.device``) can be imported without importing JAX; so are the public submodules
(``nj.kernels``, ``nj.tuning``, ...), on first access, as SciPy's are.
"""

from __future__ import annotations

import importlib
import pkgutil

__version__ = "0.1.0"

_EXPORTS = {
    "TimeAxis": "nlosjax.geometry",
    "Scan": "nlosjax.geometry",
    "VolumeGrid": "nlosjax.geometry",
    "Measurement": "nlosjax.measurement",
    "forward": "nlosjax.operators",
    "backproject": "nlosjax.backends",
    "backproject_data": "nlosjax.backends",
    "reconstruct": "nlosjax.planning",
    "Reconstruction": "nlosjax.reconstruction",
    "plan": "nlosjax.planning",
    "Plan": "nlosjax.planning",
    "default_grid": "nlosjax.grids",
    "reachable_bins": "nlosjax.grids",
    "load": "nlosjax.io",
    "save": "nlosjax.io",
    "memory_budget": "nlosjax.budget",
    "MemoryPlanError": "nlosjax.memory",
}

__all__ = sorted(_EXPORTS)

_SUBMODULES = frozenset(m.name for m in pkgutil.iter_modules(__path__)
                        if not m.name.startswith("_"))


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:  # importing it binds it here too
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'nlosjax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS) | _SUBMODULES)
