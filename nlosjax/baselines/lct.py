"""The light-cone transform (LCT) of O'Toole, Lindell & Wetzstein (Nature 2018).

For a confocal scan of a planar wall the transient of wall point ``(x', y')`` is, with the
half path ``r = path/2`` and ``v = r²``, ``u = z²`` (depth from the wall),

    v^{3/2} · i(x', y', 2√v) = ∫∫∫ δ(v − u − (x'−x)² − (y'−y)²) · ρ(x, y, √u)/(2√u) dx dy du,

a 3D convolution in ``(x, y, v)`` (O'Toole et al., Eq. 5–8). The reconstruction (the reference
``cnlos_reconstruction.m``, github.com/computational-imaging/nlos-fk and the LCT code in
chenyuege/C-NLOS-imaging-based-on-LCT):

1. *radiometric scaling*: undo the falloff the data carry (``falloff=True``, the model's
   ``1/r⁴`` of :func:`nlosjax.forward`) by multiplying by ``t⁴`` (a diffuse scene, the
   reference's ``isdiffuse``); ``radiometric="retroreflective"`` multiplies by ``t²``
   instead, and ``falloff=False`` (or ``radiometric="none"``) by nothing;
2. *resample* ``t → v = (ct/2)²`` onto ``n_v`` uniform bins, integral-preserving (the
   reference's ``resamplingOperator``: mass of every fine sample, weight ``1/√v``), then pad to
   a ``2N × 2N × 2n_v`` grid;
3. *Wiener deconvolution* with the light-cone PSF ``δ(Δv − |Δ|²)`` (unit weight per lateral
   lag, normalised to unit L2 norm as ``definePsf``) in the 3D FFT domain:
   ``conj(F)/(|F|² + 1/snr)``, in complex64 by default (as the reference's single precision);
4. *resample back* ``u → z`` and clamp at zero.

Differences from the reference, all deliberate: the PSF is built from the physical scan pitch
and ``Δv`` (the reference approximates the pitch as ``2·width/N``); ``interp="linear"`` splits
each lag between its two nearest ``v`` bins (``"nearest"`` reproduces ``definePsf``'s one-hot);
the way back to ``z`` uses the exact Jacobian (``ρ(z) = 2z·R(z²)``, as the voxel average of ``R``
over each voxel's ``u``-interval) where the reference applies the transposed resampling matrix;
and the LCT's native volume (lateral voxels at the scan points, depth bins uniform in ``z²``) is
resampled onto the requested :class:`~nlosjax.VolumeGrid` (bilinear laterally, voxel averages
in depth) so that metrics compare like with like. The lateral resolution is the scan pitch: a
finer grid only interpolates (paper §4.3).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import VolumeGrid
from ..measurement import Measurement
from ..options import MethodOptions
from ..reconstruction import register_method
from ._kernels import lag_split, lag_values
from ._lattice import (
    ConfocalLattice,
    box_resample,
    confocal_lattice,
    lateral_resample,
    lattice_data,
    lattice_grid,
    resolve_dtype,
)

__all__ = ["lct", "LCTOptions", "RADIOMETRIC", "REFERENCE_SNR", "radiometric_power"]

RADIOMETRIC = {"diffuse": 2, "retroreflective": 1, "none": 0}
"""Radiometric scaling → power ``a`` of ``v = r²`` (``t⁴``: 2, ``t²``: 1, none: 0)."""

REFERENCE_SNR = {"diffuse": 0.1, "retroreflective": 0.8}
"""The reference codes' SNR: 0.1 with ``isdiffuse`` (nlos-fk), 0.8 without (LCT, "SU")."""


def radiometric_power(falloff=True, radiometric="auto") -> int:
    """The power ``a`` of the radiometric scaling ``v^a``: ``radiometric`` when given, else
    (``"auto"``) the diffuse ``t⁴`` when the data carry the falloff (``falloff=True``) and none
    without. Raises naming the option."""
    if not isinstance(falloff, bool):
        hint = (f" (the {falloff!r} scaling is radiometric={falloff!r})"
                if falloff in RADIOMETRIC else "")
        raise ValueError(f"falloff: expected True or False (whether the data carry the "
                         f"model's 1/r^4 falloff), got {falloff!r}{hint}")
    if radiometric == "auto":
        return RADIOMETRIC["diffuse"] if falloff else 0
    try:
        return RADIOMETRIC[radiometric]
    except (KeyError, TypeError):
        raise ValueError(f"radiometric: expected 'auto', 'diffuse' (t^4), 'retroreflective' "
                         f"(t^2) or 'none', got {radiometric!r}") from None


