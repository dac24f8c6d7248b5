"""The error of a run configuration that does not validate."""

from __future__ import annotations

from ..typed import FieldError

__all__ = ["ConfigError"]


class ConfigError(FieldError):
    """A config that does not validate.

    Attributes
    ----------
    key : str
        Dotted key path (``data.simulate.noise.photons``, ``methods[0].options``); empty for the
        whole document.
    message : str
        What was expected and what was found.
    source : str or None
        The config file.
    """
