"""Scanner calibration: LRF, wide-angle camera and servo (thesis 3.2.1, 3.2.2).

The thesis computes the relative poses of the RGB images "from the angles of the servo
motor and pre-calibrated dimensions of the scanner" (3.2.2).  This module is that
pre-calibration: the file ``calibration.json`` of a scan session (layout in
``docs/scanner_geometry.md``), the pose chain world <- base <- head <- camera, and the
camera's fisheye model (pixel rays and projection).

Frames (``docs/scanner_geometry.md``)
-------------------------------------
* world-from-base = T(spot.location) · Rz(spot.yaw) · Ry(pitch) · Rx(roll)
* base-from-head  = Rz(ψ), ψ the head (servo) angle
* head-from-camera = T(camera.offset_m) · R_head_from_camera, where the nominal portrait
  mount has columns x_cam -> (0, 0, -1), y_cam -> (0, 1, 0), z_cam -> (1, 0, 0) (the 135°
  image axis, image x, spans elevation; image columns run downwards in the world) and the
  fitted calibration adds a small fixed mounting error (about 0.3°).
* the camera frame is OpenCV's: x right in the image, y down, z forward (optical axis).

Fisheye model and its derivation (Table 3.1: 1280 x 1024, FoV 135° x 107°, 165° diag.)
--------------------------------------------------------------------------------------
Kannala-Brandt, in the ``cv2.fisheye`` convention: a camera-frame point (x, y, z) at
angle θ = atan2(sqrt(x²+y²), z) from the optical axis lands at radius
``ρ = f · θ_d`` from the principal point, θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸).
With square pixels (fx = fy = f) and the principal point at the image centre
(cx, cy) = ((W-1)/2, (H-1)/2) = (639.5, 511.5) (pixel centres at integers, as OpenCV),
the outer image edges are 640 px and 512 px from the centre, the corners
sqrt(640² + 512²) = 819.6 px.  The datasheet's field of view gives three conditions:

    ρ(67.5°) = 640 px,   ρ(53.5°) = 512 px,   ρ(82.5°) = 819.6 px

which are *linear* in (f, f·k1, f·k2): ρ = f θ + (f k1) θ³ + (f k2) θ⁵.  Three
conditions fix three parameters, so k3 = k4 = 0 and the 3 x 3 solve gives
f ≈ 604.96 px, k1 ≈ -0.1646, k2 ≈ 0.0656 (:func:`fit_fisheye_fov`).  An equidistant
lens (k = 0) cannot meet all three (f = 640/67.5° gives a 54.0° half-height and an 86°
half-diagonal); a two-parameter fit of the edges puts the corner at 88°, so the 165°
diagonal needs the θ⁵ term.  The fitted ρ(θ) is monotonic for every θ (dρ/dθ ∝
1 + 3 k1 θ² + 5 k2 θ⁴ has no real root: 9 k1² < 20 k2), so the model is invertible over
the whole image and beyond.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from quake_addon.atomic import write_json_atomic
from quake_addon.errors import QuakeError
from quake_addon.geometry import rot_x, rot_y, rot_z

FORMAT = "quake-scanner-calibration"
VERSION = 1

#: Datasheet figures of the Asahi NCM13-K (thesis Table 3.1).
CAMERA_WIDTH = 1280
CAMERA_HEIGHT = 1024
FOV_H_DEG = 135.0      # along image x (1280 px); spans elevation in the portrait mount
FOV_V_DEG = 107.0      # along image y (1024 px); spans azimuth
FOV_DIAG_DEG = 165.0

#: Nominal portrait mount (docs/scanner_geometry.md): columns are x_cam, y_cam, z_cam in head.
R_HEAD_FROM_CAMERA_NOMINAL = np.array([[0.0, 0.0, 1.0],
                                       [0.0, 1.0, 0.0],
                                       [-1.0, 0.0, 0.0]])


class CalibrationError(QuakeError):
    """A calibration file (or value) is missing, malformed or physically impossible."""


# --------------------------------------------------------------------------- rotations
def rodrigues(rotvec: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis · angle, radians)."""
    v = np.asarray(rotvec, dtype=float)
    a = float(np.linalg.norm(v))
    if a < 1e-15:
        return np.eye(3)
    k = v / a
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(a) * kx + (1.0 - math.cos(a)) * (kx @ kx)


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


