"""A tiny 2D world of line segments and an ideal ray-cast lidar, for mapper tests and demos.

Independent of the full simulator (drivers/sim) so the mapper's tests run with
nothing else; the scans it makes are exact (optionally with Gaussian range noise).
"""

from __future__ import annotations

import numpy as np

from .se2 import compose


def box(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float, float, float]]:
    return [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


def loop_world() -> np.ndarray:
    """A 12 m × 9 m room with a 6 m × 3 m block in the middle (a loop around it) and clutter."""
    segs = box(0, 0, 12, 9) + box(3, 3, 9, 6)
    segs += box(1.0, 7.2, 1.6, 7.8) + box(10.2, 1.0, 10.9, 1.5) + box(5.5, 0.0, 5.8, 0.9)
    segs += [(12, 4.0, 11.0, 4.0), (0.0, 2.0, 0.8, 2.4), (7.0, 9.0, 7.0, 8.2), (3.0, 7.5, 4.5, 7.5)]
    # door frames and cupboards along the walls, irregularly spaced, so that no stretch of
    # corridor looks like the next (a bare corridor fixes nothing along its length)
    for x in (2.2, 3.9, 7.3, 8.6):
        segs += box(x, 0.0, x + 0.25, 0.18) + box(x + 0.4, 8.82, x + 0.7, 9.0)
    for y in (3.4, 5.9, 6.8):
        segs += box(0.0, y, 0.2, y + 0.3) + box(11.8, y - 1.0, 12.0, y - 0.75)
    for x in (4.1, 6.6, 8.1):
        segs += box(x, 2.8, x + 0.3, 3.0) + box(x - 0.5, 6.0, x - 0.3, 6.2)
    for y in (3.8, 5.1):
        segs += box(2.8, y, 3.0, y + 0.25) + box(9.0, y + 0.4, 9.2, y + 0.6)
    return np.array(segs, float)


def raycast(segments: np.ndarray, pose, angles: np.ndarray, max_range: float, rng=None, noise: float = 0.0) -> np.ndarray:
    """Ranges from ``pose`` along ``angles`` (laser frame); 0.0 where nothing is within max_range."""
    ox, oy, th = float(pose[0]), float(pose[1]), float(pose[2])
    dx = np.cos(angles + th)[:, None]
    dy = np.sin(angles + th)[:, None]
    ax, ay, bx, by = (segments[:, i][None, :] for i in range(4))
    ex, ey = bx - ax, by - ay
    den = dx * ey - dy * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((ax - ox) * ey - (ay - oy) * ex) / den
        u = ((ax - ox) * dy - (ay - oy) * dx) / den
    ok = (np.abs(den) > 1e-12) & (t > 1e-6) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf).min(axis=1)
    if rng is not None and noise > 0:
        t = t + rng.normal(0.0, noise, t.shape)
    return np.where(t < max_range, t, 0.0)


def points_from_ranges(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    ok = ranges > 0
    return np.stack([ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])], axis=1)


def drive_loop(laps: float = 1.0, step: float = 0.1) -> np.ndarray:
    """Ground-truth poses around the block of ``loop_world`` (counter-clockwise, rounded corners)."""
    corners = np.array([[1.5, 1.5], [10.5, 1.5], [10.5, 7.5], [1.5, 7.5]])
    pts = []
    for k in range(int(np.ceil(4 * laps))):
        a, b = corners[k % 4], corners[(k + 1) % 4]
        n = int(np.linalg.norm(b - a) / step)
        for f in np.arange(n) / n:
            pts.append(a + f * (b - a))
    nseg = int(np.ceil(4 * laps))
    pts = np.array(pts[: int(len(pts) * (4 * laps) / nseg)])
    d = np.diff(pts, axis=0, append=pts[-1:] + (pts[-1:] - pts[-2:-1]))
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # smooth the heading through the corners so the robot turns over a few steps
    k = np.ones(7) / 7
    th = np.convolve(np.pad(th, 3, mode="edge"), k, mode="valid")
    return np.column_stack([pts, th])


def drifting_odometry(truth: np.ndarray, rng, scale_bias: float = 0.02, heading_bias: float = 0.02,
                      trans_noise: float = 0.02, rot_noise: float = 0.005) -> np.ndarray:
    """Odometry that drifts like wheels do: scaled, with a heading bias (rad per m) and noise."""
    from .se2 import between

    odom = [truth[0]]
    for k in range(1, len(truth)):
        d = between(truth[k - 1], truth[k])
        ds = float(np.hypot(d[0], d[1]))
        s = 1.0 + scale_bias + rng.normal(0, trans_noise)
        dd = np.array([d[0] * s, d[1] * s, d[2] + heading_bias * ds + rng.normal(0, rot_noise)])
        odom.append(compose(odom[-1], dd))
    return np.array(odom)
