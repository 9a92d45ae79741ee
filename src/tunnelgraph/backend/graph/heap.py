"""Handing freed C-heap memory back to the system between the solve's stages.

GTSAM's optimisers and marginals free their Bayes trees when they return, but glibc keeps the
freed pages in its heap, and numpy's large arrays are mapped afresh rather than carved from
them, so whatever a later stage allocates comes on top. Measured on the 300 m tiled survey:
after Levenberg-Marquardt RSS 2.11 GB, 0.95 GB after `release()`.
"""

from __future__ import annotations

import ctypes
import functools
from typing import Any


@functools.cache
def _malloc_trim() -> Any:
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc: nothing to trim
        return None


def release() -> bool:
    """Return the heap's free pages to the system (glibc's `malloc_trim(0)`); False where
    there is no glibc (a no-op)."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
