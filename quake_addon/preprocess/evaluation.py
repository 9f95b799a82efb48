"""Preprocessing against the emulator's ground truth: the one module of the package that reads it.

What only the emulator knows — the session's ``room.json`` (the room spec it was captured in, from
which the virtual room is rebuilt) and each spot meta's ``pose_truth`` (the scanner's true location,
yaw and tilt) — is read here and nowhere else in :mod:`quake_addon.preprocess`; the pipeline
(:mod:`.pipeline`) calls the functions below through neutral names and works the same on a real
scan, which has neither.  Everything here is for checking the preprocessing, never an input of the
reconstruction.

When it applies
    ``preprocess_session(truth_metrics=None)`` (the default) evaluates when the session has a
    ``room.json`` (:func:`truth_wanted`), for each spot whose meta holds a ``pose_truth``
    (:func:`spot_has_truth`); ``truth_metrics=True`` demands a ``room.json``, ``False`` turns the
    metrics off.  The world-frame outputs below only need the spot's ``pose_truth``.

What it adds to a spot's output (``OUT/<spot>/``)
    * ``cloud_world.ply``: ``cloud.ply``'s points and normals moved into the world by
      world-from-base ``T(location) · Rz(yaw) · Ry(pitch) · Rx(roll)`` of ``pose_truth``
      (:func:`write_world_cloud`; read back by :func:`world_cloud`), and listed in ``spot.json``'s
      ``files``;
    * ``spot.json``: ``world_from_base`` (that 4 x 4 matrix, row-major lists; ``null`` without a
      true pose) and ``pose_truth`` (the spot meta's, or ``null``) (:func:`spot_info`; the matrix
      is read back by :func:`world_from_base`);
    * ``range_grid.npz``: ``world_from_base`` (4 x 4, NaN without a true pose) (:func:`grid_arrays`);
    * ``metrics.json``: the ``"truth"`` part (:func:`truth_metrics`, thesis Figs. 3.16-3.20): normal
      angle errors, raw and filtered, on planar surfaces of the room shell (:func:`_planar_mask`);
      range errors (all surfaces and planar ones, raw and filtered); edge migration; the panorama's
      colour error against a ray-cast radiance truth (:func:`truth_equirect`) before and after
      the AE/AWB compensation; the parallax misregistration with and without the depth-aware
      warp; and its time in ``metrics["seconds"]["truth"]`` (progress stage ``truth``);
    * the spot's fingerprint includes the flag and, when evaluating, ``room.json``'s content
      (:func:`fingerprint_fields`, :func:`fingerprint_inputs`), so turning the metrics on or
      changing the room redoes the spot.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np

from ..geometry import apply_transform, transform_normals
from .normals import grid_normals, normal_angle_errors
from .panorama import colour_error, panorama_centre, parallax_misregistration
from .point_cloud import PointCloud, read_point_cloud, write_ply
from .range_geometry import beam_directions, equirect_directions, grid_points, ray_origins, spot_pose_matrix
from .trilateral_filter import edge_migration, range_errors

__all__ = ["STAGE", "WORLD_CLOUD", "SpotTruth", "truth_wanted", "spot_has_truth", "reference_room",
           "fingerprint_fields", "fingerprint_inputs", "truth_for_spot", "write_world_cloud", "grid_arrays",
           "output_files", "spot_info", "truth_metrics", "truth_equirect", "world_cloud", "world_from_base",
           "world_cloud_file"]

#: Name of the evaluation's progress stage, its ``metrics.json`` key and its ``seconds`` entry.
STAGE = "truth"
#: The world-frame copy of ``cloud.ply``.
WORLD_CLOUD = "cloud_world.ply"
_ROOM_FILE = "room.json"
_POSE_KEY = "pose_truth"


# ------------------------------------------------------------------------------ availability
def truth_wanted(session_dir, requested: bool | None) -> bool:
    """Whether a session's spots are evaluated: ``requested``, or (None) whether it has a ``room.json``."""
    room_json = Path(session_dir) / _ROOM_FILE
    want = room_json.exists() if requested is None else bool(requested)
    if want and not room_json.exists():
        from .pipeline import PreprocessError
        raise PreprocessError("truth metrics need the session's room.json (emulated sessions only)", room_json)
    return want


def spot_has_truth(wanted: bool, spot_record: dict) -> bool:
    """Whether a spot is evaluated: ``wanted`` and its session ``spot.json`` record's meta has a true pose."""
    return bool(wanted) and bool(spot_record.get("meta", {}).get(_POSE_KEY))


