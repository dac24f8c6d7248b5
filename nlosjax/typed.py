"""Typed values: user values (from YAML or Python) checked and converted against the type hints
of frozen dataclasses, with errors that name the field.

:func:`build` makes a dataclass from a mapping, validating every key (an unknown one gets the
closest known one); :func:`convert` checks one value against one hint (``bool``, ``int``,
``float``, ``str``, ``Literal``, unions, tuples, ``dict[str, T]``, nested dataclasses, plain
classes by ``isinstance``, ``Any``). Numbers may come as numpy scalars, or as YAML 1.1's
numeric strings (``'1e6'``). The errors are :class:`FieldError` (``key`` and ``message``), or the
subclass a caller passes (:class:`nlosjax.config.schema.ConfigError` for run configurations).
Used by the typed method options (:mod:`nlosjax.options`) and the run configurations.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import re
import types
import typing
from collections.abc import Mapping
from typing import Annotated, Any, Literal

__all__ = ["FieldError", "build", "convert", "field", "describe", "type_name",
           "numeric_string", "numbers_in", "ExtendedFloat", "PositiveInt"]

#: a number that may also be ±inf (not NaN), e.g. ``snr=inf`` asking for no regularisation
ExtendedFloat = Annotated[float, "extended"]
#: an integer ≥ 1 (a chunk size, a count): checked where the options are made, before any run
PositiveInt = Annotated[int, "positive"]


class FieldError(ValueError):
    """A value that does not fit its field (a config key, a method option).

    Attributes
    ----------
    key : str
        Dotted key path (``data.simulate.noise.photons``, ``options.snr``); empty for the
        whole document.
    message : str
        What was expected and what was found.
    source : str or None
        The file it came from (a config).
    """

    def __init__(self, key: str, message: str, source: str | None = None):
        self.key = key
        self.message = message
        self.source = source
        super().__init__(self._text())

    def _text(self) -> str:
        parts = [str(self.source)] if self.source else []
        if self.key:
            parts.append(self.key)
        return ": ".join(parts + [self.message])

    def within(self, prefix: str) -> FieldError:
        """The same error with ``prefix`` put in front of its key."""
        if not prefix:
            return self
        key = self.key
        joined = prefix if not key else (f"{prefix}{key}" if key.startswith("[")
                                         else f"{prefix}.{key}")
        return type(self)(joined, self.message, self.source)

    def at(self, source) -> FieldError:
        return type(self)(self.key, self.message, None if source is None else str(source))

    def __reduce__(self):  # picklable (the cluster runner ships errors between processes)
        return (type(self), (self.key, self.message, self.source))


def field(text: str, **kw):
    """``dataclasses.field`` with a description for the template (``metadata['doc']``)."""
    meta = {"doc": text}
    if "parse" in kw:
        meta["parse"] = kw.pop("parse")
    return dataclasses.field(metadata=meta, **kw)


_NUMBER = re.compile(r"^[-+]?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?$")


def numeric_string(v):
    """``'1e6'`` → 1e6 (YAML 1.1 reads exponents without a decimal point as strings)."""
    if isinstance(v, str) and _NUMBER.match(v.strip()) and any(c in v for c in "eE."):
        return float(v)
    return v


def numbers_in(v):
    """Convert numeric strings inside free-form values (method options, sweep lists); lists
    stay lists and tuples tuples."""
    if isinstance(v, dict):
        return {k: numbers_in(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        out = [numbers_in(x) for x in v]
        return tuple(out) if isinstance(v, tuple) else out
    return numeric_string(v)


def describe(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if isinstance(v, (int, float)):
        return f"a number ({v!r})"
    if isinstance(v, str):
        return f"a string ({v!r})"
    if isinstance(v, (list, tuple)):
        return f"a list of {len(v)} item{'s' * (len(v) != 1)}"
    if isinstance(v, dict):
        return f"a mapping with keys {sorted(map(str, v))}"
    return type(v).__name__


def type_name(tp) -> str:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is type(None):
        return "null"
    if tp == ExtendedFloat:
        return "a number (or inf)"
    if tp == PositiveInt:
        return "a positive integer"
    if tp is Any:
        return "any value"
    if tp in (int, float, bool, str):
        return {int: "an integer", float: "a number", bool: "true or false",
                str: "a string"}[tp]
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(type_name(a) for a in args)
    if origin is tuple:
        item = type_name(args[0]).removeprefix("an ").removeprefix("a ")
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {item}s"
        return f"a list of {len(args)} {item}s"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return f"a mapping ({tp.__name__})"
    if isinstance(tp, type):
        return f"a {tp.__name__}"
    return str(tp)


def convert(value, tp, key: str, error=FieldError):
    """Check and convert a value (from YAML or Python) against a type hint; raise ``error`` (a
    :class:`FieldError`) naming ``key``."""
    if tp == ExtendedFloat:
        v = numeric_string(value)
        if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "-inf", ".inf", "-.inf"):
            v = float(v.strip().replace(".inf", "inf"))
        if isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isinf(v):
            return float(v)
        return convert(value, float, key, error)
    if tp == PositiveInt:
        v = convert(value, int, key, error)
        if v < 1:
            raise error(key, f"expected a positive integer, got {v}")
        return v
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return numbers_in(value)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            if type(None) in args:
                return None
            raise error(key, f"expected {type_name(tp)}, got null")
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return convert(value, a, key, error)
            except FieldError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        # the most specific message when the value had the right shape for one alternative
        deep = [e for e in errors if e.key != key]
        if deep:
            raise deep[0]
        raise error(key, f"expected {type_name(tp)}, got {describe(value)}")
    if value is None:
        raise error(key, f"expected {type_name(tp)}, got null")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise error(key, f"expected true or false, got {describe(value)}")
    if tp is int:
        v = numeric_string(value)
        if isinstance(v, numbers.Integral) and not isinstance(v, bool):
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise error(key, f"expected an integer, got {describe(value)}")
        if isinstance(v, float):
            if not (math.isfinite(v) and v == int(v)):
                raise error(key, f"expected an integer, got {v!r}")
            v = int(v)
        return v
    if tp is float:
        v = numeric_string(value)
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise error(key, f"expected a number, got {describe(value)}")
        v = float(v)
        if not math.isfinite(v):
            raise error(key, f"expected a finite number, got {v!r}")
        return v
    if tp is str:
        if isinstance(value, str):
            return value
        raise error(key, f"expected a string, got {describe(value)}")
    if origin is Literal:
        if isinstance(value, str) and value in args:
            return value
        raise error(key, f"expected one of {', '.join(map(repr, args))}, got "
                               f"{describe(value)}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise error(key, f"expected {type_name(tp)}, got {describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(v, args[0], f"{key}[{i}]", error) for i, v in enumerate(value))
        if len(value) != len(args):
            raise error(key, f"expected {type_name(tp)}, got {describe(value)}")
        return tuple(convert(v, a, f"{key}[{i}]", error) for i, (v, a) in
                     enumerate(zip(value, args, strict=True)))
    if origin is dict:
        if not isinstance(value, dict):
            raise error(key, f"expected a mapping, got {describe(value)}")
        kt, vt = args
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise error(key, f"expected string keys, got the key {k!r}")
            out[k] = convert(v, vt, f"{key}.{k}", error)
        return out
    if dataclasses.is_dataclass(tp):
        return build(tp, value, key, error)
    if isinstance(tp, type):  # a plain class (e.g. a Kernel object given from Python)
        if isinstance(value, tp):
            return value
        raise error(key, f"expected {type_name(tp)}, got {describe(value)}")
    raise TypeError(f"unsupported type hint: {tp}")  # pragma: no cover


def build(cls, value, key: str = "", error=FieldError):
    """Build the frozen dataclass ``cls`` from a mapping, validating every key.

    Parameters
    ----------
    cls : dataclass type
    value : mapping (or, for classes with ``_from_scalar``, a scalar shorthand)
    key : str
        Key path of ``value`` in the document (for error messages).
    error : type
        The :class:`FieldError` subclass to raise.

    Raises
    ------
    FieldError
        ``error``, naming the key.
    """
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping) and not isinstance(value, dict):
        value = dict(value)
    if not isinstance(value, dict):
        shorthand = getattr(cls, "_from_scalar", None)
        if shorthand is not None and value is not None:
            value = shorthand(value, key)
        else:
            raise error(key, f"expected {type_name(cls)}, got {describe(value)}")
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in value:
        if not isinstance(k, str) or k not in fields:
            close = difflib.get_close_matches(str(k), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise error(f"{key}.{k}" if key else str(k),
                              f"unknown key{hint}; {key or 'the config'} takes "
                              f"{', '.join(fields)}")
    raw_check = getattr(cls, "_check_raw", None)
    if raw_check is not None:
        try:
            raw_check(value)
        except FieldError as exc:
            raise exc.within(key) from None
    kwargs = {}
    for name, f in fields.items():
        sub = f"{key}.{name}" if key else name
        if name not in value:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise error(sub, f"missing; expected {type_name(hints[name])}")
            continue
        parse = f.metadata.get("parse")
        kwargs[name] = (parse(value[name], sub) if parse is not None
                        else convert(value[name], hints[name], sub, error))
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise exc.within(key) from None
