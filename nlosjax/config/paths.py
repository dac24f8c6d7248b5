"""Paths in run configurations: ``~`` and ``${VAR}`` / ``${VAR:-default}`` expanded, relative
paths resolved against the config file's folder."""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import ConfigError

__all__ = ["resolve_path"]

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def resolve_path(path: str, base_dir, key: str = "path") -> Path:
    """Expand ``~`` and ``${VAR}`` / ``${VAR:-default}``; resolve relative to ``base_dir``.

    Raises
    ------
    ConfigError
        When a ``${VAR}`` without a default is not set.
    """

    def sub(m):
        val = os.environ.get(m.group(1))
        if val:
            return val
        if m.group(2) is not None:
            return m.group(2)
        raise ConfigError(key, f"the environment variable {m.group(1)} is not set (write "
                               f"${{{m.group(1)}:-default}} to give a default)")

    p = Path(os.path.expanduser(_VAR.sub(sub, str(path))))
    if not p.is_absolute():
        p = Path(base_dir) / p
    return Path(os.path.normpath(p))
