"""Graph SLAM for a planar robot with a 2D lidar and wheel odometry.

Front end (every scan, in the ``local`` frame, which is continuous like odom):
odometry predicts the pose; a motion filter drops scans taken while standing
still; a correlative search in a small window around the prediction and
Gauss–Newton refinement against the active submap (weighted against the
prediction) give the pose; the scan is inserted into the active submaps.

Back end (every few nodes): finished submaps near the scan are searched for a
loop closure; accepted matches become robust pose-graph edges; the graph is
optimised and the ``map ← local`` correction updated. The map frame starts at
the first scan's odometry pose, so ``map == odom`` until the first correction.

Revisiting (``SlamConfig.revisit``): once a loop closure has put the robot on
ground that finished submaps already explain, scans add no node, no kept
submap and no loop search: the front end tracks as always (its two active
submaps are dropped when full), and every few scans a gated match on the
nearest finished submaps resets the ``map ← local`` correction — pure
localisation, as Cartographer's pure-localisation trimmer and slam_toolbox's
localisation mode do — so memory and CPU grow with the explored area, not
with the hours spent driving around in it. When the finished submaps no
longer explain a scan (a new room, a moved cupboard), it becomes a node again,
tied to where it was last localised, and mapping goes on.

Everything here is synchronous numpy/scipy: the daemon calls it from a worker
thread. One ``Slam`` must not be used from two threads at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .grid import ProbabilityGrid, cast_rays
from .loop_closure import LoopCloser, LoopClosureConfig
from .pose_graph import PoseGraph
from .scan_matcher import MatchGrid, correlative_search, prior_weight, refine, voxel_filter
from .se2 import between, compose, inverse, transform_points, wrap
from .submaps import LoopGridCache, Submap


@dataclass
class SlamConfig:
    resolution: float = 0.05
    max_range: float = 25.0  # m; longer returns are ignored (too sparse to help)
    no_return_free: float = 0.0  # m of free space carved along "no return" beams (0: none)
    scans_per_submap: int = 80
    # motion filter: a scan becomes a node only after this much motion or time
    min_travel: float = 0.10
    min_turn: float = math.radians(3.0)
    max_idle: float = 10.0
    # front end
    local_lin_window: float = 0.12
    local_ang_window: float = math.radians(3.0)
    local_voxel: float = 0.05
    search_voxel: float = 0.10
    local_levels: int = 1  # branch-and-bound levels of the front end's search (1 = exhaustive)
    # the front end's search prefers candidates near the odometry prediction (score ×
    # exp(−(a·|Δt|² + b·Δθ²)), see scan_matcher.correlative_search): without it, in a corridor,
    # where the scan cannot place itself along the axis, it picked a lattice point 1–2 cells off
    search_cost_trans: float = 50.0  # 1/m²: a cell off costs 12 % (docs/benchmarks.md, 2026-12-18)
    search_cost_rot: float = 0.0  # 1/rad²
    field_sigma: float = 1.0  # cells
    prior_w_trans: float = 0.6  # 1/m: pull of the odometry prediction after a long step…
    # …which grows as the step shrinks: odometry error grows with distance driven, so a
    # robot turning on the spot knows its position far better than one that drove 0.7 m
    # m: odometry translation uncertainty at zero travel (0: off, constant weight); 0.01: house sim
    # 10 m relations 0.033 -> 0.018 m, every log's 1 s relations -3 mm (docs/benchmarks.md, 2026-12-18)
    prior_sigma0: float = 0.01
    prior_sigma_per_m: float = 0.05  # m per m travelled
    prior_w_rot: float = 0.6  # 1/rad
    min_track_score: float = 0.15  # below: trust odometry instead
    # Points near the range limit are not matched: the submap's walls end where
    # earlier scans' range ended, and a point just past such an edge is pulled
    # back onto it, which drags the pose backwards along a corridor.
    match_range_fraction: float = 0.8
    # back end
    # a loop search every this many nodes, or sooner once the robot has driven loop_spacing m since
    # the last one: nodes are as far apart as the motion filter or the log makes them (Freiburg 79:
    # 0.14 m; the Intel log keeps a scan every 0.55 m), and a place passed is a chance to close
    loop_every: int = 2
    loop_spacing: float = 0.3  # m (0: by node count only)
    loop_radius: float = 12.0  # m: submap centres at most this far from the scan are candidates
    loop_max_candidates: int = 3
    loop_min_travel: float = 5.0  # m travelled since a submap's last scan before it is a loop candidate
    prune_sigma: float = 5.0  # loop edges left this many std off after optimising are dropped
    # A loop closure may move the scan away from where the graph believes it is by at
    # most the drift the front end can have accumulated since it last saw that place:
    # a match in a look-alike room further away is rejected however well it scores.
    # m, at no travel: 0.5 let ~9 edges onto a look-alike 0.5-0.6 m away on Freiburg 79 s1 right after
    # a closure (ATE 0.164 m; 0.088 m at 0.3); Intel s1-s3 and Freiburg s2-s3 unchanged or better
    loop_max_shift: float = 0.3
    loop_shift_per_m: float = 0.05  # m per m travelled since the submap
    loop_max_turn: float = math.radians(3.0)
    loop_turn_per_m: float = math.radians(0.5)
    optimize_every: int = 10  # nodes between optimisations (when there are new loop edges)
    seq_sigma: tuple[float, float] = (0.02, math.radians(0.5))
    # (m per m, rad per m) and rad per rad: when set, a sequential edge's σ is seq_sigma plus these
    # times its step, so the chain is as stiff as the front end is accurate over that step
    seq_sigma_per_m: tuple[float, float] | None = None
    seq_sigma_per_rad: float = 0.0
    loop_sigma: tuple[float, float] = (0.05, math.radians(1.0))
    loop: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    grow_map: bool = True
    subcell_hits: bool = True  # see grid.cast_rays
    # revisiting (see the module docstring): a finished submap must explain this fraction of a
    # scan's points (each within a couple of cells of a wall it saw) to start revisiting…
    revisit: bool = True
    # a submap is revisited only once loop closures onto it have come from this many metres of
    # driving: the first pass back over a place still corrects the map (Intel: 10 m relations
    # 0.118 → 0.129 m and ATE 0.095 → 0.111 m when revisiting began at the first closure)
    revisit_after: float = 10.0
    revisit_enter: float = 0.9
    revisit_keep: float = 0.8  # …and the nearby finished submaps this fraction to go on (below: map again)
    revisit_field_frac: float = 0.05  # "near a wall": matching field above this fraction of its peak
    revisit_every: int = 3  # scans (past the motion filter) between matches on the old map while revisiting
    revisit_window: float = 0.3  # m, ± around the current estimate for those matches…
    revisit_ang_window: float = math.radians(6.0)  # …and rad
    revisit_max_unmatched: float = 3.0  # m driven with no accepted match on the old map: map again
    loop_grid_cache: int = 12  # finished submaps whose loop-closure pyramid is kept built


@dataclass
class _Revisit:
    submap: Submap  # finished submap of the latest accepted match: revisiting scans are anchored to it
    at: tuple[np.ndarray, np.ndarray] | None = None  # (local pose, pose in that submap) of that match
    last_local: np.ndarray | None = None
    scans: int = 0
    travel: float = 0.0  # m driven while revisiting
    unmatched: float = 0.0  # m driven since the latest accepted match
    node: int = -1  # the node revisiting scans are placed from (-1: the submap's anchor)


@dataclass
class StepResult:
    stamp: float
    local: np.ndarray  # pose in the local frame
    pose: np.ndarray  # pose in the map frame (current estimate)
    node: int | None  # node id when the scan was kept
    score: float  # front-end match score (nan when not matched)
    # (node id, pose relative to that node): where the scan is once the graph has moved,
    # ``Slam.anchored_pose(anchor)``; the node is the latest one, or the anchor of the
    # submap a revisiting scan was tracked on
    anchor: tuple[int, np.ndarray] | None = None


class Slam:
    def __init__(self, cfg: SlamConfig | None = None) -> None:
        self.cfg = cfg or SlamConfig()
        c = self.cfg
        self.graph = PoseGraph()
        self.loop_closer = LoopCloser(c.loop)
        self.submaps: list[Submap] = []
        self.active: list[Submap] = []
        self.node_local: list[np.ndarray] = []
        self.node_stamp: list[float] = []
        self.node_scan: list[int] = []  # index of the scan (in add_scan order) each node came from
        self.node_points: list[np.ndarray] = []  # float32, base frame, range-limited
        self.node_origin: list[np.ndarray] = []  # sensor origin in base frame
        self.node_submaps: list[list[int]] = []
        self.correction = np.zeros(3)  # map ← local
        self.correction_version = 0
        self._last_odom: np.ndarray | None = None
        self._last_local: np.ndarray | None = None
        self._last_node_odom: np.ndarray | None = None
        self._last_node_stamp = -math.inf
        self.node_travel: list[float] = []  # path length (local frame) up to each node
        self._loop_edges_pending = 0
        self._nodes_since_opt = 0
        self._last_loop_node, self._last_loop_travel = 0, 0.0  # node and node_travel of the last loop search
        self._anchored_travel: float | None = None  # node_travel when loop closures last corrected the graph
        self.loop_grids = LoopGridCache(c.loop_grid_cache)
        self._revisit: _Revisit | None = None
        # already localised to within the window: a look-alike further away than it cannot be chosen,
        # so the ambiguity probe (the loop closer's costliest step) need not reach metres
        self._revisit_closer = LoopCloser(replace(c.loop, lin_window=c.revisit_window, ang_window=c.revisit_ang_window,
                                                  ambiguity_radius=2.0 * c.revisit_window))
        # (submap, local pose, pose in the submap) of the last match when a revisit ended
        self._left: tuple[Submap, np.ndarray, np.ndarray] | None = None
        self._travel_carry = 0.0  # m driven while revisiting, credited to the next node
        self.stats = {"scans": 0, "nodes": 0, "loops": 0, "optimisations": 0, "lost": 0,
                      "revisit_scans": 0, "revisits": 0}

    # ---- front end ------------------------------------------------------------------------

    def add_scan(self, stamp: float, points: np.ndarray, odom: np.ndarray, origin=(0.0, 0.0)) -> StepResult:
        """One scan: ``points`` (k, 2) in base_link at ``stamp`` (de-skewed), ``odom`` the odom pose then.

        ``origin`` is the lidar's position in base_link (rays start there).
        """
        c = self.cfg
        self.stats["scans"] += 1
        odom = np.asarray(odom, float)
        r = np.hypot(points[:, 0] - origin[0], points[:, 1] - origin[1])
        pts = points[r <= c.max_range]
        if self._last_local is None:
            predicted = odom.copy()
        else:
            predicted = compose(self._last_local, between(self._last_odom, odom))
        self._last_odom = odom
        if self.node_local and not self._moved_enough(stamp, odom):
            self._last_local = predicted
            return StepResult(stamp, predicted, compose(self.correction, predicted), None, math.nan, self._anchor(predicted))
        rr = r[r <= c.max_range]
        step = 0.0 if self._last_node_odom is None else float(np.hypot(*between(self._last_node_odom, odom)[:2]))
        local, score = self._match(pts[rr <= c.match_range_fraction * c.max_range], predicted, step)
        self._last_local = local
        self._last_node_odom = odom
        self._last_node_stamp = stamp
        if self._revisit is not None and self._revisit_step(local, pts):
            # the front end still needs its submaps filled; they are the only thing that grows
            self._insert_into_submaps(None, local, pts, np.asarray(origin, float))
            return StepResult(stamp, local, compose(self.correction, local), None, score, self._anchor(local))
        node = self._add_node(stamp, local, pts, np.asarray(origin, float))
        self._tie_to_left_submap(node)
        optimised = self.stats["optimisations"]
        self._back_end(node)
        if self.stats["optimisations"] != optimised:
            self._maybe_start_revisit(node, pts)
        return StepResult(stamp, local, compose(self.correction, local), node, score, self._anchor(local))

    def _moved_enough(self, stamp: float, odom: np.ndarray) -> bool:
        c = self.cfg
        if self._last_node_odom is None:
            return True
        d = between(self._last_node_odom, odom)
        return (
            math.hypot(d[0], d[1]) >= c.min_travel
            or abs(d[2]) >= c.min_turn
            or stamp - self._last_node_stamp >= c.max_idle
        )

    def _match(self, pts: np.ndarray, predicted: np.ndarray, step: float = math.inf,
               grid: MatchGrid | None = None) -> tuple[np.ndarray, float]:
        """The scan's pose against the active submap (or ``grid``, in that grid's frame)."""
        c = self.cfg
        if len(pts) < 10 or (grid is None and (not self.active or self.active[0].num_scans == 0)):
            return predicted, math.nan
        mg = grid if grid is not None else self.active[0].match_grid(c.field_sigma, c.local_levels)
        coarse = voxel_filter(pts, c.search_voxel)
        found = correlative_search(mg, coarse, predicted, c.local_lin_window, c.local_ang_window,
                                   cost_trans=c.search_cost_trans, cost_rot=c.search_cost_rot)
        start = found.pose if found is not None else predicted
        fine = voxel_filter(pts, c.local_voxel)
        w_t = prior_weight(c.prior_w_trans, step, c.prior_sigma0, c.prior_sigma_per_m)  # firmer for short steps
        ref = refine(mg, fine, start, prior=predicted, w_trans=w_t, w_rot=c.prior_w_rot)
        if ref.score < c.min_track_score:
            self.stats["lost"] += 1
            return predicted, ref.score
        return ref.pose, ref.score

    def _add_node(self, stamp: float, local: np.ndarray, pts: np.ndarray, origin: np.ndarray) -> int:
        c = self.cfg
        node = self.graph.add_node(compose(self.correction, local))
        if self.node_local:
            prev = len(self.node_local) - 1
            # after a restart the link to the saved last pose is only a belief: weak and robust
            weak = getattr(self, "_resume_link", False)
            z = between(self.node_local[prev], local)
            sigma = c.seq_sigma
            if c.seq_sigma_per_m is not None:
                d = math.hypot(z[0], z[1])
                sigma = (c.seq_sigma[0] + c.seq_sigma_per_m[0] * d,
                         c.seq_sigma[1] + c.seq_sigma_per_m[1] * d + c.seq_sigma_per_rad * abs(z[2]))
            self.graph.add_edge(prev, node, z, (0.5, 0.3) if weak else sigma, robust=weak)
            self._resume_link = False
        step = float(np.hypot(*(local[:2] - self.node_local[-1][:2]))) if self.node_local else 0.0
        if self._travel_carry:
            step, self._travel_carry = self._travel_carry, 0.0  # the way driven while revisiting, not the chord
        self.node_travel.append((self.node_travel[-1] if self.node_travel else 0.0) + step)
        self.node_local.append(local)
        self.node_stamp.append(stamp)
        self.node_scan.append(self.stats["scans"] - 1)
        self.node_points.append(pts.astype(np.float32))
        self.node_origin.append(origin)
        self.stats["nodes"] += 1
        if c.grow_map:
            self._insert_into_submaps(node, local, pts, origin)
        return node

    def _insert_into_submaps(self, node: int | None, local: np.ndarray, pts: np.ndarray, origin: np.ndarray) -> None:
        """Insert a scan into the active submaps; ``node`` None: a revisiting scan, which is no node.

        A submap started while revisiting is temporary (no index, no anchor): it is
        dropped when full, unless mapping resumes first — then the first new node
        anchors it (its scans are in the local frame, rigidly tied to that node's).
        """
        c = self.cfg
        if node is not None:
            for sm in self.active:
                if sm.anchor_node < 0:
                    sm.anchor_node, sm.anchor_local, sm.index = node, np.asarray(local, float), len(self.submaps)
                    self.submaps.append(sm)
        if not self.active or (len(self.active) == 1 and self.active[0].num_scans >= c.scans_per_submap // 2):
            if node is None:
                sm = Submap(-1, -1, local, c.resolution, cache=self.loop_grids)
            else:
                sm = Submap(len(self.submaps), node, local, c.resolution, cache=self.loop_grids)
                self.submaps.append(sm)
            self.active.append(sm)
        world = transform_points(local, pts)
        o = transform_points(local, origin[None])[0]
        rays = cast_rays(o, world, c.resolution, subcell=c.subcell_hits)
        ids = []
        for sm in self.active:
            sm.insert(node, local, rays)
            ids.append(sm.index)
        if node is not None:
            self.node_submaps.append(ids)
        if self.active[0].num_scans >= c.scans_per_submap:
            done = self.active.pop(0)
            if done.anchor_node >= 0:
                done.finish()

    # ---- back end -------------------------------------------------------------------------

    def _submap_global(self, sm: Submap) -> np.ndarray:
        return sm.global_pose(self.graph.poses[sm.anchor_node])

    def _back_end(self, node: int) -> None:
        c = self.cfg
        self._nodes_since_opt += 1
        here = self.node_travel[node]
        if (node - self._last_loop_node >= c.loop_every
                or (c.loop_spacing > 0 and here - self._last_loop_travel >= c.loop_spacing)):
            self._last_loop_node, self._last_loop_travel = node, here
            self._search_loops(node)
        # a big graph is optimised less often (each solve costs more), so the cost per node stays flat
        every = max(c.optimize_every, len(self.node_local) // 50)
        if self._loop_edges_pending and self._nodes_since_opt >= every:
            self.optimize()

    def _search_loops(self, node: int) -> int:
        c = self.cfg
        # recent submaps are the front end's business; matching against them only
        # risks sliding along the corridor the robot is driving down
        here = self.node_travel[node]
        finished = [s for s in self.submaps if s.finished and here - self.node_travel[s.nodes[-1]] >= c.loop_min_travel]
        if not finished:
            return 0
        x = self.graph.poses[node]
        cands = []
        for sm in finished:
            g = self._submap_global(sm)
            cxy = compose(g, np.array([*sm.center_local, 0.0]))[:2]
            d = math.hypot(cxy[0] - x[0], cxy[1] - x[1])
            if d <= c.loop_radius:
                cands.append((d, sm, g))
        cands.sort(key=lambda t: t[0])
        pts = self.node_points[node].astype(np.float64)
        p_search = voxel_filter(pts, c.loop.voxel)
        p_refine = voxel_filter(pts, c.local_voxel)
        added = 0
        for _, sm, g in cands[: c.loop_max_candidates]:
            guess = compose(inverse(g), x)
            # the drift to allow for is what accumulated since loop closures last corrected the
            # graph, not since the submap was built: a robot that closed a loop a few metres ago
            # knows where it is, and a look-alike place 2.5 m away must not pull it there
            travel = here - self.node_travel[sm.nodes[-1]]
            if self._anchored_travel is not None:
                travel = min(travel, here - self._anchored_travel)
            max_shift = c.loop_max_shift + c.loop_shift_per_m * travel
            max_turn = c.loop_max_turn + c.loop_turn_per_m * travel
            # nothing further off than that is accepted, so nothing further off is searched: right
            # after a closure the window is ±0.3 m, ±3° instead of ±3 m, ±20° (Freiburg 79: most searches)
            m = self.loop_closer.match(sm, p_search, p_refine, guess, lin_window=max_shift, ang_window=max_turn)
            if m is None:
                continue
            shift = between(guess, m.pose)
            if (math.hypot(shift[0], shift[1]) > max_shift
                    or abs(shift[2]) > max_turn):
                self.loop_closer._reject("implausible")
                continue
            # tie the match to the submap node nearest to it, not to the anchor: the submap
            # is only as rigid as the front end was while building it, and the drift that
            # accumulated between the anchor and the matched place would enter the edge
            near = self._nearest_node(sm, m.pose)
            z = between(self.node_local[near], m.pose)
            self.graph.add_edge(near, node, z, c.loop_sigma, robust=True)
            added += 1
        self._loop_edges_pending += added
        self.stats["loops"] += added
        return added

    def optimize(self) -> dict:
        rv = self._revisit
        held = self.graph.poses[self._revisit_node(rv)].copy() if rv is not None else None
        info = self.graph.optimize()
        # a false loop closure that survived the gates shows up as an edge the
        # optimised graph cannot satisfy: drop such edges and solve again
        for _ in range(3):
            err = self.graph.edge_errors()
            bad = [k for k, e in enumerate(self.graph.edges) if e.robust and err[k] > self.cfg.prune_sigma]
            if not bad:
                break
            drop = set(bad)
            self.graph.edges = [e for k, e in enumerate(self.graph.edges) if k not in drop]
            self.stats["loops_pruned"] = self.stats.get("loops_pruned", 0) + len(bad)
            info = self.graph.optimize()
        if self._loop_edges_pending and self.node_travel:
            self._anchored_travel = self.node_travel[-1]
        self._loop_edges_pending = 0
        self._nodes_since_opt = 0
        self.stats["optimisations"] += 1
        last = len(self.node_local) - 1
        if rv is not None:
            # revisiting (a map save optimises): the robot was localised on that submap, not at the
            # last node (which may be far behind); it moves with the submap
            self.correction = compose(compose(self.graph.poses[self._revisit_node(rv)], inverse(held)), self.correction)
            self.correction_version += 1
        elif last >= 0:
            self.correction = compose(self.graph.poses[last], inverse(self.node_local[last]))
            self.correction_version += 1
        return info

    # ---- revisiting -----------------------------------------------------------------------

    @property
    def revisiting(self) -> bool:
        """True while the robot drives on mapped ground: scans add no node and no kept submap."""
        return self._revisit is not None

    def _view(self, sm: Submap) -> tuple[MatchGrid, float]:
        """``sm``'s loop-closure grid and the field value above which a point counts as near a wall."""
        lg = sm.loop_grid(self.cfg.loop.field_sigma, self.cfg.loop.levels)
        return lg, self.cfg.revisit_field_frac * float(lg.pyramid[0].max())

    @staticmethod
    def _explained(mg: MatchGrid, near_wall: float, pts: np.ndarray, pose: np.ndarray) -> float:
        """Fraction of the scan's points that fall near a wall the submap saw (scan at ``pose``, submap frame)."""
        if len(pts) == 0 or near_wall <= 0:
            return 0.0
        p0 = mg.pyramid[0]
        h, w = p0.shape
        world = transform_points(pose, pts)
        rows = np.floor(world[:, 1] / mg.resolution).astype(np.int64) - mg.offset[0] + 1  # +1: the padding
        cols = np.floor(world[:, 0] / mg.resolution).astype(np.int64) - mg.offset[1] + 1
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        v = np.zeros(len(pts), np.float32)
        v[inside] = p0[rows[inside], cols[inside]]
        return float((v > near_wall).mean())

    def _revisit_candidates(self, map_pose: np.ndarray, k: int = 2) -> list[Submap]:
        """The ``k`` finished submaps whose centres are nearest the robot (within lidar range)."""
        c = self.cfg
        cands = []
        for sm in self.submaps:
            if not sm.finished or sm.num_scans < c.scans_per_submap // 2:
                continue
            cxy = compose(self._submap_global(sm), np.array([*sm.center_local, 0.0]))[:2]
            d = math.hypot(cxy[0] - map_pose[0], cxy[1] - map_pose[1])
            if d <= c.max_range:
                cands.append((d, sm))
        cands.sort(key=lambda t: t[0])
        return [sm for _, sm in cands[:k]]

    def _closed_over(self, sm: Submap) -> float:
        """Metres driven between the first and the latest surviving loop closure onto ``sm``."""
        mine = set(sm.nodes)
        at = [self.node_travel[e.j] for e in self.graph.edges if e.robust and e.i in mine and e.j not in mine]
        return max(at) - min(at) if at else 0.0

    def _maybe_start_revisit(self, node: int, pts: np.ndarray) -> None:
        """After an optimisation that kept a loop closure of a recent node: is the robot on mapped ground?"""
        c = self.cfg
        if not (c.revisit and c.grow_map) or self._revisit is not None:
            return
        recent = node - 2 * max(c.optimize_every, len(self.node_local) // 50)
        err = self.graph.edge_errors()
        if not any(e.robust and e.j >= recent and err[k] < 3.0 for k, e in enumerate(self.graph.edges)):
            return
        x = self.graph.poses[node]
        best, best_e = None, c.revisit_enter
        for sm in self._revisit_candidates(x):
            if self._closed_over(sm) < c.revisit_after:
                continue
            mg, near_wall = self._view(sm)
            e = self._explained(mg, near_wall, pts, compose(inverse(self._submap_global(sm)), x))
            if e >= best_e:
                best, best_e = sm, e
        if best is not None:
            self._revisit = _Revisit(best, last_local=self.node_local[node].copy())
            self.stats["revisits"] += 1

    def _revisit_step(self, local: np.ndarray, pts: np.ndarray) -> bool:
        """Localise a revisiting scan on the old map now and then; False when it must become a node again.

        The front end tracks as always; every ``revisit_every`` scans the scan is
        matched on the nearest finished submaps with the loop closer's gates
        (score, covariance, corridor, look-alikes) in a small window, and an
        accepted match resets the ``map ← local`` correction. Revisiting ends when
        those submaps explain too little of the scan (new ground: map it) or no
        match has been accepted for ``revisit_max_unmatched`` metres.
        """
        c = self.cfg
        rv = self._revisit
        assert rv is not None
        d = 0.0 if rv.last_local is None else float(np.hypot(*(local[:2] - rv.last_local[:2])))
        rv.last_local = local
        rv.travel += d
        rv.unmatched += d
        rv.scans += 1
        if rv.scans % c.revisit_every == 0:
            explained = self._relocate(rv, local, pts)
            if explained < c.revisit_keep or rv.unmatched > c.revisit_max_unmatched:
                self._revisit = None
                self._left = None if rv.at is None else (rv.submap, *rv.at)
                self._travel_carry = rv.travel
                self._resume_link = True  # the chain from the node before revisiting: a weak, robust link
                return False
        self.stats["revisit_scans"] += 1
        return True

    def _relocate(self, rv: _Revisit, local: np.ndarray, pts: np.ndarray) -> float:
        """Match the scan on the nearby finished submaps; apply an accepted match. Returns the best explained fraction."""
        c = self.cfg
        x = compose(self.correction, local)
        best_e, accepted = 0.0, None
        p_search, p_refine = voxel_filter(pts, c.loop.voxel), voxel_filter(pts, c.local_voxel)
        for sm in self._revisit_candidates(x):
            guess = compose(inverse(self._submap_global(sm)), x)
            m = self._revisit_closer.match(sm, p_search, p_refine, guess)
            mg, near_wall = self._view(sm)
            e = self._explained(mg, near_wall, pts, m.pose if m is not None else guess)
            best_e = max(best_e, e)
            if m is not None and (accepted is None or e > accepted[2]):
                accepted = (sm, m.pose, e)
        if accepted is not None:
            sm, pose_s, _ = accepted
            # placed from the submap's node nearest the match, as a loop edge is tied: the submap is only
            # as rigid as the front end was while building it (Intel's keyframes: 80 scans, ~40 m), and the
            # graph has since corrected each of its nodes
            near = self._nearest_node(sm, pose_s)
            self.correction = compose(compose(self.graph.poses[near], between(self.node_local[near], pose_s)), inverse(local))
            self.correction_version += 1
            rv.submap, rv.node, rv.at, rv.unmatched = sm, near, (local.copy(), pose_s), 0.0
        return best_e

    def _nearest_node(self, sm: Submap, pose_s: np.ndarray) -> int:
        """The node of ``sm`` nearest ``pose_s`` (the submap's frame, which node_local shares)."""
        return min(sm.nodes, key=lambda k: float(np.hypot(*(self.node_local[k][:2] - pose_s[:2]))))

    @staticmethod
    def _revisit_node(rv: _Revisit) -> int:
        return rv.node if rv.node >= 0 else rv.submap.anchor_node

    def _tie_to_left_submap(self, node: int) -> None:
        """The first node after revisiting: a loop-closure-like edge from where it was last localised."""
        if self._left is None:
            return
        sm, at_local, at_submap = self._left
        self._left = None
        # that match, then the front end's motion since: both short and accurate
        pose_s = compose(at_submap, between(at_local, self.node_local[node]))
        near = self._nearest_node(sm, pose_s)
        self.graph.add_edge(near, node, between(self.node_local[near], pose_s), self.cfg.loop_sigma, robust=True)
        self._loop_edges_pending += 1

    def _anchor(self, local: np.ndarray) -> tuple[int, np.ndarray] | None:
        rv = self._revisit
        if rv is not None:
            # the graph does not move while revisiting: the map pose now, relative to the submap's anchor
            k = self._revisit_node(rv)
            return k, between(self.graph.poses[k], compose(self.correction, local))
        if not self.node_local:
            return None
        last = len(self.node_local) - 1
        return last, between(self.node_local[last], local)

    def anchored_pose(self, anchor: tuple[int, np.ndarray]) -> np.ndarray:
        """Map-frame pose of a scan from its ``StepResult.anchor``, with the graph as it is now."""
        k, rel = anchor
        return compose(self.graph.poses[k], rel)

    def memory_bytes(self) -> dict[str, int]:
        """Array bytes held by the map, by part (for benchmarks and tests: these grow with the explored area)."""
        return {
            "submaps": sum(sm.nbytes() for sm in self.submaps) + sum(sm.nbytes() for sm in self.active if sm.anchor_node < 0),
            "node_points": sum(p.nbytes for p in self.node_points),
            "graph": self.graph.poses.nbytes + len(self.graph.edges) * (3 + 2 + 2) * 8,
        }

    # ---- outputs --------------------------------------------------------------------------

    def node_poses(self) -> np.ndarray:
        return self.graph.poses.copy()

    def pose_of(self, local: np.ndarray, node_hint: int | None = None) -> np.ndarray:
        return compose(self.correction, local)

    def render(self, resolution: float | None = None) -> ProbabilityGrid:
        """The whole map: every node's scan re-inserted at its optimised pose."""
        res = resolution or self.cfg.resolution
        g = ProbabilityGrid(res)
        for pose, pts, o in zip(self.graph.poses, self.node_points, self.node_origin):
            world = transform_points(pose, pts.astype(np.float64))
            g.insert_scan(transform_points(pose, o[None])[0], world)
        return g

    # ---- persistence ----------------------------------------------------------------------

    def export_state(self, last_pose: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Everything needed to resume mapping, as plain arrays (for ``np.savez``)."""
        n = len(self.node_local)
        lens = np.array([len(p) for p in self.node_points], np.int64)
        pts = np.concatenate(self.node_points) if n else np.zeros((0, 2), np.float32)
        e = self.graph.edges
        return {
            "format": np.array([1]),
            "resolution": np.array([self.cfg.resolution]),
            "poses": self.graph.poses.copy(),
            "stamps": np.array(self.node_stamp, float),
            "origins": np.array(self.node_origin, float).reshape(n, 2),
            "point_counts": lens,
            "points": pts.astype(np.float32),
            "edge_ij": np.array([[x.i, x.j] for x in e], np.int64).reshape(-1, 2),
            "edge_z": np.array([x.z for x in e], float).reshape(-1, 3),
            "edge_sigma": np.array([x.sigma for x in e], float).reshape(-1, 2),
            "edge_robust": np.array([x.robust for x in e], bool),
            "last_pose": np.asarray(last_pose if last_pose is not None else (self.graph.poses[-1] if n else np.zeros(3)), float),
        }

    @classmethod
    def from_state(cls, state: dict[str, np.ndarray], cfg: SlamConfig | None = None) -> Slam:
        """Rebuild a mapper from ``export_state``: the old map as finished submaps, ready to extend.

        The local frame of the new session is the saved map frame, so the
        correction starts at identity; the caller sets the first odometry
        prediction from the saved ``last_pose``.
        """
        slam = cls(cfg)
        c = slam.cfg
        poses = np.asarray(state["poses"], float).reshape(-1, 3)
        counts = np.asarray(state["point_counts"], np.int64)
        pts = np.asarray(state["points"], np.float32).reshape(-1, 2)
        if counts.sum() != len(pts) or len(counts) != len(poses):
            raise ValueError("pose graph file is inconsistent (point counts do not match)")
        offs = np.concatenate([[0], np.cumsum(counts)])
        origins = np.asarray(state["origins"], float).reshape(-1, 2)
        stamps = np.asarray(state["stamps"], float)
        for k in range(len(poses)):
            p = pts[offs[k] : offs[k + 1]].astype(np.float64)
            slam._add_node(float(stamps[k]), poses[k], p, origins[k])
            slam.graph.edges.clear()  # edges come from the file, not from re-adding
        for (i, j), z, sg, rb in zip(state["edge_ij"], state["edge_z"], state["edge_sigma"], state["edge_robust"]):
            slam.graph.add_edge(int(i), int(j), z, (float(sg[0]), float(sg[1])), bool(rb))
        slam.graph.poses = poses.copy()
        slam.node_scan = [-1] * len(poses)
        slam.stats["nodes"] = len(poses)
        return slam

    def resume_at(self, pose: np.ndarray, odom: np.ndarray, stamp: float) -> None:
        """Continue mapping with the robot at ``pose`` (map frame) when odometry reads ``odom``."""
        self._last_local = compose(inverse(self.correction), np.asarray(pose, float))
        self._last_odom = np.asarray(odom, float)
        self._last_node_odom = None
        self._last_node_stamp = -math.inf
        self._resume_link = True
