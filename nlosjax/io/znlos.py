"""Zaragoza NLOS dataset (ZNLOS) HDF5 renders (graphics.unizar.es/nlos_dataset).

Fields: ``data`` with the time axis first and the bounce channel second: ``(t, bounce, n_b,
n_a)`` for confocal renders and ``(t, bounce, s_b, s_a, l_b, l_a)`` for 5D ones (MATLAB reads
them reversed: ``nonconfocal_reconstruction.m`` of the f-k code says "laser_x, laser_y,
cam_x, cam_y, bounces, time"), so the LAST axis of each grid pair is the first wall
coordinate; ``cameraGridPositions`` / ``laserGridPositions`` (and ``*Normals``) ``(3, n)``
with that first coordinate varying fastest; ``cameraPosition`` / ``laserPosition`` the device
positions; ``deltaT`` and ``t0`` in metres of path; ``isConfocal``. Channel 0 of the
bounce axis is empty in the dataset's renders and channel 1 holds the three-bounce signal
(laser → wall → hidden scene → wall → camera) that NLOS methods model.

Conversions done by :func:`read_znlos`:

* frame: the wall (a plane ``y = 0`` with normals ``(0, −1, 0)`` in the dataset) is rotated
  onto ``z = 0`` with its normal to ``+z``: ``x' = x, y' = z, z' = −y`` for that wall (a
  proper rotation; in general the one that takes the wall normal to ``+z`` and the dataset's
  up axis ``+z`` to ``+y``), so the hidden object at ``y = −0.5`` lands at ``z' = +0.5``;
* legs: times include the device-to-wall legs; each transient is moved
  ``(|laserPosition − l| + |cameraPosition − s|) / deltaT`` bins earlier and the window is cut
  to the bins that every pair measured;
* order: pairs are made x'-major (``grid_shape = (n_x, n_y)``; 5D: laser-major).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import Scan, TimeAxis
from ..measurement import Measurement
from ._common import (
    FormatError,
    check_grid_points,
    conversions_join,
    float_array,
    float_scalar,
    leg_lengths,
    shift_bins,
)
from .tal import _get, _open

__all__ = ["read_znlos", "wall_rotation"]


def wall_rotation(normal, up=(0.0, 0.0, 1.0)):
    """Rotation matrix R (rows = new axes) taking ``normal`` to +z and ``up`` towards +y."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    u = np.asarray(up, np.float64)
    u = u - n * (u @ n)
    if np.linalg.norm(u) < 1e-6:  # wall facing up or down: use the dataset's y as "up"
        u = np.array([0.0, 1.0, 0.0]) - n * n[1]
    u = u / np.linalg.norm(u)
    x = np.cross(u, n)
    return np.stack([x, u, n])


def _grid(raw, name, path, n_pts):
    g = float_array(raw[name], path, name)
    if g.ndim != 2 or 3 not in g.shape:
        raise FormatError(path, name, f"expected (3, n) positions, got shape {g.shape}")
    g = g if g.shape[0] == 3 and g.shape[1] != 3 else (g.T if g.shape[1] == 3 and
                                                         g.shape[0] != 3 else g)
    if g.shape != (3, n_pts):
        raise FormatError(path, name, f"expected shape (3, {n_pts}) to match data, got "
                                      f"{g.shape}")
    return g.T


