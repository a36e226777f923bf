"""Simulated camera: projection geometry, occlusion, caps, ground-truth boxes, textures, streaming."""

from __future__ import annotations

import asyncio
import math

import cv2
import numpy as np
import pytest

from drivers.sim import Simulation
from drivers.sim.camera import object_boxes, render_view
from drivers.sim.textures import TEXTURE_KINDS, texture_for
from drivers.sim.world import OBJECT_CLASSES, load_world, world_from_dict
from robotd.clock import Clock
from robotd.config import load_config
from robotd.messages import CameraIntrinsics

K = CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)
CAM_Z = 0.19
GREY = (128, 128, 128)
RED = (0, 0, 255)


def room(boxes=(), objects=(), half=3.0) -> dict:
    h = half
    return {"walls": [{"points": [[-h, -h], [h, -h], [h, h], [-h, h]], "closed": True, "texture": "solid",
                       "color": list(GREY)}],
            "boxes": list(boxes), "objects": list(objects)}


def solid(name, x, y, color, height, shape="box", **kw) -> dict:
    return {"name": name, "x": x, "y": y, "shape": shape, "texture": "solid", "color": list(color),
            "height": height, **kw}


def project(K, cam, X, Y, Z):
    """Pixel (u, v) of world point (X, Y, Z) for a level camera at cam = (x, y, theta)."""
    cx, cy, th = cam
    dx, dy = X - cx, Y - cy
    fwd = math.cos(th) * dx + math.sin(th) * dy
    left = -math.sin(th) * dx + math.cos(th) * dy
    return K.cx - K.fx * left / fwd, K.cy - K.fy * (Z - CAM_Z) / fwd


def mask_of(img, bgr, tol=40):
    return np.all(np.abs(img.astype(int) - np.array(bgr)) < tol, axis=2)


@pytest.mark.parametrize("cam", [(0.0, 0.0, 0.0), (-0.7, 0.4, -0.25), (0.5, -0.9, 0.45)])
def test_a_marker_at_known_world_coordinates_lands_on_the_expected_pixel(cam):
    # a 3 cm red plate on the wall x = 3, its centre at (y, z) = (0.3, 0.45)
    marker = solid("marker", 3.0 - 0.006, 0.3, RED, 0.03, shape="plate", width=0.03, z0=0.435,
                   theta=math.pi)
    w = world_from_dict(room(boxes=[marker]))
    img = render_view(w, cam, K, cam_z=CAM_Z)
    m = mask_of(img, RED)
    assert m.sum() > 4
    ys, xs = np.nonzero(m)
    u, v = project(K, cam, 3.0 - 0.012, 0.3, 0.45)  # the plate's front face is 12 mm off the wall
    assert xs.mean() == pytest.approx(u, abs=1.0)
    assert ys.mean() == pytest.approx(v, abs=1.0)
    # and its corners bound the red pixels to within a pixel
    u0, v0 = project(K, cam, 2.988, 0.315, 0.465)
    u1, v1 = project(K, cam, 2.988, 0.285, 0.435)
    assert xs.min() == pytest.approx(u0, abs=1.5) and xs.max() == pytest.approx(u1, abs=1.5)
    assert ys.min() == pytest.approx(v0, abs=1.5) and ys.max() == pytest.approx(v1, abs=1.5)


