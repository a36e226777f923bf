"""Simulated LDS-01: ranges against analytic geometry, limits, noise/dropouts, per-beam poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim import Simulation
from drivers.sim.lidar import N_BEAMS, raycast
from drivers.sim.world import world_from_dict
from robotd.clock import Clock
from robotd.config import load_config


def square(half: float, objects=None) -> dict:
    h = half
    return {"walls": [{"points": [[-h, -h], [h, -h], [h, h], [-h, h]], "closed": True, "texture": "solid"}],
            "objects": objects or []}


def square_range(ox, oy, ang, h):
    """Distance from (ox, oy) inside the square |x|,|y| <= h to its wall along ``ang``."""
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (h - ox) / c, np.where(c < 0, (-h - ox) / c, np.inf))
        ty = np.where(s > 0, (h - oy) / s, np.where(s < 0, (-h - oy) / s, np.inf))
    return np.minimum(tx, ty)


def sim_in(world: dict, start, **sim) -> Simulation:
    opts = {"wheel_noise": 0.0, "slip": 0.0, "lidar_noise": 0.0, "lidar_dropout": 0.0, "start": start,
            "camera": False, **sim}
    cfg = load_config(env={}, overrides={"sim": opts})
    return Simulation(cfg, Clock(), world=world_from_dict(world))


def test_raycast_matches_the_analytic_square_room():
    w = world_from_dict(square(1.5))
    ang = np.radians(np.arange(360.0)) + 0.123
    ox, oy = np.full(360, 0.3), np.full(360, -0.4)
    r = raycast(w, ox, oy, ang, 0.17)
    np.testing.assert_allclose(r, square_range(0.3, -0.4, ang, 1.5), atol=1e-9)


def test_scan_from_a_standing_robot_uses_the_laser_mount_and_ros_conventions():
    s = sim_in(square(1.5), start=(0.2, 0.1, 0.7))
    s.advance(0.3)
    scan = s.lidar.compute_scan(s.time - 0.2)
    assert len(scan.ranges) == N_BEAMS and scan.ranges.dtype == np.float32
    assert scan.angle_min == 0.0 and scan.angle_increment == pytest.approx(math.radians(1))
    assert scan.time_increment == pytest.approx(0.2 / 360) and scan.frame_id == "laser"
    th = 0.7
    lx, ly = 0.2 + math.cos(th) * -0.032, 0.1 + math.sin(th) * -0.032  # LDS-01 sits 32 mm behind centre
    expect = square_range(lx, ly, th + scan.angles, 1.5)
    np.testing.assert_allclose(scan.ranges, expect, atol=1e-5)
    # beam 0 looks forward, beam 90 to the left (counter-clockwise)
    pts = scan.points()
    assert pts[0, 0] > 0 and abs(pts[0, 1]) < 1e-6
    assert pts[90, 1] > 0


def test_cylinder_and_out_of_range_give_analytic_ranges_and_zero():
    obj = [{"name": "trash_can#1", "class": "trash_can", "shape": "cylinder", "x": 1.0, "y": 0.0,
            "radius": 0.15, "height": 0.35}]
    s = sim_in(square(2.5, obj), start=(-1.0, 0.0, 0.0))
    s.advance(0.3)
    scan = s.lidar.compute_scan(s.time - 0.2)
    lx = -1.032
    d = 1.0 - lx
    assert scan.ranges[0] == pytest.approx(d - 0.15, abs=1e-5)
    # a beam grazing the cylinder at angle a: the near root of the ray–circle quadratic
    a = math.radians(3)
    b = d * math.cos(a)
    expect = b - math.sqrt(0.15**2 - (d * math.sin(a)) ** 2)
    assert scan.ranges[3] == pytest.approx(expect, abs=1e-5)
    # past the cylinder the far wall is 3.53 / cos 20° m away: beyond range_max, so "no return"
    assert scan.ranges[20] == 0.0
    assert not scan.valid[20]
    assert scan.ranges[180] == pytest.approx(2.5 + lx, abs=1e-5)


def test_objects_below_the_scan_plane_are_invisible_to_the_lidar():
    low = [{"name": "robot#1", "class": "robot", "shape": "box", "x": 0.8, "y": 0.0, "size": [0.2, 0.2],
            "height": 0.12}]
    s = sim_in(square(1.5, low), start=(0.0, 0.0, 0.0))
    scan = s.lidar.compute_scan(s.time)
    assert scan.ranges[0] == pytest.approx(1.532, abs=1e-5)


def test_noise_and_dropouts_have_the_configured_statistics():
    s = sim_in(square(1.5), start=(0.0, 0.0, 0.0), lidar_noise=0.01, lidar_dropout=0.2, seed=5)
    truth = square_range(-0.032, 0.0, np.radians(np.arange(360.0)), 1.5)
    errs, drops = [], []
    for _ in range(20):
        r = s.lidar.compute_scan(s.time).ranges.astype(np.float64)
        drops.append(np.mean(r == 0.0))
        errs.append((r - truth)[r > 0])
    e = np.concatenate(errs)
    assert np.mean(drops) == pytest.approx(0.2, abs=0.03)
    assert np.std(e) == pytest.approx(0.01, rel=0.15) and abs(np.mean(e)) < 2e-3


def test_each_beam_is_cast_from_the_pose_at_its_own_time():
    # spinning on the spot at the room centre: beam i is measured at t0 + i·Δt, when the
    # robot has turned by w·i·Δt more, so the scan is skewed against a static one
    s = sim_in(square(1.5), start=(0.0, 0.0, 0.0), lidar_noise=0.0)
    w = 2.0
    s.command(0.0, w)
    s.advance(1.0)
    t0 = s.time - 0.2
    hist = s.history_array()
    th0 = np.interp(t0, hist[:, 0], np.unwrap(hist[:, 3]))
    scan = s.lidar.compute_scan(t0)
    i = np.arange(360)
    th = th0 + w * i * scan.time_increment
    lx, ly = -0.032 * np.cos(th), -0.032 * np.sin(th)
    expect = square_range(lx, ly, th + np.radians(i), 1.5)
    np.testing.assert_allclose(scan.ranges, expect, atol=1e-4)
    static = square_range(-0.032 * np.cos(th0), -0.032 * np.sin(th0), th0 + np.radians(i), 1.5)
    assert np.max(np.abs(scan.ranges - static)) > 0.1


def test_lidar_fault_hook_reports_down():
    s = sim_in(square(1.5), start=(0.0, 0.0, 0.0))
    s.lidar.fail(True)
    assert s.lidar.health().state == "down"
    s.lidar.fail(False)
    assert s.lidar.health().state == "ok"
