"""Benchmark of the portable experience: glTF sizes and accuracy, live physics against Blender's bake.

For each preset (ground-truth scene, one record scaled to ``--intensity``,
``--duration`` s of shaking, no render): ``quake build`` makes
experience.glb and experience_live.glb; then

* sizes: both files and their animation bytes, and the same recorded motion
  written losslessly (every key but constant runs, float32 rotations: the
  previous format) for comparison; the largest position / rotation error of
  the compact animation against the recorded frames;
* live physics: ``player/sim_node.mjs`` (Rapier, the browser's code) replays
  the quake on experience_live.glb; moved / slid / toppled / fell of every
  dynamic object compared with the bake (the same outcome rules), and the
  physics step time in node (one core; goal <= 4 ms per 120 Hz step).

    .venv/bin/python scripts/bench_player.py [--presets tiny,storage,bedroom,dining,office]
        [--intensity 6+] [--duration 20] [--out out/bench_player] [--json]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def build(scene: Path, out: Path, record: str, intensity: str, duration: float) -> float:
    if (out / "experience_live.glb").is_file() and (out / "trajectories.npz").is_file():
        return 0.0
    t = time.perf_counter()
    r = subprocess.run([str(ROOT / ".venv/bin/quake"), "build", str(scene), "--quake", record, "--intensity",
                        intensity, "--duration", str(duration), "--render", "none", "--out", str(out)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"build of {scene} failed: {r.stderr[-1500:]}")
    return time.perf_counter() - t


def animation_accuracy(glb: Path, traj: dict) -> dict:
    """Largest error of the glb's channels against the recorded frames (mm, degrees)."""
    from quake_addon.gltf.glb import read_accessor, read_glb, to_gltf_quats, to_gltf_vecs
    doc, binary = read_glb(glb.read_bytes())
    names = {i: n.get("extras", {}).get("quake_id", n.get("name")) for i, n in enumerate(doc["nodes"])}
    ids = [str(x) for x in traj["object_ids"]]
    times = np.asarray(traj["times"], float)
    pos_err, rot_err = 0.0, 0.0
    for anim in doc.get("animations", []):
        for ch in anim["channels"]:
            ident = names[ch["target"]["node"]]
            if ident not in ids:
                continue     # the camera
            o = ids.index(ident)
            s = anim["samplers"][ch["sampler"]]
            t_in = read_accessor(doc, binary, s["input"])
            vals = read_accessor(doc, binary, s["output"])
            interp = np.stack([np.interp(times, t_in, vals[:, k]) for k in range(vals.shape[1])], axis=1)
            if ch["target"]["path"] == "translation":
                pos_err = max(pos_err, float(np.linalg.norm(interp - to_gltf_vecs(traj["positions"][:, o]),
                                                            axis=1).max()))
            else:   # component-wise lerp is within 1e-4 deg of slerp for these small steps
                interp /= np.linalg.norm(interp, axis=1, keepdims=True)
                dots = np.abs(np.sum(interp * to_gltf_quats(traj["quaternions"][:, o]), axis=1))
                rot_err = max(rot_err, float(np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max()))
    return {"max_position_error_mm": 1000 * pos_err, "max_rotation_error_deg": rot_err}


