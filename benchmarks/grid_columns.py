"""The derived grid's lateral voxels on real captures: the scan's footprint at the depth voxel's
size (``default_grid``'s default) against one voxel column per scan column (``columns=
"lattice"``, LCT's native lateral grid), for bp, gram-wiener and f-k, with their times, in one
run on this machine. Writes the x-y MIPs to ``<out>/grid_columns_<capture>.png``.

Run:  python benchmarks/grid_columns.py [--out benchmarks/figures] [captures...]
      (default: the toy and the SU capture of ../shared/data)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import matplotlib
import numpy as np

import nlosjax as nj
from nlosjax._platform import cpu_count, cpu_model
from nlosjax.grids import default_grid
from nlosjax.reconstruction import derived_grid, without_wall_return

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
CAPTURES = {"toy": DATA / "conv_nlos" / "toy_transient.mat",
            "su": DATA / "stanford_lct" / "data_s_u.mat"}
METHODS = ("bp", "gram-wiener", "fk")


def grids(m):
    """``{"footprint": grid, "lattice": grid}`` of the capture (the wall return excluded)."""
    cleaned, wall = without_wall_return(m)
    footprint, _ = derived_grid(cleaned, wall, (128, 128, 128))
    t = cleaned.time
    if wall is not None and wall.found:
        t = t.crop(int(wall.start.min()), t.n_bins)
    return {"footprint": footprint, "lattice": default_grid(cleaned.scan, t, columns="lattice")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "figures"))
    ap.add_argument("captures", nargs="*", default=list(CAPTURES))
    args = ap.parse_args()
    print(f"machine: {cpu_model()}, {cpu_count()} cores")
    for name in args.captures:
        m = nj.load(CAPTURES.get(name, name))
        rows = []
        for gname, g in grids(m).items():
            for method in METHODS:
                t = time.perf_counter()
                r = nj.reconstruct(m, g, method)
                a = np.asarray(jax.block_until_ready(r.albedo))
                dt = time.perf_counter() - t
                rows.append((f"{method}, {gname} {g.shape[0]}x{g.shape[1]}, {dt:.1f} s",
                             np.maximum(a, 0).max(axis=2)))
                print(f"{name}: {rows[-1][0]}", flush=True)
        fig, ax = plt.subplots(2, len(METHODS), figsize=(2.8 * len(METHODS), 5.8))
        for k, (title, mip) in enumerate(rows):
            a = ax[k // len(METHODS), k % len(METHODS)]
            a.imshow(mip.T, origin="lower", cmap="gray")
            a.set_title(title, fontsize=7)
            a.axis("off")
        plt.tight_layout()
        Path(args.out).mkdir(parents=True, exist_ok=True)
        path = Path(args.out) / f"grid_columns_{Path(str(name)).stem}.png"
        plt.savefig(path, dpi=80)
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
