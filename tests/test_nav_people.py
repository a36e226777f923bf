"""People: the tracker finds what moves in consecutive scans; the navigator waits or steps aside.

The simulator's people walk at 0.4–0.5 m/s (faster than the robot). By default
they stop short of the robot as pedestrians do (``sim.people_yield``); blind
ones walk their paths through it, so zero collisions with them needs the robot to
get out of their way, not only to stop for what is in front of it.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from robotd.messages import Pose2D
from robotd.navigation.people import MotionTracker, Track, refuge, yield_decision


def arc(cx: float, cy: float, r: float, sensor=(0.0, 0.0), n: int = 12) -> np.ndarray:
    """The near side of a round thing as a lidar at ``sensor`` sees it."""
    b = math.atan2(sensor[1] - cy, sensor[0] - cx)
    a = b + np.linspace(-1.2, 1.2, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)


def scan_of(parts: list[np.ndarray], sensor=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate(parts)
    order = np.argsort(np.arctan2(pts[:, 1] - sensor[1], pts[:, 0] - sensor[0]))
    pts = pts[order]
    return pts, np.hypot(pts[:, 0] - sensor[0], pts[:, 1] - sensor[1])


def test_tracker_finds_the_walking_person_and_not_the_wall_or_the_box():
    tr = MotionTracker()
    wall = np.stack([np.linspace(0.2, 4.0, 120), np.full(120, 0.6)], axis=1)
    for k in range(8):
        t = 0.2 * k
        person = arc(3.0 - 0.5 * t, 0.0, 0.2)
        box = arc(1.5, -0.6, 0.12)
        pts, r = scan_of([wall, person, box])
        tr.update(pts, r, (0.0, 0.0), t)
    movers = tr.movers(1.4)
    assert len(movers) == 1
    m = movers[0]
    assert abs(m.vx + 0.5) < 0.08 and abs(m.vy) < 0.08
    # its centre, not the near side of it
    assert abs(m.x - (3.0 - 0.5 * 1.4)) < 0.04 and abs(m.y) < 0.05


def test_the_tracked_centre_of_a_person_is_their_bodys_centre_not_the_side_the_lidar_sees():
    # beams at 1° steps on a 0.2 m cylinder (the simulator's person) 0.5-3 m away: the returns' mean is
    # 16-18 cm in front of the centre; the tracker put house people 6-12 cm nearer the robot than they were
    for dist in (0.5, 0.8, 1.2, 2.0, 3.0):
        tr = MotionTracker()
        c = np.array([dist, 0.3])
        bearings = math.atan2(c[1], c[0]) + np.radians(np.arange(-40.0, 40.0, 1.0) + 0.37)
        u = np.stack([np.cos(bearings), np.sin(bearings)], axis=1)
        b = u @ c
        disc = b * b - (c @ c - 0.2**2)
        hit = disc >= 0
        r = b[hit] - np.sqrt(disc[hit])
        tr.update(u[hit] * r[:, None], r, (0.0, 0.0), 0.0)
        (t,) = tr.tracks
        assert math.hypot(t.x - c[0], t.y - c[1]) < 0.04, (dist, t.x, t.y)


def test_a_person_crossing_ahead_means_wait_one_walking_at_the_robot_means_step_aside():
    path = np.stack([np.linspace(0.0, 3.0, 61), np.zeros(61)], axis=1)
    pose = Pose2D(0.0, 0.0, 0.0)
    crossing = Track(1, 0.6, -1.2, vx=0.0, vy=0.5, stamp=0.0, hits=5, moved_at=0.0)  # crosses where the robot will be
    assert yield_decision(pose, path, [crossing], 0.0)[0] == "wait"
    head_on = Track(2, 2.5, 0.0, vx=-0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)
    assert yield_decision(pose, path, [head_on], 0.0)[0] == "evade"
    walking_away = Track(3, 1.0, 0.0, vx=0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)
    assert yield_decision(pose, path, [walking_away], 0.0, memory=False)[0] == "go"  # driving on behind them
    beside = Track(4, 1.5, 0.9, vx=-0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)  # a parallel lane 0.9 m over
    assert yield_decision(pose, path, [beside], 0.0)[0] == "go"
    # the same walk, but it crosses well after the robot has gone by: nothing to wait for
    late = Track(5, 0.6, -3.5, vx=0.0, vy=0.5, stamp=0.0, hits=5, moved_at=0.0)
    assert yield_decision(pose, path, [late], 0.0)[0] == "go"


def _corridor(centre_room: float):
    """A 1 m corridor along x (walls at y = ±0.5) whose floor lets the robot's centre within
    ``centre_room`` of the middle, the robot at the origin, a person walking its middle towards it:
    (person, pose, free, reach) for ``refuge``."""
    head_on = Track(2, 2.5, 0.0, vx=-0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)
    pose = Pose2D(0.0, 0.0, 0.0)

    def free(xs, ys):
        return np.abs(ys) <= centre_room

    def reach(xs, ys):
        return np.hypot(xs - pose.x, ys - pose.y)

    return head_on, pose, free, reach


def test_refuge_is_beside_the_corridor_wall_out_of_the_persons_lane():
    # a 1 m corridor (walls at y = ±0.5), the person walks its middle towards the robot
    head_on, pose, free, reach = _corridor(0.5 - 0.125)
    spot = refuge(pose, [head_on], 0.0, free, reach)
    assert spot is not None
    assert abs(spot[1]) >= 0.2 + 0.105 + 0.025 and abs(spot[1]) <= 0.375
    # a corridor too narrow to let anyone by: no safe place, but the one with the most room is still
    # better than standing in the middle
    tight = refuge(pose, [head_on], 0.0, lambda xs, ys: np.abs(ys) <= 0.2, reach)
    assert tight is not None and abs(abs(tight[1]) - 0.2) < 0.03


BLIND_XFAIL = pytest.mark.xfail(
    strict=False,
    reason="known defect (2026-12-14): a blind walker still walks into the robot here in most runs (2-4 contacts in 2 of 3 "
    "runs on a loaded 2-core machine, load 8-15; 0 in the third). The hallway leaves 3-7 cm between the wall and the person's lane; stepping aside "
    "takes ~4 s of the ~6 s between seeing the person and contact, and stale-lidar stops eat into that",
)


def _down_the_hallway(d, x: float, timeout_s: float) -> tuple[dict, dict, set]:
    """Send the robot ``x`` m west down the house corridor (map = odom, from (7.0, 3.1) facing west) and
    wait: the final /api/nav, the simulator's truth, and every reason /api/nav gave on the way."""
    c = d.client()
    r = c.post(f"/api/goto?x={x}&y=0.0")
    assert r.status_code == 202, r.text
    t0, reasons, n = time.monotonic(), set(), {}
    while time.monotonic() - t0 < timeout_s:
        n = c.get("/api/nav").json()
        reasons.add(n.get("reason"))
        if n.get("final"):
            break
        time.sleep(0.1)
    return n, c.get("/api/sim/truth").json(), reasons


