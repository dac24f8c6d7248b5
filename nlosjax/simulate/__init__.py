"""Simulated NLOS captures with known ground truth.

* :mod:`~nlosjax.simulate.scenes`: meshes (trimesh) placed in the hidden space, procedural
  scenes (the paper's S, block letters, planes at depths, spheres, point targets, a resolution
  chart), area-weighted surface samples, ground-truth albedo volumes and depth maps;
* :mod:`~nlosjax.simulate.render`: three-bounce transients of points and meshes
  (:func:`render_points`, :func:`render_mesh`), with optional self-occlusion;
* :mod:`~nlosjax.simulate.noise`: a SPAD model (photon budget, background, jitter, Poisson,
  pile-up and its Coates correction), seeded;
* :mod:`~nlosjax.simulate.demo`: the ``nlosjax demo`` pipeline.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "noise": None,
    "SpadNoise": "noise",
    "render_mesh": "render",
    "render_points": "render",
    "render_samples": "render",
    "simulate_measurement": "render",
    "visibility_mask": "render",
    "Scene": "scenes",
    "SurfaceSamples": "scenes",
    "depth_map": "scenes",
    "depth_steps": "scenes",
    "disk": "scenes",
    "grid_axes": "scenes",
    "letter_s": "scenes",
    "load_mesh": "scenes",
    "place_mesh": "scenes",
    "plane": "scenes",
    "point_targets": "scenes",
    "resolution_chart": "scenes",
    "rotation_matrix": "scenes",
    "sample_surface": "scenes",
    "sphere": "scenes",
    "text_mesh": "scenes",
    "voxelize": "scenes",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    # lazy (PEP 562): `nlosjax demo --help` and the CLI plugin scan need neither JAX nor trimesh
    if name in _EXPORTS:
        mod = _EXPORTS[name]
        if mod is None:
            value = importlib.import_module(f"{__name__}.{name}")
        else:
            value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
