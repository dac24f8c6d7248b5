"""Proposition 1 derived: the infinite-wall kernel (nlosjax.analytic) against closed forms,
brute-force quadrature and the exact Gram columns / sampled kernel of large walls."""

import numpy as np
import pytest

import nlosjax as nj
from nlosjax.analytic import (
    _kernel_values,
    analytic_kernel,
    continuum_kernel,
    direction_projection,
    wall_sample_area,
    wall_weight_fraction,
)
from nlosjax.gram import psf
from nlosjax.kernels import sampled_kernel


def _corr(a, b):
    a, b = np.ravel(a), np.ravel(b)
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


@pytest.mark.parametrize("n", [1, 5])
@pytest.mark.parametrize("cos_alpha", [1.0, 0.6, 0.1, 0.0, -0.4])
def test_direction_projection_against_brute_force(n, cos_alpha):
    sa = np.sqrt(1 - cos_alpha ** 2)
    phi = (np.arange(20000) + 0.5) / 20000 * 2 * np.pi
    for a in (-0.9, -0.3, 0.0, 0.25, 0.7, 0.99):
        uz = a * cos_alpha + np.sqrt(1 - a * a) * sa * np.cos(phi)
        brute = np.mean(np.clip(uz, 0, None) ** n) * 2 * np.pi
        assert direction_projection(a, cos_alpha, n) == pytest.approx(brute, rel=1e-6, abs=1e-9)
    # Archimedes: ∫ P(a) da = ∫ cosⁿθ dΩ over the hemisphere = 2π/(n+1), for every axis
    x, w = np.polynomial.legendre.leggauss(300)
    assert np.sum(w * direction_projection(x, cos_alpha, n)) == pytest.approx(
        2 * np.pi / (n + 1), rel=1e-5)


@pytest.mark.parametrize("kind,falloff", [("confocal", True), ("confocal", False),
                                          ("exhaustive", True)])
def test_discrete_kernel_tends_to_the_closed_form(kind, falloff):
    d = np.array([[0.05, 0.0, 0.01], [0.08, 0.03, 0.02], [0.03, 0.04, 0.05]])
    for width in (0.002, 0.0005):
        disc = _kernel_values(kind, falloff, d, width, 1e-4, order=3)
        cont = continuum_kernel(kind, falloff, d, bin_width=width, sample_area=1e-4)
        assert np.allclose(disc, cont, rtol=0.02 if width > 0.001 else 0.003)


def test_closed_forms_are_scale_free_and_vanish_on_the_depth_axis():
    d = np.array([[0.02, 0.01, 0.03], [0.05, -0.02, 0.01]])
    for kind, falloff in (("confocal", True), ("confocal", False), ("exhaustive", True)):
        f = continuum_kernel(kind, falloff, d, bin_width=1e-3, sample_area=1e-4)
        f2 = continuum_kernel(kind, falloff, 3.0 * d, bin_width=1e-3, sample_area=1e-4)
        assert np.allclose(f2, f / 3.0, rtol=1e-9)  # homogeneous of degree −1: no length scale
        axis = continuum_kernel(kind, falloff, [[0, 0, 0.02]], bin_width=1e-3, sample_area=1e-4)
        assert axis[0] == pytest.approx(0.0, abs=1e-12 * f.max())
    # the confocal closed forms, literally
    d1 = np.array([0.03, 0.04, 0.12])  # ρ = 0.05, |d| = 0.13
    assert continuum_kernel("confocal", True, d1, bin_width=2e-3, sample_area=1e-4) == \
        pytest.approx(8 / 15 * 20 * 0.05 ** 5 / 0.13 ** 6)
    assert continuum_kernel("confocal", False, d1, bin_width=2e-3, sample_area=1e-4) == \
        pytest.approx(20 * 0.05 / 0.13 ** 2)


def _large_confocal(m=96, width=4.0, bin_width=0.01):
    n = 12
    grid = nj.VolumeGrid([-0.06, -0.06, 0.6], [0.06, 0.06, 0.72], (n, n, n))
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), width, (m, m)), grid_shape=(m, m))
    far = 2 * np.hypot(width, 0.8) + 0.2
    return scan, nj.TimeAxis(0.0, bin_width, int(far / bin_width)), grid


