"""Numerical stability on hard cases: every method returns finite volumes and says what it did."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.gram import GramOperator
from nlosjax.kernels import Kernel
from nlosjax.linsolve import lsmr
from nlosjax.priors import make_prior
from nlosjax.solvers import ADMM, FISTA, LeastSquares, solve

FAST = {
    "bp": {},
    "fbp": {},
    "gram-wiener": {},
    # the scaling test compares two solves: LSMR from zero stopped early (rtol 1e-2: 7 steps
    # here) moved by 0.7 % of its peak under a 1e-6 change of b in float32 on this 6×6×5
    # problem, so the comparison runs a fixed 20 steps
    "gram-cg": {"max_steps": 20, "rtol": 1e-6},
    "gram-fista": {"max_steps": 20, "l1": 1e-3},
    "gram-admm": {"max_steps": 30, "l1": 1e-3},
}


def _point_measurement(scan, time, grid, idx, dtype=np.float64):
    rho = np.zeros(grid.shape)
    rho[idx] = 1.0
    data = np.asarray(nj.forward(scan, time, grid, rho, falloff=True)).astype(dtype)
    return nj.Measurement(scan, time, data)


def _finite(x):
    return bool(np.all(np.isfinite(np.asarray(x))))


def _kernel_opts():
    return {"kernel_options": {"cache": False}}


@pytest.mark.parametrize("method", [m for m in FAST if m.startswith("gram")])
def test_falloff_gram_close_to_the_wall_stays_finite(method):
    """The paper's 1/z⁴ instability: voxels 1.5 cm from the wall, falloff Gram (weight z⁻⁶)."""
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (10, 10)))
    time = nj.TimeAxis(0.0, 0.01, 60)
    grid = nj.VolumeGrid([-0.1, -0.1, 0.01], [0.1, 0.1, 0.21], (5, 5, 10))
    m = _point_measurement(scan, time, grid, (2, 2, 6))
    r = nj.reconstruct(m, grid, method=method, falloff=True, **FAST[method], **_kernel_opts())
    assert _finite(r.albedo)
    assert float(jnp.max(jnp.abs(r.albedo))) > 0


def test_kernel_spectrum_with_exact_zeros():
    # a box kernel of width 2 along x has a spectral zero at the Nyquist frequency
    K = np.zeros((3, 1, 1))
    K[1:, 0, 0] = 0.5
    G = GramOperator(K, (6, 4, 4))
    assert float(jnp.min(jnp.abs(G.kernel_hat))) < 1e-12
    b = G(jnp.asarray(np.random.default_rng(0).random((6, 4, 4))))
    for lam in (0.0, 1e-12, 1e-3):  # λ = 0 too: floored at eps(dtype), never 0/0
        assert _finite(G.wiener(b, lam)), lam
    for bad in (-1e-3, float("nan")):
        with pytest.raises(ValueError, match="lam: expected a relative regularisation"):
            G.wiener(b, bad)
    x, info = lsmr(G, b, b, rtol=1e-8, max_steps=100)
    assert _finite(x) and not bool(info["breakdown"])
    np.testing.assert_allclose(G(x), b, atol=1e-6 * float(jnp.max(jnp.abs(b))))
    for s in (FISTA(max_steps=50), ADMM(max_steps=50)):
        assert _finite(solve(s, LeastSquares(G, b, make_prior(l1=1e-3))).value)


@pytest.mark.parametrize("method", list(FAST))
def test_float32_with_large_photon_counts(method):
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.6, (10, 10)))
    time = nj.TimeAxis(0.0, 0.01, 120)
    grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (6, 6, 5))
    m = _point_measurement(scan, time, grid, (2, 3, 2))
    big = nj.Measurement(scan, time, (np.asarray(m.data) * 1e7).astype(np.float32))
    small = nj.Measurement(scan, time, (np.asarray(m.data)).astype(np.float32))
    ra = nj.reconstruct(big, grid, method=method, **FAST[method], **(
        _kernel_opts() if method.startswith("gram") else {}))
    assert ra.albedo.dtype == jnp.float32 and _finite(ra.albedo)
    idx = np.unravel_index(int(np.argmax(np.asarray(ra.albedo))), grid.shape)
    assert idx == (2, 3, 2)
    if method in ("bp", "fbp", "gram-wiener", "gram-cg"):  # linear methods: equivariant
        rb = nj.reconstruct(small, grid, method=method, **FAST[method], **(
            _kernel_opts() if method.startswith("gram") else {}))
        a, b = np.asarray(ra.albedo, np.float64) / 1e7, np.asarray(rb.albedo, np.float64)
        np.testing.assert_allclose(a, b, atol=2e-3 * np.abs(b).max())


