"""Priors that help by default, at the paper's cost (issue 15; the paper's Fig. 6 setting).

1. Noisy simulations (the procedural S and the bunny mesh; confocal 32² and 5-D 8²×8² scans;
   10⁴, 10⁵, 10⁶ photons): MIP depth RMSE, IoU and time of gram-wiener, gram-cg and the priors
   with their defaults (gram-admm, gram-fista; gram-admm also with GCV's λ alone), against one
   voxel-driven backprojection of the same capture; and the Tikhonov weight's rules (the
   default ``snr="auto"`` and GCV's) against the supervised optimum of a λ sweep of
   gram-admm (ratios printed).
2. Real confocal data (data_s_u.mat with the reference preprocessing, toy_transient.mat): time,
   iterations and the cost of one iteration against one backprojection for no prior, each
   prior alone and all together; MIP images written to ``--out``.

Run:  python benchmarks/bench_priors.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import nlosjax as nj
from nlosjax import metrics
from nlosjax._platform import describe
from nlosjax.simulate import SpadNoise, simulate_measurement
from nlosjax.simulate.scenes import Scene, letter_s

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared" /
                           "data"))

# the Fig. 6/7 comparison on the real captures: weights in the priors' relative units
# (nlosjax.wiener_priors: relative to the unit Tikhonov term at the Wiener solution's peak)
PRIORS = [
    ("gram-wiener", "gram-wiener", {}),
    ("none (gram-cg)", "gram-cg", {"max_steps": 30}),
    ("nonneg (default)", "gram-admm", {}),
    ("nonneg+L1", "gram-admm", {"l1": 0.1}),
    ("nonneg+TV", "gram-admm", {"tv": 0.1}),
    ("all (ADMM)", "gram-admm", {"l1": 0.1, "tv": 0.1}),
    ("all (FISTA)", "gram-fista", {"l1": 0.1, "tv": 0.1}),
]


def row(label, r, bp_s, s=None):
    i = r.info
    n = i.get("iterations", "")
    dec = i.get("time_deconvolution_s", i.get("time_apply_s", 0.0))
    per = dec / n if n else float("nan")
    txt = (f"{label:<18}{dec:>9.3f}{str(n):>7}{per * 1e3:>10.2f}"
           f"{per / bp_s * 100 if n else float('nan'):>10.2f}{dec / bp_s:>9.2f}")
    if s is not None:
        txt += f"{s['depth_rmse'] * 1e3:>9.2f}{s['iou']:>6.3f}"
    return txt


HEAD = f"{'method':<18}{'time s':>9}{'iters':>7}{'ms/iter':>10}{'%bp/iter':>10}{'× bp':>9}"


def _scene(name):
    if name == "S":
        return Scene.from_parts((letter_s((0.0, 0.0, 0.35), 0.22), 1.0), name="S")
    from nlosjax.simulate.scenes import load_mesh, place_mesh

    path = DATA / "meshes" / "bun_zipper_res4.ply"
    if not path.exists():
        return None
    mesh = place_mesh(load_mesh(path), center=(0.0, 0.0, 0.35), size=0.22,
                      rotation=(0.0, 180.0, 0.0))
    return Scene.from_parts((mesh, 1.0), name="bunny")


def _setup(kind, quick):
    if kind == "confocal":
        n = 24 if quick else 32
        scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (n, n)), grid_shape=(n, n))
        grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (32, 32, 24))
    else:
        n = 6 if quick else 8
        wall = nj.Scan.grid((0, 0), 0.5, (n, n))
        scan = nj.Scan.exhaustive(wall, wall, grid_shape=(n, n, n, n))
        grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (24, 24, 16))
    return scan, nj.TimeAxis(0.0, 0.0048, 300), grid


def _timed(meas, grid, method, repeat=1, **opts):
    """The reconstruction and its time: the best of ``repeat`` warm runs (this machine's
    speed moves by tens of % between calls; the simulations' runs take well under a second)."""
    nj.reconstruct(meas, grid, method=method, **opts)  # compile + kernel cache
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        r = nj.reconstruct(meas, grid, method=method, **opts)
        best = min(best, time.perf_counter() - t)
    return r, best


#: Warm runs per timing on the simulations (the best is printed, the BP's too).
REPEAT = 5


def simulations(quick):
    lam_ratios = {}
    for kind in ("confocal", "5d"):
        scan, t, grid = _setup(kind, quick)
        for name in ("S", "bunny"):
            sc = _scene(name)
            if sc is None:
                continue
            gt_depth, mask = sc.depth_map(grid)
            for photons in ((1e4, 1e6) if quick else (1e4, 1e5, 1e6)):
                meas = simulate_measurement(scan, t, sc, 40_000, seed=1,
                                            noise=SpadNoise(photons=photons, dark=0.05,
                                                            ambient=0.05, jitter_sigma=0.004))
                nj.backproject(meas, grid).block_until_ready()
                bp_s = np.inf
                for _ in range(REPEAT):
                    t0 = time.perf_counter()
                    nj.backproject(meas, grid).block_until_ready()  # the voxel-driven gather
                    bp_s = min(bp_s, time.perf_counter() - t0)
                print(f"\n== {name}, {kind} {scan.n_pairs} pairs, grid {grid.shape}, "
                      f"{photons:.0e} photons; one voxel backprojection {bp_s:.3f} s "
                      f"(times: best of {REPEAT})")
                print(HEAD + f"{'rmse mm':>9}{'IoU':>6}")
                for label, method, opts in (("gram-wiener", "gram-wiener", {}),
                                            ("gram-cg", "gram-cg", {}),
                                            ("gram-admm", "gram-admm", {}),
                                            ("admm snr=gcv", "gram-admm", {"snr": "gcv"}),
                                            ("gram-fista", "gram-fista", {})):
                    r, dt = _timed(meas, grid, method, repeat=REPEAT, **opts)
                    r.info["time_apply_s"] = dt
                    s = metrics.score(np.asarray(r.albedo, np.float64), grid, gt_depth, mask)
                    print(row(label, r, bp_s, s), flush=True)
                    if label == "gram-admm":
                        gcv, auto = r.info["lambda_gcv"], r.info["lambda"]
                        print(f"    snr='auto': λ = {auto / gcv:.3g} × GCV's "
                              f"(set by {r.info['lambda_set_by']})")
                # the supervised optimum of the Tikhonov weight (ground truth in hand)
                sweep = []
                for f in (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0):
                    r, _ = _timed(meas, grid, "gram-admm", snr=1.0 / (gcv * f))
                    s = metrics.score(np.asarray(r.albedo, np.float64), grid, gt_depth, mask)
                    print(f"    λ = {gcv * f:.2e} (×{f:<5}) rmse {s['depth_rmse'] * 1e3:6.2f} "
                          f"IoU {s['iou']:.3f}")
                    sweep.append((s["iou"], -s["depth_rmse"], f))
                best = max(sweep)[2]
                top = max(v[0] for v in sweep)
                plateau = [f for iou, _, f in sweep if iou >= top - 0.005]
                rules = {"gcv": 1.0, "auto": auto / gcv}
                for rule, f in rules.items():
                    near = any(p / 3 <= f <= p * 3 for p in plateau)
                    lam_ratios.setdefault(rule, []).append((best / f, near))
                print(f"  supervised optimum λ = {best}× GCV's (plateau within 0.005 IoU: "
                      f"{plateau}); snr='auto' {auto / gcv:.3g}×")
    for rule, v in lam_ratios.items():
        r = np.array([x for x, _ in v])
        print(f"\n{rule}: λ within 3× of the supervised optimum in "
              f"{int(np.sum((r >= 1 / 3) & (r <= 3)))} of {len(r)} cases, of its plateau in "
              f"{sum(n for _, n in v)} (optimum / rule: {sorted(np.round(r, 3).tolist())})")


def real(quick, out, only=None):
    from nlosjax.io.stanford import LCT_REFERENCE, read_stanford_lct

    cases = []
    su = DATA / "stanford_lct" / "data_s_u.mat"
    if su.exists():
        m = read_stanford_lct(su, **LCT_REFERENCE)
        cases.append(("data_s_u", m, nj.VolumeGrid([-0.35, -0.35, 0.4], [0.35, 0.35, 1.2],
                                                   (32, 32, 48) if quick else (64, 64, 96))))
    toy = DATA / "conv_nlos" / "toy_transient.mat"
    if toy.exists():
        from nlosjax.io.conv_nlos import paper_grid, read_conv_nlos

        cases.append(("toy", read_conv_nlos(toy), paper_grid(toy)))
    for name, m, grid in cases:
        if only is not None and name not in only:
            continue
        nj.backproject(m, grid).block_until_ready()
        t0 = time.perf_counter()
        nj.backproject(m, grid).block_until_ready()
        bp_s = time.perf_counter() - t0
        print(f"\n== {name}: {m.scan.n_pairs} pairs, {m.time.n_bins} bins, grid {grid.shape}; "
              f"one voxel backprojection {bp_s:.2f} s")
        print(HEAD)
        mips = {}
        for label, method, opts in [("bp", "bp", {}), ("lct", "lct", {}), ("fk", "fk", {})
                                    ] + PRIORS:
            r, dt = _timed(m, grid, method, **opts)
            r.info["time_apply_s"] = dt
            print(row(label, r, bp_s), flush=True)
            mips[label] = np.asarray(r.albedo).max(axis=2)
        if out is not None:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, axes = plt.subplots(1, len(mips), figsize=(3 * len(mips), 3))
            for ax, (label, img) in zip(axes, mips.items(), strict=True):
                ax.imshow(np.maximum(img, 0).T, origin="lower", cmap="gray")
                ax.set_title(label, fontsize=8)
                ax.axis("off")
            out.mkdir(parents=True, exist_ok=True)
            fig.savefig(out / f"priors_{name}.png", dpi=80, bbox_inches="tight")
            plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="folder for MIP images")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--only", nargs="+", default=None, choices=("data_s_u", "toy"),
                    help="the real captures to run (default: both)")
    args = ap.parse_args()
    print(f"machine: {describe()}")
    if not args.skip_sim:
        simulations(args.quick)
    if not args.skip_real:
        real(args.quick, args.out, args.only)


if __name__ == "__main__":
    main()
