"""The bpy-free glTF layer: compact animation, area-light stand-ins, names, audio, baked and live variants."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, validator_dir
from quake_addon.gltf.animation import add_recorded_animation, add_translation_channel, needed_keys, reduce_keys
from quake_addon.gltf.experience import (add_area_light_standins, add_audio_emitter, area_light_intensity_cd,
                                         baked_variant, gather_room, live_variant, loader_safe_names,
                                         viewer_extras_gltf)
from quake_addon.gltf.glb import (quat_xyzw_to_matrix, read_accessor, read_glb, to_gltf_quats, to_gltf_vecs,
                                  write_glb)


def _slerp_error(values, times, keep):
    """Largest angle (deg) between the recorded quaternions and the slerp of the kept keys."""
    from quake_addon.gltf.animation import _slerp
    kept = np.flatnonzero(keep)
    worst = 0.0
    for a, b in zip(kept[:-1], kept[1:]):
        if b - a < 2:
            continue
        u = (times[a + 1:b] - times[a]) / (times[b] - times[a])
        approx = _slerp(values[a], values[b], u)
        dots = np.abs(np.sum(approx * values[a + 1:b], axis=1))
        worst = max(worst, float(np.degrees(2 * np.arccos(np.clip(dots, -1, 1))).max()))
    return worst


def test_reduce_keys_keeps_the_bound_and_drops_most_keys():
    rng = np.random.default_rng(3)
    t = np.arange(1200) / 60.0
    # a shaken then settled object: decaying oscillation, a jump, a rest
    p = np.stack([0.03 * np.sin(7 * t) * np.exp(-t / 5), 0.01 * np.cos(3 * t), np.where(t > 12, 0.0, 0.002 * t)], 1)
    p += rng.normal(0, 1e-5, p.shape)
    keep = reduce_keys(p, t, 0.0005)
    kept = np.flatnonzero(keep)
    interp = np.stack([np.interp(t, t[kept], p[kept, k]) for k in range(3)], 1)
    assert np.linalg.norm(interp - p, axis=1).max() <= 0.0005 + 1e-12
    assert keep[0] and keep[-1] and keep.sum() < 0.5 * len(t)
    # tolerance 0: exactly the keys a constant run does not need
    assert np.array_equal(reduce_keys(p, t, 0.0), needed_keys(p))
    # rotations: slerp error bound in degrees
    ang = 0.4 * np.sin(2 * t)
    q = np.stack([np.zeros_like(t), np.sin(ang / 2), np.zeros_like(t), np.cos(ang / 2)], 1)
    keep_q = reduce_keys(q, t, 0.05, rotation=True)
    assert _slerp_error(q, t, keep_q) <= 0.05 + 1e-9
    assert keep_q.sum() < 0.5 * len(t)


def test_recorded_animation_round_trip_quantised_rotations():
    t = np.arange(300) / 60.0
    pos = np.zeros((300, 2, 3))
    pos[:, 0, 0] = 0.2 * np.sin(t)
    pos[:, 1] = [1.0, 2.0, 0.5]                      # at rest: no channel at all
    ang = np.radians(30) * np.sin(t)
    quat = np.zeros((300, 2, 4))
    quat[:, 0] = np.stack([np.cos(ang / 2), np.zeros_like(t), np.zeros_like(t), np.sin(ang / 2)], 1)   # about Z
    quat[:, 1, 0] = 1.0
    doc = {"asset": {"version": "2.0"}, "nodes": [{"name": "a"}, {"name": "b"}], "scenes": [{"nodes": [0, 1]}]}
    doc, binary = add_recorded_animation(doc, b"", ["a", "b"], t, pos, quat)
    doc, binary = read_glb(write_glb(doc, binary))
    anim = doc["animations"][0]
    assert {(c["target"]["node"], c["target"]["path"]) for c in anim["channels"]} == {(0, "translation"),
                                                                                     (0, "rotation")}
    assert doc["nodes"][1]["translation"] == pytest.approx([1.0, 0.5, -2.0])     # scene Y -> glTF -Z
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        out_acc = doc["accessors"][s["output"]]
        vals = read_accessor(doc, binary, s["output"])
        keys = read_accessor(doc, binary, s["input"])
        assert len(keys) < 150
        if ch["target"]["path"] == "rotation":
            assert out_acc["componentType"] == 5122 and out_acc["normalized"]
            truth = to_gltf_quats(quat[:, 0])
            idx = np.round(keys * 60).astype(int)          # keys are float32 frame times
            assert np.abs(vals - truth[idx]).max() <= 1 / 32767 + 1e-7
        else:
            truth = to_gltf_vecs(pos[:, 0])
            interp = np.stack([np.interp(t, keys, vals[:, k]) for k in range(3)], 1)
            assert np.linalg.norm(interp - truth, axis=1).max() <= 0.0005 + 1e-6


def test_area_light_standin_points_down_with_the_panels_flux():
    doc = {"nodes": [{"name": "Light.panel", "translation": [1, 2.5, -1]},
                     {"name": "Parent", "rotation": [0, math.sin(0.4), 0, math.cos(0.4)], "children": [2]},
                     {"name": "Light.child"}],
           "scenes": [{"nodes": [0, 1]}]}
    lights = [{"name": "Light.panel", "power_w": 60.0, "colour": [1, 1, 1], "size_m": 0.6, "direction": [0, 0, -1]},
              {"name": "Light.child", "power_w": 10.0, "colour": [1, 0.9, 0.8], "size_m": 0.3,
               "direction": [1, 0, 0]}]
    assert add_area_light_standins(doc, lights) == 2
    defs = doc["extensions"]["KHR_lights_punctual"]["lights"]
    assert defs[0]["type"] == "spot" and defs[0]["intensity"] == pytest.approx(60 * 683 / math.pi)
    assert defs[0]["spot"]["outerConeAngle"] == pytest.approx(math.pi / 2) and defs[0]["spot"]["innerConeAngle"] == 0
    # glTF lights shine along their node's -Z: down (-Y) for the ceiling panel
    aim = quat_xyzw_to_matrix(doc["nodes"][0]["rotation"]) @ [0, 0, -1]
    assert aim == pytest.approx([0, -1, 0], abs=1e-9)
    # under a rotated parent the world direction is still the panel's (scene +X = glTF +X)
    world = quat_xyzw_to_matrix(doc["nodes"][1]["rotation"]) @ quat_xyzw_to_matrix(doc["nodes"][2]["rotation"])
    assert world @ [0, 0, -1] == pytest.approx([1, 0, 0], abs=1e-9)
    # flux: three.js's smoothstep cone over the hemisphere integrates to pi, like Lambert's cosine
    c = np.linspace(0, 1, 200001)
    assert 2 * math.pi * np.trapz(3 * c ** 2 - 2 * c ** 3, c) == pytest.approx(math.pi, rel=1e-6)
    assert area_light_intensity_cd(math.pi) == pytest.approx(683.0)


def test_names_survive_loaders_and_stay_unique():
    doc = {"nodes": [{"name": "Room.shell"}, {"name": "desk_1.part.000"}, {"name": "Room_shell"},
                     {"name": "a[b]:c/d"}], "meshes": [{"name": "Room.shell"}]}
    mapping = loader_safe_names(doc)
    names = [n["name"] for n in doc["nodes"]]
    assert names == ["Room_shell", "desk_1_part_000", "Room_shell_1", "a_b__c_d"]
    assert mapping["Room.shell"] == "Room_shell" and doc["meshes"][0]["name"] == "Room_shell"
    # three.js's PropertyBinding.sanitizeNodeName removes [ ] . : / and turns spaces into _
    assert all(not set(n) & set("[].:/ ") for n in names)


def test_viewer_extras_in_gltf_axes():
    v = viewer_extras_gltf({"position": [1.0, 2.0, 1.2], "forward": [0.0, 1.0, 0.0], "up": [0, 0, 1], "yaw_deg": 90})
    assert v["position"] == [1.0, 1.2, -2.0] and v["forward"] == [0.0, 0.0, -1.0] and v["up"] == [0, 1, 0]


def _experience_doc():
    """A document shaped like the exporter's: two bodies with box colliders, a room, a camera, a shell."""
    box = {"type": "box", "box": {"size": [0.5, 0.5, 0.5]}}
    nodes = [
        {"name": "Viewer", "camera": 0, "translation": [0, 1.2, 0]},
        {"name": "Room.shell"},
        {"name": "box_a", "children": [4], "extensions": {"OMI_physics_body": {"motion": {"type": "dynamic", "mass": 5.0}}},
         "extras": {"quake_id": "box_a", "quake_friction": 0.5, "quake_restitution": 0.1}},
        {"name": "box_b", "children": [5], "translation": [1.0, 0.25, -2.0],
         "extensions": {"OMI_physics_body": {"motion": {"type": "static"}}}},
        {"name": "box_a.part.000", "extensions": {"OMI_physics_body": {"collider": {"shape": 0}}}},
        {"name": "box_b.part.000", "extensions": {"OMI_physics_body": {"collider": {"shape": 0}}}},
        {"name": "Room.collider.000", "extensions": {"OMI_physics_body": {"collider": {"shape": 1}}}},
        {"name": "Room.colliders", "children": [6], "extensions": {"OMI_physics_body": {"motion": {"type": "static"}}},
         "extras": {"quake_room": True, "quake_friction": 0.6, "quake_restitution": 0.1}},
    ]
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0, 1, 2, 3, 7]}], "nodes": nodes,
           "cameras": [{"type": "perspective", "perspective": {"yfov": 1.0, "znear": 0.05}}],
           "extensions": {"OMI_physics_shape": {"shapes": [box, {"type": "box", "box": {"size": [4, 0.1, 4]}}]}},
           "extensionsUsed": ["OMI_physics_body", "OMI_physics_shape"], "extras": {"viewer": {"camera": "Viewer"}}}
    t = np.arange(120) / 60.0
    pos = np.zeros((120, 1, 3))
    pos[:, 0, 0] = 0.1 * t
    quat = np.tile([1.0, 0, 0, 0], (120, 1, 1))
    doc, binary = add_recorded_animation(doc, b"", ["box_a"], t, pos, quat)
    doc, binary = add_translation_channel(doc, binary, 0, t, np.tile([0, 0, 1.2], (120, 1)) + 0.01 * np.sin(9 * t)[:, None])
    return doc, binary, t


