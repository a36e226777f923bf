"""The object map on disk: one SQLite file beside the maps (``objects.sqlite``).

Why SQLite: every update is one transaction, so a ``kill -9`` or a power cut at
any instant leaves either the old or the new state, never half a write (the
thesis's JSON text file could be left empty by an unlucky moment). WAL mode
lets the API read while the service writes; ``synchronous=NORMAL`` in WAL mode
is still crash-consistent (a power cut may lose the last few hundred ms of
sightings, never corrupt the file).

A file that is not a database, or fails SQLite's own check, at start-up is
moved aside as ``objects.sqlite.corrupt-<time>`` with a log line that says so,
and a fresh one is started: a robot must not refuse to boot over its memory.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("robotd.semantic.store")

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS objects (
    name        TEXT PRIMARY KEY,
    cls         TEXT NOT NULL,
    x           REAL NOT NULL,
    y           REAL NOT NULL,
    confidence  REAL NOT NULL,
    state       TEXT NOT NULL,
    first_seen  REAL NOT NULL,
    last_seen   REAL NOT NULL,
    sightings   INTEGER NOT NULL,
    misses      INTEGER NOT NULL,
    reason      TEXT,
    observations TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


@dataclass
class StoredObject:
    """One remembered object, as persisted. Times are wall-clock Unix seconds (they outlive the daemon)."""

    name: str
    cls: str
    x: float
    y: float
    confidence: float
    state: str  # "present" | "missing"
    first_seen: float
    last_seen: float
    sightings: int = 0
    misses: int = 0
    reason: str | None = None
    observations: list[tuple[float, float, float]] = field(default_factory=list)  # recent (x, y, weight)


class ObjectStore:
    def __init__(self, path: str | Path, synchronous: str = "NORMAL") -> None:
        self.path = Path(path)
        self.synchronous = synchronous
        self.moved_aside: Path | None = None
        self._lock = threading.Lock()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._conn = self._open()
        except sqlite3.DatabaseError as e:
            self.moved_aside = self._move_aside(str(e))
            self._conn = self._open()

    def _open(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=5.0, isolation_level=None, check_same_thread=False)
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute(f"PRAGMA synchronous={self.synchronous}")
            row = conn.execute("PRAGMA quick_check").fetchone()
            if row is None or row[0] != "ok":
                raise sqlite3.DatabaseError(f"integrity check failed: {row[0] if row else 'no answer'}")
            conn.executescript(_SCHEMA)
            conn.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            # a quick read of every row: a torn page shows up here rather than mid-run
            conn.execute("SELECT count(*), sum(length(observations)) FROM objects").fetchone()
        except sqlite3.DatabaseError:
            conn.close()
            raise
        return conn

    def _move_aside(self, why: str) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        dest = self.path.with_name(f"{self.path.name}.corrupt-{stamp}")
        for suffix in ("", "-wal", "-shm"):
            src = Path(str(self.path) + suffix)
            if src.exists():
                src.replace(Path(str(dest) + suffix))
        log.error(
            "object database %s is unreadable (%s): moved it aside to %s and started an empty one; "
            "the robot has forgotten where objects are and will find them again as it sees them",
            self.path, why, dest,
        )
        return dest

    # ------------------------------------------------------------------ reads

    def load(self) -> list[StoredObject]:
        with self._lock:
            rows = self._conn.execute(
                "SELECT name, cls, x, y, confidence, state, first_seen, last_seen, sightings, misses, reason, observations "
                "FROM objects ORDER BY name"
            ).fetchall()
        out = []
        for r in rows:
            try:
                obs = [tuple(map(float, o)) for o in json.loads(r[11])]
            except (ValueError, TypeError):
                obs = []
            out.append(StoredObject(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10], obs))  # type: ignore[arg-type]
        return out

    # ------------------------------------------------------------------ writes

    def save(self, changed: list[StoredObject], deleted: list[str] = ()) -> None:
        """Write ``changed`` and delete ``deleted`` in one transaction: all of it or none of it."""
        if not changed and not deleted:
            return
        with self._lock:
            c = self._conn
            c.execute("BEGIN IMMEDIATE")
            try:
                for name in deleted:
                    c.execute("DELETE FROM objects WHERE name = ?", (name,))
                c.executemany(
                    "INSERT INTO objects(name, cls, x, y, confidence, state, first_seen, last_seen, sightings, misses, reason, observations) "
                    "VALUES (?,?,?,?,?,?,?,?,?,?,?,?) ON CONFLICT(name) DO UPDATE SET cls=excluded.cls, x=excluded.x, y=excluded.y, "
                    "confidence=excluded.confidence, state=excluded.state, first_seen=excluded.first_seen, last_seen=excluded.last_seen, "
                    "sightings=excluded.sightings, misses=excluded.misses, reason=excluded.reason, observations=excluded.observations",
                    [
                        (o.name, o.cls, o.x, o.y, o.confidence, o.state, o.first_seen, o.last_seen, o.sightings, o.misses, o.reason,
                         json.dumps([[round(v, 4) for v in ob] for ob in o.observations]))
                        for o in changed
                    ],
                )
                c.execute("COMMIT")
            except BaseException:
                c.execute("ROLLBACK")
                raise

    def close(self) -> None:
        with self._lock:
            try:
                self._conn.close()
            except sqlite3.Error:
                pass
