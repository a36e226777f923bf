"""Replay devices: a recording (MCAP) or a CARMEN log plays the part of the lidar, camera and wheels.

``robotd --replay run.mcap`` builds these instead of the simulator or the
real drivers, so mapping, perception and the dashboard run on recorded data
exactly as they would on the robot. The ``ReplayPlayer`` reads the source in a
thread (JSON parsing and JPEG decoding stay off the event loop) and hands each
message to its device's stream at the right moment.

Time. Every message keeps its spacing: an event recorded ``t`` seconds into
the run is delivered at ``offset + t`` on the daemon's clock, stamped
``offset + stamp``.

- ``--replay-speed K`` (K > 0): the clock is an ordinary ``Clock(K)``; the
  player sleeps until each message is due. Slow consumers skip messages as on
  the robot (latest-value bus).
- ``--replay-speed 0`` ("max"): the clock *follows the replay*
  (``ReplayClock``). The player advances it to each message's time and then
  waits until every subscriber that was idle before the publish is idle again
  (``Topic.waiting``), so no consumer skips a scan however slow it is, and
  every clock-timed loop (motion, health, controller) still sees consistent
  time. While it waits the clock stands still — except that a consumer asleep
  on the clock is woken by running time on to its wake-up, never past the next
  message. Before the first message and after the last the clock runs at 1×
  from where it stands, so the daemon stays usable when the log ends.

The wheels cannot be driven: ``set_velocity`` is accepted and ignored (health
says so), so the motion service and navigation run unchanged.
"""

from __future__ import annotations

import asyncio
import logging
import math
import queue
import threading
import time
from collections.abc import AsyncIterator
from typing import Any

from robotd.clock import Clock
from robotd.messages import CameraIntrinsics, DeviceHealth, Frame, Odometry, Scan
from robotd.record.sources import ReplayEvent, ReplaySource, open_source

log = logging.getLogger("robotd.replay")

BATCH = 64  # events per hand-over from the reading thread
# Wall seconds to wait for consumers in max mode before moving on: far longer than any
# step (a pose-graph optimisation after a loop closure on a loaded Pi), so it only ends
# the wait for a consumer that is stuck; a consumer asleep on the clock is woken instead.
BACKPRESSURE_TIMEOUT_S = 30.0


class ReplayClock(Clock):
    """A clock that the replay drives (max speed); free-running at 1× when nobody drives it."""

    def __init__(self) -> None:
        self.speed = 1.0  # nominal: services that scale rates by the speed see real-time rates
        self._base_t = 0.0
        self._base_wall = time.monotonic()
        self._driven = False
        self._sleepers: dict[asyncio.Future[None], float] = {}  # future → target time

    def now(self) -> float:
        if self._driven:
            return self._base_t
        return self._base_t + (time.monotonic() - self._base_wall)

    @property
    def driven(self) -> bool:
        return self._driven

    def advance(self, t: float) -> None:
        """Replay time is now ``t`` (never goes back). Call on the event loop."""
        cur = self.now()
        self._driven = True
        self._base_t = max(cur, t)
        for fut, target in list(self._sleepers.items()):
            if target <= self._base_t and not fut.done():
                fut.set_result(None)

    def release(self) -> None:
        """The replay has ended: run on at 1× from the current time."""
        self._base_t = self.now()
        self._base_wall = time.monotonic()
        self._driven = False
        for fut in list(self._sleepers):  # they recompute a wall deadline
            if not fut.done():
                fut.set_result(None)

    def next_wakeup(self) -> float | None:
        """The earliest time a sleeper waits for, if any."""
        pending = [t for f, t in self._sleepers.items() if not f.done()]
        return min(pending) if pending else None

    async def sleep(self, seconds: float) -> None:
        target = self.now() + max(0.0, seconds)
        loop = asyncio.get_running_loop()
        while self.now() < target:
            fut: asyncio.Future[None] = loop.create_future()
            self._sleepers[fut] = target
            # Driven: advance() wakes us. Free: the wall deadline does. A mode change wakes everyone.
            timeout = None if self._driven else max(0.0, target - self.now())
            try:
                await asyncio.wait_for(fut, timeout)
            except (TimeoutError, asyncio.TimeoutError):
                pass
            finally:
                self._sleepers.pop(fut, None)

    def sleep_blocking(self, seconds: float) -> None:
        target = self.now() + max(0.0, seconds)
        while self.now() < target:
            time.sleep(0.002 if self._driven else max(0.0, min(0.05, target - self.now())))


