"""Deriving a voxel grid from a capture, and the time bins a grid can reach."""

from __future__ import annotations

import dataclasses

import numpy as np

from .geometry import Scan, TimeAxis, VolumeGrid

__all__ = ["default_grid", "reachable_bins", "choose_time_binning", "binned_axis", "bin_data",
           "find_wall_return", "WallReturn"]


def _pair_half_separation(scan: Scan) -> np.ndarray:
    """Half the laser–sensor distance of every pair (m); factored for exhaustive scans."""
    s = np.asarray(scan.sensor_points, dtype=np.float64)
    if scan.kind == "confocal":
        return np.zeros(len(s))
    l = np.asarray(scan.laser_points, dtype=np.float64)
    if scan.kind == "exhaustive":
        return 0.5 * np.linalg.norm(l[:, None, :] - s[None, :, :], axis=-1).ravel()
    return 0.5 * np.linalg.norm(l - s, axis=-1)


def default_grid(scan: Scan, time: TimeAxis, *, voxel_size: float | None = None,
                 max_shape=(128, 128, 128), columns: str = "footprint") -> VolumeGrid:
    """The part of the hidden space that the measured time window can reach.

    Laterally (``columns="footprint"``, the default) the grid spans the scan's footprint (the
    bounding box of its wall points) in voxels of the depth voxel's size. With
    ``columns="lattice"`` on a confocal lattice (the points inferred as one to float32
    tolerance, :func:`nlosjax.lattice.find_lattice`) it has one voxel column per scan column
    instead: voxel centres at the scan points, the lattice's pitch (a lattice of more than
    ``max_shape`` columns takes every k-th: voxels of k pitches, still on the columns), LCT's
    native lateral grid. Not the default, because it is coarser than what the time bins
    resolve: on the toy capture (26² scan, 4 cm pitch) gram-wiener and f-k show stripes on
    the footprint's 105² grid that its 26² lattice grid loses
    (``benchmarks/grid_columns.py``). In depth it spans ``[z_min, z_max]`` where ``z_max``
    is the deepest point any pair can see before the window ends (``√((t_end/2)² − a²)`` for
    a pair of half-separation ``a``) and ``z_min`` the shallowest depth at which the first bin
    can be reached below a pair (never closer to the wall than half a bin), in voxels of
    ``w/2`` (one bin of round-trip path: the depth the time bins resolve) unless
    ``voxel_size`` is given, coarsened so that no axis exceeds ``max_shape``.
    """
    if columns not in ("footprint", "lattice"):
        raise ValueError(f"columns: expected 'footprint' or 'lattice', got {columns!r}")
    pts = np.asarray(scan.all_points(), dtype=np.float64)
    w, t0, t_end = (float(time.bin_width), float(time.t0), float(time.t_end))
    a = _pair_half_separation(scan)
    zmax_p = np.sqrt(np.maximum((t_end / 2) ** 2 - a**2, 0.0))
    z_wall = float(pts[:, 2].max())
    z_max = z_wall + float(zmax_p.max())
    z_min_p = np.sqrt(np.maximum((t0 / 2) ** 2 - a**2, 0.0))
    z_min = z_wall + max(float(z_min_p.min()), w / 2)
    if not z_max > z_min:
        raise ValueError(
            f"time: the window [{t0:.4g}, {t_end:.4g}] m of path reaches no depth in front of "
            "the wall; check TimeAxis.t0 and bin_width (metres of path)"
        )
    lo = np.array([pts[:, 0].min(), pts[:, 1].min(), z_min])
    hi = np.array([pts[:, 0].max(), pts[:, 1].max(), z_max])
    # a single line or point of scan points still gets a lateral extent of one voxel
    h = w / 2 if voxel_size is None else float(voxel_size)
    if not h > 0:
        raise ValueError(f"voxel_size: expected a positive size in metres, got {voxel_size}")
    for ax in (0, 1):
        if hi[ax] - lo[ax] < h:
            c = 0.5 * (lo[ax] + hi[ax])
            lo[ax], hi[ax] = c - h / 2, c + h / 2
    shape = [int(min(max(1, np.ceil((hi[i] - lo[i]) / h)), max_shape[i])) for i in range(3)]
    lat = _lattice_columns(scan) if columns == "lattice" and voxel_size is None else None
    if columns == "lattice" and lat is None:
        raise ValueError("columns='lattice': the scan points are not an evenly spaced confocal "
                         "lattice (nlosjax.lattice.find_lattice); use columns='footprint'")
    if lat is not None:
        for ax, nodes in ((0, lat.xs), (1, lat.ys)):
            step = -(-len(nodes) // int(max_shape[ax]))  # every step-th column
            cols = nodes[::step]
            pitch = (nodes[-1] - nodes[0]) / (len(nodes) - 1) * step
            lo[ax], hi[ax] = cols[0] - pitch / 2, cols[-1] + pitch / 2
            shape[ax] = len(cols)
    return VolumeGrid(lo, hi, tuple(shape))


def _lattice_columns(scan: Scan):
    """The confocal scan's lattice when it is an evenly spaced one of at least 2 × 2 points on
    a plane, else ``None``."""
    from .lattice import find_lattice

    if scan.kind != "confocal":
        return None
    lat = find_lattice(scan.sensor_points)
    if lat is None or not all(lat.uniform) or min(lat.shape) < 2:
        return None
    return lat


def reachable_bins(scan: Scan, time: TimeAxis, grid: VolumeGrid) -> tuple[int, int]:
    """Bins ``[start, stop)`` that some voxel of ``grid`` can reach (a conservative bound).

    Uses the distance from every wall point to the grid box (lower bound of a leg) and to its
    farthest corner (upper bound), so no reachable bin is dropped.
    """
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)

    def near_far(p):
        near = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=-1)
        far = np.linalg.norm(np.maximum(np.abs(p - lo), np.abs(p - hi)), axis=-1)
        return near, far

    s_near, s_far = near_far(np.asarray(scan.sensor_points, np.float64))
    if scan.kind == "confocal":
        pmin, pmax = 2 * s_near.min(), 2 * s_far.max()
    else:
        l_near, l_far = near_far(np.asarray(scan.laser_points, np.float64))
        if scan.kind == "exhaustive":
            pmin, pmax = l_near.min() + s_near.min(), l_far.max() + s_far.max()
        else:
            pmin, pmax = (l_near + s_near).min(), (l_far + s_far).max()
    w, t0 = float(time.bin_width), float(time.t0)
    # linear interpolation reaches half a bin further on each side
    start = int(np.clip(np.floor((pmin - t0) / w - 0.5), 0, time.n_bins))
    stop = int(np.clip(np.ceil((pmax - t0) / w + 0.5) + 1, 0, time.n_bins))
    return start, max(stop, start)



