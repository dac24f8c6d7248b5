"""The nlosjax open time-tagger protocol (``PROTOCOL.md``): constants, structs, host driver.

:class:`OpenTagger` drives a unit that speaks the protocol through pyusb (any backend:
libusb, or the emulator of :mod:`nlosjax.device.emulator`); :meth:`OpenTagger.stream` returns
a :class:`RecordStream` that starts the unit, streams the bulk endpoint in a reader thread,
and on :meth:`RecordStream.stop` stops the unit and drains it, checking that every byte the unit
sent was received.
"""

from __future__ import annotations

import dataclasses
import errno as _errno
import struct
import time

from ._errors import DeviceDisconnectedError, DeviceError, DeviceOverflowError
from ._records import RecordFormat, record_format
from ._transport import END, BulkReader, _errno_of, require_backend

__all__ = [
    "PROTOCOL_VERSION",
    "DEFAULT_VID",
    "DEFAULT_PID",
    "DeviceInfo",
    "DeviceStatus",
    "OpenTagger",
    "RecordStream",
    "find_taggers",
]

PROTOCOL_VERSION = 1
DEFAULT_VID = 0x1209  # pid.codes (open-source hardware vendor id)
DEFAULT_PID = 0x0001  # pid.codes test PID: development only, a real unit gets its own PID
INTERFACE_CLASS = 0xFF  # vendor specific
INTERFACE_SUBCLASS = 0x54  # 'T'
INTERFACE_PROTOCOL = 0x01
EP_RECORDS = 0x81  # bulk IN

RT_IN = 0xC0  # device-to-host | vendor | device
RT_OUT = 0x40  # host-to-device | vendor | device

REQ_GET_INFO = 0x01
REQ_GET_STATUS = 0x02
REQ_SET_PARAM = 0x03
REQ_GET_PARAM = 0x04
REQ_START = 0x05
REQ_STOP = 0x06
REQ_CLEAR = 0x07

PARAM_BINNING = 0x01  # dtime binning: resolution = base resolution * 2**binning
PARAM_CHANNEL_ENABLE = 0x02  # bit c enables photon channel c
PARAM_MARKER_ENABLE = 0x03  # bit m-1 enables marker input m (1..4)
PARAM_FLUSH_US = 0x04  # longest time (us) the unit holds a partly filled packet
PARAMS = {"binning": PARAM_BINNING, "channel_enable": PARAM_CHANNEL_ENABLE,
          "marker_enable": PARAM_MARKER_ENABLE, "flush_us": PARAM_FLUSH_US}

STATUS_RUNNING = 0x01  # acquiring: records are being produced
STATUS_FIFO_OVERFLOW = 0x02  # records were lost: the unit's FIFO overran
STATUS_HALTED = 0x04  # the bulk IN endpoint is halted (stalled)
STATUS_SOURCE_DONE = 0x08  # the unit's own sequence (e.g. a programmed scan) has ended
STATUS_SYNC_LOST = 0x10  # no sync signal

INFO_MAGIC = b"NLTT"
_INFO = struct.Struct("<4sHBBIddIII")
_STATUS = struct.Struct("<IIQQII")
INFO_SIZE = _INFO.size  # 40
STATUS_SIZE = _STATUS.size  # 32


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    """Reply to GET_INFO.

    Attributes
    ----------
    protocol_version : int
    n_channels : int
        Photon input channels.
    n_markers : int
        Marker inputs.
    rectype : int
        PicoQuant ``TTTRRecType`` of the record stream.
    resolution : float
        dtime unit (s), after binning.
    global_resolution : float
        nsync unit (s): the sync period in T3, the time-tag unit in T2.
    fifo_bytes : int
        Capacity of the unit's record FIFO.
    firmware : int
        Firmware version (vendor defined).
    """

    protocol_version: int
    n_channels: int
    n_markers: int
    rectype: int
    resolution: float
    global_resolution: float
    fifo_bytes: int
    firmware: int

    @property
    def record_format(self) -> RecordFormat:
        return record_format(self.rectype)

    def pack(self) -> bytes:
        return _INFO.pack(INFO_MAGIC, self.protocol_version, self.n_channels, self.n_markers,
                          self.rectype, self.resolution, self.global_resolution,
                          self.fifo_bytes, self.firmware, 0)

    @classmethod
    def unpack(cls, raw) -> DeviceInfo:
        raw = bytes(raw)
        if len(raw) < INFO_SIZE or raw[:4] != INFO_MAGIC:
            raise DeviceError(f"GET_INFO: expected {INFO_SIZE} bytes starting with {INFO_MAGIC!r}, "
                              f"got {raw[:8]!r}... ({len(raw)} bytes): not an open-protocol unit")
        _, ver, nch, nmk, rt, res, gres, fifo, fw, _ = _INFO.unpack(raw[:INFO_SIZE])
        return cls(ver, nch, nmk, rt, res, gres, fifo, fw)


