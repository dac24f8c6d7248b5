"""Readers and writers for the public NLOS capture formats, into one canonical Measurement.

``load(path)`` detects the format and returns a :class:`nlosjax.Measurement` in the frame of
``CONVENTIONS.md`` (wall in z = 0, scene at z > 0, times in metres of path without the
device-to-wall legs, data ``(n_pairs, n_bins)``), with provenance in its metadata
(``format``, ``source_file``, ``conversions``). ``save(path, m)`` writes tal HDF5, which
``load`` reads back exactly and tal opens.

Reconstructions are files too: ``save(path, reconstruction)`` writes nlosjax's reconstruction
HDF5 (:mod:`nlosjax.io.volume`: the albedo, its grid in metres, the method, options and info)
and ``load`` of such a file returns a :class:`nlosjax.Reconstruction`; where a capture is
needed, :func:`load_measurement` refuses one with a message that says what the file is.
:func:`export_tiff` and :func:`export_nifti` write a reconstruction for image viewers (Fiji,
ITK-SNAP, 3D Slicer) with its voxel size.

====================  =================================================  ==========================
format                file                                               reader
====================  =================================================  ==========================
``conv_nlos``         .mat (v5/v7/v7.3) with an ``NLOSDATA`` struct      :func:`read_conv_nlos`
``stanford_lct``      .mat with ``rect_data`` and ``width``              :func:`read_stanford_lct`
``stanford_fk``       .mat with ``meas`` (+ ``tofgrid``)                 :func:`read_stanford_fk`
``phasor_mat``        .mat with a ``dataset`` struct (phasor fields)     :func:`read_phasor_mat`
``tal``               HDF5 with ``H`` (tal, and nlosjax's own files)     :func:`read_tal`
``znlos``             HDF5 with ``data`` and ``deltaT``                  :func:`read_znlos`
``exr``               OpenEXR stack (folder or multi-part file)          :func:`read_exr`
``reconstruction``    HDF5 with ``albedo`` (nlosjax's volumes)           :func:`read_reconstruction`
====================  =================================================  ==========================
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path

from ._common import C, FormatError, UnknownFormatError
from .conv_nlos import paper_grid, read_conv_nlos
from .export import export_nifti, export_tiff
from .exr import read_exr, write_exr
from .phasor_mat import read_phasor_mat
from .stanford import FK_REFERENCE, LCT_REFERENCE, read_stanford_fk, read_stanford_lct
from .tal import read_tal, write_tal
from .utils import (
    bin_time,
    crop_time,
    downsample_grid,
    remove_legs,
    subtract_background,
    zero_bins,
)
from .volume import is_reconstruction, read_reconstruction, write_reconstruction
from .znlos import read_znlos

__all__ = [
    "C",
    "FormatError",
    "UnknownFormatError",
    "FORMATS",
    "RECONSTRUCTION",
    "LCT_REFERENCE",
    "FK_REFERENCE",
    "load",
    "load_measurement",
    "save",
    "detect_format",
    "describe",
    "suggested_grid",
    "paper_grid",
    "read_conv_nlos",
    "read_stanford_lct",
    "read_stanford_fk",
    "read_phasor_mat",
    "read_tal",
    "write_tal",
    "read_znlos",
    "read_exr",
    "write_exr",
    "read_reconstruction",
    "write_reconstruction",
    "export_tiff",
    "export_nifti",
    "bin_time",
    "crop_time",
    "zero_bins",
    "downsample_grid",
    "subtract_background",
    "remove_legs",
]

FORMATS = {
    "conv_nlos": read_conv_nlos,
    "stanford_lct": read_stanford_lct,
    "stanford_fk": read_stanford_fk,
    "phasor_mat": read_phasor_mat,
    "tal": read_tal,
    "znlos": read_znlos,
    "exr": read_exr,
}
"""The capture formats (readers returning a Measurement). ``detect_format`` may also answer
:data:`RECONSTRUCTION`, which is no capture: ``load`` reads it with
:func:`read_reconstruction`."""

RECONSTRUCTION = "reconstruction"

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _mat_format(path: Path) -> str:
    from ._mat import mat_variables

    names = set(mat_variables(path))
    if "NLOSDATA" in names:
        return "conv_nlos"
    if "rect_data" in names:
        return "stanford_lct"
    if "meas" in names:
        return "stanford_fk"
    if "dataset" in names:
        return "phasor_mat"
    if names == {"tofgrid"} or names == {"tofgrid", "pos"}:
        raise UnknownFormatError(path, "tofgrid", "this is an f-k calibration file (tof.mat); "
                                                  "load the meas file with tofgrid= this file")
    raise UnknownFormatError(path, None, f"a .mat file with variables {sorted(names)}: none of "
                                         "NLOSDATA (conv_nlos), rect_data (Stanford LCT), meas "
                                         "(Stanford f-k), dataset (phasor-field phasor_mat)")


def _hdf5_format(path: Path) -> str:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            keys = set(f.keys())
            attrs = {k: f.attrs[k] for k in ("nlosjax_file", "lo", "hi") if k in f.attrs}
    except (OSError, ValueError) as exc:
        raise FormatError(path, None, f"could not open as HDF5 ({exc})") from exc
    if is_reconstruction(keys, attrs):
        return RECONSTRUCTION
    if "H" in keys:
        return "tal"
    if "data" in keys and ("deltaT" in keys or "cameraGridPositions" in keys):
        return "znlos"
    raise UnknownFormatError(path, None, f"an HDF5 file with datasets {sorted(keys)}: neither "
                                         "H (tal) nor data + deltaT (ZNLOS) nor albedo "
                                         "(a nlosjax reconstruction)")


def detect_format(path) -> str:
    """The format name of a capture file or EXR folder (a key of :data:`FORMATS`), or
    ``"reconstruction"`` (:data:`RECONSTRUCTION`) for a nlosjax reconstruction file.

    Detection reads the file's signature and variable names, never its extension alone.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    UnknownFormatError
        When the content matches no format.
    """
    from ._mat import mat_version
    from .exr import is_exr

    path = Path(path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        if any(p.suffix.lower() == ".exr" for p in path.iterdir()):
            return "exr"
        raise UnknownFormatError(path, None, "a folder without .exr files")
    if mat_version(path) is not None:
        return _mat_format(path)
    with open(path, "rb") as f:
        head = f.read(8)
    if head == _HDF5_MAGIC:
        return _hdf5_format(path)
    if is_exr(path):
        return "exr"
    if path.stat().st_size == 0:
        raise UnknownFormatError(path, None, "the file is empty")
    raise UnknownFormatError(path, None, "not a MATLAB .mat, HDF5 or OpenEXR file")


def load(path, *, format: str | None = None, **overrides):
    """Read a capture in any supported format, or a nlosjax reconstruction file.

    Parameters
    ----------
    path : path-like
    format : str, optional
        Skip detection (a key of :data:`FORMATS`, or ``"reconstruction"``).
    **overrides
        Keywords of the format's reader (e.g. ``bin_width_ps=``, ``channel=``, ``tofgrid=``,
        ``bin_factor=``); an unknown keyword is an error that lists the accepted ones.

    Returns
    -------
    Measurement or Reconstruction
        A :class:`nlosjax.Measurement` for a capture; a :class:`nlosjax.Reconstruction` for a
        file written by ``save(path, reconstruction)`` (see :func:`read_reconstruction`). Use
        :func:`load_measurement` where only a capture will do.
    """
    path = Path(path).expanduser()
    fmt = detect_format(path) if format is None else format
    if fmt == RECONSTRUCTION:
        if overrides:
            raise ValueError(f"{path}: a reconstruction file takes no reader keywords, got "
                             f"{sorted(overrides)}")
        return read_reconstruction(path)
    if fmt not in FORMATS:
        raise ValueError(f"format: expected one of {sorted(FORMATS)} or {RECONSTRUCTION!r}, "
                         f"got {fmt!r}")
    reader = FORMATS[fmt]
    accepted = [p for p in inspect.signature(reader).parameters if p != "path"]
    unknown = sorted(set(overrides) - set(accepted))
    if unknown:
        raise ValueError(f"{path}: the {fmt} reader does not take {unknown}; it takes "
                         f"{accepted}")
    return reader(path, **overrides)


def load_measurement(path, *, format: str | None = None, **overrides):
    """:func:`load` for the places that need a capture (``nlosjax reconstruct``, batch runs).

    Returns
    -------
    Measurement

    Raises
    ------
    FormatError
        ``path`` is a nlosjax reconstruction file (an albedo volume, not a capture): the message
        says so and names the field (``albedo``).
    """
    path = Path(path).expanduser()
    fmt = detect_format(path) if format is None else format
    if fmt == RECONSTRUCTION:
        raise FormatError(path, "albedo", "this is a nlosjax reconstruction file (an albedo "
                                          "volume written by nlosjax.save or nlosjax "
                                          "reconstruct), not a capture; a measurement is "
                                          "needed here (nlosjax.load returns this file as a "
                                          "Reconstruction)")
    return load(path, format=fmt, **overrides)


def save(path, obj, **options) -> Path:
    """Write a capture or a reconstruction to ``path`` (nlosjax's own formats), atomically.

    Parameters
    ----------
    path : path-like
    obj : Measurement or Reconstruction
        A :class:`nlosjax.Measurement` is written as tal HDF5 (:func:`write_tal`, options
        ``t_start_convention=``); a :class:`nlosjax.Reconstruction` as a reconstruction HDF5
        file (:func:`write_reconstruction`, options ``dtype=``, ``provenance=``). ``load``
        reads either back.

    Returns
    -------
    Path
    """
    from ..measurement import Measurement
    from ..reconstruction import Reconstruction

    if isinstance(obj, Reconstruction):
        return write_reconstruction(path, obj, **options)
    if isinstance(obj, Measurement):
        return write_tal(path, obj, **options)
    raise ValueError(f"save: expected a nlosjax.Measurement (written as tal HDF5) or a "
                     f"nlosjax.Reconstruction (written as a reconstruction HDF5 file), got "
                     f"{type(obj).__name__}")


def suggested_grid(measurement):
    """The reconstruction grid a file suggests (e.g. the conv_nlos paper grid), or ``None``."""
    from ..geometry import VolumeGrid

    raw = measurement.metadata.get("suggested_grid")
    if raw is None:
        return None
    g = json.loads(raw)
    return VolumeGrid(g["lo"], g["hi"], tuple(g["shape"]))


def describe(path, **overrides) -> dict:
    """What ``nlosjax info`` prints: format, scan pattern, shapes, time axis, wall extent."""
    import numpy as np

    fmt = detect_format(path)
    if fmt == RECONSTRUCTION:
        raise FormatError(path, "albedo", "this is a nlosjax reconstruction file (an albedo "
                                          "volume), not a capture; nlosjax.load returns it as "
                                          "a Reconstruction")
    m = load(path, format=fmt, **overrides)
    s = m.scan
    pts = np.asarray(s.all_points())
    t0, w, n = float(m.time.t0), float(m.time.bin_width), m.time.n_bins
    out = {
        "file": str(path),
        "format": fmt,
        "scan": s.kind + (" (single laser)" if s.kind == "exhaustive" and s.n_lasers == 1
                          else ""),
        "n_pairs": s.n_pairs,
        "n_lasers": s.n_lasers,
        "n_sensors": s.n_sensors,
        "grid_shape": s.grid_shape,
        "data_shape": tuple(m.data.shape),
        "time": {"t0_m": t0, "bin_width_m": w, "n_bins": n, "t_end_m": t0 + n * w,
                 "bin_width_ps": w / C * 1e12},
        "wall": {"x_m": [float(pts[:, 0].min()), float(pts[:, 0].max())],
                 "y_m": [float(pts[:, 1].min()), float(pts[:, 1].max())],
                 "z_m": [float(pts[:, 2].min()), float(pts[:, 2].max())]},
        "metadata": m.metadata,
    }
    return out
