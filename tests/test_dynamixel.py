"""Dynamixel MX-28 driver (dynamixel-sdk) against the emulator, Protocol 1.0 and 2.0,
through real pseudo-terminals; packets also checked against hand-written bytes."""
from __future__ import annotations

import threading
import time

import pytest
import serial
from dynamixel_sdk import GroupSyncWrite, PacketHandler

from quake_addon.errors import QuakeError, UsageError
from quake_addon.scanner.devices import (ChecksumError, DeviceDisconnected, DeviceTimeout,
                                         DynamixelServo, ServoError, ServoStalled, WrongDevice,
                                         deg_to_position, position_to_deg)
from quake_addon.scanner.emulators import DynamixelEmulator, ServoFaults
from quake_addon.scanner.emulators.dynamixel_emulator import (crc16, p1_packet, p2_packet,
                                                              stuff, unstuff)

pytestmark = pytest.mark.timeout(60)

PROTOCOLS = [1, 2]
REG = {1: dict(torque=24, goal=30, speed=32, present=36, moving=46),
       2: dict(torque=64, goal=116, speed=112, present=132, moving=122)}


def wait_for(cond, timeout=2.0):
    """Poll ``cond`` (no status packet tells when a broadcast/ACTION was executed)."""
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.002)
    return True


@pytest.fixture(params=PROTOCOLS, ids=["P1", "P2"])
def proto(request):
    return request.param


@pytest.fixture
def emu(proto):
    with DynamixelEmulator(protocol=proto) as e:
        yield e


@pytest.fixture
def servo(emu, proto):
    with DynamixelServo(emu.port, protocol=proto) as s:
        yield s


# --------------------------------------------------------------------------- packets by hand

def test_hand_built_p1_ping():
    with DynamixelEmulator(protocol=1) as emu:
        with serial.Serial(emu.port, 1_000_000, timeout=0.5) as ser:
            ser.write(bytes.fromhex("FF FF 01 02 01 FB"))
            assert ser.read(6) == bytes.fromhex("FF FF 01 02 00 FC")
            # READ model number (address 0, 2 bytes): 29 = 0x1D
            ser.write(bytes.fromhex("FF FF 01 04 02 00 02 F6"))
            assert ser.read(8) == bytes.fromhex("FF FF 01 04 00 1D 00 DD")
            # Broadcast ping: no reply in Protocol 1.0
            ser.write(bytes.fromhex("FF FF FE 02 01 FE"))
            assert ser.read(6) == b""
    assert p1_packet(1, 1) == bytes.fromhex("FF FF 01 02 01 FB")


