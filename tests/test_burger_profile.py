"""The whole daemon with ``--profile burger`` on fake devices: real drivers, real protocol bytes.

A fake LDS-01 and a fake OpenCR (Protocol 2.0) stand on pseudo-terminals where
``/dev/ttyUSB0`` and ``/dev/ttyACM0`` would be. Through the HTTP API, as a user
would: scans and odometry show in ``/api/state``, ``POST /api/cmd_vel`` ends up
as the right bytes at address 150, and pulling a cable mid-drive stops the
wheels until the device is back.
"""

from __future__ import annotations

import struct
import time

import pytest

from drivers.fake import FakeLds01, fake_opencr

from conftest import RunningDaemon

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]


@pytest.fixture
def robot(tmp_path):
    lidar = FakeLds01(str(tmp_path / "ttyUSB0")).start()
    bus, opencr = fake_opencr(str(tmp_path / "ttyACM0"))
    bus.start()
    overrides = {
        "data_dir": str(tmp_path / "data"),
        "log_level": "warning",
        "api": {"host": "127.0.0.1", "port": 0},
        "lidar": {"port": lidar.port.path, "model": "auto"},
        "base": {"port": bus.port.path},
        "camera": {"enabled": False},
        "mapping": {"enabled": False},
        "perception": {"enabled": False},
        "navigation": {"enabled": False},
    }
    d = RunningDaemon(overrides, profile="burger").start()
    try:
        yield d, lidar, bus, opencr
    finally:
        d.stop()
        bus.stop()
        lidar.stop()


def state(d) -> dict:
    with d.client() as c:
        return c.get("/api/state").json()


def drive(d, linear: float, angular: float, seconds: float) -> None:
    with d.client() as c:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            assert c.post("/api/cmd_vel", json={"linear": linear, "angular": angular}).status_code == 200
            time.sleep(0.1)


def cmd_writes(bus) -> list[tuple[int, ...]]:
    return [struct.unpack("<6i", p) for p in bus.writes_to(200, 150) if len(p) == 24]


def test_burger_profile_end_to_end(robot) -> None:
    d, lidar, bus, opencr = robot

    def ready():
        s = state(d)
        dev = s["devices"]
        ok = dev.get("lidar", {}).get("state") == "ok" and dev.get("base", {}).get("state") == "ok"
        return s if ok and s["odom"] is not None and dev["lidar"]["counters"].get("scans", 0) > 0 else None

    s0 = d.wait_for(ready, 15, what="lidar and base ok with scans and odometry")
    assert s0["profile"] == "burger" and s0["sim"] is False
    assert s0["battery_voltage"] == pytest.approx(11.6)
    assert d.ctx.bus.scan.latest is not None and len(d.ctx.bus.scan.latest.ranges) == 360

    # Drive: the API command reaches the OpenCR as int32 ×100 in the 24 bytes at 150.
    drive(d, 0.1, 0.3, 1.0)
    assert (10, 0, 0, 0, 0, 30) in cmd_writes(bus)
    assert opencr.heartbeats[-1] != opencr.heartbeats[0]
    beats = opencr.heartbeats[-5:]
    assert all((b - a) % 256 == 1 for a, b in zip(beats, beats[1:]))
    s1 = d.wait_for(lambda: (lambda s: s if s["odom"]["x"] > s0["odom"]["x"] + 0.05 else None)(state(d)), 5, what="odometry")
    assert s1["odom"]["theta"] > 0.1  # it turned left, as commanded

    # Let the dead-man expire: the daemon itself commands zero.
    d.wait_for(lambda: opencr.command() == (0.0, 0.0), 3, what="dead-man stop")

    # Pull the OpenCR's cable mid-drive.
    with d.client() as c:
        c.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0.0})
    d.wait_for(lambda: opencr.command() == (0.1, 0.0), 2, what="driving again")
    bus.unplug()
    s = d.wait_for(lambda: (lambda s: s if s["devices"]["base"]["state"] == "down" else None)(state(d)), 5, what="base down")
    assert bus.port.path in s["devices"]["base"]["detail"]
    drive(d, 0.1, 0.0, 0.4)  # the user keeps pressing forward
    reason = state(d)["motion"]["stopped_reason"] or ""
    assert "wheel base" in reason or "motor link" in reason
    # With no heartbeat, the firmware stops the wheels on its own.
    d.wait_for(lambda: opencr.command() == (0.0, 0.0), 2, what="firmware stop")
    bus.replug()
    d.wait_for(lambda: state(d)["devices"]["base"]["state"] == "ok", 10, what="base reconnected")
    n = len(cmd_writes(bus))
    drive(d, 0.05, 0.0, 0.5)
    assert (5, 0, 0, 0, 0, 0) in cmd_writes(bus)[n:]

    # Pull the lidar: never drive blind.
    lidar.unplug()
    d.wait_for(lambda: state(d)["devices"]["lidar"]["state"] == "down", 5, what="lidar down")
    # The motion service stops once the last scan is older than safety.lidar_timeout_s (0.5 s).
    drive(d, 0.1, 0.0, 1.0)
    assert "lidar" in (state(d)["motion"]["stopped_reason"] or "")
    assert opencr.command() == (0.0, 0.0)
    n = len(cmd_writes(bus))
    drive(d, 0.1, 0.0, 0.3)
    assert (10, 0, 0, 0, 0, 0) not in cmd_writes(bus)[n:]
    lidar.replug()
    d.wait_for(lambda: state(d)["devices"]["lidar"]["state"] == "ok", 10, what="lidar back")
    n = len(cmd_writes(bus))
    drive(d, 0.1, 0.0, 0.5)
    assert (10, 0, 0, 0, 0, 0) in cmd_writes(bus)[n:]  # driving again


def test_burger_profile_without_devices_keeps_running_and_says_why(tmp_path) -> None:
    lidar_port, base_port = str(tmp_path / "ttyUSB0"), str(tmp_path / "ttyACM0")
    overrides = {
        "data_dir": str(tmp_path / "data"),
        "log_level": "warning",
        "api": {"host": "127.0.0.1", "port": 0},
        "lidar": {"port": lidar_port},
        "base": {"port": base_port},
        "camera": {"enabled": False},
        "mapping": {"enabled": False},
        "perception": {"enabled": False},
        "navigation": {"enabled": False},
    }
    d = RunningDaemon(overrides, profile="burger").start()
    try:
        def both_down():
            s = state(d)
            dev = s["devices"]
            return s if dev.get("lidar", {}).get("state") == "down" and dev.get("base", {}).get("state") == "down" else None

        s = d.wait_for(both_down, 10, what="both devices reported down")
        assert lidar_port in s["devices"]["lidar"]["detail"] and "dialout" in s["devices"]["lidar"]["detail"]
        assert base_port in s["devices"]["base"]["detail"] and "dialout" in s["devices"]["base"]["detail"]
        with d.client() as c:
            assert c.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0.0}).status_code == 200
        d.wait_for(lambda: (state(d)["motion"] or {}).get("stopped_reason"), 3, what="a stop reason")
        assert state(d)["battery_voltage"] is None
    finally:
        d.stop()
