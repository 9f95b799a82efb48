"""Camera device interface of the scanner (thesis 3.2.1: the wide-angle RGB camera).

One interface, two implementations:

* :class:`OpenCVCamera` — a real camera (or a video file) through ``cv2.VideoCapture``;
* :class:`VirtualCamera` — :class:`~quake_addon.scanner.sensors.camera_model.WideAngleCamera`
  rendering a virtual room at the head angle the (emulated) servo has reached.

Both hand out :class:`CameraFrame`: ``image`` uint8 (H, W, 3) **RGB** (not OpenCV's BGR),
``exposure`` and ``wb_gains`` where the device reports them (``None`` where it cannot),
``timestamp_s`` on the host's monotonic clock at the grab.

Exposure units: the virtual camera reports the relative multiplier of the sensor model
(signal = exposure · vignetting · radiance); OpenCV reports ``CAP_PROP_EXPOSURE`` in its
backend's units (V4L2: 100 µs steps of exposure_absolute, proportional to exposure time)
— ratios between frames of one device are meaningful, values across devices are not.
OpenCV cannot read per-channel white-balance gains, only a WB temperature (K), so
``OpenCVCamera`` frames carry ``wb_gains=None`` and ``info["wb_temperature"]``.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

try:    # the drivers' common error type; the camera error is one of them
    from quake_addon.scanner.devices.errors import DeviceError as _DeviceErrorBase
except ImportError:  # pragma: no cover - only before the drivers' errors module exists
    from quake_addon.errors import QuakeError

    class _DeviceErrorBase(QuakeError):
        def __init__(self, port: str | None, message: str):
            self.port = port
            super().__init__(message, path=port)


class CameraError(_DeviceErrorBase):
    """A camera cannot be opened or a grab failed; ``str(error)`` starts with the device."""

    def __init__(self, device, message: str):
        self.device = device
        super().__init__(str(device), message)


@dataclasses.dataclass
class CameraFrame:
    """One grabbed image and what the camera reports with it."""
    image: np.ndarray                                   # uint8 (H, W, 3) RGB
    exposure: float | None                              # see module docstring for units
    wb_gains: tuple[float, float, float] | None        # (R, G, B) gains, None if unknown
    timestamp_s: float                                  # host monotonic clock at the grab
    head_angle_rad: float | None = None                 # virtual camera: the angle it rendered at
    frame_index: int | None = None
    info: dict = dataclasses.field(default_factory=dict)


@runtime_checkable
class Camera(Protocol):
    """What the capture controller needs from a camera."""

    def open(self) -> None: ...
    def close(self) -> None: ...
    def grab(self) -> CameraFrame: ...

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...


class _ContextManaged:
    """``with camera:`` opens and closes it."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _prop(cv2, name: str) -> int | None:
    return getattr(cv2, name, None)


# Backends that read files or streams: they have no exposure / white balance controls
# and answer 0 to every query, which must not be mistaken for a reading.
_FILE_BACKENDS = {"FFMPEG", "CV_IMAGES", "CV_MJPEG", "IMAGES", "MJPEG", "GSTREAMER"}


def _probe(cv2, dev):
    """``cv2.VideoCapture(dev)`` with OpenCV's own log silenced: a missing device otherwise prints
    backend warnings (V4L2, obsensor) before our one-line error."""
    level = cv2.getLogLevel() if hasattr(cv2, "getLogLevel") else None
    if level is not None:
        cv2.setLogLevel(0)          # LOG_LEVEL_SILENT
    try:
        return cv2.VideoCapture(dev)
    finally:
        if level is not None:
            cv2.setLogLevel(level)


