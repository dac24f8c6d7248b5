"""render_points / render_mesh against hand-computed and analytic cases."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy import integrate

import nlosjax as nj
from nlosjax import simulate as sim

EPS32 = float(np.finfo(np.float32).eps)


def _tquant(path, t0, w):
    """Float32 time quantisation: the bin position (path − t0)/w of a path known to a few ulps
    moves by ≈ 2·eps32·(path + |t0|)/w bins, that fraction of a point's weight moving between
    two bins (a render in float32 against a float64 formula, or two float32 evaluations)."""
    return 2 * EPS32 * (path + abs(t0)) / w


def _tri(t, c, w):
    return np.maximum(0.0, 1.0 - np.abs(t - c) / w)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------------------------------
# one point
# ---------------------------------------------------------------------------------------------
def test_one_point_non_confocal_by_hand():
    x = np.array([0.1, 0.2, 0.5])
    n = _unit([0.2, -0.1, -1.0])
    l, s = np.array([0.0, 0.0, 0.0]), np.array([0.3, -0.1, 0.0])
    ln, sn = _unit([0.1, 0.0, 1.0]), _unit([0.0, -0.2, 1.0])
    scan = nj.Scan.pairs(l[None], s[None], ln[None], sn[None])
    time = nj.TimeAxis(0.9, 0.01, 60)
    rho, a = 0.7, 2e-4
    got = np.asarray(sim.render_points(scan, time, x[None], n[None], rho, a, cosines=True))[0]

    rl, rs = np.linalg.norm(x - l), np.linalg.norm(x - s)
    c = (max(0, ln @ (x - l) / rl) * max(0, n @ (l - x) / rl) * max(0, n @ (s - x) / rs)
         * max(0, sn @ (x - s) / rs))
    assert c > 0.5  # a well-lit configuration: every factor is a real cosine
    value = rho * a * c / (rl**2 * rs**2)
    path = rl + rs
    u = (path - 0.9) / 0.01 - 0.5
    k0 = int(np.floor(u))
    f = u - k0
    want = np.zeros(60)
    want[k0], want[k0 + 1] = value * (1 - f), value * f
    # the cosines and falloff: ~16 roundings; the split: time quantisation (measured 1.5e-6)
    np.testing.assert_allclose(got, want, rtol=16 * EPS32, atol=_tquant(path, 0.9, 0.01) * value)
    assert np.count_nonzero(got) == 2


def test_one_point_confocal_closed_form():
    # a point straight in front of the wall point, facing it: all four cosines are 1
    d, rho, a = 0.4, 1.0, 1e-3
    scan = nj.Scan.confocal(np.zeros((1, 3)))
    time = nj.TimeAxis(0.0, 0.01, 100)
    got = np.asarray(sim.render_points(scan, time, [[0.0, 0.0, d]], [0.0, 0.0, -1.0], rho, a))[0]
    # path 0.8 m = bin centre 79.5 → split 0.5/0.5 between bins 79 and 80
    want = np.zeros(100)
    want[79] = want[80] = 0.5 * rho * a / d**4
    tol = _tquant(0.8, 0.0, 0.01)  # the 0.5/0.5 split, to float32's bin position
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * want.max())


# ---------------------------------------------------------------------------------------------
# cosine switch
# ---------------------------------------------------------------------------------------------
def test_cosine_switch():
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.4, (3, 3)))
    time = nj.TimeAxis(0.0, 0.01, 200)
    x = np.array([[0.05, -0.02, 0.45]])
    towards = np.array([0.0, 0.0, -1.0])
    on = np.asarray(sim.render_points(scan, time, x, towards, 1.0, 1.0, cosines=True))
    off = np.asarray(sim.render_points(scan, time, x, towards, 1.0, 1.0, cosines=False))
    assert np.all(off.sum(1) > 0)
    # with cosines every pair is dimmer by exactly cos(wall)² cos(point)² = (z / r)⁴ here
    pts = np.asarray(scan.sensor_points)
    r = np.linalg.norm(x - pts, axis=1)
    # four float32 cosines, each a few roundings (measured 3 eps32)
    np.testing.assert_allclose(on.sum(1), off.sum(1) * (x[0, 2] / r) ** 4, rtol=16 * EPS32)
    # a point that faces away from the wall gives nothing with cosines, the same without
    away = -towards
    on_away = np.asarray(sim.render_points(scan, time, x, away, 1.0, 1.0, cosines=True))
    off_away = np.asarray(sim.render_points(scan, time, x, away, 1.0, 1.0, cosines=False))
    assert np.all(on_away == 0)
    np.testing.assert_array_equal(off_away, off)
    # normals are only optional without cosines
    np.testing.assert_array_equal(
        np.asarray(sim.render_points(scan, time, x, None, 1.0, 1.0, cosines=False)), off)


# ---------------------------------------------------------------------------------------------
# fronto-parallel plane
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cosines", [True, False])
def test_disk_closed_form(cosines):
    """Centred confocal point over a disk of radius R at depth d.

    With ρ = distance from the axis and r² = ρ² + d², dA = 2πρ dρ = 2π r dr, so the signal per
    unit distance is 2π d⁴ r⁻⁷ with cosines (all four cosines equal d/r) and 2π r⁻³ without;
    bin k collects it weighted by the triangle around its centre at path t = 2r.
    """
    d, R = 0.4, 0.3
    time = nj.TimeAxis(0.7, 0.01, 40)
    n = 6000
    rho = (np.arange(n) + 0.5) * R / n
    ang = np.arange(n) * 2.399963229728653  # golden angle: spread the x, y coordinates
    pts = np.column_stack([rho * np.cos(ang), rho * np.sin(ang), np.full(n, d)])
    area = 2 * np.pi * rho * R / n  # exact ring areas
    scan = nj.Scan.confocal(np.zeros((1, 3)))
    got = np.asarray(sim.render_points(scan, time, pts, [0.0, 0.0, -1.0], 1.0, area,
                                       cosines=cosines))[0]

    def dens(r):
        return 2 * np.pi * d**4 * r**-7 if cosines else 2 * np.pi * r**-3

    r_max = np.hypot(R, d)
    centres = 0.7 + (np.arange(40) + 0.5) * 0.01  # the axis as defined (float64)
    want = np.zeros(time.n_bins)
    for k, c in enumerate(centres):
        a, b = max(d, (c - 0.01) / 2), min(r_max, (c + 0.01) / 2)
        if b > a:
            want[k] = integrate.quad(lambda r, c=c: dens(r) * _tri(2 * r, c, 0.01), a, b,
                                     points=[c / 2] if a < c / 2 < b else None,
                                     epsabs=0, epsrel=1e-10)[0]
    assert want.max() > 0 and np.count_nonzero(want) > 10
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4 * want.max())
    # the total, in closed form (the axis holds every path)
    total = (np.pi * d**4 / 3 * (d**-6 - r_max**-6) if cosines
             else np.pi * (d**-2 - r_max**-2))
    np.testing.assert_allclose(got.sum(), total, rtol=1e-5)


def test_square_plane_dense_integral_non_confocal():
    """Energy and mean path of an off-centre pair over a square, against scipy's dblquad."""
    d, h = 0.5, 0.15
    l, s = np.array([-0.1, 0.05, 0.0]), np.array([0.12, -0.08, 0.0])
    scan = nj.Scan.pairs(l[None], s[None])
    time = nj.TimeAxis(0.9, 0.005, 120)

    def integrand(y, x, moment):
        p = np.array([x, y, d])
        vl, vs = p - l, p - s
        rl, rs = np.linalg.norm(vl), np.linalg.norm(vs)
        c = (vl[2] / rl) ** 2 * (vs[2] / rs) ** 2  # wall cosine = point cosine = z / r
        return c / (rl**2 * rs**2) * (rl + rs) ** moment

    e0 = integrate.dblquad(integrand, -h, h, -h, h, args=(0,), epsrel=1e-10)[0]
    e1 = integrate.dblquad(integrand, -h, h, -h, h, args=(1,), epsrel=1e-10)[0]
    m = 500
    g = (np.arange(m) + 0.5) / m * 2 * h - h
    X, Y = np.meshgrid(g, g, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(m * m, d)])
    got = np.asarray(sim.render_points(scan, time, pts, [0.0, 0.0, -1.0], 1.0,
                                       (2 * h / m) ** 2))[0]
    np.testing.assert_allclose(got.sum(), e0, rtol=1e-5)
    # the linear split keeps the first moment: Σ c_k i_k = Σ_j w_j path_j
    np.testing.assert_allclose(np.sum(np.asarray(time.centers()) * got), e1, rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# binning
# ---------------------------------------------------------------------------------------------
def test_energy_kept_by_binning():
    rng = np.random.default_rng(3)
    n = 500
    pts = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n),
                           rng.uniform(0.3, 0.6, n)])
    alb, area = rng.uniform(0.2, 1.0, n), rng.uniform(1e-5, 1e-4, n)
    lasers = rng.uniform(-0.3, 0.3, (4, 3)) * [1, 1, 0]
    sensors = rng.uniform(-0.3, 0.3, (5, 3)) * [1, 1, 0]
    scan = nj.Scan.exhaustive(lasers, sensors)
    time = nj.TimeAxis(0.0, 0.004, 500)  # holds every path with margin
    got = np.asarray(sim.render_points(scan, time, pts, None, alb, area, cosines=False))
    L, S = np.asarray(scan.lasers), np.asarray(scan.sensors)
    rl = np.linalg.norm(pts[None] - L[:, None], axis=-1)
    rs = np.linalg.norm(pts[None] - S[:, None], axis=-1)
    want = np.sum(alb * area / (rl**2 * rs**2), axis=1)
    # float32 sums of 500 positive terms of ~10 roundings each: ≲ 64 eps32 even if the bins
    # accumulate sequentially (measured 0.8 eps32)
    np.testing.assert_allclose(got.sum(1), want, rtol=64 * EPS32)
    np.testing.assert_allclose(got @ np.asarray(time.centers()),
                               np.sum(alb * area * (rl + rs) / (rl**2 * rs**2), axis=1),
                               rtol=64 * EPS32)


