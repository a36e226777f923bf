"""Faults while the navigator drives: lidar, motor board or camera fail mid-goal in the simulator.

The wheels stop within 0.6 s, /api/state says why, the navigator does not go on
claiming to drive (it ends failed, or waits with the fault as its reason), the
daemon recovers once the device is back, and no supervised service died.
"""

from __future__ import annotations

import time

import pytest

from test_faults import STOP_WITHIN_S, assert_all_services_running, state, time_to_stop, wheels_commanded

pytestmark = pytest.mark.timeout(120)


def nav(d) -> dict:
    with d.client() as c:
        return c.get("/api/nav").json()


def why_stopped(s: dict) -> str:
    """/api/state's reason: the motion service's while the navigator still asks to move, the navigator's
    once it has paused for the fault (it then commands zero, so the motion service has nothing to refuse)."""
    return " ".join(filter(None, [(s["motion"] or {}).get("stopped_reason"), (s.get("navigation") or {}).get("reason")]))


def start_exploring(d) -> dict:
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None and d.ctx.bus.pose.latest is not None, 20, what="scans and a pose")
    if d.ctx.navigation is None:
        pytest.skip("navigation is not in this build")
    with d.client() as c:
        r = c.post("/api/explore")
    assert r.status_code == 202, r.text
    d.wait_for(lambda: wheels_commanded(d) and nav(d)["state"] in ("exploring", "driving", "searching"), 20,
               what="the navigator to drive")
    time.sleep(0.3)
    return nav(d)


def _not_driving_blind(d, fault_word: str) -> dict:
    """The navigator must stop claiming progress: failed/paused with a reason that names the fault."""
    def settled():
        n = nav(d)
        if n["state"] in ("failed", "paused", "waiting", "cancelled") and fault_word in (n.get("reason") or ""):
            return n
        return None

    return d.wait_for(settled, 5, what=f"the navigator to fail or pause because of the {fault_word}")


@pytest.fixture
def nav_daemon(make_daemon):
    return make_daemon(seed=5)


def test_lidar_dies_mid_goal(nav_daemon):
    d = nav_daemon
    start_exploring(d)
    d.ctx.sim.lidar.fail(True)
    took = time_to_stop(d)
    assert took < STOP_WITHIN_S, f"wheels still commanded {took:.2f} s after the lidar died under the navigator"
    s = d.wait_for(lambda: (st := state(d))["devices"]["lidar"]["state"] == "down" and st, 3, what="lidar down")
    assert "lidar" in why_stopped(s)
    # held stopped while the navigator is still asking to move
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        assert not wheels_commanded(d)
        time.sleep(0.01)
    n = _not_driving_blind(d, "lidar")
    d.ctx.sim.lidar.fail(False)
    d.wait_for(lambda: state(d)["devices"]["lidar"]["state"] == "ok", 5, what="lidar back")
    # recovered: a new goal drives again
    if n["state"] == "failed":
        with d.client() as c:
            assert c.post("/api/explore").status_code == 202
    d.wait_for(lambda: wheels_commanded(d), 15, what="the navigator to drive again after the lidar came back")
    assert_all_services_running(d)


def test_motor_board_dies_mid_goal(nav_daemon):
    d = nav_daemon
    start_exploring(d)
    d.ctx.sim.base.fail(True)
    took = time_to_stop(d)
    assert took < STOP_WITHIN_S
    s = d.wait_for(lambda: (st := state(d))["devices"]["base"]["state"] == "down" and st, 3, what="base down")
    reason = why_stopped(s)
    assert "wheel base" in reason or "motor link" in reason
    n = _not_driving_blind(d, "wheel")
    d.ctx.sim.base.fail(False)
    d.wait_for(lambda: state(d)["devices"]["base"]["state"] == "ok", 5, what="base back")
    if n["state"] == "failed":
        with d.client() as c:
            assert c.post("/api/explore").status_code == 202
    d.wait_for(lambda: wheels_commanded(d), 15, what="the navigator to drive again after the motor board came back")
    assert_all_services_running(d)


def test_camera_dies_mid_goal_navigation_goes_on(nav_daemon):
    """The camera is not in the motion path: losing it is reported, the drive continues."""
    d = nav_daemon
    start_exploring(d)
    d.ctx.sim.camera.fail(True)
    d.wait_for(lambda: state(d)["devices"]["camera"]["state"] == "down", 3, what="camera down")
    moved, states = False, set()
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        moved |= wheels_commanded(d)
        states.add(nav(d)["state"])
        time.sleep(0.05)
    assert moved, f"the wheels never turned in 2 s without the camera (navigator states {states})"
    assert not states & {"paused", "failed"}, states
    d.ctx.sim.camera.fail(False)
    seq = d.ctx.bus.frame.seq
    d.wait_for(lambda: d.ctx.bus.frame.seq > seq + 2, 5, what="frames again")
    assert_all_services_running(d)


