"""Geometry of the native LRF range grid (thesis 3.2.3; frames in ``docs/scanner_geometry.md``).

A spot's LRF data stay on their native grid: K scanlines (one per head angle ψ, measured by the
servo) x 1081 steps (beam angle α = (step − 540)·2π/1440).  Every 3D point is the range of one
measurement times the unit direction of its own beam, so no distance is ever resampled: the thesis
shows that resampling a distance image (linear or nearest) creates artifacts at edges (Fig. 3.15).
Equirectangular images of D, R or N (:func:`equirect_view`) are made for display only.

Conventions (metres, radians):

- beam in the head frame ``d = (sin α, 0, cos α)``; head-from-base ``Rz(ψ)``; the LRF centre sits at
  ``lrf_offset`` in the head frame;
- world-from-base ``T(location) · Rz(yaw) · Ry(pitch) · Rx(roll)`` (:func:`spot_pose_matrix`);
- ranges below ``DMIN_MM`` (23) are error codes (1 no object .. 5 other) and, with 0, invalid.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ..geometry import rot_x, rot_y, rot_z

STEPS = 1081
FRONT_STEP = 540
STEPS_PER_TURN = 1440
DMIN_MM = 23

__all__ = ["STEPS", "FRONT_STEP", "STEPS_PER_TURN", "DMIN_MM", "step_angles", "beam_directions",
           "spot_pose_matrix", "ray_origins", "grid_points", "valid_ranges", "is_full_turn",
           "front_half_mask", "equirect_directions", "equirect_view"]


def step_angles(steps: int = STEPS, front_step: int = FRONT_STEP, steps_per_turn: int = STEPS_PER_TURN) -> np.ndarray:
    """Beam angle α of every step (radians), α = (step − front_step) · 2π / steps_per_turn."""
    return (np.arange(steps, dtype=np.float64) - front_step) * (2.0 * math.pi / steps_per_turn)


def beam_directions(head_angles_rad, steps: int = STEPS, front_step: int = FRONT_STEP,
                    steps_per_turn: int = STEPS_PER_TURN) -> np.ndarray:
    """Unit beam directions (K, steps, 3) in the scanner base frame.

    ``Rz(ψ) · (sin α, 0, cos α) = (sin α cos ψ, sin α sin ψ, cos α)`` for each scanline's head angle
    ψ (radians, as measured by the servo, one per scanline) and each step's beam angle α.
    """
    psi = np.asarray(head_angles_rad, dtype=np.float64).reshape(-1)
    alpha = step_angles(steps, front_step, steps_per_turn)
    sa, ca = np.sin(alpha), np.cos(alpha)
    out = np.empty((psi.size, steps, 3), dtype=np.float64)
    out[..., 0] = np.cos(psi)[:, None] * sa[None, :]
    out[..., 1] = np.sin(psi)[:, None] * sa[None, :]
    out[..., 2] = ca[None, :]
    return out


def _get(pose, name, default=None):
    if isinstance(pose, Mapping):
        return pose.get(name, default)
    return getattr(pose, name, default)


def _angle(pose, name: str) -> float | None:
    v = _get(pose, name)
    if v is not None:
        return float(v)
    v = _get(pose, name + "_deg")
    return math.radians(float(v)) if v is not None else None


def spot_pose_matrix(spot_pose=None) -> np.ndarray:
    """World-from-base 4x4 matrix ``T(location) · Rz(yaw) · Ry(pitch) · Rx(roll)``.

    ``spot_pose`` is None (identity), a 4x4 matrix, a tuple ``(location, yaw, roll, pitch)``, or a
    mapping / object with ``location``
    (x, y, z metres), ``yaw`` and either ``tilt = (roll, pitch)`` or ``roll`` / ``pitch`` (radians;
    ``yaw_deg``, ``roll_deg``, ``pitch_deg``, ``tilt_deg`` are read as degrees).  Missing parts are 0.
    """
    if spot_pose is None:
        return np.eye(4)
    if isinstance(spot_pose, (list, tuple)) and len(spot_pose) == 4 and np.size(spot_pose[0]) == 3:
        loc, yaw, roll, pitch = spot_pose
        spot_pose = {"location": loc, "yaw": yaw, "roll": roll, "pitch": pitch}
    if isinstance(spot_pose, (np.ndarray, list, tuple)):
        m = np.asarray(spot_pose, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"spot pose matrix must be 4x4, got {m.shape}")
        return m
    loc = np.asarray(_get(spot_pose, "location", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
    yaw = _angle(spot_pose, "yaw") or 0.0
    roll, pitch = _angle(spot_pose, "roll"), _angle(spot_pose, "pitch")
    tilt = _get(spot_pose, "tilt")
    if tilt is None and _get(spot_pose, "tilt_deg") is not None:
        tilt = [math.radians(float(t)) for t in _get(spot_pose, "tilt_deg")]
    if tilt is not None:
        roll = float(tilt[0]) if roll is None else roll
        pitch = float(tilt[1]) if pitch is None else pitch
    m = np.eye(4)
    m[:3, :3] = rot_z(yaw) @ rot_y(pitch or 0.0) @ rot_x(roll or 0.0)
    m[:3, 3] = loc
    return m


def ray_origins(head_angles_rad, spot_pose=None, lrf_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Optical centre of the LRF for each scanline (K, 3), in the world (or base) frame."""
    psi = np.asarray(head_angles_rad, dtype=np.float64).reshape(-1)
    off = np.asarray(lrf_offset, dtype=np.float64).reshape(3)
    c, s = np.cos(psi), np.sin(psi)
    base = np.stack([c * off[0] - s * off[1], s * off[0] + c * off[1], np.full_like(psi, off[2])], axis=-1)
    m = spot_pose_matrix(spot_pose)
    return base @ m[:3, :3].T + m[:3, 3]


