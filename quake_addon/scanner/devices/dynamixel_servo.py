"""Dynamixel MX-28(R) servo driver, Protocol 1.0 and 2.0, through ROBOTIS dynamixel-sdk.

Protocol references: ROBOTIS e-Manual (MX-28 control tables for Protocol 1.0 and 2.0,
"Instruction / Status Packet" pages), dynamixel-sdk 4.1.0 (``PortHandler``,
``PacketHandler``) and ``shared/docs/devices.md``.

* P1 packets ``FF FF ID LEN INST PARAMS CHK`` (CHK = ~sum), P2 packets
  ``FF FF FD 00 ID LEN_L LEN_H INST PARAMS CRC_L CRC_H`` (CRC-16/0x8005, byte stuffing);
  the SDK builds and checks them; this driver maps its results to exceptions.
* Registers used (P1 / P2 address, size): model number 0 (2) = 29 / 30; torque enable
  24 (1) / 64 (1); goal position 30 (2) / 116 (4); moving speed 32 (2, 0.114 rpm per unit) /
  profile velocity 112 (4, 0.229 rpm per unit); present position 36 (2) / 132 (4); moving
  46 (1) / 122 (1); P2 hardware error status 70 (1).

Fault behaviour and retry policy:

* communication failures (``COMM_TX_FAIL``, ``COMM_RX_FAIL``, ``COMM_RX_TIMEOUT``,
  ``COMM_RX_CORRUPT``, ``COMM_PORT_BUSY``), a status packet too short for the request (a
  late reply to an earlier attempt) and a servo that reports a checksum/CRC error in our
  instruction are retried ``retries`` times, after a 20 ms pause and an input flush so a
  late reply is dropped rather than taken for the next one's; then ``COMM_RX_TIMEOUT`` (no status packet,
  nothing received) raises :class:`DeviceTimeout`, ``COMM_RX_CORRUPT`` (bad checksum/CRC or
  a truncated packet) :class:`ChecksumError`, others :class:`ProtocolError`;
* a status packet with error bits raises :class:`ServoError` naming them (P1 bits: voltage,
  angle limit, overheat, range, checksum, overload, instruction; P2: the error number plus,
  when the alert bit 7 is set, the Hardware Error Status bits: voltage, overheat, motor
  encoder, electrical shock, overload);
* pyserial ``SerialException`` / ``OSError`` (EOF, EIO: an unplugged cable) raise
  :class:`DeviceDisconnected`; the SDK's ``is_using`` flag is reset so the object stays
  usable for ``close()``;
* :meth:`move_to` raises :class:`ServoStalled` when the position makes no progress for
  ``stall_s`` (0.5 s) or the goal is not reached within ``timeout_s``.

Each transaction holds a lock, so one thread may stream positions while another sets goals.
"""
from __future__ import annotations

import termios
import threading
import time

import serial
from dynamixel_sdk import PacketHandler, PortHandler
from dynamixel_sdk.robotis_def import (COMM_PORT_BUSY, COMM_RX_CORRUPT, COMM_RX_FAIL,
                                       COMM_RX_TIMEOUT, COMM_SUCCESS, COMM_TX_FAIL)

from quake_addon.errors import UsageError
from .errors import (ChecksumError, DeviceDisconnected, DeviceError, DeviceTimeout,
                     ProtocolError, ServoError, ServoStalled, WrongDevice, decode_servo_error)

__all__ = ["DynamixelServo", "deg_to_position", "position_to_deg", "POSITIONS_PER_TURN",
           "MX28_MODEL", "CONTROL_TABLE", "RPM_PER_UNIT"]

POSITIONS_PER_TURN = 4096
MX28_MODEL = {1: 29, 2: 30}
RPM_PER_UNIT = {1: 0.114, 2: 0.229}
#: Register (address, size) per protocol.
CONTROL_TABLE = {
    1: {"model": (0, 2), "return_delay": (5, 1), "torque": (24, 1), "goal": (30, 2),
        "speed": (32, 2), "present": (36, 2), "moving": (46, 1)},
    2: {"model": (0, 2), "return_delay": (9, 1), "hw_error": (70, 1), "torque": (64, 1),
        "speed": (112, 4), "goal": (116, 4), "moving": (122, 1), "present": (132, 4)},
}
# P1: the register's range (1023 x 0.114 = 116.6 rpm); P2: the MX-28's default Velocity
# Limit (address 44) of 230 x 0.229 = 52.7 rpm (a larger profile velocity is not reached).
_SPEED_MAX_UNITS = {1: 1023, 2: 230}

