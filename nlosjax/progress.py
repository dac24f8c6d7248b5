"""Progress bars for long work: tqdm when run interactively, silent in batch logs.

One helper for the whole library (kernel calibration loops, chunked backprojections, eager
solver loops, batch runs)::

    from nlosjax.progress import progress

    for p in progress(points, desc="PSFs"):
        ...

    with progress(total=n_steps, desc="solve") as bar:
        for k in range(n_steps):
            ...
            bar.update()

Whether a bar is shown is decided, in this order, by

1. the ``enabled=`` argument of the call;
2. :func:`set_enabled` (a process-wide override, e.g. from a notebook or a test);
3. the environment variable ``NLOSJAX_PROGRESS`` (``1``/``true``/``on`` shows bars,
   ``0``/``false``/``off`` hides them);
4. otherwise: shown when standard error is a terminal (an interactive shell), hidden when it is
   redirected to a file or a pipe (a batch log, CI, a notebook kernel).

A hidden bar is a no-op object with the same methods (``update``, ``set_postfix``,
``set_description``, ``write``, ``close``), so calling code never branches. Bars write to
standard error and never to standard output, so printed results stay clean.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from typing import Any

__all__ = ["progress", "progress_enabled", "set_enabled", "Silent"]

_OVERRIDE: bool | None = None
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}


def set_enabled(enabled: bool | None) -> None:
    """Force progress bars on (``True``) or off (``False``) process-wide; ``None`` restores
    the automatic choice (environment variable, then terminal detection)."""
    global _OVERRIDE
    if enabled is not None and not isinstance(enabled, bool):
        raise ValueError(f"enabled: expected True, False or None, got {enabled!r}")
    _OVERRIDE = enabled


def progress_enabled(enabled: bool | None = None, stream=None) -> bool:
    """Whether a progress bar would be shown (see the module docstring for the order).

    Parameters
    ----------
    enabled : bool, optional
        An explicit choice, returned as it is.
    stream : file-like, optional
        The stream whose terminal-ness decides (standard error by default).
    """
    if enabled is not None:
        return bool(enabled)
    if _OVERRIDE is not None:
        return _OVERRIDE
    env = os.environ.get("NLOSJAX_PROGRESS")
    if env is not None:
        v = env.strip().lower()
        if v in _TRUE:
            return True
        if v in _FALSE:
            return False
        raise ValueError(f"NLOSJAX_PROGRESS: expected 1/0 (true/false, on/off), got {env!r}")
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or replaced streams
        return False


class Silent:
    """The bar that is not shown: iterates like its iterable and ignores every call."""

    def __init__(self, iterable: Iterable | None = None, total: int | None = None, **_: Any):
        self.iterable = iterable
        self.total = total
        self.n = 0

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            return iter(())
        for item in self.iterable:
            yield item
            self.n += 1

    def __len__(self) -> int:
        if self.total is not None:
            return int(self.total)
        return len(self.iterable)  # type: ignore[arg-type]

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n

    def set_postfix(self, *args: Any, **kwargs: Any) -> None:
        pass

    def set_postfix_str(self, *args: Any, **kwargs: Any) -> None:
        pass

    def set_description(self, *args: Any, **kwargs: Any) -> None:
        pass

    @staticmethod
    def write(text: str, file=None, end: str = "\n") -> None:
        """Print a line (a bar that is hidden still lets messages through)."""
        print(text, file=file if file is not None else sys.stdout, end=end)

    def close(self) -> None:
        pass


def progress(iterable: Iterable | None = None, *, total: int | None = None,
             desc: str | None = None, enabled: bool | None = None, leave: bool = False,
             unit: str = "it", **tqdm_kwargs: Any):
    """A tqdm bar when :func:`progress_enabled`, otherwise a :class:`Silent` stand-in.

    Parameters
    ----------
    iterable : iterable, optional
        What to iterate over; omit it and call ``update()`` yourself (give ``total``).
    total : int, optional
        Number of steps (taken from ``len(iterable)`` when it has one).
    desc : str, optional
        Label shown before the bar.
    enabled : bool, optional
        Force the bar on or off for this call.
    leave : bool
        Keep the finished bar on screen.
    unit : str
        Name of one step.
    **tqdm_kwargs
        Passed to ``tqdm.tqdm``.

    Returns
    -------
    tqdm.tqdm or Silent
        Usable as an iterable and as a context manager.
    """
    if not progress_enabled(enabled):
        return Silent(iterable, total=total)
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=leave, unit=unit, file=sys.stderr,
                dynamic_ncols=True, **tqdm_kwargs)
