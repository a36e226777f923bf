"""SLAM accuracy metrics: relative pose error (Kümmerle et al. 2009) and ATE after rigid alignment.

Pairs are chosen on the reference alone (so the estimate cannot choose its
pairs): for every pose i, j is the first later pose at least ``delta_t``
seconds (or ``delta_d`` metres of reference path) after i. The error of a pair
is (ref_i⁻¹ ref_j)⁻¹ (est_i⁻¹ est_j); its translation norm (m) and rotation
magnitude (deg) are summarised.

``consistency`` needs no reference: it asks how well scans taken far apart in
time agree on the walls they both saw. A reference trajectory is itself the
output of a SLAM system, so where the estimate disagrees with it, this says
which of the two the scans support.
"""

from __future__ import annotations

import math

import numpy as np

from .se2 import between, wrap


def pairs_by_time(t: np.ndarray, delta_t: float) -> tuple[np.ndarray, np.ndarray]:
    j = np.searchsorted(t, t + delta_t - 1e-9, side="left")
    i = np.arange(len(t))
    ok = j < len(t)
    return i[ok], j[ok]


def pairs_by_distance(ref: np.ndarray, delta_d: float) -> tuple[np.ndarray, np.ndarray]:
    step = np.hypot(np.diff(ref[:, 0]), np.diff(ref[:, 1]))
    s = np.concatenate([[0.0], np.cumsum(step)])
    j = np.searchsorted(s, s + delta_d - 1e-9, side="left")
    i = np.arange(len(s))
    ok = j < len(s)
    return i[ok], j[ok]


def relation_errors(ref: np.ndarray, est: np.ndarray, i: np.ndarray, j: np.ndarray) -> dict:
    if len(i) == 0:
        return {"n": 0, "trans_mean_m": math.nan, "trans_std_m": math.nan, "rot_mean_deg": math.nan, "rot_std_deg": math.nan}
    dr = between(ref[i], ref[j])
    de = between(est[i], est[j])
    e = between(dr, de)
    tr = np.hypot(e[:, 0], e[:, 1])
    rot = np.degrees(np.abs(wrap(e[:, 2])))
    ddof = 1 if len(i) > 1 else 0
    return {
        "n": int(len(i)),
        "trans_mean_m": float(tr.mean()),
        "trans_std_m": float(tr.std(ddof=ddof)),
        "rot_mean_deg": float(rot.mean()),
        "rot_std_deg": float(rot.std(ddof=ddof)),
    }


def align_rigid(est_xy: np.ndarray, ref_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with R·est + t ≈ ref (Umeyama, no scale)."""
    me, mr = est_xy.mean(axis=0), ref_xy.mean(axis=0)
    H = (est_xy - me).T @ (ref_xy - mr)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(2)
    D[1, 1] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    return R, mr - R @ me


def ate(ref: np.ndarray, est: np.ndarray) -> dict:
    R, t = align_rigid(est[:, :2], ref[:, :2])
    p = est[:, :2] @ R.T + t
    err = np.hypot(*(p - ref[:, :2]).T)
    dth = math.atan2(R[1, 0], R[0, 0])
    herr = np.degrees(np.abs(wrap(est[:, 2] + dth - ref[:, 2])))
    return {"rmse_m": float(np.sqrt((err**2).mean())), "mean_m": float(err.mean()), "max_m": float(err.max()),
            "heading_rmse_deg": float(np.sqrt((herr**2).mean()))}


def consistency(points: list[np.ndarray], poses: np.ndarray, stamps: np.ndarray, min_dt: float = 20.0,
                radius: float = 0.2, samples: int = 6000, seed: int = 0) -> dict:
    """How far scans lie from the walls that scans ``min_dt`` s or more apart put there (m).

    Every scan's points (its own frame; the pose is that frame's) go into the
    world at its pose. For a seeded sample of points, the points of scans at
    least ``min_dt`` s away in time within ``radius`` are fitted with a line
    (PCA); where they form one (a wall, not a corner or clutter) the sample
    point's distance to it is one residual. A drifted or badly closed pose puts
    its walls beside the others' and scores high; the sensor's own noise sets
    the floor. Blind to a map that is bent smoothly where nothing is seen twice.
    """
    from scipy.spatial import cKDTree

    world, owner = [], []
    for k, (pts, (x, y, th)) in enumerate(zip(points, poses)):
        c, s = math.cos(th), math.sin(th)
        world.append(np.c_[x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]])
        owner.append(np.full(len(pts), k))
    w = np.vstack(world)
    own = np.concatenate(owner)
    stamps = np.asarray(stamps, float)
    tree = cKDTree(w)
    q = np.random.default_rng(seed).choice(len(w), min(samples, len(w)), replace=False)
    res = []
    for qi, nb in zip(q, tree.query_ball_point(w[q], radius)):
        nb = np.asarray(nb, int)
        nb = nb[np.abs(stamps[own[nb]] - stamps[own[qi]]) >= min_dt]
        if len(nb) < 8:
            continue
        p = w[nb]
        c0 = p.mean(axis=0)
        ev, evec = np.linalg.eigh(np.cov((p - c0).T))
        # a line: thin across (10 % of the variance along), and long enough (4 cm std) to have a direction
        if ev[0] < 0.1 * ev[1] and ev[1] > 0.04**2:
            res.append(abs(float((w[qi] - c0) @ evec[:, 0])))
    r = np.array(res)
    if not len(r):
        return {"n": 0, "median_m": math.nan, "mean_m": math.nan, "p90_m": math.nan}
    return {"n": len(r), "median_m": float(np.median(r)), "mean_m": float(r.mean()), "p90_m": float(np.percentile(r, 90))}


def evaluate(t: np.ndarray, ref: np.ndarray, est: np.ndarray, delta_t: float = 1.0, delta_d: float = 10.0) -> dict:
    """All metrics for an estimate given at the reference's timestamps (same order)."""
    i1, j1 = pairs_by_time(t, delta_t)
    i2, j2 = pairs_by_distance(ref, delta_d)
    return {
        f"rel_{delta_t:g}s": relation_errors(ref, est, i1, j1),
        f"rel_{delta_d:g}m": relation_errors(ref, est, i2, j2),
        "ate": ate(ref, est),
    }


def match_by_time(t_ref: np.ndarray, t_est: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Index into t_est of the estimate for each reference time (-1 when none within tol)."""
    order = np.argsort(t_est)
    ts = t_est[order]
    k = np.clip(np.searchsorted(ts, t_ref), 1, max(len(ts) - 1, 1))
    best = np.where(np.abs(ts[k - 1] - t_ref) <= np.abs(ts[np.minimum(k, len(ts) - 1)] - t_ref), k - 1, k)
    best = np.minimum(best, len(ts) - 1)
    ok = np.abs(ts[best] - t_ref) <= tol
    return np.where(ok, order[best], -1)
