"""Command line: ``nlosjax reconstruct|info|demo|acquire|config|run|report`` (also
``python -m nlosjax``; ``nlosjax --version``).

Each edge package may add sub-commands through a ``register(subparsers)`` function in its
``cli`` module (listed in ``PLUGINS``); a missing optional package just leaves its commands out.

Conventions shared by every sub-command: results and progress go to standard output, every
error to standard error as ``nlosjax <command>: error: <message>``, and the exit status is one
of :class:`ExitCode`:

====  ============  ============================================================================
code  name          meaning
====  ============  ============================================================================
0     OK            done
1     FAILED        it ran, but part of the work failed: runs of ``nlosjax run`` (how many is
                    printed), methods of ``nlosjax demo``, an acquisition stopped by
                    ``--max-seconds``; what succeeded is written
2     USAGE         the command line is wrong: argparse's own errors, an unknown ``--method``,
                    option or reader keyword, a malformed ``KEY=VALUE``, a value the method or
                    reader rejects, conflicting flags, an output that exists (without --force)
3     DATA          an input is missing, unreadable or not in the expected form (file not
                    found, unknown or damaged format, a config that does not validate), or a
                    file cannot be written
4     MEMORY        refused before running: the memory estimate exceeds the device's memory
                    (the message names the need and the remedies: a smaller grid, pair
                    chunking, fewer bins, sharding over devices)
5     UNAVAILABLE   something the command needs is missing or failed: a time tagger or
                    libusb, a device error during an acquisition (what arrived is written), an
                    optional package, a Dask scheduler or a shared output folder
70    INTERNAL      an unexpected error (a bug): the traceback is printed
130   INTERRUPTED   stopped by Ctrl-C (finished work is kept)
====  ============  ============================================================================
"""

from __future__ import annotations

import argparse
import enum
import importlib
import json
import sys
import traceback

PLUGINS = ("nlosjax.io.cli", "nlosjax.simulate.cli", "nlosjax.device.cli",
           "nlosjax.config.cli")

__all__ = ["ExitCode", "CLIError", "exit_code_for", "parse_options", "build_parser", "main",
           "PLUGINS"]


class ExitCode(enum.IntEnum):
    """The exit status of every ``nlosjax`` sub-command (see the module docstring)."""

    OK = 0
    FAILED = 1
    USAGE = 2
    DATA = 3
    MEMORY = 4
    UNAVAILABLE = 5
    INTERNAL = 70
    INTERRUPTED = 130


EXIT_CODE_HELP = {
    ExitCode.OK: "done",
    ExitCode.FAILED: "part of the work failed (runs, demo methods, an incomplete acquisition); "
                     "what succeeded is written",
    ExitCode.USAGE: "bad command line: unknown method/option/reader keyword, malformed "
                    "KEY=VALUE, a rejected value, conflicting flags (argparse's own errors too)",
    ExitCode.DATA: "an input is missing, unreadable or not in the expected form (or a file "
                   "cannot be written)",
    ExitCode.MEMORY: "refused before running: it would not fit in device memory (the message "
                     "names the remedies)",
    ExitCode.UNAVAILABLE: "a device, libusb, an optional package or a cluster is missing or "
                          "failed",
    ExitCode.INTERNAL: "unexpected error (a bug; traceback printed)",
    ExitCode.INTERRUPTED: "interrupted (Ctrl-C)",
}


class CLIError(Exception):
    """An error a sub-command reports with a given exit status (the message says what)."""

    def __init__(self, message: str, code: ExitCode = ExitCode.USAGE):
        self.code = ExitCode(code)
        super().__init__(message)


def _is(exc, module: str, name: str) -> bool:
    """``isinstance(exc, module.name)`` without importing ``module`` (not imported: False)."""
    cls = getattr(sys.modules.get(module), name, None)
    return isinstance(cls, type) and isinstance(exc, cls)


