"""kill -9 at random moments while maps and the object map are being written.

Two layers, 100 kills in all:

- a writer subprocess that runs the daemon's own save code (``map_files.save_map``,
  ``ObjectStore.save``) in a tight loop and is SIGKILLed at a random instant, 95
  times; after every kill the files must hold a whole old or a whole new version:
  map.yaml, its image and its pose graph parse and belong to the same save, SQLite passes
  ``PRAGMA integrity_check`` and every object comes from one transaction;
- the real ``robotd`` process, killed 5 times while the API saves maps and forgets
  objects; each restart must start, list the map, load it and serve the objects.

Plus: a corrupt map or object database found at start-up is moved aside with a
clear message and the daemon starts anyway.

Run as a script (``python tests/test_kill.py writer DIR SEED``) it is the writer.
"""

from __future__ import annotations

import os
import random
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
RES = 0.05
WRITER_KILLS = 95
DAEMON_KILLS = 5
N_OBJECTS = 12


# ---------------------------------------------------------------------------- the writer


def _map_for(gen: int):
    """A map whose every file says which save it came from.

    Width and origin both follow ``gen``; the graph records ``gen`` and the image's
    shape; the image's first free pixel count encodes ``gen`` too. A map made of two
    saves' files cannot pass ``_check_map``.
    """
    from robotd.mapping.map_files import MapData

    h, w = 30 + gen % 11, 40 + gen % 29
    rng = np.random.default_rng(gen)
    occ = rng.choice(np.array([-1, 0, 100], np.int8), size=(h, w))
    graph = {
        "generation": np.array([gen]),
        "shape": np.array([h, w]),
        "nodes": rng.normal(size=(50 + gen % 50, 3)),
        "checksum": np.array([int(occ.astype(np.int64).sum())]),
    }
    return MapData(occ, RES, (-w * RES / 2, -h * RES / 2, 0.0), graph)


def _objects_for(gen: int):
    from robotd.semantic.store import StoredObject

    now = time.time()
    return [
        StoredObject(f"box#{i}", "box", gen * 0.001 + i, -float(i), 0.9, "present", now - 10, now, gen, 0, None,
                     [(gen * 0.001 + i, -float(i), 1.0)] * (1 + gen % 20))
        for i in range(N_OBJECTS)
    ]


def writer(directory: Path, seed: int) -> None:
    """Save, save, save: maps "a" and "b" and the object map, until killed."""
    from robotd.mapping.map_files import save_map
    from robotd.semantic.store import ObjectStore

    store = ObjectStore(directory / "objects.sqlite")
    gen = seed * 100_000
    print("ready", flush=True)
    while True:
        gen += 1
        save_map(directory / "maps" / ("a" if gen % 2 else "b"), _map_for(gen))
        store.save(_objects_for(gen), deleted=[f"gone#{gen - 1}"])


# ---------------------------------------------------------------------------- checks


def _check_map(d: Path) -> int | None:
    """The generation of the map in ``d`` (None if it was never written); fails on any torn set."""
    from robotd.mapping.map_files import load_map

    if not (d / "map.yaml").exists():
        return None
    m = load_map(d)  # raises MapFileError on a torn or corrupt file
    assert m.graph is not None, f"{d}: map.yaml exists but the pose graph does not load"
    gen = int(m.graph["generation"][0])
    h, w = m.occupancy.shape
    assert tuple(m.graph["shape"]) == (h, w), f"{d}: image {w}x{h} is from another save than the pose graph (gen {gen})"
    assert abs(m.origin[0] + w * RES / 2) < 1e-4 and abs(m.origin[1] + h * RES / 2) < 1e-4, \
        f"{d}: map.yaml origin {m.origin} is from another save than the {w}x{h} image"
    assert m.resolution == pytest.approx(RES)
    expect = _map_for(gen)
    assert np.array_equal(m.occupancy, expect.occupancy), f"{d}: image content is not save {gen}'s"
    return gen


def _check_objects(db: Path) -> int | None:
    """The generation of the object map (None if empty); fails on corruption or a half transaction."""
    if not db.exists():
        return None
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        con.close()
    from robotd.semantic.store import ObjectStore

    store = ObjectStore(db)
    try:
        assert store.moved_aside is None, f"a clean kill made the store quarantine {db}"
        objs = store.load()
    finally:
        store.close()
    if not objs:
        return None
    gens = {o.sightings for o in objs}
    assert len(objs) == N_OBJECTS and len(gens) == 1, f"objects from several transactions: {sorted(gens)}"
    return gens.pop()


