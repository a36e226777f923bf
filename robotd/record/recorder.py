"""The recorder: the bus's topics into an MCAP file that Foxglove opens as it is.

The daemon always runs this service; it records from start-up when
``cfg.record`` names a file (``robotd --record run.mcap``) and otherwise waits
for ``POST /api/record/start``. The event loop only hands message objects
over; JSON, JPEG and compression happen in one writer thread, so recording
never stalls the loop. A busy writer drops camera frames (newest-wins, like the
bus), never scans, odometry or poses.

Channels (see ``robotd.record.schemas``): /scan, /odom, /tf, /pose, /map,
/camera/image/compressed, /camera/annotated/compressed, /camera/calibration,
/detections, /objects, /nav.
"""

from __future__ import annotations

import asyncio
import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2

from robotd import __version__
from robotd import messages as m
from robotd.record import schemas
from robotd.record.mcapio import ChunkedWriter

log = logging.getLogger("robotd.record")

JPEG_QUALITY = 80
MAP_INTERVAL_S = 1.0  # clock seconds between /map messages while the map changes
STATIC_INTERVAL_S = 1.0  # static transforms and calibration are repeated so a seek anywhere finds them
MAX_PENDING_FRAMES = 2  # per camera channel


class RecorderBusy(RuntimeError):
    pass


@dataclass
class _Item:
    kind: str
    stamp: float  # the message's own stamp (clock s)
    value: Any
    received: float  # when the bus delivered it (clock s): the MCAP log_time, the replay's schedule


@dataclass
class RecordingStats:
    path: str
    started_clock: float
    started_wall: float
    counts: dict[str, int] = field(default_factory=dict)
    dropped_frames: int = 0
    bytes_written: int = 0
    error: str | None = None


