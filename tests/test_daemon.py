"""The whole daemon in the simulator, driven through its API as a user would."""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time

import httpx
import pytest
import websockets

from robotd.config import load_config
from robotd.daemon import Daemon


def truth(d):
    return d.client().get("/api/sim/truth").json()


def drive(d, linear, angular, seconds, period=0.1):
    """Hold a teleop command for ``seconds`` (re-sent like a held key), then stop.

    Returns how long the command was really held: from sending the first command
    to sending the stop, as the client saw it.
    """
    with d.client() as c:
        t_first = time.monotonic()
        t_end = t_first + seconds
        while time.monotonic() < t_end:
            assert c.post("/api/cmd_vel", json={"linear": linear, "angular": angular}).status_code == 200
            time.sleep(max(0.0, min(period, t_end - time.monotonic())))
        t_stop = time.monotonic()
        c.post("/api/stop")
    return t_stop - t_first


def wait_still(d, timeout=5.0):
    def still():
        a = truth(d)["robot"]
        time.sleep(0.2)
        b = truth(d)["robot"]
        return b if math.hypot(b["x"] - a["x"], b["y"] - a["y"]) < 1e-4 else None

    return d.wait_for(still, timeout, what="the robot to stand still")


def test_drive_forward_one_second_moves_the_commanded_distance(sim_daemon):
    d = sim_daemon
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    t0 = truth(d)
    a = t0["robot"]
    # What the motion service sent the wheels, cycle by cycle (clock-stamped): the commanded
    # duration is measured where the command takes effect, not at the HTTP client, whose
    # latency varies with the machine's load.
    sent: list[tuple[float, float]] = []
    sampling = threading.Event()

    def sample():
        last = None
        while not sampling.is_set():
            m = d.ctx.bus.motion.latest
            if m is not None and m is not last:
                sent.append((m.stamp, m.twist.linear))
                last = m
            time.sleep(0.002)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    v = 0.1
    held = drive(d, v, 0.0, 1.0)
    b = wait_still(d)
    sampling.set()
    sampler.join(2)
    moved = math.hypot(b["x"] - a["x"], b["y"] - a["y"])
    on = [t for t, lin in sent if lin > 0]
    off = [t for t, lin in sent if lin == 0 and on and t > on[0]]
    assert on and off, sent
    commanded = off[0] - on[0]  # the wheels were told v from the first cycle with it to the first without
    assert held == pytest.approx(1.0, abs=0.05)
    assert commanded == pytest.approx(1.0, abs=0.15), commanded
    # acceleration ramps cost a little at start and give it back at the end
    assert moved == pytest.approx(v * commanded, rel=0.05), (moved, commanded)
    assert truth(d)["time"] > t0["time"]
    assert truth(d)["collisions"] == 0


def test_deadman_stops_the_robot_half_a_second_after_the_last_command(sim_daemon):
    d = sim_daemon
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    a = truth(d)["robot"]
    with d.client() as c:
        assert c.post("/api/cmd_vel", json={"linear": 0.2, "angular": 0.0}).status_code == 200
    time.sleep(1.5)  # no more commands: the dead-man must have fired at 0.5 s
    b = wait_still(d)
    moved = math.hypot(b["x"] - a["x"], b["y"] - a["y"])
    assert 0.05 < moved < 0.2 * 0.6 + 0.03, moved  # ~0.5 s of motion, not 1.5 s
    state = d.client().get("/api/state").json()
    assert "dead-man" in state["motion"]["stopped_reason"]


def test_state_reports_pose_devices_and_services(sim_daemon):
    d = sim_daemon
    d.wait_for(lambda: d.ctx.bus.health.latest and d.ctx.bus.pose.latest, what="health and pose")
    s = d.client().get("/api/state").json()
    assert s["sim"] is True and s["profile"] == "sim"
    assert set(s["devices"]) >= {"lidar", "base"}
    assert all(v["state"] == "ok" for v in s["devices"].values())
    assert s["pose"] is not None and s["services"]["motion"]["running"]
    assert s["loop_lag"]["p99_ms"] >= 0
    h = d.client().get("/api/health").json()
    assert h["ok"] is True


