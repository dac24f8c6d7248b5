"""Test-wide settings: float64 on, strict promotion checks, paths to ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

DATA_DIR = Path(os.environ.get("NLOSJAX_DATA",
                               Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def data_file(rel: str) -> Path:
    """Path of a file in ../shared/data; skips the test when it is absent."""
    p = DATA_DIR / rel
    if not p.exists():
        pytest.skip(f"data file {p} not present")
    return p


@pytest.fixture
def shared_data():
    return data_file


@pytest.fixture(autouse=True, scope="session")
def _kernel_cache(tmp_path_factory):
    """Keep kernel caches written by the tests out of the user's home."""
    os.environ["NLOSJAX_CACHE"] = str(tmp_path_factory.mktemp("nlosjax-cache"))
    yield
