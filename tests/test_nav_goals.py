"""The navigation service's goal logic on known grids and scripted sightings (no simulator)."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from robotd.messages import Pose2D
from robotd.navigation.costmap import grid_from_ascii
from test_planner import room


def _nav_in(rows, at, speed=1.0):
    """A NavigationService on the static map ``rows`` (grid_from_ascii), its robot localised at ``at``."""
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.messages import PoseEstimate
    from robotd.navigation.service import NavigationService

    nav = NavigationService(Bus(), load_config(env={}), Clock(speed=speed))
    nav.costmap.set_static(grid_from_ascii(rows))
    nav.bus.pose.publish(PoseEstimate(0.0, Pose2D(*at), state="localising"))
    return nav


async def test_go_to_a_class_picks_the_one_nearest_by_path_not_through_the_wall():
    # "go to the trash" with two cans: one 1.5 m away behind a wall (7 m round by the door), one 2.5 m
    # away in the same room; the straight line picks the wrong one
    from types import SimpleNamespace

    # 6 m × 5 m; a wall across at y = 2.5 m with a door at the far right (x 5.2–5.8)
    nav = _nav_in(room(120, 100, [(48, 0, 52, 104)]), (1.0, 3.2, 0.0))
    cans = [SimpleNamespace(name="trash_can#1", x=1.0, y=1.7, confidence=0.9),   # through the wall
            SimpleNamespace(name="trash_can#2", x=3.5, y=3.5, confidence=0.9)]   # same room
    nav.attach_objects(SimpleNamespace(of_class=lambda cls, include_missing=False: list(cans)))
    assert nav._best_of_class("trash_can") == "trash_can#1"  # the straight-line choice this replaces
    assert await nav._nearest_of_class("trash_can") == "trash_can#2"
    # and with the near one in reach (the wall gone) it is chosen
    nav.costmap.set_static(dataclasses.replace(grid_from_ascii(room(120, 100)), version=2))  # a new map
    assert await nav._nearest_of_class("trash_can") == "trash_can#1"


def _can_ahead():
    """A sighting of _verifying_nav's can from its stand-off: dead ahead, its near side 0.36 m off (centre 0.5 m)."""
    from types import SimpleNamespace

    return Pose2D(0.5, 0.0, 0.0), SimpleNamespace(bearing=0.0, distance=0.36, map_position=(1.0, 0.0))


def _verifying_nav(monkeypatch, looks):
    """A NavigationService whose driving and turning are no-ops and whose camera answers ``looks`` in turn."""
    from types import SimpleNamespace

    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.navigation.service import NavigationService

    nav = NavigationService(Bus(), load_config(env={}), Clock(speed=100.0))
    can = SimpleNamespace(name="trash_can#1", cls="trash_can", x=1.0, y=0.0, state="present", confidence=0.9)
    missing = []
    nav.attach_objects(SimpleNamespace(get=lambda name: can, mark_missing=lambda name, why: missing.append(why)))

    async def nothing(*a, **k):
        return None

    async def look(*a, **k):
        return looks.pop(0) if looks else None

    monkeypatch.setattr(nav, "_standoff", lambda ox, oy: asyncio.sleep(0, Pose2D(0.5, 0.0, 0.0)))
    for name in ("_drive_to", "_align", "_rotate_to"):
        monkeypatch.setattr(nav, name, nothing)
    monkeypatch.setattr(nav, "_look_for", look)
    monkeypatch.setattr(nav, "_pose", lambda: Pose2D(0.5, 0.0, 0.0))
    return nav, missing


async def test_an_arrival_is_claimed_only_when_the_camera_confirms_the_object_ahead(monkeypatch):
    from robotd.navigation.service import NavFailure

    ahead = _can_ahead()
    # seen on arrival, then nothing once it has turned to face it: it must not call that a success
    nav, missing = _verifying_nav(monkeypatch, [ahead])
    with pytest.raises(NavFailure):
        await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest.get("state") != "succeeded"
    assert missing  # it went back, did not find it there, and says so
    # a frame or two missed in the short look: the longer look that follows confirms it
    nav, missing = _verifying_nav(monkeypatch, [ahead, None, ahead])
    await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest["state"] == "succeeded" and not missing


async def test_an_arrival_is_claimed_only_inside_the_stand_off_ring_the_alignment_aims_for(monkeypatch):
    # the can's centre 0.59 m ahead as the detector measures it (a few cm of range noise: maybe 0.64 m
    # in truth): the old check accepted up to 0.60 and "succeeded" 0.66 m from a robot in the house run
    from types import SimpleNamespace

    from robotd.navigation.service import NavFailure

    def seen_at(d):
        return (Pose2D(0.5, 0.0, 0.0), SimpleNamespace(bearing=0.0, distance=d - 0.14, map_position=(0.5 + d, 0.0)))

    nav, _ = _verifying_nav(monkeypatch, [seen_at(0.59)] * 20)  # (alignment is a no-op here)
    with pytest.raises(NavFailure, match="could not confirm"):
        await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest.get("state") != "succeeded"
    nav, _ = _verifying_nav(monkeypatch, [seen_at(0.55)] * 3)
    await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest["state"] == "succeeded"


