"""Typed settings: built-in defaults ← profile ← TOML file ← environment ← command line.

Every key has a default that works in the simulator. A robot reads
``/etc/robotd/robotd.toml``. Environment overrides are ``ROBOTD_<SECTION>__<KEY>``
(e.g. ``ROBOTD_API__PORT=9000``), plus ``ROBOTD_TOKEN`` for ``api.token``.
A bad value stops start-up with a message naming the key (``ConfigError``).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

REPO_ROOT = Path(__file__).resolve().parents[1]


class ConfigError(Exception):
    """A configuration problem, worded for the user (names the key or the file)."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ApiConfig(_Section):
    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    token: str | None = None  # when set, state-changing routes need "Authorization: Bearer <token>"
    insecure: bool = False  # allow binding a non-loopback address without a token
    cors_origins: list[str] = []  # none by default
    ws_pose_hz: float = Field(15.0, gt=0, le=100)
    ws_status_hz: float = Field(1.0, gt=0, le=10)
    video_fps: float = Field(15.0, gt=0, le=60)
    video_quality: int = Field(75, ge=10, le=100)


class RobotConfig(_Section):
    """The robot's geometry and limits (TurtleBot3 Burger by default)."""

    wheel_radius: float = Field(0.033, gt=0)
    wheel_separation: float = Field(0.160, gt=0)
    radius: float = Field(0.105, gt=0)  # footprint radius used for planning and collisions
    max_linear: float = Field(0.22, gt=0)
    max_angular: float = Field(2.84, gt=0)
    ticks_per_rev: int = Field(4096, gt=0)
    lidar_x: float = -0.032  # laser frame origin in base_link (m)
    lidar_y: float = 0.0
    lidar_yaw: float = 0.0
    camera_x: float = 0.07  # camera frame origin in base_link (m), looking along +x
    camera_y: float = 0.0
    camera_z: float = 0.19  # camera height above the floor (m)


class SimConfig(_Section):
    world: str = "testbed"  # a folder in maps/ (or a path to a world.toml)
    speed: float = Field(1.0, gt=0, le=100)  # clock speed: K × real time
    seed: int = 1
    start: tuple[float, float, float] | None = None  # x, y, theta; None = the world's start pose
    people: bool = False  # walking people (dynamic obstacles)
    # People who see the robot stop short of it and turn back after a few seconds, as pedestrians
    # do; false: they walk their paths blindly, through a robot standing there (the worst case)
    people_yield: bool = True
    wheel_noise: float = Field(0.01, ge=0, le=0.5)  # relative std of wheel speed noise
    slip: float = Field(0.005, ge=0, le=0.5)
    lidar_noise: float = Field(0.005, ge=0, le=0.2)  # range std (m)
    lidar_dropout: float = Field(0.01, ge=0, le=0.9)
    camera_noise: float = Field(2.0, ge=0, le=50)  # pixel noise std (0..255)
    camera: bool = True
    # Render the camera in a child process instead of a daemon thread. Measured (docs/benchmarks.md,
    # "Camera in a subprocess"): no event-loop lag gain, ~0.3 cores moved out of the daemon, ~90 MB more
    # in total — so one process is the default; turn it on when the daemon's own CPU is the bottleneck.
    camera_process: bool = False
    lidar_z: float = Field(0.172, gt=0, le=2)  # scan plane height (m): lower objects are not seen
    max_linear_accel: float = Field(2.5, gt=0, le=100)  # m/s², the wheels' ramp (TurtleBot3-like)
    max_angular_accel: float = Field(12.0, gt=0, le=1000)  # rad/s²
    brightness: float = Field(1.0, gt=0, le=3)  # scales the world's lighting (the seed varies it ±10 %)


class LidarConfig(_Section):
    model: Literal["auto", "lds01", "lds02"] = "auto"
    port: str = "/dev/ttyUSB0"
    baud: int | None = None  # None = the model's own (LDS-01 230400, LDS-02 115200)


