"""Recording: the simulator's run written to MCAP with Foxglove's schemas, read back with the mcap reader."""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from robotd import messages as m
from robotd.record import schemas
from robotd.record.mcapio import ReadReport, read_messages
from support import Teleop

REPO = Path(__file__).resolve().parents[1]

FOXGLOVE_SCHEMAS = {
    "/scan": "foxglove.LaserScan",
    "/odom": "foxglove.PoseInFrame",
    "/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransforms",
    "/camera/image/compressed": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
}


def record_sim(make_daemon, path: Path, sim_seconds: float = 10.0, speed: float = 4.0, **over):
    """Run the simulator with ``--record path`` for ``sim_seconds`` of sim time, driving an arc."""
    # the dead-man counts sim seconds: at 4× the driver's 0.1 s wall period is 0.4 s of it
    d = make_daemon({"record": str(path), "safety": {"deadman_s": 2.0}, **over}, speed=speed)
    bus = d.ctx.bus
    d.wait_for(lambda: bus.scan.latest is not None and (d.ctx.camera is None or bus.frame.latest is not None), timeout=60, what="first sensor data")
    t0 = d.ctx.clock.now()
    with Teleop(d, 0.15, 0.35):
        d.wait_for(lambda: d.ctx.clock.now() >= t0 + sim_seconds, timeout=sim_seconds / speed * 6 + 30, what=f"{sim_seconds} s of sim time")
    d.stop()
    return d, {t.name: t.seq for t in bus.topics()}  # after the stop: everything the bus ever carried


def test_ten_seconds_of_sim_read_back_with_the_mcap_reader(make_daemon, tmp_path):
    path = tmp_path / "run.mcap"
    d, seqs = record_sim(make_daemon, path)

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()  # a finished recording has its summary and index
        assert summary is not None and summary.statistics is not None
        by_topic = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        for topic, name in FOXGLOVE_SCHEMAS.items():
            assert topic in by_topic, f"channel {topic} missing; have {sorted(by_topic)}; bus {seqs}"
            assert by_topic[topic].name == name
            assert by_topic[topic].encoding == "jsonschema"
            json.loads(by_topic[topic].data)  # a valid JSON schema document
        for ch in summary.channels.values():
            assert ch.message_encoding == "json"
        if d.ctx.mapping is not None:
            assert by_topic["/map"].name == "foxglove.Grid"
        counts = Counter()
        last_log: dict[str, int] = {}
        last_stamp: dict[str, int] = {}
        first = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            counts[channel.topic] += 1
            # file order is the order the bus delivered them: log times never go back per channel
            assert msg.log_time >= last_log.get(channel.topic, 0), channel.topic
            last_log[channel.topic] = msg.log_time
            if channel.topic in ("/scan", "/odom"):
                assert msg.publish_time >= last_stamp.get(channel.topic, 0), f"{channel.topic} stamps must not go back"
                last_stamp[channel.topic] = msg.publish_time
            first.setdefault(channel.topic, json.loads(msg.data))

    # every scan and odometry message the bus carried was recorded (the recorder never skips them)
    assert counts["/scan"] == seqs["scan"]
    assert counts["/odom"] == seqs["odom"]
    assert counts["/pose"] == seqs["pose"]
    # 10 s of sim: the LDS turns at 5 Hz, odometry ≥ 10 Hz (allow a loaded machine to drop some frames)
    assert counts["/scan"] >= 25
    assert counts["/odom"] >= 80
    assert counts["/camera/image/compressed"] >= 5
    dur = (summary.statistics.message_end_time - summary.statistics.message_start_time) / 1e9
    assert dur >= 10.0

    scan = first["/scan"]
    assert scan["frame_id"] == "laser" and len(scan["ranges"]) > 100
    assert scan["end_angle"] > scan["start_angle"]
    assert set(scan["timestamp"]) == {"sec", "nsec"}
    img = first["/camera/image/compressed"]
    assert img["format"] == "jpeg"
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)
    cal = first["/camera/calibration"]
    assert decoded.shape[:2] == (cal["height"], cal["width"])

    # every channel's messages match the JSON schema the channel declares (a sample of each)
    import jsonschema

    checked = Counter()
    for msg in read_messages(path):
        if checked[msg.topic] < 5:
            jsonschema.validate(msg.json(), json.loads(by_topic[msg.topic].data))
            checked[msg.topic] += 1
    assert set(checked) == set(by_topic)

    # the transform tree Foxglove needs: map → odom → base_link → {laser, camera}
    rep = ReadReport()
    edges = set()
    for msg in read_messages(path, rep, topics={"/tf"}):
        for tf in msg.json()["transforms"]:
            edges.add((tf["parent_frame_id"], tf["child_frame_id"]))
    assert {("map", "odom"), ("odom", "base_link"), ("base_link", "laser"), ("base_link", "camera")} <= edges
    assert rep.complete and not rep.truncated
    meta = rep.metadata["robotd"]
    assert int(meta["epoch0_ns"]) > 1_600_000_000 * 10**9  # Foxglove shows real dates
    assert json.loads(meta["robot"])["lidar_x"] == d.cfg.robot.lidar_x


