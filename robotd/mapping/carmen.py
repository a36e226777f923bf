"""CARMEN log reader: FLASER (laser + odometry) and ODOM records, plain or gzipped.

``FLASER n r1 … rn x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp``:
n beams spread evenly over the field of view, first beam to the robot's right.
The FOV is not in the record; it is 180° for every log in the collection
(``fov_deg`` to override). ``ODOM x y theta tv rv accel ipc_timestamp …``.
Other record types (PARAM, NEFF, SYNC, …) are skipped.
"""

from __future__ import annotations

import gzip
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class CarmenError(ValueError):
    """A malformed CARMEN log, naming the file and line."""


@dataclass
class LaserRecord:
    stamp: float
    stamp_token: str  # as written, so trajectories reuse the log's own timestamps verbatim
    ranges: np.ndarray  # float32 (n,)
    pose: np.ndarray  # (3,) the FLASER x y theta
    odom: np.ndarray  # (3,) the FLASER odom fields


@dataclass
class CarmenLog:
    lasers: list[LaserRecord]
    odom_t: np.ndarray  # (m,) stamps of ODOM records
    odom: np.ndarray  # (m, 3)

    @property
    def duration(self) -> float:
        if len(self.lasers) < 2:
            return 0.0
        return self.lasers[-1].stamp - self.lasers[0].stamp


def open_text(path: str | Path) -> io.TextIOBase:
    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic == b"\x1f\x8b":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def read_log(path: str | Path) -> CarmenLog:
    lasers: list[LaserRecord] = []
    ot: list[float] = []
    op: list[tuple[float, float, float]] = []
    with open_text(path) as fh:
        for line_no, line in enumerate(fh, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            kind = tok[0]
            try:
                if kind == "FLASER":
                    n = int(tok[1])
                    if n < 1 or len(tok) < 2 + n + 7:
                        raise CarmenError(f"{path}:{line_no}: FLASER with {n} beams needs {2 + n + 7} fields, has {len(tok)}")
                    rng = np.array(tok[2 : 2 + n], dtype=np.float32)
                    v = np.array(tok[2 + n : 2 + n + 6], dtype=float)
                    ts_tok = tok[2 + n + 6]
                    lasers.append(LaserRecord(float(ts_tok), ts_tok, rng, v[:3], v[3:6]))
                elif kind == "ODOM":
                    if len(tok) < 8:
                        raise CarmenError(f"{path}:{line_no}: ODOM needs 8 fields, has {len(tok)}")
                    ot.append(float(tok[7]))
                    op.append((float(tok[1]), float(tok[2]), float(tok[3])))
            except ValueError as e:
                if isinstance(e, CarmenError):
                    raise
                raise CarmenError(f"{path}:{line_no}: non-numeric {kind} field ({e})") from None
    if not lasers:
        raise CarmenError(f"{path}: no FLASER records")
    return CarmenLog(lasers, np.array(ot), np.array(op).reshape(-1, 3))


def beam_angles(n: int, fov_deg: float = 180.0) -> np.ndarray:
    """Beam angles (rad) in the laser frame: first beam at −fov/2 (right), last at +fov/2."""
    fov = math.radians(fov_deg)
    if n == 1:
        return np.zeros(1)
    return -fov / 2.0 + np.arange(n) * (fov / (n - 1))


def scan_points(rec: LaserRecord, angles: np.ndarray, max_range: float, min_range: float = 0.05) -> np.ndarray:
    """Valid returns as (k, 2) points in the laser frame (max-range "no return" readings dropped)."""
    r = rec.ranges.astype(np.float64)
    ok = np.isfinite(r) & (r > min_range) & (r < max_range)
    a = angles[ok]
    return np.stack([r[ok] * np.cos(a), r[ok] * np.sin(a)], axis=1)