# --------------------------------------------------------------------------- fisheye fit
def fit_fisheye_fov(width: int = CAMERA_WIDTH, height: int = CAMERA_HEIGHT,
                    fov_h_deg: float = FOV_H_DEG, fov_v_deg: float = FOV_V_DEG,
                    fov_diag_deg: float = FOV_DIAG_DEG) -> tuple[np.ndarray, np.ndarray]:
    """K (3x3) and D (k1..k4) of a Kannala-Brandt fisheye meeting the three FoV figures.

    Solves ρ(θ) = f θ + f k1 θ³ + f k2 θ⁵ through the half-width, half-height and
    half-diagonal conditions (module docstring); k3 = k4 = 0.
    """
    half = np.array([height / 2.0, width / 2.0, math.hypot(width / 2.0, height / 2.0)])
    th = np.radians([fov_v_deg / 2.0, fov_h_deg / 2.0, fov_diag_deg / 2.0])
    a = np.stack([th, th ** 3, th ** 5], axis=1)
    f, fk1, fk2 = np.linalg.solve(a, half)
    if not f > 0:
        raise CalibrationError("the field of view figures give no positive focal length")
    k = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    d = np.array([fk1 / f, fk2 / f, 0.0, 0.0])
    return k, d


def _theta_d(theta: np.ndarray, d: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return theta * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))


