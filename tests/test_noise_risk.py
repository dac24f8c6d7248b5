"""The photon noise's rule of the priors' λ (nlosjax.gcv.noise_risk, choose_prior_lambda): the
risk estimate against the Wiener solution's true error (Monte Carlo, where the circulant model
is exact), the pooled sums against the exact ones, and the rule's pieces."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from nlosjax.gcv import (
    choose_prior_lambda,
    choose_wiener_lambda,
    is_count_data,
    noise_risk,
    poisson_noise_probe,
)
from nlosjax.gram import GramOperator


def _exact_case(dtype=jnp.float64):
    """A Gram operator with a compact kernel and an albedo held away from the volume's faces
    by more than the kernel's half-width, so that its cropped image ``b = Gρ`` embedded in
    the padded grid is exactly the circulant image of ``ρ``: there the estimate's only error
    is the bias and the noise that :func:`noise_risk` models."""
    i, j, k = np.meshgrid(np.arange(7), np.arange(7), np.arange(5), indexing="ij")
    kern = np.exp(-((i - 3) ** 2 + (j - 3) ** 2) / 3.0 - (k - 2) ** 2 / 1.5)
    n = (16, 16, 12)
    G = GramOperator(jnp.asarray(kern, dtype), n)
    rho = np.zeros(n)
    rho[5:8, 4:11, 5] = 1.0
    rho[9:12, 6:9, 7] = 0.6
    rho[6, 9, 4] = 1.5
    full = G._pad_origin(jnp.asarray(rho, dtype))
    circ = jnp.fft.irfftn(G.spectrum() * jnp.fft.rfftn(full), s=G.fft_shape)
    b = G._crop(circ)
    assert float(jnp.max(jnp.abs(G._embed(b) - circ))) < 1e-12 * float(jnp.max(jnp.abs(circ)))
    return G, b, full


def _wiener_padded(G, b, lam):
    K = G.spectrum()
    m = jnp.max(jnp.abs(K)) ** 2
    return jnp.fft.irfftn(jnp.conj(K) * jnp.fft.rfftn(G._embed(b)) / (jnp.abs(K) ** 2 + lam * m),
                          s=G.fft_shape)


@pytest.mark.float64
def test_noise_risk_tracks_the_true_error_of_the_wiener_solution():
    G, b0, full = _exact_case()
    rng = np.random.default_rng(0)
    lams = np.logspace(-6, 0, 13)
    sigma = 0.05 * float(jnp.max(b0))
    draws = 24
    shared, probed, true = (np.zeros(len(lams)) for _ in range(3))
    for _ in range(draws):
        n = sigma * rng.standard_normal(b0.shape)
        b = b0 + n
        # the formula's expectation, with the variance of the noise's power taken out: the
        # noise itself as the probe (|Kρ̂ + n̂|² − |n̂|² is still unbiased for |Kρ̂|²) ...
        shared += np.asarray(noise_risk(G, b, n, lams, boundary="zero", bins=None)) / draws
        # ... and as used, an independent draw of the same noise
        probe = sigma * rng.standard_normal(b0.shape)
        probed += np.asarray(noise_risk(G, b, probe, lams, boundary="zero", bins=None)) / draws
        for i, lam in enumerate(lams):
            true[i] += float(jnp.sum((_wiener_padded(G, b, lam) - full) ** 2)) / draws
    # E R(λ) = max|f̂|² · N_fft · E‖x_λ − ρ‖² + const (Parseval on the unnormalised rfftn)
    scale = float(jnp.max(jnp.abs(G.spectrum())) ** 2) * float(np.prod(G.fft_shape))
    d_est, d_true = shared - shared[-1], scale * (true - true[-1])
    span = np.ptp(d_true)
    assert np.max(np.abs(d_est - d_true)) < 0.02 * span, (d_est / span, d_true / span)
    near = lams >= 1e-4
    assert np.max(np.abs(d_est - d_true)[near]) < 0.05 * np.ptp(d_true[near])
    # the minimum sits inside the ladder (the noise does limit this problem), and the
    # independent probe finds it to one rung
    k = int(np.argmin(true))
    assert 0 < k < len(lams) - 1
    assert abs(int(np.argmin(shared)) - k) <= 1 and abs(int(np.argmin(probed)) - k) <= 1


@pytest.mark.float64
@pytest.mark.parametrize("boundary", ["edge", "zero"])
def test_pooled_noise_risk_matches_the_exact_sums(boundary):
    G, b0, _ = _exact_case()
    rng = np.random.default_rng(1)
    b = b0 + 0.02 * rng.standard_normal(b0.shape)
    noise = 0.02 * rng.standard_normal(b0.shape)
    lams = np.logspace(-7, 0, 15)
    exact = np.asarray(noise_risk(G, b, noise, lams, boundary=boundary, bins=None))
    pooled = np.asarray(noise_risk(G, b, noise, lams, boundary=boundary))
    np.testing.assert_allclose(pooled, exact, rtol=1e-4, atol=1e-6 * np.max(np.abs(exact)))


@pytest.mark.float64
def test_choose_prior_lambda_takes_the_larger_rule():
    G, b0, _ = _exact_case()
    rng = np.random.default_rng(2)
    quiet = b0 + 1e-6 * rng.standard_normal(b0.shape)
    loud = b0 + 0.2 * float(jnp.max(b0)) * rng.standard_normal(b0.shape)
    for b, sigma in ((quiet, 1e-6), (loud, 0.2 * float(jnp.max(b0)))):
        noise = sigma * rng.standard_normal(b0.shape)
        lam, lam_gcv, lam_noise = choose_prior_lambda(G, b, noise, boundary="zero")
        assert float(lam) == max(float(lam_gcv), float(lam_noise))
        assert float(lam_gcv) == float(choose_wiener_lambda(G, b)[0])
        assert float(choose_prior_lambda(G, b, noise, boundary="zero", gcv_scale=10.0)[1]) \
            == pytest.approx(10 * float(lam_gcv))
    # more noise, a larger noise λ
    lq = choose_prior_lambda(G, quiet, 1e-6 * rng.standard_normal(b0.shape), boundary="zero")[2]
    ll = choose_prior_lambda(G, loud, 0.2 * float(jnp.max(b0)) * rng.standard_normal(b0.shape),
                             boundary="zero")[2]
    assert float(ll) > 10 * float(lq)


def test_poisson_probe_has_the_counts_variance_and_fixed_signs():
    y = jnp.asarray(np.random.default_rng(3).poisson(4.0, (64, 300)), jnp.float32)
    p = poisson_noise_probe(y)
    np.testing.assert_array_equal(np.asarray(p), np.asarray(poisson_noise_probe(y)))
    np.testing.assert_allclose(np.asarray(p) ** 2, np.asarray(y), rtol=1e-6)
    s = np.sign(np.asarray(p))[np.asarray(y) > 0]
    assert abs(float(np.mean(s))) < 0.02  # ±1 in equal measure


def test_is_count_data():
    assert bool(is_count_data(jnp.asarray([[0, 3], [5, 1]], jnp.int32)))
    assert bool(is_count_data(jnp.asarray([[0.0, 3.0], [5.0, 1.0]], jnp.float32)))
    assert not bool(is_count_data(jnp.asarray([[0.5, 3.0]])))
    assert not bool(is_count_data(jnp.asarray([[-1.0, 3.0]])))
    assert not bool(is_count_data(jnp.asarray([[np.nan, 3.0]])))
    assert not bool(is_count_data(jnp.asarray([[np.inf, 3.0]])))