def make_clock(cfg: Any) -> Clock:
    """The daemon's clock for a replay: ``Clock(K)``, or one that follows the replay for speed 0."""
    return ReplayClock() if cfg.replay_speed == 0 else Clock(cfg.replay_speed)


class _Stream:
    """What a device hands to the daemon's pump: an async queue that stays open until close()."""

    def __init__(self) -> None:
        self.q: asyncio.Queue[Any] = asyncio.Queue()
        self.closed = False
        self.delivered = 0

    async def items(self) -> AsyncIterator[Any]:
        while True:
            item = await self.q.get()
            if item is None:
                return
            self.delivered += 1
            yield item

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.q.put_nowait(None)


class ReplayPlayer:
    """Reads the source and schedules its events onto the devices' streams (the ``replay`` service)."""

    def __init__(self, source: ReplaySource, clock: Clock, bus: Any = None, speed: float = 1.0) -> None:
        self.source = source
        self.clock = clock
        self.bus = bus
        self.speed = float(speed)
        self.streams = {"scan": _Stream(), "odom": _Stream(), "frame": _Stream()}
        self.kinds = {"scan", "odom", "frame"}  # what the built devices consume (build_replay narrows it)
        self._q: queue.Queue[list[ReplayEvent] | None] = queue.Queue(maxsize=8)
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self.state = "waiting"  # waiting → playing → finished | failed
        self.error: str | None = None
        self.delivered: dict[str, int] = {"scan": 0, "odom": 0, "frame": 0}
        self.t_replay = 0.0  # s into the recording of the last delivered event
        self.wall_started: float | None = None
        self.wall_finished: float | None = None
        self.backpressure_timeouts = 0
        self.finished = asyncio.Event()
        self._offset: float | None = None
        self._pending: ReplayEvent | None = None  # looked ahead, not yet delivered (kept across a restart)

    # ------------------------------------------------------------ reading thread

    def _read(self) -> None:
        batch: list[ReplayEvent] = []
        try:
            for ev in self.source.events():
                if self._stop.is_set():
                    return
                if ev.kind not in self.kinds:
                    continue  # no device for it in this run (a camera log replayed without a camera)
                batch.append(ev)
                if len(batch) >= BATCH:
                    self._hand_over(batch)
                    batch = []
            if batch:
                self._hand_over(batch)
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"
            log.exception("reading %s failed", self.source.info.path)
        finally:
            self._hand_over(None)

    def _hand_over(self, batch: list[ReplayEvent] | None) -> None:
        # bounded, so a long file is never all in memory; gives up once the player is closed
        while not self._stop.is_set():
            try:
                self._q.put(batch, timeout=0.2)
                return
            except queue.Full:
                continue

    def _next_batch(self) -> list[ReplayEvent] | None:
        while not self._stop.is_set():
            try:
                return self._q.get(timeout=0.2)
            except queue.Empty:
                continue
        return None

    # ------------------------------------------------------------ the service

    async def _settle(self) -> None:
        """Give the services a moment to subscribe before the first message goes out."""
        if self.bus is not None:
            deadline = time.monotonic() + 5.0
            while self.bus.scan.waiting == 0 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
        await asyncio.sleep(0.3)

    async def run(self) -> None:
        if self.state in ("finished", "failed"):
            await asyncio.Event().wait()  # restarted by the supervisor after the end: nothing left to do
        if self._reader is None:
            await self._settle()
            self._reader = threading.Thread(target=self._read, name="replay-reader", daemon=True)
            self._reader.start()
            self.wall_started = time.monotonic()
            self.state = "playing"
            log.info("replaying %s at %s", self.source.info.path, "max speed" if self.speed == 0 else f"{self.speed:g}x")
        try:
            # one event of look-ahead: the clock may run on to the next event's time (not past it)
            # to wake a consumer sleeping on it, see _wait_consumed
            pending: ReplayEvent | None = self._pending
            while True:
                batch = await asyncio.to_thread(self._next_batch)
                if batch is None:
                    break
                for ev in batch:
                    if pending is not None:
                        self._pending = pending
                        await self._deliver(pending, ev.t)
                    pending = ev
            if pending is not None:
                await self._deliver(pending, None)
            self._pending = None
        except Exception:
            self.state = "failed"
            raise
        finally:
            if isinstance(self.clock, ReplayClock):
                self.clock.release()
        self.state = "failed" if self.error else "finished"
        self.wall_finished = time.monotonic()
        self.finished.set()
        log.info(
            "replay %s: %s (%s) in %.1f s wall",
            self.state, ", ".join(f"{v} {k}" for k, v in self.delivered.items() if v), self.source.info.path,
            self.wall_finished - (self.wall_started or self.wall_finished),
        )  # fmt: skip
        await asyncio.Event().wait()  # the devices stay up (streams end only at close)

    async def _deliver(self, ev: ReplayEvent, next_t: float | None) -> None:
        clock = self.clock
        if self._offset is None:
            self._offset = clock.now() + (0.0 if isinstance(clock, ReplayClock) else 0.05) - ev.t
        due = self._offset + ev.t
        value = _restamp(ev.value, self._offset + ev.stamp)
        stream = self.streams[ev.kind]
        if isinstance(clock, ReplayClock):
            clock.advance(due)
            topic = self._topic(ev.kind)
            idle = topic.waiting if topic is not None else 0
            seq = topic.seq if topic is not None else 0
            stream.q.put_nowait(value)
            if topic is not None:
                await self._wait_consumed(topic, seq, idle, math.inf if next_t is None else self._offset + next_t)
            else:
                await asyncio.sleep(0)
        else:
            await clock.sleep_until(due)
            stream.q.put_nowait(value)
        self.delivered[ev.kind] += 1
        self.t_replay = ev.t

    def _topic(self, kind: str) -> Any:
        if self.bus is None:
            return None
        return {"scan": self.bus.scan, "odom": self.bus.odom, "frame": self.bus.frame}[kind]

    async def _wait_consumed(self, topic: Any, seq: int, idle: int, next_due: float) -> None:
        t0 = time.monotonic()
        spins = 0
        clock = self.clock
        assert isinstance(clock, ReplayClock)
        # first the pump publishes it, then each consumer that was idle takes it and comes back
        while topic.seq <= seq or topic.waiting < idle:
            waited = time.monotonic() - t0
            if waited > BACKPRESSURE_TIMEOUT_S:
                self.backpressure_timeouts += 1
                return
            if waited > 0.02:
                # A consumer that sleeps on the clock before it waits again would wait forever
                # for a replay that waits for it: let time run on to its wake-up, if that comes
                # before the next message (time never passes a message it has not delivered).
                t = clock.next_wakeup()
                if t is not None and t <= next_due:
                    clock.advance(t)
            # quick consumers come back within a few loop turns; a worker thread takes longer,
            # and then polling more gently leaves it the CPU (and the GIL)
            spins += 1
            await asyncio.sleep(0 if spins < 50 else 0.0005)

    def status(self) -> dict[str, Any]:
        info = self.source.info
        wall = None
        if self.wall_started is not None:
            wall = (self.wall_finished or time.monotonic()) - self.wall_started
        return {
            "file": info.path,
            "format": info.format,
            "state": self.state,
            "speed": "max" if self.speed == 0 else self.speed,
            "position_s": round(self.t_replay, 3),
            "duration_s": None if info.duration is None else round(info.duration, 3),
            "delivered": dict(self.delivered),
            "expected": dict(info.counts),
            "wall_s": None if wall is None else round(wall, 3),
            "real_time_factor": None if not wall else round(self.t_replay / wall, 2),
            "backpressure_timeouts": self.backpressure_timeouts,
            "error": self.error,
            "notes": list(info.notes),
        }

    def close(self) -> None:
        self._stop.set()
        for s in self.streams.values():
            s.close()


