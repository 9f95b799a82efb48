"""Hokuyo SCIP 2.0 driver against the UTM-30LX emulator, through real pseudo-terminals.

Also checks the driver against hand-written SCIP bytes, so the driver and the emulator are
not merely consistent with each other.
"""
from __future__ import annotations

import abc
import math
import re
import time

import numpy as np
import pytest
import serial

from quake_addon.errors import QuakeError
from quake_addon.scanner.devices import (ChecksumError, DeviceDisconnected, DeviceTimeout,
                                         HokuyoLRF, LaserFault, ProtocolError)
from quake_addon.scanner.devices.hokuyo_scip import (decode_array, decode_chars, encode_array,
                                                     encode_chars, scip_sum, split_payload)
from quake_addon.scanner.emulators import (DynamixelEmulator, HokuyoEmulator, LRFFaults,
                                           PtyDevice, round_room_scan)

pytestmark = pytest.mark.timeout(60)

STEPS = 1081


def random_source(seed=1):
    """A scan source with values over the whole 18-bit range (and error codes)."""
    rng = np.random.default_rng(seed)

    def source(ts):
        r = rng.integers(0, 1 << 18, STEPS)
        r[::97] = rng.integers(1, 6, len(r[::97]))        # error codes below DMIN
        i = rng.integers(0, 1 << 18, STEPS)
        return r, i
    return source


@pytest.fixture
def emu():
    with HokuyoEmulator(scan_source=random_source()) as e:
        yield e


@pytest.fixture
def lrf(emu):
    with HokuyoLRF(emu.port, timeout_s=1.0) as d:
        yield d


# --------------------------------------------------------------------------- encodings

def test_encode_decode_examples():
    assert encode_chars(1234, 2) == b"CB"
    assert encode_chars(5432, 3) == b"1Dh"
    assert decode_chars(b"CB") == 1234
    assert decode_chars("1Dh") == 5432
    assert decode_chars(encode_chars(16_000_000, 4)) == 16_000_000
    assert encode_chars(0, 3) == b"000"
    assert encode_chars((1 << 18) - 1, 3) == b"ooo"
    with pytest.raises(ValueError):
        encode_chars(4096, 2)
    with pytest.raises(ValueError):
        decode_chars(b"C\x20")
    v = np.array([0, 1, 1234, 5432, (1 << 18) - 1])
    assert encode_array(v, 3)[6:12] == b"0CB1Dh"
    assert np.array_equal(decode_array(encode_array(v, 3), 3), v)


def test_sum_examples():
    assert scip_sum(b"00") == b"P"           # 0x30 + 0x30 = 0x60 -> 0x20 + 0x30
    assert scip_sum("99") == "b"
    assert scip_sum("0E") == "e"             # urg_c's "0Ee" (time-adjust mode on QT)
    assert scip_sum("10") == "Q"
    assert scip_sum(b"") == b"0"
    # PP line sums cover KEY:VALUE, not the ';'
    assert scip_sum(b"DMIN:23") == bytes([(sum(b"DMIN:23") & 0x3F) + 0x30])


def test_split_payload_64_char_lines():
    payload = bytes([0x30 + (i % 64) for i in range(6486)])
    block = split_payload(payload)
    lines = block.split(b"\n")[:-1]
    assert len(lines) == 102 and all(len(x) == 65 for x in lines[:-1]) and len(lines[-1]) == 23
    assert all(x[-1:] == scip_sum(x[:-1]) for x in lines)


# --------------------------------------------------------------------------- hand-written bytes

class CannedDevice(PtyDevice):
    """A pty that answers given request lines (without their ';' string tag) with literal bytes,
    echoing the request's tag as the sensor does."""

    def __init__(self, replies: dict[bytes, bytes]):
        super().__init__("canned")
        self.replies = replies
        self.buf = bytearray()
        self.seen: list[bytes] = []
        self.tags: list[bytes] = []

    def on_data(self, data):
        self.buf += data
        while b"\n" in self.buf:
            line, _, rest = bytes(self.buf).partition(b"\n")
            self.buf = bytearray(rest)
            cmd, sep, tag = line.partition(b";")
            self.seen.append(cmd)
            self.tags.append(tag)
            if cmd in self.replies:
                reply = self.replies[cmd]
                if sep and reply.startswith(cmd + b"\n"):
                    reply = line + reply[len(cmd):]
                self.send(reply)


