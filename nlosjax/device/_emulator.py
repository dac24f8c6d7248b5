"""An emulated open-protocol time tagger behind a pyusb backend.

:class:`EmulatedBackend` implements ``usb.backend.IBackend``: ``usb.core.find(backend=...)``,
``Device.set_configuration``, ``ctrl_transfer`` and ``read`` run the unmodified pyusb core
against it. Each :class:`EmulatedTagger` presents real descriptors (device, configuration,
interface, bulk IN endpoint with the packet size of its bus speed, SuperSpeed companion,
string descriptors served through GET_DESCRIPTOR), speaks the protocol of ``PROTOCOL.md`` on
endpoint 0, and streams records on endpoint 0x81: photons sampled from a simulated transient
(:class:`SimulatedScan`: Poisson counts per scan point and time bin, uniform arrival within the
point's dwell) with pixel/line/frame markers. It keeps the ground truth of what it sent.

Faults are scripted with :class:`Fault` (at a byte offset of the stream): timeouts, endpoint
stalls, an unplug, a FIFO overflow, a USB babble overflow, zero-length packets, and corrupt
records. With ``rate`` (bytes/s) the source is paced in real time and a consumer that falls
behind overflows the FIFO of ``fifo_bytes`` naturally.

Timing note: the emulator delivers buffered data at once (as a unit that flushes a short
packet immediately); with ``realtime=False`` (default) a read that finds no data times out at
once instead of blocking for the whole timeout.
"""

from __future__ import annotations

import dataclasses
import errno as _errno
import struct
import threading
import time

import numpy as np
import usb.backend
import usb.core

from . import _protocol as P
from ._histogram import C
from ._records import Events, encode_records
from ._records import record_format as _record_format

__all__ = [
    "SimulatedScan",
    "point_target_rates",
    "Fault",
    "EmulatedTagger",
    "EmulatedBackend",
    "MARKER_PIXEL",
    "MARKER_LINE",
    "MARKER_END",
]

MARKER_PIXEL = 1  # marker input 1: pixel clock (start of each scan point)
MARKER_LINE = 2  # marker input 2: line clock (start of each line)
MARKER_END = 4  # marker input 3: end of the scan (end of the last point)

_SPEEDS = {"full": (2, 64, 0x0200), "high": (3, 512, 0x0200), "super": (4, 1024, 0x0300)}


