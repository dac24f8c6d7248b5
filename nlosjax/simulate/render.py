"""Three-bounce transients of oriented surface points (and of meshes, by sampling them).

For every scan pair ``p = (l_p, s_p)`` and surface sample ``j`` (position ``x_j``, normal
``n_j``, albedo ``ρ_j``, area ``a_j``)::

    i_p(t) += ρ_j a_j C_pj / (|x_j − l_p|² |x_j − s_p|²)   at path  t = |x_j − l_p| + |x_j − s_p|

binned with the triangle split between the two nearest bin centres of the core's
``interp="linear"`` (weight falling on bins outside the axis drops out). ``C_pj`` is 1 with
``cosines=False`` and otherwise the product of four cosines clamped at zero: the wall normal at
``l_p`` with the direction ``l_p → x_j``, the sample normal with ``x_j → l_p`` and with
``x_j → s_p``, and the wall normal at ``s_p`` with ``s_p → x_j``. Optional visibility drops the
samples hidden from ``l_p`` or ``s_p`` by the scene itself (trimesh ray queries, Embree through
``embreex`` when installed, else trimesh's own intersector over ``rtree``; both give the same
mask, checked in the tests).

The hot loop follows :mod:`nlosjax.operators`: a jitted ``lax.scan`` over chunks of pairs, the
points kept as separate x, y, z arrays (no reductions over a last axis of 3), and a scatter-add
with precomputed clipped indices into a zero-padded bin buffer. Exhaustive (5D) scans stay
factored: the laser leg is computed once per laser.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import _validate as V
from ..geometry import Scan, TimeAxis
from ..measurement import Measurement
from ..operators import _chunks as _op_chunks

__all__ = ["render_points", "render_mesh", "render_samples", "simulate_measurement",
           "visibility_mask"]

RENDER_CHUNK = 4  # pairs per scan step; see benchmarks/bench_render.py
_PAD_LO, _PAD_HI = 1, 2  # zero slots before bin 0 and after the last bin (as the core)
_VIS_BUDGET = 64 * 2**20  # bytes of visibility rows held at once


# ---------------------------------------------------------------------------------------------
# kernel
# ---------------------------------------------------------------------------------------------
def _leg(pts, w, wn, cosines):
    """Squared distance, distance and the two clamped cosines of the leg wall point → samples.

    ``pts`` = (x, y, z, n_x, n_y, n_z) of the samples (each (N,)); ``w``, ``wn`` the wall point
    and its normal (3,). Returns ``(d², r, c)`` with ``c`` = cos(wall) · cos(sample) or None.
    """
    px, py, pz, nx, ny, nz = pts
    dx, dy, dz = px - w[0], py - w[1], pz - w[2]
    d2 = dx * dx + dy * dy + dz * dz
    r = jnp.sqrt(d2)
    if not cosines:
        return d2, r, None
    inv = 1.0 / r
    c_wall = jnp.maximum((dx * wn[0] + dy * wn[1] + dz * wn[2]) * inv, 0.0)
    c_pt = jnp.maximum(-(dx * nx + dy * ny + dz * nz) * inv, 0.0)
    return d2, r, c_wall * c_pt


def _scatter_pair(leg_l, leg_s, weight, t0, bw, n_bins):
    """Padded transient ``(n_bins + 3,)`` of one pair (``leg_s`` None: confocal)."""
    d2l, rl, cl = leg_l
    if leg_s is None:
        path = 2.0 * rl
        w = weight / (d2l * d2l)
        if cl is not None:
            w = w * (cl * cl)
    else:
        d2s, rs, cs = leg_s
        path = rl + rs
        w = weight / (d2l * d2s)
        if cl is not None:
            w = w * (cl * cs)
    # triangle split between bin centres, exactly as nlosjax.operators._pair_terms(linear)
    u = jnp.clip((path - t0) / bw - 0.5, -1.0, float(n_bins))
    k0f = jnp.floor(u)
    f = u - k0f
    k0 = k0f.astype(jnp.int32) + _PAD_LO
    w1 = w * f
    buf = jnp.zeros((n_bins + _PAD_LO + _PAD_HI,), w.dtype)
    buf = buf.at[k0].add(w - w1, mode="promise_in_bounds")
    return buf.at[k0 + 1].add(w1, mode="promise_in_bounds")


def _chunks(x, chunk):
    """Pad axis 0 of ``x`` (with copies of its first row) to a multiple of ``chunk``."""
    return _op_chunks(x, chunk, x[0])


def _render_block(kind, wall, pts, weight, mask, t0, bw, n_bins, cosines, chunk):
    """Padded transients ``(n_pairs, n_bins + 3)`` of one block of samples."""
    n_buf = n_bins + _PAD_LO + _PAD_HI
    sp, sn, lp, ln = wall

    if kind == "exhaustive":
        n_l, n_s = lp.shape[0], sp.shape[0]
        c = min(chunk, n_s)
        s_ch, sn_ch = _chunks(sp, c), _chunks(sn, c)

        def laser_step(_, xs):
            l, lnorm = xs
            leg_l = _leg(pts, l, lnorm, cosines)

            def sensor_step(_, ys):
                s_c, sn_c = ys
                out = [_scatter_pair(leg_l, _leg(pts, s_c[i], sn_c[i], cosines), weight, t0, bw,
                                     n_bins) for i in range(c)]
                return None, jnp.stack(out)

            _, ys = jax.lax.scan(sensor_step, None, (s_ch, sn_ch))
            return None, ys.reshape(-1, n_buf)[:n_s]

        _, out = jax.lax.scan(laser_step, None, (lp, ln))
        return out.reshape(n_l * n_s, n_buf)

    n = sp.shape[0]
    c = min(chunk, n)
    xs = [_chunks(sp, c), _chunks(sn, c)]
    if kind == "pairs":
        xs += [_chunks(lp, c), _chunks(ln, c)]
    if mask is not None:
        xs.append(_chunks(mask, c))

    def step(_, xs):
        out = []
        for i in range(c):
            wgt = weight if mask is None else weight * xs[-1][i]
            leg_s = _leg(pts, xs[0][i], xs[1][i], cosines)
            leg_l = None if kind == "confocal" else _leg(pts, xs[2][i], xs[3][i], cosines)
            if leg_l is None:
                out.append(_scatter_pair(leg_s, None, wgt, t0, bw, n_bins))
            else:
                out.append(_scatter_pair(leg_l, leg_s, wgt, t0, bw, n_bins))
        return None, jnp.stack(out)

    _, ys = jax.lax.scan(step, None, tuple(xs))
    return ys.reshape(-1, n_buf)[:n]


@functools.partial(jax.jit, static_argnames=("kind", "n_bins", "cosines", "chunk", "point_chunk"))
def _render(kind, wall, pts, weight, mask, t0, bw, n_bins, cosines, chunk, point_chunk):
    n_pts = weight.shape[0]
    if point_chunk is None or point_chunk >= n_pts:
        out = _render_block(kind, wall, pts, weight, mask, t0, bw, n_bins, cosines, chunk)
    else:
        b = point_chunk
        m = -(-n_pts // b) * b

        def blocks(x, fill_first):
            # padded samples copy the first sample's geometry and carry zero weight
            pad = jnp.broadcast_to(x[..., :1] if fill_first else jnp.zeros_like(x[..., :1]),
                                   x.shape[:-1] + (m - n_pts,))
            x = jnp.concatenate([x, pad], axis=-1)
            return jnp.moveaxis(x.reshape(x.shape[:-1] + (m // b, b)), -2, 0)

        xs = (tuple(blocks(p, True) for p in pts), blocks(weight, False),
              None if mask is None else blocks(mask, False))

        def body(acc, xs):
            p, w, mk = xs
            return acc + _render_block(kind, wall, p, w, mk, t0, bw, n_bins, cosines, chunk), None

        n_pairs = wall[0].shape[0] if kind != "exhaustive" else wall[0].shape[0] * wall[2].shape[0]
        acc0 = jnp.zeros((n_pairs, n_bins + _PAD_LO + _PAD_HI), weight.dtype)
        out, _ = jax.lax.scan(body, acc0, xs)
    return out[:, _PAD_LO:_PAD_LO + n_bins]


# ---------------------------------------------------------------------------------------------
# visibility (host side, trimesh ray queries)
# ---------------------------------------------------------------------------------------------
def _ray_engine(mesh):
    """The mesh's trimesh ray intersector, with a clear error when no back end is installed."""
    import trimesh.ray

    if trimesh.ray.has_embree:
        return mesh.ray
    try:
        import rtree  # noqa: F401  (trimesh's pure-Python intersector needs it)
    except ImportError as exc:
        raise ImportError(
            "visibility: trimesh ray queries need `embreex` (fast, pip install embreex) or "
            "`rtree` (pip install rtree)"
        ) from exc
    return mesh.ray


