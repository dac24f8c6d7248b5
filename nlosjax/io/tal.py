"""tal HDF5 captures (github.com/diegoroyo/tal, ``tal.io.capture_data.NLOSCaptureData``), read
and write; also nlosjax's own file format.

Fields (datasets at the file's root): ``H`` with ``H_format`` (``tal.enums.HFormat``:
``T_Sx_Sy = 1``, ``T_Lx_Ly_Sx_Sy = 2``, ``T_Si = 3``, ``T_Li_Si = 4``; time first),
``sensor_grid_xyz`` / ``laser_grid_xyz`` and their ``*_normals`` with ``*_grid_format``
(``GridFormat``: ``N_3 = 1``, ``X_Y_3 = 2``), ``sensor_xyz`` / ``laser_xyz`` (device
positions), ``delta_t`` and ``t_start`` (metres of optical path),
``t_accounts_first_and_last_bounces`` and ``scene_info`` (YAML text). tal's frame is
nlosjax's: relay wall in z = 0, hidden scene at z > 0. ``tal.io.read_capture`` refuses any
other root dataset, so the extra nlosjax fields are root *attributes* (``nlosjax_*``), which
tal ignores.

Time convention: tal's files rendered by ``tal render`` put a path of length ``p`` into bin
``round((p − t_start) / delta_t)``: on the tal Z scene the first return of 98.6 % of the 1024
pixels is that bin, against 48 % for ``floor`` (``tests/io/test_tal.py`` checks it against
``Z.obj``). So ``t_start`` is read as the path length at the CENTRE of bin 0 and nlosjax's
``t0 = t_start − delta_t/2`` (``t_start_convention="center"``, the default). tal's own
``tal.reconstruct.bp`` indexes with ``int((p − t_start) / delta_t)``, i.e. treats ``t_start``
as the START of bin 0: pass ``t_start_convention="start"`` to read (and write) that way.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..geometry import Scan, TimeAxis
from ..measurement import Measurement
from ._common import (
    FormatError,
    check_grid_points,
    conversions_join,
    dumps,
    exact_normals,
    float_array,
    float_scalar,
    leg_lengths,
    shift_bins,
)

__all__ = ["read_tal", "write_tal", "H_FORMATS", "GRID_FORMATS", "TAL_FIELDS"]

H_FORMATS = {"UNKNOWN": 0, "T_Sx_Sy": 1, "T_Lx_Ly_Sx_Sy": 2, "T_Si": 3, "T_Li_Si": 4}
GRID_FORMATS = {"UNKNOWN": 0, "N_3": 1, "X_Y_3": 2}
_H_NAMES = {v: k for k, v in H_FORMATS.items()}

TAL_FIELDS = ("H", "H_format", "sensor_xyz", "sensor_grid_xyz", "sensor_grid_normals",
              "sensor_grid_format", "laser_xyz", "laser_grid_xyz", "laser_grid_normals",
              "laser_grid_format", "volume_format", "delta_t", "t_start",
              "t_accounts_first_and_last_bounces", "scene_info")
"""The root datasets ``tal.io.read_capture`` accepts (any other one is an error in tal)."""

FORMAT_VERSION = 1
_CONVENTIONS = ("center", "start")


# -- reading ----------------------------------------------------------------------------------
def _open(path):
    import h5py

    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise FormatError(path, None, f"could not open as HDF5 ({exc})") from exc


def _get(f, name, path, *, required=True):
    """A root dataset's value (``None`` for a missing optional one or an HDF5 Empty)."""
    import h5py

    if name not in f:
        if required:
            raise FormatError(path, name, f"missing (the file has: {', '.join(sorted(f.keys()))})")
        return None
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise FormatError(path, name, f"expected a dataset, got a {type(obj).__name__}")
    try:
        value = obj[()]
    except Exception as exc:  # corrupt chunks surface here
        raise FormatError(path, name, f"could not read ({type(exc).__name__}: {exc})") from exc
    if isinstance(value, h5py.Empty):
        if required:
            raise FormatError(path, name, "is empty")
        return None
    return value


def _enum(value, path, name, table):
    if isinstance(value, (bytes, str)):
        key = value.decode() if isinstance(value, bytes) else value
        if key in table:
            return table[key]
        raise FormatError(path, name, f"unknown value {key!r}; expected one of {sorted(table)}")
    arr = np.asarray(value)
    if arr.size != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise FormatError(path, name, f"expected one integer code, got {arr.dtype} {arr.shape}")
    code = int(arr.reshape(()))
    if code not in table.values() or code == 0:
        raise FormatError(path, name, f"unsupported code {code}; expected one of "
                                      f"{ {k: v for k, v in table.items() if v} }")
    return code


