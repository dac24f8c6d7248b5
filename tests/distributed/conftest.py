"""Start the multi-device helper scripts of tests/distributed together, once per session."""

from __future__ import annotations

import pytest
from _dist_common import Script, free_port


class _Scripts(dict):
    """The operators and multi-host scripts start at once; the Gram script only when a test
    asks for it (its test runs with -m slow)."""

    def __missing__(self, key):
        if key != "gram":
            raise KeyError(key)
        self[key] = Script("check_gram.py", devices=8)
        return self[key]


@pytest.fixture(scope="session")
def scripts():
    started = _Scripts(ops=Script("check_operators.py", devices=8))
    port = free_port()
    for pid in (0, 1):
        started[f"host{pid}"] = Script("mh_worker.py", port, pid, devices=2, timeout=240)
    yield started
    for s in started.values():
        s.close()