@dataclasses.dataclass(frozen=True)
class DeviceStatus:
    """Reply to GET_STATUS.

    Attributes
    ----------
    flags : int
        ``STATUS_*`` bits.
    fifo_level : int
        Bytes waiting in the unit's FIFO.
    records : int
        Records produced since START (overflow and marker records included).
    bytes_sent : int
        Bytes sent on the bulk endpoint since START.
    dropped : int
        Records lost to a FIFO overflow.
    """

    flags: int
    fifo_level: int
    records: int
    bytes_sent: int
    dropped: int

    @property
    def running(self) -> bool:
        return bool(self.flags & STATUS_RUNNING)

    @property
    def overflow(self) -> bool:
        return bool(self.flags & STATUS_FIFO_OVERFLOW)

    @property
    def halted(self) -> bool:
        return bool(self.flags & STATUS_HALTED)

    @property
    def source_done(self) -> bool:
        return bool(self.flags & STATUS_SOURCE_DONE)

    def pack(self) -> bytes:
        return _STATUS.pack(self.flags, self.fifo_level, self.records, self.bytes_sent,
                            self.dropped, 0)

    @classmethod
    def unpack(cls, raw) -> DeviceStatus:
        raw = bytes(raw)
        if len(raw) < STATUS_SIZE:
            raise DeviceError(f"GET_STATUS: expected {STATUS_SIZE} bytes, got {len(raw)}")
        flags, level, records, sent, dropped, _ = _STATUS.unpack(raw[:STATUS_SIZE])
        return cls(flags, level, records, sent, dropped)


def find_taggers(vid=DEFAULT_VID, pid=DEFAULT_PID, *, backend=None):
    """Every connected unit with these ids (``usb.core.Device`` objects)."""
    import usb.core

    backend = require_backend(backend)
    return list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid, backend=backend))


