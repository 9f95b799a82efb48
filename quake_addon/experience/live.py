"""The web player's live mode checked against Blender's bake (issue: glTF anywhere, live physics).

:func:`run_live_simulation` runs ``player/sim_node.mjs`` (Rapier, the same
``player/live_physics.js`` the browser runs) on ``experience_live.glb``;
:func:`compare_with_bake` judges both runs with the same
:func:`quake_addon.experience.outcomes.object_outcomes` (collider-bounds
corners as the body points) and reports, per dynamic object, whether moved /
slid / toppled / fell agree.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from ..errors import QuakeError
from .outcomes import object_outcomes

PLAYER_DIR = Path(__file__).resolve().parents[2] / "player"
FLAGS = ("moved", "slid", "toppled", "fell")


def node_executable() -> str:
    node = shutil.which("node")
    if node is None:
        raise QuakeError("node (Node.js) is not installed: run scripts/setup.sh")
    return node


def run_live_simulation(glb, out_json, *, seconds: float | None = None, rate_hz: float = 60.0,
                        iterations: int = 8, player_dir=PLAYER_DIR, timeout_s: float = 600.0) -> dict:
    """Simulate ``glb`` (experience_live.glb) in node; returns the result JSON (poses in glTF axes, step times)."""
    player_dir = Path(player_dir)
    if not (player_dir / "node_modules" / "@dimforge" / "rapier3d-compat").is_dir():
        raise QuakeError("the player's JavaScript packages are missing: run scripts/setup.sh", player_dir)
    cmd = [node_executable(), str(player_dir / "sim_node.mjs"), str(glb), "--out", str(out_json),
           "--rate", str(rate_hz), "--iterations", str(iterations)]
    if seconds is not None:
        cmd += ["--seconds", str(seconds)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=dict(os.environ))
    if r.returncode != 0:
        raise QuakeError(f"live simulation failed: {r.stderr.strip()[-500:]}", glb)
    result = json.loads(Path(out_json).read_text())
    result["log"] = r.stderr.strip()
    return result


def gltf_to_scene(translations: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """glTF (x, y, z) / [x, y, z, w] -> scene (x, -z, y) / [w, x, -z, y] (the inverse of the export's mapping)."""
    t = np.asarray(translations, np.float64)
    r = np.asarray(rotations, np.float64)
    pos = np.stack([t[..., 0], -t[..., 2], t[..., 1]], axis=-1)
    quat = np.stack([r[..., 3], r[..., 0], -r[..., 2], r[..., 1]], axis=-1)
    return pos, quat / np.linalg.norm(quat, axis=-1, keepdims=True)


def _corners(lo, hi) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def compare_with_bake(trajectories: dict, live: dict) -> dict:
    """Outcomes of the bake and of the live run for every dynamic object, and how many agree.

    ``trajectories``: ``trajectories.npz`` as a dict; ``live``: the result
    of :func:`run_live_simulation`.  Both are judged from their first row (the
    settled pose) with the same thresholds and body points; the live poses
    in the room's frame (the room's translation taken off).
    """
    ids = [str(x) for x in trajectories["object_ids"]]
    dyn = [o for o in range(len(ids)) if bool(trajectories["dynamic"][o])]
    names = list(live.get("ids") or live["names"])      # scene-model ids (node names are sanitised)
    # the live room moves with the ground: judge the bodies in the room's frame, as the bake ran
    room = np.asarray(live.get("room_translations", np.zeros((len(live["times"]), 3))), np.float64)
    pos_l, quat_l = gltf_to_scene(np.asarray(live["translations"], np.float64) - room[:, None, :], live["rotations"])
    rows = []
    for o in dyn:
        if ids[o] not in names:
            raise QuakeError(f"object {ids[o]} is not a body of the live glTF")
        k = names.index(ids[o])
        pts = _corners(trajectories["bounds_min"][o], trajectories["bounds_max"][o])
        com = np.asarray(trajectories["com_local"][o])[None]
        mass = [float(trajectories["masses"][o])]
        baked = object_outcomes(trajectories["positions"][:, [o]], trajectories["quaternions"][:, [o]], [pts], com,
                                [ids[o]], [ids[o]], [True], mass)[0]
        lv = object_outcomes(pos_l[:, [k]], quat_l[:, [k]], [pts], com, [ids[o]], [ids[o]], [True], mass)[0]
        rows.append({"id": ids[o], **{f"baked_{f}": baked[f] for f in FLAGS}, **{f"live_{f}": lv[f] for f in FLAGS},
                     "baked_max_displacement_m": baked["max_displacement_m"],
                     "live_max_displacement_m": lv["max_displacement_m"],
                     "agree": all(baked[f] == lv[f] for f in FLAGS[1:])})
    n = len(rows)
    agree = sum(r["agree"] for r in rows)
    return {"objects": rows, "dynamic": n, "agree": agree, "agreement": agree / n if n else 1.0,
            "per_flag": {f: sum(r[f"baked_{f}"] == r[f"live_{f}"] for r in rows) for f in FLAGS},
            "counts": {f"{side}_{f}": sum(r[f"{side}_{f}"] for r in rows) for side in ("baked", "live") for f in FLAGS},
            "step_stats_ms": live.get("step_stats_ms")}


__all__ = ["run_live_simulation", "compare_with_bake", "gltf_to_scene", "FLAGS", "PLAYER_DIR"]