class BaseConfig(_Section):
    kind: Literal["opencr", "xl430"] = "opencr"
    port: str = "/dev/ttyACM0"
    baud: int = 1_000_000
    opencr_id: int = 200
    left_id: int = 1
    right_id: int = 2
    yaw_source: Literal["wheels", "imu"] = "wheels"
    poll_hz: float = Field(20.0, ge=5, le=100)  # odometry read rate (ROBOTIS: every 50 ms)
    heartbeat_hz: float = Field(10.0, ge=2.5, le=50)  # OpenCR keep-alive; the firmware stops after 500 ms without
    command_timeout_s: float = Field(1.0, gt=0, le=10)  # the driver zeroes a command not renewed this long
    bus_watchdog_s: float = Field(0.5, ge=0.02, le=5.0)  # XL430 Bus Watchdog: servos stop if the daemon goes silent


class CameraConfig(_Section):
    enabled: bool = True  # a real robot without a camera (or while debugging the base) sets false
    backend: Literal["auto", "picamera2", "opencv"] = "auto"
    device: str = "0"  # OpenCV device index or path
    width: int = Field(640, gt=0)
    height: int = Field(480, gt=0)
    fps: float = Field(15.0, gt=0, le=120)
    hfov_deg: float = Field(62.2, gt=1, lt=179)  # Pi Camera v2
    vfov_deg: float = Field(48.8, gt=1, lt=179)
    calibration: str | None = None  # an OpenCV calibration file (YAML/JSON) overrides the FOV


class SafetyConfig(_Section):
    deadman_s: float = Field(0.5, gt=0, le=5)  # API teleop commands expire after this
    lidar_timeout_s: float = Field(0.5, gt=0, le=5)  # no scan for this long → stop
    motion_hz: float = Field(20.0, ge=5, le=200)  # the motion service's loop rate


class MappingConfig(_Section):
    enabled: bool = True
    resolution: float = Field(0.05, gt=0.005, le=0.5)


class PerceptionConfig(_Section):
    enabled: bool = True
    model: str = "models/default/model.onnx"  # relative paths are taken from the repository root
    templates: str | None = None  # default: a "templates" folder beside the model
    # 2: a frame's features are extracted while the recogniser runs and its classes are localised two at
    # a time (lower latency per frame, a little more CPU); 1: all in the perception worker's one thread
    threads: int = Field(2, ge=1, le=2)


