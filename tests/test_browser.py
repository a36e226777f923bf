"""The dashboard in real headless Chromium (Playwright) against the daemon in sim.

Every test leaves a screenshot in test-artifacts/ (pass or fail). Without
/usr/bin/chromium the tests skip, except in CI (CI=true), where that is a failure.
"""

from __future__ import annotations

import math
import os
import re
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from conftest import ARTIFACTS

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _need_chromium() -> None:
    if CHROMIUM.exists():
        return
    msg = f"{CHROMIUM} is missing: install Debian's chromium (apt-get install chromium) to run the browser tests"
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _need_chromium()
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed (pip install -e '.[test]')")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A dashboard tab that records console errors and uncaught exceptions."""

    def __init__(self, page: Any) -> None:
        self.page = page
        self.errors: list[str] = []
        page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))
        self.video_requests: list[str] = []
        page.on("request", lambda r: self.video_requests.append(r.url) if "/video.mjpg" in r.url else None)

    def open(self, url: str) -> Any:
        self.page.goto(url + "/")
        self.page.wait_for_function("document.querySelector('#conn').dataset.state === 'connected'", timeout=15_000)
        return self.page


@pytest.fixture
def tab(browser: Any, request: pytest.FixtureRequest) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.set_default_timeout(15_000)
    p = Page(page)
    try:
        yield p
    finally:
        ARTIFACTS.mkdir(exist_ok=True)
        try:
            page.screenshot(path=str(ARTIFACTS / f"{request.node.name}.png"))
        except Exception:
            pass
        context.close()


def truth(d: Any) -> dict[str, float]:
    with d.client() as c:
        return c.get("/api/sim/truth").json()["robot"]


def moved(a: dict[str, float], b: dict[str, float]) -> float:
    return math.hypot(b["x"] - a["x"], b["y"] - a["y"])


def canvas_int(page: Any, attr: str) -> int:
    return int(page.eval_on_selector("canvas[aria-label=Map]", f"c => c.dataset.{attr} || '0'"))


# ---------------------------------------------------------------------------------------------


def test_page_loads_without_console_errors_and_draws_scan_and_video(sim_daemon: Any, tab: Page) -> None:
    page = tab.open(sim_daemon.url)
    # lidar points drawn on the map canvas (the canvas counts what it drew in view)
    page.wait_for_function("+document.querySelector('canvas[aria-label=Map]').dataset.scanPoints > 100")
    # and they really are pixels: the red lidar colour appears on the canvas
    red = page.eval_on_selector(
        "canvas[aria-label=Map]",
        """c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
                  for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i+1] < 100 && d[i+2] < 120) n++; return n; }""",
    )
    assert red > 100, f"only {red} lidar-coloured pixels on the map canvas"
    # camera frames arrive through the single <img alt=Camera>
    page.wait_for_function("document.querySelector('img[alt=Camera]').naturalWidth > 0")
    assert page.eval_on_selector("img[alt=Camera]", "i => i.naturalWidth") == 640
    # the status bar says what it is connected to and how the devices are
    page.wait_for_function("document.querySelector('#mode').textContent === 'sim'")
    assert "lidar ok" in page.inner_text("#dev-lidar")
    assert page.inner_text("#conn") == "connected"
    assert page.is_visible("button#stop")
    time.sleep(1.0)  # give late errors (a failed fetch, a WS error) a chance to show
    assert tab.errors == []
    assert len(tab.video_requests) == 1, f"one video connection per page, not {tab.video_requests}"


def test_forward_button_and_w_key_move_the_robot_and_release_stops(sim_daemon: Any, tab: Page) -> None:
    page = tab.open(sim_daemon.url)
    t0 = truth(sim_daemon)
    fwd = page.get_by_role("button", name="Forward")
    fwd.hover()
    page.mouse.down()
    time.sleep(1.2)  # far longer than the 0.5 s dead-man: only re-sent commands keep it going
    t1 = truth(sim_daemon)
    page.mouse.up()
    assert moved(t0, t1) > 0.08, f"holding Forward moved the robot only {moved(t0, t1):.3f} m"
    time.sleep(0.4)
    t2 = truth(sim_daemon)
    time.sleep(0.5)
    t3 = truth(sim_daemon)
    assert moved(t2, t3) < 0.01, "the robot kept moving after Forward was released"

    page.keyboard.down("w")
    time.sleep(1.0)
    t4 = truth(sim_daemon)
    page.keyboard.up("w")
    assert moved(t3, t4) > 0.06, f"holding W moved the robot only {moved(t3, t4):.3f} m"
    assert tab.errors == []


