"""One build run: scene model + motion -> simulated, recorded, exported experience (thesis 3.5.1, 3.6).

:func:`run_build` builds the rigid-body scene, lets it settle under plain
gravity, checks that it stays at rest with no excitation, shakes it with the
room's inertial force, records every object, bakes the motion into keyframes
and writes, into ``out_dir``:

* ``experience.blend``: the scene with the recorded motion as keyframes
  (rigid-body world disabled; settings kept for write-back), frame 1 =
  experience time 0, gravity keyframed for reference;
* ``experience.glb``: the same as one glTF animation with OMI physics;
* ``trajectories.npz``: see :func:`recording.save_trajectories` (the audio
  layer's input: impacts are found from these velocities);
* ``summary.json``: see :data:`SUMMARY_FORMAT` and :func:`run_build`.

Every file is written to a temporary name and renamed; summary.json last, so
its presence means the run completed.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import bpy
import numpy as np

from ..atomic import atomic_path, write_json_atomic
from ..errors import UsageError
from ..scene_model import BoxCollider, load_scene_model
from ..seismic.motion import load_motion
from . import recording
from .export_gltf import export_glb
from .physics import GravityDriver, SimSettings, Timeline, acceleration_at_fps, gravity_table, keyframe_gravity, setup_world
from .scene_build import ANGULAR_DAMPING, COLLISION_MARGIN_M, LINEAR_DAMPING, build_scene

SUMMARY_FORMAT = "quake-build-summary"
SUMMARY_VERSION = 1
REST_TARGET_MM = 1.0
# Solver iterations are multiplied by REST_ITERATION_FACTOR (up to REST_MAX_ITERATIONS) while the 10 s rest check
# fails.  Measured on `quake world office` (10 s of plain gravity after a 2 s settle, 120 Hz): 100 iterations
# 4.38 mm (desk_2, four 5 cm legs; chairs 2.8-3.3 mm), 200 iterations 0.55 mm, 300 0.60 mm; 4 substeps x 100
# still 4.1 mm.  A longer settle does not help: the creep is not a late settling but a slow walk that starts
# after 2-4 s and grows (desk_2: 0.04 mm at 4 s, 1.3 mm at 8 s, 3.8 mm at 12 s with 100 iterations).
REST_ITERATION_FACTOR = 2
REST_MAX_ITERATIONS = 400
FILES = {"blend": "experience.blend", "glb": "experience.glb", "trajectories": "trajectories.npz",
         "summary": "summary.json"}


def _body_points(so, com: np.ndarray) -> np.ndarray:
    """Collider corners / hull points in the centre-of-mass frame (the Blender object's frame)."""
    pts = [p.corners() if isinstance(p, BoxCollider) else np.asarray(p.points, float) for p in so.colliders]
    return np.concatenate(pts) - com


def save_blend(path) -> Path:
    """Save the open file to ``path`` atomically (temporary name, then rename; no .blend1 backups)."""
    path = Path(path)
    bpy.context.preferences.filepaths.save_version = 0
    with atomic_path(path) as tmp:
        tmp.unlink()  # Blender writes the file itself; an existing empty file would become a backup
        bpy.ops.wm.save_as_mainfile(filepath=str(tmp), check_existing=False, compress=True)
    return path


def run_build(scene_folder, motion_npz, out_dir, *, fps: int = 60, substeps: int = 2, solver_iterations: int = 100,
              settle_s: float = 2.0, stability_s: float = 10.0, duration_s: float | None = None,
              lead_in_s: float = 1.0, auto_iterations: bool = True, camera: bool = True, reset: bool = True, progress=print) -> dict:
    """Build, settle, check rest, shake, record and export one experience; return the summary dict.

    Args:
        scene_folder: scene-model folder (``scene.json`` + meshes).
        motion_npz: motion file from ``quake motion`` (``load_motion``).
        out_dir: output folder (created).
        fps, substeps, solver_iterations: rigid-body world; simulation rate
            fps x substeps (default 120 Hz); the motion is applied per frame
            (physics module docstring).
        settle_s: plain gravity first, so scanned poses come to rest.
        auto_iterations: when the rest check fails, rerun settle + check with
            the solver iterations doubled (up to REST_MAX_ITERATIONS) and shake
            with the count that passed; ``simulation.solver_iterations`` is the
            count used, ``solver_iterations_requested`` / ``rest_attempts`` the history.
        stability_s: more plain gravity; the worst displacement of any
            object point in it is ``rest_max_displacement_mm`` (target < 1 mm).
        duration_s: shake only the first ``duration_s`` of the motion
            (default: all of it).
        lead_in_s: quiet seconds before the shake kept at the start of the
            exported experience.
        camera: add a preview camera at the first scan spot.
        reset: start from an empty factory scene (see ``build_scene``).
        progress: callable taking one message per phase (``print``; None: silent).

    Returns the summary (also written to ``summary.json``):
        ``format``/``version``; ``scene``, ``motion`` (input paths);
        ``quake``: achieved_intensity, achieved_class, target_intensity,
        scale_factor, pga_m_s2, motion_rate_hz, duration_s (shaken);
        ``simulation``: fps, substeps, solver_iterations, sim_rate_hz,
        settle_s, stability_s, lead_in_s, collision_margin_m, damping,
        timeline (frame numbers), wall_s per phase, x_realtime;
        ``experience``: frames, duration_s, shake_start_s (experience time
        at which the motion's t = 0 starts acting), fps;
        ``rest_max_displacement_mm``, ``rest_ok`` (< 1 mm), ``rest_worst_object``;
        ``objects``: per object id, name, dynamic, mass_kg,
        max_displacement_m (largest move of any collider point from the
        settled pose), max_com_displacement_m, max/final horizontal
        displacement (centre of mass), max_base_slide_m (footprint centre
        while tilted < 10 degrees), max/final tilt, moved (> 5 mm), slid
        (base slide > 2 cm), toppled (final tilt > 45 degrees), fell (centre
        of mass dropped > half the height or lowest point > 5 cm),
        final_location / final_rotation (scene-model pose), final_yaw_deg,
        yaw_change_deg, settle_displacement_m, rest_displacement_mm;
        ``counts``: objects, dynamic, fixed, moved, slid, toppled, fell;
        ``files``: output paths; ``impacts``: None and ``sounds_played``:
        None (filled by the audio layer).
    """
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    scene_folder, out_dir = Path(scene_folder), Path(out_dir)
    settings = SimSettings(fps=fps, substeps=substeps, solver_iterations=solver_iterations, settle_s=settle_s,
                           stability_s=stability_s, lead_in_s=lead_in_s)
    settings.validate()
    model = load_scene_model(scene_folder)
    motion = load_motion(motion_npz)
    accel = acceleration_at_fps(motion, fps)
    if duration_s is not None:
        n = int(round(duration_s * fps))
        if not (0 < n <= len(accel)):
            raise UsageError(f"duration {duration_s:g} s must be positive and at most the motion's "
                             f"{len(accel) / fps:.2f} s")
        accel = accel[:n]
    out_dir.mkdir(parents=True, exist_ok=True)

    built = build_scene(model, scene_folder, camera=camera, reset=reset)
    scene = bpy.context.scene
    ids = [so.id for so in model.objects]
    objs = [built["objects"][i] for i in ids]
    dynamic = [not so.fixed for so in model.objects]
    coms = np.array([built["com"][i] for i in ids]).reshape(-1, 3)
    points = [_body_points(so, built["com"][so.id]) for so in model.objects]
    masses = [so.effective_mass for so in model.objects]
    say(f"build: {len(ids)} objects ({sum(dynamic)} dynamic), {len(built['room_colliders'])} room colliders, "
        f"{len(model.lights)} lights")

    tl = Timeline.make(settings, len(accel))
    rbw = setup_world(scene, settings, tl)
    table = gravity_table(tl, accel)
    say(f"simulate: {tl.n_frames} frames at {fps} fps x {substeps} substeps = {settings.sim_rate_hz:g} Hz "
        f"(settle {tl.settle_frames}, stability {tl.stability_frames}, shake {tl.shake_frames})")
    phases = [("settle", tl.frame_start, tl.settle_end), ("stability", tl.settle_end + 1, tl.shake_start),
              ("shake", tl.shake_start + 1, tl.frame_end)]
    phases = [p for p in phases if p[2] >= p[1]]
    rest_phases = [p for p in phases if p[0] != "shake"]
    shake_phases = [p for p in phases if p[0] == "shake"]

    def rest_check(rec_rest):
        rows = rec_rest.rows(tl.settle_end, tl.shake_start)
        mm = [1000.0 * recording.max_point_displacement(rec_rest.positions[rows, o], rec_rest.quaternions[rows, o],
                                                        points[o]) if dynamic[o] else 0.0 for o in range(len(ids))]
        return mm, max(mm, default=0.0)

    # Settle + no-excitation check, escalating the solver iterations while the check fails (REST_ITERATION_STEPS):
    # the creep at rest is Bullet's unconverged sequential-impulse solver on multi-contact bodies (four-legged
    # desks and chairs: 16 contact points on one compound), and it is there during the shaking too.
    t_sim = time.perf_counter()
    iters = int(settings.solver_iterations)
    rest_attempts = []
    probe_wall = 0.0
    with GravityDriver(scene, table):
        while True:
            rbw.solver_iterations = iters          # RNA update marks the point cache outdated: a fresh start
            rec_rest = recording.step_and_record(scene, objs, tl.frame_start, tl.shake_start, phases=rest_phases,
                                                 progress=say, object_ids=ids)
            rest_mm, rest_max = rest_check(rec_rest)
            rest_attempts.append({"solver_iterations": iters, "rest_max_displacement_mm": rest_max})
            if rest_max < REST_TARGET_MM or not auto_iterations or iters >= REST_MAX_ITERATIONS:
                break
            probe_wall += rec_rest.wall_s
            new_iters = min(REST_MAX_ITERATIONS, iters * REST_ITERATION_FACTOR)
            say(f"rest check: {rest_max:.3f} mm with {iters} solver iterations, retrying with {new_iters}")
            iters = new_iters
        if shake_phases:
            rec_shake = recording.step_and_record(scene, objs, tl.shake_start + 1, tl.frame_end, phases=shake_phases,
                                                  progress=say, object_ids=ids)
            rec = recording.Recording(
                frames=np.concatenate([rec_rest.frames, rec_shake.frames]),
                positions=np.concatenate([rec_rest.positions, rec_shake.positions]),
                quaternions=recording.make_continuous(np.concatenate([rec_rest.quaternions, rec_shake.quaternions])),
                object_ids=ids, wall_s=rec_rest.wall_s + rec_shake.wall_s,
                phase_wall_s={**rec_rest.phase_wall_s, **rec_shake.phase_wall_s})
        else:
            rec = rec_rest
    rec.phase_wall_s["rest_retries"] = probe_wall
    settings.solver_iterations = iters
    sim_wall = time.perf_counter() - t_sim
    sim_seconds = (tl.n_frames - 1) / fps

    worst = ids[int(np.argmax(rest_mm))] if rest_mm and rest_max > 0 else None
    say(f"rest check: worst displacement {rest_max:.3f} mm over {stability_s:g} s"
        + (f" ({worst})" if worst else "") + f", {iters} solver iterations"
        + (" ok" if rest_max < REST_TARGET_MM else " ABOVE 1 mm"))

    # outcomes of the shaking, from the settled pose
    srows = rec.rows(tl.shake_start, tl.frame_end)
    names = [so.name for so in model.objects]
    outcomes = recording.object_outcomes(rec.positions[srows], rec.quaternions[srows], points, coms, ids, names,
                                         dynamic, masses, initial_positions=rec.positions[0],
                                         initial_quaternions=rec.quaternions[0])
    for o, out in enumerate(outcomes):
        out["rest_displacement_mm"] = rest_mm[o]
    counts = recording.outcome_counts(outcomes)
    say(f"outcomes: {counts['moved']} moved, {counts['slid']} slid, {counts['toppled']} toppled, "
        f"{counts['fell']} fell (of {counts['dynamic']} dynamic)")

    # the experience: lead-in + shake, renumbered to frames 1..T
    erows = rec.rows(tl.export_start, tl.frame_end)
    exp_frames = np.arange(1, erows.stop - erows.start + 1)
    times = (exp_frames - 1) / fps
    shake_start_s = tl.lead_in_frames / fps
    gravity = table[tl.export_start:tl.frame_end + 1]
    t_bake = time.perf_counter()
    dyn_idx = [o for o in range(len(ids)) if dynamic[o]]
    recording.write_keyframes([objs[o] for o in dyn_idx], exp_frames, rec.positions[erows][:, dyn_idx],
                              rec.quaternions[erows][:, dyn_idx])
    recording.disable_simulation(scene)
    keyframe_gravity(scene, gravity, exp_frames)
    scene.frame_start, scene.frame_end = 1, int(exp_frames[-1])
    scene.frame_set(1)
    bake_wall = time.perf_counter() - t_bake
    say(f"bake: {len(dyn_idx)} objects x {len(exp_frames)} keyframes in {bake_wall:.2f} s")

    paths = {k: out_dir / v for k, v in FILES.items()}
    info = motion.info
    quake = {"achieved_intensity": info.get("achieved_intensity"), "achieved_class": info.get("achieved_class"),
             "achieved_intensity_raw": info.get("achieved_intensity_raw"),
             "target_intensity": info.get("target_intensity"), "scale_factor": info.get("scale_factor"),
             "pga_m_s2": float(np.max(np.linalg.norm(accel, axis=1))) if len(accel) else 0.0,
             "motion_rate_hz": motion.rate_hz, "duration_s": len(accel) / fps,
             "record": info.get("record"),
             # the room's storey: 1 and no building = on the ground, shaken with the ground's motion
             "storey": info.get("storey", 1), "building": info.get("building"),
             "floor_intensity": info.get("floor_intensity", info.get("achieved_intensity")),
             "floor_class": info.get("floor_class", info.get("achieved_class"))}
    experience = {"frames": int(len(exp_frames)), "fps": fps, "duration_s": float(times[-1]),
                  "shake_start_s": shake_start_s, "frame_of_time": "frame = 1 + round(t * fps)"}
    extras = {"quake": {"shake_start_s": shake_start_s, "fps": fps,
                        "achieved_intensity": quake["achieved_intensity"], "scale_factor": quake["scale_factor"],
                        "note": "animation time 0 = experience start; the room is an inertial frame "
                                "(effective gravity g - a_room), so the room does not move"}}
    t_exp = time.perf_counter()
    export_glb(paths["glb"], scene=scene, extras=extras,
               recorded={"names": [ids[o] for o in dyn_idx], "times": times,
                         "positions": rec.positions[erows][:, dyn_idx],
                         "quaternions": rec.quaternions[erows][:, dyn_idx]})
    glb_wall = time.perf_counter() - t_exp
    say(f"export: {paths['glb'].name} {paths['glb'].stat().st_size / 1e6:.2f} MB in {glb_wall:.1f} s")
    recording.save_trajectories(
        paths["trajectories"], times=times, frames=exp_frames, positions=rec.positions[erows],
        quaternions=rec.quaternions[erows], gravity=gravity, object_ids=ids, names=names, dynamic=dynamic,
        masses=masses, com_local=coms, points_local=points, fps=fps, shake_start_s=shake_start_s,
        info={"settings": settings.to_dict(), "timeline": tl.to_dict()})
    save_blend(paths["blend"])
    say(f"saved: {paths['blend'].name}, {paths['trajectories'].name}")

    summary = {
        "format": SUMMARY_FORMAT, "version": SUMMARY_VERSION,
        "scene": str(scene_folder), "motion": str(motion_npz),
        "quake": quake,
        "simulation": dict(settings.to_dict(), collision_margin_m=COLLISION_MARGIN_M,
                           solver_iterations_requested=int(solver_iterations), rest_attempts=rest_attempts,
                           damping={"linear": LINEAR_DAMPING, "angular": ANGULAR_DAMPING},
                           timeline=tl.to_dict(), simulated_s=sim_seconds,
                           wall_s={"simulate": sim_wall, **rec.phase_wall_s, "bake": bake_wall, "export_glb": glb_wall,
                                   "total": time.perf_counter() - t_start},
                           x_realtime=sim_seconds / sim_wall if sim_wall > 0 else math.inf),
        "experience": experience,
        "rest_max_displacement_mm": rest_max, "rest_ok": rest_max < REST_TARGET_MM, "rest_worst_object": worst,
        "objects": outcomes, "counts": counts,
        "files": {k: str(p) for k, p in paths.items()},
        "impacts": None, "sounds_played": None,
    }
    write_json_atomic(paths["summary"], summary)
    say(f"done in {summary['simulation']['wall_s']['total']:.1f} s "
        f"(simulation {summary['simulation']['x_realtime']:.1f}x real time)")
    return summary


__all__ = ["run_build", "save_blend", "SUMMARY_FORMAT", "FILES"]