def read_znlos(path, *, channel=1, leg_shift: str = "linear",
               keep_tail: bool = False) -> Measurement:
    """Read a ZNLOS HDF5 render into the nlosjax frame (module docstring).

    Parameters
    ----------
    path : path-like
    channel : int, sequence of int, or "all"
        Bounce channel(s) of ``data`` to keep (summed when several): 1 is the three-bounce
        signal; ``"all"`` sums every channel.
    leg_shift : {"linear", "nearest"}
        How the device-to-wall legs are removed: fractional shift by linear interpolation
        (counts conserved) or rounded to whole bins.
    keep_tail : bool
        Keep the whole window after removing the legs (zero-filled where a pair measured
        nothing) instead of the bins every pair measured.

    Returns
    -------
    Measurement
    """
    path = Path(path)
    import h5py

    with _open(path) as f:
        raw = {k: _get(f, k, path, required=False) for k in f.keys() if k != "data"}
        if "data" not in f or not isinstance(f["data"], h5py.Dataset):
            raise FormatError(path, "data", f"missing (the file has: {', '.join(sorted(f))})")
        ds = f["data"]
        if ds.ndim not in (4, 6):
            raise FormatError(path, "data", f"expected (t, bounce, y, x) or (t, bounce, s_y, "
                                            f"s_x, l_y, l_x), got shape {ds.shape}")
        n_t, n_ch = ds.shape[:2]
        chans = _channels(path, channel, n_ch)
        try:
            # only the chosen channels are read: a render holds 6
            parts = [ds[:, c] for c in chans]
        except Exception as exc:
            raise FormatError(path, "data", f"could not read ({type(exc).__name__}: {exc})"
                              ) from exc
        ndim = ds.ndim
    for name in ("deltaT", "cameraGridPositions", "laserGridPositions", "cameraPosition",
                 "laserPosition"):
        if raw.get(name) is None:
            raise FormatError(path, name, "missing" if name not in raw else "is empty")
    d = sum(float_array(p_, path, "data", keep_float=True) for p_ in parts)
    dt = float_scalar(raw["deltaT"], path, "deltaT", positive=True)
    t0 = 0.0 if raw.get("t0") is None else float_scalar(raw["t0"], path, "t0")
    confocal_flag = None
    if raw.get("isConfocal") is not None:
        confocal_flag = bool(float_scalar(raw["isConfocal"], path, "isConfocal"))
    if confocal_flag is not None and confocal_flag != (ndim == 4):
        raise FormatError(path, "isConfocal", f"is {int(confocal_flag)} but data has "
                                              f"{ndim} dimensions")

    cam_dev = float_array(raw["cameraPosition"], path, "cameraPosition").reshape(-1)
    las_dev = float_array(raw["laserPosition"], path, "laserPosition").reshape(-1)
    for name, v in (("cameraPosition", cam_dev), ("laserPosition", las_dev)):
        if v.size != 3:
            raise FormatError(path, name, f"expected a 3-vector, got {v.size} values")

    if ndim == 4:
        n_b, n_a = d.shape[1:]
        n_pts = n_a * n_b
        cam = _grid(raw, "cameraGridPositions", path, n_pts)
        las = _grid(raw, "laserGridPositions", path, n_pts)
    else:
        s_b, s_a, l_b, l_a = d.shape[1:]
        cam = _grid(raw, "cameraGridPositions", path, s_a * s_b)
        las = _grid(raw, "laserGridPositions", path, l_a * l_b)
    normals = raw.get("cameraGridNormals")
    normal = _wall_normal(path, normals, cam.shape[0])

    R = wall_rotation(normal)
    offset = float(np.mean(cam @ normal))
    plane = -(R @ (offset * normal))  # moves the wall plane to z = 0

    def to_frame(p):
        q = p @ R.T + plane
        if np.max(np.abs(q[:, 2])) > 1e-4 * max(1.0, float(np.ptp(q[:, :2]))):
            raise FormatError(path, "cameraGridPositions", "the wall is not planar (points "
                                                           "lie off the plane by "
                                                           f"{np.max(np.abs(q[:, 2])):.3g} m)")
        q[:, 2] = 0.0
        return q

    steps = [f"channel {chans} of {n_ch} bounce channels" + (" (summed)" if len(chans) > 1 else
                                                               ""),
             f"frame: rotated the wall (normal {np.round(normal, 6).tolist()}) onto z = 0, "
             f"normal to +z (rows of R: {np.round(R, 6).tolist()})"]
    if ndim == 4:
        order = check_grid_points(_planar(cam, R).reshape(n_b, n_a, 3), path,
                                  "cameraGridPositions")
        # positions index p = i_b * n_a + i_a (first coordinate fastest), like data's axes
        if order == (1, 0):
            # x' varies along the last axis: transpose to x'-major pairs
            perm = np.arange(n_pts).reshape(n_b, n_a).T.ravel()
            grid_shape = (n_a, n_b)
        elif order == (0, 1):
            perm = np.arange(n_pts)
            grid_shape = (n_b, n_a)
        else:
            perm, grid_shape = np.arange(n_pts), None
        d2 = d.reshape(n_t, n_pts).T[perm]
        cam, las = cam[perm], las[perm]
        legs = leg_lengths(las_dev, las) + leg_lengths(cam_dev, cam)
        lmax = float(np.max(np.linalg.norm(cam - las, axis=-1)))
        steps.append(f"pairs x'-major, grid {grid_shape}; confocal scan on the camera points "
                     f"(laser points differ by at most {lmax:.3g} m)")
        scan = Scan.confocal(to_frame(cam), grid_shape=grid_shape)
    else:
        # (t, s_b, s_a, l_b, l_a) -> (t, l_a, l_b, s_a, s_b): laser-major, first coordinate
        # as the grid's first axis
        d5 = d.transpose(0, 4, 3, 2, 1)
        cam = cam.reshape(s_b, s_a, 3).transpose(1, 0, 2).reshape(-1, 3)
        las = las.reshape(l_b, l_a, 3).transpose(1, 0, 2).reshape(-1, 3)
        d2 = d5.reshape(n_t, -1).T
        legs = (leg_lengths(las_dev, las)[:, None] + leg_lengths(cam_dev, cam)[None, :]).ravel()
        grid_shape = (l_a, l_b, s_a, s_b)
        steps.append(f"pairs laser-major, grid {grid_shape}")
        scan = Scan.exhaustive(to_frame(las), to_frame(cam), grid_shape=grid_shape)

    if leg_shift not in ("linear", "nearest"):
        raise FormatError(path, "leg_shift", f"expected 'linear' or 'nearest', got {leg_shift!r}")
    shifts = legs / dt
    out = shift_bins(d2, shifts, method=leg_shift)
    n_keep = n_t
    if not keep_tail:
        n_keep = n_t - int(np.ceil(shifts.max()))
        if n_keep <= 0:
            raise FormatError(path, "deltaT", "the device-to-wall legs exceed the time window")
        out = out[:, :n_keep]
    steps.append(f"removed device-to-wall legs ({leg_shift} shift of {legs.min():.4g}.."
                 f"{legs.max():.4g} m of path)"
                 + ("" if keep_tail else f", kept the {n_keep} bins every pair measured"))
    meta = {"format": "znlos", "source_file": str(path), "channel": str(chans),
            "conversions": conversions_join(
                f"time: deltaT = {dt!r} m, t0 = {t0!r} m read as the start of bin 0", *steps)}
    return Measurement(scan, TimeAxis(t0, dt, n_keep), out, meta)


