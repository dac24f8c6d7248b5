"""Test-wide settings: float32 (JAX's default, as users run it) unless a test is marked
``@pytest.mark.float64``; strict promotion checks; paths to ../shared/data; XLA flags that
halve the suite's compile time."""

from __future__ import annotations

import os
from pathlib import Path

# Compile-time flags for the suite, set before JAX starts its backend. The suite compiles
# ~3,000 small XLA programs (eager ops on new shapes included) and on CPU their compilation,
# not their run, is most of its time: without the fusion emitters and at LLVM -O0 an eager
# op compiles in ~0.03 s instead of ~0.06 s, and the default suite took 5 min 24 s instead of
# 9 min 20 s on 2 cores. The arithmetic is IEEE either way (XLA's CPU fast-math stays off);
# large kernels run slower at -O0, which the tests' small problems barely feel.
# NLOSJAX_TEST_XLA_DEFAULTS=1 runs the suite with XLA's own flags.
FAST_COMPILE_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
if not os.environ.get("NLOSJAX_TEST_XLA_DEFAULTS") and \
        FAST_COMPILE_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAGS}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", False)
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


@pytest.fixture(autouse=True)
def _precision(request):
    """float64 for the tests marked ``float64`` only, for that test alone; float32 otherwise.

    The flag is set globally (``jax.config.update``), not with the thread-local
    ``jax.enable_x64`` context, so that threads a test starts see it too, and
    ``JAX_ENABLE_X64`` is set for the subprocesses it starts. JAX keys its jit and
    compilation caches on the flag, so nothing compiled under one mode is reused under the
    other. Fixtures run before this one (wider scopes, or requested earlier) build their arrays
    in float32: a float64 test builds its float64 inputs itself. After every test the session
    is float32 again, also when the test itself switched x64 on (a CLI's ``--float64``).
    """
    want = request.node.get_closest_marker("float64") is not None
    old_env = os.environ.get("JAX_ENABLE_X64")
    if want:
        jax.config.update("jax_enable_x64", True)
        os.environ["JAX_ENABLE_X64"] = "1"
    try:
        yield
    finally:
        if jax.config.jax_enable_x64:
            jax.config.update("jax_enable_x64", False)
        if want:
            if old_env is None:
                os.environ.pop("JAX_ENABLE_X64", None)
            else:
                os.environ["JAX_ENABLE_X64"] = old_env