def _bool(value, path, name):
    arr = np.asarray(value)
    if arr.size != 1 or not (arr.dtype == np.bool_ or np.issubdtype(arr.dtype, np.integer)):
        raise FormatError(path, name, f"expected a boolean, got {arr.dtype} {arr.shape}")
    v = int(arr.reshape(()))
    if v not in (0, 1):
        raise FormatError(path, name, f"expected a boolean, got {v}")
    return bool(v)


def _normals(value, pts, path, name):
    if value is None:
        raise FormatError(path, name, "missing; tal captures store the wall normal of every "
                                      "point")
    n = float_array(value, path, name)
    if n.shape != pts.shape:
        raise FormatError(path, name, f"expected the shape of the points {pts.shape}, got "
                                      f"{n.shape}")
    n = n.reshape(-1, 3)
    norm = np.linalg.norm(n, axis=-1)
    if np.any(norm == 0) or np.any(n[:, 2] <= 0):
        raise FormatError(path, name, "every normal must be non-zero and point into the hidden "
                                      "scene (positive z; wall in z = 0)")
    return n


def read_tal(path, *, t_start_convention: str = "center", t_start: float | None = None,
             t_accounts_first_and_last_bounces: bool | None = None,
             leg_shift: str = "linear", keep_tail: bool = False) -> Measurement:
    """Read a tal HDF5 capture.

    Parameters
    ----------
    path : path-like
    t_start_convention : {"center", "start"}
        What ``t_start`` marks in bin 0 (module docstring). Files written by nlosjax carry
        their exact ``t0`` and need no choice.
    t_start : float, optional
        Overrides the file's ``t_start`` (m), e.g. when the file stores it empty.
    t_accounts_first_and_last_bounces : bool, optional
        Overrides the file's flag of the same name.
    leg_shift : {"linear", "nearest"}
        When the file's times include the device-to-wall legs, each transient is moved
        ``(|laser_xyz − l| + |s − sensor_xyz|) / delta_t`` bins earlier, by linear
        interpolation or to the nearest bin.
    keep_tail : bool
        After removing legs, keep the full window (zero-filled where a pair measured nothing)
        instead of the bins every pair measured.

    Returns
    -------
    Measurement
        Grid formats keep their grid shape, x-major: ``(S_x, S_y)`` for ``T_Sx_Sy``
        (confocal, one laser, or paired lasers), ``(L_x, L_y, S_x, S_y)`` for
        ``T_Lx_Ly_Sx_Sy``; ``T_Si`` / ``T_Li_Si`` have none.
    """
    path = Path(path)
    if t_start_convention not in _CONVENTIONS:
        raise FormatError(path, "t_start_convention", f"expected 'center' or 'start', got "
                                                      f"{t_start_convention!r}")
    with _open(path) as f:
        raw = {k: _get(f, k, path, required=False) for k in f.keys()}
        attrs = dict(f.attrs)
    if "H" not in raw or raw["H"] is None:
        raise FormatError(path, "H", f"missing (the file has: {', '.join(sorted(raw))})")
    for name in ("H_format", "delta_t", "sensor_grid_xyz", "laser_grid_xyz"):
        if raw.get(name) is None:
            raise FormatError(path, name, "missing" if name not in raw else "is empty")

    hfmt = _enum(raw["H_format"], path, "H_format", H_FORMATS)
    H = float_array(raw["H"], path, "H", keep_float=True)
    delta_t = float_scalar(raw["delta_t"], path, "delta_t", positive=True)
    if t_start is None:
        if raw.get("t_start") is None:
            raise FormatError(path, "t_start", "missing or empty; pass t_start= (m of path)")
        t_start = float_scalar(raw["t_start"], path, "t_start")
    else:
        t_start = float_scalar(t_start, path, "t_start")
    if t_accounts_first_and_last_bounces is None:
        if raw.get("t_accounts_first_and_last_bounces") is None:
            raise FormatError(path, "t_accounts_first_and_last_bounces",
                              "missing; it says whether times include the device-to-wall legs: "
                              "pass t_accounts_first_and_last_bounces=True/False")
        legs = _bool(raw["t_accounts_first_and_last_bounces"], path,
                     "t_accounts_first_and_last_bounces")
    else:
        legs = bool(t_accounts_first_and_last_bounces)

    s_grid = float_array(raw["sensor_grid_xyz"], path, "sensor_grid_xyz")
    l_grid = float_array(raw["laser_grid_xyz"], path, "laser_grid_xyz")
    for name, g in (("sensor_grid_xyz", s_grid), ("laser_grid_xyz", l_grid)):
        if g.ndim not in (1, 2, 3) or g.shape[-1] != 3:
            raise FormatError(path, name, f"expected (n, 3) or (n_x, n_y, 3), got {g.shape}")

    def normals():  # checked after the grids' shapes, so a grid error is named first
        return (_normals(raw.get("sensor_grid_normals"), s_grid, path, "sensor_grid_normals"),
                _normals(raw.get("laser_grid_normals"), l_grid, path, "laser_grid_normals"))

    nlosjax = "nlosjax_format_version" in attrs
    # files nlosjax wrote keep their pair order exactly; others are put in x-major order
    scan, data, layout, (s_norm, l_norm) = _scan_and_data(path, hfmt, H, s_grid, l_grid,
                                                          normals, reorder=not nlosjax)
    n_t = data.shape[1]
    steps = []
    if nlosjax:
        scan, t0, bw, meta = _apply_nlosjax_attrs(path, attrs, scan, delta_t, t_start,
                                                  l_norm, s_norm)
    else:
        bw = delta_t
        t0 = t_start - delta_t / 2 if t_start_convention == "center" else t_start
        steps.append(f"time: t_start = {t_start!r} m read as the {t_start_convention} of bin 0 "
                     f"-> t0 = {t0!r} m")
        meta = {"format": "tal", "source_file": str(path), "H_format": _H_NAMES[hfmt],
                "scan_layout": layout}
        info = raw.get("scene_info")
        if isinstance(info, bytes):
            meta["scene_info"] = info.decode("utf-8", "replace")
        elif isinstance(info, str):
            meta["scene_info"] = info
    if legs:
        data, n_t, step = _remove_legs(path, raw, scan, data, bw, leg_shift, keep_tail)
        steps.append(step)
    if steps:
        meta["conversions"] = conversions_join(meta.get("conversions", ""), *steps)
    return Measurement(scan, TimeAxis(t0, bw, n_t), data, meta)


