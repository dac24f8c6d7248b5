"""What machine this is: CPU model, cores, library versions (for benchmarks and provenance).

Standard library only; JAX is imported only when the device is asked for, so JAX-free edges
(``nlosjax.device``) can use it too.
"""

from __future__ import annotations

import os
import platform

__all__ = ["cpu_model", "cpu_count", "describe"]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_count() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def describe(jax_device: bool = True) -> str:
    """One line: CPU, cores, Python, numpy (and JAX with its first device)."""
    import numpy as np

    parts = [cpu_model(), f"{cpu_count()} cores", f"python {platform.python_version()}",
             f"numpy {np.__version__}"]
    if jax_device:
        import jax

        dev = jax.devices()[0]
        parts.append(f"jax {jax.__version__} on {dev.platform}:{dev.device_kind}")
    return " | ".join(parts)