def test_weight_outside_the_axis_drops_out():
    scan = nj.Scan.confocal(np.zeros((1, 3)))
    time = nj.TimeAxis(0.0, 0.01, 80)  # last centre at 0.795 m of path
    # path 0.798 m: 30 % of the weight would go to bin 80, past the axis
    got = np.asarray(sim.render_points(scan, time, [[0.0, 0.0, 0.399]], None, 1.0, 1.0,
                                       cosines=False))[0]
    w = 1 / 0.399**4
    tol = _tquant(0.798, 0.0, 0.01) / 0.7  # the split of a float32 path
    np.testing.assert_allclose(got[79], 0.7 * w, rtol=tol)
    np.testing.assert_allclose(got.sum(), 0.7 * w, rtol=tol)
    # wholly outside: nothing
    far = sim.render_points(scan, time, [[0.0, 0.0, 0.6]], None, 1.0, 1.0, cosines=False)
    assert float(jnp.abs(far).sum()) == 0.0


# ---------------------------------------------------------------------------------------------
# consistency with the core operator, scan kinds and chunking
# ---------------------------------------------------------------------------------------------
def _scans():
    rng = np.random.default_rng(0)
    g4 = nj.Scan.grid((0.0, 0.0), 0.5, (4, 4))
    g3 = nj.Scan.grid((0.05, 0.0), 0.3, (3, 3))
    return {
        "confocal": nj.Scan.confocal(g4),
        "exhaustive": nj.Scan.exhaustive(nj.Scan.grid((0.0, 0.0), 0.5, (2, 2)), g3),
        "pairs": nj.Scan.pairs(rng.uniform(-0.3, 0.3, (7, 3)) * [1, 1, 0],
                               rng.uniform(-0.3, 0.3, (7, 3)) * [1, 1, 0]),
    }