def _no_leftover_quarantine(d: Path) -> None:
    bad = [p.name for p in d.rglob("*corrupt*")]
    assert not bad, f"files were quarantined after clean kills: {bad}"


def test_writer_killed_95_times_leaves_whole_maps_and_objects(tmp_path):
    pytest.importorskip("robotd.mapping.map_files", reason="the mapper's map files are not in this build")
    rng = random.Random(7)
    last = {"a": -1, "b": -1, "objects": -1}
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    startup = None
    for k in range(WRITER_KILLS):
        t0 = time.monotonic()
        p = subprocess.Popen([sys.executable, __file__, "writer", str(tmp_path), str(k + 1)], stdout=subprocess.PIPE,
                             env=env, cwd=REPO)
        assert p.stdout is not None
        assert p.stdout.readline().strip() == b"ready", "the writer did not start"
        startup = startup or time.monotonic() - t0
        # a spread of moments: right after start (first write in flight) up to many saves in
        time.sleep(rng.choice([0.0, rng.uniform(0, 0.02), rng.uniform(0, 0.3)]))
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        assert p.returncode == -signal.SIGKILL, "the writer ended before it was killed (a crash in the save code?)"
        for name in ("a", "b"):
            gen = _check_map(tmp_path / "maps" / name)
            if gen is not None:
                # a save never goes backwards: each process starts from a higher generation
                assert gen > last[name] or gen == last[name]
                last[name] = gen
        og = _check_objects(tmp_path / "objects.sqlite")
        if og is not None:
            assert og >= last["objects"]
            last["objects"] = og
        _no_leftover_quarantine(tmp_path)
    # the kills landed during real work, not only before the first save
    assert last["a"] > 0 and last["b"] > 0 and last["objects"] > 0
    leftovers = [p.name for p in tmp_path.rglob(".*.tmp")]
    # temp files of killed saves may remain (never read), but they must not pile up without bound
    assert len(leftovers) <= 3 * WRITER_KILLS


def test_concurrent_saves_of_one_map_leave_one_whole_map(tmp_path):
    """Two API requests saving the same name at once (two worker threads) must not delete each other's files."""
    pytest.importorskip("robotd.mapping.map_files", reason="the mapper's map files are not in this build")
    from robotd.mapping.map_files import save_map

    d = tmp_path / "m"
    threads = [threading.Thread(target=lambda k=k: [save_map(d, _map_for(k * 1000 + g)) for g in range(15)]) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert _check_map(d) is not None
    assert len(list(d.iterdir())) == 3, sorted(p.name for p in d.iterdir())  # map.yaml + its image + its graph


# ---------------------------------------------------------------------------- the whole daemon


class Robotd:
    """``python -m robotd.cli`` as a child process, its port read from the log."""

    def __init__(self, data: Path, log: Path, *extra: str) -> None:
        self.log_path = log
        self.logf = open(log, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "robotd.cli", "--port", "0", "--data-dir", str(data), "--sim-speed", "4",
             "--log-level", "info", *extra],
            stdout=self.logf, stderr=subprocess.STDOUT, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        self.url = self._wait_port()

    def _wait_port(self, timeout: float = 60.0) -> str:
        start = self.log_path.stat().st_size if self.log_path.exists() else 0
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"robotd exited with {self.proc.returncode}:\n{self.log_path.read_text()[-3000:]}")
            text = self.log_path.read_bytes()[start:].decode(errors="replace")
            m = re.search(r"dashboard on http://127\.0\.0\.1:(\d+)/", text)
            if m and "Started server process" in text:
                return f"http://127.0.0.1:{m.group(1)}"
            time.sleep(0.05)
        raise AssertionError("robotd did not report its port")

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)
        self.logf.close()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.logf.close()


def _seed_objects(db: Path, n: int) -> None:
    from robotd.semantic.store import ObjectStore, StoredObject

    store = ObjectStore(db)
    now = time.time()
    store.save([StoredObject(f"box#{i}", "box", 0.5 + 0.1 * i, 0.2, 0.9, "present", now, now, 3, 0, None, [(0.5 + 0.1 * i, 0.2, 1.0)])
                for i in range(n)])
    store.close()


