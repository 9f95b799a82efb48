"""The experience: scripts/build.py end to end, split rendering, viewer placement, head shake.

bpy runs only in child processes (its state is process-global): the entry
script itself, as a user or a render farm would start it.  The viewer and
head-motion checks are pure numpy and run here.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import blender_fixtures as bf
from conftest import ROOT

from quake_addon.experience.viewer import BODY_RADIUS_M, HeadModel, footprint, head_motion, place_viewer
from quake_addon.geometry import distance_to_polygon

RECORD = str(bf.JMA_RECORD)
SCRIPT = str(ROOT / "scripts" / "build.py")
DURATION = 15.0


def build_args(scene: Path, out: Path, *extra: str) -> list[str]:
    return [str(scene), "--quake", RECORD, "--intensity", "6-", "--duration", f"{DURATION:g}", "--out", str(out),
            *extra]


def run(cmd: list[str], tmp: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp / "blender_user"))
    env.pop("QUAKE_DEBUG", None)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env)


def png_size(path: Path) -> tuple[int, int]:
    with open(path, "rb") as fh:
        head = fh.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


def pixels(path: Path) -> np.ndarray:
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("room") / "scene"
    bf.build_room_model(folder)
    return folder


@pytest.fixture(scope="module")
def built(room, tmp_path_factory):
    """python scripts/build.py ... --render preview --frames 1-4 --json (the full run)."""
    tmp = tmp_path_factory.mktemp("exp")
    out = tmp / "experience"
    r = run([sys.executable, SCRIPT, *build_args(room, out, "--render", "preview", "--frames", "1-4", "--json")], tmp)
    assert r.returncode == 0, f"stdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-5000:]}"
    return out, r


# --------------------------------------------------------------------------
# end to end
# --------------------------------------------------------------------------
@pytest.mark.bpy
def test_build_script_end_to_end(built):
    out, r = built
    payload = json.loads(r.stdout)            # exactly one JSON object on stdout (Blender's chatter on stderr)
    assert payload["out"] == str(out)
    for name in ("experience.blend", "experience.glb", "audio.wav", "summary.json", "motion.npz",
                 "trajectories.npz", "preview.mp4", "sound_library/library.json"):
        assert (out / name).is_file(), name
    assert not [p.name for p in out.rglob("*") if ".tmp" in p.name]

    summary = json.loads((out / "summary.json").read_text())
    # run_build's content is kept
    assert summary["quake"]["achieved_class"] == "6-" and summary["quake"]["scale_factor"] > 0
    assert summary["rest_max_displacement_mm"] < 1.0
    assert {o["id"] for o in summary["objects"]} >= {"cabinet", "ornament", "low_box"}
    assert all("toppled" in o for o in summary["objects"])
    # the experience's own additions
    assert isinstance(summary["impacts"], int) and summary["impacts"] > 0
    assert isinstance(summary["sounds_played"], int) and 0 < summary["sounds_played"] <= summary["impacts"]
    assert summary["sound_rule"] == "plausible"
    v = summary["viewer"]
    assert v["posture"] == "seated" and abs(v["position"][2] - 1.2) < 1e-9
    assert v["interocular_m"] == pytest.approx(0.064) and v["hfov_deg"] == pytest.approx(100.0)
    assert v["convergence_mode"] == "PARALLEL"
    assert 0 < max(v["head_offset_max_mm"]) < max(v["floor_displacement_max_mm"])
    assert summary["inputs_sha256"] and summary["render"]["reused_build"] is False

    # 4 stereo frames, side by side: width = 2 x eye width
    rnd = summary["render"]
    assert rnd["preset"] == "preview" and rnd["frames"] == 4 and rnd["range"] == [1, 4]
    frames = sorted((out / "frames" / "preview").glob("frame_*.png"))
    assert [f.name for f in frames] == [f"frame_{k:06d}.png" for k in range(1, 5)]
    for f in frames:
        assert png_size(f) == (2 * 480, 540)
    assert rnd["s_per_frame"] > 0 and rnd["frames_per_s"] > 0

    # audio: 48 kHz stereo, as long as the experience within one frame, nothing over -1 dBFS
    import soundfile as sf
    x, rate = sf.read(out / "audio.wav", dtype="float64", always_2d=True)
    exp = summary["experience"]
    assert rate == 48000 and x.shape[1] == 2
    assert abs(x.shape[0] / rate - exp["duration_s"]) <= 1.0 / exp["fps"] + 1e-9
    assert np.max(np.abs(x)) <= 10 ** (-1 / 20) + 1 / 32768
    assert np.max(np.abs(x)) > 0.01                     # not silent
    lead = int(exp["shake_start_s"] * rate)
    assert np.max(np.abs(x[: lead - 2400])) < np.max(np.abs(x)) * 0.05   # the lead-in is quiet

    # preview.mp4: H.264 video and AAC audio
    data = (out / "preview.mp4").read_bytes()
    assert b"avc1" in data and b"mp4a" in data
    assert rnd["video"]["frames"] == 4

    # glb: the camera with its head shake, OMI physics kept
    from quake_addon.blender.export_gltf import read_glb
    doc, _ = read_glb((out / "experience.glb").read_bytes())
    names = [n.get("name") for n in doc["nodes"]]
    cam = names.index("Viewer")
    assert "camera" in doc["nodes"][cam]
    (anim,) = doc["animations"]
    assert {"node": cam, "path": "translation"} in [c["target"] for c in anim["channels"]]
    assert "OMI_physics_body" in doc["extensionsUsed"] and "OMI_physics_shape" in doc["extensionsUsed"]
    assert doc["extras"]["viewer"]["posture"] == "seated"


@pytest.mark.bpy
def test_split_frames_identical(built, room, tmp_path):
    """--frames jobs from copies of a built folder (render only) and from a fresh rebuild give the same images."""
    out, _ = built
    copies = {}
    for tag in ("single", "a", "b"):
        copies[tag] = tmp_path / tag
        shutil.copytree(out, copies[tag])
    # one job renders 20-23 (in the shaking); two jobs split it, the second started as Blender would
    r = run([sys.executable, SCRIPT, *build_args(room, copies["single"], "--render", "preview", "--frames", "20-23")],
            tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    r = run([sys.executable, SCRIPT, *build_args(room, copies["a"], "--render", "preview", "--frames", "20-21")],
            tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    # python -c emulating `blender -b -P scripts/build.py -- ARGS`: Blender's own argv before the separator
    argv = ["blender", "-b", "--factory-startup", "-P", SCRIPT, "--",
            *build_args(room, copies["b"], "--render", "preview", "--frames", "22-23", "--json")]
    code = f"import runpy, sys; sys.argv = {argv!r}; runpy.run_path({SCRIPT!r}, run_name='__main__')"
    r = run([sys.executable, "-c", code], tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    payload = json.loads(r.stdout)
    assert payload["render"]["range"] == [22, 23] and payload["render"]["reused_build"] is True
    for tag in ("a", "b"):
        s = json.loads((copies[tag] / "summary.json").read_text())
        assert s["render"]["reused_build"] is True, tag     # nothing was simulated again

    # a fresh folder: full rebuild (simulation, sound, viewer) and render of 21-22
    fresh = tmp_path / "fresh"
    r = run([sys.executable, SCRIPT, *build_args(room, fresh, "--render", "preview", "--frames", "21-22")], tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    assert json.loads((fresh / "summary.json").read_text())["render"]["reused_build"] is False

    def frame(folder, k):
        return pixels(folder / "frames" / "preview" / f"frame_{k:06d}.png")

    for k in (20, 21):
        assert np.array_equal(frame(copies["single"], k), frame(copies["a"], k)), k
    for k in (22, 23):
        assert np.array_equal(frame(copies["single"], k), frame(copies["b"], k)), k
    for k in (21, 22):
        assert np.array_equal(frame(copies["single"], k), frame(fresh, k)), k
    # the frames compared do show motion (they would be trivially equal otherwise)
    assert not np.array_equal(frame(copies["single"], 20), frame(copies["single"], 23))
    assert not np.array_equal(frame(copies["single"], 20), frame(out, 1))


@pytest.mark.bpy
def test_build_script_errors(room, tmp_path):
    """Bad options: one line on stderr, exit 1 (2 for a malformed command line)."""
    r = run([sys.executable, SCRIPT, *build_args(room, tmp_path / "x", "--frames", "5-2")], tmp_path)
    assert r.returncode == 1 and "--frames" in r.stderr and "Traceback" not in r.stderr
    r = run([sys.executable, SCRIPT, str(room), "--out", str(tmp_path / "y")], tmp_path)
    assert r.returncode == 2 and "--quake" in r.stderr
    r = run([sys.executable, SCRIPT, *build_args(tmp_path / "nowhere", tmp_path / "z")], tmp_path)
    assert r.returncode == 1 and "scene.json" in r.stderr


def test_script_argv_separator():
    """Inside Blender everything before `--` is Blender's; as a script argv[1:] is the script's."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("build_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.script_argv(["blender", "-b", "-P", "scripts/build.py", "--", "S", "--out", "E"]) == ["S", "--out", "E"]
    assert mod.script_argv(["scripts/build.py", "S", "--out", "E"]) == ["S", "--out", "E"]


