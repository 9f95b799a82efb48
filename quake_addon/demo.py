"""The main job on the bundled samples, end to end, with a report for people.

1. Earthquake chain: record (JMA's worked-example record of the 2000
   Tottori-ken Seibu earthquake at Yonago, and a K-NET record) -> JMA
   intensity -> simulation motion scaled to the requested intensity ->
   ground-rumble sound.
2. Scanning: a small virtual room scanned from two spots (full turns) by the
   emulated scanner through the real drivers on pseudo-terminals.
3. Preprocessing: panoramas, filtered range grids, normals, clouds.
4. Reconstruction (thesis 3.3): poses, room frame, lights, textured shell,
   stable objects with meshes, textures and colliders -> a scene model.  The
   room's ground truth is read only to print and draw how close it came.
5. The experience: the reconstructed room shaken in Blender's Bullet (room as
   an accelerated frame), impacts and collision sounds, mixed audio, viewer,
   stereo preview frames and video, glTF, and what moved or toppled.
6. The hazard sheet (``quake hazard``): the reconstructed room swept over
   intensities and directions on a Dask LocalCluster, fragility curves,
   safe places, advice and the rerun with the advice followed ->
   ``hazard/hazard.html`` and ``hazard/hazard.pdf``.
Every step writes its artifacts and pictures; ``report.html`` shows them.
"""
from __future__ import annotations

import time
from pathlib import Path

from .atomic import json_safe, write_json_atomic
from .errors import QuakeError

SAMPLES = Path(__file__).resolve().parent.parent / "samples"
DEMO_RECORD = SAMPLES / "quakes" / "AA06EA01.csv"
DEMO_KNET_STEM = SAMPLES / "quakes" / "AOM0051801241951"
#: JMA's published figures for DEMO_RECORD
JMA_PUBLISHED = {"a_gal": 127.85, "intensity": 5.1}
DEMO_ROOM = "tiny"
#: the demo's small fragility sweep (quake hazard): JMA 4 .. 7 in half steps, the record as recorded, 10 s each
DEMO_HAZARD_INTENSITIES = "4:7:0.5"
DEMO_HAZARD_REPEATS = 1
DEMO_HAZARD_DURATION_S = 10.0
DEMO_SPOTS = 2
SCAN_ATTEMPTS = 3


def _closeness(err: dict) -> str:
    """One line on how close a reconstruction came to the truth."""
    f, p, li = err["frame"], err["poses"], err["lights"]
    o = err.get("objects", {})
    m = o.get("iou0.25", {})
    return (f"scan poses within {100 * p['max_position_m']:.2f} cm / {p['max_rotation_deg']:.2f}°; room frame "
            f"corners within {100 * f['max_corner_error_m']:.1f} cm, height {100 * f['height_error_m']:+.1f} cm, "
            f"IoU {f['iou']:.3f}; lights {li['tp']}/{li['tp'] + li['fn']} found, {li['fp']} false; objects "
            f"{len(m.get('matches', []))}/{o.get('true', 0)} found (box IoU ≥ 0.25), {len(m.get('extra', []))} extra, "
            f"{len(o.get('fused', []))} fused, {len(o.get('split', []))} split")


def _storey_words(quake: dict) -> str:
    """Where the room was: on the ground, or on a storey of a building with its floor's intensity."""
    b = quake.get("building")
    if not b:
        return (f"The room is on the ground: it shakes with the ground at intensity "
                f"{quake.get('achieved_intensity')} (class {quake.get('achieved_class')}).")
    return (f"The room is on storey {quake.get('storey')} of a {b['storeys']}-storey {b['kind']} building "
            f"(T1 {b['fundamental_period_s']:.2f} s): the ground shakes at intensity {quake.get('achieved_intensity')}, "
            f"the room's floor at {quake.get('floor_intensity')} (class {quake.get('floor_class')}).")


