"""Outcomes of a shaking, from recorded body transforms (thesis 3.6; pure numpy, no Blender).

Used for Blender's bake (``quake_addon.blender.recording``), the hazard
runs, and the web player's live simulation (``scripts/bench_player.py``).

Thresholds (:func:`object_outcomes`): ``slid`` when the centre of the
object's settled footprint (the body point under its centre of mass, at its
lowest level) moved more than :data:`SLIDE_THRESHOLD_M` (2 cm) horizontally
while the object was tilted less than :data:`SLIDE_MAX_TILT_DEG` (10
degrees), so tipping over does not count as sliding; ``toppled`` when its
final tilt from the settled up axis exceeds :data:`TOPPLE_DEG` (45 degrees);
``fell`` when the centre of mass dropped by more than half the object's
height, or its lowest point by more than :data:`FELL_DROP_M` (it left its
support); ``moved`` when some point of it moved more than
:data:`MOVED_THRESHOLD_M`.  Positions and quaternions [w, x, y, z] are in
scene axes (Z up).
"""
from __future__ import annotations

import numpy as np

from ..geometry import quat_to_matrix, yaw_of

SLIDE_THRESHOLD_M = 0.02
SLIDE_MAX_TILT_DEG = 10.0
TOPPLE_DEG = 45.0
FELL_DROP_M = 0.05
MOVED_THRESHOLD_M = 0.005


# --------------------------------------------------------------------------
# quaternion helpers (numpy, [w, x, y, z])
# --------------------------------------------------------------------------
def make_continuous(quats: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 so consecutive quaternions have a non-negative dot product."""
    q = np.array(quats, dtype=np.float64, copy=True)
    for t in range(1, len(q)):
        flip = np.einsum("oi,oi->o", q[t], q[t - 1]) < 0
        q[t, flip] *= -1
    return q


# --------------------------------------------------------------------------
# outcomes
# --------------------------------------------------------------------------
def body_points_world(positions: np.ndarray, quaternions: np.ndarray, points_local: np.ndarray) -> np.ndarray:
    """(T, 3), (T, 4), (K, 3) centre-of-mass-frame points -> (T, K, 3) world points."""
    r = quat_to_matrix(quaternions)
    return np.einsum("tij,kj->tki", r, points_local) + positions[:, None, :]


def max_point_displacement(positions: np.ndarray, quaternions: np.ndarray, points_local: np.ndarray,
                           ref: int = 0) -> float:
    """Largest distance any of the body's points moved from its place at row ``ref`` (m)."""
    w = body_points_world(positions, quaternions, points_local)
    return float(np.max(np.linalg.norm(w - w[ref][None], axis=-1)))


def tilt_deg(quaternions: np.ndarray, ref_quat: np.ndarray) -> np.ndarray:
    """Angle between the body's up axis now and at the reference orientation (degrees)."""
    r = quat_to_matrix(quaternions)
    r0 = quat_to_matrix(ref_quat)
    up_local = r0.T @ np.array([0.0, 0.0, 1.0])   # the local axis that pointed up when settled
    up_now = r @ up_local
    return np.degrees(np.arccos(np.clip(up_now[..., 2], -1.0, 1.0)))


def _yaw(q) -> float:
    return float(np.degrees(yaw_of(quat_to_matrix(q))))


def object_outcomes(positions: np.ndarray, quaternions: np.ndarray, points_local: list[np.ndarray],
                    com_local: np.ndarray, ids: list[str], names: list[str], dynamic: list[bool],
                    masses: list[float], initial_positions: np.ndarray | None = None,
                    initial_quaternions: np.ndarray | None = None) -> list[dict]:
    """Per-object results of the shaking; row 0 is the settled pose the shaking starts from.

    positions/quaternions (T, O, ...) of the Blender origins (centres of mass);
    points_local[o] (K, 3) collider corners / hull points in the
    centre-of-mass frame; com_local (O, 3) centre of mass in scene-model
    object space (to report scene-model origins); initial_* (O, ...) the
    scene-model pose before settling (for ``settle_displacement_m``).
    """
    out = []
    for o, ident in enumerate(ids):
        p, q, pts = positions[:, o], quaternions[:, o], points_local[o]
        world = body_points_world(p, q, pts)
        disp = np.linalg.norm(world - world[0][None], axis=-1)
        com_d = np.linalg.norm(p - p[0], axis=-1)
        horiz = np.linalg.norm(p[:, :2] - p[0, :2], axis=-1)
        tilt = tilt_deg(q, q[0])
        # sliding: the point of the body at the centre of its settled footprint, while nearly upright
        # (the centre of mass also moves when an object tips; the footprint centre barely does)
        r0 = quat_to_matrix(q[0])
        base_world0 = np.array([p[0, 0], p[0, 1], world[0, :, 2].min()])
        base = body_points_world(p, q, (r0.T @ (base_world0 - p[0]))[None])[:, 0]
        base_slide = np.linalg.norm(base[:, :2] - base[0, :2], axis=-1)
        upright = tilt < SLIDE_MAX_TILT_DEG
        height = float(world[0, :, 2].max() - world[0, :, 2].min())
        com_drop = float(p[0, 2] - p[-1, 2])
        low_drop = float(world[0, :, 2].min() - world[-1, :, 2].min())
        r_end = quat_to_matrix(q[-1])
        origin_end = p[-1] - r_end @ com_local[o]
        rec = {
            "id": ident, "name": names[o], "dynamic": bool(dynamic[o]), "mass_kg": float(masses[o]),
            "max_displacement_m": float(disp.max()),
            "max_com_displacement_m": float(com_d.max()),
            "max_horizontal_displacement_m": float(horiz.max()),
            "final_horizontal_displacement_m": float(horiz[-1]),
            "max_tilt_deg": float(tilt.max()), "final_tilt_deg": float(tilt[-1]),
            "height_m": height, "com_drop_m": com_drop, "lowest_point_drop_m": low_drop,
            "moved": bool(disp.max() > MOVED_THRESHOLD_M),
            "max_base_slide_m": float(base_slide[upright].max()) if upright.any() else 0.0,
            "slid": bool(np.any(base_slide[upright] > SLIDE_THRESHOLD_M)),
            "toppled": bool(tilt[-1] > TOPPLE_DEG),
            "fell": bool(com_drop > 0.5 * height or low_drop > FELL_DROP_M),
            "final_location": [float(x) for x in origin_end],
            "final_rotation": [float(x) for x in q[-1] / np.linalg.norm(q[-1])],
            "final_yaw_deg": _yaw(q[-1]),
            "yaw_change_deg": float((_yaw(q[-1]) - _yaw(q[0]) + 180.0) % 360.0 - 180.0),
        }
        if initial_positions is not None and initial_quaternions is not None:
            w0 = body_points_world(initial_positions[o][None], initial_quaternions[o][None], pts)[0]
            rec["settle_displacement_m"] = float(np.max(np.linalg.norm(world[0] - w0, axis=-1)))
        out.append(rec)
    return out


def outcome_counts(outcomes: list[dict]) -> dict:
    dyn = [o for o in outcomes if o["dynamic"]]
    return {"objects": len(outcomes), "dynamic": len(dyn), "fixed": len(outcomes) - len(dyn),
            "moved": sum(o["moved"] for o in dyn), "slid": sum(o["slid"] for o in dyn),
            "toppled": sum(o["toppled"] for o in dyn), "fell": sum(o["fell"] for o in dyn)}


