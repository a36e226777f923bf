"""Occupancy grid: log-odds hit/miss updates with vectorised ray casting.

Cells live on one infinite lattice with spacing ``resolution`` whose cell
(i, j) covers x ∈ [j·res, (j+1)·res), y ∈ [i·res, (i+1)·res) of the grid's own
frame. A grid stores a window of that lattice, ``offset`` = lattice index of
array cell (0, 0), and grows (with a margin, so it does not reallocate every
scan) when a scan reaches outside it. Because every grid shares the lattice, one
ray cast serves all the grids a scan is inserted into.

Row 0 is the lowest y, as in ROS nav_msgs/OccupancyGrid (the image is flipped
only when written as a PGM/PNG).
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class RayCast:
    """The lattice cells one scan observed: free cells along beams, occupied end points.

    ``miss`` excludes cells that are also hits in the same scan, so a wall cell
    crossed by a neighbouring grazing beam is not cleared by it.
    """

    __slots__ = ("hit", "miss", "bbox", "hit_weight")

    def __init__(self, hit: np.ndarray, miss: np.ndarray, bbox: tuple[int, int, int, int],
                 hit_weight: np.ndarray | None = None) -> None:
        self.hit = hit  # (n, 2) int64 lattice (row, col), unique
        self.miss = miss  # (m, 2) int64 lattice (row, col), unique, disjoint from hit
        self.bbox = bbox  # row0, col0, row1, col1 inclusive over hits, misses and origin
        self.hit_weight = hit_weight  # (n,) in (0, 1] for sub-cell hits; None = all 1


def cast_rays(
    origin: np.ndarray, endpoints: np.ndarray, resolution: float, free_only: np.ndarray | None = None,
    subcell: bool = False,
) -> RayCast:
    """Cast rays from ``origin`` (2,) to ``endpoints`` (k, 2), both in the grid frame.

    ``free_only`` marks beams that carve free space but have no obstacle at
    their end (a "no return" beam shortened to a maximum free length).
    Rays are sampled at half a cell, which visits every cell a ray crosses
    except corner clips — harmless for an occupancy estimate.

    With ``subcell`` an end point is shared among the four cells around it with
    bilinear weights instead of going wholly into the cell that contains it.
    A wall then keeps its sub-cell position in the grid: quantising each hit
    to its cell moves walls by up to half a cell (2.5 cm at 5 cm), and a scan
    matched against such a grid inherits that shift. Submaps used for matching
    are built this way; exported maps are not (their walls stay one cell thick).
    """
    res = resolution
    o = np.asarray(origin, dtype=np.float64)
    d = endpoints - o
    length = np.hypot(d[:, 0], d[:, 1])
    step = 0.5 * res
    # with sub-cell hits the last cells before a wall also carry some of its hit weight;
    # stopping the free space short of the wall keeps other beams (grazing ones, or
    # the same wall seen from elsewhere) from eroding the wall's near side only
    stop = 1.5 * res if subcell else 0.0
    n = np.maximum(((length - stop) / step).astype(np.int64), 0)
    total = int(n.sum())
    if total:
        ray = np.repeat(np.arange(len(n)), n)
        start = np.cumsum(n) - n
        k = np.arange(total) - np.repeat(start, n)
        f = k * step / np.maximum(length[ray], 1e-9)
        # (row, col) of each sample, a column at a time: the same arithmetic as o + d[ray] * f on (n, 2)
        # arrays, without their strided temporaries (this is most of a scan's insertion time)
        miss_cells = np.empty((total, 2), np.int64)
        miss_cells[:, 0] = np.floor((o[1] + d[:, 1][ray] * f) / res)
        miss_cells[:, 1] = np.floor((o[0] + d[:, 0][ray] * f) / res)
    else:
        miss_cells = np.zeros((0, 2), np.int64)
    hit_src = endpoints if free_only is None else endpoints[~free_only]
    hit_cells = np.floor(hit_src[:, ::-1] / res).astype(np.int64)
    if free_only is not None and free_only.any():
        end_free = np.floor(endpoints[free_only][:, ::-1] / res).astype(np.int64)
        miss_cells = np.concatenate([miss_cells, end_free])
    hit_w = None
    if subcell and len(hit_src):
        u = hit_src[:, ::-1] / res - 0.5  # (row, col) relative to cell centres
        base = np.floor(u).astype(np.int64)
        f = u - base
        cells, ws = [], []
        for dr in (0, 1):
            for dc in (0, 1):
                cells.append(base + np.array([dr, dc]))
                ws.append((f[:, 0] if dr else 1 - f[:, 0]) * (f[:, 1] if dc else 1 - f[:, 1]))
        hit_cells = np.concatenate(cells)
        wts = np.concatenate(ws)
        keep = wts > 0.05
        hit_cells, wts = hit_cells[keep], wts[keep]
    allc = np.concatenate([miss_cells, hit_cells, np.floor(o[::-1] / res).astype(np.int64)[None]])
    lo = allc.min(axis=0)
    hi = allc.max(axis=0)
    h, w = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    if len(hit_cells):
        # unique hits as flat indices into the scan's bbox: row-major, the order np.unique(axis=0) gives,
        # at a fifth of its cost (a dense mask, like the misses', costs more than the sort on a wide bbox)
        hit_k = np.unique((hit_cells[:, 0] - lo[0]) * w + (hit_cells[:, 1] - lo[1]))
        hit_u = np.stack([hit_k // w + lo[0], hit_k % w + lo[1]], axis=1)
    else:
        hit_k, hit_u = np.zeros(0, np.int64), hit_cells
    if len(miss_cells):
        # unique + set difference via a dense scratch window over the scan's bbox
        mask = np.zeros((h, w), np.bool_)
        mask[miss_cells[:, 0] - lo[0], miss_cells[:, 1] - lo[1]] = True
        mask.ravel()[hit_k] = False
        rr, cc = np.nonzero(mask)
        miss_u = np.stack([rr + lo[0], cc + lo[1]], axis=1)
    else:
        miss_u = miss_cells
    if subcell and len(hit_u):
        # total weight per cell this scan, capped at one full hit
        h, w = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
        acc = np.zeros((h, w), np.float32)
        np.add.at(acc, (hit_cells[:, 0] - lo[0], hit_cells[:, 1] - lo[1]), wts)
        hit_w = np.minimum(acc[hit_u[:, 0] - lo[0], hit_u[:, 1] - lo[1]], 1.0)
    return RayCast(hit_u, miss_u, (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])), hit_w)


class ProbabilityGrid:
    """A growing log-odds occupancy grid (float32). 0 log-odds with no update = unknown."""

    def __init__(
        self,
        resolution: float = 0.05,
        hit_prob: float = 0.65,
        miss_prob: float = 0.45,
        min_prob: float = 0.12,
        max_prob: float = 0.97,
        margin_m: float = 4.0,
    ) -> None:
        self.resolution = float(resolution)
        self.l_hit = np.float32(logit(hit_prob))
        self.l_miss = np.float32(logit(miss_prob))
        self.l_min = np.float32(logit(min_prob))
        self.l_max = np.float32(logit(max_prob))
        self.margin = max(8, int(round(margin_m / resolution)))
        self.offset = np.zeros(2, np.int64)  # lattice (row, col) of array cell (0, 0)
        self.logodds = np.zeros((0, 0), np.float32)
        self.known = np.zeros((0, 0), np.bool_)
        self.hits = np.zeros((0, 0), np.float32)  # accumulated (sub-cell weighted) hits
        self.looks = np.zeros((0, 0), np.uint16)  # scans that observed the cell (hit or miss), saturating
        self.version = 0
        self._field_cache: tuple[int, float, np.ndarray] | None = None

    # ---- geometry -------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        return self.logodds.shape  # type: ignore[return-value]

    @property
    def origin_xy(self) -> tuple[float, float]:
        """Grid-frame (x, y) of the outer corner of array cell (0, 0)."""
        return float(self.offset[1] * self.resolution), float(self.offset[0] * self.resolution)

    def ensure(self, row0: int, col0: int, row1: int, col1: int) -> None:
        """Grow so lattice cells [row0..row1] × [col0..col1] are inside the array."""
        h, w = self.logodds.shape
        r_lo, c_lo = self.offset
        if h and row0 >= r_lo and col0 >= c_lo and row1 < r_lo + h and col1 < c_lo + w:
            return
        m = self.margin
        if h:
            nr0, nc0 = min(r_lo, row0 - m), min(c_lo, col0 - m)
            nr1, nc1 = max(r_lo + h - 1, row1 + m), max(c_lo + w - 1, col1 + m)
        else:
            nr0, nc0, nr1, nc1 = row0 - m, col0 - m, row1 + m, col1 + m
        lo = np.zeros((nr1 - nr0 + 1, nc1 - nc0 + 1), np.float32)
        kn = np.zeros(lo.shape, np.bool_)
        ht = np.zeros(lo.shape, np.float32)
        lk = np.zeros(lo.shape, np.uint16)
        if h:
            sl = (slice(r_lo - nr0, r_lo - nr0 + h), slice(c_lo - nc0, c_lo - nc0 + w))
            lo[sl], kn[sl], ht[sl], lk[sl] = self.logodds, self.known, self.hits, self.looks
        self.logodds, self.known, self.hits, self.looks = lo, kn, ht, lk
        self.offset = np.array([nr0, nc0], np.int64)

    # ---- updates --------------------------------------------------------------------------

    def insert(self, rays: RayCast) -> None:
        r0, c0, r1, c1 = rays.bbox
        self.ensure(r0, c0, r1, c1)
        lo = self.logodds
        if len(rays.miss):
            rr, cc = rays.miss[:, 0] - self.offset[0], rays.miss[:, 1] - self.offset[1]
            lo[rr, cc] = np.maximum(lo[rr, cc] + self.l_miss, self.l_min)
            self.known[rr, cc] = True
            self._look(rr, cc)
        if len(rays.hit):
            rr, cc = rays.hit[:, 0] - self.offset[0], rays.hit[:, 1] - self.offset[1]
            add = self.l_hit if rays.hit_weight is None else self.l_hit * rays.hit_weight
            lo[rr, cc] = np.minimum(lo[rr, cc] + add, self.l_max)
            self.known[rr, cc] = True
            self.hits[rr, cc] += 1.0 if rays.hit_weight is None else rays.hit_weight
            self._look(rr, cc)
        self.version += 1

    def _look(self, rr: np.ndarray, cc: np.ndarray) -> None:
        lk = self.looks
        full = lk[rr, cc] == np.iinfo(lk.dtype).max
        if full.any():
            # keep the hit frequency when the counter saturates: scale the cell's hits with it
            fr, fc = rr[full], cc[full]
            self.hits[fr, fc] *= 0.5
            lk[fr, fc] //= 2
        lk[rr, cc] += 1

    def insert_scan(self, origin: np.ndarray, endpoints: np.ndarray, free_only: np.ndarray | None = None) -> None:
        self.insert(cast_rays(origin, endpoints, self.resolution, free_only))

    # ---- views ----------------------------------------------------------------------------

    def probability(self, unknown: float = 0.5) -> np.ndarray:
        p = 1.0 / (1.0 + np.exp(-self.logodds))
        p[~self.known] = unknown
        return p.astype(np.float32, copy=False)

    def hit_frequency(self) -> np.ndarray:
        """Per cell, the (sub-cell weighted) hits per scan that observed it, in [0, 1]."""
        return self.hits / np.maximum(self.looks, 1).astype(np.float32)

    def matching_field(self, sigma_cells: float = 1.0) -> np.ndarray:
        """A smooth "is there a surface here" field for scan matching, in [0, 1].

        Each cell's hit *frequency* (sub-cell weighted hits per scan that
        observed the cell), over cells currently believed occupied (so a person
        who walked away stops attracting scans), blurred by a Gaussian of
        ``sigma_cells`` so the matcher's gradient reaches a scan a few cells
        off. A wall hit every time it is seen peaks at about 1/(√(2π)·σ)
        (0.4 at σ = 1 cell). Unknown and free space score 0. Cached per version.

        A frequency, not a hit count: counts grow with every scan of a wall,
        and any squashing that keeps them in [0, 1] then saturates a wall seen
        50 times into a plateau several cells wide, which pulls a scan toward
        wherever plateaus merge (corners, clutter) instead of onto its walls —
        a robot turning on the spot with perfect scans and odometry drifted
        10 cm in 11 s that way. The blurred frequency needs no squashing (it is
        at most 1 already), and any non-linear squashing or clipping of it was
        measured to bias the match again (flattened tops, reweighted points).
        """
        c = self._field_cache
        if c is not None and c[0] == self.version and c[1] == sigma_cells:
            return c[2]
        f = np.where(self.logodds > 0, self.hit_frequency(), np.float32(0)).astype(np.float32)
        if sigma_cells > 0:
            k = 2 * int(math.ceil(3.0 * sigma_cells)) + 1
            f = cv2.GaussianBlur(f, (k, k), sigma_cells, borderType=cv2.BORDER_CONSTANT)
        self._field_cache = (self.version, sigma_cells, f)
        return f

    def to_ros(self) -> np.ndarray:
        """int8 array, ROS OccupancyGrid semantics: -1 unknown, else occupancy % (0..100)."""
        p = 1.0 / (1.0 + np.exp(-self.logodds))
        out = np.rint(p * 100.0).astype(np.int8)
        out[~self.known] = -1
        return out