class NavigationConfig(_Section):
    """Object map, costmap, planner, controller and the goto behaviour (robotd/semantic, robotd/navigation)."""

    enabled: bool = True
    # object map
    classes: list[str] = ["water_bottle", "power_outlet", "robot", "trash_can"]  # used when perception is absent
    gate: dict[str, float] = {"trash_can": 0.6, "robot": 0.6, "water_bottle": 0.45, "power_outlet": 0.45}  # m
    default_gate: float = Field(0.5, gt=0, le=5)
    min_score: float = Field(0.5, ge=0, le=1)
    miss_range: float = Field(2.0, gt=0, le=10)  # an object farther than this is not expected to be seen
    missing_after: int = Field(6, ge=1, le=1000)  # frames that look at it without seeing it
    db_synchronous: Literal["NORMAL", "FULL"] = "NORMAL"
    flush_hz: float = Field(2.0, gt=0, le=50)
    # costmap and planner
    # cost decays from the lethal zone out to this clearance and is 0 beyond it. 0.32, not 0.45: the
    # plans' closest approach to walls stays the same (p10 0.30 m, bench/plan_length.py) but they no
    # longer swing wide through open floor (plans 1.09x the shortest path in the house, were 1.14x)
    inflation_radius: float = Field(0.32, gt=0, le=3)
    cost_scaling: float = Field(8.0, gt=0, le=100)  # 1/m: how fast cost decays away from obstacles
    safety_margin: float = Field(0.02, ge=0, le=0.5)  # added to robot.radius for the lethal zone
    cost_weight: float = Field(6.0, ge=0, le=100)
    # beside a mapper's map, a live-layer obstacle no scan has hit for this long is dropped (a person the
    # lidar saw standing in a doorway, then lost sight of, closed the door to every plan after)
    live_memory_s: float = Field(20.0, gt=0, le=3600)
    # … and one whose latest hit was on a person the tracker follows, this long (at most live_memory_s). 4 s
    # cleared person#1's corridor lane sooner, but the two seed-4 house runs with it each lost a goal and one
    # at 20 s lost none (docs/benchmarks.md, 2026-12-25 evening): off by default until that is settled
    person_memory_s: float = Field(20.0, gt=0, le=3600)
    # … but not one hit again and again for this long, never on a tracked person: that stands there (a wall
    # the map lacks), and is kept until the lidar sees through it
    live_fixed_s: float = Field(4.0, gt=0, le=3600)
    # controller
    controller_hz: float = Field(15.0, ge=10, le=100)
    max_linear: float = Field(0.18, gt=0, le=2)
    max_angular: float = Field(1.5, gt=0, le=10)
    lookahead: float = Field(0.35, gt=0.05, le=3)
    goal_tolerance: float = Field(0.06, gt=0, le=1)
    yaw_tolerance_deg: float = Field(6.0, gt=0, le=90)
    stop_distance: float = Field(0.07, ge=0, le=1)  # gap (m) between the robot's body and an obstacle at which it stops
    slow_distance: float = Field(0.45, ge=0, le=3)
    replan_s: float = Field(2.0, gt=0, le=60)
    blocked_s: float = Field(2.0, gt=0, le=60)  # blocked this long → re-plan, then recover
    max_recoveries: int = Field(4, ge=0, le=50)  # in a row: …
    recovery_reset_m: float = Field(0.5, gt=0, le=100)  # … the count starts again once this much nearer the goal
    # a goal that had a path earlier in this goal and now has something standing on it (a person who
    # stopped there, a chair pushed in) is waited for this long before recoveries start counting
    goal_taken_wait_s: float = Field(15.0, ge=0, le=600)
    # a person standing in the robot's way (one who stopped short of it, as people do) is waited for this
    # long past blocked_s before it counts as an obstacle to recover from: they are about to walk on, and
    # a search, allowed no recoveries, gave its frontier up each time someone stopped in the corridor
    person_wait_s: float = Field(10.0, ge=0, le=600)
    fault_wait_s: float = Field(30.0, gt=0, le=3600)  # a device fault (lidar, wheels) pauses a goal this long, then fails it
    # per goal: once people have kept the robot waiting or stepping aside this long (s), it stops making
    # way and drives on, stopping for them as for any obstacle. People who see a robot stop for it and
    # let it through; someone pacing a 1 m hallway would otherwise keep it dancing until the goal times out
    give_way_budget_s: float = Field(45.0, ge=0, le=3600)
    # going to an object
    standoff: float = Field(0.5, gt=0.2, le=2)
    standoff_min: float = Field(0.4, gt=0.1, le=2)
    standoff_max: float = Field(0.6, gt=0.2, le=3)
    verify_s: float = Field(2.5, gt=0, le=60)  # how long to look for the object on arrival
    goal_timeout_s: float = Field(300.0, gt=0)
    explore_timeout_s: float = Field(900.0, gt=0)


class FoxgloveConfig(_Section):
    """The live Foxglove WebSocket server (extra ``foxglove``); off by default."""

    enabled: bool = False
    host: str = "127.0.0.1"  # a non-loopback address needs api.insecure (the server cannot check a token)
    port: int = Field(8765, ge=0, le=65535)


