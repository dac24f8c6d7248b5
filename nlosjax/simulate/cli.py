"""``nlosjax demo``: the simulate → reconstruct → score pipeline with an embedded scene.

Registering the sub-command imports nothing heavy; the defaults live in
:class:`nlosjax.simulate.demo.DemoConfig` (options left out keep them). Exit status
(:class:`nlosjax.cli.ExitCode`): 0, or 1 when a method failed (its error is in the table).
"""

from __future__ import annotations

import sys

from ..cli import ExitCode


def _demo(args) -> int:
    import dataclasses

    if args.float64:
        import jax

        jax.config.update("jax_enable_x64", True)
    from .demo import DemoConfig, run_demo

    cfg = DemoConfig()
    changes = {}
    if args.scan is not None:
        changes["scan_points"] = args.scan
    if args.grid is not None:
        changes["grid_shape"] = (args.grid,) * 3
    if args.samples is not None:
        changes["n_samples"] = args.samples
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.no_noise:
        changes["noise"] = None
    elif args.photons is not None:
        changes["noise"] = dataclasses.replace(cfg.noise, photons=args.photons)
    for name in ("scan_points", "n_samples"):
        if name in changes and changes[name] <= 0:
            raise ValueError(f"--{name}: expected a positive integer, got {changes[name]}")
    cfg = dataclasses.replace(cfg, **changes)
    methods = None if args.methods is None else [m.strip() for m in args.methods.split(",")]
    result = run_demo(args.out, cfg, methods, warm=not args.no_warm, plots=not args.no_plots)
    # a method that failed is in the table; the exit status (and stderr) say so too
    failed = [r for r in result["rows"] if "error" in r]
    if failed:
        names = ", ".join(str(r.get("method", "?")) for r in failed)
        print(f"nlosjax demo: error: {len(failed)} of {len(result['rows'])} methods failed "
              f"({names}); the table has their errors", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def register(subparsers) -> None:
    """Add the ``demo`` sub-command to the ``nlosjax`` command line."""
    p = subparsers.add_parser(
        "demo", help="simulate a scene, reconstruct it with each method, print a score table",
        description="Render the built-in scene (the paper's S, a sphere and a square behind a "
                    "0.6 m wall) with SPAD noise, reconstruct it with the methods at about the "
                    "cost of a backprojection (bp, fbp, gram-wiener, gram-cg, lct, fk; "
                    "--methods all: every registered method), and write the table of wall "
                    "time and MIP depth errors (mean / median / RMSE) plus MIP images to "
                    "--out. Runs with no arguments.")
    p.add_argument("--out", default="nlosjax-demo", help="output folder (default: %(default)s)")
    p.add_argument("--scan", type=int, help="confocal scan points per side (default 32)")
    p.add_argument("--grid", type=int, help="voxels per side of the grid (default 32)")
    p.add_argument("--samples", type=int, help="surface samples of the scene (default 60000)")
    p.add_argument("--photons", type=float,
                   help="expected signal photons in the whole scan (default 2e6)")
    p.add_argument("--no-noise", action="store_true", help="reconstruct the clean transient")
    p.add_argument("--seed", type=int, help="seed of the sampling and the noise (default 0)")
    p.add_argument("--methods", help="comma-separated methods, or 'all' (default: "
                   "bp,fbp,gram-wiener,gram-cg,lct,fk)")
    p.add_argument("--no-warm", action="store_true",
                   help="skip the second, compiled run that gives the 'warm s' column")
    p.add_argument("--no-plots", action="store_true", help="write no PNG images")
    p.add_argument("--float64", action="store_true",
                   help="compute in double precision (same as JAX_ENABLE_X64=1)")
    p.set_defaults(func=_demo)