def test_stop_button_halts_the_robot_while_a_key_is_still_held(sim_daemon: Any, tab: Page) -> None:
    page = tab.open(sim_daemon.url)
    page.keyboard.down("w")
    sim_daemon.wait_for(lambda: truth(sim_daemon)["linear"] > 0.05, timeout=5, what="the robot to drive")
    page.click("button#stop")
    time.sleep(0.3)
    a = truth(sim_daemon)
    time.sleep(0.8)
    b = truth(sim_daemon)
    page.keyboard.up("w")
    assert moved(a, b) < 0.01, f"the robot moved {moved(a, b):.3f} m after STOP"
    assert abs(b["linear"]) < 0.01

    # the Space bar is STOP too
    page.keyboard.down("ArrowUp")
    sim_daemon.wait_for(lambda: truth(sim_daemon)["linear"] > 0.05, timeout=5, what="the robot to drive again")
    page.keyboard.press("Space")
    time.sleep(0.3)
    a = truth(sim_daemon)
    time.sleep(0.8)
    b = truth(sim_daemon)
    page.keyboard.up("ArrowUp")
    assert moved(a, b) < 0.01, f"the robot moved {moved(a, b):.3f} m after Space"


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_page_reconnects_after_the_daemon_restarts(make_daemon: Any, tab: Page) -> None:
    port = _free_port()
    d1 = make_daemon({"api": {"port": port}})
    page = tab.open(d1.url)
    page.wait_for_function("document.querySelector('img[alt=Camera]').naturalWidth > 0")
    loads = page.evaluate("window.robotd.video.loads")
    src = page.get_attribute("img[alt=Camera]", "src")
    d1.stop()
    page.wait_for_function("document.querySelector('#conn').dataset.state === 'reconnecting'", timeout=10_000)
    assert "reconnecting" in page.inner_text("#conn")
    d2 = make_daemon({"api": {"port": port}})
    assert d2.url == d1.url
    page.wait_for_function("document.querySelector('#conn').dataset.state === 'connected'", timeout=20_000)
    # and the new daemon's telemetry flows: a fresh scan is drawn, video comes back
    page.evaluate("document.querySelector('canvas[aria-label=Map]').dataset.scanPoints = '0'")
    page.wait_for_function("+document.querySelector('canvas[aria-label=Map]').dataset.scanPoints > 100")
    # the video <img> opened a new stream (the old one died with the old daemon) and got a frame from it
    page.wait_for_function(f"window.robotd.video.loads > {loads} && document.querySelector('#video-note').hidden")
    assert page.get_attribute("img[alt=Camera]", "src") != src
    assert page.evaluate("performance.getEntriesByType('resource').filter(e => e.name.includes('/video.mjpg')).length") >= 2


def test_token_is_asked_once_and_kept(make_daemon: Any, tab: Page) -> None:
    d = make_daemon({"api": {"token": "s3cret-token"}})
    page = tab.page
    page.goto(d.url + "/")
    page.wait_for_selector("#token-dialog[open]")
    page.fill("#token-input", "s3cret-token")
    page.click("#token-ok")
    page.wait_for_function("document.querySelector('#conn').textContent === 'connected'")
    assert page.evaluate("localStorage.getItem('robotd.token')") == "s3cret-token"
    t0 = truth(d)
    page.keyboard.down("w")
    time.sleep(1.0)
    page.keyboard.up("w")
    assert moved(t0, truth(d)) > 0.06, "with the token given, W did not drive the robot"
    # a reload does not ask again
    page.reload()
    page.wait_for_function("document.querySelector('#conn').textContent === 'connected'")
    assert not page.is_visible("#token-dialog")


