"""Command line: ``nlosjax reconstruct|info|demo|acquire|...``.

Each edge package may add sub-commands through a ``register(subparsers)`` function in its
``cli`` module (listed in ``PLUGINS``); a missing optional package just leaves its commands out.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

PLUGINS = ("nlosjax.io.cli", "nlosjax.simulate.cli", "nlosjax.device.cli",
           "nlosjax.config.cli")


def parse_options(items) -> dict:
    """``KEY=VALUE`` strings to a dict, values parsed as JSON when they are JSON."""
    options = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--option: expected KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _reconstruct(args) -> int:
    import numpy as np

    import nlosjax as nj
    from nlosjax.io import load_measurement
    from nlosjax.io.volume import write_reconstruction

    meas = load_measurement(args.input)  # a reconstruction file is refused, by name
    try:
        options = parse_options(args.option)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    grid = None
    if args.grid is not None:
        grid = nj.VolumeGrid(args.grid[0:3], args.grid[3:6], tuple(int(v) for v in args.grid[6:9]))
    res = nj.reconstruct(meas, grid, method=args.method, **options)
    albedo = np.asarray(res.albedo)
    # the one reconstruction writer (nlosjax.io.volume): albedo, lo/hi, method, options, info
    write_reconstruction(args.out, res, provenance={"source": str(args.input)})
    t = res.info.get("time_total_s", float("nan"))
    print(f"{args.method}: albedo {albedo.shape} -> {args.out} ({t:.2f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nlosjax", description="Non-line-of-sight imaging in JAX")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("reconstruct", help="reconstruct an albedo volume from a capture file")
    r.add_argument("input", help="capture file (any format nlosjax.load reads)")
    r.add_argument("--method", default="fbp", help="reconstruction method (default: fbp)")
    r.add_argument("--out", required=True,
                   help="output reconstruction HDF5 file (dataset 'albedo', attrs lo, hi, "
                        "method, options, info; nlosjax.load reads it back)")
    r.add_argument("--grid", type=float, nargs=9, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1",
                                                           "NX", "NY", "NZ"),
                   help="voxel grid bounds (m) and shape; derived from the data when omitted")
    r.add_argument("--option", "-o", action="append", metavar="KEY=VALUE",
                   help="method option, value parsed as JSON when possible (repeatable)")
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
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"nlosjax {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
