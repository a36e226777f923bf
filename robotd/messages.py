"""The data that flows between drivers and services.

Units are SI everywhere (m, rad, s, m/s, rad/s). Frames are named as in ROS
REP-105: ``map`` (fixed, drift-free), ``odom`` (continuous, drifts),
``base_link`` (the robot: x forward, y left, z up, centre between the wheels),
``laser`` and ``camera``. Angles are counter-clockwise positive. Time stamps
are seconds on the daemon's clock (``robotd.clock``): wall monotonic on a real
robot, simulated time in the simulator.

Messages are immutable; numpy arrays inside them must not be written to by
consumers (publishers hand over fresh arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose: position (m) and heading (rad) of a child frame in a parent frame."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    def compose(self, other: Pose2D) -> Pose2D:
        """self ⊕ other: ``other`` expressed in self's parent frame."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2D(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            wrap_angle(self.theta + other.theta),
        )

    def inverse(self) -> Pose2D:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2D(-c * self.x - s * self.y, s * self.x - c * self.y, wrap_angle(-self.theta))

    def between(self, other: Pose2D) -> Pose2D:
        """self⁻¹ ⊕ other: ``other`` seen from self."""
        return self.inverse().compose(other)

    def transform_point(self, px: float, py: float) -> tuple[float, float]:
        c, s = math.cos(self.theta), math.sin(self.theta)
        return self.x + c * px - s * py, self.y + s * px + c * py

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


@dataclass(frozen=True, slots=True)
class Twist:
    """Body-frame velocity: linear (m/s, +forward) and angular (rad/s, +counter-clockwise)."""

    linear: float = 0.0
    angular: float = 0.0


@dataclass(frozen=True, slots=True)
class Scan:
    """One lidar revolution in the ``laser`` frame, in ROS LaserScan conventions.

    Beam i points at ``angle_min + i * angle_increment`` (counter-clockwise, so
    drivers of clockwise-spinning sensors reorder their raw stream). A range
    outside [range_min, range_max] (drivers write 0.0) means "no return".
    ``stamp`` is the time of the first beam; beam i was measured at
    ``stamp + i * time_increment`` — the mapper uses this to de-skew.
    """

    stamp: float
    ranges: np.ndarray  # float32, shape (n,)
    angle_min: float = 0.0
    angle_increment: float = math.radians(1.0)
    range_min: float = 0.12
    range_max: float = 3.5
    time_increment: float = 0.0
    scan_time: float = 0.2
    intensities: np.ndarray | None = None
    frame_id: str = "laser"

    @property
    def end_stamp(self) -> float:
        """When the newest beam was measured. A clockwise sensor (LDS) reordered to CCW has a
        negative ``time_increment``: its beam 0 is the newest, so this is ``stamp`` itself."""
        n = len(self.ranges)
        if self.time_increment == 0.0 or n == 0:
            return self.stamp + self.scan_time
        return max(self.stamp, self.stamp + (n - 1) * self.time_increment)

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges), dtype=np.float64)

    @property
    def valid(self) -> np.ndarray:
        r = self.ranges
        return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)

    def points(self) -> np.ndarray:
        """Valid returns as (k, 2) x/y points in the laser frame."""
        ok = self.valid
        a = self.angles[ok]
        r = self.ranges[ok].astype(np.float64)
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


