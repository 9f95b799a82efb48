"""Recorded motion as glTF animation channels, small enough for the web (glTF 2.0 spec, 3.11).

Each object's recorded transforms (one per frame) become a LINEAR
translation and rotation channel.  Two reductions, both bounded:

* keys are dropped where linear interpolation between the kept keys stays
  within :data:`POSITION_TOLERANCE_M` (translation) and
  :data:`ROTATION_TOLERANCE_DEG` (rotation, measured along the slerp glTF
  uses); a run of equal values keeps only its two ends (exact).  Half a
  millimetre and a twentieth of a degree are below a pixel for a viewer a
  metre or more away with a 90° view 2000 pixels wide (0.045° per pixel).
* rotations are stored as normalised int16 (the core spec allows it for
  rotation outputs): an error of at most 1/65534 per component, about
  0.002° of rotation.

``tolerance 0`` keeps every key that is not in a constant run (lossless).
"""
from __future__ import annotations

import numpy as np

from .glb import GlbBuilder, node_index, to_gltf_quats, to_gltf_vecs

POSITION_TOLERANCE_M = 0.0005
ROTATION_TOLERANCE_DEG = 0.05


def needed_keys(values: np.ndarray) -> np.ndarray:
    """Mask of the keys LINEAR interpolation needs: interior keys of runs of equal values are dropped.

    Lossless: between two kept keys with equal values nothing changes.
    """
    n = len(values)
    keep = np.ones(n, dtype=bool)
    if n > 2:
        flat = values.reshape(n, -1)
        same_prev = np.all(flat[1:-1] == flat[:-2], axis=1)
        same_next = np.all(flat[1:-1] == flat[2:], axis=1)
        keep[1:-1] = ~(same_prev & same_next)
    return keep


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Slerp between unit quaternions q0, q1 (4,) at fractions u (K,), the shortest way."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        out = q0[None] + u[:, None] * (q1 - q0)[None]
    else:
        th = np.arccos(min(d, 1.0))
        s = np.sin(th)
        out = (np.sin((1 - u) * th)[:, None] * q0 + np.sin(u * th)[:, None] * q1) / s
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _segment_error(values: np.ndarray, times: np.ndarray, i: int, j: int, rotation: bool) -> float:
    """Largest error of interpolating keys i..j linearly from keys i and j (m, or degrees)."""
    if j - i < 2:
        return 0.0
    u = (times[i + 1:j] - times[i]) / (times[j] - times[i])
    if rotation:
        approx = _slerp(values[i], values[j], u)
        dots = np.abs(np.einsum("ki,ki->k", approx, values[i + 1:j]))
        return float(np.degrees(2 * np.arccos(np.clip(dots, -1.0, 1.0))).max())
    approx = values[i][None] + u[:, None] * (values[j] - values[i])[None]
    return float(np.linalg.norm(approx - values[i + 1:j], axis=1).max())


def reduce_keys(values: np.ndarray, times: np.ndarray, tolerance: float, *, rotation: bool = False) -> np.ndarray:
    """Mask of keys to keep so that LINEAR (slerp for rotations) interpolation stays within ``tolerance``.

    Greedy from each kept key: the segment is grown by doubling, then
    bisected back to the longest one within tolerance (O(n log n) error
    evaluations per channel).  Every kept segment is checked, so the bound
    holds exactly at every recorded frame.
    """
    values = np.asarray(values, np.float64)
    times = np.asarray(times, np.float64)
    n = len(values)
    if tolerance <= 0 or n <= 2:
        return needed_keys(values)
    keep = np.zeros(n, dtype=bool)
    keep[0] = True
    i = 0
    while i < n - 1:
        step, good = 2, i + 1
        while i + step < n and _segment_error(values, times, i, i + step, rotation) <= tolerance:
            good, step = i + step, step * 2
        hi = min(i + step, n - 1)
        if hi > good and _segment_error(values, times, i, hi, rotation) <= tolerance:
            good = hi
        else:
            lo = good
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if _segment_error(values, times, i, mid, rotation) <= tolerance:
                    lo = mid
                else:
                    hi = mid
            good = lo
        keep[good] = True
        i = good
    return keep


