"""FBP filters: stencils against analytic derivatives; LoG independent of the voxel size."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj
from nlosjax import filters

EPS32 = float(np.finfo(np.float32).eps)


def _second_difference_tol(f, h, taps=4.0):
    """Rounding bound of float32 second differences of ``f`` (values up to max|f|) over a
    step ``h``: the stencil cancels ``f`` down to its curvature, leaving ≈ eps32 of the
    stencil's Σ|weights| (4 for 1, −2, 1) times max|f| per axis, divided by h²; ×2 margin."""
    return 2 * 3 * taps * EPS32 * float(np.abs(f).max()) / h**2


def _grid(n, size=0.4):
    return nj.VolumeGrid([-size / 2] * 2 + [0.1], [size / 2] * 2 + [0.1 + size], (n, n, n))


def test_laplacian_of_quadratic_voxel_and_metric_units():
    g = _grid(8)
    X, Y, Z = (np.asarray(c) for c in np.moveaxis(np.asarray(g.centers()), -1, 0))
    f = X**2 + 2 * Y**2 + 3 * Z**2
    inner = (slice(1, -1),) * 3
    lap_m = np.asarray(filters.laplacian(f, g, negate=False))
    h = float(g.voxel_size[0])
    np.testing.assert_allclose(lap_m[inner], 12.0, rtol=0, atol=_second_difference_tol(f, h))
    lap_v = np.asarray(filters.laplacian(f))  # voxel units, negated by default
    np.testing.assert_allclose(lap_v[inner], -12.0 * h**2, rtol=0,
                               atol=_second_difference_tol(f, 1.0))


def test_depth_second_difference_ignores_lateral_structure():
    g = _grid(6)
    X, _, Z = (np.asarray(c) for c in np.moveaxis(np.asarray(g.centers()), -1, 0))
    f = np.sin(7 * X) + Z**2
    out = np.asarray(filters.depth_second_difference(f, g, negate=False))
    tol = _second_difference_tol(f, float(g.voxel_size[2])) / 3  # one axis
    np.testing.assert_allclose(out[:, :, 1:-1], 2.0, rtol=0, atol=tol)


def test_log_of_quadratic_is_exact_in_the_interior():
    g = _grid(24)
    X, Y, Z = (np.asarray(c) for c in np.moveaxis(np.asarray(g.centers()), -1, 0))
    f = X**2 + Y**2 + Z**2
    out = np.asarray(filters.laplacian_of_gaussian(f, g, sigma=0.01, negate=False))
    r = int(np.ceil(4 * 0.01 / float(g.voxel_size[0]))) + 1
    inner = (slice(r, -r),) * 3
    # the same cancellation with the 7-tap sampled second derivative of the Gaussian, whose
    # Σ|weights| is ≈ 3 at sigma = 0.6 voxel (its float32 taps also sum to ≈ 0.2 eps32, not 0)
    tol = _second_difference_tol(f, float(g.voxel_size[0]), taps=3.0)
    np.testing.assert_allclose(out[inner], 6.0, rtol=0, atol=tol)


def test_log_does_not_change_with_voxel_size():
    """The same continuous blob at two resolutions gives the same LoG at the same points,
    while the scale-less voxel Laplacian changes by the factor h² between them."""
    sigma_blob, sigma = 0.03, 0.02
    log, lap = [], []
    for n in (20, 60):  # every coarse voxel centre is also a fine voxel centre (factor 3)
        g = _grid(n)
        c = np.asarray(g.centers())
        r2 = np.sum((c - np.array([0.0, 0.0, 0.3])) ** 2, axis=-1)
        f = np.exp(-r2 / (2 * sigma_blob**2))
        sub = (slice(1, None, 3),) * 3 if n == 60 else (slice(None),) * 3
        log.append(np.asarray(filters.laplacian_of_gaussian(f, g, sigma=sigma))[sub])
        lap.append(np.asarray(filters.laplacian(f))[sub])
    peak = np.abs(log[0]).max()
    assert np.abs(log[0] - log[1]).max() < 0.03 * peak
    ratio = np.abs(lap[0]).max() / np.abs(lap[1]).max()
    assert 7.0 < ratio < 11.0  # ≈ (h_coarse / h_fine)² = 9


def test_apply_filter_errors():
    g = _grid(4)
    vol = np.zeros(g.shape)
    with pytest.raises(ValueError, match="filter"):
        filters.apply_filter("sobel", vol, g)
    with pytest.raises(ValueError, match="sigma"):
        filters.apply_filter("log", vol, g)
    with pytest.raises(ValueError, match="sigma"):
        filters.laplacian_of_gaussian(vol, g, sigma=-1.0)
    with pytest.raises(ValueError, match="volume"):
        filters.laplacian(np.zeros((3, 3)))
