"""The simulated wheel base: TurtleBot3 Burger differential drive with noisy encoders.

Truth and odometry are kept apart the way they are on a real robot. The
wheels turn at the (ramped, noisy) commanded speed; the encoders count that
rotation in whole ticks (4096 per revolution); the ground moves by the
rotation times each wheel's *true* radius (a seeded few-per-mille off the
nominal one) less a random slip. Odometry integrates the ticks with the
nominal radius, so it drifts from the truth like a real robot's does.
"""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

from robotd.messages import DeviceHealth, Odometry, Pose2D, Twist, wrap_angle

log = logging.getLogger("robotd.sim")

if TYPE_CHECKING:
    from drivers.sim.simulation import Simulation

ODOM_HZ = 20.0


class SimLinkDown(ConnectionError):
    """The simulated OpenCR link is down (raised by ``set_velocity`` after ``fail(True)``)."""


class SimBase:
    """``drivers.base.WheelBase`` for the simulator."""

    name = "base"

    def __init__(self, sim: Simulation) -> None:
        self.sim = sim
        self._failed = False
        self._closed = False
        self.commands = 0

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        self.sim.command(0.0, 0.0)
        self._closed = True

    def fail(self, failed: bool = True) -> None:
        """Test hook: the link is down: ``set_velocity`` raises, no odometry, wheels stop (like the
        OpenCR's command timeout would stop them)."""
        self._failed = failed
        if failed:
            self.sim.command(0.0, 0.0)

    def health(self) -> DeviceHealth:
        now = self.sim.clock.now()
        counters = {"commands": self.commands, "collisions": self.sim.collisions}
        if self._failed:
            return DeviceHealth(self.name, "down", "simulated link failure", now, counters)
        return DeviceHealth(self.name, "ok", "simulated TurtleBot3 Burger", now, counters)

    async def odometry(self) -> AsyncIterator[Odometry]:
        clock = self.sim.clock
        period = 1.0 / ODOM_HZ
        next_t = clock.now()
        while not self._closed:
            next_t += period
            await clock.sleep_until(next_t)
            now = clock.now()
            if next_t < now - period:
                next_t = now
            if self._failed or self._closed:
                continue
            yield self.sim.odometry_message()

    async def set_velocity(self, linear: float, angular: float) -> None:
        if self._failed:
            raise SimLinkDown("simulated wheel base link is down")
        if not (math.isfinite(linear) and math.isfinite(angular)):
            raise ValueError("velocity must be finite")
        self.commands += 1
        self.sim.command(linear, angular)

    async def stop(self) -> None:
        self.sim.command(0.0, 0.0)

    def battery_voltage(self) -> float | None:
        # a 3S LiPo that sags slowly with use (1 V over an hour of simulated time)
        return round(max(11.1, 12.4 - self.sim.time / 3600.0), 2)


