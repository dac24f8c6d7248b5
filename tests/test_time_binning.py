"""Time bins finer than the grid can use are summed, by reconstruct and inside the plan's apply."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.grids import bin_data, binned_axis, choose_time_binning

# voxels of 5 cm (a voxel step: 10 cm of path) over bins of 1 cm: 10 bins per step
GRID = nj.VolumeGrid([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (8, 8, 6))
TIME = nj.TimeAxis(0.0, 0.01, 160)
SCAN = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (8, 8)))


def _measurement(seed=0):
    rho = np.zeros(GRID.shape, np.float32)
    rho[3, 4, 2] = 1.0
    rho[5, 2, 4] = 0.5
    data = np.asarray(nj.forward(SCAN, TIME, GRID, rho, falloff=True))
    noise = np.random.default_rng(seed).uniform(0, 0.05 * data.max(), data.shape)
    return nj.Measurement(SCAN, TIME, (data + noise).astype(np.float32))


def test_the_rule_bins_to_one_voxel_step_of_path():
    assert choose_time_binning(TIME, GRID) == (1, "the bins as measured")
    f, why = choose_time_binning(TIME, GRID, "grid")
    assert f == 10 and "10 bins summed" in why
    # bins already as coarse as a voxel step: kept
    coarse = nj.TimeAxis(0.0, 0.1, 16)
    assert choose_time_binning(coarse, GRID, "grid")[0] == 1
    # the smallest voxel edge sets it: a finer lateral axis halves the factor
    fine = nj.VolumeGrid([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (16, 8, 6))
    assert choose_time_binning(TIME, fine, "grid")[0] == 5
    assert choose_time_binning(TIME, GRID, 3) == (3, "3 bins summed (asked for)")
    for bad in ("yes", 0, -2, 1.5, True):
        with pytest.raises(ValueError, match="time_binning"):
            choose_time_binning(TIME, GRID, bad)


def test_bin_data_keeps_every_photon_and_its_axis():
    d = np.arange(2 * 7, dtype=np.float32).reshape(2, 7)
    b = bin_data(d, 3)
    np.testing.assert_array_equal(b, [[3, 12, 6], [24, 33, 13]])
    np.testing.assert_array_equal(np.asarray(bin_data(jnp.asarray(d), 3)), b)
    t = binned_axis(nj.TimeAxis(0.5, 0.01, 7), 3)
    assert t.n_bins == 3 and float(t.bin_width) == pytest.approx(0.03)
    assert float(t.t0) == 0.5
    assert binned_axis(TIME, 1) is TIME and bin_data(d, 1) is d


def test_reconstruct_bins_and_says_so():
    m = _measurement()
    r = nj.reconstruct(m, GRID, "bp", time_binning="grid")
    tb = r.info["time_binning"]
    assert tb["factor"] == 10 and tb["bin_width_m"] == pytest.approx(0.1)
    # the same as binning the cropped capture by hand and not binning again
    start, stop = r.info["time_bins"]
    cropped = m.crop_time(start, stop)
    by_hand = cropped.with_data(bin_data(np.asarray(cropped.data), 10),
                                binned_axis(cropped.time, 10))
    ref = nj.reconstruct(by_hand, GRID, "bp", crop_time=False, time_binning=1)
    assert ref.info["time_binning"]["factor"] == 1
    np.testing.assert_allclose(r.albedo, ref.albedo, rtol=1e-6)
    # every photon is read: bp of binned data is the sum over the bins a voxel step spans,
    # not one sample of them
    plain = nj.reconstruct(m, GRID, "bp")
    assert plain.info["time_binning"]["factor"] == 1
    assert float(jnp.sum(r.albedo)) > 5 * float(jnp.sum(plain.albedo))


@pytest.mark.parametrize("method", ["bp", "gram-wiener"])
def test_the_plan_bins_inside_its_apply(method):
    m = _measurement()
    p = nj.plan(m, GRID, method, backprojection="voxel", time_binning="grid")
    assert p.info["time_binning"]["factor"] == 10
    ref = nj.reconstruct(m, GRID, method, time_binning=10, backprojection="voxel").albedo
    out = p(m)
    np.testing.assert_allclose(out, ref, rtol=2e-4, atol=2e-5 * float(jnp.max(jnp.abs(ref))))
    # pure: jit, and grad with respect to the raw (unbinned) data
    other = _measurement(1)
    np.testing.assert_allclose(jax.jit(p.apply)(other.data, other.time.t0, other.scan),
                               p(other), rtol=1e-5, atol=1e-6)
    g = jax.grad(lambda d: jnp.sum(p.apply(d, m.time.t0, m.scan) ** 2))(m.data)
    assert g.shape == m.data.shape and bool(jnp.any(g != 0))


def test_cropping_keeps_the_groups_of_summed_bins():
    # a long axis whose extra bins no voxel reaches: the crop widens to whole groups, so the
    # cropped and uncropped captures sum the same bins
    long_t = nj.TimeAxis(0.0, 0.01, 400)
    rho = np.zeros(GRID.shape, np.float32)
    rho[3, 4, 2] = 1.0
    m = nj.Measurement(SCAN, long_t, nj.forward(SCAN, long_t, GRID, rho, falloff=True))
    a = nj.reconstruct(m, GRID, "bp", time_binning=7)
    b = nj.reconstruct(m, GRID, "bp", time_binning=7, crop_time=False)
    start, stop = a.info["time_bins"]
    assert start % 7 == 0 and (stop % 7 == 0 or stop == 400) and stop - start < 400
    np.testing.assert_allclose(a.albedo, b.albedo, rtol=1e-5,
                               atol=1e-6 * float(jnp.max(jnp.abs(b.albedo))))
