"""The people tracker against the simulator's truth: how far off its centres and velocities are.

    .venv/bin/python bench/tracker.py [--world maps/house/world.toml] [--seconds 120] [--json OUT]

A standing lidar (the simulated LDS-01's beams, noise and dropout, people only:
the robot's own motion and localisation are left out) watches the world's
walking people from a few viewpoints; every scan goes through
``navigation.people.MotionTracker`` and each track near a true person is scored:

- centre error split along the beam (``radial``: negative = nearer the lidar than
  the body's centre) and across it;
- velocity error along the person's true heading (speed) and across it
  (``lateral``: what walks a 9 s prediction sideways — at 0.1 m/s, 0.9 m),
  separately while they walk straight (no turn in the last 1.5 s) and after a turn.

The yield decisions predict people straight on for up to 9 s, so the lateral
error is what decides whether someone passing 0.5 m away is predicted to walk
into the robot. No baseline pipeline here: compare runs (``--json``) before and
after a tracker change.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from drivers.sim.lidar import N_BEAMS, RANGE_MAX, RANGE_MIN, SCAN_TIME, raycast  # noqa: E402
from drivers.sim.world import load_world  # noqa: E402
from robotd.navigation.people import MotionTracker  # noqa: E402

# where a robot stands in the house while people pass: the corridor's middle (person#1 walks at and
# away from it), beside the corridor wall (person#1 passes it), the stand-off by the outlet in room B
# (person#2 paces 0.5 m past it) and room B's door (person#2 turns at the end of their lane)
HOUSE_VIEWS = [(3.0, 3.1), (1.5, 2.85), (6.6, 2.9), (7.0, 0.45)]
TURN_RAD = 0.2  # a change of heading over the last 1.5 s above this counts as "after a turn"


def _truth(world, t: float) -> list[tuple[float, float]]:
    world.set_time(t)
    return [(p.x, p.y) for p in world.people]


def score_view(world, sensor: tuple[float, float], seconds: float, noise: float = 0.005, dropout: float = 0.01,
               seed: int = 0, lidar_z: float = 0.2) -> dict:
    """Errors of the tracker's movers seen from ``sensor`` over ``seconds`` of the world's people walking."""
    rng = np.random.default_rng(seed)
    tracker = MotionTracker()
    ang = np.radians(np.arange(N_BEAMS, dtype=np.float64))
    sx, sy = sensor
    centre, straight, turned = [], [], []
    for k in range(int(seconds / SCAN_TIME)):
        t = k * SCAN_TIME
        people = _truth(world, t)
        r = raycast(world, np.full(N_BEAMS, sx), np.full(N_BEAMS, sy), ang, lidar_z, max_range=RANGE_MAX + 1.0)
        r = r + rng.normal(0.0, noise, N_BEAMS)
        ok = np.isfinite(r) & (r >= RANGE_MIN) & (r <= RANGE_MAX) & (rng.random(N_BEAMS) >= dropout)
        pts = np.stack([sx + r[ok] * np.cos(ang[ok]), sy + r[ok] * np.sin(ang[ok])], axis=1)
        tracker.update(pts, r[ok], sensor, t)
        soon, before, before2 = _truth(world, t + 0.01), _truth(world, t - 1.5), _truth(world, t - 1.49)
        world.set_time(t)
        for m in tracker.movers(t):
            for i, (px, py) in enumerate(people):
                d = math.hypot(px - sx, py - sy)
                if math.hypot(m.x - px, m.y - py) > 0.4 or d < 0.35:
                    continue
                ux, uy = (px - sx) / d, (py - sy) / d
                ex, ey = m.x - px, m.y - py
                centre.append((ex * ux + ey * uy, -ex * uy + ey * ux))
                vx, vy = (soon[i][0] - px) / 0.01, (soon[i][1] - py) / 0.01
                sp = math.hypot(vx, vy)
                if sp < 0.1:
                    continue  # standing (an attentive person waiting): no heading to score against
                hx, hy = vx / sp, vy / sp
                err = (m.vx * hx + m.vy * hy - sp, -m.vx * hy + m.vy * hx)
                bx, by = before2[i][0] - before[i][0], before2[i][1] - before[i][1]
                was = math.atan2(by, bx) if math.hypot(bx, by) > 1e-4 else math.nan
                turn = not math.isfinite(was) or abs((math.atan2(vy, vx) - was + math.pi) % (2 * math.pi) - math.pi) > TURN_RAD
                (turned if turn else straight).append(err)
    return {"sensor": list(sensor), "centre": _stats(centre, ("radial", "across")),
            "straight": _stats(straight, ("speed", "lateral")), "after_turn": _stats(turned, ("speed", "lateral"))}


def _stats(rows: list[tuple[float, float]], names: tuple[str, str]) -> dict:
    if not rows:
        return {"n": 0}
    a = np.asarray(rows)
    out: dict = {"n": len(a)}
    for j, name in enumerate(names):
        out[f"{name}_mean"] = round(float(a[:, j].mean()), 3)
        out[f"{name}_sd"] = round(float(a[:, j].std()), 3)
        out[f"{name}_abs_p90"] = round(float(np.percentile(np.abs(a[:, j]), 90)), 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default=str(ROOT / "maps" / "house" / "world.toml"))
    ap.add_argument("--view", type=float, nargs=2, action="append", metavar=("X", "Y"),
                    help="a lidar position in the world (repeatable; default: four places in the house)")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    world = load_world(a.world, people=True)
    if not world.people:
        sys.exit(f"{a.world}: no [[people]] to track")
    views = [tuple(v) for v in a.view] if a.view else HOUSE_VIEWS
    rows = [score_view(world, v, a.seconds, seed=i) for i, v in enumerate(views)]
    cols = ["lidar at", "centre radial m", "across sd m", "straight: speed err m/s", "lateral p90 m/s", "n",
            "after a turn: speed err", "lateral p90", "n"]
    print("  ".join(f"{c:>14}" for c in cols))
    for r in rows:
        c, s, t = r["centre"], r["straight"], r["after_turn"]
        cells = [f"{r['sensor'][0]:.2f}, {r['sensor'][1]:.2f}",
                 f"{c['radial_mean']:+.3f}±{c['radial_sd']:.3f}" if c["n"] else "-", f"{c['across_sd']:.3f}" if c["n"] else "-"]
        for d in (s, t):
            cells += [f"{d['speed_mean']:+.3f}±{d['speed_sd']:.3f}", f"{d['lateral_abs_p90']:.3f}", str(d["n"])] if d["n"] else ["-", "-", "0"]
        print("  ".join(f"{x:>14}" for x in cells))
    if a.json:
        a.json.write_text(json.dumps({"world": a.world, "seconds": a.seconds, "views": rows}, indent=1))


if __name__ == "__main__":
    main()
