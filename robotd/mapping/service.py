"""The mapping service: SLAM (or localisation on a saved map) on the bus, in a worker thread.

Subscribes ``bus.scan`` and ``bus.odom``; publishes ``bus.pose`` at odometry
rate (the latest ``map → odom`` correction composed with each new odometry
message, so the pose is as fresh as the wheels) and ``bus.map`` (at most once a
second of wall time, only when it changed). Scans are processed one at a time
in a worker thread; scans that arrive meanwhile are skipped (the bus keeps only
the latest), so a slow CPU maps with fewer scans instead of falling behind.
When the robot is lost on a saved map, the global search for it runs in a
thread of its own (seconds on a large map): tracking goes on meanwhile, and the
search's answer is carried on to the present by the odometry since its scan.

The ``map → odom`` correction is applied smoothly: a loop closure that moves the
map by half a metre reaches the published pose over a second or two (rate
limited), never as a jump the controller would react to.

Command methods (``save_map``, ``load_map``, ``list_maps``, ``new_map``) block
on disk and CPU: the API calls them through ``asyncio.to_thread``. Bad names
raise ``ValueError``, unknown maps ``KeyError``, unreadable maps
``map_files.MapFileError`` (a ``ValueError``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from robotd import messages as m
from robotd.bus import Bus
from robotd.clock import Clock
from robotd.config import Config

from . import map_files
from .grid import ProbabilityGrid
from .localization import Localizer, grid_from_occupancy
from .se2 import between, compose, interpolate, inverse, transform_points, wrap
from .slam import Slam, SlamConfig

log = logging.getLogger("robotd.mapping")


# s: how far past the newest odometry a pose is carried on at its last speed (beyond: held there)
ODOM_EXTRAPOLATE_S = 0.25
ODOM_SPEED_SPAN_S = 0.04  # s: the speed it is carried on at is measured over at least this


def odom_at(t_query, odom_t: np.ndarray, odom_p: np.ndarray, max_ahead: float | None = None) -> np.ndarray:
    """Odometry pose(s) at ``t_query``: interpolated between samples, and past the newest one carried on
    at the speed of its last ``ODOM_SPEED_SPAN_S`` (a constant-twist arc), up to ``max_ahead`` s.

    A scan reaches the mapper at the end of its revolution, before the odometry tick that covers that
    end: in the simulated daemon the newest odometry was 47 ms short of the scan's last beam (median
    over a house exploration; a real LDS stamps its scan at that last beam). Held at the newest pose,
    the last quarter of a scan taken while turning at 0.8 rad/s was de-skewed ~2° wrong, and the map
    warped with it (docs/benchmarks.md, SLAM, "Odometry for the scan's last beams").
    """
    base = interpolate(t_query, odom_t, odom_p)
    max_ahead = ODOM_EXTRAPOLATE_S if max_ahead is None else max_ahead
    if len(odom_t) < 2 or max_ahead <= 0:
        return base
    ahead = np.clip(np.asarray(t_query, float) - odom_t[-1], 0.0, max_ahead)
    if not np.any(ahead > 0):
        return base
    # the speed over at least ODOM_SPEED_SPAN_S: two ticks a millisecond apart (a driver's jitter) would
    # turn an encoder tick's rounding into a speed
    k = int(np.searchsorted(odom_t, odom_t[-1] - ODOM_SPEED_SPAN_S, side="right")) - 1
    k = min(max(k, 0), len(odom_t) - 2)
    dt = float(odom_t[-1] - odom_t[k])
    if dt <= 0:
        return base
    v, _, w = between(odom_p[k], odom_p[-1]) / dt  # body-frame speed (sideways: none, by a wheel base)
    tau = ahead[..., None] if np.ndim(ahead) else ahead
    # the arc driven in tau at (v, w), in the newest pose's frame: chord at half the turn
    step = np.stack([v * tau * np.cos(w * tau / 2), v * tau * np.sin(w * tau / 2), w * tau], axis=-1)
    carried = compose(np.broadcast_to(odom_p[-1], np.shape(step)), step)
    if np.ndim(ahead) == 0:
        return carried.reshape(3)
    carried = carried.reshape(-1, 3)
    return np.where((ahead > 0)[:, None], carried, base)


def deskew(scan: m.Scan, lidar_pose: np.ndarray, odom_t: np.ndarray, odom_p: np.ndarray,
           max_ahead: float | None = None) -> np.ndarray:
    """Valid returns of ``scan`` as points in base_link *at the scan's stamp* (odometry by ``odom_at``, whose
    ``max_ahead`` this passes on: 0 holds the newest pose, the baseline the benches compare with).

    Beam i was measured at ``stamp + i·time_increment``; while the LDS turns
    once (0.2 s) the robot may turn 0.5 rad, so each beam is moved by the
    odometry motion between its own time and the stamp.
    """
    ok = scan.valid
    idx = np.flatnonzero(ok)
    a = scan.angle_min + scan.angle_increment * idx
    r = scan.ranges[idx].astype(np.float64)
    pts = transform_points(lidar_pose, np.stack([r * np.cos(a), r * np.sin(a)], axis=1))
    # time_increment < 0 is a clockwise sensor (LDS) reordered counter-clockwise: beam 0 is the newest
    if scan.time_increment == 0 or len(odom_t) < 2 or len(idx) == 0:
        return pts
    t = scan.stamp + scan.time_increment * idx
    p0 = odom_at(scan.stamp, odom_t, odom_p, max_ahead)
    pi = odom_at(t, odom_t, odom_p, max_ahead)
    rel = between(p0[None, :], pi)  # base at beam time, seen from base at the stamp
    c, s = np.cos(rel[:, 2]), np.sin(rel[:, 2])
    return np.stack([rel[:, 0] + c * pts[:, 0] - s * pts[:, 1], rel[:, 1] + s * pts[:, 0] + c * pts[:, 1]], axis=1)


class _Search:
    """One global relocalisation search, in a thread of its own: on a large map it takes seconds
    (tens of seconds on a Pi), and the scans that arrive meanwhile are still tracked."""

    def __init__(self, loc: Localizer, pts: np.ndarray, odom: np.ndarray) -> None:
        self.loc, self.odom = loc, odom  # odometry at the searched scan: the result is tied to it
        self.result: np.ndarray | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(pts,), name="relocalise", daemon=True)
        self.thread.start()

    def _run(self, pts: np.ndarray) -> None:
        try:
            self.result = self.loc.search(pts)
        except Exception as e:  # reported by the worker that takes the result
            self.error = e

    @property
    def done(self) -> bool:
        return not self.thread.is_alive()


class MappingService:
    # how fast a correction of map → odom may move the published pose
    MAX_CORRECTION_SPEED = 0.4  # m/s
    MAX_CORRECTION_TURN = 0.6  # rad/s
    RELOCALISE_EVERY = 5  # scans between global searches while lost

    def __init__(self, bus: Bus, cfg: Config, clock: Clock) -> None:
        self.bus, self.cfg, self.clock = bus, cfg, clock
        r = cfg.robot
        self.lidar_pose = np.array([r.lidar_x, r.lidar_y, r.lidar_yaw], float)
        self.maps_dir = cfg.data_path() / "maps"
        self._lock = threading.RLock()
        self._slam = Slam(self._slam_cfg())
        self._loc: Localizer | None = None
        self._loc_map: map_files.MapData | None = None
        self.mode = "mapping"  # or "localising"
        self.map_name: str | None = None
        self._odom_t: deque[float] = deque(maxlen=600)
        self._odom_p: deque[tuple[float, float, float]] = deque(maxlen=600)
        self._target = np.zeros(3)  # map ← odom from the latest scan
        self._applied = np.zeros(3)  # what the published pose uses (chases _target)
        self._last_odom_stamp: float | None = None
        self._pending_pose: np.ndarray | None = None  # set by load_map: put the robot here
        self._render: ProbabilityGrid | None = None
        self._render_nodes = 0
        self._render_key = -1
        self._map_dirty = True
        self._map_version = 0
        self.scans_in = 0
        self.scans_done = 0
        self.busy = False  # a scan taken in is still being put in the map
        self.scans_skipped = 0
        self._proc_ms: deque[float] = deque(maxlen=100)
        self._since_reloc = 0
        self._search: _Search | None = None  # the global search running while lost, if any
        self.last_error: str | None = None
        self.moved_aside = self._move_aside_corrupt_maps()

    def _move_aside_corrupt_maps(self) -> list[str]:
        """A saved map that no longer reads (a disk fault, a hand edit) is moved aside at start-up, with a
        log line saying so, rather than stopping the robot from starting or failing later on load."""
        from robotd.storage import quarantine

        moved: list[str] = []
        if not self.maps_dir.is_dir():
            return moved
        for d in sorted(self.maps_dir.iterdir()):
            if not d.is_dir() or not map_files.NAME_RE.match(d.name) or not (d / "map.yaml").exists():
                continue
            try:
                map_files.load_map(d)
            except (map_files.MapFileError, OSError) as e:
                moved.append(str(quarantine(d, f"saved map {d.name!r} does not load: {e}")))
        return moved

    def _slam_cfg(self, max_range: float = 25.0) -> SlamConfig:
        return SlamConfig(resolution=self.cfg.mapping.resolution, max_range=max_range)

    # ------------------------------------------------------------------ asyncio side

    async def run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._odom_loop())
            tg.create_task(self._scan_loop())
            tg.create_task(self._map_loop())

    async def _odom_loop(self) -> None:
        async for od in self.bus.odom.subscribe():
            p = od.pose
            self._odom_t.append(od.stamp)
            self._odom_p.append((p.x, p.y, p.theta))
            self._chase(od.stamp)
            a = self._applied
            pose = compose(a, np.array([p.x, p.y, p.theta]))
            self.bus.pose.publish(
                m.PoseEstimate(
                    od.stamp,
                    m.Pose2D(float(pose[0]), float(pose[1]), float(wrap(pose[2]))),
                    m.Pose2D(float(a[0]), float(a[1]), float(wrap(a[2]))),
                    self.state,
                )
            )

    def _chase(self, stamp: float) -> None:
        """Move the applied correction toward the target at a bounded speed."""
        last, self._last_odom_stamp = self._last_odom_stamp, stamp
        dt = 0.05 if last is None else min(max(stamp - last, 0.0), 0.5)
        d = self._target - self._applied
        d[2] = wrap(d[2])
        dist = math.hypot(d[0], d[1])
        if dist > 2.0 or abs(d[2]) > 1.0:
            self._applied = self._target.copy()  # a relocalisation: nothing to smooth
            return
        lim = self.MAX_CORRECTION_SPEED * dt + 0.002
        if dist > lim:
            d[:2] *= lim / dist
        lim_r = self.MAX_CORRECTION_TURN * dt + 0.002
        d[2] = max(-lim_r, min(lim_r, d[2]))
        self._applied = self._applied + d
        self._applied[2] = wrap(self._applied[2])

    async def _scan_loop(self) -> None:
        seq = self.bus.scan.seq
        while True:
            new_seq, scan = await self.bus.scan.wait_newer(seq)
            # busy from before the scan is counted in until it is in the map (or dropped): who sees every
            # scan counted in and the mapper not busy sees a map with all of them (replays, tests)
            self.busy = True
            try:
                self.scans_in += new_seq - seq
                self.scans_skipped += new_seq - seq - 1
                seq = new_seq
                odom_t = np.array(self._odom_t)
                odom_p = np.array(self._odom_p).reshape(-1, 3)
                if len(odom_t) == 0:
                    continue  # no odometry yet: nothing to anchor the scan to
                await asyncio.to_thread(self._process, scan, odom_t, odom_p)
            except Exception as e:  # keep mapping; the next scan may be fine
                self.last_error = f"{type(e).__name__}: {e}"
                log.exception("mapping step failed")
            finally:
                self.busy = False

    async def _map_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0)  # wall time: at most 1 Hz whatever the sim speed
            if not self._map_dirty:
                continue
            grid = await asyncio.to_thread(self.current_grid)
            if grid is not None:
                self.bus.map.publish(grid)

    # ------------------------------------------------------------------ worker side

    @property
    def state(self) -> str:
        if self.mode == "mapping":
            return "mapping"
        return self._loc.state if self._loc is not None else "lost"

    def _process(self, scan: m.Scan, odom_t: np.ndarray, odom_p: np.ndarray) -> None:
        t0 = time.perf_counter()
        order = np.argsort(odom_t, kind="stable")
        odom_t, odom_p = odom_t[order], odom_p[order]
        pts = deskew(scan, self.lidar_pose, odom_t, odom_p)
        odom = odom_at(scan.stamp, odom_t, odom_p)
        with self._lock:
            if self._pending_pose is not None:
                self._target = compose(self._pending_pose, inverse(odom))
                self._applied = self._target.copy()
                if self.mode == "mapping":
                    self._slam.resume_at(self._pending_pose, odom, scan.stamp)
                self._pending_pose = None
            if self.mode == "mapping":
                if self._slam.stats["scans"] == 0:
                    self._slam.cfg.max_range = min(25.0, float(scan.range_max))
                res = self._slam.add_scan(scan.stamp, pts, odom, origin=self.lidar_pose[:2])
                pose = res.pose
                if res.node is not None:
                    self._map_dirty = True
            else:
                loc = self._loc
                assert loc is not None
                self._take_search(loc)
                predicted = compose(self._target, odom)
                pose, _ = loc.track(pts, predicted)
                if loc.state == "lost":
                    self._since_reloc += 1
                    if self._since_reloc >= self.RELOCALISE_EVERY and self._search is None:
                        self._since_reloc = 0
                        self._search = _Search(loc, pts, odom)
            self._target = compose(pose, inverse(odom))
        self.scans_done += 1
        self._proc_ms.append((time.perf_counter() - t0) * 1e3)

    def _take_search(self, loc: Localizer) -> None:
        """The finished global search's result, if any: where it found the searched scan, carried on to
        now by the odometry since (tracking then checks it against this scan). Worker side, locked."""
        search = self._search
        if search is None or not search.done:
            return
        self._search = None
        if search.loc is not loc or loc.state != "lost":
            return  # another map was loaded meanwhile, or tracking found its own way back
        if search.error is not None:
            log.error("relocalisation on map %s failed: %s: %s", self.map_name, type(search.error).__name__, search.error)
            return
        if loc.twins is not None:
            (ax, ay, _), (bx, by, _) = loc.twins
            log.warning("lost on map %s: the scan fits (%.1f, %.1f) and (%.1f, %.1f) alike; staying lost "
                        "until it sees what tells them apart", self.map_name, ax, ay, bx, by)
        found = search.result
        if found is None:
            return
        self._target = compose(found, inverse(search.odom))
        loc.accept(found)
        log.info("relocalised on map %s at (%.2f, %.2f, %.1f°)", self.map_name, *found[:2], math.degrees(found[2]))

    def current_grid(self) -> m.OccupancyGrid | None:
        """The map as an OccupancyGrid (a new version when it changed since the last call)."""
        with self._lock:
            if self.mode == "localising":
                if self._loc_map is None:
                    return None
                d = self._loc_map
                occ, res, (ox, oy, oth) = d.occupancy, d.resolution, d.origin
            else:
                g = self._rendered()
                if g is None:
                    return None
                occ = g.to_ros()
                res = g.resolution
                ox, oy = g.origin_xy
                oth = 0.0
            self._map_dirty = False
            self._map_version += 1
            return m.OccupancyGrid(self.clock.now(), res, m.Pose2D(ox, oy, oth), occ, self._map_version)

    def _rendered(self) -> ProbabilityGrid | None:
        """The global grid, kept incrementally: new nodes are added; an optimisation re-renders all."""
        s = self._slam
        n = len(s.node_local)
        if n == 0:
            return None
        key = s.stats["optimisations"]
        if self._render is None or key != self._render_key or n < self._render_nodes:
            self._render = ProbabilityGrid(s.cfg.resolution)
            self._render_nodes = 0
            self._render_key = key
        g = self._render
        for k in range(self._render_nodes, n):
            pose = s.graph.poses[k]
            g.insert_scan(transform_points(pose, s.node_origin[k][None])[0],
                          transform_points(pose, s.node_points[k].astype(np.float64)))
        self._render_nodes = n
        return g

    # ------------------------------------------------------------------ commands

    def _map_dir(self, name: str) -> Path:
        return self.maps_dir / map_files.validate_name(name)

    def save_map(self, name: str) -> dict[str, Any]:
        """Write the current map as maps/<name>/ (map.yaml, map.pgm, graph.npz); returns its description."""
        d = self._map_dir(name)
        pose = self.bus.pose.latest
        last = np.array(pose.pose.as_tuple()) if pose is not None else None
        with self._lock:
            if self.mode == "localising":
                assert self._loc_map is not None
                data = self._loc_map
                if last is not None and data.graph is not None:
                    data = map_files.MapData(data.occupancy, data.resolution, data.origin, {**data.graph, "last_pose": last})
            else:
                if not self._slam.node_local:
                    raise ValueError("nothing mapped yet: drive the robot around first")
                self._slam.optimize()
                self._render = None
                g = self._rendered()
                assert g is not None
                ox, oy = g.origin_xy
                data = map_files.MapData(g.to_ros(), g.resolution, (ox, oy, 0.0), self._slam.export_state(last))
        self.maps_dir.mkdir(parents=True, exist_ok=True)
        map_files.save_map(d, data)
        self.map_name = name
        log.info("saved map %s (%dx%d cells) to %s", name, data.occupancy.shape[1], data.occupancy.shape[0], d)
        return self._describe(name, data)

    def load_map(self, name: str, mode: str = "localise") -> dict[str, Any]:
        """Switch to localisation on maps/<name> (``mode="resume"``: keep mapping on top of it).

        The robot is assumed to be where it was when the map was saved (the
        saved last pose); when it is not, tracking fails, the state turns
        ``lost`` and a global search over the map relocalises it.
        """
        if mode not in ("localise", "resume"):
            raise ValueError(f"unknown mode {mode!r}: use 'localise' or 'resume'")
        d = self._map_dir(name)
        if not (d / "map.yaml").exists():
            raise KeyError(f"no map called {name!r}; saved maps: {', '.join(x['name'] for x in self.list_maps()) or 'none'}")
        data = map_files.load_map(d)
        last = np.zeros(3)
        if data.graph is not None and "last_pose" in data.graph:
            last = np.asarray(data.graph["last_pose"], float).reshape(3)
        if mode == "resume":
            if data.graph is None:
                raise ValueError(f"map {name!r} has no pose graph (graph.npz): it can be localised on, not extended")
            try:
                slam = Slam.from_state(data.graph, self._slam_cfg())
            except (KeyError, ValueError) as e:
                raise map_files.MapFileError(f"{d}/graph.npz: {e}") from None
            with self._lock:
                self._slam, self._loc, self._loc_map = slam, None, None
                self.mode = "mapping"
                self._render = None
        else:
            try:
                if data.graph is not None:
                    g = data.graph
                    counts = np.asarray(g["point_counts"], np.int64)
                    offs = np.concatenate([[0], np.cumsum(counts)])
                    pts = np.asarray(g["points"], np.float32)
                    loc = Localizer.from_scans(np.asarray(g["poses"], float), [pts[offs[k]:offs[k + 1]] for k in range(len(counts))],
                                               np.asarray(g["origins"], float), data.resolution)
                else:
                    loc = Localizer(grid_from_occupancy(data.occupancy, data.resolution, data.origin[:2]))
            except KeyError as e:
                raise map_files.MapFileError(f"{d}/graph.npz: missing {e}") from None
            with self._lock:
                self._loc, self._loc_map = loc, data
                self.mode = "localising"
        with self._lock:
            self._pending_pose = last
            self.map_name = name
            self._map_dirty = True
        log.info("loaded map %s (%s)", name, mode)
        return {**self._describe(name, data), "mode": "localising" if mode == "localise" else "mapping",
                "start_pose": [round(float(v), 4) for v in last]}

    def new_map(self) -> dict[str, Any]:
        """Forget the current map and start mapping from the robot's current pose."""
        pose = self.bus.pose.latest
        with self._lock:
            self._slam = Slam(self._slam_cfg())
            self._loc = self._loc_map = None
            self.mode = "mapping"
            self.map_name = None
            self._render = None
            self._map_dirty = True
            if pose is not None:
                self._pending_pose = np.array(pose.pose.as_tuple())
        return {"mode": "mapping"}

    def list_maps(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        if not self.maps_dir.is_dir():
            return out
        for d in sorted(self.maps_dir.iterdir()):
            if not d.is_dir() or not map_files.NAME_RE.match(d.name) or not (d / "map.yaml").exists():
                continue
            try:
                data = map_files.load_map(d, with_graph=False)
                out.append(self._describe(d.name, data, with_graph="graph:" in (d / "map.yaml").read_text()))
            except (map_files.MapFileError, OSError) as e:
                out.append({"name": d.name, "valid": False, "error": str(e)})
        return out

    def _describe(self, name: str, data: map_files.MapData, with_graph: bool | None = None) -> dict[str, Any]:
        d = self.maps_dir / name
        h, w = data.occupancy.shape
        try:
            mtime = (d / "map.yaml").stat().st_mtime
        except OSError:
            mtime = None
        return {
            "name": name,
            "valid": True,
            "path": str(d),
            "width": int(w),
            "height": int(h),
            "resolution": data.resolution,
            "origin": [round(float(v), 6) for v in data.origin],
            "resumable": bool(data.graph is not None) if with_graph is None else with_graph,
            "modified": mtime,
        }

    def status(self) -> dict[str, Any]:
        s = self._slam
        pm = sorted(self._proc_ms)
        out = {
            "enabled": True,
            "state": self.state,
            "mode": self.mode,
            "map": self.map_name,
            "scans_processed": self.scans_done,
            "scans_skipped": self.scans_skipped,
            "step_ms_p50": round(pm[len(pm) // 2], 1) if pm else None,
            "last_error": self.last_error,
        }
        if self.mode == "mapping":
            # revisiting: on mapped ground, localising on the map without adding to it (see mapping.slam)
            out.update(nodes=len(s.node_local), submaps=len(s.submaps), loop_closures=s.stats["loops"],
                       optimisations=s.stats["optimisations"], revisiting=s.revisiting)
        elif self._loc is not None:
            out.update(match_score=None if math.isnan(self._loc.last_score) else round(self._loc.last_score, 3),
                       relocalisations=self._loc.relocalisations, relocalising=self._search is not None)
        return out
