"""Command line: ``nlosjax config new|check``, ``nlosjax run`` and ``nlosjax report``.

Registering imports nothing heavy (no JAX); the handlers import the batch machinery.

Exit status (:class:`nlosjax.cli.ExitCode`, the table of every sub-command):

* ``nlosjax run``: 0 when every run finished; 1 when any run failed (each failure, and the
  count, on standard error; the failed runs' ``result.json`` hold the reason, e.g. a memory
  refusal); 3 when no run failed but a config did not validate; 2 for ``--workers`` without
  ``--cluster local``; 5 when ``--cluster`` cannot be used (scheduler unreachable, Dask
  missing, output folder not shared), before anything ran; 130 when interrupted (Ctrl-C).
* ``nlosjax config check`` (and ``run --dry-run``): 3 when a config does not validate.
* ``nlosjax config new``: 2 when the file exists (pass ``--force``).
"""

from __future__ import annotations

import sys

from ..cli import ExitCode


def _config_new(args) -> int:
    from .template import template, write_template

    if args.path == "-":
        sys.stdout.write(template())
        return 0
    try:
        path = write_template(args.path, force=args.force)
    except FileExistsError as exc:
        print(f"nlosjax config new: error: {exc} (pass --force to overwrite it)",
              file=sys.stderr)
        return ExitCode.USAGE
    print(f"wrote {path}; run it with: nlosjax run {path} --out runs")
    return 0


def _config_check(args) -> int:
    from .schema import ConfigError, expand, load_config

    bad = 0
    for path in args.configs:
        try:
            loaded = load_config(path)
            runs = expand(loaded)
        except ConfigError as exc:
            print(f"nlosjax config check: error: invalid: {exc}", file=sys.stderr)
            bad += 1
            continue
        print(f"{path}: ok, experiment {loaded.name!r}, {len(runs)} run(s)")
        if args.verbose:
            for r in runs:
                print(f"  {r.run_id}")
    if bad:
        print(f"nlosjax config check: error: {bad} of {len(args.configs)} config(s) invalid",
              file=sys.stderr)
        return ExitCode.DATA
    return ExitCode.OK


def _enable_x64(flag: bool):
    if flag:
        import jax

        jax.config.update("jax_enable_x64", True)


def _run(args) -> int:
    _enable_x64(args.float64)
    from .batch import is_finished, run_batch, run_folder
    from .schema import ConfigError, expand, load_config

    if args.dry_run:
        bad = 0
        for path in args.configs:
            try:
                runs = expand(load_config(path))
            except ConfigError as exc:
                print(f"nlosjax run: error: invalid: {exc}", file=sys.stderr)
                bad += 1
                continue
            for r in runs:
                state = ("finished, would skip" if not args.force and
                         is_finished(run_folder(args.out, r)) else "would run")
                print(f"{r.name}/{r.run_id}: {state}")
        return ExitCode.DATA if bad else ExitCode.OK
    common = {"force": args.force, "report": not args.no_report,
              "show_progress": False if args.no_progress else None, "quiet": args.quiet}
    if args.cluster is None:
        if args.workers is not None:
            print("nlosjax run: error: --workers needs --cluster local", file=sys.stderr)
            return ExitCode.USAGE
        return _run_status(run_batch(args.configs, args.out, **common), args.quiet)
    from .cluster import ClusterError, run_batch_cluster

    if args.workers is not None and args.cluster != "local":
        print("nlosjax run: error: --workers is for --cluster local (the workers of a running "
              "scheduler are started with `dask worker`)", file=sys.stderr)
        return ExitCode.USAGE
    try:
        result = run_batch_cluster(args.configs, args.out, address=args.cluster,
                                   n_workers=args.workers, **common)
    except ClusterError as exc:
        print(f"nlosjax run: error: {exc}", file=sys.stderr)
        return ExitCode.UNAVAILABLE
    return _run_status(result, args.quiet)


