"""One command from a scene model and an earthquake record to the whole experience (thesis 3.5, 3.6, 4.2.1).

:func:`build_experience` chains the project's layers and writes, into the
experience folder:

1. ``motion.npz`` (+ ``motion.json``): the record windowed to the
   experience's duration, scaled to the intensity, at the simulation rate
   (:mod:`quake_addon.seismic.motion`);
2. the build (:func:`session.run_build`): ``experience.blend``,
   ``experience.glb``, ``trajectories.npz``, ``summary.json``;
3. ``audio.wav`` (48 kHz stereo 16-bit): impacts detected in the recorded
   trajectories (experience time; the room acceleration as ``a_room``; the
   room's floor, walls and ceiling), collision sounds planned with the
   chosen rule (``plausible`` or the thesis' Algorithm 2) heard from the
   viewer, and the ground rumble of the same window and scale delayed by the
   build's ``shake_start_s``, mixed and limited to -1 dBFS; sample 0 is
   experience time 0 (frame 1) and the file lasts exactly the experience's
   frames (:mod:`quake_addon.audio`).  The sound library is extracted from
   ``sounds_dir`` once and cached in ``sound_library/``;
4. the viewer (:mod:`.viewer`): placed automatically, head shake from the
   room displacement through the torso model, stereo HMD camera; then
   ``experience.blend`` is saved again (with the HMD render settings of the
   ``final`` preset) and the glTF written in two variants
   (:func:`write_experience_gltf`, :mod:`quake_addon.gltf.experience`):
   ``experience.glb`` (baked: kinematic bodies follow the animation) and
   ``experience_live.glb`` (live: dynamic bodies, the room a kinematic body
   moved by the ground displacement), both with the camera's head shake as
   a translation channel, the mix as an audio emitter (``audio.mp3`` beside
   ``audio.wav``) and spot stand-ins for area lights;
5. frames if asked (:mod:`.render`): ``frames/<preset>/frame_NNNNNN.png``
   and, for the preview, ``preview.mp4`` with the mixed sound;
6. ``summary.json`` updated last (atomically): ``impacts`` (count),
   ``sounds_played``, ``sound_rule``, ``viewer``, ``audio``, ``render``,
   ``inputs_sha256``, and everything :func:`session.run_build` wrote.

Split renders.  When the folder already holds a complete experience built
from the same inputs (``inputs_sha256``: a hash of the scene folder's files,
the record files and every option but ``--render``/``--frames``), steps 1-4
are skipped and the frames are rendered from ``experience.blend``: copy a
built folder to several machines and give each its own ``--frames`` range
(docs/rendering.md).  ``--rebuild`` forces the full run.

The argument parser (``cli.add_build_args``) and :func:`main` import no
bpy, so ``quake build --help`` is cheap; bpy is imported when building.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..atomic import json_safe
from ..errors import QuakeError

REPO_ROOT = Path(__file__).resolve().parents[2]
from ..experience.options import DEFAULT_SOUNDS, ExperienceOptions  # noqa: E402
FILES = {"motion": "motion.npz", "audio": "audio.wav", "audio_mp3": "audio.mp3", "impacts": "impacts.json",
         "preview": "preview.mp4",
         "library": "sound_library", "glb": "experience.glb", "glb_live": "experience_live.glb"}
EXIT_ERROR, EXIT_USAGE, EXIT_INTERNAL = 1, 2, 70


# --------------------------------------------------------------------------
# input fingerprint (decides whether a folder can be re-rendered without rebuilding)
# --------------------------------------------------------------------------
def _file_digest(path: Path, h) -> None:
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)


def inputs_fingerprint(scene_folder, records, options: dict) -> str:
    """sha256 over the scene folder's files, the record files and the build options (JSON)."""
    h = hashlib.sha256()
    scene_folder = Path(scene_folder)
    for p in sorted(q for q in scene_folder.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(scene_folder)).encode() + b"\0")
        _file_digest(p, h)
    for r in records:
        rp = Path(r)
        h.update(b"record\0" + rp.name.encode() + b"\0")
        if rp.is_file():
            _file_digest(rp, h)
        else:                       # a K-NET stem: its component files
            for q in sorted(rp.parent.glob(rp.name + ".*")):
                h.update(q.name.encode() + b"\0")
                _file_digest(q, h)
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------
# sound library cache
# --------------------------------------------------------------------------
def _sources_fingerprint(sounds_dir: Path) -> dict:
    files = sorted(f for f in sounds_dir.rglob("*") if f.suffix.lower() in (".ogg", ".wav", ".flac"))
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(sounds_dir)).encode() + b"\0")
        _file_digest(f, h)
    return {"sounds_dir": str(sounds_dir), "files": len(files), "sha256": h.hexdigest()}


