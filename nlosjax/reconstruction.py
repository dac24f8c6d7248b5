"""The registry of reconstruction methods and the steps every run shares.

Methods register themselves with :func:`register_method`; each takes the (time-cropped)
measurement, the grid and keyword options and returns ``(albedo, info)``. The steps around
them (the wall return, the reachable bins, the time binning, the derived grid) are here;
the runs that choose backends sit above the core: :func:`nlosjax.reconstruct` and
:func:`nlosjax.plan` (:mod:`nlosjax.planning`) and the stage-by-stage run
(:func:`nlosjax.staged.run_method`).
"""

from __future__ import annotations

import dataclasses
import time as _time
from collections.abc import Callable
from typing import Any, Literal

import jax
import numpy as np

from .filters import FILTERS, apply_filter, check_sigma
from .geometry import Scan, VolumeGrid
from .grids import (
    bin_data,
    binned_axis,
    choose_time_binning,
    default_grid,
    find_wall_return,
)
from .lattice import find_lattice, nearest_lattice, proxy_nodes
from .measurement import Measurement
from .operators import SINGLE_DEVICE
from .options import MethodOptions
from .typed import PositiveInt

__all__ = ["Reconstruction", "register_method", "METHODS", "OPTIONS", "method_names",
           "options_class", "options_of", "BPOptions", "FBPOptions",
           "check_method", "method_options", "default_method"]

METHODS: dict[str, Callable[..., tuple[Any, dict]]] = {}
OPTIONS: dict[str, type[MethodOptions]] = {}

# modules that register further methods when imported; one not written yet is skipped
METHOD_MODULES: tuple[str, ...] = ("nlosjax.deconv", "nlosjax.regularized", "nlosjax.baselines")


def _load_methods():
    import importlib

    for name in METHOD_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise


def method_names() -> list[str]:
    """The registered methods, sorted (the solver modules imported first)."""
    _load_methods()
    return sorted(METHODS)


def check_method(method) -> str:
    """``method`` if it is registered, else a ``ValueError`` naming the valid choices."""
    names = method_names()
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(names)}; got {method!r}")
    return method


def options_class(method) -> type[MethodOptions]:
    """The typed options class of ``method`` (:mod:`nlosjax.options`)."""
    return OPTIONS[check_method(method)]


def method_options(method) -> set[str]:
    """The option names method ``method`` takes (``reconstruct``'s own keywords excluded)."""
    return set(options_class(method).names())


def options_of(method, options=None) -> MethodOptions:
    """The complete, checked options of a call of ``method`` (defaults filled in); raises
    ``ValueError`` naming an option ``method`` does not take, or one of the wrong type."""
    return options_class(method).of(options)


def check_options(method, options) -> None:
    """Raise ``ValueError`` naming the options ``method`` does not take (and those it does), or
    one whose value has the wrong type."""
    options_of(method, options)


def default_method(measurement: Measurement) -> tuple[str, str]:
    """``(method, why)``: what ``method=None`` runs on this capture (``reconstruct``,
    ``nlosjax.plan``, :mod:`nlosjax.planning`)."""
    del measurement  # every scan: the paper's method is the cheapest accurate least squares
    return "gram-wiener", ("least squares by one backprojection and a Wiener deconvolution "
                           "with the Gram kernel (paper §4): sharper than bp and fbp on the "
                           "real captures, at about the cost of one backprojection, for any "
                           "scan")


def register_method(name: str, options: type[MethodOptions]):
    """Decorator registering ``fn(measurement, grid, opts, *, timer[, operators]) -> (albedo,
    info)`` with its typed options class (``opts`` is an instance; ``info["options"]`` is the
    instance the method ran with, resolved values replaced)."""
    if not (isinstance(options, type) and issubclass(options, MethodOptions)):
        raise TypeError(f"options: expected a MethodOptions subclass, got {options!r}")

    def deco(fn):
        options.method = name
        METHODS[name] = fn
        OPTIONS[name] = options
        return fn

    return deco


