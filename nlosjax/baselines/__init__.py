"""The baselines the paper compares against, and a fast confocal backprojection.

* :func:`lct` — the light-cone transform (O'Toole et al., Nature 2018), ``method="lct"``;
* :func:`fk` — f-k migration with Stolt interpolation (Lindell et al., SIGGRAPH 2019),
  ``method="fk"``;
* :func:`phasor` — phasor-field virtual waves with fast Rayleigh–Sommerfeld diffraction
  (Liu et al., Nature 2019; Nat. Commun. 2020), ``method="phasor"``, for confocal, 5D and
  single-laser scans (any scan by backprojecting the filtered transients);
* :func:`nmo_to_confocal` — normal moveout of non-confocal (5D, single-laser) transients to
  approximately confocal ones, so LCT and f-k run on those scans (``nmo=True``);
* :func:`fast_confocal_backproject` — the backprojection of a confocal planar grid scan as a
  convolution in ``(x, y, (ct/2)²)``, with :func:`fast_backprojection_applies` to decide when it
  can replace the voxel-driven :func:`nlosjax.backproject`;
* :func:`lattice_grid` — the voxel grid whose lateral voxels are the scan points (the native
  lattice of LCT and f-k);
* :mod:`nlosjax.baselines.histpsf` — the PSFs of an exhaustive (5-D) scan from histograms of
  path differences, for the sampled kernel (seconds instead of minutes).

Importing this package registers the ``"lct"``, ``"fk"`` and ``"phasor"`` methods of
:func:`nlosjax.reconstruct`.
"""

from __future__ import annotations

from ._lattice import ConfocalLattice, confocal_lattice, lattice_grid
from .fastbp import (
    FastBackprojector,
    clear_plan_cache,
    fast_backprojection_applies,
    fast_backprojector,
    fast_confocal_backproject,
)
from .fk import fk
from .lct import lct
from .nmo import nmo_to_confocal
from .phasor import phasor

__all__ = [
    "ConfocalLattice",
    "FastBackprojector",
    "clear_plan_cache",
    "confocal_lattice",
    "fast_backprojection_applies",
    "fast_backprojector",
    "fast_confocal_backproject",
    "fk",
    "lattice_grid",
    "lct",
    "nmo_to_confocal",
    "phasor",
]