def test_nearest_surface_wins_and_short_objects_show_their_top():
    green, blue, yellow = (0, 200, 0), (255, 0, 0), (0, 220, 220)
    short = solid("short", 1.5, 0.0, green, 0.10, size=[0.3, 0.3], top_color=list(blue))
    tall = solid("tall", 2.0, 0.5, yellow, 1.0, size=[0.3, 0.3])
    w = world_from_dict(room(boxes=[short, tall]))
    cam = (0.0, 0.0, 0.0)
    img = render_view(w, cam, K, cam_z=CAM_Z)

    palette = {"green": green, "blue": blue, "yellow": yellow, "grey": GREY}

    def px(X, Y, Z):
        """Which palette colour (shading aside) the pixel showing world point (X, Y, Z) has."""
        u, v = project(K, cam, X, Y, Z)
        c = img[int(round(v)), int(round(u))].astype(float)
        for name, ref in palette.items():
            ref = np.array(ref, float)
            # hue, not brightness: a face seen at a grazing angle is darker (grey is absolute)
            scale = 1.0 if name == "grey" else ref.max() / max(c.max(), 1.0)
            if np.abs(c * scale - ref).max() < 30:
                return name
        return f"other {c.tolist()}"

    assert px(1.35, 0.0, 0.05) == "green"  # the front face of the short box
    assert px(1.5, 0.0, 0.10) == "blue"  # its top, seen from 9 cm above
    assert px(3.0, 0.0, 0.6) == "grey"  # the wall above and behind it
    assert px(1.85, 0.5, 0.6) == "yellow"  # the tall box in front of the wall
    assert px(3.0, 0.5, 0.6) == "yellow"  # … which hides the wall behind it
    # a pixel below the horizon that nothing covers is floor, not wall
    assert px(1.2, -0.5, 0.0).startswith("other")


def test_object_boxes_give_the_visible_box_and_fraction():
    bottle = {"name": "water_bottle#1", "class": "water_bottle", "shape": "cylinder", "x": 2.0, "y": 0.0,
              "radius": 0.1, "height": 0.3, "texture": "solid", "color": list(RED)}
    # a tall scenery box hides the bottle's left half (its +y side)
    blocker = solid("blocker", 1.0, 0.1, (0, 200, 0), 1.0, size=[0.1, 0.2])
    outlet = {"name": "power_outlet#1", "class": "power_outlet", "shape": "plate", "x": -2.994, "y": 0.0,
              "width": 0.12, "height": 0.12, "z0": 0.3}  # behind the camera
    w = world_from_dict(room(boxes=[blocker], objects=[bottle, outlet]))
    cam = (0.0, 0.0, 0.0)
    boxes = object_boxes(w, cam, K, cam_z=CAM_Z)
    assert [b["name"] for b in boxes] == ["water_bottle#1"]
    b = boxes[0]
    assert b["class"] == "water_bottle"
    assert b["visible_fraction"] == pytest.approx(0.5, abs=0.08)
    assert b["distance"] == pytest.approx(2.0)
    assert b["surface_distance"] == pytest.approx(1.9, abs=0.01)
    img = render_view(w, cam, K, cam_z=CAM_Z)
    # red at any shading (its rim is seen at a grazing angle, so darker)
    ys, xs = np.nonzero((img[..., 2] > 100) & (img[..., 1] < 60) & (img[..., 0] < 60))
    assert b["box"] == (xs.min(), ys.min(), xs.max(), ys.max())
    assert b["pixels"] == len(xs)


def test_rendering_is_deterministic_and_noise_is_seeded():
    w = load_world("testbed")
    a = render_view(w, (1.0, 1.5, 0.9), K, noise_std=3.0, seed=1)
    b = render_view(w, (1.0, 1.5, 0.9), K, noise_std=3.0, seed=1)
    c = render_view(w, (1.0, 1.5, 0.9), K, noise_std=3.0, seed=2)
    clean = render_view(w, (1.0, 1.5, 0.9), K)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.abs(a.astype(int) - clean).mean() == pytest.approx(3.0 * math.sqrt(2 / math.pi), rel=0.2)
    brighter = render_view(w, (1.0, 1.5, 0.9), K, brightness=1.2)
    assert brighter.mean() > clean.mean() * 1.1