def _restamp(value: Any, stamp: float) -> Any:
    import dataclasses

    return dataclasses.replace(value, stamp=stamp)


class _ReplayDevice:
    def __init__(self, name: str, player: ReplayPlayer, kind: str) -> None:
        self.name = name
        self.player = player
        self.kind = kind
        self._started = False

    async def start(self) -> None:
        self._started = True

    async def close(self) -> None:
        self.player.streams[self.kind].close()

    def health(self) -> DeviceHealth:
        p = self.player
        st = {"waiting": "starting", "playing": "ok", "finished": "ok", "failed": "degraded"}[p.state]
        detail = f"replay {p.state}: {p.t_replay:.1f}" + (f"/{p.source.info.duration:.1f} s" if p.source.info.duration else " s")
        if p.error:
            detail += f" ({p.error})"
        return DeviceHealth(self.name, st, detail, p.clock.now(), {"delivered": p.delivered[self.kind]})


class ReplayLidar(_ReplayDevice):
    def __init__(self, player: ReplayPlayer) -> None:
        super().__init__("lidar", player, "scan")

    async def scans(self) -> AsyncIterator[Scan]:
        async for s in self.player.streams["scan"].items():
            yield s


class ReplayCamera(_ReplayDevice):
    def __init__(self, player: ReplayPlayer, intrinsics: CameraIntrinsics) -> None:
        super().__init__("camera", player, "frame")
        self.intrinsics = intrinsics

    async def frames(self) -> AsyncIterator[Frame]:
        async for f in self.player.streams["frame"].items():
            yield f


