"""bench/tracker.py scores the people tracker against the simulator's truth; its numbers must mean what they say."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))


def test_someone_walking_the_corridor_at_a_standing_lidar_is_tracked_with_their_heading_and_speed():
    from drivers.sim.world import load_world
    from tracker import score_view

    world = load_world(ROOT / "maps" / "house" / "world.toml", people=True)
    row = score_view(world, (3.0, 3.1), seconds=40.0)  # person#1 walks the corridor's middle at and away from it
    walk = row["straight"]
    assert walk["n"] > 50  # tracked for most of the time they are in range
    assert walk["lateral_abs_p90"] < 0.05 and abs(walk["speed_mean"]) < 0.1  # heading and speed right
    assert abs(row["centre"]["radial_mean"]) < 0.15  # the body's centre, not the near side the lidar sees (0.2 m)
