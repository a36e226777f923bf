"""SE(2) algebra on numpy arrays of poses (..., 3) = (x, y, theta).

The scalar ``robotd.messages.Pose2D`` is for messages; the mapper works on
arrays so that whole trajectories and point sets transform in one call.
"""

from __future__ import annotations

import numpy as np


def wrap(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def compose(a, b) -> np.ndarray:
    """a ⊕ b: pose(s) b, given in frame a, expressed in a's parent frame."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    if a.ndim == 1 and b.ndim == 1:  # one pose (the mapper's usual case): the same sums, without np.stack's overhead
        return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])
    return np.stack(
        [
            a[..., 0] + c * b[..., 0] - s * b[..., 1],
            a[..., 1] + s * b[..., 0] + c * b[..., 1],
            wrap(a[..., 2] + b[..., 2]),
        ],
        axis=-1,
    )


def inverse(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    if a.ndim == 1:
        return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap(-a[2])])
    return np.stack(
        [-c * a[..., 0] - s * a[..., 1], s * a[..., 0] - c * a[..., 1], wrap(-a[..., 2])], axis=-1
    )


def between(a, b) -> np.ndarray:
    """a⁻¹ ⊕ b: pose b seen from pose a (the motion from a to b)."""
    return compose(inverse(a), b)


def transform_points(pose, pts: np.ndarray) -> np.ndarray:
    """Points (k, 2) given in frame ``pose`` → the pose's parent frame."""
    x, y, t = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = np.cos(t), np.sin(t)
    out = np.empty_like(pts, dtype=float)
    out[:, 0] = x + c * pts[:, 0] - s * pts[:, 1]
    out[:, 1] = y + s * pts[:, 0] + c * pts[:, 1]
    return out


def interpolate(t_query, t: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses at times ``t_query`` by linear interpolation (shortest arc in theta).

    Times outside [t[0], t[-1]] are clamped to the ends (no extrapolation: a
    guess beyond the data is worse than the nearest known pose).
    """
    t_query = np.asarray(t_query, dtype=float)
    th = np.unwrap(poses[:, 2])
    return np.stack(
        [
            np.interp(t_query, t, poses[:, 0]),
            np.interp(t_query, t, poses[:, 1]),
            wrap(np.interp(t_query, t, th)),
        ],
        axis=-1,
    )
