"""The direct wall return: found in the capture, zeroed with its tail by reconstruct and plan."""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import nlosjax as nj
from nlosjax.grids import find_wall_return

GRID = nj.VolumeGrid([-0.2, -0.2, 0.3], [0.2, 0.2, 0.6], (8, 8, 6))
TIME = nj.TimeAxis(0.0, 0.01, 160)
SU = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stanford_lct" / \
    "data_s_u.mat"


def _scene(scan):
    rho = np.zeros(GRID.shape)
    rho[3, 4, 2] = 1.0
    return np.asarray(nj.forward(scan, TIME, GRID, rho, falloff=True), np.float64)


def _with_return(scan, data, tail_bins=20, height=1e3):
    """The scene plus a direct return at each pair's direct path, decaying over ~tail_bins."""
    direct = np.linalg.norm(np.asarray(scan.lasers) - np.asarray(scan.sensors), axis=-1)
    k0 = np.floor(direct / float(TIME.bin_width)).astype(int)
    k = np.arange(TIME.n_bins)[None, :] - k0[:, None]
    wall = np.where(k >= 0, height * data.max() * np.exp(-np.maximum(k, 0) / (tail_bins / 6)),
                    0.0)
    return data + wall, k0


def test_confocal_return_found_and_zeroed_with_its_tail():
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (8, 8)))
    clean = _scene(scan)
    data, k0 = _with_return(scan, clean)
    w = find_wall_return(scan, TIME, data)
    assert w.found and w.peak_m == 0.0
    first_signal = int(np.argmax(clean.sum(0) > 0))  # the hidden point's first bin
    assert 15 <= w.start.min() and w.start.max() <= first_signal  # the tail, not the scene
    m = nj.Measurement(scan, TIME, data.astype(np.float32))
    r = nj.reconstruct(m, GRID, "bp", backprojection="voxel")
    assert r.info["wall_return"]["found"]
    keep = np.arange(TIME.n_bins)[None, :] >= w.start[:, None]
    zeroed = nj.Measurement(scan, TIME, np.where(keep, data, 0.0).astype(np.float32))
    ref = nj.reconstruct(zeroed, GRID, "bp", exclude_wall=False, backprojection="voxel")
    np.testing.assert_allclose(r.albedo, ref.albedo, rtol=1e-6)
    # a derived grid starts where the tail ends: no voxel left between the wall and the tail
    d = nj.reconstruct(m, method="bp", max_shape=(8, 8, 16))
    assert float(d.grid.lo[2]) >= 0.5 * float(w.start.min()) * float(TIME.bin_width) - 1e-6
    # the plan zeroes the same bins in every capture it is applied to
    p = nj.plan(m, GRID, "bp", backprojection="voxel")
    assert p.info["wall_return"]["found"]
    np.testing.assert_allclose(p(m), ref.albedo, rtol=1e-5, atol=1e-6 * float(ref.albedo.max()))
    brighter = m.with_data(jnp.asarray(np.where(keep, data, 10 * data), jnp.float32))
    np.testing.assert_allclose(p(brighter), p(m), rtol=1e-6)


def test_non_confocal_return_at_each_pairs_direct_path():
    pts = np.asarray(nj.Scan.grid((0, 0), 0.4, (4, 4)))
    scan = nj.Scan.exhaustive(pts[:3], pts)
    data, k0 = _with_return(scan, _scene(scan))
    w = find_wall_return(scan, TIME, data)
    assert w.found
    np.testing.assert_array_equal(w.start - k0, w.start[0] - k0[0])  # one tail, per-pair lags
    assert len(set(w.start.tolist())) > 1


def test_captures_without_a_return_are_left_alone():
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.4, (8, 8)))
    m = nj.Measurement(scan, TIME, _scene(scan).astype(np.float32))
    w = find_wall_return(scan, TIME, m.data)
    assert not w.found and not w.start.any() and "no return" in w.reason
    r = nj.reconstruct(m, GRID, "bp")
    assert not r.info["wall_return"]["found"]
    np.testing.assert_array_equal(r.albedo, nj.reconstruct(m, GRID, "bp",
                                                           exclude_wall=False).albedo)
    assert nj.reconstruct(m, GRID, "bp", exclude_wall=False).info["wall_return"] is None
    with pytest.raises(ValueError, match="exclude_wall"):
        nj.reconstruct(m, GRID, "bp", exclude_wall="yes")


@pytest.mark.data
@pytest.mark.skipif(not SU.exists(), reason="../shared/data/stanford_lct/data_s_u.mat absent")
def test_the_su_capture_as_loaded_has_its_return_found():
    # nj.load reads the raw file: the return at bin 0 and a tail the reference code zeroes
    # for 0.72 m of path (600 native bins); the valley before the letters is at ~1 m
    m = nj.load(SU)
    w = find_wall_return(m.scan, m.time, m.data)
    assert w.found and w.peak_m == 0.0
    assert 0.72 <= w.end_m <= 1.1, w.end_m
