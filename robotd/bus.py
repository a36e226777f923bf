"""Latest-value topics: the only coupling between services.

A ``Topic`` holds one value — the newest. Publishing never blocks and never
queues: a subscriber that is busy when two values arrive sees only the second
(a slow consumer skips, it never falls behind or grows memory). Publishing from
a driver thread goes through ``publish_threadsafe``.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from dataclasses import dataclass, field, fields
from typing import Any, Generic, TypeVar

from robotd import messages as m

T = TypeVar("T")


class Topic(Generic[T]):
    def __init__(self, name: str) -> None:
        self.name = name
        self._value: T | None = None
        self._seq = 0
        self._waiters: set[asyncio.Future[None]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def latest(self) -> T | None:
        return self._value

    @property
    def seq(self) -> int:
        """How many values have been published (a subscriber's cursor)."""
        return self._seq

    @property
    def waiting(self) -> int:
        """How many subscribers are idle, waiting for the next value.

        A replay running as fast as possible publishes the next value only once
        this is back to what it was before the last publish: every consumer has
        finished with the previous one (back-pressure without a queue).
        """
        return len(self._waiters)

    def bind_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        """Remember the event loop so threads can publish (done by the daemon)."""
        self._loop = loop

    def publish(self, value: T) -> None:
        """Set the latest value and wake subscribers. Call from the event loop."""
        self._value = value
        self._seq += 1
        waiters, self._waiters = self._waiters, set()
        for w in waiters:
            if not w.done():
                w.set_result(None)

    def publish_threadsafe(self, value: T) -> None:
        loop = self._loop
        if loop is None:
            raise RuntimeError(f"topic {self.name!r} is not bound to an event loop")
        loop.call_soon_threadsafe(self.publish, value)

    async def wait_newer(self, seq: int, timeout: float | None = None) -> tuple[int, T]:
        """Wait until a value newer than cursor ``seq`` exists; return (new cursor, value).

        Raises ``TimeoutError`` if ``timeout`` (wall seconds) passes first.
        """
        while self._seq <= seq:
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._waiters.add(fut)
            try:
                if timeout is None:
                    await fut
                else:
                    await asyncio.wait_for(fut, timeout)
            finally:
                self._waiters.discard(fut)
        assert self._value is not None
        return self._seq, self._value

    async def subscribe(self, skip_current: bool = False) -> AsyncIterator[T]:
        """Yield each new value; values published while the consumer was busy are skipped.

        With ``skip_current`` false (default) the current value, if any, comes first.
        """
        seq = self._seq if skip_current or self._value is None else self._seq - 1
        while True:
            seq, value = await self.wait_newer(seq)
            yield value


@dataclass
class Bus:
    """Every topic in the daemon, typed. Who publishes each is noted beside it."""

    scan: Topic[m.Scan] = field(default_factory=lambda: Topic("scan"))  # lidar driver
    odom: Topic[m.Odometry] = field(default_factory=lambda: Topic("odom"))  # wheel base driver
    frame: Topic[m.Frame] = field(default_factory=lambda: Topic("frame"))  # camera driver
    health: Topic[dict[str, m.DeviceHealth]] = field(default_factory=lambda: Topic("health"))  # daemon
    pose: Topic[m.PoseEstimate] = field(default_factory=lambda: Topic("pose"))  # mapping
    map: Topic[m.OccupancyGrid] = field(default_factory=lambda: Topic("map"))  # mapping
    cmd_vel: Topic[m.VelocityCommand] = field(default_factory=lambda: Topic("cmd_vel"))  # api, navigation
    motion: Topic[m.MotionState] = field(default_factory=lambda: Topic("motion"))  # motion service
    detections: Topic[m.Detections] = field(default_factory=lambda: Topic("detections"))  # perception
    annotated: Topic[m.Frame] = field(default_factory=lambda: Topic("annotated"))  # perception (else camera)
    objects: Topic[Any] = field(default_factory=lambda: Topic("objects"))  # semantic
    nav: Topic[Any] = field(default_factory=lambda: Topic("nav"))  # navigation state
    nav_goal: Topic[Any] = field(default_factory=lambda: Topic("nav_goal"))  # api → navigation
    status: Topic[dict[str, Any]] = field(default_factory=lambda: Topic("status"))  # daemon metrics

    def topics(self) -> list[Topic[Any]]:
        return [getattr(self, f.name) for f in fields(self)]

    def bind_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        for t in self.topics():
            t.bind_loop(loop)
