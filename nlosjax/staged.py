"""The eager, stage-by-stage run of a registered method (above the core, with the plan).

:func:`run_method` adds to a registered method the grid derivation, the time cropping, the
memory check (:func:`nlosjax.budget.memory_budget`: a request that would not fit is refused
before it runs), the backend (the pair-sharded operators of :mod:`nlosjax.distributed` when
the data are sharded over pairs), the timings and the options used to ``info``.
:func:`nlosjax.reconstruct` runs it for the methods without a pure plan (the full-operator
solves), for ``nmo=True`` and for captures sharded over pairs.
"""

from __future__ import annotations

import inspect
import time as _time

from .backends import run_operators
from .budget import memory_budget
from .geometry import VolumeGrid
from .grids import reachable_bins
from .measurement import Measurement
from .memory import device_memory_limit, parse_bytes
from .reconstruction import (
    METHODS,
    Reconstruction,
    _Timer,
    aligned_bins,
    check_measurement,
    check_method,
    default_method,
    derived_grid,
    options_of,
    with_time_binning,
    without_wall_return,
)

__all__ = ["run_method", "check_memory_fits"]


def _data_devices(data):
    """``(device, n_shards)`` of the data: where it lives, and over how many devices it is
    split (1 for an array on one device, a tracer, or a multi-host array)."""
    try:
        sharding = data.sharding
        devices = sharding.device_set
    except Exception:  # noqa: BLE001 - tracers and foreign arrays: the default device
        return None, 1
    if not devices:
        return None, 1
    device = next(iter(devices))
    replicated = getattr(sharding, "is_fully_replicated", True)
    return device, 1 if replicated else len(devices)


def check_memory_fits(measurement: Measurement, grid: VolumeGrid, bins, method: str,
                      options: dict, memory_limit=None, grid_derived: bool = False) -> dict:
    """The memory estimate of running ``method`` on ``measurement`` (bins ``bins``) into
    ``grid`` as ``info["memory"]``; raises :class:`nlosjax.memory.MemoryPlanError` (naming
    the remedies) when it exceeds ``memory_limit`` (default: the device's)."""
    if memory_limit is not None:
        memory_limit = parse_bytes(memory_limit, "memory_limit")
    device, n_shards = _data_devices(measurement.data)
    limit = memory_limit if memory_limit is not None else device_memory_limit(device)
    time_seen = measurement.time.crop(*bins) if tuple(bins) != (0, measurement.time.n_bins) \
        else measurement.time
    return memory_budget(measurement.scan, time_seen, grid, method, options,
                         dtype=measurement.data.dtype, limit=limit, n_shards=n_shards,
                         held_bins=measurement.time.n_bins,
                         grid_derived=grid_derived).check().as_info()


def run_method(measurement: Measurement, grid: VolumeGrid | None = None,
               method: str | None = None,
               *, crop_time: bool = True, max_shape=(128, 128, 128), memory_limit=None,
               check_memory: bool = True, exclude_wall: bool = True,
               time_binning=1, **options) -> Reconstruction:
    """A registered method run eagerly, stage by stage (each stage timed): what
    :func:`nlosjax.reconstruct` runs for the methods that have no pure plan (the full-operator
    solves), for ``nmo=True`` and for captures sharded over pairs. The parameters and the
    result are :func:`nlosjax.reconstruct`'s.
    """
    check_measurement(measurement)
    reason = "asked for"
    if method is None:
        method, why = default_method(measurement)
        reason = f"method=None: {why}"
    fn = METHODS[check_method(method)]
    opts = options_of(method, options)
    if not isinstance(check_memory, bool):
        raise ValueError(f"check_memory: expected True or False, got {check_memory!r}")
    if memory_limit is not None:
        memory_limit = parse_bytes(memory_limit, "memory_limit")
    timer = _Timer()
    t_start = _time.perf_counter()
    measurement, wall = without_wall_return(measurement, exclude_wall)
    derived = grid is None
    grid_reason = "asked for"
    if derived:
        grid, grid_reason = derived_grid(measurement, wall, max_shape)
    elif not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid or None, got {type(grid).__name__}")
    bins = (0, measurement.time.n_bins)
    if crop_time:
        bins = reachable_bins(measurement.scan, measurement.time, grid)
        if bins[1] <= bins[0]:
            raise ValueError("grid: no time bin of the measurement reaches this grid")
        bins = aligned_bins(bins, measurement.time, grid, time_binning)
    memory = None
    if check_memory:  # before the crop: that copies the transient
        memory = check_memory_fits(measurement, grid, bins, method, options, memory_limit,
                                   derived)
    if bins != (0, measurement.time.n_bins):
        measurement = measurement.crop_time(*bins)
    measurement, binning = with_time_binning(measurement, grid, time_binning)
    run = {}
    if "operators" in inspect.signature(fn).parameters:  # the methods on the core operators
        run["operators"], kopts = run_operators(measurement.data, opts.get("kernel_options"))
        if opts.get("kernel_options") is not None:
            opts = opts.replace(kernel_options=kopts)
    albedo, info = fn(measurement, grid, opts, timer=timer, **run)
    info = {"method": method, "method_reason": reason, "grid_derived": derived,
            "grid_reason": grid_reason, "time_bins": bins, "time_binning": binning,
            "wall_return": wall.info() if wall is not None else None,
            **info,
            **({"operators": run["operators"].name} if run else {}),
            **({} if memory is None else {"memory": memory}),
            **timer.times, "time_total_s": _time.perf_counter() - t_start}
    return Reconstruction(albedo=albedo, grid=grid, info=info)
