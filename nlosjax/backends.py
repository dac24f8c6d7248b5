"""Which implementation runs each stage, chosen above the core from the capture itself.

The core (:mod:`nlosjax.operators`, :mod:`nlosjax.gram`, the kernels, the methods) computes
on one device with the exact voxel-driven operators and never reaches for a backend. The
choices that depend on where the data live or on the scan's structure are made here (and by
:func:`nlosjax.plan`, which records them in ``info``):

* data sharded over pairs (:func:`nlosjax.distributed.shard_measurement`) run on the
  pair-sharded operators (:func:`nlosjax.distributed.pair_operators`): the same arithmetic,
  one ``psum`` per backprojection;
* the PSFs of a sampled kernel on a confocal lattice are backprojected by the O(n³ log n)
  confocal backprojection (:func:`nlosjax.baselines.fastbp.psf_windows`) instead of the
  voxel-driven one.

``nj.backproject`` and ``nj.backproject_data`` are this module's: as the core's, and sharded
when the data are.
"""

from __future__ import annotations

import dataclasses
import functools

from .deconv import FAST_BP
from .geometry import Scan, TimeAxis, VolumeGrid
from .measurement import Measurement
from .operators import SINGLE_DEVICE, Operators

__all__ = ["operators_for", "backproject", "backproject_data", "psf_windows_for",
           "kernel_backend", "run_operators", "FAST_BP"]


def operators_for(data) -> Operators:
    """The operators for ``data``: pair-sharded on the mesh the data are sharded over pairs on,
    else :data:`nlosjax.operators.SINGLE_DEVICE` (a tracer, an array on one device, or one
    sharded some other way)."""
    from .distributed.operators import data_pair_axis, pair_operators

    found = data_pair_axis(data)
    return SINGLE_DEVICE if found is None else pair_operators(*found)


def backproject_data(scan: Scan, time: TimeAxis, data, grid: VolumeGrid, **options):
    """``Aᵀ·data`` (:func:`nlosjax.operators.backproject_data`, same options), on the operators
    :func:`operators_for` chooses for ``data``."""
    return operators_for(data).backproject_data(scan, time, data, grid, **options)


def backproject(measurement: Measurement, grid: VolumeGrid, **options):
    """Backprojection ``Aᵀ·i``: the exact transpose of :func:`nlosjax.forward` with the same
    options (:func:`nlosjax.operators.backproject`), sharded over pairs when the data are.

    With ``falloff=False`` this is the paper's alternative backprojection ``(A > 0)ᵀ i``.

    Returns
    -------
    (n_x, n_y, n_z) array
    """
    # Operators.backproject checks the measurement (a non-Measurement has no sharded data)
    return operators_for(getattr(measurement, "data", None)).backproject(measurement, grid,
                                                                         **options)


def psf_windows_for(fast_bp="auto"):
    """The backprojection of a sampled kernel's PSF windows for the kernel option ``fast_bp``:
    ``"auto"`` (default) the fast confocal one where it applies (it returns ``None`` on other
    scans, and the PSFs are then voxel-driven), ``True`` the fast one or an error naming the
    option, ``False`` ``None`` (the exact voxel-driven PSFs)."""
    if fast_bp not in FAST_BP:
        raise ValueError(f"kernel_options['fast_bp']: expected 'auto', True or False, got "
                         f"{fast_bp!r}")
    if fast_bp is False:
        return None
    from .baselines.fastbp import psf_windows

    return psf_windows if fast_bp == "auto" else _required(psf_windows)


@functools.cache
def _required(fn):  # one object, so the kernel cache's key names one backend
    return functools.partial(fn, required=True)


def kernel_backend(kernel_options) -> tuple[dict, object]:
    """``(kernel options without the plan's own, the PSF windows they ask for)``: the plan
    reads ``fast_bp`` (the PSFs' backend) and ``lattice_proxy`` (the calibration scan,
    :func:`nlosjax.plan`) itself; the rest go to the kernel."""
    kopts = dict(kernel_options or {})
    windows = psf_windows_for(kopts.pop("fast_bp", "auto"))
    lattice_proxy = kopts.pop("lattice_proxy", True)
    if not isinstance(lattice_proxy, bool):
        raise ValueError(f"kernel_options['lattice_proxy']: expected True or False, got "
                         f"{lattice_proxy!r}")
    return kopts, windows


def run_operators(data, kernel_options=None) -> tuple[Operators, dict]:
    """``(operators, kernel options)`` for a stage-by-stage run on ``data``: pair-sharded when
    the data are (:func:`operators_for`), with the PSF windows the kernel options ask for."""
    kopts, windows = kernel_backend(kernel_options)
    return dataclasses.replace(operators_for(data), psf_windows=windows), kopts
