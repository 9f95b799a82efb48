"""Blender runtime: scene build, inertial-force shaking, recording, outcomes, glTF export, write-back.

Every bpy check runs in a fresh interpreter (bpy state is process-global).
Scene models and motions are made here with the pure-Python API
(``blender_fixtures``) and passed to the child by path.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import blender_fixtures as bf
from conftest import ROOT, validator_dir

pytestmark = pytest.mark.bpy
TESTS = Path(__file__).resolve().parent


def run_bpy(code: str, tmp_path: Path, timeout: float = 300) -> dict:
    """Run ``code`` in a fresh Python with bpy; it prints ``RESULT <json>``; return the JSON."""
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender_user"))
    script = tmp_path / "script.py"
    script.write_text(f"import sys\nsys.path.insert(0, {str(TESTS)!r})\nimport bpy\n" + textwrap.dedent(code))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                       env=env)
    lines = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")]
    assert r.returncode == 0 and lines, f"stdout:\n{r.stdout[-4000:]}\nstderr:\n{r.stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("room") / "scene"
    bf.build_room_model(folder)
    return folder


@pytest.fixture(scope="module")
def motions(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("motions")
    # intensity 3 at 120 Hz: the build resamples it to the 60 fps frame rate
    return {"3": bf.quake_motion(d / "i3.npz", "3", rate_hz=120.0),
            "6+": bf.quake_motion(d / "i6p.npz", "6+", rate_hz=60.0)}


# --------------------------------------------------------------------------
def test_rest_determinism_and_weak_quake(room, motions, tmp_path):
    """Settle + 10 s without excitation: < 1 mm; two runs bit-identical; at intensity 3 nothing moves > 5 mm."""
    out = run_bpy(f"""
        import json, numpy as np, bpy
        from quake_addon.blender.session import run_build
        from quake_addon.blender.recording import load_trajectories
        msgs = []
        s1 = run_build({str(room)!r}, {str(motions['3'])!r}, {str(tmp_path / 'a')!r}, progress=msgs.append)
        handlers_left = len(bpy.app.handlers.frame_change_pre)
        s2 = run_build({str(room)!r}, {str(motions['3'])!r}, {str(tmp_path / 'b')!r}, progress=None)
        a = load_trajectories({str(tmp_path / 'a' / 'trajectories.npz')!r})
        b = load_trajectories({str(tmp_path / 'b' / 'trajectories.npz')!r})
        same = all(np.array_equal(a[k], b[k]) for k in ("positions", "quaternions", "gravity", "times"))
        print("RESULT " + json.dumps(dict(same=same, handlers_left=handlers_left, msgs=msgs,
                                          shape=list(a["positions"].shape), shake_start_s=float(a["shake_start_s"]),
                                          rest2=s2["rest_max_displacement_mm"])))
    """, tmp_path)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert out["same"], "two identical runs must give bit-identical trajectories"
    assert out["handlers_left"] == 0
    assert summary["rest_max_displacement_mm"] < 1.0 and summary["rest_ok"]
    assert out["rest2"] == summary["rest_max_displacement_mm"]
    for o in summary["objects"]:
        assert o["rest_displacement_mm"] < 1.0, o["id"]
        assert o["max_displacement_m"] < 0.005, (o["id"], o["max_displacement_m"])
        assert not (o["slid"] or o["toppled"] or o["fell"]), o["id"]
    # summary schema
    for key in ("format", "version", "quake", "simulation", "experience", "rest_max_displacement_mm", "objects",
                "counts", "files", "impacts", "sounds_played"):
        assert key in summary, key
    assert summary["impacts"] is None and summary["sounds_played"] is None
    assert summary["quake"]["achieved_class"] == "3" and summary["quake"]["scale_factor"] > 0
    assert summary["quake"]["motion_rate_hz"] == 120.0
    sim = summary["simulation"]
    assert sim["sim_rate_hz"] == 120.0 and sim["fps"] == 60 and sim["substeps"] == 2
    assert sim["timeline"]["shake_frames"] == 1200  # 20 s at 60 fps after resampling from 120 Hz
    exp = summary["experience"]
    assert exp["frames"] == 60 + 1200 + 1 and exp["shake_start_s"] == 1.0
    assert out["shape"] == [exp["frames"], 8, 3]
    assert summary["counts"]["fixed"] == 1 and summary["counts"]["dynamic"] == 7
    for key in ("id", "name", "max_displacement_m", "slid", "toppled", "fell", "final_location", "final_yaw_deg"):
        assert key in summary["objects"][0]
    assert set(summary["counts"]) >= {"objects", "dynamic", "moved", "slid", "toppled", "fell"}
    for name in ("experience.blend", "experience.glb", "trajectories.npz", "summary.json"):
        assert (tmp_path / "a" / name).is_file()
    assert not [p.name for p in (tmp_path / "a").iterdir() if ".tmp" in p.name]
    phases = " ".join(out["msgs"])
    for word in ("build", "settle", "stability", "shake", "rest check", "export", "done"):
        assert word in phases


def test_strong_quake_topples_ornament_glb_and_blend(room, motions, tmp_path):
    """At 6+ the tall ornament topples or moves; the glb validates with OMI physics; the .blend replays."""
    vdir = validator_dir()
    out_dir = tmp_path / "out"
    out = run_bpy(f"""
        import json, numpy as np, bpy
        from quake_addon.blender.session import run_build
        from quake_addon.blender.recording import load_trajectories
        from quake_addon.blender.export_gltf import validate_glb
        s = run_build({str(room)!r}, {str(motions['6+'])!r}, {str(out_dir)!r}, progress=None)
        tr = load_trajectories({str(out_dir / 'trajectories.npz')!r})
        bpy.ops.wm.open_mainfile(filepath={str(out_dir / 'experience.blend')!r})
        sc = bpy.context.scene
        err = 0.0
        for k in (0, 300, len(tr["times"]) - 1):
            sc.frame_set(int(tr["frames"][k]))
            for o, i in enumerate(tr["object_ids"]):
                p = np.array(bpy.data.objects[str(i)].matrix_world.translation)
                err = max(err, float(np.abs(p - tr["positions"][k, o]).max()))
        report = validate_glb({str(out_dir / 'experience.glb')!r}, {str(vdir)!r})
        print("RESULT " + json.dumps(dict(err=err, rb_enabled=sc.rigidbody_world.enabled,
                                          frames=[sc.frame_start, sc.frame_end], issues=report["issues"],
                                          ids=[str(x) for x in tr["object_ids"]])))
    """, tmp_path)
    summary = json.loads((out_dir / "summary.json").read_text())
    by_id = {o["id"]: o for o in summary["objects"]}
    orn = by_id["ornament"]
    assert orn["toppled"] or orn["max_displacement_m"] > 0.05, orn
    assert summary["quake"]["achieved_class"] == "6+"
    assert summary["rest_max_displacement_mm"] < 1.0
    # the .blend plays the recorded motion (keyframes, simulation off)
    assert out["err"] < 1e-6 and out["rb_enabled"] is False
    assert out["frames"] == [1, summary["experience"]["frames"]]
    # glb: valid, OMI physics for every object and the room
    issues = out["issues"]
    assert issues["numErrors"] == 0, issues["messages"][:10]


def test_glb_contents(room, motions, tmp_path):
    """OMI_physics_body/shape in the GLB of a short run: bodies, shapes, hull mesh, one animation from t=0."""
    out_dir = tmp_path / "out"
    out = run_bpy(f"""
        import json
        from quake_addon.blender.session import run_build
        from quake_addon.blender.export_gltf import read_glb
        run_build({str(room)!r}, {str(motions['6+'])!r}, {str(out_dir)!r}, duration_s=2.0, stability_s=1.0,
                  progress=None)
        data = open({str(out_dir / 'experience.glb')!r}, "rb").read()
        doc, binary = read_glb(data)
        # Blender's own animation export of the keyframed .blend, for comparison
        from quake_addon.blender.export_gltf import export_glb
        export_glb({str(out_dir / 'blender_anim.glb')!r})
        doc2, _ = read_glb(open({str(out_dir / 'blender_anim.glb')!r}, "rb").read())
        print("RESULT " + json.dumps(dict(doc=doc, doc2=doc2, length=len(data), binlen=len(binary))))
    """, tmp_path)
    doc = out["doc"]
    (anim2,) = out["doc2"]["animations"]
    t2 = out["doc2"]["accessors"][anim2["samplers"][0]["input"]]
    assert t2["min"] == [0] and t2["max"][0] == pytest.approx(3.0, abs=1e-3)
    assert {c["target"]["path"] for c in anim2["channels"]} == {"translation", "rotation"}
    assert out["length"] % 4 == 0 and out["binlen"] % 4 == 0
    assert {"OMI_physics_body", "OMI_physics_shape"} <= set(doc["extensionsUsed"])
    shapes = doc["extensions"]["OMI_physics_shape"]["shapes"]
    nodes = doc["nodes"]
    by_name = {n["name"]: n for n in nodes}
    body = by_name["ornament"]["extensions"]["OMI_physics_body"]["motion"]
    # the baked file: bodies follow the animation (kinematic), their mass kept for reference
    assert body["type"] == "kinematic" and body["mass"] == pytest.approx(0.7, rel=1e-6)
    assert body["linearVelocity"] == [0, 0, 0] and body["angularVelocity"] == [0, 0, 0]
    # ornament: 0.05 x 0.05 x 0.4 box, its Z edge becomes glTF's Y
    (child,) = by_name["ornament"]["children"]
    shape = shapes[nodes[child]["extensions"]["OMI_physics_body"]["collider"]["shape"]]
    assert shape["type"] == "box" and shape["box"]["size"] == pytest.approx([0.05, 0.4, 0.05])
    assert len(by_name["cabinet"]["children"]) == 2
    (vchild,) = by_name["vase"]["children"]
    vshape = shapes[nodes[vchild]["extensions"]["OMI_physics_body"]["collider"]["shape"]]
    assert vshape["type"] == "convex" and 0 <= vshape["convex"]["mesh"] < len(doc["meshes"])
    room_node = by_name["Room"]
    assert room_node["extensions"]["OMI_physics_body"]["motion"]["type"] == "static"
    colliders = [c for c in room_node["children"] if "collider" in nodes[c].get("extensions", {}).get("OMI_physics_body", {})]
    assert len(colliders) == 6
    # the shell, both lights and the camera ride on the room body (loader-safe names: no dots)
    assert {nodes[c]["name"] for c in room_node["children"]} - {nodes[c]["name"] for c in colliders} == {
        "Room_shell", "Light_ceiling_0", "Light_panel_0", "Viewer"}
    assert nodes.index(room_node) in doc["scenes"][0]["nodes"]
    assert by_name["counter"]["extensions"]["OMI_physics_body"]["motion"] == {"type": "static"}
    assert not any(c["target"]["node"] == nodes.index(by_name["counter"]) for c in doc["animations"][0]["channels"])
    # colliders never render: no part has a mesh
    assert not any("mesh" in n for n in nodes if "_part_" in n["name"] or n["name"].startswith("Room_collider_"))
    assert not any("." in n["name"] for n in nodes)
    (anim,) = doc["animations"]
    t_in = doc["accessors"][anim["samplers"][0]["input"]]
    assert t_in["min"] == [0] and t_in["max"][0] == pytest.approx(3.0, abs=1e-3)  # 1 s lead-in + 2 s
    assert doc["extras"]["quake"]["shake_start_s"] == 1.0


def test_constant_push_slides_low_friction_box_only(tmp_path):
    """3 m/s^2 for 1 s: mu 0.2 slides 0.5 (a - mu g) t^2 (within 10 %), mu 0.8 stays put."""
    scene = tmp_path / "slide"
    bf.build_slide_model(scene)
    motion = bf.constant_push_motion(tmp_path / "push.npz", accel=(3.0, 0.0, 0.0), push_s=1.0, total_s=2.0)
    out = run_bpy(f"""
        import json
        from quake_addon.blender.session import run_build
        from quake_addon.blender.recording import load_trajectories
        s = run_build({str(scene)!r}, {str(motion)!r}, {str(tmp_path / 'out')!r}, stability_s=2.0, progress=None)
        tr = load_trajectories({str(tmp_path / 'out' / 'trajectories.npz')!r})
        k0 = int(round(float(tr["shake_start_s"]) * float(tr["fps"])))
        a_room = tr["room_acceleration"]
        res = {{"a_first": a_room[k0 + 1].tolist(), "a_before": a_room[k0].tolist()}}
        for o, i in enumerate(tr["object_ids"]):
            p = tr["positions"][:, o]
            res[str(i)] = dict(dx_1s=float(p[k0 + 60, 0] - p[k0, 0]), dy_1s=float(p[k0 + 60, 1] - p[k0, 1]),
                               first=float(p[k0 + 1, 0] - p[k0, 0]))
        print("RESULT " + json.dumps(dict(res=res, outcomes={{o["id"]: o for o in s["objects"]}})))
    """, tmp_path)
    a, g = 3.0, 9.81
    low, high = out["res"]["slider_low"], out["res"]["slider_high"]
    assert out["res"]["a_first"] == pytest.approx([3.0, 0.0, 0.0], abs=1e-9)   # for the impact detector
    assert out["res"]["a_before"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    expected = -0.5 * (a - 0.2 * g) * 1.0 ** 2       # the room accelerates +X: objects slide to -X
    assert low["dx_1s"] == pytest.approx(expected, rel=0.10)
    assert abs(low["dy_1s"]) < 1e-3
    # the push acts from the first step after the shake start (no frame of delay):
    # two 120 Hz substeps of semi-implicit Euler move by 3 (a - mu g) h^2
    assert low["first"] == pytest.approx(-3 * (a - 0.2 * g) / 120 ** 2, rel=0.05)
    assert abs(high["dx_1s"]) < 1e-3 and abs(high["dy_1s"]) < 1e-3
    assert out["outcomes"]["slider_low"]["slid"] and not out["outcomes"]["slider_high"]["slid"]
    assert not out["outcomes"]["slider_low"]["toppled"]


def test_write_back_artist_edits(room, tmp_path):
    """Moved object, changed mass / friction, deleted object go back to scene.json; nothing else changes."""
    folder = tmp_path / "scene"
    shutil.copytree(room, folder)
    before = (folder / "scene.json").read_bytes()
    out = run_bpy(f"""
        import json, math, bpy
        from quake_addon.scene_model import load_scene_model
        from quake_addon.blender.scene_build import build_scene, write_back
        model = load_scene_model({str(folder)!r})
        built = build_scene(model, {str(folder)!r})
        # untouched scene: writing back changes nothing
        same = write_back(model, {str(folder)!r}, save=False) == model.validate()
        ob = built["objects"]["low_box"]
        ob.location.x += 0.5
        ob.rotation_quaternion = (math.cos(math.radians(15)), 0.0, 0.0, math.sin(math.radians(15)))
        built["objects"]["cabinet"].rigid_body.mass = 75.0
        built["objects"]["stack_2"].rigid_body.friction = 0.5        # Bullet's value: sqrt of the material
        bpy.data.objects.remove(built["objects"]["vase"])
        write_back(model, {str(folder)!r})
        print("RESULT " + json.dumps(dict(same=same)))
    """, tmp_path)
    assert out["same"]
    from quake_addon.scene_model import load_scene_model
    old = json.loads(before)
    new = load_scene_model(folder)
    ids = [o.id for o in new.objects]
    assert "vase" not in ids and len(ids) == len(old["objects"]) - 1
    box = new.object_by_id("low_box")
    assert box.pose.location == pytest.approx([1.5, 1.0, 0.0], abs=1e-5)   # origin, not the centre of mass
    assert box.pose.rotation == pytest.approx([np.cos(np.radians(15)), 0, 0, np.sin(np.radians(15))], abs=1e-6)
    assert new.object_by_id("cabinet").mass == pytest.approx(75.0)
    assert new.object_by_id("stack_2").friction == pytest.approx(0.25)       # the material value
    # untouched objects keep their exact values (no float32 round-off written back)
    old_orn = next(o for o in old["objects"] if o["id"] == "ornament")
    assert new.object_by_id("ornament").to_dict() == old_orn
    assert not [p.name for p in folder.iterdir() if ".tmp" in p.name]