def _run_status(result, quiet: bool) -> int:
    """The batch's exit status, and how many failed on standard error."""
    summary = result.failure_summary()
    if summary and not quiet and not result.interrupted:
        print(f"nlosjax run: error: {summary} (the reasons are in their result.json and in "
              f"{result.out / 'batch.json'})", file=sys.stderr)
    return result.exit_code


def _report(args) -> int:
    from .report import write_report

    files = write_report(args.out, error=args.error, speed=args.speed)
    for f in files:
        print(f"wrote {f}")
    return 0


def register(subparsers) -> None:
    """Add ``config``, ``run`` and ``report`` to the ``nlosjax`` command line."""
    c = subparsers.add_parser("config", help="write or check YAML run configs",
                              description="Write a commented template with every default "
                                          "(`config new`) or validate configs (`config check`).")
    csub = c.add_subparsers(dest="config_command", required=True)
    n = csub.add_parser("new", help="write a commented template that runs as it is")
    n.add_argument("path", nargs="?", default="nlosjax-run.yaml",
                   help="file to write (default: %(default)s; '-' prints it)")
    n.add_argument("--force", action="store_true", help="overwrite an existing file")
    n.set_defaults(func=_config_new)
    k = csub.add_parser("check", help="validate configs and list their runs")
    k.add_argument("configs", nargs="+", metavar="CONFIG")
    k.add_argument("--verbose", "-v", action="store_true", help="list the run ids")
    k.set_defaults(func=_config_check)

    r = subparsers.add_parser(
        "run", help="run YAML configs and their sweeps",
        description="Run every config and sweep point: per run the albedo (HDF5), MIP images "
                    "(x-y, x-z, y-z PNG), metrics and timings (JSON) and provenance, into "
                    "OUT/<config name>/<run id>/. Finished runs are skipped when run again; a "
                    "run that fails records its error and the others go on. Exit status: 0 "
                    "all finished, 1 some run failed (how many is printed on stderr), 3 a "
                    "config did not validate, 130 interrupted (see nlosjax --help).")
    r.add_argument("configs", nargs="+", metavar="CONFIG", help="YAML run config(s)")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--force", action="store_true", help="rerun finished runs too")
    r.add_argument("--no-report", action="store_true",
                   help="skip report.md / report.png at the end")
    r.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it is shown only when stderr is a terminal anyway)")
    r.add_argument("--quiet", "-q", action="store_true", help="print nothing")
    r.add_argument("--dry-run", action="store_true",
                   help="list the runs and whether they would be skipped; run nothing")
    r.add_argument("--float64", action="store_true",
                   help="compute in double precision (same as JAX_ENABLE_X64=1)")
    r.add_argument("--cluster", metavar="ADDRESS|local",
                   help="run the runs as tasks on a Dask distributed cluster (needs "
                        "'pip install nlosjax[cluster]'): the address of a running scheduler "
                        "(tcp://HOST:8786, started with `dask scheduler`, workers with `dask "
                        "worker tcp://HOST:8786 --nthreads 1`), or 'local' for a cluster of "
                        "worker processes on this machine. OUT must be on a filesystem that "
                        "every worker sees under the same path. Skipping finished runs, atomic "
                        "files, batch.json, the report and the exit status are as without it; "
                        "the runs of a worker that dies are rerun on other workers")
    r.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of --cluster local (default: the cores available)")
    r.set_defaults(func=_run)

    p = subparsers.add_parser("report", help="table and plot of speed against error of a "
                                             "batch (report.md, report.png)")
    p.add_argument("out", help="an output folder of nlosjax run")
    p.add_argument("--error", help="metric to plot against time (default: depth_rmse, else "
                                   "ref_volume_error, else volume_error)")
    p.add_argument("--speed", help="timing to use (default: time_warm_s where measured, else "
                                   "time_total_s)")
    p.set_defaults(func=_report)
