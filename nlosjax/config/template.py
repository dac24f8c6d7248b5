"""The commented config template that ``nlosjax config new`` writes.

Generated from the schema (:mod:`nlosjax.config.schema`), so it cannot drift from it: every key
of every section is written with its default value and its description; the alternatives that
are off by default (a capture file instead of the simulation, a list of scene parts, a reference
reconstruction, top-level sweeps) are written as commented lines. The one non-default entry is
the method list: ``bp``, ``fbp`` and a small sweep of ``gram-wiener`` over ``snr``. It runs as it
is (the embedded scene of ``nlosjax demo``; no data file) in about a minute on two CPU cores.

At the end, the options of every registered method are listed with their defaults (read from
the method signatures, so methods registered later appear too).
"""

from __future__ import annotations

import dataclasses
import json
import math
import textwrap
from pathlib import Path

from . import schema as S

__all__ = ["template", "write_template", "TEMPLATE_METHODS", "yaml_value"]

#: the method list of the template: a baseline, a filter and a small sweep over one parameter
TEMPLATE_METHODS = (
    {"method": "bp"},
    {"method": "fbp", "options": {"filter": "laplacian"}},
    {"method": "gram-wiener", "sweep": {"snr": [10, 100, 1000]}},
)

_WIDTH = 96


def yaml_value(v) -> str:
    """A value as YAML flow text that reads back as the same value (floats keep a '.')."""
    if isinstance(v, float):
        if not math.isfinite(v):
            return {math.inf: ".inf", -math.inf: "-.inf"}.get(v, ".nan")
        r = repr(v)
        if "e" in r and "." not in r.split("e")[0]:
            m, e = r.split("e")
            r = f"{m}.0e{e}"
        return r
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {yaml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, str):
        return v if v.replace("-", "").replace("_", "").isalnum() and v not in (
            "null", "true", "false", "yes", "no", "on", "off") else json.dumps(v)
    return json.dumps(v)


def _comment(text: str, indent: str) -> list[str]:
    return textwrap.wrap(text, _WIDTH - len(indent) - 2, initial_indent=f"{indent}# ",
                         subsequent_indent=f"{indent}# ")


def _field_default(f):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _section(cls, indent: str, values: dict | None = None, skip=()) -> list[str]:
    """Every field of ``cls`` with its default (or ``values``) and its description."""
    out = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        doc = f.metadata.get("doc", "")
        out += _comment(doc, indent)
        v = (values or {}).get(f.name, _field_default(f))
        if v is dataclasses.MISSING:
            v = None
        if dataclasses.is_dataclass(v):
            out.append(f"{indent}{f.name}:")
            out += _section(type(v), indent + "  ")
        else:
            out.append(f"{indent}{f.name}: {yaml_value(S.to_plain(v))}")
    return out


def _method_defaults() -> list[str]:
    from .. import reconstruction

    reconstruction._load_methods()
    out = ["", "# Options of the registered methods, with their defaults (from their signatures):"]
    for name in sorted(reconstruction.METHODS):
        d = S.option_defaults(name)
        out += textwrap.wrap(f"{name}: " + ", ".join(f"{k}={yaml_value(S.to_plain(v))}"
                                                     for k, v in d.items()),
                             _WIDTH - 4, initial_indent="#   ", subsequent_indent="#       ")
    return out