@pytest.mark.parametrize("world", ["testbed", "house"])
def test_every_object_in_the_worlds_can_be_seen_whole_from_a_metre_away(world):
    w = load_world(world)
    classes = set()
    for o in w.objects:
        if o.cls is None:
            continue
        # stand 1 m out along the object's facing direction and look back at it
        for dist in (1.0, 0.8, 1.3):
            cam = (o.x + dist * math.cos(o.theta), o.y + dist * math.sin(o.theta), o.theta + math.pi)
            seen = {b["name"]: b for b in object_boxes(w, cam, K, cam_z=CAM_Z)}
            if o.name in seen and seen[o.name]["visible_fraction"] > 0.9:
                break
        else:
            pytest.fail(f"{o.name} in {world} is not visible from 0.8–1.3 m in front of it")
        classes.add(o.cls)
        x0, y0, x1, y1 = seen[o.name]["box"]
        assert (x1 - x0) > 10 and (y1 - y0) > 10
    assert classes == set(OBJECT_CLASSES)


def test_textures_are_deterministic_distinct_and_feature_rich():
    orb = cv2.ORB_create(1000)
    for kind in OBJECT_CLASSES:
        a, b, c = texture_for(kind, 1), texture_for(kind, 1), texture_for(kind, 2)
        assert a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        assert len(orb.detect(a, None)) >= 200, kind
    assert "wall" in TEXTURE_KINDS and "floor" in TEXTURE_KINDS
    with pytest.raises(ValueError, match="unknown texture kind"):
        texture_for("unicorn", 0)


def test_features_on_a_rendered_object_match_its_texture():
    # the perception pipeline localises objects by matching features against template images
    w = load_world("testbed")
    o = w.object("trash_can#1")
    cam = (o.x + 0.9 * math.cos(o.theta), o.y + 0.9 * math.sin(o.theta), o.theta + math.pi)
    img = render_view(w, cam, K, noise_std=2.0)
    (b,) = [b for b in object_boxes(w, cam, K) if b["name"] == o.name]
    x0, y0, x1, y1 = b["box"]
    crop = cv2.cvtColor(img[y0:y1 + 1, x0:x1 + 1], cv2.COLOR_BGR2GRAY)
    tex = cv2.cvtColor(np.ascontiguousarray(texture_for(o.texture, o.texture_seed)), cv2.COLOR_BGR2GRAY)
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(crop, None)
    k2, d2 = sift.detectAndCompute(tex, None)
    pairs = cv2.BFMatcher().knnMatch(d1, d2, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.75 * p[1].distance]
    assert len(good) >= 15


async def test_sim_camera_streams_frames_at_clock_rate_and_fails_on_request():
    cfg = load_config(env={}, overrides={"sim": {"world": "testbed"}, "camera": {"fps": 5.0}})
    clock = Clock(speed=2.0)
    sim = Simulation(cfg, clock)
    cam = sim.camera
    assert cam.name == "camera" and cam.intrinsics == K
    frames = []

    async def take():
        async for f in cam.frames():
            frames.append(f)

    # the daemon's lifecycle: start() first (it starts the render process, which takes a second or
    # two on a loaded machine; frames render in a thread meanwhile), close() at the end
    await cam.start()
    for _ in range(300):
        if cam.render_process_pid() is not None:
            break
        await asyncio.sleep(0.05)
    tasks = [asyncio.create_task(sim.run()), asyncio.create_task(take())]
    try:
        await clock.sleep(2.0)
        n_ok = len(frames)
        cam.fail(True)
        assert cam.health().state == "down"
        await clock.sleep(0.3)
        n_failed = len(frames)
        await clock.sleep(0.8)
        assert len(frames) == n_failed  # nothing while failed
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await cam.close()
    # 2 s of clock time at 5 fps: at most 10 (+1 for the first); a slow (loaded) renderer skips
    # frames rather than queueing them, so fewer is fine but never closer together than 1/fps
    assert 2 <= n_ok <= 11
    f = frames[0]
    assert f.image.shape == (480, 640, 3) and f.frame_id == "camera"
    stamps = [f.stamp for f in frames]
    # (a stamp is the physics time of the pose shown, which may lag the clock a little under load)
    assert all(b - a > 0.2 * 0.6 for a, b in zip(stamps, stamps[1:]))
    assert [f.seq for f in frames] == list(range(1, len(frames) + 1))
