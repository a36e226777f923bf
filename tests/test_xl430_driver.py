"""The XL430 wheel driver against a fake two-servo Protocol 2.0 bus on a pty."""

from __future__ import annotations

import asyncio
import math

import pytest

from drivers.dynamixel import RPM_UNIT
from drivers.fake import fake_xl430_bus
from drivers.serial_link import LinkDown
from drivers.xl430 import ADDR_BUS_WATCHDOG, ADDR_OPERATING_MODE, ADDR_TORQUE_ENABLE, XL430Base, wheel_goals
from robotd.clock import Clock
from support import burger_cfg, take, wait_for

pytestmark = pytest.mark.timeout(60)


def make_cfg(port: str, **base):
    return burger_cfg(port, kind="xl430", **base)


@pytest.fixture
def servos(tmp_path):
    bus, left, right = fake_xl430_bus(str(tmp_path / "ttyUSB1"))
    bus.start()
    yield bus, left, right
    bus.stop()


def test_wheel_goals_mirror_the_right_servo_and_keep_curvature() -> None:
    gl, gr = wheel_goals(0.1, 0.0, 0.033, 0.160, 265)
    assert gl == round(0.1 / 0.033 / RPM_UNIT) and gr == -gl
    # A spin in place turns both servos the same way (the right one is mirrored).
    sl, sr = wheel_goals(0.0, 1.0, 0.033, 0.160, 265)
    assert sl < 0 and sr < 0 and sl == sr
    # Beyond the servo limit both wheels scale together: the ratio (curvature) is kept.
    fl, fr = wheel_goals(0.3, 2.0, 0.033, 0.160, 100)
    wl, wr = (0.3 - 2.0 * 0.08) / 0.033, (0.3 + 2.0 * 0.08) / 0.033
    assert max(abs(fl), abs(fr)) == 100
    assert fl / -fr == pytest.approx(wl / wr, rel=0.02)


async def test_configures_velocity_mode_watchdog_and_torque(servos) -> None:
    bus, left, right = servos
    base = XL430Base(make_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        for s in (left, right):
            assert s.table[ADDR_OPERATING_MODE] == 1
            assert s.table[ADDR_TORQUE_ENABLE] == 1
            assert s.table[ADDR_BUS_WATCHDOG] == 25  # 0.5 s in 20 ms units
        assert base.battery_voltage() is None
    finally:
        await base.close()


async def test_forward_drives_left_plus_right_minus_and_odometry_goes_forward(servos) -> None:
    bus, left, right = servos
    base = XL430Base(make_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        o0 = (await take(base.odometry(), 1))[-1]
        for _ in range(8):
            await base.set_velocity(0.15, 0.0)
            await asyncio.sleep(0.1)
        assert left.i32(104) > 0 and right.i32(104) == -left.i32(104)
        await base.stop()
        await wait_for(lambda: left.i32(104) == 0 and right.i32(104) == 0, 1.0, "stop applied")
        o1 = (await take(base.odometry(), 3))[-1]
        assert 0.08 < o1.pose.x - o0.pose.x < 0.2
        assert abs(o1.pose.theta) < 0.05
    finally:
        await base.close()


async def test_turn_left_is_positive_theta(servos) -> None:
    bus, left, right = servos
    base = XL430Base(make_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        for _ in range(5):
            await base.set_velocity(0.0, 1.0)
            await asyncio.sleep(0.1)
        o = (await take(base.odometry(), 2))[-1]
        assert o.twist.angular > 0.5
        await base.stop()
        o = (await take(base.odometry(), 2))[-1]
        assert 0.25 < o.pose.theta < 0.8
    finally:
        await base.close()


async def test_tripped_bus_watchdog_is_rearmed(servos) -> None:
    bus, left, right = servos
    base = XL430Base(make_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        with bus.lock:
            left.table[ADDR_BUS_WATCHDOG] = 0xFF  # as if the daemon had stalled longer than 0.5 s
        await wait_for(lambda: left.table[ADDR_BUS_WATCHDOG] == 25, 2.5, "re-armed watchdog")
        assert base.watchdog_rearms == 1
        await base.set_velocity(0.1, 0.0)
        # SYNC WRITE has no status packet: give the fake a moment to apply it.
        await wait_for(lambda: left.i32(104) > 0, 1.0, "goal accepted")
    finally:
        await base.close()


async def test_servos_stop_on_their_own_when_the_daemon_goes_silent(servos) -> None:
    bus, left, right = servos
    base = XL430Base(make_cfg(bus.port.path), Clock())
    await base.start()
    await wait_for(lambda: base.health().ok)
    await base.set_velocity(0.1, 0.0)
    await wait_for(lambda: left.i32(104) != 0, 1.0, "goal accepted")
    # Simulate a frozen daemon: no more packets at all, not even the stop on close.
    base._task.cancel()
    await asyncio.sleep(0.05)
    assert left.i32(104) != 0
    await wait_for(lambda: left.i32(104) == 0 and right.i32(104) == 0, 1.5, "bus watchdog stop")
    assert left.watchdog_trips == 1
    base._connected = False
    await base.close()


async def test_unplug_then_replug(servos) -> None:
    bus, left, right = servos
    base = XL430Base(make_cfg(bus.port.path), Clock())
    await base.start()
    try:
        await wait_for(lambda: base.health().ok)
        bus.unplug()
        await wait_for(lambda: base.health().state == "down", what="down")
        with pytest.raises(LinkDown):
            await base.set_velocity(0.1, 0.0)
        await base.stop()
        bus.replug()
        await wait_for(lambda: base.health().ok, 8.0, "reconnect")
        await base.set_velocity(0.1, 0.0)
        await wait_for(lambda: left.i32(104) > 0, 1.0, "goal accepted")
        assert math.isfinite(base.odom.pose.x)
    finally:
        await base.close()
