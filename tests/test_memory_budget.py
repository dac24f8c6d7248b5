"""The memory budget (nlosjax.budget; its units, limit and error in nlosjax.memory): refusals
before anything runs, from Python, ``nlosjax reconstruct`` and ``nlosjax run``; the estimate is
conservative against XLA's own analysis."""

from __future__ import annotations

import json
import pickle
import time

import numpy as np
import pytest

import nlosjax as nj
from nlosjax import budget as B
from nlosjax import memory as M
from nlosjax.cli import ExitCode, main

BIG_SCAN = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 2.0, (512, 512)), grid_shape=(512, 512))
BIG_TIME = nj.TimeAxis(0.0, 1e-3, 4096)
BIG_GRID = nj.VolumeGrid([-1.0, -1.0, 0.3], [1.0, 1.0, 2.0], (512, 512, 512))

SCAN = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.6, (8, 8)), grid_shape=(8, 8))
TIME = nj.TimeAxis(0.0, 0.01, 120)
GRID = nj.VolumeGrid([-0.2, -0.2, 0.2], [0.2, 0.2, 0.5], (8, 8, 8))


def _measurement():
    rho = np.zeros(GRID.shape, np.float32)
    rho[3, 4, 4] = 1.0
    data = np.asarray(nj.forward(SCAN, TIME, GRID, rho, falloff=True)).astype(np.float32)
    return nj.Measurement(SCAN, TIME, data)


def test_parse_bytes_names_the_field():
    assert M.parse_bytes("8GB") == 8 * 10**9 and M.parse_bytes("512 MiB") == 512 * 2**20
    assert M.parse_bytes(2.5e9) == 2_500_000_000 and M.parse_bytes("1e3") == 1000
    for bad in ("lots", "-1GB", 0, "8 parsecs", True):
        with pytest.raises(ValueError, match="memory_limit: expected"):
            M.parse_bytes(bad, "memory_limit")


@pytest.mark.parametrize("method, remedy", [
    ("fk", "fewer time bins"), ("lct", "a coarser scan"), ("gram-wiener", "a smaller grid")])
def test_a_512_scan_of_4096_bins_into_512_cubed_is_refused_in_milliseconds(method, remedy):
    t0 = time.perf_counter()
    b = B.memory_budget(BIG_SCAN, BIG_TIME, BIG_GRID, method, dtype=np.float32, limit="24GB")
    assert time.perf_counter() - t0 < 5.0  # arithmetic on shapes: no compile, no allocation
    assert not b.fits and b.peak_bytes > 24 * 10**9
    with pytest.raises(M.MemoryPlanError, match="refused before running") as exc:
        b.check()
    msg = str(exc.value)
    assert exc.value.plan is b and method in msg and "sharding over at least" in msg
    assert remedy in msg and "check_memory=False" in msg
    # every remedy quotes an estimate that fits
    for r in b.remedies:
        assert "(" in r and r.endswith(")")


def test_the_backprojection_of_that_capture_is_refused_under_8gb_with_its_remedies():
    b = B.memory_budget(BIG_SCAN, BIG_TIME, BIG_GRID, "bp", dtype=np.float32, limit="8GB")
    assert not b.fits and b.stage == "backprojection"
    # the transient (4 GiB in float32) and its padded copies dominate
    assert b.arrays[0][1] >= 2 * 512 * 512 * 4096 * 4
    text = " | ".join(b.remedies)
    assert "fewer time bins" in text and "sharding over at least 4 devices" in text
    # a pair_chunk of 8 multiplies the working set: pair chunking is named as the remedy
    c = B.memory_budget(SCAN, TIME, nj.VolumeGrid(GRID.lo, GRID.hi, (256, 256, 256)), "bp",
                        {"pair_chunk": 8}, dtype=np.float32, limit="2GB")
    assert not c.fits and any(r.startswith("pair chunking: pair_chunk=1") for r in c.remedies)


def test_reconstruct_refuses_a_1024_cubed_grid_before_running():
    m = _measurement()
    huge = nj.VolumeGrid(GRID.lo, GRID.hi, (1024, 1024, 1024))
    t0 = time.perf_counter()
    with pytest.raises(M.MemoryPlanError) as exc:
        nj.reconstruct(m, huge, method="gram-wiener", memory_limit="24GB")
    assert time.perf_counter() - t0 < 5.0
    msg = str(exc.value)
    assert "(1024, 1024, 1024)" in msg and "a smaller grid: a grid of shape (" in msg
    assert isinstance(exc.value, ValueError) and nj.MemoryPlanError is M.MemoryPlanError
    # the default limit is the device's: a 1024^3 Wiener solve fits no ordinary machine
    with pytest.raises(M.MemoryPlanError, match="refused before running"):
        nj.reconstruct(m, huge, method="gram-wiener")