def exit_code_for(exc: BaseException) -> ExitCode:
    """The :class:`ExitCode` of an exception raised by a sub-command."""
    if isinstance(exc, CLIError):
        return exc.code
    if isinstance(exc, KeyboardInterrupt):
        return ExitCode.INTERRUPTED
    if _is(exc, "nlosjax.memory", "MemoryPlanError"):
        return ExitCode.MEMORY
    if (_is(exc, "nlosjax.device._errors", "CorruptRecordError")
            or _is(exc, "nlosjax.device._errors", "TruncatedRecordError")):
        return ExitCode.DATA  # a damaged recording (PTU file)
    if (_is(exc, "nlosjax.device._errors", "DeviceError")
            or _is(exc, "nlosjax.config.cluster", "ClusterError")
            or isinstance(exc, ModuleNotFoundError)):
        return ExitCode.UNAVAILABLE
    if (_is(exc, "nlosjax.io._common", "FormatError")
            or _is(exc, "nlosjax.config.schema", "ConfigError") or isinstance(exc, OSError)):
        return ExitCode.DATA
    if isinstance(exc, ValueError):
        return ExitCode.USAGE
    return ExitCode.INTERNAL


def parse_options(items, flag: str = "--option") -> dict:
    """``KEY=VALUE`` strings to a dict, values parsed as JSON when they are JSON.

    Raises
    ------
    CLIError
        (usage) naming ``flag``, for an item without ``=``, an empty key or a repeated key.
    """
    options = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CLIError(f"{flag}: expected KEY=VALUE, got {item!r}")
        if key in options:
            raise CLIError(f"{flag}: {key!r} is given twice")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def load_capture(path, read_options: dict, command: str = "--read"):
    """``nlosjax.io.load_measurement(path, **read_options)`` with the command line's error
    classes: a missing or unreadable file, or one that holds no capture (a reconstruction), is a
    data error; an unknown or rejected reader keyword a usage error that names ``command``."""
    from nlosjax.io import FormatError, load_measurement

    try:
        return load_measurement(path, **read_options)
    except (FormatError, OSError):
        raise
    except ValueError as exc:
        raise CLIError(f"{command}: {exc}") from exc


def _grid_from_args(values):
    import nlosjax as nj

    if any(float(v) != int(v) or int(v) < 1 for v in values[6:9]):
        raise CLIError(f"--grid: NX NY NZ must be positive integers, got {values[6:9]}")
    shape = tuple(int(v) for v in values[6:9])
    try:
        return nj.VolumeGrid(values[0:3], values[3:6], shape)
    except ValueError as exc:
        raise CLIError(f"--grid: {exc}") from exc


def _reconstruct(args) -> int:
    import numpy as np

    import nlosjax as nj
    from nlosjax.io.volume import write_reconstruction
    from nlosjax.memory import parse_bytes
    from nlosjax.reconstruction import check_method, check_options, default_method

    # everything the command line alone decides is checked before the capture is read
    try:
        if args.method is None:  # the library's default (it depends on no capture today)
            args.method = default_method(None)[0]
        check_method(args.method)
    except ValueError as exc:
        raise CLIError(f"--method: {exc}") from exc
    options = parse_options(args.option, "--option")
    try:
        check_options(args.method, options)
    except ValueError as exc:
        raise CLIError(f"--option: {exc}") from exc
    read = parse_options(args.read, "--read")
    limit = None
    if args.memory_limit is not None:
        try:
            limit = parse_bytes(args.memory_limit, "--memory-limit")
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
    binning = args.time_binning
    if binning != "grid":
        try:
            binning = int(binning)
        except ValueError:
            binning = None
        if binning is None or binning < 1:
            raise CLIError(f"--time-binning: expected a positive integer or 'grid', got "
                           f"{args.time_binning!r}")
    grid = None if args.grid is None else _grid_from_args(args.grid)
    meas = load_capture(args.input, read)
    res = nj.reconstruct(meas, grid, method=args.method, memory_limit=limit,
                         check_memory=not args.no_memory_check,
                         backprojection=args.backprojection, time_binning=binning, **options)
    albedo = np.asarray(res.albedo)
    # the one reconstruction writer (nlosjax.io.volume): albedo, lo/hi, method, options, info
    write_reconstruction(args.out, res, provenance={"source": str(args.input)})
    t = res.info.get("time_total_s", float("nan"))
    print(f"{args.method}: albedo {albedo.shape} -> {args.out} ({t:.2f} s)")
    return 0


