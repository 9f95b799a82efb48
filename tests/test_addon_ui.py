"""The add-on's UI in a fresh bpy process: every panel draws (empty, loaded, with an experience), every
operator runs with EXEC_DEFAULT on the standard test room, errors are one line, unregister leaves nothing."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import blender_fixtures as bf
from conftest import ROOT

pytestmark = pytest.mark.bpy
DRIVER = ROOT / "tests" / "addon_ui_driver.py"


def run_driver(cfg: dict, tmp_path, env_extra=None, python=sys.executable) -> dict:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender_user"), **(env_extra or {}))
    r = subprocess.run([python, str(DRIVER), "--", json.dumps(cfg)], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path, env=env)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    res = json.loads(lines[-1][len("RESULT "):])
    assert "crash" not in res, res["crash"]
    return res


def test_every_panel_and_operator_in_blender(tmp_path):
    bf.build_room_model(tmp_path / "scene")
    cfg = {"record": str(bf.JMA_RECORD), "motion": str(tmp_path / "motion.npz"), "scene": str(tmp_path / "scene"),
           "experience": str(tmp_path / "exp"), "glb": str(tmp_path / "export.glb"), "build": True}
    res = run_driver(cfg, tmp_path)
    # panels draw on an empty scene, a loaded one and the experience; the object box appears when one is active
    for key in ("draw_empty", "draw_loaded", "draw_experience"):
        assert set(res[key]) == {"QUAKE_PT_scan", "QUAKE_PT_scene_model", "QUAKE_PT_earthquake",
                                 "QUAKE_PT_experience", "QUAKE_PT_render"}
    assert res["draw_loaded"]["QUAKE_PT_scene_model"] > res["draw_empty"]["QUAKE_PT_scene_model"]
    assert res["draw_experience"]["QUAKE_PT_experience"] > res["draw_empty"]["QUAKE_PT_experience"]  # impact list
    for op in ("intensity", "motion", "import", "load", "export_model_glb", "merge", "split", "fixed", "ghost",
               "write_back", "build", "jump", "export", "mixdown"):
        assert res[op] == ["FINISHED"], (op, res[op])
    import soundfile
    mix = soundfile.info(str(tmp_path / "export.glb.wav"))
    assert mix.samplerate == 48000 and mix.duration > 3.0
    assert res["last_class"] == "5+" and (tmp_path / "motion.npz").is_file()
    assert res["poll_merge_one"] is False                       # merge needs two objects
    assert res["objects_after"] == ["cabinet_a", "cabinet_b", "counter", "low_box", "ornament", "stack_0", "stack_1"]
    assert res["rb_friction"] == pytest.approx(0.8, abs=1e-6)   # material 0.64 -> Bullet sqrt
    from quake_addon.scene_model import load_scene_model
    model = load_scene_model(tmp_path / "scene")
    assert model.object_by_id("ornament").fixed and model.object_by_id("stack_0").mass == pytest.approx(9.5)
    assert model.object_by_id("stack_0").friction == pytest.approx(0.64, abs=1e-6)
    assert len(model.object_by_id("low_box").colliders) == 2      # the vase merged into it
    # the background build: the experience loaded as a scene with its sound strip and its impacts
    assert res["scene"] == "Experience exp" and res["sound_strips"] == 1 and res["impacts"] > 0
    assert res["frame"] == res["impact_frame"]
    assert (tmp_path / "exp" / "impacts.json").is_file() and (tmp_path / "export.glb").stat().st_size > 1000
    # one line each, no traceback
    assert "/nonexistent/record.csv" in res["bad_record"] and "Traceback" not in res["bad_record"]
    assert res["no_folder"].strip() == "Error: choose the experience folder first"
    # unregister leaves nothing behind
    assert res["left_types"] == [] and not res["scene_prop_left"] and not res["object_prop_left"]
    assert not res["menu_left"]


def test_stage_job_reports_progress_cancels_and_fails_in_one_line(tmp_path):
    from quake_addon.jobs import Job, progress_fraction, stage_argv
    assert progress_fraction("[3/12] reconstruction") == pytest.approx(0.25)
    assert progress_fraction("spot 2: 40% done") == pytest.approx(0.4) and progress_fraction("no numbers") is None
    assert stage_argv("reconstruct", inputs=["C"], out="S", extra=["--until", "frame"]) == \
        ["reconstruct", "C", "--out", "S", "--until", "frame"]
    assert stage_argv("render", inputs=["S", "R"], out="E", extra=["--render", "preview"]) == \
        ["build", "S", "--quake", "R", "--out", "E", "--render", "preview"]
    # a real stage that fails: its one-line error comes back
    job = Job([sys.executable, "-m", "quake_addon", "reconstruct", str(tmp_path / "missing"), "--out",
               str(tmp_path / "scene")], cwd=ROOT)
    assert job.wait(timeout_s=120) != 0 and "missing" in job.error_line() and "Traceback" not in job.error_line()
    # cancel: the child and its process group end
    slow = Job([sys.executable, "-c", "import time, sys\nfor k in range(100):\n print(f'[{k}/100] step', "
                                      "file=sys.stderr, flush=True); time.sleep(0.1)"])
    import time
    while slow.poll() and slow.fraction < 0.02:
        time.sleep(0.05)
    slow.cancel()
    assert slow.wait(timeout_s=30) != 0 and slow.cancelled and 0 < slow.fraction < 0.5


def test_extension_zip_works_in_a_stock_blender(tmp_path):
    """The linux-x64 zip (with its wheels) installs and enables in a fresh bpy where only what a stock Blender has
    imports, plus the wheels Blender installed from the zip; its operators run; disabling it leaves nothing."""
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "build_extension.py"), "--out", str(tmp_path / "ext"),
                        "--platforms", "linux-x64", "--offline"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (zip_path,) = [ln for ln in r.stdout.splitlines() if ln.endswith(".zip")]
    assert zip_path.endswith("quake_addon-0.1.0-linux_x64.zip")
    bf.build_room_model(tmp_path / "scene")
    user = tmp_path / "blender_user"
    cfg = {"record": str(bf.JMA_RECORD), "motion": str(tmp_path / "motion.npz"), "scene": str(tmp_path / "scene"),
           "installed": True, "zip": zip_path, "stock_only": True, "allow": [str(user)]}
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r2 = subprocess.run([sys.executable, str(DRIVER), "--", json.dumps(cfg)], capture_output=True, text=True,
                        timeout=600, cwd=tmp_path, env=dict(env, BLENDER_USER_RESOURCES=str(user)))
    lines = [ln for ln in r2.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, r2.stderr[-3000:]
    res = json.loads(lines[-1][len("RESULT "):])
    assert "crash" not in res, res.get("crash")
    assert res["module"] == "bl_ext.user_default.quake_addon"
    for op in ("intensity", "motion", "import", "load", "export_model_glb", "merge", "split", "fixed", "ghost",
               "write_back"):
        assert res[op] == ["FINISHED"], (op, res[op])
    # what the blocker refused is optional (the pipeline's open3d, trimesh's extras, scipy's Cython probe)
    assert set(res["blocked"]) <= {"open3d", "lxml", "networkx", "cython", "Cython", "rtree", "shapely"}, res["blocked"]
    assert res["no_folder"].strip() == "Error: choose the experience folder first"
    assert res["left_types"] == [] and not res["scene_prop_left"] and not res["menu_left"]
