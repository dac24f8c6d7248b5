"""Preprocessing of a loaded Measurement: time binning and cropping, zeroing the direct return,
spatial downsampling of grid scans, background subtraction, leg removal.

Every function returns a new Measurement and appends what it did to the ``conversions``
metadata entry, so a Measurement says how it was made. They run in numpy on concrete data
(preprocessing, not part of a differentiable model).
"""

from __future__ import annotations

import numpy as np

from ..geometry import Scan, TimeAxis
from ..measurement import Measurement
from ._common import leg_lengths, shift_bins

__all__ = [
    "bin_time",
    "crop_time",
    "zero_bins",
    "downsample_grid",
    "subtract_background",
    "remove_legs",
    "add_conversion",
]


def _check(m):
    if not isinstance(m, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got {type(m).__name__}")


def _int(x, name, lo=None, hi=None):
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer, got {x!r}")
    x = int(x)
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {x}")
    return x


def add_conversion(meta: dict, step: str) -> dict:
    """``meta`` with ``step`` appended to its ``conversions`` entry."""
    out = dict(meta)
    prev = out.get("conversions", "")
    out["conversions"] = f"{prev}; {step}" if prev else step
    return out


def _new(m, scan, time, data, step):
    return Measurement(scan, time, data, add_conversion(m.metadata, step))


def bin_time(m: Measurement, factor: int) -> Measurement:
    """Sum groups of ``factor`` consecutive bins (bin width × factor, same ``t0``).

    Bins left over at the end (when ``n_bins`` is not a multiple of ``factor``) are dropped.
    """
    _check(m)
    factor = _int(factor, "factor", 1, m.time.n_bins)
    if factor == 1:
        return m
    n = (m.time.n_bins // factor) * factor
    d = np.asarray(m.data)[:, :n].reshape(m.scan.n_pairs, n // factor, factor).sum(-1)
    time = TimeAxis(m.time.t0, m.time.bin_width * factor, n // factor)
    dropped = m.time.n_bins - n
    return _new(m, m.scan, time, d, f"binned time x{factor}"
                + (f" (dropped the last {dropped} bins)" if dropped else ""))


def crop_time(m: Measurement, start: int | None = None, stop: int | None = None, *,
              t_min: float | None = None, t_max: float | None = None) -> Measurement:
    """Keep bins ``start .. stop-1``, or the bins that overlap ``[t_min, t_max)`` (m of path).

    Give bin indices or path lengths, not both.
    """
    _check(m)
    n = m.time.n_bins
    if (t_min is not None or t_max is not None) and (start is not None or stop is not None):
        raise ValueError("crop_time: give bin indices (start, stop) or path lengths "
                         "(t_min, t_max), not both")
    t0, w = float(m.time.t0), float(m.time.bin_width)
    if t_min is not None:
        start = int(np.clip(np.floor((float(t_min) - t0) / w), 0, n))
    if t_max is not None:
        stop = int(np.clip(np.ceil((float(t_max) - t0) / w), 0, n))
    start = 0 if start is None else _int(start, "start", 0, n)
    stop = n if stop is None else _int(stop, "stop", 0, n)
    if stop <= start:
        raise ValueError(f"crop_time: the range keeps no bin (start = {start}, stop = {stop})")
    time = m.time.crop(start, stop)
    return _new(m, m.scan, time, np.asarray(m.data)[:, start:stop],
                f"cropped time to bins [{start}, {stop})")


def zero_bins(m: Measurement, stop: int | None = None, *, t_max: float | None = None
              ) -> Measurement:
    """Zero the leading bins (the direct wall return): bins ``< stop`` or below ``t_max`` (m).

    ``t_max`` zeroes every bin that starts before it.
    """
    _check(m)
    if (stop is None) == (t_max is None):
        raise ValueError("zero_bins: give stop (a bin index) or t_max (m of path)")
    n = m.time.n_bins
    if t_max is not None:
        stop = int(np.clip(np.ceil((float(t_max) - float(m.time.t0)) / float(m.time.bin_width)),
                           0, n))
    stop = _int(stop, "stop", 0, n)
    d = np.array(m.data)
    d[:, :stop] = 0
    return _new(m, m.scan, m.time, d, f"zeroed bins [0, {stop})")


def _pool(a, shape, factor, reduce):
    """Pool an array laid out as ``shape + rest`` over blocks of ``factor`` per grid axis."""
    new = []
    for n, f in zip(shape, factor, strict=True):
        new += [n // f, f]
    rest = a.shape[len(shape):]
    cut = a[tuple(slice(0, (n // f) * f) for n, f in zip(shape, factor, strict=True))]
    r = cut.reshape(tuple(new) + rest)
    axes = tuple(range(1, 2 * len(shape), 2))
    return r.sum(axis=axes) if reduce == "sum" else r.mean(axis=axes)


def downsample_grid(m: Measurement, factor, *, reduce: str = "sum") -> Measurement:
    """Merge ``factor × factor`` blocks of neighbouring scan points of a grid scan.

    Data in a block are summed (``reduce="sum"``, photon counts) or averaged (``"mean"``);
    points and normals are averaged (normals renormalised). Rows/columns left over at the far
    edges are dropped. Confocal grids ``(n_x, n_y)``, single-laser grids ``(n_x, n_y)`` and 5D
    grids ``(n_lx, n_ly, n_sx, n_sy)`` (both grids pooled, axes of size 1 kept) are supported.

    Parameters
    ----------
    factor : int or (int, int)
        Block size along x and y.
    """
    _check(m)
    if reduce not in ("sum", "mean"):
        raise ValueError(f"reduce: expected 'sum' or 'mean', got {reduce!r}")
    s = m.scan
    gs = s.grid_shape
    if gs is None or len(gs) not in (2, 4):
        raise ValueError(f"measurement.scan.grid_shape: expected a 2-D or 5D grid, got {gs}")
    fx, fy = (factor, factor) if np.ndim(factor) == 0 else tuple(factor)
    fx, fy = _int(fx, "factor", 1), _int(fy, "factor", 1)
    d = np.asarray(m.data)
    n_t = d.shape[1]

    def pts(p, shape, f):
        f = tuple(min(fi, n) for fi, n in zip(f, shape, strict=True))
        return _pool(np.asarray(p).reshape(*shape, 3), shape, f, "mean").reshape(-1, 3), f

    def nrm(n, shape, f):
        out = _pool(np.asarray(n).reshape(*shape, 3), shape, f, "mean").reshape(-1, 3)
        return out / np.linalg.norm(out, axis=-1, keepdims=True)

    if len(gs) == 2:
        if min(gs[0] // fx, gs[1] // fy) < 1:
            raise ValueError(f"factor: ({fx}, {fy}) exceeds the grid {gs}")
        f = (fx, fy)
        sp, _ = pts(s.sensor_points, gs, f)
        sn = nrm(s.sensor_normals, gs, f)
        dd = _pool(d.reshape(*gs, n_t), gs, f, reduce)
        new_gs = dd.shape[:2]
        if s.kind == "confocal":
            scan = Scan.confocal(sp, sn, grid_shape=new_gs)
        elif s.kind == "pairs":
            lp, _ = pts(s.laser_points, gs, f)
            scan = Scan.pairs(lp, sp, nrm(s.laser_normals, gs, f), sn, grid_shape=new_gs)
        elif s.n_lasers == 1:
            scan = Scan.exhaustive(s.laser_points, sp, s.laser_normals, sn, grid_shape=new_gs)
        else:
            raise ValueError(f"measurement.scan: an exhaustive scan with {s.n_lasers} lasers "
                             f"and a 2-D grid shape {gs} has no sensor grid to pool")
    else:
        if s.kind != "exhaustive":
            raise ValueError(f"measurement.scan: a 4-entry grid shape needs an exhaustive scan, "
                             f"got {s.kind}")
        lg, sg = gs[:2], gs[2:]
        lf = tuple(min(fi, n) for fi, n in zip((fx, fy), lg, strict=True))
        sf = tuple(min(fi, n) for fi, n in zip((fx, fy), sg, strict=True))
        lp, _ = pts(s.laser_points, lg, lf)
        sp, _ = pts(s.sensor_points, sg, sf)
        dd = _pool(d.reshape(*gs, n_t), gs, lf + sf, reduce)
        new_gs = dd.shape[:4]
        scan = Scan.exhaustive(lp, sp, nrm(s.laser_normals, lg, lf), nrm(s.sensor_normals, sg, sf),
                               grid_shape=new_gs)
    return _new(m, scan, m.time, dd.reshape(-1, n_t),
                f"downsampled grid {gs} -> {tuple(new_gs)} ({reduce} over {fx}x{fy} blocks)")


def subtract_background(m: Measurement, background=None, *, bins=None, clip: bool = True
                        ) -> Measurement:
    """Subtract a background: a capture, an array, or a per-pair level estimated from ``bins``.

    Parameters
    ----------
    background : Measurement, array or float, optional
        A background capture with the same scan and time axis (e.g. the scene without the
        hidden object), an array broadcastable to ``(n_pairs, n_bins)``, or a constant.
    bins : (int, int), optional
        Estimate a constant level per pair as the mean over bins ``[start, stop)`` (e.g.
        the bins before any light arrives: dark counts, ambient light).
    clip : bool
        Clip negative results to 0 (counts).
    """
    _check(m)
    d = np.asarray(m.data, np.float64)
    if (background is None) == (bins is None):
        raise ValueError("subtract_background: give a background or bins=(start, stop)")
    if bins is not None:
        start, stop = bins
        start = _int(start, "bins[0]", 0, m.time.n_bins)
        stop = _int(stop, "bins[1]", start + 1, m.time.n_bins)
        bg = d[:, start:stop].mean(axis=1, keepdims=True)
        what = f"per-pair mean of bins [{start}, {stop})"
    elif isinstance(background, Measurement):
        b = background
        same_t = (b.time.n_bins == m.time.n_bins
                  and np.isclose(float(b.time.t0), float(m.time.t0))
                  and np.isclose(float(b.time.bin_width), float(m.time.bin_width)))
        same_s = (b.scan.kind == m.scan.kind and b.scan.n_pairs == m.scan.n_pairs
                  and np.allclose(np.asarray(b.scan.sensor_points),
                                  np.asarray(m.scan.sensor_points)))
        if not (same_t and same_s):
            raise ValueError("background: the background capture must have the same scan and "
                             "time axis as the measurement")
        bg = np.asarray(b.data, np.float64)
        what = "a background capture"
    else:
        bg = np.asarray(background, np.float64)
        try:
            np.broadcast_to(bg, d.shape)
        except ValueError as exc:
            raise ValueError(f"background: shape {bg.shape} does not broadcast to the data's "
                             f"{d.shape}") from exc
        if not np.all(np.isfinite(bg)):
            raise ValueError("background: contains non-finite values")
        what = "a given background"
    out = d - bg
    if clip:
        out = np.maximum(out, 0.0)
    return _new(m, m.scan, m.time, out, f"subtracted {what}" + (", clipped at 0" if clip else ""))


def remove_legs(m: Measurement, laser_position, sensor_position, *, method: str = "linear",
                keep_tail: bool = False) -> Measurement:
    """Remove the device-to-wall legs from data whose times include them.

    Each transient moves ``(|laser_position − l_p| + |s_p − sensor_position|) / bin_width``
    bins earlier (``"linear"``: fractional, counts conserved; ``"nearest"``: whole bins).
    Unless ``keep_tail``, the window is cut to the bins that every pair measured.
    """
    _check(m)
    lpos = np.asarray(laser_position, np.float64).reshape(-1)
    spos = np.asarray(sensor_position, np.float64).reshape(-1)
    if lpos.shape != (3,) or spos.shape != (3,):
        raise ValueError("laser_position, sensor_position: expected 3-vectors (m)")
    if method not in ("linear", "nearest"):
        raise ValueError(f"method: expected 'linear' or 'nearest', got {method!r}")
    legs = leg_lengths(lpos, np.asarray(m.scan.lasers)) + leg_lengths(spos,
                                                                       np.asarray(m.scan.sensors))
    shifts = legs / float(m.time.bin_width)
    out = shift_bins(np.asarray(m.data), shifts, method=method)
    n = m.time.n_bins
    if not keep_tail:
        n -= int(np.ceil(shifts.max()))
        if n <= 0:
            raise ValueError("remove_legs: the legs exceed the time window")
        out = out[:, :n]
    return _new(m, m.scan, TimeAxis(m.time.t0, m.time.bin_width, n), out,
                f"removed device-to-wall legs ({method}, {legs.min():.4g}..{legs.max():.4g} m)")
