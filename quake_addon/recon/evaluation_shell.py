"""The textured shell measured against the virtual room's truth (evaluation only; thesis 3.3.7).

Every texel of a :class:`~quake_addon.recon.shell_texture.ShellTexture` is mapped into the world
(``evaluation.frame_alignment``), the surface's albedo and irradiance there are ray-cast
(:func:`shell_truth`), and a floor texel's colour counts as a *furniture colour* when it is farther
from the floor's expected colour than the floor's own reproduction noise and closer to some
furniture material (:func:`furniture_colour`).  :func:`part_measure` gives the figure the
benchmark reports: among the truly free floor texels (nothing stands over them), the fraction that
keeps a furniture colour before and after inpainting.  Used by ``tests/test_recon_shell.py`` and
``scripts/bench_recon.py``; nothing in the pipeline imports it.
"""
from __future__ import annotations

import json
import math
import types
from pathlib import Path

import numpy as np

from ..geometry import apply_transform, transform_normals
from .inputs import load_scan_inputs

__all__ = ["srgb_decode", "cielab", "shell_truth", "fit_exposure", "furniture_colour", "furniture_materials", "part_measure",
           "recon_inputs", "world_truth", "floor_furniture_colour"]


SRGB_TO_XYZ = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
WHITE = np.array([0.9505, 1.0, 1.089])


# ------------------------------------------------------------------------------------------ truth
def cielab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (D65) of linear RGB (N, 3)."""
    xyz = np.maximum(np.asarray(rgb, np.float64), 0.0) @ SRGB_TO_XYZ.T / WHITE
    d = 6.0 / 29.0
    f = np.where(xyz > d ** 3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0)
    return np.column_stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])])


def srgb_decode(u8: np.ndarray) -> np.ndarray:
    x = np.asarray(u8, np.float64) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _irradiance(room, q: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the camera model lights a surface point with: (E with every light's hard shadow, E
    without shadows, the ambient part alone), (N, 3) each."""
    from quake_addon.scanner.sensors.camera_model import CameraModelParams, WideAngleCamera
    cam = types.SimpleNamespace(params=CameraModelParams())
    amb = np.broadcast_to(WideAngleCamera.ambient_irradiance(cam, room), (len(q), 3)).astype(np.float64).copy()
    E, E_open = amb.copy(), amb.copy()
    soa_p, soa_n = np.ascontiguousarray(q.T, np.float32), np.ascontiguousarray(n.T, np.float32)
    for light in room.lights:
        e = WideAngleCamera._light_irradiance(light, soa_p, soa_n).astype(np.float64)
        lp = np.asarray(light.position, np.float64)
        o = q + 2e-3 * n
        v = lp - o
        dist = np.linalg.norm(v, axis=1)
        hits = room.cast(o, v / dist[:, None], with_albedo=False)
        blocked = (hits.t < dist - 3e-3 - 1e-3 * dist) & ~hits.emissive
        colour = np.asarray(light.colour, np.float64)[None, :]
        E += (e * ~blocked)[:, None] * colour
        E_open += e[:, None] * colour
    return E, E_open, amb


def shell_truth(st, room, world_from_recon: np.ndarray, camera_world: dict, free_range_m: float = 1.0) -> dict:
    """Per texel of ``st`` (in the order of ``st.points``): ``q`` (world point), ``albedo`` and
    ``hit_shell`` (the room's surface there, ray-cast from 5 cm in front of it), ``E`` (irradiance
    with shadows), ``E_open`` (without), ``E_ambient`` (the ambient part), ``emissive`` (a window
    pane or lamp there), ``free`` (no object in front of the surface: straight up from a floor
    texel to the ceiling, ``free_range_m`` for walls and ceiling), ``source_furniture`` (the ray
    from the true camera centre of the texel's source scan meets an object first), ``part``,
    ``inpainted``."""
    X = np.asarray(world_from_recon, np.float64)
    q = apply_transform(X, st.points)
    n_room = np.zeros_like(st.points)
    part = st.part[st.rows, st.cols]
    # normals of the shell parts in the room frame: floor up, ceiling down, walls into the room
    face = np.zeros(len(part), np.int64)
    fn = np.cross(st.vertices[st.faces[:, 1]] - st.vertices[st.faces[:, 0]],
                  st.vertices[st.faces[:, 2]] - st.vertices[st.faces[:, 0]])
    fn /= np.linalg.norm(fn, axis=1)[:, None]
    for p in np.unique(part):
        face[part == p] = np.flatnonzero(st.face_part == p)[0]
    n_room = fn[face]
    n = transform_normals(X, n_room)
    front = room.cast(q + 0.05 * n, -n)
    hit_shell = (front.object_index == -1) & np.isfinite(front.t)
    # the true surface point (the frame is a few millimetres off: a ray from q itself may start
    # behind the true wall and be blocked by it)
    surf = np.where((hit_shell & (np.abs(front.t - 0.05) < 0.05))[:, None], front.point, q)
    up = room.cast(surf + 2e-3 * n, n, with_albedo=False)
    rng = np.where(part == st.floor_part, np.inf, free_range_m)
    free = ~((up.object_index >= 0) & (up.t < rng))
    src = st.source[st.rows, st.cols]
    source_furniture = np.zeros(len(q), bool)
    for k, name in enumerate(st.scan_names):
        sel = src == k
        if not sel.any():
            continue
        c = np.asarray(camera_world[name], np.float64)
        v = q[sel] - c
        d = np.linalg.norm(v, axis=1)
        h = room.cast(c, v / d[:, None], with_albedo=False)
        source_furniture[sel] = (h.object_index >= 0) & (h.t < d - 0.02)
    E, E_open, E_amb = _irradiance(room, surf, n)
    return {"q": q, "n": n, "albedo": front.albedo.astype(np.float64), "hit_shell": hit_shell,
            "emissive": np.asarray(front.emissive, bool),
            "E": E, "E_open": E_open, "E_ambient": E_amb, "free": free, "source_furniture": source_furniture,
            "part": part,
            "inpainted": st.inpainted[st.rows, st.cols]}