def test_hand_built_p2_ping():
    # ROBOTIS e-Manual Protocol 2.0 ping example: ID 1 -> "FF FF FD 00 01 03 00 01 19 4E";
    # an XM430 answers model 0x0406, firmware 0x26: "... 55 00 06 04 26 65 5D".
    assert p2_packet(1, 0x01) == bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")
    assert p2_packet(1, 0x55, bytes.fromhex("00 06 04 26")) == bytes.fromhex(
        "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")
    with DynamixelEmulator(protocol=2) as emu:
        with serial.Serial(emu.port, 1_000_000, timeout=0.5) as ser:
            ser.write(bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E"))
            reply = ser.read(14)
    assert reply[:11] == bytes.fromhex("FF FF FD 00 01 07 00 55 00 1E 00")   # model 30
    assert crc16(reply[:-2]) == reply[-2] | reply[-1] << 8


def test_crc16_example_and_sdk_agree():
    assert crc16(b"123456789") == 0xFEE8
    ph = PacketHandler(2.0)
    data = list(bytes.fromhex("FF FF FD 00 01 07 00 02 84 00 04 00"))
    assert crc16(bytes(data)) == ph.updateCRC(0, data, len(data))


def test_byte_stuffing_round_trip_and_sdk_agree():
    raw = bytes.fromhex("FF FF FD 00 01 09 00 03 6C 00 FF FF FD 00")   # WRITE 108 <- FF FF FD 00
    stuffed = stuff(raw)
    assert stuffed == bytes.fromhex("FF FF FD 00 01 0A 00 03 6C 00 FF FF FD FD 00")
    assert unstuff(stuffed[7:]) == raw[7:]
    ph = PacketHandler(2.0)
    sdk = list(raw) + [0, 0]
    sdk[5], sdk[6] = len(raw) - 7 + 2, 0
    out = ph.addStuffing(sdk)
    assert bytes(out[:len(stuffed)]) == stuffed
    assert unstuff(b"\xff\xff\xfd\xfd\xfd") == b"\xff\xff\xfd\xfd"


def test_stuffed_bytes_through_the_wire():
    # Profile acceleration 0x00FDFFFF is FF FF FD 00 on the wire: the SDK stuffs the WRITE,
    # the emulator unstuffs it, then stuffs its READ status, which the SDK unstuffs.
    with DynamixelEmulator(protocol=2) as emu, DynamixelServo(emu.port, protocol=2) as s:
        s.write_register(108, 0x00FDFFFF, 4)
        assert emu._get(108, 4) == 0x00FDFFFF
        assert s.read_register(108, 4) == 0x00FDFFFF


# --------------------------------------------------------------------------- API

def test_ping_model(servo, proto):
    assert servo.ping() == {1: 29, 2: 30}[proto]


@pytest.mark.parametrize("model", [12, 1020])
def test_wrong_model_is_rejected(proto, model):
    with DynamixelEmulator(protocol=proto, model_number=model) as emu:
        with DynamixelServo(emu.port, protocol=proto) as s:
            with pytest.raises(WrongDevice) as info:
                s.ping()
    assert str(model) in str(info.value) and emu.port in str(info.value)


def test_torque_speed_goal_registers(servo, emu, proto):
    r = REG[proto]
    servo.torque(True)
    assert emu.table[r["torque"]] == 1
    servo.set_speed_rpm(30.0)
    assert emu._get(r["speed"], 2) == {1: 263, 2: 131}[proto]     # 30 / 0.114, 30 / 0.229
    servo.set_speed_rpm(0)
    assert emu._get(r["speed"], 2) == 0                            # 0 = no limit
    servo.torque(False)
    assert emu.table[r["torque"]] == 0
    with pytest.raises(UsageError):
        servo.set_speed_rpm(1000)
    with pytest.raises(UsageError):
        servo.set_goal(4096)


def test_goal_present_position_and_moving(servo, emu):
    assert servo.present_position() == 2048 and not servo.is_moving()
    servo.torque(True)
    servo.set_speed_rpm(20.0)
    servo.set_goal(3000)
    assert emu.goal_position == 3000
    time.sleep(0.05)
    assert servo.is_moving()
    before = emu.present_position_at()
    p = servo.present_position()
    after = emu.present_position_at()
    # present position follows the emulator's model (quantised to 4096 per turn)
    assert 2048 < before <= p <= after < 3000


def test_move_to_reaches_goal(servo, emu, proto):
    servo.torque(True)
    servo.set_speed_rpm(40.0)
    t0 = time.monotonic()
    pos = servo.move_to(deg_to_position(270.0))
    elapsed = time.monotonic() - t0
    assert pos == 3072 == deg_to_position(270.0)
    assert position_to_deg(pos) == 270.0
    # 1024 units at 40 rpm (quantised: P1 351 x 0.114 rpm, P2 175 x 0.229 rpm)
    rpm = {1: 351 * 0.114, 2: 175 * 0.229}[proto]
    expected = 1024 / (rpm * 4096 / 60)
    assert expected - 0.01 < elapsed < expected + 0.6
    assert not servo.is_moving()
    pos = servo.move_to(deg_to_position(10.0), tolerance=0)
    assert pos == deg_to_position(10.0) == 114


def test_degree_helpers():
    assert DynamixelServo.positions_per_turn == 4096
    assert deg_to_position(90) == 1024 and deg_to_position(0.088) == 1
    assert position_to_deg(2048) == 180.0
    assert DynamixelServo.deg_to_position(45) == 512


def test_round_trip_time(servo):
    n = 50
    t0 = time.perf_counter()
    for _ in range(n):
        servo.present_position()
    ms = (time.perf_counter() - t0) / n * 1000
    assert ms < 100, ms       # about 2 ms on an idle machine (0.5 ms is the return delay)


def test_reg_write_action_sync_write_and_broadcast(servo, emu, proto):
    port, ph = servo._port, servo._ph
    r = REG[proto]
    size = 2 if proto == 1 else 4
    data = list((1000).to_bytes(size, "little"))
    res, err = ph.regWriteTxRx(port, 1, r["goal"], size, data)
    assert (res, err) == (0, 0) and emu.goal_position == 2048
    ph.action(port, 1)
    assert wait_for(lambda: emu.goal_position == 1000)
    sw = GroupSyncWrite(port, ph, r["goal"], size)
    sw.addParam(1, list((1500).to_bytes(size, "little")))
    sw.addParam(7, list((99).to_bytes(size, "little")))           # another servo on the bus
    assert sw.txPacket() == 0
    assert wait_for(lambda: emu.goal_position == 1500)
    ph.write1ByteTxOnly(port, 0xFE, r["torque"], 1)                 # broadcast: no status
    assert wait_for(lambda: emu.table[r["torque"]] == 1)
    assert emu.replies == (2 if proto == 1 else 1)    # REG_WRITE (+ P1 ACTION); none for broadcasts

    assert servo.is_moving()                          # torque on: heading for 1500


def test_present_position_thread_safe_while_moving(servo, emu):
    servo.torque(True)
    servo.set_goal(4000)
    seen = []
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            seen.append(emu.present_angle_deg())
            time.sleep(0.002)
    t = threading.Thread(target=watch)
    t.start()
    try:
        end = time.monotonic() + 5.0
        reads = 0
        while (reads < 20 or len(seen) < 5) and time.monotonic() < end:
            servo.present_position()
            reads += 1
    finally:
        stop.set()
        t.join()
    assert seen == sorted(seen) and len(seen) > 3


# --------------------------------------------------------------------------- faults

def test_stall_after_time_raises_servo_stalled(proto):
    with DynamixelEmulator(protocol=proto, faults=ServoFaults(stall_after_s=0.1)) as emu:
        with DynamixelServo(emu.port, protocol=proto) as s:
            s.torque(True)
            t0 = time.monotonic()
            with pytest.raises(ServoStalled) as info:
                s.move_to(4000, timeout_s=3.0)
            elapsed = time.monotonic() - t0
            assert 0.5 < elapsed < 1.5
            assert s.is_moving()                    # the moving flag stays 1
    assert emu.port in str(info.value) and "stalled" in str(info.value)
    assert 2048 < info.value.position < 4000


def test_stall_at_position(proto):
    with DynamixelEmulator(protocol=proto, faults=ServoFaults(stall_at_position=2500)) as emu:
        with DynamixelServo(emu.port, protocol=proto) as s:
            s.torque(True)
            with pytest.raises(ServoStalled) as info:
                s.move_to(3000, timeout_s=3.0)
            assert info.value.position == 2500
            assert s.move_to(2100) == 2100           # back the other way is free


def test_torque_off_does_not_move(servo):
    with pytest.raises(ServoStalled):
        servo.move_to(3000, timeout_s=2.0, stall_s=0.2)


def test_move_timeout(proto):
    with DynamixelEmulator(protocol=proto, speed_deg_s=10.0) as emu:
        with DynamixelServo(emu.port, protocol=proto) as s:
            s.torque(True)
            t0 = time.monotonic()
            with pytest.raises(ServoStalled) as info:
                s.move_to(4000, timeout_s=0.3)
            assert time.monotonic() - t0 < 1.0 and "within 0.3 s" in str(info.value)


def test_overload_error_bit(proto):
    with DynamixelEmulator(protocol=proto, faults=ServoFaults(overload_error=True)) as emu:
        with DynamixelServo(emu.port, protocol=proto) as s:
            with pytest.raises(ServoError) as info:
                s.present_position()
    assert "overload" in str(info.value) and "overload" in info.value.names
    assert emu.port in str(info.value) and isinstance(info.value, QuakeError)
    assert info.value.error & (0x20 if proto == 1 else 0x80)


def test_no_reply_is_a_timeout(proto):
    with DynamixelEmulator(protocol=proto, faults=ServoFaults(no_reply=True)) as emu:
        with DynamixelServo(emu.port, protocol=proto, retries=2) as s:
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeout) as info:
                s.ping()
            assert time.monotonic() - t0 < 1.0
    assert emu.port in str(info.value) and "after 3 attempts" in str(info.value)
    assert emu.packets_in == 3


