"""A device emulator on a pseudo-terminal: the base class of the LRF and servo emulators.

The emulator owns the pty master; the driver opens the slave path (``port``) with pyserial
or dynamixel-sdk exactly as it would open ``/dev/ttyACM0``. Traps handled here (see
``shared/docs/devices.md``):

* a new slave starts in cooked mode (echo, LF -> CRLF): ``tty.setraw(slave)`` at once;
* when every slave descriptor is closed, reads on the master raise EIO: the emulator keeps
  its own slave descriptor open, so drivers may close and reopen the port;
* pyserial flushes its input when it opens, so the emulator never speaks first: it only
  answers requests (and streams only after a streaming request);
* writes to the master can block when the driver does not read: the master is
  non-blocking and output is queued, so :meth:`stop` always returns;
* :meth:`disconnect` closes the master, which hangs the slave up: the driver's next read or
  write fails with EOF/EIO (pyserial ``SerialException``) like an unplugged USB cable.

A background thread selects on the master (with a timeout), feeds received bytes to
:meth:`on_data`, writes queued output and runs timed callbacks (:meth:`call_at`), which the
LRF emulator uses for its 25 ms scan clock.
"""
from __future__ import annotations

import abc
import errno
import heapq
import itertools
import os
import select
import threading
import time
import tty
from typing import Callable

__all__ = ["PtyDevice"]


class PtyDevice(abc.ABC):
    """Base class: subclasses implement :meth:`on_data` and call :meth:`send`."""

    #: Longest the thread sleeps in select() when nothing is scheduled (stop latency).
    POLL_S = 0.05

    def __init__(self, name: str = "pty-device"):
        self.name = name
        self._master, self._slave = os.openpty()
        # Raw at once: before any driver opens the slave it must not echo or map LF.
        tty.setraw(self._slave)
        self.port: str = os.ttyname(self._slave)
        os.set_blocking(self._master, False)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._lock = threading.RLock()
        self._out = bytearray()
        self._timers: list = []
        self._seq = itertools.count()
        self._thread: threading.Thread | None = None
        self._running = False
        self._disconnect_requested = False
        self.connected = True
        self.bytes_in = 0
        self.bytes_out = 0
        #: Set to a bytearray to record every byte written to the driver (tests).
        self.wire_out: bytearray | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "PtyDevice":
        if self._thread is None:
            self._running = True
            self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close every descriptor (idempotent)."""
        self._running = False
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        self._close_master()
        for fd in ("_slave", "_wake_r", "_wake_w"):
            value = getattr(self, fd)
            if value is not None:
                try:
                    os.close(value)
                except OSError:
                    pass
                setattr(self, fd, None)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def disconnect(self) -> None:
        """Simulate an unplugged cable: close the master (the slave is hung up)."""
        if threading.current_thread() is self._thread:
            self._close_master()
        else:
            self._disconnect_requested = True
            self._wake()
            deadline = time.monotonic() + 2.0
            while self.connected and self._thread is not None and time.monotonic() < deadline:
                time.sleep(0.005)
            if self.connected:          # thread not running
                self._close_master()

    # ------------------------------------------------------------------ for subclasses
    @abc.abstractmethod
    def on_data(self, data: bytes) -> None:
        """Bytes received from the driver (called in the emulator thread); each device's protocol."""

    def send(self, data: bytes) -> None:
        """Queue ``data`` for the driver (thread-safe; written by the emulator thread)."""
        if not data:
            return
        with self._lock:
            if not self.connected:
                return
            self._out += data
        if threading.current_thread() is not self._thread:
            self._wake()

    def pending_output(self) -> int:
        """Bytes queued but not yet accepted by the pty."""
        with self._lock:
            return len(self._out)

    def discard_output(self) -> None:
        with self._lock:
            self._out.clear()

    def call_at(self, when: float, callback: Callable[[], None]) -> None:
        """Run ``callback`` in the emulator thread at ``time.monotonic() >= when``."""
        with self._lock:
            heapq.heappush(self._timers, (when, next(self._seq), callback))
        if threading.current_thread() is not self._thread:
            self._wake()

    def cancel_timers(self) -> None:
        with self._lock:
            self._timers.clear()

    # ------------------------------------------------------------------ internals
    def _wake(self) -> None:
        if self._wake_w is not None:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass

    def _close_master(self) -> None:
        with self._lock:
            if self._master is not None:
                try:
                    os.close(self._master)
                except OSError:
                    pass
                self._master = None
            self._out.clear()
            self._timers.clear()
            self.connected = False
        # The emulator's own slave fd is of no use after a hang-up either.
        if self._slave is not None:
            try:
                os.close(self._slave)
            except OSError:
                pass
            self._slave = None

    def _run(self) -> None:
        while self._running:
            if self._disconnect_requested:
                self._disconnect_requested = False
                self._close_master()
            with self._lock:
                master = self._master
                want_write = bool(self._out)
                next_timer = self._timers[0][0] if self._timers else None
            timeout = self.POLL_S
            if next_timer is not None:
                timeout = max(0.0, min(timeout, next_timer - time.monotonic()))
            rlist = [self._wake_r] + ([master] if master is not None else [])
            wlist = [master] if (master is not None and want_write) else []
            try:
                r, w, _ = select.select(rlist, wlist, [], timeout)
            except (OSError, ValueError):
                time.sleep(0.005)
                continue
            if self._wake_r in r:
                try:
                    while os.read(self._wake_r, 4096):
                        pass
                except (BlockingIOError, OSError):
                    pass
            if master is not None and master in r:
                try:
                    data = os.read(master, 65536)
                except BlockingIOError:
                    data = b""
                except OSError as exc:
                    # EIO: no slave open (cannot happen while we hold ours, but be safe).
                    if exc.errno == errno.EIO:
                        time.sleep(0.005)
                    data = b""
                if data:
                    self.bytes_in += len(data)
                    try:
                        self.on_data(data)
                    except Exception:            # an emulator bug must not kill the thread
                        import traceback
                        traceback.print_exc()
            self._flush_out()
            self._run_timers()
            self._flush_out()

    def _flush_out(self) -> None:
        with self._lock:
            if self._master is None or not self._out:
                return
            try:
                n = os.write(self._master, bytes(self._out[:65536]))
            except BlockingIOError:
                return
            except OSError:
                return
            self.bytes_out += n
            if self.wire_out is not None:
                self.wire_out += self._out[:n]
            del self._out[:n]

    def _run_timers(self) -> None:
        now = time.monotonic()
        while True:
            with self._lock:
                if not self._timers or self._timers[0][0] > now:
                    return
                _, _, cb = heapq.heappop(self._timers)
            try:
                cb()
            except Exception:
                import traceback
                traceback.print_exc()
