"""Linear solves shared by the kernel fit and the reconstruction methods (lineax behind it)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

__all__ = ["cg_normal", "lstsq_cg", "lsmr"]


def _norm(x):
    """``‖x‖₂`` without overflow: scaled by ``max|x|`` first (in float32 the squares of entries
    above ~1.8e19 overflow; ``GᵀG v`` of a falloff Gram reaches 1e28 near the wall)."""
    m = jnp.max(jnp.abs(x))
    ms = jnp.where((m > 0) & jnp.isfinite(m), m, 1.0)
    return jnp.linalg.norm(x / ms) * ms


def _no_tangents(options):
    """``options`` with gradients stopped at every array leaf. The start point and the
    preconditioner change the path to the solution, not the solution, so its derivative (lineax
    differentiates the solve implicitly) has no term in them; lineax refuses options that
    carry tangents (a start or preconditioner computed from the data, under ``jax.grad``)."""
    return jax.tree_util.tree_map(lambda a: jax.lax.stop_gradient(a) if eqx.is_array(a) else a,
                                  options)


def cg_normal(normal_op, rhs, *, rtol=1e-4, max_steps=50, x0=None, preconditioner=None):
    """Solve ``N x = rhs`` for a symmetric PSD ``normal_op`` with lineax CG.

    The stopping rule is the relative residual ``‖rhs − N x‖₂ ≤ rtol·‖rhs‖₂`` together with a
    CG step ``‖Δx‖`` below ``rtol`` in the normalised solution space (lineax tests both). lineax
    scales its tolerances per element, so the system is first normalised (``rhs/‖rhs‖``,
    ``N/s`` with ``s`` the Rayleigh quotient of ``rhs``) and solved with ``atol = rtol``,
    ``rtol = 0``: the residual test then reads exactly as above. Below ``10·eps`` of the dtype
    (``1.2e-6`` in float32) CG cannot go: it stops there, and ``converged`` says whether the
    ``rtol`` asked for was met.

    ``preconditioner`` (optional) applies an SPD approximation of ``N⁻¹``; ill-conditioned
    float32 systems (the Gram kernel is strongly low-pass) break CG down without one.

    Returns ``(x, info)`` with ``iterations``, ``relative_residual`` (recomputed from ``x``, not
    CG's recursive estimate), ``converged`` (the rule met within ``max_steps``) and
    ``breakdown`` (CG lost positivity; ``x`` is then the start point, not NaN).
    """
    # everything in normalised units: in float32, rhs·N·rhs overflows for raw photon counts
    tiny = jnp.finfo(rhs.dtype).tiny
    bnorm = _norm(rhs)
    bsafe = jnp.where(bnorm > 0, bnorm, 1.0)
    bhat = rhs / bsafe
    scale = jnp.vdot(bhat, normal_op(bhat))
    scale = jnp.where(jnp.isfinite(scale) & (scale > tiny), scale, 1.0)
    struct = jax.ShapeDtypeStruct(rhs.shape, rhs.dtype)

    def op_n(v):
        return normal_op(v) / scale

    op = lx.FunctionLinearOperator(op_n, struct, tags=lx.positive_semidefinite_tag)
    # CG stops at 10 eps of the dtype at the latest: below that the recursive residual still
    # falls but the true one no longer does, and lineax's periodic residual refresh makes the
    # iterate drift (float32, cond 180, rtol 1e-10: residual 5e-7 at step 18, 2e-2 after 200
    # steps). ``converged`` still compares the true residual with the rtol asked for.
    floor = 10 * float(jnp.finfo(rhs.dtype).eps)
    solver = lx.CG(rtol=0.0, atol=jnp.maximum(rtol, floor).astype(rhs.dtype),
                   norm=optx.two_norm, max_steps=max_steps)
    options = {} if x0 is None else {"y0": x0 * scale / bsafe}
    if preconditioner is not None:
        options["preconditioner"] = lx.FunctionLinearOperator(
            lambda v: preconditioner(v) * scale, struct, tags=lx.positive_semidefinite_tag)
    sol = lx.linear_solve(op, bhat, solver, options=_no_tangents(options), throw=False)
    # a CG breakdown (loss of positivity in finite precision) gives non-finite values: return
    # the start point instead, flagged, never NaN/Inf
    breakdown = ~jnp.all(jnp.isfinite(sol.value))
    y = jnp.where(breakdown, jnp.zeros_like(bhat) if x0 is None else options["y0"], sol.value)
    rel = jnp.where(bnorm > 0, jnp.linalg.norm(bhat - op_n(y)), 0.0)
    x = y * (bsafe / scale)
    return x, {"iterations": sol.stats["num_steps"], "relative_residual": rel,
               "converged": (rel <= rtol) & ~breakdown, "breakdown": breakdown}


def lstsq_cg(A, b, x_like, *, rtol=1e-6, max_steps=100):
    """``argmin ‖A x − b‖₂`` by CG on ``AᵀA x = Aᵀb``; ``Aᵀ`` by autodiff (``linear_transpose``).

    ``A`` is a linear function of an array shaped like ``x_like``. Returns ``(x, info)`` as
    :func:`cg_normal`.
    """
    At = jax.linear_transpose(A, x_like)

    def normal(x):
        return At(A(x))[0]

    return cg_normal(normal, At(b)[0], rtol=rtol, max_steps=max_steps)


def lsmr(A, b, x_like, *, rtol=1e-4, max_steps=50, x0=None):
    """``argmin ‖A x − b‖₂`` with lineax LSMR.

    ``A`` is a ``lineax.AbstractLinearOperator`` (its own ``.T``: e.g.
    :class:`nlosjax.linops.MeasurementOperator`, whose transpose is the hand-written exact
    backprojection) or a linear function (its transpose then by autodiff).

    LSMR works with ``A`` rather than ``AᵀA``, so its conditioning is ``cond(A)``, not its
    square: it stays stable in float32 where CG on the normal equations breaks down. Stopping
    rule (lineax/scipy LSMR with ``atol = 0``): ``‖Aᵀr‖ ≤ rtol·‖A‖·‖r‖`` (least-squares
    optimality) or ``‖r‖ ≤ rtol·(‖A‖‖x‖ + ‖b‖)`` or ``max_steps``. ``b`` is normalised first.

    Returns ``(x, info)``: ``iterations``, ``relative_residual`` ``‖b − Ax‖/‖b‖``,
    ``normal_residual`` ``‖Aᵀ(b − Ax)‖/‖Aᵀb‖``, ``converged`` (a tolerance met, not
    ``max_steps`` nor the condition limit), ``breakdown`` (non-finite output, replaced by the
    start point).
    """
    op = A if isinstance(A, lx.AbstractLinearOperator) else None
    if op is not None:
        A = op.mv
    if jax.config.jax_enable_x64 and b.dtype == jnp.float32:
        # lineax's LSMR mixes Python-float constants (float64 under x64) into float32
        # selects; run such problems in float64 and hand back float32
        A64 = lambda x: A(x.astype(jnp.float32)).astype(jnp.float64)  # noqa: E731
        x64 = None if x0 is None else x0.astype(jnp.float64)
        x, info = lsmr(A64, b.astype(jnp.float64), x_like.astype(jnp.float64), rtol=rtol,
                       max_steps=max_steps, x0=x64)
        return x.astype(jnp.float32), info
    bnorm = _norm(b)
    bsafe = jnp.where(bnorm > 0, bnorm, 1.0)
    struct = jax.ShapeDtypeStruct(x_like.shape, x_like.dtype)
    if op is None:
        op = lx.FunctionLinearOperator(A, struct)
    options = {} if x0 is None else {"y0": x0 / bsafe}
    # tolerances in b's dtype: Python floats become float64 under x64 and lineax then mixes
    # dtypes on float32 problems
    solver = lx.LSMR(rtol=jnp.asarray(rtol, b.dtype), atol=jnp.asarray(0.0, b.dtype),
                     max_steps=max_steps)
    sol = lx.linear_solve(op, b / bsafe, solver, options=_no_tangents(options), throw=False)
    breakdown = ~jnp.all(jnp.isfinite(sol.value))
    start = jnp.zeros_like(x_like) if x0 is None else options["y0"]
    y = jnp.where(breakdown, start, sol.value)
    r = b / bsafe - A(y)
    At = op.transpose().mv
    atb = jnp.linalg.norm(At(b / bsafe))
    normal = jnp.linalg.norm(At(r)) / jnp.where(atb > 0, atb, 1.0)
    converged = (sol.result == lx.RESULTS.successful) & (sol.stats["num_steps"] < max_steps)
    return y * bsafe, {"iterations": sol.stats["num_steps"],
                       "relative_residual": jnp.where(bnorm > 0, jnp.linalg.norm(r), 0.0),
                       "normal_residual": jnp.where(bnorm > 0, normal, 0.0),
                       "converged": converged & ~breakdown | (bnorm == 0),
                       "breakdown": breakdown}