@pytest.mark.parametrize("interp", ["linear", "nearest"])
def test_confocal_falloff_kernel_equals_the_exact_gram_column_of_a_large_wall(interp):
    scan, t, grid = _large_confocal()
    ks = (15, 15, 11)
    P = np.asarray(psf(scan, t, grid, [0.0005, 0.0005, 0.655], falloff=True, interp=interp,
                       kernel_shape=ks))
    K = analytic_kernel(scan, t, grid, falloff=True, interp=interp, kernel_shape=ks)
    A = np.asarray(K.values)
    c = tuple(k // 2 for k in ks)
    assert K.power == 6 and K.method == "analytic"
    assert A[c] == pytest.approx(P[c], rel=0.02)          # absolute scale: no fitting
    assert A.sum() == pytest.approx(P.sum(), rel=0.03)
    assert _corr(A, P) > 0.98
    # the weight cos⁵θ is nearly all inside a 4 m wall seen from 0.66 m
    assert K.info["wall_weight_fraction"] > 0.99


def test_confocal_alternative_gram_needs_z_squared_and_the_wall_share_explains_the_rest():
    scan, t, grid = _large_confocal()
    ks = (15, 15, 11)
    K = analytic_kernel(scan, t, grid, falloff=False, kernel_shape=ks)
    Kf = analytic_kernel(scan, t, grid, falloff=False, kernel_shape=ks, finite_wall=True)
    assert K.power == 2
    share = K.info["wall_weight_fraction"]
    assert 0.8 < share < 0.95  # cos θ weight: grazing directions matter
    sums = []
    for z in (0.605, 0.715):
        P = np.asarray(psf(scan, t, grid, [0.0005, 0.0005, z], falloff=False, kernel_shape=ks,
                           normalize=False))
        sums.append(P.sum())
        Pn = P * z ** 2
        assert _corr(np.asarray(K.values), Pn) > 0.98
        # infinite-wall kernel is too large by about 1/share; the corrected one matches
        assert np.sum(K.values) / Pn.sum() > 1.03
        assert np.sum(Kf.values) == pytest.approx(Pn.sum(), rel=0.04)
    # not depth-invariant without the weight (the paper says none is needed): z⁻² between
    ratio = sums[0] / sums[1]
    assert ratio == pytest.approx((0.715 / 0.605) ** 2, rel=0.05)
    assert abs(ratio - 1.0) > 0.2


def test_five_d_kernel_matches_the_exact_gram_column_up_to_the_wall_share():
    m, width = 16, 3.0
    wall = nj.Scan.grid((0, 0), width, (m, m))
    scan = nj.Scan.exhaustive(wall, wall)
    grid = nj.VolumeGrid([-0.04, -0.04, 0.3], [0.04, 0.04, 0.38], (8, 8, 8))
    t = nj.TimeAxis(0.0, 0.01, int((2 * np.hypot(2.25, 0.4) + 0.5) / 0.01))
    ks = (9, 9, 9)
    P = np.asarray(psf(scan, t, grid, [0.0005, 0.0005, 0.345], falloff=True, kernel_shape=ks))
    K = analytic_kernel(scan, t, grid, falloff=True, kernel_shape=ks)
    Kf = analytic_kernel(scan, t, grid, falloff=True, kernel_shape=ks, finite_wall=True)
    assert K.power == 4
    assert _corr(K.values, P) > 0.99
    share = K.info["wall_weight_fraction"]
    assert np.sum(K.values) / P.sum() == pytest.approx(1 / share, rel=0.03)
    assert np.sum(Kf.values) == pytest.approx(P.sum(), rel=0.03)


def test_against_the_sampled_kernel_on_a_large_wall():
    scan, t, grid = _large_confocal(m=48)
    ks = (9, 9, 7)
    S = sampled_kernel(scan, t, grid, falloff=True, kernel_shape=ks, cache=False)
    A = analytic_kernel(scan, t, grid, falloff=True, kernel_shape=ks)
    assert S.info["energy_fraction"] > 0.99
    assert _corr(S.values, A.values) > 0.98
    # float(): np.sum of a JAX array is a JAX array, which pytest.approx (9.2) refuses
    assert float(np.sum(A.values)) == pytest.approx(float(np.sum(S.values)), rel=0.05)


def test_analytic_kernel_through_reconstruct_finds_a_point():
    scan, t, grid = _large_confocal(m=32, width=2.0, bin_width=0.01)
    rho = np.zeros(grid.shape)
    rho[6, 5, 6] = 1.0
    meas = nj.Measurement(scan, t, nj.forward(scan, t, grid, rho, falloff=True))
    r = nj.reconstruct(meas, grid, method="gram-cg", kernel="analytic", max_steps=20)
    assert r.info["options"]["kernel"] == "analytic"
    assert np.unravel_index(np.argmax(np.asarray(r.albedo)), grid.shape) == (6, 5, 6)


def test_bad_inputs_name_the_field():
    wall = nj.Scan.grid((0, 0), 1.0, (8, 8))
    t = nj.TimeAxis(0.0, 0.01, 300)
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.5], (4, 4, 4))
    with pytest.raises(ValueError, match="falloff=False with a 5-D scan"):
        analytic_kernel(nj.Scan.exhaustive(wall, wall), t, grid, falloff=False)
    with pytest.raises(ValueError, match="scan.kind"):
        analytic_kernel(nj.Scan.pairs(wall, wall), t, grid, falloff=True)
    with pytest.raises(ValueError, match="scan.sensor_points.*z = 0"):
        analytic_kernel(nj.Scan.confocal(wall + [0, 0, 0.1]), t, grid)
    jittered = wall.copy()
    jittered[3, 0] += 0.01
    with pytest.raises(ValueError, match="scan.sensor_points.*not a complete lattice.*sample_area"):
        analytic_kernel(nj.Scan.confocal(jittered), t, grid)
    uneven = wall.copy()
    uneven[:, 0] = np.sign(uneven[:, 0]) * uneven[:, 0] ** 2
    with pytest.raises(ValueError, match="scan.sensor_points: x coordinates are not evenly"):
        analytic_kernel(nj.Scan.confocal(uneven), t, grid)
    with pytest.raises(ValueError, match="complete"):
        wall_sample_area(wall[:-1])
    assert wall_sample_area(wall) == pytest.approx((1.0 / 8) ** 2)
    # an explicit density is taken as given
    k = analytic_kernel(nj.Scan.confocal(jittered), t, grid, sample_area=0.0156)
    assert k.info["sample_area_m2"] == 0.0156
    with pytest.raises(ValueError, match="interp"):
        analytic_kernel(nj.Scan.confocal(wall), t, grid, interp="cubic")
    with pytest.raises(ValueError, match="d: the continuum kernel is singular"):
        continuum_kernel("confocal", True, [0, 0, 0], bin_width=0.01, sample_area=1e-4)
    assert 0 < wall_weight_fraction(wall, [0, 0, 0.4], 1) < 1
