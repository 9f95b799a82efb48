"""Reconstruction measured against the virtual room's ground truth (evaluation only).

The one place of the reconstruction package that reads what only the emulator knows: the true
scanner poses written beside an emulated spot (``spot.json``'s ``world_from_base``, from the
session's ``pose_truth``) and the room spec the session was captured in (``room.json``).  Nothing
in the reconstruction pipeline imports this module; the benchmark (``scripts/bench_recon.py``),
the tests and the demo's printout do.

Frames: a reconstruction has its own room frame (walls along X/Y, floor at z = 0, origin at a
corner), the truth has the world frame of the room spec.  :func:`frame_alignment` finds the rigid
transform world-from-reconstruction from the scan spots the two share: the rotation is the chordal
mean of ``G_i E_i^-1`` over the spots (G true, E estimated), the translation the mean residual.
All errors below are measured after it, so a reconstruction is not penalised for choosing its
own origin and heading.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..geometry import apply_transform, invert_transform, rigid_transform, rotation_angle

__all__ = ["true_spot_poses", "frame_alignment", "pose_errors", "world_points", "true_lights", "light_precision_recall",
           "frame_errors", "scene_errors", "box_iou_3d", "object_errors"]


def true_spot_poses(clouds_dir) -> dict[str, np.ndarray]:
    """World-from-base of every emulated spot under a preprocessing output folder (name -> 4 x 4)."""
    out = {}
    for sj in sorted(Path(clouds_dir).glob("*/spot.json")):
        info = json.loads(sj.read_text(encoding="utf-8"))
        m = info.get("world_from_base")
        if m is not None:
            out[str(info.get("spot") or sj.parent.name)] = np.asarray(m, dtype=np.float64)
    return out


def _mean_rotation(Rs: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(Rs.sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def frame_alignment(estimated: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> np.ndarray:
    """World-from-reconstruction (4 x 4) that best maps the estimated spot poses onto the true ones."""
    common = [k for k in estimated if k in truth]
    if not common:
        raise ValueError("no scan spot in common between the reconstruction and the truth")
    E = np.stack([estimated[k] for k in common])
    G = np.stack([truth[k] for k in common])
    R = _mean_rotation(np.einsum("nij,nkj->nik", G[:, :3, :3], E[:, :3, :3]))
    t = np.mean(G[:, :3, 3] - E[:, :3, 3] @ R.T, axis=0)
    return rigid_transform(R, t)


def pose_errors(estimated: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Per-spot position (m) and rotation (deg) errors after :func:`frame_alignment`, and their maxima."""
    X = frame_alignment(estimated, truth)
    per = {}
    for k in estimated:
        if k not in truth:
            continue
        A = X @ estimated[k]
        d = invert_transform(truth[k]) @ A
        per[k] = {"position_m": float(np.linalg.norm(A[:3, 3] - truth[k][:3, 3])),
                  "rotation_deg": math.degrees(rotation_angle(d[:3, :3]))}
    pos = [v["position_m"] for v in per.values()]
    rot = [v["rotation_deg"] for v in per.values()]
    return {"spots": per, "max_position_m": max(pos), "mean_position_m": float(np.mean(pos)),
            "max_rotation_deg": max(rot), "mean_rotation_deg": float(np.mean(rot)), "world_from_recon": X.tolist()}


def world_points(X, points_xy_or_xyz) -> np.ndarray:
    """Reconstruction-frame points moved into the world by ``X`` (2-D points at z = 0)."""
    p = np.asarray(points_xy_or_xyz, dtype=np.float64)
    if p.shape[1] == 2:
        p = np.column_stack([p, np.zeros(len(p))])
    return apply_transform(X, p)


# ------------------------------------------------------------------------------ ceiling lights
class TrueLight(tuple):
    """A true ceiling light: ``(x, y, z, radius)`` as a tuple (z of its emitting face, radius of the
    circle around its footprint: a circular lamp's radius, a panel's half diagonal), with
    ``type`` (``circular`` / ``panel``), ``length``, ``width`` and ``yaw`` (rad, of the length axis
    from +x) as attributes for the panel test of :func:`light_precision_recall`."""

    def __new__(cls, x, y, z, radius, *, type="circular", length=0.0, width=0.0, yaw=0.0, id=""):
        self = super().__new__(cls, (float(x), float(y), float(z), float(radius)))
        self.type, self.length, self.width, self.yaw, self.id = type, float(length), float(width), float(yaw), id
        return self


