"""Dynamixel MX-28 emulator, Protocol 1.0 and 2.0, on a pseudo-terminal.

Packets (ROBOTIS e-Manual; ``shared/docs/devices.md``), built and checked here without the
SDK, so the tests check the SDK-based driver against an independent implementation:

* P1: ``FF FF ID LEN INST PARAMS CHK``, LEN = params + 2, CHK = ``~(ID+LEN+INST+params)``;
  status ``FF FF ID LEN ERR PARAMS CHK``; error bits 0 voltage, 1 angle limit, 2 overheat,
  3 range, 4 checksum, 5 overload, 6 instruction.
* P2: ``FF FF FD 00 ID LEN_L LEN_H INST PARAMS CRC_L CRC_H``, LEN = params + 3 (after
  stuffing); CRC-16 polynomial 0x8005, init 0, not reflected, no final xor, over the
  stuffed packet; byte stuffing inserts ``FD`` after every ``FF FF FD`` in INST+PARAMS;
  status INST 0x55 + error byte (bit 7 alert, bits 0..6 error number).
* Instructions: PING, READ, WRITE, REG_WRITE, ACTION, FACTORY RESET, SYNC_WRITE; the
  broadcast ID 0xFE executes without reply (a P2 broadcast PING is answered, as on the bus);
  status return level (P1 16 / P2 68) honoured; return delay (P1 5 / P2 9, 2 us units)
  honoured from 2 ms up (the default 500 us is answered at once).
  Replies come within about a millisecond: dynamixel-sdk gives up after ~34 ms.

Motion model: with torque on, the present position moves towards the goal at the speed of
the moving-speed (P1 32, 0.114 rpm/unit) / profile-velocity (P2 112, 0.229 rpm/unit)
register, 0 meaning the no-load maximum of about 55 rpm; moving flag (P1 46 / P2 122) = 1
until the goal is reached; positions quantised to 4096 per turn. ``speed_deg_s`` sets that
register at power-up (120 deg/s -> 175 units P1 / 87 units P2, within 0.5 %; None -> 0).
:meth:`present_position_at` and :meth:`present_angle_deg` are thread-safe, so another
emulator (the LRF's ``scan_source``) can ask where the head is at a scan's time.

Faults (:class:`ServoFaults`): a stall (the position stops at ``stall_at_position`` or
``stall_after_s`` after a goal write while the moving flag stays 1); corrupted status
packets (one byte changed, seeded); late status packets; an overload error (P1 bit 5 / P2 alert with Hardware
Error Status bit 5; torque drops, nothing moves); no reply at all.
"""
from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass
from typing import Callable

from .pty_device import PtyDevice

__all__ = ["DynamixelEmulator", "ServoFaults", "crc16", "stuff", "unstuff", "p1_packet",
           "p2_packet"]

BROADCAST = 0xFE
MAX_RPM = 55.0
POSITIONS = 4096


