"""Simulated wheel base: kinematics, encoder odometry, limits, collisions, determinism, clock speed."""

from __future__ import annotations

import asyncio
import math

import pytest

from drivers.sim import Simulation, build_sim
from drivers.sim.world import world_from_dict
from robotd.clock import Clock
from robotd.config import load_config


def room(size: float = 10.0, objects: list | None = None) -> dict:
    h = size / 2
    return {
        "name": "room",
        "walls": [{"points": [[-h, -h], [h, -h], [h, h], [-h, h]], "closed": True, "height": 2.5,
                   "texture": "solid"}],
        "objects": objects or [],
        "start": {"x": 0.0, "y": 0.0, "theta": 0.0},
    }


def make_sim(world: dict | None = None, start=(0.0, 0.0, 0.0), **sim) -> Simulation:
    opts = {"wheel_noise": 0.0, "slip": 0.0, "lidar_noise": 0.0, "lidar_dropout": 0.0, "camera_noise": 0.0,
            "start": start, **sim}
    cfg = load_config(env={}, overrides={"sim": opts})
    return Simulation(cfg, Clock(), world=world_from_dict(world or room()))


def test_constant_twist_follows_the_closed_form_arc():
    s = make_sim()
    v, w = 0.15, 0.6
    s.command(v, w)
    s.advance(0.5)  # past the acceleration ramp: now at constant (v, w)
    x0, y0, th0 = s.drive.x, s.drive.y, s.drive.theta
    T = 2.0
    s.advance(T)
    R = v / w
    ex = x0 + R * (math.sin(th0 + w * T) - math.sin(th0))
    ey = y0 - R * (math.cos(th0 + w * T) - math.cos(th0))
    assert s.drive.x == pytest.approx(ex, abs=1e-6)
    assert s.drive.y == pytest.approx(ey, abs=1e-6)
    assert math.remainder(s.drive.theta - (th0 + w * T), 2 * math.pi) == pytest.approx(0.0, abs=1e-6)
    t = s.truth()["robot"]
    assert t["linear"] == pytest.approx(v, rel=1e-6) and t["angular"] == pytest.approx(w, rel=1e-6)


def test_straight_line_and_odometry_without_noise_agree_with_truth():
    s = make_sim()
    s.command(0.2, 0.0)
    s.advance(2.0)
    s.command(0.0, 0.0)
    s.advance(0.5)
    # symmetric ramps: the distance is v × (time the command was on)
    assert s.drive.x == pytest.approx(0.4, abs=1e-6)
    odo = s.odometry_message()
    # encoder quantisation: 2π·0.033/4096 ≈ 0.05 mm per tick
    assert odo.pose.x == pytest.approx(0.4, abs=2e-4)
    assert abs(odo.pose.y) < 1e-6 and abs(odo.pose.theta) < 1e-3


def test_commands_are_clamped_to_burger_limits_and_ramped():
    s = make_sim()
    s.command(5.0, -50.0)
    s.advance(0.02)
    assert 0 < s.drive.true_v < 0.22  # still ramping after 20 ms
    s.advance(1.0)
    assert s.drive.true_v == pytest.approx(0.22, rel=1e-6)
    assert s.drive.true_w == pytest.approx(-2.84, rel=1e-6)


def test_noisy_wheels_make_odometry_drift_from_truth_like_a_real_robot():
    s = make_sim(wheel_noise=0.01, slip=0.005, seed=3)  # the defaults
    for _ in range(4):  # a 1 m square
        s.command(0.2, 0.0)
        s.advance(5.0)
        s.command(0.0, 1.0)
        s.advance(math.pi / 2)
    s.command(0.0, 0.0)
    s.advance(0.5)
    t, o = s.truth()["robot"], s.odometry_message().pose
    err = math.hypot(t["x"] - o.x, t["y"] - o.y)
    # drifts (not identical), by centimetres to decimetres over 4 m of driving and 4 turns
    assert 5e-3 < err < 0.3
    assert s.collisions == 0


def test_collision_stops_the_robot_at_the_wall_and_is_counted_once_per_contact():
    s = make_sim(world=room(4.0), start=(0.0, 0.0, 0.0))  # wall at x = 2
    s.command(0.22, 0.0)
    s.advance(12.0)
    r = s.cfg.robot.radius
    assert s.drive.x == pytest.approx(2.0 - r, abs=5e-3)
    assert s.truth()["robot"]["linear"] == 0.0
    assert s.collisions == 1 and s.truth()["last_collision"] == "wall"
    s.command(-0.1, 0.0)
    s.advance(1.0)
    assert s.drive.x < 2.0 - r - 0.05
    s.command(0.2, 0.0)
    s.advance(2.0)
    assert s.collisions == 2


