"""Hokuyo UTM-30LX laser range finder driver: SCIP 2.0 over a (USB CDC) serial port.

Protocol references: Hokuyo "Communication Protocol Specification for SCIP2.0"
(C-42-03320B), the open-source urg_c library (``urg_sensor.c``: connect sequence, echo and
sum checks) and ``shared/docs/devices.md`` (wire facts collected for this project).

Wire format, in short:

* request: ``CMD params [;tag] LF``;
* reply: the request echoed byte for byte, LF; a status line ``SS`` + sum + LF; data lines,
  each with its own sum character; an empty line (every reply ends with LF LF);
* sum character: ``(sum(line bytes) & 0x3F) + 0x30`` over the line without its LF (VV/PP/II
  ``KEY:VALUE;s`` lines: over ``KEY:VALUE``; some firmware include the ``;``, both accepted);
* values: 6-bit groups, most significant first, each + 0x30 (2, 3 or 4 characters);
* scan data: the payload is cut into lines of at most 64 characters (+ sum); a step's
  characters may straddle a line break, so the payload is re-joined before decoding.

Fault behaviour and retry policy (see also ``docs/devices_protocols.md``):

* every line is checked (echo byte for byte, status sum, each data line's sum); a bad line
  raises :class:`ChecksumError`, a bad echo or framing a :class:`ProtocolError`;
* a request whose reply fails a check or times out is retried up to ``retries`` times after
  flushing the input (and sending ``QT`` first when a stream might still be running);
* every G* request carries its own string tag (``;qNNNNNN``); a reply with another tag (late, or
  a duplicate of an earlier reply) is skipped, and so is a scan whose timestamp does not advance
  past the previous scan's (:attr:`stale_replies`): a scan is never taken for a later request;
* status ``10`` (laser off) on a G* request: the driver sends ``BM`` and retries once;
* statuses 21..49 (the sensor pauses to verify an error) are retried on G* and skipped in an M*
  stream, as is ``98`` (resumed after confirming normal laser operation): information, not faults;
* ``BM`` status ``01`` and any status 50..97 raise :class:`LaserFault` (``code`` = status);
  ``0E`` (unknown command), ``0C``/``0F`` (missing parameters) and other errors raise
  :class:`ProtocolError` with the status;
* EOF / EIO / pyserial ``SerialException`` raise :class:`DeviceDisconnected` naming the port;
* every read is bounded by ``timeout_s`` (:class:`DeviceTimeout`), so nothing hangs.
"""
from __future__ import annotations

import math
import termios
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import serial

from .errors import (ChecksumError, DeviceDisconnected, DeviceError, DeviceTimeout,
                     LaserFault, ProtocolError)

__all__ = [
    "HokuyoLRF", "Scan", "scip_sum", "encode_chars", "decode_chars", "encode_array",
    "decode_array", "split_payload", "join_payload", "DATA_LINE_MAX", "STATUS_MEANINGS",
]

#: Maximum number of data characters per line (the sum character and LF come on top).
DATA_LINE_MAX = 64

#: Longest line the driver accepts before declaring the stream garbage (64 + sum + slack).
_MAX_LINE = 512
#: Most lines one reply may have (full ME scan: 102 data lines + timestamp).
_MAX_REPLY_LINES = 4096

# Errors the driver cannot ignore (pyserial raises SerialException for EOF and for EIO,
# termios.error from tcflush on a hung-up tty, OSError from ioctl(TIOCINQ)).
_LINK_ERRORS = (serial.SerialException, OSError, termios.error)

#: Status meanings of the SCIP 2.0 specification (C-42-03320B, "Status" of each command) for the
#: codes every command shares; "0E" is the spec's "undefined command 2".
STATUS_MEANINGS = {
    "0A": "unable to create transmission data or reply command internally",
    "0B": "buffer shortage, or a command repeated that is already being processed",
    "0C": "missing or malformed parameters (insufficient parameters 1)",
    "0D": "undefined command 1",
    "0E": "undefined command 2 (unknown command)",
    "0F": "missing or malformed parameters (insufficient parameters 2)",
    "0G": "string tag longer than 16 characters",
    "0H": "string tag with invalid characters",
    "0I": "sensor is in firmware update mode",
    "01": "start step is not numeric",
    "02": "end step is not numeric",
    "03": "cluster count is not numeric",
    "04": "end step out of range",
    "05": "end step smaller than start step",
    "06": "scan interval is not numeric",
    "07": "number of scans is not numeric",
    "10": "laser is off",
}

