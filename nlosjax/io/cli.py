"""``nlosjax info FILE [--read KEY=VALUE ...]``: format, scan pattern, shapes, time axis and
wall extent of a capture (exit status: :class:`nlosjax.cli.ExitCode`; an unreadable file is 3,
an unknown reader keyword 2)."""

from __future__ import annotations

import json


def _parse_options(items):
    from ..cli import parse_options  # one KEY=VALUE parser for every sub-command

    return parse_options(items, "--read")


def format_info(d: dict) -> str:
    """Human-readable lines for :func:`nlosjax.io.describe`'s dictionary."""
    t, w = d["time"], d["wall"]
    lines = [
        f"file:     {d['file']}",
        f"format:   {d['format']}",
        f"scan:     {d['scan']}, {d['n_pairs']} pairs "
        + (f"({d['n_sensors']} wall points)" if d["scan"] == "confocal" else
           f"({d['n_lasers']} laser x {d['n_sensors']} sensor points)")
        + f", grid {d['grid_shape']}",
        f"data:     {d['data_shape']} (n_pairs, n_bins)",
        f"time:     t0 = {t['t0_m']:.6g} m, bin width = {t['bin_width_m']:.6g} m "
        f"({t['bin_width_ps']:.4g} ps), {t['n_bins']} bins, to {t['t_end_m']:.6g} m of path",
        f"wall:     x [{w['x_m'][0]:.4g}, {w['x_m'][1]:.4g}] m, y [{w['y_m'][0]:.4g}, "
        f"{w['y_m'][1]:.4g}] m, z [{w['z_m'][0]:.4g}, {w['z_m'][1]:.4g}] m",
    ]
    meta = d.get("metadata", {})
    if meta.get("conversions"):
        lines.append("converted:")
        lines += [f"  - {s}" for s in meta["conversions"].split("; ")]
    return "\n".join(lines)


def _info(args) -> int:
    from ..cli import CLIError
    from . import FormatError, describe

    try:
        d = describe(args.file, **_parse_options(args.read))
    except (FormatError, OSError):
        raise  # a data error (exit status 3)
    except ValueError as exc:  # a reader keyword the format's reader does not take
        raise CLIError(f"--read: {exc}") from exc
    if args.json:
        print(json.dumps(d, indent=2, default=str))
    else:
        print(format_info(d))
    return 0


def register(subparsers) -> None:
    """Add the ``info`` sub-command to ``nlosjax``'s argument parser."""
    p = subparsers.add_parser("info", help="describe a capture file (format, scan, time axis)")
    p.add_argument("file", help="capture file or EXR folder (any format nlosjax.load reads)")
    p.add_argument("--read", "--option", "-o", dest="read", action="append",
                   metavar="KEY=VALUE",
                   help="reader keyword passed to nlosjax.load, value parsed as JSON when "
                        "possible (repeatable), e.g. --read bin_width_ps=4 (as nlosjax "
                        "reconstruct --read; -o/--option are the same)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_info)
