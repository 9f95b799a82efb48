"""The Blender add-on under the bpy module: register/unregister, operators, extension install.

Each check runs in a fresh interpreter: bpy must be imported before pymeshlab
(blender-facts.md), and add-on registration is process-global state.
"""
import json
import subprocess
import sys
import textwrap

import pytest

from conftest import QUAKES, ROOT

pytestmark = pytest.mark.bpy
JMA = str(QUAKES / "jma_csv" / "AA06EA01.csv")


def run_blender_python(code: str, tmp_path, env_extra=None) -> dict:
    import os
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender_user"))
    env.update(env_extra or {})
    script = tmp_path / "script.py"
    script.write_text(textwrap.dedent(code))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    lines = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")]
    assert r.returncode == 0 and lines, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def test_register_operators_and_panel(tmp_path):
    out = run_blender_python(f"""
        import json, bpy
        import quake_addon
        quake_addon.register()
        s = bpy.context.scene.quake
        s.record_path = {JMA!r}
        r1 = bpy.ops.quake.record_intensity()
        s.target_class = "6-"
        s.motion_path = {str(tmp_path / "motion.npz")!r}
        r2 = bpy.ops.quake.make_motion()
        res = dict(r1=list(r1), r2=list(r2), intensity=s.last_intensity, cls=s.last_class,
                   scale=s.last_scale_factor, panel=hasattr(bpy.types, "QUAKE_PT_earthquake"))
        s.record_path = "/nonexistent.csv"
        try:   # an ERROR report becomes RuntimeError when an operator is called from Python
            res["r3"] = list(bpy.ops.quake.record_intensity())
        except RuntimeError as exc:
            res["r3"] = str(exc)
        quake_addon.unregister()
        res["unregistered"] = not hasattr(bpy.types.Scene, "quake")
        print("RESULT " + json.dumps(res))
    """, tmp_path)
    assert out["r1"] == ["FINISHED"] and out["r2"] == ["FINISHED"]
    assert out["cls"] == "6-" and out["intensity"] == pytest.approx(5.7)
    assert out["scale"] == pytest.approx(1.99, rel=0.02)
    assert out["panel"] and out["unregistered"]
    assert "/nonexistent.csv" in out["r3"] and "Traceback" not in out["r3"]
    assert (tmp_path / "motion.npz").exists() and (tmp_path / "motion.json").exists()


def test_extension_builds_validates_and_installs(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "build_extension.py"), "--out", str(tmp_path / "ext"),
                        "--platforms", "none"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    zip_path = r.stdout.strip().splitlines()[-1]
    out = run_blender_python(f"""
        import json, bpy, addon_utils
        bpy.ops.extensions.package_install_files(repo="user_default", filepath={zip_path!r}, enable_on_install=True)
        enabled = [m for m in bpy.context.preferences.addons.keys() if m.endswith("quake_addon")]
        bpy.context.scene.quake.record_path = {JMA!r}
        r = bpy.ops.quake.record_intensity()
        print("RESULT " + json.dumps(dict(enabled=enabled, r=list(r), i=bpy.context.scene.quake.last_intensity)))
    """, tmp_path)
    assert out["enabled"] == ["bl_ext.user_default.quake_addon"]
    assert out["r"] == ["FINISHED"] and out["i"] == pytest.approx(5.1)


def test_artist_round_trip_through_operators(tmp_path):
    """Load a scene model with the add-on, move an object and change a mass, write back: scene.json changes."""
    from quake_addon.scene_model import load_scene_model, save_scene_model
    from test_scene_model import build_model
    folder = tmp_path / "scene"
    save_scene_model(build_model(folder), folder)
    before = load_scene_model(folder)
    first = before.objects[0].id
    out = run_blender_python(f"""
        import json, bpy
        import quake_addon
        quake_addon.register()
        bpy.ops.wm.read_homefile(use_empty=True)
        quake_addon.register() if not hasattr(bpy.types.Scene, "quake") else None
        bpy.context.scene.quake.scene_path = {str(folder)!r}
        r1 = bpy.ops.quake.load_scene_model()
        ob = [o for o in bpy.data.objects if o.get("quake_id") == {first!r} and o.get("quake_role") == "object"][0]
        ob.location.x += 0.5
        ob.rigid_body.mass = 42.0
        r2 = bpy.ops.quake.write_back_scene_model()
        print("RESULT " + json.dumps(dict(r1=list(r1), r2=list(r2))))
    """, tmp_path)
    assert out == {"r1": ["FINISHED"], "r2": ["FINISHED"]}
    after = load_scene_model(folder)
    a, b = before.object_by_id(first), after.object_by_id(first)
    assert b.mass == pytest.approx(42.0)
    assert b.pose.location[0] == pytest.approx(a.pose.location[0] + 0.5, abs=1e-4)
