"""Submaps: small occupancy grids built by the front end, each from a run of consecutive scans.

Two submaps are active at a time and every scan goes into both, the newer
started halfway through the older, so the front end always matches against a
submap that is well filled yet recent (Cartographer's scheme). A submap is
finished after ``scans_per_submap`` scans; from then on it is frozen and only
the loop closer (and the revisit tracker, see ``slam``) reads it, through a
max-pooled pyramid.

A submap lives in the front end's ``local`` frame; its place in the map is
that of its anchor node (the first scan inserted): after the pose graph moves
the anchor, the submap moves rigidly with it.

Memory: a finished submap is cropped to the cells its scans observed (a
growing grid keeps metres of empty margin), and its loop-closure pyramid —
six float32 copies of the grid, by far the largest thing a submap holds — is
kept only while it is among the ``LoopGridCache``'s most recently used: it is
rebuilt from the grid in about a millisecond when the robot comes back.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from .grid import ProbabilityGrid, RayCast
from .scan_matcher import MatchGrid
from .se2 import compose, inverse

# cells kept around the observed area when a finished grid is cropped: more than the matching
# field's blur reaches (3 σ at σ ≤ 2 cells), so the cropped grid gives the very same field
CROP_PAD = 8


class LoopGridCache:
    """The loop-closure pyramids of at most ``capacity`` finished submaps, least recently used dropped."""

    def __init__(self, capacity: int = 12) -> None:
        self.capacity = capacity
        self._held: OrderedDict[int, Submap] = OrderedDict()
        self.built = 0  # pyramids built (a rebuild after an eviction counts again)

    def touch(self, sm: Submap) -> None:
        self._held[id(sm)] = sm
        self._held.move_to_end(id(sm))
        while len(self._held) > self.capacity:
            _, old = self._held.popitem(last=False)
            old._loop = None

    def __len__(self) -> int:
        return len(self._held)


def crop_to_observed(grid: ProbabilityGrid, pad: int = CROP_PAD) -> None:
    """Shrink ``grid`` in place to the bounding box of its known cells plus ``pad`` cells.

    Every per-cell array of the grid is cropped (whatever arrays the grid
    keeps), so the grid stays a valid, smaller window on the same lattice.
    """
    known = grid.known
    if known.size == 0 or not known.any():
        return
    rows = np.flatnonzero(known.any(axis=1))
    cols = np.flatnonzero(known.any(axis=0))
    h, w = known.shape
    r0, r1 = max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)
    c0, c1 = max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)
    if (r0, c0, r1, c1) == (0, 0, h, w):
        return
    for name, val in list(vars(grid).items()):
        if isinstance(val, np.ndarray) and val.shape == (h, w):
            setattr(grid, name, np.ascontiguousarray(val[r0:r1, c0:c1]))
    grid.offset = grid.offset + np.array([r0, c0], np.int64)
    grid._field_cache = None
    grid.version += 1


class Submap:
    def __init__(self, index: int, anchor_node: int, anchor_local: np.ndarray, resolution: float,
                 cache: LoopGridCache | None = None, **grid_kw) -> None:
        self.index = index
        self.anchor_node = anchor_node
        self.anchor_local = np.asarray(anchor_local, float)
        self.grid = ProbabilityGrid(resolution, **grid_kw)
        self.num_scans = 0
        self.finished = False
        self.nodes: list[int] = []
        self._sum_xy = np.zeros(2)
        self._match: tuple[int, MatchGrid] | None = None
        self._loop: MatchGrid | None = None
        self._loop_key: tuple[float, int] | None = None
        self._cache = cache

    def insert(self, node: int | None, local_pose: np.ndarray, rays: RayCast) -> None:
        """Add a scan; ``node`` None: a scan kept for the front end only (while revisiting), no graph node."""
        self.grid.insert(rays)
        self.num_scans += 1
        if node is not None:
            self.nodes.append(node)
        self._sum_xy += local_pose[:2]

    @property
    def center_local(self) -> np.ndarray:
        return self._sum_xy / max(1, self.num_scans)

    def global_pose(self, anchor_global: np.ndarray) -> np.ndarray:
        """Transform from this submap's (local) frame into the map frame."""
        return compose(anchor_global, inverse(self.anchor_local))

    def match_grid(self, sigma_cells: float, levels: int = 1) -> MatchGrid:
        if self._match is None or self._match[0] != self.grid.version:
            f = self.grid.matching_field(sigma_cells)
            self._match = (self.grid.version, MatchGrid.build(f, self.grid.offset, self.grid.resolution, levels, sigma_cells))
        return self._match[1]

    def finish(self) -> None:
        self.finished = True
        self._match = None  # the front end no longer matches against it
        crop_to_observed(self.grid)

    def loop_grid(self, sigma_cells: float, levels: int) -> MatchGrid:
        key = (sigma_cells, levels)
        if self._loop is None or self._loop_key != key:
            f = self.grid.matching_field(sigma_cells)
            self._loop = MatchGrid.build(f, self.grid.offset, self.grid.resolution, levels, sigma_cells)
            self._loop_key = key
            self._match = None  # the front end no longer needs it
            self.grid._field_cache = None
            if self._cache is not None:
                self._cache.built += 1
        if self._cache is not None:
            self._cache.touch(self)
        return self._loop

    def nbytes(self) -> int:
        """Bytes of array data this submap holds now (grid, cached fields and pyramids)."""
        n = sum(v.nbytes for v in vars(self.grid).values() if isinstance(v, np.ndarray))
        if self.grid._field_cache is not None:
            n += self.grid._field_cache[2].nbytes
        for mg in (self._loop, self._match[1] if self._match else None):
            if mg is not None:
                n += mg.field.nbytes + sum(p.nbytes for p in mg.pyramid or [])
        return n