#: M* streams: statuses 21..49 mean the sensor paused its output to verify an error, 98 that it
#: resumed after confirming normal laser operation; neither is a failure (SCIP 2.0 spec, MD/MS).
STREAM_PAUSE = range(21, 50)
STREAM_RESUMED = "98"


def _paused(status: str) -> bool:
    return status.isdigit() and int(status) in STREAM_PAUSE


def _timestamp_advanced(now_ms: int, before_ms: int) -> bool:
    """The 24-bit sensor timer moved forward (a wrap, every 4.66 h, counts as forward)."""
    return 0 < (now_ms - before_ms) % (1 << 24) < (1 << 23)


# --------------------------------------------------------------------------- encodings

def scip_sum(line):
    """SCIP sum character of ``line`` (without its LF): ``(sum & 0x3F) + 0x30``.

    Returns the same type it is given: ``scip_sum(b"00") == b"P"``, ``scip_sum("00") == "P"``.
    """
    if isinstance(line, str):
        return chr((sum(line.encode("latin-1")) & 0x3F) + 0x30)
    return bytes(((sum(line) & 0x3F) + 0x30,))


def _sum_ok(line: bytes) -> bool:
    """True when the last character of ``line`` is the sum of the characters before it."""
    return len(line) >= 1 and line[-1] == (sum(line[:-1]) & 0x3F) + 0x30


def encode_chars(value: int, n: int) -> bytes:
    """Encode ``value`` in ``n`` SCIP characters (6 bits each, most significant first).

    ``encode_chars(1234, 2) == b"CB"``, ``encode_chars(5432, 3) == b"1Dh"``.
    """
    value = int(value)
    if value < 0 or value >= 1 << (6 * n):
        raise ValueError(f"{value} does not fit in {n} SCIP characters")
    return bytes(((value >> (6 * (n - 1 - i))) & 0x3F) + 0x30 for i in range(n))


def decode_chars(chars) -> int:
    """Decode SCIP characters: ``v = (v << 6) | (c - 0x30)``. Accepts bytes or str."""
    if isinstance(chars, str):
        chars = chars.encode("latin-1")
    value = 0
    for c in chars:
        if not 0x30 <= c <= 0x6F:
            raise ValueError(f"{bytes(chars)!r} is not SCIP-encoded (character {c:#x})")
        value = (value << 6) | (c - 0x30)
    return value


def encode_array(values, n: int) -> bytes:
    """Encode every value of ``values`` in ``n`` characters and concatenate (vectorised)."""
    v = np.asarray(values, dtype=np.int64).ravel()
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * n)):
        raise ValueError(f"values outside 0..{(1 << (6 * n)) - 1} cannot take {n} SCIP characters")
    shifts = 6 * np.arange(n - 1, -1, -1)
    chars = ((v[:, None] >> shifts[None, :]) & 0x3F) + 0x30
    return chars.astype(np.uint8).tobytes()


def decode_array(payload: bytes, n: int) -> np.ndarray:
    """Decode a payload of ``n``-character values into an int64 array."""
    a = np.frombuffer(payload, dtype=np.uint8).astype(np.int64) - 0x30
    if a.size % n:
        raise ValueError(f"payload of {a.size} characters is not a multiple of {n}")
    if a.size and (a.min() < 0 or a.max() > 0x3F):
        raise ValueError("payload holds characters outside the SCIP range 0x30..0x6F")
    a = a.reshape(-1, n)
    out = np.zeros(a.shape[0], dtype=np.int64)
    for i in range(n):
        out = (out << 6) | a[:, i]
    return out


def split_payload(payload: bytes, width: int = DATA_LINE_MAX) -> bytes:
    """Cut ``payload`` into lines of at most ``width`` characters, each + sum + LF."""
    out = bytearray()
    for i in range(0, len(payload), width):
        chunk = payload[i:i + width]
        out += chunk
        out += scip_sum(chunk)
        out += b"\n"
    return bytes(out)


def join_payload(lines: list[bytes]) -> bytes:
    """Strip the sum character of each data line and join (no check; see the driver)."""
    return b"".join(line[:-1] for line in lines)


# --------------------------------------------------------------------------- scan

