"""What the lidar can no longer see: returns that have come inside its minimum range.

The LDS-01 reports nothing nearer than 0.12 m, and it sits 3 cm behind the middle of a robot
0.105 m in radius: a wall that touches the robot's side or back is inside that blind zone. Stepping
aside against a corridor wall, or into a doorway, brings door jambs right there — where the latest
scan shows nothing — and house runs scraped a jamb that way. So the latest scan's close returns are
kept, in the map frame, and so is every earlier one that has been inside the blind zone ever since;
those now inside it are added to what the path follower and the close-quarters manoeuvres (stepping
aside, creeping, backing up) check against.

A remembered return is forgotten as soon as a scan could see it again (it is outside the blind zone
then: that scan shows it if it is still there), not after a time: a robot that waited 3 s beside a
jamb (someone was against it) forgot the jamb after the 1 s it used to be kept, and drove its side into
it. Nothing is kept that a scan could have seen, so people who walk on leave no trail.
"""

from __future__ import annotations

import numpy as np


class BlindZone:
    def __init__(self, radius: float = 0.6, margin: float = 0.01, max_points: int = 5000) -> None:
        self.radius = radius  # m from the laser: only returns this close are kept
        self.margin = margin  # m beyond the minimum range still treated as blind (the range's own noise)
        self.max_points = max_points  # (a bound, never reached: the blind zone is a 0.13 m disc)
        self._pts = np.zeros((0, 2))

    def add(self, pts_map: np.ndarray, ranges: np.ndarray, laser_xy: tuple[float, float], range_min: float) -> None:
        """One scan: its returns in the map frame, their ranges and where the laser was (map frame)."""
        kept = self._pts[self._inside(self._pts, laser_xy, range_min)]  # what this scan could not see
        self._pts = np.concatenate([kept, pts_map[ranges <= self.radius]])[-self.max_points:]

    def points(self, laser_xy: tuple[float, float], range_min: float) -> np.ndarray:
        """Remembered returns (map frame) now nearer to the laser at ``laser_xy`` than it can see."""
        return self._pts[self._inside(self._pts, laser_xy, range_min)]

    def _inside(self, pts: np.ndarray, laser_xy: tuple[float, float], range_min: float) -> np.ndarray:
        return np.hypot(pts[:, 0] - laser_xy[0], pts[:, 1] - laser_xy[1]) < range_min + self.margin

    def clear(self) -> None:
        self._pts = np.zeros((0, 2))
