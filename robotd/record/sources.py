"""Replay sources: a robotd MCAP recording or a CARMEN log as one time-ordered stream of sensor data.

A source yields ``ReplayEvent(t, stamp, kind, value)``: ``t`` is when the
message reached the bus in the original run (seconds, the replay's schedule),
``stamp`` the message's own time stamp; both are on the source's time base and
the player moves them onto the daemon's clock. ``kind`` is ``scan``, ``odom``
or ``frame``; everything downstream of the sensors (poses, maps, detections)
is recomputed by the daemon, never replayed.

MCAP events come in file order, which is the order the recorder received them
(its ``log_time``), so the replay reproduces the interleaving the live
services saw. CARMEN logs give each FLASER record's odometry fields, then its
scan, at the record's timestamp (ODOM records are not used: the corrected and
perturbed logs carry the odometry to use in FLASER, see ../shared/tools).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robotd import messages as m
from robotd.record import schemas
from robotd.record.mcapio import ReadReport, read_messages

log = logging.getLogger("robotd.replay")

SENSOR_TOPICS = {"/scan": "scan", "/odom": "odom", "/camera/image/compressed": "frame"}


@dataclass(frozen=True, slots=True)
class ReplayEvent:
    t: float  # s, the original delivery time on the source's time base
    stamp: float  # s, the message's own stamp on the same base
    kind: str  # "scan" | "odom" | "frame"
    value: Any  # m.Scan | m.Odometry | m.Frame, stamped with ``stamp``


@dataclass
class SourceInfo:
    path: str
    format: str  # "mcap" | "carmen"
    duration: float | None = None  # s; None when a crashed recording has no summary
    counts: dict[str, int] = field(default_factory=dict)  # expected events by kind, where known
    intrinsics: m.CameraIntrinsics | None = None
    robot: dict[str, Any] = field(default_factory=dict)  # robot geometry to apply to the config
    has_camera: bool = False
    notes: list[str] = field(default_factory=list)


class ReplaySource:
    info: SourceInfo

    def events(self) -> Iterator[ReplayEvent]:
        raise NotImplementedError


def open_source(path: str | Path) -> ReplaySource:
    """An MCAP recording (by its magic bytes) or else a CARMEN log (plain or gzipped)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"replay file {p} does not exist")
    with open(p, "rb") as fh:
        magic = fh.read(8)
    if magic == b"\x89MCAP0\r\n":
        return McapSource(p)
    return CarmenSource(p)


# ----------------------------------------------------------------- MCAP

EXPECTED_SCHEMAS = {t: schemas.schema_name(t) for t in SENSOR_TOPICS}


class NotARecording(ValueError):
    """An MCAP file whose sensor channels are not robotd's (e.g. a ROS 2 bag)."""


def _check_channel(path: Path, topic: str, encoding: str, schema: str) -> None:
    if topic in EXPECTED_SCHEMAS and (encoding != "json" or schema != EXPECTED_SCHEMAS[topic]):
        raise NotARecording(
            f"{path}: channel {topic} holds {encoding} {schema or '(no schema)'}, not robotd's JSON "
            f"{EXPECTED_SCHEMAS[topic]}; robotd replays its own recordings and CARMEN logs"
        )