@pytest.mark.parametrize("method", list(FAST) + ["full-cg", "full-fista", "full-poisson"])
def test_all_zero_measurement_gives_zeros_not_nan(method):
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.6, (6, 6)))
    time = nj.TimeAxis(0.0, 0.02, 50)
    grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (4, 4, 3))
    m = nj.Measurement(scan, time, np.zeros((36, 50)))
    opts = dict(FAST.get(method, {"max_steps": 5}))
    if method.startswith("gram"):
        opts.update(_kernel_opts())
    if method == "full-fista":
        opts["l1"] = 1e-3
    r = nj.reconstruct(m, grid, method=method, **opts)
    assert _finite(r.albedo)
    assert float(jnp.max(jnp.abs(r.albedo))) == 0.0


@pytest.mark.parametrize("method", list(FAST))
def test_sparse_8x8_scan(method):
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.8, (8, 8)), grid_shape=(8, 8))
    time = nj.TimeAxis(0.0, 0.01, 160)
    grid = nj.VolumeGrid([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (10, 10, 6))
    m = _point_measurement(scan, time, grid, (4, 6, 3))
    r = nj.reconstruct(m, grid, method=method, **FAST[method], **(
        _kernel_opts() if method.startswith("gram") else {}))
    assert _finite(r.albedo)
    idx = np.unravel_index(int(np.argmax(np.asarray(r.albedo))), grid.shape)
    assert max(abs(i - j) for i, j in zip(idx, (4, 6, 3), strict=True)) <= 1


@pytest.mark.parametrize("method", ["bp", "fbp", "gram-wiener", "gram-cg", "gram-admm"])
def test_5d_scan(method):
    wall = nj.Scan.grid((0, 0), 0.8, (4, 4))
    scan = nj.Scan.exhaustive(wall, wall + np.array([0.05, 0.05, 0.0]),
                              grid_shape=(4, 4, 4, 4))
    time = nj.TimeAxis(0.0, 0.01, 160)
    grid = nj.VolumeGrid([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (8, 8, 6))
    m = _point_measurement(scan, time, grid, (3, 5, 2))
    r = nj.reconstruct(m, grid, method=method, **FAST[method], **(
        _kernel_opts() if method.startswith("gram") else {}))
    assert _finite(r.albedo)
    idx = np.unravel_index(int(np.argmax(np.asarray(r.albedo))), grid.shape)
    assert max(abs(i - j) for i, j in zip(idx, (3, 5, 2), strict=True)) <= 1


def test_gram_wiener_snr_inf_is_floored_and_finite_on_an_exact_spectral_zero():
    """``snr=inf`` asks for λ = 0; a two-tap box [½, ½] along x, whose padded FFT length is
    even (6 + 3 − 1 = 8), has |f̂| = 0 exactly at Nyquist, where λ = 0 divided 0 by 0."""
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (6, 6)), grid_shape=(6, 6))
    time = nj.TimeAxis(0.0, 0.01, 80)
    grid = nj.VolumeGrid([-0.1, -0.1, 0.2], [0.1, 0.1, 0.3], (6, 4, 4))
    m = _point_measurement(scan, time, grid, (2, 1, 2), dtype=np.float32)
    box = np.zeros((3, 1, 1), np.float32)
    box[1:, 0, 0] = 0.5
    k = Kernel(box, 0, "two-tap box", {})
    G = k.operator(grid, dtype=jnp.float32)
    assert G.fft_shape[0] % 2 == 0 and float(jnp.min(jnp.abs(G.kernel_hat))) == 0.0
    r = nj.reconstruct(m, grid, method="gram-wiener", kernel=k, snr=float("inf"), fast_bp=False)
    assert r.albedo.dtype == jnp.float32 and _finite(r.albedo)
    assert float(jnp.max(jnp.abs(r.albedo))) > 0
    eps = float(jnp.finfo(jnp.float32).eps)
    assert r.info["lambda_requested"] == 0.0 and r.info["lambda_floored"] is True
    assert r.info["lambda"] == r.info["lambda_floor"] == eps
    # the floor is the rule of the solve itself: λ = 0 and λ = eps are the same solve
    b = nj.backproject(m, grid, falloff=False).astype(jnp.float32)
    np.testing.assert_array_equal(G.wiener(b, 0.0), G.wiener(b, eps))
    # and a finite snr above the floor is reported as given
    r2 = nj.reconstruct(m, grid, method="gram-wiener", kernel=k, snr=1e3, fast_bp=False)
    assert r2.info["lambda"] == r2.info["lambda_requested"] == 1e-3
    assert r2.info["lambda_floored"] is False
    for bad in (0.0, -1.0, float("nan"), "loud"):
        with pytest.raises(ValueError, match="snr: expected a (positive )?number"):
            nj.reconstruct(m, grid, method="gram-wiener", kernel=k, snr=bad, fast_bp=False)
