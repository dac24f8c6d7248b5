"""Input checks shared by the core types.

Every check raises ``ValueError`` with a message that names the field and the expected form.
Value checks (finiteness, signs) run only on concrete arrays: under ``jit``/``grad`` the
arrays are tracers and only their shapes can be checked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds values (not a tracer inside a transformation)."""
    return not isinstance(x, jax.core.Tracer)


def values(x):
    """``x`` as a numpy array when it is concrete, else ``None``.

    Value checks use numpy: a jnp operation on a concrete array inside ``jit`` is staged and
    returns a tracer, which cannot be tested with ``if``.
    """
    if x is None or not is_concrete(x) or not getattr(x, "is_fully_addressable", True):
        return None  # a tracer, or a multi-host array whose shards live in other processes
    return np.asarray(x)


def as_float_array(x, name: str, dtype=None):
    """Convert ``x`` to a floating JAX array, refusing non-numeric input with a named error."""
    if isinstance(x, jax.Array | jax.core.Tracer):
        arr = x
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:  # pragma: no cover - numpy rarely fails here
            raise ValueError(f"{name}: could not convert to an array ({exc})") from exc
        if arr.dtype == object or not (
            np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_
        ):
            raise ValueError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if dtype is not None:
        return jnp.asarray(arr, dtype=dtype)
    out = jnp.asarray(arr)
    if not jnp.issubdtype(out.dtype, jnp.floating):
        out = out.astype(jax.dtypes.canonicalize_dtype(jnp.float64))
    return out


def check_points(x, name: str):
    """Check an ``(n, 3)`` array of points; return it as a float array."""
    arr = as_float_array(x, name)
    if arr.ndim != 2 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (n, 3) in metres, got {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one point, got shape {tuple(arr.shape)}")
    check_finite(arr, name)
    return arr


def check_finite(arr, name: str):
    v = values(arr)
    if v is not None and not bool(np.all(np.isfinite(v))):
        n_bad = int(np.sum(~np.isfinite(v)))
        raise ValueError(f"{name}: contains {n_bad} non-finite value(s) (NaN or Inf)")


def check_scalar(x, name: str, positive: bool = False):
    arr = as_float_array(x, name)
    if arr.ndim != 0:
        raise ValueError(f"{name}: expected a scalar, got shape {tuple(arr.shape)}")
    check_finite(arr, name)
    v = values(arr)
    if positive and v is not None and not float(v) > 0:
        raise ValueError(f"{name}: expected a positive value, got {float(v)}")
    return arr


def check_positive_int(x, name: str) -> int:
    if isinstance(x, bool) or not isinstance(x, int | np.integer):
        raise ValueError(f"{name}: expected a positive integer, got {x!r}")
    if int(x) <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {x}")
    return int(x)


def check_shape_tuple(shape, name: str, ndim: int | None = None) -> tuple[int, ...]:
    try:
        shape = tuple(shape)
    except TypeError as exc:
        raise ValueError(f"{name}: expected a tuple of positive integers, got {shape!r}") from exc
    if ndim is not None and len(shape) != ndim:
        raise ValueError(f"{name}: expected {ndim} entries, got {shape!r}")
    return tuple(check_positive_int(s, f"{name}[{i}]") for i, s in enumerate(shape))
