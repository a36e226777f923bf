"""The robot's camera: Picamera2 when it is importable, else OpenCV ``VideoCapture``.

On Raspberry Pi OS the camera is on the libcamera stack, where ``/dev/video0``
is not the camera: Picamera2 (a system package there) is the way in. Anywhere
else (a USB webcam, a laptop, a video file for tests) OpenCV reads it.
Frames are BGR uint8 at ``camera.width × camera.height``; a frame of another
size is resized so the intrinsics stay true. Intrinsics come from the field of
view in the config (Pi Camera v2 by default) or an OpenCV calibration file.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.serial_link import Backoff, HealthTracker, Latest
from robotd.clock import Clock
from robotd.config import CameraConfig
from robotd.messages import CameraIntrinsics, DeviceHealth, Frame

log = logging.getLogger("robotd.drivers.camera")


def picamera2_available() -> bool:
    try:
        import picamera2  # noqa: F401
    except Exception:  # ImportError, or a broken libcamera install raising anything
        return False
    return True


def load_calibration(path: str | Path, width: int, height: int) -> CameraIntrinsics:
    """Intrinsics from an OpenCV calibration file (YAML/XML via FileStorage, or JSON).

    Accepts ``camera_matrix`` (or ``K``) as a 3×3 matrix, with the calibrated
    ``image_width``/``image_height`` if present; the matrix is scaled to the
    configured resolution when they differ. Raises ``ValueError`` with the file
    name when the file has no usable matrix.
    """
    p = Path(path)
    if not p.exists():
        raise ValueError(f"camera calibration file {p} does not exist")
    k: np.ndarray | None = None
    size: tuple[int, int] | None = None
    if p.suffix.lower() == ".json":
        data = json.loads(p.read_text())
        m = data.get("camera_matrix", data.get("K"))
        if isinstance(m, dict) and "data" in m:
            m = m["data"]
        if m is not None:
            k = np.asarray(m, dtype=np.float64).reshape(3, 3)
        elif all(key in data for key in ("fx", "fy", "cx", "cy")):
            k = np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]], np.float64)
        if "image_width" in data and "image_height" in data:
            size = (int(data["image_width"]), int(data["image_height"]))
    else:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        try:
            for name in ("camera_matrix", "K", "cameraMatrix"):
                node = fs.getNode(name)
                if not node.empty():
                    mat = node.mat()
                    if mat is None and node.isMap():  # ROS camera_info YAML: {rows, cols, data}
                        mat = np.asarray(node.getNode("data").mat()).reshape(3, 3)
                    k = np.asarray(mat, np.float64).reshape(3, 3)
                    break
            w, h = fs.getNode("image_width"), fs.getNode("image_height")
            if not w.empty() and not h.empty():
                size = (int(w.real()), int(h.real()))
        finally:
            fs.release()
    if k is None or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"camera calibration file {p} has no usable camera_matrix")
    sx = width / size[0] if size else 1.0
    sy = height / size[1] if size else 1.0
    return CameraIntrinsics(width, height, k[0, 0] * sx, k[1, 1] * sy, k[0, 2] * sx, k[1, 2] * sy)


class _OpenCVSource:
    def __init__(self, cfg: CameraConfig) -> None:
        dev: Any = int(cfg.device) if cfg.device.isdigit() else cfg.device
        self.cap = cv2.VideoCapture(dev)
        if not self.cap.isOpened():
            self.cap.release()
            raise OSError(f"OpenCV could not open camera {cfg.device!r}")
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        self.cap.set(cv2.CAP_PROP_FPS, cfg.fps)
        self.name = f"OpenCV {cfg.device}"

    def read(self) -> np.ndarray:
        ok, img = self.cap.read()
        if not ok or img is None:
            raise OSError("no frame from the camera (unplugged, or the end of a video file)")
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return img

    def close(self) -> None:
        self.cap.release()


class _Picamera2Source:
    def __init__(self, cfg: CameraConfig) -> None:
        from picamera2 import Picamera2

        self.cam = Picamera2()
        # "RGB888" is laid out B, G, R in memory: already OpenCV's order.
        conf = self.cam.create_video_configuration(
            main={"size": (cfg.width, cfg.height), "format": "RGB888"},
            controls={"FrameRate": float(cfg.fps)},
        )
        self.cam.configure(conf)
        self.cam.start()
        self.name = "Picamera2"

    def read(self) -> np.ndarray:
        return self.cam.capture_array("main")

    def close(self) -> None:
        try:
            self.cam.stop()
        finally:
            self.cam.close()


class RobotCamera:
    """``drivers.base.Camera``: a capture thread publishing the newest frame."""

    name = "camera"

    def __init__(self, cfg: CameraConfig, clock: Clock) -> None:
        self.cfg = cfg
        self.clock = clock
        self.intrinsics = CameraIntrinsics.from_fov(cfg.width, cfg.height, cfg.hfov_deg, cfg.vfov_deg)
        self._calibration_error: str | None = None
        if cfg.calibration:
            try:
                self.intrinsics = load_calibration(cfg.calibration, cfg.width, cfg.height)
            except (ValueError, OSError, cv2.error) as e:
                # Keep running on the FOV intrinsics, but say so where the user will look.
                self._calibration_error = str(e)
                log.warning("%s; using the configured field of view instead", e)
        self.backend = self._choose_backend()
        self._health = HealthTracker(self.name, f"{self.backend}:{cfg.device}", clock, log)
        self._latest: Latest[Frame] = Latest()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_captured = 0

    def _choose_backend(self) -> str:
        if self.cfg.backend != "auto":
            return self.cfg.backend
        return "picamera2" if picamera2_available() else "opencv"

    async def start(self) -> None:
        self._latest.bind(asyncio.get_running_loop())
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="camera", daemon=True)
        self._thread.start()

    async def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 3.0)
        self._thread = None
        self._latest.close()

    def health(self) -> DeviceHealth:
        return self._health.snapshot()

    async def frames(self):  # type: ignore[override]
        async for f in self._latest.stream():
            yield f

    def _open(self):
        if self.backend == "picamera2":
            if not picamera2_available():
                raise OSError("camera.backend is picamera2 but the picamera2 module is not importable "
                              "(on Raspberry Pi OS: sudo apt install python3-picamera2, and create the venv "
                              "with --system-site-packages)")
            return _Picamera2Source(self.cfg)
        return _OpenCVSource(self.cfg)

    def _run(self) -> None:
        backoff = Backoff(first=0.5, cap=10.0)
        period = 1.0 / self.cfg.fps
        size = (self.cfg.width, self.cfg.height)
        while not self._stop.is_set():
            try:
                src = self._open()
            except Exception as e:
                self._health.set("down", f"{e} (retry {backoff.attempt + 1})")
                self._stop.wait(backoff.next_delay())
                continue
            try:
                next_t = time.monotonic()
                while not self._stop.is_set():
                    img = src.read()
                    stamp = self.clock.now()
                    if (img.shape[1], img.shape[0]) != size:
                        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
                    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                        img = np.ascontiguousarray(img[..., :3]).astype(np.uint8)
                    self.frames_captured += 1
                    self._latest.publish_threadsafe(Frame(stamp, img, self.frames_captured))
                    if self._health.state != "ok":
                        backoff.reset()
                        detail = f"{src.name} {size[0]}×{size[1]} @ {self.cfg.fps:g} fps"
                        if self._calibration_error:
                            detail += f" (calibration ignored: {self._calibration_error})"
                        self._health.set("ok", detail)
                    self._health.update_counters({"frames": self.frames_captured})
                    next_t += period
                    delay = next_t - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
                    else:
                        next_t = time.monotonic()
            except Exception as e:
                if not self._stop.is_set():
                    self._health.set("down", f"camera lost: {e}")
                    self._stop.wait(backoff.next_delay())
            finally:
                try:
                    src.close()
                except Exception:
                    pass
