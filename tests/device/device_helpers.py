"""Helpers shared by the device tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import numpy as np

import nlosjax.device as dev


def small_rates(n_points=48, n_ticks=600, photons=12_000, seed=0):
    """A simple transient: background plus a 20-tick peak whose position varies by point."""
    rng = np.random.default_rng(seed)
    rates = np.full((n_points, n_ticks), 0.2 * photons / (n_points * n_ticks))
    peak = rng.integers(50, n_ticks - 60, n_points)
    for p in range(n_points):
        rates[p, peak[p]:peak[p] + 20] += 0.8 * photons / (n_points * 20)
    return rates


def open_unit(scan, **kw):
    """An emulated unit streaming ``scan`` and an OpenTagger on it (through the pyusb core)."""
    unit = dev.EmulatedTagger(scan, **kw)
    tagger = dev.OpenTagger.open(backend=dev.EmulatedBackend(unit))
    return unit, tagger


def marker_hist(scan, n_bins=None, **kw):
    """A Histogrammer for ``scan``: pixel clock on marker 1, end of scan on marker bits 4."""
    n_bins = scan.n_ticks if n_bins is None else n_bins
    return dev.Histogrammer(scan.n_points, n_bins, clock=dev.MarkerClock(start=1, end=4), **kw)


def reference_decode(words, fmt):
    """Record-by-record decoder written from PicoQuant's demo code (independent of the
    vectorised one): list of (nsync, channel, dtime, marker)."""
    fmt = dev.record_format(fmt)
    out = []
    ofl = 0
    for w in (int(x) for x in words):
        if fmt.layout == "picoharp" and fmt.is_t3:
            ch, dt, ns = w >> 28, (w >> 16) & 0xFFF, w & 0xFFFF
            if ch == 15:
                if dt == 0:
                    ofl += 65536
                else:
                    out.append((ofl + ns, -1, 0, dt))
            elif 1 <= ch <= 4:  # the demo flags other channels as illegal
                out.append((ofl + ns, ch, dt, 0))
        elif fmt.layout == "picoharp":
            ch, tt = w >> 28, w & 0x0FFFFFFF
            if ch == 15:
                m = tt & 0xF
                if m == 0:
                    ofl += 210698240
                else:
                    out.append((ofl + (tt & ~0xF), -1, 0, m))
            elif ch <= 4:
                out.append((ofl + tt, ch, 0, 0))
        else:
            special, ch = w >> 31, (w >> 25) & 0x3F
            if fmt.is_t3:
                dt, tt = (w >> 10) & 0x7FFF, w & 0x3FF
            else:
                dt, tt = 0, w & 0x1FFFFFF
            if special:
                if ch == 63:
                    n = 1 if (fmt.version == 1 or tt == 0) else tt
                    ofl += n * fmt.wraparound
                elif 1 <= ch <= 15:
                    out.append((ofl + tt, -1, 0, ch))
                elif ch == 0 and not fmt.is_t3:
                    out.append((ofl + tt, 0, 0, 0))
            else:
                out.append((ofl + tt, ch if fmt.is_t3 else ch + 1, dt, 0))
    return out


def as_tuples(events):
    return list(zip(events.nsync.tolist(), events.channel.tolist(), events.dtime.tolist(),
                    events.marker.tolist(), strict=True))


def random_events(fmt, n, rng, marker_fraction=0.1, max_gap=None):
    """Valid random events of ``fmt`` in stream order (times spanning many overflows)."""
    fmt = dev.record_format(fmt)
    max_gap = 3 * fmt.wraparound if max_gap is None else max_gap
    is_m = rng.random(n) < marker_fraction
    t = np.cumsum(rng.integers(0, max_gap, n))
    lo, hi = fmt.channel_range
    ch = np.where(is_m, -1, rng.integers(lo, hi + 1, n))
    dt = np.where(is_m, 0, rng.integers(0, fmt.dtime_max + 1, n))
    mk = np.where(is_m, rng.integers(1, 16, n), 0)
    if fmt.layout == "picoharp" and not fmt.is_t3:
        # PicoHarp T2 markers carry no low 4 time bits: markers on multiples of 16, photons
        # anywhere up to the next multiple
        base = 16 * np.cumsum(rng.integers(1, max_gap // 16, n))
        t = np.where(is_m, base, base + rng.integers(0, 16, n))
    return dev.Events(t, ch, dt, mk)
