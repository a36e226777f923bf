"""The event loop outranks the worker threads: at --sim-speed 10 the workers alone want more than
the cores, and the loop, which needs a small share promptly, waited behind them (issue 7's soak)."""

from __future__ import annotations

import asyncio
import os
import sys
import threading

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")


def _my_nice() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def test_to_thread_work_runs_at_a_lower_priority_than_the_loop(sim_daemon):
    d = sim_daemon

    async def both() -> tuple[int, int, str]:
        loop_nice = _my_nice()
        worker_nice, name = await asyncio.to_thread(lambda: (_my_nice(), threading.current_thread().name))
        return loop_nice, worker_nice, name

    loop_nice, worker_nice, name = asyncio.run_coroutine_threadsafe(both(), d.loop).result(10)
    assert name.startswith("robotd-worker")
    assert worker_nice == min(19, loop_nice + 10)