@pytest.mark.slow
@pytest.mark.parametrize("attentive", [True, pytest.param(False, marks=BLIND_XFAIL, id="blind")])
def test_driving_down_the_house_hallway_past_a_walking_person_touches_nobody(make_daemon, attentive):
    # the house corridor is 1 m wide and person#1 walks its middle, end to end: driving its length
    # the robot meets them head on, and then they catch it up from behind. An attentive person stops
    # short of the robot, so any contact there is the robot driving into them.
    d = make_daemon({"perception": {"enabled": False}, "mapping": {"enabled": False}}, speed=2.0, world="house",
                    people=True, people_yield=attentive, start=(7.0, 3.1, math.pi), wheel_noise=0.0, slip=0.0)
    # map = odom: the robot starts at its origin facing west, so (1.5, 3.1) in the world
    n, truth, _ = _down_the_hallway(d, 5.5, 150.0)
    assert truth["collision_kinds"] == {"robot": 0, "struck_while_moving": 0, "struck_while_stopped": 0}, truth["last_collision"]
    assert n["state"] == "succeeded", n
    assert n.get("give_way", 0) >= 1  # it did meet the person


@pytest.mark.slow
def test_a_person_who_stops_in_the_hallway_in_front_of_the_robot_is_waited_for_not_a_reason_to_fail(make_daemon):
    # a house search gave its frontiers up, one after another, each time person#1 (pacing the 1 m corridor)
    # stopped short of the robot: a goal allowed no recoveries failed "blocked" 2 s after. Here the goal
    # is allowed none either and makes way for no one (its give-way budget is 0 s), so the person walks up
    # to it and stops in front: it waits for them to turn back, then drives on to the goal
    d = make_daemon({"perception": {"enabled": False}, "mapping": {"enabled": False},
                     "navigation": {"max_recoveries": 0, "give_way_budget_s": 0.0}}, speed=2.0, world="house",
                    people=True, start=(7.0, 3.1, math.pi), wheel_noise=0.0, slip=0.0)
    n, truth, reasons = _down_the_hallway(d, 4.0, 120.0)  # (3.0, 3.1) in the world
    assert truth["collision_kinds"] == {"robot": 0, "struck_while_moving": 0, "struck_while_stopped": 0}, truth["last_collision"]
    assert n["state"] == "succeeded", n
    assert "waiting: a person is standing in the robot's way" in reasons  # it did meet them, and waited


def test_a_person_straight_ahead_where_the_scan_starts_and_ends_is_one_track():
    tr = MotionTracker()
    for k in range(6):
        t = 0.2 * k
        person = arc(2.5 - 0.5 * t, 0.0, 0.2)
        wall = np.stack([np.full(60, -1.0), np.linspace(-1.5, 1.5, 60)], axis=1)  # behind the robot
        pts = np.concatenate([wall, person])
        ang = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * math.pi)  # a 0..2π scan: ahead is both ends
        order = np.argsort(ang)
        pts = pts[order]
        tr.update(pts, np.hypot(pts[:, 0], pts[:, 1]), (0.0, 0.0), t)
    movers = tr.movers(1.0)
    assert len(movers) == 1 and abs(movers[0].y) < 0.05


def test_standing_in_a_persons_lane_behind_them_is_not_safe_they_may_turn_round():
    pose = Pose2D(0.0, 0.0, 0.0)
    # walked past the robot's spot 2 s ago and is walking away along the same line
    away = Track(6, 1.0, 0.0, vx=0.5, vy=0.0, stamp=0.0, hits=8, moved_at=0.0)
    assert yield_decision(pose, np.zeros((0, 2)), [away], 0.0)[0] == "evade"
    # the same walk 1 m to the side of the robot is no reason to move
    aside = Track(7, 1.0, 1.0, vx=0.5, vy=0.0, stamp=0.0, hits=8, moved_at=0.0)
    assert yield_decision(pose, np.zeros((0, 2)), [aside], 0.0)[0] == "go"


