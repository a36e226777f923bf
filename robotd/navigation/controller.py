"""The local controller: regulated pure pursuit, checked against the latest scan.

Each cycle (≥ 10 Hz) it picks a look-ahead point on the path and steers for it
(pure pursuit), then *regulates* the speed: slower in tight curves, near
obstacles (the costmap's clearance) and when approaching the goal; and it
checks the path ahead against the raw lidar points of the latest scan — not
the costmap, which lags — so a person stepping in front makes it slow down and
stop with a gap of ``stop_distance``. At the goal position it turns in place to
the goal heading.

``compute()`` is plain numpy on small arrays (< 1 ms), so it runs on the event
loop without a thread hop that would only add latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotd.messages import Pose2D, Scan, Twist, wrap_angle


@dataclass
class ControllerParams:
    robot_radius: float = 0.105
    max_linear: float = 0.18
    min_linear: float = 0.03
    max_angular: float = 1.5
    lookahead: float = 0.35
    goal_tolerance: float = 0.06
    yaw_tolerance: float = math.radians(6.0)
    stop_distance: float = 0.07
    slow_distance: float = 0.45
    accel: float = 0.6  # m/s²
    rotate_threshold: float = math.radians(50.0)  # turn in place first if the target is further round than this
    min_turn_radius: float = 0.35
    check_length: float = 1.0  # how far along the path the scan check looks (m)
    lidar_x: float = -0.032


@dataclass
class ControlOutput:
    twist: Twist
    arrived: bool = False
    blocked: bool = False  # an obstacle on the path ahead within the stop distance
    obstacle_distance: float = math.inf  # along the path (m)
    progress: int = 0  # index of the closest path point
    distance_left: float = 0.0


def scan_points_base(scan: Scan, lidar_x: float = -0.032) -> np.ndarray:
    """The scan's returns as (k, 2) points in base_link."""
    pts = scan.points()
    if len(pts):
        pts = pts.copy()
        pts[:, 0] += lidar_x
    return pts


