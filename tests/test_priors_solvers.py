"""Priors (prox against closed forms / brute force), FISTA and ADMM (float32, as users run
them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from nlosjax import priors as P
from nlosjax.gram import GramOperator
from nlosjax.solvers import ADMM, FISTA, MLEM, LeastSquares, solve

RNG = np.random.default_rng(5)
EPS32 = float(np.finfo(np.float32).eps)
# stopping rules float32 can meet: the relative change of the iterates does not go below a few
# eps32 (asked for 1e-12, FISTA and ADMM run all their steps and stay unconverged)
RTOL32 = 1e-6


def _brute_prox(prior, v, t):
    """argmin ½‖x − v‖² + t·Γ(x) by L-BFGS-B (bounds for the indicators)."""
    x0 = np.asarray(v).ravel()
    # compiled once: the minimiser calls it thousands of times (eager, 29 s a test)
    objective = jax.jit(lambda x: 0.5 * jnp.sum((x - v) ** 2) + t * prior.value(x))

    def f(x):
        return float(objective(jnp.asarray(x.reshape(v.shape), v.dtype)))

    bounds = None
    if isinstance(prior, P.Sum) and any(isinstance(p, P.NonNeg) for p in prior.terms):
        bounds = [(0, None)] * x0.size
    res = minimize(f, np.maximum(x0, 0) if bounds else x0, method="L-BFGS-B" if bounds else
                   "Powell", bounds=bounds, options={"maxiter": 20000, "xtol": 1e-10}
                   if not bounds else {"maxiter": 20000})
    return res.x.reshape(v.shape), res.fun


def test_gradient_divergence_are_negative_adjoints():
    x = RNG.random((4, 5, 3))
    p = RNG.random((3, 4, 5, 3))
    g = np.asarray(P.gradient3(jnp.asarray(x)))
    lhs = np.vdot(g, p)
    rhs = -np.vdot(x, np.asarray(P.divergence3(jnp.asarray(p))))
    # differences of float32 values: each product is rounded to ≈ eps32 of its own size, and
    # the signed sums cancel (Σ|terms| ≈ 150·|lhs| here), so the bound is on Σ|terms|
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=8 * EPS32 * np.vdot(np.abs(g), p))


def test_separable_proxes_closed_forms():
    v = jnp.asarray(RNG.normal(size=(4, 3, 2)))
    np.testing.assert_allclose(P.NonNeg().prox(v, 1.0), np.maximum(v, 0))
    np.testing.assert_allclose(P.L1(0.5).prox(v, 0.4), np.sign(v) * np.maximum(np.abs(v) - 0.2, 0))
    np.testing.assert_allclose(P.L1(0.5, nonneg=True).prox(v, 0.4), np.maximum(v - 0.2, 0))
    np.testing.assert_allclose(P.Box(-0.1, 0.3).prox(v, 1.0), np.clip(v, -0.1, 0.3))
    mask = RNG.random(v.shape) > 0.5
    np.testing.assert_allclose(P.Support(mask).prox(v, 1.0), np.where(mask, v, 0))
    s = P.Sum(P.NonNeg(), P.L1(0.5), P.Box(0.0, 0.25))
    np.testing.assert_allclose(s.prox(v, 0.4), np.clip(np.maximum(v - 0.2, 0), 0, 0.25))
    assert not s.value(-jnp.ones(3)) < np.inf


@pytest.mark.parametrize("isotropic", [True, False])
def test_tv_prox_against_brute_force(isotropic):
    v = jnp.asarray(RNG.random((3, 3, 2)))
    tv = P.TV(1.0, isotropic=isotropic, iterations=3000)
    x = tv.prox(v, 0.1)
    xb, fb = _brute_prox(tv, v, 0.1)
    f = float(0.5 * jnp.sum((x - v) ** 2) + 0.1 * tv.value(x))
    # never worse than a generic minimiser, and converged: more FGP steps change nothing
    assert f <= fb + 1e-6
    x2 = P.TV(1.0, isotropic=isotropic, iterations=6000).prox(v, 0.1)
    np.testing.assert_allclose(x, x2, atol=1e-6)


def test_tv_prox_two_voxel_closed_form():
    # one difference: the mean is kept and the half-difference shrinks by t·λ
    for a, b, lam in [(0.2, 1.0, 0.1), (0.5, 0.6, 0.2), (1.0, -1.0, 0.3)]:
        v = jnp.asarray([a, b]).reshape(2, 1, 1)
        x = np.asarray(P.TV(lam, iterations=2000).prox(v, 1.0)).ravel()
        m, d = (a + b) / 2, (b - a) / 2
        d2 = np.sign(d) * max(abs(d) - lam, 0.0)
        np.testing.assert_allclose(x, [m - d2, m + d2], atol=1e-9)


def test_tv_with_nonneg_and_l1_prox_against_brute_force():
    v = jnp.asarray(RNG.normal(size=(3, 2, 2)))
    prior = P.Sum(P.NonNeg(), P.L1(0.3), P.TV(0.5, iterations=3000))
    x = prior.prox(v, 0.5)
    assert float(jnp.min(x)) >= 0
    _, fb = _brute_prox(prior, v, 0.5)
    f = float(0.5 * jnp.sum((x - v) ** 2) + 0.5 * prior.value(x))
    assert f <= fb + 1e-6


def test_make_prior_and_errors():
    assert P.make_prior(nonneg=False) is None
    assert isinstance(P.make_prior(), P.NonNeg)
    s = P.make_prior(l1=0.1, tv=0.2)
    assert isinstance(s, P.Sum) and len(s.terms) == 3
    with pytest.raises(ValueError, match="l1"):
        P.make_prior(l1=-1.0)
    with pytest.raises(ValueError, match="total-variation"):
        P.Sum(P.TV(1.0), P.TV(2.0))


def _delta_gram(shape, weight=None):
    K = np.zeros((5, 5, 5))
    K[2, 2, 2] = 1.0
    return GramOperator(K, shape, weight)


@pytest.mark.parametrize("solver", [FISTA(rtol=RTOL32, max_steps=500),
                                    ADMM(rtol=RTOL32, max_steps=3000)])
def test_solvers_against_closed_form_soft_threshold(solver):
    G = _delta_gram((6, 5, 4))
    b = jnp.asarray(RNG.normal(size=(6, 5, 4)))
    sol = jax.jit(lambda p: solve(solver, p))(LeastSquares(G, b, P.make_prior(l1=0.3)))
    assert bool(sol.converged)
    # stopped at a relative change ≤ RTOL32: the error is of that order of max|b| (measured
    # 0.2·RTOL32 of it)
    np.testing.assert_allclose(np.asarray(sol.value), np.maximum(np.asarray(b) - 0.3, 0), rtol=0,
                               atol=4 * RTOL32 * float(jnp.max(jnp.abs(b))))
    hist = np.asarray(sol.objective)[: int(sol.iterations)]
    assert np.all(np.isfinite(hist)) and np.all(np.isnan(np.asarray(sol.objective)[int(
        sol.iterations):]))


@pytest.mark.parametrize("solver", [FISTA(rtol=1e-12, max_steps=2000),
                                    ADMM(rtol=1e-11, max_steps=4000)])
def test_solvers_against_closed_form_quadratic(solver):
    """No prior: the least-squares solution of a well-conditioned convolution."""
    K = np.zeros((3, 3, 3))
    K[1, 1, 1] = 1.0
    K[0, 1, 1] = K[1, 0, 1] = 0.2
    G = GramOperator(K, (4, 4, 3))
    x_true = RNG.random((4, 4, 3))
    b = G(jnp.asarray(x_true))
    prob = LeastSquares(G, b, None)
    sol = solve(solver, prob)
    # float32: the solution is good to a few cond(G)·eps32 of max|x| (cond = 1.4/0.6 ≈ 2.3;
    # measured 2.4 eps32 where XLA's code generation rounds differently)
    np.testing.assert_allclose(sol.value, x_true, rtol=0, atol=8 * 2.3 * EPS32 * x_true.max())


@pytest.mark.slow  # 8 s; the TV prox is checked against brute force in the default run
def test_fista_and_admm_agree_with_tv():
    K = np.exp(-np.sum(np.stack(np.meshgrid(*[np.arange(-2, 3)] * 3, indexing="ij")) ** 2,
                      axis=0) / 2.0)
    G = GramOperator(K, (6, 6, 4))
    x_true = np.zeros((6, 6, 4))
    x_true[1:4, 2:5, 1:3] = 1.0
    b = G(jnp.asarray(x_true)) + 0.05 * jnp.asarray(RNG.normal(size=(6, 6, 4)))
    prob = LeastSquares(G, b, P.make_prior(l1=0.05, tv=0.5, tv_iterations=200))
    # float32 meets RTOL32 (530 and 1100 steps); 1e-10 would run all 3000 and 4000
    a = solve(FISTA(rtol=RTOL32, max_steps=3000), prob)
    c = solve(ADMM(rtol=RTOL32, max_steps=4000), prob)
    assert bool(a.converged) and bool(c.converged)
    fa, fc = float(prob.objective(a.value)), float(prob.objective(c.value))
    assert abs(fa - fc) <= 2e-3 * abs(fa)
    np.testing.assert_allclose(a.value, c.value, atol=2e-2 * float(jnp.max(a.value)))


def test_honest_converged_flag_when_built_not_to_converge():
    K = RNG.random((9, 9, 7))
    G = GramOperator(K, (6, 5, 4))
    b = G(jnp.asarray(RNG.random((6, 5, 4))))
    prob = LeastSquares(G, b, P.make_prior(l1=1e-3))
    for s in (FISTA(rtol=1e-12, max_steps=5), ADMM(rtol=1e-12, max_steps=5)):
        sol = solve(s, prob)
        assert not bool(sol.converged) and int(sol.iterations) == 5
        assert "not converged" in sol.message


def test_fista_backtracking_matches_power_step():
    G = _delta_gram((4, 4, 3))
    b = jnp.asarray(RNG.normal(size=(4, 4, 3)))
    prob = LeastSquares(G, b, P.make_prior(l1=0.1))
    a = solve(FISTA(rtol=RTOL32, max_steps=300, stepsize="backtracking"), prob)
    assert bool(a.converged)
    exact = np.maximum(np.asarray(b) - 0.1, 0)
    # jaxopt's sufficient-decrease test compares f(x⁺) with f(y) + ⟨∇f, Δ⟩ + ‖Δ‖²/2t: once
    # ‖Δ‖² < eps32·f it is decided by the rounding of f, the step jumps between 1/8 and 2
    # (float32 only; float64 is exact in 2 steps) and the relative-change rule may stop at an
    # error ~ √(eps32·f*) rather than RTOL32 (measured ≤ 0.064·√(eps32·f*) over 30 draws)
    f_star = float(prob.objective(jnp.asarray(exact, jnp.float32)))
    np.testing.assert_allclose(np.asarray(a.value), exact, rtol=0,
                               atol=0.5 * np.sqrt(EPS32 * f_star))


def test_admm_rejects_non_gram_operator():
    prob = LeastSquares(_delta_gram((3, 3, 3)), jnp.zeros((3, 3, 3)), None)
    from nlosjax.regularized import _Scaled

    bad = LeastSquares(_Scaled(prob.op, jnp.asarray(1.0)), prob.b, None)
    with pytest.raises(ValueError, match="GramOperator"):
        solve(ADMM(max_steps=2), bad)


def test_mlem_poisson_against_closed_form():
    """Identity operator: the Poisson ML estimate is x = i − dark (where positive)."""
    G = _delta_gram((4, 3, 2))
    from nlosjax.regularized import PoissonProblem

    counts = jnp.asarray(RNG.poisson(20.0, size=(4, 3, 2)).astype(float)) + 1.0
    prob = PoissonProblem(G, counts, jnp.asarray(0.5), P.make_prior(nonneg=True))
    sol = solve(MLEM(rtol=1e-12, max_steps=200), prob, jnp.ones((4, 3, 2)))
    # the fixed point to float32 rounding: a few eps32 (measured 1.5 eps32)
    np.testing.assert_allclose(np.asarray(sol.value), np.asarray(counts) - 0.5, rtol=8 * EPS32)
    # with L1 (one-step-late is exact for the identity): x = i/(1 + λ) − dark
    prob = PoissonProblem(G, counts, jnp.asarray(0.5), P.make_prior(nonneg=True, l1=0.25))
    sol = solve(MLEM(rtol=1e-13, max_steps=2000), prob, jnp.ones((4, 3, 2)))
    np.testing.assert_allclose(sol.value, np.asarray(counts) / 1.25 - 0.5, rtol=1e-6)
    with pytest.raises(ValueError, match="L1"):
        solve(MLEM(max_steps=2), PoissonProblem(G, counts, jnp.asarray(0.5),
                                                P.make_prior(tv=0.1)), jnp.ones((4, 3, 2)))
