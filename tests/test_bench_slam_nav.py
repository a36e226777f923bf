"""bench/slam_nav.py replay: the mapper on recorded daemon inputs, scored against their truth.

The recording here is synthetic (no daemon run): a robot turning on the spot at an exploration's
look-around speed, its odometry at 20 Hz ending 47 ms before each scan's last beam, as the
simulated daemon's mapper had it in a house exploration.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from conftest import load_bench

from robotd.mapping import service
from robotd.mapping import synthetic as syn
from robotd.mapping.slam import SlamConfig


def _spinning_recording(path: Path, seconds: float = 16.0, w: float = 0.8, v: float = 0.05, short: float = 0.047) -> None:
    """A recording in bench/slam_nav.py's format: scans (each beam from the pose at its own time, in
    chunks of 30 beams), the odometry the mapper would have had for each (exact, but only up to
    ``short`` s before the scan's last beam) and the true pose at each scan's stamp."""
    world = syn.loop_world()

    def pose(t: float) -> np.ndarray:  # a slow arc round a point near the room's corner
        th = w * t
        return np.array([1.6 + v / w * math.sin(th), 1.6 - v / w * (math.cos(th) - 1.0), th])

    ang = np.radians(np.arange(360.0))
    dt = 0.2 / 360
    ranges, stamps, ot_all, op_all, n, truth = [], [], [], [], [], []
    for i in range(int(seconds / 0.2)):
        t0 = 0.2 * i
        r = np.zeros(360, np.float32)
        for c in range(12):
            b = slice(30 * c, 30 * c + 30)
            r[b] = syn.raycast(world, pose(t0 + (30 * c + 15) * dt), ang[b], 3.5)
        ot = np.arange(max(0.0, t0 - 0.5), t0 + 0.2, 0.05) + 0.003
        ot = ot[ot <= t0 + 0.2 - short + 1e-9]
        ranges.append(r), stamps.append(t0), truth.append(pose(t0))
        ot_all.append(ot), op_all.append(np.array([pose(t) for t in ot])), n.append(len(ot))
    k = len(stamps)
    np.savez_compressed(path, ranges=np.array(ranges), stamp=np.array(stamps), angle_min=np.zeros(k),
                        angle_increment=np.full(k, math.radians(1.0)), range_min=np.full(k, 0.12),
                        range_max=np.full(k, 3.5), time_increment=np.full(k, dt), scan_time=np.full(k, 0.2),
                        odom_t=np.concatenate(ot_all), odom_p=np.concatenate(op_all), odom_n=np.array(n),
                        lidar_pose=np.zeros(3), truth=np.array(truth), meta=json.dumps({"synthetic": "spinning"}))


def test_replay_scores_a_recording_and_the_odometry_carried_on_beats_it_held(tmp_path):
    rec = tmp_path / "spin.npz"
    _spinning_recording(rec)
    bench = load_bench("slam_nav")
    carried = bench.replay(rec, SlamConfig(), hold=False)
    held = bench.replay(rec, SlamConfig(), hold=True)
    assert service.ODOM_EXTRAPOLATE_S > 0  # the baseline is a parameter of the replay: the service is untouched
    assert carried["scans"] == 80 and abs(carried["odometry_short_of_last_beam_ms"]["median"] - 46.4) < 0.5
    # the last quarter of each scan bent by the held pose shows in the poses the mapper published
    for key in ("online", "final"):
        c, h = carried[key], held[key]
        assert c["ate"]["rmse_m"] < 0.5 * h["ate"]["rmse_m"], (c["ate"], h["ate"])
        assert c["rel_1s"]["rot_mean_deg"] < 0.5 * h["rel_1s"]["rot_mean_deg"]
    assert carried["online"]["ate"]["rmse_m"] < 0.003
    # and the command line writes the same numbers
    out = tmp_path / "r.json"
    assert bench.main(["replay", str(rec), "--json", str(out), "--trajectory", str(tmp_path / "t")]) == 0
    assert json.loads(out.read_text())["online"]["ate"]["rmse_m"] == carried["online"]["ate"]["rmse_m"]
    assert len((tmp_path / "t.final.txt").read_text().splitlines()) == 80


def test_the_map_score_counts_occupied_cells_no_true_wall_explains():
    from robotd.mapping.grid import ProbabilityGrid

    bench = load_bench("slam_nav")
    g = ProbabilityGrid(0.05)
    # scans from (2, 1.5) in the house's room A: the floor seen free, a return on its south wall (y = 0) and one
    # in open floor at (2, 2), where no wall or object is (a person who stood there)
    for _ in range(5):
        g.insert_scan(np.array([2.0, 1.5]), np.array([[2.0, 0.0], [2.0, 2.0]]))
    pose = np.array([[2.0, 1.5, 0.0], [2.5, 1.5, 0.0], [2.5, 2.0, 0.0]])
    mp = bench.map_phantoms(g, pose, pose, "house")
    assert mp["occupied_cells"] == 2 and mp["phantom_cells"] == 1
    assert np.allclose(mp["phantom_xy"][0], (2.025, 2.025), atol=0.01)
    # the same map put 0.3 m off the world (the trajectory says where it lies) finds no wall under either
    shifted = pose.copy()
    shifted[:, 1] -= 0.3
    assert bench.map_phantoms(g, pose, shifted, "house")["phantom_cells"] == 2
    assert bench.recorded_world({"synthetic": "spinning"}) is None