@functools.lru_cache(maxsize=2)
def _truth_room(room_json: str, mtime_ns: int):
    from ..scanner.world import build_room, load_room_spec
    return build_room(load_room_spec(room_json))


def reference_room(session_dir):
    """The session's virtual room (``VirtualRoom``), rebuilt from its ``room.json`` (cached per file version)."""
    room_json = Path(session_dir) / _ROOM_FILE
    return _truth_room(str(room_json), room_json.stat().st_mtime_ns)


def fingerprint_fields(with_truth: bool) -> dict:
    """Entries of the fingerprint's header: whether the spot is evaluated."""
    return {"truth": bool(with_truth)}


def fingerprint_inputs(session_dir, with_truth: bool) -> list[Path]:
    """Files the fingerprint hashes for the evaluation: ``room.json`` when evaluating (and present)."""
    room_json = Path(session_dir) / _ROOM_FILE
    return [room_json] if with_truth and room_json.exists() else []


# -------------------------------------------------------------------------------- true pose
@dataclasses.dataclass(frozen=True)
class SpotTruth:
    """A spot's true pose: ``pose_truth`` as the spot meta has it and its world-from-base matrix."""

    name: str
    pose_truth: dict
    world_from_base: np.ndarray          # (4, 4)


def _pose_dict(pose_truth: dict | None) -> dict | None:
    """``pose_truth`` (location, yaw, tilt_roll, tilt_pitch) as ``spot_pose_matrix`` reads it."""
    if not pose_truth:
        return None
    return {"location": pose_truth["location"], "yaw": float(pose_truth.get("yaw", 0.0)),
            "roll": float(pose_truth.get("tilt_roll", pose_truth.get("roll", 0.0))),
            "pitch": float(pose_truth.get("tilt_pitch", pose_truth.get("pitch", 0.0)))}


def truth_for_spot(scan) -> SpotTruth | None:
    """The true pose of a loaded spot (``scanner.session.load_spot``), or None (a real scan)."""
    pose = _pose_dict(scan.meta.get(_POSE_KEY))
    if not pose:
        return None
    return SpotTruth(scan.name, scan.meta[_POSE_KEY], spot_pose_matrix(pose))


def _world_spot(name: str, pose_truth: dict):
    from ..scanner.world.generator import ScanSpot
    return ScanSpot(name, tuple(float(v) for v in pose_truth["location"]), float(pose_truth.get("yaw", 0.0)),
                    float(pose_truth.get("tilt_roll", 0.0)), float(pose_truth.get("tilt_pitch", 0.0)))


# ----------------------------------------------------------------------------------- outputs
def write_world_cloud(truth: SpotTruth | None, cloud: PointCloud, out_folder, spot_name: str) -> None:
    """Write ``cloud_world.ply``: the base-frame cloud moved by world-from-base (nothing without a true pose)."""
    if truth is None:
        return
    M = truth.world_from_base
    cw = PointCloud(apply_transform(M, cloud.points), cloud.colors, transform_normals(M, cloud.normals), None,
                    cloud.scanline, cloud.step)
    write_ply(cw, Path(out_folder) / WORLD_CLOUD,
              comment=f"quake preprocessed spot {spot_name}; frame world ({_POSE_KEY})")


def grid_arrays(truth: SpotTruth | None) -> dict:
    """Extra arrays of ``range_grid.npz``: ``world_from_base`` (NaN without a true pose)."""
    return {"world_from_base": truth.world_from_base if truth is not None else np.full((4, 4), np.nan)}


def output_files(truth: SpotTruth | None) -> list[str]:
    """Extra files of the spot's output (listed in its ``spot.json``)."""
    return [WORLD_CLOUD] if truth is not None else []


def spot_info(truth: SpotTruth | None, scan) -> dict:
    """Entries of the output ``spot.json``: ``world_from_base`` (None without a true pose) and the spot
    meta's ``pose_truth`` (None without one)."""
    return {"world_from_base": truth.world_from_base.tolist() if truth is not None else None,
            _POSE_KEY: scan.meta.get(_POSE_KEY)}


# ----------------------------------------------------------------------------------- metrics
def truth_metrics(room, truth: SpotTruth, scan, cal, psi, lrf_offset, P, valid, N, filt_mm, pano, dist_img,
                  full) -> dict:
    """Ground-truth comparisons of an emulated spot (module docstring; thesis Figs. 3.16-3.20)."""
    M = truth.world_from_base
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
    tr = truth_equirect(room, _world_spot(truth.name, truth.pose_truth), cal, pano.height, rows=geo_rows)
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