def test_api_starts_and_stops_a_recording(make_daemon, tmp_path):
    d = make_daemon()
    with d.client() as c:
        assert c.get("/api/record").json()["recording"] is False
        r = c.post("/api/record/start", params={"file": "../escape.mcap"})
        assert r.status_code == 422 and "plain file name" in r.json()["detail"]
        r = c.post("/api/record/start", params={"file": "notes.txt"})
        assert r.status_code == 422
        r = c.post("/api/record/start", params={"file": "bench.mcap"})
        assert r.status_code == 200, r.text
        assert r.json()["recording"] is True
        assert c.post("/api/record/start").status_code == 409  # one at a time
        d.wait_for(lambda: c.get("/api/record").json()["messages"].get("/scan", 0) >= 3, what="scans being recorded")
        r = c.post("/api/record/stop")
        assert r.status_code == 200
        st = r.json()
        assert st["recording"] is False and st["messages"]["/scan"] >= 3 and st["bytes"] > 0
        assert c.post("/api/record/stop").status_code == 409
    f = Path(st["file"])
    assert f == d.cfg.data_path() / "recordings" / "bench.mcap"
    n = sum(1 for msg in read_messages(f) if msg.topic == "/scan")
    assert n == st["messages"]["/scan"]
    with d.client() as c:  # unnamed recordings get a dated name; two in one second don't collide
        files = []
        for _ in range(2):
            assert c.post("/api/record/start").status_code == 200
            files.append(c.post("/api/record/stop").json()["file"])
        assert c.post("/api/record/start", params={"file": "bench.mcap"}).status_code == 409  # exists
    assert len(set(files)) == 2 and all(Path(x).exists() and Path(x).name.startswith("robotd-") for x in files)


def test_record_routes_need_the_token_when_one_is_set(make_daemon):
    d = make_daemon({"api": {"token": "s3cret"}})
    with d.client() as c:
        assert c.post("/api/record/start").status_code == 401
        assert c.post("/api/record/start", headers={"Authorization": "Bearer nope"}).status_code == 403
        assert c.get("/api/record").status_code == 200  # reading the status is open, like /api/state
        ok = c.post("/api/record/start", headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200
        assert c.post("/api/record/stop", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_a_recording_killed_with_sigkill_is_readable_up_to_its_last_chunk(tmp_path):
    """kill -9 mid-run: no summary, no footer, a torn last chunk — and at most ~1 s of data lost."""
    path = tmp_path / "crash.mcap"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOTD_")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "robotd.cli", "--record", str(path), "--port", "0", "--data-dir", str(tmp_path / "data"), "--log-level", "warning"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        # wait until a few chunks (one a second) are on disk
        while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 20_000):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.1)
        time.sleep(3.3)  # land the kill somewhere inside a chunk
        killed_at = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()

    with open(path, "rb") as fh:
        with pytest.raises(Exception):
            make_reader(fh).get_summary()  # the seeking reader needs the footer that never came

    rep = ReadReport()
    msgs = list(read_messages(path, rep))
    assert not rep.complete  # no footer
    counts = Counter(x.topic for x in msgs)
    assert counts["/scan"] >= 10 and counts["/odom"] >= 30
    for x in msgs[:50]:
        x.json()  # whole, parseable messages
    # sim speed 1: log times are wall times; the file holds everything but the last ~second
    lost = (killed_at - max(x.log_time for x in msgs)) / 1e9
    print(f"kill -9: {len(msgs)} messages readable, the last {lost:.2f} s lost")
    assert lost < 2.0, f"the crash lost {lost:.2f} s of data"


