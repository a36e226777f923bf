"""The simulated LDS-01: 360 beams at 1°, 0.12–3.5 m, 5 Hz, raycast in 2D with numpy.

The lidar spins while the robot moves, so each beam is cast from the laser
pose at that beam's own time (interpolated over the revolution from the
physics history). A scan is therefore skewed exactly like a real one, and
the mapper's de-skew (``Scan.time_increment``) has something real to undo.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING

import numpy as np

from drivers.sim.world import World
from robotd.messages import DeviceHealth, Scan

if TYPE_CHECKING:
    from drivers.sim.simulation import Simulation

N_BEAMS = 360
RANGE_MIN = 0.12
RANGE_MAX = 3.5
SCAN_TIME = 0.2


def raycast(world: World, ox: np.ndarray, oy: np.ndarray, angle: np.ndarray, z: float,
            max_range: float = 100.0) -> np.ndarray:
    """Distance (m) from each origin along its world-frame angle to the first surface at height ``z``.

    Rays that hit nothing within ``max_range`` get ``inf``. All inputs are (n,) arrays.
    """
    g = world.geometry
    dx, dy = np.cos(angle), np.sin(angle)
    best = np.full(len(angle), np.inf)
    sel = (g.z0 <= z) & (g.z1 >= z)
    if sel.any():
        p0, e = g.p0[sel], g.e[sel]
        wx = p0[None, :, 0] - ox[:, None]
        wy = p0[None, :, 1] - oy[:, None]
        ex, ey = e[None, :, 0], e[None, :, 1]
        denom = dx[:, None] * ey - dy[:, None] * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / denom
            t = (wx * ey - wy * ex) * inv
            s = (wx * dy[:, None] - wy * dx[:, None]) * inv
        ok = (t > 1e-9) & (s >= 0.0) & (s <= 1.0) & (np.abs(denom) > 1e-12)
        best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    csel = (g.c_z0 <= z) & (g.c_z1 >= z)
    cxy, cr = g.c_xy[csel], g.c_r[csel]
    pxy, pr = world.people_arrays()
    if len(pxy):
        cxy, cr = np.concatenate([cxy, pxy]), np.concatenate([cr, pr])
    if len(cxy):
        wx = ox[:, None] - cxy[None, :, 0]
        wy = oy[:, None] - cxy[None, :, 1]
        b = dx[:, None] * wx + dy[:, None] * wy
        c = wx * wx + wy * wy - cr[None, :] ** 2
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        t1 = -b - sq
        t2 = -b + sq
        # from inside a cylinder (never in practice) the far wall is the hit
        t = np.where(t1 > 1e-9, t1, t2)
        ok = (disc > 0) & (t > 1e-9)
        best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    best[best > max_range] = np.inf
    return best


class SimLidar:
    """``drivers.base.Lidar`` for the simulator. ``fail(True)`` stops scans (health "down")."""

    name = "lidar"

    def __init__(self, sim: Simulation, noise: float, dropout: float, seed: int, z: float) -> None:
        self.sim = sim
        self.noise = noise
        self.dropout = dropout
        self.z = z
        self.rng = np.random.default_rng([seed, 1])
        self.time_increment = SCAN_TIME / N_BEAMS
        self._failed = False
        self._closed = False
        self.scans_published = 0
        self.raycast_seconds = 0.0

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        self._closed = True

    def fail(self, failed: bool = True) -> None:
        """Test hook: a failed lidar stops publishing scans and reports "down"."""
        self._failed = failed

    def health(self) -> DeviceHealth:
        now = self.sim.clock.now()
        counters = {"scans": self.scans_published}
        if self._failed:
            return DeviceHealth(self.name, "down", "simulated lidar failure (no scans)", now, counters)
        return DeviceHealth(self.name, "ok", "simulated LDS-01", now, counters)

    def compute_scan(self, t0: float, history: np.ndarray | None = None) -> Scan:
        """The revolution that starts at clock time ``t0`` (blocking; for a worker thread).

        ``history``: (n, 4) rows of (t, x, y, theta) of base_link in the world; by
        default a snapshot of the simulation's.
        """
        hist = self.sim.history_array() if history is None else history
        times = t0 + self.time_increment * np.arange(N_BEAMS)
        th_hist = np.unwrap(hist[:, 3])
        # clamping at the ends: a beam after the newest physics step uses the newest pose
        x = np.interp(times, hist[:, 0], hist[:, 1])
        y = np.interp(times, hist[:, 0], hist[:, 2])
        th = np.interp(times, hist[:, 0], th_hist)
        rc = self.sim.cfg.robot
        c, s = np.cos(th), np.sin(th)
        lx = x + c * rc.lidar_x - s * rc.lidar_y
        ly = y + s * rc.lidar_x + c * rc.lidar_y
        beam = np.radians(np.arange(N_BEAMS, dtype=np.float64))  # angle_min 0, 1° steps, CCW
        ang = th + rc.lidar_yaw + beam
        t_start = time.perf_counter()
        r = raycast(self.sim.world, lx, ly, ang, self.z, max_range=RANGE_MAX + 1.0)
        self.raycast_seconds += time.perf_counter() - t_start
        if self.noise > 0:
            r = r + self.rng.normal(0.0, self.noise, N_BEAMS)
        if self.dropout > 0:
            r = np.where(self.rng.random(N_BEAMS) < self.dropout, 0.0, r)
        r = np.where((r >= RANGE_MIN) & (r <= RANGE_MAX), r, 0.0).astype(np.float32)
        return Scan(
            stamp=float(t0),
            ranges=r,
            angle_min=0.0,
            angle_increment=math.radians(1.0),
            range_min=RANGE_MIN,
            range_max=RANGE_MAX,
            time_increment=self.time_increment,
            scan_time=SCAN_TIME,
            frame_id="laser",
        )

    async def scans(self) -> AsyncIterator[Scan]:
        clock = self.sim.clock
        t0 = clock.now()
        while not self._closed:
            # a revolution is only complete (and its poses known) at its end
            await clock.sleep_until(t0 + SCAN_TIME)
            for _ in range(50):  # let the physics catch up to the end of the revolution (≤ 50 ms)
                if self.sim.time >= t0 + SCAN_TIME - 0.011 or self._closed:
                    break
                await asyncio.sleep(0.001)
            if self._closed:
                break
            if not self._failed:
                hist = self.sim.history_array()
                scan = await asyncio.to_thread(self.compute_scan, t0, hist)
                self.scans_published += 1
                yield scan
            t0 += SCAN_TIME
            now = clock.now()
            if t0 + SCAN_TIME < now:  # fell behind by a whole revolution: skip ahead, never burst
                t0 = now - SCAN_TIME
