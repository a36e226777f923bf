"""What a lidar, a camera and a wheel base give and take.

The daemon only ever sees these Protocols; the simulator (``drivers.sim``) and
the real devices (``drivers.lds``, ``drivers.opencr``, ``drivers.xl430``,
``drivers.camera``) implement exactly them. All values are SI at this boundary:
device units (ticks, 0.229 rpm, mm, 0.01°) never leave a driver.

Lifecycle: the daemon calls ``start()`` once, iterates the stream(s), and calls
``close()`` on shutdown. A stream does not end when the device disappears: the
driver reports it through ``health()``, reconnects with back-off and resumes
yielding. Streams end only after ``close()``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Protocol, runtime_checkable

from robotd.messages import CameraIntrinsics, DeviceHealth, Frame, Odometry, Scan


@runtime_checkable
class Device(Protocol):
    name: str

    async def start(self) -> None:
        """Open the device (or begin retrying to); must not block the event loop."""

    async def close(self) -> None:
        """Release the device. Idempotent."""

    def health(self) -> DeviceHealth:
        """Current state, cheap to call (the daemon polls it)."""


@runtime_checkable
class Lidar(Device, Protocol):
    async def scans(self) -> AsyncIterator[Scan]:
        """One ``Scan`` per revolution (LDS: 5 Hz), beams counter-clockwise, ranges in m."""
        yield  # type: ignore[misc]


@runtime_checkable
class Camera(Device, Protocol):
    intrinsics: CameraIntrinsics

    async def frames(self) -> AsyncIterator[Frame]:
        """BGR uint8 frames at the configured rate; a busy consumer should just take the newest."""
        yield  # type: ignore[misc]


@runtime_checkable
class WheelBase(Device, Protocol):
    async def odometry(self) -> AsyncIterator[Odometry]:
        """``base_link`` in ``odom`` from the wheel encoders (and IMU yaw if configured), ≥ 10 Hz."""
        yield  # type: ignore[misc]

    async def set_velocity(self, linear: float, angular: float) -> None:
        """Command a body twist: linear m/s (+forward), angular rad/s (+CCW). Clamped to limits.

        Only the motion service calls this. Raises on a link failure so the
        caller knows the command did not reach the wheels.
        """

    async def stop(self) -> None:
        """Zero the wheels now. Must be safe to call at any time, including when the link is down."""

    def battery_voltage(self) -> float | None:
        """Volts, or None when the base does not report it."""