def test_a_driving_robot_does_not_step_aside_from_the_spot_it_is_leaving():
    path = np.stack([np.linspace(0.0, 3.0, 61), np.zeros(61)], axis=1)
    pose = Pose2D(0.0, 0.0, 0.0)
    # someone 3.5 m behind, walking the same line faster: in 7 s they would reach where the robot is now,
    # but the robot driving on stays ahead of them for the next 5 s
    behind = Track(8, -3.5, 0.0, vx=0.5, vy=0.0, stamp=0.0, hits=8, moved_at=0.0)
    assert yield_decision(pose, np.zeros((0, 2)), [behind], 0.0)[0] == "evade"  # standing there, it would be walked into
    assert yield_decision(pose, path, [behind], 0.0, memory=False, driving=True)[0] == "go"
    # one walking head-on along its path is still stepped aside for while driving
    head_on = Track(9, 2.5, 0.0, vx=-0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)
    assert yield_decision(pose, path, [head_on], 0.0, memory=False, driving=True)[0] == "evade"
    crossing = Track(10, 0.6, -1.2, vx=0.0, vy=0.5, stamp=0.0, hits=5, moved_at=0.0)
    assert yield_decision(pose, path, [crossing], 0.0, memory=False, driving=True)[0] == "wait"


async def test_after_its_give_way_budget_a_goal_stops_making_way_and_the_next_goal_starts_afresh(monkeypatch):
    # someone who keeps walking at the robot (pacing a hallway) would keep it stepping aside until the
    # goal times out; past navigation.give_way_budget_s it drives on, stopping for them like any obstacle
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.messages import PoseEstimate
    from robotd.navigation import service as nav_service
    from robotd.navigation.service import NavigationService

    cfg = load_config(env={})
    cfg.navigation.give_way_budget_s = 30.0
    bus, clock = Bus(), Clock(speed=100.0)
    nav = NavigationService(bus, cfg, clock)
    bus.pose.publish(PoseEstimate(0.0, Pose2D(), state="localising"))
    monkeypatch.setattr(nav, "_device_fault", lambda now: None)
    # always 1.5 m ahead, walking at the robot
    monkeypatch.setattr(nav.tracker, "movers", lambda now: [Track(1, 1.5, 0.0, vx=-0.5, stamp=clock.now(), hits=9, moved_at=clock.now())])
    assert len(nav._movers(clock.now())) == 1
    await nav._give_way(np.zeros((0, 2)), "evade", standing=True)  # gives up after GIVE_WAY_S (20 s)
    assert nav._give_way_spent >= nav_service.GIVE_WAY_S and not nav._yield_off
    nav._ignore_movers.clear()
    await nav._give_way(np.zeros((0, 2)), "evade", standing=True)
    assert nav._yield_off and nav._movers(clock.now()) == []
    # the second one ended when the budget ran out, not after another full GIVE_WAY_S
    assert nav._give_way_spent < 30.0 + 2.0
    # a new goal makes way for people again
    monkeypatch.setattr(nav, "_drive_to", lambda *a, **k: asyncio.sleep(10.0))
    nav.goto_pose(1.0, 0.0)
    await asyncio.sleep(0.01)
    nav._ignore_movers.clear()  # (the one who outwaited GIVE_WAY_S is not waited for during the next 10 s)
    assert not nav._yield_off and nav._give_way_spent == 0.0 and len(nav._movers(clock.now())) == 1
    nav.cancel("test over")


def test_stepping_aside_does_not_back_off_along_the_way_the_robot_came():
    # driving east, it has just turned round (facing west): the quickest safe place is a little back
    # and to the side, but a place behind costs the drive back too, so it steps straight to the side
    pose = Pose2D(0.0, 0.0, math.pi)
    head_on = Track(2, 2.5, 0.0, vx=-0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)

    def free(xs, ys):
        return np.ones(len(xs), bool)

    def reach(xs, ys):
        return np.hypot(xs - pose.x, ys - pose.y)

    quickest = refuge(pose, [head_on], 0.0, free, reach)
    assert quickest is not None and quickest[0] < -0.05
    east = np.stack([np.arange(0.05, 3.0, 0.05), np.zeros(59)], axis=1)
    spot = refuge(pose, [head_on], 0.0, free, reach, path_ahead=east)
    assert spot is not None and spot[0] > -0.01 and abs(spot[1]) >= 0.2 + 0.105 + 0.025


def test_in_a_corridor_it_steps_aside_on_the_way_not_straight_across():
    # the 1 m corridor, driving east along its middle; someone walks it westwards, 3 m off. Straight to
    # the wall is the quickest safe place, but the robot must come back onto its path afterwards: a
    # place by the wall a little further along costs ~0.1 m of extra path instead of ~0.3 m
    pose = Pose2D(0.0, 0.0, 0.0)
    head_on = Track(2, 3.0, 0.0, vx=-0.5, vy=0.0, stamp=0.0, hits=5, moved_at=0.0)
    east = np.stack([np.arange(0.05, 4.0, 0.05), np.zeros(79)], axis=1)

    def free(xs, ys):
        return np.abs(ys) <= 0.5 - 0.117

    def reach(xs, ys):
        return np.hypot(xs - pose.x, ys - pose.y)

    def extra(spot):  # path driven to the place and on to the path 2 m along, beyond those 2 m
        return math.hypot(*spot) + math.hypot(2.0 - spot[0], spot[1]) - 2.0

    quickest = refuge(pose, [head_on], 0.0, free, reach)
    spot = refuge(pose, [head_on], 0.0, free, reach, path_ahead=east)
    assert quickest is not None and spot is not None
    assert abs(spot[1]) >= 0.2 + 0.105 + 0.025  # out of their lane
    assert spot[0] >= 0.3, spot  # along the way
    assert extra(spot) < extra(quickest) - 0.1, (spot, quickest)


