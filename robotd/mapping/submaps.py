"""Submaps: small occupancy grids built by the front end, each from a run of consecutive scans.

Two submaps are active at a time and every scan goes into both, the newer
started halfway through the older, so the front end always matches against a
submap that is well filled yet recent (Cartographer's scheme). A submap is
finished after ``scans_per_submap`` scans; from then on it is frozen and only
the loop closer reads it, through a max-pooled pyramid built once.

A submap lives in the front end's ``local`` frame; its place in the map is
that of its anchor node (the first scan inserted): after the pose graph moves
the anchor, the submap moves rigidly with it.
"""

from __future__ import annotations

import numpy as np

from .grid import ProbabilityGrid, RayCast
from .scan_matcher import MatchGrid
from .se2 import compose, inverse


class Submap:
    def __init__(self, index: int, anchor_node: int, anchor_local: np.ndarray, resolution: float, **grid_kw) -> None:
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

    def insert(self, node: int, local_pose: np.ndarray, rays: RayCast) -> None:
        self.grid.insert(rays)
        self.num_scans += 1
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
            self._match = (self.grid.version, MatchGrid.build(f, self.grid.offset, self.grid.resolution, levels))
        return self._match[1]

    def finish(self) -> None:
        self.finished = True

    def loop_grid(self, sigma_cells: float, levels: int) -> MatchGrid:
        if self._loop is None:
            f = self.grid.matching_field(sigma_cells)
            self._loop = MatchGrid.build(f, self.grid.offset, self.grid.resolution, levels)
            self._match = None  # the front end no longer needs it
            self.grid._field_cache = None
        return self._loop
