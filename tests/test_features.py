"""bench/features.py scores homographies against Oxford-format truth (synthetic folder; real one if present)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import load_bench
from robotd.perception.features import DEFAULT_FEATURES, FeatureExtractor

def _bench():
    return load_bench("features")


def _scene(seed: int = 0, w: int = 480, h: int = 360) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(60, 200, (h, w), dtype=np.uint8), (0, 0), 2)
    for _ in range(120):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        c = int(rng.integers(0, 255))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(3, 14)), c, -1)
        else:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(4, 25)), y + int(rng.integers(4, 25))), c, -1)
    return img


def _oxford_folder(d: Path, corrupt_truth: bool = False) -> None:
    d.mkdir()
    img1 = _scene()
    h, w = img1.shape
    cv2.imwrite(str(d / "img1.png"), img1)
    for i in range(2, 7):
        a = np.radians(6 * (i - 1))
        s = 1.0 - 0.06 * (i - 1)
        cx, cy = w / 2, h / 2
        H = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [1e-5 * i, 0, 1]])
        T = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1]]) @ H @ np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]])
        cv2.imwrite(str(d / f"img{i}.png"), cv2.warpPerspective(img1, T, (w, h)))
        if corrupt_truth:
            T = T @ np.array([[1, 0, 20], [0, 1, 0], [0, 0, 1]])
        np.savetxt(d / f"H1to{i}p", T)


def test_bench_scores_known_homographies(tmp_path):
    _oxford_folder(tmp_path / "synth")
    out = tmp_path / "r.json"
    assert _bench().main([str(tmp_path / "synth"), "--combos", f"{DEFAULT_FEATURES},orb+orb", "--json", str(out)]) == 0
    res = {r["combo"]: r for r in json.loads(out.read_text())["results"]}
    assert res[DEFAULT_FEATURES]["pairs"] == 5
    assert res[DEFAULT_FEATURES]["success_all"] >= 4
    assert all(p["err_all"] < 5 for p in res[DEFAULT_FEATURES]["per_pair"][:3])


def test_wrong_truth_is_scored_as_failure(tmp_path):
    _oxford_folder(tmp_path / "bad", corrupt_truth=True)
    out = tmp_path / "r.json"
    _bench().main([str(tmp_path / "bad"), "--combos", DEFAULT_FEATURES, "--json", str(out)])
    assert json.loads(out.read_text())["results"][0]["success_all"] == 0


def test_every_listed_combination_builds():
    img = _scene(1)
    for name in _bench().COMBOS:
        f = FeatureExtractor(name, n_features=300).extract(img)
        assert len(f) > 50, name
        assert f.points.shape == (len(f), 2)


@pytest.mark.realdata
def test_default_nearly_matches_sift_on_oxford_boat_leuven():
    from conftest import shared_data

    dirs = [shared_data("oxford", n) for n in ("boat", "leuven")]
    mod = _bench()
    folders = [(d.name, *mod.load_folder(d)) for d in dirs]
    ours = mod.run_combo(DEFAULT_FEATURES, folders, 1000, 0.85)
    sift = mod.run_combo("sift", folders, 1000, 0.85)
    assert ours["success_all"] >= sift["success_all"] - 1


def test_fast_hamming_matcher_gives_the_batchdistance_matches(monkeypatch):
    """The faiss matcher is only a faster route to the same ratio-test matches."""
    import robotd.perception.features as feat

    if feat.faiss is None:
        pytest.skip("faiss-cpu not installed: the matcher already is cv2.batchDistance")
    ext = FeatureExtractor(DEFAULT_FEATURES)
    a = ext.extract(_scene(0))
    b = ext.extract(cv2.warpAffine(_scene(0), cv2.getRotationMatrix2D((240, 180), 8, 0.9), (480, 360)))
    assert len(a) > 300 and len(b) > 300
    fast = ext.ratio_matches(a, b, 0.85)
    monkeypatch.setattr(feat, "faiss", None)
    slow = ext.ratio_matches(a, b, 0.85)
    assert len(fast) > 50
    # the same query → train pairs at the same distances (order among equal distances may differ)
    assert sorted(map(tuple, fast.tolist())) == sorted(map(tuple, slow.tolist()))


def test_matching_in_a_worker_thread_uses_one_openmp_thread():
    """faiss's OpenMP thread count is per calling thread: a perception worker that was not the
    thread that built the template index must not search with every core (spinning threads
    cost the daemon ~0.2 cores)."""
    import threading

    import robotd.perception.features as feat

    if feat.faiss is None:
        pytest.skip("faiss-cpu not installed: no OpenMP in the matcher")
    ext = FeatureExtractor(DEFAULT_FEATURES)
    a, b = ext.extract(_scene(0)), ext.extract(_scene(1))
    b.binary_index()  # built here, as the service builds template indexes at load
    seen = []

    def worker():
        ext.ratio_matches(a, b, 0.85)
        seen.append(feat.faiss.omp_get_max_threads())

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == [1]