async def test_an_object_seen_only_after_turning_is_faced_and_confirmed_before_success(monkeypatch):
    # not in view on arrival; turning 0.5 rad, the camera sees it 29° off and 0.59 m away. That
    # used to be claimed from the turned pose on the second approach ("succeeded" 0.67 m from a
    # robot, not facing it); it must be aligned to and confirmed like any other sighting
    from types import SimpleNamespace

    from robotd.navigation.service import NavFailure

    off = (Pose2D(0.5, 0.0, 0.0), SimpleNamespace(bearing=0.5, distance=0.45, map_position=(1.02, 0.3)))
    nav, _ = _verifying_nav(monkeypatch, [None, off] * 20)  # (alignment is a no-op here: it stays off)
    with pytest.raises(NavFailure):
        await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest.get("state") != "succeeded"


async def test_a_stand_off_that_stays_taken_is_swapped_for_another_round_the_object(monkeypatch):
    # the stand-off stayed "in or too close to an obstacle" through the wait and the recoveries (a
    # house run: the can stood nearer than remembered) and the goal failed 0.3 m from the can

    from robotd.navigation.service import GoalBlocked

    ahead = _can_ahead()
    nav, _ = _verifying_nav(monkeypatch, [ahead] * 3)
    drives = []

    async def drive(goal, theta, **kw):
        drives.append(goal)
        if len(drives) == 1:
            raise GoalBlocked("no path: the goal (0.50, 0.00) is in or too close to an obstacle")

    monkeypatch.setattr(nav, "_drive_to", drive)
    await nav._goto_object("trash_can#1")
    assert len(drives) == 2 and nav.bus.nav.latest["state"] == "succeeded"


async def test_no_reachable_stand_off_clears_the_live_obstacles_and_tries_once_more(monkeypatch):
    from robotd.navigation.service import NavFailure

    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0), speed=100.0)
    calls, cleared = [], []
    real = nav._choose_standoff

    def choose(*a):
        calls.append(a)
        if len(calls) == 1:  # the first look: walled off (by the live layer, say)
            raise NavFailure("no free spot 0.4–0.6 m from the object")
        return real(*a)

    monkeypatch.setattr(nav, "_choose_standoff", choose)
    monkeypatch.setattr(nav.costmap, "clear_live", lambda: cleared.append(True))
    spot = await nav._standoff(2.0, 1.5)
    assert cleared and len(calls) == 2
    assert 0.4 - 1e-6 <= ((spot.x - 2.0) ** 2 + (spot.y - 1.5) ** 2) ** 0.5 <= 0.6 + 1e-6
    # walled off for real: still a clear failure, after the one retry
    calls.clear()

    def walled_off(*a):
        calls.append(a)
        raise NavFailure("no free spot")

    monkeypatch.setattr(nav, "_choose_standoff", walled_off)
    with pytest.raises(NavFailure, match="no free spot"):
        await nav._standoff(2.0, 1.5)
    assert len(calls) == 2


def _goal_taken(nav, monkeypatch, plans: int):
    """From now on the planner finds the goal (3.0, 1.5) taken for ``plans`` attempts (someone stands
    there), then plans as usual; returns the countdown and the stand-in planner."""
    from robotd.navigation.planner import PlanningError

    real, taken = nav.planner.plan, {"plans": plans}

    def plan(*a):
        if taken["plans"] > 0:
            taken["plans"] -= 1
            raise PlanningError("the goal (3.00, 1.50) is in or too close to an obstacle", goal_blocked=True)
        return real(*a)

    monkeypatch.setattr(nav.planner, "plan", plan)
    return taken, plan


async def test_a_goal_someone_stops_on_is_waited_for_not_given_up(monkeypatch):
    # the robot had a path; then a person stopped on the goal spot. Clearing the live layer, turning
    # or backing up cannot help, and four of them used to fail the goal in seconds ("in or too close
    # to an obstacle"): it waits (bounded) for the spot to come free, then drives on
    from robotd.navigation.service import NavFailure

    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0), speed=100.0)
    goal = Pose2D(3.0, 1.5, 0.0)
    recoveries = []

    async def recover(attempt, why):
        recoveries.append(why)

    monkeypatch.setattr(nav, "_recover", recover)
    real = nav.planner.plan
    assert (await nav._plan_or_recover(goal, 0, 4)).length > 1.9  # a path: the goal was free
    taken, plan = _goal_taken(nav, monkeypatch, 6)  # the person stands there for six planning attempts (3 s)
    path = await nav._plan_or_recover(goal, 0, 4)
    assert taken["plans"] == 0 and path.length > 1.9 and not recoveries
    # someone who never moves: after the wait, the usual bounded recoveries, then a clear failure
    taken["plans"] = 10**6
    with pytest.raises(NavFailure, match="too close to an obstacle"):
        await nav._plan_or_recover(goal, 0, 4)
    assert len(recoveries) == 4
    # nor is a goal allowed no recoveries (a frontier while searching: another one will do)
    recoveries.clear()
    monkeypatch.setattr(nav.planner, "plan", real)
    assert (await nav._plan_or_recover(Pose2D(2.5, 1.5, 0.0), 0, 4)).length > 1.4
    monkeypatch.setattr(nav.planner, "plan", plan)
    t0 = nav.clock.now()
    with pytest.raises(NavFailure):
        await nav._plan_or_recover(Pose2D(2.5, 1.5, 0.0), 0, 0)
    assert nav.clock.now() - t0 < 1.0 and not recoveries
    # a goal that never had a path (sent into a wall) is not waited for
    recoveries.clear()
    nav._planned_goal = None
    t0 = nav.clock.now()
    with pytest.raises(NavFailure):
        await nav._plan_or_recover(Pose2D(0.0, 0.0, 0.0), 0, 4)
    assert len(recoveries) == 4 and nav.clock.now() - t0 < nav.cfg.navigation.goal_taken_wait_s