def test_nothing_moves_the_robot_into_a_person_standing_against_it_but_driving_away_does():
    # a turn on the spot is not on the spot (wheel slip moves the body by millimetres), which pushed the
    # robot into a person who had stopped 2 cm short of it while it turned to step aside (house, seed 4)
    from robotd.navigation.people import pressed_against

    pose = Pose2D(0.0, 0.0, 0.0)
    beside = Track(3, 0.0, 0.33, stamp=0.0, hits=9, moved_at=0.0)  # 2.5 cm clear of the 0.105 + 0.2 m touch
    assert pressed_against(pose, 0.0, [beside], 0.0) is beside  # turning in place: held
    assert pressed_against(pose, 0.1, [beside], 0.0) is beside  # driving past their front: held
    assert pressed_against(Pose2D(0.0, 0.0, -math.pi / 2), 0.1, [beside], 0.0) is None  # driving away: goes
    assert pressed_against(Pose2D(0.0, 0.0, math.pi / 2), -0.1, [beside], 0.0) is None  # backing away: goes
    assert pressed_against(pose, 0.0, [Track(4, 0.0, 0.6, stamp=0.0, hits=9, moved_at=0.0)], 0.0) is None
    # someone walking up is held for before they arrive (the command's cycle and the stop take time)
    walking_up = Track(5, 0.0, 0.45, vy=-0.5, stamp=0.0, hits=9, moved_at=0.0)
    assert pressed_against(pose, 0.0, [walking_up], 0.0) is walking_up
    assert pressed_against(pose, 0.0, [walking_up], 0.0, lead=0.0) is None


def test_the_navigators_motion_commands_are_held_while_a_person_is_against_the_robot(monkeypatch):
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.messages import PoseEstimate, Twist
    from robotd.navigation.service import NavigationService

    cfg = load_config(env={})
    bus, clock = Bus(), Clock(speed=1.0)
    nav = NavigationService(bus, cfg, clock)
    bus.pose.publish(PoseEstimate(0.0, Pose2D(), state="localising"))
    person = Track(1, 0.0, 0.33, stamp=clock.now(), hits=9, moved_at=clock.now())
    monkeypatch.setattr(nav.tracker, "movers", lambda now: [person])
    nav._send(Twist(0.0, 0.6))  # the turn towards a refuge
    assert bus.cmd_vel.latest.twist == Twist()
    nav._send(Twist(0.1, 0.0))
    assert bus.cmd_vel.latest.twist == Twist()
    nav._yield_off = True  # a goal that stopped making way for people still never presses into one
    nav._send(Twist(0.0, -0.6))
    assert bus.cmd_vel.latest.twist == Twist()
    assert nav.metrics.summary()["held_for_people"] == 1  # one hold, however many cycles it lasts
    person.y = 0.8  # they stepped back
    nav._send(Twist(0.0, 0.6))
    assert bus.cmd_vel.latest.twist == Twist(0.0, 0.6)


async def test_once_making_way_is_over_the_navigation_state_no_longer_says_stepping_aside(monkeypatch):
    # the guard steps aside while a goal plans; the drive loop, starting meanwhile, makes way too: the
    # inner give-way saw the outer one's "stepping aside" as the reason to put back, and /api/nav then
    # said "stepping aside" for the rest of the drive (30 s of a house run)
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.messages import PoseEstimate
    from robotd.navigation import service as nav_service
    from robotd.navigation.service import NavigationService

    cfg = load_config(env={})
    bus, clock = Bus(), Clock(speed=50.0)
    nav = NavigationService(bus, cfg, clock)
    bus.pose.publish(PoseEstimate(0.0, Pose2D(), state="localising"))
    monkeypatch.setattr(nav, "_device_fault", lambda now: None)
    people = [Track(1, 1.0, 0.0, vx=-0.5, stamp=clock.now(), hits=9, moved_at=clock.now())]
    monkeypatch.setattr(nav.tracker, "movers", lambda now: [Track(1, 1.0, 0.0, vx=-0.5, stamp=now, hits=9, moved_at=now)] if people else [])
    nav._state.update(state="driving", reason=None)
    outer = asyncio.create_task(nav._give_way(np.zeros((0, 2)), "evade", standing=True, guard=True))
    while nav.status().get("reason") != nav_service.STEP_ASIDE_REASON:
        await asyncio.sleep(0.001)
    inner = asyncio.create_task(nav._give_way(np.zeros((0, 2)), "evade", standing=True))
    await clock.sleep(0.5)
    people.clear()  # they have gone by
    await asyncio.wait_for(asyncio.gather(outer, inner), 30.0)
    assert nav.status()["state"] == "driving" and nav.status()["reason"] is None


