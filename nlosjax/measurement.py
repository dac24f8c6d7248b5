"""A transient measurement: scan pairs, time axis and the (n_pairs, n_bins) data."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validate as V
from .geometry import Scan, TimeAxis

__all__ = ["Measurement"]


class Measurement(eqx.Module):
    """Transients measured on the relay wall.

    Parameters
    ----------
    scan : Scan
        The measured pairs.
    time : TimeAxis
        Time axis (m of optical path, device-to-wall legs excluded).
    data : (n_pairs, n_bins) array
        Transients, pair-major. Integer counts are converted to floats.
    meta : dict, optional
        Provenance (source file, original format, conversions done). Stored as a sorted tuple of
        ``(key, str(value))`` pairs so that the Measurement stays hashable as a static field;
        read it back with :attr:`metadata`.
    """

    scan: Scan
    time: TimeAxis
    data: Float[Array, "n_pairs n_bins"]
    meta: tuple[tuple[str, str], ...] = eqx.field(static=True)

    def __init__(self, scan, time, data, meta=None):
        if not isinstance(scan, Scan):
            raise ValueError(
                f"Measurement.scan: expected a nlosjax.Scan, got {type(scan).__name__}")
        if not isinstance(time, TimeAxis):
            raise ValueError(
                f"Measurement.time: expected a nlosjax.TimeAxis, got {type(time).__name__}"
            )
        data = V.as_float_array(data, "Measurement.data")
        expected = (scan.n_pairs, time.n_bins)
        if data.shape != expected:
            hint = ""
            if data.ndim != 2:
                hint = " (reshape grid data to (n_pairs, n_bins), pair-major)"
            elif data.shape == expected[::-1]:
                hint = " (the axes look swapped: data is pair-major, time last)"
            raise ValueError(
                f"Measurement.data: expected shape (n_pairs, n_bins) = {expected} for this scan "
                f"and time axis, got {tuple(data.shape)}{hint}"
            )
        V.check_finite(data, "Measurement.data")
        self.scan = scan
        self.time = time
        self.data = data
        if meta is None:
            meta = {}
        if isinstance(meta, dict):
            meta = tuple(sorted((str(k), str(v)) for k, v in meta.items()))
        self.meta = tuple(meta)

    @property
    def metadata(self) -> dict[str, str]:
        return dict(self.meta)

    def with_data(self, data, time: TimeAxis | None = None, **meta) -> Measurement:
        """A copy with new data (and time axis); ``meta`` entries are added to the provenance."""
        m = self.metadata
        m.update({k: str(v) for k, v in meta.items()})
        return Measurement(self.scan, self.time if time is None else time, data, m)

    def crop_time(self, start: int, stop: int) -> Measurement:
        """Keep bins ``start .. stop-1``."""
        time = self.time.crop(start, stop)
        return self.with_data(self.data[:, start:stop], time)

    def grid_data(self):
        """Data reshaped to ``scan.grid_shape + (n_bins,)``."""
        if self.scan.grid_shape is None:
            raise ValueError("Measurement.scan.grid_shape: this scan was not taken on a grid")
        return jnp.reshape(self.data, self.scan.grid_shape + (self.time.n_bins,))