@dataclass
class Scan:
    """One scanline as read from the LRF.

    ``timestamp_ms`` is the sensor's 24-bit millisecond clock (wraps after ~4.66 h);
    ``ranges_mm`` and ``intensity`` (GE/ME only, else None) are int32 arrays with one value
    per (cluster of) step(s); values below DMIN (23) are error codes (1 no object, 2 too
    near, 3 measurement error, 4 out of range, 5 other). ``host_time_s`` is
    ``time.monotonic()`` when the reply began to arrive (to pair with servo positions).
    """
    timestamp_ms: int
    ranges_mm: np.ndarray
    intensity: np.ndarray | None
    start_step: int
    cluster: int
    host_time_s: float = 0.0
    remaining: int | None = None   # M*: the echo's remaining-scan count; G*: None

    @property
    def end_step(self) -> int:
        return self.start_step + len(self.ranges_mm) * self.cluster - 1

    def steps(self) -> np.ndarray:
        """The first step of each value (``start_step + i * cluster``)."""
        return self.start_step + self.cluster * np.arange(len(self.ranges_mm))

    def angles_rad(self, front_step: int = 540, steps_per_turn: int = 1440) -> np.ndarray:
        """Beam angle alpha of each value (cluster centre), 0 = front (straight up on the head)."""
        centre = self.steps() + (self.cluster - 1) / 2.0
        return (centre - front_step) * (2.0 * math.pi / steps_per_turn)


@dataclass
class _Reply:
    echo: bytes
    status: str          # two characters ("00", "99", ...) or one in SCIP 1.1 ("E", "0")
    lines: list[bytes] = field(default_factory=list)   # data lines, sums still attached
    t_first: float = 0.0


class _Retryable(ProtocolError):
    """A reply that looks damaged (bad echo, bad framing): worth a retry."""


# --------------------------------------------------------------------------- driver

