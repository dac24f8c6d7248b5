"""The light-cone kernel ``δ(Δq − |Δ|²)`` on a padded (x, y, q) grid (LCT and fast BP).

Both LCT and the fast backprojection use the fact that on a planar confocal wall the squared
half path ``q = (path/2)² = u + |Δ|²`` (``u = z²``, ``Δ`` the lateral offset between a wall
point and a voxel column) is shift-invariant in ``(x, y, q)``. On a lattice of lateral lags
``m·h + δ`` and a ``q`` ladder of step ``Δq`` the kernel puts, for every lateral lag, unit
weight at the fractional ladder index ``s = |Δ|²/Δq``: either all of it at ``round(s)``
(``"nearest"``, the reference LCT's ``definePsf``) or split ``1 − f``, ``f`` between
``floor(s)`` and ``floor(s) + 1`` (``"linear"``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["lag_values", "fast_len", "lag_split"]


def fast_len(n: int) -> int:
    """The smallest ``2^a 3^b 5^c >= n`` (a length the FFT handles quickly)."""
    n = max(int(n), 1)
    best = 1 << (n - 1).bit_length()
    p5 = 1
    while p5 <= best:
        p35 = p5
        while p35 <= best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def lag_values(n_fft: int, n_pos: int, pitch: float, offset: float) -> np.ndarray:
    """Lateral lag (m) stored at each circular index ``0 .. n_fft-1``.

    Index ``a`` holds lag index ``m = a`` for ``a < n_pos`` and ``m = a − n_fft`` otherwise,
    i.e. non-negative lags up to ``n_pos − 1`` and negative lags down to ``n_pos − n_fft``;
    its value is ``m·pitch + offset``.
    """
    a = np.arange(n_fft)
    m = np.where(a < n_pos, a, a - n_fft)
    return m * pitch + offset


def lag_split(rho2: np.ndarray, dq: float, mode: str):
    """Ladder index and weights of the shift ``rho2 / dq`` for every lateral lag.

    Returns ``(n0, w0, w1)``: weight ``w0`` at index ``n0`` and ``w1`` at ``n0 + 1``
    (``w1 = 0`` for ``"nearest"``).
    """
    s = np.asarray(rho2, np.float64) / dq
    if mode == "nearest":
        n0 = np.floor(s + 0.5).astype(np.int64)
        return n0, np.ones_like(s), np.zeros_like(s)
    n0 = np.floor(s).astype(np.int64)
    f = s - n0
    return n0, 1.0 - f, f
