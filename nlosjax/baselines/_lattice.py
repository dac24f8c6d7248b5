"""Confocal scan lattices and the resampling shared by the grid methods (LCT, f-k, fast BP).

A *confocal lattice* is a confocal scan whose points form a regular ``(n_x, n_y)`` grid on a
planar wall ``z = z_wall``: node ``(i, j)`` at ``(x0 + i·dx, y0 + j·dy, z_wall)``, the points
listed in any order (inferred by :mod:`nlosjax.lattice`). The
Stanford files (points ``linspace(-w, w, N)``) and :meth:`nlosjax.Scan.grid` (pixel centres)
are both lattices; only the pitch and the origin differ.

Geometry is checked on the host in float64 (numpy); the resampling helpers are JAX.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import Scan, TimeAxis, VolumeGrid
from ..lattice import infer_lattice
from ..measurement import Measurement

__all__ = ["ConfocalLattice", "confocal_lattice", "lattice_grid", "lattice_data",
           "box_resample", "lateral_resample", "interp_matrix", "grid_axes_np",
           "resolve_dtype"]

# tolerances, relative to the lattice pitch
_POS_TOL = 1e-4


@dataclasses.dataclass(frozen=True)
class ConfocalLattice:
    """A regular confocal scan grid on the plane ``z = z_wall``.

    Attributes
    ----------
    shape : (n_x, n_y)
    origin : (x0, y0)
        Position (m) of lattice node ``(0, 0)``, the smallest coordinates (pitches are > 0).
    pitch : (dx, dy)
        Point spacing (m), > 0.
    z_wall : float
        Depth (m) of the wall plane.
    order : tuple of int or None
        Pair index of each lattice node, x-major with increasing coordinates (``None``: the
        pairs already are); it also covers scans listed y-major or towards decreasing x, y.
    """

    shape: tuple[int, int]
    origin: tuple[float, float]
    pitch: tuple[float, float]
    z_wall: float
    order: tuple[int, ...] | None = None

    def axes(self):
        """Lattice coordinates along x and y (m), two 1-D float64 arrays."""
        return tuple(self.origin[a] + self.pitch[a] * np.arange(self.shape[a]) for a in (0, 1))

    @property
    def extent(self):
        """``((x_min, x_max), (y_min, y_max))`` of the lattice points (m)."""
        return tuple((self.origin[a], self.origin[a] + self.pitch[a] * (self.shape[a] - 1))
                     for a in (0, 1))


def _problem(scan: Scan) -> str | None:
    """Why ``scan`` is not confocal (None when it is); the lattice is checked by inference."""
    if not isinstance(scan, Scan):
        return f"expected a nlosjax.Scan, got {type(scan).__name__}"
    if scan.kind != "confocal":
        return (f"the scan is {scan.kind!r}, not confocal (convert non-confocal data with "
                "nlosjax.baselines.nmo_to_confocal first)")
    return None


def confocal_lattice(scan: Scan, name: str = "measurement.scan") -> ConfocalLattice:
    """The lattice of a confocal scan on a planar wall, or a ValueError naming the problem.

    The lattice is inferred from the points (:func:`nlosjax.lattice.infer_lattice`): any
    order, either handedness, float32-rounded coordinates; ``Scan.grid_shape`` is not needed.

    Parameters
    ----------
    scan : Scan
        Confocal scan whose points form an evenly spaced ``n_x × n_y`` lattice.
    name : str
        Name used in error messages.
    """
    why = _problem(scan)
    if why is not None:
        raise ValueError(f"{name}: {why}")
    wl = infer_lattice(scan.sensor_points, f"{name}.sensor_points")
    if not all(wl.uniform):
        axis = "xy"[wl.uniform.index(False)]
        raise ValueError(f"{name}.sensor_points: the {wl.shape[0]}×{wl.shape[1]} grid is not "
                         f"evenly spaced along {axis}; grid methods (LCT, f-k) need uniform "
                         "spacing (the voxel-driven methods take any points)")
    order = None if wl.is_identity else tuple(int(i) for i in wl.order)
    return ConfocalLattice(wl.shape, wl.origin, wl.pitch, wl.z_wall, order)


def lattice_data(meas, lat: ConfocalLattice):
    """Transients on the lattice, ``(n_x, n_y, n_bins)``, x-major with increasing coordinates,
    from a Measurement or its ``(n_pairs, n_bins)`` data array (traced or not)."""
    d = meas.data if isinstance(meas, Measurement) else meas
    if lat.order is not None:
        d = jnp.take(d, np.asarray(lat.order), axis=0)
    return jnp.reshape(d, lat.shape + (d.shape[-1],))


def lattice_grid(scan: Scan, time: TimeAxis, *, z_range=None, voxel_size=None,
                 max_nz: int = 512) -> VolumeGrid:
    """The voxel grid whose lateral voxel centres are the scan points (LCT's native lattice).

    Parameters
    ----------
    scan : Scan
        Confocal grid scan on a planar wall.
    time : TimeAxis
        Time axis (m of path); sets the default depth range ``(w/2, t_end/2)`` beyond the wall.
    z_range : (z_min, z_max), optional
        Depth range (m, world z) of the grid.
    voxel_size : float, optional
        Depth voxel (m); half a bin (``w/2``) by default.
    max_nz : int
        Upper bound on the number of depth voxels.
    """
    lat = confocal_lattice(scan, "scan")
    w = float(time.bin_width)
    if z_range is None:
        z_range = (lat.z_wall + w / 2, lat.z_wall + max(float(time.t_end) / 2, w))
    z0, z1 = (float(v) for v in z_range)
    h = w / 2 if voxel_size is None else float(voxel_size)
    if not (h > 0 and z1 > z0):
        raise ValueError(f"z_range, voxel_size: expected z_max > z_min and a positive voxel, got "
                         f"{z_range}, {voxel_size}")
    nz = int(min(max(1, round((z1 - z0) / h)), max_nz))
    (xa, xb), (ya, yb) = lat.extent
    dx, dy = lat.pitch
    return VolumeGrid([xa - dx / 2, ya - dy / 2, z0], [xb + dx / 2, yb + dy / 2, z1],
                      (lat.shape[0], lat.shape[1], nz))


def resolve_dtype(data, dtype, default=jnp.float32):
    """The real computation dtype: ``dtype`` if given, else ``default``."""
    dt = jnp.dtype(default if dtype is None else dtype)
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"dtype: expected a floating dtype, got {dt}")
    if dt not in (jnp.float32, jnp.float64):  # what XLA's FFTs take
        raise ValueError(f"dtype: expected float32 or float64 (the FFTs take no other), got {dt}")
    if dt == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype: float64 needs jax.config.update('jax_enable_x64', True)")
    return dt


# ---------------------------------------------------------------------------------------------
# resampling (JAX)
# ---------------------------------------------------------------------------------------------
def box_resample(values, src_edges, dst_edges):
    """Integral-preserving resampling of a piecewise-constant density along the last axis.

    ``values[..., k]`` is the *mass* of source bin ``[src_edges[k], src_edges[k+1])``; the
    result holds the mass of every destination bin ``[dst_edges[j], dst_edges[j+1])``
    (mass outside the source range is zero). The cumulative mass is interpolated linearly
    (``jnp.interp``), which is exact for a density constant within each source bin.

    Parameters
    ----------
    values : (..., n_src) array
    src_edges : (n_src + 1,) increasing array
    dst_edges : (n_dst + 1,) increasing array

    Returns
    -------
    (..., n_dst) array
    """
    zero = jnp.zeros(values.shape[:-1] + (1,), values.dtype)
    cum = jnp.concatenate([zero, jnp.cumsum(values, axis=-1)], axis=-1)
    flat = cum.reshape(-1, cum.shape[-1])
    at = jax.vmap(lambda c: jnp.interp(dst_edges, src_edges, c))(flat)
    out = jnp.diff(at, axis=-1)
    return out.reshape(values.shape[:-1] + (dst_edges.shape[0] - 1,))


def grid_axes_np(grid: VolumeGrid):
    """Voxel-centre coordinates of ``grid`` along x, y, z as float64 numpy arrays (m)."""
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    return tuple(lo[a] + (np.arange(n) + 0.5) * (hi[a] - lo[a]) / n
                 for a, n in enumerate(grid.shape))


def interp_matrix(pos, n):
    """``(len(pos), n)`` weights of linear interpolation at fractional indices ``pos``.

    Row ``a`` holds the ``np.interp`` weights of index position ``pos[a]`` (clamped to
    ``[0, n-1]``) on the samples ``0 .. n-1``.
    """
    eye = np.eye(n)
    return np.stack([np.interp(np.asarray(pos, np.float64), np.arange(n), eye[k])
                     for k in range(n)], axis=1)


def lateral_resample(vol, lat: ConfocalLattice, grid: VolumeGrid):
    """Bilinear resampling of a lattice volume ``(n_x, n_y, n_z)`` onto the grid's columns.

    Columns farther than half a pitch outside the lattice are zero; columns within half a pitch
    of its edge take the edge value. A grid whose columns are the lattice points gets the
    volume back unchanged.
    """
    gx, gy, _ = grid_axes_np(grid)
    ix = (gx - lat.origin[0]) / lat.pitch[0]
    iy = (gy - lat.origin[1]) / lat.pitch[1]
    n_x, n_y = lat.shape
    if (len(ix) == n_x and len(iy) == n_y and np.allclose(ix, np.arange(n_x), atol=1e-6)
            and np.allclose(iy, np.arange(n_y), atol=1e-6)):
        return vol
    okx = (ix >= -0.5) & (ix <= n_x - 0.5)
    oky = (iy >= -0.5) & (iy <= n_y - 0.5)
    wx = interp_matrix(ix, n_x) * okx[:, None]
    wy = interp_matrix(iy, n_y) * oky[:, None]
    dt = vol.dtype
    return jnp.einsum("ai,bj,ijk->abk", jnp.asarray(wx, dt), jnp.asarray(wy, dt), vol)
