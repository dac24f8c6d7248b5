"""The vendor-library adapter, through ctypes, against a stand-in C library.

The stand-in implements the subset of PicoQuant's MHLib / HHLib calls the adapter makes, with
their published signatures (``MH_ReadFiFo(int, unsigned*, int*)``,
``HH_ReadFiFo(int, unsigned*, int, int*)``, ...), and serves records the test loads into it.
It is compiled here, so the test needs a C compiler (skipped without one).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest
from device_helpers import marker_hist, small_rates

import nlosjax.device as dev

FAKE_LIB = r"""
#include <string.h>
#define CAT(a, b) a##b
#define XCAT(a, b) CAT(a, b)
#define F(n) XCAT(PFX, n)

static const unsigned *recs = 0;
static int n_recs = 0, pos = 0, per_read = 1000, overrun_at = -1, started = 0, running = 0;
static int state[8];
static int fail_start = 0;

int FAKE_Load(const unsigned *r, int n, int chunk, int overrun_after) {
    recs = r; n_recs = n; pos = 0; per_read = chunk; overrun_at = overrun_after; started = 0;
    return 0;
}
int FAKE_GetState(int *out) { memcpy(out, state, sizeof state); return 0; }
int FAKE_FailStart(int v) { fail_start = v; return 0; }