def _channel(b: GlbBuilder, anim: dict, node: int, path: str, times: np.ndarray, values: np.ndarray, keep: np.ndarray,
             shared_times: dict) -> None:
    if keep.all():
        if "all" not in shared_times:
            shared_times["all"] = b.accessor(times, "SCALAR", with_bounds=True)
        t_acc = shared_times["all"]
    else:
        t_acc = b.accessor(times[keep], "SCALAR", with_bounds=True)
    out = b.accessor(values[keep], "VEC4" if path == "rotation" else "VEC3", normalized_short=path == "rotation")
    anim["samplers"].append({"input": t_acc, "output": out, "interpolation": "LINEAR"})
    anim["channels"].append({"sampler": len(anim["samplers"]) - 1, "target": {"node": node, "path": path}})


def _animation(doc: dict, name: str) -> dict:
    anims = doc.setdefault("animations", [])
    for a in anims:
        if a.get("name") == name:
            return a
    anims.append({"name": name, "samplers": [], "channels": []})
    return anims[-1]


def add_recorded_animation(doc: dict, binary: bytes, names: list[str], times: np.ndarray, positions: np.ndarray,
                           quaternions: np.ndarray, *, name: str = "Experience",
                           position_tolerance_m: float = POSITION_TOLERANCE_M,
                           rotation_tolerance_deg: float = ROTATION_TOLERANCE_DEG) -> tuple[dict, bytes]:
    """One glTF animation from recorded transforms.

    names (O,) node names; times (T,) s from 0; positions (T, O, 3) and
    quaternions (T, O, 4) [w, x, y, z] in scene axes.  Each node's rest
    transform becomes frame 0; constant channels are left out; keys within
    the tolerances are dropped (:func:`reduce_keys`).
    """
    b = GlbBuilder(doc, binary)
    times = np.asarray(times, np.float64)
    anim = {"name": name, "samplers": [], "channels": []}
    shared: dict = {}
    for o, node_name in enumerate(names):
        ni = node_index(doc, node_name)
        if ni is None:
            raise ValueError(f"no glTF node named {node_name!r} to animate")
        pg = to_gltf_vecs(positions[:, o]).astype(np.float32).astype(np.float64)
        qg = to_gltf_quats(quaternions[:, o])
        node = doc["nodes"][ni]
        node["translation"] = [float(x) for x in pg[0]]
        node["rotation"] = [float(x) for x in qg[0] / np.linalg.norm(qg[0])]
        node.pop("matrix", None)
        if not np.all(pg == pg[0]):
            _channel(b, anim, ni, "translation", times, pg, reduce_keys(pg, times, position_tolerance_m), shared)
        if not np.all(qg == qg[0]):
            _channel(b, anim, ni, "rotation", times, qg,
                     reduce_keys(qg, times, rotation_tolerance_deg, rotation=True), shared)
    if anim["channels"]:
        target = _animation(doc, name)
        offset = len(target["samplers"])
        target["samplers"] += anim["samplers"]
        target["channels"] += [{"sampler": c["sampler"] + offset, "target": c["target"]} for c in anim["channels"]]
    return b.finish()


def add_translation_channel(doc: dict, binary: bytes, node: int, times, positions_scene, *, name: str = "Experience",
                            tolerance_m: float = POSITION_TOLERANCE_M) -> tuple[dict, bytes]:
    """A LINEAR translation channel for one node (positions in scene axes); frame 0 becomes its rest."""
    b = GlbBuilder(doc, binary)
    times = np.asarray(times, np.float64)
    pg = to_gltf_vecs(positions_scene).astype(np.float32).astype(np.float64)
    doc["nodes"][node]["translation"] = [float(x) for x in pg[0]]
    doc["nodes"][node].pop("matrix", None)
    anim = _animation(doc, name)
    _channel(b, anim, node, "translation", times, pg, reduce_keys(pg, times, tolerance_m), {})
    return b.finish()


def channel_nodes(doc: dict) -> set[int]:
    return {c["target"]["node"] for a in doc.get("animations", []) for c in a["channels"]}


def animation_bytes(doc: dict) -> int:
    """Bytes of the buffer views the animations' samplers use (inputs and outputs)."""
    acc = {a for an in doc.get("animations", []) for s in an["samplers"] for a in (s["input"], s["output"])}
    views = {doc["accessors"][a]["bufferView"] for a in acc}
    return int(sum(doc["bufferViews"][v]["byteLength"] for v in views))