def _epilog() -> str:
    rows = "\n".join(f"  {int(c):>3}  {c.name.lower():<12} {EXIT_CODE_HELP[c]}" for c in ExitCode)
    return ("errors go to stderr as 'nlosjax COMMAND: error: MESSAGE'.\n\nexit status:\n"
            + rows)


def _version() -> str:
    from nlosjax import __version__

    return f"nlosjax {__version__}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nlosjax", description="Non-line-of-sight imaging in JAX",
                                epilog=_epilog(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=_version(),
                   help="print 'nlosjax VERSION' and exit")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reconstruct", help="reconstruct an albedo volume from a capture file",
                       epilog=_epilog(), formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("input", help="capture file (any format nlosjax.load reads)")
    r.add_argument("--method", default=None,
                   help="reconstruction method (default: what nlosjax.reconstruct picks, "
                        "gram-wiener), one of nlosjax.reconstruction."
                        "METHODS (bp, fbp, gram-wiener, gram-cg, lct, fk, ...; an unknown name "
                        "is a usage error that lists them all)")
    r.add_argument("--out", required=True,
                   help="output reconstruction HDF5 file (dataset 'albedo', attrs lo, hi, "
                        "method, options, info; nlosjax.load reads it back)")
    r.add_argument("--grid", type=float, nargs=9, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1",
                                                           "NX", "NY", "NZ"),
                   help="voxel grid bounds (m) and shape; derived from the data when omitted")
    r.add_argument("--option", "-o", action="append", metavar="KEY=VALUE",
                   help="method option, value parsed as JSON when possible (repeatable)")
    r.add_argument("--read", action="append", metavar="KEY=VALUE",
                   help="reader keyword passed to nlosjax.load (repeatable, e.g. --read "
                        "bin_width_ps=4, --read format=tal); an unknown one lists the "
                        "reader's keywords")
    r.add_argument("--memory-limit", metavar="SIZE",
                   help="memory the run may use on its device, e.g. 8GB or 512MiB (default: "
                        "the device's; NLOSJAX_DEVICE_MEMORY overrides that); a run whose "
                        "estimate exceeds it is refused with exit status 4")
    r.add_argument("--no-memory-check", action="store_true",
                   help="skip the memory estimate and run anyway")
    r.add_argument("--backprojection", choices=("auto", "fast-confocal", "voxel"),
                   default="auto",
                   help="for bp, fbp and the gram-* methods: the fast confocal "
                        "backprojection where it applies (auto, the default), or the exact "
                        "voxel-driven one")
    r.add_argument("--time-binning", default="1", metavar="N|grid",
                   help="sum N consecutive time bins first (default 1: the bins as "
                        "measured); 'grid': as many as one voxel step of path spans "
                        "(faster on finely binned captures, at a cost in accuracy)")
    r.set_defaults(func=_reconstruct)
    for name in PLUGINS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue  # that edge package is not installed / not written yet
            raise
        mod.register(sub)
    return p


def main(argv=None) -> int:
    """Run ``nlosjax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status
    (argparse's usage errors and ``--help``/``--version`` raise ``SystemExit`` as usual)."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"nlosjax {args.command}: interrupted", file=sys.stderr)
        return int(ExitCode.INTERRUPTED)
    except Exception as exc:  # noqa: BLE001 - every error becomes a message and an exit status
        code = exit_code_for(exc)
        if code is ExitCode.INTERNAL:
            traceback.print_exc()
        print(f"nlosjax {args.command}: error: {exc}", file=sys.stderr)
        return int(code)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
