"""Events to per-point histograms: clocks, binning, rectification, live view."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import nlosjax.device as dev


def E(*rows):
    """Events from (nsync, channel, dtime, marker) rows."""
    a = np.asarray(rows, np.int64).reshape(-1, 4)
    return dev.Events(a[:, 0], a[:, 1], a[:, 2], a[:, 3])


def test_marker_clock_by_hand():
    ev = E(
        (0, 0, 3, 0),  # before the first pixel marker: dropped
        (10, -1, 0, 1),  # point 0
        (11, 0, 2, 0), (12, 0, 2, 0), (13, 0, 5, 0),
        (20, -1, 0, 3),  # pixel (bit 1) and line (bit 2): point 1
        (21, 0, 0, 0),
        (30, -1, 0, 4),  # end marker: point 1 ends, nothing open
        (31, 0, 1, 0),  # dropped
        (40, -1, 0, 1),  # point 2
        (41, 0, 7, 0),  # dtime 7 is outside 6 bins: dropped
        (42, 0, 4, 0),
    )
    h = dev.Histogrammer(3, 6, clock=dev.MarkerClock(start=1, end=4))
    assert h.add(ev) == 5
    expect = np.zeros((3, 6), np.int64)
    expect[0, 2] = 2
    expect[0, 5] = 1
    expect[1, 0] = 1
    expect[2, 4] = 1
    np.testing.assert_array_equal(h.counts, expect)
    assert h.n_complete == 2 and not h.done  # point 2 is still open
    h.add(E((50, -1, 0, 4)))
    assert h.n_complete == 3 and h.done
    assert h.n_photons_seen == 8 and h.n_photons_kept == 5


def _random_marker_stream(rng, n_points, n_ticks, photons_per_point=30):
    rows = []
    t = 5
    for p in range(n_points):
        rows.append((t, -1, 0, 1 | (2 if p % 4 == 0 else 0)))
        for _ in range(rng.poisson(photons_per_point)):
            t += int(rng.integers(0, 3))
            rows.append((t, int(rng.integers(0, 3)), int(rng.integers(0, n_ticks)), 0))
        t += 7
    rows.append((t, -1, 0, 4))
    return E(*rows)


def test_chunking_does_not_change_the_histograms():
    rng = np.random.default_rng(0)
    ev = _random_marker_stream(rng, 40, 50)
    ref = dev.Histogrammer(40, 50, clock=dev.MarkerClock(start=1, end=4))
    ref.add(ev)
    assert ref.done and ref.counts.sum() == ev.n_photons
    for _ in range(5):
        cuts = np.sort(rng.integers(0, len(ev), 12))
        h = dev.Histogrammer(40, 50, clock=dev.MarkerClock(start=1, end=4))
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(ev)], strict=True):
            h.add(ev[a:b])
        np.testing.assert_array_equal(h.counts, ref.counts)
        assert h.n_complete == 40


def test_binning_offset_channels_shifts_order():
    ev = E((0, -1, 0, 1), (1, 0, 10, 0), (2, 1, 11, 0), (3, 2, 17, 0), (4, -1, 0, 1),
           (5, 0, 10, 0), (6, 0, 14, 0), (7, -1, 0, 4))
    h = dev.Histogrammer(2, 3, clock=dev.MarkerClock(start=1, end=4), binning=2, offset=10,
                         channels=[0, 2], shifts=[0, 2], order=[1, 0])
    h.add(ev)
    # point 0 fills pair 1 (shift 2): dtime 10 -> -2 dropped, 17 -> (17-12)//2 = 2
    # point 1 fills pair 0 (shift 0): dtime 10 -> 0, 14 -> 2; channel 1 dropped
    np.testing.assert_array_equal(h.counts, [[1, 0, 1], [0, 0, 1]])
    t0, w, n = h.time_axis_params(4e-12)
    assert n == 3
    np.testing.assert_allclose([t0, w], [10 * dev.C * 4e-12, 2 * dev.C * 4e-12])


def test_frames_accumulate():
    rows = []
    for f in range(3):
        for p in range(2):
            rows += [(100 * f + 10 * p, -1, 0, 1), (100 * f + 10 * p + 1, 0, p + f, 0)]
    rows.append((999, -1, 0, 4))
    h = dev.Histogrammer(2, 4, frames=2)
    assert isinstance(h.clock, dev.MarkerClock)
    h.add(E(*rows))
    # frames 0 and 1 accumulate; frame 2 is beyond frames=2 and dropped
    np.testing.assert_array_equal(h.counts, [[1, 1, 0, 0], [0, 1, 1, 0]])
    assert h.done and h.n_total == 4


def test_line_clock():
    clock = dev.LineClock(points_per_line=3, dwell=10, line=2, delay=5)
    h = dev.Histogrammer(6, 4, clock=clock)
    ev = E((0, -1, 0, 2), (4, 0, 1, 0),  # inside the delay: dropped
           (5, 0, 1, 0), (14, 0, 2, 0), (15, 0, 3, 0), (34, 0, 0, 0), (35, 0, 0, 0),
           (100, -1, 0, 2), (125, 0, 3, 0))
    h.add(ev)
    np.testing.assert_array_equal(h.counts[:, :], [[0, 1, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0],
                                                   [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]])
    # line 1 started at 100: by t = 125 its points 0 and 1 (ending at 115, 125) are complete
    assert h.n_complete == 3 + 2
    h.add(E((135, 0, 0, 0)))
    assert h.done


def test_dwell_clock_start_marker_and_fixed_start():
    h = dev.Histogrammer(3, 2, clock=dev.DwellClock(dwell=10, start_marker=8))
    h.add(E((1, 0, 0, 0), (3, -1, 0, 8), (3, 0, 1, 0), (12, 0, 0, 0), (13, 0, 1, 0)))
    # t0 = 3: nsync 3 and 12 fall in point 0, 13 in point 1
    np.testing.assert_array_equal(h.counts, [[1, 1], [0, 1], [0, 0]])
    assert h.n_complete == 1  # nsync 13 is past the end of point 0
    h.add(E((25, 0, 0, 0), (40, 0, 1, 0)))  # 25 in point 2; 40 beyond the scan: dropped
    np.testing.assert_array_equal(h.counts, [[1, 1], [0, 1], [1, 0]])
    assert h.done
    h2 = dev.Histogrammer(2, 2, clock=dev.DwellClock(dwell=5, start=100))
    h2.add(E((99, 0, 0, 0), (100, 0, 0, 0), (109, 0, 1, 0)))
    np.testing.assert_array_equal(h2.counts, [[1, 0], [0, 1]])
    assert h2.n_complete == 1


def test_large_chunks_use_bincount_path():
    rng = np.random.default_rng(3)
    n = 200_000
    ev = dev.Events(np.arange(n) // 1000, np.zeros(n), rng.integers(0, 8, n),
                    np.zeros(n, np.int64))
    h = dev.Histogrammer(4, 8, clock=dev.DwellClock(dwell=50, start=0))
    h.add(ev)
    p = (np.arange(n) // 1000) // 50
    expect = np.zeros((4, 8), np.int64)
    np.add.at(expect, (p, ev.dtime), 1)
    np.testing.assert_array_equal(h.counts, expect)


def test_rectification_shifts():
    lasers = np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])
    sensors = np.array([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0]])
    lo, so = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, -2.0])
    res = 4e-12
    s = dev.rectification_shifts(lasers, sensors, res, laser_origin=lo, sensor_origin=so,
                                 delay=0.25)
    d = 0.25 + np.linalg.norm(lasers - lo, axis=1) + np.linalg.norm(sensors - so, axis=1)
    np.testing.assert_array_equal(s, np.rint(d / (dev.C * res)))
    assert s.dtype == np.int64
    assert dev.rectification_shifts(lasers, sensors, res).tolist() == [0, 0]
    with pytest.raises(ValueError, match="n_pairs, 3"):
        dev.rectification_shifts(lasers[:, :2], sensors, res)


def test_argument_checks():
    with pytest.raises(ValueError, match="permutation"):
        dev.Histogrammer(3, 4, order=[0, 0, 1])
    with pytest.raises(ValueError, match="shifts"):
        dev.Histogrammer(3, 4, shifts=[0.5, 1, 2])
    with pytest.raises(ValueError, match="MarkerClock, LineClock or DwellClock"):
        dev.Histogrammer(3, 4, clock="pixel")
    with pytest.raises(ValueError):
        dev.MarkerClock(start=0)


def test_to_measurement_and_live_view():
    import nlosjax as nj

    scan = nj.Scan.confocal(nj.Scan.grid((0, 0), 1.0, (2, 2)), grid_shape=(2, 2))
    h = dev.Histogrammer(4, 8)
    seen = []
    live = dev.LiveView(h, every=2, scan=scan, resolution=8e-12,
                        reconstruct=lambda m: float(np.asarray(m.data).sum()),
                        on_update=lambda v: seen.append(v.points_at_refresh))
    rows = []
    for p in range(4):
        rows += [(10 * p, -1, 0, 1), (10 * p + 1, 0, p, 0), (10 * p + 2, 0, 7, 0)]
    ev = E(*rows, (99, -1, 0, 1))
    h.add(ev[:7])  # points 0, 1 complete
    assert live.update() and live.reconstruction == 4.0 and seen == [2]
    assert not live.update()  # no new complete point
    h.add(ev[7:])
    assert live.update() and live.reconstruction == 8.0 and live.n_refreshes == 2
    m = h.to_measurement(scan, 8e-12, meta={"run": "7"})
    assert m.data.shape == (4, 8) and float(m.data.sum()) == 8.0
    np.testing.assert_allclose(float(m.time.bin_width), dev.C * 8e-12)
    assert m.metadata["run"] == "7" and m.metadata["source"] == "nlosjax.device"
    np.testing.assert_array_equal(live.counts(), h.counts)
    with pytest.raises(ValueError, match="pairs"):
        h.to_measurement(nj.Scan.confocal(np.zeros((3, 3))), 8e-12)


def test_snapshot_while_filling_from_another_thread():
    rng = np.random.default_rng(9)
    h = dev.Histogrammer(1, 16, clock=dev.DwellClock(dwell=10**9, start=0))
    totals = []
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            c, _ = h.snapshot()
            totals.append(int(c.sum()))

    th = threading.Thread(target=reader)
    th.start()
    for i in range(200):
        n = 500
        h.add(dev.Events(np.full(n, i), np.zeros(n), rng.integers(0, 16, n), np.zeros(n)))
    stop.set()
    th.join()
    assert totals and all(t % 500 == 0 for t in totals)  # never a half-added chunk
    assert totals == sorted(totals) and h.counts.sum() == 100_000
