"""Acquisition: a record source through the decoder into a Histogrammer, with a live view.

A *source* is anything with ``record_format``, ``resolution``, ``global_resolution`` and a
``stream()`` context manager whose ``chunks(poll)`` yields received bytes and ends after
``stop()`` once drained: :class:`~nlosjax.device.OpenTagger` (pyusb),
:class:`~nlosjax.device.VendorTagger` (a vendor library), :class:`PtuSource` (a recorded file).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ._errors import AcquisitionError, CorruptRecordError, DeviceError
from ._histogram import Histogrammer, LiveView
from ._ptu import PtuFile, PtuWriter
from ._records import RecordDecoder, RecordFormat

__all__ = ["acquire", "AcquisitionResult", "PtuSource"]


@dataclasses.dataclass
class AcquisitionResult:
    """What an acquisition produced.

    Attributes
    ----------
    counts : (n_points, n_bins) int64
        The histograms.
    histogrammer : Histogrammer
    record_format : RecordFormat
    resolution, global_resolution : float
        dtime and nsync units (s).
    complete : bool
        Every point of the scan was acquired, and the stream ended cleanly.
    n_complete, n_total : int
        Points acquired and points asked for.
    n_bytes, n_records, n_photons, n_markers, n_overflows, n_corrupt : int
        Stream and decoder counters (``n_photons``: decoded photons; the histograms hold
        ``histogrammer.n_photons_kept``).
    stream_stats : dict
        Transport counters (timeouts, stalls, transfers, ...).
    elapsed_s : float
    error : Exception or None
        The fault that ended the acquisition.
    """

    counts: np.ndarray
    histogrammer: Histogrammer
    record_format: RecordFormat
    resolution: float
    global_resolution: float
    complete: bool
    n_complete: int
    n_total: int
    n_bytes: int
    n_records: int
    n_photons: int
    n_markers: int
    n_overflows: int
    n_corrupt: int
    stream_stats: dict
    elapsed_s: float
    error: Exception | None = None

    def time_axis_params(self):
        """``(t0, bin_width, n_bins)`` in metres of optical path."""
        return self.histogrammer.time_axis_params(self.resolution)

    def to_measurement(self, scan, meta=None):
        """The histograms as a :class:`nlosjax.Measurement` for ``scan`` (imports JAX)."""
        info = {"record_format": self.record_format.name, "complete": str(self.complete),
                "points_acquired": f"{self.n_complete}/{self.n_total}",
                "photons": str(self.histogrammer.n_photons_kept)}
        if self.error is not None:
            info["error"] = f"{type(self.error).__name__}: {self.error}"
        info.update(meta or {})
        return self.histogrammer.to_measurement(scan, self.resolution, info, counts=self.counts)


class _FileStream:
    def __init__(self, ptu: PtuFile, chunk_bytes: int):
        self._ptu = ptu
        self._chunk = chunk_bytes
        self._stopped = False
        self.stats = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def stop(self):
        self._stopped = True

    def chunks(self, poll=0.0):
        for c in self._ptu.chunks(self._chunk):
            if self._stopped:
                return
            yield c


class PtuSource:
    """A recorded PTU file replayed as a record source (to histogram it like a live unit).

    Parameters
    ----------
    path : path-like
    chunk_bytes : int
        Bytes per chunk.
    """

    def __init__(self, path, *, chunk_bytes: int = 1 << 20):
        self.file = PtuFile(path)
        self.chunk_bytes = int(chunk_bytes)
        self.record_format = self.file.record_format
        self.resolution = self.file.resolution
        self.global_resolution = self.file.global_resolution

    def stream(self, **_):
        return _FileStream(self.file, self.chunk_bytes)

    def close(self):
        self.file.close()


def acquire(source, histogrammer: Histogrammer, *, live: LiveView | None = None, progress=None,
            max_seconds: float | None = None, record_to=None, on_corrupt: str = "raise",
            poll: float = 0.05, stream_options=None) -> AcquisitionResult:
    """Acquire histograms from a record source until the scan is complete.

    The source is started, its bytes are decoded and histogrammed as they arrive (the
    ``live`` view refreshed), and once every point is complete (or after ``max_seconds``) the
    source is stopped and drained. A fault (unplug, overflow, corrupt record, any
    :class:`DeviceError` while streaming) ends the acquisition with :class:`AcquisitionError`
    *after* every event received before it has been histogrammed; its ``result`` holds them.
    Errors starting the source (e.g. the unit rejects START) propagate as they are.

    Parameters
    ----------
    source : OpenTagger, VendorTagger, PtuSource, ...
        See the module notes.
    histogrammer : Histogrammer
    live : LiveView, optional
        Updated after each chunk.
    progress : callable, optional
        ``progress(n_complete, n_total)`` after each chunk.
    max_seconds : float, optional
        Stop after this long even if the scan is not complete.
    record_to : path-like, optional
        Also write the raw records to this PTU file (kept on a fault too).
    on_corrupt : {"raise", "skip"}
        Decoder policy (see :class:`RecordDecoder`).
    poll : float
        Seconds to wait for data before the loop checks time and the live view.
    stream_options : dict, optional
        Passed to ``source.stream()`` (e.g. ``transfer_size``, ``n_buffers``, ``timeout_ms``).

    Returns
    -------
    AcquisitionResult
    """
    fmt = source.record_format
    if not fmt.is_t3:
        raise ValueError(f"acquire: {fmt.name} records are T2 (absolute time tags, no delay "
                         "from the sync); histograms need a T3 record format")
    dec = RecordDecoder(fmt, on_corrupt=on_corrupt)
    writer = None
    if record_to is not None:
        writer = PtuWriter(record_to, fmt, resolution=source.resolution,
                           global_resolution=source.global_resolution,
                           tags={"CreatorSW_Name": "nlosjax acquire"})
    t_start = time.perf_counter()
    error = None
    stats = {}
    stopping = False
    n_bytes = 0
    try:
        with source.stream(**(stream_options or {})) as stream:
            try:
                for chunk in stream.chunks(poll):
                    if len(chunk):
                        n_bytes += len(chunk)
                        if writer is not None:
                            writer.write(chunk)
                        histogrammer.add(dec.feed(chunk))
                    if live is not None:
                        live.update()
                    if progress is not None:
                        progress(histogrammer.n_complete, histogrammer.n_total)
                    if not stopping and (histogrammer.done or (
                            max_seconds is not None
                            and time.perf_counter() - t_start > max_seconds)):
                        stream.stop()
                        stopping = True
                if hasattr(stream, "verify") and getattr(stream, "final_status", None):
                    stream.verify()
                histogrammer.add(dec.finish())
            except CorruptRecordError as exc:
                if exc.events is not None:
                    histogrammer.add(exc.events)
                error = exc
            except DeviceError as exc:  # disconnect, overflow, a unit that does not drain...
                error = exc
            finally:
                if getattr(stream, "stats", None) is not None:
                    stats = stream.stats.as_dict()
    finally:
        if writer is not None:
            writer.close(drop_partial=True)
    if live is not None:
        live.update(force=True)
    counts, n_complete = histogrammer.snapshot()
    result = AcquisitionResult(
        counts=counts, histogrammer=histogrammer, record_format=fmt,
        resolution=float(source.resolution), global_resolution=float(source.global_resolution),
        complete=error is None and histogrammer.done, n_complete=n_complete,
        n_total=histogrammer.n_total, n_bytes=n_bytes, n_records=dec.n_records,
        n_photons=dec.n_photons, n_markers=dec.n_markers, n_overflows=dec.n_overflows,
        n_corrupt=dec.n_corrupt, stream_stats=stats,
        elapsed_s=time.perf_counter() - t_start, error=error)
    if error is not None:
        tail = n_bytes - 4 * dec.n_records - (0 if dec._pending is None else
                                              4 * dec._pending.size)
        extra = f"; {tail} byte(s) of an incomplete record dropped" if tail > 0 else ""
        raise AcquisitionError(
            f"acquisition ended by {type(error).__name__}: {error}. Kept: "
            f"{histogrammer.n_photons_kept} photons in {n_complete}/{histogrammer.n_total} "
            f"complete points from {n_bytes} bytes received{extra} (see .result)", result
        ) from error
    return result
