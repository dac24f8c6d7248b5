"""Streaming transport: a reader thread fills preallocated buffers, a bounded queue hands them on.

:class:`ChunkReader` is the machinery shared by the pyusb bulk transport (:class:`BulkReader`)
and the vendor-library adapter. The reader thread takes a free buffer from the pool, fills
it, and queues it; the consumer takes filled buffers in order and gives each back when it asks
for the next one. A slow consumer therefore stalls the reader (the unit's FIFO then fills and
reports an overflow) instead of growing memory. A fault is queued after the data received
before it, so the consumer sees every byte first and the error last.
"""

from __future__ import annotations

import array
import errno as _errno
import queue
import threading
import time

from ._errors import DeviceDisconnectedError, DeviceError, DeviceOverflowError, StreamEndedError

__all__ = ["ChunkReader", "BulkReader", "StreamStats", "find_libusb_backend", "END"]


class _End:
    def __repr__(self):
        return "END"


END = _End()
"""Returned by :meth:`ChunkReader.get` once the stream has ended normally."""


class NoData(Exception):
    """Raised by a reader's ``_fill`` when a read brought nothing yet (a timeout)."""


class StreamStats:
    """Counters of a stream (updated by the reader thread).

    Attributes
    ----------
    bytes_received : int
        Bytes read from the unit.
    transfers : int
        Reads that brought data.
    short_transfers : int
        Reads that brought less than a full buffer (the unit flushed).
    zero_length : int
        Zero-length reads.
    timeouts : int
        Reads that timed out ("no data yet").
    stalls : int
        Endpoint stalls cleared.
    started, elapsed : float
        Start time (``time.perf_counter``) and seconds streamed.
    """

    def __init__(self):
        self.bytes_received = 0
        self.transfers = 0
        self.short_transfers = 0
        self.zero_length = 0
        self.timeouts = 0
        self.stalls = 0
        self.started = time.perf_counter()
        self.stopped = None

    @property
    def elapsed(self) -> float:
        end = self.stopped if self.stopped is not None else time.perf_counter()
        return end - self.started

    def as_dict(self) -> dict:
        keys = ("bytes_received", "transfers", "short_transfers", "zero_length", "timeouts",
                "stalls")
        d = {k: getattr(self, k) for k in keys}
        d["elapsed_s"] = self.elapsed
        return d


class ChunkReader:
    """Reader thread + buffer pool + bounded queue.

    Subclasses implement ``_make_buffer()`` and ``_fill(buffer) -> int`` (bytes read; raise
    :class:`NoData` on a timeout, a :class:`StreamEndedError` to end the stream).

    Parameters
    ----------
    n_buffers : int
        Buffers in the pool (and capacity of the queue).
    name : str
        Thread name.
    """

    def __init__(self, n_buffers: int = 16, name: str = "nlosjax-reader"):
        if int(n_buffers) < 2:
            raise ValueError(f"n_buffers: expected >= 2, got {n_buffers}")
        self.n_buffers = int(n_buffers)
        self.stats = StreamStats()
        self._buffers = None
        self._views = None
        self._free: queue.Queue = queue.Queue()
        self._filled: queue.Queue = queue.Queue(maxsize=self.n_buffers + 1)
        self._stop = threading.Event()
        self._thread = None
        self._held = None
        self._ended = False
        self._name = name

    # -- subclass hooks ---------------------------------------------------------------------
    def _make_buffer(self):
        raise NotImplementedError

    def _fill(self, buffer) -> int:
        raise NotImplementedError

    # -- thread -------------------------------------------------------------------------------
    def start(self):
        """Allocate the buffers and start the reader thread."""
        if self._thread is not None:
            return
        self._buffers = [self._make_buffer() for _ in range(self.n_buffers)]
        self._views = [memoryview(b).cast("B") for b in self._buffers]
        for i in range(self.n_buffers):
            self._free.put(i)
        self.stats = StreamStats()
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def _run(self):
        try:
            while not self._stop.is_set():
                try:
                    idx = self._free.get(timeout=0.05)
                except queue.Empty:
                    continue
                try:
                    n = self._fill(self._buffers[idx])
                except NoData:
                    self._free.put(idx)
                    continue
                except BaseException as exc:  # noqa: BLE001 - handed to the consumer
                    self._free.put(idx)
                    self._filled.put(("error", exc))
                    return
                if n > 0:
                    self.stats.bytes_received += n
                    self.stats.transfers += 1
                    if n < len(self._views[idx]):
                        self.stats.short_transfers += 1
                    self._filled.put(("data", idx, n))
                else:
                    self.stats.zero_length += 1
                    self._free.put(idx)
            self._filled.put(("end",))
        finally:
            self.stats.stopped = time.perf_counter()

    def request_stop(self):
        """Ask the reader thread to end after its current read (non-blocking)."""
        self._stop.set()

    def join(self, timeout=5.0):
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- consumer -----------------------------------------------------------------------------
    def get(self, timeout: float | None = None):
        """The next chunk of received bytes.

        Returns
        -------
        memoryview, None or END
            The bytes of the next filled buffer (valid until the next call), None when
            nothing arrived within ``timeout`` seconds, :data:`END` once the stream ended.

        Raises
        ------
        StreamEndedError, DeviceError
            The reader's fault, after every chunk received before it was returned.
        """
        if self._held is not None:
            self._free.put(self._held)
            self._held = None
        if self._ended:
            return END
        try:
            item = self._filled.get(timeout=timeout)
        except queue.Empty:
            return None
        kind = item[0]
        if kind == "data":
            _, idx, n = item
            self._held = idx
            return self._views[idx][:n]
        self._ended = True
        if kind == "error":
            raise item[1]
        return END

    def close(self):
        """Stop the thread and drop whatever was not consumed."""
        self.request_stop()
        self.join()
        if self._held is not None:
            self._free.put(self._held)
            self._held = None


