"""bench/nav.py's SPL reference: the shortest path it scores against must be the geodesic, not the grid's."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from robotd.navigation.costmap import Costmap, GridGeometry, build_snapshot, grid_from_ascii
from robotd.navigation.planner import GlobalPlanner
from test_planner import room

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


def _truth(rows):
    grid = grid_from_ascii(rows)
    geo = GridGeometry(grid.resolution, grid.origin.x, grid.origin.y, grid.width, grid.height)
    occ = grid.data >= 65
    return build_snapshot(geo, occ, np.ones_like(occ), Costmap(0.105, inflation_radius=0.2, cost_scaling=1.0, safety_margin=0.0))


def test_the_spl_reference_is_the_straight_line_in_open_space_and_bends_round_a_wall():
    from nav import shortest_to_ring

    planner = GlobalPlanner(cost_weight=0.0)
    start, obj = (0.6, 0.6), (4.6, 2.26)  # 4.33 m apart at 22.5°: the 8-connected grid's worst direction
    straight = math.dist(start, obj) - 0.6  # to the ring's near edge
    snap = _truth(room(120, 80))  # 6 m × 4 m, open
    got = shortest_to_ring(snap, planner, start, [{"x": obj[0], "y": obj[1]}])
    assert abs(got - straight) < 0.06, (got, straight)
    # the grid's own distance, which the reference was before, is 8 % longer (SPL flattered by as much)
    reach = planner.reach(snap, start)
    assert reach.at(*snap.geometry.world_to_cell(*obj)) > 1.06 * math.dist(start, obj)
    # a wall between (x 3.0–3.2 m, from the floor to y = 3.2 m): the way bends round its end
    walled = _truth(room(120, 80, [(16, 60, 80, 64)]))
    assert shortest_to_ring(walled, planner, start, [{"x": obj[0], "y": obj[1]}]) > straight + 0.5


def test_the_spl_reference_leaves_people_out_wherever_they_stood_when_it_was_built():
    # the reference is rebuilt after each object move; built with the people where they stood, one in the
    # corridor closed it for every episode after, and the reference went round through the rooms
    from drivers.sim.world import load_world
    from nav import shortest_to_ring, truth_snapshot

    planner = GlobalPlanner(cost_weight=0.0)
    empty = load_world("house", people=False)
    crowded = load_world("house", people=True)
    for p in crowded.people:  # both in the corridor (y 2.6–3.6), between the robot and the goal
        p.x, p.y = 3.0, 3.1
    assert crowded.collides(3.0, 3.1, 0.1) is not None  # (the simulation's contacts do count them)
    start, goal = (6.2, 3.0), [{"x": 0.45, "y": 4.1}]  # down the corridor, into the room at its west end
    want = shortest_to_ring(truth_snapshot(empty), planner, start, goal)
    assert 5.0 < want < 5.7, want
    assert abs(shortest_to_ring(truth_snapshot(crowded), planner, start, goal) - want) < 1e-9


def test_an_episode_without_a_reference_path_is_left_out_of_spl_not_scored_perfect():
    # the true geometry had no path to the ring (the robot got there anyway, squeezing by): SPL 1.0 for
    # it flattered the mean; it is left out and counted instead
    from nav import summarise

    def ep(spl, searched=False):
        return {"success": True, "attainable": True, "reported_missing": False, "false_success": False,
                "distance_to_object": 0.5, "collisions": 0, "collision_kinds": {}, "transit_collisions": 0,
                "spl": spl, "searched": searched, "time_s": 30.0, "replans": 0, "recoveries": 0, "controller": {}}

    table = summarise([ep(0.6), ep(None), ep(0.8, searched=True)])
    assert table["spl"] == 0.7 and table["spl_unscored"] == 1
    assert table["spl_known"] == 0.6 and table["spl_search"] == 0.8


def test_the_summary_says_what_stepping_aside_cost_and_re_summarises_saved_runs(tmp_path, capsys):
    import nav

    def ep(shortest, driven, by_state, success=True):
        return {"success": success, "attainable": True, "reported_missing": False, "false_success": False,
                "distance_to_object": 0.5, "collisions": 0, "collision_kinds": {}, "transit_collisions": 0,
                "spl": round(shortest / max(driven, shortest), 3) if success else 0.0, "searched": False,
                "time_s": 30.0, "replans": 0, "recoveries": 0, "controller": {},
                "shortest_m": shortest, "driven_m": driven, "driven_by_state_m": by_state}

    rows = [ep(2.0, 3.0, {"driving": 2.2, "driving (stepping aside)": 0.5, "verifying (stepping aside)": 0.3}),
            ep(1.0, 1.0, {"driving": 1.0}), ep(1.0, 1.5, {"driving (stepping aside)": 0.4}, success=False)]
    table = nav.summarise(rows)
    assert table["aside_m"] == 1.2
    assert table["spl"] == round((2 / 3 + 1.0 + 0.0) / 3, 3)
    # without its 0.8 aside metres the first drove 2.2 m for 2.0: 0.909; a failure stays a failure
    assert table["spl_no_asides"] == round((2.0 / 2.2 + 1.0 + 0.0) / 3, 3)
    saved = tmp_path / "run.json"
    saved.write_text(json.dumps({"episodes": rows}))
    old = sys.argv
    sys.argv = ["nav.py", "--summarise", str(saved)]
    try:
        nav.main()
    finally:
        sys.argv = old
    out = capsys.readouterr().out
    assert "run.json" in out and "aside_m" in out and str(table["spl_no_asides"]) in out
    # several runs: each number's mean, its spread and the standard error of the mean
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"episodes": rows[:2]}))  # the failure left out: SPL (2/3 + 1) / 2
    sys.argv = ["nav.py", "--summarise", str(saved), str(other)]
    try:
        nav.main()
    finally:
        sys.argv = old
    out = capsys.readouterr().out
    assert "mean of 2" in out and "se of mean" in out
    spls = [table["spl"], nav.summarise(rows[:2])["spl"]]
    rows_of = nav.spread([table, nav.summarise(rows[:2])])
    sd = abs(spls[0] - spls[1]) / math.sqrt(2)
    assert rows_of["mean of 2"]["spl"] == pytest.approx(sum(spls) / 2, abs=1e-3)
    assert rows_of["sd"]["spl"] == pytest.approx(sd, abs=1e-3)
    assert rows_of["se of mean"]["spl"] == pytest.approx(sd / math.sqrt(2), abs=1e-3)


def test_pose_drift_is_zero_for_a_map_that_kept_its_frame_and_measures_one_that_turned():
    # the map frame starts where the robot started (0.8, 3.1 in the house, facing east); a map that
    # neither drifted nor warped puts the robot 5 m further on exactly 5 m further on
    from nav import pose_drift, world_to_map

    from robotd.messages import Pose2D

    start = {"robot": {"x": 0.8, "y": 3.1, "theta": 0.0}}
    frame0 = world_to_map(start, Pose2D(0.0, 0.0, 0.0))
    later = {"robot": {"x": 5.8, "y": 3.1, "theta": math.pi / 2}}
    m, deg = pose_drift(frame0, later, Pose2D(5.0, 0.0, math.pi / 2))
    assert m < 1e-9 and deg < 1e-9
    # the same place in a map that has turned by 2° about its origin (and says so of the heading too)
    a = math.radians(2.0)
    m, deg = pose_drift(frame0, later, Pose2D(5.0 * math.cos(a), 5.0 * math.sin(a), math.pi / 2 + a))
    assert abs(m - 2 * 5.0 * math.sin(a / 2)) < 1e-6 and abs(deg - 2.0) < 1e-6


def test_an_object_held_missing_where_one_of_its_class_stands_is_falsely_missing():
    from types import SimpleNamespace

    from nav import falsely_missing, world_to_map

    from robotd.messages import Pose2D

    frame0 = world_to_map({"robot": {"x": 0.8, "y": 3.1, "theta": 0.0}}, Pose2D(0.0, 0.0, 0.0))
    world = SimpleNamespace(objects=[SimpleNamespace(cls="trash_can", x=3.64, y=0.41), SimpleNamespace(cls=None, x=1.0, y=1.0)])

    def held(name, cls, wx, wy, state):  # as /api/objects gives it, in the map frame
        return {"name": name, "class": cls, "position": {"x": wx - 0.8, "y": wy - 3.1}, "state": state}

    objs = [held("trash_can#1", "trash_can", 3.7, 0.45, "missing"),    # it is there: wrongly missing
            held("trash_can#2", "trash_can", 7.6, 5.6, "missing"),     # carried off: rightly missing
            held("water_bottle#1", "water_bottle", 3.6, 0.4, "missing"),  # another class's spot
            held("trash_can#3", "trash_can", 3.6, 0.4, "present")]
    assert falsely_missing(objs, world, frame0) == ["trash_can#1"]


def test_the_costmap_picture_shows_walls_the_no_go_band_unknown_and_the_robot(tmp_path):
    import cv2

    from nav import save_costmap
    from test_nav_goals import _nav_in

    rows = ["?" * 40] + ["#" + "." * 38 + "#" for _ in range(18)] + ["#" * 40]  # 2 m × 1 m, the top row unknown
    nav = _nav_in(rows, (1.0, 0.5, 0.0))
    save_costmap(nav, tmp_path / "c.png", scale=1)
    img = cv2.imread(str(tmp_path / "c.png"))
    geo = nav.costmap.geometry
    assert img.shape[:2] == (geo.height, geo.width)

    def at(x, y):  # the picture's pixel of a map point (row 0 is the map's highest y)
        r, c = geo.world_to_cell(x, y)
        return tuple(int(v) for v in img[geo.height - 1 - r, c])

    assert at(1.0, 0.025) == (0, 0, 0)  # the bottom wall
    assert at(1.0, 0.975) == (205, 205, 205)  # the unknown top row
    assert at(1.0, 0.125) == (110, 110, 110)  # within the robot's radius of the wall: no go
    assert at(0.5, 0.5) == (255, 255, 255)
    assert at(1.0, 0.5) == (230, 0, 0)  # the robot


def test_a_seed_draws_the_same_episodes_wherever_the_people_are_and_leaves_the_world_as_it_was():
    # two runs of one seed asked different goals from different starts from the first episode on: a start
    # a person happened to stand on was redrawn, and every later draw shifted with it
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from nav import draw_episodes

    from drivers.sim.world import load_world

    world = load_world("house", people=True)
    before = [(o.name, o.x, o.y) for o in world.objects]
    first = draw_episodes(world, 5, 9)
    assert [(o.name, o.x, o.y) for o in world.objects] == before  # the moves were made on a copy
    assert [e.moved is not None for e in first] == [False, False, True] * 3
    # someone now stands on the first start, and another on the third's
    for person, e in zip(world.people, (first[0], first[2])):
        person.x, person.y = e.start
    assert draw_episodes(world, 5, 9) == first
    # (another seed, other episodes)
    assert draw_episodes(world, 6, 9) != first
