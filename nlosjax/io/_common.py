"""Shared pieces of the readers: the error type, field checks, unit conversion, leg removal.

Every reader reports bad input as a :class:`FormatError` (a ``ValueError``) whose message starts
with the file and the field, so that a user can tell at once what to fix.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = [
    "C",
    "FormatError",
    "UnknownFormatError",
    "ps_to_m",
    "field",
    "float_array",
    "float_scalar",
    "int_scalar",
    "check_grid_points",
    "shift_bins",
    "leg_lengths",
    "conversions_join",
]

C = 299_792_458.0
"""Speed of light in vacuum (m/s); the one constant used to turn seconds into metres of path."""


class FormatError(ValueError):
    """A capture file that cannot be read as it claims to be.

    Attributes
    ----------
    path : str
        The file.
    field : str or None
        The field (variable, dataset, attribute or keyword) at fault, when there is one.
    """

    def __init__(self, path, field, message):
        self.path = str(path)
        self.field = field
        where = f"{self.path}" + (f": field {field!r}" if field else "")
        super().__init__(f"{where}: {message}")


class UnknownFormatError(FormatError):
    """A file whose format nlosjax does not recognise."""


def ps_to_m(ps: float) -> float:
    """Picoseconds of flight to metres of optical path (``c · t``)."""
    return float(ps) * 1e-12 * C


def field(container, name: str, path, *, where: str | None = None):
    """``container[name]`` or a :class:`FormatError` naming the missing field."""
    try:
        return container[name]
    except (KeyError, IndexError, TypeError):
        pass
    label = f"{where}.{name}" if where else name
    have = ""
    if hasattr(container, "keys"):
        have = f" (the file has: {', '.join(sorted(map(str, container.keys()))) or 'nothing'})"
    raise FormatError(path, label, f"missing{have}")


def float_array(value, path, name, *, shape=None, ndim=None, finite=True,
                keep_float=False) -> np.ndarray:
    """``value`` as a float64 array, checked for dtype, shape and finiteness.

    ``shape`` may contain ``None`` for a free axis. ``keep_float`` keeps a floating input's own
    precision (float32 data stays float32) and converts only integers and booleans.
    """
    if isinstance(value, (str, bytes, dict)) or value is None:
        raise FormatError(path, name, f"expected a numeric array, got {type(value).__name__}")
    arr = np.asarray(value)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise FormatError(path, name, f"expected a numeric array, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise FormatError(path, name, "expected real numbers, got complex values")
    if not (keep_float and np.issubdtype(arr.dtype, np.floating)):
        arr = arr.astype(np.float64, copy=False)
    if ndim is not None and arr.ndim != ndim:
        raise FormatError(path, name, f"expected {ndim} dimensions, got shape {arr.shape}")
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in
                                            zip(shape, arr.shape, strict=True))
        if not ok:
            want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
            raise FormatError(path, name, f"expected shape {want}, got {arr.shape}")
    if finite and arr.size and not np.all(np.isfinite(arr)):
        n_bad = int(np.sum(~np.isfinite(arr)))
        raise FormatError(path, name, f"contains {n_bad} non-finite value(s) (NaN or Inf)")
    return arr


def float_scalar(value, path, name, *, positive=False, nonneg=False) -> float:
    """A single finite number (any array holding exactly one element)."""
    arr = float_array(value, path, name)
    if arr.size != 1:
        raise FormatError(path, name, f"expected a single number, got shape {arr.shape}")
    v = float(arr.reshape(()))
    if positive and not v > 0:
        raise FormatError(path, name, f"expected a positive number, got {v}")
    if nonneg and v < 0:
        raise FormatError(path, name, f"expected a non-negative number, got {v}")
    return v


def int_scalar(value, path, name) -> int:
    """A single integer-valued number."""
    v = float_scalar(value, path, name)
    if v != int(v):
        raise FormatError(path, name, f"expected an integer, got {v}")
    return int(v)


def check_grid_points(points, path, name, *, tol=0.01):
    """Check ``(n_a, n_b, 3)`` points and say which lattice axis each coordinate follows.

    Returns ``(axis_of_x, axis_of_y)`` with values 0/1 when the points form a rectilinear
    lattice (x constant along one axis and y along the other, to ``tol`` of the mean point
    spacing: float32 renders carry position jitter of ~1e-5 m), else ``None``.
    """
    pts = np.asarray(points)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise FormatError(path, name, f"expected shape (n_a, n_b, 3), got {pts.shape}")
    if pts.shape[0] * pts.shape[1] == 1:
        return (0, 1)
    x, y = pts[..., 0], pts[..., 1]
    span = float(np.ptp(pts[..., :2]))
    t = tol * span / max(pts.shape[0], pts.shape[1]) + 1e-12

    def const_along(a, axis):
        return bool(np.all(np.abs(a - a.take([0], axis=axis)) <= t))

    if const_along(x, 1) and const_along(y, 0):
        return (0, 1)
    if const_along(x, 0) and const_along(y, 1):
        return (1, 0)
    return None


def leg_lengths(device, wall_points) -> np.ndarray:
    """Distance (m) from a device position ``(3,)`` to each wall point ``(n, 3)``."""
    return np.linalg.norm(np.asarray(wall_points, np.float64) - np.asarray(device, np.float64),
                          axis=-1)


def shift_bins(data: np.ndarray, shifts, *, method: str = "linear") -> np.ndarray:
    """Move every transient earlier by ``shifts[p]`` bins (fractional), without wrapping.

    ``out[p, k] = data[p, k + shifts[p]]``: ``"linear"`` interpolates between the two
    neighbouring bins (this splits each bin's counts between two output bins, so counts are
    conserved up to what falls off the ends), ``"nearest"`` rounds the shift, ``"floor"``
    truncates it (the Stanford reference code). Bins that would come from outside the input
    are zero.

    Parameters
    ----------
    data : (n_pairs, n_bins) array
    shifts : (n_pairs,) array
        Shift of each pair in bins; positive moves the signal to earlier bins.
    method : {"linear", "nearest", "floor"}
    """
    if method not in ("linear", "nearest", "floor"):
        raise ValueError(f"method: expected 'linear', 'nearest' or 'floor', got {method!r}")
    data = np.asarray(data)
    n_p, n_t = data.shape
    shifts = np.asarray(shifts, np.float64).reshape(n_p)
    out = np.zeros(data.shape, dtype=np.result_type(data.dtype, np.float64))
    pad = np.concatenate([data, np.zeros((n_p, 1), data.dtype)], axis=1)
    if method == "linear":
        base = np.floor(shifts)
        frac = shifts - base
    elif method == "nearest":
        base = np.floor(shifts + 0.5)
        frac = np.zeros_like(shifts)
    else:
        base = np.floor(shifts)
        frac = np.zeros_like(shifts)
    base = base.astype(np.int64)
    k = np.arange(n_t)
    for lo in range(0, n_p, 4096):  # bounded temporaries for large scans
        hi = min(lo + 4096, n_p)
        src = k[None, :] + base[lo:hi, None]
        valid = (src >= 0) & (src < n_t)
        s0 = np.where(valid, src, n_t)  # index n_t is the zero pad
        s1 = np.where((src + 1 >= 0) & (src + 1 < n_t), src + 1, n_t)
        f = frac[lo:hi, None]
        out[lo:hi] = ((1.0 - f) * np.take_along_axis(pad[lo:hi], s0, axis=1)
                      + f * np.take_along_axis(pad[lo:hi], s1, axis=1))
    return out


def conversions_join(*steps) -> str:
    """The ``conversions`` metadata entry: steps joined by ``"; "``."""
    return "; ".join(s for s in steps if s)



def dumps(obj) -> str:
    """Compact JSON for metadata values."""
    return json.dumps(obj, separators=(",", ":"), sort_keys=True)


def as_path(path) -> Path:
    return Path(path).expanduser()


def exact_normals(scan, laser_normals, sensor_normals):
    """``scan`` with its normals replaced by stored unit normals, bit for bit.

    ``Scan`` renormalises normals on construction, which can move a stored unit vector by an
    ulp; files that nlosjax wrote hold normals it already normalised, and a round trip must
    return them unchanged.
    """
    import equinox as eqx
    import jax.numpy as jnp

    def ok(stored, current):
        return (stored is not None and current is not None
                and np.shape(stored) == tuple(current.shape)
                and np.allclose(np.linalg.norm(stored, axis=-1), 1.0, atol=1e-6))

    if ok(sensor_normals, scan.sensor_normals):
        scan = eqx.tree_at(lambda s: s.sensor_normals, scan, jnp.asarray(sensor_normals))
    if ok(laser_normals, scan.laser_normals):
        scan = eqx.tree_at(lambda s: s.laser_normals, scan, jnp.asarray(laser_normals))
    return scan
