"""``nlosjax acquire``: capture histograms from a time tagger (or its emulator) to a file.

Examples::

    nlosjax acquire --emulate --grid 32 32 --width 1.0 --photons 1e6 --out capture.h5
    nlosjax acquire --vid 0x1209 --pid 0x0001 --grid 64 64 --width 2.0 --out capture.h5
    nlosjax acquire --from-ptu scan.ptu --grid 64 64 --width 2.0 --out capture.h5

The scan is a confocal grid of ``--grid NX NY`` points over ``--width`` metres centred on
``--center`` in the wall plane z = 0, acquired in the point order of ``Scan.grid`` (x-major);
the histograms have ``--bins`` bins of ``--binning`` dtime units from ``--offset``.
The capture is written with ``nlosjax.save`` (tal HDF5) when ``nlosjax.io`` provides it, else
as a plain HDF5 file (datasets ``data`` (n_pairs, n_bins), ``sensor_points``,
``laser_points``; attributes ``t0``, ``bin_width``, ``n_bins`` in metres and the provenance).

Exit status (:class:`nlosjax.cli.ExitCode`): 0 complete; 1 stopped by ``--max-seconds`` (the
incomplete capture is written); 2 conflicting options; 3 a damaged PTU recording; 5 no unit
(or no libusb) found, or a device error during the acquisition (what arrived is written).
"""

from __future__ import annotations

import sys

__all__ = ["register", "acquire_command", "save_capture"]


def _int(text: str) -> int:
    return int(text, 0)


