"""Navigation benchmark in the simulator: goto-by-name episodes, faster than real time.

    .venv/bin/python -P bench/nav.py --episodes 10 --seed 1 [--world testbed|house|all] [--speed 2]
        [--detector truth|model] [--set SECTION.KEY=VALUE] [--explore-first] [--json OUT]

One daemon per world runs in-process (as tests/conftest.py does), with walking
people in the house (attentive by default: they stop short of the robot as
pedestrians do; ``--blind-people`` walks them through it, the worst case). Each episode: maybe move an object (every third episode),
drive to a random free start, then ``POST /goto?object=<class or instance>``
and wait for the end. Detections come from the simulator's truth by default
(``--detector truth``: ``drivers.sim.oracle``, field of view, range, occlusion,
noise) because this measures navigation and the object map, not the
recogniser; ``--detector model`` runs the real perception service instead (the
recogniser + localiser + lidar ranging in ``perception.model``, by default
models/default) on the simulated camera, end to end.
The mapper runs (``--no-mapper``: map == odometry, which drifts). ``--explore-first``
sends ``POST /api/explore`` before the first episode, as a user would a fresh
robot (not scored: its time, distance, objects found and collisions are printed
and kept under ``exploration``); the episodes then start from a mapped house
whose objects have been seen, instead of discovering them on the way.

Scored against the simulator's truth:
- success: ``succeeded`` with the robot ≤ 0.6 m (+5 cm) from a true object of the
  goal class, facing it to ±15°; a ``failed`` that reports a moved object
  missing counts as a correct outcome but not a success; ``within_0.6m``: the
  share of successes that stopped inside 0.6 m itself;
- attainable: every goal but an instance asked for by name (``trash#1``) whose
  remembered place has no true object of its class within 1 m (the simulator
  carried it away, or it was a false sighting) — for those the specified outcome
  is "not found at its last known place", so ``success_attainable`` and
  ``spl_attainable`` are over the others (``success_rate`` and ``spl`` over all
  episodes, as before);
- false success: ``succeeded`` with no object of the class within 1 m (the empty-spot case);
  ``off_target``: ``succeeded`` next to it but outside 0.65 m or ±15° (imprecise, not empty);
- collisions (sim truth; a person walking into a standing robot counts too), split by
  who made the contact (``collision_kinds``: ``robot`` drove into something; a person
  walked into it while it was ``struck_while_moving`` or ``struck_while_stopped``), and
  those while driving to the unscored random start (``transit_collisions``, the
  simulator's description of the last in ``transit_last_collision``),
- ``pose_drift_m`` / ``heading_drift_deg`` per episode (``pose_drift_max_m`` per run):
  the daemon's pose at the episode's end, taken back to the world with the run's
  first world → map transform, against the truth — how far the map has drifted or
  warped (every remembered object and frontier moves with it),
  SPL (shortest collision-free path to the goal's stand-off ring on the true
  geometry — the nearest object of the class for a class word, that instance for a
  name —, on the world as it is after that episode's object move, over the path
  driven; an episode with no such path on the true geometry is left out of SPL
  and counted in ``spl_unscored``), also split into episodes whose goal was
  already in the object map (``spl_known``) and those that had to search
  (``spl_search``: exploration is not on the shortest path by nature), time to goal,
  re-plans, recoveries, controller loop rate and latency;
- ``aside_m``: metres driven while stepping aside for people, and ``spl_no_asides``:
  the attainable episodes' SPL had they not driven them (what making way costs);
  ``--summarise RUN.json…`` prints saved runs' summaries again, with today's fields, and for
  several runs each number's mean, standard deviation and the standard error of the mean;
- ``falsely_missing``: objects the map held as missing while a true object of their
  class stood within 0.6 m of where they were remembered (per episode, when its goal
  was sent; after the exploration; ``falsely_missing_episodes`` per run).
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Any
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))
from conftest import RunningDaemon, sim_overrides  # noqa: E402

from robotd.navigation.costmap import GridGeometry, build_snapshot, Costmap  # noqa: E402
from robotd.navigation.planner import GlobalPlanner  # noqa: E402
from robotd.logs import setup_logging  # noqa: E402
from drivers.sim.oracle import TruthDetector  # noqa: E402

GOAL_RADIUS = 0.6
FACING = math.radians(15)


def truth_snapshot(world, res: float = 0.05, radius: float = 0.105):
    """Ground-truth costmap of the static world (people excluded): where the robot's centre may be."""
    g = world.geometry
    pts = np.concatenate([g.p0, g.p0 + g.e]) if len(g.p0) else np.zeros((0, 2))
    xmin, ymin = pts.min(0) - 0.5
    xmax, ymax = pts.max(0) + 0.5
    w, h = int((xmax - xmin) / res) + 1, int((ymax - ymin) / res) + 1
    geo = GridGeometry(res, float(xmin), float(ymin), w, h)
    occ = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            x, y = geo.cell_to_world(r, c)
            # not ``collides``: that counts the people where they stand now, and a person in the corridor
            # when this was built made every reference path of the episodes after it go round through rooms
            # (a reference 7.38 m where the robot drove 6.17 m; SPL capped at 1.0)
            occ[r, c] = world.touches_fixed(x, y, res * 0.75) is not None
    params = Costmap(radius, inflation_radius=0.2, cost_scaling=1.0, safety_margin=0.0)
    return build_snapshot(geo, occ, np.ones_like(occ), params)


