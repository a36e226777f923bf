"""World files, moving objects, walking people, ground truth and build_sim wiring."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivers.base import Camera, Lidar, WheelBase
from drivers.sim import Simulation, build_sim
from drivers.sim.camera import object_boxes, render_view
from drivers.sim.world import OBJECT_CLASSES, WorldError, load_world, world_from_dict
from robotd.clock import Clock
from robotd.config import load_config
from robotd.messages import CameraIntrinsics

K = CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)


def quiet(**sim):
    return load_config(env={}, overrides={"sim": {"wheel_noise": 0.0, "slip": 0.0, "lidar_noise": 0.0,
                                                  "lidar_dropout": 0.0, **sim}})


@pytest.mark.parametrize("name", ["testbed", "house"])
def test_shipped_worlds_load_with_every_class_and_sensible_scale(name):
    w = load_world(name)
    classes = {o.cls for o in w.objects if o.cls}
    assert classes == set(OBJECT_CLASSES)
    names = [o.name for o in w.objects if o.cls]
    assert all(n.split("#")[0] in OBJECT_CLASSES and n.split("#")[1].isdigit() for n in names)
    x0, y0, x1, y1 = w.bounds
    if name == "testbed":
        assert 3.0 <= x1 - x0 <= 4.5 and 3.0 <= y1 - y0 <= 4.5
    else:
        assert x1 - x0 >= 7 and y1 - y0 >= 5
    # the start pose is free, and every object stands inside the walls
    assert w.collides(w.start.x, w.start.y, 0.105) is None
    for o in w.objects:
        assert x0 < o.x < x1 and y0 < o.y < y1


def test_house_doors_let_the_robot_through():
    # drive straight from the corridor through the door into room A (x 1.4–2.3 at y = 2.6)
    s = Simulation(quiet(world="house", start=(1.85, 3.1, -math.pi / 2)), Clock())
    s.command(0.2, 0.0)
    s.advance(5.0)
    assert s.collisions == 0 and s.drive.y < 2.3


def test_world_errors_name_the_entry_and_the_fix():
    base = {"walls": [{"points": [[0, 0], [1, 0]]}]}
    with pytest.raises(WorldError, match=r"objects\[0\]: class must be one of water_bottle"):
        world_from_dict({**base, "objects": [{"name": "x#1", "class": "cat", "height": 1, "size": [1, 1]}]})
    with pytest.raises(WorldError, match="a cylinder needs radius"):
        world_from_dict({**base, "objects": [{"name": "t#1", "class": "trash_can", "shape": "cylinder",
                                              "height": 0.3}]})
    with pytest.raises(WorldError, match="unique"):
        o = {"name": "r#1", "class": "robot", "size": [0.2, 0.2], "height": 0.2}
        world_from_dict({**base, "objects": [o, dict(o)]})
    with pytest.raises(WorldError, match="does not exist.*testbed"):
        load_world("no_such_world")


def test_move_object_moves_it_for_lidar_camera_and_truth():
    s = Simulation(quiet(world="testbed", start=(1.0, 0.8, 0.0), camera_noise=0.0), Clock())
    before = s.lidar.compute_scan(s.time).ranges.copy()
    s.move_object("trash_can#1", 2.0, 0.8)
    after = s.lidar.compute_scan(s.time).ranges
    lx = 1.0 - 0.032
    assert after[0] == pytest.approx(2.0 - 0.14 - lx, abs=1e-4)
    assert before[0] != pytest.approx(after[0], abs=0.05)
    t = {o["name"]: o for o in s.truth()["objects"]}
    assert t["trash_can#1"]["x"] == 2.0 and t["trash_can#1"]["class"] == "trash_can"
    boxes = {b["name"]: b for b in object_boxes(s.world, s.camera_pose(), K)}
    assert boxes["trash_can#1"]["visible_fraction"] > 0.95
    assert s.visible_objects() == list(boxes.values())
    with pytest.raises(KeyError):
        s.move_object("unicorn#1", 0, 0)


def test_walking_people_move_and_are_seen_by_lidar_and_camera():
    cfg = quiet(world="testbed", people=True, start=(2.0, 1.8, 0.0))
    s = Simulation(cfg, Clock())
    p = s.world.people[0]
    xs = []
    for _ in range(30):
        s.advance(0.1)
        xs.append((p.x, p.y))
    assert np.ptp(np.array(xs), axis=0).max() > 0.5  # walked
    # stop the walk where the person stands 1.3 m ahead of the robot and look
    p.path = np.array([[3.3, 1.8], [3.3, 1.8001]])
    p.__post_init__()
    scan = s.lidar.compute_scan(s.time)
    assert scan.ranges[0] == pytest.approx(3.3 - 0.2 - (2.0 - 0.032), abs=1e-3)
    img = render_view(s.world, s.camera_pose(), K)
    plain = render_view(load_world("testbed"), s.camera_pose(), K)
    assert np.abs(img.astype(int) - plain).mean() > 10
    truth = s.truth()
    assert truth["people"][0]["name"] == "person#1"
    # people are off unless asked for
    assert Simulation(quiet(world="testbed"), Clock()).world.people == []


def test_a_person_walking_into_the_standing_robot_counts_as_a_collision():
    # a blind walker (sim.people_yield off): attentive ones stop short (tests/test_sim_physics.py)
    s = Simulation(quiet(world="testbed", people=True, people_yield=False, start=(3.3, 1.8, 0.0)), Clock())  # on the path
    s.advance(8.0)
    assert s.collisions >= 1 and s.truth()["last_collision"] == "person#1"


def test_build_sim_gives_protocol_devices_and_json_truth():
    sim = build_sim(load_config(env={}), Clock())
    assert isinstance(sim.lidar, Lidar) and sim.lidar.name == "lidar"
    assert isinstance(sim.camera, Camera) and sim.camera.name == "camera"
    assert isinstance(sim.base, WheelBase) and sim.base.name == "base"
    assert sim.camera.intrinsics == K
    t = json.loads(json.dumps(sim.truth()))
    assert set(t) >= {"robot", "objects", "collisions", "time", "people"}
    assert set(t["robot"]) >= {"x", "y", "theta", "linear", "angular"}
    assert set(t["objects"][0]) >= {"name", "class", "x", "y", "theta", "shape", "size"}
    start = load_world("testbed").start
    assert (t["robot"]["x"], t["robot"]["y"]) == (start.x, start.y)
    assert sim.base.battery_voltage() > 11


def test_collisions_say_whether_the_robot_drove_in_or_a_person_walked_into_it():
    # a blind walker (sim.people_yield off): attentive ones stop short (tests/test_sim_physics.py)
    s = Simulation(quiet(world="testbed", people=True, people_yield=False, start=(3.3, 1.8, 0.0)), Clock())  # on the path
    s.advance(8.0)
    kinds = s.truth()["collision_kinds"]
    assert kinds["struck_while_stopped"] >= 1 and kinds["robot"] == 0
    # driving into a wall is the robot's doing
    w = Simulation(quiet(world="testbed", start=(0.5, 1.8, 3.1416)), Clock())
    w.command(0.15, 0.0)
    w.advance(4.0)
    assert w.truth()["collision_kinds"] == {"robot": 1, "struck_while_moving": 0, "struck_while_stopped": 0}
