"""The reference-free scores: consistency must tell a well-closed trajectory from a badly closed one, and the
direct scan alignment must find the true relative pose and say which of two trajectories is off."""

from __future__ import annotations

import numpy as np

import math

from robotd.mapping.evaluation import align_scans, consistency, direct_check, pairs_by_time
from robotd.mapping.synthetic import drive_loop, loop_world, points_from_ranges, raycast


def _two_laps():
    world = loop_world()
    truth = drive_loop(laps=2.0, step=0.25)
    angles = np.radians(np.arange(-90, 91, 1.0))
    rng = np.random.default_rng(3)
    pts = [points_from_ranges(raycast(world, p, angles, 8.0, rng, noise=0.01), angles) for p in truth]
    stamps = np.arange(len(truth)) * 1.0  # one scan a second: the second lap is > 20 s after the first
    return truth, pts, stamps


def test_scans_at_their_true_poses_agree_to_the_range_noise_and_a_shifted_lap_does_not():
    truth, pts, stamps = _two_laps()
    good = consistency(pts, truth, stamps)
    assert good["n"] > 1000
    assert good["median_m"] < 0.012  # 1 cm range noise
    bad = truth.copy()
    bad[len(bad) // 2:, :2] += (0.04, -0.03)  # the second lap 5 cm off: a loop closed wrongly
    worse = consistency(pts, bad, stamps)
    assert worse["median_m"] > 0.025
    assert worse["p90_m"] > good["p90_m"] + 0.02


def test_scans_close_in_time_are_not_compared():
    truth, pts, stamps = _two_laps()
    # neighbouring scans share their pose errors, so only scans min_dt apart are compared: with
    # no two scans that far apart there is nothing to score
    assert consistency(pts, truth, stamps, min_dt=1e9)["n"] == 0


def test_two_scans_aligned_directly_give_their_true_relative_pose_from_a_guess_well_off():
    truth, pts, _ = _two_laps()
    a, b = 10, 11  # consecutive scans, 0.25 m apart
    true = _between(truth[a], truth[b])
    guess = true + (0.08, -0.06, math.radians(3.0))
    got = align_scans(pts[b], pts[a], guess)
    assert got is not None and got["overlap"] > 0.8 and got["conditioning"] > 0.05
    assert np.hypot(*(got["pose"][:2] - true[:2])) < 0.005
    assert abs(got["pose"][2] - true[2]) < math.radians(0.15)


def test_the_direct_check_says_which_trajectory_has_the_kink():
    truth, pts, stamps = _two_laps()
    kinked = truth.copy()
    # from scan 30 on, the trajectory is turned 2 degrees about scan 30: one bad relative pose, 29 -> 30
    c, s = math.cos(math.radians(2.0)), math.sin(math.radians(2.0))
    d = kinked[30:, :2] - kinked[30, :2]
    kinked[30:, :2] = kinked[30, :2] + d @ np.array([[c, s], [-s, c]])
    kinked[30:, 2] += math.radians(2.0)
    kinked[30:, :2] += (0.05, 0.0)
    i, j = pairs_by_time(stamps, 1.0)
    res = direct_check(pts, {"truth": truth, "kinked": kinked}, i[20:40], j[20:40])
    assert res["checked"] >= 15
    assert res["truth"]["trans_mean_m"] < 0.005 and res["truth"]["rot_mean_deg"] < 0.1
    # the kinked trajectory is off on the one pair across the kink, and only there
    extra = (res["kinked"]["rot_mean_deg"] - res["truth"]["rot_mean_deg"]) * res["checked"]
    assert abs(extra - 2.0) < 0.6  # (the yardstick's own noise on one pair: 0.2 degrees at 1 cm range noise)
    assert res["kinked"]["trans_median_m"] < 0.005


def _between(p, q):
    from robotd.mapping.se2 import between

    return between(np.asarray(p)[None], np.asarray(q)[None])[0]