def _pts(g):
    return g.reshape(-1, 3)


def _scan_and_data(path, hfmt, H, s_grid, l_grid, normals, reorder=True):
    """The scan, ``(n_pairs, n_t)`` data, a layout label and the file's (sensor, laser)
    normals for each H_format; pair order as documented. ``normals()`` checks and returns
    the normals once the grids' shapes are known to be right."""
    name = _H_NAMES[hfmt]
    want_ndim = {1: 3, 2: 5, 3: 2, 4: 3}[hfmt]
    if H.ndim != want_ndim:
        raise FormatError(path, "H", f"H_format {name} needs {want_ndim} dimensions, got shape "
                                     f"{H.shape}")
    n_t = H.shape[0]
    sp, lp = _pts(s_grid), _pts(l_grid)
    if hfmt == 1:  # T_Sx_Sy
        sx, sy = H.shape[1:]
        if s_grid.shape != (sx, sy, 3):
            raise FormatError(path, "sensor_grid_xyz", f"H_format T_Sx_Sy with H {H.shape} "
                                                       f"needs shape ({sx}, {sy}, 3), got "
                                                       f"{s_grid.shape}")
        data = H.reshape(n_t, sx * sy).T
        if lp.shape[0] == 1:
            s_norm, l_norm = norms = normals()
            scan = Scan.single_laser(lp[0], sp, None if l_norm is None else l_norm[0], s_norm,
                                     grid_shape=(sx, sy))
            return scan, data, "single laser, sensor grid", norms
        if l_grid.shape != s_grid.shape:
            raise FormatError(path, "laser_grid_xyz", f"with T_Sx_Sy expected one point or the "
                                                      f"sensor grid's shape {s_grid.shape}, got "
                                                      f"{l_grid.shape}")
        s_norm, l_norm = normals()
        confocal = np.allclose(lp, sp)
        order = check_grid_points(s_grid, path, "sensor_grid_xyz") if reorder else None
        if order == (1, 0):
            # the grid's first axis is y: reorder to x-major pairs
            perm = np.arange(sx * sy).reshape(sx, sy).T.ravel()
            data, sp, lp = data[perm], sp[perm], lp[perm]
            s_norm = None if s_norm is None else s_norm[perm]
            l_norm = None if l_norm is None else l_norm[perm]
            sx, sy = sy, sx
        norms = (s_norm, l_norm)
        if confocal:
            return Scan.confocal(sp, s_norm, grid_shape=(sx, sy)), data, "confocal grid", norms
        return (Scan.pairs(lp, sp, l_norm, s_norm, grid_shape=(sx, sy)), data, "paired grid",
                norms)
    if hfmt == 2:  # T_Lx_Ly_Sx_Sy
        lx, ly, sx, sy = H.shape[1:]
        if s_grid.shape != (sx, sy, 3) or l_grid.shape != (lx, ly, 3):
            raise FormatError(path, "laser_grid_xyz" if l_grid.shape != (lx, ly, 3)
                              else "sensor_grid_xyz",
                              f"H {H.shape} needs laser grid ({lx}, {ly}, 3) and sensor grid "
                              f"({sx}, {sy}, 3), got {l_grid.shape} and {s_grid.shape}")
        data = H.reshape(n_t, -1).T
        s_norm, l_norm = norms = normals()
        return (Scan.exhaustive(lp, sp, l_norm, s_norm, grid_shape=(lx, ly, sx, sy)), data,
                "exhaustive grids", norms)
    if hfmt == 3:  # T_Si
        n_s = H.shape[1]
        if sp.shape[0] != n_s:
            raise FormatError(path, "sensor_grid_xyz", f"H {H.shape} needs {n_s} sensor "
                                                       f"points, got {sp.shape[0]}")
        data = H.T
        if lp.shape[0] not in (1, n_s):
            raise FormatError(path, "laser_grid_xyz", f"with T_Si expected 1 or {n_s} points, "
                                                      f"got {lp.shape[0]}")
        s_norm, l_norm = norms = normals()
        if lp.shape[0] == 1:
            return (Scan.single_laser(lp[0], sp, None if l_norm is None else l_norm[0],
                                      s_norm), data, "single laser, sensor list", norms)
        if np.allclose(lp, sp):
            return Scan.confocal(sp, s_norm), data, "confocal list", norms
        return Scan.pairs(lp, sp, l_norm, s_norm), data, "paired list", norms
    # T_Li_Si
    n_l, n_s = H.shape[1:]
    if lp.shape[0] != n_l or sp.shape[0] != n_s:
        raise FormatError(path, "laser_grid_xyz" if lp.shape[0] != n_l else "sensor_grid_xyz",
                          f"H {H.shape} needs {n_l} laser and {n_s} sensor points, got "
                          f"{lp.shape[0]} and {sp.shape[0]}")
    data = H.reshape(n_t, -1).T
    s_norm, l_norm = norms = normals()
    return Scan.exhaustive(lp, sp, l_norm, s_norm), data, "exhaustive lists", norms


