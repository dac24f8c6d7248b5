"""Normal-moveout (NMO) conversion of non-confocal transients to approximately confocal ones.

A pair ``(l, s)`` on a planar wall has midpoint ``m = (l + s)/2`` and half offset
``h = (s − l)/2``. For a scatterer right below the midpoint at depth ``z`` its path is
``t_nc = 2√(z² + |h|²)`` while a confocal measurement at ``m`` would see ``t_c = 2z``, so

    t_nc = √(t_c² + 4|h|²)          (the hyperbolic moveout, exact below the midpoint)

and the confocal-equivalent transient is ``i_c(t_c) = i_nc(√(t_c² + 4|h|²))``. All pairs that
share a midpoint (to the midpoint lattice) are averaged. This is the conversion of the f-k
code's ``nonconfocal_reconstruction.m`` (``reparameterize`` and ``NMO``: linear interpolation in
time, nearest midpoint, mean over the pairs of a midpoint) for nlosjax's rectified data (the
device-to-wall legs are already removed, so no per-pair time shift is needed).

For an exhaustive ``n × n`` laser grid × ``n × n`` sensor grid of pitch ``d`` the midpoints form
a ``(2n − 1) × (2n − 1)`` lattice of pitch ``d/2``; for a single laser and a sensor grid they are
the sensor grid shrunk by 2 towards the laser (pitch ``d/2``, one pair per midpoint).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import Scan
from ..measurement import Measurement

__all__ = ["nmo_to_confocal", "AMPLITUDES"]

AMPLITUDES = ("none", "falloff")
_CHUNK = 1024


def _lattice_axis(vals, spacing, name):
    """``(origin, pitch, n)`` of a uniform lattice holding every value of ``vals``."""
    lo, hi = float(vals.min()), float(vals.max())
    scale = max(hi - lo, 1e-3)
    if hi - lo <= 1e-9 * scale:
        return lo, float(spacing or 0.0) or 1.0, 1
    if spacing is None:
        v = np.sort(vals)
        uniq = v[np.r_[True, np.diff(v) > 1e-6 * scale]]
        step = float(np.diff(uniq).min())
        k = (vals - lo) / step
        if np.max(np.abs(k - np.round(k))) > 1e-3:
            raise ValueError(f"measurement.scan: the pair midpoints along {name} do not lie on "
                             "a uniform lattice; give the midpoint lattice pitch with spacing=")
    else:
        step = float(spacing)
    n = int(round((hi - lo) / step)) + 1
    return lo, step, n


@functools.partial(jax.jit, static_argnames=("gain_power", "n_nodes", "chunk"))
def _convert(data, h2, node, centres, gain_power, n_nodes, chunk):
    """Moveout-corrected transients summed per midpoint node, and the pair counts."""
    n_pairs, n_bins = data.shape
    m = -(-n_pairs // chunk) * chunk
    pad = m - n_pairs
    data = jnp.pad(data, ((0, pad), (0, 0)))
    h2 = jnp.pad(h2, (0, pad))
    node = jnp.pad(node, (0, pad), constant_values=n_nodes)  # padding lands in a spare node
    tc = centres

    def step(acc, xs):
        d, hh, nd = xs
        tq = jnp.sqrt(jnp.maximum(tc, 0.0)[None, :] ** 2 + 4.0 * hh[:, None])
        v = jax.vmap(lambda q, row: jnp.interp(q, centres, row, left=0.0, right=0.0))(tq, d)
        v = jnp.where(tc[None, :] > 0, v, 0.0)
        if gain_power:
            v = v * (tq / jnp.maximum(tc, 1e-12)[None, :]) ** gain_power
        return acc + jax.ops.segment_sum(v, nd, num_segments=n_nodes + 1), None

    xs = (data.reshape(-1, chunk, n_bins), h2.reshape(-1, chunk), node.reshape(-1, chunk))
    acc, _ = jax.lax.scan(step, jnp.zeros((n_nodes + 1, n_bins), data.dtype), xs)
    return acc[:n_nodes]


def nmo_to_confocal(measurement: Measurement, *, spacing=None, amplitude: str = "none",
                    dtype=None) -> Measurement:
    """Emulate a confocal grid scan from non-confocal (5D, single-laser, pairs) transients.

    Parameters
    ----------
    measurement : Measurement
        Any scan on a planar wall (``z = const``); a confocal one is returned unchanged.
    spacing : float or (float, float), optional
        Pitch (m) of the midpoint lattice along x (and y). Inferred from the midpoints when
        omitted (they must then lie on a uniform lattice, as for grid scans).
    amplitude : {"none", "falloff"}
        ``"none"`` (the reference) keeps the interpolated values; ``"falloff"`` also multiplies
        by ``(t_nc / t_c)⁴``, the ratio of the confocal and non-confocal ``1/r⁴`` falloff below
        the midpoint.
    dtype : optional
        Computation dtype; the data's by default.

    Returns
    -------
    Measurement
        Confocal scan at the midpoint lattice (``grid_shape = (n_x, n_y)``, x-major) on the same
        time axis; midpoints that no pair maps to hold zeros. ``meta`` records the conversion
        and the number of pairs per midpoint.

    Raises
    ------
    ValueError
        If the wall is not planar, the midpoints are not on a lattice (without ``spacing``), or
        an option is invalid.
    """
    if not isinstance(measurement, Measurement):
        raise ValueError(f"measurement: expected a nlosjax.Measurement, got "
                         f"{type(measurement).__name__}")
    scan = measurement.scan
    if scan.kind == "confocal":
        return measurement
    if amplitude not in AMPLITUDES:
        raise ValueError(f"amplitude: expected one of {AMPLITUDES}, got {amplitude!r}")
    lp = np.asarray(scan.lasers, np.float64)
    sp = np.asarray(scan.sensors, np.float64)
    z = np.concatenate([lp[:, 2], sp[:, 2]])
    scale = max(float(np.ptp(np.concatenate([lp[:, :2], sp[:, :2]]))), 1e-3)
    if np.ptp(z) > 1e-6 * scale:
        raise ValueError(f"measurement.scan: the relay wall is not planar (points span z = "
                         f"[{z.min():.4g}, {z.max():.4g}] m); normal moveout needs z = const")
    if spacing is None:
        sx = sy = None
    else:
        sx, sy = (spacing, spacing) if np.ndim(spacing) == 0 else tuple(spacing)
        for v in (sx, sy):
            if not float(v) > 0:
                raise ValueError(f"spacing: expected a positive pitch in metres, got {spacing}")
    mid = 0.5 * (lp + sp)
    h2 = np.sum((0.5 * (sp - lp)) ** 2, axis=1)
    x0, dx, nx = _lattice_axis(mid[:, 0], sx, "x")
    y0, dy, ny = _lattice_axis(mid[:, 1], sy, "y")
    if nx * ny > 4 * scan.n_pairs + 16:
        raise ValueError(f"measurement.scan: the midpoint lattice ({nx} x {ny}) is much larger "
                         f"than the {scan.n_pairs} pairs; give a coarser spacing=")
    ix = np.clip(np.round((mid[:, 0] - x0) / dx).astype(np.int64), 0, nx - 1)
    iy = np.clip(np.round((mid[:, 1] - y0) / dy).astype(np.int64), 0, ny - 1)
    node = ix * ny + iy
    counts = np.bincount(node, minlength=nx * ny)
    data = measurement.data
    dt = data.dtype if dtype is None else jnp.dtype(dtype)
    time = measurement.time
    centres = time.centers().astype(dt)
    summed = _convert(data.astype(dt), jnp.asarray(h2, dt), jnp.asarray(node, jnp.int32),
                      centres, 4 if amplitude == "falloff" else 0, nx * ny,
                      min(_CHUNK, scan.n_pairs))
    out = summed / jnp.asarray(np.maximum(counts, 1), dt)[:, None]
    X, Y = np.meshgrid(x0 + dx * np.arange(nx), y0 + dy * np.arange(ny), indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, float(np.mean(z)))], axis=-1)
    meta = measurement.metadata
    steps = [meta.get("conversions", "")] if meta.get("conversions") else []
    steps.append(f"normal moveout: {scan.n_pairs} {scan.kind} pairs -> {nx} x {ny} confocal "
                 f"midpoints (pitch {dx:.4g} x {dy:.4g} m), t_nc = sqrt(t_c^2 + 4|h|^2), "
                 f"amplitude {amplitude!r}")
    meta.update({"conversions": "; ".join(steps), "nmo_source_kind": scan.kind,
                 "nmo_pairs_per_midpoint": f"min {counts.min()}, max {counts.max()}, "
                                           f"empty {int(np.sum(counts == 0))}"})
    return Measurement(Scan.confocal(pts, grid_shape=(nx, ny)), time, out, meta)
