"""MappingService on the bus (synthetic world), its commands, de-skew, and the map REST routes."""

from __future__ import annotations

import asyncio
import math
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from robotd import messages as m
from robotd.bus import Bus
from robotd.clock import Clock
from robotd.config import load_config
from robotd.mapping import synthetic as syn
from robotd.mapping.se2 import between, compose, inverse
from robotd.mapping.service import MappingService, deskew

ANG = np.radians(np.arange(360.0))


def _cfg(tmp_path):
    return load_config(overrides={"data_dir": str(tmp_path / "data"), "robot": {"lidar_x": -0.032}}, env={})


def _scan(world, base_pose, lidar, stamp, rng):
    laser = compose(base_pose, lidar)
    r = syn.raycast(world, laser, ANG, 3.5, rng, 0.005).astype(np.float32)
    return m.Scan(stamp, r, angle_min=0.0, angle_increment=math.radians(1.0), range_min=0.12, range_max=3.5)


async def _drive(svc, bus, world, truth, odom, rng, t0=0.0, odom_per_scan=4):
    """Publish odometry at 4× the scan rate and one scan per truth pose; wait for each to be processed.

    Returns the service's map-frame pose for each scan (its map → odom correction after the scan ⊕ odometry).
    """
    lidar = svc.lidar_pose
    out = []
    for k in range(len(truth)):
        t = t0 + 0.2 * k
        prev = odom[k - 1] if k else odom[0]
        for j in range(1, odom_per_scan + 1):
            f = j / odom_per_scan
            d = between(prev, odom[k])
            p = compose(prev, d * f)
            bus.odom.publish(m.Odometry(t - 0.2 + 0.2 * f if k else t, m.Pose2D(*p)))
            await asyncio.sleep(0)
        done = svc.scans_done
        bus.scan.publish(_scan(world, truth[k], lidar, t, rng))
        for _ in range(2000):
            await asyncio.sleep(0.001)
            if svc.scans_done > done:
                break
        out.append(compose(svc._target, odom[k]))
    return np.array(out)


def _err(est: m.Pose2D, truth):
    return math.hypot(est.x - truth[0], est.y - truth[1]), abs(m.wrap_angle(est.theta - truth[2]))


@pytest.mark.slow
async def test_maps_localises_after_a_restart_and_relocalises_when_lost(tmp_path):
    world = syn.loop_world()
    rng = np.random.default_rng(7)
    truth = syn.drive_loop(laps=0.6, step=0.08)
    odom = syn.drifting_odometry(truth, rng, heading_bias=0.02)
    cfg = _cfg(tmp_path)
    bus = Bus()
    svc = MappingService(bus, cfg, Clock())
    task = asyncio.create_task(svc.run())
    try:
        seq0 = bus.pose.seq
        mapped = await _drive(svc, bus, world, truth, odom, rng)
        # pose at odometry rate: one per odometry message, not one per scan
        assert bus.pose.seq - seq0 >= 4 * len(truth) - 4
        est = bus.pose.latest
        assert est.state == "mapping"
        e_xy, e_th = _err(est.pose, truth[-1])
        odom_err = math.hypot(*(odom[-1][:2] - truth[-1][:2]))
        assert odom_err > 0.2 and e_xy < 0.05 and e_th < math.radians(1.5)
        # the map arrives on the bus (≤ 1 Hz) with walls where the world has them
        for _ in range(300):
            if bus.map.latest is not None:
                break
            await asyncio.sleep(0.01)
        grid = bus.map.latest
        assert grid is not None and grid.version >= 1
        r, c = grid.world_to_cell(6.0, 0.01)  # the bottom wall y = 0
        assert (grid.data[r - 1 : r + 2, c - 2 : c + 3] > 65).any()
        r, c = grid.world_to_cell(6.0, 1.0)  # the corridor the robot drove along
        assert 0 <= grid.data[r, c] < 20
        # the map's own idea of where each scan was (``mapped``): localisation must agree with it
        saved = await asyncio.to_thread(svc.save_map, "lab")
        assert saved["name"] == "lab" and saved["resumable"]
        assert [x["name"] for x in svc.list_maps()] == ["lab"]
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    # "restart": a new service, odometry starts again at zero where the robot stands
    bus2 = Bus()
    svc2 = MappingService(bus2, cfg, Clock())
    task2 = asyncio.create_task(svc2.run())
    try:
        info = await asyncio.to_thread(svc2.load_map, "lab")
        assert info["mode"] == "localising"
        # back along the mapped corridor, reversing (the saved pose is where it stopped)
        back = truth[::-1][:40]
        rel = np.array([between(back[0], p) for p in back])  # the new session's odometry
        await _drive(svc2, bus2, world, back, rel, rng, t0=100.0)
        est = bus2.pose.latest
        assert est.state == "localising"
        e_xy, e_th = _err(est.pose, mapped[len(truth) - 40])
        assert e_xy < 0.05 and e_th < math.radians(1.5)
        assert _err(est.pose, back[-1])[0] < 0.25  # the map itself is this close to the truth
        assert svc2.current_grid() is not None

        # kidnap: the robot is carried to the other corridor; tracking fails, a global search finds it
        k0 = int(np.argmin(np.hypot(truth[:, 0] - 10.5, truth[:, 1] - 3.5)))
        far = truth[k0 : k0 + 40]
        rel = np.array([between(far[0], p) for p in far])
        await _drive(svc2, bus2, world, far[:30], rel[:30], rng, t0=200.0)
        # (the search runs beside tracking: scans here come faster than a lidar's 5 Hz, so give it time)
        if svc2._search is not None:
            await asyncio.to_thread(svc2._search.thread.join, 30.0)
        await _drive(svc2, bus2, world, far[30:], rel[30:], rng, t0=206.0)
        est = bus2.pose.latest
        assert svc2._loc.relocalisations >= 1
        e_xy, _ = _err(est.pose, mapped[k0 + 39])
        assert est.state == "localising" and e_xy < 0.05
    finally:
        task2.cancel()
        await asyncio.gather(task2, return_exceptions=True)


