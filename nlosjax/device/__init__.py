"""``nlosjax.device``: TCSPC time taggers to nlosjax arrays (never imports JAX).

- Decoders of PicoQuant T2/T3 records (PicoHarp, HydraHarp v1/v2, TimeHarp 260, MultiHarp,
  PicoHarp 330): :class:`RecordDecoder` (stateful across chunks), :func:`decode_records`,
  :func:`encode_records`.
- PicoQuant files: :func:`read_ptu` (events ``nsync``, ``channel``, ``dtime``, ``marker``),
  :func:`read_phu`, :func:`write_ptu`, :class:`PtuWriter`, :func:`write_phu`.
- Histograms per scan point: :class:`Histogrammer` with a :class:`MarkerClock`,
  :class:`LineClock` or :class:`DwellClock`; :func:`rectification_shifts`; :class:`LiveView`.
- Units: :class:`OpenTagger` (the open USB protocol of ``PROTOCOL.md``, through pyusb),
  :class:`VendorTagger` + :class:`PicoQuantLibrary` (a vendor library through ctypes),
  :class:`PtuSource` (a recorded file); :func:`acquire` runs any of them into histograms.
- The emulator: :class:`EmulatedBackend` (a pyusb backend) with :class:`EmulatedTagger` units
  streaming a :class:`SimulatedScan`.

Times stay int64 numpy arrays here; only :meth:`Histogrammer.to_measurement` hands JAX float
counts (imported then, not at import time).
"""

from ._acquire import AcquisitionResult, PtuSource, acquire
from ._emulator import (
    MARKER_END,
    MARKER_LINE,
    MARKER_PIXEL,
    EmulatedBackend,
    EmulatedTagger,
    Fault,
    SimulatedScan,
    point_target_rates,
)
from ._errors import (
    AcquisitionError,
    CorruptRecordError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceOverflowError,
    StreamEndedError,
    TruncatedRecordError,
)
from ._histogram import (
    C,
    DwellClock,
    Histogrammer,
    LineClock,
    LiveView,
    MarkerClock,
    rectification_shifts,
)
from ._protocol import (
    DEFAULT_PID,
    DEFAULT_VID,
    PROTOCOL_VERSION,
    DeviceInfo,
    DeviceStatus,
    OpenTagger,
    RecordStream,
    find_taggers,
)
from ._ptu import (
    PhuData,
    PtuData,
    PtuFile,
    PtuWriter,
    open_ptu,
    read_phu,
    read_ptu,
    write_phu,
    write_ptu,
)
from ._records import (
    FORMATS,
    Events,
    RecordDecoder,
    RecordFormat,
    decode_records,
    encode_records,
    record_format,
)
from ._transport import BulkReader, StreamStats, find_libusb_backend
from ._vendor import PROFILES, LibraryProfile, PicoQuantLibrary, VendorLibrary, VendorTagger

__all__ = [
    "AcquisitionError",
    "AcquisitionResult",
    "BulkReader",
    "C",
    "CorruptRecordError",
    "DEFAULT_PID",
    "DEFAULT_VID",
    "DeviceDisconnectedError",
    "DeviceError",
    "DeviceInfo",
    "DeviceOverflowError",
    "DeviceStatus",
    "DwellClock",
    "EmulatedBackend",
    "EmulatedTagger",
    "Events",
    "FORMATS",
    "Fault",
    "Histogrammer",
    "LibraryProfile",
    "LineClock",
    "LiveView",
    "MARKER_END",
    "MARKER_LINE",
    "MARKER_PIXEL",
    "MarkerClock",
    "OpenTagger",
    "PROFILES",
    "PROTOCOL_VERSION",
    "PhuData",
    "PicoQuantLibrary",
    "PtuData",
    "PtuFile",
    "PtuSource",
    "PtuWriter",
    "RecordDecoder",
    "RecordFormat",
    "RecordStream",
    "SimulatedScan",
    "StreamEndedError",
    "StreamStats",
    "TruncatedRecordError",
    "VendorLibrary",
    "VendorTagger",
    "acquire",
    "decode_records",
    "encode_records",
    "find_libusb_backend",
    "find_taggers",
    "open_ptu",
    "point_target_rates",
    "read_phu",
    "read_ptu",
    "record_format",
    "rectification_shifts",
    "write_phu",
    "write_ptu",
]
