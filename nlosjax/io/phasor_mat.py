"""The phasor-field datasets' ``.mat`` layout (Liu et al., Nature 2019, "Non-line-of-sight
imaging using phasor-field virtual wave optics"), read as the ``tal`` library reads it.

Layout (MAT v5/v7 or v7.3): a top-level struct ``dataset`` with the fields

* ``data`` ``(n_t, n_s, n_l)`` with ``n_s == 1``: one SPAD point ``cameraPos`` on the wall and
  the laser scanned over ``n_l`` wall points ``laserPos``;
* ``t``: the number of time bins ``n_t`` (equal to ``data``'s first axis);
* ``deltat`` (bin width) and ``t0`` (start of bin 0), both in **metres of optical path**: tal
  uses them without a unit conversion (its times are metres), and so does this reader;
* ``laserPos`` ``(3, n_l)`` or ``(n_l, 3)``; ``laserNorm`` the same or one normal for the whole
  wall; ``laserOrigin`` the laser device position (3-vector);
* ``cameraPos`` (the SPAD's wall point) and ``cameraNormal``, 3-vectors;

and, optionally, the top-level variables ``minimalpos``, ``maximalpos`` (3-vectors, m) and
``sampling_grid_spacing`` (m): the suggested reconstruction volume, sampled at
``minimalpos : spacing : maximalpos`` (MATLAB ranges, so these are voxel CENTRES).

Conversions done by :func:`read_phasor_mat`:

* reciprocity: the scanned laser points become the sensor points and the single SPAD point the
  one laser point (light paths are the same either way round), which is how tal reads these
  files: a single-laser scan, ``n_l`` pairs, data ``(n_l, n_bins)``;
* frame: the wall (the plane of ``laserPos`` with the normal of ``laserNorm``) is rotated onto
  ``z = 0`` with its normal to ``+z`` (:func:`nlosjax.io.znlos.wall_rotation`: the file's ``+z``
  goes towards ``+y`` where it can), then moved along its normal onto ``z = 0``; the hidden scene,
  on the side the normals point to, lands at ``z > 0``;
* legs: like tal (``t_accounts_first_and_last_bounces`` with ``sensor_xyz = laserOrigin`` and
  ``laser_xyz = cameraPos``) the times are taken to include the laser's leg
  ``|laserOrigin − laserPos_i|``, which is removed from every transient, and the SPAD's leg is
  taken as zero (tal assumes it already calibrated out); ``camera_position=`` gives the SPAD's
  device position when it is not, and its leg ``|camera_position − cameraPos|`` is removed too;
* order: when the laser points form a regular lattice the pairs are made x'-major with both
  coordinates increasing (``grid_shape = (n_x, n_y)``); otherwise the file's order is kept.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import Scan, TimeAxis
from ..lattice import find_lattice
from ..measurement import Measurement
from ._common import (
    FormatError,
    conversions_join,
    dumps,
    float_array,
    float_scalar,
    leg_lengths,
    shift_bins,
)
from ._mat import load_mat
from .znlos import wall_rotation

__all__ = ["read_phasor_mat", "VARIABLE"]

VARIABLE = "dataset"

_REQUIRED = ("data", "t", "deltat", "t0", "laserPos", "laserNorm", "laserOrigin", "cameraPos",
             "cameraNormal")

# a bin narrower than this (0.1 µm of path, 0.3 fs) is no NLOS hardware: the file's times are
# almost surely seconds, which tal (and so this reader) would silently misread as metres
_MIN_BIN_M = 1e-7

# how far (m, relative to max(1 m, wall extent)) a wall point may lie off the plane given by
# laserNorm and still count as on it: loose enough for calibrated real positions, tight enough
# to refuse a wall that is not planar
_PLANE_REL = 1e-3


def _is_empty(v) -> bool:
    if isinstance(v, str):
        return v == ""
    if isinstance(v, (list, dict)):
        return len(v) == 0
    return np.asarray(v).size == 0


def _vector3(value, path, name) -> np.ndarray:
    v = float_array(value, path, name).reshape(-1)
    if v.size != 3:
        raise FormatError(path, name, f"expected a 3-vector, got {v.size} value(s) (shape "
                                      f"{np.shape(value)})")
    return v


def _points(value, path, name, n) -> np.ndarray:
    """``(3, n)`` or ``(n, 3)`` positions as ``(n, 3)``; a (3, 3) array is read as MATLAB
    columns (one point per column), as tal does."""
    a = float_array(value, path, name)
    if a.ndim == 1 and a.size == 3 and n == 1:
        a = a.reshape(1, 3)
    if a.ndim == 2 and a.shape == (3, n):
        return a.T
    if a.ndim == 2 and a.shape == (n, 3):
        return a
    raise FormatError(path, name, f"expected shape (3, {n}) or ({n}, 3) (one point per laser "
                                  f"position of data), got {a.shape}")


def _normals(value, path, name, n) -> np.ndarray:
    """Per-point normals ``(n, 3)`` (from ``(3, n)``/``(n, 3)`` or one normal), unit length."""
    a = float_array(value, path, name)
    if a.size == 3 and (a.ndim == 1 or (a.ndim == 2 and 1 in a.shape)):
        a = np.broadcast_to(a.reshape(1, 3), (n, 3))  # one normal for the whole wall
    elif a.ndim == 2 and a.shape == (3, n):  # (3, 3) too: MATLAB's one point per column
        a = a.T
    elif not (a.ndim == 2 and a.shape == (n, 3)):
        raise FormatError(path, name, f"expected shape (3, {n}), ({n}, 3) or a single 3-vector, "
                                      f"got {a.shape}")
    norm = np.linalg.norm(a, axis=1)
    if np.any(norm < 1e-9):
        raise FormatError(path, name, "contains zero-length normals")
    return a / norm[:, None]


def _wall_normal(normals, path, name) -> np.ndarray:
    mean = normals.mean(axis=0)
    if np.linalg.norm(mean) < 1e-6:
        raise FormatError(path, name, "the normals cancel out; only planar walls are supported")
    mean = mean / np.linalg.norm(mean)
    dev = float(np.max(np.linalg.norm(normals - mean, axis=1)))
    if dev > 1e-3:
        raise FormatError(path, name, f"the normals differ across the wall (by up to {dev:.3g}); "
                                      "only planar walls are supported")
    return mean


def _suggested_volume(raw, path, to_frame, R):
    """The file's suggested volume in the nlosjax frame: (meta entries, conversion step)."""
    meta, step = {}, ""
    corners = {}
    for name in ("minimalpos", "maximalpos"):
        if name in raw:
            if _is_empty(raw[name]):
                raise FormatError(path, name, "is empty")
            corners[name] = _vector3(raw[name], path, name)
    spacing = None
    if "sampling_grid_spacing" in raw:
        name = "sampling_grid_spacing"
        if _is_empty(raw[name]):
            raise FormatError(path, name, "is empty")
        s = float_array(raw[name], path, name).reshape(-1)
        if s.size not in (1, 3):
            raise FormatError(path, name, f"expected one spacing or a 3-vector (m), got {s.size} "
                                          "values")
        if np.any(s <= 0):
            raise FormatError(path, name, f"expected positive spacing(s), got {s.tolist()}")
        # a per-axis spacing follows its axis through the rotation (exact for the axis-aligned
        # walls of the datasets, a bound otherwise)
        spacing = np.repeat(s, 3) if s.size == 1 else np.abs(R) @ s
        meta["sampling_grid_spacing"] = repr(float(s[0])) if s.size == 1 else dumps(s.tolist())
    if len(corners) == 1:
        have = next(iter(corners))
        other = "maximalpos" if have == "minimalpos" else "minimalpos"
        raise FormatError(path, other, f"missing while {have} is given (the two corners of the "
                                       "suggested volume go together)")
    if not corners:
        return meta, step
    lo_f, hi_f = corners["minimalpos"], corners["maximalpos"]
    if np.any(hi_f < lo_f):
        raise FormatError(path, "maximalpos", f"is below minimalpos on some axis "
                                              f"({hi_f.tolist()} < {lo_f.tolist()})")
    # the box of centres, rotated: its bounding box in the new frame (the same box when the
    # wall is axis-aligned)
    box = np.array([[(hi_f if (k >> a) & 1 else lo_f)[a] for a in range(3)] for k in range(8)])
    q = to_frame(box)
    c_lo, c_hi = q.min(axis=0), q.max(axis=0)
    meta["minimalpos"] = dumps(c_lo.tolist())
    meta["maximalpos"] = dumps(c_hi.tolist())
    step = ("suggested volume: minimalpos/maximalpos moved into the frame (corners of the "
            f"voxel centres {np.round(c_lo, 6).tolist()} .. {np.round(c_hi, 6).tolist()} m)")
    if spacing is not None:
        # MATLAB's lo:h:hi has floor((hi - lo)/h) + 1 samples; faces half a voxel beyond them
        shape = [int(np.floor((c_hi[a] - c_lo[a]) / spacing[a] + 1e-6)) + 1 for a in range(3)]
        lo = c_lo - spacing / 2
        hi = c_lo + (np.asarray(shape) - 0.5) * spacing
        meta["suggested_grid"] = dumps({"lo": lo.tolist(), "hi": hi.tolist(), "shape": shape,
                                        "source": "phasor_mat minimalpos : sampling_grid_spacing"
                                                  " : maximalpos (voxel centres)"})
        step += f", suggested grid {shape} with faces half a spacing beyond them"
    return meta, step