@pytest.mark.parametrize("kind", ["confocal", "exhaustive", "pairs"])
def test_matches_core_forward_on_voxel_centres(kind):
    scan = _scans()[kind]
    grid = nj.VolumeGrid([-0.2, -0.2, 0.3], [0.2, 0.2, 0.7], (5, 6, 7))
    time = nj.TimeAxis(0.5, 0.01, 120)
    rng = np.random.default_rng(1)
    rho = np.zeros(grid.shape)
    idx = [(1, 2, 3), (4, 0, 6), (2, 5, 0)]
    for i in idx:
        rho[i] = rng.uniform(0.5, 2.0)
    centres = np.asarray(grid.centers())
    pts = np.array([centres[i] for i in idx])
    alb = np.array([rho[i] for i in idx])
    want = np.asarray(nj.forward(scan, time, grid, rho, falloff=True, interp="linear"))
    got = np.asarray(sim.render_points(scan, time, pts, None, alb, 1.0, cosines=False))
    assert np.abs(want).max() > 0
    # paths ≤ 2 m on 1 cm bins from t0 = 0.5
    np.testing.assert_allclose(got, want, rtol=16 * EPS32,
                               atol=_tquant(2.0, 0.5, 0.01) * np.abs(want).max())


def test_exhaustive_equals_pairs_and_chunks_do_not_matter():
    scan = _scans()["exhaustive"]
    rng = np.random.default_rng(2)
    n = 37
    pts = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n),
                           rng.uniform(0.3, 0.5, n)])
    nrm = rng.normal(size=(n, 3)) - [0, 0, 2]
    time = nj.TimeAxis(0.5, 0.01, 90)
    ref = np.asarray(sim.render_points(scan, time, pts, nrm, 1.0, 1e-3))
    assert np.abs(ref).max() > 0
    as_pairs = np.asarray(sim.render_points(scan.as_pairs(), time, pts, nrm, 1.0, 1e-3))
    # the same float32 arithmetic in other groupings (paths ≤ 1.5 m)
    tol = dict(rtol=16 * EPS32, atol=_tquant(1.5, 0.5, 0.01) * np.abs(ref).max())
    np.testing.assert_allclose(as_pairs, ref, **tol)
    for pc, qc in ((1, None), (3, 8), (None, 1000)):
        got = np.asarray(sim.render_points(scan, time, pts, nrm, 1.0, 1e-3, pair_chunk=pc,
                                           point_chunk=qc))
        np.testing.assert_allclose(got, ref, **tol)


