"""Foxglove's well-known schemas in their JSON form, and robotd messages ⇄ JSON.

Foxglove recognises a channel by its schema *name* (``foxglove.LaserScan`` …)
whatever the message encoding, so JSON-encoded channels with ``jsonschema``
schemas open in its 3D, Image and Raw Message panels with no conversion step,
and need nothing beyond the ``mcap`` package to write. Field names follow
docs.foxglove.dev/docs/sdk/schemas. In JSON, ``bytes`` fields are base64
strings and times are ``{"sec", "nsec"}``.

Where replay needs more than Foxglove's schema holds (a LaserScan has no
range limits or beam timing, a PoseInFrame no velocity), the extra values ride
along as additional properties, declared in the schema; Foxglove ignores them
and shows them in the Raw Messages panel.

Times: a message's ``timestamp`` and MCAP ``log_time`` are ``epoch0 + stamp``
in nanoseconds, where ``stamp`` is the daemon's clock and ``epoch0`` the wall
time at which that clock read zero (written in the file's ``robotd`` metadata),
so Foxglove shows real dates and replay recovers the daemon's stamps exactly.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
from typing import Any

import numpy as np

from robotd import messages as m

# ----------------------------------------------------------------- schema parts

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_VEC2 = {"type": "object", "title": "foxglove.Vector2", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}}
_VEC3 = {
    "type": "object",
    "title": "foxglove.Vector3",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUAT = {
    "type": "object",
    "title": "foxglove.Quaternion",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {k: {"type": "number"} for k in ("r", "g", "b", "a")}}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
# the header every stamped Foxglove message starts with
_STAMPED = {"timestamp": _TIME, "frame_id": {"type": "string"}}


def _obj(title: str, description: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": props}


LASER_SCAN = _obj(
    "foxglove.LaserScan",
    "A single scan from a planar laser range-finder",
    {
        **_STAMPED,
        "pose": _POSE,
        "start_angle": {"type": "number"},
        "end_angle": {"type": "number"},
        "ranges": _NUMBERS,
        "intensities": _NUMBERS,
        # robotd additions, so replay reproduces the Scan exactly
        "range_min": {"type": "number"},
        "range_max": {"type": "number"},
        "time_increment": {"type": "number"},
        "scan_time": {"type": "number"},
    },
)

COMPRESSED_IMAGE = _obj(
    "foxglove.CompressedImage",
    "A compressed image",
    {**_STAMPED, "data": _BYTES, "format": {"type": "string"}, "seq": {"type": "integer"}},
)

CAMERA_CALIBRATION = _obj(
    "foxglove.CameraCalibration",
    "Camera calibration parameters",
    {
        **_STAMPED,
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "distortion_model": {"type": "string"},
        "D": _NUMBERS,
        "K": {**_NUMBERS, "minItems": 9, "maxItems": 9},
        "R": {**_NUMBERS, "minItems": 9, "maxItems": 9},
        "P": {**_NUMBERS, "minItems": 12, "maxItems": 12},
    },
)

_FRAME_TRANSFORM = _obj(
    "foxglove.FrameTransform",
    "A transform between two reference frames in 3D space",
    {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
)
FRAME_TRANSFORMS = _obj(
    "foxglove.FrameTransforms",
    "An array of FrameTransform messages",
    {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
)

POSE_IN_FRAME = _obj(
    "foxglove.PoseInFrame",
    "A timestamped pose for an object or reference frame in 3D space",
    {
        **_STAMPED,
        "pose": _POSE,
        # robotd additions: /odom carries the body twist, /pose the localiser's state
        "child_frame_id": {"type": "string"},
        "twist": {"type": "object", "properties": {"linear": {"type": "number"}, "angular": {"type": "number"}}},
        "yaw_source": {"type": "string"},
        "state": {"type": "string"},
        "covariance": _NUMBERS,
    },
)

GRID = _obj(
    "foxglove.Grid",
    "A 2D grid of data",
    {
        **_STAMPED,
        "pose": _POSE,
        "column_count": {"type": "integer", "minimum": 0},
        "cell_size": _VEC2,
        "row_stride": {"type": "integer", "minimum": 0},
        "cell_stride": {"type": "integer", "minimum": 0},
        "fields": {
            "type": "array",
            "items": _obj(
                "foxglove.PackedElementField",
                "A field present within each element in a byte array of packed elements.",
                {"name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0}, "type": {"type": "integer"}},
            ),
        },
        "data": _BYTES,
        "version": {"type": "integer"},
    },
)

_TEXT = _obj(
    "foxglove.TextPrimitive",
    "A text label",
    {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": {"type": "string"},
    },
)
_SPHERE = _obj("foxglove.SpherePrimitive", "A primitive representing a sphere or ellipsoid", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_ANY_ARRAY = {"type": "array", "items": {"type": "object"}}
_SCENE_ENTITY = _obj(
    "foxglove.SceneEntity",
    "A visual element in a 3D scene. An entity may be composed of multiple primitives which all share the same frame of reference.",
    {
        **_STAMPED,
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": {
            "type": "array",
            "items": _obj("foxglove.KeyValuePair", "A key with its associated value", {"key": {"type": "string"}, "value": {"type": "string"}}),
        },
        "arrows": _ANY_ARRAY,
        "cubes": _ANY_ARRAY,
        "spheres": {"type": "array", "items": _SPHERE},
        "cylinders": _ANY_ARRAY,
        "lines": _ANY_ARRAY,
        "triangles": _ANY_ARRAY,
        "texts": {"type": "array", "items": _TEXT},
        "models": _ANY_ARRAY,
    },
)
SCENE_UPDATE = _obj(
    "foxglove.SceneUpdate",
    "An update to the entities displayed in a 3D scene",
    {
        "deletions": {
            "type": "array",
            "items": _obj(
                "foxglove.SceneEntityDeletion",
                "Command to remove previously published entities",
                {"timestamp": _TIME, "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"}, "id": {"type": "string"}},
            ),
        },
        "entities": {"type": "array", "items": _SCENE_ENTITY},
    },
)

NAV_STATE = {"title": "robotd.NavState", "description": "The navigator's state, as /api/nav reports it", "type": "object"}

# topic → (schema name, JSON schema); the schema name is what Foxglove keys on.
CHANNELS: dict[str, dict[str, Any]] = {
    "/scan": LASER_SCAN,
    "/camera/image/compressed": COMPRESSED_IMAGE,
    "/camera/annotated/compressed": COMPRESSED_IMAGE,
    "/camera/calibration": CAMERA_CALIBRATION,
    "/tf": FRAME_TRANSFORMS,
    "/pose": POSE_IN_FRAME,
    "/odom": POSE_IN_FRAME,
    "/map": GRID,
    "/detections": SCENE_UPDATE,
    "/objects": SCENE_UPDATE,
    "/nav": NAV_STATE,
}


def schema_name(topic: str) -> str:
    return CHANNELS[topic]["title"]


def schema_bytes(topic: str) -> bytes:
    return json.dumps(CHANNELS[topic], separators=(",", ":")).encode()


# ----------------------------------------------------------------- helpers

NUMERIC_INT8 = 2  # foxglove.NumericType


def time_json(t_ns: int) -> dict[str, int]:
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def time_ns(t: dict[str, Any]) -> int:
    return int(t.get("sec", 0)) * 1_000_000_000 + int(t.get("nsec", 0))


def yaw_quat(theta: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)}


def quat_yaw(q: dict[str, Any]) -> float:
    x, y, z = (float(q.get(k, 0.0)) for k in ("x", "y", "z"))
    w = float(q.get("w", 1.0))
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pose_json(p: m.Pose2D, z: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": p.x, "y": p.y, "z": z}, "orientation": yaw_quat(p.theta)}


def pose2d(d: dict[str, Any]) -> m.Pose2D:
    pos = d.get("position", {})
    return m.Pose2D(float(pos.get("x", 0.0)), float(pos.get("y", 0.0)), quat_yaw(d.get("orientation", {})))


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), default=_jsonable, allow_nan=False).encode()


def _jsonable(o: Any) -> Any:
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {f.name: getattr(o, f.name) for f in dataclasses.fields(o)}
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    return str(o)


def _finite(a: np.ndarray) -> list[float]:
    # JSON has no NaN/inf; a non-finite range means "no return" exactly as 0.0 does (Scan.valid).
    a = np.asarray(a, dtype=np.float64)
    a = np.where(np.isfinite(a), a, 0.0)
    return np.round(a, 5).tolist()


# ----------------------------------------------------------------- robotd → JSON


def scan_json(s: m.Scan, t_ns: int) -> dict[str, Any]:
    n = len(s.ranges)
    return {
        "timestamp": time_json(t_ns),
        "frame_id": s.frame_id,
        "pose": pose_json(m.Pose2D()),
        "start_angle": s.angle_min,
        "end_angle": s.angle_min + s.angle_increment * max(0, n - 1),
        "ranges": _finite(s.ranges),
        "intensities": [] if s.intensities is None else _finite(s.intensities),
        "range_min": s.range_min,
        "range_max": s.range_max,
        "time_increment": s.time_increment,
        "scan_time": s.scan_time,
    }


def jpeg_json(jpeg: bytes, t_ns: int, frame_id: str = "camera", seq: int = 0) -> dict[str, Any]:
    return {"timestamp": time_json(t_ns), "frame_id": frame_id, "data": base64.b64encode(jpeg).decode("ascii"), "format": "jpeg", "seq": seq}


def calibration_json(k: m.CameraIntrinsics, t_ns: int, frame_id: str = "camera") -> dict[str, Any]:
    return {
        "timestamp": time_json(t_ns),
        "frame_id": frame_id,
        "width": k.width,
        "height": k.height,
        "distortion_model": "plumb_bob",
        "D": [0.0, 0.0, 0.0, 0.0, 0.0],
        "K": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "P": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }


def transform_json(parent: str, child: str, p: m.Pose2D, t_ns: int, z: float = 0.0, rotation: dict[str, float] | None = None) -> dict[str, Any]:
    return {
        "timestamp": time_json(t_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": p.x, "y": p.y, "z": z},
        "rotation": rotation or yaw_quat(p.theta),
    }


# The camera frame follows the optical convention Foxglove's Image panel projects with
# (z forward, x right, y down): base_link (x fwd, y left, z up) → optical is this rotation.
OPTICAL_ROTATION = {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}


def static_transforms(robot: Any, t_ns: int) -> dict[str, Any]:
    """base_link → laser and base_link → camera from the robot geometry in the config."""
    laser = m.Pose2D(robot.lidar_x, robot.lidar_y, robot.lidar_yaw)
    cam = m.Pose2D(robot.camera_x, robot.camera_y, 0.0)
    return {
        "transforms": [
            transform_json("base_link", "laser", laser, t_ns, z=0.17),
            transform_json("base_link", "camera", cam, t_ns, z=robot.camera_z, rotation=OPTICAL_ROTATION),
        ]
    }


def odom_json(o: m.Odometry, t_ns: int) -> dict[str, Any]:
    return {
        "timestamp": time_json(t_ns),
        "frame_id": o.frame_id,
        "child_frame_id": o.child_frame_id,
        "pose": pose_json(o.pose),
        "twist": {"linear": o.twist.linear, "angular": o.twist.angular},
        "yaw_source": o.yaw_source,
    }


def pose_estimate_json(p: m.PoseEstimate, t_ns: int) -> dict[str, Any]:
    return {
        "timestamp": time_json(t_ns),
        "frame_id": "map",
        "child_frame_id": "base_link",
        "pose": pose_json(p.pose),
        "state": p.state,
        "covariance": list(p.covariance),
    }


def grid_json(g: m.OccupancyGrid, t_ns: int) -> dict[str, Any]:
    data = np.ascontiguousarray(g.data, dtype=np.int8)
    return {
        "timestamp": time_json(t_ns),
        "frame_id": "map",
        "pose": pose_json(g.origin),
        "column_count": g.width,
        "cell_size": {"x": g.resolution, "y": g.resolution},
        "row_stride": g.width,
        "cell_stride": 1,
        "fields": [{"name": "occupancy", "offset": 0, "type": NUMERIC_INT8}],
        "data": base64.b64encode(data.tobytes()).decode("ascii"),
        "version": g.version,
    }


_WHITE = {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}
_ORANGE = {"r": 1.0, "g": 0.55, "b": 0.0, "a": 0.9}
_GREEN = {"r": 0.2, "g": 0.85, "b": 0.3, "a": 0.9}
_GREY = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.6}


def _entity(eid: str, t_ns: int, x: float, y: float, label: str, color: dict[str, float], lifetime_s: float, meta: dict[str, Any]) -> dict[str, Any]:
    at = pose_json(m.Pose2D(x, y, 0.0), z=0.1)
    above = pose_json(m.Pose2D(x, y, 0.0), z=0.35)
    life = max(0.0, lifetime_s)
    return {
        "timestamp": time_json(t_ns),
        "frame_id": "map",
        "id": eid,
        "lifetime": {"sec": int(life), "nsec": int(round((life - int(life)) * 1e9))},
        "frame_locked": False,
        "metadata": [{"key": str(k), "value": str(v)} for k, v in meta.items()],
        "arrows": [],
        "cubes": [],
        "spheres": [{"pose": at, "size": {"x": 0.15, "y": 0.15, "z": 0.15}, "color": color}],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [{"pose": above, "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _WHITE, "text": label}],
        "models": [],
    }


def detections_json(d: m.Detections, t_ns: int, lifetime_s: float = 1.0) -> dict[str, Any]:
    """Detections placed in the map (those the lidar ranged); they fade after ``lifetime_s``."""
    entities = []
    for i, det in enumerate(d.items):
        if det.map_position is None:
            continue
        x, y = det.map_position
        meta = {"class": det.class_name, "score": round(det.score, 3), "bearing": round(det.bearing, 4), "distance": det.distance, "frame_seq": d.frame_seq}
        entities.append(_entity(f"detection/{d.frame_seq}/{i}", t_ns, x, y, f"{det.class_name} {det.score:.2f}", _ORANGE, lifetime_s, meta))
    return {"deletions": [], "entities": entities}


def _field(o: Any, *names: str) -> Any:
    for n in names:
        if isinstance(o, dict) and n in o:
            return o[n]
        if hasattr(o, n):
            return getattr(o, n)
    return None


def _position(o: Any) -> tuple[float, float] | None:
    x, y = _field(o, "x"), _field(o, "y")
    if x is not None and y is not None:
        return float(x), float(y)
    p = _field(o, "position", "map_position", "pose", "xy")
    if p is None:
        return None
    if isinstance(p, m.Pose2D):
        return p.x, p.y
    if isinstance(p, dict):
        return (float(p["x"]), float(p["y"])) if "x" in p and "y" in p else None
    try:
        return float(p[0]), float(p[1])
    except (TypeError, IndexError, ValueError):
        return None


def _object_items(value: Any) -> list[Any]:
    inner = _field(value, "objects", "items")
    if inner is not None and not callable(inner):
        value = inner
    if isinstance(value, dict):
        return list(value.values())
    try:
        return list(value)
    except TypeError:
        return []


def objects_json(value: Any, t_ns: int) -> dict[str, Any]:
    """The object map as persistent labelled entities; the scene is replaced wholesale each time.

    The semantic service's object type is duck-typed here (name/class_name/label and
    x, y or position) so this keeps working while that service evolves.
    """
    entities = []
    for i, o in enumerate(_object_items(value)):
        pos = _position(o)
        if pos is None:
            continue
        name = str(_field(o, "name", "class_name", "label") or f"object {i}")
        oid = str(_field(o, "id", "uid") or f"{name}/{i}")
        meta = {}
        for k in ("cls", "class_name", "state", "confidence", "score", "sightings", "observations"):
            v = _field(o, k)
            if v is not None and not callable(v):
                meta[k] = v
        missing = meta.get("state") == "missing"
        label = f"{name} (missing)" if missing else name
        entities.append(_entity(f"object/{oid}", t_ns, pos[0], pos[1], label, _GREY if missing else _GREEN, 0.0, meta))
    return {"deletions": [{"timestamp": time_json(t_ns), "type": 1, "id": ""}], "entities": entities}


def nav_json(value: Any) -> Any:
    if isinstance(value, dict):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    for attr in ("as_json", "to_json", "as_dict", "model_dump"):
        fn = getattr(value, attr, None)
        if callable(fn):
            return fn()
    return {"state": str(value)}


# ----------------------------------------------------------------- JSON → robotd (replay)


def scan_from_json(d: dict[str, Any], stamp: float) -> m.Scan:
    ranges = np.asarray(d.get("ranges", []), dtype=np.float32)
    n = len(ranges)
    start, end = float(d.get("start_angle", 0.0)), float(d.get("end_angle", 0.0))
    inc = (end - start) / (n - 1) if n > 1 else 0.0
    intens = d.get("intensities") or None
    return m.Scan(
        stamp=stamp,
        ranges=ranges,
        angle_min=start,
        angle_increment=inc,
        range_min=float(d.get("range_min", 0.0)),
        range_max=float(d.get("range_max", float(np.max(ranges)) if n else 0.0)),
        time_increment=float(d.get("time_increment", 0.0)),
        scan_time=float(d.get("scan_time", 0.0)),
        intensities=None if intens is None else np.asarray(intens, dtype=np.float32),
        frame_id=str(d.get("frame_id", "laser")),
    )


def odom_from_json(d: dict[str, Any], stamp: float) -> m.Odometry:
    tw = d.get("twist") or {}
    ys = d.get("yaw_source", "wheels")
    return m.Odometry(
        stamp=stamp,
        pose=pose2d(d.get("pose", {})),
        twist=m.Twist(float(tw.get("linear", 0.0)), float(tw.get("angular", 0.0))),
        yaw_source=ys if ys in ("wheels", "imu") else "wheels",
        frame_id=str(d.get("frame_id", "odom")),
        child_frame_id=str(d.get("child_frame_id", "base_link")),
    )


def intrinsics_from_json(d: dict[str, Any]) -> m.CameraIntrinsics:
    k = d["K"]
    return m.CameraIntrinsics(int(d["width"]), int(d["height"]), float(k[0]), float(k[4]), float(k[2]), float(k[5]))


def jpeg_from_json(d: dict[str, Any]) -> bytes:
    return base64.b64decode(d["data"])
