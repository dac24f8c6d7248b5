"""Phasor-field reconstruction (Liu et al., Nature 2019) by fast Rayleigh–Sommerfeld
diffraction (Liu, Bauer & Velten et al., Nat. Commun. 2020).

Each pair's transient is filtered by a *virtual illumination wave* — a carrier of wavelength
``λ`` (m of path) under a Gaussian envelope of ``σ = cycles·λ/6`` (so ``±3σ`` holds ``cycles``
periods, tal's convention)::

    P(p, τ) = (H(p, ·) ⋆ φ)(τ),    φ(τ) = exp(2πiτ/λ) · exp(−τ²/(2σ²)),

and the image is the magnitude of the *phasor field* at every voxel ``v``, the filtered
transients read at the voxel's path and summed over the pairs::

    u(v) = Σ_p a_p(v) · P(p, |v − l_p| + |v − s_p|).

In frequency (cycles per metre of path) the filter keeps the band ``f_c ± 3σ_f`` around
``f_c = 1/λ`` (``σ_f = 1/(2πσ)``), weighted by the envelope's spectrum; each frequency ``f`` of
the band is a monochromatic wave on the relay wall and ``u`` their sum at the voxel's focusing
time. The time origin of the bins (any ``t0``) enters as the exact phase ``exp(−2πif·t0)``, so
the result is differentiable in ``t0``.

Two ways to compute ``u`` (``propagation=``):

* ``"rsd"`` — the sensors lie on an evenly spaced planar lattice (any order, inferred from the
  points): per frequency the sum over the sensors is a 2D convolution over the wall with the
  Rayleigh–Sommerfeld kernel, computed for every depth plane of the grid by the *band-limited
  angular spectrum* (Matsushima & Shimobaba, Opt. Express 2009) on a ``2N``-padded lattice —
  ``O(n_f · n_z · N² log N)``. Confocal scans propagate one field at twice the wavenumber (the
  path is ``2r``); exhaustive (5D) and single-laser scans propagate each laser's sensor field
  and multiply by the laser leg's phase ``exp(2πif|v − l|)``. The RSD kernel's spreading and
  obliquity, normalised per plane, make the pair weight ``a_p = cos²θ_s (1 + i/(k r_s))`` with
  ``cos θ_s = z/r_s`` the sensor leg's obliquity. The lateral samples are the lattice nodes,
  resampled bilinearly onto the grid's columns (the lateral resolution is the scan pitch, as
  for LCT and f-k).
* ``"backprojection"`` — any scan (jittered points, arbitrary pairs, a curved wall): the
  complex filtered transients backprojected by the exact voxel-driven operator
  (:func:`nlosjax.operators.backproject_data`, falloff off, linear in time): ``a_p = 1``.

``"auto"`` (the default) takes ``"rsd"`` where it applies and says why not otherwise. The
default wavelength (:func:`default_wavelength`) is tied to the scan pitch: ``λ = 4·pitch`` for
confocal scans and ``2·pitch`` for one laser put the wall field's central period at two pitches
(the spatial Nyquist rate; the confocal round trip doubles the phase), and exhaustive scans of
several lasers take one pitch (the laser sum averages out what each sensor field aliases);
``pitch`` is the coarser of the sensor and laser spacings.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import Scan, TimeAxis, VolumeGrid
from ..lattice import find_lattice
from ..measurement import Measurement
from ..options import MethodOptions
from ..reconstruction import register_method
from ._lattice import ConfocalLattice, grid_axes_np, lateral_resample, resolve_dtype

__all__ = ["phasor", "phasor_setup", "PhasorSetup", "virtual_wave", "virtual_wave_band",
           "rsd_propagate", "default_wavelength", "PROPAGATIONS", "OUTPUTS"]

PROPAGATIONS = ("auto", "rsd", "backprojection")
OUTPUTS = ("magnitude", "intensity", "complex")
DEFAULT_CYCLES = 4.0
_N_SIGMA = 3.0  # the band kept: f_c ± 3σ_f (tal's choice; the envelope there is e^{-4.5})
_CHUNK_BYTES = 64 * 2**20  # per-chunk working set of the non-confocal RSD (lasers × planes)


# ---------------------------------------------------------------------------------------------
# the virtual wave
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Band:
    """The frequencies of the virtual wave kept, on the padded time axis.

    Attributes
    ----------
    n_pad : int
        Length of the zero-padded time axis (the frequencies' period is ``n_pad·w``: longer
        than the window plus the envelope, so no path reads the data wrapped around).
    lo, hi : int
        The band is the rfft bins ``lo .. hi - 1`` of the padded axis.
    freqs : (n_f,) float64
        Their frequencies (cycles per metre of path).
    weights : (n_f,) float64
        ``Δf · φ̂(f)``, the envelope's spectrum ``√(2π)σ·exp(−2π²σ²(f − f_c)²)`` times the
        frequency step: the discrete form of ``∫ df``.
    """

    n_pad: int
    lo: int
    hi: int
    freqs: np.ndarray
    weights: np.ndarray

    @property
    def n_f(self) -> int:
        return self.hi - self.lo


def _check_wave(wavelength, cycles):
    lam, cyc = float(wavelength), float(cycles)
    if not (math.isfinite(lam) and lam > 0):
        raise ValueError(f"wavelength: expected a positive length in metres of path, got "
                         f"{wavelength!r}")
    if not (math.isfinite(cyc) and cyc > 0):
        raise ValueError(f"cycles: expected a positive number of carrier periods, got "
                         f"{cycles!r}")
    return lam, cyc


def virtual_wave_band(time: TimeAxis, wavelength: float, cycles: float = DEFAULT_CYCLES
                      ) -> Band:
    """The frequency band of the virtual wave on ``time``'s bins (host side).

    Raises
    ------
    ValueError
        Naming ``wavelength`` when its band reaches the bins' Nyquist frequency (a carrier
        shorter than about four bins cannot be sampled) or holds no frequency.
    """
    from scipy.fft import next_fast_len

    lam, cyc = _check_wave(wavelength, cycles)
    w, n_t = float(time.bin_width), int(time.n_bins)
    sigma = cyc * lam / 6.0
    sig_f = 1.0 / (2 * np.pi * sigma)
    fc = 1.0 / lam
    f_top = fc + _N_SIGMA * sig_f
    if f_top >= 0.5 / w:
        lam_min = (1 + _N_SIGMA * 6 / (2 * np.pi * cyc)) * 2 * w  # f_top = Nyquist
        raise ValueError(f"wavelength: the virtual wave's band reaches {f_top:.4g} cycles/m, "
                         f"above the bins' Nyquist frequency {0.5 / w:.4g} (bin width {w:.4g} m "
                         f"of path); take wavelength >= {lam_min:.4g} m or more cycles")
    n_pad = int(next_fast_len(n_t + int(np.ceil(2 * _N_SIGMA * sigma / w)) + 1, real=True))
    df = 1.0 / (n_pad * w)
    lo = max(1, int(np.ceil((fc - _N_SIGMA * sig_f) / df)))
    hi = int(np.floor(f_top / df)) + 1
    if hi <= lo:
        raise ValueError(f"wavelength: the virtual wave (λ = {lam:.4g} m, {cyc:g} cycles) keeps "
                         f"no frequency of the {n_t}-bin window")
    f = np.arange(lo, hi) * df
    weights = df * np.sqrt(2 * np.pi) * sigma * np.exp(-2 * np.pi**2 * sigma**2 * (f - fc) ** 2)
    return Band(n_pad, lo, hi, f, weights)


def _spectrum(data, band: Band, dt):
    """``Δf φ̂(f) · Σ_k d_k e^{−2πif·k·w}`` for every frequency of the band: ``(…, n_f)``
    complex (the phase of the bins' time origin is applied by the caller)."""
    X = jnp.fft.rfft(data.astype(dt), n=band.n_pad, axis=-1)[..., band.lo:band.hi]
    return X * _last_axis(jnp.asarray(band.weights, X.dtype), X.ndim)


def _last_axis(v, ndim):
    """A 1-D array laid along the last of ``ndim`` axes (explicit broadcasting)."""
    return v.reshape((1,) * (ndim - 1) + v.shape)


def virtual_wave(data, time: TimeAxis, wavelength: float, cycles: float = DEFAULT_CYCLES):
    """The transients filtered by the virtual wave, read at the bin centres.

    Parameters
    ----------
    data : (..., n_bins) array
        Transients on ``time``'s bins (counts per bin).
    time : TimeAxis
    wavelength : float
        Carrier wavelength ``λ`` (m of path).
    cycles : float
        Carrier periods within the envelope's ``±3σ`` (``σ = cycles·λ/6``).

    Returns
    -------
    (..., n_bins) complex array
        ``P(τ_k) = Σ_k' d_k' φ(τ_k − τ_k')`` (module docstring), within the band's
        truncation (``e^{−4.5}`` of the envelope's spectrum).
    """
    band = virtual_wave_band(time, wavelength, cycles)
    dt = jnp.float64 if jnp.asarray(data).dtype == jnp.float64 else jnp.float32
    return _filtered(jnp.asarray(data), band, dt)


def _filtered(data, band: Band, dt):
    X = _spectrum(data, band, dt)
    full = jnp.zeros(X.shape[:-1] + (band.n_pad,), X.dtype).at[..., band.lo:band.hi].set(X)
    # the e^{±2πif·w/2} of the bin centres cancel between the transform and its inverse
    return (jnp.fft.ifft(full, axis=-1) * band.n_pad)[..., :data.shape[-1]]


# ---------------------------------------------------------------------------------------------
# Rayleigh–Sommerfeld propagation (band-limited angular spectrum)
# ---------------------------------------------------------------------------------------------
def _transfer(nu, fx, fy, z, pad, pitch):
    """The band-limited angular-spectrum transfer function ``(n_ν, P, Q)`` of distance ``z``
    for the waves of ``nu`` cycles/m (first Rayleigh–Sommerfeld solution): ``exp(2πiz·f_z)``
    with ``f_z = √(ν² − f_x² − f_y²)``, zero for evanescent waves and beyond Matsushima's
    limit ``|f_x| ≤ ν / √((2z/(P·dx))² + 1)`` where the sampled chirp would alias."""
    nu = nu[:, None, None]
    arg = nu**2 - fx[None, :, None] ** 2 - fy[None, None, :] ** 2
    lim_x = nu / jnp.sqrt((2 * z / (pad[0] * pitch[0])) ** 2 + 1)
    lim_y = nu / jnp.sqrt((2 * z / (pad[1] * pitch[1])) ** 2 + 1)
    keep = (arg > 0) & (jnp.abs(fx)[None, :, None] <= lim_x) & (
        jnp.abs(fy)[None, None, :] <= lim_y)
    phase = 2 * np.pi * z * jnp.sqrt(jnp.where(keep, arg, 0.0))
    return jnp.where(keep, jax.lax.complex(jnp.cos(phase), jnp.sin(phase)), 0.0)


def _freq_axes(pad, pitch, dt):
    return (jnp.asarray(np.fft.fftfreq(pad[0], pitch[0]), dt),
            jnp.asarray(np.fft.fftfreq(pad[1], pitch[1]), dt))


def rsd_propagate(field, pitch, wavelength, z):
    """Propagate a monochromatic field on a wall lattice a distance ``z`` (first
    Rayleigh–Sommerfeld integral, band-limited angular spectrum on a 2N-padded lattice).

    Parameters
    ----------
    field : (..., n_x, n_y) complex array
        The field on the lattice nodes (as a density: the integral over the wall is
        ``Σ field · dx·dy``).
    pitch : (dx, dy)
        Lattice spacing (m).
    wavelength : float
        Wavelength (m).
    z : float
        Distance (m) from the wall plane, > 0.

    Returns
    -------
    (..., n_x, n_y) complex array
        ``U(x, y, z) = ∫∫ field(x', y') h(x − x', y − y', z) dx'dy'`` on the same nodes, with
        ``h = z/(2π r²) (1/r − ik) e^{ikr}``.
    """
    field = jnp.asarray(field)
    n = field.shape[-2:]
    pad = (2 * n[0], 2 * n[1])
    cdt = jnp.complex128 if field.dtype in (jnp.float64, jnp.complex128) else jnp.complex64
    rdt = jnp.float64 if cdt == jnp.complex128 else jnp.float32
    fx, fy = _freq_axes(pad, pitch, rdt)
    H = _transfer(jnp.asarray([1.0 / float(wavelength)], rdt), fx, fy, jnp.asarray(z, rdt),
                  pad, pitch)[0]
    F = jnp.fft.fft2(field.astype(cdt), s=pad)
    return jnp.fft.ifft2(F * H)[..., :n[0], :n[1]]


# ---------------------------------------------------------------------------------------------
# the plan of a run (host side, no data)
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class PhasorSetup:
    """Everything a phasor run needs but the data (host side; :mod:`nlosjax.planning` keeps it).

    Setups compare and hash by value (their geometry, band and options), so a jitted run is
    reused for another capture of the same setup."""

    propagation: str  # "rsd" or "backprojection"
    reason: str
    kind: str  # the scan's kind
    grid: VolumeGrid
    dt: object
    band: Band
    bin_width: float
    wavelength: float
    cycles: float
    pitch: float
    output: str
    lat: ConfocalLattice | None = None  # the sensor lattice (rsd)
    depths: np.ndarray | None = None  # grid depths from the wall plane (rsd)
    lasers: np.ndarray | None = None  # (n_l, 3) laser points (non-confocal rsd)
    laser_chunk: int = 1

    @property
    def cdt(self):
        return jnp.complex128 if self.dt == jnp.float64 else jnp.complex64

    def _key(self):
        def tup(a):
            return None if a is None else tuple(np.asarray(a, np.float64).ravel().tolist())

        g = self.grid
        return (self.propagation, self.kind, tup(g.lo), tup(g.hi), tuple(g.shape),
                str(jnp.dtype(self.dt)), self.band.n_pad, self.band.lo, self.band.hi,
                tup(self.band.weights), self.bin_width, self.wavelength, self.cycles,
                self.output, self.lat, tup(self.depths), tup(self.lasers), self.laser_chunk)

    def __eq__(self, other):
        return isinstance(other, PhasorSetup) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    @property
    def pad(self):
        return (2 * self.lat.shape[0], 2 * self.lat.shape[1])

    @property
    def nu(self):
        """Spatial frequency of each band frequency's wave on the wall (cycles/m): twice the
        path frequency for confocal scans (their path is the round trip ``2r``)."""
        return self.band.freqs * (2.0 if self.kind == "confocal" else 1.0)

    def info(self) -> dict:
        b = self.band
        out = {"propagation": self.propagation, "propagation_reason": self.reason,
               "wavelength_m": self.wavelength, "cycles": self.cycles,
               "envelope_sigma_m": self.cycles * self.wavelength / 6.0,
               "pitch_m": self.pitch, "n_frequencies": b.n_f,
               "band_cycles_per_m": (float(b.freqs[0]), float(b.freqs[-1])),
               "time_padded_bins": b.n_pad, "output": self.output}
        if self.propagation == "rsd":
            out.update(lattice_shape=tuple(self.lat.shape), fft_shape=self.pad)
        return out


def _pitch_of(points) -> float:
    """Median nearest-neighbour spacing (m) of wall points (their lattice pitch if any)."""
    p = np.asarray(points, np.float64)
    if len(p) < 2:
        return 0.0
    lat = find_lattice(p)
    if lat is not None:
        return float(max(lat.pitch))
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p).query(p, k=2)
    return float(np.median(d[:, 1]))