def _channels(path, channel, n_ch):
    """The list of bounce channels asked for, checked against the file's ``n_ch``."""
    if isinstance(channel, str):
        if channel != "all":
            raise FormatError(path, "channel", f"expected an index, a list or 'all', got "
                                               f"{channel!r}")
        return list(range(n_ch))
    chans = [channel] if np.ndim(channel) == 0 else list(channel)
    if not chans or not all(isinstance(c, (int, np.integer)) and not isinstance(c, bool)
                            and 0 <= c < n_ch for c in chans):
        raise FormatError(path, "channel", f"expected indices in [0, {n_ch}), got {channel!r}")
    return chans


def _planar(p, R):
    return p @ R.T


def _wall_normal(path, normals, n_pts):
    """The (single) wall normal of the file, checked to be the same at every point."""
    if normals is None:
        raise FormatError(path, "cameraGridNormals", "missing; it gives the wall's orientation")
    n = float_array(normals, path, "cameraGridNormals")
    if n.shape == (n_pts, 3) and n_pts != 3:
        n = n.T
    if n.shape != (3, n_pts):
        raise FormatError(path, "cameraGridNormals", f"expected shape (3, {n_pts}), got "
                                                     f"{n.shape}")
    norm = np.linalg.norm(n, axis=0)
    if np.any(norm < 1e-6):
        raise FormatError(path, "cameraGridNormals", "contains zero-length normals")
    n = n / norm
    mean = n.mean(axis=1)
    mean /= np.linalg.norm(mean)
    if np.max(np.linalg.norm(n - mean[:, None], axis=0)) > 1e-3:
        raise FormatError(path, "cameraGridNormals", "the normals differ across the wall; only "
                                                     "planar walls are supported")
    return mean
