"""Autofocus: the time offset of a capture from the focus of its reconstruction
(:func:`nlosjax.tuning.autofocus`), its resampling and its focus measure."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax import tuning
from nlosjax.simulate import SpadNoise, simulate_measurement
from nlosjax.simulate.scenes import point_targets

W = 0.01  # bin width, m of path


@pytest.fixture(scope="module")
def capture():
    """Three point targets seen by a 16² confocal scan, true t0 = 0; the grid's voxels as
    deep as a bin resolves."""
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (16, 16)), grid_shape=(16, 16))
    scene = point_targets([(-0.08, 0.05, 0.3), (0.07, -0.04, 0.36), (0.0, 0.08, 0.42)])
    m = simulate_measurement(scan, nj.TimeAxis(0.0, W, 110), scene, 20000,
                             noise=SpadNoise(photons=1e5), seed=0)
    m = m.with_data(jnp.asarray(m.data, jnp.float32))
    return m, nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.5], (16, 16, 60))


def test_warp_time_delays_without_blurring_and_is_the_identity_at_rest():
    d = jnp.asarray(np.random.default_rng(0).random((3, 9)), jnp.float32)
    tol = {"rtol": 0, "atol": 2e-6}
    np.testing.assert_allclose(tuning.warp_time(d, W, 0.0), d, **tol)
    # the photons travelled 2 bins further than declared: they belong 2 bins later
    moved = np.asarray(tuning.warp_time(d, W, 2 * W))
    np.testing.assert_allclose(moved[:, 2:], np.asarray(d)[:, :-2], **tol)
    np.testing.assert_allclose(moved[:, :2], 0, **tol)
    # a fractional delay keeps the transient's energy where a linear interpolation would
    # halve its high frequencies; half a bin twice is one bin
    pulse = jnp.zeros((1, 32), jnp.float32).at[0, 10].set(1.0)
    half = tuning.warp_time(pulse, W, 0.5 * W)
    assert float(jnp.sum(half ** 2)) > 0.9
    np.testing.assert_allclose(tuning.warp_time(half, W, 0.5 * W)[0, 8:14],
                               np.eye(6)[3], atol=0.05)
    # bins twice as wide: reference bin j reads the data at (j + ½)/2 − ½
    wide = np.asarray(tuning.warp_time(d, W, 0.0, 2.0))
    np.testing.assert_allclose(wide[:, 3], 0.75 * np.asarray(d)[:, 1] + 0.25 *
                               np.asarray(d)[:, 2], rtol=1e-5)


def test_focus_measure_is_scale_invariant_and_counts_a_single_voxel():
    # a constant volume: the binomial along z loses its tails at the two faces
    u = np.r_[11, 15, 16, 16, 16, 16, 15, 11] / 16.0
    assert float(tuning.focus_measure(jnp.ones((4, 4, 8)))) == pytest.approx(
        128 * 16 * np.sum(u ** 4) / (16 * np.sum(u ** 2)) ** 2, rel=1e-5)
    v = jnp.zeros((4, 4, 8)).at[1, 2, 4].set(1.0)
    k = np.array([1, 4, 6, 4, 1]) / 16.0  # the depth binomial spreads the voxel
    assert float(tuning.focus_measure(v)) == pytest.approx(
        128 * np.sum(k ** 4) / np.sum(k ** 2) ** 2, rel=1e-5)
    r = jnp.asarray(np.random.default_rng(1).normal(size=(5, 5, 6)), jnp.float32)
    assert float(tuning.focus_measure(7.0 * r)) == pytest.approx(
        float(tuning.focus_measure(r)), rel=1e-5)
    # the negative lobes do not count
    assert float(tuning.focus_measure(v - 0.5 * v.at[1, 2, 4].set(0).at[2, 2, 4].set(1))) \
        == pytest.approx(float(tuning.focus_measure(v)), rel=1e-6)
    # fewer depth slices than the binomial has taps (jax.scipy.signal.convolve refused them):
    # a constant 3-slice volume, the binomial cut at both faces
    u = np.r_[11, 14, 11] / 16.0
    assert float(tuning.focus_measure(jnp.ones((2, 2, 3)))) == pytest.approx(
        12 * 4 * np.sum(u ** 4) / (4 * np.sum(u ** 2)) ** 2, rel=1e-5)


@pytest.mark.float64
def test_the_focus_gradient_equals_finite_differences(capture):
    m, grid = capture
    m = m.with_data(jnp.asarray(m.data, jnp.float64))
    p = nj.plan(m, grid, "bp", crop_time=False)

    def f(shift):
        return jnp.log(tuning.focus_measure(p.apply(tuning.warp_time(m.data, W, shift),
                                                    m.time.t0, m.scan)))

    s, h = 0.0023, 1e-6  # inside a bin: the focus is smooth there
    g = float(jax.grad(f)(jnp.asarray(s)))
    fd = (float(f(s + h)) - float(f(s - h))) / (2 * h)
    assert g != 0.0
    assert g == pytest.approx(fd, rel=1e-5)


def test_autofocus_recovers_a_known_offset(capture):
    m, grid = capture
    # the user's axis says t0 = −3 cm; the photons' is 0
    off = m.with_data(m.data, nj.TimeAxis(-0.03, W, m.time.n_bins))
    out = tuning.autofocus(off, grid)
    rec = json.loads(out.metadata["autofocus"])
    assert abs(float(out.time.t0)) <= W  # within one bin of the truth
    assert rec["shift_m"] == pytest.approx(float(out.time.t0) + 0.03, abs=1e-6)
    assert rec["evaluations"] <= 40 and rec["method"] == "gram-wiener"
    assert len(rec["curve"]["focus"]) == 21 and rec["lambda"] is not None
    assert out.data is off.data and out.time.n_bins == off.time.n_bins
    assert float(out.time.bin_width) == pytest.approx(W)


def test_autofocus_says_when_the_window_holds_no_peak(capture):
    m, grid = capture
    off = m.with_data(m.data, nj.TimeAxis(-0.12, W, m.time.n_bins))
    with pytest.raises(tuning.AutofocusError, match="edge of the search") as err:
        tuning.autofocus(off, grid, search=0.03, n_grid=7)
    assert len(err.value.curve["focus"]) == 7
    with pytest.raises(ValueError, match="fit: expected"):
        tuning.autofocus(m, grid, fit=("scale",))
    with pytest.raises(ValueError, match="max_evaluations"):
        tuning.autofocus(m, grid, max_evaluations=5)


@pytest.mark.slow
def test_autofocus_with_the_scale_stays_on_the_true_axis(capture):
    # measured: a 3 % error in the declared bin width is not recovered (the gradient alone
    # moves the scale, and the scale trades against t0); on the true axis the fit stays
    m, grid = capture
    off = m.with_data(m.data, nj.TimeAxis(-0.02, W, m.time.n_bins))
    out = tuning.autofocus(off, grid, fit=("t0", "scale"))
    assert abs(float(out.time.t0)) <= W
    assert float(out.time.bin_width) == pytest.approx(W, rel=0.02)
    assert json.loads(out.metadata["autofocus"])["fit"] == ["t0", "scale"]


def _with_wall_return(m, height=1e3):
    """The capture plus a confocal wall return at path 0 (bin 0 of the true axis) decaying
    over three bins: it ends long before the targets (bin 60 on)."""
    d = np.asarray(m.data, np.float64)
    k = np.arange(d.shape[1])
    wall = height * d.max() * np.exp(-k / 1.0)[None, :]
    return m.with_data(jnp.asarray(d + wall, jnp.float32))


@pytest.mark.parametrize("declared", [-0.05, 0.0, 0.03])
def test_a_wall_return_fixes_the_offset_without_a_reconstruction(capture, declared):
    m, grid = capture
    off = _with_wall_return(m)
    off = off.with_data(off.data, nj.TimeAxis(declared, W, m.time.n_bins))
    out = tuning.autofocus(off, grid)
    rec = json.loads(out.metadata["autofocus"])
    # the return peaks in bin 0 of the true axis: its centre is half a bin past the truth
    assert float(out.time.t0) == pytest.approx(-W / 2, abs=1e-6)
    assert rec["anchor"] == "wall return" and rec["evaluations"] == 0
    assert rec["shift_m"] == pytest.approx(-W / 2 - declared, abs=1e-6)
    assert rec["wall_return"]["found"] and out.data is off.data


def test_anchor_wall_needs_a_return_and_says_why(capture):
    m, grid = capture
    with pytest.raises(tuning.AutofocusError, match="no direct wall return"):
        tuning.autofocus(m, grid, anchor="wall")
    with pytest.raises(ValueError, match="anchor: expected"):
        tuning.autofocus(m, grid, anchor="peak")


def test_offset_sensitivity_is_one_minus_the_cosine_of_the_widest_angle():
    # one sensor 0.3 m to the side of a grid centred 0.4 m deep: cos θ = 0.8
    scan = nj.Scan.confocal(np.array([[0.3, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.5], (2, 2, 2))
    assert tuning.offset_sensitivity(scan, grid) == pytest.approx(0.2, rel=1e-6)  # float32 points
