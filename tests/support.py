"""Helpers shared by the device, fault and replay tests (imported as ``support``;
pytest puts this folder on sys.path, as it does for ``conftest``)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

from robotd.config import load_config


async def wait_for(pred: Callable[[], Any], timeout: float = 3.0, what: str = "condition") -> Any:
    """Poll ``pred`` on the event loop until it returns something truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        await asyncio.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


async def take(stream: AsyncIterator[Any], n: int, timeout: float = 5.0) -> list[Any]:
    """The next ``n`` items of a driver's stream (scans, frames, odometry), or a timeout."""
    out: list[Any] = []

    async def go() -> None:
        async for item in stream:
            out.append(item)
            if len(out) >= n:
                return

    await asyncio.wait_for(go(), timeout)
    return out


def burger_cfg(port: str, **base: Any):
    """The burger profile with its wheel base on ``port`` (a fake device's pty)."""
    return load_config(profile="burger", env={}, overrides={"base": {"port": port, **base}})


class Teleop:
    """A user holding a drive key: ``/api/cmd_vel`` every 0.1 s until the block ends."""

    def __init__(self, d: Any, linear: float = 0.15, angular: float = 0.0) -> None:
        self.d, self.linear, self.angular = d, linear, angular
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with self.d.client() as c:
            while not self._stop.is_set():
                c.post("/api/cmd_vel", json={"linear": self.linear, "angular": self.angular})
                self._stop.wait(0.1)

    def __enter__(self) -> Teleop:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(5)
