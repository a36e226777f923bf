"""With a token configured, nothing that moves the robot or changes state works without it."""

from __future__ import annotations

import asyncio
import json
import math
import time

import websockets

TOKEN = "correct-horse-battery-staple"
OPEN_WRITES = {("POST", "/api/stop")}  # anyone may stop a robot


def protected_routes(openapi: dict) -> list[tuple[str, str]]:
    out = []
    for path, ops in openapi["paths"].items():
        for method in ops:
            m = method.upper()
            if m in ("POST", "PUT", "PATCH", "DELETE") and (m, path) not in OPEN_WRITES:
                out.append((m, path.replace("{name}", "trash_can%231")))
    return out


def test_every_state_changing_route_needs_the_token(make_daemon):
    d = make_daemon(env={"ROBOTD_TOKEN": TOKEN})
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    c = d.client()
    routes = protected_routes(c.get("/openapi.json").json())
    assert ("POST", "/api/cmd_vel") in routes
    before = c.get("/api/sim/truth").json()["robot"]
    for method, path in routes:
        r = c.request(method, path, json={"linear": 0.2, "angular": 1.0})
        assert r.status_code == 401, (method, path, r.status_code, r.text)
        assert "Bearer" in r.json()["detail"]
        r = c.request(method, path, json={"linear": 0.2, "angular": 1.0}, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 403, (method, path, r.status_code)
        assert r.json()["detail"]
    time.sleep(0.6)
    after = c.get("/api/sim/truth").json()["robot"]
    assert math.hypot(after["x"] - before["x"], after["y"] - before["y"]) < 1e-3
    assert abs(after["theta"] - before["theta"]) < 1e-3
    # stop stays open, and the right token works
    assert c.post("/api/stop").status_code == 200
    ok = c.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0.0}, headers={"Authorization": f"Bearer {TOKEN}"})
    assert ok.status_code == 200
    # read-only routes stay open
    assert c.get("/api/state").json()["auth_required"] is True


def test_websocket_commands_need_auth(make_daemon):
    d = make_daemon(env={"ROBOTD_TOKEN": TOKEN})
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    url = d.url.replace("http", "ws") + "/ws"
    before = d.client().get("/api/sim/truth").json()["robot"]

    async def go():
        async with websockets.connect(url) as ws:
            hello = json.loads(await ws.recv())
            assert hello["auth_required"] is True
            await ws.send(json.dumps({"type": "cmd_vel", "linear": 0.2, "angular": 0}))
            while (msg := json.loads(await ws.recv()))["type"] != "error":
                pass
            assert "auth" in msg["detail"]
            await ws.send(json.dumps({"type": "auth", "token": "nope"}))
            while (msg := json.loads(await ws.recv()))["type"] != "auth":
                pass
            assert msg["ok"] is False
            await ws.send(json.dumps({"type": "cmd_vel", "linear": 0.2, "angular": 0}))
            await asyncio.sleep(0.6)

    asyncio.run(go())
    after = d.client().get("/api/sim/truth").json()["robot"]
    assert math.hypot(after["x"] - before["x"], after["y"] - before["y"]) < 1e-3


def test_token_never_appears_in_logs(make_daemon, caplog):
    caplog.set_level("DEBUG")
    d = make_daemon(env={"ROBOTD_TOKEN": TOKEN})
    c = d.client()
    c.post("/api/cmd_vel", json={"linear": 0.0}, headers={"Authorization": f"Bearer {TOKEN}"})
    c.post("/api/cmd_vel", json={"linear": 0.0}, headers={"Authorization": "Bearer wrong-token"})
    assert TOKEN not in caplog.text
    assert TOKEN not in json.dumps(c.get("/api/state").json())


def test_no_cors_headers_by_default(sim_daemon):
    r = sim_daemon.client().options("/api/cmd_vel", headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in {k.lower() for k in r.headers}
