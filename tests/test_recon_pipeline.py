"""`quake reconstruct`: truth-blind, staged and cached, atomic; the scene it writes loads and builds.

Input: a small preprocessed session of the tiny room with three spots (recon_fixtures).  Ground
truth is read only through quake_addon.recon.evaluation, to measure the result.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT
from quake_addon.recon import evaluation
from quake_addon.recon.inputs import ReconError
from quake_addon.recon.pipeline import ReconParams, reconstruct
from quake_addon.recon.stability_linking import link_patches
from quake_addon.scene_model import load_scene_model, read_mesh, read_mesh_data
from recon_fixtures import recon_clouds
from session_fixtures import session_cache_root

TRUTH_NAMES = ("pose_truth", "world_from_base", "cloud_world", "room.json", "labels.npz")


@pytest.fixture(scope="module")
def tiny3(request):
    return recon_clouds(session_cache_root(request))


TRUTH_KEYS = ("pose_truth", "world_from_base", "truth")


def _drop_truth(d):
    """The JSON value without the keys that hold (or time) the truth, at any depth."""
    if isinstance(d, dict):
        return {k: _drop_truth(v) for k, v in d.items() if k not in TRUTH_KEYS}
    if isinstance(d, list):
        return [_drop_truth(v) for v in d if v != "cloud_world.ply"]
    return d


def strip_truth(clouds: Path, dst: Path) -> Path:
    """A copy of a preprocessing output with everything only the emulator knows removed."""
    shutil.copytree(clouds, dst)
    for spot in sorted(p for p in dst.iterdir() if p.is_dir()):
        (spot / "cloud_world.ply").unlink(missing_ok=True)
        for name in ("spot.json", "metrics.json"):
            (spot / name).write_text(json.dumps(_drop_truth(json.loads((spot / name).read_text()))))
        with np.load(spot / "range_grid.npz") as z:
            arrays = {k: z[k] for k in z.files if k != "world_from_base"}
        np.savez(spot / "range_grid.npz", **arrays)
    summary = dst / "summary.json"
    summary.unlink(missing_ok=True)
    return dst


@pytest.fixture(scope="module")
def recon(tiny3, tmp_path_factory):
    out = tmp_path_factory.mktemp("recon") / "scene"
    summary = reconstruct([tiny3[1]], out, progress=None)
    return out, summary


def _no_timings(d):
    if isinstance(d, dict):
        return {k: _no_timings(v) for k, v in d.items() if "seconds" not in k}
    if isinstance(d, list):
        return [_no_timings(v) for v in d]
    return d


def _comparable(scene_json: Path) -> dict:
    d = json.loads(scene_json.read_text())
    d["provenance"].pop("created_at")
    for st in d["provenance"]["stages"]:
        st["inputs"] = [i.split(":")[0] for i in st["inputs"]]          # scan names, not paths
    # file names carry hashes of their inputs: the paths' folder parts differ, not the contents
    d["room"]["shell_mesh"] = d["room"]["shell_mesh"].split("_")[0]
    d["room"]["shell_texture"] = d["room"]["shell_texture"].split("_")[0]
    for o in d["objects"]:
        o["mesh"], o["texture"] = Path(o["mesh"]).name, Path(o["texture"]).name
    return _no_timings(d)


def test_reconstruction_is_truth_blind(tiny3, recon, tmp_path):
    blind = strip_truth(tiny3[1], tmp_path / "clouds")
    for p in blind.rglob("*"):
        if p.suffix == ".json":
            text = p.read_text()
            assert not any(n in text for n in ("pose_truth", "world_from_base", '"truth"')), p
    assert not list(blind.rglob("cloud_world.ply"))
    out = tmp_path / "scene"
    reconstruct([blind], out, progress=None)
    a = json.loads((recon[0] / "recon" / "align.json").read_text())["result"]
    b = json.loads((out / "recon" / "align.json").read_text())["result"]
    assert np.allclose(a["poses"], b["poses"], atol=1e-9)
    _assert_same(_comparable(recon[0] / "scene.json"), _comparable(out / "scene.json"))


def _assert_same(a, b, path="scene"):
    """Equal JSON, numbers to 1e-6 (open3d's threaded ICP sums in thread order: the last bits vary)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{path}[{k}]")
    elif isinstance(a, float):
        assert b == pytest.approx(a, rel=1e-6, abs=1e-6), path
    else:
        assert a == b, path


def test_the_pipeline_source_never_names_the_truth():
    """Outside evaluation.py the reconstruction package does not even mention the emulator's truth."""
    for py in (ROOT / "quake_addon" / "recon").glob("*.py"):
        if py.name.startswith(("evaluat", "metrics", "bench")):
            continue
        text = py.read_text()
        for name in TRUTH_NAMES + ('"truth"', "/truth"):
            assert name not in text, f"{py.name} mentions {name}"
        assert not re.search(r"(from\s+\.+\s*import\s+evaluation|from\s+\S*evaluation\s+import|import\s+\S*evaluation)",
                             text), f"{py.name} imports the evaluation"


def test_scene_model_is_valid_and_close_to_the_truth(tiny3, recon):
    out, summary = recon
    model = load_scene_model(out)
    assert len(model.room.frame) == 4
    assert {s.id for s in model.scan_spots} == {"spot_00", "spot_01", "spot_02"}
    v, f = read_mesh(out, model.room.shell_mesh)
    assert len(f) == 4 * 2 + 2 * 2                               # four walls, floor and ceiling
    mesh = read_mesh_data(out, model.room.shell_mesh)
    assert mesh.uv is not None and mesh.uv.min() >= 0.0 and mesh.uv.max() <= 1.0
    assert len(model.room.colliders) == 6
    # measured against the truth (evaluation only)
    err = evaluation.scene_errors(model, tiny3[1], tiny3[0] / "room.json")
    assert err["poses"]["max_position_m"] < 0.01
    assert err["frame"]["max_corner_error_m"] < 0.03
    assert abs(err["frame"]["height_error_m"]) < 0.01
    assert err["frame"]["iou"] > 0.98
    assert err["lights"]["precision"] == 1.0 and err["lights"]["recall"] == 1.0
    # the desk, the vase on it and the box: found, none fused or split (3-D box IoU >= 0.25)
    objects = evaluation.scene_errors(model, tiny3[1], tiny3[0] / "room.json", out)["objects"]
    assert objects["iou0.25"]["precision"] == 1.0 and objects["iou0.25"]["recall"] == 1.0
    assert {t for _, t, _ in objects["iou0.25"]["matches"]} == {"desk_1", "vase_1", "box_1"}
    assert not objects["fused"] and not objects["split"]
    vase = next(o for o, t, _ in objects["iou0.25"]["matches"] if t == "vase_1")
    desk = next(o for o, t, _ in objects["iou0.25"]["matches"] if t == "desk_1")
    assert model.object_by_id(vase).extras["reconstruction"]["support"] == desk
    for o in model.objects:
        assert (out / o.mesh).exists() and (out / o.texture).exists() and o.effective_mass > 0
    # the meshes open in trimesh and open3d as they are (Blender: test_quake_build_runs_...)
    import open3d as o3d
    import trimesh
    for rel in [model.room.shell_mesh] + [o.mesh for o in model.objects]:
        assert len(trimesh.load(out / rel, force="mesh").faces) > 0, rel
        assert len(o3d.io.read_triangle_mesh(str(out / rel)).triangles) > 0, rel
    light = model.lights[0]
    assert light.type == "point" and 2.3 < light.position[2] < 2.4     # a few cm below the ceiling
    # provenance: each stage with its parameters and metrics
    names = [s.name for s in model.provenance.stages]
    assert names == ["alignment", "room_frame", "ceiling_lights", "shell_texture", "patch_extraction",
                     "stability_linking", "object_models"]
    assert model.room.shell_texture and (out / model.room.shell_texture).stat().st_size > 10_000
    assert model.provenance.stages[0].parameters["similarity"]["k_rot"] == 60
    for p in ("similarity.png", "pose_tree.png", "merged_cloud.png", "room_frame.png", "lights.png", "shell.png"):
        assert (out / "plots" / p).stat().st_size > 10_000, p
    assert (out / "recon" / "merged_cloud.ply").exists()


def test_stages_are_cached_and_redone_only_when_their_inputs_change(tiny3, recon, tmp_path):
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    again = reconstruct([tiny3[1]], out, progress=None)
    assert all(st["reused"] for st in again["stages"].values())
    params = ReconParams(lights=dataclasses.replace(ReconParams().lights, threshold_fraction=0.5))
    changed = reconstruct([tiny3[1]], out, params=params, progress=None)
    assert changed["stages"]["align"]["reused"] and changed["stages"]["frame"]["reused"]
    assert not changed["stages"]["lights"]["reused"]
    forced = reconstruct([tiny3[1]], out, force=True, progress=None)
    assert not any(st["reused"] for st in forced["stages"].values())


def test_lights_and_shell_made_in_a_second_process_are_the_serial_ones(tiny3, recon, tmp_path):
    for stage in ("lights", "shell"):                                  # beside the objects stage
        assert recon[1]["stages"][stage]["in_second_process"], stage
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    for stage in ("lights", "shell"):
        (out / "recon" / f"{stage}.json").unlink()
    serial = reconstruct([tiny3[1]], out, until="shell", progress=None)    # no objects: here, serially
    for stage in ("lights", "shell"):
        st = serial["stages"][stage]
        assert not st["reused"] and not st["in_second_process"], stage
    assert list(serial["stages"]) == ["align", "frame", "lights", "shell"]
    a = json.loads((recon[0] / "scene.json").read_text())
    b = json.loads((out / "scene.json").read_text())
    for key in ("shell_mesh", "shell_texture"):
        assert a["room"][key] == b["room"][key] and (recon[0] / a["room"][key]).read_bytes() == \
            (out / b["room"][key]).read_bytes()
    assert a["lights"] == b["lights"] and len(a["lights"]) > 0
    def timeless(x):                                   # the same detection, timed apart
        if isinstance(x, dict):
            return {k: timeless(v) for k, v in x.items() if k != "seconds"}
        return [timeless(v) for v in x] if isinstance(x, list) else x
    assert timeless(json.loads((out / "recon" / "lights.json").read_text())) == \
        timeless(json.loads((recon[0] / "recon" / "lights.json").read_text()))


def test_patches_made_in_worker_processes_are_the_serial_ones(tiny3, recon):
    import quake_addon.recon.pipeline as pipeline
    from quake_addon.recon.inputs import load_scan_inputs
    from quake_addon.recon.room_frame import RoomFrame
    from quake_addon.recon.scan_alignment import AlignmentResult
    align = AlignmentResult.from_dict(json.loads((recon[0] / "recon" / "align.json").read_text())["result"])
    frame = RoomFrame.from_dict(json.loads((recon[0] / "recon" / "frame.json").read_text())["result"])
    scans = load_scan_inputs([tiny3[1]])
    poses = [frame.room_from_aligned @ W for W in align.poses]
    assert pipeline._use_second_process(ReconParams(), len(scans))       # the worker path is taken
    lines = []
    workers = pipeline._Workers(lines.append)
    try:
        apart = pipeline._scan_patches_of(scans, poses, frame, ReconParams(), lines.append, workers)
        here = pipeline._scan_patches_of(scans, poses, frame, ReconParams(), lambda _: None)
        assert not any("failed" in line for line in lines) and len(lines) == len(scans)
        assert [len(a) for a in apart] == [len(h) for h in here] and sum(map(len, here)) > 0
        for a, h in zip((p for f in apart for p in f), (p for f in here for p in f)):
            assert a.key == h.key and a.small == h.small and a.apart == h.apart
            assert np.array_equal(a.points, h.points) and np.array_equal(a.normals, h.normals)
            assert np.array_equal(a.colours, h.colours) and np.array_equal(a.blind, h.blind)
            for x, y in ((a.surfaces, h.surfaces), (a.unseen_tops, h.unseen_tops)):
                assert [s.height for s in x] == [s.height for s in y]
                assert all(np.array_equal(s.polygon, t.polygon) for s, t in zip(x, y))
        # the same workers then make the objects' models: the ones made here, in threads
        frame_xy, height = frame.polygon, frame.height
        objects = link_patches([p for f in here for p in f], frame_xy, height, ReconParams().linking).objects
        assert len(objects) > 1
        lines.clear()
        there = pipeline._object_models(objects, ReconParams(), lines.append, workers)
        assert workers.pool is not None and not any("failed" in line for line in lines)
    finally:
        workers.close()
    local = pipeline._object_models(objects, ReconParams(), lambda _: None)
    assert sorted(there) == sorted(local) == sorted(o.id for o in objects)
    for oid, m in there.items():
        n = local[oid]
        for name in ("vertices", "faces", "uv", "texture", "closed_vertices"):
            assert np.array_equal(getattr(m, name), getattr(n, name)), (oid, name)
        assert m.mass == n.mass and m.colliders["aabb_union"] == n.colliders["aabb_union"]


def test_workers_run_the_meanwhile_here_and_pass_its_error_on():
    import quake_addon.recon.pipeline as pipeline
    got, calls = {}, []
    workers = pipeline._Workers(lambda _: None)
    try:
        workers.run("powers", pow, [(2, 3), (3, 2)], got.__setitem__, meanwhile=lambda: calls.append("plots"))
        assert got == {0: 8, 1: 9} and calls == ["plots"]

        def full_disk():
            raise OSError("No space left on device")
        with pytest.raises(OSError, match="No space left"):      # not taken for the workers failing
            workers.run("powers", pow, [(2, 2)], got.__setitem__, meanwhile=full_disk)
        assert workers.pool is None                               # stopped, not left running
        calls.clear()
        workers.run("powers", pow, [(5, 2)], got.__setitem__, meanwhile=lambda: calls.append("plots"))
        assert calls == ["plots"] and got[0] == 8                 # no workers: the meanwhile still runs
    finally:
        workers.close()


def test_a_second_process_that_breaks_leaves_the_shell_to_this_one(tiny3, recon, tmp_path, monkeypatch):
    import concurrent.futures
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool

    class Broken:                                   # as a pool whose process cannot start
        def __init__(self, *args, **kwargs):
            pass

        def submit(self, *args, **kwargs):
            f = Future()
            f.set_exception(BrokenProcessPool("no process"))
            return f

        def shutdown(self, **kwargs):
            pass

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", Broken)
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    (out / "recon" / "shell.json").unlink()
    lines = []
    res = reconstruct([tiny3[1]], out, progress=lines.append)
    assert not res["stages"]["shell"]["in_second_process"] and not res["stages"]["shell"]["reused"]
    assert res["stages"]["lights"]["reused"]            # only what is not cached is made again
    assert any("second process failed" in line for line in lines)
    a = json.loads((recon[0] / "scene.json").read_text())["room"]["shell_texture"]
    assert (recon[0] / a).read_bytes() == (out / a).read_bytes()


def test_a_script_without_a_main_guard_does_not_hang(tiny3, recon, tmp_path):
    # the workers import the script again; their reconstruct() of the same folder used to wait
    # for the lock the parent holds while the parent waited for them
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    (out / "recon" / "objects.json").unlink()           # the patches and models: worker jobs
    script = tmp_path / "unguarded.py"
    script.write_text(f"import sys\nsys.path.insert(0, {str(ROOT)!r})\n"
                      "from quake_addon.recon.pipeline import reconstruct\n"
                      f"reconstruct([{str(tiny3[1])!r}], {str(out)!r})\n")
    try:
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        pytest.fail("a reconstruction called outside `if __name__ == '__main__':` hangs")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "worker processes failed" in run.stderr and "if __name__" in run.stderr
    assert _comparable(out / "scene.json")["objects"] == _comparable(recon[0] / "scene.json")["objects"]


def test_an_error_in_the_objects_stage_stops_the_second_process(tiny3, recon, tmp_path, monkeypatch):
    import multiprocessing

    import quake_addon.recon.pipeline as pipeline

    def broken(*args, **kwargs):
        raise ReconError("objects: a broken patch")

    # linking fails: the patches are made (in worker processes), the lights and shell have started
    monkeypatch.setattr(pipeline, "link_patches", broken)
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    for stage in ("lights", "shell", "objects"):
        (out / "recon" / f"{stage}.json").unlink()
    lines = []
    with pytest.raises(ReconError, match="broken patch"):
        reconstruct([tiny3[1]], out, progress=lines.append)
    assert any("in a second process" in line for line in lines)
    assert sum(line.startswith("patches: ") for line in lines) == 3
    assert not multiprocessing.active_children()            # not left running to the end of its work
    assert not (out / "recon" / "shell.json").exists()


def test_until_align_writes_no_scene(tiny3, tmp_path):
    out = tmp_path / "scene"
    s = reconstruct([tiny3[1]], out, until="align", progress=None)
    assert "scene" not in s and not (out / "scene.json").exists()
    assert (out / "recon" / "align.json").exists() and (out / "plots" / "pose_tree.png").exists()


def test_an_interrupted_run_leaves_the_previous_scene_whole(tiny3, recon, tmp_path, monkeypatch):
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    before = (out / "scene.json").read_bytes()
    import quake_addon.recon.pipeline as pipeline

    def boom(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(pipeline, "save_scene_model", boom)
    params = ReconParams(room_friction=0.7)                      # a different scene would be written
    with pytest.raises(KeyboardInterrupt):
        reconstruct([tiny3[1]], out, params=params, force=True, progress=None)
    assert (out / "scene.json").read_bytes() == before
    model = load_scene_model(out)                                # and every file it names is there
    read_mesh(out, model.room.shell_mesh)


def test_cli_reconstruct_json_and_errors(tiny3, recon, tmp_path):
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    r = subprocess.run([sys.executable, "-m", "quake_addon", "reconstruct", str(tiny3[1]), "--out", str(out), "--json"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    payload = json.loads(r.stdout)
    assert payload["scene"].endswith("scene.json") and payload["stages"]["lights"]["reused"]
    bad = subprocess.run([sys.executable, "-m", "quake_addon", "reconstruct", str(tmp_path / "nowhere"),
                          "--out", str(tmp_path / "x")], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 1 and "nowhere" in bad.stderr and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.bpy
def test_quake_build_runs_on_the_reconstructed_scene(recon, tmp_path):
    import blender_fixtures as bf
    exp = tmp_path / "experience"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "build.py"), str(recon[0]), "--quake",
                        str(bf.JMA_RECORD), "--intensity", "5-", "--duration", "3", "--render", "none",
                        "--out", str(exp), "--json"], capture_output=True, text=True, cwd=ROOT, timeout=600,
                       env=dict(__import__("os").environ, BLENDER_USER_RESOURCES=str(tmp_path / "bu")))
    assert r.returncode == 0, r.stderr[-4000:]
    summary = json.loads((exp / "summary.json").read_text())
    assert len(summary["objects"]) == 3
    assert summary["rest_ok"] and summary["rest_max_displacement_mm"] < 1.0     # every object rests
    assert (exp / "experience.glb").stat().st_size > 1000


def test_a_scan_pose_fixed_by_hand_reruns_the_stages_after_the_alignment(tiny3, recon, tmp_path):
    """Move one scan 8 cm and 3° in the room frame (what the add-on's Fix Scan Pose stores): the alignment is
    reused, the frame and what follows are redone, and the scan sits where it was put relative to the others."""
    from quake_addon.geometry import quat_to_matrix, rot_z
    from quake_addon.recon.pose_overrides import clear_pose_overrides, set_pose_override
    from quake_addon.scene_model import load_scene_model
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    before = load_scene_model(out)
    spots = {s.id: s.pose.matrix() for s in before.scan_spots}
    moved_id, ref_id = sorted(spots)[1], sorted(spots)[0]
    target = spots[moved_id].copy()
    target[:3, :3] = rot_z(np.radians(3.0)) @ target[:3, :3]
    target[:3, 3] += [0.08, -0.05, 0.0]
    set_pose_override(out, moved_id, target)
    again = reconstruct([tiny3[1]], out, until="frame", progress=None)
    assert again["stages"]["align"]["reused"] and again["stages"]["align"]["fixed_by_hand"] == [moved_id]
    assert not again["stages"]["frame"]["reused"]
    after = {s.id: s.pose.matrix() for s in load_scene_model(out).scan_spots}
    # relative to the reference scan, the moved one is exactly where the artist put it
    want = np.linalg.inv(spots[ref_id]) @ target
    got = np.linalg.inv(after[ref_id]) @ after[moved_id]
    assert np.allclose(got, want, atol=1e-6)
    assert clear_pose_overrides(out)
    back = reconstruct([tiny3[1]], out, until="frame", progress=None)
    assert "fixed_by_hand" not in back["stages"]["align"] and back["stages"]["frame"]["reused"] is False
    with pytest.raises(Exception, match="not in the reconstruction"):
        set_pose_override(out, "no_such_scan", target)
        reconstruct([tiny3[1]], out, until="frame", progress=None)


def _drive_blender(code: str, tmp_path) -> dict:
    """Run ``code`` (a script that prints ``RESULT <json>``) in a fresh bpy process; its result."""
    import os
    (tmp_path / "drive.py").write_text(code)
    r = subprocess.run([sys.executable, str(tmp_path / "drive.py")], capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "bu")), cwd=tmp_path)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, r.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT "):])


