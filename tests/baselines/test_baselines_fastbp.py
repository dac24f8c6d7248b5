"""The fast confocal backprojection against the exact voxel-driven one."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from baseline_helpers import confocal_scan

import nlosjax as nj
from nlosjax import simulate as sim
from nlosjax.baselines import (
    clear_plan_cache,
    fast_backprojection_applies,
    fast_backprojector,
    fast_confocal_backproject,
)

GRID = nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.7], (16, 16, 32))
TIME = nj.TimeAxis(0.0, 0.01, 130)


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def random_meas():
    rng = np.random.default_rng(0)
    scan = confocal_scan(16)
    return {"uniform": nj.Measurement(scan, TIME, rng.random((256, TIME.n_bins))),
            "gauss": nj.Measurement(scan, TIME, rng.standard_normal((256, TIME.n_bins)))}


@pytest.fixture(scope="module")
def scene_meas():
    scan = confocal_scan(16)
    scene = sim.Scene.from_parts((sim.text_mesh("HI", (0.0, 0.05, 0.35), 0.12), 1.0),
                                 (sim.plane((0.05, -0.12, 0.5), 0.12), 1.0))
    data = sim.render_mesh(scan, TIME, scene, 6000, cosines=True)
    noisy = sim.SpadNoise(photons=2e5, jitter_sigma=0.008).apply(np.asarray(data), TIME, seed=1)
    return nj.Measurement(scan, TIME, noisy)


@pytest.mark.parametrize("interp", ["linear", "nearest"])
def test_uniform_random_data(random_meas, interp):
    m = random_meas["uniform"]
    exact = nj.backproject(m, GRID, falloff=False, interp=interp)
    fast = fast_confocal_backproject(m, GRID, falloff=False, interp=interp)
    assert fast.shape == GRID.shape and fast.dtype == exact.dtype
    assert rel(fast, exact) < (0.01 if interp == "linear" else 0.03)


def test_white_noise_converges_with_oversampling(random_meas):
    """Zero-mean white noise is the worst case (a kink in every bin); it converges."""
    m = random_meas["gauss"]
    exact = nj.backproject(m, GRID, falloff=False, interp="linear")
    errs = [rel(fast_confocal_backproject(m, GRID, oversample=ov), exact) for ov in (1, 2, 4)]
    assert errs[0] < 0.15
    assert errs[2] < 0.02
    assert errs[0] > errs[1] > errs[2]
    assert errs[0] / errs[2] > 4  # about second order in the ladder step


@pytest.mark.parametrize("interp, tol", [("linear", 0.005), ("nearest", 0.04)])
def test_scene(scene_meas, interp, tol):
    exact = nj.backproject(scene_meas, GRID, falloff=False, interp=interp)
    fast = fast_confocal_backproject(scene_meas, GRID, interp=interp)
    assert rel(fast, exact) < tol


@pytest.mark.parametrize("falloff, cosines, tol", [(True, False, 0.01), (False, True, 0.01),
                                                   (True, True, 0.01)])
def test_falloff_and_cosines(scene_meas, falloff, cosines, tol):
    exact = nj.backproject(scene_meas, GRID, falloff=falloff, cosines=cosines)
    fast = fast_confocal_backproject(scene_meas, GRID, falloff=falloff, cosines=cosines)
    assert rel(fast, exact) < tol


LATTICES = {
    "finer x2": nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.7], (32, 32, 24)),
    "coarser x2": nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.7], (8, 8, 24)),
    "offset": nj.VolumeGrid([-0.2, -0.31, 0.2], [0.3, 0.19, 0.7], (16, 16, 24)),
    "unrelated": nj.VolumeGrid([-0.21, -0.3, 0.25], [0.3, 0.2, 0.6], (13, 19, 24)),
}


@pytest.mark.parametrize("name", sorted(LATTICES))
@pytest.mark.parametrize("lateral", ["matmul", "fft"])
def test_voxel_lattices(random_meas, name, lateral):
    grid = LATTICES[name]
    m = random_meas["uniform"]
    if lateral == "fft" and name == "unrelated":
        with pytest.raises(ValueError, match="integer multiples"):
            fast_confocal_backproject(m, grid, lateral=lateral)
        return
    exact = nj.backproject(m, grid, falloff=False)
    assert rel(fast_confocal_backproject(m, grid, lateral=lateral), exact) < 0.01


@pytest.mark.parametrize("lateral", ["matmul", "fft"])
def test_frequency_chunks(random_meas, lateral):
    """The loop over chunks of frequencies (PSF windows' memory bound; a remainder chunk
    included) sums to the one-shot products, and ``t0``'s gradient passes through it."""
    import jax

    from nlosjax.baselines import fastbp

    m = random_meas["gauss"]
    plan = fast_backprojector(m.scan, TIME, GRID, lateral=lateral, cache=False)
    data = jnp.asarray(m.data, jnp.float32)
    F = plan.stats["frequencies"]
    assert fastbp._frequency_chunk(plan, F) == F  # a small plan needs no loop
    whole = np.asarray(fastbp._apply(plan, data, chunk=F))
    chunk = F // 3 - 1  # three full steps and a remainder
    parts = np.asarray(fastbp._apply(plan, data, chunk=chunk))
    assert F % chunk
    np.testing.assert_allclose(parts, whole, atol=2e-5 * np.abs(whole).max())

    def focus(t0, c):
        return jnp.sum(fastbp._apply(plan.with_t0(t0), data, chunk=c) ** 2)

    t0 = jnp.asarray(0.003, jnp.float32)
    g_whole, g_parts = (float(jax.grad(focus)(t0, c)) for c in (F, chunk))
    assert g_whole != 0.0 and abs(g_parts - g_whole) <= 1e-3 * abs(g_whole)