def _apply_nlosjax_attrs(path, attrs, scan, delta_t, t_start, l_norm, s_norm):
    """Restore what the tal fields cannot say: scan kind, grid shape, exact t0, metadata."""

    version = attrs.get("nlosjax_format_version")
    if not (isinstance(version, (int, np.integer)) and 1 <= int(version) <= FORMAT_VERSION):
        raise FormatError(path, "nlosjax_format_version", f"unsupported nlosjax file version "
                                                          f"{version!r} (this nlosjax reads "
                                                          f"up to {FORMAT_VERSION})")

    def attr(name):
        if name not in attrs:
            raise FormatError(path, name, "missing (nlosjax attribute)")
        v = attrs[name]
        return v.decode() if isinstance(v, bytes) else v

    try:
        kind = str(attr("nlosjax_kind"))
        grid_shape = json.loads(str(attr("nlosjax_grid_shape")))
        meta = json.loads(str(attr("nlosjax_meta")))
    except json.JSONDecodeError as exc:
        raise FormatError(path, "nlosjax_meta", f"not valid JSON ({exc})") from exc
    t0 = float_scalar(attr("nlosjax_t0"), path, "nlosjax_t0")
    bw = float_scalar(attr("nlosjax_bin_width"), path, "nlosjax_bin_width", positive=True)
    conv = str(attr("nlosjax_t_start_convention"))
    if conv not in _CONVENTIONS:
        raise FormatError(path, "nlosjax_t_start_convention", f"unknown value {conv!r}")
    expect = t0 + bw / 2 if conv == "center" else t0
    tol = 1e-9 * max(1.0, abs(t0), bw)
    if abs(expect - t_start) > tol or abs(bw - delta_t) > tol:
        raise FormatError(path, "t_start", f"t_start = {t_start!r}, delta_t = {delta_t!r} "
                                           f"disagree with the nlosjax attributes (t0 = {t0!r}, "
                                           f"bin width = {bw!r}); was the file edited?")
    if not isinstance(meta, dict):
        raise FormatError(path, "nlosjax_meta", "expected a JSON object")
    if grid_shape is not None and (not isinstance(grid_shape, list)
                                   or not all(isinstance(g, int) for g in grid_shape)):
        raise FormatError(path, "nlosjax_grid_shape", f"expected null or a list of integers, "
                                                      f"got {grid_shape!r}")
    gs = None if grid_shape is None else tuple(grid_shape)
    if kind == "confocal" and scan.kind != "confocal":
        raise FormatError(path, "nlosjax_kind", f"says confocal but the laser and sensor grids "
                                                f"differ ({scan.kind})")
    lp, sp = scan.laser_points, scan.sensor_points
    try:
        if kind == "confocal":
            new = Scan.confocal(scan.sensor_points, scan.sensor_normals, grid_shape=gs)
        elif kind == "exhaustive":
            if scan.kind != "exhaustive":
                raise FormatError(path, "nlosjax_kind", f"says exhaustive but H_format holds a "
                                                        f"{scan.kind} scan")
            new = Scan.exhaustive(lp, sp, scan.laser_normals, scan.sensor_normals, grid_shape=gs)
        elif kind == "pairs":
            new = Scan.pairs(scan.lasers, scan.sensors, scan.pair_laser_normals,
                             scan.pair_sensor_normals, grid_shape=gs)
        else:
            raise FormatError(path, "nlosjax_kind", f"unknown scan kind {kind!r}")
    except FormatError:
        raise
    except ValueError as exc:
        raise FormatError(path, "nlosjax_grid_shape", str(exc)) from exc
    # the stored normals were normalised by nlosjax already: keep them bit for bit
    new = exact_normals(new, l_norm if new.laser_normals is not None else None, s_norm)
    return new, t0, bw, {str(k): str(v) for k, v in meta.items()}


