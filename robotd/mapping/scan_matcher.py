"""Scan matching: correlative search (Olson 2009) then sub-cell Gauss–Newton refinement.

``MatchGrid`` is what a scan is matched against: a smooth occupancy field
(``ProbabilityGrid.matching_field``) and, for wide searches, a pyramid of
max-pooled copies. Level L of the pyramid holds, at each cell, the maximum of
the field over the 2^L × 2^L block of cells starting there, so the score of a
scan with its translation anywhere in such a block is bounded by one lookup
per point — the bound that makes branch-and-bound exact (Olson, "Real-time
correlative scan matching", ICRA 2009; Hess et al., ICRA 2016).

``correlative_search`` is that branch-and-bound, best-first and vectorised: a
batch of the most promising candidates is expanded per step, and the search
ends when no remaining bound beats the best exact score. With ``levels=1`` it
degenerates to the exhaustive fine search the front end uses in its small window.

``refine`` polishes the result to sub-cell accuracy by Gauss–Newton on the
bicubically interpolated field, with a prior (the odometry prediction) that
keeps corridor-like scans from sliding (as Hector SLAM and Cartographer's
Ceres matcher do).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .se2 import wrap


def field_scale(sigma_cells: float) -> float:
    """What a matching field's values are multiplied by to give a score: 1 on a wall hit every time it is seen.

    ``ProbabilityGrid.matching_field`` peaks at 1/(√(2π)·σ) on such a wall (the
    Gaussian blur spreads a one-cell line); scores and their thresholds are
    kept on that scale so they do not depend on the blur.
    """
    return math.sqrt(2.0 * math.pi) * sigma_cells if sigma_cells > 0 else 1.0


@dataclass
class MatchGrid:
    field: np.ndarray  # float32 (h, w), values in [0, 1]
    offset: tuple[int, int]  # lattice (row, col) of field[0, 0]
    resolution: float
    pyramid: list[np.ndarray] | None = None  # padded by one zero cell on every side
    score_scale: float = 1.0  # field value × this = score (see field_scale)

    @classmethod
    def build(cls, field: np.ndarray, offset, resolution: float, levels: int = 1,
              sigma_cells: float = 1.0) -> MatchGrid:
        """``sigma_cells``: the blur ``field`` was made with (it sets the score scale)."""
        pyr = [np.pad(field, 1)]
        for lev in range(1, levels):
            s = 1 << (lev - 1)
            p = pyr[-1]
            q = p.copy()
            # max over [r, r+2s) x [c, c+2s) from four blocks of size s; zero beyond the edge
            q[:-s, :] = np.maximum(q[:-s, :], p[s:, :])
            q2 = q.copy()
            q2[:, :-s] = np.maximum(q2[:, :-s], q[:, s:])
            pyr.append(q2)
        return cls(field, (int(offset[0]), int(offset[1])), float(resolution), pyr, field_scale(sigma_cells))


def coarse_grid(frequency: np.ndarray, offset, resolution: float, factor: int, levels: int,
                sigma_cells: float = 1.0) -> MatchGrid:
    """A MatchGrid ``factor`` times coarser: each cell the largest hit frequency of the fine cells
    it covers (a thin wall stays a wall), blurred by ``sigma_cells`` coarse cells.

    A whole-map search at every heading is cheap on it: factor² fewer translations and a
    factor times larger angular step; the fine grid then only refines its few best peaks.
    """
    r0, c0 = int(offset[0]), int(offset[1])
    pad_r, pad_c = r0 % factor, c0 % factor  # align coarse cells to the lattice (so offsets divide)
    h, w = frequency.shape
    H, W = -(-(h + pad_r) // factor), -(-(w + pad_c) // factor)
    f = np.zeros((H * factor, W * factor), np.float32)
    f[pad_r : pad_r + h, pad_c : pad_c + w] = frequency
    f = f.reshape(H, factor, W, factor).max(axis=(1, 3))
    if sigma_cells > 0:
        k = 2 * int(math.ceil(3.0 * sigma_cells)) + 1
        f = cv2.GaussianBlur(f, (k, k), sigma_cells, borderType=cv2.BORDER_CONSTANT)
    return MatchGrid.build(f, ((r0 - pad_r) // factor, (c0 - pad_c) // factor), resolution * factor, levels, sigma_cells)


def voxel_filter(pts: np.ndarray, size: float) -> np.ndarray:
    """One point per ``size`` square (the first one), so dense near-range returns do not dominate."""
    if len(pts) == 0:
        return pts
    key = np.floor(pts / size).astype(np.int64)
    _, idx = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
    return pts[np.sort(idx)]


def angular_step(pts: np.ndarray, resolution: float) -> float:
    """Olson's step: the farthest (90th percentile) point moves at most one cell per step."""
    if len(pts) == 0:
        return math.radians(1.0)
    r = float(np.percentile(np.hypot(pts[:, 0], pts[:, 1]), 90))
    r = max(r, 3.0 * resolution)
    step = math.acos(max(-1.0, 1.0 - resolution * resolution / (2.0 * r * r)))
    return float(np.clip(step, math.radians(0.1), math.radians(2.0)))


