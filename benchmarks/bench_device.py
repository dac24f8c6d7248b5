"""Throughput of ``nlosjax.device``: record decoding, histogramming, the emulated pyusb path.

Figures:
  * decoded records per second (and MB/s) of :class:`RecordDecoder` for each record family,
    fed in 1 MiB chunks (records split at chunk ends);
  * histogrammed photons per second (:class:`Histogrammer`, pixel-clock markers);
  * MB/s through the emulated pyusb path: the unmodified pyusb core reading bulk transfers
    from :class:`EmulatedBackend` in the reader thread, raw (bytes only) and full acquisition
    (decode + histogram + drain);
and the machine (CPU model, cores). No JAX.

Run:  python benchmarks/bench_device.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import nlosjax.device as dev
from nlosjax._platform import describe


def machine() -> str:
    return describe(jax_device=False)


def best(fn, repeat=3):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def random_stream(name, n, rng):
    fmt = dev.FORMATS[name]
    is_m = rng.random(n) < 0.01
    t = np.cumsum(rng.integers(0, max(2, fmt.wraparound // 4), n))
    lo, hi = fmt.channel_range
    ch = np.where(is_m, -1, rng.integers(lo, min(hi, lo + 3) + 1, n))
    dt = np.where(is_m, 0, rng.integers(0, fmt.dtime_max + 1, n))
    mk = np.where(is_m, 1, 0)
    if fmt.layout == "picoharp" and not fmt.is_t3:
        t = 16 * np.cumsum(rng.integers(1, 1000, n))
    return dev.encode_records(dev.Events(t, ch, dt, mk), name).tobytes()


def bench_decode(n, chunk=1 << 20):
    rng = np.random.default_rng(0)
    print(f"\n-- decode: {n:.1e} events per family, {chunk >> 10} KiB chunks")
    for name in ("PicoHarpT3", "PicoHarpT2", "HydraHarpT3", "HydraHarp2T3", "HydraHarp2T2",
                 "GenericT3"):
        data = random_stream(name, n, rng)
        mv = memoryview(data)

        def run(mv=mv, name=name):
            dec = dev.RecordDecoder(name)
            for i in range(0, len(mv), chunk):
                dec.feed(mv[i:i + chunk])
            dec.finish()

        t = best(run)
        n_rec = len(data) // 4
        print(f"{name:14s} {n_rec / t / 1e6:7.1f} M records/s  {len(data) / t / 1e6:7.1f} MB/s")


def bench_histogram(n):
    rng = np.random.default_rng(1)
    n_points, n_bins = 64 * 64, 512
    per = n // n_points
    rows = n_points * (per + 1)
    nsync = np.arange(rows)
    is_m = (np.arange(rows) % (per + 1)) == 0
    ev = dev.Events(nsync, np.where(is_m, -1, 0), np.where(is_m, 0, rng.integers(0, 2048, rows)),
                    np.where(is_m, 1, 0))
    chunk = 1 << 18

    def run():
        h = dev.Histogrammer(n_points, n_bins, binning=4)
        for i in range(0, len(ev), chunk):
            h.add(ev[i:i + chunk])

    t = best(run)
    print(f"\n-- histogram: {len(ev):.2e} events into {n_points} x {n_bins}: "
          f"{len(ev) / t / 1e6:.1f} M events/s")


def _scan(photons, n_points=1024, n_ticks=1024, seed=2):
    rates = np.full((n_points, n_ticks), photons / (n_points * n_ticks))
    return dev.SimulatedScan(rates, dwell=20_000, seed=seed)


def _raw(tagger, opts):
    n = 0
    with tagger.stream(**opts) as s:
        stopped = False
        for c in s.chunks(0.01):
            n += len(c)
            if not stopped and tagger.status().source_done:
                s.stop()
                stopped = True
        s.verify()
    return n


def bench_usb(photons):
    scan = _scan(photons)
    print(f"\n-- emulated pyusb path: {scan.n_photons:.2e} photons (the emulator has no bus "
          "bandwidth limit: these are host-side costs)")
    for speed in ("high", "super"):
        unit = dev.EmulatedTagger(scan, speed=speed)
        tagger = dev.OpenTagger.open(backend=dev.EmulatedBackend(unit))
        for kib in (16, 64, 256):
            opts = {"transfer_size": kib * 1024, "n_buffers": 8}
            n_bytes = _raw(tagger, opts)
            t_raw = best(lambda tagger=tagger, opts=opts: _raw(tagger, opts))
            print(f"{speed:5s} speed ({unit.packet_size:4d} B packets), {kib:3d} KiB transfers: "
                  f"raw {n_bytes / t_raw / 1e6:8.1f} MB/s")
        opts = {"transfer_size": 256 * 1024, "n_buffers": 8}

        def full(tagger=tagger, opts=opts):
            h = dev.Histogrammer(scan.n_points, scan.n_ticks,
                                 clock=dev.MarkerClock(start=1, end=4))
            r = dev.acquire(tagger, h, stream_options=opts, poll=0.01)
            if not np.array_equal(r.counts, scan.truth):
                raise RuntimeError("acquisition differs from the emulator's ground truth")

        t_full = best(full)
        print(f"{speed:5s} speed, 256 KiB transfers: acquire (pyusb + decode + histogram + "
              f"drain) {n_bytes / t_full / 1e6:6.1f} MB/s = {n_bytes / 4 / t_full / 1e6:5.1f} M "
              "records/s")
        tagger.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    a = ap.parse_args()
    print("machine:", machine())
    bench_decode(int(1e6 if a.quick else 1e7))
    bench_histogram(int(1e6 if a.quick else 1e7))
    bench_usb(1e6 if a.quick else 1e7)


if __name__ == "__main__":
    main()
