"""Scanner device drivers (thesis 3.2.1): the real wire protocols over serial ports.

* :class:`HokuyoLRF`: Hokuyo UTM-30LX laser range finder, SCIP 2.0 over pyserial;
* :class:`DynamixelServo`: Dynamixel MX-28 servo, Protocol 1.0 / 2.0 through dynamixel-sdk;
* :mod:`.errors`: the device errors (all :class:`~quake_addon.errors.QuakeError`).

The emulators in :mod:`quake_addon.scanner.emulators` speak the same protocols on
pseudo-terminals, so these drivers run unchanged against them. See
``docs/devices_protocols.md``.
"""
from .errors import (ChecksumError, DeviceDisconnected, DeviceError, DeviceTimeout,
                     LaserFault, ProtocolError, ServoError, ServoStalled, WrongDevice)
from .hokuyo_scip import HokuyoLRF, Scan, decode_chars, encode_chars, scip_sum
from .dynamixel_servo import DynamixelServo, deg_to_position, position_to_deg

__all__ = [
    "HokuyoLRF", "Scan", "decode_chars", "encode_chars", "scip_sum",
    "DynamixelServo", "deg_to_position", "position_to_deg",
    "DeviceError", "DeviceTimeout", "DeviceDisconnected", "ProtocolError", "ChecksumError",
    "LaserFault", "ServoError", "ServoStalled", "WrongDevice",
]
