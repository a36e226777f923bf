"""The whole perception pipeline on a held-out rendered set, against the thesis's pipeline.

    .venv/bin/python bench/detect.py [--model models/default/model.onnx] [--n 300] [--seed 1000000] [--json OUT]

Scenes come from ``robotd.perception.dataset.render_sample`` with seeds from
``--seed`` on (training sets use seeds from 0: never these), each with a lidar
scan raycast by the simulator's lidar model from the same robot pose (noise
and drop-outs as in the sim profile). Printed:

- recogniser: per-class precision / recall / F1 at the model's thresholds, AP and mAP;
- localiser, given the true classes (so that it is judged on its own): box IoU
  and success (IoU ≥ 0.5) for objects at least 40 px tall, ours vs the
  thesis's min/max-of-top-10 box computed from our own matches;
- ranging: |distance − truth| for detections matched to an object (truth: the
  distance from base_link along the ray to the object's centre to its own surface);
- latency per frame, p50 / p95, for ours and for the thesis's pipeline
  re-created in the same run: MobileNetV2 1.0 at 224 px (random weights: the
  timing is the architecture's, its outputs are not used), ORB 1000 key-points
  + SIFT descriptors (SURF is not in PyPI OpenCV), FLANN kd-tree 5 trees / 50
  checks, scene features recomputed for every class, one database image per
  class, top-10 matches, min/max box. Both localise the classes truly present.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from robotd.messages import Pose2D, Scan  # noqa: E402
from robotd.perception.dataset import CLASS_GEOMETRY, default_intrinsics, render_sample  # noqa: E402
from robotd.perception.pipeline import PerceptionPipeline  # noqa: E402
from robotd.perception.ranging import Mounts  # noqa: E402
from robotd.perception.recogniser import Recogniser  # noqa: E402
from robotd.perception.train import average_precision, prf  # noqa: E402


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy
    return ix * iy / u if u > 0 else 0.0


def sim_scan(world, base: Pose2D, mounts: Mounts, rng: np.random.Generator, z: float = 0.172,
             noise: float = 0.005, dropout: float = 0.01) -> Scan:
    from drivers.sim.lidar import RANGE_MAX, RANGE_MIN, raycast

    c, s = math.cos(base.theta), math.sin(base.theta)
    lx = base.x + c * mounts.lidar_x - s * mounts.lidar_y
    ly = base.y + s * mounts.lidar_x + c * mounts.lidar_y
    ang = base.theta + mounts.lidar_yaw + np.radians(np.arange(360.0))
    r = raycast(world, np.full(360, lx), np.full(360, ly), ang, z, max_range=RANGE_MAX + 1)
    r = r + rng.normal(0, noise, 360)
    r = np.where(rng.random(360) < dropout, 0.0, r)
    r = np.where((r >= RANGE_MIN) & (r <= RANGE_MAX), r, 0.0).astype(np.float32)
    return Scan(0.0, r, 0.0, math.radians(1.0), RANGE_MIN, RANGE_MAX, 0.0, 0.2)


def surface_truth(world, name: str, base: Pose2D) -> float:
    """Horizontal distance from base_link to the object's own surface, along the ray to its centre
    (what a perfect lidar beam through the object's middle would read), at the object's mid-height."""
    from drivers.sim.lidar import raycast
    from drivers.sim.world import World

    o = world.object(name)
    alone = World("truth", [], [o], Pose2D())
    ang = math.atan2(o.y - base.y, o.x - base.x)
    r = raycast(alone, np.array([base.x]), np.array([base.y]), np.array([ang]), o.z0 + 0.5 * o.height)
    return float(r[0])


class ThesisPipeline:
    """The thesis's detector re-created (see the module docstring)."""

    def __init__(self, model_path: Path, templates: Path) -> None:
        self.recogniser = Recogniser(model_path)
        self.orb = cv2.ORB_create(nfeatures=1000)
        self.sift = cv2.SIFT_create()
        self.flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 5}, {"checks": 50})
        self.db: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for cdir in sorted(p for p in templates.iterdir() if p.is_dir()):
            first = sorted(cdir.glob("*.png"))[0]  # one database image per class, as in the thesis
            raw = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
            img = cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2GRAY)
            kp = self.orb.detect(img, None)
            kp, des = self.sift.compute(img, kp)
            self.db[cdir.name] = (np.array([k.pt for k in kp], np.float32), des)

    def process(self, image: np.ndarray, classes: list[str]) -> dict[str, tuple[float, float, float, float]]:
        self.recogniser.probabilities(image)  # the timing of MobileNetV2 1.0 at 224; outputs unused
        boxes = {}
        for c in classes:
            if c not in self.db:
                continue
            gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)  # recomputed per class, as in the thesis
            kp = self.orb.detect(gray, None)
            kp, des = self.sift.compute(gray, kp)
            dpts, ddes = self.db[c]
            if des is None or len(kp) < 2 or ddes is None:
                continue
            pairs = self.flann.knnMatch(ddes, des, k=2)
            good = sorted((p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.85 * p[1].distance), key=lambda m: m.distance)
            if len(good) < 10:
                continue
            top = good[:10]
            src = np.float32([dpts[m.queryIdx] for m in top])
            dst = np.float32([kp[m.trainIdx].pt for m in top])
            _, mask = cv2.findHomography(src, dst, cv2.RANSAC, 5.0)
            if mask is None:
                continue
            inl = dst[mask.ravel().astype(bool)]
            if len(inl) == 0:
                continue
            boxes[c] = (float(inl[:, 0].min()), float(inl[:, 1].min()), float(inl[:, 0].max()), float(inl[:, 1].max()))
        return boxes


