"""Benchmark of reconstruction (thesis 3.3.2-3.3.4) against the virtual rooms' ground truth; not a test.

    .venv/bin/python scripts/bench_recon.py [--rooms office,dining,...] [--data out/bench_recon] [--json]

For every room (the presets ``tiny``, ``storage``, ``bedroom``, ``dining``, ``office`` and the chamfered
room spec ``samples/rooms/chamfered_study.json``): a full-resolution session (720 scanlines x 1081
steps and 72 frames of 1280 x 1024 per spot, 360°) written straight with the sensor models
(``tests/session_fixtures.make_session``; made once under ``--data``, a few minutes per room) and
preprocessed (``quake preprocess`` defaults), then ``quake reconstruct`` with every stage forced.
The ground truth (true spot poses, room spec) is read only here, through
``quake_addon.recon.evaluation``.

Figures per room: seconds per stage; pose error per spot (max / mean position and rotation after
the best rigid fit of the reconstruction's frame to the world) for the pose tree alone and after
the pose graph; room frame corner errors, extra vertices, IoU, floor / ceiling / height errors;
lights precision and recall; objects: precision and recall against the true objects at 3-D box
IoU 0.25 and 0.5 (ScanNet-style), fused and split pieces; the rest check (the scene built in
Blender: worst object's displacement over 10 s without a quake); the free floor texels that keep
a furniture colour before and after inpainting (``recon/evaluation_shell.py``).  The thesis' own variants side by side (alignment reused): the room
frame from the whole cloud (``band_m = None``) and the lights from one panorama
(``LightParams.thesis()``).  Real data: PCL's two-viewpoint room (``tests/data/scans``): fitness and
RMSE of the registration, the result next to the odometry guess of PCL's NDT tutorial (scan 2 ->
scan 1: 0.6931 rad about Z, (1.794, 0.720, 0) m) and the loop A->B->A.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from quake_addon.atomic import json_safe, write_json_atomic  # noqa: E402
from quake_addon.geometry import invert_transform, rigid_transform, rot_z, rotation_angle, yaw_of  # noqa: E402
from quake_addon.recon import evaluation  # noqa: E402
from quake_addon.recon.ceiling_lights import LightParams  # noqa: E402
from quake_addon.recon.pipeline import ReconParams, reconstruct  # noqa: E402
from quake_addon.scene_model import load_scene_model  # noqa: E402

ROOMS = ("tiny", "storage", "bedroom", "dining", "office", "chamfered_study")
SPEC_FILES = {"chamfered_study": ROOT / "samples" / "rooms" / "chamfered_study.json"}
TARGETS = {"pose_m": 0.02, "pose_deg": 0.5, "corner_m": 0.05, "height_m": 0.02, "iou": 0.98,
           "office_align_s": 30.0, "office_frame_lights_s": 15.0}


def ensure_data(room: str, data: Path, say) -> tuple[Path, Path]:
    """(session, clouds) of a room under ``data``: made once, full resolution, 360°."""
    d = data / room
    session, clouds = d / "session", d / "clouds"
    if (d / ".complete").exists():
        return session, clouds
    from session_fixtures import make_session
    from quake_addon.preprocess.pipeline import preprocess_session
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    spec = room
    if room in SPEC_FILES:
        spec = json.loads(SPEC_FILES[room].read_text())
    t0 = time.perf_counter()
    say(f"{room}: writing a full-resolution session with the sensor models (about a minute per spot)")
    make_session(session, preset=spec, turn_deg=360.0, scanline_step_deg=0.5, frame_step_deg=5.0, seed=0)
    say(f"{room}: session in {time.perf_counter() - t0:.0f} s; preprocessing")
    preprocess_session(session, clouds, progress=None)
    (d / ".complete").write_text("ok")
    return session, clouds


def _errors_of_poses(poses: dict, frame_T, truth: dict) -> dict:
    est = {k: np.asarray(frame_T) @ np.asarray(v) for k, v in poses.items()}
    e = evaluation.pose_errors(est, truth)
    return {k: e[k] for k in ("max_position_m", "mean_position_m", "max_rotation_deg", "mean_rotation_deg")}


def reference_seconds(repeats: int = 3) -> float:
    """Seconds of a fixed single-threaded workload (a sort, k-d tree queries, small uniques: what
    reconstruction spends its time on), best of ``repeats``: this machine's speed at the moment.
    The same code's timings are comparable across runs only as far as this figure agrees (a shared
    two-core machine here varies by more than 1.5x from hour to hour)."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(0)
    a, pts = rng.random(3_000_000), rng.random((200_000, 3))
    keys = [rng.integers(0, 1 << 40, 40_000) for _ in range(20)]
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        np.sort(a)
        cKDTree(pts).query(pts[:50_000], k=4)
        for k in keys:
            np.unique(k)
        best = min(best, time.perf_counter() - t)
    return round(best, 3)


