"""Navigation routes: POST /goto (as users type it), /api/goto, /api/nav, /api/explore, /api/command.

``curl -X POST 'http://robot:8080/goto?object=trash'`` → 202 with a task id; the
task's progress is ``GET /api/nav`` and the ``nav`` message on WS /ws.
"""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from robotd.api import ws as wsmod
from robotd.api.auth import require_token
from robotd.navigation.words import parse_command


class CommandText(BaseModel):
    text: str = Field(..., min_length=1, max_length=200, description='what to do, e.g. "go to the trash can", "explore", "stop"')


def _nav_message(ctx: Any, last_key: Any) -> tuple[Any, dict[str, Any] | None]:
    nav = ctx.bus.nav
    if nav.latest is None:
        return last_key, None
    return nav.seq, {"type": "nav", **nav.latest}


wsmod.register_producer("nav", 0.0, _nav_message)


def _unknown(e: Any) -> JSONResponse:
    objs = ", ".join(e.objects) or "none yet"
    classes = ", ".join(e.classes) or "none"
    return JSONResponse(
        {
            "detail": f"'{e.query}' is neither a remembered object (remembered: {objs}) nor a class the recogniser knows "
            f"({classes}); ask for one of those (synonyms such as 'trash', 'bin', 'bottle', 'outlet' work too)",
            "objects": e.objects,
            "classes": e.classes,
        },
        status_code=404,
    )


def router(ctx: Any) -> APIRouter:
    r = APIRouter(tags=["navigation"])

    def nav() -> Any:
        svc = ctx.navigation
        if svc is None:
            raise HTTPException(503, detail="navigation is not running in this configuration (navigation.enabled = false?)")
        return svc

    def accepted(state: dict[str, Any], message: str) -> JSONResponse:
        return JSONResponse({**state, "message": message}, status_code=202)

    def start_object(name: str) -> JSONResponse:
        from robotd.navigation.service import NotLocalised, UnknownTarget

        svc = nav()
        if not name.strip():
            raise HTTPException(422, detail="object is empty: say which object, e.g. /goto?object=trash")
        try:
            st = svc.goto_object(name)
        except UnknownTarget as e:
            return _unknown(e)
        except NotLocalised as e:
            raise HTTPException(409, detail=str(e)) from None
        label = (st.get("object") or st.get("class") or name).replace("_", " ")
        if st.get("kind") == "class":
            msg = f"going to the nearest {label}" if svc._best_of_class(st["class"]) else f"no {label} seen yet: searching for one"
        else:
            msg = f"going to {label}"
        return accepted(st, msg)

    def start_pose(x: float, y: float, theta: float | None) -> JSONResponse:
        from robotd.navigation.service import NotLocalised

        for k, v in (("x", x), ("y", y), ("theta", theta)):
            if v is not None and not math.isfinite(v):
                raise HTTPException(422, detail=f"{k} must be a finite number (metres, radians in the map frame)")
        try:
            st = nav().goto_pose(x, y, theta)
        except NotLocalised as e:
            raise HTTPException(409, detail=str(e)) from None
        return accepted(st, f"going to ({x:.2f}, {y:.2f})")

    async def goto(
        object: str | None = Query(None, description="an object name (trash_can#1), a class (trash_can) or a word (trash, bin)", max_length=100),
        x: float | None = Query(None, description="map x (m), instead of an object"),
        y: float | None = Query(None, description="map y (m)"),
        theta: float | None = Query(None, description="final heading (rad), optional"),
    ) -> JSONResponse:
        """Go to an object by name, or to a map pose: 202 with a task id; follow it at GET /api/nav."""
        if object is not None:
            if x is not None or y is not None:
                raise HTTPException(422, detail="give either object=NAME or x=&y=, not both")
            return start_object(object)
        if x is None or y is None:
            raise HTTPException(422, detail="say where: object=NAME (e.g. /goto?object=trash) or x=&y= (metres in the map frame)")
        return start_pose(x, y, theta)

    r.add_api_route("/goto", goto, methods=["POST"], status_code=202, dependencies=[Depends(require_token)],
                    summary="Go to an object (as users type it: /goto?object=trash)")
    r.add_api_route("/api/goto", goto, methods=["POST"], status_code=202, dependencies=[Depends(require_token)],
                    summary="Go to an object or a map pose")

    @r.get("/api/nav")
    async def nav_state() -> dict[str, Any]:
        """The current task: state (planning, driving, recovering, verifying, searching, exploring, succeeded, failed,
        cancelled), reason, path, distance left, and controller metrics."""
        return nav().status()

    @r.post("/api/explore", status_code=202, dependencies=[Depends(require_token)])
    async def explore() -> JSONResponse:
        """Map the room by frontier exploration (and find the objects in it)."""
        from robotd.navigation.service import NotLocalised

        try:
            st = nav().explore()
        except NotLocalised as e:
            raise HTTPException(409, detail=str(e)) from None
        return accepted(st, "exploring")

    @r.post("/api/command", dependencies=[Depends(require_token)])
    async def command(body: CommandText) -> JSONResponse:
        """Plain words from the dashboard's command box: "go to the trash can", "bin", "explore", "stop"."""
        cmd = parse_command(body.text)
        if cmd is None:
            raise HTTPException(422, detail='say what to do, e.g. "go to the trash can", "explore" or "stop"')
        if cmd.kind == "stop":
            wsmod.stop_robot(ctx)
            st = ctx.navigation.status() if ctx.navigation is not None else {"state": "idle"}
            return JSONResponse({**st, "message": "stopped"}, status_code=200)
        if cmd.kind == "explore":
            return await explore()
        return start_object(cmd.target or "")

    return r