def test_errors_are_json_with_a_detail_that_says_what_to_do(sim_daemon):
    c = sim_daemon.client()
    r = c.get("/api/nope")
    assert r.status_code == 404 and "/docs" in r.json()["detail"]
    r = c.post("/api/cmd_vel", json={"linear": "fast"})
    assert r.status_code == 422 and "linear" in r.json()["detail"]
    r = c.post("/api/cmd_vel", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"]
    r = c.get("/api/cmd_vel")
    assert r.status_code == 405 and "GET is not allowed" in r.json()["detail"]
    assert "openapi" in c.get("/openapi.json").json()


def test_websocket_telemetry_rates(sim_daemon):
    d = sim_daemon
    url = d.url.replace("http", "ws") + "/ws"

    async def collect(seconds):
        counts: dict[str, int] = {}
        first = None
        async with websockets.connect(url) as ws:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 2))
                counts[msg["type"]] = counts.get(msg["type"], 0) + 1
                if msg["type"] == "scan" and first is None:
                    first = msg
        return counts, first

    counts, scan = asyncio.run(collect(2.0))
    assert counts["hello"] == 1
    assert counts["pose"] >= 2.0 * 10 * 0.8  # ≥ 10 Hz
    assert 2.0 * 5 * 0.6 <= counts["scan"] <= 2.0 * 5 * 1.4 + 1  # the lidar rate, 5 Hz
    assert counts["status"] >= 1
    assert len(scan["ranges_mm"]) == 360 and max(scan["ranges_mm"]) > 0


def test_websocket_commands_drive_and_stop(sim_daemon):
    d = sim_daemon
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    url = d.url.replace("http", "ws") + "/ws"
    a = truth(d)["robot"]

    async def go():
        async with websockets.connect(url) as ws:
            for _ in range(6):
                await ws.send(json.dumps({"type": "cmd_vel", "linear": 0.0, "angular": 1.0}))
                await asyncio.sleep(0.1)
            await ws.send(json.dumps({"type": "stop"}))
            await ws.send("not json")
            while True:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 2))
                if msg["type"] == "error":
                    return msg

    err = asyncio.run(go())
    assert "JSON" in err["detail"]
    b = wait_still(d)
    assert abs(b["theta"] - a["theta"]) > 0.2  # it turned


def test_video_stream_delivers_jpeg_frames(sim_daemon):
    d = sim_daemon
    frames = 0
    with httpx.Client(base_url=d.url, timeout=10) as c:
        with c.stream("GET", "/video.mjpg") as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
            buf = b""
            for chunk in r.iter_bytes():
                buf += chunk
                frames = buf.count(b"\xff\xd8\xff")
                if frames >= 3:
                    break
    assert frames >= 3


def test_shutdown_is_prompt_with_open_streams_and_stops_the_wheels_first(sim_daemon):
    d = sim_daemon
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    stop_reading = threading.Event()

    def hold_video():
        try:
            with httpx.Client(base_url=d.url, timeout=30) as c, c.stream("GET", "/video.mjpg") as r:
                for _ in r.iter_bytes():
                    if stop_reading.is_set():
                        return
        except httpx.HTTPError:
            pass

    async def hold_ws():
        try:
            async with websockets.connect(d.url.replace("http", "ws") + "/ws") as ws:
                while True:
                    await ws.recv()
        except Exception:
            pass

    threads = [threading.Thread(target=hold_video, daemon=True), threading.Thread(target=lambda: asyncio.run(hold_ws()), daemon=True)]
    for t in threads:
        t.start()
    with d.client() as c:
        c.post("/api/cmd_vel", json={"linear": 0.2, "angular": 0.0})
    time.sleep(0.5)
    took = d.stop()
    stop_reading.set()
    assert took < 5.0, f"shutdown took {took:.1f} s with open streams"
    drive = d.ctx.sim.drive
    assert (drive.cmd_v, drive.cmd_w) == (0.0, 0.0)  # the wheels were told to stop


def test_port_in_use_is_a_clear_error(sim_daemon, tmp_path):
    cfg = load_config(overrides={"api": {"port": sim_daemon.daemon.bound_port}, "data_dir": str(tmp_path)}, env={})
    from robotd.config import ConfigError

    with pytest.raises(BaseException) as e:
        asyncio.run(Daemon(cfg).run())
    errs = e.value.exceptions if isinstance(e.value, BaseExceptionGroup) else [e.value]
    assert any(isinstance(x, ConfigError) and "cannot listen" in str(x) for x in errs)


async def test_supervisor_restarts_a_crashed_service_and_records_why(tmp_path):
    cfg = load_config(overrides={"data_dir": str(tmp_path)}, env={})
    d = Daemon(cfg)
    calls = 0

    async def flaky():
        nonlocal calls
        calls += 1
        if calls < 3:
            raise RuntimeError(f"boom {calls}")
        d.ctx.shutdown.set()
        raise RuntimeError("final")

    await asyncio.wait_for(d._supervise("flaky", flaky), 10)
    rec = d.ctx.services["flaky"]
    assert calls == 3 and rec.restarts == 2 and "boom 2" in rec.last_error