def test_occasional_corruption_is_retried(proto):
    faults = ServoFaults(corrupt_probability=0.2, seed=3)
    with DynamixelEmulator(protocol=proto, faults=faults) as emu:
        with DynamixelServo(emu.port, protocol=proto, retries=5) as s:
            for _ in range(40):
                assert s.present_position() == 2048
            assert emu.corrupted > 0 and s.retry_count >= emu.corrupted


def test_late_replies_are_not_taken_for_the_next_request(proto):
    # Every 3rd status packet comes 50 ms late (after the SDK gave up): the retry must not
    # leave the duplicate to answer the following request (a write's empty status read as
    # position data, or a position read as the moving flag).
    faults = ServoFaults(late_reply_every=3, late_reply_s=0.05)
    with DynamixelEmulator(protocol=proto, faults=faults, speed_deg_s=None) as emu:
        with DynamixelServo(emu.port, protocol=proto) as s:
            s.torque(True)
            for goal in (2000, 2100, 1900, 2048):
                s.set_goal(goal)
                assert wait_for(lambda: not emu.is_moving_at())
                assert s.present_position() == goal
                assert s.is_moving() is False
                assert s.ping() == {1: 29, 2: 30}[proto]
            assert s.retry_count > 0


def test_every_packet_corrupted_raises_checksum_error(proto):
    with DynamixelEmulator(protocol=proto, faults=ServoFaults(corrupt_probability=1.0)) as emu:
        with DynamixelServo(emu.port, protocol=proto, retries=2) as s:
            with pytest.raises(ChecksumError) as info:
                s.present_position()
    assert emu.port in str(info.value)


