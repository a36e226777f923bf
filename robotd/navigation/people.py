"""Things that move (people), tracked from consecutive lidar scans, and what the robot should do about them.

People walk faster than the robot (0.4–0.5 m/s against 0.18 m/s) and do not
look where they go, so stopping when something is *in front* is not enough: a
robot that stops in someone's way is walked into. ``MotionTracker`` splits each
scan into small clusters of returns (walls are long, a person is ~0.4 m wide),
follows their centres in the ``map`` frame from scan to scan and keeps the ones
whose velocity is steadily well above what viewpoint changes fake for a static
box. ``yield_decision`` predicts each mover straight on for a few seconds
against the robot's own path and says whether to go on, wait where it stands
(the person passes in front), or step aside first (the person would walk into
the robot even if it stopped); ``refuge`` picks the place to step aside to.

All of it is a few small numpy arrays per scan (< 1 ms), so it runs on the loop.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from robotd.messages import Pose2D

log = logging.getLogger("robotd.navigation")


@dataclass
class Track:
    id: int
    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    stamp: float = 0.0
    hits: int = 1
    moving_since: float | None = None  # when it was first seen moving
    x0: float = math.nan  # where it was first seen
    y0: float = math.nan
    moved_at: float = -math.inf  # when it was last seen moving
    width: float = 0.0
    flat: int = 0  # sightings whose returns lay on a straight line (a piece of wall, not a body)
    # how far they can walk on straight before a wall: people do not walk through walls, and a prediction
    # that does has the robot in the corridor making way for someone pacing the room beyond its wall
    # (``within_walls`` sets it from the map)
    ahead: float = math.inf
    # how far they walk on before turning round where people were seen to turn round before (``TurnMemory``):
    # past it the prediction walks them back the way they came
    turn_at: float = math.inf
    # (stamp, x, y) of its sightings over the last ``trail_s``: the lane it actually walked (after a turn,
    # the current velocity drawn backwards is not where they came from)
    trail: list[tuple[float, float, float]] = field(default_factory=list, repr=False)

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)

    def at(self, t: float) -> tuple[float, float]:
        """Predicted centre ``t`` s after its last sighting (straight on at its current velocity)."""
        return self.x + self.vx * t, self.y + self.vy * t


@dataclass
class TrackerParams:
    gap: float = 0.12  # m between neighbouring returns that splits a cluster (plus 3 % of the range)
    max_width: float = 0.8  # clusters wider than this are scenery (walls), never a person
    gate: float = 0.45  # m: how far a cluster may be from a track's prediction to continue it
    min_speed: float = 0.2  # m/s: slower is a static thing whose visible side shifts with the viewpoint
    min_hits: int = 3
    min_travel: float = 0.25  # m from where it was first seen: a sliding glimpse of a wall does not get far
    alpha: float = 0.35  # velocity smoothing per scan
    forget_s: float = 1.0  # a track not seen for this long is dropped
    forget_mover_s: float = 2.5  # … unless it was moving: it is predicted on meanwhile (occluded, or the robot turned)
    remember_moving_s: float = 4.0  # a person who stops is still a person for this long
    max_range: float = 3.5
    trail_s: float = 4.0  # how much of each track's own path it keeps (what the yield decisions' lane memory reads)


@dataclass
class TurnParams:
    leg: float = 0.5  # m walked to a place and back from it, straight, that makes it a place they turned round
    merge: float = 0.4  # m: turns this close together (the same way) are one place
    gate: float = 0.35  # m across a person's way: a place this near it is on it
    align: float = 0.8  # cosine between a person's heading and a place's approach for the place to apply
    passed: float = 0.25  # m walked on past a place without turning: it no longer holds
    memory_s: float = 120.0  # a place not turned at again for this long is forgotten
    min_turns: int = 2  # turns seen there (a few seconds apart) before it is trusted: once may be chance
    apart_s: float = 5.0  # turns at one place closer together in time than this are one turn
    trust: float = 1.2  # m: a place this close to the robot is not trusted (a wrong guess there leaves no time)


@dataclass
class Turn:
    x: float
    y: float
    ux: float  # the direction they walked towards it (unit)
    uy: float
    stamp: float  # the last turn seen there
    turns: int = 1


class TurnMemory:
    """Places where people were seen to turn round, in the map frame.

    People indoors pace: along a corridor and back, between a counter and a window. Predicted straight
    on, someone walking towards the end of their lane walks on into a robot standing beyond it, so the
    robot stepped aside for people who were about to turn back (house runs: a third of the metres
    driven stepping aside, by the people's true walks). A place someone turned round at twice, a few
    seconds apart, is where someone walking towards it the same way is predicted to turn round again —
    and to walk back, which is also what a robot standing in the lane behind them has to expect. One
    seen walking on through it removes it at once; and near the robot none counts, because if the guess
    is wrong there is no time left to step aside.
    """

    def __init__(self, params: TurnParams | None = None) -> None:
        self.p = params or TurnParams()
        self.places: list[Turn] = []

    def reset(self) -> None:
        self.places = []

    def observe(self, tracks: list[Track], stamp: float, moving: Callable[[Track], bool]) -> None:
        """Look for turns in the trails of the ``moving`` tracks; drop places someone walked on through."""
        p = self.p
        self.places = [c for c in self.places if stamp - c.stamp <= p.memory_s]
        for t in tracks:
            if not moving(t) or len(t.trail) < 4:
                continue
            h = np.asarray(t.trail)[:, 1:]
            self._passed(t, h)
            # a turn: the trail went out to a point and came back from it, both legs straight-ish
            first, last = h[0], h[-1]
            out = h - first
            reach = np.hypot(out[:, 0], out[:, 1])
            i = int(np.argmax(reach))
            if reach[i] < p.leg or i == len(h) - 1:
                continue
            u = out[i] / reach[i]
            back = last - h[i]
            nb = math.hypot(*back)
            if nb < p.leg or float(back @ u) > -p.align * nb:
                continue
            self._add(float(h[i, 0]), float(h[i, 1]), float(u[0]), float(u[1]), float(t.trail[i][0]))

    def _passed(self, t: Track, h: np.ndarray) -> None:
        if t.speed < 1e-6:
            return
        d = np.array([t.vx, t.vy]) / t.speed
        keep = []
        for c in self.places:
            u = np.array([c.ux, c.uy])
            w = h - [c.x, c.y]
            along, across = w @ u, np.abs(w[:, 0] * u[1] - w[:, 1] * u[0])
            walked_through = (float(d @ u) >= self.p.align and along[-1] > self.p.passed and across[-1] <= self.p.gate
                              and bool((along < 0).any()))
            keep.append(not walked_through)
            if walked_through and c.turns >= self.p.min_turns:
                log.info("people no longer turn round at (%.2f, %.2f): track %d walked on through", c.x, c.y, t.id)
        self.places = [c for c, k in zip(self.places, keep) if k]

    def _add(self, x: float, y: float, ux: float, uy: float, stamp: float) -> None:
        p = self.p
        for c in self.places:
            if math.hypot(c.x - x, c.y - y) <= p.merge and c.ux * ux + c.uy * uy >= p.align:
                if stamp - c.stamp >= p.apart_s:
                    c.turns += 1
                    if c.turns == p.min_turns:
                        log.info("people turn round at (%.2f, %.2f) walking (%.2f, %.2f): seen %d times",
                                 x, y, ux, uy, c.turns)
                if stamp >= c.stamp:
                    c.x, c.y, c.ux, c.uy, c.stamp = x, y, ux, uy, stamp
                return
        self.places.append(Turn(x, y, ux, uy, stamp))

    def apply(self, movers: list[Track], robot: tuple[float, float]) -> list[Track]:
        """Copies of ``movers`` with ``turn_at`` set where their way meets a trusted place they would turn at."""
        p = self.p
        trusted = [c for c in self.places if c.turns >= p.min_turns and math.hypot(c.x - robot[0], c.y - robot[1]) >= p.trust]
        if not trusted:
            return list(movers)
        out = []
        for t in movers:
            best = math.inf
            if t.speed > 1e-6:
                dx, dy = t.vx / t.speed, t.vy / t.speed
                for c in trusted:
                    if dx * c.ux + dy * c.uy < p.align:
                        continue
                    wx, wy = c.x - t.x, c.y - t.y
                    along, across = wx * dx + wy * dy, abs(wx * dy - wy * dx)
                    if 0.0 <= along < best and across <= p.gate:
                        best = along
            out.append(replace(t, turn_at=best) if best < math.inf else t)
        return out


class MotionTracker:
    def __init__(self, params: TrackerParams | None = None) -> None:
        self.p = params or TrackerParams()
        self.tracks: list[Track] = []
        self._next = 1
        self._stamp: float | None = None
        self._lost: list[Track] = []  # people whose tracks ended unseen (``take_lost``)
        self.turns = TurnMemory()  # where people turn round (fed by ``update``)

    def reset(self) -> None:
        self.tracks, self._stamp, self._lost = [], None, []
        self.turns.reset()

    def take_lost(self) -> list[Track]:
        """The people lost from sight since the last call (their tracks ended unseen), as last seen."""
        lost, self._lost = self._lost, []
        return lost

    @staticmethod
    def clusters(points: np.ndarray, ranges: np.ndarray, gap: float, max_width: float) -> list[tuple[float, float, float, bool]]:
        """(x, y, width, flat) of each run of neighbouring returns narrower than ``max_width``.

        ``points`` are in the scan's beam order (map frame), ``ranges`` their ranges from the sensor.
        ``flat``: the run is straight (a piece of wall between two door jambs, whose visible part
        slides along it as the robot drives and so looks like someone walking), where a body's
        near side bulges 5–10 cm towards the lidar.
        """
        n = len(points)
        if n == 0:
            return []
        step = np.hypot(*np.diff(points, axis=0).T) if n > 1 else np.zeros(0)
        split = np.nonzero(step > gap + 0.03 * ranges[1:])[0] + 1
        # a full turn starts and ends at the same bearing (straight ahead on many lidars): a thing
        # there would come out as two halves, so start the sequence at a real gap instead
        if len(split) and float(np.hypot(*(points[0] - points[-1]))) <= gap + 0.03 * ranges[0]:
            k = int(split[0])
            points, ranges = np.roll(points, -k, axis=0), np.roll(ranges, -k)
            split = split[1:] - k
        out = []
        for seg in np.split(np.arange(n), split):
            if len(seg) < 2:
                continue
            p = points[seg]
            width = float(np.hypot(*(p[-1] - p[0])))
            if width > max_width or np.ptp(p[:, 0]) > max_width or np.ptp(p[:, 1]) > max_width:
                continue
            out.append((float(p[:, 0].mean()), float(p[:, 1].mean()), width, _straight(p, width)))
        return out

    def update(self, pts_map: np.ndarray, ranges: np.ndarray, sensor: tuple[float, float], stamp: float) -> None:
        """One scan: ``pts_map`` (k, 2) returns in the map frame in beam order, ``ranges`` (k,)."""
        p = self.p
        keep = ranges <= p.max_range
        found = self.clusters(pts_map[keep], ranges[keep], p.gap, p.max_width)
        # the centre of a round thing (a person's legs and body) is behind the arc the lidar sees: the
        # mean of the arc's returns lies 0.41-0.57 of the arc's end-to-end width in front of it (beams at
        # even bearings on a circle, 0.5-3 m away), so it is pushed back by 0.45 of the width. A quarter
        # (until 2026-12-25) left the people the house's lidar tracked 6-12 cm nearer the robot than they
        # were, and a refuge beside a corridor wall, a few cm to spare, then looked too close to them
        cents = []
        for x, y, w, flat in found:
            dx, dy = x - sensor[0], y - sensor[1]
            d = math.hypot(dx, dy) or 1.0
            push = min(0.2, 0.45 * w)
            cents.append((x + push * dx / d, y + push * dy / d, w, flat))
        self._stamp = stamp
        used = [False] * len(cents)
        # greedy nearest-neighbour association, closest pairs first
        pairs = []
        for ti, t in enumerate(self.tracks):
            px, py = t.at(stamp - t.stamp)
            for ci, (cx, cy, _, _) in enumerate(cents):
                dd = math.hypot(cx - px, cy - py)
                if dd <= p.gate:
                    pairs.append((dd, ti, ci))
        pairs.sort()
        done_t: set[int] = set()
        for _, ti, ci in pairs:
            if ti in done_t or used[ci]:
                continue
            done_t.add(ti)
            used[ci] = True
            t = self.tracks[ti]
            cx, cy, w, flat = cents[ci]
            el = stamp - t.stamp
            if el > 1e-3:
                vx, vy = (cx - t.x) / el, (cy - t.y) / el
                a = p.alpha if t.hits > 1 else 1.0
                t.vx += a * (vx - t.vx)
                t.vy += a * (vy - t.vy)
            t.x, t.y, t.stamp, t.width = cx, cy, stamp, w
            t.trail.append((stamp, cx, cy))
            while stamp - t.trail[0][0] > p.trail_s + 1e-6:
                t.trail.pop(0)
            t.hits += 1
            t.flat += flat
            travelled = math.hypot(t.x - t.x0, t.y - t.y0)
            if t.hits >= p.min_hits and t.speed >= p.min_speed and travelled >= p.min_travel:
                if t.moving_since is None:
                    t.moving_since = stamp
                t.moved_at = stamp
            elif t.speed < 0.5 * p.min_speed:
                t.moving_since = None if stamp - t.moved_at > p.remember_moving_s else t.moving_since
        for ci, (cx, cy, w, flat) in enumerate(cents):
            if not used[ci]:
                self.tracks.append(Track(self._next, cx, cy, stamp=stamp, width=w, x0=cx, y0=cy, flat=int(flat),
                                         trail=[(stamp, cx, cy)]))
                self._next += 1
        keep = [stamp - t.stamp <= (p.forget_mover_s if t.moving_since is not None else p.forget_s) for t in self.tracks]
        self._lost += [t for t, k in zip(self.tracks, keep) if not k and t.moving_since is not None and self._body(t)]
        self.tracks = [t for t, k in zip(self.tracks, keep) if k]
        self.turns.observe(self.tracks, stamp, lambda t: self._body(t) and t.moving_since is not None and t.stamp == stamp)

    def people_seen(self, stamp: float) -> list[Track]:
        """The tracks seen in the scan of ``stamp`` that have moved at some time: people, walking or not
        (one turning round or waiting is no mover for a moment, but no wall either)."""
        return [t for t in self.tracks if t.stamp == stamp and t.moved_at > -math.inf and self._body(t)]

    def movers(self, now: float) -> list[Track]:
        """Tracks that are moving, or moved within ``remember_moving_s`` (a person who paused).

        Not a track seen straight in most of its sightings: a sliding piece of wall. Judged over the
        track, not per scan, because a person half hidden by a door jamb shows a straight sliver
        of themselves for a scan or two (dropping those scans' clusters lost real people).
        """
        p = self.p
        return [t for t in self.tracks if self._body(t) and now - t.moved_at <= p.remember_moving_s
                and now - t.stamp <= p.forget_mover_s]

    def _body(self, t: Track) -> bool:
        """Seen often enough to judge, and not straight in most sightings (a piece of wall)."""
        return t.hits >= self.p.min_hits and 2 * t.flat <= t.hits


def _straight(p: np.ndarray, width: float) -> bool:
    """The run of returns ``p`` lies on a line: its middle third within 2 cm of the chord on average."""
    if len(p) < 4 or width < 0.1:
        return False  # too few returns to tell
    u = (p[-1] - p[0]) / width
    mid = p[len(p) // 3: len(p) - len(p) // 3] - p[0]
    return float(np.abs(mid[:, 0] * u[1] - mid[:, 1] * u[0]).mean()) < 0.02


@dataclass
class YieldParams:
    robot_radius: float = 0.105
    # a walking person's footprint. Small margins on purpose: in a 1 m corridor with someone walking
    # its middle, 4-7 cm beside the wall is the only place a 0.21 m robot can let them by
    person_radius: float = 0.2
    horizon: float = 5.0  # s of prediction against the robot's way ahead
    stay_horizon: float = 9.0  # s of prediction against the robot standing still (stepping aside takes ~4 s)
    # where they walked in the last few seconds counts as where they may walk again: people pace up and
    # down and turn round, which a straight-on prediction never foresees, so a robot parked behind
    # someone in their lane is walked into on the way back
    lane_memory: float = 4.0
    pass_margin: float = 0.2  # m kept between the robot and a person it drives past
    stand_margin: float = 0.025  # m: a person predicted to pass a standing robot closer than this would touch it
    speed: float = 0.18  # the robot's cruising speed along its path (m/s)
    # a place to step aside to that leaves a passing person more room than touching plus this is preferred
    # at ``room_weight`` s of the way's cost per metre short of it: places that left just the bare margin
    # (people passed 0.32 m centre to centre, 1.5 cm from touching) made attentive people stop short and
    # turn back, and the robot then stepped aside again for their walk back
    comfort_margin: float = 0.07
    room_weight: float = 20.0
    dt: float = 0.2


def _way_from(pose: Pose2D, path_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The robot's way on: its position then ``path_xy`` ((n + 1, 2)), and the distance along it to each point."""
    pts = np.concatenate([[[pose.x, pose.y]], path_xy])
    return pts, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


def _robot_along(path_xy: np.ndarray, pose: Pose2D, speed: float, times: np.ndarray) -> np.ndarray:
    """Where the robot would be at ``times`` driving on along ``path_xy`` (from its closest point) at ``speed``."""
    if len(path_xy) == 0:
        return np.repeat([[pose.x, pose.y]], len(times), axis=0)
    pts, s = _way_from(pose, path_xy)
    want = np.minimum(times * speed, s[-1])
    return np.stack([np.interp(want, s, pts[:, 0]), np.interp(want, s, pts[:, 1])], axis=1)


def _person_at(t: Track, now: float, times: np.ndarray) -> np.ndarray:
    """Where ``t`` is predicted ``times`` s from ``now``: straight on at its velocity, but stopping at the
    first wall its way meets (``ahead``), or turning round at a place people turn round (``turn_at``)
    and walking back the way they came."""
    sp = t.speed
    if sp < 1e-9:
        return np.repeat([[t.x, t.y]], len(times), axis=0)
    s = sp * (times + (now - t.stamp))
    if t.turn_at < t.ahead:
        s = np.where(s > t.turn_at, 2.0 * t.turn_at - s, s)  # (back past where they are now, if need be)
    s = np.minimum(s, t.ahead)
    return np.stack([t.x + t.vx / sp * s, t.y + t.vy / sp * s], axis=1)


def _lane(t: Track, now: float, past: np.ndarray) -> np.ndarray:
    """Where ``t`` was at the (negative) ``past`` times from ``now``: on its trail where it has one (held at
    its first point before that), else its velocity drawn backwards (a track made by hand, in tests)."""
    if len(t.trail) < 2:
        return _person_at(t, now, past)
    h = np.asarray(t.trail)
    when = now + past
    return np.stack([np.interp(when, h[:, 0], h[:, 1]), np.interp(when, h[:, 0], h[:, 2])], axis=1)


def within_walls(movers: list[Track], wall_distance: Callable[[np.ndarray, np.ndarray, float], np.ndarray],
                 p: YieldParams | None = None) -> list[Track]:
    """Copies of ``movers`` whose straight-on walk ends where their body would touch the first wall along it
    (the lane behind them is their trail, see ``_lane``). ``wall_distance(xy, dirs, max_dist)`` is the
    distance to the first wall from each point along each unit direction (inf: none). A mover at a
    standstill is left as it is."""
    p = p or YieldParams()
    moving = [t for t in movers if t.speed > 1e-6]
    if not moving:
        return list(movers)
    xy = np.array([[t.x, t.y] for t in moving])
    u = np.array([[t.vx, t.vy] for t in moving]) / np.array([[t.speed] for t in moving])
    reach = max(t.speed for t in moving) * (max(p.stay_horizon, p.horizon) + 1.0) + p.person_radius
    ahead = wall_distance(xy, u, reach)
    walled = {t.id: replace(t, ahead=max(0.0, float(a) - p.person_radius)) for t, a in zip(moving, ahead)}
    return [walled.get(t.id, t) for t in movers]


def yield_decision(pose: Pose2D, path_ahead: np.ndarray, movers: list[Track], now: float,
                   p: YieldParams | None = None, extra: float = 0.0, memory: bool = True,
                   driving: bool = False) -> tuple[str, Track | None]:
    """``("go" | "wait" | "evade", the person it is about)`` for the path ahead (map frame).

    go: no mover comes near the robot's way within the horizon. wait: one would, but passes a robot
    that stands still. evade: it would walk into the robot even if it stood still. ``extra`` widens
    the margins (hysteresis: once stepping aside, a jitter in the track must not call it off).
    ``memory``: count the lane they just walked (``lane_memory``) as one they may walk back along —
    for a robot that is or is about to be standing; one driving on behind them need not leave it.
    ``driving``: the robot is under way along ``path_ahead``; if driving on keeps clear of everyone
    it goes on, whatever would happen were it to stop where it is now (it will not be there: someone
    walking towards the spot it is leaving is no reason to step aside, and in a house with people
    pacing about that reason came up every few seconds).
    """
    p = p or YieldParams()
    if not movers:
        return "go", None
    times = np.arange(0.0, p.horizon + 1e-9, p.dt)
    long = np.arange(-p.lane_memory if memory else 0.0, p.stay_horizon + 1e-9, p.dt)
    mine = _robot_along(path_ahead, pose, p.speed, times)
    touch = p.robot_radius + p.person_radius
    decision, who, worst = "go", None, math.inf
    for t in movers:
        theirs = np.concatenate([_lane(t, now, long[long < -1e-9]), _person_at(t, now, long[long >= -1e-9])])
        ahead = theirs[long >= -1e-9][: len(times)]
        go = np.hypot(ahead[:, 0] - mine[:, 0], ahead[:, 1] - mine[:, 1])
        in_way = go.min() < touch + p.pass_margin + extra
        if driving and not in_way:
            continue
        # the further ahead, the less sure where they will be: 3 cm more room per second
        stay = np.hypot(theirs[:, 0] - pose.x, theirs[:, 1] - pose.y) - 0.03 * np.abs(long)
        if stay.min() < touch + p.stand_margin + extra:
            if decision != "evade" or stay.min() < worst:
                decision, who, worst = "evade", t, float(stay.min())
            continue
        if in_way and decision == "go":
            decision, who = "wait", t
    return decision, who


def pressed_against(pose: Pose2D, linear: float, movers: list[Track], now: float,
                    p: YieldParams | None = None, lead: float = 0.2, margin: float = 0.05) -> Track | None:
    """The person the robot would press against if it moved now (None: it may move).

    Stepping aside and turning on the spot happen with people close by, and a turn on the spot is
    not on the spot: wheel slip moves the body by millimetres a cycle, enough to push into someone
    who has stopped a couple of centimetres short of it. So with a person's predicted centre (now,
    and ``lead`` s on: a control cycle and the stop) within touching distance plus ``margin``, the
    robot moves only if it drives away from them (heading within 60° of straight away).
    """
    p = p or YieldParams()
    near = p.robot_radius + p.person_radius + margin
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    for t in movers:
        for ahead in (0.0, lead):
            x, y = t.at(max(0.0, now - t.stamp) + ahead)
            dx, dy = x - pose.x, y - pose.y
            d = math.hypot(dx, dy)
            if d >= near:
                continue
            toward = (dx * c + dy * s) / d * math.copysign(1.0, linear) if d > 1e-6 else 1.0
            if linear == 0.0 or toward > -0.5:
                return t
    return None


def refuge(pose: Pose2D, movers: list[Track], now: float, free: Callable[[np.ndarray, np.ndarray], np.ndarray],
           reach_dist: Callable[[np.ndarray, np.ndarray], np.ndarray], p: YieldParams | None = None,
           search: float = 1.2, step: float = 0.05, prefer: tuple[float, float] | None = None,
           path_ahead: np.ndarray | None = None, rejoin: float = 2.0, keep_margin: float = 0.01) -> tuple[float, float] | None:
    """The place to stand aside to so that no mover, walking straight on, touches the robot: the
    quickest to reach, or with ``path_ahead`` the one that costs least on the way.

    ``free(xs, ys)`` says where the robot's centre may be; ``reach_dist(xs, ys)`` is the path length
    to each place (inf if unreachable). The robot must get there (turning, then driving a little
    slower than cruising) before the person crosses the straight way it takes, and the person must
    then pass it with a margin for the rest of the horizon. ``prefer`` (the place chosen a cycle
    ago) is kept while it is still good, so the robot does not dither between near-equal places.
    ``path_ahead`` ((n, 2), the robot's path on from where it is): among safe places the one that
    costs the least time *on the way* wins — getting there, then back onto the path within
    ``rejoin`` m, less the progress made. A place behind costs the drive back too, and one beside the
    path a little ahead beats one straight to the side: stepping aside in a corridor is then a swerve
    to the wall on the way (~0.1 m of extra path) rather than a step across and back (~0.7 m).
    ``keep_margin``: ``prefer`` is kept as long as no one is predicted to come within this of touching the
    robot there, though other places now keep more room.
    """
    p = p or YieldParams()
    touch = p.robot_radius + p.person_radius
    times = np.arange(0.0, p.stay_horizon + 1e-9, p.dt)
    past = np.arange(-p.lane_memory, 0.0, p.dt)
    g = np.arange(-search, search + 1e-9, step)
    xs, ys = np.meshgrid(pose.x + g, pose.y + g)
    xs, ys = xs.ravel(), ys.ravel()
    keep = np.hypot(xs - pose.x, ys - pose.y) <= search
    xs, ys = xs[keep], ys[keep]
    if prefer is not None:
        xs, ys = np.concatenate([[prefer[0]], xs]), np.concatenate([[prefer[1]], ys])
    # each mover's predicted walk and the lane behind them, once for every place assessed
    predicted = [(_person_at(t, now, times), _lane(t, now, past)) for t in movers]
    way_back = None
    if path_ahead is not None and len(path_ahead):
        way_back = _way_from(pose, path_ahead)
        way_back = (way_back[0][way_back[1] <= rejoin], way_back[1][way_back[1] <= rejoin])

    def assess(xs: np.ndarray, ys: np.ndarray):  # noqa: ANN202 (a tuple of arrays, or None)
        """The places among (xs, ys) that are free and reachable, with per place: safe, the closest any
        mover comes (on the way with an allowance, or there), when the robot gets there, and the cost."""
        keep = free(xs, ys)
        xs, ys = xs[keep], ys[keep]
        if not len(xs):
            return None
        d = reach_dist(xs, ys)
        keep = np.isfinite(d) & (d <= 2.0 * search)
        xs, ys, d = xs[keep], ys[keep], d[keep]
        if not len(xs):
            return None
        heading = np.arctan2(ys - pose.y, xs - pose.x)
        turn = np.abs((heading - pose.theta + np.pi) % (2 * np.pi) - np.pi)
        t_arrive = d / (0.7 * p.speed) + turn / 1.2 + 0.3
        after = times[None, :] >= t_arrive[:, None]  # (m, T)
        k = np.clip(times[None, :] / t_arrive[:, None], 0.0, 1.0)
        wx = pose.x + k * (xs - pose.x)[:, None]
        wy = pose.y + k * (ys - pose.y)[:, None]
        ok = np.ones(len(xs), bool)
        worst = np.full(len(xs), np.inf)  # the closest any mover comes to each place, on the way or there
        room = np.full(len(xs), np.inf)  # the same, without the way's allowance
        for theirs, back in predicted:
            dist_there = np.hypot(theirs[None, :, 0] - xs[:, None], theirs[None, :, 1] - ys[:, None])
            dist_way = np.hypot(theirs[None, :, 0] - wx, theirs[None, :, 1] - wy)
            # their lane behind them: not a place to wait in either
            dist_lane = np.hypot(back[None, :, 0] - xs[:, None], back[None, :, 1] - ys[:, None]).min(axis=1) if len(back) else np.inf
            there = np.minimum(np.where(after, dist_there, np.inf).min(axis=1), dist_lane)
            way = np.where(after, np.inf, dist_way).min(axis=1)
            ok &= there >= touch + p.stand_margin + 0.01
            # still on its way when they pass: the same margin as standing (with the bare touch distance here,
            # places reached just after they passed at 0.31-0.32 m were chosen as readily as ones that let them by)
            ok &= way >= touch + p.stand_margin
            worst = np.minimum(worst, np.minimum(there, way + 0.05))
            room = np.minimum(room, np.minimum(there, way))
        cost = t_arrive + p.room_weight * np.maximum(0.0, touch + p.comfort_margin - room)
        if way_back is not None:
            pts, s = way_back
            # from the place back to the path: the best point to rejoin it, less the path skipped
            cost = cost + (np.hypot(xs[:, None] - pts[None, :, 0], ys[:, None] - pts[None, :, 1]) - s[None, :]).min(axis=1) / p.speed
        return xs, ys, ok, worst, t_arrive, cost

    got = assess(xs, ys)
    if got is None:
        return None
    xs, ys, ok, worst, t_arrive, cost = got
    if not ok.any() and prefer is not None:
        return prefer  # committed: changing course now only loses the time it has
    if prefer is not None and xs[0] == prefer[0] and ys[0] == prefer[1] and (ok[0] or worst[0] >= touch + keep_margin):
        # committed and still safe, or at least no one is predicted to touch it there: kept though its
        # margin has shrunk. A passing person's sideways jitter, drawn out over the horizon, walks them
        # into the wall the robot waits by, and a place across the corridor then looked safer: the robot
        # crossed behind them and back (house runs: places 0.6 m apart chosen within a second, again and again)
        return prefer
    if not ok.any():
        # nowhere is safe in time: still the place that keeps the most room is better than standing
        # in the way (a person who sees a robot trying to make way slows down; this one does not)
        here = min(float(np.hypot(*(theirs - [pose.x, pose.y]).T).min()) for theirs, _ in predicted)
        i = int(np.argmax(worst - 0.02 * t_arrive))
        return (float(xs[i]), float(ys[i])) if worst[i] > here + 0.03 else None
    i = int(np.argmin(np.where(ok, cost, np.inf)))
    # the grid is ``step`` coarse, and beside a corridor wall the room to spare is a few centimetres:
    # the best place's neighbours at a quarter and half a step may leave the person more
    f = np.array([-0.5, -0.25, 0.0, 0.25, 0.5]) * step
    fx, fy = np.meshgrid(xs[i] + f, ys[i] + f)
    fine = assess(fx.ravel(), fy.ravel())
    if fine is not None:
        gx, gy, g_ok, _, _, g_cost = fine
        if g_ok.any():
            j = int(np.argmin(np.where(g_ok, g_cost, np.inf)))
            if g_cost[j] < cost[i]:
                return float(gx[j]), float(gy[j])
    return float(xs[i]), float(ys[i])
