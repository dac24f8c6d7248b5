"""Slab-decomposed 3-D FFTs on a mesh axis (a distributed FFT with one transpose).

XLA's SPMD partitioner does not split a 3-D FFT whose transformed axis is sharded: it
all-gathers the array and transforms it whole on every device (seen in the compiled HLO on
XLA:CPU, JAX 0.10). Here the transform is decomposed instead:

* forward: the real array is sharded over x, ``(f_x/n, f_y, f_z)`` per device; ``rfft`` over z
  and ``fft`` over y are local; one ``all_to_all`` makes it y-sharded, ``(f_x, f_y/n, f_zh)``;
  ``fft`` over x is local. The spectrum is left **y-sharded** (its global index layout is that
  of :func:`jnp.fft.rfftn`, only the sharding differs).
* inverse: the same steps backwards, ending x-sharded.

:func:`rfftn` / :func:`irfftn` (and the complex :func:`fftn` / :func:`ifftn`) take arrays of
the full FFT shape, whose ``f_x`` and ``f_y`` must divide by the axis size
(:func:`fft_shape_for` picks such sizes).

The ``*_local`` functions are the per-device bodies, for use inside :func:`jax.shard_map`;
they also transform **zero-padded** grids without storing the padding in the spatial layout
(the grids of LCT and f-k, :mod:`nlosjax.distributed.baselines`): the spatial block of a
device is ``r`` rows of the *unpadded* array (device ``i`` holds rows ``i·r .. i·r + r − 1``,
rows past the array's end zero), and the zero padding to ``s = (f_x, f_y, f_z)`` is done by
the transforms themselves (``n=`` of each 1-D FFT), after the transpose for x. The spectral
block is ``(f_x, ⌈f_y/n⌉, ·)``: the spectrum's y-rows padded to a multiple of ``n`` (padded
rows zero, dropped again by the inverse). One ``all_to_all`` per transform either way.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from ..gram import fast_len

__all__ = ["rfftn", "irfftn", "fftn", "ifftn", "fft_shape_for", "SPATIAL", "SPECTRAL",
           "spectral_rows", "rfftn_local", "irfftn_local", "fftn_local", "ifftn_local",
           "xy_forward_local", "xy_inverse_local"]


def SPATIAL(axis):
    """PartitionSpec of a real (spatial) array: x-sharded."""
    return P(axis, None, None)


def SPECTRAL(axis):
    """PartitionSpec of a spectrum: y-sharded."""
    return P(None, axis, None)


def fft_shape_for(need, n: int) -> tuple[int, int, int]:
    """Smallest FFT-friendly sizes ≥ ``need`` with the first two divisible by ``n``."""
    out = []
    for i, m in enumerate(need):
        f = fast_len(m)
        if i < 2:
            while f % n:
                f = fast_len(f + 1)
        out.append(f)
    return tuple(out)


def spectral_rows(f_y: int, n: int) -> int:
    """Global y-size of a spectrum in the spectral layout: ``f_y`` rounded up to ``n``."""
    return -(-int(f_y) // int(n)) * int(n)


def _check(shape, n, axis):
    if shape[0] % n or shape[1] % n:
        raise ValueError(f"fft shape {tuple(shape)}: the first two sizes must divide by the "
                         f"{n} devices of mesh axis {axis!r} (see fft_shape_for)")


# ---------------------------------------------------------------------------------------------
# per-device bodies (inside shard_map over ``axis``)
# ---------------------------------------------------------------------------------------------
def _fit_rows(b, m):
    """``b`` with exactly ``m`` rows: cut (the rows cut are zero or unused) or zero-padded."""
    if b.shape[0] >= m:
        return b[:m]
    return jnp.concatenate([b, jnp.zeros((m - b.shape[0],) + b.shape[1:], b.dtype)], axis=0)


def xy_forward_local(b, axis: str, f_x: int, f_y: int):
    """x-block ``(r, n_y, ·)`` (already transformed over z, if at all) → y-block of its 2-D
    spectrum over (x, y) on ``(f_x, f_y)``: ``fft`` over y (zero-padded to ``f_y``), one
    ``all_to_all``, ``fft`` over x (zero-padded, or cut past zero rows, to ``f_x``)."""
    n = jax.lax.axis_size(axis)
    b = jnp.fft.fft(b, n=f_y, axis=1)
    fyp = spectral_rows(f_y, n)
    if fyp != f_y:
        b = jnp.concatenate([b, jnp.zeros((b.shape[0], fyp - f_y) + b.shape[2:], b.dtype)],
                            axis=1)
    b = jax.lax.all_to_all(b, axis, split_axis=1, concat_axis=0, tiled=True)
    return jnp.fft.fft(b, n=f_x, axis=0)


def xy_inverse_local(k, axis: str, f_y: int, rows: int, n_y: int | None = None):
    """Inverse of :func:`xy_forward_local`: y-block ``(f_x, ⌈f_y/n⌉, ·)`` → x-block of ``rows``
    rows (device ``i``: global rows ``i·rows ..``) and the first ``n_y`` (default ``f_y``)
    y-rows of the inverse 2-D transform (still a spectrum over z)."""
    n = jax.lax.axis_size(axis)
    b = _fit_rows(jnp.fft.ifft(k, axis=0), n * rows)
    b = jax.lax.all_to_all(b, axis, split_axis=0, concat_axis=1, tiled=True)
    b = jnp.fft.ifft(b[:, :f_y], axis=1)
    return b if n_y is None or n_y == f_y else b[:, :n_y]


def rfftn_local(b, axis: str, s=None):
    """Per-device :func:`rfftn` of the zero-padded grid ``s`` (default: ``b``'s block is the
    whole x-slab of an unpadded grid, ``s = (n·r, n_y, n_z)``)."""
    n = jax.lax.axis_size(axis)
    f_x, f_y, f_z = (b.shape[0] * n,) + b.shape[1:] if s is None else s
    return xy_forward_local(jnp.fft.rfft(b, n=f_z, axis=2), axis, f_x, f_y)


def irfftn_local(k, axis: str, s, rows: int | None = None, out_yz=None):
    """Per-device :func:`irfftn` on the grid ``s``: x-block of ``rows`` rows (default
    ``f_x/n``), cropped to ``out_yz = (n_y, n_z)`` (default ``(f_y, f_z)``)."""
    n = jax.lax.axis_size(axis)
    f_x, f_y, f_z = s
    rows = f_x // n if rows is None else rows
    n_y, n_z = (f_y, f_z) if out_yz is None else out_yz
    b = jnp.fft.irfft(xy_inverse_local(k, axis, f_y, rows, n_y), n=f_z, axis=2)
    return b if n_z == f_z else b[..., :n_z]


def fftn_local(b, axis: str, s=None):
    """Per-device :func:`fftn` (complex) of the zero-padded grid ``s``; see
    :func:`rfftn_local`."""
    n = jax.lax.axis_size(axis)
    f_x, f_y, f_z = (b.shape[0] * n,) + b.shape[1:] if s is None else s
    return xy_forward_local(jnp.fft.fft(b, n=f_z, axis=2), axis, f_x, f_y)


def ifftn_local(k, axis: str, s, rows: int | None = None, out_yz=None):
    """Per-device :func:`ifftn` (complex); see :func:`irfftn_local`."""
    n = jax.lax.axis_size(axis)
    f_x, f_y, f_z = s
    rows = f_x // n if rows is None else rows
    n_y, n_z = (f_y, f_z) if out_yz is None else out_yz
    b = jnp.fft.ifft(xy_inverse_local(k, axis, f_y, rows, n_y), n=f_z, axis=2)
    return b if n_z == f_z else b[..., :n_z]


# ---------------------------------------------------------------------------------------------
# global-view transforms (full FFT shape, f_x and f_y divisible by the axis size)
# ---------------------------------------------------------------------------------------------
def _smap(f, mesh, in_spec, out_spec, x):
    return jax.shard_map(f, mesh=mesh, in_specs=in_spec, out_specs=out_spec,
                         check_vma=False)(x)


@functools.partial(jax.jit, static_argnames=("mesh", "axis"))
def rfftn(x, mesh: Mesh, axis: str):
    """``jnp.fft.rfftn(x)`` of a 3-D real array, distributed over ``axis``; y-sharded output."""
    _check(x.shape, mesh.shape[axis], axis)
    return _smap(lambda b: rfftn_local(b, axis), mesh, SPATIAL(axis), SPECTRAL(axis), x)


@functools.partial(jax.jit, static_argnames=("mesh", "axis", "n_z"))
def irfftn(k, n_z: int, mesh: Mesh, axis: str):
    """``jnp.fft.irfftn(k, s=(f_x, f_y, n_z))`` of a y-sharded spectrum; x-sharded output."""
    _check(k.shape, mesh.shape[axis], axis)
    s = (k.shape[0], k.shape[1], n_z)
    return _smap(lambda b: irfftn_local(b, axis, s), mesh, SPECTRAL(axis), SPATIAL(axis), k)


@functools.partial(jax.jit, static_argnames=("mesh", "axis"))
def fftn(x, mesh: Mesh, axis: str):
    """``jnp.fft.fftn(x)`` of a 3-D array (complex output), x-sharded in, y-sharded out."""
    _check(x.shape, mesh.shape[axis], axis)
    return _smap(lambda b: fftn_local(b, axis), mesh, SPATIAL(axis), SPECTRAL(axis), x)


@functools.partial(jax.jit, static_argnames=("mesh", "axis"))
def ifftn(k, mesh: Mesh, axis: str):
    """``jnp.fft.ifftn(k)`` of a y-sharded 3-D spectrum; x-sharded (complex) output."""
    _check(k.shape, mesh.shape[axis], axis)
    return _smap(lambda b: ifftn_local(b, axis, k.shape), mesh, SPECTRAL(axis), SPATIAL(axis),
                 k)
