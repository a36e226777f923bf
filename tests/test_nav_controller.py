"""The local controller: follows a path, slows and stops for an obstacle that appears in front."""

from __future__ import annotations

import math

import numpy as np

from robotd.messages import Pose2D
from robotd.navigation.controller import ControllerParams, PurePursuit
from robotd.navigation.planner import resample


def step(p: Pose2D, v: float, w: float, dt: float) -> Pose2D:
    return Pose2D(p.x + v * math.cos(p.theta) * dt, p.y + v * math.sin(p.theta) * dt, p.theta + w * dt)


def obstacle_points(pose: Pose2D, centre: tuple[float, float], radius: float = 0.15) -> np.ndarray:
    """A person-sized circle as lidar points, in base_link."""
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    world = np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)
    inv = pose.inverse()
    return np.array([inv.transform_point(x, y) for x, y in world])


def test_follows_a_path_and_stops_at_the_goal_heading():
    path = resample(np.array([[0.0, 0.0], [1.0, 0.0], [1.5, 0.6]]), 0.05)
    ctl = PurePursuit()
    pose, prog, dt = Pose2D(0.0, 0.0, 0.0), 0, 1 / 15
    for _ in range(600):
        out = ctl.compute(pose, path, prog, math.pi / 2, np.zeros((0, 2)), dt)
        prog = out.progress
        if out.arrived:
            break
        pose = step(pose, out.twist.linear, out.twist.angular, dt)
    assert out.arrived
    assert math.hypot(pose.x - 1.5, pose.y - 0.6) <= ControllerParams().goal_tolerance + 0.01
    assert abs(pose.theta - math.pi / 2) <= math.radians(6.5)


def test_stops_before_an_obstacle_that_appears_in_front_and_goes_on_when_it_leaves():
    path = resample(np.array([[0.0, 0.0], [3.0, 0.0]]), 0.05)
    p = ControllerParams()
    ctl = PurePursuit(p)
    pose, prog, dt = Pose2D(0.0, 0.0, 0.0), 0, 1 / 15
    person = (1.2, 0.0)
    min_gap, blocked_seen, speeds = math.inf, False, []
    for i in range(300):
        pts = obstacle_points(pose, person) if i >= 20 else np.zeros((0, 2))  # steps in after 1.3 s
        out = ctl.compute(pose, path, prog, None, pts, dt)
        prog = out.progress
        pose = step(pose, out.twist.linear, out.twist.angular, dt)
        gap = math.hypot(pose.x - person[0], pose.y - person[1]) - 0.15 - p.robot_radius
        if i >= 20:
            min_gap = min(min_gap, gap)
            speeds.append(out.twist.linear)
        blocked_seen |= out.blocked
    assert blocked_seen
    assert min_gap > 0.02, "the robot touched the person"
    assert min_gap <= p.stop_distance + 0.05, "stopped far too early"
    assert speeds[-1] == 0.0
    # the person walks off: it drives on to the goal
    for _ in range(400):
        out = ctl.compute(pose, path, prog, None, np.zeros((0, 2)), dt)
        prog = out.progress
        if out.arrived:
            break
        pose = step(pose, out.twist.linear, out.twist.angular, dt)
    assert out.arrived and pose.x > 2.9


def test_slows_down_as_an_obstacle_gets_near():
    path = resample(np.array([[0.0, 0.0], [3.0, 0.0]]), 0.05)
    ctl = PurePursuit()
    far = ctl.compute(Pose2D(), path, 0, None, obstacle_points(Pose2D(), (2.5, 0.0)), 1.0)
    ctl.reset()
    near = ctl.compute(Pose2D(), path, 0, None, obstacle_points(Pose2D(), (0.6, 0.0)), 1.0)
    assert 0 < near.twist.linear < far.twist.linear


def test_an_obstacle_beside_the_path_does_not_stop_it():
    path = resample(np.array([[0.0, 0.0], [3.0, 0.0]]), 0.05)
    ctl = PurePursuit()
    out = ctl.compute(Pose2D(), path, 0, None, obstacle_points(Pose2D(), (0.8, 0.5)), 1.0)
    assert not out.blocked and out.twist.linear > 0.1


def test_stopped_close_to_a_wall_facing_it_it_turns_to_a_path_that_leads_away_and_drives_off():
    # it came to a stop 3.5 cm from a table's side, facing it at 30°; the new path runs away along it.
    # The band straight ahead holds the table, so it stood "blocked" for every path out of there (an
    # exploring robot then gave up on the house); it must turn to the path on the spot and go
    p = ControllerParams()
    wall = np.stack([np.linspace(-1.0, 3.0, 401), np.full(401, 0.14)], axis=1)  # the side, 0.14 m from its centre
    path = resample(np.array([[0.0, 0.0], [2.0, -0.3]]), 0.05)
    for facing in (20.0, 30.0, 45.0):
        ctl = PurePursuit(p)
        pose, prog, dt = Pose2D(0.0, 0.0, math.radians(facing)), 0, 1 / 15
        blocked, closest = 0, math.inf
        for _ in range(400):
            inv = pose.inverse()
            pts = np.array([inv.transform_point(x, y) for x, y in wall])
            out = ctl.compute(pose, path, prog, None, pts, dt)
            prog = out.progress
            blocked += out.blocked
            if out.arrived:
                break
            pose = step(pose, out.twist.linear, out.twist.angular, dt)
            closest = min(closest, 0.14 - pose.y)
        assert out.arrived and blocked == 0, (facing, blocked)
        assert closest > p.robot_radius + 0.015, "it drove into the table"


def test_a_robot_already_closer_to_a_table_than_its_margin_drives_away_or_along_but_never_closer():
    # house run (seed 5): exploring, the robot stopped 0.5 cm from table A's edge (centre 0.11 m from it).
    # The path check counted 1 cm beyond the body as touching, so the first point of every path out of
    # there "touched": blocked on each, the frontiers given up one by one, recoveries (clear, turn, back
    # up, wait) moved it no further from the table, and the exploration failed "stuck"
    p = ControllerParams()
    edge = 0.11  # the table's edge, beside the robot's left
    table = np.stack([np.linspace(-1.0, 3.0, 401), np.full(401, edge)], axis=1)

    def drive(path, facing=0.0, cycles=400):
        ctl = PurePursuit(p)
        pose, prog, dt = Pose2D(0.0, 0.0, facing), 0, 1 / 15
        blocked, closest = 0, math.inf
        for _ in range(cycles):
            inv = pose.inverse()
            out = ctl.compute(pose, path, prog, None, np.array([inv.transform_point(x, y) for x, y in table]), dt)
            prog = out.progress
            blocked += out.blocked
            if out.arrived:
                break
            pose = step(pose, out.twist.linear, out.twist.angular, dt)
            closest = min(closest, edge - pose.y)
        return out, blocked, closest

    for path in (np.array([[0.0, 0.0], [2.0, 0.0]]),  # along the edge
                 np.array([[0.0, 0.0], [1.2, -0.6]])):  # away from it
        out, blocked, closest = drive(resample(path, 0.05))
        assert out.arrived and blocked == 0, (path.tolist(), blocked)
        assert closest >= edge - 0.004, "it went closer to the table than it stood"
        assert closest > p.robot_radius
    # a path into the table is still refused: it stops where it stands
    out, blocked, closest = drive(resample(np.array([[0.0, 0.0], [0.6, 0.0], [1.2, 0.5]]), 0.05))
    assert not out.arrived and blocked > 0
    assert closest > p.robot_radius, "it drove into the table"
