"""The ellipsoidal-tomography operator A (albedo → transients) and its exact transpose.

``A[(p, k), v] = w_p(x_v) · h_k(|x_v − l_p| + |x_v − s_p|)`` (paper Eq. 2/4, CONVENTIONS.md):

* ``w_p`` is the falloff ``1 / (|x − l|² |x − s|²)`` (or 1 with ``falloff=False``, the paper's
  alternative backprojection ``(A > 0)ᵀ``), times optional Lambertian wall cosines;
* ``h_k`` puts the voxel into bin ``floor((path − t0)/w)`` (``interp="nearest"``) or splits it
  between the two nearest bin centres with triangle weights (``interp="linear"``).

Both directions are voxel-driven: for each pair the path of every voxel is computed, and the
backprojection *gathers* one (or two) bins per voxel while the forward model *scatter-adds* into
them. Both go through the same index/weight computation (``_pair_terms``), so they are exact
transposes of one another; out-of-axis paths land in zero pad slots on both sides.

Memory is bounded by a ``lax.scan`` over chunks of pairs (``pair_chunk`` pairs fused into one
loop body) and, optionally, a loop over slabs of the volume (``voxel_chunk`` x-rows per slab).
Voxel coordinates are kept as three 1-D axes so that squared distances are outer sums and no
``(N, 3)`` array is ever reduced over its last axis. Exhaustive (5D) scans stay factored: the
laser leg is computed once per laser and reused over all sensors.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import _validate as V
from .geometry import Scan, TimeAxis, VolumeGrid
from .measurement import Measurement

__all__ = ["forward", "backproject", "backproject_data", "check_operator_inputs", "Operators",
           "SINGLE_DEVICE"]

INTERPS = ("nearest", "linear")
BACKPROJECT_CHUNK = 1  # see benchmarks/bench_operators.py: larger chunks un-fuse the gathers
FORWARD_CHUNK = 8
_PAD_LO, _PAD_HI = 1, 2  # zero slots before bin 0 and after the last bin


# ---------------------------------------------------------------------------------------------
# per-pair index/weight computation (shared by both directions)
# ---------------------------------------------------------------------------------------------
def _leg(p, n, axes, cosines):
    """Squared distance, distance and (optional) wall cosine from wall point ``p`` to voxels."""
    xs, ys, zs = axes
    dx, dy, dz = xs - p[0], ys - p[1], zs - p[2]
    d2 = dx[:, None, None] ** 2 + dy[None, :, None] ** 2 + dz[None, None, :] ** 2
    r = jnp.sqrt(d2)
    cos = None
    if cosines:
        dot = (dx[:, None, None] * n[0] + dy[None, :, None] * n[1]) + dz[None, None, :] * n[2]
        cos = jnp.maximum(dot / r, 0.0)
    return d2, r, cos


def _pair_terms(leg_l, leg_s, time: TimeAxis, falloff, interp, cosines):
    """Indices into the padded bin buffer and their weights for one pair.

    Returns a list of ``(index, weight)`` with arrays of the volume's shape. Index ``k + 1``
    addresses bin ``k``; paths outside the axis address zero pad slots.
    """
    d2l, rl, cl = leg_l
    if leg_s is None:  # confocal: both legs equal
        path = 2.0 * rl
        w = 1.0 / (d2l * d2l) if falloff else None
        c = cl * cl if cosines else None
    else:
        d2s, rs, cs = leg_s
        path = rl + rs
        w = 1.0 / (d2l * d2s) if falloff else None
        c = cl * cs if cosines else None
    if c is not None:
        w = c if w is None else w * c
    n = time.n_bins
    u = (path - time.t0) / time.bin_width
    if interp == "nearest":
        u = jnp.clip(u, -1.0, float(n))
        k = jnp.floor(u).astype(jnp.int32) + _PAD_LO
        one = jnp.ones_like(u) if w is None else w
        return [(k, one)]
    u = jnp.clip(u - 0.5, -1.0, float(n))
    k0f = jnp.floor(u)
    f = u - k0f
    k0 = k0f.astype(jnp.int32) + _PAD_LO
    w1 = f if w is None else w * f
    w0 = (1.0 - f) if w is None else w - w1
    return [(k0, w0), (k0 + 1, w1)]


def _pad_bins(data):
    return jnp.pad(data, [(0, 0)] * (data.ndim - 1) + [(_PAD_LO, _PAD_HI)])


def _gather(buf, terms):
    """Σ weight · buf[index] over the terms of one pair; ``buf`` is the padded transient."""
    out = None
    for idx, w in terms:
        v = buf.at[idx].get(mode="promise_in_bounds") * w
        out = v if out is None else out + v
    return out


def _scatter(n_buf, rho, terms):
    buf = jnp.zeros((n_buf,), rho.dtype)
    for idx, w in terms:
        buf = buf.at[idx].add(w * rho, mode="promise_in_bounds")
    return buf


# ---------------------------------------------------------------------------------------------
# chunked drivers over pairs
# ---------------------------------------------------------------------------------------------
def _chunks(x, chunk, fill):
    """Pad axis 0 of ``x`` to a multiple of ``chunk`` and reshape to (n_chunks, chunk, ...)."""
    n = x.shape[0]
    m = -(-n // chunk) * chunk
    if m != n:
        pad = jnp.broadcast_to(fill, (m - n,) + x.shape[1:]).astype(x.dtype)
        x = jnp.concatenate([x, pad], axis=0)
    return x.reshape((m // chunk, chunk) + x.shape[1:])


def _pair_lists(scan: Scan, dtype):
    """Per-pair (laser point, laser normal, sensor point, sensor normal); confocal: lasers None."""
    s, sn = scan.sensor_points.astype(dtype), scan.sensor_normals.astype(dtype)
    if scan.kind == "confocal":
        return None, None, s, sn
    return scan.laser_points.astype(dtype), scan.laser_normals.astype(dtype), s, sn


def _bp_volume(scan, time, data, axes, opts):
    """Backprojection of ``data`` (n_pairs, n_bins) onto the voxels spanned by ``axes``."""
    falloff, interp, cosines, chunk = opts
    dtype = axes[0].dtype
    shape = tuple(a.shape[0] for a in axes)
    lp, ln, sp, sn = _pair_lists(scan, dtype)
    buf = _pad_bins(data.astype(dtype))
    zero = jnp.zeros(shape, dtype)

    if scan.kind == "exhaustive":
        n_l, n_s = lp.shape[0], sp.shape[0]
        c = min(chunk, n_s)
        bufs = buf.reshape(n_l, n_s, -1)
        s_ch = _chunks(sp, c, sp[0])
        sn_ch = _chunks(sn, c, sn[0])

        @jax.checkpoint
        def laser_step(acc, xs):
            l, lnorm, lbuf = xs
            leg_l = _leg(l, lnorm, axes, cosines)
            b_ch = _chunks(lbuf, c, 0.0)

            @jax.checkpoint
            def sensor_step(acc, ys):
                s_c, sn_c, b_c = ys
                for i in range(c):
                    leg_s = _leg(s_c[i], sn_c[i], axes, cosines)
                    acc = acc + _gather(b_c[i], _pair_terms(leg_l, leg_s, time, falloff, interp,
                                                            cosines))
                return acc, None

            acc, _ = jax.lax.scan(sensor_step, acc, (s_ch, sn_ch, b_ch))
            return acc, None

        acc, _ = jax.lax.scan(laser_step, zero, (lp, ln, bufs))
        return acc

    n = sp.shape[0]
    c = min(chunk, n)
    s_ch, sn_ch, b_ch = _chunks(sp, c, sp[0]), _chunks(sn, c, sn[0]), _chunks(buf, c, 0.0)
    if scan.kind == "confocal":
        xs = (s_ch, sn_ch, b_ch)
    else:
        xs = (s_ch, sn_ch, b_ch, _chunks(lp, c, lp[0]), _chunks(ln, c, ln[0]))

    @jax.checkpoint
    def step(acc, xs):
        for i in range(c):
            leg_s = _leg(xs[0][i], xs[1][i], axes, cosines)
            if scan.kind == "confocal":
                terms = _pair_terms(leg_s, None, time, falloff, interp, cosines)
            else:
                leg_l = _leg(xs[3][i], xs[4][i], axes, cosines)
                terms = _pair_terms(leg_l, leg_s, time, falloff, interp, cosines)
            acc = acc + _gather(xs[2][i], terms)
        return acc, None

    acc, _ = jax.lax.scan(step, zero, xs)
    return acc


def _fwd_volume(scan, time, rho, axes, opts):
    """Forward model of the voxels spanned by ``axes`` with albedo ``rho``: (n_pairs, n_buf)."""
    falloff, interp, cosines, chunk = opts
    dtype = axes[0].dtype
    rho = rho.astype(dtype)
    n_buf = time.n_bins + _PAD_LO + _PAD_HI
    lp, ln, sp, sn = _pair_lists(scan, dtype)

    if scan.kind == "exhaustive":
        n_l, n_s = lp.shape[0], sp.shape[0]
        c = min(chunk, n_s)
        s_ch, sn_ch = _chunks(sp, c, sp[0]), _chunks(sn, c, sn[0])

        @jax.checkpoint
        def laser_step(_, xs):
            l, lnorm = xs
            leg_l = _leg(l, lnorm, axes, cosines)

            @jax.checkpoint
            def sensor_step(_, ys):
                s_c, sn_c = ys
                out = [
                    _scatter(n_buf, rho, _pair_terms(leg_l, _leg(s_c[i], sn_c[i], axes, cosines),
                                                     time, falloff, interp, cosines))
                    for i in range(c)
                ]
                return None, jnp.stack(out)

            _, ys = jax.lax.scan(sensor_step, None, (s_ch, sn_ch))
            return None, ys.reshape(-1, n_buf)[:n_s]

        _, out = jax.lax.scan(laser_step, None, (lp, ln))
        return out.reshape(n_l * n_s, n_buf)

    n = sp.shape[0]
    c = min(chunk, n)
    if scan.kind == "confocal":
        xs = (_chunks(sp, c, sp[0]), _chunks(sn, c, sn[0]))
    else:
        xs = (_chunks(sp, c, sp[0]), _chunks(sn, c, sn[0]), _chunks(lp, c, lp[0]),
              _chunks(ln, c, ln[0]))

    @jax.checkpoint
    def step(_, xs):
        out = []
        for i in range(c):
            leg_s = _leg(xs[0][i], xs[1][i], axes, cosines)
            if scan.kind == "confocal":
                terms = _pair_terms(leg_s, None, time, falloff, interp, cosines)
            else:
                terms = _pair_terms(_leg(xs[2][i], xs[3][i], axes, cosines), leg_s, time,
                                    falloff, interp, cosines)
            out.append(_scatter(n_buf, rho, terms))
        return None, jnp.stack(out)

    _, ys = jax.lax.scan(step, None, xs)
    return ys.reshape(-1, n_buf)[:n]


# ---------------------------------------------------------------------------------------------
# voxel slabs
# ---------------------------------------------------------------------------------------------
def _slabs(grid: VolumeGrid, voxel_chunk, dtype):
    """x-axis split into slabs of ``voxel_chunk`` rows: (n_slabs, chunk) centres and a mask."""
    xs, ys, zs = grid.axes(dtype)
    nx = xs.shape[0]
    b = nx if voxel_chunk is None else min(voxel_chunk, nx)
    m = -(-nx // b) * b
    # pad with copies of the last row (never at the wall); their albedo is zero / output dropped
    xs_p = jnp.concatenate([xs, jnp.broadcast_to(xs[-1], (m - nx,))]) if m != nx else xs
    return xs_p.reshape(m // b, b), ys, zs, nx


@functools.partial(jax.jit, static_argnames=("falloff", "interp", "cosines", "pair_chunk",
                                             "voxel_chunk"))
def _backproject(scan, time, data, grid, falloff, interp, cosines, pair_chunk, voxel_chunk):
    dtype = data.dtype
    time = _cast_time(time, dtype)
    opts = (falloff, interp, cosines, pair_chunk)
    xs_slabs, ys, zs, nx = _slabs(grid, voxel_chunk, dtype)
    if xs_slabs.shape[0] == 1:
        return _bp_volume(scan, time, data, (xs_slabs[0], ys, zs), opts)
    vols = jax.lax.map(lambda xs: _bp_volume(scan, time, data, (xs, ys, zs), opts), xs_slabs)
    return vols.reshape((-1,) + vols.shape[2:])[:nx]


@functools.partial(jax.jit, static_argnames=("falloff", "interp", "cosines", "pair_chunk",
                                             "voxel_chunk"))
def _forward(scan, time, grid, albedo, falloff, interp, cosines, pair_chunk, voxel_chunk):
    dtype = albedo.dtype
    time = _cast_time(time, dtype)
    opts = (falloff, interp, cosines, pair_chunk)
    xs_slabs, ys, zs, nx = _slabs(grid, voxel_chunk, dtype)
    n_slabs, b = xs_slabs.shape
    if n_slabs == 1:
        out = _fwd_volume(scan, time, albedo, (xs_slabs[0], ys, zs), opts)
    else:
        rho = jnp.concatenate(
            [albedo, jnp.zeros((n_slabs * b - nx,) + albedo.shape[1:], dtype)], axis=0
        ).reshape((n_slabs, b) + albedo.shape[1:])

        def body(acc, xs):
            x_slab, rho_slab = xs
            return acc + _fwd_volume(scan, time, rho_slab, (x_slab, ys, zs), opts), None

        n_buf = time.n_bins + _PAD_LO + _PAD_HI
        out, _ = jax.lax.scan(body, jnp.zeros((scan.n_pairs, n_buf), dtype), (xs_slabs, rho))
    return out[:, _PAD_LO:_PAD_LO + time.n_bins]


def _cast_time(time: TimeAxis, dtype):
    # rebuild through tree_at so that no validation runs on tracers
    import equinox as eqx

    return eqx.tree_at(lambda t: (t.t0, t.bin_width), time,
                       (time.t0.astype(dtype), time.bin_width.astype(dtype)))


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def _resolve_dtype(x, dtype):
    if dtype is not None:
        dtype = jnp.dtype(dtype)
        if not jnp.issubdtype(dtype, jnp.floating):
            raise ValueError(f"dtype: expected a floating dtype, got {dtype}")
        if dtype == jnp.float64 and not jax.config.jax_enable_x64:
            raise ValueError("dtype: float64 needs jax.config.update('jax_enable_x64', True)")
        return dtype
    return x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.dtype(jnp.float32)


def check_operator_inputs(scan, time, grid, *, falloff, interp, cosines, pair_chunk,
                          voxel_chunk):
    """Validate the arguments shared by :func:`forward` and :func:`backproject`."""
    if not isinstance(scan, Scan):
        raise ValueError(f"scan: expected a nlosjax.Scan, got {type(scan).__name__}")
    if not isinstance(time, TimeAxis):
        raise ValueError(f"time: expected a nlosjax.TimeAxis, got {type(time).__name__}")
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
    if interp not in INTERPS:
        raise ValueError(f"interp: expected one of {INTERPS}, got {interp!r}")
    for name, v in (("falloff", falloff), ("cosines", cosines)):
        if not isinstance(v, bool | np.bool_):
            raise ValueError(f"{name}: expected True or False, got {v!r}")
    if pair_chunk is not None:
        V.check_positive_int(pair_chunk, "pair_chunk")
    if voxel_chunk is not None:
        V.check_positive_int(voxel_chunk, "voxel_chunk")
    # every voxel must be strictly in front of every wall point (falloff is singular on the wall)
    pts = [V.values(p) for p in (scan.sensor_points, scan.laser_points) if p is not None]
    lo, hi = V.values(grid.lo), V.values(grid.hi)
    if lo is not None and hi is not None and all(p is not None for p in pts):
        z_first = float(lo[2] + 0.5 * (hi[2] - lo[2]) / grid.shape[2])
        z_wall = max(float(p[:, 2].max()) for p in pts)
        if z_first <= z_wall:
            raise ValueError(
                f"grid: the first voxel centres (z = {z_first:.4g} m) are not in front of the "
                f"scan points (z up to {z_wall:.4g} m); the hidden volume must lie at z > wall"
            )


def forward(scan: Scan, time: TimeAxis, grid: VolumeGrid, albedo, *, falloff: bool = True,
            interp: str = "linear", cosines: bool = False, pair_chunk: int | None = None,
            voxel_chunk: int | None = None, dtype=None):
    """Transients ``A·ρ`` of an albedo volume.

    Parameters
    ----------
    scan, time, grid
        Scan pairs, time axis (m of path) and voxel grid.
    albedo : (n_x, n_y, n_z) array
        Albedo per voxel (indexed [x, y, z]).
    falloff : bool
        Include ``1/(|x−l|²|x−s|²)`` (True, default) or not (the support operator ``A > 0``).
    interp : {"linear", "nearest"}
        Time kernel: triangle split between the two nearest bin centres (default,
        differentiable in ``t0`` and the scan points) or the bin that holds the path.
    cosines : bool
        Multiply by the Lambertian cosines at the wall (off by default).
    pair_chunk : int or None
        Pairs handled per step of the loop over pairs (results do not depend on it). ``None``
        picks the measured-fastest value per direction on XLA:CPU (1 for the gather, whose
        single gather fuses into one loop kernel; 8 for the scatter).
    voxel_chunk : int or None
        If given, process the volume in slabs of this many x-rows (bounds memory).
    dtype : optional
        Computation dtype; defaults to the albedo's floating dtype (float32 unless float64
        arrays are passed with x64 enabled).

    Returns
    -------
    (n_pairs, n_bins) array
    """
    check_operator_inputs(scan, time, grid, falloff=falloff, interp=interp, cosines=cosines,
                          pair_chunk=pair_chunk, voxel_chunk=voxel_chunk)
    albedo = V.as_float_array(albedo, "albedo")
    if albedo.shape != grid.shape:
        raise ValueError(f"albedo: expected shape grid.shape = {grid.shape}, got "
                         f"{tuple(albedo.shape)}")
    dtype = _resolve_dtype(albedo, dtype)
    return _forward(scan, time, grid, albedo.astype(dtype), bool(falloff), interp, bool(cosines),
                    FORWARD_CHUNK if pair_chunk is None else int(pair_chunk), voxel_chunk)


def backproject_data(scan: Scan, time: TimeAxis, data, grid: VolumeGrid, *, falloff: bool = True,
                     interp: str = "linear", cosines: bool = False, pair_chunk: int | None = None,
                     voxel_chunk: int | None = None, dtype=None):
    """``Aᵀ·data`` for raw ``(n_pairs, n_bins)`` data; see :func:`backproject`."""
    check_operator_inputs(scan, time, grid, falloff=falloff, interp=interp, cosines=cosines,
                          pair_chunk=pair_chunk, voxel_chunk=voxel_chunk)
    data = V.as_float_array(data, "data")
    if data.shape != (scan.n_pairs, time.n_bins):
        raise ValueError(f"data: expected shape (n_pairs, n_bins) = {(scan.n_pairs, time.n_bins)}"
                         f", got {tuple(data.shape)}")
    dtype = _resolve_dtype(data, dtype)
    return _backproject(scan, time, data.astype(dtype), grid, bool(falloff), interp,
                        bool(cosines), BACKPROJECT_CHUNK if pair_chunk is None else int(pair_chunk),
                        voxel_chunk)


def backproject(measurement: Measurement, grid: VolumeGrid, *, falloff: bool = True,
                interp: str = "linear", cosines: bool = False, pair_chunk: int | None = None,
                voxel_chunk: int | None = None, dtype=None):
    """Backprojection ``Aᵀ·i``: the exact transpose of :func:`forward` with the same options.

    With ``falloff=False`` this is the paper's alternative backprojection ``(A > 0)ᵀ i``.

    Returns
    -------
    (n_x, n_y, n_z) array
    """
    if not isinstance(measurement, Measurement):
        raise ValueError(
            f"measurement: expected a nlosjax.Measurement, got {type(measurement).__name__}"
        )
    return backproject_data(measurement.scan, measurement.time, measurement.data, grid,
                            falloff=falloff, interp=interp, cosines=cosines,
                            pair_chunk=pair_chunk, voxel_chunk=voxel_chunk, dtype=dtype)


@dataclasses.dataclass(frozen=True)
class Operators:
    """The forward model and backprojection a method runs with.

    :data:`SINGLE_DEVICE` is this module's; a backend supplies sibling implementations of the
    same two operators with the same signatures and results (to rounding), e.g.
    :func:`nlosjax.distributed.pair_operators` for data sharded over pairs. The choice is
    made above the core (:func:`nlosjax.backends.operators_for`), never inside it; frozen and
    hashable, so a jitted solve takes it as a static argument.

    Attributes
    ----------
    forward : callable
        ``forward(scan, time, grid, albedo, **options) -> (n_pairs, n_bins)``, as :func:`forward`.
    backproject_data : callable
        ``backproject_data(scan, time, data, grid, **options) -> (n_x, n_y, n_z)``, as
        :func:`backproject_data`.
    name : str
        What runs them (``info`` reports it).
    psf_windows : callable, optional
        The backprojection of a sampled kernel's PSF windows (``windows`` of
        :func:`nlosjax.gram.psf_stack`); ``None``: the exact voxel-driven one.
    """

    forward: Callable = forward
    backproject_data: Callable = backproject_data
    name: str = "single device"
    psf_windows: Callable | None = None

    def backproject(self, measurement: Measurement, grid: VolumeGrid, **options):
        """``Aᵀ·measurement.data`` with these operators (options as :func:`backproject`)."""
        if not isinstance(measurement, Measurement):
            raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                             f"{type(measurement).__name__}")
        return self.backproject_data(measurement.scan, measurement.time, measurement.data,
                                     grid, **options)

    @property
    def single_device(self) -> bool:
        """Whether the forward model and backprojection are this module's."""
        return (self.forward, self.backproject_data) == (forward, backproject_data)


#: this module's operators, on the device the arrays live on
SINGLE_DEVICE = Operators()
