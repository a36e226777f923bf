"""OpenCR with the TurtleBot3 ROS 2 firmware, over Dynamixel Protocol 2.0 (ID 200, 1 Mbps).

What ROBOTIS' ``turtlebot3_node`` does, and so what the firmware expects: read
172 bytes from address 10 every 50 ms, write an incrementing heartbeat byte at
19 every 100 ms (the firmware zeroes the velocity when it has not changed for
500 ms), enable the wheels' torque at 149, and command a body twist by writing
the 24 bytes 150..173 in one go: six int32 ×100 — linear x/y/z, angular x/y/z.
Angular z is the sixth word, at address 170 (``cmd_velocity_angular_z`` in the
firmware's control table; 162 is angular x).
"""

from __future__ import annotations

import logging
import math
import struct

from drivers.dynamixel import RPM_UNIT, DxlBus, DxlError, DxlWheelBase, u32_to_i32
from robotd.clock import Clock
from robotd.config import Config

log = logging.getLogger("robotd.drivers.opencr")

ADDR_MODEL_INFORMATION = 2
ADDR_MILLIS = 10
ADDR_DEVICE_STATUS = 18
ADDR_HEARTBEAT = 19
ADDR_BATTERY_VOLTAGE = 42  # int32, V × 100
ADDR_SOUND = 50
ADDR_IMU_ORIENTATION = 96  # float32 w, x, y, z at 96/100/104/108
ADDR_PRESENT_VELOCITY = 128  # int32 left, right (0.229 rpm)
ADDR_PRESENT_POSITION = 136  # int32 left, right (ticks, 4096 per revolution)
ADDR_TORQUE_ENABLE = 149
ADDR_CMD_VELOCITY = 150  # 6 × int32 ×100: linear x, y, z, angular x, y, z (angular z at 170)
CMD_VELOCITY_LEN = 24
READ_START = 10
READ_LEN = 172


def encode_cmd_velocity(linear: float, angular: float) -> bytes:
    """The 24 bytes ROBOTIS writes at 150: linear x and angular z as int32 ×100, the rest 0."""
    return struct.pack("<6i", int(round(linear * 100)), 0, 0, 0, 0, int(round(angular * 100)))


def quaternion_yaw(w: float, x: float, y: float, z: float) -> float | None:
    n = w * w + x * x + y * y + z * z
    if not all(map(math.isfinite, (w, x, y, z))) or n < 1e-6:
        return None  # the IMU is not initialised (all zeros) or sent garbage
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class OpenCRState:
    """The fields of one 172-byte read from address 10, in SI."""

    __slots__ = ("millis", "heartbeat", "battery_v", "yaw", "vel_left", "vel_right", "pos_left", "pos_right", "torque")

    def __init__(self, block: bytes) -> None:
        def at(addr: int) -> int:
            return addr - READ_START

        self.millis = struct.unpack_from("<I", block, at(ADDR_MILLIS))[0]
        self.heartbeat = block[at(ADDR_HEARTBEAT)]
        self.battery_v = u32_to_i32(struct.unpack_from("<I", block, at(ADDR_BATTERY_VOLTAGE))[0]) / 100.0
        self.yaw = quaternion_yaw(*struct.unpack_from("<4f", block, at(ADDR_IMU_ORIENTATION)))
        vl, vr = struct.unpack_from("<2i", block, at(ADDR_PRESENT_VELOCITY))
        self.vel_left, self.vel_right = vl * RPM_UNIT, vr * RPM_UNIT
        self.pos_left, self.pos_right = struct.unpack_from("<2i", block, at(ADDR_PRESENT_POSITION))
        self.torque = block[at(ADDR_TORQUE_ENABLE)]


class OpenCRBase(DxlWheelBase):
    """``drivers.base.WheelBase`` for a TurtleBot3 OpenCR."""

    label = "OpenCR"

    def __init__(self, cfg: Config, clock: Clock) -> None:
        super().__init__(cfg, clock, log)
        self.dxl_id = cfg.base.opencr_id
        self.keepalive_period = 1.0 / cfg.base.heartbeat_hz
        self._heartbeat = 0
        self.state: OpenCRState | None = None

    def _connect_blocking(self) -> str:
        self._opened = False
        self.bus = DxlBus(self.port_name, self.cfg.base.baud)
        self.bus.open()
        self._opened = True
        model = self.bus.ping(self.dxl_id)
        self.bus.write(self.dxl_id, ADDR_CMD_VELOCITY, encode_cmd_velocity(0.0, 0.0))
        self.bus.write1(self.dxl_id, ADDR_TORQUE_ENABLE, 1)
        block = self.bus.read(self.dxl_id, READ_START, READ_LEN)
        self.state = OpenCRState(block)
        self._battery = self.state.battery_v
        return f"OpenCR id {self.dxl_id} (model {model:#06x}), battery {self.state.battery_v:.2f} V"

    def _keepalive_blocking(self) -> None:
        assert self.bus is not None
        self._heartbeat = (self._heartbeat + 1) & 0xFF
        self.bus.write1(self.dxl_id, ADDR_HEARTBEAT, self._heartbeat)

    def _poll_blocking(self):
        if self.bus is None:
            raise DxlError("not open")
        st = OpenCRState(self.bus.read(self.dxl_id, READ_START, READ_LEN))
        self.state = st
        if 0.0 < st.battery_v < 30.0:
            self._battery = st.battery_v
        return st.pos_left, st.pos_right, st.vel_left, st.vel_right, st.yaw

    def _write_wheels_blocking(self, linear: float, angular: float) -> None:
        if self.bus is None:
            raise DxlError("not open")
        self.bus.write(self.dxl_id, ADDR_CMD_VELOCITY, encode_cmd_velocity(linear, angular))