class _Session:
    """One open recording: its writer thread and the bus taps feeding it."""

    def __init__(self, rec: Recorder, path: Path | str, sink: Any = None) -> None:
        self.rec = rec
        self.path = path
        self.q: queue.Queue[_Item | None] = queue.Queue()
        self.pending_frames = {"frame": 0, "annotated": 0}
        self.lock = threading.Lock()
        clock = rec.clock
        # epoch0: the wall time at which the daemon's clock read 0; stamp s ↦ epoch0 + s.
        self.epoch0_ns = time.time_ns() - int(round(clock.now() * 1e9))
        self.stats = RecordingStats(str(path), clock.now(), time.time())
        # the sink: an MCAP file, or anything with the same write/maybe_flush/close/counts (live Foxglove)
        self.writer = sink if sink is not None else ChunkedWriter(path, flush_interval=rec.flush_interval)
        self.writer.add_metadata("robotd", self._metadata())
        self._last_static = -1e18
        self._last_map_stamp = -1e18
        self._last_map_version: int | None = None
        self._unwritten_map: m.OccupancyGrid | None = None
        self._map_to_odom = m.Pose2D()
        self._image_size: tuple[int, int] | None = None
        self.thread = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self.thread.start()
        self.tasks: list[asyncio.Task[None]] = []
        self.taps: list[tuple[Any, str, Any]] = []  # (topic, kind, stamp_of) the session records
        self.seen: dict[str, int] = {}  # kind → the topic's sequence number the tap last took

    def _metadata(self) -> dict[str, str]:
        cfg = self.rec.cfg
        k = self.rec.intrinsics
        return {
            "version": __version__,
            "profile": cfg.profile,
            "epoch0_ns": str(self.epoch0_ns),
            "clock_speed": str(self.rec.clock.speed),
            "robot": cfg.robot.model_dump_json(),
            "intrinsics": json.dumps(None if k is None else [k.width, k.height, k.fx, k.fy, k.cx, k.cy]),
            "replayed_from": str(cfg.replay) if getattr(cfg, "replay", None) else "",
        }

    # ------------------------------------------------------------ loop side

    def offer(self, kind: str, stamp: float, value: Any, received: float) -> None:
        if self.stats.error is not None or not self.thread.is_alive():
            return  # the writer gave up (the status says why); don't queue into nothing
        if kind in self.pending_frames:
            with self.lock:
                if self.pending_frames[kind] >= MAX_PENDING_FRAMES:
                    self.stats.dropped_frames += 1
                    return
                self.pending_frames[kind] += 1
        self.q.put(_Item(kind, stamp, value, received))

    # ------------------------------------------------------------ writer thread

    def _ns(self, stamp: float) -> int:
        return self.epoch0_ns + int(round(stamp * 1e9))

    def _put(self, topic: str, stamp: float, msg: Any, received: float | None = None) -> None:
        self.writer.write(topic, self._ns(stamp if received is None else received), schemas.dumps(msg), self._ns(stamp))

    def _write_loop(self) -> None:
        try:
            while True:
                try:
                    item = self.q.get(timeout=0.2)
                except queue.Empty:
                    self.writer.maybe_flush()
                    continue
                if item is None:
                    break
                try:
                    self._write(item)
                finally:
                    if item.kind in self.pending_frames:
                        with self.lock:
                            self.pending_frames[item.kind] -= 1
            if self._unwritten_map is not None:
                self._put("/map", self._unwritten_map.stamp, schemas.grid_json(self._unwritten_map, self._ns(self._unwritten_map.stamp)))
        except Exception as e:  # disk full, permissions…: say so in the status, stop recording
            self.stats.error = f"{type(e).__name__}: {e}"
            log.exception("recording to %s failed", self.path)
        finally:
            try:
                self.writer.close()
            except Exception as e:
                self.stats.error = self.stats.error or f"{type(e).__name__}: {e}"
                log.exception("closing %s failed", self.path)
            self.stats.counts = dict(self.writer.counts)
            try:
                self.stats.bytes_written = Path(self.path).stat().st_size
            except OSError:
                pass

    def _write(self, it: _Item) -> None:
        t, v, r = it.stamp, it.value, it.received
        if r - self._last_static >= STATIC_INTERVAL_S:
            self._last_static = r
            self._put("/tf", r, schemas.static_transforms(self.rec.cfg.robot, self._ns(r)), r)
            k = self.rec.intrinsics
            if k is None and self._image_size is not None:
                c = self.rec.cfg.camera
                k = m.CameraIntrinsics.from_fov(self._image_size[0], self._image_size[1], c.hfov_deg, c.vfov_deg)
            if k is not None:
                self._put("/camera/calibration", r, schemas.calibration_json(k, self._ns(r)), r)
        ns = self._ns(t)
        if it.kind == "scan":
            self._put("/scan", t, schemas.scan_json(v, ns), r)
        elif it.kind == "odom":
            self._put("/odom", t, schemas.odom_json(v, ns), r)
            self._put("/tf", t, {"transforms": [schemas.transform_json("odom", "base_link", v.pose, ns)]}, r)
        elif it.kind == "pose":
            self._put("/pose", t, schemas.pose_estimate_json(v, ns), r)
            self._put("/tf", t, {"transforms": [schemas.transform_json("map", "odom", v.map_to_odom, ns)]}, r)
        elif it.kind in ("frame", "annotated"):
            h, w = v.image.shape[:2]
            self._image_size = (w, h)
            ok, buf = cv2.imencode(".jpg", v.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                topic = "/camera/image/compressed" if it.kind == "frame" else "/camera/annotated/compressed"
                self._put(topic, t, schemas.jpeg_json(buf.tobytes(), ns, v.frame_id, v.seq), r)
        elif it.kind == "map":
            if v.version == self._last_map_version:
                return
            if t - self._last_map_stamp >= MAP_INTERVAL_S:
                self._put("/map", t, schemas.grid_json(v, ns), r)
                self._last_map_stamp, self._last_map_version = t, v.version
                self._unwritten_map = None
            else:
                self._unwritten_map = v  # written later or at stop, so the final map is never lost
        elif it.kind == "detections":
            self._put("/detections", t, schemas.detections_json(v, ns), r)
        elif it.kind == "objects":
            self._put("/objects", t, schemas.objects_json(v, ns), r)
        elif it.kind == "nav":
            self._put("/nav", t, schemas.nav_json(v), r)
        if self._unwritten_map is not None and t - self._last_map_stamp >= MAP_INTERVAL_S:
            g = self._unwritten_map
            self._unwritten_map = None
            self._put("/map", g.stamp, schemas.grid_json(g, self._ns(g.stamp)), r)
            self._last_map_stamp, self._last_map_version = t, g.version

    def close(self) -> None:
        """Stop the taps' input and finish the file (summary + footer). Blocks until written."""
        for task in self.tasks:
            task.cancel()
        # a value published after a tap last ran (a pose in the same loop turn as the shutdown) is the
        # latest one still on its topic: take it, so the file ends where the robot did
        now = self.rec.clock.now()
        for topic, kind, stamp_of in self.taps:
            if topic.seq > self.seen.get(kind, topic.seq):
                self.offer(kind, stamp_of(topic.latest) if stamp_of else now, topic.latest, now)
        self.q.put(None)
        self.thread.join()


class Recorder:
    """``start(path)`` / ``stop()`` / ``status()``; ``run()`` is the service the daemon supervises."""

    def __init__(self, bus: Any, cfg: Any, clock: Any) -> None:
        self.bus, self.cfg, self.clock = bus, cfg, clock
        self.intrinsics: m.CameraIntrinsics | None = None  # the daemon sets it from the camera
        self.flush_interval = 1.0
        self._session: _Session | None = None
        self._last: RecordingStats | None = None

    @property
    def recording(self) -> bool:
        return self._session is not None

    def default_path(self) -> Path:
        base = self.cfg.data_path() / "recordings" / time.strftime("robotd-%Y%m%d-%H%M%S")
        p, n = base.with_suffix(".mcap"), 1
        while p.exists():  # two recordings in one second must not overwrite each other
            n += 1
            p = base.parent / f"{base.name}-{n}.mcap"
        return p

    async def start(self, path: str | Path | None = None) -> dict[str, Any]:
        if self._session is not None:
            raise RecorderBusy(f"already recording to {self._session.path}; POST /api/record/stop first")
        p = Path(path).expanduser() if path else self.default_path()
        if p.suffix.lower() != ".mcap":
            raise ValueError(f"recording file {p} must end in .mcap (Foxglove opens MCAP files)")
        await self._open(lambda: _Session(self, p))
        log.info("recording to %s", p)
        return self.status()

    async def start_sink(self, sink: Any, label: str) -> None:
        """Feed the same channels to another sink (the live Foxglove server) instead of a file."""
        if self._session is not None:
            raise RecorderBusy(f"already feeding {self._session.path}")
        await self._open(lambda: _Session(self, label, sink))

    async def _open(self, make: Any) -> None:
        sess = await asyncio.to_thread(make)
        self._session = sess
        b = self.bus
        taps = [
            (b.scan, "scan", _stamp), (b.odom, "odom", _stamp), (b.pose, "pose", _stamp),
            (b.map, "map", _stamp), (b.frame, "frame", _stamp), (b.annotated, "annotated", _stamp),
            (b.detections, "detections", _stamp), (b.objects, "objects", None), (b.nav, "nav", None),
        ]  # fmt: skip
        sess.taps = [t for t in taps if t[1] != "annotated"]  # (see _tap: an annotated frame may be the raw one)
        for topic, kind, stamp_of in taps:
            sess.tasks.append(asyncio.create_task(self._tap(sess, topic, kind, stamp_of), name=f"record-{kind}"))

    async def _tap(self, sess: _Session, topic: Any, kind: str, stamp_of: Any) -> None:
        # (Topic.subscribe's loop, with the sequence number kept for close())
        seq = topic.seq if topic.latest is None else topic.seq - 1
        sess.seen[kind] = seq
        while True:
            seq, value = await topic.wait_newer(seq)
            sess.seen[kind] = seq
            if kind == "annotated" and value is self.bus.frame.latest:
                continue  # no perception: the annotated frame is the raw one; don't store it twice
            now = self.clock.now()
            sess.offer(kind, stamp_of(value) if stamp_of else now, value, now)

    async def stop(self) -> dict[str, Any]:
        sess = self._session
        if sess is None:
            return self.status()
        self._session = None
        await asyncio.to_thread(sess.close)
        self._last = sess.stats
        log.info("recorded %s: %s", sess.path, ", ".join(f"{k} {v}" for k, v in sorted(sess.stats.counts.items())))
        return self.status()

    def _stop_now(self) -> None:
        sess, self._session = self._session, None
        if sess is not None:
            sess.close()
            self._last = sess.stats

    def status(self) -> dict[str, Any]:
        sess = self._session
        if sess is not None:
            st = sess.stats
            return {
                "recording": True,
                "file": st.path,
                "duration_s": round(self.clock.now() - st.started_clock, 3),
                "messages": dict(sess.writer.counts),
                "dropped_frames": st.dropped_frames,
                "error": st.error,
            }
        last = self._last
        return {
            "recording": False,
            "file": last.path if last else None,
            "messages": dict(last.counts) if last else {},
            "bytes": last.bytes_written if last else 0,
            "dropped_frames": last.dropped_frames if last else 0,
            "error": last.error if last else None,
        }

    async def run(self) -> None:
        try:
            if self.cfg.record and self._session is None and self._last is None:
                await self.start(self.cfg.record)
            while True:
                await asyncio.sleep(3600)
        finally:
            # Cancelled at shutdown: finish the file synchronously, a cancelled task can't rely on awaits.
            self._stop_now()


def _stamp(v: Any) -> float:
    return float(v.stamp)