@dataclass
class SearchResult:
    pose: np.ndarray  # (3,) in the grid frame
    score: float  # mean field value at the points × the grid's score_scale (≈ 1: every point on a wall)


def correlative_search(
    grid: MatchGrid,
    pts: np.ndarray,
    center: np.ndarray,
    lin_window: float,
    ang_window: float,
    min_score: float = 0.0,
    ang_step: float | None = None,
    batch: int = 256,
    cost_trans: float = 0.0,
    cost_rot: float = 0.0,
    exclude: list[tuple[float, float, float, float, float]] | None = None,
) -> SearchResult | None:
    """Best pose within ±lin_window (m) and ±ang_window (rad) of ``center``, or None below ``min_score``.

    ``cost_trans`` (1/m²) and ``cost_rot`` (1/rad²): a candidate's score is multiplied by
    exp(−(cost_trans·|Δt|² + cost_rot·Δθ²)), Δ its offset from ``center`` (Cartographer's
    real-time matcher does the same), so where the scan alone cannot tell candidates apart
    — along a corridor — the one nearest the prediction wins instead of an arbitrary
    lattice point a cell or two away. Applied to leaves only: the factor is ≤ 1, so an
    inner node's unpenalised score still bounds its leaves and the search stays exact.

    ``exclude``: zones (x, y, θ, radius m, angle rad); poses within both of a zone's (x, y, θ)
    are not candidates — the best pose *elsewhere*, which says whether a match is one of
    several look-alikes. Nodes wholly inside a zone are pruned, so it costs little.
    """
    assert grid.pyramid is not None
    levels = len(grid.pyramid)
    res = grid.resolution
    k = len(pts)
    if k == 0:
        return None
    step = ang_step if ang_step is not None else angular_step(pts, res)
    na = int(math.ceil(ang_window / step))
    thetas = center[2] + np.arange(-na, na + 1) * step
    c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
    wx = center[0] + c * pts[:, 0] - s * pts[:, 1]
    wy = center[1] + s * pts[:, 0] + c * pts[:, 1]
    # +1: the pyramid is padded by one cell
    rows = (np.floor(wy / res) - (grid.offset[0] - 1)).astype(np.int32)
    cols = (np.floor(wx / res) - (grid.offset[1] - 1)).astype(np.int32)
    nw = int(math.ceil(lin_window / res))
    h, w = grid.pyramid[0].shape
    flat = [p.ravel() for p in grid.pyramid]
    inv_k = np.float32(grid.score_scale / k)
    penalised = cost_trans > 0 or cost_rot > 0
    dth2 = (np.arange(-na, na + 1) * step) ** 2

    def score(a, dy, dx, lev):
        rr = rows[a] + dy[:, None].astype(np.int32)
        np.clip(rr, 0, h - 1, out=rr)
        cc = cols[a] + dx[:, None].astype(np.int32)
        np.clip(cc, 0, w - 1, out=cc)
        rr *= w
        rr += cc
        sc = np.take(flat[lev], rr).sum(axis=1, dtype=np.float32) * inv_k
        if penalised and lev == 0:
            d2 = (dx.astype(np.float64) ** 2 + dy.astype(np.float64) ** 2) * (res * res)
            sc = sc * np.exp(-(cost_trans * d2 + cost_rot * dth2[a])).astype(np.float32)
        return sc

    def outside(a, dy, dx, lev):
        """Which nodes have a pose outside ``exclude`` (all of them without one)."""
        ok = np.ones(len(a), bool)
        span = ((1 << lev) - 1) * res
        for ex, ey, eth, er, eang in exclude or ():
            x0, y0 = center[0] + dx * res - ex, center[1] + dy * res - ey
            far_x = np.maximum(np.abs(x0), np.abs(x0 + span))  # the block's farthest corner
            far_y = np.maximum(np.abs(y0), np.abs(y0 + span))
            ok &= ~((np.abs(wrap(thetas[a] - eth)) < eang) & (np.hypot(far_x, far_y) < er))
        return ok

    top = levels - 1
    S = 1 << top
    offs = np.arange(-nw, nw + 1, S)
    A, DY, DX = np.meshgrid(np.arange(len(thetas)), offs, offs, indexing="ij")
    ca, cdy, cdx = A.ravel(), DY.ravel(), DX.ravel()
    clev = np.full(ca.shape, top)
    if exclude is not None:
        ok = outside(ca, cdy, cdx, clev)
        ca, cdy, cdx, clev = ca[ok], cdy[ok], cdx[ok], clev[ok]
    # score in chunks to bound memory (candidates × points)
    chunk = max(1, 400_000 // k)
    csc = np.concatenate([score(ca[i : i + chunk], cdy[i : i + chunk], cdx[i : i + chunk], top) for i in range(0, len(ca), chunk)])
    best_score, best = -1.0, None
    floor_score = min_score
    while len(ca):
        keep = csc > max(floor_score, best_score)
        ca, cdy, cdx, clev, csc = ca[keep], cdy[keep], cdx[keep], clev[keep], csc[keep]
        if not len(ca):
            break
        if len(ca) > batch:
            sel = np.argpartition(-csc, batch)[:batch]
            rest = np.ones(len(ca), bool)
            rest[sel] = False
        else:
            sel = np.arange(len(ca))
            rest = np.zeros(len(ca), bool)
        sa, sdy, sdx, slev, ssc = ca[sel], cdy[sel], cdx[sel], clev[sel], csc[sel]
        ca, cdy, cdx, clev, csc = ca[rest], cdy[rest], cdx[rest], clev[rest], csc[rest]
        leaf = slev == 0
        if leaf.any():
            i = int(np.argmax(np.where(leaf, ssc, -1.0)))
            if ssc[i] > best_score:
                best_score, best = float(ssc[i]), (int(sa[i]), int(sdy[i]), int(sdx[i]))
        inner = ~leaf
        if inner.any():
            pa, pdy, pdx, plev = sa[inner], sdy[inner], sdx[inner], slev[inner] - 1
            half = 1 << plev
            na_ = []
            for oy in (0, 1):
                for ox in (0, 1):
                    na_.append((pa, pdy + oy * half, pdx + ox * half, plev))
            ka = np.concatenate([t[0] for t in na_])
            kdy = np.concatenate([t[1] for t in na_])
            kdx = np.concatenate([t[2] for t in na_])
            klev = np.concatenate([t[3] for t in na_])
            ok = (kdy <= nw) & (kdx <= nw)
            if exclude is not None:
                ok &= outside(ka, kdy, kdx, klev)
            ka, kdy, kdx, klev = ka[ok], kdy[ok], kdx[ok], klev[ok]
            ksc = np.empty(len(ka))
            for lev in np.unique(klev):
                m = klev == lev
                ksc[m] = score(ka[m], kdy[m], kdx[m], int(lev))
            ca = np.concatenate([ca, ka])
            cdy = np.concatenate([cdy, kdy])
            cdx = np.concatenate([cdx, kdx])
            clev = np.concatenate([clev, klev])
            csc = np.concatenate([csc, ksc])
    if best is None:
        return None
    a, dy, dx = best
    return SearchResult(np.array([center[0] + dx * res, center[1] + dy * res, wrap(thetas[a])]), best_score)


_TAPS = np.arange(-1, 3)


def _cubic_weights(t: np.ndarray):
    """Catmull–Rom weights (and their derivatives) of taps −1, 0, 1, 2 at fraction t."""
    t2, t3 = t * t, t * t * t
    # filled column by column: np.stack's overhead was a third of this function's time (the refinement
    # calls it twice per iteration); the arithmetic is unchanged to the last bit
    w, dw = np.empty((len(t), 4)), np.empty((len(t), 4))
    w[:, 0], w[:, 1], w[:, 2], w[:, 3] = -t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2
    dw[:, 0], dw[:, 1], dw[:, 2], dw[:, 3] = -3 * t2 + 4 * t - 1, 9 * t2 - 10 * t, -9 * t2 + 8 * t + 1, 3 * t2 - 2 * t
    w *= 0.5
    dw *= 0.5
    return w, dw


def interpolate_field(field: np.ndarray, offset, res: float, x: np.ndarray, y: np.ndarray):
    """Field value and gradient (per metre) at points, bicubic (Catmull–Rom) between cell centres.

    Bicubic rather than bilinear: bilinear interpolation is piecewise linear, so
    its maxima sit on cell centres and a matcher climbing it stops up to half a
    cell from the true optimum; a cubic has curvature inside the cell.
    """
    h, w = field.shape
    u = x / res - offset[1] - 0.5
    v = y / res - offset[0] - 0.5
    j0 = np.floor(u).astype(np.int64)
    i0 = np.floor(v).astype(np.int64)
    a = u - j0
    b = v - i0
    # (np.minimum/np.maximum, not np.clip, and one flat gather: the same cells, for less overhead)
    cols = np.minimum(np.maximum(j0[:, None] + _TAPS, 0), w - 1)
    rows = np.minimum(np.maximum(i0[:, None] + _TAPS, 0), h - 1)
    patch = field.ravel().take(rows[:, :, None] * w + cols[:, None, :])  # (k, 4 rows, 4 cols)
    wx, dwx = _cubic_weights(a)
    wy, dwy = _cubic_weights(b)
    along_x = np.einsum("kij,kj->ki", patch, wx)
    dalong_x = np.einsum("kij,kj->ki", patch, dwx)
    val = np.einsum("ki,ki->k", along_x, wy)
    du = np.einsum("ki,ki->k", dalong_x, wy)
    dv = np.einsum("ki,ki->k", along_x, dwy)
    return val, du / res, dv / res


@dataclass
class RefineResult:
    pose: np.ndarray
    score: float  # mean field value at the refined pose × score_scale
    hessian: np.ndarray  # 3x3 information of the scan term alone, in score units (for gating)


def prior_weight(w_ref: float, step: float, sigma0: float, sigma_per_m: float, ref_step: float = 0.8) -> float:
    """The translation weight of the odometry prior for a scan ``step`` m from the last matched one:
    odometry's error grows with distance driven (σ = σ₀ + σ_per_m·step), so short steps get a firmer
    prior; normalised so that a ``ref_step`` step keeps ``w_ref``. ``sigma0`` 0 (or an unknown step):
    ``w_ref`` whatever the step. Where the scan cannot place itself (along a bare corridor) the prior is
    all that holds the pose; too weak, and the map's own scan positions pull it back every step."""
    if sigma0 <= 0 or not math.isfinite(step):
        return w_ref
    return w_ref * (sigma0 + sigma_per_m * ref_step) / (sigma0 + sigma_per_m * step)


def refine(
    grid: MatchGrid,
    pts: np.ndarray,
    init: np.ndarray,
    prior: np.ndarray | None = None,
    w_trans: float = 0.0,
    w_rot: float = 0.0,
    iters: int = 12,
) -> RefineResult:
    """Gauss–Newton (Levenberg–Marquardt damped) on Σ(1 − F(T·p))²/k + prior terms.

    ``w_trans`` (1/m) and ``w_rot`` (1/rad) weight the distance to ``prior``;
    they are small so the scan decides wherever it has structure.
    """
    field, off, res = grid.field, grid.offset, grid.resolution
    k = max(len(pts), 1)
    sw = 1.0 / math.sqrt(k)
    px, py = pts[:, 0], pts[:, 1]
    prior = init if prior is None else prior

    def evaluate(p):
        c, s = math.cos(p[2]), math.sin(p[2])
        x = p[0] + c * px - s * py
        y = p[1] + s * px + c * py
        val, gx, gy = interpolate_field(field, off, res, x, y)
        r = sw * (1.0 - val)
        dxdt = -s * px - c * py
        dydt = c * px - s * py
        J = np.empty((len(px), 3))
        J[:, 0], J[:, 1], J[:, 2] = gx, gy, gx * dxdt + gy * dydt
        J *= -sw
        rp = np.array([w_trans * (p[0] - prior[0]), w_trans * (p[1] - prior[1]), w_rot * wrap(p[2] - prior[2])])
        return r, J, rp, float(val.mean()) * grid.score_scale

    pose = np.array(init, dtype=float)
    r, J, rp, sc = evaluate(pose)
    cost = float(r @ r + rp @ rp)
    lam = 1e-3
    Jp = np.diag([w_trans, w_trans, w_rot])
    for _ in range(iters):
        H = J.T @ J + Jp.T @ Jp
        g = J.T @ r + Jp.T @ rp
        try:
            delta = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
        except np.linalg.LinAlgError:
            break
        cand = pose + delta
        cand[2] = wrap(cand[2])
        r2, J2, rp2, sc2 = evaluate(cand)
        cost2 = float(r2 @ r2 + rp2 @ rp2)
        if cost2 < cost:
            pose, r, J, rp, sc, cost = cand, r2, J2, rp2, sc2, cost2
            lam = max(lam * 0.3, 1e-6)
            if abs(delta[0]) < 1e-4 and abs(delta[1]) < 1e-4 and abs(delta[2]) < 1e-4:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    return RefineResult(pose, sc, J.T @ J / (sw * sw) * grid.score_scale**2)