def test_baked_and_live_variants(tmp_path):
    doc, binary, t = _experience_doc()
    room = gather_room(doc, ["Viewer", "Room.shell"])
    add_audio_emitter(doc, "audio.mp3", duration_s=2.0)
    assert doc["nodes"][room]["name"] == "Room" and set(doc["nodes"][room]["children"]) == {6, 0, 1}
    assert doc["scenes"][0]["nodes"] == [2, 3, 7]
    baked = baked_variant(doc)
    assert baked["nodes"][2]["extensions"]["OMI_physics_body"]["motion"]["type"] == "kinematic"
    assert baked["nodes"][3]["extensions"]["OMI_physics_body"]["motion"]["type"] == "static"   # fixed stays fixed
    disp = np.zeros((len(t), 3))
    disp[60:, 0] = 0.05 * np.sin(np.arange(60) / 6)
    live, live_bin = live_variant(doc, binary, room, t, disp)
    assert live["nodes"][2]["extensions"]["OMI_physics_body"]["motion"] == {"type": "dynamic", "mass": 5.0}
    assert live["nodes"][room]["extensions"]["OMI_physics_body"]["motion"] == {"type": "kinematic"}
    targets = {(c["target"]["node"], c["target"]["path"]) for c in live["animations"][0]["channels"]}
    assert targets == {(0, "translation"), (room, "translation"), (3, "translation")}   # no loose furniture
    # the fixed box is bolted to the building: kinematic, at its rest place plus the ground's displacement
    assert live["nodes"][3]["extensions"]["OMI_physics_body"]["motion"] == {"type": "kinematic"}
    fixed = next(c for c in live["animations"][0]["channels"] if c["target"]["node"] == 3)
    fs = live["animations"][0]["samplers"][fixed["sampler"]]
    fixed_track, fixed_keys = read_accessor(live, live_bin, fs["output"]), read_accessor(live, live_bin, fs["input"])
    assert fixed_track[0] == pytest.approx([1.0, 0.25, -2.0])
    assert np.interp(t, fixed_keys, fixed_track[:, 0]) - 1.0 == pytest.approx(disp[:, 0], abs=1e-6)
    ch = next(c for c in live["animations"][0]["channels"] if c["target"]["node"] == room)
    s = live["animations"][0]["samplers"][ch["sampler"]]
    track = read_accessor(live, live_bin, s["output"])
    keys = read_accessor(live, live_bin, s["input"])
    interp = np.interp(t, keys, track[:, 0])
    assert np.abs(interp - disp[:, 0]).max() < 1e-7                          # the ground motion, lossless
    audio = live["extensions"]["KHR_audio_emitter"]
    assert audio["emitters"][0]["type"] == "global" and audio["audio"][0]["uri"] == "audio.mp3"
    assert live["scenes"][0]["extensions"]["KHR_audio_emitter"]["emitters"] == [0]
    for d, b, name in ((baked, binary, "baked.glb"), (live, live_bin, "live.glb")):
        loader_safe_names(d)
        (tmp_path / name).write_bytes(write_glb(d, b))
    from quake_addon.gltf.validator import validate_glb
    for name in ("baked.glb", "live.glb"):
        report = validate_glb(tmp_path / name, validator_dir())
        assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
        codes = {m["code"] for m in report["issues"]["messages"]}
        assert "UNUSED_OBJECT" not in codes, report["issues"]["messages"][:5]