def _dtheta_d(theta: np.ndarray, d: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return 1.0 + t2 * (3 * d[0] + t2 * (5 * d[1] + t2 * (7 * d[2] + t2 * 9 * d[3])))


def theta_max(d: Sequence[float]) -> float:
    """Largest θ (rad, <= π) up to which θ_d(θ) keeps increasing: the invertible range."""
    d = np.asarray(d, dtype=float)
    th = np.linspace(0.0, math.pi, 20001)
    bad = np.nonzero(_dtheta_d(th, d) <= 0.0)[0]
    return float(th[bad[0] - 1]) if bad.size else math.pi


# --------------------------------------------------------------------------- dataclasses
@dataclasses.dataclass(frozen=True, eq=False)
class LrfCalibration:
    """Hokuyo UTM-30LX geometry (thesis Table 3.2; docs/scanner_geometry.md "LRF")."""
    steps: int = 1081
    front_step: int = 540
    steps_per_turn: int = 1440
    dmin_mm: int = 23
    dmax_mm: int = 30000
    offset_m: np.ndarray = dataclasses.field(default_factory=lambda: _readonly((0.0, 0.0, 0.0)))

    def step_angles(self) -> np.ndarray:
        """α per step (rad): (s - front_step) · 2π / steps_per_turn; α = 0 points up."""
        return (np.arange(self.steps) - self.front_step) * (2.0 * math.pi / self.steps_per_turn)

    def directions_head(self) -> np.ndarray:
        """(steps, 3) unit beam directions in the head frame: (sin α, 0, cos α)."""
        a = self.step_angles()
        return np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class CameraCalibration:
    """Wide-angle camera: fisheye intrinsics (cv2.fisheye), portrait mount, offset."""
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    rotation_head_from_camera: np.ndarray
    offset_m: np.ndarray
    model: str = "fisheye"

    @property
    def theta_max(self) -> float:
        """Largest ray angle from the optical axis the model maps one-to-one (rad)."""
        return theta_max(self.D)


@dataclasses.dataclass(frozen=True, eq=False)
class ServoCalibration:
    """Dynamixel MX-28: 0..4095 per turn; ψ = (position - zero) · 2π / positions_per_turn."""
    positions_per_turn: int = 4096
    zero_position: int = 0

    def angle_from_position(self, position) -> np.ndarray | float:
        return (np.asarray(position, dtype=float) - self.zero_position) * (2.0 * math.pi / self.positions_per_turn)

    def position_from_angle(self, angle_rad) -> np.ndarray | int:
        """Nearest servo position (modulo one turn) for a head angle."""
        p = np.rint(np.asarray(angle_rad, dtype=float) * self.positions_per_turn / (2.0 * math.pi)) + self.zero_position
        p = np.mod(p, self.positions_per_turn).astype(int)
        return int(p) if p.ndim == 0 else p


def _spot_tilt(spot) -> tuple[float, float]:
    """(roll, pitch) of a scan spot: ``tilt_roll``/``tilt_pitch`` or a ``tilt`` pair."""
    if hasattr(spot, "tilt_roll"):
        return float(spot.tilt_roll), float(spot.tilt_pitch)
    tilt = getattr(spot, "tilt", (0.0, 0.0))
    return float(tilt[0]), float(tilt[1])


def world_from_base(spot) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of T(location) · Rz(yaw) · Ry(pitch) · Rx(roll) for a scan spot."""
    roll, pitch = _spot_tilt(spot)
    r = rot_z(float(spot.yaw)) @ rot_y(pitch) @ rot_x(roll)
    return r, np.asarray(spot.location, dtype=float).reshape(3)


def world_from_head(spot, head_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the head frame at head angle ψ: world-from-base · Rz(ψ)."""
    r, t = world_from_base(spot)
    return r @ rot_z(float(head_angle_rad)), t


@dataclasses.dataclass(frozen=True, eq=False)
class ScannerCalibration:
    """The whole ``calibration.json`` (docs/scanner_geometry.md "Calibration file")."""
    lrf: LrfCalibration
    camera: CameraCalibration
    servo: ServoCalibration

    # -- poses ---------------------------------------------------------------------
    def camera_pose_world(self, spot, head_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_from_cam, centre_world) at a spot and head angle ψ.

        R = R_world_from_base · Rz(ψ) · R_head_from_camera;
        centre = location + R_world_from_base · Rz(ψ) · camera.offset_m.
        """
        r_wh, t = world_from_head(spot, head_angle_rad)
        return r_wh @ self.camera.rotation_head_from_camera, t + r_wh @ self.camera.offset_m

    def lrf_pose_world(self, spot, head_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_from_head, LRF optical centre in the world) at a spot and head angle."""
        r_wh, t = world_from_head(spot, head_angle_rad)
        return r_wh, t + r_wh @ self.lrf.offset_m

    # -- camera model ----------------------------------------------------------------
    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) unit ray directions in the camera frame (read-only, cached)."""
        return pixel_rays(self)

    def project(self, points_cam, backend: str = "numpy") -> np.ndarray:
        """Pixels (N, 2) = (column u, row v) of camera-frame points; see :func:`project`."""
        return project(self, points_cam, backend=backend)

    def unproject(self, pixels) -> np.ndarray:
        """Unit camera-frame directions (N, 3) of pixel coordinates (N, 2) = (u, v)."""
        return unproject(self, pixels)

    # -- file ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        c, l, s = self.camera, self.lrf, self.servo
        return {
            "format": FORMAT, "version": VERSION,
            "lrf": {"steps": l.steps, "front_step": l.front_step, "steps_per_turn": l.steps_per_turn,
                    "dmin_mm": l.dmin_mm, "dmax_mm": l.dmax_mm, "offset_m": [float(v) for v in l.offset_m]},
            "camera": {"width": c.width, "height": c.height, "model": c.model,
                       "K": [[float(v) for v in row] for row in c.K],
                       "D": [float(v) for v in c.D],
                       "rotation_head_from_camera": [[float(v) for v in row] for row in c.rotation_head_from_camera],
                       "offset_m": [float(v) for v in c.offset_m]},
            "servo": {"positions_per_turn": s.positions_per_turn, "zero_position": s.zero_position},
        }


def default_calibration(seed: int = 0, mount_error_deg: float = 0.3,
                        camera_offset_m: Sequence[float] = (0.05, 0.0, 0.06),
                        lrf_offset_m: Sequence[float] = (0.0, 0.0, 0.0)) -> ScannerCalibration:
    """The scanner as built: FoV-fitted fisheye, portrait mount with a seeded mounting error.

    The mounting error is a rotation of ``mount_error_deg`` about a random axis (drawn
    from ``seed``), applied in the camera frame: R_head_from_camera = R_nominal · R_err.
    It is the "few pixels of misregistration" between camera and LRF.
    """
    k, d = fit_fisheye_fov()
    rng = np.random.default_rng(seed)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    r = R_HEAD_FROM_CAMERA_NOMINAL @ rodrigues(axis * math.radians(mount_error_deg))
    cam = CameraCalibration(width=CAMERA_WIDTH, height=CAMERA_HEIGHT, K=_readonly(k), D=_readonly(d),
                            rotation_head_from_camera=_readonly(r), offset_m=_readonly(camera_offset_m))
    return ScannerCalibration(lrf=LrfCalibration(offset_m=_readonly(lrf_offset_m)), camera=cam,
                              servo=ServoCalibration())


# --------------------------------------------------------------------------- rays, projection
def _intrinsics(cal) -> tuple[float, float, float, float, float, np.ndarray]:
    cam = cal.camera if isinstance(cal, ScannerCalibration) else cal
    k = np.asarray(cam.K, dtype=float)
    return k[0, 0], k[1, 1], k[0, 2], k[1, 2], k[0, 1] / k[0, 0], np.asarray(cam.D, dtype=float)


def _unproject_normalised(xd: np.ndarray, yd: np.ndarray, d: np.ndarray, th_max: float) -> np.ndarray:
    """Exact inverse of the KB model: Newton on θ_d(θ) = r_d, then the unit ray."""
    rd = np.hypot(xd, yd)
    theta = np.minimum(rd, th_max)
    for _ in range(30):
        step = (_theta_d(theta, d) - rd) / _dtheta_d(theta, d)
        theta = np.clip(theta - step, 0.0, th_max)
        if np.max(np.abs(step)) < 1e-13:
            break
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(rd > 1e-15, np.sin(theta) / rd, 1.0)
    return np.stack([xd * s, yd * s, np.cos(theta)], axis=-1)


def unproject(cal, pixels) -> np.ndarray:
    """Unit camera-frame directions of pixel coordinates (..., 2) = (u column, v row)."""
    fx, fy, cx, cy, alpha, d = _intrinsics(cal)
    p = np.asarray(pixels, dtype=float)
    yd = (p[..., 1] - cy) / fy
    xd = (p[..., 0] - cx) / fx - alpha * yd
    return _unproject_normalised(xd, yd, d, theta_max(d))


@functools.lru_cache(maxsize=8)
def _pixel_rays_cached(width: int, height: int, k: tuple, d: tuple) -> np.ndarray:
    kk = np.array(k).reshape(3, 3)
    v, u = np.mgrid[0:height, 0:width].astype(float)
    cam = CameraCalibration(width, height, kk, np.array(d), np.eye(3), np.zeros(3))
    rays = unproject(cam, np.stack([u, v], axis=-1)).astype(np.float32)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rays.setflags(write=False)
    return rays


def pixel_rays(cal) -> np.ndarray:
    """(H, W, 3) float32 unit directions, camera frame, through every pixel centre.

    Pixel (row v, column u) has its centre at image coordinates (u, v) (OpenCV).  The
    directions come from the exact inverse of the Kannala-Brandt model (Newton, agrees
    with ``cv2.fisheye.undistortPoints`` to 1e-6 where that converges); they are cached
    per intrinsics and returned read-only.
    """
    cam = cal.camera if isinstance(cal, ScannerCalibration) else cal
    return _pixel_rays_cached(int(cam.width), int(cam.height),
                              tuple(float(v) for v in np.ravel(cam.K)), tuple(float(v) for v in np.ravel(cam.D)))


def ray_angles(cal) -> np.ndarray:
    """(H, W) angle θ (rad) of each pixel's ray from the optical axis (for cos⁴ vignetting)."""
    z = pixel_rays(cal)[..., 2].astype(float)
    return np.arccos(np.clip(z, -1.0, 1.0))