class SimulatedScan:
    """Photons of an emulated scan, and their ground truth.

    Counts per scan point and dtime tick are Poisson with mean ``rates``; each photon arrives
    at a uniformly random sync period within its point's dwell. A pixel marker
    (:data:`MARKER_PIXEL`) starts each point, a line marker (:data:`MARKER_LINE`, same record)
    each line when ``points_per_line`` is given, and :data:`MARKER_END` follows the last point.

    Parameters
    ----------
    rates : (n_points, n_ticks) array of float >= 0
        Expected photons per point and dtime tick (the simulated transient).
    dwell : int
        Sync periods per point.
    seed : int or numpy Generator, optional
    start : int
        nsync of the first pixel marker.
    gap : int
        Sync periods between the end of one point and the start of the next (no photons).
    points_per_line : int, optional
        Emit line markers every this many points.
    counts : (n_points, n_ticks) int array, optional
        Use these counts instead of sampling (``rates`` is then ignored, pass None).

    Attributes
    ----------
    truth : (n_points, n_ticks) int64
        Photons per point and dtime tick.
    point_start : (n_points,) int64
        nsync of each point's pixel marker.
    end : int
        nsync of the end marker.
    """

    def __init__(self, rates, *, dwell: int, seed=None, start: int = 1000, gap: int = 0,
                 points_per_line=None, counts=None):
        rng = np.random.default_rng(seed)
        if counts is not None:
            truth = np.asarray(counts)
            if truth.ndim != 2 or truth.dtype.kind not in "iu" or truth.min() < 0:
                raise ValueError("SimulatedScan.counts: expected (n_points, n_ticks) counts >= 0")
            truth = truth.astype(np.int64)
        else:
            rates = np.asarray(rates, np.float64)
            if rates.ndim != 2 or not np.all(np.isfinite(rates)) or rates.min() < 0:
                raise ValueError("SimulatedScan.rates: expected a (n_points, n_ticks) array of "
                                 "finite rates >= 0")
            truth = rng.poisson(rates).astype(np.int64)
        if int(dwell) < 1 or int(start) < 0 or int(gap) < 0:
            raise ValueError("SimulatedScan: dwell >= 1, start >= 0, gap >= 0 required")
        self.truth = truth
        self.n_points, self.n_ticks = truth.shape
        self.dwell, self.gap, self.start = int(dwell), int(gap), int(start)
        self.points_per_line = None if points_per_line is None else int(points_per_line)
        pitch = self.dwell + self.gap
        self.point_start = self.start + pitch * np.arange(self.n_points, dtype=np.int64)
        self.end = int(self.point_start[-1]) + self.dwell
        flat = np.repeat(np.arange(truth.size, dtype=np.int64), truth.reshape(-1))
        p, k = flat // self.n_ticks, flat % self.n_ticks
        t = self.point_start[p] + rng.integers(0, self.dwell, flat.size)
        self._photons = (t, p, k)
        self._cache = {}

    @property
    def n_photons(self) -> int:
        return int(self.truth.sum())

    def events(self, channel: int = 0):
        """The event stream (photons on ``channel`` plus markers) in record order.

        Returns
        -------
        events : Events
        point : (n,) int64
            Scan point of each photon, -1 for markers.
        """
        if channel in self._cache:
            return self._cache[channel]
        t, p, k = self._photons
        mk = np.full(self.n_points, MARKER_PIXEL, np.int64)
        if self.points_per_line:
            mk[:: self.points_per_line] |= MARKER_LINE
        mt = np.concatenate([self.point_start, [self.end]])
        mk = np.concatenate([mk, [MARKER_END]])
        nsync = np.concatenate([mt, t])
        kind = np.concatenate([np.zeros(mt.size, np.int8), np.ones(t.size, np.int8)])
        dtime = np.concatenate([np.zeros(mt.size, np.int64), k])
        order = np.lexsort((dtime, kind, nsync))
        is_photon = kind[order] == 1
        ev = Events(nsync[order], np.where(is_photon, channel, -1),
                    dtime[order], np.concatenate([mk, np.zeros(t.size, np.int64)])[order])
        point = np.concatenate([np.full(mt.size, -1), p])[order]
        self._cache[channel] = (ev, point)
        return ev, point


def point_target_rates(points, target, *, photons: float, n_ticks: int, resolution: float,
                       t_offset: float = 0.0, jitter: float = 50e-12, background: float = 0.05,
                       falloff: bool = True) -> np.ndarray:
    """Expected counts of a confocal scan of one hidden point (a simulated transient).

    Parameters
    ----------
    points : (n_points, 3) array
        Confocal scan points on the wall (m).
    target : (3,) array
        Hidden point (m), z > 0.
    photons : float
        Expected photons in the whole scan.
    n_ticks : int
        dtime ticks per histogram.
    resolution : float
        dtime tick (s).
    t_offset : float
        Path length (m) at dtime 0.
    jitter : float
        RMS timing jitter (s) of the system (Gaussian).
    background : float
        Fraction of the photons spread uniformly in time (dark counts, ambient light).
    falloff : bool
        Scale each point's signal by 1/|x − p|⁴.

    Returns
    -------
    (n_points, n_ticks) float64
    """
    points = np.asarray(points, np.float64)
    d = np.linalg.norm(points - np.asarray(target, np.float64), axis=-1)
    path = 2 * d
    ticks = np.arange(n_ticks) + 0.5
    centre = (path - t_offset) / (C * resolution)
    sigma = max(jitter / resolution, 0.5)
    sig = np.exp(-0.5 * ((ticks[None, :] - centre[:, None]) / sigma) ** 2)
    if falloff:
        sig = sig / (d[:, None] ** 4)
    if sig.sum() <= 0:
        raise ValueError("point_target_rates: the target's signal falls outside the time range")
    sig *= (1 - background) * photons / sig.sum()
    return sig + background * photons / sig.size