class ReplayBase(_ReplayDevice):
    """Recorded odometry; velocity commands are accepted and ignored (a recording can't be steered)."""

    def __init__(self, player: ReplayPlayer) -> None:
        super().__init__("base", player, "odom")
        self.commands_ignored = 0

    async def odometry(self) -> AsyncIterator[Odometry]:
        async for o in self.player.streams["odom"].items():
            yield o

    async def set_velocity(self, linear: float, angular: float) -> None:
        if linear or angular:
            self.commands_ignored += 1

    async def stop(self) -> None:
        return None

    def battery_voltage(self) -> float | None:
        return None

    def health(self) -> DeviceHealth:
        h = super().health()
        detail = h.detail + (f"; {self.commands_ignored} drive commands ignored (replay)" if self.commands_ignored else "")
        return DeviceHealth(h.name, h.state, detail, h.stamp, h.counters)

    async def close(self) -> None:
        await super().close()
        self.player.close()


def build_replay(cfg: Any, clock: Clock, bus: Any = None) -> tuple[ReplayPlayer, ReplayLidar, ReplayCamera | None, ReplayBase]:
    """The player and its devices for ``cfg.replay``; applies the recorded robot geometry to ``cfg``.

    The mapper must see the laser where it was when the data was taken, so the
    recording's ``robot.lidar_*`` (CARMEN: the laser on the robot's origin)
    replace the configured ones for this run.
    """
    from robotd.config import ConfigError

    try:
        source = open_source(cfg.replay)
    except FileNotFoundError as e:
        raise ConfigError(f"{e} (--replay takes an .mcap recording or a CARMEN .log/.clf[.gz])") from None
    except ValueError as e:  # CarmenError and friends: say which file and line
        raise ConfigError(f"cannot replay {cfg.replay}: {e}") from None
    info = source.info
    for key in ("lidar_x", "lidar_y", "lidar_yaw", "camera_x", "camera_y", "camera_z"):
        if key in info.robot and getattr(cfg.robot, key) != info.robot[key]:
            setattr(cfg.robot, key, info.robot[key])
    for note in info.notes:
        log.info("replay %s: %s", info.path, note)
    player = ReplayPlayer(source, clock, bus, cfg.replay_speed)
    camera = None
    if info.has_camera:
        k = info.intrinsics
        if k is None:
            c = cfg.camera
            k = CameraIntrinsics.from_fov(c.width, c.height, c.hfov_deg, c.vfov_deg)
            log.warning("replay %s: no camera calibration in the file; assuming the configured %g° field of view", info.path, c.hfov_deg)
        camera = ReplayCamera(player, k)
    else:
        player.kinds.discard("frame")
    return player, ReplayLidar(player), camera, ReplayBase(player)
