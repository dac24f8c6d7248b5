"""PicoQuant unified tag files: PTU (TTTR records) and PHU (histograms), read and written.

File layout (PicoQuant ``PTU/C/ptudemo.cc``, ``PHU/C/phudemo.cc``): an 8-byte magic
(``PQTTTR`` or ``PQHISTO``, NUL-padded), an 8-byte version string, then tags until
``Header_End``. Each tag is a 48-byte head ``<32s i I 8s``: identifier, index (-1 when not
indexed), type code, and an 8-byte value; strings, wide strings, blobs and float arrays give
their byte length there and follow the head. PTU records start right after ``Header_End``;
PHU histograms (uint32 bins) sit at ``HistResDscr_DataOffset(i)``.

The key tags: ``TTResultFormat_TTTRRecType`` (record format), ``TTResult_NumberOfRecords``,
``MeasDesc_Resolution`` (dtime unit, s), ``MeasDesc_GlobalResolution`` (nsync / time-tag
unit, s); for PHU ``HistoResult_NumberOfCurves``, ``HistResDscr_HistogramBins(i)``,
``HistResDscr_MDescResolution(i)`` (bin width, s).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import struct
import uuid
from pathlib import Path

import numpy as np

from .._atomic import commit, discard, temp_file, write_bytes_atomic
from ._errors import TruncatedRecordError
from ._records import Events, RecordDecoder, RecordFormat, record_format

__all__ = [
    "read_ptu",
    "open_ptu",
    "PtuFile",
    "PtuData",
    "PtuWriter",
    "write_ptu",
    "read_phu",
    "write_phu",
    "PhuData",
    "read_tags",
    "encode_tags",
]

PTU_MAGIC = b"PQTTTR\0\0"
PHU_MAGIC = b"PQHISTO\0"
_VERSION = b"1.0.00\0\0"

TY_EMPTY8 = 0xFFFF0008
TY_BOOL8 = 0x00000008
TY_INT8 = 0x10000008
TY_BITSET64 = 0x11000008
TY_COLOR8 = 0x12000008
TY_FLOAT8 = 0x20000008
TY_TDATETIME = 0x21000008
TY_FLOAT8ARRAY = 0x2001FFFF
TY_ANSISTRING = 0x4001FFFF
TY_WIDESTRING = 0x4002FFFF
TY_BINARYBLOB = 0xFFFFFFFF

_EPOCH = _dt.datetime(1899, 12, 30)  # TDateTime day 0
_HEAD = struct.Struct("<32siI8s")


class Empty:
    """Value of an empty tag (``tyEmpty8``), e.g. ``Header_End``."""

    def __repr__(self):
        return "Empty"


EMPTY = Empty()


@dataclasses.dataclass(frozen=True)
class Tag:
    """A tag value with an explicit type code (for types Python values do not imply)."""

    type: int
    value: object


def read_tags(fh, expect_magic=None):
    """Read a unified tag header from a binary file object.

    Parameters
    ----------
    fh : binary file object
        Positioned at the start of the file.
    expect_magic : bytes, optional
        Raise ``ValueError`` unless the file starts with it.

    Returns
    -------
    magic : bytes
    version : str
    tags : dict
        Tag identifier -> value (int, float, bool, str, datetime, bytes, tuple of floats, or
        None for empty tags). Indexed tags map to a list indexed by the tag index.
    data_offset : int
        Byte offset just after ``Header_End``.
    """
    magic = fh.read(8)
    if expect_magic is not None and magic != expect_magic:
        raise ValueError(f"not a PicoQuant {expect_magic.rstrip(bytes(1)).decode()} file: magic "
                         f"{magic!r}")
    version = fh.read(8).rstrip(b"\0").decode("ascii", "replace")
    tags: dict = {}
    while True:
        head = fh.read(_HEAD.size)
        if len(head) < _HEAD.size:
            raise ValueError("PicoQuant tag header ends before Header_End (file truncated)")
        ident, idx, typ, raw = _HEAD.unpack(head)
        name = ident.split(b"\0", 1)[0].decode("ascii", "replace")
        (ival,) = struct.unpack("<q", raw)
        if typ == TY_EMPTY8:
            value = None
        elif typ == TY_BOOL8:
            value = bool(ival)
        elif typ in (TY_INT8, TY_BITSET64, TY_COLOR8):
            value = ival
        elif typ == TY_FLOAT8:
            (value,) = struct.unpack("<d", raw)
        elif typ == TY_TDATETIME:
            (days,) = struct.unpack("<d", raw)
            value = _EPOCH + _dt.timedelta(days=days)
        elif typ in (TY_FLOAT8ARRAY, TY_ANSISTRING, TY_WIDESTRING, TY_BINARYBLOB):
            payload = fh.read(ival)
            if len(payload) < ival:
                raise ValueError(f"PicoQuant tag {name!r}: payload of {ival} bytes truncated")
            if typ == TY_FLOAT8ARRAY:
                value = tuple(np.frombuffer(payload[: ival // 8 * 8], "<f8").tolist())
            elif typ == TY_ANSISTRING:
                value = payload.split(b"\0", 1)[0].decode("windows-1252", "replace")
            elif typ == TY_WIDESTRING:
                value = payload.decode("utf-16-le", "replace").split("\0", 1)[0]
            else:
                value = payload
        else:
            raise ValueError(f"PicoQuant tag {name!r}: unknown tag type 0x{typ:08X} (corrupt "
                             "header?)")
        if name == "Header_End":
            break
        if idx < 0:
            tags[name] = value
        else:
            lst = tags.setdefault(name, [])
            if not isinstance(lst, list):
                lst = tags[name] = [lst]
            while len(lst) <= idx:
                lst.append(None)
            lst[idx] = value
    return magic, version, tags, fh.tell()


def _encode_one(name: str, idx: int, value) -> bytes:
    ident = name.encode("ascii")
    if len(ident) > 31:
        raise ValueError(f"PicoQuant tag identifier {name!r} longer than 31 characters")
    payload = b""
    if isinstance(value, Tag):
        typ, value = value.type, value.value
        if typ in (TY_INT8, TY_BITSET64, TY_COLOR8, TY_BOOL8):
            raw = struct.pack("<q", int(value))
        elif typ in (TY_FLOAT8, TY_TDATETIME):
            raw = struct.pack("<d", float(value))
        elif typ == TY_EMPTY8:
            raw = bytes(8)
        else:
            raise ValueError(f"Tag: explicit type 0x{typ:08X} not supported for {name!r}")
    elif value is None or isinstance(value, Empty):
        typ, raw = TY_EMPTY8, bytes(8)
    elif isinstance(value, (bool, np.bool_)):
        typ, raw = TY_BOOL8, struct.pack("<q", int(bool(value)))
    elif isinstance(value, (int, np.integer)):
        typ, raw = TY_INT8, struct.pack("<q", int(value))
    elif isinstance(value, (float, np.floating)):
        typ, raw = TY_FLOAT8, struct.pack("<d", float(value))
    elif isinstance(value, _dt.datetime):
        days = (value.replace(tzinfo=None) - _EPOCH) / _dt.timedelta(days=1)
        typ, raw = TY_TDATETIME, struct.pack("<d", days)
    elif isinstance(value, str):
        b = value.encode("windows-1252", "replace") + b"\0"
        payload = b + bytes(-len(b) % 8)
        typ, raw = TY_ANSISTRING, struct.pack("<q", len(payload))
    elif isinstance(value, (bytes, bytearray)):
        payload = bytes(value) + bytes(-len(value) % 8)
        typ, raw = TY_BINARYBLOB, struct.pack("<q", len(payload))
    elif isinstance(value, np.ndarray) and value.dtype.kind == "f":
        payload = np.ascontiguousarray(value, "<f8").tobytes()
        typ, raw = TY_FLOAT8ARRAY, struct.pack("<q", len(payload))
    else:
        raise ValueError(f"PicoQuant tag {name!r}: cannot encode a {type(value).__name__}")
    return _HEAD.pack(ident, idx, typ, raw) + payload


def encode_tags(magic: bytes, tags: dict) -> tuple[bytes, dict[str, int]]:
    """Encode a tag header (magic, version, tags, ``Header_End``).

    Parameters
    ----------
    magic : bytes
        ``PTU_MAGIC`` or ``PHU_MAGIC``.
    tags : dict
        Identifier -> value; a ``list`` value writes indexed tags ``name(0)``, ``name(1)``...
        Python types select the tag type (bool, int, float, str, bytes, datetime, float
        ndarray for ``tyFloat8Array``, None for empty); wrap in :class:`Tag` to force one.

    Returns
    -------
    header : bytes
    value_offsets : dict
        ``"name"`` or ``"name(i)"`` -> byte offset of its 8-byte value in the header (to patch
        counts written later).
    """
    parts = [magic, _VERSION]
    pos = 16
    offsets = {}
    items = [(k, v) for k, v in tags.items() if k != "Header_End"] + [("Header_End", EMPTY)]
    for name, value in items:
        entries = [(i, v) for i, v in enumerate(value)] if isinstance(value, list) else [(-1,
                                                                                           value)]
        for idx, v in entries:
            enc = _encode_one(name, idx, v)
            offsets[name if idx < 0 else f"{name}({idx})"] = pos + 40
            parts.append(enc)
            pos += len(enc)
    return b"".join(parts), offsets


def _now():
    return _dt.datetime.now().replace(microsecond=0)


def _ptu_tags(fmt: RecordFormat, resolution, global_resolution, n_records, tags):
    base = {
        "File_GUID": f"{{{str(uuid.uuid4()).upper()}}}",
        "File_CreatingTime": _now(),
        "CreatorSW_Name": "nlosjax",
        "CreatorSW_Version": "0.1.0",
        "Measurement_Mode": fmt.mode,
        "Measurement_SubMode": 0,
        "TTResultFormat_TTTRRecType": Tag(TY_INT8, fmt.rectype),
        "TTResultFormat_BitsPerRecord": 32,
        "TTResult_NumberOfRecords": int(n_records),
        "MeasDesc_Resolution": float(resolution),
        "MeasDesc_GlobalResolution": float(global_resolution),
        "TTResult_SyncRate": int(round(1.0 / float(global_resolution))) if fmt.is_t3 else 0,
    }
    protected = {"TTResultFormat_TTTRRecType", "TTResultFormat_BitsPerRecord",
                 "TTResult_NumberOfRecords", "Measurement_Mode"}
    for k, v in (tags or {}).items():
        if k in protected:
            raise ValueError(f"write_ptu: tag {k!r} is set from the records; do not pass it")
        base[k] = v
    return base


def _check_resolutions(fmt, resolution, global_resolution):
    if global_resolution is None or not float(global_resolution) > 0:
        raise ValueError(f"global_resolution: expected the nsync / time-tag unit in seconds "
                         f"(> 0), got {global_resolution!r}")
    if resolution is None:
        if fmt.is_t3:
            raise ValueError("resolution: T3 records need the dtime unit in seconds")
        resolution = global_resolution
    if not float(resolution) > 0:
        raise ValueError(f"resolution: expected seconds > 0, got {resolution!r}")
    return float(resolution), float(global_resolution)


class PtuWriter:
    """Write TTTR records to a PTU file as they arrive (e.g. while acquiring).

    The file is written under a temporary name and renamed onto ``path`` by :meth:`close`,
    which also patches ``TTResult_NumberOfRecords``; :meth:`abort` discards it.

    Parameters
    ----------
    path : path-like
    record_format : RecordFormat, str or int
    resolution : float, optional
        dtime unit (s), T3 only (T2: defaults to the global resolution).
    global_resolution : float
        nsync unit (s): the sync period for T3, the time-tag unit for T2.
    tags : dict, optional
        Further tags (see :func:`encode_tags`).
    """

    def __init__(self, path, record_format, *, resolution=None, global_resolution=None,
                 tags=None):
        self.format = fmt = record_format_(record_format)
        res, gres = _check_resolutions(fmt, resolution, global_resolution)
        header, offsets = encode_tags(PTU_MAGIC, _ptu_tags(fmt, res, gres, 0, tags))
        self.path = Path(path)
        # nlosjax's one atomic writer: a hidden temporary beside the target, mode 0o666 & ~umask
        self._tmp = temp_file(self.path, suffix=".ptu.tmp")
        self._fh = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._fh.write(header)
        self._count_at = offsets["TTResult_NumberOfRecords"]
        self.n_bytes = 0

    def write(self, data):
        """Append raw record bytes (any split; the total must end on a record boundary)."""
        mv = memoryview(data).cast("B")
        self._fh.write(mv)
        self.n_bytes += len(mv)

    def close(self, *, drop_partial: bool = False):
        """Finish the file: patch the record count and move it onto ``path``.

        Parameters
        ----------
        drop_partial : bool
            If the bytes written end part-way through a record, drop that partial record
            (else raise :class:`TruncatedRecordError` and discard the file).
        """
        if self._fh is None:
            return
        extra = self.n_bytes % 4
        if extra:
            if not drop_partial:
                self.abort()
                raise TruncatedRecordError(f"PtuWriter: {self.n_bytes} bytes is not a whole "
                                           "number of 4-byte records")
            self._fh.truncate(self._fh.tell() - extra)
            self.n_bytes -= extra
        self._fh.seek(self._count_at)
        self._fh.write(struct.pack("<q", self.n_bytes // 4))
        self._fh.close()
        self._fh = None
        commit(self._tmp, self.path)

    def abort(self):
        """Discard the file."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        discard(self._tmp)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


