"""Builds the drivers and services, runs them under one TaskGroup, supervises them.

Start-up order: devices, then services, then the HTTP server; READY=1 goes to
systemd once the server listens. Shutdown (SIGINT/SIGTERM or ``request_stop``):
the wheels are stopped first, then every task is cancelled, then devices are
closed. A service that raises is restarted with exponential back-off and the
reason is logged; restarts are counted in ``/api/state``.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import psutil

from robotd import allocator, systemd
from robotd.bus import Bus
from robotd.clock import Clock, Rate
from robotd.config import Config, ConfigError
from robotd.messages import PoseEstimate
from robotd.motion import MotionService

log = logging.getLogger("robotd.daemon")


@dataclass
class ServiceRecord:
    name: str
    restarts: int = 0
    last_error: str | None = None
    running: bool = False


# How much lower than the event loop the worker threads run (Linux nice steps). At --sim-speed 10
# the mapper, the recogniser, the costmap and the simulator's renders want more than the cores
# there are; at the same priority the loop thread waited behind them for a CPU for most of its
# wake-ups (docs/benchmarks.md, Soak). The loop needs a small share, promptly; they get the rest.
WORKER_NICE = 10


def _lower_worker_priority() -> None:
    # Per-thread nice is Linux's (a thread id is a PRIO_PROCESS id there); elsewhere the same call
    # would name a process, so the workers keep the daemon's priority.
    if not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + WORKER_NICE))
    except OSError:
        pass  # not permitted (a seccomp profile): run at the daemon's priority


def worker_executor() -> ThreadPoolExecutor:
    """The executor behind ``asyncio.to_thread``: asyncio's default size, lower OS priority."""
    return ThreadPoolExecutor(min(32, (os.cpu_count() or 1) + 4), "robotd-worker", _lower_worker_priority)


