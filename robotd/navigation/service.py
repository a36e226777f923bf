"""The navigator: goto an object, a pose, explore; the state machine behind POST /goto.

One goal at a time runs as an asyncio task; a new goal cancels (pre-empts) the
old one, ``cancel()`` stops it. States, published as a dict on ``bus.nav``:

    idle → planning → driving ⇄ recovering → (verifying) → succeeded | failed | cancelled
    searching / exploring: frontier exploration (for a class not seen yet, or POST /api/explore)

Planning and costmap updates run in worker threads; the controller runs on
the loop at ``navigation.controller_hz`` (clock time, so --sim-speed scales it)
and publishes ``VelocityCommand(source="navigation")`` — the motion service
alone drives the wheels and applies the dead-man and lidar-stale checks.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
import uuid
from collections import deque
from collections.abc import Coroutine
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import cv2
from scipy import ndimage
from scipy.spatial import cKDTree

from robotd.bus import Bus
from robotd.clock import Clock, Rate
from robotd.config import Config
from robotd.messages import Pose2D, Twist, VelocityCommand, wrap_angle
from robotd.navigation.blind import BlindZone
from robotd.navigation.controller import ControllerParams, PurePursuit, scan_points_base
from robotd.navigation.costmap import Costmap, CostSnapshot
from robotd.navigation.people import MotionTracker, TrackerParams, YieldParams, pressed_against, refuge, within_walls, yield_decision
from robotd.navigation.planner import GlobalPlanner, Path, PlanningError
from robotd.navigation.words import normalise, to_class, to_instance

log = logging.getLogger("robotd.navigation")

FINAL = ("succeeded", "failed", "cancelled")
# The final alignment leaves the robot where it stopped when the object's centre is within the arrival
# band less this margin, and otherwise creeps to just inside that: the drive stops up to two goal
# tolerances short of the stand-off, and creeping all the way to it added ~7 cm to every goal's path
ALIGN_MARGIN_M = 0.02
CONFIRM_SAMPLES = 3  # detections whose median range the alignment and the arrival check use
GIVE_WAY_S = 20.0  # clock s the robot waits for people to pass before it re-plans anyway
STEP_ASIDE_REASON = "stepping aside: a person is walking towards the robot"
WAIT_REASON = "giving way: a person is about to cross the robot's way"
PERSON_WAIT_REASON = "waiting: a person is standing in the robot's way"
PERSON_AHEAD_DEG = 75.0  # a person within this bearing of the heading, and near, is what blocks the robot
# a frontier or viewpoint is given up once the robot has driven this many times the way there (as first
# chosen), plus the slack (stepping aside for people, the way round a box), towards it
FRONTIER_BUDGET_FACTOR = 3.0
FRONTIER_BUDGET_SLACK_M = 3.0
UNKNOWN_HOP_M = 1.0  # a frontier no way through mapped floor reaches: at most this much unknown floor on the way
SPOILT_TRIES_MAX = 6  # tries to reach and confirm an object when people keep spoiling the look
# a re-plan this much longer than the way left (× + m) is a detour: taken only when the path is blocked
DETOUR_FACTOR = 1.5
DETOUR_SLACK_M = 1.0
VIEWPOINT_SPACING_M = 1.0  # a viewpoint is at least this far from everywhere this exploration looked around
SPIN_AGAIN_M = 0.5  # exploring looks around again only this far from everywhere it already did
STUCK_M = 0.1  # exploring: two goals in a row blocked with the robot moved less than this → it is stuck where it is


def align_tolerance(rmin: float, rmax: float) -> float:
    """How far from the stand-off distance the final check leaves the robot be (3 cm inside the ring)."""
    return 0.5 * (rmax - rmin) - 0.03


def _mapped(snap: CostSnapshot) -> np.ndarray:
    """The cells the map has observed, small holes closed (a dropped beam, a chair's legs)."""
    return ndimage.binary_closing(snap.known, iterations=2)


def _through_known(snap: CostSnapshot, start: tuple[float, float], known: np.ndarray | None = None) -> CostSnapshot:
    """``snap`` with unknown cells impassable (but small holes, and the robot's own surroundings);
    ``known``: ``_mapped(snap)`` if the caller has it already.

    A frontier is mapped free space beside unknown, so a way to it through mapped space exists; a
    shorter one through unknown cells is a gamble on a stretch of wall the lidar has not seen yet,
    which sent a search into a room with no way through (and "frontier unreachable" after the drive).
    """
    known = _known_around(snap, start, known)
    return dataclasses.replace(snap, cost=np.where(known, snap.cost, np.inf).astype(snap.cost.dtype))


def _known_around(snap: CostSnapshot, start: tuple[float, float], known: np.ndarray | None = None) -> np.ndarray:
    """``known`` (``_mapped(snap)`` if None) with the robot's own surroundings, which its lidar cannot see."""
    known = (_mapped(snap) if known is None else known).copy()
    geo = snap.geometry
    r, c = geo.world_to_cell(*start)
    k = int(math.ceil(0.5 / geo.resolution))
    known[max(0, r - k) : r + k + 1, max(0, c - k) : c + k + 1] = True
    return known


def _unknown_on_the_way(snap: CostSnapshot, start: tuple[float, float], known: np.ndarray) -> np.ndarray:
    """Per cell, the least unknown floor (m) on any way there from ``start`` (inf: no way at all).

    A search over the costmap with unknown cells a thousand times dearer than mapped ones, so the cost
    to a cell, divided by that, is the unknown metres its cheapest way crosses (give or take a
    thousandth of its mapped metres).
    """
    dear = 1000.0
    known = _known_around(snap, start, known)
    cost = np.where(np.isfinite(snap.cost), np.where(known, 0.0, dear), np.inf).astype(np.float32)
    reach = GlobalPlanner(cost_weight=1.0).reach(dataclasses.replace(snap, cost=cost), start)
    return reach.grid(known.shape) / (1.0 + dear)


def centre_distance(robot: Pose2D, det: Any) -> float | None:
    """How far the detected object's centre is from the robot.

    The stand-off is to the centre (where the object map puts it) but the lidar range is to the
    near surface: a 0.28 m can measured at 0.5 m has its centre at 0.64 m. The map position and the
    robot pose come from the same frame, so their distance is as drift-free as the range.
    """
    if det.map_position is None:
        return det.distance
    return math.hypot(det.map_position[0] - robot.x, det.map_position[1] - robot.y)


class NavFailure(Exception):
    """The goal cannot be reached; the message is for the user."""


def _kept_from_confirming(name: str) -> NavFailure:
    return NavFailure(f"reached {name} but could not confirm it from the stand-off: people kept making the robot "
                      "step aside; try again when the way is clear")


class NotFoundThere(NavFailure):
    """Arrived where the object was remembered and it is not there (it is marked missing)."""


class GoalBlocked(NavFailure):
    """The goal pose itself stayed taken by an obstacle through the waits and recoveries."""


class PathBlocked(NavFailure):
    """There was a path, but something kept the robot from following it through the recoveries allowed."""


class UnknownTarget(Exception):
    def __init__(self, query: str, objects: list[str], classes: list[str]) -> None:
        super().__init__(query)
        self.query, self.objects, self.classes = query, objects, classes


class NotLocalised(Exception):
    pass


@dataclass
class Target:
    kind: str  # "object" | "class" | "pose" | "explore"
    query: str | None = None
    name: str | None = None  # object instance
    cls: str | None = None
    pose: Pose2D | None = None


@dataclass
class Metrics:
    latency_ms: deque = field(default_factory=lambda: deque(maxlen=5000))
    period_s: deque = field(default_factory=lambda: deque(maxlen=5000))
    replans: int = 0
    recoveries: int = 0
    give_way: int = 0  # times the robot waited or stepped aside for a moving person
    held: int = 0  # times a motion command was held back because a person was against the robot
    plan_ms: deque = field(default_factory=lambda: deque(maxlen=500))

    def summary(self) -> dict[str, Any]:
        def pct(d: deque, q: float) -> float | None:
            if not d:
                return None
            s = sorted(d)
            return round(s[min(len(s) - 1, int(q * len(s)))], 5)

        med = pct(self.period_s, 0.5)
        p99 = pct(self.period_s, 0.99)
        return {
            "controller_latency_p50_ms": pct(self.latency_ms, 0.5),
            "controller_latency_p99_ms": pct(self.latency_ms, 0.99),
            # clock time between cycles; the p99 shows loop stalls (and the gaps across recoveries)
            "controller_rate_hz": round(1.0 / med, 2) if med else None,
            "controller_period_p99_ms": round(p99 * 1e3, 1) if p99 is not None else None,
            "plan_p50_ms": pct(self.plan_ms, 0.5),
            "replans": self.replans,
            "recoveries": self.recoveries,
            "give_way": self.give_way,
            "held_for_people": self.held,
        }


class NavigationService:
    name = "navigation"

    def __init__(self, bus: Bus, cfg: Config, clock: Clock) -> None:
        self.bus, self.cfg, self.clock = bus, cfg, clock
        n, rb = cfg.navigation, cfg.robot
        self.costmap = Costmap(rb.radius, n.inflation_radius, n.cost_scaling, n.safety_margin, resolution=cfg.mapping.resolution,
                               live_memory_s=n.live_memory_s, person_memory_s=n.person_memory_s,
                               fixed_after_s=n.live_fixed_s)
        self.planner = GlobalPlanner(n.cost_weight)
        self.ctrl_params = ControllerParams(
            robot_radius=rb.radius, max_linear=min(n.max_linear, rb.max_linear), max_angular=min(n.max_angular, rb.max_angular),
            lookahead=n.lookahead, goal_tolerance=n.goal_tolerance, yaw_tolerance=math.radians(n.yaw_tolerance_deg),
            stop_distance=n.stop_distance, slow_distance=n.slow_distance, lidar_x=rb.lidar_x,
        )
        self.controller = PurePursuit(self.ctrl_params)
        self.laser = Pose2D(rb.lidar_x, rb.lidar_y, rb.lidar_yaw)
        self.tracker = MotionTracker(TrackerParams())
        self.blind = BlindZone()
        self.yield_params = YieldParams(robot_radius=rb.radius, speed=self.ctrl_params.max_linear)
        # a stand-off this near a lane people walk (from its centre line) is one they would walk past close enough
        # to make the robot step aside while it looks: touching, and 0.2 m for how unsure their walk is
        self._lane_clear = self.yield_params.person_radius + rb.radius + 0.2
        self.objects: Any = None  # the ObjectMapService (attach_objects), for names and mark_missing
        self.class_source: Any = None  # something with ``classes`` (the recogniser), else config
        self.metrics = Metrics()
        self._task: asyncio.Task[None] | None = None
        self._task_id: str | None = None
        self._state: dict[str, Any] = {"state": "idle", "task_id": None}
        self._path: Path | None = None
        self._progress = 0
        self._blacklist: list[tuple[float, float]] = []
        self._looked_from: list[tuple[float, float]] = []  # where this exploration has turned round to look
        self._known_only = False  # plans go through mapped space only (exploration: see _through_known)
        self._last_snap: CostSnapshot | None = None
        self._ignore_movers: dict[int, float] = {}  # track id → clock time until which it is not waited for
        self._in_give_way = False  # a give-way manoeuvre has the wheels
        self._reason_before_give_way: str | None = None  # the goal's reason to put back once making way is over
        self._guard_active = False  # … started by the guard: other motion commands are held back meanwhile
        self._driving = False  # the path-following loop runs (it gives way by itself)
        self._displaced = 0  # times the guard moved the robot off where the goal had put it
        self._give_way_spent = 0.0  # clock s this goal has spent waiting or stepping aside for people
        self._yield_off = False  # … past navigation.give_way_budget_s: people are obstacles like any other now
        self._unyielding_try = False  # this goal has had its look after that (see _another_look_after_people)
        self._planned_goal: tuple[float, float] | None = None  # the last goal this goal found a path to
        self._held = False  # the last motion command was held back: a person was against the robot
        self._publish()

    # ------------------------------------------------------------------ wiring

    def attach_objects(self, objects: Any) -> None:
        self.objects = objects

    def attach_classes(self, source: Any) -> None:
        self.class_source = source

    def classes(self) -> list[str]:
        src = self.class_source
        for attr in ("classes", "class_names"):
            v = getattr(src, attr, None) if src is not None else None
            if callable(v):
                v = v()
            if v:
                return [c for c in v if c != "background"]
        rec = getattr(getattr(src, "pipeline", src), "recogniser", None)
        if rec is not None and getattr(rec, "classes", None):
            return [c for c in rec.classes if c != "background"]
        st = getattr(src, "status", None)
        if isinstance(st, dict) and st.get("classes"):
            return [c for c in st["classes"] if c != "background"]
        return list(self.cfg.navigation.classes)

    # ------------------------------------------------------------------ state

    def _publish(self) -> None:
        self.bus.nav.publish(dict(self._state))

    def _set(self, state: str, **kw: Any) -> None:
        self._state.update(state=state, **kw)
        if state in FINAL:
            self._state["path"] = []
            self._state["final"] = True
        self._state["stamp"] = round(self.clock.now(), 3)
        self._publish()
        if state in FINAL:
            (log.warning if state == "failed" else log.info)("navigation %s: %s %s", self._task_id, state, self._state.get("reason") or "")

    def status(self) -> dict[str, Any]:
        out = dict(self._state)
        out["metrics"] = self.metrics.summary()
        return out

    # ------------------------------------------------------------------ commands (called on the loop)

    def resolve(self, query: str) -> Target:
        """An object instance, a class (known but maybe not seen), or UnknownTarget."""
        classes = self.classes()
        names = [v.name for v in self.objects.views()] if self.objects is not None else []
        inst = to_instance(query, names, classes)
        if inst is not None:
            v = self.objects.get(inst)
            return Target("object", query, inst, v.cls)
        cls = to_class(query, classes)
        if cls is not None:
            return Target("class", query, None, cls)
        raise UnknownTarget(query, names, classes)

    def _check_localised(self) -> None:
        est = self.bus.pose.latest
        if est is not None and est.state == "lost":
            raise NotLocalised(
                "the robot is lost on the loaded map: drive it a little by hand (or POST /api/map/relocalise) "
                "until /api/state says localising, then ask again"
            )

    def goto_object(self, query: str) -> dict[str, Any]:
        target = self.resolve(query)
        self._check_localised()
        return self._start(target)

    def goto_pose(self, x: float, y: float, theta: float | None = None) -> dict[str, Any]:
        self._check_localised()
        return self._start(Target("pose", None, pose=Pose2D(x, y, theta if theta is not None else math.nan)))

    def explore(self) -> dict[str, Any]:
        self._check_localised()
        return self._start(Target("explore"))

    def cancel(self, reason: str = "cancelled") -> bool:
        t = self._task
        if t is None or t.done():
            return False
        t.cancel()
        self._stop_wheels()
        self._set("cancelled", reason=reason)
        return True

    def _start(self, target: Target) -> dict[str, Any]:
        if self._task is not None and not self._task.done():
            self._task.cancel()
        self._task_id = uuid.uuid4().hex[:12]
        goal = None
        if target.pose is not None:
            goal = {"x": target.pose.x, "y": target.pose.y, "theta": None if math.isnan(target.pose.theta) else target.pose.theta}
        self._state = {
            "state": "planning", "task_id": self._task_id, "kind": target.kind, "query": target.query,
            "object": target.name, "class": target.cls, "goal": goal, "reason": None, "path": [], "distance_left": None,
            "final": False, "replans": 0, "recoveries": 0, "started": round(self.clock.now(), 3),
        }
        self._publish()
        self._task = asyncio.create_task(self._run_goal(self._task_id, target), name=f"nav-{self._task_id}")
        return dict(self._state)

    # ------------------------------------------------------------------ service loop

    async def _watch_views(self) -> None:
        """Every processed camera frame marks what it looked at (exploration goes where none has)."""
        hfov = math.radians(self.cfg.camera.hfov_deg) - 2 * math.radians(3.0)
        rb = self.cfg.robot
        async for dets in self.bus.detections.subscribe():
            p = dets.robot_pose
            cam = Pose2D(*p.transform_point(rb.camera_x, rb.camera_y), p.theta)
            await asyncio.to_thread(self.costmap.mark_viewed, cam, hfov)

    async def run(self) -> None:
        """Keep the costmap current from bus.map and bus.scan, and the camera's view coverage."""
        views = asyncio.create_task(self._watch_views(), name="nav-views")
        try:
            await self._run_costmap()
        finally:
            views.cancel()

    async def _run_costmap(self) -> None:
        map_version = None
        last_idle_update = -math.inf
        try:
            async for scan in self.bus.scan.subscribe(skip_current=False):
                est = self.bus.pose.latest
                if est is None:
                    continue
                pts, r, origin = self._scan_points(scan, est.pose)
                self._track(pts, r, origin, scan.stamp)
                self.blind.add(pts, r, origin, scan.range_min, scan.stamp,
                               [(t.x, t.y) for t in self.tracker.movers(scan.stamp)])
                active = self._task is not None and not self._task.done()
                if not active:
                    # idle: keep the live layer's memory, at a rate that costs the loop nothing
                    if scan.stamp - last_idle_update < 1.0:
                        continue
                    last_idle_update = scan.stamp
                grid = self.bus.map.latest
                if grid is not None and (grid.version, grid.data.shape) != map_version:
                    map_version = (grid.version, grid.data.shape)
                    await asyncio.to_thread(self.costmap.set_static, grid)
                elif grid is None:
                    self.costmap.ensure_around(est.pose.x, est.pose.y)
                seen = self.tracker.people_seen(scan.stamp)
                disc = self.yield_params.person_radius + 0.1
                people = [(t.x, t.y, disc) for t in seen]
                trails = [(s, x, y, disc) for t in seen for s, x, y in t.trail[:-1]]
                await asyncio.to_thread(self.costmap.update_scan, scan, est.pose, self.laser, None, people, trails)
        finally:
            self.cancel("navigation service stopped")

    def _track(self, pts: np.ndarray, r: np.ndarray, origin: tuple[float, float], stamp: float) -> None:
        """Feed the people tracker one scan in the map frame (``_scan_points``), skipped while turning
        fast: the pose lags the scan by up to a scan period, and a turn would make every box seem to move."""
        odom = self.bus.odom.latest
        if odom is not None and abs(odom.twist.angular) > 1.0:
            return
        if len(pts):
            self.tracker.update(pts, r, origin, stamp)
        for t in self.tracker.take_lost():
            # a person the lidar lost sight of (round a corner, through a door) leaves a mark where last
            # seen that only a later look there would clear, and while tracked it was left out of plans
            # (_snapshot): once the track ends it would wall off a corridor for every plan meanwhile
            self.costmap.forget_live_disc(t.x, t.y, self.yield_params.person_radius + 0.15)

    def _close_points(self, scan: Any, pose: Pose2D) -> np.ndarray:
        """The scan's returns in base_link, and what came inside the lidar's blind zone (see blind.py)."""
        if scan is None:
            return np.zeros((0, 2))  # (no scan yet: nothing remembered either)
        pts = scan_points_base(scan, self.ctrl_params.lidar_x)
        hidden = self._hidden(pose, scan.range_min)
        return np.concatenate([pts, hidden]) if len(hidden) else pts

    def _hidden(self, pose: Pose2D, range_min: float, frame: str = "base") -> np.ndarray:
        """Remembered returns now inside the lidar's minimum range, in base_link (or ``frame`` "map")."""
        lp = pose.compose(self.laser)
        pts = self.blind.points((lp.x, lp.y), range_min, self.clock.now())
        if frame == "map" or not len(pts):
            return pts
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        dx, dy = pts[:, 0] - pose.x, pts[:, 1] - pose.y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)

    def _scan_points(self, scan: Any, pose: Pose2D, max_range: float = math.inf,
                     seen_from: Pose2D | None = None) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
        """The scan's returns (closer than ``max_range``) in the map frame (or seen from the map pose
        ``seen_from``: the robot's frame now), their ranges and the laser's position, placed with the
        pose at the middle of the scan rather than the newest one ``pose``: at 0.5 rad/s a pose 0.1 s
        late moves everything 2 m away by 10 cm (which looks like someone walking), and a robot turning
        towards a wall sees it centimetres off where it is."""
        odom = self.bus.odom.latest
        if odom is not None:
            dt = scan.stamp + 0.5 * scan.scan_time - odom.stamp
            if abs(dt) < 0.5:
                th = pose.theta + odom.twist.angular * dt
                v = odom.twist.linear * dt
                pose = Pose2D(pose.x + v * math.cos(pose.theta), pose.y + v * math.sin(pose.theta), th)
        lp = pose.compose(self.laser)
        if seen_from is not None:
            lp = seen_from.between(lp)
        ok = scan.valid & (scan.ranges < max_range)
        a = scan.angles[ok] + lp.theta
        r = scan.ranges[ok].astype(np.float64)
        return np.stack([lp.x + r * np.cos(a), lp.y + r * np.sin(a)], axis=1), r, (lp.x, lp.y)

    # ------------------------------------------------------------------ goals

    async def _run_goal(self, task_id: str, target: Target) -> None:
        timeout = self.cfg.navigation.explore_timeout_s if target.kind in ("explore", "class") else self.cfg.navigation.goal_timeout_s
        self._give_way_spent, self._yield_off, self._planned_goal = 0.0, False, None
        self._unyielding_try = False
        guard = asyncio.create_task(self._guard(), name=f"nav-guard-{task_id}")
        try:
            async with asyncio.timeout(timeout / self.clock.speed):
                if target.kind == "pose":
                    p = target.pose
                    await self._drive_to(p, None if math.isnan(p.theta) else p.theta)
                    self._set("succeeded", reason=None, distance_left=0.0)
                elif target.kind == "object":
                    await self._goto_object(target.name)
                elif target.kind == "class":
                    await self._goto_class(target.cls)
                elif target.kind == "explore":
                    await self._explore(None)
                    self._set("succeeded", reason="explored everything reachable")
        except asyncio.CancelledError:
            self._stop_wheels()
            raise
        except NavFailure as e:
            self._stop_wheels()
            self._set("failed", reason=str(e))
        except TimeoutError:
            self._stop_wheels()
            self._set("failed", reason=f"gave up after {timeout:.0f} s")
        except Exception as e:
            log.exception("navigation goal crashed")
            self._stop_wheels()
            self._set("failed", reason=f"internal error: {type(e).__name__}: {e}")
        finally:
            guard.cancel()
            self._guard_active = False

    def _object_pos(self, name: str) -> tuple[float, float, str]:
        v = self.objects.get(name) if self.objects is not None else None
        if v is None:
            raise NavFailure(f"{name} is no longer in the object map (it was forgotten)")
        return v.x, v.y, v.cls

    async def _goto_class(self, cls: str) -> None:
        """Go to the nearest remembered one of a class; if it is not where remembered (now marked
        missing), the next one, and with none left, search: "go to the trash" means any trash can."""
        what = cls.replace("_", " ")
        missed: NotFoundThere | None = None
        for _ in range(3):
            found = await self._nearest_of_class(cls)
            if found is None:
                why = f"{missed}: looking for another" if missed else f"no {what} seen yet: exploring to find one"
                self._set("searching", reason=why)
                found = await self._explore(cls)
                if found is None:
                    if missed is not None:
                        raise NavFailure(f"{missed}, and exploring found no other {what}")
                    raise NavFailure(f"explored everything reachable and saw no {what}")
            self._state["object"] = found
            try:
                await self._goto_object(found)
                return
            except NotFoundThere as e:
                log.info("%s; trying another %s", e, what)
                missed = e
        assert missed is not None
        raise missed

    def _best_of_class(self, cls: str) -> str | None:
        if self.objects is None:
            return None
        cands = self.objects.of_class(cls)
        if not cands:
            return None
        est = self.bus.pose.latest
        rx, ry = (est.pose.x, est.pose.y) if est else (0.0, 0.0)
        # nearest confident one (straight-line distance is a fine proxy to choose among a few)
        return min(cands, key=lambda v: math.hypot(v.x - rx, v.y - ry) - 1.0 * v.confidence).name

    async def _nearest_of_class(self, cls: str) -> str | None:
        """The remembered one of a class the robot reaches soonest: by planned path, not straight line
        (in a house the can behind the wall is 2 m away and 8 m to drive), a confident one preferred."""
        cands = self.objects.of_class(cls) if self.objects is not None else []
        if len(cands) <= 1:
            return cands[0].name if cands else None
        try:
            snap = await self._snapshot()
        except NavFailure:
            return self._best_of_class(cls)
        start = self._pose()
        n = self.cfg.navigation

        def by_path() -> list[float]:
            reach = self.planner.reach(snap, (start.x, start.y))
            geo = snap.geometry
            out = []
            for v in cands:
                best = math.inf
                for r in (n.standoff_min, n.standoff, n.standoff_max):
                    for a in np.linspace(-math.pi, math.pi, 24, endpoint=False):
                        row, col = geo.world_to_cell(v.x + r * math.cos(a), v.y + r * math.sin(a))
                        if geo.inside(row, col):
                            best = min(best, reach.at(row, col))
                # (path cost is metres weighted by closeness to walls; unreachable ones last, nearest first)
                straight = math.hypot(v.x - start.x, v.y - start.y)
                out.append((best if math.isfinite(best) else 1e3 + straight) - 1.0 * v.confidence)
            return out

        try:
            score = await asyncio.to_thread(by_path)
        except PlanningError:
            return self._best_of_class(cls)
        return cands[int(np.argmin(score))].name

    async def _goto_object(self, name: str, attempt: int = 0) -> None:
        n = self.cfg.navigation
        if attempt:
            await self._guard_over()  # (a try spoilt by a step aside: the new one starts from where it ends)
        ox, oy, cls = self._object_pos(name)
        self._state.update(object=name, **{"class": cls})
        standoff = await self._standoff(ox, oy)
        self._state["goal"] = {"x": standoff.x, "y": standoff.y, "theta": standoff.theta}
        try:
            await self._drive_to(standoff, standoff.theta, follow=(name, ox, oy))
        except GoalBlocked as e:
            # the chosen spot stays taken (the object itself, nearer than remembered, or something set
            # down there): another spot round the object will do, chosen on what the lidar shows now
            if attempt >= 2:
                raise
            log.info("stand-off for %s taken (%s): choosing another", name, e)
            await self._goto_object(name, attempt + 1)
            return
        # verify: look for it with the detector
        self._set("verifying", reason=None, distance_left=0.0)
        ox, oy, cls = self._object_pos(name)
        displaced = self._displaced
        seen = await self._look_for(name, cls, ox, oy, n.verify_s)
        if seen is None:
            # turn in place a little either way (the camera sees ±31°); seen that way, it is aligned
            # to and confirmed like a sighting straight ahead (claiming it from the turned pose
            # "succeeded" 0.67 m from a robot, facing 29° away)
            pose = self._pose()
            for dth in (0.5, -0.5):
                await self._rotate_to(wrap_angle(math.atan2(oy - pose.y, ox - pose.x) + dth), max_w=0.8)
                if (seen := await self._look_for(name, cls, ox, oy, n.verify_s * 0.6)) is not None:
                    break
        if seen is not None:
            lost = spoilt = False
            for _ in range(2):
                before = self._displaced
                await self._align(seen)
                if self._disturbed(before):
                    spoilt = True
                    break  # someone walked by and the guard moved it aside: the alignment is void
                # confirm from where it now stands: the object dead ahead at the stand-off distance
                check = await self._look_for(name, cls, ox, oy, 0.5 * n.verify_s)
                if check is None and not self._disturbed(before):
                    # not in a short look (a missed frame or two): a full one before concluding anything
                    check = await self._look_for(name, cls, ox, oy, n.verify_s)
                if self._disturbed(before):
                    spoilt = True
                    break  # moved aside while looking (or being moved now): what it saw (or did not) says nothing
                if check is not None and self._aligned(check):
                    self._set("succeeded", reason=None)
                    return
                if check is None:
                    # facing where it turned to, the camera does not see it: never claim an arrival
                    # unconfirmed (it did, facing 131° away from the can); approach it afresh
                    lost = True
                    break
                seen = check  # it moved in the view (or the first bearing was off): align again
            if attempt < 2 or (spoilt and self._another_look_after_people(attempt)):
                await self._goto_object(name, attempt + 1)
                return
            if lost:
                raise NavFailure(f"reached {name} but lost sight of it while turning to face it; "
                                 "it may have been moved: look at the camera view and try again")
            raise _kept_from_confirming(name)
        if self._disturbed(displaced):
            # it stepped out of someone's way while looking: not seen from there says nothing, go back
            if attempt < 2 or self._another_look_after_people(attempt):
                await self._goto_object(name, attempt + 1)
                return
            raise _kept_from_confirming(name)  # (on the last try no reason to mark the object missing either)
        moved = self.objects.get(name) if self.objects else None
        if moved is not None and math.hypot(moved.x - ox, moved.y - oy) > 0.5 and moved.state == "present" and attempt < 1:
            await self._goto_object(name, attempt + 1)  # it was seen elsewhere meanwhile
            return
        what = cls.replace("_", " ")
        if self.objects is not None:
            self.objects.mark_missing(name, f"not found at its last known place ({ox:.2f}, {oy:.2f})")
        raise NotFoundThere(f"{what} not found at its last known place ({ox:.2f}, {oy:.2f}); {name} is marked missing")

    def _another_look_after_people(self, attempt: int) -> bool:
        """Another try after a look people spoilt (the guard stepped the robot aside meanwhile, so what the
        camera saw says nothing). While the goal's give-way budget lasts, yes — that budget is what bounds
        the time people may cost a goal, not a count of tries (a house run gave up "people kept making the
        robot step aside" after three looks spoilt by someone pacing 2 m off, 66 s into the goal, with the
        budget unspent); then once more after it has run out, when the guard makes way for no one and the
        look cannot be spoilt (another failed half a second after the budget ran out). At most
        ``SPOILT_TRIES_MAX`` tries in all."""
        if attempt + 1 >= SPOILT_TRIES_MAX:
            return False
        if not self._yield_off:
            return True
        if self._unyielding_try:
            return False
        self._unyielding_try = True
        return True

    def _disturbed(self, before: int) -> bool:
        """The guard has moved the robot since ``self._displaced`` read ``before``, or is stepping it aside
        now: what the camera saw (or did not) meanwhile says nothing about where it will stand. (A house run
        claimed an arrival at the end of a look during which the guard had begun a step aside; the step then
        turned it 58° away from the bottle: ``_displaced`` only counts a step aside once it is over.)"""
        return self._displaced != before or self._guard_active

    async def _guard_over(self) -> None:
        """Let a step aside the guard has begun end before the goal takes the wheels again."""
        t_end = self.clock.now() + GIVE_WAY_S + 5.0
        while self._guard_active and self.clock.now() < t_end:
            await self.clock.sleep(0.1)

    async def _align(self, seen: tuple[Pose2D, Any]) -> None:
        """Face the object as the camera sees it, at the stand-off distance the lidar measures.

        The map position was fixed when the object was seen, maybe metres of odometry ago; the
        detection's own bearing and range are what the robot sees now, so drift does not matter.
        """
        n = self.cfg.navigation
        robot, det = seen
        before = self._displaced
        await self._rotate_to(wrap_angle(robot.theta + det.bearing), tolerance=math.radians(3.0))
        if det.distance is None or self._disturbed(before):
            return  # (stepped aside for someone meanwhile: the caller approaches again)
        err = centre_distance(robot, det) - n.standoff
        # not to the stand-off itself, but not to the band's very edge either, where the check's next
        # noisy range would fail it (the check takes a median of CONFIRM_SAMPLES ranges: σ ≈ 2 cm)
        band = align_tolerance(n.standoff_min, n.standoff_max) - ALIGN_MARGIN_M
        if abs(err) > band:
            await self._straight(err - math.copysign(band - 0.01, err))

    def _aligned(self, seen: tuple[Pose2D, Any]) -> bool:
        """The detection is straight ahead (±10°) and its centre at the stand-off distance.

        Only the ring the alignment aims for (3 cm inside 0.4–0.6 m) counts: with the detector's few
        centimetres of range noise a wider one claimed arrivals 0.66 m from the object in truth.
        """
        n = self.cfg.navigation
        robot, det = seen
        dist = centre_distance(robot, det)
        in_ring = dist is None or abs(dist - n.standoff) <= align_tolerance(n.standoff_min, n.standoff_max)
        return abs(det.bearing) <= math.radians(10.0) and in_ring

    async def _straight(self, distance: float) -> None:
        """Creep forwards (or back) by ``distance`` m, stopping for anything in the way."""
        rate = Rate(self.clock, self.cfg.navigation.controller_hz)
        p0 = self._pose()
        t_end = self.clock.now() + 3.0 + abs(distance) / 0.05
        direction = 1.0 if distance > 0 else -1.0
        while self.clock.now() < t_end:
            t_end += await self._wait_out_fault(rate)
            p = self._pose()
            if math.hypot(p.x - p0.x, p.y - p0.y) >= abs(distance):
                break
            pts = self._close_points(self.bus.scan.latest, p)
            if self.controller.front_gap(pts, direction) < self.ctrl_params.stop_distance + 0.1:
                break
            self._send(Twist(0.06 * direction, 0.0))
            await rate.sleep()
        self._send(Twist())

    async def _look_for(self, name: str, cls: str, ox: float, oy: float, seconds: float,
                        samples: int = CONFIRM_SAMPLES) -> tuple[Pose2D, Any] | None:
        """Watch bus.detections for ``seconds``: a detection of ``cls`` near (ox, oy) confirms it.

        Of the first ``samples`` such detections (fewer if the time runs out) the one at the median
        distance is returned: the alignment creeps by that range and the arrival check judges it.
        """
        self._stop_wheels()
        # wider than the object map's gate: odometry drifts between the sighting and the arrival, and
        # success is still only claimed after _align() faces what the camera actually sees
        gate = max(1.0, self.cfg.navigation.gate.get(cls, self.cfg.navigation.default_gate) + 0.15)
        seq = self.bus.detections.seq
        t_end = self.clock.now() + seconds
        frames = 0
        found: list[tuple[Pose2D, Any]] = []
        while self.clock.now() < t_end and len(found) < samples:
            try:
                seq, dets = await self.bus.detections.wait_newer(seq, timeout=max(0.01, (t_end - self.clock.now()) / self.clock.speed))
            except TimeoutError:
                break
            frames += 1
            for d in dets.items:
                if d.class_name != cls:
                    continue
                pos = d.map_position
                if pos is None and d.distance is not None:
                    pos = dets.robot_pose.transform_point(d.distance * math.cos(d.bearing), d.distance * math.sin(d.bearing))
                if pos is not None and math.hypot(pos[0] - ox, pos[1] - oy) <= gate:
                    found.append((dets.robot_pose, d))
                    break  # one per frame: the samples are frames
        if found:
            ranged = sorted((f for f in found if centre_distance(*f) is not None), key=lambda f: centre_distance(*f))
            return ranged[len(ranged) // 2] if ranged else found[0]
        if frames == 0:
            raise NavFailure(
                f"arrived where {name} should be but cannot confirm it: no detections from the camera "
                "(is perception running? see /api/state)"
            )
        return None

    # ------------------------------------------------------------------ stand-off

    async def _snapshot(self) -> CostSnapshot:
        now = self.clock.now()
        ignore = [(t.x, t.y, self.yield_params.person_radius + 0.1) for t in self.tracker.movers(now)]
        snap = await asyncio.to_thread(self.costmap.snapshot, ignore)
        # a goal sent right after start: the first scans are a moment away, worth waiting for
        t_end = self.clock.now() + 5.0
        while snap is None and self.clock.now() < t_end:
            await self.clock.sleep(0.1)
            snap = await asyncio.to_thread(self.costmap.snapshot, ignore)
        self._last_snap = snap
        if snap is None:
            raise NavFailure("no costmap yet: waiting for the lidar (is it connected? see /api/state)")
        return snap

    async def _standoff(self, ox: float, oy: float) -> Pose2D:
        """The best reachable pose 0.4–0.6 m from the object, facing it."""
        n = self.cfg.navigation

        async def choose() -> Pose2D:
            snap = await self._snapshot()
            start = self._pose()
            return await asyncio.to_thread(self._choose_standoff, snap, (start.x, start.y), ox, oy,
                                           n.standoff, n.standoff_min, n.standoff_max)

        try:
            return await choose()
        except NavFailure as e:
            # what the lidar saw lately may be what walls it off (someone standing in a doorway, a
            # ghost of one): forget the live layer, let a few scans come in, and choose once more
            log.info("%s: clearing the live obstacles and trying again", e)
            self.costmap.clear_live()
            await self.clock.sleep(1.0)
        return await choose()

    def _choose_standoff(self, snap: CostSnapshot, start: tuple[float, float], ox: float, oy: float, r0: float, rmin: float, rmax: float) -> Pose2D:
        geo = snap.geometry
        radii = sorted({r0, rmin, rmax, (r0 + rmin) / 2, (r0 + rmax) / 2}, key=lambda r: abs(r - r0))
        angles = np.linspace(-math.pi, math.pi, 48, endpoint=False)
        reach = self.planner.reach(snap, start, [(ox, oy)])
        if not any(math.isfinite(reach.at(*geo.world_to_cell(ox + r0 * math.cos(a), oy + r0 * math.sin(a)))) for a in angles):
            reach = self.planner.reach(snap, start)  # the window was too small for every ring cell
        align_tol = align_tolerance(rmin, rmax)
        counts = {"off the map or too close to an obstacle": 0, "not yet seen free": 0, "unreachable": 0, "with no view of it": 0}
        # strict first; then, rather than give up, accept a spot without a clear view or a wider ring
        for need, sight, extra in ((self.costmap.inscribed + 0.03, True, ()), (self.costmap.inscribed, False, (0.7, 0.8))):
            best, best_score = None, math.inf
            for r in list(radii) + list(extra):
                for a in angles:
                    x, y = ox + r * math.cos(a), oy + r * math.sin(a)
                    row, col = geo.world_to_cell(x, y)
                    if not geo.inside(row, col) or snap.clearance[row, col] < need:
                        counts["off the map or too close to an obstacle"] += 1
                        continue
                    if sight and not snap.known[row, col]:
                        # never seen: for an outlet on a wall, maybe the far side of the wall (the sight
                        # line spares the object's last 25 cm), reached through a gap in the mapped walls
                        # — a house run drove round every room for 3 minutes looking for that way out
                        counts["not yet seen free"] += 1
                        continue
                    d = reach.at(row, col)
                    if not math.isfinite(d):
                        counts["unreachable"] += 1
                        continue
                    if sight and not self._line_of_sight(snap, (x, y), (ox, oy)):
                        counts["with no view of it"] += 1
                        continue
                    # the nearest spot on the ring by path, mildly preferring the middle: every
                    # 10 cm off r0 costs 5 cm of path, and outside the band the arrival check
                    # accepts (where _align() must creep to r0) that creep counts as path too
                    # (inside it _align() still creeps when ALIGN_MARGIN_M from its edge: a few cm, not counted)
                    off = abs(r - r0)
                    score = d + 1.5 * float(snap.cost[row, col]) + 0.5 * off + (off if off > align_tol else 0.0)
                    score += 0.5 if not snap.known[row, col] else 0.0
                    score += 5.0 * max(0.0, r - rmax)  # outside the wanted ring: only if nothing inside will do
                    # people walked through here: waiting there to verify invites being walked into
                    if snap.traffic_near(x, y, self._lane_clear):
                        score += 10.0
                    if score < best_score:
                        best, best_score = (x, y), score
            if best is not None:
                return Pose2D(best[0], best[1], math.atan2(oy - best[1], ox - best[0]))
        why = ", ".join(f"{n} {k}" for k, n in counts.items() if n)
        raise NavFailure(
            f"no free spot {rmin:.1f}–{rmax:.1f} m from the object at ({ox:.2f}, {oy:.2f}) that the robot can reach "
            f"(of the candidate spots: {why}); it may be boxed in, try moving it"
        )

    @staticmethod
    def _line_of_sight(snap: CostSnapshot, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Nothing but the object itself between the stand-off and the object (the camera must see it)."""
        geo = snap.geometry
        dist = math.hypot(b[0] - a[0], b[1] - a[1])
        if dist < 1e-6:
            return True
        stop = max(0.0, dist - 0.25)  # the last 25 cm are the object
        n = max(2, int(stop / (0.5 * geo.resolution)))
        t = np.linspace(0.0, stop / dist, n)
        pts = np.stack([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])], axis=1)
        rc = geo.cells(pts)
        ok = (rc[:, 0] >= 0) & (rc[:, 0] < geo.height) & (rc[:, 1] >= 0) & (rc[:, 1] < geo.width)
        return not snap.obstacle[rc[ok, 0], rc[ok, 1]].any()

    # ------------------------------------------------------------------ driving

    def _pose(self) -> Pose2D:
        est = self.bus.pose.latest
        if est is None:
            raise NavFailure("no pose yet: is odometry running? see /api/state")
        return est.pose

    def _device_fault(self, now: float) -> str | None:
        """Why the motion service will not move the wheels now, if a device is the cause (None: none is)."""
        scan = self.bus.scan.latest
        if scan is None or now - scan.end_stamp > self.cfg.safety.lidar_timeout_s:
            return "the lidar is silent (no fresh scan)"
        for name, what in (("lidar", "lidar"), ("base", "wheel base")):
            h = (self.bus.health.latest or {}).get(name)
            if h is not None and h.state not in ("ok", "degraded"):
                return f"{what} {h.state}: {h.detail}"
        m = self.bus.motion.latest
        if m is not None and m.stopped_reason and m.stopped_reason.startswith("motor link"):
            return m.stopped_reason
        return None

    async def _wait_out_fault(self, rate: Rate) -> float:
        """While a device fault holds the wheels, be "paused" with the fault as the reason (not "driving"
        into the dark, not counting a held robot as blocked); back to the previous state once the device
        is back. Returns the clock seconds paused; raises NavFailure if the fault outlasts navigation.fault_wait_s."""
        fault = self._device_fault(self.clock.now())
        if fault is None:
            return 0.0
        before = self._state.get("state"), self._state.get("reason")
        t0 = self.clock.now()
        log.warning("navigation paused: %s", fault)
        self._set("paused", reason=f"waiting: {fault}")
        while (fault := self._device_fault(self.clock.now())) is not None:
            if self.clock.now() - t0 > self.cfg.navigation.fault_wait_s:
                raise NavFailure(f"stopped: {fault} for more than {self.cfg.navigation.fault_wait_s:.0f} s")
            self._send(Twist())
            await rate.sleep()
        log.info("navigation resumed after %.1f s", self.clock.now() - t0)
        self._set(before[0] or "driving", reason=before[1])
        return self.clock.now() - t0

    def _send(self, twist: Twist, guard: bool = False) -> None:
        if self._guard_active and not guard:
            return  # stepping out of someone's way: the turn or creep that was going on waits
        period = 1.0 / self.cfg.navigation.controller_hz
        now = self.clock.now()
        if twist.linear != 0.0 or twist.angular != 0.0:
            # the last word on every motion command: nothing moves the body into a person beside it
            # (all tracked movers, also once a goal has stopped making way for them)
            est = self.bus.pose.latest
            who = None if est is None else pressed_against(est.pose, twist.linear, self.tracker.movers(now), now,
                                                          self.yield_params, lead=period + 0.1)
            if who is not None:
                if not self._held:
                    self.metrics.held += 1
                    log.info("holding still: a person (track %d) is against the robot", who.id)
                self._held = True
                twist = Twist()
            else:
                self._held = False
        self.bus.cmd_vel.publish(VelocityCommand(now, twist, "navigation", max(0.5, 4 * period)))

    def _stop_wheels(self) -> None:
        cmd = self.bus.cmd_vel.latest
        if cmd is not None and cmd.source == "navigation":
            self.bus.cmd_vel.publish(VelocityCommand(self.clock.now(), Twist(), "navigation", 0.5))

    async def _plan(self, goal: Pose2D) -> Path:
        snap = await self._snapshot()
        start = self._pose()
        t0 = time.perf_counter()
        path = None
        try:
            if self._known_only:
                try:
                    path = await asyncio.to_thread(self.planner.plan, _through_known(snap, (start.x, start.y)), (start.x, start.y), (goal.x, goal.y))
                except PlanningError:
                    pass  # (no way through mapped floor alone: then, as for any goal, across unknown floor too)
            if path is None:
                path = await asyncio.to_thread(self.planner.plan, snap, (start.x, start.y), (goal.x, goal.y))
        finally:
            self.metrics.plan_ms.append((time.perf_counter() - t0) * 1e3)
        self._planned_goal = (goal.x, goal.y)
        return path

    def _path_json(self, path: Path | None) -> list[list[float]]:
        if path is None:
            return []
        pts = path.points[self._progress :: 3]
        out = [[round(float(x), 3), round(float(y), 3)] for x, y in pts]
        if len(path.points):
            out.append([round(float(path.points[-1, 0]), 3), round(float(path.points[-1, 1]), 3)])
        return out

    async def _drive_to(self, goal: Pose2D, goal_theta: float | None, follow: tuple[str, float, float] | None = None,
                        max_recoveries: int | None = None) -> None:
        """Plan, follow, re-plan and recover until at ``goal`` (raises NavFailure)."""
        n = self.cfg.navigation
        max_rec = n.max_recoveries if max_recoveries is None else max_recoveries
        # A goal allowed no recoveries (a frontier, a viewpoint) is not driven round to when its path is
        # blocked either: it fails after ``blocked_s`` (PathBlocked) and exploration picks another. A house
        # exploration (seed 5) was blocked by a wall 1.0 m short of a frontier beyond it (a strip of free
        # cells outside the house); the re-plan went 16 m round, the wall's live marks were forgotten once
        # out of sight (``live_memory_s``), the next re-plan was the short way back, and so on: 39 m driven
        # until the frontier's budget ran out.
        detours = max_rec > 0
        recoveries = 0
        left_at_recovery = math.inf  # distance left when the last recovery ran
        self._set("planning", reason=None)
        path = await self._plan_or_recover(goal, 0, max_rec)
        self._path, self._progress = path, 0
        self.controller.reset()
        self._set("driving", reason=None, path=self._path_json(path), distance_left=round(path.length, 2))
        rate = Rate(self.clock, n.controller_hz)
        last_tick = self.clock.now()
        last_plan = self.clock.now()
        blocked_since: float | None = None
        person_wait_until: float | None = None  # blocked by a person: no recovery before then
        replan: asyncio.Task[Path] | None = None
        retarget: asyncio.Task[tuple[Pose2D, Path | None]] | None = None
        last_pub = 0.0
        self._driving = True
        try:
            while True:
                if await self._wait_out_fault(rate) > 0:
                    self.controller.reset()
                    blocked_since = None
                    last_tick = self.clock.now()
                    continue
                t_wall = time.perf_counter()
                now = self.clock.now()
                dt = max(1e-3, now - last_tick)
                self.metrics.period_s.append(dt)
                last_tick = now
                est = self.bus.pose.latest
                if est is not None and est.state == "lost":
                    self._send(Twist())
                    raise NavFailure("localisation lost while driving: drive the robot a little by hand until it is localising again")
                pose = est.pose
                scan = self.bus.scan.latest
                # with what came inside the lidar's blind zone: a house run, back on its path after stepping
                # aside beside a door jamb, drove its side into the jamb's end, 12 cm from the laser and so in
                # no scan (the close-quarters manoeuvres checked for it; the path follower did not)
                pts = self._close_points(scan, pose)
                clearance = self.costmap_clearance(pose)
                out = self.controller.compute(pose, path.points, self._progress, goal_theta, pts, dt, clearance)
                self._progress = out.progress
                movers = [] if out.arrived else self._movers(now)
                if movers:
                    decision, _ = yield_decision(pose, path.points[self._progress :], movers, now, self.yield_params,
                                                 memory=False, driving=True)
                    if decision != "go":
                        self.metrics.latency_ms.append((time.perf_counter() - t_wall) * 1e3)
                        if await self._give_way(path.points, decision):
                            path = await self._plan_or_recover(goal, recoveries, max_rec)
                            self._path, self._progress = path, 0
                        self.controller.reset()
                        blocked_since = None
                        last_tick = self.clock.now()
                        continue
                self._send(out.twist)
                self.metrics.latency_ms.append((time.perf_counter() - t_wall) * 1e3)
                if out.arrived:
                    self._send(Twist())
                    if retarget is None:
                        return
                    # arrived, but a new stand-off (the object moved, people pass this one) is on its way
                    await asyncio.wait([retarget])
                # finished background re-plan: take it
                if replan is not None and replan.done():
                    try:
                        path = self._maybe_take(replan.result(), path, out, detours=detours)
                    except PlanningError:
                        pass
                    replan = None
                # a finished background re-target: a new goal, or the same one re-planned
                if retarget is not None and retarget.done():
                    task, retarget = retarget, None
                    new_goal, new_path = task.result()  # a NavFailure (no stand-off at all) fails the goal
                    if new_goal is goal:
                        path = self._maybe_take(new_path, path, out, detours=detours) if new_path is not None else path
                    else:
                        goal, goal_theta = new_goal, new_goal.theta
                        self._state["goal"] = {"x": goal.x, "y": goal.y, "theta": goal.theta}
                        if new_path is None:
                            # no way there now: stop, then plan or recover as for any blocked goal
                            self._send(Twist())
                            new_path = await self._plan_or_recover(goal, recoveries, max_rec)
                        path = new_path
                        self._path, self._progress = path, 0
                        continue
                if out.arrived:
                    return
                if recoveries and out.distance_left < left_at_recovery - n.recovery_reset_m:
                    # it got well past whatever blocked it: the retry bound is per obstruction, not per
                    # goal (a person pacing a hallway blocks it again and again, each time only briefly)
                    recoveries = 0
                if out.blocked:
                    blocked_since = blocked_since if blocked_since is not None else now
                    if now - blocked_since > n.blocked_s and person_wait_until is None and self._person_in_the_way(pose, now):
                        # someone stopped short of the robot, as people do: they walk on or round it in a
                        # moment, and clearing, turning or backing up does nothing for that (a search, allowed
                        # no recoveries, gave its frontier up each time a person stopped in the corridor)
                        person_wait_until = now + n.person_wait_s
                        log.info("waiting up to %.0f s for a person standing in the way", n.person_wait_s)
                        self._state["reason"] = PERSON_WAIT_REASON
                        self._publish()
                    if now - blocked_since > n.blocked_s and (person_wait_until is None or now > person_wait_until):
                        person_wait_until = None
                        recoveries += 1
                        left_at_recovery = out.distance_left
                        self.metrics.recoveries += 1
                        self._state["recoveries"] = self._state.get("recoveries", 0) + 1  # this goal's, all told
                        if recoveries > max_rec:
                            raise PathBlocked(f"blocked: still no way through after {max_rec} recoveries")
                        await self._recover(recoveries, "an obstacle is in the way")
                        path = await self._plan_or_recover(goal, recoveries, max_rec)
                        self._path, self._progress = path, 0
                        self.controller.reset()
                        self._set("driving", reason=None, path=self._path_json(path))
                        blocked_since = None
                        last_plan = self.clock.now()
                        continue
                    if replan is None and now - last_plan > n.blocked_s / 2:
                        replan = asyncio.create_task(self._plan(goal))
                        last_plan = now
                else:
                    blocked_since = None
                    if person_wait_until is not None:
                        person_wait_until = None
                        if self._state.get("reason") == PERSON_WAIT_REASON:
                            self._state["reason"] = None
                            self._publish()
                # the target moved (the object map refined or relocated it), or people walk past the
                # chosen stand-off: a new stand-off and its path are worked out in the background while
                # the robot follows the old path (the wheels' dead-man stops a loop that waits)
                if follow is not None and self.objects is not None and retarget is None and replan is None:
                    v = self.objects.get(follow[0])
                    if v is not None and math.hypot(v.x - follow[1], v.y - follow[2]) > 0.3:
                        follow = (follow[0], v.x, v.y)
                        retarget = asyncio.create_task(self._retarget(v.x, v.y))
                    elif now - last_plan > n.replan_s and self._last_snap is not None and self._last_snap.traffic_near(goal.x, goal.y, self._lane_clear):
                        # pick another stand-off if there is one (0.1 m or more away), else re-plan as usual
                        retarget = asyncio.create_task(self._retarget(follow[1], follow[2], keep=goal))
                        last_plan = now
                if replan is None and retarget is None and now - last_plan > n.replan_s:
                    replan = asyncio.create_task(self._plan(goal))
                    last_plan = now
                if now - last_pub > 0.5:
                    self._state.update(path=self._path_json(path), distance_left=round(out.distance_left, 2))
                    self._state["stamp"] = round(now, 3)
                    if self._state["state"] != "driving":  # back from a recovery or a wait for the goal
                        self._state.update(state="driving", reason=None)
                    self._publish()
                    last_pub = now
                await rate.sleep()
        finally:
            self._driving = False
            for task in (replan, retarget):
                if task is not None:
                    task.cancel()
                    if task.done() and not task.cancelled():
                        task.exception()  # finished unread (the goal ended first): nothing to log

    async def _retarget(self, ox: float, oy: float, keep: Pose2D | None = None) -> tuple[Pose2D, Path | None]:
        """A stand-off for an object at (ox, oy) and the path there (None: no path now; the drive loop
        then stops and plans or recovers itself). With ``keep``: that goal instead, unless the new one is
        0.1 m or more away (the same object returned, so the loop can tell)."""
        goal = await self._standoff(ox, oy)
        if keep is not None and math.hypot(goal.x - keep.x, goal.y - keep.y) <= 0.1:
            goal = keep
        try:
            return goal, await self._plan(goal)
        except PlanningError:
            return goal, None

    def _maybe_take(self, new: Path, path: Path, out: Any, detours: bool = True) -> Path:
        """A periodic re-plan replaces a clear path only when clearly shorter (hysteresis), so the robot
        does not swing between two near-equal ways round a box; a blocked one, always (with ``detours``
        false, only for a way that is no detour); a crowded one (something on it within 1 m) unless the
        new way is a detour: what crowds a path near the robot is mostly a person, there for seconds (the
        guard makes way for them), and a way round the house for them is metres driven for nothing."""
        shorter = new.length < 0.9 * out.distance_left
        detour = new.length > DETOUR_FACTOR * out.distance_left + DETOUR_SLACK_M
        if detour and not detours:
            return path
        if out.blocked or (out.obstacle_distance < 1.0 and not detour) or shorter:
            if detour:
                log.info("re-planned round: %.1f m instead of the %.1f m left (the path is blocked)", new.length,
                         out.distance_left)
            self._path, self._progress = new, 0
            self.metrics.replans += 1
            self._state["replans"] = self._state.get("replans", 0) + 1
            return new
        return path

    # ------------------------------------------------------------------ people

    def _movers(self, now: float) -> list[Any]:
        """The people to make way for (none once this goal's give-way budget is spent)."""
        if self._yield_off:
            return []
        movers = [t for t in self.tracker.movers(now) if self._ignore_movers.get(t.id, -math.inf) < now]
        if not movers:
            return movers
        movers = within_walls(movers, self.costmap.wall_distance, self.yield_params)
        est = self.bus.pose.latest
        return self.tracker.turns.apply(movers, (est.pose.x, est.pose.y)) if est is not None else movers

    def _person_in_the_way(self, pose: Pose2D, now: float) -> bool:
        """Is one of the tracker's people (walking, or paused a moment ago) just in front of the robot?

        The tracker's, not ``_movers``': once a goal's give-way budget is spent it no longer makes way
        for people, but one standing in front of it is still someone to wait for, not a wall.
        """
        c = self.ctrl_params
        reach = c.robot_radius + c.stop_distance + 0.45  # (to the centre of a body ~0.4 m across, with slack)
        for t in self.tracker.movers(now):
            dx, dy = t.x - pose.x, t.y - pose.y
            if math.hypot(dx, dy) <= reach and abs(wrap_angle(math.atan2(dy, dx) - pose.theta)) <= math.radians(PERSON_AHEAD_DEG):
                return True
        return False

    async def _guard(self) -> None:
        """While a goal runs but the robot is not following a path (planning, turning, looking, verifying,
        recovering), step aside if someone is about to walk into it where it stands."""
        rate = Rate(self.clock, 10.0)
        while True:
            await rate.sleep()
            if self._in_give_way or self._driving:
                continue
            now = self.clock.now()
            movers = self._movers(now)
            est = self.bus.pose.latest
            if not movers or est is None or est.state == "lost":
                continue
            decision, _ = yield_decision(est.pose, np.zeros((0, 2)), movers, now, self.yield_params)
            if decision != "evade":
                continue
            self._guard_active = True
            try:
                if await self._give_way(np.zeros((0, 2)), decision, standing=True, guard=True):
                    self._displaced += 1
            except NavFailure:
                pass
            finally:
                self._guard_active = False

    async def _give_way(self, path_points: np.ndarray, first: str, standing: bool = False, guard: bool = False) -> bool:
        """Wait, or step aside, until no moving person's predicted walk meets the robot's way.

        ``standing``: the robot is turning or looking on the spot, so only a person who would walk
        into it matters. Returns whether the robot moved (its path must be re-planned). Gives up
        after GIVE_WAY_S (someone standing in the way is then an ordinary obstacle: re-plan round).
        """
        self.metrics.give_way += 1
        self._state["give_way"] = self._state.get("give_way", 0) + 1
        rate = Rate(self.clock, self.cfg.navigation.controller_hz)
        t0 = self.clock.now()
        before = self._state.get("reason")
        if before in (STEP_ASIDE_REASON, WAIT_REASON):
            # a give-way inside another (the drive loop's while the guard's runs): what is restored when
            # both are over is what was there before either, not the outer one's "stepping aside"
            before = self._reason_before_give_way
        else:
            self._reason_before_give_way = before
        moved = False
        target: tuple[float, float] | None = None
        decision = first
        log.info("giving way (%s)", first)
        clear_since: float | None = None
        self._in_give_way = True
        try:
            while True:
                t0 += await self._wait_out_fault(rate)
                now = self.clock.now()
                pose = self._pose()
                movers = self._movers(now)
                ahead = np.zeros((0, 2)) if standing else path_points[self._progress :]
                extra = 0.1 if decision == "evade" else 0.0
                decision, _ = yield_decision(pose, ahead, movers, now, self.yield_params, extra=extra)
                if standing and decision == "wait":
                    decision = "go"
                elif not standing and decision != "go" and movers:
                    # what the drive loop asks before it makes way: would driving on keep clear of
                    # everyone? Then the way is clear, though they walked where the robot stands (the
                    # lane memory above): someone who has gone by and walks on ahead kept the robot
                    # stepping from one place beside the wall to the next behind them for up to 20 s
                    on, _ = yield_decision(pose, ahead, movers, now, self.yield_params, extra=extra, memory=False, driving=True)
                    decision = "go" if on == "go" else decision
                # the way must stay clear for a second before the robot goes on: a track flickers
                # (a turn, an occlusion) and going on just to stop again is what gets it walked into
                if decision == "go" and target is not None and math.hypot(target[0] - pose.x, target[1] - pose.y) > 0.03:
                    decision = "evade"  # half way to the refuge: get there first (the track may only be hidden)
                if decision == "go":
                    clear_since = now if clear_since is None else clear_since
                    if now - clear_since >= 1.0:
                        break
                else:
                    clear_since = None
                if now - t0 > GIVE_WAY_S:  # (the guard's own waits end here too)
                    for t in movers:
                        self._ignore_movers[t.id] = now + 10.0
                    break
                if self._give_way_spent + (now - t0) > self.cfg.navigation.give_way_budget_s:
                    break  # this goal's patience is spent (finally below switches making way off)
                if decision == "evade":
                    reason = STEP_ASIDE_REASON
                elif decision == "wait":
                    reason = WAIT_REASON
                else:
                    reason = self._state.get("reason")
                if self._state.get("reason") != reason:
                    self._state["reason"] = reason
                    self._publish()
                twist = Twist()
                if decision == "evade" and movers:
                    # no place left that is safe in time: keep going where it was going, if anywhere
                    chosen = await self._refuge(pose, movers, now, target, ahead)
                    if chosen is not None and (target is None or math.dist(chosen, target) > 0.05):
                        log.info("stepping aside from (%.2f, %.2f) to (%.2f, %.2f) for %s", pose.x, pose.y, *chosen,
                                 ", ".join(f"track {t.id} at ({t.x:.2f}, {t.y:.2f}) walking ({t.vx:.2f}, {t.vy:.2f})" for t in movers))
                    target = chosen or target
                if target is not None:
                    # once chosen, the refuge is where it goes, even if the next prediction says the person
                    # will only cross in front (a flicker in their velocity must not leave it in the lane)
                    twist = self._toward(pose, target)
                    moved = moved or twist.linear != 0.0
                self._send(twist, guard)
                await rate.sleep()
        finally:
            self._in_give_way = False
            self._send(Twist(), guard)
            self._give_way_spent += self.clock.now() - t0  # (t0 moved on past device-fault pauses)
            if not self._yield_off and self._give_way_spent > self.cfg.navigation.give_way_budget_s:
                self._yield_off = True
                log.info("people kept the robot giving way for %.0f s: for the rest of this goal it drives on, "
                         "stopping for them as for any obstacle", self._give_way_spent)
            if self._state.get("state") not in FINAL:  # the goal may have ended meanwhile, with its own reason
                self._state["reason"] = before
        return moved

    async def _refuge(self, pose: Pose2D, movers: list[Any], now: float, prefer: tuple[float, float] | None,
                      path_ahead: np.ndarray | None = None) -> tuple[float, float] | None:
        """Where to stand aside to (see people.refuge), or None if nowhere near will do.

        Free space is judged on the raw scan points, not the costmap: beside a corridor wall the
        room to spare is a few centimetres, less than the costmap's 5 cm cells and safety margin.
        The returns and the people are gathered here; the search (~20 ms of numpy, every control cycle
        while stepping aside) runs in a thread, so that the event loop — the simulator, the lidar, the
        API — does not wait for it.
        """
        snap = self._last_snap
        scan = self.bus.scan.latest
        if snap is None or scan is None:
            return None
        pts, _, _ = self._scan_points(scan, pose, max_range=2.5)
        pts = np.concatenate([pts, self._hidden(pose, scan.range_min, frame="map")])
        # copies: the tracker updates its tracks in place as scans arrive
        movers = [dataclasses.replace(t, trail=list(t.trail)) for t in movers]
        return await asyncio.to_thread(self._refuge_among, snap, pts, pose, movers, now, prefer, path_ahead)

    def _refuge_among(self, snap: CostSnapshot, pts: np.ndarray, pose: Pose2D, movers: list[Any], now: float,
                      prefer: tuple[float, float] | None, path_ahead: np.ndarray | None) -> tuple[float, float] | None:
        """``_refuge``'s search, given the map snapshot and the returns (map frame)."""
        geo = snap.geometry
        body = self.ctrl_params.robot_radius + 0.012
        coarse = self.ctrl_params.robot_radius - 0.5 * geo.resolution
        # ~1800 places and 11 points on the way to each: every one against every return took 130 ms a call
        # (p50, house corridor). A 1 cm distance grid of the returns around the robot answers all but the
        # places within its rounding (1.5 cm) of the body's edge, and a k-d tree of the returns those exactly.
        tree = cKDTree(pts) if len(pts) else None
        near = _ReturnDistance(pts, pose.x, pose.y, half=1.6) if len(pts) else None

        def free(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
            rc = geo.cells(np.stack([xs, ys], axis=1))
            inside = (rc[:, 0] >= 0) & (rc[:, 0] < geo.height) & (rc[:, 1] >= 0) & (rc[:, 1] < geo.width)
            out = np.zeros(len(xs), bool)
            rr, cc = rc[inside, 0], rc[inside, 1]
            out[inside] = snap.clearance[rr, cc] >= coarse  # the map (and what the lidar cannot see now)
            if tree is not None and near is not None and out.any():
                i = np.nonzero(out)[0]
                d = near.at(xs[i], ys[i])  # NaN: outside the grid
                unsure = ~(np.abs(d - body) > near.error)  # (NaN included)
                out[i] = d >= body
                if unsure.any():
                    j = i[unsure]
                    # inf where no return lies within the body
                    dj, _ = tree.query(np.stack([xs[j], ys[j]], axis=1), k=1, distance_upper_bound=body)
                    out[j] = ~np.isfinite(dj)
            return out

        def straight(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
            # the way there is a straight line (a turn, then a short drive): every point on it must be free
            # (checked every twelfth of the way: at a quarter, a half and three quarters a door jamb's
            # end could pass between two checks 12 cm apart, inside the body)
            d = np.hypot(xs - pose.x, ys - pose.y)
            good = np.ones(len(xs), bool)
            for k in np.linspace(0.0, 1.0, 13)[1:-1]:
                good &= free(pose.x + k * (xs - pose.x), pose.y + k * (ys - pose.y))
            return np.where(good, d, np.inf)

        return refuge(pose, movers, now, free, straight, self.yield_params, prefer=prefer, path_ahead=path_ahead)

    def _toward(self, pose: Pose2D, target: tuple[float, float]) -> Twist:
        """One step of a turn-then-drive to ``target`` (stepping aside), stopping for anything in front."""
        dx, dy = target[0] - pose.x, target[1] - pose.y
        dist = math.hypot(dx, dy)
        if dist < 0.03:
            return Twist()
        err = wrap_angle(math.atan2(dy, dx) - pose.theta)
        cp = self.ctrl_params
        w = math.copysign(min(cp.max_angular, max(0.6, 2.5 * abs(err))), err)
        if abs(err) > 0.8:
            return Twist(0.0, w)
        scan = self.bus.scan.latest
        # in the robot's frame now (it has turned since the scan, maybe by a tenth of a radian)
        pts = self._scan_points(scan, pose, max_range=1.0, seen_from=pose)[0] if scan is not None else np.zeros((0, 2))
        if scan is not None:
            pts = np.concatenate([pts, self._hidden(pose, scan.range_min)])
        # the refuge is free and usually beside a wall: stop only if the body, a little on (3 cm, and what one
        # more control cycle at this speed covers) along its heading or along the way to the target (the arc
        # it drives lies between the two, and swings its side into a door jamb's end beside it), would touch
        # a return or what the blind zone holds (the front-gap band alone misses a box corner by the wheels)
        odom = self.bus.odom.latest
        ahead = 0.03 + (abs(odom.twist.linear) if odom is not None else 0.0) / self.cfg.navigation.controller_hz
        there = ahead * np.array([[1.0, 0.0], [math.cos(err), math.sin(err)]])
        if len(pts) and (np.hypot(pts[None, :, 0] - there[:, None, 0], pts[None, :, 1] - there[:, None, 1]).min() < cp.robot_radius + 0.005
                         or self.controller.front_gap(pts) < 0.02):
            return Twist(0.0, w if abs(err) > 0.05 else 0.0)
        # drive while still turning (every second counts); the arc ends on the target
        return Twist(min(cp.max_linear, max(0.05, 1.5 * dist)) * math.cos(err), w if abs(err) > 0.05 else 2.0 * err)

    def costmap_clearance(self, pose: Pose2D) -> float:
        """Clearance at the robot from the last planning snapshot (slows the robot beside walls)."""
        snap = self._last_snap
        return math.inf if snap is None else snap.clearance_at(pose.x, pose.y)

    async def _plan_or_recover(self, goal: Pose2D, recoveries: int, max_rec: int) -> Path:
        while True:
            try:
                return await self._plan(goal)
            except PlanningError as e:
                if (e.goal_blocked and max_rec > 0 and self._planned_goal is not None
                        and math.dist(self._planned_goal, (goal.x, goal.y)) < 0.01):
                    # it had a path a moment ago: whatever stands on it now (a person who stopped there)
                    # is likely to move, and turning, backing up or clearing the live layer does not help.
                    # (Not for goals allowed no recoveries: a frontier someone stands on is swapped for another.)
                    path = await self._wait_for_goal(goal, str(e))
                    if path is not None:
                        return path
                    self._planned_goal = None  # waited long enough: recover as for any other blocked goal
                    continue
                if recoveries >= max_rec:
                    raise (GoalBlocked if e.goal_blocked else NavFailure)(f"no path: {e}") from None
                recoveries += 1
                self.metrics.recoveries += 1
                self._state["recoveries"] = self._state.get("recoveries", 0) + 1
                await self._recover(recoveries, str(e))

    async def _wait_for_goal(self, goal: Pose2D, why: str) -> Path | None:
        """Stand still (the guard still steps aside for people) up to navigation.goal_taken_wait_s for
        the goal to come free; the path once it does, else None."""
        self._set("recovering", reason=f"waiting for the goal to come free: {why}")
        self._send(Twist())
        log.info("waiting up to %.0f s: %s", self.cfg.navigation.goal_taken_wait_s, why)
        t_end = self.clock.now() + self.cfg.navigation.goal_taken_wait_s
        driving, self._driving = self._driving, False
        try:
            while self.clock.now() < t_end:
                await self.clock.sleep(0.5)
                try:
                    return await self._plan(goal)
                except PlanningError as e:
                    if not e.goal_blocked:
                        return None  # a different problem now: the usual recoveries deal with it
            return None
        finally:
            self._driving = driving

    async def _recover(self, attempt: int, why: str) -> None:
        """Clear the live layer; then rotate to look around; back up; wait for people to pass."""
        self._set("recovering", reason=why)
        self._send(Twist())
        kind = ("clear", "rotate", "backup", "wait")[(attempt - 1) % 4]
        log.info("recovery %d (%s): %s", attempt, kind, why)
        if kind == "clear":
            self.costmap.clear_live()
            await self.clock.sleep(1.0)
        elif kind == "rotate":
            self.costmap.clear_live()
            p = self._pose()
            for k in range(1, 5):
                await self._rotate_to(wrap_angle(p.theta + k * math.pi / 2))
        elif kind == "backup":
            await self._back_up(0.15)
        else:
            await self.clock.sleep(3.0)
        self._state["state"] = "planning"

    async def _rotate_to(self, theta: float, timeout: float = 8.0, tolerance: float = math.radians(4.0), max_w: float | None = None) -> None:
        rate = Rate(self.clock, self.cfg.navigation.controller_hz)
        t_end = self.clock.now() + timeout
        while self.clock.now() < t_end:
            t_end += await self._wait_out_fault(rate)
            err = wrap_angle(theta - self._pose().theta)
            if abs(err) < tolerance:
                break
            now = self.clock.now()
            if movers := self._movers(now):
                decision, _ = yield_decision(self._pose(), np.zeros((0, 2)), movers, now, self.yield_params)
                if decision == "evade":
                    # turning on the spot in someone's way: step aside first (the turn continues after)
                    t0 = self.clock.now()
                    if await self._give_way(np.zeros((0, 2)), decision, standing=True):
                        self._displaced += 1  # whatever it was turning to face, it faces from elsewhere now
                    t_end += self.clock.now() - t0
                    continue
            w = math.copysign(max(0.2, min(max_w or self.ctrl_params.max_angular, 2.0 * abs(err))), err)
            self._send(Twist(0.0, w))
            await rate.sleep()
        self._send(Twist())

    async def _back_up(self, distance: float) -> None:
        rate = Rate(self.clock, self.cfg.navigation.controller_hz)
        p0 = self._pose()
        t_end = self.clock.now() + 5.0
        while self.clock.now() < t_end:
            t_end += await self._wait_out_fault(rate)
            p = self._pose()
            if math.hypot(p.x - p0.x, p.y - p0.y) >= distance:
                break
            pts = self._close_points(self.bus.scan.latest, p)
            if self.controller.front_gap(pts, direction=-1.0) < self.ctrl_params.stop_distance:
                break  # never back into something
            self._send(Twist(-0.06, 0.0))
            await rate.sleep()
        self._send(Twist())

    # ------------------------------------------------------------------ exploration

    async def _spin(self) -> None:
        """Turn once on the spot, slowly enough for the detector to see each direction."""
        p = self._pose()
        for k in range(1, 7):
            # slowly: a camera frame taken mid-turn is blurred and placed with a stale heading
            await self._rotate_to(wrap_angle(p.theta + k * math.pi / 3), max_w=0.8)
            await self.clock.sleep(0.4)

    def _found(self, cls: str | None) -> str | None:
        return self._best_of_class(cls) if cls is not None else None

    async def _explore(self, cls: str | None) -> str | None:
        """Frontier exploration; with ``cls``, stop as soon as the object map has one."""
        state = "searching" if cls else "exploring"
        self._blacklist = []
        if cls is not None:
            self.costmap.forget_viewed()  # a search looks everywhere again: things get moved
        self._set(state, reason=self._state.get("reason"))
        p = self._pose()
        self._looked_from = [(p.x, p.y)]  # where it has looked around (viewpoints keep away: _choose_viewpoint)
        await self._until_found(self._spin(), cls)
        if (f := self._found(cls)) is not None:
            return f
        viewpoints = 0
        stuck: list[tuple[float, float, str]] = []  # goals given up in a row without the robot getting going
        unstuck = 0  # recoveries this exploration made for that
        for _ in range(60):
            snap = await self._snapshot()
            pose = self._pose()
            goal = await asyncio.to_thread(self._choose_frontier, snap, (pose.x, pose.y))
            kind = "frontier"
            if goal is None and viewpoints < 8:
                # the map is complete but the camera has not looked everywhere: go and look around
                # (a bounded number of times: some floor is hidden from every reachable spot)
                goal = await asyncio.to_thread(self._choose_viewpoint, snap, (pose.x, pose.y))
                kind = "viewpoint"
                viewpoints += 1
            if goal is None:
                return None
            log.info("%s: to the %s at (%.2f, %.2f)", state, kind, goal[0], goal[1])
            self._state["goal"] = {"x": goal[0], "y": goal[1], "theta": None}
            self._known_only = True
            # nor is one the robot keeps driving towards without getting there: a house search chased a
            # frontier 3.4 m away for four minutes (36 m), each plan through unmapped floor ending at a wall
            # and the next trying another way round; past a few times the way there it is given up
            budget = FRONTIER_BUDGET_FACTOR * goal[2] + FRONTIER_BUDGET_SLACK_M  # (goal[2]: the way there)
            start = self._pose()
            blocked: PathBlocked | None = None
            try:
                # a frontier or viewpoint that turns out to be blocked is not worth recoveries: pick another
                await self._until_found(self._drive_to(Pose2D(goal[0], goal[1], 0.0), None, max_recoveries=0), cls,
                                        budget_m=budget)
            except NavFailure as e:
                blocked = e if isinstance(e, PathBlocked) else None
                log.info("frontier (%.2f, %.2f) unreachable: %s", goal[0], goal[1], e)
            finally:
                self._known_only = False
            self._blacklist.append((goal[0], goal[1]))  # reached or not, do not pick the same spot again
            here = self._pose()
            moved = math.hypot(here.x - start.x, here.y - start.y)
            if blocked is not None and moved < STUCK_M:
                stuck.append((goal[0], goal[1], kind))
            else:
                stuck = []
                unstuck = 0 if moved >= self.cfg.navigation.recovery_reset_m else unstuck
            if len(stuck) >= 2:
                # two goals in a row with a path to them, and the robot could not set off towards either:
                # what holds it is where it stands, not where they are. A house exploration, wedged between
                # a shelf and a can, gave up fourteen frontiers in 20 s this way and reported the house
                # explored (a sixth of it was not); the recoveries a goal is allowed free it
                unstuck += 1
                if unstuck > self.cfg.navigation.max_recoveries:
                    raise NavFailure(f"stuck at ({here.x:.2f}, {here.y:.2f}): {blocked}, and "
                                     f"{self.cfg.navigation.max_recoveries} recoveries did not free the robot")
                await self._recover(unstuck, f"stuck while {state}: {blocked}")
                tried = {(x, y) for x, y, _ in stuck}  # they were never really tried
                self._blacklist = [b for b in self._blacklist if b not in tried]
                viewpoints -= sum(k == "viewpoint" for _, _, k in stuck)
                stuck = []
            if (f := self._found(cls)) is not None:
                return f
            self._set(state)
            here = self._pose()
            if all(math.hypot(here.x - x, here.y - y) > SPIN_AGAIN_M for x, y in self._looked_from):
                # (a drive cut short by people, or a frontier next to the last one, leaves the robot
                # where it already looked around: another 12 s turn there shows the camera nothing new)
                self._looked_from.append((here.x, here.y))
                await self._until_found(self._spin(), cls)
            if (f := self._found(cls)) is not None:
                return f
        return None

    async def _until_found(self, motion: Coroutine[Any, Any, Any], cls: str | None, budget_m: float | None = None) -> None:
        """Run a motion (a spin, a drive) until it ends or the detector sees ``cls``; then stop.

        ``budget_m``: give the motion up (NavFailure) once the robot has driven this far during it.
        """
        task = asyncio.create_task(motion)
        last = self._pose()
        driven = 0.0
        try:
            while not task.done():
                if budget_m is not None:
                    here = self._pose()
                    driven += math.hypot(here.x - last.x, here.y - last.y)
                    last = here
                if self._found(cls) is not None or (budget_m is not None and driven > budget_m):
                    task.cancel()
                    break
                await asyncio.sleep(0.02)
            try:
                await task
            except asyncio.CancelledError:
                pass
        finally:
            task.cancel()
            self._send(Twist())
        if budget_m is not None and driven > budget_m:
            raise NavFailure(f"given up after {driven:.1f} m of driving towards it")

    def _choose_viewpoint(self, snap: CostSnapshot, start: tuple[float, float]) -> tuple[float, float, float] | None:
        """The nearest reachable spot from which a look around would see floor (≥ 0.5 m²) or faces of
        walls and boxes (≥ 0.5 m of them: an outlet is on a wall) that no camera frame has covered yet;
        (x, y, the path length there)."""
        geo = snap.geometry
        if snap.viewed is None:
            return None
        face = snap.obstacle & ndimage.binary_dilation(snap.free_known, iterations=1)
        k = int(2 * self.costmap.view_range * 0.7 / geo.resolution) | 1
        area = (k * geo.resolution) ** 2
        floor = ndimage.uniform_filter((snap.free_known & ~snap.viewed).astype(np.float32), size=k, mode="constant") * area
        faces = ndimage.uniform_filter((face & ~snap.viewed).astype(np.float32), size=k, mode="constant") * area / geo.resolution  # m of face
        gain = floor + faces
        ok = np.isfinite(snap.cost) & (snap.clearance >= self.costmap.inscribed + 0.1) & ((floor >= 0.5) | (faces >= 0.5))
        step = max(1, int(0.4 / geo.resolution))
        lattice = np.zeros_like(ok)
        lattice[::step, ::step] = True
        rr, cc = np.nonzero(ok & lattice)
        if not len(rr):
            return None
        reach = self.planner.reach(snap, start)
        dist = np.array([reach.at(r, c) for r, c in zip(rr, cc)])
        score = dist - 0.5 * gain[rr, cc]
        for i in np.argsort(score):
            if not math.isfinite(dist[i]):
                break
            x, y = geo.cell_to_world(rr[i], cc[i])
            if any(math.hypot(x - bx, y - by) < 0.5 for bx, by in self._blacklist):
                continue
            if any(math.hypot(x - lx, y - ly) < VIEWPOINT_SPACING_M for lx, ly in self._looked_from):
                # what is unseen near where it already looked round is mostly hidden from there (behind
                # furniture, beyond the camera's range): a house exploration spent all 8 viewpoints 0.4–0.8 m
                # apart in the corridor and found 3 of the 6 objects
                continue
            return x, y, float(dist[i])
        return None

    def _choose_frontier(self, snap: CostSnapshot, start: tuple[float, float]) -> tuple[float, float, float] | None:
        """The nearest reachable frontier: known free cells beside unknown ones, in clusters of ≥ 0.3 m;
        (x, y, the path length there)."""
        geo = snap.geometry
        known = _mapped(snap)
        free = known & ~ndimage.binary_dilation(snap.obstacle, iterations=1)
        unknown = ~known
        frontier = free & ndimage.binary_dilation(unknown, structure=np.ones((3, 3), bool))
        frontier &= np.isfinite(snap.cost) & (snap.clearance >= self.costmap.inscribed + 0.05)
        labels, count = ndimage.label(frontier, structure=np.ones((3, 3), bool))
        if count == 0:
            return None
        sizes = ndimage.sum(frontier, labels, index=np.arange(1, count + 1))
        # by the way through mapped floor (see _through_known)
        best = self._nearest_frontier(_through_known(snap, start, known), start, labels, sizes)
        if best is None:
            # only if that reaches none, across unknown floor too — but a short stretch of it (a doorway whose
            # floor no scan has covered), not metres: free cells outside the house (a strip of rays placed a
            # few cm off beyond its south wall) sent a search round the outside of the house through unknown,
            # for 98 s, to be blocked at a wall
            hop = _unknown_on_the_way(snap, start, known)
            best = self._nearest_frontier(snap, start, np.where(hop <= UNKNOWN_HOP_M, labels, 0), sizes)
        return best

    def _nearest_frontier(self, snap: CostSnapshot, start: tuple[float, float], labels: np.ndarray,
                          sizes: np.ndarray) -> tuple[float, float, float] | None:
        """The frontier (of the clusters ``labels``, ``sizes`` cells each) cheapest to reach on ``snap``."""
        geo = snap.geometry
        dist = self.planner.reach(snap, start).grid(labels.shape)
        best, best_score = None, math.inf
        min_cells = max(3, int(0.3 / geo.resolution))
        for lab in range(1, len(sizes) + 1):
            if sizes[lab - 1] < min_cells:
                continue
            rr, cc = np.nonzero(labels == lab)
            if not len(rr):
                continue  # (left out by the caller)
            dd = dist[rr, cc]
            i = int(np.argmin(dd))
            if not math.isfinite(dd[i]):
                continue
            x, y = geo.cell_to_world(rr[i], cc[i])
            if any(math.hypot(x - bx, y - by) < 0.5 for bx, by in self._blacklist):
                continue
            if math.hypot(x - start[0], y - start[1]) < 0.3:
                continue  # standing on it and it is still a frontier: the lidar cannot see there
            score = dd[i] - 0.02 * sizes[lab - 1]
            if score < best_score:
                best, best_score = (x, y, float(dd[i])), score
        return best


class _ReturnDistance:
    """Distance from points near (x, y) to the nearest of ``pts`` (map frame), from a ``res`` grid ``half`` m
    either side, off by at most ``error`` (each point and each return rounded to its cell's centre); NaN
    for points within ``margin`` of the grid's edge, where a return just beyond it may be nearer."""

    def __init__(self, pts: np.ndarray, x: float, y: float, half: float, res: float = 0.01, margin: float = 0.2) -> None:
        self.res, self.x0, self.y0 = res, x - half, y - half
        self.n = int(round(2 * half / res)) + 1
        self.error = res * math.sqrt(2.0)
        self.edge = int(math.ceil(margin / res))
        img = np.ones((self.n, self.n), np.uint8)
        ij = np.floor((pts - [self.x0, self.y0]) / res).astype(np.intp)
        ok = (ij >= 0).all(axis=1) & (ij < self.n).all(axis=1)
        img[ij[ok, 1], ij[ok, 0]] = 0
        self.dist = cv2.distanceTransform(img, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res if ok.any() else None

    def at(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        i = np.floor((ys - self.y0) / self.res).astype(np.intp)
        j = np.floor((xs - self.x0) / self.res).astype(np.intp)
        lo, hi = self.edge, self.n - self.edge
        inside = (i >= lo) & (i < hi) & (j >= lo) & (j < hi)
        out = np.full(len(xs), np.nan)
        if self.dist is not None:
            out[inside] = self.dist[i[inside], j[inside]]
        return out
