"""The priors' problem (nlosjax.wiener_priors): the Wiener problem plus priors.

Closed forms (no prior: the Wiener solution), the gradient against autodiff, the two solvers
against each other and the KKT conditions, the honest converged flag, and on a simulation the
product's defaults (gram-admm against gram-wiener).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax import metrics
from nlosjax.gram import GramOperator
from nlosjax.priors import make_prior
from nlosjax.solvers import ADMM, FISTA, solve
from nlosjax.wiener_priors import WienerPriorProblem


def _problem(prior=None, lam=1e-3, dtype=jnp.float64):
    rng = np.random.default_rng(0)
    n = (8, 9, 7)
    i, j, k = np.meshgrid(np.arange(9), np.arange(9), np.arange(7), indexing="ij")
    kern = np.exp(-((i - 4) ** 2 + (j - 4) ** 2) / 4.0 - (k - 3) ** 2 / 2.0)
    G = GramOperator(jnp.asarray(kern, dtype), n, weight=jnp.linspace(1.0, 0.3, 7, dtype=dtype))
    x = np.zeros(n)
    x[3:5, 3:6, 2] = 1.0
    x[1, 6, 5] = 0.5
    b = G(jnp.asarray(x, dtype)) + 0.01 * rng.standard_normal(n)
    return G, b, WienerPriorProblem.from_gram(G, b, lam, prior)


@pytest.mark.float64
def test_no_prior_minimiser_is_the_wiener_solution():
    G, b, p = _problem()
    u = p.wiener()
    ref = G.wiener(b, 1e-3, boundary="edge")
    np.testing.assert_allclose(p.albedo(u), ref, atol=1e-13 * float(jnp.max(jnp.abs(ref))))
    assert float(jnp.max(jnp.abs(p.gradient(u)))) < 1e-10
    # the units: the Wiener solution's peak on the volume is 1
    assert float(jnp.max(p.volume(u))) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.float64
def test_value_and_gradient_against_a_direct_evaluation():
    _, _, p = _problem()
    u = p.wiener() + 0.1 * jnp.asarray(np.random.default_rng(1).standard_normal(p.fft_shape))

    def direct(u):
        r = (jnp.fft.irfftn(p.kernel_hat * jnp.fft.rfftn(u), s=p.fft_shape)
             - jnp.fft.irfftn(p.b_hat, s=p.fft_shape))
        return 0.5 * jnp.sum(r**2) / p.lam + 0.5 * jnp.sum(u**2)

    v, g = p.value_and_grad(u)
    assert float(v) == pytest.approx(float(direct(u)), rel=1e-12)
    np.testing.assert_allclose(g, jax.grad(direct)(u), atol=1e-10 * float(jnp.max(jnp.abs(g))))
    # the closed-form Lipschitz constant bounds the curvature along a random direction
    d = jnp.asarray(np.random.default_rng(2).standard_normal(p.fft_shape))
    curv = jnp.vdot(d, p.gradient(u + d) - p.gradient(u)) / jnp.vdot(d, d)
    assert 0 < float(curv) <= float(p.lipschitz()) * (1 + 1e-12)


@pytest.mark.float64
# L1 is a separable prox as non-negativity is: the same path, `slow` (TV too, for time)
@pytest.mark.parametrize("weights", [{}, pytest.param({"l1": 0.05}, marks=pytest.mark.slow),
                                     pytest.param({"tv": 0.02}, marks=pytest.mark.slow)])
def test_admm_and_fista_solve_the_same_problem(weights):
    """One weight means one thing in both solvers: their solutions agree (TV included)."""
    prior = make_prior(nonneg=True, tv_iterations=300, **weights)
    _, _, p = _problem(prior)
    sa = solve(ADMM(rtol=1e-9, max_steps=20000, adapt=False), p, p.wiener())
    sf = solve(FISTA(rtol=1e-13, max_steps=20000), p, p.wiener())
    assert bool(sa.converged)
    ja, jf = float(p.objective(sa.value)), float(p.objective(sf.value))
    assert ja == pytest.approx(jf, rel=1e-8)
    peak = float(jnp.max(p.albedo(sf.value)))
    np.testing.assert_allclose(p.albedo(sa.value), p.albedo(sf.value), atol=1e-5 * peak)
    # and the prior changed the solution (the test would pass trivially otherwise)
    assert float(jnp.max(jnp.abs(p.albedo(sa.value) - p.albedo(p.wiener())))) > 1e-3 * peak


@pytest.mark.float64
@pytest.mark.parametrize("accelerate", [False, True])
def test_admm_tv_minimises_the_tv_objective(accelerate):
    """ADMM's TV split minimises the same J as FISTA's FGP prox (the slow test above checks the
    solutions agree): its converged objective is below any FISTA iterate's, with the momentum
    of fast ADMM on both splits too."""
    prior = make_prior(nonneg=True, tv=0.02, tv_iterations=50)
    _, _, p = _problem(prior)
    sa = solve(ADMM(rtol=1e-8, max_steps=20000, adapt=False, accelerate=accelerate), p,
               p.wiener())
    sf = solve(FISTA(rtol=1e-12, max_steps=300), p, p.wiener())
    assert bool(sa.converged)
    ja, jf, jw = (float(p.objective(v)) for v in (sa.value, sf.value, p.prox(p.wiener(), 1.0)))
    assert ja <= jf * (1 + 1e-7) and jf < jw
    assert jf - ja < 1e-2 * (jw - ja)  # FISTA is most of the way there: the same problem


@pytest.mark.float64
@pytest.mark.parametrize("relax, accelerate", [(1.0, False), (1.8, False), (1.0, True)])
def test_nonneg_solution_satisfies_kkt(relax, accelerate):
    _, _, p = _problem(make_prior(nonneg=True))
    sol = solve(ADMM(rtol=1e-10, max_steps=20000, adapt=False, relax=relax,
                     accelerate=accelerate), p, p.wiener())
    u, g = sol.value, p.gradient(sol.value)
    gv, uv = p.volume(g), p.volume(u)
    scale = float(jnp.max(jnp.abs(p.gradient(jnp.zeros_like(u)))))
    assert float(jnp.min(uv)) >= 0.0
    free = uv > 1e-6
    assert float(jnp.max(jnp.abs(jnp.where(free, gv, 0.0)))) < 1e-5 * scale
    assert float(jnp.min(jnp.where(free, 0.0, gv))) > -1e-5 * scale  # active: pushes below 0
    pad = jnp.ones(p.fft_shape, bool).at[:8, :9, :7].set(False)
    assert float(jnp.max(jnp.abs(jnp.where(pad, g, 0.0)))) < 1e-5 * scale
    assert int(jnp.sum(~free)) > 0  # the constraint is active somewhere


@pytest.mark.float64
@pytest.mark.parametrize("weights", [{"nonneg": True, "l1": 0.05},
                                     {"nonneg": True, "tv": 0.1}])
def test_admm_step_carries_the_objective_and_a_volume_dual(weights):
    from nlosjax.wiener_priors import admm_init, admm_step

    _, _, p = _problem(make_prior(**weights))
    c = admm_init(p, p.wiener(), 100.0, accelerate=True, form="grid")
    assert c["y1"].shape == p.vol_shape  # the dual of the free pad is zero: not stored
    for _ in range(4):
        c = admm_step(p, c, adapt=False, accelerate=True)
    # the step's objective (data term and ½‖u‖² by Parseval, prior at the feasible split)
    ref = p.data_term(c["u"]) + p.prior.value(p.volume(c["z1"]))
    assert abs(float(c["obj"]) - float(ref)) < 1e-10 * abs(float(ref))
    # in the pad the split is free: z₁ = u there
    pad = jnp.ones(p.fft_shape, bool).at[:8, :9, :7].set(False)
    assert float(jnp.max(jnp.abs(jnp.where(pad, c["z1"] - c["u"], 0.0)))) == 0.0


_SOLVER_CASES = [(True, 1.0, False, 20.0), (False, 1.0, False, 20.0), (False, 1.8, False, 20.0),
                 (True, 1.0, True, 3e4), (False, 1.8, True, 0.3)]  # adapt: μ moves both ways


@pytest.mark.float64
@pytest.mark.parametrize("tv, accelerate, relax, adapt, mu",  # TV with momentum: the grid
                         [(tv, *case) for tv in (0.0, 0.1) for case in _SOLVER_CASES
                          if not (tv and case[0])])
def test_spectral_admm_runs_the_grid_iteration(tv, accelerate, relax, adapt, mu):
    """The default state keeps the padded splits as spectra (one volume-sized FFT each way per
    step; TV's split on the volume's inner differences): its iterates, padded value,
    objective, residual, penalty and momentum are the padded-grid iteration's to rounding."""
    from nlosjax.wiener_priors import admm_init, admm_step, admm_value

    _, _, p = _problem(make_prior(nonneg=True, l1=0.05, tv=tv))
    cs = admm_init(p, p.wiener(), mu, accelerate)
    cg = admm_init(p, p.wiener(), mu, accelerate, form="grid")
    assert "W" in cs and cs["z1"].shape == p.vol_shape and "W" not in cg
    step = jax.jit(admm_step, static_argnums=(2, 3, 4))
    for _ in range(40):
        cs = step(p, cs, adapt, relax, accelerate)
        cg = step(p, cg, adapt, relax, accelerate)
    vs, vg = admm_value(p, cs), admm_value(p, cg)
    assert vs.shape == p.fft_shape
    assert float(jnp.max(jnp.abs(vs - vg))) < 1e-12 * float(jnp.max(jnp.abs(vg)))
    for key in ("res", "obj", "mu") + (("alpha", "comb") if accelerate else ()):
        assert float(cs[key]) == pytest.approx(float(cg[key]), rel=1e-9), key
    if adapt:
        assert float(cs["mu"]) != mu  # the penalty did move


