"""``nlosjax demo`` with its defaults, timed in a fresh process on this machine (the issue's
target: 30 s on 2 cores), and ``--methods all`` beside it.

Run:  python benchmarks/bench_demo.py
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

from nlosjax._platform import cpu_count, cpu_model


def timed_demo(*extra: str) -> float:
    """Wall seconds of ``nlosjax demo`` in a fresh process, with an empty kernel cache."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NLOSJAX_CACHE": os.path.join(tmp, "cache")}
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "nlosjax", "demo", "--out",
                        os.path.join(tmp, "out"), *extra], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t


def main():
    print(f"machine: {cpu_model()}, {cpu_count()} cores")
    print(f"nlosjax demo                 {timed_demo():7.1f} s")
    print(f"nlosjax demo --methods all   {timed_demo('--methods', 'all'):7.1f} s")


if __name__ == "__main__":
    main()
