"""Scan preprocessing of a whole session: panorama, filtered range grid, point cloud (thesis 3.2.2-3.2.3).

:func:`preprocess_session` turns every complete spot of a scan session
(``docs/scan_session.md``) into the inputs of the reconstruction (thesis 3.3), one folder per
spot under ``out_dir/<spot>/``:

``panorama.png`` / ``panorama.npz``
    The stitched equirectangular image (:mod:`.panorama`, thesis 3.2.2): 8-bit sRGB, and float32
    linear RGB with the coverage and saturation masks, α_i, the panorama centre.  Base frame,
    the ``equirect_directions`` convention (column 0 at azimuth 180°, row 0 up, width = 2 x height).
``cloud.ply`` (and ``cloud_world.ply``)
    Binary PLY (point, normal, colour, scanline, step) of the filtered LRF grid (thesis 3.2.3):
    ``cloud.ply`` in the spot's *scanner-base frame* (origin on the rotation axis at the LRF's
    height, tilt not removed) — what the real scanner gives, since its pose is unknown until the
    alignment (3.3.2) finds it.  Sessions that know the true pose (emulated ones: spot meta
    ``pose_truth``) also get ``cloud_world.ply``, the same points moved into the world by
    world-from-base (recorded in ``spot.json``), for ground-truth checks.  Normals face the
    scanner; colours are looked up in the panorama along each point's direction from the
    panorama centre (points in the unseen polar caps take the nearest covered row's colour and are
    flagged in ``range_grid.npz``).  For a full turn only the front half-plane (beam angle α >= 0)
    goes into the cloud by default: the back half sees the same directions from the same centre
    half a turn later, a duplicate (``cloud_half="both"`` keeps it).
``range_grid.npz``
    The native scanline x step grid, never resampled: filtered ranges (mm, float32), the valid
    mask, Eq. 3.4 normals and their mask, colours and their coverage flag, head angles, intensity.
``distance.png``, ``intensity.png``, ``normals.png``
    Equirectangular views for display only (nearest lookup, ``equirect_view``; thesis Figs.
    3.17, 3.19, 3.20); brightness proportional to distance, to intensity; normals XYZ -> RGB.
``metrics.json``
    Figures of the stages (timings, α and their residual, seam visibility before/after, valid
    fractions) and, for sessions with a ground truth (``room.json`` + ``pose_truth``), the truth
    comparisons: normal angle errors raw/filtered on planar surfaces, range errors, edge migration,
    panorama colour error before/after compensation, parallax misregistration with and without the
    depth-aware warp.
``spot.json``
    Written last: the marker that the spot is done, with the input fingerprint, the parameters,
    the file list, the pose, the counts.

Idempotent and incremental: a spot whose ``spot.json`` carries the fingerprint of the current
inputs — content hashes of ``scanlines.npz``, every frame's PNG and JSON, ``calibration.json``,
the spot meta, the parameters and :data:`PIPELINE_VERSION` — and whose files are all present is
skipped.  Every file is written to a temporary name and renamed (``quake_addon.atomic``), the old
``spot.json`` is removed before a spot is redone and the new one written last, so an interrupted
run leaves complete files only and that spot is redone next time; leftover temporaries of a
killed run are removed.  A lock file serialises concurrent runs on one ``out_dir``.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import fcntl
import functools
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from ...atomic import atomic_path, json_safe, remove_stale_temporaries, write_json_atomic
from ...errors import QuakeError
from .normals import grid_normals, normal_angle_errors, normal_image
from .panorama import (PanoramaParams, colour_error, distance_image, fill_uncovered, panorama_centre,
                       parallax_misregistration, sample_panorama, save_panorama, stitch_panorama, truth_equirect)
from .point_cloud import PointCloud, from_grid, read_point_cloud, write_ply
from .range_geometry import (beam_directions, equirect_view, front_half_mask, grid_points, is_full_turn,
                             ray_origins, spot_pose_matrix)
from .trilateral_filter import edge_migration, filter_ranges_mm, range_errors

__all__ = ["PIPELINE_VERSION", "PreprocessError", "PreprocessParams", "preprocess_session", "preprocess_spot",
           "intensity_noise",
           "spot_fingerprint", "load_preprocessed_spot", "PreprocessedSpot", "load_clouds", "stderr_progress"]

#: Bump when the outputs change for the same inputs: every spot is then redone.
PIPELINE_VERSION = 1
OUT_FORMAT = "quake-preprocessed-spot"
ARTIFACTS = ("panorama.png", "panorama.npz", "cloud.ply", "range_grid.npz", "distance.png", "intensity.png",
             "normals.png", "metrics.json")


class PreprocessError(QuakeError):
    """A session cannot be preprocessed, or preprocessed output is missing or unusable."""


@dataclasses.dataclass(frozen=True)
class PreprocessParams:
    """Every parameter that changes the output (all of them enter the fingerprint).

    Filter (thesis 3.2.3, "3 px, 0.2 m, 100" for intensities in [0, 2^15]): ``spatial_sigma_px``,
    ``distance_sigma_m``, ``intensity_sigma``, ``filter_order`` (1: weighted plane, 0: weighted
    mean; see :func:`~quake_addon.scanner.preprocess.trilateral_filter.trilateral_filter`).
    ``intensity_noise_factor`` κ: the intensity term's σ actually used is
    ``max(intensity_sigma, κ · σ̂_R)``, σ̂_R the intensity noise estimated from the scan
    (:func:`intensity_noise`).  Why: the thesis' 100 presumes intensity noise well below 100
    counts; the UTM-30LX model has 3 % multiplicative noise (~300 counts on a wall at 1 m), and with
    σ = 100 almost every neighbour's weight underflows (exp(−(√2·300)² / 2·100²) = e⁻⁹), so the
    filter hardly smooths: median normal error 12.6° on the tiny room's walls against 2.6° with
    κ = 4 (σ ≈ 1100; a noise-only difference then keeps ~94 % weight while a material edge of a few
    thousand counts is still cut).  Where the noise is below 100/κ this is exactly the thesis
    filter; κ = 0 forces it.
    Panorama (3.2.2): ``panorama_height`` and the other :class:`PanoramaParams` via ``panorama``
    (a dict of fields); ``depth_aware`` warps with the LRF distances (parallax correction).
    Cloud: ``cloud_half`` "front" (default) or "both" for a full turn.  Views: ``view_height``
    rows of the display-only equirect views.
    """

    panorama_height: int = 1024
    spatial_sigma_px: float = 3.0
    distance_sigma_m: float = 0.2
    intensity_sigma: float = 100.0
    intensity_noise_factor: float = 4.0
    filter_order: int = 1
    depth_aware: bool = True
    cloud_half: str = "front"
    view_height: int = 720
    panorama: tuple = ()          # ((field, value), ...) extra PanoramaParams fields

    def __post_init__(self):
        if self.cloud_half not in ("front", "both"):
            raise ValueError(f"cloud_half must be 'front' or 'both', got {self.cloud_half!r}")

    def panorama_params(self) -> PanoramaParams:
        return PanoramaParams(height=int(self.panorama_height), **dict(self.panorama))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["panorama"] = {k: v for k, v in self.panorama}
        return d


def intensity_noise(intensity, valid) -> float:
    """Robust estimate of the intensity image's per-pixel noise (counts).

    1.4826 · median |R(s+1) − R(s)| / √2 over neighbouring valid steps: neighbouring beams
    (0.25° apart) mostly see the same surface, so their difference is noise; the median ignores
    the edges.
    """
    R = np.asarray(intensity, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    ok = v[:, 1:] & v[:, :-1]
    if not ok.any():
        return 0.0
    d = np.abs(R[:, 1:] - R[:, :-1])[ok]
    return float(1.4826 * np.median(d) / math.sqrt(2.0))


def stderr_progress(line: str) -> None:
    """Default progress sink: one line per stage per spot on stderr."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


