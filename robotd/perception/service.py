"""The perception service: newest frame → detections (bus.detections) + annotated video (bus.annotated).

The event loop never computes: each frame goes through ``PerceptionPipeline``
in a worker thread. While that runs, newer frames overwrite each other on the
latest-value topic, so a slow detector skips frames instead of queueing them
(``frames_dropped`` counts them). Without a usable model or template folder
the service says why (log + ``status``) and passes the raw frames through as
the annotated video, so the dashboard still shows the camera.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import deque
from typing import Any

import numpy as np

from robotd.bus import Bus
from robotd.clock import Clock
from robotd.config import Config
from robotd.messages import CameraIntrinsics, Detections, Frame, Pose2D, PoseEstimate, Scan
from robotd.perception.localiser import TemplateError
from robotd.perception.pipeline import PerceptionPipeline, annotate
from robotd.perception.ranging import Mounts, PoseHistory
from robotd.perception.recogniser import ModelError

log = logging.getLogger("robotd.perception")


def intrinsics_from_config(cfg: Config) -> CameraIntrinsics:
    """The camera's pinhole model: a calibration file (OpenCV YAML/JSON ``camera_matrix``) or the FOV."""
    cam = cfg.camera
    if cam.calibration:
        path = cfg.resolve(cam.calibration)
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(path.read_text())
                k = np.array(data["camera_matrix"], dtype=float).reshape(3, 3)
            else:
                import cv2

                fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
                k = fs.getNode("camera_matrix").mat()
                fs.release()
            return CameraIntrinsics(cam.width, cam.height, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
        except Exception as e:
            log.warning("camera calibration %s unusable (%s); using the configured field of view", path, e)
    return CameraIntrinsics.from_fov(cam.width, cam.height, cam.hfov_deg, cam.vfov_deg)


class PerceptionService:
    def __init__(self, bus: Bus, cfg: Config, clock: Clock, intrinsics: CameraIntrinsics | None = None) -> None:
        self.bus, self.cfg, self.clock = bus, cfg, clock
        self.intrinsics = intrinsics or intrinsics_from_config(cfg)
        self.mounts = Mounts.from_config(cfg.robot)
        self.odom = PoseHistory(horizon=3.0)
        self.scans: deque[Scan] = deque(maxlen=8)
        self.pipeline: PerceptionPipeline | None = None
        self._latency: deque[float] = deque(maxlen=100)
        self._done: deque[float] = deque(maxlen=30)  # wall times of finished frames, for fps
        self.status: dict[str, Any] = {"enabled": False, "reason": "starting"}
        model = cfg.resolve(cfg.perception.model)
        templates = cfg.resolve(cfg.perception.templates) if cfg.perception.templates else model.parent / "templates"
        self.model_path, self.templates_path = model, templates
        try:
            self.pipeline = PerceptionPipeline(model, templates, self.intrinsics, self.mounts, threads=cfg.perception.threads)
        except (ModelError, TemplateError) as e:
            log.error("perception disabled: %s", e)
            self.status = {"enabled": False, "reason": str(e), "model": str(model), "templates": str(templates)}
        else:
            self.status = {
                "enabled": True, "reason": None, "model": str(model), "templates": str(templates),
                "classes": list(self.pipeline.recogniser.classes),
                "template_classes": {c: len(v) for c, v in self.pipeline.localiser.templates.items()},
                "features": self.pipeline.localiser.extractor.name,
                "fps": 0.0, "latency_ms": None, "frames_processed": 0, "frames_dropped": 0,
            }
            log.info("perception: %s, templates %s (%s)", model, templates,
                     ", ".join(f"{c}×{n}" for c, n in self.status["template_classes"].items()))

    @property
    def enabled(self) -> bool:
        return self.pipeline is not None

    # ------------------------------------------------------------------ inputs

    async def _follow_odom(self) -> None:
        async for o in self.bus.odom.subscribe():
            self.odom.add(o.stamp, o.pose)

    async def _follow_scans(self) -> None:
        async for s in self.bus.scan.subscribe():
            self.scans.append(s)

    def _scan_for(self, stamp: float) -> Scan | None:
        """The scan whose middle is nearest the frame's time (de-skew covers the rest)."""
        if not self.scans:
            return None
        return min(self.scans, key=lambda s: abs(s.stamp + 0.5 * s.scan_time - stamp))

    def _map_pose_at(self, stamp: float) -> Pose2D | None:
        """base_link in map at the frame's time: the latest pose estimate moved on by odometry."""
        est: PoseEstimate | None = self.bus.pose.latest
        if est is None:
            return None
        rel = self.odom.relative(est.stamp, stamp) if len(self.odom) >= 2 else None
        return est.pose.compose(rel) if rel is not None else est.pose

    # ------------------------------------------------------------------ loop

    async def run(self) -> None:
        if self.pipeline is None:
            async for frame in self.bus.frame.subscribe():
                self.bus.annotated.publish(frame)
        followers = [asyncio.create_task(self._follow_odom()), asyncio.create_task(self._follow_scans())]
        try:
            seq = self.bus.frame.seq - 1 if self.bus.frame.latest is not None else self.bus.frame.seq
            while True:
                new_seq, frame = await self.bus.frame.wait_newer(seq)
                if seq > 0 and new_seq - seq > 1:
                    self.status["frames_dropped"] += new_seq - seq - 1
                seq = new_seq
                await self._process(frame)
        finally:
            for t in followers:
                t.cancel()
            self.pipeline.close()

    async def _process(self, frame: Frame) -> None:
        assert self.pipeline is not None
        scan = self._scan_for(frame.stamp)
        map_pose = self._map_pose_at(frame.stamp)
        odom = self.odom if len(self.odom) >= 2 else None
        t0 = time.perf_counter()
        res = await asyncio.to_thread(self.pipeline.process, frame.image, scan, frame.stamp, odom, map_pose)
        image = await asyncio.to_thread(annotate, frame.image, res.detections)
        wall = time.perf_counter()
        latency = wall - t0
        self._latency.append(res.timings["total"])
        self._done.append(wall)
        dets = Detections(frame.stamp, frame.seq, tuple(res.detections), map_pose or Pose2D(), latency,
                          tuple((c, round(p, 4)) for c, p in res.probabilities.items()))
        self.bus.detections.publish(dets)
        self.bus.annotated.publish(Frame(frame.stamp, image, frame.seq, frame.frame_id))
        st = self.status
        st["frames_processed"] += 1
        if len(self._done) >= 2:
            st["fps"] = round((len(self._done) - 1) / max(1e-6, self._done[-1] - self._done[0]), 1)
        lat = np.sort(np.array(self._latency)) * 1e3
        st["latency_ms"] = {"p50": round(float(lat[len(lat) // 2]), 1), "p95": round(float(lat[int(0.95 * (len(lat) - 1))]), 1)}


def detections_json(d: Detections) -> dict[str, Any]:
    """The WebSocket ``detections`` message."""
    def rnd(v: float | None, n: int = 3) -> float | None:
        return None if v is None else round(float(v), n)

    return {
        "type": "detections",
        "stamp": rnd(d.stamp),
        "frame_seq": d.frame_seq,
        "latency_ms": rnd(d.latency * 1e3, 1),
        "robot_pose": {"x": rnd(d.robot_pose.x), "y": rnd(d.robot_pose.y), "theta": rnd(d.robot_pose.theta)},
        "classes_present": {c: p for c, p in d.classes_present},
        "detections": [
            {
                "class": x.class_name,
                "score": rnd(x.score),
                "box": [round(v, 1) for v in x.box],
                "bearing": rnd(x.bearing),
                "distance": rnd(x.distance),
                "map_position": None if x.map_position is None else [rnd(x.map_position[0]), rnd(x.map_position[1])],
            }
            for x in d.items
        ],
    }