def project(cal, points_cam, backend: str = "numpy") -> np.ndarray:
    """Pixel coordinates (N, 2) = (u column, v row) of camera-frame points (N, 3).

    ``backend="numpy"`` evaluates the cv2.fisheye model directly (θ = atan2(r, z), so it
    is exact for any direction and about 20x faster than OpenCV, which also computes
    Jacobians); ``backend="cv2"`` calls ``cv2.fisheye.projectPoints``.  Points whose ray
    angle exceeds the model's invertible range (:func:`theta_max`, beyond the image
    corners) or at the centre give NaN.  Pixels outside [−0.5, W−0.5] x [−0.5, H−0.5] are
    returned as they are: the caller crops.
    """
    fx, fy, cx, cy, alpha, d = _intrinsics(cal)
    p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
    r = np.hypot(p[:, 0], p[:, 1])
    theta = np.arctan2(r, p[:, 2])
    bad = (theta > theta_max(d)) | ~np.isfinite(theta) | (np.linalg.norm(p, axis=1) == 0)
    if backend == "cv2":
        import cv2
        out = np.full((p.shape[0], 2), np.nan)
        ok = ~bad & (p[:, 2] > 0)
        if ok.any():
            k = np.array([[fx, alpha * fx, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
            ip, _ = cv2.fisheye.projectPoints(p[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, d,
                                              alpha=alpha)
            out[ok] = ip.reshape(-1, 2)
        bad = ~ok
    elif backend == "numpy":
        td = _theta_d(theta, d)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 1e-15, td / r, 1.0 / np.where(p[:, 2] != 0, p[:, 2], 1.0))
        xd, yd = p[:, 0] * s, p[:, 1] * s
        out = np.stack([fx * (xd + alpha * yd) + cx, fy * yd + cy], axis=1)
    else:
        raise ValueError(f"unknown projection backend {backend!r} (numpy, cv2)")
    out[bad] = np.nan
    return out


# --------------------------------------------------------------------------- file IO
def save_calibration(cal: ScannerCalibration, path: str | os.PathLike) -> Path:
    """Write ``calibration.json`` atomically (format quake-scanner-calibration, version 1)."""
    return write_json_atomic(path, cal.to_dict())


def _get(obj: dict, key: str, where: str, path) -> Any:
    if not isinstance(obj, dict):
        raise CalibrationError("must be an object", path=path, field=where)
    if key not in obj:
        raise CalibrationError("missing", path=path, field=f"{where}.{key}" if where else key)
    return obj[key]


def _int(obj, key, where, path, minimum=None) -> int:
    v = _get(obj, key, where, path)
    name = f"{where}.{key}"
    if isinstance(v, bool) or not isinstance(v, int):
        raise CalibrationError(f"must be an integer, got {v!r}", path=path, field=name)
    if minimum is not None and v < minimum:
        raise CalibrationError(f"must be >= {minimum}, got {v}", path=path, field=name)
    return v


def _array(obj, key, where, path, shape) -> np.ndarray:
    v = _get(obj, key, where, path)
    name = f"{where}.{key}"
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"must be numbers of shape {list(shape)}", path=path, field=name) from None
    if a.shape != tuple(shape):
        raise CalibrationError(f"must have shape {list(shape)}, got {list(a.shape)}", path=path, field=name)
    if not np.all(np.isfinite(a)):
        raise CalibrationError("must be finite numbers", path=path, field=name)
    a.setflags(write=False)
    return a


def calibration_from_dict(doc: Any, path: str | os.PathLike | None = None) -> ScannerCalibration:
    """Validate a parsed calibration document; errors name the path and the field."""
    if not isinstance(doc, dict):
        raise CalibrationError("must be a JSON object", path=path)
    if doc.get("format") != FORMAT:
        raise CalibrationError(f"must be {FORMAT!r}, got {doc.get('format')!r}", path=path, field="format")
    if doc.get("version") != VERSION:
        raise CalibrationError(f"unsupported version {doc.get('version')!r} (this reader knows {VERSION})",
                               path=path, field="version")
    lrf_d = _get(doc, "lrf", "", path)
    lrf = LrfCalibration(steps=_int(lrf_d, "steps", "lrf", path, 1),
                         front_step=_int(lrf_d, "front_step", "lrf", path, 0),
                         steps_per_turn=_int(lrf_d, "steps_per_turn", "lrf", path, 1),
                         dmin_mm=_int(lrf_d, "dmin_mm", "lrf", path, 0),
                         dmax_mm=_int(lrf_d, "dmax_mm", "lrf", path, 1),
                         offset_m=_array(lrf_d, "offset_m", "lrf", path, (3,)))
    if lrf.front_step >= lrf.steps:
        raise CalibrationError(f"must be < steps ({lrf.steps})", path=path, field="lrf.front_step")
    if lrf.dmax_mm <= lrf.dmin_mm:
        raise CalibrationError("must be > dmin_mm", path=path, field="lrf.dmax_mm")
    cam_d = _get(doc, "camera", "", path)
    model = _get(cam_d, "model", "camera", path)
    if model != "fisheye":
        raise CalibrationError(f"only 'fisheye' is supported, got {model!r}", path=path, field="camera.model")
    k = _array(cam_d, "K", "camera", path, (3, 3))
    if not (k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == 0 and k[2, 0] == 0 and k[2, 1] == 0
            and k[2, 2] == 1):
        raise CalibrationError("must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0",
                               path=path, field="camera.K")
    d = _array(cam_d, "D", "camera", path, (4,))
    r = _array(cam_d, "rotation_head_from_camera", "camera", path, (3, 3))
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-6) and abs(np.linalg.det(r) - 1.0) < 1e-6):
        raise CalibrationError("must be a rotation matrix (orthonormal, det +1)", path=path,
                               field="camera.rotation_head_from_camera")
    cam = CameraCalibration(width=_int(cam_d, "width", "camera", path, 1),
                            height=_int(cam_d, "height", "camera", path, 1), K=k, D=d,
                            rotation_head_from_camera=r, offset_m=_array(cam_d, "offset_m", "camera", path, (3,)),
                            model=model)
    if theta_max(d) < math.radians(10):
        raise CalibrationError("the distortion makes the model non-invertible within 10° of the axis",
                               path=path, field="camera.D")
    servo_d = _get(doc, "servo", "", path)
    servo = ServoCalibration(positions_per_turn=_int(servo_d, "positions_per_turn", "servo", path, 1),
                             zero_position=_int(servo_d, "zero_position", "servo", path, 0))
    if servo.zero_position >= servo.positions_per_turn:
        raise CalibrationError("must be < positions_per_turn", path=path, field="servo.zero_position")
    return ScannerCalibration(lrf=lrf, camera=cam, servo=servo)


def load_calibration(path: str | os.PathLike) -> ScannerCalibration:
    """Read and validate ``calibration.json``; :class:`CalibrationError` names path and field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError("calibration file not found", path=path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"cannot read: {e}", path=path) from None
    from .. import json_fields
    doc = json_fields.loads(text, path, CalibrationError)
    return calibration_from_dict(doc, path)
