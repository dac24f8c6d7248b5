"""A SPAD / TCSPC measurement model: photon budget, background, timing jitter, Poisson counts,
pile-up (Coates) and its correction.

All arrays are transients ``(..., n_bins)`` with time last; counts are *expected numbers of
detections per bin* over the whole exposure of each pair until they are sampled into integers.
Every random function takes a ``seed`` (an int or a ``numpy.random.Generator``); the same seed
gives the same counts on every platform (numpy's ``Generator`` streams are stable).

Rates in physical units convert as ``counts per bin = rate (1/s) × exposure (s) × bin
duration (s)``, with the bin duration ``bin_width / c`` for a bin width in metres of path.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import ndtr

from ..geometry import TimeAxis

__all__ = [
    "SpadNoise",
    "scale_to_photons",
    "gaussian_kernel",
    "convolve_time",
    "jitter",
    "add_background",
    "poisson",
    "pileup_probabilities",
    "pileup_expected",
    "pileup",
    "coates_correction",
]


def _rng(seed):
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _nonneg(x, name):
    a = np.asarray(x, np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    if np.any(a < 0):
        raise ValueError(f"{name}: expected values >= 0 (expected counts), min {a.min():.4g}")
    return a


def scale_to_photons(data, photons: float) -> np.ndarray:
    """Scale a transient so that it holds ``photons`` expected signal detections in total.

    Parameters
    ----------
    data : (..., n_bins) array
        Clean transient (any positive scale), >= 0.
    photons : float
        Expected number of detected signal photons summed over every pair and bin.

    Returns
    -------
    float64 array of the same shape (expected counts).
    """
    a = _nonneg(data, "data")
    if not float(photons) >= 0:
        raise ValueError(f"photons: expected a photon budget >= 0, got {photons}")
    total = float(a.sum())
    if total <= 0:
        raise ValueError("data: the transient is zero everywhere; nothing to scale (is the "
                         "scene inside the time window?)")
    return a * (float(photons) / total)


def gaussian_kernel(sigma: float, bin_width: float, truncate: float = 4.0):
    """A Gaussian timing-jitter kernel integrated over bins.

    Parameters
    ----------
    sigma : float
        Standard deviation of the jitter (m of path).
    bin_width : float
        Bin width (m of path).
    truncate : float
        Half-length of the kernel in standard deviations.

    Returns
    -------
    kernel : (2M+1,) float64 array
        Tap ``m`` is the probability that a photon is delayed into the bin ``m − M`` away
        (exact integrals of the Gaussian over each bin, renormalised after truncation).
    center : int
        Index ``M`` of zero delay.
    """
    if not float(sigma) > 0 or not float(bin_width) > 0:
        raise ValueError(f"sigma, bin_width: expected positive lengths, got {sigma}, {bin_width}")
    m = max(1, math.ceil(truncate * sigma / bin_width))
    edges = (np.arange(-m, m + 2) - 0.5) * bin_width / sigma
    k = np.diff(ndtr(edges))
    return k / k.sum(), m


def convolve_time(data, kernel, center: int) -> np.ndarray:
    """Linear convolution along time with a kernel whose zero delay is at ``kernel[center]``.

    Direct sum over taps (no FFT), so non-negative inputs stay exactly non-negative; signal
    delayed past the last bin is lost, as in a real time window.

    Parameters
    ----------
    data : (..., n_bins) array
    kernel : (n_taps,) array
    center : int
        Tap of zero delay (taps before it move signal earlier, after it later).

    Returns
    -------
    float64 array of the shape of ``data``.
    """
    a = np.asarray(data, np.float64)
    k = np.asarray(kernel, np.float64).ravel()
    if k.size == 0 or not 0 <= int(center) < k.size:
        raise ValueError(f"center: expected an index into the kernel of {k.size} taps, got "
                         f"{center}")
    n = a.shape[-1]
    out = np.zeros_like(a)
    for m, km in enumerate(k):
        shift = m - int(center)
        if km == 0 or abs(shift) >= n:
            continue
        if shift >= 0:
            out[..., shift:] += km * a[..., : n - shift]
        else:
            out[..., : n + shift] += km * a[..., -shift:]
    return out


def jitter(data, time: TimeAxis, sigma: float | None = None, irf=None,
           irf_center: int | None = None, irf_bin_width: float | None = None) -> np.ndarray:
    """Blur a transient by the timing jitter of the laser and detector.

    Parameters
    ----------
    data : (..., n_bins) array
    time : TimeAxis
    sigma : float, optional
        Gaussian jitter, standard deviation in metres of path (e.g. 30 ps FWHM:
        sigma = 0.030e-9 · c / 2.355 ≈ 3.8 mm).
    irf : (n_taps,) array, optional
        A measured impulse response instead (any scale; normalised to unit sum here).
    irf_center : int, optional
        Tap of zero delay of the IRF; its peak by default.
    irf_bin_width : float, optional
        Sampling interval of the IRF (m of path) when it differs from the time axis; the IRF
        is then resampled (linear interpolation) onto the axis bin width.

    Returns
    -------
    float64 array of the shape of ``data``; the total is kept up to signal pushed out of the
    window.
    """
    if (sigma is None) == (irf is None):
        raise ValueError("jitter: give exactly one of sigma (Gaussian, m of path) or irf")
    w = float(time.bin_width)
    if irf is None:
        k, c = gaussian_kernel(float(sigma), w)
        return convolve_time(data, k, c)
    k = _nonneg(irf, "irf").ravel()
    if k.sum() <= 0:
        raise ValueError("irf: the impulse response is zero everywhere")
    c = int(np.argmax(k)) if irf_center is None else int(irf_center)
    if irf_bin_width is not None and not np.isclose(float(irf_bin_width), w):
        src = (np.arange(k.size) - c) * float(irf_bin_width)
        lo, hi = math.floor(src[0] / w), math.ceil(src[-1] / w)
        dst = np.arange(lo, hi + 1) * w
        k = np.interp(dst, src, k, left=0.0, right=0.0)
        c = -lo
    return convolve_time(data, k / k.sum(), c)


def add_background(lam, dark: float = 0.0, ambient=0.0) -> np.ndarray:
    """Add dark counts and ambient light, both flat in time.

    Parameters
    ----------
    lam : (..., n_bins) array
        Expected signal counts.
    dark : float
        Expected dark counts per bin (the same for every pair).
    ambient : float or (...,) array
        Expected ambient counts per bin, a scalar or one value per pair.
    """
    a = _nonneg(lam, "lam")
    d = float(_nonneg(dark, "dark"))
    amb = _nonneg(ambient, "ambient")
    if amb.ndim:
        if amb.shape != a.shape[:-1]:
            raise ValueError(f"ambient: expected a scalar or shape {a.shape[:-1]} (one per pair), "
                             f"got {amb.shape}")
        amb = amb[..., None]
    return a + d + amb


def poisson(lam, seed=0) -> np.ndarray:
    """Integer Poisson counts of mean ``lam`` (int64, same shape)."""
    return _rng(seed).poisson(_nonneg(lam, "lam")).astype(np.int64)


def _check_pulses(n_pulses):
    if isinstance(n_pulses, bool) or not isinstance(n_pulses, int | np.integer) or n_pulses <= 0:
        raise ValueError(f"n_pulses: expected a positive number of laser pulses, got {n_pulses!r}")
    return int(n_pulses)


def pileup_probabilities(lam, n_pulses: int) -> np.ndarray:
    """Per-pulse detection probability of every bin for a first-photon SPAD (Coates model).

    The expected counts ``lam`` are spread over ``n_pulses`` pulses (``r_k = lam_k / N`` per
    pulse); a SPAD that records at most one photon per pulse detects in bin ``k`` with
    probability ``p_k = exp(−Σ_{i<k} r_i) (1 − exp(−r_k))``.

    Returns
    -------
    (..., n_bins + 1) float64 array
        ``p_0 .. p_{n−1}`` and, last, the probability of no detection in the pulse.
    """
    n = _check_pulses(n_pulses)
    r = _nonneg(lam, "lam") / n
    before = np.cumsum(r, axis=-1) - r
    p = np.exp(-before) * -np.expm1(-r)
    none = np.exp(-np.sum(r, axis=-1, keepdims=True))
    return np.concatenate([p, none], axis=-1)


def pileup_expected(lam, n_pulses: int) -> np.ndarray:
    """Expected detected histogram under pile-up: ``N · p_k`` (the first photons only)."""
    return _check_pulses(n_pulses) * pileup_probabilities(lam, n_pulses)[..., :-1]


def pileup(lam, n_pulses: int, seed=0) -> np.ndarray:
    """Integer counts of a first-photon SPAD over ``n_pulses`` pulses (int64).

    Each pair's histogram is one multinomial draw of ``n_pulses`` pulses over the bins and
    "no detection", with the probabilities of :func:`pileup_probabilities`. At low flux
    (``Σ lam ≪ n_pulses``) this tends to :func:`poisson`.
    """
    n = _check_pulses(n_pulses)
    p = pileup_probabilities(lam, n)
    flat = p.reshape(-1, p.shape[-1])
    flat = flat / flat.sum(axis=-1, keepdims=True)  # guard rounding: rows sum to 1 exactly-ish
    counts = _rng(seed).multinomial(n, flat)[:, :-1]
    return counts.reshape(p.shape[:-1] + (p.shape[-1] - 1,)).astype(np.int64)


def coates_correction(counts, n_pulses: int) -> np.ndarray:
    """Undo pile-up: the Coates estimate of the expected counts per bin.

    ``r̂_k = −ln(1 − h_k / (N − Σ_{i<k} h_i))`` per pulse, returned as ``N · r̂_k`` (the same
    scale as the ``lam`` that :func:`pileup` was given). Exact on :func:`pileup_expected`;
    unbiased to first order on sampled counts. A bin that took every remaining pulse is
    clipped at ``h_k / D_k = 1 − 1/(2 D_k)``; bins after all pulses were used up get 0.

    Parameters
    ----------
    counts : (..., n_bins) array
        Detected histogram (integers or expected values).
    n_pulses : int
    """
    n = _check_pulses(n_pulses)
    h = _nonneg(counts, "counts")
    if np.any(h.sum(axis=-1) > n * (1 + 1e-9)):
        raise ValueError(f"counts: a histogram holds more detections than n_pulses = {n}; a "
                         "first-photon SPAD detects at most once per pulse")
    remaining = n - (np.cumsum(h, axis=-1) - h)
    ok = remaining > 0
    d = np.where(ok, remaining, 1.0)
    ratio = np.minimum(h / d, 1.0 - 0.5 / d)
    return np.where(ok, -n * np.log1p(-ratio), 0.0)


@dataclasses.dataclass(frozen=True)
class SpadNoise:
    """A SPAD measurement model applied to a clean transient.

    Steps, in order: scale to the photon budget, timing jitter (Gaussian or measured IRF), dark
    counts and ambient light, then either Poisson counts or first-photon pile-up over
    ``n_pulses`` pulses (optionally corrected with Coates' estimator).

    Attributes
    ----------
    photons : float or None
        Expected signal detections summed over the whole scan; None keeps the input scale
        (the input is then already in expected counts).
    dark : float
        Expected dark counts per bin and pair.
    ambient : float
        Expected ambient counts per bin and pair.
    jitter_sigma : float or None
        Gaussian jitter, standard deviation (m of path).
    irf : tuple of float or None
        Measured impulse response sampled at the time axis' bin width (instead of the
        Gaussian); zero delay at ``irf_center`` (its peak by default).
    irf_center : int or None
    n_pulses : int or None
        Laser pulses per pair; enables pile-up. None: ideal (Poisson) counting.
    correct_pileup : bool
        Return the Coates-corrected estimate (floats) instead of the raw counts.
    """

    photons: float | None = 1e6
    dark: float = 0.0
    ambient: float = 0.0
    jitter_sigma: float | None = None
    irf: tuple[float, ...] | None = None
    irf_center: int | None = None
    n_pulses: int | None = None
    correct_pileup: bool = False

    def __post_init__(self):
        if self.jitter_sigma is not None and self.irf is not None:
            raise ValueError("SpadNoise: give jitter_sigma or irf, not both")
        if self.correct_pileup and self.n_pulses is None:
            raise ValueError("SpadNoise.correct_pileup: needs n_pulses (pile-up) to correct")
        if self.irf is not None:
            object.__setattr__(self, "irf", tuple(float(v) for v in np.ravel(self.irf)))
        if self.n_pulses is not None:
            _check_pulses(self.n_pulses)

    def expected(self, data, time: TimeAxis) -> np.ndarray:
        """Expected counts per bin before sampling (budget, jitter, background)."""
        lam = _nonneg(data, "data")
        if self.photons is not None:
            lam = scale_to_photons(lam, self.photons)
        if self.jitter_sigma is not None:
            lam = jitter(lam, time, sigma=self.jitter_sigma)
        elif self.irf is not None:
            lam = jitter(lam, time, irf=np.asarray(self.irf), irf_center=self.irf_center)
        return add_background(lam, self.dark, self.ambient)

    def apply(self, data, time: TimeAxis, seed=0) -> np.ndarray:
        """Sample a noisy measurement.

        Returns
        -------
        (..., n_bins) array: int64 counts, or float64 with ``correct_pileup``.
        """
        lam = self.expected(data, time)
        if self.n_pulses is None:
            return poisson(lam, seed)
        counts = pileup(lam, self.n_pulses, seed)
        return coates_correction(counts, self.n_pulses) if self.correct_pileup else counts