def test_driver_decodes_hand_written_gd_reply():
    # GD steps 0..2, cluster 1. Written out from the SCIP rules, not with the module:
    #   timestamp 100000 ms = 0|24|26|32 (6-bit groups) -> "0HJP", sum 274 & 63 = 18 -> 'B'
    #   1234 -> "0CB", 5432 -> "1Dh", 23 -> "00G"; "0CB1Dh00G" sums to 569, 569 & 63 = 57 -> 'i'
    reply = b"GD0000000201\n00P\n0HJPB\n0CB1Dh00Gi\n\n"
    # Opened without connect(): the canned device only knows this one request.
    with CannedDevice({b"GD0000000201": reply}) as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.5)
        lrf.open()
        try:
            scan = lrf.get_scan(0, 2, intensity=False)
        finally:
            lrf.close()
        assert dev.seen == [b"GD0000000201"]
    assert scan.timestamp_ms == 100000
    assert scan.ranges_mm.tolist() == [1234, 5432, 23]
    assert scan.ranges_mm.dtype == np.int32 and scan.intensity is None
    assert scan.start_step == 0 and scan.cluster == 1


def _hand_encode3(v):
    return bytes([0x30 + ((v >> 12) & 63), 0x30 + ((v >> 6) & 63), 0x30 + (v & 63)])


def _hand_sum(line):
    return bytes([(sum(line) & 63) + 48])


def test_driver_joins_steps_straddling_lines():
    # 22 steps x 3 = 66 characters: 64 on the first line, the 22nd step straddles (1 + 2).
    values = [23 + 1000 * k for k in range(22)]
    payload = b"".join(_hand_encode3(v) for v in values)
    l1, l2 = payload[:64], payload[64:]
    ts = b"0000"
    reply = (b"GD0100012101\n00P\n" + ts + _hand_sum(ts) + b"\n" + l1 + _hand_sum(l1) + b"\n"
             + l2 + _hand_sum(l2) + b"\n\n")
    assert len(l2) == 2
    with CannedDevice({b"GD0100012101": reply}) as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.5)
        lrf.open()
        try:
            scan = lrf.get_scan(100, 121, intensity=False)
        finally:
            lrf.close()
    assert scan.ranges_mm.tolist() == values


def _gd_reply(line: bytes, values, timestamp_ms: int) -> bytes:
    """A GD reply to the request ``line`` (its tag echoed) with the given distances."""
    ts = encode_chars(timestamp_ms, 4)
    return line + b"\n00P\n" + ts + scip_sum(ts) + b"\n" + split_payload(encode_array(np.asarray(values), 3)) + b"\n"


class GDDevice(PtyDevice, abc.ABC):
    """A pty that hands each GD request line (with its tag) to :meth:`on_gd` and ignores the rest."""

    def __init__(self, name: str):
        super().__init__(name)
        self.buf = bytearray()
        self.n = 0                       # GD requests seen

    def on_data(self, data):
        self.buf += data
        while b"\n" in self.buf:
            line, _, rest = bytes(self.buf).partition(b"\n")
            self.buf = bytearray(rest)
            if line.startswith(b"GD"):
                self.n += 1
                self.on_gd(line)

    @abc.abstractmethod
    def on_gd(self, line: bytes) -> None:
        """Answer one GD request (``self.n`` counts them, this one included)."""


class LateDevice(GDDevice):
    """Answers GD requests with the distances [n, n + 1, n + 2] for the n-th request: the first
    reply ``late_s`` late (after the driver gave up on it), every reply sent ``copies`` times."""

    def __init__(self, late_s: float = 0.0, copies: int = 1):
        super().__init__("late")
        self.late_s, self.copies = late_s, copies
        self.timers = []

    def on_gd(self, line):
        import threading
        reply = _gd_reply(line, [100 * self.n, 100 * self.n + 1, 100 * self.n + 2], 1000 * self.n) * self.copies
        if self.n == 1 and self.late_s > 0:
            t = threading.Timer(self.late_s, self.send, (reply,))
            self.timers.append(t)
            t.start()
        else:
            self.send(reply)


