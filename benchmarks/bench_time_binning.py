"""Time binning (``time_binning=``): what summing bins buys and what it costs, in one run.

1. The raw Stanford SU capture (2048 bins of 1.2 mm, as ``nj.load`` reads it) into its derived
   grid with default options, with the bins as measured and with ``time_binning="grid"``:
   time per method (fresh kernel cache) and the largest difference of the two MIPs, each
   scaled to its maximum.
2. Simulated confocal captures (32² scan, 2 mm bins, 32³ grid of 9.4 mm voxels, SPAD noise with
   a Gaussian jitter) at binning factors 1, 2, 4 and 9: depth RMSE and MIP IoU per method.

Run:  python benchmarks/bench_time_binning.py [--skip-su] [--jitter 0.004]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("NLOSJAX_CACHE", tempfile.mkdtemp())  # every kernel calibrated here

import nlosjax as nj  # noqa: E402
from nlosjax import metrics  # noqa: E402
from nlosjax._platform import cpu_count, cpu_model  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def su(methods):
    path = DATA / "stanford_lct" / "data_s_u.mat"
    if not path.exists():
        print(f"[{path} not found: skipped]")
        return
    m = nj.load(path)
    print(f"\nraw SU: {m.scan.n_pairs} pairs, {m.time.n_bins} bins of "
          f"{float(m.time.bin_width) * 1e3:.2f} mm")
    print(f"{'method':<13}{'bins as measured s':>20}{'grid binning s':>16}{'factor':>8}"
          f"{'MIP max diff':>14}")
    for method in methods:
        out = {}
        for binning in (1, "grid"):
            t = time.perf_counter()
            r = nj.reconstruct(m, method=method, time_binning=binning)
            a = np.asarray(r.albedo)
            out[binning] = (time.perf_counter() - t, np.abs(a).max(axis=2),
                            r.info["time_binning"]["factor"])
        # each MIP scaled to its maximum (summed bins scale the volume)
        a0, a1 = (out[k][1] / np.abs(out[k][1]).max() for k in (1, "grid"))
        d = float(np.abs(a0 - a1).max())
        print(f"{method:<13}{out[1][0]:>20.2f}{out['grid'][0]:>16.2f}{out['grid'][2]:>8}"
              f"{d:>14.3f}")


def simulated(methods, jitter, factors):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_gram import scene

    from nlosjax.simulate import SpadNoise, simulate_measurement

    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (32, 32)))
    grid = nj.VolumeGrid([-0.15, -0.15, 0.2], [0.15, 0.15, 0.5], (32, 32, 32))
    w = 0.002
    far = 2 * np.sqrt(2 * 0.4**2 + 0.5**2)
    t = nj.TimeAxis(0.0, w, int(np.ceil(far / w)))
    print(f"\nsimulated: 32² confocal, {t.n_bins} bins of 2 mm, 32³ grid, jitter σ = "
          f"{jitter * 1e3:.1f} mm of path, 10⁶ photons")
    print(f"{'scene':<7}{'factor':>7}  {'method':<13}{'s':>7}{'RMSE mm':>9}{'IoU':>7}")
    for name in ("s", "bunny"):
        sc = scene(name)
        if sc is None:
            continue
        meas = simulate_measurement(scan, t, sc, 50_000, seed=0,
                                    noise=SpadNoise(photons=1e6, dark=0.01, ambient=0.01,
                                                    jitter_sigma=jitter))
        gt, mask = sc.depth_map(grid)
        for f in factors:
            for method in methods:
                t1 = time.perf_counter()
                r = nj.reconstruct(meas, grid, method, time_binning=f)
                dt = time.perf_counter() - t1
                s = metrics.score(np.asarray(r.albedo, np.float64), grid, gt, mask)
                print(f"{name:<7}{f:>7}  {method:<13}{dt:>7.2f}{s['depth_rmse'] * 1e3:>9.2f}"
                      f"{s['iou']:>7.3f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-su", action="store_true")
    ap.add_argument("--jitter", type=float, default=0.004, help="σ in m of path")
    ap.add_argument("--factors", default="1,2,4,9")
    ap.add_argument("--methods", default="gram-wiener,lct,fk")
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {cpu_count()} cores")
    methods = args.methods.split(",")
    if not args.skip_su:
        su(methods)
    simulated(methods, args.jitter, [int(f) for f in args.factors.split(",")])


if __name__ == "__main__":
    main()