def test_robotd_killed_during_map_saves_and_object_edits_restarts_with_both(tmp_path):
    import httpx

    data = tmp_path / "data"
    _seed_objects(data / "objects.sqlite", 40)
    rng = random.Random(11)
    remembered = {f"box#{i}" for i in range(40)}
    forgotten: list[str] = []  # forgets requested in the previous run (flushed or lost with the kill)
    saved_ok: set[str] = set()
    for k in range(DAEMON_KILLS):
        r = Robotd(data, tmp_path / "robotd.log")
        try:
            with httpx.Client(base_url=r.url, timeout=10) as c:
                # the restart serves what was remembered, less some of what was forgotten: never a lost or new
                # box (the seeded class; the sim's own trash can may be detected and added meanwhile, rightly)
                names = {o["name"] for o in c.get("/api/objects").json()["objects"] if o["class"] == "box"}
                assert remembered - set(forgotten) <= names <= remembered, (sorted(remembered - names), sorted(names - remembered))
                remembered, forgotten = names, []
                if k == 0:
                    probe = c.post("/api/map/save", params={"name": "home"})
                    if probe.status_code in (404, 503):
                        pytest.skip(f"map saving is not in this build yet: {probe.json().get('detail')}")
                    assert probe.status_code == 200, probe.text
                    saved_ok.add("home")
                listed = c.get("/api/maps").json()
                listed_names = {m["name"] if isinstance(m, dict) else m for m in listed.get("maps", listed)}
                assert saved_ok <= listed_names, (saved_ok, listed)
                for name in sorted(saved_ok):
                    assert c.post("/api/map/load", params={"name": name}).status_code == 200, f"map {name} does not load after a kill"

            stop = threading.Event()

            def hammer() -> None:
                with httpx.Client(base_url=r.url, timeout=5) as c2:
                    i = 0
                    while not stop.is_set():
                        i += 1
                        try:
                            c2.post("/api/map/save", params={"name": f"m{i % 3}"})
                            left = sorted(remembered - set(forgotten))
                            if i % 4 == 0 and left:
                                forgotten.append(left[0])
                                c2.delete(f"/api/objects/{left[0].replace('#', '%23')}")
                        except httpx.HTTPError:
                            return  # the daemon was killed under us

            t = threading.Thread(target=hammer, daemon=True)
            t.start()
            time.sleep(rng.uniform(0.5, 2.5))
            r.kill()
            stop.set()
            t.join(10)
        finally:
            r.stop()
        # on disk after the kill: every map the daemon wrote is whole, the database is clean
        from robotd.mapping.map_files import load_map

        for d in sorted((data / "maps").iterdir()) if (data / "maps").exists() else []:
            if d.is_dir() and (d / "map.yaml").exists():
                load_map(d)
                saved_ok.add(d.name)
        con = sqlite3.connect(data / "objects.sqlite")
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        con.close()
    assert "corrupt" not in (tmp_path / "robotd.log").read_text()


# ---------------------------------------------------------------------------- corrupt files at start-up


def test_corrupt_object_db_and_map_are_moved_aside_and_robotd_starts(tmp_path):
    import httpx

    data = tmp_path / "data"
    (data / "maps" / "home").mkdir(parents=True)
    (data / "objects.sqlite").write_bytes(b"SQLite format 3\x00" + os.urandom(4096))
    (data / "maps" / "home" / "map.yaml").write_text("image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    (data / "maps" / "home" / "map.pgm").write_bytes(b"P5\n100 100\n255\n" + b"\x00" * 10)  # truncated
    from robotd.mapping.map_files import save_map

    save_map(data / "maps" / "kept", _map_for(5))  # a good map beside it stays
    r = Robotd(data, tmp_path / "robotd.log")
    try:
        with httpx.Client(base_url=r.url, timeout=10) as c:
            assert c.get("/api/health").status_code == 200
            assert c.get("/api/objects").json()["objects"] == []
            maps = c.get("/api/maps").json()
            maps = maps.get("maps", maps) if isinstance(maps, dict) else maps
            assert [m["name"] for m in maps] == ["kept"] and maps[0]["valid"], maps
        log = r.log_text()
        assert re.search(r"maps/home is corrupt \(saved map 'home' does not load: .*truncated.*moved it aside", log), log[-2000:]
        assert list((data / "maps").glob("home.corrupt-*")), "the corrupt map was not kept for inspection"
        assert re.search(r"objects\.sqlite.*unreadable.*moved it aside", log), log[-2000:]
        assert list(data.glob("objects.sqlite.corrupt-*")), "the corrupt database was not kept for inspection"
        con = sqlite3.connect(data / "objects.sqlite")
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        con.close()
    finally:
        r.stop()


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "writer":
    sys.path.insert(0, str(REPO))
    writer(Path(sys.argv[2]), int(sys.argv[3]))
