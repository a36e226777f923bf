"""The perception service on a bus: a frame in, detections (with a lidar distance) and an annotated frame out."""

from __future__ import annotations

import asyncio
import math

import cv2
import numpy as np
import pytest

pytest.importorskip("onnx")

from robotd.bus import Bus  # noqa: E402
from robotd.clock import Clock  # noqa: E402
from robotd.config import load_config  # noqa: E402
from robotd.messages import CameraIntrinsics, Frame, Odometry, Pose2D, PoseEstimate, Scan  # noqa: E402
from robotd.perception.recogniser import ModelInfo  # noqa: E402
from robotd.perception.service import PerceptionService, detections_json  # noqa: E402
from test_perception_localiser import _h, _texture  # noqa: E402
from test_perception_recogniser import CLASSES, _tiny_model  # noqa: E402


def _setup(tmp_path):
    model = tmp_path / "m" / "model.onnx"
    model.parent.mkdir()
    _tiny_model(model, ModelInfo(CLASSES, (16, 16), (0.5, 0.5, 0.5), (0.5, 0.5, 0.5), {}))
    tdir = model.parent / "templates" / "trash_can"
    tdir.mkdir(parents=True)
    tpl = _texture(7)
    cv2.imwrite(str(tdir / "front.png"), tpl)
    return model, tpl


def _frame_with(tpl) -> np.ndarray:
    # a green scene (the tiny model's "trash_can" colour) with the template pasted at x 240..384
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[:] = (40, 200, 40)
    frame += np.random.default_rng(0).integers(0, 30, frame.shape, dtype=np.uint8)
    h = _h(0, 0.9, 240, 150)
    warped = cv2.warpPerspective(tpl, h, (640, 480))
    mask = cv2.warpPerspective(np.full(tpl.shape[:2], 255, np.uint8), h, (640, 480)) > 0
    frame[mask] = warped[mask]
    return frame


def _scan_with_object_at(intr: CameraIntrinsics, cfg, box_cols: tuple[float, float], dist: float) -> Scan:
    """Wall at 3 m, and a flat object at ``dist`` (from the camera) over the box's columns."""
    ranges = np.full(360, 3.0, np.float32)
    b0, b1 = intr.bearing(box_cols[1]), intr.bearing(box_cols[0])
    for i in range(360):
        a = math.radians(i)
        a = a - 2 * math.pi if a > math.pi else a
        # the ray from the laser hits the plane x = camera_x + dist (base_link), if in the box's sector
        x = cfg.robot.camera_x + dist
        t = (x - cfg.robot.lidar_x) / math.cos(a) if math.cos(a) > 0.1 else None
        if t is None:
            continue
        y = t * math.sin(a)
        if b0 <= math.atan2(y, x - cfg.robot.camera_x) <= b1:
            ranges[i] = t
    return Scan(0.0, ranges)


async def test_service_publishes_detections_and_annotated_frames(tmp_path):
    model, tpl = _setup(tmp_path)
    cfg = load_config(overrides={"perception": {"model": str(model)}}, env={})
    bus = Bus()
    svc = PerceptionService(bus, cfg, Clock())
    assert svc.status["enabled"], svc.status
    intr = svc.intrinsics
    bus.pose.publish(PoseEstimate(0.0, Pose2D(1.0, 2.0, math.pi / 2)))
    bus.odom.publish(Odometry(0.0, Pose2D()))
    task = asyncio.create_task(svc.run())
    await asyncio.sleep(0.05)
    bus.scan.publish(_scan_with_object_at(intr, cfg, (240, 240 + 0.9 * 160), 1.2))
    await asyncio.sleep(0.05)
    frame = _frame_with(tpl)
    bus.frame.publish(Frame(0.0, frame, seq=1))
    _, dets = await bus.detections.wait_newer(0, timeout=20)
    task.cancel()
    cans = [d for d in dets.items if d.class_name == "trash_can"]
    assert len(cans) == 1
    d = cans[0]
    assert abs(d.box[0] - 240) < 8 and abs(d.box[2] - (240 + 0.9 * 159)) < 8
    expected = math.hypot(cfg.robot.camera_x + 1.2, 0.0)
    assert d.distance is not None and abs(d.distance - expected) < 0.1
    # map: robot at (1, 2) facing +y, so an object ahead lies at larger y
    assert d.map_position is not None and d.map_position[1] > 3.0 and abs(d.map_position[0] - 1.0) < 0.3
    ann = bus.annotated.latest
    assert ann is not None and ann.seq == 1 and not np.array_equal(ann.image, frame)  # boxes drawn
    msg = detections_json(dets)
    assert msg["type"] == "detections" and msg["detections"][0]["class"] == "trash_can"
    assert set(msg["detections"][0]) >= {"class", "score", "box", "distance", "map_position"}
    assert svc.status["frames_processed"] == 1


async def test_service_without_model_passes_frames_through(tmp_path):
    cfg = load_config(overrides={"perception": {"model": str(tmp_path / "missing.onnx")}}, env={})
    bus = Bus()
    svc = PerceptionService(bus, cfg, Clock())
    assert svc.status["enabled"] is False and "missing.onnx" in svc.status["reason"]
    task = asyncio.create_task(svc.run())
    await asyncio.sleep(0.01)
    f = Frame(0.0, np.zeros((48, 64, 3), np.uint8), seq=5)
    bus.frame.publish(f)
    _, out = await bus.annotated.wait_newer(0, timeout=5)
    task.cancel()
    assert out is f
