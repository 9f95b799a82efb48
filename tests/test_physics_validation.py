"""The runtime's physics against theory: friction as the pair rule says, rigid-block rocking as
Housner's equation says (issue: furniture behaviour people can trust).

- Friction: a block on a tilted floor slides when tan(tilt) exceeds the pair coefficient
  sqrt(mu_block mu_floor) (docs/scene_model.md), and then accelerates at g (sin - mu cos).
- Rocking: a free rigid block (0.3 x 1.8 m, tan alpha = 1/6) on a rigid floor under a one-sine
  acceleration pulse, applied through the runtime's inertial-force path (``run_build``: gravity
  minus the room's acceleration, one value per frame, the default 60 fps x 2 substeps).  The
  smallest overturning amplitude is compared with Housner's rocking equation
  (:mod:`quake_addon.seismic.rocking_block`, integrated numerically).  Literature values for this
  block (one-sine pulse): about 0.19 g at 0.5 Hz, 0.21 g at 1 Hz, 0.32 g at 2 Hz; long pulses
  approach g b / h.
"""
from __future__ import annotations

import json
import math

import pytest

import blender_fixtures as bf
from test_blender_runtime import run_bpy

from quake_addon.scene_model import pair_friction
from quake_addon.seismic.rocking_block import G, minimum_overturning_g

BLOCK = (0.3, 0.5, 1.8)                    # b (rocking width, x), depth (y), h
PULSE_HZ = (0.5, 1.0, 2.0)


@pytest.fixture(scope="module")
def housner() -> dict:
    b, _, h = BLOCK
    return {f: minimum_overturning_g(f, b, h, top=2.2 if f >= 2 else 1.5) for f in PULSE_HZ + (0.1,)}


def test_housner_integration_gives_the_literature_thresholds(housner):
    for f, ref in ((0.5, 0.19), (1.0, 0.21), (2.0, 0.32)):
        assert housner[f] == pytest.approx(ref, rel=0.04), f
    assert housner[0.1] == pytest.approx(BLOCK[0] / BLOCK[2], rel=0.03)     # a long pulse: b / h


def _run_pulses(tmp_path, cases: dict) -> dict:
    """Each case (name -> (scene folder, motion file)) through ``run_build``; per case the block's
    outcome (toppled, max tilt, base slide)."""
    out = run_bpy(f"""
        import json
        from quake_addon.blender.session import run_build
        cases = {json.dumps({k: [str(a), str(b)] for k, (a, b) in cases.items()})}
        res = {{}}
        for name, (scene, motion) in cases.items():
            s = run_build(scene, motion, {str(tmp_path / 'runs')!r} + "/" + name, settle_s=1.0, stability_s=0.5,
                          camera=False, progress=None)
            o = s["objects"][0]
            res[name] = dict(toppled=o["toppled"], max_tilt_deg=o["max_tilt_deg"], slide_m=o["max_base_slide_m"],
                             rest_mm=s["rest_max_displacement_mm"])
        print("RESULT " + json.dumps(res))
    """, tmp_path, timeout=900)
    return out


@pytest.mark.bpy
def test_bullet_overturns_a_block_at_housners_amplitude_within_10_percent(housner, tmp_path):
    """Below 0.9 of Housner's smallest overturning amplitude the block stays up, above 1.1 it
    falls (0.5-2 Hz); a long pulse (0.1 Hz) below b/h does not rock it and above 1.1 b/h fells it."""
    scene = tmp_path / "block"
    bf.build_block_model(scene, BLOCK, floor_friction=1.0, block_friction=1.0)
    cases = {}
    for f in PULSE_HZ + (0.1,):
        for factor in (0.9, 1.1):
            a = factor * housner[f] * G
            cases[f"{f:g}Hz_x{factor:g}"] = (scene, bf.sine_pulse_motion(tmp_path / f"p{f:g}_{factor:g}.npz", a, f))
    cases["0.1Hz_below_onset"] = (scene, bf.sine_pulse_motion(tmp_path / "below.npz", 0.95 * G * BLOCK[0] / BLOCK[2],
                                                              0.1))
    res = _run_pulses(tmp_path, cases)
    assert all(r["rest_mm"] < 1.0 for r in res.values()), res
    for f in PULSE_HZ + (0.1,):
        below, above = res[f"{f:g}Hz_x0.9"], res[f"{f:g}Hz_x1.1"]
        assert not below["toppled"] and below["max_tilt_deg"] < 45, (f, below)
        assert above["toppled"], (f, above)
        # mu 1: it does not slide (the runtime's "slid" is 2 cm of base motion; rocking walks it ~1 cm)
        assert below["slide_m"] < 0.02 and above["slide_m"] < 0.02, (f, below, above)
    assert res["0.1Hz_below_onset"]["max_tilt_deg"] < 1.0


