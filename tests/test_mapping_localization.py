"""Localisation on a saved map (robotd.mapping.localization), on synthetic scans with exact truth."""

from __future__ import annotations

import math

import numpy as np

from robotd.mapping import synthetic as syn
from robotd.mapping.localization import Localizer, LocalizerConfig
from robotd.mapping.se2 import between, compose
from test_mapping_core import scan_at


def test_on_a_saved_map_of_a_bare_corridor_the_robot_keeps_its_place_along_it():
    """Along a bare corridor the scan cannot place itself: only odometry says how far the robot went.

    With the tracker's constant weak odometry prior and no cost for straying from the
    prediction, every scan slid back towards where the map's scans were taken: 3.3-3.5 m lost
    over 6 m (odometry alone: under 1 cm). With the mapper front end's remedies (a firm prior
    for short steps, the search's cost) it stays within a few cm.
    """
    world = np.array([(-1.0, 0.0, 30.0, 0.0), (-1.0, 1.0, 30.0, 1.0), (-1.0, 0.0, -1.0, 1.0)])
    rng = np.random.default_rng(1)
    mapped = np.array([[0.5 + 0.2 * k, 0.5, 0.0] for k in range(140)])  # the saved map: a scan every 0.2 m
    grid = Localizer.from_scans(mapped, [scan_at(world, p, rng, 0.005) for p in mapped], np.zeros((len(mapped), 2)), 0.05).grid
    truth = np.array([[0.5 + 0.04 * k, 0.5 + 0.1 * math.sin(0.05 * k), 0.0] for k in range(150)])  # 0.2 m/s at 5 Hz
    odom = syn.drifting_odometry(truth, rng, scale_bias=0.0, heading_bias=0.0, trans_noise=0.02, rot_noise=0.0005)
    scans = [scan_at(world, t, rng, 0.005) for t in truth]
    worst = {}
    for name, cfg in (("before", LocalizerConfig(prior_sigma0=0.0, search_cost_trans=0.0)), ("default", LocalizerConfig())):
        loc = Localizer(grid, cfg)
        pose = truth[0].copy()
        loc.pose = pose
        errs = []
        for k in range(1, len(truth)):
            pose, _ = loc.track(scans[k], compose(pose, between(odom[k - 1], odom[k])))
            errs.append(math.hypot(pose[0] - truth[k, 0], pose[1] - truth[k, 1]))
        worst[name] = max(errs)
        assert loc.state == "localising"  # (it never knew it was wrong)
    assert worst["before"] > 1.0  # the premise: metres behind
    assert worst["default"] < 0.05