class McapSource(ReplaySource):
    def __init__(self, path: Path) -> None:
        self.path = path
        self.info = SourceInfo(str(path), "mcap")
        self._probe()

    def _probe(self) -> None:
        info = self.info
        try:
            from mcap.reader import make_reader

            with open(self.path, "rb") as fh:
                summary = make_reader(fh).get_summary()
            if summary is not None:
                for ch in summary.channels.values():
                    sc = summary.schemas.get(ch.schema_id)
                    _check_channel(self.path, ch.topic, ch.message_encoding, sc.name if sc else "")
            if summary is not None and summary.statistics is not None:
                st = summary.statistics
                info.duration = (st.message_end_time - st.message_start_time) / 1e9
                by_topic = {ch.id: ch.topic for ch in summary.channels.values()}
                for cid, n in st.channel_message_counts.items():
                    kind = SENSOR_TOPICS.get(by_topic.get(cid, ""))
                    if kind:
                        info.counts[kind] = info.counts.get(kind, 0) + n
                info.has_camera = info.counts.get("frame", 0) > 0
        except NotARecording:
            raise
        except Exception as e:  # no summary: a recording that did not finish (crash, power cut)
            info.notes.append(f"no summary ({type(e).__name__}); the recording did not finish: replaying its complete chunks")
        # Geometry and intrinsics sit at the start of the file: read only until they are found.
        rep = ReadReport()
        for i, msg in enumerate(read_messages(self.path, rep, topics={"/camera/calibration", "/scan", "/camera/image/compressed"})):
            if msg.topic == "/camera/calibration":  # written only when the run had a camera
                info.intrinsics = info.intrinsics or schemas.intrinsics_from_json(msg.json())
                info.has_camera = True
                break
            if msg.topic == "/camera/image/compressed":
                info.has_camera = True
            if i > 500:
                break
        meta = rep.metadata.get("robotd", {})
        if meta.get("robot"):
            info.robot = json.loads(meta["robot"])
        k = json.loads(meta.get("intrinsics") or "null")
        if k:
            info.intrinsics = m.CameraIntrinsics(int(k[0]), int(k[1]), *map(float, k[2:6]))
        if info.intrinsics is not None:
            info.has_camera = info.has_camera or info.counts.get("frame", 0) > 0

    def events(self) -> Iterator[ReplayEvent]:
        t0: int | None = None
        rep = ReadReport()
        for msg in read_messages(self.path, rep, topics=set(SENSOR_TOPICS)):
            if t0 is None:
                t0 = msg.log_time
            t = (msg.log_time - t0) / 1e9
            stamp = (msg.publish_time - t0) / 1e9
            kind = SENSOR_TOPICS[msg.topic]
            if msg.schema != EXPECTED_SCHEMAS[msg.topic]:
                _check_channel(self.path, msg.topic, "json", msg.schema)
            d = msg.json()
            if kind == "scan":
                value: Any = schemas.scan_from_json(d, stamp)
            elif kind == "odom":
                value = schemas.odom_from_json(d, stamp)
            else:
                img = cv2.imdecode(np.frombuffer(schemas.jpeg_from_json(d), np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    log.warning("%s: skipping an undecodable camera frame at %.3f s", self.path, t)
                    continue
                value = m.Frame(stamp, img, seq=int(d.get("seq", 0)), frame_id=str(d.get("frame_id", "camera")))
            yield ReplayEvent(t, stamp, kind, value)
        if rep.truncated:
            log.warning("%s ends inside a chunk (%s): replayed up to its last complete chunk", self.path, rep.error)


# ----------------------------------------------------------------- CARMEN


class CarmenSource(ReplaySource):
    """FLASER records as lidar scans (any beam count; ``fov_deg``, 180° in every known log) + odometry."""

    def __init__(self, path: Path, fov_deg: float | None = None) -> None:
        from robotd.mapping.carmen import read_log

        self.path = path
        self.params = carmen_params(path)
        if fov_deg is not None:
            self.fov = math.radians(fov_deg)
        else:
            # carmen.ini writes the FOV in degrees in some versions, radians in others (3.14159)
            v = _float(self.params.get("laser_front_laser_fov"), 180.0)
            self.fov = v if v <= 2 * math.pi + 0.01 else math.radians(v)
        self.log = read_log(path)
        L = self.log.lasers
        self.info = SourceInfo(str(path), "carmen", duration=self.log.duration, counts={"scan": len(L), "odom": len(L)})
        # The FLASER odometry is the robot's; the laser sits robot_frontlaser_offset ahead of it.
        self.info.robot = {"lidar_x": _float(self.params.get("robot_frontlaser_offset"), 0.0), "lidar_y": 0.0, "lidar_yaw": 0.0}
        allr = np.concatenate([rec.ranges for rec in L])
        top = float(allr.max())
        # SICK lasers write their maximum (81.83 / 81.91 m) for "no return": if the top value
        # recurs it is that sentinel, and the valid range ends just below it. The log's own
        # robot_front_laser_max, when given, caps it further.
        self.range_max = top - 0.01 if np.mean(allr >= top - 1e-3) > 0.005 else top
        self.range_max = min(self.range_max, _float(self.params.get("robot_front_laser_max"), math.inf))
        dts = np.diff([rec.stamp for rec in L])
        self.period = float(np.median(dts)) if len(dts) else 0.2
        self.info.notes.append(
            f"{len(L)} scans of {len(L[0].ranges)} beams over {math.degrees(self.fov):.0f}°, range max {self.range_max:.2f} m, "
            f"laser {self.info.robot['lidar_x']:+.3f} m ahead of the odometry origin"
        )

    def events(self) -> Iterator[ReplayEvent]:
        L = self.log.lasers
        t0 = L[0].stamp
        prev: tuple[float, np.ndarray] | None = None
        for rec in L:
            t = rec.stamp - t0
            x, y, th = (float(v) for v in rec.odom)
            twist = m.Twist()
            if prev is not None and t > prev[0]:
                dt = t - prev[0]
                d = m.Pose2D(*prev[1]).between(m.Pose2D(x, y, th))
                twist = m.Twist(math.copysign(math.hypot(d.x, d.y), d.x) / dt, d.theta / dt)
            prev = (t, np.array([x, y, th]))
            yield ReplayEvent(t, t, "odom", m.Odometry(t, m.Pose2D(x, y, m.wrap_angle(th)), twist))
            n = len(rec.ranges)
            scan = m.Scan(
                stamp=t,
                ranges=rec.ranges.astype(np.float32, copy=True),
                angle_min=-self.fov / 2.0,
                angle_increment=self.fov / (n - 1) if n > 1 else 0.0,
                range_min=0.05,
                range_max=self.range_max,
                time_increment=0.0,  # CARMEN keeps no beam timing: no de-skew
                scan_time=self.period,
            )
            yield ReplayEvent(t, t, "scan", scan)


def carmen_params(path: Path) -> dict[str, str]:
    """The log's PARAM lines (name → value): laser offset, range limit, field of view."""
    from robotd.mapping.carmen import open_text

    out: dict[str, str] = {}
    with open_text(path) as fh:
        for line in fh:
            if line.startswith("PARAM "):
                tok = line.split()
                if len(tok) >= 3:
                    out[tok[1]] = tok[2]
    return out


def _float(v: str | None, default: float) -> float:
    try:
        return float(v) if v is not None else default
    except ValueError:
        return default