@pytest.mark.bpy
def test_a_block_with_friction_below_b_over_h_slides_without_rocking(housner, tmp_path):
    """mu = 0.1 < b/h = 0.167: a pulse twice the overturning amplitude slides the block, it does not rock."""
    scene = tmp_path / "slippery"
    bf.build_block_model(scene, BLOCK, floor_friction=0.1, block_friction=0.1)
    motion = bf.sine_pulse_motion(tmp_path / "pulse.npz", 2.0 * housner[1.0] * G, 1.0)
    res = _run_pulses(tmp_path, {"slide": (scene, motion)})["slide"]
    assert not res["toppled"] and res["max_tilt_deg"] < 2.0, res
    assert res["slide_m"] > 0.05, res


@pytest.mark.bpy
def test_a_block_slides_down_a_tilted_floor_at_the_pair_coefficient(tmp_path):
    """Floor 0.5; blocks whose pair coefficient sqrt(mu_b 0.5) is 0.40, 0.44 (below tan 25 deg =
    0.466: they slide, at g (sin - mu cos) along the slope) and 0.50, 0.55 (above: they stay)."""
    tilt, floor = 25.0, 0.5
    pairs = (0.40, 0.44, 0.50, 0.55)
    scene = tmp_path / "slope"
    bf.build_block_model(scene, (0.3, 0.3, 0.3), floor_friction=floor, block_frictions=[m * m / floor for m in pairs],
                         mass=10.0, floor_tilt_deg=tilt)
    assert [pair_friction(m * m / floor, floor) for m in pairs] == pytest.approx(pairs)
    out = run_bpy(f"""
        import json
        import numpy as np
        from quake_addon.scene_model import load_scene_model
        from quake_addon.blender.scene_build import build_scene
        from quake_addon.blender.physics import GravityDriver, SimSettings, Timeline, gravity_table, setup_world
        from quake_addon.blender.recording import step_and_record
        model = load_scene_model({str(scene)!r})
        built = build_scene(model, {str(scene)!r}, camera=False)
        scene = bpy.context.scene
        settings = SimSettings(settle_s=0.0, stability_s=1.5)
        tl = Timeline.make(settings, 0)
        setup_world(scene, settings, tl)
        ids = [o.id for o in model.objects]
        with GravityDriver(scene, gravity_table(tl, np.zeros((0, 3)))):
            rec = step_and_record(scene, [built["objects"][i] for i in ids], tl.frame_start, tl.frame_end)
        p = rec.positions
        fps = settings.fps
        print("RESULT " + json.dumps({{i: dict(d_0_5=float(np.linalg.norm(p[30, k] - p[0, k])),
                                              d_1_5=float(np.linalg.norm(p[90, k] - p[0, k])))
                                      for k, i in enumerate(ids)}}))
    """, tmp_path)
    s, c = math.sin(math.radians(tilt)), math.cos(math.radians(tilt))
    for k, mu in enumerate(pairs):
        r = out[f"block_{k}"]
        if mu < math.tan(math.radians(tilt)):
            a = G * (s - mu * c)
            # from rest at frame 1: distance over the 1 s between 0.5 s and 1.5 s
            expected = 0.5 * a * (1.5 ** 2 - 0.5 ** 2)
            assert r["d_1_5"] - r["d_0_5"] == pytest.approx(expected, rel=0.10), (mu, r)
        else:
            assert r["d_1_5"] < 2e-3, (mu, r)
