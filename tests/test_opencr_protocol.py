"""Protocol 2.0 framing (CRC-16, stuffing), the OpenCR control-table codec and the odometry maths."""

from __future__ import annotations

import math
import struct

import dynamixel_sdk as sdk
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import dynamixel as dxl
from drivers.dynamixel import DifferentialOdometry, PacketReader, build_packet, build_status, crc16, tick_delta
from drivers.opencr import READ_LEN, READ_START, OpenCRState, encode_cmd_velocity, quaternion_yaw


def test_crc16_matches_the_protocol_spec_examples() -> None:
    # ROBOTIS e-Manual, Protocol 2.0: PING to ID 1, and READ of 4 bytes at 132 from ID 1.
    ping = bytes.fromhex("FFFFFD0001030001")
    assert crc16(ping) == 0x4E19
    assert build_packet(1, dxl.INST_PING) == bytes.fromhex("FFFFFD0001030001194E")
    read = bytes.fromhex("FFFFFD000107000284000400")
    assert crc16(read) == 0x151D
    assert build_packet(1, dxl.INST_READ, struct.pack("<HH", 132, 4)) == read + bytes.fromhex("1D15")


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_crc16_agrees_with_the_sdk(data: bytes) -> None:
    assert crc16(data) == sdk.PacketHandler(2.0).updateCRC(0, list(data), len(data))


def test_byte_stuffing_round_trip() -> None:
    params = b"\x10\x00\xff\xff\xfd\x01\xff\xff\xfd"
    pkt = build_packet(200, dxl.INST_WRITE, params)
    assert b"\xff\xff\xfd\xfd" in pkt[7:]
    ((pid, inst, got),) = PacketReader().feed(pkt)
    assert (pid, inst, got) == (200, dxl.INST_WRITE, params)


def test_packet_reader_resyncs_and_counts_crc_errors() -> None:
    a = build_status(1, 0, b"\x01\x02")
    bad = bytearray(build_status(2, 0, b"\x03"))
    bad[-1] ^= 0xFF
    r = PacketReader()
    got = []
    stream = b"\x00\xff\x13" + a + bytes(bad) + b"\xff\xff" + a
    for i in range(len(stream)):  # one byte at a time: the hardest split
        got += r.feed(stream[i : i + 1])
    assert [g[0] for g in got] == [1, 1]
    assert r.crc_errors == 1


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=120), max_size=10))
def test_fuzz_packet_reader_never_raises(chunks) -> None:
    r = PacketReader()
    for c in chunks:
        for pid, inst, params in r.feed(c):
            assert 0 <= pid <= 255 and 0 <= inst <= 255


def test_signed_views_and_tick_wrap() -> None:
    assert dxl.u32_to_i32(0xFFFFFFFF) == -1
    assert dxl.u32_to_i32(0x7FFFFFFF) == 2**31 - 1
    assert dxl.i32_to_u32(-2) == 0xFFFFFFFE
    assert tick_delta(-(2**31) + 5, 2**31 - 5) == 10  # forward across the int32 wrap
    assert tick_delta(2**31 - 5, -(2**31) + 5) == -10


def test_cmd_velocity_is_24_bytes_linear_x_and_angular_z() -> None:
    b = encode_cmd_velocity(0.15, -1.2)
    assert len(b) == 24
    assert struct.unpack("<6i", b) == (15, 0, 0, 0, 0, -120)  # angular z is the sixth word: address 170


def test_opencr_state_decodes_the_172_byte_block() -> None:
    table = bytearray(256)
    struct.pack_into("<I", table, 10, 123456)
    table[19] = 7
    struct.pack_into("<i", table, 42, 1187)
    yaw = 0.7
    struct.pack_into("<4f", table, 96, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    struct.pack_into("<2i", table, 128, 10, -10)
    struct.pack_into("<2i", table, 136, -5, 2**31 - 1)
    table[149] = 1
    st_ = OpenCRState(bytes(table[READ_START : READ_START + READ_LEN]))
    assert st_.millis == 123456 and st_.heartbeat == 7 and st_.torque == 1
    assert st_.battery_v == pytest.approx(11.87)
    assert st_.yaw == pytest.approx(yaw, abs=1e-6)
    assert st_.vel_left == pytest.approx(10 * 0.229 * 2 * math.pi / 60)
    assert (st_.pos_left, st_.pos_right) == (-5, 2**31 - 1)


def test_quaternion_yaw_rejects_an_uninitialised_imu() -> None:
    assert quaternion_yaw(0.0, 0.0, 0.0, 0.0) is None
    assert quaternion_yaw(float("nan"), 0, 0, 0) is None
    assert quaternion_yaw(math.cos(-1.0), 0, 0, math.sin(-1.0)) == pytest.approx(-2.0)


def test_odometry_straight_turn_and_wrap() -> None:
    odo = DifferentialOdometry(0.033, 0.160, 4096)
    start = 2**31 - 100
    odo.update(start, start)
    # one wheel revolution forward on both wheels, across the int32 wrap
    p = odo.update(dxl.u32_to_i32(start + 4096), dxl.u32_to_i32(start + 4096))
    assert p.x == pytest.approx(2 * math.pi * 0.033) and p.y == pytest.approx(0) and p.theta == pytest.approx(0)
    # spin in place: right forward, left back by s → Δθ = 2s / b
    odo2 = DifferentialOdometry(0.033, 0.160, 4096)
    odo2.update(0, 0)
    q = odo2.update(-512, 512)
    s = 512 * 2 * math.pi / 4096 * 0.033
    assert q.theta == pytest.approx(2 * s / 0.160) and abs(q.x) < 1e-9


def test_odometry_ignores_a_counter_reset_and_rereferences() -> None:
    odo = DifferentialOdometry(0.033, 0.160, 4096)
    odo.update(1_000_000, 1_000_000)
    odo.update(1_004_096, 1_004_096)
    x = odo.pose.x
    odo.update(0, 0)  # the firmware rebooted
    assert odo.pose.x == x and odo.resets == 1
    odo.update(4096, 4096)
    assert odo.pose.x == pytest.approx(2 * x)


def test_odometry_imu_heading_is_relative_to_the_first_reading() -> None:
    odo = DifferentialOdometry(0.033, 0.160, 4096)
    odo.update(0, 0, imu_yaw=2.0)
    p = odo.update(4096, 4096, imu_yaw=2.5)  # wheels say straight, the IMU says it turned 0.5 rad
    assert p.theta == pytest.approx(0.5)
    assert p.x == pytest.approx(2 * math.pi * 0.033 * math.cos(0.25))


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=READ_LEN, max_size=READ_LEN))
def test_fuzz_opencr_block_decode(block: bytes) -> None:
    s = OpenCRState(block)
    assert s.yaw is None or -math.pi <= s.yaw <= math.pi
    assert -(2**31) <= s.pos_left < 2**31 and -(2**31) <= s.pos_right < 2**31
    assert math.isfinite(s.vel_left) and math.isfinite(s.battery_v)


def test_open_error_messages_tell_the_user_what_to_do(tmp_path) -> None:
    from drivers.serial_link import describe_open_error

    missing = str(tmp_path / "ttyACM0")
    m = describe_open_error(missing, FileNotFoundError(2, "No such file or directory"), "base.port")
    assert missing in m and "base.port" in m and "dialout" in m
    present = tmp_path / "ttyUSB0"
    present.write_text("")
    m = describe_open_error(str(present), PermissionError(13, "Permission denied"), "lidar.port")
    assert "dialout" in m and "usermod" in m