def test_deskew_moves_each_beam_by_the_motion_during_the_revolution():
    """A robot turning at 2 rad/s while the LDS spins once in 0.2 s: de-skewed points match a still scan."""
    world = syn.loop_world()
    base0 = np.array([6.0, 1.5, 0.0])
    w = 2.0
    dt = 0.2 / 360
    odom_t = np.linspace(-0.1, 0.4, 51)
    odom_p = np.stack([np.full_like(odom_t, 6.0), np.full_like(odom_t, 1.5), w * odom_t], axis=1)
    ranges = np.zeros(360, np.float32)
    for i in range(360):  # beam i measured at t = i·dt from the pose the robot had then
        pose_i = np.array([6.0, 1.5, w * i * dt])
        ranges[i] = syn.raycast(world, pose_i, np.array([ANG[i]]), 3.5)[0]
    scan = m.Scan(0.0, ranges, 0.0, math.radians(1.0), 0.12, 3.5, time_increment=dt)
    still = syn.points_from_ranges(syn.raycast(world, base0, ANG, 3.5), ANG)
    fixed = deskew(scan, np.zeros(3), odom_t, odom_p)
    raw = deskew(m.Scan(0.0, ranges, 0.0, math.radians(1.0), 0.12, 3.5), np.zeros(3), odom_t, odom_p)
    from scipy.spatial import cKDTree

    tree = cKDTree(still)
    d_fixed = tree.query(fixed)[0]
    d_raw = tree.query(raw)[0]
    assert np.median(d_fixed) < 0.01
    assert np.median(d_raw) > 5 * np.median(d_fixed)