@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """Result of :func:`reconstruct`.

    Attributes
    ----------
    albedo : (n_x, n_y, n_z) array
    grid : VolumeGrid
    info : dict
        ``method``, ``options`` (every option used, defaults included), ``time_*_s`` timings
        (seconds, wall clock, after ``block_until_ready``), ``time_bins`` (the bins kept), and
        method-specific entries (iterations, residuals, convergence).
    """

    albedo: Any
    grid: VolumeGrid
    info: dict


class _Timer:
    def __init__(self):
        self.times: dict[str, float] = {}

    def __call__(self, name, fn, *args, **kw):
        t0 = _time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kw))
        self.times[f"time_{name}_s"] = self.times.get(f"time_{name}_s", 0.0) + (
            _time.perf_counter() - t0
        )
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class BPOptions(MethodOptions):
    """Options of ``bp``: those of :func:`nlosjax.backproject`.

    ``falloff``: the falloff weight in the backprojection (``False``, the default: the
    paper's alternative ``(A>0)ᵀi``); ``interp``: the time kernel; ``cosines``: Lambertian
    wall cosines; ``pair_chunk``: pairs per loop step (memory).
    """

    falloff: bool = False
    interp: Literal["nearest", "linear"] = "linear"
    cosines: bool = False
    pair_chunk: PositiveInt | None = None

    def operator_options(self) -> dict:
        """The options of :func:`nlosjax.backproject` among these."""
        return dict(falloff=self.falloff, interp=self.interp, cosines=self.cosines,
                    pair_chunk=self.pair_chunk)


@register_method("bp", BPOptions)
def _bp(meas, grid, opts: BPOptions, *, timer, operators=SINGLE_DEVICE):
    """Backprojection ``Aᵀi`` (``falloff=False``: the alternative ``(A>0)ᵀi``, the default)."""
    vol = timer("backprojection", operators.backproject, meas, grid, **opts.operator_options())
    return vol, {"options": opts}


def filter_options(filter, sigma, grid: VolumeGrid) -> tuple[dict, float | None]:
    """``(options for apply_filter, sigma used)`` of fbp's ``filter``; the ``log`` filter's
    scale defaults to two voxels (m). Raises naming ``filter`` when it is unknown, and
    ``sigma`` when it is given to a filter that has no scale or is not positive."""
    if filter not in FILTERS:
        raise ValueError(f"filter: expected one of {sorted(FILTERS)}, got {filter!r}")
    if sigma is not None and filter != "log":
        raise ValueError(f"sigma: only filter='log' takes a scale; filter={filter!r} has none "
                         f"(got sigma={sigma})")
    if sigma is not None:  # before the backprojection, not after it in the filter
        check_sigma(sigma)
    if filter == "log" and sigma is None:
        sigma = 2.0 * float(np.min(np.asarray(grid.voxel_size)))
    return ({} if sigma is None else {"sigma": sigma}), sigma


@dataclasses.dataclass(frozen=True, eq=False)
class FBPOptions(BPOptions):
    """Options of ``fbp``: those of ``bp``, the ``filter`` (``laplacian``, ``depth``, ``log``)
    and its scale ``sigma`` (m; ``log``'s default two voxels)."""

    filter: str = "laplacian"
    sigma: float | None = None


@register_method("fbp", FBPOptions)
def _fbp(meas, grid, opts: FBPOptions, *, timer, operators=SINGLE_DEVICE):
    """Filtered backprojection: a named filter (``laplacian``, ``depth``, ``log``) after BP."""
    fopts, sigma = filter_options(opts.filter, opts.sigma, grid)
    vol = timer("backprojection", operators.backproject, meas, grid, **opts.operator_options())
    out = timer("filter", apply_filter, opts.filter, vol, grid, **fopts)
    return out, {"options": opts.replace(sigma=sigma)}


