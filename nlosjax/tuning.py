"""Autodiff doing real work: tuning regularisation weights and calibrating geometry.

* Supervised tuning on simulations with ground truth: the gradient of a validation loss with
  respect to the prior weights through the solver, by unrolling (:func:`hypergradient`,
  ``mode="unrolled"``) or by implicit differentiation of the solution's fixed point
  (``mode="implicit"``); the Wiener ``λ`` in closed form (:func:`tune_wiener`).
* Unsupervised choice for real data: generalised cross-validation of the Wiener filter in the
  backprojected-data domain (:func:`gcv_wiener`), exact for the circulant model.
* Calibration: a global time offset ``t0`` and an intensity scale by Gauss–Newton on
  ``‖s·A(t0)ρ − i‖²`` for a scene of known geometry (:func:`calibrate_time_offset`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .geometry import VolumeGrid
from .gram import GramOperator
from .measurement import Measurement
from .operators import forward
from .solvers import implicit_solve, solve

__all__ = ["scale_invariant_error", "hypergradient", "tune_wiener", "gcv_wiener",
           "choose_wiener_lambda", "calibrate_time_offset"]


def scale_invariant_error(x, gt):
    """``min_α ‖α x − gt‖² / ‖gt‖²`` (reconstructions have an arbitrary global scale)."""
    xx = jnp.vdot(x, x)
    alpha = jnp.vdot(x, gt) / jnp.where(xx > 0, xx, 1.0)
    r = alpha * x - gt
    return jnp.vdot(r, r) / jnp.vdot(gt, gt)


def hypergradient(solver, make_problem, theta, gt, *, mode: str = "implicit", x0=None):
    """Validation loss ``scale_invariant_error(x*(θ), gt)`` and its gradient in ``θ``.

    Parameters
    ----------
    solver : FISTA or ADMM
    make_problem : callable
        ``θ ↦ LeastSquares`` (θ a pytree of weights, e.g. ``{"l1": …, "tv": …}``).
    mode : {"implicit", "unrolled"}
        ``"unrolled"`` differentiates through every iteration (``solve(..., unroll=True)``);
        ``"implicit"`` differentiates the fixed point of the proximal-gradient map (jaxopt's
        ``custom_fixed_point``), independent of the iteration count.
    """
    if mode == "unrolled":
        def loss(th):
            return scale_invariant_error(solve(solver, make_problem(th), x0, unroll=True).value,
                                         gt)
    elif mode == "implicit":
        def loss(th):
            return scale_invariant_error(implicit_solve(solver, make_problem, th, x0), gt)
    else:
        raise ValueError(f"mode: expected 'implicit' or 'unrolled', got {mode!r}")
    return jax.value_and_grad(loss)(theta)


def tune_wiener(G: GramOperator, b, gt, *, log_lam0: float = -4.0, max_steps: int = 50):
    """Supervised Wiener ``λ`` (relative to ``max|f̂|²``) minimising the validation error.

    Minimises over ``log₁₀ λ`` with optimistix BFGS, gradients by autodiff through the
    Fourier-domain solve. Returns ``(lam, error)``.
    """
    import optimistix as optx

    def loss(p, _):
        return scale_invariant_error(G.wiener(b, 10.0 ** p[0]), gt)

    sol = optx.minimise(loss, optx.BFGS(rtol=1e-6, atol=1e-8), jnp.asarray([log_lam0]),
                        max_steps=max_steps, throw=False)
    lam = 10.0 ** sol.value[0]
    return lam, loss(sol.value, None)


def gcv_wiener(G: GramOperator, b, lams, *, bins: int | None = 4096):
    """Generalised cross-validation score of the Wiener filter for each ``λ`` in ``lams``.

    For the circulant model ``b̃ ≈ C u`` the influence matrix is diagonal in Fourier,
    ``h = |f̂|²/(|f̂|² + λ)``, so ``GCV(λ) = N‖(1 − h) b̂‖² / (Σ(1 − h))²`` exactly (Parseval).
    Needs no ground truth: use it on real data. ``λ`` relative to ``max|f̂|²``.

    Both sums depend on a frequency only through ``t = |f̂|²/max|f̂|²``, so with ``bins`` the
    frequencies are pooled once into ``bins`` log-spaced classes of ``t`` (16 decades; each
    class keeps its weighted mean ``t``) and every ``λ`` then costs ``O(bins)`` instead of a
    pass over the spectrum. The pooled score differs from the exact one by the spread of
    ``λ/(t + λ)`` within a class (< 0.9 % of ``t``, to second order with the class means):
    ~1e-6 relative, measured in the tests. ``bins=None`` evaluates the exact sums.

    Parameters
    ----------
    G : GramOperator
    b : (n_x, n_y, n_z) array
        The backprojection.
    lams : (n_λ,) array
        Relative regularisation weights.
    bins : int or None
        Number of classes of ``t`` (default 4096), or None for the exact sums.

    Returns
    -------
    (n_λ,) array
    """
    return _gcv_scores(G, b, jnp.asarray(lams), bins)


@eqx.filter_jit
def _gcv_scores(G, b, lams, bins):
    k2 = jnp.abs(G.kernel_hat) ** 2
    t = k2 / jnp.max(k2)
    bh2 = jnp.abs(jnp.fft.rfftn(G._embed(b))) ** 2
    # rfftn keeps half the last axis: interior frequencies count twice
    f_last = G.fft_shape[2]
    w = jnp.broadcast_to(jnp.ones(k2.shape[-1], k2.dtype).at[1:(f_last + 1) // 2].set(2.0),
                         k2.shape)
    n = float(np.prod(G.fft_shape))
    p = w * bh2
    if bins is None:
        t_p, t_w, P, W = t, t, p, w
    else:
        lt = jnp.log10(jnp.maximum(t, 1e-16))
        idx = jnp.clip(jnp.floor((lt + 16.0) / 16.0 * bins), 0, bins - 1).astype(jnp.int32)
        idx = idx.ravel()

        def pool(v):
            return jax.ops.segment_sum(v.ravel(), idx, num_segments=bins)

        W, P = pool(w), pool(p)
        t_w = pool(w * t) / jnp.maximum(W, jnp.finfo(W.dtype).tiny)
        t_p = pool(p * t) / jnp.maximum(P, jnp.finfo(P.dtype).tiny)

    def one(lam):
        num = jnp.sum(P * (lam / (t_p + lam)) ** 2) / n
        den = (jnp.sum(W * (lam / (t_w + lam))) / n) ** 2
        return num / den

    # one λ at a time (vmapped, XLA kept every λ's terms alive at once)
    return jax.lax.map(one, lams)


def choose_wiener_lambda(G: GramOperator, b, lams=None):
    """The ``λ`` of ``lams`` (default 10⁻⁸ … 10⁰, 33 values) with the smallest GCV score."""
    lams = jnp.logspace(-8, 0, 33) if lams is None else jnp.asarray(lams)
    scores = gcv_wiener(G, b, lams)
    return lams[jnp.argmin(scores)], scores


def calibrate_time_offset(meas: Measurement, grid: VolumeGrid, albedo, *, t0_init=None,
                          fit_scale: bool = True, interp: str = "linear", max_steps: int = 30):
    """Fit a global time offset (and an intensity scale) for a scene of known albedo.

    Minimises ``‖s · A(t0) ρ − i‖²`` over ``t0`` (m of path; and ``s``) by optimistix
    Gauss–Newton; ``A(t0)`` uses linear time interpolation so the residual is differentiable
    in ``t0``. The search must start within about one pulse width of the answer (the residual
    is not convex in ``t0`` far from it).

    Returns
    -------
    dict
        ``t0`` (m), ``scale``, ``shift`` (``t0 − t0_init``, m), ``converged``, ``steps``.
    """
    import optimistix as optx

    if interp != "linear":
        raise ValueError("interp: calibration needs 'linear' (nearest has no t0 derivative)")
    t_init = float(meas.time.t0 if t0_init is None else t0_init)
    data = meas.data
    rho = jnp.asarray(albedo, data.dtype)
    norm = jnp.sqrt(jnp.vdot(data, data))

    def model(t0, s):
        t = eqx.tree_at(lambda a: a.t0, meas.time, jnp.asarray(t0, data.dtype))
        return s * forward(meas.scan, t, grid, rho, falloff=True, interp=interp)

    pred0 = model(t_init, 1.0)
    s0 = jnp.vdot(pred0, data) / jnp.maximum(jnp.vdot(pred0, pred0), jnp.finfo(data.dtype).tiny)

    def residual(p, _):
        s = s0 * jnp.exp(p[1]) if fit_scale else s0
        return (model(t_init + p[0], s) - data) / norm

    sol = optx.least_squares(residual, optx.GaussNewton(rtol=1e-8, atol=1e-10),
                             jnp.zeros(2, data.dtype), max_steps=max_steps, throw=False)
    p = sol.value
    return {"t0": t_init + float(p[0]), "shift": float(p[0]),
            "scale": float(s0 * jnp.exp(p[1])) if fit_scale else float(s0),
            "converged": bool(sol.result == optx.RESULTS.successful),
            "steps": int(sol.stats["num_steps"])}