def bench_room(room: str, data: Path, say) -> dict:
    session, clouds = ensure_data(room, data, say)
    out = data / room / "scene"
    reference = reference_seconds()
    t0 = time.perf_counter()
    summary = reconstruct([clouds], out, force=True, progress=None)
    total = time.perf_counter() - t0
    model = load_scene_model(out)
    err = evaluation.scene_errors(model, clouds, session / "room.json")
    align = json.loads((out / "recon" / "align.json").read_text())["result"]
    frame = json.loads((out / "recon" / "frame.json").read_text())["result"]
    truth = evaluation.true_spot_poses(clouds)
    names = align["names"]
    F = frame["room_from_aligned"]
    tree = _errors_of_poses(dict(zip(names, align["tree_poses"])), F, truth)
    graph = _errors_of_poses(dict(zip(names, align["poses"])), F, truth)
    st = summary["stages"]
    res = {"room": room, "scans": len(names), "reference_s": reference, "seconds": {"total": round(total, 2),
                                                          **{k: v["seconds"] for k, v in st.items()}},
           "align_seconds": align["seconds"], "poses_tree": tree, "poses_graph": graph,
           "suspicious": align["suspicious"],
           "frame": {k: v for k, v in err["frame"].items() if k != "corner_errors_m"},
           "lights": {k: err["lights"][k] for k in ("precision", "recall", "tp", "fp", "fn")},
           "lights_found": len(model.lights)}
    # the thesis' variants (alignment reused from the cache): frame from the whole cloud, one panorama
    thesis_out = data / room / "scene_thesis"
    shutil.rmtree(thesis_out, ignore_errors=True)
    (thesis_out / "recon").mkdir(parents=True)
    shutil.copy(out / "recon" / "align.json", thesis_out / "recon" / "align.json")
    params = ReconParams(frame=dataclasses.replace(ReconParams().frame, band_m=None), lights=LightParams.thesis())
    reconstruct([clouds], thesis_out, params=params, until="lights", progress=None)
    t_err = evaluation.scene_errors(load_scene_model(thesis_out), clouds, session / "room.json")
    res["thesis_frame"] = {k: t_err["frame"][k] for k in ("max_corner_error_m", "extra_vertices", "iou",
                                                          "height_error_m", "vertices")}
    res["thesis_lights"] = {k: t_err["lights"][k] for k in ("precision", "recall", "tp", "fp", "fn")}
    if "objects" in err:
        o = err["objects"]
        res["objects"] = {"found": o["reconstructed"], "true": o["true"],
                          **{th: {k: o[th][k] for k in ("precision", "recall", "missed", "extra")}
                             for th in ("iou0.25", "iou0.5")},
                          "fused": o["fused"], "split": o["split"]}
        om = json.loads((out / "recon" / "objects.json").read_text())["result"]["metrics"]
        res["objects_seconds"] = {k: v.get("seconds") for k, v in om.items()}
    res["rest"] = rest_check(out, data / room / "rest")
    from quake_addon.recon.evaluation_shell import floor_furniture_colour
    fl = floor_furniture_colour(out, clouds, session / "room.json")
    res["floor"] = {k: fl.get(k) for k in ("measurable", "reason", "colour_raw", "colour_final", "colour_reference",
                                           "geometric_raw", "geometric_kept", "free_texels")}
    return res


def rest_check(scene: Path, exp: Path) -> dict:
    """The reconstruction built in Blender: settle, the 10 s rest check, 3 s of shaking."""
    import subprocess
    shutil.rmtree(exp, ignore_errors=True)
    record = ROOT / "samples" / "quakes" / "AA06EA01.csv"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "build.py"), str(scene), "--quake", str(record),
                        "--intensity", "5-", "--duration", "3", "--render", "none", "--out", str(exp)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    s = json.loads((exp / "summary.json").read_text())
    return {"rest_max_displacement_mm": s["rest_max_displacement_mm"], "rest_ok": s["rest_ok"],
            "worst": s.get("rest_worst_object"), "objects": len(s["objects"]),
            "solver_iterations": s["simulation"]["solver_iterations"]}


def bench_pcl() -> dict:
    from quake_addon.recon.inputs import load_scan_inputs
    from quake_addon.recon.scan_alignment import align_scans
    data = ROOT / "tests" / "data" / "scans"
    scans = load_scan_inputs([data / "room_scan1.pcd", data / "room_scan2.pcd"])
    t0 = time.perf_counter()
    r = align_scans(scans)
    secs = time.perf_counter() - t0
    T21 = invert_transform(r.poses[0]) @ r.poses[1]
    guess = rigid_transform(rot_z(0.6931), (1.79387, 0.720047, 0.0))
    d = invert_transform(guess) @ T21
    back = align_scans(scans[::-1])
    loop = (invert_transform(back.poses[0]) @ back.poses[1]) @ T21
    e = r.edges[0]
    return {"fitness": e["fitness"], "rmse_m": e["rmse_m"], "seconds": round(secs, 2),
            "yaw_rad": yaw_of(T21[:3, :3]), "translation_m": T21[:3, 3].tolist(),
            "guess_yaw_rad": 0.6931, "guess_translation_m": [1.79387, 0.720047, 0.0],
            "vs_guess_deg": math.degrees(rotation_angle(d[:3, :3])), "vs_guess_m": float(np.linalg.norm(d[:3, 3])),
            "loop_m": float(np.linalg.norm(loop[:3, 3])), "loop_deg": math.degrees(rotation_angle(loop[:3, :3])),
            "ceilings": [c["found"] for c in r.ceilings], "flags": e["flags"]}


