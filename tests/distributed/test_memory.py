"""Memory planning: measured per-device peaks, refusals with a remedy that fits."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.distributed import memory as M


@pytest.fixture(scope="module")
def geometry():
    pts = nj.Scan.grid((0, 0), 1.0, (4, 4))
    scan = nj.Scan.confocal(pts)
    time = nj.TimeAxis(0.5, 0.02, 32)
    grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (48, 48, 48))  # volume-bound
    return scan, time, grid


def test_parse_and_format_bytes():
    assert M.parse_bytes("2GB") == 2 * 10**9 and M.parse_bytes("1 MiB") == 2**20
    assert M.parse_bytes(1e3) == 1000
    with pytest.raises(ValueError, match="memory size"):
        M.parse_bytes("lots")
    assert M.format_bytes(3 * 2**30) == "3.00 GiB"


def test_limit_from_environment(monkeypatch):
    monkeypatch.setenv("NLOSJAX_DEVICE_MEMORY", "123MB")
    assert M.device_memory_limit() == 123 * 10**6
    monkeypatch.delenv("NLOSJAX_DEVICE_MEMORY")
    assert M.device_memory_limit() > 10**8  # this host has more than 100 MB


def test_plan_counts_the_arrays(geometry):
    scan, time, grid = geometry
    p = M.plan_backproject(scan, time, grid, dtype=jnp.float32, limit="10GB")
    assert p.fits and p.check() is p
    vol = int(np.prod(grid.shape)) * 4
    assert p.output_bytes == vol
    assert p.arguments_bytes >= scan.n_pairs * time.n_bins * 4
    assert p.peak_bytes >= p.output_bytes + p.temp_bytes
    # XLA fuses the per-pair gathers: no volume-sized temporaries; voxel slabs add a stack
    chunked = M.plan_backproject(scan, time, grid, voxel_chunk=12, limit="10GB")
    assert p.temp_bytes < vol < chunked.peak_bytes - p.output_bytes + vol


def test_refusal_names_need_limit_and_remedy(geometry):
    scan, time, grid = geometry
    full = M.plan_backproject(scan, time, grid, limit="10GB")
    limit = full.peak_bytes - full.temp_bytes // 2
    p = M.plan_backproject(scan, time, grid, limit=limit)
    assert not p.fits
    # one device, no voxel chunk fits (chunking only adds here): an estimate of devices
    assert p.suggestion is not None and "devices sharding the voxels" in p.suggestion
    with pytest.raises(M.MemoryPlanError, match="does NOT fit; try at least") as exc:
        p.check()
    assert exc.value.plan is p and M.format_bytes(limit) in str(exc.value)


def test_refusal_without_a_local_remedy(geometry):
    scan, time, grid = geometry
    p = M.plan_backproject(scan, time, grid, limit="100KB")  # not even the output fits
    assert not p.fits
    with pytest.raises(M.MemoryPlanError, match="does NOT fit"):
        p.check()


def test_forward_and_gram_plans():
    pts = nj.Scan.grid((0, 0), 1.0, (4, 4))
    scan = nj.Scan.exhaustive(pts[:2], pts)
    time = nj.TimeAxis(0.5, 0.02, 64)
    grid = nj.VolumeGrid([-0.5, -0.5, 0.3], [0.5, 0.5, 0.9], (8, 8, 8))
    pf = M.plan_forward(scan, time, grid, limit="1GB")
    assert pf.output_bytes == scan.n_pairs * time.n_bins * 4 and pf.fits
    pg = M.plan_gram((16, 16, 16), (31, 31, 17), limit="1GB")
    assert pg.fits and pg.output_bytes == 16**3 * 4
    small = M.plan_gram((16, 16, 16), (31, 31, 17), limit=pg.peak_bytes // 2)
    assert not small.fits and "ShardedGram" in small.suggestion
    with pytest.raises(M.MemoryPlanError, match="gram-wiener"):
        small.check()
