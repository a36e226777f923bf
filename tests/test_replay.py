"""Replay: a recording or a CARMEN log drives the whole daemon instead of devices."""

from __future__ import annotations

import asyncio
import gzip
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import RunningDaemon, shared_data, sim_overrides
from drivers.replay import ReplayClock
from robotd.cli import main as cli_main
from robotd.record.schemas import quat_yaw
from robotd.record.mcapio import ReadReport, read_messages
from robotd.record.sources import CarmenSource, open_source
from support import Teleop

LIDAR_X = -0.045  # not the default: the replay must take the geometry from the recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """10 s of the simulator, driving an arc, recorded; plus what the live run ended with.

    At 1×: faster, the live mapper skips scans on a loaded 2-core machine (latest-value
    bus), and a live map built from fewer scans is not the map to compare a replay with.
    """
    tmp = tmp_path_factory.mktemp("rec")
    path = tmp / "live.mcap"
    over = sim_overrides(tmp, speed=1.0)
    over["record"] = str(path)
    over["robot"] = {"lidar_x": LIDAR_X}
    d = RunningDaemon(over).start()
    try:
        bus = d.ctx.bus
        d.wait_for(lambda: bus.scan.latest is not None and bus.frame.latest is not None, timeout=60, what="first sensor data")
        t0 = d.ctx.clock.now()
        with Teleop(d, 0.15, 0.35):
            d.wait_for(lambda: d.ctx.clock.now() >= t0 + 10.0, timeout=60, what="10 s of sim time")
    finally:
        d.stop()
    return {"path": path, "map": final_map(d), "mapping": d.ctx.mapping is not None, "tmp": tmp, "mapper": mapper_counts(d)}


def final_map(d: RunningDaemon):
    """The map with every scan the mapper took in it (bus.map is refreshed at most once a wall second)."""
    return d.ctx.mapping.current_grid() if d.ctx.mapping is not None else None


def mapper_counts(d: RunningDaemon) -> dict:
    mp = d.ctx.mapping
    return {} if mp is None else {"in": mp.scans_in, "skipped": mp.scans_skipped, "done": mp.scans_done}


def replay(tmp: Path, source: Path, speed: float, record: Path | None = None, **extra) -> RunningDaemon:
    over = sim_overrides(tmp)
    over.update({"replay": str(source), "replay_speed": speed, **extra})
    if record is not None:
        over["record"] = str(record)
    return RunningDaemon(over).start()


def wait_finished(d: RunningDaemon, timeout: float = 120.0) -> dict:
    d.wait_for(lambda: d.ctx.replay.state in ("finished", "failed"), timeout=timeout, what="the replay to finish")
    st = d.client().get("/api/record").json()["replay"]
    assert st["state"] == "finished", st
    return st


def sensor_messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {"/scan": [], "/odom": []}
    t0 = None
    for msg in read_messages(path, topics=set(out)):
        t0 = msg.publish_time if t0 is None else t0
        out[msg.topic].append(((msg.publish_time - t0) / 1e9, msg.json()))
    return out


def occupied_cells(grid) -> set[tuple[int, int]]:
    """Occupied cells as integer world-lattice indices, so maps with different origins compare."""
    rows, cols = np.nonzero(grid.data >= 65)
    xs = grid.origin.x + (cols + 0.5) * grid.resolution
    ys = grid.origin.y + (rows + 0.5) * grid.resolution
    return set(zip(np.floor(xs / grid.resolution).astype(int).tolist(), np.floor(ys / grid.resolution).astype(int).tolist()))


def test_max_speed_replay_feeds_the_recorded_sensor_stream_through_the_daemon(recording, tmp_path):
    again = tmp_path / "replayed.mcap"
    d = replay(tmp_path, recording["path"], 0, record=again)
    try:
        assert isinstance(d.ctx.clock, ReplayClock)
        assert d.ctx.sim is None
        st = wait_finished(d)
        assert st["delivered"] == {k: st["expected"].get(k, 0) for k in ("scan", "odom", "frame")}
        assert st["delivered"]["scan"] >= 25 and st["delivered"]["frame"] >= 5
        assert d.cfg.robot.lidar_x == LIDAR_X  # geometry of the recording, not of the config
        # perception ran again on every replayed frame (back-pressure: none skipped), so the video has them
        assert d.ctx.bus.annotated.seq == st["delivered"]["frame"]
        assert not d.ctx.clock.driven  # after the end the clock runs on at 1×: the daemon stays usable
        t = d.ctx.clock.now()
        time.sleep(0.2)
        assert d.ctx.clock.now() > t
        with d.client() as c:  # the health board (polled at 2 Hz) says where the replay is
            d.wait_for(lambda: "replay finished" in json.dumps(c.get("/api/state").json()), what="health to report the end")
        replay_has_mapper = d.ctx.mapping is not None
        if replay_has_mapper:
            # every scan reached the mapper, and it finished each one before the next (back-pressure)
            d.wait_for(lambda: d.ctx.mapping.scans_in == st["delivered"]["scan"], what="the mapper to take every scan")
            assert d.ctx.mapping.scans_skipped == 0
            d.wait_for(lambda: not d.ctx.mapping.busy, what="the mapper to finish the last scan")
        replay_map = final_map(d)
        replay_counts = mapper_counts(d)
    finally:
        d.stop()

    # The daemon saw exactly the recorded data: recording the replay gives the same scans and odometry.
    a, b = sensor_messages(recording["path"]), sensor_messages(again)
    for topic in ("/scan", "/odom"):
        assert len(a[topic]) == len(b[topic]) > 0, topic
    for (ta, sa), (tb, sb) in zip(a["/scan"], b["/scan"]):
        assert sa["ranges"] == sb["ranges"]
        assert (sa["start_angle"], sa["end_angle"], sa["range_max"]) == (sb["start_angle"], sb["end_angle"], sb["range_max"])
    # the spacing of the stamps is kept (the replay only shifts them onto its own clock)
    da = np.diff([t for t, _ in a["/scan"]])
    db = np.diff([t for t, _ in b["/scan"]])
    np.testing.assert_allclose(da, db, atol=2e-6)
    for (_, oa), (_, ob) in zip(a["/odom"], b["/odom"]):
        assert oa["pose"]["position"] == ob["pose"]["position"] and oa["twist"] == ob["twist"]
        assert quat_yaw(oa["pose"]["orientation"]) == pytest.approx(quat_yaw(ob["pose"]["orientation"]), abs=1e-12)

    if recording["mapping"] and replay_has_mapper:
        live = occupied_cells(recording["map"])
        again_cells = occupied_cells(replay_map)
        iou = len(live & again_cells) / max(1, len(live | again_cells))
        print(f"map IoU live vs replay: {iou:.3f} ({len(live)} live cells, mapper live {recording['mapper']}, replay {replay_counts})")
        assert iou >= 0.95, f"occupied-cell IoU {iou:.3f} between the live map and the replayed one (mapper live {recording['mapper']}, replay {replay_counts})"


def test_two_max_speed_replays_build_the_same_map(recording, tmp_path):
    """Replay is deterministic: the mapper sees the same scans with the same odometry, in the same order."""
    maps = []
    for i in range(2):
        d = replay(tmp_path / f"r{i}", recording["path"], 0)
        try:
            if d.ctx.mapping is None:
                pytest.skip("no mapping service in this build")
            st = wait_finished(d)
            # finished, not only taken in: the last scan is counted in before its worker step has put it in
            # the map, and a map read in between missed a cell now and then (a CI run, 2026-12-20)
            d.wait_for(lambda: d.ctx.mapping.scans_in == st["delivered"]["scan"] and not d.ctx.mapping.busy,
                       what="the mapper to finish every scan")
            maps.append(final_map(d))
        finally:
            d.stop()
    a, b = maps
    assert a is not None and b is not None
    assert occupied_cells(a) == occupied_cells(b) and len(occupied_cells(a)) > 50


def test_replay_at_2x_keeps_the_recorded_timing(recording, tmp_path):
    d = replay(tmp_path, recording["path"], 2.0)
    try:
        assert not isinstance(d.ctx.clock, ReplayClock)
        assert d.ctx.clock.speed == 2.0
        # the dashboard's video plays the replayed camera
        with d.client() as c, c.stream("GET", "/video.mjpg") as r:
            assert r.status_code == 200
            got = b""
            for chunk in r.iter_bytes():
                got += chunk
                if b"\xff\xd9" in got:
                    break
            assert b"Content-Type: image/jpeg" in got and b"\xff\xd8\xff" in got
        st = wait_finished(d)
    finally:
        d.stop()
    # paced, not flooded: it cannot finish before duration / speed of wall time
    assert st["wall_s"] >= 0.9 * st["duration_s"] / 2.0
    assert st["delivered"]["scan"] == st["expected"]["scan"]


def test_an_unfinished_recording_replays_up_to_its_last_chunk(recording, tmp_path):
    torn = tmp_path / "torn.mcap"
    data = recording["path"].read_bytes()
    torn.write_bytes(data[: int(len(data) * 0.6)])  # as a crash leaves it: no summary, a torn chunk
    readable = sum(1 for m in read_messages(torn, topics={"/scan"}))
    assert readable > 0
    src = open_source(torn)
    assert src.info.duration is None and any("did not finish" in n for n in src.info.notes)
    d = replay(tmp_path, torn, 0)
    try:
        st = wait_finished(d)
    finally:
        d.stop()
    assert st["delivered"]["scan"] == readable


def test_drive_commands_during_a_replay_are_accepted_and_ignored(recording, tmp_path):
    d = replay(tmp_path, recording["path"], 1.0)
    try:
        d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="replayed scans (motion drives only with a fresh scan)")
        with d.client() as c:

            def command_reached_the_base():
                assert c.post("/api/cmd_vel", json={"linear": 0.1, "angular": 0.0}).status_code == 200
                return d.ctx.base.commands_ignored > 0

            d.wait_for(command_reached_the_base, interval=0.1, what="the base to see the command")
            assert "ignored" in d.ctx.base.health().detail
            assert c.get("/api/sim/truth").status_code == 404  # a replay is not the simulator
    finally:
        d.stop()


# ------------------------------------------------------------------ CARMEN


def write_carmen_log(path: Path, n_scans: int = 60, beams: int = 90, fov_deg: float = 180.0, params: tuple[str, ...] = ()) -> list[tuple[float, float, float]]:
    """A robot driving along a 6 × 4 m box room, its laser ranged analytically; returns the odometry."""
    W, H = 6.0, 4.0
    fov = math.radians(fov_deg)
    lines = ["# generated for robotd's replay tests", "PARAM robot_frontlaser_offset 0.0 nohost 0", *params]
    poses = []
    for k in range(n_scans):
        x, y, th = 1.0 + 0.05 * k, 2.0 + 0.2 * math.sin(k / 10), 0.02 * k
        poses.append((x, y, th))
        ranges = []
        for i in range(beams):
            a = th - fov / 2 + i * fov / (beams - 1)
            c, s = math.cos(a), math.sin(a)
            ts = [t for t in ((W - x) / c if c > 1e-9 else math.inf, -x / c if c < -1e-9 else math.inf,
                              (H - y) / s if s > 1e-9 else math.inf, -y / s if s < -1e-9 else math.inf) if t > 0]  # fmt: skip
            ranges.append(min(min(ts), 81.83))
        stamp = 1000.0 + 0.2 * k
        lines.append(f"ODOM {x:.4f} {y:.4f} {th:.5f} 0.25 0.1 0 {stamp - 0.1:.6f} nohost {stamp - 0.1:.6f}")
        lines.append(
            f"FLASER {beams} " + " ".join(f"{r:.3f}" for r in ranges)
            + f" {x:.4f} {y:.4f} {th:.5f} {x:.4f} {y:.4f} {th:.5f} {stamp:.6f} nohost {stamp:.6f}"
        )  # fmt: skip
    with gzip.open(path, "wt") as fh:
        fh.write("\n".join(lines) + "\n")
    return poses


def test_a_carmen_log_replays_through_the_daemon(tmp_path):
    log = tmp_path / "box.log.gz"
    poses = write_carmen_log(log, n_scans=60, beams=90)
    src = open_source(log)
    assert isinstance(src, CarmenSource)
    assert src.info.counts == {"scan": 60, "odom": 60} and not src.info.has_camera
    d = replay(tmp_path, log, 0)
    try:
        assert d.ctx.camera is None
        assert (d.cfg.robot.lidar_x, d.cfg.robot.lidar_y) == (0.0, 0.0)  # the CARMEN laser sits on the robot
        st = wait_finished(d)
        assert st["delivered"]["scan"] == 60 and st["delivered"]["odom"] == 60
        scan = d.ctx.bus.scan.latest
        odom = d.ctx.bus.odom.latest
        assert len(scan.ranges) == 90
        assert scan.angle_min == pytest.approx(-math.pi / 2)
        assert scan.angles[-1] == pytest.approx(math.pi / 2)
        assert scan.valid.all()  # every beam hits a wall of the box
        x, y, th = poses[-1]
        assert (odom.pose.x, odom.pose.y, odom.pose.theta) == pytest.approx((x, y, th), abs=1e-4)
        assert odom.twist.linear == pytest.approx(0.05 / 0.2, rel=0.1)
        assert st["duration_s"] == pytest.approx(0.2 * 59)
        if d.ctx.mapping is not None:
            d.wait_for(lambda: d.ctx.bus.map.latest is not None, what="a map from the CARMEN scans")
    finally:
        d.stop()


def test_carmen_params_set_the_laser_offset_field_of_view_and_range_limit(tmp_path):
    log = tmp_path / "wide.log"
    write_carmen_log(log, n_scans=5, beams=241, fov_deg=240.0, params=(
        "PARAM robot_frontlaser_offset 0.12 nohost 0",
        "PARAM robot_front_laser_max 5.0 nohost 0",
        "PARAM laser_front_laser_fov 240 nohost 0",
    ))  # fmt: skip
    src = open_source(log)
    assert src.info.robot["lidar_x"] == 0.12
    scan = next(ev.value for ev in src.events() if ev.kind == "scan")
    assert scan.angle_min == pytest.approx(math.radians(-120)) and scan.angles[-1] == pytest.approx(math.radians(120))
    assert scan.range_max == 5.0
    assert not scan.valid[scan.ranges > 5.0].any() and scan.valid[scan.ranges < 5.0].all()


def test_a_missing_or_unreadable_replay_file_is_a_clear_error(tmp_path, capsys):
    assert cli_main(["--replay", str(tmp_path / "nope.mcap"), "--port", "0", "--data-dir", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    junk = tmp_path / "junk.log"
    junk.write_text("hello\nworld\n")
    assert cli_main(["--replay", str(junk), "--port", "0", "--data-dir", str(tmp_path)]) == 2
    assert "no FLASER records" in capsys.readouterr().err


@pytest.mark.realdata
def test_the_shared_carmen_logs_open_as_replay_sources():
    expected = {"mit-csail.clf.gz": (1988, 361), "intel-corrected.log.gz": (910, 180), "freiburg-079-corrected.log.gz": (4791, 360), "csail-corrected.log.gz": (406, 361)}
    for name, (scans, beams) in expected.items():
        src = open_source(shared_data("carmen", name))
        assert src.info.counts["scan"] == scans, name
        scans_ = [ev.value for ev in src.events() if ev.kind == "scan"]
        assert len(scans_[0].ranges) == beams
        r = np.concatenate([s.ranges for s in scans_])
        ok = np.concatenate([s.valid for s in scans_])
        assert not ok[r >= 81.8].any(), name  # the SICK "no return" value (81.83 / 81.91 m) is not a range
        assert ok.mean() > 0.5, name


@pytest.mark.realdata
def test_real_carmen_scans_replay_through_the_daemon_and_get_mapped(tmp_path):
    """The first 150 scans of the Intel lab log (a temporary excerpt, never kept in the repository)."""
    from robotd.mapping.carmen import open_text

    src = shared_data("carmen", "intel-corrected.log.gz")
    excerpt = tmp_path / "intel-150.log"
    n = 0
    with open_text(src) as fh, open(excerpt, "w") as out:
        for line in fh:
            if line.startswith("FLASER"):
                n += 1
                if n > 150:
                    break
            out.write(line)
    d = replay(tmp_path, excerpt, 0)
    try:
        st = wait_finished(d, timeout=300)
        assert st["delivered"]["scan"] == 150 and st["backpressure_timeouts"] == 0
        assert st["real_time_factor"] > 1.0
        if d.ctx.mapping is not None:
            d.wait_for(lambda: d.ctx.mapping.scans_in == 150, what="the mapper to take every scan")
            assert d.ctx.mapping.scans_skipped == 0
            grid = final_map(d)
            assert grid is not None and len(occupied_cells(grid)) > 500  # walls of the lab
    finally:
        d.stop()


# ------------------------------------------------------------------ the replay clock


async def test_the_replay_clock_stands_still_until_advanced_and_wakes_sleepers():
    clock = ReplayClock()
    clock.advance(10.0)
    woke: list[float] = []

    async def sleeper():
        await clock.sleep(0.5)
        woke.append(clock.now())

    task = asyncio.create_task(sleeper())
    await asyncio.sleep(0.05)
    assert clock.now() == 10.0 and not woke  # wall time passes, replay time does not
    clock.advance(10.3)
    await asyncio.sleep(0.01)
    assert not woke
    clock.advance(10.6)
    await asyncio.wait_for(task, 1.0)
    assert woke == [10.6]
    clock.advance(5.0)
    assert clock.now() == 10.6  # never goes back
    clock.release()
    t = clock.now()
    await clock.sleep(0.05)  # free-running at 1× after the end
    assert clock.now() >= t + 0.05


def test_an_mcap_file_from_another_tool_is_refused_with_the_reason(tmp_path, capsys):
    from mcap.writer import Writer

    bag = tmp_path / "ros2.mcap"
    with open(bag, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2")
        sid = w.register_schema("sensor_msgs/msg/LaserScan", "ros2msg", b"float32 angle_min")
        cid = w.register_channel("/scan", "cdr", sid)
        w.add_message(cid, log_time=1, data=b"\x00\x01\x00\x00", publish_time=1)
        w.finish()
    assert cli_main(["--replay", str(bag), "--port", "0", "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "sensor_msgs/msg/LaserScan" in err and "foxglove.LaserScan" in err


class _Scans:
    """A replay source of n scans 0.2 s apart (and nothing else)."""

    def __init__(self, n: int) -> None:
        from robotd.record.sources import SourceInfo

        self.n = n
        self.info = SourceInfo("synthetic", "test", duration=0.2 * (n - 1), counts={"scan": n})

    def events(self):
        from robotd import messages as m
        from robotd.record.sources import ReplayEvent

        for i in range(self.n):
            yield ReplayEvent(0.2 * i, 0.2 * i, "scan", m.Scan(0.2 * i, np.full(10, 1.0 + i, np.float32)))


async def _play_to(consumer, n: int = 40, monkeypatch=None):
    from drivers import replay as rp
    from robotd.bus import Bus

    bus = Bus()
    bus.bind_loop(asyncio.get_running_loop())
    clock = ReplayClock()
    player = rp.ReplayPlayer(_Scans(n), clock, bus, speed=0)
    player.kinds = {"scan"}
    seen: list[float] = []

    async def pump():
        async for s in player.streams["scan"].items():
            bus.scan.publish(s)

    tasks = [asyncio.create_task(pump()), asyncio.create_task(consumer(bus, clock, seen)), asyncio.create_task(player.run())]
    try:
        await asyncio.wait_for(player.finished.wait(), 30)
    finally:
        for t in tasks:
            t.cancel()
        player.close()
    return player, seen


async def test_max_speed_waits_for_a_slow_consumer_so_it_sees_every_scan(monkeypatch):
    from drivers import replay as rp

    monkeypatch.setattr(rp, "BACKPRESSURE_TIMEOUT_S", 0.5)

    async def slow(bus, clock, seen):
        async for s in bus.scan.subscribe():
            await asyncio.to_thread(time.sleep, 0.02)  # a mapper step in a worker thread
            seen.append(s.ranges[0])

    player, seen = await _play_to(slow)
    assert player.backpressure_timeouts == 0
    assert seen == [1.0 + i for i in range(40)]  # every scan, in order, none skipped


async def test_max_speed_wakes_a_consumer_that_sleeps_on_the_replay_clock(monkeypatch):
    from drivers import replay as rp

    monkeypatch.setattr(rp, "BACKPRESSURE_TIMEOUT_S", 0.5)

    async def napper(bus, clock, seen):
        async for s in bus.scan.subscribe():
            seen.append(s.ranges[0])
            await clock.sleep(0.05)  # rate-limits itself on the daemon's clock

    player, seen = await _play_to(napper)
    assert player.backpressure_timeouts == 0  # no deadlock: the clock ran on to its wake-up
    assert seen == [1.0 + i for i in range(40)]