def without_wall_return(measurement: Measurement, exclude_wall: bool = True, wall=None):
    """``(measurement, wall)``: the capture with its direct wall return and tail zeroed
    (:func:`nlosjax.grids.find_wall_return`, or ``wall`` when the caller found it already)
    when one is found, and what was found (``None`` with ``exclude_wall=False``)."""
    if not isinstance(exclude_wall, bool):
        raise ValueError(f"exclude_wall: expected True or False, got {exclude_wall!r}")
    if not exclude_wall:
        return measurement, None
    if wall is None:
        wall = find_wall_return(measurement.scan, measurement.time, measurement.data)
    if not wall.found:
        return measurement, wall
    keep = np.arange(measurement.time.n_bins)[None, :] >= wall.start[:, None]
    d = measurement.data
    # numpy stays numpy (its dtype as given); a device array stays on its devices
    data = (np.where(keep, d, np.zeros((), d.dtype)) if isinstance(d, np.ndarray)
            else jax.numpy.where(keep, d, jax.numpy.zeros((), d.dtype)))
    return measurement.with_data(data, wall_return=f"zeroed {wall.reason}"), wall


def aligned_bins(bins, time, grid: VolumeGrid, binning=1) -> tuple[int, int]:
    """``bins`` widened to whole groups of the binning factor (start down, stop up to
    multiples of it, within the axis), so that the groups of summed bins are the same
    whether or not the capture was cropped first."""
    factor, _ = choose_time_binning(time, grid, binning)
    return (bins[0] // factor) * factor, min(-(-bins[1] // factor) * factor, time.n_bins)


def with_time_binning(measurement: Measurement, grid: VolumeGrid, binning=1):
    """``(measurement, info)``: the capture with its bins summed as
    :func:`nlosjax.grids.choose_time_binning` decides for ``grid``, and ``info["time_binning"]``
    (``factor``, ``bin_width_m`` after binning, ``reason``)."""
    factor, why = choose_time_binning(measurement.time, grid, binning)
    if factor > 1:
        measurement = measurement.with_data(bin_data(measurement.data, factor),
                                            binned_axis(measurement.time, factor),
                                            time_binning=f"x{factor}")
    return measurement, {"factor": factor, "bin_width_m": float(measurement.time.bin_width),
                         "reason": why}


def derived_grid(measurement: Measurement, wall, max_shape) -> tuple[VolumeGrid, str]:
    """``(grid, why)``: the grid of a capture that comes without one —
    :func:`nlosjax.default_grid` (the scan's footprint; the depths the time window reaches),
    from the bins after the wall return's tail when one was excluded (nothing is left to see
    closer to the wall)."""
    time = measurement.time
    why = ("the scan's footprint laterally (finer than a confocal lattice's columns: the time "
           "bins resolve more), in depth what the time window reaches (voxels of half a bin, "
           f"at most {tuple(max_shape)})")
    if wall is not None and wall.found:
        first = int(wall.start.min())
        if first < time.n_bins:
            time = time.crop(first, time.n_bins)
            why += ", from the end of the wall return's tail"
    scan = measurement.scan
    lat = None
    if scan.kind == "confocal" and find_lattice(scan.sensor_points) is None:
        lat = nearest_lattice(scan.sensor_points)
    if lat is not None:  # jittered points: the footprint of the lattice they sit on
        scan = Scan.confocal(proxy_nodes(lat)[0])
        why += (", over the lattice the jittered points sit on (square and centred on it, so "
                "the kernel's mirror symmetries hold)")
    return default_grid(scan, time, max_shape=max_shape), why


def check_measurement(measurement) -> None:
    """Raise ``ValueError`` unless ``measurement`` is a capture (a Reconstruction, the usual
    mistake, gets its own message)."""
    if isinstance(measurement, Reconstruction):
        raise ValueError("measurement: expected a nlosjax.Measurement (a capture), got a "
                         "Reconstruction (an albedo volume, e.g. nlosjax.load of a file that "
                         "nlosjax.save wrote from a reconstruction); load the capture instead")
    if not isinstance(measurement, Measurement):
        raise ValueError(
            f"measurement: expected a nlosjax.Measurement, got {type(measurement).__name__}")
