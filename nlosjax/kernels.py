"""Convolution kernels for the Gram operator: sampled (SVD), fitted (autodiff), and analysis.

The paper calibrates its kernel once per setup: PSFs at 3×3×3 points, aligned, and the first
singular vector of their stack (the seed code's method, :func:`sampled_kernel`). The kernel
of an infinite wall sampled continuously — Proposition 1, derived in :mod:`nlosjax.analytic` —
needs no PSFs at all (:func:`analytic_kernel`). The kernel
that is best *in the operator sense* — minimising ``Σ_j ‖AᵀA p_j − f ∗ (d·p_j)‖²`` over random
sparse probe volumes — is fitted with optimistix (:func:`fitted_kernel`). Both are cached on
disk keyed by the geometry.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _atomic
from .analytic import analytic_kernel
from .geometry import Scan, TimeAxis, VolumeGrid
from .gram import GramOperator, _snap, depth_power, depth_weight, kernel_shape_for, psf, psf_stack
from .grids import reachable_bins
from .operators import backproject_data, forward
from .progress import progress

__all__ = ["Kernel", "sampled_kernel", "fitted_kernel", "analytic_kernel", "spatial_invariance",
           "cache_dir"]

_CACHE_VERSION = 3  # 2: keys relative to the grid (translations reuse a kernel); 3: t0 as its
# bin phase and the reachable bins (whole-bin t0 corrections reuse a kernel)


@dataclasses.dataclass(frozen=True)
class Kernel:
    """A Gram convolution kernel ``f`` with the depth power of its weight ``z^-power``.

    Attributes
    ----------
    values : (kx, ky, kz) array
        Kernel on the voxel lattice of the grid it was made for, centre at ``shape // 2``.
    power : int
        Depth weight power (4, 6 or 0); see :func:`nlosjax.gram.depth_power`.
    method : str
        ``"sampled"``, ``"fitted"`` (or a user label).
    info : dict
        Method figures: ``energy_fraction`` (sampled: share of the PSF stack's energy in the
        rank-1 approximation), ``relative_residual`` (fitted), ``cached`` and more.
    gain : (n_z,) array or None
        Per-depth gain fitted with the kernel (multiplies the depth weight).
    """

    values: Any
    power: int
    method: str
    info: dict
    gain: Any = None

    def operator(self, grid: VolumeGrid, fft_shape=None, dtype=None) -> GramOperator:
        """The :class:`GramOperator` ``f ∗ (g(z)·z^-power·ρ)`` on ``grid`` (in ``dtype``, by
        default the kernel's)."""
        values = jnp.asarray(self.values)
        dtype = values.dtype if dtype is None else dtype
        w = depth_weight(grid, self.power, dtype)
        if self.gain is not None:
            w = w * jnp.asarray(self.gain, dtype)
        return GramOperator(values.astype(dtype), grid.shape, w, fft_shape)


# ---------------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------------
def cache_dir() -> Path:
    """Kernel cache folder: ``$NLOSJAX_CACHE`` or ``~/.cache/nlosjax``, subfolder ``kernels``."""
    root = os.environ.get("NLOSJAX_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                           "nlosjax")
    return Path(root) / "kernels"


def _geometry_key(scan: Scan, time: TimeAxis, grid: VolumeGrid, **options) -> str:
    """The cache key of a kernel: the geometry *relative to the grid*, so that the same setup
    under another world origin (scan and grid translated together) reuses the kernel.

    What a PSF depends on: the scan points and normals relative to the grid's corner, the
    voxel size and shape, the bin width, the time window (the bin count, ``t0``'s phase within
    a bin and the bins the grid reaches; the paths themselves are translation-invariant) and
    the options. Lengths are rounded to 1 µm first
    (translating float coordinates rounds differently; 1 µm is under 10⁻³ of any bin or voxel
    of an NLOS setup). A capture cropped to the bins the grid reaches (``reconstruct`` and
    ``nlosjax.planning`` crop before calibrating) has the same window as the uncropped one.
    """
    h = hashlib.sha256()
    # the computation dtype (the grid's) is part of the key: a float32 kernel must not be
    # served to a float64 run, nor a float64 one to a float32 run
    h.update(f"v{_CACHE_VERSION}|{scan.kind}|{time.n_bins}|{grid.shape}|"
             f"{jnp.dtype(grid.lo.dtype).name}".encode())
    lo = np.asarray(grid.lo, np.float64)

    def um(x):  # lengths in whole micrometres
        return np.ascontiguousarray(np.round(np.asarray(x, np.float64) * 1e6).astype(np.int64))

    for pts in (scan.laser_points, scan.sensor_points):
        if pts is not None:
            h.update(um(np.asarray(pts, np.float64) - lo).tobytes())
    for nrm in (scan.laser_normals, scan.sensor_normals):
        if nrm is not None:  # unit vectors: to 1e-9
            h.update(np.round(np.asarray(nrm, np.float64) * 1e9).astype(np.int64).tobytes())
    # t0 enters as its phase within a bin and the bins the grid reaches: a window moved by
    # whole bins (a t0 corrected by k·w, then cropped) gives the same PSFs — measured equal to
    # 1e-4 on a 32² scan into 32³ — while half a bin of phase moved the kernel by 4.7 %
    # (in integers: t0 to 1 µm, the bin width to 1 pm, so float32 t0s either side of a bin
    # edge do not land on a phase of ~0 and ~w)
    w_pm = int(np.round(np.float64(time.bin_width) * 1e12))
    phase_pm = (int(np.round(np.float64(time.t0) * 1e6)) * 10**6) % w_pm
    h.update(str(phase_pm).encode())
    h.update(np.asarray(reachable_bins(scan, time, grid), np.int64).tobytes())
    h.update(um(np.asarray(grid.hi, np.float64) - lo).tobytes())
    # the bin width to 1 pm: its error adds up over the bins (10⁴ bins: 10 nm)
    h.update(np.round(np.float64(time.bin_width) * 1e12).astype(np.int64).tobytes())
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


def _resolve_cache(cache) -> Path | None:
    if cache is False or cache is None and os.environ.get("NLOSJAX_NO_CACHE"):
        return None
    return cache_dir() if cache in (None, True) else Path(cache)


def _load_cached(folder: Path | None, key: str):
    if folder is None:
        return None
    path = folder / f"{key}.npz"
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            info = json.loads(str(z["info"]))
            gain = z["gain"] if "gain" in z.files else None
            return Kernel(jnp.asarray(z["values"]), int(z["power"]), str(z["method"]),
                          {**info, "cached": True}, None if gain is None else jnp.asarray(gain))
    except (OSError, ValueError, KeyError):
        return None  # a corrupt cache entry is recomputed, not trusted


def _store(folder: Path | None, key: str, k: Kernel):
    if folder is None:
        return
    arrays = dict(values=np.asarray(k.values), power=k.power, method=k.method,
                  info=json.dumps(k.info, default=float))
    if k.gain is not None:
        arrays["gain"] = np.asarray(k.gain)
    _atomic.save_npz_atomic(folder / f"{key}.npz", **arrays)


# ---------------------------------------------------------------------------------------------
# sampled (SVD) kernel
# ---------------------------------------------------------------------------------------------
def _sample_points(grid: VolumeGrid, n: int, fractions=None):
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    f = np.asarray(fractions if fractions is not None else (np.arange(n) + 0.5) / n)
    axes = [lo[a] + f * (hi[a] - lo[a]) for a in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=-1)


def _mirror_symmetries(scan: Scan, grid: VolumeGrid, n: int, fractions) -> tuple[str, ...]:
    """The lateral symmetries of the calibration under which the Gram is equivariant:
    ``"x"``, ``"y"`` (mirrors through the grid's centre) and ``"xy"`` (swapping x and y).

    A symmetry counts when the scan's point sets (confocal or exhaustive) map onto themselves
    to 10⁻⁵ of the scan's extent, every normal is the wall's ``(0, 0, 1)``, the grid (and for
    ``"xy"`` its lateral size) maps onto itself, and so do the sample fractions. Then the PSF
    at a mirrored point is the mirrored PSF, exactly up to rounding.
    """
    from scipy.spatial import cKDTree

    if scan.kind not in ("confocal", "exhaustive"):
        return ()
    f = np.asarray(fractions if fractions is not None else (np.arange(n) + 0.5) / n, np.float64)
    if not np.allclose(f + f[::-1], 1.0, atol=1e-9) or np.any(np.diff(f) <= 0):
        return ()
    sets = [np.asarray(p, np.float64) for p in (scan.laser_points, scan.sensor_points)
            if p is not None]
    normals = [np.asarray(v, np.float64) for v in (scan.laser_normals, scan.sensor_normals)
               if v is not None]
    if not all(np.allclose(v, [0.0, 0.0, 1.0], atol=1e-6) for v in normals):
        return ()
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    c = (lo + hi) / 2
    extent = max(float(np.ptp(np.concatenate(sets)[:, :2])), 1e-3)
    # the sample points snapped to voxel centres (gram.psf) must mirror too: a fraction that
    # falls on a voxel face rounds half to even and breaks it (f·N whole); the middle sample
    # of an odd n is never mirrored onto another point. Snapped centres sit on the voxel
    # lattice, so a mismatch is a whole voxel: a quarter voxel tells them apart
    snapped = np.array([_snap(grid, lo + fi * (hi - lo)) for fi in f])  # (n, 3) on the diagonal
    h = np.asarray(grid.voxel_size, np.float64)
    mirrors = [bool(np.allclose((snapped[:, a] + snapped[::-1, a])[: n // 2], 2 * c[a],
                                rtol=0, atol=0.25 * h[a])) for a in range(2)]
    moves = {"x": lambda q: np.stack([2 * c[0] - q[:, 0], q[:, 1], q[:, 2]], 1),
             "y": lambda q: np.stack([q[:, 0], 2 * c[1] - q[:, 1], q[:, 2]], 1),
             "xy": lambda q: np.stack([c[0] + q[:, 1] - c[1], c[1] + q[:, 0] - c[0], q[:, 2]], 1)}
    out = []
    for name, move in moves.items():
        # float32 corners: their extents differ by rounding (1.00000002 against 1 for a
        # float32 box [0.1, 1.1] × [−0.3, 0.7]), far below the 10⁻⁵ the points are held to
        if name == "xy" and not (grid.shape[0] == grid.shape[1] and
                                 np.isclose(hi[0] - lo[0], hi[1] - lo[1], rtol=1e-6)):
            continue
        if name in ("x", "y") and not mirrors["xy".index(name)]:
            continue
        if all(np.all(cKDTree(q).query(move(q))[0] <= 1e-5 * extent) for q in sets):
            out.append(name)
    return tuple(out)


def _orbits(n: int, symmetries) -> tuple[np.ndarray, list]:
    """For the ``n³`` sample points (x-major, as :func:`_sample_points`): the representatives
    to compute and, per point, ``(representative, transpose, flip_x, flip_y)`` giving its PSF
    from the representative's (transpose the lateral axes first, then flip)."""
    ops = [(t, fx, fy) for t in ((0, 1) if "xy" in symmetries else (0,))
           for fx in ((0, 1) if "x" in symmetries else (0,))
           for fy in ((0, 1) if "y" in symmetries else (0,))]

    def act(op, i, j):
        t, fx, fy = op
        if t:
            i, j = j, i
        return (n - 1 - i if fx else i), (n - 1 - j if fy else j)

    reps, how = [], []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                # the orbit's smallest (i, j) computes; this point applies the op reaching it
                rep = min(act(op, i, j) for op in ops)
                op = next(op for op in ops if act(op, *rep) == (i, j))
                r = (rep[0] * n + rep[1]) * n + k
                if r not in reps:
                    reps.append(r)
                how.append((reps.index(r), *op))
    return np.asarray(reps), how


def rank1(stack):
    """Best rank-1 fit of the rows of ``stack`` (n, K): ``(kernel, coefficients, energy)``.

    Uses the eigen-decomposition of the small (n, n) Gram of the rows; the kernel is scaled so
    the mean coefficient is 1 and its sum is positive.
    """
    M = jnp.reshape(stack, (stack.shape[0], -1))
    evals, evecs = jnp.linalg.eigh(M @ M.T)
    kernel, coef, energy = _rank1_from_eigh(M, evals, evecs[:, -1])
    return kernel.reshape(stack.shape[1:]), coef, energy


def _rank1_from_eigh(M, evals, u, xp=jnp):
    """:func:`rank1` from the eigenvalues of ``M Mᵀ`` (ascending) and its top eigenvector;
    ``xp``: the array namespace (``numpy`` on the host)."""
    s1 = xp.sqrt(xp.maximum(evals[-1], 0.0))
    v = (u @ M) / xp.where(s1 > 0, s1, 1.0)
    coef = u * s1
    scale = xp.mean(coef)
    kernel = v * scale
    energy = evals[-1] / xp.maximum(xp.sum(xp.maximum(evals, 0.0)), xp.finfo(M.dtype).tiny)
    sign = xp.where(xp.sum(kernel) < 0, -1.0, 1.0)
    return kernel * sign, coef / xp.where(scale == 0, 1, scale), energy


def _mirror_sources(how, shape) -> tuple[np.ndarray, np.ndarray]:
    """For every sample point (``how``: ``(psf, transpose, flip_x, flip_y)``), the computed
    PSF it reads and, per lateral cell ``(i, j)`` of a ``shape`` kernel, the flat lateral
    index it reads there (the lateral axes swapped, then flipped), ``(n,)`` and
    ``(n, kx·ky)``."""
    kx, ky = int(shape[0]), int(shape[1])
    i, j = np.meshgrid(np.arange(kx), np.arange(ky), indexing="ij")
    rows, src = [], []
    for r, t, fx, fy in how:
        a = kx - 1 - i if fx else i  # the flips act after the transpose
        b = ky - 1 - j if fy else j
        a, b = (b, a) if t else (a, b)
        rows.append(r)
        src.append((a * ky + b).ravel())
    return np.asarray(rows, np.int32), np.asarray(src, np.int32)


def _mirrored_rank1(computed, how):
    """:func:`rank1` of the computed PSFs and their mirror images (``how``: one
    ``(psf, transpose, flip_x, flip_y)`` per sample point), on the host in numpy: one gather
    reads every mirror image, the (n, n) Gram is one BLAS product and its eigenproblem is
    solved in float64. As XLA programs, the gather, the Gram, ``eigh`` and the rank-1 step
    took 0.3–0.5 s of a fresh process's calibration to compile (the 27 flips and transposes
    as one program each, 1.3 s); here they compile nothing."""
    rows, src = _mirror_sources(how, computed.shape[1:3])
    c = np.asarray(computed)
    n, kx, ky, kz = c.shape
    M = c.reshape(n, kx * ky, kz)[rows[:, None], src].reshape(len(rows), -1)
    evals, evecs = np.linalg.eigh((M @ M.T).astype(np.float64))
    dt = M.dtype
    kernel, coef, energy = _rank1_from_eigh(M, evals.astype(dt), evecs[:, -1].astype(dt), np)
    return (jnp.asarray(kernel.reshape(computed.shape[1:]).astype(dt)),
            jnp.asarray(coef.astype(dt)), float(energy))


def _windows_name(windows) -> str:
    """The PSF backend's name in the cache key (a partial names its function)."""
    if windows is None:
        return "voxel"
    fn = getattr(windows, "func", windows)
    return f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', repr(fn))}"


def sampled_kernel(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, falloff: bool = False,
                   interp: str = "linear", n_samples: int = 3, fractions=None,
                   kernel_shape=None, power: int | None = None, cache=None,
                   pair_chunk=None, windows=None, oversample: float = 1.0) -> Kernel:
    """Kernel from PSFs at ``n_samples³`` points of the grid, aligned, rank-1 (SVD).

    Where the setup is mirror-symmetric about the grid's centre (a scan centred on the grid,
    normals ``(0, 0, 1)``), one PSF per orbit of the symmetries is computed and the others are
    its mirror images (9 of 27 for a square scan; ``info["symmetries"]``, e.g. ``"x,y,xy"``,
    and ``info["n_psfs_computed"]``): the same kernel to float32 rounding.

    Parameters
    ----------
    falloff : bool
        ``False``: the alternative Gram ``(A>0)ᵀA``; ``True``: ``AᵀA``.
    power : int, optional
        Depth weight ``z^-power``; default :func:`nlosjax.gram.depth_power` (2, 4 or 6).
    windows : callable, optional
        A backend's backprojection of the PSF windows (:func:`nlosjax.gram.psf_stack`), e.g.
        :func:`nlosjax.baselines.fastbp.psf_windows`, the fast confocal one (it cut the
        calibration for the paper's bunny on a 64×64×32 grid from 165 s to 20–40 s here), or
        :func:`nlosjax.baselines.histpsf.histogram_psf_windows` for exhaustive (5-D) scans
        (a 16²×16² scan into 32³: 280–288 s → 13–16 s); default the exact voxel-driven PSFs.
        :func:`nlosjax.plan` passes the fast ones where they apply (``fast_bp="auto"``,
        :func:`nlosjax.backends.fast_psf_windows`).
    oversample : float
        The fast PSFs' ladder nodes per time bin (:func:`nlosjax.gram.psf_stack`). 1 (default,
        the backprojection's own): the kernel within 0.8 % of the exact PSFs' on a 32×32 scan
        into 32³ (2: 0.3 %, at twice the cost), far below the convolution's own error there
        (1 − energy = 18 %).
    n_samples, fractions
        Sample points at the given fractions of the box along each axis (default the centres
        of ``n_samples`` equal cells).
    cache : None, False or path
        On-disk cache (default :func:`cache_dir`); ``False`` disables it.

    Returns
    -------
    Kernel
        ``info["energy_fraction"]`` is the share of the PSF stack's energy that the single
        kernel captures (1 means exactly spatially invariant); ``1 −`` it is the error of the
        convolutional approximation at the sample points.
    """
    ks = tuple(kernel_shape or kernel_shape_for(grid))
    q = depth_power(scan, falloff) if power is None else int(power)
    opts = dict(kind="sampled", falloff=bool(falloff), interp=interp, n=int(n_samples),
                fractions=None if fractions is None else list(map(float, fractions)), ks=ks,
                power=q, windows=_windows_name(windows), oversample=float(oversample))
    folder = _resolve_cache(cache)
    key = _geometry_key(scan, time, grid, **opts)
    hit = _load_cached(folder, key)
    if hit is not None:
        return hit
    pts = _sample_points(grid, n_samples, fractions)
    # mirror-symmetric setups (a scan centred on the grid): the PSFs at mirrored points are
    # mirrored PSFs, so one per orbit is computed (9 of 27 for a square scan)
    sym = _mirror_symmetries(scan, grid, n_samples, fractions)
    if ks[0] != ks[1]:  # a swap of the lateral axes needs a square kernel grid
        sym = tuple(s_ for s_ in sym if s_ != "xy")
    reps, how = _orbits(n_samples, sym)
    computed = psf_stack(scan, time, grid, pts[reps], falloff=falloff, interp=interp, power=q,
                         kernel_shape=ks, pair_chunk=pair_chunk, windows=windows,
                         oversample=oversample, desc="kernel PSFs")
    kernel, coef, energy = _mirrored_rank1(computed, tuple(map(tuple, how)))
    info = {"energy_fraction": float(energy), "n_psfs": int(len(pts)),
            "n_psfs_computed": int(len(reps)), "symmetries": ",".join(sym),
            "coefficients": [float(c) for c in np.asarray(coef)],
            "sample_points": np.asarray(pts).tolist(), "cached": False}
    k = Kernel(kernel, q, "sampled", info)
    _store(folder, key, k)
    return k


# ---------------------------------------------------------------------------------------------
# fitted kernel (operator sense)
# ---------------------------------------------------------------------------------------------
def _probes(grid: VolumeGrid, n_probes: int, density: float, key, dtype):
    keys = jax.random.split(key, 2 * n_probes)
    out = []
    for j in range(n_probes):
        mask = jax.random.uniform(keys[2 * j], grid.shape) < density
        vals = jax.random.uniform(keys[2 * j + 1], grid.shape, dtype, 0.5, 1.5)
        out.append(jnp.where(mask, vals, 0.0))
    return jnp.stack(out)


def fitted_kernel(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, falloff: bool = False,
                  interp: str = "linear", n_probes: int = 16, density: float = 0.1,
                  per_depth_gain: bool = False, init: Kernel | None = None,
                  kernel_shape=None, power: int | None = None, max_steps: int = 20,
                  rtol: float = 1e-6, key=None, cache=None, pair_chunk=None) -> Kernel:
    """The single convolution closest to the Gram in the operator sense, fitted by autodiff.

    Minimises ``Σ_j ‖AᵀA p_j − f ∗ (g·d·p_j)‖²`` over the kernel ``f`` (and, with
    ``per_depth_gain``, a per-depth gain ``g``) for ``n_probes`` random sparse probe volumes
    ``p_j``. The kernel enters linearly: CG (lineax) on the normal equations, the transpose of
    the FFT convolution taken by autodiff (the Jacobian is never formed); the per-depth gain,
    if asked, by optimistix Gauss–Newton, alternating with the kernel. The exact ``AᵀA p_j``
    cost one forward and one backprojection each.

    The kernel has ~4× as many taps as the volume has voxels: with too few probes the fit
    over-fits them (3 probes of 5 % density generalised worse than the sampled kernel in the
    tests; 16 of 10 % generalise better), and ``max_steps`` CG steps also regularise.

    Returns
    -------
    Kernel
        ``info["relative_residual"]``: ``√(Σ‖AᵀAp − Gp‖² / Σ‖AᵀAp‖²)`` at the fit (the
        operator-sense approximation error on the probes), ``info["init_residual"]`` the same
        for the initial kernel, ``info["steps"]``.
    """
    import optimistix as optx

    from .linsolve import lstsq_cg

    ks = tuple(kernel_shape or kernel_shape_for(grid))
    power = depth_power(scan, falloff) if power is None else int(power)
    seed = 0 if key is None else int(np.asarray(jax.random.key_data(key)).ravel()[-1])
    opts = dict(kind="fitted", falloff=bool(falloff), interp=interp, n=int(n_probes),
                density=float(density), gain=bool(per_depth_gain), ks=ks, seed=seed,
                steps=int(max_steps), rtol=float(rtol), power=power,
                init=None if init is None else hashlib.sha256(
                    np.asarray(init.values).tobytes()).hexdigest()[:16])
    folder = _resolve_cache(cache)
    ckey = _geometry_key(scan, time, grid, **opts)
    hit = _load_cached(folder, ckey)
    if hit is not None:
        return hit
    dtype = grid.lo.dtype
    key = jax.random.PRNGKey(seed) if key is None else key
    probes = _probes(grid, n_probes, density, key, dtype)
    targets = jnp.stack([
        backproject_data(scan, time, forward(scan, time, grid, p, falloff=True, interp=interp,
                                             pair_chunk=pair_chunk),
                         grid, falloff=falloff, interp=interp, pair_chunk=pair_chunk)
        for p in progress(probes, desc="kernel probes AᵀA p")])
    d = depth_weight(grid, power, dtype)
    scale = jnp.sqrt(jnp.sum(targets**2))
    if init is None:
        f0 = psf(scan, time, grid, np.asarray(grid.lo + grid.hi) / 2, falloff=falloff,
                 interp=interp, power=power, kernel_shape=ks, pair_chunk=pair_chunk)
    else:
        f0 = jnp.asarray(init.values, dtype)
    base = GramOperator(f0, grid.shape, d)

    def apply(params, p):
        f, g = params
        op = GramOperator(f, grid.shape, d * g)
        return op(p)

    def residual(params, _):
        return jax.vmap(lambda p, t: apply(params, p) - t)(probes, targets) / scale

    g0 = jnp.ones(grid.shape[2], dtype)
    # best scalar multiple of the initial kernel first: a cheap, well-conditioned start
    pred0 = jax.vmap(base)(probes)
    alpha = jnp.vdot(pred0, targets) / jnp.maximum(jnp.vdot(pred0, pred0), jnp.finfo(dtype).tiny)
    f, g = f0 * alpha, g0
    init_res = float(jnp.sqrt(jnp.sum(residual((f, g), None) ** 2)))
    steps = 0
    converged = True
    for _ in range(3 if per_depth_gain else 1):
        # the kernel enters linearly: CG on the normal equations, transposes by autodiff;
        # warm start by solving for the correction to the current kernel
        delta, info = lstsq_cg(
            lambda f_, g=g: jax.vmap(lambda p: apply((f_, g), p))(probes) / scale,
            -residual((f, g), None), f, rtol=rtol, max_steps=max_steps)
        f = f + delta
        steps += int(info["iterations"])
        converged = converged and bool(info["converged"])
        if per_depth_gain:
            # the n_z gains by Gauss–Newton (a small dense problem) with the kernel fixed
            gs = optx.least_squares(lambda g_, _, f=f: residual((f, g_), None),
                                    optx.GaussNewton(rtol=1e-6, atol=1e-9), g,
                                    max_steps=20, throw=False)
            g = gs.value
            steps += int(gs.stats["num_steps"])
    res = float(jnp.sqrt(jnp.sum(residual((f, g), None) ** 2)))
    info = {"relative_residual": res, "init_residual": init_res,
            "steps": steps, "converged": converged,
            "n_probes": int(n_probes), "density": float(density), "cached": False}
    k = Kernel(f, power, "fitted", info, g if per_depth_gain else None)
    _store(folder, ckey, k)
    return k


# ---------------------------------------------------------------------------------------------
# spatial invariance (paper Fig. 2)
# ---------------------------------------------------------------------------------------------
def spatial_invariance(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, falloff: bool = False,
                       interp: str = "linear", n_lateral: int = 5, depths=None,
                       kernel_shape=None, pair_chunk=None) -> dict:
    """Normalised PSFs over an ``n_lateral × n_lateral`` lateral set at several depths.

    Returns
    -------
    dict
        ``depths`` (m), ``correlation`` (n_depths, n_lateral, n_lateral): normalised correlation
        of each PSF with the centre one of its depth; ``rank1_energy`` (n_depths,): energy share
        a single kernel captures among the PSFs of each depth; ``rank1_energy_all``: over all
        PSFs at all depths; ``peak`` (n_depths, n_lateral, n_lateral): normalised peak values.
    """
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    if depths is None:
        depths = lo[2] + (np.arange(3) + 0.5) / 3 * (hi[2] - lo[2])
    depths = np.atleast_1d(np.asarray(depths, np.float64))
    fr = (np.arange(n_lateral) + 0.5) / n_lateral
    xs, ys = lo[0] + fr * (hi[0] - lo[0]), lo[1] + fr * (hi[1] - lo[1])
    ks = tuple(kernel_shape or kernel_shape_for(grid))
    corr = np.zeros((len(depths), n_lateral, n_lateral))
    peak = np.zeros_like(corr)
    energy = np.zeros(len(depths))
    all_psfs = []
    c = n_lateral // 2
    for di, z in enumerate(progress(depths, desc="PSF depths")):
        flat = psf_stack(scan, time, grid, [(x, y, z) for x in xs for y in ys], falloff=falloff,
                         interp=interp, kernel_shape=ks, pair_chunk=pair_chunk)
        ps = [[flat[i * n_lateral + j] for j in range(n_lateral)] for i in range(n_lateral)]
        ref = ps[c][c].ravel()
        for i in range(n_lateral):
            for j in range(n_lateral):
                v = ps[i][j].ravel()
                corr[di, i, j] = float(jnp.vdot(v, ref) / (jnp.linalg.norm(v) *
                                                           jnp.linalg.norm(ref)))
                peak[di, i, j] = float(jnp.max(v))
        stack = jnp.stack([p for row in ps for p in row])
        energy[di] = float(rank1(stack)[2])
        all_psfs.append(stack)
    e_all = float(rank1(jnp.concatenate(all_psfs))[2])
    return {"depths": depths, "x": xs, "y": ys, "correlation": corr, "rank1_energy": energy,
            "rank1_energy_all": e_all, "peak": peak}