# ------------------------------------------------------------------------------- fingerprint
def _hash_file(h, path: Path) -> None:
    with open(path, "rb") as fh:
        while True:
            block = fh.read(1 << 20)
            if not block:
                break
            h.update(block)


def spot_fingerprint(session_dir, spot: str, params: PreprocessParams, *, with_truth: bool = False) -> str:
    """Hash of everything a spot's output depends on (module docstring)."""
    session_dir = Path(session_dir)
    folder = session_dir / "spots" / spot
    h = hashlib.sha256()
    h.update(json.dumps({"version": PIPELINE_VERSION, "params": params.to_dict(), "truth": with_truth},
                        sort_keys=True).encode())
    info = json.loads((folder / "spot.json").read_text(encoding="utf-8"))
    h.update(json.dumps(info.get("meta", {}), sort_keys=True, default=str).encode())
    cal_name = json.loads((session_dir / "session.json").read_text(encoding="utf-8")).get(
        "calibration", "calibration.json")
    for p in [session_dir / cal_name, folder / "scanlines.npz"]:
        h.update(p.name.encode())
        _hash_file(h, p)
    for meta in sorted((folder / "frames").glob("frame_*.json")):
        png = meta.with_suffix(".png")
        if png.exists():
            for p in (png, meta):
                h.update(p.name.encode())
                _hash_file(h, p)
    if with_truth and (session_dir / "room.json").exists():
        _hash_file(h, session_dir / "room.json")
    return h.hexdigest()


