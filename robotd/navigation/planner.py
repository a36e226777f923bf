"""The global planner: the cheapest 8-connected path on the costmap, then shortcut.

The search is Dijkstra over the grid graph in scipy's compiled
``csgraph.dijkstra`` — A* with a zero heuristic, so it returns the same optimal
path, and a pure-Python A* would hold the GIL for hundreds of milliseconds on a
house-sized grid while the controller and simulator share the interpreter. A
full single-source search also gives the cost-to-reach of *every* cell, which
is what choosing a stand-off pose on a ring or the nearest frontier needs: one
search scores all candidates (``reach()``).

Edge weight = step length × (1 + ``cost_weight`` × mean cell cost), so the path
trades a little length for staying away from walls. The raw staircase path is
then shortcut greedily by line of sight wherever the straight line is no
costlier than the cells it replaces, and resampled at the grid resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from robotd.navigation.costmap import CostSnapshot, GridGeometry

_DIRS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0)))


class PlanningError(Exception):
    """No path: the message says why, for the user. ``goal_blocked``: the goal cell itself is taken
    (a wall, or something standing there now), as against no way to a free goal."""

    def __init__(self, message: str, goal_blocked: bool = False) -> None:
        super().__init__(message)
        self.goal_blocked = goal_blocked


@dataclass(frozen=True)
class Path:
    """Waypoints (n, 2) in the map frame, from start to goal, about one cell apart."""

    points: np.ndarray
    cost: float

    @property
    def length(self) -> float:
        if len(self.points) < 2:
            return 0.0
        return float(np.hypot(*np.diff(self.points, axis=0).T).sum())


@dataclass
class Reach:
    """Cost-to-reach every cell of a window from one start cell (inf = unreachable)."""

    geometry: GridGeometry
    r0: int
    c0: int
    dist: np.ndarray  # (h, w) over the window
    pred: np.ndarray  # (h*w,) predecessor node, -9999 none
    start: tuple[int, int]  # (row, col) in the full grid

    def at(self, row: int, col: int) -> float:
        r, c = row - self.r0, col - self.c0
        if 0 <= r < self.dist.shape[0] and 0 <= c < self.dist.shape[1]:
            return float(self.dist[r, c])
        return math.inf

    def grid(self, shape: tuple[int, int]) -> np.ndarray:
        """The cost-to-reach over the whole grid of ``shape`` (inf outside the window)."""
        out = np.full(shape, np.inf)
        h, w = self.dist.shape
        out[self.r0 : self.r0 + h, self.c0 : self.c0 + w] = self.dist
        return out

    def cells_to(self, row: int, col: int) -> list[tuple[int, int]]:
        w = self.dist.shape[1]
        node = (row - self.r0) * w + (col - self.c0)
        out = []
        while node >= 0:
            out.append((node // w + self.r0, node % w + self.c0))
            node = int(self.pred[node])
        out.reverse()
        return out


class GlobalPlanner:
    def __init__(self, cost_weight: float = 6.0, crop_margin: float = 3.0, start_escape: float = 0.3) -> None:
        self.cost_weight = cost_weight
        self.crop_margin = crop_margin
        self.start_escape = start_escape

    # ------------------------------------------------------------------ search

    def _free_start(self, snap: CostSnapshot, row: int, col: int) -> tuple[int, int]:
        """A robot standing inside the inflated zone (pushed by a person, parked by hand) may still leave it."""
        geo = snap.geometry
        if not geo.inside(row, col):
            raise PlanningError("the robot is outside the costmap (is the pose valid?)")
        if math.isfinite(snap.cost[row, col]):
            return row, col
        k = int(math.ceil(self.start_escape / geo.resolution))
        r0, r1 = max(0, row - k), min(geo.height, row + k + 1)
        c0, c1 = max(0, col - k), min(geo.width, col + k + 1)
        win = np.isfinite(snap.cost[r0:r1, c0:c1])
        if not win.any():
            raise PlanningError("the robot is boxed in by obstacles: clear the way or drive it out by hand")
        rr, cc = np.nonzero(win)
        d = (rr + r0 - row) ** 2 + (cc + c0 - col) ** 2
        i = int(np.argmin(d))
        return int(rr[i] + r0), int(cc[i] + c0)

    def reach(self, snap: CostSnapshot, start_xy: tuple[float, float], targets_xy: list[tuple[float, float]] | None = None) -> Reach:
        """Cost-to-reach from ``start_xy``; a window around start and targets first, the whole grid if that fails."""
        geo = snap.geometry
        row, col = self._free_start(snap, *geo.world_to_cell(*start_xy))
        if targets_xy:
            xs = [start_xy[0]] + [t[0] for t in targets_xy]
            ys = [start_xy[1]] + [t[1] for t in targets_xy]
            m = self.crop_margin
            r0, c0 = geo.world_to_cell(min(xs) - m, min(ys) - m)
            r1, c1 = geo.world_to_cell(max(xs) + m, max(ys) + m)
            r0, c0 = max(0, r0), max(0, c0)
            r1, c1 = min(geo.height, r1 + 1), min(geo.width, c1 + 1)
            reach = self._search(snap, row, col, r0, c0, r1, c1)
            if all(math.isfinite(reach.at(*geo.world_to_cell(*t))) for t in targets_xy):
                return reach
            if (r0, c0, r1, c1) == (0, 0, geo.height, geo.width):
                return reach
        return self._search(snap, row, col, 0, 0, geo.height, geo.width)

    def _search(self, snap: CostSnapshot, row: int, col: int, r0: int, c0: int, r1: int, c1: int) -> Reach:
        cost = snap.cost[r0:r1, c0:c1]
        h, w = cost.shape
        res = snap.geometry.resolution
        ok = np.isfinite(cost)
        idx = np.arange(h * w).reshape(h, w)
        src_l, dst_l, wt_l = [], [], []
        for dr, dc, step in _DIRS:
            a_rows = slice(0, h - dr)
            b_rows = slice(dr, h)
            if dc >= 0:
                a_cols, b_cols = slice(0, w - dc), slice(dc, w)
            else:
                a_cols, b_cols = slice(-dc, w), slice(0, w + dc)
            both = ok[a_rows, a_cols] & ok[b_rows, b_cols]
            ca = cost[a_rows, a_cols][both]
            cb = cost[b_rows, b_cols][both]
            src_l.append(idx[a_rows, a_cols][both])
            dst_l.append(idx[b_rows, b_cols][both])
            wt_l.append(step * res * (1.0 + self.cost_weight * 0.5 * (ca + cb)) + 1e-9)
        src, dst, wt = np.concatenate(src_l), np.concatenate(dst_l), np.concatenate(wt_l)
        graph = csr_matrix((wt, (src, dst)), shape=(h * w, h * w))
        start = (row - r0) * w + (col - c0)
        dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
        return Reach(snap.geometry, r0, c0, dist.reshape(h, w), pred, (row, col))

    # ------------------------------------------------------------------ paths

    def plan(self, snap: CostSnapshot, start_xy: tuple[float, float], goal_xy: tuple[float, float]) -> Path:
        geo = snap.geometry
        gr, gc = geo.world_to_cell(*goal_xy)
        if not geo.inside(gr, gc):
            raise PlanningError(f"the goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is outside the map")
        if not math.isfinite(snap.cost[gr, gc]):
            raise PlanningError(f"the goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is in or too close to an obstacle", goal_blocked=True)
        reach = self.reach(snap, start_xy, [goal_xy])
        return self.path_from(snap, reach, (gr, gc), start_xy, goal_xy)

    def path_from(self, snap: CostSnapshot, reach: Reach, goal_cell: tuple[int, int], start_xy: tuple[float, float], goal_xy: tuple[float, float]) -> Path:
        total = reach.at(*goal_cell)
        if not math.isfinite(total):
            raise PlanningError(f"no path to ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}): it is walled off from the robot")
        cells = reach.cells_to(*goal_cell)
        geo = snap.geometry
        pts = np.array([geo.cell_to_world(r, c) for r, c in cells], np.float64)
        pts[0] = start_xy
        pts[-1] = goal_xy
        pts = self.shortcut(snap, pts)
        return Path(resample(pts, geo.resolution), float(total))

    def _line_cost(self, snap: CostSnapshot, p: np.ndarray, q: np.ndarray) -> float:
        geo = snap.geometry
        n = max(2, int(math.ceil(np.hypot(*(q - p)) / (0.5 * geo.resolution))) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        rc = geo.cells(p + t * (q - p))
        rc[:, 0] = np.clip(rc[:, 0], 0, geo.height - 1)
        rc[:, 1] = np.clip(rc[:, 1], 0, geo.width - 1)
        return float(snap.cost[rc[:, 0], rc[:, 1]].max())

    def shortcut(self, snap: CostSnapshot, pts: np.ndarray) -> np.ndarray:
        """Greedy line-of-sight shortcuts that never pass closer to obstacles than the raw path did."""
        if len(pts) <= 2:
            return pts
        geo = snap.geometry
        rc = geo.cells(pts)
        rc[:, 0] = np.clip(rc[:, 0], 0, geo.height - 1)
        rc[:, 1] = np.clip(rc[:, 1], 0, geo.width - 1)
        along = snap.cost[rc[:, 0], rc[:, 1]].astype(np.float64)
        along[~np.isfinite(along)] = 1.0  # the escape from an inflated start
        out = [pts[0]]
        i, n = 0, len(pts)
        while i < n - 1:
            j_best = i + 1
            seg_max = max(along[i], along[i + 1])
            # the straight line may be as costly as the worst cell it replaces, plus a whisker
            for j in range(i + 2, n):
                seg_max = max(seg_max, along[j])
                if self._line_cost(snap, pts[i], pts[j]) > seg_max + 0.02:
                    break
                j_best = j
            out.append(pts[j_best])
            i = j_best
        return np.array(out)


def resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres along a polyline (ends kept)."""
    if len(pts) < 2:
        return pts.copy()
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 1e-9:
        return pts[:1].copy()
    n = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)
