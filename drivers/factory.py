"""Builds the real devices for a non-sim profile (``robotd --profile burger``) from the config.

Nothing here touches hardware: every driver opens its port in ``start()`` and
keeps retrying, so a missing device is reported through ``health()`` (with the
port and the ``dialout`` hint) while the daemon and its API keep running.
"""

from __future__ import annotations

from drivers.base import Camera, Lidar, WheelBase
from robotd.clock import Clock
from robotd.config import Config


def build_devices(cfg: Config, clock: Clock) -> tuple[Lidar, Camera | None, WheelBase]:
    from drivers.lds import LdsLidar

    lidar = LdsLidar(cfg.lidar.port, clock, model=cfg.lidar.model, baud=cfg.lidar.baud)
    camera: Camera | None = None
    if cfg.camera.enabled:
        from drivers.camera import RobotCamera

        camera = RobotCamera(cfg.camera, clock)
    base: WheelBase
    if cfg.base.kind == "xl430":
        from drivers.xl430 import XL430Base

        base = XL430Base(cfg, clock)
    else:
        from drivers.opencr import OpenCRBase

        base = OpenCRBase(cfg, clock)
    return lidar, camera, base
