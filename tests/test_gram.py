"""Gram PSFs, kernels, the rfftn Gram operator and the P1/P2 solvers (float32, as users run
them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import convolve

import nlosjax as nj
from nlosjax import gram, kernels
from nlosjax.backends import psf_windows_for
from nlosjax.deconv import cg_normal, full_cg, gram_cg
from nlosjax.testing import check_adjoint

RNG = np.random.default_rng(7)
SCAN = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 1.0, (16, 16)), grid_shape=(16, 16))
TIME = nj.TimeAxis(0.0, 0.01, 160)
GRID = nj.VolumeGrid([-0.1, -0.1, 0.4], [0.1, 0.1, 0.6], (6, 6, 5))
EPS32 = float(np.finfo(np.float32).eps)
# complex64 FFTs: ≈ eps32·log2(n) relative (to the norm) per transform, n ≈ 1500 here; a
# convolution or its adjoint takes two transforms and a product: ≲ 25 eps32 (measured ≈ 1 eps32)
FFT32 = 32 * EPS32


def test_gram_operator_is_linear_convolution_with_exact_adjoint():
    K = RNG.random((9, 7, 5))
    w = RNG.random(6) + 0.5
    G = gram.GramOperator(K, (5, 4, 6), weight=w)
    assert check_adjoint(G, G.adjoint, (5, 4, 6), (5, 4, 6), n_trials=3) <= FFT32
    x = RNG.random((5, 4, 6))
    full = convolve(x * w, K, mode="full")
    np.testing.assert_allclose(np.asarray(G(jnp.asarray(x))), full[4:9, 3:7, 2:8], rtol=0,
                               atol=FFT32 * np.abs(full).max())
    assert all(f >= n + k - 1 for f, n, k in zip(G.fft_shape, (5, 4, 6), K.shape, strict=True))
    with pytest.raises(ValueError, match="fft_shape"):
        gram.GramOperator(K, (5, 4, 6), fft_shape=(8, 8, 8))
    with pytest.raises(ValueError, match="rho"):
        G(jnp.zeros((5, 4, 5)))


@pytest.mark.parametrize("kshape", [(9, 7, 5), (8, 6, 4), (3, 2, 13), (11, 1, 6)])
def test_the_cropped_convolution_runs_exactly_on_the_small_apply_grid(kshape):
    # kernels wider and narrower than the volume, odd and even: no wrap reaches the crop
    n = (5, 4, 6)
    K = RNG.random(kshape)
    G = gram.GramOperator(K, n)
    x = RNG.random(n)
    full = convolve(x, K, mode="full")
    o = [k // 2 for k in kshape]
    want = full[o[0]:o[0] + n[0], o[1]:o[1] + n[1], o[2]:o[2] + n[2]]
    np.testing.assert_allclose(np.asarray(G(jnp.asarray(x))), want, rtol=0,
                               atol=FFT32 * np.abs(full).max())
    assert check_adjoint(G, G.adjoint, n, n, n_trials=3) <= FFT32
    need = [max(k, k // 2 + m, k + m - 1 - k // 2) for m, k in zip(n, kshape, strict=True)]
    assert all(need[i] <= G.apply_shape[i] < 2 * need[i] for i in range(3))
    assert G.apply_shape == gram.apply_shape_for(n, kshape)
    # the scaled operator scales both grids' spectra
    np.testing.assert_allclose(np.asarray(G.scaled(2.0)(jnp.asarray(x))), 2 * want, rtol=0,
                               atol=2 * FFT32 * np.abs(full).max())


def test_a_jitted_closure_over_the_operator_fences_its_spectrum():
    # a closed-over operator's spectrum is a constant: XLA folded |f̂|² and max at compile
    # time (8 s for a 64³ Wiener solve) until the solves read it behind a barrier
    G = gram.GramOperator(RNG.random((9, 7, 5)), (5, 4, 6))
    b = jnp.asarray(RNG.random((5, 4, 6)))
    from nlosjax.gcv import gcv_wiener

    for f in (lambda v: G.wiener(v, 1e-3), lambda v: G.precondition(v),
              lambda v: G.lipschitz() * v, lambda v: gcv_wiener(G, v, jnp.asarray([1e-3, 1e-1]))):
        jf = jax.jit(f)
        assert "optimization_barrier" in jf.lower(b).as_text()
        np.testing.assert_allclose(jf(b), f(b), rtol=1e-5, atol=1e-6 * float(jnp.abs(f(b)).max()))


def test_the_papers_kernel_applies_on_a_third_of_the_circulant_grid():
    grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 1.3], (64, 64, 64))
    G = gram.GramOperator(jnp.ones(gram.kernel_shape_for(grid), jnp.float32), grid.shape)
    assert G.fft_shape == (192, 192, 128) and G.apply_shape == (128, 128, 96)


def test_fast_len_is_smooth_and_minimal():
    for n in (1, 7, 11, 97, 209, 313):
        m = gram.fast_len(n)
        assert m >= n
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        assert k == 1
    assert gram.fast_len(97) == 100 and gram.fast_len(313) == 320


def _explicit_gram(scan, time, grid, falloff):
    """Dense AᵀA (or (A>0)ᵀA) column by column through the operators."""
    n = grid.n_voxels
    cols = []
    for v in range(n):
        e = np.zeros(n)
        e[v] = 1.0
        y = nj.forward(scan, time, grid, e.reshape(grid.shape), falloff=True)
        cols.append(np.asarray(nj.backproject_data(scan, time, y, grid, falloff=falloff)).ravel())
    return np.stack(cols, axis=1)


def test_psf_stack_is_the_psfs_one_by_one_with_one_compiled_backprojection(monkeypatch):
    """The kernel's PSFs as a stack: every PSF on a window of one shape (one compiled program);
    the fast path prepares one backprojection for the windows' union."""
    from nlosjax.baselines import fastbp

    FAST = psf_windows_for(True)
    grid = nj.VolumeGrid([-0.1, -0.1, 0.02], [0.1, 0.1, 0.22], (4, 4, 5))
    pts = np.array([[0.0, 0.0, 0.06], [0.05, -0.05, 0.14], [-0.05, 0.0, 0.18]])
    ks = (7, 7, 9)
    stack = np.asarray(gram.psf_stack(SCAN, TIME, grid, pts, kernel_shape=ks))
    for j, p in enumerate(pts):
        one = np.asarray(gram.psf(SCAN, TIME, grid, p, kernel_shape=ks))
        np.testing.assert_allclose(stack[j], one, rtol=0, atol=0)  # the same arithmetic
    assert np.all(stack[0, :, :, :3] == 0) and stack[0, :, :, 4].max() > 0  # behind the wall
    fast = np.asarray(gram.psf_stack(SCAN, TIME, grid, pts, kernel_shape=ks, windows=FAST))
    assert np.all(fast[0, :, :, :3] == 0)
    # the products in numpy (the default on a CPU platform) or as one compiled XLA program
    # for the 3 windows: the same PSFs, float rounding apart
    for host in (True, False):
        monkeypatch.setattr(fastbp, "_host_products", lambda host=host: host)
        before = fastbp._apply_window._cache_size()
        routed = np.asarray(gram.psf_stack(SCAN, TIME, grid, pts, kernel_shape=ks,
                                           windows=FAST))
        assert fastbp._apply_window._cache_size() - before <= (0 if host else 1)
        np.testing.assert_allclose(routed, fast, rtol=0, atol=1e-5 * np.abs(fast).max())
    # the union's ladder keeps the fast path's error (2x oversampled): ~1 %, and next to the
    # wall (the first PSF sits 1.5 voxels from it) 5 % already with a window of its own
    for j, bound in enumerate((0.1, 1e-2, 1e-2)):
        err = np.linalg.norm(fast[j] - stack[j]) / np.linalg.norm(stack[j])
        assert err < bound, (j, err)
    # past the union's size limit every window gets a plan of its own: the same PSFs
    monkeypatch.setattr(fastbp, "WINDOWS_UNION_MAX_BYTES", 0)
    own = np.asarray(gram.psf_stack(SCAN, TIME, grid, pts, kernel_shape=ks, windows=FAST))
    assert np.all(own[0, :, :, :3] == 0)
    for j, bound in enumerate((0.1, 1e-2, 1e-2)):
        err = np.linalg.norm(own[j] - stack[j]) / np.linalg.norm(stack[j])
        assert err < bound, (j, err)
    with pytest.raises(ValueError, match="points"):
        gram.psf_stack(SCAN, TIME, grid, pts[:, :2])