def _pulled_length(snap, cells: list[tuple[int, int]]) -> float:
    """Length of a grid path string-pulled on ``snap``'s free cells: the 8-connected grid's own length
    overstates the geodesic by up to 8 % (a 22.5° line is a staircase), which would flatter SPL."""
    geo = snap.geometry
    pts = np.array([geo.cell_to_world(r, c) for r, c in cells], np.float64)

    def clear(p: np.ndarray, q: np.ndarray) -> bool:
        n = max(2, int(math.ceil(np.hypot(*(q - p)) / (0.25 * geo.resolution))) + 1)
        rc = geo.cells(p + np.linspace(0.0, 1.0, n)[:, None] * (q - p))
        return bool(np.isfinite(snap.cost[rc[:, 0], rc[:, 1]]).all())

    total, i = 0.0, 0
    while i < len(pts) - 1:
        j = i + 1
        while j + 1 < len(pts) and clear(pts[i], pts[j + 1]):
            j += 1
        total += float(np.hypot(*(pts[j] - pts[i])))
        i = j
    return total


def shortest_to_ring(snap, planner: GlobalPlanner, start: tuple[float, float], objs: list[dict], candidates: int = 8) -> float:
    """Shortest collision-free path length from start to 0.4–0.6 m of any of ``objs``: the grid
    distances pick the ``candidates`` nearest ring cells, whose paths are then string-pulled."""
    reach = planner.reach(snap, start)
    geo = snap.geometry
    h, w = reach.dist.shape
    rr, cc = np.mgrid[0:h, 0:w]
    xs = geo.origin_x + (cc + reach.c0 + 0.5) * geo.resolution
    ys = geo.origin_y + (rr + reach.r0 + 0.5) * geo.resolution
    ring = np.zeros((h, w), bool)
    for o in objs:
        d = np.hypot(xs - o["x"], ys - o["y"])
        ring |= (d >= 0.4) & (d <= 0.6)
    ring &= np.isfinite(reach.dist)
    if not ring.any():
        return math.inf
    idx = np.flatnonzero(ring)
    idx = idx[np.argsort(reach.dist.ravel()[idx])[:candidates]]
    return min(_pulled_length(snap, reach.cells_to(int(i) // w + reach.r0, int(i) % w + reach.c0)) for i in idx)


def free_spot(world, rng, radius: float = 0.3) -> tuple[float, float]:
    """A spot clear of everything in ``world`` (``draw_episodes`` passes it a copy without the people)."""
    g = world.geometry
    pts = np.concatenate([g.p0, g.p0 + g.e])
    lo, hi = pts.min(0) + 0.3, pts.max(0) - 0.3
    for _ in range(1000):
        x, y = rng.uniform(lo, hi)
        if world.collides(float(x), float(y), radius) is None:
            return float(x), float(y)
    raise RuntimeError("no free spot found")


@dataclass(frozen=True)
class Episode:
    """What one episode asks, drawn before the run."""

    moved: str | None  # the object carried away before it (every third episode), and where to
    moved_to: tuple[float, float] | None
    start: tuple[float, float]  # the random start the robot drives to first (not scored)
    cls: str  # the goal's class
    instance: bool  # ask for a remembered instance by name rather than the class word (when one is remembered)
    pick: float  # which remembered instance: [0, 1) over the list /api/objects returns


def draw_episodes(world, seed: int, n: int) -> list[Episode]:
    """Every episode of a run, drawn from ``seed`` and the world's walls and objects alone.

    Not from where its people happen to be (a spot a person stood on was redrawn) nor from what the
    robot remembers (how many instances of a class): both differ from run to run, and each draw that
    depended on them shifted every later one — two runs of one seed asked different goals from different
    starts from the first episode on, and comparing code on them meant comparing different episodes.
    Now a seed's runs share their episodes, whatever the code does; ``world`` is left as it is."""
    w = copy.deepcopy(world)
    w.people = []  # (where they stand now is no reason to draw another start)
    rng = np.random.default_rng(seed)
    classes = sorted({o.cls for o in w.objects if o.cls})
    out = []
    for ep in range(n):
        moved = moved_to = None
        if ep % 3 == 2:
            movable = [o for o in w.objects if o.cls and o.shape != "plate"]
            moved = movable[int(rng.integers(len(movable)))].name
            moved_to = free_spot(w, rng, 0.35)
            w.move_object(moved, *moved_to)  # (the later starts keep clear of it where it now stands)
        start = free_spot(w, rng, 0.3)
        cls = classes[int(rng.integers(len(classes)))]
        instance, pick = bool(rng.random() < 0.4), float(rng.random())
        out.append(Episode(moved, moved_to, start, cls, instance, pick))
    return out


def world_to_map(truth: dict, est_pose) -> tuple[float, float, float, float]:
    """(tx, ty, c, s) such that map = R·world + t, from the current truth and the daemon's estimate."""
    rb = truth["robot"]
    dth = est_pose.theta - rb["theta"]
    c, s = math.cos(dth), math.sin(dth)
    tx = est_pose.x - (c * rb["x"] - s * rb["y"])
    ty = est_pose.y - (s * rb["x"] + c * rb["y"])
    return tx, ty, c, s


def world_to_map_xy(frame: tuple[float, float, float, float], xy) -> tuple[float, float]:
    """A world point in the map frame, by the world → map transform ``frame`` (map = R·world + t)."""
    tx, ty, c, s = frame
    return c * xy[0] - s * xy[1] + tx, s * xy[0] + c * xy[1] + ty


def map_to_world(frame: tuple[float, float, float, float], map_xy) -> tuple[float, float]:
    """A map-frame point in the world, by the inverse of the world → map transform ``frame``."""
    tx, ty, c, s = frame
    mx, my = float(map_xy[0]) - tx, float(map_xy[1]) - ty
    return c * mx + s * my, -s * mx + c * my


def falsely_missing(objs: list[dict], world, frame0: tuple[float, float, float, float], gate: float = 0.6) -> list[str]:
    """The objects (``/api/objects``) the map holds as missing while a true object of their class stands
    within ``gate`` of where they are remembered: looks that "did not see" what was there."""
    out = []
    for o in objs:
        if o["state"] != "missing":
            continue
        wx, wy = map_to_world(frame0, (o["position"]["x"], o["position"]["y"]))
        if any(t.cls == o["class"] and math.hypot(t.x - wx, t.y - wy) <= gate for t in world.objects):
            out.append(o["name"])
    return sorted(out)


def pose_drift(frame0: tuple[float, float, float, float], truth: dict, est_pose) -> tuple[float, float]:
    """(m, deg): how far the estimated pose, taken back to the world with the run's first world → map
    transform ``frame0``, is from the true pose. Zero for a map that neither drifted nor warped."""
    wx, wy = map_to_world(frame0, (est_pose.x, est_pose.y))
    rb = truth["robot"]
    dth = (est_pose.theta - math.atan2(frame0[3], frame0[2])) - rb["theta"]
    return math.hypot(wx - rb["x"], wy - rb["y"]), abs(math.degrees((dth + math.pi) % (2 * math.pi) - math.pi))


def world_xy(map_xy, truth: dict, est_pose) -> tuple[float, float]:
    """A map-frame point in the simulator's world frame (the inverse of world_to_map)."""
    return map_to_world(world_to_map(truth, est_pose), map_xy)


def save_map_overlay(c, world, frame0: tuple[float, float, float, float], path: Path) -> None:
    """The daemon's map (GET /api/map) as a PNG with the simulator's true walls and boxes drawn over it in
    blue, placed by the run's first world → map transform: a wall the mapper drew twice, turned or
    shifted shows beside its blue line (a warped map moves every frontier and remembered object)."""
    import cv2

    r = c.get("/api/map")
    if r.status_code != 200:
        return
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_GRAYSCALE)
    res = float(r.headers["X-Map-Resolution"])
    ox, oy, _ = (float(v) for v in r.headers["X-Map-Origin"].split(","))
    scale = 4
    out = cv2.resize(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    h = img.shape[0]

    def px(p) -> tuple[int, int]:  # world → map → pixel (row 0 is the map's highest y)
        mx, my = world_to_map_xy(frame0, p)
        return int(round((mx - ox) / res * scale)), int(round((h - (my - oy) / res) * scale))

    g = world.geometry
    for p0, e in zip(g.p0, g.e):
        cv2.line(out, px(p0), px(p0 + e), (255, 0, 0), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), out)


def save_costmap(nav, path: Path, scale: int = 4) -> None:
    """The navigator's costmap as it is now, as a PNG (map frame, row 0 the highest y): the static map's
    obstacles black, live-layer obstacles the static map does not have red, where the robot's centre may
    not go (inflated) dark grey, unknown light grey, the traffic layer (where things were seen moving, which
    stand-offs keep away from) orange, the robot blue — what closes a door at plan time."""
    import cv2

    cm = nav.costmap
    snap = cm.snapshot()
    if snap is None:
        return
    with cm._lock:  # (a bench's look inside: which layer an obstacle came from, and since when)
        static = None if cm._static_occ is None else cm._static_occ.copy()
        came, live, stamp = cm._came_stamp.copy(), cm._live.copy(), cm._scan_stamp
        person = cm._on_person.copy()
    img = np.full(snap.cost.shape + (3,), 255, np.uint8)
    img[~snap.known] = (205, 205, 205)
    img[~np.isfinite(snap.cost)] = (110, 110, 110)
    live_only = snap.obstacle & ~static if static is not None else snap.obstacle
    if snap.traffic is not None:
        img[snap.traffic & ~snap.obstacle] = (0, 140, 255)
    img[snap.obstacle] = (0, 0, 0)
    img[live_only] = (0, 0, 230)
    est = nav.bus.pose.latest
    if est is not None:
        r, c_ = snap.geometry.world_to_cell(est.pose.x, est.pose.y)
        if snap.geometry.inside(r, c_):
            cv2.circle(img, (c_, r), 2, (230, 0, 0), -1)
    out = cv2.resize(img[::-1], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), out)
    # beside it, the red cells (map frame): how sure the live layer is of each and how long since a scan
    # hit it if it is a mark that came (null: one in floor never seen free — kept for good), and whether
    # that hit was on a tracked person
    rr, cc = np.nonzero(live_only)
    geo = snap.geometry
    cells = [[*(round(v, 3) for v in geo.cell_to_world(r, c)),
              round(float(live[r, c]), 2), None if np.isnan(came[r, c]) else round(float(stamp - came[r, c]), 1),
              bool(person[r, c])]
             for r, c in zip(rr, cc)]
    path.with_suffix(".json").write_text(json.dumps({"stamp": stamp if math.isfinite(stamp) else None, "live_only": cells}))


def wait_final(c, d, timeout_wall: float, track: list | None = None, plans: list | None = None,
               verbose: bool = False, by_state: dict | None = None, trace: Any = None, movers: dict | None = None,
               frame0: tuple[float, float, float, float] | None = None) -> dict:
    """Poll /api/nav until the goal ends. With ``track``: record the true path, and print a line
    per new contact (who, where, what the navigator was doing) and, ``verbose``, per navigation
    state/reason change; with ``plans``: the first plan's length; with ``by_state``: metres driven
    in each navigation state (where the path beyond the shortest goes); with ``trace`` (an open text
    file): a JSON line per poll (clock time, true pose, state, reason, people, and each new plan as
    ``path`` in the world frame, and with ``frame0`` the pose's ``drift``, m and deg, as ``pose_drift``
    measures it: where the map's pose goes wrong, scan by scan); with ``movers``: how
    many of the people tracker's movers had a true person within 0.6 m (``real``) or not (``phantom``:
    clutter or scenery taken for someone walking, which the robot then makes way for)."""
    t0 = time.monotonic()
    n: dict = {}
    contacts = d.ctx.sim.collisions
    last_key = None
    last_path = None
    while time.monotonic() - t0 < timeout_wall:
        n = c.get("/api/nav").json()
        if track is not None:
            t = d.ctx.sim.truth()
            rb = t["robot"]
            if by_state is not None and track:
                step = math.hypot(rb["x"] - track[-1][0], rb["y"] - track[-1][1])
                key = n.get("state") or "?"
                if n.get("reason"):  # "stepping aside: …" → "driving (stepping aside)"
                    key += f" ({str(n['reason']).split(':')[0][:40]})"
                by_state[key] = by_state.get(key, 0.0) + step
            track.append((rb["x"], rb["y"]))
            if movers is not None or trace is not None:
                # the people tracker's movers (their positions now) and the true people, both in the map frame
                est = d.ctx.bus.pose.latest
                now = d.ctx.clock.now()
                ms = d.ctx.navigation.tracker.movers(now)
                at_now = [m.at(max(0.0, now - m.stamp)) for m in ms]
                ppl = ([world_to_map_xy(world_to_map(t, est.pose), (q["x"], q["y"])) for q in t.get("people", [])]
                       if est is not None else [])
            if movers is not None:  # the movers against the true people
                if est is not None and ms:
                    any_real = False
                    for mx, my in at_now:
                        real = any(math.hypot(mx - px, my - py) <= 0.6 for px, py in ppl)
                        any_real |= real
                        movers["real" if real else "phantom"] = movers.get("real" if real else "phantom", 0) + 1
                    if str(n.get("reason") or "").startswith(("stepping aside", "giving way")):
                        # making way while every mover in sight is a phantom: time lost to clutter, not people
                        movers["giving_way"] = movers.get("giving_way", 0) + 1
                        movers["giving_way_phantom"] = movers.get("giving_way_phantom", 0) + (not any_real)
                movers["polls"] = movers.get("polls", 0) + 1
            if trace is not None:
                line = {"t": round(d.ctx.clock.now(), 2), "x": round(rb["x"], 3), "y": round(rb["y"], 3),
                        "theta": round(rb["theta"], 3), "state": n.get("state"), "reason": n.get("reason"),
                        "people": [[round(q["x"], 2), round(q["y"], 2)] for q in t.get("people", [])]}
                if est is not None and frame0 is not None:
                    line["drift"] = [round(v, 3) for v in pose_drift(frame0, t, est.pose)]
                if est is not None:
                    # the movers (id, x, y, vx, vy) beside the true people: which track a step aside was for,
                    # and how far its velocity was off
                    line["movers"] = [[m.id, *(round(v, 3) for v in (*xy, m.vx, m.vy))] for m, xy in zip(ms, at_now)]
                    line["people_map"] = [[round(v, 3) for v in xy] for xy in ppl]
                new = n.get("path") or None
                # each new plan once, every 4th point, in the world frame: a detour shows where it went.
                # (/api/nav sends the rest of the path as the robot goes: the same end, starting on the old one)
                same = (last_path is not None and new is not None and math.dist(new[-1], last_path[-1]) < 0.01
                        and min(math.dist(new[0], q) for q in last_path) < 0.08)
                if new and est is not None and not same:
                    line["path"] = [[round(v, 2) for v in world_xy(q, t, est.pose)] for q in new[::4] + new[-1:]]
                last_path = new or last_path
                trace.write(json.dumps(line) + "\n")
            if t["collisions"] != contacts:
                contacts = t["collisions"]
                who = t["last_collision"]
                ppl = {q["name"]: (round(q["x"], 2), round(q["y"], 2)) for q in t.get("people", [])}
                print(f"contact #{contacts}: {who} {t['collision_kinds']} robot ({rb['x']:.2f}, {rb['y']:.2f}, "
                      f"{rb['theta']:.2f}) v={rb['linear']:.2f} w={rb['angular']:.2f} "
                      f"person {ppl.get(who)} nav {n.get('state')}: {n.get('reason')}", flush=True)
            if verbose and (key := (n.get("state"), n.get("reason"))) != last_key:
                last_key = key
                print(f"  t={d.ctx.clock.now():7.1f} robot ({rb['x']:.2f}, {rb['y']:.2f}) {key[0]}: {key[1]}", flush=True)
        if plans is not None and n.get("path") and not plans:
            plans.append(float(np.hypot(*np.diff(np.array(n["path"], float), axis=0).T).sum()))  # the first plan's length
        if n.get("final"):
            return n
        time.sleep(0.1)
    c.post("/api/stop")
    return {**n, "state": "timeout"}


def kinds_delta(after: dict, before: dict) -> dict:
    a, b = after.get("collision_kinds") or {}, before.get("collision_kinds") or {}
    return {k: a.get(k, 0) - b.get(k, 0) for k in a}


def run_world(world: str, episodes: int, seed: int, speed: float, people: bool, perfect_odometry: bool = False,
              mapper: bool = True, detector: str = "truth", blind_people: bool = False, verbose: bool = False,
              settings: dict | None = None, trace: Path | None = None, log_level: str = "warning",
              explore_first: bool = False, map_out: str | None = None,
              costmap_out: str | None = None) -> tuple[list[dict], dict | None]:
    tmp = Path(tempfile.mkdtemp(prefix="bench-nav-"))
    extra = {"wheel_noise": 0.0, "slip": 0.0} if perfect_odometry else {}
    ov = sim_overrides(tmp, speed=speed, world=world, people=people, people_yield=not blind_people, seed=seed, **extra)
    ov["perception"] = {"enabled": detector == "model"}
    ov["mapping"] = {"enabled": mapper}
    ov["log_level"] = log_level
    if log_level != "warning":  # (the in-process daemon leaves logging as it finds it)
        setup_logging(log_level)
    for key, value in (settings or {}).items():  # --set section.key=value
        section, name = key.split(".", 1)
        ov.setdefault(section, {})[name] = value
    d = RunningDaemon(ov).start()
    fut = None
    tf = open(trace, "a") if trace is not None else None  # (appended to: one file for all worlds of a run)
    if detector == "truth":
        det = TruthDetector(d.ctx, seed=seed)
        fut = asyncio.run_coroutine_threadsafe(det.run(), d.loop)
    sim = d.ctx.sim
    snap = truth_snapshot(sim.world)
    planner = GlobalPlanner(cost_weight=0.0)
    draws = draw_episodes(sim.world, seed, episodes)
    out = []
    exploration = None
    try:
        c = d.client()
        # world → map at the run's start: where the map put the world before anything drifted
        frame0 = world_to_map(sim.truth(), d.ctx.bus.pose.latest.pose)
        if explore_first:
            # what a user does with a fresh robot: POST /api/explore, then send goals. Not scored; the
            # goals after it then measure driving to what the robot has seen, not discovering it
            before, t0 = sim.truth(), d.ctx.clock.now()
            track = [(before["robot"]["x"], before["robot"]["y"])]
            r = c.post("/api/explore")
            if tf is not None:
                tf.write(json.dumps({"world": world, "episode": "explore",
                                     "start": [round(before["robot"]["x"], 3), round(before["robot"]["y"], 3)]}) + "\n")
            n = wait_final(c, d, 1200.0 / speed, track, trace=tf, frame0=frame0) if r.status_code == 202 else {"state": f"http {r.status_code}", "reason": r.text}
            objs = c.get("/api/objects").json()["objects"]
            exploration = {"state": n.get("state"), "reason": n.get("reason"), "time_s": round(d.ctx.clock.now() - t0, 1),
                           "driven_m": round(float(np.hypot(*np.diff(np.array(track), axis=0).T).sum()), 2) if len(track) > 1 else 0.0,
                           "objects_found": sorted(o["name"] for o in objs),
                           "objects_true": sum(1 for o in sim.world.objects if o.cls),
                           "falsely_missing": falsely_missing(objs, sim.world, frame0),
                           "collision_kinds": kinds_delta(sim.truth(), before)}
            print(json.dumps({"world": world, "exploration": exploration}), flush=True)
            if map_out is not None:
                save_map_overlay(c, sim.world, frame0, Path(f"{map_out}-{world}-explored.png"))
        for ep, e in enumerate(draws):
            moved, moved_to = None, None
            if e.moved is not None and e.moved_to is not None:
                d.call(sim.move_object, e.moved, *e.moved_to)
                moved, moved_to = e.moved, [round(e.moved_to[0], 3), round(e.moved_to[1], 3)]
                snap = truth_snapshot(sim.world)  # the shortest paths go round it where it is now, not where it was
            # a random start: drive there (not scored)
            sx, sy = e.start
            before_transit = sim.truth()
            gx, gy = world_to_map_xy(world_to_map(sim.truth(), d.ctx.bus.pose.latest.pose), (sx, sy))
            c.post(f"/api/goto?x={gx:.3f}&y={gy:.3f}")
            wait_final(c, d, 120.0 / speed)
            transit = kinds_delta(sim.truth(), before_transit)
            before_goal_collision = sim.truth()["last_collision"]
            # a random goal: a class word, or (if remembered) an instance
            truth = sim.truth()
            cls = e.cls
            query = cls
            everything = c.get("/api/objects").json()["objects"]
            known = [o for o in everything if o["class"] == cls]
            wrongly_missing = falsely_missing(everything, sim.world, frame0)
            attainable = True
            true_objs = [o for o in truth["objects"] if o["class"] == cls]
            goal_objs = true_objs  # what the shortest path is measured to
            if known and e.instance:
                pick = known[min(int(e.pick * len(known)), len(known) - 1)]
                query = pick["name"]
                # asked for that very instance, and it has been carried away since it was last seen: the
                # specified outcome is "not found at its last known place" (marked missing), never a success
                px, py = world_xy((pick["position"]["x"], pick["position"]["y"]), truth, d.ctx.bus.pose.latest.pose)
                attainable = any(math.hypot(o["x"] - px, o["y"] - py) <= 1.0 for o in true_objs)
                if attainable:  # the shortest path is to that instance, not to the class's nearest one
                    goal_objs = [min(true_objs, key=lambda o: math.hypot(o["x"] - px, o["y"] - py))]
            # was the goal already in the object map (a plain goto), or does the robot have to search?
            searched = not any(o["state"] == "present" for o in known)
            col0 = truth["collisions"]
            truth0, est0 = truth, d.ctx.bus.pose.latest.pose
            start = (truth["robot"]["x"], truth["robot"]["y"])
            shortest = shortest_to_ring(snap, planner, start, goal_objs)
            t0 = d.ctx.clock.now()
            if costmap_out is not None:
                save_costmap(d.ctx.navigation, Path(f"{costmap_out}-{world}-ep{ep}.png"))
            r = c.post("/goto", params={"object": query})
            track = [start]
            plans: list[float] = []
            by_state: dict = {}
            if tf is not None:
                tf.write(json.dumps({"world": world, "episode": ep, "query": query, "start": start}) + "\n")
            movers: dict = {}
            n = wait_final(c, d, 300.0 / speed, track, plans, verbose, by_state, tf, movers, frame0) if r.status_code == 202 else {"state": f"http {r.status_code}", "reason": r.text}
            t1 = d.ctx.clock.now()
            truth = sim.truth()
            rb = truth["robot"]
            drift = pose_drift(frame0, truth, d.ctx.bus.pose.latest.pose)
            true_objs = [o for o in truth["objects"] if o["class"] == cls]
            near = [o for o in true_objs if math.hypot(o["x"] - rb["x"], o["y"] - rb["y"]) <= GOAL_RADIUS + 0.05]
            dist = min((math.hypot(o["x"] - rb["x"], o["y"] - rb["y"]) for o in true_objs), default=math.inf)
            facing = min((abs((math.atan2(o["y"] - rb["y"], o["x"] - rb["x"]) - rb["theta"] + math.pi) % (2 * math.pi) - math.pi)
                          for o in near), default=math.inf)
            ok = n.get("state") == "succeeded" and bool(near) and facing <= FACING
            # an empty spot: nothing of the class within 1 m (a stop 0.66 m from it is imprecise, not empty)
            false_success = n.get("state") == "succeeded" and dist > 1.0
            off_target = n.get("state") == "succeeded" and not ok and not false_success
            reported_missing = n.get("state") == "failed" and "not found at its last known place" in (n.get("reason") or "")
            driven = float(np.hypot(*np.diff(np.array(track), axis=0).T).sum()) if len(track) > 1 else 0.0
            if not math.isfinite(shortest):
                spl = None  # no reference path on the true geometry (the robot got there anyway): not scored, counted
            else:
                spl = spl_of(ok, shortest, driven)
            rec = {
                "world": world, "episode": ep, "query": query, "class": cls, "moved": moved,
                "moved_to": moved_to, "searched": searched, "state": n.get("state"),
                "reason": n.get("reason"), "success": ok, "false_success": false_success, "off_target": off_target,
                "reported_missing": reported_missing, "attainable": attainable,
                "collisions": truth["collisions"] - col0, "collision_kinds": kinds_delta(truth, truth0),
                "transit_collisions": sum(transit.values()), "transit_collision_kinds": transit,
                "last_collision": truth["last_collision"] if truth["collisions"] > col0 else None,
                "transit_last_collision": before_goal_collision if sum(transit.values()) else None,
                "distance_to_object": round(dist, 3),
                # the map against the world at the episode's end, in the run's first frame: a map that has
                # drifted or warped moves every remembered object and frontier with it
                "pose_drift_m": round(drift[0], 3), "heading_drift_deg": round(drift[1], 2),
                "facing_error_deg": round(math.degrees(facing), 1) if math.isfinite(facing) else None,
                "shortest_m": round(shortest, 2), "planned_m": round(plans[0], 2) if plans else None,
                "driven_m": round(driven, 2), "driven_by_state_m": {k: round(v, 2) for k, v in by_state.items()},
                "movers_seen": movers,
                # what the object map held of the class when the goal was sent, in the world frame: a class goal
                # to a far instance while the nearest true one was never seen is a knowledge cost, not a driving one
                "known": [{"name": o["name"], "state": o["state"],
                           "xy": [round(v, 2) for v in world_xy((o["position"]["x"], o["position"]["y"]), truth0, est0)]}
                          for o in known],
                "falsely_missing": wrongly_missing,  # (any class, when the goal was sent)
                "spl": round(spl, 3) if spl is not None else None,
                "time_s": round(t1 - t0, 1), "replans": n.get("replans", 0), "recoveries": n.get("recoveries", 0),
            }
            out.append(rec)
            print(json.dumps(rec), flush=True)
        if map_out is not None:
            save_map_overlay(c, sim.world, frame0, Path(f"{map_out}-{world}-end.png"))
        metrics = d.ctx.navigation.metrics.summary()
        for rec in out:
            rec["controller"] = metrics
    finally:
        if fut is not None:
            fut.cancel()
        if tf is not None:
            tf.close()
        d.stop()
    return out, exploration


def spl_of(ok: bool, shortest: float, driven: float) -> float:
    """One episode's SPL: success × shortest / max(driven, shortest) (a goal already reached: 1)."""
    if not ok:
        return 0.0
    return shortest / max(driven, shortest) if shortest > 0 else 1.0


def aside_m(row: dict) -> float:
    """Metres an episode drove while stepping aside for people (in any state: driving, verifying…)."""
    return sum(v for k, v in (row.get("driven_by_state_m") or {}).items() if "stepping aside" in k)


def spl_without_asides(row: dict) -> float | None:
    """The episode's SPL had it not driven its stepping-aside metres (None: not scored): what making way costs."""
    if row["spl"] is None:
        return None
    return spl_of(row["success"], row.get("shortest_m") or 0.0, (row.get("driven_m") or 0.0) - aside_m(row))


def summarise(rows: list[dict]) -> dict:
    n = len(rows)
    succ = [r for r in rows if r["success"]]
    att = [r for r in rows if r.get("attainable", True)]
    ctrl = rows[-1]["controller"] if rows else {}
    phantom = sum(r.get("movers_seen", {}).get("phantom", 0) for r in rows)
    real = sum(r.get("movers_seen", {}).get("real", 0) for r in rows)
    scored = [r for r in rows if r["spl"] is not None]
    giving = sum(r.get("movers_seen", {}).get("giving_way", 0) for r in rows)
    giving_phantom = sum(r.get("movers_seen", {}).get("giving_way_phantom", 0) for r in rows)
    return {
        "episodes": n,
        "success_rate": round(len(succ) / n, 3) if n else None,
        "correct_rate": round(sum(r["success"] or r["reported_missing"] for r in rows) / n, 3) if n else None,
        # goals that could succeed: all but an instance asked for by name after it was carried away
        "attainable": len(att),
        "success_attainable": round(sum(r["success"] for r in att) / len(att), 3) if att else None,
        "within_0.6m": round(sum(r["distance_to_object"] <= GOAL_RADIUS for r in succ) / len(succ), 3) if succ else None,
        "false_success": sum(r["false_success"] for r in rows),
        "off_target": sum(r.get("off_target", False) for r in rows),
        "collisions": sum(r["collisions"] for r in rows),
        "robot_drove_in": sum(r["collision_kinds"].get("robot", 0) for r in rows),
        "struck_moving": sum(r["collision_kinds"].get("struck_while_moving", 0) for r in rows),
        "struck_stopped": sum(r["collision_kinds"].get("struck_while_stopped", 0) for r in rows),
        "transit_collisions": sum(r["transit_collisions"] for r in rows),
        "pose_drift_max_m": max((r["pose_drift_m"] for r in rows if "pose_drift_m" in r), default=None),
        "spl": round(float(np.mean(k)), 3) if (k := [r["spl"] for r in scored]) else None,
        "spl_attainable": round(float(np.mean(k)), 3) if (k := [r["spl"] for r in scored if r.get("attainable", True)]) else None,
        "spl_known": round(float(np.mean(k)), 3) if (k := [r["spl"] for r in scored if not r["searched"]]) else None,
        "spl_search": round(float(np.mean(k)), 3) if (k := [r["spl"] for r in scored if r["searched"]]) else None,
        "spl_unscored": n - len(scored),  # episodes without a reference path on the true geometry
        # making way for people: the metres driven stepping aside, and the attainable episodes' SPL without them
        "aside_m": round(sum(aside_m(r) for r in rows), 2),
        "spl_no_asides": round(float(np.mean(k)), 3)
        if (k := [spl_without_asides(r) for r in scored if r.get("attainable", True)]) else None,
        "time_to_goal_s_median": round(float(np.median([r["time_s"] for r in succ])), 1) if succ else None,
        "replans": sum(r["replans"] or 0 for r in rows),
        "recoveries": sum(r["recoveries"] or 0 for r in rows),
        "controller_rate_hz": ctrl.get("controller_rate_hz"),
        "controller_period_p99_ms": ctrl.get("controller_period_p99_ms"),
        "controller_latency_p99_ms": ctrl.get("controller_latency_p99_ms"),
        "controller_latency_p50_ms": ctrl.get("controller_latency_p50_ms"),
        "give_way": ctrl.get("give_way"),  # waits and steps aside for people, the whole run
        # of the people tracker's movers during scored goals, the share with no true person near (polls × movers)
        "phantom_movers": round(phantom / (phantom + real), 3) if phantom + real else None,
        # of the polls spent waiting or stepping aside with movers in sight, the share with only phantoms among them
        "giving_way_phantom": round(giving_phantom / giving, 3) if giving else None,
        "falsely_missing_episodes": sum(bool(r.get("falsely_missing")) for r in rows),
        "held_for_people": ctrl.get("held_for_people"),  # motion commands held: a person against the robot
    }


def spread(runs: list[dict]) -> dict[str, dict]:
    """Rows for several runs' summaries: each number's mean over the runs, its standard deviation (runs of
    one code and seed spread by ±0.05–0.07 in SPL: people meet the robot at other moments) and the standard
    error of that mean — what a difference between two codes' means must clear before it says anything."""
    n = len(runs)
    mean, sd, se = {}, {}, {}
    for k in runs[0]:
        v = [r.get(k) for r in runs]
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            m, d = float(np.mean(v)), float(np.std(v, ddof=1))
            mean[k], sd[k], se[k] = round(m, 3), round(d, 3), round(d / math.sqrt(n), 3)
        else:
            mean[k] = sd[k] = se[k] = ""
    return {f"mean of {n}": mean, "sd": sd, "se of mean": se}


def print_table(table: dict[str, dict], first: str) -> None:
    keys = list(next(iter(table.values())))
    width = max(10, *(len(k) + 2 for k in table))
    print("\n" + first.ljust(width) + "".join(k[:14].rjust(16) for k in keys))
    for w, s in table.items():
        print(w.ljust(width) + "".join(str(s[k]).rjust(16) for k in keys))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--world", default="all", help="testbed, house or all")
    ap.add_argument("--speed", type=float, default=2.0, help="sim clock speed (× real time)")
    ap.add_argument("--no-people", action="store_true")
    ap.add_argument("--blind-people", action="store_true",
                    help="people walk their paths through the robot (sim.people_yield off): the worst case")
    ap.add_argument("--no-mapper", action="store_true", help="map == odom (drifts), as before the mapper landed")
    ap.add_argument("--perfect-odometry", action="store_true",
                    help="no wheel noise or slip: a stand-in for a mapper while none is in the build (map == odom drifts)")
    ap.add_argument("--detector", choices=["truth", "model"], default="truth",
                    help="truth: the simulator's oracle detector; model: the real perception service (perception.model)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a daemon setting for the run (value parsed as JSON when it parses), e.g. navigation.give_way_budget_s=15")
    ap.add_argument("--explore-first", action="store_true",
                    help="POST /api/explore before the episodes (not scored; reported as 'exploration'), as a user would a fresh robot")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--summarise", type=Path, nargs="+", metavar="RUN.json",
                    help="run nothing: print the summary of saved runs (their --json files) again, with today's fields")
    ap.add_argument("--map-out", metavar="PREFIX", help="write the daemon's map with the true walls over it in blue "
                    "(PREFIX-WORLD-end.png, and PREFIX-WORLD-explored.png after --explore-first): where it warped")
    ap.add_argument("--costmap-out", metavar="PREFIX", help="write the navigator's costmap as each goal is sent "
                    "(PREFIX-WORLD-epN.png: static obstacles black, live-only red, no-go dark grey, unknown light grey)")
    ap.add_argument("--log-level", choices=["debug", "info", "warning"], default="warning",
                    help="the daemon's log level (info: each recovery, give-way and place stepped aside to)")
    ap.add_argument("--trace", type=Path, help="JSON lines: each episode's start, then a line per poll (true pose, "
                    "navigation state and reason, people) — to see where a path went")
    ap.add_argument("--verbose", action="store_true", help="print each navigation state/reason change (with the true pose)")
    a = ap.parse_args()
    if a.summarise:
        saved = {f.name: summarise(json.loads(f.read_text())["episodes"]) for f in a.summarise}
        if len(saved) > 1:
            saved.update(spread(list(saved.values())))
        print_table(saved, "run")
        return
    settings = {}
    for item in a.set:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            ap.error(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. navigation.give_way_budget_s=15")
        try:
            settings[key] = json.loads(value)
        except json.JSONDecodeError:
            settings[key] = value
    worlds = ["testbed", "house"] if a.world == "all" else [a.world]
    rows, table, explored = [], {}, {}
    for w in worlds:
        r, explored[w] = run_world(w, a.episodes, a.seed, a.speed, people=not a.no_people and w == "house", perfect_odometry=a.perfect_odometry,
                      mapper=not a.no_mapper, detector=a.detector, blind_people=a.blind_people, verbose=a.verbose,
                      settings=settings, trace=a.trace, log_level=a.log_level, explore_first=a.explore_first,
                      map_out=a.map_out, costmap_out=a.costmap_out)
        rows += r
        table[w] = summarise(r)
    table["all"] = summarise(rows)
    print_table(table, "world")
    if a.json:
        a.json.write_text(json.dumps({"summary": table, "episodes": rows, "exploration": explored, "args": vars(a) | {"json": str(a.json), "trace": str(a.trace) if a.trace else None}}, indent=1))


if __name__ == "__main__":
    main()