class LoopLagMonitor:
    """Measures how late the event loop wakes a 50 ms sleeper: the loop's responsiveness."""

    def __init__(self, window: int = 1200) -> None:
        self.samples: deque[float] = deque(maxlen=window)

    async def run(self) -> None:
        period = 0.05
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(period)
            self.samples.append(max(0.0, time.perf_counter() - t0 - period))

    def percentiles(self) -> dict[str, float]:
        if not self.samples:
            return {"p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
        s = sorted(self.samples)
        pick = lambda q: s[min(len(s) - 1, int(q * len(s)))] * 1e3  # noqa: E731
        return {"p50_ms": round(pick(0.5), 2), "p99_ms": round(pick(0.99), 2), "max_ms": round(s[-1] * 1e3, 2)}


@dataclass
class Context:
    """What the API (and tests) may reach: config, clock, bus and the services' command interfaces."""

    cfg: Config
    clock: Clock
    bus: Bus
    lidar: Any = None
    camera: Any = None
    base: Any = None
    sim: Any = None  # drivers.sim.Simulation in sim, else None
    mapping: Any = None
    perception: Any = None
    navigation: Any = None
    objects: Any = None
    recorder: Any = None
    replay: Any = None  # drivers.replay.ReplayPlayer with --replay, else None
    foxglove: Any = None  # robotd.record.live.FoxgloveLive when foxglove.enabled
    services: dict[str, ServiceRecord] = field(default_factory=dict)
    lag: LoopLagMonitor = field(default_factory=LoopLagMonitor)
    shutdown: asyncio.Event = field(default_factory=asyncio.Event)
    started_wall: float = field(default_factory=time.time)
    process: psutil.Process = field(default_factory=psutil.Process)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(cfg: Config) -> None:
    """Refuse to let anyone on the network drive the robot unless the owner chose that."""
    if not is_loopback(cfg.api.host) and not cfg.api.token and not cfg.api.insecure:
        raise ConfigError(
            f"refusing to listen on {cfg.api.host} without an API token: anyone on the network could "
            "drive the robot. Set api.token in the config file or ROBOTD_TOKEN, or pass --insecure "
            "(or --host 127.0.0.1) if you really mean it."
        )


class Daemon:
    def __init__(self, cfg: Config) -> None:
        check_exposure(cfg)
        self.cfg = cfg
        if cfg.replay:
            from drivers.replay import make_clock

            self.clock = make_clock(cfg)  # speed 0: the clock follows the replay (see drivers/replay.py)
        else:
            self.clock = Clock(cfg.sim.speed if cfg.is_sim else 1.0)
        self.bus = Bus()
        self.ctx = Context(cfg=cfg, clock=self.clock, bus=self.bus)
        self.server: Any = None
        self.bound_port: int | None = None
        self.ready = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []

    # ---------------------------------------------------------------- building

    def _build_devices(self) -> None:
        ctx = self.ctx
        if self.cfg.replay:
            from drivers.replay import build_replay

            ctx.replay, ctx.lidar, ctx.camera, ctx.base = build_replay(self.cfg, self.clock, self.bus)
        elif self.cfg.is_sim:
            from drivers.sim import build_sim

            ctx.sim = build_sim(self.cfg, self.clock)
            ctx.lidar, ctx.camera, ctx.base = ctx.sim.lidar, ctx.sim.camera, ctx.sim.base
            if not self.cfg.sim.camera:
                ctx.camera = None
        else:
            from drivers.factory import build_devices

            ctx.lidar, ctx.camera, ctx.base = build_devices(self.cfg, self.clock)

    def _build_services(self) -> dict[str, Callable[[], Awaitable[None]]]:
        ctx, cfg, bus, clock = self.ctx, self.cfg, self.bus, self.clock
        services: dict[str, Callable[[], Awaitable[None]]] = {}
        if ctx.sim is not None:
            services["sim"] = ctx.sim.run
        if ctx.replay is not None:
            services["replay"] = ctx.replay.run
        services["lidar"] = lambda: self._pump(ctx.lidar.scans(), bus.scan.publish)
        services["odometry"] = lambda: self._pump(ctx.base.odometry(), bus.odom.publish)
        if ctx.camera is not None:
            services["camera"] = self._camera_pump
        motion = MotionService(bus, cfg, clock, ctx.base, ctx.lidar)
        services["motion"] = motion.run
        services["health"] = self._health_loop
        if cfg.malloc_trim_s > 0:
            services["allocator"] = lambda: allocator.trim_periodically(cfg.malloc_trim_s)

        mapping = self._optional("mapping", "robotd.mapping.service", "MappingService") if cfg.mapping.enabled else None
        if mapping is not None:
            ctx.mapping = mapping
            services["mapping"] = mapping.run
        else:
            services["pose"] = self._odometry_as_pose
        if cfg.perception.enabled:
            ctx.perception = self._optional("perception", "robotd.perception.service", "PerceptionService")
            if ctx.perception is not None:
                services["perception"] = ctx.perception.run
        if cfg.navigation.enabled:
            ctx.objects = self._optional("objects", "robotd.semantic.service", "ObjectMapService")
            if ctx.objects is not None:
                services["objects"] = ctx.objects.run
            ctx.navigation = self._optional("navigation", "robotd.navigation.service", "NavigationService")
            if ctx.navigation is not None:
                services["navigation"] = ctx.navigation.run
                # names and "mark missing" come from the object map; class names from the recogniser
                ctx.navigation.attach_objects(ctx.objects)
                ctx.navigation.attach_classes(ctx.perception)
        # Always there (idle until asked) so POST /api/record/start works and shutdown finishes the file.
        ctx.recorder = self._optional("recorder", "robotd.record.recorder", "Recorder")
        if ctx.recorder is not None:
            ctx.recorder.intrinsics = getattr(ctx.camera, "intrinsics", None)
            services["recorder"] = ctx.recorder.run
        if cfg.foxglove.enabled:
            ctx.foxglove = self._optional("foxglove", "robotd.record.live", "FoxgloveLive")
            if ctx.foxglove is not None:
                services["foxglove"] = ctx.foxglove.run
        services["lag"] = ctx.lag.run
        services["watchdog"] = systemd.watchdog_loop
        return services

    def _optional(self, what: str, module: str, cls: str) -> Any:
        """Construct a service from a module that may not exist yet in this build."""
        import importlib

        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and module.startswith(e.name):
                log.info("%s: not part of this build (%s)", what, module)
                return None
            raise
        return getattr(mod, cls)(self.bus, self.cfg, self.clock)

    # ---------------------------------------------------------------- services

    async def _pump(self, stream: Any, publish: Callable[[Any], None]) -> None:
        async for item in stream:
            publish(item)

    async def _camera_pump(self) -> None:
        # Without perception the raw frame is the annotated one, so the video still streams.
        annotate = self.ctx.perception is None
        async for frame in self.ctx.camera.frames():
            self.bus.frame.publish(frame)
            if annotate:
                self.bus.annotated.publish(frame)

    async def _odometry_as_pose(self) -> None:
        """No mapper in this build: the map frame is the odom frame."""
        async for odom in self.bus.odom.subscribe():
            self.bus.pose.publish(PoseEstimate(odom.stamp, odom.pose, state="odometry"))

    async def _health_loop(self) -> None:
        rate = Rate(self.clock, 2.0 * self.clock.speed)  # 2 Hz of wall time
        devices = {"lidar": self.ctx.lidar, "camera": self.ctx.camera, "base": self.ctx.base}
        last: dict[str, str] = {}
        while True:
            board = {}
            for name, dev in devices.items():
                if dev is None:
                    continue
                h = dev.health()
                board[name] = h
                if last.get(name) != h.state:
                    (log.info if h.state == "ok" else log.warning)("device %s is %s %s", name, h.state, h.detail)
                    last[name] = h.state
            self.bus.health.publish(board)
            await rate.sleep()

    async def _supervise(self, name: str, fn: Callable[[], Awaitable[None]]) -> None:
        rec = self.ctx.services.setdefault(name, ServiceRecord(name))
        delay = 0.5
        while True:
            rec.running = True
            started = time.monotonic()
            try:
                await fn()
                reason = "returned"
            except asyncio.CancelledError:
                rec.running = False
                raise
            except Exception as e:
                reason = f"{type(e).__name__}: {e}"
                log.exception("service %s crashed; restarting in %.1f s", name, delay)
            rec.running = False
            if self.ctx.shutdown.is_set():
                return
            rec.restarts += 1
            rec.last_error = reason
            if time.monotonic() - started > 30:
                delay = 0.5  # it ran fine for a while: start the back-off afresh
            log.warning("service %s stopped (%s); restart %d in %.1f s", name, reason, rec.restarts, delay)
            await asyncio.sleep(delay)
            delay = min(delay * 2, 10.0)

    # ---------------------------------------------------------------- running

    def _make_server(self) -> Any:
        import uvicorn

        from robotd.api.app import create_app

        app = create_app(self.ctx)
        config = uvicorn.Config(
            app,
            host=self.cfg.api.host,
            port=self.cfg.api.port,
            log_config=None,
            access_log=False,
            lifespan="off",
            # Open MJPEG and WebSocket streams must not hold shutdown hostage.
            timeout_graceful_shutdown=1,
            ws_ping_interval=10,
            ws_ping_timeout=10,
            # permessage-deflate compresses every message once per client, on the event loop
            # (16 % of the loop's time with 10 dashboards in the soak); the messages are small
            # JSON or base64 PNG, so it saves little bandwidth for that
            ws_per_message_deflate=False,
        )
        server = uvicorn.Server(config)
        server.install_signal_handlers = lambda: None  # we own the signals
        return server

    async def _serve(self) -> None:
        sock = socket.socket(socket.AF_INET6 if ":" in self.cfg.api.host else socket.AF_INET)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.cfg.api.host, self.cfg.api.port))
        except OSError as e:
            sock.close()
            raise ConfigError(f"cannot listen on {self.cfg.api.host}:{self.cfg.api.port}: {e.strerror} (use --port)") from None
        self.bound_port = sock.getsockname()[1]
        self.server = self._make_server()
        log.info("dashboard on http://%s:%d/ (profile %s)", self.cfg.api.host, self.bound_port, self.cfg.profile)
        serve = asyncio.create_task(self.server.serve(sockets=[sock]))
        while not self.server.started and not serve.done():
            await asyncio.sleep(0.01)
        if serve.done():
            serve.result()
        self.ready.set()
        systemd.notify("READY=1")
        await serve

    def request_stop(self) -> None:
        self.ctx.shutdown.set()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self.bus.bind_loop(loop)
        if self.cfg.malloc_arenas:
            allocator.limit_arenas(self.cfg.malloc_arenas)  # before the worker threads exist
        loop.set_default_executor(worker_executor())
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.request_stop)
            except (NotImplementedError, RuntimeError, ValueError):
                pass  # not the main thread (tests): request_stop() is the way
        self._build_devices()
        for dev in (self.ctx.lidar, self.ctx.camera, self.ctx.base):
            if dev is not None:
                await dev.start()
        services = self._build_services()
        try:
            async with asyncio.TaskGroup() as tg:
                for name, fn in services.items():
                    self._tasks.append(tg.create_task(self._supervise(name, fn), name=name))
                server_task = tg.create_task(self._serve(), name="api")
                self._tasks.append(server_task)
                stop_wait = tg.create_task(self.ctx.shutdown.wait())
                await asyncio.wait([server_task, stop_wait], return_when=asyncio.FIRST_COMPLETED)
                self.ctx.shutdown.set()
                await self._shutdown()
                stop_wait.cancel()
        finally:
            for dev in (self.ctx.base, self.ctx.lidar, self.ctx.camera):
                if dev is not None:
                    try:
                        await dev.close()
                    except Exception:
                        log.exception("closing %s failed", getattr(dev, "name", dev))
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.remove_signal_handler(sig)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass
            log.info("stopped")

    async def _shutdown(self) -> None:
        log.info("shutting down: stopping the wheels first")
        systemd.notify("STOPPING=1")
        try:
            await asyncio.wait_for(self.ctx.base.stop(), 2.0)
        except Exception:
            log.exception("could not stop the wheels at shutdown")
        if self.server is not None:
            self.server.should_exit = True
        for t in self._tasks:
            if t.get_name() != "api":
                t.cancel()
        # give uvicorn its graceful second, then force it
        api = next((t for t in self._tasks if t.get_name() == "api"), None)
        if api is not None and not api.done():
            try:
                await asyncio.wait_for(asyncio.shield(api), 3.0)
            except (TimeoutError, asyncio.TimeoutError):
                api.cancel()
            except Exception:
                pass
