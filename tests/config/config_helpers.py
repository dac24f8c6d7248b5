"""Shared pieces of the batch-run tests (local and cluster): the cheapest config and file
helpers. A module of its own, not conftest: importing from conftest depends on the order."""

from __future__ import annotations

import textwrap
from pathlib import Path

TINY = """\
name: tiny
data:
  simulate:
    scan_points: 6
    n_samples: 2000
    noise: {photons: 1.0e5, dark: 0.01, ambient: 0.01, jitter_sigma: 0.006}
grid:
  shape: [8, 8, 8]
metrics: {gt_points: 500}
"""


def write(folder: Path, text: str, name: str = "tiny.yaml") -> Path:
    """``text`` (dedented) written to ``folder/name``; the folder is made if needed."""
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text(textwrap.dedent(text))
    return p


def temp_files(root: Path):
    """Atomic-write temporaries left under ``root`` (there must be none)."""
    return [p for p in root.rglob("*") if p.name.startswith(".") and ".tmp" in p.name]
