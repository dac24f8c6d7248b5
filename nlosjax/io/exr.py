"""OpenEXR transient stacks, read and write.

Two layouts, each either a folder of single-part ``.exr`` files (ordered by the last integer in
each file name, e.g. ``frame_00012.exr``) or one multi-part ``.exr`` file (parts in order):

* ``"frames"``: slice ``k`` is the image of the wall at time bin ``k``;
* ``"streak"``: slice ``j`` is an x–t streak image of one row of the wall: image columns are
  x, image rows are time bins (row 0 = bin 0).

Image orientation: column ``c`` is wall x index ``c``; image row ``r`` is wall y index
``n_y − 1 − r`` (the top row of an image is the highest y). A streak slice ``j`` is image row
``j`` of the frames, i.e. y index ``n_y − 1 − j``.

EXR stores no geometry or time axis. Files written by :func:`write_exr` carry nlosjax header
attributes (``nlosjax``: JSON with the layout, time axis, scan kind, grid shape and metadata;
``nlosjax_geometry``: the points and normals, float64, base64) and read back exactly (pixel
values are float32: EXR has no float64 pixels). Other stacks need the time axis and the wall
given as keywords.
"""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np

from ..geometry import Scan, TimeAxis
from ..measurement import Measurement
from ._common import (
    FormatError,
    conversions_join,
    exact_normals,
    float_array,
    float_scalar,
    leg_lengths,
    ps_to_m,
    shift_bins,
)

__all__ = ["read_exr", "write_exr", "LAYOUTS"]

LAYOUTS = ("frames", "streak")
FORMAT_VERSION = 1
_MAGIC = b"\x76\x2f\x31\x01"


