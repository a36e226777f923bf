"""Object-map routes: GET /api/objects, DELETE /api/objects/{name}; the WS ``objects`` message."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException

from robotd.api import ws as wsmod
from robotd.api.auth import require_token


def _objects_message(ctx: Any, last_key: Any) -> tuple[Any, dict[str, Any] | None]:
    topic = ctx.bus.objects
    if topic.latest is None:
        return last_key, None
    return topic.seq, {"type": "objects", "objects": [v.as_json() for v in topic.latest]}


wsmod.register_producer("objects", 1.0, _objects_message)


def router(ctx: Any) -> APIRouter:
    r = APIRouter(tags=["objects"])

    def svc() -> Any:
        if ctx.objects is None:
            raise HTTPException(503, detail="the object map is not running in this configuration (navigation.enabled = false?)")
        return ctx.objects

    @r.get("/api/objects")
    async def objects() -> dict[str, Any]:
        """Every remembered object: name, class, position (map frame, m), last seen, confidence, state (present/missing)."""
        return {"objects": [v.as_json() for v in svc().views()]}

    @r.delete("/api/objects/{name}", dependencies=[Depends(require_token)])
    async def forget(name: str) -> dict[str, Any]:
        """Forget one object (URL-encode '#': /api/objects/trash_can%231)."""
        from robotd.navigation.words import to_instance

        s = svc()
        names = [v.name for v in s.views()]
        classes = sorted({v.cls for v in s.views()})
        exact = to_instance(name, names, classes) or (name if name in names else None)
        if exact is None or not s.forget(exact):
            raise HTTPException(404, detail=f"no remembered object called '{name}'; remembered: {', '.join(names) or 'none'} "
                                "(write '#' as %23 in a URL)")
        return {"forgotten": exact}

    return r