record_format_ = record_format


def write_ptu(path, records, record_format, *, resolution=None, global_resolution=None,
              tags=None) -> Path:
    """Write a PTU file.

    Parameters
    ----------
    path : path-like
    records : (n,) uint32 array, bytes-like, or Events
        Raw records, or events (encoded with :func:`encode_records`).
    record_format : RecordFormat, str or int
    resolution, global_resolution : float
        dtime and nsync units in seconds (see :class:`PtuWriter`).
    tags : dict, optional
        Extra tags.
    """
    from ._records import encode_records

    fmt = record_format_(record_format)
    if isinstance(records, Events):
        records = encode_records(records, fmt)
    if isinstance(records, np.ndarray):
        records = np.ascontiguousarray(records, "<u4")
    w = PtuWriter(path, fmt, resolution=resolution, global_resolution=global_resolution,
                  tags=tags)
    try:
        w.write(records)
    except BaseException:
        w.abort()
        raise
    w.close()
    return Path(path)


class PtuData(Events):
    """Events of a PTU file with its metadata.

    Attributes
    ----------
    nsync, channel, dtime, marker : arrays
        As in :class:`Events` (nsync absolute, overflow-corrected int64).
    record_format : RecordFormat
    resolution : float
        dtime unit (s), ``MeasDesc_Resolution``.
    global_resolution : float
        nsync unit (s), ``MeasDesc_GlobalResolution`` (the sync period in T3).
    tags : dict
        Every header tag.
    n_records : int
        Records in the file (overflow records included).
    """

    __slots__ = ("record_format", "resolution", "global_resolution", "tags", "n_records")

    def __init__(self, events: Events, *, record_format, resolution, global_resolution, tags,
                 n_records):
        super().__init__(events.nsync, events.channel, events.dtime, events.marker)
        self.record_format = record_format
        self.resolution = resolution
        self.global_resolution = global_resolution
        self.tags = tags
        self.n_records = n_records

    @property
    def events(self) -> Events:
        return Events(self.nsync, self.channel, self.dtime, self.marker)

    def times(self) -> np.ndarray:
        """(n,) float64 arrival time of each event (s): nsync × global resolution (+ dtime ×
        resolution for T3 photons)."""
        t = self.nsync * self.global_resolution
        if self.record_format.is_t3:
            t = t + self.dtime * self.resolution
        return t

    def __repr__(self):
        return (f"PtuData({self.record_format.name}, n={len(self)}, photons={self.n_photons}, "
                f"markers={self.n_markers}, resolution={self.resolution:.4g} s)")


