"""Atomic file writes (stdlib only, usable by the core): a temporary file, then a rename.

A crash or Ctrl-C part-way leaves either the old file or none, never a half-written one. Every
file nlosjax writes (volumes, captures, PNGs, JSON, reports, kernel caches, PTU/PHU files, EXR
folders) goes through :func:`temp_file` / :func:`commit` here, so they all share two rules:

* **Permissions as** ``open()`` **would give a new file**: ``0o666 & ~umask`` (``0o644`` under
  the usual umask 022, ``0o600`` under 077), folders ``0o777 & ~umask``. ``tempfile.mkstemp``
  alone creates ``0o600`` whatever the umask, which made results unreadable to a group that was
  meant to share them. The mode of an existing target is *not* kept: the new file is a new file.
* **Temporary names** ``.<name>.<random>...tmp...`` (hidden, in the target's folder, containing
  ``.tmp``), so a batch that restarts after a kill can recognise and remove them.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
from pathlib import Path

__all__ = ["current_umask", "file_mode", "temp_file", "commit", "discard", "atomic_path",
           "atomic_dir", "is_temp_name", "write_bytes_atomic", "write_hdf5_atomic",
           "write_text_atomic", "save_npz_atomic"]

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask (e.g. ``0o022``), read without changing it where the OS allows.

    On Linux (>= 4.7) the value is read from ``/proc/self/status`` (``Umask:``), which is
    thread-safe. Elsewhere the only portable way is ``os.umask(0)`` followed by restoring the
    old value; between the two calls *another thread* creating a file would get umask 0, so
    that fallback holds a module lock (it orders nlosjax's own writers; foreign threads that
    create files in that microsecond window are not protected — an accepted, documented race).
    """
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0)
        os.umask(old)
    return old


def file_mode(*, directory: bool = False) -> int:
    """The permission bits ``open()`` / ``mkdir()`` give a new file / folder now:
    ``0o666 & ~umask`` (``0o777 & ~umask`` for a folder)."""
    return (0o777 if directory else 0o666) & ~current_umask()


def _prefix_suffix(path: Path, suffix: str | None) -> tuple[str, str]:
    suffix = ".tmp" if suffix is None else suffix
    prefix = f".{path.name}." + ("" if ".tmp" in suffix else "tmp.")
    return prefix, suffix


def temp_file(path, suffix: str | None = None) -> Path:
    """Create an empty temporary file beside ``path`` (parents created) and return its path.

    Parameters
    ----------
    path : path-like
        The final target.
    suffix : str, optional
        End of the temporary name (default ``".tmp"``); writers that pick the format from the
        extension (nibabel, matplotlib) pass the real one, e.g. ``".nii.gz"``.

    Returns
    -------
    Path
        A new file with mode ``0o666 & ~umask``; hand it to :func:`commit` or :func:`discard`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix, suffix = _prefix_suffix(path, suffix)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    os.close(fd)
    return Path(tmp)


def commit(tmp, path) -> Path:
    """Rename the finished temporary ``tmp`` onto ``path`` (atomic on one file system)."""
    os.replace(tmp, path)
    return Path(path)


def discard(tmp) -> None:
    """Remove a temporary file or folder; a missing one is fine."""
    tmp = Path(tmp)
    if tmp.is_dir() and not tmp.is_symlink():
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    The temporary file exists (empty, mode ``0o666 & ~umask``) when the body starts; write it
    in place (``open(tmp, "wb")``, ``h5py.File(tmp, "w")``, ``fig.savefig(tmp)``). Any exception,
    ``KeyboardInterrupt`` included, removes it and leaves the target as it was.
    """
    tmp = temp_file(path, suffix)
    try:
        yield tmp
        commit(tmp, path)
    except BaseException:
        discard(tmp)
        raise


@contextlib.contextmanager
def atomic_dir(path):
    """Yield a temporary folder beside ``path``; move it onto ``path`` on success.

    The folder has mode ``0o777 & ~umask`` (``tempfile.mkdtemp`` alone gives ``0o700``). An
    existing *empty* folder at ``path`` is replaced; a non-empty one makes the final rename fail
    (``OSError``) and the temporary folder is removed. On any exception the temporary folder
    and everything in it are removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp.", dir=path.parent))
    try:
        os.chmod(tmp, file_mode(directory=True))
        yield tmp
        if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
            path.rmdir()
        os.replace(tmp, path)
    except BaseException:
        discard(tmp)
        raise


def write_bytes_atomic(path, data) -> Path:
    """Write ``data`` (bytes-like, or an iterable of bytes-like blocks) to ``path`` atomically."""
    blocks = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        for block in blocks:
            fh.write(block)
    return Path(path)


def write_hdf5_atomic(path, datasets: dict, attrs: dict | None = None) -> Path:
    """Write ``datasets`` (name -> array) and root ``attrs`` to an HDF5 file atomically."""
    import h5py

    with atomic_path(path, suffix=".h5.tmp") as tmp:
        with h5py.File(tmp, "w") as f:
            for name, value in datasets.items():
                f.create_dataset(name, data=value)
            for key, value in (attrs or {}).items():
                f.attrs[key] = value
    return Path(path)


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return Path(path)


def save_npz_atomic(path, **arrays) -> Path:
    """``numpy.savez`` to ``path`` atomically."""
    import numpy as np

    with atomic_path(path, suffix=".npz.tmp") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return Path(path)


def is_temp_name(name: str) -> bool:
    """Whether a file name is one of this module's temporary names (hidden, contains ``.tmp``)."""
    return name.startswith(".") and ".tmp" in name
