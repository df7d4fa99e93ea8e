"""Returning freed heap memory to the OS (ditaeval.native_memory)."""

from __future__ import annotations

import ctypes.util
import sys

import numpy as np

from ditaeval.native_memory import release_freed_memory


def _resident_kib() -> int:
    with open("/proc/self/status") as status:
        return int(next(line for line in status if line.startswith("VmRSS:")).split()[1])


def test_release_freed_memory_hands_a_fragmented_heap_back_on_glibc():
    has_trim = sys.platform.startswith("linux") and ctypes.util.find_library("c") is not None
    if not has_trim:
        assert release_freed_memory() is False
        return
    # 4000 blocks of 64 kB (under glibc's mmap threshold, so they live in the heap), every
    # other one kept: the freed half, 128 MB, stays as holes the allocator keeps by itself.
    blocks = [np.ones(8_000, dtype=np.float64) for _ in range(4_000)]
    kept = blocks[1::2]
    del blocks
    before = _resident_kib()
    assert release_freed_memory() is True
    after = _resident_kib()
    assert before - after > 64_000  # at least half of the holes went back
    assert all(block[0] == 1.0 and block[-1] == 1.0 for block in kept)  # live data untouched
