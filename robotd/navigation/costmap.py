"""The costmap: where the robot may drive, and how much it would rather not.

Two layers on one grid in the ``map`` frame:

- the *static* layer, from the mapper's ``OccupancyGrid`` when there is one
  (occupied ≥ ``occupied_threshold`` percent is an obstacle, -1 unknown);
- the *live* layer, from the latest lidar scans: end points mark, the free
  space a beam crossed clears, so a person who walked away leaves no ghost.
  Beside a static map, a mark that *came* (hit where the lidar had seen free
  floor, or round a person the tracker follows) is dropped once no scan has hit
  it for ``live_memory_s``: a person who stood in a doorway while the robot
  looked through it is not known to be there any more, and anything that stays
  is in the mapper's map soon anyway. Other marks (walls the map does not have
  yet) are kept.
  Without a mapper it is the only layer, and it remembers what the lidar saw
  (which cells were ever observed is also what frontier exploration uses).

The combined obstacles are inflated: cells closer than the robot radius plus a
small margin are lethal (the centre may not go there); beyond, cost decays
exponentially with distance up to ``inflation_radius`` — the ROS costmap_2d
convention, so the planner keeps to the middle of corridors.

Row 0 is the lowest y, as in the OccupancyGrid. Everything here is numpy and
runs in a worker thread; ``snapshot()`` hands the planner an immutable copy.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from robotd.messages import OccupancyGrid, Pose2D, Scan

# Live layer evidence (a clipped log-odds-like score): one hit marks a cell,
# about four beams through it clear it again.
_HIT = 1.0
_MISS = 0.4
_LIVE_MIN, _LIVE_MAX = -1.0, 2.0
_LIVE_OBSTACLE = 0.5


@dataclass(frozen=True)
class GridGeometry:
    resolution: float
    origin_x: float
    origin_y: float
    width: int
    height: int

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        return (int(math.floor((y - self.origin_y) / self.resolution)), int(math.floor((x - self.origin_x) / self.resolution)))

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """(k, 2) map points → (k, 2) int (row, col); may be out of bounds."""
        rc = np.empty((len(xy), 2), dtype=np.int64)
        rc[:, 0] = np.floor((xy[:, 1] - self.origin_y) / self.resolution)
        rc[:, 1] = np.floor((xy[:, 0] - self.origin_x) / self.resolution)
        return rc

    def cell_to_world(self, row: float, col: float) -> tuple[float, float]:
        return (self.origin_x + (col + 0.5) * self.resolution, self.origin_y + (row + 0.5) * self.resolution)

    def inside(self, row: int, col: int) -> bool:
        return 0 <= row < self.height and 0 <= col < self.width


@dataclass(frozen=True)
class CostSnapshot:
    """An immutable costmap for one planning cycle.

    ``cost`` is 0 (far from everything) … <1 (near an obstacle), ``inf`` where
    the robot's centre may not go. ``known`` says which cells anything observed.
    """

    geometry: GridGeometry
    cost: np.ndarray  # float32 (h, w)
    obstacle: np.ndarray  # bool (h, w): un-inflated obstacles
    known: np.ndarray  # bool (h, w)
    free_known: np.ndarray  # bool (h, w): observed and not an obstacle
    clearance: np.ndarray  # float32 (h, w): distance (m) to the nearest obstacle
    version: int
    traffic: np.ndarray | None = None  # bool (h, w): where tracked people's centres were seen (their lanes)
    viewed: np.ndarray | None = None  # bool (h, w): in a processed camera frame's view (field of view, range, line of sight)

    def traffic_near(self, x: float, y: float, radius: float) -> bool:
        """Did a tracked person's centre pass within ``radius`` of (x, y)? (Do not park there: people walk through.)"""
        if self.traffic is None:
            return False
        geo = self.geometry
        r, c = geo.world_to_cell(x, y)
        k = int(math.ceil(radius / geo.resolution))
        win = self.traffic[max(0, r - k) : r + k + 1, max(0, c - k) : c + k + 1]
        return bool(win.any())

    def cost_at(self, x: float, y: float) -> float:
        r, c = self.geometry.world_to_cell(x, y)
        if not self.geometry.inside(r, c):
            return math.inf
        return float(self.cost[r, c])

    def clearance_at(self, x: float, y: float) -> float:
        r, c = self.geometry.world_to_cell(x, y)
        if not self.geometry.inside(r, c):
            return 0.0
        return float(self.clearance[r, c])