@dataclasses.dataclass
class Fault:
    """A scripted fault of the emulated unit.

    Parameters
    ----------
    kind : {"timeout", "stall", "unplug", "fifo_overflow", "babble", "zlp", "corrupt"}
        ``timeout``: ``count`` bulk reads time out with no data. ``stall``: the endpoint halts
        (cleared by CLEAR_FEATURE(HALT)); no data is lost. ``unplug``: the unit disappears.
        ``fifo_overflow``: the records from ``at`` on are lost, the unit sets the overflow
        flag, stops, and halts the endpoint once the host has read everything before.
        ``babble``: a read fails with a USB overflow. ``zlp``: ``count`` zero-length packets.
        ``corrupt``: record number ``at`` is replaced by an invalid record.
    at : int
        Byte offset of the stream (record index for ``corrupt``) where the fault strikes: the
        host receives exactly the bytes before it first.
    count : int
        Repetitions (``timeout``, ``zlp``).
    """

    kind: str
    at: int
    count: int = 1

    KINDS = ("timeout", "stall", "unplug", "fifo_overflow", "babble", "zlp", "corrupt")

    def __post_init__(self):
        if self.kind not in self.KINDS:
            raise ValueError(f"Fault.kind: expected one of {self.KINDS}, got {self.kind!r}")
        if int(self.at) < 0 or int(self.count) < 1:
            raise ValueError("Fault: at >= 0 and count >= 1 required")


def _usb_error(code: int, message: str):
    libusb = {_errno.ENODEV: -4, _errno.ETIMEDOUT: -7, _errno.EOVERFLOW: -8, _errno.EPIPE: -9,
              _errno.EBUSY: -6, _errno.EACCES: -3, _errno.EINVAL: -2}.get(code, -99)
    if code == _errno.ETIMEDOUT:
        return usb.core.USBTimeoutError(message, libusb, code)
    return usb.core.USBError(message, libusb, code)


def invalid_record(fmt) -> int:
    """A 32-bit word that no valid stream of ``fmt`` contains."""
    fmt = _record_format(fmt)
    if fmt.layout == "picoharp":
        return 0x0ABC1234 if fmt.is_t3 else 0x7ABC1230  # photon channel 0 (T3) / 7 (T2)
    return (1 << 31) | (40 << 25) | 0x155  # special record with channel code 40


class _Descriptor:
    def __init__(self, **fields):
        self.__dict__.update(fields)

    def __repr__(self):
        return f"<descriptor {self.__dict__}>"