def test_deskew_carries_the_odometry_on_past_its_newest_tick():
    """The scan reaches the mapper at the end of its revolution, before the odometry tick covering that
    end (47 ms short in the simulated daemon): the beams past the newest tick are de-skewed by the
    odometry carried on at its speed, not by the newest pose held (which bent the scan's last quarter)."""
    import robotd.mapping.service as service

    world = syn.loop_world()
    w = 0.8  # rad/s: an exploration's look-around
    dt = 0.2 / 360
    odom_t = np.arange(-0.5, 0.2 - 0.047, 0.05)  # 20 Hz, the newest tick 47 ms before the last beam
    odom_p = np.stack([np.full_like(odom_t, 6.0), np.full_like(odom_t, 1.5), w * odom_t], axis=1)
    ranges = np.zeros(360, np.float32)
    for i in range(360):
        ranges[i] = syn.raycast(world, np.array([6.0, 1.5, w * i * dt]), np.array([ANG[i]]), 3.5)[0]
    scan = m.Scan(0.0, ranges, 0.0, math.radians(1.0), 0.12, 3.5, time_increment=dt)
    beams = np.flatnonzero(scan.valid)
    # where each beam's return truly is, in base_link at the stamp (heading 0 then)
    true = np.stack([ranges[beams] * np.cos(ANG[beams] + w * beams * dt),
                     ranges[beams] * np.sin(ANG[beams] + w * beams * dt)], axis=1)
    late = beams * dt > odom_t[-1]  # the beams measured after the newest tick
    assert late.sum() > 30

    def error(max_ahead: float | None = None) -> float:
        return float(np.max(np.hypot(*(deskew(scan, np.zeros(3), odom_t, odom_p, max_ahead)[late] - true[late]).T)))

    carried = error()
    held = error(0.0)  # the newest pose held for them: as before
    assert carried < 0.002 and held > 0.03
    # a tick 2 ms after the newest (a driver's jitter) with an encoder tick's rounding (1 mrad) in it does not
    # become the speed: it is measured over the last 40 ms or more
    jt, jp = np.r_[odom_t, odom_t[-1] + 0.002], np.r_[odom_p, [[6.0, 1.5, w * (odom_t[-1] + 0.002) + 0.001]]]
    assert abs(service.odom_at(odom_t[-1] + 0.047, jt, jp)[2] - w * (odom_t[-1] + 0.047)) < 0.003
    # a base whose odometry stopped long ago (a stalled driver) is not guessed at for ever
    far = service.odom_at(np.array([0.2, 5.0]), odom_t, odom_p)
    assert np.isclose(far[0, 2], w * 0.2) and np.isclose(far[1, 2], w * (odom_t[-1] + service.ODOM_EXTRAPOLATE_S))


# ---------------------------------------------------------------------------- REST routes


def _app(tmp_path, mapping=True):
    from robotd.api import routes_map

    cfg = _cfg(tmp_path)
    bus = Bus()
    svc = MappingService(bus, cfg, Clock()) if mapping else None
    ctx = SimpleNamespace(cfg=cfg, bus=bus, mapping=svc)
    app = FastAPI()
    app.state.ctx = ctx
    app.include_router(routes_map.router(ctx))
    return TestClient(app), ctx


def _square_grid(version=1):
    data = np.full((40, 60), -1, np.int8)
    data[5:35, 5:55] = 0
    data[5, 5:55] = 100
    return m.OccupancyGrid(1.0, 0.05, m.Pose2D(-1.0, -0.5, 0.0), data, version)


def test_get_map_png_and_json(tmp_path):
    client, ctx = _app(tmp_path)
    assert client.get("/api/map").status_code == 404
    ctx.bus.map.publish(_square_grid())
    r = client.get("/api/map")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.headers["x-map-resolution"] == "0.05" and r.headers["x-map-origin"] == "-1.0,-0.5,0.0"
    import cv2

    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (40, 60)
    assert img[39 - 5, 10] == 0 and img[39 - 20, 10] == 254 and img[0, 0] == 205  # y flipped
    j = client.get("/api/map?format=json").json()
    assert j["width"] == 60 and j["origin"]["x"] == -1.0 and j["png_b64"]


def test_save_list_load_and_bad_names(tmp_path):
    client, ctx = _app(tmp_path)
    r = client.post("/api/map/save", params={"name": "lab"})
    assert r.status_code == 400 and "nothing mapped" in r.json()["detail"]
    svc = ctx.mapping
    # give the mapper a few scans of the synthetic world directly (no event loop needed)
    world = syn.loop_world()
    rng = np.random.default_rng(1)
    for k, p in enumerate(syn.drive_loop(0.1, 0.1)):
        svc._process(_scan(world, p, svc.lidar_pose, 0.2 * k, rng), np.array([0.2 * k]), p[None])
    r = client.post("/api/map/save", params={"name": "lab"})
    assert r.status_code == 200, r.text
    assert client.get("/api/maps").json()["maps"][0]["name"] == "lab"
    for bad in ("../etc", "a b", "x" * 65, "lab.yaml"):
        r = client.post("/api/map/save", params={"name": bad})
        assert r.status_code == 400 and "invalid map name" in r.json()["detail"]
    r = client.post("/api/map/load", params={"name": "nope"})
    assert r.status_code == 404 and "no map called 'nope'" in r.json()["detail"] and "lab" in r.json()["detail"]
    r = client.post("/api/map/load", params={"name": "lab"})
    assert r.status_code == 200 and r.json()["mode"] == "localising"
    assert svc.state == "localising"
    # a damaged map is a clear error, not a crash
    d = tmp_path / "data" / "maps" / "lab"
    img = [p for p in d.iterdir() if p.suffix == ".pgm"][0]
    img.write_bytes(b"P5\n10 10\n255\nxx")
    r = client.post("/api/map/load", params={"name": "lab"})
    assert r.status_code == 422 and "damaged" in r.json()["detail"]
    assert client.get("/api/maps").json()["maps"][0]["valid"] is False


