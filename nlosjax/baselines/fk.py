"""f-k migration (Lindell, O'Toole & Wetzstein, SIGGRAPH 2019).

The confocal transient is treated as a wave field ``ψ(x, y, z = 0, t)`` recorded at the wall
by the exploding-reflector model with wave speed ``c/2``; in half-path units ``s = ct/2`` the
speed is 1 and the wave equation's dispersion relation is ``f_s² = f_x² + f_y² + f_z²``. The
reconstruction (``cnlos_reconstruction.m``, alg = 2, github.com/computational-imaging/nlos-fk):

0. amplitude ``ψ = √(i · t²)`` (``falloff=True``; ``√i`` with ``falloff=False``), zero-padded
   to ``2N × 2N × 2M``;
1. 3D FFT;
2. Stolt interpolation: for every output frequency ``(f_x, f_y, f_z)`` with ``f_z > 0`` the
   field is read at ``f_s = √(f_x² + f_y² + f_z²)`` (linear interpolation along ``f_s``, zero
   outside) and scaled by ``f_z / f_s``;
3. inverse 3D FFT; the volume is ``|φ|²`` over the first octant.

Here the frequencies are physical (cycles/m from the scan pitch and the half-path step
``w/2``; the reference approximates the pitch as ``2·width/N``), the time origin of the samples
(bin centres, any ``t0``) is applied as an exact phase ``exp(−2πi f_s φ)`` rather than by
shifting whole bins, the spectrum along time is one-sided (``rfftn``; the Stolt map only reads
``f_s >= 0``), and the volume (lateral voxels at the scan points, depth samples every ``w/2``)
is resampled onto the requested :class:`~nlosjax.VolumeGrid` (bilinear laterally, voxel
averages in depth).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import VolumeGrid
from ..measurement import Measurement
from ..options import MethodOptions
from ..reconstruction import register_method
from ._lattice import (
    box_resample,
    lateral_resample,
    lattice_data,
    resolve_dtype,
)
from .lct import _confocal_input, _interp_and_grid, _pair_sharded

__all__ = ["fk"]


def _stolt(spec, fx, fy, fs, fz, interp):
    """Step 2 per (f_x, f_y) column: the field read at ``f_s = √(f_x² + f_y² + f_z²)`` for every
    output ``f_z``, times ``f_z / f_s``. ``spec`` is ``(len(fx), len(fy), len(fs))`` (any block
    of the spectrum's columns, with their ``fx``, ``fy``); returns ``(…, …, len(fz))``."""
    f_src = jnp.sqrt(fx[:, None, None] ** 2 + fy[None, :, None] ** 2 + fz[None, None, :] ** 2)
    if interp == "linear":
        col = jax.vmap(jax.vmap(lambda q, c: jnp.interp(q, fs, c, left=0.0, right=0.0)))
        stolt = col(f_src, spec)
    else:
        df = fs[1] - fs[0]
        k = jnp.round(f_src / df).astype(jnp.int32)
        ok = k < fs.shape[0]
        stolt = jnp.where(ok, jnp.take_along_axis(spec, jnp.clip(k, 0, fs.shape[0] - 1),
                                                  axis=-1), 0.0)
    return stolt * (fz[None, None, :] / jnp.maximum(f_src, 1e-12))


@functools.partial(jax.jit, static_argnames=("shape", "n", "interp"))
def _fk_core(psi, fx, fy, fs, fz, phase, shape, n, interp):
    """Steps 1–3: ``|φ|²`` on the lattice, ``(N_x, N_y, M)``."""
    n_x, n_y, m = n
    buf = jnp.zeros(shape, psi.dtype).at[:n_x, :n_y, :m].set(psi)
    spec = jnp.fft.rfftn(buf) * phase[None, None, :]  # (P, Q, S//2 + 1), f_s >= 0
    stolt = _stolt(spec, fx, fy, fs, fz, interp)
    out = jnp.zeros(shape, spec.dtype).at[:, :, 1:1 + fz.shape[0]].set(stolt)
    vol = jnp.fft.ifftn(out)[:n_x, :n_y, :m]
    return jnp.abs(vol) ** 2


@dataclasses.dataclass(frozen=True)
class FKSetup:
    """Everything an f-k run needs but the data (host side; shared by the single-device and
    the sharded runs, :mod:`nlosjax.distributed.baselines`, and the memory planner)."""

    lat: object
    grid: VolumeGrid
    dt: object
    falloff: bool
    interp: str
    ds: float
    n_pre: int  # zero samples put before the data (the wall at sample 0)
    drop: int  # time bins dropped (wholly before the wall)
    phi: float
    shape: tuple  # padded (2N_x, 2N_y, 2M)
    fx: np.ndarray
    fy: np.ndarray
    fs: np.ndarray
    fz: np.ndarray
    phase: np.ndarray

    @property
    def n(self):
        """Unpadded ``(N_x, N_y, M)``."""
        return (self.lat.shape[0], self.lat.shape[1], self.shape[2] // 2)

    @property
    def cdt(self):
        return jnp.complex128 if self.dt == jnp.float64 else jnp.complex64

    def arrays(self):
        """The core's array arguments after ``psi``: ``fx, fy, fs, fz, phase``."""
        dt = self.dt
        return (jnp.asarray(self.fx, dt), jnp.asarray(self.fy, dt), jnp.asarray(self.fs, dt),
                jnp.asarray(self.fz, dt), jnp.asarray(self.phase, self.cdt))

    def phase_for(self, phi, xp=np):
        """``exp(−2πi f_s φ)``: the sub-sample time offset ``φ`` (m) as a phase."""
        return xp.exp(-2j * np.pi * xp.asarray(self.fs) * phi)

    def psi(self, measurement, phi=None):
        """Step 0 per column: the amplitude ``√(i·t²)`` with the wall at sample 0,
        ``(N_x, N_y, M)``, from a Measurement or its data array; ``phi`` (default the
        setup's) may be traced (:mod:`nlosjax.planning`)."""
        dt = self.dt
        d = lattice_data(measurement, self.lat)[:, :, self.drop:].astype(dt)
        m = self.n[2]
        phi = self.phi if phi is None else phi
        xp = np if isinstance(phi, float) else jnp  # host float64 unless traced
        s_true = self.ds * xp.arange(m) + phi
        amp = jnp.sqrt(jnp.maximum(d, 0.0))
        psi = jnp.concatenate([jnp.zeros(d.shape[:2] + (self.n_pre,), dt), amp], axis=-1)
        if self.falloff:
            psi = psi * jnp.asarray(xp.maximum(s_true, 0.0), dt)[None, None, :]
        return psi

    def finish(self, vol, return_info):
        """Depth samples onto the grid (and the info dict)."""
        dt, grid, ds = self.dt, self.grid, self.ds
        # depth samples z_w + k·ds as bins of width ds; voxel averages on the grid
        src = self.lat.z_wall + ds * (np.arange(self.n[2] + 1) - 0.5)
        z_edges = np.linspace(float(np.asarray(grid.lo)[2]), float(np.asarray(grid.hi)[2]),
                              grid.shape[2] + 1)
        h = float(z_edges[1] - z_edges[0])
        vol = box_resample(vol * ds, jnp.asarray(src, dt), jnp.asarray(z_edges, dt)) / h
        albedo = lateral_resample(vol, self.lat, grid)
        return (albedo, self.info()) if return_info else albedo

    def info(self) -> dict:
        """The padded shape, depth step, time phase and the FFT's memory (``info["fk"]``)."""
        return {"padded_shape": self.shape, "depth_step_m": self.ds,
                "time_phase_m": float(self.phi), "lattice_shape": self.lat.shape,
                "lattice_pitch_m": self.lat.pitch,
                "fft_mb": float(np.prod(self.shape) * 2 * self.dt.itemsize / 2**20)}


def fk_setup(scan, time, lat, grid, *, falloff=True, interp="linear", dtype=None) -> FKSetup:
    """Check the options and prepare an f-k run of a confocal lattice scan (no data needed)."""
    if not isinstance(falloff, bool | np.bool_):
        raise ValueError(f"falloff: expected True or False, got {falloff!r}")
    grid = _interp_and_grid(scan, time, interp, grid)
    dt = resolve_dtype(None, dtype)
    t0, w, n_t = float(time.t0), float(time.bin_width), int(time.n_bins)
    ds = w / 2
    # sample k sits at half path s = (t0 + (k + 1/2) w) / 2; put the wall at sample 0
    n_pre = int(round((t0 + w / 2) / w))
    drop = max(-n_pre, 0)
    if drop >= n_t:
        raise ValueError("measurement.time: the whole time window lies before the wall")
    n_pre = max(n_pre, 0)
    phi = (t0 + (drop + 0.5) * w) / 2 - n_pre * ds  # |phi| <= ds/2
    M = n_pre + n_t - drop
    n_x, n_y = lat.shape
    shape = (2 * n_x, 2 * n_y, 2 * M)
    fx = np.fft.fftfreq(shape[0], lat.pitch[0])
    fy = np.fft.fftfreq(shape[1], lat.pitch[1])
    fs = np.fft.rfftfreq(shape[2], ds)
    fz = fs[1:M]  # positive output frequencies below Nyquist
    phase = np.exp(-2j * np.pi * fs * phi)  # FKSetup.phase_for(phi)
    return FKSetup(lat, grid, dt, bool(falloff), interp, ds, n_pre, drop, phi, shape, fx, fy,
                   fs, fz, phase)


def fk(measurement: Measurement, grid: VolumeGrid | None = None, *, falloff: bool = True,
       interp: str = "linear", nmo: bool = False, dtype=None, return_info: bool = False):
    """f-k migration of a confocal grid scan, resampled onto ``grid``.

    Parameters
    ----------
    measurement : Measurement
        Confocal scan on a regular grid of a planar wall. With its data sharded over pairs
        (:func:`nlosjax.distributed.shard_measurement`) the run is sharded on that mesh
        (:func:`nlosjax.distributed.fk`).
    grid : VolumeGrid, optional
        Output voxels; the native lattice (:func:`nlosjax.baselines.lattice_grid`) when
        omitted.
    falloff : bool
        Scale the transient by ``t²`` before the square root (the reference), or not.
    interp : {"linear", "nearest"}
        Stolt interpolation along ``f_s``: linear (the reference) or nearest sample.
    nmo : bool
        Convert a non-confocal scan to confocal first (:func:`nmo_to_confocal`).
    dtype : optional
        float32 (default; complex64 FFTs) or float64.
    return_info : bool
        Also return a dict with the sizes used.

    Returns
    -------
    albedo : (n_x, n_y, n_z) array on ``grid``; ``(albedo, info)`` with ``return_info``.

    Raises
    ------
    ValueError
        If the scan is not confocal (without ``nmo``), not a regular grid, the wall is not
        planar, or an option is invalid.
    """
    if _pair_sharded(measurement) is not None:
        from ..distributed.baselines import fk as fk_sharded

        return fk_sharded(measurement, grid, falloff=falloff, interp=interp, nmo=nmo,
                          dtype=dtype, return_info=return_info)
    measurement, lat = _confocal_input(measurement, nmo)
    st = fk_setup(measurement.scan, measurement.time, lat, grid, falloff=falloff,
                  interp=interp, dtype=dtype)
    vol = _fk_core(st.psi(measurement), *st.arrays(), st.shape, st.n, st.interp)
    return st.finish(vol, return_info)


@dataclasses.dataclass(frozen=True, eq=False)
class FKOptions(MethodOptions):
    """Options of ``fk`` (those of :func:`fk`): ``falloff`` (the data carry the model's
    falloff, undone by the ``t`` scaling), ``interp``, ``nmo``, ``dtype``."""

    falloff: bool = True
    interp: Literal["nearest", "linear"] = "linear"
    nmo: bool = False
    dtype: Any = None


@register_method("fk", FKOptions)
def _fk_method(meas, grid, opts: FKOptions, *, timer):
    """f-k migration (Lindell et al. 2019) of a confocal grid scan, resampled onto the grid."""
    albedo, info = timer("fk", fk, meas, grid, **dict(opts), return_info=True)
    return albedo, {"options": opts, "fk": info}
