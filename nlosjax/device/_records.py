"""PicoQuant T2/T3 event records: formats, a stateful vectorised decoder, and an encoder.

Record layouts follow PicoQuant's public file-format documentation and demo code
(``PicoQuant-Time-Tagged-File-Format-Demos``: ``doc/apx_tttrrecords.html``, ``PTU/C/ptudemo.cc``).
Every record is one little-endian 32-bit word.

Bit layouts, from the MSB, and overflow periods:

- PicoHarp T3: channel 4, dtime 12, nsync 16; period 65 536.
- PicoHarp T2: channel 4, time tag 28; period 210 698 240.
- HydraHarp / TimeHarp 260 / MultiHarp / PicoHarp 330 T3: special 1, channel 6, dtime 15,
  nsync 10; period 1024.
- the same families in T2: special 1, channel 6, time tag 25; period 33 552 000 (HydraHarp
  v1), 33 554 432 (the others).

Special records: PicoHarp channel 15 is an overflow when its marker bits (dtime for T3, the
low 4 timetag bits for T2) are zero, else a marker. HydraHarp-style special records with
channel 63 are overflows; HydraHarp v1 counts one overflow per record, every later format
(HydraHarp v2, TimeHarp 260, MultiHarp, PicoHarp 330) stores the number of overflows in the
nsync/timetag field (0 meaning an old-style single overflow); channels 1..15 are markers (the
marker bits); in T2 channel 0 is a sync event.

Decoded events (see :class:`Events`) follow PicoQuant's demo code: ``nsync`` is the absolute,
overflow-corrected sync count (T3) or time tag (T2) as int64; ``channel`` is the record's
channel for T3 photons (PicoHarp 1..4, HydraHarp-style 0..63), for HydraHarp-style T2 the
input channel + 1 with 0 for a sync event, for PicoHarp T2 the record's channel (0..4), and -1
for a marker; ``dtime`` is the T3 delay from the sync in units of the resolution (0 for T2);
``marker`` is 0 for a photon and the marker bits for a marker event. Overflow records are
consumed (they only shift ``nsync``). PicoHarp T2 marker times have their low 4 bits (the
marker bits) cleared. (The ``ptufile`` package numbers photon channels from 0 and keeps those
marker bits in the time; the tests map between the two conventions.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from ._errors import CorruptRecordError, TruncatedRecordError

__all__ = [
    "RecordFormat",
    "FORMATS",
    "record_format",
    "Events",
    "RecordDecoder",
    "decode_records",
    "encode_records",
]

_NSYNC = np.int64
_CHANNEL = np.int8
_DTIME = np.int32
_MARKER = np.uint16


@dataclasses.dataclass(frozen=True)
class RecordFormat:
    """A PicoQuant TTTR record format.

    Attributes
    ----------
    name : str
        PicoQuant's name, e.g. ``"PicoHarpT3"``, ``"HydraHarp2T3"``, ``"GenericT3"``.
    rectype : int
        The ``TTResultFormat_TTTRRecType`` code of PTU files.
    mode : int
        2 for T2 (absolute time tags), 3 for T3 (sync count + delay from the sync).
    layout : {"picoharp", "hydraharp"}
        Bit layout (PicoHarp 300, or HydraHarp and its successors).
    version : int
        1 or 2: how HydraHarp-style overflow records count (1: one overflow per record).
    wraparound : int
        Overflow period, in nsync (T3) or time-tag (T2) units.
    units : str
        The instruments that write it.
    """

    name: str
    rectype: int
    mode: int
    layout: str
    version: int
    wraparound: int
    units: str

    @property
    def is_t3(self) -> bool:
        return self.mode == 3

    @property
    def time_bits(self) -> int:
        """Width of the nsync (T3) or time-tag (T2) field."""
        if self.layout == "picoharp":
            return 16 if self.is_t3 else 28
        return 10 if self.is_t3 else 25

    @property
    def dtime_max(self) -> int:
        """Largest dtime a record holds (0 for T2)."""
        if not self.is_t3:
            return 0
        return 0xFFF if self.layout == "picoharp" else 0x7FFF

    @property
    def channel_range(self) -> tuple[int, int]:
        """Smallest and largest photon ``channel`` of decoded events (inclusive)."""
        if self.layout == "picoharp":
            return (1, 4) if self.is_t3 else (0, 4)
        return (0, 63) if self.is_t3 else (0, 64)

    def __repr__(self):
        return f"RecordFormat({self.name}, 0x{self.rectype:08X})"


def _formats():
    def f(name, rectype, mode, layout, version, wrap, units):
        return RecordFormat(name, rectype, mode, layout, version, wrap, units)

    hh_t2_v2 = 33_554_432
    return (
        f("PicoHarpT3", 0x00010303, 3, "picoharp", 1, 65_536, "PicoHarp 300"),
        f("PicoHarpT2", 0x00010203, 2, "picoharp", 1, 210_698_240, "PicoHarp 300"),
        f("HydraHarpT3", 0x00010304, 3, "hydraharp", 1, 1024, "HydraHarp 400, firmware v1"),
        f("HydraHarpT2", 0x00010204, 2, "hydraharp", 1, 33_552_000, "HydraHarp 400, firmware v1"),
        f("HydraHarp2T3", 0x01010304, 3, "hydraharp", 2, 1024, "HydraHarp 400, firmware v2+"),
        f("HydraHarp2T2", 0x01010204, 2, "hydraharp", 2, hh_t2_v2, "HydraHarp 400, firmware v2+"),
        f("TimeHarp260NT3", 0x00010305, 3, "hydraharp", 2, 1024, "TimeHarp 260 NANO"),
        f("TimeHarp260NT2", 0x00010205, 2, "hydraharp", 2, hh_t2_v2, "TimeHarp 260 NANO"),
        f("TimeHarp260PT3", 0x00010306, 3, "hydraharp", 2, 1024, "TimeHarp 260 PICO"),
        f("TimeHarp260PT2", 0x00010206, 2, "hydraharp", 2, hh_t2_v2, "TimeHarp 260 PICO"),
        f("GenericT3", 0x00010307, 3, "hydraharp", 2, 1024, "MultiHarp 150/160, PicoHarp 330"),
        f("GenericT2", 0x00010207, 2, "hydraharp", 2, hh_t2_v2, "MultiHarp 150/160, PicoHarp 330"),
    )


FORMATS: dict[str, RecordFormat] = {fmt.name: fmt for fmt in _formats()}
_BY_CODE = {fmt.rectype: fmt for fmt in FORMATS.values()}
# the T2 record types the format table lists with the v2 overflow period
_BY_CODE.update({0x01010205: FORMATS["TimeHarp260NT2"], 0x01010206: FORMATS["TimeHarp260PT2"],
                 0x01010207: FORMATS["GenericT2"]})
_ALIASES = {"multiharpt3": "GenericT3", "multiharpt2": "GenericT2", "picoharp330t3": "GenericT3",
            "picoharp330t2": "GenericT2", "hydraharp1t3": "HydraHarpT3",
            "hydraharp1t2": "HydraHarpT2"}


def record_format(spec) -> RecordFormat:
    """The :class:`RecordFormat` for a name (``"GenericT3"``, ``"MultiHarpT3"``, ...), a
    ``TTResultFormat_TTTRRecType`` code, or a RecordFormat."""
    if isinstance(spec, RecordFormat):
        return spec
    if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        try:
            return _BY_CODE[int(spec)]
        except KeyError:
            raise ValueError(
                f"record_format: unknown TTTR record type 0x{int(spec):08X}; known: "
                + ", ".join(f"{f.name}=0x{f.rectype:08X}" for f in FORMATS.values())
            ) from None
    if isinstance(spec, str):
        key = spec.replace(" ", "").replace("_", "")
        for name in FORMATS:
            if name.lower() == key.lower():
                return FORMATS[name]
        if key.lower() in _ALIASES:
            return FORMATS[_ALIASES[key.lower()]]
    raise ValueError(f"record_format: expected a record-format name, code or RecordFormat, got "
                     f"{spec!r}; known names: {', '.join(FORMATS)}")


record_format_ = record_format  # alias for use where a parameter shadows the name


class Events:
    """Decoded TTTR events (overflow records consumed), in stream order.

    Attributes
    ----------
    nsync : (n,) int64
        Absolute, overflow-corrected sync count (T3) or time tag (T2), in units of the global
        resolution (``MeasDesc_GlobalResolution``: the sync period for T3).
    channel : (n,) int8
        Detector channel of a photon (see the module notes), -1 for a marker event.
    dtime : (n,) int32
        T3 delay after the sync, in units of the resolution (``MeasDesc_Resolution``); 0 for T2.
    marker : (n,) uint16
        0 for a photon, the marker bits (1..15) for a marker event.

    Read the arrays as attributes or by name (``events["nsync"]``); ``len(events)`` is the
    number of events; ``events[mask]`` selects events.
    """

    __slots__ = ("nsync", "channel", "dtime", "marker")
    FIELDS = ("nsync", "channel", "dtime", "marker")

    def __init__(self, nsync, channel, dtime, marker):
        self.nsync = np.asarray(nsync, dtype=_NSYNC)
        self.channel = np.asarray(channel, dtype=_CHANNEL)
        self.dtime = np.asarray(dtime, dtype=_DTIME)
        self.marker = np.asarray(marker, dtype=_MARKER)
        n = self.nsync.shape
        if self.nsync.ndim != 1 or any(a.shape != n for a in (self.channel, self.dtime,
                                                              self.marker)):
            raise ValueError(
                "Events: nsync, channel, dtime and marker must be 1-D arrays of one length, got "
                f"shapes {[np.shape(a) for a in (nsync, channel, dtime, marker)]}"
            )

    @classmethod
    def empty(cls) -> Events:
        return cls(np.empty(0, _NSYNC), np.empty(0, _CHANNEL), np.empty(0, _DTIME),
                   np.empty(0, _MARKER))

    @classmethod
    def concatenate(cls, parts: Iterable[Events]) -> Events:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in cls.FIELDS))

    @property
    def is_marker(self) -> np.ndarray:
        """(n,) bool: marker events."""
        return self.marker != 0

    @property
    def is_photon(self) -> np.ndarray:
        """(n,) bool: photon (and T2 sync) events."""
        return self.marker == 0

    @property
    def n_photons(self) -> int:
        return int(np.count_nonzero(self.marker == 0))

    @property
    def n_markers(self) -> int:
        return int(np.count_nonzero(self.marker))

    def keys(self):
        return self.FIELDS

    def items(self):
        return [(k, getattr(self, k)) for k in self.FIELDS]

    def __iter__(self):
        return iter(self.FIELDS)

    def __len__(self):
        return int(self.nsync.shape[0])

    def __getitem__(self, key):
        if isinstance(key, str):
            if key not in self.FIELDS:
                raise KeyError(f"Events: no field {key!r}; fields are {self.FIELDS}")
            return getattr(self, key)
        return Events(self.nsync[key], self.channel[key], self.dtime[key], self.marker[key])

    def __eq__(self, other):
        if not isinstance(other, Events):
            return NotImplemented
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in self.FIELDS)

    __hash__ = None

    def __repr__(self):
        return f"Events(n={len(self)}, photons={self.n_photons}, markers={self.n_markers})"


def _as_bytes_view(data) -> memoryview:
    mv = memoryview(data)
    if not mv.contiguous:
        mv = memoryview(bytes(mv))
    if mv.format != "B" or mv.ndim != 1:
        mv = mv.cast("B")
    return mv


def _fields(words: np.ndarray, fmt: RecordFormat):
    """Vectorised field split (final dtypes, as few passes as possible).

    Returns (time uint32, channel int8, dtime int32, marker uint16, n_overflows, keep, bad):
    ``n_overflows`` is a bool or int64 array of overflow periods per record, ``keep`` marks the
    records that are events, ``bad`` the corrupt ones.
    """
    w = words
    if fmt.layout == "picoharp":
        ch = (w >> 28).astype(np.int8)
        special = ch == 15
        if fmt.is_t3:
            mb = ((w >> 16) & 0xFFF).astype(_DTIME)
            tt = w & 0xFFFF
        else:
            mb = (w & 0xF).astype(_DTIME)
            tt = w & 0x0FFFFFFF
        ofl = special & (mb == 0)
        mark = special & ~ofl
        photon = ~special
        if fmt.is_t3:
            bad = photon & ((ch == 0) | (ch > 4))
            dtime = np.where(special, 0, mb)
        else:
            bad = photon & (ch > 4)
            tt = np.where(mark, tt & ~np.uint32(0xF), tt)  # low 4 bits carry the markers
            dtime = np.zeros(w.shape, _DTIME)
        channel = np.where(special, np.int8(-1), ch)
        marker = np.where(mark, mb, 0).astype(_MARKER)
        return tt, channel, dtime, marker, ofl, ~ofl, bad
    special = w >= np.uint32(1 << 31)
    ch = ((w >> 25) & 0x3F).astype(np.int8)
    if fmt.is_t3:
        tt = w & 0x3FF
        dtime = np.where(special, 0, ((w >> 10) & 0x7FFF).astype(_DTIME))
    else:
        tt = w & 0x1FFFFFF
        dtime = np.zeros(w.shape, _DTIME)
    ofl = special & (ch == 63)
    if fmt.version == 1:
        n_ofl = ofl
    else:
        n_ofl = np.where(ofl, np.maximum(tt, 1), 0).astype(_NSYNC)
    mark = special & (ch >= 1) & (ch <= 15)
    if fmt.is_t3:
        channel = np.where(special, np.int8(-1), ch)
        keep = ~special | mark
    else:
        sync = special & (ch == 0)
        channel = np.where(special, np.where(sync, np.int8(0), np.int8(-1)), ch + np.int8(1))
        keep = ~special | mark | sync
    bad = special & ~ofl & ~keep
    marker = np.where(mark, ch, 0).astype(_MARKER)
    return tt, channel, dtime, marker, n_ofl, keep, bad


def _reason(word: int, fmt: RecordFormat, max_channel) -> str:
    if fmt.layout == "picoharp":
        ch = word >> 28
        if max_channel is not None and ch <= 4:
            return f"photon channel {ch} above max_channel={max_channel}"
        return (f"channel {ch} is not a valid {fmt.name} photon channel "
                f"({'1..4' if fmt.is_t3 else '0..4'}) nor the special code 15")
    ch = (word >> 25) & 0x3F
    if not word >> 31:
        return f"photon channel {ch} above max_channel={max_channel}"
    return (f"special record with channel code {ch} (valid: 63 overflow, 1..15 markers"
            + (", 0 sync)" if not fmt.is_t3 else ")"))


class RecordDecoder:
    """Stateful, vectorised decoder of a PicoQuant record stream.

    Feed it the stream in chunks of any size: records split between chunks, the overflow
    accumulator and the stream position carry over. Decoded times are int64 and absolute.

    Parameters
    ----------
    record_format : RecordFormat, str or int
        The record format (see :data:`FORMATS`).
    on_corrupt : {"raise", "skip"}
        What a corrupt record does. ``"raise"``: :meth:`feed` raises
        :class:`CorruptRecordError` carrying the events decoded before it in that call; the
        decoder then stands just after the bad record (the rest of that chunk is kept and
        decoded by the next call, so a caller may choose to go on). ``"skip"``: the record is
        dropped and counted in :attr:`n_corrupt`.
    max_channel : int, optional
        Largest valid photon ``channel`` (as decoded); photons above it count as corrupt.
    """

    def __init__(self, record_format, *, on_corrupt: str = "raise", max_channel=None):
        if on_corrupt not in ("raise", "skip"):
            raise ValueError(f"RecordDecoder.on_corrupt: expected 'raise' or 'skip', got "
                             f"{on_corrupt!r}")
        self.format = self._fmt = record_format_(record_format)
        self.on_corrupt = on_corrupt
        self.max_channel = None if max_channel is None else int(max_channel)
        self.reset()

    def reset(self):
        """Forget all state (start of a new stream)."""
        self._overflow = 0  # accumulated overflow correction, in nsync units
        self._tail = b""  # bytes of an incomplete record
        self._pending = None  # records left after a corrupt one (uint32 array)
        self.n_records = 0  # records consumed (overflows and corrupt ones included)
        self.n_overflow_records = 0
        self.n_overflows = 0  # overflow periods (a compressed record counts several)
        self.n_photons = 0
        self.n_markers = 0
        self.n_corrupt = 0

    @property
    def overflow_offset(self) -> int:
        """Current overflow correction (nsync units) added to the records' time fields."""
        return self._overflow

    @property
    def n_bytes(self) -> int:
        """Bytes consumed so far (complete records plus an incomplete tail)."""
        pending = 0 if self._pending is None else self._pending.size
        return 4 * (self.n_records + pending) + len(self._tail)

    def feed(self, data) -> Events:
        """Decode the next chunk of the stream.

        Parameters
        ----------
        data : bytes-like
            Any number of bytes (records may start and end anywhere).

        Returns
        -------
        Events
            The photon and marker events completed by this chunk, in stream order.
        """
        mv = _as_bytes_view(data)
        pieces = []
        if self._pending is not None:
            pieces.append(self._pending)
            self._pending = None
        start = 0
        if self._tail:
            need = 4 - len(self._tail)
            if len(mv) < need:
                self._tail += bytes(mv)
                mv = mv[:0]
            else:
                pieces.append(np.frombuffer(self._tail + bytes(mv[:need]), "<u4"))
                self._tail = b""
                start = need
        n_full = (len(mv) - start) // 4
        body = np.frombuffer(mv, dtype="<u4", count=n_full, offset=start) if n_full else None
        end = start + 4 * n_full
        if end < len(mv):
            self._tail = bytes(mv[end:])
        if body is not None:
            pieces.append(body)
        if not pieces:
            return Events.empty()
        words = pieces[0] if len(pieces) == 1 else np.concatenate(pieces)
        return self._decode(words)

    def finish(self) -> Events:
        """End of stream: decode what is left; raise if it ends part-way through a record."""
        events = self._decode(self._pending) if self._pending is not None else Events.empty()
        self._pending = None
        if self._tail:
            n = len(self._tail)
            self._tail = b""
            raise TruncatedRecordError(
                f"record stream ends {n} byte(s) into record #{self.n_records} (byte offset "
                f"{4 * self.n_records}): a record is 4 bytes",
                index=self.n_records, offset=4 * self.n_records, reason="truncated",
                events=events,
            )
        return events

    def _decode(self, words: np.ndarray) -> Events:
        if words.dtype != np.dtype(np.uint32):
            words = words.astype(np.uint32)
        fmt = self._fmt
        tt, channel, dtime, marker, n_ofl, keep, bad = _fields(words, fmt)
        if self.max_channel is not None:
            bad = bad | (keep & (marker == 0) & (channel > self.max_channel))
        error = None
        if bad.any():
            if self.on_corrupt == "skip":
                self.n_corrupt += int(np.count_nonzero(bad))
                keep = keep & ~bad
            else:
                i = int(np.argmax(bad))
                value = int(words[i])
                index = self.n_records + i
                error = (i, index, value)
                if i + 1 < words.size:
                    self._pending = np.array(words[i + 1:], dtype=np.uint32)
                words = words[:i]
                tt, channel, dtime, marker = tt[:i], channel[:i], dtime[:i], marker[:i]
                n_ofl, keep = n_ofl[:i], keep[:i]
        times = tt.astype(_NSYNC)
        ofl_total = 0
        n_ofl_records = int(np.count_nonzero(n_ofl))
        if n_ofl_records:
            cum = np.cumsum(n_ofl, dtype=_NSYNC)
            ofl_total = int(cum[-1])
            cum *= fmt.wraparound
            times += cum
        if self._overflow:
            times += self._overflow
        if keep.all():
            ev = Events(times, channel, dtime, marker)
        else:
            idx = np.flatnonzero(keep)
            ev = Events(times[idx], channel[idx], dtime[idx], marker[idx])
        self._overflow += ofl_total * fmt.wraparound
        self.n_overflows += ofl_total
        self.n_overflow_records += n_ofl_records
        n_mark = int(np.count_nonzero(ev.marker))
        self.n_markers += n_mark
        self.n_photons += len(ev) - n_mark
        self.n_records += int(words.size)
        if error is not None:
            i, index, value = error
            self.n_records += 1
            self.n_corrupt += 1
            reason = _reason(value, fmt, self.max_channel)
            raise CorruptRecordError(
                f"corrupt {fmt.name} record #{index} at byte offset {4 * index}: 0x{value:08X} "
                f"({reason})",
                index=index, offset=4 * index, value=value, reason=reason, events=ev,
            )
        return ev


