"""Atomic file writes for the edges (re-exported from :mod:`nlosjax._atomic`).

A crash or Ctrl-C part-way leaves either the old file or none, never a half-written one.
"""

from .._atomic import atomic_path, save_npz_atomic, write_hdf5_atomic, write_text_atomic

__all__ = ["atomic_path", "save_npz_atomic", "write_hdf5_atomic", "write_text_atomic"]