@pytest.mark.parametrize("falloff", [False, True])
def test_psf_is_the_exact_gram_column_and_normalised(falloff):
    grid = nj.VolumeGrid([-0.1, -0.1, 0.4], [0.1, 0.1, 0.6], (3, 3, 3))
    M = _explicit_gram(SCAN, TIME, grid, falloff)
    centers = np.asarray(grid.centers())
    p = gram.psf(SCAN, TIME, grid, centers[1, 1, 1], falloff=falloff, normalize=False)
    assert p.shape == (5, 5, 3)
    # the kernel grid around the centre voxel contains the whole volume at offsets -1..1
    col = M[:, 13].reshape(3, 3, 3)
    # the point's voxel is built from float64 centres, the volume's from float32 ones: paths
    # (≤ 2.1 m) differ by a few ulps, i.e. ≈ 2·eps32·2.1/0.01 ≈ 5e-5 of a 1 cm bin, that
    # fraction of a weight moving between bins (measured 7e-6 per entry)
    np.testing.assert_allclose(np.asarray(p[1:4, 1:4, :]), col, rtol=16 * EPS32,
                               atol=2 * EPS32 * 2.1 / 0.01 * np.abs(col).max())
    pn = gram.psf(SCAN, TIME, grid, centers[1, 1, 1], falloff=falloff)
    q = gram.depth_power(SCAN, falloff)
    assert q == (6 if falloff else 2)
    # the same PSF times z^q: q + 1 roundings
    np.testing.assert_allclose(np.asarray(pn), np.asarray(p) * centers[1, 1, 1, 2] ** q,
                               rtol=(q + 2) * EPS32)


