"""Wall lattices inferred from the scan points themselves.

A scan "is a lattice" when its points, in whatever order they were listed, are the nodes of a
tensor-product grid ``(xs[i], ys[j], z_wall)`` on a plane ``z = z_wall``. The grid methods (LCT,
f-k, the fast confocal backprojection) need exactly that and nothing more, so they ask this
module instead of trusting ``Scan.grid_shape``, which is only a hint: points built with
``Scan.confocal(points)`` from a regular grid carry no shape, points may be listed y-major or
run towards decreasing coordinates (the Stanford files), and float32 coordinates from
``np.linspace`` are uneven at the 1e-7 level.

Everything here is host-side numpy in float64.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["WallLattice", "infer_lattice", "find_lattice"]

# two coordinates closer than this share a lattice line (relative to the points' extent); far
# below any real pitch (a 4096-point line would have a pitch of 2.4e-4 of the extent) and far
# above float32 rounding (6e-8 of the coordinate)
_MERGE_REL = 1e-5
# largest deviation of a point from its lattice node, relative to the pitch
_NODE_REL = 1e-3


@dataclasses.dataclass(frozen=True, eq=False)
class WallLattice:
    """A tensor-product lattice of wall points, inferred from the points.

    Attributes
    ----------
    shape : (n_x, n_y)
    xs, ys : (n_x,), (n_y,) float64 arrays
        Node coordinates (m), strictly increasing.
    z_wall : float
        Depth (m) of the wall plane.
    order : (n_x · n_y,) int array
        ``order[i · n_y + j]`` is the index of the point at node ``(i, j)``: the points taken
        in this order are x-major with both coordinates increasing.
    uniform : (bool, bool)
        Whether the nodes are evenly spaced along x (y) to ``_NODE_REL`` of the pitch.
    max_deviation : float
        Largest distance (m) of a point from its node (float32 rounding, jitter).
    """

    shape: tuple[int, int]
    xs: np.ndarray
    ys: np.ndarray
    z_wall: float
    order: np.ndarray
    uniform: tuple[bool, bool]
    max_deviation: float

    @property
    def pitch(self) -> tuple[float, float]:
        """Mean node spacing (m) along x and y."""
        return tuple(float((a[-1] - a[0]) / (len(a) - 1)) for a in (self.xs, self.ys))

    @property
    def origin(self) -> tuple[float, float]:
        """Position (m) of node ``(0, 0)``."""
        return float(self.xs[0]), float(self.ys[0])

    @property
    def is_identity(self) -> bool:
        """Whether the points are already listed x-major with increasing coordinates."""
        return bool(np.array_equal(self.order, np.arange(self.order.size)))


def _lines(v: np.ndarray, merge: float):
    """Cluster 1-D coordinates into lines: ``(labels, centres)`` with centres increasing."""
    idx = np.argsort(v, kind="stable")
    s = v[idx]
    new = np.concatenate([[True], np.diff(s) > merge])
    lab_sorted = np.cumsum(new) - 1
    labels = np.empty_like(lab_sorted)
    labels[idx] = lab_sorted
    centres = np.bincount(labels, weights=v) / np.bincount(labels)
    return labels, centres


def infer_lattice(points, name: str = "scan points") -> WallLattice:
    """The tensor-product lattice of ``points``, or a ``ValueError`` saying why they are not one.

    Parameters
    ----------
    points : (n, 3) array
        Wall points (m), in any order.
    name : str
        Name used in error messages.

    Returns
    -------
    WallLattice
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"{name}: expected (n, 3) points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: non-finite coordinates")
    n = len(p)
    extent = float(max(np.ptp(p[:, 0]), np.ptp(p[:, 1]), 1e-12))
    scale = float(np.max(np.abs(p[:, :2]))) if n else 1.0
    merge = max(_MERGE_REL * extent, 64 * np.finfo(np.float32).eps * scale)
    lx, xs = _lines(p[:, 0], merge)
    ly, ys = _lines(p[:, 1], merge)
    n_x, n_y = len(xs), len(ys)
    if n_x < 2 or n_y < 2:
        raise ValueError(f"{name}: the {n} points lie on {n_x} x-line(s) and {n_y} y-line(s); "
                         "a wall lattice needs at least 2 of each")
    if n_x * n_y != n:
        raise ValueError(f"{name}: the {n} points are not a complete lattice: they lie on {n_x} "
                         f"distinct x and {n_y} distinct y coordinates ({n_x * n_y} nodes), e.g. "
                         "jittered or scattered points (the voxel-driven methods take them)")
    node = lx * n_y + ly
    counts = np.bincount(node, minlength=n)
    if np.any(counts != 1):
        k = int(np.argmax(counts != 1))
        raise ValueError(f"{name}: not a complete lattice: node ({k // n_y}, {k % n_y}) at "
                         f"({xs[k // n_y]:.6g}, {ys[k % n_y]:.6g}) m holds {int(counts[k])} "
                         "points")
    order = np.argsort(node, kind="stable")
    dev = float(np.max(np.hypot(p[:, 0] - xs[lx], p[:, 1] - ys[ly])))
    pitch = min(float(np.min(np.diff(xs))), float(np.min(np.diff(ys))))
    z = p[:, 2]
    if np.ptp(z) > _NODE_REL * pitch + 64 * np.finfo(np.float32).eps * max(1.0, np.max(abs(z))):
        raise ValueError(f"{name}: the relay wall is not planar: the points span z = "
                         f"[{z.min():.4g}, {z.max():.4g}] m (pitch {pitch:.4g} m)")

    def even(a):
        step = (a[-1] - a[0]) / (len(a) - 1)
        return bool(np.max(np.abs(a - (a[0] + step * np.arange(len(a))))) <= _NODE_REL * step)

    return WallLattice((n_x, n_y), xs, ys, float(np.mean(z)), order, (even(xs), even(ys)), dev)


def find_lattice(points) -> WallLattice | None:
    """:func:`infer_lattice`, or ``None`` where the points are not a planar lattice."""
    try:
        return infer_lattice(points)
    except ValueError:
        return None
