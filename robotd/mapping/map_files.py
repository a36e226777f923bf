"""Maps on disk in ROS map_server format, written atomically.

``<dir>/map.yaml`` + ``<dir>/map.pgm`` (binary P5, trinary): 0 = occupied,
254 = free, 205 = unknown, ``negate: 0``, ``occupied_thresh: 0.65``,
``free_thresh: 0.196``; ``origin`` is the map-frame pose of the lower-left
pixel's outer corner, so the image's first row is the *highest* y. map_server
reads a pixel as occupancy p = (255 − value)/255: 0 → 1.0 (occupied), 254 →
0.004 (free), 205 → 0.196 (neither threshold: unknown).

The pose graph and node scans (so mapping can resume) go beside them as
``graph.npz``.

A map is three files, and a crash between renaming one and the next would
leave an image from one save beside a YAML origin and a pose graph from
another (found by ``tests/test_kill.py``). So each save writes its image and
graph under fresh names (``map-<id>.pgm``, ``graph-<id>.npz``; every file to a
temporary name, fsynced, renamed, directory fsynced), and only then replaces
``map.yaml``, whose ``image:`` (and ``graph:``, a key map_server ignores) name
them: the YAML's rename is the commit. A crash at any instant leaves the old
map or the new one, whole; files no YAML names are removed by the next save.
"""

from __future__ import annotations

import io
import math
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robotd.storage import atomic_write_bytes

OCCUPIED, FREE, UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class MapFileError(ValueError):
    """A map on disk that cannot be read (names the file and what is wrong)."""


def validate_name(name: str) -> str:
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ValueError(
            f"invalid map name {name!r}: use 1-64 letters, digits, '_' or '-' (no paths, no dots)"
        )
    return name


def occupancy_to_pixels(occ: np.ndarray) -> np.ndarray:
    """ROS OccupancyGrid data (row 0 = lowest y; -1 unknown, 0..100 %) → trinary PGM pixels (row 0 = top)."""
    px = np.full(occ.shape, UNKNOWN, np.uint8)
    px[(occ >= 0) & (occ < FREE_THRESH * 100)] = FREE
    px[occ > OCCUPIED_THRESH * 100] = OCCUPIED
    return px[::-1].copy()


def pixels_to_occupancy(px: np.ndarray) -> np.ndarray:
    """PGM pixels → ROS occupancy as map_server (trinary mode, negate 0) interprets them."""
    p = (255.0 - px.astype(np.float64)) / 255.0
    occ = np.full(px.shape, -1, np.int8)
    occ[p > OCCUPIED_THRESH] = 100
    occ[p < FREE_THRESH] = 0
    return occ[::-1].copy()


def grid_to_image(grid) -> np.ndarray:
    """A ProbabilityGrid as a trinary image (for PNG/PGM previews), top row = highest y."""
    return occupancy_to_pixels(grid.to_ros())


def encode_pgm(px: np.ndarray) -> bytes:
    h, w = px.shape
    return f"P5\n# robotd map\n{w} {h}\n255\n".encode() + np.ascontiguousarray(px, np.uint8).tobytes()


