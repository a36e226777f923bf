"""The daemon's clock: wall-monotonic on a robot, scaled simulated time in the simulator.

Every service takes time from here (never from ``time.monotonic`` directly), so
``--sim-speed K`` makes the whole daemon — physics, lidar rate, controller
period, dead-man timeouts — run K times faster than real time, consistently.
"""

from __future__ import annotations

import asyncio
import time


class Clock:
    """Seconds since the daemon started, advancing ``speed`` times faster than wall time."""

    def __init__(self, speed: float = 1.0) -> None:
        if speed <= 0:
            raise ValueError("clock speed must be > 0")
        self.speed = float(speed)
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._wall0) * self.speed

    async def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` of clock time (``seconds / speed`` of wall time)."""
        await asyncio.sleep(max(0.0, seconds) / self.speed)

    def sleep_blocking(self, seconds: float) -> None:
        """The same, for driver threads."""
        time.sleep(max(0.0, seconds) / self.speed)

    async def sleep_until(self, t: float) -> None:
        await self.sleep(t - self.now())


class Rate:
    """A fixed-rate loop that does not drift: ``await rate.sleep()`` once per iteration.

    If an iteration overruns, the next deadline is re-based instead of letting
    iterations pile up (a late controller should not fire a burst of commands).
    """

    def __init__(self, clock: Clock, hz: float) -> None:
        self.clock = clock
        self.period = 1.0 / hz
        self._next = clock.now() + self.period

    async def sleep(self) -> None:
        now = self.clock.now()
        if self._next < now:
            self._next = now + self.period
        await self.clock.sleep_until(self._next)
        self._next += self.period
