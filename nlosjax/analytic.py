"""The Gram kernel of an infinite planar wall sampled continuously (Proposition 1, derived).

Derivation (wall ``z = 0``, hidden point ``x`` at depth ``z``, offset ``d = x' − x`` small
against the distances to the wall). Write a wall point ``l`` through the unit direction
``u = (x − l)/‖x − l‖`` (``u_z = cos θ > 0``): ``r = z / cos θ`` and ``dl = z² dΩ / cos³θ``.
To first order in ``d`` the path length changes by ``‖x' − l‖ − ‖x − l‖ = u·d``, and the
discrete operators' time kernels (box for ``interp="nearest"``, hat for ``"linear"``), averaged
over the bin phase, overlap as the B-spline ``B`` (hat, resp. cubic B-spline) of the change in
path length over the bin width ``Δ``. With ``Δa`` the wall area per scan point, the Gram
column ``Σ_pairs Σ_bins a(x')·a(x)`` becomes an integral over directions:

======================  =====  ======================================================
Gram                    ``p``  ``f(d)`` in ``k = f / zᵖ``
======================  =====  ======================================================
confocal ``AᵀA``        6      ``Δa⁻¹ ∫ cos⁵θ · B(2u·d/Δ) dΩ`` (§4.3)
confocal ``(A>0)ᵀA``    2      ``Δa⁻¹ ∫ cos θ · B(2u·d/Δ) dΩ``
5-D ``AᵀA``             4      ``(Δa_l Δa_s)⁻¹ ∫∫ cos θ_l cos θ_s B((u_l+u_s)·d/Δ) dΩ_l dΩ_s``
5-D ``(A>0)ᵀA``         —      ``∫∫ (cos θ_l cos θ_s)⁻¹ …`` diverges (below)
======================  =====  ======================================================

The integrals depend on ``d`` only, so the Gram is a convolution after the ``z⁻ᵖ`` weight: the
paper's Proposition 1 (``p = 4``) and §4.3 (``p = 6``). In the continuum limit ``Δ → 0``
(``B(s/Δ) → Δ δ(s)``), with ``ρ = ‖d_xy‖`` and ``cos α = d_z/‖d‖``, they have closed forms:

* confocal ``AᵀA``:     ``f(d) = (8/15) (Δ/Δa) ρ⁵ / ‖d‖⁶``
* confocal ``(A>0)ᵀA``: ``f(d) = (Δ/Δa) ρ / ‖d‖²``
* 5-D ``AᵀA``:          ``f(d) = Δ / (Δa_l Δa_s ‖d‖) · ∫₋₁¹ P(a) P(−a) da`` with
  ``P(a) = 2 (A φ₀ + B sin φ₀)``, ``A = a cos α``, ``B = √(1−a²) sin α``,
  ``φ₀ = arccos clip(−A/B, −1, 1)``.

Three consequences, each checked in ``tests/test_analytic_kernel.py``: the kernels are
homogeneous of degree −1 (scale-free: no voxel size in them, unlike the Laplacian of FBP);
they vanish along the depth axis (``ρ = 0``) away from the origin, so the Gram blurs laterally
and barely in depth; and the confocal alternative Gram needs the weight ``z⁻²`` — not none, as
the paper states for ``(A>0)ᵀA`` — which is the power :func:`nlosjax.gram.depth_power` uses and
what the PSFs of finite walls show. For the 5-D alternative Gram the direction weight is
``(cos θ_l cos θ_s)⁻¹``, whose integral over the hemisphere diverges logarithmically at grazing
angles: on an infinite wall there is no such kernel, and on a finite one it depends on the
wall's extent — :func:`analytic_kernel` refuses that case instead of returning a number.

Here the kernel is evaluated with the discrete time kernel kept (the exact ``B`` above), by
quadrature: the direction integral reduces to the 1-D projection ``P`` of the weight onto the
axis ``d̂`` (Archimedes: ``dΩ = da dφ``), in closed form, and ``f(d) = ∫ B(c‖d‖/Δ) Q(c) dc``
with ``Q = P`` (confocal, ``c = 2a``) or ``Q = P ∗ P`` (5-D, ``c = a + b``).
"""

from __future__ import annotations

from math import comb

import numpy as np

from .geometry import Scan, TimeAxis, VolumeGrid
from .gram import depth_power, kernel_shape_for

__all__ = ["analytic_kernel", "continuum_kernel", "direction_projection", "wall_sample_area",
           "wall_weight_fraction"]


