"""Checks against a real open-protocol unit (deselected by default: ``-m hardware``).

Set ``NLOSJAX_TAGGER=VID:PID`` (e.g. ``0x1209:0x0001``); the unit must stream T3 records
with a pixel clock on marker 1 while the test runs.
"""

from __future__ import annotations

import os

import pytest

import nlosjax.device as dev

pytestmark = pytest.mark.hardware


@pytest.fixture
def unit():
    spec = os.environ.get("NLOSJAX_TAGGER")
    if not spec:
        pytest.skip("set NLOSJAX_TAGGER=VID:PID to run against a real unit")
    vid, pid = (int(x, 0) for x in spec.split(":"))
    if dev.find_libusb_backend() is None:
        pytest.skip("no libusb (install libusb-1.0 or libusb-package)")
    t = dev.OpenTagger.open(vid, pid)
    yield t
    t.close()


def test_real_unit_streams_decodable_records(unit):
    assert unit.info.protocol_version == dev.PROTOCOL_VERSION
    hist = dev.Histogrammer(1, 4096, clock=dev.DwellClock(dwell=10**12))
    res = dev.acquire(unit, hist, max_seconds=2.0)
    assert res.n_bytes > 0 and res.n_bytes == 4 * res.n_records
    assert res.stream_stats["bytes_received"] == res.n_bytes