def fit_exposure(st, truth: dict, parts) -> np.ndarray | None:
    """Per-channel factor k with texture ≈ k · albedo · E / π, fitted (median) on the texels of
    ``parts`` that show their own surface (free, the source sees the shell, not inpainted); None
    when no such texel is bright enough to fit on (a room without lamps photographs black)."""
    c = srgb_decode(st.texture[st.rows, st.cols])
    ref = (np.isin(truth["part"], list(parts)) & truth["free"] & truth["hit_shell"] & ~truth["source_furniture"]
           & ~truth["inpainted"] & (np.asarray(truth["E"]).min(axis=1) > 0))
    pred = truth["albedo"][ref] * truth["E"][ref] / math.pi
    ok = (pred > 1e-4).all(axis=1) & (c[ref] > 0.01).all(axis=1)
    if not ok.any():
        return None
    return np.median(c[ref][ok] / pred[ok], axis=0)


def _fit_scale(c: np.ndarray, base: np.ndarray, extra: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The t in [lo, hi] for which base + t · extra is closest to c (least squares per row)."""
    r = c - base
    t = np.einsum("ij,ij->i", r, extra) / np.maximum(np.einsum("ij,ij->i", extra, extra), 1e-12)
    return np.clip(t, lo, hi)


def furniture_colour(colour_u8: np.ndarray, albedo, E_shadow, E_open, k, furniture_rgb, tau: float | None = None,
                     reference: np.ndarray | None = None):
    """Which texels have a furniture colour, and the threshold used.

    Expected floor colour: k · albedo · E / π (k the texture's own exposure, E the camera model's
    irradiance) with E anywhere between its value with every light's shadow (``E_shadow``, the
    ambient alone where a light is blocked) and without shadows (``E_open``): a shadow that the
    inpainting removed or kept is the floor's own colour.  A furniture material m is expected as
    s · k · rgb_m · E_open / π with the brightness s in [0.1, 1.5] that fits best (the furniture
    surface the camera saw there faces elsewhere).  A texel has a furniture colour when its CIELAB
    distance ΔE to the floor exceeds ``tau`` (default: the 99th percentile of that distance over
    ``reference``, the floor's own reproduction noise) and some furniture material is closer.
    """
    c = srgb_decode(colour_u8)
    lab_c = cielab(c)
    F0 = k * albedo * np.minimum(E_shadow, E_open) / math.pi
    dF = k * albedo * np.maximum(E_open - E_shadow, 0.0) / math.pi
    t = _fit_scale(c, F0, dF, 0.0, 1.0)
    d_floor = np.linalg.norm(lab_c - cielab(F0 + t[:, None] * dF), axis=1)
    if tau is None:
        tau = float(np.percentile(d_floor[reference], 99)) if reference is not None and reference.any() else 10.0
    d_furn = np.full(len(c), np.inf)
    zero = np.zeros_like(c)
    for rgb in furniture_rgb:
        b = k * np.asarray(rgb)[None, :] * E_open / math.pi
        s = _fit_scale(c, zero, b, 0.1, 1.5)
        d_furn = np.minimum(d_furn, np.linalg.norm(lab_c - cielab(s[:, None] * b), axis=1))
    return (d_floor > tau) & (d_furn < d_floor), tau


def furniture_materials(room) -> list:
    seen, out = set(), []
    for o in room.objects:
        for p in o.parts:
            m = p.material
            if not m.emissive and m.name not in seen:
                seen.add(m.name)
                out.append(tuple(m.rgb))
    return out


def part_measure(st, truth: dict, room, k, parts=None, near_m: float = 0.5) -> dict:
    """The brief's figure for the shell ``parts`` (default: the floor).  Among the truly free texels
    (nothing in front of them: on the floor nothing above), the fraction with a furniture colour
    before (``texture_raw``) and after inpainting (``texture``), over all of them and over those
    within ``near_m`` of a texel that is not free; the same for the occluded texels (``occluded_*``:
    furniture in front, what inpainting replaces by the surface's own look); ``colour_reference``:
    the measure's own false positives, on free texels farther than 0.3 m from any occluded one; and
    the geometric version: free texels whose source ray meets furniture (``geometric_raw``), and of
    those the fraction not inpainted (``geometric_kept``)."""
    from scipy.ndimage import distance_transform_edt
    parts = [st.floor_part] if parts is None else list(parts)
    sel = np.isin(truth["part"], parts) & truth["hit_shell"] & ~truth["emissive"]
    free = truth["free"] & sel
    grid = np.zeros(st.part.shape, bool)
    occl = sel & ~truth["free"]
    grid[st.rows[occl], st.cols[occl]] = True
    dist = distance_transform_edt(~grid) * st.texel_m if grid.any() else np.full(st.part.shape, np.inf)
    d = dist[st.rows, st.cols]
    near = free & (d <= near_m)
    ref = free & (d > 0.3) & ~truth["source_furniture"] & ~truth["inpainted"]
    furn = furniture_materials(room)
    args = (truth["albedo"][sel], truth["E"][sel], truth["E_open"][sel], k, furn)
    raw, tau = furniture_colour(st.texture_raw[st.rows[sel], st.cols[sel]], *args, reference=ref[sel])
    fin, _ = furniture_colour(st.texture[st.rows[sel], st.cols[sel]], *args, tau=tau)
    f_free, f_near, f_occl = free[sel], near[sel], occl[sel]
    sf = truth["source_furniture"][sel]
    kept = sf & ~truth["inpainted"][sel]

    def frac(a, m):
        return float(a[m].mean()) if m.any() else 0.0

    return {"free_texels": int(f_free.sum()), "near_texels": int(f_near.sum()), "occluded_texels": int(f_occl.sum()),
            "tau": tau, "colour_reference": frac(fin, ref[sel]),
            "colour_raw": frac(raw, f_free), "colour_final": frac(fin, f_free),
            "colour_raw_near": frac(raw, f_near), "colour_final_near": frac(fin, f_near),
            "occluded_colour_raw": frac(raw, f_occl), "occluded_colour_final": frac(fin, f_occl),
            "geometric_raw": frac(sf, f_free), "geometric_kept": frac(kept, f_free),
            "geometric_raw_near": frac(sf, f_near), "geometric_kept_near": frac(kept, f_near)}


def recon_inputs(recon_dir, clouds_dir):
    """(scans, room_from_base per scan, polygon, height) of a reconstruction up to the frame."""
    from .room_frame import RoomFrame
    from .scan_alignment import AlignmentResult
    a = AlignmentResult.from_dict(json.loads(Path(recon_dir, "recon", "align.json").read_text())["result"])
    f = RoomFrame.from_dict(json.loads(Path(recon_dir, "recon", "frame.json").read_text())["result"])
    scans = load_scan_inputs([clouds_dir])
    if [s.name for s in scans] != list(a.names):
        raise ValueError("the clouds are not the scans this reconstruction was made from")
    return scans, [f.room_from_aligned @ P for P in a.poses], f.polygon, f.height


def world_truth(st, scans, poses, clouds_dir, room_json) -> tuple:
    """(room, world_from_recon, true camera centres) for :func:`shell_truth`."""
    from ..scanner.world import build_room, load_room_spec
    from .evaluation import frame_alignment, true_spot_poses
    truth = true_spot_poses(clouds_dir)
    X = frame_alignment({s.name: T for s, T in zip(scans, poses)}, truth)
    cams = {s.name: apply_transform(truth[s.name], np.asarray(s.panorama["centre"], float)[None])[0] for s in scans}
    return build_room(load_room_spec(room_json)), X, cams


def floor_furniture_colour(recon_dir, clouds_dir, room_json, params=None) -> dict:
    """:func:`part_measure` of a reconstruction's floor: the shell textured again from its poses and
    frame (``params``: :class:`~.shell_texture.ShellTextureParams`), measured against the truth;
    ``measurable`` False (with the ``reason``) when :func:`fit_exposure` finds nothing to fit on."""
    from .shell_texture import ShellTextureParams, texture_shell
    scans, poses, polygon, height = recon_inputs(recon_dir, clouds_dir)
    st = texture_shell(scans, poses, polygon, height, params or ShellTextureParams())
    room, X, cams = world_truth(st, scans, poses, clouds_dir, room_json)
    truth = shell_truth(st, room, X, cams)
    k = fit_exposure(st, truth, [st.floor_part])
    if k is None:                       # nothing to tell a furniture colour by: not measured, not 0 %
        return {"measurable": False, "reason": "no free floor texel bright enough to fit the exposure (no lamp)",
                "free_texels": int(np.count_nonzero(truth["free"] & (truth["part"] == st.floor_part)
                                                    & truth["hit_shell"] & ~truth["emissive"]))}
    return {"measurable": True, **part_measure(st, truth, room, k)}
