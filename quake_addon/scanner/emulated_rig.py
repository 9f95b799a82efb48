"""The whole scanner emulated on pseudo-terminals, driven by the real drivers.

``EmulatedScanner`` starts a Dynamixel MX-28 emulator and a Hokuyo UTM-30LX
emulator on ptys and a virtual camera, all looking into one virtual room from
one scan spot.  The LRF emulator answers each scan with ranges ray-cast by the
LRF sensor model at the angle the emulated servo has *reached* at that moment
(not the one that was asked for), and the camera renders at the present angle
too, so the capture controller, the drivers and the session writer are
exercised exactly as with the hardware.

Speed (the emulation must not be slower than the device): the capture plan
says which servo positions will be visited, so scanlines for the planned
positions are ray-cast in batches (one vectorised cast per ``LRF_BATCH``), and
the camera renders the next planned frames on a background thread while the
LRF works.  Neither changes what is returned: a scan or frame is looked up
by the servo position actually *reached* (and computed on the spot when the
head stands anywhere else), with noise keyed by that position, so results are
identical with or without the caches.
"""
from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .emulators.dynamixel_emulator import DynamixelEmulator, ServoFaults
from .emulators.hokuyo_emulator import HokuyoEmulator, LRFFaults


class EmulatedScanner:
    """Context manager: ``with EmulatedScanner(room, spot, cal) as rig: HokuyoLRF(rig.lrf_port) ...``"""

    def __init__(self, room, spot, calibration, *, seed: int = 0, servo_protocol: int = 1,
                 servo_speed_deg_s: float | None = None, lrf_faults: LRFFaults | None = None,
                 servo_faults: ServoFaults | None = None, with_camera: bool = True,
                 realtime_lrf: bool = True, zero_position: int | None = None):
        from .sensors.camera_model import WideAngleCamera
        from .sensors.lrf_model import LRFModelParams, UTM30LXModel
        from .devices.camera import VirtualCamera

        self.room = room
        self.spot = spot
        self.calibration = calibration
        self.zero_position = int(calibration.servo.zero_position if zero_position is None else zero_position)
        # the LRF's optical centre where the calibration says it is (head frame)
        offset = tuple(float(v) for v in calibration.lrf.offset_m)
        self.lrf_model = UTM30LXModel(LRFModelParams(lrf_offset=offset), seed=seed)
        self._lock = threading.Lock()
        self.servo_emulator = DynamixelEmulator(protocol=servo_protocol, speed_deg_s=servo_speed_deg_s,
                                                faults=servo_faults, initial_position=self.zero_position)
        self.lrf_emulator = HokuyoEmulator(scan_source=self._scan, faults=lrf_faults, realtime=realtime_lrf)
        self.camera = None
        self._planned = [(self.zero_position + int(round(k * 0.5 / 360.0 * 4096))) % 4096 for k in range(720)]
        self._scan_cache: dict[int, tuple] = {}
        if with_camera:
            virtual = VirtualCamera(room, spot, WideAngleCamera(calibration, seed=seed),
                                    head_angle_source=self.head_angle_rad, frame_index_source=self._frame_index)
            self.camera = PrefetchingCamera(virtual, self)

    def head_angle_rad(self) -> float:
        """The head angle the emulated servo has reached now (servo zero = head angle 0)."""
        pos = self.servo_emulator.present_position_at()
        return ((pos - self.zero_position) % 4096) * 2.0 * math.pi / 4096

    def _frame_index(self) -> int:
        # noise keyed by where the head stands (5° = one frame), so a resumed capture
        # renders the same frame it would have rendered the first time
        return int(round(math.degrees(self.head_angle_rad()) / 5.0)) % 72

    def position_angle(self, pos: int) -> float:
        return ((pos - self.zero_position) % 4096) * 2.0 * math.pi / 4096

    def _scan(self, timestamp_ms: int):
        pos = int(self.servo_emulator.present_position_at())
        hit = self._scan_cache.pop(pos, None)
        if hit is not None:
            return hit
        if pos in self._planned:      # cast this and the next planned positions in one go
            k = self._planned.index(pos)
            batch = [p for p in self._planned[k:k + LRF_BATCH] if p not in self._scan_cache]
            r, i = self.lrf_model.scan_many(self.room, self.spot, np.array([self.position_angle(p) for p in batch]),
                                            scan_indices=batch)
            for j, p in enumerate(batch):
                self._scan_cache[p] = (r[j], i[j])
            return self._scan_cache.pop(pos)
        # keyed by servo position: the same head position gives the same noise after a resume
        return self.lrf_model.scanline(self.room, self.spot, self.position_angle(pos), pos)

    @property
    def lrf_port(self) -> str:
        return self.lrf_emulator.port

    @property
    def servo_port(self) -> str:
        return self.servo_emulator.port

    def __enter__(self):
        self.servo_emulator.start()
        self.lrf_emulator.start()
        if self.camera is not None:
            self.camera.open()
        return self

    def __exit__(self, *exc):
        if self.camera is not None:
            self.camera.close()
            self.camera.shutdown()
        self.lrf_emulator.stop()
        self.servo_emulator.stop()
        return False


LRF_BATCH = 40
CAMERA_LOOKAHEAD = 3
CAMERA_WORKERS = 2        # numpy and Embree release the GIL: two renders can use both cores


class PrefetchingCamera:
    """A VirtualCamera that renders the next planned frames in the background.

    ``grab()`` returns exactly what ``VirtualCamera.grab()`` would at the head's
    present position: a prefetched image is used only when it was rendered for
    that very servo position (and frame index); otherwise it renders now.
    """

    def __init__(self, virtual, rig: EmulatedScanner):
        self.virtual = virtual
        self.rig = rig
        self._pool = ThreadPoolExecutor(max_workers=CAMERA_WORKERS, thread_name_prefix="virtual-camera")
        self._pending: dict[int, object] = {}
        self._frame_positions = [(rig.zero_position + int(round(f * 5.0 / 360.0 * 4096))) % 4096 for f in range(72)]

    def __getattr__(self, name):       # open/close/width/height/identity... as the virtual camera
        return getattr(self.virtual, name)

    def _render(self, pos: int):
        psi = self.rig.position_angle(pos)
        index = int(round(math.degrees(psi) / 5.0)) % 72
        return psi, index, self.virtual.model.capture(self.virtual.room, self.virtual.spot, psi, index)

    def _schedule_after(self, pos: int) -> None:
        if pos not in self._frame_positions:
            return
        k = self._frame_positions.index(pos)
        for nxt in self._frame_positions[k + 1:k + 1 + CAMERA_LOOKAHEAD]:
            if nxt not in self._pending:
                self._pending[nxt] = self._pool.submit(self._render, nxt)

    def grab(self):
        pos = int(self.rig.servo_emulator.present_position_at())
        fut = self._pending.pop(pos, None)
        if fut is None:
            frame = self.virtual.grab()
            self._schedule_after(pos)
            return frame
        psi, index, f = fut.result()
        self._schedule_after(pos)
        return self.virtual.deliver(f, psi, index, self.virtual.clock())

    def shutdown(self) -> None:
        for fut in self._pending.values():
            fut.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)
