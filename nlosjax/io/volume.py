"""Reconstructions as files: nlosjax's reconstruction HDF5 (``nj.save`` / ``nj.load``).

One writer for every albedo file nlosjax makes (``nj.save``, ``nlosjax reconstruct --out``,
the batch runs' ``albedo.h5`` and their references), one reader that ``nj.load`` calls when it
detects such a file.

Layout (HDF5, every length in metres):

========================  ==================================================================
``albedo``                dataset, the volume indexed ``[x, y, z]``, shape ``grid.shape``
                          (the array's own float dtype unless a ``dtype`` is asked for)
``nlosjax_file``          root attribute ``"reconstruction"``: what the file is
``nlosjax_file_version``  root attribute, the layout version (:data:`FORMAT_VERSION`)
``lo``, ``hi``            the grid's faces, float64 3-vectors (m)
``shape``                 ``(n_x, n_y, n_z)``, int64
``voxel_size``            ``(hi − lo) / shape``, float64 (m); informative, ``lo``/``hi`` rule
``units``                 ``"m"`` (``lo``, ``hi``, ``voxel_size`` and lengths in ``info``)
``axes``                  ``"x,y,z"``: the order of the ``albedo`` axes
``method``                the reconstruction method (``info["method"]``)
``options``               JSON: ``info["options"]``, every option the method used
``info``                  JSON: the whole ``Reconstruction.info`` (timings, iterations, ...)
*provenance*              any further root attributes, e.g. ``source`` (the capture file) of
                          ``nlosjax reconstruct``, ``run_id`` of a batch run
========================  ==================================================================

The tal files nlosjax writes use ``nlosjax_kind`` for the *scan* kind, so the file kind has its
own name, ``nlosjax_file``. ``info`` is written through :func:`nlosjax._json.to_jsonable`:
numpy/JAX values become numbers and lists, non-finite floats ``null``, tuples lists and any
other object its ``repr``, so every ``info`` writes, and reads back as plain JSON values.

Files written before this layout (``albedo`` with ``lo`` and ``hi``, no ``nlosjax_file``) are
read too, as version 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._json import to_jsonable
from ..geometry import VolumeGrid
from ..reconstruction import Reconstruction
from ._common import FormatError, float_array

__all__ = ["FILE_KIND", "FORMAT_VERSION", "write_reconstruction", "read_reconstruction",
           "is_reconstruction"]

FILE_KIND = "reconstruction"
"""The value of the root attribute ``nlosjax_file`` of a reconstruction file."""
FORMAT_VERSION = 1
"""The layout version this module writes (and the newest it reads)."""

_RESERVED = frozenset({"nlosjax_file", "nlosjax_file_version", "lo", "hi", "shape",
                       "voxel_size", "units", "axes", "method", "options", "info"})


def is_reconstruction(keys, attrs) -> bool:
    """Whether an HDF5 root with dataset names ``keys`` and attributes ``attrs`` is a
    reconstruction file (this layout, or the older ``albedo`` + ``lo`` + ``hi`` one)."""
    if "nlosjax_file" in attrs:
        return _text(attrs["nlosjax_file"]) == FILE_KIND
    return "albedo" in keys and "lo" in attrs and "hi" in attrs and "H" not in keys


def _text(v) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.ndim == 0:
        return _text(v.item())
    return str(v)


def _attr_value(value):
    """A provenance value as an HDF5 attribute: numbers and strings as they are, the rest JSON."""
    if isinstance(value, (str, bool, int, float, np.integer, np.floating, np.bool_)):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value
    return json.dumps(to_jsonable(value))


def write_reconstruction(path, reconstruction: Reconstruction, *, dtype=None,
                         provenance: dict | None = None) -> Path:
    """Write a :class:`nlosjax.Reconstruction` as a reconstruction HDF5 file, atomically.

    Parameters
    ----------
    path : path-like
        The file (its folder is created).
    reconstruction : Reconstruction
        ``albedo`` ``(n_x, n_y, n_z)`` on ``grid`` (metres), ``info`` with ``method`` and
        ``options``.
    dtype : numpy dtype, optional
        Store the albedo in this dtype (e.g. ``"float32"`` to halve a float64 volume); by
        default the array's own.
    provenance : dict, optional
        Extra root attributes (name -> str, number, numeric array; anything else is stored as
        JSON), e.g. ``{"source": "capture.h5"}``. Names of the layout (``lo``, ``info``, ...)
        are refused. When omitted, ``info["provenance"]`` (what :func:`read_reconstruction`
        returns) is used, so ``save(path, load(file))`` keeps it.

    Returns
    -------
    Path

    Raises
    ------
    ValueError
        A ``reconstruction`` that is not one, an albedo whose shape is not ``grid.shape``, a
        ``dtype`` that is not a number type, or a reserved provenance name.
    """
    from .atomic import write_hdf5_atomic

    if not isinstance(reconstruction, Reconstruction):
        raise ValueError(f"reconstruction: expected a nlosjax.Reconstruction, got "
                         f"{type(reconstruction).__name__}")
    grid = reconstruction.grid
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"reconstruction.grid: expected a nlosjax.VolumeGrid, got "
                         f"{type(grid).__name__}")
    albedo = np.asarray(reconstruction.albedo)
    if albedo.shape != tuple(grid.shape):
        raise ValueError(f"reconstruction.albedo: expected shape grid.shape = "
                         f"{tuple(grid.shape)} (n_x, n_y, n_z), got {albedo.shape}")
    if dtype is not None:
        dt = np.dtype(dtype)
        if dt.kind not in "fc":
            raise ValueError(f"dtype: expected a float (or complex) dtype such as 'float32', "
                             f"got {dt}")
        albedo = albedo.astype(dt)
    info = dict(reconstruction.info or {})
    if provenance is None:
        provenance = info.get("provenance") if isinstance(info.get("provenance"), dict) else {}
    info.pop("provenance", None)
    bad = sorted(set(provenance) & _RESERVED)
    if bad:
        raise ValueError(f"provenance: {bad} are attributes of the layout itself; choose other "
                         f"names (reserved: {sorted(_RESERVED)})")
    lo = np.asarray(grid.lo, np.float64)
    hi = np.asarray(grid.hi, np.float64)
    shape = np.asarray(grid.shape, np.int64)
    attrs = {
        "nlosjax_file": FILE_KIND,
        "nlosjax_file_version": np.int64(FORMAT_VERSION),
        "lo": lo,
        "hi": hi,
        "shape": shape,
        "voxel_size": (hi - lo) / shape,
        "units": "m",
        "axes": "x,y,z",
        "method": str(info.get("method", "unknown")),
        "options": json.dumps(to_jsonable(info.get("options", {})), sort_keys=True),
        "info": json.dumps(to_jsonable(info), sort_keys=True),
    }
    for key, value in provenance.items():
        attrs[str(key)] = _attr_value(value)
    return write_hdf5_atomic(path, {"albedo": albedo}, attrs)


def _json_attr(attrs, name, path, default):
    if name not in attrs:
        return default
    raw = _text(attrs[name])
    try:
        value = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise FormatError(path, name, f"expected JSON text, got {raw[:60]!r} ({exc})") from exc
    if not isinstance(value, type(default)):
        raise FormatError(path, name, f"expected a JSON {type(default).__name__}, got "
                                      f"{type(value).__name__}")
    return value


def read_reconstruction(path) -> Reconstruction:
    """Read a reconstruction file written by :func:`write_reconstruction` (or an older
    ``albedo`` + ``lo`` + ``hi`` file of ``nlosjax reconstruct`` / ``nlosjax run``).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    Reconstruction
        ``albedo``: numpy array ``(n_x, n_y, n_z)`` in the stored dtype; ``grid``: the
        :class:`~nlosjax.VolumeGrid` (m); ``info``: the stored info (JSON values: tuples come
        back as lists), with ``method`` and ``options`` and, when the file has further root
        attributes, ``provenance`` (e.g. ``source``, ``run_id``).

    Raises
    ------
    FormatError
        The file is not HDF5, is another kind of file, is of a newer layout version, or has a
        missing or malformed field (the message names it).
    """
    import h5py

    path = Path(path).expanduser()
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as exc:
        raise FormatError(path, None, f"could not open as HDF5 ({exc})") from exc
    with f:
        attrs = dict(f.attrs)
        keys = set(f.keys())
        if not is_reconstruction(keys, attrs):
            kind = _text(attrs["nlosjax_file"]) if "nlosjax_file" in attrs else None
            what = (f"a nlosjax {kind!r} file" if kind else
                    f"an HDF5 file with datasets {sorted(keys)}")
            raise FormatError(path, "nlosjax_file", f"not a reconstruction file: {what}; "
                                                    "expected dataset 'albedo' with attributes "
                                                    "'lo', 'hi' (written by nlosjax.save)")
        version = 0
        if "nlosjax_file_version" in attrs:
            try:
                version = int(np.asarray(attrs["nlosjax_file_version"]).item())
            except (TypeError, ValueError) as exc:
                raise FormatError(path, "nlosjax_file_version",
                                  f"expected an integer, got {attrs['nlosjax_file_version']!r}"
                                  ) from exc
            if version > FORMAT_VERSION:
                raise FormatError(path, "nlosjax_file_version",
                                  f"version {version} was written by a newer nlosjax; this one "
                                  f"reads versions up to {FORMAT_VERSION}")
        elif "nlosjax_file" in attrs:
            raise FormatError(path, "nlosjax_file_version", "missing")
        if "albedo" not in keys or not isinstance(f["albedo"], h5py.Dataset):
            raise FormatError(path, "albedo", f"missing (the file has: {sorted(keys)})")
        ds = f["albedo"]
        if ds.ndim != 3:
            raise FormatError(path, "albedo", f"expected a volume (n_x, n_y, n_z), got shape "
                                              f"{ds.shape}")
        if ds.dtype.kind not in "fciu":
            raise FormatError(path, "albedo", f"expected a numeric volume, got dtype {ds.dtype}")
        albedo = ds[...]
    lo = float_array(attrs.get("lo"), path, "lo", shape=(3,))
    hi = float_array(attrs.get("hi"), path, "hi", shape=(3,))
    if "shape" in attrs:
        stored = tuple(int(n) for n in np.asarray(attrs["shape"]).ravel())
        if stored != albedo.shape:
            raise FormatError(path, "shape", f"{stored} does not match the albedo's shape "
                                             f"{albedo.shape}")
    if "units" in attrs and _text(attrs["units"]) != "m":
        raise FormatError(path, "units", f"expected 'm' (metres), got {_text(attrs['units'])!r}")
    try:
        grid = VolumeGrid(lo, hi, albedo.shape)
    except ValueError as exc:
        raise FormatError(path, "lo/hi", str(exc)) from exc
    info = _json_attr(attrs, "info", path, {})
    if "method" in attrs:
        info.setdefault("method", _text(attrs["method"]))
    info.setdefault("options", _json_attr(attrs, "options", path, {}))
    extra = {k: to_jsonable(_text(v) if isinstance(v, bytes) else v)
             for k, v in attrs.items() if k not in _RESERVED}
    if extra:
        info["provenance"] = extra
    return Reconstruction(albedo=albedo, grid=grid, info=info)