class OpenCVCamera(_ContextManaged, Camera):
    """A camera (device index, device path) or a video file through ``cv2.VideoCapture``.

    ``width`` x ``height`` (default the NCM13-K's 1280 x 1024) are requested with
    ``CAP_PROP_FRAME_WIDTH/HEIGHT``; the properties report what the device delivers.
    A failed grab is retried ``retries`` times (``retry_delay_s`` apart) before
    :class:`CameraError`.

    A live camera keeps streaming while the head turns, and V4L2 queues its frames (OpenCV asks
    for 4 buffers): a plain ``read()`` after the head stopped returns a frame exposed while it
    was still moving.  So ``open()`` asks for ``CAP_PROP_BUFFERSIZE`` = 1 where the backend
    supports it, and every grab first discards ``flush_frames`` queued frames (1 where the
    buffer size took, else ``flush_frames``), then reads the frame it returns.  The frame
    carries its capture time: the host clock when it arrived (``timestamp_s``) and, where the
    backend gives one (V4L2: the driver's buffer time), ``info["device_time_ms"]``.  Video files
    are not flushed (their frames do not age).
    """

    def __init__(self, device: int | str, width: int = 1280, height: int = 1024, *, retries: int = 3,
                 retry_delay_s: float = 0.05, flush_frames: int = 4,
                 clock: Callable[[], float] = time.monotonic):
        self.device = device
        self._req = (int(width), int(height))
        self._size = (int(width), int(height))
        self.retries = int(retries)
        self.retry_delay_s = float(retry_delay_s)
        self.flush_frames = max(0, int(flush_frames))
        self.clock = clock
        self._cap = None
        self._queued = self.flush_frames     # frames that may wait in the driver's queue
        self._backend: str | None = None
        self._index = 0

    # -- lifecycle -----------------------------------------------------------------
    def open(self) -> None:
        import cv2
        if self._cap is not None:
            return
        dev = self.device
        if isinstance(dev, str) and dev.isdigit():
            dev = int(dev)
        if isinstance(dev, str) and "://" not in dev and "%" not in dev and not os.path.exists(dev):
            raise CameraError(self.device, "cannot open camera: no such file or device")
        cap = _probe(cv2, dev)
        if not cap.isOpened():
            cap.release()
            raise CameraError(self.device, "cannot open camera (not connected, busy, or not a video source)")
        self._cap = cap
        try:
            self._backend = cap.getBackendName()
        except cv2.error:       # pragma: no cover - backends without a name
            self._backend = None
        if self.live:
            bufsize = _prop(cv2, "CAP_PROP_BUFFERSIZE")
            took = False
            if bufsize is not None:
                try:
                    took = bool(cap.set(bufsize, 1)) and int(cap.get(bufsize)) == 1
                except cv2.error:
                    took = False
            self._queued = min(1, self.flush_frames) if took else self.flush_frames
        else:
            self._queued = 0
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self._req[0])
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self._req[1])
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w > 0 and h > 0:
            self._size = (w, h)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def is_open(self) -> bool:
        return self._cap is not None

    @property
    def width(self) -> int:
        return self._size[0]

    @property
    def height(self) -> int:
        return self._size[1]

    @property
    def backend(self) -> str | None:
        return self._backend

    @property
    def live(self) -> bool:
        """A camera (frames age in its queue), not a video file or image sequence."""
        return (self._backend or "").upper() not in _FILE_BACKENDS

    # -- readback --------------------------------------------------------------------
    def _read_prop(self, name: str) -> float | None:
        import cv2
        pid = _prop(cv2, name)
        if self._cap is None or pid is None or (self._backend or "").upper() in _FILE_BACKENDS:
            return None
        try:
            v = float(self._cap.get(pid))
        except cv2.error:
            return None
        # V4L2 answers -1 for a control the device lacks.
        return None if (not np.isfinite(v) or v == -1.0) else v

    @property
    def exposure(self) -> float | None:
        """CAP_PROP_EXPOSURE in backend units, or None where the device does not report it."""
        return self._read_prop("CAP_PROP_EXPOSURE")

    @property
    def auto_exposure(self) -> float | None:
        """CAP_PROP_AUTO_EXPOSURE as the backend reports it (V4L2: 3 auto / 1 manual)."""
        return self._read_prop("CAP_PROP_AUTO_EXPOSURE")

    @property
    def wb_temperature(self) -> float | None:
        """CAP_PROP_WB_TEMPERATURE (K), or None."""
        return self._read_prop("CAP_PROP_WB_TEMPERATURE")

    @property
    def auto_wb(self) -> float | None:
        """CAP_PROP_AUTO_WB (1 on / 0 off), or None."""
        return self._read_prop("CAP_PROP_AUTO_WB")

    def settings(self) -> dict[str, Any]:
        return {"exposure": self.exposure, "auto_exposure": self.auto_exposure,
                "wb_temperature": self.wb_temperature, "auto_wb": self.auto_wb}

    def identity(self) -> dict[str, Any]:
        """Recorded in the spot's device list by the capture controller."""
        return {"type": "OpenCVCamera", "device": str(self.device), "backend": self._backend,
                "width": self.width, "height": self.height}

    # -- grabbing --------------------------------------------------------------------
    def grab(self) -> CameraFrame:
        import cv2
        if self._cap is None:
            raise CameraError(self.device, "camera is not open (call open() first)")
        attempts = self.retries + 1
        for _ in range(self._queued):        # frames exposed before the head stopped
            try:
                self._cap.grab()
            except cv2.error:
                break
        for attempt in range(attempts):
            try:
                ok, img = self._cap.read()
            except cv2.error as exc:
                ok, img = False, None
                last = str(exc)
            else:
                last = "no frame (device stopped streaming or end of video)"
            if ok and img is not None and img.size:
                break
            if attempt + 1 < attempts and self.retry_delay_s > 0:
                time.sleep(self.retry_delay_s)
        else:
            raise CameraError(self.device, f"grab failed after {attempts} attempts: {last}")
        ts = self.clock()
        if img.ndim == 2:
            rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        elif img.shape[2] == 4:
            rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if rgb.dtype != np.uint8:
            rgb = np.clip(rgb, 0, 255).astype(np.uint8)
        self._size = (rgb.shape[1], rgb.shape[0])
        settings = self.settings()
        device_ms = self._read_prop("CAP_PROP_POS_MSEC") if self.live else None
        if device_ms is not None and device_ms > 0:
            settings["device_time_ms"] = device_ms
        index = self._index
        self._index += 1
        return CameraFrame(image=rgb, exposure=settings["exposure"], wb_gains=None, timestamp_s=ts,
                           frame_index=index, info=settings)


