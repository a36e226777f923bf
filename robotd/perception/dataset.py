"""``robotd dataset --sim --out DIR --n N``: a labelled recognition dataset rendered by the simulator.

Each sample is a random room (size, wall/floor textures, white-box distractors),
0–3 recognisable objects placed in it (several per image, now and then two of
one class), a random lighting level and sensor noise, and a camera pose aimed
near one of the objects (or anywhere). Images go into the thesis's layout — one
folder per class set (``background``, ``trash_can``, ``water_bottle+trash_can``)
— and ``labels.json`` keeps the exact truth per image: the scene, the robot
and camera poses, and per object its box, pixel count, visible fraction,
distances and bearing. An object that is only partly in view or tiny makes the
label ambiguous, so such a pose is re-drawn rather than labelled either way.

Sample i uses seed ``--seed + i``: a held-out set is just another seed range.
``--templates DIR`` renders the localiser's template views instead.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from robotd.messages import CameraIntrinsics, Pose2D

# The object geometry of the thesis's test-bed world (maps/testbed/world.toml).
CLASS_GEOMETRY: dict[str, dict[str, Any]] = {
    "trash_can": {"shape": "cylinder", "radius": 0.14, "height": 0.35, "top_color": [40, 40, 40]},
    "water_bottle": {"shape": "cylinder", "radius": 0.035, "height": 0.25, "top_color": [60, 60, 200]},
    "robot": {"shape": "box", "size": [0.2, 0.2], "height": 0.2, "top_color": [50, 50, 50]},
    "power_outlet": {"shape": "plate", "width": 0.12, "height": 0.12, "z0": 0.25, "top_color": [220, 220, 220]},
}
CLASSES = ("water_bottle", "power_outlet", "robot", "trash_can")

# a present object must be this visible, else the image's label would be a guess
MIN_VISIBLE = 0.5
MIN_BOX_H = 12
MIN_PIXELS = 80
# an object counts as absent when at most this much of it shows
MAX_ABSENT_PIXELS = 15


def default_intrinsics() -> CameraIntrinsics:
    return CameraIntrinsics.from_fov(640, 480, 62.2, 48.8)


def _free(p: tuple[float, float], taken: list[tuple[float, float, float]], r: float) -> bool:
    return all(math.hypot(p[0] - x, p[1] - y) > r + rr for x, y, rr in taken)


def random_world(rng: np.random.Generator, texture_variety: float = 0.0) -> dict[str, Any]:
    """A world dict (the maps/*.toml schema) with random room, distractors and objects."""
    W, D = float(rng.uniform(3.0, 6.0)), float(rng.uniform(3.0, 6.0))
    world: dict[str, Any] = {
        "name": "random",
        "light": {"brightness": 1.0},
        "floor": {"texture": "floor", "seed": int(rng.integers(0, 8)), "tile": float(rng.uniform(0.6, 1.2))},
        "walls": [{"points": [[0, 0], [W, 0], [W, D], [0, D]], "closed": True, "height": 2.5,
                   "texture": "wall", "seed": int(rng.integers(0, 8))}],
        "boxes": [], "objects": [],
    }
    taken: list[tuple[float, float, float]] = []
    for i in range(int(rng.integers(0, 4))):
        sx, sy = float(rng.uniform(0.3, 1.0)), float(rng.uniform(0.3, 0.8))
        r = 0.5 * math.hypot(sx, sy)
        for _ in range(20):
            p = (float(rng.uniform(r, W - r)), float(rng.uniform(r, D - r)))
            if _free(p, taken, r):
                taken.append((*p, r))
                world["boxes"].append({"name": f"box#{i + 1}", "x": p[0], "y": p[1], "theta": float(rng.uniform(0, math.pi)),
                                       "size": [sx, sy], "height": float(rng.uniform(0.4, 0.8)), "texture": "white_box",
                                       "seed": int(rng.integers(0, 10)), "top_color": [236, 236, 236]})
                break
    k = int(rng.choice([0, 1, 2, 3], p=[0.05, 0.40, 0.35, 0.20]))
    counts: dict[str, int] = {}
    for _ in range(k):
        cls = str(rng.choice(CLASSES))
        g = CLASS_GEOMETRY[cls]
        counts[cls] = counts.get(cls, 0) + 1
        # the simulator's objects (and the templates) use texture seed 1: one instance per class, as in the thesis
        seed = 1 if rng.random() >= texture_variety else int(rng.integers(2, 6))
        o: dict[str, Any] = {"name": f"{cls}#{counts[cls]}", "class": cls, "seed": seed, **{k2: v for k2, v in g.items()}}
        if g["shape"] == "plate":
            # on a wall, facing into the room
            side = int(rng.integers(0, 4))
            t = float(rng.uniform(0.3, 0.7))
            eps = 0.006
            x, y, th = [(t * W, eps, math.pi / 2), (W - eps, t * D, math.pi), (t * W, D - eps, -math.pi / 2), (eps, t * D, 0.0)][side]
            o.update({"x": x, "y": y, "theta": th, "z0": float(rng.uniform(0.18, 0.32))})
            world["objects"].append(o)
            continue
        r = g.get("radius", 0.15)
        near = [o2 for o2 in world["objects"] if o2["shape"] != "plate"]
        for _ in range(30):
            if near and rng.random() < 0.75:
                # group objects so that several share a view
                o2 = near[int(rng.integers(0, len(near)))]
                a, d = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.3, 1.0))
                p = (o2["x"] + d * math.cos(a), o2["y"] + d * math.sin(a))
                if not (r + 0.05 < p[0] < W - r - 0.05 and r + 0.05 < p[1] < D - r - 0.05):
                    continue
            else:
                p = (float(rng.uniform(r + 0.05, W - r - 0.05)), float(rng.uniform(r + 0.05, D - r - 0.05)))
            if _free(p, taken, r + 0.05):
                taken.append((*p, r))
                o.update({"x": p[0], "y": p[1], "theta": float(rng.uniform(-math.pi, math.pi))})
                world["objects"].append(o)
                break
    world["_taken"] = taken
    return world


def _camera_pose(rng: np.random.Generator, world: dict[str, Any], hfov: float) -> tuple[float, float, float]:
    W = world["walls"][0]["points"][2][0]
    D = world["walls"][0]["points"][2][1]
    taken = world["_taken"]
    objs = world["objects"]
    for _ in range(100):
        if objs and rng.random() < 0.85:
            o = dict(objs[int(rng.integers(0, len(objs)))])
            if len(objs) >= 2 and rng.random() < 0.5:
                # aim between two objects
                o2 = objs[int(rng.integers(0, len(objs)))]
                o["x"], o["y"] = 0.5 * (o["x"] + o2["x"]), 0.5 * (o["y"] + o2["y"])
            d = float(rng.uniform(0.35, 3.0))
            if o["shape"] == "plate":
                a = o["theta"] + float(rng.uniform(-1.0, 1.0))
            else:
                a = float(rng.uniform(-math.pi, math.pi))
            x, y = o["x"] + d * math.cos(a), o["y"] + d * math.sin(a)
            look = math.atan2(o["y"] - y, o["x"] - x) + float(rng.uniform(-0.3, 0.3)) * hfov
        else:
            x, y = float(rng.uniform(0.2, W - 0.2)), float(rng.uniform(0.2, D - 0.2))
            look = float(rng.uniform(-math.pi, math.pi))
        if 0.15 < x < W - 0.15 and 0.15 < y < D - 0.15 and _free((x, y), taken, 0.12):
            return x, y, look
    return W / 2, D / 2, float(rng.uniform(-math.pi, math.pi))


def camera_to_base(cam: tuple[float, float, float], camera_x: float = 0.07) -> Pose2D:
    """base_link pose of a robot whose camera (camera_x ahead of base_link) is at ``cam``."""
    x, y, th = cam
    return Pose2D(x - camera_x * math.cos(th), y - camera_x * math.sin(th), th)


def render_sample(seed: int, intr: CameraIntrinsics | None = None, cam_z: float = 0.19,
                  max_tries: int = 20) -> tuple[np.ndarray, dict[str, Any], Any]:
    """One unambiguous labelled image: (BGR image, label dict, the World)."""
    from drivers.sim.camera import object_boxes, render_view
    from drivers.sim.world import world_from_dict

    intr = intr or default_intrinsics()
    rng = np.random.default_rng(seed)
    hfov = 2 * math.atan(intr.width / 2 / intr.fx)
    for _ in range(max_tries):
        wd = random_world(rng)
        world = world_from_dict({k: v for k, v in wd.items() if not k.startswith("_")}, source=f"seed {seed}", people=False)
        for _ in range(5):
            cam = _camera_pose(rng, wd, hfov)
            boxes = object_boxes(world, cam, intr, cam_z)
            present, ambiguous = [], False
            for b in boxes:
                h = b["box"][3] - b["box"][1] + 1
                if b["visible_fraction"] >= MIN_VISIBLE and h >= MIN_BOX_H and b["pixels"] >= MIN_PIXELS:
                    present.append(b)
                elif b["pixels"] > MAX_ABSENT_PIXELS:
                    ambiguous = True
            if ambiguous:
                continue
            brightness = float(rng.uniform(0.6, 1.35))
            noise = float(rng.uniform(0.0, 5.0))
            try:
                img = render_view(world, cam, intr, cam_z, brightness=brightness, noise_std=noise, seed=seed)
            except IndexError as e:  # a renderer fault on this scene: draw another (deterministically)
                print(f"seed {seed}: render failed ({e}); drawing another scene", file=sys.stderr)
                break
            base = camera_to_base(cam)
            objs = []
            for b in present:
                o = world.object(b["name"])
                objs.append({**{k: (list(v) if isinstance(v, tuple) else v) for k, v in b.items()},
                             "centre": [o.x, o.y], "base_distance": math.hypot(o.x - base.x, o.y - base.y)})
            classes = sorted({b["class"] for b in present})
            label = {
                "seed": seed, "classes": classes, "folder": "+".join(classes) if classes else "background",
                "camera_pose": list(cam), "robot_pose": list(base.as_tuple()), "brightness": brightness, "noise": noise,
                "objects": objs, "world": {k: v for k, v in wd.items() if not k.startswith("_")},
            }
            return img, label, world
    raise RuntimeError(f"seed {seed}: no unambiguous view found in {max_tries} scenes")


def _write_one(args: tuple[int, str, int]) -> dict[str, Any]:
    seed, out, quality = args
    img, label, _ = render_sample(seed)
    rel = f"{label['folder']}/{seed:07d}.jpg"
    path = Path(out) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    label["file"] = rel
    return label


def render_templates(out: Path, views: int = 8, height_px: float = 240.0, cam_z: float = 0.19,
                     intr: CameraIntrinsics | None = None, views_per_turn: dict[str, int] | None = None) -> dict[str, int]:
    """Template images for the localiser: each class alone, seen from ``views`` directions around it.

    An object that looks the same after a quarter or half turn (the sim's robot is a cube with
    one texture on every face) gets its views spread over that turn only, at the same angular
    step: a repeated view would cost a full match per frame and localise nothing new.
    ``views_per_turn`` overrides ``views`` per class. Written as BGRA PNGs cropped to the object's
    box; alpha marks the object's own pixels, so the localiser takes no features from the background.
    """
    from drivers.sim.camera import _renderer
    from drivers.sim.world import world_from_dict

    # a 1280×960 camera with the Pi camera's field of view: templates with detail to spare
    intr = intr or CameraIntrinsics.from_fov(1280, 960, 62.2, 48.8)
    counts = {}
    for cls in CLASSES:
        g = CLASS_GEOMETRY[cls]
        cdir = out / cls
        cdir.mkdir(parents=True, exist_ok=True)
        for old in cdir.glob("*.png"):
            old.unlink()
        n = 0
        plate = g["shape"] == "plate"
        d = intr.fy * g["height"] / height_px  # distance at which the object is height_px tall

        def view(a: float) -> np.ndarray | None:
            o = {"name": f"{cls}#1", "class": cls, "seed": 1, **g, "x": 2.5, "y": 2.5, "theta": 0.0}
            if plate:
                o.update({"x": 2.5, "y": 0.006, "theta": math.pi / 2})
            world = world_from_dict({"name": "templates", "walls": [{"points": [[0, 0], [5, 0], [5, 5], [0, 5]], "closed": True,
                                                                        "height": 2.5, "texture": "wall", "seed": 1}],
                                     "objects": [o]}, people=False)
            x, y = o["x"] + d * math.cos(a), o["y"] + d * math.sin(a)
            cam = (x, y, math.atan2(o["y"] - y, o["x"] - x))
            img, own = _renderer(intr, cam_z).render(world, cam, with_owner=True)
            m = own == 0
            ys, xs = np.nonzero(m)
            if len(xs) < 100:
                return None
            x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
            return np.dstack([img[y0:y1, x0:x1], (m[y0:y1, x0:x1] * 255).astype(np.uint8)])

        if plate:
            n_views = 3
            angles = [math.pi / 2 + (vi - (n_views - 1) / 2) * 0.5 for vi in range(n_views)]
        else:
            n_views = (views_per_turn or {}).get(cls, views)
            turn = 2 * math.pi
            first = view(0.0)
            for frac in (4, 2):  # a quarter turn, else a half turn, that changes nothing
                other = view(2 * math.pi / frac)
                if first is not None and other is not None and first.shape == other.shape \
                        and float(np.abs(first.astype(np.int16) - other).mean()) < 1.0:
                    turn = 2 * math.pi / frac
                    break
            k = max(1, int(round(n_views * turn / (2 * math.pi)))) if cls not in (views_per_turn or {}) else n_views
            angles = [turn * vi / k for vi in range(k)]
        for vi, a in enumerate(angles):
            crop = view(a)
            if crop is None:
                continue
            cv2.imwrite(str(cdir / f"view{vi:02d}_d{int(d * 100):03d}.png"), crop)
            n += 1
        counts[cls] = n
    return counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="robotd dataset", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sim", action="store_true", help="render from the built-in simulator (the only source so far)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--n", type=int, default=1000, help="number of images")
    ap.add_argument("--seed", type=int, default=0, help="first sample seed (sample i uses seed + i)")
    ap.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    ap.add_argument("--quality", type=int, default=92, help="JPEG quality")
    ap.add_argument("--templates", action="store_true", help="render the localiser's template views into OUT instead")
    ap.add_argument("--views", type=int, default=12, help="template views per free-standing class (wall plates: 3)")
    a = ap.parse_args(argv)
    if not a.sim:
        print("robotd dataset: only --sim is supported (record real images into class folders by hand)", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    if a.templates:
        counts = render_templates(a.out, views=a.views)
        print(f"templates in {a.out}: " + ", ".join(f"{c} {n}" for c, n in counts.items()))
        return 0
    t0 = time.time()
    jobs = [(a.seed + i, str(a.out), a.quality) for i in range(a.n)]
    labels: list[dict[str, Any]] = []
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers) as ex:
            for i, lab in enumerate(ex.map(_write_one, jobs, chunksize=16)):
                labels.append(lab)
                if (i + 1) % 500 == 0:
                    print(f"{i + 1}/{a.n} images, {time.time() - t0:.0f} s", flush=True)
    else:
        labels = [_write_one(j) for j in jobs]
    intr = default_intrinsics()
    folders: dict[str, int] = {}
    for lab in labels:
        folders[lab["folder"]] = folders.get(lab["folder"], 0) + 1
    (a.out / "labels.json").write_text(json.dumps({
        "intrinsics": {"width": intr.width, "height": intr.height, "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy},
        "cam_z": 0.19, "seeds": [a.seed, a.seed + a.n - 1], "folders": folders, "images": labels,
    }))
    print(f"{a.n} images in {a.out} ({time.time() - t0:.0f} s): " + ", ".join(f"{k} {v}" for k, v in sorted(folders.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