def decode_records(data, record_format, *, on_corrupt: str = "raise",
                   chunk_records: int = 1 << 22) -> Events:
    """Decode a whole record stream (bytes-like or uint32 array) into :class:`Events`.

    Parameters
    ----------
    data : bytes-like or (n,) uint32 array
        The records.
    record_format : RecordFormat, str or int
    on_corrupt : {"raise", "skip"}
        See :class:`RecordDecoder`.
    chunk_records : int
        Records decoded per step (bounds the temporary memory).
    """
    dec = RecordDecoder(record_format, on_corrupt=on_corrupt)
    mv = _as_bytes_view(data)
    step = 4 * int(chunk_records)
    parts = [dec.feed(mv[i:i + step]) for i in range(0, len(mv), step)]
    parts.append(dec.finish())
    return Events.concatenate(parts)


def _check_range(name, arr, lo, hi, fmt):
    if arr.size and (int(arr.min()) < lo or int(arr.max()) > hi):
        raise ValueError(f"encode_records: {name} must lie in [{lo}, {hi}] for {fmt.name}, got "
                         f"[{int(arr.min())}, {int(arr.max())}]")


def encode_records(events: Events, record_format, *, return_positions: bool = False):
    """Encode events into records of ``record_format``, inserting the overflow records.

    The inverse of :func:`decode_records` (for PicoHarp T2 markers the low 4 time-tag bits are
    taken by the marker bits and decode as zero). HydraHarp v2-style formats compress runs
    of overflows into records holding a count (up to the field's maximum).

    Parameters
    ----------
    events : Events
        Events in stream order, ``nsync`` non-decreasing and >= 0.
    record_format : RecordFormat, str or int
    return_positions : bool
        Also return the record index of each event.

    Returns
    -------
    records : (n_records,) uint32
    positions : (n_events,) int64
        Only with ``return_positions``.
    """
    fmt = record_format_(record_format)
    t = events.nsync
    n = len(events)
    if n and (int(t[0]) < 0 or bool(np.any(np.diff(t) < 0))):
        raise ValueError("encode_records: events must be in stream order with non-decreasing, "
                         "non-negative nsync")
    is_mark = events.marker != 0
    _check_range("marker", events.marker[is_mark], 1, 15, fmt)
    lo, hi = fmt.channel_range
    _check_range("photon channel", events.channel[~is_mark], lo, hi, fmt)
    if fmt.is_t3:
        _check_range("dtime", events.dtime[~is_mark], 0, fmt.dtime_max, fmt)
    q = t // fmt.wraparound
    r = (t % fmt.wraparound).astype(np.uint32)
    d = np.diff(q, prepend=np.int64(0))  # overflow periods before each event
    if fmt.layout == "hydraharp" and fmt.version == 2:
        cmax = (1 << fmt.time_bits) - 1
        n_rec = -(-d // cmax)
    else:
        cmax = 1
        n_rec = d
    ch = events.channel.astype(np.int64)
    m = events.marker.astype(np.uint32)
    if fmt.layout == "picoharp":
        ofl_word = np.uint32(15 << 28)
        if fmt.is_t3:
            ev_words = np.where(is_mark, (15 << 28) | (m << 16) | r,
                                (ch.astype(np.uint32) << 28)
                                | (events.dtime.astype(np.uint32) << 16) | r)
        else:
            ev_words = np.where(is_mark, (15 << 28) | (r & ~np.uint32(0xF)) | m,
                                (ch.astype(np.uint32) << 28) | r)
    else:
        ofl_word = np.uint32((1 << 31) | (63 << 25))
        if fmt.is_t3:
            photon = (ch.astype(np.uint32) << 25) | (events.dtime.astype(np.uint32) << 10) | r
        else:
            raw = np.where(ch == 0, 0, ch - 1).astype(np.uint32)
            photon = np.where(ch == 0, np.uint32(1 << 31), 0) | (raw << 25) | r
        ev_words = np.where(is_mark, np.uint32(1 << 31) | (m << 25) | r, photon)
    ev_words = ev_words.astype(np.uint32)
    total_ofl = int(n_rec.sum())
    out = np.empty(n + total_ofl, np.uint32)
    pos = np.arange(n, dtype=np.int64) + np.cumsum(n_rec)
    out[pos] = ev_words
    if total_ofl:
        owner = np.repeat(np.arange(n), n_rec)  # event each overflow record precedes
        start = pos - n_rec  # first overflow record of each event's run
        rank = np.arange(total_ofl) - np.repeat(np.cumsum(n_rec) - n_rec, n_rec)
        ofl_pos = np.repeat(start, n_rec) + rank
        if cmax > 1:
            last = rank == n_rec[owner] - 1
            counts = np.where(last, d[owner] - (n_rec[owner] - 1) * cmax, cmax).astype(np.uint32)
            out[ofl_pos] = ofl_word | counts
        else:
            out[ofl_pos] = ofl_word
    return (out, pos) if return_positions else out
