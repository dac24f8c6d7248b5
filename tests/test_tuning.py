"""Autodiff tuning and calibration checked against finite differences and known answers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax import tuning
from nlosjax.gram import GramOperator
from nlosjax.priors import make_prior
from nlosjax.solvers import ADMM, FISTA, LeastSquares

RNG = np.random.default_rng(21)


def _problem():
    rng = np.random.default_rng(3)
    K = np.exp(-np.sum(np.stack(np.meshgrid(*[np.arange(-2, 3)] * 3, indexing="ij")) ** 2,
                      axis=0) / 1.5)
    K = 0.4 * K / K.sum()
    K[2, 2, 2] += 0.6  # a blur that FISTA inverts to 1e-12 in a few hundred steps
    G = GramOperator(K, (6, 6, 4))
    gt = np.zeros((6, 6, 4))
    gt[1:3, 2:5, 1] = 1.0
    gt[4, 1, 2] = 2.0
    b = G(jnp.asarray(gt)) + 0.02 * jnp.asarray(rng.normal(size=gt.shape))
    return G, b, jnp.asarray(gt)


def test_scale_invariant_error():
    gt = jnp.asarray(RNG.random((3, 3, 3)))
    # a squared relative error: the float32 rounding of 3·gt and of the fitted scale, squared
    assert float(tuning.scale_invariant_error(3.0 * gt, gt)) < (4 * np.finfo(np.float32).eps) ** 2
    assert float(tuning.scale_invariant_error(jnp.zeros_like(gt), gt)) == pytest.approx(1.0)


@pytest.mark.float64  # central differences (step 1e-5) of solutions converged to 1e-12
@pytest.mark.parametrize("mode", ["unrolled", "implicit"])
def test_hypergradient_matches_finite_differences(mode):
    G, b, gt = _problem()

    def make(theta):
        return LeastSquares(G, b, make_prior(l1=theta["l1"]))

    solver = FISTA(rtol=1e-12, max_steps=2000)
    assert bool(tuning.solve(solver, make({"l1": 0.01})).converged)  # implicit needs it
    theta = {"l1": jnp.asarray(0.01)}
    val, g = tuning.hypergradient(solver, make, theta, gt, mode=mode)
    eps = 1e-5

    def loss(l1):
        return float(tuning.scale_invariant_error(
            tuning.solve(solver, make({"l1": jnp.asarray(l1)})).value, gt))

    fd = (loss(0.01 + eps) - loss(0.01 - eps)) / (2 * eps)
    assert np.isfinite(float(val))
    np.testing.assert_allclose(float(g["l1"]), fd, rtol=2e-3, atol=1e-6)


@pytest.mark.float64  # central differences with a 1e-8 step
def test_unrolled_admm_gradient_for_tv_matches_finite_differences():
    G, b, gt = _problem()

    def make(theta):
        return LeastSquares(G, b, make_prior(tv=theta))

    solver = ADMM(rtol=0.0, max_steps=60, adapt=False, mu=0.05)  # fixed iterations
    _, g = tuning.hypergradient(solver, make, jnp.asarray(0.005), gt, mode="unrolled")

    def loss(tv):
        return float(tuning.scale_invariant_error(
            tuning.solve(solver, make(jnp.asarray(tv)), unroll=True).value, gt))

    eps = 1e-8  # the loss has kinks where a voxel's shrinkage switches: keep the step tiny
    fd = (loss(0.005 + eps) - loss(0.005 - eps)) / (2 * eps)
    np.testing.assert_allclose(float(g), fd, rtol=1e-3, atol=1e-7)


def test_wiener_tuning_and_gcv_land_near_the_supervised_optimum():
    rng = np.random.default_rng(3)
    r = np.arange(-4, 5)
    K = np.exp(-np.sum(np.stack(np.meshgrid(r, r, r, indexing="ij")) ** 2, axis=0) / 4.5)
    G = GramOperator(K / K.sum(), (16, 16, 12))
    gt = np.zeros((16, 16, 12))
    gt[2:6, 3:9, 3] = 1.0
    gt[10:12, 4, 2:8] = 2.0
    gt = jnp.asarray(gt)
    b = G(gt)
    b = b + 0.02 * float(jnp.max(b)) * jnp.asarray(rng.normal(size=gt.shape))
    lams = jnp.logspace(-8, 0, 33)
    errs = jnp.stack([tuning.scale_invariant_error(G.wiener(b, lam), gt) for lam in lams])
    best = float(lams[int(jnp.argmin(errs))])
    lam_ad, err_ad = tuning.tune_wiener(G, b, gt, log_lam0=-2.0)
    assert float(err_ad) <= float(errs.min()) * 1.01  # autodiff finds the grid's optimum
    lam_gcv, scores = tuning.choose_wiener_lambda(G, b, lams)
    assert scores.shape == (33,) and np.all(np.isfinite(np.asarray(scores)))
    # unsupervised GCV lands within half a decade of the supervised choice (measured: 0.25)
    assert abs(np.log10(float(lam_gcv)) - np.log10(best)) <= 0.5
    err_gcv = float(tuning.scale_invariant_error(G.wiener(b, lam_gcv), gt))
    assert err_gcv <= 1.05 * float(errs.min())
    # the pooled spectrum gives the exact sums' scores (binning error ~1e-6, float32 sums)
    exact = np.asarray(tuning.gcv_wiener(G, b, lams, bins=None))
    np.testing.assert_allclose(np.asarray(scores), exact, rtol=1e-4)
    coarse = np.asarray(tuning.gcv_wiener(G, b, lams, bins=16))  # 1 decade a class: it shows
    assert np.max(np.abs(coarse - exact) / exact) > 1e-4


def test_calibrate_time_offset_recovers_a_shift():
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.6, (8, 8)))
    grid = nj.VolumeGrid([-0.15, -0.15, 0.3], [0.15, 0.15, 0.45], (6, 6, 3))
    rho = np.zeros(grid.shape)
    rho[:, :, 1] = 1.0  # an extended object: smooth transients, a smooth residual in t0
    rho[4, 1, 2] = 0.5
    true_t = nj.TimeAxis(0.006, 0.01, 140)
    data = 3.0 * np.asarray(nj.forward(scan, true_t, grid, rho, interp="linear"))
    # the user believes t0 = 0
    m = nj.Measurement(scan, nj.TimeAxis(0.0, 0.01, 140), data)
    out = tuning.calibrate_time_offset(m, grid, rho)
    assert out["t0"] == pytest.approx(0.006, abs=2e-4)
    assert out["scale"] == pytest.approx(3.0, rel=2e-2)
    with pytest.raises(ValueError, match="interp"):
        tuning.calibrate_time_offset(m, grid, rho, interp="nearest")
    with pytest.raises(ValueError, match="mode"):
        tuning.hypergradient(FISTA(), lambda t: None, 0.1, rho, mode="magic")
    assert jax.numpy is jnp