def visibility_mask(occluder, points, normals, wall_points, *, weight=None,
                    facing_only: bool = False, offset: float | None = None) -> np.ndarray:
    """Which samples each wall point sees past the occluder.

    A ray leaves each sample (nudged off its surface towards the wall point) and heads for the
    wall point; the sample is visible when the ray meets no face of ``occluder``. Rays are only
    cast where they can matter: samples of positive ``weight`` and, with ``facing_only``,
    facing the wall point (elsewhere the entry is True and the renderer's cosine is zero).

    Parameters
    ----------
    occluder : trimesh.Trimesh
        The scene (all of it must lie in front of the wall points: z > max wall z).
    points, normals : (n, 3) arrays
        Samples (m) and their unit normals.
    wall_points : (m, 3) array
        Wall points (m).
    weight : (n,) array, optional
        Sample weights; rays are skipped for zero weights.
    facing_only : bool
        Skip samples that face away from the wall point.
    offset : float, optional
        Nudge (m) off the surface; ``1e-6`` of the scene's bounding-box diagonal by default.

    Returns
    -------
    (m, n) bool array
    """
    import trimesh

    if not isinstance(occluder, trimesh.Trimesh):
        raise ValueError(f"occluder: expected a trimesh.Trimesh, got {type(occluder).__name__}")
    p = np.asarray(points, np.float64)
    nrm = np.asarray(normals, np.float64)
    w = np.asarray(wall_points, np.float64)
    if float(np.min(occluder.vertices[:, 2])) <= float(np.max(w[:, 2])):
        raise ValueError("occluder: the mesh must lie in front of every wall point (z > wall z)")
    engine = _ray_engine(occluder)
    if offset is None:
        offset = 1e-6 * float(np.linalg.norm(occluder.extents)) + 1e-9
    active = np.ones(len(p), bool) if weight is None else np.asarray(weight) > 0
    vis = np.ones((len(w), len(p)), bool)
    for i, wp in enumerate(w):
        d = wp - p
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        side = np.sum(d * nrm, axis=1)
        act = active & (side > 0) if facing_only else active
        if not act.any():
            continue
        # leave the own face on the side of the wall point (works for open surfaces too)
        o = p[act] + offset * (np.sign(side[act])[:, None] * nrm[act] + d[act])
        vis[i, act] = ~_blocked(engine, o, d[act])
    return vis


