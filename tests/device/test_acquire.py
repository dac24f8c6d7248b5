"""Emulated acquisitions end to end through pyusb: exact ground truth, every fault."""

from __future__ import annotations

import time

import numpy as np
import pytest
from device_helpers import marker_hist, open_unit, small_rates

import nlosjax.device as dev

SMALL = {"transfer_size": 8 * 512, "n_buffers": 4}


def test_million_photons_equal_ground_truth():
    n_side, n_ticks = 32, 1024
    points = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, n_side), np.linspace(-0.5, 0.5, n_side),
                                  indexing="ij"), -1).reshape(-1, 2)
    points = np.concatenate([points, np.zeros((len(points), 1))], 1)
    rates = dev.point_target_rates(points, [0.1, -0.05, 0.6], photons=1.05e6, n_ticks=n_ticks,
                                   resolution=8e-12, t_offset=0.4)
    scan = dev.SimulatedScan(rates, dwell=20_000, seed=123, points_per_line=n_side)
    assert scan.n_photons >= 1_000_000
    unit, tagger = open_unit(scan, resolution=8e-12)
    hist = marker_hist(scan)
    res = dev.acquire(tagger, hist)
    assert res.complete and res.error is None
    np.testing.assert_array_equal(res.counts, scan.truth)  # bin for bin
    np.testing.assert_array_equal(res.counts, unit.truth())
    assert res.n_photons == scan.n_photons == hist.n_photons_kept
    assert res.n_bytes == unit.status().bytes_sent == 4 * res.n_records
    assert res.n_markers == scan.n_points + 1 and res.n_overflows > 0
    tagger.close()


@pytest.mark.parametrize("name", ["GenericT3", "HydraHarpT3", "HydraHarp2T3", "PicoHarpT3",
                                  "TimeHarp260PT3"])
def test_every_t3_family_through_the_emulator(small_scan, name):
    unit, tagger = open_unit(small_scan, record_format=name)
    res = dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    assert res.record_format.name == name and res.complete
    np.testing.assert_array_equal(res.counts, small_scan.truth)
    tagger.close()


def test_records_split_across_short_transfers(small_scan):
    # 1-byte FIFO words and transfers ended at random: records straddle every kind of boundary
    unit, tagger = open_unit(small_scan, word_bytes=1, split_seed=5)
    res = dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    np.testing.assert_array_equal(res.counts, small_scan.truth)
    st = res.stream_stats
    assert st["short_transfers"] > 10 and st["transfers"] > 20


def test_timeouts_mean_no_data_yet(small_scan):
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("timeout", 0, count=5),
                                                 dev.Fault("timeout", 20_001, count=7)])
    res = dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    assert res.complete
    np.testing.assert_array_equal(res.counts, small_scan.truth)
    assert res.stream_stats["timeouts"] >= 12


def test_stall_is_cleared_and_nothing_lost(small_scan):
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("stall", 10_002),
                                                 dev.Fault("stall", 30_000),
                                                 dev.Fault("zlp", 15_000, count=3)])
    res = dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    assert res.complete and res.stream_stats["stalls"] == 2
    assert res.stream_stats["zero_length"] == 3
    np.testing.assert_array_equal(res.counts, small_scan.truth)


@pytest.mark.parametrize("at", [24_000, 24_001, 24_003])
def test_unplug_mid_stream_keeps_everything_received(small_scan, tmp_path, at):
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("unplug", at)])
    hist = marker_hist(small_scan)
    with pytest.raises(dev.AcquisitionError, match="DeviceDisconnectedError") as info:
        dev.acquire(tagger, hist, stream_options=SMALL, record_to=tmp_path / "raw.ptu")
    res = info.value.result
    assert isinstance(res.error, dev.DeviceDisconnectedError) and not res.complete
    assert res.n_bytes == at and res.error.bytes_received == at
    truth = unit.truth(at)
    assert 0 < truth.sum() < small_scan.n_photons
    np.testing.assert_array_equal(res.counts, truth)
    np.testing.assert_array_equal(hist.counts, truth)
    # the raw recording is kept too, cut to whole records
    rec = dev.read_ptu(tmp_path / "raw.ptu")
    assert rec.n_records == at // 4
    h2 = marker_hist(small_scan)
    h2.add(rec)
    np.testing.assert_array_equal(h2.counts, truth)
    if at % 4:
        assert "incomplete record dropped" in str(info.value)


def test_fifo_overflow_ends_the_stream_after_the_data_before(small_scan):
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("fifo_overflow", 30_000)])
    with pytest.raises(dev.AcquisitionError, match="FIFO overflowed") as info:
        dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    res = info.value.result
    assert isinstance(res.error, dev.DeviceOverflowError)
    assert res.n_bytes == 30_000
    np.testing.assert_array_equal(res.counts, unit.truth(30_000))
    st = tagger.status()
    assert st.overflow and st.dropped > 0 and not st.running


def test_usb_babble_overflow(small_scan):
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("babble", 16_384)])
    with pytest.raises(dev.AcquisitionError, match="USB overflow") as info:
        dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    res = info.value.result
    np.testing.assert_array_equal(res.counts, unit.truth(16_384))


def test_corrupt_record_ends_the_stream_after_the_records_before(small_scan):
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("corrupt", 3001)])
    with pytest.raises(dev.AcquisitionError, match="corrupt GenericT3 record #3001") as info:
        dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL)
    res = info.value.result
    assert isinstance(res.error, dev.CorruptRecordError)
    np.testing.assert_array_equal(res.counts, unit.truth(4 * 3001))
    # or skip it: only the corrupt record is lost (it was not a photon of the truth)
    unit, tagger = open_unit(small_scan, faults=[dev.Fault("corrupt", 3001)])
    res = dev.acquire(tagger, marker_hist(small_scan), stream_options=SMALL, on_corrupt="skip")
    assert res.complete and res.n_corrupt == 1
    np.testing.assert_array_equal(res.counts, unit.truth())