# ---------------------------------------------------------------------------------- helpers
def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _write_png(path: Path, rgb_or_gray: np.ndarray) -> None:
    import cv2
    img = np.ascontiguousarray(rgb_or_gray)
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise PreprocessError("PNG encoding failed", path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def _write_npz(path: Path, **arrays) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _scaled8(values: np.ndarray, valid: np.ndarray, top_percentile: float = 99.5) -> np.ndarray:
    """Grey image, brightness proportional to the value (0 -> black, the top percentile -> white)."""
    v = np.asarray(values, dtype=np.float64)
    ok = valid & np.isfinite(v)
    top = float(np.percentile(v[ok], top_percentile)) if ok.any() else 1.0
    out = np.zeros(v.shape, np.uint8)
    out[ok] = np.clip(np.rint(v[ok] / max(top, 1e-12) * 255.0), 0, 255).astype(np.uint8)
    return out


def _pose_dict(pose_truth: dict | None) -> dict | None:
    """``pose_truth`` (location, yaw, tilt_roll, tilt_pitch) as ``spot_pose_matrix`` reads it."""
    if not pose_truth:
        return None
    return {"location": pose_truth["location"], "yaw": float(pose_truth.get("yaw", 0.0)),
            "roll": float(pose_truth.get("tilt_roll", pose_truth.get("roll", 0.0))),
            "pitch": float(pose_truth.get("tilt_pitch", pose_truth.get("pitch", 0.0)))}


def _world_spot(name: str, pose_truth: dict):
    from ..world.generator import ScanSpot
    return ScanSpot(name, tuple(float(v) for v in pose_truth["location"]), float(pose_truth.get("yaw", 0.0)),
                    float(pose_truth.get("tilt_roll", 0.0)), float(pose_truth.get("tilt_pitch", 0.0)))


def _corr(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


# ---------------------------------------------------------------------------------- one spot
def preprocess_spot(session_dir, spot_name: str, out_folder, params: PreprocessParams, *,
                    truth_room=None, progress: Callable[[str], None] | None = None, fingerprint: str | None = None) -> dict:
    """Preprocess one complete spot into ``out_folder`` (no skip check; see :func:`preprocess_session`).

    ``truth_room``: the session's virtual room (``VirtualRoom``) for the ground-truth metrics, or None.
    Returns the spot's summary (points, seconds, metrics).
    """
    from ..calibration import load_calibration
    from ..session import load_spot

    session_dir, out = Path(session_dir), Path(out_folder)
    say = progress or (lambda _line: None)
    t_all = time.perf_counter()
    secs: dict[str, float] = {}

    def stage(name, t0):
        secs[name] = round(time.perf_counter() - t0, 3)
        say(f"preprocess {spot_name}: {name} {secs[name]:.1f} s")

    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    (out / "spot.json").unlink(missing_ok=True)          # not done until the new spot.json exists

    t0 = time.perf_counter()
    scan = load_spot(session_dir, spot_name)
    sj = json.loads((session_dir / "session.json").read_text(encoding="utf-8"))
    cal = load_calibration(session_dir / sj.get("calibration", "calibration.json"))
    psi = np.radians(np.asarray(scan.head_angle_deg, dtype=np.float64))
    full = is_full_turn(psi)
    lrf_offset = np.asarray(cal.lrf.offset_m, dtype=np.float64)
    pose = _pose_dict(scan.meta.get("pose_truth"))
    stage("load", t0)

    # -- thesis 3.2.3: trilateral filter on the native grid, guided by the intensity image
    t0 = time.perf_counter()
    noise_r = intensity_noise(scan.intensity, scan.ranges_mm >= cal.lrf.dmin_mm)
    sigma_r = max(float(params.intensity_sigma), float(params.intensity_noise_factor) * noise_r)
    filt_mm = filter_ranges_mm(scan.ranges_mm, scan.intensity, dmin_mm=cal.lrf.dmin_mm,
                               spatial_sigma_px=params.spatial_sigma_px, distance_sigma_m=params.distance_sigma_m,
                               intensity_sigma=sigma_r, order=params.filter_order, wrap_rows=full)
    stage("filter", t0)

    t0 = time.perf_counter()
    P, valid = grid_points(filt_mm, psi, None, lrf_offset, dmin_mm=cal.lrf.dmin_mm)
    origins = ray_origins(psi, None, lrf_offset)
    N, n_ok = grid_normals(P, valid, origins, wrap_rows=full)
    stage("normals", t0)

    # -- thesis 3.2.2: panorama, depth-aware with the LRF distances from the panorama centre
    t0 = time.perf_counter()
    pparams = params.panorama_params()
    centre = panorama_centre(cal)
    dist_img = distance_image(P, valid, centre) if params.depth_aware else None
    pano = stitch_panorama(scan.frames, cal, pparams, distance=dist_img, keep_uncompensated=truth_room is not None)
    stage("panorama", t0)

    t0 = time.perf_counter()
    srgb = pano.srgb8()
    colours, covered = sample_panorama(fill_uncovered(srgb, pano.coverage), P, centre, coverage=pano.coverage)
    keep = valid & (front_half_mask(psi, P.shape[1]) if params.cloud_half == "front" else True)
    cloud = from_grid(P, keep, N, colours)
    M = spot_pose_matrix(pose) if pose else None
    comment = f"quake preprocessed spot {spot_name}; frame scanner-base; normals face the scanner"
    write_ply(cloud, out / "cloud.ply", comment=comment)
    if M is not None:
        cw = PointCloud(cloud.points @ M[:3, :3].T + M[:3, 3], cloud.colors,
                        (cloud.normals.astype(np.float64) @ M[:3, :3].T).astype(np.float32), None,
                        cloud.scanline, cloud.step)
        write_ply(cw, out / "cloud_world.ply", comment=f"quake preprocessed spot {spot_name}; frame world (pose_truth)")
    stage("cloud", t0)

    t0 = time.perf_counter()
    save_panorama(pano, out / "panorama.png", out / "panorama.npz")
    _write_npz(out / "range_grid.npz", ranges_mm=filt_mm.astype(np.float32), valid=valid,
               normals=N.astype(np.float32), normals_valid=n_ok, colors=colours.astype(np.uint8),
               colour_covered=covered, head_angle_deg=np.asarray(scan.head_angle_deg, dtype=np.float64),
               intensity=np.asarray(scan.intensity, dtype=np.int32), lrf_offset=lrf_offset,
               cloud_mask=keep, world_from_base=(M if M is not None else np.full((4, 4), np.nan)))
    vh = int(params.view_height)
    dist_m = np.where(valid, filt_mm * 1e-3, np.nan)
    _write_png(out / "distance.png", equirect_view(_scaled8(dist_m, valid), psi, 2 * vh, vh))
    _write_png(out / "intensity.png", equirect_view(_scaled8(scan.intensity, valid), psi, 2 * vh, vh))
    _write_png(out / "normals.png", equirect_view(normal_image(N, n_ok), psi, 2 * vh, vh))
    stage("write", t0)

    core_seconds = round(time.perf_counter() - t_all, 3)
    psum = pano.summary()
    inv_eg = 1.0 / (pano.frame_exposure[:, None] * pano.frame_wb_gains)
    metrics = {
        "spot": spot_name, "points": len(cloud), "grid": list(P.shape[:2]), "full_turn": full,
        "valid_fraction": float(valid.mean()), "normals_valid_fraction": float(n_ok[valid].mean()) if valid.any() else 0.0,
        "colour_covered_fraction": float(covered[keep].mean()) if keep.any() else 0.0,
        "filter": {"spatial_sigma_px": params.spatial_sigma_px, "distance_sigma_m": params.distance_sigma_m,
                   "intensity_sigma": params.intensity_sigma, "intensity_noise_estimate": noise_r,
                   "intensity_sigma_used": sigma_r, "order": params.filter_order},
        "panorama": psum,
        "alpha_vs_inverse_exposure_gain_r": [_corr(pano.alpha[:, c], inv_eg[:, c]) for c in range(3)],
        "seconds": dict(secs, core=core_seconds),
    }
    if truth_room is not None and scan.meta.get("pose_truth"):
        t0 = time.perf_counter()
        metrics["truth"] = _truth_metrics(truth_room, scan, cal, psi, lrf_offset, P, valid, N, filt_mm, pano,
                                          dist_img, full)
        stage("truth", t0)
        metrics["seconds"]["truth"] = secs["truth"]
    metrics["seconds"]["total"] = round(time.perf_counter() - t_all, 3)
    write_json_atomic(out / "metrics.json", json_safe(metrics))

    files = list(ARTIFACTS) + (["cloud_world.ply"] if M is not None else [])
    info = {"format": OUT_FORMAT, "version": PIPELINE_VERSION, "spot": spot_name, "status": "complete",
            "fingerprint": fingerprint, "params": params.to_dict(), "files": files,
            "frame": "scanner-base", "world_from_base": M.tolist() if M is not None else None,
            "pose_truth": scan.meta.get("pose_truth"),
            "panorama": {"width": pano.width, "height": pano.height, "centre_base_m": pano.centre.tolist(),
                         "convention": "equirect_directions: column 0 azimuth 180 deg, azimuth decreasing to the "
                                       "right, row 0 elevation +90 deg; base frame"},
            "points": len(cloud), "seconds": metrics["seconds"], "completed_at": _now()}
    write_json_atomic(out / "spot.json", json_safe(info))
    say(f"preprocess {spot_name}: done, {len(cloud)} points, {metrics['seconds']['total']:.1f} s")
    return {"spot": spot_name, "skipped": False, "points": len(cloud), "seconds": metrics["seconds"]["total"],
            "metrics": metrics}


def _truth_metrics(room, scan, cal, psi, lrf_offset, P, valid, N, filt_mm, pano, dist_img, full) -> dict:
    """Ground-truth comparisons of an emulated spot (module docstring; thesis Figs. 3.16-3.20)."""
    pose = _pose_dict(scan.meta["pose_truth"])
    M = spot_pose_matrix(pose)
    R, t = M[:3, :3], M[:3, 3]
    K, S = P.shape[:2]
    d_base = beam_directions(psi, S)
    o_base = ray_origins(psi, None, lrf_offset)
    o_world = o_base @ R.T + t
    hits = room.cast(np.repeat(o_world, S, axis=0), (d_base.reshape(-1, 3) @ R.T), with_albedo=False)
    t_true = np.asarray(hits.t, dtype=np.float64).reshape(K, S)
    hit = np.isfinite(t_true)
    obj = np.asarray(hits.object_index).reshape(K, S)
    n_true = (np.asarray(hits.normal, dtype=np.float64).reshape(K, S, 3)) @ R      # world -> base
    P_true = o_base[:, None, :] + t_true[..., None] * d_base
    raw_valid = scan.ranges_mm >= cal.lrf.dmin_mm
    P_raw, _ = grid_points(scan.ranges_mm, psi, None, lrf_offset, dmin_mm=cal.lrf.dmin_mm)
    N_raw, _ = grid_normals(P_raw, raw_valid, o_base, wrap_rows=full)
    planar = _planar_mask(obj, n_true, hit, wrap_rows=full)
    e_f = normal_angle_errors(N, n_true, planar & valid)
    e_r = normal_angle_errors(N_raw, n_true, planar & raw_valid)

    def stats(e):
        return {"n": int(e.size), "median_deg": float(np.median(e)) if e.size else None,
                "mean_deg": float(e.mean()) if e.size else None,
                "p95_deg": float(np.percentile(e, 95)) if e.size else None}

    dist_f = np.where(valid, filt_mm, np.nan)
    dist_r = np.where(raw_valid, scan.ranges_mm.astype(np.float64), np.nan)
    ids = np.where(hit, obj + 10, -1)      # edge_migration: ids >= 0 for surfaces, < 0 for misses
    out = {
        "normals_planar_filtered": stats(e_f), "normals_planar_raw": stats(e_r),
        "range_error_filtered_mm": range_errors(dist_f, t_true * 1e3, valid & hit),
        "range_error_raw_mm": range_errors(dist_r, t_true * 1e3, raw_valid & hit),
        "range_error_planar_filtered_mm": range_errors(dist_f, t_true * 1e3, valid & planar),
        "range_error_planar_raw_mm": range_errors(dist_r, t_true * 1e3, raw_valid & planar),
        "edge_migration_filtered": edge_migration(P, ids, P_true, valid, origin=o_base.mean(axis=0)),
        "edge_migration_raw": edge_migration(P_raw, ids, P_true, raw_valid, origin=o_base.mean(axis=0)),
    }
    # panorama: radiance truth from the panorama centre, same lighting model as the camera
    geo_rows = _rows_of_interest(pano)
    tr = truth_equirect(room, _world_spot(scan.name, scan.meta["pose_truth"]), cal, pano.height, rows=geo_rows)
    mask = pano.coverage & ~pano.saturated & ~tr["emissive"] & np.isfinite(tr["distance"])
    out["panorama_colour_error_after"] = colour_error(pano.linear, tr["radiance"], mask)
    if pano.linear_uncompensated is not None:
        out["panorama_colour_error_before"] = colour_error(pano.linear_uncompensated, tr["radiance"], mask)
    out["panorama_misregistration_direction_only"] = parallax_misregistration(
        cal, pano.head_angles_deg, pano.height, tr["distance"], None, pano.params)
    if dist_img is not None:
        out["panorama_misregistration_depth_aware"] = parallax_misregistration(
            cal, pano.head_angles_deg, pano.height, tr["distance"], dist_img, pano.params)
    return out


def _planar_mask(obj, n_true, hit, *, radius: int = 3, max_angle_deg: float = 2.0,
                 wrap_rows: bool = False) -> np.ndarray:
    """Pixels on the room shell (walls, floor, ceiling) whose whole (2r+1)² window lies on the same
    plane: same object, true normals within ``max_angle_deg`` — "planar surfaces", away from
    corners and from the edges of furniture (where Eq. 3.4 mixes surfaces by construction)."""
    K, S = obj.shape
    ok = hit & (obj == -1)
    cos_max = math.cos(math.radians(max_angle_deg))
    n = np.where(hit[..., None], n_true, 0.0)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dy == 0 and dx == 0:
                continue
            on = np.roll(n, (-dy, -dx), axis=(0, 1))
            oo = np.roll(ok, (-dy, -dx), axis=(0, 1))
            same = oo & (np.einsum("ijk,ijk->ij", n, on) >= cos_max)
            # rolled-in values across the grid's ends are not neighbours (rows: unless a full turn)
            if dx > 0:
                same[:, S - dx:] = False
            elif dx < 0:
                same[:, :-dx] = False
            if not wrap_rows:
                if dy > 0:
                    same[K - dy:] = False
                elif dy < 0:
                    same[:-dy] = False
            ok &= same
    return ok


def _rows_of_interest(pano) -> tuple[int, int]:
    rows = np.nonzero(pano.coverage.any(axis=1))[0]
    return (int(rows[0]), int(rows[-1]) + 1) if rows.size else (0, pano.height)


# ---------------------------------------------------------------------------------- session
def _is_done(folder: Path, fingerprint: str) -> bool:
    sj = folder / "spot.json"
    if not sj.exists():
        return False
    try:
        info = json.loads(sj.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    if info.get("status") != "complete" or info.get("fingerprint") != fingerprint:
        return False
    return all((folder / f).exists() for f in info.get("files", ARTIFACTS))


@functools.lru_cache(maxsize=2)
def _truth_room(room_json: str, mtime_ns: int):
    from ..world import build_room, load_room_spec
    return build_room(load_room_spec(room_json))


def preprocess_session(session_dir, out_dir, spots: Iterable[str] | None = None, *, panorama_height: int = 1024,
                       spatial_sigma_px: float = 3.0, distance_sigma_m: float = 0.2, intensity_sigma: float = 100.0,
                       intensity_noise_factor: float = 4.0, filter_order: int = 1, depth_aware: bool = True, cloud_half: str = "front",
                       view_height: int = 720, panorama: dict | None = None, truth_metrics: bool | None = None,
                       force: bool = False, progress: Callable[[str], None] | None = stderr_progress) -> dict:
    """Preprocess the complete spots of a scan session into ``out_dir/<spot>/`` (module docstring).

    Parameters
    ----------
    session_dir : a scan session folder (``docs/scan_session.md``).
    out_dir : where the per-spot folders go (created).
    spots : names to process (default: every spot of ``session.json``; incomplete spots are then
        reported as skipped, while an incomplete spot named explicitly is an error).
    panorama_height : panorama rows (width 2x); thesis 3.2.2.
    spatial_sigma_px, distance_sigma_m, intensity_sigma : trilateral filter, thesis 3.2.3 (3 px,
        0.2 m, 100 on intensities in [0, 2^15]); ``filter_order`` 1 = weighted plane, 0 = mean.
    intensity_noise_factor : the intensity σ used is max(intensity_sigma, factor x the estimated
        intensity noise) (:class:`PreprocessParams`); 0 = the thesis value as it is.
    depth_aware : parallax-correcting warp with the LRF distances (:mod:`.panorama`).
    cloud_half : "front" (a full turn keeps the α >= 0 half-plane) or "both".
    view_height : rows of the display-only equirect views.
    panorama : extra :class:`~.panorama.PanoramaParams` fields (e.g. ``{"max_angle_deg": 60}``).
    truth_metrics : compare with the virtual room's ground truth; None = when the session has a
        ``room.json`` and the spot a ``pose_truth``.
    force : redo spots even when their fingerprint matches.
    progress : callable receiving one line per stage per spot (default: stderr); None for silence.

    Returns ``{"session", "out_dir", "spots": [{"spot", "skipped", "points", "seconds", "metrics"
    | "reason"}], "seconds"}``; the same summary is written to ``out_dir/summary.json``.
    """
    from ..session import ScanSession
    t0 = time.perf_counter()
    session_dir, out_dir = Path(session_dir), Path(out_dir)
    session = ScanSession.open(session_dir)
    names = list(session.info["spots"]) if spots is None else list(spots)
    params = PreprocessParams(panorama_height=int(panorama_height), spatial_sigma_px=float(spatial_sigma_px),
                              distance_sigma_m=float(distance_sigma_m), intensity_sigma=float(intensity_sigma),
                              intensity_noise_factor=float(intensity_noise_factor), filter_order=int(filter_order), depth_aware=bool(depth_aware), cloud_half=cloud_half,
                              view_height=int(view_height),
                              panorama=tuple(sorted((panorama or {}).items())))
    params.panorama_params()          # validate before any work
    room_json = session_dir / "room.json"
    want_truth = room_json.exists() if truth_metrics is None else bool(truth_metrics)
    if want_truth and not room_json.exists():
        raise PreprocessError("truth metrics need the session's room.json (emulated sessions only)", room_json)
    say = progress or (lambda _line: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    with open(out_dir / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)       # one run at a time per out_dir
        for name in names:
            status = session.spot_status(name)
            if status != "complete":
                if spots is not None:
                    raise PreprocessError(f"spot {name!r} is {status}; only complete spots can be preprocessed",
                                          session_dir / "spots" / name)
                say(f"preprocess {name}: skipped ({status})")
                results.append({"spot": name, "skipped": True, "reason": status})
                continue
            spot_meta = json.loads((session_dir / "spots" / name / "spot.json").read_text(encoding="utf-8"))
            truth_here = want_truth and bool(spot_meta.get("meta", {}).get("pose_truth"))
            t_fp = time.perf_counter()
            fp = spot_fingerprint(session_dir, name, params, with_truth=truth_here)
            folder = out_dir / name
            if not force and _is_done(folder, fp):
                say(f"preprocess {name}: up to date (fingerprint {fp[:12]}, checked in "
                    f"{time.perf_counter() - t_fp:.1f} s), skipped")
                info = json.loads((folder / "spot.json").read_text(encoding="utf-8"))
                metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
                results.append({"spot": name, "skipped": True, "reason": "up to date", "points": info.get("points"),
                                "seconds": 0.0, "metrics": metrics})
                continue
            room = _truth_room(str(room_json), room_json.stat().st_mtime_ns) if truth_here else None
            results.append(preprocess_spot(session_dir, name, folder, params, truth_room=room, progress=progress,
                                           fingerprint=fp))
        summary = {"session": str(session_dir), "out_dir": str(out_dir), "spots": results,
                   "seconds": round(time.perf_counter() - t0, 3)}
        write_json_atomic(out_dir / "summary.json", json_safe(summary))
    return summary


# ---------------------------------------------------------------------------------- loading
@dataclasses.dataclass
class PreprocessedSpot:
    """One spot's preprocessed output (read lazily): the reconstruction's input (thesis 3.3)."""

    name: str
    folder: Path
    info: dict
    metrics: dict

    @functools.cached_property
    def cloud(self) -> PointCloud:
        """The point cloud in the scanner-base frame."""
        return read_point_cloud(self.folder / "cloud.ply")

    @functools.cached_property
    def cloud_world(self) -> PointCloud | None:
        """The same points in the world frame (sessions with a true pose), else None."""
        p = self.folder / "cloud_world.ply"
        return read_point_cloud(p) if p.exists() else None

    @property
    def world_from_base(self) -> np.ndarray | None:
        m = self.info.get("world_from_base")
        return np.asarray(m, dtype=np.float64) if m is not None else None

    @functools.cached_property
    def panorama(self) -> dict:
        """``linear`` (H, 2H, 3) float32, ``coverage``, ``saturated``, ``alpha``, ``centre`` (base frame)."""
        with np.load(self.folder / "panorama.npz") as z:
            return {k: z[k] for k in z.files}

    @functools.cached_property
    def panorama_srgb(self) -> np.ndarray:
        import cv2
        img = cv2.imread(str(self.folder / "panorama.png"), cv2.IMREAD_COLOR)
        if img is None:
            raise PreprocessError("cannot read panorama.png", self.folder / "panorama.png")
        return img[..., ::-1].copy()

    @functools.cached_property
    def grid(self) -> dict:
        """The native range grid: ``ranges_mm``, ``valid``, ``normals``, ``colors``, ``head_angle_deg``, ..."""
        with np.load(self.folder / "range_grid.npz") as z:
            return {k: z[k] for k in z.files}


def load_preprocessed_spot(out_dir, spot: str) -> PreprocessedSpot:
    """A preprocessed spot of ``out_dir``; :class:`PreprocessError` when it is missing or unfinished."""
    folder = Path(out_dir) / spot
    sj = folder / "spot.json"
    if not sj.exists():
        raise PreprocessError(f"spot {spot!r} has not been preprocessed (or its run was interrupted); "
                              "run preprocessing again", folder)
    try:
        info = json.loads(sj.read_text(encoding="utf-8"))
        metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise PreprocessError(f"cannot read preprocessed spot ({exc})", folder) from None
    if info.get("format") != OUT_FORMAT or info.get("status") != "complete":
        raise PreprocessError("not a complete preprocessed spot", sj)
    if int(info.get("version", 0)) > PIPELINE_VERSION:
        raise PreprocessError(f"preprocessed with a newer version ({info.get('version')}); upgrade", sj)
    missing = [f for f in info.get("files", ARTIFACTS) if not (folder / f).exists()]
    if missing:
        raise PreprocessError(f"files missing: {', '.join(missing)}; run preprocessing again", folder)
    return PreprocessedSpot(name=spot, folder=folder, info=info, metrics=metrics)


def load_clouds(paths: Sequence, *, frame: str = "base") -> list[PointCloud]:
    """Point clouds from our PLYs, preprocessed spot folders and real scans (PCD / PLY) alike.

    Each path is a ``.ply`` or ``.pcd`` file (read by
    :func:`~quake_addon.scanner.preprocess.point_cloud.read_point_cloud`, the one code path for
    all point-cloud files), or a preprocessed spot folder, whose ``cloud.ply`` (``frame="base"``)
    or ``cloud_world.ply`` (``frame="world"``) is read.
    """
    if frame not in ("base", "world"):
        raise ValueError(f"frame must be 'base' or 'world', got {frame!r}")
    out = []
    for p in paths:
        p = Path(os.fspath(p))
        if p.is_dir():
            name = "cloud.ply" if frame == "base" else "cloud_world.ply"
            if not (p / name).exists():
                raise PreprocessError(f"no {name} in this folder (not a preprocessed spot, or no true pose)", p)
            p = p / name
        out.append(read_point_cloud(p))
    return out