def default_wavelength(scan: Scan, time: TimeAxis | None = None,
                       cycles: float = DEFAULT_CYCLES) -> tuple[float, float, str]:
    """``(λ, pitch, why)``: the default carrier wavelength (m of path) for ``scan``, the pitch
    it is tied to, and the rule applied (module docstring).

    ``4·pitch`` for confocal scans (the round trip doubles the wall field's phase: its central
    period is then two pitches), ``2·pitch`` for a single laser or arbitrary pairs,
    ``1·pitch`` for exhaustive scans of several lasers, whose sum over the lasers averages out
    what each sensor field aliases (measured on a simulated 8²×8² letter scene: MIP IoU 0.37
    at one pitch, 0.33 at two, plain bp 0.35). Raised to the shortest wavelength the bins can
    carry when ``time`` is given.
    """
    pitch = _pitch_of(scan.sensor_points)
    n_l = int(scan.laser_points.shape[0]) if scan.kind != "confocal" else 0
    if n_l > 1:
        pitch = max(pitch, _pitch_of(scan.laser_points))
    if not pitch > 0:
        raise ValueError("wavelength: the scan has a single point, so no pitch to tie the "
                         "default to; pass wavelength= (m of path)")
    factor, rule = ((4.0, "4 × pitch (confocal)") if scan.kind == "confocal" else
                    (1.0, "1 × pitch (exhaustive)") if scan.kind == "exhaustive" and n_l > 1
                    else (2.0, "2 × pitch (one laser or arbitrary pairs)"))
    lam = factor * pitch
    if time is not None:
        # the band's top (f_c + 3σ_f) below 0.9 × the bins' Nyquist rate
        lam_min = (1 + _N_SIGMA * 6 / (2 * np.pi * float(cycles))) * 2 * float(
            time.bin_width) / 0.9
        if lam < lam_min:
            lam, rule = lam_min, rule + f", raised to {lam_min:.4g} m: the bins' shortest"
    return lam, pitch, rule