# P2 status error byte: bit 7 = hardware alert, bits 0..6 = error number.
P2_ERROR_NUMBERS = {1: "result fail", 2: "instruction", 3: "crc", 4: "data range",
                    5: "data length", 6: "data limit", 7: "access"}
# P2 Hardware Error Status (address 70) bits.
P2_HW_ERROR_BITS = {0: "voltage", 2: "overheat", 3: "motor encoder", 4: "electrical shock",
                    5: "overload"}

_LINK_ERRORS = (serial.SerialException, OSError, termios.error)
_RETRYABLE = (COMM_TX_FAIL, COMM_RX_FAIL, COMM_RX_TIMEOUT, COMM_RX_CORRUPT, COMM_PORT_BUSY)


def deg_to_position(deg: float) -> int:
    """Head angle in degrees -> servo position units (4096 per turn, rounded, not wrapped)."""
    return int(round(float(deg) * POSITIONS_PER_TURN / 360.0))


def position_to_deg(position: float) -> float:
    """Servo position units -> degrees (0.087890625 deg per unit)."""
    return float(position) * 360.0 / POSITIONS_PER_TURN


class DynamixelServo:
    """One MX-28 on a serial port (USB2Dynamixel / U2D2 or an emulator's pty)."""

    positions_per_turn = POSITIONS_PER_TURN
    deg_to_position = staticmethod(deg_to_position)
    position_to_deg = staticmethod(position_to_deg)

    def __init__(self, port: str, dxl_id: int = 1, protocol: int = 1,
                 baudrate: int = 1_000_000, retries: int = 3):
        if protocol not in (1, 2):
            raise UsageError(f"Dynamixel protocol must be 1 or 2, not {protocol!r}")
        if not 0 <= int(dxl_id) <= 252:
            raise UsageError(f"Dynamixel ID must be 0..252, not {dxl_id!r}")
        self.port = port
        self.dxl_id = int(dxl_id)
        self.protocol = protocol
        self.baudrate = int(baudrate)
        self.retries = int(retries)
        #: Pause before a retry (and after a retried success) so that a late status packet
        #: of the failed attempt arrives and is flushed instead of answering the next request.
        self.retry_delay_s = 0.02
        self.regs = CONTROL_TABLE[protocol]
        self.retry_count = 0
        self.model_number: int | None = None
        self._port: PortHandler | None = None
        self._ph = PacketHandler(1.0 if protocol == 1 else 2.0)
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ open / close
    def open(self) -> None:
        if self._port is not None:
            return
        port = PortHandler(self.port)
        try:
            ok = port.openPort()
            if ok and self.baudrate != port.getBaudRate():
                ok = port.setBaudRate(self.baudrate)
        except _LINK_ERRORS as exc:
            raise DeviceDisconnected(self.port, f"cannot open serial port ({exc})") from None
        if not ok:
            try:
                port.closePort()
            except Exception:
                pass
            raise DeviceError(self.port, f"baud rate {self.baudrate} is not supported")
        self._port = port

    def close(self) -> None:
        if self._port is None:
            return
        try:
            self._port.closePort()
        except Exception:   # a hung-up port may fail to close cleanly; it is gone anyway
            pass
        self._port = None

    def __enter__(self) -> "DynamixelServo":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ transactions
    def _call(self, what: str, fn, *args):
        """Run one SDK transaction with retries; returns its value (or None for writes)."""
        if self._port is None:
            raise DeviceError(self.port, "port is not open")
        last_result = None
        with self._lock:
            for attempt in range(self.retries + 1):
                if attempt:
                    self.retry_count += 1
                    self._settle()
                try:
                    out = fn(self._port, self.dxl_id, *args)
                except _LINK_ERRORS as exc:
                    self._port.is_using = False
                    raise DeviceDisconnected(self.port, f"{what}: device disconnected "
                                                        f"({exc})") from None
                except (IndexError, TypeError, ValueError):
                    # The SDK took a status packet too short for this request: a late reply
                    # to an earlier, timed-out instruction. Count it as corrupt and resend.
                    self._port.is_using = False
                    last_result = COMM_RX_CORRUPT
                    continue
                result, error = out[-2], out[-1]
                value = out[0] if len(out) == 3 else None
                if result == COMM_SUCCESS:
                    if error and self._instruction_corrupted(error):
                        last_result = COMM_RX_CORRUPT      # our packet was damaged: resend
                        continue
                    if attempt:
                        # A retried request may still have a late duplicate reply on the
                        # way: let it arrive and drop it, so the next request reads its own.
                        self._settle()
                    if error:
                        raise self._servo_error(what, error)
                    return value
                # The SDK leaves is_using set when it bails out early; never stay "busy".
                self._port.is_using = False
                last_result = result
                if result not in _RETRYABLE:
                    raise ProtocolError(self.port, f"{what}: {self._ph.getTxRxResult(result)}")
        n = self.retries + 1
        if last_result == COMM_RX_TIMEOUT:
            raise DeviceTimeout(self.port, f"{what}: no status packet from ID {self.dxl_id} "
                                           f"(after {n} attempts)")
        if last_result == COMM_RX_CORRUPT:
            raise ChecksumError(self.port, f"{what}: corrupt status packet from ID "
                                           f"{self.dxl_id} (after {n} attempts)")
        if last_result == COMM_TX_FAIL:
            raise DeviceError(self.port, f"{what}: failed to transmit the instruction packet "
                                         f"(after {n} attempts)")
        raise ProtocolError(self.port, f"{what}: {self._ph.getTxRxResult(last_result)} "
                                       f"(after {n} attempts)")

    def _settle(self) -> None:
        """Wait ``retry_delay_s`` (a late status packet arrives meanwhile), then flush input."""
        time.sleep(self.retry_delay_s)
        try:
            self._port.clearPort()
        except _LINK_ERRORS as exc:
            raise DeviceDisconnected(self.port, f"device disconnected ({exc})") from None

    def _instruction_corrupted(self, error: int) -> bool:
        if self.protocol == 1:
            return error == 0x10                         # only the checksum bit
        return (error & 0x7F) == 3 and not error & 0x80  # CRC error, no alert

    def _servo_error(self, what: str, error: int) -> ServoError:
        if self.protocol == 1:
            names = decode_servo_error(error)
        else:
            names = []
            number = error & 0x7F
            if number:
                names.append(P2_ERROR_NUMBERS.get(number, f"error {number}"))
            if error & 0x80:
                hw = self._read_hw_error()
                bits = [n for b, n in P2_HW_ERROR_BITS.items() if hw is not None and hw & (1 << b)]
                names.extend(bits or ["hardware alert"])
        text = ", ".join(names) or f"error byte {error:#04x}"
        return ServoError(self.port, f"{what}: servo ID {self.dxl_id} reports {text} "
                                     f"(error byte {error:#04x})", error=error, names=names)

    def _read_hw_error(self) -> int | None:
        """P2 Hardware Error Status (70): read once, ignoring the (alert) error byte."""
        addr, _ = self.regs["hw_error"]
        try:
            value, result, _err = self._ph.read1ByteTxRx(self._port, self.dxl_id, addr)
        except _LINK_ERRORS:
            self._port.is_using = False
            return None
        return value if result == COMM_SUCCESS else None

    def read_register(self, name_or_addr, size: int | None = None) -> int:
        """Read a register by name (``"present"``) or (address, size)."""
        addr, size = self._reg(name_or_addr, size)
        fn = {1: self._ph.read1ByteTxRx, 2: self._ph.read2ByteTxRx, 4: self._ph.read4ByteTxRx}[size]
        return int(self._call(f"read {addr}", fn, addr))

    def write_register(self, name_or_addr, value: int, size: int | None = None) -> None:
        addr, size = self._reg(name_or_addr, size)
        fn = {1: self._ph.write1ByteTxRx, 2: self._ph.write2ByteTxRx,
              4: self._ph.write4ByteTxRx}[size]
        self._call(f"write {addr}", fn, addr, int(value) & ((1 << (8 * size)) - 1))

    def _reg(self, name_or_addr, size):
        if isinstance(name_or_addr, str):
            return self.regs[name_or_addr]
        if size not in (1, 2, 4):
            raise UsageError(f"register size must be 1, 2 or 4, not {size!r}")
        return int(name_or_addr), size

    # ------------------------------------------------------------------ API
    def ping(self) -> int:
        """Model number (P1: PING then READ 0..1; P2: from the ping status); WrongDevice
        unless an MX-28 (29 in Protocol 1.0, 30 in Protocol 2.0)."""
        model = int(self._call("ping", self._ph.ping))
        self.model_number = model
        expected = MX28_MODEL[self.protocol]
        if model != expected:
            raise WrongDevice(self.port, f"ID {self.dxl_id} has model number {model}, expected "
                                         f"{expected} (MX-28, Protocol {self.protocol}.0)")
        return model

    def torque(self, on: bool) -> None:
        self.write_register("torque", 1 if on else 0)

    def set_speed_rpm(self, rpm: float) -> None:
        """Moving speed (P1, 0.114 rpm/unit) / profile velocity (P2, 0.229 rpm/unit).

        ``rpm=0`` writes 0, which the MX-28 reads as *no speed limit* (about 55 rpm).
        """
        rpm = float(rpm)
        unit = RPM_PER_UNIT[self.protocol]
        units = int(round(rpm / unit))
        if rpm > 0:
            units = max(units, 1)
        if rpm < 0 or units > _SPEED_MAX_UNITS[self.protocol]:
            raise UsageError(f"servo speed {rpm:g} rpm is outside 0..{_SPEED_MAX_UNITS[self.protocol] * unit:.1f}")
        self.write_register("speed", units)

    def set_goal(self, position: int) -> None:
        position = int(position)
        if not 0 <= position < POSITIONS_PER_TURN:
            raise UsageError(f"goal position {position} is outside 0..{POSITIONS_PER_TURN - 1}")
        self.write_register("goal", position)

    def present_position(self) -> int:
        value = self.read_register("present")
        if self.protocol == 2 and value >= 1 << 31:
            value -= 1 << 32                          # signed 32 bits in P2
        return value

    def present_angle_deg(self) -> float:
        return position_to_deg(self.present_position())

    def is_moving(self) -> bool:
        return bool(self.read_register("moving"))

    def move_to(self, position: int, timeout_s: float = 3.0, tolerance: int = 2,
                stall_s: float = 0.5, poll_s: float = 0.005) -> int:
        """Set the goal and wait until the position is within ``tolerance`` and the moving
        flag is 0.

        Returns the settled present position. Raises :class:`ServoStalled` when the distance to the
        goal has not shrunk for ``stall_s`` (blocked head, torque off) or the goal is not
        reached within ``timeout_s``.
        """
        self.set_goal(position)
        t0 = time.monotonic()
        best = None
        t_best = t0
        while True:
            pos = self.present_position()
            dist = abs(pos - position)
            now = time.monotonic()
            if dist <= tolerance:
                # Close enough: done once the servo says it stopped (its moving flag), so
                # the returned position is where the head settled, not a pass-by sample.
                if not self.is_moving():
                    return self.present_position()
                t_best = now                       # settling inside the band is progress
            elif best is None or dist < best:
                best, t_best = dist, now
            if now - t_best > stall_s:
                raise ServoStalled(self.port, f"servo ID {self.dxl_id} stalled at position "
                                              f"{pos} (goal {position}): no progress for "
                                              f"{stall_s:g} s", position=pos, goal=position)
            if now - t0 > timeout_s:
                raise ServoStalled(self.port, f"servo ID {self.dxl_id} stalled or too slow: did not reach {position} "
                                              f"within {timeout_s:g} s (at {pos})",
                                   position=pos, goal=position)
            time.sleep(poll_s)
