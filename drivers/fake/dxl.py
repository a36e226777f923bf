"""Fake Dynamixel Protocol 2.0 devices on a pty: an OpenCR (TurtleBot3 firmware) and XL430 servos.

``FakeDxlBus`` answers real instruction packets (PING, READ, WRITE, SYNC READ,
SYNC WRITE) with CRC-16 status packets, so the drivers run unmodified through
``dynamixel_sdk``. Each device integrates its wheels from the commanded
velocity in a simulation tick, and enforces the same watchdogs as the real
firmware (OpenCR: heartbeat unchanged for 500 ms → velocity zeroed; XL430: Bus
Watchdog → stop and refuse goals until cleared).
"""

from __future__ import annotations

import math
import select
import struct
import threading
import time
from collections import deque

from drivers import dynamixel as dxl
from drivers.fake.pty import FakePort

RPM_UNIT = 0.229 * 2.0 * math.pi / 60.0  # rad/s per velocity unit
TICKS_PER_RAD = 4096 / (2.0 * math.pi)


class FakeDxlDevice:
    def __init__(self, dxl_id: int, model: int, size: int) -> None:
        self.id = dxl_id
        self.model = model
        self.table = bytearray(size)
        self.last_instruction = time.monotonic()

    # -- helpers for subclasses and tests
    def i32(self, addr: int) -> int:
        return struct.unpack_from("<i", self.table, addr)[0]

    def set_i32(self, addr: int, v: int) -> None:
        struct.pack_into("<i", self.table, addr, dxl.u32_to_i32(int(v)))

    def write(self, addr: int, data: bytes) -> int:
        """Apply a host write; returns a Protocol 2.0 error code (0 = ok)."""
        if addr + len(data) > len(self.table):
            return dxl.ERR_ACCESS
        self.table[addr : addr + len(data)] = data
        return 0

    def read(self, addr: int, n: int) -> tuple[int, bytes]:
        if addr + n > len(self.table):
            return dxl.ERR_ACCESS, b""
        return 0, bytes(self.table[addr : addr + n])

    def tick(self, dt: float, now: float) -> None:
        pass


class FakeOpenCR(FakeDxlDevice):
    """The TurtleBot3 ROS 2 firmware's control table (ID 200), Burger geometry."""

    MODEL = 0x5000  # any value: drivers only check that the ping answers

    def __init__(self, dxl_id: int = 200, wheel_radius: float = 0.033, wheel_separation: float = 0.160,
                 start_ticks: tuple[int, int] = (0, 0)) -> None:
        super().__init__(dxl_id, self.MODEL, 256)
        self.r = wheel_radius
        self.b = wheel_separation
        self._pos = [float(start_ticks[0]), float(start_ticks[1])]
        self._yaw = 0.0
        self._t0 = time.monotonic()
        self._hb_value = self.table[19]
        self._hb_changed = time.monotonic()
        self.heartbeat_timeouts = 0
        self.heartbeats: list[int] = []
        self.cmd_writes: list[bytes] = []  # every write that touched 150..173, as sent
        self.set_i32(42, 1160)  # 11.60 V
        struct.pack_into("<ffff", self.table, 96, 1.0, 0.0, 0.0, 0.0)
        self.table[6] = 1  # firmware version byte
        # Encoders report from power-on, before the first simulation tick.
        self.set_i32(136, start_ticks[0])
        self.set_i32(140, start_ticks[1])

    def write(self, addr: int, data: bytes) -> int:
        err = super().write(addr, data)
        if err:
            return err
        if addr <= 19 < addr + len(data):
            self.heartbeats.append(self.table[19])
        if addr < 174 and addr + len(data) > 150:
            self.cmd_writes.append((addr, bytes(data)))
        return 0

    def command(self) -> tuple[float, float]:
        """(linear m/s, angular rad/s) as the firmware reads them: int32 ×100 at 150 and 170."""
        return self.i32(150) / 100.0, self.i32(170) / 100.0

    def tick(self, dt: float, now: float) -> None:
        t = self.table
        struct.pack_into("<I", t, 10, int((now - self._t0) * 1000) & 0xFFFFFFFF)
        if t[19] != self._hb_value:
            self._hb_value, self._hb_changed = t[19], now
        elif now - self._hb_changed > 0.5 and (self.i32(150) or self.i32(170)):
            # The real firmware's safety: a host that stopped sending heartbeats cannot leave it driving.
            t[150:174] = bytes(24)
            self.heartbeat_timeouts += 1
        v, w = self.command()
        if not t[149]:
            v = w = 0.0
        wl = (v - w * self.b / 2.0) / self.r
        wr = (v + w * self.b / 2.0) / self.r
        self._pos[0] += wl * dt * TICKS_PER_RAD
        self._pos[1] += wr * dt * TICKS_PER_RAD
        self.set_i32(136, int(round(self._pos[0])))
        self.set_i32(140, int(round(self._pos[1])))
        self.set_i32(128, int(round(wl / RPM_UNIT)))
        self.set_i32(132, int(round(wr / RPM_UNIT)))
        self._yaw += self.r * (wr - wl) / self.b * dt
        struct.pack_into("<ffff", t, 96, math.cos(self._yaw / 2), 0.0, 0.0, math.sin(self._yaw / 2))

    @property
    def wheel_ticks(self) -> tuple[int, int]:
        return self.i32(136), self.i32(140)


