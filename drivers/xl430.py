"""Two XL430-W250 wheel servos driven directly (U2D2 adapter), Protocol 2.0, velocity mode.

IDs ``base.left_id`` / ``base.right_id`` (1 and 2 on a Burger). The right servo
is mounted mirrored, so its sign is flipped both ways: + always means "this
wheel drives the robot forward" above this module. Bus Watchdog (address 98,
units of 20 ms) is armed so the servos stop on their own if the daemon goes
silent; after it trips the servo refuses goals until it is cleared (write 0,
then arm again), which the driver checks for once a second.
"""

from __future__ import annotations

import logging

import dynamixel_sdk as sdk

from drivers.dynamixel import RPM_UNIT, DxlBus, DxlError, DxlWheelBase, body_to_wheels, comm_ok, i32_to_u32, u32_to_i32
from robotd.clock import Clock
from robotd.config import Config

log = logging.getLogger("robotd.drivers.xl430")

ADDR_OPERATING_MODE = 11
ADDR_VELOCITY_LIMIT = 44
ADDR_TORQUE_ENABLE = 64
ADDR_BUS_WATCHDOG = 98
ADDR_GOAL_VELOCITY = 104
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
MODE_VELOCITY = 1
WATCHDOG_TRIPPED = 0xFF  # reads as -1 once it has fired
DEFAULT_VELOCITY_LIMIT = 265  # XL430-W250 factory value, ≈ 60.7 rpm


def wheel_goals(linear: float, angular: float, r: float, b: float, limit: int) -> tuple[int, int]:
    """Goal Velocity units for the left and the (mirrored) right servo.

    When a wheel would exceed the servo's limit both are scaled together, so the
    robot keeps the commanded curvature instead of turning more than asked.
    """
    wl, wr = body_to_wheels(linear, angular, r, b)
    gl, gr = wl / RPM_UNIT, wr / RPM_UNIT
    worst = max(abs(gl), abs(gr))
    if worst > limit:
        gl, gr = gl * limit / worst, gr * limit / worst
    return int(round(gl)), -int(round(gr))


class XL430Base(DxlWheelBase):
    """``drivers.base.WheelBase`` for two XL430 servos on one Protocol 2.0 bus."""

    label = "XL430 wheels"
    WATCHDOG_CHECK_S = 1.0

    def __init__(self, cfg: Config, clock: Clock) -> None:
        super().__init__(cfg, clock, log)
        self.ids = (cfg.base.left_id, cfg.base.right_id)
        self.watchdog_units = max(1, min(127, int(round(cfg.base.bus_watchdog_s / 0.020))))
        self.keepalive_period = self.WATCHDOG_CHECK_S
        self.velocity_limit = DEFAULT_VELOCITY_LIMIT
        self._reader: sdk.GroupSyncRead | None = None
        self.watchdog_rearms = 0

    def _arm_watchdog(self, dxl_id: int) -> None:
        assert self.bus is not None
        self.bus.write1(dxl_id, ADDR_BUS_WATCHDOG, 0)  # clears a tripped watchdog
        self.bus.write1(dxl_id, ADDR_BUS_WATCHDOG, self.watchdog_units)

    def _connect_blocking(self) -> str:
        self._opened = False
        self.bus = DxlBus(self.port_name, self.cfg.base.baud)
        self.bus.open()
        self._opened = True
        limits = []
        for i in self.ids:
            model = self.bus.ping(i)
            if model != 1060:
                log.warning("servo id %d on %s is model %d, not an XL430-W250 (1060)", i, self.port_name, model)
            self.bus.write1(i, ADDR_TORQUE_ENABLE, 0)  # the operating mode is only writable with torque off
            self.bus.write1(i, ADDR_OPERATING_MODE, MODE_VELOCITY)
            limits.append(u32_to_i32(int.from_bytes(self.bus.read(i, ADDR_VELOCITY_LIMIT, 4), "little")))
            self._arm_watchdog(i)
            self.bus.write(i, ADDR_GOAL_VELOCITY, bytes(4))
            self.bus.write1(i, ADDR_TORQUE_ENABLE, 1)
        self.velocity_limit = max(1, min(l for l in limits if l > 0)) if any(l > 0 for l in limits) else DEFAULT_VELOCITY_LIMIT
        self._reader = sdk.GroupSyncRead(self.bus.port, self.bus.ph, ADDR_PRESENT_VELOCITY, 8)
        for i in self.ids:
            self._reader.addParam(i)
        return f"XL430 ids {self.ids[0]} (left), {self.ids[1]} (right), watchdog {self.watchdog_units * 20} ms"

    def _keepalive_blocking(self) -> None:
        # Polling already feeds the Bus Watchdog; here we repair one that tripped (a stall > its period).
        assert self.bus is not None
        for i in self.ids:
            if self.bus.read(i, ADDR_BUS_WATCHDOG, 1)[0] == WATCHDOG_TRIPPED:
                self.watchdog_rearms += 1
                log.warning("servo id %d on %s: Bus Watchdog had tripped (the bus was silent > %d ms); re-arming",
                            i, self.port_name, self.watchdog_units * 20)
                self._arm_watchdog(i)

    def _poll_blocking(self):
        if self.bus is None or self._reader is None:
            raise DxlError("not open")
        result = self._reader.txRxPacket()
        msg = comm_ok(self.bus.ph, result)
        if msg:
            raise DxlError(f"sync read of ids {self.ids}: {msg}")
        vals = []
        for i in self.ids:
            if not self._reader.isAvailable(i, ADDR_PRESENT_VELOCITY, 8):
                raise DxlError(f"sync read: no data from id {i}")
            vel = u32_to_i32(self._reader.getData(i, ADDR_PRESENT_VELOCITY, 4))
            pos = u32_to_i32(self._reader.getData(i, ADDR_PRESENT_POSITION, 4))
            vals.append((vel, pos))
        (vl, pl), (vr, pr) = vals
        # Mirrored right servo: flip its sign so + is forward for both wheels.
        return pl, -pr, vl * RPM_UNIT, -vr * RPM_UNIT, None

    def _write_wheels_blocking(self, linear: float, angular: float) -> None:
        if self.bus is None:
            raise DxlError("not open")
        r = self.cfg.robot
        gl, gr = wheel_goals(linear, angular, r.wheel_radius, r.wheel_separation, self.velocity_limit)
        writer = sdk.GroupSyncWrite(self.bus.port, self.bus.ph, ADDR_GOAL_VELOCITY, 4)
        for i, g in zip(self.ids, (gl, gr)):
            writer.addParam(i, list(i32_to_u32(g).to_bytes(4, "little")))
        result = writer.txPacket()
        msg = comm_ok(self.bus.ph, result)
        if msg:
            raise DxlError(f"sync write of goal velocity: {msg}")


