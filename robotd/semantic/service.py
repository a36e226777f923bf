"""The object-map service: bus.detections in, bus.objects out, SQLite underneath.

``bus.objects`` carries a tuple of ``ObjectView`` (the API's JSON shape via
``as_json()``); it is republished whenever an object changes. Writes go to the
database in a worker thread, batched (at most ``flush_hz`` transactions a
second), so the event loop never waits on the disk.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from robotd.bus import Bus
from robotd.clock import Clock
from robotd.config import Config
from robotd.semantic.objectmap import ObjectMap, ObjectMapParams
from robotd.semantic.store import ObjectStore, StoredObject

log = logging.getLogger("robotd.semantic")


@dataclass(frozen=True)
class ObjectView:
    name: str
    cls: str
    x: float
    y: float
    confidence: float
    state: str
    last_seen: float  # Unix seconds
    first_seen: float
    sightings: int
    reason: str | None

    @classmethod
    def of(cls, o: StoredObject) -> ObjectView:
        return cls(o.name, o.cls, o.x, o.y, o.confidence, o.state, o.last_seen, o.first_seen, o.sightings, o.reason)

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "class": self.cls,
            "position": {"x": round(self.x, 3), "y": round(self.y, 3)},
            "last_seen": round(self.last_seen, 3),
            "last_seen_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(self.last_seen)),
            "first_seen": round(self.first_seen, 3),
            "confidence": round(self.confidence, 3),
            "state": self.state,
            "sightings": self.sightings,
            "reason": self.reason,
        }


def params_from_config(cfg: Config) -> ObjectMapParams:
    n = cfg.navigation
    return ObjectMapParams(
        gate=dict(n.gate), default_gate=n.default_gate, min_score=n.min_score, miss_range=n.miss_range,
        missing_after=n.missing_after, hfov=math.radians(cfg.camera.hfov_deg), camera_x=cfg.robot.camera_x,
        lidar_x=cfg.robot.lidar_x,
    )


class ObjectMapService:
    name = "objects"

    def __init__(self, bus: Bus, cfg: Config, clock: Clock) -> None:
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        self.path = cfg.data_path() / "objects.sqlite"
        self.store = ObjectStore(self.path, synchronous=cfg.navigation.db_synchronous)
        self.map = ObjectMap(params_from_config(cfg), self.store.load())
        self._flush_period = 1.0 / cfg.navigation.flush_hz
        self._wake = asyncio.Event()
        log.info("object map: %d objects from %s", len(self.map.objects), self.path)
        self._publish()

    # ------------------------------------------------------------------ interface for the API and navigation

    def views(self) -> list[ObjectView]:
        return [ObjectView.of(o) for o in sorted(self.map.objects.values(), key=lambda o: o.name)]

    def get(self, name: str) -> ObjectView | None:
        o = self.map.get(name)
        return ObjectView.of(o) if o else None

    def of_class(self, cls: str, include_missing: bool = False) -> list[ObjectView]:
        return [ObjectView.of(o) for o in self.map.of_class(cls, include_missing)]

    def forget(self, name: str) -> bool:
        ok = self.map.forget(name)
        if ok:
            log.info("forgot object %s", name)
            self._changed()
        return ok

    def mark_missing(self, name: str, reason: str) -> bool:
        ok = self.map.mark_missing(name, reason)
        if ok:
            log.info("object %s marked missing: %s", name, reason)
            self._changed()
        return ok

    def status(self) -> dict[str, Any]:
        objs = self.map.objects.values()
        return {"objects": len(self.map.objects), "missing": sum(o.state == "missing" for o in objs), "database": str(self.path),
                "moved_aside": str(self.store.moved_aside) if self.store.moved_aside else None}

    # ------------------------------------------------------------------ internals

    def _publish(self) -> None:
        self.bus.objects.publish(tuple(self.views()))

    def _changed(self) -> None:
        self._publish()
        self._wake.set()

    async def _flusher(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            await self.flush()
            await asyncio.sleep(self._flush_period)

    async def flush(self) -> None:
        changed, deleted = self.map.take_changes()
        if changed or deleted:
            # copies: the loop goes on mutating the live objects while the thread writes
            snap = [StoredObject(**{**o.__dict__, "observations": list(o.observations)}) for o in changed]
            await asyncio.to_thread(self.store.save, snap, deleted)

    async def run(self) -> None:
        flusher = asyncio.create_task(self._flusher())
        try:
            async for dets in self.bus.detections.subscribe(skip_current=True):
                if self.map.observe(dets, self.bus.scan.latest, self.clock.now(), time.time()):
                    self._changed()
        finally:
            flusher.cancel()
            try:
                await self.flush()
            except Exception:
                log.exception("could not write the object map at shutdown")