def _row(r: dict) -> str:
    f, g, t = r["frame"], r["poses_graph"], r["poses_tree"]
    li, tl, tf = r["lights"], r["thesis_lights"], r["thesis_frame"]
    s = r["seconds"]
    return (f"{r['room']:<16} {r['scans']:>3}  {100 * t['max_position_m']:5.2f}/{t['max_rotation_deg']:.3f}  "
            f"{100 * g['max_position_m']:5.2f}/{g['max_rotation_deg']:.3f}  "
            f"{100 * f['max_corner_error_m']:5.2f} {f['extra_vertices']:>2} {f['iou']:.4f} {100 * f['height_error_m']:+5.2f}  "
            f"{100 * tf['max_corner_error_m']:6.2f} {tf['extra_vertices']:>2} {tf['iou']:.4f}  "
            f"{li['precision']:.2f}/{li['recall']:.2f}  {tl['precision']:.2f}/{tl['recall']:.2f} ({tl['fp']} fp)  "
            f"{s.get('align', 0):5.1f} {s.get('frame', 0) + s.get('lights', 0):5.1f} {s['total']:6.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rooms", default=",".join(ROOMS), help=f"comma-separated (default all: {','.join(ROOMS)})")
    ap.add_argument("--data", default=str(ROOT / "out" / "bench_recon"), help="sessions, clouds and scenes")
    ap.add_argument("--no-pcl", action="store_true", help="skip the real PCL room pair")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    say = (lambda m: print(m, file=sys.stderr, flush=True))
    data = Path(args.data)
    rooms = [r.strip() for r in args.rooms.split(",") if r.strip()]
    results = {"machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count(),
                           "platform": platform.platform()}, "targets": TARGETS, "rooms": []}
    for room in rooms:
        say(f"{room}: reconstructing")
        results["rooms"].append(bench_room(room, data, say))
        write_json_atomic(data / "results.json", json_safe(results))      # a room at a time: nothing lost
    if not args.no_pcl:
        results["pcl_room_pair"] = bench_pcl()
    write_json_atomic(data / "results.json", json_safe(results))
    if args.json:
        print(json.dumps(json_safe(results)))
        return 0
    print("pose errors: max position (cm) / rotation (deg); frame: corner error (cm), extra vertices, IoU, height error (cm)")
    print(f"{'room':<16} {'n':>3}  {'tree':>12}  {'graph':>12}  {'frame':>22}  {'thesis frame':>17}  "
          f"{'lights P/R':>9}  {'thesis lights':>17}  {'align':>5} {'fr+li':>5} {'total':>6}")
    for r in results["rooms"]:
        print(_row(r))
    print("objects: found/true, P/R at box IoU 0.25 and 0.5, fused, split; rest check (mm); free floor texels with a "
          "furniture colour before -> after inpainting (the measure's own false positives)")
    for r in results["rooms"]:
        if "objects" not in r:
            continue
        o, rest, fl = r["objects"], r["rest"], r["floor"]
        print(f"{r['room']:<16} {o['found']:>2}/{o['true']:<2}  {o['iou0.25']['precision']:.2f}/{o['iou0.25']['recall']:.2f}"
              f"  {o['iou0.5']['precision']:.2f}/{o['iou0.5']['recall']:.2f}  fused {len(o['fused'])} split "
              f"{len(o['split'])}  rest {rest.get('rest_max_displacement_mm', float('nan')):.3f}  floor "
              + (f"{100 * fl['colour_raw']:.1f} -> {100 * fl['colour_final']:.1f} % ({100 * fl['colour_reference']:.1f})"
                 if fl.get("measurable", True) else f"n/a ({fl.get('reason')})")
              + f"  objects stage {r['seconds'].get('objects', 0):.1f} s"
              + (f" (patches {os_.get('patch_extraction', 0):.1f} + linking {os_.get('stability_linking', 0):.1f} + "
                 f"models {os_.get('object_models', 0):.1f})" if (os_ := r.get("objects_seconds")) else "")
              + f"; reference workload {r.get('reference_s', float('nan')):.2f} s")
    if "pcl_room_pair" in results:
        p = results["pcl_room_pair"]
        print(f"PCL room pair: fitness {p['fitness']:.3f}, rmse {100 * p['rmse_m']:.2f} cm; yaw {p['yaw_rad']:.4f} rad "
              f"t = ({p['translation_m'][0]:.3f}, {p['translation_m'][1]:.3f}, {p['translation_m'][2]:.3f}) m vs "
              f"odometry guess 0.6931 rad (1.794, 0.720, 0): {p['vs_guess_deg']:.2f}° / {p['vs_guess_m']:.3f} m; "
              f"A->B->A {100 * p['loop_m']:.2f} cm / {p['loop_deg']:.3f}°")
    print(f"(results also in {data / 'results.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
