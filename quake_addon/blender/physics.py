"""Rigid-body world and the inertial force of the shaking room (thesis 3.1.1, 3.5.1).

The room is treated as an inertial frame accelerated with the ground: rather
than moving the floor, every object feels the effective gravity
``g - a_room(t)`` (the inertial force ``-m a_room`` added to its weight).
This keeps the room static (static lighting, a fixed camera) and the
simulation stable, as the thesis argues.

How Blender applies it.  Blender steps Bullet once per frame change, with
``substeps_per_frame`` internal steps, and reads ``scene.gravity`` once at
the start of that frame step: gravity is piecewise constant per FRAME, not
per substep.  So the sub-frame detail of the motion cannot reach the bodies
whatever the motion's rate; the right motion rate is the frame rate ``fps``,
obtained with the motion chain's own polyphase anti-aliased resampling
(:func:`quake_addon.seismic.motion.resample`) when the motion file has
another rate (what is lost: content above fps / 2, 30 Hz at 60 fps, far above
the 0.1-10 Hz where strong-motion energy lies).  The step into frame
``S + j + 1`` (``S`` = shake start) uses motion sample ``j``, a zero-order
hold: the bodies see the acceleration half a frame late (8 ms at 60 fps).

Settings: ``sim_rate_hz = fps * substeps`` (default 60 x 2 = 120 Hz; 120 x 1
gives the same rate with a finer gravity update), ``time_scale`` 1,
``solver_iterations`` (Bullet's sequential-impulse iterations) default 100,
not Blender's 10: measured at 120 Hz, 10 s of plain gravity after settling,
a 0.05 x 0.05 x 0.4 m ornament crept 2-5 mm with 10 iterations (boxes 0.1-0.4
mm, a 3-box stack 2.5 mm), 0.2-0.5 mm with 50-60, 0.02 mm with 80 and
nothing measurable with 100; more substeps help far less (10 x 10 at 600 Hz
still left 1.1 mm).  Collision margins and split impulse changed nothing
(box-box contacts ignore the margin; split impulse only acts beyond 4 cm of
penetration).  The unconverged solver leaves a small tangential velocity at
every step, a creep the shaking would otherwise add to every object.

Determinism: gravity is set from Python in a ``frame_change_pre`` handler
(blender-facts.md: keyframed gravity races, on random frames Bullet steps
with the neighbouring frame's value).  The handler is registered by
:class:`GravityDriver` and always removed.  Gravity keyframes are written
only afterwards, for artists to see (:func:`keyframe_gravity`).

Timeline (:class:`Timeline`), in simulation frames starting at 1:
``settle`` (plain gravity, the scanned poses drop into contact), then
``stability`` (plain gravity, the no-excitation check of
``rest_max_displacement_mm``), then ``shake``.  The point cache covers all.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import bpy
import numpy as np

from ..errors import UsageError
from ..seismic.motion import Motion, resample
from .scene_build import ensure_rigidbody_world

G = 9.81  # m/s^2, Blender's default gravity (standard gravity 9.80665 differs by 0.03 %)
GRAVITY = np.array([0.0, 0.0, -G])
SPLIT_IMPULSE = False


@dataclass
class SimSettings:
    """Simulation parameters (see module docstring)."""

    fps: int = 60
    substeps: int = 2
    solver_iterations: int = 100
    settle_s: float = 2.0
    stability_s: float = 10.0
    lead_in_s: float = 1.0    # quiet seconds before the shaking kept in the experience

    @property
    def sim_rate_hz(self) -> float:
        return float(self.fps * self.substeps)

    def validate(self) -> None:
        if int(self.fps) != self.fps or not (24 <= self.fps <= 480):
            raise UsageError(f"fps must be an integer in 24..480, got {self.fps}")
        if int(self.substeps) != self.substeps or not (1 <= self.substeps <= 100):
            raise UsageError(f"substeps must be an integer in 1..100, got {self.substeps}")
        if int(self.solver_iterations) != self.solver_iterations or not (1 <= self.solver_iterations <= 1000):
            raise UsageError(f"solver_iterations must be an integer in 1..1000, got {self.solver_iterations}")
        for name in ("settle_s", "stability_s", "lead_in_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UsageError(f"{name} must be a non-negative number of seconds, got {v}")
        if self.lead_in_s > self.settle_s + self.stability_s:
            raise UsageError("lead_in_s cannot exceed settle_s + stability_s")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sim_rate_hz"] = self.sim_rate_hz
        return d


@dataclass
class Timeline:
    """Simulation frame numbers of the phases (frame 1 = the scene-model poses, t = 0)."""

    fps: int
    settle_frames: int
    stability_frames: int
    shake_frames: int
    lead_in_frames: int
    frame_start: int = 1

    @classmethod
    def make(cls, settings: SimSettings, shake_frames: int) -> "Timeline":
        f = settings.fps
        return cls(fps=f, settle_frames=int(round(settings.settle_s * f)),
                   stability_frames=int(round(settings.stability_s * f)), shake_frames=int(shake_frames),
                   lead_in_frames=int(round(settings.lead_in_s * f)))

    @property
    def settle_end(self) -> int:
        """Last settle frame = first frame of the stability window (its reference pose)."""
        return self.frame_start + self.settle_frames

    @property
    def shake_start(self) -> int:
        """The settled pose the shaking starts from; sample 0 acts on the step into shake_start + 1."""
        return self.settle_end + self.stability_frames

    @property
    def frame_end(self) -> int:
        return self.shake_start + self.shake_frames

    @property
    def export_start(self) -> int:
        """First simulation frame of the experience (lead-in before the shake)."""
        return self.shake_start - self.lead_in_frames

    @property
    def n_frames(self) -> int:
        return self.frame_end - self.frame_start + 1

    def to_dict(self) -> dict:
        return {"fps": self.fps, "frame_start": self.frame_start, "settle_end": self.settle_end,
                "shake_start": self.shake_start, "frame_end": self.frame_end, "export_start": self.export_start,
                "settle_frames": self.settle_frames, "stability_frames": self.stability_frames,
                "shake_frames": self.shake_frames, "lead_in_frames": self.lead_in_frames}


def acceleration_at_fps(motion: Motion, fps: int) -> np.ndarray:
    """The room acceleration (N, 3) m/s^2 at ``fps``: as stored when the rates match, else
    resampled with the motion chain's polyphase anti-aliasing filter."""
    if abs(motion.rate_hz - fps) < 1e-9:
        return np.asarray(motion.acceleration, dtype=np.float64)
    return resample(np.asarray(motion.acceleration, dtype=np.float64), motion.rate_hz, float(fps))