def test_psf_kernel_voxels_behind_wall_are_zero():
    grid = nj.VolumeGrid([-0.1, -0.1, 0.02], [0.1, 0.1, 0.22], (4, 4, 5))
    p = np.asarray(gram.psf(SCAN, TIME, grid, (0.0, 0.0, 0.06), kernel_shape=(7, 7, 9)))
    # kernel z centres: 0.06 + (k - 4) * 0.04 -> the first three are at z <= 0
    assert np.all(p[:, :, :3] == 0) and np.all(np.isfinite(p)) and p[:, :, 4].max() > 0
    with pytest.raises(ValueError, match="kernel_shape"):
        gram.psf(SCAN, TIME, grid, (0, 0, 0.1), kernel_shape=(6, 7, 9))
    with pytest.raises(ValueError, match="point"):
        gram.psf(SCAN, TIME, grid, (0, 0, -0.1))


@pytest.mark.parametrize("falloff", [False, True])
def test_gram_convolution_against_explicit_gram_reports_error(falloff):
    """f ∗ (d·ρ) with the sampled kernel against explicit AᵀA on a small grid."""
    k = kernels.sampled_kernel(SCAN, TIME, GRID, falloff=falloff, cache=False)
    assert 0.8 < k.info["energy_fraction"] <= 1.0 + 1e-12
    G = k.operator(GRID)
    M = _explicit_gram(SCAN, TIME, GRID, falloff)
    x = RNG.random(GRID.shape)
    exact = (M @ x.ravel()).reshape(GRID.shape)
    approx = np.asarray(G(jnp.asarray(x)))
    err = np.linalg.norm(approx - exact) / np.linalg.norm(exact)
    # a wide wall (1 m) against a 0.2 m volume: the convolution is a good approximation
    # (measured: 8 % without falloff, 4.5 % with it)
    assert err < (0.06 if falloff else 0.10)
    # and the kernel is no accident: a kernel shifted by one voxel is clearly worse
    shifted = gram.GramOperator(np.roll(np.asarray(k.values), 1, axis=0), GRID.shape, G.weight)
    err_shift = np.linalg.norm(np.asarray(shifted(jnp.asarray(x))) - exact) / np.linalg.norm(exact)
    assert err_shift > 1.5 * err


def test_small_wall_breaks_assumption_and_is_reported():
    small = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.1, (6, 6)))
    wide = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 2.0, (16, 16)))
    grid = nj.VolumeGrid([-0.3, -0.3, 0.3], [0.3, 0.3, 0.6], (6, 6, 4))
    e_small = kernels.sampled_kernel(small, TIME, grid, cache=False).info["energy_fraction"]
    e_wide = kernels.sampled_kernel(wide, TIME, grid, cache=False).info["energy_fraction"]
    assert e_small < e_wide  # the error of the approximation is reported, not hidden
    assert e_small < 0.9


def test_rank1_recovers_an_exact_rank_one_stack():
    v = RNG.random((4, 3, 2))
    a = np.array([1.0, 2.0, 0.5])
    stack = jnp.asarray(a[:, None, None, None] * v[None])
    kern, coef, energy = kernels.rank1(stack)
    # float32 eigh of an exactly rank-1 Gram (the gap is the whole spectrum): a few eps32
    np.testing.assert_allclose(float(energy), 1.0, rtol=16 * EPS32)
    np.testing.assert_allclose(np.asarray(coef)[:, None, None, None] * np.asarray(kern),
                               np.asarray(stack), rtol=16 * EPS32)
    np.testing.assert_allclose(np.mean(coef), 1.0)


