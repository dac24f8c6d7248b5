"""Priors at little extra cost (issue 6; the paper's Fig. 6 setting).

1. Noisy simulations (the procedural S, confocal, several photon budgets): MIP depth errors,
   IoU, iterations and time for no prior (gram-cg), each prior alone (non-negativity, L1, TV)
   and all together, with FISTA and ADMM.
2. Real confocal data (data_s_u.mat with the reference preprocessing, toy_transient.mat): time,
   iterations and the cost of one iteration against one backprojection; MIP images written to
   ``--out``.

Run:  python benchmarks/bench_priors.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

import nlosjax as nj
from nlosjax import metrics
from nlosjax._platform import describe
from nlosjax.simulate import SpadNoise, simulate_measurement
from nlosjax.simulate.scenes import Scene, letter_s

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared" /
                           "data"))

PRIORS = [
    ("none (gram-cg)", "gram-cg", {"max_steps": 30}),
    ("nonneg", "gram-fista", {}),
    ("nonneg+L1", "gram-fista", {"l1": 2e-3}),
    ("nonneg+TV", "gram-fista", {"tv": 2e-4}),
    ("all (FISTA)", "gram-fista", {"l1": 2e-3, "tv": 2e-4}),
    ("all (ADMM)", "gram-admm", {"l1": 2e-3, "tv": 2e-4, "max_steps": 300}),
]


def row(label, r, bp_s, s=None):
    i = r.info
    n = i.get("iterations", "")
    # a planned method (gram-cg) runs as one program: its apply time stands for both
    dec = i.get("time_deconvolution_s", i.get("time_apply_s", 0.0))
    per = dec / n if n else float("nan")
    txt = (f"{label:<16}{i.get('time_backprojection_s', 0.0):>8.3f}{dec:>9.3f}{str(n):>7}"
           f"{per * 1e3:>10.2f}{per / bp_s * 100 if n else float('nan'):>10.2f}")
    if s is not None:
        txt += (f"{s['depth_mean'] * 1e3:>9.2f}{s['depth_median'] * 1e3:>9.2f}"
                f"{s['depth_rmse'] * 1e3:>9.2f}{s['iou']:>6.2f}")
    return txt


HEAD = (f"{'prior':<16}{'bp s':>8}{'deconv s':>9}{'iters':>7}{'ms/iter':>10}{'%bp/iter':>10}")


def simulations(quick):
    n = 32 if quick else 48
    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (n, n)), grid_shape=(n, n))
    t = nj.TimeAxis(0.0, 0.0048, 300)
    grid = nj.VolumeGrid([-0.15, -0.15, 0.25], [0.15, 0.15, 0.45], (32, 32, 24) if quick
                         else (48, 48, 32))
    sc = Scene.from_parts((letter_s((0.0, 0.0, 0.35), 0.22), 1.0), name="S")
    gt_depth, mask = sc.depth_map(grid)
    for photons in ((1e5, 1e7) if quick else (1e5, 1e6, 1e7)):
        meas = simulate_measurement(scan, t, sc, 40_000, seed=1,
                                    noise=SpadNoise(photons=photons, dark=0.05, ambient=0.05,
                                                    jitter_sigma=0.004))
        print(f"\n== simulated S, confocal {n}x{n}, grid {grid.shape}, {photons:.0e} photons")
        print(HEAD + f"{'mean mm':>9}{'med mm':>9}{'rmse mm':>9}{'IoU':>6}")
        bp_s = None
        for label, method, opts in PRIORS:
            nj.reconstruct(meas, grid, method=method, **opts)  # compile + kernel cache
            r = nj.reconstruct(meas, grid, method=method, **opts)
            bp_s = bp_s or r.info.get("time_backprojection_s", r.info.get("time_apply_s"))
            s = metrics.score(np.asarray(r.albedo, np.float64), grid, gt_depth, mask)
            print(row(label, r, bp_s, s))


def real(quick, out):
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
        print(f"\n== {name}: {m.scan.n_pairs} pairs, {m.time.n_bins} bins, grid {grid.shape}")
        print(HEAD)
        bp_s = None
        mips = {}
        for label, method, opts in PRIORS:
            nj.reconstruct(m, grid, method=method, **opts)
            r = nj.reconstruct(m, grid, method=method, **opts)
            bp_s = bp_s or r.info.get("time_backprojection_s", r.info.get("time_apply_s"))
            print(row(label, r, bp_s))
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
    args = ap.parse_args()
    print(f"machine: {describe()}")
    if not args.skip_sim:
        simulations(args.quick)
    if not args.skip_real:
        real(args.quick, args.out)


if __name__ == "__main__":
    main()
