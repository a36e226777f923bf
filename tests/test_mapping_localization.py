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


def _two_rooms(divider: bool) -> np.ndarray:
    """Two identical 4 m × 3 m rooms 10 m apart, with a cupboard at the same spot in each.

    ``divider``: room A alone also has a wall jutting in from the far side, which the scan sees.
    """
    segs = []
    for x0 in (0.0, 10.0):
        segs += syn.box(x0, 0.0, x0 + 4.0, 3.0) + syn.box(x0 + 0.6, 0.3, x0 + 1.2, 0.8)
    if divider:
        segs += [(2.8, 3.0, 2.8, 1.6)]
    return np.array(segs, float)


def _map_of(world, rng):
    mapped = np.array([[x0 + x, y, th] for x0 in (0.0, 10.0) for x in (1.0, 2.0, 3.0) for y in (1.2, 2.2)
                       for th in (0.0, 2.0)])
    return Localizer.from_scans(mapped, [scan_at(world, p, rng, 0.005) for p in mapped], np.zeros((len(mapped), 2)), 0.05).grid


def test_a_lost_robot_in_one_of_two_identical_rooms_stays_lost_rather_than_guess():
    """A global search picks the best pose in the whole map; when another room explains the scan
    as well, that pose is a coin toss and a robot that drives on it is metres off (Intel's log:
    21 m). It must stay lost — and relocalise at once where the rooms differ."""
    rng = np.random.default_rng(3)
    truth = np.array([2.1, 1.7, 0.4])
    twins = _two_rooms(divider=False)
    loc = Localizer(_map_of(twins, rng))
    assert loc.relocalise(scan_at(twins, truth, rng, 0.005)) is None
    assert loc.ambiguous == 1 and loc.relocalisations == 0
    assert loc.twins is not None
    assert sorted(round(p[0] - truth[0]) for p in loc.twins) in ([-10, 0], [0, 10])  # this room and the other

    different = _two_rooms(divider=True)
    loc = Localizer(_map_of(different, rng))
    pose = loc.relocalise(scan_at(different, truth, rng, 0.005))
    assert pose is not None and loc.ambiguous == 0
    assert math.hypot(pose[0] - truth[0], pose[1] - truth[1]) < 0.05
