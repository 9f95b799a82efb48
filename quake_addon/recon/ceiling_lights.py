"""Ceiling light detection (thesis 3.3.4, Eq. 3.15): point lights from the panoramas projected onto
the ceiling.

The thesis picks the one panorama whose projection onto the ceiling has the best mean resolution

    ∂L/∂θ = ‖s − p‖ / (((s − p) / ‖s − p‖) · n),   n = (0, 0, −1)                     (Eq. 3.15)

(s the panorama centre, p a point of the ceiling inside the room frame), projects it onto the
ceiling plane, converts it to grey, thresholds at 60 % of the maximum brightness and places a point
light a few centimetres below the centroid of every blob.  That misses lamps the chosen panorama
does not see (the camera never sees the polar cap straight above the scanner) and takes anything
bright in the projection for a lamp: wall patches, windows and monitors that the ray towards a
ceiling texel meets before the ceiling.

What this module does (:func:`detect_lights`):

1. A regular grid of ``texel_m`` texels over the frame polygon's bounding box, on the ceiling
   surface.  With ``surface_from_laser`` the texel's 3-D point is not on the plane z = z_max but
   on the surface the laser measured there (a height map of the scans' points within
   ``ceiling_tol_m`` of the ceiling, ``height_cell_m`` cells, holes of up to ``height_fill_m``
   filled from the nearest cell, z_max beyond: not beyond the walls, whose tops are no ceiling):
   a lamp housing hanging below the ceiling is then looked up where it is, so scans that see it
   from different sides agree on where it is (an orthographic view rather than a plane
   projection, which shifts a lamp by its thickness times the tangent of the view angle).
2. Every scan with a panorama looks its panorama up at every texel (bilinear), with its
   ``coverage`` and ``saturated`` masks, its resolution (Eq. 3.15 times the panorama's radians per
   pixel: metres per pixel) and the *laser test*: its own LRF distance along the same ray (a
   distance image of its cloud from the panorama centre, ``depth_height`` rows) puts the surface
   the camera sees at the ceiling — within ``ceiling_tol_m`` of z_max and at least ``margin_m`` / 2
   inside the frame — and, with ``surface_from_laser``, at the texel's own surface point (the
   distances agree to ``visibility_tol_m`` plus the depth span of one distance-image pixel), and,
   within ``wall_band_m`` of the frame's walls, the first surface along the ray is not upright (a
   second distance image of the points whose normal has a vertical component below
   ``wall_normal_z``, 0 to skip: at grazing angles a wall just below the ceiling is nearly as far
   along the ray as the ceiling beyond it; lamp housings in the room keep their upright sides).  A
   bright wall patch, a window or a monitor that the ray meets before the ceiling fails it: the
   laser says the surface there is a wall (or furniture); so does the ceiling right behind a lamp
   housing seen obliquely (it shows the lamp).
3. ``composite`` (default): every texel takes the scan that sees it at the best resolution among
   the scans that cover it and pass the laser test, a saturated sample's resolution counting
   ``saturated_penalty`` times worse (unsaturated samples preferred); a texel no
   scan sees passing the test takes the best covering one and is marked as failing it.  Exposures
   differ between scans, so every panorama is first divided by a gain: the log gains solve, in the
   least-squares sense, the median log ratios of the luminance of every pair of scans on the
   texels both see well (covered, unsaturated, passing the laser test, inside the margin), tied
   weakly to each scan's own median ceiling luminance (which alone fixes scans that share no
   texel).  The composite is finally scaled so that the median ceiling texel is 1.
   ``composite=False`` is the thesis: the single panorama with the smallest mean Eq. 3.15 over the
   ceiling inside the frame.
4. Detection (the thesis): luminance (median-filtered over (2 ``smooth_px`` + 1)² texels, so that
   camera noise does not make specks), threshold at ``threshold_fraction`` of the maximum — taken
   robustly as the ``max_percentile`` percentile of the ceiling texels (inside the margin, passing
   the laser test) — but never below ``min_contrast`` times their median; connected blobs
   (8-connected) of the bright texels inside the frame.
5. Rejection, every rejected blob keeping its reason: ``laser`` (less than ``laser_min_fraction``
   of its seen texels pass the laser test: not ceiling; otherwise the texels failing it are dropped
   from the blob, which keeps its largest connected piece), ``small`` / ``large`` (area outside
   [``min_area_m2``, ``max_area_m2``]),
   ``margin`` (touches the band of ``margin_m`` along the walls, with ``reject_margin``), ``thin``
   (narrower than ``min_width_m``: slivers along a wall), ``shape`` (solidity below
   ``min_solidity`` or fill of its bounding box below ``min_fill``: lamps are discs and rectangles),
   ``dim`` (with ``emitter_check``: fewer than ``min_saturated_fraction`` of its seen texels
   clipped by the camera and a mean brightness under ``min_emitter_contrast`` times the median
   ceiling: a lamp emits, and a camera exposed for the room clips it; in a room without a lamp
   the 60 %-of-maximum threshold otherwise finds its brightest blotches).
   Saturated texels count as bright whenever they are ``min_contrast`` times the median ceiling
   (a clipped value is only a lower bound, and clip levels differ between the frames).
6. With ``complete_unseen`` a blob is grown into the texels no scan's camera saw (the polar caps)
   where the laser surface hangs at least ``protrusion_m`` below the ceiling and that touch the
   blob: a lamp half in the unseen caps then keeps its true outline and centroid.
7. Each light: centroid, a point light ``drop_m`` below the ceiling; ``size`` the equivalent
   radius √(area / π); ``extent`` (length, width, yaw) from the blob's principal axes (yaw of the
   length axis from +x, radians, in (−π/2, π/2]); ``shape`` ``panel`` where the length exceeds
   ``panel_aspect`` times the width or the blob fills more than ``panel_fill`` of its bounding box
   (a disc fills π/4), else ``disc``; ``brightness`` the mean composite luminance of its seen
   texels (in units of the median ceiling texel); ``power_w`` = ``power_per_m2`` × area clamped to
   [``power_min_w``, ``power_max_w``] (the image cannot measure emitted power: an exposure-free
   brightness would need a calibrated camera, so the rule is a stated convention).

Parameters (:class:`LightParams`, defaults in brackets):

- mode and grid: ``composite`` [True], ``texel_m`` [0.02: lamps are tens of centimetres across; 1 cm
  took three times as long for the same lights], ``margin_m`` [0.05];
- laser test: ``laser_check`` [True], ``ceiling_tol_m`` [0.12], ``visibility_tol_m`` [0.04],
  ``wall_normal_z`` [0.5], ``wall_band_m`` [0.3], ``depth_height`` [512];
- surface and compositing: ``surface_from_laser`` [True], ``height_cell_m`` [0.02],
  ``height_fill_m`` [0.06], ``saturated_penalty`` [4];
- threshold: ``threshold_fraction`` [0.6], ``max_percentile`` [99.9], ``min_contrast`` [2],
  ``smooth_px`` [1];
- blob tests: ``min_area_m2`` [0.005], ``max_area_m2`` [2], ``min_width_m`` [0.05],
  ``min_solidity`` [0.8], ``min_fill`` [0.6], ``emitter_check`` [True], ``min_saturated_fraction``
  [0.2], ``min_emitter_contrast`` [8], ``reject_margin`` [True], ``laser_min_fraction``
  [0.5], ``complete_unseen`` [True], ``protrusion_m`` [0.025];
- the lights: ``drop_m`` [0.05], ``panel_aspect`` [1.5], ``panel_fill`` [0.89], ``power_per_m2``
  [300], ``power_min_w`` [10], ``power_max_w`` [200].

:meth:`LightParams.thesis` gives the thesis' method (one panorama on the ceiling plane, no laser
test, no margin, no size, shape or emitter test).

Coordinates: everything is in the room frame (Z up, floor z = 0, ceiling z = z_max).  Image row j,
column i of the grid is the texel centred at (x0 + (i + ½) t, y0 + (j + ½) t) with ``grid`` =
{``origin``: (x0, y0), ``texel``: t}: row 0 is the smallest y (plot with ``origin="lower"``).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Sequence

import numpy as np

from ..geometry import apply_transform, invert_transform, points_in_polygon, signed_distance_to_polygon
from .panorama_views import exposure_gains, view_resolution

__all__ = ["LightParams", "LightDetection", "detect_lights", "plot_lights", "ceiling_resolution"]

LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
REASONS = ("laser", "small", "large", "margin", "thin", "shape", "dim")


@dataclasses.dataclass(frozen=True)
class LightParams:
    composite: bool = True
    texel_m: float = 0.02
    margin_m: float = 0.05
    laser_check: bool = True
    ceiling_tol_m: float = 0.12
    visibility_tol_m: float = 0.04
    wall_normal_z: float = 0.5
    wall_band_m: float = 0.3
    depth_height: int = 512
    saturated_penalty: float = 4.0
    surface_from_laser: bool = True
    height_cell_m: float = 0.02
    height_fill_m: float = 0.06
    threshold_fraction: float = 0.6
    max_percentile: float = 99.9
    smooth_px: int = 1
    min_contrast: float = 2.0
    min_area_m2: float = 0.005
    max_area_m2: float = 2.0
    min_width_m: float = 0.05
    min_solidity: float = 0.8
    min_fill: float = 0.6
    emitter_check: bool = True
    min_saturated_fraction: float = 0.2
    min_emitter_contrast: float = 8.0
    reject_margin: bool = True
    laser_min_fraction: float = 0.5
    complete_unseen: bool = True
    protrusion_m: float = 0.025
    drop_m: float = 0.05
    panel_aspect: float = 1.5
    panel_fill: float = 0.89
    power_per_m2: float = 300.0
    power_min_w: float = 10.0
    power_max_w: float = 200.0

    @classmethod
    def thesis(cls, **overrides) -> "LightParams":
        """The thesis' method: one panorama, the ceiling plane, threshold and blobs, nothing rejected."""
        base = dict(composite=False, margin_m=0.0, laser_check=False, surface_from_laser=False,
                    min_contrast=0.0, min_area_m2=0.0, max_area_m2=math.inf, min_width_m=0.0,
                    min_solidity=0.0, min_fill=0.0, reject_margin=False, complete_unseen=False, emitter_check=False,
                    smooth_px=0)
        base.update(overrides)
        return cls(**base)


