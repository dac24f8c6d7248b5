"""float32, as users run it, against float64: accumulation over many pairs."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import nlosjax as nj

EPS32 = float(np.finfo(np.float32).eps)


def _geometry(rows=32):
    """Confocal 256 × 256 scan (65 536 pairs) of a 1 m wall, a 32³ grid 0.3–1.1 m deep (or its
    first ``rows`` x-rows: the same voxel centres) and a time axis holding every voxel's path
    (≤ 2·√(0.9² + 0.9² + 1.1²) = 3.4 m) with margin."""
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 1.0, (256, 256)), grid_shape=(256, 256))
    time = nj.TimeAxis(0.0, 0.02, 192)
    grid = nj.VolumeGrid([-0.4, -0.4, 0.3], [-0.4 + rows * 0.025, 0.4, 1.1], (rows, 32, 32))
    return scan, time, grid


def test_backprojection_accumulates_65536_pairs_to_sqrt_n_eps():
    """Aᵀy of 65 536 pairs in float32 against the same backprojection in float64.

    The transient is random per pair but flat in time, ``y[p, k] = a_p``: each pair then adds
    ``a_p·w_p(x)`` to a voxel whatever bin its path falls in, so the float32 paths'
    quantisation drops out and what is measured is the accumulation (``interp="nearest"``;
    "linear" adds the same terms with two gathers instead of one). Each voxel sums its own
    terms, so both are computed on the first x-row only (1024 voxels; the float32 rows are
    bitwise those of the whole 32³ grid: the same sequence of roundings per voxel, checked).

    Bound. A voxel sums n = 65 536 positive terms one pair after the other (``lax.scan`` over
    pairs, one pair per step). Step k rounds the partial sum S_k by a relative δ_k, |δ_k| ≤
    u = eps32/2, so the error is Σ δ_k S_k: at worst n·u·S_n (4e-3 here, never reached); with
    roughly independent δ_k (variance u²/3) its spread is u·√(Σ S_k²/3) ≈ u·S_n·√(n/9), a
    relative eps32·√n/6 ≈ 43 eps32. The ~10 roundings of each term (distances, falloff,
    weights) are independent and average out (≈ 10u/√n). Measured: 50 eps32 relative L2 over
    the row (48 over 4 rows, 35 over the volume), 147 eps32 at its worst voxel (154 over 4
    rows) — exactly what a sequential float32 sum of its terms gives (numpy's float32
    cumsum: 153 eps32 at the 4 rows' worst voxel; a pairwise sum: 0.1).
    The test allows √n·eps32 = 256 eps32 (3e-5) in L2 and 4√n·eps32 at any voxel: the right
    order for a sequential sum — an eps-sized bound would hold only for pairwise or compensated
    summation, while an n·eps bound would let a real loss (terms swallowed by a large
    accumulator) through.
    """
    n = 256 * 256
    rng = np.random.default_rng(0)
    a = rng.random(n)
    y = np.repeat(a[:, None], 192, axis=1)
    scan, time, grid = _geometry(rows=1)
    v32 = nj.backproject_data(scan, time, y.astype(np.float32), grid, interp="nearest")
    assert v32.dtype == np.float32 and v32.shape == (1, 32, 32)  # float32, the default
    with jax.enable_x64(True):  # the reference: the same computation in float64
        scan64, time64, grid64 = _geometry(rows=1)
        v64 = nj.backproject_data(scan64, time64, y, grid64, interp="nearest")
        assert v64.dtype == np.float64
        v64 = np.asarray(v64)
    v32 = np.asarray(v32, np.float64)
    assert np.all(v64 > 0)
    rel_l2 = np.linalg.norm(v32 - v64) / np.linalg.norm(v64)
    worst = np.max(np.abs(v32 - v64) / v64)
    assert rel_l2 <= np.sqrt(n) * EPS32, rel_l2 / EPS32
    assert worst <= 4 * np.sqrt(n) * EPS32, worst / EPS32


# the float64 marker (tests/conftest.py): x64 for the marked test only, and nothing compiled in
# one precision is reused in the other (JAX keys its caches on the flag)
@jax.jit
def _twice(x):
    return 2.0 * x + jax.numpy.arange(3.0)


def test_default_is_float32():
    assert not jax.config.jax_enable_x64
    assert jax.numpy.asarray(1.0).dtype == np.float32
    assert _twice(np.ones(3)).dtype == np.float32


@pytest.mark.float64  # checks the marker itself
def test_float64_marker_switches_x64_on_for_this_test():
    assert jax.config.jax_enable_x64
    assert jax.numpy.asarray(1.0).dtype == np.float64
    assert _twice(np.ones(3)).dtype == np.float64  # recompiled, not the float32 program


def test_and_off_again_after_it():
    test_default_is_float32()


def test_power_iteration_does_not_overflow():
    """‖GᵀG v‖ of a falloff Gram near the wall reaches 1e28 in float32: the squares of its
    entries overflow an unscaled norm (the estimate came out 0, and gram-fista NaN)."""
    from nlosjax.gram import GramOperator
    from nlosjax.solvers import power_iteration

    k = np.zeros((3, 3, 3))
    k[1, 1, 1] = 1.0
    G = GramOperator(k, (4, 4, 4), weight=np.full(4, 1e15))  # GᵀG = 1e30·I
    lam = float(power_iteration(G, (4, 4, 4), np.float32))
    np.testing.assert_allclose(lam, 1e30, rtol=1e-5)