def load_or_extract_library(sounds_dir, cache_dir, say=lambda m: None):
    """The collision sound library of ``sounds_dir`` (thesis 3.4), cached in ``cache_dir``.

    The cache is used when ``cache_dir/sources.json`` matches the sources'
    content hash; otherwise the clips are extracted again and the cache
    replaced.  Returns (library, info dict).
    """
    from ..atomic import write_json_atomic
    from ..audio.collision_sounds import SoundLibrary, extract_library

    sounds_dir, cache_dir = Path(sounds_dir), Path(cache_dir)
    if not sounds_dir.is_dir():
        raise QuakeError("sound folder not found", sounds_dir)
    fp = _sources_fingerprint(sounds_dir)
    if fp["files"] == 0:
        raise QuakeError("no .ogg/.wav/.flac collision sounds in the sound folder", sounds_dir)
    src = cache_dir / "sources.json"
    if src.is_file() and (cache_dir / "library.json").is_file():
        try:
            if json.loads(src.read_text())["sha256"] == fp["sha256"]:
                lib = SoundLibrary.load(cache_dir)
                say(f"sound library: {len(lib)} clips from the cache")
                return lib, dict(fp, cached=True, **lib.summary())
        except (QuakeError, ValueError, KeyError, OSError):
            pass                    # a broken cache is rebuilt
    t = time.perf_counter()
    lib = extract_library([sounds_dir])
    lib.save(cache_dir)
    write_json_atomic(src, fp)
    say(f"sound library: {len(lib)} clips extracted in {time.perf_counter() - t:.1f} s")
    return lib, dict(fp, cached=False, **lib.summary())


# --------------------------------------------------------------------------
# glTF: the camera's head shake as a translation channel
# --------------------------------------------------------------------------
def write_impacts(path: Path, impacts, object_ids: list[str]) -> Path:
    """``impacts.json``: every detected impact (frame 1.. of the experience, time, object, partner, speeds, energy).

    The add-on lists them and jumps to their frames; a reader needs no Blender.
    """
    from ..atomic import write_json_atomic
    rows = [{"frame": int(i.frame) + 1, "time_s": float(i.time_s), "object": object_ids[i.object_index],
             "partner": object_ids[i.partner_index] if i.partner_index >= 0 else i.surface,
             "normal_speed": float(i.normal_speed), "relative_speed": float(i.relative_speed),
             "energy": float(i.energy_proxy), "position": [float(x) for x in i.position]} for i in impacts]
    return write_json_atomic(path, {"format": "quake-impacts", "version": 1, "impacts": rows})


def add_sound_strip(scene, audio_path, relative_to=None) -> None:
    """The mixed audio as a sequencer strip from frame 1 (the viewport and experience.blend play it in sync)."""
    se = scene.sequence_editor or scene.sequence_editor_create()
    for strip in [st for st in se.strips if st.type == "SOUND" and st.name.startswith("Quake mix")]:
        se.strips.remove(strip)
    strip = se.strips.new_sound("Quake mix", str(audio_path), 1, scene.frame_start)
    strip.show_waveform = False
    if relative_to is not None:      # "//audio.wav": the experience folder can be moved or copied whole
        strip.sound.filepath = "//" + Path(audio_path).resolve().relative_to(Path(relative_to).resolve()).as_posix()
    scene.sync_mode = "AUDIO_SYNC"