def test_a_late_reply_is_not_taken_for_the_next_request():
    """Issue 11: a GE reply that arrives after its request timed out answered the next request, and
    the capture stored it under the next head position.  Each request now carries its own tag."""
    with LateDevice(late_s=0.45) as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.3, retries=2)
        lrf.open()
        try:
            scan = lrf.get_scan(0, 2, intensity=False)        # 1st try times out, the 2nd is answered
            time.sleep(0.3)
            after = lrf.get_scan(0, 2, intensity=False)
        finally:
            lrf.close()
            for t in dev.timers:
                t.cancel()
    assert scan.ranges_mm.tolist() == [200, 201, 202] and scan.timestamp_ms == 2000
    assert after.ranges_mm.tolist() == [300, 301, 302] and after.timestamp_ms == 3000
    assert lrf.stale_replies == 1


def _gd_scans(dev: PtyDevice, count: int) -> tuple[list, HokuyoLRF]:
    """``count`` GD scans of steps 0..2 from ``dev`` (opened without connect()), and the driver."""
    lrf = HokuyoLRF(dev.port, timeout_s=0.5)
    lrf.open()
    try:
        return [lrf.get_scan(0, 2, intensity=False) for _ in range(count)], lrf
    finally:
        lrf.close()


def test_a_duplicated_reply_is_skipped():
    with LateDevice(copies=2) as dev:
        scans, lrf = _gd_scans(dev, 3)
    assert [s.ranges_mm.tolist()[0] for s in scans] == [100, 200, 300]
    assert [s.timestamp_ms for s in scans] == [1000, 2000, 3000]
    assert lrf.stale_replies == 2


class RepeatingDevice(GDDevice):
    """Answers the n-th GD request (its tag echoed) with [100 m, ...] at 1000 m ms for its m-th
    measurement, except the requests in ``repeat``, answered with the previous measurement again (same
    data, same timestamp): a sensor or USB bridge resending its last scan."""

    def __init__(self, repeat=(2,)):
        super().__init__("repeating")
        self.repeat = set(repeat)
        self.measured = 0

    def on_gd(self, line):
        if self.n not in self.repeat:
            self.measured += 1
        m = self.measured
        self.send(_gd_reply(line, [100 * m, 100 * m + 1, 100 * m + 2], 1000 * m))


def test_a_scan_whose_timestamp_does_not_advance_is_not_taken():
    """Issue 11: a repeated measurement (same timestamp) was stored under the next head position."""
    with RepeatingDevice(repeat=(2,)) as dev:
        scans, lrf = _gd_scans(dev, 2)
    assert [s.timestamp_ms for s in scans] == [1000, 2000]
    assert scans[1].ranges_mm.tolist() == [200, 201, 202]
    assert lrf.stale_replies == 1 and dev.n == 3


def test_new_status_meanings():
    """0B/0D/0G/0H/0I have their spec meanings; 0E is "undefined command 2"."""
    replies = {}
    for code in ("0B", "0D", "0G", "0H", "0I"):
        st = code.encode()
        replies[b"X" + st] = b"X" + st + b"\n" + st + scip_sum(st) + b"\n\n"
    with CannedDevice(replies) as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.5)
        lrf.open()
        try:
            messages = {}
            for code in ("0B", "0D", "0G", "0H", "0I"):
                with pytest.raises(ProtocolError) as info:
                    lrf.command("X" + code)
                assert info.value.status == code
                messages[code] = str(info.value)
        finally:
            lrf.close()
    assert "buffer shortage" in messages["0B"] and "undefined command 1" in messages["0D"]
    assert "16 characters" in messages["0G"] and "invalid characters" in messages["0H"]
    assert "firmware update" in messages["0I"]


def _md_reply(echo: bytes, status: bytes, values=None, timestamp_ms: int = 0) -> bytes:
    out = echo + b"\n" + status + scip_sum(status) + b"\n"
    if values is not None:
        ts = encode_chars(timestamp_ms, 4)
        out += ts + scip_sum(ts) + b"\n" + split_payload(encode_array(np.asarray(values), 3))
    return out + b"\n"