# ---------------------------------------------------------------------------------------------
# closed forms
# ---------------------------------------------------------------------------------------------
def direction_projection(a, cos_alpha, n: int):
    """``P_n(a) = ∫₀^{2π} (u_z)₊ⁿ dφ`` on the circle ``u·d̂ = a`` of the unit sphere.

    ``u = a d̂ + √(1−a²)(cos φ e₁ + sin φ e₂)`` with ``e₁`` in the plane of ``d̂`` and ``z``, so
    ``u_z = A + B cos φ`` with ``A = a cos α``, ``B = √(1−a²) sin α``; exact for ``n ∈ {1, 5}``
    via ``∫ cosᵏ`` recurrences. Broadcasts ``a`` against ``cos_alpha``.
    """
    a = np.asarray(a, np.float64)
    ca = np.asarray(cos_alpha, np.float64)
    sa = np.sqrt(np.clip(1.0 - ca * ca, 0.0, None))
    A = a * ca
    B = np.sqrt(np.clip(1.0 - a * a, 0.0, None)) * sa
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(B > 0, -A / np.where(B > 0, B, 1.0), np.where(A > 0, -2.0, 2.0))
    phi0 = np.arccos(np.clip(ratio, -1.0, 1.0))  # half-width of the lit arc: 0 … π
    s0, c0 = np.sin(phi0), np.cos(phi0)
    # J_k = ∫_0^{φ0} cos^k φ dφ
    J = [phi0, s0]
    for k in range(2, n + 1):
        J.append(c0 ** (k - 1) * s0 / k + (k - 1) / k * J[k - 2])
    total = np.zeros(np.broadcast(A, B).shape)
    for k in range(n + 1):
        total = total + comb(n, k) * A ** (n - k) * B ** k * J[k]
    return 2.0 * np.where(a * a <= 1.0, total, 0.0)


def continuum_kernel(kind: str, falloff: bool, d, *, bin_width: float, sample_area,
                     n_quad: int = 400):
    """Proposition 1's kernel ``f(d)`` in the continuum limit (``Δ → 0``), closed form.

    Parameters
    ----------
    kind : {"confocal", "exhaustive"}
    falloff : bool
        ``True``: ``AᵀA``; ``False``: ``(A>0)ᵀA`` (confocal only; see the module notes).
    d : (..., 3) array
        Offsets ``x' − x`` (m), not zero.
    bin_width : float
        ``Δ`` (m of optical path).
    sample_area : float or (float, float)
        Wall area per scan point ``Δa`` (m²); ``(Δa_l, Δa_s)`` for 5-D scans.
    n_quad : int
        Gauss–Legendre nodes for the 5-D ``∫ P(a) P(−a) da``.

    Returns
    -------
    (...) array, ``f`` with ``k = f / zᵖ`` (units m⁻¹·m/m² per pair family).
    """
    d = np.asarray(d, np.float64)
    if d.shape[-1:] != (3,):
        raise ValueError(f"d: expected offsets of shape (..., 3), got {d.shape}")
    r = np.linalg.norm(d, axis=-1)
    if np.any(r == 0):
        raise ValueError("d: the continuum kernel is singular at d = 0 (use analytic_kernel)")
    rho = np.hypot(d[..., 0], d[..., 1])
    _check_kind(kind, falloff)
    if kind == "confocal":
        dA = float(np.asarray(sample_area).reshape(-1)[0])
        if falloff:
            return 8.0 / 15.0 * bin_width / dA * rho ** 5 / r ** 6
        return bin_width / dA * rho / r ** 2
    dAl, dAs = _two(sample_area)
    x, w = np.polynomial.legendre.leggauss(n_quad)
    ca = (d[..., 2] / r)[..., None]
    H = np.sum(w * direction_projection(x, ca, 1) * direction_projection(-x, ca, 1), axis=-1)
    return bin_width / (dAl * dAs * r) * H


# ---------------------------------------------------------------------------------------------
# the discretised kernel (time kernel kept)
# ---------------------------------------------------------------------------------------------
def _bspline(s, order: int):
    """Centred B-spline: order 1 = hat on [−1, 1], order 3 = cubic on [−2, 2] (unit area)."""
    s = np.abs(s)
    if order == 1:
        return np.clip(1.0 - s, 0.0, None)
    out = np.where(s < 1.0, 2.0 / 3.0 - s * s + 0.5 * s ** 3, 0.0)
    return np.where((s >= 1.0) & (s < 2.0), (2.0 - s) ** 3 / 6.0, out)