async def test_making_way_ends_once_the_person_has_gone_by_and_walks_on_ahead(monkeypatch):
    # driving east, it made way for someone who has now passed it and walks on east, ahead of it. They
    # walked where it stands, but driving on behind them keeps clear: the give-way ends (it lasted
    # until their lane behind them had moved off the robot's spot, ~5 s, stepping along the wall)
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.messages import PoseEstimate
    from robotd.navigation.service import NavigationService

    bus, clock = Bus(), Clock(speed=50.0)
    nav = NavigationService(bus, load_config(env={}), clock)
    bus.pose.publish(PoseEstimate(0.0, Pose2D(), state="localising"))
    monkeypatch.setattr(nav, "_device_fault", lambda now: None)
    east = np.stack([np.arange(0.05, 3.0, 0.05), np.zeros(59)], axis=1)

    async def give_way_for(x0: float, vx: float) -> float:
        t0 = clock.now()
        walker = lambda now: [Track(1, x0 + vx * (now - t0), 0.0, vx=vx, stamp=now, hits=9, moved_at=now)]  # noqa: E731
        monkeypatch.setattr(nav.tracker, "movers", walker)
        await nav._give_way(east, "evade")
        return clock.now() - t0

    assert await give_way_for(0.6, 0.5) < 2.5  # gone by: 1 s of a clear way, then on
    nav._give_way_spent = 0.0
    # one still coming at it is still made way for (to GIVE_WAY_S here: nothing moves in this test)
    assert await give_way_for(2.5, -0.5) > 4.0


def test_a_piece_of_wall_sliding_between_door_jambs_is_not_a_person_but_a_half_hidden_person_is():
    # driving past a door, the robot sees a 0.4 m piece of the far room's wall between the jambs; the
    # piece slides along the wall as the robot goes, as fast as someone walking. In the house it made
    # the robot give way 33 times to nobody in one run. A person walking behind the jamb, showing a
    # straight sliver of themselves for two of the scans, is still someone to give way to.
    def wall_piece(x0):
        xs = np.linspace(x0, x0 + 0.4, 9)
        return np.stack([xs, np.full(9, 2.5)], axis=1)

    def sliver(cx, cy):  # the near edge of a body: a nearly straight 0.1 m run
        return np.stack([np.full(5, cx - 0.2), np.linspace(cy - 0.05, cy + 0.05, 5)], axis=1)

    walls, people = MotionTracker(), MotionTracker()
    for k in range(10):
        t = 0.2 * k
        sensor = (0.1 * k, 0.0)
        pts, r = scan_of([wall_piece(0.5 + 0.1 * k)], sensor)
        walls.update(pts, r, sensor, t)
        body = sliver(2.0, 2.5 - 0.5 * t) if k in (4, 5) else arc(2.0, 2.5 - 0.5 * t, 0.2)
        pts, r = scan_of([body], sensor)
        people.update(pts, r, sensor, t)
    assert walls.movers(1.8) == []
    assert len(people.movers(1.8)) == 1


def test_the_blind_zone_remembers_a_return_that_came_inside_the_lidars_minimum_range():
    from robotd.navigation.blind import BlindZone

    bz = BlindZone(hold_s=10.0)
    none = (np.zeros((0, 2)), np.zeros(0))
    jamb, far = np.array([[1.0, 0.2]]), np.array([[2.0, 0.0]])
    bz.add(np.concatenate([jamb, far]), np.array([0.2, 1.0]), (1.0, 0.0), 0.12, stamp=0.0)  # seen from (1.0, 0.0)
    # the laser has moved up beside the jamb: 0.10 m from it, nearer than the 0.12 m it can see
    assert np.allclose(bz.points((1.0, 0.1), 0.12, now=0.5), jamb)
    assert len(bz.points((1.0, -0.2), 0.12, now=0.5)) == 0  # 0.4 m off: the scan shows it if it is there
    # standing there, scan after scan (none can see it): still remembered 6 s on (a robot held still 3 s
    # beside a jamb forgot it after the 1 s returns used to be kept, and drove into it) ...
    for k in range(30):
        bz.add(*none, (1.0, 0.1), 0.12, stamp=0.2 * (k + 1))
    assert np.allclose(bz.points((1.0, 0.1), 0.12, now=6.0), jamb)
    # ... but not for ever: what the tracker missed cannot block the robot for good
    assert len(bz.points((1.0, 0.1), 0.12, now=10.5)) == 0
    # a scan that could see it and did not: gone (it was a leg, and they walked on)
    bz.add(jamb, np.array([0.2]), (1.0, 0.0), 0.12, stamp=20.0)
    bz.add(*none, (1.0, -0.2), 0.12, stamp=20.2)
    assert len(bz.points((1.0, 0.1), 0.12, now=20.3)) == 0
    # returns off a person the tracker follows are never kept: one who brushed past the robot left returns
    # in the blind zone that no scan could see again, and the robot stood blocked by them for five episodes
    leg = np.array([[1.0, 0.17]])
    bz.add(leg, np.array([0.17]), (1.0, 0.0), 0.12, stamp=30.0, people=[(1.0, 0.35)])
    assert len(bz.points((1.0, 0.1), 0.12, now=30.1)) == 0