def choose_time_binning(time: TimeAxis, grid: VolumeGrid, binning=1) -> tuple[int, str]:
    """``(factor, why)``: how many consecutive time bins to sum before reconstructing onto
    ``grid``.

    ``1`` (the default of :func:`nlosjax.reconstruct` and :func:`nlosjax.plan`): the bins as
    measured. ``"grid"``: ``floor(2 h_min / w)`` bins (``h_min`` the smallest voxel edge), so
    that one bin spans the path of one voxel step — the bins :func:`default_grid` gives its
    voxels (``h = w/2``). Every path-domain step (the backprojection's time ladder, the
    kernel's PSFs, LCT's and f-k's resampling) then shrinks by that factor: on the raw
    Stanford SU capture (2048 bins of 1.2 mm) into its derived 128³ grid, 9 bins, and
    ``gram-wiener`` went from 157 s to 36 s with the same MIP to the eye. It is not the
    default because the sub-voxel timing is information: on simulated confocal captures
    (32² scan, 2 mm bins, 32³ grid of 9.4 mm voxels, Gaussian jitter of 4 and 7.5 mm of path)
    summing 4 bins lowered gram-wiener's MIP IoU by 0.03–0.04 and raised the bunny's depth
    RMSE from 20 to 30–34 mm, and summing 2 bins cost 0.01 IoU. An integer is used as given.

    Parameters
    ----------
    time : TimeAxis
    grid : VolumeGrid
    binning : int or "grid"

    Returns
    -------
    (int, str)
    """
    w = float(time.bin_width)
    if isinstance(binning, str):
        if binning != "grid":
            raise ValueError(f"time_binning: expected a positive integer or 'grid', got "
                             f"{binning!r}")
        h = float(np.min(np.asarray(grid.voxel_size, np.float64)))
        step = 2.0 * h
        # a hair of slack: 2 h from a float32 grid may fall just short of k·w
        f = min(max(1, int(np.floor(step / w * (1 + 1e-6)))), time.n_bins)
        if f == 1:
            return 1, (f"time_binning='grid': bins kept, one bin ({w * 1e3:.4g} mm of path) "
                       f"is no finer than the path of one voxel step ({step * 1e3:.4g} mm)")
        return f, (f"time_binning='grid': {f} bins summed, one voxel step ({h * 1e3:.4g} mm) "
                   f"changes a path by up to {step * 1e3:.4g} mm = {step / w:.3g} bins of "
                   f"{w * 1e3:.4g} mm")
    if isinstance(binning, bool) or not isinstance(binning, (int, np.integer)) or binning < 1:
        raise ValueError(f"time_binning: expected a positive integer or 'grid', got "
                         f"{binning!r}")
    f = min(int(binning), time.n_bins)
    return f, ("the bins as measured" if f == 1 else f"{f} bins summed (asked for)")