def write_experience_gltf(out_dir: Path, doc: dict, binary: bytes, *, camera: str, times, camera_positions,
                          room_displacement, audio_uri: str, audio_duration_s) -> dict[str, Path]:
    """Write ``experience.glb`` (baked) and ``experience_live.glb`` (live) from the exported document.

    The camera's translation channel (eye point + head lag), the room as one
    body with its shell, lights and camera, the mixed sound as a global audio
    emitter, the viewer extras in glTF axes, loader-safe names
    (:mod:`quake_addon.gltf.experience`).
    """
    from ..gltf.animation import add_translation_channel
    from ..gltf.experience import (add_audio_emitter, baked_variant, gather_room, live_variant,
                                   loader_safe_names, viewer_extras_gltf)
    from ..gltf.glb import node_index
    from .export_gltf import write_glb_file

    cam = node_index(doc, camera)
    if cam is not None:
        doc, binary = add_translation_channel(doc, binary, cam, times, camera_positions)
    room = gather_room(doc, [camera])   # export_glb_document put the shell and lights there already
    add_audio_emitter(doc, audio_uri, duration_s=audio_duration_s)
    if "viewer" in doc.get("extras", {}):
        doc["extras"]["viewer"] = viewer_extras_gltf(doc["extras"]["viewer"])
    baked = baked_variant(doc)
    files = {"glb": out_dir / FILES["glb"]}
    variants = [(files["glb"], baked, binary)]
    if room is not None:
        live, live_bin = live_variant(doc, binary, room, times, room_displacement)
        files["glb_live"] = out_dir / FILES["glb_live"]
        variants.append((files["glb_live"], live, live_bin))
    for path, d, b in variants:
        mapping = loader_safe_names(d)
        if "viewer" in d.get("extras", {}):
            d["extras"]["viewer"]["camera"] = mapping.get(d["extras"]["viewer"].get("camera"), camera)
        write_glb_file(path, d, b)
    return files


# --------------------------------------------------------------------------
# the build
# --------------------------------------------------------------------------
def _motion_rate(fps: int) -> float:
    from ..seismic.motion import MAX_RATE_HZ, MIN_RATE_HZ
    return float(fps) if MIN_RATE_HZ <= fps <= MAX_RATE_HZ else 120.0


def build_experience(scene_folder, records, out_dir, options: ExperienceOptions | None = None, *,
                     rebuild: bool = False, progress=print) -> dict:
    """Scene model + earthquake record -> the experience folder (module docstring); returns the summary.

    Args:
        scene_folder: scene-model folder.
        records: the record's file(s) (``load_record``: K-NET/KiK-net files
            or stem, a JMA CSV, PEER AT2 files, a plain CSV).
        out_dir: the experience folder.
        options: :class:`~quake_addon.experience.options.ExperienceOptions`
            (motion, simulation, viewer, sound, frames; the CLI's flags).
        rebuild: rebuild even when the folder already holds this build.
        progress: one message per step (None: silent).
    """
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    opt = (options or ExperienceOptions()).validate()
    render, layout = opt.render, opt.layout
    from .render import parse_frames
    frames = opt.frames
    frame_range = parse_frames(frames) if isinstance(frames, str) else (tuple(frames) if frames else None)
    scene_folder, out_dir = Path(scene_folder), Path(out_dir)
    records = [str(r) for r in ([records] if isinstance(records, (str, os.PathLike)) else records)]
    if not (scene_folder / "scene.json").is_file():
        raise QuakeError("not a scene-model folder (no scene.json)", scene_folder)
    options = opt.fingerprint_dict()
    from .. import __version__
    sounds = Path(opt.sounds_dir)
    fp_options = dict(options, code_version=__version__,
                      sounds_sha256=_sources_fingerprint(sounds)["sha256"] if sounds.is_dir() else None)
    fingerprint = inputs_fingerprint(scene_folder, records, fp_options)
    summary_path = out_dir / "summary.json"
    reuse = False
    if not rebuild and summary_path.is_file() and (out_dir / "experience.blend").is_file():
        try:
            old = json.loads(summary_path.read_text())
            reuse = (old.get("inputs_sha256") == fingerprint and old.get("viewer") is not None
                     and all((out_dir / FILES[k]).is_file() for k in ("glb", "glb_live", "audio_mp3")))
        except (OSError, ValueError):
            reuse = False

    import bpy  # noqa: F401  (the Blender layer from here on)
    from ..atomic import write_json_atomic
    from . import render as rnd

    if reuse:
        say(f"reuse: {out_dir} already holds this build (inputs {fingerprint[:12]}); rendering only")
        summary = old
        bpy.ops.wm.open_mainfile(filepath=str(out_dir / "experience.blend"))
        scene = bpy.context.scene
    else:
        summary, scene = _build(scene_folder, records, out_dir, opt, say=say)
        summary["inputs_sha256"] = fingerprint
        summary["options"] = options

    # 5. render
    render_info = {"preset": render, "frames": 0}
    preset = rnd.get_preset(render)
    if preset is not None:
        folder = out_dir / preset.folder
        info = rnd.render_frames(scene, folder, preset, frame_range, stereo=True, layout=layout, progress=say)
        files = info.pop("files")
        info["pattern"] = str(Path(preset.folder) / ("frame_{:06d}.png" if layout == "side_by_side"
                                                      else "frame_{:06d}_L.png / _R.png"))
        info["first_file"], info["last_file"] = (files[0], files[-1]) if files else (None, None)
        say(f"render: {info['frames']} {preset.name} frames, {info['s_per_frame']:.2f} s per stereo frame")
        if preset.name == "preview" and layout == "side_by_side":
            video = rnd.make_preview_video([Path(f) for f in files], out_dir / FILES["audio"],
                                           out_dir / FILES["preview"], fps=preset.fps)
            info["video"] = video
            summary.setdefault("files", {})["preview"] = video["path"]
            say(f"preview video: {video['path']} ({video['frames']} frames, {video['bytes'] / 1e6:.2f} MB)")
        write_json_atomic(folder / f"render_{info['range'][0]:06d}-{info['range'][1]:06d}.json", info)
        render_info = info
    render_info["reused_build"] = reuse
    summary["render"] = render_info
    summary.setdefault("wall_s", {})["experience_total"] = time.perf_counter() - t_start
    write_json_atomic(summary_path, summary)
    say(f"experience done in {time.perf_counter() - t_start:.1f} s: {out_dir}")
    return summary