def decode_pgm(data: bytes, where: str = "map.pgm") -> np.ndarray:
    """Binary (P5) or ASCII (P2) PGM with 8-bit samples."""
    tokens: list[bytes] = []
    pos = 0
    n = len(data)
    while len(tokens) < 4:
        while pos < n and data[pos : pos + 1].isspace():
            pos += 1
        if pos < n and data[pos : pos + 1] == b"#":
            while pos < n and data[pos : pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < n and not data[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            raise MapFileError(f"{where}: truncated PGM header")
        tokens.append(data[start:pos])
    magic = tokens[0]
    try:
        w, h, maxval = (int(t) for t in tokens[1:4])
    except ValueError:
        raise MapFileError(f"{where}: bad PGM header {tokens!r}") from None
    if magic not in (b"P5", b"P2") or w <= 0 or h <= 0 or not 0 < maxval < 256:
        raise MapFileError(f"{where}: not an 8-bit PGM (magic {magic!r}, {w}x{h}, maxval {maxval})")
    if magic == b"P5":
        body = data[pos + 1 : pos + 1 + w * h]
        if len(body) != w * h:
            raise MapFileError(f"{where}: truncated image: {len(body)} of {w * h} bytes")
        px = np.frombuffer(body, np.uint8).reshape(h, w)
    else:
        vals = data[pos:].split()
        if len(vals) < w * h:
            raise MapFileError(f"{where}: truncated ASCII image")
        px = np.array([int(v) for v in vals[: w * h]], np.uint8).reshape(h, w)
    if maxval != 255:
        px = np.rint(px.astype(np.float64) * (255.0 / maxval)).astype(np.uint8)
    return px


@dataclass
class MapData:
    occupancy: np.ndarray  # int8 ROS semantics, row 0 = lowest y
    resolution: float
    origin: tuple[float, float, float]
    graph: dict[str, np.ndarray] | None = None  # pose graph + scans (see Slam.export_state)


# Saves run in worker threads; two at once in one directory would delete each other's new files.
_SAVE_LOCK = threading.Lock()


def save_map(directory: Path, data: MapData) -> None:
    with _SAVE_LOCK:
        _save_map(Path(directory), data)


def _save_map(directory: Path, data: MapData) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    ox, oy, oth = data.origin
    sid = f"{time.time_ns():x}{os.getpid() & 0xFFFF:04x}"
    image, graph = f"map-{sid}.pgm", f"graph-{sid}.npz"
    yaml = (
        f"image: {image}\n"
        "mode: trinary\n"
        f"resolution: {data.resolution:.6f}\n"
        f"origin: [{ox:.6f}, {oy:.6f}, {oth:.6f}]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
    )
    if data.graph is not None:
        buf = io.BytesIO()
        np.savez_compressed(buf, **data.graph)
        atomic_write_bytes(directory / graph, buf.getvalue())
        yaml += f"graph: {graph}\n"
    atomic_write_bytes(directory / image, encode_pgm(occupancy_to_pixels(data.occupancy)))
    # the YAML last: its rename commits the save
    atomic_write_bytes(directory / "map.yaml", yaml.encode())
    keep = {"map.yaml", image, graph}
    for p in directory.iterdir():
        # earlier saves' files, and temporaries of saves killed midway (never read by anyone)
        stale = p.name in ("map.pgm", "graph.npz") or re.fullmatch(r"(map-[0-9a-f]+\.pgm|graph-[0-9a-f]+\.npz|\..+\.tmp)", p.name)
        if stale and p.name not in keep:
            try:
                p.unlink()
            except OSError:
                pass


def _parse_yaml(text: str, where: str) -> dict[str, str]:
    """The flat ``key: value`` subset map_server writes (no PyYAML dependency)."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise MapFileError(f"{where}: cannot parse line {line!r}")
        k, v = line.split(":", 1)
        out[k.strip()] = v.strip().strip("'\"")
    return out


def load_map(directory: Path, with_graph: bool = True) -> MapData:
    directory = Path(directory)
    ypath = directory / "map.yaml"
    try:
        meta = _parse_yaml(ypath.read_text(), str(ypath))
    except FileNotFoundError:
        raise KeyError(f"no map at {directory}") from None
    except UnicodeDecodeError:
        raise MapFileError(f"{ypath}: not a text file") from None
    try:
        res = float(meta["resolution"])
        origin = [float(v) for v in meta["origin"].strip("[]").split(",")]
        negate = int(meta.get("negate", "0"))
        image = meta.get("image", "map.pgm")
    except (KeyError, ValueError) as e:
        raise MapFileError(f"{ypath}: missing or bad field ({e})") from None
    if len(origin) != 3 or not all(math.isfinite(v) for v in origin) or not (res > 0 and math.isfinite(res)):
        raise MapFileError(f"{ypath}: bad resolution/origin")
    ipath = (directory / image).resolve()
    if ipath.parent != directory.resolve():
        raise MapFileError(f"{ypath}: image {image!r} is outside the map directory")
    try:
        px = decode_pgm(ipath.read_bytes(), str(ipath))
    except FileNotFoundError:
        raise MapFileError(f"{ypath}: image {image} is missing") from None
    if negate:
        px = 255 - px
    graph = None
    gpath = (directory / meta.get("graph", "graph.npz")).resolve()
    if gpath.parent != directory.resolve():
        raise MapFileError(f"{ypath}: graph {meta.get('graph')!r} is outside the map directory")
    if with_graph and gpath.exists():
        try:
            with np.load(gpath, allow_pickle=False) as z:
                graph = {k: z[k] for k in z.files}
        except Exception as e:  # zipfile/npy errors come in many types
            raise MapFileError(f"{gpath}: unreadable pose graph ({e})") from None
    return MapData(pixels_to_occupancy(px), res, (origin[0], origin[1], origin[2]), graph)
