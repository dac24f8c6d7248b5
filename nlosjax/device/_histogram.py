"""Events to per-scan-point TCSPC histograms, readable while they fill.

A *clock* splits the event stream into scan points (the pairs of a :class:`nlosjax.Scan`, in
acquisition order): marker events from the scanner (a pixel clock, or a line clock with a
fixed pixel dwell) or a fixed dwell. Each photon's ``dtime`` (T3) becomes a time bin:
``k = (dtime - offset - shift[p]) // binning``; with ``shift`` from
:func:`rectification_shifts` the bins are rectified path lengths (the laser-to-wall and
wall-to-detector legs removed). Bin ``k`` covers the optical path
``[(offset + k·binning)·c·resolution, (offset + (k+1)·binning)·c·resolution)`` metres.

Everything here is integer numpy; the counts become floats only in :meth:`to_measurement`
(JAX is imported there, never at import time).
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

from ._records import Events

__all__ = [
    "C",
    "MarkerClock",
    "LineClock",
    "DwellClock",
    "Histogrammer",
    "LiveView",
    "rectification_shifts",
]

C = 299_792_458.0  # m/s


@dataclasses.dataclass(frozen=True)
class MarkerClock:
    """Scan points delimited by marker events (a scanner's pixel clock).

    A marker event whose bits meet ``start`` starts the next point (and ends the current one);
    one meeting only ``end`` ends the current point without starting another (e.g. a line or
    frame clock at the end of a scan; photons until the next start are dropped). Photons before
    the first start marker are dropped.

    Parameters
    ----------
    start : int
        Marker bit mask of the pixel clock (default 1: marker input 1).
    end : int
        Marker bit mask that ends the current point (default 0: none).
    """

    start: int = 1
    end: int = 0

    def __post_init__(self):
        if not 0 < int(self.start) < 16 or not 0 <= int(self.end) < 16:
            raise ValueError(f"MarkerClock: start must be a non-zero 4-bit mask and end a 4-bit "
                             f"mask, got start={self.start}, end={self.end}")


@dataclasses.dataclass(frozen=True)
class LineClock:
    """Scan points from a line clock and a fixed point dwell.

    A marker event meeting ``line`` starts a line; point ``j`` of the line spans nsync
    ``[t_line + delay + j·dwell, t_line + delay + (j+1)·dwell)``.

    Parameters
    ----------
    points_per_line : int
    dwell : int
        Point dwell in nsync units (sync periods for T3).
    line : int
        Marker bit mask of the line clock (default 2).
    delay : int
        nsync units from the line marker to the start of the first point.
    """

    points_per_line: int
    dwell: int
    line: int = 2
    delay: int = 0

    def __post_init__(self):
        if int(self.points_per_line) < 1 or int(self.dwell) < 1 or int(self.delay) < 0:
            raise ValueError("LineClock: points_per_line and dwell must be >= 1, delay >= 0")
        if not 0 < int(self.line) < 16:
            raise ValueError(f"LineClock.line: expected a non-zero 4-bit mask, got {self.line}")


@dataclasses.dataclass(frozen=True)
class DwellClock:
    """Scan points of a fixed dwell, back to back.

    Point ``p`` spans nsync ``[t0 + p·dwell, t0 + (p+1)·dwell)``, with ``t0 = start``, or the
    nsync of the first marker meeting ``start_marker``, or that of the first event.

    Parameters
    ----------
    dwell : int
        nsync units per point.
    start : int, optional
        nsync of the start of point 0.
    start_marker : int
        Marker bit mask whose first event starts point 0 (when ``start`` is None; 0: the first
        event of the stream starts it).
    """

    dwell: int
    start: int | None = None
    start_marker: int = 0

    def __post_init__(self):
        if int(self.dwell) < 1:
            raise ValueError(f"DwellClock.dwell: expected >= 1 nsync units, got {self.dwell}")
        if not 0 <= int(self.start_marker) < 16:
            raise ValueError("DwellClock.start_marker: expected a 4-bit mask")


class _MarkerSegmenter:
    def __init__(self, clock: MarkerClock):
        self.start, self.end = int(clock.start), int(clock.end)
        self.n_starts = 0
        self.open = False

    def assign(self, ev: Events):
        n = len(ev)
        m = ev.marker
        is_start = (m & self.start) != 0
        is_end = ((m & self.end) != 0) & ~is_start
        ctrl = is_start | is_end
        c = self.n_starts + np.cumsum(is_start, dtype=np.int64)
        last = np.maximum.accumulate(np.where(ctrl, np.arange(n), -1))
        open_ = np.where(last >= 0, is_start[np.maximum(last, 0)], self.open)
        point = np.where(open_ & (c >= 1), c - 1, -1)
        if n:
            self.n_starts = int(c[-1])
            if last[-1] >= 0:
                self.open = bool(is_start[last[-1]])
        return point

    @property
    def completed(self) -> int:
        return self.n_starts - (1 if self.open else 0)


class _LineSegmenter:
    def __init__(self, clock: LineClock):
        self.mask = int(clock.line)
        self.ppl, self.dwell, self.delay = int(clock.points_per_line), int(clock.dwell), int(
            clock.delay)
        self.n_lines = 0
        self.t_line = 0
        self.t_max = None

    def assign(self, ev: Events):
        n = len(ev)
        is_line = (ev.marker & self.mask) != 0
        L = self.n_lines + np.cumsum(is_line, dtype=np.int64) - 1
        last = np.maximum.accumulate(np.where(is_line, np.arange(n), -1))
        t_line = np.where(last >= 0, ev.nsync[np.maximum(last, 0)], self.t_line)
        rel = ev.nsync - t_line - self.delay
        pix = rel // self.dwell
        valid = (L >= 0) & (rel >= 0) & (pix < self.ppl)
        point = np.where(valid, L * self.ppl + pix, -1)
        if n:
            self.n_lines = int(L[-1]) + 1
            self.t_line = int(t_line[-1])
            tm = int(ev.nsync.max())
            self.t_max = tm if self.t_max is None else max(self.t_max, tm)
        return point

    @property
    def completed(self) -> int:
        if self.n_lines == 0 or self.t_max is None:
            return 0
        j = (self.t_max - self.t_line - self.delay) // self.dwell
        return (self.n_lines - 1) * self.ppl + int(min(max(j, 0), self.ppl))


class _DwellSegmenter:
    def __init__(self, clock: DwellClock):
        self.dwell = int(clock.dwell)
        self.t0 = None if clock.start is None else int(clock.start)
        self.start_marker = int(clock.start_marker)
        self.t_max = None

    def assign(self, ev: Events):
        n = len(ev)
        point = np.full(n, -1, np.int64)
        first = 0
        if self.t0 is None:
            if not n:
                return point
            if self.start_marker:
                hits = np.flatnonzero(ev.marker & self.start_marker)
                if not hits.size:
                    return point
                first = int(hits[0])
            self.t0 = int(ev.nsync[first])
        rel = ev.nsync[first:] - self.t0
        point[first:] = np.where(rel >= 0, rel // self.dwell, -1)
        if n > first:
            tm = int(ev.nsync[first:].max())
            self.t_max = tm if self.t_max is None else max(self.t_max, tm)
        return point

    @property
    def completed(self) -> int:
        if self.t0 is None or self.t_max is None:
            return 0
        return max(0, (self.t_max - self.t0) // self.dwell)


def _segmenter(clock):
    if isinstance(clock, MarkerClock):
        return _MarkerSegmenter(clock)
    if isinstance(clock, LineClock):
        return _LineSegmenter(clock)
    if isinstance(clock, DwellClock):
        return _DwellSegmenter(clock)
    raise ValueError(f"Histogrammer.clock: expected a MarkerClock, LineClock or DwellClock, got "
                     f"{type(clock).__name__}")


def rectification_shifts(lasers, sensors, resolution, *, laser_origin=None, sensor_origin=None,
                         delay=0.0) -> np.ndarray:
    """Per-pair dtime shifts that rectify the histograms (remove the legs to the wall).

    Parameters
    ----------
    lasers, sensors : (n_pairs, 3) arrays
        Laser and sensor points on the wall (m), e.g. ``scan.lasers``, ``scan.sensors``.
    resolution : float
        dtime unit (s).
    laser_origin, sensor_origin : (3,) arrays, optional
        Positions (m) of the laser and of the detector (its focusing optics); a leg is
        removed only when its origin is given.
    delay : float
        Further path (m) to remove from every pair: the system's time zero (cables,
        electronics), e.g. calibrated on the direct wall reflection.

    Returns
    -------
    (n_pairs,) int64
        Shift ``round((delay + |l_p − laser_origin| + |s_p − sensor_origin|) / (c·resolution))``
        in dtime units (rounding to the nearest dtime unit: an error of at most half of
        ``c·resolution`` in path).
    """
    lasers = np.asarray(lasers, np.float64)
    sensors = np.asarray(sensors, np.float64)
    if lasers.ndim != 2 or lasers.shape[1] != 3 or sensors.shape != lasers.shape:
        raise ValueError(f"rectification_shifts: lasers and sensors must both be (n_pairs, 3), "
                         f"got {lasers.shape} and {sensors.shape}")
    if not float(resolution) > 0:
        raise ValueError(f"rectification_shifts.resolution: expected seconds > 0, got "
                         f"{resolution!r}")
    d = np.full(lasers.shape[0], float(delay))
    if laser_origin is not None:
        d += np.linalg.norm(lasers - np.asarray(laser_origin, np.float64), axis=-1)
    if sensor_origin is not None:
        d += np.linalg.norm(sensors - np.asarray(sensor_origin, np.float64), axis=-1)
    return np.rint(d / (C * float(resolution))).astype(np.int64)


class Histogrammer:
    """Accumulate T3 photons into per-point histograms ``(n_points, n_bins)``.

    Thread-safe: :meth:`add` may run in an acquisition thread while another thread reads
    :meth:`snapshot` (the live view).

    Parameters
    ----------
    n_points : int
        Scan points (the Scan's ``n_pairs``).
    n_bins : int
        Time bins per histogram.
    clock : MarkerClock, LineClock or DwellClock
        How the stream is split into points (default: ``MarkerClock()``, pixel clock on
        marker 1).
    binning : int
        dtime units per time bin.
    offset : int
        dtime of the start of bin 0 (dtime units).
    channels : sequence of int, optional
        Photon channels to keep (default: all).
    shifts : (n_points,) int array, optional
        Per-point dtime shifts (see :func:`rectification_shifts`), indexed by pair.
    order : (n_points,) int array, optional
        Pair index of each acquired point (a permutation), e.g. for serpentine rasters; by
        default point ``i`` fills pair ``i``.
    frames : int
        Repeated scans accumulated into the same histograms (point ``n_points`` of the clock is
        pair ``order[0]`` of frame 1, ...).

    Attributes
    ----------
    counts : (n_points, n_bins) int64
        The histograms (read with :meth:`snapshot` while filling).
    n_photons_seen, n_photons_kept : int
        Photons offered to :meth:`add` and photons counted in a bin.
    """

    def __init__(self, n_points, n_bins, *, clock=None, binning=1, offset=0, channels=None,
                 shifts=None, order=None, frames=1):
        self.n_points = int(n_points)
        self.n_bins = int(n_bins)
        self.binning = int(binning)
        self.offset = int(offset)
        self.frames = int(frames)
        if self.n_points < 1 or self.n_bins < 1 or self.binning < 1 or self.frames < 1:
            raise ValueError(f"Histogrammer: n_points, n_bins, binning and frames must be >= 1, "
                             f"got {n_points}, {n_bins}, {binning}, {frames}")
        self.clock = MarkerClock() if clock is None else clock
        self._seg = _segmenter(self.clock)
        self.channels = None if channels is None else np.unique(np.asarray(channels, np.int64))
        self.shifts = None
        if shifts is not None:
            s = np.asarray(shifts)
            if s.shape != (self.n_points,) or s.dtype.kind not in "iu":
                raise ValueError(f"Histogrammer.shifts: expected ({self.n_points},) integer dtime "
                                 f"shifts, got {s.dtype} {s.shape}")
            self.shifts = s.astype(np.int64)
        self.order = None
        if order is not None:
            o = np.asarray(order)
            if (o.shape != (self.n_points,) or o.dtype.kind not in "iu"
                    or not np.array_equal(np.sort(o), np.arange(self.n_points))):
                raise ValueError(f"Histogrammer.order: expected a permutation of "
                                 f"0..{self.n_points - 1}")
            self.order = o.astype(np.int64)
        self.counts = np.zeros((self.n_points, self.n_bins), np.int64)
        self._flat = self.counts.reshape(-1)
        self._lock = threading.Lock()
        self.n_photons_seen = 0
        self.n_photons_kept = 0
        self.n_markers = 0

    @property
    def n_total(self) -> int:
        """Points to acquire: ``n_points × frames``."""
        return self.n_points * self.frames

    @property
    def n_complete(self) -> int:
        """Points (over all frames) whose window has ended."""
        return int(min(self._seg.completed, self.n_total))

    @property
    def done(self) -> bool:
        return self.n_complete >= self.n_total

    def add(self, events: Events) -> int:
        """Histogram a chunk of events (photons and markers, in stream order).

        Returns
        -------
        int
            Photons counted into a bin.
        """
        if not len(events):
            return 0
        with self._lock:
            point = self._seg.assign(events)
            photon = events.marker == 0
            self.n_markers += int(len(events) - np.count_nonzero(photon))
            self.n_photons_seen += int(np.count_nonzero(photon))
            sel = photon & (point >= 0) & (point < self.n_total)
            if self.channels is not None:
                sel &= np.isin(events.channel, self.channels)
            p = point[sel]
            if self.frames > 1:
                p = p % self.n_points
            if self.order is not None:
                p = self.order[p]
            d = events.dtime[sel].astype(np.int64) - self.offset
            if self.shifts is not None:
                d -= self.shifts[p]
            k = d // self.binning
            ok = (k >= 0) & (k < self.n_bins)
            flat = p[ok] * self.n_bins + k[ok]
            if flat.size > 2 * self._flat.size:  # np.add.at is faster below that (numpy 2)
                self._flat += np.bincount(flat, minlength=self._flat.size)
            else:
                np.add.at(self._flat, flat, 1)
            self.n_photons_kept += int(flat.size)
            return int(flat.size)

    def snapshot(self):
        """A consistent copy of the counts while filling.

        Returns
        -------
        counts : (n_points, n_bins) int64
        n_complete : int
        """
        with self._lock:
            return self.counts.copy(), self.n_complete

    def time_axis_params(self, resolution: float) -> tuple[float, float, int]:
        """``(t0, bin_width, n_bins)`` of the histograms in metres of optical path.

        Parameters
        ----------
        resolution : float
            dtime unit (s).
        """
        step = C * float(resolution)
        return self.offset * step, self.binning * step, self.n_bins

    def time_axis(self, resolution: float):
        """The :class:`nlosjax.TimeAxis` of the histograms (imports JAX)."""
        from nlosjax.geometry import TimeAxis

        return TimeAxis(*self.time_axis_params(resolution))

    def to_measurement(self, scan, resolution: float, meta=None, counts=None):
        """A :class:`nlosjax.Measurement` of the current counts (imports JAX).

        Parameters
        ----------
        scan : nlosjax.Scan
            ``scan.n_pairs`` must equal ``n_points``.
        resolution : float
            dtime unit (s).
        meta : dict, optional
            Provenance to store.
        counts : (n_points, n_bins) array, optional
            Counts to use instead of a fresh snapshot.
        """
        from nlosjax.measurement import Measurement

        if counts is None:
            counts, _ = self.snapshot()
        if scan.n_pairs != self.n_points:
            raise ValueError(f"to_measurement: the scan has {scan.n_pairs} pairs, the histograms "
                             f"{self.n_points} points")
        info = {"source": "nlosjax.device", "resolution_s": repr(float(resolution)),
                "binning": str(self.binning), "offset_dtime": str(self.offset),
                "rectified": str(self.shifts is not None), "frames": str(self.frames)}
        info.update(meta or {})
        return Measurement(scan, self.time_axis(resolution), np.asarray(counts, np.float64),
                           info)


class LiveView:
    """Read a :class:`Histogrammer` while it fills.

    :meth:`counts` may be called from any thread. :meth:`update` (called by
    :func:`~nlosjax.device.acquire` after each chunk) refreshes the reconstruction every
    ``every`` completed points.

    Parameters
    ----------
    histogrammer : Histogrammer
    every : int, optional
        Completed points between refreshes (None: only when :meth:`update` is forced).
    reconstruct : callable, optional
        ``reconstruct(x) -> result``; ``x`` is a :class:`nlosjax.Measurement` when ``scan``
        and ``resolution`` are given, else the ``(n_points, n_bins)`` counts.
    scan : nlosjax.Scan, optional
    resolution : float, optional
        dtime unit (s).
    on_update : callable, optional
        ``on_update(view)`` after each refresh (e.g. redraw a plot).

    Attributes
    ----------
    reconstruction : object
        The latest result of ``reconstruct`` (None before the first refresh).
    n_refreshes : int
    points_at_refresh : int
        Completed points when the latest reconstruction was made.
    """

    def __init__(self, histogrammer: Histogrammer, *, every=None, reconstruct=None, scan=None,
                 resolution=None, on_update=None):
        if every is not None and int(every) < 1:
            raise ValueError(f"LiveView.every: expected >= 1 points, got {every}")
        self.histogrammer = histogrammer
        self.every = None if every is None else int(every)
        self.reconstruct = reconstruct
        self.scan = scan
        self.resolution = resolution
        self.on_update = on_update
        self.reconstruction = None
        self.n_refreshes = 0
        self.points_at_refresh = 0

    def counts(self) -> np.ndarray:
        """(n_points, n_bins) int64 copy of the current counts."""
        return self.histogrammer.snapshot()[0]

    def measurement(self, counts=None):
        """The current counts as a :class:`nlosjax.Measurement` (needs scan and resolution)."""
        if self.scan is None or self.resolution is None:
            raise ValueError("LiveView.measurement: give the LiveView a scan and a resolution")
        return self.histogrammer.to_measurement(self.scan, self.resolution, counts=counts)

    def update(self, force: bool = False) -> bool:
        """Refresh the reconstruction if ``every`` more points completed (or ``force``).

        Returns
        -------
        bool
            Whether a refresh happened.
        """
        counts, done = self.histogrammer.snapshot()
        due = self.every is not None and done >= self.points_at_refresh + self.every
        if not (due or (force and done != self.points_at_refresh) or (force and
                                                                       not self.n_refreshes)):
            return False
        if self.reconstruct is not None:
            x = counts if self.scan is None or self.resolution is None else self.measurement(
                counts)
            self.reconstruction = self.reconstruct(x)
        self.n_refreshes += 1
        self.points_at_refresh = done
        if self.on_update is not None:
            self.on_update(self)
        return True