def test_phone_layout_keeps_stop_and_map_visible(sim_daemon: Any, browser: Any, request: pytest.FixtureRequest) -> None:
    context = browser.new_context(viewport={"width": 390, "height": 844}, is_mobile=True, has_touch=True, device_scale_factor=2)
    page = context.new_page()
    try:
        page.goto(sim_daemon.url + "/")
        page.wait_for_function("document.querySelector('#conn').dataset.state === 'connected'", timeout=15_000)
        stop = page.locator("button#stop").bounding_box()
        cv = page.locator("canvas[aria-label=Map]").bounding_box()
        assert stop and stop["x"] + stop["width"] <= 390 and stop["y"] + stop["height"] <= 844, f"STOP off screen: {stop}"
        assert cv and cv["width"] >= 350 and cv["height"] >= 300, f"map too small on a phone: {cv}"
        page.evaluate("window.scrollTo(0, document.body.scrollHeight)")
        stop2 = page.locator("button#stop").bounding_box()
        assert stop2 and 0 <= stop2["y"] <= 844 - stop2["height"], "STOP scrolled out of reach"
        assert page.evaluate("document.documentElement.scrollWidth") <= 391, "the page scrolls sideways on a phone"

        # pinch-zoom the map with two fingers (raw touch events through the DevTools protocol)
        page.evaluate("window.scrollTo(0, 0)")
        page.wait_for_function("window.robotd.map.pose !== null")
        cv = page.locator("canvas[aria-label=Map]").bounding_box()
        mx, my = cv["x"] + cv["width"] / 2, cv["y"] + cv["height"] / 2
        scale0 = page.evaluate("window.robotd.map.view.scale")
        cdp = context.new_cdp_session(page)
        touch = lambda kind, dx: cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [] if kind == "touchEnd" else [  # noqa: E731
            {"x": mx - dx, "y": my, "id": 1}, {"x": mx + dx, "y": my, "id": 2}]})
        touch("touchStart", 40)
        for dx in range(50, 130, 10):
            touch("touchMove", dx)
        touch("touchEnd", 0)
        scale1 = page.evaluate("window.robotd.map.view.scale")
        assert scale1 > scale0 * 2.2, f"pinching out 80 → 240 px zoomed {scale0:.0f} → {scale1:.0f} px/m"

        # a thumb held on Forward drives; lifting it stops
        fwd = page.get_by_role("button", name="Forward")
        fwd.scroll_into_view_if_needed()
        fb = fwd.bounding_box()
        pt = [{"x": fb["x"] + fb["width"] / 2, "y": fb["y"] + fb["height"] / 2, "id": 3}]
        t0 = truth(sim_daemon)
        cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": pt})
        time.sleep(1.2)
        t1 = truth(sim_daemon)
        cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        assert moved(t0, t1) > 0.08, f"holding Forward with a finger moved the robot {moved(t0, t1):.3f} m"
        time.sleep(0.4)
        t2 = truth(sim_daemon)
        time.sleep(0.5)
        assert moved(t2, truth(sim_daemon)) < 0.01, "the robot kept moving after the finger lifted"
    finally:
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / f"{request.node.name}.png"), full_page=True)
        context.close()


def test_map_pans_zooms_and_follow_toggle(sim_daemon: Any, tab: Page) -> None:
    page = tab.open(sim_daemon.url)
    page.wait_for_function("window.robotd.map.pose !== null")
    view = lambda: page.evaluate("({...window.robotd.map.view, follow: window.robotd.map.follow})")  # noqa: E731
    box = page.locator("canvas[aria-label=Map]").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    v0 = view()
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -400)  # wheel up = zoom in
    page.wait_for_function(f"window.robotd.map.view.scale > {v0['scale'] * 1.3}")
    assert view()["follow"], "zooming alone should keep following the robot"
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 120, cy + 60, steps=6)
    page.mouse.up()
    v2 = view()
    assert not v2["follow"] and not page.is_checked("#follow"), "dragging the map should stop following the robot"
    robot = page.evaluate("window.robotd.map.pose")
    # the map moved with the pointer (120 px right, 60 px down): the view centre went left and up (+y)
    assert v2["cx"] == pytest.approx(robot["x"] - 120 / v2["scale"], abs=0.05), (v2, robot)
    assert v2["cy"] == pytest.approx(robot["y"] + 60 / v2["scale"], abs=0.05), (v2, robot)
    page.check("#follow")
    page.wait_for_function("Math.abs(window.robotd.map.view.cx - window.robotd.map.pose.x) < 0.01")
    assert tab.errors == []