def thesis_model(path: Path, classes: tuple[str, ...]) -> Path | None:
    if path.exists():
        return path
    try:
        import torch  # noqa: F401
    except ImportError:
        return None
    from robotd.perception.mobilenetv2 import MobileNetV2, export_onnx
    from robotd.perception.recogniser import ModelInfo

    info = ModelInfo(classes, (224, 224), (0.485, 0.456, 0.406), (0.229, 0.224, 0.225), {})
    path.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(MobileNetV2(len(classes), 1.0), str(path), (224, 224), info.to_metadata())
    return path


def pct(v, q) -> float:
    return float(np.percentile(np.asarray(v), q)) if len(v) else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "models/default/model.onnx")
    ap.add_argument("--templates", type=Path, default=None)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1_000_000)
    ap.add_argument("--min-height", type=int, default=40, help="localisation success is scored on objects at least this tall (px)")
    ap.add_argument("--thesis-model", type=Path, default=Path("/tmp/robotd-bench/thesis_mnv2_224.onnx"))
    ap.add_argument("--no-thesis", action="store_true")
    ap.add_argument("--thesis-every", type=int, default=3, help="run the (slow) thesis pipeline on every k-th frame")
    ap.add_argument("--threads", type=int, default=2, choices=(1, 2),
                    help="our pipeline's threads (perception.threads; 2: features beside the recogniser, classes split)")
    ap.add_argument("--no-one-thread", action="store_true", help="with --threads 2, do not also time the one-thread pipeline")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)  # the daemon's worker is one thread; both pipelines are timed alike
    templates = a.templates or a.model.parent / "templates"
    intr = default_intrinsics()
    mounts = Mounts()
    ours = PerceptionPipeline(a.model, templates, intr, mounts, threads=a.threads)
    # the same pipeline on one thread, timed on the same frames: what the second core buys
    ours1 = PerceptionPipeline(a.model, templates, intr, mounts, threads=1) if a.threads == 2 and not a.no_one_thread else None
    lat_one: list[float] = []
    lat_one2: list[float] = []
    cpu_one: list[float] = []
    classes = ours.recogniser.classes
    thesis = None
    if not a.no_thesis:
        tm = thesis_model(a.thesis_model, classes)
        thesis = ThesisPipeline(tm, templates) if tm else None
        if thesis is None:
            print("thesis pipeline skipped: needs torch (pip install 'robotd[train]') to build its MobileNetV2 1.0", file=sys.stderr)
    rng = np.random.default_rng(a.seed)
    probs_all, labels_all = [], []
    loc_rows = []  # (class, height, iou ours, iou thesis-box-from-our-matches, iou thesis pipeline, method)
    range_err = []
    lat_ours, lat_thesis, lat_ours2, lat_thesis2 = [], [], [], []
    cpu_ours: list[float] = []
    cpu_ours2: list[float] = []
    pairs2: list[tuple[float, float]] = []  # (ours, thesis) on the same frames with ≥ 2 objects
    stage = {"recognise": [], "localise": [], "range": []}
    end_to_end = {"objects": 0, "detected": 0}
    for i in range(a.n):
        img, label, world = render_sample(a.seed + i, intr)
        base = Pose2D(*label["robot_pose"])
        scan = sim_scan(world, base, mounts, rng)
        truth_classes = set(label["classes"])
        # --- ours, end to end (recognise → localise → range), timed
        t0, c0 = time.perf_counter(), time.process_time()
        res = ours.process(img, scan, None, None, Pose2D())
        dt = time.perf_counter() - t0
        lat_ours.append(dt)
        # CPU time of this process: on a loaded machine closer to what an idle one would take
        cpu_ours.append(time.process_time() - c0)
        if len(label["objects"]) >= 2:
            cpu_ours2.append(cpu_ours[-1])
        if ours1 is not None:
            t0, c0 = time.perf_counter(), time.process_time()
            ours1.process(img, scan, None, None, Pose2D())
            lat_one.append(time.perf_counter() - t0)
            cpu_one.append(time.process_time() - c0)
            if len(label["objects"]) >= 2:
                lat_one2.append(lat_one[-1])
        for k in stage:
            stage[k].append(res.timings[k])
        if len(label["objects"]) >= 2:
            lat_ours2.append(dt)
        probs_all.append([res.probabilities[c] for c in classes])
        labels_all.append([(c in truth_classes) if c != "background" else not truth_classes for c in classes])
        for o in label["objects"]:
            end_to_end["objects"] += 1
            cand = [d for d in res.detections if d.class_name == o["class"]]
            best = max(cand, key=lambda d: iou(d.box, o["box"]), default=None)
            if best is not None and iou(best.box, o["box"]) >= 0.5:
                end_to_end["detected"] += 1
                if best.distance is not None:
                    range_err.append((o["class"], best.distance - surface_truth(world, o["name"], base)))
        # --- the localiser alone, given the true classes
        h, w = img.shape[:2]
        feats = ours.localiser.frame_features(img)
        tboxes = {}
        if thesis is not None and i % a.thesis_every == 0:
            t0 = time.perf_counter()
            tboxes = thesis.process(img, sorted(truth_classes))
            dt = time.perf_counter() - t0
            lat_thesis.append(dt)
            if len(label["objects"]) >= 2:
                lat_thesis2.append(dt)
                pairs2.append((lat_ours[-1], dt))
        for c in sorted(truth_classes):
            found = ours.localiser.localise(feats, c, (w, h), img, res.class_maps.get(c) if res.class_maps else None)
            for o in (o for o in label["objects"] if o["class"] == c):
                b = o["box"]
                best = max(found, key=lambda f: iou(f.box, b), default=None)
                loc_rows.append((c, b[3] - b[1] + 1, iou(best.box, b) if best else 0.0,
                                 max((iou(f.thesis_box, b) for f in found if f.thesis_box), default=0.0),
                                 (iou(tboxes[c], b) if c in tboxes else 0.0) if i % a.thesis_every == 0 else None,
                                 best.method if best else "none"))
        if (i + 1) % 50 == 0:
            print(f"{i + 1}/{a.n} frames", file=sys.stderr, flush=True)

    P, Y = np.array(probs_all), np.array(labels_all, bool)
    print(f"held-out renders: {a.n} frames (seeds {a.seed}..{a.seed + a.n - 1}), 640×480, loaded shared 2-core machine")
    print("\nRecogniser (model thresholds)")
    print(f"{'class':<14}{'thr':>6}{'P':>8}{'R':>8}{'F1':>8}{'AP':>8}{'n':>6}")
    rec = {}
    aps = []
    for k, c in enumerate(classes):
        th = ours.recogniser.info.threshold(c)
        p, r, f = prf(P[:, k] >= th, Y[:, k])
        apv = average_precision(P[:, k], Y[:, k].astype(float))
        rec[c] = {"threshold": th, "precision": p, "recall": r, "f1": f, "ap": apv, "support": int(Y[:, k].sum())}
        if not math.isnan(apv):
            aps.append(apv)
        print(f"{c:<14}{th:>6.2f}{p:>8.3f}{r:>8.3f}{f:>8.3f}{apv:>8.3f}{int(Y[:, k].sum()):>6}")
    m_ap = float(np.mean(aps))
    print(f"mAP {m_ap:.4f}")

    L = loc_rows
    big = [r for r in L if r[1] >= a.min_height]
    print(f"\nLocaliser given the true classes: {len(L)} objects, {len(big)} at least {a.min_height} px tall")
    print(f"{'class':<14}{'n':>5}{'ours succ':>11}{'med IoU':>9}{'top10 box':>11}{'thesis pipe':>13}")
    loc = {}
    for c in [*sorted({r[0] for r in big}), "all"]:
        rows = [r for r in big if c in ("all", r[0])]
        if not rows:
            continue
        s_ours = float(np.mean([r[2] >= 0.5 for r in rows]))
        s_t10 = float(np.mean([r[3] >= 0.5 for r in rows]))
        th_rows = [r[4] for r in rows if r[4] is not None]
        s_th = float(np.mean([v >= 0.5 for v in th_rows])) if thesis and th_rows else float("nan")
        med = float(np.median([r[2] for r in rows]))
        loc[c] = {"n": len(rows), "success": s_ours, "median_iou": med, "top10_box_success": s_t10, "thesis_pipeline_success": s_th}
        print(f"{c:<14}{len(rows):>5}{s_ours:>11.3f}{med:>9.3f}{s_t10:>11.3f}{s_th:>13.3f}")
    methods = {m: sum(1 for r in big if r[5] == m) for m in {r[5] for r in big}}
    print(f"box source (objects ≥ {a.min_height} px): {methods}")
    bins = {}
    for lo, hi in [(a.min_height, 80), (80, 150), (150, 10_000)]:
        rows = [r for r in big if lo <= r[1] < hi]
        if rows:
            bins[f"{lo}-{hi}"] = {"n": len(rows), "success": float(np.mean([r[2] >= 0.5 for r in rows]))}
    print("by height: " + ", ".join(f"{k} px: {v['success']:.3f} (n={v['n']})" for k, v in bins.items()))

    errs = np.array([e for _, e in range_err])
    print(f"\nRanging: {len(errs)} detections with a lidar distance (of {end_to_end['detected']} detected / {end_to_end['objects']} objects end to end)")
    rng_out = {}
    if len(errs):
        rng_out = {"n": len(errs), "median_abs_m": float(np.median(np.abs(errs))), "p90_abs_m": pct(np.abs(errs), 90),
                   "bias_m": float(np.median(errs)), "within_5cm": float(np.mean(np.abs(errs) <= 0.05))}
        print(f"median |error| {rng_out['median_abs_m'] * 100:.1f} cm, p90 {rng_out['p90_abs_m'] * 100:.1f} cm, "
              f"median signed {rng_out['bias_m'] * 100:+.1f} cm, within 5 cm {rng_out['within_5cm']:.3f}")
        for c in sorted({c for c, _ in range_err}):
            e = np.array([x for cc, x in range_err if cc == c])
            print(f"  {c:<14} n={len(e):4d} median |error| {np.median(np.abs(e)) * 100:.1f} cm")
            rng_out[c] = float(np.median(np.abs(e)))

    ms = lambda v: (pct(v, 50) * 1e3, pct(v, 95) * 1e3)  # noqa: E731
    print("\nLatency per 640×480 frame (ms, p50 / p95)")
    o50, o95 = ms(lat_ours)
    o250, o295 = ms(lat_ours2)
    print(f"ours   all frames {o50:6.1f} / {o95:6.1f}   frames with ≥ 2 objects {o250:6.1f} / {o295:6.1f}  (n={len(lat_ours2)}, {a.threads} thread{'s' if a.threads > 1 else ''})")
    print("       stages p50: " + ", ".join(f"{k} {pct(v, 50) * 1e3:.1f}" for k, v in stage.items()))
    c50, c95 = ms(cpu_ours)
    c250, c295 = ms(cpu_ours2)
    print(f"ours CPU time  all frames {c50:6.1f} / {c95:6.1f}   frames with ≥ 2 objects {c250:6.1f} / {c295:6.1f}")
    lat = {"ours": {"p50": o50, "p95": o95, "two_objects_p50": o250, "two_objects_p95": o295,
                    "cpu_p50": c50, "cpu_p95": c95, "cpu_two_objects_p50": c250, "cpu_two_objects_p95": c295,
                    "stages_p50": {k: pct(v, 50) * 1e3 for k, v in stage.items()}, "threads": a.threads}}
    if lat_one:
        n50, n95 = ms(lat_one)
        n250, n295 = ms(lat_one2)
        u50, _ = ms(cpu_one)
        print(f"ours, one thread, same frames: all {n50:6.1f} / {n95:6.1f}   ≥ 2 objects {n250:6.1f} / {n295:6.1f}   CPU p50 {u50:.1f}")
        lat["ours_one_thread"] = {"p50": n50, "p95": n95, "two_objects_p50": n250, "two_objects_p95": n295, "cpu_p50": u50}
    if thesis is not None:
        t50, t95 = ms(lat_thesis)
        t250, t295 = ms(lat_thesis2)
        print(f"thesis all frames {t50:6.1f} / {t95:6.1f}   frames with ≥ 2 objects {t250:6.1f} / {t295:6.1f}")
        po = pct([p[0] for p in pairs2], 50)
        pt = pct([p[1] for p in pairs2], 50)
        print(f"speed-up on the same {len(pairs2)} frames with ≥ 2 objects (p50 / p50): {pt / po:.2f}×")
        lat["thesis"] = {"p50": t50, "p95": t95, "two_objects_p50": t250, "two_objects_p95": t295}
        lat["speedup_two_objects_p50"] = pt / po
    if a.json:
        a.json.write_text(json.dumps({"n": a.n, "seed": a.seed, "recogniser": rec, "mAP": m_ap, "localiser": loc,
                                      "localiser_by_height": bins, "box_source": methods, "ranging": rng_out,
                                      "end_to_end": end_to_end, "latency_ms": lat}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
