"""Scan preprocessing of a whole session: panorama, filtered range grid, point cloud (thesis 3.2.2-3.2.3).

:func:`preprocess_session` turns every complete spot of a scan session
(``docs/scan_session.md``) into the inputs of the reconstruction (thesis 3.3), one folder per
spot under ``out_dir/<spot>/``:

``panorama.png`` / ``panorama.npz``
    The stitched equirectangular image (:mod:`.panorama`, thesis 3.2.2): 8-bit sRGB, and float32
    linear RGB with the coverage and saturation masks, α_i, the panorama centre.  Base frame,
    the ``equirect_directions`` convention (column 0 at azimuth 180°, row 0 up, width = 2 x height).
``cloud.ply``
    Binary PLY (point, normal, colour, scanline, step) of the filtered LRF grid (thesis 3.2.3) in
    the spot's *scanner-base frame* (origin on the rotation axis at the LRF's height, tilt not
    removed) — what the real scanner gives, since its pose is unknown until the alignment (3.3.2)
    finds it.  Normals face the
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
    fractions).
``spot.json``
    Written last: the marker that the spot is done, with the input fingerprint, the parameters,
    the file list, the pose, the counts.

Emulated sessions also carry what only the emulator knows; the checks against it, and the extra
outputs they make, are confined to :mod:`.evaluation` (its docstring lists them), which this
module calls through neutral names: nothing here reads it.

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

from ..atomic import atomic_path, json_safe, remove_stale_temporaries, write_json_atomic
from ..errors import QuakeError
from ..json_fields import relpath_problem
from ..scanner.session import ScanSession, check_spot_name, read_spot_info
from . import evaluation
from .normals import grid_normals, normal_image
from .panorama import (PanoramaParams, distance_image, fill_uncovered, panorama_centre, sample_panorama,
                       save_panorama, stitch_panorama)
from .point_cloud import PointCloud, from_grid, read_point_cloud, write_ply
from .range_geometry import equirect_view, front_half_mask, grid_points, is_full_turn, ray_origins
from .trilateral_filter import filter_ranges_mm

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
    mean; see :func:`~quake_addon.preprocess.trilateral_filter.trilateral_filter`).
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
    """Hash of everything a spot's output depends on (module docstring).

    ``with_truth``: the spot is evaluated (:mod:`.evaluation`), whose inputs are hashed too.
    """
    session_dir = Path(session_dir)
    folder = session_dir / "spots" / spot
    h = hashlib.sha256()
    header = {"version": PIPELINE_VERSION, "params": params.to_dict(), **evaluation.fingerprint_fields(with_truth)}
    h.update(json.dumps(header, sort_keys=True).encode())
    info = read_spot_info(session_dir, spot)
    h.update(json.dumps(info.get("meta", {}), sort_keys=True, default=str).encode())
    for p in [ScanSession.open(session_dir).calibration_path, folder / "scanlines.npz"]:
        h.update(p.name.encode())
        _hash_file(h, p)
    for meta in sorted((folder / "frames").glob("frame_*.json")):
        png = meta.with_suffix(".png")
        if png.exists():
            for p in (png, meta):
                h.update(p.name.encode())
                _hash_file(h, p)
    for p in evaluation.fingerprint_inputs(session_dir, with_truth):
        _hash_file(h, p)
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


def _corr(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return float("nan")
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


# ---------------------------------------------------------------------------------- one spot
def preprocess_spot(session_dir, spot_name: str, out_folder, params: PreprocessParams, *,
                    evaluation_room=None, progress: Callable[[str], None] | None = None,
                    fingerprint: str | None = None) -> dict:
    """Preprocess one complete spot into ``out_folder`` (no skip check; see :func:`preprocess_session`).

    ``evaluation_room``: the room to evaluate the spot against (:func:`.evaluation.reference_room`),
    or None.  Returns the spot's summary (points, seconds, metrics).
    """
    from ..scanner.calibration import load_calibration
    from ..scanner.session import load_spot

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
    cal = load_calibration(ScanSession.open(session_dir).calibration_path)
    psi = np.radians(np.asarray(scan.head_angle_deg, dtype=np.float64))
    full = is_full_turn(psi)
    lrf_offset = np.asarray(cal.lrf.offset_m, dtype=np.float64)
    reference = evaluation.truth_for_spot(scan)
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
    pano = stitch_panorama(scan.frames, cal, pparams, distance=dist_img, keep_uncompensated=evaluation_room is not None)
    stage("panorama", t0)

    t0 = time.perf_counter()
    srgb = pano.srgb8()
    colours, covered = sample_panorama(fill_uncovered(srgb, pano.coverage), P, centre, coverage=pano.coverage)
    keep = valid & (front_half_mask(psi, P.shape[1]) if params.cloud_half == "front" else True)
    cloud = from_grid(P, keep, N, colours)
    comment = f"quake preprocessed spot {spot_name}; frame scanner-base; normals face the scanner"
    write_ply(cloud, out / "cloud.ply", comment=comment)
    evaluation.write_world_cloud(reference, cloud, out, spot_name)
    stage("cloud", t0)

    t0 = time.perf_counter()
    save_panorama(pano, out / "panorama.png", out / "panorama.npz")
    _write_npz(out / "range_grid.npz", ranges_mm=filt_mm.astype(np.float32), valid=valid,
               normals=N.astype(np.float32), normals_valid=n_ok, colors=colours.astype(np.uint8),
               colour_covered=covered, head_angle_deg=np.asarray(scan.head_angle_deg, dtype=np.float64),
               intensity=np.asarray(scan.intensity, dtype=np.int32), lrf_offset=lrf_offset,
               cloud_mask=keep, **evaluation.grid_arrays(reference))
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
    if evaluation_room is not None and reference is not None:
        t0 = time.perf_counter()
        metrics[evaluation.STAGE] = evaluation.truth_metrics(evaluation_room, reference, scan, cal, psi, lrf_offset,
                                                             P, valid, N, filt_mm, pano, dist_img, full)
        stage(evaluation.STAGE, t0)
        metrics["seconds"][evaluation.STAGE] = secs[evaluation.STAGE]
    metrics["seconds"]["total"] = round(time.perf_counter() - t_all, 3)
    write_json_atomic(out / "metrics.json", json_safe(metrics))

    files = list(ARTIFACTS) + evaluation.output_files(reference)
    info = {"format": OUT_FORMAT, "version": PIPELINE_VERSION, "spot": spot_name, "status": "complete",
            "fingerprint": fingerprint, "params": params.to_dict(), "files": files,
            "frame": "scanner-base", **evaluation.spot_info(reference, scan),
            "panorama": {"width": pano.width, "height": pano.height, "centre_base_m": pano.centre.tolist(),
                         "convention": "equirect_directions: column 0 azimuth 180 deg, azimuth decreasing to the "
                                       "right, row 0 elevation +90 deg; base frame"},
            "points": len(cloud), "seconds": metrics["seconds"], "completed_at": _now()}
    write_json_atomic(out / "spot.json", json_safe(info))
    say(f"preprocess {spot_name}: done, {len(cloud)} points, {metrics['seconds']['total']:.1f} s")
    return {"spot": spot_name, "skipped": False, "points": len(cloud), "seconds": metrics["seconds"]["total"],
            "metrics": metrics}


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
    truth_metrics : evaluate the spots against the emulator's ground truth (:mod:`.evaluation`);
        None = where the session and the spot have one.
    force : redo spots even when their fingerprint matches.
    progress : callable receiving one line per stage per spot (default: stderr); None for silence.

    Returns ``{"session", "out_dir", "spots": [{"spot", "skipped", "points", "seconds", "metrics"
    | "reason"}], "seconds"}``; the same summary is written to ``out_dir/summary.json``.
    """
    t0 = time.perf_counter()
    session_dir, out_dir = Path(session_dir), Path(out_dir)
    session = ScanSession.open(session_dir)
    names = list(session.info["spots"]) if spots is None else list(spots)
    for name in names:                       # a name is a folder under the session and under out_dir
        check_spot_name(name, session_dir / "session.json", "--spots" if spots is not None else "spots")
    params = PreprocessParams(panorama_height=int(panorama_height), spatial_sigma_px=float(spatial_sigma_px),
                              distance_sigma_m=float(distance_sigma_m), intensity_sigma=float(intensity_sigma),
                              intensity_noise_factor=float(intensity_noise_factor), filter_order=int(filter_order), depth_aware=bool(depth_aware), cloud_half=cloud_half,
                              view_height=int(view_height),
                              panorama=tuple(sorted((panorama or {}).items())))
    params.panorama_params()          # validate before any work
    want_evaluation = evaluation.truth_wanted(session_dir, truth_metrics)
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
            spot_meta = read_spot_info(session_dir, name)
            evaluate = evaluation.spot_has_truth(want_evaluation, spot_meta)
            t_fp = time.perf_counter()
            fp = spot_fingerprint(session_dir, name, params, with_truth=evaluate)
            folder = out_dir / name
            if not force and _is_done(folder, fp):
                say(f"preprocess {name}: up to date (fingerprint {fp[:12]}, checked in "
                    f"{time.perf_counter() - t_fp:.1f} s), skipped")
                info = json.loads((folder / "spot.json").read_text(encoding="utf-8"))
                metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
                results.append({"spot": name, "skipped": True, "reason": "up to date", "points": info.get("points"),
                                "seconds": 0.0, "metrics": metrics})
                continue
            room = evaluation.reference_room(session_dir) if evaluate else None
            results.append(preprocess_spot(session_dir, name, folder, params, evaluation_room=room, progress=progress,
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
    check_spot_name(spot, Path(out_dir))
    folder = Path(out_dir) / spot
    sj = folder / "spot.json"
    if not sj.exists():
        raise PreprocessError(f"spot {spot!r} has not been preprocessed (or its run was interrupted); "
                              "run preprocessing again", folder)
    try:
        info = json.loads(sj.read_text(encoding="utf-8"))
        metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise PreprocessError(f"cannot read preprocessed spot ({exc.__class__.__name__}: {exc})", folder) from None
    if not isinstance(info, dict) or not isinstance(metrics, dict):
        raise PreprocessError("spot.json and metrics.json must each hold a JSON object", folder)
    if info.get("format") != OUT_FORMAT or info.get("status") != "complete":
        raise PreprocessError("not a complete preprocessed spot", sj)
    version = info.get("version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise PreprocessError(f"field 'version' must be an integer, got {version!r}", sj)
    if version > PIPELINE_VERSION:
        raise PreprocessError(f"preprocessed with a newer version ({info.get('version')}); upgrade", sj)
    files = info.get("files", ARTIFACTS)
    if not isinstance(files, list):
        raise PreprocessError("field 'files' must be a list of file names", sj)
    for f in files:
        problem = relpath_problem(f, "preprocessed spot folder")
        if problem:
            raise PreprocessError(f"field 'files': {problem}", sj)
    missing = [f for f in files if not (folder / f).exists()]
    if missing:
        raise PreprocessError(f"files missing: {', '.join(missing)}; run preprocessing again", folder)
    return PreprocessedSpot(name=spot, folder=folder, info=info, metrics=metrics)


def load_clouds(paths: Sequence, *, frame: str = "base") -> list[PointCloud]:
    """Point clouds from our PLYs, preprocessed spot folders and real scans (PCD / PLY) alike.

    Each path is a ``.ply`` or ``.pcd`` file (read by
    :func:`~quake_addon.preprocess.point_cloud.read_point_cloud`, the one code path for
    all point-cloud files), or a preprocessed spot folder, whose ``cloud.ply`` (``frame="base"``)
    is read; ``frame="world"`` reads the folder's world-frame copy instead, which only an
    evaluated spot has (:func:`.evaluation.world_cloud_file`).
    """
    if frame not in ("base", "world"):
        raise ValueError(f"frame must be 'base' or 'world', got {frame!r}")
    out = []
    for p in paths:
        p = Path(os.fspath(p))
        if p.is_dir():
            if frame == "world":
                p = evaluation.world_cloud_file(p)
            elif (p / "cloud.ply").exists():
                p = p / "cloud.ply"
            else:
                raise PreprocessError("no cloud.ply in this folder (not a preprocessed spot)", p)
        out.append(read_point_cloud(p))
    return out
