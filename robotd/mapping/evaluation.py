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


def align_scans(src: np.ndarray, dst: np.ndarray, guess, iters: int = 40, max_dist: float = 0.25,
                huber: float = 0.03) -> dict | None:
    """Point-to-line ICP of scan ``src`` onto scan ``dst`` (both (k, 2) in their own frames) from ``guess``.

    Returns the pose of ``src``'s frame in ``dst``'s (x, y, theta), the share of ``src``'s points
    within 5 cm of ``dst``'s after alignment (``overlap``) and ``conditioning``: the smallest
    eigenvalue of the normal equations per matched point — near 0 where the scans cannot fix a
    direction (a bare corridor slides along its axis). None when fewer than 20 points match.
    Written out here rather than taken from the mapper on purpose: it is the yardstick the mapper's
    own grid matching is checked against (``direct_check``), so it must share none of its code.
    """
    from scipy.spatial import cKDTree

    if len(src) < 20 or len(dst) < 20:
        return None
    tree = cKDTree(dst)
    # each destination point's line: the principal direction of its 6 nearest neighbours
    d6, nb = tree.query(dst, k=min(6, len(dst)))
    q = dst[nb] - dst[nb].mean(axis=1, keepdims=True)
    ev, evec = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    normal = evec[:, :, 0]
    linear = (ev[:, 0] < 0.05 * np.maximum(ev[:, 1], 1e-12)) & (d6[:, -1] < 0.3)
    T = np.asarray(guess, float).copy()
    H = np.eye(3)
    m = np.zeros(0, bool)
    for _ in range(iters):
        c, s = math.cos(T[2]), math.sin(T[2])
        p = src @ np.array([[c, s], [-s, c]]) + T[:2]
        d, j = tree.query(p)
        m = (d < max_dist) & linear[j]
        if m.sum() < 20:
            return None
        n, pp = normal[j[m]], p[m]
        r = ((pp - dst[j[m]]) * n).sum(axis=1)
        w = np.where(np.abs(r) < huber, 1.0, huber / np.maximum(np.abs(r), 1e-12))
        J = np.stack([n[:, 0], n[:, 1], pp[:, 0] * n[:, 1] - pp[:, 1] * n[:, 0]], axis=1)
        H = J.T @ (J * w[:, None])
        dx = -np.linalg.solve(H + 1e-9 * np.eye(3), J.T @ (w * r))
        c, s = math.cos(dx[2]), math.sin(dx[2])  # applied on the left: rotate about dst's origin, then shift
        T = np.array([c * T[0] - s * T[1] + dx[0], s * T[0] + c * T[1] + dx[1], T[2] + dx[2]])
        if np.abs(dx[:2]).max() < 1e-5 and abs(dx[2]) < 1e-6:
            break
    c, s = math.cos(T[2]), math.sin(T[2])
    d, _ = tree.query(src @ np.array([[c, s], [-s, c]]) + T[:2])
    T[2] = math.atan2(math.sin(T[2]), math.cos(T[2]))
    return {"pose": T, "overlap": float((d < 0.05).mean()),
            "conditioning": float(np.linalg.eigvalsh(H / max(int(m.sum()), 1))[0])}


def direct_check(points: list[np.ndarray], trajectories: dict[str, np.ndarray], i: np.ndarray, j: np.ndarray,
                 min_overlap: float = 0.5, min_conditioning: float = 0.05) -> dict:
    """How far each trajectory's relative poses for pairs (i, j) are from aligning the two scans directly.

    A reference trajectory is a SLAM system's output too: this asks the scans themselves. For each
    pair, scan j is aligned onto scan i (``align_scans``) from every trajectory's relative pose in
    turn; the pair counts only if all starts end at the same pose (1 cm, 0.1°), at least
    ``min_overlap`` of the points agree and the alignment is well conditioned — then that pose is
    the scans' own answer, independent of any trajectory. Per trajectory: the mean and median
    translation (m) and mean rotation (deg) of its relative poses off that answer, and on what
    share of the pairs it is the closest. Which can be no better than the yardstick's own noise
    (~1 cm, a few tenths of a degree on real scans), so this says which trajectory is further
    off, and by how much at least — not how far either is from the truth.
    """
    names = list(trajectories)
    devs: dict[str, list[tuple[float, float]]] = {k: [] for k in names}
    for a, b in zip(np.asarray(i, int), np.asarray(j, int)):
        rel = {k: between(trajectories[k][a][None], trajectories[k][b][None])[0] for k in names}
        sols = [align_scans(points[b], points[a], rel[k]) for k in names]
        if any(s is None for s in sols):
            continue
        T = sols[0]["pose"]
        if any(np.hypot(*(s["pose"][:2] - T[:2])) > 0.01 or abs(float(wrap(s["pose"][2] - T[2]))) > math.radians(0.1) for s in sols):
            continue
        if min(s["overlap"] for s in sols) < min_overlap or sols[0]["conditioning"] < min_conditioning:
            continue
        for k in names:
            e = between(T[None], rel[k][None])[0]
            devs[k].append((float(np.hypot(e[0], e[1])), float(np.degrees(abs(wrap(e[2]))))))
    n = len(devs[names[0]])
    out: dict = {"pairs": int(len(i)), "checked": n}
    if not n:
        return out
    D = np.array([devs[k] for k in names])  # (trajectories, pairs, 2)
    best = np.argmin(D[:, :, 0], axis=0)
    for t, k in enumerate(names):
        out[k] = {"trans_mean_m": float(D[t, :, 0].mean()), "trans_median_m": float(np.median(D[t, :, 0])),
                  "rot_mean_deg": float(D[t, :, 1].mean()), "closest_share": float(np.mean(best == t))}
    return out


def overlapping_pairs(ref: np.ndarray, min_travel: float = 8.0, max_travel: float = 12.0, radius: float = 1.5,
                      max_turn: float = math.radians(45.0), per_pose: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Pairs between ``min_travel`` and ``max_travel`` m of reference path apart that were taken close by,
    facing much the same way (so the two scans can be aligned directly): at most ``per_pose`` per pose."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ref[:, :2], axis=0).T))])
    ii, jj = [], []
    for a in range(len(ref)):
        cand = np.nonzero((s - s[a] >= min_travel) & (s - s[a] <= max_travel))[0]
        cand = cand[(np.hypot(*(ref[cand, :2] - ref[a, :2]).T) < radius) & (np.abs(wrap(ref[cand, 2] - ref[a, 2])) < max_turn)]
        for b in cand[:: max(1, len(cand) // per_pose)][:per_pose]:
            ii.append(a)
            jj.append(int(b))
    return np.array(ii, int), np.array(jj, int)