async def test_once_the_taken_goal_comes_free_the_navigation_state_says_driving_with_no_stale_reason(monkeypatch):
    # /api/nav said "driving: waiting for the goal to come free" for the whole drive after such a wait
    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0), speed=100.0)
    monkeypatch.setattr(nav, "_device_fault", lambda now: None)
    goal = Pose2D(3.0, 1.5, 0.0)
    assert (await nav._plan_or_recover(goal, 0, 4)).length > 1.9  # it had a path
    taken, _ = _goal_taken(nav, monkeypatch, 4)
    drive = asyncio.create_task(nav._drive_to(goal, None))
    seen = set()
    while nav.status()["state"] != "driving":
        seen.add(nav.status()["state"])
        await asyncio.sleep(0.001)
    assert "recovering" in seen and taken["plans"] == 0
    assert nav.status()["reason"] is None
    drive.cancel()
    with pytest.raises(asyncio.CancelledError):
        await drive


async def test_the_robot_keeps_driving_while_a_new_stand_off_is_chosen_for_a_moved_object(monkeypatch):
    # the object map moves the target while the robot drives there; choosing the new stand-off (slow on
    # a Pi, or with the cores busy) must not leave the wheels without commands: the motion service's
    # dead-man would stop a moving robot after 0.5 s of silence. It goes on along the old path meanwhile.
    import math
    import time
    from types import SimpleNamespace

    import numpy as np

    from robotd.messages import PoseEstimate, Scan

    nav = _nav_in(room(80, 80), (0.8, 1.0, 0.0), speed=2.0)
    clock = nav.clock
    can = SimpleNamespace(name="trash_can#1", x=2.6, y=1.0)
    nav.attach_objects(SimpleNamespace(get=lambda name: can))

    async def robot():
        # the wheels: integrate the newest navigation command (none after its timeout, as the motion
        # service does); an empty scan every cycle keeps the lidar fresh
        pose, last = Pose2D(0.8, 1.0, 0.0), clock.now()
        while True:
            await clock.sleep(0.05)
            now = clock.now()
            dt, last = now - last, now
            cmd = nav.bus.cmd_vel.latest
            if cmd is not None and now - cmd.stamp <= cmd.timeout:
                th = pose.theta + cmd.twist.angular * dt
                pose = Pose2D(pose.x + cmd.twist.linear * dt * math.cos(th), pose.y + cmd.twist.linear * dt * math.sin(th), th)
            nav.bus.pose.publish(PoseEstimate(now, pose, state="localising"))
            nav.bus.scan.publish(Scan(now - 0.05, np.zeros(360, np.float32)))
            if pose.x > 1.4 and can.y == 1.0:
                can.y = 2.6  # seen elsewhere: the object map moves it

    real = nav._choose_standoff

    def slow_choice(*a):
        time.sleep(1.0)  # 2 s of this clock
        return real(*a)

    wheels = asyncio.create_task(robot())
    try:
        await clock.sleep(0.2)
        goal = await nav._standoff(can.x, can.y)
        monkeypatch.setattr(nav, "_choose_standoff", slow_choice)
        sent: list[tuple[float, float]] = []
        publish = nav.bus.cmd_vel.publish

        def record(cmd):
            sent.append((cmd.stamp, cmd.twist.linear))
            publish(cmd)

        monkeypatch.setattr(nav.bus.cmd_vel, "publish", record)
        await asyncio.wait_for(nav._drive_to(goal, goal.theta, follow=(can.name, can.x, can.y)), 60.0)
    finally:
        wheels.cancel()
    assert can.y == 2.6  # it did move while the robot drove
    p = nav._pose()
    assert 0.4 - 0.05 <= math.hypot(p.x - can.x, p.y - can.y) <= 0.6 + 0.05  # at the new stand-off
    # no gap in the commands as long as 2 s, while the robot was moving (the old code went silent
    # for the whole choice)
    gaps = [b[0] - a[0] for a, b in zip(sent, sent[1:]) if a[1] != 0.0]
    assert max(gaps) < 1.0, max(gaps)


