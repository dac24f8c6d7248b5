"""The ``NLOSDATA`` .mat struct of Ahn et al. (ICCV 2019, github.com/ByeongjooAhn/conv_nlos).

Layout (``loadNLOSDATA.m`` and the mex back-projection ``mexComputeBackprojection_timedelay*``):

* ``transient`` ``(n_x, n_y, n_t)`` for confocal scans, ``(n_l, n_s, n_t)`` for 5D scans;
  ``l``, ``s`` ``(n, 3)`` illumination and sensing points. The mex code walks the transient
  with the point index ``i_1 · n_2 + i_2`` (row-major over the first two axes), which is the
  order of ``l``; for 5D scans pair ``(i_l, i_s)`` has index ``i_l · n_s + i_s`` (laser-major).
* ``times`` ``(n_t,)``: the path length (m) each bin stands for; the mex code interpolates
  linearly between ``times[k]`` and ``times[k+1]``, so ``times[k]`` is the bin centre.
  ``delta`` is the bin width (m of path). Rectified (no device-to-wall legs).
* The wall lies in the plane ``z = target_dist`` and the hidden object is centred at the
  origin, with depth running towards the wall. ``x``, ``y``, ``z`` are the voxel centres of the
  paper's reconstruction grid.

Frame change: ``z' = target_dist − z`` with ``x`` and ``y`` kept, so the wall lands on
``z' = 0`` and the object centre at ``z' = target_dist``. This is a mirror (not a rotation):
it keeps the file's lateral coordinates and indices, so the paper's x–y images and nlosjax's
maximum-intensity projections along z coincide pixel for pixel. Voxel index ``k`` along the
paper's ``z`` becomes index ``n_z − 1 − k`` along nlosjax's ``z'``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import Scan, TimeAxis, VolumeGrid
from ..measurement import Measurement
from ._common import (
    FormatError,
    check_grid_points,
    conversions_join,
    dumps,
    field,
    float_array,
    float_scalar,
)
from ._mat import load_mat, vector

__all__ = ["read_conv_nlos", "paper_grid", "VARIABLE"]

VARIABLE = "NLOSDATA"


def _struct(path, variable):
    variables = load_mat(path)
    s = field(variables, variable, path)
    if not isinstance(s, dict):
        raise FormatError(path, variable, f"expected a 1x1 struct, got {type(s).__name__}")
    return s


def _axis_to_faces(centres, path, name):
    c = float_array(vector(centres), path, name, ndim=1)
    if c.size < 2:
        raise FormatError(path, name, f"expected at least 2 voxel centres, got {c.size}")
    d = np.diff(c)
    if not (np.all(d > 0) and np.allclose(d, d[0], rtol=1e-6, atol=1e-12)):
        raise FormatError(path, name, "voxel centres are not uniformly increasing")
    h = float(d.mean())
    return float(c[0] - h / 2), float(c[-1] + h / 2), int(c.size)


def _grid_from_struct(s, path, var, target_dist):
    """The paper's reconstruction grid moved into the nlosjax frame."""
    x0, x1, nx = _axis_to_faces(field(s, "x", path, where=var), path, f"{var}.x")
    y0, y1, ny = _axis_to_faces(field(s, "y", path, where=var), path, f"{var}.y")
    z0, z1, nz = _axis_to_faces(field(s, "z", path, where=var), path, f"{var}.z")
    lo = [x0, y0, target_dist - z1]
    hi = [x1, y1, target_dist - z0]
    if lo[2] < 0:
        raise FormatError(path, f"{var}.z", f"the grid reaches z = {z1} m, beyond the wall at "
                                            f"target_dist = {target_dist} m")
    return lo, hi, (nx, ny, nz)


def paper_grid(path, *, variable: str = VARIABLE) -> VolumeGrid:
    """The reconstruction grid stored in the file (``x``, ``y``, ``z``), in the nlosjax frame.

    Voxel centres are the file's ``x``, ``y`` and ``target_dist − z``; faces lie half a voxel
    beyond the first and last centres.
    """
    path = Path(path)
    s = _struct(path, variable)
    td = float_scalar(field(s, "target_dist", path, where=variable), path,
                      f"{variable}.target_dist", positive=True)
    lo, hi, shape = _grid_from_struct(s, path, variable, td)
    return VolumeGrid(lo, hi, shape)


