"""The portable experience: both glb files in three.js (node), Rapier's live replay, the web player in Chromium.

One experience of the standard test room (a point light and an area panel,
boxes, a stack, a cabinet, a vase; 12 s at 6-) is built once by ``quake
build``; the checks read it the way engines and browsers do.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import blender_fixtures as bf
from conftest import ROOT, validator_dir

pytestmark = pytest.mark.xdist_group("player")

DURATION_S = 12.0


@pytest.fixture(scope="module")
def experience(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("player")
    scene = tmp / "scene"
    bf.build_room_model(scene)
    out = tmp / "experience"
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp / "blender_user"))
    r = subprocess.run([sys.executable, "-m", "quake_addon", "build", str(scene), "--quake", str(bf.JMA_RECORD),
                        "--intensity", "6-", "--duration", f"{DURATION_S:g}", "--render", "none", "--out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.mark.bpy
def test_both_glb_files_validate(experience):
    from quake_addon.gltf.validator import validate_glb
    vdir = validator_dir()
    for name in ("experience.glb", "experience_live.glb"):
        report = validate_glb(experience / name, vdir)
        assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    assert (experience / "audio.mp3").stat().st_size < (experience / "audio.wav").stat().st_size / 5


@pytest.mark.bpy
def test_threejs_loader_reads_lights_tracks_physics_and_audio(experience):
    r = subprocess.run(["node", str(ROOT / "player" / "check_gltf_node.mjs"), str(experience)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    report = json.loads(r.stdout)
    assert r.returncode == 0, report["failures"]
    baked, live = report["baked"], report["live"]
    # the area panel is a spot light now (it was an empty node), the point light stays a point light
    assert baked["spot"] == 1 and baked["point"] == 1
    assert baked["bodies"] == {"kinematic": 7, "static": 2} and baked["room"] == "static"   # + the fixed counter
    # live: the room and the fixed counter (bolted to the building) move with the ground
    assert live["bodies"] == {"dynamic": 7, "kinematic": 2} and live["room"] == "kinematic"
    assert live["tracks"] == 3 and baked["tracks"] > 5                # live: room, counter, camera
    assert baked["duration_s"] == pytest.approx(live["duration_s"], abs=0.02)


@pytest.mark.bpy
def test_live_replay_in_rapier_agrees_with_the_bake(experience, tmp_path):
    from quake_addon.experience.live import compare_with_bake, run_live_simulation
    live = run_live_simulation(experience / "experience_live.glb", tmp_path / "live.json")
    with np.load(experience / "trajectories.npz") as z:
        traj = {k: z[k] for k in z.files}
    cmp = compare_with_bake(traj, live)
    assert cmp["dynamic"] == 7
    assert cmp["agreement"] >= 0.6, cmp["objects"]
    # the heavy low box neither topples nor falls in either
    low = next(o for o in cmp["objects"] if o["id"] == "low_box")
    assert not (low["baked_toppled"] or low["live_toppled"] or low["baked_fell"] or low["live_fell"])
    stats = live["step_stats_ms"]
    assert stats["steps"] == pytest.approx(round(live["times"][-1] * 120), abs=2) and stats["mean"] > 0


def _screenshot_stats(png: bytes) -> tuple[float, int]:
    import io
    from PIL import Image
    px = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), float)
    return float(px.std()), len(np.unique(px.reshape(-1, 3)[::7], axis=0))


@pytest.mark.bpy
def test_player_plays_baked_and_live_in_chromium(experience):
    from playwright.sync_api import sync_playwright
    from quake_addon.hazard.browser import chromium_path
    from quake_addon.player import player_url, serve_in_thread
    server = serve_in_thread(experience, port=0)
    problems = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium_path(), headless=True,
                                         args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                               "--autoplay-policy=no-user-gesture-required"])
            for mode in ("baked", "live"):
                page = browser.new_page(viewport={"width": 640, "height": 360})
                page.on("console", lambda m: problems.append(f"{mode} console {m.type}: {m.text}")
                        if m.type in ("error", "warning") else None)
                page.on("pageerror", lambda e: problems.append(f"{mode} page error: {e}"))
                page.on("response", lambda r: problems.append(f"{mode} HTTP {r.status} {r.url}")
                        if r.status >= 400 else None)
                page.goto(player_url(server, mode))
                page.wait_for_function("window.quakePlayer.ready || window.quakePlayer.errors.length > 0",
                                       timeout=90000)
                page.wait_for_function("window.quakePlayer.frames > 2", timeout=30000)
                std, colours = _screenshot_stats(page.locator("canvas").screenshot())   # the 3-D view only
                assert std > 10 and colours > 50, f"{mode}: first frame looks blank (std {std:.1f}, {colours} colours)"
                page.click("#play")
                t0 = time.time()
                page.wait_for_function("window.quakePlayer.animTime >= 10 || window.quakePlayer.finished",
                                       timeout=40000)
                state = page.evaluate("window.quakePlayer")
                wall = time.time() - t0
                assert state["errors"] == [], state["errors"]
                assert state["clock"] == "audio" and state["audioSource"] == "audio.mp3"
                # the sound the glTF names is the experience's length (the picture is slaved to its clock)
                assert abs(state["audioDuration"] - state["duration"]) < 0.1, (state["audioDuration"], state["duration"])
                # picture follows the sound: within one frame over 10 s, and in real time
                assert state["syncMaxS"] < 1.0 / state["fps"], state["syncMaxS"]
                assert state["animTime"] >= 10 and wall < 16, (state["animTime"], wall)
                if mode == "live":
                    assert state["steps"] > 120 and state["stepMs"]["n"] == state["steps"]
                    assert 0 < state["stepMs"]["mean"] < 50
                page.close()
            browser.close()
    finally:
        server.shutdown()
    assert problems == [], problems


def test_serve_refuses_a_folder_without_an_experience(tmp_path):
    r = subprocess.run([sys.executable, "-m", "quake_addon", "serve", str(tmp_path)], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 1 and "no experience.glb" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
