"""First calls in fresh processes (compilation and kernel calibration included, empty kernel
cache): ``nj.plan`` + its first apply (the default, gram-wiener) against LCT's own first call,
on the confocal 64×64 scan given as bare points into 64³ (``bench_plan.bare_points``).

Run:  python benchmarks/bench_first_call.py
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from nlosjax._platform import cpu_count, cpu_model

HERE = Path(__file__).resolve().parent

CHILD = """
import json, sys, time
sys.path.insert(0, {here!r})
import jax
from bench_plan import bare_points
import nlosjax as nj
m, grid = bare_points()
jax.block_until_ready(m.data)
t = time.perf_counter()
if {what!r} == "lct":
    jax.block_until_ready(nj.reconstruct(m, grid, "lct").albedo)
else:
    p = nj.plan(m, grid)
    jax.block_until_ready(p(m))
print(json.dumps({{"seconds": time.perf_counter() - t}}))
"""


def first_call(what: str) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NLOSJAX_CACHE": tmp}
        out = subprocess.run([sys.executable, "-c", CHILD.format(here=str(HERE), what=what)],
                             check=True, env=env, capture_output=True, text=True).stdout
        return json.loads(out.strip().splitlines()[-1])["seconds"]


def main():
    print(f"machine: {cpu_model()}, {cpu_count()} cores")
    lct = first_call("lct")
    plan = first_call("plan")
    print(f"LCT first call                      {lct:7.2f} s")
    print(f"plan + first apply (gram-wiener)    {plan:7.2f} s")
    print(f"ratio                               {plan / lct:7.2f}")


if __name__ == "__main__":
    main()
