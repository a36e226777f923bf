"""Ranging picks the object's returns behind a box, not the wall behind it, and accounts for motion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.messages import CameraIntrinsics, Pose2D, Scan
from robotd.perception.ranging import Mounts, PoseHistory, range_box

INTR = CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)
MOUNTS = Mounts(lidar_x=-0.032, camera_x=0.07)


def _raycast(circles, sensor: Pose2D, n: int = 360, wall: float = 3.0) -> np.ndarray:
    """Ranges from a laser at ``sensor`` (in base_link-at-frame coords) to circles (x, y, r), else a wall."""
    out = np.full(n, wall, np.float32)
    for i in range(n):
        a = sensor.theta + math.radians(i)
        d = np.array([math.cos(a), math.sin(a)])
        o = np.array([sensor.x, sensor.y])
        for cx, cy, r in circles:
            oc = o - np.array([cx, cy])
            b = float(d @ oc)
            c = float(oc @ oc) - r * r
            disc = b * b - c
            if disc >= 0:
                t = -b - math.sqrt(disc)
                if 0 < t < out[i]:
                    out[i] = t
    return out


def _box_of(cx, cy, r, height_px=(200, 300)) -> tuple[float, float, float, float]:
    """Image columns of a cylinder's silhouette seen from the camera."""
    dx, dy = cx - MOUNTS.camera_x, cy - MOUNTS.camera_y
    c = math.atan2(dy, dx)
    half = math.asin(r / math.hypot(dx, dy))
    us = [INTR.cx - INTR.fx * math.tan(c + s * half) for s in (1, -1)]
    return (min(us), height_px[0], max(us), height_px[1])


def _surface_distance(cx, cy, r) -> float:
    return math.hypot(cx, cy) - r


@pytest.mark.parametrize("obj", [(1.2, 0.3, 0.12), (0.6, -0.25, 0.05), (2.4, 0.0, 0.15)])
def test_range_to_cylinder_in_front_of_wall(obj):
    scan = Scan(0.0, _raycast([obj], Pose2D(MOUNTS.lidar_x, 0, 0)))
    r = range_box(_box_of(*obj), INTR, scan, MOUNTS)
    assert r is not None
    assert r.distance == pytest.approx(_surface_distance(*obj), abs=0.02)
    assert math.atan2(r.point[1], r.point[0]) == pytest.approx(math.atan2(obj[1], obj[0]), abs=0.03)


def test_nearer_object_beside_the_box_is_ignored():
    target, other = (1.5, 0.0, 0.12), (0.5, 0.35, 0.08)
    scan = Scan(0.0, _raycast([target, other], Pose2D(MOUNTS.lidar_x, 0, 0)))
    r = range_box(_box_of(*target), INTR, scan, MOUNTS)
    assert r is not None and r.distance == pytest.approx(_surface_distance(*target), abs=0.02)


def test_no_returns_in_sector_gives_none():
    scan = Scan(0.0, np.zeros(360, np.float32))  # all "no return"
    assert range_box(_box_of(1.0, 0.0, 0.1), INTR, scan, MOUNTS) is None


def test_motion_between_scan_and_frame_is_compensated():
    """The robot turned 0.5 rad/s; the scan is 0.2 s older than the frame."""
    obj = (1.4, 0.0, 0.1)  # in base_link at the frame's time
    omega, dt = 0.5, 0.2
    odom = PoseHistory()
    for k in range(11):
        t = k * 0.05
        odom.add(t, Pose2D(0, 0, omega * t))
    t_scan, t_frame = 0.1, 0.1 + dt
    # base_link at scan time, seen from base_link at frame time: rotated by -omega*dt
    rel = Pose2D(0, 0, -omega * dt)
    lx, ly = rel.transform_point(MOUNTS.lidar_x, 0.0)
    scan = Scan(t_scan, _raycast([obj], Pose2D(lx, ly, rel.theta)))
    box = _box_of(*obj)
    naive = range_box(box, INTR, scan, MOUNTS)
    fixed = range_box(box, INTR, scan, MOUNTS, frame_stamp=t_frame, odom=odom)
    assert fixed is not None and fixed.distance == pytest.approx(_surface_distance(*obj), abs=0.02)
    # without compensation the sector points 5.7° off: at this size it misses the object
    assert naive is None or abs(naive.distance - _surface_distance(*obj)) > 0.5