@pytest.mark.bpy
def test_addon_imports_the_scans_and_fixes_a_pose(tiny3, recon, tmp_path):
    """In Blender: Import Scans puts each spot's cloud at its pose; moving one and Fix Scan Pose re-runs the
    reconstruction (a background job, here blocking) with the scan where it was put."""
    import textwrap
    from quake_addon.scene_model import load_scene_model
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    spots = {s.id: s.pose for s in load_scene_model(out).scan_spots}
    moved = sorted(spots)[1]
    code = textwrap.dedent(f"""
        import json, bpy, quake_addon
        quake_addon.register()
        s = bpy.context.scene.quake
        s.clouds_path, s.scene_path, s.recon_until = {str(tiny3[1])!r}, {str(out)!r}, "frame"
        r1 = list(bpy.ops.quake.import_scans())
        obs = {{o["quake_id"]: o for o in bpy.data.objects if o.get("quake_role") == "scan_spot"}}
        placed = {{k: list(o.location) for k, o in obs.items()}}
        points = {{k: len(o.data.vertices) for k, o in obs.items()}}
        bpy.ops.object.select_all(action="DESELECT")
        ob = obs[{moved!r}]
        ob.select_set(True)
        ob.location.x += 0.05
        bpy.context.view_layer.update()
        r2 = list(bpy.ops.quake.fix_scan_pose(rerun=True))
        print("RESULT " + json.dumps(dict(r1=r1, r2=r2, placed=placed, points=points, status=s.job_status)))
    """)
    res = _drive_blender(code, tmp_path)
    assert res["r1"] == ["FINISHED"] and res["r2"] == ["FINISHED"], res
    assert set(res["placed"]) == set(spots) and all(n > 1000 for n in res["points"].values())
    for k, loc in res["placed"].items():
        assert np.allclose(loc, spots[k].location, atol=1e-5)
    after = {s.id: s.pose for s in load_scene_model(out).scan_spots}
    ref = sorted(spots)[0]
    d_before = np.asarray(spots[moved].location) - np.asarray(spots[ref].location)
    d_after = np.asarray(after[moved].location) - np.asarray(after[ref].location)
    # the room frame is refitted, so compare the scan's offset from the reference scan (rotated with the frame)
    assert np.linalg.norm(d_after) == pytest.approx(np.linalg.norm(d_before + [0.05, 0, 0]), abs=2e-3)
    assert res["status"].startswith("done")


