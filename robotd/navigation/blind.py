"""What the lidar can no longer see: returns that have come inside its minimum range.

The LDS-01 reports nothing nearer than 0.12 m, and it sits 3 cm behind the middle of a robot
0.105 m in radius: a wall that touches the robot's side or back is inside that blind zone. Stepping
aside against a corridor wall, or into a doorway, brings door jambs right there — where the latest
scan shows nothing — and house runs scraped a jamb that way. So the latest scan's close returns are
kept, in the map frame, and so is each earlier one that has stayed inside the blind zone since, for
up to ``hold_s``; those now inside it are added to what the path follower and the close-quarters
manoeuvres (stepping aside, creeping, backing up) check against.

A remembered return is forgotten as soon as a scan could see it again (it is outside the blind zone
then: that scan shows it if it is still there) — a robot held still 3 s beside a jamb (someone was
against it) forgot it after the 1 s returns used to be kept, and drove its side into it. Returns near
the tracker's people are never kept: a person who brushed past the robot left returns inside the
blind zone that no scan could see again, and the robot stood blocked by them for five episodes. The
age limit is the backstop for what the tracker misses.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class BlindZone:
    def __init__(self, hold_s: float = 10.0, radius: float = 0.6, margin: float = 0.01, person_radius: float = 0.4,
                 max_points: int = 5000) -> None:
        self.hold_s = hold_s  # clock s a return inside the blind zone is remembered at most
        self.radius = radius  # m from the laser: only returns this close are kept
        self.margin = margin  # m beyond the minimum range still treated as blind (the range's own noise)
        self.person_radius = person_radius  # m round a tracked person's centre: their returns are not kept
        self.max_points = max_points  # (a bound, never reached: the blind zone is a 0.13 m disc)
        self._pts = np.zeros((0, 2))
        self._t = np.zeros(0)

    def add(self, pts_map: np.ndarray, ranges: np.ndarray, laser_xy: tuple[float, float], range_min: float,
            stamp: float, people: Sequence[tuple[float, float]] = ()) -> None:
        """One scan: its returns in the map frame, their ranges, where the laser was (map frame), its
        minimum range and time, and the centres of the people the tracker follows."""
        old = self._inside(self._pts, laser_xy, range_min) & (stamp - self._t <= self.hold_s)  # what it could not see
        new = pts_map[ranges <= self.radius]
        pts = np.concatenate([self._pts[old], new])
        t = np.concatenate([self._t[old], np.full(len(new), stamp)])
        for px, py in people:
            far = np.hypot(pts[:, 0] - px, pts[:, 1] - py) > self.person_radius
            pts, t = pts[far], t[far]
        self._pts, self._t = pts[-self.max_points:], t[-self.max_points:]

    def points(self, laser_xy: tuple[float, float], range_min: float, now: float) -> np.ndarray:
        """Remembered returns (map frame) now nearer to the laser at ``laser_xy`` than it can see."""
        return self._pts[self._inside(self._pts, laser_xy, range_min) & (now - self._t <= self.hold_s)]

    def _inside(self, pts: np.ndarray, laser_xy: tuple[float, float], range_min: float) -> np.ndarray:
        return np.hypot(pts[:, 0] - laser_xy[0], pts[:, 1] - laser_xy[1]) < range_min + self.margin

    def clear(self) -> None:
        self._pts, self._t = np.zeros((0, 2)), np.zeros(0)
