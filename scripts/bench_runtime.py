"""Runtime benchmark of `quake build` (thesis 3.6 targets).

1. 120 s of shaking of the ``office`` preset (18 objects) at the default rate
   (60 fps x 2 substeps): wall time of simulation + bake + record/export +
   impacts + audio, from build_experience's summary (target: <= 60 s, 2x real time);
2. size of the .glb (target <= 30 MB);
3. stereo preview render throughput per engine, s/frame (Workbench preview
   preset; EEVEE 1 sample, 480x540 per eye), a few frames after the first.

    .venv/bin/python scripts/bench_runtime.py [--duration 120] [--frames 4] [--out out/bench_runtime] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="office")
    ap.add_argument("--record", default=str(ROOT / "samples/quakes/AA06EA01.csv"))
    ap.add_argument("--intensity", default="6+")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--frames", type=int, default=4, help="stereo frames rendered per engine (first excluded)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_runtime")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    from quake_addon.scanner.scan_jobs import world_scene
    world = world_scene(a.preset, a.out / f"world_{a.preset}").parent
    import bpy
    from quake_addon.blender.experience import build_experience
    from quake_addon.blender.render import PRESETS, RenderPreset, render_frames

    t = time.perf_counter()
    from quake_addon.experience.options import ExperienceOptions
    s = build_experience(world / "scene", [a.record], a.out / "build",
                         ExperienceOptions(intensity=a.intensity, duration_s=a.duration), progress=None, rebuild=True)
    build_wall = time.perf_counter() - t
    sim = s["simulation"]
    glb = Path(s["files"]["glb"])
    res = {"preset": a.preset, "objects": s["counts"]["objects"], "dynamic": s["counts"]["dynamic"],
           "shake_s": a.duration, "fps": sim["fps"], "substeps": sim["substeps"],
           "solver_iterations": sim["solver_iterations"], "cores": os.cpu_count(),
           "build_wall_s": build_wall, "phase_wall_s": {"simulation": sim["wall_s"], "experience": s.get("wall_s")},
           "x_realtime_total": a.duration / build_wall,
           "target_build_s": a.duration / 2, "build_ok": build_wall <= a.duration / 2,
           "glb_mb": glb.stat().st_size / 1e6, "glb_ok": glb.stat().st_size <= 30e6,
           "impacts": s.get("impacts"), "sounds_played": s.get("sounds_played"),
           "rest_max_displacement_mm": s["rest_max_displacement_mm"], "render": {}}
    scene = bpy.context.scene
    presets = {"workbench_preview": PRESETS["preview"],
               "eevee_1spp": RenderPreset("eevee_1spp", "BLENDER_EEVEE", 480, 540, 15, 1, "", "frames/eevee")}
    for name, p in presets.items():
        try:
            info = render_frames(scene, a.out / name, p, (1, 1 + a.frames), stereo=True)
            res["render"][name] = {"s_per_frame": info["s_per_frame"], "first_frame_s": info["first_frame_s"],
                                   "frames": info["frames"], "image_size": info["image_size"]}
        except Exception as e:  # noqa: BLE001 - report and go on
            res["render"][name] = {"error": f"{type(e).__name__}: {e}"}
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"{a.duration:g} s shaking, {res['objects']} objects ({res['dynamic']} dynamic), {res['cores']} cores, "
              f"{res['solver_iterations']} solver iterations")
        print(f"  build (sim + bake + glb + impacts + audio): {build_wall:.1f} s = {res['x_realtime_total']:.2f}x "
              f"real time (target <= {a.duration / 2:g} s): {'ok' if res['build_ok'] else 'MISSED'}")
        for k, v in (s.get("wall_s") or {}).items():
            print(f"    {k}: {v:.2f} s" if isinstance(v, (int, float)) else f"    {k}: {v}")
        print(f"  simulation phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in sim["wall_s"].items()))
        print(f"  glb: {res['glb_mb']:.2f} MB (target <= 30 MB): {'ok' if res['glb_ok'] else 'MISSED'}")
        for k, v in res["render"].items():
            print(f"  render {k}: " + (f"{v['s_per_frame']:.2f} s/frame stereo {v['image_size']} "
                                       f"(first {v['first_frame_s']:.2f} s)" if "error" not in v else v["error"]))
    (a.out / "bench.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