class PurePursuit:
    def __init__(self, params: ControllerParams | None = None) -> None:
        self.p = params or ControllerParams()
        self._last_v = 0.0

    def reset(self) -> None:
        self._last_v = 0.0

    @staticmethod
    def margin(pts: np.ndarray, radius: float, full: float = 0.01, slack: float = 0.003) -> float:
        """The margin (m) beyond the body that counts as touching: ``full``, or, for a robot already closer
        than that to some return (beside a table it stopped at, a wall it stepped aside to), the room it has
        now less ``slack`` — so that it may drive away or along, but not closer. With the full margin
        everywhere, a robot 0.5 cm from a table's edge was blocked on every path, the ones leading away
        included (the path's first point already "touched"), and exploring gave up every frontier there."""
        if not len(pts):
            return full
        room = float(np.hypot(pts[:, 0], pts[:, 1]).min()) - radius
        return full if room >= full + slack else max(0.0, room - slack)

    def obstacle_along(self, local_path: np.ndarray, s: np.ndarray, pts: np.ndarray, margin: float = 0.01) -> float:
        """Path distance (m) at which the robot's body (plus ``margin``) would first touch a scan point; inf if never."""
        if not len(pts) or len(local_path) == 0:
            return math.inf
        keep = s <= self.p.check_length
        lp, ls = local_path[keep], s[keep]
        if not len(lp):
            return math.inf
        # only points that can matter: within reach of the checked stretch
        near = np.hypot(pts[:, 0], pts[:, 1]) <= self.p.check_length + self.p.robot_radius + 0.2
        pts = pts[near]
        if not len(pts):
            return math.inf
        d = np.hypot(lp[:, None, 0] - pts[None, :, 0], lp[:, None, 1] - pts[None, :, 1])  # (path, points)
        touch = d.min(axis=1) < self.p.robot_radius + margin
        if touch.any():
            i = int(np.argmax(touch))
            return float(ls[i])
        return math.inf

    def front_gap(self, pts: np.ndarray, direction: float = 1.0, margin: float = 0.01) -> float:
        """Free distance straight ahead (or behind, ``direction`` -1) of the robot's body (m): to the
        returns within ``margin`` of the band it sweeps."""
        if not len(pts):
            return math.inf
        r = self.p.robot_radius
        x, y = pts[:, 0] * direction, pts[:, 1]
        band = (np.abs(y) < r + margin) & (x > 0)
        if not band.any():
            return math.inf
        # distance from the circular body's front edge to each point in the band
        xb, yb = x[band], y[band]
        return float((xb - np.sqrt(np.maximum(r * r - yb * yb, 0.0))).min())

    def compute(
        self,
        pose: Pose2D,
        path: np.ndarray,
        progress: int,
        goal_theta: float | None,
        scan_pts: np.ndarray,
        dt: float,
        clearance: float = math.inf,
    ) -> ControlOutput:
        p = self.p
        n = len(path)
        # closest path point, searched forwards from the last progress (paths may loop near themselves)
        hi = min(n, progress + 60)
        seg = path[progress:hi]
        d = np.hypot(seg[:, 0] - pose.x, seg[:, 1] - pose.y)
        progress = progress + int(np.argmin(d))
        rest = path[progress:]
        steps = np.hypot(*np.diff(rest, axis=0).T) if len(rest) > 1 else np.zeros(0)
        s = np.concatenate([[0.0], np.cumsum(steps)])
        left = float(s[-1]) + float(np.hypot(rest[0, 0] - pose.x, rest[0, 1] - pose.y))
        goal = path[-1]
        to_goal = math.hypot(goal[0] - pose.x, goal[1] - pose.y)

        if to_goal <= p.goal_tolerance or (progress >= n - 1 and to_goal <= 2 * p.goal_tolerance):
            self._last_v = 0.0
            if goal_theta is None:
                return ControlOutput(Twist(), True, progress=progress, distance_left=0.0)
            err = wrap_angle(goal_theta - pose.theta)
            if abs(err) <= p.yaw_tolerance:
                return ControlOutput(Twist(), True, progress=progress, distance_left=0.0)
            w = math.copysign(max(0.25, min(p.max_angular, 2.0 * abs(err))), err)
            return ControlOutput(Twist(0.0, w), False, progress=progress, distance_left=0.0)

        # the path ahead in base_link
        inv = pose.inverse()
        c, sn = math.cos(inv.theta), math.sin(inv.theta)
        local = np.stack([c * rest[:, 0] - sn * rest[:, 1] + inv.x, sn * rest[:, 0] + c * rest[:, 1] + inv.y], axis=1)
        i_t = int(np.searchsorted(s, p.lookahead))
        target = local[min(i_t, len(local) - 1)]
        tx, ty = float(target[0]), float(target[1])
        heading = math.atan2(ty, tx)

        m = self.margin(scan_pts, p.robot_radius)
        obstacle = self.obstacle_along(local, s, scan_pts, m)
        gap = self.front_gap(scan_pts, margin=m)

        if abs(heading) > p.rotate_threshold:
            self._last_v = 0.0
            w = math.copysign(min(p.max_angular, max(0.4, 1.8 * abs(heading))), heading)
            return ControlOutput(Twist(0.0, w), False, False, obstacle, progress, left)

        L2 = tx * tx + ty * ty
        k = 2.0 * ty / L2 if L2 > 1e-9 else 0.0
        v = p.max_linear
        if abs(k) > 1e-6 and 1.0 / abs(k) < p.min_turn_radius:
            v *= (1.0 / abs(k)) / p.min_turn_radius
        # near walls: slower (the costmap's clearance at the robot)
        if clearance < p.robot_radius + 0.15:
            v *= max(0.4, (clearance - p.robot_radius) / 0.15)
        # approach: come to the goal gently so it stops within tolerance
        v = min(v, max(p.min_linear, 0.8 * to_goal))
        # the obstacle nearest along the path, and straight ahead: slow, then stop at stop_distance
        free = min(obstacle - p.stop_distance, gap - p.stop_distance)
        if gap <= p.stop_distance + 0.05 and obstacle > p.stop_distance and abs(heading) > math.radians(5.0):
            # something (nearly) at stopping distance straight ahead, but the path bends away from it:
            # turn towards the path on the spot (the body is round: turning moves it nowhere) before
            # driving on. Left standing there "blocked", a robot that had come to a stop 3 cm from a
            # table, facing it at 30°, stayed blocked for every path out of there, and exploring gave up
            self._last_v = 0.0
            w = math.copysign(min(p.max_angular, max(0.4, 1.8 * abs(heading))), heading)
            return ControlOutput(Twist(0.0, w), False, False, obstacle, progress, left)
        blocked = free <= 0.0
        if blocked:
            v = 0.0
        elif free < p.slow_distance:
            v = min(v, max(p.min_linear, p.max_linear * free / p.slow_distance), math.sqrt(2 * p.accel * free))
        # acceleration limit (deceleration for obstacles is not limited: stopping wins)
        v = min(v, self._last_v + p.accel * dt)
        w = v * k
        if abs(w) > p.max_angular:
            v *= p.max_angular / abs(w)
            w = math.copysign(p.max_angular, w)
        if blocked:
            w = 0.0
        self._last_v = v
        return ControlOutput(Twist(v, w), False, blocked, obstacle, progress, left)