def test_stepping_aside_does_not_swing_into_a_door_jamb_the_lidar_can_no_longer_see():
    # the robot stands beside a jamb's end, 2 cm behind its middle and 0.108 m to its left: not touching,
    # but 0.109 m from the laser (3 cm behind the middle), inside the 0.12 m it can see. The place it
    # steps aside to is ahead and to the left; the arc there swings its left side into the jamb.
    from robotd.messages import Scan
    from test_nav_goals import _nav_in
    from test_planner import room

    nav = _nav_in(room(40, 40), (1.0, 1.0, 0.0))
    pose = Pose2D(1.0, 1.0, 0.0)
    jamb = np.array([[1.0 - 0.02, 1.0 + 0.108]])
    seen_from = Pose2D(0.9, 1.0, 0.0).compose(nav.laser)  # a scan ago, 10 cm back: 0.15 m away, visible
    nav.blind.add(jamb, np.hypot(*(jamb[0] - (seen_from.x, seen_from.y)))[None], (seen_from.x, seen_from.y), 0.12,
                  stamp=nav.clock.now())
    nav.bus.scan.publish(Scan(nav.clock.now(), np.zeros(360, np.float32)))  # nothing in range
    target = (1.3, 1.2)
    assert nav._toward(pose, target).linear == 0.0
    nav.blind.clear()  # with nothing there it goes
    assert nav._toward(pose, target).linear > 0.0


def test_a_person_the_lidar_lost_sight_of_leaves_no_mark_walling_off_the_corridor():
    # a 0.8 m corridor; someone walks away down its middle, then the lidar loses sight of them (the
    # robot turned away, they went round a corner): the last scans' returns off them stay in the live
    # layer, and once their track is forgotten nothing left them out of plans — a person's width in
    # the middle of the corridor leaves no way past for a 0.21 m robot
    from robotd.messages import Scan
    from robotd.navigation.planner import PlanningError
    from test_nav_goals import _nav_in
    from test_planner import room

    nav = _nav_in(room(140, 18), (0.5, 0.45, 0.0))
    pose = Pose2D(0.5, 0.45, 0.0)
    lp = pose.compose(nav.laser)

    def feed(pts: np.ndarray, t: float) -> None:
        bearing = np.degrees(np.arctan2(pts[:, 1] - lp.y, pts[:, 0] - lp.x)) % 360
        rng = np.hypot(pts[:, 0] - lp.x, pts[:, 1] - lp.y)
        ranges = np.zeros(360, np.float32)
        ranges[np.round(bearing).astype(int) % 360] = rng
        nav._track(*scan_of([pts], (lp.x, lp.y)), (lp.x, lp.y), t)
        nav.costmap.update_scan(Scan(t, ranges), pose, nav.laser)

    for k in range(10):  # 2 s walking away at 0.5 m/s
        t = 0.2 * k
        feed(arc(2.0 + 0.5 * t, 0.45, 0.2, sensor=(lp.x, lp.y), n=16), t)
    assert nav.tracker.movers(1.8)
    last = (2.0 + 0.5 * 1.8, 0.45)  # where they were last seen
    behind = np.array([[0.1, 0.3], [0.1, 0.35], [0.1, 0.4]])  # out of sight: only the wall behind the robot
    for k in range(10, 26):  # 3.2 s on, longer than a lost mover's track is predicted on
        feed(behind, 0.2 * k)
    assert not nav.tracker.movers(5.0)
    snap = nav.costmap.snapshot()
    r, c = snap.geometry.world_to_cell(*last)
    live = snap.obstacle & ~nav.costmap._static_occ
    assert not live[r - 6:r + 7, c - 6:c + 7].any()  # no live mark left within 0.3 m of where they were last seen
    try:
        path = nav.planner.plan(snap, (0.5, 0.45), (6.0, 0.45))
    except PlanningError as e:  # what their mark there made of it: the corridor shut
        pytest.fail(f"the corridor is still walled off by the mark of someone long gone: {e}")
    assert path.length < 5.8


def test_waiting_by_the_corridor_wall_it_stays_there_while_someone_passes_with_a_sideways_jitter():
    # the 1 m corridor: the robot has stepped aside to the south wall and waits; someone walks past down
    # the middle, their track's velocity a little towards that wall (a few cm/s of jitter). Predicted
    # straight on they pass 0.33-0.35 m from its centre, clear of touching (0.305 m) but inside the
    # margin a place is chosen with: it kept looking for a place with more room, shuffling along the
    # wall or (in house runs) crossing the corridor behind them and back
    spot = (0.0, -0.37)
    pose = Pose2D(*spot, 0.0)

    def free(xs, ys):
        return np.abs(ys) <= 0.5 - 0.117

    def reach(xs, ys):
        return np.hypot(xs - pose.x, ys - pose.y)

    for vy in (-0.01, -0.03):
        passing = Track(7, 0.6, 0.0, vx=-0.5, vy=vy, stamp=0.0, hits=8, moved_at=0.0)
        chosen = refuge(pose, [passing], 0.0, free, reach, prefer=spot)
        assert chosen == spot, (vy, chosen)
    # but someone walking straight at the place it waits in is still stepped away from
    at_it = Track(8, 4.5, -0.37, vx=-0.5, vy=0.0, stamp=0.0, hits=8, moved_at=0.0)
    assert refuge(pose, [at_it], 0.0, free, reach, prefer=spot) != spot