class OpenTagger:
    """Host driver of an open-protocol time tagger (pyusb).

    Parameters
    ----------
    device : usb.core.Device
        The unit (e.g. from :func:`find_taggers`).
    interface : int
        Interface number of the protocol (class 0xFF, subclass 0x54).
    timeout_ms : int
        Control-request timeout.

    Attributes
    ----------
    info : DeviceInfo
    record_format : RecordFormat
    resolution, global_resolution : float
        Seconds (dtime and nsync units).
    packet_size : int
        ``wMaxPacketSize`` of the record endpoint.
    """

    def __init__(self, device, *, interface: int = 0, timeout_ms: int = 1000):
        import usb.core
        import usb.util

        self.device = device
        self.interface_number = int(interface)
        self.timeout_ms = int(timeout_ms)
        try:
            try:
                cfg = device.get_active_configuration()
            except usb.core.USBError:
                cfg = None
            if cfg is None or cfg.bConfigurationValue == 0:
                device.set_configuration()
                cfg = device.get_active_configuration()
            intf = usb.util.find_descriptor(cfg, bInterfaceNumber=self.interface_number)
            if intf is None:
                raise DeviceError(f"USB unit has no interface {self.interface_number}")
            if (intf.bInterfaceClass, intf.bInterfaceSubClass) != (INTERFACE_CLASS,
                                                                   INTERFACE_SUBCLASS):
                raise DeviceError(
                    f"interface {self.interface_number} has class/subclass "
                    f"0x{intf.bInterfaceClass:02X}/0x{intf.bInterfaceSubClass:02X}, not the open "
                    f"time-tagger protocol's 0x{INTERFACE_CLASS:02X}/0x{INTERFACE_SUBCLASS:02X}")
            try:
                if device.is_kernel_driver_active(self.interface_number):
                    device.detach_kernel_driver(self.interface_number)
            except (NotImplementedError, usb.core.USBError):
                pass
            usb.util.claim_interface(device, self.interface_number)
            ep = usb.util.find_descriptor(intf, bEndpointAddress=EP_RECORDS)
            if ep is None or usb.util.endpoint_type(ep.bmAttributes) != usb.util.ENDPOINT_TYPE_BULK:
                raise DeviceError(f"interface {self.interface_number} lacks the bulk IN endpoint "
                                  f"0x{EP_RECORDS:02X}")
            self.endpoint = ep
            self.packet_size = int(ep.wMaxPacketSize) & 0x7FF
            self.info = self._get_info()
        except BaseException:
            usb.util.dispose_resources(device)
            raise

    @classmethod
    def open(cls, vid: int = DEFAULT_VID, pid: int = DEFAULT_PID, *, serial=None, backend=None,
             index: int = 0, **kwargs) -> OpenTagger:
        """Find a unit by vendor/product id (and serial number) and open it.

        Parameters
        ----------
        vid, pid : int
        serial : str, optional
            Serial-number string to match.
        backend : usb.backend.IBackend, optional
            Any pyusb backend (default: :func:`find_libusb_backend`).
        index : int
            Which of several matching units.
        """
        devices = find_taggers(vid, pid, backend=backend)
        if serial is not None:
            devices = [d for d in devices if d.serial_number == serial]
        if len(devices) <= index:
            what = f"{vid:04x}:{pid:04x}" + ("" if serial is None else f" serial {serial!r}")
            raise DeviceError(f"no USB time tagger {what} found ({len(devices)} matching)")
        return cls(devices[index], **kwargs)

    # -- control requests ---------------------------------------------------------------------
    def _ctrl_in(self, request, value, length):
        return self._ctrl(RT_IN, request, value, length)

    def _ctrl(self, rt, request, value, data_or_length):
        import usb.core

        try:
            return self.device.ctrl_transfer(rt, request, value, self.interface_number,
                                             data_or_length, self.timeout_ms)
        except usb.core.USBError as exc:
            code = _errno_of(exc)
            if code in (_errno.ENODEV, _errno.ENOENT):
                raise DeviceDisconnectedError(f"USB unit disconnected: {exc}") from exc
            if code == _errno.EPIPE:
                raise DeviceError(f"the unit rejected vendor request 0x{request:02X} "
                                  f"(value 0x{value:04X}): control stall") from exc
            raise

    def _get_info(self) -> DeviceInfo:
        info = DeviceInfo.unpack(self._ctrl_in(REQ_GET_INFO, 0, INFO_SIZE))
        if info.protocol_version != PROTOCOL_VERSION:
            raise DeviceError(f"unit speaks protocol version {info.protocol_version}; this host "
                              f"speaks {PROTOCOL_VERSION}")
        record_format(info.rectype)  # validate
        return info

    @property
    def record_format(self) -> RecordFormat:
        return self.info.record_format

    @property
    def resolution(self) -> float:
        return self.info.resolution

    @property
    def global_resolution(self) -> float:
        return self.info.global_resolution

    def status(self) -> DeviceStatus:
        return DeviceStatus.unpack(self._ctrl_in(REQ_GET_STATUS, 0, STATUS_SIZE))

    def set_param(self, param: int, value: int):
        self._ctrl(RT_OUT, REQ_SET_PARAM, int(param), struct.pack("<q", int(value)))

    def get_param(self, param: int) -> int:
        return struct.unpack("<q", bytes(self._ctrl_in(REQ_GET_PARAM, int(param), 8)))[0]

    def configure(self, *, binning=None, channels=None, markers=None, flush_us=None):
        """Set acquisition parameters (None leaves one unchanged); re-reads :attr:`info`.

        Parameters
        ----------
        binning : int, optional
            dtime binning: resolution = base × 2**binning.
        channels : sequence of int, optional
            Photon channels to enable.
        markers : sequence of int, optional
            Marker inputs (1..4) to enable.
        flush_us : int, optional
            Longest time the unit holds a partly filled packet (microseconds).
        """
        if binning is not None:
            self.set_param(PARAM_BINNING, int(binning))
        if channels is not None:
            self.set_param(PARAM_CHANNEL_ENABLE, sum(1 << int(c) for c in channels))
        if markers is not None:
            self.set_param(PARAM_MARKER_ENABLE, sum(1 << (int(m) - 1) for m in markers))
        if flush_us is not None:
            self.set_param(PARAM_FLUSH_US, int(flush_us))
        self.info = self._get_info()
        return self.info

    def start(self):
        self._ctrl(RT_OUT, REQ_START, 0, None)

    def stop(self):
        self._ctrl(RT_OUT, REQ_STOP, 0, None)

    def clear(self):
        """Clear the error flags and empty the FIFO (between acquisitions)."""
        self._ctrl(RT_OUT, REQ_CLEAR, 0, None)

    def stream(self, *, transfer_size=None, n_buffers: int = 16, timeout_ms: int = 100):
        """A :class:`RecordStream` (use as a context manager).

        Parameters
        ----------
        transfer_size : int, optional
            Bytes per bulk read, a multiple of :attr:`packet_size` (default 128 packets).
        n_buffers : int
            Buffers in the pool.
        timeout_ms : int
            Bulk read timeout (a timeout means "no data yet"); keep it well above the unit's
            flush interval (10 ms by default).
        """
        if transfer_size is None:
            transfer_size = 128 * self.packet_size
        return RecordStream(self, transfer_size=transfer_size, n_buffers=n_buffers,
                            timeout_ms=timeout_ms)

    def close(self):
        import usb.util

        try:
            usb.util.release_interface(self.device, self.interface_number)
        except Exception:  # noqa: BLE001 - the unit may be gone
            pass
        usb.util.dispose_resources(self.device)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RecordStream:
    """START the unit, stream its records, STOP and drain it.

    Iterate :meth:`chunks`; call :meth:`stop` when done (the iteration then goes on through
    the drain and ends when everything the unit sent has arrived).

    Attributes
    ----------
    stats : StreamStats
    final_status : DeviceStatus or None
        Status after the drain.
    """

    def __init__(self, tagger: OpenTagger, *, transfer_size: int, n_buffers: int,
                 timeout_ms: int):
        self.tagger = tagger
        self.reader = BulkReader(tagger.device, tagger.endpoint, transfer_size=transfer_size,
                                 n_buffers=n_buffers, timeout_ms=timeout_ms,
                                 on_stall=self._on_stall)
        self._stopping = False
        self._stop_time = None
        self.final_status = None
        self.drain_timeout = 5.0

    @property
    def stats(self):
        return self.reader.stats

    @property
    def record_format(self):
        return self.tagger.record_format

    def _on_stall(self, reader):
        st = self.tagger.status()
        if st.overflow:
            raise DeviceOverflowError(
                f"the unit's FIFO overflowed: {st.dropped} record(s) lost after "
                f"{reader.stats.bytes_received} bytes (all of them delivered); the unit stopped",
                bytes_received=reader.stats.bytes_received)

    def __enter__(self):
        self.tagger.stop()  # harmless when idle; ends a run an earlier session left going
        self.tagger.clear()
        self.reader.start()
        try:
            self.tagger.start()
        except BaseException:
            self.reader.close()
            raise
        return self

    def stop(self):
        """Send STOP; :meth:`chunks` then drains the unit and ends."""
        if not self._stopping:
            self._stopping = True
            self._stop_time = time.perf_counter()
            self.tagger.stop()

    def _drained(self) -> bool:
        st = self.tagger.status()
        if st.running or st.fifo_level:
            return False
        if self.reader.stats.bytes_received >= st.bytes_sent:
            self.final_status = st
            return True
        return False

    def chunks(self, poll: float = 0.05):
        """Yield received bytes (memoryviews, valid until the next step; empty when nothing
        arrived within ``poll`` seconds) until the stream has been stopped and drained.

        Raises
        ------
        StreamEndedError
            A fault (disconnect, overflow), after every byte received before it.
        """
        while True:
            chunk = self.reader.get(timeout=poll)
            if chunk is END:
                return
            if chunk is None:
                if self._stopping:
                    if self._drained():
                        # the unit has sent everything: stop the reader, hand on what it holds
                        self.reader.request_stop()
                        self.reader.join()
                        while True:
                            chunk = self.reader.get(timeout=1.0)
                            if chunk is END or chunk is None:
                                return
                            yield chunk
                    if time.perf_counter() - self._stop_time > self.drain_timeout:
                        raise DeviceError(f"the unit did not drain within {self.drain_timeout} s "
                                          "after STOP")
                yield memoryview(b"")
                continue
            yield chunk

    def verify(self):
        """Check that every byte the unit sent was received (after the drain)."""
        st = self.final_status
        if st is None:
            raise DeviceError("RecordStream.verify: the stream has not been drained")
        got = self.reader.stats.bytes_received
        if got != st.bytes_sent or st.bytes_sent != 4 * st.records:
            raise DeviceError(f"byte count mismatch: the unit produced {st.records} records and "
                              f"sent {st.bytes_sent} bytes; {got} bytes were received")

    def __exit__(self, *exc):
        self.reader.close()
        if not self._stopping:
            try:
                self.tagger.stop()
            except Exception:  # noqa: BLE001 - the unit may be gone
                pass
