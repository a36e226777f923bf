"""Where a house run's stepping aside went, by the people's true walks (a ``bench/nav.py --trace`` file).

    .venv/bin/python bench/asides.py TRACE [TRACE…] [--json OUT]

Each step aside (a run of trace polls whose reason starts "stepping aside") is
judged by where the robot stood when it began and what the people really did
over the next ``--horizon`` s (9 s: the yield decisions' horizon for a robot
standing still). For the person whose *straight-on* walk at their true velocity
at that moment comes closest to that spot:

- **needed**: their true walk came within ``--touch`` (0.4 m: touching is
  0.305 m, plus a margin) of the spot — standing there, the robot would have
  been in their way;
- **turned**: walked straight on they would have come that close, but their
  true walk did not — they turned round, or round a corner, first (what
  ``navigation.people.TurnMemory`` is about);
- **not needed**: neither came that close (a prediction off by the tracker's
  velocity error, or a person the robot saw who was never in the way).

The metres driven while stepping aside are summed per class. The robot was
often driving, not standing, when it began, so this is a rough counterfactual —
but it is the same rough one for every run, read from the simulator's truth
alone. Exploration (``--explore-first``) is in the trace too and counted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


def _steps(polls: list[dict]) -> list[tuple[int, int]]:
    """(first, last) poll index of each step aside."""
    out, start = [], None
    for i, r in enumerate(polls):
        aside = (r.get("reason") or "").startswith("stepping aside")
        if aside and start is None:
            start = i
        elif not aside and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(polls) - 1))
    return out


def judge(polls: list[dict], horizon: float = 9.0, touch: float = 0.4) -> list[dict]:
    """One row per step aside: when, where, the metres it drove, the person it was about, and its class."""
    polls = [r for r in polls if "t" in r and r.get("people") is not None]
    if not polls or not any(r["people"] for r in polls):
        return []
    k = max(len(r["people"]) for r in polls)
    polls = [r for r in polls if len(r["people"]) == k]
    t = np.array([r["t"] for r in polls])
    people = np.array([r["people"] for r in polls], dtype=float)  # (n, k, 2)
    rows = []
    for a, b in _steps(polls):
        t0, spot = t[a], np.array([polls[a]["x"], polls[a]["y"]])
        driven = sum(math.dist((polls[j]["x"], polls[j]["y"]), (polls[j + 1]["x"], polls[j + 1]["y"]))
                     for j in range(a, min(b + 1, len(polls) - 1)))
        ahead = (t >= t0) & (t <= t0 + horizon)
        before = np.nonzero((t >= t0 - 0.6) & (t <= t0))[0]  # the true velocities: over the last 0.6 s
        i0, i1 = before[0], before[-1]
        dt = t[i1] - t[i0]
        best = None
        for p in range(k):
            v = (people[i1, p] - people[i0, p]) / dt if dt > 1e-3 else np.zeros(2)
            straight = people[a, p] + v[None, :] * (t[ahead] - t0)[:, None]
            d_straight = float(np.hypot(*(straight - spot).T).min())
            d_true = float(np.hypot(*(people[ahead, p] - spot).T).min())
            if best is None or d_straight < best[1]:
                best = (p, d_straight, d_true)
        p, d_straight, d_true = best  # type: ignore[misc]
        kind = "needed" if d_true < touch else "turned" if d_straight < touch else "not needed"
        rows.append({"t": round(float(t0), 1), "x": round(float(spot[0]), 2), "y": round(float(spot[1]), 2),
                     "driven_m": round(driven, 2), "person": p, "closest_straight_m": round(d_straight, 2),
                     "closest_true_m": round(d_true, 2), "kind": kind})
    return rows


def summary(rows: list[dict]) -> dict:
    out = {"steps": len(rows), "driven_m": round(sum(r["driven_m"] for r in rows), 2)}
    for kind in ("needed", "turned", "not needed"):
        out[f"{kind}_m"] = round(sum(r["driven_m"] for r in rows if r["kind"] == kind), 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("traces", nargs="+", type=Path)
    ap.add_argument("--horizon", type=float, default=9.0, help="s of the people's true walks to look at (default 9)")
    ap.add_argument("--touch", type=float, default=0.4, help="m from the spot that counts as in the way (default 0.4)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    results = {}
    print(f"{'trace':28s} {'steps':>5s} {'aside m':>8s} {'needed':>7s} {'turned':>7s} {'not needed':>10s}")
    for path in a.traces:
        if not path.exists():
            sys.exit(f"{path}: no such trace (bench/nav.py --trace writes one)")
        polls = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        rows = judge(polls, a.horizon, a.touch)
        s = summary(rows)
        results[str(path)] = {"summary": s, "steps": rows}
        print(f"{path.name:28s} {s['steps']:5d} {s['driven_m']:8.2f} {s['needed_m']:7.2f} {s['turned_m']:7.2f} {s['not needed_m']:10.2f}")
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
