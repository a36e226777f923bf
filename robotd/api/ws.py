"""WS /ws: telemetry to the dashboard, commands from it.

Every client gets its own sender loop that *reads the latest* bus values at
throttled rates (pose ≥ 10 Hz, scan at the lidar rate up to the pose rate, status 1 Hz, map only
when changed and at most 1 Hz, detections and nav when new). Nothing is
queued per client, so a slow client skips updates and never grows memory.

Each message is built and JSON-encoded once, whatever the number of clients
(``SharedText``): the sender loops run on the event loop, and encoding a scan,
the status or a base64 map once per client made the loop's work grow with the
audience (with 10 dashboards at ``--sim-speed 10`` that was most of the loop's
time, see docs/benchmarks.md, Soak).

Client → server messages (JSON, each with ``type``): ``auth`` {token},
``cmd_vel`` {linear, angular}, ``stop``. With an API token configured,
``cmd_vel`` needs a prior successful ``auth``; ``stop`` never does.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect

from robotd.api.auth import websocket_token_ok
from robotd.api.telemetry import pose_json, r, scan_json, status_json
from robotd.messages import Twist, VelocityCommand

log = logging.getLogger("robotd.api.ws")

# Extra message producers registered by services that land later (map, detections, nav …):
# name → (min period s, fn(ctx, last_key) -> (key, message | None)). A producer returns the
# same key when nothing changed, so nothing is sent.
Producer = Callable[[Any, Any], tuple[Any, dict[str, Any] | None]]
PRODUCERS: dict[str, tuple[float, Producer]] = {}


def register_producer(name: str, min_period: float, fn: Producer) -> None:
    PRODUCERS[name] = (min_period, fn)


class SharedText:
    """The newest encoded text of each message kind, shared by every client's sender.

    ``get(name, key, build)`` returns the cached text while ``key`` is unchanged and
    otherwise calls ``build()`` (a JSON-able dict, or None for "nothing to send") once
    and encodes it.
    """

    def __init__(self) -> None:
        self._cache: dict[str, tuple[Any, str]] = {}
        self.builds: Counter[str] = Counter()  # messages encoded, by kind: does not grow with the clients

    def get(self, name: str, key: Any, build: Callable[[], dict[str, Any] | None]) -> str | None:
        hit = self._cache.get(name)
        if hit is not None and hit[0] == key:
            return hit[1]
        msg = build()
        return None if msg is None else self.put(name, key, msg)

    def current(self, name: str) -> tuple[Any, str] | None:
        return self._cache.get(name)

    def put(self, name: str, key: Any, msg: dict[str, Any]) -> str:
        text = json.dumps(msg, separators=(",", ":"))
        self._cache[name] = (key, text)
        self.builds[name] += 1
        return text


def shared_text(app_state: Any) -> SharedText:
    """The app's one SharedText (created on first use; one per daemon, so test daemons never mix)."""
    st = getattr(app_state, "ws_shared", None)
    if st is None:
        st = app_state.ws_shared = SharedText()
    return st


def _pose_message(ctx: Any) -> dict[str, Any] | None:
    est = ctx.bus.pose.latest
    if est is None:
        return None
    odom = ctx.bus.odom.latest
    msg = {"type": "pose", "stamp": r(est.stamp), "pose": pose_json(est.pose), "state": est.state}
    if odom is not None:
        msg["velocity"] = {"linear": r(odom.twist.linear), "angular": r(odom.twist.angular)}
    return msg


def teleop_command(ctx: Any, linear: float, angular: float, source: str = "teleop") -> VelocityCommand:
    cmd = VelocityCommand(ctx.clock.now(), Twist(float(linear), float(angular)), source, ctx.cfg.safety.deadman_s)
    ctx.bus.cmd_vel.publish(cmd)
    return cmd


def stop_robot(ctx: Any) -> None:
    ctx.bus.cmd_vel.publish(VelocityCommand(ctx.clock.now(), Twist(), "stop", 0.5))
    nav = getattr(ctx, "navigation", None)
    if nav is not None and hasattr(nav, "cancel"):
        nav.cancel("stopped by the user")