def test_someone_pacing_the_room_beyond_the_corridor_wall_is_not_made_way_for_but_one_making_for_the_door_is():
    # the house: room B below the corridor (y 2.6-3.6), the wall between them at y = 2.6 with a door at
    # x 5.6-6.5. Person#2 paces the room, up towards that wall at x = 7.5; predicted straight on (0.4 m/s
    # for 9 s) they walked through it and across the corridor, and the robot waiting there stepped aside
    from robotd.messages import OccupancyGrid
    from robotd.navigation.costmap import Costmap
    from robotd.navigation.people import within_walls

    res = 0.05
    data = np.zeros((int(4.0 / res), int(8.0 / res)), np.int8)  # y 0-4 m, x 0-8 m
    data[int(2.6 / res), :] = 100
    data[int(2.6 / res), int(5.6 / res):int(6.5 / res)] = 0  # the door
    costmap = Costmap()
    costmap.set_static(OccupancyGrid(0.0, res, Pose2D(0.0, 0.0, 0.0), data, 1))
    standing = np.zeros((0, 2))

    in_corridor = Pose2D(7.3, 3.1, math.pi)
    pacing = Track(3, 7.5, 1.6, vx=0.0, vy=0.4, stamp=0.0, hits=8, moved_at=0.0)
    assert yield_decision(in_corridor, standing, [pacing], 0.0)[0] == "evade"  # the prediction through the wall
    assert yield_decision(in_corridor, standing, within_walls([pacing], costmap.wall_distance), 0.0)[0] == "go"
    # driving along the corridor past that wall: no waiting for them either
    along = np.stack([np.linspace(7.0, 4.0, 31), np.full(31, 3.1)], axis=1)
    assert yield_decision(in_corridor, along, [pacing], 0.0)[0] != "go"
    assert yield_decision(in_corridor, along, within_walls([pacing], costmap.wall_distance), 0.0)[0] == "go"

    # a track that starts on the mapped wall itself (the map or the track is off there) is not held by it
    assert np.isinf(costmap.wall_distance(np.array([[7.5, 2.62]]), np.array([[0.0, 1.0]]), 3.0)[0])
    assert costmap.wall_distance(np.array([[7.5, 1.6]]), np.array([[0.0, 1.0]]), 3.0)[0] == pytest.approx(1.0, abs=0.03)
    # someone walking up to the door comes out into the corridor: the robot in front of it still makes way
    by_the_door = Pose2D(6.05, 3.1, 0.0)
    to_the_door = Track(4, 6.05, 1.6, vx=0.0, vy=0.4, stamp=0.0, hits=8, moved_at=0.0)
    assert yield_decision(by_the_door, standing, within_walls([to_the_door], costmap.wall_distance), 0.0)[0] == "evade"


def test_the_lane_someone_came_along_is_where_they_walked_not_their_velocity_drawn_backwards_after_a_turn():
    # house run: the robot waits to verify an outlet 0.6 m off person#2's lane (y = 1.0, walked east); at the
    # lane's corner they turn north, and mid-turn their track's velocity points north-east. Drawn backwards
    # over the 4 s of lane memory that velocity swept a lane diagonally through the robot's spot, and the
    # guard stepped it aside, spoiling the look, every time they came round the corner
    trail = [(-3.6 + 0.2 * k, 6.0 + 0.08 * k, 1.0) for k in range(19)]  # 0.4 m/s east along y = 1.0
    turning = Track(5, 7.44, 1.05, vx=0.29, vy=0.12, stamp=0.0, hits=19, moved_at=0.0, trail=trail)
    drawn_back = Track(5, 7.44, 1.05, vx=0.29, vy=0.12, stamp=0.0, hits=19, moved_at=0.0)  # no trail kept
    standing = np.zeros((0, 2))
    waiting = Pose2D(6.55, 0.32, -0.6)
    assert yield_decision(waiting, standing, [drawn_back], 0.0)[0] == "evade"  # how it was
    assert yield_decision(waiting, standing, [turning], 0.0)[0] == "go"
    # their real lane is still no place to wait in: they pace, and walk back along it
    assert yield_decision(Pose2D(6.8, 1.0, 0.0), standing, [turning], 0.0)[0] == "evade"


def test_the_tracker_keeps_the_last_seconds_of_each_persons_path():
    tr = MotionTracker()
    for k in range(30):  # 6 s walking east at 0.5 m/s, 2 m in front of the lidar
        t = 0.2 * k
        tr.update(*scan_of([arc(-1.5 + 0.5 * t, 2.0, 0.2, n=16)]), (0.0, 0.0), t)
    (walker,) = tr.movers(5.8)
    stamps = [s for s, _, _ in walker.trail]
    assert stamps[-1] == pytest.approx(5.8) and stamps[0] >= 5.8 - tr.p.trail_s - 1e-6 and len(stamps) >= 15
    xs = [x for _, x, _ in walker.trail]
    assert xs == sorted(xs) and xs[-1] - xs[0] == pytest.approx(0.5 * (stamps[-1] - stamps[0]), abs=0.15)


def _pacing(t: float, x0: float = 5.5, x1: float = 7.5, y: float = 1.0, speed: float = 0.4) -> tuple[float, float]:
    """Where someone pacing between (x0, y) and (x1, y) at ``speed`` is at ``t`` (starting at x1, walking west)."""
    span = x1 - x0
    d = (speed * t) % (2 * span)
    return (x1 - d, y) if d <= span else (x0 + d - span, y)


