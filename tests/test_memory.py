"""memory.release: what a step freed leaves the process's resident memory."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from farsight_data import memory


def resident_mb() -> float:
    """This process's resident memory now (Linux)."""
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) / 1024.0 for line in status if line.startswith("VmRSS:"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's heap and /proc/self/status")
def test_release_returns_the_freed_heap_to_the_system():
    if memory._malloc_trim() is None:
        pytest.skip("this C library has no malloc_trim")
    # freeing a 24 MB array lifts glibc's mmap threshold to 24 MB, so the 8 MB arrays after it
    # come from the heap; the last one, kept, pins the heap's top, so freeing the others alone
    # returns nothing (they are the tens of MB arrays of a step over millions of faces)
    big = np.ones(24 * 2**20 // 8)
    del big
    arrays = [np.ones(8 * 2**20 // 8) for _ in range(40)]
    keep = arrays.pop()
    held = resident_mb()
    del arrays
    freed = resident_mb()
    memory.release()
    released = resident_mb()
    assert held - freed < 100, (held, freed)  # still resident: the situation release() is for
    assert freed - released > 250, (held, freed, released)  # about 312 MB handed back
    assert keep[0] == 1.0