# --------------------------------------------------------------------------
# viewer placement (pure numpy)
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model(room):
    from quake_addon.scene_model import load_scene_model
    return load_scene_model(room)


def test_viewer_not_under_tall_cabinet_and_sees_most(model):
    pose = place_viewer(model)
    cab = next(o for o in model.objects if o.id == "cabinet")
    world = cab.world_points()
    top = float(world[:, 2].max() - model.room.z_min)
    d = float(distance_to_polygon(np.array([pose.position[:2]]), footprint(world))[0])
    assert d > top + BODY_RADIUS_M, (pose.position, d, top)      # out of the cabinet's topple reach
    assert "cabinet" not in pose.threats and pose.score > 0
    assert len(pose.visible) >= 0.75 * len(model.objects), pose.visible
    assert len(pose.in_view) >= 0.75 * len(model.objects), pose.in_view
    assert pose.position[2] == pytest.approx(model.room.z_min + 1.2)
    assert np.linalg.norm(pose.forward) == pytest.approx(1.0) and pose.forward[2] == 0.0
    # inside the room, clear of the walls
    w, dpt = bf.ROOM_W, bf.ROOM_D
    x, y = pose.position[:2]
    assert 0.3 <= x <= w - 0.3 and 0.3 <= y <= dpt - 0.3
    # deterministic; standing raises the eye
    again = place_viewer(model)
    assert again.to_dict() == pose.to_dict()
    standing = place_viewer(model, posture="standing")
    assert standing.position[2] == pytest.approx(model.room.z_min + 1.6)


