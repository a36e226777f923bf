#!/usr/bin/env python3
"""How much longer than the shortest path is the navigator's own plan, before anything moves?

SPL (bench/nav.py) mixes three losses: the plan (the stand-off the navigator picks and the way the
costmap's inflation keeps it off walls), the drive (people, re-plans, recoveries) and searching. This
measures the first alone, deterministically and in a second: random starts and object goals in a
simulator world, each planned on a costmap built from the world's *true* geometry (no people, no
mapping error) with the daemon's navigation settings — ``_choose_standoff`` then ``GlobalPlanner`` —
against the shortest collision-free path to the 0.4–0.6 m ring round the object (as bench/nav.py
scores it). Also the plan's clearance: how close to walls a setting lets the robot drive.

    .venv/bin/python -P bench/plan_length.py [--world house] [--cases 60] [--seed 1] \\
        [--set navigation.cost_weight=1.0 ...] [--json OUT]

Each ``--set`` (repeatable; ``KEY=V1,V2`` gives one row per value) is one row beside the defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))
from nav import free_spot, shortest_to_ring, truth_snapshot  # noqa: E402

from drivers.sim.world import load_world  # noqa: E402
from robotd.bus import Bus  # noqa: E402
from robotd.clock import Clock  # noqa: E402
from robotd.config import load_config  # noqa: E402
from robotd.navigation.costmap import build_snapshot  # noqa: E402
from robotd.navigation.planner import GlobalPlanner  # noqa: E402
from robotd.navigation.service import NavigationService  # noqa: E402


def measure(ref, cases, shortest, settings: dict) -> dict:
    """One row: ``cases`` planned with ``settings`` on ``ref`` (the world's truth_snapshot)."""
    cfg = load_config(env={})
    for key, value in settings.items():
        section, name = key.split(".", 1)
        setattr(getattr(cfg, section), name, value)
    nav = NavigationService(Bus(), cfg, Clock())
    occ = ref.obstacle
    snap = dataclasses.replace(build_snapshot(ref.geometry, occ, np.ones_like(occ), nav.costmap), traffic=np.zeros_like(occ))
    n = cfg.navigation
    ratios, clear, planned, short = [], [], 0.0, 0.0
    for (start, (ox, oy)), best in zip(cases, shortest):
        goal = nav._choose_standoff(snap, start, ox, oy, n.standoff, n.standoff_min, n.standoff_max)
        path = nav.planner.plan(snap, start, (goal.x, goal.y))
        planned += path.length
        short += best
        ratios.append(best / max(path.length, best))
        rc = ref.geometry.cells(path.points[3:-3] if len(path.points) > 8 else path.points)
        clear.append(float(ref.clearance[rc[:, 0], rc[:, 1]].min()))
    return {
        "settings": settings, "cases": len(ratios),
        "plan_over_shortest": round(planned / short, 3),  # total planned / total shortest
        "spl_if_driven_as_planned": round(float(np.mean(ratios)), 3),
        "min_clearance_p10_m": round(float(np.percentile(clear, 10)), 3),
        "min_clearance_median_m": round(float(np.median(clear)), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="house")
    ap.add_argument("--cases", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=V[,V…]",
                    help="a navigation setting to compare with the defaults, e.g. navigation.cost_weight=1,2")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    world = load_world(a.world)
    ref = truth_snapshot(world)
    planner = GlobalPlanner(cost_weight=0.0)
    rng = np.random.default_rng(a.seed)
    objs = [o for o in world.objects if o.cls]
    cases, shortest = [], []
    while len(cases) < a.cases:
        start = free_spot(world, rng, 0.3)
        o = objs[int(rng.integers(len(objs)))]
        best = shortest_to_ring(ref, planner, start, [{"x": o.x, "y": o.y}])
        if math.isfinite(best) and best >= 0.3:  # (a goal already in reach says nothing about planning)
            cases.append((start, (o.x, o.y)))
            shortest.append(best)
    rows = [measure(ref, cases, shortest, {})]
    for item in a.set:
        key, sep, values = item.partition("=")
        if not sep or "." not in key:
            ap.error(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. navigation.cost_weight=1.0")
        for v in values.split(","):
            rows.append(measure(ref, cases, shortest, {key: json.loads(v)}))
    keys = [k for k in rows[0] if k != "settings"]
    print(f"{a.world}: {a.cases} random starts and object goals (seed {a.seed}), planned on the true geometry\n")
    print("settings".ljust(34) + "".join(k.rjust(26) for k in keys))
    for r in rows:
        name = ", ".join(f"{k}={v}" for k, v in r["settings"].items()) or "defaults"
        print(name.ljust(34) + "".join(str(r[k]).rjust(26) for k in keys))
    if a.json:
        a.json.write_text(json.dumps({"world": a.world, "cases": a.cases, "seed": a.seed, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
