"""Which object collider should a reconstruction use?  Rest check and JMA-table behaviour; not a test.

    .venv/bin/python scripts/bench_colliders.py [--room bedroom] [--data out/bench_recon]
        [--intensities 4,5+,6-,6+] [--duration 20] [--json]

Thesis 3.3.8 gives each object the union of its patches' boxes; a convex decomposition of the closed
mesh (CoACD, collision-aware) is tighter.  This benchmark takes a room of ``scripts/bench_recon.py``
(its reconstruction under ``--data/<room>/scene``, made by that benchmark), redoes the objects stage
with ``collider_method="convex"`` into ``<room>/scene_convex`` (the other stages reused), and shakes
three scenes with the same record scaled to each intensity: the room's ground-truth scene model
(``quake world``), the reconstruction with box colliders, the one with convex colliders.  Per scene:
the 10 s rest check (worst object, mm) and, per intensity, how many objects moved / slid / toppled /
fell; per reconstruction the agreement with the truth: the share of matched objects (3-D box IoU
≥ 0.25, ``recon/evaluation.py``) whose outcome (none, moved, slid, toppled, fell) is the true
object's.  The ground truth is read only here.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from quake_addon.atomic import json_safe, write_json_atomic  # noqa: E402

RECORD = ROOT / "samples" / "quakes" / "AA06EA01.csv"


def outcome(o: dict) -> str:
    for k in ("fell", "toppled", "slid", "moved"):
        if o.get(k):
            return k
    return "none"


def convex_scene(room_dir: Path, say) -> Path:
    """The room's reconstruction again with CoACD colliders (poses, frame, lights, shell reused)."""
    from quake_addon.recon.object_collider import ObjectParams
    from quake_addon.recon.pipeline import ReconParams, reconstruct
    src, dst = room_dir / "scene", room_dir / "scene_convex"
    if not (src / "scene.json").exists():
        raise SystemExit(f"{src}: no reconstruction; run scripts/bench_recon.py --rooms {room_dir.name} first")
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    params = ReconParams(objects=dataclasses.replace(ObjectParams(), collider_method="convex"))
    t0 = time.perf_counter()
    reconstruct([room_dir / "clouds"], dst, params=params, progress=None)
    say(f"convex colliders: objects stage again in {time.perf_counter() - t0:.0f} s")
    return dst


def truth_scene(room_dir: Path) -> Path:
    """The room's ground-truth scene model, as ``quake world`` writes it."""
    from quake_addon.scanner.world import build_room, load_room_spec
    out = room_dir / "truth_scene"
    if not (out / "scene.json").exists():
        build_room(load_room_spec(room_dir / "session" / "room.json")).write_scene_model(out)
    return out


def shake(scene: Path, intensities, duration: float, out: Path, say) -> dict:
    from quake_addon.blender.experience import build_experience
    from quake_addon.stdio import stdout_to_stderr
    from quake_addon.experience.options import ExperienceOptions
    res = {}
    for inten in intensities:
        t = time.perf_counter()
        with stdout_to_stderr():
            s = build_experience(scene, [str(RECORD)], out / inten,
                                 ExperienceOptions(intensity=inten, duration_s=duration), progress=None)
        res[inten] = {"rest_mm": s["rest_max_displacement_mm"], "counts": s["counts"],
                      "objects": {o["id"]: outcome(o) for o in s["objects"] if o["dynamic"]}}
        c = s["counts"]
        say(f"  {scene.name} {inten}: moved {c['moved']} slid {c['slid']} toppled {c['toppled']} fell {c['fell']}, "
            f"rest {s['rest_max_displacement_mm']:.3f} mm ({time.perf_counter() - t:.0f} s)")
    return res


def matches(scene: Path, room_dir: Path) -> dict[str, str]:
    """Reconstructed object id -> true object id (box IoU >= 0.25)."""
    from quake_addon.recon import evaluation
    from quake_addon.scene_model import load_scene_model
    err = evaluation.scene_errors(load_scene_model(scene), room_dir / "clouds", room_dir / "session" / "room.json",
                                  scene)
    return {r: t for r, t, _ in err["objects"]["iou0.25"]["matches"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--room", default="bedroom", help="a room of scripts/bench_recon.py (default bedroom)")
    ap.add_argument("--data", default=str(ROOT / "out" / "bench_recon"))
    ap.add_argument("--intensities", default="4,5+,6-,6+")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of the strongest shaking")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    say = (lambda m: print(m, file=sys.stderr, flush=True))
    room_dir = Path(a.data) / a.room
    intensities = [s.strip() for s in a.intensities.split(",") if s.strip()]
    scenes = {"truth": truth_scene(room_dir), "boxes": room_dir / "scene", "convex": convex_scene(room_dir, say)}
    runs = {k: shake(v, intensities, a.duration, room_dir / "colliders" / k, say) for k, v in scenes.items()}
    result = {"room": a.room, "record": RECORD.name, "duration_s": a.duration, "runs": runs, "agreement": {}}
    for k in ("boxes", "convex"):
        m = matches(scenes[k], room_dir)
        agree = {}
        for inten in intensities:
            rec, tru = runs[k][inten]["objects"], runs["truth"][inten]["objects"]
            pairs = [(rec[r], tru[t]) for r, t in m.items() if r in rec and t in tru]
            agree[inten] = round(sum(x == y for x, y in pairs) / len(pairs), 3) if pairs else None
        result["agreement"][k] = {"matched": len(m), "per_intensity": agree}
    write_json_atomic(room_dir / "colliders" / "results.json", json_safe(result))
    if a.json:
        print(json.dumps(json_safe(result)))
        return 0
    print(f"{a.room}: {RECORD.name}, {a.duration:g} s; per intensity moved/slid/toppled/fell, and for the "
          "reconstructions the share of matched objects with the true object's outcome")
    for k, r in runs.items():
        rest = max(v["rest_mm"] for v in r.values())
        cells = "  ".join(f"{i}: {c['moved']}/{c['slid']}/{c['toppled']}/{c['fell']}"
                          + (f" ({result['agreement'][k]['per_intensity'][i]:.2f})" if k in result["agreement"]
                             and result["agreement"][k]["per_intensity"][i] is not None else "")
                          for i, c in ((i, r[i]["counts"]) for i in intensities))
        print(f"{k:<7} rest {rest:7.3f} mm  {cells}")
    print(f"(results also in {room_dir / 'colliders' / 'results.json'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
