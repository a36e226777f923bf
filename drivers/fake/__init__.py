"""Fake devices on pseudo-terminals, for tests and benchmarks of the real drivers.

Each fake owns a pty and a stable symlink path (``tmpdir/ttyUSB0 → /dev/pts/N``)
so the driver's configured port never changes; ``unplug()`` closes the pty and
removes the link (as a USB unplug removes the device node), ``replug()`` makes a
fresh pty behind the same path.
"""

from drivers.fake.dxl import FakeDxlBus, FakeOpenCR, FakeXL430, fake_opencr, fake_xl430_bus
from drivers.fake.lds import FakeLds01, FakeLds02, encode_lds01_packet, encode_lds02_packet, room_with_object
from drivers.fake.pty import FakePort

__all__ = [
    "FakeDxlBus",
    "FakeLds01",
    "FakeLds02",
    "FakeOpenCR",
    "FakePort",
    "FakeXL430",
    "encode_lds01_packet",
    "encode_lds02_packet",
    "fake_opencr",
    "fake_xl430_bus",
    "room_with_object",
]