class FakeXL430(FakeDxlDevice):
    """An XL430-W250 in the parts of its control table the wheel driver uses."""

    MODEL = 1060

    def __init__(self, dxl_id: int, start_ticks: int = 0) -> None:
        super().__init__(dxl_id, self.MODEL, 147)
        self.table[11] = 3  # factory default: position mode
        self.set_i32(44, 265)  # velocity limit
        self._pos = float(start_ticks)
        self.set_i32(132, start_ticks)
        self.watchdog_trips = 0
        self.goal_writes: list[int] = []

    def write(self, addr: int, data: bytes) -> int:
        torque = self.table[64]
        if addr <= 11 < addr + len(data) and torque:
            return dxl.ERR_ACCESS  # EEPROM area is locked while the torque is on
        if addr <= 104 < addr + len(data):
            if self.table[98] == 0xFF:
                return dxl.ERR_DATA_RANGE  # Bus Watchdog error: goals refused until it is cleared
            new = bytearray(self.table)
            new[addr : addr + len(data)] = data
            goal = struct.unpack_from("<i", new, 104)[0]
            if abs(goal) > self.i32(44):
                return dxl.ERR_DATA_LIMIT
            self.goal_writes.append(goal)
        if addr <= 98 < addr + len(data) and self.table[98] == 0xFF and data[98 - addr] not in (0,):
            return dxl.ERR_DATA_RANGE  # must write 0 first to clear the error
        return super().write(addr, data)

    def tick(self, dt: float, now: float) -> None:
        t = self.table
        wd = t[98]
        if 0 < wd < 0xFF and now - self.last_instruction > wd * 0.020:
            t[98] = 0xFF
            self.set_i32(104, 0)
            self.watchdog_trips += 1
        goal = self.i32(104) if t[64] and t[11] == 1 and t[98] != 0xFF else 0
        self._pos += goal * RPM_UNIT * dt * TICKS_PER_RAD
        self.set_i32(128, goal)
        self.set_i32(132, int(round(self._pos)))