async def test_exploring_does_not_look_around_again_where_it_already_has(monkeypatch):
    # drives to frontiers cut short (people in the way, or a frontier the lidar cannot resolve beside
    # the robot) left it where it had just turned once round, and it turned again: 12 s each time,
    # 150 s of a house search spent within half a metre of one spot
    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0), speed=100.0)
    spins, goals = [], [(1.6, 1.0, 0.6), (1.0, 1.6, 0.6), (3.0, 2.0, 2.3), (0.4, 1.2, 0.7)]  # (x, y, the way there)

    async def spin():
        spins.append(nav._pose())

    async def drive(goal, theta, **kw):
        if goal.x == 3.0:  # the one frontier it gets to: somewhere new to look around
            nav.bus.pose.publish(dataclasses.replace(nav.bus.pose.latest, pose=Pose2D(goal.x, goal.y, 0.0)))

    monkeypatch.setattr(nav, "_spin", spin)
    monkeypatch.setattr(nav, "_drive_to", drive)
    monkeypatch.setattr(nav, "_choose_frontier", lambda snap, start: goals.pop(0) if goals else None)
    monkeypatch.setattr(nav, "_choose_viewpoint", lambda snap, start: None)
    assert await nav._explore(None) is None
    assert [(p.x, p.y) for p in spins] == [(1.0, 1.0), (3.0, 2.0)]


async def test_the_final_alignment_creeps_only_out_of_the_band_and_only_to_just_inside_it(monkeypatch):
    # the drive stops up to two goal tolerances short of the stand-off (0.5 m): at 0.54 m from the
    # can's centre it is well inside the arrival band (0.43–0.57) and must stay put; at 0.62 m it
    # creeps in, but to 0.54 m, not all the way to 0.5 (that creep was ~7 cm of every goal's path)
    from types import SimpleNamespace

    nav = _nav_in(room(40, 40), (0.0, 0.0, 0.0))
    creeps = []

    async def rotate(*a, **k):
        return None

    async def straight(d):
        creeps.append(d)

    monkeypatch.setattr(nav, "_rotate_to", rotate)
    monkeypatch.setattr(nav, "_straight", straight)
    robot = Pose2D(0.0, 0.0, 0.0)
    for centre, expected in ((0.54, None), (0.46, None), (0.62, 0.08), (0.36, -0.10)):
        creeps.clear()
        await nav._align((robot, SimpleNamespace(bearing=0.0, distance=centre - 0.14, map_position=(centre, 0.0))))
        if expected is None:
            assert creeps == []
        else:
            assert len(creeps) == 1 and creeps[0] == pytest.approx(expected, abs=1e-6)


async def test_the_arrival_look_judges_the_median_of_three_ranges_not_the_first(monkeypatch):
    # 3 cm of range noise a frame: one frame's range put a can at 0.58 m (outside the band) that two
    # of three frames put at 0.52; the first-frame answer sent the robot creeping back and forth
    from robotd.messages import Detection, Detections

    nav = _nav_in(room(40, 40), (0.0, 0.0, 0.0))
    robot = Pose2D(0.0, 0.0, 0.0)

    async def camera():
        for i, x in enumerate((0.58, 0.51, 0.53, 0.70)):
            await asyncio.sleep(0.01)
            nav.bus.detections.publish(Detections(stamp=0.0, frame_seq=i, robot_pose=robot, items=(
                Detection("trash_can", 0.9, (0, 0, 10, 10), 0.0, x - 0.14, (x, 0.0)),)))

    feed = asyncio.create_task(camera())
    seen = await nav._look_for("trash_can#1", "trash_can", 0.5, 0.0, seconds=5.0)
    await feed
    assert seen is not None and seen[1].map_position == (0.53, 0.0)  # the median of the first three


def test_the_stand_off_for_an_outlet_on_a_wall_is_on_the_side_the_robot_has_seen_not_behind_the_wall():
    # a 2 m room whose east wall holds an outlet; behind the wall the map is unknown, and a stretch of
    # that wall the lidar never saw leaves a way round through the unknown. People walked past the
    # outlet (traffic), which makes every spot in front of it cost more: the far side of the wall, never
    # seen, must still not win (a house run drove round every room for 3 minutes looking for a way there)
    import numpy as np

    rows = []
    for r in range(40):
        row = []
        for c in range(80):
            if c > 40:
                row.append("?")
            elif r in (0, 39) or c == 0:
                row.append("#")
            elif c == 40:
                row.append("?" if 2 <= r <= 9 else "#")  # the wall's unseen stretch
            else:
                row.append(".")
        rows.append("".join(row))
    nav = _nav_in(rows, (0.6, 0.5, 0.0))
    snap = nav.costmap.snapshot()
    traffic = np.zeros_like(snap.obstacle)
    geo = snap.geometry
    (r0, c0), (r1, c1) = geo.world_to_cell(1.3, 0.05), geo.world_to_cell(1.95, 1.95)
    traffic[min(r0, r1):max(r0, r1) + 1, c0:c1 + 1] = True  # people walked by along the inside of the wall
    snap = dataclasses.replace(snap, traffic=traffic)
    ox, oy = 1.99, 0.475  # on the wall's inside face
    n = nav.cfg.navigation
    goal = nav._choose_standoff(snap, (0.6, 0.5), ox, oy, n.standoff, n.standoff_min, n.standoff_max)
    assert goal.x < 1.95, goal  # in the room, facing the outlet
    assert abs(goal.theta) < 0.6


