"""The map's memory grows with the explored area, not with the time spent driving around in it."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from robotd.mapping import synthetic as syn
from robotd.mapping.grid import ProbabilityGrid, cast_rays
from robotd.mapping.se2 import compose, transform_points
from robotd.mapping.slam import Slam, SlamConfig
from robotd.mapping.submaps import LoopGridCache, Submap, crop_to_observed

ANGLES = np.radians(np.arange(360.0))


def _laps(world, laps: int, cfg: SlamConfig, seed: int = 1, step: float = 0.15, change=None):
    """Drive round the block ``laps`` times; per lap: nodes, submaps, map bytes, traced bytes; per scan: error.

    ``change(lap)`` may return a new world for that lap (0-based; furniture moved).
    """
    rng = np.random.default_rng(seed)
    truth = syn.drive_loop(laps, step)
    odom = syn.drifting_odometry(truth, rng)
    per_lap = len(truth) // laps
    slam = Slam(cfg)
    anchors, rows = [], []
    tracemalloc.start()
    try:
        for k in range(len(truth)):
            if change is not None and k % per_lap == 0:
                new = change(k // per_lap)
                world = world if new is None else new
            pts = syn.points_from_ranges(syn.raycast(world, truth[k], ANGLES, 3.5, rng, 0.005), ANGLES)
            anchors.append(slam.add_scan(0.2 * k, pts, odom[k]).anchor)
            if (k + 1) % per_lap == 0:
                rows.append({"nodes": len(slam.node_local), "submaps": len(slam.submaps),
                             "revisits": slam.stats["revisits"], "map_bytes": sum(slam.memory_bytes().values()),
                             "traced": tracemalloc.get_traced_memory()[0]})
    finally:
        tracemalloc.stop()
    slam.optimize()
    est = np.array([slam.anchored_pose(a) for a in anchors])  # map frame == truth frame: both start at truth[0]
    err = np.hypot(est[:, 0] - truth[:, 0], est[:, 1] - truth[:, 1])
    odom_err = np.hypot(odom[:, 0] - truth[:, 0], odom[:, 1] - truth[:, 1])
    return slam, rows, err.reshape(laps, -1) if len(err) % laps == 0 else err[: per_lap * laps].reshape(laps, -1), \
        odom_err[: per_lap * laps].reshape(laps, -1)


# a cupboard against the south wall, beside the route, that appears on the fifth lap
CUPBOARD = np.array(syn.box(6.0, 0.0, 7.2, 0.7), float)


@pytest.fixture(scope="module")
def five_laps():
    """Four laps round the block of the same world, then a fifth with new furniture (one run for both tests)."""
    base = syn.loop_world()
    return _laps(base, 5, SlamConfig(max_range=3.5), change=lambda lap: np.concatenate([base, CUPBOARD]) if lap == 4 else None)


@pytest.mark.slow
def test_driving_the_same_loop_again_and_again_adds_nothing_to_the_map(five_laps):
    slam, rows, err, odom_err = five_laps
    # the first lap maps the loop; the second closes it and finds the robot on mapped ground
    second, third, fourth = rows[1], rows[2], rows[3]
    assert second["revisits"] >= 1, rows
    assert fourth["nodes"] == second["nodes"], rows
    assert fourth["submaps"] == second["submaps"], rows
    # bytes at the same place on each lap (the front end's two scratch submaps come and go)
    assert fourth["map_bytes"] <= 1.02 * third["map_bytes"], rows
    # everything Python allocated: flat from lap to lap (it grew by ~8 MB a lap when every scan
    # became a node and every 40th a submap)
    assert fourth["traced"] - third["traced"] < 1.0e6, rows
    # and the robot is localised as well as while it mapped the loop (the map's own error, ~3 cm
    # here, is the floor: mapping every lap instead leaves 0.033 m on each); odometry is metres off
    assert odom_err[3].mean() > 1.0
    assert err[3].mean() < err[0].mean() + 0.01, f"fourth lap {err[3].mean():.3f} m, first {err[0].mean():.3f} m"
    assert err[:4].max() < 0.1


@pytest.mark.slow
def test_new_furniture_on_mapped_ground_is_mapped(five_laps):
    """Revisiting is not a frozen map: where the old map no longer explains the scans, mapping resumes."""
    slam, rows, err, _ = five_laps
    assert rows[4]["nodes"] > rows[3]["nodes"], rows  # the cupboard is new ground
    assert rows[4]["revisits"] > rows[3]["revisits"], rows  # and once past it, the robot is back on mapped ground
    g = slam.render()
    rr, cc = np.nonzero(g.probability() > 0.65)
    xy = np.stack([(cc + g.offset[1] + 0.5) * g.resolution, (rr + g.offset[0] + 0.5) * g.resolution], 1)
    front = (np.abs(xy[:, 1] - 0.7) < 0.08) & (xy[:, 0] > 6.2) & (xy[:, 0] < 7.0)
    assert front.sum() >= 10, "the cupboard's front is not in the map"
    assert err[4].mean() < err[0].mean() + 0.01


def _grid_from_scans(n: int = 6) -> ProbabilityGrid:
    world = syn.loop_world()
    g = ProbabilityGrid(0.05)
    for k in range(n):
        pose = np.array([1.5 + 0.3 * k, 1.5, 0.2 * k])
        pts = transform_points(pose, syn.points_from_ranges(syn.raycast(world, pose, ANGLES, 3.5), ANGLES))
        g.insert(cast_rays(pose[:2], pts, 0.05, subcell=True))
    return g


def test_cropping_a_finished_grid_keeps_its_matching_field():
    g = _grid_from_scans()
    full = g.matching_field(1.0).copy()
    off0 = g.offset.copy()
    shape0 = g.shape
    crop_to_observed(g)
    assert g.shape[0] * g.shape[1] < 0.6 * shape0[0] * shape0[1]  # the growth margin is gone
    f = g.matching_field(1.0)
    r0, c0 = g.offset - off0
    window = full[r0 : r0 + f.shape[0], c0 : c0 + f.shape[1]]
    assert np.allclose(f, window, atol=1e-6)
    outside = full.copy()
    outside[r0 : r0 + f.shape[0], c0 : c0 + f.shape[1]] = 0
    assert outside.max() == 0  # nothing of the field was cut off


def test_loop_grid_pyramids_are_kept_for_a_bounded_number_of_submaps():
    cache = LoopGridCache(capacity=2)
    subs = []
    for i in range(4):
        sm = Submap(i, i, np.zeros(3), 0.05, cache=cache)
        g = _grid_from_scans(2 + i)
        sm.grid = g
        sm.finish()
        subs.append(sm)
    first = subs[0].loop_grid(1.0, 6).pyramid[3].copy()
    for sm in subs[1:]:
        sm.loop_grid(1.0, 6)
    assert len(cache) == 2
    assert sum(sm._loop is not None for sm in subs) == 2
    assert subs[0]._loop is None  # least recently used: dropped…
    again = subs[0].loop_grid(1.0, 6).pyramid[3]
    assert np.array_equal(first, again)  # …and rebuilt identical when needed
    assert cache.built == 5


def test_revisiting_scans_are_anchored_to_the_map_not_to_the_last_node():
    """A pose reported while revisiting moves with the old map when the graph is optimised later."""
    slam = Slam(SlamConfig(max_range=3.5))
    world = syn.loop_world()
    truth = syn.drive_loop(1.6, 0.15)
    rng = np.random.default_rng(2)
    odom = syn.drifting_odometry(truth, rng)
    res = None
    for k in range(len(truth)):
        res = slam.add_scan(0.2 * k, syn.points_from_ranges(syn.raycast(world, truth[k], ANGLES, 3.5), ANGLES), odom[k])
        if slam.revisiting and res.node is None:
            break
    assert slam.revisiting, "the loop was never recognised as mapped ground"
    node, _ = res.anchor
    assert any(node in sm.nodes for sm in slam.submaps if sm.finished)  # a node of the old map, not the last one
    assert node != len(slam.node_local) - 1
    assert np.allclose(slam.anchored_pose(res.anchor), res.pose, atol=1e-9)
    assert math.hypot(*(res.pose[:2] - truth[k][:2])) < 0.05  # the map frame is the truth's (both start at truth[0])
    # a map save optimises the graph: the pose of a revisiting robot must not jump back to its last node's
    for j in range(k + 1, min(k + 90, len(truth))):
        res = slam.add_scan(0.2 * j, syn.points_from_ranges(syn.raycast(world, truth[j], ANGLES, 3.5), ANGLES), odom[j])
    assert slam.revisiting
    before = res.pose
    slam.optimize()
    after = compose(slam.correction, res.local)
    # (it moves with the submap it is localised on: here not at all; re-deriving the correction from
    # the last node, as while mapping, moved it by the front end's drift since, 1.9 mm on this clean run)
    assert math.hypot(*(after[:2] - before[:2])) < 2e-4, (before, after)


def test_a_revisiting_scan_is_placed_from_the_corrected_nodes_where_it_matched():
    """Localised on an old submap, the robot is where the graph now puts that part of the map.

    A submap is only as rigid as the front end was while building it; the graph corrects its
    nodes one by one afterwards. Here the graph is bent by hand (every node of the submap but its
    anchor moved 6 cm), as an optimisation would after a loop closure: the robot revisiting that
    place must move with those nodes, not stay where the submap's anchor alone puts it.
    """
    world = syn.loop_world()
    truth = syn.drive_loop(1.6, 0.15)
    odom = syn.drifting_odometry(truth, np.random.default_rng(2))
    shift = np.array([0.06, 0.0, 0.0])

    def run(bend: bool) -> np.ndarray:
        slam = Slam(SlamConfig(max_range=3.5))

        def scan(j):
            return slam.add_scan(0.2 * j, syn.points_from_ranges(syn.raycast(world, truth[j], ANGLES, 3.5), ANGLES), odom[j])

        k = 0
        while k < len(truth) and not (slam.revisiting and slam._revisit.node >= 0):  # a match on the old map
            scan(k)
            k += 1
        assert slam.revisiting, "the loop was never recognised as mapped ground"
        sm = slam._revisit.submap
        assert slam._revisit.node != sm.anchor_node
        if bend:
            for n in sm.nodes:
                if n != sm.anchor_node:
                    slam.graph.poses[n] = slam.graph.poses[n] + shift
        for j in range(k, k + 3 * slam.cfg.revisit_every):
            res = scan(j)
        assert slam.revisiting and res.node is None
        return res.pose

    moved = run(True) - run(False)
    # the anchor alone would not have moved it at all
    assert math.hypot(*(moved[:2] - shift[:2])) < 0.005, moved


@pytest.mark.slow
def test_sim_benchmark_drives_its_tour_without_collisions_and_beats_odometry(tmp_path):
    """bench/slam.py --sim: the waypoint tour stays clear of the world, and the map is better than odometry."""
    import json

    from conftest import load_bench

    bench = load_bench("slam")
    out = tmp_path / "sim.json"
    assert bench.main(["--sim", "testbed", "--laps", "2", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["perf"]["collisions"] == 0
    assert r["travelled_m"] > 15.0
    assert r["metrics"]["rel_10m"]["trans_mean_m"] < 0.5 * r["odometry_metrics"]["rel_10m"]["trans_mean_m"]
    assert r["metrics"]["ate"]["rmse_m"] < 0.03
