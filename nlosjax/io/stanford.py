"""Stanford confocal captures: LCT (O'Toole et al. 2018) and f-k migration (Lindell et al. 2019).

**LCT** (``cnlos_reconstruction.m`` of the LCT code): ``rect_data`` ``(N, N, M)`` photon counts,
axes ``(x, y, t)``; ``width`` is the HALF width of the scanned square, the scan points are
``linspace(-width, width, N)`` on both axes; native bins of 4 ps (not stored in the file);
rectified (the direct wall return is at bin 0). The reference code bins 4x to 16 ps
(``K = 2`` halvings) and zeroes the first 600 native bins (the direct return):
``read_stanford_lct(path, **LCT_REFERENCE)`` does the same.

**f-k** (``cnlos_reconstruction.m`` / ``demo.m`` of github.com/computational-imaging/nlos-fk):
``meas`` ``(N_y, N_x, M)`` (``demo.m``: "y, x, t"; a 4-D ``(frames, N_y, N_x, M)`` for the
interactive captures), 32 ps bins, a 2 m x 2 m planar wall (``wall_size = 2``, points
``linspace(-1, 1, N)``), NOT rectified: the calibration file ``tof.mat`` holds ``tofgrid``
``(N_y, N_x)``, the delay in picoseconds to each scan point; the reference code moves each
transient ``floor(tofgrid / 32)`` bins earlier (so that t = 0 is the wall) and keeps the first
512 bins.

Both are read as confocal scans on the wall ``z = 0`` with ``grid_shape = (N_x, N_y)``,
x-major, and index ``i`` along an axis at coordinate ``linspace(-w, w, N)[i]``, as the reference
code labels its axes. The formats do not record which way those axes point in the room: on
``data_s_u.mat`` the FBP in this frame puts the "S" at x ~ +0.05 m, 0.6 m from the wall, and the
"U" at x ~ -0.15 m, 1.0 m away and upside down when plotted with x to the right and y up; the
LCT reference display (x reversed, y downwards, i.e. the same image turned by 180 degrees)
reads "SU".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import Scan, TimeAxis
from ..measurement import Measurement
from ._common import (
    FormatError,
    conversions_join,
    field,
    float_array,
    float_scalar,
    ps_to_m,
    shift_bins,
)
from ._mat import load_mat

__all__ = ["read_stanford_lct", "read_stanford_fk", "LCT_REFERENCE", "FK_REFERENCE"]

LCT_REFERENCE = {"bin_factor": 4, "zero_bins": 600}
"""The LCT reference preprocessing: 4x temporal binning (4 -> 16 ps), first 600 native bins
zeroed (the direct return)."""

FK_REFERENCE = {"shift": "floor", "crop": 512}
"""The f-k reference preprocessing: integer (floor) tofgrid shifts, first 512 bins kept."""


def _points(n_x, n_y, half_x, half_y):
    xs = np.linspace(-half_x, half_x, n_x)
    ys = np.linspace(-half_y, half_y, n_y)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=-1)


def _bin_and_zero(path, data, n_t, bin_factor, zero_bins):
    """Zero the first ``zero_bins`` native bins, then sum groups of ``bin_factor`` bins."""
    if isinstance(bin_factor, bool) or not isinstance(bin_factor, (int, np.integer)) or \
            bin_factor < 1:
        raise FormatError(path, "bin_factor", f"expected a positive integer, got {bin_factor!r}")
    if isinstance(zero_bins, bool) or not isinstance(zero_bins, (int, np.integer)) or \
            not 0 <= zero_bins <= n_t:
        raise FormatError(path, "zero_bins", f"expected an integer in [0, {n_t}], got "
                                             f"{zero_bins!r}")
    steps = []
    if zero_bins:
        data = data.copy()
        data[:, :zero_bins] = 0
        steps.append(f"zeroed the first {zero_bins} native bins (direct return)")
    if bin_factor > 1:
        n_keep = (n_t // bin_factor) * bin_factor
        if n_keep == 0:
            raise FormatError(path, "bin_factor", f"{bin_factor} exceeds the {n_t} time bins")
        data = data[:, :n_keep].reshape(data.shape[0], n_keep // bin_factor, bin_factor).sum(-1)
        steps.append(f"summed {bin_factor} bins into one"
                     + (f" (dropped the last {n_t - n_keep})" if n_keep < n_t else ""))
    return data, steps


def read_stanford_lct(path, *, bin_width_ps: float = 4.0, width: float | None = None,
                      bin_factor: int = 1, zero_bins: int = 0,
                      variable: str = "rect_data") -> Measurement:
    """Read a Stanford LCT capture (``rect_data``, ``width``), MAT v5/v7 or v7.3.

    Parameters
    ----------
    path : path-like
    bin_width_ps : float
        Native bin width in picoseconds (4 ps for the LCT SPAD; not stored in the file).
    width : float, optional
        Half width (m) of the scanned square; read from the file's ``width`` when omitted.
    bin_factor : int
        Sum this many native bins into one (the reference code uses 4: 16 ps bins).
    zero_bins : int
        Zero this many leading NATIVE bins before binning (the reference code zeroes 600,
        the direct wall return).
    variable : str
        Name of the data variable.

    Returns
    -------
    Measurement
        Confocal, ``grid_shape = (N, N)`` x-major, points ``linspace(-width, width, N)``;
        ``t0 = 0``, ``bin_width = bin_factor · bin_width_ps · c``.
    """
    path = Path(path)
    v = load_mat(path)
    data = float_array(field(v, variable, path), path, variable, ndim=3)
    if width is None:
        width = float_scalar(field(v, "width", path), path, "width", positive=True)
    else:
        width = float_scalar(width, path, "width", positive=True)
    bw = ps_to_m(float_scalar(bin_width_ps, path, "bin_width_ps", positive=True))
    n_x, n_y, n_t = data.shape
    d, steps = _bin_and_zero(path, data.reshape(n_x * n_y, n_t), n_t, bin_factor, zero_bins)
    scan = Scan.confocal(_points(n_x, n_y, width, width), grid_shape=(n_x, n_y))
    time = TimeAxis(0.0, bw * bin_factor, d.shape[1])
    meta = {"format": "stanford_lct", "source_file": str(path), "width_half_m": repr(width),
            "bin_width_ps": repr(float(bin_width_ps) * bin_factor),
            "conversions": conversions_join(
                f"time: {bin_width_ps} ps bins x c = {bw!r} m of path (bin width not stored in "
                "the file)", "points: linspace(-width, width, N) with width the half width",
                *steps)}
    return Measurement(scan, time, d, meta)


def _tofgrid_from(tofgrid, path):
    """``tofgrid`` given as an array (ps) or the path of a ``tof.mat``."""
    if isinstance(tofgrid, (str, Path)):
        tpath = Path(tofgrid)
        tv = load_mat(tpath)
        return float_array(field(tv, "tofgrid", tpath), tpath, "tofgrid", ndim=2), str(tpath)
    return float_array(tofgrid, path, "tofgrid", ndim=2), "argument"


def read_stanford_fk(path, *, tofgrid=None, rectified: bool | None = None,
                     bin_width_ps: float = 32.0, wall_size: float = 2.0,
                     shift: str = "floor", crop: int | None = None, frame: int | None = None,
                     variable: str = "meas") -> Measurement:
    """Read a Stanford f-k capture (``meas`` and its ``tofgrid``), MAT v5/v7 or v7.3.

    Parameters
    ----------
    path : path-like
    tofgrid : path-like or (N_y, N_x) array, optional
        The per-point delay in picoseconds (``tof.mat`` of the scene folder). Taken from the
        file when it holds a ``tofgrid`` variable. Without one, ``rectified=True`` must say
        that ``meas`` is already rectified; nothing is assumed.
    rectified : bool, optional
        ``True``: the data is already rectified (no tofgrid shift).
    bin_width_ps : float
        Bin width in picoseconds (32 ps for these captures; not stored in the file).
    wall_size : float
        FULL width (m) of the scanned square (2 m for the planar scenes; not stored).
    shift : {"floor", "linear", "nearest"}
        How the tofgrid delays are removed: ``"floor"`` moves each transient by
        ``floor(tofgrid / bin_width_ps)`` whole bins (the reference code), ``"linear"`` by the
        exact fractional delay.
    crop : int, optional
        Keep the first ``crop`` bins after rectifying (the reference code uses 512). By
        default the bins that every scan point measured are kept (the shift leaves the last
        ``max shift`` bins unmeasured for some points).
    frame : int, optional
        Frame index for 4-D ``(frames, N_y, N_x, M)`` interactive captures.
    variable : str
        Name of the data variable.

    Returns
    -------
    Measurement
        Confocal, ``grid_shape = (N_x, N_y)`` x-major (the file's ``(y, x)`` axes are
        transposed), points ``linspace(-wall_size/2, wall_size/2, N)``, ``t0 = 0``.
    """
    path = Path(path)
    v = load_mat(path)
    meas = float_array(field(v, variable, path), path, variable)
    steps = []
    if meas.ndim == 4:
        if frame is None:
            raise FormatError(path, variable, f"is 4-D {meas.shape} (frames, y, x, t); pass "
                                              "frame= to pick one frame")
        if isinstance(frame, bool) or not (isinstance(frame, (int, np.integer))
                                           and 0 <= frame < meas.shape[0]):
            raise FormatError(path, "frame", f"expected an index in [0, {meas.shape[0]}), got "
                                             f"{frame!r}")
        meas = meas[frame]
        steps.append(f"frame {frame} of {v[variable].shape[0]}")
    elif frame is not None:
        raise FormatError(path, "frame", f"{variable} is not 4-D (shape {meas.shape})")
    if meas.ndim != 3:
        raise FormatError(path, variable, f"expected (N_y, N_x, M), got shape {meas.shape}")
    n_y, n_x, n_t = meas.shape
    w_bin_ps = float_scalar(bin_width_ps, path, "bin_width_ps", positive=True)
    wall_size = float_scalar(wall_size, path, "wall_size", positive=True)
    bw = ps_to_m(w_bin_ps)
    # x-major pairs: p = ix * N_y + iy
    data = meas.transpose(1, 0, 2).reshape(n_x * n_y, n_t)

    auto_crop = False
    tg = None
    if tofgrid is not None:
        tg, tof_src = _tofgrid_from(tofgrid, path)
    elif "tofgrid" in v:
        tg, tof_src = float_array(v["tofgrid"], path, "tofgrid", ndim=2), "file"
    if tg is not None:
        if rectified:
            raise FormatError(path, "rectified", "rectified=True contradicts the tofgrid given")
        if tg.shape != (n_y, n_x):
            raise FormatError(path, "tofgrid", f"expected shape (N_y, N_x) = {(n_y, n_x)}, got "
                                               f"{tg.shape}")
        if np.any(tg < 0):
            raise FormatError(path, "tofgrid", "contains negative delays")
        shifts = tg.T.reshape(-1) / w_bin_ps
        if shift not in ("floor", "linear", "nearest"):
            raise FormatError(path, "shift", f"expected 'floor', 'linear' or 'nearest', got "
                                             f"{shift!r}")
        data = shift_bins(data, shifts, method=shift)
        n_meas = n_t - int(np.ceil(shifts.max()))
        steps.append(f"rectified with tofgrid ({tof_src}, ps): moved each transient "
                     f"{shift} (tofgrid / {w_bin_ps} ps) bins earlier")
        if crop is None:
            if n_meas <= 0:
                raise FormatError(path, "tofgrid", "delays exceed the measured time window")
            crop, auto_crop = n_meas, True
            steps.append(f"kept the {n_meas} bins measured at every point")
    elif not rectified:
        raise FormatError(path, "tofgrid", "f-k captures are not rectified: pass "
                                           "tofgrid='.../tof.mat' (or the array, in ps), or "
                                           "rectified=True if the data is already rectified")
    if crop is not None:
        if isinstance(crop, bool) or not isinstance(crop, (int, np.integer)) or \
                not 0 < crop <= data.shape[1]:
            raise FormatError(path, "crop", f"expected an integer in [1, {data.shape[1]}], got "
                                            f"{crop!r}")
        data = data[:, :crop]
        if crop < n_t and not auto_crop:
            steps.append(f"kept the first {crop} bins")
    half = wall_size / 2
    scan = Scan.confocal(_points(n_x, n_y, half, half), grid_shape=(n_x, n_y))
    time = TimeAxis(0.0, bw, data.shape[1])
    meta = {"format": "stanford_fk", "source_file": str(path), "wall_size_m": repr(wall_size),
            "bin_width_ps": repr(w_bin_ps),
            "conversions": conversions_join(
                f"time: {w_bin_ps} ps bins x c = {bw!r} m of path (bin width not stored)",
                "axes: (y, x, t) transposed to x-major pairs",
                f"points: linspace(-{half}, {half}, N) (wall_size = {wall_size} m)", *steps)}
    return Measurement(scan, time, data, meta)