async def test_a_search_drives_to_a_frontier_through_mapped_floor_not_through_a_stretch_of_wall_not_yet_seen():
    # two rooms joined by a door at the bottom; of the wall between them a stretch has not been seen yet
    # ("?"), and so has the top of the far room. The frontier there is 1 m away through that stretch and
    # 2.4 m round by the door. A drive through the unseen stretch meets the wall (a house search drove into a
    # room with no way through and gave the frontier up), so exploration plans through mapped floor only.
    import numpy as np

    rows = []
    for r in range(40):
        row = []
        for c in range(60):
            if r in (0, 39) or c in (0, 59):
                row.append("#")
            elif c == 30:
                row.append("?" if 2 <= r <= 16 else ("." if 26 <= r <= 37 else "#"))
            elif c > 30 and r <= 17:
                row.append("?")
            else:
                row.append(".")
        rows.append("".join(row))
    nav = _nav_in(rows, (1.0, 1.6, 0.0))
    nav._known_only = True  # as _explore sets it for the drive to a frontier
    path = await nav._plan(Pose2D(2.0, 1.05, 0.0))
    snap = nav._last_snap
    rc = snap.geometry.cells(path.points)
    near_start = np.hypot(path.points[:, 0] - 1.0, path.points[:, 1] - 1.6) <= 0.5
    assert (snap.known[rc[:, 0], rc[:, 1]] | near_start).all()
    assert path.length > 2.0  # round by the door (2.4 m)
    nav._known_only = False  # any other goal may still cross unknown floor
    assert (await nav._plan(Pose2D(2.0, 1.05, 0.0))).length < 1.6


async def test_people_moving_the_robot_aside_during_every_look_do_not_make_the_object_missing(monkeypatch):
    # each look at the stand-off is spoilt: someone walks by and the guard moves the robot aside while it
    # looks (nothing seen). After the last try that says nothing about the can: it must not be marked missing
    from robotd.navigation.service import NavFailure, NotFoundThere

    nav, missing = _verifying_nav(monkeypatch, [])

    async def spoilt_look(*a, **k):
        nav._displaced += 1
        return None

    monkeypatch.setattr(nav, "_look_for", spoilt_look)
    with pytest.raises(NavFailure, match="people kept making the robot step aside") as e:
        await nav._goto_object("trash_can#1")
    assert not isinstance(e.value, NotFoundThere)
    assert not missing


async def test_no_arrival_is_claimed_while_the_guard_is_stepping_the_robot_aside(monkeypatch):
    # a house run: during the confirming look someone came and the guard began stepping the robot aside;
    # the look ended with the bottle in view and the goal "succeeded" - then the step aside turned the robot
    # 58° away from it (the guard counts a step aside only once it is over). It must look again after it

    ahead = _can_ahead()
    nav, missing = _verifying_nav(monkeypatch, [])
    looks = []

    async def look(*a, **k):
        looks.append(nav._guard_active)
        if len(looks) == 2:  # the confirming look after the alignment: the guard takes the wheels
            nav._guard_active = True
            asyncio.get_running_loop().call_later(0.05, setattr, nav, "_guard_active", False)
        return ahead

    claimed = []
    set_state = nav._set

    def spy(state, **kw):
        if state == "succeeded":
            claimed.append(nav._guard_active)
        set_state(state, **kw)

    monkeypatch.setattr(nav, "_look_for", look)
    monkeypatch.setattr(nav, "_set", spy)
    await nav._goto_object("trash_can#1")
    assert claimed == [False]  # one arrival claimed, once the step aside was over
    assert len(looks) > 2 and not any(looks[2:])  # looked again, from where the step aside left it
    assert not missing


async def test_a_look_spoilt_by_people_as_the_give_way_budget_runs_out_gets_one_more_try(monkeypatch):
    # a house run: the guard kept stepping the robot aside for someone pacing past the stand-off, spoiling
    # every look; the goal failed half a second after the give-way budget ran out - when the guard would
    # have made way for no one any more and a look could no longer be spoilt

    ahead = _can_ahead()
    nav, missing = _verifying_nav(monkeypatch, [])
    looks = []

    async def look(*a, **k):
        looks.append(nav._yield_off)
        if len(looks) <= 9:  # every look of the three tries (ahead, then turned either way): the guard moves it
            nav._displaced += 1
            if len(looks) == 9:
                nav._yield_off = True  # ... and with that the goal's patience for people is spent
            return None
        return ahead

    monkeypatch.setattr(nav, "_look_for", look)
    await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest["state"] == "succeeded" and not missing
    # with patience left, three spoilt tries are still the end (the existing bound), not an endless loop
    from robotd.navigation.service import NavFailure

    nav, missing = _verifying_nav(monkeypatch, [])

    async def always_spoilt(*a, **k):
        nav._displaced += 1
        nav._yield_off = True
        return None

    monkeypatch.setattr(nav, "_look_for", always_spoilt)
    with pytest.raises(NavFailure, match="people kept making the robot step aside"):
        await nav._goto_object("trash_can#1")
    assert not missing