@dataclasses.dataclass
class LightDetection:
    """What :func:`detect_lights` found.

    ``lights``: dicts with ``id``, ``position`` (x, y, z), ``size`` (equivalent radius, m),
    ``area_m2``, ``shape`` (``disc`` / ``panel``), ``extent`` (length, width, yaw), ``brightness``,
    ``power_w``, and ``solidity``, ``fill``, ``unseen_fraction`` (share of its area grown into
    texels no camera saw).  ``rejected``: dicts with ``id``, ``position`` (x, y), ``area_m2``,
    ``reason`` (one of ``laser``, ``small``, ``large``, ``margin``, ``thin``, ``shape``), ``solidity``,
    ``fill``, ``laser_fraction``.  ``outlines``: id -> (M, 2) room-frame outline of every blob,
    accepted or not.  ``ceiling_image``: (Ny, Nx, 3) float32 composite linear RGB (0 where nothing
    was seen), ``mask``: the thresholded bright texels, ``source``: (Ny, Nx) int, index into
    ``scan_names`` of the scan each texel comes from (−1: none), ``laser_ok``: texels passing the
    laser test, ``grid``: ``origin`` (x0, y0), ``texel`` (m), ``shape`` (Ny, Nx); ``chosen_scan``:
    the thesis mode's panorama (None in composite mode); ``metrics``: flat numbers and strings.
    """

    lights: list
    rejected: list
    ceiling_image: np.ndarray
    mask: np.ndarray
    source: np.ndarray
    grid: dict
    chosen_scan: str | None
    metrics: dict
    scan_names: list = dataclasses.field(default_factory=list)
    laser_ok: np.ndarray | None = None
    outlines: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """What the pipeline caches: everything but the images (they are drawn when detected)."""
        return {"lights": self.lights, "rejected": self.rejected, "grid": self.grid, "chosen_scan": self.chosen_scan,
                "metrics": self.metrics, "scan_names": self.scan_names,
                "outlines": {k: np.asarray(v).tolist() for k, v in self.outlines.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "LightDetection":
        empty = np.zeros((0, 0))
        return cls(lights=list(d["lights"]), rejected=list(d["rejected"]), ceiling_image=np.zeros((0, 0, 3)),
                   mask=empty.astype(bool), source=empty.astype(int), grid=dict(d["grid"]),
                   chosen_scan=d.get("chosen_scan"), metrics=dict(d["metrics"]), scan_names=list(d["scan_names"]),
                   outlines={k: np.asarray(v, dtype=float) for k, v in d.get("outlines", {}).items()})


def _say(progress, line: str) -> None:
    if progress:
        progress(line)


def ceiling_resolution(centre_room, points_room, panorama_height: int) -> np.ndarray:
    """Eq. 3.15 times the panorama's radians per pixel: metres of ceiling per pixel at ``points_room``
    (the ceiling's normal (0, 0, −1); ``inf`` where the point is not above the centre)."""
    p = np.asarray(points_room, dtype=np.float64)
    return view_resolution(centre_room, p, np.broadcast_to([0.0, 0.0, -1.0], p.shape), panorama_height)


def _grid(polygon: np.ndarray, texel: float):
    lo = polygon.min(axis=0)
    hi = polygon.max(axis=0)
    nx = max(1, int(math.ceil((hi[0] - lo[0]) / texel - 1e-9)))
    ny = max(1, int(math.ceil((hi[1] - lo[1]) / texel - 1e-9)))
    xs = lo[0] + (np.arange(nx) + 0.5) * texel
    ys = lo[1] + (np.arange(ny) + 0.5) * texel
    return lo, nx, ny, xs, ys


def _height_map(clouds_room: list, polygon, z_max: float, params: LightParams, lo, nx, ny, xs, ys):
    """Laser surface height per texel: mean z of the points near the ceiling per cell, holes from
    the nearest cell (z_max where nothing is within ``height_fill_m``)."""
    from scipy.ndimage import distance_transform_edt
    cell = max(params.height_cell_m, params.texel_m)
    cx = max(1, int(math.ceil(nx * params.texel_m / cell)))
    cy = max(1, int(math.ceil(ny * params.texel_m / cell)))
    s = np.zeros(cx * cy)
    n = np.zeros(cx * cy)
    for P in clouds_room:
        band = np.abs(P[:, 2] - z_max) <= params.ceiling_tol_m
        Q = P[band]
        i = np.floor((Q[:, 0] - lo[0]) / cell).astype(np.int64)
        j = np.floor((Q[:, 1] - lo[1]) / cell).astype(np.int64)
        ok = (i >= 0) & (i < cx) & (j >= 0) & (j < cy)
        flat = j[ok] * cx + i[ok]
        s += np.bincount(flat, weights=Q[ok, 2], minlength=cx * cy)
        n += np.bincount(flat, minlength=cx * cy)
    h = np.full(cx * cy, np.nan)
    h[n > 0] = s[n > 0] / n[n > 0]
    h = h.reshape(cy, cx)
    hole = ~np.isfinite(h)
    if hole.all():
        return np.full((ny, nx), z_max, np.float32)
    if hole.any():
        dt, (ri, ci) = distance_transform_edt(hole, return_indices=True)
        h = np.where(hole & (dt * cell <= params.height_fill_m), h[ri, ci], h)
        h = np.where(np.isfinite(h), h, z_max)
    ii = np.minimum(((xs - lo[0]) / cell).astype(np.int64), cx - 1)
    jj = np.minimum(((ys - lo[1]) / cell).astype(np.int64), cy - 1)
    return h[np.ix_(jj, ii)].astype(np.float32)


def _scan_view(scan, T, P_room, polygon, z_max, params: LightParams, need_laser: bool):
    """One scan's look at the texel points ``P_room`` (N, 3): rgb, covered, saturated, resolution,
    laser test."""
    from ..preprocess.panorama import distance_image, equirect_angles, equirect_pixel, sample_panorama
    pano = scan.panorama
    lin = np.asarray(pano["linear"], dtype=np.float32)
    H = lin.shape[0]
    centre = np.asarray(pano["centre"], dtype=np.float64).reshape(3)
    B = invert_transform(T)
    P_base = apply_transform(B, P_room)
    rel = P_base - centre
    ang = equirect_angles(rel)              # one pair of arctangents for both image sizes
    rgb, covered = sample_panorama(lin, P_base, centre, coverage=pano["coverage"], angles=ang)
    x, y = equirect_pixel(rel, H, angles=ang)
    row = np.clip(np.rint(y), 0, H - 1).astype(np.int64)
    col = np.mod(np.rint(x), 2 * H).astype(np.int64)
    sat_img = pano.get("saturated")
    sat = np.asarray(sat_img, dtype=bool)[row, col] if sat_img is not None else np.zeros(len(P_room), bool)
    s_room = apply_transform(T, centre[None])[0]
    res = ceiling_resolution(s_room, P_room, H)
    if need_laser:
        hd = int(params.depth_height)
        D = distance_image(scan.cloud.points, None, centre, hd, extend_down=False)
        xd, yd = equirect_pixel(rel, hd, angles=ang)
        d_meas = D[np.clip(np.rint(yd), 0, hd - 1).astype(np.int64), np.mod(np.rint(xd), 2 * hd).astype(np.int64)]
        u = P_room - s_room
        d_exp = np.linalg.norm(u, axis=1)
        u /= d_exp[:, None]
        finite = np.isfinite(d_meas)
        q = s_room + np.where(finite, d_meas, 0.0)[:, None] * u
        ok = finite & (np.abs(q[:, 2] - z_max) <= params.ceiling_tol_m)
        if params.surface_from_laser:       # the texel's own surface point, not something in front of it
            cos_a = np.clip((P_room[:, 2] - s_room[2]) / d_exp, 0.05, 1.0)
            tan_a = np.sqrt(1.0 - cos_a ** 2) / cos_a
            tol = params.visibility_tol_m + d_exp * (math.pi / hd) * tan_a     # + one depth pixel's depth span
            ok &= np.abs(d_meas - d_exp) <= tol
        wall_hit = np.zeros(len(P_room), bool)
        normals = getattr(scan.cloud, "normals", None)
        if params.wall_normal_z > 0 and normals is not None and len(normals) == len(scan.cloud.points):
            # the first surface along the ray is upright: a wall (seen through a frame that is too big)
            nz = np.asarray(normals, dtype=np.float64) @ T[2, :3]
            upright = np.abs(nz) < params.wall_normal_z
            if upright.any():
                Dv = distance_image(scan.cloud.points[upright], None, centre, hd, fill_px=1, extend_down=False)
                dv = Dv[np.clip(np.rint(yd), 0, hd - 1).astype(np.int64),
                        np.mod(np.rint(xd), 2 * hd).astype(np.int64)]
                wall_hit = np.isfinite(dv) & (dv <= d_meas + 0.02)
        idx = np.flatnonzero(ok)
        if idx.size:
            sd = signed_distance_to_polygon(q[idx, :2], polygon)
            ok[idx] = (sd <= -0.5 * params.margin_m) & ~(wall_hit[idx] & (sd > -params.wall_band_m))
        laser_ok = ok
    else:
        laser_ok = np.ones(len(P_room), dtype=bool)
    return {"rgb": rgb.astype(np.float32), "covered": covered, "sat": sat, "res": res, "laser": laser_ok,
            "H": H}


def _gains(views: list, inner: np.ndarray) -> np.ndarray:
    """Per-scan luminance gains that make the panoramas agree on the ceiling (see the module doc)."""
    return exposure_gains([v["rgb"] @ LUMA for v in views],
                          [v["covered"] & ~v["sat"] & v["laser"] & inner for v in views],
                          fallback=[v["covered"] & inner for v in views])


def _blob_geometry(rr: np.ndarray, cc: np.ndarray, texel: float, lo) -> dict:
    """Area, centroid, principal-axis extent, fill and solidity of a blob's texels (rows, cols)."""
    import cv2
    xy = np.column_stack([lo[0] + (cc + 0.5) * texel, lo[1] + (rr + 0.5) * texel])
    n = len(xy)
    area = n * texel * texel
    c = xy.mean(axis=0)
    if n >= 3:
        cov = np.cov((xy - c).T)
        evals, evecs = np.linalg.eigh(cov)
        major = evecs[:, 1]
    else:
        major = np.array([1.0, 0.0])
    yaw = math.atan2(major[1], major[0])
    if yaw <= -math.pi / 2:
        yaw += math.pi
    elif yaw > math.pi / 2:
        yaw -= math.pi
    ax = np.array([math.cos(yaw), math.sin(yaw)])
    ay = np.array([-ax[1], ax[0]])
    u = (xy - c) @ ax
    v = (xy - c) @ ay
    length = float(u.max() - u.min() + texel)
    width = float(v.max() - v.min() + texel)
    if width > length:
        length, width = width, length
        yaw = yaw + math.pi / 2 if yaw <= 0 else yaw - math.pi / 2
    fill = area / max(length * width, 1e-12)
    pts = np.column_stack([cc, rr]).astype(np.int32)
    if n >= 3:
        hull = cv2.convexHull(pts)
        h = hull.reshape(-1, 2).astype(np.float64)
        poly_area = 0.5 * abs(np.sum(h[:, 0] * np.roll(h[:, 1], -1) - np.roll(h[:, 0], -1) * h[:, 1]))
        perim = float(np.sum(np.linalg.norm(h - np.roll(h, -1, axis=0), axis=1)))
        hull_px = poly_area + perim / 2 + 1            # pixel squares, not pixel centres
        solidity = min(1.0, n / hull_px)
    else:
        solidity = 1.0
    return {"area": area, "centroid": c, "length": length, "width": width, "yaw": yaw,
            "fill": float(min(fill, 1.0)), "solidity": float(solidity)}


def _largest_piece(rr: np.ndarray, cc: np.ndarray):
    """The largest 8-connected piece of a set of texels (rows, cols)."""
    import cv2
    if len(rr) == 0:
        return rr, cc
    r0, c0 = rr.min(), cc.min()
    m = np.zeros((rr.max() - r0 + 1, cc.max() - c0 + 1), np.uint8)
    m[rr - r0, cc - c0] = 1
    n, lab = cv2.connectedComponents(m, connectivity=8)
    if n <= 2:
        return rr, cc
    lab_px = lab[rr - r0, cc - c0]
    big = np.argmax(np.bincount(lab_px, minlength=n)[1:]) + 1
    sel = lab_px == big
    return rr[sel], cc[sel]


def _outline(rr, cc, texel, lo) -> np.ndarray:
    import cv2
    r0, c0 = rr.min(), cc.min()
    m = np.zeros((rr.max() - r0 + 3, cc.max() - c0 + 3), np.uint8)
    m[rr - r0 + 1, cc - c0 + 1] = 1
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2))
    k = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    return np.column_stack([lo[0] + (k[:, 0] + c0 - 1 + 0.5) * texel, lo[1] + (k[:, 1] + r0 - 1 + 0.5) * texel])