def _one_to_one(pairs) -> list[tuple]:
    """Greedy one-to-one matching: ``pairs`` (score, i, j) best first; each i and each j used once."""
    used_a, used_b, out = set(), set(), []
    for pair in pairs:
        _, i, j = pair
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        out.append(pair)
    return out


def true_lights(room_json_path) -> list:
    """The room spec's ceiling lights in the world frame, as :class:`TrueLight` ``(x, y, z, radius)``."""
    from ..scanner.world import build_room, load_room_spec

    room = build_room(load_room_spec(room_json_path))
    out = []
    for li in room.lights:
        x, y, z = (float(v) for v in li.position)
        if li.type == "panel":
            width, length = (float(v) for v in li.size)
            out.append(TrueLight(x, y, z, 0.5 * math.hypot(width, length), type="panel", length=length,
                                 width=width, yaw=float(li.yaw), id=li.id))
        else:
            out.append(TrueLight(x, y, z, float(li.radius), type="circular", id=li.id))
    return out


def _light_slack(light, xy: np.ndarray, tol: float) -> np.ndarray:
    """Whether the points ``xy`` (N, 2) lie within the light's footprint grown by ``tol``."""
    x, y, r = float(light[0]), float(light[1]), float(light[3])
    d = xy - (x, y)
    if getattr(light, "type", "circular") == "panel":
        c, s = math.cos(light.yaw), math.sin(light.yaw)
        u = d @ np.array([c, s])
        v = d @ np.array([-s, c])
        return (np.abs(u) <= light.length / 2 + tol) & (np.abs(v) <= light.width / 2 + tol)
    return np.hypot(d[:, 0], d[:, 1]) <= r + tol


def light_precision_recall(detected_xy, lights, tol_m: float | None = None) -> dict:
    """Precision and recall of detected light positions (N, 2) in the world frame against
    :func:`true_lights` (plain ``(x, y, z, radius)`` tuples count as circles).

    A detection matches a still unmatched true light when it lies within the light's footprint
    grown by ``tol_m`` (default 0.15 m: circles radius + tol, panels their length and width + tol
    along their yaw); pairs are taken greedily, nearest centres first.  ``matches``: (detection
    index, light index, centre distance m).
    """
    tol = 0.15 if tol_m is None else float(tol_m)
    det = np.asarray(detected_xy, dtype=np.float64).reshape(-1, 2)
    pairs = []
    for j, li in enumerate(lights):
        if len(det) == 0:
            break
        ok = _light_slack(li, det, tol)
        dist = np.hypot(det[:, 0] - li[0], det[:, 1] - li[1])
        pairs.extend((float(dist[i]), i, j) for i in np.flatnonzero(ok))
    matches = [(int(i), int(j), dist) for dist, i, j in _one_to_one(sorted(pairs))]
    tp = len(matches)
    fp = len(det) - tp
    fn = len(lights) - tp
    precision = tp / len(det) if len(det) else 1.0          # no detection: no false one
    recall = tp / len(lights) if len(lights) else 1.0
    return {"precision": precision, "recall": recall, "tp": tp, "fp": fp, "fn": fn, "matches": matches}


# ------------------------------------------------------------------------------ room frame
def frame_errors(polygon, z_min: float, z_max: float, X: np.ndarray, spec) -> dict:
    """The reconstructed frame (room frame) against the room spec's footprint and height.

    ``X``: world-from-reconstruction (:func:`frame_alignment`).  Corner error: for every true
    corner the distance to the nearest reconstructed vertex (the max is the figure); ``extra_vertices``:
    reconstructed vertices farther than 10 cm from every true corner; IoU of the two polygons;
    floor and ceiling errors: where the reconstruction's z_min / z_max land in the world, minus 0
    and the spec's height.
    """
    from ..geometry import polygon_iou
    poly = world_points(X, np.asarray(polygon, dtype=np.float64))
    truth = np.asarray(spec.polygon, dtype=np.float64)
    d = np.linalg.norm(poly[None, :, :2] - truth[:, None, :], axis=2)
    corner = d.min(axis=1)
    floor = float(world_points(X, np.array([[0.0, 0.0, z_min]]))[0, 2])
    ceil = float(world_points(X, np.array([[0.0, 0.0, z_max]]))[0, 2])
    return {"corner_errors_m": corner.tolist(), "max_corner_error_m": float(corner.max()),
            "mean_corner_error_m": float(corner.mean()), "vertices": int(len(poly)), "true_vertices": int(len(truth)),
            "extra_vertices": int(np.count_nonzero(d.min(axis=0) > 0.10)),
            "iou": float(polygon_iou(poly[:, :2], truth)),
            "floor_error_m": floor, "ceiling_error_m": ceil - float(spec.height),
            "height_error_m": (z_max - z_min) - float(spec.height)}