def _blocked(engine, origins, directions) -> np.ndarray:
    """Whether each ray meets a face strictly in front of its origin.

    The engines disagree on what "in front" means: Embree starts rays at ``tnear = 0``, while
    trimesh's pure-Python intersector also reports faces up to 1e-6 m *behind* the origin, so a
    sample nudged off its face by less than that was shadowed by its own face (19 % of a lit
    hemisphere). Asking for every hit with its location and keeping those at a positive
    distance along the ray gives the same answer with either engine.
    """
    _, index_ray, loc = engine.intersects_id(origins, directions, multiple_hits=True,
                                             return_locations=True)
    index_ray = np.asarray(index_ray, np.int64)
    hit = np.zeros(len(origins), bool)
    if index_ray.size:
        dist = np.sum((np.asarray(loc) - origins[index_ray]) * directions[index_ray], axis=1)
        hit[index_ray[dist > 0.0]] = True
    return hit


class _VisRows:
    """Visibility rows per distinct wall point, computed on demand and cached within a budget."""

    def __init__(self, occluder, p, n, weight, facing_only, offset):
        self.args = (occluder, p, n)
        self.kw = dict(weight=weight, facing_only=facing_only, offset=offset)
        self.cache: dict[bytes, np.ndarray] = {}
        self.max_rows = max(1, _VIS_BUDGET // max(1, len(p)))

    def rows(self, wall):
        keys = [np.asarray(w, np.float64).tobytes() for w in wall]
        missing = list(dict.fromkeys(k for k in keys if k not in self.cache))
        if missing:
            if len(self.cache) + len(missing) > self.max_rows:
                self.cache.clear()
            pts = np.frombuffer(b"".join(missing), np.float64).reshape(-1, 3)
            for k, row in zip(missing, visibility_mask(*self.args, pts, **self.kw), strict=True):
                self.cache[k] = row
        return np.stack([self.cache[k] for k in keys])


# ---------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------
def _per_point(x, n, name):
    arr = V.as_float_array(x, name)
    if arr.ndim == 0:
        arr = jnp.broadcast_to(arr, (n,))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or shape ({n},) (one per point), got "
                         f"{tuple(arr.shape)}")
    V.check_finite(arr, name)
    if V.is_concrete(arr) and bool(jnp.any(arr < 0)):
        raise ValueError(f"{name}: contains negative values (min {float(jnp.min(arr)):.4g}); "
                         f"{name} must be >= 0")
    return arr