def test_command_words_and_parsing(sim_daemon: Any, tab: Page) -> None:
    """What the command box understands and the sentences it shows (the dashboard's own logic)."""
    page = tab.open(sim_daemon.url)
    out = page.evaluate(
        """async () => {
        const w = await import('/js/words.js');
        const nav = (o) => w.navWords(w.normaliseNav(o));
        return {
          trash: w.parseCommand('trash'), bottle: w.parseCommand('go to the water bottle'),
          stop: w.parseCommand('Stop!'), explore: w.parseCommand('explore'),
          driving: nav({state: 'driving', object: null, class: 'trash_can', distance_left: 1.234}),
          ok: nav({state: 'succeeded', kind: 'object', object: 'trash_can#1', class: 'trash_can'}),
          failed: nav({state: 'failed', object: 'trash_can', reason: 'trash can not found at its last known place'}),
          given: nav({state: 'driving', message: 'on my way'}),
          objs: w.normaliseObjects({objects: [{name: 'trash_can', class: 'trash_can', position: {x: 1, y: 2}, confidence: 0.8, state: 'missing'}]}),
        };
      }"""
    )
    assert out["trash"] == {"kind": "goto", "object": "trash"}
    assert out["bottle"] == {"kind": "goto", "object": "water_bottle"}
    assert out["stop"] == {"kind": "stop"} and out["explore"] == {"kind": "explore"}
    assert out["driving"] == "driving to the trash can, 1.2 m left"
    assert out["ok"] == "arrived at trash can #1"
    assert out["failed"] == "trash can not found at its last known place"
    assert out["given"] == "on my way"
    o = out["objs"][0]
    assert (o["x"], o["y"], o["missing"], o["label"]) == (1, 2, True, "trash can")


# --- with the navigator and the object map ---------------------------------------------------

NEAR_TRASH = (2.85, 2.45, 0.75)  # world pose ~1 m from the test-bed's trash can, facing it


def _seed_trash_can(tmp_path: Path, start: tuple[float, float, float], state: str = "present") -> str:
    """Remember the trash can where it really is, in the map frame (which starts at the robot's start pose)."""
    from drivers.sim.world import load_world
    from robotd.messages import Pose2D
    from robotd.semantic.store import ObjectStore, StoredObject

    can = next(o for o in load_world("testbed").objects if o.cls == "trash_can")
    x, y = Pose2D(*start).inverse().transform_point(can.x, can.y)
    now = time.time()
    store = ObjectStore(tmp_path / "data" / "objects.sqlite")
    store.save([StoredObject(can.name, "trash_can", x, y, 0.9 if state == "present" else 0.1, state, now - 60, now - 60, sightings=12, observations=[(x, y, 1.0)])])
    store.close() if hasattr(store, "close") else None
    return can.name


def _nav_daemon(make_daemon: Any, tmp_path: Path) -> tuple[Any, str]:
    name = _seed_trash_can(tmp_path, NEAR_TRASH)
    d = make_daemon(start=list(NEAR_TRASH))
    with d.client() as c:
        paths = c.get("/openapi.json").json()["paths"]
    if "/api/goto" not in paths or "/api/command" not in paths:
        pytest.skip("navigation routes are not in this build")
    return d, name


