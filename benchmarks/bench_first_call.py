"""First calls in fresh processes (compilation and kernel calibration included, empty kernel
cache): ``nj.plan`` + its first apply (the default, gram-wiener) against LCT's own first call,
with each process's peak resident memory.

Captures: ``bare64`` (default), the confocal 64×64 scan given as bare points into 64³
(``bench_plan.bare_points``); ``data_s_u``, the Stanford capture (``$NLOSJAX_DATA``) on the
grid the plan derives from it (128³: its kernel's nine PSF windows of 255×255×129 voxels are
the largest fast backprojections a default run makes).

Run:  python benchmarks/bench_first_call.py [--capture bare64|data_s_u]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from nlosjax._platform import cpu_count, cpu_model

HERE = Path(__file__).resolve().parent

CHILD = """
import json, resource, sys, time
sys.path.insert(0, {here!r})
import jax
import nlosjax as nj
if {capture!r} == "bare64":
    from bench_plan import bare_points
    m, grid = bare_points()
else:
    from pathlib import Path
    m, grid = nj.load(Path({data!r}) / "stanford_lct" / "data_s_u.mat"), None
jax.block_until_ready(m.data)
t = time.perf_counter()
info = {{}}
if {what!r} == "lct":
    jax.block_until_ready(nj.reconstruct(m, grid, "lct").albedo)
else:
    p = nj.plan(m, grid)
    jax.block_until_ready(p(m))
    info = {{"kernel_s": p.info.get("time_kernel_s"), "grid": list(p.grid.shape)}}
print(json.dumps({{"seconds": time.perf_counter() - t, **info,
                  "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}}))
"""

DATA = os.environ.get("NLOSJAX_DATA", str(HERE.parents[1] / "shared" / "data"))


def first_call(what: str, capture: str = "bare64") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NLOSJAX_CACHE": tmp}
        code = CHILD.format(here=str(HERE), what=what, capture=capture, data=DATA)
        out = subprocess.run([sys.executable, "-c", code], check=True, env=env,
                             capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", choices=("bare64", "data_s_u"), default="bare64")
    capture = ap.parse_args().capture
    print(f"machine: {cpu_model()}, {cpu_count()} cores; capture {capture}")
    lct = first_call("lct", capture)
    plan = first_call("plan", capture)
    print(f"LCT first call                      {lct['seconds']:7.2f} s  "
          f"peak {lct['peak_gb']:.1f} GB")
    print(f"plan + first apply (gram-wiener)    {plan['seconds']:7.2f} s  "
          f"peak {plan['peak_gb']:.1f} GB  (grid {plan['grid']}, kernel "
          f"{plan['kernel_s']:.1f} s)")
    print(f"ratio                               {plan['seconds'] / lct['seconds']:7.2f}")


if __name__ == "__main__":
    main()