@pytest.mark.parametrize("shape, shift, expect, computed", [
    ((8, 8, 5), 0.0, ["x", "y", "xy"], 9),
    ((12, 12, 5), 0.0, ["xy"], 18),  # the fractions 1/6, 5/6 fall on voxel faces: no mirror
    ((8, 8, 5), 0.05, ["y"], 18),  # the scan off the grid's centre in x
])
def test_sampled_kernel_from_one_psf_per_mirror_orbit_equals_all_27(monkeypatch, shape, shift,
                                                                    expect, computed):
    scan = nj.Scan.confocal(nj.Scan.grid((shift, 0.0), 0.6, (16, 16)), grid_shape=(16, 16))
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.5], shape)
    k = kernels.sampled_kernel(scan, TIME, grid, cache=False)
    assert k.info["symmetries"] == ",".join(expect)
    assert k.info["n_psfs_computed"] == computed
    monkeypatch.setattr(kernels, "_mirror_symmetries", lambda *a: ())
    full = kernels.sampled_kernel(scan, TIME, grid, cache=False)
    assert full.info["n_psfs_computed"] == 27
    # the mirrored PSFs are the computed ones to float32 rounding (measured 4e-7)
    a, b = np.asarray(k.values), np.asarray(full.values)
    assert np.linalg.norm(a - b) / np.linalg.norm(b) < 16 * EPS32
    assert abs(k.info["energy_fraction"] - full.info["energy_fraction"]) < 16 * EPS32


def test_mirror_symmetries_survive_float32_corners_off_the_origin():
    """A square grid off the origin: its float32 corners give lateral extents that differ by
    rounding (1.00000002 against 1), still the xy swap's symmetry."""
    from nlosjax.kernels import _mirror_symmetries

    grid = nj.VolumeGrid([0.1, -0.3, 0.4], [1.1, 0.7, 1.2], (16, 16, 16))
    scan = nj.Scan.confocal(nj.Scan.grid((0.6, 0.2), 1.0, (8, 8)), grid_shape=(8, 8))
    assert _mirror_symmetries(scan, grid, 3, None) == ("x", "y", "xy")
    wider = nj.VolumeGrid([0.1, -0.3, 0.4], [1.1, 0.71, 1.2], (16, 16, 16))  # 1 % wider in y
    assert "xy" not in _mirror_symmetries(scan, wider, 3, None)


def test_kernel_cache_roundtrip(tmp_path):
    k1 = kernels.sampled_kernel(SCAN, TIME, GRID, cache=tmp_path)
    assert not k1.info["cached"] and len(list(tmp_path.glob("*.npz"))) == 1
    k2 = kernels.sampled_kernel(SCAN, TIME, GRID, cache=tmp_path)
    assert k2.info["cached"]
    np.testing.assert_array_equal(k1.values, k2.values)
    # another geometry gets another entry
    kernels.sampled_kernel(SCAN, nj.TimeAxis(0.0, 0.01, 150), GRID, cache=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    # the same setup under another world origin (scan and grid translated together) reuses it
    shift = np.array([0.3, -0.2, 0.0])
    moved = nj.Scan.confocal(np.asarray(SCAN.sensor_points) + shift, grid_shape=(16, 16))
    k_moved = kernels.sampled_kernel(moved, TIME, nj.VolumeGrid(np.asarray(GRID.lo) + shift,
                                                                np.asarray(GRID.hi) + shift,
                                                                GRID.shape), cache=tmp_path)
    assert k_moved.info["cached"] and len(list(tmp_path.glob("*.npz"))) == 2
    # the scan moved against the grid is another geometry
    kernels.sampled_kernel(moved, TIME, GRID, cache=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 3
    # a corrupt entry is recomputed, not trusted
    for p in tmp_path.glob("*.npz"):
        p.write_bytes(b"garbage")
    k3 = kernels.sampled_kernel(SCAN, TIME, GRID, cache=tmp_path)
    assert not k3.info["cached"]
    np.testing.assert_allclose(k3.values, k1.values)


def test_kernel_cache_reuses_a_kernel_for_a_t0_moved_by_whole_bins(tmp_path):
    from nlosjax.grids import reachable_bins

    def cropped(t0):  # an axis long enough that the grid's reach is inside it either way
        t = nj.TimeAxis(t0, 0.01, 260)
        return t.crop(*reachable_bins(SCAN, t, GRID))

    k1 = kernels.sampled_kernel(SCAN, cropped(0.0), GRID, cache=tmp_path)
    # t0 corrected by 3 bins, then cropped (what reconstruct and the plan do): the same PSFs
    moved = kernels.sampled_kernel(SCAN, cropped(-0.03), GRID, cache=tmp_path)
    assert moved.info["cached"] and len(list(tmp_path.glob("*.npz"))) == 1
    fresh = kernels.sampled_kernel(SCAN, cropped(-0.03), GRID, cache=False)
    np.testing.assert_allclose(fresh.values, k1.values, rtol=0,
                               atol=1e-5 * float(np.abs(np.asarray(k1.values)).max()))
    # a third of a bin moves every path against the bin edges: another kernel
    third = kernels.sampled_kernel(SCAN, cropped(0.01 / 3), GRID, cache=tmp_path)
    assert not third.info["cached"] and len(list(tmp_path.glob("*.npz"))) == 2


def test_kernel_cache_is_per_dtype(tmp_path):
    """A kernel cached by a float32 run is not served to a float64 run of the same geometry
    (binary fractions: the same numbers in both precisions, so the geometry alone cannot tell
    the two apart)."""
    def geometry():
        scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 1.0, (4, 4)), grid_shape=(4, 4))
        return scan, nj.TimeAxis(0.0, 1 / 64, 100), nj.VolumeGrid([-0.125] * 2 + [0.375],
                                                                   [0.125] * 2 + [0.625],
                                                                   (3, 3, 3))

    k32 = kernels.sampled_kernel(*geometry(), n_samples=1, cache=tmp_path)
    assert not k32.info["cached"] and np.asarray(k32.values).dtype == np.float32
    with jax.enable_x64(True):  # a float64 run, asked for by name
        k64 = kernels.sampled_kernel(*geometry(), n_samples=1, cache=tmp_path)
        assert not k64.info["cached"] and np.asarray(k64.values).dtype == np.float64
    again = kernels.sampled_kernel(*geometry(), n_samples=1, cache=tmp_path)
    assert again.info["cached"] and np.asarray(again.values).dtype == np.float32


