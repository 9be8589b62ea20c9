"""Giving freed memory back between the heavy steps of a stage.

glibc's malloc keeps what Python and numpy free in its heaps: arrays below its mmap threshold live
there, and the threshold rises (up to 32 MB) each time a larger array is freed, so the tens of MB
arrays of a step over millions of points or faces stay in the process's resident memory after the
step. The next step then starts on top of them: measured on the dense Earth Studio approach of
`make bench` (61 frames at 1920x1080), build-city's resident memory stood at 5.2 GB when texturing
began, with a few hundred MB of it live. `release()` between steps hands the free pages back
(malloc_trim); it changes no result, and is a no-op where the C library has no malloc_trim.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc (macOS, musl): nothing to trim
        return None


def release() -> None:
    """Collect unreachable Python objects, then return the C heap's free pages to the system."""
    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
