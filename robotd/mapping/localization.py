"""Localisation on a saved map: scan-to-map tracking, no map growth, global relocalisation when lost.

Tracking is the front end's matcher against the whole map (correlative search
in a small window around the odometry prediction, then Gauss–Newton). When
the match score stays low for a while the tracker declares itself ``lost``
and runs a branch-and-bound search over the entire map and all headings; a
match that is good and unambiguous puts it back to ``localising``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .grid import ProbabilityGrid, cast_rays
from .loop_closure import has_twin
from .scan_matcher import MatchGrid, angular_step, coarse_grid, correlative_search, prior_weight, refine, voxel_filter
from .se2 import between, compose, transform_points, wrap


@dataclass
class LocalizerConfig:
    lin_window: float = 0.25
    ang_window: float = math.radians(6.0)
    min_score: float = 0.30  # below this a scan counts as a bad match…
    # …and so does one scoring well below what this map usually gives: a robot carried into
    # a look-alike corridor still "fits" there, only worse than it fitted where it really was
    relative_drop: float = 0.8
    score_memory: float = 0.1  # weight of a new good score in the running mean
    lost_after: int = 8  # consecutive bad matches
    relocalise_score: float = 0.5
    # a global match is refused while another pose at least this far from it (m, or rad in heading)
    # explains the scan within this fraction of its score
    twin_margin: float = 0.08
    twin_radius: float = 1.0
    twin_angle: float = math.radians(20.0)
    relocalise_factor: int = 2  # the global search's grid is this much coarser (0.1 m at 5 cm; 4 was faster
    # but on Intel missed the true place among its peaks once and chose one 24 m off)
    relocalise_peaks: int = 6  # distinct coarse peaks refined on the fine grid…
    coarse_margin: float = 0.25  # …those scoring within this fraction of the best coarse one
    coarse_slack: float = 0.1  # and within twin_margin + this of the best fine score so far
    # the odometry prior and the search's cost for straying from it, as in the mapper's front end
    # (SlamConfig has the reasons): along a bare corridor on a saved map the scan cannot place itself,
    # and with a constant weak prior the map's scan positions held the robot back: 3.3-3.5 m lost over
    # 6 m of a synthetic corridor (odometry alone: < 1 cm; tests/test_mapping_localization.py)
    prior_w_trans: float = 0.6  # 1/m, after a 0.8 m step; firmer for shorter ones
    prior_sigma0: float = 0.01
    prior_sigma_per_m: float = 0.05
    prior_w_rot: float = 0.6
    search_cost_trans: float = 50.0
    voxel: float = 0.05
    search_voxel: float = 0.10
    field_sigma: float = 1.0
    max_range: float = 25.0


def grid_from_occupancy(occ: np.ndarray, resolution: float, origin_xy: tuple[float, float]) -> ProbabilityGrid:
    """A ProbabilityGrid from ROS occupancy data (for maps saved without their scans)."""
    g = ProbabilityGrid(resolution)
    off_c = int(round(origin_xy[0] / resolution))
    off_r = int(round(origin_xy[1] / resolution))
    h, w = occ.shape
    g.ensure(off_r, off_c, off_r + h - 1, off_c + w - 1)
    r0, c0 = off_r - g.offset[0], off_c - g.offset[1]
    sl = (slice(r0, r0 + h), slice(c0, c0 + w))
    lo = np.zeros(occ.shape, np.float32)
    lo[occ > 65] = g.l_max
    lo[(occ >= 0) & (occ < 20)] = g.l_min
    g.logodds[sl] = lo
    g.known[sl] = occ >= 0
    occupied = occ > 65
    g.hits[sl] = occupied.astype(np.float32)  # hit every time seen: frequency 1 (see matching_field)
    g.looks[sl] = occupied.astype(np.uint16)
    g.version += 1
    return g


class Localizer:
    def __init__(self, grid: ProbabilityGrid, cfg: LocalizerConfig | None = None) -> None:
        self.cfg = cfg or LocalizerConfig()
        c = self.cfg
        self.grid = grid
        f = grid.matching_field(c.field_sigma)
        self.match = MatchGrid.build(f, grid.offset, grid.resolution, 1, c.field_sigma)
        self._coarse: MatchGrid | None = None  # a coarse copy of the map, for global relocalisation
        self.state = "localising"
        self.bad = 0
        self.last_score = math.nan
        self.pose: np.ndarray | None = None
        self.relocalisations = 0
        self.ambiguous = 0  # global matches refused for a look-alike elsewhere
        self.twins: tuple[np.ndarray, np.ndarray] | None = None  # the last relocalise()'s refused match and its look-alike
        self.typical: float | None = None  # running mean of good match scores

    @classmethod
    def from_scans(cls, poses: np.ndarray, points: list[np.ndarray], origins: np.ndarray, resolution: float,
                   cfg: LocalizerConfig | None = None) -> Localizer:
        g = ProbabilityGrid(resolution)
        for p, pts, o in zip(poses, points, origins):
            g.insert(cast_rays(transform_points(p, np.asarray(o, float)[None])[0],
                               transform_points(p, np.asarray(pts, float)), resolution, subcell=True))
        return cls(g, cfg)

    def track(self, pts: np.ndarray, predicted: np.ndarray) -> tuple[np.ndarray, float]:
        """The pose for one scan (points in base_link), given the odometry prediction in the map frame."""
        c = self.cfg
        if len(pts) < 10:
            self.pose = predicted
            return predicted, math.nan
        found = correlative_search(self.match, voxel_filter(pts, c.search_voxel), predicted, c.lin_window, c.ang_window,
                                   cost_trans=c.search_cost_trans)
        start = found.pose if found is not None else predicted
        # how far odometry moved it since the last pose (unknown before the first one)
        step = math.hypot(*(predicted[:2] - self.pose[:2])) if self.pose is not None else math.inf
        w_t = prior_weight(c.prior_w_trans, step, c.prior_sigma0, c.prior_sigma_per_m)
        ref = refine(self.match, voxel_filter(pts, c.voxel), start, prior=predicted, w_trans=w_t, w_rot=c.prior_w_rot)
        self.last_score = ref.score
        floor = c.min_score if self.typical is None else max(c.min_score, c.relative_drop * self.typical)
        if ref.score >= floor:
            self.bad = 0
            self.typical = ref.score if self.typical is None else (1 - c.score_memory) * self.typical + c.score_memory * ref.score
            if self.state == "lost":
                self.state = "localising"
            self.pose = ref.pose
            return ref.pose, ref.score
        self.bad += 1
        if self.bad >= c.lost_after:
            self.state = "lost"
        self.pose = predicted
        return predicted, ref.score

    def relocalise(self, pts: np.ndarray) -> np.ndarray | None:
        """``search`` then, if it found the pose, ``accept`` it: the pose, or None when not sure."""
        found = self.search(pts)
        if found is not None:
            self.accept(found)
        return found

    def accept(self, pose: np.ndarray) -> None:
        """Take ``pose`` (from ``search``) as where the robot is: tracking goes on from there."""
        self.relocalisations += 1
        self.typical = None
        self.state = "localising"
        self.bad = 0
        self.pose = np.asarray(pose, float)

    def search(self, pts: np.ndarray) -> np.ndarray | None:
        """Search the whole map at every heading for this scan; the pose, or None when not sure.

        Reads the map only (besides a coarse copy it makes once, ``twins`` and ``ambiguous``), never the
        tracking state, so it may run in a thread beside ``track``: it takes seconds on a large map.

        Coarse to fine: a branch-and-bound over a grid ``relocalise_factor`` times coarser finds
        the best few distinct peaks (each search excluding the peaks before it), the fine grid
        then searches a small window around each. The best fine match wins, unless another
        peak elsewhere scores within ``twin_margin`` of it: a look-alike place (a row of identical
        offices) makes the best pose a guess — Intel's log relocalised 21 m off and tracked
        "well" there. Then it stays lost rather than drive on a coin toss; the next try, from
        elsewhere, may see what tells them apart.
        """
        c = self.cfg
        g = self.grid
        self.twins = None
        if self._coarse is None:
            freq = np.where(g.logodds > 0, g.hit_frequency(), np.float32(0)).astype(np.float32)
            self._coarse = coarse_grid(freq, g.offset, g.resolution, c.relocalise_factor, 6, c.field_sigma)
        h, w = g.shape
        res = g.resolution
        ox, oy = g.origin_xy
        center = np.array([ox + w * res / 2.0, oy + h * res / 2.0, 0.0])
        window = max(w, h) * res / 2.0
        sp = voxel_filter(pts, 0.15)
        zones: list[tuple[float, float, float, float, float]] = []
        step = angular_step(sp, self._coarse.resolution)
        fine = []  # (lattice score on the fine grid, pose), one per coarse peak
        floor, first = c.relocalise_score, None
        for _ in range(c.relocalise_peaks):
            found = correlative_search(self._coarse, sp, center, window, math.pi, min_score=floor, batch=512, exclude=zones)
            if found is None:
                break
            zones.append((found.pose[0], found.pose[1], found.pose[2], c.twin_radius, c.twin_angle))
            # (a window of a few cells: the tracker's own grid, searched exhaustively)
            f = correlative_search(self.match, sp, found.pose, 1.5 * self._coarse.resolution, 1.5 * step, batch=512)
            if f is not None:
                fine.append((f.score, f.pose))
            # later peaks matter only if they might beat the first on the fine grid, or come near the
            # best fine score (coarse and fine scores differ by up to ~0.1: coarse_slack above the margin)
            best_fine = max((t[0] for t in fine), default=0.0)
            first = found.score if first is None else first
            floor = max(floor, (1.0 - c.coarse_margin) * first, (1.0 - c.twin_margin - c.coarse_slack) * best_fine)
        if not fine:
            return None
        fine.sort(key=lambda t: -t[0])
        best, pose = fine[0]
        ref = refine(self.match, voxel_filter(pts, c.voxel), pose)
        if ref.score < c.relocalise_score or has_twin(self.match, sp, ref.pose, best, radius=2.0):
            return None
        for score, other in fine[1:]:
            far = (math.hypot(other[0] - pose[0], other[1] - pose[1]) >= c.twin_radius
                   or abs(float(wrap(other[2] - pose[2]))) >= c.twin_angle)
            if far and score >= (1.0 - c.twin_margin) * best:
                self.ambiguous += 1
                self.twins = (pose, other)
                return None
        return ref.pose
