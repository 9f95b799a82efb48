"""Background jobs: a pipeline stage (``quake preprocess``, ``reconstruct``, ``build`` ...) in a child process.

The Blender UI must not freeze for minutes, and bpy's state is per process,
so the add-on runs each long stage as the same ``quake`` command a user would
type, in a child process, and polls it from a timer: the last progress line
becomes the status-bar text, ``[k/n]`` or ``NN%`` in it the progress fraction;
cancel terminates the child (its outputs are written atomically, so nothing
half-written is left).  No bpy here: the operator in ``operators/ops.py`` is a
thin loop around :class:`Job`.

The command: ``QUAKE_PIPELINE`` (environment) or the add-on preference, else
``quake`` on PATH, else this Python with ``-m quake_addon`` when the pipeline's
packages import here (the development venv).
"""
from __future__ import annotations

import os
import queue
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from .errors import QuakeError

STAGES = ("preprocess", "reconstruct", "retexture", "build", "render", "hazard")
_FRACTION = re.compile(r"\[(\d+)/(\d+)\]|(\d{1,3}(?:\.\d+)?)\s?%")


def pipeline_command(configured: str | None = None) -> list[str]:
    """The ``quake`` command line prefix to run stages with (see module docstring)."""
    for candidate in (os.environ.get("QUAKE_PIPELINE"), configured):
        if candidate and candidate.strip():
            return shlex.split(candidate)
    found = shutil.which("quake")
    if found:
        return [found]
    try:
        import open3d  # noqa: F401  (the heaviest of the pipeline's packages)
        import scipy  # noqa: F401
    except ImportError:
        raise QuakeError("the Quake pipeline is not installed here: set its command in the add-on's preferences "
                         "(e.g. /path/to/quake-room/.venv/bin/quake) or $QUAKE_PIPELINE") from None
    return [sys.executable, "-m", "quake_addon"]


def stage_argv(stage: str, *, inputs: list[str], out: str, extra: list[str] | None = None) -> list[str]:
    """The ``quake`` arguments of one stage (``render`` is ``build`` with a render preset)."""
    if stage not in STAGES:
        raise QuakeError(f"unknown stage {stage!r} (one of {', '.join(STAGES)})")
    if not inputs or not all(inputs):
        raise QuakeError(f"{stage}: choose its input first")
    if not out:
        raise QuakeError(f"{stage}: choose its output folder first")
    command = "build" if stage == "render" else stage
    if command == "build":
        scene, records = inputs[0], inputs[1:]
        if not records:
            raise QuakeError("build: choose an earthquake record first")
        return [command, scene, "--quake", *records, "--out", out, *(extra or [])]
    if command == "hazard":
        return [command, inputs[0], "--records", *inputs[1:], "--out", out, *(extra or [])]
    if command == "retexture":          # in place: the scene folder is both input and output
        return [command, inputs[0], *(extra or [])]
    return [command, *inputs, "--out", out, *(extra or [])]


def progress_fraction(line: str) -> float | None:
    """0..1 from a progress line's ``[k/n]`` or ``NN%``; None when it has neither."""
    m = None
    for m in _FRACTION.finditer(line):
        pass
    if m is None:
        return None
    if m.group(1):
        k, n = int(m.group(1)), int(m.group(2))
        return min(1.0, k / n) if n else None
    return min(1.0, float(m.group(3)) / 100.0)


@dataclass
class Job:
    """One running stage: start it, :meth:`poll` it from a timer, :meth:`cancel` it."""

    argv: list[str]
    cwd: str | None = None
    env: dict | None = None
    started: float = field(default_factory=time.monotonic)
    lines: list[str] = field(default_factory=list)
    fraction: float = 0.0
    status: str = "starting"
    returncode: int | None = None
    cancelled: bool = False

    def __post_init__(self):
        self._queue: queue.Queue = queue.Queue()
        try:
            group = ({"creationflags": subprocess.CREATE_NEW_PROCESS_GROUP} if os.name == "nt"
                     else {"start_new_session": True})
            self._proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                          cwd=self.cwd, env=self.env, bufsize=1, **group)
        except OSError as exc:
            raise QuakeError(f"cannot start {self.argv[0]}: {exc.strerror or exc}") from None
        for stream, name in ((self._proc.stdout, "out"), (self._proc.stderr, "err")):
            threading.Thread(target=self._read, args=(stream, name), daemon=True).start()

    def _read(self, stream, name):
        for line in stream:
            self._queue.put((name, line.rstrip("\n")))
        stream.close()

    @property
    def running(self) -> bool:
        return self.returncode is None

    def poll(self) -> bool:
        """Take the new output lines; True while the child runs."""
        while True:
            try:
                name, line = self._queue.get_nowait()
            except queue.Empty:
                break
            if name == "err" and line.strip():
                self.lines.append(line)
                self.status = line.strip()[-160:]
                f = progress_fraction(line)
                if f is not None:
                    self.fraction = f
            elif name == "out":
                self.lines.append(line)
        if self.returncode is None:
            rc = self._proc.poll()
            if rc is not None:
                self._proc.wait()
                time.sleep(0.05)       # let the reader threads drain the pipes
                self.returncode = rc
                self.poll()
        return self.returncode is None

    def cancel(self) -> None:
        """Terminate the child and its own children (the stage's process group)."""
        if self.returncode is None:
            self.cancelled = True
            try:
                if os.name == "nt":
                    self._proc.terminate()
                else:
                    os.killpg(self._proc.pid, signal.SIGTERM)
            except (ProcessLookupError, OSError):
                pass

    def wait(self, timeout_s: float | None = None) -> int:
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while self.poll():
            if end is not None and time.monotonic() > end:
                self.cancel()
                raise QuakeError(f"{' '.join(self.argv[:3])}: no result after {timeout_s:g} s")
            time.sleep(0.05)
        return self.returncode

    def error_line(self) -> str:
        """The child's one-line error (the pipeline prints one on failure)."""
        errs = [ln for ln in self.lines if "error" in ln.lower()]
        return (errs[-1] if errs else (self.lines[-1] if self.lines else f"exit status {self.returncode}")).strip()

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.started


__all__ = ["Job", "STAGES", "pipeline_command", "stage_argv", "progress_fraction"]
