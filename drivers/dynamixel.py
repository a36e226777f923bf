"""Dynamixel Protocol 2.0 pieces shared by the OpenCR and XL430 drivers and their fakes.

The drivers talk through ROBOTIS' ``dynamixel_sdk`` (PortHandler, PacketHandler,
GroupSyncRead/Write). What is here is what the SDK does not give a Python
caller cleanly: the CRC-16 and packet framing as free functions (the fake
devices need to *answer* packets, which the SDK cannot), signed views of the
unsigned values ``getData``/``read4ByteTxRx`` return, and a PortHandler that
waits on the file descriptor instead of spinning a CPU core while a status
packet is in flight (the stock one polls ``read()`` with a zero timeout).
"""

from __future__ import annotations

import asyncio
import logging
import math
import select
import struct
import time
from concurrent.futures import ThreadPoolExecutor

import dynamixel_sdk as sdk

from drivers.serial_link import Backoff, HealthTracker, Latest, LinkDown, describe_open_error
from robotd.clock import Clock
from robotd.config import Config
from robotd.messages import DeviceHealth, Odometry, Pose2D, Twist, wrap_angle

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83

# Error field of a status packet (low 7 bits; bit 7 = hardware alert).
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07


def _crc_table() -> list[int]:
    # CRC-16/BUYPASS (poly 0x8005, init 0, no reflection), as the Protocol 2.0 spec says.
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def _stuff(body: bytes) -> bytes:
    # FF FF FD inside instruction+parameters is sent as FF FF FD FD so it cannot fake a header.
    return body.replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")


def _unstuff(body: bytes) -> bytes:
    return body.replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


