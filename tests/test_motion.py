"""The motion service's watchdogs, against a recording fake wheel base."""

import numpy as np
import pytest

from robotd.bus import Bus
from robotd.clock import Clock
from robotd.config import load_config
from robotd.messages import DeviceHealth, Scan, Twist, VelocityCommand
from robotd.motion import MotionService


class FakeBase:
    name = "base"

    def __init__(self):
        self.sent: list[tuple[float, float]] = []
        self.fail = False
        self.state = "ok"

    async def set_velocity(self, linear, angular):
        if self.fail:
            raise OSError("port /dev/ttyACM0 vanished")
        self.sent.append((linear, angular))

    async def stop(self):
        self.sent.append((0.0, 0.0))

    def health(self):
        return DeviceHealth("base", self.state, "unplugged" if self.state != "ok" else "")


class ManualClock(Clock):
    def __init__(self):
        super().__init__()
        self.t = 100.0

    def now(self):
        return self.t


@pytest.fixture
def rig():
    bus, clock, base = Bus(), ManualClock(), FakeBase()
    svc = MotionService(bus, load_config(env={}), clock, base)
    return bus, clock, base, svc


def fresh_scan(clock):
    return Scan(stamp=clock.t - 0.2, ranges=np.ones(360, np.float32))


async def test_obeys_then_deadman_stops(rig):
    bus, clock, base, svc = rig
    bus.scan.publish(fresh_scan(clock))
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.5), "teleop", 0.5))
    await svc.step()
    assert base.sent[-1] == (0.1, 0.5)
    assert bus.motion.latest.stopped_reason is None
    clock.t += 0.49
    bus.scan.publish(fresh_scan(clock))
    await svc.step()
    assert base.sent[-1] == (0.1, 0.5)
    clock.t += 0.02  # 0.51 s after the command
    bus.scan.publish(fresh_scan(clock))
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)
    assert "dead-man" in bus.motion.latest.stopped_reason


async def test_commands_are_clamped_to_the_robot_limits(rig):
    bus, clock, base, svc = rig
    bus.scan.publish(fresh_scan(clock))
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(5.0, -9.0), "teleop"))
    await svc.step()
    assert base.sent[-1] == (0.22, -2.84)


async def test_stale_lidar_stops_the_wheels(rig):
    bus, clock, base, svc = rig
    bus.scan.publish(fresh_scan(clock))
    clock.t += 0.6  # no scan since
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "navigation"))
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)
    assert "lidar data is stale" in bus.motion.latest.stopped_reason


async def test_no_lidar_at_all_means_no_motion(rig):
    bus, clock, base, svc = rig
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "teleop"))
    await svc.step()
    assert all(s == (0.0, 0.0) for s in base.sent)
    assert "no scan" in bus.motion.latest.stopped_reason


async def test_link_error_stops_and_says_why(rig):
    bus, clock, base, svc = rig
    bus.scan.publish(fresh_scan(clock))
    base.fail = True
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "teleop"))
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)
    assert "motor link error" in bus.motion.latest.stopped_reason
    assert "ttyACM0" in bus.motion.latest.stopped_reason


async def test_unhealthy_base_is_not_driven(rig):
    bus, clock, base, svc = rig
    bus.scan.publish(fresh_scan(clock))
    base.state = "down"
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "teleop"))
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)
    assert "wheel base down" in bus.motion.latest.stopped_reason


async def test_stop_command(rig):
    bus, clock, base, svc = rig
    bus.scan.publish(fresh_scan(clock))
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "teleop"))
    await svc.step()
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(), "stop"))
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)
    assert bus.motion.latest.stopped_reason == "stop requested"


async def test_lidar_reported_down_stops_before_its_data_goes_stale(rig):
    bus, clock, base, svc = rig

    class DownLidar:
        def health(self):
            return DeviceHealth("lidar", "down", "/dev/ttyUSB0 disappeared")

    svc.lidar = DownLidar()
    bus.scan.publish(fresh_scan(clock))
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "teleop"))
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)
    assert "lidar down: /dev/ttyUSB0" in bus.motion.latest.stopped_reason


async def test_staleness_uses_the_newest_beam_of_a_clockwise_sensor(rig):
    """A CW sensor reordered to CCW has beam 0 newest (negative time_increment): stamp is the end."""
    bus, clock, base, svc = rig
    scan = Scan(stamp=clock.t - 0.45, ranges=np.ones(360, np.float32), time_increment=-0.2 / 360)
    bus.scan.publish(scan)
    bus.cmd_vel.publish(VelocityCommand(clock.t, Twist(0.1, 0.0), "teleop"))
    await svc.step()
    assert base.sent[-1] == (0.1, 0.0)  # 0.45 s since the newest beam: still fresh
    clock.t += 0.1
    await svc.step()
    assert base.sent[-1] == (0.0, 0.0)  # 0.55 s: stale, although stamp+scan_time would say 0.35 s
