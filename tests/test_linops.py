"""A and the Gram operator as lineax operators with their hand-written exact transposes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.gram import GramOperator
from nlosjax.linops import GramLinearOperator, MeasurementOperator
from nlosjax.operators import backproject_data

RNG = np.random.default_rng(3)
SCAN = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (4, 4)))
TIME = nj.TimeAxis(0.2, 0.02, 60)
GRID = nj.VolumeGrid([-0.15, -0.15, 0.2], [0.15, 0.15, 0.4], (3, 3, 4))


@pytest.mark.float64  # the dot-product identity at float64 rounding level
@pytest.mark.parametrize("falloff", [True, False])
def test_measurement_operator_transpose_is_exact(falloff):
    A = MeasurementOperator(SCAN, TIME, GRID, falloff=falloff, dtype=jnp.float64)
    assert A.in_structure().shape == GRID.shape
    assert A.T.in_structure().shape == (SCAN.n_pairs, TIME.n_bins)
    x = jnp.asarray(RNG.normal(size=GRID.shape))
    y = jnp.asarray(RNG.normal(size=(SCAN.n_pairs, TIME.n_bins)))
    lhs, rhs = float(jnp.vdot(A.mv(x), y)), float(jnp.vdot(x, A.T.mv(y)))
    assert abs(lhs - rhs) <= 1e-12 * max(abs(lhs), 1.0)
    # the transpose is the backprojection itself, not an autodiff transpose of the gather
    np.testing.assert_allclose(A.T.mv(y), backproject_data(SCAN, TIME, y, GRID, falloff=falloff,
                                                           dtype=jnp.float64), rtol=1e-13)
    M = A.as_matrix()
    np.testing.assert_allclose(A.T.as_matrix(), M.T, rtol=1e-12, atol=1e-14)
    assert A.T.T == A and not lx.is_symmetric(A)


@pytest.mark.float64
def test_gram_operator_transpose_is_exact_and_lineax_solves_with_it():
    K = RNG.random((5, 5, 7))
    G = GramOperator(K, (3, 3, 4), weight=jnp.asarray([1.0, 0.5, 0.3, 0.2]))
    op = GramLinearOperator(G)
    M = op.as_matrix()
    np.testing.assert_allclose(op.T.as_matrix(), M.T, rtol=1e-12, atol=1e-14)
    b = jnp.asarray(RNG.normal(size=(3, 3, 4)))
    sol = lx.linear_solve(op, b, lx.LSMR(rtol=1e-12, atol=1e-12, max_steps=500), throw=False)
    x_ref = np.linalg.lstsq(np.asarray(M), np.asarray(b).ravel(), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(sol.value).ravel(), x_ref, rtol=1e-6, atol=1e-8)


@pytest.mark.float64
def test_lineax_least_squares_on_A_matches_dense_and_jits():
    A = MeasurementOperator(SCAN, TIME, GRID, dtype=jnp.float64)
    x_true = jnp.asarray(RNG.random(GRID.shape))
    b = A.mv(x_true)

    @jax.jit
    def solve(b):
        return lx.linear_solve(A, b, lx.LSMR(rtol=1e-12, atol=1e-12, max_steps=400),
                               throw=False).value

    x = solve(b)
    x_ref = np.linalg.lstsq(np.asarray(A.as_matrix()), np.asarray(b).ravel(), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(x).ravel(), x_ref, rtol=1e-5,
                               atol=1e-6 * np.abs(x_ref).max())


def test_bad_operator_options_name_the_field():
    with pytest.raises(ValueError, match="interp"):
        MeasurementOperator(SCAN, TIME, GRID, interp="cubic")
