"""Vendor-library adapter: a user-supplied TCSPC library (loaded with ctypes) feeds the decoders.

Commercial units (PicoQuant, Swabian, qutools) have no documented USB protocol and are
reached through their vendor's library. :class:`VendorLibrary` is the interface an adapter
implements (open, start, read records into a buffer, report a FIFO overrun, stop, close);
:class:`VendorTagger` turns one into a record source for :func:`~nlosjax.device.acquire`,
with the same reader thread, buffer pool and fault handling as the USB transport.

:class:`PicoQuantLibrary` adapts PicoQuant's C libraries (MHLib, HHLib, PHLib), whose
records are the PicoQuant formats the decoders read. The calls it makes, and the constants,
follow PicoQuant's published headers and demos (``mhlib.h``/``mhdefin.h`` v3.x,
``hhlib.h``/``hhdefin.h`` v3.x, ``phlib.h``/``phdefin.h`` v3.0); other libraries (PicoHarp 330,
TimeHarp 260, older versions) are reached by passing a :class:`LibraryProfile` with the values
of their headers. No vendor binary ships with nlosjax: pass the path of your own copy.
"""

from __future__ import annotations

import abc
import ctypes
import dataclasses
import sys
import threading
import time

import numpy as np

from ._errors import DeviceError, DeviceOverflowError, StreamEndedError
from ._records import RecordFormat
from ._records import record_format as _record_format
from ._transport import END, ChunkReader, NoData

__all__ = ["VendorLibrary", "VendorTagger", "LibraryProfile", "PROFILES", "PicoQuantLibrary"]


class VendorLibrary(abc.ABC):
    """The interface of a vendor-library adapter.

    Attributes (set by :meth:`open`)
    --------------------------------
    record_format : RecordFormat
        Format of the records :meth:`read` returns.
    resolution : float
        dtime unit (s).
    global_resolution : float
        nsync / time-tag unit (s).
    max_records : int
        Records one :meth:`read` may return (the buffer size).
    is_open : bool
        Set by :meth:`open` and :meth:`close`.
    """

    record_format: RecordFormat
    resolution: float
    global_resolution: float
    max_records: int
    is_open: bool = False

    @abc.abstractmethod
    def open(self):
        """Open and configure the unit."""

    @abc.abstractmethod
    def start(self):
        """Start a time-tagging measurement."""

    @abc.abstractmethod
    def read(self, buffer: np.ndarray) -> int:
        """Read available records into ``buffer`` ((max_records,) uint32); return how many
        (0 when none are waiting)."""

    @abc.abstractmethod
    def fifo_overrun(self) -> bool:
        """Whether the unit's FIFO has overrun (records lost)."""

    @abc.abstractmethod
    def stop(self):
        """Stop the measurement (records already in the FIFO stay readable)."""

    @abc.abstractmethod
    def close(self):
        """Release the unit."""


@dataclasses.dataclass(frozen=True)
class LibraryProfile:
    """What differs between PicoQuant's libraries.

    Attributes
    ----------
    prefix : str
        Function-name prefix (``"MH_"``).
    readfifo_has_count : bool
        ``ReadFiFo(devidx, buffer, count, *nactual)`` (HHLib, PHLib) rather than
        ``ReadFiFo(devidx, buffer, *nactual)`` (MHLib v3).
    ttreadmax : int
        Records one ReadFiFo may return (``TTREADMAX``; the buffer size).
    flag_fifofull : int
        ``FLAG_FIFOFULL`` bit(s) of GetFlags.
    initialize_has_refsource : bool
        ``Initialize(devidx, mode, refsource)`` rather than ``Initialize(devidx, mode)``.
    formats : dict
        Measurement mode (2, 3) -> record format name.
    library_names : tuple of str
        Usual file names of the library (for documentation and error messages).
    """

    prefix: str
    readfifo_has_count: bool
    ttreadmax: int
    flag_fifofull: int
    initialize_has_refsource: bool
    formats: dict
    library_names: tuple = ()


PROFILES = {
    "MultiHarp": LibraryProfile("MH_", False, 1_048_576, 0x0002, True,
                                {2: "GenericT2", 3: "GenericT3"},
                                ("mhlib64.dll", "libmhlib.so")),
    "HydraHarp": LibraryProfile("HH_", True, 131_072, 0x0002, True,
                                {2: "HydraHarp2T2", 3: "HydraHarp2T3"},
                                ("hhlib64.dll", "libhh400.so")),
    "PicoHarp300": LibraryProfile("PH_", True, 131_072, 0x0003, False,
                                  {2: "PicoHarpT2", 3: "PicoHarpT3"},
                                  ("phlib64.dll", "libph300.so")),
}


def _load(library):
    if not isinstance(library, (str, bytes)) and not hasattr(library, "__fspath__"):
        return library  # an already loaded library object
    loader = ctypes.WinDLL if sys.platform == "win32" else ctypes.CDLL
    try:
        return loader(str(library))
    except OSError as exc:
        raise DeviceError(f"cannot load the vendor library {library!s}: {exc}") from exc