def test_gltf_and_outcome_code_import_without_blender():
    code = ("import sys; import quake_addon.gltf.experience, quake_addon.gltf.animation, "
            "quake_addon.experience.outcomes, quake_addon.experience.live, quake_addon.player, "
            "quake_addon.gltf.validator; "
            "print('bpy' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


def test_omi_physics_from_plain_bodies(tmp_path):
    """add_omi_physics: a dynamic box body, a fixed convex one and the room, in glTF's axes, validator-clean."""
    from quake_addon.gltf.physics import add_omi_physics
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0, 1]}],
           "nodes": [{"name": "crate"}, {"name": "vase"}]}
    tetra = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.3]]
    bodies = [{"node": "crate", "id": "crate", "type": "dynamic", "mass": 12.5, "friction": 0.49, "restitution": 0.1,
               "parts": [{"name": "crate.part.000", "kind": "box", "size": [0.4, 0.6, 0.2],
                          "translation": [0.0, 0.1, 0.05], "rotation": [1, 0, 0, 0]}]},
              {"node": "vase", "id": "vase", "type": "static", "mass": 1.0, "friction": 0.5, "restitution": 0.2,
               "parts": [{"name": "vase.part.000", "kind": "convex", "vertices": tetra}]}]
    room = {"parts": [{"name": "Room.collider.000", "kind": "box", "size": [4, 3, 0.25],
                       "translation": [2, 1.5, -0.125]}], "friction": 0.6, "restitution": 0.1}
    doc, binary = add_omi_physics(doc, b"", bodies, room, extras={"quake": {"fps": 60}})
    shapes = doc["extensions"]["OMI_physics_shape"]["shapes"]
    crate = doc["nodes"][0]
    assert crate["extensions"]["OMI_physics_body"]["motion"]["mass"] == 12.5
    assert crate["extras"] == {"quake_id": "crate", "quake_friction": 0.49, "quake_restitution": 0.1}
    part = doc["nodes"][crate["children"][0]]
    assert shapes[part["extensions"]["OMI_physics_body"]["collider"]["shape"]]["box"]["size"] == [0.4, 0.2, 0.6]
    assert part["translation"] == [0.0, 0.05, -0.1]                       # scene (x, y, z) -> glTF (x, z, -y)
    assert doc["nodes"][1]["extensions"]["OMI_physics_body"]["motion"] == {"type": "static"}
    hull = shapes[doc["nodes"][doc["nodes"][1]["children"][0]]["extensions"]["OMI_physics_body"]["collider"]["shape"]]
    pts = read_accessor(doc, binary, doc["meshes"][hull["convex"]["mesh"]]["primitives"][0]["attributes"]["POSITION"])
    assert pts.max(axis=0) == pytest.approx([0.1, 0.3, 0.0]) and pts.min(axis=0) == pytest.approx([0, 0, -0.1])
    room_node = doc["nodes"][doc["scenes"][0]["nodes"][-1]]
    assert room_node["extras"]["quake_room"] and room_node["extensions"]["OMI_physics_body"]["motion"]["type"] == "static"
    (tmp_path / "omi.glb").write_bytes(write_glb(doc, binary))
    from quake_addon.gltf.validator import validate_glb
    report = validate_glb(tmp_path / "omi.glb", validator_dir())
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
