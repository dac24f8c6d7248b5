"""Linear solves shared by the kernel fit and the reconstruction methods (lineax behind it)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

__all__ = ["cg_normal", "lstsq_cg"]


def cg_normal(normal_op, rhs, *, rtol=1e-4, max_steps=50, x0=None):
    """Solve ``N x = rhs`` for a symmetric PSD ``normal_op`` with lineax CG.

    The stopping rule is the relative residual ``‖rhs − N x‖₂ ≤ rtol·‖rhs‖₂`` together with a
    CG step ``‖Δx‖`` below ``rtol`` in the normalised solution space (lineax tests both). lineax
    scales its tolerances per element, so the system is first normalised (``rhs/‖rhs‖``,
    ``N/s`` with ``s`` the Rayleigh quotient of ``rhs``) and solved with ``atol = rtol``,
    ``rtol = 0``: the residual test then reads exactly as above.

    Returns ``(x, info)`` with ``iterations``, ``relative_residual`` (recomputed from ``x``, not
    CG's recursive estimate), ``converged`` (the rule met within ``max_steps``).
    """
    tiny = jnp.finfo(rhs.dtype).tiny
    bnorm = jnp.linalg.norm(rhs)
    bsafe = jnp.where(bnorm > 0, bnorm, 1.0)
    nb = normal_op(rhs)
    bb = jnp.vdot(rhs, rhs)
    scale = jnp.where(bb > tiny, jnp.vdot(rhs, nb) / jnp.where(bb > tiny, bb, 1.0), 1.0)
    scale = jnp.where(scale > 0, scale, 1.0)
    struct = jax.ShapeDtypeStruct(rhs.shape, rhs.dtype)
    op = lx.FunctionLinearOperator(lambda v: normal_op(v) / scale, struct,
                                   tags=lx.positive_semidefinite_tag)
    solver = lx.CG(rtol=0.0, atol=rtol, norm=optx.two_norm, max_steps=max_steps)
    options = {} if x0 is None else {"y0": x0 * scale / bsafe}
    sol = lx.linear_solve(op, rhs / bsafe, solver, options=options, throw=False)
    x = sol.value * bsafe / scale
    rel = jnp.where(bnorm > 0, jnp.linalg.norm(rhs - normal_op(x)) / bsafe, 0.0)
    return x, {"iterations": sol.stats["num_steps"], "relative_residual": rel,
               "converged": rel <= rtol}


def lstsq_cg(A, b, x_like, *, rtol=1e-6, max_steps=100):
    """``argmin ‖A x − b‖₂`` by CG on ``AᵀA x = Aᵀb``; ``Aᵀ`` by autodiff (``linear_transpose``).

    ``A`` is a linear function of an array shaped like ``x_like``. Returns ``(x, info)`` as
    :func:`cg_normal`.
    """
    At = jax.linear_transpose(A, x_like)

    def normal(x):
        return At(A(x))[0]

    return cg_normal(normal, At(b)[0], rtol=rtol, max_steps=max_steps)
