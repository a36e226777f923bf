"""The simulated Pi camera: a column raycaster with perspective-correct textures, in numpy.

The camera is level, so every image column is one 2D ray. Per frame we cast
the W column rays against all vertical surfaces (wall quads, box faces,
cylinders), keep the K nearest hits per column, work out each hit's vertical
pixel span from its height range, and then resolve every pixel at once: the
nearest layer whose span covers the row wins, else the floor (below the
horizon, from the row's ground distance h / (row − cy)) or the ceiling.
Textures are sampled nearest-neighbour from one flat atlas, so colouring a
frame is one gather. The top of a short object is seen through its back face:
a back-face hit paints the object's flat cap colour there.

Offline use (datasets, template images, ground truth)::

    img = render_view(world, (x, y, theta), intrinsics)
    boxes = object_boxes(world, (x, y, theta), intrinsics)

``camera_pose`` is the camera position on the floor plane and heading in the
world (map) frame; the height is ``cam_z``.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

import numpy as np

from drivers.sim.world import Geometry, World
from robotd.clock import Clock
from robotd.messages import CameraIntrinsics, DeviceHealth, Frame, Pose2D

NEAR = 0.02  # m: surfaces closer than this to the lens are not drawn
PROCESS_BACKOFF_S = (0.5, 30.0)  # restart delay of a dead render process: first, most
PROCESS_STABLE_S = 30.0  # a child that lived this long before dying restarts with the first delay again
PROCESS_REPLY_TIMEOUT_S = 5.0  # wall time without a frame after which the child counts as hung


@dataclass
class _Layers:
    """The K nearest hits per column, nearest first; arrays are (K, W)."""

    t: np.ndarray  # forward depth (m), inf where no hit
    r_top: np.ndarray
    r_bot: np.ndarray
    base: np.ndarray  # atlas offset of texel row 0 of this column
    stride: np.ndarray  # texture width (0 for a flat cap colour)
    vA: np.ndarray  # texel row = vA + (row − cy) · vB
    vB: np.ndarray
    vmax: np.ndarray
    shade: np.ndarray
    owner: np.ndarray


class Renderer:
    """Precomputed per-intrinsics state; ``render`` is safe to call from one worker thread at a time."""

    def __init__(self, intrinsics: CameraIntrinsics, cam_z: float = 0.19, layers: int = 4) -> None:
        self.K = intrinsics
        self.cam_z = float(cam_z)
        self.n_layers = layers
        W, H = intrinsics.width, intrinsics.height
        self.W, self.H = W, H
        # lateral offset per metre of forward depth for each column (+ = left)
        self.lat = ((intrinsics.cx - np.arange(W)) / intrinsics.fx).astype(np.float64)
        self.dr = (np.arange(H, dtype=np.float64) - intrinsics.cy)  # row − cy
        self.rows = np.arange(H, dtype=np.float32)[:, None]
        below = self.dr > 0.5
        self.floor_rows = np.nonzero(below)[0]
        self.floor_depth = self.K.fy * self.cam_z / self.dr[self.floor_rows]  # forward distance of the floor
        self.col = np.arange(W)
        D = self.floor_depth.astype(np.float32)[:, None]
        self._floor_D = D
        self._floor_shade = (0.95 / (1.0 + 0.012 * D * D)).astype(np.float32)
        self._lat32 = self.lat.astype(np.float32)[None, :]
        self._noise: np.ndarray | None = None
        self._noise_key: tuple | None = None

    # --- geometry ---------------------------------------------------------------------------

    def _hits(self, world: World, pose: tuple[float, float, float], only_owner: int | None = None) -> _Layers:
        g: Geometry = world.geometry
        ox, oy, th = pose
        c, s = math.cos(th), math.sin(th)
        # column ray directions, scaled so the ray parameter is the forward (optical-axis) depth
        dx = c - s * self.lat
        dy = s + c * self.lat
        dnorm = np.sqrt(dx * dx + dy * dy)
        cz = self.cam_z
        W = self.W

        # segments
        M = len(g.p0)
        if M:
            wx = g.p0[:, 0] - ox
            wy = g.p0[:, 1] - oy
            ex, ey = g.e[:, 0], g.e[:, 1]
            denom = dx[:, None] * ey[None, :] - dy[:, None] * ex[None, :]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / denom
                t_seg = (wx * ey - wy * ex)[None, :] * inv
                s_seg = (wx[None, :] * dy[:, None] - wy[None, :] * dx[:, None]) * inv
            facing = dx[:, None] * g.normal[None, :, 0] + dy[:, None] * g.normal[None, :, 1]
            back = facing > 0
            ok = (t_seg > NEAR) & (s_seg >= 0.0) & (s_seg <= 1.0) & (np.abs(denom) > 1e-12)
            # the inside of a solid is only ever visible where its top (or bottom) is, i.e. when
            # the solid does not span the camera height; otherwise its front face hides it
            spans = (g.z0 <= cz) & (g.z1 >= cz)
            ok &= ~(back & (~g.sheet & spans)[None, :])
            if only_owner is not None:
                ok &= (g.owner == only_owner)[None, :]
            t_seg = np.where(ok, t_seg, np.inf)
        else:
            t_seg = np.zeros((W, 0))
            s_seg = facing = back = t_seg
        # cylinders (front and back hits)
        C = len(g.c_xy)
        P_xy, P_r = world.people_arrays()
        cxy = np.concatenate([g.c_xy, P_xy]) if len(P_xy) else g.c_xy
        cr = np.concatenate([g.c_r, P_r]) if len(P_r) else g.c_r
        NC = len(cxy)
        if NC:
            wx = ox - cxy[:, 0]
            wy = oy - cxy[:, 1]
            a = (dx * dx + dy * dy)[:, None]
            b = 2.0 * (dx[:, None] * wx[None, :] + dy[:, None] * wy[None, :])
            cc = (wx * wx + wy * wy - cr * cr)[None, :]
            disc = b * b - 4.0 * a * cc
            sq = np.sqrt(np.maximum(disc, 0.0))
            t1 = (-b - sq) / (2.0 * a)
            t2 = (-b + sq) / (2.0 * a)
            hit = (disc > 0) & (t1 > NEAR)
            z0 = np.concatenate([g.c_z0, np.zeros(NC - C)])
            z1 = np.concatenate([g.c_z1, np.array([p.height for p in world.people])]) if NC > C else g.c_z1
            own = np.concatenate([g.c_owner, -np.ones(NC - C, np.int64)]) if NC > C else g.c_owner
            spans = (z0 <= cz) & (z1 >= cz)
            if only_owner is not None:
                hit &= (own == only_owner)[None, :]
            tf = np.where(hit, t1, np.inf)
            tb = np.where(hit & ~spans[None, :], t2, np.inf)
        else:
            tf = tb = np.zeros((W, 0))
            z0 = z1 = own = np.zeros(0)
        T = np.concatenate([t_seg, tf, tb], axis=1)  # (W, M + 2 NC)
        L = T.shape[1]
        K = min(self.n_layers, L)
        if K == 0:
            inf = np.full((1, W), np.inf)
            z = np.zeros((1, W))
            return _Layers(inf, inf, inf, z, z, z, z, z, z, -np.ones((1, W), np.int64))
        if K < L:
            idx = np.argpartition(T, K - 1, axis=1)[:, :K]
        else:
            idx = np.broadcast_to(np.arange(L), (W, L)).copy()
        tk = np.take_along_axis(T, idx, axis=1)
        order = np.argsort(tk, axis=1)
        idx = np.take_along_axis(idx, order, axis=1).T  # (K, W)
        tk = np.take_along_axis(tk, order, axis=1).T
        colk = np.broadcast_to(self.col, idx.shape)

        is_seg = idx < M
        j = np.where(is_seg, 0, (idx - M) % max(NC, 1))
        is_back_cyl = idx >= M + NC
        m = np.where(is_seg, idx, 0)

        # per-layer properties, gathered from segments or cylinders
        if M:
            s_k = s_seg[colk, m]
            back_k = back[colk, m] & is_seg
            seg_z0, seg_z1 = g.z0[m], g.z1[m]
            u_m = g.u0[m] + s_k * g.length[m]
            uf = np.mod(u_m / g.tile_w[m], 1.0)
            # a wall seen from the side its normal points away from would read mirrored
            uf = np.where(back_k & g.sheet[m], 1.0 - uf, uf)
            seg_tex = g.tex[m]
            seg_face = np.abs(facing[colk, m]) / dnorm[colk]
            seg_cap = back_k & ~g.sheet[m]
            seg_capoff = g.cap[m]
            seg_owner = g.owner[m]
        else:
            z = np.zeros(idx.shape)
            s_k = seg_z0 = seg_z1 = uf = seg_face = z
            seg_cap = np.zeros(idx.shape, bool)
            seg_tex = np.zeros(idx.shape + (3,), np.int64)
            seg_capoff = seg_owner = np.zeros(idx.shape, np.int64)
        if NC:
            ctex = np.concatenate([g.c_tex, np.array(world.people_tex, np.int64).reshape(-1, 3)]) if NC > C else g.c_tex
            ccap = np.concatenate([g.c_cap, np.full(NC - C, world.people_cap)]) if NC > C else g.c_cap
            cth = np.concatenate([g.c_theta, np.zeros(NC - C)]) if NC > C else g.c_theta
            tt = np.where(np.isfinite(tk), tk, 0.0)
            hx = ox + tt * dx[colk] - cxy[j, 0]
            hy = oy + tt * dy[colk] - cxy[j, 1]
            phi = np.arctan2(hy, hx)
            # the texture's centre column faces the object's theta (its "front")
            cyl_uf = np.mod((phi - cth[j]) / (2 * np.pi) + 0.5, 1.0)
            cyl_face = np.abs(hx * dx[colk] + hy * dy[colk]) / (cr[j] * dnorm[colk])
            cyl_z0, cyl_z1 = z0[j], z1[j]
            cyl_tex, cyl_capoff, cyl_owner = ctex[j], ccap[j], own[j]
        else:
            z = np.zeros(idx.shape)
            cyl_uf = cyl_face = cyl_z0 = cyl_z1 = z
            cyl_tex = np.zeros(idx.shape + (3,), np.int64)
            cyl_capoff = cyl_owner = np.zeros(idx.shape, np.int64)

        kz0 = np.where(is_seg, seg_z0, cyl_z0)
        kz1 = np.where(is_seg, seg_z1, cyl_z1)
        uf = np.where(is_seg, uf, cyl_uf)
        tex = np.where(is_seg[..., None], seg_tex, cyl_tex)
        cap = np.where(is_seg, seg_cap, is_back_cyl)
        capoff = np.where(is_seg, seg_capoff, cyl_capoff)
        face = np.clip(np.where(is_seg, seg_face, cyl_face), 0.0, 1.0)
        owner = np.where(is_seg, seg_owner, cyl_owner)

        fy, cy = self.K.fy, self.K.cy
        finite = np.isfinite(tk)
        tsafe = np.where(finite, tk, 1.0)
        r_top = np.where(finite, cy - fy * (kz1 - cz) / tsafe, np.inf)
        r_bot = np.where(finite, cy + fy * (cz - kz0) / tsafe, -np.inf)
        hgt = np.maximum(kz1 - kz0, 1e-6)
        tw, th_ = tex[..., 1], tex[..., 2]
        u_px = np.minimum((uf * tw).astype(np.int64), tw - 1)
        base = np.where(cap, capoff, tex[..., 0] + u_px)
        stride = np.where(cap, 0, tw)
        vA = np.where(cap, 0.0, (kz1 - cz) / hgt * th_)
        vB = np.where(cap, 0.0, tsafe / (fy * hgt) * th_)
        vmax = np.where(cap, 0, th_ - 1)
        # light: a little from the camera side, the rest ambient; far surfaces a bit darker
        shade = (0.62 + 0.38 * face) / (1.0 + 0.012 * tsafe * tsafe)
        shade = np.where(cap, 0.9 / (1.0 + 0.012 * tsafe * tsafe), shade)
        return _Layers(tk, r_top, r_bot, base, stride, vA, vB, vmax, shade, owner)

    def _winner(self, lay: _Layers) -> np.ndarray:
        """(H, W) index of the nearest layer covering each pixel, −1 for floor/ceiling."""
        R = self.rows
        win = np.full((self.H, self.W), -1, np.int8)
        for k in range(lay.t.shape[0] - 1, -1, -1):
            m = (R >= lay.r_top[k]) & (R <= lay.r_bot[k])
            win[m] = k
        return win

    # --- colouring --------------------------------------------------------------------------

    def _background(self, world: World, pose) -> tuple[np.ndarray, np.ndarray]:
        """Atlas index (int32) and shade (float32) of the floor/ceiling for every pixel."""
        H, W = self.H, self.W
        ox, oy, th = pose
        c, s = math.cos(th), math.sin(th)
        # the ceiling's gradient lives in the world's atlas, so it is cached on the world
        # (keyed by this image height): a Renderer serves many worlds (datasets make thousands)
        cache = world.render_cache
        ceil = cache.get(("ceiling", H, W))
        if ceil is None:
            # a gentle vertical gradient, brighter towards the top (the lights)
            grad = np.linspace(1.08, 0.92, H)[:, None] * np.array(world.ceiling, np.float64)[None, :]
            off = world.atlas.add(("ceiling", world.ceiling, H), np.clip(grad, 0, 255).astype(np.uint8)[:, None, :])[0]
            ceil = cache[("ceiling", H, W)] = np.broadcast_to((off + np.arange(H, dtype=np.int32))[:, None], (H, W))
        idx = ceil.copy()
        shade = np.ones((H, W), np.float32)
        f_off, f_w, f_h, tile = world.floor_tex
        D = self._floor_D
        # floor point under each pixel, in tile units (float32 is ample: < 0.1 mm error at 10 m)
        fx = D * np.float32((c / tile)) - D * self._lat32 * np.float32(s / tile)
        fx += np.float32(ox / tile)
        fy = D * np.float32(s / tile) + D * self._lat32 * np.float32(c / tile)
        fy += np.float32(oy / tile)
        u = ((fx - np.floor(fx)) * f_w).astype(np.int32)
        v = ((np.ceil(fy) - fy) * f_h).astype(np.int32)  # texture rows run against +y
        np.minimum(u, f_w - 1, out=u)
        np.minimum(v, f_h - 1, out=v)
        r0 = int(self.floor_rows[0]) if len(self.floor_rows) else H
        idx[r0:] = f_off + v * f_w + u
        shade[r0:] = self._floor_shade
        return idx, shade

    def render(
        self,
        world: World,
        pose: tuple[float, float, float],
        brightness: float = 1.0,
        noise_std: float = 0.0,
        rng: np.random.Generator | None = None,
        with_owner: bool = False,
    ):
        """The view from ``pose`` as BGR uint8 (and, with ``with_owner``, the (H, W) object index
        per pixel: ``World.objects`` index, −1 for scenery/floor/ceiling)."""
        lay = self._hits(world, pose)
        win = self._winner(lay)
        bg_idx, bg_shade = self._background(world, pose)
        H, W = self.H, self.W
        nk = lay.t.shape[0]
        # per-(layer, column) tables, one extra all-zero layer for the floor/ceiling pixels;
        # np.take on flat arrays is several times faster than fancy indexing here
        winb = np.where(win < 0, nk, win).astype(np.intp)
        lin = winb * W + self.col[None, :]

        def per_pixel(a: np.ndarray, dtype) -> np.ndarray:
            t = np.zeros((nk + 1, W), dtype)
            t[:nk] = a
            return np.take(t.ravel(), lin)

        v = per_pixel(lay.vA, np.float32)
        v += self.dr.astype(np.float32)[:, None] * per_pixel(lay.vB, np.float32)
        np.clip(v, 0, per_pixel(lay.vmax, np.float32), out=v)
        fg = win >= 0
        idx = per_pixel(lay.base, np.int32) + v.astype(np.int32) * per_pixel(lay.stride, np.int32)
        idx = np.where(fg, idx, bg_idx)
        shade = np.where(fg, per_pixel(lay.shade, np.float32), bg_shade)
        shade *= np.float32(brightness * world.brightness)
        # one 4-byte gather per pixel (BGRx packed in a uint32), then shade in float32
        px = np.take(world.atlas.flat32, idx).view(np.uint8).reshape(H, W, 4)
        img = px[..., :3].astype(np.float32)
        img *= shade[..., None]
        if noise_std > 0:
            img += self._noise_window(noise_std, rng)
        np.clip(img, 0, 255, out=img)
        out = img.astype(np.uint8)
        if with_owner:
            otab = np.full((nk + 1, W), -1, np.int64)
            otab[:nk] = lay.owner
            return out, np.take(otab.ravel(), lin)
        return out

    def _noise_window(self, std: float, rng: np.random.Generator | None) -> np.ndarray:
        # Fresh Gaussian noise per frame costs as much as the render; a seeded bank of noise
        # cut at a random offset each frame looks the same to a feature detector.
        rng = rng or np.random.default_rng(0)
        key = (std,)
        pad = 64
        if self._noise_key != key:
            bank_rng = np.random.default_rng(12345)
            self._noise = (bank_rng.standard_normal((self.H + pad, self.W + pad, 3)) * std).astype(np.float32)
            self._noise_key = key
        oy, ox = rng.integers(0, pad, size=2)
        return self._noise[oy:oy + self.H, ox:ox + self.W]  # type: ignore[index]


_renderers: dict[tuple, Renderer] = {}
_renderers_lock = threading.Lock()


def renderer_for(intrinsics: CameraIntrinsics, cam_z: float = 0.19) -> Renderer:
    """This thread's cached ``Renderer`` for these intrinsics and camera height.

    ``renderer_for(K, z).render(world, (x, y, theta), with_owner=True)`` gives the
    image and the per-pixel object index (``World.objects`` index, −1 = scenery).
    """
    key = (intrinsics, round(cam_z, 6), threading.get_ident())
    with _renderers_lock:
        r = _renderers.get(key)
        if r is None:
            r = _renderers[key] = Renderer(intrinsics, cam_z)
        return r


_renderer = renderer_for  # the name robotd.perception.dataset imported first


def _pose_tuple(pose) -> tuple[float, float, float]:
    if isinstance(pose, Pose2D):
        return pose.as_tuple()
    x, y, th = pose
    return float(x), float(y), float(th)


def render_view(
    world: World,
    camera_pose,
    intrinsics: CameraIntrinsics,
    cam_z: float = 0.19,
    brightness: float = 1.0,
    noise_std: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """A BGR uint8 image (H, W, 3) of ``world`` seen by a level camera.

    ``camera_pose``: the camera's (x, y, theta) in the world frame (a Pose2D or a
    3-tuple), looking along its +x, at height ``cam_z`` (m). ``brightness``
    scales the lighting (1.0 = the world's own); ``noise_std`` adds Gaussian
    pixel noise (0..255 units) drawn from ``seed``. Call from any thread.
    """
    r = renderer_for(intrinsics, cam_z)
    return r.render(world, _pose_tuple(camera_pose), brightness, noise_std, np.random.default_rng(seed))


def object_boxes(
    world: World,
    camera_pose,
    intrinsics: CameraIntrinsics,
    cam_z: float = 0.19,
    min_pixels: int = 1,
) -> list[dict]:
    """Exact ground truth for the objects visible in ``render_view(world, camera_pose, …)``.

    One dict per object with at least ``min_pixels`` visible pixels:
    ``name``, ``class``, ``box`` (x0, y0, x1, y1) in pixels — inclusive bounds of
    the visible part, ``pixels`` (visible pixel count), ``visible_fraction``
    (visible / pixels it would cover with nothing in front), ``distance``
    (horizontal distance, m, from the camera to the object's centre),
    ``surface_distance`` (nearest visible surface along the optical axis, m)
    and ``bearing`` (rad, CCW positive, of the object's centre from the optical axis).
    """
    r = renderer_for(intrinsics, cam_z)
    pose = _pose_tuple(camera_pose)
    lay = r._hits(world, pose)
    win = r._winner(lay)
    fg = win >= 0
    lin = (np.maximum(win, 0).astype(np.int64) * r.W + r.col[None, :])
    own = np.where(fg, lay.owner.ravel()[lin], -1)
    depth = np.where(fg, lay.t.ravel()[lin], np.inf)
    out = []
    ox, oy, th = pose
    for i, o in enumerate(world.objects):
        if o.cls is None:
            continue
        m = own == i
        n = int(m.sum())
        if n < min_pixels:
            continue
        ys, xs = np.nonzero(m)
        alone = r._winner(r._hits(world, pose, only_owner=i))
        full = int((alone >= 0).sum())
        dxw, dyw = o.x - ox, o.y - oy
        out.append({
            "name": o.name,
            "class": o.cls,
            "box": (int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())),
            "pixels": n,
            "visible_fraction": n / max(full, n),
            "distance": math.hypot(dxw, dyw),
            "surface_distance": float(depth[m].min()),
            "bearing": math.atan2(math.sin(math.atan2(dyw, dxw) - th), math.cos(math.atan2(dyw, dxw) - th)),
        })
    return out


class SimCamera:
    """``drivers.base.Camera`` for the simulator: renders the robot's view off the event loop.

    Frames come at ``fps`` of clock time; if a render takes longer than a frame
    period, the frames it overran are skipped (never queued). ``Frame.stamp`` is
    the clock time whose pose the image shows.

    With ``process`` (config ``sim.camera_process``, the default) the renderer
    runs in a child process (``drivers.sim.render_process``) so it never holds
    the daemon's GIL; while that child starts, or after it died and until it is
    restarted (with back-off), frames are rendered in a worker thread as before
    and health says "degraded" with the reason. ``process=False`` renders in the
    worker thread only. Both give the same pixels for the same seed and poses.
    """

    name = "camera"

    def __init__(
        self,
        world: World,
        intrinsics: CameraIntrinsics,
        clock: Clock,
        camera_pose_at: Callable[[], tuple[float, tuple[float, float, float]]],
        fps: float = 15.0,
        cam_z: float = 0.19,
        noise_std: float = 2.0,
        brightness: float = 1.0,
        seed: int = 0,
        enabled: bool = True,
        process: bool = True,
    ) -> None:
        self.world = world
        self.intrinsics = intrinsics
        self.clock = clock
        self.fps = fps
        self.cam_z = float(cam_z)
        self.noise_std = noise_std
        self.brightness = brightness
        self.enabled = enabled
        self.use_process = process
        self._pose_at = camera_pose_at
        self._renderer = Renderer(intrinsics, cam_z)
        self._rng = np.random.default_rng([seed, 2])
        self._lock = threading.Lock()
        self._failed = False
        self._closed = False
        self._started = False
        self.frames_rendered = 0
        self.frames_skipped = 0
        self.frames_in_process = 0  # of frames_rendered, those the child rendered
        self.render_seconds = 0.0  # wall time spent rendering (for benchmarks)
        self.render_cpu_seconds = 0.0  # CPU time of the renders, the child's included
        # the render process: the live one, the one starting, why the last one went, back-off
        self._proc = None
        self._proc_starting = None
        self._spawner: threading.Thread | None = None
        self._proc_lock = threading.Lock()
        self._proc_error: str | None = None
        self._proc_restarts = 0
        self._proc_backoff = PROCESS_BACKOFF_S[0]
        self._next_spawn = 0.0  # time.monotonic()

    async def start(self) -> None:
        self._started = True
        if self.enabled:
            self._maybe_spawn()  # the child takes seconds to start: begin now, not at the first frame

    async def close(self) -> None:
        self._closed = True
        with self._proc_lock:
            procs = [p for p in (self._proc, self._proc_starting) if p is not None]
            self._proc = self._proc_starting = None
        for p in procs:
            await asyncio.to_thread(p.close)

    def fail(self, failed: bool = True) -> None:
        """Test hook: a failed camera yields no frames and reports health "down"."""
        self._failed = failed

    def health(self) -> DeviceHealth:
        counters = {"frames": self.frames_rendered, "skipped": self.frames_skipped,
                    "in_process": self.frames_in_process, "render_restarts": self._proc_restarts}
        now = self.clock.now()
        if not self.enabled:
            return DeviceHealth(self.name, "absent", "camera disabled (sim.camera = false)", now, counters)
        if self._failed:
            return DeviceHealth(self.name, "down", "simulated camera failure", now, counters)
        if not self.use_process:
            return DeviceHealth(self.name, "ok", "simulated Pi Camera v2 (rendered in a thread)", now, counters)
        proc = self._proc
        if proc is not None:
            rc = proc.returncode()  # also reaps a child that died while nobody asked for a frame
            if rc is None:
                return DeviceHealth(self.name, "ok", f"simulated Pi Camera v2 (render process pid {proc.pid})",
                                    now, counters)
            self._lost(proc, f"render process (pid {proc.pid}) exited (exit code {rc})")
        if self._proc_error is None:
            return DeviceHealth(self.name, "ok", "simulated Pi Camera v2 (render process starting; "
                                "rendering in a thread meanwhile)", now, counters)
        wait = max(0.0, self._next_spawn - time.monotonic())
        return DeviceHealth(self.name, "degraded", f"{self._proc_error}; restart #{self._proc_restarts} "
                            f"{'in %.1f s' % wait if wait > 0 else 'under way'}; rendering in a thread meanwhile",
                            now, counters)

    def render_process_pid(self) -> int | None:
        """The live render process's pid (benchmarks count its CPU and memory), else None."""
        p = self._proc
        return p.pid if p is not None else None

    # --- the render process -----------------------------------------------------------------

    def _maybe_spawn(self) -> None:
        """Start a child in a worker thread if none is running or starting and the back-off allows."""
        if not self.use_process or self._closed or not self.enabled:
            return
        with self._proc_lock:
            if self._proc is not None or (self._spawner is not None and self._spawner.is_alive()):
                return
            if time.monotonic() < self._next_spawn:
                return
            self._spawner = threading.Thread(target=self._spawn, name="camera-render-spawn", daemon=True)
            self._spawner.start()

    def _spawn(self) -> None:
        from drivers.sim.render_process import RenderProcess

        proc = RenderProcess(self.world, self.intrinsics, self.cam_z)
        with self._proc_lock:
            if self._closed:
                return
            self._proc_starting = proc
        try:
            proc.start()
        except Exception as e:  # spawn impossible, child crashed on import, …: stay on the thread renderer
            proc.close()
            with self._proc_lock:
                self._proc_starting = None
                if not self._closed:
                    self._schedule_restart(f"render process failed to start: {e}")
            return
        with self._proc_lock:
            self._proc_starting = None
            if self._closed:
                keep = False
            else:
                self._proc = proc
                keep = True
        if not keep:
            proc.close()

    def _schedule_restart(self, why: str) -> None:
        # (under _proc_lock)
        self._proc_error = why
        self._proc_restarts += 1
        self._next_spawn = time.monotonic() + self._proc_backoff
        self._proc_backoff = min(self._proc_backoff * 2.0, PROCESS_BACKOFF_S[1])

    def _lost(self, proc, why: str) -> None:
        """``proc`` died or hung: forget it (reaping it in the background) and schedule a restart."""
        with self._proc_lock:
            if self._proc is not proc:
                return
            self._proc = None
            if proc.started_at is not None and time.monotonic() - proc.started_at > PROCESS_STABLE_S:
                self._proc_backoff = PROCESS_BACKOFF_S[0]  # it ran well for a while: this is not a crash loop
            if not self._closed:
                self._schedule_restart(why)
        threading.Thread(target=proc.close, name="camera-render-reap", daemon=True).start()

    async def _render_in_process(self, proc, stamp_pose) -> tuple[float, np.ndarray]:
        stamp, pose = stamp_pose
        with self._lock:
            brightness = self.brightness * (1.0 + 0.02 * self._rng.standard_normal())
            state = self._rng.bit_generator.state
        timeout = max(PROCESS_REPLY_TIMEOUT_S, 10.0 / self.fps)
        img, reply = await proc.render(pose, brightness, self.noise_std, state, timeout)
        with self._lock:
            # the child drew this frame's noise from our generator's state: carry on from where it got
            self._rng.bit_generator.state = reply.rng_state
            self.render_seconds += reply.wall_s
            self.render_cpu_seconds += reply.cpu_s
            self.frames_rendered += 1
            self.frames_in_process += 1
        if self._proc_error is not None and proc.frames >= 1:
            self._proc_error = None  # the restarted child works: health is "ok" again
        return stamp, img

    async def _render(self, stamp_pose) -> tuple[float, np.ndarray]:
        from drivers.sim.render_process import RenderProcessDied

        proc = self._proc
        if proc is not None:
            try:
                return await self._render_in_process(proc, stamp_pose)
            except RenderProcessDied as e:
                self._lost(proc, str(e))
                if self._closed:
                    raise
        self._maybe_spawn()
        return await asyncio.to_thread(self.render_now, stamp_pose)

    # --- rendering ----------------------------------------------------------------------------

    def render_now(self, stamp_pose: tuple[float, tuple[float, float, float]] | None = None) -> tuple[float, np.ndarray]:
        """Render the view at ``(stamp, camera pose)`` (default: now) in this thread. Blocking; for a worker thread."""
        with self._lock:
            stamp, pose = stamp_pose if stamp_pose is not None else self._pose_at()
            t0, c0 = time.perf_counter(), time.thread_time()
            img = self._renderer.render(self.world, pose, self.brightness * (1.0 + 0.02 * self._rng.standard_normal()),
                                        self.noise_std, self._rng)
            self.render_seconds += time.perf_counter() - t0
            self.render_cpu_seconds += time.thread_time() - c0
            self.frames_rendered += 1
            return stamp, img

    async def frames(self) -> AsyncIterator[Frame]:
        period = 1.0 / self.fps
        seq = 0
        next_t = self.clock.now()
        self._maybe_spawn()
        while not self._closed:
            await self.clock.sleep_until(next_t)
            if self._closed:
                break
            if self._failed or not self.enabled:
                next_t = self.clock.now() + period
                continue
            try:
                stamp, img = await self._render(self._pose_at())
            except Exception:
                if self._closed:
                    break  # close() took the child away mid-frame
                raise
            seq += 1
            yield Frame(stamp=stamp, image=img, seq=seq)
            now = self.clock.now()
            next_t += period
            if next_t < now:  # overran: skip the missed slots instead of bursting
                missed = int((now - next_t) / period) + 1
                self.frames_skipped += missed
                next_t += missed * period
