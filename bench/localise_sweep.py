"""The localiser alone, on the held-out renders of ``bench/detect.py``, for several settings.

    .venv/bin/python bench/localise_sweep.py [--n 300] [--seed 1000000] [--templates DIR] "" "template_features=400" "local_tries=3" …

Each positional argument is a set of ``Localiser.from_folder`` keyword arguments ("" = the
defaults). Given the true classes (as in ``bench/detect.py``), it prints the success (IoU ≥ 0.5)
for objects at least 40 px tall, by class and height, and the CPU time per frame (features +
every true class localised, given the recogniser's class maps of ``--model`` as hints, which are
computed outside the timing because recognition makes them anyway; process time, which a loaded
machine disturbs far less than wall time). The settings take turns frame by frame, so a load that
changes during the run weighs on all of them alike. The renders are cached under /tmp/robotd-bench so
that settings are compared on identical frames.
"""

from __future__ import annotations

import argparse
import logging
import pickle
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from robotd.perception.dataset import default_intrinsics, render_sample  # noqa: E402
from robotd.perception.localiser import Localiser  # noqa: E402
from robotd.perception.pipeline import PerceptionPipeline  # noqa: E402
from robotd.perception.recogniser import Recogniser  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from detect import iou  # noqa: E402


def frames(n: int, seed: int) -> list:
    cache = Path(f"/tmp/robotd-bench/frames_{seed}_{n}.pkl")
    if cache.exists():
        return pickle.loads(cache.read_bytes())
    intr = default_intrinsics()
    out = [render_sample(seed + i, intr)[:2] for i in range(n)]
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_bytes(pickle.dumps(out))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("settings", nargs="*", default=[""])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1_000_000)
    ap.add_argument("--templates", type=Path, default=ROOT / "models/default/templates")
    ap.add_argument("--min-height", type=int, default=40)
    ap.add_argument("--model", type=Path, default=ROOT / "models/default/model.onnx",
                    help="its class maps are the localiser's hints (none if it has no class_maps output)")
    ap.add_argument("--pipeline", action="store_true",
                    help="time and score the whole pipeline instead (recognise, then localise the classes it "
                         "found, as the daemon does; no scan, so no ranging): each setting's localiser in a "
                         "PerceptionPipeline of its own, success = a box of the true class with IoU >= 0.5")
    ap.add_argument("--misses", action="store_true",
                    help="list the first setting's misses (objects at least --min-height tall): seed, class, height, "
                         "whether the box touches the frame edge, the best IoU and box found")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    logging.disable(logging.WARNING)
    data = [(a.seed + k, f) for k, f in enumerate(frames(a.n, a.seed)) if f[1]["objects"]]
    seeds, data = [d[0] for d in data], [d[1] for d in data]
    rec = Recogniser(a.model)
    maps = [rec.recognise(img)[1] or {} for img, _ in data]
    settings = a.settings or [""]
    locs = [Localiser.from_folder(a.templates, **{k: eval(v, {}) for k, v in (p.split("=", 1) for p in st.split(",") if p)})  # noqa: S307
            for st in settings]
    pipes = []
    if a.pipeline:
        for loc in locs:
            # one thread: the setting's localiser does all the work (a helper thread would localise with a
            # twin of the default one), and CPU time is what is compared
            pipe = PerceptionPipeline(a.model, a.templates, default_intrinsics(), threads=1)
            pipe.localiser = loc
            pipes.append(pipe)
    rows: list[list] = [[] for _ in settings]
    cpu: list[list[float]] = [[] for _ in settings]
    cpu2: list[list[float]] = [[] for _ in settings]
    for i, ((img, label), hints) in enumerate(zip(data, maps)):
        h, w = img.shape[:2]
        # every setting on this frame before the next frame, in a rotating order: the machine's load
        # drifts over a run, and this way it disturbs all settings alike
        for j in np.roll(np.arange(len(settings)), i):
            loc = locs[j]
            cv2.setRNGSeed(i)  # the same RANSAC draws for every setting, whatever the order
            c0 = time.process_time()
            if pipes:
                res = pipes[j].process(img)
                found = {c: [x for x in res.localisations if x.class_name == c] for c in set(label["classes"])}
            else:
                feats = loc.frame_features(img)
                found = {c: loc.localise(feats, c, (w, h), img, hints.get(c)) for c in sorted(set(label["classes"]))}
            dt = time.process_time() - c0
            cpu[j].append(dt)
            if len(label["objects"]) >= 2:
                cpu2[j].append(dt)
            for o in label["objects"]:
                b = o["box"]
                best = max(found[o["class"]], key=lambda x: iou(x.box, b), default=None)
                rows[j].append((o["class"], b[3] - b[1] + 1, iou(best.box, b) if best else 0.0, seeds[i], b,
                                best.box if best else None, w, h))
    succ = lambda rs: float(np.mean([r[2] >= 0.5 for r in rs])) if rs else float("nan")  # noqa: E731
    for setting, rs, c1, c2 in zip(settings, rows, cpu, cpu2):
        big = [r for r in rs if r[1] >= a.min_height]
        per = ", ".join(f"{c} {succ([r for r in big if r[0] == c]):.3f}" for c in sorted({r[0] for r in big}))
        hb = ", ".join(f"{lo}-{hi} px {succ([r for r in big if lo <= r[1] < hi]):.3f}"
                       for lo, hi in [(a.min_height, 80), (80, 150), (150, 10_000)])
        print(f"[{setting or 'defaults'}] success {succ(big):.3f} (n={len(big)}; {per}; {hb}) | CPU ms p50 "
              f"{np.median(c1) * 1e3:.1f}, p95 {np.percentile(c1, 95) * 1e3:.1f}, frames with >= 2 objects p50 "
              f"{np.median(c2) * 1e3:.1f}, mean {np.mean(c2) * 1e3:.1f}; mean per frame vs the first setting "
              f"{(np.mean(c1) - np.mean(cpu[0])) * 1e3:+.1f} ms (>= 2 objects {(np.mean(c2) - np.mean(cpu2[0])) * 1e3:+.1f})",
              flush=True)
    if a.misses:
        for c, hh, v, seed, b, got, w, h in rows[0]:
            if hh >= a.min_height and v < 0.5:
                edge = b[0] <= 1 or b[1] <= 1 or b[2] >= w - 2 or b[3] >= h - 2
                print(f"miss: seed {seed} {c:<13} {hh:4.0f} px{' at the frame edge' if edge else ''}: IoU {v:.2f}, truth "
                      f"{[round(x) for x in b]}, best {[round(x) for x in got] if got is not None else 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