@pytest.mark.float64  # asks for dtype=float64 next to the float32 default
def test_float32_default_follows_the_points():
    scan = nj.Scan.confocal(np.zeros((1, 3)))
    time = nj.TimeAxis(0.0, 0.01, 100)
    p32 = np.array([[0.0, 0.0, 0.4]], np.float32)
    out = sim.render_points(scan, time, p32, None, 1.0, 1e-3, cosines=False)
    assert out.dtype == jnp.float32
    out64 = sim.render_points(scan, time, p32, None, 1.0, 1e-3, cosines=False, dtype=np.float64)
    np.testing.assert_allclose(np.asarray(out), np.asarray(out64), rtol=1e-5)


@pytest.mark.float64  # central differences with a 1e-7 step
def test_gradient_matches_finite_differences():
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.4, (2, 2)))
    time = nj.TimeAxis(0.0, 0.01, 200)
    pts = jnp.array([[0.03, -0.02, 0.41], [-0.05, 0.04, 0.47]])
    nrm = jnp.array([[0.1, 0.0, -1.0], [0.0, -0.2, -1.0]])
    weights = jnp.asarray(np.random.default_rng(0).normal(size=(scan.n_pairs, 200)))

    @jax.jit
    def f(p):
        return jnp.sum(weights * sim.render_points(scan, time, p, nrm, 0.8, 1e-3))

    g = np.asarray(jax.grad(f)(pts))
    eps = 1e-7
    for j in range(2):
        for a in range(3):
            dp = jnp.zeros_like(pts).at[j, a].set(eps)
            fd = (f(pts + dp) - f(pts - dp)) / (2 * eps)
            np.testing.assert_allclose(g[j, a], fd, rtol=1e-5, atol=1e-9 * abs(float(f(pts))))


