"""MATLAB .mat files, v5 (scipy) and v7.3 (HDF5), read into one plain representation.

Both versions come back as ``{name: value}`` where a value is

* a numpy array in MATLAB's own axis order and at least 2-D (a MATLAB ``64x64x2048`` array has
  shape ``(64, 64, 2048)`` whichever version stored it; v7.3 files store the axes reversed, so
  they are transposed here),
* a ``str`` for char arrays,
* a ``dict`` for a 1x1 struct (field name -> value), or a list of such values for cell arrays
  and struct arrays.

Readers never see which version a file was.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._common import FormatError

__all__ = ["mat_version", "mat_variables", "load_mat", "vector", "is_struct"]

_V5_TEXT = b"MATLAB 5.0 MAT-file"
_V73_TEXT = b"MATLAB 7.3 MAT-file"
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def mat_version(path) -> str | None:
    """``"5"`` or ``"7.3"`` from the file's 128-byte text header, ``None`` if not a .mat file.

    Version 4 files have no text header and are not supported.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(520)
    except OSError:
        return None
    if head.startswith(_V73_TEXT) or (head[:10] == b"MATLAB 7.3"):
        return "7.3"
    if head.startswith(b"MATLAB 5.0") or head.startswith(_V5_TEXT):
        # MATLAB writes "MATLAB 5.0 MAT-file" for v6/v7 too; v7.3 says so and carries an
        # HDF5 superblock at byte 512
        if head[512:520] == _HDF5_MAGIC:
            return "7.3"
        return "5"
    return None


def load_mat(path) -> dict:
    """Every variable of a v5/v7 or v7.3 .mat file (see the module docstring for the types).

    Raises
    ------
    FormatError
        When the file is not a .mat file or cannot be parsed (truncated, corrupt).
    """
    path = Path(path)
    version = mat_version(path)
    if version is None:
        raise FormatError(path, None, "not a MATLAB v5/v7/v7.3 .mat file (no MAT-file header)")
    try:
        if version == "7.3":
            return _load_v73(path)
        return _load_v5(path)
    except FormatError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # scipy/h5py raise many types on corrupt input
        raise FormatError(path, None, f"could not parse the MAT v{version} file "
                                      f"({type(exc).__name__}: {exc})") from exc


def mat_variables(path) -> list[str]:
    """Names of the variables of a .mat file, read from its directory (no data is loaded)."""
    path = Path(path)
    version = mat_version(path)
    if version is None:
        raise FormatError(path, None, "not a MATLAB v5/v7/v7.3 .mat file (no MAT-file header)")
    try:
        if version == "7.3":
            import h5py

            with h5py.File(path, "r") as f:
                return [k for k in f.keys() if not k.startswith("#")]
        import warnings

        import scipy.io

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return [name for name, _, _ in scipy.io.whosmat(str(path))]
    except MemoryError:
        raise
    except Exception as exc:
        raise FormatError(path, None, f"could not parse the MAT v{version} file "
                                      f"({type(exc).__name__}: {exc})") from exc


# -- v5 ---------------------------------------------------------------------------------------
def _load_v5(path: Path) -> dict:
    import warnings

    import scipy.io

    with warnings.catch_warnings():
        # a truncated file makes scipy warn before it fails; the failure is what we report
        warnings.simplefilter("ignore")
        raw = scipy.io.loadmat(str(path), squeeze_me=False, struct_as_record=True,
                               mat_dtype=False, chars_as_strings=True)
    return {k: _from_v5(v) for k, v in raw.items() if not k.startswith("__")}


def _from_v5(v):
    if isinstance(v, np.ndarray):
        if v.dtype.names is not None:  # struct array
            items = [{n: _from_v5(rec[n]) for n in v.dtype.names} for rec in v.ravel(order="F")]
            return items[0] if v.size == 1 else items
        if v.dtype == object:  # cell array
            return [_from_v5(x) for x in v.ravel(order="F")]
        if v.dtype.kind == "U":
            return "".join(v.ravel().tolist())
        return v
    return v


# -- v7.3 -------------------------------------------------------------------------------------
def _load_v73(path: Path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        return {k: _from_h5(f, f[k]) for k in f.keys() if not k.startswith("#")}


def _matlab_class(obj) -> str:
    c = obj.attrs.get("MATLAB_class", b"")
    return c.decode() if isinstance(c, bytes) else str(c)


def _from_h5(f, obj):
    import h5py

    cls = _matlab_class(obj)
    if isinstance(obj, h5py.Group):
        return {k: _from_h5(f, obj[k]) for k in obj.keys()}
    if obj.attrs.get("MATLAB_empty", 0):
        return np.zeros((0, 0)) if cls != "char" else ""
    data = obj[()]
    if cls == "cell" or (isinstance(data, np.ndarray) and data.dtype == h5py.ref_dtype):
        refs = np.asarray(data).T
        return [_from_h5(f, f[r]) for r in refs.ravel(order="F")]
    arr = np.asarray(data)
    if arr.ndim < 2:
        arr = arr.reshape((1,) * (2 - arr.ndim) + arr.shape)
    arr = arr.T  # HDF5 stores MATLAB's column-major axes reversed
    if cls == "char":
        return "".join(chr(c) for c in arr.ravel(order="F"))
    if cls == "logical":
        return arr.astype(bool)
    return arr


# -- helpers for readers ----------------------------------------------------------------------
def vector(value):
    """A MATLAB row or column vector (``1xn`` / ``nx1``) as a 1-D array; others unchanged."""
    arr = np.asarray(value)
    if arr.ndim == 2 and 1 in arr.shape:
        return arr.ravel()
    return arr


def is_struct(value) -> bool:
    return isinstance(value, dict)