def test_slow_consumer_overflows_a_paced_unit(small_scan):
    # the unit produces 4 MB/s into a 32 KiB FIFO; the consumer sleeps: the reader thread runs
    # out of free buffers, the FIFO overruns, and the stream ends with an overflow error
    unit, tagger = open_unit(small_scan, rate=4e6, fifo_bytes=32 * 1024)

    def slow(done, total):
        time.sleep(0.02)

    with pytest.raises(dev.AcquisitionError, match="FIFO overflowed") as info:
        dev.acquire(tagger, marker_hist(small_scan), progress=slow,
                    stream_options={"transfer_size": 2 * 512, "n_buffers": 2})
    res = info.value.result
    assert 0 < res.n_bytes < small_scan.n_photons * 4
    np.testing.assert_array_equal(res.counts, unit.truth(res.n_bytes))


def test_paced_unit_with_a_fast_consumer_and_verified_drain(small_scan):
    unit, tagger = open_unit(small_scan, rate=20e6, fifo_bytes=1 << 20)
    with tagger.stream(**SMALL) as s:
        got = bytearray()
        for chunk in s.chunks(0.01):
            got += chunk
            if len(got) > 20_000 and not s._stopping:
                s.stop()  # stop early: the drain still brings everything produced
        s.verify()
        assert s.final_status.bytes_sent == len(got) and not s.final_status.running
    ev = dev.decode_records(bytes(got), "GenericT3")
    h = marker_hist(small_scan)
    h.add(ev)
    np.testing.assert_array_equal(h.counts, unit.truth(len(got)))


def test_max_seconds_stops_an_incomplete_scan(small_scan):
    unit, tagger = open_unit(small_scan, rate=2e5)  # ~ 0.25 s for the whole stream
    res = dev.acquire(tagger, marker_hist(small_scan), max_seconds=0.05, stream_options=SMALL)
    assert not res.complete and res.error is None and res.n_complete < res.n_total
    np.testing.assert_array_equal(res.counts, unit.truth(res.n_bytes))


def test_live_view_during_acquisition(small_scan):
    import nlosjax as nj

    scan = nj.Scan.confocal(np.zeros((small_scan.n_points, 3)) + [0, 0, 0])
    unit, tagger = open_unit(small_scan, rate=1e6)
    hist = marker_hist(small_scan)
    sums = []
    live = dev.LiveView(hist, every=8, scan=scan, resolution=tagger.resolution,
                        reconstruct=lambda m: float(np.asarray(m.data).sum()),
                        on_update=lambda v: sums.append((v.points_at_refresh,
                                                         v.reconstruction)))
    res = dev.acquire(tagger, hist, live=live, poll=0.005,
                      stream_options={"transfer_size": 2 * 512, "n_buffers": 8})
    assert res.complete and live.n_refreshes >= 3
    assert [p for p, _ in sums] == sorted(p for p, _ in sums)
    assert sums[-1] == (small_scan.n_points, float(small_scan.n_photons))
    m = res.to_measurement(scan)
    np.testing.assert_array_equal(np.asarray(m.data), small_scan.truth)
    assert m.metadata["complete"] == "True"


def test_binning_and_channel_settings_of_the_unit(small_scan):
    unit, tagger = open_unit(small_scan, resolution=4e-12)
    tagger.configure(binning=2)
    n_bins = -(-small_scan.n_ticks // 4)
    res = dev.acquire(tagger, marker_hist(small_scan, n_bins), stream_options=SMALL)
    assert res.resolution == 16e-12
    expect = np.add.reduceat(small_scan.truth, np.arange(0, small_scan.n_ticks, 4), axis=1)
    np.testing.assert_array_equal(res.counts, expect)
    tagger.configure(channels=[5])  # the photons are on channel 0: all filtered in the unit
    res = dev.acquire(tagger, marker_hist(small_scan, n_bins), stream_options=SMALL)
    assert res.counts.sum() == 0 and res.complete


def test_replay_a_recording(small_scan, tmp_path):
    unit, tagger = open_unit(small_scan)
    res = dev.acquire(tagger, marker_hist(small_scan), record_to=tmp_path / "r.ptu",
                      stream_options=SMALL)
    src = dev.PtuSource(tmp_path / "r.ptu", chunk_bytes=1001)
    res2 = dev.acquire(src, marker_hist(small_scan))
    src.close()
    np.testing.assert_array_equal(res2.counts, res.counts)
    assert res2.complete and res2.resolution == res.resolution


def test_t2_sources_are_refused(tmp_path):
    path = dev.write_ptu(tmp_path / "t2.ptu", np.zeros(4, np.uint32), "GenericT2",
                         global_resolution=1e-12)
    src = dev.PtuSource(path)
    with pytest.raises(ValueError, match="T2"):
        dev.acquire(src, dev.Histogrammer(1, 4))
    src.close()


def test_second_acquisition_on_the_same_unit():
    scan = dev.SimulatedScan(small_rates(8, 200, 800), dwell=2000, seed=4)
    unit, tagger = open_unit(scan)
    a = dev.acquire(tagger, marker_hist(scan), stream_options=SMALL)
    b = dev.acquire(tagger, marker_hist(scan), stream_options=SMALL)
    np.testing.assert_array_equal(a.counts, scan.truth)
    np.testing.assert_array_equal(b.counts, scan.truth)
    assert unit.n_starts == 2