def test_render_mesh_matches_voxelised_forward():
    """A plane rendered from samples ≈ its area voxelisation pushed through nlosjax.forward."""
    mesh = sim.plane((0.02, -0.01, 0.435), 0.12)  # in the plane of voxel centres
    grid = nj.VolumeGrid([-0.1, -0.1, 0.4], [0.1, 0.1, 0.46], (20, 20, 6))
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.4, (3, 3)))
    time = nj.TimeAxis(0.6, 0.02, 30)
    rendered = np.asarray(sim.render_mesh(scan, time, mesh, 40_000, cosines=False))
    vox = sim.voxelize(mesh, grid, mode="area")
    np.testing.assert_allclose(vox.sum(), mesh.area, rtol=1e-12)
    voxel = np.asarray(nj.forward(scan, time, grid, vox, falloff=True, interp="linear"))
    np.testing.assert_allclose(rendered.sum(1), voxel.sum(1), rtol=5e-3)
    np.testing.assert_allclose(rendered, voxel, rtol=0, atol=0.05 * voxel.max())


def test_render_mesh_seed_reproducible():
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.4, (3, 3)))
    time = nj.TimeAxis(0.0, 0.01, 150)
    mesh = sim.sphere((0.0, 0.05, 0.45), 0.07, subdivisions=2)
    a = np.asarray(sim.render_mesh(scan, time, mesh, 3000, seed=5))
    b = np.asarray(sim.render_mesh(scan, time, mesh, 3000, seed=5))
    c = np.asarray(sim.render_mesh(scan, time, mesh, 3000, seed=6))
    np.testing.assert_array_equal(a, b)
    assert a.sum() > 0 and not np.array_equal(a, c)
    # a Scene carries its per-face albedo: half albedo, half signal
    half = np.asarray(sim.render_mesh(scan, time, sim.Scene.from_parts((mesh, 0.5)), 3000, seed=5))
    np.testing.assert_allclose(half, 0.5 * a, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------
def test_clear_errors():
    scan = nj.Scan.confocal(np.zeros((1, 3)))
    time = nj.TimeAxis(0.0, 0.01, 100)
    p = np.array([[0.0, 0.0, 0.4]])
    n = np.array([[0.0, 0.0, -1.0]])
    with pytest.raises(ValueError, match="empty"):
        sim.render_points(scan, time, np.zeros((0, 3)), np.zeros((0, 3)), 1.0, 1.0)
    with pytest.raises(ValueError, match="behind the relay wall"):
        sim.render_points(scan, time, [[0.0, 0.0, -0.1]], n, 1.0, 1.0)
    with pytest.raises(ValueError, match="behind the relay wall"):
        sim.render_points(scan, time, [[0.0, 0.0, 0.0]], n, 1.0, 1.0)
    with pytest.raises(ValueError, match="albedo.*negative"):
        sim.render_points(scan, time, p, n, -0.5, 1.0)
    with pytest.raises(ValueError, match="area.*negative"):
        sim.render_points(scan, time, p, n, 1.0, [-1.0])
    with pytest.raises(ValueError, match=r"points: expected shape \(n, 3\)"):
        sim.render_points(scan, time, [0.0, 0.0, 0.4], n, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"albedo: expected a scalar or shape \(1,\)"):
        sim.render_points(scan, time, p, n, [1.0, 2.0], 1.0)
    with pytest.raises(ValueError, match=r"normals: expected shape \(1, 3\)"):
        sim.render_points(scan, time, p, np.ones((2, 3)), 1.0, 1.0)
    with pytest.raises(ValueError, match="zero-length"):
        sim.render_points(scan, time, p, [[0.0, 0.0, 0.0]], 1.0, 1.0)
    with pytest.raises(ValueError, match="normals: required"):
        sim.render_points(scan, time, p, None, 1.0, 1.0, cosines=True)
    with pytest.raises(ValueError, match="scan: expected"):
        sim.render_points(p, time, p, n, 1.0, 1.0)
    with pytest.raises(ValueError, match="occluder"):
        sim.render_points(scan, time, p, n, 1.0, 1.0, visibility=True)
    with pytest.raises(ValueError, match="empty"):
        sim.render_mesh(scan, time, trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)))
    behind = sim.plane((0.0, 0.0, 0.01), 0.1, rotation=(0, 60, 0))  # tilted through the wall
    with pytest.raises(ValueError, match="behind the relay wall"):
        sim.render_mesh(scan, time, behind, 100)


