"""The lidar driver against fake LDS-01 / LDS-02 sensors streaming on a pty at their real rate."""

from __future__ import annotations

import asyncio
import logging

import numpy as np
import pytest

from drivers.fake import FakeLds01, FakeLds02, room_with_object
from drivers.lds import LdsLidar
from robotd.clock import Clock

from support import take, wait_for

pytestmark = pytest.mark.timeout(60)


def object_beams(scan, rng: float) -> np.ndarray:
    return np.flatnonzero(np.abs(scan.ranges - rng) < 0.01)


@pytest.mark.parametrize("fake_cls,model", [(FakeLds01, "lds01"), (FakeLds02, "lds02")])
@pytest.mark.parametrize("configured", ["auto", "explicit"])
async def test_scans_arrive_with_the_object_on_the_right_beam(tmp_path, fake_cls, model, configured) -> None:
    """An object the fake places at 120° (CCW, left-behind) is on beams ≈ 120 after the CW→CCW reorder."""
    fake = fake_cls(str(tmp_path / "ttyUSB0"), scene=room_with_object(1.5, 120.0, 0.6, 6.0)).start()
    lidar = LdsLidar(fake.port.path, Clock(), model="auto" if configured == "auto" else model)
    await lidar.start()
    try:
        got = await take(lidar.scans(), 2)
        s = got[-1]
        assert lidar.model == model
        beams = object_beams(s, 0.6)
        assert len(beams) >= 4 and 116 <= beams.min() and beams.max() <= 124
        walls = np.flatnonzero(np.abs(s.ranges - 1.5) < 0.01)
        assert len(walls) >= 340
        assert s.stamp > got[0].stamp
        assert s.scan_time == pytest.approx(0.2, rel=0.05)
        assert lidar.health().ok
        if model == "lds01":
            assert fake.commands.startswith(b"b")  # start the motor, as ROBOTIS' driver does
    finally:
        await lidar.close()
        fake.stop()
    if model == "lds01":
        assert fake.commands.endswith(b"e")  # and stop it on shutdown


async def test_garbage_in_the_stream_is_counted_and_scans_continue(tmp_path) -> None:
    fake = FakeLds01(str(tmp_path / "ttyUSB0"))
    fake.garbage_every = 7
    fake.start()
    lidar = LdsLidar(fake.port.path, Clock(), model="lds01")
    await lidar.start()
    try:
        got = await take(lidar.scans(), 3)
        assert np.count_nonzero(got[-1].ranges) >= 340
        await wait_for(lambda: lidar.health().counters.get("skipped_bytes", 0) > 0, 2.5, "counters")
    finally:
        await lidar.close()
        fake.stop()


async def test_a_noisy_line_is_degraded_then_ok_again(tmp_path) -> None:
    fake = FakeLds02(str(tmp_path / "ttyUSB0")).start()
    lidar = LdsLidar(fake.port.path, Clock(), model="lds02")
    await lidar.start()
    try:
        await take(lidar.scans(), 1)
        fake.corrupt_fraction = 0.5
        h = await wait_for(lambda: lidar.health() if lidar.health().state == "degraded" else None, 4.0, "degraded")
        assert "malformed" in h.detail
        assert h.counters["malformed"] > 0
        fake.corrupt_fraction = 0.0
        await wait_for(lambda: lidar.health().ok, 4.0, "ok again")
    finally:
        await lidar.close()
        fake.stop()


async def test_firmware_without_checksums_still_gives_scans(tmp_path, caplog) -> None:
    fake = FakeLds01(str(tmp_path / "ttyUSB0"))
    fake.bad_checksums = True
    fake.start()
    lidar = LdsLidar(fake.port.path, Clock(), model="lds01")
    await lidar.start()
    try:
        with caplog.at_level(logging.WARNING, logger="robotd.drivers.lds"):
            got = await take(lidar.scans(), 2, timeout=6.0)
        assert np.count_nonzero(got[-1].ranges) == 360
        assert sum("fails the checksum" in r.getMessage() for r in caplog.records) == 1
    finally:
        await lidar.close()
        fake.stop()


async def test_unplug_goes_down_and_replug_resumes(tmp_path, caplog) -> None:
    fake = FakeLds02(str(tmp_path / "ttyUSB0")).start()
    lidar = LdsLidar(fake.port.path, Clock(), model="lds02")
    await lidar.start()
    try:
        await take(lidar.scans(), 1)
        with caplog.at_level(logging.WARNING, logger="robotd.drivers.lds"):
            fake.unplug()
            h = await wait_for(lambda: lidar.health() if lidar.health().state == "down" else None, 3.0, "down")
            assert fake.port.path in h.detail
            await asyncio.sleep(1.0)  # several failed reconnects ...
        downs = [r for r in caplog.records if "is down" in r.getMessage()]
        assert len(downs) <= 2  # ... logged once per state change, not once per retry
        n = lidar.scans_published
        fake.replug()
        got = await take(lidar.scans(), 2, timeout=8.0)
        assert lidar.scans_published > n and lidar.health().ok
        assert len(object_beams(got[-1], 0.5)) >= 4
    finally:
        await lidar.close()
        fake.stop()


async def test_missing_port_names_the_port_and_dialout(tmp_path) -> None:
    port = str(tmp_path / "ttyUSB7")
    lidar = LdsLidar(port, Clock())
    await lidar.start()
    try:
        h = await wait_for(lambda: lidar.health() if lidar.health().state == "down" else None, 2.0, "down")
        assert port in h.detail and "dialout" in h.detail
    finally:
        await lidar.close()


async def test_port_with_no_lidar_on_it_is_down_with_a_reason(tmp_path) -> None:
    from drivers.fake.pty import FakePort

    port = FakePort(str(tmp_path / "ttyUSB0"))
    port.plug()  # a serial port that exists but sends nothing (the wrong device, a dead sensor)
    lidar = LdsLidar(port.path, Clock())
    await lidar.start()
    try:
        h = await wait_for(lambda: lidar.health() if lidar.health().state == "down" else None, 3.0, "down")
        assert "no LDS-01 or LDS-02 packets" in h.detail
    finally:
        await lidar.close()
        port.unplug()