class DiffDrive:
    """Differential-drive state: true pose, wheel speeds, encoder ticks and odometry."""

    def __init__(self, sim: Simulation, start: Pose2D) -> None:
        rc = sim.cfg.robot
        sc = sim.cfg.sim
        self.sim = sim
        self.r = rc.wheel_radius
        self.b = rc.wheel_separation
        self.max_v, self.max_w = rc.max_linear, rc.max_angular
        self.acc_v, self.acc_w = sc.max_linear_accel, sc.max_angular_accel
        self.tpr = rc.ticks_per_rev
        self.noise, self.slip = sc.wheel_noise, sc.slip
        self.rng = sim.rng
        # each wheel's true radius differs a little from the nominal one (wear, tyre pressure)
        self.r_true = (
            self.r * (1.0 + 0.2 * self.noise * self.rng.standard_normal()),
            self.r * (1.0 + 0.2 * self.noise * self.rng.standard_normal()),
        )
        self.x, self.y, self.theta = start.x, start.y, start.theta
        self.cmd_v = self.cmd_w = 0.0
        self.v = self.w = 0.0  # the ramped body twist the motor controller aims for
        self.true_v = self.true_w = 0.0  # what the base actually did in the last step
        self.ticks = [0, 0]
        self._tick_acc = [0.0, 0.0]
        self.odom = Pose2D()
        self.odom_twist = Twist()
        self.in_contact = False

    def command(self, v: float, w: float) -> None:
        self.cmd_v = max(-self.max_v, min(self.max_v, float(v)))
        self.cmd_w = max(-self.max_w, min(self.max_w, float(w)))

    def step(self, dt: float) -> None:
        dv = self.cmd_v - self.v
        dw = self.cmd_w - self.w
        self.v += max(-self.acc_v * dt, min(self.acc_v * dt, dv))
        self.w += max(-self.acc_w * dt, min(self.acc_w * dt, dw))
        # wheel angular speeds (rad/s) the controller drives, then what the wheels really do
        wl = (self.v - self.w * self.b / 2.0) / self.r
        wr = (self.v + self.w * self.b / 2.0) / self.r
        if self.noise > 0 and (wl != 0.0 or wr != 0.0):
            n = self.rng.standard_normal(2) * self.noise
            wl *= 1.0 + n[0]
            wr *= 1.0 + n[1]
        rot_l, rot_r = wl * dt, wr * dt
        sl = sr = 0.0
        if self.slip > 0 and (rot_l != 0.0 or rot_r != 0.0):
            s = self.rng.standard_normal(2)
            sl, sr = min(abs(s[0]) * self.slip, 0.5), min(abs(s[1]) * self.slip, 0.5)
        dl = rot_l * self.r_true[0] * (1.0 - sl)
        dr = rot_r * self.r_true[1] * (1.0 - sr)
        x, y, th = _arc(self.x, self.y, self.theta, (dl + dr) / 2.0, (dr - dl) / self.b)
        rad = self.sim.cfg.robot.radius
        # Who made the contact: a person who walked into where the robot already is (people move
        # before the robot in each step), or the robot's own step into something.
        blocked = self.sim.world.collides(self.x, self.y, rad)
        if blocked is not None and blocked.startswith("person"):
            kind = "struck_while_stopped" if self.cmd_v == 0.0 and self.cmd_w == 0.0 and self.true_v == 0.0 else "struck_while_moving"
            moved = (x, y) == (self.x, self.y) or self.sim.world.collides(x, y, rad) is None
        else:
            blocked, kind = None, "robot"
            if (x, y) != (self.x, self.y):
                blocked = self.sim.world.collides(x, y, rad)
            moved = blocked is None
        if blocked is not None:
            if not self.in_contact:
                self.sim.collisions += 1
                self.sim.last_collision = blocked
                self.sim.collision_kinds[kind] += 1
                # the simulator's ground truth, so a benchmark's or a test's contact can be looked into
                log.info("sim: contact (%s) with %s, robot at (%.3f, %.3f, %.0f°) commanded v=%.2f w=%.2f",
                         kind, blocked, self.x, self.y, math.degrees(self.theta), self.cmd_v, self.cmd_w)
            self.in_contact = True
        elif self.in_contact:
            # still pressed against it (creeping back in after the stop) is the same contact;
            # the contact ends once the robot has backed off by a centimetre
            self.in_contact = self.sim.world.collides(x, y, self.sim.cfg.robot.radius + 0.01) is not None
        if not moved:
            # the bumper case: the robot stops dead and the wheels stall (encoders do not count)
            self.v = self.w = 0.0
            self.true_v = self.true_w = 0.0
            self.odom_twist = Twist()
            return
        self.true_v, self.true_w = ((dl + dr) / 2.0) / dt, ((dr - dl) / self.b) / dt
        self.x, self.y, self.theta = x, y, wrap_angle(th)
        # encoders: whole ticks of the rotation the wheels made
        dticks = [0, 0]
        for i, rot in enumerate((rot_l, rot_r)):
            self._tick_acc[i] += rot / (2.0 * math.pi) * self.tpr
            whole = math.floor(self._tick_acc[i])
            dticks[i] = whole - self.ticks[i]
            self.ticks[i] = whole
        odl = dticks[0] / self.tpr * 2.0 * math.pi * self.r
        odr = dticks[1] / self.tpr * 2.0 * math.pi * self.r
        ods, odth = (odl + odr) / 2.0, (odr - odl) / self.b
        ox, oy, oth = _arc(self.odom.x, self.odom.y, self.odom.theta, ods, odth)
        self.odom = Pose2D(ox, oy, wrap_angle(oth))
        # the twist reported with odometry: encoder speed, low-passed like a firmware filter
        a = min(1.0, dt / 0.05)
        self.odom_twist = Twist(
            self.odom_twist.linear + a * (ods / dt - self.odom_twist.linear),
            self.odom_twist.angular + a * (odth / dt - self.odom_twist.angular),
        )


def _arc(x: float, y: float, th: float, ds: float, dth: float) -> tuple[float, float, float]:
    """Exact pose after moving ``ds`` along an arc that turns by ``dth``."""
    if abs(dth) < 1e-9:
        return x + ds * math.cos(th + dth / 2.0), y + ds * math.sin(th + dth / 2.0), th + dth
    rad = ds / dth
    return x + rad * (math.sin(th + dth) - math.sin(th)), y - rad * (math.cos(th + dth) - math.cos(th)), th + dth