def binned_axis(time: TimeAxis, factor: int) -> TimeAxis:
    """The time axis after :func:`bin_data` by ``factor`` (same ``t0``; the last, partial
    group counts as a whole bin)."""
    if factor == 1:
        return time
    return TimeAxis(time.t0, time.bin_width * factor, -(-time.n_bins // factor))


def bin_data(data, factor: int):
    """Sum groups of ``factor`` consecutive bins of ``(n_pairs, n_bins)`` transients.

    Works on numpy and JAX arrays alike (jit, grad, vmap over leading axes): a trailing partial
    group is zero-padded, so no photon is dropped (:func:`binned_axis` is the matching axis).
    """
    if factor == 1:
        return data
    xp = np if isinstance(data, np.ndarray) else __import__("jax").numpy
    n = data.shape[-1]
    pad = (-n) % factor
    if pad:
        widths = [(0, 0)] * (data.ndim - 1) + [(0, pad)]
        data = xp.pad(data, widths)
    return data.reshape(data.shape[:-1] + ((n + pad) // factor, factor)).sum(-1)


@dataclasses.dataclass(frozen=True)
class WallReturn:
    """The direct return of the relay wall found in a capture (:func:`find_wall_return`).

    Attributes
    ----------
    found : bool
    start : (n_pairs,) int array
        Each pair's first bin after the return's tail (0 everywhere when none was found).
    peak_m, end_m : float
        Where the return peaks and where its tail ends, in metres of path beyond each pair's
        direct path ``|l − s|``.
    reason : str
    """

    found: bool
    start: np.ndarray
    peak_m: float
    end_m: float
    reason: str

    def info(self) -> dict:
        return {"found": self.found, "peak_m": self.peak_m, "end_m": self.end_m,
                "excluded_bins_max": int(self.start.max()) if self.start.size else 0,
                "reason": self.reason}


def find_wall_return(scan: Scan, time: TimeAxis, data, *, search: float = 0.1,
                     prominence: float = 10.0) -> WallReturn:
    """Find the direct wall return (the first bounce, laser spot → sensor spot) and its tail.

    Each pair's transient is read relative to its direct path ``|l − s|`` (0 for a confocal
    pair) and the pairs are summed. The return is the peak of that profile within
    ``±search`` (m of path; a time origin off by that much still finds it) when it is the
    brightest sample of the whole profile and ``prominence`` times its median: the lit wall
    outshines the hidden scene by orders of magnitude. Its tail ends at the first minimum of
    the profile smoothed over 1 cm of path (the valley between the tail and the hidden scene);
    every bin before that is excluded.

    Parameters
    ----------
    scan, time : Scan, TimeAxis
    data : (n_pairs, n_bins) array
    search, prominence : float

    Returns
    -------
    WallReturn
    """
    from scipy import sparse
    from scipy.ndimage import gaussian_filter1d

    d = np.asarray(data)
    if not np.issubdtype(d.dtype, np.floating):  # counts: the sums below must not overflow
        d = d.astype(np.float64)
    w, t0, n_t = float(time.bin_width), float(time.t0), int(time.n_bins)
    direct = 2 * _pair_half_separation(scan)  # |l − s| of every pair
    lag = np.floor((direct - t0) / w).astype(int)  # the bin of each direct path
    none = np.zeros(len(d), int)
    half = int(np.ceil(search / w))
    # sum the pairs that share a lag (one sparse product), then lay each sum at its lag
    lags, inv = np.unique(lag, return_inverse=True)
    group = sparse.csr_matrix((np.ones(len(d)), (inv, np.arange(len(d)))),
                              shape=(len(lags), len(d)))
    sums = np.asarray(group.astype(d.dtype) @ d, np.float64)  # float32 sums: ample here
    rel = np.arange(-half, n_t)
    prof = np.zeros(len(rel))
    seen = np.zeros(len(rel), bool)
    for L, row in zip(lags, sums, strict=True):
        lo, hi = max(0, -half + L), min(n_t, n_t + L)  # bins k = L + r inside the window
        if hi > lo:
            prof[lo - L + half:hi - L + half] += row[lo:hi]
            seen[lo - L + half:hi - L + half] = True
    near = slice(0, 2 * half + 1)
    k = int(np.argmax(prof[near]))
    peak = float(prof[k])
    med = float(np.median(prof[seen])) if seen.any() else 0.0
    if not (peak > 0 and peak >= prof.max() and peak >= prominence * med):
        return WallReturn(False, none, float("nan"), float("nan"),
                          f"no return within ±{search:g} m of the direct paths outshines the "
                          f"rest of the transient ({prominence:g}× its median)")
    sig = max(1.0, 0.01 / w)
    smooth = gaussian_filter1d(prof, sig, mode="nearest")
    # smoothing moves the peak of a sharp return by up to a few σ: descend from there
    end = k + int(np.argmax(smooth[k:k + int(4 * sig) + 1]))
    while end + 1 < len(smooth) and smooth[end + 1] < smooth[end]:
        end += 1
    start = np.clip(lag + rel[end], 0, n_t)
    return WallReturn(True, start, float(rel[k] * w), float(rel[end] * w),
                      f"the summed transient peaks {peak / max(med, 1e-30):.3g}× its median "
                      f"{rel[k] * w:+.3g} m from the direct paths; its tail ends at the first "
                      f"minimum, {rel[end] * w:.3g} m of path beyond them")