def _hazard_words(hazard: dict) -> str:
    """One sentence on the sweep for the report."""
    risky = [o for o in hazard["objects"] if o["onset"] is not None and o["onset"] < 6.5]
    sweep = hazard["sweep"]
    return (f"{hazard['runs']} runs on {sweep['workers']} Dask worker(s) in {sweep['wall_s']:.0f} s: "
            f"{len(risky)} of {len(hazard['objects'])} objects slide, topple or fall up to 6+, "
            f"{len(hazard['safe']['places'])} safe place(s) to take cover.")


def demo_player_snapshot(experience, png, log) -> dict:
    """A few seconds of the live mode in Chromium, as a picture for the report (skipped, said why, without it)."""
    from .errors import QuakeError
    from .player import player_snapshot
    try:
        shot = player_snapshot(experience, png, mode="live", play_s=3.0)
    except (QuakeError, ImportError) as exc:
        log(f"  player snapshot skipped: {exc}")
        return {"skipped": str(exc)}
    st = shot["state"]
    log(f"  player: {st['frames']} frames, picture within {1000 * st['syncMaxS']:.1f} ms of the sound, "
        f"{st['steps']} physics steps of {st['stepMs']['mean']:.2f} ms"
        + (f"; console errors: {shot['console_errors']}" if shot["console_errors"] else ""))
    return shot