def _empty(reason: str, names, t0: float, params: LightParams) -> LightDetection:
    z = np.zeros((0, 0), bool)
    return LightDetection(lights=[], rejected=[], ceiling_image=np.zeros((0, 0, 3), np.float32), mask=z,
                          source=np.zeros((0, 0), np.int32), grid={"origin": (0.0, 0.0), "texel": params.texel_m,
                                                                   "shape": (0, 0)},
                          chosen_scan=None, scan_names=list(names), laser_ok=z,
                          metrics={"lights_found": 0, "reason": reason, "scans_used": len(names),
                                   "seconds": time.perf_counter() - t0})


def detect_lights(scans: Sequence, room_from_base: Sequence, polygon, z_max: float,
                  params: LightParams = LightParams(),
                  progress: Callable[[str], None] | None = None) -> LightDetection:
    """Ceiling lights of a room from its scans (see the module doc).

    ``scans``: :class:`~quake_addon.recon.inputs.ScanInput` (or anything with ``name``, ``cloud.points``
    in its base frame, ``has_panorama`` and ``panorama``); ``room_from_base``: one 4 x 4 per scan;
    ``polygon``: the room frame's (K, 2) outline; ``z_max``: the ceiling height.  Scans without a
    panorama are skipped; with none left the detection is empty and ``metrics["reason"]`` says why.
    """
    import cv2
    t0 = time.perf_counter()
    polygon = np.asarray(polygon, dtype=np.float64)
    z_max = float(z_max)
    if len(scans) != len(room_from_base):
        raise ValueError(f"{len(scans)} scans but {len(room_from_base)} poses")
    used, poses = [], []
    for s, T in zip(scans, room_from_base):
        if not getattr(s, "has_panorama", False) or s.panorama is None:
            _say(progress, f"lights: {s.name}: no panorama, skipped")
            continue
        used.append(s)
        poses.append(np.asarray(T, dtype=np.float64))
    names = [s.name for s in used]
    if not used:
        _say(progress, "lights: no scan has a panorama; no lights detected")
        return _empty("no scan has a panorama", names, t0, params)
    if len(polygon) < 3:
        return _empty("the room frame has fewer than 3 vertices", names, t0, params)

    t = float(params.texel_m)
    lo, nx, ny, xs, ys = _grid(polygon, t)
    X, Y = np.meshgrid(xs, ys)
    XY = np.column_stack([X.ravel(), Y.ravel()])
    inside = points_in_polygon(XY, polygon)
    idx_in = np.flatnonzero(inside)
    sd = signed_distance_to_polygon(XY[idx_in], polygon)
    inner_in = sd <= -params.margin_m if params.margin_m > 0 else np.ones(len(idx_in), bool)

    clouds_room = None
    if params.surface_from_laser:
        clouds_room = [apply_transform(T, s.cloud.points) for s, T in zip(used, poses)]
        hmap = _height_map(clouds_room, polygon, z_max, params, lo, nx, ny, xs, ys)
    else:
        hmap = np.full((ny, nx), z_max, np.float32)
    del clouds_room
    P = np.column_stack([XY[idx_in], hmap.ravel()[idx_in].astype(np.float64)])

    # the thesis' choice of one panorama: best mean Eq. 3.15 over the ceiling plane inside the frame
    P_plane = np.column_stack([XY[idx_in], np.full(len(idx_in), z_max)])
    mean_res = []
    for s, T in zip(used, poses):
        H = int(np.asarray(s.panorama["linear"]).shape[0])
        c_room = apply_transform(T, np.asarray(s.panorama["centre"], float).reshape(1, 3))[0]
        r = ceiling_resolution(c_room, P_plane, H)
        mean_res.append(float(np.mean(r)) if np.isfinite(r).all() else math.inf)
    chosen = None
    if not params.composite:
        chosen = int(np.argmin(mean_res))
        _say(progress, f"lights: single-panorama (thesis) mode, the panorama of {names[chosen]} "
                       f"(mean resolution {1000 * mean_res[chosen]:.1f} mm/px)")
        view_scans = [chosen]
    else:
        view_scans = list(range(len(used)))

    views = {}
    for k in view_scans:
        views[k] = _scan_view(used[k], poses[k], P, polygon, z_max, params, params.laser_check)
        _say(progress, f"lights: {names[k]}: {int(views[k]['covered'].sum())}/{len(P)} ceiling texels seen, "
                       f"{int((views[k]['covered'] & views[k]['laser']).sum())} passing the laser test")
    order = list(views)
    vlist = [views[k] for k in order]
    gains = _gains(vlist, inner_in) if len(vlist) > 1 else None
    if gains is None:
        v = vlist[0]
        sel = v["covered"] & ~v["sat"] & v["laser"] & inner_in
        sel = sel if sel.sum() >= 100 else v["covered"]
        gains = np.array([float(np.median(v["rgb"][sel] @ LUMA)) if sel.any() else 1.0])
    gains = np.maximum(gains, 1e-9)

    # per texel: the best-resolution scan among those covering it, laser test passed, unsaturated first
    big = np.inf
    key = np.full((len(vlist), len(P)), big)
    for n_, v in enumerate(vlist):
        kk = v["res"] * np.where(v["sat"], params.saturated_penalty, 1.0) + np.where(v["laser"], 0.0, 1e6)
        key[n_] = np.where(v["covered"], kk, big)
    best = np.argmin(key, axis=0)
    seen = np.isfinite(key[best, np.arange(len(P))])
    rgb = np.zeros((len(P), 3), np.float32)
    laser_t = np.zeros(len(P), bool)
    sat_t = np.zeros(len(P), bool)
    for n_, v in enumerate(vlist):
        sel = seen & (best == n_)
        rgb[sel] = v["rgb"][sel] / gains[n_]
        laser_t[sel] = v["laser"][sel]
        sat_t[sel] = v["sat"][sel]
    src_in = np.where(seen, np.array(order)[best], -1)
    lum = rgb @ LUMA
    valid = seen & laser_t & inner_in
    if valid.sum() < 10:
        det = _empty("no ceiling texel passes the tests (check the frame and the poses)", names, t0, params)
        for k, r in enumerate(mean_res):
            det.metrics[f"mean_resolution_mm_{names[k]}"] = 1000 * r
        return det
    med = float(np.median(lum[valid]))
    if med <= 0:
        med = 1.0
    rgb /= med
    lum /= med

    def full(a, fill=0):
        out = np.full(ny * nx, fill, dtype=np.asarray(a).dtype)
        out[idx_in] = a
        return out.reshape(ny, nx)

    lum_t = lum
    if params.smooth_px > 0:                # median-filtered luminance for the threshold: no specks
        k = 2 * min(int(params.smooth_px), 2) + 1
        lum_t = cv2.medianBlur(full(lum.astype(np.float32), np.float32(0)), k).ravel()[idx_in]
    peak = float(np.percentile(lum_t[valid], params.max_percentile))
    thr = max(params.threshold_fraction * peak, params.min_contrast)
    # a saturated sample is a lower bound of its texel's brightness: bright unless it is ceiling-dim
    bright = seen & ((lum_t >= thr) | (sat_t & (lum >= params.min_contrast)))

    ceiling = np.zeros((ny * nx, 3), np.float32)
    ceiling[idx_in] = rgb
    ceiling = ceiling.reshape(ny, nx, 3)
    lum_img = full(lum.astype(np.float32), np.float32(0))
    mask = full(bright, False)
    laser_img = full(laser_t, False)
    seen_img = full(seen, False)
    inner_img = full(inner_in, False)
    sat_img = full(sat_t, False)
    source = full(src_in.astype(np.int32), np.int32(-1))
    inside_img = inside.reshape(ny, nx)
    # blobs: 8-connected bright texels, grown into the unseen texels where the laser finds the
    # surface hanging below the ceiling (lamp housings in the polar caps)
    if params.complete_unseen:
        protrude = inside_img & ~seen_img & ((z_max - hmap) >= params.protrusion_m)
    else:
        protrude = np.zeros_like(mask)
    grow = mask | protrude
    unseen_img = ~seen_img

    lights, rejected, outlines = [], [], {}
    counts = {r: 0 for r in REASONS}
    blob_no = 0

    def blobs(binary):
        n_l, lab = cv2.connectedComponents(binary.astype(np.uint8), connectivity=8)
        if n_l <= 1:
            return
        flat = lab.ravel()
        order_ = np.argsort(flat, kind="stable")
        bounds = np.searchsorted(flat[order_], np.arange(1, n_l))
        ends = np.append(bounds[1:], len(flat))
        for a, b in zip(bounds, ends):
            ids = order_[a:b]
            yield ids // nx, ids % nx

    margin_band = inside_img & ~inner_img if params.reject_margin and params.margin_m > 0 else None
    cands = []
    for rr, cc in blobs(grow):
        lit = mask[rr, cc]
        if not lit.any():
            continue                        # a protrusion no camera saw lit: not a light we can tell
        laser_frac = float(laser_img[rr, cc][lit].mean())
        if laser_frac < params.laser_min_fraction:
            cands.append((rr[lit], cc[lit], "laser", laser_frac))
        else:                               # its largest piece passing the laser test (or unseen)
            keep = laser_img[rr, cc] | unseen_img[rr, cc]
            r2, c2 = _largest_piece(rr[keep], cc[keep])
            cands.append((r2, c2, None, laser_frac))
    cands.sort(key=lambda c: (float(c[0].mean()), float(c[1].mean())))
    k_light = 0
    for rr, cc, forced, laser_frac in cands:
        g = _blob_geometry(rr, cc, t, lo)
        seen_px = seen_img[rr, cc]
        reason = forced
        if reason is None and g["area"] < params.min_area_m2:
            reason = "small"
        if reason is None and g["area"] > params.max_area_m2:
            reason = "large"
        if reason is None and margin_band is not None:
            r0, r1 = max(rr.min() - 1, 0), min(rr.max() + 2, ny)
            c0, c1 = max(cc.min() - 1, 0), min(cc.max() + 2, nx)
            sub = np.zeros((r1 - r0, c1 - c0), np.uint8)
            sub[rr - r0, cc - c0] = 1
            sub = cv2.dilate(sub, np.ones((3, 3), np.uint8))
            if np.any(sub.astype(bool) & (margin_band[r0:r1, c0:c1] | ~inside_img[r0:r1, c0:c1])):
                reason = "margin"
        if reason is None and g["width"] < params.min_width_m:
            reason = "thin"
        if reason is None and (g["solidity"] < params.min_solidity or g["fill"] < params.min_fill):
            reason = "shape"
        cx_, cy_ = (float(v) for v in g["centroid"])
        sat_frac = float(sat_img[rr, cc][seen_px].mean()) if seen_px.any() else 0.0
        bl = lum_img[rr, cc][seen_px]
        brightness = float(bl.mean()) if bl.size else float("nan")
        if reason is None and params.emitter_check and sat_frac < params.min_saturated_fraction \
                and not brightness >= params.min_emitter_contrast:
            reason = "dim"
        if reason is None:
            ident = f"light_{k_light:02d}"
            k_light += 1
            aspect = g["length"] / max(g["width"], 1e-9)
            shape = "panel" if (aspect > params.panel_aspect or g["fill"] > params.panel_fill) else "disc"
            power = float(np.clip(params.power_per_m2 * g["area"], params.power_min_w, params.power_max_w))
            lights.append({"id": ident, "position": (cx_, cy_, z_max - params.drop_m),
                           "size": math.sqrt(g["area"] / math.pi), "area_m2": g["area"], "shape": shape,
                           "extent": (g["length"], g["width"], g["yaw"]), "brightness": brightness,
                           "power_w": power, "solidity": g["solidity"], "fill": g["fill"],
                           "unseen_fraction": float(unseen_img[rr, cc].mean()), "saturated_fraction": sat_frac})
        else:
            ident = f"blob_{blob_no:02d}"
            blob_no += 1
            counts[reason] += 1
            rejected.append({"id": ident, "position": (cx_, cy_), "area_m2": g["area"], "reason": reason,
                             "solidity": g["solidity"], "fill": g["fill"], "laser_fraction": laser_frac,
                             "saturated_fraction": sat_frac, "brightness": brightness})
        if reason != "small" or g["area"] >= 0.25 * params.min_area_m2:
            outlines[ident] = _outline(rr, cc, t, lo)

    metrics = {"mode": "composite" if params.composite else "single", "lights_found": len(lights),
               "blobs": len(cands), "rejected": len(rejected),
               **{f"rejected_{r}": counts[r] for r in REASONS},
               "threshold": thr, "peak_brightness": peak, "ceiling_median_linear": med,
               "texels_inside": int(inside.sum()), "texels_seen": int(seen.sum()),
               "texels_laser_ok": int((seen & laser_t).sum()), "texel_m": t,
               "scans_used": len(used), "scans_skipped": len(scans) - len(used),
               "chosen_scan": names[chosen] if chosen is not None else "",
               "seconds": time.perf_counter() - t0}
    for k, n_ in zip(order, range(len(vlist))):
        metrics[f"gain_{names[k]}"] = float(gains[n_])
    for k, r in enumerate(mean_res):
        metrics[f"mean_resolution_mm_{names[k]}"] = 1000 * r
    _say(progress, f"lights: {len(lights)} found, {len(rejected)} blobs rejected "
                   f"({', '.join(f'{r} {counts[r]}' for r in REASONS if counts[r])}), "
                   f"threshold {thr:.2f} x ceiling median, {metrics['seconds']:.1f} s")
    return LightDetection(lights=lights, rejected=rejected, ceiling_image=ceiling, mask=mask, source=source,
                          grid={"origin": (float(lo[0]), float(lo[1])), "texel": t, "shape": (ny, nx)},
                          chosen_scan=names[chosen] if chosen is not None else None, metrics=metrics,
                          scan_names=names, laser_ok=laser_img, outlines=outlines)


