"""Fast backprojection of confocal scans on a planar wall: a convolution in ``(x, y, (ct/2)²)``.

On a planar wall ``z = z_w`` a confocal pair at wall point ``p`` sees voxel ``x`` at half path
``r = |x − p|`` with ``r² = |Δ|² + u``: ``Δ`` the lateral offset, ``u = (z − z_w)²``. The
backprojection of transients ``i`` (core operator, any ``falloff``/``interp``/``cosines``) is

    b(x_v) = Σ_p w(q) G_p(q),   q = u_v + |Δ_pv|²,   G_p(q) = Σ_k h_k(2√q) · i[p, k],

with ``h_k`` the core's time kernel (``"linear"``: triangle between bin centres; ``"nearest"``:
the bin holding the path), and ``w(q) = 1`` for the alternative backprojection (``falloff=False``,
paper Eq. 7), ``1/q²`` with the falloff ``1/|x − p|⁴``, times ``u/q`` with the Lambertian wall
cosines. Once every transient is resampled onto a uniform ladder in ``q = (ct/2)²``, ``b`` is a
convolution in ``(x, y)`` and a correlation in ``q`` with the light-cone kernel
``δ(q' − q − |Δ|²)`` (the transpose of the LCT's forward model).

How it is computed here:

1. ``G_p`` is evaluated *exactly* (the core's kernel, ``jnp.interp``) at ``L`` ladder nodes
   ``q_n = q_s + n·Δq`` (tapered to zero a few nodes outside the range in use, so that its
   periodic extension is continuous) and transformed along ``q`` (``rfft``);
2. in that Fourier domain the shift by ``|Δ|² = Δx² + Δy²`` is the phase
   ``exp(2πi k (Δx² + Δy²)/(LΔq))``, which *factors* into an x chirp and a y chirp: the lateral
   convolution is separable, applied either as two batched matrix products (``lateral="matmul"``,
   any tensor-product scan grid and any voxel columns) or as 1-D FFT convolutions on a common
   lattice (``lateral="fft"``, ``O(n³ log n)``; a voxel lattice finer than the scan lattice by an
   integer factor is handled by zero-filling the scan lattice, a coarser one by keeping every
   ``L``-th column, any offset by shifting the lag values);
3. the result is evaluated at the voxel depths ``u_v`` from the same Fourier series (one more
   matrix product), so no interpolation in ``q`` is done besides the trigonometric one.

Cost: ``O(L·m²·log L)`` for the transforms plus ``O(F·n·m·(n + m))`` for the dense lateral
products (``m`` scan points and ``n`` voxel columns per axis, ``F = L/2 + 1``) or
``O(F·n²·log n)`` with ``lateral="fft"``; ``L ≈ (u_max − u_min + max |Δ|²)/Δq`` is about the
number of time bins times ``oversample`` times ``r_max/r_ref``. On 2 CPU cores the dense products
win up to ~160 columns per axis (``lateral="auto"``).

The only approximation is the trigonometric interpolation of each ``G_p`` between ladder nodes;
the ladder step is ``Δq = r_ref·w/oversample``: ``oversample`` nodes per time bin at depth
``r_ref`` (the shallowest voxel, but at least a tenth of the largest half path), and more
nodes per bin deeper down.

**Measured** (``python benchmarks/bench_baselines.py --cases fastbp``; Intel Xeon (KVM, AVX-512)
2 cores shared with other jobs, jax 0.10.2 CPU, float32): confocal 64×64 on a 0.5 m wall,
512 bins of 5 mm, into 64³ voxels on z ∈ [0.2, 0.8] m, against the exact voxel-driven
``nlosjax.backproject(meas, grid, falloff=False, interp=...)`` (2.1–3.9 s on this machine).
Relative L2 error of the volume, and speed-up with the plan reused (best of 3 calls):

=========  ==========  ============  ============  ============  ==================
interp     oversample  U(0,1) noise  N(0,1) noise  scene (SPAD)  speed-up
=========  ==========  ============  ============  ============  ==================
linear     0.5         1.7e-3        2.4e-1        1.4e-3        29–66×
linear     1 (default) 4.8e-4        6.5e-2        4.4e-4        17–22×
linear     2           1.9e-4        2.6e-2        1.8e-4        6.5–10×
linear     4           6.5e-5        8.8e-3        5.9e-5        3.9–5.6×
nearest    1 (default) 3.5e-3        3.9e-1        6.2e-3        12–16×
nearest    4           1.8e-3        2.0e-1        2.3e-3        1.7–2.5×
=========  ==========  ============  ============  ============  ==================

The scene is block letters and a plane rendered with the Lambertian cosines, SPAD noise
(2·10⁶ photons, 6 mm jitter, background). Its transients are smooth on the scale of the jitter,
so the default ``oversample=1`` meets the 1 % target with a margin of 20×; zero-mean white noise
(a kink of the piecewise-linear ``G`` in every bin) is the worst case and needs
``oversample=4``; ``interp="nearest"`` (a piecewise-constant ``G``, a jump in every bin)
converges only like the square root of the ladder step. The first call also builds the plan and
compiles: 0.4–3 s, i.e. 1–6× faster than the exact operator once, then 17–22× per call (plans
are cached, :func:`clear_plan_cache`). Memory: the chirp matrices, ``3·F·n·m`` reals per axis
(``F = L/2 + 1`` frequencies; 50 MB here), and the ``(F, n_x, n_y)`` lateral products of as many
frequencies at a time as keep each within 64 MB (:func:`frequencies_per_step`: all of them here;
a kernel PSF window of 255×255 voxels with 6076 frequencies takes them 258 at a time).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import Scan, TimeAxis, VolumeGrid
from ..lattice import infer_lattice
from ..measurement import Measurement
from ._kernels import fast_len, lag_values
from ._lattice import confocal_lattice, grid_axes_np

__all__ = ["fast_confocal_backproject", "fast_backprojection_applies", "FastBackprojector",
           "fast_backprojector", "fast_backprojection_sizes", "clear_plan_cache", "tensor_axes",
           "tensor_lattice", "fast_backproject_windows", "psf_windows",
           "frequencies_per_step", "DEFAULT_OVERSAMPLE"]

DEFAULT_OVERSAMPLE = 1.0
LATERAL = ("auto", "matmul", "fft")
MATMUL_MAX = 160  # lateral="auto": dense products up to this many columns per axis
# fast_backproject_windows: one plan for the windows' union while its dense lateral operators
# stay under this size (a 64² scan's kernel into 64³: 0.4–0.6 GB), a plan per window beyond
WINDOWS_UNION_MAX_BYTES = 2**30
#: _apply's loop over frequencies: the largest lateral temporary of one step stays under this
CHUNK_BYTES = 2**26
CHIRP_BLOCK = 2**20  # chirp phases computed per block on the host (float64 values)
_TAPER = 12  # ladder nodes of the cos² taper at each end
_R_FLOOR = 0.1  # r_ref >= this fraction of the largest half path in use
_RATIO_TOL = 1e-3
_POS_TOL = 1e-4
_CACHE_MAX = 2
_PLANS: collections.OrderedDict = collections.OrderedDict()


# ---------------------------------------------------------------------------------------------
# applicability
# ---------------------------------------------------------------------------------------------
def tensor_lattice(scan: Scan, name: str = "scan"):
    """The :class:`nlosjax.lattice.WallLattice` of a confocal scan on a planar wall.

    The points may be listed in any order and need not be evenly spaced (a tensor-product grid
    is enough for ``lateral="matmul"``).

    Raises
    ------
    ValueError
        Naming the problem: not confocal, not a tensor-product grid, or a non-planar wall.
    """
    if not isinstance(scan, Scan):
        raise ValueError(f"{name}: expected a nlosjax.Scan, got {type(scan).__name__}")
    if scan.kind != "confocal":
        raise ValueError(f"{name}: the fast backprojection needs a confocal scan, got "
                         f"{scan.kind!r} (use nlosjax.backproject for non-confocal scans)")
    return infer_lattice(scan.sensor_points, f"{name}.sensor_points")


def tensor_axes(scan: Scan, name: str = "scan"):
    """``(xs, ys, z_wall)`` of a confocal lattice scan (:func:`tensor_lattice`), axes increasing."""
    wl = tensor_lattice(scan, name)
    return wl.xs, wl.ys, wl.z_wall


def _uniform_ratio(scan_pitch, voxel_pitch, n):
    """``(L_scan, L_vox)`` in units of the finer pitch, or None if not integer multiples."""
    fine = min(scan_pitch, voxel_pitch)
    r = max(scan_pitch, voxel_pitch) / fine
    k = max(1, round(r))
    if abs(r - k) * n > _RATIO_TOL * k:
        return None
    return (k, 1) if scan_pitch >= voxel_pitch else (1, k)


def _check_grid(grid, z_wall):
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
    gz = grid_axes_np(grid)[2]
    if gz[0] <= z_wall:
        raise ValueError(f"grid: the first voxel centres (z = {gz[0]:.4g} m) are not in front "
                         f"of the wall (z = {z_wall:.4g} m)")


def _fft_lattice(scan, grid, lat=None):
    """Per axis ``(pitch_fine, L_scan, L_vox, offset)`` for ``lateral="fft"``, or a reason.

    ``lat``: the scan's :func:`confocal_lattice` (or the reason it has none), when known."""
    if lat is None:
        try:
            lat = confocal_lattice(scan, "scan")
        except ValueError as exc:
            return str(exc)
    if isinstance(lat, str):
        return lat
    out = []
    for a, g in enumerate(grid_axes_np(grid)[:2]):
        vp = float(g[1] - g[0]) if len(g) > 1 else lat.pitch[a]
        r = _uniform_ratio(lat.pitch[a], vp, max(len(g), lat.shape[a]))
        if r is None:
            return (f"grid: the voxel pitch along {'xy'[a]} ({vp:.4g} m) and the scan pitch "
                    f"({lat.pitch[a]:.4g} m) are not integer multiples of one another "
                    "(lateral='fft' needs a common lattice; lateral='matmul' does not)")
        ls, lv = r
        h = lat.pitch[a] / ls
        out.append((h, ls, lv, float(g[0] - lat.origin[a])))
    return out, lat