def build_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet (or, with INST_STATUS and the error byte first in params, a status packet)."""
    body = _stuff(bytes([instruction]) + bytes(params))
    head = HEADER + bytes([dxl_id & 0xFF]) + struct.pack("<H", len(body) + 2)
    pkt = head + body
    return pkt + struct.pack("<H", crc16(pkt))


def build_status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    return build_packet(dxl_id, INST_STATUS, bytes([error & 0xFF]) + bytes(params))


class PacketReader:
    """Splits a byte stream into Protocol 2.0 packets: (id, instruction, params) with CRC checked.

    Never raises on input; bytes that do not frame a packet are skipped and counted.
    """

    MAX_LEN = 1024

    def __init__(self) -> None:
        self.buf = bytearray()
        self.crc_errors = 0
        self.skipped = 0

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        self.buf += data
        out: list[tuple[int, int, bytes]] = []
        buf = self.buf
        while True:
            i = buf.find(b"\xff\xff\xfd")
            if i < 0:
                keep = 2 if buf.endswith(b"\xff\xff") else (1 if buf.endswith(b"\xff") else 0)
                self.skipped += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i:
                self.skipped += i
                del buf[:i]
            if len(buf) < 7:
                break
            if buf[3] != 0x00:  # reserved byte; FF FF FD FD is a stuffed body, not a header
                self.skipped += 1
                del buf[:1]
                continue
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > self.MAX_LEN:
                self.skipped += 1
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                break
            pkt = bytes(buf[:total])
            if crc16(pkt[:-2]) != (pkt[-2] | (pkt[-1] << 8)):
                self.crc_errors += 1
                del buf[:1]
                continue
            del buf[:total]
            body = _unstuff(pkt[7:-2])
            out.append((pkt[4], body[0], body[1:]))
        return out


def u32_to_i32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v & 0x80000000 else v


def i32_to_u32(v: int) -> int:
    return int(v) & 0xFFFFFFFF


def tick_delta(new: int, old: int) -> int:
    """new − old for int32 counters that may have wrapped around."""
    return ((int(new) - int(old) + (1 << 31)) % (1 << 32)) - (1 << 31)


def comm_ok(ph: sdk.PacketHandler, result: int, error: int = 0) -> str | None:
    """None when a transfer succeeded, else a human description of what failed."""
    if result != sdk.COMM_SUCCESS:
        return ph.getTxRxResult(result)
    if error & 0x7F:
        return ph.getRxPacketError(error)
    return None


class QuietPortHandler(sdk.PortHandler):
    """The SDK's PortHandler, but an empty read waits (≤ 1 ms) on the fd instead of busy-looping.

    The SDK reads with ``timeout=0`` in a tight loop until the status packet or
    its own packet timeout; that burns a whole core for the ~1 ms of every
    transfer. Waiting on ``select`` keeps the timing and frees the CPU. Opening
    through pyserial also works on a pseudo-terminal (which accepts any baud).
    """

    def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK naming)
        data = self.ser.read(length)
        if not data:
            try:
                select.select([self.ser.fileno()], [], [], 0.001)
            except (OSError, ValueError):
                pass
        return data


class DxlError(ConnectionError):
    """A Dynamixel transfer failed (timeout, CRC, device error)."""


class DxlBus:
    """One Protocol 2.0 port through the SDK; every method raises ``DxlError`` on failure.

    Not thread-safe: the drivers call it from one executor thread only.
    """

    def __init__(self, port: str, baud: int) -> None:
        self.port_name = port
        self.baud = baud
        self.port = QuietPortHandler(port)
        self.ph = sdk.PacketHandler(2.0)

    def open(self) -> None:
        # pyserial raises (FileNotFoundError / SerialException) for a missing port; let it through.
        self.port.baudrate = self.baud
        if not self.port.openPort():
            raise DxlError(f"{self.port_name}: baud {self.baud} is not one the SDK supports")

    def close(self) -> None:
        try:
            if self.port.ser is not None:
                self.port.ser.close()
        except Exception:
            pass
        self.port.is_open = False

    def _check(self, what: str, result: int, error: int = 0) -> None:
        msg = comm_ok(self.ph, result, error)
        if msg:
            raise DxlError(f"{what}: {msg}")

    def ping(self, dxl_id: int) -> int:
        model, result, error = self.ph.ping(self.port, dxl_id)
        self._check(f"ping id {dxl_id}", result, error)
        return int(model)

    def read(self, dxl_id: int, address: int, length: int) -> bytes:
        data, result, error = self.ph.readTxRx(self.port, dxl_id, address, length)
        self._check(f"read id {dxl_id} addr {address} len {length}", result, error)
        if len(data) != length:
            raise DxlError(f"read id {dxl_id} addr {address}: got {len(data)} of {length} bytes")
        return bytes(data)

    def write(self, dxl_id: int, address: int, data: bytes) -> None:
        result, error = self.ph.writeTxRx(self.port, dxl_id, address, len(data), list(data))
        self._check(f"write id {dxl_id} addr {address} len {len(data)}", result, error)

    def write1(self, dxl_id: int, address: int, value: int) -> None:
        self.write(dxl_id, address, bytes([value & 0xFF]))


# ------------------------------------------------------------------------------ wheel bases

RPM_UNIT = 0.229 * 2.0 * math.pi / 60.0  # rad/s of one Dynamixel velocity unit (0.229 rpm)


class DifferentialOdometry:
    """Integrates wheel encoder ticks into a pose in ``odom`` (midpoint rule, as ROBOTIS does).

    The first reading after a (re)connect only sets the reference, so a
    reconnect or a firmware reset never makes the robot jump. A per-cycle
    change too large to be real (a counter reset) is treated the same way.
    """

    def __init__(self, wheel_radius: float, wheel_separation: float, ticks_per_rev: int) -> None:
        self.r = wheel_radius
        self.b = wheel_separation
        self.rad_per_tick = 2.0 * math.pi / ticks_per_rev
        self.max_step_ticks = 20 * ticks_per_rev  # 20 revolutions in one poll: not a real motion
        self.pose = Pose2D()
        self._ref: tuple[int, int] | None = None
        self._imu_ref: float | None = None
        self._imu_theta0 = 0.0
        self.resets = 0

    def rereference(self) -> None:
        self._ref = None
        self._imu_ref = None

    def update(self, left: int, right: int, imu_yaw: float | None = None) -> Pose2D:
        if self._ref is None:
            self._ref = (left, right)
            if imu_yaw is not None:
                self._imu_ref, self._imu_theta0 = imu_yaw, self.pose.theta
            return self.pose
        dl = tick_delta(left, self._ref[0])
        dr = tick_delta(right, self._ref[1])
        self._ref = (left, right)
        if abs(dl) > self.max_step_ticks or abs(dr) > self.max_step_ticks:
            self.resets += 1
            return self.pose
        sl = dl * self.rad_per_tick * self.r
        sr = dr * self.rad_per_tick * self.r
        ds = (sl + sr) / 2.0
        p = self.pose
        if imu_yaw is not None:
            if self._imu_ref is None:
                self._imu_ref, self._imu_theta0 = imu_yaw, p.theta
            theta = wrap_angle(self._imu_theta0 + wrap_angle(imu_yaw - self._imu_ref))
            dth = wrap_angle(theta - p.theta)
        else:
            dth = (sr - sl) / self.b
            theta = wrap_angle(p.theta + dth)
        mid = p.theta + dth / 2.0
        self.pose = Pose2D(p.x + ds * math.cos(mid), p.y + ds * math.sin(mid), theta)
        return self.pose


def body_to_wheels(linear: float, angular: float, r: float, b: float) -> tuple[float, float]:
    """Wheel angular speeds (rad/s, + = forward) for a body twist."""
    return (linear - angular * b / 2.0) / r, (linear + angular * b / 2.0) / r


class DxlWheelBase:
    """The shared life of a Dynamixel wheel base (``drivers.base.WheelBase``).

    An asyncio task paces the work — poll every ``1/base.poll_hz``, keep-alive,
    command expiry — and every transfer runs on one dedicated I/O thread, so the
    port is never used by two threads and the event loop never blocks. Pacing
    from the event loop is deliberate: if the daemon freezes, the keep-alive
    stops and the hardware's own watchdog stops the wheels.
    """

    name = "base"
    label = "wheel base"
    FAILS_BEFORE_DOWN = 3

    def __init__(self, cfg: Config, clock: Clock, logger: logging.Logger) -> None:
        self.cfg = cfg
        self.clock = clock
        self.log = logger
        self.port_name = cfg.base.port
        self._health = HealthTracker(self.name, self.port_name, clock, logger)
        self._latest: Latest[Odometry] = Latest()
        r = cfg.robot
        self.odom = DifferentialOdometry(r.wheel_radius, r.wheel_separation, r.ticks_per_rev)
        self.bus: DxlBus | None = None
        self._exec: ThreadPoolExecutor | None = None
        self._task: asyncio.Task[None] | None = None
        self._connected = False
        self._fault: str | None = None
        self._battery: float | None = None
        self._last_cmd = (0.0, 0.0)
        self._last_cmd_wall = 0.0
        self._fails = 0
        self._opened = False  # the port itself opened on the last attempt (vs. a silent device)
        self.polls = 0
        self.poll_errors = 0

    # ---- the Protocol

    async def start(self) -> None:
        self._latest.bind(asyncio.get_running_loop())
        self._exec = ThreadPoolExecutor(1, thread_name_prefix=f"dxl-{self.port_name}")
        self._task = asyncio.create_task(self._run(), name=f"{self.name}-io")

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        if self._exec is not None:
            if self._connected:
                try:
                    await self._io(self._write_wheels_blocking, 0.0, 0.0)
                except Exception:
                    pass
            try:
                await self._io(self._close_blocking)
            except Exception:
                pass
            self._exec.shutdown(wait=False)
            self._exec = None
        self._connected = False
        self._latest.close()

    def health(self) -> DeviceHealth:
        return self._health.snapshot()

    async def odometry(self):  # type: ignore[override]
        async for o in self._latest.stream():
            yield o

    def battery_voltage(self) -> float | None:
        return self._battery if self._connected else None

    async def set_velocity(self, linear: float, angular: float) -> None:
        if not self._connected or self._exec is None:
            raise LinkDown(f"{self.label} on {self.port_name} is not connected: {self._health.snapshot().detail}")
        r = self.cfg.robot
        lin = max(-r.max_linear, min(r.max_linear, float(linear))) if math.isfinite(linear) else 0.0
        ang = max(-r.max_angular, min(r.max_angular, float(angular))) if math.isfinite(angular) else 0.0
        try:
            await self._io(self._write_wheels_blocking, lin, ang)
        except Exception as e:
            self._link_fault(f"command write failed: {e}")
            raise LinkDown(f"{self.label} on {self.port_name}: {e}") from e
        self._last_cmd = (lin, ang)
        self._last_cmd_wall = time.monotonic()

    async def stop(self) -> None:
        self._last_cmd = (0.0, 0.0)
        if not self._connected or self._exec is None:
            return  # nothing reaches the wheels now; the firmware's watchdog stops them
        try:
            await self._io(self._write_wheels_blocking, 0.0, 0.0)
        except Exception as e:  # never raises: the caller is already handling a fault
            self._link_fault(f"stop write failed: {e}")

    # ---- what subclasses provide (all run on the I/O thread)

    def _connect_blocking(self) -> str:
        """Open, identify and configure the device; return a one-line description."""
        raise NotImplementedError

    def _poll_blocking(self) -> tuple[int, int, float, float, float | None]:
        """(left ticks, right ticks, left rad/s, right rad/s, imu yaw or None); + = forward."""
        raise NotImplementedError

    def _keepalive_blocking(self) -> None:
        pass

    def _write_wheels_blocking(self, linear: float, angular: float) -> None:
        raise NotImplementedError

    keepalive_period = 0.1

    # ---- the machinery

    def _close_blocking(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None

    async def _io(self, fn, *args):
        if self._exec is None:
            raise LinkDown("driver closed")
        return await asyncio.get_running_loop().run_in_executor(self._exec, fn, *args)

    def _link_fault(self, why: str) -> None:
        if self._fault is None:
            self._fault = why

    async def _run(self) -> None:
        backoff = Backoff()
        while True:
            try:
                desc = await self._io(self._connect_blocking)
            except asyncio.CancelledError:
                raise
            except Exception as e:
                await self._io(self._close_blocking)
                opening = not self._opened
                msg = describe_open_error(self.port_name, e, "base.port") if opening else f"{self.label} not answering on {self.port_name}: {e}"
                self._health.set("down", f"{msg} (retry {backoff.attempt + 1})")
                await asyncio.sleep(backoff.next_delay())
                continue
            backoff.reset()
            self.odom.rereference()
            self._fault = None
            self._fails = 0
            self._connected = True
            self._health.set("ok", desc)
            try:
                await self._serve()
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self._fault = self._fault or str(e)
            self._connected = False
            self._health.set("down", f"lost {self.label} on {self.port_name}: {self._fault}")
            try:
                await self._io(self._close_blocking)
            except Exception:
                pass
            await asyncio.sleep(backoff.next_delay())

    async def _serve(self) -> None:
        period = 1.0 / self.cfg.base.poll_hz
        timeout = self.cfg.base.command_timeout_s
        next_poll = next_keep = time.monotonic()
        while True:
            if self._fault:
                raise LinkDown(self._fault)
            now = time.monotonic()
            if now >= next_keep:
                await self._io(self._keepalive_blocking)
                next_keep = max(next_keep + self.keepalive_period, now)
            if self._last_cmd != (0.0, 0.0) and now - self._last_cmd_wall > timeout:
                # Nobody has commanded us for a while (the motion service re-sends every 0.1 s).
                self.log.warning("%s: no velocity command for %.1f s, stopping the wheels", self.label, now - self._last_cmd_wall)
                self._last_cmd = (0.0, 0.0)
                await self._io(self._write_wheels_blocking, 0.0, 0.0)
            if now >= next_poll:
                await self._poll_once()
                next_poll += period
                if next_poll < time.monotonic() - period:  # overran: re-base rather than fire a burst
                    next_poll = time.monotonic()
            await asyncio.sleep(max(0.0, min(next_poll, next_keep) - time.monotonic()))

    async def _poll_once(self) -> None:
        try:
            left, right, wl, wr, yaw = await self._io(self._poll_blocking)
        except DxlError as e:
            self.poll_errors += 1
            self._fails += 1
            if self._fails >= self.FAILS_BEFORE_DOWN:
                raise
            self._health.set("degraded", f"{self.label} on {self.port_name}: {e}")
            return
        self.polls += 1
        if self._fails:
            self._fails = 0
            self._health.set("ok", "communication recovered")
        stamp = self.clock.now()
        use_imu = self.cfg.base.yaw_source == "imu" and yaw is not None
        pose = self.odom.update(left, right, yaw if use_imu else None)
        r, b = self.cfg.robot.wheel_radius, self.cfg.robot.wheel_separation
        twist = Twist(r * (wl + wr) / 2.0, r * (wr - wl) / b)
        self._latest.publish(Odometry(stamp, pose, twist, "imu" if use_imu else "wheels"))
        self._health.update_counters(
            {"polls": self.polls, "poll_errors": self.poll_errors, "odometry_resets": self.odom.resets}
        )