# ------------------------------------------------------------------ conversions


def test_scan_and_odometry_survive_the_json_round_trip():
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.1, 3.5, 360).astype(np.float32)
    ranges[::17] = 0.0
    s = m.Scan(12.5, ranges, angle_min=-0.3, angle_increment=math.radians(1.0), range_min=0.12, range_max=3.5, time_increment=1e-4, scan_time=0.2)
    d = json.loads(schemas.dumps(schemas.scan_json(s, 5_000_000_001)))
    back = schemas.scan_from_json(d, 12.5)
    np.testing.assert_allclose(back.ranges, s.ranges, atol=1e-5)
    assert back.angle_min == pytest.approx(s.angle_min)
    assert back.angle_increment == pytest.approx(s.angle_increment, rel=1e-12)
    assert (back.range_min, back.range_max, back.time_increment, back.scan_time) == (0.12, 3.5, 1e-4, 0.2)
    assert d["timestamp"] == {"sec": 5, "nsec": 1}

    o = m.Odometry(3.0, m.Pose2D(1.0, -2.0, 3.0), m.Twist(0.2, -0.5), yaw_source="imu")
    ob = schemas.odom_from_json(json.loads(schemas.dumps(schemas.odom_json(o, 1))), 3.0)
    assert ob.pose.x == o.pose.x and ob.pose.y == o.pose.y
    assert ob.pose.theta == pytest.approx(o.pose.theta, abs=1e-12)
    assert ob.twist == o.twist and ob.yaw_source == "imu"


def test_non_finite_ranges_become_no_return():
    s = m.Scan(0.0, np.array([1.0, np.inf, np.nan, 2.0], np.float32))
    d = json.loads(schemas.dumps(schemas.scan_json(s, 0)))
    assert d["ranges"] == [1.0, 0.0, 0.0, 2.0]
    assert list(schemas.scan_from_json(d, 0.0).valid) == list(s.valid)


def test_grid_rows_run_up_from_the_origin_as_foxglove_reads_them():
    data = np.full((3, 4), -1, np.int8)
    data[0, 1] = 100  # lowest row, second column
    g = m.OccupancyGrid(1.0, 0.05, m.Pose2D(-1.0, -2.0, 0.0), data, version=7)
    j = schemas.grid_json(g, 0)
    raw = np.frombuffer(base64.b64decode(j["data"]), np.int8)
    assert j["column_count"] == 4 and j["row_stride"] == 4 and j["cell_stride"] == 1
    assert raw[1] == 100 and raw.size == 12
    assert j["fields"] == [{"name": "occupancy", "offset": 0, "type": 2}]  # INT8
    assert j["pose"]["position"] == {"x": -1.0, "y": -2.0, "z": 0.0}


def test_detections_and_objects_become_labelled_scene_entities():
    det = m.Detections(
        2.0,
        7,
        (
            m.Detection("trash_can", 0.93, (0, 0, 10, 10), 0.1, 1.2, (1.5, 0.5)),
            m.Detection("power_outlet", 0.6, (0, 0, 10, 10), 0.2, None, None),  # not ranged: not placed
        ),
        m.Pose2D(),
    )
    su = schemas.detections_json(det, 0)
    assert len(su["entities"]) == 1
    e = su["entities"][0]
    assert e["frame_id"] == "map" and e["texts"][0]["text"].startswith("trash_can")
    assert e["spheres"][0]["pose"]["position"]["x"] == 1.5
    objs = schemas.objects_json([{"name": "trash", "x": 1.0, "y": 2.0}, {"name": "nowhere"}], 0)
    assert [x["texts"][0]["text"] for x in objs["entities"]] == ["trash"]
    assert objs["deletions"][0]["type"] == 1  # replace the whole scene


