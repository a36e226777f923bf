"""Where in the frame: local features matched against per-class template images.

The thesis (4.2.2) matched the scene against one database image per class,
recomputing the scene's features for every class, and boxed the object with the
min/max of the top-10 matches. Here:

- the frame's features are extracted once and reused for every class;
- each class may have several template views; each is matched with Lowe's
  ratio test (frame → template, so that two instances of the object in the frame
  do not spoil each other's ratio) and a RANSAC homography;
- a homography must pass sanity checks (enough inliers, a convex projected
  outline, a plausible area and aspect) before its outline is trusted;
- the box is the projected template outline when the homography is sane, else
  the thesis's box (min/max of the top-10 inliers ± 10 px) when there are still
  enough inliers; ``bench/detect.py`` measures both against the truth;
- several instances of a class are found by removing an instance's matches
  (and every frame feature inside its outline) and searching again; a small
  further instance, with too few whole-frame matches, by an upscaled window
  where the matches left hint at one (``Localiser._evidence``).
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from robotd.perception.features import DEFAULT_FEATURES, FeatureExtractor, FeatureSet, faiss

log = logging.getLogger(__name__)

# ORB key-points kept per template view. Brute-force matching (frame × template features) is most
# of the localiser's time; on 300 held-out renders 400 per view localised exactly as well as 1000
# (success 0.687 either way) at 0.6× the CPU time; 300 lost 1 point; keeping the strongest per
# grid cell instead of ORB's own per-pyramid-level choice lost 6 points (docs/benchmarks.md)
TEMPLATE_FEATURES = 400

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm")


class TemplateError(Exception):
    """A template folder or image that cannot be used; the message names the file."""


@dataclass
class Template:
    class_name: str
    path: str
    size: tuple[int, int]  # width, height (px)
    features: FeatureSet

    @property
    def outline(self) -> np.ndarray:
        w, h = self.size
        return np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])


@dataclass
class Localisation:
    class_name: str
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 px
    outline: np.ndarray | None  # (4, 2) projected template corners, None for a thesis box
    inliers: int
    template: str
    method: str  # "outline" (template projected by a homography) or "similarity" (by a 4-DOF fit)
    thesis_box: tuple[float, float, float, float] | None = None
    homography: np.ndarray | None = field(default=None, repr=False)
    coverage: float = 1.0  # fraction of the template's box spanned by the inliers' bounding box


def load_templates(folder: str | Path, extractor: FeatureExtractor, min_features: int = 20,
                   n_features: int = TEMPLATE_FEATURES) -> dict[str, list[Template]]:
    """Load ``folder/<class>/*.png`` → {class: [Template, …]}.

    A template may carry an alpha channel marking the object's pixels (the
    outline is still the image rectangle, which is the object's box).

    Raises ``TemplateError`` naming the folder or file when nothing usable is
    found or an image cannot be decoded; a template with fewer than
    ``min_features`` features is kept with a warning (it will rarely localise).
    """
    root = Path(folder)
    tmpl_ext = extractor.for_templates(n_features)
    if not root.is_dir():
        raise TemplateError(f"template folder {root} does not exist")
    out: dict[str, list[Template]] = {}
    for cdir in sorted(p for p in root.iterdir() if p.is_dir()):
        for img_path in sorted(p for p in cdir.iterdir() if p.suffix.lower() in IMAGE_EXTS):
            raw = cv2.imread(str(img_path), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise TemplateError(f"template {img_path} cannot be read as an image (corrupt or not an image)")
            mask = None
            if raw.ndim == 3 and raw.shape[2] == 4:
                # alpha marks the object's own pixels: no features from whatever was behind it
                mask = cv2.erode((raw[..., 3] > 127).astype(np.uint8) * 255, np.ones((3, 3), np.uint8))
                img = cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2GRAY)
            elif raw.ndim == 3:
                img = cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2GRAY)
            else:
                img = raw
            if img.dtype != np.uint8:
                raise TemplateError(f"template {img_path} is not an 8-bit image")
            # ORB finds no key-points within ~31 px of the border: pad so a narrow object (a bottle)
            # keeps features right to its edges; the mask keeps them on the object
            pad = 32
            if mask is None:
                mask = np.full(img.shape, 255, np.uint8)
            padded = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
            pmask = cv2.copyMakeBorder(mask, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
            feats = tmpl_ext.extract(padded, pmask)
            feats.points -= pad
            if len(feats) < min_features:
                log.warning("template %s has only %d features (< %d); it will rarely localise", img_path, len(feats), min_features)
                if len(feats) < 4:
                    continue
            out.setdefault(cdir.name, []).append(Template(cdir.name, str(img_path), (img.shape[1], img.shape[0]), feats))
    if not out:
        raise TemplateError(f"template folder {root} holds no usable <class>/<image> templates")
    return out


def thesis_box(points: np.ndarray, image_size: tuple[int, int], pad: float = 10.0) -> tuple[float, float, float, float]:
    w, h = image_size
    x0, y0 = points.min(axis=0) - pad
    x1, y1 = points.max(axis=0) + pad
    return (float(max(0, x0)), float(max(0, y0)), float(min(w - 1, x1)), float(min(h - 1, y1)))


def outline_is_plausible(outline: np.ndarray, template_size: tuple[int, int], image_size: tuple[int, int],
                         min_area: float = 150.0, max_aspect_change: float = 3.0) -> bool:
    """Convex, not degenerate, not larger than the frame, aspect within a factor of the template's."""
    poly = outline.reshape(-1, 1, 2).astype(np.float32)
    if not np.all(np.isfinite(poly)) or not cv2.isContourConvex(poly):
        return False
    area = abs(cv2.contourArea(poly))
    w, h = image_size
    if area < min_area or area > 1.5 * w * h:
        return False
    # sides: a homography that folds or stretches wildly is a wrong one
    sides = np.linalg.norm(outline - np.roll(outline, -1, axis=0), axis=1)
    if sides.min() < 4:
        return False
    width = 0.5 * (sides[0] + sides[2])
    height = 0.5 * (sides[1] + sides[3])
    tw, th = template_size
    change = (width / height) / (tw / th)
    if not (1.0 / max_aspect_change <= change <= max_aspect_change):
        return False
    # opposite sides of a near-planar view should not differ by more than ~3×
    if max(sides[0], sides[2]) > 3 * min(sides[0], sides[2]) or max(sides[1], sides[3]) > 3 * min(sides[1], sides[3]):
        return False
    # the outline must at least overlap the frame
    x0, y0 = outline.min(axis=0)
    x1, y1 = outline.max(axis=0)
    return x1 > 0 and y1 > 0 and x0 < w and y0 < h


class Localiser:
    """Localise recognised classes in a frame. One instance per worker thread."""

    def __init__(self, templates: dict[str, list[Template]], extractor: FeatureExtractor | None = None,
                 ratio: float = 0.85, min_inliers: int = 10, max_instances: int = 3,
                 ransac_px: float = 4.0, model: str = "auto", min_similarity_inliers: int = 6,
                 max_rotation_deg: float = 30.0, homography_margin: float = 1.3, max_views_fit: int = 8,
                 preselect_views: int = 5, local_pass: bool = True, local_scale: float = 3.0,
                 local_window: int = 160, local_features: int = 300, local_tries: int = 5,
                 similarity_spread: float = 0.10, min_inlier_density: float = 0.03,
                 local_more_tries: int = 1, local_more_min: int = 3, homography_views: int = 3,
                 hint_weight: float = 0.5, upright_box: bool = True,
                 local_more_scale: float = 2.0, local_more_features: int = 150, local_more_evidence: int = 3,
                 coverage_margin: float = 0.25, scale_check: float = 1.35) -> None:
        """``local_*``: the second, local pass for a class the whole frame did not localise: up to
        ``local_tries`` windows of ``local_window`` px where its matches cluster, each upscaled
        ``local_scale``× with ``local_features`` key-points (measured on 300 held-out renders: success
        0.687 → 0.831 for objects ≥ 40 px, 40–80 px tall 0.36 → 0.73, p50 CPU time +5 ms).

        ``similarity_spread``: the 4-DOF fit's inliers must span this fraction of the template's width
        and height (0.15 rejected the only good fit of 9 of the 41 objects still missed; 0.10: success
        0.831 → 0.840).

        ``min_inlier_density``: a fit needs at least this many inliers per √(box area in px²): on the
        300 held-out renders wrong fits (a frame-sized box on 7 inliers) sat at 0.011–0.048 and 99 % of
        right ones above 0.034; 0.02 rejects the worst and lets another view or the local pass win
        (success 0.872 → 0.885, no class worse; 0.03 then cost large trash cans). With the class-map
        hints and 5 preselected views, 0.03: 0.905 → 0.909 on the first held-out set, 0.897 → 0.901 on
        the second.

        ``preselect_views``: rank a class's views on every 4th frame feature, then match the whole
        frame against the best this many only (0: every view in full). Whole-frame matching is most
        of the localiser's time (12 views × 0.6 ms for a bottle): 5 of 12 cut the CPU time p50 of
        frames with ≥ 2 objects by ~4 ms (24.7 → 20.9 ms, set 1) for success 0.905 → 0.905 and
        0.901 → 0.897 (set 2).

        ``local_more_tries``: windows the local pass also tries, away from the instances found, when
        the whole frame found some (a second small bottle), each only where ``_evidence`` finds at least
        ``local_more_evidence`` whole-frame matches of one view, outside the instances found, with an
        upright pair among them (0: no gate); the window is upscaled ``local_more_scale``× with
        ``local_more_features`` key-points. Same-run A/Bs on the two held-out sets of 300 renders
        (``bench/localise_sweep.py``, CPU time on the loaded 2-core machine, frames with ≥ 2 objects):
        off 0.909 / 0.901; ungated (3×, 300 key-points) 0.930 / 0.909 for +10.7 / +13.4 ms p50; gated,
        2×, 150 key-points 0.926 / 0.909 for +2.8 / +0.5 ms p50 (+1.2 / +1.2 ms mean of the per-frame
        times). The gate skips about 3 in 4 windows; 2× and 150 key-points lose nothing against 3× and
        300 (gated: 0.926 / 0.909 either way). docs/benchmarks.md has the runs.

        ``homography_views``: with ``model="auto"``, only the views with the most matches (this many per
        instance) also get a homography fit; the rest get the 4-DOF fit alone. The homography wins for
        1 box in 7, nearly always on a well-matched view: 3 localised as well as all 8 with 40 % fewer
        homography fits (2: large trash cans lost). 0: every fitted view.

        ``hint_weight`` k: with the recogniser's class map as ``localise``'s ``hint``, the local pass ranks
        its windows by match density × e^(k·(logit − max logit)) instead of density alone: the densest
        clusters of chance matches sit on posters, the small objects it is for sit elsewhere (300
        held-out renders: success 0.889 → 0.905, second set 0.885 → 0.893, CPU unchanged; k = 1 / 2:
        0.901 / 0.889). 0: density alone. Tried and dropped: ranking windows by where the matches put the
        template's centre (size ratio × offset; 0.889 → 0.852), and matching a window against only the
        4 views with the most whole-frame matches in it (0.905 → 0.877).

        ``upright_box``: the 4-DOF fit's box drops its fitted rotation (a level camera sees upright
        objects; a few noisy inliers on a narrow bottle read several degrees, whose rotated outline's
        box is too wide): success 0.893 → 0.901 on the second set, 0.905 either way on the first.

        ``coverage_margin``: between views whose fits have inliers within this fraction of each other, the
        fit whose inliers span more of its template wins (``_better``): robots seen across a corner were
        boxed by the mirror view, one face plus the other face extrapolated into the background (IoU
        0.43–0.48). Same-run A/B: 0.926 → 0.930 and 0.909 → 0.914 (3 robots right, 1 occluded robot
        wrong, a tie of 8 and 8 inliers); 0.15 and 0.35 the same; CPU unchanged. 0: inliers alone.

        ``scale_check``: a 4-DOF fit whose scale is more than this factor below the scale its inliers'
        key-points were found at (their median frame/template key-point size ratio: a key-point's size is
        its pyramid level's) takes the key-points' scale, about the inliers' centre. A small bottle's few
        inliers, all on its repeating label, can agree on a scale ~1.5× too small (matches between levels
        apart; boxes with IoU 0.47–0.49). Not the other way round: a close-up larger than its templates
        matches at the frame's finest level, so its key-points understate its scale. Held-out sets 1 / 2,
        localiser given the true classes: 0.918 → 0.930 / 0.918 → 0.922 (1.25: 0.930 / 0.918; 1.5 as
        1.35); whole pipeline 0.905 → 0.918 / 0.918 → 0.918. Rejecting such fits instead, or fitting again
        on the matches at the key-points' scale, lost as many as it gained (too few matches left). 0: off.

        ``model``: "homography", "similarity" (scale, rotation, shift) or "auto" (both, keep the
        better supported). ``max_rotation_deg`` bounds the similarity's in-plane rotation: a level
        robot camera sees upright objects."""
        if model not in ("auto", "homography", "similarity"):
            raise ValueError(f"model must be auto, homography or similarity, not {model!r}")
        self.model = model
        self.min_similarity_inliers = min_similarity_inliers
        self.max_rotation_deg = max_rotation_deg
        self.homography_margin = homography_margin
        self.max_views_fit = max_views_fit
        self.preselect_views = preselect_views  # 0: match every view in full
        self.local_pass = local_pass
        self.similarity_spread = similarity_spread
        self.min_inlier_density = min_inlier_density
        self.local_more_tries = local_more_tries
        self.local_more_min = local_more_min
        self.local_more_evidence = local_more_evidence
        self.coverage_margin = coverage_margin
        self.scale_check = scale_check
        self.local_more_scale = local_more_scale or local_scale
        self.local_more_extractor = (FeatureExtractor(extractor.name if extractor else DEFAULT_FEATURES,
                                                      n_features=local_more_features, levels=5)
                                     if local_more_features else None)
        self.hint_weight = hint_weight
        self.upright_box = upright_box
        self.homography_views = homography_views
        self.local_scale = local_scale
        self.local_window = local_window
        self.local_tries = local_tries
        self.local_extractor = FeatureExtractor(extractor.name if extractor else DEFAULT_FEATURES,
                                                n_features=local_features, levels=5)
        self.templates = templates
        self.extractor = extractor or FeatureExtractor(DEFAULT_FEATURES)
        self.ratio = ratio
        self.min_inliers = min_inliers
        self.max_instances = max_instances
        self.ransac_px = ransac_px

    def twin(self) -> Localiser:
        """The same localiser for another thread: the templates (read-only) shared, the feature
        extractors (OpenCV objects keep state) its own. Builds the templates' search indexes now, so
        the two threads do not race to build them lazily."""
        other = copy.copy(self)
        other.extractor = self.extractor.clone()
        other.local_extractor = self.local_extractor.clone()
        if self.local_more_extractor is not None:
            other.local_more_extractor = self.local_more_extractor.clone()
        if self.extractor.binary and faiss is not None:
            for temps in self.templates.values():
                for t in temps:
                    if len(t.features) and t.features.descriptors.shape[1] % 8 == 0:
                        t.features.binary_index()
        return other

    @classmethod
    def from_folder(cls, folder: str | Path, features: str = DEFAULT_FEATURES, n_features: int = 1000,
                    template_features: int = TEMPLATE_FEATURES, **kw: object) -> Localiser:
        ext = FeatureExtractor(features, n_features=n_features)
        return cls(load_templates(folder, ext, n_features=template_features), ext, **kw)  # type: ignore[arg-type]

    @property
    def classes(self) -> list[str]:
        return list(self.templates)

    def frame_features(self, image: np.ndarray) -> FeatureSet:
        return self.extractor.extract(image)

    def localise(self, frame: FeatureSet, class_name: str, image_size: tuple[int, int],
                 image: np.ndarray | None = None, hint: np.ndarray | None = None) -> list[Localisation]:
        """Every instance of ``class_name`` found in a frame's features; ``image_size`` = (w, h).

        With ``image`` and ``local_pass``, a class that the whole-frame features do not localise gets a
        second look: the window where its ratio-test matches cluster, upscaled, with its own features.
        ``hint``: the recogniser's map of this class's logits over the frame (any grid, top-left
        first; ``Recogniser.recognise``): the second look goes where both the matches and the
        recogniser's evidence are, not to the most textured poster."""
        temps = self.templates.get(class_name, [])
        if not temps or len(frame) < self.min_inliers:
            return []
        # ratio-test matches per template once; instances are then peeled off
        if self.preselect_views and len(temps) > self.preselect_views:
            # brute-force matching dominates the cost: rank the views on every 4th frame feature
            # first, then match the whole frame against the best few only
            probe = frame.subset(np.arange(0, len(frame), 4))
            score = [len(self.extractor.ratio_matches(probe, t.features, self.ratio)) for t in temps]
            keep = set(np.argsort(score)[::-1][: self.preselect_views].tolist())
        else:
            keep = set(range(len(temps)))
        empty = np.zeros((0, 3))
        matches = [self.extractor.ratio_matches(frame, t.features, self.ratio) if i in keep else empty
                   for i, t in enumerate(temps)]
        alive = np.ones(len(frame), dtype=bool)
        found: list[Localisation] = []
        for _ in range(self.max_instances):
            best: Localisation | None = None
            best_used: np.ndarray | None = None
            need = self.min_similarity_inliers if self.model != "homography" else self.min_inliers
            if self.model == "auto":
                need = min(need, self.min_inliers)
            live = [(t, m[alive[m[:, 0].astype(int)]]) for t, m in zip(temps, matches) if len(m)]
            # fit only the views with the most surviving matches: the rest rarely win and cost RANSAC time
            live = sorted((tm for tm in live if len(tm[1]) >= need), key=lambda tm: -len(tm[1]))[: self.max_views_fit]
            for rank, (t, m) in enumerate(live):
                if not self._can_beat(len(m), best):
                    break  # no fit has more inliers than matches: the rest (fewer matches) cannot win
                loc, used = self._fit(frame, t, m, image_size, not self.homography_views or rank < self.homography_views)
                if loc is not None and self._better(loc, best):
                    best, best_used = loc, used
            if best is None:
                break
            found.append(best)
            alive[best_used] = False
            if best.outline is not None:
                # every frame feature inside this instance belongs to it
                poly = best.outline.astype(np.float32)
                inside_mask = _points_in_convex(frame.points, poly)
            else:
                x0, y0, x1, y1 = best.box
                p = frame.points
                inside_mask = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
            alive &= ~inside_mask
            if alive.sum() < self.min_inliers:
                break
        if self.local_pass and image is not None:
            if not found:
                loc = self._local(image, frame, temps, matches, image_size, self.local_tries, 3, [], hint)
            elif self.local_more_tries and len(found) < self.max_instances:
                # a second small instance (two bottles) rarely survives the whole-frame match: look
                # where the class's matches still cluster away from what was found
                loc = self._local(image, frame, temps, matches, image_size, self.local_more_tries, self.local_more_min,
                                  [f.box for f in found], hint)
            else:
                loc = None
            if loc is not None:
                found.append(loc)
        return found

    def _local(self, image: np.ndarray, frame: FeatureSet, temps: list[Template], matches: list[np.ndarray],
               image_size: tuple[int, int], tries: int, min_cluster: int,
               exclude: list[tuple[float, float, float, float]], hint: np.ndarray | None = None) -> Localisation | None:
        """Small and narrow objects (a bottle 50 px tall is 14 px wide) carry few whole 31-px ORB
        patches at the frame's resolution, so they get few correct matches; the few they get still
        cluster. Upscale the window around the densest cluster and match its own features."""
        pts = [frame.points[m[:, 0].astype(int)] for m in matches if len(m)]
        if not pts:
            return None
        p = np.concatenate(pts)
        w, h = image_size
        cell = 32
        ny, nx = max(1, h // cell), max(1, w // cell)
        # matches per grid cell: np.histogram2d's bins, by integer arithmetic (~10× cheaper; this runs for every
        # class found, for the second-instance search)
        iy = np.clip((p[:, 1] * (ny / h)).astype(np.intp), 0, ny - 1)
        ix = np.clip((p[:, 0] * (nx / w)).astype(np.intp), 0, nx - 1)
        hist = np.bincount(iy * nx + ix, minlength=ny * nx).reshape(ny, nx)
        dense = cv2.boxFilter(hist.astype(np.float32), -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        for x0, y0, x1, y1 in exclude:
            # matches on an instance already found are not a new cluster
            dense[max(0, int(y0) // cell - 1):int(y1) // cell + 2, max(0, int(x0) // cell - 1):int(x1) // cell + 2] = 0
        score = np.where(dense >= min_cluster, dense, 0.0).astype(np.float32)
        if hint is not None and self.hint_weight > 0 and hint.size:
            # the recogniser's evidence, per cell: e^(k·(logit − max)) keeps the densest cluster where
            # the class is likeliest, and lets a sparse cluster there beat a dense one on a poster
            up = cv2.resize(hint.astype(np.float32), (dense.shape[1], dense.shape[0]), interpolation=cv2.INTER_LINEAR)
            score *= np.exp(self.hint_weight * (up - up.max()))
        for _ in range(tries):
            cy, cx = np.unravel_index(int(np.argmax(score)), score.shape)
            if score[cy, cx] <= 0:
                return None
            if exclude:
                if self.local_more_evidence and not self._evidence(frame, temps, matches, image_size, int(cx), int(cy), cell, exclude):
                    loc = None  # nothing there that looks like another instance: no window spent
                else:
                    loc = self._local_window(image, temps, image_size, int(cx), int(cy), cell,
                                             self.local_more_scale, self.local_more_extractor)
            else:
                loc = self._local_window(image, temps, image_size, int(cx), int(cy), cell)
            if loc is not None and not any(_overlap(loc.box, b) > 0.3 for b in exclude):
                return loc
            score[max(0, cy - 2):cy + 3, max(0, cx - 2):cx + 3] = 0  # the next cluster elsewhere
        return None

    def _better(self, loc: Localisation, best: Localisation | None) -> bool:
        """Whether fit ``loc`` (of one view) beats ``best`` (of another): more inliers, except that between
        fits whose inliers are within ``coverage_margin`` of each other the one whose inliers span more of
        its template wins. The rest of an outline is extrapolated: a robot seen across a corner fits
        either of the two mirror views (a large face left or right) with nearly the same inliers, and
        only the right one has inliers on both faces."""
        if best is None:
            return True
        k = 1.0 + self.coverage_margin
        if self.coverage_margin and best.inliers / k <= loc.inliers <= best.inliers * k:
            return loc.coverage > best.coverage
        return loc.inliers > best.inliers

    def _can_beat(self, n_matches: int, best: Localisation | None) -> bool:
        """Whether a view with ``n_matches`` matches could still beat ``best`` (no fit has more inliers
        than matches): views come in falling order of matches, so the first that cannot ends the search."""
        if best is None:
            return True
        if self.coverage_margin:
            return n_matches >= best.inliers / (1.0 + self.coverage_margin)
        return n_matches > best.inliers

    def _window_origin(self, image_size: tuple[int, int], cx: int, cy: int, cell: int) -> tuple[int, int]:
        """Top-left corner of the local window centred on grid cell (cx, cy), kept inside the frame."""
        w, h = image_size
        half = self.local_window // 2
        x0 = int(np.clip((cx + 0.5) * cell - half, 0, max(0, w - self.local_window)))
        y0 = int(np.clip((cy + 0.5) * cell - half, 0, max(0, h - self.local_window)))
        return x0, y0

    def _evidence(self, frame: FeatureSet, temps: list[Template], matches: list[np.ndarray], image_size: tuple[int, int],
                  cx: int, cy: int, cell: int, exclude: list[tuple[float, float, float, float]]) -> bool:
        """Whether the whole-frame matches inside the window (outside the instances found) hint at another
        instance: at least ``local_more_evidence`` matches of one view whose best 4-DOF fit (two points fix
        one, so with three matches this asks for an agreeing pair among them) is upright and keeps the
        object within the frame's height. Chance matches on posters rarely agree so; the few matches of a
        second small instance do, and a window costs ~3 ms CPU (features, matching every view, fits)."""
        x0, y0 = self._window_origin(image_size, cx, cy, cell)
        x1, y1 = x0 + self.local_window, y0 + self.local_window
        need = self.local_more_evidence
        for t, m in zip(temps, matches):
            if len(m) < need:
                continue
            q = frame.points[m[:, 0].astype(int)]
            inw = (q[:, 0] >= x0) & (q[:, 0] < x1) & (q[:, 1] >= y0) & (q[:, 1] < y1)
            for bx0, by0, bx1, by1 in exclude:
                inw &= ~((q[:, 0] >= bx0) & (q[:, 0] <= bx1) & (q[:, 1] >= by0) & (q[:, 1] <= by1))
            if inw.sum() < need:
                continue
            src = t.features.points[m[inw, 1].astype(int)]
            a, mask = cv2.estimateAffinePartial2D(src, q[inw], method=cv2.RANSAC, ransacReprojThreshold=self.ransac_px,
                                                  maxIters=200)
            if a is None or mask is None or int(mask.sum()) < need - 1:
                continue
            scale = math.hypot(a[0, 0], a[1, 0])
            rot = math.degrees(math.atan2(a[1, 0], a[0, 0]))
            if abs(rot) <= self.max_rotation_deg and 0.02 < scale and scale * t.size[1] <= image_size[1]:
                return True
        return False

    def _local_window(self, image: np.ndarray, temps: list[Template], image_size: tuple[int, int],
                      cx: int, cy: int, cell: int, scale: float = 0.0,
                      extractor: FeatureExtractor | None = None) -> Localisation | None:
        x0, y0 = self._window_origin(image_size, cx, cy, cell)
        crop = image[y0:y0 + self.local_window, x0:x0 + self.local_window]
        if crop.ndim == 3:
            # grey before upscaling: a third of the pixels to resize, and the extractor needs grey anyway
            crop = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
        s = scale or self.local_scale
        up = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)
        roi = (extractor or self.local_extractor).extract(up)
        if len(roi) < self.min_similarity_inliers:
            return None
        roi.points = roi.points / s + np.float32([x0, y0])
        if roi.sizes is not None:
            roi.sizes = roi.sizes / s  # in frame pixels, like the points (``_fit``'s scale check)
        best: Localisation | None = None
        lm = [(t, self.extractor.ratio_matches(roi, t.features, self.ratio)) for t in temps]
        for t, m in sorted(lm, key=lambda tm: -len(tm[1]))[: self.max_views_fit]:
            if len(m) < min(self.min_similarity_inliers, self.min_inliers) or not self._can_beat(len(m), best):
                break
            loc, _ = self._fit(roi, t, m, image_size)
            if loc is not None and self._better(loc, best):
                best = loc
        return best

    def _fit(self, frame: FeatureSet, t: Template, m: np.ndarray, image_size: tuple[int, int],
             try_homography: bool = True) -> tuple[Localisation | None, np.ndarray]:
        qi = m[:, 0].astype(int)
        ti = m[:, 1].astype(int)
        src = t.features.points[ti]
        dst = frame.points[qi]
        cands: list[tuple[int, str, np.ndarray, np.ndarray | None, np.ndarray]] = []
        kp_ratio = (frame.sizes[qi] / t.features.sizes[ti]
                    if self.scale_check and frame.sizes is not None and t.features.sizes is not None else None)
        if self.model in ("auto", "similarity") and len(m) >= self.min_similarity_inliers:
            sim = self._similarity(src, dst, t, image_size)
            kp = float(np.median(kp_ratio[sim[4]])) if sim is not None and kp_ratio is not None else 0.0
            k = kp / math.hypot(sim[3][0, 0], sim[3][1, 0]) if sim is not None else 0.0
            if sim is not None and k > self.scale_check:
                # too small for the key-points it rests on: their scale instead, about the inliers' centre
                n_in, method, outline, h3, inl = sim
                c = dst[inl].mean(axis=0)
                outline = (outline - c) * k + c
                h3 = np.array([[k, 0, (1 - k) * c[0]], [0, k, (1 - k) * c[1]], [0, 0, 1]]) @ h3
                sim = (n_in, method, outline, h3, inl) if outline_is_plausible(outline, t.size, image_size, min_area=60.0) else None
            if sim is not None:
                cands.append(sim)
        # the homography wins only with more than homography_margin × the 4-DOF fit's inliers, and it
        # cannot have more inliers than there are matches: skip it when it cannot win (~1/3 of the fits)
        sim_inliers = max((c[0] for c in cands), default=0)
        if (self.model in ("auto", "homography") and len(m) >= max(4, self.min_inliers)
                and len(m) >= sim_inliers * self.homography_margin
                and (self.model == "homography" or try_homography)):
            # MAGSAC++ (OpenCV's USAC): as robust as RANSAC here and ~100× faster than cv2.RANSAC in OpenCV 5
            h, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, self.ransac_px, maxIters=2000, confidence=0.995)
            if h is not None and mask is not None:
                inl = mask.ravel().astype(bool)
                outline = cv2.perspectiveTransform(t.outline.reshape(-1, 1, 2), h).reshape(-1, 2)
                if (inl.sum() >= self.min_inliers and outline_is_plausible(outline, t.size, image_size)
                        and _inliers_spread(src[inl], t.size)):
                    cands.append((int(inl.sum()), "outline", outline, h, inl))
        if self.min_inlier_density > 0:
            # a big outline resting on a handful of inliers is a coincidence: a real object that large
            # in the frame shows many features (inliers per √(box area in px²))
            cands = [c for c in cands if c[0] >= self.min_inlier_density * math.sqrt(max(1.0, _box_area(c[2], image_size)))]
        if not cands:
            return None, qi
        # the homography when it explains clearly more matches than the 4-DOF model, else the latter
        cands.sort(key=lambda c: (-(c[0] * (1.0 if c[1] == "similarity" else 1.0 / self.homography_margin)), c[1] == "similarity"))
        n_in, method, outline, h, inl = cands[0]
        tbox = thesis_box(dst[inl][:10], image_size)  # m is sorted by distance: the top-10 inliers
        w, hh = image_size
        x0, y0 = outline.min(axis=0)
        x1, y1 = outline.max(axis=0)
        box = (float(max(0, x0)), float(max(0, y0)), float(min(w - 1, x1)), float(min(hh - 1, y1)))
        span = src[inl].max(axis=0) - src[inl].min(axis=0)
        cov = float(min(1.0, span[0] / max(1, t.size[0] - 1)) * min(1.0, span[1] / max(1, t.size[1] - 1)))
        return Localisation(t.class_name, box, outline, n_in, t.path, method, tbox, h, cov), qi[inl]

    def _similarity(self, src: np.ndarray, dst: np.ndarray, t: Template,
                    image_size: tuple[int, int]) -> tuple[int, str, np.ndarray, np.ndarray, np.ndarray] | None:
        """The 4-DOF fit (scale, rotation, shift) of template points ``src`` to frame points ``dst``, as a
        ``_fit`` candidate (inliers, "similarity", outline, 3×3 map, inlier mask); None if it fails a
        check. 4 degrees of freedom hold up with few matches and on curved surfaces (a cylinder is not
        a plane), where an 8-DOF homography extrapolates wildly."""
        a, mask = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=self.ransac_px,
                                              maxIters=1000, confidence=0.995, refineIters=10)
        if a is None or mask is None:
            return None
        inl = mask.ravel().astype(bool)
        scale = float(math.hypot(a[0, 0], a[1, 0]))
        rot = math.degrees(math.atan2(a[1, 0], a[0, 0]))
        if self.upright_box:
            # a level camera sees upright objects: a fitted rotation is noise from a few
            # inliers (most on a narrow bottle), and a rotated outline's box is too wide
            c = np.float32([0.5 * (t.size[0] - 1), 0.5 * (t.size[1] - 1)])
            outline = (t.outline - c) * scale + (c @ a[:, :2].T + a[:, 2])
        else:
            outline = t.outline @ a[:, :2].T + a[:, 2]
        if (inl.sum() >= self.min_similarity_inliers and abs(rot) <= self.max_rotation_deg
                and 0.02 < scale < 20 and _inliers_spread(src[inl], t.size, self.similarity_spread)
                and outline_is_plausible(outline, t.size, image_size, min_area=60.0)):
            return int(inl.sum()), "similarity", outline, np.vstack([a, [0.0, 0.0, 1.0]]), inl
        return None


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """Intersection over the smaller box."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return ix * iy / small if small > 0 else 0.0


def _box_area(outline: np.ndarray, image_size: tuple[int, int]) -> float:
    """Area of the outline's bounding box clipped to the frame (px²)."""
    w, h = image_size
    x0, y0 = np.maximum(outline.min(axis=0), 0)
    x1, y1 = np.minimum(outline.max(axis=0), (w - 1, h - 1))
    return float(max(0.0, x1 - x0) * max(0.0, y1 - y0))


def _inliers_spread(src: np.ndarray, size: tuple[int, int], frac: float = 0.2) -> bool:
    """Inliers should cover a reasonable part of the template, else the model extrapolates wildly."""
    w, h = size
    span = src.max(axis=0) - src.min(axis=0)
    return bool(span[0] >= frac * w and span[1] >= frac * h)


def _points_in_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Vectorised point-in-convex-polygon (either winding)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    a = poly
    b = np.roll(poly, -1, axis=0)
    e = b - a  # (4, 2)
    d = points[:, None, :] - a[None, :, :]  # (n, 4, 2)
    cross = e[None, :, 0] * d[:, :, 1] - e[None, :, 1] * d[:, :, 0]
    return np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
