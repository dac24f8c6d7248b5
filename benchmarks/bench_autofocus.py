"""Autofocus (issue 15): fit the time offset of a capture by the focus of its reconstruction.

For each capture: :func:`nlosjax.tuning.autofocus` on the file as it is, then on copies whose
declared time origin is off by ``SHIFTS`` (m of path); the fit should return to the value it
finds on the unshifted file (within 1 cm or one bin). Prints the fitted offsets, the
evaluations of the plan, the time, and the focus curve of the unshifted file; a capture whose
focus has no interior maximum in the window is reported as such (``AutofocusError``).

Captures: a simulated confocal scene of point targets (known t0), the paper's bunny
(simulated, known t0), and the real SU (``data_s_u.mat``) and toy captures. SU twice: as
``nj.load`` reads it (``su``: 2048 bins of 4 ps, its direct wall return in bin 0, which fixes
the offset with no reconstruction) and as the LCT reference code prepares it (``su-lct``:
binned 4×, the first 600 native bins, the wall return among them, zeroed: the focus alone).

Run:  python benchmarks/bench_autofocus.py [--quick] [--captures sim,bunny,su,su-lct,toy]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import nlosjax as nj
from nlosjax import tuning
from nlosjax._platform import describe

DATA = Path(os.environ.get("NLOSJAX_DATA", Path(__file__).resolve().parents[2] / "shared" /
                           "data"))
SHIFTS = (-0.05, -0.02, 0.02, 0.05)


def simulated(n=16):
    from nlosjax.simulate import SpadNoise, simulate_measurement
    from nlosjax.simulate.scenes import point_targets

    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 0.5, (n, n)), grid_shape=(n, n))
    time_axis = nj.TimeAxis(0.0, 0.01, 128)
    scene = point_targets([(-0.08, 0.05, 0.3), (0.07, -0.04, 0.36), (0.0, 0.08, 0.42)])
    m = simulate_measurement(scan, time_axis, scene, 20000, noise=SpadNoise(photons=1e5), seed=0)
    return m, nj.VolumeGrid([-0.25, -0.25, 0.2], [0.25, 0.25, 0.5], (n, n, 60))


def load(name, quick):
    from nlosjax.io.conv_nlos import paper_grid, read_conv_nlos
    from nlosjax.io.stanford import LCT_REFERENCE, read_stanford_lct
    from nlosjax.io.utils import downsample_grid

    if name == "sim":
        return simulated()
    if name in ("su", "su-lct"):
        path = DATA / "stanford_lct" / "data_s_u.mat"
        if not path.exists():
            return None
        m = nj.load(path) if name == "su" else read_stanford_lct(path, **LCT_REFERENCE)
        m = downsample_grid(m, 2) if quick else m
        n = m.scan.grid_shape[0]
        return m, nj.VolumeGrid([-0.35, -0.35, 0.4], [0.35, 0.35, 1.2], (n, n, 128))
    path = DATA / "conv_nlos" / f"{name}_transient.mat"
    if not path.exists():
        return None
    m = read_conv_nlos(path)
    if quick and name == "bunny":
        m = downsample_grid(m, 2)
    pg = paper_grid(path)
    # depth voxels no coarser than the bins resolve (a coarser grid ripples the focus)
    nz = int(min(128, np.ceil((pg.hi[2] - pg.lo[2]) / (float(m.time.bin_width) / 2))))
    n = m.scan.grid_shape[0]
    return m, nj.VolumeGrid(pg.lo, pg.hi, (n, n, nz))


def _print_curve(c):
    """The coarse search's focus curve, if one was measured (the wall return needs none)."""
    if c is not None:
        print("  focus curve (shift m, log focus − max):",
              [(round(s, 3), round(float(v), 2)) for s, v in
               zip(c["shift_m"], np.log(c["focus"]) - np.log(max(c["focus"])), strict=True)])


def run(name, m, grid):
    m = m.with_data(jnp.asarray(m.data, jnp.float32))
    w = float(m.time.bin_width)
    tol = max(0.01, w)
    t = time.perf_counter()
    try:
        ref = tuning.autofocus(m, grid)
    except tuning.AutofocusError as e:
        print(f"  unshifted: {e}")
        _print_curve(e.curve)
        return
    rec = json.loads(ref.metadata["autofocus"])
    t_ref = float(ref.time.t0)
    print(f"  unshifted: t0 {float(m.time.t0):+.4f} → {t_ref:+.4f} m ({rec['evaluations']} "
          f"evaluations, {time.perf_counter() - t:.1f} s, anchor {rec['anchor']}, method "
          f"{rec['method']}, converged {rec['converged']})")
    _print_curve(rec["curve"])
    ok = 0
    for s in SHIFTS:
        mm = m.with_data(m.data, nj.TimeAxis(float(m.time.t0) + s, w, m.time.n_bins))
        t = time.perf_counter()
        try:
            out = tuning.autofocus(mm, grid)
        except tuning.AutofocusError as e:
            print(f"  declared {s:+.2f}: {e}")
            continue
        r = json.loads(out.metadata["autofocus"])
        err = float(out.time.t0) - t_ref
        ok += abs(err) <= tol
        print(f"  declared {s:+.2f}: t0 → {float(out.time.t0):+.4f} m, off the unshifted fit by "
              f"{err * 100:+.2f} cm ({r['evaluations']} evaluations, "
              f"{time.perf_counter() - t:.1f} s)")
    print(f"  returned within {tol * 100:.2g} cm: {ok} of {len(SHIFTS)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--captures", default="sim,bunny,su,su-lct,toy")
    args = ap.parse_args()
    print(describe())
    for name in args.captures.split(","):
        loaded = load(name, args.quick)
        print(f"\n{name}:")
        if loaded is None:
            print(f"  data file not found under {DATA}: skipped")
            continue
        run(name, *loaded)


if __name__ == "__main__":
    main()
