"""PNG figures of a reconstructed volume for batch runs and the demo (matplotlib, no display).

* :func:`depth_image`: the depth map of a volume — in every ``(x, y)`` column the z (m) of the
  brightest voxel, kept where the column's maximum (the z-MIP) reaches a fraction of the
  volume's maximum, NaN elsewhere;
* :func:`write_depth_png`: that map with a colour bar labelled in cm or m;
* :func:`save_png`: any matplotlib figure to a PNG file through nlosjax's atomic writer
  (complete file or none, mode ``0o666 & ~umask``).

Figures are made with :class:`matplotlib.figure.Figure` and the Agg canvas, never pyplot, so
nothing global changes and no display is needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import VolumeGrid
from .atomic import atomic_path

__all__ = ["save_png", "depth_image", "depth_figure", "write_depth_png"]


def save_png(fig, path, *, dpi: int = 100) -> Path:
    """Render ``fig`` (a :class:`matplotlib.figure.Figure`) to the PNG file ``path``
    atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    with atomic_path(path, suffix=".png.tmp") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return Path(path)


def depth_image(albedo, grid: VolumeGrid, *, threshold: float = 0.2) -> np.ndarray:
    """Depth (m) of the brightest voxel of every ``(x, y)`` column where the volume is bright.

    Parameters
    ----------
    albedo : (n_x, n_y, n_z) array
        Negative values count as 0 (as in the MIP images).
    grid : VolumeGrid
    threshold : float
        A column is kept where its maximum is at least ``threshold`` times the volume's
        maximum, in (0, 1].

    Returns
    -------
    (n_x, n_y) float64 array
        z of the voxel centre holding the column maximum (the first on ties), NaN in the
        columns below the threshold (all NaN when no voxel is positive).
    """
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold: expected a fraction of the maximum in (0, 1], got "
                         f"{threshold}")
    if not isinstance(grid, VolumeGrid):
        raise ValueError(f"grid: expected a nlosjax.VolumeGrid, got {type(grid).__name__}")
    a = np.asarray(albedo, np.float64)
    if a.ndim != 3 or a.shape != tuple(grid.shape):
        raise ValueError(f"albedo: expected shape grid.shape = {tuple(grid.shape)} "
                         f"(n_x, n_y, n_z), got {a.shape}")
    a = np.where(np.isfinite(a), np.maximum(a, 0.0), 0.0)
    lo_z, hi_z = float(grid.lo[2]), float(grid.hi[2])
    n_z = grid.shape[2]
    z = lo_z + (np.arange(n_z) + 0.5) * (hi_z - lo_z) / n_z
    peak = a.max(axis=2)
    top = float(peak.max()) if peak.size else 0.0
    depth = z[np.argmax(a, axis=2)]
    if not top > 0:
        return np.full(peak.shape, np.nan)
    return np.where(peak >= threshold * top, depth, np.nan)


def depth_figure(albedo, grid: VolumeGrid, *, threshold: float = 0.2,
                 title: str | None = None, unit: str = "auto"):
    """The depth map (:func:`depth_image`) as a :class:`matplotlib.figure.Figure` with a colour
    bar; the arguments are those of :func:`write_depth_png`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if unit not in ("auto", "cm", "m"):
        raise ValueError(f"unit: expected 'auto', 'cm' or 'm', got {unit!r}")
    depth = depth_image(albedo, grid, threshold=threshold)
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    if unit == "auto":
        unit = "cm" if hi[2] - lo[2] < 2.0 else "m"
    scale = 100.0 if unit == "cm" else 1.0
    fig = Figure(figsize=(4.2, 3.3))
    FigureCanvasAgg(fig)  # tight_layout measures text with the Agg renderer
    ax = fig.add_subplot()
    masked = np.ma.masked_invalid(depth.T * scale)
    im = ax.imshow(masked, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]),
                   cmap="viridis", vmin=lo[2] * scale, vmax=hi[2] * scale,
                   interpolation="nearest", aspect="equal")
    ax.set_facecolor("0.85")  # masked columns
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    head = f"{title}\n" if title else ""
    ax.set_title(f"{head}depth (brightest voxel, MIP ≥ {threshold:g}·max)", fontsize=8)
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label(f"depth z ({unit})", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    fig.tight_layout()
    return fig


def write_depth_png(path, albedo, grid: VolumeGrid, *, threshold: float = 0.2,
                    title: str | None = None, unit: str = "auto", dpi: int = 100) -> Path:
    """Write the depth map (:func:`depth_image`) as a PNG with a colour bar.

    Parameters
    ----------
    path : path-like
        The PNG file (its folder is created).
    albedo : (n_x, n_y, n_z) array
    grid : VolumeGrid
        Its x-y extent gives the axes (m); its z range the colour scale.
    threshold : float
        Columns below ``threshold`` times the maximum are left blank (masked, grey).
    title : str, optional
        Text above the image (the depth caption follows on its own line).
    unit : {"auto", "cm", "m"}
        Unit of the colour bar; ``auto`` is cm when the grid is less than 2 m deep, else m.
    dpi : int

    Returns
    -------
    Path
    """
    fig = depth_figure(albedo, grid, threshold=threshold, title=title, unit=unit)
    return save_png(fig, path, dpi=dpi)