def test_stream_pauses_and_resumption_are_not_failures():
    """Issue 11: M* statuses 21..49 (paused to verify an error) and 98 (resumed after confirming
    normal laser operation) ended the stream with an error; they are information."""
    req = b"MD0000000201002"                  # steps 0..2, cluster 1, interval 0, 2 scans
    reply = (_md_reply(req, b"00")
             + _md_reply(b"MD0000000201001", b"99", [10, 11, 12], 25)
             + _md_reply(b"MD0000000201001", b"21")
             + _md_reply(b"MD0000000201001", b"98")
             + _md_reply(b"MD0000000201000", b"99", [20, 21, 22], 50))
    with CannedDevice({req: reply}) as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.5)
        lrf.open()
        try:
            scans = list(lrf.stream(count=2, start=0, end=2, intensity=False))
        finally:
            lrf.close()
    assert [s.ranges_mm.tolist() for s in scans] == [[10, 11, 12], [20, 21, 22]]
    assert lrf.stream_pauses == 2


def test_hand_written_bad_sum_is_a_checksum_error():
    reply = b"GD0000000201\n00P\n0HJPB\n0CB1Dh00Gj\n\n"        # 'j' instead of 'i'
    with CannedDevice({b"GD0000000201": reply}) as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.5, retries=2)
        lrf.open()
        try:
            with pytest.raises(ChecksumError) as info:
                lrf.get_scan(0, 2, intensity=False)
        finally:
            lrf.close()
        assert dev.seen == [b"GD0000000201"] * 3                   # 1 + 2 retries
    assert dev.port in str(info.value)


def test_emulator_wire_bytes_follow_the_rules(emu, lrf):
    emu.wire_out = bytearray()
    lrf.laser_on()
    emu.wire_out = bytearray()
    scan = lrf.get_scan()
    time.sleep(0.05)
    raw = bytes(emu.wire_out)
    # the emulator logs a reply after sending it: the BM reply can land after the reset above
    raw = raw[raw.index(b"GE0000108001"):]
    assert re.match(rb"GE0000108001;q\d{6}\n00P\n", raw) and raw.endswith(b"\n\n")   # the tag echoed
    lines = raw.split(b"\n")[:-2]
    ts_line, data = lines[2], lines[3:]
    assert decode_chars(ts_line[:4]) == scan.timestamp_ms
    assert len(data) == 102 and all(len(x) == 65 for x in data[:-1]) and len(data[-1]) == 23
    assert sum(len(x) - 1 for x in data) == 6486
    for x in [lines[1], ts_line] + data:
        assert x[-1:] == _hand_sum(x[:-1])


# --------------------------------------------------------------------------- connect / info

def test_connect_sequence_and_info(emu, lrf):
    assert emu.commands[:4] == [b"QT", b"VV", b"PP", b"II"]
    assert lrf.version["PROT"] == "SCIP 2.0"
    assert lrf.version["VEND"].startswith("Hokuyo")
    assert set(lrf.version) == {"VEND", "PROD", "FIRM", "PROT", "SERI"}
    assert lrf.parameters == {"MODL": "UTM-30LX", "DMIN": 23, "DMAX": 60000, "ARES": 1440,
                              "AMIN": 0, "AMAX": 1080, "AFRT": 540, "SCAN": 2400}
    assert lrf.status["LASR"] == "OFF"
    assert set(lrf.status) >= {"MODL", "LASR", "SCSP", "MESM", "SBPS", "TIME", "STAT"}
    lrf.laser_on()
    assert lrf.command("II")[1] == "LASR:ON;"


def test_connect_from_scip11_mode():
    with HokuyoEmulator(scip_version=1) as emu:
        with HokuyoLRF(emu.port) as lrf:
            assert lrf.parameters["AMAX"] == 1080
        assert emu.commands[:3] == [b"QT", b"SCIP2.0", b"QT"]
        assert emu.scip2