def read_conv_nlos(path, *, variable: str = VARIABLE) -> Measurement:
    """Read a conv_nlos ``NLOSDATA`` file (MAT v5/v7 or v7.3) into the nlosjax frame.

    Parameters
    ----------
    path : path-like
    variable : str
        Name of the struct variable (``"NLOSDATA"``).

    Returns
    -------
    Measurement
        Confocal scans get ``grid_shape = (n_x, n_y)`` (x-major, as in the file); 5D scans
        are exhaustive (laser-major) with a grid shape when ``l`` and ``s`` are full lattices.
        Time axis: ``t0 = times[0] − delta/2``, ``bin_width = delta`` (m of path). Metadata
        holds ``suggested_grid`` (the paper's grid, see :func:`paper_grid` and
        :func:`nlosjax.io.suggested_grid`), ``target_dist``, ``obj_name`` and the
        conversions done.
    """
    path = Path(path)
    var = variable
    s = _struct(path, var)

    def get(name):
        return field(s, name, path, where=var)

    transient = float_array(get("transient"), path, f"{var}.transient", ndim=3)
    l = float_array(get("l"), path, f"{var}.l", shape=(None, 3))
    sp = float_array(get("s"), path, f"{var}.s", shape=(None, 3))
    times = float_array(vector(get("times")), path, f"{var}.times", ndim=1)
    delta = float_scalar(get("delta"), path, f"{var}.delta", positive=True)
    confocal = bool(float_scalar(get("is_confocal"), path, f"{var}.is_confocal"))
    td = float_scalar(get("target_dist"), path, f"{var}.target_dist", positive=True)

    n1, n2, n_t = transient.shape
    if times.size != n_t:
        raise FormatError(path, f"{var}.times", f"has {times.size} entries but transient has "
                                                f"{n_t} time bins")
    if n_t > 1 and not np.allclose(np.diff(times), delta, rtol=1e-6, atol=1e-12 * delta):
        raise FormatError(path, f"{var}.times", f"is not uniform with spacing delta = {delta} m")
    for name, pts in (("l", l), ("s", sp)):
        if not np.allclose(pts[:, 2], td, rtol=0, atol=1e-6 * max(td, 1.0)):
            raise FormatError(path, f"{var}.{name}", f"points must lie on the wall z = "
                                                     f"target_dist = {td} m; z spans "
                                                     f"[{pts[:, 2].min()}, {pts[:, 2].max()}]")

    def to_frame(pts):
        out = pts.copy()
        out[:, 2] = td - pts[:, 2]
        out[np.abs(out[:, 2]) < 1e-9, 2] = 0.0  # exactly on the wall after the move
        return out

    t0 = float(times[0] - delta / 2)
    steps = [f"frame: z -> target_dist - z with target_dist = {td} m (wall to z = 0, x and y "
             "kept)", f"time: t0 = times[0] - delta/2 = {t0!r} m (times are bin centres)"]
    data = transient.reshape(n1 * n2, n_t)
    if confocal:
        if l.shape[0] != n1 * n2:
            raise FormatError(path, f"{var}.l", f"has {l.shape[0]} points but transient has "
                                                f"{n1} x {n2} = {n1 * n2} scan positions")
        if not np.allclose(l, sp, rtol=0, atol=1e-9):
            raise FormatError(path, f"{var}.s", "is_confocal is set but s differs from l")
        order = check_grid_points(l.reshape(n1, n2, 3), path, f"{var}.l")
        pts = to_frame(l)
        grid_shape = None
        if order == (0, 1):
            grid_shape = (n1, n2)
        elif order == (1, 0):
            # the file is y-major: transpose data and points to x-major
            data = transient.transpose(1, 0, 2).reshape(n1 * n2, n_t)
            pts = pts.reshape(n1, n2, 3).transpose(1, 0, 2).reshape(-1, 3)
            grid_shape = (n2, n1)
            steps.append("grid: transposed to x-major")
        scan = Scan.confocal(pts, grid_shape=grid_shape)
    else:
        if (n1, n2) != (l.shape[0], sp.shape[0]):
            raise FormatError(path, f"{var}.transient", f"a 5D transient must have shape "
                                                        f"(n_l, n_s, n_t) = ({l.shape[0]}, "
                                                        f"{sp.shape[0]}, n_t), got "
                                                        f"{transient.shape}")
        lg, sg = _lattice_shape(l), _lattice_shape(sp)
        grid_shape = lg + sg if (lg and sg) else None
        scan = Scan.exhaustive(to_frame(l), to_frame(sp), grid_shape=grid_shape)

    meta = {"format": "conv_nlos", "source_file": str(path), "target_dist": repr(td),
            "conversions": conversions_join(*steps)}
    obj = s.get("obj_name")
    if isinstance(obj, str):
        meta["obj_name"] = obj
    if all(k in s for k in ("x", "y", "z")):
        lo, hi, shape = _grid_from_struct(s, path, var, td)
        meta["suggested_grid"] = dumps({"lo": lo, "hi": hi, "shape": list(shape),
                                        "source": "conv_nlos x, y, z (the paper's grid)"})
    return Measurement(scan, TimeAxis(t0, delta, n_t), data, meta)


def _lattice_shape(pts):
    """``(n_x, n_y)`` when ``pts`` is a full x-major lattice, else ``None``."""
    xs, ys = np.unique(pts[:, 0]), np.unique(pts[:, 1])
    if xs.size * ys.size != pts.shape[0]:
        return None
    g = pts.reshape(xs.size, ys.size, 3)
    if check_grid_points(g, "", "") == (0, 1):
        return (int(xs.size), int(ys.size))
    return None