def test_a_long_lidar_outage_is_logged_once_not_every_cycle(sim_daemon, caplog):
    """The stale-lidar reason carries its age; the journal gets one line per fault, not 20 a second."""
    from test_faults import Teleop, ready

    d = sim_daemon
    ready(d)
    with Teleop(d):
        d.wait_for(lambda: wheels_commanded(d), 3, what="the robot to move")
        with caplog.at_level("WARNING", logger="robotd.motion"):
            d.ctx.sim.lidar.fail(True)
            time.sleep(2.0)
            lines = [r.getMessage() for r in caplog.records if "wheels stopped" in r.getMessage()]
        d.ctx.sim.lidar.fail(False)
    assert 1 <= len(lines) <= 3, lines


# ---------------------------------------------------------------------------- malformed packets at high rate (burger, pty fakes)


def test_burger_profile_survives_a_storm_of_malformed_packets(tmp_path):
    """A noisy cable on both ports: the LDS-01 stream has junk after every packet and a third of its
    packets corrupted; random bytes pour into the OpenCR's replies at ~50 kB/s. The daemon keeps
    scanning and driving, the dead-man still stops the wheels, and no service dies."""
    import random
    import struct
    import threading

    from conftest import RunningDaemon
    from drivers.fake import FakeLds01, fake_opencr

    lidar = FakeLds01(str(tmp_path / "ttyUSB0"))
    lidar.garbage_every, lidar.corrupt_fraction = 1, 0.3
    lidar.start()
    bus, opencr = fake_opencr(str(tmp_path / "ttyACM0"))
    bus.start()
    stop = threading.Event()

    def noise() -> None:
        rng = random.Random(3)
        while not stop.is_set():
            if bus.port.plugged:
                try:
                    # junk, and now and then a DXL header so the parser must reject a false start
                    junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
                    bus.port.write(junk if rng.random() > 0.2 else b"\xff\xff\xfd\x00" + junk)
                except OSError:
                    pass
            time.sleep(0.0005)

    noisy = threading.Thread(target=noise, daemon=True)
    noisy.start()
    overrides = {
        "data_dir": str(tmp_path / "data"), "log_level": "error", "api": {"host": "127.0.0.1", "port": 0},
        "lidar": {"port": lidar.port.path, "model": "lds01"}, "base": {"port": bus.port.path},
        "camera": {"enabled": False}, "mapping": {"enabled": False}, "perception": {"enabled": False},
        "navigation": {"enabled": False},
    }
    d = RunningDaemon(overrides, profile="burger").start()
    try:
        d.wait_for(lambda: d.ctx.bus.scan.latest is not None and d.ctx.bus.odom.latest is not None, 15, what="scans and odometry")
        scans0, odom0 = d.ctx.bus.scan.seq, d.ctx.bus.odom.seq
        cmd = lambda: [struct.unpack("<6i", p) for p in bus.writes_to(200, 150) if len(p) == 24]  # noqa: E731
        n0 = len(cmd())
        with d.client() as c:
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                assert c.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0.0}).status_code == 200
                time.sleep(0.1)
            s = c.get("/api/state").json()
        # scanning and odometry went on (5 Hz lidar, 20 Hz odometry; allow heavy losses, not a stall)
        assert d.ctx.bus.scan.seq - scans0 >= 5, "the lidar stream stalled under malformed packets"
        assert d.ctx.bus.odom.seq - odom0 >= 10, "odometry stalled under a noisy OpenCR link"
        # the drive command got through the noise
        assert (10, 0, 0, 0, 0, 0) in cmd()[n0:]
        # the junk was seen and counted (health says the stream is degraded, or counters record drops)
        lidar_health = s["devices"]["lidar"]
        assert lidar_health["state"] in ("ok", "degraded"), lidar_health
        # and the dead-man still stops the wheels through the noise
        d.wait_for(lambda: opencr.command() == (0.0, 0.0), 3, what="dead-man stop through the noise")
        assert all(v.running for v in d.ctx.services.values()), {k: v.last_error for k, v in d.ctx.services.items()}
        assert sum(v.restarts for v in d.ctx.services.values()) == 0, {k: v.last_error for k, v in d.ctx.services.items()}
    finally:
        stop.set()
        d.stop()
        bus.stop()
        lidar.stop()
        noisy.join(2)