def test_connect_from_time_adjust_mode():
    with HokuyoEmulator() as emu:
        emu.tm_mode = True                      # left in TM mode by an earlier program
        with HokuyoLRF(emu.port) as lrf:
            assert lrf.version["PROT"] == "SCIP 2.0"
        assert emu.commands[:3] == [b"QT", b"TM2", b"QT"]
        assert not emu.tm_mode


def test_connect_while_a_stream_is_running():
    with HokuyoEmulator() as emu:
        ser = serial.Serial(emu.port, 115200, timeout=0.5)
        ser.write(b"ME0000108001000\n")          # endless stream, then the program dies
        time.sleep(0.1)
        ser.close()
        with HokuyoLRF(emu.port) as lrf:
            scan = lrf.get_scan()
            assert len(scan.ranges_mm) == STEPS


def test_time_adjust(emu, lrf):
    ms = lrf.time_adjust()
    assert abs(ms - emu.now_ms()) < 200
    assert emu.commands[-5:] == [b"TM0", b"TM1", b"TM1", b"TM1", b"TM2"]
    lrf.laser_on()
    scan = lrf.get_scan()
    host = lrf.sensor_time_to_host(scan.timestamp_ms)
    assert abs(host - emu.clock_at(scan.timestamp_ms)) < 0.05


# --------------------------------------------------------------------------- scans

def test_ge_full_range_equals_emulator_arrays(emu, lrf):
    lrf.laser_on()
    scan = lrf.get_scan()
    ts, r, i = emu.last_scan
    assert scan.timestamp_ms == ts
    assert scan.ranges_mm.shape == (STEPS,) and scan.intensity.shape == (STEPS,)
    assert scan.ranges_mm.dtype == np.int32 and scan.intensity.dtype == np.int32
    assert np.array_equal(scan.ranges_mm, r) and np.array_equal(scan.intensity, i)
    assert scan.start_step == 0 and scan.cluster == 1 and scan.end_step == 1080
    a = scan.angles_rad()
    assert a[540] == 0 and math.isclose(a[0], -0.75 * math.pi) and math.isclose(a[-1], 0.75 * math.pi)


def test_gd_and_gs(emu, lrf):
    lrf.laser_on()
    scan = lrf.get_scan(intensity=False)
    assert scan.intensity is None and np.array_equal(scan.ranges_mm, emu.last_scan[1])
    with HokuyoEmulator(scan_source=lambda ts: (np.arange(STEPS) * 3 + 23, np.zeros(STEPS))) as e2:
        with HokuyoLRF(e2.port) as d2:
            s2 = d2.get_scan(intensity=False, encoding=2)       # GS: 2 characters, 12 bits
            assert e2.commands[-1].partition(b";")[0] == b"GS0000108001"
            assert np.array_equal(s2.ranges_mm, np.arange(STEPS) * 3 + 23)


def _reference_cluster(r, i, start, end, c, dmin=23):
    rr, ii = [], []
    for g in range(start, end + 1, c):
        idx = list(range(g, min(g + c, end + 1)))
        valid = [k for k in idx if r[k] >= dmin]
        k = min(valid, key=lambda k: r[k]) if valid else min(idx, key=lambda k: r[k])
        rr.append(r[k])
        ii.append(i[k])
    return rr, ii


@pytest.mark.parametrize("start,end,cluster", [(0, 1080, 1), (100, 200, 1), (540, 540, 1),
                                               (0, 1080, 3), (10, 1000, 7), (300, 310, 4)])
def test_partial_ranges_and_clusters(emu, lrf, start, end, cluster):
    lrf.laser_on()
    scan = lrf.get_scan(start, end, cluster)
    _, r, i = emu.last_scan
    rr, ii = _reference_cluster(r, i, start, end, cluster)
    assert scan.ranges_mm.tolist() == rr and scan.intensity.tolist() == ii
    assert scan.start_step == start and scan.cluster == cluster
    assert emu.commands[-1].partition(b";")[0] == f"GE{start:04d}{end:04d}{cluster:02d}".encode()


def test_bad_range_is_a_protocol_error(lrf):
    lrf.laser_on()
    with pytest.raises(ProtocolError) as info:
        lrf.get_scan(0, 2000)
    assert info.value.status == "04" and "out of range" in str(info.value)