class EmulatedTagger:
    """One emulated unit (see the module notes).

    Parameters
    ----------
    scan : SimulatedScan, optional
        What the unit streams after START (None: an idle unit).
    record_format : str, int or RecordFormat
        Record format of the stream (T3; default ``"GenericT3"``).
    resolution : float
        Base dtime tick (s) of ``scan``.
    sync_period : float
        Sync period (s): the global resolution.
    channel : int, optional
        Detector channel of the photons (default: the format's lowest photon channel).
    serial : str
    vid, pid : int
    speed : {"full", "high", "super"}
        Bus speed: bulk packet size 64, 512 or 1024 bytes.
    fifo_bytes : int
        FIFO capacity (only limits a paced source).
    rate : float, optional
        Bytes per second the source produces after START (None: the whole stream at once).
    faults : sequence of Fault
    word_bytes : int
        FIFO word size: transfers end on multiples of it (use 1 or 2 to split records).
    split_seed : int, optional
        Make the unit end transfers early at random (short packets), seeded.
    realtime : bool
        Block reads for their whole timeout when no data is expected.
    bus, address : int
        Position on the emulated bus.
    """

    def __init__(self, scan: SimulatedScan | None = None, *, record_format="GenericT3",
                 resolution: float = 8e-12, sync_period: float = 100e-9, channel=None,
                 serial: str = "EMU00001", vid: int = P.DEFAULT_VID, pid: int = P.DEFAULT_PID,
                 speed: str = "high", fifo_bytes: int = 1 << 20, rate=None, faults=(),
                 word_bytes: int = 4, split_seed=None, realtime: bool = False, bus: int = 1,
                 address: int = 7):
        self.format = fmt = _record_format(record_format)
        if not fmt.is_t3:
            raise ValueError("EmulatedTagger: emulates T3 units; choose a T3 record format")
        if speed not in _SPEEDS:
            raise ValueError(f"EmulatedTagger.speed: expected one of {tuple(_SPEEDS)}")
        self.scan = scan
        self.base_resolution = float(resolution)
        self.sync_period = float(sync_period)
        lo = fmt.channel_range[0]
        self.channel = lo if channel is None else int(channel)
        self.serial, self.vid, self.pid = str(serial), int(vid), int(pid)
        self.speed_code, self.packet_size, self.bcd_usb = _SPEEDS[speed]
        self.speed = speed
        self.fifo_bytes = int(fifo_bytes)
        self.rate = None if rate is None else float(rate)
        self.faults = [dataclasses.replace(f) for f in faults]
        self.word_bytes = int(word_bytes)
        self._split_rng = None if split_seed is None else np.random.default_rng(split_seed)
        self.realtime = bool(realtime)
        self.bus, self.address = int(bus), int(address)
        self.n_channels = 8
        self.params = {P.PARAM_BINNING: 0, P.PARAM_CHANNEL_ENABLE: (1 << 63) - 1,
                       P.PARAM_MARKER_ENABLE: 0xF, P.PARAM_FLUSH_US: 10_000}
        self.unplugged = False
        self.claimed_by = None
        self.configuration = 0
        self._lock = threading.RLock()
        self._halted = False
        self._running = False
        self._overflow = False
        self._dropped = 0
        self._data = b""
        self._mv = memoryview(b"")
        self._limit = 0
        self._sent = 0
        self._t_start = 0.0
        self._produced_at_stop = None
        self.n_reads = 0
        self.n_starts = 0
        self.strings = {1: "nlosjax", 2: "nlosjax emulated time tagger", 3: self.serial,
                        4: "open time-tagger protocol v1"}

    # -- descriptors --------------------------------------------------------------------------
    def device_descriptor_bytes(self) -> bytes:
        mps0 = 9 if self.speed == "super" else 64  # USB 3: 2**9 = 512
        return struct.pack("<BBHBBBBHHHBBBB", 18, 1, self.bcd_usb, 0, 0, 0, mps0, self.vid,
                           self.pid, 0x0100, 1, 2, 3, 1)

    def _endpoint_extra(self) -> bytes:
        if self.speed == "super":  # SuperSpeed endpoint companion: bMaxBurst 15
            return struct.pack("<BBBBH", 6, 0x30, 15, 0, 0)
        return b""

    def configuration_descriptor_bytes(self) -> bytes:
        intf = struct.pack("<BBBBBBBBB", 9, 4, 0, 0, 1, P.INTERFACE_CLASS, P.INTERFACE_SUBCLASS,
                           P.INTERFACE_PROTOCOL, 4)
        ep = struct.pack("<BBBBHB", 7, 5, P.EP_RECORDS, 0x02, self.packet_size, 0)
        ep += self._endpoint_extra()
        total = 9 + len(intf) + len(ep)
        cfg = struct.pack("<BBHBBBBB", 9, 2, total, 1, 1, 0, 0x80, 50 if self.speed != "super"
                          else 12)
        return cfg + intf + ep

    def string_descriptor_bytes(self, index: int, langid: int) -> bytes:
        if index == 0:
            return struct.pack("<BBH", 4, 3, 0x0409)
        if index not in self.strings or langid != 0x0409:
            raise _usb_error(_errno.EPIPE, "Pipe error")
        s = self.strings[index].encode("utf-16-le")
        return struct.pack("<BB", 2 + len(s), 3) + s

    def device_descriptor(self):
        f = struct.unpack("<BBHBBBBHHHBBBB", self.device_descriptor_bytes())
        names = ("bLength", "bDescriptorType", "bcdUSB", "bDeviceClass", "bDeviceSubClass",
                 "bDeviceProtocol", "bMaxPacketSize0", "idVendor", "idProduct", "bcdDevice",
                 "iManufacturer", "iProduct", "iSerialNumber", "bNumConfigurations")
        d = dict(zip(names, f, strict=True))
        d.update(bus=self.bus, address=self.address, port_number=1, port_numbers=(1,),
                 speed=self.speed_code)
        return _Descriptor(**d)

    def _parsed_configuration(self):
        raw = self.configuration_descriptor_bytes()
        c = struct.unpack("<BBHBBBBB", raw[:9])
        cfg = dict(zip(("bLength", "bDescriptorType", "wTotalLength", "bNumInterfaces",
                        "bConfigurationValue", "iConfiguration", "bmAttributes", "bMaxPower"),
                       c, strict=True), extra_descriptors=[])
        i = struct.unpack("<BBBBBBBBB", raw[9:18])
        intf = dict(zip(("bLength", "bDescriptorType", "bInterfaceNumber", "bAlternateSetting",
                         "bNumEndpoints", "bInterfaceClass", "bInterfaceSubClass",
                         "bInterfaceProtocol", "iInterface"), i, strict=True),
                    extra_descriptors=[])
        e = struct.unpack("<BBBBHB", raw[18:25])
        ep = dict(zip(("bLength", "bDescriptorType", "bEndpointAddress", "bmAttributes",
                       "wMaxPacketSize", "bInterval"), e, strict=True), bRefresh=0,
                  bSynchAddress=0, extra_descriptors=list(raw[25:]))
        return cfg, intf, ep

    # -- record stream ------------------------------------------------------------------------
    @property
    def resolution(self) -> float:
        return self.base_resolution * (1 << self.params[P.PARAM_BINNING])

    def info(self) -> P.DeviceInfo:
        return P.DeviceInfo(P.PROTOCOL_VERSION, self.n_channels, 4, self.format.rectype,
                            self.resolution, self.sync_period, self.fifo_bytes, 0x00010000)

    def _emitted_events(self):
        ev, point = self.scan.events(self.channel)
        b = self.params[P.PARAM_BINNING]
        chan_on = (np.int64(self.params[P.PARAM_CHANNEL_ENABLE])
                   >> np.clip(ev.channel, 0, 62).astype(np.int64)) & 1
        mk_on = ev.marker & self.params[P.PARAM_MARKER_ENABLE]
        is_m = ev.marker != 0
        keep = np.where(is_m, mk_on != 0, chan_on != 0)
        ev = Events(ev.nsync[keep], ev.channel[keep], ev.dtime[keep] >> b,
                    np.where(is_m, mk_on, 0)[keep])
        if len(ev) and int(ev.dtime.max()) > self.format.dtime_max:
            raise ValueError(f"EmulatedTagger: dtime up to {int(ev.dtime.max())} does not fit "
                             f"{self.format.name} ({self.format.dtime_max}); raise the binning")
        return ev, point[keep]

    def _start(self):
        self._running = True
        self._overflow = False
        self._halted = False
        self._dropped = 0
        self._sent = 0
        self._produced_at_stop = None
        self._t_start = time.perf_counter()
        self.n_starts += 1
        self.corrupted = np.zeros(0, np.int64)
        if self.scan is None:
            words = np.zeros(0, np.uint32)
            self._ev_pos = np.zeros(0, np.int64)
            self._ev_point = np.zeros(0, np.int64)
            self._ev_dtime = np.zeros(0, np.int64)
        else:
            key = (self.params[P.PARAM_BINNING], self.params[P.PARAM_CHANNEL_ENABLE],
                   self.params[P.PARAM_MARKER_ENABLE])
            if getattr(self, "_encoded_key", None) != key:
                ev, point = self._emitted_events()
                words, pos = encode_records(ev, self.format, return_positions=True)
                photon = point >= 0
                self._encoded = (words, pos[photon], point[photon],
                                 ev.dtime[photon].astype(np.int64),
                                 words.astype("<u4").tobytes())
                self._encoded_key = key
            words, self._ev_pos, self._ev_point, self._ev_dtime, data = self._encoded
            bad = [f.at for f in self.faults if f.kind == "corrupt" and f.at < words.size]
            if bad:
                words = words.copy()
                words[bad] = invalid_record(self.format)
                self.corrupted = np.asarray(sorted(bad), np.int64)
                data = words.astype("<u4").tobytes()
        if self.scan is None:
            data = b""
        self._data = data
        self._mv = memoryview(self._data)
        self._limit = len(self._data)
        for f in self.faults:
            if f.kind == "fifo_overflow":
                self._limit = min(self._limit, f.at - f.at % 4)

    def truth(self, n_bytes=None) -> np.ndarray:
        """Ground truth of the photons in the first ``n_bytes`` of the stream sent since the
        last START (all when None), as ``(n_points, n_ticks)`` counts in the unit's dtime
        units (after binning); corrupted records excluded."""
        if self.scan is None:
            raise ValueError("EmulatedTagger.truth: the unit has no simulated scan")
        if not hasattr(self, "_ev_pos"):
            raise ValueError("EmulatedTagger.truth: the unit has not been started")
        n_rec = self._limit // 4 if n_bytes is None else min(int(n_bytes), self._limit) // 4
        sel = self._ev_pos < n_rec
        if self.corrupted.size:
            sel &= ~np.isin(self._ev_pos, self.corrupted)
        b = self.params[P.PARAM_BINNING]
        n_ticks = -(-self.scan.n_ticks // (1 << b))
        out = np.zeros((self.scan.n_points, n_ticks), np.int64)
        np.add.at(out, (self._ev_point[sel], self._ev_dtime[sel]), 1)
        return out

    def _produced(self, now) -> int:
        if not self._data:
            return 0
        if self.rate is None:
            p = len(self._data)
        else:
            t = now if self._produced_at_stop is None else self._produced_at_stop
            p = int(self.rate * max(0.0, t - self._t_start))
            p = min(len(self._data), p - p % 4)  # the unit queues whole records
        if self._produced_at_stop is None and not self._running:
            return min(p, self._sent)
        return p

    def _update_fifo(self, now):
        """Natural FIFO overflow of a paced source."""
        if self.rate is None or self._overflow or not self._running:
            return
        p = self._produced(now)
        if p - self._sent > self.fifo_bytes:
            at = self._sent + self.fifo_bytes
            at -= at % 4
            if at < self._limit:
                self._limit = at
            self._overflow = True
            self._running = False
            self._produced_at_stop = now
            self._dropped = (p - self._limit) // 4

    def _level(self, now) -> int:
        return max(0, min(self._produced(now), self._limit) - self._sent)

    def status(self, now=None) -> P.DeviceStatus:
        now = time.perf_counter() if now is None else now
        with self._lock:
            self._update_fifo(now)
            produced = min(self._produced(now), self._limit)
            if self._limit < len(self._data) and produced >= self._limit and any(
                    f.kind == "fifo_overflow" for f in self.faults) and not self._overflow:
                self._overflow = True
                self._running = False
                self._produced_at_stop = now
                self._dropped = (len(self._data) - self._limit) // 4
            flags = 0
            if self._running:
                flags |= P.STATUS_RUNNING
            if self._overflow:
                flags |= P.STATUS_FIFO_OVERFLOW
            if self._halted:
                flags |= P.STATUS_HALTED
            if self._data and self._produced(now) >= len(self._data):
                flags |= P.STATUS_SOURCE_DONE
            return P.DeviceStatus(flags, self._level(now), produced // 4, self._sent,
                                  self._dropped)

    def _due_fault(self):
        for f in self.faults:
            if f.kind != "corrupt" and f.kind != "fifo_overflow" and f.at <= self._sent:
                return f
        return None

    def _next_fault_at(self):
        ats = [f.at for f in self.faults if f.kind not in ("corrupt", "fifo_overflow")
               and f.at > self._sent]
        return min(ats) if ats else None

    def bulk_read(self, ep: int, buff, timeout: int) -> int:
        timeout_s = (timeout if timeout else 60_000) / 1000.0
        deadline = time.perf_counter() + timeout_s
        while True:
            now = time.perf_counter()
            with self._lock:
                self.n_reads += 1
                if self.unplugged:
                    raise _usb_error(_errno.ENODEV, "No such device (it may have been "
                                                    "disconnected)")
                if ep != P.EP_RECORDS:
                    raise _usb_error(_errno.EPIPE, "Pipe error")
                if self._halted:
                    raise _usb_error(_errno.EPIPE, "Pipe error")
                fault = self._due_fault()
                if fault is not None:
                    fault.count -= 1
                    if fault.count <= 0 or fault.kind in ("stall", "unplug", "babble"):
                        self.faults.remove(fault)
                    if fault.kind == "timeout":
                        raise _usb_error(_errno.ETIMEDOUT, "Operation timed out")
                    if fault.kind == "stall":
                        self._halted = True
                        raise _usb_error(_errno.EPIPE, "Pipe error")
                    if fault.kind == "unplug":
                        self.unplugged = True
                        self._running = False
                        raise _usb_error(_errno.ENODEV, "No such device (it may have been "
                                                        "disconnected)")
                    if fault.kind == "babble":
                        raise _usb_error(_errno.EOVERFLOW, "Overflow")
                    return 0  # zlp
                self._update_fifo(now)
                avail = self._level(now)
                nxt = self._next_fault_at()
                if nxt is not None:
                    avail = min(avail, nxt - self._sent)
                if avail > 0:
                    n = min(len(buff), avail)
                    if n < len(buff) and self.word_bytes > 1 and n > self.word_bytes:
                        n -= (self._sent + n) % self.word_bytes
                    if self._split_rng is not None and n > 1:
                        n = int(self._split_rng.integers(1, n + 1))
                    memoryview(buff).cast("B")[:n] = self._mv[self._sent:self._sent + n]
                    self._sent += n
                    return n
                if self._limit < len(self._data) and self._sent >= self._limit:
                    # everything before the overflow delivered: flag it and halt the endpoint
                    self.status(now)
                    if self._overflow:
                        self._halted = True
                        raise _usb_error(_errno.EPIPE, "Pipe error")
                waiting = (self._running and self.rate is not None
                           and self._produced(now) < min(len(self._data), self._limit))
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                raise _usb_error(_errno.ETIMEDOUT, "Operation timed out")
            if waiting:
                time.sleep(min(remaining, max(4 * self.packet_size / self.rate, 1e-4)))
            elif self.realtime:
                time.sleep(remaining)
            else:
                time.sleep(min(remaining, 1e-3))
                raise _usb_error(_errno.ETIMEDOUT, "Operation timed out")

    def clear_halt(self, ep: int):
        with self._lock:
            if self.unplugged:
                raise _usb_error(_errno.ENODEV, "No such device (it may have been disconnected)")
            if ep == P.EP_RECORDS and not self._overflow:
                self._halted = False

    def reset(self):
        with self._lock:
            self._running = False
            self._halted = False
            self._overflow = False
            self._data = b""
            self._mv = memoryview(b"")
            self._limit = 0
            self._sent = 0

    # -- endpoint 0 ---------------------------------------------------------------------------
    def ctrl_transfer(self, bm_request_type, b_request, w_value, w_index, data, timeout):
        with self._lock:
            if self.unplugged:
                raise _usb_error(_errno.ENODEV, "No such device (it may have been disconnected)")
            device_to_host = bool(bm_request_type & 0x80)
            kind = (bm_request_type >> 5) & 3
            if kind == 0:  # standard
                reply = self._standard(b_request, w_value, w_index, device_to_host)
            elif kind == 2 and (bm_request_type & 0x1F) == 0:  # vendor, device recipient
                reply = self._vendor(b_request, w_value, data, device_to_host)
            else:
                raise _usb_error(_errno.EPIPE, "Pipe error")
            if device_to_host:
                n = min(len(data), len(reply))
                memoryview(data).cast("B")[:n] = reply[:n]
                return n
            return len(data) if data is not None else 0

    def _standard(self, request, value, index, d2h):
        if request == 0x06 and d2h:  # GET_DESCRIPTOR
            dtype, didx = value >> 8, value & 0xFF
            if dtype == 1:
                return self.device_descriptor_bytes()
            if dtype == 2 and didx == 0:
                return self.configuration_descriptor_bytes()
            if dtype == 3:
                return self.string_descriptor_bytes(didx, index)
        if request == 0x00 and d2h:  # GET_STATUS: bus powered, no remote wakeup
            return b"\0\0"
        if request == 0x08 and d2h:  # GET_CONFIGURATION
            return bytes([self.configuration])
        raise _usb_error(_errno.EPIPE, "Pipe error")

    def _vendor(self, request, value, data, d2h):
        if d2h:
            if request == P.REQ_GET_INFO:
                return self.info().pack()
            if request == P.REQ_GET_STATUS:
                return self.status().pack()
            if request == P.REQ_GET_PARAM and value in self.params:
                return struct.pack("<q", self.params[value])
            raise _usb_error(_errno.EPIPE, "Pipe error")
        if request == P.REQ_SET_PARAM:
            raw = bytes(data) if data is not None else b""
            if value not in self.params or len(raw) != 8 or self._running:
                raise _usb_error(_errno.EPIPE, "Pipe error")
            (v,) = struct.unpack("<q", raw)
            ok = {P.PARAM_BINNING: 0 <= v <= 7, P.PARAM_CHANNEL_ENABLE: v >= 0,
                  P.PARAM_MARKER_ENABLE: 0 <= v <= 0xF, P.PARAM_FLUSH_US: 1 <= v <= 1_000_000}
            if not ok[value]:
                raise _usb_error(_errno.EPIPE, "Pipe error")
            self.params[value] = v
            return b""
        if request == P.REQ_START:
            if not self._running:
                self._start()
            return b""
        if request == P.REQ_STOP:
            if self._running:
                now = time.perf_counter()
                self._update_fifo(now)
                if self._running:
                    self._produced_at_stop = now
                    self._running = False
            return b""
        if request == P.REQ_CLEAR:
            if self._running:
                raise _usb_error(_errno.EPIPE, "Pipe error")
            self._overflow = False
            self._halted = False
            self._sent = self._limit = 0
            self._data = b""
            self._mv = memoryview(b"")
            return b""
        raise _usb_error(_errno.EPIPE, "Pipe error")


class _Handle:
    def __init__(self, dev):
        self.dev = dev


class EmulatedBackend(usb.backend.IBackend):
    """A pyusb backend presenting emulated units (:class:`EmulatedTagger`) on a bus.

    Pass it as ``backend=`` to ``usb.core.find`` or :meth:`OpenTagger.open`. ``devices``
    lists the units (append to plug one in; an unplugged unit is no longer enumerated).
    """

    def __init__(self, *devices):
        self.devices = list(devices)

    def enumerate_devices(self):
        return [d for d in self.devices if not d.unplugged]

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        return dev.device_descriptor()

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(f"invalid configuration index {config}")
        return _Descriptor(**dev._parsed_configuration()[0])

    def get_interface_descriptor(self, dev, intf, alt, config):
        if config != 0 or intf != 0 or alt != 0:
            raise IndexError(f"invalid interface {intf}, alternate setting {alt}")
        return _Descriptor(**dev._parsed_configuration()[1])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        self.get_interface_descriptor(dev, intf, alt, config)
        if ep != 0:
            raise IndexError(f"invalid endpoint index {ep}")
        return _Descriptor(**dev._parsed_configuration()[2])

    def open_device(self, dev):
        if dev.unplugged:
            raise _usb_error(_errno.ENODEV, "No such device (it may have been disconnected)")
        return _Handle(dev)

    def close_device(self, dev_handle):
        dev = dev_handle.dev
        if dev.claimed_by is dev_handle:
            dev.claimed_by = None

    def set_configuration(self, dev_handle, config_value):
        dev = self._alive(dev_handle)
        if config_value not in (0, 1):
            raise _usb_error(_errno.EINVAL, "Invalid parameter")
        dev.configuration = config_value

    def get_configuration(self, dev_handle):
        return self._alive(dev_handle).configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        self._alive(dev_handle)
        if intf != 0 or altsetting != 0:
            raise _usb_error(_errno.EINVAL, "Invalid parameter")

    def claim_interface(self, dev_handle, intf):
        dev = self._alive(dev_handle)
        if intf != 0:
            raise _usb_error(_errno.EINVAL, "Invalid parameter")
        if dev.configuration == 0:
            raise _usb_error(_errno.EINVAL, "Invalid parameter (unconfigured)")
        if dev.claimed_by is not None and dev.claimed_by is not dev_handle:
            raise _usb_error(_errno.EBUSY, "Resource busy")
        dev.claimed_by = dev_handle

    def release_interface(self, dev_handle, intf):
        dev = dev_handle.dev
        if dev.claimed_by is dev_handle:
            dev.claimed_by = None

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        dev = self._alive(dev_handle)
        if dev.claimed_by is not dev_handle:
            raise _usb_error(_errno.EACCES, "Access denied (interface not claimed)")
        return dev.bulk_read(ep, buff, timeout)

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        self._alive(dev_handle)
        raise _usb_error(_errno.EPIPE, "Pipe error")

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data,  # noqa: N803
                      timeout):
        return dev_handle.dev.ctrl_transfer(bmRequestType, bRequest, wValue, wIndex, data,
                                            timeout)

    def clear_halt(self, dev_handle, ep):
        dev_handle.dev.clear_halt(ep)

    def reset_device(self, dev_handle):
        self._alive(dev_handle).reset()

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        self._alive(dev_handle)

    def attach_kernel_driver(self, dev_handle, intf):
        self._alive(dev_handle)

    @staticmethod
    def _alive(dev_handle):
        dev = dev_handle.dev
        if dev.unplugged:
            raise _usb_error(_errno.ENODEV, "No such device (it may have been disconnected)")
        return dev