def fast_backprojection_applies(scan: Scan, grid: VolumeGrid, *, cosines: bool = False) -> bool:
    """Whether :func:`fast_confocal_backproject` can compute this backprojection.

    True when the scan is confocal, taken on a grid (``grid_shape``; points
    ``(xs[i], ys[j], z_w)``), the wall is planar (``z = const``) and the voxel grid lies in
    front of it. Any lateral voxel lattice is fine (finer, coarser or offset from the scan).
    With ``cosines=True`` the wall normals must also be (0, 0, 1).
    """
    try:
        _, _, z_w = tensor_axes(scan)
        _check_grid(grid, z_w)
    except ValueError:
        return False
    return not (cosines and not _normals_are_z(scan))


def _normals_are_z(scan: Scan) -> bool:
    n = np.asarray(scan.sensor_normals, np.float64)
    return bool(np.allclose(n, [0.0, 0.0, 1.0], atol=1e-6))


# ---------------------------------------------------------------------------------------------
# the plan
# ---------------------------------------------------------------------------------------------
class FastBackprojector(eqx.Module):
    """A prepared fast backprojection for one (scan, time axis, grid, options).

    Call it with the transients ``(n_pairs, n_bins)`` (pair order of the scan) to get the
    ``(n_x, n_y, n_z)`` volume. Build with :func:`fast_backprojector`.

    Attributes
    ----------
    q_ladder : (L,) array
        Ladder nodes ``q_n`` (m²), ``q = (path/2)²``.
    q_weight : (L,) array
        Taper × falloff/cosine weight on ``q``.
    lat_x, lat_y : tuple of arrays
        Lateral operators: ``(Re, Im, Re + Im)`` of the chirp matrices ``(F, n_vox, n_scan)``
        (``matmul``) or the chirps' transforms ``(F, P)`` (``fft``).
    depth : tuple of arrays
        ``(Re, Im)`` of the ``(n_z, F)`` evaluation of the Fourier series at the voxel depths.
    u_weight : (n_z,) array or None
        Output weight (``u`` with cosines).
    order : (n_pairs,) int array or None
        Pair index of each lattice node, x-major (``None``: the pairs already are).
    """

    q_ladder: jax.Array
    q_weight: jax.Array
    bin_centres: jax.Array
    lat_x: tuple
    lat_y: tuple
    depth: tuple
    u_weight: jax.Array | None
    order: jax.Array | None
    # arrays, not static fields: the compiled program depends on shapes only, so a plan for
    # another time offset or grid placement of the same sizes (every PSF of a kernel, another
    # capture of the same setup) reuses it
    t0: jax.Array
    bin_width: jax.Array
    dq: jax.Array
    q_start: jax.Array
    n_bins: int = eqx.field(static=True)
    interp: str = eqx.field(static=True)
    lateral: str = eqx.field(static=True)
    scan_shape: tuple[int, int] = eqx.field(static=True)
    vox_shape: tuple[int, int, int] = eqx.field(static=True)
    steps: tuple[tuple[int, int], tuple[int, int]] = eqx.field(static=True)
    info: tuple[tuple[str, float | str | int], ...] = eqx.field(static=True)

    def __call__(self, data):
        n = self.scan_shape[0] * self.scan_shape[1]
        if data.shape != (n, self.n_bins):
            raise ValueError(f"data: expected shape (n_pairs, n_bins) = {(n, self.n_bins)}, got "
                             f"{tuple(data.shape)}")
        return _apply(self, data.astype(self.q_ladder.dtype))

    def with_t0(self, t0) -> FastBackprojector:
        """This plan reading transients whose time axis starts at ``t0`` (m of path; may be
        traced: the backprojection is differentiable in it). The ladder stays the planned
        one, so shifts well under a bin keep its coverage."""
        t0 = jnp.asarray(t0, self.t0.dtype)
        return eqx.tree_at(lambda p: (p.t0, p.bin_centres), self,
                           (t0, self.bin_centres - self.t0 + t0))

    @property
    def stats(self) -> dict:
        """Sizes of the computation: ladder step and length, lateral route, memory."""
        return {**dict(self.info), "dq_m2": float(self.dq), "ladder_start_m2": float(self.q_start)}


