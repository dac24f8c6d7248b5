"""Hidden scenes with known ground truth: meshes, procedural shapes, samples, voxels, depth maps.

Everything here is plain numpy + trimesh (no JAX): scenes are built once, sampled into surface
points for :func:`nlosjax.simulate.render_points`, and turned into the ground truth that the
metrics compare against (an albedo volume on a :class:`~nlosjax.VolumeGrid`, a depth map per
``(x, y)`` column).

Frame (``CONVENTIONS.md``): metres, relay wall in the plane ``z = 0``, hidden scene at ``z > 0``.
Planar shapes are built in the plane ``z = const`` facing the wall (face normals ``(0, 0, -1)``)
and read correctly in a maximum-intensity projection plotted with ``x`` to the right and ``y``
up.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import trimesh

from ..geometry import VolumeGrid

__all__ = [
    "SurfaceSamples",
    "Scene",
    "load_mesh",
    "place_mesh",
    "rotation_matrix",
    "plane",
    "disk",
    "sphere",
    "letter_s",
    "text_mesh",
    "depth_steps",
    "resolution_chart",
    "point_targets",
    "sample_surface",
    "voxelize",
    "depth_map",
    "grid_axes",
]

FACING_WALL = np.array([0.0, 0.0, -1.0])


# ---------------------------------------------------------------------------------------------
# containers
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SurfaceSamples:
    """Oriented surface samples: the input of :func:`nlosjax.simulate.render_points`.

    Attributes
    ----------
    points : (n, 3) float64 array
        Sample positions (m).
    normals : (n, 3) float64 array
        Unit surface normals.
    albedo : (n,) float64 array
        Albedo of each sample (dimensionless, >= 0).
    area : (n,) float64 array
        Surface area each sample stands for (m²); sums to the sampled surface area.
    """

    points: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    area: np.ndarray

    def __post_init__(self):
        pts = _check_points(self.points, "SurfaceSamples.points")
        n = pts.shape[0]
        normals = np.asarray(self.normals, np.float64)
        if normals.shape != (n, 3) or not np.all(np.isfinite(normals)):
            raise ValueError(f"SurfaceSamples.normals: expected finite values of shape ({n}, 3), "
                             f"got shape {normals.shape}")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "normals", normals)
        for name in ("albedo", "area"):
            v = np.asarray(getattr(self, name), np.float64)
            if v.shape != (n,):
                raise ValueError(f"SurfaceSamples.{name}: expected shape ({n},), got {v.shape}")
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"SurfaceSamples.{name}: expected finite values >= 0")
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return int(np.asarray(self.points).shape[0])

    @property
    def total_area(self) -> float:
        """Sampled surface area (m²)."""
        return float(np.sum(self.area))

    def concatenate(self, *others: SurfaceSamples) -> SurfaceSamples:
        """These samples followed by ``others``."""
        parts = (self, *others)
        return SurfaceSamples(*(np.concatenate([np.asarray(getattr(p, f)) for p in parts])
                                for f in ("points", "normals", "albedo", "area")))


@dataclasses.dataclass(frozen=True)
class Scene:
    """A triangle mesh with an albedo per face.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Every part of the scene in one mesh (m, world frame).
    face_albedo : (n_faces,) float64 array
        Albedo of each face (>= 0).
    name : str
        Label used in plots and tables.
    """

    mesh: trimesh.Trimesh
    face_albedo: np.ndarray
    name: str = "scene"

    def __post_init__(self):
        _check_mesh(self.mesh, "Scene.mesh")
        fa = np.asarray(self.face_albedo, np.float64)
        if fa.shape != (len(self.mesh.faces),):
            raise ValueError(f"Scene.face_albedo: expected shape ({len(self.mesh.faces)},), got "
                             f"{fa.shape}")
        if not np.all(np.isfinite(fa)) or np.any(fa < 0):
            raise ValueError("Scene.face_albedo: expected finite albedos >= 0")
        object.__setattr__(self, "face_albedo", fa)

    @classmethod
    def from_parts(cls, *parts, name: str = "scene") -> Scene:
        """Combine meshes: each part is a ``Trimesh``, a ``Scene`` or a ``(Trimesh, albedo)``."""
        meshes, albedos = [], []
        for i, part in enumerate(parts):
            if isinstance(part, Scene):
                mesh, fa = part.mesh, part.face_albedo
            elif isinstance(part, trimesh.Trimesh):
                mesh, fa = part, 1.0
            elif isinstance(part, tuple) and len(part) == 2:
                mesh, fa = part
            else:
                raise ValueError(f"parts[{i}]: expected a Trimesh, a Scene or (Trimesh, albedo), "
                                 f"got {type(part).__name__}")
            _check_mesh(mesh, f"parts[{i}]")
            fa = np.broadcast_to(np.asarray(fa, np.float64), (len(mesh.faces),))
            meshes.append(mesh)
            albedos.append(fa)
        if not meshes:
            raise ValueError("Scene.from_parts: expected at least one part")
        vertices, faces, offset = [], [], 0
        for m in meshes:
            vertices.append(np.asarray(m.vertices, np.float64))
            faces.append(np.asarray(m.faces) + offset)
            offset += len(m.vertices)
        # process=False keeps the face order, so the albedo array stays aligned with the faces
        mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
        return cls(mesh, np.concatenate(albedos), name)

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` bounding box (m)."""
        return np.asarray(self.mesh.bounds)

    def sample(self, n: int, seed=0, method: str = "stratified") -> SurfaceSamples:
        """Area-weighted surface samples; see :func:`sample_surface`."""
        return sample_surface(self.mesh, n, seed=seed, face_albedo=self.face_albedo,
                              method=method)

    def voxelize(self, grid: VolumeGrid, mode: str = "area", **kw) -> np.ndarray:
        """Ground-truth albedo volume; see :func:`voxelize`."""
        return voxelize(self.mesh, grid, mode=mode, face_albedo=self.face_albedo, **kw)

    def depth_map(self, grid: VolumeGrid):
        """Ground-truth depth per ``(x, y)`` column; see :func:`depth_map`."""
        return depth_map(self.mesh, grid, face_albedo=self.face_albedo)


