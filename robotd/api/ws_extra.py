"""Fallback WS producers the dashboard needs when no service provides them.

``map``: the occupancy grid from ``bus.map``, at most 1 Hz and only when its
version changed, as a trinary ROS-map PNG (top row = highest y; 0 occupied,
254 free, 205 unknown) in base64 with its resolution and origin. The PNG is
encoded once per grid version and shared by every client. This module is
imported before the route modules, so a service that registers its own
``map`` producer (robotd.api.routes_map) replaces this one.
"""

from __future__ import annotations

import base64
from typing import Any

import cv2
import numpy as np

from robotd.api.ws import register_producer

_cache: dict[str, Any] = {"key": None, "msg": None}


def _pixels(data: np.ndarray) -> np.ndarray:
    # the same thresholds as map_server's trinary mode (robotd.mapping.map_files)
    px = np.full(data.shape, 205, np.uint8)
    px[(data >= 0) & (data < 19.6)] = 254
    px[data > 65] = 0
    return px[::-1]


def map_message(ctx: Any, last_key: Any) -> tuple[Any, dict[str, Any] | None]:
    grid = ctx.bus.map.latest
    if grid is None:
        return last_key, None
    key = (grid.version, grid.data.shape, grid.stamp)
    if key == last_key:
        return key, None
    if _cache["key"] != key:
        ok, png = cv2.imencode(".png", _pixels(grid.data), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            return last_key, None
        _cache["key"] = key
        _cache["msg"] = {
            "type": "map",
            "version": grid.version,
            "stamp": round(grid.stamp, 3),
            "width": grid.width,
            "height": grid.height,
            "resolution": grid.resolution,
            "origin": {"x": round(grid.origin.x, 4), "y": round(grid.origin.y, 4), "theta": round(grid.origin.theta, 5)},
            "png_b64": base64.b64encode(png.tobytes()).decode("ascii"),
        }
    return key, _cache["msg"]


register_producer("map", 1.0, map_message)