def _rsd_problem(scan: Scan, grid: VolumeGrid):
    """``(lattice, why_not)``: the sensor lattice for RSD, or the reason it does not apply."""
    if scan.kind == "pairs":
        return None, "the scan is arbitrary pairs (RSD needs a laser × sensor-lattice scan)"
    lat = find_lattice(scan.sensor_points)
    if lat is None:
        return None, "the sensor points form no planar lattice"
    if not all(lat.uniform):
        return None, "the sensor lattice is not evenly spaced"
    if float(np.asarray(grid.lo)[2]) <= lat.z_wall:
        return None, "the grid reaches the wall plane (RSD propagates to depths in front of it)"
    order = None if lat.is_identity else tuple(int(i) for i in lat.order)
    return ConfocalLattice(lat.shape, lat.origin, lat.pitch, lat.z_wall, order), None


def phasor_setup(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, wavelength=None,
                 cycles=DEFAULT_CYCLES, propagation="auto", output="magnitude",
                 dtype=None) -> PhasorSetup:
    """Check the options and prepare a phasor run (no data needed).

    Raises
    ------
    ValueError
        Naming the option or the scan points when a choice cannot be honoured.
    """
    if propagation not in PROPAGATIONS:
        raise ValueError(f"propagation: expected one of {PROPAGATIONS}, got {propagation!r}")
    if output not in OUTPUTS:
        raise ValueError(f"output: expected one of {OUTPUTS}, got {output!r}")
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
    dt = resolve_dtype(None, dtype)
    if wavelength is None:
        _check_wave(1.0, cycles)
        wavelength, pitch, rule = default_wavelength(scan, time, float(cycles))
        why_lam = f"default {rule}"
    else:
        pitch = _pitch_of(scan.sensor_points)
        why_lam = "asked for"
    lam, cyc = _check_wave(wavelength, cycles)
    band = virtual_wave_band(time, lam, cyc)
    common = dict(kind=scan.kind, grid=grid, dt=dt, band=band,
                  bin_width=float(time.bin_width), wavelength=lam, cycles=cyc, pitch=pitch,
                  output=output)
    lat, why = (None, "asked for (propagation='backprojection')") if (
        propagation == "backprojection") else _rsd_problem(scan, grid)
    if lat is None:
        if propagation == "rsd":
            raise ValueError(f"measurement.scan.sensor_points: propagation='rsd' does not "
                             f"apply: {why}; use propagation='backprojection' (any scan)")
        reason = why if propagation == "backprojection" else (
            f"exact voxel-driven backprojection of the filtered transients: {why}")
        return PhasorSetup("backprojection", f"{reason} (wavelength {why_lam})", **common)
    depths = grid_axes_np(grid)[2] - lat.z_wall
    lasers = None
    chunk = 1
    if scan.kind != "confocal":
        lasers = np.asarray(scan.laser_points, np.float64)
        per_laser = band.n_f * (2 * lat.shape[0]) * (2 * lat.shape[1]) * 16
        chunk = int(max(1, min(len(lasers), _CHUNK_BYTES // per_laser)))
    reason = ("sensors on an evenly spaced planar lattice "
              f"{lat.shape[0]}×{lat.shape[1]}: Rayleigh–Sommerfeld diffraction by FFTs over "
              f"the wall (wavelength {why_lam})")
    return PhasorSetup("rsd", reason, lat=lat, depths=depths, lasers=lasers, laser_chunk=chunk,
                       **common)


# ---------------------------------------------------------------------------------------------
# the run (JAX; pure in the data, t0 and — on the backprojection path — the scan points)
# ---------------------------------------------------------------------------------------------
def _t0_phase(st: PhasorSetup, t0):
    """``e^{−2πif(t0 + w/2)}``: bin k's centre sits at ``t0 + (k + ½)w``."""
    f = jnp.asarray(st.band.freqs, st.dt)
    ph = -2 * np.pi * f * (jnp.asarray(t0, st.dt) + st.bin_width / 2)
    return jax.lax.complex(jnp.cos(ph), jnp.sin(ph))


def _normalisation(st: PhasorSetup):
    """Per frequency ``i/(ν·dx·dy)``: the RSD kernel's ``−ik/(2π)·dA`` divided out, so a sensor
    adds its filtered transient times ``cos θ/r`` (times ``z`` per plane: ``cos²θ``)."""
    dA = st.lat.pitch[0] * st.lat.pitch[1]
    return jnp.asarray(1j / (st.nu * dA), st.cdt)


def _rsd_confocal(st: PhasorSetup, X):
    """``X`` (n_x, n_y, n_f) spectral field on the lattice → ``u`` (n_x, n_y, n_z)."""
    n, pad = st.lat.shape, st.pad
    F = jnp.fft.fft2(jnp.moveaxis(X, -1, 0), s=pad)  # (n_f, P, Q)
    U = _planes(st, F.reshape(F.shape[0], -1))  # (n_z, P·Q)
    u = jnp.fft.ifft2(U.reshape((-1,) + pad))[:, :n[0], :n[1]]
    u = u * jnp.asarray(st.depths, st.dt)[:, None, None]
    return jnp.moveaxis(u, 0, -1)


def _plane_constants(st: PhasorSetup):
    """``(T0, S, cut)``, each ``(n_f, P·Q)``: the transfer function of the first plane, the
    one-plane step ``e^{2πiΔz·f_z}``, and the number of planes each wave is kept for
    (Matsushima's limit shrinks with depth, so a wave once cut stays cut)."""
    pad, pitch = st.pad, st.lat.pitch
    fx, fy = _freq_axes(pad, pitch, st.dt)
    nu = jnp.asarray(st.nu, st.dt)
    z = np.asarray(st.depths, np.float64)
    dz = float(z[1] - z[0]) if len(z) > 1 else 1.0
    T0 = _transfer(nu, fx, fy, jnp.asarray(z[0], st.dt), pad, pitch)
    # the step without the band limit (the cut count applies it)
    step = _transfer(nu, fx, fy, jnp.asarray(dz, st.dt), (np.inf, np.inf), pitch)
    half = jnp.asarray([pad[0] * pitch[0] / 2, pad[1] * pitch[1] / 2], st.dt)
    fa = (jnp.abs(fx)[None, :, None], jnp.abs(fy)[None, None, :])
    nu3 = nu[:, None, None]

    def zmax(f_abs, h):  # the deepest z with |f| <= ν/√((z/h)² + 1)
        r = jnp.where(f_abs > 0, nu3 / jnp.where(f_abs > 0, f_abs, 1.0), jnp.inf)
        return h * jnp.sqrt(jnp.maximum(r**2 - 1, 0.0))

    zc = jnp.minimum(zmax(fa[0], half[0]), zmax(fa[1], half[1]))
    cut = jnp.clip(jnp.floor((zc - z[0]) / dz) + 1, 0, len(z)).astype(jnp.int32)
    cut = jnp.where(jnp.abs(T0) > 0, cut, 0)
    return tuple(a.reshape(a.shape[0], -1) for a in (T0, step, cut))


def _tile(st: PhasorSetup) -> int:
    """Pixels per tile: the tile's fields (``F``, ``T``, the step) stay in a core's cache
    across all the planes — streaming whole planes instead is memory-bound (4× slower)."""
    pq = st.pad[0] * st.pad[1]
    t = 64
    while pq % t:
        t //= 2
    return t


def _tiled(st, a):
    n_f, pq = a.shape
    t = _tile(st)
    return a.reshape(n_f, pq // t, t).transpose(1, 0, 2)


def _untiled(a):  # (n_tiles, n_z, t) -> (n_z, n_tiles·t)
    return a.transpose(1, 0, 2).reshape(a.shape[1], -1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _planes(st: PhasorSetup, F):
    """``U[z, p] = Σ_f F[f, p]·T_z[f, p]``: the band summed on every plane, ``(n_z, P·Q)``.

    The transfer functions are never stored: each tile runs the recurrence
    ``T_{z+Δz} = T_z·e^{2πiΔz f_z}`` over the planes, forward and (custom VJP) backward, so
    the gradient costs no memory beyond the fields."""
    T0, S, cut = _plane_constants(st)
    n_z = len(st.depths)

    def one(args):
        f, t, s, c = args

        def body(T, m):
            T = jnp.where(m < c, T, 0)
            return T * s, jnp.sum(f * T, axis=0)

        return jax.lax.scan(body, t, jnp.arange(n_z))[1]

    return _untiled(jax.lax.map(one, tuple(_tiled(st, a) for a in (F, T0, S, cut))))


def _planes_fwd(st, F):
    return _planes(st, F), None


def _planes_bwd(st, _, G):
    # the map is complex-linear: its VJP is the transpose (no conjugate), Σ_z T_z[f, p]·G[z, p]
    T0, S, cut = _plane_constants(st)
    n_z = len(st.depths)
    Gt = _tiled(st, G)  # (n_tiles, n_z, t)

    def one(args):
        g, t, s, c = args

        def body(carry, m):
            T, acc = carry
            T = jnp.where(m < c, T, 0)
            return (T * s, acc + T * g[m][None, :]), None

        (_, acc), _ = jax.lax.scan(body, (t, jnp.zeros_like(t)), jnp.arange(n_z))
        return acc

    acc = jax.lax.map(one, (Gt, *(_tiled(st, a) for a in (T0, S, cut))))  # (n_tiles, n_f, t)
    return (acc.transpose(1, 0, 2).reshape(acc.shape[1], -1),)


_planes.defvjp(_planes_fwd, _planes_bwd)


def _rsd_lasers(st: PhasorSetup, X):
    """``X`` (n_l, n_x, n_y, n_f) per laser → ``u`` (n_x, n_y, n_z): each laser's sensor field
    propagated, times the laser leg's phase ``e^{2πif|v − l|}``, summed."""
    n, pad, pitch = st.lat.shape, st.pad, st.lat.pitch
    n_l = X.shape[0]
    c = st.laser_chunk
    n_chunks = -(-n_l // c)
    F = jnp.fft.fft2(jnp.moveaxis(X, -1, 1), s=pad)  # (n_l, n_f, P, Q)
    lasers = jnp.asarray(st.lasers, st.dt)
    if n_chunks * c != n_l:  # pad to whole chunks with silent lasers (zero fields)
        extra = n_chunks * c - n_l
        F = jnp.concatenate([F, jnp.zeros((extra,) + F.shape[1:], F.dtype)])
        lasers = jnp.concatenate([lasers, jnp.repeat(lasers[-1:], extra, axis=0)])
    F = F.reshape((n_chunks, c) + F.shape[1:])
    lasers = lasers.reshape(n_chunks, c, 3)
    fx, fy = _freq_axes(pad, pitch, st.dt)
    nu = jnp.asarray(st.nu, st.dt)
    xs = jnp.asarray(st.lat.origin[0] + st.lat.pitch[0] * np.arange(n[0]), st.dt)
    ys = jnp.asarray(st.lat.origin[1] + st.lat.pitch[1] * np.arange(n[1]), st.dt)
    z_wall = st.lat.z_wall

    @jax.checkpoint
    def plane(z):
        T = _transfer(nu, fx, fy, z, pad, pitch)  # (n_f, P, Q)

        def chunk(acc, xs_):
            Fc, lc = xs_
            u = jnp.fft.ifft2(Fc * T[None])[..., :n[0], :n[1]]  # (c, n_f, n_x, n_y)
            d = jnp.sqrt((xs[None, :, None] - lc[:, 0, None, None]) ** 2
                         + (ys[None, None, :] - lc[:, 1, None, None]) ** 2
                         + (z + z_wall - lc[:, 2, None, None]) ** 2)  # (c, n_x, n_y)
            ph = 2 * np.pi * nu[None, :, None, None] * d[:, None]
            leg = jax.lax.complex(jnp.cos(ph), jnp.sin(ph))
            return acc + jnp.sum(u * leg, axis=(0, 1)), None

        acc0 = jnp.zeros(n, st.cdt)
        acc, _ = jax.lax.scan(chunk, acc0, (F, lasers))
        return acc * z

    u = jax.lax.map(plane, jnp.asarray(st.depths, st.dt))
    return jnp.moveaxis(u, 0, -1)


def _lattice_field(st: PhasorSetup, data):
    """Transients ``(n_pairs, n_t)`` on the sensor lattice: ``(n_x, n_y, n_t)`` confocal,
    ``(n_l, n_x, n_y, n_t)`` otherwise."""
    lat = st.lat
    n_s = lat.shape[0] * lat.shape[1]
    d = data.reshape(-1, n_s, data.shape[-1])
    if lat.order is not None:
        d = jnp.take(d, np.asarray(lat.order), axis=1)
    d = d.reshape(d.shape[:1] + tuple(lat.shape) + d.shape[-1:])
    return d[0] if st.kind == "confocal" else d


def _magnitude(u):
    """``|u|`` with a finite derivative where ``u = 0`` (zero there)."""
    m2 = jnp.real(u) ** 2 + jnp.imag(u) ** 2
    pos = m2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, m2, 1.0)), 0.0)


def _output(u, output):
    if output == "complex":
        return u
    if output == "intensity":
        return jnp.real(u) ** 2 + jnp.imag(u) ** 2
    return _magnitude(u)


def run_rsd(st: PhasorSetup, data, t0):
    """The RSD path: ``(n_pairs, n_t)`` transients → the output on the grid."""
    X = _spectrum(_lattice_field(st, data), st.band, st.dt)
    X = X * _last_axis(_t0_phase(st, t0) * _normalisation(st), X.ndim)
    u = _rsd_confocal(st, X) if st.kind == "confocal" else _rsd_lasers(st, X)
    return lateral_resample(_output(u, st.output), st.lat, st.grid)


def run_backprojection(st: PhasorSetup, scan: Scan, time: TimeAxis, data):
    """The general path: the filtered transients backprojected (``time`` may carry a traced
    ``t0``; the filter itself does not depend on it)."""
    from ..operators import backproject_data

    P = _filtered(data, st.band, st.dt)
    parts = jnp.stack([jnp.real(P), jnp.imag(P)])
    bp = jax.vmap(lambda d: backproject_data(scan, time, d, st.grid, falloff=False,
                                             interp="linear"))(parts)
    return _output(jax.lax.complex(bp[0], bp[1]), st.output)


@functools.partial(jax.jit, static_argnums=0)
def _run_rsd_jit(st, data, t0):
    return run_rsd(st, data, t0)


def phasor(measurement: Measurement, grid: VolumeGrid | None = None, *, wavelength=None,
           cycles: float = DEFAULT_CYCLES, propagation: str = "auto",
           output: str = "magnitude", dtype=None, return_info: bool = False):
    """Phasor-field reconstruction (virtual wave + Rayleigh–Sommerfeld diffraction).

    Parameters
    ----------
    measurement : Measurement
        Any scan; confocal, exhaustive (5D) and single-laser scans whose sensors form an
        evenly spaced planar lattice take the fast RSD path.
    grid : VolumeGrid, optional
        Output voxels; :func:`nlosjax.default_grid` of the capture when omitted.
    wavelength : float, optional
        Carrier wavelength ``λ`` (m of path); by default ``4·pitch`` (confocal), ``2·pitch``
        (one laser) or ``1·pitch`` (exhaustive), :func:`default_wavelength`.
    cycles : float
        Carrier periods within the envelope's ``±3σ`` (``σ = cycles·λ/6``); fewer cycles
        give a broader band: finer depth, more noise.
    propagation : {"auto", "rsd", "backprojection"}
        How the phasor field reaches the voxels (module docstring).
    output : {"magnitude", "intensity", "complex"}
        ``|u|`` (the image), ``|u|²``, or the complex field ``u``.
    dtype : optional
        float32 (default; complex64) or float64.
    return_info : bool
        Also return a dict of the choices (wavelength, band, propagation and why).

    Returns
    -------
    (n_x, n_y, n_z) array on ``grid``; ``(volume, info)`` with ``return_info``.
    """
    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    scan, time = measurement.scan, measurement.time
    if grid is None:
        from ..grids import default_grid

        grid = default_grid(scan, time)
    st = phasor_setup(scan, time, grid, wavelength=wavelength, cycles=cycles,
                      propagation=propagation, output=output, dtype=dtype)
    data = jnp.asarray(measurement.data)
    if st.propagation == "rsd":
        vol = _run_rsd_jit(st, data, time.t0)
    else:
        vol = run_backprojection(st, scan, time, data)
    return (vol, st.info()) if return_info else vol


@dataclasses.dataclass(frozen=True, eq=False)
class PhasorOptions(MethodOptions):
    """Options of ``phasor`` (those of :func:`phasor`): ``wavelength`` (m; default from the
    scan pitch), ``cycles``, ``propagation`` (``"auto"``, ``"rsd"``, ``"backprojection"``),
    ``output`` (``"magnitude"``, ``"intensity"``, ``"complex"``), ``dtype``."""

    wavelength: float | None = None
    cycles: float = DEFAULT_CYCLES
    propagation: Literal["auto", "rsd", "backprojection"] = "auto"
    output: Literal["magnitude", "intensity", "complex"] = "magnitude"
    dtype: Any = None


@register_method("phasor", PhasorOptions)
def _phasor_method(meas, grid, opts: PhasorOptions, *, timer):
    """Phasor fields (Liu et al. 2019): the virtual-wave-filtered transients propagated to
    the voxels by fast Rayleigh–Sommerfeld diffraction (or backprojected on any scan)."""
    vol, info = timer("phasor", phasor, meas, grid, **dict(opts), return_info=True)
    return vol, {"options": opts.replace(wavelength=info["wavelength_m"]), "phasor": info}