def _ladder_values(plan: FastBackprojector, data):
    """``G_p(q_n)``: every transient at path ``2√q_n`` with the core's time kernel."""
    path = 2.0 * jnp.sqrt(jnp.maximum(plan.q_ladder, 0.0))
    if plan.interp == "linear":
        pad = jnp.pad(data, ((0, 0), (1, 1)))
        return jax.vmap(lambda d: jnp.interp(path, plan.bin_centres, d, left=0.0,
                                             right=0.0))(pad)
    k = jnp.floor((path - plan.t0) / plan.bin_width).astype(jnp.int32)
    ok = (k >= 0) & (k < plan.n_bins) & (plan.q_ladder >= 0)
    return jnp.where(ok[None, :], jnp.take(data, jnp.clip(k, 0, plan.n_bins - 1), axis=-1), 0.0)


def _three_products(prod, ar, ai, c):
    """``prod(a_r + i a_i, c_r + i c_i)`` of a bilinear real ``prod`` with three real products;
    ``c = (c_r, c_i, c_r + c_i)``."""
    cr, ci, cs = c
    p1, p2, p3 = prod(ar, cr), prod(ai, ci), prod(ar + ai, cs)
    return p1 - p2, p3 - p1 - p2


def _lateral_matmul(gr, gi, plan):
    # y: T[k] = G[k] @ Cy[k]ᵀ, x: B[k] = Cx[k] @ T[k]; both axes' operators are
    # (F, n_vox, n_scan), so one array serves both where their lags agree, and the y product
    # contracts Cy's last axis
    tr, ti = _three_products(lambda a, c: jnp.einsum("fab,fvb->fav", a, c), gr, gi, plan.lat_y)
    return _three_products(lambda a, c: c @ a, tr, ti, plan.lat_x)


def _fft_axis(x, chirp_hat, axis, n_in, step_in, n_out, step_out):
    """Convolution along ``axis`` (1 or 2) on the common lattice via a 1-D FFT."""
    P = chirp_hat.shape[1]
    shape = list(x.shape)
    shape[axis] = P
    buf = jnp.zeros(shape, x.dtype)
    idx = [slice(None)] * 3
    idx[axis] = slice(0, (n_in - 1) * step_in + 1, step_in)
    buf = buf.at[tuple(idx)].set(x)
    kh = chirp_hat[:, :, None] if axis == 1 else chirp_hat[:, None, :]
    y = jnp.fft.ifft(jnp.fft.fft(buf, axis=axis) * kh, axis=axis)
    idx[axis] = slice(0, (n_out - 1) * step_out + 1, step_out)
    return y[tuple(idx)]


def _lateral_fft(gr, gi, plan):
    (lsx, lvx), (lsy, lvy) = plan.steps
    n_sx, n_sy = plan.scan_shape
    n_vx, n_vy, _ = plan.vox_shape
    g = jax.lax.complex(gr, gi)
    g = _fft_axis(g, jax.lax.complex(*plan.lat_y), 2, n_sy, lsy, n_vy, lvy)
    g = _fft_axis(g, jax.lax.complex(*plan.lat_x), 1, n_sx, lsx, n_vx, lvx)
    return jnp.real(g), jnp.imag(g)


def _spectrum(plan: FastBackprojector, data):
    """``(F, n_sx, n_sy)``: the transients on the ladder, transformed along ``q``, on the
    scan lattice."""
    g = _ladder_values(plan, data) * plan.q_weight[None, :]  # (n_pairs, L)
    gh = jnp.fft.rfft(g, axis=-1)  # (n_pairs, F)
    if plan.order is not None:
        gh = gh[plan.order]
    return gh.T.reshape(gh.shape[-1], *plan.scan_shape)


