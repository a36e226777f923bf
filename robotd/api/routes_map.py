"""Map routes: GET /api/map, POST /api/map/save, GET /api/maps, POST /api/map/load, POST /api/map/new.

``GET /api/map`` returns the current occupancy grid as a trinary PNG in ROS
map_server pixel semantics (0 occupied, 254 free, 205 unknown; top row = the
highest y) with its geometry in headers — ``X-Map-Resolution`` (m/pixel),
``X-Map-Origin`` (``x,y,theta`` of the lower-left pixel's outer corner, map
frame), ``X-Map-Version``, ``X-Map-Width``/``X-Map-Height`` — or, with
``?format=json``, a JSON object with the same fields and the PNG in base64
(``png_b64``). The WS ``map`` message (at most 1 Hz, only on change) is the
JSON form.
"""

from __future__ import annotations

import asyncio
import base64
from typing import Any, Literal

import cv2
from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import Response

from robotd.api import ws as wsmod
from robotd.api.auth import require_token
from robotd.mapping import map_files

_cache: dict[str, Any] = {"key": None, "png": None}


def _png(grid: Any) -> bytes:
    key = (grid.version, grid.data.shape, grid.stamp)
    if _cache["key"] != key:
        ok, buf = cv2.imencode(".png", map_files.occupancy_to_pixels(grid.data), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise HTTPException(500, detail="could not encode the map as PNG")
        _cache["key"], _cache["png"] = key, buf.tobytes()
    return _cache["png"]


def _meta(grid: Any) -> dict[str, Any]:
    return {
        "version": grid.version,
        "stamp": round(grid.stamp, 3),
        "width": grid.width,
        "height": grid.height,
        "resolution": grid.resolution,
        "origin": {"x": round(grid.origin.x, 4), "y": round(grid.origin.y, 4), "theta": round(grid.origin.theta, 5)},
    }


def _map_message(ctx: Any, last_key: Any) -> tuple[Any, dict[str, Any] | None]:
    grid = ctx.bus.map.latest
    if grid is None:
        return last_key, None
    key = (grid.version, grid.data.shape, grid.stamp)
    if key == last_key:
        return key, None
    return key, {"type": "map", **_meta(grid), "png_b64": base64.b64encode(_png(grid)).decode("ascii")}


wsmod.register_producer("map", 1.0, _map_message)


def router(ctx: Any) -> APIRouter:
    r = APIRouter(tags=["map"])

    def svc() -> Any:
        if getattr(ctx, "mapping", None) is None:
            raise HTTPException(503, detail="the mapper is not running in this configuration (mapping.enabled = false?)")
        return ctx.mapping

    async def call(fn: Any, *args: Any) -> Any:
        try:
            return await asyncio.to_thread(fn, *args)
        except KeyError as e:
            raise HTTPException(404, detail=str(e.args[0]) if e.args else "no such map") from None
        except map_files.MapFileError as e:
            raise HTTPException(422, detail=f"the saved map is damaged and cannot be used: {e}") from None
        except ValueError as e:
            raise HTTPException(400, detail=str(e)) from None

    @r.get("/api/map", response_model=None)
    async def get_map(format: Literal["png", "json"] = Query("png", description="png (geometry in X-Map-* headers) or json (PNG in base64)")) -> Any:
        """The current occupancy grid (trinary PNG, ROS map_server pixel values; see the module docs)."""
        grid = ctx.bus.map.latest
        if grid is None:
            if getattr(ctx, "mapping", None) is not None:
                grid = await asyncio.to_thread(ctx.mapping.current_grid)
            if grid is None:
                raise HTTPException(404, detail="no map yet: the mapper publishes one after the first scans (drive around a little)")
        png = await asyncio.to_thread(_png, grid)
        meta = _meta(grid)
        if format == "json":
            return {**meta, "png_b64": base64.b64encode(png).decode("ascii")}
        o = meta["origin"]
        headers = {
            "X-Map-Resolution": str(grid.resolution),
            "X-Map-Origin": f"{o['x']},{o['y']},{o['theta']}",
            "X-Map-Version": str(grid.version),
            "X-Map-Width": str(grid.width),
            "X-Map-Height": str(grid.height),
            "Cache-Control": "no-store",
        }
        return Response(png, media_type="image/png", headers=headers)

    @r.get("/api/maps")
    async def list_maps() -> dict[str, Any]:
        """Saved maps (in <data_dir>/maps): name, size, resolution, origin, whether mapping can resume on it."""
        return {"maps": await call(svc().list_maps), "current": svc().map_name, "mode": svc().mode}

    @r.post("/api/map/save", dependencies=[Depends(require_token)])
    async def save(name: str = Query(..., description="1-64 letters, digits, '_' or '-'")) -> dict[str, Any]:
        """Save the current map as <data_dir>/maps/<name>/map.yaml + map.pgm (+ graph.npz), atomically."""
        return await call(svc().save_map, name)

    @r.post("/api/map/load", dependencies=[Depends(require_token)])
    async def load(
        name: str = Query(..., description="a saved map's name (GET /api/maps)"),
        mode: Literal["localise", "resume"] = Query("localise", description="localise: track on the map, do not change it; resume: keep mapping on top of it"),
    ) -> dict[str, Any]:
        """Load a saved map and localise on it (starting from the pose saved with it)."""
        return await call(svc().load_map, name, mode)

    @r.post("/api/map/new", dependencies=[Depends(require_token)])
    async def new() -> dict[str, Any]:
        """Forget the current map and start a new one from here."""
        return await call(svc().new_map)

    return r
