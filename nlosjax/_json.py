"""Plain JSON values from what methods put in ``info`` (numbers, arrays, options, paths)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["to_jsonable"]


def to_jsonable(v):
    """``v`` as plain JSON values (the safe default for info / metadata dicts).

    Mappings (keys made strings; the typed method options among them), lists and tuples (as
    lists) recurse; numpy and JAX scalars and
    arrays become numbers and nested lists; non-finite floats become ``None`` (strict JSON has
    no NaN); paths become strings; anything else becomes its ``repr`` — never an error, so a
    method may put any object into its ``info`` and the file still writes.
    """
    if isinstance(v, Mapping):
        return {str(k): to_jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_jsonable(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.ndarray) or type(v).__module__.startswith(("jax", "jaxlib")):
        try:
            a = np.asarray(v)
        except Exception:  # a tracer or an object that is no array
            return repr(v)
        if a.dtype == object:
            return repr(v)
        return to_jsonable(a.item() if a.ndim == 0 else a.tolist())
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, Path):
        return str(v)
    return repr(v)
