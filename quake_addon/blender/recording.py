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

Outcomes (moved / slid / toppled / fell) are judged by the bpy-free
:mod:`quake_addon.experience.outcomes`.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import bpy
import numpy as np

from ..atomic import atomic_path
from ..experience.outcomes import (FELL_DROP_M, MOVED_THRESHOLD_M, SLIDE_MAX_TILT_DEG, SLIDE_THRESHOLD_M,  # noqa: F401
                                   TOPPLE_DEG, body_points_world, make_continuous, max_point_displacement,
                                   object_outcomes, outcome_counts, tilt_deg)
from ..geometry import matrix_to_quat
from .physics import GRAVITY, set_fcurve

TRAJECTORY_FORMAT = "quake-trajectories"
TRAJECTORY_VERSION = 1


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