def test_spectral_admm_form_is_checked():
    from nlosjax.wiener_priors import admm_init

    _, _, p = _problem(make_prior(nonneg=True, tv=0.1), dtype=jnp.float32)
    assert "W" not in admm_init(p, p.wiener(), 100.0, accelerate=True)  # auto: the grid
    with pytest.raises(ValueError, match="spectral.*accelerate"):
        admm_init(p, p.wiener(), 100.0, accelerate=True, form="spectral")
    with pytest.raises(ValueError, match="form"):
        admm_init(p, p.wiener(), 100.0, form="fourier")


def test_converged_flag_is_honest():
    _, _, p = _problem(make_prior(nonneg=True), dtype=jnp.float32)
    sol = solve(ADMM(rtol=1e-7, max_steps=3), p, p.wiener())
    assert not bool(sol.converged) and int(sol.iterations) == 3
    assert "not converged" in sol.message
    hist = np.asarray(sol.objective)
    assert np.all(np.isfinite(hist[:3]))


def test_relax_is_checked():
    from nlosjax.gram import GramOperator as _G
    from nlosjax.solvers import LeastSquares

    G = _G(jnp.ones((3, 3, 3)), (4, 4, 4))
    with pytest.raises(ValueError, match="relax"):
        solve(ADMM(relax=1.5), LeastSquares(G, jnp.ones((4, 4, 4))))
    with pytest.raises(ValueError, match="accelerate"):
        solve(ADMM(accelerate=True), LeastSquares(G, jnp.ones((4, 4, 4))))
    with pytest.raises(ValueError, match="relax.*accelerate"):  # momentum or over-relaxation
        ADMM(relax=1.5, accelerate=True)
    m, grid, _ = _s_capture(1e5)
    with pytest.raises(ValueError, match="relax"):
        nj.reconstruct(m, grid, method="gram-admm", relax=2.0)
    with pytest.raises(ValueError, match="relax.*accelerate=False"):
        nj.reconstruct(m, grid, method="gram-admm", relax=1.5)
    with pytest.raises(ValueError, match="accelerate"):
        nj.reconstruct(m, grid, method="gram-admm", accelerate="yes")


