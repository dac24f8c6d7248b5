"""The SPAD noise model: Poisson statistics, background, jitter, pile-up, seeds."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj
from nlosjax.simulate import noise as N


def test_poisson_statistics():
    lam = np.full((400, 500), 3.5)
    c = N.poisson(lam, seed=1)
    assert c.dtype == np.int64 and c.shape == lam.shape
    n = c.size
    # mean and variance both equal λ; 5-sigma bounds of their sampling errors
    assert abs(c.mean() - 3.5) < 5 * np.sqrt(3.5 / n)
    assert abs(c.var() - 3.5) < 5 * np.sqrt((2 * 3.5**2 + 3.5) / n)
    # the whole distribution: P(k) against the Poisson pmf
    from scipy.stats import poisson

    freq = np.bincount(c.ravel(), minlength=12)[:12] / n
    np.testing.assert_allclose(freq, poisson.pmf(np.arange(12), 3.5), atol=5e-3)
    # rates vary per bin: the mean follows them
    lam2 = np.linspace(0.0, 20.0, 50)[None].repeat(4000, 0)
    np.testing.assert_allclose(N.poisson(lam2, 2).mean(0), lam2[0], atol=0.35)


def test_same_seed_same_counts():
    lam = np.random.default_rng(0).uniform(0, 5, (30, 40))
    np.testing.assert_array_equal(N.poisson(lam, 7), N.poisson(lam, 7))
    assert not np.array_equal(N.poisson(lam, 7), N.poisson(lam, 8))
    model = N.SpadNoise(photons=1e4, dark=0.1, jitter_sigma=0.01)
    t = nj.TimeAxis(0.0, 0.01, 40)
    np.testing.assert_array_equal(model.apply(lam, t, seed=3), model.apply(lam, t, seed=3))
    np.testing.assert_array_equal(N.pileup(lam, 100, 4), N.pileup(lam, 100, 4))


def test_photon_budget_and_background():
    data = np.random.default_rng(1).uniform(0, 1, (10, 20))
    lam = N.scale_to_photons(data, 5e4)
    np.testing.assert_allclose(lam.sum(), 5e4, rtol=1e-12)
    np.testing.assert_allclose(lam / data, 5e4 / data.sum(), rtol=1e-12)
    bg = N.add_background(np.zeros((3, 5)), dark=0.2, ambient=[0.0, 1.0, 2.0])
    np.testing.assert_allclose(bg, [[0.2] * 5, [1.2] * 5, [2.2] * 5])
    # dark counts alone: Poisson with the dark rate
    c = N.poisson(N.add_background(np.zeros((2000, 100)), dark=0.3), seed=0)
    assert abs(c.mean() - 0.3) < 5 * np.sqrt(0.3 / c.size)
    with pytest.raises(ValueError, match="zero everywhere"):
        N.scale_to_photons(np.zeros(5), 10)
    with pytest.raises(ValueError, match=">= 0"):
        N.poisson([-1.0])
    with pytest.raises(ValueError, match="one per pair"):
        N.add_background(np.zeros((3, 5)), ambient=[1.0, 2.0])


def test_gaussian_jitter():
    w, sigma = 0.01, 0.023
    k, c = N.gaussian_kernel(sigma, w)
    np.testing.assert_allclose(k.sum(), 1.0, rtol=1e-14)
    m = np.arange(k.size) - c
    assert np.isclose(np.sum(m * k), 0.0, atol=1e-14)
    # a Gaussian integrated over bins: variance σ² + w²/12 (Sheppard)
    np.testing.assert_allclose(np.sum((m * w) ** 2 * k), sigma**2 + w**2 / 12, rtol=2e-3)
    t = nj.TimeAxis(0.0, w, 100)
    delta = np.zeros((2, 100))
    delta[:, 50] = 3.0
    out = N.jitter(delta, t, sigma=sigma)
    np.testing.assert_allclose(out.sum(1), 3.0, rtol=1e-12)  # nothing pushed out
    # the kernel of the axis' own (float32) bin width, 0.01 to 2e-8
    k_t, _ = N.gaussian_kernel(sigma, float(t.bin_width))
    np.testing.assert_allclose(out[0, 50 - c:50 + c + 1], 3.0 * k_t, rtol=1e-12)
    assert np.all(out >= 0)
    # near the end of the window the delayed part is lost
    edge = np.zeros(100)
    edge[-1] = 1.0
    assert 0.4 < N.jitter(edge, t, sigma=sigma).sum() < 0.6


def test_measured_irf():
    t = nj.TimeAxis(0.0, 0.01, 60)
    irf = np.array([0.0, 1.0, 4.0, 2.0, 1.0])  # peak (zero delay) at tap 2
    delta = np.zeros(60)
    delta[20] = 1.0
    out = N.jitter(delta, t, irf=irf)
    np.testing.assert_allclose(out[18:23], irf / irf.sum(), rtol=1e-12)
    assert np.argmax(out) == 20
    out_c = N.jitter(delta, t, irf=irf, irf_center=0)  # zero delay at the first tap
    np.testing.assert_allclose(out_c[20:25], irf / irf.sum(), rtol=1e-12)
    # an IRF sampled twice as finely is resampled onto the axis, its peak kept at zero delay
    fine = np.exp(-0.5 * ((np.arange(41) - 20) * 0.005 / 0.01) ** 2)
    out_f = N.jitter(delta, t, irf=fine, irf_bin_width=0.005)
    np.testing.assert_allclose(out_f.sum(), 1.0, rtol=1e-12)
    assert np.argmax(out_f) == 20
    np.testing.assert_allclose(out_f, N.jitter(delta, t, sigma=0.01), atol=0.02)
    with pytest.raises(ValueError, match="exactly one"):
        N.jitter(delta, t)


def test_pileup_and_coates_correction():
    lam = np.concatenate([np.full(20, 0.5), np.full(20, 20.0), np.full(20, 3.0)])[None]
    n_pulses = 200
    p = N.pileup_probabilities(lam, n_pulses)
    np.testing.assert_allclose(p.sum(-1), 1.0, rtol=1e-12)
    expected = N.pileup_expected(lam, n_pulses)
    # first-photon detection: later bins are starved (pile-up towards early bins)
    assert expected[0, 40:].sum() < 0.5 * lam[0, 40:].sum()
    mean_t = np.sum(np.arange(60) * expected) / expected.sum()
    assert mean_t < np.sum(np.arange(60) * lam) / lam.sum()
    # Coates' estimator inverts the expected histogram exactly
    np.testing.assert_allclose(N.coates_correction(expected, n_pulses), lam, rtol=1e-10)
    # ... and is close on average on sampled counts (many pulses → small bias)
    many = np.repeat(lam, 3000, 0)
    counts = N.pileup(many, 20_000, seed=0)
    assert counts.dtype == np.int64 and np.all(counts.sum(1) <= 20_000)
    est = N.coates_correction(counts, 20_000)
    # within 5 standard errors of the mean (the estimator's own spread over the rows)
    se = est.std(0) / np.sqrt(len(est))
    assert np.all(np.abs(est.mean(0) - lam[0]) < 5 * se + 1e-3 * lam[0])
    # at low flux pile-up is negligible: counts ≈ Poisson of λ
    low = N.pileup(np.full((4000, 30), 0.2), 100_000, seed=1)
    assert abs(low.mean() - 0.2) < 5 * np.sqrt(0.2 / low.size)
    with pytest.raises(ValueError, match="more detections"):
        N.coates_correction([[5.0, 6.0]], 10)


def test_spad_model_end_to_end():
    t = nj.TimeAxis(0.0, 0.01, 50)
    data = np.zeros((100, 50))
    data[:, 20] = 1.0
    model = N.SpadNoise(photons=100 * 400, dark=0.05, ambient=0.05, jitter_sigma=0.012)
    lam = model.expected(data, t)
    np.testing.assert_allclose(lam.sum(), 100 * 400 + 100 * 50 * 0.1, rtol=1e-9)
    c = model.apply(data, t, seed=0)
    assert c.dtype == np.int64 and c.shape == (100, 50)
    np.testing.assert_allclose(c.mean(0), lam[0], atol=5 * np.sqrt(lam[0].max() / 100))
    corrected = N.SpadNoise(photons=None, n_pulses=1000, correct_pileup=True).apply(
        np.full((500, 10), 50.0), t, seed=0)
    assert corrected.dtype == np.float64
    np.testing.assert_allclose(corrected.mean(0), 50.0, rtol=0.05)
    with pytest.raises(ValueError, match="not both"):
        N.SpadNoise(jitter_sigma=0.01, irf=(1.0, 2.0))
    with pytest.raises(ValueError, match="needs n_pulses"):
        N.SpadNoise(correct_pileup=True)
