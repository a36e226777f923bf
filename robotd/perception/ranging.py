"""How far: the lidar beams behind a box, reduced to one robust range.

The thesis read one fixed beam (the robot's front, 350°–10°) whatever the box's
position. Here a box's columns give a bearing sector through the camera
intrinsics; every lidar return is moved into ``base_link`` at the *frame's*
time (laser mount offset, and the robot's motion between the beam's time and
the frame's time from an odometry history), the returns whose bearing *seen
from the camera* falls in the sector's centre are kept, split into clusters
along range, and the nearest cluster that holds a fair share of the beams wins
(a thin foreground leg or one stray return does not; the wall behind does not).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from robotd.messages import CameraIntrinsics, Pose2D, Scan, wrap_angle


@dataclass(frozen=True)
class Mounts:
    """Sensor origins in ``base_link`` (m, rad)."""

    lidar_x: float = -0.032
    lidar_y: float = 0.0
    lidar_yaw: float = 0.0
    camera_x: float = 0.07
    camera_y: float = 0.0

    @classmethod
    def from_config(cls, robot: object) -> Mounts:
        return cls(robot.lidar_x, robot.lidar_y, robot.lidar_yaw, robot.camera_x, robot.camera_y)  # type: ignore[attr-defined]


class PoseHistory:
    """A short history of a continuous pose (odom → base_link), interpolated by time."""

    def __init__(self, horizon: float = 3.0) -> None:
        self.horizon = horizon
        self._t: deque[float] = deque()
        self._p: deque[Pose2D] = deque()

    def add(self, stamp: float, pose: Pose2D) -> None:
        if self._t and stamp <= self._t[-1]:
            if stamp == self._t[-1]:
                self._p[-1] = pose
            return
        self._t.append(stamp)
        self._p.append(pose)
        while self._t and self._t[0] < stamp - self.horizon:
            self._t.popleft()
            self._p.popleft()

    def __len__(self) -> int:
        return len(self._t)

    def at(self, t: float) -> Pose2D | None:
        """The pose at time t; held constant (not extrapolated) beyond the ends."""
        if not self._t:
            return None
        ts = self._t
        if t <= ts[0]:
            return self._p[0]
        if t >= ts[-1]:
            return self._p[-1]
        i = bisect.bisect_right(ts, t)
        t0, t1 = ts[i - 1], ts[i]
        p0, p1 = self._p[i - 1], self._p[i]
        a = (t - t0) / (t1 - t0)
        return Pose2D(p0.x + a * (p1.x - p0.x), p0.y + a * (p1.y - p0.y), wrap_angle(p0.theta + a * wrap_angle(p1.theta - p0.theta)))

    def relative(self, t_from: float, t_to: float) -> Pose2D | None:
        """base_link at ``t_to`` seen from base_link at ``t_from``."""
        a, b = self.at(t_from), self.at(t_to)
        if a is None or b is None:
            return None
        return a.between(b)


@dataclass(frozen=True)
class RangeResult:
    distance: float  # m, from base_link's origin to the object's lidar-visible surface
    point: tuple[float, float]  # the cluster's centre in base_link at the frame's time (m)
    beams: int  # returns in the chosen cluster
    sector: tuple[float, float]  # bearings (right, left) searched, camera frame (rad)


def box_sector(box: tuple[float, float, float, float], intr: CameraIntrinsics, keep: float = 0.6
               ) -> tuple[float, float]:
    """Bearings (right edge, left edge) of the box's central ``keep`` fraction of columns."""
    x0, _, x1, _ = box
    c = 0.5 * (x0 + x1)
    half = 0.5 * keep * (x1 - x0)
    return intr.bearing(c + half), intr.bearing(c - half)


def scan_points_base(scan: Scan, mounts: Mounts, frame_stamp: float | None = None,
                     odom: PoseHistory | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Valid returns as (k, 2) points in base_link at the frame's time, and their beam indices."""
    ok = scan.valid
    idx = np.nonzero(ok)[0]
    a = scan.angles[ok] + mounts.lidar_yaw
    r = scan.ranges[ok].astype(np.float64)
    px = mounts.lidar_x + r * np.cos(a)
    py = mounts.lidar_y + r * np.sin(a)
    if odom is not None and frame_stamp is not None and len(odom) >= 2:
        # de-skew: beam i was measured at stamp + i*dt; express it in base_link at frame time
        t_beam = scan.stamp + idx * scan.time_increment
        ref = odom.at(frame_stamp)
        # sample the motion at a few times and interpolate: per-beam Pose2D objects are slow in Python
        ts = np.linspace(t_beam.min(), t_beam.max(), 8) if len(t_beam) else np.zeros(0)
        rel = [ref.between(odom.at(float(t))) for t in ts]  # type: ignore[union-attr, arg-type]
        rx = np.interp(t_beam, ts, [p.x for p in rel])
        ry = np.interp(t_beam, ts, [p.y for p in rel])
        rth = np.interp(t_beam, ts, np.unwrap([p.theta for p in rel]))
        c, s = np.cos(rth), np.sin(rth)
        px, py = rx + c * px - s * py, ry + s * px + c * py
    return np.stack([px, py], axis=1), idx


def robust_range(points: np.ndarray, mounts: Mounts, sector: tuple[float, float],
                 gap: float = 0.06, min_share: float = 0.25, min_beams: int = 2) -> RangeResult | None:
    """The nearest cluster of returns inside ``sector`` (as seen from the camera)."""
    if len(points) == 0:
        return None
    right, left = sector
    bx = points[:, 0] - mounts.camera_x
    by = points[:, 1] - mounts.camera_y
    bear = np.arctan2(by, bx)
    ins = (bx > 0) & (bear >= right) & (bear <= left)
    sel = points[ins]
    if len(sel) == 0:
        return None
    rng = np.hypot(bx[ins], by[ins])
    order = np.argsort(rng)
    rs = rng[order]
    # split where consecutive ranges jump by more than the gap (relative at long range)
    jumps = np.nonzero(np.diff(rs) > np.maximum(gap, 0.03 * rs[1:]))[0]
    starts = np.concatenate([[0], jumps + 1])
    ends = np.concatenate([jumps + 1, [len(rs)]])
    need = max(min_beams, int(math.ceil(min_share * len(rs))))
    for s, e in zip(starts, ends):
        if e - s >= need or (len(rs) < min_beams and e - s == len(rs)):
            pts = sel[order[s:e]]
            d = np.hypot(pts[:, 0], pts[:, 1])
            centre = pts.mean(axis=0)
            return RangeResult(float(np.median(d)), (float(centre[0]), float(centre[1])), int(e - s), sector)
    return None


def range_box(box: tuple[float, float, float, float], intr: CameraIntrinsics, scan: Scan, mounts: Mounts,
              frame_stamp: float | None = None, odom: PoseHistory | None = None,
              points: np.ndarray | None = None) -> RangeResult | None:
    """Range to the object in ``box``; pass ``points`` from ``scan_points_base`` to reuse them across boxes."""
    if points is None:
        points, _ = scan_points_base(scan, mounts, frame_stamp, odom)
    sector = box_sector(box, intr)
    # a box narrower than ~2 beams would often fall between beams: widen the sector to 2 beam widths
    min_half = scan.angle_increment
    mid = 0.5 * (sector[0] + sector[1])
    if sector[1] - sector[0] < 2 * min_half:
        sector = (mid - min_half, mid + min_half)
    return robust_range(points, mounts, sector)
