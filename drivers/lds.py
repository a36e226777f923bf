"""LDS-01 (HLS-LFCD2) and LDS-02 (LD08) lidars: byte-stream parsers, revolution assembly, serial reader.

Both sensors spin clockwise seen from above; ``Scan`` beams run counter-clockwise,
so the assemblers reorder. Both parsers take arbitrary chunks of bytes, never
raise, resynchronise past garbage, count what they had to drop, and only ever
produce ranges inside the sensor's valid band (0.0 = no return).

LDS-01 packet (42 bytes): ``FA``, index ``A0..DB`` (6° each), speed u16 LE (rpm×10),
6 × {intensity u16, range u16 mm, reserved u16}, checksum u16. Reading
n = 6·(index−0xA0)+k is the counter-clockwise beam (359−n)° (what ROBOTIS' driver
publishes). ROBOTIS never checks the checksum; we compute the only public formula
(Neato XV-11's) and, if a well-formed stream fails it on every packet, warn once
and fall back to structural validation instead of dropping everything.

LDS-02 packet (47 bytes): ``54 2C``, speed u16 (°/s), start angle u16 (0.01°),
12 × {distance u16 mm, confidence u8}, end angle u16, timestamp u16 (ms), CRC-8
(poly 0x4D) over the first 46 bytes.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from drivers.serial_link import Backoff, HealthTracker, Latest, describe_open_error
from robotd.clock import Clock
from robotd.messages import DeviceHealth, Scan

log = logging.getLogger("robotd.drivers.lds")

BEAMS = 360
LDS01_BAUD = 230400
LDS02_BAUD = 115200
LDS01_RANGE = (0.12, 3.5)
LDS02_RANGE = (0.16, 8.0)
GAP_REVOLUTIONS = 1.5  # a silence this many revolutions long ends the revolution being assembled

# ---------------------------------------------------------------------------------------- LDS-01

LDS01_LEN = 42
LDS01_START = 0xFA
LDS01_INDEX0 = 0xA0
LDS01_PACKETS = 60
_LDS01_STRUCT = struct.Struct("<BBH" + "HHH" * 6 + "H")
_WORDS20 = struct.Struct("<20H")
LDS01_MAX_RPM = 1000.0  # far above the 300 rpm nominal; anything beyond is corruption


def lds01_checksum(packet: bytes | bytearray | memoryview) -> int:
    """The Neato XV-11 checksum over the 20 little-endian words of bytes 0–39 (uint32 arithmetic)."""
    c = 0
    for w in _WORDS20.unpack_from(packet, 0):
        c = ((c << 1) + w) & 0xFFFFFFFF
    return ((c & 0x7FFF) + (c >> 15)) & 0x7FFF


@dataclass(frozen=True, slots=True)
class Lds01Packet:
    index: int  # 0..59 (the wire byte minus 0xA0)
    rpm: float
    ranges_mm: tuple[int, ...]  # six readings, clockwise; 0 = no return (already range-checked)
    intensities: tuple[int, ...]


class Lds01Parser:
    """Bytes in, checked ``Lds01Packet`` s out. ``feed`` never raises."""

    # How many well-formed packets must all fail the checksum before we stop trusting it.
    FALLBACK_AFTER = 60

    def __init__(self, name: str = "lidar", port: str = "?") -> None:
        self.name = name
        self.port = port
        self.buf = bytearray()
        self.packets = 0
        self.malformed = 0  # packets dropped (bad checksum, bad structure)
        self.skipped_bytes = 0
        self.checksum_mismatches = 0
        self.checksum_matches = 0
        self.structural_only = False  # set once the checksum has proved not to apply
        self._mismatch_run = 0
        self._last_report = 0

    @staticmethod
    def _structure_ok(buf: bytearray, i: int) -> bool:
        if buf[i] != LDS01_START or not (LDS01_INDEX0 <= buf[i + 1] < LDS01_INDEX0 + LDS01_PACKETS):
            return False
        speed = buf[i + 2] | (buf[i + 3] << 8)
        return speed / 10.0 <= LDS01_MAX_RPM

    def feed(self, data: bytes | bytearray | memoryview) -> list[Lds01Packet]:
        buf = self.buf
        buf += data
        out: list[Lds01Packet] = []
        pos = 0
        n = len(buf)
        lo, hi = LDS01_RANGE[0] * 1000, LDS01_RANGE[1] * 1000
        while True:
            i = buf.find(b"\xfa", pos)
            if i < 0:
                self.skipped_bytes += n - pos
                pos = n
                break
            self.skipped_bytes += i - pos
            pos = i
            if n - i < LDS01_LEN:
                break
            if not self._structure_ok(buf, i):
                pos = i + 1
                self.skipped_bytes += 1
                continue
            if self.structural_only:
                # Without a usable checksum, a packet must also be followed by the next header
                # (or the end of what we have): a lone 0xFA inside data rarely passes both.
                j = i + LDS01_LEN
                if n - j >= 2 and not (buf[j] == LDS01_START and LDS01_INDEX0 <= buf[j + 1] < LDS01_INDEX0 + LDS01_PACKETS):
                    self.malformed += 1
                    pos = i + 1
                    continue
                if n - j < 2:
                    break  # wait for the next header before deciding
            else:
                want = buf[i + 40] | (buf[i + 41] << 8)
                if lds01_checksum(memoryview(buf)[i : i + 40]) != want:
                    self.checksum_mismatches += 1
                    self._mismatch_run += 1
                    if self.checksum_matches == 0 and self._mismatch_run >= self.FALLBACK_AFTER:
                        self.structural_only = True
                        log.warning(
                            "%s on %s: every one of %d well-formed LDS-01 packets fails the checksum; "
                            "this firmware does not use it, validating packet structure instead",
                            self.name, self.port, self._mismatch_run,
                        )
                        continue  # re-examine this packet structurally
                    self.malformed += 1
                    pos = i + 1
                    continue
                self.checksum_matches += 1
                self._mismatch_run = 0
            f = _LDS01_STRUCT.unpack_from(buf, i)
            ranges = []
            intens = []
            for k in range(6):
                r = f[4 + 3 * k]
                ranges.append(r if lo <= r <= hi else 0)
                intens.append(f[3 + 3 * k] if r and lo <= r <= hi else 0)
            out.append(Lds01Packet(f[1] - LDS01_INDEX0, f[2] / 10.0, tuple(ranges), tuple(intens)))
            self.packets += 1
            pos = i + LDS01_LEN
        if pos:
            del buf[:pos]
        if len(buf) > 4 * LDS01_LEN:  # cannot happen (find() consumed it); belt and braces
            self.skipped_bytes += len(buf)
            buf.clear()
        return out


class Lds01Assembler:
    """Collects LDS-01 packets into one counter-clockwise 360-beam ``Scan`` per revolution."""

    def __init__(self) -> None:
        self._ranges = np.zeros(BEAMS, np.float32)
        self._intens = np.zeros(BEAMS, np.float32)
        self._seen = 0
        self._last_index = -1
        self._t0: float | None = None
        self._rpm: list[float] = []
        self._last_stamp = 0.0
        self.last_scan_time = 0.2

    def add(self, pkt: Lds01Packet, stamp: float) -> Scan | None:
        out = None
        # Silence longer than a revolution means the index has wrapped unseen: what follows belongs
        # to another revolution. (Stamps are arrival times, so shorter gaps may be host jitter.)
        gap = self._seen and stamp - self._last_stamp > GAP_REVOLUTIONS * self.last_scan_time
        if self._seen and (pkt.index <= self._last_index or gap):
            out = self._finish(stamp)
        self._last_stamp = stamp
        if self._t0 is None:
            # Extrapolate back to reading 0 so a revolution that starts mid-way keeps its timing.
            self._t0 = stamp - pkt.index * self.last_scan_time / LDS01_PACKETS
        base = 6 * pkt.index
        for k in range(6):
            beam = 359 - (base + k)
            self._ranges[beam] = pkt.ranges_mm[k] * 0.001
            self._intens[beam] = pkt.intensities[k]
        self._seen += 1
        self._last_index = pkt.index
        if pkt.rpm > 0:
            self._rpm.append(pkt.rpm)
        return out

    def _finish(self, next_stamp: float) -> Scan | None:
        t0 = self._t0 if self._t0 is not None else next_stamp
        rpm = float(np.median(self._rpm)) if self._rpm else 0.0
        scan_time = 60.0 / rpm if rpm > 1.0 else max(1e-3, next_stamp - t0)
        self.last_scan_time = scan_time
        dt = scan_time / BEAMS
        ranges, intens = self._ranges, self._intens
        seen = self._seen
        self._ranges = np.zeros(BEAMS, np.float32)
        self._intens = np.zeros(BEAMS, np.float32)
        self._seen, self._last_index, self._t0, self._rpm = 0, -1, None, []
        if seen < LDS01_PACKETS // 2:
            return None  # a fragment (start-up, a stall): not worth publishing as a scan
        # Reading n was measured at t0 + n·dt and lives at beam 359−n, so beam 0 is the
        # latest and time runs backwards with the beam index (the sensor spins clockwise).
        return Scan(
            stamp=t0 + (BEAMS - 1) * dt,
            ranges=ranges,
            angle_min=0.0,
            angle_increment=2.0 * math.pi / BEAMS,
            range_min=LDS01_RANGE[0],
            range_max=LDS01_RANGE[1],
            time_increment=-dt,
            scan_time=scan_time,
            intensities=intens,
        )


# ---------------------------------------------------------------------------------------- LDS-02

LDS02_LEN = 47
LDS02_HEADER = b"\x54\x2c"
LDS02_POINTS = 12
_LDS02_STRUCT = struct.Struct("<BBHH" + "HB" * 12 + "HHB")
LDS02_MAX_SPEED = 3600 * 2  # °/s: 20 Hz, four times the nominal 5 Hz


def _crc8_table() -> bytes:
    t = bytearray(256)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x4D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[i] = c
    return bytes(t)


_CRC8 = _crc8_table()


def lds02_crc8(data: bytes | bytearray | memoryview) -> int:
    """CRC-8, polynomial 0x4D, init 0, no reflection, no final XOR."""
    c = 0
    t = _CRC8
    for b in data:
        c = t[c ^ b]
    return c


@dataclass(frozen=True, slots=True)
class Lds02Packet:
    speed_dps: float
    angles_cdeg: tuple[int, ...]  # 12 clockwise angles, 0..35999 (0.01°)
    ranges_mm: tuple[int, ...]  # 0 = no return (already range-checked)
    confidences: tuple[int, ...]
    timestamp_ms: int


class Lds02Parser:
    """Bytes in, CRC-checked ``Lds02Packet`` s out. ``feed`` never raises."""

    def __init__(self, name: str = "lidar", port: str = "?") -> None:
        self.name = name
        self.port = port
        self.buf = bytearray()
        self.packets = 0
        self.malformed = 0
        self.skipped_bytes = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[Lds02Packet]:
        buf = self.buf
        buf += data
        out: list[Lds02Packet] = []
        pos = 0
        n = len(buf)
        lo, hi = LDS02_RANGE[0] * 1000, LDS02_RANGE[1] * 1000
        mv = memoryview(buf)
        try:
            while True:
                i = buf.find(LDS02_HEADER, pos)
                if i < 0:
                    keep = 1 if n > pos and buf[n - 1] == 0x54 else 0
                    self.skipped_bytes += n - pos - keep
                    pos = n - keep
                    break
                self.skipped_bytes += i - pos
                pos = i
                if n - i < LDS02_LEN:
                    break
                if lds02_crc8(mv[i : i + 46]) != buf[i + 46]:
                    self.malformed += 1
                    pos = i + 1
                    continue
                f = _LDS02_STRUCT.unpack_from(buf, i)
                speed, start, end = f[2], f[3], f[28]
                if start >= 36000 or end >= 36000 or speed > LDS02_MAX_SPEED:
                    self.malformed += 1  # CRC passed by chance, values impossible
                    pos = i + 1
                    continue
                step = ((end - start + 36000) % 36000) / (LDS02_POINTS - 1)
                angles = tuple(int(start + k * step) % 36000 for k in range(LDS02_POINTS))
                ranges = []
                confs = []
                for k in range(LDS02_POINTS):
                    r = f[4 + 2 * k]
                    ok = lo <= r <= hi
                    ranges.append(r if ok else 0)
                    confs.append(f[5 + 2 * k] if ok else 0)
                out.append(Lds02Packet(float(speed), angles, tuple(ranges), tuple(confs), f[29]))
                self.packets += 1
                pos = i + LDS02_LEN
        finally:
            mv.release()
        if pos:
            del buf[:pos]
        return out


class Lds02Assembler:
    """Bins LDS-02 points (≈ 460 per revolution) into a counter-clockwise 360-beam ``Scan``.

    A revolution ends when the clockwise angle wraps past 0°. Where two points
    fall into one 1° beam the nearer wins (the safe choice for obstacle checks).
    """

    def __init__(self) -> None:
        self._ranges = np.zeros(BEAMS, np.float32)
        self._intens = np.zeros(BEAMS, np.float32)
        self._points = 0
        self._last_angle = -1
        self._t0: float | None = None
        self._speed: list[float] = []
        self._last_stamp = 0.0
        self.last_scan_time = 0.2

    def add(self, pkt: Lds02Packet, stamp: float) -> Scan | None:
        out = None
        if self._points and stamp - self._last_stamp > GAP_REVOLUTIONS * self.last_scan_time:
            out = self._finish(stamp)  # a silence longer than a revolution: do not mix two revolutions
        self._last_stamp = stamp
        for a, r, c in zip(pkt.angles_cdeg, pkt.ranges_mm, pkt.confidences):
            if a < self._last_angle - 18000 and self._points:  # wrapped past 0°
                out = self._finish(stamp)
            if self._t0 is None:
                self._t0 = stamp - (a / 36000.0) * self.last_scan_time
            self._last_angle = a
            self._points += 1
            if r:
                beam = int(round((36000 - a) / 100.0)) % BEAMS
                m = r * 0.001
                cur = self._ranges[beam]
                if cur == 0.0 or m < cur:
                    self._ranges[beam] = m
                    self._intens[beam] = c
        if pkt.speed_dps > 0:
            self._speed.append(pkt.speed_dps)
        return out

    def _finish(self, next_stamp: float) -> Scan | None:
        t0 = self._t0 if self._t0 is not None else next_stamp
        speed = float(np.median(self._speed)) if self._speed else 0.0
        scan_time = 360.0 / speed if speed > 1.0 else max(1e-3, next_stamp - t0)
        self.last_scan_time = scan_time
        dt = scan_time / BEAMS
        ranges, intens, points = self._ranges, self._intens, self._points
        self._ranges = np.zeros(BEAMS, np.float32)
        self._intens = np.zeros(BEAMS, np.float32)
        self._points, self._last_angle, self._t0, self._speed = 0, -1, None, []
        if points < 60:
            return None
        return Scan(
            stamp=t0 + (BEAMS - 1) * dt,
            ranges=ranges,
            angle_min=0.0,
            angle_increment=2.0 * math.pi / BEAMS,
            range_min=LDS02_RANGE[0],
            range_max=LDS02_RANGE[1],
            time_increment=-dt,
            scan_time=scan_time,
            intensities=intens,
        )


# ---------------------------------------------------------------------------------------- detection

Model = Literal["lds01", "lds02"]


def detect_model(sample: bytes) -> Model | None:
    """Which lidar produced ``sample`` (≥ a few packets' worth), or None if neither parses."""
    p1 = Lds01Parser()
    p1.FALLBACK_AFTER = 3  # a short sample: structure is enough to tell the two apart
    n1 = len(p1.feed(sample))
    n2 = len(Lds02Parser().feed(sample))
    if n1 >= 3 and n1 >= n2:
        return "lds01"
    if n2 >= 3:
        return "lds02"
    return None


# ---------------------------------------------------------------------------------------- driver


class LdsLidar:
    """An LDS-01 or LDS-02 on a serial port; implements ``drivers.base.Lidar``.

    A reader thread owns the port: open (detecting the model if configured
    ``auto``), read, parse, assemble, publish. Any I/O error closes the port and
    the thread retries with back-off; ``scans()`` simply resumes when data does.
    """

    name = "lidar"
    READ_CHUNK = 512
    STALL_S = 1.0  # no packet for this long on an open port → down (unplugged or motor stalled)

    def __init__(self, port: str, clock: Clock, model: str = "auto", baud: int | None = None) -> None:
        self.port = port
        self.clock = clock
        self.model_cfg = model
        self.baud_cfg = baud
        self.model: Model | None = None if model == "auto" else model  # type: ignore[assignment]
        self._health = HealthTracker(self.name, port, clock, log)
        self._latest: Latest[Scan] = Latest()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ser = None
        self._parser: Lds01Parser | Lds02Parser | None = None
        self.scans_published = 0

    # ---- the Protocol

    async def start(self) -> None:
        self._latest.bind(asyncio.get_running_loop())
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"lds-{self.port}", daemon=True)
        self._thread.start()

    async def close(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None:
            await asyncio.to_thread(t.join, 3.0)
        self._thread = None
        self._latest.close()

    def health(self) -> DeviceHealth:
        return self._health.snapshot()

    async def scans(self):  # type: ignore[override]
        async for s in self._latest.stream():
            yield s

    # ---- the reader thread

    def _open(self, baud: int):
        import serial

        return serial.Serial(self.port, baud, timeout=0.05)

    def _baud_for(self, model: Model) -> int:
        if self.baud_cfg:  # a USB adapter set to something unusual: trust the config
            return self.baud_cfg
        return LDS01_BAUD if model == "lds01" else LDS02_BAUD

    def _detect(self):
        """Open at each model's baud in turn; keep the first whose packets parse."""
        candidates: list[Model] = ["lds01", "lds02"]
        for model in candidates:
            ser = self._open(self._baud_for(model))
            try:
                if model == "lds01":
                    ser.write(b"b")  # harmless to an LDS-02; an older LDS-01 needs it to spin
                sample = bytearray()
                deadline = time.monotonic() + 0.4
                while time.monotonic() < deadline and not self._stop.is_set():
                    sample += ser.read(self.READ_CHUNK)
                    if len(sample) >= 6 * LDS02_LEN:
                        got = detect_model(bytes(sample))
                        if got == model:
                            return model, ser
                        if got is not None:
                            break  # clearly the other sensor (readable at this baud): try it next
                ser.close()
            except Exception:
                ser.close()
                raise
        return None, None

    def _run(self) -> None:
        backoff = Backoff()
        while not self._stop.is_set():
            try:
                if self.model is None or self.model_cfg == "auto":
                    model, ser = self._detect()
                    if model is None:
                        if not self._stop.is_set():
                            self._health.set("down", f"no LDS-01 or LDS-02 packets on {self.port} (retry {backoff.attempt + 1})")
                            self._stop.wait(backoff.next_delay())
                        continue
                    if self.model != model:
                        log.info("lidar on %s: detected %s", self.port, "LDS-01" if model == "lds01" else "LDS-02")
                    self.model = model
                else:
                    ser = self._open(self._baud_for(self.model))
                    if self.model == "lds01":
                        ser.write(b"b")
                self._ser = ser
            except Exception as e:  # the port would not open
                self._close_port()
                if self._stop.is_set():
                    break
                self._health.set("down", f"{describe_open_error(self.port, e, 'lidar.port')} (retry {backoff.attempt + 1})")
                self._stop.wait(backoff.next_delay())
                continue
            try:
                self._stream(ser, backoff)
            except Exception as e:  # read failures on unplug, a stalled stream
                self._close_port()
                if self._stop.is_set():
                    break
                detail = f"lost {self.port}: {e}"
                self._health.set("down", f"{detail} (retry {backoff.attempt + 1})")
                self._stop.wait(backoff.next_delay())
        self._close_port(send_stop=True)

    def _stream(self, ser, backoff: Backoff) -> None:
        model = self.model
        parser: Lds01Parser | Lds02Parser = Lds01Parser(self.name, self.port) if model == "lds01" else Lds02Parser(self.name, self.port)
        asm: Lds01Assembler | Lds02Assembler = Lds01Assembler() if model == "lds01" else Lds02Assembler()
        self._parser = parser
        label = "LDS-01" if model == "lds01" else "LDS-02"
        last_packet = time.monotonic()
        last_check = last_log = time.monotonic()
        last_bad = logged_bad = last_good = 0
        logged_skipped = 0
        degraded = False
        while not self._stop.is_set():
            data = ser.read(self.READ_CHUNK)
            now_wall = time.monotonic()
            if data:
                stamp = self.clock.now()
                for pkt in parser.feed(data):
                    last_packet = now_wall
                    scan = asm.add(pkt, stamp)  # type: ignore[arg-type]
                    if scan is not None:
                        self.scans_published += 1
                        self._latest.publish_threadsafe(scan)
                        if self._health.state not in ("ok", "degraded"):
                            backoff.reset()
                            self._health.set("ok", f"{label} {60.0 / scan.scan_time:.0f} rpm")
            if now_wall - last_packet > self.STALL_S:
                raise TimeoutError(f"no {label} packets for {now_wall - last_packet:.1f} s (motor stalled or cable loose?)")
            if now_wall - last_check >= 1.0:
                bad, good = parser.malformed, parser.packets
                d_bad, d_good = bad - last_bad, good - last_good
                # Mostly-bad packets mean a bad cable, a wrong baud or electrical noise: tell the user.
                if d_bad > 0.2 * max(1, d_bad + d_good) and self._health.state == "ok":
                    degraded = True
                    self._health.set("degraded", f"{d_bad} of {d_bad + d_good} {label} packets malformed in the last second "
                                                 "(loose cable, wrong baud or electrical noise?)")
                elif degraded and d_bad <= 0.05 * max(1, d_bad + d_good):
                    degraded = False
                    self._health.set("ok", f"{label}: packets clean again")
                # Report malformed input at most every 10 s, with what was lost since the last report.
                if bad > logged_bad and now_wall - last_log >= 10.0 or (bad > 0 and logged_bad == 0):
                    log.warning("%s on %s: %d malformed %s packets and %d skipped bytes in the last %.0f s",
                                self.name, self.port, bad - logged_bad, label, parser.skipped_bytes - logged_skipped,
                                now_wall - last_log)
                    logged_bad, logged_skipped, last_log = bad, parser.skipped_bytes, now_wall
                counters = dict(packets=good, malformed=bad, skipped_bytes=parser.skipped_bytes, scans=self.scans_published)
                if isinstance(parser, Lds01Parser):
                    counters["checksum_mismatches"] = parser.checksum_mismatches
                self._health.update_counters(counters)
                last_bad, last_good, last_check = bad, good, now_wall

    def _close_port(self, send_stop: bool = False) -> None:
        ser, self._ser = self._ser, None
        if ser is None:
            return
        try:
            if send_stop and self.model == "lds01":
                ser.write(b"e")  # stop the motor on shutdown, as ROBOTIS' driver does
                ser.flush()
        except Exception:
            pass
        try:
            ser.close()
        except Exception:
            pass