def test_flipped_and_y_major_order(random_meas):
    """Scan points listed with decreasing x and y (still a grid): same backprojection."""
    m = random_meas["uniform"]
    pts = np.asarray(m.scan.sensor_points).reshape(16, 16, 3)[::-1, ::-1].reshape(-1, 3)
    data = np.asarray(m.data).reshape(16, 16, -1)[::-1, ::-1].reshape(256, -1)
    m2 = nj.Measurement(nj.Scan.confocal(pts, grid_shape=(16, 16)), TIME, data)
    exact = nj.backproject(m, GRID, falloff=False)
    for lateral in ("matmul", "fft"):
        assert rel(fast_confocal_backproject(m2, GRID, lateral=lateral), exact) < 0.01


@pytest.mark.float64  # float64 on request next to float32, and the float64 plan's reuse
def test_dtypes_and_plan_reuse(random_meas):
    m32 = random_meas["uniform"]  # built in float32 (module fixture)
    m = nj.Measurement(m32.scan, TIME, np.asarray(m32.data, np.float64))
    exact = nj.backproject(m, GRID, falloff=False)
    f32 = fast_confocal_backproject(m32, GRID)
    f64 = fast_confocal_backproject(m, GRID)
    assert f32.dtype == jnp.float32 and f64.dtype == jnp.float64
    assert rel(f32, exact) < 0.01 and rel(f64, exact) < 0.01
    clear_plan_cache()
    plan = fast_backprojector(m.scan, TIME, GRID, dtype=jnp.float64)
    assert fast_backprojector(m.scan, TIME, GRID, dtype=jnp.float64) is plan
    np.testing.assert_allclose(np.asarray(plan(m.data)), np.asarray(f64), rtol=1e-10,
                               atol=1e-10 * float(np.abs(f64).max()))
    stats = plan.stats
    assert stats["ladder_nodes"] >= TIME.n_bins and stats["lateral"] == "matmul"
    with pytest.raises(ValueError, match="n_pairs, n_bins"):
        plan(m.data[:, :-1])


def test_linear_in_the_data(random_meas):
    a, b = random_meas["uniform"].data, random_meas["gauss"].data
    scan = random_meas["uniform"].scan
    plan = fast_backprojector(scan, TIME, GRID, dtype=jnp.float32)
    pa, pb = np.asarray(plan(a)), np.asarray(plan(b))
    # float32: FFTs over the 450 ladder nodes and 16-term lateral matmuls round each output to
    # ≲ 20 eps32 of its scale, bounded by max|2Pa| + max|3Pb| (measured 6 eps32 of it)
    scale = np.abs(2.0 * pa).max() + np.abs(3.0 * pb).max()
    np.testing.assert_allclose(np.asarray(plan(2.0 * a - 3.0 * b)), 2.0 * pa - 3.0 * pb,
                               rtol=0, atol=64 * float(np.finfo(np.float32).eps) * scale)