def _remove_legs(path, raw, scan, data, bw, method, keep_tail):
    if raw.get("laser_xyz") is None or raw.get("sensor_xyz") is None:
        raise FormatError(path, "laser_xyz", "t_accounts_first_and_last_bounces is set, so "
                                             "laser_xyz and sensor_xyz are needed to remove the "
                                             "device-to-wall legs")
    lx = float_array(raw["laser_xyz"], path, "laser_xyz").reshape(-1)
    sx = float_array(raw["sensor_xyz"], path, "sensor_xyz").reshape(-1)
    if lx.size != 3 or sx.size != 3:
        raise FormatError(path, "laser_xyz" if lx.size != 3 else "sensor_xyz",
                          "expected a 3-vector")
    if method not in ("linear", "nearest"):
        raise FormatError(path, "leg_shift", f"expected 'linear' or 'nearest', got {method!r}")
    legs = leg_lengths(lx, np.asarray(scan.lasers)) + leg_lengths(sx, np.asarray(scan.sensors))
    shifts = legs / bw
    out = shift_bins(data, shifts, method=method)
    n_t = data.shape[1]
    if not keep_tail:
        n_t = n_t - int(np.ceil(shifts.max()))
        if n_t <= 0:
            raise FormatError(path, "t_start", "the device-to-wall legs exceed the time window")
        out = out[:, :n_t]
    return out, n_t, (f"removed device-to-wall legs ({method} shift of {legs.min():.4g}.."
                      f"{legs.max():.4g} m)" + ("" if keep_tail else
                                                f", kept the {n_t} bins every pair measured"))


