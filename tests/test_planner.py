"""Costmap and global planner on known grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.messages import Pose2D, Scan
from robotd.navigation.costmap import Costmap, grid_from_ascii
from robotd.navigation.planner import GlobalPlanner, PlanningError


def room(w: int, h: int, inner: list[tuple[int, int, int, int]] = ()) -> list[str]:
    """A w×h-cell room with a wall border; ``inner`` are filled (row0, col0, row1, col1) blocks, row 0 at the top."""
    g = [["." for _ in range(w)] for _ in range(h)]
    for c in range(w):
        g[0][c] = g[h - 1][c] = "#"
    for r in range(h):
        g[r][0] = g[r][w - 1] = "#"
    for r0, c0, r1, c1 in inner:
        for r in range(r0, r1):
            for c in range(c0, c1):
                g[r][c] = "#"
    return ["".join(row) for row in g]


def snapshot_of(rows: list[str]):
    cm = Costmap()
    cm.set_static(grid_from_ascii(rows))
    snap = cm.snapshot()
    assert snap is not None
    return cm, snap


def test_open_room_path_is_nearly_straight():
    _, snap = snapshot_of(room(100, 100))  # 5 m × 5 m
    path = GlobalPlanner().plan(snap, (1.0, 1.0), (4.0, 3.5))
    straight = math.hypot(3.0, 2.5)
    assert path.length == pytest.approx(straight, rel=0.03)
    assert np.allclose(path.points[0], (1.0, 1.0)) and np.allclose(path.points[-1], (4.0, 3.5))
    # resampled about one cell apart, for the controller
    steps = np.hypot(*np.diff(path.points, axis=0).T)
    assert steps.max() <= 0.051


def test_path_goes_through_the_door_and_keeps_clear_of_walls():
    # a wall across the room at y = 2.5 m with a 0.8 m door near the right end
    rows = room(100, 100, [(48, 0, 52, 70), (48, 86, 52, 100)])
    cm, snap = snapshot_of(rows)
    path = GlobalPlanner().plan(snap, (1.0, 1.0), (1.0, 4.0))
    clear = np.array([snap.clearance_at(x, y) for x, y in path.points])
    assert clear.min() >= cm.inscribed - 1e-6
    door = path.points[np.abs(path.points[:, 1] - 2.5) < 0.05]
    assert len(door) and np.all((door[:, 0] > 3.5) & (door[:, 0] < 4.3))
    # through the door's middle, not scraping its frame
    assert np.abs(door[:, 0] - 3.9).max() < 0.12
    assert path.length > 6.0  # the detour, not a path through the wall


def test_corridor_path_keeps_to_the_middle():
    # a 1.0 m wide corridor (rows 40..60 free) along x
    rows = room(120, 100, [(0, 0, 40, 120), (60, 0, 100, 120)])
    _, snap = snapshot_of(rows)
    path = GlobalPlanner().plan(snap, (0.6, 2.5), (5.4, 2.5))
    assert np.abs(path.points[:, 1] - 2.5).max() < 0.06


def test_walled_off_goal_and_goal_in_wall_are_errors_that_say_why():
    rows = room(100, 100, [(0, 48, 100, 52)])  # a full wall splits the room
    _, snap = snapshot_of(rows)
    with pytest.raises(PlanningError, match="walled off"):
        GlobalPlanner().plan(snap, (1.0, 2.5), (4.0, 2.5))
    with pytest.raises(PlanningError, match="obstacle"):
        GlobalPlanner().plan(snap, (1.0, 2.5), (2.5, 2.5))


def test_start_inside_the_inflated_zone_can_still_leave():
    _, snap = snapshot_of(room(100, 100))
    # 0.09 m from the bottom wall's inner face: inside the inscribed radius
    path = GlobalPlanner().plan(snap, (2.5, 0.14), (2.5, 2.5))
    assert path.length == pytest.approx(2.36, abs=0.1)


def test_reach_scores_every_cell_in_one_search():
    _, snap = snapshot_of(room(100, 100))
    planner = GlobalPlanner()
    reach = planner.reach(snap, (1.0, 1.0))
    near = reach.at(*snap.geometry.world_to_cell(1.5, 1.0))
    far = reach.at(*snap.geometry.world_to_cell(4.0, 4.0))
    assert 0.4 < near < far < math.inf


def _wall_scan(distance: float, half_width_deg: float = 20.0, stamp: float = 0.0) -> Scan:
    ranges = np.zeros(360, np.float32)  # 0 = no return
    for i in range(360):
        a = math.radians(i if i < 180 else i - 360)
        if abs(math.degrees(a)) <= half_width_deg:
            ranges[i] = distance / math.cos(a)
    return Scan(stamp, ranges)


def test_live_layer_marks_and_clears_without_a_map():
    cm = Costmap()
    cm.ensure_around(0.0, 0.0)
    for _ in range(2):
        cm.update_scan(_wall_scan(1.0), Pose2D())
    snap = cm.snapshot()
    assert snap.obstacle[snap.geometry.world_to_cell(1.0, 0.0)]
    assert not math.isfinite(snap.cost_at(0.95, 0.0))
    assert snap.cost_at(0.5, 0.0) < 0.05  # free and known
    # the "wall" was a person who walked off: beams now pass through to 2.5 m
    for _ in range(6):
        cm.update_scan(_wall_scan(2.5), Pose2D())
    snap = cm.snapshot()
    assert not snap.obstacle[snap.geometry.world_to_cell(1.0, 0.0)]
    assert math.isfinite(snap.cost_at(1.0, 0.0))
    assert snap.obstacle[snap.geometry.world_to_cell(2.5, 0.0)]


def test_someone_seen_in_a_doorway_and_not_seen_since_does_not_close_the_door_for_good_but_an_unmapped_wall_stays():
    # two rooms, a 0.5 m door between them at y ≈ 1 m; the robot at (0.5, 1.0) looks through it, then a
    # person steps into it
    rows = room(60, 40, [(1, 30, 15, 31), (25, 30, 39, 31)])
    cm = Costmap(live_memory_s=20.0)
    cm.set_static(grid_from_ascii(rows))
    planner = GlobalPlanner()
    for t in range(4):
        cm.update_scan(_wall_scan(2.43, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0))  # to the far wall
    assert planner.plan(cm.snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5
    for t in range(3):
        cm.update_scan(_wall_scan(1.02, 4.0, stamp=0.8 + 0.2 * t), Pose2D(0.5, 1.0, 0.0))
    with pytest.raises(PlanningError):
        planner.plan(cm.snapshot(), (0.5, 1.0), (2.5, 1.0))
    # the robot turns away: its scans no longer reach the door (no returns there, nothing cleared)
    for t in range(1, 125):
        cm.update_scan(_wall_scan(0.5, 4.0, stamp=1.2 + 0.2 * t), Pose2D(0.5, 1.0, math.pi))
        if t % 10 == 0 and 0.2 * t < 15.0:
            with pytest.raises(PlanningError):  # a moment ago: still believed to be standing there
                planner.plan(cm.snapshot(), (0.5, 1.0), (2.5, 1.0))
    # 20 s on, no scan has confirmed it: the door is open to plans again (the controller still stops for
    # anyone really there, from the scan itself)
    path = planner.plan(cm.snapshot(), (0.5, 1.0), (2.5, 1.0))
    assert path.length < 2.5
    # but what the lidar never saw through is a wall the map has not got yet, not someone who came and
    # went: forgetting it would open gaps in the house's walls to plans (and frontiers beyond them)
    walled = Costmap(live_memory_s=20.0)
    walled.set_static(grid_from_ascii(rows))
    for t in range(3):
        walled.update_scan(_wall_scan(1.02, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0))
    walled.update_scan(_wall_scan(0.5, 4.0, stamp=60.0), Pose2D(0.5, 1.0, math.pi))
    with pytest.raises(PlanningError):
        planner.plan(walled.snapshot(), (0.5, 1.0), (2.5, 1.0))
    # … unless the people tracker said someone stood there: floor seen too little to count as seen free
    # (through a door, from across a room) is where people walk too
    tracked = Costmap(live_memory_s=20.0)
    tracked.set_static(grid_from_ascii(rows))
    for t in range(3):
        tracked.update_scan(_wall_scan(1.02, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0), people=[(1.62, 1.0, 0.3)])
    tracked.update_scan(_wall_scan(0.5, 4.0, stamp=60.0), Pose2D(0.5, 1.0, math.pi))
    assert planner.plan(tracked.snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5
    # a mark last hit on a tracked person goes sooner than other marks that came (``person_memory_s``): the
    # person walks on, and their lane out of the robot's sight stayed closed to plans for the full 20 s
    brief = Costmap(live_memory_s=20.0, person_memory_s=4.0)
    brief.set_static(grid_from_ascii(rows))
    for t in range(3):
        brief.update_scan(_wall_scan(1.02, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0), people=[(1.62, 1.0, 0.3)])
    brief.update_scan(_wall_scan(0.5, 4.0, stamp=3.0), Pose2D(0.5, 1.0, math.pi))
    with pytest.raises(PlanningError):  # 2.6 s out of sight: still there as far as plans know
        planner.plan(brief.snapshot(), (0.5, 1.0), (2.5, 1.0))
    brief.update_scan(_wall_scan(0.5, 4.0, stamp=5.0), Pose2D(0.5, 1.0, math.pi))
    assert planner.plan(brief.snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5
    # someone the tracker took for a person only after they had left marks: those marks are where their
    # trail was at the moment they were made, and go as soon as the ones made inside the disc
    def seen_in_the_door_then_trailed(trail_stamp: float) -> Costmap:
        cm = Costmap(live_memory_s=20.0, person_memory_s=4.0)
        cm.set_static(grid_from_ascii(rows))
        for t in range(4):
            cm.update_scan(_wall_scan(2.43, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0))
        for t in range(3):  # not yet known for a person
            cm.update_scan(_wall_scan(1.02, 4.0, stamp=0.8 + 0.2 * t), Pose2D(0.5, 1.0, 0.0))
        cm.update_scan(_wall_scan(0.5, 4.0, stamp=1.4), Pose2D(0.5, 1.0, math.pi), trails=[(trail_stamp, 1.62, 1.0, 0.3)])
        return cm

    late = seen_in_the_door_then_trailed(1.2)  # the last scan that hit them there
    late.update_scan(_wall_scan(0.5, 4.0, stamp=3.0), Pose2D(0.5, 1.0, math.pi))
    with pytest.raises(PlanningError):  # 1.8 s out of sight
        planner.plan(late.snapshot(), (0.5, 1.0), (2.5, 1.0))
    late.update_scan(_wall_scan(0.5, 4.0, stamp=5.4), Pose2D(0.5, 1.0, math.pi))
    assert planner.plan(late.snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5
    # (a trail point of another moment says nothing about a mark: it stays)
    other = seen_in_the_door_then_trailed(0.6)
    other.update_scan(_wall_scan(0.5, 4.0, stamp=5.4), Pose2D(0.5, 1.0, math.pi))
    with pytest.raises(PlanningError):
        planner.plan(other.snapshot(), (0.5, 1.0), (2.5, 1.0))
    # … while someone who came into the doorway untracked (the same returns, no disc) is kept the 20 s
    untracked = Costmap(live_memory_s=20.0, person_memory_s=4.0)
    untracked.set_static(grid_from_ascii(rows))
    for t in range(4):
        untracked.update_scan(_wall_scan(2.43, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0))
    for t in range(3):
        untracked.update_scan(_wall_scan(1.02, 4.0, stamp=0.8 + 0.2 * t), Pose2D(0.5, 1.0, 0.0))
    untracked.update_scan(_wall_scan(0.5, 4.0, stamp=6.0), Pose2D(0.5, 1.0, math.pi))
    with pytest.raises(PlanningError):
        planner.plan(untracked.snapshot(), (0.5, 1.0), (2.5, 1.0))
    # and a mark hit on a person once, then again with no one round it (a box they stood beside), is not theirs
    beside = Costmap(live_memory_s=20.0, person_memory_s=4.0)
    beside.set_static(grid_from_ascii(rows))
    beside.update_scan(_wall_scan(1.02, 4.0, stamp=0.0), Pose2D(0.5, 1.0, 0.0), people=[(1.62, 1.0, 0.3)])
    for t in range(1, 3):
        beside.update_scan(_wall_scan(1.02, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0))
    beside.update_scan(_wall_scan(0.5, 4.0, stamp=6.0), Pose2D(0.5, 1.0, math.pi))
    with pytest.raises(PlanningError):
        planner.plan(beside.snapshot(), (0.5, 1.0), (2.5, 1.0))
    # something hit again and again for 4 s or more, never on a tracked person, stands there (a wall the map
    # lacks: house run, seed 7, the next goal planned through such a gap 20 s after the robot had seen the
    # wall and turned back): kept out of sight, until the lidar sees through it
    def stood_in_the_door(seconds: float, people: list | None = None) -> Costmap:
        cm = Costmap(live_memory_s=20.0)
        cm.set_static(grid_from_ascii(rows))
        for t in range(4):
            cm.update_scan(_wall_scan(2.43, 4.0, stamp=0.2 * t), Pose2D(0.5, 1.0, 0.0))  # seen free first
        for t in range(round(seconds / 0.2) + 1):
            cm.update_scan(_wall_scan(1.02, 4.0, stamp=0.8 + 0.2 * t), Pose2D(0.5, 1.0, 0.0), people=people or [])
        cm.update_scan(_wall_scan(0.5, 4.0, stamp=80.0), Pose2D(0.5, 1.0, math.pi))  # a minute looking away
        return cm

    with pytest.raises(PlanningError):
        planner.plan(stood_in_the_door(4.0).snapshot(), (0.5, 1.0), (2.5, 1.0))
    assert planner.plan(stood_in_the_door(3.0).snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5  # came and went
    # a person the tracker follows may stand there that long, and walks on
    assert planner.plan(stood_in_the_door(6.0, [(1.62, 1.0, 0.3)]).snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5
    fixed = stood_in_the_door(4.0)
    for t in range(6):  # looked at again: the beams pass through to the far wall
        fixed.update_scan(_wall_scan(2.43, 4.0, stamp=80.2 + 0.2 * t), Pose2D(0.5, 1.0, 0.0))
    assert planner.plan(fixed.snapshot(), (0.5, 1.0), (2.5, 1.0)).length < 2.5
    # without a map the live layer is the map, and nothing is forgotten for being out of sight
    bare = Costmap(live_memory_s=20.0)
    bare.ensure_around(0.0, 0.0)
    bare.update_scan(_wall_scan(1.0, stamp=0.0), Pose2D())
    bare.update_scan(_wall_scan(0.5, stamp=60.0), Pose2D(0.0, 0.0, math.pi))
    snap = bare.snapshot()
    assert snap.obstacle[snap.geometry.world_to_cell(1.0, 0.0)]


def test_clear_live_forgets_stale_obstacles():
    cm = Costmap()
    cm.ensure_around(0.0, 0.0)
    cm.update_scan(_wall_scan(1.0), Pose2D())
    cm.clear_live()
    assert not cm.snapshot().obstacle.any()


def test_people_walking_mark_their_lane_as_traffic_but_walls_seen_from_a_jittering_pose_do_not():
    cm = Costmap()
    cm.ensure_around(0.0, 0.0)
    # the map's pose is some centimetres off from scan to scan (up to 8 cm in house runs): the wall's face
    # falls on cells seen through a moment before. Those returns once counted as traffic, and every
    # stand-off near a wall was in a lane
    for k in range(40):
        cm.update_scan(_wall_scan(2.5), Pose2D(0.07 * math.sin(1.7 * k), 0.02 * math.cos(1.3 * k), 0.0))
    assert not cm.snapshot().traffic.any()
    # someone the tracker follows walks across in front of the wall, twice
    for _ in range(2):
        for k in range(20):
            y = -1.0 + 0.1 * k
            cm.update_scan(_wall_scan(2.5), Pose2D(), people=[(1.5, y, 0.3)])
    snap = cm.snapshot()
    assert snap.traffic_near(1.5, 0.0, 0.06) and snap.traffic_near(1.5, 0.5, 0.06)
    assert not snap.traffic_near(2.5, 0.0, 0.5)  # the wall
    assert not snap.traffic_near(0.8, 0.0, 0.5)  # beside their lane


def test_camera_view_coverage_stops_at_walls_and_includes_their_faces():
    # a 3 m × 2 m room split by a wall at x = 1.5 (no door); the camera at (0.5, 1.0) looks east
    rows = room(60, 40, inner=[(1, 30, 39, 31)])
    cm, _ = snapshot_of(rows)
    cm.mark_viewed(Pose2D(0.5, 1.0, 0.0), math.radians(56.0), view_range=2.5)
    snap = cm.snapshot()
    geo = snap.geometry
    assert snap.viewed[geo.world_to_cell(1.2, 1.0)]  # floor in front
    assert snap.viewed[geo.world_to_cell(1.52, 1.0)]  # the wall's face, where an outlet would be
    assert not snap.viewed[geo.world_to_cell(2.0, 1.0)]  # behind the wall
    assert not snap.viewed[geo.world_to_cell(0.2, 1.0)]  # behind the camera
    assert not snap.viewed[geo.world_to_cell(1.2, 1.9)]  # outside the field of view


def test_exploration_goes_to_look_at_walls_no_camera_frame_has_covered():
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.navigation.service import NavigationService

    nav = NavigationService(Bus(), load_config(env={}), Clock())
    rows = room(80, 60)  # 4 m × 3 m
    nav.costmap.set_static(grid_from_ascii(rows))
    snap = nav.costmap.snapshot()
    # every bit of floor has been in view, but the east wall's face (x = 3.95) never was
    viewed = snap.free_known.copy()
    geo = snap.geometry
    east = geo.world_to_cell(3.9, 0.0)[1]
    viewed[:, :east] |= snap.obstacle[:, :east]
    nav.costmap._viewed[:] = viewed
    spot = nav._choose_viewpoint(nav.costmap.snapshot(), (0.5, 1.5))
    assert spot is not None and spot[0] > 3.95 - 1.4, spot
    # once the walls have been seen too there is nothing left to look at
    nav.costmap._viewed[:] = snap.free_known | snap.obstacle
    assert nav._choose_viewpoint(nav.costmap.snapshot(), (0.5, 1.5)) is None


def test_a_search_looks_again_where_the_camera_saw_nothing_before():
    # objects get carried about: once a search starts, what the camera covered earlier counts for nothing
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.navigation.service import NavigationService

    nav = NavigationService(Bus(), load_config(env={}), Clock())
    nav.costmap.set_static(grid_from_ascii(room(80, 60)))
    snap = nav.costmap.snapshot()
    nav.costmap._viewed[:] = snap.free_known | snap.obstacle  # the whole room has been in view
    assert nav._choose_viewpoint(nav.costmap.snapshot(), (0.5, 1.5)) is None
    nav.costmap.forget_viewed()  # what _explore(cls) does first
    assert nav._choose_viewpoint(nav.costmap.snapshot(), (0.5, 1.5)) is not None



def test_a_viewpoint_is_not_chosen_next_to_where_the_exploration_already_looked_around():
    # a house exploration spent all eight of its viewpoints 0.4–0.8 m apart in the corridor (the floor left
    # unseen near each was hidden from there) and found 3 of the 6 objects: viewpoints keep 1 m away from
    # everywhere it already turned round to look
    import math

    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.navigation.service import VIEWPOINT_SPACING_M, NavigationService

    nav = NavigationService(Bus(), load_config(env={}), Clock())
    nav.costmap.set_static(grid_from_ascii(room(80, 60)))  # 4 m × 3 m, nothing in view yet
    first = nav._choose_viewpoint(nav.costmap.snapshot(), (0.5, 1.5))
    assert first is not None
    nav._looked_from = [(first[0], first[1])]  # it went there and looked round
    second = nav._choose_viewpoint(nav.costmap.snapshot(), (first[0], first[1]))
    assert second is not None and math.dist(first[:2], second[:2]) >= VIEWPOINT_SPACING_M
