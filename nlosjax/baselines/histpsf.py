"""PSFs of exhaustive (5-D) scans from histograms of path differences, in seconds.

The Gram column of a voxel ``x`` for a scan of every laser point ``l`` with every sensor
point ``s`` is, at a voxel ``v`` of the kernel window (falloff in the forward model only, the
alternative Gram ``(A>0)ᵀA`` that the sampled kernel calibrates),

    ``psf(v) = Σ_l Σ_s f_l g_s T(α_l + β_s, α'_l + β'_s)``,

with ``α_l = ‖l − x‖``, ``α'_l = ‖l − v‖`` (and ``β`` for the sensors), ``f_l = α_l⁻²``,
``g_s = β_s⁻²``, and ``T`` the overlap of the forward and backward time kernels. The
voxel-driven backprojection spends ``n_l·n_s`` updates on every voxel of a window four times
the volume's size: 31–36 s per PSF for a 16²×16² scan into 32³ on 2 cores, 277 s for the
kernel's nine.

Averaged over the bin phase of ``α_l + β_s``, ``T`` depends on the change in path length
only: ``T = B((δ_l + ε_s)/Δ)`` with ``δ_l = α'_l − α_l``, ``ε_s = β'_s − β_s``, ``Δ`` the bin
width and ``B`` the B-spline of the two time kernels (:mod:`nlosjax.analytic`: the cubic one for
``interp="linear"``, the hat for ``"nearest"``). Then the double sum is a correlation of two
one-dimensional distributions per voxel: the sensors' ``ε_s`` weighted by ``g_s`` are
deposited (linearly) on cells of ``Δ/q``, convolved with ``B``'s taps, and read (linearly) at
every laser's ``−δ_l``: ``n_l + n_s`` operations and a ``4q + 1``-tap convolution per voxel
instead of ``n_l·n_s``. Measured against the exact (voxel-driven) PSFs: 0.6–0.7 % apart on a
16²×16² scan into 32³ at three sample points, 0.7–1.1 s each instead of 31–36 s; 2–3 % on an
8²×8² scan, where the bin phases of 4,096 pairs average less well (the error falls as the
square root of the pair count). No planar wall is assumed.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..analytic import _bspline
from ..geometry import Scan, TimeAxis

__all__ = ["histogram_psfs_apply", "histogram_psf_windows", "MIN_PAIRS", "CELLS_PER_BIN"]

#: The smallest exhaustive scan (pairs) the ``"auto"`` route computes this way: at 4,096
#: pairs the PSFs are 2–3 % from the exact ones, and below it the exact ones cost little
MIN_PAIRS = 4096
#: Histogram cells per time bin at ``oversample=1`` (the linear deposit and read add a
#: variance of ``(Δ/q)²/3`` to the time kernel's ``Δ²/3``: 2 % at ``q = 4``)
CELLS_PER_BIN = 4
_CHUNK_ELEMENTS = 1 << 22  # voxels per step × (cells + points): ~16 MB per float32 array


def histogram_psfs_apply(scan: Scan) -> str | None:
    """Why the histogram PSFs do not apply to this scan, or ``None`` where they do: an
    exhaustive scan (every laser with every sensor). They are the PSFs of the alternative
    Gram without wall cosines, the only ones :func:`nlosjax.gram.psf_stack` asks a backend
    for."""
    if scan.kind != "exhaustive":
        return f"the scan is {scan.kind}, not exhaustive (every laser with every sensor)"
    return None


def histogram_psf_windows(scan: Scan, time: TimeAxis, los, shape, voxel_size, datas, *,
                          z_min: float, interp: str = "linear", oversample: float = 1.0,
                          dtype=None, progress=None, required: bool = False,
                          min_pairs: int = MIN_PAIRS):
    """The PSF windows of a sampled kernel for an exhaustive scan (the ``windows`` backend of
    :func:`nlosjax.gram.psf_stack`), or ``None`` where they do not apply
    (:func:`histogram_psfs_apply`, fewer than ``min_pairs`` pairs, where the exact PSFs
    are cheap and the bin phases average less well, or a time axis that cuts the paths
    through a PSF point). ``required=True`` raises instead.

    Parameters
    ----------
    los : (n, 3) array
        Lower corners of the windows (m); the PSF's voxel is the window's centre voxel.
    shape : (3,) odd ints
        The windows' shape in voxels.
    voxel_size : (3,) array
        Voxel size (m).
    datas
        The PSFs' transients (unused: the histograms need the geometry only).
    z_min : float
        Unused (the caller zeroes the layers behind the wall).
    oversample : float
        Histogram cells per time bin, in units of :data:`CELLS_PER_BIN`.
    progress : callable, optional
        Wraps the loop over windows (a progress bar).

    Returns
    -------
    (n, *shape) array, or None
    """
    del datas, z_min
    h = np.asarray(voxel_size, np.float64)
    shape = tuple(int(k) for k in shape)
    c = np.array(shape) // 2
    points = np.asarray(los, np.float64).reshape(-1, 3) + (c + 0.5) * h
    why = histogram_psfs_apply(scan)
    if why is None and scan.n_pairs < min_pairs:
        why = f"{scan.n_pairs} pairs (fewer than {min_pairs}: the exact PSFs are cheap)"
    if why is None:
        why = _window_misses(scan, time, points)
    if why is not None:
        if required:
            raise ValueError(f"fast_bp=True: the histogram PSFs do not apply: {why}")
        return None
    dtype = jnp.dtype(dtype or jnp.float32)
    w = float(time.bin_width)
    q = max(1, int(round(CELLS_PER_BIN * float(oversample))))
    order = 3 if interp == "linear" else 1
    # every window has one shape about its point: one histogram length for all
    r_max = float(np.linalg.norm(c * h))
    half = int(np.ceil(r_max * q / w)) + 2 * order + 2
    n_cells = 2 * half + 1
    taps = _bspline(np.arange(-order * q, order * q + 1) / q, order)
    n_vox = int(np.prod(shape))
    chunk = int(np.clip(_CHUNK_ELEMENTS // (n_cells + max(scan.laser_points.shape[0],
                                                          scan.sensor_points.shape[0])),
                        64, 8192))
    chunk = min(chunk, n_vox)
    offsets = np.stack(np.meshgrid(*[(np.arange(k) - ck) * hk for k, ck, hk in
                                     zip(shape, c, h, strict=True)], indexing="ij"),
                       -1).reshape(-1, 3)
    n_pad = -(-n_vox // chunk) * chunk
    offsets = np.concatenate([offsets, np.zeros((n_pad - n_vox, 3))]).reshape(-1, chunk, 3)
    run = _window_program(chunk, half, q, tuple(float(t) for t in taps))
    lasers = jnp.asarray(scan.laser_points, dtype)
    sensors = jnp.asarray(scan.sensor_points, dtype)
    offs = jnp.asarray(offsets, dtype)
    it = range(len(points)) if progress is None else progress(range(len(points)))
    out = [run(lasers, sensors, jnp.asarray(points[j], dtype), offs, jnp.asarray(w / q, dtype)
               ).reshape(-1)[:n_vox].reshape(shape) for j in it]
    return jnp.stack(out)


def _window_misses(scan: Scan, time: TimeAxis, points) -> str | None:
    """Why the time axis cuts some pair's path through a PSF point (the exact PSF then lacks
    that pair, the histograms do not), or ``None``. The paths of an exhaustive scan through
    ``x`` span exactly ``[min α + min β, max α + max β]``; a bin of margin for the time
    kernels. (A plan crops the time axis to the bins its grid reaches, which covers them.)"""
    lasers = np.asarray(scan.laser_points, np.float64)
    sensors = np.asarray(scan.sensor_points, np.float64)
    t0, w, n = float(time.t0), float(time.bin_width), int(time.n_bins)
    for x in np.asarray(points, np.float64):
        a = np.linalg.norm(lasers - x[None], axis=1)
        b = np.linalg.norm(sensors - x[None], axis=1)
        first, last = (a.min() + b.min() - t0) / w, (a.max() + b.max() - t0) / w
        if first < 1.0 or last > n - 1.0:
            return (f"the time axis (bins 0…{n}) cuts the paths through the PSF point "
                    f"{np.round(x, 4).tolist()} (bins {first:.1f}…{last:.1f})")
    return None


@functools.cache
def _window_program(chunk: int, half: int, q: int, taps: tuple):
    """The compiled PSF of one window (one program per histogram length and chunk)."""
    n_cells = 2 * half + 1
    n_taps = len(taps)
    reach = n_taps // 2

    @jax.jit
    def run(lasers, sensors, x, offsets, cell):
        dt = lasers.dtype
        k = jnp.asarray(taps, dt)
        alpha = jnp.linalg.norm(lasers - x[None], axis=1)
        beta = jnp.linalg.norm(sensors - x[None], axis=1)
        f, g = 1.0 / alpha**2, 1.0 / beta**2  # the forward model's falloff, one per leg
        rows = jnp.arange(chunk)[:, None]

        def step(offs):
            v = x[None] + offs
            # sensors: ε_s deposited linearly on cells of Δ/q (cell `half` is ε = 0)
            ds = jnp.linalg.norm(v[:, None, :] - sensors[None], axis=-1) - beta[None]
            y = ds / cell + half
            j0 = jnp.clip(jnp.floor(y), 0, n_cells - 2)
            fr = y - j0
            j0 = j0.astype(jnp.int32)
            H = jnp.zeros((chunk, n_cells), dt).at[rows, j0].add(g[None] * (1 - fr))
            H = H.at[rows, j0 + 1].add(g[None] * fr)
            # G[i] = Σ_t B_t H[2·half + t − i]: the laser cell i pairs with sensor cells whose
            # path changes sum to t cells (reversed H, so a correlation becomes shifted slices)
            Hr = jnp.pad(H[:, ::-1], ((0, 0), (reach, reach)))
            G = sum(k[t] * Hr[:, n_taps - 1 - t: n_taps - 1 - t + n_cells]
                    for t in range(n_taps))
            # lasers: read G linearly at δ_l
            dl = jnp.linalg.norm(v[:, None, :] - lasers[None], axis=-1) - alpha[None]
            yl = dl / cell + half
            i0 = jnp.clip(jnp.floor(yl), 0, n_cells - 2)
            fl = yl - i0
            i0 = i0.astype(jnp.int32)
            Gv = (jnp.take_along_axis(G, i0, 1) * (1 - fl)
                  + jnp.take_along_axis(G, i0 + 1, 1) * fl)
            return Gv @ f

        return jax.lax.map(step, offsets)

    return run
