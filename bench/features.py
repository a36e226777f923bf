"""Detector/descriptor combinations on Oxford-format affine pairs.

    .venv/bin/python bench/features.py ../shared/data/oxford/{graf,boat,bikes,leuven} [--json OUT]

Each folder holds img1..img6 (any image extension) and H1to2p..H1to6p (the
ground-truth homographies from img1 to imgN). For every pair 1→N and every
combination we estimate the homography with RANSAC twice: from all matches
that pass Lowe's ratio test, and from the thesis's top-10 matches only. A pair
succeeds when the mean error of img1's four corners mapped by the estimate vs
the truth is under 5 px. Time is per pair: features of both images, matching
and RANSAC (what the localiser pays per template, less the cached template).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from robotd.perception.features import DEFAULT_FEATURES, FeatureExtractor  # noqa: E402

COMBOS = ["orb+orb", "orb+beblid", "orb+teblid", "orb+sift", "sift", "akaze", "brisk"]
SUCCESS_PX = 5.0


def load_folder(d: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    imgs = []
    for i in range(1, 7):
        cands = sorted(p for p in d.glob(f"img{i}.*") if p.suffix.lower() in (".png", ".ppm", ".pgm", ".jpg", ".jpeg"))
        if not cands:
            raise SystemExit(f"{d}: no img{i}.* found (expected the Oxford layout img1..img6 + H1toNp)")
        im = cv2.imread(str(cands[0]), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise SystemExit(f"{cands[0]}: cannot be read as an image")
        imgs.append(im)
    hs = [np.loadtxt(d / f"H1to{i}p") for i in range(2, 7)]
    return imgs, hs


def corner_error(h_est: np.ndarray | None, h_true: np.ndarray, shape: tuple[int, int]) -> float:
    if h_est is None:
        return float("inf")
    hgt, wid = shape
    c = np.float32([[0, 0], [wid - 1, 0], [wid - 1, hgt - 1], [0, hgt - 1]]).reshape(-1, 1, 2)
    a = cv2.perspectiveTransform(c, h_est.astype(np.float64)).reshape(-1, 2)
    b = cv2.perspectiveTransform(c, h_true.astype(np.float64)).reshape(-1, 2)
    return float(np.linalg.norm(a - b, axis=1).mean())


def run_combo(name: str, folders: list[tuple[str, list[np.ndarray], list[np.ndarray]]], n_features: int, ratio: float) -> dict:
    ext = FeatureExtractor(name, n_features=n_features)
    res = {"combo": name, "pairs": 0, "success_all": 0, "success_top10": 0, "ms": [], "kp": [], "per_pair": []}
    for fname, imgs, hs in folders:
        f1 = ext.extract(imgs[0])  # warm-up excluded from timing below by re-extracting
        for j in range(1, 6):
            t0 = time.perf_counter()
            f1 = ext.extract(imgs[0])
            f2 = ext.extract(imgs[j])
            m = ext.ratio_matches(f1, f2, ratio)
            h_all = None
            if len(m) >= 4:
                src = f1.points[m[:, 0].astype(int)]
                dst = f2.points[m[:, 1].astype(int)]
                h_all, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
            dt = time.perf_counter() - t0
            h_top = None
            if len(m) >= 4:
                top = m[:10]
                h_top, _ = cv2.findHomography(f1.points[top[:, 0].astype(int)], f2.points[top[:, 1].astype(int)], cv2.RANSAC, 3.0)
            e_all = corner_error(h_all, hs[j - 1], imgs[0].shape)
            e_top = corner_error(h_top, hs[j - 1], imgs[0].shape)
            res["pairs"] += 1
            res["success_all"] += int(e_all < SUCCESS_PX)
            res["success_top10"] += int(e_top < SUCCESS_PX)
            res["ms"].append(dt * 1000)
            res["kp"].append((len(f1) + len(f2)) / 2)
            res["per_pair"].append({"folder": fname, "pair": f"1-{j + 1}", "err_all": e_all, "err_top10": e_top, "matches": len(m)})
    res["ms_mean"] = float(np.mean(res["ms"]))
    res["kp_mean"] = float(np.mean(res["kp"]))
    del res["ms"], res["kp"]
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--combos", default=",".join(COMBOS))
    ap.add_argument("--n-features", type=int, default=1000, help="key-point budget for ORB/SIFT detectors")
    ap.add_argument("--ratio", type=float, default=0.85, help="Lowe ratio (the thesis: 0.85)")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)  # one thread, like the daemon's worker; makes times comparable on a loaded box
    folders = []
    for d in a.dirs:
        if not d.is_dir():
            print(f"skip {d}: not a folder", file=sys.stderr)
            continue
        imgs, hs = load_folder(d)
        folders.append((d.name, imgs, hs))
    if not folders:
        print("no Oxford-format folders given", file=sys.stderr)
        return 2
    results = [run_combo(c, folders, a.n_features, a.ratio) for c in a.combos.split(",")]
    sift = next((r for r in results if r["combo"] == "sift"), None)
    print(f"{len(folders)} folders, {results[0]['pairs']} pairs; success = mean corner error < {SUCCESS_PX} px; ratio {a.ratio}")
    print(f"{'combo':<14}{'succ(all)':>10}{'succ(top10)':>12}{'ms/pair':>9}{'kp/img':>8}{'×SIFT time':>11}")
    for r in results:
        mark = "  <- default" if r["combo"] == DEFAULT_FEATURES else ""
        rel = f"{r['ms_mean'] / sift['ms_mean']:.2f}" if sift else "-"
        print(f"{r['combo']:<14}{r['success_all']:>7}/{r['pairs']:<2}{r['success_top10']:>9}/{r['pairs']:<2}{r['ms_mean']:>9.1f}{r['kp_mean']:>8.0f}{rel:>11}{mark}")
    if a.json:
        a.json.write_text(json.dumps({"default": DEFAULT_FEATURES, "ratio": a.ratio, "n_features": a.n_features, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