def run_demo(out: Path, intensity="6-", log=print) -> dict:
    from .audio.ground_rumble import RumbleParameters, rumble_from_record
    from .audio.wav import write_wav
    from .report import plot_motion, plot_rumble, write_html_report
    from .seismic.jma_intensity import class_japanese, compute_intensity, plot_intensity, CLASS_NAMES
    from .seismic.motion import MotionParameters, make_motion, prepare_window, save_motion
    from .seismic.readers import load_record

    if not DEMO_RECORD.exists():
        raise QuakeError("bundled sample record missing (is this a complete clone?)", DEMO_RECORD)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    steps = 13

    def step(i, text):
        log(f"[{i}/{steps}] {text}")

    t0 = time.perf_counter()
    step(1, f"reading {DEMO_RECORD.name} and {DEMO_KNET_STEM.name}.*")
    rec = load_record([DEMO_RECORD])
    knet = load_record([DEMO_KNET_STEM])

    step(2, "JMA instrumental intensity")
    t = time.perf_counter()
    res = compute_intensity(rec)
    timings["intensity_s"] = time.perf_counter() - t
    plot_intensity(rec, res, out / "intensity.png")
    res_knet = compute_intensity(knet)
    plot_intensity(knet, res_knet, out / "intensity_knet.png")

    step(3, "scale factors for every intensity class")
    classes = []
    for cls in CLASS_NAMES[3:]:
        prep = prepare_window(rec, MotionParameters(intensity=cls))
        classes.append({"class": cls, "japanese": class_japanese(cls), "target": prep.target_intensity,
                        "scale_factor": prep.scale_factor})

    step(4, f"simulation motion at intensity {intensity} (120 s window, 120 Hz)")
    params = MotionParameters(intensity=intensity)
    t = time.perf_counter()
    motion = make_motion(rec, params)
    timings["motion_s"] = time.perf_counter() - t
    npz, sidecar = save_motion(motion, out / "motion.npz")
    plot_motion(motion, out / "motion.png")

    step(5, "ground-rumble sound, 48 kHz")
    rp = RumbleParameters()
    t = time.perf_counter()
    audio, fig = rumble_from_record(rec, params, rp)
    timings["rumble_s"] = time.perf_counter() - t
    write_wav(out / "rumble.wav", audio, rp.sample_rate)
    plot_rumble(audio, rp.sample_rate, fig, out / "rumble.png")

    step(6, f"emulated scan of the {DEMO_ROOM} room ({DEMO_SPOTS} spots, full turns) through the real drivers on ptys")
    from .scanner.devices.errors import DeviceTimeout
    from .scanner.scan_jobs import run_emulated_scan
    from .scanner.session import CapturePlan
    t = time.perf_counter()
    for attempt in range(1, SCAN_ATTEMPTS + 1):
        try:
            scan = run_emulated_scan(DEMO_ROOM, None, out / "scan_session", plan=CapturePlan(turn_deg=360.0))
            break
        except DeviceTimeout as exc:       # an overloaded machine starves the emulators: resume, as a user would
            if attempt == SCAN_ATTEMPTS:
                raise
            log(f"  {exc}; resuming the scan (attempt {attempt + 1}/{SCAN_ATTEMPTS})")
    timings["scan_s"] = time.perf_counter() - t
    step(7, "preprocessing the scans: panorama, trilateral filter, normals, point cloud")
    from .preprocess.pipeline import preprocess_session
    t = time.perf_counter()
    pre = preprocess_session(out / "scan_session", out / "clouds", progress=log)
    timings["preprocess_s"] = time.perf_counter() - t
    step(8, "reconstruction: poses, room frame, lights, textured shell, stable objects")
    from .recon.pipeline import reconstruct
    t = time.perf_counter()
    recon = reconstruct([out / "clouds"], out / "scene", progress=log)
    timings["reconstruct_s"] = time.perf_counter() - t
    step(9, "how close the reconstruction came (the virtual room's ground truth, for this printout only)")
    from .recon.evaluation import plot_against_truth
    from .scene_model import load_scene_model
    model = load_scene_model(out / "scene")
    err = plot_against_truth(model, out / "scene", out / "clouds", out / "scan_session" / "room.json",
                             out / "recon_vs_truth.png")
    closeness = _closeness(err)
    log("  " + closeness)
    step(10, f"experience: the reconstructed room shaken at intensity {intensity} for 20 s, stereo preview frames")
    from .blender.experience import build_experience
    from .experience.options import ExperienceOptions
    t = time.perf_counter()
    exp = build_experience(str(out / "scene"), [str(DEMO_RECORD)], out / "experience",
                           ExperienceOptions(intensity=intensity, duration_s=20.0, render="preview", frames=(1, 24)),
                           progress=log)
    timings["experience_s"] = time.perf_counter() - t

    step(11, "player: the experience in the web player (three.js in headless Chromium), live physics")
    t = time.perf_counter()
    player = demo_player_snapshot(out / "experience", out / "player.png", log)
    timings["player_s"] = time.perf_counter() - t

    step(12, f"hazard sheet: the reconstructed room at JMA {DEMO_HAZARD_INTENSITIES}, {DEMO_HAZARD_REPEATS} "
             f"direction(s), {DEMO_HAZARD_DURATION_S:g} s each, on a Dask LocalCluster; then with the advice followed")
    from .hazard.pipeline import run_hazard
    from .hazard.plan import SweepOptions, parse_intensities
    t = time.perf_counter()
    hazard = run_hazard(out / "scene", [str(DEMO_RECORD)], parse_intensities(DEMO_HAZARD_INTENSITIES),
                        SweepOptions(duration_s=DEMO_HAZARD_DURATION_S, repeats=DEMO_HAZARD_REPEATS),
                        out / "hazard", title=f"The demo room (the {DEMO_ROOM} virtual room, reconstructed)",
                        progress=log)
    timings["hazard_s"] = time.perf_counter() - t

    step(13, "report")
    mi = motion.info
    headline = (f"{rec.station_name or rec.station_code}: intensity {res.intensity:.1f} "
                f"(JMA publishes {JMA_PUBLISHED['intensity']}), a = {res.a_gal:.2f} gal "
                f"(JMA: {JMA_PUBLISHED['a_gal']}); scaled x{mi['scale_factor']:.3g} to "
                f"{mi['achieved_intensity']:.1f} (class {mi['achieved_class']})")
    summary = {
        "headline": headline,
        "record": rec.describe(),
        "intensity": res.to_json(),
        "jma_published": JMA_PUBLISHED,
        "knet_record": knet.describe(),
        "knet_intensity": res_knet.to_json(),
        "classes": classes,
        "motion": {k: v for k, v in mi.items() if k not in ("record",)},
        "rumble": {k: v for k, v in fig.items() if k not in ("record", "parameters")},
        "timings_s": timings,
        "scan": scan,
        "preprocess": pre,
        "reconstruction": {"stages": recon["stages"], "scene": recon.get("scene"), "closeness": closeness,
                           "errors": {k: err[k] for k in ("frame", "lights")} | {
                               "poses": {k: v for k, v in err["poses"].items() if k.startswith(("max", "mean"))},
                               "objects": {k: v for k, v in err.get("objects", {}).items() if k != "iou"}}},
        "experience": {k: exp.get(k) for k in ("quake", "rest_max_displacement_mm", "counts", "impacts",
                                              "sounds_played", "viewer", "render")},
        "player": {k: player.get(k) for k in ("state", "console_errors", "screenshot", "skipped") if k in player},
        "hazard": {"headline": _hazard_words(hazard), **{k: hazard.get(k) for k in ("runs", "sweep", "safe", "files",
                                                                                     "wall_s")}},
        "files": {
            "intensity_plot": str(out / "intensity.png"),
            "intensity_plot_knet": str(out / "intensity_knet.png"),
            "motion": str(npz), "motion_sidecar": str(sidecar), "motion_plot": str(out / "motion.png"),
            "rumble": str(out / "rumble.wav"), "rumble_plot": str(out / "rumble.png"),
            "report": str(out / "report.html"), "summary": str(out / "summary.json"),
            "scan_session": str(out / "scan_session"), "clouds": str(out / "clouds"),
            "scene": str(out / "scene"), "recon_vs_truth": str(out / "recon_vs_truth.png"),
            "experience": str(out / "experience"),
            "hazard_sheet": str(out / "hazard" / "hazard.html"), "hazard_pdf": str(out / "hazard" / "hazard.pdf"),
        },
    }
    outcome_rows = "".join(
        f"<tr><td style='text-align:left'>{o['id']}</td><td>{o['max_displacement_m'] * 100:.1f}</td>"
        f"<td>{'yes' if o['slid'] else ''}</td><td>{'yes' if o['toppled'] else ''}</td>"
        f"<td>{'yes' if o['fell'] else ''}</td></tr>" for o in exp.get("objects", []))
    frames = sorted((out / "experience" / "frames").rglob("frame_*.png"))
    spot_dirs = sorted(p for p in (out / "clouds").iterdir() if p.is_dir())
    pre_images = [str(p.relative_to(out)) for d in spot_dirs for p in (d / "panorama.png", d / "normals.png")
                  if p.exists()]
    rows = "".join(f"<tr><td>{c['class']} ({c['japanese']})</td><td>{c['target']:.2f}</td>"
                   f"<td>{c['scale_factor']:.3g}</td></tr>" for c in classes)
    sections = [
        ("JMA instrumental intensity",
         f"<p>{headline}.</p><p>K-NET {knet.station_code}: intensity {res_knet.intensity:.1f} "
         f"(class {res_knet.jma_class}), a = {res_knet.a_gal:.2f} gal.</p>",
         ["intensity.png", "intensity_knet.png"]),
        ("Scale factor for each class",
         "<table><tr><th>class</th><th>aimed at</th><th>scale factor</th></tr>" + rows + "</table>", []),
        ("Simulation motion",
         f"<p>{mi['n_frames']} frames at {mi['rate_hz']:g} Hz, window {mi['window_start_s']:.2f}-"
         f"{mi['window_end_s']:.2f} s of the record; PGA {mi['pga_m_s2']:.2f} m/s², PGV {mi['pgv_m_s']:.3f} m/s, "
         f"PGD {mi['pgd_m']:.3f} m; the room ends {mi['end_displacement_m'] * 1000:.2g} mm from where it started.</p>",
         ["motion.png"]),
        ("Ground rumble",
         f"<p><audio controls src='rumble.wav'></audio></p><p>Loudest 3 s at {fig['loudest_rms_dbfs']:.1f} dBFS RMS, "
         f"peak {fig['peak_dbfs']:.1f} dBFS, audible band (&ge; 20 Hz) {fig['audible_band_loudest_rms_dbfs']:.1f} dBFS.</p>",
         ["rumble.png"]),
        ("Scanning and preprocessing",
         f"<p>The {DEMO_ROOM} virtual room, emulated scan: " + ", ".join(
             f"{s['name']} {s.get('scanlines')} scanlines x {s.get('steps_per_scanline')} steps, "
             f"{s.get('camera_frames')} frames" for s in scan["spots"]) + ". Panorama and normals of each spot:</p>",
         pre_images),
        ("Reconstruction",
         f"<p>{closeness}.</p><p>Left: the reconstruction, right: the virtual room's ground truth (from above, "
         "world frame). Then the merged cloud, the objects found, the textured shell, the ceiling lights. "
         "<a href='scene/scene.json'>scene/scene.json</a> (load it in Blender with the add-on, or "
         "<code>quake build scene ...</code>).</p>",
         ["recon_vs_truth.png"] + [f"scene/plots/{n}" for n in ("merged_cloud.png", "objects.png", "shell.png",
                                                                 "lights.png", "pose_tree.png")
                                   if (out / "scene" / "plots" / n).exists()]),
        ("What the earthquake did",
         f"<p>{_storey_words(exp.get('quake') or {})}</p>"
         f"<p>{exp.get('counts')}; {exp.get('impacts')} impacts, {exp.get('sounds_played')} sounds played; "
         f"rest check before shaking: worst {exp.get('rest_max_displacement_mm', 0):.2f} mm. "
         f"<a href='experience/preview.mp4'>preview.mp4</a>, <a href='experience/audio.wav'>audio.wav</a>.</p>"
         "<table><tr><th>object</th><th>max move (cm)</th><th>slid</th><th>toppled</th><th>fell</th></tr>"
         + outcome_rows + "</table>",
         [str(frames[len(frames) // 2].relative_to(out))] if frames else []),
        ("Play it anywhere",
         "<p>In a browser or a headset's browser (WebXR), baked or with live physics: "
         f"<code>quake serve {out / 'experience'}</code>, then open the address it prints. "
         "For game engines: <a href='experience/experience.glb'>experience.glb</a> (baked: kinematic bodies follow "
         "the animation) and <a href='experience/experience_live.glb'>experience_live.glb</a> (live: dynamic "
         "bodies, the room shaken by the ground motion), both with OMI physics, lights and the sound "
         "(<a href='experience/audio.mp3'>audio.mp3</a>) as a KHR_audio_emitter.</p>"
         + (f"<p>The player in Chromium after {player.get('state', {}).get('animTime', 0):.1f} s "
            f"({player.get('state', {}).get('clock')} clock).</p>" if player.get("screenshot") else
            f"<p>(No player snapshot: {player.get('skipped')}.)</p>"),
         ["player.png"] if player.get("screenshot") else []),
        ("Hazard sheet",
         f"<p>{_hazard_words(hazard)} The sheet for teachers and staff: <a href='hazard/hazard.html'>hazard.html</a>, "
         "printable <a href='hazard/hazard.pdf'>hazard.pdf</a>.</p>",
         ["hazard/hazard_map.png"] + (["hazard/hazard_map_mitigated.png"] if hazard.get("mitigation") else [])),
    ]
    write_html_report(out / "report.html", "Quake Room demo", sections,
                      json_safe({k: summary[k] for k in ("intensity", "motion", "rumble", "timings_s")}))
    summary = json_safe(summary)
    write_json_atomic(out / "summary.json", summary)
    log(f"done in {time.perf_counter() - t0:.1f} s: open {out / 'report.html'}")
    return summary