class FakeDxlBus:
    """A pty that answers Protocol 2.0 for a set of fake devices, plus their simulation tick."""

    def __init__(self, path: str, devices: list[FakeDxlDevice], tick_hz: float = 200.0) -> None:
        self.port = FakePort(path)
        self.devices = {d.id: d for d in devices}
        self.tick_hz = tick_hz
        self.lock = threading.Lock()  # tests read tables while the thread writes them
        self.reader = dxl.PacketReader()
        self.log: deque[tuple[int, int, bytes]] = deque(maxlen=2000)  # (id, instruction, params)
        self.silent = False  # answer nothing (a device that powered off but whose USB is still there)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> FakeDxlBus:
        self.port.plug()
        self._thread = threading.Thread(target=self._run, name="fake-dxl", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(2.0)
        self.port.unplug()

    def unplug(self) -> None:
        self.port.unplug()
        self.reader = dxl.PacketReader()

    def replug(self) -> None:
        self.port.plug()

    def _run(self) -> None:
        last = time.monotonic()
        period = 1.0 / self.tick_hz
        while not self._stop.is_set():
            m = self.port.master
            if m is None:
                time.sleep(period)
            else:
                try:
                    ready, _, _ = select.select([m], [], [], period)
                except (OSError, ValueError):
                    ready = []
                if ready:
                    data = self.port.read(4096)
                    if data:
                        for pid, inst, params in self.reader.feed(data):
                            with self.lock:
                                replies = self._handle(pid, inst, params)
                            if replies and not self.silent:
                                self.port.write(b"".join(replies))
            now = time.monotonic()
            if now - last >= period:
                with self.lock:
                    for d in self.devices.values():
                        d.tick(now - last, now)
                last = now

    def _handle(self, pid: int, inst: int, p: bytes) -> list[bytes]:
        self.log.append((pid, inst, p))
        now = time.monotonic()
        if pid == dxl.BROADCAST_ID:
            for d in self.devices.values():
                d.last_instruction = now
        elif pid in self.devices:
            self.devices[pid].last_instruction = now
        if inst == dxl.INST_SYNC_WRITE and pid == dxl.BROADCAST_ID and len(p) >= 4:
            addr, n = struct.unpack_from("<HH", p)
            body = p[4:]
            for k in range(0, len(body) - n, n + 1):
                d = self.devices.get(body[k])
                if d is not None:
                    d.write(addr, body[k + 1 : k + 1 + n])
            return []
        if inst == dxl.INST_SYNC_READ and pid == dxl.BROADCAST_ID and len(p) >= 4:
            addr, n = struct.unpack_from("<HH", p)
            out = []
            for i in p[4:]:
                d = self.devices.get(i)
                if d is not None:
                    err, data = d.read(addr, n)
                    out.append(dxl.build_status(i, err, data))
            return out
        d = self.devices.get(pid)
        if d is None:
            return []
        if inst == dxl.INST_PING:
            return [dxl.build_status(pid, 0, struct.pack("<HB", d.model, 1))]
        if inst == dxl.INST_READ and len(p) == 4:
            addr, n = struct.unpack("<HH", p)
            err, data = d.read(addr, n)
            return [dxl.build_status(pid, err, data)]
        if inst == dxl.INST_WRITE and len(p) >= 3:
            addr = struct.unpack_from("<H", p)[0]
            return [dxl.build_status(pid, d.write(addr, p[2:]))]
        return [dxl.build_status(pid, dxl.ERR_INSTRUCTION)]

    def writes_to(self, dxl_id: int, addr: int) -> list[bytes]:
        """Parameters of every WRITE instruction to ``dxl_id`` at ``addr`` (data only)."""
        out = []
        for pid, inst, p in list(self.log):
            if pid == dxl_id and inst == dxl.INST_WRITE and struct.unpack_from("<H", p)[0] == addr:
                out.append(p[2:])
        return out


def fake_opencr(path: str, **kw) -> tuple[FakeDxlBus, FakeOpenCR]:
    dev = FakeOpenCR(**kw)
    return FakeDxlBus(path, [dev]), dev


def fake_xl430_bus(path: str, left_id: int = 1, right_id: int = 2, start_ticks: tuple[int, int] = (0, 0)) -> tuple[FakeDxlBus, FakeXL430, FakeXL430]:
    left, right = FakeXL430(left_id, start_ticks[0]), FakeXL430(right_id, start_ticks[1])
    return FakeDxlBus(path, [left, right]), left, right