class PicoQuantLibrary(VendorLibrary):
    """Adapter of a PicoQuant TCSPC library (MHLib / HHLib / PHLib), loaded with ctypes.

    Parameters
    ----------
    library : path-like or loaded ctypes library
        Your copy of the vendor library.
    profile : str or LibraryProfile
        ``"MultiHarp"``, ``"HydraHarp"``, ``"PicoHarp300"`` (see :data:`PROFILES`), or a profile
        built from another library's headers.
    device_index : int
    mode : {"T2", "T3"}
    serial : str, optional
        Only used to report which unit was opened.
    sync_divider, binning, offset : int
        Passed to SetSyncDiv, SetBinning and SetOffset (T3; offset in ns or ps as your
        library defines it).
    refsource : int
        Reference clock source for ``Initialize`` (0: internal).
    acquisition_time_ms : int
        ``tacq`` for StartMeas (the measurement also ends on :meth:`stop`).
    sync_period : float, optional
        Sync period (s) if the library offers neither GetSyncPeriod nor GetSyncRate.
    record_format : optional
        Override the profile's record format (e.g. HydraHarp v1 firmware).
    """

    def __init__(self, library, *, profile="MultiHarp", device_index: int = 0, mode="T3",
                 serial=None, sync_divider: int = 1, binning: int = 0, offset: int = 0,
                 refsource: int = 0, acquisition_time_ms: int = 360_000_000,
                 sync_period=None, record_format=None):
        self.profile = PROFILES[profile] if isinstance(profile, str) else profile
        if mode not in ("T2", "T3"):
            raise ValueError(f"PicoQuantLibrary.mode: expected 'T2' or 'T3', got {mode!r}")
        self.mode = 3 if mode == "T3" else 2
        self.lib = _load(library)
        self.devidx = int(device_index)
        self.sync_divider, self.binning, self.offset = int(sync_divider), int(binning), int(
            offset)
        self.refsource = int(refsource)
        self.tacq = int(acquisition_time_ms)
        self._sync_period = sync_period
        self.record_format = _record_format(record_format or self.profile.formats[self.mode])
        self.max_records = self.profile.ttreadmax
        self.serial = serial
        self.resolution = float("nan")
        self.global_resolution = float("nan")
        self.is_open = False

    def _fn(self, name, argtypes, required=True):
        full = self.profile.prefix + name
        try:
            f = getattr(self.lib, full)
        except AttributeError:
            if required:
                raise DeviceError(f"vendor library lacks {full}") from None
            return None
        f.argtypes = argtypes
        f.restype = ctypes.c_int
        return f

    def _error_string(self, code: int) -> str:
        f = self._fn("GetErrorString", [ctypes.c_char_p, ctypes.c_int], required=False)
        if f is None:
            return ""
        buf = ctypes.create_string_buffer(64)
        if f(buf, code) < 0:
            return ""
        return buf.value.decode("ascii", "replace")

    def _call(self, name, argtypes, *args):
        ret = self._fn(name, argtypes)(*args)
        if ret < 0:
            raise DeviceError(f"{self.profile.prefix}{name} failed with error {ret} "
                              f"({self._error_string(ret) or 'no description'})")
        return ret

    def open(self):
        i, p_int, p_dbl = ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(
            ctypes.c_double)
        serial = ctypes.create_string_buffer(16)
        self._call("OpenDevice", [i, ctypes.c_char_p], self.devidx, serial)
        self.serial = serial.value.decode("ascii", "replace")
        self.is_open = True
        if self.profile.initialize_has_refsource:
            self._call("Initialize", [i, i, i], self.devidx, self.mode, self.refsource)
        else:
            self._call("Initialize", [i, i], self.devidx, self.mode)
        self._call("SetSyncDiv", [i, i], self.devidx, self.sync_divider)
        if self.mode == 3:
            self._call("SetBinning", [i, i], self.devidx, self.binning)
            self._call("SetOffset", [i, i], self.devidx, self.offset)
        res = ctypes.c_double()
        self._call("GetResolution", [i, p_dbl], self.devidx, ctypes.byref(res))
        self.resolution = res.value * 1e-12  # the libraries report picoseconds
        if self.mode == 2:
            self.global_resolution = self.resolution
        else:
            self.global_resolution = self._sync_period_s(i, p_int, p_dbl)
        buf = self.profile.readfifo_has_count
        self._readfifo = self._fn("ReadFiFo", [i, ctypes.POINTER(ctypes.c_uint), i, p_int]
                                  if buf else [i, ctypes.POINTER(ctypes.c_uint), p_int])
        self._getflags = self._fn("GetFlags", [i, p_int])

    def _sync_period_s(self, i, p_int, p_dbl) -> float:
        if self._sync_period is not None:
            return float(self._sync_period)
        f = self._fn("GetSyncPeriod", [i, p_dbl], required=False)
        if f is not None:
            v = ctypes.c_double()
            if f(self.devidx, ctypes.byref(v)) >= 0 and v.value > 0:
                return float(v.value)
        f = self._fn("GetSyncRate", [i, p_int], required=False)
        if f is not None:
            v = ctypes.c_int()
            if f(self.devidx, ctypes.byref(v)) >= 0 and v.value > 0:
                return self.sync_divider / float(v.value)
        raise DeviceError("cannot read the sync period from the vendor library: pass "
                          "sync_period= (seconds)")

    def start(self):
        self._call("StartMeas", [ctypes.c_int, ctypes.c_int], self.devidx, self.tacq)

    def read(self, buffer: np.ndarray) -> int:
        if buffer.dtype != np.uint32 or buffer.size < self.max_records:
            raise ValueError(f"read: buffer must be uint32 with >= {self.max_records} records")
        n = ctypes.c_int(0)
        ptr = buffer.ctypes.data_as(ctypes.POINTER(ctypes.c_uint))
        if self.profile.readfifo_has_count:
            ret = self._readfifo(self.devidx, ptr, self.max_records, ctypes.byref(n))
        else:
            ret = self._readfifo(self.devidx, ptr, ctypes.byref(n))
        if ret < 0:
            raise DeviceError(f"{self.profile.prefix}ReadFiFo failed with error {ret} "
                              f"({self._error_string(ret) or 'no description'})")
        if not 0 <= n.value <= self.max_records:
            raise DeviceError(f"{self.profile.prefix}ReadFiFo returned {n.value} records for a "
                              f"{self.max_records}-record buffer")
        return int(n.value)

    def fifo_overrun(self) -> bool:
        flags = ctypes.c_int(0)
        ret = self._getflags(self.devidx, ctypes.byref(flags))
        if ret < 0:
            raise DeviceError(f"{self.profile.prefix}GetFlags failed with error {ret}")
        return bool(flags.value & self.profile.flag_fifofull)

    def stop(self):
        self._call("StopMeas", [ctypes.c_int], self.devidx)

    def close(self):
        if self.is_open:
            self._fn("CloseDevice", [ctypes.c_int])(self.devidx)
            self.is_open = False