def test_wiener_is_the_exact_circulant_tikhonov_solution():
    K = RNG.random((5, 5, 3))
    G = gram.GramOperator(K, (4, 4, 3))
    b = jnp.asarray(RNG.random((4, 4, 3)))
    lam = 1e-2
    u = G.wiener(b, lam)
    # the same system solved densely on the padded grid
    L = G.fft_shape
    N = int(np.prod(L))
    Kp = np.zeros(L)
    Kp[:5, :5, :3] = K
    C = np.zeros((N, N))
    for j in range(N):
        e = np.zeros(N)
        e[j] = 1
        C[:, j] = np.real(np.fft.ifftn(np.fft.fftn(Kp) * np.fft.fftn(e.reshape(L)))).ravel()
    bt = np.asarray(G._embed(b)).ravel()
    lam_abs = lam * np.max(np.abs(np.fft.rfftn(Kp)) ** 2)
    ud = np.linalg.solve(C.T @ C + lam_abs * np.eye(N), C.T @ bt).reshape(L)[:4, :4, :3]
    # complex64 FFTs (FFT32 of the norm) through the filter conj(K)/(|K|² + λ·max|K|²), whose
    # gain is at most 1/(2√λ) = 5 times its gain at max|K|: ≤ 5·FFT32 of max|u| (measured
    # 0.3 eps32 of it)
    np.testing.assert_allclose(np.asarray(u), ud, rtol=0,
                               atol=5 * FFT32 * np.abs(ud).max())


def test_extend_continues_the_faces_with_a_taper_and_zero_is_the_old_embedding():
    G = gram.GramOperator(RNG.random((9, 9, 5)), (6, 6, 4))
    b = jnp.asarray(RNG.random((6, 6, 4)) + 1.0)
    np.testing.assert_array_equal(G.extend(b, "zero"), G._embed(b))
    o, n, f = G._offset, G.vol_shape, G.fft_shape
    for mode in ("edge", "reflect"):
        e = np.asarray(G.extend(b, mode, taper=0.5))
        inner = e[o[0]:o[0] + n[0], o[1]:o[1] + n[1], o[2]:o[2] + n[2]]
        np.testing.assert_allclose(inner, b)           # the volume itself untouched
        assert np.all(np.isfinite(e)) and e.min() >= 0.0
        # just past the +x face: the face slice ("edge") or the one inside it ("reflect",
        # mirrored about the face voxel) times a taper weight in (0, 1)
        src = b[-1] if mode == "edge" else b[-2]
        ratio = e[o[0] + n[0], o[1]:o[1] + n[1], o[2]:o[2] + n[2]] / src
        assert np.all(ratio > 0.3) and np.all(ratio < 1.0)
        # the far half of the pad (where the periodic grid wraps) is zero
        far = (o[0] + n[0] + (f[0] - n[0]) // 2) % f[0]
        assert np.all(e[far] == 0.0)
    with pytest.raises(ValueError, match="boundary"):
        G.extend(b, "wrap")
    with pytest.raises(ValueError, match="taper"):
        G.extend(b, "edge", taper=1.5)


def test_gram_wiener_defaults_to_edge_padding():
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (8, 8)), grid_shape=(8, 8))
    t = nj.TimeAxis(0.0, 0.01, 160)
    grid = nj.VolumeGrid([-0.1, -0.1, 0.2], [0.1, 0.1, 0.4], (6, 6, 6))
    rho = np.zeros(grid.shape)
    rho[2, 3, 2] = 1.0
    meas = nj.Measurement(scan, t, nj.forward(scan, t, grid, rho, falloff=True))
    k = "analytic"  # no PSFs: this is about the padding, not the kernel
    edge = nj.reconstruct(meas, grid, method="gram-wiener", snr=1e3, kernel=k)
    zero = nj.reconstruct(meas, grid, method="gram-wiener", snr=1e3, boundary="zero", kernel=k)
    assert edge.info["options"]["boundary"] == "edge"
    assert not np.allclose(np.asarray(edge.albedo), np.asarray(zero.albedo))
    for r in (edge, zero):
        assert np.unravel_index(np.argmax(np.asarray(r.albedo)), grid.shape) == (2, 3, 2)
    with pytest.raises(ValueError, match="boundary"):
        nj.reconstruct(meas, grid, method="gram-wiener", boundary="periodic")


