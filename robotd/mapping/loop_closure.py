"""Loop closure: find where the current scan sits in an old, finished submap.

A branch-and-bound correlative search over the submap's max-pooled pyramid
covers a wide window (metres, tens of degrees) around where the pose graph
currently believes the scan is; Gauss–Newton then refines the best candidate.
A match becomes a pose-graph constraint only if it is both good (mean field
score at the scan points) and unambiguous: the response's covariance — from
the refined match's Hessian scaled by its residual — must be small in every
direction, which rejects long featureless corridors where a scan fits
equally well anywhere along the corridor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .scan_matcher import MatchGrid, correlative_search, refine
from .submaps import Submap


@dataclass
class LoopClosureConfig:
    lin_window: float = 3.0  # m, ± around the guess
    ang_window: float = math.radians(20.0)
    min_score: float = 0.55  # mean field value at scan points
    max_std_xy: float = 0.03  # m, largest translational std of the response
    max_std_theta: float = math.radians(1.0)
    min_eigen_ratio: float = 0.15  # smallest/largest curvature of the translational response
    ambiguity_radius: float = 3.0  # m: the response is probed this far around the best pose…
    ambiguity_min_dist: float = 0.25  # m: …and any other pose this far away that scores…
    ambiguity_margin: float = 0.08  # …within this fraction of the best rejects the match
    levels: int = 6  # pyramid levels: 2^5 cells = 1.6 m blocks at 5 cm
    voxel: float = 0.08  # m, scan subsampling for the search
    field_sigma: float = 1.0  # cells


@dataclass
class LoopMatch:
    pose: np.ndarray  # the scan's pose in the submap's frame
    score: float
    std_xy: float
    std_theta: float


class LoopCloser:
    def __init__(self, cfg: LoopClosureConfig | None = None) -> None:
        self.cfg = cfg or LoopClosureConfig()
        self.tried = 0
        self.accepted = 0
        self.rejected: dict[str, int] = {}

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def match(self, submap: Submap, pts_search: np.ndarray, pts_refine: np.ndarray, guess: np.ndarray,
              lin_window: float | None = None, ang_window: float | None = None) -> LoopMatch | None:
        """The scan's pose in ``submap`` near ``guess``, or None when a gate rejects it.

        ``lin_window`` / ``ang_window`` narrow the search below the configured one when
        the caller knows the pose is no further off (the drift since the last loop
        correction): the search then costs a fraction.
        """
        c = self.cfg
        self.tried += 1
        lin = c.lin_window if lin_window is None else min(lin_window, c.lin_window)
        ang = c.ang_window if ang_window is None else min(ang_window, c.ang_window)
        mg = submap.loop_grid(c.field_sigma, c.levels)
        found = correlative_search(mg, pts_search, guess, lin, ang, min_score=c.min_score)
        if found is None:
            self._reject("score")
            return None
        ref = refine(mg, pts_refine, found.pose)
        if ref.score < c.min_score:
            self._reject("score")
            return None
        # residual variance per point → covariance of the estimate
        k = max(len(pts_refine), 1)
        sigma2 = max((1.0 - ref.score) ** 2, 1e-4)
        try:
            cov = np.linalg.inv(ref.hessian + 1e-9 * np.eye(3)) * sigma2
        except np.linalg.LinAlgError:
            self._reject("singular")
            return None
        hxy = np.linalg.eigvalsh(ref.hessian[:2, :2])
        if hxy[0] < c.min_eigen_ratio * hxy[1]:
            self._reject("degenerate")  # a corridor: the scan slides along it
            return None
        # the look-alike probe keeps its full radius however narrow the window: a twin metres away
        # cannot be chosen, but it says the place repeats, and such matches were worse (house sim:
        # probing only twice the window let 2 more edges in, 10 m relations 0.048 -> 0.052-0.058 m)
        if has_twin(mg, pts_search, ref.pose, found.score, c.ambiguity_radius, c.ambiguity_min_dist, c.ambiguity_margin):
            self._reject("ambiguous")
            return None
        ev = np.linalg.eigvalsh(cov[:2, :2])
        std_xy = float(math.sqrt(max(ev.max(), 0.0)))
        std_t = float(math.sqrt(max(cov[2, 2], 0.0)))
        if std_xy > c.max_std_xy or std_t > c.max_std_theta:
            self._reject("covariance")
            return None
        self.accepted += 1
        return LoopMatch(ref.pose, ref.score, std_xy, std_t)


def has_twin(mg: MatchGrid, pts: np.ndarray, pose: np.ndarray, best: float, radius: float,
             min_dist: float = 0.25, margin: float = 0.08) -> bool:
    """Does another translation, ``min_dist``–``radius`` m from ``pose``, explain the scan about as well?

    The curvature test sees only the neighbourhood of the optimum; a corridor
    with a door every few metres, or a row of identical offices, gives a sharp
    peak that is nevertheless one of several. Probing the exact score on a
    two-cell lattice around the match finds such twins (within ``margin`` of
    the better of the score there and ``best``).
    """
    res = mg.resolution
    p0 = mg.pyramid[0]
    h, w = p0.shape
    step = 2
    n = int(radius / (res * step))
    cth, sth = math.cos(pose[2]), math.sin(pose[2])
    wx = pose[0] + cth * pts[:, 0] - sth * pts[:, 1]
    wy = pose[1] + sth * pts[:, 0] + cth * pts[:, 1]
    rows = np.floor(wy / res).astype(np.int64) - mg.offset[0] + 1
    cols = np.floor(wx / res).astype(np.int64) - mg.offset[1] + 1
    here = p0[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)].mean() * mg.score_scale
    need = (1.0 - margin) * max(here, best)
    flat = p0.ravel()

    def mean_at(grid_flat: np.ndarray, dy: np.ndarray, dx: np.ndarray) -> np.ndarray:
        rr = np.minimum(np.maximum(rows[None, :] + dy[:, None], 0), h - 1)
        cc = np.minimum(np.maximum(cols[None, :] + dx[:, None], 0), w - 1)
        rr *= w
        rr += cc
        return grid_flat.take(rr).mean(axis=1) * mg.score_scale

    # Branch and bound, with the same answer as probing every lattice offset: blocks of B × B offsets
    # are scored first on a grid whose cells hold the maximum over the block's reach (an upper bound on
    # every offset in it, clipped edges included), and only blocks whose bound reaches ``need`` are
    # probed offset by offset. Most of a map is nowhere near a twin, so most blocks go at once.
    B = 4
    span = step * (B - 1) + 1  # cells one block of offsets reaches, per axis
    bound = cv2.dilate(p0, np.ones((span, span), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT,
                       borderValue=0).ravel()
    starts = np.arange(-n, n + 1, B) * step
    by, bx = (a.ravel() for a in np.meshgrid(starts, starts, indexing="ij"))
    ub = mean_at(bound, by, bx)
    for k in np.nonzero(ub >= need - 1e-6)[0]:
        offs_y = np.arange(by[k], min(by[k] + B * step, n * step + 1), step)
        offs_x = np.arange(bx[k], min(bx[k] + B * step, n * step + 1), step)
        dy, dx = (a.ravel() for a in np.meshgrid(offs_y, offs_x, indexing="ij"))
        far = np.hypot(dx, dy) * res >= min_dist
        if far.any() and mean_at(flat, dy[far], dx[far]).max() >= need:
            return True
    return False
