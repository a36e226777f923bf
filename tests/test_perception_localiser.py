"""The localiser finds a template under a known homography, twice, and rejects absent objects."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from robotd.perception.features import FeatureExtractor
from robotd.perception.localiser import Localiser, Template, load_templates, TemplateError


def _texture(seed: int, w: int = 160, h: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 200, np.uint8)
    for _ in range(60):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(3, 18)), c, -1)
        else:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(4, 30)), y + int(rng.integers(4, 30))), c, -1)
    cv2.putText(img, "ROBOTD", (10, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (20, 20, 20), 2)
    return img


def _scene(templates: list[tuple[np.ndarray, np.ndarray]], seed: int = 99) -> np.ndarray:
    rng = np.random.default_rng(seed)
    frame = rng.integers(90, 140, (480, 640, 3), dtype=np.uint8)
    frame = cv2.GaussianBlur(frame, (0, 0), 3)
    for tpl, h in templates:
        warped = cv2.warpPerspective(tpl, h, (640, 480))
        mask = cv2.warpPerspective(np.full(tpl.shape[:2], 255, np.uint8), h, (640, 480)) > 0
        frame[mask] = warped[mask]
    return frame


def _library(tmp_path, img: np.ndarray, name: str = "trash_can"):
    d = tmp_path / "templates" / name
    d.mkdir(parents=True)
    cv2.imwrite(str(d / "front.png"), img)
    return tmp_path / "templates"


def _h(angle_deg: float, scale: float, tx: float, ty: float, persp: float = 0.0) -> np.ndarray:
    a = np.radians(angle_deg)
    h = np.array([[scale * np.cos(a), -scale * np.sin(a), tx], [scale * np.sin(a), scale * np.cos(a), ty], [persp, 0, 1.0]])
    return h


def test_recovers_known_homography(tmp_path):
    tpl = _texture(1)
    h_true = _h(12, 0.9, 250, 120, persp=2e-4)
    frame = _scene([(tpl, h_true)])
    loc = Localiser.from_folder(_library(tmp_path, tpl), model="homography")
    found = loc.localise(loc.frame_features(frame), "trash_can", (640, 480))
    assert len(found) == 1
    f = found[0]
    assert f.method == "outline"
    corners = np.float32([[0, 0], [159, 0], [159, 199], [0, 199]]).reshape(-1, 1, 2)
    truth = cv2.perspectiveTransform(corners, h_true).reshape(-1, 2)
    assert np.abs(f.outline - truth).max() < 4.0
    # the thesis box is kept for comparison and lies inside the true box (it spans key-points only)
    tx0, ty0, tx1, ty1 = f.thesis_box
    assert tx0 >= truth[:, 0].min() - 12 and tx1 <= truth[:, 0].max() + 12


def test_finds_two_instances_of_one_class(tmp_path):
    tpl = _texture(2)
    frame = _scene([(tpl, _h(0, 0.8, 40, 100)), (tpl, _h(-8, 0.9, 380, 140))])
    loc = Localiser.from_folder(_library(tmp_path, tpl))
    found = loc.localise(loc.frame_features(frame), "trash_can", (640, 480))
    assert len(found) == 2
    xs = sorted(0.5 * (f.box[0] + f.box[2]) for f in found)
    assert abs(xs[0] - (40 + 0.8 * 80)) < 15 and abs(xs[1] - 455) < 30


def test_absent_object_is_not_found(tmp_path):
    loc = Localiser.from_folder(_library(tmp_path, _texture(3)))
    frame = _scene([(_texture(4), _h(0, 1.0, 200, 100))])
    assert loc.localise(loc.frame_features(frame), "trash_can", (640, 480)) == []


def test_unknown_class_and_bad_template(tmp_path):
    lib = _library(tmp_path, _texture(5))
    loc = Localiser.from_folder(lib)
    assert loc.localise(loc.frame_features(_texture(5)), "robot", (160, 200)) == []
    (lib / "robot").mkdir()
    (lib / "robot" / "bad.png").write_bytes(b"not a png")
    with pytest.raises(TemplateError, match="bad.png"):
        load_templates(lib, FeatureExtractor())
    with pytest.raises(TemplateError, match="does not exist"):
        load_templates(tmp_path / "nowhere", FeatureExtractor())


def test_featureless_template_warns(tmp_path, caplog):
    lib = _library(tmp_path, _texture(6))
    (lib / "power_outlet").mkdir()
    cv2.imwrite(str(lib / "power_outlet" / "blank.png"), np.full((100, 100, 3), 128, np.uint8))
    with caplog.at_level("WARNING"):
        t = load_templates(lib, FeatureExtractor())
    assert "blank.png" in caplog.text
    assert "power_outlet" not in t and "trash_can" in t


def test_view_preselection_keeps_the_matching_view(tmp_path):
    # four views of different objects under one class: only one is in the frame
    lib = tmp_path / "templates" / "trash_can"
    lib.mkdir(parents=True)
    for i, seed in enumerate((11, 12, 13, 14)):
        cv2.imwrite(str(lib / f"view{i}.png"), _texture(seed))
    frame = _scene([(_texture(13), _h(5, 0.85, 300, 120))])
    loc = Localiser.from_folder(tmp_path / "templates", preselect_views=1)
    found = loc.localise(loc.frame_features(frame), "trash_can", (640, 480))
    assert len(found) == 1 and found[0].template.endswith("view2.png")


def test_local_pass_finds_an_object_too_small_for_the_whole_frame(tmp_path):
    # 32 × 40 px: too few whole ORB patches at the frame's resolution; the upscaled window has them
    tpl = _texture(1)
    frame = _scene([(tpl, _h(0, 0.2, 300, 200))])
    lib = _library(tmp_path, tpl)
    plain = Localiser.from_folder(lib, local_pass=False)
    assert plain.localise(plain.frame_features(frame), "trash_can", (640, 480), frame) == []
    loc = Localiser.from_folder(lib)
    found = loc.localise(loc.frame_features(frame), "trash_can", (640, 480), frame)
    assert len(found) == 1
    x0, y0, x1, y1 = found[0].box
    assert abs(x0 - 300) < 4 and abs(y0 - 200) < 4 and abs(x1 - 332) < 4 and abs(y1 - 240) < 4


def test_recogniser_hint_sends_the_local_pass_to_the_object_not_the_busiest_texture(tmp_path):
    # a small object (as above) and a large unrelated texture whose chance matches cluster more densely:
    # with one look allowed, the matches alone pick the texture; the recogniser's class map picks the object
    tpl = _texture(1)
    rng = np.random.default_rng(21)
    clutter = cv2.resize(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8), (200, 160), interpolation=cv2.INTER_NEAREST)
    frame = _scene([(clutter, _h(0, 1.0, 420, 60)), (tpl, _h(0, 0.2, 300, 200))])
    lib = _library(tmp_path, tpl)
    loc = Localiser.from_folder(lib, local_tries=1)
    feats = loc.frame_features(frame)
    assert loc.localise(feats, "trash_can", (640, 480), frame) == []
    hint = np.full((4, 5), -8.0, np.float32)
    hint[1, 2] = 6.0  # the cell (128 × 120 px) holding the object's centre (316, 220)
    found = loc.localise(feats, "trash_can", (640, 480), frame, hint)
    assert len(found) == 1
    x0, y0, x1, y1 = found[0].box
    assert abs(x0 - 300) < 4 and abs(y0 - 200) < 4 and abs(x1 - 332) < 4 and abs(y1 - 240) < 4


def test_upright_object_box_is_not_widened_by_a_noisy_fitted_rotation():
    # a narrow bottle far away: a dozen key-points a pixel or two off, so the 4-DOF fit reads a few
    # degrees of rotation; a level camera sees it upright, so its box keeps the object's own width
    from robotd.perception.features import FeatureSet

    rng = np.random.default_rng(3)
    tw, th = 60, 240
    src = np.column_stack([rng.uniform(5, tw - 5, 12), rng.uniform(5, th - 5, 12)]).astype(np.float32)
    dst = src * 0.25 + np.float32([300, 200]) + rng.normal(0, 1.2, src.shape).astype(np.float32)
    tpl = Template("water_bottle", "t.png", (tw, th), FeatureSet(src, np.zeros((12, 32), np.uint8)))
    frame = FeatureSet(dst, np.zeros((12, 32), np.uint8))
    m = np.column_stack([np.arange(12), np.arange(12), np.zeros(12)]).astype(np.float64)
    widths = {}
    for upright in (True, False):
        loc = Localiser({"water_bottle": [tpl]}, FeatureExtractor(), model="similarity", upright_box=upright, ransac_px=6.0)
        found, _ = loc._fit(frame, tpl, m, (640, 480))
        assert found is not None
        x0, y0, x1, y1 = found.box
        widths[upright] = x1 - x0
        assert abs(0.5 * (x0 + x1) - (300 + 0.25 * tw / 2)) < 2 and abs(y1 - y0 - 0.25 * th) < 4
    assert abs(widths[True] - 0.25 * tw) < 1.5
    assert widths[False] > widths[True] + 2  # what the fitted rotation alone would have made of it


def test_second_small_instance_is_found_by_a_window_away_from_the_first(tmp_path):
    # a large instance, found on the whole frame, and a 32 × 40 px one with too few whole ORB patches:
    # only the window searched away from the first instance (the second-instance search) finds it
    tpl = _texture(1)
    frame = _scene([(tpl, _h(0, 1.0, 60, 120)), (tpl, _h(0, 0.2, 420, 260))])
    lib = _library(tmp_path, tpl)
    off = Localiser.from_folder(lib, local_more_tries=0)
    assert len(off.localise(off.frame_features(frame), "trash_can", (640, 480), frame)) == 1
    loc = Localiser.from_folder(lib)
    found = sorted(loc.localise(loc.frame_features(frame), "trash_can", (640, 480), frame), key=lambda f: f.box[0])
    assert len(found) == 2
    x0, y0, x1, y1 = found[1].box
    assert abs(x0 - 420) < 4 and abs(y0 - 260) < 4 and abs(x1 - 452) < 4 and abs(y1 - 300) < 4


def test_second_instance_search_spends_no_window_without_evidence(tmp_path, monkeypatch):
    # one instance and an unrelated texture of the same kind of shapes (no text) whose chance matches
    # cluster: without the evidence gate the second-instance search extracts and matches a window
    # there; with it, it does not (chance matches rarely agree on an upright similarity; this scene
    # is one of the 9 in 10 random ones where none do)
    tpl = _texture(1)
    rng = np.random.default_rng(31)
    clutter = np.full((180, 220, 3), 200, np.uint8)
    for _ in range(90):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, 220)), int(rng.integers(0, 180))
        if rng.random() < 0.5:
            cv2.circle(clutter, (x, y), int(rng.integers(3, 18)), c, -1)
        else:
            cv2.rectangle(clutter, (x, y), (x + int(rng.integers(4, 30)), y + int(rng.integers(4, 30))), c, -1)
    frame = _scene([(tpl, _h(0, 1.0, 60, 120)), (clutter, _h(0, 1.0, 380, 60))])
    lib = _library(tmp_path, tpl)
    windows = {}
    for gate in (0, 3):
        loc = Localiser.from_folder(lib, local_more_evidence=gate)
        calls = []
        real = loc._local_window
        monkeypatch.setattr(loc, "_local_window", lambda *a, **k: calls.append(a) or real(*a, **k))
        found = loc.localise(loc.frame_features(frame), "trash_can", (640, 480), frame)
        assert len(found) == 1 and abs(found[0].box[0] - 60) < 4
        windows[gate] = len(calls)
    assert windows[0] == 1 and windows[3] == 0


def test_near_tied_views_are_decided_by_how_much_of_the_template_the_inliers_span():
    # a robot seen across a corner fits either mirror view with nearly the same inliers; only the right one
    # has inliers over the whole template (both faces), the other leaves half of its outline extrapolated
    from robotd.perception.features import FeatureSet

    rng = np.random.default_rng(5)
    tw, th = 200, 100

    def fit(n, x_span):
        src = np.column_stack([rng.uniform(5, 5 + x_span * (tw - 10), n), rng.uniform(5, th - 5, n)]).astype(np.float32)
        dst = src * 0.5 + np.float32([300, 200])
        tpl = Template("robot", f"span{x_span}.png", (tw, th), FeatureSet(src, np.zeros((n, 32), np.uint8)))
        m = np.column_stack([np.arange(n), np.arange(n), np.zeros(n)]).astype(np.float64)
        loc = Localiser({"robot": [tpl]}, FeatureExtractor(), model="similarity")
        found, _ = loc._fit(FeatureSet(dst, np.zeros((n, 32), np.uint8)), tpl, m, (640, 480))
        assert found is not None and found.inliers == n
        return found

    half, whole, strong_half = fit(18, 0.45), fit(16, 0.95), fit(30, 0.45)
    assert half.coverage < 0.5 < whole.coverage
    loc = Localiser({}, FeatureExtractor())
    assert loc._better(whole, half) and not loc._better(half, whole)
    assert loc._better(strong_half, whole)  # clearly more inliers still win
    plain = Localiser({}, FeatureExtractor(), coverage_margin=0)
    assert plain._better(half, whole) and not plain._better(whole, half)


def test_the_two_thread_pipeline_finds_exactly_what_the_one_thread_pipeline_finds():
    # perception.threads = 2 extracts the frame's features beside the recogniser and localises the
    # second class in a helper thread with its own extractors: the same detections, only sooner
    from pathlib import Path

    from robotd.messages import Pose2D
    from robotd.perception.dataset import default_intrinsics, render_sample
    from robotd.perception.pipeline import PerceptionPipeline

    model = Path(__file__).resolve().parents[1] / "models/default/model.onnx"
    intr = default_intrinsics()
    one = PerceptionPipeline(model, model.parent / "templates", intr, threads=1)
    two = PerceptionPipeline(model, model.parent / "templates", intr, threads=2)
    several = 0
    try:
        for seed in range(1_000_000, 1_000_012):
            img, label, _ = render_sample(seed, intr)
            a, b = one.process(img, map_pose=Pose2D()), two.process(img, map_pose=Pose2D())
            several += len({d.class_name for d in a.detections}) >= 2
            assert [(d.class_name, d.box) for d in a.detections] == [(d.class_name, d.box) for d in b.detections], seed
            assert a.probabilities == b.probabilities
    finally:
        two.close()
    assert several >= 2  # frames where the helper thread localised a class


def test_a_fit_too_small_for_the_scale_its_key_points_were_found_at_takes_their_scale():
    # a small bottle's few inliers, all on its repeating label, can agree on a scale 1.5x too small
    # (matches between pyramid levels apart); their key-points' sizes still say which levels matched,
    # so the box takes that scale about the inliers' centre. Not the other way round: a close-up larger
    # than any template matches at the frame's finest level, and its key-points understate its scale.
    from robotd.perception.features import FeatureSet

    rng = np.random.default_rng(7)
    tw, th, n = 68, 247, 12
    src = np.column_stack([rng.uniform(10, tw - 10, n), rng.uniform(100, 150, n)]).astype(np.float32)  # the label
    dst = src * 0.2 + np.float32([300, 200])
    tpl = Template("water_bottle", "t.png", (tw, th), FeatureSet(src, np.zeros((n, 32), np.uint8), np.full(n, 31.0 * 1.2**4, np.float32)))
    m = np.column_stack([np.arange(n), np.arange(n), np.zeros(n)]).astype(np.float64)

    def height(frame_size, **kw):
        loc = Localiser({"water_bottle": [tpl]}, FeatureExtractor(), model="similarity", **kw)
        found, _ = loc._fit(FeatureSet(dst, np.zeros((n, 32), np.uint8), np.full(n, frame_size, np.float32)), tpl, m, (640, 480))
        assert found is not None
        cy = 0.5 * (found.box[1] + found.box[3])
        assert abs(cy - float(dst[:, 1].mean())) < 1.0  # about the inliers' centre
        return found.box[3] - found.box[1]

    template_size = 31.0 * 1.2**4
    assert abs(height(0.2 * template_size) - 0.2 * (th - 1)) < 1.0  # sizes agree: the fit stands
    assert abs(height(0.3 * template_size) - 0.3 * (th - 1)) < 1.0  # 1.5x: the key-points' scale
    assert abs(height(0.3 * template_size, scale_check=0) - 0.2 * (th - 1)) < 1.0  # (the check off)
    assert abs(height(0.12 * template_size) - 0.2 * (th - 1)) < 1.0  # sizes say smaller: the fit stands