def gravity_table(timeline: Timeline, accel: np.ndarray) -> np.ndarray:
    """Effective gravity per simulation frame, indexed by frame number (row f: the step into f).

    ``g`` everywhere, ``g - a_room[j]`` on the step into ``shake_start + 1 + j``.
    """
    table = np.tile(GRAVITY, (timeline.frame_end + 1, 1))
    n = timeline.shake_frames
    s = timeline.shake_start + 1
    table[s:s + n] = GRAVITY[None, :] - np.asarray(accel[:n], dtype=np.float64)
    return table


def setup_world(scene, settings: SimSettings, timeline: Timeline):
    """Rigid-body world: time scale 1, substeps, iterations, point cache over the whole timeline."""
    settings.validate()
    scene.render.fps = int(settings.fps)
    scene.render.fps_base = 1.0
    rbw = ensure_rigidbody_world(scene)
    rbw.enabled = True
    rbw.time_scale = 1.0
    rbw.substeps_per_frame = int(settings.substeps)
    rbw.solver_iterations = int(settings.solver_iterations)
    rbw.use_split_impulse = SPLIT_IMPULSE
    cache = rbw.point_cache
    cache.frame_start = timeline.frame_start
    cache.frame_end = timeline.frame_end      # default 250: past it the simulation freezes
    scene.frame_start = timeline.frame_start
    scene.frame_end = timeline.frame_end
    scene.use_gravity = True
    scene.gravity = GRAVITY
    return rbw


class GravityDriver:
    """Context manager: a ``frame_change_pre`` handler setting ``scene.gravity = table[frame]``.

    Works for stepping with ``scene.frame_set`` and for ``ptcache.bake_all``
    alike; the handler is removed on exit whatever happens.
    """

    def __init__(self, scene, table: np.ndarray):
        self.scene_name = scene.name
        self.table = np.asarray(table, dtype=np.float64)
        self._handler = None

    def gravity_for(self, frame: int) -> np.ndarray:
        return self.table[min(max(int(frame), 0), len(self.table) - 1)]

    def __enter__(self) -> "GravityDriver":
        def handler(scene, depsgraph=None):
            if scene.name == self.scene_name:
                scene.gravity = self.gravity_for(scene.frame_current)
        self._handler = handler
        bpy.app.handlers.frame_change_pre.append(handler)
        return self

    def __exit__(self, *exc) -> None:
        handlers = bpy.app.handlers.frame_change_pre
        while self._handler in handlers:
            handlers.remove(self._handler)
        self._handler = None


def keyframe_gravity(scene, gravity: np.ndarray, frames: np.ndarray) -> None:
    """Keyframe ``scene.gravity`` (for artists to see the shaking in the graph editor).

    Call only after simulating: keyframed gravity is not what drives the
    physics (its evaluation races with the simulation step).
    """
    frames = np.asarray(frames, dtype=np.float32)
    if scene.animation_data is None:
        scene.animation_data_create()
    if scene.animation_data.action is None:
        scene.animation_data.action = bpy.data.actions.new(f"{scene.name}.gravity")
    action = scene.animation_data.action
    for axis in range(3):
        fc = action.fcurve_ensure_for_datablock(scene, "gravity", index=axis, group_name="Gravity")
        set_fcurve(fc, frames, gravity[:, axis])


INTERPOLATION_LINEAR = 1  # enum index of 'LINEAR' in Keyframe.interpolation


def set_fcurve(fc, frames: np.ndarray, values: np.ndarray) -> None:
    """Replace an F-curve's keys with (frames, values), linear interpolation, via foreach_set."""
    n = len(frames)
    fc.keyframe_points.clear()
    fc.keyframe_points.add(n)
    co = np.empty(2 * n, dtype=np.float32)
    co[0::2] = frames
    co[1::2] = values
    fc.keyframe_points.foreach_set("co", co)
    fc.keyframe_points.foreach_set("interpolation", np.full(n, INTERPOLATION_LINEAR, dtype=np.int32))
    fc.update()


__all__ = ["G", "GRAVITY", "SimSettings", "Timeline", "acceleration_at_fps", "gravity_table", "setup_world",
           "GravityDriver", "keyframe_gravity", "set_fcurve"]
