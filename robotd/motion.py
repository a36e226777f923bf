"""The motion service: the only code that commands the wheels.

Every velocity request (teleop from the API, the navigation controller) arrives
on ``bus.cmd_vel`` as a ``VelocityCommand`` with its own expiry. Each cycle this
service decides what the wheels should do and says why when that is "stop":

- the newest command has expired (dead-man: a client that vanishes cannot leave
  the robot driving),
- the lidar is silent for longer than ``safety.lidar_timeout_s``, or says it is down
  (never drive blind),
- the wheel base reports itself unhealthy, or a command to it fails (link error).

Any fault → ``base.stop()`` at once. The reason is published on ``bus.motion``
and shown by ``/api/state`` and the dashboard.
"""

from __future__ import annotations

import logging
import math
import re

from drivers.base import Lidar, WheelBase
from robotd.bus import Bus
from robotd.clock import Clock, Rate
from robotd.config import Config
from robotd.messages import MotionState, Twist

log = logging.getLogger("robotd.motion")

_ZERO = Twist()
# Re-send an unchanged command this often, so a lost write is repaired quickly.
_RESEND_S = 0.1


def _reason_kind(reason: str | None) -> str | None:
    return None if reason is None else re.sub(r"[0-9.]+", "#", reason)


def _clamp(v: float, limit: float) -> float:
    return max(-limit, min(limit, v))


class MotionService:
    name = "motion"

    def __init__(self, bus: Bus, cfg: Config, clock: Clock, base: WheelBase, lidar: Lidar | None = None) -> None:
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        self.base = base
        self.lidar = lidar
        self._sent: Twist | None = None
        self._sent_at = -math.inf
        self._reason: str | None = None

    def _decide(self, now: float) -> tuple[Twist, str | None, str | None]:
        """(twist to send, source, reason for stopping or None)."""
        cmd = self.bus.cmd_vel.latest
        if cmd is None:
            return _ZERO, None, None
        age = now - cmd.stamp
        if age > cmd.timeout:
            moving = cmd.twist.linear != 0.0 or cmd.twist.angular != 0.0
            reason = f"dead-man: no command from {cmd.source} for {cmd.timeout:.1f} s" if moving else None
            if cmd.source == "stop":
                reason = "stop requested"
            return _ZERO, cmd.source, reason
        if cmd.twist == _ZERO:
            return _ZERO, cmd.source, ("stop requested" if cmd.source == "stop" else None)
        scan = self.bus.scan.latest
        limit = self.cfg.safety.lidar_timeout_s
        if scan is None:
            return _ZERO, cmd.source, "lidar: no scan received yet"
        stale = now - scan.end_stamp
        if stale > limit:
            return _ZERO, cmd.source, f"lidar data is stale ({stale:.2f} s old)"
        if self.lidar is not None:
            lh = self.lidar.health()
            if lh.state == "down":  # unplugged: do not wait for the last scan to go stale
                return _ZERO, cmd.source, f"lidar down: {lh.detail}"
        h = self.base.health()
        if h.state not in ("ok", "degraded"):
            return _ZERO, cmd.source, f"wheel base {h.state}: {h.detail}"
        r = self.cfg.robot
        return Twist(_clamp(cmd.twist.linear, r.max_linear), _clamp(cmd.twist.angular, r.max_angular)), cmd.source, None

    async def step(self) -> None:
        now = self.clock.now()
        twist, source, reason = self._decide(now)
        try:
            if twist == _ZERO:
                if self._sent != _ZERO or now - self._sent_at > _RESEND_S:
                    await self.base.stop()
                    self._sent, self._sent_at = _ZERO, now
            elif twist != self._sent or now - self._sent_at > _RESEND_S:
                await self.base.set_velocity(twist.linear, twist.angular)
                self._sent, self._sent_at = twist, now
        except Exception as e:  # any fault in the motion path stops the wheels
            reason = f"motor link error: {e}"
            twist = _ZERO
            self._sent = None
            try:
                await self.base.stop()
            except Exception:
                log.exception("stop() failed after a motor link error")
        # Log when the kind of reason changes, not every cycle its numbers do ("stale (0.61 s old)",
        # "(0.66 s old)" …): a lidar unplugged for an hour must not write 72 000 journal lines.
        if _reason_kind(reason) != _reason_kind(self._reason):
            if reason:
                log.warning("wheels stopped reason=%r", reason)
            elif self._reason:
                log.info("motion resumed after %r", self._reason)
        self._reason = reason
        self.bus.motion.publish(MotionState(now, twist, source, reason))

    async def run(self) -> None:
        rate = Rate(self.clock, self.cfg.safety.motion_hz)
        try:
            while True:
                await self.step()
                await rate.sleep()
        finally:
            # Leaving the loop for any reason (crash, shutdown) must not leave the wheels turning.
            try:
                await self.base.stop()
            except Exception:
                log.exception("could not stop the wheels while leaving the motion loop")