def test_viewer_avoids_recorded_paths(model):
    """A trajectory passing through the chosen spot moves the viewer elsewhere, 0.5 m clear of it."""
    first = place_viewer(model)
    n_obj, T = len(model.objects), 50
    pos = np.zeros((T, n_obj, 3))
    quat = np.zeros((T, n_obj, 4))
    quat[..., 0] = 1.0
    for o, so in enumerate(model.objects):
        lo, hi = so.bounds()
        pos[:, o] = (lo + hi) / 2
    # the vase flies through the viewer's head
    k = [so.id for so in model.objects].index("vase")
    start, end = pos[0, k].copy(), np.array(first.position)
    pos[:, k] = start + np.linspace(0, 1, T)[:, None] * (end - start)
    half = np.array([0.05, 0.05, 0.09])
    traj = {"positions": pos, "quaternions": quat, "bounds_min": np.tile(-half, (n_obj, 1)),
            "bounds_max": np.tile(half, (n_obj, 1))}
    moved = place_viewer(model, traj)
    assert moved.position != first.position
    assert moved.min_trajectory_distance_m >= 0.5 and moved.fallback is None


# --------------------------------------------------------------------------
# head motion (pure numpy)
# --------------------------------------------------------------------------
def test_head_motion_zero_bounded_lagging():
    rate = 60.0
    assert np.array_equal(head_motion(np.zeros((300, 3)), rate), np.zeros((300, 3)))
    t = np.arange(0, 20, 1 / rate)
    ramp = np.minimum(t / 3, 1.0)
    for f in (0.5, 1.0, 1.75, 3.0, 4.5, 8.0):
        d = np.zeros((len(t), 3))
        d[:, 0] = 0.05 * np.sin(2 * np.pi * f * t) * ramp
        d[:, 2] = 0.02 * np.sin(2 * np.pi * f * t) * ramp
        z = head_motion(d, rate)
        assert np.all(np.isfinite(z))
        # relative motion of a zeta 0.4 oscillator never exceeds 1/(2 zeta sqrt(1 - zeta^2)) = 1.36x
        assert np.max(np.abs(z[:, 0])) <= 1.5 * 0.05 and np.max(np.abs(z[:, 2])) <= 1.5 * 0.02, f
    # the head (floor + relative offset) lags the floor
    d = np.zeros((len(t), 3))
    d[:, 0] = 0.05 * np.sin(2 * np.pi * 1.0 * t) * ramp
    head = d + head_motion(d, rate)
    a, b = d[600:, 0], head[600:, 0]
    lags = np.arange(-20, 21)
    cc = [np.dot(a[20:-20], np.roll(b, -lag)[20:-20]) for lag in lags]
    assert lags[int(np.argmax(cc))] > 0
    # a step of the floor: the head catches up and the offset decays to zero
    step = np.zeros((int(10 * rate), 3))
    step[int(rate):, 1] = 0.1
    z = head_motion(step, rate)
    assert z[int(rate) + 1, 1] < -0.05 and abs(z[-1, 1]) < 1e-4
    # resonance where the model says (bilinear pre-warped at f_n)
    from scipy import signal
    from quake_addon.experience.viewer import relative_filter
    hm = HeadModel()
    b_, a_ = relative_filter(hm.horizontal_hz, hm.horizontal_zeta, rate)
    _, h = signal.freqz(b_, a_, worN=[hm.horizontal_hz], fs=rate)
    assert abs(h[0]) == pytest.approx(1 / (2 * hm.horizontal_zeta), rel=1e-6)


def test_head_motion_real_record():
    """On the real record the offsets stay below the floor's displacement and end near rest."""
    from quake_addon.seismic.motion import MotionParameters, make_motion
    from quake_addon.seismic.readers import load_record
    m = make_motion(load_record([bf.JMA_RECORD]), MotionParameters(intensity="6-", window_s=20.0, rate_hz=60.0))
    z = head_motion(m.displacement, m.rate_hz)
    assert 0.001 < np.max(np.abs(z)) < np.max(np.abs(m.displacement))
    assert np.max(np.abs(z[-30:])) < 0.1 * np.max(np.abs(z))
    assert not math.isnan(float(z.sum()))