def _has_embree() -> bool:
    import trimesh.ray

    return bool(trimesh.ray.has_embree)


@pytest.fixture(params=["pure", "embree"])
def ray_engine(request, monkeypatch):
    """Run a visibility test with trimesh's pure-Python intersector (rtree, a dependency) and,
    where ``embreex`` is installed, with Embree: the simulator's answer must not depend on it."""
    import trimesh.ray.ray_triangle

    from nlosjax.simulate import render

    if request.param == "pure":
        monkeypatch.setattr(render, "_ray_engine",
                            lambda mesh: trimesh.ray.ray_triangle.RayMeshIntersector(mesh))
    elif not _has_embree():
        pytest.skip("embreex not installed (optional: pip install embreex)")
    return request.param


def test_visibility_of_a_sphere_is_its_lit_hemisphere(ray_engine):
    mesh = sim.sphere((0.02, -0.03, 0.5), 0.1, subdivisions=4)
    s = sim.sample_surface(mesh, 3000, seed=0)
    wall = np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.0]])
    vis = sim.visibility_mask(mesh, s.points, s.normals, wall)
    for i, w in enumerate(wall):
        d = w - s.points
        cos = np.sum(d * s.normals, axis=1) / np.linalg.norm(d, axis=1)
        clear = np.abs(cos) > 0.1  # away from the (faceted) silhouette
        np.testing.assert_array_equal(vis[i, clear], cos[clear] > 0)
        assert 0.3 < vis[i].mean() < 0.7


def test_visibility_occluder_drops_shadowed_points(ray_engine):
    front = sim.plane((0.0, 0.0, 0.3), 0.06)  # a 6 cm square 0.3 m deep ...
    back_mesh = sim.plane((0.0, 0.0, 0.5), 0.3)  # ... shadows part of a plane at 0.5 m
    scene = sim.Scene.from_parts(front, back_mesh)
    g = (np.arange(60) + 0.5) / 60 * 0.3 - 0.15
    X, Y = np.meshgrid(g, g, indexing="ij")
    back = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 0.5)])
    wall = np.array([[0.0, 0.0, 0.0], [0.1, -0.05, 0.0], [-0.2, 0.1, 0.0]])
    scan = nj.Scan.confocal(wall)
    time = nj.TimeAxis(0.4, 0.01, 120)
    nrm = [0.0, 0.0, -1.0]
    got = np.asarray(sim.render_points(scan, time, back, nrm, 1.0, 1e-4, visibility=True,
                                       occluder=scene.mesh))
    free = np.asarray(sim.render_points(scan, time, back, nrm, 1.0, 1e-4))
    for p, w in enumerate(wall):
        q = w + (back - w) * (0.3 / 0.5)  # where the segment to the wall crosses z = 0.3
        shadow = (np.abs(q[:, 0]) < 0.03) & (np.abs(q[:, 1]) < 0.03)
        assert shadow.sum() > 20
        want = np.asarray(sim.render_points(nj.Scan.confocal(w[None]), time, back[~shadow],
                                            nrm, 1.0, 1e-4))[0]
        # float32 sums over the lit samples in another order (zero weights against dropped
        # samples): measured 4.9e-6 relative in a bin of ~3600 terms
        np.testing.assert_allclose(got[p], want, rtol=2e-5, atol=1e-6 * want.max())
        assert got[p].sum() < free[p].sum()
    # render_mesh passes the scene as its own occluder
    n = 5000 if ray_engine == "embree" else 1000  # the pure-Python intersector is slow
    a = np.asarray(sim.render_mesh(scan, time, scene, n, visibility=True))
    b = np.asarray(sim.render_mesh(scan, time, scene, n, visibility=False))
    assert np.all(a.sum(1) < b.sum(1))