def _build(scene_folder: Path, records: list[str], out_dir: Path, opt: ExperienceOptions, *, say):
    """Steps 1-4 of the module docstring (1-2 with ``physics_only``); returns (summary dict, bpy scene)."""
    intensity, duration_s, window_s, fps = opt.intensity, opt.duration_s, opt.window_s, opt.fps
    substeps, iterations, posture, eye_height, rule = opt.substeps, opt.iterations, opt.posture, opt.eye_height, opt.rule
    sounds_dir, seed, record_format, axes, kiknet_sensor = Path(opt.sounds_dir), opt.seed, opt.record_format, \
        opt.axes, opt.kiknet_sensor
    azimuth_deg, taper_s, settle_s, stability_s, lead_in_s = opt.azimuth_deg, opt.taper_s, opt.settle_s, \
        opt.stability_s, opt.lead_in_s
    building, storey, physics_only = opt.building, opt.storey, opt.physics_only
    import bpy
    from ..audio.ground_rumble import rumble_from_record
    from ..audio.impacts import RoomGeometry, detect_impacts
    from ..audio.mixer import MIX_RATE, write_mix
    from ..audio.playback import PlausiblePlaybackRule, ThesisPlaybackRule, plan_sounds
    from ..scene_model import load_scene_model
    from ..seismic.motion import MotionParameters, make_motion, resample, save_motion
    from ..seismic.readers import load_record
    from . import render as rnd
    from ..audio.wav import read_audio, write_mp3
    from .export_gltf import export_glb_document
    from .recording import load_trajectories
    from .session import run_build, save_blend
    from ..experience.viewer import (CAMERA_NAME, floor_displacement_at_frames, head_motion, HeadModel,
                                     place_viewer)
    from .viewer import apply_viewer

    out_dir.mkdir(parents=True, exist_ok=True)
    model = load_scene_model(scene_folder)     # fail early on a bad model, before the record work

    # 1. motion
    t = time.perf_counter()
    record = load_record(records, fmt=record_format, axes=axes, kiknet_sensor=kiknet_sensor)
    params = MotionParameters(intensity=intensity, window_s=float(window_s if window_s else duration_s),
                              taper_s=taper_s, rate_hz=_motion_rate(fps), azimuth_deg=azimuth_deg,
                              building=building, storey=storey)
    params.validate()
    motion = make_motion(record, params)
    motion_path = out_dir / FILES["motion"]
    save_motion(motion, motion_path)
    shake_s = min(float(duration_s), motion.duration_s)
    say(f"motion: {motion.duration_s:.1f} s at {motion.rate_hz:g} Hz, intensity "
        f"{motion.info.get('achieved_intensity')} (class {motion.info.get('achieved_class')}), "
        f"scale {motion.info.get('scale_factor'):.4g}"
        + (f"; storey {storey} of {building.storeys}: the floor at {motion.info.get('floor_intensity')} "
           f"(class {motion.info.get('floor_class')})" if building is not None else ""))
    wall = {"motion": time.perf_counter() - t}

    # 2. build
    t = time.perf_counter()
    summary = run_build(scene_folder, motion_path, out_dir, fps=fps, substeps=substeps, solver_iterations=iterations,
                        settle_s=settle_s, stability_s=stability_s, duration_s=shake_s, lead_in_s=lead_in_s,
                        camera=True, reset=True, progress=say)
    wall["build"] = time.perf_counter() - t
    scene = bpy.context.scene
    summary.setdefault("files", {})["motion"] = str(motion_path)
    if physics_only:
        summary["viewer"] = None
        summary["wall_s"] = wall
        return summary, scene
    traj = load_trajectories(out_dir / "trajectories.npz")
    times = traj["times"]
    n_frames = len(times)
    shake_start_s = float(traj["shake_start_s"])
    lead_in_frames = int(round(shake_start_s * fps))

    # 4a. the viewer (the listener of step 3)
    t = time.perf_counter()
    pose = place_viewer(model, traj, posture=posture, eye_height=eye_height)
    say(f"viewer: {posture} at ({pose.position[0]:.2f}, {pose.position[1]:.2f}, {pose.position[2]:.2f}) m, "
        f"sees {len(pose.visible)}/{len(model.objects)} objects, {len(pose.in_view)} in view"
        + (f", threats {pose.threats}" if pose.threats else ""))
    disp = np.asarray(motion.displacement, np.float64)
    if abs(motion.rate_hz - fps) > 1e-9:
        disp = resample(disp, motion.rate_hz, float(fps))
    n_shake = int(summary["simulation"]["timeline"]["shake_frames"])
    floor_d = floor_displacement_at_frames(disp[:n_shake], n_frames, lead_in_frames)
    head_model = HeadModel()
    offsets = head_motion(floor_d, fps, head_model)
    wall["viewer"] = time.perf_counter() - t

    # 3. sound
    t = time.perf_counter()
    room = RoomGeometry(floor_z=float(model.room.z_min), polygon=np.asarray(model.room.frame, float),
                        ceiling_z=float(model.room.z_max))
    boxes = np.stack([traj["bounds_min"], traj["bounds_max"]], axis=1)
    impacts = detect_impacts(times, traj["positions"], traj["quaternions"], traj["masses"], boxes=boxes,
                             a_room=traj["room_acceleration"], room=room)
    library, lib_info = load_or_extract_library(sounds_dir, out_dir / FILES["library"], say)
    playback = PlausiblePlaybackRule(seed=seed) if rule == "plausible" else ThesisPlaybackRule(seed=seed)
    plan = plan_sounds(impacts, playback, library, pose.listener())
    rumble, rumble_fig = rumble_from_record(record, params)
    delay = int(round(shake_start_s * MIX_RATE))
    rumble = np.concatenate([np.zeros(delay, np.float32), np.asarray(rumble, np.float32)])
    audio_path = out_dir / FILES["audio"]
    mix_fig = write_mix(audio_path, rumble, plan, library, frame_rate=fps, n_frames=n_frames,
                        plan_report=plan.report)
    mix, mix_rate = read_audio(audio_path)
    write_mp3(out_dir / FILES["audio_mp3"], mix, mix_rate)
    write_impacts(out_dir / FILES["impacts"], impacts, [str(x) for x in traj["object_ids"]])
    wall["audio"] = time.perf_counter() - t
    say(f"audio: {len(impacts)} impacts, {len(plan)} sounds played ({rule} rule), peak "
        f"{mix_fig.get('peak_dbfs') or -math.inf:.1f} dBFS, {mix_fig['duration_s']:.2f} s")

    # 4b. camera, stereo, save, export
    t = time.perf_counter()
    frames = np.arange(1, n_frames + 1)
    cam = apply_viewer(scene, pose, offsets, frames)
    rnd.configure_scene(scene, rnd.PRESETS["final"], stereo=True, layout="side_by_side")
    add_sound_strip(scene, audio_path, relative_to=out_dir)
    scene.frame_set(1)
    save_blend(out_dir / "experience.blend")
    ids = [str(x) for x in traj["object_ids"]]
    dyn = [o for o in range(len(ids)) if bool(traj["dynamic"][o])]
    info = summary["quake"]
    extras = {"quake": {"shake_start_s": shake_start_s, "fps": fps,
                        "achieved_intensity": info.get("achieved_intensity"), "scale_factor": info.get("scale_factor"),
                        "storey": info.get("storey"), "floor_intensity": info.get("floor_intensity"),
                        "note": "animation time 0 = experience start; the room is an inertial frame "
                                "(effective gravity g - a_room), so the room does not move"},
              "viewer": {"camera": cam.name, **pose.to_dict(),
                         "note": "camera translation = eye point + head lag behind the floor (torso model)"}}
    doc, binary = export_glb_document(
        scene=scene, extras=extras,
        recorded={"names": [ids[o] for o in dyn], "times": times, "positions": traj["positions"][:, dyn],
                  "quaternions": traj["quaternions"][:, dyn]})
    files = write_experience_gltf(out_dir, doc, binary, camera=CAMERA_NAME, times=times,
                                  camera_positions=np.asarray(pose.position)[None] + offsets,
                                  room_displacement=floor_d, audio_uri=FILES["audio_mp3"],
                                  audio_duration_s=mix_fig.get("duration_s"))
    wall["viewer_export"] = time.perf_counter() - t
    say(f"saved: experience.blend, {', '.join(p.name for p in files.values())}")

    # summary
    peak = np.max(np.abs(offsets), axis=0) if len(offsets) else np.zeros(3)
    viewer = dict(pose.to_dict(), camera=cam.name, hfov_deg=math.degrees(cam.data.angle),
                  interocular_m=float(cam.data.stereo.interocular_distance),
                  convergence_mode=cam.data.stereo.convergence_mode,
                  head_model={"horizontal_hz": head_model.horizontal_hz, "horizontal_zeta": head_model.horizontal_zeta,
                              "vertical_hz": head_model.vertical_hz, "vertical_zeta": head_model.vertical_zeta},
                  head_offset_max_mm=[float(1000 * x) for x in peak],
                  floor_displacement_max_mm=[float(1000 * x) for x in np.max(np.abs(floor_d), axis=0)])
    summary["impacts"] = len(impacts)
    summary["sounds_played"] = len(plan)
    summary["sound_rule"] = rule
    summary["viewer"] = viewer
    summary["audio"] = {"path": str(audio_path), "sample_rate": MIX_RATE, "samples": mix_fig.get("samples"),
                        "duration_s": mix_fig.get("duration_s"), "frames": n_frames, "fps": fps,
                        "peak_dbfs": mix_fig.get("peak_dbfs"), "pre_limiter_peak_dbfs": mix_fig.get("pre_limiter_peak_dbfs"),
                        "limited_fraction": mix_fig.get("limited_fraction"), "rumble_delay_s": shake_start_s,
                        "rumble": {k: v for k, v in rumble_fig.items() if k not in ("parameters", "record")},
                        "plan": plan.report, "impact_report": {k: v for k, v in impacts.report.items()
                                                               if k != "parameters"},
                        "library": lib_info, "collisions": mix_fig.get("collisions")}
    summary.setdefault("files", {}).update({"motion": str(motion_path), "audio": str(audio_path),
                                            "audio_mp3": str(out_dir / FILES["audio_mp3"]),
                                            "impacts": str(out_dir / FILES["impacts"]),
                                            **{k: str(v) for k, v in files.items()},
                                            "sound_library": str(out_dir / FILES["library"])})
    summary["wall_s"] = wall
    return summary, scene


