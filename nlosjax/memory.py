"""Memory of a reconstruction: sizes, the device's limit, the estimate and its refusal.

The units (:func:`parse_bytes`, :func:`format_bytes`), the limit one device may use
(:func:`device_memory_limit`: ``NLOSJAX_DEVICE_MEMORY`` when set, e.g. ``"8GB"``, else the
device's ``bytes_limit``, else (CPU) physical memory divided among the host's devices), and the
estimate's form (:class:`MemoryBudget`) with the error that refuses a request
(:class:`MemoryPlanError`). The estimate itself models each method's stages and sizes the
backends that run them, so it sits above the core with the plan:
:func:`nlosjax.budget.memory_budget`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

import numpy as np

__all__ = ["MemoryBudget", "MemoryPlanError", "device_memory_limit", "parse_bytes",
           "format_bytes"]

_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}

def parse_bytes(text, name: str = "memory size") -> int:
    """``"8GB"``, ``"512 MiB"``, ``1e9`` → bytes (decimal ``kB``/``MB``/``GB``/``TB``, binary
    ``KiB``/``MiB``/``GiB``/``TiB``; no unit: bytes).

    Raises
    ------
    ValueError
        Naming ``name``, when the text is not a positive size.
    """
    if isinstance(text, bool):
        raise ValueError(f"{name}: expected a size such as 8e9, '8GB' or '512MiB', got {text!r}")
    if isinstance(text, int | float | np.integer | np.floating):
        value = float(text)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
        if not m or m.group(2).lower() not in _UNITS:
            raise ValueError(f"{name}: expected a size such as 8e9, '8GB' or '512MiB', got "
                             f"{text!r}")
        value = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: expected a positive size in bytes, got {text!r}")
    return int(value)


def format_bytes(n) -> str:
    """``1536`` → ``"1.50 KiB"`` (binary units)."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    return f"{n:.2f} TiB"  # pragma: no cover


def device_memory_limit(device=None) -> int:
    """Bytes one device may use: ``NLOSJAX_DEVICE_MEMORY``, else the device's ``bytes_limit``,
    else (CPU) physical memory / number of local devices of that platform."""
    env = os.environ.get("NLOSJAX_DEVICE_MEMORY")
    if env:
        return parse_bytes(env, "NLOSJAX_DEVICE_MEMORY")
    import jax

    device = jax.local_devices()[0] if device is None else device
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats raise various errors
        stats = None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    host = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    same = [d for d in jax.local_devices() if d.platform == device.platform]
    return int(host // max(1, len(same)))


class MemoryPlanError(ValueError):
    """A run would not fit in device memory; refused before it started.

    Attributes
    ----------
    plan : MemoryBudget or nlosjax.distributed.MemoryPlan
        The estimate (or the compiled plan) that did not fit; the message is its report.
    """

    def __init__(self, plan):
        self.plan = plan
        super().__init__(plan.report())

    def __reduce__(self):  # picklable (the cluster runner ships errors between processes)
        return (type(self), (self.plan,))


@dataclasses.dataclass(frozen=True)
class _Array:
    what: str
    nbytes: int
    kind: str  # "data" (splits over pairs), "volume", "fft" (padded grids), "fixed"


@dataclasses.dataclass(frozen=True)
class MemoryBudget:
    """Estimated peak memory of one reconstruction on one device.

    Attributes
    ----------
    what : str
        The request: method, scan, bins, grid, dtype.
    stage : str
        The stage at the peak (``"backprojection"``, ``"deconvolution"`` ...).
    arrays : tuple of (str, int)
        The arrays of that stage and their bytes, biggest first.
    peak_bytes : int
        Their sum.
    limit_bytes : int
        What one device may use (:func:`device_memory_limit` or the ``memory_limit`` given).
    remedies : tuple of str
        Changes that fit (each with its own estimate), when this request does not.
    stages : tuple of (str, int)
        Every stage and its estimate.
    """

    what: str
    stage: str
    arrays: tuple
    peak_bytes: int
    limit_bytes: int
    remedies: tuple = ()
    stages: tuple = ()

    @property
    def fits(self) -> bool:
        return self.peak_bytes <= self.limit_bytes

    def report(self) -> str:
        """One paragraph: need, biggest arrays, limit, verdict and remedies."""
        top = ", ".join(f"{w} {format_bytes(b)}" for w, b in self.arrays[:4])
        head = (f"memory: {self.what}; needs about {format_bytes(self.peak_bytes)} at its peak "
                f"(stage {self.stage}: {top}); limit {format_bytes(self.limit_bytes)} per "
                "device")
        if self.fits:
            return head + ": fits"
        fixes = "; ".join(self.remedies) if self.remedies else (
            "none of a smaller grid, pair chunking, fewer time bins or sharding over up to "
            "4096 devices fits this estimate")
        return (head + ": refused before running. Remedies: " + fixes + ". (The limit: "
                "memory_limit= / --memory-limit, or NLOSJAX_DEVICE_MEMORY; check_memory=False "
                "/ --no-memory-check runs it anyway.)")

    def check(self) -> MemoryBudget:
        """Return ``self`` if it fits, else raise :class:`MemoryPlanError`."""
        if not self.fits:
            raise MemoryPlanError(self)
        return self

    def as_info(self) -> dict:
        """The summary :func:`nlosjax.reconstruct` puts in ``info["memory"]``."""
        return {"estimate_bytes": int(self.peak_bytes), "limit_bytes": int(self.limit_bytes),
                "stage": self.stage, "stages": {s: int(b) for s, b in self.stages}}
