"""Capture controller: turn the head through a full turn, scanline every 0.5°, frame every 5° (thesis 3.2.1).

Stop-and-go: for each scanline the servo is sent to the quantised goal
position (4096 per turn) and waited for; the servo's *present* position is
read before and after the LRF scan and logged with it (the angle the data
really belongs to, not the one that was asked for).  At every 5° the camera
frame is grabbed while the head stands still.  Everything goes straight into
the :class:`~quake_addon.scanner.session.SpotRecorder`, so a capture that is
killed or loses a device resumes at the first missing scanline or frame.

The same function drives the real devices and the emulated ones: it only sees
the driver objects (``HokuyoLRF``, ``DynamixelServo``, a ``Camera``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from .session import CapturePlan, Scanline, SpotRecorder

POSITIONS_PER_TURN = 4096


def angle_to_position(angle_deg: float, zero_position: int = 0) -> int:
    """Servo goal for a head angle (quantised to the servo's 4096 steps per turn)."""
    return (zero_position + int(round(angle_deg / 360.0 * POSITIONS_PER_TURN))) % POSITIONS_PER_TURN


def position_to_angle(position: int, zero_position: int = 0) -> float:
    return ((position - zero_position) % POSITIONS_PER_TURN) * 360.0 / POSITIONS_PER_TURN


@dataclass
class CaptureResult:
    spot: str
    scanlines: int
    frames: int
    resumed_from: int          # scanlines already on disk when this run started
    seconds: float
    max_angle_error_deg: float  # |present - target| worst case (servo quantisation + tolerance)
    recaptured: int = 0         # scanlines captured again because their journal record was damaged


def capture_spot(recorder: SpotRecorder, lrf, servo, camera, *, zero_position: int = 0,
                 speed_rpm: float | None = None, move_timeout_s: float = 3.0,
                 progress: Callable[[int, int], None] | None = None, clock=time.time) -> CaptureResult:
    """Capture the missing scanlines and frames of one spot, then compact and mark it complete."""
    plan: CapturePlan = recorder.plan
    t0 = time.perf_counter()
    already = len(recorder.completed_scanlines())
    missing_lines = set(recorder.missing_scanlines())
    missing_frames = set(recorder.missing_frames())
    per_frame = plan.scanlines_per_frame
    todo = sorted(missing_lines | {f * per_frame for f in missing_frames})
    total = plan.n_scanlines
    done = total - len(missing_lines)
    worst = 0.0
    servo.torque(True)
    if speed_rpm is not None:
        servo.set_speed_rpm(speed_rpm)
    lrf.laser_on()
    if progress:
        progress(done, total)
    for i in todo:
        target = i * plan.scanline_step_deg
        goal = angle_to_position(target, zero_position)
        present = servo.move_to(goal, timeout_s=move_timeout_s)
        stopped = time.monotonic()       # the frame must be exposed after this (camera clocks are monotonic)
        head = position_to_angle(present, zero_position)
        err = abs((head - target + 180.0) % 360.0 - 180.0)
        worst = max(worst, err)
        if i % per_frame == 0 and (i // per_frame) in missing_frames and camera is not None:
            frame = camera.grab()
            recorder.write_frame(i // per_frame, frame.image, {
                "target_angle_deg": target, "servo_position": int(present), "head_angle_deg": head,
                "exposure": frame.exposure, "wb_gains": list(frame.wb_gains) if frame.wb_gains is not None else None,
                "timestamp_s": frame.timestamp_s, "head_stopped_s": stopped,
                **({"device_time_ms": frame.info["device_time_ms"]} if "device_time_ms" in frame.info else {})})
        if i in missing_lines:
            scan = lrf.get_scan(intensity=True)
            after = servo.present_position()
            recorder.append_scanline(Scanline(
                scan_index=i, target_angle_deg=target, servo_position=int(present), head_angle_deg=head,
                head_angle_after_deg=position_to_angle(after, zero_position),
                lrf_timestamp_ms=int(scan.timestamp_ms), host_time_s=clock(),
                ranges_mm=scan.ranges_mm, intensity=scan.intensity))
            done += 1
            if progress:
                progress(done, total)
    devices = {}
    for name, dev in (("lrf", lrf), ("servo", servo), ("camera", camera)):
        ident = getattr(dev, "identity", None)
        devices[name] = ident() if callable(ident) else (dict(getattr(dev, "version", {}) or {}) or type(dev).__name__)
    recorder.finish(devices)
    return CaptureResult(spot=recorder.name, scanlines=total, frames=plan.n_frames, resumed_from=already,
                         seconds=time.perf_counter() - t0, max_angle_error_deg=worst,
                         recaptured=recorder.damaged_records)


class ProgressBar:
    """A per-spot progress bar on stderr (a redrawn line on a terminal, a few lines in logs)."""

    def __init__(self, label: str, stream=None, width: int = 30):
        import sys
        self.label = label
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_pct = -1
        self._t0 = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if not self.tty and pct // 25 == self._last_pct // 25 and done != total:
            return
        if self.tty and pct == self._last_pct and done != total:
            return
        self._last_pct = pct
        filled = int(self.width * done / max(total, 1))
        bar = "#" * filled + "-" * (self.width - filled)
        line = f"{self.label} [{bar}] {done}/{total} scanlines {time.perf_counter() - self._t0:5.1f} s"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done == total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
