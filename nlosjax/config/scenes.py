"""The geometry of a simulated run: its scene, grid box and time window, and the impossible
geometries a config is refused for (a scene behind the wall or outside the grid, a time window
that reaches nothing)."""

from __future__ import annotations

import math
import typing

from .errors import ConfigError
from .paths import resolve_path

if typing.TYPE_CHECKING:
    from .schema import Grid, RunConfig, Simulation

__all__ = ["build_scene", "simulation_grid_box", "simulation_time", "check_geometry"]


def _demo_z_range():
    from ..simulate.demo import DemoConfig

    return DemoConfig().z_range


def build_scene(sim: Simulation, base_dir):
    """The :class:`nlosjax.simulate.Scene` of a simulation (meshes loaded and placed)."""
    from ..simulate import scenes
    from ..simulate.demo import demo_scene

    if sim.scene == "demo":
        return demo_scene()
    parts = []
    for i, p in enumerate(sim.scene):
        rot = None if p.rotation is None else list(p.rotation)
        try:
            if p.kind == "letter_s":
                mesh = scenes.letter_s(p.center, p.size, rotation=rot)
            elif p.kind == "text":
                mesh = scenes.text_mesh(p.text, p.center, p.size, rotation=rot)
            elif p.kind == "plane":
                mesh = scenes.plane(p.center, p.size, rotation=rot)
            elif p.kind == "sphere":
                mesh = scenes.sphere(p.center, p.size / 2)
            else:
                path = resolve_path(p.path, base_dir, f"data.simulate.scene[{i}].path")
                mesh = scenes.place_mesh(scenes.load_mesh(path), p.center, p.size, rot)
        except ConfigError:
            raise
        except (ValueError, FileNotFoundError) as exc:
            raise ConfigError(f"data.simulate.scene[{i}]", str(exc)) from None
        parts.append((mesh, p.albedo))
    name = " + ".join(p.kind if p.kind != "text" else f"text {p.text!r}" for p in sim.scene)
    return scenes.Scene.from_parts(*parts, name=name)


def simulation_grid_box(sim: Simulation, grid: Grid):
    """``(lo, hi)`` of a simulation's grid: the given box, or the demo's (wall × 0.2-0.6 m)."""
    if grid.lo is not None:
        return tuple(grid.lo), tuple(grid.hi)
    h = sim.wall_width / 2
    z0, z1 = _demo_z_range()
    return (-h, -h, float(z0)), (h, h, float(z1))


def simulation_time(sim: Simulation, grid: Grid, scene_bounds) -> tuple[float, float, int]:
    """``(t0, bin_width, n_bins)``: ``n_bins`` given, or enough for the farthest corner of the
    grid box (for kind default/box) and of the scene from every corner of the scan."""
    if sim.n_bins is not None:
        return sim.t0, sim.bin_width, sim.n_bins
    import numpy as np

    h = sim.wall_width / 2
    corners_wall = np.array([[sx * h, sy * h, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    boxes = [np.asarray(scene_bounds, float)]
    if grid.kind in ("default", "box"):
        lo, hi = simulation_grid_box(sim, grid)
        boxes.append(np.array([lo, hi], float))
    far = 0.0
    for b in boxes:
        pts = np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1)
                        for k in (0, 1)])
        d = np.linalg.norm(pts[:, None, :] - corners_wall[None, :, :], axis=-1)
        far = max(far, float(2 * d.max()))
    n = int(math.ceil((far - sim.t0) / sim.bin_width)) + 4
    return sim.t0, sim.bin_width, max(n, 1)


def check_geometry(cfg: RunConfig, base_dir):
    """Impossible geometry that needs the scene: behind the wall, outside the grid, unreachable.

    Returns the simulation's ``(t0, bin_width, n_bins)`` (None for a capture).
    """
    import numpy as np

    sim = cfg.data.simulate
    if sim is None:
        return None
    scene = build_scene(sim, base_dir)
    b = scene.bounds
    if b[0, 2] <= 0:
        raise ConfigError("data.simulate.scene", f"the scene reaches z = {b[0, 2]:.3g} m, at or "
                                                 "behind the relay wall (z = 0)")
    t0, w, n = simulation_time(sim, cfg.grid, b)
    t_end = t0 + n * w
    h = sim.wall_width / 2
    if cfg.grid.kind in ("default", "box"):
        lo, hi = (np.asarray(v, float) for v in simulation_grid_box(sim, cfg.grid))
        if np.any(b[1] < lo) or np.any(b[0] > hi):
            raise ConfigError("grid", f"the scene's bounding box {np.round(b, 3).tolist()} lies "
                                      f"outside the grid box lo = {lo.tolist()}, hi = "
                                      f"{hi.tolist()} (m)")
        # shortest and longest round trip between the scanned square and the grid box
        gap = [max(0.0, lo[a] - h, -h - hi[a]) for a in (0, 1)]
        reach = [max(hi[a] + h, h - lo[a]) for a in (0, 1)]
        d_min = math.sqrt(gap[0] ** 2 + gap[1] ** 2 + lo[2] ** 2)
        d_max = math.sqrt(reach[0] ** 2 + reach[1] ** 2 + hi[2] ** 2)
        if 2 * d_min >= t_end or 2 * d_max <= t0:
            raise ConfigError("data.simulate", f"the time window [{t0:.3g}, {t_end:.3g}] m of "
                                               f"path reaches no voxel of the grid (round trips "
                                               f"{2 * d_min:.3g}-{2 * d_max:.3g} m); change t0, "
                                               "n_bins or bin_width, or move the grid")
    if 2 * float(b[0, 2]) >= t_end:
        raise ConfigError("data.simulate.n_bins", f"the time window ends at {t_end:.3g} m of "
                                                  f"path, before the nearest point of the scene "
                                                  f"(z = {b[0, 2]:.3g} m, {2 * b[0, 2]:.3g} m "
                                                  "there and back)")
    return (t0, w, n)
