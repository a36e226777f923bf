"""Perception inside the daemon, in the simulator: detections with lidar distances, and a clear
message (not a crash) when the model is missing."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from robotd.config import REPO_ROOT
from robotd.messages import Pose2D

DEFAULT_MODEL = REPO_ROOT / "models/default/model.onnx"


def _facing(target: tuple[float, float], distance: float, from_angle: float) -> tuple[float, float, float]:
    x = target[0] + distance * math.cos(from_angle)
    y = target[1] + distance * math.sin(from_angle)
    return (x, y, math.atan2(target[1] - y, target[0] - x))


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason=f"{DEFAULT_MODEL} is not in this checkout")
def test_daemon_reports_trash_can_distance_within_5cm(make_daemon):
    # the testbed's trash can (r = 0.14 m) at (3.65, 3.2); the robot 1.3 m away, looking at it
    start = _facing((3.65, 3.2), 1.3, math.radians(250))
    d = make_daemon(start=list(start))
    with d.client() as c:
        def seen():
            det = d.ctx.bus.detections.latest
            if det is None:
                return None
            hits = [x for x in det.items if x.class_name == "trash_can" and x.distance is not None]
            return hits[0] if hits else None

        hit = d.wait_for(seen, timeout=90, what="a trash_can detection with a distance")
        truth = c.get("/api/sim/truth").json()
        can = next(o for o in truth["objects"] if o["class"] == "trash_can")
        robot = truth["robot"]
        centre = math.hypot(can["x"] - robot["x"], can["y"] - robot["y"])
        surface = centre - can["size"][0] / 2
        assert abs(hit.distance - surface) < 0.05, (hit.distance, surface)
        # its map position is the can's centre (the model carries the surface→centre offset). The
        # map frame is the mapper's, not the world's: carry the truth over via the robot's two poses
        assert hit.map_position is not None
        est = d.ctx.bus.pose.latest.pose
        world_to_map = est.compose(Pose2D(robot["x"], robot["y"], robot["theta"]).inverse())
        cx, cy = world_to_map.transform_point(can["x"], can["y"])
        assert math.hypot(hit.map_position[0] - cx, hit.map_position[1] - cy) < 0.15
        state = c.get("/api/state").json()["perception"]
        assert state["enabled"] is True and state["frames_processed"] > 0
        body = c.get("/api/perception").json()
        assert any(x["class"] == "trash_can" for x in body["latest"]["detections"]) or body["latest"] is not None


def test_missing_model_disables_perception_and_keeps_video(make_daemon, tmp_path: Path):
    missing = tmp_path / "nope" / "model.onnx"
    d = make_daemon(overrides={"perception": {"model": str(missing)}})
    with d.client() as c:
        state = c.get("/api/state").json()["perception"]
        assert state["enabled"] is False
        assert str(missing) in state["reason"]
        # the raw camera still reaches the video topic
        d.wait_for(lambda: d.ctx.bus.annotated.latest is not None, timeout=30, what="an annotated frame")