def frequencies_per_step(lateral: str, scan_shape, vox_shape, lattice, itemsize: int,
                         frequencies: int) -> int:
    """Frequencies per step of the backprojection's loop over them: as many as keep its
    largest lateral temporary within :data:`CHUNK_BYTES` (all of them when they fit).

    ``lateral``, ``scan_shape``, ``lattice`` and ``frequencies`` as
    :func:`fast_backprojection_sizes` returns them; ``vox_shape`` the grid's shape;
    ``itemsize`` the real dtype's (bytes)."""
    (n_sx, _), (n_vx, n_vy) = scan_shape, tuple(vox_shape)[:2]
    if lateral == "matmul":  # real (F, n_sx, n_vy) and (F, n_vx, n_vy) products
        per = itemsize * max(n_sx * n_vy, n_vx * n_vy)
    else:  # complex (F, n_sx, P_y) and (F, P_x, n_vy) transforms
        per = 2 * itemsize * max(n_sx * lattice[1], lattice[0] * n_vy)
    return int(max(1, min(frequencies, CHUNK_BYTES // per)))


def _frequency_chunk(plan: FastBackprojector, F: int) -> int:
    lattice = None if plan.lateral == "matmul" else (plan.lat_x[0].shape[1],
                                                      plan.lat_y[0].shape[1])
    return frequencies_per_step(plan.lateral, plan.scan_shape, plan.vox_shape, lattice,
                                jnp.dtype(plan.q_ladder.dtype).itemsize, F)


def _lateral_depth(plan: FastBackprojector, gh, lat_x, lat_y, depth):
    """``Σ_k E[:, k] · (C_x[k] G[k] C_y[k]ᵀ)`` over the frequencies ``k`` of ``gh``, whose
    lateral and depth operators are ``lat_x``, ``lat_y``, ``depth``: ``(n_z, n_vx·n_vy)``."""
    part = dataclasses.replace(plan, lat_x=lat_x, lat_y=lat_y)
    gr, gi = jnp.real(gh), jnp.imag(gh)
    if plan.lateral == "matmul":
        br, bi = _lateral_matmul(gr, gi, part)
    else:
        br, bi = _lateral_fft(gr, gi, part)
    (er, ei), F = depth, gh.shape[0]
    return er @ br.reshape(F, -1) - ei @ bi.reshape(F, -1)


@functools.partial(jax.jit, static_argnames=("chunk",))
def _apply(plan: FastBackprojector, data, chunk: int | None = None):
    """The backprojection of ``data``, ``chunk`` frequencies per step (default
    :func:`_frequency_chunk`; the sum is the same to rounding)."""
    n_vx, n_vy, n_vz = plan.vox_shape
    gh = _spectrum(plan, data)
    F = gh.shape[0]
    C = _frequency_chunk(plan, F) if chunk is None else max(1, min(int(chunk), F))
    if C >= F:
        out = _lateral_depth(plan, gh, plan.lat_x, plan.lat_y, plan.depth)
    else:
        # a loop over chunks of frequencies: the lateral products of every frequency at
        # once were 1.6 GB temporaries each for a PSF window of SU's kernel (255×255 voxels,
        # 6076 frequencies; 10 GB resident, more system time in page faults than compute)
        def frequencies(start, size):
            cut = functools.partial(jax.lax.dynamic_slice_in_dim, start_index=start,
                                    slice_size=size)
            return _lateral_depth(plan, cut(gh, axis=0),
                                  tuple(cut(a, axis=0) for a in plan.lat_x),
                                  tuple(cut(a, axis=0) for a in plan.lat_y),
                                  tuple(cut(a, axis=1) for a in plan.depth))

        n = F // C
        out = jax.lax.fori_loop(0, n, lambda i, acc: acc + frequencies(i * C, C),
                                jnp.zeros((n_vz, n_vx * n_vy), gh.real.dtype))
        if F > n * C:
            out = out + frequencies(n * C, F - n * C)
    out = out.reshape(n_vz, n_vx, n_vy).transpose(1, 2, 0)
    if plan.u_weight is not None:
        out = out * plan.u_weight[None, None, :]
    return out


def fast_backprojector(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, falloff: bool = False,
                       interp: str = "linear", cosines: bool = False,
                       oversample: float = DEFAULT_OVERSAMPLE, lateral: str = "auto",
                       dtype=None, cache: bool = True) -> FastBackprojector:
    """Prepare the fast backprojection of a confocal planar grid scan onto ``grid``.

    Parameters
    ----------
    scan : Scan
        Confocal scan with ``grid_shape`` on a planar wall.
    time : TimeAxis
        Time axis (m of path).
    grid : VolumeGrid
        Voxel grid in front of the wall.
    falloff, interp, cosines
        As in :func:`nlosjax.backproject`.
    oversample : float
        Ladder nodes per time bin at the reference depth (see the module docstring); the error
        falls and the cost grows with it.
    lateral : {"auto", "matmul", "fft"}
        How the separable lateral convolution is applied: dense products (any grids) or 1-D FFTs
        on a common lattice (the voxel and scan pitches integer multiples of one another).
        ``"auto"``: ``"matmul"`` up to ``MATMUL_MAX`` columns per axis, else ``"fft"`` when the
        lattices allow it.
    dtype : optional
        float32 (default) or float64.
    cache : bool
        Keep the last plans for reuse by later calls with the same geometry
        (:func:`clear_plan_cache`).

    Raises
    ------
    ValueError
        When the fast path does not apply (the message names the reason).
    """
    wl = tensor_lattice(scan)
    xs, ys, z_w = wl.xs, wl.ys, wl.z_wall
    order = None if wl.is_identity else wl.order
    _check_grid(grid, z_w)
    if interp not in ("linear", "nearest"):
        raise ValueError(f"interp: expected 'linear' or 'nearest', got {interp!r}")
    for name, v in (("falloff", falloff), ("cosines", cosines), ("cache", cache)):
        if not isinstance(v, bool | np.bool_):
            raise ValueError(f"{name}: expected True or False, got {v!r}")
    if cosines and not _normals_are_z(scan):
        raise ValueError("scan.sensor_normals: the fast backprojection with cosines=True needs "
                         "wall normals (0, 0, 1)")
    oversample = float(oversample)
    if not (math.isfinite(oversample) and oversample > 0):
        raise ValueError(f"oversample: expected a positive number, got {oversample}")
    dt = jnp.dtype(jnp.float32 if dtype is None else dtype)
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"dtype: expected a floating dtype, got {dt}")
    if dt == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype: float64 needs jax.config.update('jax_enable_x64', True)")
    lateral, fl = _resolve_lateral(scan, grid, xs, ys, lateral)
    t0, w, n_t = float(time.t0), float(time.bin_width), int(time.n_bins)
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    key = (xs.tobytes(), ys.tobytes(), None if order is None else order.tobytes(), z_w,
           t0, w, n_t, tuple(lo), tuple(hi), grid.shape, bool(falloff), interp, bool(cosines),
           oversample, lateral, str(dt))
    if cache and key in _PLANS:
        _PLANS.move_to_end(key)
        return _PLANS[key]
    plan = _build(xs, ys, z_w, t0, w, n_t, grid, bool(falloff), interp, bool(cosines),
                  oversample, lateral, fl, dt)
    if order is not None:
        plan = eqx.tree_at(lambda q: q.order, plan, jnp.asarray(order, jnp.int32),
                           is_leaf=lambda x: x is None)
    if cache:
        _PLANS[key] = plan
        while len(_PLANS) > _CACHE_MAX:
            _PLANS.popitem(last=False)
    return plan


def clear_plan_cache() -> None:
    """Forget the cached fast-backprojection plans."""
    _PLANS.clear()


def _reach(t0, w, n_t, interp):
    """``q`` beyond which every transient is zero (the last path with weight, halved, squared)."""
    reach = t0 + (n_t + (0.5 if interp == "linear" else 0.0)) * w
    return (max(reach, 0.0) / 2) ** 2


def _ladder(u, r_min, q_hi, oversample, w):
    """Ladder start, step, length, nodes and taper covering ``[u[0], q_hi]``."""
    q0 = float(u[0])
    r_ref = max(r_min, _R_FLOOR * math.sqrt(q_hi))
    dq = r_ref * w / oversample
    n_core = int(math.ceil((q_hi - q0) / dq)) + 1
    L = fast_len(n_core + 2 * _TAPER)
    qs = q0 - _TAPER * dq
    taper = np.zeros(L)
    ramp = np.sin(0.5 * np.pi * (np.arange(_TAPER) + 0.5) / _TAPER) ** 2
    taper[:_TAPER] = ramp
    taper[_TAPER:_TAPER + n_core] = 1.0
    end = min(L, _TAPER + n_core + _TAPER)
    taper[_TAPER + n_core:end] = ramp[::-1][:end - _TAPER - n_core]
    return qs, dq, L, qs + dq * np.arange(L), taper


def _lags(xs, ys, z_w, t0, w, n_t, grid, interp):
    """Depths ``u``, lateral lags and the ``q`` range of a fast backprojection (host, cheap)."""
    gx, gy, gz = grid_axes_np(grid)
    u = (gz - z_w) ** 2
    q_data = _reach(t0, w, n_t, interp)
    # a lateral lag with dx^2 >= q_data - u_min only reads q >= q_data, where G = 0: dropping
    # it changes nothing and bounds the lag range (so no wrap-around in the periodic ladder)
    reach2 = q_data - float(u[0])
    dx2 = (gx[:, None] - xs[None, :]) ** 2
    dy2 = (gy[:, None] - ys[None, :]) ** 2
    keep_x, keep_y = dx2 < reach2, dy2 < reach2
    s_max = (float(dx2[keep_x].max()) if keep_x.any() else 0.0) + \
        (float(dy2[keep_y].max()) if keep_y.any() else 0.0)
    q_hi = float(u[-1]) + s_max
    return gz, u, reach2, dx2, dy2, keep_x, keep_y, q_hi


def _resolve_lateral(scan, grid, xs, ys, lateral, lat=None):
    """``(lateral, fft lattice or None)`` for ``lateral`` in :data:`LATERAL`."""
    if lateral not in LATERAL:
        raise ValueError(f"lateral: expected one of {LATERAL}, got {lateral!r}")
    fl = None
    if lateral == "auto":
        big = max(len(xs), len(ys), grid.shape[0], grid.shape[1]) > MATMUL_MAX
        fl = _fft_lattice(scan, grid, lat) if big else None
        lateral = "fft" if big and not isinstance(fl, str) else "matmul"
    if lateral == "fft":
        fl = _fft_lattice(scan, grid, lat) if fl is None else fl
        if isinstance(fl, str):
            raise ValueError(fl)
    return lateral, fl


def fast_backprojection_sizes(scan: Scan, time: TimeAxis, grid: VolumeGrid, *,
                              interp: str = "linear", oversample: float = DEFAULT_OVERSAMPLE,
                              lateral: str = "auto", scan_axes=None, lattice=None) -> dict:
    """Sizes of the arrays of :func:`fast_backprojector` without building it (host arithmetic
    on the axes only; nothing is allocated on the device), for memory estimates.

    ``scan_axes`` (:func:`tensor_axes` of ``scan``) and ``lattice`` (its
    :func:`~nlosjax.baselines.confocal_lattice`, or the message of the error it raised) may be
    passed when already known: repeated calls on one scan then skip them.

    Returns
    -------
    dict
        ``ladder_nodes`` (``L``), ``frequencies`` (``F = L/2 + 1``), ``lateral`` (the route
        ``"auto"`` picks), ``scan_shape`` ``(n_sx, n_sy)`` and ``lattice`` (the padded FFT
        lengths ``(P_x, P_y)`` of ``lateral="fft"``, else ``None``).

    Raises
    ------
    ValueError
        When the fast path does not apply (as :func:`fast_backprojector`).
    """
    xs, ys, z_w = tensor_axes(scan) if scan_axes is None else scan_axes
    _check_grid(grid, z_w)
    oversample = float(oversample)
    if not (math.isfinite(oversample) and oversample > 0):
        raise ValueError(f"oversample: expected a positive number, got {oversample}")
    lateral, fl = _resolve_lateral(scan, grid, xs, ys, lateral, lattice)
    t0, w, n_t = float(time.t0), float(time.bin_width), int(time.n_bins)
    gz, u, _, _, _, _, _, q_hi = _lags(xs, ys, z_w, t0, w, n_t, grid, interp)
    L = _ladder(u, float(gz[0] - z_w), q_hi, oversample, w)[2]
    padded = None
    if lateral == "fft":
        axes, lat = fl
        padded = tuple(fast_len((grid.shape[a] - 1) * lv + 1 + (lat.shape[a] - 1) * ls)
                       for a, (_, ls, lv, _) in enumerate(axes))
    return {"ladder_nodes": int(L), "frequencies": int(L // 2 + 1), "lateral": lateral,
            "scan_shape": (len(xs), len(ys)), "lattice": padded}


def _build(xs, ys, z_w, t0, w, n_t, grid, falloff, interp, cosines, oversample, lateral, fl,
           dt):
    gz, u, reach2, dx2, dy2, keep_x, keep_y, q_hi = _lags(xs, ys, z_w, t0, w, n_t, grid, interp)
    qs, dq, L, q, taper = _ladder(u, float(gz[0] - z_w), q_hi, oversample, w)
    weight = taper.copy()
    qc = np.clip(q, u[0], None)  # the weights below the first voxel are never read
    if falloff:
        weight /= qc**2
    if cosines:
        weight /= qc
    T = L * dq
    F = L // 2 + 1
    k = np.arange(F)
    alpha = np.where(k == 0, 1.0, 2.0)
    if L % 2 == 0:
        alpha[-1] = 1.0
    alpha /= L

    # the chirps' cos/sin in the plan's dtype: the phases are reduced to [0, 1) in float64
    # first, so float32 loses nothing the float32 plan keeps (2π·6e-8 rad), and the complex128
    # exponential was 70 % of a kernel PSF's host time (SU, 64³: 1.8 of 2.6 s)
    real = np.float32 if dt == jnp.float32 else np.float64

    def chirp(d2, keep=None):  # (F, ...) cos and sin of 2π k d2 / T, zero where not kept
        # in place and real: the complex temporaries took half of a union plan's 0.5 s of
        # host time (the same values); a few frequencies at a time, so the float64 phases
        # never take the whole (F, ...) array (a PSF window's 6076 × 255 × 64: 0.8 GB)
        x = d2 / T
        c, s = np.empty((F,) + x.shape, real), np.empty((F,) + x.shape, real)
        step = max(1, CHIRP_BLOCK // max(1, x.size))
        for k0 in range(0, F, step):
            ph = np.multiply.outer(k[k0:k0 + step], x)
            # the phases are ≥ 0 (squared lags), where ``ph − ⌊ph⌋`` is ``ph mod 1`` exactly,
            # and 5× faster than ``np.mod`` (11 against 2 ns a value)
            ph -= np.floor(ph)
            ph *= 2 * np.pi
            ang = ph.astype(real)
            np.cos(ang, out=c[k0:k0 + step])
            np.sin(ang, out=s[k0:k0 + step])
        if keep is not None:
            c *= keep
            s *= keep
        return c, s

    steps = ((1, 1), (1, 1))
    if lateral == "matmul":
        cxr, cxi = chirp(dx2, keep_x[None])
        lat_x = tuple(jnp.asarray(a, dt) for a in (cxr, cxi, cxr + cxi))
        mem = cxr.size * 3 * dt.itemsize
        if np.array_equal(dx2, dy2):
            # a square scan and window centred alike: the y operators are the x ones
            # (computed and held once: SU's 128³ grid and six of its nine kernel PSF windows)
            lat_y = lat_x
        else:
            cyr, cyi = chirp(dy2, keep_y[None])  # (F, n_vy, n_sy), as lat_x
            lat_y = tuple(jnp.asarray(a, dt) for a in (cyr, cyi, cyr + cyi))
            mem += cyr.size * 3 * dt.itemsize
    else:
        axes, lat = fl
        hats = []
        for a, (h, ls, lv, off) in enumerate(axes):
            n_vox_pos = (grid.shape[a] - 1) * lv + 1
            P = fast_len(n_vox_pos + (lat.shape[a] - 1) * ls)
            lag2 = lag_values(P, n_vox_pos, h, off) ** 2
            c, s_ = chirp(lag2, (lag2 < reach2)[None])
            hats.append(np.fft.fft(c + 1j * s_, axis=1))
        lat_x = tuple(jnp.asarray(a, dt) for a in (hats[0].real, hats[0].imag))
        lat_y = tuple(jnp.asarray(a, dt) for a in (hats[1].real, hats[1].imag))
        steps = ((axes[0][1], axes[0][2]), (axes[1][1], axes[1][2]))
        mem = (hats[0].size + hats[1].size) * 2 * dt.itemsize
    e = alpha[None, :] * np.exp(2j * np.pi * np.mod(np.multiply.outer((u - qs) / T, k), 1.0))
    centres = t0 + w * (np.arange(-1, n_t + 1) + 0.5)
    info = (("lateral", lateral), ("ladder_nodes", L), ("frequencies", F),
            ("lateral_operator_mb", mem / 2**20), ("oversample", oversample))
    return FastBackprojector(
        q_ladder=jnp.asarray(q, dt), q_weight=jnp.asarray(weight, dt),
        bin_centres=jnp.asarray(centres, dt), lat_x=lat_x, lat_y=lat_y,
        depth=(jnp.asarray(e.real, dt), jnp.asarray(e.imag, dt)),
        u_weight=jnp.asarray(u, dt) if cosines else None, order=None, t0=jnp.asarray(t0, dt),
        bin_width=jnp.asarray(w, dt), dq=jnp.asarray(dq, dt), q_start=jnp.asarray(qs, dt),
        n_bins=n_t, interp=interp, lateral=lateral, scan_shape=(len(xs), len(ys)),
        vox_shape=grid.shape,
        steps=steps, info=info)


def fast_backproject_windows(scan: Scan, time: TimeAxis, los, shape, voxel_size, datas, *,
                             z_min: float, interp: str = "linear", oversample: float = 2.0,
                             dtype=None, progress=None, host: bool | None = None):
    """The fast backprojection of one transient set per window of one voxel lattice.

    Built for the PSFs of a kernel (:func:`nlosjax.gram.psf_stack`): one plan is prepared for
    the windows' union, and each window reads its rows of the union's lateral and depth
    operators (one host build and one compiled program instead of a build and a compilation
    per PSF: a 32×32 scan's kernel into 32³ took 9.3 s instead of 19.9 s). Where the union's
    dense lateral operators would pass :data:`WINDOWS_UNION_MAX_BYTES` (scans and grids of
    hundreds of columns), each window gets a plan of its own instead, as before.

    Parameters
    ----------
    scan, time
        Confocal lattice scan on a planar wall and its time axis.
    los : (n, 3) array
        Lower corners of the windows (m), whole voxels apart; a window may reach behind
        the wall (those layers are zero).
    shape : (3,) ints
        The windows' shape in voxels.
    voxel_size : (3,) array
        Voxel size (m).
    datas : sequence of (n_pairs, n_bins) arrays
        The transients to backproject onto each window.
    z_min : float
        Layers with centres below ``z_min`` (m; in front of the wall) are zero.
    interp : {"linear", "nearest"}
    oversample : float
        Ladder nodes per time bin (see :func:`fast_backprojector`).
    progress : callable, optional
        Wraps the iteration over the windows (a progress bar).
    host : bool, optional
        Run the lateral and depth products in numpy on the host (:func:`_host_windows`)
        rather than as one compiled XLA program; default: on a CPU platform.

    Returns
    -------
    (n, n_x, n_y, n_z) array
    """
    los = np.atleast_2d(np.asarray(los, np.float64))
    shape = tuple(int(n) for n in shape)
    h = np.asarray(voxel_size, np.float64)
    if los.ndim != 2 or los.shape[1] != 3 or len(los) != len(datas) or not len(los):
        raise ValueError(f"los: expected (n, 3) window corners, one per data, got shape "
                         f"{los.shape} for {len(datas)} data")
    off = (los - los.min(axis=0)) / h
    if not np.allclose(off, np.round(off), atol=1e-6):
        raise ValueError("los: expected windows of one voxel lattice (whole voxels apart)")
    off = np.round(off).astype(int)
    # the union starts at the lattice's first layer at or past z_min
    z0 = los.min(axis=0)[2] + h[2] / 2
    skip = max(0, int(np.ceil((z_min - z0) / h[2] - 1e-9)))
    n_union = off.max(axis=0) + np.asarray(shape)
    n_union[2] -= skip
    lo_u = los.min(axis=0) + np.array([0.0, 0.0, skip * h[2]])
    union = VolumeGrid(lo_u, lo_u + n_union * h, tuple(int(n) for n in n_union))
    it = range(len(los)) if progress is None else progress(range(len(los)))
    sizes = fast_backprojection_sizes(scan, time, union, interp=interp, oversample=oversample,
                                      lateral="matmul")
    item = jnp.dtype(jnp.float32 if dtype is None else dtype).itemsize
    if not windows_share_union(sizes, union.shape, item):
        return jnp.stack([_own_window(scan, time, los[j], shape, h, skip - off[j, 2], datas[j],
                                      interp, oversample, dtype) for j in it])
    plan = fast_backprojector(scan, time, union, falloff=False, interp=interp, cosines=False,
                              oversample=oversample, lateral="matmul", dtype=dtype, cache=False)
    kz = shape[2]
    offsets = np.stack([off[:, 0], off[:, 1], off[:, 2] - skip + kz], axis=1)
    if host is None:
        host = _host_products()
    if host:
        return _host_windows(plan, datas, offsets, shape, it)
    # zero depth rows before the union's first layer: the layers of a window behind z_min read
    # them, and every dynamic slice of one size stays in range
    depth = tuple(jnp.concatenate([jnp.zeros((kz, a.shape[1]), a.dtype), a]) for a in plan.depth)
    offsets = jnp.asarray(offsets, jnp.int32)
    return jnp.stack([_apply_window(plan, depth, jnp.asarray(datas[j], plan.q_ladder.dtype),
                                    offsets[j], shape) for j in it])


_window_spectrum = jax.jit(_spectrum)


def _host_products() -> bool:
    """Whether :func:`fast_backproject_windows` runs its products in numpy by default: on a
    CPU platform (:func:`_host_windows`)."""
    return jax.default_backend() == "cpu"


def _host_windows(plan: FastBackprojector, datas, offsets, shape, it):
    """:func:`fast_backproject_windows`'s lateral and depth products on the host, in numpy.

    On a CPU platform the host BLAS runs these batched complex products (one small matrix per
    frequency) faster than XLA's batched dots (on 2 AMD EPYC cores OpenBLAS ``cgemm`` reached
    60–95 GFLOP/s, XLA's real batched dots 22–55), and nothing is compiled but the ladder's
    transform: a 64² scan's nine PSF windows into 64³ (plan build included) took 3.7 s
    instead of 4.1 s in a fresh process, 2.6 s instead of 3.2 s once compiled. The same
    products as :func:`_apply`, in complex arithmetic (the kernel 1.7e-7 apart)."""
    kx, ky, kz = shape
    real = np.dtype(plan.q_ladder.dtype)
    cplx = np.result_type(real, np.complex64)
    cx = (np.asarray(plan.lat_x[0]) + 1j * np.asarray(plan.lat_x[1])).astype(cplx)
    cy = cx if plan.lat_y is plan.lat_x else (
        np.asarray(plan.lat_y[0]) + 1j * np.asarray(plan.lat_y[1])).astype(cplx)
    # zero depth rows before the union's first layer, as in the device route
    er, ei = (np.concatenate([np.zeros((kz, a.shape[1]), real), np.asarray(a)])
              for a in plan.depth)
    F = cx.shape[0]
    out = np.empty((len(offsets), kx, ky, kz), real)
    for j in it:
        gh = np.asarray(_window_spectrum(plan, jnp.asarray(datas[j], real)))
        ox, oy, oz = (int(o) for o in offsets[j])
        t = gh @ cy[:, oy:oy + ky, :].transpose(0, 2, 1)  # (F, n_sx, ky)
        b = (cx[:, ox:ox + kx, :] @ t).reshape(F, kx * ky)
        vals = er[oz:oz + kz] @ np.ascontiguousarray(b.real) - \
            ei[oz:oz + kz] @ np.ascontiguousarray(b.imag)
        out[j] = vals.reshape(kz, kx, ky).transpose(1, 2, 0)
    return jnp.asarray(out)


def psf_windows(scan: Scan, time: TimeAxis, los, shape, voxel_size, datas, *, z_min: float,
                interp: str = "linear", oversample: float = 2.0, dtype=None, progress=None,
                required: bool = False):
    """The PSF windows of a sampled kernel by the fast backprojection
    (:func:`fast_backproject_windows`), or ``None`` where it does not apply to this scan
    (:func:`fast_backprojection_applies`: a confocal lattice on a planar wall) — the
    ``windows`` backend of :func:`nlosjax.gram.psf_stack`. ``required=True`` raises instead
    of returning ``None`` (``fast_bp=True``)."""
    h = np.asarray(voxel_size, np.float64)
    # the test reads the scan and the windows' first depth: one voxel at z_min stands in for
    # every window
    probe = VolumeGrid([0.0, 0.0, z_min - h[2] / 2], [h[0], h[1], z_min + h[2] / 2], (1, 1, 1))
    if not fast_backprojection_applies(scan, probe):
        if required:
            raise ValueError("fast_bp=True: the fast confocal backprojection does not apply "
                             "to this scan (a confocal lattice on a planar wall needed)")
        return None
    return fast_backproject_windows(scan, time, los, shape, voxel_size, datas, z_min=z_min,
                                    interp=interp, oversample=oversample, dtype=dtype,
                                    progress=progress)


def windows_share_union(sizes: dict, union_shape, itemsize: int) -> bool:
    """Whether :func:`fast_backproject_windows` prepares one plan for the windows' union: its
    dense lateral chirp matrices (``sizes`` from :func:`fast_backprojection_sizes` with
    ``lateral="matmul"``) stay within :data:`WINDOWS_UNION_MAX_BYTES`."""
    (n_sx, n_sy), F = sizes["scan_shape"], sizes["frequencies"]
    dense = 3 * F * (union_shape[0] * n_sx + n_sy * union_shape[1]) * itemsize
    return dense <= WINDOWS_UNION_MAX_BYTES


def _own_window(scan, time, lo, shape, h, first, data, interp, oversample, dtype):
    """One window by a plan of its own (lateral route "auto"), from its layer ``first`` (the
    first at or past ``z_min``) on; the layers before are zero."""
    first = max(0, int(first))
    if first >= shape[2]:
        return jnp.zeros(shape, jnp.float32 if dtype is None else dtype)
    z = lo[2] + first * h[2]
    sub = VolumeGrid([lo[0], lo[1], z], [lo[0] + shape[0] * h[0], lo[1] + shape[1] * h[1],
                                         lo[2] + shape[2] * h[2]],
                     (shape[0], shape[1], shape[2] - first))
    vals = fast_backprojector(scan, time, sub, falloff=False, interp=interp,
                              oversample=oversample, dtype=dtype, cache=False)(jnp.asarray(data))
    return jnp.pad(vals, ((0, 0), (0, 0), (first, 0)))


@functools.partial(jax.jit, static_argnames=("shape",))
def _apply_window(plan: FastBackprojector, depth, data, offset, shape):
    kx, ky, kz = shape
    lat_x = tuple(jax.lax.dynamic_slice_in_dim(a, offset[0], kx, axis=1) for a in plan.lat_x)
    lat_y = tuple(jax.lax.dynamic_slice_in_dim(a, offset[1], ky, axis=1) for a in plan.lat_y)
    dep = tuple(jax.lax.dynamic_slice_in_dim(a, offset[2], kz, axis=0) for a in depth)
    window = dataclasses.replace(plan, lat_x=lat_x, lat_y=lat_y, depth=dep, vox_shape=shape)
    return _apply(window, data)


def fast_confocal_backproject(measurement: Measurement, grid: VolumeGrid, *,
                              falloff: bool = False, interp: str = "linear",
                              cosines: bool = False, oversample: float = DEFAULT_OVERSAMPLE,
                              lateral: str = "auto", dtype=None, cache: bool = True):
    """Backprojection ``Aᵀi`` of a confocal planar grid scan by a convolution in ``(x, y, z²)``.

    Computes what ``nlosjax.backproject(measurement, grid, falloff=..., interp=...,
    cosines=...)`` computes, to within the resampling error of the ``q = (ct/2)²`` ladder
    (module docstring: measured error and speed-up).

    Parameters
    ----------
    measurement : Measurement
        Confocal scan on a grid (``scan.grid_shape``) of a planar wall.
    grid : VolumeGrid
        Voxel grid in front of the wall (any lateral lattice).
    falloff : bool
        ``False`` (default): the alternative backprojection ``(A > 0)ᵀ i``; ``True``: with the
        ``1/|x − p|⁴`` falloff.
    interp : {"linear", "nearest"}
        The core's time kernel.
    cosines : bool
        Include the Lambertian wall cosines (wall normals (0, 0, 1)).
    oversample : float
        Ladder nodes per time bin at the reference depth.
    lateral : {"auto", "matmul", "fft"}
        See :func:`fast_backprojector`.
    dtype : optional
        Computation dtype; the data's floating dtype by default (float32 or float64).
    cache : bool
        Reuse the prepared plan of an earlier call with the same geometry.

    Returns
    -------
    (n_x, n_y, n_z) array

    Raises
    ------
    ValueError
        If the scan is not confocal, not on a grid, the wall is not planar, or the grid is not
        in front of the wall (the message names which).
    """
    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    data = measurement.data
    if dtype is None:
        dtype = data.dtype if jnp.issubdtype(data.dtype, jnp.floating) else jnp.float32
    plan = fast_backprojector(measurement.scan, measurement.time, grid, falloff=falloff,
                              interp=interp, cosines=cosines, oversample=oversample,
                              lateral=lateral, dtype=dtype, cache=cache)
    return plan(data)