async def test_looks_spoilt_by_people_are_tried_again_while_the_give_way_budget_lasts(monkeypatch):
    # a house run: someone pacing the end of their lane 2 m off made the guard step the robot aside during
    # three looks in a row; the goal failed "people kept making the robot step aside" 66 s in, with the
    # give-way budget (what bounds the time people may cost a goal) unspent. The fourth look sees the can
    ahead = _can_ahead()
    nav, missing = _verifying_nav(monkeypatch, [])
    looks = []

    async def look(*a, **k):
        looks.append(nav._yield_off)
        if len(looks) <= 12:  # four tries' looks (ahead, then turned either way), each one spoilt
            nav._displaced += 1
            return None
        return ahead

    monkeypatch.setattr(nav, "_look_for", look)
    await nav._goto_object("trash_can#1")
    assert nav.bus.nav.latest["state"] == "succeeded" and not missing
    assert not any(looks)  # all with the budget unspent: the guard still made way for people


async def test_a_search_gives_up_a_frontier_it_keeps_driving_towards_without_getting_there(monkeypatch):
    # a house search chased a frontier 3.4 m away for four minutes (36 m driven, the bench's time-out): each
    # plan through unmapped floor ended at a wall and the next one tried another way round. A frontier the
    # robot has driven several times its distance towards is given up, and the search goes on
    from types import SimpleNamespace

    nav, _ = _verifying_nav(monkeypatch, [])
    where = SimpleNamespace(x=0.0, step=0.05, odometer=0.0)
    monkeypatch.setattr(nav, "_pose", lambda: Pose2D(where.x, 0.0, 0.0))
    frontiers = [(2.0, 0.0, 2.0)]  # one frontier 2 m away (x, y, the way there), then none left: the search ends

    async def drive_round_and_round(goal, theta, **k):
        while True:  # never gets there: back and forth between 0 and 1.9 m, for ever
            if not 0.0 <= where.x + where.step <= 1.9:
                where.step = -where.step
            where.x += where.step
            where.odometer += abs(where.step)
            await asyncio.sleep(0.005)  # (real time: the search checks the odometer every 20 ms)

    async def nothing(*a, **k):
        return None

    monkeypatch.setattr(nav, "_drive_to", drive_round_and_round)
    monkeypatch.setattr(nav, "_spin", nothing)
    monkeypatch.setattr(nav, "_snapshot", nothing)
    monkeypatch.setattr(nav, "_choose_frontier", lambda snap, start: frontiers.pop(0) if frontiers else None)
    monkeypatch.setattr(nav, "_choose_viewpoint", lambda snap, start: None)
    monkeypatch.setattr(nav, "_found", lambda cls: None)
    assert await asyncio.wait_for(nav._explore("trash_can"), timeout=10.0) is None  # gave up, not stuck
    # after about three times its distance plus the slack (the pose is sampled, turns in between are cut short)
    assert 2.0 * 3 < where.odometer < 1.3 * (2.0 * 3 + 3.0)


def _wedged_explorer(monkeypatch, frees_after: int | None):
    """An explorer whose robot cannot set off (every drive ends "blocked" where it stands) until
    ``frees_after`` recoveries (None: never); frontiers at x = 1, 2, 3 … m, the way there 1 m."""
    from types import SimpleNamespace

    from robotd.navigation.service import PathBlocked

    nav = _nav_in(room(80, 60), (0.5, 0.5, 0.0), speed=100.0)
    at = SimpleNamespace(x=0.5, recoveries=[], driven=[])
    monkeypatch.setattr(nav, "_pose", lambda: Pose2D(at.x, 0.5, 0.0))

    async def drive(goal, theta, **kw):
        if frees_after is None or len(at.recoveries) < frees_after:
            raise PathBlocked("blocked: still no way through after 0 recoveries")
        at.driven.append(goal.x)
        at.x = goal.x

    async def recover(attempt, why):
        at.recoveries.append(why)

    async def nothing(*a, **k):
        return None

    monkeypatch.setattr(nav, "_drive_to", drive)
    monkeypatch.setattr(nav, "_recover", recover)
    monkeypatch.setattr(nav, "_spin", nothing)
    monkeypatch.setattr(nav, "_choose_viewpoint", lambda snap, start: None)

    def frontier(snap, start):  # the nearest not given up yet, up to x = 4
        for x in (1.0, 2.0, 3.0, 4.0):
            if all(abs(x - bx) > 0.1 for bx, _ in nav._blacklist) and x > at.x:
                return (x, 0.5, 1.0)
        return None

    monkeypatch.setattr(nav, "_choose_frontier", frontier)
    return nav, at


async def test_an_exploration_whose_robot_is_wedged_where_it_stands_recovers_instead_of_calling_the_house_explored(monkeypatch):
    # x5 (seed 5): wedged between room D's shelf and its can, the robot gave up fourteen frontiers and
    # viewpoints in 20 s ("blocked … after 0 recoveries", a frontier is allowed none) and the exploration
    # ended "explored everything reachable" with a sixth of the house unseen. Two goals in a row blocked
    # without the robot moving mean it is stuck: it recovers, and the goals it could not try are tried again
    nav, at = _wedged_explorer(monkeypatch, frees_after=1)
    assert await asyncio.wait_for(nav._explore(None), timeout=10.0) is None
    assert len(at.recoveries) == 1 and "stuck" in at.recoveries[0]
    assert at.driven == [1.0, 2.0, 3.0, 4.0]  # the first two, given up while wedged, were driven to after all