int F(GetErrorString)(char *s, int code) {
    strcpy(s, code == -17 ? "FAKE_ERROR_START" : "FAKE_ERROR"); return 0;
}
int F(OpenDevice)(int devidx, char *serial) {
    if (devidx != 0) return -1;
    strcpy(serial, "1234567"); state[0] = 1; return 0;
}
int F(CloseDevice)(int devidx) { state[0] = 0; return 0; }
#if WITH_REFSOURCE
int F(Initialize)(int devidx, int mode, int refsource) { state[1] = mode; return 0; }
#else
int F(Initialize)(int devidx, int mode) { state[1] = mode; return 0; }
#endif
int F(SetSyncDiv)(int d, int v) { state[2] = v; return 0; }
int F(SetBinning)(int d, int v) { state[3] = v; return 0; }
int F(SetOffset)(int d, int v) { state[4] = v; return 0; }
int F(GetResolution)(int d, double *r) { *r = 5.0 * (1 << state[3]); return 0; }
#if WITH_SYNCPERIOD
int F(GetSyncPeriod)(int d, double *p) { *p = 50e-9; return 0; }
#else
int F(GetSyncRate)(int d, int *r) { *r = 20000000; return 0; }
#endif
int F(StartMeas)(int d, int tacq) {
    if (fail_start) return -17;
    started = 1; running = 1; state[5] = tacq; return 0;
}
int F(StopMeas)(int d) { running = 0; state[6] += 1; return 0; }
int F(CTCStatus)(int d, int *s) { *s = !running; return 0; }
int F(GetFlags)(int d, int *flags) {
    *flags = (overrun_at >= 0 && pos >= overrun_at) ? FIFOFULL : 0; return 0;
}
#if WITH_COUNT
int F(ReadFiFo)(int d, unsigned *buf, int count, int *nactual) {
#else
int F(ReadFiFo)(int d, unsigned *buf, int *nactual) {
    int count = 1 << 30;
#endif
    int limit = n_recs, n;
    if (overrun_at >= 0 && limit > overrun_at) limit = overrun_at;  /* the rest is lost */
    n = started ? limit - pos : 0;
    if (n > per_read) n = per_read;
    if (n > count) n = count;
    memcpy(buf, recs + pos, 4 * (size_t) n);
    pos += n; *nactual = n; return 0;
}
"""

VARIANTS = {
    "MultiHarp": ["-DPFX=MH_", "-DWITH_COUNT=0", "-DWITH_REFSOURCE=1", "-DWITH_SYNCPERIOD=1",
                  "-DFIFOFULL=2"],
    "HydraHarp": ["-DPFX=HH_", "-DWITH_COUNT=1", "-DWITH_REFSOURCE=1", "-DWITH_SYNCPERIOD=0",
                  "-DFIFOFULL=2"],
    "PicoHarp300": ["-DPFX=PH_", "-DWITH_COUNT=1", "-DWITH_REFSOURCE=0", "-DWITH_SYNCPERIOD=0",
                    "-DFIFOFULL=3"],
}


@pytest.fixture(scope="module")
def fake_libs(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler to build the stand-in vendor library")
    d = tmp_path_factory.mktemp("vendorlib")
    src = d / "fake.c"
    src.write_text(FAKE_LIB)
    libs = {}
    for name, flags in VARIANTS.items():
        out = d / f"libfake_{name}.so"
        subprocess.run([cc, "-shared", "-fPIC", "-O1", *flags, "-o", str(out), str(src)],
                       check=True, capture_output=True, timeout=120)
        libs[name] = out
    return libs


def _stream(scan, fmt):
    ev, point = scan.events(dev.record_format(fmt).channel_range[0])
    words, pos = dev.encode_records(ev, fmt, return_positions=True)
    return np.ascontiguousarray(words, np.uint32), pos[point >= 0], point[point >= 0], \
        ev.dtime[point >= 0]


def _truth(scan, pos, point, dtime, n_records):
    out = np.zeros_like(scan.truth)
    sel = pos < n_records
    np.add.at(out, (point[sel], dtime[sel]), 1)
    return out


@pytest.fixture(scope="module")
def scan():
    return dev.SimulatedScan(small_rates(24, 300, 6000), dwell=4000, seed=8)


@pytest.mark.parametrize("profile", list(VARIANTS))
def test_vendor_acquisition_equals_truth(fake_libs, scan, profile):
    lib = dev.PicoQuantLibrary(fake_libs[profile], profile=profile, binning=0, sync_divider=2,
                               offset=7, sync_period=None if profile != "PicoHarp300" else 1e-7)
    fmt = lib.record_format
    words, *_ = _stream(scan, fmt)
    ctypes_lib = lib.lib
    ctypes_lib.FAKE_Load(words.ctypes.data_as(ctypes.POINTER(ctypes.c_uint)), words.size, 997,
                         -1)
    tagger = dev.VendorTagger(lib, n_buffers=3)
    state = (ctypes.c_int * 8)()
    ctypes_lib.FAKE_GetState(state)
    assert list(state)[:5] == [1, 3, 2, 0, 7]  # opened, T3, sync divider, binning, offset
    assert lib.serial == "1234567" and lib.resolution == 5e-12
    assert lib.global_resolution == pytest.approx({"MultiHarp": 50e-9, "HydraHarp": 1e-7,
                                                   "PicoHarp300": 1e-7}[profile])
    res = dev.acquire(tagger, marker_hist(scan))
    assert res.complete and res.record_format is fmt
    np.testing.assert_array_equal(res.counts, scan.truth)
    ctypes_lib.FAKE_GetState(state)
    assert state[6] == 1  # StopMeas called once
    tagger.close()
    ctypes_lib.FAKE_GetState(state)
    assert state[0] == 0


def test_vendor_fifo_overrun_keeps_everything_before(fake_libs, scan):
    lib = dev.PicoQuantLibrary(fake_libs["MultiHarp"], profile="MultiHarp")
    words, pos, point, dtime = _stream(scan, lib.record_format)
    lib.lib.FAKE_Load(words.ctypes.data_as(ctypes.POINTER(ctypes.c_uint)), words.size, 500,
                      2500)
    tagger = dev.VendorTagger(lib)
    with pytest.raises(dev.AcquisitionError, match="FIFO overran") as info:
        dev.acquire(tagger, marker_hist(scan))
    res = info.value.result
    assert res.n_bytes == 4 * 2500
    np.testing.assert_array_equal(res.counts, _truth(scan, pos, point, dtime, 2500))
    tagger.close()


def test_vendor_error_codes_are_reported(fake_libs, scan):
    lib = dev.PicoQuantLibrary(fake_libs["MultiHarp"], profile="MultiHarp")
    tagger = dev.VendorTagger(lib)
    lib.lib.FAKE_FailStart(1)
    try:
        with pytest.raises(dev.DeviceError, match=r"MH_StartMeas failed with error -17 "
                                                  r"\(FAKE_ERROR_START\)"):
            dev.acquire(tagger, marker_hist(scan))
    finally:
        lib.lib.FAKE_FailStart(0)
        tagger.close()


def test_missing_library_and_bad_device_index(fake_libs, tmp_path):
    with pytest.raises(dev.DeviceError, match="cannot load the vendor library"):
        dev.PicoQuantLibrary(tmp_path / "nope.so")
    lib = dev.PicoQuantLibrary(fake_libs["MultiHarp"], device_index=3)
    with pytest.raises(dev.DeviceError, match=r"MH_OpenDevice failed with error -1 \(FAKE_ERROR"):
        lib.open()
    with pytest.raises(ValueError, match="'T2' or 'T3'"):
        dev.PicoQuantLibrary(fake_libs["MultiHarp"], mode="T4")


def test_custom_profile(fake_libs, scan):
    # another library described by the values of its headers (here: the HydraHarp stand-in)
    prof = dev.LibraryProfile("HH_", True, 4096, 0x0002, True, {3: "HydraHarp2T3"})
    lib = dev.PicoQuantLibrary(fake_libs["HydraHarp"], profile=prof)
    words, *_ = _stream(scan, "HydraHarp2T3")
    lib.lib.FAKE_Load(words.ctypes.data_as(ctypes.POINTER(ctypes.c_uint)), words.size, 10**6,
                      -1)
    tagger = dev.VendorTagger(lib)
    res = dev.acquire(tagger, marker_hist(scan))
    assert lib.max_records == 4096 and res.stream_stats["transfers"] >= words.size // 4096
    np.testing.assert_array_equal(res.counts, scan.truth)
    tagger.close()


class ArrayLibrary(dev.VendorLibrary):
    """A pure-Python adapter: the interface any vendor binding implements."""

    def __init__(self, words, per_read):
        self.words, self.per_read, self.pos, self.started = words, per_read, 0, False
        self.calls = []

    def open(self):
        self.record_format = dev.FORMATS["GenericT3"]
        self.resolution, self.global_resolution, self.max_records = 8e-12, 1e-7, 256
        self.is_open = True
        self.calls.append("open")

    def start(self):
        self.started = True
        self.calls.append("start")

    def read(self, buffer):
        n = min(self.per_read, self.max_records, self.words.size - self.pos) if self.started else 0
        buffer[:n] = self.words[self.pos:self.pos + n]
        self.pos += n
        return n

    def fifo_overrun(self):
        return False

    def stop(self):
        self.calls.append("stop")

    def close(self):
        self.is_open = False
        self.calls.append("close")


def test_python_adapter_feeds_the_same_pipeline(scan):
    words, *_ = _stream(scan, "GenericT3")
    lib = ArrayLibrary(words, per_read=100)
    with dev.VendorTagger(lib) as tagger:
        res = dev.acquire(tagger, marker_hist(scan))
    assert lib.calls == ["open", "start", "stop", "close"]
    assert res.complete and res.n_records == words.size
    np.testing.assert_array_equal(res.counts, scan.truth)