def test_cg_normal_against_dense_solve_and_honest_flag():
    A = RNG.random((30, 12))
    N = A.T @ A
    b = RNG.random(12)
    # float32 CG stalls at a relative residual ≈ 5e-7 here (cond 180); ask for 1e-5
    x, info = cg_normal(lambda v: jnp.asarray(N) @ v, jnp.asarray(b), rtol=1e-5, max_steps=200)
    xs = np.linalg.solve(N, b)
    assert bool(info["converged"]) and float(info["relative_residual"]) <= 1e-5
    # forward error ≤ cond(N)·relative residual (plus the rounding of N and b to float32)
    err = np.linalg.norm(np.asarray(x) - xs) / np.linalg.norm(xs)
    assert err <= np.linalg.cond(N) * (1e-5 + 4 * EPS32)
    # a tolerance below float32's reach: CG stops at its floor (10 eps32) instead of drifting
    # for all max_steps (it reached 2e-2 after 200 steps), and says it did not converge
    x, info = cg_normal(lambda v: jnp.asarray(N) @ v, jnp.asarray(b), rtol=1e-10, max_steps=200)
    assert not bool(info["converged"]) and int(info["iterations"]) < 200
    assert float(info["relative_residual"]) <= 1e-5
    # too few steps on an ill-conditioned system: the flag says so
    H = np.array([[1.0 / (i + j + 1) for j in range(12)] for i in range(12)])
    _, bad = cg_normal(lambda v: jnp.asarray(H) @ v, jnp.asarray(b), rtol=1e-12, max_steps=3)
    assert not bool(bad["converged"]) and int(bad["iterations"]) == 3
    # an all-zero right-hand side gives zero, not NaN
    z, zinfo = cg_normal(lambda v: jnp.asarray(N) @ v, jnp.zeros(12), rtol=1e-6, max_steps=5)
    assert np.all(np.asarray(z) == 0) and bool(zinfo["converged"])


@pytest.mark.float64  # the derivative of a solve converged to 1e-12, against its closed form
def test_cg_normal_differentiates_with_a_start_and_preconditioner_from_the_data():
    """gram-cg starts from and preconditions with quantities computed from the data; under
    ``jax.grad`` those carry tangents, which lineax refuses in a solve's options. They do not
    change the solution: d/db of ``v·N⁻¹b`` is ``N⁻¹v`` whatever the start and preconditioner."""
    A = RNG.random((30, 12))
    N = jnp.asarray(A.T @ A)
    v = jnp.asarray(RNG.normal(size=12))
    d = jnp.diag(N)

    def loss(b):
        x, _ = cg_normal(lambda u: N @ u, b, rtol=1e-12, max_steps=200, x0=0.5 * b / d,
                         preconditioner=lambda u: u * jnp.max(jnp.abs(b)) / d)
        return jnp.vdot(v, x)

    b = jnp.asarray(RNG.random(12))
    np.testing.assert_allclose(np.asarray(jax.grad(loss)(b)), np.linalg.solve(N, v), rtol=1e-8)


def test_gram_cg_solves_p2_for_its_own_operator():
    k = kernels.sampled_kernel(SCAN, TIME, GRID, cache=False)
    G = k.operator(GRID)
    rho = RNG.random(GRID.shape)
    b = G(jnp.asarray(rho))
    x, info = gram_cg(G, b, 1e-9, 500)
    assert bool(info["converged"])
    np.testing.assert_allclose(G(x), b, rtol=1e-6, atol=1e-8 * float(jnp.abs(b).max()))


def test_full_cg_matches_dense_least_squares():
    grid = nj.VolumeGrid([-0.1, -0.1, 0.4], [0.1, 0.1, 0.6], (3, 3, 2))
    rho = RNG.random(grid.shape)
    data = np.asarray(nj.forward(SCAN, TIME, grid, rho)) + 1e-3 * RNG.random((256, 160))
    m = nj.Measurement(SCAN, TIME, data)
    x, info = full_cg(m, grid, rtol=1e-10, max_steps=200)
    cols = []
    for v in range(grid.n_voxels):
        e = np.zeros(grid.n_voxels)
        e[v] = 1
        cols.append(np.asarray(nj.forward(SCAN, TIME, grid, e.reshape(grid.shape))).ravel())
    A = np.stack(cols, axis=1)
    ls = np.linalg.lstsq(A.astype(np.float64), data.ravel().astype(np.float64), rcond=None)[0]
    # float32 least squares: normwise error ≲ eps32·cond(A)² (residual ≠ 0; LS perturbation
    # theory), cond(A) ≈ 3 here (measured 1e-7 = eps32)
    err = np.linalg.norm(np.asarray(x).ravel() - ls) / np.linalg.norm(ls)
    assert err <= 8 * np.linalg.cond(A) ** 2 * EPS32
    assert bool(info["converged"])