def plot_lights(detection: LightDetection, polygon, path) -> None:
    """PNG for people: the composite ceiling (tone mapped) and the mask with the blobs (accepted
    green and numbered, rejected red with their reason) and the frame polygon."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_path

    poly = np.asarray(polygon, dtype=np.float64)
    img = np.asarray(detection.ceiling_image, dtype=np.float32)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    if img.size:
        ny, nx = img.shape[:2]
        t = detection.grid["texel"]
        x0, y0 = detection.grid["origin"]
        ext = (x0, x0 + nx * t, y0, y0 + ny * t)
        lum = img @ LUMA
        seen = lum > 0
        ref = float(np.percentile(lum[seen], 50)) if seen.any() else 1.0
        tone = img / (2.5 * max(ref, 1e-9))
        tone = tone / (1.0 + tone)                        # Reinhard, then sRGB-ish gamma
        tone = np.clip(tone, 0, 1) ** (1 / 2.2)
        axes[0].imshow(tone, origin="lower", extent=ext, interpolation="nearest")
        axes[1].imshow(detection.mask, origin="lower", extent=ext, cmap="gray", interpolation="nearest")
    closed = np.vstack([poly, poly[:1]]) if len(poly) else poly
    for ax in axes:
        if len(closed):
            ax.plot(closed[:, 0], closed[:, 1], "-", color="tab:blue", lw=1)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    for li in detection.lights:
        o = detection.outlines.get(li["id"])
        if o is not None and len(o):
            o = np.vstack([o, o[:1]])
            for ax in axes:
                ax.plot(o[:, 0], o[:, 1], "-", color="lime", lw=1.2)
        x, y = li["position"][:2]
        axes[1].text(x, y, li["id"].split("_")[-1], color="lime", ha="center", va="center", fontsize=9,
                     fontweight="bold")
    for rj in detection.rejected:
        o = detection.outlines.get(rj["id"])
        if o is None or not len(o):
            continue
        o = np.vstack([o, o[:1]])
        axes[1].plot(o[:, 0], o[:, 1], "-", color="red", lw=0.8)
        if rj["reason"] != "small":
            axes[1].text(rj["position"][0], rj["position"][1], rj["reason"], color="red", fontsize=7,
                         ha="center", va="bottom")
    m = detection.metrics
    axes[0].set_title(f"ceiling ({m.get('mode', '')}{', ' + detection.chosen_scan if detection.chosen_scan else ''})")
    axes[1].set_title(f"threshold {m.get('threshold', float('nan')):.2f}: {m.get('lights_found', 0)} lights, "
                      f"{m.get('rejected', 0)} rejected")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