class PtuFile:
    """An open PTU file: header parsed, records read on demand (in chunks).

    Parameters
    ----------
    path : path-like
    strict : bool
        If True (default), raise when the file holds fewer records than
        ``TTResult_NumberOfRecords`` says; if False read what is there.

    Attributes
    ----------
    tags : dict
    record_format : RecordFormat
    resolution, global_resolution : float
        Seconds (see :class:`PtuData`).
    n_records : int
    data_offset : int
        Byte offset of the first record.
    """

    def __init__(self, path, *, strict: bool = True):
        self.path = Path(path)
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        try:
            _, self.version, self.tags, self.data_offset = read_tags(self._fh, PTU_MAGIC)
            tags = self.tags
            if "TTResultFormat_TTTRRecType" not in tags:
                raise ValueError(f"{self.path}: PTU header has no TTResultFormat_TTTRRecType")
            self.record_format = record_format_(int(tags["TTResultFormat_TTTRRecType"]))
            bits = int(tags.get("TTResultFormat_BitsPerRecord", 32) or 32)
            if bits != 32:
                raise ValueError(f"{self.path}: {bits}-bit records are not supported")
            self.global_resolution = float(tags.get("MeasDesc_GlobalResolution", 0.0))
            self.resolution = float(tags.get("MeasDesc_Resolution", self.global_resolution))
            size = self._fh.seek(0, os.SEEK_END) - self.data_offset
            available = size // 4
            declared = int(tags.get("TTResult_NumberOfRecords", 0) or 0)
            if declared > available and strict:
                raise TruncatedRecordError(
                    f"{self.path}: header declares {declared} records but the file holds "
                    f"{available} (truncated? pass strict=False to read what is there)",
                    index=available, offset=self.data_offset + 4 * available,
                    reason="truncated")
            self.n_records = declared if 0 < declared <= available else available
        except BaseException:
            self._fh.close()
            raise

    def chunks(self, chunk_bytes: int = 1 << 22):
        """Yield the raw records as bytes chunks of ``chunk_bytes`` (any size)."""
        remaining = 4 * self.n_records
        self._fh.seek(self.data_offset)
        while remaining > 0:
            data = self._fh.read(min(int(chunk_bytes), remaining))
            if not data:
                break
            remaining -= len(data)
            yield data

    def read(self, *, on_corrupt: str = "raise", chunk_bytes: int = 1 << 24) -> PtuData:
        """Decode all records (in chunks, through :class:`RecordDecoder`)."""
        dec = RecordDecoder(self.record_format, on_corrupt=on_corrupt)
        parts = [dec.feed(c) for c in self.chunks(chunk_bytes)]
        parts.append(dec.finish())
        return PtuData(Events.concatenate(parts), record_format=self.record_format,
                       resolution=self.resolution, global_resolution=self.global_resolution,
                       tags=self.tags, n_records=self.n_records)

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_ptu(path, *, strict: bool = True) -> PtuFile:
    """Open a PTU file (see :class:`PtuFile`)."""
    return PtuFile(path, strict=strict)