def template() -> str:
    """The text of the commented template (valid YAML; runs as it is)."""
    L = [
        "# nlosjax run config: `nlosjax run THIS.yaml --out DIR`.",
        "# Every key is shown with its default value; delete the ones you do not change.",
        "# Relative paths are resolved against the folder of this file; ${VAR:-default} and ~ "
        "are",
        "# expanded (e.g. ${NLOSJAX_DATA:-../shared/data}/conv_nlos/bunny_transient.mat).",
        "",
    ]
    name_f = next(f for f in dataclasses.fields(S.RunConfig) if f.name == "name")
    L += _comment(name_f.metadata["doc"], "") + ["name: null", ""]

    L += ["# The measurement: a simulation (below) or a capture file (commented out).",
          "data:"]
    sim_fields = [f for f in dataclasses.fields(S.Simulation)]
    L.append("  simulate:")
    for f in sim_fields:
        ind = "    "
        if f.name == "scene":
            L += _comment(f.metadata["doc"], ind)
            L.append(f"{ind}scene: demo")
            L += [f"{ind}# scene:            # a list of parts instead of the demo scene:"]
            part = [f for f in dataclasses.fields(S.ScenePart)]
            L += [f"{ind}#   - kind: letter_s"]
            for pf in part[1:]:
                L += _comment(pf.metadata["doc"], ind + "#     ")
                L.append(f"{ind}#     {pf.name}: {yaml_value(S.to_plain(_field_default(pf)))}")
            L += [f"{ind}#   - {{kind: mesh, path: ${{NLOSJAX_DATA:-../shared/data}}/meshes/"
                  "bun_zipper_res4.ply,",
                  f"{ind}#      center: [0.0, 0.0, 0.4], size: 0.3, rotation: [0, 180, 0]}}"]
            continue
        L += _comment(f.metadata["doc"], ind)
        v = _field_default(f)
        if dataclasses.is_dataclass(v):
            L.append(f"{ind}{f.name}:")
            L += _section(type(v), ind + "  ")
        else:
            L.append(f"{ind}{f.name}: {yaml_value(S.to_plain(v))}")
    L += ["  # capture:          # a capture file instead of `simulate` (remove that block):"]
    L += _section(S.Capture, "  #   ", values={
        "path": "${NLOSJAX_DATA:-../shared/data}/conv_nlos/bunny_transient.mat"})
    L.append("")

    L += ["# The reconstruction grid.", "grid:"]
    L += _section(S.Grid, "  ")
    L.append("")

    L += _comment("The methods: a name, or {method, options, sweep, label}. A sweep runs the "
                  "method once per value: a list, or a range {start, stop, num, scale: log} / "
                  "{start, stop, step}.", "")
    L.append("# Keys of a method entry (defaults after the colon):")
    for f in dataclasses.fields(S.MethodSpec):
        d = _field_default(f)
        shown = "(required)" if d is dataclasses.MISSING else yaml_value(S.to_plain(d))
        L += textwrap.wrap(f"{f.name}: {shown}  -- {f.metadata['doc']}", _WIDTH - 4,
                           initial_indent="#   ", subsequent_indent="#       ")
    L.append("methods:")
    for m in TEMPLATE_METHODS:
        items = ", ".join(f"{k}: {yaml_value(v)}" for k, v in m.items())
        L.append(f"  - {{{items}}}")
    L += ["  # - {method: gram-cg, sweep: {max_steps: {start: 10, stop: 50, step: 20}}}",
          "  # - {method: gram-wiener, label: wiener-log, sweep: {snr: {start: 1, stop: 1.0e4, "
          "num: 5, scale: log}}}", ""]

    for fname in ("sweep", "sweep_mode"):
        f = next(f for f in dataclasses.fields(S.RunConfig) if f.name == fname)
        L += _comment(f.metadata["doc"], "")
        L.append(f"{fname}: {yaml_value(S.to_plain(_field_default(f)))}")
    L += ["# sweep:", "#   data.simulate.noise.photons: [2.0e5, 2.0e6, 2.0e7]",
          "#   grid.shape: [[24, 24, 24], [32, 32, 32]]", ""]

    L += ["# What is measured for every run (simulations: depth errors of the MIP surface in m,",
          "# IoU, MIP PSNR in dB, volume error, Chamfer distance in m; always the timings).",
          "metrics:"]
    L += _section(S.Metrics, "  ")
    L += ["  # reference: {method: full-cg, options: {max_steps: 100}}", ""]

    L += ["# Files per run.", "outputs:"]
    L += _section(S.Outputs, "  ")
    L += _method_defaults()
    return "\n".join(L) + "\n"


def write_template(path, *, force: bool = False) -> Path:
    """Write :func:`template` to ``path`` (atomically); refuse to overwrite unless ``force``."""
    from ..io.atomic import write_text_atomic

    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path} exists; pass force=True (--force) to overwrite it")
    write_text_atomic(path, template())
    return path
