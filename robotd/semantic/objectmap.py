"""Where the objects are: detections fused into named objects in the ``map`` frame.

Each detection with a map position is an *observation*. It joins the nearest
remembered object of its class within that class's gating distance; if none is
near, it starts a *candidate*, which becomes an object only after a few
sightings over a short while (one false match must not create a trash can).
Several instances of a class get numbered names: ``trash_can#1``,
``trash_can#2``.

A position is a robust, confidence-weighted mean of the object's recent
observations (far sightings count less; outliers are down-weighted by an
iterated Huber weight), so one bad range does not drag it.

The room changes. When the camera looks at where an object should be — inside
the field of view, within range, and not hidden behind something the lidar
sees nearer — and the detector does not report it, the object loses
confidence; after enough such misses it becomes ``missing``. A confident new
candidate of a class that has a missing object *moves* that object (it keeps
its name), and any sighting near a missing object brings it back.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from robotd.messages import Detections, Pose2D, Scan, wrap_angle
from robotd.semantic.store import StoredObject

log = logging.getLogger("robotd.semantic")


@dataclass
class ObjectMapParams:
    gate: dict[str, float] = field(default_factory=lambda: {"trash_can": 0.6, "robot": 0.6, "water_bottle": 0.45, "power_outlet": 0.45})
    default_gate: float = 0.5
    min_score: float = 0.5
    confirm_sightings: int = 3
    confirm_span_s: float = 0.3
    candidate_ttl_s: float = 10.0
    max_range: float = 3.5  # sightings farther than this are ignored (the lidar's range)
    miss_range: float = 2.0  # only expect to see an object this close
    min_miss_range: float = 0.25
    # m: a lidar return this much nearer than an object's centre is something in front of it (its own near
    # side is ≤ 0.2 m in front of its centre)
    hide_margin: float = 0.3
    hfov: float = math.radians(62.2)
    fov_margin: float = math.radians(8.0)
    miss_decay: float = 0.8
    missing_after: int = 6
    missing_confidence: float = 0.35
    max_observations: int = 30
    camera_x: float = 0.07
    lidar_x: float = -0.032

    def gate_for(self, cls: str) -> float:
        return self.gate.get(cls, self.default_gate)


@dataclass
class _Candidate:
    cls: str
    obs: list[tuple[float, float, float]]
    first: float
    last: float
    n: int = 1
    best_score: float = 0.0

    def position(self) -> tuple[float, float]:
        return robust_mean(self.obs)


def robust_mean(obs: list[tuple[float, float, float]], scale: float = 0.1) -> tuple[float, float]:
    """Weighted mean of (x, y, w) with iterated Huber re-weighting (``scale`` m)."""
    a = np.asarray(obs, np.float64)
    xy, w = a[:, :2], a[:, 2]
    m = (xy * w[:, None]).sum(0) / w.sum()
    for _ in range(4):
        d = np.hypot(*(xy - m).T)
        ww = w * np.minimum(1.0, scale / np.maximum(d, 1e-9))
        m = (xy * ww[:, None]).sum(0) / ww.sum()
    return float(m[0]), float(m[1])


class ObjectMap:
    def __init__(self, params: ObjectMapParams | None = None, objects: list[StoredObject] | None = None) -> None:
        self.p = params or ObjectMapParams()
        self.objects: dict[str, StoredObject] = {o.name: o for o in (objects or [])}
        self._candidates: list[_Candidate] = []
        self._dirty: set[str] = set()
        self._deleted: set[str] = set()
        self.version = 0

    # ------------------------------------------------------------------ queries

    def get(self, name: str) -> StoredObject | None:
        return self.objects.get(name)

    def of_class(self, cls: str, include_missing: bool = False) -> list[StoredObject]:
        return [o for o in self.objects.values() if o.cls == cls and (include_missing or o.state == "present")]

    def take_changes(self) -> tuple[list[StoredObject], list[str]]:
        changed = [self.objects[n] for n in sorted(self._dirty) if n in self.objects]
        deleted = sorted(self._deleted)
        self._dirty.clear()
        self._deleted.clear()
        return changed, deleted

    def _touch(self, name: str) -> None:
        self._dirty.add(name)
        self._deleted.discard(name)
        self.version += 1

    # ------------------------------------------------------------------ commands

    def forget(self, name: str) -> bool:
        if self.objects.pop(name, None) is None:
            return False
        self._dirty.discard(name)
        self._deleted.add(name)
        self.version += 1
        return True

    def mark_missing(self, name: str, reason: str, now_wall: float | None = None) -> bool:
        o = self.objects.get(name)
        if o is None:
            return False
        o.state = "missing"
        o.confidence = min(o.confidence, 0.1)
        o.reason = reason
        self._touch(name)
        return True

    def _new_name(self, cls: str) -> str:
        used = {o.name for o in self.objects.values()}
        n = 1
        while f"{cls}#{n}" in used:
            n += 1
        return f"{cls}#{n}"

    # ------------------------------------------------------------------ updates

    def observe(self, dets: Detections, scan: Scan | None, now: float, now_wall: float) -> bool:
        """Fold one frame's detections in (``now`` clock s, ``now_wall`` Unix s); True if an object changed."""
        v0 = self.version
        seen_names: set[str] = set()
        robot = dets.robot_pose
        for d in dets.items:
            if d.score < self.p.min_score:
                continue
            pos = d.map_position
            if pos is None:
                if d.distance is None:
                    continue
                pos = robot.transform_point(d.distance * math.cos(d.bearing), d.distance * math.sin(d.bearing))
            rng = math.hypot(pos[0] - robot.x, pos[1] - robot.y)
            if not (math.isfinite(pos[0]) and math.isfinite(pos[1])) or rng > self.p.max_range:
                continue
            w = d.score / (1.0 + (rng / 1.5) ** 2)
            name = self._associate(d.class_name, pos, w, d.score, now, now_wall)
            if name:
                seen_names.add(name)
        self._negative_evidence(dets, scan, seen_names, now_wall)
        self._candidates = [c for c in self._candidates if now - c.last <= self.p.candidate_ttl_s]
        return self.version != v0

    def _associate(self, cls: str, pos: tuple[float, float], w: float, score: float, now: float, now_wall: float) -> str | None:
        gate = self.p.gate_for(cls)
        best, best_d = None, math.inf
        for o in self.objects.values():
            if o.cls != cls:
                continue
            dd = math.hypot(o.x - pos[0], o.y - pos[1])
            # a present object wins a tie with a missing one: it is the likelier match
            dd_rank = dd + (0.05 if o.state == "missing" else 0.0)
            if dd <= gate and dd_rank < best_d:
                best, best_d = o, dd_rank
        if best is not None:
            self._fuse(best, pos, w, score, now_wall)
            return best.name
        # a candidate of its own
        for c in self._candidates:
            if c.cls == cls and math.hypot(*(np.subtract(c.position(), pos))) <= gate:
                c.obs.append((pos[0], pos[1], w))
                c.n += 1
                c.last = now
                c.best_score = max(c.best_score, score)
                break
        else:
            c = _Candidate(cls, [(pos[0], pos[1], w)], now, now, 1, score)
            self._candidates.append(c)
        if c.n >= self.p.confirm_sightings and c.last - c.first >= self.p.confirm_span_s:
            self._candidates.remove(c)
            return self._promote(c, now_wall)
        return None

    def _promote(self, c: _Candidate, now_wall: float) -> str:
        x, y = c.position()
        missing = [o for o in self.objects.values() if o.cls == c.cls and o.state == "missing"]
        if missing:
            # the same object, moved: the one missing longest is the likeliest to have been carried here
            o = min(missing, key=lambda o: o.last_seen)
            o.observations = list(c.obs)[-self.p.max_observations :]
            o.x, o.y = x, y
            o.state, o.reason, o.misses = "present", f"moved here (last seen elsewhere at {time_str(o.last_seen)})", 0
            o.confidence = 0.6
            o.sightings += c.n
            o.last_seen = now_wall
        else:
            o = StoredObject(self._new_name(c.cls), c.cls, x, y, 0.6, "present", now_wall, now_wall, c.n, 0, None, list(c.obs))
            self.objects[o.name] = o
        self._touch(o.name)
        return o.name

    def _fuse(self, o: StoredObject, pos: tuple[float, float], w: float, score: float, now_wall: float) -> None:
        o.observations.append((pos[0], pos[1], w))
        if len(o.observations) > self.p.max_observations:
            del o.observations[: len(o.observations) - self.p.max_observations]
        o.x, o.y = robust_mean(o.observations)
        o.confidence = 1.0 - (1.0 - o.confidence) * (1.0 - 0.35 * score)
        o.sightings += 1
        o.misses = 0
        o.last_seen = now_wall
        if o.state != "present":
            o.state, o.reason = "present", "seen again"
            log.info("object %s seen again at (%.2f, %.2f)", o.name, o.x, o.y)
        self._touch(o.name)

    def expected_visible(self, o: StoredObject, robot: Pose2D, scan: Scan | None) -> bool:
        """Should the camera see ``o`` from ``robot`` — in view, in range, not behind something nearer?"""
        p = self.p
        cam = robot.compose(Pose2D(p.camera_x, 0.0, 0.0))
        dx, dy = o.x - cam.x, o.y - cam.y
        d = math.hypot(dx, dy)
        if not (p.min_miss_range <= d <= p.miss_range):
            return False
        if abs(wrap_angle(math.atan2(dy, dx) - cam.theta)) > p.hfov / 2 - p.fov_margin:
            return False
        if scan is not None and len(scan.ranges):
            las = robot.compose(Pose2D(p.lidar_x, 0.0, 0.0))
            lx, ly = o.x - las.x, o.y - las.y
            dl = math.hypot(lx, ly)
            a = wrap_angle(math.atan2(ly, lx) - las.theta)
            # the beams within a few degrees of the object's direction
            ang = np.asarray(wrap_angle_arr(scan.angles - a))
            near = np.abs(ang) <= math.radians(3.0)
            rr = scan.ranges[near]
            ok = np.isfinite(rr) & (rr >= scan.range_min) & (rr <= scan.range_max)
            # something nearer hides it (a person, a box, the wall it stands behind): a return more than
            # ``hide_margin`` short of it on a third of those beams. Not the association gate (0.6 m for a can),
            # which let a wall 0.5 m in front of a can count as a view of it: a house exploration looked
            # at a can in the next room through a door jamb for 15 s and marked it missing
            if ok.any() and 3 * int((rr[ok] < dl - p.hide_margin).sum()) >= int(ok.sum()):
                return False
        return True

    def _negative_evidence(self, dets: Detections, scan: Scan | None, seen: set[str], now_wall: float) -> None:
        present_classes = {c for c, _ in dets.classes_present}
        detected_classes = {d.class_name for d in dets.items}
        for o in self.objects.values():
            if o.name in seen or o.state != "present":
                continue
            # the classifier says "a trash can is in the frame" but could not place it: not evidence of absence
            if o.cls in present_classes or o.cls in detected_classes:
                continue
            if not self.expected_visible(o, dets.robot_pose, scan):
                continue
            o.misses += 1
            o.confidence *= self.p.miss_decay
            if o.misses >= self.p.missing_after and o.confidence < self.p.missing_confidence:
                o.state = "missing"
                o.reason = "not seen where it was expected"
                r = dets.robot_pose
                # (what an object that vanishes for no reason is traced back by)
                log.info("object %s marked missing: not seen in %d looks at (%.2f, %.2f), the last from (%.2f, %.2f) %.2f m away",
                         o.name, o.misses, o.x, o.y, r.x, r.y, math.hypot(o.x - r.x, o.y - r.y))
            self._touch(o.name)


def wrap_angle_arr(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def time_str(t: float) -> str:
    import time as _t

    return _t.strftime("%Y-%m-%d %H:%M:%S", _t.localtime(t))