def test_reconstruct_reports_its_estimate_and_the_limit_can_be_set_or_skipped():
    m = _measurement()
    r = nj.reconstruct(m, GRID, method="fbp")
    mem = r.info["memory"]
    assert 0 < mem["estimate_bytes"] < mem["limit_bytes"] and mem["stage"] == "backprojection"
    with pytest.raises(M.MemoryPlanError, match="limit 1.00 KiB per device"):
        nj.reconstruct(m, GRID, method="fbp", memory_limit=1024)
    r2 = nj.reconstruct(m, GRID, method="fbp", memory_limit=1024, check_memory=False)
    assert "memory" not in r2.info
    np.testing.assert_allclose(np.asarray(r2.albedo), np.asarray(r.albedo))
    with pytest.raises(ValueError, match="memory_limit: expected"):
        nj.reconstruct(m, GRID, method="fbp", memory_limit="a lot")
    with pytest.raises(ValueError, match="check_memory: expected True or False"):
        nj.reconstruct(m, GRID, method="fbp", check_memory="no")


def test_the_limit_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("NLOSJAX_DEVICE_MEMORY", "2kB")
    assert M.device_memory_limit() == 2000
    with pytest.raises(M.MemoryPlanError, match="limit 1.95 KiB"):
        nj.reconstruct(_measurement(), GRID, method="bp")


def test_method_options_reach_the_model_even_where_they_share_a_name():
    # LCT's own dtype= option (its computation dtype) is not the data's dtype
    f32 = B.memory_budget(SCAN, TIME, GRID, "lct", dtype=np.float32)
    f64 = B.memory_budget(SCAN, TIME, GRID, "lct", {"dtype": "float64"}, dtype=np.float32)
    assert dict(f64.arrays)[f64.arrays[0][0]] == 2 * dict(f32.arrays)[f32.arrays[0][0]]
    fewer = B.memory_budget(SCAN, TIME, GRID, "lct", {"n_v": 30}, dtype=np.float32)
    assert fewer.peak_bytes < f32.peak_bytes


def test_the_priors_photon_noise_rule_counts_its_batched_backprojection():
    exh = nj.Scan.exhaustive(nj.Scan.grid((0.0, 0.0), 0.6, (8, 8)),
                             nj.Scan.grid((0.0, 0.0), 0.6, (8, 8)), grid_shape=(8, 8, 8, 8))
    stages = {}
    for snr in ("auto", "gcv"):
        b = B.memory_budget(exh, TIME, GRID, "gram-admm", {"snr": snr}, dtype=np.float32)
        stages[snr] = dict(b.stages)["backprojection"]
    assert stages["auto"] > 1.9 * stages["gcv"]  # snr="auto" (the default): two at once
    default = B.memory_budget(exh, TIME, GRID, "gram-admm", dtype=np.float32)
    assert dict(default.stages)["backprojection"] == stages["auto"]


def test_the_error_is_shared_with_distributed_and_pickles():
    from nlosjax.distributed import MemoryPlanError, device_memory_limit

    assert MemoryPlanError is M.MemoryPlanError and device_memory_limit is M.device_memory_limit
    b = B.memory_budget(SCAN, TIME, GRID, "bp", limit=10)
    err = pickle.loads(pickle.dumps(M.MemoryPlanError(b)))
    assert str(err) == b.report() and err.plan == b


def test_the_estimate_bounds_xla_compiled_memory():
    """Conservative: at least XLA's own peak of the compiled programs (CPU) of the
    backprojection, the Wiener solve and LCT on small shapes."""
    from nlosjax.distributed import memory as DM
    from nlosjax.gram import kernel_shape_for

    grid = nj.VolumeGrid([-0.2, -0.2, 0.2], [0.2, 0.2, 0.5], (16, 16, 12))
    for scan in (SCAN, nj.Scan.exhaustive(np.asarray(SCAN.sensors)[:4], SCAN.sensors)):
        xla = DM.plan_backproject(scan, TIME, grid, falloff=False, suggest=False)
        est = B.memory_budget(scan, TIME, grid, "bp", dtype=np.float32)
        assert est.peak_bytes >= xla.peak_bytes, (scan.kind, est.report(), xla.report())
    xla = DM.plan_gram(grid.shape, kernel_shape_for(grid))
    est = B.memory_budget(SCAN, TIME, grid, "gram-wiener",
                          {"snr": 100.0, "kernel": "analytic"}, dtype=np.float32)
    assert dict(est.stages)["deconvolution"] >= xla.peak_bytes
    xla = DM.plan_lct(SCAN, TIME, suggest=False)
    est = B.memory_budget(SCAN, TIME, grid, "lct", dtype=np.float32)
    assert est.peak_bytes >= xla.peak_bytes


