"""nlosjax.metrics against hand-computed small cases."""

from __future__ import annotations

import numpy as np
import pytest

import nlosjax as nj
from nlosjax import metrics as M

# voxel-centre depths (≤ 0.6 m) are float32: each is off its decimal value by ≤ 0.3 eps32 m;
# errors and distances built from a few of them are exact to DEPTH32
DEPTH32 = 2 * float(np.finfo(np.float32).eps)


def _grid():
    # 2 × 2 columns, 4 depth voxels of 0.1 m: centres z = 0.25, 0.35, 0.45, 0.55
    return nj.VolumeGrid([0.0, 0.0, 0.2], [0.2, 0.2, 0.6], (2, 2, 4))


def test_mip_depth_errors_by_hand():
    g = _grid()
    a = np.zeros((2, 2, 4))
    a[0, 0, 1] = 5.0  # z = 0.35
    a[0, 1, 3] = 2.0  # z = 0.55
    a[1, 0, 0] = 1.0  # z = 0.25
    a[1, 1, 2] = 9.0  # z = 0.45
    a[1, 1, 0] = 3.0  # not the brightest: ignored
    gt = np.array([[0.33, 0.40], [0.25, np.nan]])
    mask = np.array([[True, True], [True, False]])
    # errors |0.35-0.33|, |0.55-0.40|, |0.25-0.25| = 0.02, 0.15, 0.00
    mean, median, rmse = M.mip_depth_errors(a, g, gt, mask)
    np.testing.assert_allclose(mean, (0.02 + 0.15 + 0.0) / 3, rtol=0, atol=DEPTH32)
    np.testing.assert_allclose(median, 0.02, rtol=0, atol=DEPTH32)
    np.testing.assert_allclose(rmse, np.sqrt((0.02**2 + 0.15**2) / 3), rtol=0, atol=DEPTH32)
    # the mask defaults to the finite ground truth
    np.testing.assert_allclose(M.mip_depth_errors(a, g, gt, None), (mean, median, rmse))
    err = M.depth_error_map(a, g, gt, mask)
    np.testing.assert_allclose(err[~np.isnan(err)], [0.02, 0.15, 0.0], atol=DEPTH32)
    assert np.isnan(err[1, 1])
    depth, peak = M.mip_depth(a, g)
    np.testing.assert_allclose(depth, [[0.35, 0.55], [0.25, 0.45]])
    np.testing.assert_allclose(peak, [[5, 2], [1, 9]])
    # ties go to the voxel nearest the wall; a jax array is accepted
    b = np.ones((2, 2, 4))
    assert np.allclose(M.mip_depth(b, g)[0], 0.25)
    import jax.numpy as jnp

    np.testing.assert_allclose(M.mip_depth_errors(jnp.asarray(a), g, gt, mask),
                               (mean, median, rmse))


def test_mip_depth_errors_errors():
    g = _grid()
    a = np.zeros((2, 2, 4))
    with pytest.raises(ValueError, match="grid.shape"):
        M.mip_depth_errors(np.zeros((2, 2, 3)), g, np.zeros((2, 2)), np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="one depth per"):
        M.mip_depth_errors(a, g, np.zeros((3, 2)), np.ones((3, 2), bool))
    with pytest.raises(ValueError, match="selects no column"):
        M.mip_depth_errors(a, g, np.zeros((2, 2)), np.zeros((2, 2), bool))
    with pytest.raises(ValueError, match="non-finite depth inside"):
        M.mip_depth_errors(a, g, np.full((2, 2), np.nan), np.ones((2, 2), bool))


def test_mip_psnr_by_hand():
    ref = np.zeros((2, 2, 3))
    ref[0, 0, 1] = 4.0
    ref[1, 1, 2] = 2.0  # MIP normalised: [[1, 0], [0, 0.5]]
    est = np.zeros((2, 2, 3))
    est[0, 0, 0] = 10.0
    est[1, 1, 0] = 10.0  # MIP normalised: [[1, 0], [0, 1]]
    # MSE = 0.5² / 4 = 0.0625 → PSNR = 10 log10(16)
    np.testing.assert_allclose(M.mip_psnr(est, ref), 10 * np.log10(16), rtol=1e-12)
    assert M.mip_psnr(3 * ref, ref) == float("inf")  # scale-invariant
    # negative values are clipped before normalising
    neg = ref.copy()
    neg[0, 1, 0] = -7.0
    assert M.mip_psnr(neg, ref) == float("inf")
    with pytest.raises(ValueError, match="shapes differ"):
        M.mip_psnr(np.zeros((3, 3)), ref)


