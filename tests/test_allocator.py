"""robotd/allocator.py: freed heap memory goes back to the system, and the daemon runs the trimmer."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from robotd import allocator

glibc_only = pytest.mark.skipif(allocator._glibc() is None, reason="malloc_trim/mallopt are glibc's; this libc has neither")


@glibc_only
def test_trim_returns_memory_freed_in_the_middle_of_the_heap():
    # In a fresh interpreter: fill the heap with 64 KiB blocks (malloc'd, below the mmap
    # threshold), free all but every 32nd so no free block is at the heap's top, then trim.
    code = textwrap.dedent("""
        import psutil
        from robotd import allocator
        rss = lambda: psutil.Process().memory_info().rss / 2**20
        blocks = [bytes(64 * 1024) for _ in range(4000)]   # ~250 MB
        keep = blocks[::32]
        del blocks
        before = rss()
        allocator.trim()
        print(before, rss(), len(keep))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    before, after, _ = map(float, out.split())
    assert before - after > 100, f"RSS {before:.0f} MB before malloc_trim, {after:.0f} MB after"


@glibc_only
def test_arena_cap_is_accepted():
    assert allocator.limit_arenas(2)
    assert not allocator.limit_arenas(0)


def test_the_daemon_runs_the_trimmer_as_a_service(sim_daemon):
    services = sim_daemon.client().get("/api/state").json()["services"]
    assert services["allocator"]["running"] and services["allocator"]["restarts"] == 0