class Costmap:
    def __init__(
        self,
        robot_radius: float = 0.105,
        inflation_radius: float = 0.32,
        cost_scaling: float = 8.0,
        safety_margin: float = 0.02,
        occupied_threshold: int = 65,
        unknown_cost: float = 0.15,
        resolution: float = 0.05,
        window: float = 30.0,
        pad: float = 2.0,
        live_memory_s: float = 20.0,
        person_memory_s: float | None = None,
        fixed_after_s: float = 4.0,
    ) -> None:
        self.robot_radius = robot_radius
        self.inflation_radius = inflation_radius
        self.cost_scaling = cost_scaling
        self.safety_margin = safety_margin
        self.occupied_threshold = occupied_threshold
        self.unknown_cost = unknown_cost
        self.default_resolution = resolution
        self.window = window
        self.pad = pad
        self.live_memory_s = live_memory_s
        # a mark whose latest hit was inside a tracked person's disc is the person, who walks on: it goes
        # sooner (None: as live_memory_s)
        self.person_memory_s = live_memory_s if person_memory_s is None else min(person_memory_s, live_memory_s)
        # a mark that came and was hit again this long after, never on a tracked person, is something that
        # stands there (a wall the map lacks, a box put down): kept, out of sight, until the lidar sees
        # through it. (House run, seed 7: the mapper's map had a gap in the wall between rooms C and D;
        # the robot drove into D towards it, saw the wall, turned back — and 20 s later the mark was gone,
        # and the next goal planned through the gap again: 4–6 m driven for nothing, twice.)
        self.fixed_after_s = fixed_after_s
        self.geometry: GridGeometry | None = None
        self._static_occ: np.ndarray | None = None  # bool
        self._static_known: np.ndarray | None = None  # bool
        self._static_version = -1
        self._live: np.ndarray | None = None  # float32 evidence
        # float64 (stamps may be epoch seconds): for a cell whose mark came (hit after the lidar had seen it
        # free, or round a tracked person), the stamp of the latest scan that hit it; NaN for the rest
        self._came_stamp: np.ndarray | None = None
        self._on_person: np.ndarray | None = None  # bool: that latest hit was inside a tracked person's disc
        self._came_first: np.ndarray | None = None  # float64: when that mark came (NaN: none came)
        self._person_since: np.ndarray | None = None  # bool: a hit since it came was inside a tracked person's disc
        self._scan_stamp = -math.inf  # the latest scan's
        self._seen: np.ndarray | None = None  # bool: observed by the lidar
        self._traffic: np.ndarray | None = None  # float32: sightings of tracked people's centres in a cell
        self._viewed: np.ndarray | None = None  # bool: looked at by the camera from close enough to recognise objects
        self.view_range = 2.0
        self._version = 0
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ geometry

    @property
    def inscribed(self) -> float:
        return self.robot_radius + self.safety_margin

    def _regrid(self, geo: GridGeometry) -> None:
        """Move the layers onto a new grid, keeping the live evidence where the two overlap."""
        old, live, seen, traffic, came = self.geometry, self._live, self._seen, self._traffic, self._came_stamp
        on_person, came_first, person_since = self._on_person, self._came_first, self._person_since
        self.geometry = geo
        self._live = np.zeros((geo.height, geo.width), np.float32)
        self._came_stamp = np.full((geo.height, geo.width), np.nan)
        self._on_person = np.zeros((geo.height, geo.width), bool)
        self._came_first = np.full((geo.height, geo.width), np.nan)
        self._person_since = np.zeros((geo.height, geo.width), bool)
        self._seen = np.zeros((geo.height, geo.width), bool)
        self._traffic = np.zeros((geo.height, geo.width), np.float32)
        viewed, self._viewed = self._viewed, np.zeros((geo.height, geo.width), bool)
        if (old is None or viewed is None or live is None or seen is None or traffic is None or came is None
                or on_person is None or came_first is None or person_since is None
                or abs(old.resolution - geo.resolution) > 1e-9):
            return
        dr = int(round((old.origin_y - geo.origin_y) / geo.resolution))
        dc = int(round((old.origin_x - geo.origin_x) / geo.resolution))
        r0, c0 = max(0, dr), max(0, dc)
        r1, c1 = min(geo.height, dr + old.height), min(geo.width, dc + old.width)
        if r1 > r0 and c1 > c0:
            self._live[r0:r1, c0:c1] = live[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._came_stamp[r0:r1, c0:c1] = came[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._on_person[r0:r1, c0:c1] = on_person[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._came_first[r0:r1, c0:c1] = came_first[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._person_since[r0:r1, c0:c1] = person_since[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._seen[r0:r1, c0:c1] = seen[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._traffic[r0:r1, c0:c1] = traffic[r0 - dr : r1 - dr, c0 - dc : c1 - dc]
            self._viewed[r0:r1, c0:c1] = viewed[r0 - dr : r1 - dr, c0 - dc : c1 - dc]

    def ensure_around(self, x: float, y: float) -> None:
        """Without a static map: a window centred on the first pose (re-centred if the robot leaves it)."""
        with self._lock:
            geo = self.geometry
            if geo is not None:
                r, c = geo.world_to_cell(x, y)
                margin = int(4.0 / geo.resolution)
                if margin <= r < geo.height - margin and margin <= c < geo.width - margin:
                    return
                if self._static_occ is not None:
                    return  # the map decides the extent; positions outside it are simply off-map
            res = geo.resolution if geo is not None else self.default_resolution
            n = int(round(self.window / res))
            ox = math.floor((x - self.window / 2) / res) * res
            oy = math.floor((y - self.window / 2) / res) * res
            self._regrid(GridGeometry(res, ox, oy, n, n))
            self._static_occ = self._static_known = None
            self._version += 1

    def set_static(self, grid: OccupancyGrid) -> None:
        """Use the mapper's grid (padded, so goals just past its edge are still on the costmap)."""
        with self._lock:
            if grid.version == self._static_version and self._static_occ is not None:
                return
            res = grid.resolution
            pad = int(math.ceil(self.pad / res))
            geo = GridGeometry(res, grid.origin.x - pad * res, grid.origin.y - pad * res, grid.width + 2 * pad, grid.height + 2 * pad)
            if geo != self.geometry:
                self._regrid(geo)
            data = grid.data
            occ = np.zeros((geo.height, geo.width), bool)
            known = np.zeros((geo.height, geo.width), bool)
            occ[pad : pad + grid.height, pad : pad + grid.width] = data >= self.occupied_threshold
            known[pad : pad + grid.height, pad : pad + grid.width] = data >= 0
            self._static_occ, self._static_known = occ, known
            self._static_version = grid.version
            self._version += 1

    # ------------------------------------------------------------------ live layer

    def update_scan(self, scan: Scan, pose: Pose2D, laser: Pose2D = Pose2D(), max_clear: float | None = None,
                    people: Sequence[tuple[float, float, float]] = (),
                    trails: Sequence[tuple[float, float, float, float]] = ()) -> None:
        """Mark the scan's returns and clear along its beams; ``pose`` is base_link in map. ``people``:
        (x, y, radius) discs round the people the tracker sees in this scan — their marks are ones that
        came (forgotten once out of sight, as those in floor seen free), however little that floor was seen.
        ``trails``: (stamp, x, y, radius) where those people were at earlier scans — a mark hit then within
        the radius, and not since, was made by them too (before the tracker knew them for people)."""
        ok = scan.valid
        if not ok.any():
            return
        lp = pose.compose(laser)
        a = scan.angles[ok] + lp.theta
        r = scan.ranges[ok].astype(np.float64)
        if max_clear is not None:
            r_clear = np.minimum(r, max_clear)
        else:
            r_clear = r
        with self._lock:
            geo = self.geometry
            if geo is None:
                return
            res = geo.resolution
            ends = np.stack([lp.x + r * np.cos(a), lp.y + r * np.sin(a)], axis=1)
            # free samples every half cell, stopping one cell short of the return
            step = 0.5 * res
            n = np.maximum(((r_clear - res) / step).astype(np.int64), 0)
            total = int(n.sum())
            h, w = geo.height, geo.width
            hit_rc = geo.cells(ends)
            hin = (hit_rc[:, 0] >= 0) & (hit_rc[:, 0] < h) & (hit_rc[:, 1] >= 0) & (hit_rc[:, 1] < w)
            hit_idx = np.unique(hit_rc[hin, 0] * w + hit_rc[hin, 1])
            if total:
                beam = np.repeat(np.arange(len(n)), n)
                k = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
                d = (k + 0.5) * step
                pts = np.stack([lp.x + d * np.cos(a[beam]), lp.y + d * np.sin(a[beam])], axis=1)
                rc = geo.cells(pts)
                inn = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
                miss_idx = np.setdiff1d(np.unique(rc[inn, 0] * w + rc[inn, 1]), hit_idx, assume_unique=True)
            else:
                miss_idx = np.empty(0, np.int64)
            live = self._live.reshape(-1)  # type: ignore[union-attr]
            seen = self._seen.reshape(-1)  # type: ignore[union-attr]
            moved_in = hit_idx[live[hit_idx] <= _LIVE_MIN + 1e-6]
            live[miss_idx] = np.maximum(live[miss_idx] - _MISS, _LIVE_MIN)
            live[hit_idx] = np.minimum(live[hit_idx] + _HIT, _LIVE_MAX)
            came = self._came_stamp.reshape(-1)  # type: ignore[union-attr]
            came[moved_in] = scan.stamp
            first = self._came_first.reshape(-1)  # type: ignore[union-attr]
            person_since = self._person_since.reshape(-1)  # type: ignore[union-attr]
            first[moved_in] = scan.stamp  # (a mark that came again after the floor was seen free: a new one)
            person_since[moved_in] = False
            on = np.zeros(len(hit_idx), bool)
            if len(people) and len(hit_idx):
                hx, hy = geo.origin_x + (hit_idx % w + 0.5) * res, geo.origin_y + (hit_idx // w + 0.5) * res
                for px, py, pr in people:
                    on |= np.hypot(hx - px, hy - py) <= pr
                came[hit_idx[on]] = scan.stamp
                theirs = hit_idx[on]
                first[theirs[np.isnan(first[theirs])]] = scan.stamp
                person_since[theirs] = True
            self._on_person.reshape(-1)[hit_idx] = on  # type: ignore[union-attr]
            # people's lanes: where the tracked people's centres are. (Until 2026-12-25 a return in floor the lidar
            # had seen through counted: with the map's few centimetres of pose error every wall's face did, and
            # nearly every stand-off near a wall was "where people walk".)
            for px, py, _ in people:
                found = _disc(geo, px, py, res)  # the centre's cell and its four neighbours
                if found is not None:
                    (r0, r1, c0, c1), disc = found
                    win = self._traffic[r0:r1, c0:c1]  # type: ignore[index]
                    win[disc] = np.minimum(win[disc] + 1.0, 20.0)
            # (only read by the shorter person memory: with it off, a per-scan loop over every trail for nothing)
            for t_stamp, tx, ty, tr in trails if self.person_memory_s < self.live_memory_s else ():
                found = _disc(geo, tx, ty, tr)
                if found is None:
                    continue
                (r0, r1, c0, c1), disc = found
                win = self._came_stamp[r0:r1, c0:c1]  # type: ignore[index]
                with np.errstate(invalid="ignore"):
                    theirs = disc & (np.abs(win - t_stamp) <= 1e-3)  # last hit by the scan of that moment
                self._on_person[r0:r1, c0:c1] |= theirs  # type: ignore[index]
            again = hit_idx[~np.isnan(came[hit_idx])]
            came[again] = scan.stamp
            self._scan_stamp = max(self._scan_stamp, scan.stamp)
            seen[miss_idx] = True
            seen[hit_idx] = True
            self._version += 1

    def _live_obstacles(self) -> np.ndarray:
        """The live layer's obstacles (caller holds the lock): beside a static map, not those where something
        came into free floor and no scan has hit them for ``live_memory_s`` (``person_memory_s`` for those last
        hit on a tracked person)."""
        obs = self._live > _LIVE_OBSTACLE  # type: ignore[operator]
        if self._static_occ is not None:
            with np.errstate(invalid="ignore"):
                stale = self._came_stamp < self._scan_stamp - self.live_memory_s  # (NaN: never stale)
                if self.person_memory_s < self.live_memory_s:
                    stale |= self._on_person & (self._came_stamp < self._scan_stamp - self.person_memory_s)  # type: ignore[operator]
                # hit again and again over fixed_after_s, never on a person: it stands there (NaN: not)
                fixed = (self._came_stamp - self._came_first >= self.fixed_after_s) & ~self._person_since  # type: ignore[operator]
                obs &= ~(stale & ~fixed)
        return obs

    def mark_viewed(self, camera: Pose2D, hfov: float, view_range: float | None = None, ray_step: float = math.radians(1.5)) -> None:
        """One processed camera frame from ``camera`` (x, y, heading in map): every cell it could have
        recognised an object in — inside the field of view, within ``view_range``, up to and including
        the first obstacle on each ray (an outlet is on the wall, a bottle in front of a box)."""
        rng = self.view_range if view_range is None else view_range
        with self._lock:
            geo = self.geometry
            if geo is None or self._viewed is None or self._live is None:
                return
            res = geo.resolution
            obstacle = self._live_obstacles()
            if self._static_occ is not None:
                obstacle = obstacle | self._static_occ
            a = camera.theta + np.arange(-hfov / 2, hfov / 2 + 1e-9, ray_step)
            d = np.arange(0.5 * res, rng, 0.5 * res)
            xs = camera.x + d[None, :] * np.cos(a)[:, None]
            ys = camera.y + d[None, :] * np.sin(a)[:, None]
            rr = np.floor((ys - geo.origin_y) / res).astype(np.int64)
            cc = np.floor((xs - geo.origin_x) / res).astype(np.int64)
            inside = (rr >= 0) & (rr < geo.height) & (cc >= 0) & (cc < geo.width)
            hit = np.zeros_like(inside)
            hit[inside] = obstacle[rr[inside], cc[inside]]
            # a ray sees up to its first obstacle cell, that cell included
            first = np.where(hit.any(axis=1), hit.argmax(axis=1), hit.shape[1] - 1)
            upto = np.arange(hit.shape[1])[None, :] <= first[:, None]
            keep = inside & upto
            self._viewed[rr[keep], cc[keep]] = True

    def forget_viewed(self) -> None:
        """Forget what the camera has covered: a search after the room changed must look again everywhere
        (an object carried to a spot the camera saw empty earlier is only found by looking again)."""
        with self._lock:
            if self._viewed is not None:
                self._viewed[:] = False

    def clear_live(self) -> None:
        """Forget the live obstacles (a recovery behaviour: a stale mark may block the only way)."""
        with self._lock:
            if self._live is not None:
                self._live[:] = np.minimum(self._live, 0.0)
                self._version += 1

    def forget_live_disc(self, x: float, y: float, radius: float) -> None:
        """Forget the live obstacles within ``radius`` of (x, y) (map frame): where a person walking by
        was last seen before the robot lost sight of them. Nothing else would clear that mark until the
        lidar looked there again, and in a corridor it walls off the way for every plan made meanwhile."""
        with self._lock:
            geo = self.geometry
            if geo is None or self._live is None:
                return
            found = _disc(geo, x, y, radius)
            if found is None:
                return
            (r0, r1, c0, c1), disc = found
            win = self._live[r0:r1, c0:c1]
            win[disc] = np.minimum(win[disc], 0.0)
            self._version += 1

    def wall_distance(self, xy: np.ndarray, dirs: np.ndarray, max_dist: float) -> np.ndarray:
        """How far from each of ``xy`` ((k, 2), map frame) along the unit ``dirs`` ((k, 2)) the first
        wall of the static map is (inf: none within ``max_dist``, or no static map). Only the mapper's
        walls count, not the live layer: that holds the people themselves and whatever else stands about.
        Sampled every half cell, so a wall one cell thick is not stepped over."""
        out = np.full(len(xy), np.inf)
        with self._lock:
            geo, occ = self.geometry, self._static_occ
            if geo is None or occ is None or not len(xy):
                return out
            s = np.arange(0.5 * geo.resolution, max_dist + 1e-9, 0.5 * geo.resolution)
            pts = xy[:, None, :] + s[None, :, None] * dirs[:, None, :]  # (k, n, 2)
            rc = geo.cells(pts.reshape(-1, 2))
            inside = (rc[:, 0] >= 0) & (rc[:, 0] < geo.height) & (rc[:, 1] >= 0) & (rc[:, 1] < geo.width)
            hit = np.zeros(len(rc), bool)
            hit[inside] = occ[rc[inside, 0], rc[inside, 1]]
        hit = hit.reshape(len(xy), len(s))
        # a start already on a mapped obstacle (the map is wrong there, or a track of returns off a
        # door jamb's end) says nothing about the way on: the first wall is the first one after free space
        hit &= ~np.cumprod(hit, axis=1).astype(bool)
        first = hit.argmax(axis=1)
        return np.where(hit.any(axis=1), s[first], out)

    # ------------------------------------------------------------------ combined

    def snapshot(self, ignore: list[tuple[float, float, float]] | None = None) -> CostSnapshot | None:
        """The combined costmap now. ``ignore``: (x, y, radius) discs whose *live* marks are left out —
        people being tracked, who will have moved by the time the robot gets there (the controller
        gives way to them); what the static map has there stays."""
        with self._lock:
            geo = self.geometry
            if geo is None or self._live is None or self._seen is None:
                return None
            live_obs = self._live_obstacles()
            for x, y, rad in ignore or ():
                found = _disc(geo, x, y, rad)
                if found is None:
                    continue
                (r0, r1, c0, c1), disc = found
                if self._static_occ is not None:
                    disc &= ~self._static_occ[r0:r1, c0:c1]
                live_obs[r0:r1, c0:c1] &= ~disc
            seen = self._seen.copy()
            if self._static_occ is not None:
                # the live layer clears the static one only where it is sure (a moved box, a door opened)
                static = self._static_occ & ~(self._live < -0.7)
                obstacle = static | live_obs
                known = self._static_known | seen  # type: ignore[operator]
            else:
                obstacle = live_obs
                known = seen
            version = self._version
            traffic = self._traffic >= 2.0  # type: ignore[operator]
            viewed = self._viewed.copy()  # type: ignore[union-attr]
        snap = build_snapshot(geo, obstacle, known, self, version)
        object.__setattr__(snap, "traffic", traffic)
        object.__setattr__(snap, "viewed", viewed)
        return snap


def _disc(geo: GridGeometry, x: float, y: float, radius: float) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """The grid window (r0, r1, c0, c1) round (x, y) and the mask of its cells within ``radius``; None off the grid."""
    r, c = geo.world_to_cell(x, y)
    k = int(math.ceil(radius / geo.resolution))
    r0, r1, c0, c1 = max(0, r - k), min(geo.height, r + k + 1), max(0, c - k), min(geo.width, c + k + 1)
    if r1 <= r0 or c1 <= c0:
        return None
    rr, cc = np.mgrid[r0:r1, c0:c1]
    return (r0, r1, c0, c1), (rr - r) ** 2 + (cc - c) ** 2 <= k * k


def build_snapshot(geo: GridGeometry, obstacle: np.ndarray, known: np.ndarray, params: Costmap, version: int = 0) -> CostSnapshot:
    """Inflate ``obstacle`` (bool grid) into a cost grid with ``params``' radii."""
    res = geo.resolution
    if obstacle.any():
        clearance = ndimage.distance_transform_edt(~obstacle).astype(np.float32) * res
    else:
        clearance = np.full(obstacle.shape, np.float32(1e6), np.float32)
    inscribed = params.inscribed
    cost = np.exp(-params.cost_scaling * np.maximum(clearance - inscribed, 0.0)).astype(np.float32)
    cost[clearance > params.inflation_radius] = 0.0
    cost *= 0.99
    cost += np.where(known, 0.0, params.unknown_cost).astype(np.float32)
    cost[clearance < inscribed] = np.inf
    free_known = known & ~obstacle
    return CostSnapshot(geo, cost, obstacle, known, free_known, clearance, version)


def grid_from_ascii(rows: list[str], resolution: float = 0.05, origin: tuple[float, float] = (0.0, 0.0)) -> OccupancyGrid:
    """A test/benchmark helper: '#' occupied, '.' free, '?' unknown; the first string is the top row."""
    data = np.array([[100 if ch == "#" else (-1 if ch == "?" else 0) for ch in row] for row in reversed(rows)], np.int8)
    return OccupancyGrid(0.0, resolution, Pose2D(origin[0], origin[1], 0.0), data, 1)
