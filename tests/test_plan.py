"""nj.plan: decided once from the capture, applied as a pure function (jit, grad, vmap)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.planning import PURE_METHODS, plan

RNG = np.random.default_rng(7)
GRID = nj.VolumeGrid([-0.2, -0.2, 0.25], [0.2, 0.2, 0.5], (8, 8, 6))
TIME = nj.TimeAxis(0.0, 0.01, 140)
NO_CACHE = {"kernel_options": {"cache": False}}
# the jit/grad/vmap tests need a fixed Gram kernel, not an accurate one: the analytic kernel
# costs a second less than a calibration per test
ANALYTIC = {"kernel": "analytic"}


def _points(n=10, shuffle=False, mirror=False, jitter=0.0):
    g = np.asarray(nj.Scan.grid((0, 0), 0.6, (n, n)), np.float64)
    if mirror:
        g[:, 0] = -g[:, 0]
    if shuffle:
        g = g[RNG.permutation(len(g))]
    if jitter:
        g[:, :2] += RNG.uniform(-jitter, jitter, size=(len(g), 2))
    return g


def _capture(points, dtype=np.float32, time=TIME, noise=1e-3):
    scan = nj.Scan.confocal(points)
    rho = np.zeros(GRID.shape)
    rho[3, 4, 2] = 1.0
    rho[5, 2, 4] = 0.6
    data = np.asarray(nj.forward(scan, time, GRID, rho, falloff=True), np.float64)
    # a background floor (f-k's √ is then smooth at every sample) and its noise
    data = data + noise * data.max() * (1.0 + RNG.random(data.shape))
    return nj.Measurement(scan, time, data.astype(dtype))


def _opts(method):
    if method == "gram-cg":
        # a fixed iteration count: stopped at its default rtol 1e-2 (a few steps), two float32
        # fusion orders may stop one step apart, 0.3 % of the peak apart here
        return {**ANALYTIC, "rtol": 1e-7, "max_steps": 30}
    return ANALYTIC if method.startswith("gram") else {}


@pytest.fixture(scope="module")
def capture():
    return _capture(_points())


# gram-fista's apply is gram-admm's with another solver (both: test_iterative_priors_plan_...)
@pytest.mark.parametrize("method", [m if m != "gram-fista" else
                                    pytest.param(m, marks=pytest.mark.slow) for m in PURE_METHODS])
def test_jit_and_vmap_equal_the_eager_apply_and_reconstruct(capture, method):
    m = capture
    p = plan(m, GRID, method, **_opts(method))
    assert p.pure and p.method == method
    eager = p(m)
    jitted = jax.jit(lambda mm: p(mm))(m)
    iterative = method in ("gram-cg", "gram-fista", "gram-admm")
    tol = 1e-3 if iterative else 1e-6
    np.testing.assert_allclose(jitted, eager, rtol=max(tol, 1e-5),
                               atol=tol * float(jnp.abs(eager).max()))
    # reconstruct (today's path) gives the same volume where it takes the same backprojection
    kw = {"fast_bp": p.info["backprojection"] == "fast-confocal"} if method.startswith("gram") \
        else {}
    if method in ("bp", "fbp") and p.info["backprojection"] == "fast-confocal":
        ref = p(m)  # compared below with backprojection=voxel, reconstruct's too
        pv = plan(m, GRID, method, backprojection="voxel")
        assert np.array_equal(nj.reconstruct(m, GRID, method).albedo, ref)  # plan + apply
        ref_v = nj.reconstruct(m, GRID, method, backprojection="voxel").albedo
        np.testing.assert_allclose(pv(m), ref_v, rtol=1e-5, atol=1e-5 * float(jnp.abs(ref_v).max()))
        # the fast path is within its stated ~1 % (2 % here, a coarse 8x8x6 grid)
        assert float(jnp.abs(ref - ref_v).max()) <= 0.03 * float(jnp.abs(ref_v).max())
    else:
        ref = nj.reconstruct(m, GRID, method, **kw, **_opts(method)).albedo
        # LSMR to rtol 1e-4 in float32: another fusion order moves the iterates by ~1e-4
        tol = 1e-3 if iterative else 1e-4
        np.testing.assert_allclose(eager, ref, rtol=tol, atol=tol * float(jnp.abs(ref).max()))
    # vmap over a batch of transients: each item equals its own apply
    batch = jnp.stack([m.data, 0.5 * m.data[::-1] + m.data])
    out = jax.vmap(lambda d: p.apply(d, m.time.t0, m.scan))(batch)
    for i in range(2):
        one = p.apply(batch[i], m.time.t0, m.scan)
        tol = 1e-3 if iterative else 1e-5
        np.testing.assert_allclose(out[i], one, rtol=max(tol, 1e-4),
                                   atol=tol * float(jnp.abs(one).max()))


def test_another_capture_of_the_same_shapes_does_not_recompile(capture):
    m = capture
    p = plan(m, GRID, "gram-wiener", **ANALYTIC)
    p(m)
    size = p._fn._cache_size()
    other = nj.Measurement(nj.Scan.confocal(_points(), grid_shape=(10, 10)),
                           nj.TimeAxis(0.003, 0.01, 140), m.data[::-1] * 2.0, {"file": "b"})
    p(other)
    jax.jit(lambda mm: p(mm))(other)
    assert p._fn._cache_size() == size


def test_a_jitted_closure_over_a_plan_keeps_its_arrays_from_constant_folding(capture):
    # under a caller's jit the plan's arrays are constants; XLA folded the kernel spectrum's
    # reductions at compile time (50 s for a 64² gram-wiener plan) until they were fenced off
    m = capture
    p = plan(m, GRID, "gram-wiener", **ANALYTIC)
    f = jax.jit(lambda d: p.apply(d, m.time.t0, m.scan))
    assert "optimization_barrier" in f.lower(m.data).as_text()
    np.testing.assert_allclose(f(m.data), p(m), rtol=1e-5,
                               atol=1e-6 * float(jnp.abs(p(m)).max()))


def test_default_method_and_info_say_why():
    # coarse bins: the derived grid (voxels of half a bin) stays small
    capture = _capture(_points(), time=nj.TimeAxis(0.0, 0.08, 20))
    p = plan(capture, **NO_CACHE)
    assert p.grid.shape[0] <= 16 and p.info["kernel"] == "sampled"
    assert p.method == "gram-wiener" and "method=None" in p.info["method_reason"]
    assert p.info["grid_derived"] and p.info["lattice"] == {"shape": (10, 10)}
    assert p.info["backprojection"] == "fast-confocal"
    assert "lattice" in p.info["backprojection_reason"]
    assert 0.0 <= p.info["kernel_error"] < 1.0 and p.info["lambda_rule"].startswith("gcv")
    assert p.info["kernel_psfs"] == "fast-confocal" and "~1 %" in p.info["kernel_psfs_reason"]
    r = nj.reconstruct(capture, p.grid, **NO_CACHE)
    assert r.info["method"] == "gram-wiener" and "method=None" in r.info["method_reason"]
    np.testing.assert_allclose(p(capture), r.albedo, rtol=1e-4,
                               atol=1e-4 * float(jnp.abs(r.albedo).max()))


def test_an_exhaustive_scan_plans_histogram_psfs_and_says_so():
    wall = nj.Scan.grid((0.0, 0.0), 0.6, (8, 8))
    scan = nj.Scan.exhaustive(wall, wall)
    rho = np.zeros(GRID.shape)
    rho[3, 4, 2] = 1.0
    m = nj.Measurement(scan, TIME, nj.forward(scan, TIME, GRID, rho))
    one = {"cache": False, "n_samples": 1}
    p = plan(m, GRID, "gram-wiener", kernel_options=one)
    assert p.info["kernel_psfs"] == "histogram" and "4096 pairs" in p.info["kernel_psfs_reason"]
    exact = plan(m, GRID, "gram-wiener", kernel_options={**one, "fast_bp": False})
    assert exact.info["kernel_psfs"] == "voxel"
    a, b = np.asarray(p(m)), np.asarray(exact(m))
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.99


def test_lattice_inferred_from_shuffled_and_mirrored_points():
    m = _capture(_points(shuffle=True, mirror=True), noise=0.0)
    ref = _capture(_points(), noise=0.0)
    for method in ("bp", "lct"):
        p = plan(m, GRID, method)
        assert p.info["lattice"] == {"shape": (10, 10)}
        np.testing.assert_allclose(p(m), plan(ref, GRID, method)(ref), rtol=1e-4,
                                   atol=1e-4 * float(jnp.abs(p(m)).max()))


def test_irregular_points_plan_the_general_path_and_lattice_methods_refuse():
    m = _capture(_points(jitter=0.01))
    p = plan(m, GRID, "bp")
    assert p.info["lattice"] is None and p.info["backprojection"] == "voxel"
    assert "no regular lattice" in p.info["backprojection_reason"]
    ref = nj.backproject(m, GRID, falloff=False)  # float32: the crop rounds t0 differently
    np.testing.assert_allclose(p(m), ref, rtol=1e-5, atol=2e-5 * float(jnp.abs(ref).max()))
    for method in ("lct", "fk"):
        with pytest.raises(ValueError, match="scan"):
            plan(m, GRID, method)
    # phasor fields take any scan: the filtered transients backprojected, and it says why
    ph = plan(m, GRID, "phasor")
    assert ph.info["phasor"]["propagation"] == "backprojection"
    assert "no planar lattice" in ph.info["backprojection_reason"]
    with pytest.raises(ValueError, match="sensor_points"):
        plan(m, GRID, "phasor", propagation="rsd")
    with pytest.raises(ValueError, match="no regular lattice"):
        plan(m, GRID, "bp", backprojection="fast-confocal")


def _loss_weights(shape):
    return jnp.asarray(RNG.normal(size=shape))


@pytest.mark.float64  # central differences of re-planned reconstructions
@pytest.mark.parametrize("method,bp_kind", [("bp", "voxel"), ("fbp", "voxel"),
                                            ("gram-wiener", "voxel"),
                                            # lineax's implicit solve: its jit/vmap test runs
                                            pytest.param("gram-cg", "voxel",
                                                         marks=pytest.mark.slow),
                                            # FISTA: the same implicit derivative as ADMM
                                            pytest.param("gram-fista", "voxel",
                                                         marks=pytest.mark.slow),
                                            ("gram-admm", "voxel"),
                                            ("fk", "auto")])
def test_gradients_equal_finite_differences_of_a_replanned_reconstruct(method, bp_kind):
    # t0 = 2 mm, not 0: f-k puts the wall at sample round((t0 + w/2)/w), a tie at t0 = 0
    m = _capture(_points(8), dtype=np.float64, time=nj.TimeAxis(0.002, 0.01, TIME.n_bins))
    opts = {}
    if method.startswith("gram"):
        # the kernel is part of the plan's structure: the re-planned runs reuse it (a sampled
        # kernel re-calibrated at t0 ± h moves with the bins' phase, a change of structure)
        from nlosjax.analytic import analytic_kernel

        kern = analytic_kernel(m.scan, m.time, GRID)
        # gram-cg solved to 1e-12: its implicit gradient is that of the exact solution
        opts = {"snr": 1e3, "kernel": kern} if method == "gram-wiener" else \
            {"kernel": kern, "rtol": 1e-12, "max_steps": 2000}
        if method in ("gram-fista", "gram-admm"):
            # a fixed λ and active priors (non-negativity, L1), solved far past the default
            # rtol: the implicit gradient is that of the exact solution
            opts.update(snr=1e3, l1=1e-2, max_steps=4000)
    if method == "fk":
        opts["dtype"] = jnp.float64  # f-k computes in float32 unless asked
    else:
        opts["backprojection"] = bp_kind
    p = plan(m, GRID, method, **opts)
    W = _loss_weights(GRID.shape)

    def loss(data, t0, scan):
        return jnp.sum(W * p.apply(data, t0, scan))

    g_d, g_t0 = jax.grad(loss, argnums=(0, 1))(m.data, m.time.t0, m.scan)
    assert float(jnp.abs(g_d).max()) > 0 and float(jnp.abs(g_t0)) > 0

    def replanned(meas):
        return float(jnp.sum(W * plan(meas, GRID, method, **opts)(meas)))

    # data: along a random direction. bp, fbp and a fixed-λ Wiener are linear in it (central
    # differences exact to rounding); f-k is |F(√i)|², curved: at this step its central
    # difference is within 3e-4 of the limit (1e-3 → 7 %, 1e-7 → rounding noise, measured)
    v = jnp.asarray(RNG.normal(size=m.data.shape))
    eps = 1e-5 * float(jnp.abs(m.data).max())
    fd = (replanned(m.with_data(m.data + eps * v)) - replanned(m.with_data(m.data - eps * v)))
    prior = method in ("gram-fista", "gram-admm")  # piecewise smooth: its active set is fixed
    np.testing.assert_allclose(float(jnp.vdot(g_d, v)), fd / (2 * eps),
                               rtol=2e-3 if method == "fk" else 1e-5 if prior else 1e-6)
    # t0: a shift far under one bin keeps the planned structure
    h = 1e-6

    def shifted(dt0):
        return nj.Measurement(m.scan, nj.TimeAxis(float(m.time.t0) + dt0, 0.01, TIME.n_bins),
                              m.data)

    fd = (replanned(shifted(h)) - replanned(shifted(-h))) / (2 * h)
    np.testing.assert_allclose(float(g_t0), fd, rtol=1e-4)
    if method == "bp":  # the exact per-point derivative (the other methods compose it)
        g_s = jax.grad(loss, argnums=2)(m.data, m.time.t0, m.scan)
        dx = float(jnp.sum(g_s.sensor_points[:, 0]))  # a translation of the lattice in x

        def moved(d):
            pts = np.asarray(m.scan.sensor_points) + np.array([d, 0.0, 0.0])
            return replanned(nj.Measurement(nj.Scan.confocal(pts), m.time, m.data))

        fd = (moved(h) - moved(-h)) / (2 * h)
        np.testing.assert_allclose(dx, fd, rtol=1e-4)


@pytest.mark.float64
def test_fast_path_t0_gradient_and_scan_point_guard():
    m = _capture(_points(8), dtype=np.float64)
    p = plan(m, GRID, "bp")
    assert p.info["backprojection"] == "fast-confocal"
    W = _loss_weights(GRID.shape)

    def loss(data, t0, scan):
        return jnp.sum(W * p.apply(data, t0, scan))

    g_t0 = jax.grad(loss, argnums=1)(m.data, m.time.t0, m.scan)
    h = 1e-6
    fd = (loss(m.data, m.time.t0 + h, m.scan) - loss(m.data, m.time.t0 - h, m.scan)) / (2 * h)
    assert float(jnp.abs(g_t0)) > 0
    np.testing.assert_allclose(float(g_t0), float(fd), rtol=1e-4)
    with pytest.raises(ValueError, match="backprojection='voxel'"):
        jax.grad(loss, argnums=2)(m.data, m.time.t0, m.scan)


def test_plan_refuses_a_capture_of_other_shapes(capture):
    p = plan(capture, GRID, "bp")
    short = nj.Measurement(capture.scan, nj.TimeAxis(0.0, 0.01, 100), capture.data[:, :100])
    with pytest.raises(ValueError, match="n_bins"):
        p(short)
    with pytest.raises(ValueError, match="backprojection: expected"):
        plan(capture, GRID, "bp", backprojection="fastest")
    with pytest.raises(ValueError, match="options"):
        plan(capture, GRID, "bp", snr=3)


def test_methods_without_a_pure_apply_are_planned_eagerly(capture):
    p = plan(capture, GRID, "full-fista", max_steps=3, l1=1e-3)
    assert not p.pure and p.info["pure"] is False
    assert p(capture).shape == GRID.shape
    with pytest.raises(ValueError, match="eagerly"):
        p.apply(capture.data, capture.time.t0, capture.scan)


def test_a_plan_that_would_not_fit_is_refused_before_anything_is_built(capture):
    from nlosjax.memory import MemoryPlanError

    with pytest.raises(MemoryPlanError, match="smaller grid|chunk|shard"):
        plan(capture, GRID, "gram-wiener", memory_limit="100kB", **NO_CACHE)
    p = plan(capture, GRID, "bp")
    assert p.info["memory"]["estimate_bytes"] <= p.info["memory"]["limit_bytes"]


def test_the_methods_fast_bp_switch_is_the_plans_backprojection(capture):
    p = plan(capture, GRID, "gram-wiener", fast_bp=False, **ANALYTIC)
    assert p.info["backprojection"] == "voxel"
    with pytest.raises(ValueError, match="contradicts"):
        plan(capture, GRID, "gram-wiener", fast_bp=False, backprojection="fast-confocal",
             **ANALYTIC)


def test_lambda_chosen_once_equals_gcv_inside_the_apply_on_the_planning_capture(capture):
    p_apply = plan(capture, GRID, "gram-wiener", **ANALYTIC)
    p_fixed = plan(capture, GRID, "gram-wiener", lambda_rule="plan", **ANALYTIC)
    assert p_fixed.info["lambda_rule"].startswith("gcv on the planning capture")
    assert p_fixed.info["lambda"] > 0
    np.testing.assert_allclose(p_fixed(capture), p_apply(capture), rtol=1e-5,
                               atol=1e-6 * float(jnp.abs(p_apply(capture)).max()))
    with pytest.raises(ValueError, match="lambda_rule"):
        plan(capture, GRID, "gram-wiener", lambda_rule="sometimes", **ANALYTIC)


def test_nj_plan_stays_the_function_after_its_module_is_imported():
    import importlib

    importlib.import_module("nlosjax.planning")
    assert callable(nj.plan) and nj.plan is plan


def test_iterative_priors_plan_jit_and_differentiate(capture):
    m = capture
    opts = dict(max_steps=40, l1=1e-3, fast_bp=False, **ANALYTIC)  # the eager run's path
    p = plan(m, GRID, "gram-fista", **opts)
    assert p.pure and p.info["differentiable"] is True and "FISTA" in p.info["solver"]
    r = nj.reconstruct(m, GRID, "gram-fista", **opts)
    assert r.info["iterations"] >= 1 and isinstance(r.info["converged"], bool)
    assert len(r.info["objective"]) == r.info["iterations"] and "objective" not in p.info
    np.testing.assert_allclose(r.albedo, p(m), rtol=1e-5, atol=1e-6 * float(
        jnp.abs(r.albedo).max()))
    # the same solve as the stage-by-stage run (the eager path a pair-sharded capture takes)
    from nlosjax.staged import run_method

    eager = run_method(m, GRID, "gram-fista", **opts)
    assert eager.info["iterations"] == r.info["iterations"]
    np.testing.assert_allclose(r.albedo, eager.albedo, rtol=1e-3,
                               atol=1e-4 * float(jnp.abs(eager.albedo).max()))
    # through the solution (implicit), in float32 too: finite and non-zero
    g = jax.grad(lambda d: jnp.sum(p.apply(d, m.time.t0, m.scan)))(m.data)
    assert bool(jnp.all(jnp.isfinite(g))) and float(jnp.abs(g).max()) > 0


def test_reconstruct_is_the_plan_applied_and_reuses_its_plan(capture):
    m = capture
    first = nj.reconstruct(m, GRID, "gram-wiener", **ANALYTIC)
    again = nj.reconstruct(m.with_data(m.data * 2.0), GRID, "gram-wiener", **ANALYTIC)
    assert not first.info["plan_reused"] and again.info["plan_reused"]
    assert first.info["backprojection"] == "fast-confocal" and "lattice" in first.info[
        "backprojection_reason"]
    np.testing.assert_allclose(again.albedo, 2.0 * first.albedo, rtol=1e-4,
                               atol=1e-5 * float(jnp.abs(first.albedo).max()))
    p = plan(m, GRID, "gram-wiener", **ANALYTIC)
    np.testing.assert_allclose(p(m), first.albedo, rtol=1e-5,
                               atol=1e-6 * float(jnp.abs(first.albedo).max()))
    # another option, another grid or another geometry: planned anew
    assert not nj.reconstruct(m, GRID, "gram-wiener", snr=50.0, **ANALYTIC).info["plan_reused"]
    assert not nj.reconstruct(m, GRID, "gram-wiener", **NO_CACHE).info["plan_reused"]
    moved = nj.Measurement(nj.Scan.confocal(_points() + np.array([0.01, 0.0, 0.0])), m.time,
                           m.data)
    assert not nj.reconstruct(moved, GRID, "gram-wiener", **ANALYTIC).info["plan_reused"]


def test_jittered_points_calibrate_the_kernel_on_their_lattice():
    from nlosjax.lattice import nearest_lattice

    pts = _points(10, shuffle=True, jitter=0.25 * 0.06)  # a quarter of the 6 cm pitch
    lat = nearest_lattice(pts.astype(np.float32))
    assert lat.shape == (10, 10) and lat.max_deviation < 0.5 * 0.06 * np.sqrt(2)
    np.testing.assert_allclose(np.diff(lat.xs), 0.06, rtol=0.05)
    m = _capture(pts)
    one = {"cache": False, "n_samples": 1}  # one PSF each: the test is of the choice
    p = plan(m, GRID, "gram-wiener", kernel_options=one)
    assert p.info["kernel_scan"]["lattice"] == (10, 10)
    assert p.info["backprojection"] == "voxel"  # the data stay at the points measured
    exact = plan(m, GRID, "gram-wiener", kernel_options={**one, "lattice_proxy": False})
    assert "kernel_scan" not in exact.info
    a, b = np.asarray(p(m)), np.asarray(exact(m))
    # the same reconstruction, nearly (0.965 measured; the quality figures are
    # benchmarks/bench_jittered.py's)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95
    # the lattice is centred on the grid (and made square): the calibration's mirror
    # symmetries hold, 9 PSFs of 27 instead of all of them
    from nlosjax.kernels import _mirror_symmetries
    from nlosjax.planning import _kernel_capture

    info = {}
    off = _points(10, jitter=0.25 * 0.06)
    off[:, :2] += 0.004  # the lattice a little off the grid's centre
    proxy = _kernel_capture(_capture(off), GRID, {"kernel": "sampled"}, info).scan
    assert max(abs(v) for v in info["kernel_scan"]["centred_by_m"]) <= 0.03
    assert _mirror_symmetries(proxy, GRID, 3, None) == ("x", "y", "xy")
    # a derived grid spans that lattice, square and centred on it
    from nlosjax.reconstruction import derived_grid

    g, why = derived_grid(_capture(off), None, (32, 32, 32))
    lo, hi = np.asarray(g.lo, np.float64), np.asarray(g.hi, np.float64)
    assert hi[0] - lo[0] == pytest.approx(hi[1] - lo[1], rel=1e-6) and "jittered" in why  # f32
    lat = nearest_lattice(off)
    np.testing.assert_allclose((lo + hi)[:2] / 2, [(lat.xs[0] + lat.xs[-1]) / 2,
                                                   (lat.ys[0] + lat.ys[-1]) / 2], atol=1e-7)
    # points that are no jittered lattice: scattered, interleaved, off a plane
    rng = np.random.default_rng(5)
    assert nearest_lattice(np.column_stack([rng.uniform(size=(100, 2)), np.zeros(100)])) is None
    far = _points(10, jitter=0.6 * 0.06)
    assert nearest_lattice(far) is None
    tilted = _points(10, jitter=0.01)
    tilted[:, 2] = rng.uniform(0, 0.05, len(tilted))
    assert nearest_lattice(tilted) is None
