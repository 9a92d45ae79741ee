"""Freed C-heap memory handed back to the system (`backend/graph/heap.py`)."""

from __future__ import annotations

import ctypes

import pytest

from tunnelgraph.backend.graph import heap


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def test_release_returns_the_pages_of_freed_small_allocations():
    """Small blocks come from the heap (not mapped one by one); freed, glibc keeps their
    pages until `release` trims them: the way GTSAM's Bayes trees stayed resident."""
    if not heap.release():
        pytest.skip("no glibc")
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]
    before = rss_bytes()
    blocks = [libc.malloc(2048) for _ in range(100_000)]  # ~200 MB of 2 kB blocks
    for p in blocks:
        libc.memset(p, 1, 2048)  # touched: resident
    fence = libc.malloc(2048)  # above them: the heap cannot shrink from its top
    grown = rss_bytes()
    for p in blocks:
        libc.free(p)
    kept = rss_bytes()
    heap.release()
    released = rss_bytes()
    libc.free(fence)
    assert grown - before > 150e6
    assert kept - released > 100e6, (before, grown, kept, released)