def scene_errors(model, clouds_dir, room_json, scene_dir=None) -> dict:
    """A reconstructed scene model against the truth: scan poses, room frame, lights, objects.

    ``clouds_dir``: the preprocessing output it was built from (true poses beside the clouds),
    ``room_json``: the session's room spec; ``scene_dir``: the model's folder (object meshes are
    read from it; without it the objects' colliders are measured).
    """
    from ..scanner.world import load_room_spec
    est = {s.id: s.pose.matrix() for s in model.scan_spots}
    truth = true_spot_poses(clouds_dir)
    poses = pose_errors(est, truth)
    X = np.asarray(poses["world_from_recon"])
    spec = load_room_spec(room_json)
    frame = frame_errors(model.room.frame, model.room.z_min, model.room.z_max, X, spec)
    det = world_points(X, np.array([li.position for li in model.lights], dtype=np.float64).reshape(-1, 3))
    lights = light_precision_recall(det[:, :2], true_lights(room_json))
    out = {"poses": poses, "frame": frame, "lights": lights}
    if model.objects:
        out["objects"] = object_errors(model, X, room_json, scene_dir)
    return out


# -------------------------------------------------------------------------------- objects
def box_iou_3d(lo_a, hi_a, lo_b, hi_b) -> float:
    """Intersection over union of two axis-aligned boxes."""
    lo = np.maximum(lo_a, lo_b)
    hi = np.minimum(hi_a, hi_b)
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    va, vb = float(np.prod(np.asarray(hi_a) - lo_a)), float(np.prod(np.asarray(hi_b) - lo_b))
    return inter / (va + vb - inter) if va + vb - inter > 0 else 0.0


def _overlap(lo_a, hi_a, lo_b, hi_b) -> float:
    return float(np.prod(np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0.0, None)))


def object_errors(model, X: np.ndarray, room_json, scene_dir=None, thresholds=(0.25, 0.5)) -> dict:
    """Reconstructed objects against the room's true objects, by 3-D box IoU (ScanNet-style).

    Boxes: axis-aligned in the world, of the reconstructed mesh (moved by its pose and ``X``) and of
    the true object.  Per threshold: greedy one-to-one matching by IoU, precision and recall.
    ``fused``: reconstructed objects holding at least half of each of two or more true objects
    standing on the floor (two pieces of furniture made one); ``split``: true objects holding at
    least half of each of two or more reconstructed objects whose best-IoU true object they are.
    """
    from ..scanner.world import build_room, load_room_spec
    from ..scene_model import read_mesh
    room = build_room(load_room_spec(room_json))
    rec = []
    for o in model.objects:
        pts = o.pose.apply(read_mesh(scene_dir, o.mesh)[0]) if scene_dir is not None else o.world_points()
        w = world_points(X, pts)
        rec.append((o.id, w.min(axis=0), w.max(axis=0)))
    true = [(t.id, *t.world_bounds(), t.support) for t in room.objects]
    iou = np.array([[box_iou_3d(a[1], a[2], b[1], b[2]) for b in true] for a in rec]).reshape(len(rec), len(true))
    out = {"reconstructed": len(rec), "true": len(true)}
    for th in thresholds:
        pairs = sorted(((iou[i, j], i, j) for i in range(len(rec)) for j in range(len(true)) if iou[i, j] >= th),
                       reverse=True)
        chosen = _one_to_one(pairs)
        used_r, used_t = {i for _, i, _ in chosen}, {j for _, _, j in chosen}
        matches = [(rec[i][0], true[j][0], round(float(v), 3)) for v, i, j in chosen]
        out[f"iou{th:g}"] = {"precision": len(matches) / len(rec) if rec else 1.0,
                             "recall": len(matches) / len(true) if true else 1.0, "matches": matches,
                             "missed": [true[j][0] for j in range(len(true)) if j not in used_t],
                             "extra": [rec[i][0] for i in range(len(rec)) if i not in used_r]}
    fused, split = [], []
    for i, (rid, lo, hi) in enumerate(rec):
        held = [t[0] for t in true if t[3] is None and _overlap(lo, hi, t[1], t[2]) >= 0.5 * np.prod(t[2] - t[1])]
        if len(held) >= 2:
            fused.append((rid, held))
    best_true = {i: int(np.argmax(iou[i])) if len(true) else -1 for i in range(len(rec))}
    for j, (tid, lo, hi, _) in enumerate(true):
        # reconstructed objects mostly inside this one and closest to it (not a vase on its shelf
        # that was found as itself)
        parts = [r[0] for i, r in enumerate(rec) if best_true[i] == j
                 and _overlap(lo, hi, r[1], r[2]) >= 0.5 * np.prod(r[2] - r[1])]
        if len(parts) >= 2:
            split.append((tid, parts))
    out["fused"], out["split"] = fused, split
    out["iou"] = {rec[i][0]: {true[j][0]: round(float(iou[i, j]), 3) for j in range(len(true)) if iou[i, j] > 0.05}
                  for i in range(len(rec))}
    return out