def test_me_stream_count(emu, lrf):
    t0 = time.monotonic()
    scans = list(lrf.stream(count=10))
    elapsed = time.monotonic() - t0
    assert len(scans) == 10
    assert [s.remaining for s in scans] == list(range(9, -1, -1))
    ts = [s.timestamp_ms for s in scans]
    assert all(b - a == 25 for a, b in zip(ts, ts[1:]))
    assert 0.2 < elapsed < 2.0
    assert emu.commands[-1] == b"ME0000108001010"
    assert not emu.laser_on and emu._stream is None        # the sensor stops by itself
    assert np.array_equal(scans[-1].ranges_mm, emu.last_scan[1])


def test_md_stream_interval_and_partial(emu, lrf):
    scans = list(lrf.stream(count=3, start=100, end=199, cluster=2, interval=1, intensity=False))
    assert len(scans) == 3 and all(len(s.ranges_mm) == 50 and s.intensity is None for s in scans)
    ts = [s.timestamp_ms for s in scans]
    assert all(b - a == 50 for a, b in zip(ts, ts[1:]))


def test_endless_stream_stops_with_qt(emu, lrf):
    got = []
    for scan in lrf.stream(count=0):
        got.append(scan)
        if len(got) == 5:
            break
    assert emu.commands[-1] == b"QT"
    assert emu._stream is None and not emu.laser_on
    # The port is clean afterwards: a G* request works (status 10 -> BM -> retry).
    scan = lrf.get_scan()
    assert np.array_equal(scan.ranges_mm, emu.last_scan[1])


def test_laser_off_status_10_turns_laser_on(emu, lrf):
    assert not emu.laser_on
    scan = lrf.get_scan()
    assert [c.partition(b";")[0] for c in emu.commands[-3:]] == [b"GE0000108001", b"BM", b"GE0000108001"]
    assert emu.laser_on and len(scan.ranges_mm) == STEPS


def test_unknown_command_is_a_protocol_error(lrf):
    with pytest.raises(ProtocolError) as info:
        lrf.command("XX")
    assert info.value.status == "0E" and "undefined command 2" in str(info.value)
    assert isinstance(info.value, QuakeError)
    with pytest.raises(ProtocolError) as info:
        lrf.command("GD00")
    assert info.value.status == "0C"


def test_default_scan_source_round_room():
    r, i = round_room_scan(0)
    assert r.shape == (STEPS,) and r.min() >= 23 and r.max() <= 30000
    assert 0 <= i.min() and i.max() <= 1 << 15
    with HokuyoEmulator() as emu, HokuyoLRF(emu.port) as lrf:
        scan = lrf.get_scan()
        assert np.array_equal(scan.ranges_mm, r)


# --------------------------------------------------------------------------- faults

def test_occasional_corruption_is_retried():
    with HokuyoEmulator(faults=LRFFaults(corrupt_reply_every=2)) as emu:
        with HokuyoLRF(emu.port, retries=3) as lrf:
            for _ in range(4):
                scan = lrf.get_scan()
                assert np.array_equal(scan.ranges_mm, emu.last_scan[1])
            assert lrf.retry_count >= 3 and emu.corrupted >= 3


def test_random_corruption_in_a_stream_skips_damaged_scans():
    with HokuyoEmulator(faults=LRFFaults(corrupt_probability=0.3, seed=4)) as emu:
        with HokuyoLRF(emu.port) as lrf:
            scans = list(lrf.stream(count=20))
            assert emu.corrupted > 0
            assert len(scans) == 20 - emu.corrupted == 20 - lrf.stream_errors


def test_every_reply_corrupted_raises_checksum_error_after_retries():
    with HokuyoEmulator(faults=LRFFaults(corrupt_reply_every=1)) as emu:
        with HokuyoLRF(emu.port, retries=3) as lrf:
            lrf.laser_on()
            with pytest.raises(ChecksumError) as info:
                lrf.get_scan()
            assert emu.scan_replies == 4
            assert emu.port in str(info.value) and "after 4 attempts" in str(info.value)


