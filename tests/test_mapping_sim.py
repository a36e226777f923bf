"""The daemon in the simulator, driven through the API: its map matches the world and its pose the truth."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy import ndimage

from robotd.mapping.se2 import compose, transform_points

pytestmark = pytest.mark.slow


def _cells(xy: np.ndarray, res: float) -> set[tuple[int, int]]:
    return set(map(tuple, np.floor(xy / res).astype(np.int64).tolist()))


def _tolerant_iou(a: set, b: set) -> float:
    """IoU of two cell sets, each widened by one cell: a one-cell tolerance.

    Widening both sides makes the score blind to wall *thickness* (the true walls,
    ray cast exactly, fall two cells thick where a wall lies on a cell boundary; the
    map, drawn on a lattice rotated with the start heading, samples a wall more
    sparsely) but not to misplacement: a map shifted by one cell (5 cm) scores
    about 0.74, one rotated by 1° about 0.80, a correct one about 0.9.
    """
    def widen(s):
        return {(i + di, j + dj) for (i, j) in s for di in (-1, 0, 1) for dj in (-1, 0, 1)}

    wa, wb = widen(a), widen(b)
    return len(wa & wb) / len(wa | wb)


def test_daemon_maps_the_testbed_through_the_api(sim_daemon):
    from drivers.sim.lidar import RANGE_MAX, raycast

    d = sim_daemon
    if d.ctx.mapping is None or d.ctx.sim is None:
        pytest.skip("no mapper or no simulator in this build")
    sim = d.ctx.sim
    start = np.array(sim.pose().as_tuple())
    # the true trajectory, sampled as we drive (the simulator keeps only 2 s of pose history)
    visited = [start]
    with d.client() as c:
        # turn on the spot, drive a little, turn again: the LDS sees the whole room
        for lin, ang, secs in [(0.0, 0.6, 11.0), (0.12, 0.0, 3.0), (0.0, -0.6, 11.0), (-0.12, 0.0, 3.0)]:
            t_end = time.monotonic() + secs / d.cfg.sim.speed
            while time.monotonic() < t_end:
                assert c.post("/api/cmd_vel", json={"linear": lin, "angular": ang}).status_code == 200
                time.sleep(0.1)
                visited.append(np.array(sim.pose().as_tuple()))
        c.post("/api/cmd_vel", json={"linear": 0.0, "angular": 0.0})
        time.sleep(2.5)
        r = c.get("/api/map?format=json")
        assert r.status_code == 200
    est = d.ctx.bus.pose.latest
    assert est.state == "mapping"
    truth = np.array(sim.pose().as_tuple())
    est_world = compose(start, np.array(est.pose.as_tuple()))  # the map frame starts at the start pose
    od = compose(start, np.array(d.ctx.bus.odom.latest.pose.as_tuple()))
    assert math.hypot(*(od[:2] - truth[:2])) < 0.05  # the odometry is good here; the mapper must not be worse
    assert math.hypot(*(est_world[:2] - truth[:2])) < 0.05
    grid = d.ctx.bus.map.latest
    occ = grid.data > 65
    rr, cc = np.nonzero(occ)
    centres = np.stack([grid.origin.x + (cc + 0.5) * grid.resolution, grid.origin.y + (rr + 0.5) * grid.resolution], 1)
    est_cells = _cells(transform_points(start, centres), grid.resolution)
    # the truth: what a perfect LDS saw from the true trajectory
    lidar = d.cfg.robot
    pts = []
    ang = np.radians(np.arange(360.0))
    for x, y, th in visited:
        lx, ly, _ = compose(np.array([x, y, th]), np.array([lidar.lidar_x, lidar.lidar_y, lidar.lidar_yaw]))
        rng = raycast(sim.world, np.full(360, lx), np.full(360, ly), ang + th + lidar.lidar_yaw, sim.lidar.z, RANGE_MAX + 1)
        ok = rng < RANGE_MAX
        pts.append(np.stack([lx + rng[ok] * np.cos(ang[ok] + th), ly + rng[ok] * np.sin(ang[ok] + th)], 1))
    truth_cells = _cells(np.concatenate(pts), grid.resolution)
    iou = _tolerant_iou(est_cells, truth_cells)
    assert iou >= 0.8, f"occupied-cell IoU {iou:.2f} (map {len(est_cells)} cells, truth {len(truth_cells)})"


def test_turning_on_the_spot_with_perfect_data_does_not_drift():
    """The daemon test above, reduced: no event loop, no timing, no noise, no de-skew."""
    import dataclasses

    from drivers.sim.simulation import Simulation
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.mapping.service import MappingService

    quiet = {"seed": 3, "camera": False, "lidar_noise": 0.0, "lidar_dropout": 0.0, "wheel_noise": 0.0, "slip": 0.0}
    cfg = load_config(env={}, overrides={"sim": quiet})
    sim = Simulation(cfg, Clock())
    mapper = MappingService(Bus(), cfg, Clock())
    start = np.array(sim.pose().as_tuple())
    odom_t: list[float] = []
    odom_p: list[tuple[float, float, float]] = []
    scan_t0 = sim.time
    sim.command(0.0, 0.6)
    worst = 0.0
    while sim.time < 11.0:
        sim.advance(0.05)
        o = sim.odometry_message()
        odom_t.append(o.stamp)
        odom_p.append(o.pose.as_tuple())
        if sim.time >= scan_t0 + 0.2 - 1e-9:
            h = sim.history_array()
            at = h[np.argmin(abs(h[:, 0] - scan_t0))]
            frozen = np.array([at, at + [10.0, 0, 0, 0]])  # every beam from the pose at the scan's stamp
            scan = dataclasses.replace(sim.lidar.compute_scan(scan_t0, frozen), time_increment=0.0)
            mapper._process(scan, np.array(odom_t[-60:]), np.array(odom_p[-60:]))
            scan_t0 += 0.2
            est = compose(start, compose(mapper._target, np.array(odom_p[-1])))
            truth = np.array(sim.pose().as_tuple())
            worst = max(worst, math.hypot(*(est[:2] - truth[:2])))
    od = compose(start, np.array(odom_p[-1]))
    assert math.hypot(*(od[:2] - np.array(sim.pose().as_tuple())[:2])) < 1e-3  # the odometry is perfect
    assert worst < 0.02, f"the mapper drifted {worst:.3f} m with perfect scans and odometry"