def read_ptu(path, *, on_corrupt: str = "raise", strict: bool = True) -> PtuData:
    """Read every event of a PicoQuant PTU file.

    Parameters
    ----------
    path : path-like
    on_corrupt : {"raise", "skip"}
        See :class:`RecordDecoder`.
    strict : bool
        See :class:`PtuFile`.

    Returns
    -------
    PtuData
        ``nsync`` (absolute, overflow-corrected, int64), ``channel``, ``dtime`` and
        ``marker`` (0 for a photon, the marker bits for a marker event) as attributes or by
        name; overflow records consumed. Also ``record_format``, ``resolution`` and
        ``global_resolution`` (s) and ``tags``.
    """
    with PtuFile(path, strict=strict) as f:
        return f.read(on_corrupt=on_corrupt)


@dataclasses.dataclass
class PhuData:
    """Histograms of a PicoQuant PHU file.

    Attributes
    ----------
    counts : (n_curves, n_bins) int64 array, or list of 1-D arrays when lengths differ
    resolution : (n_curves,) float64
        Bin width of each curve (s), ``HistResDscr_MDescResolution``.
    tags : dict
    """

    counts: object
    resolution: np.ndarray
    tags: dict

    @property
    def n_curves(self) -> int:
        return len(self.counts)


def read_phu(path) -> PhuData:
    """Read the histograms of a PicoQuant PHU file (see :class:`PhuData`)."""
    path = Path(path)
    with open(path, "rb") as fh:
        _, _, tags, _ = read_tags(fh, PHU_MAGIC)
        n = int(tags.get("HistoResult_NumberOfCurves", 0))

        def per_curve(name):
            v = tags.get(name)
            if not isinstance(v, list) or len(v) < n or any(x is None for x in v[:n]):
                raise ValueError(f"{path}: PHU header lacks {name}(i) for each of {n} curves")
            return v[:n]

        offsets = per_curve("HistResDscr_DataOffset")
        bins = per_curve("HistResDscr_HistogramBins")
        res = np.asarray(per_curve("HistResDscr_MDescResolution"), np.float64)
        curves = []
        for i, (off, nb) in enumerate(zip(offsets, bins, strict=True)):
            fh.seek(int(off))
            raw = fh.read(4 * int(nb))
            if len(raw) < 4 * int(nb):
                raise ValueError(f"{path}: curve {i} truncated ({len(raw) // 4} of {nb} bins)")
            curves.append(np.frombuffer(raw, "<u4").astype(np.int64))
    if curves and all(c.size == curves[0].size for c in curves):
        counts = np.stack(curves)
    else:
        counts = curves if curves else np.zeros((0, 0), np.int64)
    return PhuData(counts, res, tags)