def read_phasor_mat(path, *, leg_shift: str = "linear", keep_tail: bool = False,
                    camera_position=None) -> Measurement:
    """Read a phasor-field dataset ``.mat`` file (``dataset`` struct) into the nlosjax frame.

    See the module docstring for the layout and every conversion.

    Parameters
    ----------
    path : path-like
    leg_shift : {"linear", "nearest"}
        How the device-to-wall legs are removed: a fractional shift by linear interpolation
        (counts conserved) or rounded to whole bins.
    keep_tail : bool
        Keep the whole window after removing the legs (zero-filled where a pair measured
        nothing) instead of only the bins that every pair measured.
    camera_position : (3,) array-like, optional
        The SPAD device position (m, in the FILE's coordinates), when the file's times include
        its leg to ``cameraPos``; that leg ``|camera_position − cameraPos|`` is then removed
        too. By default it is taken as zero, as tal does.

    Returns
    -------
    Measurement
        ``Scan.single_laser``: the laser at the file's ``cameraPos`` and ``n_l`` sensors at its
        ``laserPos`` (reciprocity), in the frame with the wall on ``z = 0``; data
        ``(n_l, n_bins)``; ``TimeAxis(t0, deltat, n_bins)`` in metres of path without the legs.
        ``grid_shape = (n_x, n_y)`` (pairs x-major) when the points form a lattice, else
        ``None`` (the file's order). ``metadata``: ``format = "phasor_mat"``,
        ``source_file``, ``conversions``, ``file_to_frame`` (JSON ``{"rotation", "translation"}``:
        ``x' = rotation · x + translation``), and, when the file has them, the suggested volume
        (``minimalpos``, ``maximalpos``, ``sampling_grid_spacing`` in the frame, and
        ``suggested_grid`` for :func:`nlosjax.io.suggested_grid`).

    Raises
    ------
    FormatError
        Naming the field: ``dataset`` missing or not a struct; a field missing or empty;
        ``n_s != 1``; ``t`` not ``n_t``; positions or normals of the wrong shape; non-finite
        values; ``deltat <= 0`` (or so small that it must be seconds); a non-planar wall;
        legs longer than the time window; a bad keyword.
    """
    path = Path(path)
    if leg_shift not in ("linear", "nearest"):
        raise FormatError(path, "leg_shift", f"expected 'linear' or 'nearest', got {leg_shift!r}")
    raw = load_mat(path)
    if VARIABLE not in raw:
        raise FormatError(path, VARIABLE, f"missing (the file has: "
                                          f"{', '.join(sorted(raw)) or 'nothing'})")
    s = raw[VARIABLE]
    if not isinstance(s, dict):
        got = "a struct or cell array" if isinstance(s, list) else type(s).__name__
        raise FormatError(path, VARIABLE, f"expected a 1x1 struct, got {got}")
    for name in _REQUIRED:
        if name not in s:
            raise FormatError(path, f"{VARIABLE}.{name}", f"missing (the struct has: "
                                                          f"{', '.join(sorted(s)) or 'nothing'})")
        if _is_empty(s[name]):
            raise FormatError(path, f"{VARIABLE}.{name}", "is empty")

    def fld(name):
        return f"{VARIABLE}.{name}"

    data = float_array(s["data"], path, fld("data"), keep_float=True)
    if data.ndim != 3:
        raise FormatError(path, fld("data"), f"expected (n_t, n_s, n_l) = (time, SPAD points, "
                                             f"laser points), got shape {data.shape}")
    n_t, n_s, n_l = data.shape
    if n_s != 1:
        raise FormatError(path, fld("data"), f"expected one SPAD point (n_s = 1 in (n_t, n_s, "
                                             f"n_l)), got n_s = {n_s} (shape {data.shape})")
    t_arr = float_array(s["t"], path, fld("t"))
    if t_arr.size != 1 or float(t_arr.reshape(-1)[0]) != n_t:
        got = (f"{float(t_arr.reshape(-1)[0]):g}" if t_arr.size == 1
               else f"an array of shape {t_arr.shape}")
        raise FormatError(path, fld("t"), f"expected the number of time bins, n_t = {n_t} "
                                          f"(data's first axis), got {got}")
    dt = float_scalar(s["deltat"], path, fld("deltat"), positive=True)
    if dt < _MIN_BIN_M:
        raise FormatError(path, fld("deltat"), f"is {dt!r}: read as metres of path (as tal does) "
                                               f"that is a bin under {_MIN_BIN_M} m; the file's "
                                               "times look like seconds (multiply deltat and t0 "
                                               "by c)")
    t0 = float_scalar(s["t0"], path, fld("t0"))

    las = _points(s["laserPos"], path, fld("laserPos"), n_l)
    las_n = _normals(s["laserNorm"], path, fld("laserNorm"), n_l)
    las_dev = _vector3(s["laserOrigin"], path, fld("laserOrigin"))
    cam = _vector3(s["cameraPos"], path, fld("cameraPos"))
    cam_n = _vector3(s["cameraNormal"], path, fld("cameraNormal"))
    if np.linalg.norm(cam_n) < 1e-9:
        raise FormatError(path, fld("cameraNormal"), "is a zero-length normal")
    cam_n = cam_n / np.linalg.norm(cam_n)
    cam_dev = None
    if camera_position is not None:
        cam_dev = _vector3(camera_position, path, "camera_position")

    normal = _wall_normal(las_n, path, fld("laserNorm"))
    R = wall_rotation(normal)
    offset = float(np.mean(las @ normal))
    shift_vec = -(R @ (offset * normal))  # moves the wall plane onto z = 0

    def to_frame(p):
        return np.asarray(p, np.float64) @ R.T + shift_vec

    las_f = to_frame(las)
    cam_f = to_frame(cam[None])[0]
    extent = float(np.ptp(las_f[:, :2])) if n_l > 1 else 0.0
    tol = _PLANE_REL * max(1.0, extent)
    off = float(np.max(np.abs(las_f[:, 2])))
    if off > tol:
        raise FormatError(path, fld("laserPos"), f"the wall is not planar: the points lie up to "
                                                 f"{off:.3g} m off the plane of their normals "
                                                 f"(laserNorm {np.round(normal, 6).tolist()}; "
                                                 f"tolerance {tol:.3g} m)")
    if abs(cam_f[2]) > tol:
        raise FormatError(path, fld("cameraPos"), f"lies {cam_f[2]:.3g} m off the wall plane of "
                                                  "laserPos (it is the SPAD's point on the wall)")
    # rounding-level offsets (float32 files) are snapped onto the plane; larger ones, within
    # the tolerance, are kept: the wall is then "near" z = 0 as CONVENTIONS allows
    eps = 1e-6 * max(1.0, float(np.max(np.abs(las))))
    snapped = off <= eps
    if snapped:
        las_f[:, 2] = 0.0
    if abs(cam_f[2]) <= eps:
        cam_f[2] = 0.0
    las_nf = las_n @ R.T
    cam_nf = cam_n @ R.T
    if cam_nf[2] <= 0:
        raise FormatError(path, fld("cameraNormal"), f"points away from the hidden scene (the "
                                                     "side laserNorm points to): "
                                                     f"{cam_n.tolist()} vs "
                                                     f"{np.round(normal, 6).tolist()}")

    steps = [f"time: deltat = {dt!r}, t0 = {t0!r} read as metres of optical path (tal's units, "
             "no conversion), t0 the start of bin 0",
             f"reciprocity: the {n_l} laser points (laserPos) are the sensors, the SPAD point "
             "(cameraPos) the one laser",
             f"frame: rotated the wall (laserNorm {np.round(normal, 6).tolist()}) onto z = 0, "
             f"normal to +z (x' = R x + t, rows of R: {np.round(R, 6).tolist()}, "
             f"t = {np.round(shift_vec, 6).tolist()})"
             + ("" if snapped else f"; wall points kept up to {off:.3g} m off z = 0")]

    d2 = data[:, 0, :].T  # (n_l, n_t), the file's order
    # lattice on the in-plane coordinates: a near-planar wall keeps its grid
    lat = find_lattice(np.concatenate([las_f[:, :2], np.zeros((n_l, 1))], axis=1))
    if lat is not None:
        perm = np.asarray(lat.order)
        grid_shape = tuple(int(v) for v in lat.shape)
        steps.append(f"order: the laser points form a {grid_shape[0]} x {grid_shape[1]} lattice;"
                     " pairs made x'-major, both coordinates increasing")
    else:
        perm = np.arange(n_l)
        grid_shape = None
        steps.append("order: the laser points are no lattice; the file's order is kept")
    d2, las, las_f, las_nf = d2[perm], las[perm], las_f[perm], las_nf[perm]

    las_legs = leg_lengths(las_dev, las)
    cam_leg = 0.0 if cam_dev is None else float(leg_lengths(cam_dev, cam[None])[0])
    legs = las_legs + cam_leg
    shifts = legs / dt
    n_keep = n_t - int(np.ceil(float(shifts.max())))
    if n_keep <= 0:
        culprit = ("camera_position" if cam_dev is not None and cam_leg / dt >= n_t
                   else fld("laserOrigin"))
        raise FormatError(path, culprit, f"the device-to-wall legs (up to {legs.max():.4g} m, "
                                         f"{shifts.max():.4g} bins of deltat = {dt!r} m) exceed "
                                         f"the time window of {n_t} bins")
    out = shift_bins(d2, shifts, method=leg_shift)
    if not keep_tail:
        out = out[:, :n_keep]
    else:
        n_keep = n_t
    steps.append(f"legs: removed |laserOrigin - laserPos| ({las_legs.min():.4g}.."
                 f"{las_legs.max():.4g} m) "
                 + ("and |camera_position - cameraPos| "
                    f"({cam_leg:.4g} m)" if cam_dev is not None else
                    "(the SPAD leg taken as zero, as tal does)")
                 + f" by a {leg_shift} shift"
                 + ("" if keep_tail else f"; kept the {n_keep} bins every pair measured"))

    vol_meta, vol_step = _suggested_volume(raw, path, to_frame, R)
    steps.append(vol_step)
    scan = Scan.single_laser(cam_f, las_f, laser_normal=cam_nf, sensor_normals=las_nf,
                             grid_shape=grid_shape)
    meta = {"format": "phasor_mat", "source_file": str(path),
            "file_to_frame": dumps({"rotation": R.tolist(), "translation": shift_vec.tolist()}),
            "conversions": conversions_join(*steps), **vol_meta}
    return Measurement(scan, TimeAxis(t0, dt, n_keep), out, meta)