async def test_an_exploration_that_stays_stuck_fails_saying_so_rather_than_succeeding(monkeypatch):
    from robotd.navigation.service import NavFailure

    nav, at = _wedged_explorer(monkeypatch, frees_after=None)
    with pytest.raises(NavFailure, match=r"stuck at \(0.50, 0.50\).*recoveries did not free the robot"):
        await asyncio.wait_for(nav._explore(None), timeout=10.0)
    assert len(at.recoveries) == nav.cfg.navigation.max_recoveries
    assert at.driven == []


async def test_a_person_who_stops_in_front_of_the_robot_is_waited_for_not_taken_for_a_wall(monkeypatch):
    # a house search gave up six frontiers in a row, until the bench's time-out: each time, someone pacing
    # the corridor stopped short of the robot (as people do) once the goal's give-way budget was spent,
    # and a drive allowed no recoveries failed "blocked" 2 s later. Someone standing in front is waited
    # for (navigation.person_wait_s) before it counts as an obstacle; whatever else blocks it does not wait
    import numpy as np

    from robotd.messages import Scan
    from robotd.navigation.people import Track
    from robotd.navigation.service import PERSON_WAIT_REASON, NavFailure

    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0), speed=20.0)  # (at 100x a plan in a thread on a loaded machine is seconds of clock)
    monkeypatch.setattr(nav, "_device_fault", lambda now: None)
    n = nav.cfg.navigation
    nav._yield_off = True  # the give-way budget is spent: the robot no longer steps aside for anyone
    person = {"here": True, "moved_at": 0.0}

    def scan():  # a body 0.2 m in front of the lidar (inside the stop distance), or nothing at all
        r = np.zeros(360, np.float32)
        if person["here"]:
            r[:8], r[-8:] = 0.2, 0.2
        nav.bus.scan.publish(Scan(nav.clock.now(), r))

    def movers(now):
        return [Track(1, 1.3, 1.0, stamp=now, hits=9, moved_at=person["moved_at"])] if person["here"] else []

    monkeypatch.setattr(nav.tracker, "movers", movers)

    async def until(cond, clock_s):
        t_end = nav.clock.now() + clock_s
        while not cond() and nav.clock.now() < t_end:
            scan()
            await asyncio.sleep(0.001)
        return cond()

    goal = Pose2D(3.0, 1.0, 0.0)
    person["moved_at"] = nav.clock.now()  # they walked up and stopped
    drive = asyncio.create_task(nav._drive_to(goal, None, max_recoveries=0))
    # well past blocked_s it is still going, and says why it stands there
    assert not await until(drive.done, n.blocked_s + 3.0)
    assert nav.status()["reason"] == PERSON_WAIT_REASON
    # they walk on: it drives on, and no longer says it waits
    person["here"] = False
    assert await until(lambda: nav.bus.cmd_vel.latest.twist.linear > 0.0, 2.0)
    assert nav.status()["reason"] is None and not drive.done()
    drive.cancel()
    with pytest.raises(asyncio.CancelledError):
        await drive
    # someone who stays: an obstacle after the wait (the frontier is given up), not a wait for ever
    person["here"], person["moved_at"] = True, nav.clock.now()
    t0 = nav.clock.now()
    drive = asyncio.create_task(nav._drive_to(goal, None, max_recoveries=0))
    assert await until(drive.done, n.blocked_s + n.person_wait_s + 5.0)
    with pytest.raises(NavFailure, match="blocked"):
        drive.result()
    assert nav.clock.now() - t0 >= n.blocked_s + n.person_wait_s
    # and a box in the way, with no one near, fails as before, after blocked_s
    monkeypatch.setattr(nav.tracker, "movers", lambda now: [])
    drive = asyncio.create_task(nav._drive_to(goal, None, max_recoveries=0))
    # (timed from the start of driving: the plan before it takes real time)
    assert await until(lambda: nav.status()["state"] == "driving", 30.0)
    t0 = nav.clock.now()
    assert await until(drive.done, n.blocked_s + 5.0)
    with pytest.raises(NavFailure, match="blocked"):
        drive.result()
    assert nav.clock.now() - t0 < n.blocked_s + 2.0


async def test_following_its_path_the_robot_stops_for_a_door_jamb_inside_the_lidars_blind_zone(monkeypatch):
    # a house run: back on its path after stepping aside next to a door jamb, the robot drove its side into
    # the jamb's end at 3 cm/s — 12 cm from the laser, nearer than the LDS-01 sees, so in no scan. The
    # path follower now checks what the blind zone remembers too, as the close-quarters manoeuvres did
    import time

    import numpy as np

    from robotd.messages import Scan

    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0), speed=10.0)
    monkeypatch.setattr(nav, "_device_fault", lambda now: None)
    nav.bus.scan.publish(Scan(nav.clock.now(), np.zeros(360, np.float32)))  # nothing in range
    # the jamb's end, seen from 0.4 m before the robot stepped aside: now at the body's edge, 60° to the
    # right of its heading, 0.127 m from the laser (remembered for navigation's blind zone's hold_s, 10 s)
    jamb = np.array([[1.0 + 0.108 * np.cos(-1.05), 1.0 + 0.108 * np.sin(-1.05)]])
    nav.blind.add(jamb, np.array([0.4]), (float(jamb[0, 0]), float(jamb[0, 1]) + 0.4), 0.12, nav.clock.now())

    async def drive_for(clock_s):
        """The linear speeds commanded over ``clock_s`` of following the path (planning not counted)."""
        drive = asyncio.create_task(nav._drive_to(Pose2D(3.0, 1.0, 0.0), None))
        t0 = time.monotonic()
        while nav.status()["state"] != "driving" and time.monotonic() - t0 < 10.0:
            await asyncio.sleep(0.001)
        speeds, t_end = [], nav.clock.now() + clock_s
        while nav.clock.now() < t_end:
            speeds.append(nav.bus.cmd_vel.latest.twist.linear if nav.bus.cmd_vel.latest is not None else 0.0)
            await asyncio.sleep(0.001)
        drive.cancel()
        with pytest.raises(asyncio.CancelledError):
            await drive
        return speeds

    speeds = await drive_for(3.0)
    assert len(speeds) > 5 and max(speeds) == 0.0  # it does not drive on into the jamb
    # with nothing remembered there, the same drive sets off
    nav.blind.clear()
    assert max(await drive_for(1.0)) > 0.0