# --------------------------------------------------------------------------
# command line (no bpy at import)
# --------------------------------------------------------------------------
def build_parser(prog: str = "quake build") -> argparse.ArgumentParser:
    class _Parser(argparse.ArgumentParser):
        def error(self, message):
            self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")
    from ..cli import add_build_args
    p = _Parser(prog=prog, description="scene model + earthquake record -> experience (simulation, sound, viewer, "
                                       "frames)")
    add_build_args(p)
    return p


def run_args(args, progress=None) -> dict:
    """Run :func:`build_experience` from parsed ``cli.add_build_args`` arguments; returns the summary."""
    return build_experience(args.scene, args.quake, args.out, ExperienceOptions.from_args(args),
                            rebuild=args.rebuild, progress=progress)


def json_payload(summary: dict) -> dict:
    """The ``--json`` object: the paths and headline figures (the full summary is summary.json)."""
    render = dict(summary.get("render") or {})
    return {"out": str(Path(summary["files"]["summary"]).parent), "files": summary.get("files"),
            "quake": summary.get("quake"), "rest_max_displacement_mm": summary.get("rest_max_displacement_mm"),
            "counts": summary.get("counts"), "impacts": summary.get("impacts"),
            "sounds_played": summary.get("sounds_played"), "sound_rule": summary.get("sound_rule"),
            "viewer": {k: (summary.get("viewer") or {}).get(k) for k in ("position", "forward", "posture",
                                                                        "visible", "threats")},
            "audio": {k: (summary.get("audio") or {}).get(k) for k in ("path", "duration_s", "peak_dbfs")},
            "render": render, "experience": summary.get("experience")}