# -- writing ----------------------------------------------------------------------------------
def _tal_layout(m: Measurement):
    """(H_format code, H, laser grid, laser normals, sensor grid, sensor normals)."""
    scan = m.scan
    d = np.asarray(m.data)
    n_t = d.shape[1]
    gs = scan.grid_shape
    sp, sn = np.asarray(scan.sensor_points), np.asarray(scan.sensor_normals)
    if scan.kind == "confocal":
        if gs is not None and len(gs) == 2:
            return 1, d.T.reshape(n_t, *gs), sp.reshape(*gs, 3), sn.reshape(*gs, 3), \
                sp.reshape(*gs, 3), sn.reshape(*gs, 3)
        return 3, d.T, sp, sn, sp, sn
    lp, ln = np.asarray(scan.laser_points), np.asarray(scan.laser_normals)
    if scan.kind == "pairs":
        if gs is not None and len(gs) == 2:
            return 1, d.T.reshape(n_t, *gs), lp.reshape(*gs, 3), ln.reshape(*gs, 3), \
                sp.reshape(*gs, 3), sn.reshape(*gs, 3)
        return 3, d.T, lp, ln, sp, sn
    n_l, n_s = scan.n_lasers, scan.n_sensors
    if n_l == 1 and gs is not None and len(gs) == 2:
        return 1, d.T.reshape(n_t, *gs), lp.reshape(1, 1, 3), ln.reshape(1, 1, 3), \
            sp.reshape(*gs, 3), sn.reshape(*gs, 3)
    if gs is not None and len(gs) == 4 and gs[0] * gs[1] == n_l and gs[2] * gs[3] == n_s:
        return 2, d.T.reshape(n_t, *gs), lp.reshape(gs[0], gs[1], 3), \
            ln.reshape(gs[0], gs[1], 3), sp.reshape(gs[2], gs[3], 3), sn.reshape(gs[2], gs[3], 3)
    if n_l == 1:
        return 3, d.T, lp, ln, sp, sn
    return 4, d.T.reshape(n_t, n_l, n_s), lp, ln, sp, sn


def write_tal(path, measurement: Measurement, *, t_start_convention: str = "center") -> Path:
    """Write a Measurement as a tal HDF5 capture that ``nlosjax.load`` reads back exactly.

    The tal fields hold the data, points, normals and time axis; root attributes ``nlosjax_*``
    hold what tal cannot say (scan kind, grid shape, the exact ``t0``, metadata). Times are
    rectified (``t_accounts_first_and_last_bounces = False``); ``t_start`` is ``t0 +
    bin_width/2`` (``"center"``, tal render's convention) or ``t0`` (``"start"``). The file is
    written atomically.

    Returns
    -------
    Path
    """
    import h5py
    import yaml

    from .atomic import atomic_path

    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    if t_start_convention not in _CONVENTIONS:
        raise ValueError(f"t_start_convention: expected 'center' or 'start', got "
                         f"{t_start_convention!r}")
    m = measurement
    path = Path(path)
    hfmt, H, lg, ln, sg, sn = _tal_layout(m)
    t0, bw = float(m.time.t0), float(m.time.bin_width)
    t_start = t0 + bw / 2 if t_start_convention == "center" else t0
    grid_fmt = {3: GRID_FORMATS["X_Y_3"], 2: GRID_FORMATS["N_3"]}
    info = {"original_format": "HDF5_TAL", "written_by": "nlosjax",
            "nlosjax": {"scan_kind": m.scan.kind, "metadata": m.metadata}}
    h_enum = h5py.enum_dtype({k: v for k, v in H_FORMATS.items()}, basetype="i")
    g_enum = h5py.enum_dtype({k: v for k, v in GRID_FORMATS.items()}, basetype="i")
    with atomic_path(path, suffix=".hdf5.tmp") as tmp:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("H", data=H)
            ds = f.create_dataset("H_format", (1,), dtype=h_enum)
            ds[0] = hfmt
            for who, g, n in (("sensor", sg, sn), ("laser", lg, ln)):
                f.create_dataset(f"{who}_grid_xyz", data=g)
                f.create_dataset(f"{who}_grid_normals", data=n)
                ds = f.create_dataset(f"{who}_grid_format", (1,), dtype=g_enum)
                ds[0] = grid_fmt[g.ndim]
            f.create_dataset("delta_t", data=np.float64(bw))
            f.create_dataset("t_start", data=np.float64(t_start))
            f.create_dataset("t_accounts_first_and_last_bounces", data=np.bool_(False))
            f.create_dataset("scene_info", data=yaml.safe_dump(info, sort_keys=True),
                             dtype=h5py.string_dtype())
            f.attrs["nlosjax_format_version"] = FORMAT_VERSION
            f.attrs["nlosjax_kind"] = m.scan.kind
            f.attrs["nlosjax_grid_shape"] = dumps(
                None if m.scan.grid_shape is None else list(m.scan.grid_shape))
            f.attrs["nlosjax_t0"] = np.float64(t0)
            f.attrs["nlosjax_bin_width"] = np.float64(bw)
            f.attrs["nlosjax_t_start_convention"] = t_start_convention
            f.attrs["nlosjax_meta"] = dumps(m.metadata)
    return path
