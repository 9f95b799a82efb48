"""Hokuyo UTM-30LX emulator speaking SCIP 2.0 (and the SCIP 1.1 switch) on a pseudo-terminal.

Commands (SCIP 2.0 specification C-42-03320B, ``shared/docs/devices.md``):

* ``QT`` laser off / stop a stream, ``RS`` reset (laser off, timer restarts at 0), ``BM``
  laser on (``00``; ``02`` already on; ``01`` with ``LRFFaults.laser_fault``);
* ``TM0``/``TM1``/``TM2`` time-adjust mode (``TM1`` -> 4-character ms time); while in the
  mode every other command answers ``0E`` (which is how urg_c recognises the mode);
* ``VV``, ``PP``, ``II`` with UTM-30LX values (DMIN 23, DMAX 60000, ARES 1440, AMIN 0,
  AMAX 1080, AFRT 540, SCAN 2400);
* ``GD``/``GS``/``GE`` one scan, ``MD``/``MS``/``ME`` continuous scans (one every 25 ms times
  interval + 1, echo with the remaining count, status ``99``; the laser switches on by
  itself and off after the last scan); status ``10`` for G* while the laser is off;
  parameter errors ``01``..``07``, ``0C`` (missing parameters); ``0E`` unknown commands;
* ``scip_version=1``: every command is answered the SCIP 1.1 way (echo, a one-character
  ``E`` status) until ``SCIP2.0`` is received.

Scans come from ``scan_source(timestamp_ms) -> (ranges_mm (1081,), intensity (1081,))``,
default :func:`round_room_scan`. With ``realtime=True`` (default) scans complete on a 25 ms
clock (``time_origin + k * 0.025``): a G* request is answered when the next scan completes,
like the real sensor; ``realtime=False`` answers at once (for throughput tests).
A cluster reports the smallest valid distance of its steps (errors only if all are errors)
and that step's intensity.

Faults (:class:`LRFFaults`): corrupted data characters (the line sum then fails), a
disconnect in the middle of a scan, a laser fault on BM, a hardware fault status after N
scans. Every random choice comes from ``seed``: runs are deterministic.
"""
from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from quake_addon.scanner.devices.hokuyo_scip import (DATA_LINE_MAX, encode_array,
                                                     encode_chars, scip_sum, split_payload)
from .pty_device import PtyDevice

__all__ = ["HokuyoEmulator", "LRFFaults", "round_room_scan", "UTM30LX_PARAMETERS",
           "UTM30LX_VERSION"]

STEPS = 1081

UTM30LX_VERSION = {
    "VEND": "Hokuyo Automatic Co.,Ltd.",
    "PROD": "SOKUIKI Sensor TOP-URG UTM-30LX",
    "FIRM": "1.1.3(18/Aug./2010)",
    "PROT": "SCIP 2.0",
    "SERI": "H0912345",
}

# DMAX: the UTM-30LX specification guarantees 30 m, but the sensor reports DMAX 60000 in PP (urg_c,
# urg_node logs); ranges beyond 30 m are unreliable, not impossible.
UTM30LX_PARAMETERS = {
    "MODL": "UTM-30LX",
    "DMIN": 23,
    "DMAX": 60000,
    "ARES": 1440,
    "AMIN": 0,
    "AMAX": 1080,
    "AFRT": 540,
    "SCAN": 2400,
}


@dataclass
class LRFFaults:
    """Faults of the emulated LRF.

    corrupt_reply_every: every N-th scan reply (G* or M* scan) has one data character changed
        (its line's sum then fails); 0 = never.
    corrupt_probability: each scan reply is corrupted with this probability (seeded).
    disconnect_after_scans: after N scans, the next scan is cut off halfway and the pty master
        closed (an unplugged cable mid-scan).
    laser_fault: BM answers ``01`` (laser malfunction); M* answers ``hardware_fault_code``.
    hardware_fault_after_scans: after N scans every scan request answers
        ``hardware_fault_code`` (50..97); a running stream sends it once and stops.
    """
    corrupt_reply_every: int = 0
    corrupt_probability: float = 0.0
    disconnect_after_scans: int | None = None
    laser_fault: bool = False
    hardware_fault_after_scans: int | None = None
    hardware_fault_code: int = 52
    seed: int = 0