def _check_inputs(scan, time, points, normals, albedo, area, cosines):
    if not isinstance(scan, Scan):
        raise ValueError(f"scan: expected a nlosjax.Scan, got {type(scan).__name__}")
    if not isinstance(time, TimeAxis):
        raise ValueError(f"time: expected a nlosjax.TimeAxis, got {type(time).__name__}")
    if not isinstance(cosines, bool | np.bool_):
        raise ValueError(f"cosines: expected True or False, got {cosines!r}")
    pts = V.as_float_array(points, "points")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: expected shape (n, 3) in metres, got {tuple(pts.shape)}")
    n = pts.shape[0]
    if n == 0:
        raise ValueError("points: is empty; nothing to render (an empty mesh or scene?)")
    V.check_finite(pts, "points")
    wall = scan.all_points()
    if V.is_concrete(pts) and V.is_concrete(wall):
        z_wall = max(0.0, float(jnp.max(wall[:, 2])))
        bad = int(jnp.sum(pts[:, 2] <= z_wall))
        if bad:
            raise ValueError(
                f"points: {bad} point(s) lie at or behind the relay wall (z <= {z_wall:.4g} m, "
                f"min z = {float(jnp.min(pts[:, 2])):.4g} m); the hidden scene must be at z > 0"
            )
    if normals is None:
        if cosines:
            raise ValueError("normals: required when cosines=True")
        nrm = jnp.broadcast_to(jnp.asarray([0.0, 0.0, -1.0], pts.dtype), (n, 3))
    else:
        nrm = V.as_float_array(normals, "normals")
        if nrm.shape == (3,):
            nrm = jnp.broadcast_to(nrm, (n, 3))
        if nrm.shape != (n, 3):
            raise ValueError(f"normals: expected shape ({n}, 3) or (3,), got {tuple(nrm.shape)}")
        V.check_finite(nrm, "normals")
        length = jnp.sqrt(nrm[:, 0] ** 2 + nrm[:, 1] ** 2 + nrm[:, 2] ** 2)
        if V.is_concrete(length) and bool(jnp.any(length == 0)):
            raise ValueError("normals: contains a zero-length normal")
        nrm = nrm / length[:, None]
    return pts, nrm, _per_point(albedo, n, "albedo"), _per_point(area, n, "area")


def _resolve_dtype(pts, dtype):
    if dtype is None:
        return pts.dtype if jnp.issubdtype(pts.dtype, jnp.floating) else jnp.dtype(jnp.float32)
    dtype = jnp.dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype: expected a floating dtype, got {dtype}")
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype: float64 needs jax.config.update('jax_enable_x64', True)")
    return dtype


def _cast(x, dtype):
    return None if x is None else x.astype(dtype)