def test_collision_with_an_object_names_it():
    objs = [{"name": "trash_can#1", "class": "trash_can", "shape": "cylinder", "x": 1.0, "y": 0.0,
             "radius": 0.15, "height": 0.35}]
    s = make_sim(world=room(6.0, objs))
    s.command(0.2, 0.0)
    s.advance(6.0)
    assert s.drive.x == pytest.approx(1.0 - 0.15 - s.cfg.robot.radius, abs=5e-3)
    assert s.truth()["last_collision"] == "trash_can#1"


def test_same_seed_same_run_different_seed_different_run():
    def run(seed):
        s = make_sim(world=room(6.0), wheel_noise=0.02, slip=0.01, lidar_noise=0.01, lidar_dropout=0.05, seed=seed)
        s.command(0.2, 0.4)
        s.advance(3.0)
        scan = s.lidar.compute_scan(s.time - 0.2)
        return s.truth()["robot"], s.odometry_message().pose, scan.ranges.tolist()

    a, b, c = run(7), run(7), run(8)
    assert a == b
    assert a[0] != c[0] and a[2] != c[2]


def test_base_fault_hook_raises_stops_wheels_and_reports_down():
    s = make_sim()
    asyncio.run(s.base.set_velocity(0.2, 0.0))
    s.advance(1.0)
    s.base.fail(True)
    assert s.base.health().state == "down"
    with pytest.raises(ConnectionError):
        asyncio.run(s.base.set_velocity(0.2, 0.0))
    s.advance(1.0)
    assert s.truth()["robot"]["linear"] == 0.0
    s.base.fail(False)
    assert s.base.health().state == "ok"
    assert s.lidar.health().ok and s.camera.health().ok


async def test_clock_speed_scales_physics_and_sensor_rates():
    cfg = load_config(env={}, overrides={"sim": {"world": "testbed", "camera": False}})
    clock = Clock(speed=10.0)
    sim = build_sim(cfg, clock)
    start = sim.pose()
    scans = []
    odoms = []

    async def take(it, out):
        async for m in it:
            out.append(m)

    tasks = [asyncio.create_task(sim.run()), asyncio.create_task(take(sim.lidar.scans(), scans)),
             asyncio.create_task(take(sim.base.odometry(), odoms))]
    try:
        await sim.base.set_velocity(0.2, 0.0)
        await clock.sleep(1.0)  # 0.1 s of wall time
        await sim.base.stop()
        await clock.sleep(1.0)
        wall_clock_s = clock.now()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    moved = math.hypot(sim.drive.x - start.x, sim.drive.y - start.y)
    assert moved == pytest.approx(0.2, rel=0.25)  # loaded machines jitter the stop time a little
    assert sim.time == pytest.approx(wall_clock_s, abs=0.3)  # within a loop iteration or two
    # ~2 s of clock time (0.2 s of wall time): 5 Hz lidar, 20 Hz odometry counted in clock time.
    # Real-time rates would give 1 scan and 4 odometry messages; a loaded machine may make the
    # sensors skip a beat (they skip rather than burst), hence the lenient lower bounds.
    assert 4 <= len(scans) <= 11
    assert 15 <= len(odoms) <= 42
    stamps = [s.stamp for s in scans]
    assert all(b - a == pytest.approx(0.2, abs=1e-6) for a, b in zip(stamps, stamps[1:]))


def walker_room(robot_y: float) -> dict:
    w = room(8.0)
    w["people"] = [{"name": "person#1", "path": [[-3.0, 0.0], [3.0, 0.0]], "speed": 0.5}]
    return w


@pytest.mark.parametrize("attentive", [True, False])
def test_people_stop_short_of_a_standing_robot_unless_told_to_walk_blindly(attentive):
    # the robot stands on the person's line: an attentive one stops short and turns back, a blind one walks into it
    s = make_sim(world=walker_room(0.0), start=(1.5, 0.0, 0.0), people_yield=attentive)
    closest, furthest_x = math.inf, -math.inf
    for _ in range(40):  # 40 s: two round trips' worth
        s.advance(1.0)
        p = s.world.people[0]
        closest = min(closest, math.hypot(p.x - 1.5, p.y))
        furthest_x = max(furthest_x, p.x)
    if attentive:
        assert s.collisions == 0
        assert closest >= 0.2 + s.cfg.robot.radius  # no contact, ever
        assert closest < 0.2 + s.cfg.robot.radius + 0.1  # but it did come up to the robot (not a no-op)
        assert furthest_x < 1.5  # it never got past
    else:
        assert s.collision_kinds["struck_while_stopped"] >= 1
        assert furthest_x > 2.9  # walked through to the end of its path


def test_attentive_people_walk_past_a_robot_beside_their_path():
    s = make_sim(world=walker_room(0.0), start=(0.0, 0.4, 0.0))  # 0.4 m off their line: room to pass
    furthest_x = -math.inf
    for _ in range(20):
        s.advance(1.0)
        furthest_x = max(furthest_x, s.world.people[0].x)
    assert furthest_x > 2.9 and s.collisions == 0
