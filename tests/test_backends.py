"""Backends chosen above the core: the operators a method runs on are handed in
(nlosjax.operators.Operators), the fast PSF windows likewise; the core never picks them."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax import backends, deconv, operators
from nlosjax.staged import run_method

SCAN = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.6, (6, 6)))
TIME = nj.TimeAxis(0.0, 0.01, 120)
GRID = nj.VolumeGrid([-0.2, -0.2, 0.25], [0.2, 0.2, 0.45], (5, 5, 4))
CALLS = {"forward": 0, "backproject": 0}


# module level, so the Operators built from them hash equal across calls (a static argument)
def _counting_forward(*args, **kw):
    CALLS["forward"] += 1
    return operators.forward(*args, **kw)


def _counting_backproject(*args, **kw):
    CALLS["backproject"] += 1
    return operators.backproject_data(*args, **kw)


COUNTING = operators.Operators(_counting_forward, _counting_backproject, name="counting")


def _measurement():
    rho = np.zeros(GRID.shape, np.float32)
    rho[2, 3, 1] = 1.0
    data = nj.forward(SCAN, TIME, GRID, jnp.asarray(rho))
    return nj.Measurement(SCAN, TIME, data)


def test_the_public_backprojection_is_the_core_one_on_one_device():
    m = _measurement()
    assert nj.backproject is backends.backproject
    assert backends.operators_for(m.data) == operators.SINGLE_DEVICE
    np.testing.assert_array_equal(nj.backproject(m, GRID, falloff=False),
                                  operators.backproject(m, GRID, falloff=False))
    np.testing.assert_array_equal(operators.SINGLE_DEVICE.backproject(m, GRID),
                                  operators.backproject(m, GRID))
    with pytest.raises(ValueError, match="measurement"):
        operators.SINGLE_DEVICE.backproject(m.data, GRID)


def test_a_full_solve_runs_on_the_operators_handed_in():
    m = _measurement()
    ref, _ = deconv.full_cg(m, GRID, max_steps=2, solver="cg")
    CALLS.update(forward=0, backproject=0)
    got, _ = deconv.full_cg(m, GRID, max_steps=2, solver="cg", operators=COUNTING)
    assert CALLS["forward"] >= 1 and CALLS["backproject"] >= 1  # traced through them
    assert not COUNTING.single_device and operators.SINGLE_DEVICE.single_device
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6 * float(jnp.abs(ref).max()))


def test_the_stage_by_stage_run_names_its_operators():
    r = run_method(_measurement(), GRID, "bp")
    assert r.info["operators"] == "single device"


def test_psf_windows_follow_the_kernel_option():
    assert backends.psf_windows_for(False) is None
    assert backends.psf_windows_for("auto") is backends.fast_psf_windows
    assert backends.psf_windows_for(True) is backends.psf_windows_for(True)  # one key
    with pytest.raises(ValueError, match="fast_bp"):
        backends.psf_windows_for("yes")
    kopts, windows = backends.kernel_backend({"fast_bp": False, "n_samples": 1})
    assert kopts == {"n_samples": 1} and windows is None
    ops, kopts = backends.run_operators(np.zeros(3), {"cache": False})
    assert ops.psf_windows is backends.fast_psf_windows and kopts == {"cache": False}


def test_the_psf_route_names_the_backend_that_applies_and_why():
    wall = nj.Scan.grid((0.0, 0.0), 0.5, (8, 8))
    five_d = nj.Scan.exhaustive(wall, wall)
    small = nj.Scan.exhaustive(wall[:3], wall[3:9])
    assert backends.psf_route(nj.Scan.confocal(wall, grid_shape=(8, 8)), TIME)[0] == \
        "fast-confocal"
    route, why = backends.psf_route(five_d, TIME)
    assert route == "histogram" and "4096 pairs" in why
    route, why = backends.psf_route(small, TIME)
    assert route == "voxel" and "18 pairs" in why
    assert backends.psf_route(small, TIME, True)[0] == "histogram"  # fast_bp=True: any size
    assert backends.psf_route(five_d, TIME, False)[0] == "voxel"
    assert backends.psf_route(five_d, TIME, falloff=True)[0] == "voxel"  # AᵀA: exact PSFs
    jittered = nj.Scan.confocal(wall + np.random.default_rng(0).uniform(-0.01, 0.01, wall.shape)
                                * [1, 1, 0])
    assert backends.psf_route(jittered, TIME)[0] == "voxel"