def register(subparsers):
    """Add the ``acquire`` sub-command to an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "acquire", help="capture TCSPC histograms from a USB time tagger (or an emulated one)",
        description=__doc__.split("\n\n")[0])
    src = p.add_argument_group("source (one of)")
    src.add_argument("--emulate", action="store_true",
                     help="use an emulated open-protocol unit (through pyusb) streaming a "
                          "simulated point target")
    src.add_argument("--vid", type=_int, default=None, help="USB vendor id of an open-protocol "
                     "unit (default 0x1209)")
    src.add_argument("--pid", type=_int, default=None, help="USB product id (default 0x0001)")
    src.add_argument("--serial", default=None, help="serial number of the unit")
    src.add_argument("--from-ptu", default=None, metavar="FILE",
                     help="histogram a recorded PicoQuant PTU file instead")
    g = p.add_argument_group("scan")
    g.add_argument("--grid", type=int, nargs=2, default=(16, 16), metavar=("NX", "NY"))
    g.add_argument("--width", type=float, default=1.0, help="grid full width (m)")
    g.add_argument("--center", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"))
    g.add_argument("--frames", type=int, default=1, help="repeated scans to accumulate")
    c = p.add_argument_group("point clock")
    c.add_argument("--clock", choices=("pixel", "line", "dwell"), default="pixel",
                   help="points delimited by a pixel clock, a line clock + dwell, or a dwell")
    c.add_argument("--pixel-marker", type=int, default=1, help="marker bits of the pixel clock")
    c.add_argument("--end-marker", type=int, default=4,
                   help="marker bits ending a point (0: none)")
    c.add_argument("--line-marker", type=int, default=2, help="marker bits of the line clock")
    c.add_argument("--dwell", type=int, default=20000,
                   help="point dwell in sync periods (line/dwell clocks; emulated scan)")
    h = p.add_argument_group("histograms")
    h.add_argument("--bins", type=int, default=512)
    h.add_argument("--binning", type=int, default=4, help="dtime units per bin")
    h.add_argument("--offset", type=int, default=0, help="dtime of the start of bin 0")
    h.add_argument("--channel", type=int, action="append", default=None,
                   help="photon channel to keep (repeatable; default all)")
    e = p.add_argument_group("emulation")
    e.add_argument("--photons", type=float, default=2e5, help="expected photons of the scan")
    e.add_argument("--target", type=float, nargs=3, default=(0.1, -0.05, 0.6),
                   metavar=("X", "Y", "Z"), help="hidden point target (m)")
    e.add_argument("--record-format", default="GenericT3")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--fault", action="append", default=None, metavar="KIND@OFFSET",
                   help="inject an emulator fault (timeout, stall, unplug, fifo_overflow, "
                        "babble, zlp at a byte offset; corrupt at a record index)")
    o = p.add_argument_group("output")
    o.add_argument("--out", required=True, help="output capture file (HDF5)")
    o.add_argument("--ptu", default=None, metavar="FILE", help="also record the raw records")
    o.add_argument("--max-seconds", type=float, default=None)
    o.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=acquire_command)
    return p


def _clock(args):
    from . import _histogram as H

    if args.clock == "pixel":
        return H.MarkerClock(start=args.pixel_marker, end=args.end_marker)
    if args.clock == "line":
        return H.LineClock(points_per_line=args.grid[1], dwell=args.dwell, line=args.line_marker)
    return H.DwellClock(dwell=args.dwell, start_marker=args.pixel_marker)


def _faults(specs):
    from ._emulator import Fault

    out = []
    for spec in specs or []:
        kind, _, at = spec.partition("@")
        if not at:
            raise ValueError(f"--fault: expected KIND@OFFSET, got {spec!r}")
        out.append(Fault(kind, int(at, 0)))
    return out


def _source(args, points):
    from . import _emulator as E
    from ._acquire import PtuSource
    from ._protocol import DEFAULT_PID, DEFAULT_VID, OpenTagger

    chosen = sum([bool(args.emulate), args.from_ptu is not None,
                  args.vid is not None or args.pid is not None])
    if chosen > 1:
        raise ValueError("acquire: choose one source: --emulate, --vid/--pid, or --from-ptu")
    if args.from_ptu is not None:
        return PtuSource(args.from_ptu), None
    if args.emulate:
        res = 8e-12
        n_ticks = args.offset + args.bins * args.binning
        rates = E.point_target_rates(points, args.target, photons=args.photons, n_ticks=n_ticks,
                                     resolution=res)
        rates = rates / args.frames
        if args.frames > 1:
            import numpy as np

            rates = np.tile(rates, (args.frames, 1))
        scan = E.SimulatedScan(rates, dwell=args.dwell, seed=args.seed,
                               points_per_line=args.grid[1])
        unit = E.EmulatedTagger(scan, record_format=args.record_format, resolution=res,
                                faults=_faults(args.fault))
        return OpenTagger.open(backend=E.EmulatedBackend(unit)), unit
    if args.fault:
        raise ValueError("--fault needs --emulate")
    vid = DEFAULT_VID if args.vid is None else args.vid
    pid = DEFAULT_PID if args.pid is None else args.pid
    return OpenTagger.open(vid, pid, serial=args.serial), None


def save_capture(path, measurement) -> str:
    """Write a Measurement: ``nlosjax.save`` if ``nlosjax.io`` provides it, else plain HDF5.

    Returns
    -------
    str
        ``"nlosjax.save"`` or ``"hdf5-fallback"``.
    """
    import numpy as np

    try:
        from nlosjax.io import save
    except ImportError:
        save = None
    if save is not None:
        save(path, measurement)
        return "nlosjax.save"
    from nlosjax.io.atomic import write_hdf5_atomic

    scan, time = measurement.scan, measurement.time
    datasets = {"data": np.asarray(measurement.data, np.float64),
                "sensor_points": np.asarray(scan.sensors, np.float64),
                "laser_points": np.asarray(scan.lasers, np.float64)}
    attrs = {"t0": float(time.t0), "bin_width": float(time.bin_width),
             "n_bins": int(time.n_bins), "scan_kind": scan.kind,
             "grid_shape": np.asarray(scan.grid_shape or (), np.int64),
             "format": "nlosjax.device capture (plain HDF5; lengths in metres, time as "
                       "optical path)"}
    attrs.update({f"meta_{k}": v for k, v in measurement.metadata.items()})
    write_hdf5_atomic(path, datasets, attrs)
    return "hdf5-fallback"


def acquire_command(args) -> int:
    import numpy as np

    from nlosjax.geometry import Scan

    from ._acquire import acquire
    from ._errors import AcquisitionError, DeviceError
    from ._histogram import Histogrammer

    nx, ny = args.grid
    points = np.asarray(Scan.grid(tuple(args.center), args.width, (nx, ny)))
    from nlosjax.cli import ExitCode, exit_code_for

    try:
        source, unit = _source(args, points)
    except DeviceError as exc:
        print(f"nlosjax acquire: error: {exc}", file=sys.stderr)
        return exit_code_for(exc)
    n = nx * ny
    hist = Histogrammer(n, args.bins, clock=_clock(args), binning=args.binning,
                        offset=args.offset, channels=args.channel, frames=args.frames)
    bar = None
    progress = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=hist.n_total, unit="pt", file=sys.stderr, desc="acquire")

        def progress(done, total):
            bar.update(done - bar.n)

    err = None
    try:
        result = acquire(source, hist, progress=progress, max_seconds=args.max_seconds,
                         record_to=args.ptu)
    except AcquisitionError as exc:
        err = exc
        result = exc.result
    finally:
        if bar is not None:
            bar.close()
        if hasattr(source, "close"):
            source.close()
    scan = Scan.confocal(points, grid_shape=(nx, ny))
    meta = {"acquired_with": "nlosjax acquire" + (" --emulate" if args.emulate else "")}
    how = save_capture(args.out, result.to_measurement(scan, meta))
    print(f"acquire: {result.histogrammer.n_photons_kept} photons in {result.n_complete}/"
          f"{result.n_total} points, {result.n_bytes} bytes in {result.elapsed_s:.2f} s -> "
          f"{args.out} ({how})")
    if err is not None:
        print(f"nlosjax acquire: error: {err}", file=sys.stderr)
        # a damaged recording is bad input; any other fault is the device's
        cause = None if err.__cause__ is None else exit_code_for(err.__cause__)
        return ExitCode.DATA if cause is ExitCode.DATA else ExitCode.UNAVAILABLE
    if not result.complete:
        print("nlosjax acquire: error: the scan is incomplete (time limit); the points "
              "acquired are written", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK
