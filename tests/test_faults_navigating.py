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