@dataclass(frozen=True, slots=True)
class Odometry:
    """Wheel odometry: ``base_link`` in ``odom`` (drifts), and the body twist.

    ``yaw_source`` says whether heading comes from the wheels or an IMU.
    """

    stamp: float
    pose: Pose2D
    twist: Twist = Twist()
    yaw_source: Literal["wheels", "imu"] = "wheels"
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image: HxWx3 uint8, BGR (OpenCV order), in the ``camera`` frame."""

    stamp: float
    image: np.ndarray
    seq: int = 0
    frame_id: str = "camera"


@dataclass(frozen=True, slots=True)
class CameraIntrinsics:
    """Pinhole intrinsics (pixels). The optical axis is the base's +x when mounted level."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float) -> CameraIntrinsics:
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        fy = (height / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(width, height, fx, fy, (width - 1) / 2.0, (height - 1) / 2.0)

    def bearing(self, u: float) -> float:
        """Horizontal angle (rad, CCW positive = image left) of pixel column u."""
        return math.atan2(self.cx - u, self.fx)


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """Where the robot is: ``base_link`` in ``map``, plus the ``map → odom`` correction.

    ``state`` is the localiser's view of itself: ``mapping`` (SLAM), ``localising``
    (on a saved map), ``lost`` (tracking failed; relocalisation pending) or
    ``odometry`` (no mapper: map == odom).
    """

    stamp: float
    pose: Pose2D
    map_to_odom: Pose2D = Pose2D()
    state: Literal["mapping", "localising", "lost", "odometry"] = "odometry"
    covariance: tuple[float, float, float] = (0.0, 0.0, 0.0)  # variances of x, y, theta


@dataclass(frozen=True, slots=True)
class OccupancyGrid:
    """An occupancy grid in the ``map`` frame, ROS nav_msgs/OccupancyGrid conventions.

    ``data[row, col]``: -1 unknown, 0..100 occupancy probability in percent.
    Row 0 is the lowest y; ``origin`` is the pose of cell (0, 0)'s outer corner
    (the lower-left pixel of a ROS map image). ``version`` increments on change.
    """

    stamp: float
    resolution: float
    origin: Pose2D
    data: np.ndarray  # int8, shape (height, width)
    version: int = 0

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell containing map point (x, y); may be out of bounds."""
        return (
            int(math.floor((y - self.origin.y) / self.resolution)),
            int(math.floor((x - self.origin.x) / self.resolution)),
        )

    def cell_to_world(self, row: int, col: int) -> tuple[float, float]:
        """Centre of cell (row, col) in the map frame."""
        return (
            self.origin.x + (col + 0.5) * self.resolution,
            self.origin.y + (row + 0.5) * self.resolution,
        )


@dataclass(frozen=True, slots=True)
class VelocityCommand:
    """A request to move, from one source (``teleop``, ``navigation``, …).

    The motion service obeys the newest command for at most ``timeout`` seconds
    after ``stamp`` (dead-man); after that the wheels stop.
    """

    stamp: float
    twist: Twist
    source: str
    timeout: float = 0.5


HealthState = Literal["ok", "starting", "degraded", "down", "absent"]


@dataclass(frozen=True, slots=True)
class DeviceHealth:
    """What a device driver says of itself. ``detail`` is for humans."""

    name: str
    state: HealthState
    detail: str = ""
    stamp: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.state == "ok"


@dataclass(frozen=True, slots=True)
class MotionState:
    """What the motion service last sent to the wheels, and why it stopped them (if it did)."""

    stamp: float
    twist: Twist
    source: str | None
    stopped_reason: str | None


@dataclass(frozen=True, slots=True)
class Detection:
    """One recognised and localised object in a camera frame.

    ``box`` is (x0, y0, x1, y1) in pixels; ``bearing`` the box centre's angle in
    base_link (rad, CCW positive); ``distance`` the lidar range (m) from base_link,
    None when the lidar saw nothing consistent; ``map_position`` (x, y) in ``map``.
    """

    class_name: str
    score: float
    box: tuple[float, float, float, float]
    bearing: float
    distance: float | None = None
    map_position: tuple[float, float] | None = None
    outline: tuple[tuple[float, float], ...] | None = None


@dataclass(frozen=True, slots=True)
class Detections:
    """Everything found in one frame, with the robot pose used to place it in ``map``."""

    stamp: float
    frame_seq: int
    items: tuple[Detection, ...]
    robot_pose: Pose2D
    latency: float = 0.0
    classes_present: tuple[tuple[str, float], ...] = ()