def render_points(scan: Scan, time: TimeAxis, points, normals, albedo, area,
                  cosines: bool = True, visibility: bool = False, *, occluder=None,
                  pair_chunk: int | None = None, point_chunk: int | None = None, dtype=None,
                  ray_offset: float | None = None):
    """Three-bounce transients of oriented surface samples.

    ``i_p = Σ_j ρ_j a_j C_pj / (|x_j − l_p|² |x_j − s_p|²)`` binned at the path
    ``|x_j − l_p| + |x_j − s_p|`` (metres) with the core's linear split between the two
    nearest bin centres; see the module docstring for ``C_pj``. Differentiable in the points,
    normals, albedo, area and the scan and time parameters (visibility aside).

    Parameters
    ----------
    scan : Scan
        Confocal, exhaustive (kept factored) or explicit pairs; wall normals from the scan.
    time : TimeAxis
        Time axis in metres of optical path (device-to-wall legs excluded).
    points : (n, 3) array
        Sample positions (m); every z must be > 0 (and beyond the wall points).
    normals : (n, 3) or (3,) array, or None
        Sample normals (normalised here). May be None only with ``cosines=False``.
    albedo : float or (n,) array
        Albedo (>= 0).
    area : float or (n,) array
        Area each sample stands for (m², >= 0).
    cosines : bool
        Include the four Lambertian cosines (default True).
    visibility : bool
        Drop the samples hidden from ``l_p`` or ``s_p`` by ``occluder`` (host-side trimesh ray
        queries; rays are cast per distinct wall point, exhaustive scans are rendered pair by
        pair in blocks).
    occluder : trimesh.Trimesh, optional
        The scene that casts the shadows; required with ``visibility=True``.
    pair_chunk : int, optional
        Pairs per step of the loop over pairs (results do not depend on it).
    point_chunk : int, optional
        Samples per block (bounds memory for very many samples; results do not depend on it).
    dtype : optional
        Computation dtype; the points' floating dtype by default.
    ray_offset : float, optional
        See :func:`visibility_mask`.

    Returns
    -------
    (n_pairs, n_bins) array
    """
    pts, nrm, albedo, area = _check_inputs(scan, time, points, normals, albedo, area, cosines)
    for name, v in (("pair_chunk", pair_chunk), ("point_chunk", point_chunk)):
        if v is not None:
            V.check_positive_int(v, name)
    if not isinstance(visibility, bool | np.bool_):
        raise ValueError(f"visibility: expected True or False, got {visibility!r}")
    dtype = _resolve_dtype(pts, dtype)
    chunk = RENDER_CHUNK if pair_chunk is None else int(pair_chunk)
    weight = (albedo * area).astype(dtype)
    p = tuple(pts[:, a].astype(dtype) for a in range(3)) + tuple(
        nrm[:, a].astype(dtype) for a in range(3))
    t0, bw = time.t0.astype(dtype), time.bin_width.astype(dtype)
    sn = scan.sensor_normals.astype(dtype)
    if not visibility:
        wall = (scan.sensor_points.astype(dtype), sn, _cast(scan.laser_points, dtype),
                _cast(scan.laser_normals, dtype))
        return _render(scan.kind, wall, p, weight, None, t0, bw, time.n_bins, bool(cosines),
                       chunk, point_chunk)

    if occluder is None:
        raise ValueError("occluder: visibility=True needs the occluding mesh (render_mesh passes "
                         "the scene's own mesh)")
    p_np, n_np, w_np = np.asarray(pts, np.float64), np.asarray(nrm, np.float64), np.asarray(weight)
    vis = _VisRows(occluder, p_np, n_np, w_np, bool(cosines), ray_offset)
    kind = "confocal" if scan.kind == "confocal" else "pairs"
    lasers, sensors = np.asarray(scan.lasers), np.asarray(scan.sensors)
    ln, snp = scan.pair_laser_normals.astype(dtype), scan.pair_sensor_normals.astype(dtype)
    block = max(1, min(scan.n_pairs, vis.max_rows // 2))
    out = []
    for b in range(0, scan.n_pairs, block):
        sl = slice(b, b + block)
        m = vis.rows(sensors[sl])
        if kind == "pairs":
            m = m & vis.rows(lasers[sl])
        wall = (jnp.asarray(sensors[sl], dtype), snp[sl],
                None if kind == "confocal" else jnp.asarray(lasers[sl], dtype),
                None if kind == "confocal" else ln[sl])
        out.append(_render(kind, wall, p, weight, jnp.asarray(m, dtype), t0, bw, time.n_bins,
                           bool(cosines), chunk, point_chunk))
    return jnp.concatenate(out, axis=0)


def render_samples(scan: Scan, time: TimeAxis, samples, **kw):
    """:func:`render_points` of a :class:`~nlosjax.simulate.SurfaceSamples`."""
    return render_points(scan, time, samples.points, samples.normals, samples.albedo,
                         samples.area, **kw)


def render_mesh(scan: Scan, time: TimeAxis, mesh, n_samples: int = 100_000, *, albedo=None,
                seed=0, cosines: bool = True, visibility: bool = False,
                sampling: str = "stratified", return_samples: bool = False, **kw):
    """Transients of a mesh (or a :class:`~nlosjax.simulate.Scene`), by sampling its surface.

    Parameters
    ----------
    scan, time
        As in :func:`render_points`.
    mesh : trimesh.Trimesh or Scene
        The hidden scene (z > 0).
    n_samples : int
        Area-weighted surface samples (the Monte-Carlo estimate of the surface integral).
    albedo : float or (n_faces,), optional
        Albedo per face; the Scene's own (or 1) by default.
    seed : int
        Sampling seed: the same seed gives the same transient.
    cosines, visibility
        As in :func:`render_points`; with visibility the mesh occludes itself.
    sampling : {"stratified", "random"}
        See :func:`~nlosjax.simulate.sample_surface`.
    return_samples : bool
        Also return the samples used.
    **kw
        Passed to :func:`render_points` (``pair_chunk``, ``point_chunk``, ``dtype``, ...).

    Returns
    -------
    (n_pairs, n_bins) array, or ``(array, SurfaceSamples)`` with ``return_samples``.
    """
    import trimesh

    from .scenes import Scene, _check_in_front, _check_mesh, sample_surface

    if isinstance(mesh, Scene):
        fa = mesh.face_albedo if albedo is None else albedo
        mesh = mesh.mesh
    elif isinstance(mesh, trimesh.Trimesh):
        fa = albedo
    else:
        raise ValueError(f"mesh: expected a trimesh.Trimesh or a Scene, got {type(mesh).__name__}")
    _check_mesh(mesh)
    _check_in_front(mesh)
    s = sample_surface(mesh, n_samples, seed=seed, face_albedo=fa, method=sampling)
    data = render_points(scan, time, s.points, s.normals, s.albedo, s.area, cosines=cosines,
                         visibility=visibility, occluder=mesh if visibility else None, **kw)
    return (data, s) if return_samples else data


def simulate_measurement(scan: Scan, time: TimeAxis, scene, n_samples: int = 100_000, *,
                         noise=None, seed=0, **render_kw) -> Measurement:
    """Render a scene and (optionally) pass it through a SPAD noise model.

    Parameters
    ----------
    scan, time, scene, n_samples
        As in :func:`render_mesh` (``scene`` may also be ``SurfaceSamples``).
    noise : nlosjax.simulate.noise.SpadNoise, optional
        Noise model; the clean transient when omitted.
    seed : int
        Seed of both the surface sampling and the noise.

    Returns
    -------
    Measurement
        ``meta`` records the scene, the sample count, the seed and the noise settings.
    """
    from .scenes import SurfaceSamples

    if isinstance(scene, SurfaceSamples):
        data = render_samples(scan, time, scene, **render_kw)
        name = "samples"
    else:
        data = render_mesh(scan, time, scene, n_samples, seed=seed, **render_kw)
        name = getattr(scene, "name", "mesh")
    meta = {"source": "nlosjax.simulate", "scene": name, "n_samples": n_samples, "seed": seed}
    if noise is not None:
        data = noise.apply(data, time, seed=seed)
        meta["noise"] = repr(noise)
    return Measurement(scan, time, np.asarray(data), meta)

