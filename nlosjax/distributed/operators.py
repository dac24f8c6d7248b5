"""Forward model and backprojection sharded over a :class:`jax.sharding.Mesh`.

Two decompositions, which can be combined on a 2-D mesh:

* **over pairs** (``pair_axis``): each device holds a block of the scan pairs (whole lasers
  for exhaustive 5D scans, so the laser leg stays factored) and the full volume. The
  backprojection of each block is summed with one ``psum``; the forward model needs no
  communication (each device writes its own pairs' transients).
* **over voxels** (``voxel_axis``): each device owns a slab of x-rows of the volume and sees
  every pair. The backprojection needs no communication (each device fills its slab); the
  forward model sums the slabs' transients with one ``psum``.

Inside :func:`jax.shard_map` every device calls the single-device operators of
:mod:`nlosjax.operators` on its local scan / local sub-grid, so the arithmetic (and the
result, to rounding) is that of one device. Shapes that do not divide the mesh are padded:
pairs with copies of the first point and zero data (they add nothing), x-rows by continuing
the voxel lattice past the grid (their output is dropped, their albedo is zero).

:func:`backproject` infers the mesh and the pair axis from ``measurement.data.sharding`` when
the data is already sharded over pairs (:func:`shard_measurement`), so a sharded measurement
runs sharded without further arguments.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .. import _validate as V
from .. import operators as ops
from ..geometry import Scan, TimeAxis, VolumeGrid
from ..measurement import Measurement

__all__ = ["make_mesh", "shard_measurement", "data_pair_axis", "choose_strategy", "Strategy",
           "forward", "backproject", "backproject_data", "pair_operators", "STRATEGIES"]

STRATEGIES = ("auto", "pairs", "voxels")
DEFAULT_AXIS = "d"


def make_mesh(n_devices: int | None = None, axis_names=(DEFAULT_AXIS,), shape=None,
              devices=None) -> Mesh:
    """A mesh over the first ``n_devices`` devices (all of them by default).

    Parameters
    ----------
    n_devices : int, optional
        How many devices to use (default: ``len(devices)``).
    axis_names : tuple of str
        Mesh axis names, e.g. ``("d",)`` or ``("pairs", "voxels")``.
    shape : tuple of int, optional
        Mesh shape (default: all devices along the first axis, 1 along the others).
    devices : sequence of jax.Device, optional
        Defaults to :func:`jax.devices` (every process's devices in a multi-host run).
    """
    devs = list(jax.devices() if devices is None else devices)
    n = len(devs) if n_devices is None else V.check_positive_int(n_devices, "n_devices")
    if n > len(devs):
        raise ValueError(f"n_devices: asked for {n} devices, only {len(devs)} are visible "
                         f"(on CPU set XLA_FLAGS=--xla_force_host_platform_device_count={n} "
                         "before importing jax)")
    axis_names = tuple(axis_names)
    if shape is None:
        shape = (n,) + (1,) * (len(axis_names) - 1)
    shape = tuple(int(s) for s in shape)
    if len(shape) != len(axis_names) or math.prod(shape) != n:
        raise ValueError(f"shape: {shape} does not fit {n} devices on axes {axis_names}")
    return Mesh(np.asarray(devs[:n], dtype=object).reshape(shape), axis_names)


def shard_measurement(measurement: Measurement, mesh: Mesh, axis: str = DEFAULT_AXIS
                      ) -> Measurement:
    """The measurement with its data sharded over pairs along mesh axis ``axis``.

    The number of pairs must divide by the axis size (for exhaustive scans: the number of
    lasers, so that every device holds whole lasers). :func:`backproject` then runs sharded
    over pairs on ``mesh`` by itself.
    """
    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    _check_axis(mesh, axis, "axis")
    n = mesh.shape[axis]
    scan = measurement.scan
    unit = scan.n_lasers if scan.kind == "exhaustive" else scan.n_pairs
    what = "lasers" if scan.kind == "exhaustive" else "pairs"
    if unit % n:
        raise ValueError(f"axis: {unit} {what} do not divide over the {n} devices of mesh axis "
                         f"{axis!r}; pass the unsharded measurement to "
                         "nlosjax.distributed.backproject(..., mesh=...) to pad it instead")
    data = jax.device_put(measurement.data, NamedSharding(mesh, P(axis, None)))
    return Measurement(scan, measurement.time, data, measurement.meta)


def data_pair_axis(data):
    """``(mesh, axis)`` when ``data`` is a jax.Array sharded over its pair axis on a mesh axis
    of size > 1, else ``None``. This is the test a core ``backproject`` hook needs."""
    sh = getattr(data, "sharding", None)
    if not isinstance(sh, NamedSharding) or len(sh.spec) == 0 or sh.spec[0] is None:
        return None
    axis = sh.spec[0]
    if isinstance(axis, tuple):
        if len(axis) != 1:
            return None
        axis = axis[0]
    if sh.mesh.shape[axis] <= 1:
        return None
    return sh.mesh, axis


def _check_axis(mesh, axis, name):
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh, got {type(mesh).__name__}")
    if axis is not None and axis not in mesh.axis_names:
        raise ValueError(f"{name}: {axis!r} is not an axis of the mesh {mesh.axis_names}")


class Strategy(tuple):
    """``(pair_axis, voxel_axis)``: the mesh axes the pairs and the voxel x-rows are split
    over (``None``: not split)."""

    def __new__(cls, pair_axis, voxel_axis):
        return super().__new__(cls, (pair_axis, voxel_axis))

    @property
    def pair_axis(self):
        return self[0]

    @property
    def voxel_axis(self):
        return self[1]


def choose_strategy(scan: Scan, time: TimeAxis, grid: VolumeGrid, mesh: Mesh,
                    strategy: str = "auto", dtype=jnp.float32) -> Strategy:
    """Pick the decomposition for a 1-D mesh (or honour an explicit one).

    ``"auto"`` splits whichever of the data ``(n_pairs, n_bins)`` and the volume is larger,
    so that the replicated one is the smaller: per device, pair sharding holds
    ``data/n + volume``, voxel sharding ``data + volume/n``. On a mesh with axes
    ``("pairs", "voxels")`` both are used.
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: expected one of {STRATEGIES}, got {strategy!r}")
    names = mesh.axis_names
    if set(names) >= {"pairs", "voxels"}:
        return Strategy("pairs", "voxels")
    axis = names[0]
    if strategy == "pairs":
        return Strategy(axis, None)
    if strategy == "voxels":
        return Strategy(None, axis)
    data_elems = scan.n_pairs * time.n_bins
    vol_elems = grid.n_voxels
    return Strategy(axis, None) if data_elems >= vol_elems else Strategy(None, axis)


# ---------------------------------------------------------------------------------------------
# padding helpers (global view, inside jit)
# ---------------------------------------------------------------------------------------------
def _pad_rows(x, m, fill):
    n = x.shape[0]
    if m == n:
        return x
    pad = jnp.broadcast_to(fill, (m - n,) + x.shape[1:]).astype(x.dtype)
    return jnp.concatenate([x, pad], axis=0)


def _round_up(n, k):
    return -(-n // k) * k


def _pair_layout(scan: Scan, n_dev: int):
    """How pairs are split over ``n_dev`` devices: ``(scan', mode, n_units, n_units_padded)``.

    ``mode`` "lasers": an exhaustive scan split by whole lasers; "pairs": a list of pairs
    (confocal, pairs, or an exhaustive scan with fewer lasers than devices, made explicit).
    """
    if scan.kind == "exhaustive":
        if scan.n_lasers % n_dev == 0 or scan.n_lasers >= n_dev:
            return scan, "lasers", scan.n_lasers, _round_up(scan.n_lasers, n_dev)
        scan = scan.as_pairs()
    return scan, "pairs", scan.n_pairs, _round_up(scan.n_pairs, n_dev)


def _pad_scan(scan: Scan, mode, m):
    """Pad the split point lists of ``scan`` to ``m`` entries with copies of the first."""
    def pad(x):
        return None if x is None else _pad_rows(x, m, x[0])

    if mode == "lasers":
        return _replace(scan, laser_points=pad(scan.laser_points),
                        laser_normals=pad(scan.laser_normals))
    return _replace(scan, laser_points=pad(scan.laser_points),
                    laser_normals=pad(scan.laser_normals),
                    sensor_points=pad(scan.sensor_points),
                    sensor_normals=pad(scan.sensor_normals))


def _replace(scan, **fields):
    import equinox as eqx

    names = tuple(fields)
    return eqx.tree_at(lambda s: tuple(getattr(s, k) for k in names), scan,
                       tuple(fields[k] for k in names), is_leaf=lambda x: x is None)


def _scan_specs(scan: Scan, mode, pair_axis):
    """PartitionSpecs for the leaves of ``scan``: split point lists on ``pair_axis``."""
    split = P(pair_axis, None)
    rep = P(None, None)
    if mode == "lasers":
        return _replace(scan, laser_points=split, laser_normals=split, sensor_points=rep,
                        sensor_normals=rep)
    return _replace(scan, laser_points=None if scan.laser_points is None else split,
                    laser_normals=None if scan.laser_normals is None else split,
                    sensor_points=split, sensor_normals=split)


def _local_grid(grid_lo, h, shape_local, x_index):
    """The sub-grid of ``shape_local`` voxels whose first x-row is global row ``x_index``."""
    lo = grid_lo + jnp.zeros_like(grid_lo).at[0].set(x_index * shape_local[0] * h[0])
    hi = lo + h * jnp.asarray(shape_local, h.dtype)
    return VolumeGrid(lo, hi, shape_local)


def _shard_map(f, mesh, in_specs, out_specs):
    # check_vma=False: the single-device operators start their lax.scan carries from
    # unsharded zeros, which the varying-manual-axes check would reject
    return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


# ---------------------------------------------------------------------------------------------
# jitted sharded programs
# ---------------------------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("mesh", "pair_axis", "voxel_axis", "opts"))
def _bp_sharded(scan, time, data, grid, mesh, pair_axis, voxel_axis, opts):
    falloff, interp, cosines, pair_chunk, voxel_chunk = opts
    n_p = mesh.shape[pair_axis] if pair_axis else 1
    n_v = mesh.shape[voxel_axis] if voxel_axis else 1
    dtype = data.dtype
    nx, ny, nz = grid.shape
    n_bins = data.shape[-1]
    scan, mode, n_units, m_units = _pair_layout(scan, n_p)
    if pair_axis:
        if mode == "lasers" and m_units != n_units:
            d3 = data.reshape(scan.n_lasers, scan.n_sensors, n_bins)
            data = _pad_rows(d3, m_units, 0.0).reshape(-1, n_bins)
        elif mode == "pairs":
            data = _pad_rows(data, m_units, 0.0)
        scan = _pad_scan(scan, mode, m_units)
        scan_specs = _scan_specs(scan, mode, pair_axis)
    else:
        scan_specs = _scan_specs(scan, mode, None)
    mx = _round_up(nx, n_v)
    local_shape = (mx // n_v, ny, nz)
    lo = grid.lo.astype(dtype)
    h = grid.voxel_size.astype(dtype)
    kw = dict(falloff=falloff, interp=interp, cosines=cosines, pair_chunk=pair_chunk,
              voxel_chunk=voxel_chunk)

    def local(scan_l, time_l, data_l, lo_l, h_l):
        i = jax.lax.axis_index(voxel_axis) if voxel_axis else 0
        g = _local_grid(lo_l, h_l, local_shape, i)
        vol = ops.backproject_data(scan_l, time_l, data_l, g, **kw)
        return jax.lax.psum(vol, pair_axis) if pair_axis else vol

    f = _shard_map(local, mesh,
                   in_specs=(scan_specs, P(), P(pair_axis, None), P(), P()),
                   out_specs=P(voxel_axis, None, None))
    vol = f(scan, time, data, lo, h)
    return vol[:nx] if mx != nx else vol


@functools.partial(jax.jit, static_argnames=("mesh", "pair_axis", "voxel_axis", "opts"))
def _fwd_sharded(scan, time, grid, albedo, mesh, pair_axis, voxel_axis, opts):
    falloff, interp, cosines, pair_chunk, voxel_chunk = opts
    n_p = mesh.shape[pair_axis] if pair_axis else 1
    n_v = mesh.shape[voxel_axis] if voxel_axis else 1
    dtype = albedo.dtype
    nx, ny, nz = grid.shape
    n_pairs = scan.n_pairs
    orig = scan
    scan, mode, n_units, m_units = _pair_layout(scan, n_p)
    if pair_axis:
        scan = _pad_scan(scan, mode, m_units)
    scan_specs = _scan_specs(scan, mode, pair_axis)
    mx = _round_up(nx, n_v)
    albedo = _pad_rows(albedo, mx, 0.0)
    local_shape = (mx // n_v, ny, nz)
    lo = grid.lo.astype(dtype)
    h = grid.voxel_size.astype(dtype)
    kw = dict(falloff=falloff, interp=interp, cosines=cosines, pair_chunk=pair_chunk,
              voxel_chunk=voxel_chunk)

    def local(scan_l, time_l, rho_l, lo_l, h_l):
        i = jax.lax.axis_index(voxel_axis) if voxel_axis else 0
        g = _local_grid(lo_l, h_l, local_shape, i)
        out = ops.forward(scan_l, time_l, g, rho_l, **kw)
        return jax.lax.psum(out, voxel_axis) if voxel_axis else out

    f = _shard_map(local, mesh, in_specs=(scan_specs, P(), P(voxel_axis, None, None), P(), P()),
                   out_specs=P(pair_axis, None))
    out = f(scan, time, albedo, lo, h)
    if pair_axis and m_units != n_units:
        if mode == "lasers":
            out = out.reshape(m_units, orig.n_sensors, -1)[:n_units].reshape(n_pairs, -1)
        else:
            out = out[:n_pairs]
    return out


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def _resolve(scan, time, grid, mesh, strategy, pair_axis, voxel_axis, dtype):
    if mesh is None:
        mesh = make_mesh()
    if pair_axis is not None or voxel_axis is not None:
        _check_axis(mesh, pair_axis, "pair_axis")
        _check_axis(mesh, voxel_axis, "voxel_axis")
        if pair_axis is not None and pair_axis == voxel_axis:
            raise ValueError("pair_axis and voxel_axis must be different mesh axes")
        return mesh, Strategy(pair_axis, voxel_axis)
    _check_axis(mesh, None, "mesh")
    return mesh, choose_strategy(scan, time, grid, mesh, strategy, dtype)


def _opts(falloff, interp, cosines, pair_chunk, voxel_chunk):
    return (bool(falloff), interp, bool(cosines), pair_chunk, voxel_chunk)


def backproject_data(scan: Scan, time: TimeAxis, data, grid: VolumeGrid, *, mesh: Mesh | None
                     = None, strategy: str = "auto", pair_axis: str | None = None,
                     voxel_axis: str | None = None, falloff: bool = True, interp: str = "linear",
                     cosines: bool = False, pair_chunk: int | None = None,
                     voxel_chunk: int | None = None, dtype=None):
    """Sharded ``Aᵀ·data``; equals :func:`nlosjax.backproject_data` to rounding.

    Parameters
    ----------
    scan, time, data, grid
        As :func:`nlosjax.backproject_data`.
    mesh : Mesh, optional
        Devices to run on. Default: the mesh ``data`` is sharded on, else every device on
        one axis (:func:`make_mesh`).
    strategy : {"auto", "pairs", "voxels"}
        Decomposition on a 1-D mesh (:func:`choose_strategy`); ignored when the axes are given.
    pair_axis, voxel_axis : str, optional
        Explicit mesh axes to split the pairs and the volume's x-rows over (either or both).
    falloff, interp, cosines, pair_chunk, voxel_chunk, dtype
        As the single-device operator; ``voxel_chunk`` bounds each device's slab loop.

    Returns
    -------
    (n_x, n_y, n_z) array, sharded over x on ``voxel_axis`` (replicated otherwise).
    """
    ops.check_operator_inputs(scan, time, grid, falloff=falloff, interp=interp, cosines=cosines,
                              pair_chunk=pair_chunk, voxel_chunk=voxel_chunk)
    data = V.as_float_array(data, "data")
    if data.shape != (scan.n_pairs, time.n_bins):
        raise ValueError(f"data: expected shape (n_pairs, n_bins) = {(scan.n_pairs, time.n_bins)}"
                         f", got {tuple(data.shape)}")
    dtype = ops._resolve_dtype(data, dtype)
    if mesh is None and pair_axis is None and voxel_axis is None:
        found = data_pair_axis(data)
        if found is not None:
            mesh, pair_axis = found
    mesh, strat = _resolve(scan, time, grid, mesh, strategy, pair_axis, voxel_axis, dtype)
    chunk = ops.BACKPROJECT_CHUNK if pair_chunk is None else int(pair_chunk)
    return _bp_sharded(scan, time, data.astype(dtype), grid, mesh, strat.pair_axis,
                       strat.voxel_axis, _opts(falloff, interp, cosines, chunk, voxel_chunk))


def backproject(measurement: Measurement, grid: VolumeGrid, **kwargs):
    """Sharded backprojection of a measurement; see :func:`backproject_data`.

    With ``measurement.data`` sharded over pairs (:func:`shard_measurement`) no further
    argument is needed: the mesh and the pair axis are read from the data.
    """
    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    return backproject_data(measurement.scan, measurement.time, measurement.data, grid, **kwargs)


def forward(scan: Scan, time: TimeAxis, grid: VolumeGrid, albedo, *, mesh: Mesh | None = None,
            strategy: str = "auto", pair_axis: str | None = None, voxel_axis: str | None = None,
            falloff: bool = True, interp: str = "linear", cosines: bool = False,
            pair_chunk: int | None = None, voxel_chunk: int | None = None, dtype=None):
    """Sharded transients ``A·ρ``; equals :func:`nlosjax.forward` to rounding.

    Parameters as :func:`backproject_data` (``albedo`` as :func:`nlosjax.forward`). Pair
    sharding writes each device's pairs (no communication); voxel sharding sums the slabs'
    transients with one ``psum``.

    Returns
    -------
    (n_pairs, n_bins) array, sharded over pairs on ``pair_axis`` when the pairs divide evenly.
    """
    ops.check_operator_inputs(scan, time, grid, falloff=falloff, interp=interp, cosines=cosines,
                              pair_chunk=pair_chunk, voxel_chunk=voxel_chunk)
    albedo = V.as_float_array(albedo, "albedo")
    if albedo.shape != grid.shape:
        raise ValueError(f"albedo: expected shape grid.shape = {grid.shape}, got "
                         f"{tuple(albedo.shape)}")
    dtype = ops._resolve_dtype(albedo, dtype)
    mesh, strat = _resolve(scan, time, grid, mesh, strategy, pair_axis, voxel_axis, dtype)
    chunk = ops.FORWARD_CHUNK if pair_chunk is None else int(pair_chunk)
    return _fwd_sharded(scan, time, grid, albedo.astype(dtype), mesh, strat.pair_axis,
                        strat.voxel_axis, _opts(falloff, interp, cosines, chunk, voxel_chunk))


@functools.lru_cache(maxsize=16)
def pair_operators(mesh: Mesh, pair_axis: str) -> ops.Operators:
    """The forward model and backprojection sharded over pairs on ``mesh``'s ``pair_axis``,
    as a :class:`nlosjax.operators.Operators` (the same arithmetic as one device, results equal
    to rounding). One object per ``(mesh, pair_axis)``, so jitted solves that take it as a
    static argument compile once."""
    _check_axis(mesh, pair_axis, "pair_axis")
    return ops.Operators(functools.partial(forward, mesh=mesh, pair_axis=pair_axis),
                         functools.partial(backproject_data, mesh=mesh, pair_axis=pair_axis),
                         name=f"sharded over pairs on mesh axis {pair_axis!r} "
                              f"({mesh.devices.size} devices)")