def _square_room(size: float, res: float = 0.05, version: int = 1) -> Any:
    """An occupancy grid: free inside a size × size square centred on the origin, walls on its edge."""
    import numpy as np

    from robotd.messages import OccupancyGrid, Pose2D

    n = round(size / res)
    data = np.zeros((n, n), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 100
    return OccupancyGrid(time.monotonic(), res, Pose2D(-size / 2, -size / 2, 0.0), data, version)


def _nav_state(d: Any) -> dict[str, Any]:
    with d.client() as c:
        return c.get("/api/nav").json()


def test_command_box_trash_navigates_and_ends_in_words(make_daemon: Any, tmp_path: Path, tab: Page) -> None:
    d, name = _nav_daemon(make_daemon, tmp_path)
    page = tab.open(d.url)
    page.wait_for_selector("#objects tr[data-object]")
    page.fill("input[aria-label=Command]", "trash")
    page.press("input[aria-label=Command]", "Enter")
    # accepted, and the robot is on its way
    page.wait_for_function("['planning','driving','verifying'].includes(document.querySelector('#nav-state').dataset.state)", timeout=10_000)
    assert _nav_state(d)["class"] == "trash_can"
    final = "['succeeded','failed'].includes(document.querySelector('#nav-state').dataset.state)"
    page.wait_for_function(final, timeout=60_000)
    nav = _nav_state(d)
    text = page.inner_text("#nav-state")
    assert nav["state"] in ("succeeded", "failed") and nav["object"] == name
    if nav["state"] == "succeeded":
        assert text == "arrived at trash can #1"
    else:  # e.g. no detector to confirm it: the navigator's own sentence, object names made readable
        assert text == re.sub(r"\b([a-z][a-z0-9_]*)#(\d+)\b", lambda m: f"{m[1].replace('_', ' ')} #{m[2]}", nav["reason"])
        assert "trash can #1" in text
        if "marked missing" in text:
            page.wait_for_selector(f"#objects tr.missing[data-object='{name}']")
    assert "_" not in text
    assert tab.errors == []


def test_object_go_button_sends_goto_and_stop_cancels(make_daemon: Any, tmp_path: Path, tab: Page) -> None:
    d, name = _nav_daemon(make_daemon, tmp_path)
    page = tab.open(d.url)
    page.get_by_role("button", name="Go to trash can #1").click()
    d.wait_for(lambda: _nav_state(d).get("object") == name and not _nav_state(d).get("final"), timeout=5, what="a goto task for the trash can")
    page.wait_for_function("document.querySelector('#nav-state').textContent.includes('trash can')")
    # the planned path is drawn on the map
    page.wait_for_function("window.robotd.map.path.length > 1", timeout=10_000)
    page.keyboard.press("Space")
    d.wait_for(lambda: _nav_state(d)["state"] == "cancelled", timeout=5, what="STOP to cancel navigation")
    page.wait_for_function("document.querySelector('#nav-state').textContent.startsWith('cancelled')")
    a = truth(d)
    time.sleep(0.8)
    assert moved(a, truth(d)) < 0.01, "the robot kept driving after STOP"
    assert tab.errors == []


def test_map_click_object_and_drag_goal_pose(make_daemon: Any, tmp_path: Path, tab: Page) -> None:
    """Click an object's marker → goto by name; goal tool + drag on free space → goto pose with heading."""
    d, name = _nav_daemon(make_daemon, tmp_path)
    page = tab.page
    sent: list[str] = []
    page.on("request", lambda r: sent.append(r.url) if "/api/goto" in r.url else None)
    tab.open(d.url)
    page.wait_for_function("window.robotd.map.pose !== null && window.robotd.map.objects.length === 1")
    with d.client() as c:
        has_map = "/api/map" in c.get("/openapi.json").json()["paths"]
    if not has_map and d.ctx.mapping is None:
        # no mapper in this build: stand in a 4 m free square around the robot, walls at its edge
        d.call(d.ctx.bus.map.publish, _square_room(4.0))
    page.wait_for_function("+document.querySelector('canvas[aria-label=Map]').dataset.gridKnown > 0")
    page.uncheck("#follow")
    page.evaluate("Object.assign(window.robotd.map.view, {cx: 0, cy: 0, scale: 100}); window.robotd.map.invalidate()")
    box = page.locator("canvas[aria-label=Map]").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2

    ox, oy = page.evaluate("(() => { const o = window.robotd.map.objects[0]; return window.robotd.map.toScreen(o.x, o.y); })()")
    with page.expect_request("**/api/goto?*") as req:
        page.mouse.click(box["x"] + ox, box["y"] + oy)
    assert req.value.url.endswith("/api/goto?object=" + name.replace("#", "%23")), req.value.url
    d.wait_for(lambda: _nav_state(d).get("object") == name, timeout=5, what="clicking the marker to start a goto")
    page.keyboard.press("Space")
    d.wait_for(lambda: _nav_state(d)["state"] == "cancelled", timeout=5, what="STOP")

    # goal tool: press on free ground 0.4 m from the robot, drag towards -y (screen down) → heading -90°
    find_free = """(() => { const m = window.robotd.map, p = m.pose;
        for (let a = 0; a < 2 * Math.PI; a += 0.1) {
          const x = p.x + 0.4 * Math.cos(a), y = p.y + 0.4 * Math.sin(a);
          if ([[0, 0], [0.05, 0], [-0.05, 0], [0, 0.05], [0, -0.05]].every(([dx, dy]) => m.cellAt(x + dx, y + dy) === 'free'))
            return [Math.round(x * 100) / 100, Math.round(y * 100) / 100];
        }
        return null; })()"""
    if page.evaluate(find_free) is None and d.ctx.mapping is not None:
        # one scan from a standstill leaves the mapper unsure of every cell: look around a little
        page.keyboard.down("a")
        time.sleep(1.5)
        page.keyboard.up("a")
    page.wait_for_function(f"{find_free} !== null", timeout=10_000)
    page.evaluate("window.robotd.map.invalidate()")
    gx, gy = page.evaluate(find_free)
    page.click("#goal-tool")
    page.mouse.move(cx + gx * 100, cy - gy * 100)
    page.mouse.down()
    page.mouse.move(cx + gx * 100, cy - gy * 100 + 60, steps=5)
    with page.expect_request("**/api/goto?*") as req:
        page.mouse.up()
    d.wait_for(lambda: _nav_state(d).get("kind") == "pose", timeout=5, what="a pose goal")
    from urllib.parse import parse_qs, urlparse

    q = {k: float(v[0]) for k, v in parse_qs(urlparse(req.value.url).query).items()}
    assert q["x"] == pytest.approx(gx, abs=0.02) and q["y"] == pytest.approx(gy, abs=0.02)
    assert q["theta"] == pytest.approx(-math.pi / 2, abs=0.05)
    goal = _nav_state(d)["goal"]
    assert goal["x"] == pytest.approx(q["x"]) and goal["theta"] == pytest.approx(q["theta"])
    page.keyboard.press("Space")

    # a goal on unmapped or occupied ground is refused in words, and nothing is sent
    page.wait_for_timeout(200)  # let Playwright deliver the request events so far
    n = len(sent)
    page.mouse.click(cx + 380, cy)  # 3.8 m away: beyond the walls
    page.wait_for_function("/obstacle|not mapped/.test(document.querySelector('#nav-state').textContent)")
    page.wait_for_timeout(300)
    assert len(sent) == n, sent[n:]
    assert tab.errors == []


def test_detections_list_shows_class_score_distance_and_age(make_daemon: Any, tab: Page) -> None:
    """A detection on the bus reaches the list (the recogniser is off, so it is the only one)."""
    from robotd.messages import Detection, Detections, Pose2D

    sim_daemon = make_daemon({"perception": {"enabled": False}})
    page = tab.open(sim_daemon.url)
    page.wait_for_selector("#detections-card", state="visible")
    det = Detection("trash_can", 0.871, (300.0, 200.0, 380.0, 330.0), 0.1, distance=1.234, map_position=(1.0, 0.5))

    def publish() -> None:
        bus = sim_daemon.ctx.bus
        bus.detections.publish(Detections(sim_daemon.ctx.clock.now(), bus.frame.seq, (det,), Pose2D()))

    sim_daemon.call(publish)
    row = page.locator("#detections tr").first
    row.wait_for()
    assert [c.strip() for c in row.locator("td").all_inner_texts()] == ["trash can", "0.87", "1.23 m", "now"]
    assert page.evaluate("window.robotd.map.sightings.length") == 1
    # the age counts up while nothing new is seen
    page.wait_for_function("document.querySelector('#detections tr td:last-child').textContent === '3 s'", timeout=6000)
    assert tab.errors == []


def test_map_canvas_fills_as_the_robot_moves(sim_daemon: Any, tab: Page) -> None:
    if sim_daemon.ctx.mapping is None:
        pytest.skip("no mapper in this build (robotd.mapping.service is absent)")
    page = tab.open(sim_daemon.url)
    page.wait_for_function("+document.querySelector('canvas[aria-label=Map]').dataset.gridKnown > 0", timeout=15_000)
    k0 = canvas_int(page, "gridKnown")
    free_px = """c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
                   for (let i = 0; i < d.length; i += 4) if (d[i+2] > d[i] + 25 && d[i+2] > 120) n++; return n; }"""
    p0 = page.eval_on_selector("canvas[aria-label=Map]", free_px)
    # turn round on the spot, then drive ahead: the lidar sees new ground
    page.keyboard.down("a")
    time.sleep(2.0)
    page.keyboard.up("a")
    page.keyboard.down("w")
    time.sleep(2.0)
    page.keyboard.up("w")
    page.wait_for_function(f"+document.querySelector('canvas[aria-label=Map]').dataset.gridKnown > {k0 * 1.15}", timeout=10_000)
    page.click("#fit")
    p1 = page.eval_on_selector("canvas[aria-label=Map]", free_px)
    assert p1 > 2000, f"only {p1} free-space pixels drawn after mapping (before: {p0})"
    # "fit" frames what is known: the known cells fill a good part of the view, not a speck in a big canvas
    b = page.evaluate("window.robotd.map.grid.bounds")
    v = page.evaluate("window.robotd.map.view")
    box = page.locator("canvas[aria-label=Map]").bounding_box()
    frac = max((b["x1"] - b["x0"]) * v["scale"] / box["width"], (b["y1"] - b["y0"]) * v["scale"] / box["height"])
    assert frac > 0.6, f"after fit the known map spans only {frac:.0%} of the view"
    assert tab.errors == []


def test_without_a_camera_the_page_says_so_and_opens_no_video(make_daemon: Any, tab: Page) -> None:
    d = make_daemon(camera=False)
    page = tab.open(d.url)
    page.wait_for_selector("#video-note:not([hidden])")
    assert "no camera" in page.inner_text("#video-note")
    assert page.inner_text("#dev-camera") == "camera none"
    time.sleep(1.0)
    assert tab.video_requests == [] and tab.errors == []


def test_occupancy_grid_from_the_bus_is_drawn_where_it_belongs(make_daemon: Any, tab: Page) -> None:
    """bus.map → WS `map` → canvas: every known cell arrives, walls land at their map coordinates.
    The mapper is off, so the grid on the bus is exactly the one this test publishes."""
    import numpy as np

    from robotd.messages import OccupancyGrid, Pose2D

    sim_daemon = make_daemon({"mapping": {"enabled": False}})
    page = tab.open(sim_daemon.url)
    # no mapper: its routes answer 503, so the dashboard shows no map controls (no dead buttons)
    page.wait_for_function("window.robotd.ui.routes.size > 0")
    assert page.is_hidden("#map-save-row") and page.is_hidden("#map-load-row") and page.is_hidden("#map-new")
    data = np.full((60, 80), -1, np.int8)  # 4 m wide, 3 m tall, origin (-1, -0.5)
    data[10:50, 10:70] = 0
    data[10:50, 69] = 100  # a wall at x = -1 + 69.5 * 0.05 ≈ 2.47 m
    grid = OccupancyGrid(time.monotonic(), 0.05, Pose2D(-1.0, -0.5, 0.0), data, 1)
    sim_daemon.call(sim_daemon.ctx.bus.map.publish, grid)
    page.wait_for_function(f"+document.querySelector('canvas[aria-label=Map]').dataset.gridKnown === {40 * 60}")
    cell = lambda x, y: page.evaluate(f"window.robotd.map.cellAt({x}, {y})")  # noqa: E731
    assert cell(2.47, 1.0) == "occupied" and cell(2.40, 1.0) == "free" and cell(-0.9, -0.45) == "unknown"
    # rows run upwards: row 10 is y = -0.5 + 10 * 0.05 = 0.0, so y = -0.02 is unknown and 0.02 is free
    assert cell(1.0, -0.02) == "unknown" and cell(1.0, 0.02) == "free"
    page.click("#fit")
    # a changed grid (new version) replaces the old one
    data2 = data.copy()
    data2[:, :] = 0
    sim_daemon.call(sim_daemon.ctx.bus.map.publish, OccupancyGrid(time.monotonic(), 0.05, Pose2D(-1.0, -0.5, 0.0), data2, 2))
    page.wait_for_function(f"+document.querySelector('canvas[aria-label=Map]').dataset.gridKnown === {60 * 80}", timeout=5000)
    assert tab.errors == []


def test_missing_objects_are_greyed_in_the_list_and_on_the_map(make_daemon: Any, tmp_path: Path, tab: Page) -> None:
    away = (NEAR_TRASH[0], NEAR_TRASH[1], NEAR_TRASH[2] + math.pi)  # back to the can: the camera cannot see it again
    name = _seed_trash_can(tmp_path, away, state="missing")
    d = make_daemon(start=list(away))
    page = tab.open(d.url)
    row = page.locator(f"#objects tr.missing[data-object='{name}']")
    row.wait_for()
    assert "(missing)" in row.inner_text()
    page.wait_for_function("window.robotd.map.objects.length === 1 && window.robotd.map.objects[0].missing")
    # the marker's pixels are grey, not the present-object yellow
    x, y = page.evaluate("(() => { const o = window.robotd.map.objects[0]; return window.robotd.map.toScreen(o.x, o.y); })()")
    rgb = page.eval_on_selector("canvas[aria-label=Map]", f"""c => {{ const k = window.devicePixelRatio || 1;
        return Array.from(c.getContext('2d').getImageData(Math.round({x} * k), Math.round({y} * k), 1, 1).data.slice(0, 3)); }}""")
    assert max(rgb) - min(rgb) < 40, f"missing object's marker is coloured {rgb}"
    assert tab.errors == []


def test_maps_save_list_and_load(sim_daemon: Any, tab: Page) -> None:
    with sim_daemon.client() as c:
        paths = c.get("/openapi.json").json()["paths"]
    if not {"/api/map/save", "/api/maps", "/api/map/load"} <= set(paths):
        pytest.skip("map routes are not in this build")
    page = tab.open(sim_daemon.url)
    page.wait_for_selector("#maps-card", state="visible")
    page.wait_for_function("+document.querySelector('canvas[aria-label=Map]').dataset.gridKnown > 0 || window.robotd.map.grid !== null", timeout=15_000)
    page.fill("input[aria-label='Map name']", "lab 1")  # a space: refused before anything is sent
    page.click("#map-save")
    assert "letters, digits" in page.inner_text("#maps-msg")
    page.fill("input[aria-label='Map name']", "lab_1")
    page.click("#map-save")
    page.wait_for_function("document.querySelector('#maps-msg').textContent.includes('saved')", timeout=10_000)
    page.wait_for_selector("#map-list option[value=lab_1]", state="attached")
    with sim_daemon.client() as c:
        assert "lab_1" in [m["name"] for m in c.get("/api/maps").json()["maps"]]
    page.select_option("#map-list", "lab_1")
    page.click("#map-load")
    page.wait_for_function("document.querySelector('#maps-msg').textContent.includes('localising on it')", timeout=10_000)
    with sim_daemon.client() as c:
        assert c.get("/api/maps").json()["current"] == "lab_1"
    page.wait_for_function("document.querySelector('#map-current').textContent.includes('lab_1')")
    assert tab.errors == []


def test_start_exploration_button_explores_and_typed_stop_cancels(sim_daemon: Any, tab: Page) -> None:
    with sim_daemon.client() as c:
        if "/api/explore" not in c.get("/openapi.json").json()["paths"]:
            pytest.skip("exploration is not in this build")
    page = tab.open(sim_daemon.url)
    page.click("#explore")
    sim_daemon.wait_for(lambda: _nav_state(sim_daemon).get("kind") == "explore", timeout=5, what="an exploration task")
    page.wait_for_function("/explor|planning/.test(document.querySelector('#nav-state').textContent)")
    page.fill("input[aria-label=Command]", "stop")  # the command box's stop is the STOP button's
    page.press("input[aria-label=Command]", "Enter")
    sim_daemon.wait_for(lambda: _nav_state(sim_daemon)["state"] == "cancelled", timeout=5, what="'stop' to cancel exploring")
    page.wait_for_function("document.querySelector('#nav-state').textContent.startsWith('cancelled')")
    assert tab.errors == []


def test_without_navigation_its_controls_are_hidden(make_daemon: Any, tab: Page) -> None:
    d = make_daemon({"navigation": {"enabled": False}})
    page = tab.open(d.url)
    page.wait_for_function("window.robotd.ui.routes.size > 0")
    for sel in ("#command-form", "#goal-tool", "#objects-card", "#explore"):
        assert page.is_hidden(sel), f"{sel} is shown although navigation is off"
    assert page.is_visible("button#stop") and page.is_visible("[aria-label=Forward]")
    time.sleep(1.0)
    assert tab.errors == []
