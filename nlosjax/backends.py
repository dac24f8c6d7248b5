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
  voxel-driven one, and those of an exhaustive (5-D) scan come from histograms of path
  differences (:func:`nlosjax.baselines.histpsf.histogram_psf_windows`): :func:`fast_psf_windows`.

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
           "fast_psf_windows", "psf_route",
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
    ``"auto"`` (default) :func:`fast_psf_windows` (the fast confocal one on a confocal
    lattice, the histogram one on an exhaustive scan of 4,096 pairs or more; elsewhere it
    returns ``None`` and the PSFs are voxel-driven), ``True`` one of those or an error naming
    the option, ``False`` ``None`` (the exact voxel-driven PSFs)."""
    if fast_bp not in FAST_BP:
        raise ValueError(f"kernel_options['fast_bp']: expected 'auto', True or False, got "
                         f"{fast_bp!r}")
    if fast_bp is False:
        return None
    return fast_psf_windows if fast_bp == "auto" else _required(fast_psf_windows)


def psf_route(scan: Scan, time: TimeAxis, fast_bp="auto", falloff: bool = False
              ) -> tuple[str, str]:
    """``(backend, why)``: which backend :func:`fast_psf_windows` runs for this scan under
    ``fast_bp`` — ``"fast-confocal"``, ``"histogram"`` or ``"voxel"`` (the exact PSFs) — and
    why, with the backend's measured error against the exact PSFs. ``falloff=True`` (the
    Gram ``AᵀA``): the exact PSFs, the only ones :func:`nlosjax.gram.psf_stack` computes."""
    from .baselines.fastbp import fast_backprojection_applies
    from .baselines.histpsf import MIN_PAIRS, histogram_psfs_apply

    if fast_bp is False:
        return "voxel", "fast_bp=False: the exact voxel-driven PSFs"
    if falloff:
        return "voxel", "falloff=True: the exact voxel-driven PSFs of AᵀA"
    probe = VolumeGrid([-1e3, -1e3, 1e3], [1e3, 1e3, 1e3 + 1.0], (1, 1, 1))  # far in front
    if fast_backprojection_applies(scan, probe):
        return "fast-confocal", ("a confocal lattice on a planar wall: the PSFs by the fast "
                                 "confocal backprojection (~1 % from the exact ones)")
    why = histogram_psfs_apply(scan)
    if why is None and (scan.n_pairs >= MIN_PAIRS or fast_bp is True):
        return "histogram", (f"an exhaustive scan of {scan.n_pairs} pairs: the PSFs from "
                             "histograms of path differences (0.7 % from the exact ones at "
                             "16²×16² pairs, 2–3 % at 8²×8²; the error falls as 1/√pairs)")
    if why is None:
        why = f"{scan.n_pairs} pairs, fewer than {MIN_PAIRS} (the exact PSFs are cheap)"
    return "voxel", f"the exact voxel-driven PSFs: no fast backend applies ({why})"


def fast_psf_windows(scan: Scan, time: TimeAxis, los, shape, voxel_size, datas, *,
                     required: bool = False, **options):
    """A sampled kernel's PSF windows (the ``windows`` of :func:`nlosjax.gram.psf_stack`) by
    the first backend that applies: the fast confocal backprojection
    (:func:`nlosjax.baselines.fastbp.psf_windows`: a confocal lattice on a planar wall, ~1 %
    from the exact PSFs), then the path-difference histograms of an exhaustive scan
    (:func:`nlosjax.baselines.histpsf.histogram_psf_windows`: 0.7 % at 16²×16² pairs, 2–3 %
    at 8²×8²; ``required`` lifts its 4,096-pair floor). ``None`` where neither applies (the
    exact voxel-driven PSFs), or with ``required=True`` an error naming ``fast_bp``."""
    from .baselines.fastbp import psf_windows as confocal
    from .baselines.histpsf import histogram_psf_windows

    # one decision, the one plan.info reports (psf_route applies the histograms' pair floor
    # for "auto" and lifts it for fast_bp=True)
    route, why = psf_route(scan, time, True if required else "auto")
    if route == "fast-confocal":
        return confocal(scan, time, los, shape, voxel_size, datas, required=required,
                        **options)
    if route == "histogram":
        return histogram_psf_windows(scan, time, los, shape, voxel_size, datas, min_pairs=0,
                                     required=required, **options)
    if required:
        raise ValueError(f"fast_bp=True: no fast PSF backend applies to this scan: {why}")
    return None


@functools.cache
def _required(fn):  # one object, so the kernel cache's key names one backend
    return functools.partial(fn, required=True)


#: the kernel options the plan reads itself (:func:`kernel_backend`); the rest go to the kernel
PLAN_KERNEL_OPTIONS = ("fast_bp", "lattice_proxy")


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