def plot_against_truth(model, scene_dir, clouds_dir, room_json, path) -> dict:
    """The reconstruction next to the truth, from above, in the world frame (for the demo's report):
    the room frame, the objects' boxes (matched ones in the colour of their true object), the
    lights and the scan spots.  Returns :func:`scene_errors`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_path
    from ..scanner.world import build_room, load_room_spec
    from ..scene_model import read_mesh
    err = scene_errors(model, clouds_dir, room_json, scene_dir)
    X = np.asarray(err["poses"]["world_from_recon"])
    room = build_room(load_room_spec(room_json))
    cmap = plt.get_cmap("tab20")
    colour_of = {t.id: cmap(k % 20) for k, t in enumerate(room.objects)}
    matched = {r: t for r, t, _ in err.get("objects", {}).get("iou0.25", {}).get("matches", [])}
    fig, axes = plt.subplots(1, 2, figsize=(14, 6), sharex=True, sharey=True)

    def rect(ax, lo, hi, colour, label):
        ax.add_patch(plt.Rectangle(lo[:2], hi[0] - lo[0], hi[1] - lo[1], fill=True, alpha=0.35, fc=colour,
                                   ec=colour, lw=1.2))
        ax.annotate(label, ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2), fontsize=6, ha="center", va="center")

    ax = axes[0]
    poly = world_points(X, np.asarray(model.room.frame))[:, :2]
    ax.plot(*np.vstack([poly, poly[:1]]).T, "-", color="0.2", lw=2)
    for o in model.objects:
        w = world_points(X, o.pose.apply(read_mesh(scene_dir, o.mesh)[0]))
        rect(ax, w.min(axis=0), w.max(axis=0), colour_of.get(matched.get(o.id), "red"),
             f"{o.id.replace('object_', '')}" + (f"\n{matched[o.id]}" if o.id in matched else "\n(no match)"))
    lw = world_points(X, np.array([li.position for li in model.lights]).reshape(-1, 3))
    ax.plot(lw[:, 0], lw[:, 1], "*", color="gold", ms=14, mec="k")
    sw = world_points(X, np.array([s.pose.location for s in model.scan_spots]).reshape(-1, 3))
    ax.plot(sw[:, 0], sw[:, 1], "^", color="tab:blue", ms=7)
    f, lt = err["frame"], err["lights"]
    o = err.get("objects", {}).get("iou0.25", {})
    ax.set_title(f"reconstruction: corners within {100 * f['max_corner_error_m']:.1f} cm, IoU {f['iou']:.3f}; "
                 f"lights P/R {lt['precision']:.2f}/{lt['recall']:.2f}; objects P/R "
                 f"{o.get('precision', 0):.2f}/{o.get('recall', 0):.2f} (box IoU ≥ 0.25)", fontsize=9)
    ax = axes[1]
    tp = np.asarray(room.spec.polygon)
    ax.plot(*np.vstack([tp, tp[:1]]).T, "-", color="0.2", lw=2)
    for t in room.objects:
        lo, hi = t.world_bounds()
        rect(ax, lo, hi, colour_of[t.id], t.id)
    tl = np.array([li.position for li in room.lights]).reshape(-1, 3)
    ax.plot(tl[:, 0], tl[:, 1], "*", color="gold", ms=14, mec="k")
    ts = np.array([s.location for s in room.scan_spots]).reshape(-1, 3)
    ax.plot(ts[:, 0], ts[:, 1], "^", color="tab:blue", ms=7)
    ax.set_title(f"ground truth: {len(room.objects)} objects, {len(room.lights)} lights", fontsize=9)
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return err