class VirtualCamera(_ContextManaged, Camera):
    """The sensor model looking into a virtual room from one scan spot.

    ``grab()`` asks ``head_angle_source()`` (e.g. the emulated servo's present angle) where
    the head is *now* and renders that view with ``model``; frame indices count grabs
    (or come from ``frame_index_source``), so the noise is reproducible from
    (model seed, spot name, frame index).
    """

    def __init__(self, room, spot, model, head_angle_source: Callable[[], float], *,
                 frame_index_source: Callable[[], int] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.room = room
        self.spot = spot
        self.model = model
        self.head_angle_source = head_angle_source
        self.frame_index_source = frame_index_source
        self.clock = clock
        self._open = False
        self._count = 0
        self._last: CameraFrame | None = None

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    @property
    def name(self) -> str:
        return f"virtual:{getattr(self.spot, 'name', self.spot)}"

    @property
    def width(self) -> int:
        return self.model.width

    @property
    def height(self) -> int:
        return self.model.height

    @property
    def exposure(self) -> float | None:
        """Exposure (relative multiplier) of the last frame, None before the first grab."""
        return None if self._last is None else self._last.exposure

    @property
    def wb_gains(self) -> tuple[float, float, float] | None:
        return None if self._last is None else self._last.wb_gains

    def identity(self) -> dict[str, Any]:
        return {"type": "VirtualCamera", "spot": str(getattr(self.spot, "name", self.spot)),
                "seed": self.model.seed, "width": self.width, "height": self.height,
                "params": dataclasses.asdict(self.model.params)}

    def grab(self) -> CameraFrame:
        if not self._open:
            raise CameraError(self.name, "camera is not open (call open() first)")
        try:
            psi = float(self.head_angle_source())
        except Exception as exc:    # the servo (emulator) went away: a device error, not a crash
            raise CameraError(self.name, f"cannot read the head angle: {exc}") from exc
        index = int(self.frame_index_source()) if self.frame_index_source is not None else self._count
        ts = self.clock()
        f = self.model.capture(self.room, self.spot, psi, index, timestamp_s=ts)
        return self.deliver(f, psi, index, ts)

    def deliver(self, f, psi: float, index: int, ts: float) -> CameraFrame:
        """Hand out a rendered sensor-model frame as this camera's grab (also for pre-rendered frames)."""
        self._count += 1
        self._last = CameraFrame(image=f.image, exposure=f.exposure, wb_gains=f.wb_gains, timestamp_s=ts,
                                 head_angle_rad=psi, frame_index=index,
                                 info={"exposure": f.exposure, "wb_gains": list(f.wb_gains)})
        return self._last
