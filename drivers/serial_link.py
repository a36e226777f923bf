"""What every serial device driver needs: health bookkeeping, a thread→asyncio hand-off, back-off.

Real devices disappear (a USB cable shaken loose) and come back. The drivers
report that through ``DeviceHealth``, log once per state change (device, port,
what was wrong), and retry with a growing delay, so the daemon keeps running
and ``/api/state`` can tell the user what to fix.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import threading
from typing import Any, Generic, TypeVar

from robotd.clock import Clock
from robotd.messages import DeviceHealth, HealthState

T = TypeVar("T")


class LinkDown(ConnectionError):
    """The device is not reachable right now (unplugged, not yet opened, failed I/O)."""


def describe_open_error(port: str, exc: BaseException, config_key: str) -> str:
    """A message a user can act on for a port that would not open."""
    err = getattr(exc, "errno", None)
    text = str(exc)
    if err == errno.ENOENT or "No such file" in text or not os.path.exists(port):
        return (
            f"{port} does not exist: is the device plugged in? Check the cable, the port in the config "
            f"({config_key}), and that the user running robotd is in the 'dialout' group"
        )
    if err == errno.EACCES or "Permission denied" in text:
        return (
            f"permission denied opening {port}: add the user running robotd to the 'dialout' group "
            f"(sudo usermod -aG dialout $USER, then log in again)"
        )
    if err == errno.EBUSY or "busy" in text.lower():
        return f"{port} is busy: another program (a ROS node? a serial console?) has it open"
    return f"cannot open {port}: {text}"


class HealthTracker:
    """The current ``DeviceHealth`` of one device; logs each state change exactly once."""

    def __init__(self, name: str, port: str, clock: Clock, logger: logging.Logger) -> None:
        self.name = name
        self.port = port
        self.clock = clock
        self.log = logger
        self._lock = threading.Lock()
        self._state: HealthState = "starting"
        self._detail = f"opening {port}"
        self._stamp = clock.now()
        self.counters: dict[str, int] = {}

    def set(self, state: HealthState, detail: str = "") -> None:
        with self._lock:
            changed = state != self._state or (state in ("down", "degraded") and detail != self._detail and not self._similar(detail))
            self._state, self._detail, self._stamp = state, detail, self.clock.now()
        if changed:
            if state == "ok":
                self.log.info("%s on %s is ok %s", self.name, self.port, detail)
            else:
                self.log.warning("%s on %s is %s: %s", self.name, self.port, state, detail)

    def _similar(self, detail: str) -> bool:
        # A repeated reconnect failure differs only in the attempt count: do not log each one.
        return detail.split(" (retry")[0] == self._detail.split(" (retry")[0]

    def count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counters[key] = self.counters.get(key, 0) + n

    def update_counters(self, values: dict[str, int]) -> None:
        with self._lock:
            self.counters.update(values)

    @property
    def state(self) -> HealthState:
        return self._state

    def snapshot(self) -> DeviceHealth:
        with self._lock:
            return DeviceHealth(self.name, self._state, self._detail, self._stamp, dict(self.counters))


class Backoff:
    """Reconnect delays: 0.2 s, doubling, at most ``cap`` seconds."""

    def __init__(self, first: float = 0.2, cap: float = 5.0) -> None:
        self.first = first
        self.cap = cap
        self.attempt = 0

    def next_delay(self) -> float:
        d = min(self.cap, self.first * (2 ** self.attempt))
        self.attempt += 1
        return d

    def reset(self) -> None:
        self.attempt = 0


class Latest(Generic[T]):
    """A latest-value slot that a driver thread fills and async iterators drain.

    A slow consumer skips to the newest value instead of building a queue; a
    publisher never blocks. ``publish_threadsafe`` may be called from any thread.
    """

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._value: T | None = None
        self._seq = 0
        self._closed = False
        self._waiters: list[asyncio.Future[None]] = []

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._closed = False

    def publish(self, value: T) -> None:
        """From the event loop's own thread."""
        self._value = value
        self._seq += 1
        self._wake()

    def publish_threadsafe(self, value: T) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self.publish, value)
        except RuntimeError:  # the loop closed between the check and the call
            pass

    def close(self) -> None:
        self._closed = True
        self._wake()

    def close_threadsafe(self) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            self._closed = True
            return
        try:
            loop.call_soon_threadsafe(self.close)
        except RuntimeError:
            self._closed = True

    def _wake(self) -> None:
        waiters, self._waiters = self._waiters, []
        for f in waiters:
            if not f.done():
                f.set_result(None)

    @property
    def latest(self) -> T | None:
        return self._value

    async def stream(self) -> Any:
        seen = self._seq  # only values published after the consumer arrived
        loop = asyncio.get_running_loop()
        while not self._closed:
            if self._seq > seen and self._value is not None:
                seen = self._seq
                yield self._value
                continue
            fut: asyncio.Future[None] = loop.create_future()
            self._waiters.append(fut)
            await fut
