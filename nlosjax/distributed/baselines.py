"""LCT and f-k migration with their padded grids sharded over a mesh axis.

The padded ``2N_x × 2N_y × 2T`` grids of :func:`nlosjax.baselines.lct` and
:func:`nlosjax.baselines.fk` are the memory wall of those methods (a 512² scan's f-k holds
complex arrays of 16 GiB, see :func:`nlosjax.distributed.memory.plan_fk`). Here each device of
a mesh axis holds ``1/n`` of every one of them, and the volumes are those of the single-device
functions (same options, defaults and pre/post-processing, which are shared with them:
``lct_setup`` / ``fk_setup``, the per-column steps ``_lct_input``, ``_lct_psf``,
``_wiener_filter``, ``_stolt``):

* the data enter **x-sharded and unpadded**: device ``i`` holds lattice rows
  ``i·r .. i·r + r − 1`` (``r = ⌈N_x/n⌉``), exactly the rows of a confocal measurement whose
  data is sharded over pairs (:func:`nlosjax.distributed.shard_measurement`), so no data moves
  before the transform. LCT's ``t → v`` resampling (along time, per (x, y) column) and f-k's
  amplitude step run there;
* the 3-D FFTs are the slab-decomposed ones of :mod:`nlosjax.distributed.fft`, one
  ``all_to_all`` per transform; the zero padding is applied inside the transforms (after the
  transpose for x), so the padded real grid is never stored;
* in the spectrum (y-sharded, every column ``(k_x, k_y)`` whole along the frequency axis)
  LCT's Wiener filter and f-k's Stolt interpolation are local;
* the inverse transform ends x-sharded on the unpadded rows; the crop, LCT's ``u → z`` and
  f-k's ``|φ|²`` are local, and the (small) resampling onto the output grid runs on the
  sharded volume.

The light-cone PSF of LCT is built slab by slab (its norm by one ``psum``). ``f_y = 2N_y`` need
not divide by ``n`` (the spectrum's y-rows are padded to a multiple of ``n``), nor ``N_x``.

``nlosjax.baselines.lct`` / ``fk`` (and ``reconstruct(..., method="lct" | "fk")``) dispatch
here by themselves when the measurement's data is sharded over pairs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..baselines.fk import FKSetup, _stolt, fk_setup
from ..baselines.lct import (
    LCTSetup,
    _confocal_input,
    _lct_input,
    _lct_psf,
    _wiener_filter,
    lct_setup,
)
from ..measurement import Measurement
from . import fft as F
from .operators import _check_axis, data_pair_axis, make_mesh

__all__ = ["lct", "fk", "lct_sharded_core", "fk_sharded_core", "resolve_mesh", "abstract_args"]


def _ceil_div(a, b):
    return -(-int(a) // int(b))


def _rows_to(x, m):
    """``x`` with exactly ``m`` rows (zero rows appended, or rows cut)."""
    n = x.shape[0]
    if n == m:
        return x
    if n > m:
        return x[:m]
    pad = jnp.zeros((m - n,) + x.shape[1:], x.dtype)
    return jnp.concatenate([x, pad], axis=0)


def _smap(f, mesh, in_specs, out_specs):
    return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


def _constrain(x, mesh, spec):
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


# ---------------------------------------------------------------------------------------------
# jitted sharded cores (same arguments as nlosjax.baselines' _lct_core / _fk_core + mesh, axis)
# ---------------------------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("shape", "n", "power", "mesh", "axis"))
def lct_sharded_core(d, src_edges, v_edges, n0, w0, w1, inv_snr, shape, n, power, mesh, axis):
    """Sharded ``_lct_core``: ``R`` on the ``u`` bins, ``(N_x, N_y, n_v)``, x-sharded."""
    n_x, n_y, n_v = n
    nd = mesh.shape[axis]
    r = _ceil_div(n_x, nd)  # data rows per device
    rp = _ceil_div(shape[0], nd)  # PSF rows per device (the PSF fills the padded grid)
    xs = P(axis, None, None)
    d = _constrain(_rows_to(d, nd * r), mesh, xs)
    n0, w0, w1 = (_rows_to(a, nd * rp) for a in (n0, w0, w1))  # rows past P: zero weight

    def local(d_l, n0_l, w0_l, w1_l, src, ve, isnr):
        f = _lct_input(d_l, src, ve, power)  # (r, N_y, n_v): per column, where it is
        psf = _lct_psf(n0_l, w0_l, w1_l, shape[2])  # (rp, Q, V)
        psf = psf / jnp.sqrt(jax.lax.psum(jnp.sum(psf * psf), axis))
        inv = _wiener_filter(F.rfftn_local(psf, axis, shape), isnr)  # y-block of the filter
        k = F.rfftn_local(f, axis, shape) * inv
        vol = F.irfftn_local(k, axis, shape, rows=r, out_yz=(n_y, n_v))
        return jnp.maximum(vol, 0.0)

    rows = P(axis, None)
    out = _smap(local, mesh, (xs, rows, rows, rows, P(), P(), P()), xs)(
        d, n0, w0, w1, src_edges, v_edges, inv_snr)
    return out if nd * r == n_x else out[:n_x]


@functools.partial(jax.jit, static_argnames=("shape", "n", "interp", "mesh", "axis"))
def fk_sharded_core(psi, fx, fy, fs, fz, phase, shape, n, interp, mesh, axis):
    """Sharded ``_fk_core``: ``|φ|²`` on the lattice, ``(N_x, N_y, M)``, x-sharded."""
    n_x, n_y, m = n
    f_y, f_s = shape[1], shape[2]
    nd = mesh.shape[axis]
    r = _ceil_div(n_x, nd)
    xs = P(axis, None, None)
    psi = _constrain(_rows_to(psi, nd * r), mesh, xs)
    fy = _rows_to(fy, F.spectral_rows(f_y, nd))  # padded spectrum rows: f_y = 0, spectrum 0
    n_fz = fz.shape[0]

    def local(psi_l, fy_l, fx_, fs_, fz_, ph):
        spec = F.rfftn_local(psi_l, axis, shape) * ph[None, None, :]  # (P, Q/n, S//2 + 1)
        stolt = _stolt(spec, fx_, fy_l, fs_, fz_, interp)  # per (f_x, f_y) column: local
        b = F.xy_inverse_local(stolt, axis, f_y, r, n_y)  # (r, N_y, M − 1), x-sharded
        # the output spectrum holds f_z = fs[1 : M] only: pad, inverse over z, crop
        b = jnp.concatenate([jnp.zeros(b.shape[:2] + (1,), b.dtype), b,
                             jnp.zeros(b.shape[:2] + (f_s - 1 - n_fz,), b.dtype)], axis=2)
        vol = jnp.fft.ifft(b, axis=2)[..., :m]
        return jnp.abs(vol) ** 2

    out = _smap(local, mesh, (xs, P(axis), P(), P(), P(), P()), xs)(psi, fy, fx, fs, fz, phase)
    return out if nd * r == n_x else out[:n_x]


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def resolve_mesh(measurement, mesh: Mesh | None, axis: str | None):
    """``(mesh, axis)``: as given, else the mesh the data is sharded over pairs on, else every
    device on one axis."""
    if mesh is None:
        found = data_pair_axis(getattr(measurement, "data", None))
        if found is not None and axis in (None, found[1]):
            return found
        mesh = make_mesh()
    _check_axis(mesh, axis, "axis")
    return mesh, mesh.axis_names[0] if axis is None else axis


def lct(measurement: Measurement, grid=None, *, mesh: Mesh | None = None,
        axis: str | None = None, snr: float = 0.1, falloff: bool = True,
        radiometric: str = "auto", interp: str = "linear", n_v: int | None = None,
        nmo: bool = False, dtype=None, return_info: bool = False):
    """:func:`nlosjax.baselines.lct` with its padded grids sharded over ``axis`` of ``mesh``.

    Parameters
    ----------
    measurement, grid, snr, falloff, radiometric, interp, n_v, nmo, dtype, return_info
        As :func:`nlosjax.baselines.lct` (same defaults, same volume to rounding).
    mesh : Mesh, optional
        Default: the mesh the data is sharded over pairs on
        (:func:`nlosjax.distributed.shard_measurement`), else every device on one axis.
    axis : str, optional
        Mesh axis to split over (default: the data's pair axis, else the mesh's first axis).

    Returns
    -------
    albedo on ``grid`` (x-sharded when the grid's x-rows are the lattice's); with
    ``return_info`` also the info dict of the single-device function plus ``"devices"`` and
    ``"per_device_fft_mb"``.
    """
    mesh, axis = resolve_mesh(measurement, mesh, axis)
    measurement, lat = _confocal_input(measurement, nmo)
    st = lct_setup(measurement.scan, measurement.time, lat, grid, snr=snr, falloff=falloff,
                   radiometric=radiometric, interp=interp, n_v=n_v, dtype=dtype)
    R = lct_sharded_core(st.data(measurement), *st.arrays(), st.shape, st.n, st.power, mesh,
                         axis)
    return _with_devices(st.finish(R, return_info), mesh, axis, return_info)


def fk(measurement: Measurement, grid=None, *, mesh: Mesh | None = None,
       axis: str | None = None, falloff: bool = True, interp: str = "linear", nmo: bool = False,
       dtype=None, return_info: bool = False):
    """:func:`nlosjax.baselines.fk` with its padded grids sharded over ``axis`` of ``mesh``.

    Parameters as :func:`lct` (the method options as :func:`nlosjax.baselines.fk`).
    """
    mesh, axis = resolve_mesh(measurement, mesh, axis)
    measurement, lat = _confocal_input(measurement, nmo)
    st = fk_setup(measurement.scan, measurement.time, lat, grid, falloff=falloff,
                  interp=interp, dtype=dtype)
    vol = fk_sharded_core(st.psi(measurement), *st.arrays(), st.shape, st.n, st.interp, mesh,
                          axis)
    return _with_devices(st.finish(vol, return_info), mesh, axis, return_info)


def _with_devices(out, mesh, axis, return_info):
    if not return_info:
        return out
    albedo, info = out
    n = mesh.shape[axis]
    return albedo, {**info, "devices": n, "per_device_fft_mb": info["fft_mb"] / n}


def abstract_args(st: LCTSetup | FKSetup, mesh: Mesh | None = None, axis: str | None = None):
    """Abstract arguments (:class:`jax.ShapeDtypeStruct`) of a core for ``st``; the data
    x-sharded over ``axis`` of ``mesh`` (as a pair-sharded measurement gives it), or on one
    device with ``mesh=None``. For the memory planner: nothing is allocated."""
    n_x, n_y, _ = st.n
    # LCT: the transients from bin k0 on; f-k: the amplitude psi with the wall at sample 0
    data_shape = (n_x, n_y, len(st.src) - 1) if isinstance(st, LCTSetup) else st.n
    sh = None
    if mesh is not None:
        nd = mesh.shape[axis]
        sh = NamedSharding(mesh, P(axis, None, None) if n_x % nd == 0 else P())
    d = jax.ShapeDtypeStruct(data_shape, jnp.dtype(st.dt), sharding=sh)
    rest = tuple(jax.ShapeDtypeStruct(np.shape(a), a.dtype) for a in st.arrays())
    return (d,) + rest