async def _sender(ws: WebSocket, ctx: Any, shared: SharedText) -> None:
    cfg = ctx.cfg.api
    bus = ctx.bus
    pose_period = 1.0 / cfg.ws_pose_hz
    status_period = 1.0 / cfg.ws_status_hz
    nap = min(pose_period, 0.1)
    last_pose = last_status = -math.inf
    scan_seq = bus.scan.seq
    keys: dict[str, Any] = {}
    last_sent: dict[str, float] = {}
    await ws.send_text(json.dumps({"type": "hello", "sim": ctx.sim is not None, "profile": ctx.cfg.profile,
                                   "auth_required": bool(cfg.token), "robot": ctx.cfg.robot.model_dump()}))
    while not ctx.shutdown.is_set():
        now = time.monotonic()
        if now - last_pose >= pose_period:
            text = shared.get("pose", (bus.pose.seq, bus.odom.seq), lambda: _pose_message(ctx))
            if text:
                await ws.send_text(text)
            # keep the schedule (late wake-ups do not lower the rate); after a stall, start afresh
            last_pose = last_pose + pose_period if now - last_pose < 2 * pose_period else now
        if bus.scan.seq != scan_seq and bus.scan.latest is not None:
            # (one scan per wake-up at most: at --sim-speed 10 that caps 50 Hz of scans at the pose rate)
            scan_seq = bus.scan.seq
            scan = bus.scan.latest
            text = shared.get("scan", scan_seq, lambda: scan_json(scan, ctx))
            if text:
                await ws.send_text(text)
        if now - last_status >= status_period:
            # one status per period for everyone (it walks every service and asks psutil)
            text = shared.get("status", math.floor(now / status_period), lambda: status_json(ctx))
            if text:
                await ws.send_text(text)
            last_status = now
        for name, (period, fn) in list(PRODUCERS.items()):
            if now - last_sent.get(name, -math.inf) < period:
                continue
            # Ask the producer against the newest key any client has seen, so it builds a
            # message once per change, not once per client; then send what this client lacks.
            cur = shared.current(name)
            key, msg = fn(ctx, cur[0] if cur else None)
            if msg is not None and (cur is None or key != cur[0]):
                cur = (key, shared.put(name, key, msg))
            if cur is not None and cur[0] != keys.get(name):
                await ws.send_text(cur[1])
                keys[name] = cur[0]
                last_sent[name] = now
        # wake when the next pose is due (a fixed 50 ms nap sent a 15 Hz pose only every other
        # iteration: ~9.5 Hz), and at least every 100 ms to pick up scans and producers. Not
        # more often: each wake-up of each client is loop time, and a scan or detection waits
        # at most one pose period (67 ms) for the next.
        await asyncio.sleep(max(0.0, min(last_pose + pose_period - time.monotonic(), nap)))


async def _receiver(ws: WebSocket, ctx: Any) -> None:
    authed = not ctx.cfg.api.token
    while True:
        raw = await ws.receive_text()
        try:
            msg = json.loads(raw)
            kind = msg.get("type")
        except (ValueError, AttributeError, RecursionError):  # RecursionError: absurdly nested JSON
            await ws.send_text(json.dumps({"type": "error", "detail": "send JSON objects with a 'type' field"}))
            continue
        if kind == "stop":
            stop_robot(ctx)
        elif kind == "auth":
            authed = websocket_token_ok(ws, msg.get("token"))
            await ws.send_text(json.dumps({"type": "auth", "ok": authed}))
        elif kind == "cmd_vel":
            if not authed:
                await ws.send_text(json.dumps({"type": "error", "detail": "send {'type':'auth','token':...} first"}))
                continue
            try:
                lin, ang = float(msg.get("linear", 0.0)), float(msg.get("angular", 0.0))
                if not (math.isfinite(lin) and math.isfinite(ang)):
                    raise ValueError
            except (TypeError, ValueError):
                await ws.send_text(json.dumps({"type": "error", "detail": "cmd_vel needs numeric 'linear' (m/s) and 'angular' (rad/s)"}))
                continue
            teleop_command(ctx, lin, ang)
        elif kind == "ping":
            await ws.send_text(json.dumps({"type": "pong"}))
        else:
            await ws.send_text(json.dumps({"type": "error", "detail": f"unknown message type {kind!r}: use auth, cmd_vel, stop or ping"}))


async def websocket_endpoint(ws: WebSocket) -> None:
    ctx = ws.app.state.ctx
    await ws.accept()
    sender = asyncio.create_task(_sender(ws, ctx, shared_text(ws.app.state)))
    receiver = asyncio.create_task(_receiver(ws, ctx))
    shutdown = asyncio.create_task(ctx.shutdown.wait())
    try:
        await asyncio.wait([sender, receiver, shutdown], return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in (sender, receiver, shutdown):
            t.cancel()
        for t in (sender, receiver):
            try:
                await t
            except (asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                pass
            except Exception:
                log.debug("websocket client ended with an error", exc_info=True)
        try:
            await ws.close()
        except (RuntimeError, WebSocketDisconnect):
            pass  # the client went first (a closed tab): nothing to close