def _errno_of(exc) -> int | None:
    code = getattr(exc, "errno", None)
    if code is None:
        code = {-4: _errno.ENODEV, -7: _errno.ETIMEDOUT, -8: _errno.EOVERFLOW,
                -9: _errno.EPIPE, -1: _errno.EIO}.get(getattr(exc, "backend_error_code", None))
    return code


class BulkReader(ChunkReader):
    """Stream a bulk IN endpoint through pyusb into preallocated buffers.

    Parameters
    ----------
    device : usb.core.Device
        Configured, with the endpoint's interface claimed.
    endpoint : usb.core.Endpoint
        The bulk IN endpoint.
    transfer_size : int
        Bytes per read: a multiple of the endpoint's ``wMaxPacketSize`` (a partial packet at
        the end of a buffer would make the unit's next packet overflow it).
    n_buffers : int
        Buffers in the pool.
    timeout_ms : int
        Read timeout; a timeout means "no data yet".
    on_stall : callable, optional
        ``on_stall(reader)`` when the endpoint stalls; may raise a :class:`StreamEndedError`
        to end the stream (e.g. the unit reports a FIFO overflow). By default, and when it
        returns, the halt is cleared and streaming goes on.
    """

    def __init__(self, device, endpoint, *, transfer_size: int, n_buffers: int = 16,
                 timeout_ms: int = 100, on_stall=None):
        super().__init__(n_buffers, name="nlosjax-usb-reader")
        packet = int(endpoint.wMaxPacketSize) & 0x7FF
        transfer_size = int(transfer_size)
        if packet <= 0 or transfer_size <= 0 or transfer_size % packet:
            raise ValueError(f"transfer_size: expected a positive multiple of the endpoint's "
                             f"packet size {packet} bytes, got {transfer_size}")
        self.device = device
        self.endpoint = endpoint
        self.address = int(endpoint.bEndpointAddress)
        self.packet_size = packet
        self.transfer_size = transfer_size
        self.timeout_ms = int(timeout_ms)
        self.on_stall = on_stall

    def _make_buffer(self):
        return array.array("B", bytes(self.transfer_size))

    def _fill(self, buffer) -> int:
        import usb.core

        try:
            return int(self.device.read(self.address, buffer, self.timeout_ms))
        except usb.core.USBTimeoutError:
            self.stats.timeouts += 1
            raise NoData from None
        except usb.core.USBError as exc:
            code = _errno_of(exc)
            got = self.stats.bytes_received
            if code == _errno.EPIPE:
                self.stats.stalls += 1
                if self.on_stall is not None:
                    self.on_stall(self)
                try:
                    self.device.clear_halt(self.address)
                except usb.core.USBError as exc2:
                    if _errno_of(exc2) in (_errno.ENODEV, _errno.ENOENT):
                        raise DeviceDisconnectedError(
                            f"USB unit disconnected while clearing a stall on endpoint "
                            f"0x{self.address:02X}, after {got} bytes (all delivered)",
                            bytes_received=got) from exc2
                    raise
                raise NoData from None
            if code in (_errno.ENODEV, _errno.ENOENT, _errno.ESHUTDOWN):
                raise DeviceDisconnectedError(
                    f"USB unit disconnected (unplugged or reset) after {got} bytes, all of them "
                    f"delivered: {exc}", bytes_received=got) from exc
            if code == _errno.EOVERFLOW:
                raise DeviceOverflowError(
                    f"USB overflow on endpoint 0x{self.address:02X}: the unit sent more than the "
                    f"{self.transfer_size}-byte buffer (data lost) after {got} bytes, all of them "
                    f"delivered", bytes_received=got) from exc
            raise StreamEndedError(f"USB error on endpoint 0x{self.address:02X} after {got} "
                                   f"bytes (all delivered): {exc}", bytes_received=got,
                                   errno_code=code) from exc


def find_libusb_backend():
    """A pyusb libusb-1.0 backend: the system's libusb, else the ``libusb-package`` wheel's.

    Returns
    -------
    usb.backend.IBackend or None
        None when neither is available (install ``libusb-package`` or the system libusb).
    """
    import usb.backend.libusb1 as libusb1

    backend = libusb1.get_backend()
    if backend is not None:
        return backend
    try:
        import libusb_package
    except ImportError:
        return None
    return libusb_package.get_libusb1_backend()


def require_backend(backend=None):
    """``backend`` if given, else :func:`find_libusb_backend`, else a clear error."""
    if backend is not None:
        return backend
    backend = find_libusb_backend()
    if backend is None:
        raise DeviceError("no libusb found: install the system libusb-1.0 or "
                          "`pip install libusb-package`, or pass a pyusb backend")
    return backend