def valid_ranges(ranges_mm, dmin_mm: float = DMIN_MM) -> np.ndarray:
    """True where a range is a measurement: finite and >= DMIN (error codes 1..5 and 0 are not)."""
    r = np.asarray(ranges_mm)
    if np.issubdtype(r.dtype, np.floating):
        return np.isfinite(r) & (r >= dmin_mm)
    return r >= dmin_mm


def grid_points(ranges_mm, head_angles_rad, spot_pose=None, lrf_offset=(0.0, 0.0, 0.0),
                dmin_mm: float = DMIN_MM, front_step: int = FRONT_STEP,
                steps_per_turn: int = STEPS_PER_TURN) -> tuple[np.ndarray, np.ndarray]:
    """3D points of the native grid: ``P`` (K, steps, 3) metres and ``valid`` (K, steps) bool.

    ``ranges_mm`` (K, steps): integer ranges as sent, or filtered float ranges (mm).  A point is
    ``origin(ψ) + D · d(ψ, α)`` in the base frame, then moved to the world by ``spot_pose``
    (see :func:`spot_pose_matrix`).  Invalid points (codes < DMIN, zero, NaN) are NaN in ``P``.
    """
    r = np.asarray(ranges_mm)
    if r.ndim != 2:
        raise ValueError(f"ranges must be a (K, steps) grid, got shape {r.shape}")
    psi = np.asarray(head_angles_rad, dtype=np.float64).reshape(-1)
    if psi.size != r.shape[0]:
        raise ValueError(f"{psi.size} head angles for {r.shape[0]} scanlines")
    valid = valid_ranges(r, dmin_mm)
    d = np.where(valid, r.astype(np.float64) * 1e-3, np.nan)
    P = beam_directions(psi, r.shape[1], front_step, steps_per_turn)
    P *= d[..., None]
    P += ray_origins(psi, None, lrf_offset)[:, None, :]
    m = spot_pose_matrix(spot_pose)
    if not np.array_equal(m, np.eye(4)):
        P = P @ m[:3, :3].T + m[:3, 3]
    return P, valid


def is_full_turn(head_angles_rad, tolerance_steps: float = 1.5) -> bool:
    """True when the scanlines cover the whole turn (so the first and last rows are neighbours)."""
    psi = np.sort(np.mod(np.asarray(head_angles_rad, dtype=np.float64).reshape(-1), 2 * math.pi))
    if psi.size < 3:
        return False
    gaps = np.diff(np.concatenate([psi, psi[:1] + 2 * math.pi]))
    return bool(gaps.max() <= tolerance_steps * np.median(gaps))


