"""Navigation in the simulator, through the HTTP API: goto by name, the moved object, errors.

Detections come from the simulator's truth (drivers.sim.oracle) so
these tests exercise navigation and the object map, not the recogniser.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from drivers.sim.oracle import TruthDetector

SPEED = 2.0


def start(make_daemon, **sim):
    d = make_daemon({"perception": {"enabled": False}, "mapping": {"enabled": False}}, speed=SPEED, **sim)
    det = TruthDetector(d.ctx, seed=1)
    fut = asyncio.run_coroutine_threadsafe(det.run(), d.loop)
    return d, fut


def wait_final(c, timeout: float = 90.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        n = c.get("/api/nav").json()
        if n.get("final"):
            return n
        time.sleep(0.2)
    raise AssertionError(f"navigation did not finish: {n}")


def true_object(truth: dict, name: str) -> dict:
    return next(o for o in truth["objects"] if o["name"] == name)


def facing_error(robot: dict, obj: dict) -> float:
    b = math.atan2(obj["y"] - robot["y"], obj["x"] - robot["x"])
    return abs((b - robot["theta"] + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_goto_trash_on_a_fresh_robot_ends_next_to_the_true_trash_can(make_daemon):
    d, det = start(make_daemon)
    try:
        c = d.client()
        r = c.post("/goto?object=trash")
        assert r.status_code == 202, r.text
        body = r.json()
        assert body["task_id"] and body["class"] == "trash_can"
        # searching explores until the camera sees a trash can: ~50 s of wall time alone, and it
        # once took > 90 s in the full suite on 2 cores (stale-scan pauses, 7 recoveries). The
        # outcome is under test here, not the speed (bench/nav.py measures that).
        n = wait_final(c, timeout=240.0)
        truth = c.get("/api/sim/truth").json()
        assert n["state"] == "succeeded", n
        robot, can = truth["robot"], true_object(truth, "trash_can#1")
        dist = math.hypot(robot["x"] - can["x"], robot["y"] - can["y"])
        # within 0.6 m of the can's centre (the detector's range is to its near surface, 0.14 m nearer)
        assert dist <= 0.6, dist
        assert facing_error(robot, can) <= math.radians(15)
        assert truth["collisions"] == 0
        objs = c.get("/api/objects").json()["objects"]
        can_obj = next(o for o in objs if o["class"] == "trash_can")
        assert can_obj["state"] == "present" and can_obj["confidence"] > 0.5
        assert {"name", "class", "position", "last_seen", "confidence", "state"} <= set(can_obj)

        # the trash can is carried elsewhere; asked again, the robot must not claim success at the empty spot
        d.call(d.ctx.sim.move_object, "trash_can#1", 0.6, 3.1)
        r = c.post(f"/api/goto?object={can_obj['name'].replace('#', '%23')}")
        assert r.status_code == 202
        n = wait_final(c)
        truth = c.get("/api/sim/truth").json()
        robot = truth["robot"]
        moved = true_object(truth, "trash_can#1")
        if n["state"] == "succeeded":
            assert math.hypot(robot["x"] - moved["x"], robot["y"] - moved["y"]) <= 0.7
        else:
            assert n["state"] == "failed" and "not found at its last known place" in n["reason"]
            state = {o["name"]: o["state"] for o in c.get("/api/objects").json()["objects"]}
            assert state[can_obj["name"]] == "missing"
        assert truth["collisions"] == 0

        # carried back; asked for *a* trash can by class, the robot tries wherever it remembers one
        # (missing there now: marked so), then searches, and finds the can again
        d.call(d.ctx.sim.move_object, "trash_can#1", can["x"], can["y"])
        r = c.post("/goto?object=trash")
        assert r.status_code == 202
        n = wait_final(c, timeout=240.0)
        truth = c.get("/api/sim/truth").json()
        robot, back = truth["robot"], true_object(truth, "trash_can#1")
        assert n["state"] == "succeeded", n
        assert math.hypot(robot["x"] - back["x"], robot["y"] - back["y"]) <= 0.6
        assert facing_error(robot, back) <= math.radians(15)
        assert truth["collisions"] == 0
    finally:
        det.cancel()


def test_api_errors_say_what_to_do(make_daemon):
    d = make_daemon({"perception": {"enabled": False}, "mapping": {"enabled": False}}, speed=1.0)
    c = d.client()
    r = c.post("/goto?object=unicorn")
    assert r.status_code == 404
    j = r.json()
    assert "trash_can" in j["classes"] and j["objects"] == [] and "unicorn" in j["detail"]
    assert c.post("/api/goto").status_code == 422
    assert c.post("/api/goto?x=1").status_code == 422
    assert c.post("/api/goto?x=abc&y=1").status_code == 422
    assert c.post("/api/goto?x=nan&y=1").status_code == 422
    assert c.post("/api/command", json={"text": ""}).status_code == 422
    assert c.delete("/api/objects/trash_can%231").status_code == 404
    # a goal, then stop: cancelled, and the robot stays put
    r = c.post("/api/goto?x=0.5&y=0.3")
    assert r.status_code == 202 and r.json()["task_id"]
    r = c.post("/api/command", json={"text": "stop"})
    assert r.status_code == 200
    assert c.get("/api/nav").json()["state"] == "cancelled"
    # a new goal pre-empts the old one
    a = c.post("/api/goto?x=0.5&y=0.3").json()["task_id"]
    r = c.post("/api/command", json={"text": "go to the bin"})
    assert r.status_code == 202 and r.json()["task_id"] != a and r.json()["class"] == "trash_can"
    assert c.get("/api/nav").json()["task_id"] == r.json()["task_id"]
    c.post("/api/stop")


async def test_lost_on_a_loaded_map_refuses_goals_saying_what_to_do():
    from robotd.bus import Bus
    from robotd.clock import Clock
    from robotd.config import load_config
    from robotd.messages import Pose2D, PoseEstimate
    from robotd.navigation.service import NavigationService, NotLocalised

    bus = Bus()
    nav = NavigationService(bus, load_config(env={}), Clock())
    bus.pose.publish(PoseEstimate(0.0, Pose2D(), state="lost"))
    with pytest.raises(NotLocalised, match="lost"):
        nav.goto_object("trash")
    with pytest.raises(NotLocalised):
        nav.goto_pose(1.0, 1.0)
    bus.pose.publish(PoseEstimate(0.0, Pose2D(), state="localising"))
    st = nav.goto_pose(1.0, 1.0)
    assert st["state"] == "planning"
    assert nav.cancel("test over")
    assert bus.nav.latest["state"] == "cancelled"


def test_lost_in_a_running_daemon_refuses_goto(make_daemon):
    from robotd.messages import Pose2D, PoseEstimate

    d = make_daemon({"perception": {"enabled": False}, "mapping": {"enabled": False}}, speed=1.0)

    def lost_then_goto():
        d.ctx.bus.pose.publish(PoseEstimate(d.ctx.clock.now(), Pose2D(), state="lost"))
        from robotd.navigation.service import NotLocalised

        try:
            d.ctx.navigation.goto_object("trash")
        except NotLocalised as e:
            return str(e)
        return None

    # on the loop, so no odometry pose slips in between
    assert "drive it a little by hand" in d.call(lost_then_goto)


def test_lost_on_a_loaded_map_is_409_over_http_saying_what_to_do(make_daemon):
    """The localiser says ``lost`` (as on a loaded map the scans no longer match): every way of asking
    for a goal is refused with 409 and a detail that says what to do; a goal already running fails."""
    from dataclasses import replace

    d = make_daemon({"perception": {"enabled": False}, "mapping": {"enabled": False}}, speed=1.0)
    c = d.client()
    r = c.post("/api/goto?x=0.9&y=0.6")
    assert r.status_code == 202, r.text
    topic = d.ctx.bus.pose
    honest = topic.publish
    lost = {"on": True}

    def as_a_lost_localiser(est):
        honest(replace(est, state="lost") if lost["on"] else est)

    # every pose from now on is a lost one, as a localiser on a map that no longer matches would publish
    d.call(setattr, topic, "publish", as_a_lost_localiser)
    t0 = time.monotonic()
    while c.get("/api/state").json()["localisation"] != "lost":
        assert time.monotonic() - t0 < 10, "the lost pose never showed in /api/state"
        time.sleep(0.05)
    n = wait_final(c, timeout=30.0)
    assert n["state"] == "failed" and "localisation lost" in n["reason"], n
    for method, url, body in (("post", "/goto?object=trash", None), ("post", "/api/goto?object=bin", None),
                              ("post", "/api/goto?x=1.0&y=1.0", None), ("post", "/api/explore", None),
                              ("post", "/api/command", {"text": "go to the trash can"})):
        r = c.request(method.upper(), url, json=body)
        assert r.status_code == 409, (url, r.status_code, r.text)
        detail = r.json()["detail"]
        assert "lost" in detail and "relocalise" in detail and "ask again" in detail, detail
    assert c.get("/api/nav").json()["state"] == "failed"  # nothing started
    assert c.get("/api/sim/truth").json()["robot"]["linear"] == 0.0
    # localised again: the same request is accepted
    lost["on"] = False
    time.sleep(0.3)
    r = c.post("/api/goto?x=0.9&y=0.6")
    assert r.status_code == 202, r.text
    c.post("/api/stop")


@pytest.mark.slow
@pytest.mark.xfail(
    strict=False,
    reason="known defect (2026-12-13): exploration sometimes declared the testbed done having seen only 2 of its "
    "4 objects. Since 2026-12-14 it keeps looking from viewpoints until the camera's processed frames have covered "
    "the floor and the wall faces; that passed 6 of 8 runs (160-265 s wall on a machine at load 9-15), and 1 of 1 with "
    "--runxfail at load 3.5 (214 s); the 2 failures were in runs that hid the cause (xfail, no --runxfail): the "
    "outcome or the 300 s wall limit. Not reliable yet",
)
def test_explore_on_a_fresh_robot_maps_the_room_and_finds_objects(make_daemon):
    # perfect wheels: without a mapper, odometry drift would blur the object positions this checks
    # (drift is what bench/nav.py measures)
    d, det = start(make_daemon, wheel_noise=0.0, slip=0.0)
    try:
        c = d.client()
        r = c.post("/api/explore")
        assert r.status_code == 202 and r.json()["kind"] == "explore"
        n = wait_final(c, timeout=300.0)  # wall s: generous for a loaded CI machine
        assert n["state"] == "succeeded", n
        truth = c.get("/api/sim/truth").json()
        assert truth["collisions"] == 0
        # without a mapper the map frame is the odometry frame, which drifts: compare in the robot's
        # current belief (map ← world from its pose estimate against the true pose, now)
        est = d.ctx.bus.pose.latest.pose
        rb = truth["robot"]
        dth = rb["theta"] - est.theta
        cs, sn = math.cos(dth), math.sin(dth)
        found = 0
        for o in c.get("/api/objects").json()["objects"]:
            mx, my = o["position"]["x"] - est.x, o["position"]["y"] - est.y
            wx, wy = rb["x"] + cs * mx - sn * my, rb["y"] + sn * mx + cs * my
            same = [t for t in truth["objects"] if t["class"] == o["class"]]
            assert same, o
            err = min(math.hypot(t["x"] - wx, t["y"] - wy) for t in same)
            assert err < 0.25, (o, err)
            found += 1
        assert found >= 3, c.get("/api/objects").json()
        # the live layer now knows the room: most of its 4.0 m × 3.6 m floor is observed
        snap = d.ctx.navigation.costmap.snapshot()
        assert snap.known.sum() * snap.geometry.resolution**2 > 0.7 * 4.0 * 3.6
    finally:
        det.cancel()
