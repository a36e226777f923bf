"""The reference-free consistency score: it must tell a well-closed trajectory from a badly closed one."""

from __future__ import annotations

import numpy as np

from robotd.mapping.evaluation import consistency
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
