"""Helpers for the multi-device tests: run helper scripts in fresh interpreters.

The test process has already imported JAX with one CPU device (tests/conftest.py), so every
multi-device check runs in a subprocess with ``XLA_FLAGS`` set before JAX is imported. The
scripts are started together (compilation is mostly single-threaded, so two run side by side
on two cores) and their JSON results collected when first needed.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Script:
    """A helper script running in the background; :meth:`result` waits for its JSON line."""

    def __init__(self, name: str, *args, devices: int = 8, timeout: float = 300):
        env = dict(os.environ)
        # the devices, after the suite's own flags (tests/conftest.py: faster compilation)
        env["XLA_FLAGS"] = (f"{env.get('XLA_FLAGS', '')} "
                            f"--xla_force_host_platform_device_count={devices}").strip()
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        env["JAX_PLATFORMS"] = "cpu"
        # JAX's default float32, as users run it (check_baselines.py's "grid" part turns
        # float64 on itself: it compares float64 results by name)
        env["JAX_ENABLE_X64"] = "0"
        self.name, self.timeout = name, timeout
        self.proc = subprocess.Popen([sys.executable, str(HERE / name), *map(str, args)],
                                     env=env, cwd=str(ROOT), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self._out = None

    def close(self):
        """Stop the script if it still runs and reap it; an unread pipe left open is a
        ResourceWarning (an error under the suite's warning filter) when the session ends."""
        if self.proc.poll() is None:
            self.proc.kill()
        if self.proc.stdout is not None and not self.proc.stdout.closed:
            self.proc.communicate()

    def result(self):
        if self._out is None:
            try:
                out, err = self.proc.communicate(timeout=self.timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, err = self.proc.communicate()
                raise AssertionError(f"{self.name} timed out:\n{err[-4000:]}") from None
            if self.proc.returncode != 0:
                raise AssertionError(f"{self.name} failed ({self.proc.returncode}):\n"
                                     f"{out[-2000:]}\n{err[-6000:]}")
            self._out = out
        lines = [ln for ln in self._out.strip().splitlines() if ln.startswith("{")]
        return json.loads(lines[-1])