def test_fitted_kernel_beats_sampled_in_the_operator_sense():
    sampled = kernels.sampled_kernel(SCAN, TIME, GRID, cache=False)
    fitted = kernels.fitted_kernel(SCAN, TIME, GRID, init=sampled, cache=False,
                                   key=jax.random.PRNGKey(3))
    assert fitted.info["relative_residual"] < fitted.info["init_residual"]
    # on fresh probes it generalises: its operator error is below the sampled kernel's
    M = _explicit_gram(SCAN, TIME, GRID, False)
    rng = np.random.default_rng(11)

    def err(k, density):
        out = []
        for _ in range(3):
            p = (rng.random(GRID.shape) < density) * rng.random(GRID.shape)
            exact = (M @ p.ravel()).reshape(GRID.shape)
            approx = np.asarray(k.operator(GRID)(jnp.asarray(p)))
            out.append(np.linalg.norm(approx - exact) / np.linalg.norm(exact))
        return np.mean(out)

    for density in (0.1, 0.5):
        assert err(fitted, density) < err(sampled, density)


@pytest.mark.slow  # 9 s on 2 cores (the plain fitted-kernel test stays)
def test_fitted_kernel_with_per_depth_gain_fits_better():
    plain = kernels.fitted_kernel(SCAN, TIME, GRID, n_probes=6, max_steps=10, cache=False)
    gained = kernels.fitted_kernel(SCAN, TIME, GRID, n_probes=6, max_steps=10, cache=False,
                                   per_depth_gain=True)
    assert gained.gain is not None and gained.gain.shape == (GRID.shape[2],)
    assert gained.info["relative_residual"] <= plain.info["relative_residual"] + 1e-9


def test_spatial_invariance_numbers():
    out = kernels.spatial_invariance(SCAN, TIME, GRID, n_lateral=3, depths=[0.45, 0.55])
    assert out["correlation"].shape == (2, 3, 3)
    # a PSF against itself: 1 to the roundings of its two norms and a dot product (float32)
    np.testing.assert_allclose(out["correlation"][:, 1, 1], 1.0, rtol=4 * EPS32)
    assert np.all(out["correlation"] > 0.5) and np.all(out["correlation"] <= 1 + 4 * EPS32)
    assert 0.5 < out["rank1_energy_all"] <= 1 + 4 * EPS32


@pytest.mark.parametrize("method", ["gram-wiener", "gram-cg"])
def test_reconstruct_gram_methods_report_times_and_find_a_point(method):
    rho = np.zeros(GRID.shape)
    rho[2, 3, 2] = 1.0
    m = nj.Measurement(SCAN, TIME, nj.forward(SCAN, TIME, GRID, rho))
    r = nj.reconstruct(m, GRID, method=method, kernel_options={"cache": False})
    assert {"time_plan_s", "time_apply_s", "time_kernel_s"} <= set(r.info)
    idx = np.unravel_index(int(np.argmax(np.asarray(r.albedo))), GRID.shape)
    assert idx == (2, 3, 2)
    if method == "gram-cg":
        assert r.info["iterations"] >= 1 and "relative_residual" in r.info


def test_reconstruct_full_cg_reports_iterations():
    rho = np.zeros(GRID.shape)
    rho[2, 3, 2] = 1.0
    m = nj.Measurement(SCAN, TIME, nj.forward(SCAN, TIME, GRID, rho))
    r = nj.reconstruct(m, GRID, method="full-cg", max_steps=30, rtol=1e-8)
    assert r.info["iterations"] <= 30 and r.info["time_solve_s"] > 0
    assert np.unravel_index(int(np.argmax(np.asarray(r.albedo))), GRID.shape) == (2, 3, 2)