def test_predicate(random_meas, point_capture):
    m = random_meas["uniform"]
    assert fast_backprojection_applies(m.scan, GRID)
    assert fast_backprojection_applies(m.scan, LATTICES["unrelated"])
    assert fast_backprojection_applies(m.scan, GRID, cosines=True)
    g = nj.Scan.grid((0.0, 0.0), 0.5, (4, 4))
    assert not fast_backprojection_applies(nj.Scan.exhaustive(g, g, grid_shape=(4, 4, 4, 4)),
                                           GRID)
    # bare points in any order: the lattice is inferred; jittered points are not one
    pts = np.asarray(m.scan.sensor_points)
    assert fast_backprojection_applies(nj.Scan.confocal(pts[::-1]), GRID)
    jittered = pts + np.random.default_rng(0).uniform(-0.003, 0.003, pts.shape) * [1, 1, 0]
    assert not fast_backprojection_applies(nj.Scan.confocal(jittered), GRID)
    pts = np.asarray(m.scan.sensor_points).copy()
    pts[:, 2] = 0.01 * pts[:, 0]
    assert not fast_backprojection_applies(nj.Scan.confocal(pts, grid_shape=(16, 16)), GRID)
    behind = np.asarray(m.scan.sensor_points) + np.array([0.0, 0.0, 0.3])
    assert not fast_backprojection_applies(nj.Scan.confocal(behind, grid_shape=(16, 16)), GRID)
    tilted = nj.Scan.confocal(m.scan.sensor_points, normals=[0.0, 0.3, 1.0],
                              grid_shape=(16, 16))
    assert fast_backprojection_applies(tilted, GRID)
    assert not fast_backprojection_applies(tilted, GRID, cosines=True)


def test_bad_input_raises(random_meas):
    m = random_meas["uniform"]
    g = nj.Scan.grid((0.0, 0.0), 0.5, (4, 4))
    five_d = nj.Scan.exhaustive(g, g, grid_shape=(4, 4, 4, 4))
    with pytest.raises(ValueError, match="confocal"):
        fast_confocal_backproject(nj.Measurement(five_d, TIME, np.zeros((256, 130))), GRID)
    pts = np.asarray(m.scan.sensor_points).copy()
    pts[:, 2] = 0.01 * pts[:, 0]
    with pytest.raises(ValueError, match="not planar"):
        fast_confocal_backproject(
            nj.Measurement(nj.Scan.confocal(pts, grid_shape=(16, 16)), TIME, m.data), GRID)
    pts = np.asarray(m.scan.sensor_points).copy()
    pts[3, 1] += 0.004
    with pytest.raises(ValueError, match="not a complete lattice"):
        fast_confocal_backproject(
            nj.Measurement(nj.Scan.confocal(pts, grid_shape=(16, 16)), TIME, m.data), GRID)
    for kw, msg in ((dict(interp="cubic"), "interp"), (dict(oversample=0), "oversample"),
                    (dict(lateral="dft"), "lateral"), (dict(falloff=1), "falloff")):
        with pytest.raises(ValueError, match=msg):
            fast_confocal_backproject(m, GRID, **kw)
    behind = np.asarray(m.scan.sensor_points) + np.array([0.0, 0.0, 0.3])
    with pytest.raises(ValueError, match="in front"):
        fast_confocal_backproject(
            nj.Measurement(nj.Scan.confocal(behind, grid_shape=(16, 16)), TIME, m.data), GRID)


@pytest.mark.data
def test_stanford_su(shared_data):
    """Real SPAD data (data_s_u.mat, 16 ps bins) into a coarse grid: matches the exact BP."""
    from nlosjax.io.stanford import LCT_REFERENCE, read_stanford_lct

    m = read_stanford_lct(shared_data("stanford_lct/data_s_u.mat"), **LCT_REFERENCE)
    m = m.crop_time(100, 300)
    grid = nj.VolumeGrid([-0.35, -0.35, 0.45], [0.35, 0.35, 0.75], (32, 32, 24))
    exact = nj.backproject(m, grid, falloff=False)
    assert rel(fast_confocal_backproject(m, grid), exact) < 0.01
