"""Compact JSON views of bus values, shared by /api/state and WS /ws."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from robotd.messages import DeviceHealth, Pose2D, Scan


def r(v: float, nd: int = 3) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), nd)


def pose_json(p: Pose2D) -> dict[str, float | None]:
    return {"x": r(p.x), "y": r(p.y), "theta": r(p.theta, 4)}


def health_json(h: DeviceHealth) -> dict[str, Any]:
    return {"state": h.state, "detail": h.detail, "counters": dict(h.counters)}


def scan_json(scan: Scan, ctx: Any) -> dict[str, Any]:
    """Ranges in integer millimetres (0 = no return): ~1.5 kB for 360 beams."""
    ranges = np.where(scan.valid, scan.ranges, 0.0)
    rb = ctx.cfg.robot
    return {
        "type": "scan",
        "stamp": r(scan.stamp),
        "angle_min": r(scan.angle_min, 5),
        "angle_increment": r(scan.angle_increment, 6),
        "ranges_mm": np.round(ranges * 1000.0).astype(int).tolist(),
        "laser": {"x": rb.lidar_x, "y": rb.lidar_y, "theta": rb.lidar_yaw},
    }


def _service_status(svc: Any) -> Any:
    status = getattr(svc, "status", None)
    if callable(status):
        status = status()
    return status


def state_json(ctx: Any) -> dict[str, Any]:
    bus = ctx.bus
    pose = bus.pose.latest
    odom = bus.odom.latest
    motion = bus.motion.latest
    health = bus.health.latest or {}
    battery = None
    if ctx.base is not None:
        try:
            battery = ctx.base.battery_voltage()
        except Exception:
            battery = None
    nav = bus.nav.latest
    return {
        "time": r(ctx.clock.now()),
        "profile": ctx.cfg.profile,
        "sim": ctx.sim is not None,
        "pose": pose_json(pose.pose) if pose else None,
        "localisation": pose.state if pose else None,
        "odom": pose_json(odom.pose) if odom else None,
        "velocity": {"linear": r(odom.twist.linear), "angular": r(odom.twist.angular)} if odom else None,
        "motion": {
            "linear": r(motion.twist.linear),
            "angular": r(motion.twist.angular),
            "source": motion.source,
            "stopped_reason": motion.stopped_reason,
        }
        if motion
        else None,
        "devices": {k: health_json(v) for k, v in health.items()},
        "battery_voltage": r(battery, 2) if battery is not None else None,
        "perception": _service_status(ctx.perception) if ctx.perception is not None else {"enabled": False, "reason": "perception is not running"},
        "mapping": _service_status(ctx.mapping) if ctx.mapping is not None else {"enabled": False},
        "navigation": nav if isinstance(nav, dict) else (getattr(nav, "__dict__", None) if nav is not None else None),
        "services": {
            k: {"running": v.running, "restarts": v.restarts, "last_error": v.last_error} for k, v in ctx.services.items()
        },
        "loop_lag": ctx.lag.percentiles(),
        "auth_required": bool(ctx.cfg.api.token),
    }


def status_json(ctx: Any) -> dict[str, Any]:
    """The 1 Hz dashboard status line."""
    s = state_json(ctx)
    proc = ctx.process
    with proc.oneshot():
        rss = proc.memory_info().rss
    return {
        "type": "status",
        "sim": s["sim"],
        "profile": s["profile"],
        "devices": {k: v["state"] for k, v in s["devices"].items()},
        "device_detail": {k: v["detail"] for k, v in s["devices"].items() if v["state"] != "ok"},
        "battery_voltage": s["battery_voltage"],
        "stopped_reason": (s["motion"] or {}).get("stopped_reason"),
        "localisation": s["localisation"],
        "perception": s["perception"],
        "loop_lag": s["loop_lag"],
        "rss_mb": round(rss / 2**20, 1),
        "time": s["time"],
    }
