"""Scenes: loading and placement, procedural shapes, sampling, voxelisation, depth maps."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import nlosjax as nj
from nlosjax import simulate as sim


def test_bunny_load_place_render(shared_data):
    mesh = sim.load_mesh(shared_data("meshes/bun_zipper_res4.ply"))
    # the file marks two removed faces as comment lines inside the body; they stay out
    assert len(mesh.faces) == 946
    assert 440 < len(mesh.vertices) <= 453  # trimesh drops unreferenced vertices
    placed = sim.place_mesh(mesh, center=(0.0, 0.05, 0.45), size=0.3, rotation=(0, 180, 0))
    lo, hi = placed.bounds
    np.testing.assert_allclose(0.5 * (lo + hi), [0.0, 0.05, 0.45], atol=1e-12)
    np.testing.assert_allclose(np.max(hi - lo), 0.3, rtol=1e-12)
    np.testing.assert_allclose(placed.area, mesh.area * (0.3 / np.max(mesh.extents)) ** 2,
                               rtol=1e-9)
    scan = nj.Scan.confocal(nj.Scan.grid((0.0, 0.0), 0.5, (4, 4)))
    time = nj.TimeAxis(0.0, 0.01, 150)
    data = np.asarray(sim.render_mesh(scan, time, placed, 5000))
    assert data.shape == (16, 150) and np.all(data >= 0) and data.sum() > 0
    # no signal before the nearest path
    wall = np.asarray(scan.sensor_points)
    first = 2 * np.min(np.linalg.norm(placed.vertices[None] - wall[:, None], axis=-1))
    assert data[:, : int(first / 0.01) - 1].sum() == 0
    grid = nj.VolumeGrid([-0.25, -0.25, 0.25], [0.25, 0.25, 0.65], (16, 16, 16))
    depth, mask = sim.depth_map(placed, grid)
    assert mask.sum() > 20 and np.all(depth[mask] >= lo[2] - 1e-12)


def test_load_mesh_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        sim.load_mesh(tmp_path / "nope.obj")
    bad = tmp_path / "empty.obj"
    bad.write_text("# nothing here\n")
    with pytest.raises(ValueError, match="empty|could not read|expected a triangle mesh"):
        sim.load_mesh(bad)
    good = tmp_path / "tri.obj"
    good.write_text("v 0 0 1\nv 1 0 1\nv 0 1 1\nf 1 2 3\n")
    np.testing.assert_allclose(sim.load_mesh(good).area, 0.5)


def test_rotation_matrix():
    np.testing.assert_allclose(sim.rotation_matrix((0, 0, 90)) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(sim.rotation_matrix((90, 0, 0)) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(sim.rotation_matrix((0, 180, 0)) @ [0, 0, 1], [0, 0, -1],
                               atol=1e-15)
    with pytest.raises(ValueError, match="proper rotation"):
        sim.rotation_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="Euler"):
        sim.rotation_matrix([1.0, 2.0])


def test_planar_shapes_face_the_wall_and_have_the_right_area():
    s = sim.letter_s((0.0, 0.0, 0.4), 0.3, stroke=0.05)
    r = (0.3 - 0.05) / 4
    # two 240° arcs of radius r: a strip of width `stroke` around a centreline of 8πr/3
    np.testing.assert_allclose(s.area, 0.05 * 8 * np.pi * r / 3, rtol=2e-3)
    np.testing.assert_allclose(s.extents[1], 0.3, rtol=5e-3)
    txt = sim.text_mesh("S", (0.0, 0.0, 0.5), 0.07)
    np.testing.assert_allclose(txt.area, 15 * 0.01**2, rtol=1e-12)  # 15 cells in the glyph
    chart = sim.resolution_chart((0.0, 0.0, 0.6), widths=(0.02, 0.01))
    np.testing.assert_allclose(chart.area, 6 * 5 * (0.02**2 + 0.01**2), rtol=1e-12)
    tilted = sim.plane((0.0, 0.0, 0.5), (0.2, 0.1), rotation=(0, 30, 0))
    for m in (s, txt, chart, sim.plane((0, 0, 0.5), 0.1), sim.disk((0, 0, 0.5), 0.05),
              sim.depth_steps([0.3, 0.4], 0.1)):
        np.testing.assert_allclose(m.face_normals, np.broadcast_to([0.0, 0.0, -1.0],
                                                                   m.face_normals.shape),
                                   atol=1e-12)
        assert np.all(m.vertices[:, 2] > 0)
    np.testing.assert_allclose(tilted.face_normals @ [0, 0, -1], np.cos(np.pi / 6), rtol=1e-12)
    np.testing.assert_allclose(tilted.area, 0.02, rtol=1e-12)
    with pytest.raises(ValueError, match="unknown"):
        sim.text_mesh("S#", (0, 0, 0.5), 0.1)
    with pytest.raises(ValueError, match="stroke"):
        sim.letter_s((0, 0, 0.5), 0.3, stroke=0.2)


def test_sample_surface_is_area_weighted():
    small = sim.plane((-0.1, 0.0, 0.4), 0.05)
    big = sim.plane((0.1, 0.0, 0.5), 0.1)  # four times the area
    scene = sim.Scene.from_parts((small, 0.3), (big, 0.9))
    for method in ("stratified", "random"):
        s = scene.sample(20_000, seed=1, method=method)
        assert len(s) == 20_000
        np.testing.assert_allclose(s.total_area, scene.mesh.area, rtol=1e-12)
        on_big = s.points[:, 2] > 0.45
        frac = on_big.mean()
        tol = 1e-3 if method == "stratified" else 5 * np.sqrt(0.8 * 0.2 / 20_000)
        assert abs(frac - 0.8) < tol
        np.testing.assert_allclose(s.albedo[on_big], 0.9)
        np.testing.assert_allclose(s.albedo[~on_big], 0.3)
        np.testing.assert_allclose(s.normals, np.broadcast_to([0, 0, -1.0], s.normals.shape))
        assert np.all(np.abs(s.points[on_big, 0] - 0.1) <= 0.05 + 1e-12)
    a = sim.sample_surface(big, 500, seed=3)
    np.testing.assert_array_equal(a.points, sim.sample_surface(big, 500, seed=3).points)
    assert not np.array_equal(a.points, sim.sample_surface(big, 500, seed=4).points)
    sph = sim.sample_surface(sim.sphere((0, 0, 0.5), 0.1, subdivisions=3), 2000, seed=0)
    outward = (sph.points - [0, 0, 0.5]) / np.linalg.norm(sph.points - [0, 0, 0.5], axis=1)[:, None]
    assert np.all(np.sum(outward * sph.normals, axis=1) > 0.98)
    with pytest.raises(ValueError, match="empty"):
        sim.sample_surface(trimesh.Trimesh(), 10)
    with pytest.raises(ValueError, match="positive number"):
        sim.sample_surface(big, 0)


def test_voxelize():
    grid = nj.VolumeGrid([-0.1, -0.1, 0.3], [0.1, 0.1, 0.5], (10, 10, 10))
    p = sim.plane((0.0, 0.0, 0.41), 0.1)  # inside voxel slice z ∈ [0.40, 0.42)
    vol = sim.voxelize(p, grid, mode="area", face_albedo=0.5)
    np.testing.assert_allclose(vol.sum(), 0.5 * 0.01, rtol=1e-12)
    assert np.all(vol[:, :, [i for i in range(10) if i != 5]] == 0)
    # the square covers voxels 2..7 in x and y (faces at ±0.05 m, voxels 2 cm)
    occ = sim.voxelize(p, grid, mode="occupancy", face_albedo=0.5)
    assert set(np.unique(occ)) == {0.0, 0.5}
    np.testing.assert_array_equal(np.argwhere(occ[:, :, 5].sum(1) > 0).ravel(), np.arange(2, 8))
    # fully covered voxels get (2 cm)² of area each, up to sampling noise
    np.testing.assert_allclose(vol[3:7, 3:7, 5], 0.5 * 0.02**2, rtol=0.1)
    pts = sim.point_targets([[0.0, 0.0, 0.35], [0.05, -0.05, 0.45]], area=2e-4, albedo=[1, 0.5])
    pv = sim.voxelize(pts, grid)
    np.testing.assert_allclose(pv[5, 5, 2], 2e-4)
    np.testing.assert_allclose(pv[7, 2, 7], 1e-4)
    assert np.count_nonzero(pv) == 2
    with pytest.raises(ValueError, match="mode"):
        sim.voxelize(p, grid, mode="max")


def test_depth_map_tilted_plane_and_sphere():
    grid = nj.VolumeGrid([-0.2, -0.2, 0.2], [0.2, 0.2, 0.8], (20, 20, 8))
    xs, ys, _ = sim.grid_axes(grid)
    tilted = sim.plane((0.0, 0.0, 0.5), 0.29, rotation=(0, 20, 0))  # edges between columns
    depth, mask = sim.depth_map(tilted, grid)
    X, _ = np.meshgrid(xs, ys, indexing="ij")
    # rotating about y by +20°: z = 0.5 − x·tan(20°) over the projected footprint
    inside = np.abs(X) < 0.145 * np.cos(np.deg2rad(20))
    inside &= np.abs(np.meshgrid(xs, ys, indexing="ij")[1]) < 0.145
    np.testing.assert_array_equal(mask, inside)
    np.testing.assert_allclose(depth[mask], 0.5 - X[mask] * np.tan(np.deg2rad(20)), atol=1e-12)
    assert np.all(np.isnan(depth[~mask]))
    c, r = np.array([0.03, -0.02, 0.5]), 0.12
    sph = sim.sphere(c, r, subdivisions=5)
    depth, mask = sim.depth_map(sph, grid)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    rho2 = (X - c[0]) ** 2 + (Y - c[1]) ** 2
    sure = rho2 < (0.97 * r) ** 2
    assert np.all(mask[sure]) and not np.any(mask[rho2 > r**2])
    # the front cap z = c − √(r² − ρ²), up to the faceting of the icosphere
    np.testing.assert_allclose(depth[sure], c[2] - np.sqrt(r**2 - rho2[sure]), atol=2e-3)
    # a scene hides faces of zero albedo; samples give the same depth for a flat target
    scene = sim.Scene.from_parts((sim.plane((0.0, 0.0, 0.3), 0.1), 0.0),
                                 (sim.plane((0.0, 0.0, 0.6), 0.2), 1.0))
    d_scene, m_scene = scene.depth_map(grid)
    np.testing.assert_allclose(d_scene[m_scene], 0.6)
    d_s, m_s = sim.depth_map(scene.sample(20_000), grid)
    np.testing.assert_array_equal(m_s, m_scene)
    np.testing.assert_allclose(d_s[m_s], 0.6)


def test_scene_from_parts_keeps_albedo_per_face():
    a, b = sim.plane((0, 0, 0.4), 0.1), sim.sphere((0.2, 0, 0.5), 0.05, subdivisions=1)
    sc = sim.Scene.from_parts((a, 0.25), b, name="two")
    assert len(sc.mesh.faces) == len(a.faces) + len(b.faces)
    np.testing.assert_array_equal(sc.face_albedo[: len(a.faces)], 0.25)
    np.testing.assert_array_equal(sc.face_albedo[len(a.faces):], 1.0)
    np.testing.assert_allclose(sc.mesh.area, a.area + b.area)
    with pytest.raises(ValueError, match="albedos >= 0"):
        sim.Scene.from_parts((a, -1.0))
    with pytest.raises(ValueError, match="at least one"):
        sim.Scene.from_parts()
