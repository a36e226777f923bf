"""What the lidar can no longer see: returns that have come inside its minimum range.

The LDS-01 reports nothing nearer than 0.12 m, and it sits 3 cm behind the middle of a robot
0.105 m in radius: a wall that touches the robot's side or back is inside that blind zone. Stepping
aside against a corridor wall, or into a doorway, brings door jambs right there — where the latest
scan shows nothing — and house runs scraped a jamb that way. So the close returns of the last second's
scans are kept, in the map frame, and those now inside the blind zone are added to what the
close-quarters manoeuvres (stepping aside, creeping, backing up) check against. Only those: anything
outside the blind zone is in the latest scan if it is still there, and remembering more would leave
trails of people who have walked on.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class BlindZone:
    def __init__(self, keep_s: float = 1.0, radius: float = 0.6, margin: float = 0.01) -> None:
        self.keep_s = keep_s  # clock s a scan's close returns are remembered
        self.radius = radius  # m from the laser: only returns this close are kept
        self.margin = margin  # m beyond the minimum range still treated as blind (the range's own noise)
        self._scans: deque[tuple[float, np.ndarray]] = deque()

    def add(self, pts_map: np.ndarray, ranges: np.ndarray, stamp: float) -> None:
        """One scan's returns in the map frame and their ranges from the laser."""
        self._scans.append((stamp, pts_map[ranges <= self.radius]))
        while self._scans and stamp - self._scans[0][0] > self.keep_s:
            self._scans.popleft()

    def points(self, laser_xy: tuple[float, float], range_min: float, now: float) -> np.ndarray:
        """Remembered returns (map frame) now nearer to the laser at ``laser_xy`` than it can see."""
        kept = [p for t, p in self._scans if now - t <= self.keep_s and len(p)]
        if not kept:
            return np.zeros((0, 2))
        pts = np.concatenate(kept)
        d = np.hypot(pts[:, 0] - laser_xy[0], pts[:, 1] - laser_xy[1])
        return pts[d < range_min + self.margin]

    def clear(self) -> None:
        self._scans.clear()
