"""A simulated world: walls, static boxes, recognisable objects and walking people.

Worlds are TOML files (``maps/<name>/world.toml``; the format is documented in
``maps/README.md``). ``World`` keeps the scene as data and compiles it into flat
numpy arrays (``Geometry``) that the lidar, the camera and the collision check
all raycast against, so the three sensors always agree about what is where.

Everything is a vertical prism: a wall is a run of vertical quads (segments)
from ``z0`` to ``z1``; a box (static obstacle, box-shaped object, wall plate)
is a closed convex polygon of such quads; a cylinder is a circle extruded from
``z0`` to ``z1``. Horizontal faces (the top of a short object) are drawn by the
camera in a flat "cap" colour.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.sim.textures import texture_for
from robotd.messages import Pose2D

MAPS_DIR = Path(__file__).resolve().parents[2] / "maps"

OBJECT_CLASSES = ("water_bottle", "power_outlet", "robot", "trash_can")
SHAPES = ("cylinder", "box", "plate")
PLATE_THICKNESS = 0.012


class WorldError(ValueError):
    """A world file problem, worded for the user (names the file and the entry)."""


@dataclass
class SimObject:
    """A recognisable object (or, with ``cls`` None, plain scenery)."""

    name: str
    cls: str | None
    shape: str  # cylinder | box | plate
    x: float
    y: float
    theta: float
    size: tuple[float, float]  # footprint along the object's local x, y (cylinder: diameter, diameter)
    height: float
    z0: float = 0.0
    texture: str = "white_box"
    texture_seed: int = 0
    top_color: tuple[int, int, int] = (200, 200, 200)  # BGR of the horizontal faces
    color: tuple[int, int, int] = (128, 128, 128)  # BGR when texture == "solid"

    @property
    def z1(self) -> float:
        return self.z0 + self.height

    def footprint(self) -> np.ndarray:
        """Box/plate corners (4, 2) in world coordinates, counter-clockwise."""
        hx, hy = self.size[0] / 2.0, self.size[1] / 2.0
        local = np.array([[hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
        c, s = math.cos(self.theta), math.sin(self.theta)
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.x, self.y])

    def truth(self) -> dict:
        return {
            "name": self.name,
            "class": self.cls,
            "x": round(self.x, 6),
            "y": round(self.y, 6),
            "theta": round(self.theta, 6),
            "shape": self.shape,
            "size": [self.size[0], self.size[1], self.height],
            "z0": self.z0,
        }


@dataclass
class Wall:
    points: np.ndarray  # (n, 2) polyline
    closed: bool
    height: float
    texture: str = "wall"
    texture_seed: int = 0
    z0: float = 0.0
    color: tuple[int, int, int] = (128, 128, 128)  # BGR when texture == "solid"


@dataclass
class Person:
    """A person walking back and forth along ``path`` at ``speed`` (a cylinder, r = 0.2 m).

    ``attentive`` people behave like pedestrians do around a small robot: one who would come
    within a couple of centimetres of it stops short, and after ``patience`` seconds of waiting
    turns back (they pass it where there is room). Inattentive ones walk their path blindly,
    through the robot if it is there: the worst case, kept for benchmarks (``sim.people_yield``).
    """

    name: str
    path: np.ndarray  # (n, 2) waypoints
    speed: float = 0.5
    radius: float = 0.2
    height: float = 1.7
    texture_seed: int = 0
    attentive: bool = True
    patience: float = 3.0  # s stopped before turning back
    x: float = 0.0
    y: float = 0.0
    _cum: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    _d: float = field(default=0.0, repr=False)  # distance walked along the there-and-back cycle
    _t: float | None = field(default=None, repr=False)
    _waited: float = field(default=0.0, repr=False)

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.move_to_time(0.0)

    def _at(self, d: float) -> tuple[float, float]:
        total = float(self._cum[-1])
        if total <= 0:
            return float(self.path[0, 0]), float(self.path[0, 1])
        d %= 2 * total
        if d > total:  # walking back
            d = 2 * total - d
        i = int(np.clip(np.searchsorted(self._cum, d, side="right") - 1, 0, len(self.path) - 2))
        f = (d - self._cum[i]) / max(self._cum[i + 1] - self._cum[i], 1e-9)
        p = self.path[i] + f * (self.path[i + 1] - self.path[i])
        return float(p[0]), float(p[1])

    def move_to_time(self, t: float, robot: tuple[float, float, float] | None = None) -> None:
        """Walk on to time ``t``; ``robot`` (x, y, radius) is what an attentive person keeps clear of."""
        if self._t is None or t < self._t:  # the first call, or a clock set back: start afresh
            self._d, self._waited = self.speed * t, 0.0
        else:
            dt = t - self._t
            d = self._d + self.speed * dt
            if self.attentive and robot is not None:
                rx, ry, rr = robot
                nx, ny = self._at(d)
                near = self.radius + rr + 0.02
                gap_now, gap_next = math.hypot(self.x - rx, self.y - ry), math.hypot(nx - rx, ny - ry)
                if gap_next < near and gap_next < gap_now:  # about to walk into it: stop
                    self._waited += dt
                    if self._waited >= self.patience:  # it is not moving off: turn round
                        total = float(self._cum[-1])
                        self._d = (2 * total - self._d) % (2 * total) if total > 0 else self._d
                        self._waited = 0.0
                    d = self._d
                else:
                    self._waited = 0.0
            self._d = d
        self._t = t
        self.x, self.y = self._at(self._d)

    def truth(self) -> dict:
        return {"name": self.name, "x": round(self.x, 6), "y": round(self.y, 6), "radius": self.radius}


class Atlas:
    """All textures in one flat (n, 3) uint8 array, so one gather colours a whole frame."""

    def __init__(self) -> None:
        self._chunks: list[np.ndarray] = []
        self._size = 0
        self._index: dict[tuple, tuple[int, int, int]] = {}
        self._flat: np.ndarray | None = None

    def add(self, key: tuple, image: np.ndarray) -> tuple[int, int, int]:
        """(offset, width, height) of ``image`` in the atlas (added once per key)."""
        if key in self._index:
            return self._index[key]
        h, w = image.shape[:2]
        entry = (self._size, w, h)
        self._chunks.append(np.ascontiguousarray(image.reshape(-1, 3)))
        self._size += w * h
        self._index[key] = entry
        self._flat = None
        return entry

    def texture(self, kind: str, seed: int, color: tuple[int, int, int] = (128, 128, 128)) -> tuple[int, int, int]:
        if kind == "solid":  # one flat colour (test scenes, markers)
            return self.colour(color)
        return self.add(("tex", kind, seed), texture_for(kind, seed))

    def colour(self, bgr: tuple[int, int, int]) -> tuple[int, int, int]:
        return self.add(("rgb", tuple(int(c) for c in bgr)), np.array([[bgr]], np.uint8))

    @property
    def flat(self) -> np.ndarray:
        """(n, 3) uint8 BGR texels."""
        if self._flat is None:
            flat = np.concatenate(self._chunks, axis=0)
            packed = np.zeros((len(flat), 4), np.uint8)
            packed[:, :3] = flat
            self._flat32 = packed.view(np.uint32).ravel()
            self._flat = flat
        return self._flat

    @property
    def flat32(self) -> np.ndarray:
        """(n,) uint32: the texels as little-endian BGRx, for a one-gather-per-pixel lookup."""
        _ = self.flat
        return self._flat32


@dataclass
class Geometry:
    """The scene compiled for raycasting (segments and cylinders as parallel arrays).

    Segment i runs from ``p0[i]`` to ``p0[i] + e[i]``; ``normal`` points out of
    solids (for walls: either side, ``sheet`` True). ``owner`` is the object
    index in ``World.objects`` or -1 for scenery. Texture coordinates: u along
    the face = ((u0 + s·length) / tile_w) mod 1, v down the face =
    ((z1 − z) / (z1 − z0)) mod 1.
    """

    p0: np.ndarray
    e: np.ndarray
    length: np.ndarray
    normal: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    sheet: np.ndarray
    owner: np.ndarray
    tex: np.ndarray  # (m, 3) int: offset, width, height
    u0: np.ndarray
    tile_w: np.ndarray
    cap: np.ndarray  # atlas offset of the cap colour
    # cylinders
    c_xy: np.ndarray
    c_r: np.ndarray
    c_z0: np.ndarray
    c_z1: np.ndarray
    c_theta: np.ndarray
    c_owner: np.ndarray
    c_tex: np.ndarray
    c_cap: np.ndarray


class World:
    """The scene. ``objects`` may be moved (``move_object``); ``people`` move with time."""

    def __init__(
        self,
        name: str,
        walls: list[Wall],
        objects: list[SimObject],
        start: Pose2D,
        people: list[Person] | None = None,
        floor: tuple[str, int, float] = ("floor", 0, 1.0),
        ceiling: tuple[int, int, int] = (235, 232, 228),
        brightness: float = 1.0,
        bounds: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.name = name
        self.walls = walls
        self.objects = objects
        self.start = start
        self.people = people or []
        self.floor = floor
        self.ceiling = ceiling
        self.brightness = brightness
        self.atlas = Atlas()
        self.render_cache: dict = {}  # renderers keep per-world data here (it indexes this atlas)
        names = [o.name for o in objects]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise WorldError(f"world {name}: object names must be unique, repeated: {sorted(dup)}")
        self._geometry: Geometry | None = None
        self._clear: tuple | None = None  # (geometry, z_max, x, y, clearance) of collides()' last exact check
        self.version = 0
        if bounds is None:
            pts = np.concatenate([w.points for w in walls]) if walls else np.zeros((1, 2))
            bounds = (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))
        self.bounds = bounds
        f_off, f_w, f_h = self.atlas.texture(floor[0], floor[1])
        self.floor_tex = (f_off, f_w, f_h, float(floor[2]))
        self.people_tex = [self.atlas.texture("person", p.texture_seed) for p in self.people]
        self.people_cap = self.atlas.colour((40, 60, 90))[0]

    # --- objects ----------------------------------------------------------------------------

    def object(self, name: str) -> SimObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"no object {name!r} in world {self.name}: have {[o.name for o in self.objects]}")

    def move_object(self, name: str, x: float, y: float, theta: float | None = None) -> None:
        o = self.object(name)
        o.x, o.y = float(x), float(y)
        if theta is not None:
            o.theta = float(theta)
        self._geometry = None
        self.version += 1

    def set_time(self, t: float, robot: tuple[float, float, float] | None = None) -> None:
        """Walk the people on to time ``t`` (attentive ones keep clear of ``robot``: x, y, radius)."""
        for p in self.people:
            p.move_to_time(t, robot)

    def people_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.people:
            return np.zeros((0, 2)), np.zeros(0)
        return (np.array([[p.x, p.y] for p in self.people]), np.array([p.radius for p in self.people]))

    # --- compiled geometry ------------------------------------------------------------------

    @property
    def geometry(self) -> Geometry:
        if self._geometry is None:
            self._geometry = self._compile()
        return self._geometry

    def _compile(self) -> Geometry:
        seg: dict[str, list] = {k: [] for k in ("p0", "p1", "z0", "z1", "sheet", "owner", "tex", "u0", "tile_w", "cap")}

        def add_seg(p0, p1, z0, z1, sheet, owner, tex, u0, tile_w, cap):
            seg["p0"].append(p0)
            seg["p1"].append(p1)
            seg["z0"].append(z0)
            seg["z1"].append(z1)
            seg["sheet"].append(sheet)
            seg["owner"].append(owner)
            seg["tex"].append(tex)
            seg["u0"].append(u0)
            seg["tile_w"].append(tile_w)
            seg["cap"].append(cap)

        wall_cap = self.atlas.colour((200, 200, 200))[0]
        for w in self.walls:
            tex = self.atlas.texture(w.texture, w.texture_seed, w.color)
            tile_w = 4.0 * tex[1] / 1024.0 if w.texture == "wall" else max(tex[1] / 256.0, 1.0)
            pts = np.vstack([w.points, w.points[:1]]) if w.closed else w.points
            u = 0.0
            for a, b in zip(pts[:-1], pts[1:]):
                L = float(np.hypot(*(b - a)))
                if L < 1e-9:
                    continue
                add_seg(a, b, w.z0, w.z0 + w.height, True, -1, tex, u, tile_w, wall_cap)
                u += L
        c = {k: [] for k in ("xy", "r", "z0", "z1", "theta", "owner", "tex", "cap")}
        for i, o in enumerate(self.objects):
            owner = i if o.cls is not None else -1
            tex = self.atlas.texture(o.texture, o.texture_seed, o.color)
            cap = self.atlas.colour(o.top_color)[0]
            if o.shape == "cylinder":
                c["xy"].append((o.x, o.y))
                c["r"].append(o.size[0] / 2.0)
                c["z0"].append(o.z0)
                c["z1"].append(o.z1)
                c["theta"].append(o.theta)
                c["owner"].append(owner)
                c["tex"].append(tex)
                c["cap"].append(cap)
                continue
            corners = o.footprint()
            side = self.atlas.colour(o.top_color)
            for k in range(4):
                a, b = corners[k], corners[(k + 1) % 4]
                L = float(np.hypot(*(b - a)))
                # a box shows its texture whole on every face; a plate only on its front (+x) face
                if o.shape == "box" or k == 0:
                    add_seg(a, b, o.z0, o.z1, False, owner, tex, 0.0, L, cap)
                else:
                    add_seg(a, b, o.z0, o.z1, False, owner, side, 0.0, L, cap)

        p0 = np.array(seg["p0"], np.float64).reshape(-1, 2)
        p1 = np.array(seg["p1"], np.float64).reshape(-1, 2)
        e = p1 - p0
        length = np.hypot(e[:, 0], e[:, 1])
        # corners are counter-clockwise, so the outward normal of edge a→b is (e_y, −e_x)
        normal = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.maximum(length, 1e-12)[:, None]
        return Geometry(
            p0=p0,
            e=e,
            length=length,
            normal=normal,
            z0=np.array(seg["z0"], np.float64),
            z1=np.array(seg["z1"], np.float64),
            sheet=np.array(seg["sheet"], bool),
            owner=np.array(seg["owner"], np.int64),
            tex=np.array(seg["tex"], np.int64).reshape(-1, 3),
            u0=np.array(seg["u0"], np.float64),
            tile_w=np.array(seg["tile_w"], np.float64),
            cap=np.array(seg["cap"], np.int64),
            c_xy=np.array(c["xy"], np.float64).reshape(-1, 2),
            c_r=np.array(c["r"], np.float64),
            c_z0=np.array(c["z0"], np.float64),
            c_z1=np.array(c["z1"], np.float64),
            c_theta=np.array(c["theta"], np.float64),
            c_owner=np.array(c["owner"], np.int64),
            c_tex=np.array(c["tex"], np.int64).reshape(-1, 3),
            c_cap=np.array(c["cap"], np.int64),
        )

    # --- collisions ---------------------------------------------------------------------------

    def collides(self, x: float, y: float, radius: float, z_max: float = 0.3) -> str | None:
        """What a robot disc at (x, y) touches (``"wall"``, an object name, a person), or None.

        Only things reaching below ``z_max`` count (a wall plate 0.3 m up is not an obstacle).
        """
        g = self.geometry
        c = self._clear
        # The distance to fixed geometry changes by at most how far the point moved, so a disc
        # within (clearance - radius) of the last exactly checked point cannot touch it: the
        # physics (100 steps a simulated second, millimetres apart, on the daemon's event loop)
        # skips the numpy work on most steps. People move, so they are checked every time.
        if c is None or c[0] is not g or c[1] != z_max or c[4] - math.hypot(x - c[2], y - c[3]) < radius + 1e-9:
            hit, clearance = self._static_contact(g, x, y, radius, z_max)
            if hit is not None:
                return hit
            self._clear = (g, z_max, x, y, clearance)
        for p in self.people:
            if math.hypot(p.x - x, p.y - y) < radius + p.radius:
                return p.name
        return None

    def touches_fixed(self, x: float, y: float, radius: float, z_max: float = 0.3) -> str | None:
        """What a disc at (x, y) touches among walls and objects, people left out (what a map of the
        world holds), or None. Unlike ``collides`` it leaves the physics' clearance cache alone, so another
        thread (a benchmark's ground truth) may call it while the simulation runs."""
        return self._static_contact(self.geometry, x, y, radius, z_max)[0]

    def _static_contact(self, g: Geometry, x: float, y: float, radius: float, z_max: float) -> tuple[str | None, float]:
        """(what the disc touches among walls and objects or None, the distance to the nearest of them)."""
        clearance = math.inf
        if len(g.p0):
            low = g.z0 < z_max
            d = _point_segment_distance(np.array([x, y]), g.p0[low], g.e[low])
            if len(d):
                if d.min() < radius:
                    k = int(np.argmin(d))
                    owner = int(g.owner[low][k])
                    if owner >= 0:
                        return self.objects[owner].name, 0.0
                    return "wall", 0.0
                clearance = float(d.min())
        if len(g.c_xy):
            low = g.c_z0 < z_max
            d = np.hypot(g.c_xy[low, 0] - x, g.c_xy[low, 1] - y) - g.c_r[low]
            if len(d):
                if d.min() < radius:
                    owner = int(g.c_owner[low][int(np.argmin(d))])
                    return (self.objects[owner].name if owner >= 0 else "obstacle"), 0.0
                clearance = min(clearance, float(d.min()))
        return None, clearance

    def truth_objects(self) -> list[dict]:
        return [o.truth() for o in self.objects if o.cls is not None]


def _point_segment_distance(p: np.ndarray, p0: np.ndarray, e: np.ndarray) -> np.ndarray:
    ee = np.maximum((e * e).sum(1), 1e-18)
    s = np.clip(((p - p0) * e).sum(1) / ee, 0.0, 1.0)
    q = p0 + s[:, None] * e
    return np.hypot(q[:, 0] - p[0], q[:, 1] - p[1])


# --- loading --------------------------------------------------------------------------------


def world_path(name_or_path: str | Path) -> Path:
    """``maps/<name>/world.toml`` for a bare name, else the path (a folder or a .toml file)."""
    p = Path(name_or_path)
    if p.suffix == ".toml":
        return p
    if p.is_dir():
        return p / "world.toml"
    return MAPS_DIR / str(name_or_path) / "world.toml"


def load_world(name_or_path: str | Path, people: bool = False) -> World:
    """Load a world file. ``people`` False leaves out the walking people (``[[people]]``)."""
    path = world_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        avail = sorted(d.name for d in MAPS_DIR.iterdir() if (d / "world.toml").exists()) if MAPS_DIR.exists() else []
        raise WorldError(f"world {name_or_path!r}: {path} does not exist (worlds in maps/: {avail})") from None
    except tomllib.TOMLDecodeError as e:
        raise WorldError(f"world file {path} is not valid TOML: {e}") from None
    return world_from_dict(data, source=str(path), people=people)


def _pose(d: dict, where: str) -> Pose2D:
    try:
        return Pose2D(float(d.get("x", 0.0)), float(d.get("y", 0.0)), float(d.get("theta", 0.0)))
    except (TypeError, ValueError):
        raise WorldError(f"{where}: x, y, theta must be numbers") from None


def world_from_dict(data: dict, source: str = "<dict>", people: bool = True) -> World:
    name = str(data.get("name", Path(source).parent.name))
    walls: list[Wall] = []
    for i, w in enumerate(data.get("walls", [])):
        where = f"{source}: walls[{i}]"
        pts = np.asarray(w.get("points", []), np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise WorldError(f"{where}: points must be a list of at least two [x, y] pairs")
        walls.append(Wall(pts, bool(w.get("closed", False)), float(w.get("height", 2.5)),
                          str(w.get("texture", "wall")), int(w.get("seed", i)), float(w.get("z0", 0.0)),
                          tuple(int(c) for c in w.get("color", (128, 128, 128)))))  # type: ignore[arg-type]
    objects: list[SimObject] = []
    for i, b in enumerate(data.get("boxes", [])):
        # static scenery boxes (tables, cupboards, the test-bed's white boxes): class None
        where = f"{source}: boxes[{i}]"
        objects.append(_object(b, where, default_name=f"box#{i + 1}", scenery=True))
    for i, o in enumerate(data.get("objects", [])):
        objects.append(_object(o, f"{source}: objects[{i}]", default_name=None, scenery=False))
    walkers = []
    for i, p in enumerate(data.get("people", []) if people else []):
        path = np.asarray(p.get("path", []), np.float64)
        if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
            raise WorldError(f"{source}: people[{i}]: path must be a list of at least two [x, y] pairs")
        walkers.append(Person(str(p.get("name", f"person#{i + 1}")), path, float(p.get("speed", 0.5)),
                             texture_seed=int(p.get("seed", i))))
    start = _pose(data.get("start", {}), f"{source}: start")
    floor = data.get("floor", {})
    light = data.get("light", {})
    return World(
        name,
        walls,
        objects,
        start,
        walkers,
        floor=(str(floor.get("texture", "floor")), int(floor.get("seed", 0)), float(floor.get("tile", 1.0))),
        ceiling=tuple(int(c) for c in light.get("ceiling", (235, 232, 228))),  # type: ignore[arg-type]
        brightness=float(light.get("brightness", 1.0)),
    )


def _object(o: dict, where: str, default_name: str | None, scenery: bool) -> SimObject:
    cls = None if scenery else o.get("class")
    if not scenery and cls not in OBJECT_CLASSES:
        raise WorldError(f"{where}: class must be one of {', '.join(OBJECT_CLASSES)} (got {cls!r})")
    name = o.get("name", default_name)
    if name is None:
        raise WorldError(f"{where}: every object needs a name like '{cls}#1'")
    shape = str(o.get("shape", "box"))
    if shape not in SHAPES:
        raise WorldError(f"{where}: shape must be one of {', '.join(SHAPES)} (got {shape!r})")
    if shape == "cylinder":
        if "radius" not in o:
            raise WorldError(f"{where}: a cylinder needs radius (m)")
        size = (2.0 * float(o["radius"]), 2.0 * float(o["radius"]))
    elif shape == "plate":
        if "width" not in o:
            raise WorldError(f"{where}: a plate needs width (m)")
        size = (float(o.get("thickness", PLATE_THICKNESS)), float(o["width"]))
    else:
        sz = o.get("size")
        if not (isinstance(sz, list) and len(sz) == 2):
            raise WorldError(f"{where}: a box needs size = [length_x, width_y] (m)")
        size = (float(sz[0]), float(sz[1]))
    if "height" not in o:
        raise WorldError(f"{where}: height (m) is required")
    pose = _pose(o, where)
    return SimObject(
        name=str(name),
        cls=cls,
        shape=shape,
        x=pose.x,
        y=pose.y,
        theta=pose.theta,
        size=size,
        height=float(o["height"]),
        z0=float(o.get("z0", 0.0)),
        texture=str(o.get("texture", cls or "white_box")),
        texture_seed=int(o.get("seed", 0)),
        top_color=tuple(int(c) for c in o.get("top_color", (200, 200, 200))),  # type: ignore[arg-type]
        color=tuple(int(c) for c in o.get("color", (128, 128, 128))),  # type: ignore[arg-type]
    )
