"""An oracle detector for the simulator: detections made from its ground truth (tests and benchmarks only).

The navigation benchmark measures navigation, not the recogniser: with this
"oracle" detector the object map sees what a good detector would — objects in
the camera's field of view, within range, not hidden behind a wall, a box or a
person (raycast in the simulated world) — with a few centimetres of position
noise and an occasional miss. Positions are relative measurements put into the
*map* frame through the daemon's own pose estimate (``bus.pose``), exactly as
the perception service does, so odometry drift and mapping errors count.
It is used only when asked for (``bench/nav.py --detector truth``, tests).
"""

from __future__ import annotations

import math

import numpy as np

from robotd.messages import Detection, Detections, Pose2D, wrap_angle


class TruthDetector:
    def __init__(self, ctx, rate_hz: float = 4.0, max_range: float = 2.6, noise: float = 0.03, miss_rate: float = 0.1,
                 seed: int = 0) -> None:
        self.ctx = ctx
        self.rate_hz = rate_hz
        self.max_range = max_range
        self.noise = noise
        self.miss_rate = miss_rate
        self.rng = np.random.default_rng(seed)
        self.hfov = math.radians(ctx.cfg.camera.hfov_deg)
        self.frames = 0

    def detect(self) -> Detections | None:
        ctx = self.ctx
        sim = ctx.sim
        est = ctx.bus.pose.latest
        if sim is None or est is None:
            return None
        from drivers.sim.lidar import raycast

        true = sim.pose()
        # the robot in the map at this very instant: the sim's odometry now, through the estimator's
        # map → odom correction (bus.pose may be a few tens of ms old, which a turning robot cannot afford)
        robot_map = est.map_to_odom.compose(sim.drive.odom)
        cx, cy, cth = sim.camera_pose(true)
        items = []
        for o in sim.world.objects:
            if o.cls is None:
                continue
            dx, dy = o.x - cx, o.y - cy
            d = math.hypot(dx, dy)
            b = wrap_angle(math.atan2(dy, dx) - cth)
            if d > self.max_range or d < 0.15 or abs(b) > self.hfov / 2 - math.radians(3):
                continue
            z = o.z0 + 0.5 * o.height
            hit = raycast(sim.world, np.array([cx]), np.array([cy]), np.array([cth + b]), z, d + 1.0)[0]
            if hit < d - 0.5 * max(o.size) - 0.05:
                continue  # hidden
            if self.rng.random() < self.miss_rate:
                continue
            rel = true.between(Pose2D(o.x, o.y, 0.0))  # the object in base_link, as a detector+lidar measure it
            rx, ry = rel.x + self.rng.normal(0, self.noise), rel.y + self.rng.normal(0, self.noise)
            mx, my = robot_map.transform_point(rx, ry)
            # like the real ranging: ``distance`` is to the near surface the lidar sees, the map
            # position is the object's centre (a 0.28 m can's surface is 0.14 m nearer than its centre)
            dc = math.hypot(rx, ry)
            centre = math.hypot(rel.x, rel.y)
            along = raycast(sim.world, np.array([true.x]), np.array([true.y]),
                            np.array([math.atan2(o.y - true.y, o.x - true.x)]), z, centre + 0.5)[0]
            depth = centre - along if centre - 0.5 * max(o.size) - 0.02 <= along <= centre else 0.5 * min(o.size)
            if o.shape == "plate":
                depth = 0.0  # flat on its wall: surface and centre are one
            items.append(Detection(o.cls, 0.9, (0, 0, 1, 1), math.atan2(ry, rx), max(0.05, dc - depth), (mx, my)))
        self.frames += 1
        present = tuple((d.class_name, 0.9) for d in items)
        return Detections(ctx.clock.now(), self.frames, tuple(items), robot_map, 0.0, present)

    async def run(self) -> None:
        from robotd.clock import Rate

        rate = Rate(self.ctx.clock, self.rate_hz)
        while True:
            d = self.detect()
            if d is not None:
                self.ctx.bus.detections.publish(d)
            await rate.sleep()
