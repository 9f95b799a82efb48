"""Room frame extraction (thesis 3.3.3, Figs. 3.26-3.31): the room as an extruded polygon.

The aligned scans are merged and projected onto the XY plane; a 2-D voxel filter evens out the
density and thins the outliers; the concave hull of Moreira & Santos, started from the extreme
point in a random direction and accepted only if it spans at least ``min_span_m`` in every
direction (rejection sampling), outlines the room (:mod:`.concave_hull`); partial Manhattan
snapping (edge-normal histogram, k-means per principal axis with k by AIC, Eq. 3.13-3.14, snap
within σ, degeneracies removed) straightens it while keeping chamfers and L-shapes
(:mod:`.manhattan_snapping`).  The Z range is the 1st and 99th percentile of the Z coordinates of
the points inside.

Where this does better than the thesis, measured in ``scripts/bench_recon.py``:

- ``band_m`` (default 0.2 m): only points within this distance below the ceiling are projected.
  Near the ceiling the walls are rarely hidden by furniture, and window reveals, door recesses and
  alcoves, which stop below it, stay out of the outline (the ceiling itself fills the inside
  densely).  A deeper band catches them: a bedroom window whose top is 0.3 m below the ceiling
  made a notch in the frame with 0.5 m, as did the top of a 2 m wardrobe in a 2.4 m room.
  ``None`` projects the whole cloud, as the thesis does.
- ``refine_walls``: every edge of the snapped outline within ``axis_tol_deg`` of a principal axis is
  made parallel to it (a wall partly hidden behind tall furniture otherwise leaves a slanted
  hull edge that the snapping keeps), and every edge is moved onto the wall it stands for — the
  median offset of the raw wall points (5 cm and more below the ceiling, within
  ``refine_window_m`` of the edge, away from its ends) — with the corners recomputed as
  intersections of neighbouring edges; the voxel filter's averaging otherwise pulls the outline up
  to half a voxel inwards.

The result defines the *room frame* of the scene model: the outline is turned so its principal
axes run along X and Y (the longer extent along X), moved so its bounding box starts at the
origin, and the floor is z = 0.  ``room_from_aligned`` maps the alignment's frame into it.

Parameters (:class:`FrameParams`): ``voxel_m`` = 0.10 (the 2-D voxel filter), ``k`` = 3 (the
hull's starting neighbour count), ``min_span_m`` = 1.0, ``max_tries`` = 20 and ``seed`` (rejection
sampling), ``sigma_m`` = 0.05 (σ of Eq. 3.14 and the snapping distance), ``z_percentiles`` =
(1, 99), ``band_m`` = 0.2, ``refine_walls`` = True, ``refine_window_m`` = 0.15, ``axis_tol_deg`` = 5,
``sample_m`` = 0.02 (each scan is averaged on this grid before merging, to bound memory and time).
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ..geometry import (apply_transform, points_in_polygon, polygon_area, polygon_signed_area, rigid_transform,
                        rot_z)
from .concave_hull import room_outline, voxel_filter_2d
from .inputs import ReconError
from .manhattan_snapping import snap_polygon
from .pose_invariant_similarity import downsample

__all__ = ["FrameParams", "RoomFrame", "merge_scans", "extract_room_frame"]


@dataclasses.dataclass(frozen=True)
class FrameParams:
    voxel_m: float = 0.10
    k: int = 3
    min_span_m: float = 1.0
    max_tries: int = 20
    seed: int = 0
    sigma_m: float = 0.05
    z_percentiles: tuple = (1.0, 99.0)
    band_m: float | None = 0.2
    refine_walls: bool = True
    refine_window_m: float = 0.15
    axis_tol_deg: float = 5.0
    sample_m: float = 0.02


@dataclasses.dataclass
class RoomFrame:
    """The extracted frame, in the room frame (floor z = 0), and how it was found (for plots)."""

    polygon: np.ndarray               # (K, 2) CCW
    height: float                     # z_max (z_min = 0)
    room_from_aligned: np.ndarray     # 4 x 4
    hull: np.ndarray                  # the raw concave hull, room frame
    snapped: np.ndarray               # after snapping, before wall refinement, room frame
    filtered: np.ndarray              # the voxel-filtered 2-D points, room frame
    metrics: dict

    def to_dict(self) -> dict:
        return {"polygon": self.polygon.tolist(), "height": self.height,
                "room_from_aligned": self.room_from_aligned.tolist(), "hull": self.hull.tolist(),
                "snapped": self.snapped.tolist(), "filtered": self.filtered.tolist(), "metrics": self.metrics}

    @classmethod
    def from_dict(cls, d: dict) -> "RoomFrame":
        return cls(polygon=np.asarray(d["polygon"], float), height=float(d["height"]),
                   room_from_aligned=np.asarray(d["room_from_aligned"], float), hull=np.asarray(d["hull"], float),
                   snapped=np.asarray(d["snapped"], float), filtered=np.asarray(d["filtered"], float).reshape(-1, 2),
                   metrics=dict(d["metrics"]))


def merge_scans(scans, poses, sample_m: float = 0.02):
    """All scans in the aligned frame, each averaged on a ``sample_m`` grid: (points, colours or None, scan index)."""
    pts, cols, idx = [], [], []
    have_colour = all(s.cloud.colors is not None for s in scans)
    for i, (s, T) in enumerate(zip(scans, poses)):
        p = apply_transform(T, s.cloud.points)
        n = np.zeros_like(p)
        p, _, c = downsample(p, n, s.cloud.colors if have_colour else None, sample_m)
        pts.append(p)
        idx.append(np.full(len(p), i, dtype=np.int32))
        if have_colour:
            cols.append(np.clip(np.rint(c), 0, 255).astype(np.uint8))
    return np.vstack(pts), (np.vstack(cols) if have_colour else None), np.concatenate(idx)


def _refine_edges(poly: np.ndarray, xy: np.ndarray, window: float, axis_angle: float,
                  axis_tol_deg: float) -> tuple[np.ndarray, list[float]]:
    """Each edge onto its wall: made parallel to the nearer principal axis when within
    ``axis_tol_deg`` of it (the Manhattan prior: a wall partly hidden behind tall furniture leaves the
    hull slanted), then moved to the median offset of the raw wall points within ``window`` of it
    (away from its ends); corners are recomputed where neighbouring edges meet."""
    n = len(poly)
    lines = []          # (unit normal pointing out, offset) per edge: n·x = c
    shifts = []
    ccw = polygon_signed_area(poly) > 0
    axes = [np.array([math.cos(axis_angle + q * math.pi / 2), math.sin(axis_angle + q * math.pi / 2)])
            for q in range(4)]
    cos_tol = math.cos(math.radians(axis_tol_deg))
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        e = b - a
        L = float(np.hypot(*e))
        u = e / L
        out = np.array([u[1], -u[0]]) if ccw else np.array([-u[1], u[0]])
        best = max(axes, key=lambda ax: float(ax @ out))
        if float(best @ out) >= cos_tol:
            out = best
            u = np.array([-out[1], out[0]]) if ccw else np.array([out[1], -out[0]])
        mid = (a + b) / 2
        c = float(out @ mid)
        rel = xy - mid
        along = rel @ u
        off = xy @ out - c
        near = (np.abs(off) <= window) & (np.abs(along) <= 0.4 * L)
        d = float(np.median(off[near])) if np.count_nonzero(near) >= 20 else 0.0
        shifts.append(d)
        lines.append((out, c + d))
    out_poly = poly.copy()
    for i in range(n):
        (n0, c0), (n1, c1) = lines[i - 1], lines[i]
        A = np.array([n0, n1])
        if abs(np.linalg.det(A)) < 1e-6:          # (near) parallel neighbours: project the old corner
            out_poly[i] = poly[i] + (c1 - n1 @ poly[i]) * n1
        else:
            out_poly[i] = np.linalg.solve(A, np.array([c0, c1]))
    return out_poly, shifts


def _room_rotation(poly: np.ndarray, angle: float) -> float:
    """The turn (radians) that puts the principal axes on X/Y with the longer extent along X."""
    best = None
    for q in range(4):
        a = -angle + q * math.pi / 2
        a = math.atan2(math.sin(a), math.cos(a))
        p = poly @ rot_z(a)[:2, :2].T
        ext = np.ptp(p, axis=0)
        key = (not ext[0] >= ext[1] - 1e-9, abs(a))
        if best is None or key < best[0]:
            best = (key, a)
    return best[1]


def extract_room_frame(points: np.ndarray, params: FrameParams = FrameParams(), progress=None) -> RoomFrame:
    """Thesis 3.3.3 on the merged, aligned points (ceiling at z = 0 in that frame)."""
    t0 = time.perf_counter()
    pts = np.asarray(points, dtype=np.float64)
    band = pts if params.band_m is None else pts[pts[:, 2] >= -float(params.band_m)]
    if len(band) < 100:
        raise ReconError(f"only {len(band)} points near the ceiling: cannot outline the room")
    xy = band[:, :2]
    try:
        hull, hinfo = room_outline(xy, voxel_m=params.voxel_m, k=params.k, min_span_m=params.min_span_m,
                                   max_tries=params.max_tries, seed=params.seed)
    except ValueError as exc:
        raise ReconError(f"room frame: {exc}") from None
    snapped, sinfo = snap_polygon(hull, sigma=params.sigma_m)
    poly = snapped
    shifts = []
    if params.refine_walls:
        # walls only: the ceiling's own points (z > -5 cm) near an edge would pull it inwards
        wall = band[band[:, 2] < -0.05, :2]
        poly, shifts = _refine_edges(snapped, wall, params.refine_window_m, float(sinfo.get("angle", 0.0)),
                                     params.axis_tol_deg)
    if polygon_signed_area(poly) < 0:
        poly = poly[::-1]
    angle = float(sinfo.get("angle", 0.0))
    a = _room_rotation(poly, angle)
    Rz = rot_z(a)
    inside = points_in_polygon(pts[:, :2], poly)
    if np.count_nonzero(inside) < 100:
        raise ReconError("room frame: almost no points inside the outline")
    z = pts[inside, 2]
    z_lo, z_hi = np.percentile(z, params.z_percentiles)
    rot = lambda p: p @ Rz[:2, :2].T  # noqa: E731
    lo = rot(poly).min(axis=0)
    room_from_aligned = rigid_transform(Rz, (-lo[0], -lo[1], -float(z_lo)))

    def to_room(p2):
        return rot(np.asarray(p2, float)) - lo
    out = to_room(poly)
    metrics = {"vertices": int(len(out)), "hull_vertices": int(len(hull)), "snapped_vertices": int(len(snapped)),
               "area_m2": round(polygon_area(out), 4), "height_m": round(float(z_hi - z_lo), 4),
               "band_points": int(len(band)), "filtered_points": int(hinfo.get("filtered_points", 0)),
               "hull_tries": int(hinfo.get("tries", 1)), "hull_k": int(hinfo.get("k", params.k)),
               "principal_angle_deg": round(math.degrees(angle), 4),
               "max_wall_shift_m": round(max((abs(s) for s in shifts), default=0.0), 4),
               "seconds": round(time.perf_counter() - t0, 3)}
    filtered = to_room(voxel_filter_2d(xy, params.voxel_m))
    if progress:
        progress(f"frame: {len(out)} vertices, {metrics['area_m2']:.2f} m², height {metrics['height_m']:.3f} m "
                 f"({metrics['seconds']:.1f} s)")
    return RoomFrame(out, float(z_hi - z_lo), room_from_aligned, to_room(hull), to_room(snapped), filtered, metrics)
