"""The FastAPI application: REST routes, WS /ws, /video.mjpg and the dashboard.

Routes read the bus and call the services' small command interfaces
(``ctx.mapping.save_map`` …); they never reach into a service's internals.
Errors are JSON with a ``detail`` that tells the user what to do.
"""

from __future__ import annotations

import importlib
import logging
import math
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from robotd import __version__
from robotd.api import ws as wsmod
from robotd.api.auth import require_token
from robotd.api.telemetry import state_json
from robotd.api.video import BOUNDARY, JpegCache, mjpeg_stream
from robotd.config import REPO_ROOT

log = logging.getLogger("robotd.api")

WEB_DIR = REPO_ROOT / "web"

# Route modules contributed by services; each has ``router(ctx) -> APIRouter``.
# A module missing from this build is skipped.
ROUTE_MODULES = [
    "robotd.api.routes_map",
    "robotd.api.routes_perception",
    "robotd.api.routes_nav",
    "robotd.api.routes_objects",
    "robotd.api.routes_record",
]


class CmdVel(BaseModel):
    linear: float = Field(0.0, description="forward speed, m/s (+forward); clamped to the robot's limit", allow_inf_nan=False)
    angular: float = Field(0.0, description="turn rate, rad/s (+counter-clockwise); clamped to the robot's limit", allow_inf_nan=False)


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()) if p not in ("body", "query", "path"))
        parts.append(f"{loc or 'request'}: {e.get('msg')}")
    return "bad request: " + "; ".join(parts) + " (see /docs for the expected parameters)"


def create_app(ctx: Any) -> FastAPI:
    app = FastAPI(
        title="robotd",
        version=__version__,
        description="Semantic navigation for TurtleBot3-class robots. State-changing routes need "
        "'Authorization: Bearer <token>' when api.token is set.",
    )
    app.state.ctx = ctx
    jpeg = JpegCache(ctx.cfg.api.video_quality)

    if ctx.cfg.api.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=ctx.cfg.api.cors_origins, allow_methods=["*"], allow_headers=["*"])

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail
        status = exc.status_code
        if status == 404 and detail == "Not Found":
            # The dashboard's static mount at "/" swallows wrong-method requests to API routes.
            allowed = sorted({m for r in app.routes if getattr(r, "path", None) == request.url.path for m in getattr(r, "methods", ()) or ()})
            if allowed:
                status = 405
                detail = f"{request.method} is not allowed on {request.url.path}; use {' or '.join(allowed)} (see /docs)"
            else:
                detail = f"no such route: {request.method} {request.url.path}; the API is listed at /docs"
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}; see /docs for the methods it takes"
        return JSONResponse({"detail": detail}, status_code=status, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"detail": _validation_detail(exc), "errors": _jsonable_errors(exc)}, status_code=422)

    @app.get("/api/health", tags=["state"])
    async def health() -> dict[str, Any]:
        """Liveness: the daemon answers and which of its services run."""
        down = [k for k, v in ctx.services.items() if not v.running]
        return {"ok": not down, "version": __version__, "profile": ctx.cfg.profile, "services_down": down}

    @app.get("/api/state", tags=["state"])
    async def state() -> dict[str, Any]:
        """Pose, velocity, mode, device health, why the wheels are stopped, services, loop lag."""
        return state_json(ctx)

    @app.post("/api/cmd_vel", tags=["motion"], dependencies=[Depends(require_token)])
    async def cmd_vel(cmd: CmdVel) -> dict[str, Any]:
        """Drive: the robot obeys for ``safety.deadman_s`` (0.5 s) and then stops unless commanded again."""
        sent = wsmod.teleop_command(ctx, cmd.linear, cmd.angular)
        rb = ctx.cfg.robot
        return {
            "linear": max(-rb.max_linear, min(rb.max_linear, cmd.linear)),
            "angular": max(-rb.max_angular, min(rb.max_angular, cmd.angular)),
            "expires_in": sent.timeout,
        }

    @app.post("/api/stop", tags=["motion"])
    async def stop() -> dict[str, Any]:
        """Stop now (cancels navigation too). Never needs a token: anyone may stop a robot."""
        wsmod.stop_robot(ctx)
        return {"stopped": True}

    @app.get("/video.mjpg", tags=["video"], response_class=StreamingResponse)
    async def video() -> StreamingResponse:
        """The (annotated) camera as multipart/x-mixed-replace JPEG."""
        if ctx.camera is None:
            raise HTTPException(503, detail="no camera in this configuration (sim.camera = false or no camera found)")
        return StreamingResponse(
            mjpeg_stream(ctx, jpeg, ctx.cfg.api.video_fps),
            media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
            headers={"Cache-Control": "no-store"},
        )

    @app.get("/api/sim/truth", tags=["sim"])
    async def sim_truth() -> dict[str, Any]:
        """Simulator only: the true robot pose, objects and collision count (for tests and benchmarks)."""
        if ctx.sim is None:
            raise HTTPException(404, detail="/api/sim/truth exists only in the simulator profile (--profile sim)")
        return ctx.sim.truth()

    app.add_api_websocket_route("/ws", wsmod.websocket_endpoint)

    for name in ROUTE_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        app.include_router(mod.router(ctx))

    if WEB_DIR.is_dir():
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    else:
        @app.get("/", include_in_schema=False)
        async def root() -> RedirectResponse:
            return RedirectResponse("/docs")

    return app


def _jsonable_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for e in exc.errors():
        item = {k: v for k, v in e.items() if k in ("loc", "msg", "type")}
        inp = e.get("input")
        if isinstance(inp, (str, int, bool)) or (isinstance(inp, float) and math.isfinite(inp)):
            item["input"] = inp
        out.append(item)
    return out