class HokuyoLRF:
    """SCIP 2.0 driver for the Hokuyo UTM-30LX (works with other SCIP 2.0 URGs).

    Typical use::

        with HokuyoLRF("/dev/ttyACM0") as lrf:      # opens and connects
            lrf.laser_on()
            scan = lrf.get_scan()                     # GE: ranges + intensity, 1081 steps
            for scan in lrf.stream(count=100):        # ME, 25 ms per scan
                ...

    Not thread-safe: use one driver object from one thread (a capture controller reads the
    servo on its own port, see ``docs/devices_protocols.md``).
    """

    def __init__(self, port: str, baudrate: int = 115200, timeout_s: float = 1.0,
                 retries: int = 3):
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.version: dict = {}
        self.parameters: dict = {}
        self.status: dict = {}
        self.clock_offset_s: float | None = None   # host monotonic = sensor ms / 1000 + offset
        self.retry_count = 0          # requests retried (for diagnostics)
        self.stale_replies = 0        # late replies to earlier G* requests, skipped (diagnostics)
        self._request_no = 0          # numbers the G* requests' string tags
        self.stream_errors = 0        # damaged scans skipped while streaming
        self.stream_pauses = 0        # M* statuses 21..49 / 98 seen (sensor paused / resumed)
        self.last_timestamp_ms: int | None = None   # of the last G* scan taken; None after a timer reset
        self._ser: serial.Serial | None = None
        self._buf = bytearray()
        self._streaming = False
        self._laser_on: bool | None = None

    # ------------------------------------------------------------------ open / close
    def open(self) -> None:
        """Open the serial port (does not talk to the device; see :meth:`connect`)."""
        if self._ser is not None:
            return
        try:
            # A short pyserial timeout: the driver loops with its own deadline so that no
            # read can block for longer than timeout_s, and tcsetattr is never re-run.
            self._ser = serial.Serial(self.port, self.baudrate, timeout=0.02,
                                      write_timeout=self.timeout_s, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceDisconnected(self.port, f"cannot open serial port ({exc})") from None
        self._buf.clear()
        self.last_timestamp_ms = None

    def close(self) -> None:
        """Stop a running stream (QT), then close the port. Never raises on a dead port."""
        if self._ser is None:
            return
        try:
            if self._streaming:
                self._stop_stream()
        except DeviceError:
            pass
        try:
            self._ser.close()
        except _LINK_ERRORS:
            pass
        self._ser = None
        self._streaming = False

    def __enter__(self) -> "HokuyoLRF":
        self.open()
        try:
            self.connect()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ low level I/O
    def _require_open(self) -> serial.Serial:
        if self._ser is None:
            raise DeviceError(self.port, "port is not open")
        return self._ser

    def _disconnected(self, exc: BaseException) -> DeviceDisconnected:
        # Keep the object usable for close(); the port itself is dead.
        return DeviceDisconnected(self.port, f"device disconnected ({exc})")

    def _write(self, data: bytes) -> None:
        ser = self._require_open()
        try:
            ser.write(data)
        except serial.SerialTimeoutException:
            raise DeviceTimeout(self.port, f"write of {data!r} timed out") from None
        except _LINK_ERRORS as exc:
            raise self._disconnected(exc) from None

    def _fill(self) -> None:
        """Read whatever is available (blocking at most pyserial's 20 ms timeout)."""
        ser = self._require_open()
        try:
            n = ser.in_waiting
            data = ser.read(max(1, min(n, 1 << 16)))
        except _LINK_ERRORS as exc:
            raise self._disconnected(exc) from None
        self._buf += data

    def _readline(self, deadline: float, what: str) -> bytes:
        """Next line without its LF; DeviceTimeout once ``deadline`` (monotonic) passes."""
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[:i + 1]
                # Requests may end in CR LF; replies never carry CR, but be lenient.
                return line[:-1] if line.endswith(b"\r") else line
            if len(self._buf) > _MAX_LINE:
                self._buf.clear()
                raise _Retryable(self.port, f"{what}: line longer than {_MAX_LINE} characters")
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.port, f"no complete reply to {what} within "
                                               f"{self.timeout_s:g} s")
            self._fill()

    def _drain(self, quiet_s: float = 0.03, max_s: float | None = None) -> None:
        """Discard input until the line has been quiet for ``quiet_s`` (bounded)."""
        ser = self._require_open()
        end = time.monotonic() + (self.timeout_s if max_s is None else max_s)
        last = time.monotonic()
        self._buf.clear()
        while time.monotonic() < end:
            try:
                n = ser.in_waiting
                data = ser.read(max(1, min(n, 1 << 16)))
            except _LINK_ERRORS as exc:
                raise self._disconnected(exc) from None
            now = time.monotonic()
            if data:
                last = now
            elif now - last >= quiet_s:
                break
        try:
            ser.reset_input_buffer()
        except _LINK_ERRORS as exc:
            raise self._disconnected(exc) from None

    def _read_reply(self, cmd: bytes, deadline: float, echo_prefix: int | None = None) -> _Reply:
        """Read one reply: echo, status line, data lines up to the empty line.

        The echo must equal ``cmd`` byte for byte (or, for stream scans, its first
        ``echo_prefix`` bytes must). The whole reply is consumed before any line is judged,
        so a damaged reply leaves nothing behind to confuse the next request.
        """
        what = cmd.decode("latin-1")
        echo = self._readline(deadline, what)
        t_first = time.monotonic()
        if echo_prefix is None:
            echo_ok = echo == cmd
        else:
            echo_ok = echo[:echo_prefix] == cmd[:echo_prefix] and len(echo) >= len(cmd)
        status_line = self._readline(deadline, what)
        lines: list[bytes] = []
        if status_line:
            while True:
                line = self._readline(deadline, what)
                if not line:
                    break
                lines.append(line)
                if len(lines) > _MAX_REPLY_LINES:
                    raise _Retryable(self.port, f"{what}: reply does not end")
        if not echo_ok:
            err = _Retryable(self.port, f"echo mismatch: sent {what!r}, got {echo!r}")
            err.echo = echo
            raise err
        if len(status_line) == 1:          # SCIP 1.1 status: one character, no sum
            return _Reply(echo, status_line.decode("latin-1"), lines, t_first)
        if len(status_line) != 3:
            raise _Retryable(self.port, f"{what}: bad status line {status_line!r}")
        if not _sum_ok(status_line):
            raise ChecksumError(self.port, f"{what}: status line {status_line!r} fails its sum")
        return _Reply(echo, status_line[:2].decode("latin-1"), lines, t_first)

    def _read_tagged(self, raw: bytes, deadline: float) -> _Reply:
        """The reply to the tagged request ``raw``, skipping whole replies to earlier requests
        of this driver (same command, another tag: they came late)."""
        base = raw.partition(b";")[0] + b";q"
        while True:
            try:
                return self._read_reply(raw, deadline)
            except _Retryable as exc:
                echo = getattr(exc, "echo", None)
                if echo is None or not echo.startswith(base) or echo == raw:
                    raise
                self.stale_replies += 1

    def _recover(self) -> None:
        """Flush before a retry; stop a stream that might be running (QT) first."""
        self.retry_count += 1
        if self._streaming:
            self._stop_stream()
        else:
            self._drain()
        self._buf.clear()

    def _request(self, cmd: str, retry: bool = True) -> _Reply:
        """Send ``cmd`` and read its reply, retrying damaged or missing replies."""
        raw = cmd.encode("ascii")
        attempts = (self.retries + 1) if retry else 1
        last: DeviceError | None = None
        for attempt in range(attempts):
            if attempt:
                self._recover()
            self._write(raw + b"\n")
            try:
                return self._read_reply(raw, time.monotonic() + self.timeout_s)
            except _Retryable as exc:
                # Stale stream output ("MD..." echoes) means a stream is still running.
                if getattr(exc, "echo", b"")[:1] == b"M":
                    self._streaming = True
                last = exc
            except (ChecksumError, DeviceTimeout) as exc:
                last = exc
        raise self._gave_up(last, attempts)

    def _gave_up(self, last, attempts: int) -> DeviceError:
        """The error to raise once every retry failed (a damaged reply reads as a protocol error)."""
        assert last is not None
        if isinstance(last, _Retryable):
            return ProtocolError(self.port, last.reason + f" (after {attempts} attempts)")
        return type(last)(self.port, last.reason + f" (after {attempts} attempts)")

    def _status_error(self, cmd: str, status: str) -> DeviceError:
        """Exception for an error status of ``cmd``."""
        if status.isdigit() and 50 <= int(status) <= 97:
            return LaserFault(self.port, f"{cmd[:2]}: hardware fault, status {status}",
                              code=int(status))
        meaning = STATUS_MEANINGS.get(status, "error status")
        return ProtocolError(self.port, f"{cmd[:2]}: {meaning} (status {status})", status=status)

    def _simple(self, cmd: str, ok=("00",)) -> _Reply:
        reply = self._request(cmd)
        if reply.status not in ok:
            raise self._status_error(cmd, reply.status)
        return reply

    # ------------------------------------------------------------------ connect
    def _qt_probe(self) -> str:
        """Send QT and return its status, skipping stream output before the QT echo."""
        self._write(b"QT\n")
        deadline = time.monotonic() + self.timeout_s
        while self._readline(deadline, "QT") != b"QT":
            pass                                   # scan data of a running stream
        status = self._readline(deadline, "QT")
        while self._readline(deadline, "QT"):
            pass
        if len(status) == 1:
            return status.decode("latin-1")        # SCIP 1.1: "E"
        if len(status) != 3 or not _sum_ok(status):
            raise ChecksumError(self.port, f"QT: bad status line {status!r}")
        return status[:2].decode("latin-1")

    def connect(self) -> None:
        """Bring the sensor into a known state, then read VV, PP and II (urg_c sequence).

        QT expecting ``00``; a one-character ``E`` status means SCIP 1.1 (send ``SCIP2.0``);
        ``0E`` on QT means time-adjust mode (send ``TM2``); output of a running stream is
        skipped up to the QT echo. Then VV, PP and II fill :attr:`version`,
        :attr:`parameters` and :attr:`status`.
        """
        self._require_open()
        self._drain(quiet_s=0.02, max_s=0.2)
        last: DeviceError | None = None
        for attempt in range(self.retries + 1):
            try:
                st = self._qt_probe()
                if st == "E":
                    self._write(b"SCIP2.0\n")
                    deadline = time.monotonic() + self.timeout_s
                    echo = self._readline(deadline, "SCIP2.0")
                    status = self._readline(deadline, "SCIP2.0")
                    while self._readline(deadline, "SCIP2.0"):
                        pass
                    if echo != b"SCIP2.0" or status[:1] != b"0":
                        raise _Retryable(self.port, f"SCIP2.0 refused: {echo!r} {status!r}")
                    st = self._qt_probe()
                elif st == "0E":
                    self._simple("TM2", ok=("00", "03"))
                    st = self._qt_probe()
                if st != "00":
                    raise self._status_error("QT", st)
                break
            except (ChecksumError, DeviceTimeout, _Retryable) as exc:
                last = exc
                self._drain(quiet_s=0.02, max_s=0.3)
        else:
            assert last is not None
            raise type(last)(self.port, f"connect failed: {last.reason}")
        self._streaming = False
        self._laser_on = False
        self.version = self._info("VV", numeric=False)
        self.parameters = self._info("PP", numeric=True)
        self.status = self._info("II", numeric=False)

    def _info(self, cmd: str, numeric: bool) -> dict:
        """Parse VV/PP/II ``KEY:VALUE;s`` lines (sum over ``KEY:VALUE``, or with ``;``)."""
        reply = self._simple(cmd)
        out: dict = {}
        for line in reply.lines:
            body = line[:-1]
            s = line[-1]
            ok = (sum(body.rstrip(b";")) & 0x3F) + 0x30 == s or (sum(body) & 0x3F) + 0x30 == s
            if not ok or b":" not in body:
                raise ChecksumError(self.port, f"{cmd}: line {line!r} fails its sum")
            key, _, value = body.rstrip(b";").partition(b":")
            text = value.decode("latin-1")
            k = key.decode("latin-1")
            out[k] = int(text) if numeric and text.lstrip("-").isdigit() else text
        return out

    # ------------------------------------------------------------------ commands
    def command(self, text: str, ok=("00",)) -> list[str]:
        """Send any SCIP command (e.g. ``"II"``) and return its data lines without sums.

        Error statuses raise like the named methods (``0E`` -> ProtocolError "unknown
        command", 50..97 -> LaserFault); damaged replies are retried.
        """
        if self._streaming:
            self._stop_stream()
        reply = self._simple(text, ok=tuple(ok))
        return [line[:-1].decode("latin-1") for line in reply.lines]

    def laser_on(self) -> None:
        """BM: switch the laser on (``00`` ok, ``02`` already on, ``01`` -> LaserFault)."""
        reply = self._request("BM")
        if reply.status in ("00", "02"):
            self._laser_on = True
            return
        if reply.status == "01":
            raise LaserFault(self.port, "BM: laser malfunction (status 01)", code=1)
        raise self._status_error("BM", reply.status)

    def laser_off(self) -> None:
        """QT: switch the laser off (also stops a stream)."""
        if self._streaming:
            self._stop_stream()
        else:
            self._simple("QT")
        self._laser_on = False

    def reset(self) -> None:
        """RS: reset the sensor's settings (laser off, timer reset)."""
        if self._streaming:
            self._stop_stream()
        self._simple("RS")
        self._laser_on = False
        self.last_timestamp_ms = None      # RS resets the sensor's timer

    def time_adjust(self, samples: int = 3) -> int:
        """TM0, ``samples`` x TM1 (4-char time), TM2; returns the sensor time in ms.

        Also sets :attr:`clock_offset_s` from the sample with the shortest round trip, so
        :meth:`sensor_time_to_host` can map scan timestamps to ``time.monotonic()``.
        """
        if self._streaming:
            self._stop_stream()
        self._simple("TM0", ok=("00", "02"))
        best = None
        try:
            for _ in range(max(1, samples)):
                t0 = time.monotonic()
                reply = self._simple("TM1")
                t1 = time.monotonic()
                if len(reply.lines) != 1 or len(reply.lines[0]) != 5:
                    raise ProtocolError(self.port, f"TM1: bad time line {reply.lines!r}")
                line = reply.lines[0]
                if not _sum_ok(line):
                    raise ChecksumError(self.port, f"TM1: time line {line!r} fails its sum")
                ms = decode_chars(line[:4])
                if best is None or t1 - t0 < best[0]:
                    best = (t1 - t0, ms, (t0 + t1) / 2.0)
        finally:
            self._simple("TM2", ok=("00", "03"))
        _, ms, host = best
        self.clock_offset_s = host - ms / 1000.0
        return ms

    def sensor_time_to_host(self, timestamp_ms: int) -> float:
        """Host ``time.monotonic()`` of a sensor timestamp (after :meth:`time_adjust`),
        unwrapping the 24-bit counter to the wrap nearest to now."""
        if self.clock_offset_s is None:
            raise DeviceError(self.port, "call time_adjust() before sensor_time_to_host()")
        wrap = (1 << 24) / 1000.0
        t = self.clock_offset_s + timestamp_ms / 1000.0
        return t + wrap * round((time.monotonic() - t) / wrap)

    # ------------------------------------------------------------------ scans
    def _range_args(self, start, end, cluster) -> tuple[int, int, int]:
        amin = int(self.parameters.get("AMIN", 0))
        amax = int(self.parameters.get("AMAX", 1080))
        start = amin if start is None else int(start)
        end = amax if end is None else int(end)
        cluster = int(cluster)
        if not (0 <= start <= end <= 9999) or not 0 <= cluster <= 99:
            raise ValueError(f"bad scan range start={start} end={end} cluster={cluster}")
        return start, end, cluster

    def _decode_scan(self, reply: _Reply, what: str, start: int, end: int, cluster: int,
                     chars: int, intensity: bool) -> Scan:
        if not reply.lines:
            raise _Retryable(self.port, f"{what}: reply without timestamp")
        for line in reply.lines:
            if not _sum_ok(line):
                raise ChecksumError(self.port, f"{what}: line {line[:16]!r}... fails its sum")
        ts_line = reply.lines[0]
        if len(ts_line) != 5:
            raise _Retryable(self.port, f"{what}: bad timestamp line {ts_line!r}")
        timestamp = decode_chars(ts_line[:4])
        data_lines = reply.lines[1:]
        if any(len(line) > DATA_LINE_MAX + 1 for line in data_lines):
            raise _Retryable(self.port, f"{what}: data line longer than {DATA_LINE_MAX}")
        payload = join_payload(data_lines)
        c = max(cluster, 1)
        n = -(-(end - start + 1) // c)
        per = chars * (2 if intensity else 1)
        if len(payload) != n * per:
            raise _Retryable(self.port, f"{what}: {len(payload)} data characters, "
                                        f"expected {n * per} ({n} values)")
        try:
            values = decode_array(payload, chars)
        except ValueError as exc:
            raise _Retryable(self.port, f"{what}: {exc}") from None
        if intensity:
            values = values.reshape(-1, 2)
            ranges, inten = values[:, 0], values[:, 1].astype(np.int32)
        else:
            ranges, inten = values, None
        return Scan(timestamp_ms=timestamp, ranges_mm=ranges.astype(np.int32), intensity=inten,
                    start_step=start, cluster=c, host_time_s=reply.t_first)

    def get_scan(self, start: int | None = None, end: int | None = None, cluster: int = 1,
                 intensity: bool = True, encoding: int = 3) -> Scan:
        """One scan: GE (3+3 chars, ``intensity=True``), GD (3 chars) or GS (``encoding=2``).

        ``start``/``end`` default to AMIN/AMAX (0..1080 on the UTM-30LX). Damaged replies are
        retried (``retries``); status 10 (laser off) -> BM and one more try.
        """
        if self._streaming:
            self._stop_stream()
        start, end, cluster = self._range_args(start, end, cluster)
        if intensity:
            letter, chars = "E", 3
        elif encoding == 2:
            letter, chars = "S", 2
        else:
            letter, chars = "D", 3
        cmd = f"G{letter}{start:04d}{end:04d}{cluster:02d}"
        attempts = self.retries + 1
        laser_retry = True
        attempt = 0
        last: DeviceError | None = None
        while attempt < attempts:
            if attempt:
                self._recover()
            attempt += 1
            # Every request carries its own string tag (SCIP 2.0: up to 16 characters after ';',
            # echoed back): every GE echo is otherwise identical, and a reply that arrives after
            # its request timed out would be taken as the answer to the next one (and stored
            # under the next head position).
            self._request_no += 1
            raw = f"{cmd};q{self._request_no:06d}".encode("ascii")
            self._write(raw + b"\n")
            try:
                reply = self._read_tagged(raw, time.monotonic() + self.timeout_s)
                if reply.status == "10" and laser_retry:
                    # Laser off (after power-up, QT or a finished M* stream): switch it on
                    # and try once more without spending a retry.
                    laser_retry = False
                    attempt -= 1
                    self.laser_on()
                    continue
                if _paused(reply.status):
                    raise _Retryable(self.port, f"{cmd}: sensor paused to verify an error "
                                                f"(status {reply.status})")
                if reply.status != "00":
                    raise self._status_error(cmd, reply.status)
                scan = self._decode_scan(reply, cmd, start, end, cluster, chars, intensity)
                if self.last_timestamp_ms is not None and \
                        not _timestamp_advanced(scan.timestamp_ms, self.last_timestamp_ms):
                    # Every scan takes 25 ms of the sensor's timer: a reply whose timestamp did not
                    # move is an old measurement (a repeated reply), never the one just asked for.
                    self.stale_replies += 1
                    raise _Retryable(self.port, f"{cmd}: timestamp {scan.timestamp_ms} ms did not "
                                                f"advance past {self.last_timestamp_ms} ms")
                self.last_timestamp_ms = scan.timestamp_ms
                return scan
            except _Retryable as exc:
                last = exc
            except (ChecksumError, DeviceTimeout) as exc:
                last = exc
        raise self._gave_up(last, attempts)

    def stream(self, count: int = 0, start: int | None = None, end: int | None = None,
               cluster: int = 1, interval: int = 0, intensity: bool = True,
               encoding: int = 3) -> Iterator[Scan]:
        """Continuous scans: ME (``intensity``), MD or MS (``encoding=2``); a generator.

        ``count`` scans (1..99) or endless (0); ``interval`` scans skipped between two sent
        (0..9). The sensor switches its laser on by itself for M* and off after the last
        scan. A damaged scan is skipped (counted in :attr:`stream_errors`); more than
        ``retries`` damaged scans in a row raise ChecksumError. Closing the generator
        early (``break``, ``.close()``) sends QT and skips the output up to the QT echo.
        """
        if self._streaming:
            self._stop_stream()
        start, end, cluster = self._range_args(start, end, cluster)
        if not 0 <= int(count) <= 99 or not 0 <= int(interval) <= 9:
            raise ValueError(f"bad stream count={count} interval={interval}")
        if intensity:
            letter, chars = "E", 3
        elif encoding == 2:
            letter, chars = "S", 2
        else:
            letter, chars = "D", 3
        cmd = f"M{letter}{start:04d}{end:04d}{cluster:02d}{int(interval):1d}{int(count):02d}"
        return self._stream_gen(cmd, count, start, end, cluster, interval, chars, intensity)

    def _stream_gen(self, cmd, count, start, end, cluster, interval, chars, intensity):
        raw = cmd.encode("ascii")
        # Acknowledgement: the echo with status 00 and an empty line.
        laser_retry = True
        while True:
            reply = self._request(cmd)
            if reply.status == "10" and laser_retry:
                laser_retry = False
                self.laser_on()
                continue
            if reply.status != "00":
                raise self._status_error(cmd, reply.status)
            break
        self._streaming = True
        self._laser_on = True
        scan_timeout = self.timeout_s + 2 * 0.025 * (interval + 1)
        bad_in_row = 0
        finished = False
        try:
            while True:
                try:
                    reply = self._read_reply(raw, time.monotonic() + scan_timeout,
                                             echo_prefix=13)
                except (_Retryable, ChecksumError) as exc:
                    bad_in_row += 1
                    self.stream_errors += 1
                    if bad_in_row > self.retries:
                        raise ChecksumError(self.port, f"{cmd}: {bad_in_row} damaged scans "
                                                       f"in a row ({exc.reason})") from None
                    continue
                remaining_txt = reply.echo[13:15]
                remaining = int(remaining_txt) if remaining_txt.isdigit() else None
                if _paused(reply.status) or reply.status == STREAM_RESUMED:
                    self.stream_pauses += 1      # information: the stream goes on
                    continue
                if reply.status != "99":
                    if reply.status.isdigit() and 50 <= int(reply.status) <= 97:
                        finished = True          # the sensor stops streaming on a fault
                        self._streaming = False
                        self._laser_on = False
                    raise self._status_error(cmd, reply.status)
                try:
                    scan = self._decode_scan(reply, cmd, start, end, cluster, chars, intensity)
                except (_Retryable, ChecksumError) as exc:
                    bad_in_row += 1
                    self.stream_errors += 1
                    if bad_in_row > self.retries:
                        raise ChecksumError(self.port, f"{cmd}: {bad_in_row} damaged scans "
                                                       f"in a row ({exc.reason})") from None
                    if count and remaining == 0:
                        finished = True
                        self._streaming = False
                        self._laser_on = False
                        return
                    continue
                bad_in_row = 0
                scan.remaining = remaining
                last = bool(count) and remaining == 0
                if last:
                    # The sensor stops by itself and switches the laser off.
                    finished = True
                    self._streaming = False
                    self._laser_on = False
                yield scan
                if last:
                    return
        finally:
            if not finished and self._streaming:
                try:
                    self._stop_stream()
                except DeviceError:
                    self._streaming = False

    def _stop_stream(self) -> None:
        """QT while streaming: discard scan output up to the QT echo, its status and LF."""
        self._streaming = False
        self._laser_on = False
        self._write(b"QT\n")
        deadline = time.monotonic() + self.timeout_s
        while True:
            line = self._readline(deadline, "QT")
            if line == b"QT":
                break
        self._readline(deadline, "QT")           # status (00P)
        while self._readline(deadline, "QT"):
            pass