@pytest.mark.float64
def test_fast_admm_needs_fewer_steps_to_the_same_rule():
    """Fast ADMM (momentum, restart) and plain ADMM stop by one rule (consecutive iterates
    within rtol): to rtol 1e-6 the fast one takes fewer than 2/3 of the steps (109 against
    252 here) and stops no farther from the solution."""
    _, _, p = _problem(make_prior(nonneg=True))
    ref = solve(ADMM(rtol=1e-12, max_steps=20000, adapt=False, accelerate=True), p,
                p.wiener())
    peak = float(jnp.max(jnp.abs(p.albedo(ref.value))))
    steps, err = {}, {}
    for acc in (False, True):
        s = solve(ADMM(rtol=1e-6, max_steps=5000, mu=50.0, adapt=False, accelerate=acc), p,
                  p.wiener())
        assert bool(s.converged)
        steps[acc] = int(s.iterations)
        err[acc] = float(jnp.max(jnp.abs(p.albedo(s.value) - p.albedo(ref.value)))) / peak
    assert steps[True] < 2 * steps[False] / 3
    assert err[True] <= err[False] and err[True] < 1e-4


def _s_capture(photons):
    from nlosjax.simulate import SpadNoise, simulate_measurement
    from nlosjax.simulate.scenes import Scene, letter_s

    n = 16
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (n, n)), grid_shape=(n, n))
    t = nj.TimeAxis(0.0, 0.0096, 150)
    grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (16, 16, 12))
    sc = Scene.from_parts((letter_s((0.0, 0.0, 0.35), 0.22), 1.0), name="S")
    m = simulate_measurement(scan, t, sc, 20_000, seed=1, noise=SpadNoise(
        photons=photons, dark=0.05, ambient=0.05, jitter_sigma=0.004))
    return m, grid, sc.depth_map(grid)


