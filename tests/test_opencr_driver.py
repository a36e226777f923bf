"""The OpenCR driver against a fake OpenCR that speaks real Protocol 2.0 on a pty."""

from __future__ import annotations

import asyncio
import math
import struct
import time

import pytest

from drivers import dynamixel as dxl
from drivers.fake import fake_opencr
from drivers.opencr import ADDR_CMD_VELOCITY, ADDR_HEARTBEAT, ADDR_TORQUE_ENABLE, OpenCRBase
from drivers.serial_link import LinkDown
from robotd.clock import Clock
from support import burger_cfg, take, wait_for

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def opencr(tmp_path):
    bus, dev = fake_opencr(str(tmp_path / "ttyACM0"))
    bus.start()
    yield bus, dev
    bus.stop()


async def test_connects_enables_torque_and_reports_battery(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok, what="health ok")
        assert dev.table[ADDR_TORQUE_ENABLE] == 1
        assert base.battery_voltage() == pytest.approx(11.6)
        assert "OpenCR" in base.health().detail
        # ROBOTIS' read: 172 bytes from address 10.
        reads = [p for pid, inst, p in bus.log if pid == 200 and inst == dxl.INST_READ]
        assert struct.unpack("<HH", reads[-1]) == (10, 172)
    finally:
        await base.close()


async def test_set_velocity_writes_24_bytes_at_150_and_odometry_integrates(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        o0 = (await take(base.odometry(), 1))[-1]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            await base.set_velocity(0.2, 0.0)
            await asyncio.sleep(0.1)
        writes = bus.writes_to(200, ADDR_CMD_VELOCITY)
        assert writes[-1] == struct.pack("<6i", 20, 0, 0, 0, 0, 0)
        await base.set_velocity(0.1, 1.5)
        assert bus.writes_to(200, ADDR_CMD_VELOCITY)[-1] == struct.pack("<6i", 10, 0, 0, 0, 0, 150)
        await base.stop()
        assert dev.command() == (0.0, 0.0)
        o1 = (await take(base.odometry(), 3))[-1]
        # ≈ 0.2 m/s for ≈ 1 s (plus the short arc); the fake integrates what the firmware would.
        assert 0.15 < o1.pose.x - o0.pose.x < 0.3
        assert o1.stamp > o0.stamp
    finally:
        await base.close()


async def test_velocity_is_clamped_to_the_robot_limits(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        await base.set_velocity(5.0, -99.0)
        assert dev.command() == (0.22, -2.84)
        await base.set_velocity(float("nan"), 0.5)
        assert dev.command() == (0.0, 0.5)
    finally:
        await base.close()


async def test_heartbeat_increments_every_100_ms(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        n0 = len(dev.heartbeats)
        await asyncio.sleep(1.0)
        beats = dev.heartbeats[n0:]
        assert 7 <= len(beats) <= 13
        assert all((b - a) % 256 == 1 for a, b in zip(beats, beats[1:]))
        assert all(len(p) == 1 for p in bus.writes_to(200, ADDR_HEARTBEAT))
    finally:
        await base.close()


async def test_unplug_reports_down_refuses_commands_and_firmware_stops(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        await base.set_velocity(0.1, 0.0)
        bus.unplug()
        h = await wait_for(lambda: base.health() if base.health().state == "down" else None, what="down")
        assert bus.port.path in h.detail
        with pytest.raises(LinkDown):
            await base.set_velocity(0.1, 0.0)
        await base.stop()  # never raises, even now
        # No heartbeat reaches the firmware any more: it zeroes the velocity itself within 0.5 s.
        await wait_for(lambda: dev.command() == (0.0, 0.0), 1.5, "firmware heartbeat stop")
        assert dev.heartbeat_timeouts >= 1

        pose_before = base.odom.pose
        bus.replug()
        await wait_for(lambda: base.health().ok, 8.0, "reconnect")
        o = (await take(base.odometry(), 2))[-1]
        assert abs(o.pose.x - pose_before.x) < 0.01  # no jump across the reconnect
        await base.set_velocity(0.05, 0.0)
        assert dev.command() == (0.05, 0.0)
    finally:
        await base.close()


async def test_missing_port_names_the_port_and_dialout(tmp_path) -> None:
    port = str(tmp_path / "ttyACM9")
    base = OpenCRBase(burger_cfg(port), Clock())
    await base.start()
    try:
        h = await wait_for(lambda: base.health() if base.health().state == "down" else None, what="down")
        assert port in h.detail and "dialout" in h.detail
        with pytest.raises(LinkDown):
            await base.set_velocity(0.1, 0.0)
        await base.stop()
    finally:
        await base.close()


async def test_silent_device_is_down_not_a_crash(opencr) -> None:
    bus, dev = opencr
    bus.silent = True  # the port is there, nothing answers (OpenCR unpowered, wrong firmware)
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        h = await wait_for(lambda: base.health() if base.health().state == "down" else None, what="down")
        assert "not answering" in h.detail
        bus.silent = False
        await wait_for(lambda: base.health().ok, 8.0, "recovery")
    finally:
        await base.close()


async def test_encoder_wrap_around_gives_smooth_odometry(tmp_path) -> None:
    bus, dev = fake_opencr(str(tmp_path / "ttyACM0"), start_ticks=(2**31 - 300, 2**31 - 300))
    bus.start()
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        for _ in range(6):
            await base.set_velocity(0.2, 0.0)
            await asyncio.sleep(0.1)
        await base.stop()
        await wait_for(lambda: dev.wheel_ticks[0] < 0, what="ticks wrapped")
        o = (await take(base.odometry(), 2))[-1]
        assert 0.05 < o.pose.x < 0.2 and base.odom.resets == 0
    finally:
        await base.close()
        bus.stop()


async def test_imu_yaw_source(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path, yaw_source="imu"), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        for _ in range(5):
            await base.set_velocity(0.0, 1.0)
            await asyncio.sleep(0.1)
        await base.stop()
        o = (await take(base.odometry(), 2))[-1]
        assert o.yaw_source == "imu"
        assert 0.3 < o.pose.theta < 0.8
        assert o.pose.theta == pytest.approx(dev._yaw, abs=0.05)
    finally:
        await base.close()


async def test_driver_zeroes_a_command_nobody_renews(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path, command_timeout_s=0.3), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        await base.set_velocity(0.1, 0.0)
        assert dev.command() == (0.1, 0.0)
        await wait_for(lambda: dev.command() == (0.0, 0.0), 1.5, "command expiry")
        assert dev.heartbeat_timeouts == 0  # it was the driver, not the firmware watchdog
    finally:
        await base.close()


async def test_close_zeroes_the_wheels(opencr) -> None:
    bus, dev = opencr
    base = OpenCRBase(burger_cfg(bus.port.path), Clock())
    await base.start()
    await wait_for(lambda: base.health().ok)
    await base.set_velocity(0.1, 0.2)
    await base.close()
    assert dev.command() == (0.0, 0.0)
    await base.close()  # idempotent
    assert math.isfinite(base.odom.pose.x)
