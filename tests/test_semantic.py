"""The object map: association, fusion, instances, the dynamic room, persistence and crash safety."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from robotd.messages import Detection, Detections, Pose2D, Scan
from robotd.semantic.objectmap import ObjectMap, ObjectMapParams
from robotd.semantic.store import ObjectStore

REPO = Path(__file__).resolve().parents[1]


def det(cls: str, x: float, y: float, robot: Pose2D = Pose2D(), score: float = 0.9) -> Detection:
    d = math.hypot(x - robot.x, y - robot.y)
    b = math.atan2(y - robot.y, x - robot.x) - robot.theta
    return Detection(cls, score, (0, 0, 10, 10), b, d, (x, y))


def frame(items: list[Detection], robot: Pose2D = Pose2D(), t: float = 0.0) -> Detections:
    return Detections(t, 0, tuple(items), robot)


def see(m: ObjectMap, cls: str, x: float, y: float, n: int = 4, t0: float = 0.0, robot: Pose2D = Pose2D(), rng=None) -> float:
    t = t0
    for i in range(n):
        jx, jy = (rng.normal(0, 0.03, 2) if rng is not None else (0.0, 0.0))
        m.observe(frame([det(cls, x + jx, y + jy, robot)], robot, t), None, t, 1000.0 + t)
        t += 0.2
    return t


def test_sightings_fuse_into_one_named_object_near_the_truth():
    rng = np.random.default_rng(0)
    m = ObjectMap()
    see(m, "trash_can", 1.5, 0.2, n=12, rng=rng)
    objs = list(m.objects.values())
    assert [o.name for o in objs] == ["trash_can#1"]
    assert math.hypot(objs[0].x - 1.5, objs[0].y - 0.2) < 0.03
    assert objs[0].confidence > 0.9 and objs[0].state == "present"


def test_one_bad_range_does_not_drag_the_position():
    m = ObjectMap()
    t = see(m, "trash_can", 1.5, 0.0, n=10)
    # one wild sighting inside the gate (a range from the wall behind)
    m.observe(frame([det("trash_can", 1.95, 0.0)], t=t), None, t, 2000.0)
    o = m.get("trash_can#1")
    assert abs(o.x - 1.5) < 0.03


def test_a_single_false_match_does_not_create_an_object():
    m = ObjectMap()
    m.observe(frame([det("robot", 1.0, 1.0)]), None, 0.0, 1000.0)
    assert not m.objects


def test_two_instances_of_a_class_get_numbered_names():
    m = ObjectMap()
    t = see(m, "trash_can", 1.5, 0.0)
    see(m, "trash_can", 1.5, 1.8, t0=t)
    assert sorted(m.objects) == ["trash_can#1", "trash_can#2"]
    assert m.get("trash_can#2").y == pytest.approx(1.8, abs=0.01)


def _open_scan(r: float = 3.0) -> Scan:
    return Scan(0.0, np.full(360, r, np.float32))


def test_looking_at_an_empty_spot_makes_the_object_missing(caplog):
    m = ObjectMap()
    t = see(m, "water_bottle", 1.2, 0.0)
    with caplog.at_level("INFO", logger="robotd.semantic"):
        for i in range(10):
            m.observe(frame([], t=t), _open_scan(), t, 2000.0 + i)
            t += 0.2
    o = m.get("water_bottle#1")
    assert o.state == "missing" and o.reason
    # the log says so once, with where it was looked for from: an object that vanishes is traced back by it
    said = [r.getMessage() for r in caplog.records if "marked missing" in r.getMessage()]
    assert len(said) == 1 and "water_bottle#1" in said[0] and "(1.20, 0.00)" in said[0], said


def test_no_miss_when_looking_away_or_when_occluded():
    m = ObjectMap()
    t = see(m, "water_bottle", 1.2, 0.0)
    away = Pose2D(0.0, 0.0, math.pi)  # facing the other way
    blocked = _open_scan(3.0)
    ranges = blocked.ranges.copy()
    ranges[:5] = 0.6  # a person between the robot and the bottle (beams near 0 rad)
    ranges[-5:] = 0.6
    occluded = Scan(0.0, ranges)
    for i in range(20):
        m.observe(frame([], away, t), _open_scan(), t, 2000.0 + i)
        m.observe(frame([], Pose2D(), t), occluded, t, 2000.0 + i)
        t += 0.2
    assert m.get("water_bottle#1").state == "present"


def test_a_confident_sighting_elsewhere_moves_a_missing_object():
    m = ObjectMap()
    t = see(m, "trash_can", 1.5, 0.0)
    for i in range(10):
        m.observe(frame([], t=t), _open_scan(), t, 2000.0 + i)
        t += 0.2
    assert m.get("trash_can#1").state == "missing"
    robot = Pose2D(0.0, 0.0, math.pi / 2)
    see(m, "trash_can", 0.3, 1.6, t0=t, robot=robot)
    assert list(m.objects) == ["trash_can#1"]  # moved, not duplicated
    o = m.get("trash_can#1")
    assert o.state == "present" and math.hypot(o.x - 0.3, o.y - 1.6) < 0.02


def test_store_round_trip_and_forget(tmp_path: Path):
    path = tmp_path / "objects.sqlite"
    m = ObjectMap()
    t = see(m, "trash_can", 1.5, 0.0)
    see(m, "power_outlet", -1.0, 2.0, t0=t)
    store = ObjectStore(path)
    store.save(*m.take_changes())
    store.close()
    again = ObjectMap(objects=ObjectStore(path).load())
    assert sorted(again.objects) == ["power_outlet#1", "trash_can#1"]
    assert again.get("trash_can#1").x == pytest.approx(m.get("trash_can#1").x)
    assert again.forget("trash_can#1")
    s2 = ObjectStore(path)
    s2.save(*again.take_changes())
    assert [o.name for o in ObjectStore(path).load()] == ["power_outlet#1"]


WRITER = textwrap.dedent(
    """
    import sys
    from robotd.semantic.store import ObjectStore, StoredObject
    store = ObjectStore(sys.argv[1])
    start = max([o.sightings for o in store.load()] + [0])
    i = start
    while True:
        i += 1
        objs = [StoredObject(f"trash_can#{k}", "trash_can", float(i), float(-i), 0.5, "present", 1.0, float(i), i, 0, None,
                             [(float(i), float(j), 1.0) for j in range(30)]) for k in range(1, 6)]
        store.save(objs)
        if i == start + 20:
            print("writing", flush=True)
    """
)


def test_object_map_survives_kill_9_during_writes(tmp_path: Path):
    path = tmp_path / "objects.sqlite"
    rng = np.random.default_rng(1)
    last = 0
    for round_ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=REPO, stdout=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(float(rng.uniform(0.02, 0.3)))  # somewhere in the middle of a transaction, probably
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        store = ObjectStore(path)
        assert store.moved_aside is None
        objs = store.load()
        store.close()
        # every transaction is whole: all five objects carry the same write number, and it only grows
        assert len(objs) == 5
        counts = {o.sightings for o in objs}
        assert len(counts) == 1
        n = counts.pop()
        assert n > last
        assert all(o.x == n and o.y == -n and len(o.observations) == 30 for o in objs)
        last = n


def test_a_corrupt_database_is_moved_aside_and_a_fresh_one_started(tmp_path: Path, caplog):
    path = tmp_path / "objects.sqlite"
    path.write_bytes(b"this is not a database, it is a shopping list" * 100)
    with caplog.at_level("ERROR"):
        store = ObjectStore(path)
    assert store.moved_aside is not None and store.moved_aside.exists()
    assert "moved it aside" in caplog.text
    assert store.load() == []
    m = ObjectMap()
    see(m, "robot", 1.0, 1.0)
    store.save(*m.take_changes())
    assert [o.name for o in ObjectStore(path).load()] == ["robot#1"]
    assert sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_objects_survive_a_daemon_restart_and_forget_is_persisted(make_daemon):
    off = {"perception": {"enabled": False}, "mapping": {"enabled": False}}
    d = make_daemon(off)
    robot = Pose2D(0.0, 0.0, 0.0)
    for i in range(5):
        dets = frame([det("trash_can", 1.5, 0.2, robot)], robot, d.ctx.clock.now())
        d.call(d.ctx.bus.detections.publish, dets)
        time.sleep(0.12)
    c = d.client()
    objs = d.wait_for(lambda: c.get("/api/objects").json()["objects"], 5, what="the trash can in the object map")
    assert [o["name"] for o in objs] == ["trash_can#1"]
    pos = objs[0]["position"]
    d.stop()

    d2 = make_daemon(off)
    c2 = d2.client()
    again = c2.get("/api/objects").json()["objects"]
    assert [o["name"] for o in again] == ["trash_can#1"] and again[0]["position"] == pos
    assert c2.delete("/api/objects/trash_can%231").status_code == 200
    assert c2.get("/api/objects").json()["objects"] == []
    d2.stop()

    d3 = make_daemon(off)
    assert d3.client().get("/api/objects").json()["objects"] == []


def test_a_can_behind_the_wall_of_the_next_room_is_not_missed_through_it():
    # house run (seed 5): a can 0.36 m behind the wall between two rooms, the robot in the next room
    # 1.6 m away with the can in the camera's view. The lidar's return off the wall was 0.5 m short of
    # the can, inside the can's association gate (0.6 m), so each frame counted as a look at the can
    # that did not see it; 15 s there and it was marked missing, and "go to the trash can" drove to the
    # far one
    m = ObjectMap()
    t = see(m, "trash_can", 1.6, 0.0)
    ranges = np.full(360, 3.0, np.float32)
    ranges[:4] = 1.1  # the wall in front of it (beams near 0 rad)
    ranges[-4:] = 1.1
    walled = Scan(0.0, ranges)
    for i in range(40):
        m.observe(frame([], Pose2D(), t), walled, t, 2000.0 + i)
        t += 0.2
    assert m.get("trash_can#1").state == "present"
    # the can's own near side (0.15 m in front of its centre) hides nothing: looked at and not seen, it goes
    own = ranges.copy()
    own[:4] = own[-4:] = 1.45
    for i in range(10):
        m.observe(frame([], Pose2D(), t), Scan(0.0, own), t, 3000.0 + i)
        t += 0.2
    assert m.get("trash_can#1").state == "missing"
