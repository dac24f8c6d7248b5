"""Scores of a reconstructed albedo volume against the ground truth.

The depth metrics are those of the paper's Fig. 5: the estimated surface is, in every
``(x, y)`` column, the z of the brightest voxel (the maximum-intensity projection along z), and
its difference to the ground-truth depth is summarised by the mean absolute, median absolute and
root-mean-square errors over the columns where the object is. The other scores compare MIP
images (PSNR), whole volumes (normalised error), point sets (Chamfer distance) and footprints
(best-threshold IoU).

Host-side numpy/scipy; arrays may be JAX or numpy. Volumes are indexed ``[x, y, z]`` on a
:class:`~nlosjax.VolumeGrid`; lengths in metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .geometry import VolumeGrid

__all__ = [
    "mip",
    "mip_depth",
    "depth_error_map",
    "mip_depth_errors",
    "mip_psnr",
    "normalized_volume_error",
    "point_chamfer",
    "chamfer_distance",
    "threshold_points",
    "mip_iou",
    "score",
]


def _volume(albedo, grid: VolumeGrid | None = None, name="albedo"):
    a = np.asarray(albedo, np.float64)
    if a.ndim != 3:
        raise ValueError(f"{name}: expected a volume (n_x, n_y, n_z), got shape {a.shape}")
    if grid is not None:
        if not isinstance(grid, VolumeGrid):
            raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
        if a.shape != tuple(grid.shape):
            raise ValueError(f"{name}: expected shape grid.shape = {tuple(grid.shape)}, got "
                             f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _z_axis(grid: VolumeGrid):
    lo, hi = float(grid.lo[2]), float(grid.hi[2])
    n = grid.shape[2]
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


def mip(albedo, axis: int = 2) -> np.ndarray:
    """Maximum-intensity projection of a volume along ``axis`` (z by default)."""
    return _volume(albedo).max(axis=axis)


def mip_depth(albedo, grid: VolumeGrid):
    """Depth of the brightest voxel in every ``(x, y)`` column.

    Returns
    -------
    depth : (n_x, n_y) float64 array
        z (m) of the voxel centre holding the column maximum (the first one on ties).
    peak : (n_x, n_y) float64 array
        The column maximum (the MIP image).
    """
    a = _volume(albedo, grid)
    k = np.argmax(a, axis=2)
    return _z_axis(grid)[k], a.max(axis=2)


def _depth_inputs(albedo, grid, gt_depth, mask):
    a = _volume(albedo, grid)
    gt = np.asarray(gt_depth, np.float64)
    if gt.shape != a.shape[:2]:
        raise ValueError(f"gt_depth: expected one depth per (x, y) column, shape {a.shape[:2]}, "
                         f"got {gt.shape}")
    if mask is None:
        m = np.isfinite(gt)
    else:
        m = np.asarray(mask)
        if m.shape != gt.shape:
            raise ValueError(f"mask: expected shape {gt.shape}, got {m.shape}")
        if m.dtype != bool:
            if not np.all((m == 0) | (m == 1)):
                raise ValueError("mask: expected a boolean array (where the object is)")
            m = m.astype(bool)
    if not m.any():
        raise ValueError("mask: selects no column; nothing to score (is the object inside the "
                         "grid's x-y footprint?)")
    if not np.all(np.isfinite(gt[m])):
        raise ValueError("gt_depth: non-finite depth inside the mask")
    return a, gt, m


def depth_error_map(albedo, grid: VolumeGrid, gt_depth, mask=None) -> np.ndarray:
    """Signed depth error ``z_est − z_gt`` (m) per column, NaN outside the mask (Fig. 5 maps)."""
    a, gt, m = _depth_inputs(albedo, grid, gt_depth, mask)
    est, _ = mip_depth(a, grid)
    return np.where(m, est - np.where(m, gt, 0.0), np.nan)


def mip_depth_errors(albedo, grid: VolumeGrid, gt_depth, mask=None):
    """Mean absolute, median absolute and root-mean-square depth error of the MIP surface.

    Parameters
    ----------
    albedo : (n_x, n_y, n_z) array
        Reconstruction on ``grid``.
    grid : VolumeGrid
    gt_depth : (n_x, n_y) array
        Ground-truth depth (m) of the surface in each column (NaN allowed outside the mask).
    mask : (n_x, n_y) bool array, optional
        Columns where the object is; the finite entries of ``gt_depth`` when omitted.

    Returns
    -------
    (mean, median, rmse) : tuple of float
        In metres, over the masked columns.
    """
    err = np.abs(depth_error_map(albedo, grid, gt_depth, mask))
    e = err[np.isfinite(err)]
    return float(np.mean(e)), float(np.median(e)), float(np.sqrt(np.mean(e**2)))


def _image(x, name):
    a = np.asarray(x, np.float64)
    if a.ndim == 3:
        a = a.max(axis=2)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a volume (n_x, n_y, n_z) or an image (n_x, n_y), "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    a = np.maximum(a, 0.0)
    peak = a.max()
    return a / peak if peak > 0 else a


def mip_psnr(albedo, reference) -> float:
    """PSNR (dB) of the MIP image against the reference MIP, both normalised to peak 1.

    Volumes are projected along z (images are used as they are); negative values are clipped
    to zero and each image is divided by its maximum, so the score ignores the arbitrary scale
    of a reconstruction. ``10 log10(1 / MSE)``; ``inf`` for identical images.
    """
    a, r = _image(albedo, "albedo"), _image(reference, "reference")
    if a.shape != r.shape:
        raise ValueError(f"albedo, reference: MIP shapes differ, {a.shape} vs {r.shape}")
    mse = float(np.mean((a - r) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(1.0 / mse))


def normalized_volume_error(albedo, reference, scale: str = "lsq") -> float:
    """``‖s·x − r‖₂ / ‖r‖₂`` of a volume ``x`` against the reference ``r``.

    Parameters
    ----------
    scale : {"lsq", "max", "none"}
        ``"lsq"``: the least-squares scale ``s = <x, r>/<x, x>`` (scale-invariant score, at
        most 1); ``"max"``: ``s = max r / max x``; ``"none"``: ``s = 1``.
    """
    x, r = _volume(albedo), _volume(reference, name="reference")
    if x.shape != r.shape:
        raise ValueError(f"albedo, reference: shapes differ, {x.shape} vs {r.shape}")
    nr = float(np.linalg.norm(r))
    if nr == 0:
        raise ValueError("reference: is zero everywhere")
    if scale == "lsq":
        xx = float(np.vdot(x, x))
        s = float(np.vdot(x, r)) / xx if xx > 0 else 0.0
    elif scale == "max":
        s = float(r.max()) / float(x.max()) if x.max() > 0 else 0.0
    elif scale == "none":
        s = 1.0
    else:
        raise ValueError(f"scale: expected 'lsq', 'max' or 'none', got {scale!r}")
    return float(np.linalg.norm(s * x - r)) / nr


def point_chamfer(a, b):
    """Mean nearest-neighbour distances between two point sets (m).

    Returns
    -------
    (a_to_b, b_to_a) : tuple of float
        Mean over ``a`` of the distance to the nearest point of ``b``, and the reverse.
    """
    pa, pb = (np.asarray(p, np.float64) for p in (a, b))
    for name, p in (("a", pa), ("b", pb)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"{name}: expected a non-empty (n, 3) point set, got {p.shape}")
    d_ab, _ = cKDTree(pb).query(pa)
    d_ba, _ = cKDTree(pa).query(pb)
    return float(np.mean(d_ab)), float(np.mean(d_ba))


def threshold_points(albedo, grid: VolumeGrid, threshold: float = 0.5) -> np.ndarray:
    """Centres ``(n, 3)`` (m) of the voxels whose albedo is at least ``threshold·max``."""
    a = _volume(albedo, grid)
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold: expected a fraction of the maximum in (0, 1], got "
                         f"{threshold}")
    peak = a.max()
    if not peak > 0:
        raise ValueError("albedo: has no positive voxel to threshold")
    idx = np.argwhere(a >= threshold * peak)
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    return lo + (idx + 0.5) * (hi - lo) / np.asarray(grid.shape)


def chamfer_distance(albedo, grid: VolumeGrid, gt_points, threshold: float = 0.5) -> float:
    """Symmetric Chamfer distance (m) between the thresholded reconstruction and the surface.

    The reconstruction's points are the centres of the voxels at or above ``threshold`` times
    its maximum; ``gt_points`` are points on the true surface (e.g. mesh samples). Returns the
    average of the two mean nearest-neighbour distances (:func:`point_chamfer`).
    """
    a_to_b, b_to_a = point_chamfer(threshold_points(albedo, grid, threshold), gt_points)
    return 0.5 * (a_to_b + b_to_a)


def mip_iou(albedo, mask, thresholds=None):
    """Best-threshold intersection-over-union of the MIP footprint with the object mask.

    The footprint at threshold ``τ`` is where the (z-)MIP is at least ``τ·max``; the score is the
    largest IoU with ``mask`` over ``thresholds`` (0.05, 0.10, ..., 0.95 by default).

    Returns
    -------
    (iou, threshold) : tuple of float
    """
    img = _image(albedo, "albedo")
    m = np.asarray(mask, bool)
    if m.shape != img.shape:
        raise ValueError(f"mask: expected the MIP shape {img.shape}, got {m.shape}")
    if not m.any():
        raise ValueError("mask: selects no column")
    taus = np.linspace(0.05, 0.95, 19) if thresholds is None else np.asarray(thresholds, float)
    best, best_t = -1.0, float(taus[0])
    for t in taus:
        fp = img >= t
        iou = float(np.sum(fp & m)) / float(np.sum(fp | m))
        if iou > best:
            best, best_t = iou, float(t)
    return best, best_t


def score(albedo, grid: VolumeGrid, gt_depth, mask=None, *, reference=None, gt_points=None,
          threshold: float = 0.5) -> dict:
    """Every applicable score in one dict (depth errors in metres, PSNR in dB).

    Keys: ``depth_mean``, ``depth_median``, ``depth_rmse``, ``iou``, ``iou_threshold``; with a
    ``reference`` volume also ``mip_psnr`` and ``volume_error``; with ``gt_points`` also
    ``chamfer``.
    """
    mean, median, rmse = mip_depth_errors(albedo, grid, gt_depth, mask)
    m = np.isfinite(np.asarray(gt_depth, np.float64)) if mask is None else mask
    iou, tau = mip_iou(albedo, m)
    out = {"depth_mean": mean, "depth_median": median, "depth_rmse": rmse, "iou": iou,
           "iou_threshold": tau}
    if reference is not None:
        out["mip_psnr"] = mip_psnr(albedo, reference)
        out["volume_error"] = normalized_volume_error(albedo, reference)
    if gt_points is not None:
        out["chamfer"] = chamfer_distance(albedo, grid, gt_points, threshold)
    return out