def truth_equirect(room, spot, calibration, height: int, *, camera_params=None, centre=None,
                   rows: tuple[int, int] | None = None) -> dict:
    """Ground-truth equirect of a virtual room from the panorama centre (ray casting).

    ``spot``: the scan spot's true pose (an object with ``location``, ``yaw``, ``tilt_roll``,
    ``tilt_pitch``, e.g. a world ``ScanSpot``).  The panorama's base-frame directions are turned
    into the world, cast from ``world_from_base · centre`` (default
    :func:`~quake_addon.preprocess.panorama.panorama_centre`), and shaded by the camera model's own
    renderer (``camera_params``, default
    :class:`~quake_addon.scanner.sensors.camera_model.CameraModelParams`; shadows, ambient, lights),
    so ``radiance`` is what a perfect camera at the panorama centre would see, up to scale.
    Returns (H, 2H) arrays: ``radiance`` and ``albedo`` (float32 RGB), ``distance`` (m, inf on a
    miss), ``object`` (object index), ``emissive`` (bool).  ``rows`` = (r0, r1) renders only those
    rows (the rest are NaN / inf) to save time.
    """
    from ..scanner.calibration import world_from_base as _world_from_base
    from ..scanner.sensors.camera_model import CameraModelParams, WideAngleCamera

    h, w = int(height), 2 * int(height)
    r0, r1 = rows if rows is not None else (0, h)
    theta, phi = equirect_directions(w, h)
    phi = phi[r0:r1]
    d = np.stack([np.cos(phi)[:, None] * np.cos(theta)[None, :], np.cos(phi)[:, None] * np.sin(theta)[None, :],
                  np.broadcast_to(np.sin(phi)[:, None], (phi.size, w))], axis=-1).reshape(-1, 3)
    R, t = _world_from_base(spot)
    c = panorama_centre(calibration) if centre is None else np.asarray(centre, dtype=np.float64)
    origin = t + R @ c
    dirs = (d @ R.T).astype(np.float32)

    class _EquirectCamera(WideAngleCamera):
        # The camera model renders along its own pixel rays; here along the panorama's rays, with
        # the same shading code (its _cast_view is the single place rays are made).
        def _cast_view(self, room_, spot_, head_angle_rad):
            return room_.cast(origin, dirs), dirs

    cam = _EquirectCamera(calibration, camera_params or CameraModelParams())
    cam.height, cam.width = r1 - r0, w
    rendered = cam._render(room, spot, 0.0)
    hits = rendered["hits"]
    out_r = np.full((h, w, 3), np.nan, np.float32)
    out_a = np.full((h, w, 3), np.nan, np.float32)
    dist = np.full((h, w), np.inf, np.float64)
    obj = np.full((h, w), -3, np.int32)
    emis = np.zeros((h, w), bool)
    out_r[r0:r1] = rendered["radiance"]
    out_a[r0:r1] = np.asarray(hits.albedo, np.float32).reshape(r1 - r0, w, 3)
    tt = np.asarray(hits.t, np.float64).reshape(r1 - r0, w)
    dist[r0:r1] = np.where(np.isfinite(tt), tt, np.inf)
    obj[r0:r1] = np.asarray(hits.object_index).reshape(r1 - r0, w)
    emis[r0:r1] = np.asarray(hits.emissive, bool).reshape(r1 - r0, w)
    return {"radiance": out_r, "albedo": out_a, "distance": dist, "object": obj, "emissive": emis,
            "origin_world": origin}


# ----------------------------------------------------------------------------------- reading
def world_cloud_file(folder) -> Path:
    """A preprocessed spot folder's ``cloud_world.ply``; PreprocessError when it has none."""
    p = Path(folder) / WORLD_CLOUD
    if not p.exists():
        from .pipeline import PreprocessError
        raise PreprocessError(f"no {WORLD_CLOUD} in this folder (not a preprocessed spot, or no true pose)",
                              Path(folder))
    return p


def world_cloud(spot) -> PointCloud | None:
    """A :class:`~.pipeline.PreprocessedSpot`'s points in the world frame (sessions with a true pose), else None."""
    p = Path(spot.folder) / WORLD_CLOUD
    return read_point_cloud(p) if p.exists() else None


def world_from_base(spot) -> np.ndarray | None:
    """A :class:`~.pipeline.PreprocessedSpot`'s true world-from-base matrix (4 x 4), else None."""
    m = spot.info.get("world_from_base")
    return np.asarray(m, dtype=np.float64) if m is not None else None
