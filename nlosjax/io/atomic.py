"""Atomic file writes for the edges (re-exported from :mod:`nlosjax._atomic`).

A crash or Ctrl-C part-way leaves either the old file or none, never a half-written one; new
files get the permissions ``open()`` would give them (``0o666 & ~umask``).
"""

from .._atomic import (
    atomic_dir,
    atomic_path,
    commit,
    current_umask,
    discard,
    file_mode,
    is_temp_name,
    save_npz_atomic,
    temp_file,
    write_bytes_atomic,
    write_hdf5_atomic,
    write_text_atomic,
)

__all__ = ["atomic_dir", "atomic_path", "commit", "current_umask", "discard", "file_mode",
           "is_temp_name", "save_npz_atomic", "temp_file", "write_bytes_atomic",
           "write_hdf5_atomic", "write_text_atomic"]