def test_retexture_rebakes_an_object_from_the_merged_cloud(recon, tmp_path):
    """quake retexture: new mesh and texture files named in scene.json, the colours the original texture has."""
    from PIL import Image
    from quake_addon.scene_model import load_scene_model
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    before = load_scene_model(out)
    so = max(before.objects, key=lambda o: o.collider_volume())
    r = subprocess.run([sys.executable, "-m", "quake_addon", "retexture", str(out), "--object", so.id, "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    after = load_scene_model(out).object_by_id(so.id)
    assert after.texture == res["texture"] != so.texture and after.mesh == res["mesh"] and res["points"] > 500
    assert (out / so.texture).is_file()                                  # the old texture is kept
    old_px = np.asarray(Image.open(out / so.texture).convert("RGB"), float).reshape(-1, 3).mean(axis=0)
    new_px = np.asarray(Image.open(out / after.texture).convert("RGB"), float).reshape(-1, 3).mean(axis=0)
    assert np.abs(old_px - new_px).max() < 25                            # same object, same colours
    bad = subprocess.run([sys.executable, "-m", "quake_addon", "retexture", str(out), "--object", "ghost"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "no object 'ghost'" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.bpy
def test_addon_rebakes_the_active_objects_texture(recon, tmp_path):
    """In Blender: load the reconstruction, Re-bake Texture on one object (its mesh as Blender has it) runs
    `quake retexture` as a job and reloads the scene with the new texture."""
    import textwrap
    from quake_addon.scene_model import load_scene_model
    out = tmp_path / "scene"
    shutil.copytree(recon[0], out)
    first = load_scene_model(out).objects[0]
    code = textwrap.dedent(f"""
        import json, bpy, quake_addon
        quake_addon.register()
        s = bpy.context.scene.quake
        s.scene_path = {str(out)!r}
        r1 = list(bpy.ops.quake.load_scene_model())
        ob = [o for o in bpy.data.objects if o.get("quake_role") == "object" and o["quake_id"] == {first.id!r}][0]
        bpy.ops.object.select_all(action="DESELECT")
        ob.select_set(True)
        bpy.context.view_layer.objects.active = ob
        r2 = list(bpy.ops.quake.retexture_object())
        print("RESULT " + json.dumps(dict(r1=r1, r2=r2, status=s.job_status)))
    """)
    res = _drive_blender(code, tmp_path)
    assert res["r1"] == ["FINISHED"] and res["r2"] == ["FINISHED"] and res["status"].startswith("done"), res
    after = load_scene_model(out).object_by_id(first.id)
    assert after.texture != first.texture and "_rebaked_" in after.texture and after.extras["rebaked"]["points"] > 100