def test_normalized_volume_error():
    rng = np.random.default_rng(0)
    r = rng.random((3, 4, 5))
    assert M.normalized_volume_error(2.5 * r, r) < 1e-12
    np.testing.assert_allclose(M.normalized_volume_error(2.5 * r, r, scale="none"), 1.5)
    np.testing.assert_allclose(M.normalized_volume_error(2.5 * r, r, scale="max"), 0.0, atol=1e-12)
    # an orthogonal volume cannot be scaled onto the reference: error 1
    x = np.zeros((3, 4, 5))
    y = np.zeros((3, 4, 5))
    x[0, 0, 0], y[1, 1, 1] = 1.0, 1.0
    np.testing.assert_allclose(M.normalized_volume_error(x, y), 1.0)
    # hand case: x = (1, 1), r = (1, 0): s = 1/2, ‖(−½, ½)‖ / 1 = 1/√2
    x2 = np.zeros((1, 1, 2))
    x2[..., :] = 1.0
    r2 = np.zeros((1, 1, 2))
    r2[0, 0, 0] = 1.0
    np.testing.assert_allclose(M.normalized_volume_error(x2, r2), 1 / np.sqrt(2), rtol=1e-12)
    with pytest.raises(ValueError, match="scale"):
        M.normalized_volume_error(x, y, scale="mean")


def test_chamfer_by_hand():
    a = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0, 0.5]])
    ab, ba = M.point_chamfer(a, b)
    np.testing.assert_allclose(ab, (0.5 + np.sqrt(1.25)) / 2)
    np.testing.assert_allclose(ba, 0.5)
    g = _grid()
    vol = np.zeros(g.shape)
    vol[0, 0, 1] = 1.0
    vol[1, 1, 2] = 0.6
    vol[1, 0, 3] = 0.4  # below half the maximum: not a point
    pts = M.threshold_points(vol, g, 0.5)
    np.testing.assert_allclose(sorted(map(tuple, pts)), [(0.05, 0.05, 0.35), (0.15, 0.15, 0.45)])
    gt = np.array([[0.05, 0.05, 0.35], [0.15, 0.15, 0.35]])
    # rec→gt: 0 and 0.1; gt→rec: 0 and 0.1 → symmetric mean 0.05
    np.testing.assert_allclose(M.chamfer_distance(vol, g, gt, 0.5), 0.05, rtol=0, atol=DEPTH32)
    with pytest.raises(ValueError, match="no positive voxel"):
        M.threshold_points(np.zeros(g.shape), g)


def test_mip_iou_by_hand():
    img = np.array([[1.0, 0.8, 0.0], [0.3, 0.0, 0.0]])
    mask = np.array([[True, True, False], [False, False, True]])
    # τ ≤ 0.3: footprint {00, 01, 10} → IoU 2/4; 0.3 < τ ≤ 0.8: {00, 01} → 2/3; above: 1/3
    iou, tau = M.mip_iou(img, mask)
    np.testing.assert_allclose(iou, 2 / 3)
    assert 0.3 < tau <= 0.8
    np.testing.assert_allclose(M.mip_iou(img, mask, thresholds=[0.1])[0], 0.5)
    vol = np.zeros((2, 3, 2))
    vol[..., 1] = img
    np.testing.assert_allclose(M.mip_iou(vol, mask)[0], 2 / 3)


def test_score_collects_everything():
    g = _grid()
    a = np.zeros(g.shape)
    a[0, 0, 1] = 1.0
    a[1, 1, 1] = 1.0
    gt = np.array([[0.35, np.nan], [np.nan, 0.35]])
    out = M.score(a, g, gt, reference=a, gt_points=M.threshold_points(a, g))
    assert out["depth_mean"] <= DEPTH32 and out["depth_rmse"] <= DEPTH32
    assert out["iou"] == 1.0 and out["mip_psnr"] == float("inf")
    assert out["volume_error"] < 1e-12 and out["chamfer"] == 0.0
