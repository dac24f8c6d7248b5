"""Public checks that users can run on the library's operators and on their own.

``check_adjoint(op, op_t, x_shape, y_shape)`` returns the relative dot-product error
``|<A x, y> − <x, Aᵀ y>| / max(|<A x, y>|, tiny)`` for random x, y: a pair of operators is an
adjoint pair when this is at rounding level (≈1e-15 in float64).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

__all__ = ["check_adjoint", "operator_pair"]


def check_adjoint(op: Callable, op_t: Callable, x_shape, y_shape, *, key=None,
                  dtype=None, n_trials: int = 1) -> float:
    """Largest relative dot-product error over ``n_trials`` random pairs (x, y).

    Parameters
    ----------
    op, op_t : callables
        ``op(x)`` with ``x`` of ``x_shape`` returns an array of ``y_shape``; ``op_t`` the reverse.
    x_shape, y_shape : tuple
    key : jax PRNG key, optional
    dtype : optional
        Dtype of the random vectors (float64 when x64 is enabled, else float32).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    worst = 0.0
    for _ in range(n_trials):
        key, kx, ky = jax.random.split(key, 3)
        x = jax.random.uniform(kx, tuple(x_shape), dtype)
        y = jax.random.uniform(ky, tuple(y_shape), dtype)
        ax = op(x)
        aty = op_t(y)
        if ax.shape != tuple(y_shape) or aty.shape != tuple(x_shape):
            raise ValueError(f"check_adjoint: op maps to {ax.shape} (expected {tuple(y_shape)}), "
                             f"op_t maps to {aty.shape} (expected {tuple(x_shape)})")
        lhs = jnp.vdot(ax, y)
        rhs = jnp.vdot(x, aty)
        scale = jnp.maximum(jnp.maximum(jnp.abs(lhs), jnp.abs(rhs)), jnp.finfo(dtype).tiny)
        worst = max(worst, float(jnp.abs(lhs - rhs) / scale))
    return worst


def operator_pair(scan, time, grid, **options):
    """``(A, Aᵀ)`` as closures over a geometry, for :func:`check_adjoint` or solvers."""
    from .operators import backproject_data, forward

    def A(x):
        return forward(scan, time, grid, x, **options)

    def At(y):
        return backproject_data(scan, time, y, grid, **options)

    return A, At
