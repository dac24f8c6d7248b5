"""PTU / PHU files written to PicoQuant's specification, read back and by ``ptufile``."""

from __future__ import annotations

import datetime as dt
import struct

import numpy as np
import pytest
from device_helpers import random_events

import nlosjax.device as dev
from nlosjax.device import _ptu

ALL = list(dev.FORMATS)


def _tag_offsets(path):
    """Byte offset of every tag head in a file (walking the header like PicoQuant's demo)."""
    offsets = []
    with open(path, "rb") as fh:
        fh.seek(16)
        while True:
            offsets.append(fh.tell())
            ident, idx, typ, raw = struct.unpack("<32siI8s", fh.read(48))
            if typ in (_ptu.TY_ANSISTRING, _ptu.TY_WIDESTRING, _ptu.TY_BINARYBLOB,
                       _ptu.TY_FLOAT8ARRAY):
                fh.seek(struct.unpack("<q", raw)[0], 1)
            if ident.rstrip(b"\0") == b"Header_End":
                return offsets, fh.tell()


@pytest.mark.parametrize("name", ALL)
def test_read_ptu_roundtrip(tmp_path, name):
    rng = np.random.default_rng(11)
    ev = random_events(name, 2500, rng)
    fmt = dev.FORMATS[name]
    path = dev.write_ptu(tmp_path / "x.ptu", ev, fmt, resolution=4e-12,
                         global_resolution=1e-7 if fmt.is_t3 else 4e-12)
    data = dev.read_ptu(path)
    assert data == ev
    assert data.record_format is fmt and data.nsync.dtype == np.int64
    assert data.resolution == 4e-12
    assert data["nsync"] is data.nsync
    assert data.n_records == dev.encode_records(ev, fmt).size
    offsets, end = _tag_offsets(path)
    assert all(o % 8 == 0 for o in offsets)  # tags start on 8-byte boundaries


@pytest.mark.parametrize("name", ALL)
def test_against_ptufile(tmp_path, name):
    ptufile = pytest.importorskip("ptufile")
    rng = np.random.default_rng(5)
    ev = random_events(name, 3000, rng)
    fmt = dev.FORMATS[name]
    path = dev.write_ptu(tmp_path / "y.ptu", ev, fmt, resolution=8e-12,
                         global_resolution=1e-7 if fmt.is_t3 else 8e-12)
    mine = dev.read_ptu(path)
    with ptufile.PtuFile(path) as f:
        assert f.type == ptufile.PqFileType.PTU
        assert int(f.record_type) == fmt.rectype
        assert f.number_records == mine.n_records
        ref = f.decode_records()
    ref = ref[(ref["channel"] >= 0) | (ref["marker"] > 0)]  # ptufile keeps overflow rows
    assert len(ref) == len(mine)
    is_m = mine.marker > 0
    t = ref["time"].astype(np.int64)
    if fmt.layout == "picoharp" and not fmt.is_t3:
        t = np.where(is_m, t & ~0xF, t)  # ptufile keeps the marker bits in the time
    np.testing.assert_array_equal(t, mine.nsync)
    np.testing.assert_array_equal(ref["marker"], mine.marker)
    np.testing.assert_array_equal(ref["channel"][is_m], -1)
    ch = mine.channel[~is_m].astype(np.int64)
    # ptufile numbers photon channels from 0: PicoHarp T3 routes 1..4, HydraHarp-style T2
    # inputs are channel + 1 here (0 = sync, which ptufile also calls 0)
    if fmt.layout == "picoharp" and fmt.is_t3:
        ch = ch - 1
    elif fmt.layout == "hydraharp" and not fmt.is_t3:
        ch = np.maximum(ch - 1, 0)
    np.testing.assert_array_equal(ref["channel"][~is_m], ch)
    if fmt.is_t3:
        np.testing.assert_array_equal(ref["dtime"][~is_m], mine.dtime[~is_m])


def test_phu_roundtrip_and_ptufile(tmp_path):
    counts = np.random.default_rng(2).integers(0, 2**31, (3, 1024))
    path = dev.write_phu(tmp_path / "h.phu", counts, [4e-12, 8e-12, 16e-12])
    h = dev.read_phu(path)
    np.testing.assert_array_equal(h.counts, counts)
    np.testing.assert_array_equal(h.resolution, [4e-12, 8e-12, 16e-12])
    assert h.n_curves == 3 and h.tags["HistoResult_NumberOfCurves"] == 3
    ptufile = pytest.importorskip("ptufile")
    with ptufile.PhuFile(path) as f:
        np.testing.assert_array_equal(np.asarray(f.histograms(asxarray=False)), counts)


