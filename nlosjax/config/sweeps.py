"""The sweep grammar of run configurations: values (lists and ranges), dotted keys into the
config, and the combinations of a sweep."""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import math
import re
import types
import typing
from typing import Any, Literal

from .. import typed
from ..typed import describe as _describe
from ..typed import numbers_in as _numbers_in
from ..typed import numeric_string as _numeric_string
from .errors import ConfigError

__all__ = ["parse_sweep_values", "parse_sweep", "check_sweep_key", "set_path", "combinations"]


def _convert(value, tp, key: str):
    return typed.convert(value, tp, key, ConfigError)


_RANGE_KEYS = ("start", "stop", "num", "step", "scale")


def parse_sweep_values(value, key: str) -> tuple:
    """The values of one swept parameter: a list, or a range mapping.

    Ranges: ``{start, stop, num}`` (``num`` values from ``start`` to ``stop`` inclusive,
    ``scale: linear`` or ``log``) or ``{start, stop, step}`` (``start, start + step, ...`` up
    to and including ``stop`` when it falls on the grid). Integer ends give integers when
    every value is integral.
    """
    if isinstance(value, (list, tuple)):
        if not value:
            raise ConfigError(key, "expected at least one value, got an empty list")
        return tuple(_numbers_in(list(value)))
    if not isinstance(value, dict):
        raise ConfigError(key, "expected a list of values or a range {start, stop, num} / "
                               f"{{start, stop, step}}, got {_describe(value)}")
    unknown = sorted(set(value) - set(_RANGE_KEYS))
    if unknown:
        raise ConfigError(f"{key}.{unknown[0]}", f"unknown key; a range takes "
                                                 f"{', '.join(_RANGE_KEYS)}")
    for k in ("start", "stop"):
        if k not in value:
            raise ConfigError(f"{key}.{k}", "missing; a range needs start and stop")
    start = _convert(value["start"], float, f"{key}.start")
    stop = _convert(value["stop"], float, f"{key}.stop")
    ints = all(isinstance(_numeric_string(value[k]), int) and not isinstance(value[k], bool)
               for k in ("start", "stop") + (("step",) if "step" in value else ()))
    scale = _convert(value.get("scale", "linear"), Literal["linear", "log"], f"{key}.scale")
    if ("num" in value) == ("step" in value):
        raise ConfigError(key, "expected exactly one of num (how many values) and step")
    if "num" in value:
        num = _convert(value["num"], int, f"{key}.num")
        if num < 1:
            raise ConfigError(f"{key}.num", f"expected an integer >= 1, got {num}")
        if scale == "log":
            if not (start > 0 and stop > 0):
                raise ConfigError(key, f"a log range needs start > 0 and stop > 0, got "
                                       f"{start}, {stop}")
            vals = [math.exp(math.log(start) + i * (math.log(stop) - math.log(start))
                             / max(num - 1, 1)) for i in range(num)]
        else:
            vals = [start + i * (stop - start) / max(num - 1, 1) for i in range(num)]
        if num == 1:
            vals = [start]
    else:
        if scale != "linear":
            raise ConfigError(f"{key}.scale", "a range with step is linear; use num with "
                                              "scale: log")
        step = _convert(value["step"], float, f"{key}.step")
        if step == 0 or (stop - start) * step < 0:
            raise ConfigError(f"{key}.step", f"expected a step that goes from {start} towards "
                                             f"{stop}, got {step}")
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        if n > 10_000:
            raise ConfigError(key, f"the range has {n} values; expected at most 10000")
        vals = [start + i * step for i in range(n)]
    # rounding noise of the arithmetic above (1e-15) is removed
    vals = [float(f"{v:.12g}") for v in vals]
    if ints and all(v == int(v) for v in vals):
        return tuple(int(v) for v in vals)
    return tuple(vals)