def test_corrupted_instruction_gets_checksum_error_and_is_resent(proto):
    # A damaged instruction packet: the servo answers with its checksum/CRC error;
    # the emulator sees the bad one, answers the error, and the driver is not confused.
    with DynamixelEmulator(protocol=proto) as emu:
        with serial.Serial(emu.port, 1_000_000, timeout=0.3) as ser:
            if proto == 1:
                ser.write(bytes.fromhex("FF FF 01 02 01 FA"))            # bad checksum
                assert ser.read(6) == p1_packet(1, 0x10)
            else:
                ser.write(bytes.fromhex("FF FF FD 00 01 03 00 01 19 4F"))  # bad CRC
                assert ser.read(11) == p2_packet(1, 0x55, b"\x03")


def test_disconnect_raises_device_disconnected(servo, emu):
    assert servo.present_position() == 2048
    emu.disconnect()
    t0 = time.monotonic()
    with pytest.raises(DeviceDisconnected) as info:
        servo.present_position()
    assert time.monotonic() - t0 < 1.0 and emu.port in str(info.value)
    servo.close()


def test_missing_port():
    with pytest.raises(DeviceDisconnected) as info:
        DynamixelServo("/dev/does-not-exist-servo").open()
    assert "/dev/does-not-exist-servo" in str(info.value)
