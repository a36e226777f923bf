"""The mapper's algorithms on synthetic scans with exact ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.mapping import synthetic as syn
from robotd.mapping.grid import ProbabilityGrid, cast_rays
from robotd.mapping.pose_graph import PoseGraph
from robotd.mapping.scan_matcher import MatchGrid, correlative_search, refine, voxel_filter
from robotd.mapping.se2 import between, compose, inverse, transform_points, wrap
from robotd.mapping.slam import Slam, SlamConfig

ANGLES = np.radians(np.arange(360.0))  # LDS-01: 360 beams, 1°


def scan_at(world, pose, rng=None, noise=0.0, max_range=3.5):
    return syn.points_from_ranges(syn.raycast(world, pose, ANGLES, max_range, rng, noise), ANGLES)


def test_se2_inverse_and_between_are_consistent():
    a = np.array([1.0, -2.0, 0.7])
    b = np.array([-0.3, 0.5, -2.9])
    assert np.allclose(compose(a, inverse(a)), 0, atol=1e-12)
    assert np.allclose(compose(a, between(a, b)), b, atol=1e-12)


def test_ray_cast_marks_free_cells_up_to_the_wall_and_the_wall_occupied():
    g = ProbabilityGrid(0.05)
    g.insert_scan(np.array([0.0, 0.0]), np.array([[1.0, 0.0]]))
    occ = g.to_ros()
    r, c = 0 - g.offset[0], 20 - g.offset[1]  # lattice cell of x = 1.0 m (col 20), y = 0
    assert occ[r, c] > 50
    assert all(0 <= occ[r, cc] < 50 for cc in range(0 - g.offset[1], c))
    assert occ[r + 3, c] == -1  # never observed


def test_grid_grows_and_keeps_what_it_had():
    g = ProbabilityGrid(0.05, margin_m=0.5)
    g.insert_scan(np.array([0.0, 0.0]), np.array([[1.0, 0.0]]))
    before = g.to_ros().copy()
    off0 = g.offset.copy()
    g.insert_scan(np.array([0.0, 0.0]), np.array([[-6.0, 4.0]]))
    after = g.to_ros()
    d = off0 - g.offset
    assert after.shape[0] > before.shape[0] and after.shape[1] > before.shape[1]
    sub = after[d[0] : d[0] + before.shape[0], d[1] : d[1] + before.shape[1]]
    # the first ray's cells are unchanged except where the second ray crossed them
    assert (sub[before > 50] > 50).all()


def test_rays_never_clear_their_own_hit_cells():
    rays = cast_rays(np.zeros(2), np.array([[2.0, 0.0], [2.0, 0.04], [1.0, 1.0]]), 0.05)
    hits = {tuple(h) for h in rays.hit}
    assert not hits & {tuple(m) for m in rays.miss}


@pytest.mark.parametrize("delta", [(0.07, -0.04, math.radians(2.5)), (-0.12, 0.09, math.radians(-4.0)), (0.02, 0.03, 0.0)])
def test_known_transform_recovered_from_synthetic_scans(delta):
    """A scan taken at a known offset from the mapped pose is placed within 1 cm and 0.5°."""
    world = syn.loop_world()
    rng = np.random.default_rng(3)
    a = np.array([2.0, 4.5, 0.3])
    g = ProbabilityGrid(0.05)
    for k in range(3):  # a few noisy scans from nearby poses build the reference map
        p = compose(a, np.array([0.05 * k, 0.0, 0.02 * k]))
        g.insert_scan(p[:2], transform_points(p, scan_at(world, p, rng, 0.005)))
    mg = MatchGrid.build(g.matching_field(1.0), g.offset, g.resolution, 1)
    b = compose(a, np.array(delta))
    pts = scan_at(world, b, rng, 0.005)
    found = correlative_search(mg, voxel_filter(pts, 0.1), a, 0.15, math.radians(5))
    assert found is not None
    ref = refine(mg, voxel_filter(pts, 0.05), found.pose)
    err = between(b, ref.pose)
    assert math.hypot(err[0], err[1]) <= 0.01
    assert abs(math.degrees(err[2])) <= 0.5


@pytest.mark.parametrize("cost", [0.0, 50.0])
def test_branch_and_bound_equals_exhaustive_search(cost):
    """The pyramid bound prunes without changing the answer (also with the distance cost, applied to leaves)."""
    world = syn.loop_world()
    a = np.array([9.8, 2.2, 1.9])
    g = ProbabilityGrid(0.05)
    g.insert_scan(a[:2], transform_points(a, scan_at(world, a)))
    f = g.matching_field(1.0)
    pts = voxel_filter(scan_at(world, compose(a, np.array([0.4, -0.3, 0.1]))), 0.1)
    guess = a
    exhaustive = correlative_search(MatchGrid.build(f, g.offset, 0.05, 1), pts, guess, 0.6, 0.2, cost_trans=cost, cost_rot=cost / 10)
    bnb = correlative_search(MatchGrid.build(f, g.offset, 0.05, 5), pts, guess, 0.6, 0.2, cost_trans=cost, cost_rot=cost / 10)
    assert bnb is not None and exhaustive is not None
    assert bnb.score == pytest.approx(exhaustive.score, abs=1e-6)
    assert np.allclose(bnb.pose, exhaustive.pose, atol=1e-9)


def test_in_a_corridor_the_front_end_search_keeps_the_prediction_along_the_axis():
    """A bare corridor cannot place a scan along its axis; the search must not pick a lattice point cells off.

    Without a cost for straying from the prediction the scan snapped back onto the
    map's own scan position (the walls' hits at far range are a dotted line, and
    the dots line up when the robot has not moved): 5-10 cm off per step in the
    simulated house's 1 m corridor (its 10 m relations 0.048 -> 0.026-0.033 m with the cost).
    """
    world = np.array([(-20.0, 0.0, 20.0, 0.0), (-20.0, 1.0, 20.0, 1.0)])
    rng = np.random.default_rng(2)
    a = np.array([0.0, 0.5, 0.0])
    g = ProbabilityGrid(0.05)
    g.insert_scan(a[:2], transform_points(a, scan_at(world, a, rng, 0.005)))
    mg = MatchGrid.build(g.matching_field(1.0), g.offset, 0.05, 1)
    cfg = SlamConfig()
    off = {0.0: [], cfg.search_cost_trans: []}
    for dx in (0.04, 0.06, 0.09):
        b = np.array([dx, 0.5, 0.0])  # the prediction is right: odometry is good over 5-10 cm
        pts = scan_at(world, b, rng, 0.005)
        pts = voxel_filter(pts[np.hypot(pts[:, 0], pts[:, 1]) < 2.8], cfg.search_voxel)
        for cost in off:
            f = correlative_search(mg, pts, b, cfg.local_lin_window, cfg.local_ang_window,
                                   cost_trans=cost, cost_rot=cfg.search_cost_rot)
            off[cost].append(abs(f.pose[0] - dx))
    assert max(off[0.0]) >= 0.04  # the premise: without the cost it slides
    assert max(off[cfg.search_cost_trans]) < 0.025  # the default keeps the prediction (half a cell)


def test_in_a_bare_corridor_the_front_end_keeps_up_with_good_odometry():
    """Short steps get a firm odometry prior (``prior_sigma0``): the scan cannot see motion along a bare corridor.

    With the constant weak prior the scan held the robot back, every step, onto where
    the map's scans were taken: 2.3 m lost over 6 m (odometry: 2 cm).
    """
    world = np.array([(-1.0, 0.0, 30.0, 0.0), (-1.0, 1.0, 30.0, 1.0), (-1.0, 0.0, -1.0, 1.0)])
    rng = np.random.default_rng(1)
    truth = np.array([[0.5 + 0.04 * k, 0.5, 0.0] for k in range(150)])  # 0.2 m/s at 5 Hz
    odom = syn.drifting_odometry(truth, rng, scale_bias=0.0, heading_bias=0.0, trans_noise=0.02, rot_noise=0.0005)
    scans = [scan_at(world, t, rng, 0.005) for t in truth]
    end = {}
    for sigma0 in (0.0, SlamConfig().prior_sigma0):
        slam = Slam(SlamConfig(loop_every=10**9, loop_spacing=0.0, max_range=3.5, prior_sigma0=sigma0))
        last = [slam.add_scan(0.2 * k, p, o).local for k, (p, o) in enumerate(zip(scans, odom))][-1]
        end[sigma0] = abs(last[0] - truth[-1, 0])
    assert end[0.0] > 1.0  # the premise: with the constant weak prior it falls metres behind
    assert end[SlamConfig().prior_sigma0] < 0.4


def test_pose_graph_spreads_a_loop_closure_error():
    """A square driven with a heading bias does not close; one loop edge closes it."""
    truth = [np.array([0.0, 0.0, 0.0])]
    steps = [np.array([1.0, 0.0, 0.0])] * 4 + [np.array([0.0, 0.0, math.pi / 2])]
    steps = (steps * 4)[:-1]
    for s in steps:
        truth.append(compose(truth[-1], s))
    truth = np.array(truth)
    g = PoseGraph()
    est = [truth[0]]
    for k in range(1, len(truth)):
        z = between(truth[k - 1], truth[k]) + np.array([0.0, 0.0, 0.03])  # biased odometry
        est.append(compose(est[-1], z))
        g.add_edge(k - 1, k, z, (0.05, 0.02))
    g.poses = np.array(est)
    end_err_before = np.hypot(*(g.poses[-1, :2] - truth[-1, :2]))
    # the last pose sees the first: a correct loop edge, plus a wildly wrong one that the robust loss must absorb
    g.add_edge(0, len(truth) - 1, between(truth[0], truth[-1]), (0.05, 0.02), robust=True)
    g.add_edge(5, 15, np.array([3.0, -2.0, 1.0]), (0.05, 0.02), robust=True)
    g.optimize()
    end_err_after = np.hypot(*(g.poses[-1, :2] - truth[-1, :2]))
    assert end_err_before > 0.5
    assert end_err_after < 0.15
    assert np.abs(wrap(g.poses[:, 2] - truth[:, 2])).max() < math.radians(8)


def _run_loop(cfg: SlamConfig, seed: int = 1, noise: float = 0.01):
    world = syn.loop_world()
    rng = np.random.default_rng(seed)
    truth = syn.drive_loop(laps=1.25, step=0.1)
    odom = syn.drifting_odometry(truth, rng, scale_bias=0.0, heading_bias=0.03)
    slam = Slam(cfg)
    for k, (t, o) in enumerate(zip(truth, odom)):
        slam.add_scan(0.2 * k, scan_at(world, t, rng, noise), o)
    slam.optimize()
    idx = np.array(slam.node_scan)
    return truth[idx], slam.graph.poses, odom[idx], slam


def _aligned_error(truth, est):
    from robotd.mapping.evaluation import ate

    return ate(truth, est)["rmse_m"]


@pytest.mark.slow
def test_synthetic_loop_is_closed():
    """Drifting odometry around the block (LDS-like 3.5 m range): loop closure removes the drift.

    With 1 cm range noise the front end alone now stays within about a centimetre here, so the
    ranges are noisier (3 cm, a cheap lidar on dark surfaces): the front end then drifts 3-5 cm
    over the lap and the loop closer must bring that under 2 cm.
    """
    # revisit=False: this is the loop closer itself, searching on every lap; revisiting (tracking on the
    # old map instead of searching it, tests/test_mapping_memory.py) would stop after the first closure
    truth, est, odom, slam = _run_loop(SlamConfig(scans_per_submap=30, max_range=3.5, revisit=False), noise=0.03)
    _, est_open, _, _ = _run_loop(SlamConfig(scans_per_submap=30, max_range=3.5, loop_every=10**9, loop_spacing=0.0, revisit=False), noise=0.03)
    assert slam.stats["loops"] > 10
    e_odom, e_open, e_closed = _aligned_error(truth, odom), _aligned_error(truth, est_open), _aligned_error(truth, est)
    assert e_odom > 1.0  # the odometry drift is real
    assert e_open > 0.025  # and scan matching alone does not remove it
    assert e_closed < 0.02
    assert e_closed < 0.5 * e_open
    # every accepted loop edge is right (none wrong by more than 10 cm)
    for e in slam.graph.edges:
        if e.robust:
            d = between(between(truth[e.i], truth[e.j]), e.z)
            assert math.hypot(d[0], d[1]) < 0.1


@pytest.mark.slow
def test_a_recent_loop_closure_bounds_how_far_the_next_one_may_move_the_robot():
    """A match 1 m from where the graph puts the robot is a look-alike place, not drift, right after a closure.

    After a lap the travel since the first submap allows metres of drift; what bounds it is
    the travel since loop closures last corrected the graph (Freiburg 79 had ~40 such
    edges 2.5 m wrong, all after a recent closure).
    """
    from robotd.mapping.loop_closure import LoopMatch

    truth, est, odom, slam = _run_loop(SlamConfig(scans_per_submap=30, max_range=3.5, revisit=False))
    assert slam.stats["loops"] > 0 and slam._anchored_travel is not None
    node = len(slam.node_local) - 1
    off = np.array([1.0, 0.0, 0.0])

    def look_alike(sm, p_search, p_refine, guess, **window):
        return LoopMatch(compose(guess, off), 0.9, 0.01, 0.001)

    slam.loop_closer.match = look_alike
    slam._anchored_travel = slam.node_travel[node] - 1.0  # corrected 1 m ago
    before = slam.loop_closer.rejected.get("implausible", 0)
    assert slam._search_loops(node) == 0
    assert slam.loop_closer.rejected.get("implausible", 0) > before
    # with no correction since the submaps were built (a lap ago) the same shift is plausible drift
    slam._anchored_travel = None
    assert slam._search_loops(node) > 0


@pytest.mark.slow
def test_right_after_a_closure_the_loop_search_covers_only_the_drift_the_gate_allows(monkeypatch):
    """The loop closer searches no further than the plausibility gate would accept, and still closes.

    A match further off than the drift since the last correction is rejected anyway, so searching
    ±3 m / ±20° for it was most of Freiburg 79's run time.
    """
    from robotd.mapping import loop_closure

    truth, est, odom, slam = _run_loop(SlamConfig(scans_per_submap=30, max_range=3.5, revisit=False))
    node = len(slam.node_local) - 1
    seen: list[tuple[float, float]] = []
    probed: list[float] = []
    search, has_twin = loop_closure.correlative_search, loop_closure.has_twin

    def recording_search(mg, pts, center, lin_window, ang_window, **kw):
        seen.append((lin_window, ang_window))
        return search(mg, pts, center, lin_window, ang_window, **kw)

    def recording_probe(mg, pts, pose, best, radius, *args):
        probed.append(radius)
        return has_twin(mg, pts, pose, best, radius, *args)

    monkeypatch.setattr(loop_closure, "correlative_search", recording_search)
    monkeypatch.setattr(loop_closure, "has_twin", recording_probe)
    c = slam.cfg
    slam._anchored_travel = slam.node_travel[node] - 1.0  # corrected 1 m ago
    assert slam._search_loops(node) > 0  # the true place is inside the narrow window
    assert seen and probed
    assert max(lin for lin, _ in seen) <= c.loop_max_shift + c.loop_shift_per_m * 1.0 + 1e-9
    assert max(ang for _, ang in seen) <= c.loop_max_turn + c.loop_turn_per_m * 1.0 + 1e-9
    # but look-alikes are still probed for as far as before (a repeating place makes a poor edge)
    assert min(probed) == c.loop.ambiguity_radius
    # with no correction since the submaps were built, the drift allowed, and so the window, is wider
    seen.clear()
    slam._anchored_travel = None
    slam._search_loops(node)
    assert min(lin for lin, _ in seen) > c.loop_max_shift + c.loop_shift_per_m * 1.0


def test_sequential_edges_can_be_as_stiff_as_their_step_is_short():
    """With ``seq_sigma_per_m`` a short step's edge is firmer than a long one's (Freiburg 79: 0.1 m steps)."""
    world = syn.loop_world()
    truth = syn.drive_loop(laps=0.1, step=0.1)
    cfg = SlamConfig(max_range=3.5, seq_sigma=(0.002, 0.0003), seq_sigma_per_m=(0.03, 0.01), seq_sigma_per_rad=0.01)
    slam = Slam(cfg)
    odom = [truth[0], compose(truth[0], [0.1, 0.0, 0.0]), compose(truth[0], [0.6, 0.0, 0.0])]
    for k, o in enumerate(odom):
        slam.add_scan(0.2 * k, scan_at(world, o), o)
    short, long = (e.sigma for e in slam.graph.edges if not e.robust)
    assert short[0] == pytest.approx(0.002 + 0.03 * 0.1, abs=5e-4)
    assert long[0] == pytest.approx(0.002 + 0.03 * 0.5, abs=5e-4)
    assert short[1] < long[1]
    # off by default: every sequential edge has the constant seq_sigma
    plain = Slam(SlamConfig(max_range=3.5))
    for k, o in enumerate(odom):
        plain.add_scan(0.2 * k, scan_at(world, o), o)
    assert all(e.sigma == plain.cfg.seq_sigma for e in plain.graph.edges)
