"""Sharded operators and solvers equal the single-device ones, and really are partitioned."""

from __future__ import annotations

import numpy as np
import pytest

EPS32 = float(np.finfo(np.float32).eps)
# float32 (the scripts run in JAX's default precision). Operators: a sharded program fuses and
# reduces in another order; its worst case is the time quantisation of float32 paths (≤ 2.3 m
# plus t0 = 0.5 m on 2 cm bins), 2·eps32·2.8/0.02 ≈ 3e-5 of the largest entry (measured
# ≤ 1.3e-6 = 10 eps32)
TOL = 2 * EPS32 * 2.8 / 0.02
# the Gram operator and its Wiener solve: complex64 FFTs in another order, ≲ 32 eps32 (measured
# ≤ 2.5 eps32)
GRAM_TOL = 32 * EPS32
# 20-30 FISTA/ADMM iterations carry those differences along (non-expansive steps add ≲ one
# operator's rounding each): ≲ 256 eps32 = 3e-5 (measured ≤ 1.7e-6)
SOLVER_TOL = 256 * EPS32


@pytest.fixture(scope="module")
def ops_result(scripts):
    return scripts["ops"].result()


@pytest.fixture(scope="module")
def gram_result(scripts):
    return scripts["gram"].result()  # started on first use (slow tests only)


@pytest.mark.parametrize("kind", ["confocal", "exhaustive"])
@pytest.mark.parametrize("strategy", ["pairs", "voxels"])
def test_operators_match_single_device(ops_result, kind, strategy):
    assert ops_result["n_devices"] == 8
    assert ops_result[f"bp_{kind}_{strategy}"] < TOL
    assert ops_result[f"fw_{kind}_{strategy}"] < TOL


def test_voxel_split_output_is_sharded(ops_result):
    assert ops_result["bp_confocal_voxels_spec"].startswith(("PartitionSpec('d'", "P('d'"))


def test_two_axis_mesh_and_padding(ops_result):
    assert ops_result["bp_2d"] < TOL and ops_result["fw_2d"] < TOL


def test_plan_applies_to_inputs_sharded_over_pairs(ops_result):
    # nj.plan's apply (jitted or not) with the data, and the data and the scan points, sharded
    for k in ("plan_data_sharded", "plan_data_points_sharded", "plan_jit_sharded"):
        assert ops_result[k] < TOL, k


def test_sharded_measurement_dispatches_by_itself(ops_result):
    assert ops_result["meas_axis"] == "d"
    assert ops_result["meas_spec"].startswith(("PartitionSpec('d'", "P('d'"))
    assert ops_result["bp_meas"] < TOL


def test_compiled_programs_are_partitioned(ops_result):
    assert "all-reduce" in ops_result["hlo_bp_pairs"]  # the one reduction over pairs
    assert ops_result["hlo_bp_voxels"] == []  # each device fills its own slab
    assert "all-reduce" in ops_result["hlo_fw_voxels"]


def test_strategy_follows_data_size(ops_result):
    assert ops_result["choose_big_data"] == ["d", None]
    assert ops_result["choose_big_volume"] == [None, "d"]


def test_memory_plan_suggests_a_sharding_that_fits(ops_result):
    fits, suggestion = ops_result["plan_refused"]
    assert not fits and "strategy='pairs'" in suggestion and "make_mesh(8)" in suggestion
    fits, args_sharded, args_one = ops_result["plan_sharded"]
    assert fits and args_sharded < args_one / 4  # each device holds 1/8 of the data


@pytest.mark.slow  # its own 8-device interpreter: 10-12 s (the sharded operators stay default)
def test_gram_matches_single_device(gram_result):
    for k in ("call", "adjoint", "wiener", "wiener_edge", "repad_call"):
        assert gram_result[k] < GRAM_TOL, k
    assert gram_result["call_spec"].startswith(("PartitionSpec('d'", "P('d'"))
    assert gram_result["repad_shapes"][1][0] % 4 == 0 and gram_result["repad_shapes"][0] != \
        gram_result["repad_shapes"][1]


@pytest.mark.slow  # the Gram script (see above)
def test_gram_fft_is_distributed(gram_result):
    assert "all-to-all" in gram_result["hlo_gram"]
    assert "all-gather" not in gram_result["hlo_gram"]


@pytest.mark.slow  # the Gram script (see above)
@pytest.mark.parametrize("solver", ["ADMM", "FISTA"])
def test_solvers_match_single_device(gram_result, solver):
    assert gram_result[solver] < SOLVER_TOL
    it, it_ref = gram_result[solver + "_iters"]
    assert it == it_ref
    assert gram_result[solver + "_spec"].startswith(("PartitionSpec('d'", "P('d'"))