def _make_crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, no reflection): ``crc16(b"123456789") == 0xFEE8``."""
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(packet: bytes) -> bytes:
    """P2 byte stuffing of an unstuffed packet (header .. params, no CRC): after every
    ``FF FF FD`` ending inside INST+PARAMS insert ``FD``; LEN is updated."""
    out = bytearray(packet[:7])
    for i in range(7, len(packet)):
        out.append(packet[i])
        if packet[i] == 0xFD and packet[i - 1] == 0xFF and packet[i - 2] == 0xFF:
            out.append(0xFD)
    n = len(out) - 7 + 2
    out[5], out[6] = n & 0xFF, n >> 8
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove P2 byte stuffing from INST+PARAMS (``FF FF FD FD`` -> ``FF FF FD``)."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if (body[i] == 0xFD and i + 1 < len(body) and body[i + 1] == 0xFD
                and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF):
            i += 1                      # drop the stuffed FD
        i += 1
    return bytes(out)


def p1_packet(dxl_id: int, inst_or_error: int, params: bytes = b"") -> bytes:
    """A Protocol 1.0 instruction or status packet with its checksum."""
    body = bytes([dxl_id, len(params) + 2, inst_or_error]) + bytes(params)
    return b"\xff\xff" + body + bytes([~sum(body) & 0xFF])


def p2_packet(dxl_id: int, inst: int, params: bytes = b"") -> bytes:
    """A Protocol 2.0 packet (status: ``inst=0x55`` and params starting with the error)."""
    n = len(params) + 3
    raw = bytes([0xFF, 0xFF, 0xFD, 0x00, dxl_id, n & 0xFF, n >> 8, inst]) + bytes(params)
    raw = stuff(raw)
    c = crc16(raw)
    return raw + bytes([c & 0xFF, c >> 8])


@dataclass
class ServoFaults:
    """Faults of the emulated servo.

    stall_at_position: the head cannot pass this position (moving flag stays 1).
    stall_after_s: the head stops this many seconds after each goal write (moving stays 1).
    corrupt_probability: each status packet gets one byte changed with this probability.
    overload_error: every status packet reports overload (P1 bit 5; P2 alert + Hardware
        Error Status bit 5) and torque is off, as after an overload shutdown.
    no_reply: the servo never answers (wrong ID / baud rate, no power).
    late_reply_every, late_reply_s: every N-th status packet leaves ``late_reply_s`` late
        (past dynamixel-sdk's ~34 ms timeout), as from a starved host or a slow USB hub.
    """
    stall_at_position: int | None = None
    stall_after_s: float | None = None
    corrupt_probability: float = 0.0
    overload_error: bool = False
    no_reply: bool = False
    late_reply_every: int = 0
    late_reply_s: float = 0.05
    seed: int = 0


# (address, size, default, writable) per protocol.
_P1_TABLE = [
    (0, 2, 29, False), (2, 1, 36, False), (3, 1, 1, True), (4, 1, 1, True), (5, 1, 250, True),
    (6, 2, 0, True), (8, 2, 4095, True), (11, 1, 80, True), (12, 1, 60, True),
    (13, 1, 160, True), (14, 2, 1023, True), (16, 1, 2, True), (17, 1, 36, True),
    (18, 1, 36, True), (20, 2, 0, True), (22, 1, 1, True), (24, 1, 0, True), (25, 1, 0, True),
    (26, 1, 0, True), (27, 1, 0, True), (28, 1, 32, True), (30, 2, 0, True), (32, 2, 0, True),
    (34, 2, 1023, True), (36, 2, 0, False), (38, 2, 0, False), (40, 2, 0, False),
    (42, 1, 120, False), (43, 1, 36, False), (44, 1, 0, False), (46, 1, 0, False),
    (47, 1, 0, True), (48, 2, 0, True), (73, 1, 0, True),
]
_P2_TABLE = [
    (0, 2, 30, False), (2, 4, 0, False), (6, 1, 41, False), (7, 1, 1, True), (8, 1, 3, True),
    (9, 1, 250, True), (10, 1, 0, True), (11, 1, 3, True), (12, 1, 255, True),
    (13, 1, 2, True), (20, 4, 0, True), (24, 4, 10, True), (31, 1, 80, True),
    (32, 2, 160, True), (34, 2, 95, True), (36, 2, 885, True), (40, 4, 32767, True),
    (44, 4, 230, True), (48, 4, 4095, True), (52, 4, 0, True), (63, 1, 52, True),
    (64, 1, 0, True), (65, 1, 0, True), (68, 1, 2, True), (69, 1, 0, False),
    (70, 1, 0, False), (76, 2, 1920, True), (78, 2, 100, True), (80, 2, 0, True),
    (82, 2, 0, True), (84, 2, 850, True), (88, 2, 0, True), (90, 2, 0, True),
    (98, 1, 0, True), (100, 2, 885, True), (104, 4, 0, True), (108, 4, 0, True),
    (112, 4, 0, True), (116, 4, 0, True), (120, 2, 0, False), (122, 1, 0, False),
    (123, 1, 0, False), (124, 2, 0, False), (126, 2, 0, False), (128, 4, 0, False),
    (132, 4, 0, False), (136, 4, 0, False), (140, 4, 0, False), (144, 2, 120, False),
    (146, 1, 36, False),
]

_REGS = {
    1: dict(id=3, delay=5, srl=16, torque=24, goal=(30, 2), speed=(32, 2), present=(36, 2),
            present_speed=(38, 2), moving=46, registered=44, size=74, rpm_unit=0.114),
    2: dict(id=7, delay=9, srl=68, torque=64, goal=(116, 4), speed=(112, 4),
            present=(132, 4), present_speed=(128, 4), moving=122, registered=69,
            hw_error=70, size=147, rpm_unit=0.229),
}

INST_PING, INST_READ, INST_WRITE, INST_REG_WRITE, INST_ACTION = 1, 2, 3, 4, 5
INST_RESET, INST_REBOOT, INST_SYNC_WRITE = 6, 8, 0x83


class DynamixelEmulator(PtyDevice):
    """An MX-28 on a pty: ``with DynamixelEmulator(protocol=2) as s: DynamixelServo(s.port, protocol=2)``."""

    def __init__(self, protocol: int = 1, dxl_id: int = 1, model_number: int | None = None,
                 speed_deg_s: float | None = 120.0, faults: ServoFaults | None = None,
                 clock: Callable[[], float] = time.monotonic, initial_position: int = 2048):
        if protocol not in (1, 2):
            raise ValueError("protocol must be 1 or 2")
        super().__init__(name=f"dynamixel-emulator-p{protocol}")
        self.protocol = protocol
        self.faults = faults or ServoFaults()
        self.clock = clock
        self.r = _REGS[protocol]
        self._layout = _P1_TABLE if protocol == 1 else _P2_TABLE
        self._model_number = model_number
        self._rng = random.Random(self.faults.seed)
        self._mlock = threading.RLock()
        self._inbuf = bytearray()
        self._in_since = 0.0
        self._registered: tuple[int, bytes] | None = None
        self.packets_in = 0
        self.replies = 0
        self.corrupted = 0
        self.instructions: list[tuple[int, int, bytes]] = []   # (id, inst, params) for tests
        self._initial_position = int(initial_position)
        s = self.faults.stall_at_position
        self._stall_side = 1 if s is None or s >= self._initial_position else -1
        self._speed_deg_s = speed_deg_s
        self._reset_table(dxl_id)

    # ------------------------------------------------------------------ control table
    def _reset_table(self, dxl_id: int) -> None:
        with self._mlock:
            self.table = bytearray(self.r["size"])
            self.writable = bytearray(self.r["size"])
            for addr, size, default, writable in self._layout:
                self._set(addr, size, default)
                for a in range(addr, addr + size):
                    self.writable[a] = 1 if writable else 0
            if self._model_number is not None:
                self._set(0, 2, self._model_number)
            self._set(self.r["id"], 1, dxl_id)
            if self._speed_deg_s:
                rpm = self._speed_deg_s / 6.0
                self._set(*self.r["speed"], max(1, int(round(rpm / self.r["rpm_unit"]))))
            if self.faults.overload_error and self.protocol == 2:
                self._set(self.r["hw_error"], 1, 0x20)
            now = self.clock()
            self._p0 = float(self._initial_position)
            self._t0 = now
            self._motion_start = now
            self._set(*self.r["goal"], self._initial_position)

    def _set(self, addr: int, size: int, value: int) -> None:
        self.table[addr:addr + size] = int(value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")

    def _get(self, addr: int, size: int) -> int:
        return int.from_bytes(self.table[addr:addr + size], "little")

    @property
    def dxl_id(self) -> int:
        return self.table[self.r["id"]]

    # ------------------------------------------------------------------ motion model
    def _speed_units_per_s(self) -> float:
        units = self._get(*self.r["speed"])
        rpm = units * self.r["rpm_unit"] if units else MAX_RPM
        return rpm * POSITIONS / 60.0

    def _torque_on(self) -> bool:
        return bool(self.table[self.r["torque"]]) and not self.faults.overload_error

    def _raw_position_at(self, t: float) -> float:
        """Unquantised position at clock time ``t`` (caller holds the lock)."""
        goal = self._get(*self.r["goal"])
        if not self._torque_on() or t <= self._t0:
            return self._p0
        f = self.faults
        t_eff = t
        if f.stall_after_s is not None:
            t_eff = min(t, max(self._t0, self._motion_start + f.stall_after_s))
        travel = self._speed_units_per_s() * (t_eff - self._t0)
        dist = goal - self._p0
        if abs(dist) <= travel:
            p = float(goal)
        else:
            p = self._p0 + (travel if dist > 0 else -travel)
        s = f.stall_at_position
        if s is not None:
            # An obstacle at s on the far side from the power-up position: the head cannot
            # get past it (moving back the other way is free).
            p = min(p, float(s)) if self._stall_side > 0 else max(p, float(s))
        return p

    def present_position_at(self, t: float | None = None) -> int:
        """Quantised present position (0..4095) at clock time ``t`` (default now)."""
        with self._mlock:
            return int(round(self._raw_position_at(self.clock() if t is None else t)))

    def present_angle_deg(self, t: float | None = None) -> float:
        """Present head angle in degrees (position * 360 / 4096), thread-safe."""
        return self.present_position_at(t) * 360.0 / POSITIONS

    def is_moving_at(self, t: float | None = None) -> bool:
        with self._mlock:
            t = self.clock() if t is None else t
            return self._torque_on() and self._raw_position_at(t) != self._get(*self.r["goal"])

    @property
    def goal_position(self) -> int:
        with self._mlock:
            return self._get(*self.r["goal"])

    def _rebase(self, now: float) -> None:
        """Start a new motion segment at the current position (before a parameter change)."""
        self._p0 = self._raw_position_at(now)
        self._t0 = now

    def _refresh(self, now: float) -> None:
        """Write the dynamic registers (present position, speed, moving) for a READ."""
        p = self._raw_position_at(now)
        goal = self._get(*self.r["goal"])
        moving = self._torque_on() and p != goal
        self._set(*self.r["present"], int(round(p)))
        self._set(self.r["moving"], 1, 1 if moving else 0)
        if moving:
            units = self._get(*self.r["speed"]) or int(MAX_RPM / self.r["rpm_unit"])
        else:
            units = 0
        if self.protocol == 1 and moving and goal < p:
            units |= 0x400                    # P1 present speed: bit 10 = CW direction
        elif self.protocol == 2 and moving and goal < p:
            units = -units
        self._set(*self.r["present_speed"], units)
        if self.protocol == 2:
            self._set(120, 2, int(now * 1000) % 32768)        # realtime tick
            self._set(123, 1, 0x01 if not moving else 0x02)   # moving status (in position)

    # ------------------------------------------------------------------ packets in
    def on_data(self, data: bytes) -> None:
        now = time.monotonic()
        if self._inbuf and now - self._in_since > 0.1:
            self._inbuf.clear()           # a partial packet nobody completed: resync
        if not self._inbuf:
            self._in_since = now
        self._inbuf += data
        while self._inbuf:
            pkt = self._take_p1() if self.protocol == 1 else self._take_p2()
            if pkt is None:
                break
            self._in_since = now
            dxl_id, inst, params, ok = pkt
            self.packets_in += 1
            self.instructions.append((dxl_id, inst, params))
            self._handle(dxl_id, inst, params, ok)

    def _take_p1(self):
        buf = self._inbuf
        i = buf.find(b"\xff\xff")
        if i < 0:
            del buf[:max(0, len(buf) - 1)]
            return None
        del buf[:i]
        if len(buf) >= 3 and buf[2] == 0xFF:        # FF FF FF ..: the header starts later
            del buf[0]
            return self._take_p1()
        if len(buf) < 4:
            return None
        n = buf[3]
        if n < 2:
            del buf[:2]
            return self._take_p1()
        if len(buf) < n + 4:
            return None
        pkt = bytes(buf[:n + 4])
        del buf[:n + 4]
        ok = (~sum(pkt[2:-1]) & 0xFF) == pkt[-1]
        return pkt[2], pkt[4], pkt[5:-1], ok

    def _take_p2(self):
        buf = self._inbuf
        i = buf.find(b"\xff\xff\xfd\x00")
        if i < 0:
            del buf[:max(0, len(buf) - 3)]
            return None
        del buf[:i]
        if len(buf) < 7:
            return None
        n = buf[5] | (buf[6] << 8)
        if n < 3:
            del buf[:4]
            return self._take_p2()
        if len(buf) < n + 7:
            return None
        pkt = bytes(buf[:n + 7])
        del buf[:n + 7]
        ok = crc16(pkt[:-2]) == (pkt[-2] | (pkt[-1] << 8))
        body = unstuff(pkt[7:-2])
        return pkt[4], body[0], body[1:], ok

    # ------------------------------------------------------------------ instructions
    def _handle(self, dxl_id: int, inst: int, params: bytes, ok: bool) -> None:
        if self.faults.no_reply:
            return
        mine = dxl_id == self.dxl_id
        if not mine and dxl_id != BROADCAST:
            return
        p1 = self.protocol == 1
        now = self.clock()
        if not ok:
            if mine:
                self._status(0x10 if p1 else 3)      # checksum / CRC error
            return
        with self._mlock:
            if inst == INST_PING:
                if mine or not p1:
                    model = self._get(0, 2)
                    extra = b"" if p1 else bytes([model & 0xFF, model >> 8, self._get(6, 1)])
                    self._status(0, extra, level=0)
            elif inst == INST_READ:
                if len(params) != (2 if p1 else 4):
                    return self._reply_if(mine, 0x40 if p1 else 5, level=1)
                addr, n = (params[0], params[1]) if p1 else (
                    params[0] | params[1] << 8, params[2] | params[3] << 8)
                if addr + n > len(self.table) or n == 0:
                    return self._reply_if(mine, 0x08 if p1 else 7, level=1)
                self._refresh(now)
                self._reply_if(mine, 0, bytes(self.table[addr:addr + n]), level=1)
            elif inst in (INST_WRITE, INST_REG_WRITE):
                k = 1 if p1 else 2
                if len(params) <= k:
                    return self._reply_if(mine, 0x40 if p1 else 5)
                addr = params[0] if p1 else params[0] | params[1] << 8
                data = params[k:]
                err = self._check_write(addr, data)
                if err:
                    return self._reply_if(mine, err)
                if inst == INST_WRITE:
                    self._write(addr, data, now)
                else:
                    self._registered = (addr, bytes(data))
                    self.table[self.r["registered"]] = 1
                self._reply_if(mine, 0)
            elif inst == INST_ACTION:
                if self._registered is not None:
                    self._write(*self._registered, now)
                    self._registered = None
                    self.table[self.r["registered"]] = 0
                    if p1:
                        self._reply_if(mine, 0)
                elif p1:
                    self._reply_if(mine, 0x40)
                # P2 ACTION: no status (dynamixel-sdk does not wait for one).
            elif inst == INST_SYNC_WRITE:
                self._sync_write(params, now)
            elif inst in (INST_RESET, INST_REBOOT):
                keep_id = self.dxl_id
                if mine:
                    self._status(0)
                # FACTORY RESET restores ID 1; REBOOT keeps the ID (RAM back to defaults).
                self._reset_table(keep_id if inst == INST_REBOOT else 1)
            else:
                self._reply_if(mine, 0x40 if p1 else 2)

    def _check_write(self, addr: int, data: bytes) -> int:
        """Error for a WRITE of ``data`` at ``addr`` (0 = fine)."""
        p1 = self.protocol == 1
        if addr + len(data) > len(self.table):
            return 0x08 if p1 else 7
        if not all(self.writable[a] for a in range(addr, addr + len(data))):
            return 0x08 if p1 else 7                 # P1 range / P2 access error
        ga, gs = self.r["goal"]
        if addr <= ga and ga + gs <= addr + len(data):
            goal = int.from_bytes(data[ga - addr:ga - addr + gs], "little")
            if goal >= POSITIONS:
                return 0x02 if p1 else 6             # P1 angle limit / P2 data limit
        return 0

    def _write(self, addr: int, data: bytes, now: float) -> None:
        touched = range(addr, addr + len(data))
        ga, gs = self.r["goal"]
        sa, ss = self.r["speed"]
        goal_hit = any(a in touched for a in range(ga, ga + gs))
        if goal_hit or any(a in touched for a in range(sa, sa + ss)) or self.r["torque"] in touched:
            self._rebase(now)
            if goal_hit:
                self._motion_start = now
        self.table[addr:addr + len(data)] = data

    def _sync_write(self, params: bytes, now: float) -> None:
        p1 = self.protocol == 1
        if p1:
            if len(params) < 2:
                return
            addr, n, rest = params[0], params[1], params[2:]
        else:
            if len(params) < 4:
                return
            addr, n, rest = params[0] | params[1] << 8, params[2] | params[3] << 8, params[4:]
        for i in range(0, len(rest) - n, n + 1):
            if rest[i] == self.dxl_id:
                data = rest[i + 1:i + 1 + n]
                if not self._check_write(addr, data):
                    self._write(addr, data, now)

    # ------------------------------------------------------------------ status out
    def _reply_if(self, mine: bool, error: int, params: bytes = b"", level: int = 2) -> None:
        if mine:
            self._status(error, params, level)

    def _status(self, error: int, params: bytes = b"", level: int = 2) -> None:
        """Send a status packet unless the status return level suppresses it."""
        if self.table[self.r["srl"]] < level:
            return
        if self.protocol == 1:
            if self.faults.overload_error:
                error |= 0x20
            pkt = bytearray(p1_packet(self.dxl_id, error, params))
            first = 4
        else:
            if self._get(self.r["hw_error"], 1):
                error |= 0x80
            pkt = bytearray(p2_packet(self.dxl_id, 0x55, bytes([error]) + params))
            first = 8
        if self.faults.corrupt_probability and self._rng.random() < self.faults.corrupt_probability:
            # One byte from the error byte on changes: the checksum / CRC then fails.
            j = self._rng.randrange(first, len(pkt))
            pkt[j] ^= self._rng.randrange(1, 256)
            self.corrupted += 1
        self.replies += 1
        delay = self.table[self.r["delay"]] * 2e-6
        f = self.faults
        if f.late_reply_every and self.replies % f.late_reply_every == 0:
            delay = max(delay, f.late_reply_s)
        # The default 500 us (bus turn-around time) is sent at once: a timer costs one more
        # trip through the thread loop, which under GIL contention can take milliseconds.
        if delay >= 0.002:
            self.call_at(time.monotonic() + delay, lambda b=bytes(pkt): self.send(b))
        else:
            self.send(bytes(pkt))
