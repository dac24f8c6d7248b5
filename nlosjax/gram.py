"""The Gram operator AᵀA as a 3-D convolution (paper §4, Proposition 1).

``AᵀA ρ ≈ f ∗ (d(z)·ρ)`` with a spatially invariant kernel ``f`` and a depth weight
``d(z) = z⁻⁴`` (falloff Gram), ``z⁻⁶`` (confocal falloff Gram, §4.3) or ``1`` (the alternative
Gram ``(A>0)ᵀA``, the paper's choice in its experiments).

* :func:`psf` computes one exact Gram column ``AᵀA δ_x`` through the operators, on a kernel
  grid of ``(2n_x − 1, 2n_y − 1, n_z)`` voxels centred on ``x``.
* :class:`GramOperator` is the zero-padded (linear, not wrap-around) convolution via ``rfftn``
  with the kernel's transform cached, with its exact adjoint and an exact Fourier-domain
  Tikhonov/Wiener solve on the padded (circulant) grid, its right-hand side zero-padded or
  extended past the volume's faces (:meth:`GramOperator.extend`).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float

from . import _validate as V
from .geometry import Scan, TimeAxis, VolumeGrid
from .operators import backproject_data, forward
from .progress import progress

__all__ = ["depth_power", "depth_weight", "kernel_shape_for", "psf", "psf_stack", "GramOperator",
           "fast_len", "apply_shape_for", "BOUNDARIES", "wiener_floor", "wiener_filter",
           "check_wiener_lambda"]


def depth_power(scan: Scan, falloff: bool) -> int:
    """Power ``q`` of the Gram's depth normalisation ``k = f / z^q``.

    ``AᵀA``: 4 (Proposition 1), 6 for confocal scans (§4.3). ``(A>0)ᵀA``: 2. The paper states
    that the alternative Gram needs no normalisation, but its forward model keeps the falloff:
    the PSF mass of the discretised ``(A>0)ᵀA`` falls as ``z^-2.0 … z^-2.3`` (measured on a
    3 m wall, 5D and confocal; ``tests/test_gram.py::test_measured_depth_powers``), and leaving
    it out raises the convolution's relative error from 8 % to 19 % on the test geometry of
    ``test_gram_convolution_against_explicit_gram``. The derivation in :mod:`nlosjax.analytic`
    agrees: for a confocal scan of an infinite wall ``(A>0)ᵀA`` is exactly ``f / z²``, and for
    5-D scans it has no infinite-wall kernel at all (its integral diverges at grazing angles),
    so its depth dependence is the finite wall's. Pass ``power=`` to override.
    """
    if not falloff:
        return 2
    return 6 if scan.kind == "confocal" else 4


def depth_weight(grid: VolumeGrid, power: int, dtype=None) -> Float[Array, " n_z"]:
    """``z⁻ᵖ`` at the voxel-centre depths of ``grid`` (m⁻ᵖ); ones for ``power = 0``."""
    zs = grid.axes(dtype)[2]
    if power == 0:
        return jnp.ones_like(zs)
    z = V.values(zs)
    return zs ** (-power) if z is None else jnp.asarray(z ** np.asarray(-power, z.dtype))


def kernel_shape_for(grid: VolumeGrid) -> tuple[int, int, int]:
    """The paper's kernel grid: lateral extent ``2n − 1`` voxels, the volume's depth samples
    (``n_z``, or ``n_z + 1`` when even, so the kernel has a centre voxel)."""
    nx, ny, nz = grid.shape
    return (2 * nx - 1, 2 * ny - 1, nz + 1 - nz % 2)


def fast_len(n: int) -> int:
    """Smallest 2·3·5-smooth integer ≥ n (an FFT-friendly padded length)."""
    m = max(1, int(n))
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


def apply_shape_for(vol_shape, kernel_shape) -> tuple[int, int, int]:
    """The smallest FFT-friendly periodic grid on which the volume's convolution with a kernel
    (centre ``k // 2``), cropped to the volume, is exact: ``max(k, o + n, k + n − 1 − o)``
    per axis (:class:`GramOperator`)."""
    return tuple(fast_len(max(k, k // 2 + n, k + n - 1 - k // 2))
                 for n, k in zip(vol_shape, kernel_shape, strict=True))


def _snap(grid: VolumeGrid, point) -> np.ndarray:
    """Centre of the voxel of ``grid``'s lattice (possibly outside it) nearest ``point``."""
    lo, h = np.asarray(grid.lo, np.float64), np.asarray(grid.voxel_size, np.float64)
    idx = np.round((np.asarray(point, np.float64) - lo) / h - 0.5)
    return lo + (idx + 0.5) * h


def psf(scan: Scan, time: TimeAxis, grid: VolumeGrid, point, *, falloff: bool = False,
        interp: str = "linear", normalize: bool = True, power: int | None = None,
        kernel_shape=None, pair_chunk=None, dtype=None, windows=None
        ) -> Float[Array, "kx ky kz"]:
    """Exact Gram column ``AᵀA δ_x`` (``falloff=True``) or ``(A>0)ᵀA δ_x`` (``falloff=False``).

    Parameters
    ----------
    scan, time, grid
        The capture geometry and the reconstruction grid (its voxel size sets the kernel's).
    point : (3,) array
        Where the unit-albedo voxel sits (m); snapped to the grid's voxel lattice.
    falloff : bool
        Falloff in the backprojection (the forward model always has it).
    normalize : bool
        Multiply by ``z^q`` so that PSFs at different depths become comparable (Proposition 1).
    power : int, optional
        ``q``; default :func:`depth_power`.
    kernel_shape : tuple, optional
        Shape of the kernel grid, odd sizes, centred on the point; default
        :func:`kernel_shape_for`. Kernel voxels not in front of the wall are zero.
    windows : callable, optional
        A backend's backprojection of the PSF windows, e.g. the O(n³ log n) confocal one
        (:func:`nlosjax.baselines.fastbp.psf_windows`: ``falloff=False``, a confocal lattice
        on a planar wall; ~1 % error on a PSF at 2× time oversampling), called as
        ``windows(scan, time, los, kernel_shape, voxel_size, transients, z_min=, interp=,
        oversample=, dtype=, progress=)`` and returning ``None`` where it does not apply.
        Another: the 5-D PSFs from histograms of path differences
        (:func:`nlosjax.baselines.histpsf.histogram_psf_windows`, ~0.7 % at 16²×16² pairs).
        Default (``None``): the exact voxel-driven operator, the exact Gram column. The core
        never picks one itself; :func:`nlosjax.plan` does
        (:func:`nlosjax.backends.psf_windows_for`).

    Returns
    -------
    (kx, ky, kz) array; the point sits at index ``(kx // 2, ky // 2, kz // 2)``.
    """
    point = V.as_float_array(point, "point")
    if point.shape != (3,):
        raise ValueError(f"point: expected a 3-vector (m), got shape {tuple(point.shape)}")
    return psf_stack(scan, time, grid, point[None], falloff=falloff, interp=interp,
                     normalize=normalize, power=power, kernel_shape=kernel_shape,
                     pair_chunk=pair_chunk, dtype=dtype, windows=windows, name="point")[0]


def psf_stack(scan: Scan, time: TimeAxis, grid: VolumeGrid, points, *, falloff: bool = False,
              interp: str = "linear", normalize: bool = True, power: int | None = None,
              kernel_shape=None, pair_chunk=None, dtype=None, windows=None,
              oversample: float = 2.0, desc: str | None = None, name: str = "points"
              ) -> Float[Array, "n kx ky kz"]:
    """The Gram columns of :func:`psf` at several points, ``(n, kx, ky, kz)``.

    Every PSF is backprojected onto a kernel grid of the same shape (layers not in front of
    the wall set to zero afterwards), so one compiled backprojection serves them all; a
    backend's ``windows`` (the fast confocal one prepares one backprojection for the union of
    the kernel grids, :func:`nlosjax.baselines.fastbp.psf_windows`) does them all at once.

    Parameters
    ----------
    points : (n, 3) array
        PSF positions (m), each snapped to the grid's voxel lattice.
    oversample : float
        Passed to ``windows`` (the fast path's ladder nodes per time bin,
        :func:`nlosjax.baselines.fastbp.fast_backprojector`): 2 (default) ~0.4–1 % error on a
        PSF, 1 twice as fast at ~1–3 %.
    desc : str, optional
        Progress bar label (no bar without one).

    Other parameters are those of :func:`psf`.
    """
    ks = tuple(kernel_shape or kernel_shape_for(grid))
    if len(ks) != 3 or any(int(k) % 2 == 0 or int(k) < 1 for k in ks):
        raise ValueError(f"kernel_shape: expected three odd positive sizes, got {ks}")
    points = V.as_float_array(points, name)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected (n, 3) points (m), got shape {tuple(points.shape)}")
    h = np.asarray(grid.voxel_size, np.float64)
    wall = max(float(np.max(np.asarray(p)[:, 2])) for p in
               (scan.sensor_points, scan.laser_points) if p is not None)
    dtype = dtype or grid.lo.dtype
    c = np.array(ks) // 2
    centres = np.array([_snap(grid, p) for p in np.asarray(points, np.float64)])
    for xc in centres:
        if xc[2] <= wall:
            raise ValueError(f"{name}: z = {xc[2]:.4g} m is not in front of the wall "
                             f"(z > {wall:.4g})")
    los = centres - (c + 0.5) * h
    # a layer counts as in front of the wall when its lower face is (the kernel voxels that
    # straddle the wall are zero, as the volume's never are)
    z_of = centres[:, 2:] + (np.arange(ks[2]) - c[2]) * h[2]
    valid = z_of - h[2] / 2 > wall
    # one voxel's transients: one pair per step unless asked otherwise (the same values;
    # the default 8 unrolled scatters compiled in 0.78 s for a 64² scan, one in 0.32 s)
    datas = [forward(scan, time, VolumeGrid(xc - h / 2, xc + h / 2, (1, 1, 1)),
                     jnp.ones((1, 1, 1), dtype), falloff=True, interp=interp,
                     pair_chunk=1 if pair_chunk is None else pair_chunk) for xc in centres]
    bar = None if desc is None else (lambda it: progress(it, desc=desc))
    # every kernel grid is a window of one lattice, so their first layer in front of the wall
    # is one depth
    first_z = float(z_of[valid].min()) if valid.any() else None
    vals = None
    if windows is not None and not falloff and first_z is not None:
        vals = windows(scan, time, los, ks, h, datas, z_min=first_z, interp=interp,
                       oversample=oversample, dtype=dtype, progress=bar)
    if vals is None:
        it = range(len(centres)) if bar is None else bar(range(len(centres)))
        vals = jnp.stack([_voxel_window(scan, time, datas[j], los[j], ks, h, valid[j],
                                        falloff=falloff, interp=interp, pair_chunk=pair_chunk,
                                        dtype=dtype) for j in it])
    q = (depth_power(scan, falloff) if power is None else power) if normalize else 0
    return _finish_psfs(vals.astype(dtype), jnp.asarray(valid),
                        jnp.asarray(centres[:, 2] ** q, dtype))


@jax.jit
def _finish_psfs(vals, valid, scale):
    # one program, not three eager ops that each compile on first use
    return jnp.where(valid[:, None, None, :], vals, 0.0) * scale[:, None, None, None]


def _voxel_window(scan, time, data, lo, ks, h, valid, *, falloff, interp, pair_chunk, dtype):
    """One PSF by the voxel-driven backprojection onto its kernel window, computed from the
    window's first layer in front of the wall over ``ks[2]`` layers (one shape for every PSF:
    one compiled program) and rolled back into place (the layers wrapped in are the invalid
    ones, zeroed by the caller)."""
    if not valid.any():
        return jnp.zeros(ks, dtype)
    first = int(np.argmax(valid))
    z = lo[2] + first * h[2]
    sub = VolumeGrid([lo[0], lo[1], z], [lo[0] + ks[0] * h[0], lo[1] + ks[1] * h[1],
                                         z + ks[2] * h[2]], ks)
    vals = backproject_data(scan, time, data, sub, falloff=falloff, interp=interp,
                            pair_chunk=pair_chunk)
    return jnp.roll(vals.astype(dtype), jnp.asarray(first), axis=2)


BOUNDARIES = ("zero", "edge", "reflect")


def wiener_floor(dtype) -> float:
    """The smallest relative ``λ`` a Wiener solve uses: ``eps(dtype)`` (float32: 1.19e-7).

    The rule: ``λ`` is relative to ``max|f̂|²`` and the solve divides by
    ``|f̂|² + max(λ, eps)·max|f̂|²``. So ``snr=inf`` (``λ = 0``) is the least-regularised
    solve the arithmetic supports, not a division by zero: at an exact spectral zero of the
    kernel (a two-tap box along an even axis has one at Nyquist) the filter is 0, and nowhere
    is its gain above ``1 / (2·√eps·max|f̂|)``. Below ``eps`` the relative regulariser is
    smaller than one rounding unit of the largest ``|f̂|²`` and is lost next to it anyway.
    """
    return float(jnp.finfo(dtype).eps)


def check_wiener_lambda(lam, name: str = "lam"):
    """``lam`` itself; raises ``ValueError`` naming ``name`` when it is concrete and negative
    or NaN (under ``jit``/``grad`` only the floor applies)."""
    v = V.values(lam)
    if v is not None and not bool(np.all(v >= 0)):
        raise ValueError(f"{name}: expected a relative regularisation λ >= 0 (0 and values "
                         f"below eps(dtype) are floored to eps), got {v}")
    return lam


def wiener_filter(kernel_hat, lam):
    """``conj(f̂) / (|f̂|² + max(λ, eps)·max|f̂|²)``, the Wiener filter of :func:`wiener_floor`'s
    rule (0 where the denominator is 0: an all-zero kernel)."""
    k2 = jnp.abs(kernel_hat) ** 2
    lam_abs = jnp.maximum(lam, wiener_floor(k2.dtype)) * jnp.max(k2)
    den = k2 + lam_abs
    ok = den > 0
    return jnp.where(ok, jnp.conj(kernel_hat) / jnp.where(ok, den, 1.0), 0.0)


def _taper_window(f: int, o: int, n: int, width: float) -> np.ndarray:
    """Length-``f`` periodic window: 1 on ``[o, o + n)``, a raised cosine to 0 over ``width``
    samples beyond either end (distance to the nearer end, measured around the circle)."""
    i = np.arange(f)
    inside = (i >= o) & (i < o + n)
    dist = np.minimum((i - (o + n - 1)) % f, (o - i) % f).astype(np.float64)
    ramp = 0.5 * (1.0 + np.cos(np.pi * np.clip(dist / max(float(width), 1.0), 0.0, 1.0)))
    return np.where(inside, 1.0, ramp)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _spectra(kernel, fft_shape, apply_shape):
    # the kernel's two spectra in one program (two eager rfftn compiled one each)
    return jnp.fft.rfftn(kernel, s=fft_shape), jnp.fft.rfftn(kernel, s=apply_shape)


class GramOperator(eqx.Module):
    """``G ρ = f ∗ (d(z)·ρ)``: linear 3-D convolution on the volume, via cached ``rfftn``.

    Two periodic grids hold the kernel's spectrum. ``fft_shape`` (≥ volume + kernel − 1 per
    axis, FFT-friendly) is the circulant grid of the Fourier-domain solves (:meth:`wiener`,
    :meth:`precondition`, GCV, the priors), whose pad also carries the volume's extension past
    its faces. ``apply_shape`` is the smallest grid on which the *cropped* linear convolution is
    exact: an output voxel ``i`` sees the kernel at offsets ``i − j + o`` (``o`` the kernel
    centre) for input voxels ``j`` in the volume, which stay within ``[0, k)`` and never wrap
    when the grid is ``max(k, o + n, k + n − 1 − o)`` long — ``2n − 1`` for the paper's lateral
    kernel of ``2n − 1`` instead of ``3n − 2``. :meth:`__call__` and :meth:`adjoint` (its exact
    transpose) run there, one axis at a time on the part that can be non-zero: 3× fewer FFT
    points for a 64³ volume (128×128×96 against 192×192×128); ``GᵀGρ`` took 0.017–0.029 s
    there against 0.12–0.14 s as a 3-D FFT on ``fft_shape`` (2 cores, same runs,
    ``benchmarks/bench_gram_cg.py``).

    Attributes
    ----------
    kernel_hat : complex array
        ``rfftn`` of the zero-padded kernel, shape ``fft_shape[:2] + (fft_shape[2]//2 + 1,)``.
    apply_hat : complex array
        The same on ``apply_shape``.
    weight : (n_z,) array
        Depth weight ``d(z)`` applied before the convolution.
    """

    kernel_hat: Complex[Array, "fx fy fzh"]
    apply_hat: Complex[Array, "ax ay azh"]
    weight: Float[Array, " n_z"]
    vol_shape: tuple[int, int, int] = eqx.field(static=True)
    kernel_shape: tuple[int, int, int] = eqx.field(static=True)
    fft_shape: tuple[int, int, int] = eqx.field(static=True)
    apply_shape: tuple[int, int, int] = eqx.field(static=True)

    def __init__(self, kernel, vol_shape, weight=None, fft_shape=None):
        kernel = V.as_float_array(kernel, "kernel")
        if kernel.ndim != 3:
            raise ValueError(f"kernel: expected a 3-D array, got shape {tuple(kernel.shape)}")
        V.check_finite(kernel, "kernel")
        self.vol_shape = V.check_shape_tuple(vol_shape, "vol_shape", ndim=3)
        self.kernel_shape = tuple(int(k) for k in kernel.shape)
        need = tuple(n + k - 1 for n, k in zip(self.vol_shape, self.kernel_shape, strict=True))
        if fft_shape is None:
            fft_shape = tuple(fast_len(m) for m in need)
        fft_shape = V.check_shape_tuple(fft_shape, "fft_shape", ndim=3)
        if any(f < m for f, m in zip(fft_shape, need, strict=True)):
            raise ValueError(f"fft_shape: {fft_shape} is smaller than volume + kernel − 1 = {need}"
                             " (the convolution would wrap around)")
        self.fft_shape = fft_shape
        self.apply_shape = apply_shape_for(self.vol_shape, self.kernel_shape)
        self.kernel_hat, self.apply_hat = _spectra(kernel, fft_shape, self.apply_shape)
        if weight is None:
            weight = jnp.ones(self.vol_shape[2], kernel.dtype)
        weight = V.as_float_array(weight, "weight")
        if weight.shape != (self.vol_shape[2],):
            raise ValueError(f"weight: expected shape (n_z,) = ({self.vol_shape[2]},), got "
                             f"{tuple(weight.shape)}")
        self.weight = weight.astype(kernel.dtype)

    @classmethod
    def from_kernel(cls, kernel, grid: VolumeGrid, power: int = 0, fft_shape=None):
        """Gram operator on ``grid`` with the depth weight ``z^-power``."""
        kernel = V.as_float_array(kernel, "kernel")
        return cls(kernel, grid.shape, depth_weight(grid, power, kernel.dtype), fft_shape)

    # -- padding helpers ------------------------------------------------------------------------
    @property
    def _offset(self):
        return tuple(k // 2 for k in self.kernel_shape)

    def _crop(self, full):
        o, n = self._offset, self.vol_shape
        return full[o[0]:o[0] + n[0], o[1]:o[1] + n[1], o[2]:o[2] + n[2]]

    def _embed(self, vol):
        """Adjoint of :meth:`_crop`: ``vol`` placed at the crop offset of a zero padded
        ``fft_shape`` array."""
        o, n, f = self._offset, self.vol_shape, self.fft_shape
        return jnp.pad(vol, [(o[i], f[i] - o[i] - n[i]) for i in range(3)])

    def _pad_origin(self, vol):
        n, f = self.vol_shape, self.fft_shape
        return jnp.pad(vol, [(0, f[i] - n[i]) for i in range(3)])

    def spectrum(self):
        """``kernel_hat`` behind an optimization barrier, for the Fourier solves: under a
        caller's jit that closes over this operator the spectrum is a constant, and XLA
        constant-folded its ``|f̂|²`` and ``max`` at compile time (a 64³ volume's Wiener
        solve: 8 s to compile instead of 1 s). The barrier costs nothing at run time."""
        return jax.lax.optimization_barrier(self.kernel_hat)

    def scaled(self, c):
        """This operator times the scalar ``c`` (both spectra scaled)."""
        return eqx.tree_at(lambda g: (g.kernel_hat, g.apply_hat), self,
                           (self.kernel_hat * c, self.apply_hat * c))

    def _check(self, x, name):
        if x.shape != self.vol_shape:
            raise ValueError(f"{name}: expected shape {self.vol_shape}, got {tuple(x.shape)}")

    # -- the operator ----------------------------------------------------------------------------
    # The two applications transform one axis at a time (z, y, x, then back x, y, z), each
    # on the part of the grid that can be non-zero: the input fills the volume, not the apply
    # grid, and only the volume's part of the output is kept. The same circular convolution as
    # the 3-D FFT, on 40 % of its work: 1.5–1.6× faster on a 64³ volume (128×128×96 grid).
    def __call__(self, rho):
        """``f ∗ (d·ρ)`` cropped to the volume."""
        self._check(rho, "rho")
        S, n, o = self.apply_shape, self.vol_shape, self._offset
        X = jnp.fft.rfft(rho * self.weight[None, None, :], n=S[2], axis=2)
        X = jnp.fft.fft(jnp.fft.fft(X, n=S[1], axis=1), n=S[0], axis=0) * self.apply_hat
        X = jnp.fft.ifft(X, axis=0)[o[0]:o[0] + n[0]]
        X = jnp.fft.ifft(X, axis=1)[:, o[1]:o[1] + n[1]]
        return jnp.fft.irfft(X, n=S[2], axis=2)[:, :, o[2]:o[2] + n[2]]

    def adjoint(self, y):
        """Exact transpose: ``d · (f ⋆ y)`` (correlation), restricted to the volume."""
        self._check(y, "y")
        S, n, o = self.apply_shape, self.vol_shape, self._offset

        def placed(a, axis):  # ``a`` at the crop offset along ``axis`` of the apply grid
            pad = [(0, 0)] * 3
            pad[axis] = (o[axis], S[axis] - o[axis] - n[axis])
            return jnp.pad(a, pad)

        Y = jnp.fft.rfft(placed(y, 2), axis=2)
        Y = jnp.fft.fft(placed(jnp.fft.fft(placed(Y, 1), axis=1), 0), axis=0)
        Y = jnp.fft.ifft(Y * jnp.conj(self.apply_hat), axis=0)[:n[0]]
        Y = jnp.fft.ifft(Y, axis=1)[:, :n[1]]
        return jnp.fft.irfft(Y, n=S[2], axis=2)[:, :, :n[2]] * self.weight[None, None, :]

    def normal(self, rho):
        """``GᵀG ρ``."""
        return self.adjoint(self(rho))

    def extend(self, b, boundary: str = "edge", taper: float = 0.5):
        """``b`` placed at the crop offset of the padded grid, extended past its faces.

        ``boundary="zero"``: zero padding (:meth:`_embed`). ``"edge"``/``"reflect"``: the pad
        is filled by replicating the face values (``"edge"``) or by mirroring (``"reflect"``),
        then multiplied by a raised-cosine taper that is 1 on the volume and falls to 0 over
        ``taper`` × half the pad beyond each face (the rest of the pad, where the periodic
        grid wraps, stays 0). So the circulant grid sees no jump at the volume's faces.
        """
        if boundary == "zero":
            return self._embed(b)
        if boundary not in BOUNDARIES:
            raise ValueError(f"boundary: expected one of {BOUNDARIES}, got {boundary!r}")
        taper = float(taper)
        if not 0.0 < taper <= 1.0:
            raise ValueError(f"taper: expected a fraction in (0, 1], got {taper}")
        o, n, f = self._offset, self.vol_shape, self.fft_shape
        out = jnp.pad(b, [(o[i], f[i] - o[i] - n[i]) for i in range(3)], mode=boundary)
        for a in range(3):
            shape = [1, 1, 1]
            shape[a] = f[a]
            w = _taper_window(f[a], o[a], n[a], taper * (f[a] - n[a]) / 2)
            out = out * jnp.asarray(w, b.dtype).reshape(shape)
        return out

    def wiener(self, b, lam, boundary: str = "zero", taper: float = 0.5):
        """Fourier-domain Tikhonov/Wiener solve of ``G ρ = b`` on the padded (circulant) grid.

        ``u = argmin ‖C u − b̃‖² + λ‖u‖²`` exactly for the circulant extension ``C`` of the
        convolution, ``ρ = u / d``; ``λ`` is relative to ``max |f̂|²`` and floored at
        ``eps(dtype)`` (:func:`wiener_floor`: ``λ = 0`` stays finite at exact spectral zeros);
        a negative or NaN ``λ`` raises. Where ``d`` underflows ``ρ`` is set to 0, never Inf/NaN.

        ``b̃`` is ``b`` on the padded grid (:meth:`extend`): ``boundary="zero"`` (default here)
        zero-pads it, which claims that the Gram image is zero outside the volume — it is not
        (the kernel reaches twice the volume's width), and the solve rings at the faces.
        ``"edge"`` (what ``gram-wiener`` uses) replicates the faces into the pad with a
        smooth taper (``taper``); ``"reflect"`` mirrors them.
        """
        self._check(b, "b")
        check_wiener_lambda(lam)
        b_pad = self.extend(b, boundary, taper)
        u_hat = wiener_filter(self.spectrum(), lam) * jnp.fft.rfftn(b_pad)
        n = self.vol_shape
        u = jnp.fft.irfftn(u_hat, s=self.fft_shape)[:n[0], :n[1], :n[2]]
        w = self.weight[None, None, :]
        safe = w > jnp.finfo(w.dtype).tiny
        return jnp.where(safe, u / jnp.where(safe, w, 1.0), 0.0)

    def precondition(self, v, lam=1e-4):
        """Circulant approximation of ``(GᵀG)⁻¹``: ``d⁻¹ · (|f̂|² + λ max|f̂|²)⁻¹ · d⁻¹`` (SPD).

        Exact up to the boundary (crop) terms, so CG on ``GᵀG`` preconditioned with it converges
        in a few iterations and stays stable in float32.
        """
        self._check(v, "v")
        w = self.weight[None, None, :]
        inv_w = jnp.where(w > jnp.finfo(w.dtype).tiny, 1.0 / jnp.where(w > 0, w, 1.0), 0.0)
        k2 = jnp.abs(self.spectrum()) ** 2
        u = jnp.fft.irfftn(jnp.fft.rfftn(self._pad_origin(v * inv_w)) / (k2 + lam * jnp.max(k2)),
                           s=self.fft_shape)
        n = self.vol_shape
        return u[:n[0], :n[1], :n[2]] * inv_w

    def lipschitz(self):
        """An upper bound on ``‖G‖²`` (max |f̂|² · max d²), for proximal-gradient steps."""
        return jnp.max(jnp.abs(self.spectrum()) ** 2) * jnp.max(self.weight) ** 2