def is_exr(path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(4) == _MAGIC
    except OSError:
        return False


def _slice_files(path: Path):
    files = [p for p in path.iterdir() if p.suffix.lower() == ".exr" and p.is_file()]
    if not files:
        raise FormatError(path, None, "folder holds no .exr files")
    keyed = []
    for p in files:
        nums = re.findall(r"\d+", p.stem)
        if not nums:
            raise FormatError(p, None, "cannot order the slices: every file name needs an index "
                                       "(e.g. frame_00012.exr)")
        keyed.append((int(nums[-1]), p))
    keyed.sort()
    idx = [k for k, _ in keyed]
    if len(set(idx)) != len(idx):
        raise FormatError(path, None, "two .exr files have the same index")
    return [p for _, p in keyed]


def _read_slices(path: Path):
    """``[(header, {channel: (H, W) float32})]`` in slice order."""
    import OpenEXR

    def open_file(p):
        if not is_exr(p):
            raise FormatError(p, None, "not an OpenEXR file (bad magic number)")
        try:
            n_parts = len(OpenEXR.File(str(p), header_only=True).parts)
            f = OpenEXR.File(str(p), separate_channels=True)
        except Exception as exc:  # the binding raises RuntimeError on corrupt files
            raise FormatError(p, None, f"could not read the EXR file ({exc})") from exc
        # a damaged part is dropped silently by the binding (it only prints a warning)
        if n_parts == 0 or len(f.parts) != n_parts:
            raise FormatError(p, None, f"could read the pixels of {len(f.parts)} of "
                                       f"{n_parts} parts (truncated or corrupt file)")
        for part in f.parts:
            for name, c in part.channels.items():
                if c.pixels is None or np.asarray(c.pixels).shape != (part.height(),
                                                                      part.width()):
                    raise FormatError(p, name, "channel pixels missing or of the wrong size")
        return f

    out = []
    if path.is_dir():
        for p in _slice_files(path):
            f = open_file(p)
            if len(f.parts) != 1:
                raise FormatError(p, None, "a folder stack needs single-part files")
            out.append((p, f.parts[0].header, f.parts[0].channels))
    else:
        f = open_file(path)
        for part in f.parts:
            out.append((path, part.header, part.channels))
    try:
        slices = [(p, dict(h), {k: np.asarray(c.pixels) for k, c in ch.items()})
                  for p, h, ch in out]
    except Exception as exc:
        raise FormatError(path, None, f"could not read the EXR pixels ({exc})") from exc
    return slices


def _pick_channel(path, slices, channel):
    names = sorted(slices[0][2])
    for p, _, ch in slices:
        if sorted(ch) != names:
            raise FormatError(p, "channels", f"has channels {sorted(ch)}, the first slice "
                                             f"{names}")
    if channel is None:
        if len(names) != 1:
            raise FormatError(path, "channel", f"the stack has channels {names}; pass channel= "
                                               "one of them or 'sum'")
        channel = names[0]
    if channel == "sum":
        imgs = [sum(ch[n].astype(np.float64) for n in names) for _, _, ch in slices]
    elif channel in names:
        imgs = [ch[channel] for _, _, ch in slices]
    else:
        raise FormatError(path, "channel", f"{channel!r} is not one of {names} (or 'sum')")
    shape = imgs[0].shape
    for (p, _, _), im in zip(slices, imgs, strict=True):
        if im.ndim != 2 or im.shape != shape:
            raise FormatError(p, channel, f"image shape {im.shape} differs from the first "
                                          f"slice's {shape}")
    return channel, np.stack(imgs)


def _to_pairs(stack, layout):
    """Stack of slices -> ``(n_x, n_y, n_t)`` grid data (orientation in the module doc)."""
    if layout == "frames":  # (n_t, rows = y reversed, cols = x)
        return stack[:, ::-1, :].transpose(2, 1, 0)
    # streak: (slices = y reversed, rows = t, cols = x)
    return stack[::-1].transpose(2, 0, 1)


def _from_pairs(grid, layout):
    if layout == "frames":
        return grid.transpose(2, 1, 0)[:, ::-1, :]
    return grid.transpose(1, 2, 0)[::-1]


def read_exr(path, *, layout: str | None = None, channel: str | None = None,
             t0: float | None = None, bin_width: float | None = None,
             bin_width_ps: float | None = None, wall_width=None, wall_center=(0.0, 0.0),
             points=None, laser=None, rectified: bool | None = None,
             laser_position=None, sensor_position=None, leg_shift: str = "linear"
             ) -> Measurement:
    """Read an OpenEXR transient stack (module docstring).

    Stacks written by nlosjax need no keyword. For other stacks:

    Parameters
    ----------
    path : path-like
        A folder of ``.exr`` slices or one multi-part ``.exr`` file.
    layout : {"frames", "streak"}
    channel : str, optional
        The EXR channel to read (``"Y"``, ``"R"``, ...), or ``"sum"``; needed when a slice
        has several.
    t0 : float
        Path length (m) at the start of bin 0.
    bin_width, bin_width_ps : float
        Bin width in metres of path, or in picoseconds (exactly one of them).
    wall_width : float or (float, float)
        Full width (m) of the scanned square; points at the pixel centres
        (:meth:`nlosjax.Scan.grid`) around ``wall_center``.
    points : (n_x, n_y, 3) array, optional
        The wall points instead of ``wall_width``.
    laser : (3,) array, optional
        A single laser spot on the wall (a camera image of the wall lit at one point); the
        scan is confocal when omitted.
    rectified : bool
        ``True``: times exclude the device-to-wall legs. ``False``: give ``laser_position``
        and ``sensor_position`` (device positions, m) and the legs are removed.

    Returns
    -------
    Measurement
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(path, None, "no such file or folder")
    slices = _read_slices(path)
    head = slices[0][1]
    if "nlosjax" in head:
        return _read_own(path, slices)
    if layout not in LAYOUTS:
        raise FormatError(path, "layout", f"pass layout='frames' or 'streak' (got {layout!r})")
    ch, stack = _pick_channel(path, slices, channel)
    grid = _to_pairs(stack.astype(np.float64), layout)
    n_x, n_y, n_t = grid.shape
    if t0 is None:
        raise FormatError(path, "t0", "EXR stores no time axis: pass t0= (m of path at the "
                                      "start of bin 0)")
    if (bin_width is None) == (bin_width_ps is None):
        raise FormatError(path, "bin_width", "EXR stores no time axis: pass bin_width= (m of "
                                             "path) or bin_width_ps= (one of them)")
    bw = (float_scalar(bin_width, path, "bin_width", positive=True) if bin_width is not None
          else ps_to_m(float_scalar(bin_width_ps, path, "bin_width_ps", positive=True)))
    t0 = float_scalar(t0, path, "t0")
    if points is not None:
        pts = float_array(points, path, "points", shape=(n_x, n_y, 3)).reshape(-1, 3)
        where = "points given"
    elif wall_width is not None:
        pts = Scan.grid(wall_center, wall_width, (n_x, n_y))
        where = f"pixel centres of a {wall_width} m wall"
    else:
        raise FormatError(path, "wall_width", "EXR stores no geometry: pass wall_width= (full "
                                              "width, m) or points=")
    if laser is None:
        scan = Scan.confocal(pts, grid_shape=(n_x, n_y))
    else:
        lp = float_array(laser, path, "laser", shape=(3,))
        scan = Scan.single_laser(lp, pts, grid_shape=(n_x, n_y))
    data = grid.reshape(n_x * n_y, n_t)
    steps = [f"layout {layout}, channel {ch}", f"time: t0 = {t0!r} m, bin width {bw!r} m",
             f"wall: {where}"]
    if rectified is None:
        raise FormatError(path, "rectified", "say whether times exclude the device-to-wall "
                                             "legs: rectified=True, or rectified=False with "
                                             "laser_position= and sensor_position=")
    if not rectified:
        if laser_position is None or sensor_position is None:
            raise FormatError(path, "laser_position", "rectified=False needs laser_position= "
                                                      "and sensor_position= to remove the legs")
        lpos = float_array(laser_position, path, "laser_position", shape=(3,))
        spos = float_array(sensor_position, path, "sensor_position", shape=(3,))
        legs = leg_lengths(lpos, np.asarray(scan.lasers)) + leg_lengths(spos,
                                                                          np.asarray(scan.sensors))
        if leg_shift not in ("linear", "nearest"):
            raise FormatError(path, "leg_shift", f"expected 'linear' or 'nearest', got "
                                                 f"{leg_shift!r}")
        shifts = legs / bw
        n_keep = n_t - int(np.ceil(shifts.max()))
        if n_keep <= 0:
            raise FormatError(path, "laser_position", "the legs exceed the time window")
        data = shift_bins(data, shifts, method=leg_shift)[:, :n_keep]
        n_t = n_keep
        steps.append(f"removed device-to-wall legs ({leg_shift}), kept {n_keep} bins")
    meta = {"format": "exr", "source_file": str(path), "conversions": conversions_join(*steps)}
    return Measurement(scan, TimeAxis(t0, bw, n_t), data, meta)


def _read_own(path, slices):
    head = slices[0][1]
    try:
        info = json.loads(str(head["nlosjax"]))
        geo = head.get("nlosjax_geometry")
        if geo is None:
            raise FormatError(path, "nlosjax_geometry", "missing from the first slice")
        blob = np.frombuffer(base64.b64decode(str(geo), validate=True), dtype="<f8")
    except FormatError:
        raise
    except (ValueError, TypeError) as exc:
        raise FormatError(path, "nlosjax", f"corrupt nlosjax header ({exc})") from exc
    if not isinstance(info, dict):
        raise FormatError(path, "nlosjax", "expected a JSON object")
    try:
        layout = info["layout"]
        kind = info["kind"]
        gs = tuple(int(g) for g in info["grid_shape"])
        n_slices = int(info["n_slices"])
        t0, bw = float(info["t0"]), float(info["bin_width"])
        counts = {k: int(v) for k, v in info["geometry"].items()}
        meta = {str(k): str(v) for k, v in dict(info["meta"]).items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(path, "nlosjax", f"incomplete nlosjax header ({exc!r})") from exc
    if layout not in LAYOUTS:
        raise FormatError(path, "nlosjax", f"unknown layout {layout!r}")
    if len(slices) != n_slices:
        raise FormatError(path, "nlosjax", f"the header names {n_slices} slices, found "
                                           f"{len(slices)}")
    for i, (p, h, _) in enumerate(slices):
        if str(h.get("nlosjax_slice")) != str(i):
            raise FormatError(p, "nlosjax_slice", f"expected slice {i}, got "
                                                  f"{h.get('nlosjax_slice')!r}")
    order = ("sensor_points", "sensor_normals", "laser_points", "laser_normals")
    if sum(counts.get(k, 0) for k in order) * 3 != blob.size:
        raise FormatError(path, "nlosjax_geometry", "size does not match the header")
    arrays, at = {}, 0
    for k in order:
        n = counts.get(k, 0)
        if n:
            arrays[k] = blob[at:at + 3 * n].reshape(n, 3)
            at += 3 * n
    _, stack = _pick_channel(path, slices, "Y")
    if len(gs) != 2 or stack.ndim != 3:
        raise FormatError(path, "nlosjax", f"grid shape {gs} is not a 2-D wall grid")
    grid = _to_pairs(stack, layout)
    if grid.shape[:2] != gs:
        raise FormatError(path, "nlosjax", f"images give a {grid.shape[:2]} grid, the header "
                                           f"{gs}")
    try:
        if kind == "confocal":
            scan = Scan.confocal(arrays["sensor_points"], arrays["sensor_normals"],
                                 grid_shape=gs)
        elif kind == "exhaustive":
            scan = Scan.exhaustive(arrays["laser_points"], arrays["sensor_points"],
                                   arrays["laser_normals"], arrays["sensor_normals"],
                                   grid_shape=gs)
        elif kind == "pairs":
            scan = Scan.pairs(arrays["laser_points"], arrays["sensor_points"],
                              arrays["laser_normals"], arrays["sensor_normals"], grid_shape=gs)
        else:
            raise FormatError(path, "nlosjax", f"unknown scan kind {kind!r}")
        scan = exact_normals(scan, arrays.get("laser_normals"), arrays["sensor_normals"])
        return Measurement(scan, TimeAxis(t0, bw, grid.shape[2]),
                           grid.reshape(gs[0] * gs[1], -1), meta)
    except KeyError as exc:
        raise FormatError(path, "nlosjax_geometry", f"lacks {exc}") from exc
    except FormatError:
        raise
    except ValueError as exc:
        raise FormatError(path, "nlosjax", str(exc)) from exc


def write_exr(path, measurement: Measurement, *, layout: str = "frames",
              multipart: bool = False) -> Path:
    """Write a grid scan as an OpenEXR stack that :func:`read_exr` reads back exactly.

    Parameters
    ----------
    path : path-like
        A folder to create (``frame_#####.exr`` / ``streak_#####.exr`` inside) or, with
        ``multipart=True``, one ``.exr`` file.
    measurement : Measurement
        A scan on a 2-D grid (``grid_shape = (n_x, n_y)``): confocal, single laser, or pairs.
    layout : {"frames", "streak"}
    multipart : bool

    Notes
    -----
    Pixels are written as float32 (channel ``"Y"``); float64 data loses its last digits. The
    write is atomic: the folder (or file) appears complete or not at all.
    """
    import OpenEXR

    from .atomic import atomic_dir, atomic_path

    m = measurement
    if not isinstance(m, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got {type(m).__name__}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected 'frames' or 'streak', got {layout!r}")
    gs = m.scan.grid_shape
    if gs is None or len(gs) != 2:
        raise ValueError(f"measurement.scan.grid_shape: EXR stacks need a 2-D wall grid "
                         f"(n_x, n_y), got {gs}")
    path = Path(path)
    grid = np.asarray(m.data).reshape(*gs, -1)
    stack = np.ascontiguousarray(_from_pairs(grid, layout), dtype=np.float32)
    s = m.scan
    arrays = {"sensor_points": s.sensor_points, "sensor_normals": s.sensor_normals}
    if s.laser_points is not None:
        arrays.update(laser_points=s.laser_points, laser_normals=s.laser_normals)
    blob = np.concatenate([np.asarray(a, "<f8").ravel() for a in arrays.values()])
    info = {"version": FORMAT_VERSION, "layout": layout, "kind": s.kind, "grid_shape": list(gs),
            "n_slices": int(stack.shape[0]), "t0": float(m.time.t0),
            "bin_width": float(m.time.bin_width), "meta": m.metadata,
            "geometry": {k: int(np.asarray(a).shape[0]) for k, a in arrays.items()}}
    geo = base64.b64encode(blob.tobytes()).decode("ascii")

    def header(i):
        h = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
             "nlosjax_slice": str(i)}
        if i == 0:
            h["nlosjax"] = json.dumps(info)
            h["nlosjax_geometry"] = geo
        return h

    if multipart:
        parts = [OpenEXR.Part(header(i), {"Y": stack[i]}, f"{layout}_{i:05d}")
                 for i in range(stack.shape[0])]
        with atomic_path(path, suffix=".exr") as tmp:
            OpenEXR.File(parts).write(str(tmp))
        return path
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ValueError(f"path: {path} exists and is not an empty folder")
    with atomic_dir(path) as tmp:
        for i in range(stack.shape[0]):
            OpenEXR.File(header(i), {"Y": stack[i]}).write(str(tmp / f"{layout}_{i:05d}.exr"))
    return path