def parse_sweep(value, key: str) -> dict:
    """A mapping of parameter → values (:func:`parse_sweep_values` each)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(key, "expected a mapping of parameter -> values (a list or a range), "
                               f"got {_describe(value)}")
    out = {}
    for k, v in value.items():
        if not isinstance(k, str):
            raise ConfigError(key, f"expected parameter names as keys, got {k!r}")
        out[k] = parse_sweep_values(v, f"{key}.{k}")
    return out


# ---------------------------------------------------------------------------------------------
# dotted keys of the top-level sweep
# ---------------------------------------------------------------------------------------------
_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def _split_key(key: str) -> list:
    parts: list = []
    for chunk in key.split("."):
        if not chunk:
            raise ConfigError(f"sweep.{key}", "expected a dotted key such as "
                                              "data.simulate.noise.photons")
        pos = 0
        for m in _SEGMENT.finditer(chunk):
            if m.start() != pos:
                break
            parts.append(m.group(1) if m.group(1) else int(m.group(2)))
            pos = m.end()
        if pos != len(chunk):
            if chunk.isdigit():
                parts.append(int(chunk))
                continue
            raise ConfigError(f"sweep.{key}", f"cannot read the key segment {chunk!r}")
    return parts


def check_sweep_key(key: str, root):
    """Raise :class:`ConfigError` unless ``key`` names a sweepable value of the config class
    ``root`` (its dataclass fields, list items, free-form sections below)."""
    parts = _split_key(key)
    if parts[0] in ("methods", "sweep", "sweep_mode", "name"):
        hint = (" (sweep method options in the method's own sweep: methods: [{method: ..., "
                "sweep: {option: [...]}}])" if parts[0] == "methods" else "")
        raise ConfigError(f"sweep.{key}", f"cannot sweep {parts[0]!r}{hint}")
    tp: Any = root
    walked = []
    for p in parts:
        origin = typing.get_origin(tp)
        if origin in (typing.Union, types.UnionType):
            non_none = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = non_none[0] if len(non_none) == 1 else Any
            origin = typing.get_origin(tp)
        if tp is Any or origin is dict:
            return  # free-form below here (reader options, scene parts)
        if isinstance(p, int):
            if origin is tuple:
                tp = typing.get_args(tp)[0]
                walked.append(f"[{p}]")
                continue
            raise ConfigError(f"sweep.{key}", f"{'.'.join(map(str, walked)) or 'the config'} "
                                              "is not a list")
        if not dataclasses.is_dataclass(tp):
            raise ConfigError(f"sweep.{key}", f"{'.'.join(map(str, walked))} is a value, not a "
                                              "section")
        names = {f.name: f for f in dataclasses.fields(tp)}
        if p not in names:
            close = difflib.get_close_matches(p, list(names), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            where = ".".join(map(str, walked)) or "the config"
            raise ConfigError(f"sweep.{key}", f"no key {p!r} in {where}{hint}; it has "
                                              f"{', '.join(names)}")
        f = names[p]
        tp = Any if "parse" in f.metadata else typing.get_type_hints(
            tp if isinstance(tp, type) else type(tp))[p]
        walked.append(p)


def set_path(raw: dict, key: str, value):
    """Set the dotted ``key`` of the raw (YAML) config ``raw`` to ``value``."""
    parts = _split_key(key)
    node = raw
    for i, p in enumerate(parts[:-1]):
        nxt = parts[i + 1]
        here = ".".join(map(str, parts[: i + 1]))
        if isinstance(p, int):
            if not isinstance(node, list) or p >= len(node):
                raise ConfigError(f"sweep.{key}", f"{here}: no item {p} in the list")
            if node[p] is None or not isinstance(node[p], (dict, list)):
                node[p] = {} if not isinstance(nxt, int) else []
            node = node[p]
            continue
        if not isinstance(node, dict):
            raise ConfigError(f"sweep.{key}", f"{here} is not a mapping")
        child = node.get(p)
        if child is None:
            if p in node:  # an explicit null (e.g. noise: null): nothing to set a value in
                raise ConfigError(f"sweep.{key}", f"{here} is null in the config; give it a "
                                                  "value to sweep one of its keys")
            child = [] if isinstance(nxt, int) else {}
            node[p] = child
        elif isinstance(child, str) and isinstance(nxt, int):
            raise ConfigError(f"sweep.{key}", f"{here} is {child!r}, not a list")
        node = child
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise ConfigError(f"sweep.{key}", f"no item {last} in the list")
        node[last] = value
    else:
        if not isinstance(node, dict):
            raise ConfigError(f"sweep.{key}", "the parent is not a mapping")
        node[last] = value


def combinations(sweep: dict, mode: str):
    """The sweep's points: ``{key: value}`` for every combination (``product``) or for each
    position of the lists taken together (``zip``)."""
    if not sweep:
        return [{}]
    keys = list(sweep)
    if mode == "zip":
        return [dict(zip(keys, vals, strict=True)) for vals in zip(*sweep.values(), strict=True)]
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*sweep.values())]