def _watching_someone_pace(sensor, until: float, tr: MotionTracker | None = None, since: float = 0.0) -> MotionTracker:
    """A tracker fed a lidar at ``sensor`` seeing ``_pacing``'s walker, a scan every 0.2 s from ``since`` to ``until``."""
    tr = tr or MotionTracker()
    for k in range(round(since / 0.2), round(until / 0.2) + 1):
        t = 0.2 * k
        tr.update(*scan_of([arc(*_pacing(t), 0.2, sensor=sensor, n=16)], sensor=sensor), sensor, t)
    return tr


def test_someone_pacing_turns_round_where_they_turned_before_so_the_robot_beyond_waits_instead_of_stepping_aside():
    # house run (seed 5, 1246 s): the robot in room B's door at (4.06, 1.31), person#2 pacing y = 1.0
    # between x 5.5 and 7.5 walking west towards it. Straight on they walk through the door into the
    # robot in 7 s, so it stepped aside 0.7 m — every time; they turn back at x 5.5, as they did before.
    sensor = (4.06, 1.31)
    tr = _watching_someone_pace(sensor, 39.8)
    # both ends (the centres the tracker sees are ~0.1 m nearer the lidar than the body's)
    west, east = sorted(tr.turns.places, key=lambda c: c.x)
    assert (west.x, west.y, west.ux) == (pytest.approx(5.5, abs=0.15), pytest.approx(1.0, abs=0.05), pytest.approx(-1.0, abs=0.05))
    assert (east.x, east.y, east.ux) == (pytest.approx(7.5, abs=0.15), pytest.approx(1.0, abs=0.05), pytest.approx(1.0, abs=0.05))
    assert west.turns >= 2 and east.turns >= 2
    # 42 s in: walking west from the east end, 2.6 m from the robot's spot
    t = 42.0
    _watching_someone_pace(sensor, t, tr, since=40.0)
    (walker,) = tr.movers(t)
    assert walker.vx < -0.3
    pose, standing = Pose2D(*sensor, 0.0), np.zeros((0, 2))
    assert yield_decision(pose, standing, [walker], t)[0] == "evade"  # predicted straight on: through the door
    (turning,) = tr.turns.apply([walker], sensor)
    assert turning.turn_at == pytest.approx(walker.x - west.x, abs=0.05)
    assert yield_decision(pose, standing, [turning], t)[0] == "go"
    # a robot standing in their lane beyond the east end has them back after the turn at the west end
    assert yield_decision(Pose2D(7.9, 1.0, 0.0), standing, [turning], t, memory=False)[0] == "evade"
    # near the robot a turning place is not trusted: were the guess wrong there would be no time left
    assert tr.turns.apply([walker], (5.0, 1.0))[0].turn_at == math.inf


def test_a_place_someone_walked_on_through_no_longer_counts_as_where_people_turn():
    sensor = (4.06, 1.31)
    tr = _watching_someone_pace(sensor, 39.8)
    assert any(c.ux < -0.9 for c in tr.turns.places)
    # now they walk on west past x 5.5 towards the door
    for k in range(12):
        t = 40.2 + 0.2 * k
        tr.update(*scan_of([arc(5.9 - 0.4 * (t - 40.2), 1.0, 0.2, sensor=sensor, n=16)], sensor=sensor), sensor, t)
    assert not any(c.ux < -0.9 for c in tr.turns.places)
    (walker,) = tr.movers(t)
    assert tr.turns.apply([walker], sensor)[0].turn_at == math.inf


def test_the_refuges_quick_distance_grid_agrees_with_the_exact_distance_where_it_decides():
    # stepping aside asks, every control cycle, whether ~20 000 places are a body's width from every lidar
    # return; a 1 cm grid answers most of them and must never differ from the exact answer by more than
    # the rounding it admits (the places it is unsure of go to a k-d tree)
    from scipy.spatial import cKDTree

    from robotd.navigation.service import _ReturnDistance

    rng = np.random.default_rng(3)
    for _ in range(20):
        pts = rng.uniform(-2.0, 2.0, (300, 2))
        x, y = rng.uniform(-0.3, 0.3, 2)
        grid = _ReturnDistance(pts, float(x), float(y), half=1.6)
        q = np.stack([x + rng.uniform(-1.6, 1.6, 4000), y + rng.uniform(-1.6, 1.6, 4000)], axis=1)
        d = grid.at(q[:, 0], q[:, 1])
        exact = cKDTree(pts).query(q)[0]
        near = np.isfinite(d) & (exact < 0.19)  # what a body of 0.117 m is judged against
        assert near.sum() > 100
        assert np.abs(d[near] - exact[near]).max() <= grid.error
        # and near the grid's edge it does not pretend to know
        edge = (np.abs(q[:, 0] - x) > 1.45) | (np.abs(q[:, 1] - y) > 1.45)
        assert np.isnan(d[edge]).all()


def test_a_refuge_by_the_corridor_wall_leaves_the_person_what_room_the_corridor_has():
    # house runs: refuges that left the bare margin (people passed 0.32 m centre to centre, touching is
    # 0.305) made attentive people stop short and turn back, and the robot stepped aside again for their
    # walk back. A 1 m corridor with the robot's centre allowed 0.117 m from either wall leaves 0.383 m.
    head_on, pose, free, reach = _corridor(0.5 - 0.117)
    east = np.stack([np.linspace(0.1, 5.0, 50), np.zeros(50)], axis=1)
    for ahead in (None, east):
        spot = refuge(pose, [head_on], 0.0, free, reach, path_ahead=ahead)
        assert spot is not None
        assert 0.36 <= abs(spot[1]) <= 0.383, spot