def test_tag_types_roundtrip(tmp_path):
    when = dt.datetime(2024, 5, 17, 13, 45, 10)
    tags = {
        "File_Comment": "hidden room, 2nd try é",
        "Flag": True,
        "Count": -42,
        "Value": 2.5,
        "When": when,
        "Blob": b"\x01\x02\x03",
        "Array": np.array([1.0, 2.5, -3.0]),
        "Indexed": [10, 20, 30],
        "Nothing": None,
    }
    path = dev.write_ptu(tmp_path / "t.ptu", np.zeros(0, np.uint32), "GenericT3",
                         resolution=1e-12, global_resolution=1e-7, tags=tags)
    t = dev.read_ptu(path).tags
    assert t["File_Comment"] == tags["File_Comment"]
    assert t["Flag"] is True and t["Count"] == -42 and t["Value"] == 2.5
    assert abs((t["When"] - when).total_seconds()) < 1e-3
    assert t["Blob"][:3] == b"\x01\x02\x03"
    assert t["Array"] == (1.0, 2.5, -3.0)
    assert t["Indexed"] == [10, 20, 30]
    assert t["Nothing"] is None
    assert t["TTResultFormat_TTTRRecType"] == 0x00010307 and t["TTResult_NumberOfRecords"] == 0


def test_wide_string_tag_written_by_hand(tmp_path):
    text = "Ωmega".encode("utf-16-le") + b"\0\0"
    text += bytes(-len(text) % 8)
    header = (_ptu.PTU_MAGIC + b"1.0.00\0\0"
              + struct.pack("<32siIq", b"Name", -1, _ptu.TY_WIDESTRING, len(text)) + text
              + struct.pack("<32siIq", b"TTResultFormat_TTTRRecType", -1, _ptu.TY_INT8,
                            0x00010307)
              + struct.pack("<32siId", b"MeasDesc_GlobalResolution", -1, _ptu.TY_FLOAT8, 1e-7)
              + struct.pack("<32siIq", b"Header_End", -1, _ptu.TY_EMPTY8, 0))
    path = tmp_path / "w.ptu"
    path.write_bytes(header + np.asarray([0x00000401], np.uint32).tobytes())
    d = dev.read_ptu(path)
    assert d.tags["Name"] == "Ωmega"
    assert d.nsync.tolist() == [1] and d.dtime.tolist() == [1]


def test_bad_magic_and_truncated_files(tmp_path):
    bad = tmp_path / "bad.ptu"
    bad.write_bytes(b"NOTAFILE" + bytes(100))
    with pytest.raises(ValueError, match="not a PicoQuant PQTTTR"):
        dev.read_ptu(bad)
    path = dev.write_ptu(tmp_path / "ok.ptu", np.arange(100, dtype=np.uint32), "GenericT3",
                         resolution=1e-12, global_resolution=1e-7)
    raw = path.read_bytes()
    cut = tmp_path / "cut.ptu"
    cut.write_bytes(raw[:-40])
    with pytest.raises(dev.TruncatedRecordError, match="declares 100 records"):
        dev.read_ptu(cut)
    assert len(dev.read_ptu(cut, strict=False)) == 90
    head = tmp_path / "head.ptu"
    head.write_bytes(raw[:200])
    with pytest.raises(ValueError, match="truncated"):
        dev.read_ptu(head)


def test_ptu_writer_streaming(tmp_path):
    ev = random_events("GenericT3", 5000, np.random.default_rng(4))
    data = dev.encode_records(ev, "GenericT3").tobytes()
    path = tmp_path / "s.ptu"
    with dev.PtuWriter(path, "GenericT3", resolution=5e-12, global_resolution=2.5e-8) as w:
        for i in range(0, len(data), 777):
            w.write(data[i:i + 777])
    d = dev.read_ptu(path)
    assert d == ev and d.tags["TTResult_NumberOfRecords"] == len(data) // 4
    assert d.tags["TTResult_SyncRate"] == 40_000_000
    np.testing.assert_allclose(d.times()[:3], ev.nsync[:3] * 2.5e-8 + ev.dtime[:3] * 5e-12)
    # a partial record at the end is either dropped or refused
    w = dev.PtuWriter(tmp_path / "p.ptu", "GenericT3", resolution=5e-12, global_resolution=1e-7)
    w.write(data[:10])
    w.close(drop_partial=True)
    assert len(dev.read_ptu(tmp_path / "p.ptu")) + 0 == len(dev.decode_records(data[:8],
                                                                              "GenericT3"))
    w = dev.PtuWriter(tmp_path / "q.ptu", "GenericT3", resolution=5e-12, global_resolution=1e-7)
    w.write(data[:10])
    with pytest.raises(dev.TruncatedRecordError):
        w.close()
    assert not (tmp_path / "q.ptu").exists()


def test_write_ptu_argument_checks(tmp_path):
    with pytest.raises(ValueError, match="T3 records need"):
        dev.write_ptu(tmp_path / "a.ptu", np.zeros(1, np.uint32), "GenericT3",
                      global_resolution=1e-7)
    with pytest.raises(ValueError, match="set from the records"):
        dev.write_ptu(tmp_path / "a.ptu", np.zeros(1, np.uint32), "GenericT2",
                      global_resolution=1e-12, tags={"TTResult_NumberOfRecords": 5})