def _walled_house_with_a_gap(beyond: str) -> list[str]:
    """A mapped room (walls all seen but for 0.4 m of its east wall, '?'), unknown outside; ``beyond``:
    "strip" — mapped free cells 0.05–0.3 m outside its south wall (rays placed a few cm off), or "near"
    — a mapped patch of floor 0.5 m east of the gap."""
    w, h = 75, 54
    g = [["?"] * w for _ in range(h)]
    for r in range(5, 41):
        for c in range(4, 56):
            g[r][c] = "#" if r in (5, 40) or c in (4, 55) else "."
    for r in range(18, 26):
        g[r][55] = "?"  # a stretch of the east wall no scan has seen
    if beyond == "strip":
        for r in range(41, 47):
            for c in range(15, 36):
                g[r][c] = "."
    else:
        for r in range(14, 31):
            for c in range(65, 72):
                g[r][c] = "."
    return ["".join(row) for row in g]


async def test_a_search_does_not_drive_metres_through_unknown_floor_to_a_frontier_outside_the_walls():
    # a house search with the house mapped: the only frontier left was a strip of free cells outside room B's
    # south wall. No way through mapped floor reached it, so the search planned across unknown floor, round the
    # outside of the house, and drove 98 s towards it to be blocked at a wall. Across unknown floor, only a
    # short hop (a doorway whose floor no scan covered) is worth trying
    from robotd.navigation.service import UNKNOWN_HOP_M

    at = (20.5 * 0.05, (53 - 22 + 0.5) * 0.05)  # inside the room
    nav = _nav_in(_walled_house_with_a_gap("strip"), (*at, 0.0))
    snap = await nav._snapshot()
    assert nav._choose_frontier(snap, at) is None  # 2.5 m of unknown on the way: none (viewpoints take over)
    # the same room with mapped floor 0.5 m beyond the gap: that frontier is a short hop away, and chosen
    nav = _nav_in(_walled_house_with_a_gap("near"), (*at, 0.0))
    snap = await nav._snapshot()
    got = nav._choose_frontier(snap, at)
    assert got is not None and got[0] > 65 * 0.05 and UNKNOWN_HOP_M >= 0.5


def test_a_path_crowded_by_someone_near_the_robot_is_not_swapped_for_a_way_round_the_house():
    # house run (seed 5): a can 1.7 m away through a door; a re-plan taken while someone stood beside
    # the robot went round by the corridor, 10.9 m driven. Something on the path within 1 m is mostly
    # a person the guard makes way for: a detour is taken for a path that is blocked, not one crowded
    from types import SimpleNamespace

    import numpy as np

    from robotd.navigation.planner import Path

    nav = _nav_in(room(80, 60), (1.0, 1.0, 0.0))
    old = Path(np.array([[1.0, 1.0], [2.7, 1.0]]), 1.7)
    round_ = Path(np.array([[1.0, 1.0], [1.0, 4.0], [5.0, 4.0], [5.0, 1.0], [2.7, 1.0]]), 10.3)
    near = Path(np.array([[1.0, 1.0], [1.5, 1.4], [2.7, 1.0]]), 2.0)
    crowded = SimpleNamespace(blocked=False, obstacle_distance=0.6, distance_left=1.7)
    assert nav._maybe_take(round_, old, crowded) is old
    assert nav._maybe_take(near, old, crowded) is near  # a swerve round it is still taken
    blocked = SimpleNamespace(blocked=True, obstacle_distance=0.3, distance_left=1.7)
    assert nav._maybe_take(round_, old, blocked) is round_
    # … but not for a frontier or viewpoint (a goal allowed no recoveries): blocked, it is swapped for
    # another instead (a house exploration drove 39 m to and fro between a wall 1 m short of a frontier
    # beyond it and a 16 m way round, the wall's marks forgotten each time it was out of sight)
    assert nav._maybe_take(round_, old, blocked, detours=False) is old
    assert nav._maybe_take(near, old, blocked, detours=False) is near
    clear = SimpleNamespace(blocked=False, obstacle_distance=float("inf"), distance_left=1.7)
    assert nav._maybe_take(near, old, clear) is old  # not clearly shorter: kept (hysteresis)