def _composite_gl(half_width, order: int, n_per: int):
    """Nodes/weights on ``[−h, h]`` split at the spline knots (exact piecewise quadrature).

    ``half_width`` (m,) → nodes (m, K) in units of the knot spacing times ``h/order``.
    """
    x, w = np.polynomial.legendre.leggauss(n_per)
    edges = np.linspace(-1.0, 1.0, 2 * order + 1)  # knots of B at s = −order … order
    nodes = np.concatenate([(a + b) / 2 + (b - a) / 2 * x for a, b in zip(edges[:-1], edges[1:],
                                                                            strict=True)])
    weights = np.concatenate([(b - a) / 2 * w for a, b in zip(edges[:-1], edges[1:],
                                                            strict=True)])
    h = np.asarray(half_width, np.float64)[..., None]
    return nodes * h, weights * h


def _half_width(r, order, bin_width):
    """Half-width of the ``c`` interval where ``B(c r/Δ) ≠ 0`` (capped at 2; 2 at ``r = 0``)."""
    return np.where(r > 0, np.minimum(2.0, order * bin_width / np.where(r > 0, r, 1.0)), 2.0)


def _kernel_values(kind, falloff, d, bin_width, sample_area, order, n_per=12, n_inner=96):
    """``f(d)`` with the discrete time kernel ``B`` (no ``Δ → 0`` limit), for offsets ``d``."""
    d = np.asarray(d, np.float64)
    r = np.linalg.norm(d, axis=-1)
    safe = np.where(r > 0, r, 1.0)
    ca = np.where(r > 0, d[..., 2] / safe, 1.0)
    n = 5 if (kind == "confocal" and falloff) else 1
    m = r.size
    out = np.empty(m)
    r, ca = r.reshape(-1), ca.reshape(-1)
    chunk = 2048
    if kind == "confocal":
        dA = float(np.asarray(sample_area).reshape(-1)[0])
        for i in range(0, m, chunk):
            rr, cc = r[i:i + chunk], ca[i:i + chunk]
            # c = 2a ∈ [−2, 2]; B(c‖d‖/Δ) non-zero for |c| < order·Δ/‖d‖
            h = _half_width(rr, order, bin_width)
            c, wc = _composite_gl(h, order, n_per)
            vals = _bspline(c * rr[:, None] / bin_width, order) * 0.5 * \
                direction_projection(c / 2.0, cc[:, None], n)
            out[i:i + chunk] = np.sum(wc * vals, axis=1) / dA
        return out.reshape(d.shape[:-1])
    dAl, dAs = _two(sample_area)
    xa, wa = np.polynomial.legendre.leggauss(n_inner)
    for i in range(0, m, chunk // 8):
        rr, cc = r[i:i + chunk // 8], ca[i:i + chunk // 8]
        h = _half_width(rr, order, bin_width)
        c, wc = _composite_gl(h, order, n_per)  # (k, C)
        # Q(c) = ∫ P(a) P(c − a) da over a ∈ [max(−1, c−1), min(1, c+1)]
        lo, hi = np.maximum(-1.0, c - 1.0), np.minimum(1.0, c + 1.0)
        a = (lo + hi)[..., None] / 2 + (hi - lo)[..., None] / 2 * xa
        wa_ = (hi - lo)[..., None] / 2 * wa
        cc3 = cc[:, None, None]
        Q = np.sum(wa_ * direction_projection(a, cc3, 1) *
                   direction_projection(c[..., None] - a, cc3, 1), axis=-1)
        out[i:i + chunk // 8] = np.sum(wc * _bspline(c * rr[:, None] / bin_width, order) * Q,
                                       axis=1) / (dAl * dAs)
    return out.reshape(d.shape[:-1])


# ---------------------------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------------------------
def _two(sample_area):
    a = np.asarray(sample_area, np.float64).reshape(-1)
    if a.size == 1:
        return float(a[0]), float(a[0])
    if a.size == 2:
        return float(a[0]), float(a[1])
    raise ValueError(f"sample_area: expected one area or (laser, sensor) areas in m², got {a}")


def _check_kind(kind, falloff):
    if kind not in ("confocal", "exhaustive"):
        raise ValueError(f"scan.kind: the analytic kernel needs a confocal or exhaustive (5-D) "
                         f"scan sampling the wall densely, got {kind!r}")
    if kind == "exhaustive" and not falloff:
        raise ValueError("falloff=False with a 5-D scan: the alternative Gram (A>0)ᵀA has no "
                         "infinite-wall kernel — its direction weight 1/(cos θ_l cos θ_s) "
                         "diverges at grazing angles, so the kernel depends on the wall's "
                         "extent; use nlosjax.kernels.sampled_kernel or fitted_kernel")


def wall_sample_area(points, name: str = "scan points") -> float:
    """Wall area per point (m²) of a full regular lattice of points on the plane ``z = 0``.

    Raises ``ValueError`` naming ``name`` when the points are not on ``z = 0`` or do not form
    a complete evenly spaced ``n_x × n_y`` lattice (Assumption 2 needs a sampling density; pass
    ``sample_area=`` explicitly for other layouts).
    """
    src = np.asarray(points)
    p = src.astype(np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected (n, 3) points, got shape {p.shape}")
    # points stored in float32 (the default) are lattice points rounded to ±½ ulp: the pitch
    # check allows that rounding, not only 1e-6 of the pitch (a 4 m wall of 96 × 96 points in
    # float32 varies its pitch by 2.4e-7 m, 6e-6 of it)
    eps = float(np.finfo(src.dtype).eps) if np.issubdtype(src.dtype, np.floating) else 0.0
    if np.max(np.abs(p[:, 2])) > 1e-9:
        raise ValueError(f"{name}: the analytic kernel assumes the wall in the plane z = 0 "
                         f"(z ranges over [{p[:, 2].min():.4g}, {p[:, 2].max():.4g}] m)")
    pitches = []
    for ax, label in ((0, "x"), (1, "y")):
        u = np.unique(np.round(p[:, ax], 9))
        if u.size < 2:
            raise ValueError(f"{name}: a single {label} coordinate: not a 2-D wall lattice; "
                             "pass sample_area= (m² per point)")
        step = np.diff(u)
        if np.ptp(step) > max(1e-6 * max(step.mean(), 1e-12), 4 * eps * np.abs(u).max()):
            raise ValueError(f"{name}: {label} coordinates are not evenly spaced; pass "
                             "sample_area= (m² per point)")
        pitches.append(step.mean())
        if ax == 1 and len(np.unique(np.round(p[:, 0], 9))) * u.size != len(p):
            raise ValueError(f"{name}: not a complete n_x × n_y lattice; pass sample_area= "
                             "(m² per point)")
    return float(pitches[0] * pitches[1])


def wall_weight_fraction(points, point, n: int, name: str = "scan points") -> float:
    """Share of the infinite wall's direction weight ``∫ cosⁿθ dΩ = 2π/(n+1)`` that the
    scanned rectangle covers, seen from ``point`` (m).

    The rectangle is the points' bounding box grown by half a pitch (each point stands for its
    cell). In wall coordinates ``cosⁿθ dΩ = zⁿ⁺¹ / rⁿ⁺³ dA``; Gauss–Legendre over the rectangle.
    """
    p = np.asarray(points, np.float64)
    x = np.asarray(point, np.float64)
    bounds = []
    for ax in (0, 1):
        u = np.unique(np.round(p[:, ax], 9))
        half = 0.5 * (np.diff(u).mean() if u.size > 1 else 0.0)
        bounds.append((u.min() - half - x[ax], u.max() + half - x[ax]))
    g, w = np.polynomial.legendre.leggauss(256)
    (a0, a1), (b0, b1) = bounds
    X = (a0 + a1) / 2 + (a1 - a0) / 2 * g
    Y = (b0 + b1) / 2 + (b1 - b0) / 2 * g
    z = x[2]
    R2 = X[:, None] ** 2 + Y[None, :] ** 2 + z * z
    f = z ** (n + 1) / R2 ** ((n + 3) / 2)
    total = (a1 - a0) / 2 * (b1 - b0) / 2 * np.einsum("i,j,ij->", w, w, f)
    return float(total / (2.0 * np.pi / (n + 1)))


def analytic_kernel(scan: Scan, time: TimeAxis, grid: VolumeGrid, *, falloff: bool = False,
                    interp: str = "linear", kernel_shape=None, sample_area=None,
                    finite_wall: bool = False):
    """Proposition 1's kernel for the scan's sampling density on an infinite wall.

    Parameters
    ----------
    scan
        Confocal, or exhaustive 5-D (``falloff=True`` only), on the plane ``z = 0``; its
        sampling density is read off the lattice of its points (see :func:`wall_sample_area`).
    time
        Its bin width ``Δ`` sets the time kernel (the only length scale of the kernel).
    grid
        Voxel lattice of the kernel grid (voxel size only).
    falloff, interp
        As for :func:`nlosjax.gram.psf`; ``interp`` picks the B-spline of the time kernel.
    kernel_shape : tuple, optional
        Odd sizes; default :func:`nlosjax.gram.kernel_shape_for`.
    sample_area : float or (float, float), optional
        Wall area per scan point (m²), for scans whose points are not a regular lattice.
    finite_wall : bool
        Scale the kernel by the share of the direction weight that the scanned rectangle
        covers from the grid's centre (:func:`wall_weight_fraction`; the product of laser and
        sensor shares for 5-D scans): a zeroth-order correction for Assumption 1. Default: the
        infinite wall of Proposition 1. The share is always reported in ``info``.

    Returns
    -------
    Kernel
        ``method="analytic"``, ``power`` = :func:`nlosjax.gram.depth_power`; on the same scale
        as :func:`nlosjax.gram.psf` with ``normalize=True`` (no fitting). ``info`` holds the
        formula, ``sample_area`` and the bin width.
    """
    from .kernels import Kernel  # kernels imports this module's public names lazily

    _check_kind(scan.kind, falloff)
    if interp not in ("nearest", "linear"):
        raise ValueError(f"interp: expected 'nearest' or 'linear', got {interp!r}")
    if sample_area is None:
        if scan.kind == "confocal":
            sample_area = wall_sample_area(scan.sensor_points, "scan.sensor_points")
        else:
            sample_area = (wall_sample_area(scan.laser_points, "scan.laser_points"),
                           wall_sample_area(scan.sensor_points, "scan.sensor_points"))
    ks = tuple(kernel_shape or kernel_shape_for(grid))
    if len(ks) != 3 or any(int(k) % 2 == 0 or int(k) < 1 for k in ks):
        raise ValueError(f"kernel_shape: expected three odd positive sizes, got {ks}")
    h = np.asarray(grid.voxel_size, np.float64)
    axes = [(np.arange(k) - k // 2) * h[i] for i, k in enumerate(ks)]
    # the kernels are symmetric about the z axis: evaluate on unique (ρ, d_z) only
    X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
    rho = np.hypot(X, Y)
    rho_u, inv = np.unique(np.round(rho, 12), return_inverse=True)
    D = np.stack(np.broadcast_arrays(rho_u[:, None], 0.0, axes[2][None, :]), axis=-1)
    order = 3 if interp == "linear" else 1
    vals = _kernel_values(scan.kind, falloff, D, float(time.bin_width), sample_area, order)
    values = vals[inv.reshape(rho.shape)]
    q = depth_power(scan, falloff)
    centre = (np.asarray(grid.lo, np.float64) + np.asarray(grid.hi, np.float64)) / 2
    n_w = 5 if (scan.kind == "confocal" and falloff) else 1
    share = wall_weight_fraction(scan.sensor_points, centre, n_w, "scan.sensor_points")
    if scan.kind == "exhaustive":
        share *= wall_weight_fraction(scan.laser_points, centre, n_w, "scan.laser_points")
    if finite_wall:
        values = values * share
    info = {"formula": _FORMULA[(scan.kind, bool(falloff))], "sample_area_m2": sample_area,
            "bin_width_m": float(time.bin_width), "interp": interp,
            "wall_weight_fraction": share, "finite_wall": bool(finite_wall), "cached": False}
    return Kernel(values.astype(np.asarray(grid.voxel_size).dtype), q, "analytic", info)


_FORMULA = {
    ("confocal", True): "f(d) = Δa⁻¹ ∫ cos⁵θ B(2u·d/Δ) dΩ  →  (8/15)(Δ/Δa) ρ⁵/|d|⁶",
    ("confocal", False): "f(d) = Δa⁻¹ ∫ cosθ B(2u·d/Δ) dΩ  →  (Δ/Δa) ρ/|d|²",
    ("exhaustive", True): "f(d) = (Δa_l Δa_s)⁻¹ ∫∫ cosθ_l cosθ_s B((u_l+u_s)·d/Δ) dΩ_l dΩ_s",
}
