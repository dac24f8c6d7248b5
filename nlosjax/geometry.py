"""Geometry of an NLOS capture: time axis, scan pattern on the relay wall, hidden volume.

Frames and units follow ``CONVENTIONS.md``: metres everywhere, time as optical path length
(c·t), relay wall in the plane z = 0 with the hidden scene at z > 0.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validate as V

__all__ = ["TimeAxis", "Scan", "VolumeGrid"]


class TimeAxis(eqx.Module):
    """Uniform time axis in metres of optical path.

    Bin ``k`` covers path lengths ``[t0 + k·w, t0 + (k+1)·w)``; its centre is
    ``t0 + (k + ½)·w``.

    Parameters
    ----------
    t0 : float
        Path length (m) at the start of bin 0. Differentiable.
    bin_width : float
        Bin width ``w`` (m of path), > 0. Differentiable.
    n_bins : int
        Number of bins (static).
    """

    t0: Float[Array, ""]
    bin_width: Float[Array, ""]
    n_bins: int = eqx.field(static=True)

    def __init__(self, t0, bin_width, n_bins):
        self.t0 = V.check_scalar(t0, "TimeAxis.t0")
        self.bin_width = V.check_scalar(bin_width, "TimeAxis.bin_width", positive=True)
        self.n_bins = V.check_positive_int(n_bins, "TimeAxis.n_bins")

    @property
    def t_end(self):
        """Path length (m) at the end of the last bin."""
        return self.t0 + self.n_bins * self.bin_width

    def edges(self) -> Float[Array, " n_bins+1"]:
        return self.t0 + self.bin_width * jnp.arange(self.n_bins + 1, dtype=self.t0.dtype)

    def centers(self) -> Float[Array, " n_bins"]:
        return self.t0 + self.bin_width * (jnp.arange(self.n_bins, dtype=self.t0.dtype) + 0.5)

    def crop(self, start: int, stop: int) -> TimeAxis:
        """The sub-axis of bins ``start .. stop-1``."""
        if not (0 <= start < stop <= self.n_bins):
            raise ValueError(
                f"TimeAxis.crop: expected 0 <= start < stop <= {self.n_bins}, got {start}, {stop}"
            )
        t0, w = V.values(self.t0), V.values(self.bin_width)
        if t0 is not None and w is not None:  # host arithmetic: no eager op to compile
            return TimeAxis(t0 + np.asarray(start, t0.dtype) * w, self.bin_width, stop - start)
        return TimeAxis(self.t0 + start * self.bin_width, self.bin_width, stop - start)


def _check_normals(normals, n: int, name: str):
    if normals is None:
        return jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0]), (n, 3))
    arr = V.as_float_array(normals, name)
    if arr.ndim == 1:
        arr = jnp.broadcast_to(arr, (n, 3)) if arr.shape == (3,) else arr
    if arr.shape != (n, 3):
        raise ValueError(f"{name}: expected shape ({n}, 3) or (3,), got {tuple(arr.shape)}")
    V.check_finite(arr, name)
    v = V.values(arr)
    if v is not None:
        if bool(np.any(np.linalg.norm(v, axis=-1) == 0)):
            raise ValueError(f"{name}: contains a zero-length normal")
        if bool(np.any(v[:, 2] <= 0)):
            raise ValueError(
                f"{name}: every wall normal must point into the hidden scene (positive z "
                "component); the wall is in z = 0 with the scene at z > 0"
            )
        sharding = getattr(arr, "sharding", None)
        if sharding is None or len(sharding.device_set) == 1:
            # on the host (no eager op to compile); sharded normals keep their sharding
            return jnp.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True))
    return arr / jnp.linalg.norm(arr, axis=-1, keepdims=True)


class Scan(eqx.Module):
    """Illumination/sensing pairs on the relay wall.

    Build with one of the constructors; do not call ``Scan(...)`` directly unless you know the
    field layout. Pairs are laser-major for exhaustive scans: pair ``p = i·n_s + j`` joins
    laser point ``i`` and sensor point ``j``. Exhaustive scans stay factored: the
    ``(n_pairs, 3)`` arrays are only materialised when :attr:`lasers`/:attr:`sensors` are read.

    Attributes
    ----------
    kind : {"confocal", "exhaustive", "pairs"}
    laser_points : (n_l, 3) array or None
        Laser points (m); ``None`` for confocal scans (they equal the sensor points).
    sensor_points : (n_s, 3) array
        Sensor points (m).
    laser_normals, sensor_normals : arrays like the points
        Unit wall normals at the points, pointing into the hidden scene.
    grid_shape : tuple or None
        Shape of the regular grid the scan was taken on, e.g. ``(n_x, n_y)`` for confocal and
        ``(n_lx, n_ly, n_sx, n_sy)`` for 5D; ``None`` for irregular scans.
    """

    KINDS: ClassVar[tuple[str, ...]] = ("confocal", "exhaustive", "pairs")

    kind: str = eqx.field(static=True)
    laser_points: Float[Array, "n_l 3"] | None
    sensor_points: Float[Array, "n_s 3"]
    laser_normals: Float[Array, "n_l 3"] | None
    sensor_normals: Float[Array, "n_s 3"]
    grid_shape: tuple[int, ...] | None = eqx.field(static=True)

    def __init__(
        self,
        kind,
        laser_points,
        sensor_points,
        laser_normals=None,
        sensor_normals=None,
        grid_shape=None,
    ):
        if kind not in self.KINDS:
            raise ValueError(f"Scan.kind: expected one of {self.KINDS}, got {kind!r}")
        self.kind = kind
        self.sensor_points = V.check_points(sensor_points, "Scan.sensor_points")
        n_s = self.sensor_points.shape[0]
        self.sensor_normals = _check_normals(sensor_normals, n_s, "Scan.sensor_normals")
        if kind == "confocal":
            if laser_points is not None or laser_normals is not None:
                raise ValueError("Scan.laser_points: a confocal scan keeps only sensor_points")
            self.laser_points = None
            self.laser_normals = None
        else:
            self.laser_points = V.check_points(laser_points, "Scan.laser_points")
            n_l = self.laser_points.shape[0]
            self.laser_normals = _check_normals(laser_normals, n_l, "Scan.laser_normals")
            if kind == "pairs" and n_l != n_s:
                raise ValueError(
                    f"Scan.pairs: lasers and sensors must have the same length, got {n_l} "
                    f"lasers and {n_s} sensors"
                )
        if grid_shape is not None:
            grid_shape = V.check_shape_tuple(grid_shape, "Scan.grid_shape")
            if int(np.prod(grid_shape)) != self.n_pairs:
                raise ValueError(
                    f"Scan.grid_shape: {grid_shape} holds {int(np.prod(grid_shape))} points, "
                    f"but the scan has {self.n_pairs} pairs"
                )
        self.grid_shape = grid_shape

    # -- constructors -------------------------------------------------------------------------
    @classmethod
    def confocal(cls, points, normals=None, grid_shape=None) -> Scan:
        """Confocal scan: laser and sensor at the same points, ``(n, 3)``."""
        return cls("confocal", None, points, None, normals, grid_shape)

    @classmethod
    def exhaustive(
        cls, lasers, sensors, laser_normals=None, sensor_normals=None, grid_shape=None
    ) -> Scan:
        """Every laser point with every sensor point (5D); pairs laser-major."""
        return cls("exhaustive", lasers, sensors, laser_normals, sensor_normals, grid_shape)

    @classmethod
    def single_laser(cls, laser, sensors, laser_normal=None, sensor_normals=None,
                     grid_shape=None) -> Scan:
        """One laser point (3,) with a set of sensor points (n, 3)."""
        laser = V.as_float_array(laser, "Scan.laser")
        if laser.shape != (3,):
            raise ValueError(f"Scan.laser: expected shape (3,), got {tuple(laser.shape)}")
        ln = None if laser_normal is None else jnp.reshape(jnp.asarray(laser_normal), (1, 3))
        return cls("exhaustive", laser[None], sensors, ln, sensor_normals, grid_shape)

    @classmethod
    def pairs(cls, lasers, sensors, laser_normals=None, sensor_normals=None,
              grid_shape=None) -> Scan:
        """Explicit pairs: ``lasers[p]`` with ``sensors[p]``, both ``(n, 3)``."""
        return cls("pairs", lasers, sensors, laser_normals, sensor_normals, grid_shape)

    @classmethod
    def grid(cls, center, width, shape, z=0.0):
        """``(n_x·n_y, 3)`` points at the pixel centres of a ``width``-metre square (full width).

        Points are ordered x-major (index ``i·n_y + j`` for x index ``i``, y index ``j``).
        """
        shape = V.check_shape_tuple(shape, "Scan.grid.shape", ndim=2)
        wx, wy = (width, width) if np.ndim(width) == 0 else tuple(width)
        cx, cy = center
        xs = cx + (np.arange(shape[0]) + 0.5) / shape[0] * wx - wx / 2
        ys = cy + (np.arange(shape[1]) + 0.5) / shape[1] * wy - wy / 2
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=-1)

    # -- derived ------------------------------------------------------------------------------
    @property
    def n_lasers(self) -> int:
        pts = self.sensor_points if self.laser_points is None else self.laser_points
        return pts.shape[0]

    @property
    def n_sensors(self) -> int:
        return self.sensor_points.shape[0]

    @property
    def n_pairs(self) -> int:
        if self.kind == "exhaustive":
            return self.n_lasers * self.n_sensors
        return self.n_sensors

    @property
    def lasers(self) -> Float[Array, "n_pairs 3"]:
        """Laser point of every pair, ``(n_pairs, 3)`` (materialised)."""
        if self.kind == "confocal":
            return self.sensor_points
        if self.kind == "exhaustive":
            return jnp.repeat(self.laser_points, self.n_sensors, axis=0)
        return self.laser_points

    @property
    def sensors(self) -> Float[Array, "n_pairs 3"]:
        """Sensor point of every pair, ``(n_pairs, 3)`` (materialised)."""
        if self.kind == "exhaustive":
            return jnp.tile(self.sensor_points, (self.n_lasers, 1))
        return self.sensor_points

    @property
    def pair_laser_normals(self):
        if self.kind == "confocal":
            return self.sensor_normals
        if self.kind == "exhaustive":
            return jnp.repeat(self.laser_normals, self.n_sensors, axis=0)
        return self.laser_normals

    @property
    def pair_sensor_normals(self):
        if self.kind == "exhaustive":
            return jnp.tile(self.sensor_normals, (self.n_lasers, 1))
        return self.sensor_normals

    def all_points(self):
        """Every distinct wall point of the scan, ``(n, 3)``."""
        if self.laser_points is None:
            return self.sensor_points
        return jnp.concatenate([self.laser_points, self.sensor_points], axis=0)

    def as_pairs(self) -> Scan:
        """The same scan as an explicit list of pairs."""
        return Scan.pairs(self.lasers, self.sensors, self.pair_laser_normals,
                          self.pair_sensor_normals, self.grid_shape)

    def astype(self, dtype) -> Scan:
        def cast(x):
            return None if x is None else x.astype(dtype)

        return eqx.tree_at(
            lambda s: (s.laser_points, s.sensor_points, s.laser_normals, s.sensor_normals),
            self,
            tuple(cast(x) for x in (self.laser_points, self.sensor_points,
                                    self.laser_normals, self.sensor_normals)),
            is_leaf=lambda x: x is None,
        )


class VolumeGrid(eqx.Module):
    """Axis-aligned voxel box in the hidden space.

    Faces at ``lo`` and ``hi`` (3-vectors, m); ``shape = (n_x, n_y, n_z)``; voxel ``i`` along
    an axis has its centre at ``lo + (i + ½)·(hi − lo)/n``. Albedo arrays are indexed
    ``[x, y, z]``.
    """

    lo: Float[Array, 3]
    hi: Float[Array, 3]
    shape: tuple[int, int, int] = eqx.field(static=True)

    def __init__(self, lo, hi, shape):
        lo = V.as_float_array(lo, "VolumeGrid.lo")
        hi = V.as_float_array(hi, "VolumeGrid.hi")
        for name, v in (("VolumeGrid.lo", lo), ("VolumeGrid.hi", hi)):
            if v.shape != (3,):
                raise ValueError(f"{name}: expected a 3-vector (x, y, z) in metres, got shape "
                                 f"{tuple(v.shape)}")
            V.check_finite(v, name)
        self.shape = V.check_shape_tuple(shape, "VolumeGrid.shape", ndim=3)
        lo_v, hi_v = V.values(lo), V.values(hi)
        if lo_v is not None and hi_v is not None:
            if bool(np.any(hi_v <= lo_v)):
                raise ValueError(f"VolumeGrid: expected lo < hi on every axis, got lo={lo_v}"
                                 f", hi={hi_v}")
            if float(lo_v[2]) < 0:
                raise ValueError(
                    f"VolumeGrid.lo: z = {float(lo_v[2]):.4g} m lies behind the relay wall; the "
                    "hidden volume must be at z >= 0 (wall in the plane z = 0)"
                )
        self.lo = lo
        self.hi = hi

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    # Concrete corners are computed on the host: each eager jnp op compiles a program of its
    # own on first use, and these small ones cost 0.3 s of a fresh process's first plan.
    def _host_lo_size(self):
        """``(lo, voxel size)`` as numpy arrays when the corners are concrete, else ``None``."""
        lo, hi = V.values(self.lo), V.values(self.hi)
        return None if lo is None or hi is None else (lo, (hi - lo) / np.asarray(self.shape,
                                                                                 lo.dtype))

    @property
    def voxel_size(self) -> Float[Array, 3]:
        host = self._host_lo_size()
        if host is not None:
            return jnp.asarray(host[1])
        return (self.hi - self.lo) / jnp.asarray(self.shape, dtype=self.lo.dtype)

    def axes(self, dtype=None):
        """Voxel-centre coordinates along x, y, z: three 1-D arrays (m)."""
        dtype = dtype or self.lo.dtype
        host = self._host_lo_size()
        if host is not None:
            dt = np.dtype(dtype)
            lo, size = (a.astype(dt) for a in host)
            return tuple(jnp.asarray(lo[a] + (np.arange(n, dtype=dt) + 0.5) * size[a])
                         for a, n in enumerate(self.shape))
        lo, size = self.lo.astype(dtype), self.voxel_size.astype(dtype)
        return tuple(lo[a] + (jnp.arange(n, dtype=dtype) + 0.5) * size[a]
                     for a, n in enumerate(self.shape))

    def centers(self) -> Float[Array, "n_x n_y n_z 3"]:
        xs, ys, zs = self.axes()
        X, Y, Z = jnp.meshgrid(xs, ys, zs, indexing="ij")
        return jnp.stack([X, Y, Z], axis=-1)

    def astype(self, dtype) -> VolumeGrid:
        return eqx.tree_at(lambda g: (g.lo, g.hi), self,
                           (self.lo.astype(dtype), self.hi.astype(dtype)))
