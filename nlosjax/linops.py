"""The measurement operator A and the Gram operator as ``lineax`` linear operators.

Both carry their hand-written exact transposes: ``MeasurementOperator(...).T`` is the
backprojection of :mod:`nlosjax.operators` (the same ``_pair_terms`` indices and weights as
the forward model, so ``⟨Aρ, i⟩ = ⟨ρ, Aᵀi⟩`` to rounding), and ``GramLinearOperator(G).T`` is
:meth:`nlosjax.gram.GramOperator.adjoint`. lineax solvers (``lx.linear_solve(A, i, lx.LSMR(...))``)
and users' code then use them instead of an autodiff transpose.

Materialising (``as_matrix``) applies the operator to every basis vector: for tests and tiny
problems only.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx

from .geometry import Scan, TimeAxis, VolumeGrid
from .gram import GramOperator
from .operators import backproject_data, check_operator_inputs, forward

__all__ = ["MeasurementOperator", "GramLinearOperator"]


def _dense(op) -> jax.Array:
    """``op`` as a ``(n_out, n_in)`` matrix, one basis vector at a time."""
    s = op.in_structure()
    n = int(jnp.prod(jnp.asarray(s.shape))) if s.shape else 1
    eye = jnp.eye(n, dtype=s.dtype)
    cols = jax.lax.map(lambda e: op.mv(e.reshape(s.shape)).ravel(), eye)
    return cols.T


class MeasurementOperator(lx.AbstractLinearOperator):
    """``A``: albedo ``(n_x, n_y, n_z)`` → transients ``(n_pairs, n_bins)`` (``transposed``:
    the backprojection ``Aᵀ``, the other way).

    Parameters
    ----------
    scan, time, grid
        The capture geometry and the voxel grid (pytrees: differentiable, traceable).
    falloff, interp, cosines, pair_chunk
        As for :func:`nlosjax.forward`; ``falloff=False`` is the support operator ``A > 0``,
        whose transpose is the alternative backprojection ``(A > 0)ᵀ``.
    dtype
        Floating dtype of both sides (default float32, or float64 under x64 if asked).
    """

    scan: Scan
    time: TimeAxis
    grid: VolumeGrid
    falloff: bool = eqx.field(static=True, default=True)
    interp: str = eqx.field(static=True, default="linear")
    cosines: bool = eqx.field(static=True, default=False)
    pair_chunk: int | None = eqx.field(static=True, default=None)
    dtype: object = eqx.field(static=True, default=None)
    transposed: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        check_operator_inputs(self.scan, self.time, self.grid, falloff=self.falloff,
                              interp=self.interp, cosines=self.cosines,
                              pair_chunk=self.pair_chunk, voxel_chunk=None)

    def _opts(self):
        return dict(falloff=self.falloff, interp=self.interp, cosines=self.cosines,
                    pair_chunk=self.pair_chunk, dtype=self._dtype())

    def _dtype(self):
        return jnp.dtype(jnp.float32 if self.dtype is None else self.dtype)

    def mv(self, vector):
        if self.transposed:
            return backproject_data(self.scan, self.time, vector, self.grid, **self._opts())
        return forward(self.scan, self.time, self.grid, vector, **self._opts())

    def as_matrix(self):
        return _dense(self)

    def transpose(self):
        return MeasurementOperator(self.scan, self.time, self.grid, self.falloff, self.interp,
                                   self.cosines, self.pair_chunk, self.dtype,
                                   not self.transposed)

    def _shapes(self):
        vol = jax.ShapeDtypeStruct(self.grid.shape, self._dtype())
        data = jax.ShapeDtypeStruct((self.scan.n_pairs, self.time.n_bins), self._dtype())
        return (data, vol) if self.transposed else (vol, data)

    def in_structure(self):
        return self._shapes()[0]

    def out_structure(self):
        return self._shapes()[1]


class GramLinearOperator(lx.AbstractLinearOperator):
    """``G ρ = f ∗ (d(z)·ρ)`` of a :class:`nlosjax.gram.GramOperator` (``transposed``: its
    exact adjoint ``d(z)·(f̃ ∗ ρ)``)."""

    G: GramOperator
    transposed: bool = eqx.field(static=True, default=False)

    def mv(self, vector):
        return self.G.adjoint(vector) if self.transposed else self.G(vector)

    def as_matrix(self):
        return _dense(self)

    def transpose(self):
        return GramLinearOperator(self.G, not self.transposed)

    def in_structure(self):
        return jax.ShapeDtypeStruct(self.G.vol_shape, self.G.kernel_hat.real.dtype)

    def out_structure(self):
        return self.in_structure()


_OPERATORS = (MeasurementOperator, GramLinearOperator)

for _cls in _OPERATORS:
    # mathematically the identity for operators defined by their action
    lx.linearise.register(_cls)(lambda op: op)
    lx.materialise.register(_cls)(lambda op: op)
    lx.conj.register(_cls)(lambda op: op)  # real operators
    lx.diagonal.register(_cls)(lambda op: jnp.diag(op.as_matrix()))
    lx.tridiagonal.register(_cls)(
        lambda op: (jnp.diag(m := op.as_matrix(), -1), jnp.diag(m), jnp.diag(m, 1)))
    # no structure is promised: A is rectangular, and G is not symmetric (d(z) on one side)
    for _fn in (lx.is_symmetric, lx.is_diagonal, lx.is_tridiagonal, lx.has_unit_diagonal,
                lx.is_lower_triangular, lx.is_upper_triangular, lx.is_positive_semidefinite,
                lx.is_negative_semidefinite):
        _fn.register(_cls)(lambda op: False)