@pytest.mark.parametrize("opts", [{}, {"tv": 0.1}, {"tv": 0.1, "accelerate": True}])
def test_the_priors_admm_estimate_bounds_xla_compiled_memory(opts):
    """gram-admm's solve as the method runs it (the priors' problem, ADMM in the form its
    options pick: TV with momentum keeps the padded grid, ~4× the others)."""
    import jax
    import jax.numpy as jnp

    from nlosjax.gram import GramOperator
    from nlosjax.priors import make_prior
    from nlosjax.regularized import ADMMOptions, admm_acceleration
    from nlosjax.solvers import ADMM, solve
    from nlosjax.wiener_priors import WienerPriorProblem

    grid = nj.VolumeGrid([-0.2, -0.2, 0.2], [0.2, 0.2, 0.5], (16, 16, 12))
    G = GramOperator(jnp.ones(B._kernel_shape(grid.shape), jnp.float32), grid.shape)
    acc, relax = admm_acceleration(ADMMOptions(**opts))
    solver = ADMM(rtol=1e-3, max_steps=300, mu=100.0, adapt=False, relax=relax, accelerate=acc)
    prior = make_prior(nonneg=True, tv=opts.get("tv", 0.0))

    def run(b):
        p = WienerPriorProblem.from_gram(G, b, 1e-6, prior)
        return p.albedo(solve(solver, p, p.wiener()).value)

    b = jax.ShapeDtypeStruct(grid.shape, jnp.float32)
    ma = jax.jit(run).lower(b).compile().memory_analysis()
    xla = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
    est = B.memory_budget(SCAN, TIME, grid, "gram-admm", {"snr": 100.0, **opts},
                          dtype=np.float32)
    assert dict(est.stages)["deconvolution"] >= xla, (opts, est.report(), xla)


def test_the_phasor_estimate_bounds_xla_compiled_memory():
    """Each of the phasor's paths (confocal and per-laser RSD, the complex backprojection)."""
    import jax
    import jax.numpy as jnp

    from nlosjax.baselines.phasor import phasor_setup, run_backprojection, run_rsd

    time = nj.TimeAxis(0.0, 0.01, 160)
    grid = nj.VolumeGrid([-0.2, -0.2, 0.2], [0.2, 0.2, 0.5], (16, 16, 12))
    pts = np.asarray(nj.Scan.grid((0, 0), 0.4, (16, 16)))
    for scan, path in ((nj.Scan.confocal(pts), "rsd"), (nj.Scan.exhaustive(pts[:4], pts), "rsd"),
                       (nj.Scan.pairs(pts, pts[::-1]), "backprojection")):
        st = phasor_setup(scan, time, grid)
        assert st.propagation == path
        d = jnp.zeros((scan.n_pairs, time.n_bins), jnp.float32)
        fn = (lambda d, st=st: run_rsd(st, d, 0.0)) if path == "rsd" else (
            lambda d, st=st, scan=scan: run_backprojection(st, scan, time, d))
        ma = jax.jit(fn).lower(d).compile().memory_analysis()
        xla = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
        est = B.memory_budget(scan, time, grid, "phasor", dtype=np.float32)
        assert est.peak_bytes >= xla, (scan.kind, est.report(), xla)


def _capture(tmp_path):
    from nlosjax.io import save

    return save(tmp_path / "c.h5", _measurement())


def test_nlosjax_reconstruct_exits_4_with_the_remedy(tmp_path, capsys):
    p = _capture(tmp_path)
    out = tmp_path / "vol.h5"
    t0 = time.perf_counter()
    rc = main(["reconstruct", str(p), "--method", "fbp", "--out", str(out), "--grid",
               "-0.2", "-0.2", "0.2", "0.2", "0.2", "0.5", "1024", "1024", "1024",
               "--memory-limit", "16GB"])
    assert rc == ExitCode.MEMORY == 4 and time.perf_counter() - t0 < 10.0
    err = capsys.readouterr().err
    assert err.startswith("nlosjax reconstruct: error: memory: fbp") and "Remedies:" in err
    assert "a smaller grid" in err and not out.exists()
    # the same request with the check off would run; a bad size is a usage error
    assert main(["reconstruct", str(p), "--out", str(out), "--memory-limit", "much"]) == 2
    assert "--memory-limit: expected" in capsys.readouterr().err
    assert main(["reconstruct", str(p), "--method", "fbp", "--out", str(out),
                 "--memory-limit", "1kB",
                 "--no-memory-check"]) == 0 and out.exists()


def test_nlosjax_run_records_a_memory_refusal_as_a_failed_run(tmp_path, capsys):
    cfg = tmp_path / "huge.yaml"
    cfg.write_text("name: huge\n"
                   "data:\n"
                   "  simulate: {scan_points: 6, n_samples: 2000, noise: null}\n"
                   "grid: {shape: [1024, 1024, 1024]}\n"
                   "methods: [gram-wiener]\n")
    out = tmp_path / "out"
    t0 = time.perf_counter()
    rc = main(["run", str(cfg), "--out", str(out), "--no-report"])
    assert rc == ExitCode.FAILED and time.perf_counter() - t0 < 60.0
    err = capsys.readouterr().err
    assert "nlosjax run: error: 1 of 1 runs failed" in err and "MemoryPlanError" in err
    index = json.loads((out / "batch.json").read_text())
    (run,) = index["runs"]
    res = json.loads((out / run["folder"] / "result.json").read_text())
    assert res["status"] == "failed" and res["stage"] == "reconstruct"
    assert res["error"].startswith("MemoryPlanError: memory: gram-wiener")
    assert "Remedies:" in res["error"] and "(1024, 1024, 1024)" in res["error"]