@pytest.mark.slow  # 8 s: PSF masses at many depths, the measurement behind depth_power's docstring
def test_measured_depth_powers():
    """The PSF mass falls with depth as the depth weights say (wide wall, centred points)."""
    t = nj.TimeAxis(0.0, 0.01, 300)
    grid = nj.VolumeGrid([-0.1, -0.1, 0.2], [0.1, 0.1, 1.0], (5, 5, 16))
    wall = nj.Scan.grid((0, 0), 3.0, (32, 32))
    # voxel centres: a point between two centres snaps to either (float32 and float64 chose
    # differently at 0.55, a 14 % different PSF mass)
    zs = np.array([0.375, 0.575, 0.775])
    for scan in (nj.Scan.confocal(wall), nj.Scan.exhaustive(wall[::4], wall[1::4])):
        for falloff in (False, True):
            mass = [float(jnp.sum(gram.psf(scan, t, grid, (0, 0, z), falloff=falloff,
                                           normalize=False, kernel_shape=(5, 5, 7))))
                    for z in zs]
            slope = -np.polyfit(np.log(zs), np.log(mass), 1)[0]
            q = gram.depth_power(scan, falloff)
            assert abs(slope - q) < 0.75, (scan.kind, falloff, slope, q)


def test_psf_by_fast_backprojection_matches_the_exact_column():
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.6, (16, 16)), grid_shape=(16, 16))
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.5], (8, 8, 7))
    exact = gram.psf(scan, TIME, grid, (0.0, 0.0, 0.4))
    fast = gram.psf(scan, TIME, grid, (0.0, 0.0, 0.4), windows=psf_windows_for(True))
    err = float(jnp.linalg.norm(fast - exact) / jnp.linalg.norm(exact))
    assert err < 1e-2
    other = nj.Scan.exhaustive(scan.sensor_points[:3], scan.sensor_points[3:9])
    bare = nj.Scan.confocal(scan.sensor_points[:40])  # no lattice: no fast backend
    with pytest.raises(ValueError, match="fast_bp"):
        gram.psf(bare, TIME, grid, (0.0, 0.0, 0.4), windows=psf_windows_for(True))
    # "auto": the voxel-driven PSF where the fast one does not apply
    auto = gram.psf(other, TIME, grid, (0.0, 0.0, 0.4), windows=psf_windows_for("auto"))
    np.testing.assert_array_equal(auto, gram.psf(other, TIME, grid, (0.0, 0.0, 0.4)))


@pytest.mark.parametrize("interp, bound", [("linear", 0.04), ("nearest", 0.12)])
def test_histogram_psfs_of_an_exhaustive_scan_match_the_exact_columns(interp, bound):
    """The 5-D PSFs from histograms of path differences (the bin phase averaged) against the
    exact voxel-driven Gram columns: 2–3 % apart (linear) at 8²×8² pairs, the same total."""
    wall = nj.Scan.grid((0.0, 0.0), 0.5, (8, 8))
    scan = nj.Scan.exhaustive(wall, wall)
    time = nj.TimeAxis(0.0, 0.016 * 0.299792458, 300)
    grid = nj.VolumeGrid([-0.15, -0.15, 0.2], [0.15, 0.15, 0.5], (10, 10, 10))
    pts = np.array([[0.0, 0.0, 0.35], [-0.1, -0.1, 0.25], [0.1, 0.0, 0.45]])
    exact = np.asarray(gram.psf_stack(scan, time, grid, pts, interp=interp))
    fast = np.asarray(gram.psf_stack(scan, time, grid, pts, interp=interp,
                                     windows=psf_windows_for("auto")))
    assert fast.shape == exact.shape
    for j in range(len(pts)):
        err = np.linalg.norm(fast[j] - exact[j]) / np.linalg.norm(exact[j])
        assert err < bound, (j, err)
        assert abs(fast[j].sum() / exact[j].sum() - 1) < 5e-3, j
    if interp == "linear":  # no planar wall assumed: a wall rippled by ±2 cm
        bumpy = wall + np.random.default_rng(1).uniform(-0.02, 0.02, wall.shape) * [0, 0, 1]
        other = nj.Scan.exhaustive(bumpy, bumpy)
        e = np.asarray(gram.psf_stack(other, time, grid, pts[:1]))[0]
        f = np.asarray(gram.psf_stack(other, time, grid, pts[:1],
                                      windows=psf_windows_for("auto")))[0]
        assert np.linalg.norm(f - e) / np.linalg.norm(e) < bound
    # a time axis that cuts the paths through a point: the exact PSFs, or with
    # fast_bp=True an error that says so
    short = nj.TimeAxis(0.0, time.bin_width, 150)
    auto = gram.psf_stack(scan, short, grid, pts[:1], interp=interp,
                          windows=psf_windows_for("auto"))
    np.testing.assert_array_equal(auto, gram.psf_stack(scan, short, grid, pts[:1],
                                                       interp=interp))
    with pytest.raises(ValueError, match="cuts the paths"):
        gram.psf_stack(scan, short, grid, pts[:1], interp=interp, windows=psf_windows_for(True))
    # the window's centre is the PSF's peak
    assert np.unravel_index(np.argmax(fast[0]), fast[0].shape) == \
        np.unravel_index(np.argmax(exact[0]), exact[0].shape)