def test_routes_say_when_the_mapper_is_off(tmp_path):
    client, _ = _app(tmp_path, mapping=False)
    r = client.post("/api/map/save", params={"name": "lab"})
    assert r.status_code == 503 and "mapping.enabled" in r.json()["detail"]
    assert client.get("/api/maps").status_code == 503


def test_deskew_handles_clockwise_sensors_with_negative_time_increment():
    """A real LDS reordered to CCW has time_increment < 0; its beams must be de-skewed too."""
    import numpy as np

    from robotd.mapping.service import deskew
    from robotd.messages import Scan

    w = 1.0  # rad/s, turning on the spot
    odom_t = np.array([0.0, 1.0])
    odom_p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, w]])
    ranges = np.ones(360, np.float32)
    cw = Scan(stamp=0.5, ranges=ranges, time_increment=-0.2 / 360)
    pts = deskew(cw, np.zeros(3), odom_t, odom_p)
    # beam 0 was measured at the stamp: unchanged; beam 90 0.05 s earlier, when the base was 0.05 rad behind
    assert np.allclose(pts[0], [1.0, 0.0], atol=1e-9)
    a = np.arctan2(pts[90, 1], pts[90, 0])
    assert np.isclose(a, np.pi / 2 - 0.05, atol=1e-6)


async def test_a_global_search_runs_beside_tracking_and_its_answer_is_carried_on_to_now(tmp_path):
    # on a large map the search for a lost robot takes seconds (tens on a Pi): scans must go on being
    # tracked meanwhile, and the answer (for the scan it searched) must be carried on by the odometry since
    import threading

    from robotd.mapping.localization import Localizer

    world = syn.loop_world()
    rng = np.random.default_rng(5)
    truth = syn.drive_loop(laps=1.0, step=0.08)
    cfg = load_config(overrides={"data_dir": str(tmp_path / "data")}, env={})  # the lidar at base_link
    pts = [syn.points_from_ranges(syn.raycast(world, p, ANG, 3.5), ANG) for p in truth[::2]]
    loc = Localizer.from_scans(truth[::2], pts, np.zeros((len(pts), 2)), 0.05)
    bus = Bus()
    svc = MappingService(bus, cfg, Clock())
    svc._loc, svc.mode = loc, "localising"  # (as load_map leaves it, without a map file)
    release, searching = threading.Event(), []
    real_search = loc.search

    def slow_search(scan_pts):
        searching.append(svc.scans_done)
        release.wait(20.0)
        return real_search(scan_pts)

    loc.search = slow_search
    task = asyncio.create_task(svc.run())
    try:
        # kidnapped: odometry starts at zero where the robot stands, far from the map's origin
        k0 = int(np.argmin(np.hypot(truth[:, 0] - 10.5, truth[:, 1] - 3.5)))
        far = truth[k0 : k0 + 60]
        rel = np.array([between(far[0], p) for p in far])
        await _drive(svc, bus, world, far[:25], rel[:25], rng)
        assert searching and loc.state == "lost" and svc.status()["relocalising"]
        # the search holds nothing up: every scan since it started was processed
        assert svc.scans_done == 25 and svc.scans_done - searching[0] >= 5
        release.set()
        await asyncio.to_thread(svc._search.thread.join, 20.0)
        est = await _drive(svc, bus, world, far[25:], rel[25:], rng, t0=5.0)
        assert loc.relocalisations == 1 and loc.state == "localising" and not svc.status()["relocalising"]
        # right from the first scan after the answer: the searched scan's pose carried on to now
        assert math.hypot(*(est[0][:2] - far[25][:2])) < 0.05
        assert math.hypot(*(est[-1][:2] - far[-1][:2])) < 0.05
    finally:
        release.set()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