# ---------------------------------------------------------------------------------------------
# checks
# ---------------------------------------------------------------------------------------------
def _check_points(x, name):
    arr = np.asarray(x, np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (n, 3) in metres, got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: is empty (no points)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _check_mesh(mesh, name="mesh"):
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{name}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError(f"{name}: the mesh is empty (no faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{name}: vertices contain non-finite values")
    if not float(mesh.area) > 0:
        raise ValueError(f"{name}: the mesh has zero surface area")
    return mesh


def _check_in_front(mesh, name="mesh"):
    zmin = float(np.min(mesh.vertices[:, 2]))
    if zmin <= 0:
        raise ValueError(f"{name}: vertices reach z = {zmin:.4g} m, at or behind the relay wall; "
                         "the hidden scene must lie at z > 0 (place it with place_mesh)")


# ---------------------------------------------------------------------------------------------
# loading and placement
# ---------------------------------------------------------------------------------------------
def _strip_ply_body_comments(data: bytes) -> bytes:
    """Drop ``comment`` lines from the body of an ASCII PLY file.

    Some files in circulation (the Stanford ``bun_zipper_res*.ply``) mark removed faces by
    turning their lines into comments, which is not valid PLY and breaks trimesh's reader.
    """
    head, sep, body = data.partition(b"end_header")
    if not sep or b"ascii" not in head:
        return data
    nl = body.find(b"\n")
    first, rest = body[: nl + 1], body[nl + 1:]
    kept = [ln for ln in rest.split(b"\n") if not ln.lstrip().startswith(b"comment")]
    return head + sep + first + b"\n".join(kept)


def load_mesh(path, *, fix_normals: bool = False) -> trimesh.Trimesh:
    """Load a triangle mesh (.obj, .ply, .stl, .off, .glb, ...) with trimesh.

    A file holding a scene of several meshes is flattened into one mesh.

    Parameters
    ----------
    path : str or Path
    fix_normals : bool
        Make the winding consistent and the normals point outwards (watertight meshes).

    Returns
    -------
    trimesh.Trimesh
        In the file's own frame and units; move it into the hidden space with
        :func:`place_mesh`.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"mesh file {path} does not exist")
    data = path.read_bytes()
    ftype = path.suffix.lstrip(".").lower()
    if ftype == "ply":
        data = _strip_ply_body_comments(data)
    try:
        mesh = trimesh.load(io.BytesIO(data), file_type=ftype, force="mesh")
    except Exception as exc:
        raise ValueError(f"{path}: trimesh could not read the mesh ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{path}: expected a triangle mesh, got {type(mesh).__name__}")
    _check_mesh(mesh, str(path))
    if fix_normals:
        mesh.fix_normals()
    return mesh


def rotation_matrix(rotation) -> np.ndarray:
    """A 3×3 rotation from ``None`` (identity), Euler angles or a matrix.

    Parameters
    ----------
    rotation : None, (3,) or (3, 3)
        Euler angles ``(a_x, a_y, a_z)`` in degrees, applied about the fixed x, then y, then z
        axes; or a rotation matrix.
    """
    if rotation is None:
        return np.eye(3)
    r = np.asarray(rotation, np.float64)
    if r.shape == (3, 3):
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-8) or np.linalg.det(r) < 0:
            raise ValueError("rotation: the 3×3 matrix is not a proper rotation")
        return r
    if r.shape != (3,):
        raise ValueError(f"rotation: expected Euler angles (3,) in degrees or a 3×3 matrix, got "
                         f"shape {r.shape}")
    ax, ay, az = np.deg2rad(r)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def place_mesh(mesh: trimesh.Trimesh, center, size=None, rotation=None) -> trimesh.Trimesh:
    """A copy of ``mesh`` rotated, scaled and moved into the hidden space.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    center : (3,) array
        Where the centre of the bounding box goes (m).
    size : float, optional
        Largest bounding-box extent after placement (m); kept when omitted.
    rotation : optional
        See :func:`rotation_matrix`; applied about the bounding-box centre before scaling.
        A mesh authored y-up facing +z (the Stanford bunny) faces the wall with
        ``rotation=(0, 180, 0)``.

    Returns
    -------
    trimesh.Trimesh
    """
    _check_mesh(mesh)
    center = np.asarray(center, np.float64)
    if center.shape != (3,):
        raise ValueError(f"center: expected a 3-vector (m), got shape {center.shape}")
    v = np.asarray(mesh.vertices, np.float64)
    v = (v - 0.5 * (v.min(0) + v.max(0))) @ rotation_matrix(rotation).T
    if size is not None:
        if not float(size) > 0:
            raise ValueError(f"size: expected a positive extent in metres, got {size}")
        v = v * (float(size) / float(np.max(v.max(0) - v.min(0))))
    v = v - 0.5 * (v.min(0) + v.max(0)) + center
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


# ---------------------------------------------------------------------------------------------
# procedural shapes
# ---------------------------------------------------------------------------------------------
def _planar(verts2d, faces, center, rotation=None) -> trimesh.Trimesh:
    """Triangles in the plane z = 0 of a local frame, facing the wall, then placed."""
    verts2d = np.asarray(verts2d, np.float64)
    faces = np.asarray(faces, np.int64)
    v = np.column_stack([verts2d, np.zeros(len(verts2d))])
    e1 = v[faces[:, 1]] - v[faces[:, 0]]
    e2 = v[faces[:, 2]] - v[faces[:, 0]]
    nz = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # wind every triangle so that its normal points to the wall (-z)
    faces = np.where((nz > 0)[:, None], faces[:, ::-1], faces)
    faces = faces[np.abs(nz) > 0]
    v = v @ rotation_matrix(rotation).T + np.asarray(center, np.float64)
    return trimesh.Trimesh(v, faces, process=False)


def _rects(rects):
    """Vertices and faces of axis-aligned rectangles ``(x0, y0, x1, y1)``."""
    verts, faces = [], []
    for i, (x0, y0, x1, y1) in enumerate(rects):
        verts += [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        b = 4 * i
        faces += [(b, b + 1, b + 2), (b, b + 2, b + 3)]
    return np.asarray(verts, np.float64), np.asarray(faces, np.int64)


def plane(center, size, rotation=None) -> trimesh.Trimesh:
    """A rectangle facing the wall.

    Parameters
    ----------
    center : (3,) array
        Centre (m).
    size : float or (2,)
        Width along x and height along y (m).
    rotation : optional
        Tilt about the centre (:func:`rotation_matrix`), e.g. ``(0, 30, 0)`` for a plane
        turned 30° about the y axis.
    """
    w, h = (size, size) if np.ndim(size) == 0 else tuple(size)
    v, f = _rects([(-w / 2, -h / 2, w / 2, h / 2)])
    return _planar(v, f, center, rotation)


def disk(center, radius, rotation=None, segments: int = 64) -> trimesh.Trimesh:
    """A flat disk facing the wall (a fan of ``segments`` triangles)."""
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    v = np.vstack([[0.0, 0.0], radius * np.column_stack([np.cos(ang), np.sin(ang)])])
    f = np.column_stack([np.zeros(segments, int), 1 + np.arange(segments),
                         1 + (np.arange(segments) + 1) % segments])
    return _planar(v, f, center, rotation)


def sphere(center, radius, subdivisions: int = 3) -> trimesh.Trimesh:
    """An icosphere (outward normals) of ``radius`` metres at ``center``."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=float(radius))
    m.apply_translation(np.asarray(center, np.float64))
    return m


def _strip(path2d, width):
    """Quad strip of ``width`` around a polyline (miter joins)."""
    p = np.asarray(path2d, np.float64)
    t = np.gradient(p, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    nrm = np.column_stack([-t[:, 1], t[:, 0]])
    left, right = p + 0.5 * width * nrm, p - 0.5 * width * nrm
    n = len(p)
    verts = np.vstack([left, right])
    i = np.arange(n - 1)
    faces = np.vstack([np.column_stack([i, i + 1, n + i + 1]),
                       np.column_stack([i, n + i + 1, n + i])])
    return verts, faces


def letter_s(center, height: float, stroke: float | None = None, rotation=None,
             segments: int = 96) -> trimesh.Trimesh:
    """The letter S of two circular arcs (the shape of the paper's Fig. 4a), facing the wall.

    Parameters
    ----------
    center : (3,) array
        Centre of the letter (m).
    height : float
        Total height (m).
    stroke : float, optional
        Stroke width (m); ``height / 6`` by default.
    """
    stroke = height / 6 if stroke is None else float(stroke)
    r = (height - stroke) / 4
    if not 0 < stroke < 2 * r:
        raise ValueError(f"stroke: expected 0 < stroke < height/3, got {stroke} for height "
                         f"{height}")
    a_top = np.deg2rad(np.linspace(30.0, 270.0, segments // 2))
    a_bot = np.deg2rad(np.linspace(90.0, -150.0, segments // 2))[1:]
    top = np.column_stack([r * np.cos(a_top), r + r * np.sin(a_top)])
    bot = np.column_stack([r * np.cos(a_bot), -r + r * np.sin(a_bot)])
    v, f = _strip(np.vstack([top, bot]), stroke)
    return _planar(v, f, center, rotation)


_FONT = {  # 5 × 7 bitmap glyphs, top row first
    "A": (".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"),
    "B": ("####.", "#...#", "#...#", "####.", "#...#", "#...#", "####."),
    "C": (".###.", "#...#", "#....", "#....", "#....", "#...#", ".###."),
    "D": ("####.", "#...#", "#...#", "#...#", "#...#", "#...#", "####."),
    "E": ("#####", "#....", "#....", "####.", "#....", "#....", "#####"),
    "F": ("#####", "#....", "#....", "####.", "#....", "#....", "#...."),
    "G": (".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####"),
    "H": ("#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#"),
    "I": (".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "J": ("..###", "...#.", "...#.", "...#.", "#..#.", "#..#.", ".##.."),
    "K": ("#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#"),
    "L": ("#....", "#....", "#....", "#....", "#....", "#....", "#####"),
    "M": ("#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#"),
    "N": ("#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#"),
    "O": (".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."),
    "P": ("####.", "#...#", "#...#", "####.", "#....", "#....", "#...."),
    "Q": (".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#"),
    "R": ("####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"),
    "S": (".####", "#....", "#....", ".###.", "....#", "....#", "####."),
    "T": ("#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#.."),
    "U": ("#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###."),
    "V": ("#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#.."),
    "W": ("#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#."),
    "X": ("#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#"),
    "Y": ("#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#.."),
    "Z": ("#####", "....#", "...#.", "..#..", ".#...", "#....", "#####"),
    "0": (".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###."),
    "1": ("..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###."),
    "2": (".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####"),
    "3": ("#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###."),
    "4": ("...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#."),
    "5": ("#####", "#....", "####.", "....#", "....#", "#...#", ".###."),
    "6": ("..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###."),
    "7": ("#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#..."),
    "8": (".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###."),
    "9": (".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##.."),
    "-": (".....", ".....", ".....", "#####", ".....", ".....", "....."),
    ".": (".....", ".....", ".....", ".....", ".....", "..#..", "..#.."),
    " ": (".....",) * 7,
}


def text_mesh(text: str, center, height: float, rotation=None, spacing: int = 1
              ) -> trimesh.Trimesh:
    """Block letters (5×7 bitmap font: A–Z, 0–9, ``-``, ``.``, space) facing the wall.

    Parameters
    ----------
    text : str
        Upper-case text (lower case is upper-cased).
    center : (3,) array
        Centre of the text block (m).
    height : float
        Letter height (m); a font cell is ``height / 7`` square.
    spacing : int
        Empty cells between letters.
    """
    text = str(text).upper()
    bad = sorted({c for c in text if c not in _FONT})
    if bad or not text.strip():
        raise ValueError(f"text: expected non-empty text of {''.join(sorted(_FONT))!r}, got "
                         f"{text!r}" + (f" (unknown {bad})" if bad else ""))
    cell = float(height) / 7
    rects = []
    x = 0
    for ch in text:
        for row, line in enumerate(_FONT[ch]):
            for col, c in enumerate(line):
                if c == "#":
                    rects.append(((x + col) * cell, (6 - row) * cell,
                                  (x + col + 1) * cell, (7 - row) * cell))
        x += 5 + spacing
    width = (x - spacing) * cell
    v, f = _rects(rects)
    v -= np.array([width / 2, height / 2])
    return _planar(v, f, center, rotation)


def depth_steps(depths, size: float, center_xy=(0.0, 0.0), gap: float = 0.0
                ) -> trimesh.Trimesh:
    """Square patches side by side along x, one per depth (planes at several depths).

    Parameters
    ----------
    depths : sequence of float
        z of each patch (m), left to right.
    size : float
        Side of each square (m).
    center_xy : (2,)
        Lateral centre of the row (m).
    gap : float
        Gap between neighbouring patches (m).
    """
    depths = np.asarray(depths, np.float64).ravel()
    if depths.size == 0:
        raise ValueError("depths: expected at least one depth")
    n = depths.size
    x0 = center_xy[0] - 0.5 * (n * size + (n - 1) * gap) + size / 2
    parts = [plane((x0 + i * (size + gap), center_xy[1], z), size) for i, z in enumerate(depths)]
    return Scene.from_parts(*parts).mesh


def resolution_chart(center, widths=(0.04, 0.03, 0.02, 0.015), rotation=None
                     ) -> trimesh.Trimesh:
    """A bar chart: per bar width, three vertical bars above three horizontal bars.

    Each group of bar width ``w`` is a ``5w × 5w`` square of three bars of length ``5w`` and
    gaps ``w`` (period ``2w``); groups sit side by side along x, ``max(widths)`` apart.

    Parameters
    ----------
    center : (3,) array
        Centre of the chart (m).
    widths : sequence of float
        Bar widths (m).
    """
    widths = [float(w) for w in widths]
    if not widths or min(widths) <= 0:
        raise ValueError(f"widths: expected positive bar widths (m), got {widths}")
    gap = max(widths)
    rects, x = [], 0.0
    for w in widths:
        for b in range(3):  # vertical bars, upper half
            rects.append((x + 2 * b * w, gap / 2, x + (2 * b + 1) * w, gap / 2 + 5 * w))
        for b in range(3):  # horizontal bars, lower half
            y1 = -gap / 2 - 2 * b * w
            rects.append((x, y1 - w, x + 5 * w, y1))
        x += 5 * w + gap
    v, f = _rects(rects)
    lo, hi = v.min(0), v.max(0)
    v -= 0.5 * (lo + hi)
    return _planar(v, f, center, rotation)


def point_targets(positions, normals=FACING_WALL, albedo=1.0, area=1e-4) -> SurfaceSamples:
    """Isolated point scatterers (samples, no mesh).

    Parameters
    ----------
    positions : (n, 3) array
        Positions (m), z > 0.
    normals : (3,) or (n, 3)
        Normals; facing the wall by default.
    albedo, area : float or (n,)
        Albedo and the area each point stands for (m²).
    """
    p = _check_points(positions, "positions")
    n = len(p)
    nrm = np.broadcast_to(np.asarray(normals, np.float64), (n, 3)).copy()
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return SurfaceSamples(p, nrm, np.broadcast_to(np.asarray(albedo, np.float64), (n,)).copy(),
                          np.broadcast_to(np.asarray(area, np.float64), (n,)).copy())


# ---------------------------------------------------------------------------------------------
# sampling, voxelisation, depth maps
# ---------------------------------------------------------------------------------------------
def _face_albedo(mesh, face_albedo):
    fa = np.broadcast_to(np.asarray(1.0 if face_albedo is None else face_albedo, np.float64),
                         (len(mesh.faces),))
    if not np.all(np.isfinite(fa)) or np.any(fa < 0):
        raise ValueError("face_albedo: expected finite albedos >= 0")
    return fa


def sample_surface(mesh: trimesh.Trimesh, n: int, *, seed=0, face_albedo=None,
                   method: str = "stratified") -> SurfaceSamples:
    """Area-weighted samples of a mesh surface, with the face normals.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n : int
        Number of samples.
    seed : int or numpy Generator
        Seed; the same seed gives the same samples.
    face_albedo : float or (n_faces,), optional
        Albedo per face (1 by default).
    method : {"stratified", "random"}
        ``"random"``: faces drawn with probability proportional to area (trimesh
        ``sample_surface``). ``"stratified"``: each face gets ``floor(n·A_f/A)`` samples plus
        one more with the remaining probability, which removes most of the sampling noise of
        the face counts.

    Returns
    -------
    SurfaceSamples
        ``area`` is ``A / n`` for every sample (``A`` the total area), an unbiased estimate of
        the surface integral.
    """
    _check_mesh(mesh)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0:
        raise ValueError(f"n: expected a positive number of samples, got {n!r}")
    n = int(n)
    fa = _face_albedo(mesh, face_albedo)
    rng = np.random.default_rng(seed)
    areas = np.asarray(mesh.area_faces, np.float64)
    total = float(areas.sum())
    if method == "random":
        pts, face = trimesh.sample.sample_surface(mesh, n, seed=rng)
        face = np.asarray(face)
    elif method == "stratified":
        expect = n * areas / total
        counts = np.floor(expect).astype(np.int64)
        short = n - int(counts.sum())
        if short > 0:
            frac = expect - counts
            extra = rng.choice(len(areas), size=short, replace=False, p=frac / frac.sum())
            counts[extra] += 1
        face = np.repeat(np.arange(len(areas)), counts)
        tri = np.asarray(mesh.triangles, np.float64)[face]
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1  # fold the unit square onto the triangle: uniform barycentrics
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        pts = tri[:, 0] + u[:, None] * e1 + v[:, None] * e2
    else:
        raise ValueError(f"method: expected 'stratified' or 'random', got {method!r}")
    normals = np.asarray(mesh.face_normals, np.float64)[face]
    return SurfaceSamples(np.asarray(pts, np.float64), normals, fa[face].copy(),
                          np.full(n, total / n))


def grid_axes(grid: VolumeGrid):
    """Voxel-centre coordinates of ``grid`` along x, y, z as float64 numpy arrays (m)."""
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    return tuple(lo[a] + (np.arange(n) + 0.5) * (hi[a] - lo[a]) / n
                 for a, n in enumerate(grid.shape))


def _voxel_index(points, grid: VolumeGrid):
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    size = (hi - lo) / np.asarray(grid.shape)
    idx = np.floor((points - lo) / size).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
    return idx, inside


def voxelize(obj, grid: VolumeGrid, mode: str = "area", *, face_albedo=None,
             resolution: int = 8, max_faces: int = 4_000_000) -> np.ndarray:
    """Ground-truth albedo volume of a surface on a voxel grid.

    Meshes are split (trimesh ``subdivide_to_size``) into triangles with edges of at most
    ``1/resolution`` of the smallest voxel side; each small triangle goes, with its exact area,
    to the voxel holding its centroid. This is deterministic and keeps the total area exactly.

    Parameters
    ----------
    obj : trimesh.Trimesh, Scene or SurfaceSamples
        The surface (samples are binned as they are).
    grid : VolumeGrid
    mode : {"area", "occupancy"}
        ``"area"``: Σ albedo·area of the surface inside each voxel (m²); with these values the
        voxel operator ``nlosjax.forward(..., cosines=False)`` reproduces
        ``render_points(..., cosines=False)`` up to the voxel discretisation.
        ``"occupancy"``: the largest albedo of the surface in each voxel (0 where there is
        none), for images and footprints.
    face_albedo : float or (n_faces,), optional
        Albedo per face for a mesh.
    resolution : int
        Subdivision of the faces per voxel side.
    max_faces : int
        Upper bound on the subdivided faces (a clear error instead of running out of memory).

    Returns
    -------
    (n_x, n_y, n_z) float64 array, indexed [x, y, z]; the surface outside the grid is dropped.
    """
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
    if mode not in ("area", "occupancy"):
        raise ValueError(f"mode: expected 'area' or 'occupancy', got {mode!r}")
    if isinstance(obj, Scene):
        face_albedo = obj.face_albedo if face_albedo is None else face_albedo
        obj = obj.mesh
    if isinstance(obj, SurfaceSamples):
        pts = np.asarray(obj.points, np.float64)
        alb, area = np.asarray(obj.albedo), np.asarray(obj.area)
    else:
        _check_mesh(obj)
        fa = _face_albedo(obj, face_albedo)
        vs = (np.asarray(grid.hi, np.float64) - np.asarray(grid.lo, np.float64)) / grid.shape
        edge = float(vs.min()) / int(resolution)
        # each halving of a face's edges makes four faces of it: count before subdividing
        tri = np.asarray(obj.triangles, np.float64)
        longest = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
        est = int(np.sum(4.0 ** np.ceil(np.log2(np.maximum(longest / edge, 1.0)))))
        if est > max_faces:
            raise ValueError(f"voxelize: subdividing to {edge:.3g} m edges needs about {est} "
                             f"faces (max_faces = {max_faces}); lower `resolution`")
        v, f, idx = trimesh.remesh.subdivide_to_size(obj.vertices, obj.faces, edge,
                                                     max_iter=64, return_index=True)
        tri = np.asarray(v, np.float64)[f]
        pts = tri.mean(axis=1)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1)
        alb = fa[idx]
    idx, inside = _voxel_index(pts, grid)
    vol = np.zeros(grid.shape, np.float64)
    i = tuple(idx[inside].T)
    if mode == "area":
        np.add.at(vol, i, (alb * area)[inside])
    else:
        keep = inside & (area > 0)
        np.maximum.at(vol, tuple(idx[keep].T), alb[keep])
    return vol


def depth_map(obj, grid: VolumeGrid, *, face_albedo=None):
    """Ground-truth depth of the surface nearest the wall in every ``(x, y)`` column.

    For a mesh this is an exact z-buffer: a ray from the wall along +z through each column
    centre ``(x_i, y_j)`` and the z of its first hit on a face of positive albedo. For
    ``SurfaceSamples`` it is the smallest z of the samples that fall in the column.

    Parameters
    ----------
    obj : trimesh.Trimesh, Scene or SurfaceSamples
    grid : VolumeGrid
        Only its x and y axes are used.
    face_albedo : float or (n_faces,), optional
        Faces of zero albedo are ignored (invisible).

    Returns
    -------
    depth : (n_x, n_y) float64 array
        z of the first surface (m); NaN where the column hits nothing.
    mask : (n_x, n_y) bool array
        Where the column hits the object.
    """
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
    xs, ys, _ = grid_axes(grid)
    nx, ny = len(xs), len(ys)
    depth = np.full((nx, ny), np.inf)
    if isinstance(obj, Scene):
        face_albedo = obj.face_albedo if face_albedo is None else face_albedo
        obj = obj.mesh
    if isinstance(obj, SurfaceSamples):
        p = np.asarray(obj.points, np.float64)
        keep = np.asarray(obj.albedo) > 0
        i, inside = _voxel_index(p, grid)
        ok = keep & np.all((i[:, :2] >= 0) & (i[:, :2] < (nx, ny)), axis=1)
        np.minimum.at(depth, (i[ok, 0], i[ok, 1]), p[ok, 2])
    else:
        _check_mesh(obj)
        fa = _face_albedo(obj, face_albedo)
        tri = np.asarray(obj.triangles, np.float64)[fa > 0]
        _rasterize_min_z(tri, xs, ys, depth)
    mask = np.isfinite(depth)
    depth[~mask] = np.nan
    return depth, mask


def _rasterize_min_z(tri, xs, ys, depth, batch: int = 20000):
    """Min over triangles of the z where the line (x_i, y_j, ·) crosses them; in place.

    ``xs``, ``ys`` are the (uniform) column centres; triangles are handled in batches and every
    column of a triangle's bounding box is tested with barycentric coordinates.
    """
    nx, ny = len(xs), len(ys)
    x0, y0 = xs[0], ys[0]
    dx = (xs[-1] - xs[0]) / (nx - 1) if nx > 1 else 1.0
    dy = (ys[-1] - ys[0]) / (ny - 1) if ny > 1 else 1.0
    for b in range(0, len(tri), batch):
        t = tri[b:b + batch]
        a, e1, e2 = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        ok = np.abs(det) > 1e-18  # edge-on triangles: a vertical line meets them in a point
        a, e1, e2, det, t = a[ok], e1[ok], e2[ok], det[ok], t[ok]
        i0 = np.clip(np.ceil((t[:, :, 0].min(1) - x0) / dx - 1e-9), 0, nx).astype(np.int64)
        i1 = np.clip(np.floor((t[:, :, 0].max(1) - x0) / dx + 1e-9), -1, nx - 1).astype(np.int64)
        j0 = np.clip(np.ceil((t[:, :, 1].min(1) - y0) / dy - 1e-9), 0, ny).astype(np.int64)
        j1 = np.clip(np.floor((t[:, :, 1].max(1) - y0) / dy + 1e-9), -1, ny - 1).astype(np.int64)
        ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
        cnt = ni * nj
        if cnt.sum() == 0:
            continue
        # expand every (triangle, column) candidate of each triangle's bounding box
        owner = np.repeat(np.arange(len(cnt)), cnt)
        local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ci = i0[owner] + local // nj[owner]
        cj = j0[owner] + local % nj[owner]
        px, py = xs[ci] - a[owner, 0], ys[cj] - a[owner, 1]
        d = det[owner]
        u = (px * e2[owner, 1] - py * e2[owner, 0]) / d
        v = (e1[owner, 0] * py - e1[owner, 1] * px) / d
        eps = 1e-12
        hit = (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
        z = a[owner, 2] + u * e1[owner, 2] + v * e2[owner, 2]
        np.minimum.at(depth, (ci[hit], cj[hit]), z[hit])
