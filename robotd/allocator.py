"""Keeps glibc's malloc from holding on to memory the daemon has freed.

The daemon allocates and frees large numpy buffers (scans, grids, frames,
costmaps) from a dozen threads all day. glibc gives each thread that touches
malloc its own arena (up to 8 per core) and returns freed memory to the system
only from the top of each heap, so RSS creeps upward for hours while the live
Python objects stay flat — exactly what a robot that idles for days must not do.
Two standard remedies, both no-ops off glibc (macOS, musl):

* cap the number of arenas (``mallopt(M_ARENA_MAX)``, the ``MALLOC_ARENA_MAX``
  environment variable's knob), so freed blocks are reused across threads;
* call ``malloc_trim(0)`` now and then, which also releases free pages in the
  middle of a heap (glibc ≥ 2.8), not only at its top.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

M_ARENA_MAX = -8  # from glibc's malloc.h

_libc: ctypes.CDLL | None = None


def _glibc() -> ctypes.CDLL | None:
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c")
        try:
            libc = ctypes.CDLL(name) if name else None
        except OSError:
            libc = None
        if libc is None or not hasattr(libc, "malloc_trim") or not hasattr(libc, "mallopt"):
            return None
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _libc = libc
    return _libc


def limit_arenas(n: int) -> bool:
    """At most ``n`` malloc arenas from now on (call before the worker threads start)."""
    libc = _glibc()
    return bool(libc is not None and n > 0 and libc.mallopt(M_ARENA_MAX, n) == 1)


def trim() -> bool:
    """Give freed heap memory back to the system; True if some was released."""
    libc = _glibc()
    return bool(libc is not None and libc.malloc_trim(0))


async def trim_periodically(period_s: float) -> None:
    """The daemon's ``allocator`` service: ``malloc_trim`` every ``period_s`` wall seconds.

    Run in a worker thread: trimming walks the heaps under their locks, a few ms
    that must not be spent on the event loop.
    """
    if _glibc() is None:
        log.info("not glibc: malloc_trim is not available, nothing to do")
        await asyncio.Event().wait()  # stay up so the supervisor does not restart us
    while True:
        await asyncio.sleep(period_s)
        await asyncio.to_thread(trim)
