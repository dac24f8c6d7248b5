"""Phasor fields (``method="phasor"``) beside bp, fbp, LCT, f-k, gram-wiener and gram-cg.

Cases (``--cases``, comma separated; all by default):

* ``speed``: warm times in one run of the phasor reconstruction against the voxel-driven
  backprojection (``nlosjax.backproject``, falloff off) and f-k, on a confocal 64×64 scan of a
  0.7 m wall into 64³ voxels, and on a 5D 16²×16² scan of a 1 m wall into 32³ (issue
  targets: phasor ≤ 1× BP and ≤ 2× f-k on the first, ≤ 2× BP on the second);
* ``letters``: simulated letter scenes with ground truth, a confocal 32×32 and a 5D 8²×8²
  scan of a 0.64 m wall, grids of 1 cm voxels, SPAD noise: time, MIP depth errors and MIP IoU
  of every method (LCT and f-k by normal moveout on the 5D scan);
* ``su``, ``toy``, ``bunny``: the public captures in ../shared/data (as read by
  ``bench_baselines.py``): time and MIP images of every method, default options.

Outputs under ``--out`` (default ``benchmarks/figures/phasor``): ``<case>/summary.png`` (MIP
images side by side), ``<case>/mip_<method>.png``, ``results.json`` with the machine named.
``benchmarks/figures/phasor_<case>.png`` and ``phasor_results.json`` are copies of a run.

Run:  python benchmarks/bench_phasor.py [--cases speed,letters,su,toy,bunny] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_baselines import _load, best_time, machine, run_methods, strip  # noqa: E402

import nlosjax as nj  # noqa: E402
from nlosjax import simulate as sim  # noqa: E402

METHODS = [("bp", {}), ("fbp", {}), ("lct", {}), ("fk", {}), ("gram-wiener", {}),
           ("gram-cg", {}), ("phasor", {})]


def _timed_capture(rng, scan, t, grid, bp_repeat):
    """A Poisson-noise capture of ``scan`` and the warm time of its voxel backprojection."""
    m = nj.Measurement(scan, t, jnp.asarray(rng.poisson(1.0, (scan.n_pairs, t.n_bins)),
                                            jnp.float32))
    _, t_bp, _ = best_time(lambda: nj.backproject(m, grid, falloff=False, interp="linear"),
                           repeat=bp_repeat)
    return m, t_bp


def case_speed(args):
    rng = np.random.default_rng(0)
    out = {}
    # confocal 64×64 → 64³
    grid = nj.VolumeGrid([-0.35, -0.35, 0.2], [0.35, 0.35, 0.9], (64, 64, 64))
    m, t_bp = _timed_capture(rng, nj.Scan.confocal(nj.Scan.grid((0, 0), 0.7, (64, 64))),
                             nj.TimeAxis(0.0, 0.008, 256), grid, 2)
    p_fk, p_ph = nj.plan(m, grid, "fk"), nj.plan(m, grid, "phasor")
    _, t_fk, _ = best_time(p_fk, m)
    _, t_ph, _ = best_time(p_ph, m)
    out["confocal_64"] = {"bp_s": t_bp, "fk_s": t_fk, "phasor_s": t_ph,
                          "phasor_over_bp": t_ph / t_bp, "phasor_over_fk": t_ph / t_fk,
                          "phasor": p_ph.info["phasor"]}
    print(f"  confocal 64² → 64³: bp {t_bp:.2f} s, f-k {t_fk:.3f} s, phasor {t_ph:.3f} s "
          f"({t_ph / t_bp:.2f}× bp, {t_ph / t_fk:.2f}× f-k)")
    # 5D 16²×16² → 32³
    pts = nj.Scan.grid((0, 0), 1.0, (16, 16))
    grid = nj.VolumeGrid([-0.5, -0.5, 0.2], [0.5, 0.5, 1.4], (32, 32, 32))
    m, t_bp = _timed_capture(rng, nj.Scan.exhaustive(pts, pts), nj.TimeAxis(0.0, 0.02, 200),
                             grid, 1)
    p_ph = nj.plan(m, grid, "phasor")
    _, t_ph, _ = best_time(p_ph, m, repeat=2)
    out["5d_16"] = {"bp_s": t_bp, "phasor_s": t_ph, "phasor_over_bp": t_ph / t_bp,
                    "phasor": p_ph.info["phasor"]}
    print(f"  5D 16²×16² → 32³: bp {t_bp:.2f} s, phasor {t_ph:.2f} s ({t_ph / t_bp:.2f}× bp)")
    return out


def letter_scene():
    return sim.Scene.from_parts((sim.text_mesh("NJ", (0.0, 0.0, 0.4), 0.22), 1.0),
                                name="letters NJ at 0.40 m")


def case_letters(args):
    scene = letter_scene()
    wall = 0.64
    grid = nj.VolumeGrid([-0.32, -0.32, 0.25], [0.32, 0.32, 0.55], (64, 64, 30))  # 1 cm
    depth, mask = scene.depth_map(grid)
    noise = sim.SpadNoise(photons=2e6, dark=0.02, ambient=0.02, jitter_sigma=0.006)
    res = {}
    for name, scan in (
            ("confocal_32", nj.Scan.confocal(nj.Scan.grid((0, 0), wall, (32, 32)))),
            ("5d_8", nj.Scan.exhaustive(nj.Scan.grid((0, 0), wall, (8, 8)),
                                        nj.Scan.grid((0, 0), wall, (8, 8))))):
        far = 2.0 * np.sqrt(2 * wall**2 + 0.55**2)
        t = nj.TimeAxis(0.0, 0.01, int(np.ceil(far / 0.01)) + 4)
        m = sim.simulate_measurement(scan, t, scene, 60_000, noise=noise, seed=0)
        m = m.with_data(jnp.asarray(m.data, jnp.float32))
        methods = METHODS if scan.kind == "confocal" else [
            (n, {**o, "nmo": True}) if n in ("lct", "fk") else (n, o) for n, o in METHODS]
        print(f"  {name}: {scene.name}, {m.scan.n_pairs} pairs, {t.n_bins} bins, grid "
              f"{grid.shape}")
        rows = run_methods(f"letters_{name}", m, grid, args.out, methods, gt=(depth, mask))
        res[name] = {"grid": list(grid.shape), "rows": strip(rows)}
    return res


def case_data(name, args):
    loaded = _load(name, False)
    if loaded is None:
        print(f"  data file for {name!r} not found: skipped")
        return None
    m, grid, methods = loaded
    # bench_baselines' own list (its LCT setting for SU) without its extra λ, and phasor
    methods = [(n, o) for n, o in methods if "label" not in o] + [("phasor", {})]
    print(f"  scan {m.scan.grid_shape}, {m.time.n_bins} bins of {float(m.time.bin_width):.4g} m"
          f", grid {grid.shape}")
    rows = run_methods(name, m.with_data(jnp.asarray(m.data, jnp.float32)), grid, args.out,
                       methods)
    return {"grid": list(grid.shape), "rows": strip(rows)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="speed,letters,su,toy,bunny")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).resolve().parent / "figures" / "phasor")
    args = ap.parse_args()
    results = {"machine": machine(), "jax": jax.__version__}
    print(results["machine"])
    for case in args.cases.split(","):
        print(f"[{case}]")
        if case == "speed":
            results[case] = case_speed(args)
        elif case == "letters":
            results[case] = case_letters(args)
        else:
            results[case] = case_data(case, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print(f"wrote {args.out / 'results.json'}")


if __name__ == "__main__":
    main()
