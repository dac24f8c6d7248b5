"""Slab-decomposed 3-D real FFT on a mesh axis (a distributed FFT with one transpose).

XLA's SPMD partitioner does not split a 3-D FFT whose transformed axis is sharded: it
all-gathers the array and transforms it whole on every device (seen in the compiled HLO on
XLA:CPU, JAX 0.10). Here the transform is decomposed instead:

* forward: the real array is sharded over x, ``(f_x/n, f_y, f_z)`` per device; ``rfft`` over z
  and ``fft`` over y are local; one ``all_to_all`` makes it y-sharded, ``(f_x, f_y/n, f_zh)``;
  ``fft`` over x is local. The spectrum is left **y-sharded** (its global index layout is that
  of :func:`jnp.fft.rfftn`, only the sharding differs).
* inverse: the same steps backwards, ending x-sharded.

``f_x`` and ``f_y`` must divide by the axis size (:func:`fft_shape_for` picks such sizes).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from ..gram import fast_len

__all__ = ["rfftn", "irfftn", "fft_shape_for", "SPATIAL", "SPECTRAL"]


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


def _check(shape, n, axis):
    if shape[0] % n or shape[1] % n:
        raise ValueError(f"fft shape {tuple(shape)}: the first two sizes must divide by the "
                         f"{n} devices of mesh axis {axis!r} (see fft_shape_for)")


@functools.partial(jax.jit, static_argnames=("mesh", "axis"))
def rfftn(x, mesh: Mesh, axis: str):
    """``jnp.fft.rfftn(x)`` of a 3-D real array, distributed over ``axis``; y-sharded output."""
    n = mesh.shape[axis]
    _check(x.shape, n, axis)

    def local(b):
        b = jnp.fft.fft(jnp.fft.rfft(b, axis=2), axis=1)
        b = jax.lax.all_to_all(b, axis, split_axis=1, concat_axis=0, tiled=True)
        return jnp.fft.fft(b, axis=0)

    return jax.shard_map(local, mesh=mesh, in_specs=SPATIAL(axis), out_specs=SPECTRAL(axis),
                         check_vma=False)(x)


@functools.partial(jax.jit, static_argnames=("mesh", "axis", "n_z"))
def irfftn(k, n_z: int, mesh: Mesh, axis: str):
    """``jnp.fft.irfftn(k, s=(f_x, f_y, n_z))`` of a y-sharded spectrum; x-sharded output."""
    n = mesh.shape[axis]
    _check(k.shape, n, axis)

    def local(b):
        b = jnp.fft.ifft(b, axis=0)
        b = jax.lax.all_to_all(b, axis, split_axis=0, concat_axis=1, tiled=True)
        return jnp.fft.irfft(jnp.fft.ifft(b, axis=1), n=n_z, axis=2)

    return jax.shard_map(local, mesh=mesh, in_specs=SPECTRAL(axis), out_specs=SPATIAL(axis),
                         check_vma=False)(k)
