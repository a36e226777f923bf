"""The simulated robot in its world: physics at 100 Hz of clock time, and its three devices.

``build_sim(cfg, clock)`` loads ``cfg.sim.world`` and returns a ``Simulation``;
the daemon runs ``sim.run()`` as a service and uses ``sim.lidar``,
``sim.camera`` and ``sim.base`` through the ``drivers.base`` Protocols only.
``sim.truth()`` is the ground truth for ``GET /api/sim/truth``, benchmarks and
tests; the daemon's own services never read it.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from drivers.sim.base import DiffDrive, SimBase
from drivers.sim.camera import SimCamera
from drivers.sim.lidar import SimLidar
from drivers.sim.world import World, load_world
from robotd.clock import Clock
from robotd.config import Config
from robotd.messages import CameraIntrinsics, Odometry, Pose2D

PHYSICS_DT = 0.01  # s of clock time: 100 Hz
HISTORY_S = 2.0  # how much pose history the lidar can interpolate in
MAX_CATCH_UP = 2.0  # s of clock time: after a longer stall the simulation skips time, not bursts


class Simulation:
    """World + differential-drive physics + simulated lidar, camera and wheel base."""

    def __init__(self, cfg: Config, clock: Clock, world: World | None = None) -> None:
        self.cfg = cfg
        self.clock = clock
        sc = cfg.sim
        if world is None:
            world = load_world(_world_ref(cfg), people=sc.people)
        for person in world.people:
            person.attentive = sc.people_yield
        self.world = world
        # compile geometry and textures now: done lazily inside the physics loop it would stall
        # the first steps (and at --sim-speed 10, skip a second of simulated time)
        _ = world.geometry
        _ = world.atlas.flat
        self.seed = sc.seed
        self.rng = np.random.default_rng([sc.seed, 0])
        start = Pose2D(*sc.start) if sc.start is not None else world.start
        self.collisions = 0
        self.last_collision: str | None = None
        # who made each contact: "robot" (it drove into something), "struck_while_moving" /
        # "struck_while_stopped" (a person walked into it; the robot was or was not commanded to move)
        self.collision_kinds = {"robot": 0, "struck_while_moving": 0, "struck_while_stopped": 0}
        self.time = clock.now()
        self.world.set_time(self.time)
        self.drive = DiffDrive(self, start)
        self.history: deque[tuple[float, float, float, float]] = deque(maxlen=int(HISTORY_S / PHYSICS_DT) + 10)
        self.history.append((self.time, start.x, start.y, start.theta))
        self.steps = 0

        rc = cfg.robot
        cc = cfg.camera
        intr = CameraIntrinsics.from_fov(cc.width, cc.height, cc.hfov_deg, cc.vfov_deg)
        # per-seed lighting: the same world looks a little brighter or darker from run to run
        light = sc.brightness * float(np.random.default_rng([sc.seed, 3]).uniform(0.9, 1.1))
        self.base = SimBase(self)
        self.lidar = SimLidar(self, sc.lidar_noise, sc.lidar_dropout, sc.seed, sc.lidar_z)
        self.camera = SimCamera(world, intr, clock, self._camera_pose_now, fps=cc.fps, cam_z=rc.camera_z,
                                noise_std=sc.camera_noise, brightness=light, seed=sc.seed, enabled=sc.camera,
                                process=sc.camera_process)

    # --- physics ----------------------------------------------------------------------------

    def command(self, linear: float, angular: float) -> None:
        self.drive.command(linear, angular)

    def step(self, dt: float = PHYSICS_DT) -> None:
        """Advance the simulation by ``dt`` seconds (the run loop calls this; tests may too)."""
        self.time += dt
        d = self.drive
        self.world.set_time(self.time, (d.x, d.y, self.cfg.robot.radius))
        d.step(dt)
        self.history.append((self.time, d.x, d.y, d.theta))
        self.steps += 1

    def advance(self, seconds: float) -> None:
        """Step the physics for ``seconds`` (tests and offline tools; not for the event loop)."""
        n = int(round(seconds / PHYSICS_DT))
        for _ in range(n):
            self.step(PHYSICS_DT)

    async def run(self) -> None:
        """The physics loop: 100 Hz of clock time until cancelled."""
        self.time = max(self.time, self.clock.now() - PHYSICS_DT)
        while True:
            await self.clock.sleep(PHYSICS_DT)
            now = self.clock.now()
            if now - self.time > MAX_CATCH_UP:
                self.time = now - MAX_CATCH_UP
            while self.time + PHYSICS_DT <= now + 1e-9:
                self.step(PHYSICS_DT)

    # --- views for the devices --------------------------------------------------------------

    def pose(self) -> Pose2D:
        """The true pose of base_link in the world (map) frame."""
        return Pose2D(self.drive.x, self.drive.y, self.drive.theta)

    def history_array(self) -> np.ndarray:
        return np.array(self.history, dtype=np.float64)

    def camera_pose(self, pose: Pose2D | None = None) -> tuple[float, float, float]:
        """The camera's (x, y, theta) in the world for a base_link pose (default: now)."""
        p = pose or self.pose()
        rc = self.cfg.robot
        x, y = p.transform_point(rc.camera_x, rc.camera_y)
        return (x, y, p.theta)

    def _camera_pose_now(self) -> tuple[float, tuple[float, float, float]]:
        return self.time, self.camera_pose()

    def odometry_message(self) -> Odometry:
        d = self.drive
        return Odometry(stamp=self.time, pose=d.odom, twist=d.odom_twist, yaw_source="wheels")

    # --- ground truth and test hooks --------------------------------------------------------

    def truth(self) -> dict:
        d = self.drive
        return {
            "robot": {
                "x": float(d.x),
                "y": float(d.y),
                "theta": float(d.theta),
                "linear": float(d.true_v),
                "angular": float(d.true_w),
            },
            "odom": {"x": float(d.odom.x), "y": float(d.odom.y), "theta": float(d.odom.theta)},
            "objects": self.world.truth_objects(),
            "collisions": self.collisions,
            "last_collision": self.last_collision,
            "collision_kinds": dict(self.collision_kinds),
            "time": float(self.time),
            "people": [p.truth() for p in self.world.people],
            "world": self.world.name,
        }

    def move_object(self, name: str, x: float, y: float, theta: float | None = None) -> None:
        self.world.move_object(name, x, y, theta)

    def visible_objects(self) -> list[dict]:
        """``object_boxes`` for the robot's camera now: what a perfect detector would report."""
        from drivers.sim.camera import object_boxes

        return object_boxes(self.world, self.camera_pose(), self.camera.intrinsics, self.cfg.robot.camera_z)

    def teleport(self, x: float, y: float, theta: float) -> None:
        """Put the robot somewhere (benchmarks: a new episode). Odometry is not told, as on a robot."""
        d = self.drive
        d.x, d.y, d.theta = float(x), float(y), float(theta)
        d.v = d.w = d.true_v = d.true_w = 0.0
        d.in_contact = False
        self.history.append((self.time, d.x, d.y, d.theta))


def _world_ref(cfg: Config) -> str:
    w = cfg.sim.world
    if "/" in w or w.endswith(".toml"):
        return str(cfg.resolve(w))
    return w


def build_sim(cfg: Config, clock: Clock) -> Simulation:
    """The simulator for ``cfg`` (``cfg.sim.*``, ``cfg.robot.*``, ``cfg.camera.*``) on ``clock``."""
    return Simulation(cfg, clock)