def write_phu(path, counts, resolution, *, tags=None) -> Path:
    """Write histograms to a PicoQuant PHU file.

    Parameters
    ----------
    path : path-like
    counts : (n_curves, n_bins) non-negative integer array (< 2**32)
    resolution : float or (n_curves,) float
        Bin width (s).
    tags : dict, optional
        Extra tags.
    """
    counts = np.asarray(counts)
    if counts.ndim != 2 or counts.dtype.kind not in "iu":
        raise ValueError(f"write_phu: counts must be a (n_curves, n_bins) integer array, got "
                         f"{counts.dtype} {counts.shape}")
    if counts.size and (counts.min() < 0 or counts.max() >= 2**32):
        raise ValueError("write_phu: counts must lie in [0, 2**32)")
    n, nb = counts.shape
    res = np.broadcast_to(np.asarray(resolution, np.float64), (n,))
    base = {
        "File_GUID": f"{{{str(uuid.uuid4()).upper()}}}",
        "File_CreatingTime": _now(),
        "CreatorSW_Name": "nlosjax",
        "Measurement_Mode": 0,
        "Measurement_SubMode": 0,
        "HistoResult_NumberOfCurves": n,
        "HistResDscr_CurveIndex": list(range(n)),
        "HistResDscr_HistogramBins": [nb] * n,
        "HistResDscr_MDescResolution": [float(r) for r in res],
        "HistResDscr_DataOffset": [0] * n,
    }
    base.update(tags or {})
    header, _ = encode_tags(PHU_MAGIC, base)
    start = len(header)
    base["HistResDscr_DataOffset"] = [start + 4 * nb * i for i in range(n)]
    header2, _ = encode_tags(PHU_MAGIC, base)  # same length: the offsets are Int8 values
    return write_bytes_atomic(path, [header2, np.ascontiguousarray(counts, "<u4").tobytes()])
