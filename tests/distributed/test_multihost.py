"""Multi-host start-up: environment parsing, and a two-process run on 127.0.0.1."""

from __future__ import annotations

import numpy as np
import pytest

from nlosjax.distributed.multihost import cluster_from_env, local_pairs


def test_cluster_from_env_explicit():
    spec = cluster_from_env({"NLOSJAX_COORDINATOR": "127.0.0.1:1234",
                             "NLOSJAX_NUM_PROCESSES": "4", "NLOSJAX_PROCESS_ID": "3",
                             "NLOSJAX_LOCAL_DEVICE_IDS": "0,1"})
    assert (spec.source, spec.coordinator, spec.num_processes, spec.process_id,
            spec.local_device_ids) == ("env", "127.0.0.1:1234", 4, 3, (0, 1))


def test_cluster_from_env_slurm_and_single():
    spec = cluster_from_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "8", "SLURM_PROCID": "5"})
    assert (spec.source, spec.num_processes, spec.process_id) == ("slurm", 8, 5)
    assert cluster_from_env({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}).source == "single"
    assert cluster_from_env({}).source == "single"


@pytest.mark.parametrize("env, match", [
    ({"NLOSJAX_COORDINATOR": "127.0.0.1:1"}, "NLOSJAX_NUM_PROCESSES"),
    ({"NLOSJAX_COORDINATOR": "127.0.0.1:1", "NLOSJAX_NUM_PROCESSES": "2",
      "NLOSJAX_PROCESS_ID": "2"}, "0 <= id < 2"),
    ({"NLOSJAX_COORDINATOR": "nohost", "NLOSJAX_NUM_PROCESSES": "2",
      "NLOSJAX_PROCESS_ID": "0"}, "host:port"),
])
def test_cluster_from_env_refusals(env, match):
    with pytest.raises(ValueError, match=match):
        cluster_from_env(env)


def test_local_pairs_blocks():
    assert local_pairs(12, 1, 3) == slice(4, 8)
    with pytest.raises(ValueError, match="divide"):
        local_pairs(10, 0, 3)


def test_two_processes_on_localhost(scripts):
    # two processes (2 CPU devices each) joined through a coordinator on 127.0.0.1
    res = sorted((scripts[f"host{i}"].result() for i in (0, 1)), key=lambda r: r["process"])
    assert [r["process"] for r in res] == [0, 1]
    for r in res:
        assert r["source"] == "env"
        assert (r["global_devices"], r["local_devices"]) == (4, 2)
        # pair-sharded over 2 hosts == one device, to float32 rounding: the two hosts' partial
        # volumes summed in another order (≲ 16 pairs · eps32; float32, as users run it)
        assert r["error"] < 64 * float(np.finfo(np.float32).eps)
