"""Device emulators on pseudo-terminals (thesis 3.2.1 hardware, no hardware needed).

Each emulator opens a pty pair and answers on the master with the device's real wire
protocol; the real drivers in :mod:`quake_addon.scanner.devices` open ``emulator.port``
exactly as they open ``/dev/ttyACM0``:

* :class:`HokuyoEmulator` (+ :class:`LRFFaults`): Hokuyo UTM-30LX, SCIP 2.0 / 1.1;
* :class:`DynamixelEmulator` (+ :class:`ServoFaults`): Dynamixel MX-28, Protocol 1.0 / 2.0;
* :class:`PtyDevice`: the shared pty plumbing.
"""
from .pty_device import PtyDevice
from .hokuyo_emulator import HokuyoEmulator, LRFFaults, round_room_scan
from .dynamixel_emulator import DynamixelEmulator, ServoFaults

__all__ = ["PtyDevice", "HokuyoEmulator", "LRFFaults", "round_room_scan",
           "DynamixelEmulator", "ServoFaults"]