def _score(r, grid, gt):
    return metrics.score(np.asarray(r.albedo, np.float64), grid, *gt)


def test_default_priors_help_and_say_what_they_chose():
    m, grid, gt = _s_capture(1e5)
    w = _score(nj.reconstruct(m, grid, method="gram-wiener"), grid, gt)
    r = nj.reconstruct(m, grid, method="gram-admm")
    s = _score(r, grid, gt)
    assert r.info["converged"], r.info["message"]
    assert s["iou"] >= w["iou"] + 0.02, (s, w)
    assert s["depth_rmse"] <= w["depth_rmse"] * 1.05 + 1e-9
    assert r.info["lambda_rule"].startswith("auto")
    assert r.info["lambda"] == max(r.info["lambda_gcv"], r.info["lambda_noise"])
    assert r.info["lambda_set_by"] in ("gcv", "the photon noise")
    assert r.info["weights"]["nonneg"] is True and "why" in r.info["weights"]


def test_auto_weight_within_3x_of_the_supervised_optimum():
    # few photons: GCV's λ does not move with the photon budget, the supervised optimum does
    m, grid, gt = _s_capture(1e3)
    r = nj.reconstruct(m, grid, method="gram-admm")
    assert r.info["lambda_set_by"] == "the photon noise", r.info
    gcv = r.info["lambda_gcv"]
    factors = np.array([1.0, 3.0, 10.0, 30.0, 100.0])
    ious = np.array([_score(nj.reconstruct(m, grid, method="gram-admm", snr=1.0 / (gcv * f)),
                            grid, gt)["iou"] for f in factors])
    # the optimum's plateau: the sweep's λ within 0.005 IoU of its best
    plateau = gcv * factors[ious >= ious.max() - 0.005]
    assert np.any((plateau / 3 <= r.info["lambda"]) & (r.info["lambda"] <= plateau * 3)), \
        (r.info["lambda"], gcv, ious)
    s = _score(r, grid, gt)
    assert s["iou"] >= ious[0] + 0.05, (s, ious)  # over GCV's λ alone (snr="gcv")


def test_auto_weight_takes_gcv_where_the_data_are_not_counts():
    m, grid, _ = _s_capture(1e4)
    r = nj.reconstruct(m.with_data(np.asarray(m.data) * 0.5), grid, method="gram-admm")
    assert r.info["lambda_set_by"].startswith("gcv (the data are not photon counts)")
    assert r.info["lambda"] == r.info["lambda_gcv"] and r.info["lambda_noise"] is None


def test_admm_auto_takes_momentum_without_tv_and_over_relaxation_with_it():
    import dataclasses

    from nlosjax.regularized import ADMMOptions, admm_acceleration

    o = ADMMOptions()
    assert admm_acceleration(o) == (True, 1.0)
    assert admm_acceleration(dataclasses.replace(o, tv=0.1)) == (False, 1.8)
    assert admm_acceleration(dataclasses.replace(o, accelerate=False)) == (False, 1.8)
    assert admm_acceleration(dataclasses.replace(o, tv=0.1, accelerate=True)) == (True, 1.0)
    assert admm_acceleration(dataclasses.replace(o, accelerate=False, relax=1.2)) == (False, 1.2)


@pytest.mark.float64
def test_auto_weight_gradient_is_the_derivative_at_the_chosen_lambda():
    # λ is piecewise constant in the data (a ladder, and the counts test): the apply's
    # gradient is the solution's derivative at the λ it chose, its noise probe not
    # differentiated
    m, grid, _ = _s_capture(1e3)
    m = m.with_data(np.asarray(m.data, np.float64))
    opts = dict(nonneg=False)  # the solution exact from the first step: the Wiener solution
    p = nj.plan(m, grid, "gram-admm", **opts)
    _, aux = p.apply_with_info(m.data, m.time.t0, m.scan)
    assert float(aux["lambda"]) > float(aux["lambda_gcv"])  # the photon noise set it
    fixed = nj.plan(m, grid, "gram-admm", snr=1.0 / float(aux["lambda"]), **opts)
    W = jnp.asarray(np.random.default_rng(0).random(grid.shape))
    g = jax.grad(lambda d: jnp.sum(W * p.apply(d, m.time.t0, m.scan)))(jnp.asarray(m.data))
    v = jnp.asarray(np.random.default_rng(1).normal(size=m.data.shape))
    eps = 1e-6 * float(jnp.abs(m.data).max())

    def f(d):
        return float(jnp.sum(W * fixed.apply(d, m.time.t0, m.scan)))

    fd = (f(m.data + eps * v) - f(m.data - eps * v)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.vdot(g, v)), fd, rtol=1e-6)
