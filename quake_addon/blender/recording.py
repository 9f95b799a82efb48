"""Step the simulation, record trajectories, bake them as keyframes, judge each object (thesis 3.6).

Stepping vs baking.  Both ``scene.frame_set(f)`` frame by frame and
``bpy.ops.ptcache.bake_all`` (with the gravity handler) give bit-identical
trajectories (measured: 8 objects, 1921 frames: equal to the last bit).
Stepping is kept: it records the transforms in the same pass, 0.79 s against
1.15 s for baking plus a second pass over the cache to read them, and
``bake_to_keyframes`` fails headless anyway (blender-facts.md).

Recorded per frame and object: the world location of the Blender object's
origin, which :mod:`scene_build` puts at the centre of mass, and its rotation
quaternion [w, x, y, z] (signs made continuous, so interpolation never takes
the long way round).  They become LINEAR F-curve keys written with
``keyframe_points.foreach_set``; then the rigid-body world is disabled, so
the .blend and the glTF play the recorded motion (the rigid-body settings
stay on the objects for :func:`scene_build.write_back`).

Outcome thresholds (:func:`object_outcomes`): ``slid`` when the centre of
the object's settled footprint (the body point under its centre of mass, at
its lowest level) moved more than :data:`SLIDE_THRESHOLD_M` (2 cm)
horizontally while the object was tilted less than
:data:`SLIDE_MAX_TILT_DEG` (10 degrees), so tipping over does not count as
sliding; ``toppled`` when its final tilt from the settled up
axis exceeds :data:`TOPPLE_DEG` (45 degrees); ``fell`` when the centre of mass
dropped by more than half the object's height, or its lowest point by more
than :data:`FELL_DROP_M` (it left its support); ``moved`` when some point of
it moved more than :data:`MOVED_THRESHOLD_M`.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..atomic import atomic_path
from ..geometry import matrix_to_quat, quat_to_matrix, yaw_of
from .physics import GRAVITY, set_fcurve

SLIDE_THRESHOLD_M = 0.02
SLIDE_MAX_TILT_DEG = 10.0
TOPPLE_DEG = 45.0
FELL_DROP_M = 0.05
MOVED_THRESHOLD_M = 0.005
TRAJECTORY_FORMAT = "quake-trajectories"
TRAJECTORY_VERSION = 1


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
# stepping
# --------------------------------------------------------------------------
@dataclass
class Recording:
    """World transforms per simulation frame: frames (T,), positions (T, O, 3) m, quaternions (T, O, 4)."""

    frames: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    object_ids: list[str]
    wall_s: float = 0.0
    phase_wall_s: dict = field(default_factory=dict)

    def rows(self, first: int, last: int) -> slice:
        """Row slice of simulation frames first..last (inclusive)."""
        f0 = int(self.frames[0])
        return slice(first - f0, last - f0 + 1)


def step_and_record(scene, objects: list, frame_start: int, frame_end: int, *, phases=(), progress=None,
                    object_ids=None) -> Recording:
    """Step ``scene.frame_set`` over frame_start..frame_end and record the objects' world transforms.

    ``phases``: (name, first_frame, last_frame) triples for progress messages
    and per-phase wall times.  The gravity handler (physics.GravityDriver)
    must be active around this call.
    """
    objs = list(objects)
    n_frames = frame_end - frame_start + 1
    n_obj = len(objs)
    mats = np.empty((n_frames, n_obj, 4, 4), dtype=np.float64)
    phase_of = {}
    for name, first, last in phases:
        phase_of[first] = (name, first, last)
    wall = {}
    t_all = time.perf_counter()
    current = None
    t_phase = t_all
    for k, f in enumerate(range(frame_start, frame_end + 1)):
        if f in phase_of:
            now = time.perf_counter()
            if current is not None:
                wall[current] = now - t_phase
            current, first, last = phase_of[f]
            t_phase = now
            if progress:
                progress(f"{current}: frames {first}-{last} ({(last - first) / scene.render.fps:.1f} s)")
        scene.frame_set(f)
        for i, ob in enumerate(objs):
            mats[k, i] = ob.matrix_world   # mathutils rows -> numpy rows
    if current is not None:
        wall[current] = time.perf_counter() - t_phase
    positions = mats[:, :, :3, 3].copy()
    quats = make_continuous(matrix_to_quat(mats[:, :, :3, :3]))
    ids = list(object_ids) if object_ids is not None else [ob.name for ob in objs]
    return Recording(frames=np.arange(frame_start, frame_end + 1), positions=positions, quaternions=quats,
                     object_ids=ids, wall_s=time.perf_counter() - t_all, phase_wall_s=wall)


# --------------------------------------------------------------------------
# baking into keyframes
# --------------------------------------------------------------------------
def write_keyframes(objects: list, frames: np.ndarray, positions: np.ndarray, quaternions: np.ndarray) -> None:
    """LINEAR location / rotation_quaternion keys for each object (rows of positions/quaternions)."""
    frames = np.asarray(frames, dtype=np.float32)
    for i, ob in enumerate(objects):
        ob.rotation_mode = "QUATERNION"
        if ob.animation_data is None:
            ob.animation_data_create()
        action = bpy.data.actions.new(f"{ob.name}.quake")
        ob.animation_data.action = action
        for axis in range(3):
            fc = action.fcurve_ensure_for_datablock(ob, "location", index=axis, group_name="Object Transforms")
            set_fcurve(fc, frames, positions[:, i, axis])
        for axis in range(4):
            fc = action.fcurve_ensure_for_datablock(ob, "rotation_quaternion", index=axis,
                                                    group_name="Object Transforms")
            set_fcurve(fc, frames, quaternions[:, i, axis])


def disable_simulation(scene) -> None:
    """Turn the rigid-body world off so the keyframes drive the objects (settings stay for write-back)."""
    rbw = scene.rigidbody_world
    if rbw is not None:
        rbw.enabled = False
        rbw.point_cache.frame_end = max(rbw.point_cache.frame_end, scene.frame_end)


# --------------------------------------------------------------------------
# outcomes (pure numpy)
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


# --------------------------------------------------------------------------
# trajectories.npz
# --------------------------------------------------------------------------
def save_trajectories(path, *, times, frames, positions, quaternions, gravity, object_ids, names, dynamic,
                      masses, com_local, points_local, fps, shake_start_s, info: dict) -> Path:
    """Write ``trajectories.npz`` atomically.

    Arrays: times (T,) s of the experience (0 = first exported frame);
    frames (T,) experience frame numbers (1..T, the .blend's frames);
    positions (T, O, 3) centre-of-mass world positions (m, room frame);
    quaternions (T, O, 4) [w, x, y, z]; gravity (T, 3) effective gravity
    g - a_room applied on the step INTO each frame (m/s^2); room_acceleration
    (T, 3) that a_room (zero outside the shake); object_ids,
    names (O,) str; dynamic (O,) bool; masses (O,) kg; com_local (O, 3)
    centre of mass in scene-model object space (origin = p - R com);
    bounds_min / bounds_max (O, 3) collider bounds in the centre-of-mass
    frame; fps; shake_start_s (experience time at which motion sample 0
    starts acting); info_json (format, version, settings).
    """
    lo = np.array([np.min(p, axis=0) for p in points_local]).reshape(-1, 3)
    hi = np.array([np.max(p, axis=0) for p in points_local]).reshape(-1, 3)
    meta = dict(info, format=TRAJECTORY_FORMAT, version=TRAJECTORY_VERSION)
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, times=np.asarray(times, np.float64), frames=np.asarray(frames, np.int64),
                     positions=np.asarray(positions, np.float64), quaternions=np.asarray(quaternions, np.float64),
                     gravity=np.asarray(gravity, np.float64),
                     room_acceleration=GRAVITY[None, :] - np.asarray(gravity, np.float64), object_ids=np.array(object_ids, dtype=str),
                     names=np.array(names, dtype=str), dynamic=np.array(dynamic, dtype=bool),
                     masses=np.array(masses, np.float64), com_local=np.asarray(com_local, np.float64),
                     bounds_min=lo, bounds_max=hi, fps=np.float64(fps), shake_start_s=np.float64(shake_start_s),
                     info_json=np.array(json.dumps(meta)))
    return path


def load_trajectories(path) -> dict:
    """Read ``trajectories.npz`` into a dict of arrays (``info`` parsed from its JSON)."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["info"] = json.loads(str(d.pop("info_json")))
    return d


__all__ = ["Recording", "step_and_record", "write_keyframes", "disable_simulation", "object_outcomes",
           "outcome_counts", "max_point_displacement", "save_trajectories", "load_trajectories",
           "make_continuous", "SLIDE_THRESHOLD_M", "SLIDE_MAX_TILT_DEG", "TOPPLE_DEG",
           "FELL_DROP_M", "MOVED_THRESHOLD_M"]
