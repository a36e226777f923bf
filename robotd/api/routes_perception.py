"""Perception over HTTP and WebSocket: GET /api/perception, and the ``detections`` WS message."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from robotd.api.ws import register_producer
from robotd.perception.service import detections_json


def _detections_producer(ctx: Any, last_key: Any) -> tuple[Any, dict[str, Any] | None]:
    d = ctx.bus.detections.latest
    if d is None:
        return last_key, None
    key = (d.stamp, d.frame_seq)
    return key, (detections_json(d) if key != last_key else None)


def router(ctx: Any) -> APIRouter:
    register_producer("detections", 0.05, _detections_producer)
    r = APIRouter()

    @r.get("/api/perception", summary="Perception status and the latest detections")
    def perception() -> dict[str, Any]:
        svc = ctx.perception
        status = getattr(svc, "status", None) if svc is not None else {"enabled": False, "reason": "perception is not running"}
        d = ctx.bus.detections.latest
        return {"status": status, "latest": detections_json(d) if d is not None else None}

    return r
