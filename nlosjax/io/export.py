"""Reconstructions for image viewers: a TIFF stack (Fiji / ImageJ) and NIfTI (ITK-SNAP, Slicer).

Both keep the voxel size, in the unit asked for (millimetres by default: NLOS voxels are a
few mm), so a viewer measures distances in the scene's units:

* :func:`export_tiff`: an ImageJ hyperstack, one page per depth slice (``Z`` pages of ``Y``
  rows × ``X`` columns, float32), with ``spacing`` (the z step), ``unit`` and the grid's
  origin in the ImageJ description and the x/y pixel size in the ``XResolution`` /
  ``YResolution`` tags (pixels per unit; ``ResolutionUnit`` *none* as ImageJ writes it, or
  *centimeter* when the unit is ``"cm"``, which plain TIFF readers understand too).
* :func:`export_nifti`: a NIfTI-1 volume indexed ``[x, y, z]`` like nlosjax's albedo, with a
  q-form and s-form affine that maps voxel indices ``(i, j, k)`` to the voxel **centres**
  ``lo + (index + ½)·voxel_size`` of the world frame (wall in z = 0), and ``xyzt_units`` set to
  the unit.

Files are written atomically with the permissions ``open()`` would give them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..reconstruction import Reconstruction
from .atomic import atomic_path

__all__ = ["export_tiff", "export_nifti", "UNITS"]

#: unit name -> metres per unit
UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6}
_NIFTI_UNITS = {"m": "meter", "mm": "mm", "um": "micron"}


def _volume(reconstruction, who: str):
    if not isinstance(reconstruction, Reconstruction):
        raise ValueError(f"reconstruction: expected a nlosjax.Reconstruction, got "
                         f"{type(reconstruction).__name__}")
    a = np.asarray(reconstruction.albedo)
    grid = reconstruction.grid
    if a.shape != tuple(grid.shape):
        raise ValueError(f"reconstruction.albedo: expected shape grid.shape = "
                         f"{tuple(grid.shape)} (n_x, n_y, n_z), got {a.shape}")
    if np.iscomplexobj(a):
        raise ValueError(f"reconstruction.albedo: {who} needs real voxels; take np.abs first")
    lo = np.asarray(grid.lo, np.float64)
    size = (np.asarray(grid.hi, np.float64) - lo) / np.asarray(grid.shape, np.float64)
    return a.astype(np.float32), lo, size


def _unit(unit, allowed) -> float:
    if unit not in allowed:
        raise ValueError(f"unit: expected one of {sorted(allowed)}, got {unit!r}")
    return UNITS[unit]


def export_tiff(path, reconstruction: Reconstruction, *, unit: str = "mm") -> Path:
    """Write the albedo as an ImageJ hyperstack TIFF that Fiji opens with its voxel size.

    Parameters
    ----------
    path : path-like
        The ``.tif`` file (its folder is created).
    reconstruction : Reconstruction
        ``albedo`` ``(n_x, n_y, n_z)`` on ``grid`` (m).
    unit : {"mm", "cm", "m", "um"}
        Unit of the calibration (Fiji shows ``um`` as µm).

    Returns
    -------
    Path

    Notes
    -----
    The stack is ``albedo.transpose(2, 1, 0)``: page ``k`` is depth slice z_k, row ``j`` is
    y_j (downwards in the viewer, as in every image viewer), column ``i`` is x_i; values as
    float32 (ImageJ reads no float64). The ImageJ origin (``xorigin`` ... in pixels) puts the
    lower face of voxel 0 at the grid's ``lo``, so Fiji's coordinates are the world's, in
    ``unit``.
    """
    import tifffile

    a, lo, size = _volume(reconstruction, "a TIFF stack")
    scale = _unit(unit, UNITS)
    px = size / scale  # voxel size in `unit`
    stack = np.ascontiguousarray(a.transpose(2, 1, 0))  # (Z, Y, X)
    meta = {"axes": "ZYX", "spacing": float(px[2]), "unit": unit,
            "xorigin": float(-lo[0] / size[0]), "yorigin": float(-lo[1] / size[1]),
            "zorigin": float(-lo[2] / size[2]),
            "min": float(a.min()) if a.size else 0.0, "max": float(a.max()) if a.size else 0.0}
    with atomic_path(path, suffix=".tif.tmp") as tmp:
        tifffile.imwrite(tmp, stack, imagej=True, resolution=(1.0 / px[0], 1.0 / px[1]),
                         resolutionunit="CENTIMETER" if unit == "cm" else "NONE",
                         metadata=meta)
    return Path(path)


def export_nifti(path, reconstruction: Reconstruction, *, unit: str = "mm") -> Path:
    """Write the albedo as a NIfTI-1 file whose affine maps voxel indices to world positions.

    Parameters
    ----------
    path : path-like
        ``.nii`` or ``.nii.gz`` (gzip-compressed).
    reconstruction : Reconstruction
        ``albedo`` ``(n_x, n_y, n_z)`` on ``grid`` (m).
    unit : {"mm", "m", "um"}
        Unit of the affine and of ``xyzt_units`` (NIfTI has no centimetre).

    Returns
    -------
    Path

    Notes
    -----
    ``affine @ (i, j, k, 1) = (lo + (i + ½, j + ½, k + ½)·voxel_size) / unit``: the centre of
    voxel ``[i, j, k]`` in nlosjax's world frame (x, y on the wall, z into the hidden scene),
    stored as both q-form and s-form (code *aligned*). Values are float32.
    """
    import nibabel as nib

    path = Path(path)
    name = path.name.lower()
    if name.endswith(".nii.gz"):
        suffix = ".nii.gz"
    elif name.endswith(".nii"):
        suffix = ".nii"
    else:
        raise ValueError(f"path: expected a .nii or .nii.gz file name, got {path.name!r}")
    a, lo, size = _volume(reconstruction, "NIfTI")
    scale = _unit(unit, _NIFTI_UNITS)
    affine = np.eye(4)
    affine[:3, :3] = np.diag(size / scale)
    affine[:3, 3] = (lo + 0.5 * size) / scale
    img = nib.Nifti1Image(a, affine)
    img.header.set_xyzt_units(xyz=_NIFTI_UNITS[unit])
    img.set_qform(affine, code="aligned")
    img.set_sform(affine, code="aligned")
    method = str(reconstruction.info.get("method", "")) if reconstruction.info else ""
    img.header["descrip"] = f"nlosjax {method}".strip()[:79].encode("ascii", "replace")
    with atomic_path(path, suffix=suffix) as tmp:
        nib.save(img, tmp)
    return path