def lossless_animation_bytes(traj: dict) -> int:
    """Animation bytes of the same motion with every needed key and float32 rotations (the previous format)."""
    from quake_addon.gltf.animation import animation_bytes, needed_keys
    from quake_addon.gltf.glb import GlbBuilder, to_gltf_quats, to_gltf_vecs
    dyn = [o for o in range(len(traj["object_ids"])) if bool(traj["dynamic"][o])]
    doc = {"nodes": [{"name": str(traj["object_ids"][o])} for o in dyn]}
    b = GlbBuilder(doc, b"")
    times = np.asarray(traj["times"], float)
    anim = {"samplers": [], "channels": []}
    t_all = None
    for k, o in enumerate(dyn):
        for path, vals in (("translation", to_gltf_vecs(traj["positions"][:, o]).astype(np.float32)),
                           ("rotation", to_gltf_quats(traj["quaternions"][:, o]).astype(np.float32))):
            if np.all(vals == vals[0]):
                continue
            keep = needed_keys(vals)
            if keep.all():
                t_all = t_all if t_all is not None else b.accessor(times, "SCALAR", True)
                t_acc = t_all
            else:
                t_acc = b.accessor(times[keep], "SCALAR", True)
            anim["samplers"].append({"input": t_acc, "output": b.accessor(vals[keep], "VEC3" if path == "translation"
                                                                          else "VEC4")})
            anim["channels"].append({"sampler": len(anim["samplers"]) - 1, "target": {"node": k, "path": path}})
    doc["animations"] = [anim]
    return animation_bytes(doc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,storage,bedroom,dining,office")
    ap.add_argument("--record", default=str(ROOT / "samples/quakes/AOM0051801241951"))
    ap.add_argument("--intensity", default="6+")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_player")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from quake_addon.experience.live import compare_with_bake, run_live_simulation
    from quake_addon.gltf.animation import animation_bytes
    from quake_addon.gltf.glb import read_glb
    from quake_addon.scanner.scan_jobs import world_scene
    rows = []
    for preset in [p.strip() for p in a.presets.split(",") if p.strip()]:
        scene = world_scene(preset, a.out / f"world_{preset}")
        exp = a.out / preset
        build_s = build(scene, exp, a.record, a.intensity, a.duration)
        with np.load(exp / "trajectories.npz") as z:
            traj = {k: z[k] for k in z.files}
        sizes = {}
        for name in ("experience.glb", "experience_live.glb"):
            doc, _ = read_glb((exp / name).read_bytes())
            sizes[name] = {"bytes": (exp / name).stat().st_size, "animation_bytes": animation_bytes(doc)}
        live = run_live_simulation(exp / "experience_live.glb", exp / "live_result.json")
        cmp = compare_with_bake(traj, live)
        row = {"preset": preset, "build_s": build_s, "sizes": sizes,
               "lossless_animation_bytes": lossless_animation_bytes(traj),
               "accuracy": animation_accuracy(exp / "experience.glb", traj),
               "audio_mp3_bytes": (exp / "audio.mp3").stat().st_size, "audio_wav_bytes": (exp / "audio.wav").stat().st_size,
               "live": {k: cmp[k] for k in ("dynamic", "agree", "agreement", "per_flag", "counts", "step_stats_ms")},
               "disagree": [r["id"] for r in cmp["objects"] if not r["agree"]]}
        rows.append(row)
        print(f"{preset}: glb {sizes['experience.glb']['bytes'] / 1e3:.0f} kB (animation "
              f"{sizes['experience.glb']['animation_bytes'] / 1e3:.0f} kB, lossless {row['lossless_animation_bytes'] / 1e3:.0f} kB; "
              f"error {row['accuracy']['max_position_error_mm']:.2f} mm / {row['accuracy']['max_rotation_error_deg']:.3f} deg), "
              f"live glb {sizes['experience_live.glb']['bytes'] / 1e3:.0f} kB; live vs bake {cmp['agree']}/{cmp['dynamic']} "
              f"agree (disagree: {', '.join(row['disagree']) or '-'}); step {cmp['step_stats_ms']['mean']:.2f} ms mean, "
              f"{cmp['step_stats_ms']['p95']:.2f} p95", flush=True)
    total = sum(r["live"]["dynamic"] for r in rows)
    agree = sum(r["live"]["agree"] for r in rows)
    summary = {"intensity": a.intensity, "duration_s": a.duration, "record": a.record, "rows": rows,
               "agreement": agree / total if total else None}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bench.json").write_text(json.dumps(summary, indent=1))
    print(f"all presets: live and bake agree on {agree}/{total} dynamic objects ({100 * agree / max(total, 1):.0f} %)")
    if a.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