def round_room_scan(timestamp_ms: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic round room seen by a vertical scan plane on the rotation axis.

    Cylinder wall 3.0 m from the axis, ceiling 1.5 m above and floor 1.2 m below the optical
    centre (head frame: alpha = 0 up, beam (sin a, 0, cos a)); the wall has a faint
    step-periodic texture so neighbouring values differ. Intensity falls off as 1/r within
    [0, 2^15]. Independent of time (the room is round, so the head angle does not matter).
    """
    s = np.arange(STEPS)
    a = (s - 540) * (2.0 * math.pi / 1440.0)
    h = np.abs(np.sin(a))
    v = np.cos(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.where(h > 1e-9, 3000.0 / h, np.inf)
        t_ceil = np.where(v > 1e-9, 1500.0 / v, np.inf)
        t_floor = np.where(v < -1e-9, 1200.0 / -v, np.inf)
    r = np.minimum(np.minimum(t_wall, t_ceil), t_floor)
    r = r + ((s * 7) % 13) - 6
    ranges = np.clip(np.round(r), 23, 30000).astype(np.int64)
    intensity = np.clip(np.round(2.0e7 / ranges), 0, 1 << 15).astype(np.int64)
    return ranges, intensity


class HokuyoEmulator(PtyDevice):
    """A UTM-30LX on a pty: ``with HokuyoEmulator() as lrf: HokuyoLRF(lrf.port)``.

    ``time_origin`` is the ``clock()`` value at sensor time 0; :meth:`clock_at` maps a scan
    timestamp to that clock, so a ``scan_source`` can ask another emulator (the servo) where
    the head was when the scan was taken.
    """

    def __init__(self, scan_source: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                 faults: LRFFaults | None = None, scip_version: int = 2,
                 clock: Callable[[], float] = time.monotonic, realtime: bool = True,
                 scan_period_s: float = 0.025, parameters: dict | None = None):
        super().__init__(name="hokuyo-emulator")
        self.scan_source = scan_source or round_room_scan
        self.faults = faults or LRFFaults()
        self.scip2 = scip_version >= 2
        self.clock = clock
        self.realtime = realtime
        self.scan_period_s = float(scan_period_s)
        self.parameters = dict(UTM30LX_PARAMETERS, **(parameters or {}))
        self.version = dict(UTM30LX_VERSION)
        self.time_origin = clock()
        self.laser_on = False
        self.tm_mode = False
        self.scans_sent = 0          # scans that went out (G* and M*), for the fault counters
        self.scan_replies = 0        # scan replies built (corruption counter)
        self.corrupted = 0
        self.commands: list[bytes] = []   # every command line received, for tests
        self.last_scan: tuple[int, np.ndarray, np.ndarray] | None = None
        self._rng = random.Random(self.faults.seed)
        self._inbuf = bytearray()
        self._stream: dict | None = None
        self._dead = False

    # ------------------------------------------------------------------ time
    def now_ms(self) -> int:
        """Sensor time now (24-bit ms counter)."""
        return int((self.clock() - self.time_origin) * 1000.0) & 0xFFFFFF

    def clock_at(self, timestamp_ms: int) -> float:
        """``clock()`` value of a scan timestamp (no 24-bit unwrapping: < 4.6 h runs)."""
        return self.time_origin + timestamp_ms / 1000.0

    def _next_tick(self, after: float) -> int:
        """Index k of the first scan completing at or after clock value ``after``."""
        return max(1, math.ceil((after - self.time_origin) / self.scan_period_s - 1e-9))

    def _schedule_tick(self, k: int, cb: Callable[[int], None]) -> None:
        due_clock = self.time_origin + k * self.scan_period_s
        delay = max(0.0, due_clock - self.clock())
        self.call_at(time.monotonic() + delay, lambda: cb(k))

    # ------------------------------------------------------------------ input
    def on_data(self, data: bytes) -> None:
        if self._dead:
            return
        self._inbuf += data
        while True:
            cut = [i for i in (self._inbuf.find(b"\n"), self._inbuf.find(b"\r")) if i >= 0]
            if not cut:
                if len(self._inbuf) > 4096:
                    self._inbuf.clear()
                return
            i = min(cut)
            line = bytes(self._inbuf[:i])
            del self._inbuf[:i + 1]
            if line:
                self.commands.append(line)
                self._command(line)
                if self._dead:
                    return

    # ------------------------------------------------------------------ replies
    def _reply(self, echo: bytes, status: str, body: bytes = b"") -> None:
        st = status.encode("ascii")
        self.send(echo + b"\n" + st + scip_sum(st) + b"\n" + body + b"\n")

    @staticmethod
    def _info_lines(items: dict) -> bytes:
        out = bytearray()
        for key, value in items.items():
            kv = f"{key}:{value}".encode("latin-1")
            out += kv + b";" + scip_sum(kv) + b"\n"
        return bytes(out)

    def _command(self, line: bytes) -> None:
        if not self.scip2:
            if line == b"SCIP2.0":
                self.scip2 = True
                self.send(b"SCIP2.0\n0\n\n")
            else:
                # SCIP 1.1 answer to a command it does not know: echo, status "E".
                self.send(line + b"\nE\n\n")
            return
        cmd, _, _tag = line.partition(b";")
        name, params = cmd[:2], cmd[2:]
        if self.tm_mode and name != b"TM":
            self._reply(line, "0E")
            return
        if name == b"QT" and not params:
            self._stream = None
            self.laser_on = False
            self._reply(line, "00")
        elif name == b"RS" and not params:
            self._stream = None
            self.laser_on = False
            self.tm_mode = False
            self.time_origin = self.clock()
            self._reply(line, "00")
        elif name == b"BM" and not params:
            if self.faults.laser_fault:
                self._reply(line, "01")
            elif self.laser_on:
                self._reply(line, "02")
            else:
                self.laser_on = True
                self._reply(line, "00")
        elif name == b"TM":
            self._tm(line, params)
        elif name in (b"VV", b"PP", b"II") and not params:
            self._reply(line, "00", self._info_lines(self._info(name)))
        elif name in (b"GD", b"GS", b"GE"):
            self._single(line, name, params)
        elif name in (b"MD", b"MS", b"ME"):
            self._continuous(line, name, params)
        else:
            self._reply(line, "0E")

    def _info(self, name: bytes) -> dict:
        if name == b"VV":
            return self.version
        if name == b"PP":
            return self.parameters
        return {
            "MODL": f"{self.parameters['MODL']}(Hokuyo Automatic Co.,Ltd.)",
            "LASR": "ON" if self.laser_on else "OFF",
            "SCSP": f"{self.parameters['SCAN']}[rpm]",
            "MESM": "Measuring by Normal Mode",
            "SBPS": "USB only",
            "TIME": f"{self.now_ms():06X}",
            "STAT": "Stable 000 no error.",
        }

    def _tm(self, line: bytes, params: bytes) -> None:
        if params == b"0":
            if self.tm_mode:
                self._reply(line, "02")
            else:
                self.tm_mode = True
                self._reply(line, "00")
        elif params == b"1":
            if not self.tm_mode:
                self._reply(line, "04")
            else:
                t = encode_chars(self.now_ms(), 4)
                self._reply(line, "00", t + scip_sum(t) + b"\n")
        elif params == b"2":
            if not self.tm_mode:
                self._reply(line, "03")
            else:
                self.tm_mode = False
                self._reply(line, "00")
        elif not params:
            self._reply(line, "0C")
        else:
            self._reply(line, "01")

    def _parse_range(self, params: bytes, n_extra: int) -> tuple[str | None, tuple]:
        """Validate ``ssssEEEEcc`` (+ interval 1 + count 2 for M*); (status, values)."""
        need = 10 + n_extra
        if len(params) < need:
            return "0C", ()
        if len(params) > need:
            return "0F", ()
        fields = [params[0:4], params[4:8], params[8:10]]
        if n_extra:
            fields += [params[10:11], params[11:13]]
        codes = ["01", "02", "03", "06", "07"]
        for f, code in zip(fields, codes):
            if not f.isdigit():
                return code, ()
        values = tuple(int(f) for f in fields)
        start, end = values[0], values[1]
        if end > int(self.parameters["AMAX"]) or start < int(self.parameters["AMIN"]):
            return "04", ()
        if end < start:
            return "05", ()
        return None, values

    def _hardware_fault(self) -> bool:
        n = self.faults.hardware_fault_after_scans
        return n is not None and self.scans_sent >= n

    def _single(self, line: bytes, name: bytes, params: bytes) -> None:
        err, values = self._parse_range(params, 0)
        if err:
            self._reply(line, err)
            return
        if not self.laser_on:
            self._reply(line, "10")
            return
        if self._hardware_fault():
            self._reply(line, f"{self.faults.hardware_fault_code:02d}")
            return
        start, end, cluster = values
        spec = dict(letter=name[1:2], start=start, end=end, cluster=max(cluster, 1))
        if not self.realtime:
            # at once, but like the sensor never two scans with one timestamp
            last = self.last_scan[0] if self.last_scan is not None else -1
            self._send_scan(line, b"00", spec, max(self.now_ms(), last + 1) & 0xFFFFFF)
            return
        k = self._next_tick(self.clock())
        self._schedule_tick(k, lambda kk: self._send_scan(
            line, b"00", spec, int(round(kk * self.scan_period_s * 1000.0)) & 0xFFFFFF))

    def _continuous(self, line: bytes, name: bytes, params: bytes) -> None:
        err, values = self._parse_range(params, 3)
        if err:
            self._reply(line, err)
            return
        if self.faults.laser_fault or self._hardware_fault():
            self._reply(line, f"{self.faults.hardware_fault_code:02d}")
            return
        start, end, cluster, interval, count = values
        cmd, _, tag = line.partition(b";")
        stream = dict(letter=name[1:2], start=start, end=end, cluster=max(cluster, 1),
                      interval=interval, remaining=count if count else None,
                      prefix=cmd[:13], tag=(b";" + tag) if b";" in line else b"")
        self._stream = stream
        self.laser_on = True          # M* switches the laser on by itself
        self._reply(line, "00")
        k = self._next_tick(self.clock())
        self._schedule_tick(k, lambda kk: self._stream_tick(stream, kk))

    def _stream_tick(self, stream: dict, k: int) -> None:
        if self._stream is not stream or self._dead:
            return                                   # stopped by QT/RS or superseded
        period = stream["interval"] + 1
        if self.pending_output() > 256 * 1024:
            # The driver is not reading: the real sensor would lose these scans too.
            self._schedule_tick(k + period, lambda kk: self._stream_tick(stream, kk))
            return
        if self._hardware_fault():
            echo = stream["prefix"] + b"%02d" % (stream["remaining"] or 0) + stream["tag"]
            self._reply(echo, f"{self.faults.hardware_fault_code:02d}")
            self._stream = None
            self.laser_on = False
            return
        if stream["remaining"] is not None:
            stream["remaining"] -= 1
            remaining = stream["remaining"]
        else:
            remaining = 0
        echo = stream["prefix"] + b"%02d" % remaining + stream["tag"]
        ts = int(round(k * self.scan_period_s * 1000.0)) & 0xFFFFFF
        self._send_scan(echo, b"99", stream, ts)
        if self._dead:
            return
        if stream["remaining"] is not None and stream["remaining"] <= 0:
            self._stream = None
            self.laser_on = False                # off after the last requested scan
            return
        self._schedule_tick(k + period, lambda kk: self._stream_tick(stream, kk))

    # ------------------------------------------------------------------ scan encoding
    def _values(self, spec: dict, timestamp_ms: int) -> tuple[np.ndarray, np.ndarray]:
        ranges, intensity = self.scan_source(timestamp_ms)
        ranges = np.asarray(ranges, dtype=np.int64).ravel()
        intensity = np.asarray(intensity, dtype=np.int64).ravel()
        if ranges.shape != (STEPS,) or intensity.shape != (STEPS,):
            raise ValueError("scan_source must return two arrays of 1081 values")
        self.last_scan = (timestamp_ms, ranges.copy(), intensity.copy())
        r = ranges[spec["start"]:spec["end"] + 1]
        i = intensity[spec["start"]:spec["end"] + 1]
        c = spec["cluster"]
        if c > 1:
            n = -(-len(r) // c)
            pad = n * c - len(r)
            dmin = int(self.parameters["DMIN"])
            rp = np.concatenate([r, np.full(pad, -1)]).reshape(n, c)
            ip = np.concatenate([i, np.zeros(pad, dtype=np.int64)]).reshape(n, c)
            big = 1 << 40
            # Smallest valid distance of the cluster; error codes only when all are errors.
            key = np.where(rp >= dmin, rp, big + np.where(rp >= 0, rp, big))
            j = np.argmin(key, axis=1)
            r = rp[np.arange(n), j]
            i = ip[np.arange(n), j]
        return r, i

    def _send_scan(self, echo: bytes, status: bytes, spec: dict, timestamp_ms: int) -> None:
        if self._dead:
            return
        letter = spec["letter"]
        r, i = self._values(spec, timestamp_ms)
        if letter == b"S":
            payload = encode_array(np.clip(r, 0, 4095), 2)   # 12 bits on the wire
        elif letter == b"D":
            payload = encode_array(np.clip(r, 0, (1 << 18) - 1), 3)
        else:
            both = np.stack([np.clip(r, 0, (1 << 18) - 1), np.clip(i, 0, (1 << 18) - 1)], axis=1)
            payload = encode_array(both, 3)
        block = bytearray(split_payload(payload))
        self.scan_replies += 1
        f = self.faults
        corrupt = (f.corrupt_reply_every and self.scan_replies % f.corrupt_reply_every == 0)
        if f.corrupt_probability and self._rng.random() < f.corrupt_probability:
            corrupt = True
        if corrupt and payload:
            # Change one data character (never a sum): its line's sum no longer matches.
            idx = self._rng.randrange(len(payload))
            pos = (idx // DATA_LINE_MAX) * (DATA_LINE_MAX + 2) + idx % DATA_LINE_MAX
            block[pos] = ((block[pos] - 0x30 + self._rng.randrange(1, 64)) % 64) + 0x30
            self.corrupted += 1
        t = encode_chars(timestamp_ms & 0xFFFFFF, 4)
        msg = (echo + b"\n" + status + scip_sum(status) + b"\n" + t + scip_sum(t) + b"\n"
               + bytes(block) + b"\n")
        n = f.disconnect_after_scans
        if n is not None and self.scans_sent >= n:
            # Unplugged mid-scan: half the reply goes out, then the cable is gone.
            self._dead = True
            self._stream = None
            self.send(msg[:len(msg) // 2])
            self._flush_out()
            self.call_at(time.monotonic() + 0.02, self.disconnect)
            return
        self.scans_sent += 1
        self.send(msg)