def test_yaw_quaternion_round_trip():
    for th in np.linspace(-3.1, 3.1, 13):
        assert schemas.quat_yaw(schemas.yaw_quat(float(th))) == pytest.approx(float(th), abs=1e-12)


def test_a_file_cut_anywhere_reads_up_to_its_last_whole_chunk(tmp_path):
    from robotd.record.mcapio import ChunkedWriter

    path = tmp_path / "cut.mcap"
    w = ChunkedWriter(path, flush_interval=1e9, fsync=False)
    chunk_ends = []
    for i in range(400):
        s = m.Scan(i * 0.2, np.full(90, 1.0 + i * 1e-3, np.float32))
        w.write("/scan", 10**9 + i * 200_000_000, schemas.dumps(schemas.scan_json(s, i)))
        if i % 40 == 39:
            w.flush()
            chunk_ends.append((path.stat().st_size, i + 1))
    w.close()
    data = path.read_bytes()
    cut_file = tmp_path / "part.mcap"
    previous = 0
    for k in range(1, 200):
        cut = len(data) * k // 200
        cut_file.write_bytes(data[:cut])
        rep = ReadReport()
        n = sum(1 for _ in read_messages(cut_file, rep))  # never raises, whatever the cut
        whole = max([count for end, count in chunk_ends if end <= cut], default=0)
        # a cut inside the message index that follows a chunk still leaves that chunk whole
        nxt = min([count for end, count in chunk_ends if end > cut], default=400)
        assert n in (whole, nxt), f"cut at {cut}: read {n}; complete chunks hold {whole} (or {nxt})"
        assert n >= previous and rep.truncated
        previous = n


def test_the_object_maps_views_become_scene_entities():
    from robotd.semantic.service import ObjectView

    views = (
        ObjectView("trash_can", "trash_can", 1.0, 2.0, 0.9, "seen", 0.0, 0.0, 4, None),
        ObjectView("water_bottle", "water_bottle", -1.0, 0.5, 0.7, "missing", 0.0, 0.0, 2, "not seen"),
    )
    su = schemas.objects_json(views, 0)
    labels = [e["texts"][0]["text"] for e in su["entities"]]
    assert labels == ["trash_can", "water_bottle (missing)"]
    meta = {kv["key"]: kv["value"] for kv in su["entities"][0]["metadata"]}
    assert meta["cls"] == "trash_can" and meta["sightings"] == "4"
    assert su["entities"][1]["spheres"][0]["pose"]["position"]["x"] == -1.0


async def test_a_pose_published_in_the_same_turn_as_the_stop_is_in_the_file(tmp_path):
    # the daemon's shutdown cancels the recorder in the same event-loop turn as the last odometry
    # message's pose: the tap never ran for it, and the file ended one pose short of the bus
    import asyncio

    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.record.recorder import Recorder

    bus = Bus()
    rec = Recorder(bus, load_config(env={}), Clock())
    path = tmp_path / "r.mcap"
    await rec.start(path)
    bus.pose.publish(m.PoseEstimate(0.0, m.Pose2D(0.0, 0.0, 0.0), state="mapping"))
    await asyncio.sleep(0.05)  # the tap takes this one
    bus.pose.publish(m.PoseEstimate(0.1, m.Pose2D(0.5, 0.0, 0.0), state="mapping"))
    rec._stop_now()  # no await in between, as at shutdown
    with open(path, "rb") as fh:
        poses = [json.loads(msg.data) for _, ch, msg in make_reader(fh).iter_messages() if ch.topic == "/pose"]
    assert len(poses) == 2 and poses[-1]["pose"]["position"]["x"] == 0.5
    assert rec.status()["messages"].get("/pose") == 2
