"""Filters for filtered backprojection (named filters, never called adjoints).

All filters return the *negated* second-derivative response, so that a bright object in the
backprojection stays positive after filtering (the convention of NLOS FBP codes); pass
``negate=False`` for the signed operator of paper Eq. 8. Boundaries are zero-padded and the
output has the input's shape.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import _validate as V
from .geometry import VolumeGrid

__all__ = ["FILTERS", "laplacian", "depth_second_difference", "laplacian_of_gaussian",
           "apply_filter", "check_sigma"]


def _check_volume(vol):
    vol = V.as_float_array(vol, "volume")
    if vol.ndim != 3:
        raise ValueError(f"volume: expected a 3-D array (n_x, n_y, n_z), got shape "
                         f"{tuple(vol.shape)}")
    return vol


def laplacian(vol, grid: VolumeGrid | None = None, *, negate: bool = True):
    """3-D 7-point discrete Laplacian (paper Eq. 8).

    Without ``grid`` the stencil is in voxel units (the scale-less filter the paper criticises,
    as used by classic FBP); with ``grid`` each axis is divided by its voxel size squared (1/m²).
    """
    vol = _check_volume(vol)
    p = jnp.pad(vol, 1)
    h = (jnp.ones(3, vol.dtype) if grid is None else grid.voxel_size.astype(vol.dtype))
    c = p[1:-1, 1:-1, 1:-1]
    out = ((p[2:, 1:-1, 1:-1] + p[:-2, 1:-1, 1:-1] - 2 * c) / h[0] ** 2
           + (p[1:-1, 2:, 1:-1] + p[1:-1, :-2, 1:-1] - 2 * c) / h[1] ** 2
           + (p[1:-1, 1:-1, 2:] + p[1:-1, 1:-1, :-2] - 2 * c) / h[2] ** 2)
    return -out if negate else out


def depth_second_difference(vol, grid: VolumeGrid | None = None, *, negate: bool = True):
    """Second difference along depth only (the conv_nlos seed code's filter).

    In voxel units without ``grid``, in 1/m² with it.
    """
    vol = _check_volume(vol)
    p = jnp.pad(vol, ((0, 0), (0, 0), (1, 1)))
    out = p[:, :, 2:] + p[:, :, :-2] - 2 * p[:, :, 1:-1]
    if grid is not None:
        out = out / grid.voxel_size[2].astype(vol.dtype) ** 2
    return -out if negate else out


def _gauss_kernels(sigma_vox: float, dtype):
    """Sampled Gaussian (sum 1) and its second derivative (zero mean), in voxel units."""
    r = max(1, int(np.ceil(4.0 * sigma_vox)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma_vox) ** 2)
    g /= g.sum()
    g2 = (x**2 / sigma_vox**4 - 1.0 / sigma_vox**2) * g
    g2 -= g2.mean()  # a second derivative kills constants ...
    g2 /= np.sum(g2 * x**2 / 2)  # ... and maps x²/2 to 1, exactly on the sampled grid
    return jnp.asarray(g, dtype), jnp.asarray(g2, dtype)


def _conv_axis(vol, k, axis):
    """Zero-padded 'same' convolution of ``vol`` with 1-D kernel ``k`` along ``axis``."""
    r = (k.shape[0] - 1) // 2
    pad = [(0, 0)] * 3
    pad[axis] = (r, r)
    p = jnp.pad(vol, pad)
    n = vol.shape[axis]
    out = 0.0
    for i in range(k.shape[0]):
        sl = [slice(None)] * 3
        sl[axis] = slice(i, i + n)
        out = out + k[k.shape[0] - 1 - i] * p[tuple(sl)]
    return out


def check_sigma(sigma) -> float:
    """``sigma`` as a float, or a ValueError naming it unless it is a positive scale (m)."""
    sigma = float(sigma)
    if not np.isfinite(sigma) or sigma <= 0:
        raise ValueError(f"sigma: expected a positive scale in metres, got {sigma}")
    return sigma


def laplacian_of_gaussian(vol, grid: VolumeGrid, sigma: float, *, negate: bool = True):
    """Laplacian of Gaussian with scale ``sigma`` in **metres** (result in 1/m² units).

    The Gaussian is sampled per axis at the grid's voxel size, so the filtered volume
    approximates the continuous LoG of the scene and does not change with voxel size (the flaw
    of the scale-less Laplacian that the paper points out in §4.1).
    """
    vol = _check_volume(vol)
    if not isinstance(grid, VolumeGrid):
        raise ValueError("grid: laplacian_of_gaussian needs the VolumeGrid to convert sigma "
                         "(metres) to voxels")
    if vol.shape != grid.shape:
        raise ValueError(f"volume: shape {tuple(vol.shape)} does not match grid.shape {grid.shape}")
    sigma = check_sigma(sigma)
    h = np.asarray(grid.voxel_size, dtype=np.float64)
    gs, g2s = zip(*(_gauss_kernels(sigma / h[a], vol.dtype) for a in range(3)), strict=True)
    smooth = [_conv_axis, _conv_axis, _conv_axis]
    out = 0.0
    for a in range(3):
        term = vol
        for b in range(3):
            term = smooth[b](term, g2s[b] if a == b else gs[b], b)
        out = out + term / h[a] ** 2
    return -out if negate else out


FILTERS = {
    "laplacian": laplacian,
    "depth": depth_second_difference,
    "log": laplacian_of_gaussian,
}


def apply_filter(name: str, vol, grid: VolumeGrid, **options):
    """Apply a named FBP filter: ``"laplacian"``, ``"depth"`` or ``"log"`` (needs ``sigma``)."""
    if name not in FILTERS:
        raise ValueError(f"filter: expected one of {sorted(FILTERS)}, got {name!r}")
    if name == "log":
        if "sigma" not in options:
            raise ValueError("sigma: the 'log' filter needs a scale sigma in metres")
        return laplacian_of_gaussian(vol, grid, options.pop("sigma"), **options)
    if options.pop("physical_units", False):
        return FILTERS[name](vol, grid, **options)
    return FILTERS[name](vol, **options)
