"""Fault injection in the simulator: any fault in the motion path stops the wheels within
0.6 s, says why in /api/state, and the daemon recovers without a task dying silently."""

from __future__ import annotations

import time

import pytest

from robotd.messages import Twist, VelocityCommand
from support import Teleop

STOP_WITHIN_S = 0.6


def wheels_commanded(d) -> bool:
    drive = d.ctx.sim.drive
    return drive.cmd_v != 0.0 or drive.cmd_w != 0.0


def time_to_stop(d, timeout=3.0) -> float:
    t0 = time.monotonic()
    while wheels_commanded(d):
        if time.monotonic() - t0 > timeout:
            return float("inf")
        time.sleep(0.005)
    return time.monotonic() - t0


def state(d):
    return d.client().get("/api/state").json()


def ready(d):
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None and d.ctx.bus.health.latest, what="scans and health")


def assert_all_services_running(d):
    services = state(d)["services"]
    dead = {k: v for k, v in services.items() if not v["running"]}
    assert not dead, dead


def test_lidar_failure_stops_the_wheels_and_recovers(sim_daemon):
    d = sim_daemon
    ready(d)
    with Teleop(d):
        d.wait_for(lambda: wheels_commanded(d), 3, what="the robot to move")
        d.ctx.sim.lidar.fail(True)
        took = time_to_stop(d)
        assert took < STOP_WITHIN_S, f"wheels still commanded {took:.2f} s after the lidar went silent"
        s = d.wait_for(lambda: (st := state(d))["devices"]["lidar"]["state"] == "down" and st, 3, what="lidar down in /api/state")
        assert "lidar" in s["motion"]["stopped_reason"]
        time.sleep(0.5)
        assert not wheels_commanded(d)  # still held stopped while the user keeps pressing forward
        d.ctx.sim.lidar.fail(False)
        d.wait_for(lambda: wheels_commanded(d), 3, what="motion to resume once scans are back")
    assert_all_services_running(d)


def test_motor_link_failure_stops_and_reports(sim_daemon):
    d = sim_daemon
    ready(d)
    with Teleop(d, 0.0, 1.0):
        d.wait_for(lambda: wheels_commanded(d), 3, what="the robot to turn")
        d.ctx.sim.base.fail(True)
        took = time_to_stop(d)
        assert took < STOP_WITHIN_S
        s = d.wait_for(lambda: (st := state(d))["motion"]["stopped_reason"] and st["devices"]["base"]["state"] == "down" and st, 3, what="a stop reason and base down")
        assert "wheel base down" in s["motion"]["stopped_reason"] or "motor link" in s["motion"]["stopped_reason"]
        assert s["devices"]["base"]["state"] == "down"
        assert s["motion"]["linear"] == 0 and s["motion"]["angular"] == 0
        d.ctx.sim.base.fail(False)
        d.wait_for(lambda: wheels_commanded(d), 3, what="motion to resume after the link returns")
    assert_all_services_running(d)


def test_camera_failure_is_reported_and_nothing_else_breaks(sim_daemon):
    d = sim_daemon
    ready(d)
    d.ctx.sim.camera.fail(True)
    d.wait_for(lambda: state(d)["devices"]["camera"]["state"] == "down", 3, what="camera down")
    with Teleop(d):
        d.wait_for(lambda: wheels_commanded(d), 3, what="driving without a camera")  # camera is not in the motion path
    d.ctx.sim.camera.fail(False)
    seq = d.ctx.bus.frame.seq
    d.wait_for(lambda: d.ctx.bus.frame.seq > seq + 2, 5, what="frames again")
    assert_all_services_running(d)


def test_stalled_navigation_controller_times_out(sim_daemon):
    """A controller that stops publishing (hung, crashed) leaves no command standing."""
    d = sim_daemon
    ready(d)
    cmd = lambda: VelocityCommand(d.ctx.clock.now(), Twist(0.15, 0.0), "navigation", 0.5)  # noqa: E731
    d.call(lambda: d.ctx.bus.cmd_vel.publish(cmd()))
    d.wait_for(lambda: wheels_commanded(d), 2, what="navigation to drive")
    took = time_to_stop(d)
    assert took < STOP_WITHIN_S
    assert "dead-man: no command from navigation" in state(d)["motion"]["stopped_reason"]


@pytest.mark.parametrize("rate_hz", [200])
def test_a_storm_of_bad_websocket_messages_does_not_disturb_control(sim_daemon, rate_hz):
    import asyncio
    import json

    import websockets

    d = sim_daemon
    ready(d)

    async def storm():
        async with websockets.connect(d.url.replace("http", "ws") + "/ws") as ws:
            for i in range(rate_hz):
                await ws.send(["\x00garbage", "{}", json.dumps({"type": "cmd_vel", "linear": "x"}), "[" * 1000][i % 4])
                await asyncio.sleep(1 / rate_hz)

    asyncio.run(storm())
    assert d.client().get("/api/health").json()["ok"]
    assert state(d)["loop_lag"]["p99_ms"] < 1000