def front_half_mask(head_angles_rad, steps: int = STEPS, front_step: int = FRONT_STEP) -> np.ndarray:
    """(K, steps) mask that keeps every direction once for a full turn: the steps with α >= 0.

    A 360° turn sees each direction twice: at head angle ψ with α > 0 and at ψ + 180° with −α.  The
    convention here (and in :func:`equirect_view`) keeps the front half-plane α >= 0; a scan that is
    not a full turn keeps everything.
    """
    k = np.asarray(head_angles_rad).reshape(-1).size
    mask = np.ones((k, steps), dtype=bool)
    if is_full_turn(head_angles_rad):
        mask[:, :front_step] = False
    return mask


def equirect_directions(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth θ (width,) and elevation φ (height,) of the pixel centres of an equirectangular view.

    Column 0 looks along base −x (θ = π) and θ decreases to the right, so the centre column looks
    along head angle 0 (+x) and the picture is not mirrored when seen from inside; row 0 is
    φ = +π/2 (up), the last row φ = −π/2.  The direction of (θ, φ) is
    ``(cos φ cos θ, cos φ sin θ, sin φ)`` in the base frame.
    """
    theta = math.pi - 2.0 * math.pi * (np.arange(width) + 0.5) / width
    phi = math.pi / 2 - math.pi * (np.arange(height) + 0.5) / height
    return theta, phi


def equirect_view(values, head_angles_rad, width: int = 1440, height: int = 720, fill=0,
                  front_step: int = FRONT_STEP, steps_per_turn: int = STEPS_PER_TURN) -> np.ndarray:
    """Equirectangular image of a grid (K, steps[, C]) by nearest lookup — for display only.

    Each pixel (θ, φ) (see :func:`equirect_directions`) takes the value of the measurement whose beam
    is nearest: the scanline with ψ nearest θ and the step with α = π/2 − φ (the front half-plane).
    Only where no scanline lies within 1.5 scanline spacings of θ (a scan of less than a full turn) is
    the back half-plane used: ψ nearest θ + π with α = −(π/2 − φ).  Directions no beam sees (the cone
    below the scanner, unscanned azimuths) get ``fill``.  Never use this image for 3D processing:
    nearest lookup duplicates and drops measurements (thesis 3.2.3, Fig. 3.15).
    """
    vals = np.asarray(values)
    psi = np.mod(np.asarray(head_angles_rad, dtype=np.float64).reshape(-1), 2 * math.pi)
    if vals.ndim < 2 or vals.shape[0] != psi.size:
        raise ValueError(f"values must be (K, steps[, C]) with K = {psi.size} head angles, got {vals.shape}")
    steps = vals.shape[1]
    theta, phi = equirect_directions(width, height)
    order = np.argsort(psi)
    sorted_psi = psi[order]
    spacing = float(np.median(np.diff(sorted_psi))) if psi.size > 1 else 2 * math.pi
    ext = np.concatenate([sorted_psi - 2 * math.pi, sorted_psi, sorted_psi + 2 * math.pi])
    ext_idx = np.concatenate([order, order, order])

    def nearest(targets):
        t = np.mod(targets, 2 * math.pi)
        j = np.clip(np.searchsorted(ext, t), 1, ext.size - 1)
        left_closer = (t - ext[j - 1]) <= (ext[j] - t)
        j = np.where(left_closer, j - 1, j)
        return ext_idx[j], np.abs(ext[j] - t) <= 1.5 * spacing

    row_f, ok_f = nearest(theta)
    row_b, ok_b = nearest(theta + math.pi)
    use_back = ~ok_f & ok_b
    row = np.where(use_back, row_b, row_f)
    col_ok = ok_f | ok_b
    a = (math.pi / 2 - phi) * (steps_per_turn / (2 * math.pi))           # |α| in steps, per row
    step = np.rint(front_step + np.where(use_back[None, :], -a[:, None], a[:, None])).astype(np.int64)
    ok = col_ok[None, :] & (step >= 0) & (step < steps)
    out = np.empty((height, width) + vals.shape[2:], dtype=vals.dtype)
    out[...] = fill
    rr = np.broadcast_to(row[None, :], (height, width))
    out[ok] = vals[rr[ok], step[ok]]
    return out