def run_cli(args, prog: str = "quake build") -> int:
    """Run parsed ``cli.add_build_args`` options: build, print the result, return the exit status.

    Errors print one line on stderr (exit 1; 130 interrupted; 70 internal).
    With ``--json`` exactly one JSON object (:func:`json_payload`) goes to
    stdout: Blender's own output (render and exporter messages, printed at
    C level) is sent to stderr for the duration by pointing file descriptor
    1 at 2.  Progress goes to stderr.
    """
    from ..stdio import stdout_to_stderr
    log = lambda msg: (sys.stderr.write(msg + "\n"), sys.stderr.flush())   # noqa: E731
    summary = None
    with stdout_to_stderr(args.json):
        try:
            summary = run_args(args, progress=log)
            code = 0
        except QuakeError as exc:
            log(f"{prog}: error: {exc}")
            code = EXIT_ERROR
        except KeyboardInterrupt:
            log(f"{prog}: interrupted")
            code = 130
        except OSError as exc:
            log(f"{prog}: error: {exc.filename or 'output'}: {exc.strerror or exc}")
            code = EXIT_ERROR
        except Exception as exc:   # a bug of ours: one line unless QUAKE_DEBUG
            if os.environ.get("QUAKE_DEBUG"):
                raise
            log(f"{prog}: internal error: {exc.__class__.__name__}: {exc} (set QUAKE_DEBUG=1 for a traceback)")
            code = EXIT_INTERNAL
    if summary is not None:
        if args.json:
            sys.stdout.write(json.dumps(json_safe(json_payload(summary)), ensure_ascii=False, allow_nan=False) + "\n")
        else:
            r = summary.get("render") or {}
            if summary.get("viewer") is None:    # --physics-only
                c = summary.get("counts") or {}
                sys.stdout.write(f"wrote {args.out}: simulation only; {c.get('moved')} moved, {c.get('slid')} slid, "
                                 f"{c.get('toppled')} toppled, {c.get('fell')} fell of {c.get('dynamic')} dynamic\n")
                sys.stdout.flush()
                return code
            pos = ", ".join(f"{x:.2f}" for x in summary["viewer"]["position"])
            sys.stdout.write(f"wrote {args.out}: {summary.get('impacts')} impacts, {summary.get('sounds_played')} "
                             f"sounds ({summary.get('sound_rule')} rule), viewer at ({pos}) m, render "
                             f"{r.get('preset')} ({r.get('frames', 0)} frames)\n")
        sys.stdout.flush()
    return code


def main(argv: list[str] | None = None, prog: str = "quake build") -> int:
    """``quake build`` / ``scripts/build.py``: parse ``argv`` (without the program name), run, return the status."""
    args = build_parser(prog).parse_args(argv)
    return run_cli(args, prog)


__all__ = ["build_experience", "main", "run_cli", "run_args", "build_parser", "json_payload", "ExperienceOptions",
           "inputs_fingerprint", "load_or_extract_library", "write_experience_gltf", "DEFAULT_SOUNDS"]