class Config(_Section):
    profile: str = "sim"
    data_dir: str = "~/.local/share/robotd"  # saved maps and the object database
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    # glibc malloc: arenas cap and seconds between malloc_trim calls (0 = off); see robotd/allocator.py
    malloc_arenas: int = Field(2, ge=0, le=64)
    malloc_trim_s: float = Field(30.0, ge=0)
    record: str | None = None  # an MCAP file to record to
    replay: str | None = None  # an MCAP recording or CARMEN log (.log/.clf/.gz) to drive the daemon instead of devices
    replay_speed: float = Field(1.0, ge=0, le=1000)  # replay at K × real time; 0 = as fast as the pipeline keeps up
    foxglove: FoxgloveConfig = FoxgloveConfig()
    api: ApiConfig = ApiConfig()
    robot: RobotConfig = RobotConfig()
    sim: SimConfig = SimConfig()
    lidar: LidarConfig = LidarConfig()
    base: BaseConfig = BaseConfig()
    camera: CameraConfig = CameraConfig()
    safety: SafetyConfig = SafetyConfig()
    mapping: MappingConfig = MappingConfig()
    perception: PerceptionConfig = PerceptionConfig()
    navigation: NavigationConfig = NavigationConfig()

    @property
    def is_sim(self) -> bool:
        return self.profile == "sim"

    def data_path(self) -> Path:
        return Path(os.path.expanduser(self.data_dir))

    def resolve(self, path: str) -> Path:
        """A path from the config: absolute, ``~``, or relative to the repository root."""
        p = Path(os.path.expanduser(path))
        return p if p.is_absolute() else REPO_ROOT / p


PROFILES: dict[str, dict[str, Any]] = {
    # the simulator: loopback only, everything on.
    "sim": {"profile": "sim"},
    # a real TurtleBot3 Burger: all interfaces (token required unless insecure), real devices.
    "burger": {
        "profile": "burger",
        "data_dir": "/var/lib/robotd",
        "api": {"host": "0.0.0.0"},
    },
}

DEFAULT_CONFIG_FILE = Path("/etc/robotd/robotd.toml")


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _env_overrides(env: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in env.items():
        if name == "ROBOTD_TOKEN":
            out = _merge(out, {"api": {"token": value}})
            continue
        if not name.startswith("ROBOTD_") or "__" not in name:
            continue
        path = name[len("ROBOTD_"):].lower().split("__")
        node: dict[str, Any] = {}
        leaf = node
        for part in path[:-1]:
            leaf[part] = {}
            leaf = leaf[part]
        # TOML syntax for the value, so lists/bools/numbers work; a bare word is a string.
        try:
            leaf[path[-1]] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            leaf[path[-1]] = value
        out = _merge(out, node)
    return out


def _format_errors(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration ({source}):"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            lines.append(f"  {key}: unknown key (check the spelling; see the README for the keys)")
        else:
            lines.append(f"  {key}: {e['msg']} (got {e.get('input')!r})")
    return "\n".join(lines)


def load_config(
    path: str | Path | None = None,
    profile: str | None = None,
    overrides: dict[str, Any] | None = None,
    env: dict[str, str] | None = None,
) -> Config:
    """Build the configuration. ``path`` None reads /etc/robotd/robotd.toml only if it exists.

    Precedence (later wins): defaults, the profile, the file, the environment, ``overrides``.
    """
    env = dict(os.environ) if env is None else env
    file_data: dict[str, Any] = {}
    source = "defaults"
    cfg_path = Path(path) if path is not None else (DEFAULT_CONFIG_FILE if DEFAULT_CONFIG_FILE.exists() else None)
    if cfg_path is not None:
        try:
            file_data = tomllib.loads(cfg_path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {cfg_path} does not exist") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {cfg_path} is not valid TOML: {e}") from None
        source = str(cfg_path)
    env_data = _env_overrides(env)
    name = profile or (overrides or {}).get("profile") or env_data.get("profile") or file_data.get("profile") or "sim"
    if name not in PROFILES:
        raise ConfigError(f"unknown profile {name!r}: choose one of {', '.join(PROFILES)}")
    data = _merge(PROFILES[name], file_data)
    data = _merge(data, env_data)
    data = _merge(data, overrides or {})
    data["profile"] = name
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_errors(e, source)) from None