def test_disconnect_mid_scan_raises_promptly():
    with HokuyoEmulator(faults=LRFFaults(disconnect_after_scans=2)) as emu:
        lrf = HokuyoLRF(emu.port, timeout_s=1.0)
        lrf.open()
        lrf.connect()
        lrf.get_scan()
        lrf.get_scan()
        t0 = time.monotonic()
        with pytest.raises(DeviceDisconnected) as info:
            lrf.get_scan()
        assert time.monotonic() - t0 < 3.0
        assert emu.port in str(info.value)
        lrf.close()                                   # never raises on a dead port


def test_disconnect_while_streaming_raises_promptly():
    with HokuyoEmulator(faults=LRFFaults(disconnect_after_scans=3)) as emu:
        with HokuyoLRF(emu.port) as lrf:
            got = []
            t0 = time.monotonic()
            with pytest.raises(DeviceDisconnected) as info:
                for scan in lrf.stream(count=0):
                    got.append(scan)
            assert len(got) == 3 and time.monotonic() - t0 < 3.0
            assert emu.port in str(info.value)


def test_emulator_disconnect_from_outside():
    with HokuyoEmulator() as emu:
        with HokuyoLRF(emu.port) as lrf:
            emu.disconnect()
            with pytest.raises(DeviceDisconnected):
                lrf.get_scan()


def test_laser_fault_on_bm():
    with HokuyoEmulator(faults=LRFFaults(laser_fault=True)) as emu:
        with HokuyoLRF(emu.port) as lrf:
            with pytest.raises(LaserFault) as info:
                lrf.laser_on()
            assert info.value.code == 1 and emu.port in str(info.value)
            with pytest.raises(LaserFault):           # G*: 10 -> BM -> 01
                lrf.get_scan()


def test_hardware_fault_status():
    with HokuyoEmulator(faults=LRFFaults(hardware_fault_after_scans=1)) as emu:
        with HokuyoLRF(emu.port) as lrf:
            lrf.get_scan()
            with pytest.raises(LaserFault) as info:
                lrf.get_scan()
            assert info.value.code == 52 and "52" in str(info.value)
    with HokuyoEmulator(faults=LRFFaults(hardware_fault_after_scans=2)) as emu:
        with HokuyoLRF(emu.port) as lrf:
            got = []
            with pytest.raises(LaserFault) as info:
                for scan in lrf.stream(count=10):
                    got.append(scan)
            assert len(got) == 2 and info.value.code == 52


def test_silent_device_times_out():
    class Silent(PtyDevice):
        def on_data(self, data):
            pass
    with Silent() as dev:
        lrf = HokuyoLRF(dev.port, timeout_s=0.2, retries=1)
        lrf.open()
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout) as info:
            lrf.connect()
        assert time.monotonic() - t0 < 2.0 and dev.port in str(info.value)
        lrf.close()


def test_missing_port_is_reported():
    with pytest.raises(DeviceDisconnected) as info:
        HokuyoLRF("/dev/does-not-exist-lrf").open()
    assert "/dev/does-not-exist-lrf" in str(info.value)


# --------------------------------------------------------------------------- with the servo

def test_scan_source_can_ask_the_servo_emulator_where_the_head_is():
    # How a capture rig couples the emulators: the LRF's scan source reads the servo's
    # position at the scan's time and writes it into step 0 (so the test can see it).
    servo = DynamixelEmulator(protocol=1, speed_deg_s=60.0, initial_position=0)
    servo.table[24] = 1                                  # torque on
    servo._set(30, 2, 4095)                              # moving towards 4095
    holder = {}

    def source(ts):
        r, i = round_room_scan(ts)
        r = r.copy()
        r[0] = 1000 + servo.present_position_at(holder["lrf"].clock_at(ts))
        return r, i

    with servo, HokuyoEmulator(scan_source=source) as emu:
        holder["lrf"] = emu
        with HokuyoLRF(emu.port) as lrf:
            scans = list(lrf.stream(count=8))
    pos = [s.ranges_mm[0] - 1000 for s in scans]
    assert all(b > a for a, b in zip(pos, pos[1:]))
    # 60 deg/s = 682.7 units/s: 25 ms per scan -> about 17 units per scan
    assert all(abs((b - a) - 17) <= 1 for a, b in zip(pos, pos[1:]))
