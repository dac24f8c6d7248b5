"""LCT and f-k on padded grids sharded over 8 host devices, and the full-operator solves on a
pair-sharded measurement: equal to one device, partitioned, 1/n of the memory per device."""

from __future__ import annotations

import pytest
from _dist_common import Script

F32 = 1e-5  # float32: rounding of differently ordered FFTs
F64 = 1e-10  # the float64 LCT / f-k runs (asked for by name in check_baselines.py)
# the full-operator solves, in float32: 15 iterations carry the sharded operators' rounding
# differences (≲ 10 eps32 per application, tests/distributed/test_sharded.py); LSMR, a Krylov
# method, amplifies them by up to ~cond(A) (measured 9e-6 for LSMR, 9e-7 for FISTA)
SOLVE32 = 1e-4


def _part(part):
    """The result of one part of check_baselines.py in an 8-device interpreter (reaped after)."""
    s = Script("check_baselines.py", part, devices=8)
    try:
        yield s.result()
    finally:
        s.close()


@pytest.fixture(scope="module")
def grid_result():
    yield from _part("grid")


@pytest.fixture(scope="module")
def solve_result():
    # only the slow tests ask for it: the sharded full-operator solves run with -m slow
    yield from _part("solve")


@pytest.mark.parametrize("method", ["lct", "fk"])
def test_sharded_equals_single_device(grid_result, method):
    r = grid_result
    assert r["n_devices"] == 8
    assert r[f"{method}_f32"] < F32  # via reconstruct(sharded measurement, method=...)
    assert r[f"{method}_f64"] < F64  # options, off-lattice grid, 12 x 10 rows on 8 devices
    assert r[f"{method}_devices"] == 8
    assert r[f"{method}_spec"].startswith(("PartitionSpec('d'", "P('d'"))  # output x-sharded


@pytest.mark.parametrize("method,transforms", [("lct", 3), ("fk", 2)])
def test_compiled_program_is_partitioned(grid_result, method, transforms):
    hlo = grid_result[f"{method}_hlo"]
    assert hlo.get("all-to-all") == transforms  # one per 3-D transform (LCT: PSF, data, inverse)
    assert "all-gather" not in hlo  # no transform gathered whole
    assert set(hlo) <= {"all-to-all", "all-reduce"}  # LCT: the PSF norm's psum


@pytest.mark.parametrize("method", ["lct", "fk"])
def test_per_device_memory_is_a_fraction(grid_result, method):
    one, eight = grid_result[f"{method}_mem"]
    assert one > 4 * eight, (one, eight)  # >= n/2 x smaller on 8 devices
    assert "per complex array" in grid_result[f"{method}_plan_text"]
    assert "8 devices" in grid_result[f"{method}_plan_text"]


@pytest.mark.parametrize("method", ["lct", "fk"])
def test_planner_refuses_with_a_mesh_that_fits(grid_result, method):
    fits, suggestion = grid_result[f"{method}_refused"]
    assert not fits
    assert f"nlosjax.distributed.{method} with mesh=make_mesh(" in suggestion


def test_planner_sizes_a_512_scan(grid_result):
    r = grid_result["fk_512"]
    assert r["padded_shape"] == [1024, 1024, 1024]
    assert r["complex_bytes"] == 1024**3 * 8  # complex64: 8 GiB per complex array


@pytest.mark.slow  # a second 8-device interpreter (15-30 s on 2 cores)
@pytest.mark.parametrize("method", ["full-cg", "full-fista"])
def test_full_operator_solves_on_a_sharded_measurement(solve_result, method):
    assert solve_result[method] < SOLVE32
    it, it_ref = solve_result[method + "_iters"]
    assert it == it_ref
    assert solve_result["full_cg_lowered"] == ["all_reduce", "manual_computation"]
