"""Recognise → localise → range, on one frame. Synchronous: call it from a worker thread.

With ``threads=2`` a frame's work is spread over two cores where it does not depend on itself: the
frame's features are extracted while the recogniser runs (they do not depend on what it finds), and
of the classes it finds, all but the first are localised in the helper thread. That shortens a frame's
latency, not its CPU time, which grows a little: on a frame where nothing is recognised the features
were extracted for nothing.

Kept apart from the service so that ``bench/detect.py`` and the tests run the
exact code the daemon runs.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from robotd.messages import CameraIntrinsics, Detection, Pose2D, Scan
from robotd.perception.features import DEFAULT_FEATURES, FeatureExtractor
from robotd.perception.localiser import Localisation, Localiser, load_templates
from robotd.perception.ranging import Mounts, PoseHistory, range_box, scan_points_base
from robotd.perception.recogniser import Recogniser


@dataclass
class FrameResult:
    detections: list[Detection]
    probabilities: dict[str, float]
    present: list[tuple[str, float]]
    localisations: list[Localisation] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    class_maps: dict[str, np.ndarray] | None = None  # the recogniser's per-class logit maps, if it has them


class PerceptionPipeline:
    def __init__(self, model: str | Path, templates: str | Path, intrinsics: CameraIntrinsics,
                 mounts: Mounts | None = None, features: str = DEFAULT_FEATURES, ratio: float = 0.85,
                 min_inliers: int = 10, threads: int = 2) -> None:
        if threads not in (1, 2):
            raise ValueError(f"threads must be 1 or 2, not {threads}")
        self.recogniser = Recogniser(model)
        ext = FeatureExtractor(features)
        self.localiser = Localiser(load_templates(templates, ext), ext, ratio=ratio, min_inliers=min_inliers)
        self.intrinsics = intrinsics
        self.mounts = mounts or Mounts()
        # one helper thread with its own localiser (OpenCV's extractors are not shared across threads)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="perception-helper") if threads == 2 else None
        self._helper = self.localiser.twin() if threads == 2 else None

    def close(self) -> None:
        """Let the helper thread go (a frame still in flight finishes on its own)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)

    def process(self, image: np.ndarray, scan: Scan | None = None, frame_stamp: float | None = None,
                odom: PoseHistory | None = None, map_pose: Pose2D | None = None) -> FrameResult:
        """``map_pose``: base_link in map at the frame's time (None: no map positions)."""
        t0 = time.perf_counter()
        pool = self._pool
        # the frame's features, once for every class, meanwhile in the helper (it uses the main
        # localiser's extractor, which this thread does not touch until the result is in)
        feats_job = pool.submit(self.localiser.frame_features, image) if pool is not None else None
        try:
            probs, maps = self.recogniser.recognise(image)
        finally:
            feats = feats_job.result() if feats_job is not None else None  # never left running into the next frame
        present = [(c, p) for c, p in self.recogniser.present(probs) if c in self.localiser.templates]
        t1 = time.perf_counter()
        locs: list[tuple[Localisation, float]] = []
        if present:
            h, w = image.shape[:2]
            if feats is None:
                feats = self.localiser.frame_features(image)
            args = [(feats, cls, (w, h), image, maps.get(cls) if maps else None) for cls, _ in present]
            # the first class here, the others meanwhile in the helper (with its twin localiser)
            jobs: list[Future[list[Localisation]]] = []
            if pool is not None and self._helper is not None:
                jobs = [pool.submit(self._helper.localise, *a) for a in args[1:]]
            found = [self.localiser.localise(*args[0])]
            found += [j.result() for j in jobs] if jobs else [self.localiser.localise(*a) for a in args[1:]]
            for (_, p), fl in zip(present, found):
                locs.extend((loc, p) for loc in fl)
        t2 = time.perf_counter()
        points = scan_points_base(scan, self.mounts, frame_stamp, odom)[0] if (scan is not None and locs) else None
        dets = []
        for loc, p in locs:
            x0, _, x1, _ = loc.box
            bearing = self.intrinsics.bearing(0.5 * (x0 + x1))
            dist = mp = None
            if scan is not None:
                rr = range_box(loc.box, self.intrinsics, scan, self.mounts, points=points)
                if rr is not None:
                    dist = rr.distance
                    # bearing from base_link to the returns, not from the camera: the two differ up close
                    bearing = math.atan2(rr.point[1], rr.point[0])
                    if map_pose is not None:
                        # the lidar sees the near surface; the object's centre lies further along the ray
                        off = self.recogniser.info.centre_offset.get(loc.class_name, 0.0)
                        px, py = rr.point
                        mp = map_pose.transform_point(px + off * math.cos(bearing), py + off * math.sin(bearing))
            outline = tuple((float(x), float(y)) for x, y in loc.outline) if loc.outline is not None else None
            dets.append(Detection(loc.class_name, float(p), tuple(float(v) for v in loc.box), float(bearing),  # type: ignore[arg-type]
                                  dist, mp, outline))
        t3 = time.perf_counter()
        return FrameResult(dets, probs, present, [lp[0] for lp in locs],
                           {"recognise": t1 - t0, "localise": t2 - t1, "range": t3 - t2, "total": t3 - t0}, maps)


COLOURS = {"water_bottle": (255, 160, 0), "power_outlet": (0, 200, 255), "robot": (255, 0, 200), "trash_can": (0, 220, 0)}


def annotate(image: np.ndarray, detections: list[Detection] | tuple[Detection, ...], note: str | None = None) -> np.ndarray:
    """A copy of the frame with each box, class, score and distance drawn (as in the thesis's figures)."""
    out = image.copy()
    for d in detections:
        col = COLOURS.get(d.class_name, (0, 0, 255))
        x0, y0, x1, y1 = (int(round(v)) for v in d.box)
        if d.outline is not None:
            cv2.polylines(out, [np.array(d.outline, np.int32).reshape(-1, 1, 2)], True, col, 1, cv2.LINE_AA)
        cv2.rectangle(out, (x0, y0), (x1, y1), col, 2)
        label = f"{d.class_name} {d.score:.2f}" + (f" {d.distance:.2f} m" if d.distance is not None else "")
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        ty = max(th + 4, y0)
        cv2.rectangle(out, (x0, ty - th - 4), (x0 + tw + 4, ty), col, -1)
        cv2.putText(out, label, (x0 + 2, ty - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if note:
        cv2.putText(out, note, (8, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 255), 1, cv2.LINE_AA)
    return out