class _VendorReader(ChunkReader):
    def __init__(self, lib: VendorLibrary, n_buffers: int, idle_s: float):
        super().__init__(n_buffers, name="nlosjax-vendor-reader")
        self.lib = lib
        self.idle_s = idle_s
        self.stopping = threading.Event()
        self._overrun = False

    def _make_buffer(self):
        return np.zeros(self.lib.max_records, np.uint32)

    def _fill(self, buffer) -> int:
        if not self._overrun and self.lib.fifo_overrun():
            self._overrun = True  # read out what the FIFO still holds, then end
        try:
            n = self.lib.read(buffer)
        except DeviceError as exc:
            got = self.stats.bytes_received
            raise StreamEndedError(f"reading the vendor library failed after {got} bytes (all "
                                   f"delivered): {exc}", bytes_received=got) from exc
        if n:
            return 4 * n
        got = self.stats.bytes_received
        if self._overrun:
            raise DeviceOverflowError(f"the unit's FIFO overran (records lost) after {got} bytes, "
                                      "all of them delivered", bytes_received=got)
        if self.stopping.is_set():
            self.request_stop()  # stopped and drained
            raise NoData
        self.stats.timeouts += 1
        time.sleep(self.idle_s)
        raise NoData


class _VendorStream:
    def __init__(self, tagger: VendorTagger, n_buffers: int, idle_s: float):
        self.tagger = tagger
        self.reader = _VendorReader(tagger.lib, n_buffers, idle_s)

    @property
    def stats(self):
        return self.reader.stats

    def __enter__(self):
        self.reader.start()
        try:
            self.tagger.lib.start()
        except BaseException:
            self.reader.close()
            raise
        return self

    def stop(self):
        if not self.reader.stopping.is_set():
            self.tagger.lib.stop()
            self.reader.stopping.set()

    def chunks(self, poll: float = 0.05):
        while True:
            chunk = self.reader.get(timeout=poll)
            if chunk is END:
                return
            yield memoryview(b"") if chunk is None else chunk

    def __exit__(self, *exc):
        self.reader.close()
        if not self.reader.stopping.is_set():
            try:
                self.tagger.lib.stop()
            except Exception:  # noqa: BLE001
                pass


class VendorTagger:
    """A :class:`VendorLibrary` as a record source for :func:`~nlosjax.device.acquire`.

    Parameters
    ----------
    lib : VendorLibrary
        Opened here unless ``lib.is_open``.
    n_buffers : int
        Record buffers (each ``lib.max_records`` records) in the pool.
    idle_s : float
        Pause after a read that returned nothing.
    """

    def __init__(self, lib: VendorLibrary, *, n_buffers: int = 4, idle_s: float = 1e-3):
        self.lib = lib
        self.n_buffers = int(n_buffers)
        self.idle_s = float(idle_s)
        if not lib.is_open:
            lib.open()

    @property
    def record_format(self) -> RecordFormat:
        return self.lib.record_format

    @property
    def resolution(self) -> float:
        return self.lib.resolution

    @property
    def global_resolution(self) -> float:
        return self.lib.global_resolution

    def stream(self, *, n_buffers=None, idle_s=None):
        return _VendorStream(self, n_buffers or self.n_buffers,
                             self.idle_s if idle_s is None else idle_s)

    def close(self):
        self.lib.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
