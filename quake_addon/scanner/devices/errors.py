"""Device errors of the scanner drivers (Hokuyo SCIP 2.0 LRF, Dynamixel MX-28 servo).

Every error is a :class:`~quake_addon.errors.QuakeError`, so the command line prints it on
one line; the message starts with the serial port (``/dev/ttyACM0: ...``) so a user knows
which cable to check.

Hierarchy::

    DeviceError                  anything that went wrong talking to a device
    +-- DeviceTimeout            no (complete) answer within the timeout
    +-- DeviceDisconnected       the port vanished (unplugged cable, EOF, EIO) or cannot be opened
    +-- ProtocolError            the device answered something the protocol does not allow
    |   +-- ChecksumError        a line sum (SCIP) / checksum or CRC (Dynamixel) failed
    +-- LaserFault               the LRF reports a laser or hardware fault (BM 01, status 50..97)
    +-- ServoError               the servo's status packet carries hardware/instruction error bits
    +-- ServoStalled             the servo stopped making progress towards its goal
    +-- WrongDevice              the device answered but is not the expected model
"""
from __future__ import annotations

from quake_addon.errors import QuakeError


class DeviceError(QuakeError):
    """A device on ``port`` failed; ``str(error)`` is ``"<port>: <reason>"``."""

    def __init__(self, port: str | None, message: str):
        self.port = port
        super().__init__(message, path=port)


class DeviceTimeout(DeviceError):
    """No complete answer arrived within the timeout (after the retries)."""


class DeviceDisconnected(DeviceError):
    """The serial port is gone (EOF/EIO on read or write) or could not be opened."""


class ProtocolError(DeviceError):
    """The device's answer breaks the protocol (bad echo, bad framing, an error status)."""

    def __init__(self, port: str | None, message: str, status: str | None = None):
        self.status = status
        super().__init__(port, message)


class ChecksumError(ProtocolError):
    """A SCIP line sum, a Dynamixel P1 checksum or a P2 CRC did not match (after retries)."""


class LaserFault(DeviceError):
    """The LRF reports a fault: BM status 01 (laser malfunction) or a hardware status 50..97.

    ``code`` is the SCIP status (an int, e.g. 1 or 52).
    """

    def __init__(self, port: str | None, message: str, code: int | None = None):
        self.code = code
        super().__init__(port, message)


# Protocol 1.0 status error bits (ROBOTIS e-manual, "Status Packet"); Protocol 2.0 reuses
# the hardware-alert names for its Hardware Error Status register (see dynamixel_servo).
SERVO_ERROR_BITS = {
    0: "voltage",
    1: "angle limit",
    2: "overheat",
    3: "range",
    4: "checksum",
    5: "overload",
    6: "instruction",
}


def decode_servo_error(error: int) -> list[str]:
    """Names of the Protocol 1.0 error bits set in ``error`` (LSB first)."""
    return [name for bit, name in SERVO_ERROR_BITS.items() if error & (1 << bit)]


class ServoError(DeviceError):
    """The servo's status packet reports errors; ``names`` lists them (e.g. ``['overload']``).

    ``error`` is the raw status error byte.
    """

    def __init__(self, port: str | None, message: str, error: int = 0,
                 names: list[str] | None = None):
        self.error = error
        self.names = list(names or [])
        super().__init__(port, message)


class ServoStalled(DeviceError):
    """The servo made no progress towards its goal (stalled, blocked, torque off) or timed out."""

    def __init__(self, port: str | None, message: str, position: int | None = None,
                 goal: int | None = None):
        self.position = position
        self.goal = goal
        super().__init__(port, message)


class WrongDevice(DeviceError):
    """The device answered but its model check failed (e.g. not an MX-28)."""
