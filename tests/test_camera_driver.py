"""The camera driver through its OpenCV path (a video file stands in for a webcam), and calibration files."""

from __future__ import annotations

import asyncio
import json
import time

import cv2
import numpy as np
import pytest

from drivers.camera import RobotCamera, load_calibration, picamera2_available
from robotd.clock import Clock
from robotd.config import CameraConfig
from robotd.messages import CameraIntrinsics
from support import take

pytestmark = pytest.mark.timeout(60)


def write_video(path, n: int = 20, size=(320, 240)) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, size)
    assert w.isOpened()
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, :, 2] = 200  # red in BGR
        cv2.putText(img, str(i), (10, 100), cv2.FONT_HERSHEY_SIMPLEX, 2, (255, 255, 255), 3)
        w.write(img)
    w.release()


async def test_frames_are_bgr_at_the_configured_size(tmp_path) -> None:
    video = tmp_path / "cam.avi"
    write_video(video)
    cfg = CameraConfig(backend="opencv", device=str(video), fps=30.0)
    cam = RobotCamera(cfg, Clock())
    await cam.start()
    try:
        frames = await take(cam.frames(), 5, timeout=8.0)
        f = frames[-1]
        # The file is 320×240; the driver resizes so the configured intrinsics stay true.
        assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
        b, g, r = f.image[5, 5]
        assert r > 150 and b < 60  # channel order is BGR
        assert [x.seq for x in frames] == sorted(x.seq for x in frames)
        assert cam.health().ok and "640×480" in cam.health().detail
        assert cam.intrinsics == CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)
    finally:
        await cam.close()


async def test_lost_source_is_reported_and_reopened(tmp_path) -> None:
    video = tmp_path / "cam.avi"
    write_video(video, n=5)
    cam = RobotCamera(CameraConfig(backend="opencv", device=str(video), fps=60.0), Clock())
    await cam.start()
    try:
        # Five frames, then "unplugged" (end of file): the driver reopens, frames keep coming.
        frames = await take(cam.frames(), 12, timeout=15.0)
        assert frames[-1].seq >= 12
    finally:
        await cam.close()


async def test_missing_camera_is_down_with_a_reason(tmp_path) -> None:
    cam = RobotCamera(CameraConfig(backend="opencv", device=str(tmp_path / "video9")), Clock())
    await cam.start()
    try:
        deadline = time.monotonic() + 3
        while cam.health().state != "down" and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        h = cam.health()
        assert h.state == "down" and "could not open" in h.detail
    finally:
        await cam.close()


@pytest.mark.skipif(picamera2_available(), reason="picamera2 is installed here")
async def test_picamera2_backend_without_the_module_says_how_to_get_it() -> None:
    cam = RobotCamera(CameraConfig(backend="picamera2"), Clock())
    assert RobotCamera(CameraConfig(), Clock()).backend == "opencv"  # auto falls back to OpenCV
    await cam.start()
    try:
        deadline = time.monotonic() + 3
        while cam.health().state != "down" and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        assert "python3-picamera2" in cam.health().detail
    finally:
        await cam.close()


def test_calibration_yaml_from_opencv_is_scaled_to_the_configured_size(tmp_path) -> None:
    path = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 960)
    fs.write("camera_matrix", np.array([[1000.0, 0, 640.0], [0, 1002.0, 480.0], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.zeros((1, 5)))
    fs.release()
    k = load_calibration(path, 640, 480)
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((500.0, 501.0, 320.0, 240.0))
    cam = RobotCamera(CameraConfig(calibration=str(path)), Clock())
    assert cam.intrinsics == k


def test_calibration_json_and_bad_files(tmp_path) -> None:
    good = tmp_path / "c.json"
    good.write_text(json.dumps({"camera_matrix": [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]]}))
    assert load_calibration(good, 640, 480).fx == 600
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"nothing": 1}))
    with pytest.raises(ValueError, match="bad.json"):
        load_calibration(bad, 640, 480)
    # A broken calibration does not stop the camera: FOV intrinsics, and the health says why.
    cam = RobotCamera(CameraConfig(calibration=str(bad)), Clock())
    assert cam.intrinsics == CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)
