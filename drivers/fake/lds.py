"""Fake LDS-01 and LDS-02 lidars: packets of a known scene, streamed on a pty at the real rate.

The encoders here are written from the packet descriptions (not from the
parsers) so a test that round-trips through them checks the parsers against
the format, including the clockwise spin.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable

from drivers.fake.pty import FakePort

Scene = Callable[[float], float]  # counter-clockwise bearing (deg, 0..360) → range (m); 0 = no return


def room_with_object(wall: float = 2.0, obj_bearing: float = 90.0, obj_range: float = 0.5, obj_width_deg: float = 5.0) -> Scene:
    """A round room of radius ``wall`` with one object at ``obj_bearing`` degrees (CCW from +x)."""

    def scene(bearing: float) -> float:
        d = (bearing - obj_bearing + 180.0) % 360.0 - 180.0
        return obj_range if abs(d) <= obj_width_deg / 2.0 else wall

    return scene


def _neato_checksum(data: bytes) -> int:
    c = 0
    for (w,) in struct.iter_unpack("<H", data[:40]):
        c = ((c << 1) + w) & 0xFFFFFFFF
    return ((c & 0x7FFF) + (c >> 15)) & 0x7FFF


def encode_lds01_packet(
    index: int, rpm: float, ranges_mm: list[int], intensities: list[int] | None = None, good_checksum: bool = True
) -> bytes:
    """One 42-byte LDS-01 packet; ``index`` 0..59 (sent as 0xA0 + index)."""
    intensities = intensities or [1000] * 6
    body = bytearray([0xFA, 0xA0 + index]) + struct.pack("<H", int(round(rpm * 10)) & 0xFFFF)
    for k in range(6):
        body += struct.pack("<HHH", intensities[k] & 0xFFFF, ranges_mm[k] & 0xFFFF, 0)
    chk = _neato_checksum(bytes(body))
    if not good_checksum:
        chk ^= 0x1234
    return bytes(body) + struct.pack("<H", chk)


def _crc8_4d(data: bytes) -> int:
    c = 0
    for b in data:
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x4D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c


def encode_lds02_packet(
    speed_dps: int, start_cdeg: int, end_cdeg: int, ranges_mm: list[int], confidences: list[int] | None = None,
    timestamp_ms: int = 0, good_crc: bool = True,
) -> bytes:
    """One 47-byte LDS-02 packet; angles in 0.01° clockwise."""
    confidences = confidences or [200] * 12
    body = bytearray(b"\x54\x2c") + struct.pack("<HH", speed_dps & 0xFFFF, start_cdeg % 36000)
    for k in range(12):
        body += struct.pack("<HB", ranges_mm[k] & 0xFFFF, confidences[k] & 0xFF)
    body += struct.pack("<HH", end_cdeg % 36000, timestamp_ms & 0xFFFF)
    crc = _crc8_4d(bytes(body))
    if not good_crc:
        crc ^= 0x5A
    return bytes(body) + bytes([crc])


class _FakeLidar:
    """Streams packets on a ``FakePort`` from a thread, in real time."""

    def __init__(self, path: str, scene: Scene | None = None, hz: float = 5.0) -> None:
        self.port = FakePort(path)
        self.scene = scene or room_with_object()
        self.hz = hz
        self.bad_checksums = False  # every packet's checksum wrong (firmware that does not use it)
        self.garbage_every = 0  # insert random junk after every N-th packet
        self.corrupt_fraction = 0.0  # flip one byte inside this fraction of packets (a noisy cable)
        self.commands = bytearray()  # what the driver sent us ('b', 'e')
        self.bytes_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> _FakeLidar:
        self.port.plug()
        self._thread = threading.Thread(target=self._run, name=f"fake-{type(self).__name__}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(2.0)
        self.commands += self.port.read(64)  # what arrived since the thread's last look
        self.port.unplug()

    def unplug(self) -> None:
        self.port.unplug()

    def replug(self) -> None:
        self.port.plug()

    def packets_per_second(self) -> float:
        raise NotImplementedError

    def packet(self, seq: int) -> bytes:
        raise NotImplementedError

    def _run(self) -> None:
        import random

        rng = random.Random(7)
        t0 = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) * self.packets_per_second())
            out = bytearray()
            while seq < due:
                pkt = self.packet(seq)
                if self.corrupt_fraction and rng.random() < self.corrupt_fraction:
                    b = bytearray(pkt)
                    b[rng.randrange(4, len(b) - 2)] ^= 0x5A
                    pkt = bytes(b)
                out += pkt
                if self.garbage_every and seq % self.garbage_every == self.garbage_every - 1:
                    out += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
                seq += 1
            if out and self.port.plugged:
                self.bytes_sent += self.port.write(bytes(out))
            got = self.port.read(64)
            if got:
                self.commands += got
            self._stop.wait(0.01)


class FakeLds01(_FakeLidar):
    """HLS-LFCD2: 60 packets per revolution, readings running clockwise."""

    rpm_noise = 0.0

    def packets_per_second(self) -> float:
        return 60.0 * self.hz

    def packet(self, seq: int) -> bytes:
        index = seq % 60
        ranges = []
        for k in range(6):
            n = 6 * index + k
            r = self.scene(float(359 - n))  # reading n is the counter-clockwise beam (359 − n)°
            ranges.append(int(round(r * 1000)))
        return encode_lds01_packet(index, self.hz * 60.0, ranges, [800 + k for k in range(6)], not self.bad_checksums)


class FakeLds02(_FakeLidar):
    """LD08: ≈ 2300 points/s in packets of 12, angles clockwise in 0.01°."""

    POINTS_PER_REV = 456

    def packets_per_second(self) -> float:
        return self.POINTS_PER_REV * self.hz / 12.0

    def packet(self, seq: int) -> bytes:
        step = 36000.0 / self.POINTS_PER_REV
        first = seq * 12
        start = (first * step) % 36000.0
        ranges = []
        for k in range(12):
            cw = (start + k * step) % 36000.0
            ranges.append(int(round(self.scene((36000.0 - cw) % 36000.0 / 100.0) * 1000)))
        end = (start + 11 * step) % 36000.0
        ts = int(seq / self.packets_per_second() * 1000) % 30000
        return encode_lds02_packet(int(round(360 * self.hz)), int(start), int(end), ranges, None, ts, not self.bad_checksums)


def scene_bearing_error(scene_bearing: float, ranges, obj_range: float, tol_m: float = 0.05) -> float:
    """Degrees between ``scene_bearing`` and the centre of the beams that see the object (test helper)."""
    hits = [i for i, r in enumerate(ranges) if abs(float(r) - obj_range) < tol_m]
    if not hits:
        return math.inf
    # circular mean of the hit beams
    s = sum(math.sin(math.radians(i)) for i in hits)
    c = sum(math.cos(math.radians(i)) for i in hits)
    centre = math.degrees(math.atan2(s, c)) % 360.0
    return abs((centre - scene_bearing + 180.0) % 360.0 - 180.0)
