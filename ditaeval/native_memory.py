"""Handing memory that Python and torch have freed back to the operating system.

glibc's allocator keeps freed blocks of its heaps for reuse instead of returning them.
A training update allocates and frees many large tensors whose sizes change from one
minibatch to the next (the number of unique detection patterns varies), so the heaps
fragment and the resident size of a long training grows while little of it is in use
(measured in docs/SCALING.md, "Memory"). Calling ``malloc_trim(0)`` once per update keeps
the resident size near what is live; it does not touch any value, so results are unchanged.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import cache


@cache
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (macOS, musl)."""
    name = ctypes.util.find_library("c")
    try:
        function = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None
    if function is not None:
        function.argtypes, function.restype = [ctypes.c_size_t], ctypes.c_int
    return function


def release_freed_memory() -> bool:
    """Return the allocator's free heap memory to the OS; True where that is possible."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