def _confocal_input(measurement, nmo, name="measurement"):
    if not isinstance(measurement, Measurement):
        raise ValueError(f"{name}: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    if measurement.scan.kind != "confocal":
        if not nmo:
            raise ValueError(
                f"{name}.scan: is {measurement.scan.kind!r}, not confocal; LCT and f-k need a "
                "confocal grid scan: pass nmo=True (or convert with "
                "nlosjax.baselines.nmo_to_confocal) to emulate one by normal moveout")
        from .nmo import nmo_to_confocal

        measurement = nmo_to_confocal(measurement)
    return measurement, confocal_lattice(measurement.scan, f"{name}.scan")


def _psf_indices(lat: ConfocalLattice, dv: float, shape, interp):
    """Lag split of the light-cone PSF on the padded grid ``shape = (2N_x, 2N_y, 2n_v)``."""
    P, Q, V = shape
    lx = lag_values(P, lat.shape[0], lat.pitch[0], 0.0)
    ly = lag_values(Q, lat.shape[1], lat.pitch[1], 0.0)
    rho2 = lx[:, None] ** 2 + ly[None, :] ** 2
    n0, w0, w1 = lag_split(rho2, dv, interp)
    w0 = np.where(n0 < V, w0, 0.0)
    w1 = np.where(n0 + 1 < V, w1, 0.0)
    return np.minimum(n0, V - 2), w0, w1


def _lct_input(d, src_edges, v_edges, power):
    """Steps 1–2 per (x, y) column: ``t → v`` resampling and radiometric scaling, ``(…, n_v)``."""
    mass = box_resample(d, src_edges, v_edges)  # mass of every v bin
    dv = v_edges[1] - v_edges[0]
    vc = 0.5 * (v_edges[1:] + v_edges[:-1])
    return mass / dv * (vc**power)[None, None, :] if power else mass / dv


def _lct_psf(n0, w0, w1, n_v_padded):
    """The (unnormalised) light-cone PSF on the rows of ``n0``: ``(rows, Q, n_v_padded)``; the
    rows and columns are those of :func:`_psf_indices` (any block of its rows)."""
    rows, q = n0.shape
    ia = jnp.arange(rows)[:, None]
    ib = jnp.arange(q)[None, :]
    psf = jnp.zeros((rows, q, n_v_padded), w0.dtype)
    return psf.at[ia, ib, n0].add(w0).at[ia, ib, n0 + 1].add(w1)


def _wiener_filter(fpsf, inv_snr):
    """Step 3's filter ``conj(F)/(|F|² + 1/snr)`` (elementwise: any block of the spectrum)."""
    return jnp.conj(fpsf) / (jnp.abs(fpsf) ** 2 + inv_snr)


@functools.partial(jax.jit, static_argnames=("shape", "n", "power"))
def _lct_core(d, src_edges, v_edges, n0, w0, w1, inv_snr, shape, n, power):
    """Steps 1–3 on the lattice: returns ``R`` on the ``u`` bins, ``(N_x, N_y, n_v)``."""
    n_x, n_y, n_v = n
    f = _lct_input(d, src_edges, v_edges, power)
    buf = jnp.zeros(shape, d.dtype).at[:n_x, :n_y, :n_v].set(f)
    psf = _lct_psf(n0, w0, w1, shape[2])
    psf = psf / jnp.linalg.norm(psf)
    inv = _wiener_filter(jnp.fft.rfftn(psf), inv_snr)
    vol = jnp.fft.irfftn(jnp.fft.rfftn(buf) * inv, s=shape)[:n_x, :n_y, :n_v]
    return jnp.maximum(vol, 0.0)


def source_edges(t0, w, k0: int, n_t: int, xp=np):
    """``v = (p/2)²`` at the path edges of bins ``k0 .. n_t`` (m²), the resampling's source
    grid; ``xp=jax.numpy`` for a traced ``t0`` (:mod:`nlosjax.planning`)."""
    edges = t0 + w * xp.arange(k0, n_t + 1)
    return (xp.maximum(edges, 0.0) / 2) ** 2


def _v_ladder(lat, time, grid, n_v):
    t0, w, n_t = float(time.t0), float(time.bin_width), int(time.n_bins)
    t_end = t0 + n_t * w
    if t_end <= 0:
        raise ValueError("measurement.time: the whole time window lies before the wall (t_end "
                         "<= 0)")
    gz_edges = np.linspace(float(grid.lo[2]), float(grid.hi[2]), grid.shape[2] + 1)
    u_edges = np.maximum(gz_edges - lat.z_wall, 0.0) ** 2
    v0 = min(float(u_edges[0]), (max(t0, 0.0) / 2) ** 2)
    v1 = max(float(u_edges[-1]), (t_end / 2) ** 2)
    if n_v is None:
        n_v = int(math.ceil(t_end / w))
        n_v += n_v % 2
    n_v = int(n_v)
    if n_v < 2:
        raise ValueError(f"n_v: expected at least 2 bins in v = (ct/2)^2, got {n_v}")
    return np.linspace(v0, v1, n_v + 1), u_edges


@dataclasses.dataclass(frozen=True)
class LCTSetup:
    """Everything an LCT run needs but the data (host side; shared by the single-device and
    the sharded runs, :mod:`nlosjax.distributed.baselines`, and the memory planner)."""

    lat: ConfocalLattice
    grid: VolumeGrid
    dt: object
    power: int
    snr: float
    v_edges: np.ndarray
    u_edges: np.ndarray
    k0: int  # first time bin kept (bins wholly before the wall carry no signal)
    src: np.ndarray
    shape: tuple  # padded (2N_x, 2N_y, 2n_v)
    n0: np.ndarray
    w0: np.ndarray
    w1: np.ndarray

    @property
    def n(self):
        """Unpadded ``(N_x, N_y, n_v)``."""
        return (self.lat.shape[0], self.lat.shape[1], len(self.v_edges) - 1)

    def arrays(self):
        """The core's array arguments after the data: ``src, v_edges, n0, w0, w1, 1/snr``."""
        dt = self.dt
        return (jnp.asarray(self.src, dt), jnp.asarray(self.v_edges, dt),
                jnp.asarray(self.n0, jnp.int32), jnp.asarray(self.w0, dt),
                jnp.asarray(self.w1, dt), jnp.asarray(1.0 / self.snr, dt))

    def data(self, measurement):
        """The transients on the lattice, bins ``k0 ..``: ``(N_x, N_y, n_t − k0)``, from a
        Measurement or its data array."""
        return lattice_data(measurement, self.lat)[:, :, self.k0:].astype(self.dt)

    def finish(self, R, return_info):
        """Step 4: back to z, onto the grid (and the info dict)."""
        dt, grid, v_edges = self.dt, self.grid, self.v_edges
        dv = float(v_edges[1] - v_edges[0])
        # back to z: mean of rho over each voxel = (integral of R over its u-interval) / h
        # host values (numpy): the plan calls this inside a traced function
        h = float(np.asarray(grid.hi)[2] - np.asarray(grid.lo)[2]) / grid.shape[2]
        vol = box_resample(R * dv, jnp.asarray(v_edges, dt), jnp.asarray(self.u_edges, dt)) / h
        albedo = lateral_resample(vol, self.lat, grid)
        return (albedo, self.info()) if return_info else albedo

    def info(self) -> dict:
        """The ladder, the padded shape and the FFT's memory (``info["lct"]``)."""
        shape, v_edges = self.shape, self.v_edges
        return {"n_v": self.n[2], "v_range_m2": (float(v_edges[0]), float(v_edges[-1])),
                "padded_shape": shape, "lattice_shape": self.lat.shape,
                "lattice_pitch_m": self.lat.pitch,
                "fft_mb": float(np.prod(shape[:2]) * (shape[2] // 2 + 1) * 2
                                * self.dt.itemsize / 2**20)}


def _interp_and_grid(scan, time, interp, grid):
    """Check ``interp``; the requested grid, or the scan's native lattice when ``None``."""
    if interp not in ("linear", "nearest"):
        raise ValueError(f"interp: expected 'linear' or 'nearest', got {interp!r}")
    if grid is None:
        return lattice_grid(scan, time)
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid or None, got "
                         f"{type(grid).__name__}")
    return grid


def lct_setup(scan, time, lat, grid, *, snr=0.1, falloff=True, radiometric="auto",
              interp="linear", n_v=None, dtype=None) -> LCTSetup:
    """Check the options and prepare an LCT run of a confocal lattice scan (no data needed)."""
    power = radiometric_power(falloff, radiometric)
    snr = float(snr)
    if not (math.isfinite(snr) and snr > 0):
        raise ValueError(f"snr: expected a positive number, got {snr}")
    grid = _interp_and_grid(scan, time, interp, grid)
    dt = resolve_dtype(None, dtype)
    v_edges, u_edges = _v_ladder(lat, time, grid, n_v)
    n_v = len(v_edges) - 1
    dv = float(v_edges[1] - v_edges[0])
    # source bins in v (bins wholly before the wall carry no signal and are dropped)
    t0, w, n_t = float(time.t0), float(time.bin_width), int(time.n_bins)
    p_edges = t0 + w * np.arange(n_t + 1)
    k0 = int(np.searchsorted(p_edges, 0.0, side="right")) - 1
    k0 = max(k0, 0)
    src = source_edges(t0, w, k0, n_t)
    n_x, n_y = lat.shape
    shape = (2 * n_x, 2 * n_y, 2 * n_v)
    n0, w0, w1 = _psf_indices(lat, dv, shape, interp)
    return LCTSetup(lat, grid, dt, power, snr, v_edges, u_edges, k0, src, shape, n0, w0, w1)


def _pair_sharded(measurement):
    """``(mesh, axis)`` when the measurement's data is sharded over pairs (then LCT and f-k
    run sharded, :mod:`nlosjax.distributed.baselines`), else ``None``."""
    from ..distributed.operators import data_pair_axis

    return data_pair_axis(getattr(measurement, "data", None))


def lct(measurement: Measurement, grid: VolumeGrid | None = None, *, snr: float = 0.1,
        falloff: bool = True, radiometric: str = "auto", interp: str = "linear",
        n_v: int | None = None, nmo: bool = False, dtype=None, return_info: bool = False):
    """LCT reconstruction of a confocal grid scan, resampled onto ``grid``.

    Parameters
    ----------
    measurement : Measurement
        Confocal scan on a regular grid of a planar wall (``scan.grid_shape = (n_x, n_y)``).
        With its data sharded over pairs (:func:`nlosjax.distributed.shard_measurement`) the
        run is sharded on that mesh (:func:`nlosjax.distributed.lct`).
    grid : VolumeGrid, optional
        Output voxels; the LCT's native lattice (:func:`nlosjax.baselines.lattice_grid`: voxels
        at the scan points, depth ``w/2``) when omitted.
    snr : float
        Wiener SNR (relative to the unit-power PSF). The reference codes use 0.1 with the
        diffuse scaling and 0.8 with the retroreflective one (:data:`REFERENCE_SNR`).
    falloff : bool
        Whether the data carry the model's falloff (:func:`nlosjax.forward`'s ``falloff``):
        ``True`` (default) undoes it with the diffuse scaling ``t⁴``, ``False`` scales nothing.
    radiometric : {"auto", "diffuse", "retroreflective", "none"}
        The radiometric scaling itself: ``"auto"`` (default) as ``falloff`` says, ``t⁴``,
        ``t²`` (retroreflective scenes, the reference's SU setting) or none.
    interp : {"linear", "nearest"}
        PSF discretisation: each lateral lag split between its two nearest ``v`` bins, or all
        of it in the nearest one (the reference's ``definePsf``).
    n_v : int, optional
        Bins in ``v = (ct/2)²``; by default the number of time bins from the wall to the end of
        the window (the reference's ``M``).
    nmo : bool
        Convert a non-confocal scan to confocal first (:func:`nmo_to_confocal`); without it a
        non-confocal scan raises.
    dtype : optional
        Real dtype of the computation: float32 (default; complex64 FFTs, as the reference) or
        float64.
    return_info : bool
        Also return a dict with the ladder, padded shape and memory.

    Returns
    -------
    albedo : (n_x, n_y, n_z) array on ``grid``; ``(albedo, info)`` with ``return_info``.

    Raises
    ------
    ValueError
        If the scan is not confocal (without ``nmo``), not a regular grid, or the wall is not
        planar; if an option is invalid.
    """
    if _pair_sharded(measurement) is not None:
        from ..distributed.baselines import lct as lct_sharded

        return lct_sharded(measurement, grid, snr=snr, falloff=falloff,
                           radiometric=radiometric, interp=interp, n_v=n_v, nmo=nmo,
                           dtype=dtype, return_info=return_info)
    measurement, lat = _confocal_input(measurement, nmo)
    st = lct_setup(measurement.scan, measurement.time, lat, grid, snr=snr, falloff=falloff,
                   radiometric=radiometric, interp=interp, n_v=n_v, dtype=dtype)
    R = _lct_core(st.data(measurement), *st.arrays(), st.shape, st.n, st.power)
    return st.finish(R, return_info)


@dataclasses.dataclass(frozen=True, eq=False)
class LCTOptions(MethodOptions):
    """Options of ``lct`` (those of :func:`lct`): ``snr``, ``falloff`` (the data carry the
    model's falloff, undone by ``t⁴``), ``radiometric`` (the scaling itself), ``interp``,
    ``n_v``, ``nmo``, ``dtype``."""

    snr: float = 0.1
    falloff: bool = True
    radiometric: Literal["auto", "diffuse", "retroreflective", "none"] = "auto"
    interp: Literal["nearest", "linear"] = "linear"
    n_v: int | None = None
    nmo: bool = False
    dtype: Any = None


@register_method("lct", LCTOptions)
def _lct_method(meas, grid, opts: LCTOptions, *, timer):
    """LCT (O'Toole et al. 2018) of a confocal grid scan, resampled onto the grid."""
    albedo, info = timer("lct", lct, meas, grid, **dict(opts), return_info=True)
    return albedo, {"options": opts.replace(n_v=info["n_v"]), "lct": info}
