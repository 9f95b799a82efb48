"""Panorama stitching of a scan spot's camera frames into one equirectangular image (thesis 3.2.2).

The scanner's wide-angle camera takes a frame every 5° of head angle (72 per turn).  The thesis
merges them into one equirectangular image, placing every frame "from the angles of the servo
motor and pre-calibrated dimensions of the scanner, rather than estimated from images" — no
feature matching.  Here:

1. **Geometry (inverse warp).**  The panorama is a view from one centre of projection, the
   *panorama centre*: the rotation axis at the camera's height, ``c = (0, 0, camera.offset_m[2])``
   in the scanner-base frame.  Its pixel (row, column) looks along base-frame azimuth θ and
   elevation φ of :func:`~quake_addon.preprocess.range_geometry.equirect_directions`
   (column 0 at azimuth 180°, azimuth decreasing to the right, row 0 straight up; width = 2 x
   height), the same convention as the LRF's ``equirect_view``, so panorama, distance and normal
   images line up pixel for pixel.  For each panorama pixel and each frame i whose field of view
   contains it, the pixel's ray is taken into camera i (``R_base_from_cam = Rz(ψ_i) ·
   R_head_from_camera``, ψ_i the frame's ``head_angle_deg``), projected with the calibrated fisheye
   (:func:`~quake_addon.scanner.calibration.project`, vectorised) and sampled with ``cv2.remap``
   (bilinear).
2. **Parallax.**  The camera does not sit on the axis: its centre is ``camera.offset_m`` from it
   (default 5 cm forward along the optical axis, 6 cm up; the height is absorbed by placing the
   panorama centre at the camera height).  A frame sees a surface point at distance ρ from a
   position 5 cm off the panorama centre, so taking the pixel's *direction* alone (a point at
   infinity) misplaces it by about ``b · sin(γ) / ρ`` radians, b = 5 cm and γ the angle between the
   ray and the offset: ~0.1° at 1 m straight ahead, ~2° at 1 m at 45° off-axis (the floor under the
   scanner, seen ~60° below the optical axis).  Neighbouring frames look at the same point from
   nearly the same place, so the seams stay sharp, but the whole image is slightly distorted
   against the LRF's geometry.  With a distance image (``distance=``, metres from the panorama
   centre, e.g. :func:`distance_image` of the LRF points) the warp is *depth-aware*: the pixel's
   point ``X = c + ρ(θ, φ) · d`` is projected instead of the direction ``d``, which removes the
   parallax up to the error of ρ (:func:`parallax_misregistration` measures both).  Points that the
   camera sees but that are occluded from the panorama centre (or the reverse, ~5 cm of
   disocclusion behind edges) are not modelled.
3. **Vignetting** (thesis: "naive cos⁴ model" [30]): each sample is divided by ``cos⁴ θ_c`` of its
   ray angle θ_c from camera i's optical axis (``vignetting_exponent``).  Pixels with θ_c above
   ``max_angle_deg`` (default 65°) are not used: cos⁴ is 0.032 there (0.0625 at 60°), so the
   correction amplifies noise and 8-bit quantisation 16-31x, and the fisheye's corners lie beyond.
   A frame still covers elevations ±65° at its centre column, so the panorama covers ±65° except
   the polar caps (as in the thesis: "except polar regions").
4. **AE/AWB compensation** (Eq. 3.3): per-frame, per-channel multipliers α_i with
   ``α_i Σ w_ij I_i = α_j Σ w_ij I_j`` over the overlap of neighbouring frames i, j = i + 1 (the
   wrap pair last-first included for a full turn), ``w_ij = w_i · w_j``, and ``Π α_i = 1``; in the
   log domain each pair gives ``log α_i − log α_j = log S_j − log S_i``.  The N pair rows plus the
   normalisation row form an over-determined linear system solved by least squares per channel
   (:func:`solve_colour_multipliers`); its residual (the loop's inconsistency) is returned.  The
   sums use only pixels valid and unsaturated (8-bit value >= ``saturation_level`` in any channel,
   in either frame) in both frames.  Since the camera's signal is ``e · g_c · cos⁴ θ · L``, α_i
   recovers ``1 / (e_i g_i)`` up to the normalisation.
5. **Blending** (Eqs. 3.1-3.2): ``I = Σ α_i I_i w_i / Σ w_i`` with ``w_i(θ) = exp(−(θ − θ_i)² / σ²)``,
   θ the pixel's azimuth, θ_i frame i's (its head angle: the optical axis is along head +x),
   differences wrapped to (−180°, 180°], σ = 2.5° (half the 5° interval).  Frames farther than
   ``blend_radius_sigma`` σ (default 3σ = 7.5°: weight e⁻⁹ ≈ 1e-4) from a pixel's azimuth are not
   sampled at all; this keeps the cost at ~3 frames per pixel.  Saturated samples get their weight
   times ``saturated_weight`` (1e-6): a clipped value counts only where no other frame sees the
   point unclipped.

Output (:class:`Panorama`): float32 linear RGB (radiance in the scale of the frames' geometric-mean
exposure: ``Π α = 1``), the coverage mask, a saturation mask, α (N, 3), the solve residual, and the
seam visibility before and after compensation; :meth:`Panorama.srgb8` gives the 8-bit sRGB image.

Metrics (thesis 3.2.2's claims made measurable):

- *seam visibility* (:class:`Panorama` ``seam_before`` / ``seam_after``): for every neighbouring
  pair, the mean colour of each frame's image of the same pixels in a strip ±``seam_strip_deg``
  around the boundary of their dominant regions (the azimuth midway between θ_i and θ_j); the
  step is ``mean_c |M_i − M_j| / ((M_i + M_j) / 2)``, averaged over the pairs.  Comparing the two
  frames' images of the same pixels cancels the scene's own texture, so what remains is exactly
  the colour jump a seam shows (plus noise and residual misregistration).
- :func:`colour_error`: against a ground-truth equirect of the virtual room ray-cast from the
  panorama centre (:func:`~quake_addon.preprocess.evaluation.truth_equirect`), after one
  per-channel global gain fit (absolute exposure and white balance are unobservable: Π α = 1
  fixes only ratios).  The truth is the
  scene *radiance* under the camera model's lighting (albedo x irradiance), not the bare albedo:
  the panorama measures radiance, and comparing it with albedo would count shading as error.
- :func:`parallax_misregistration`: the angle between the camera ray a panorama pixel was
  sampled along and the ray to the true surface point, with and without the depth-aware warp.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..geometry import rot_z
from .range_geometry import equirect_directions

__all__ = ["PanoramaParams", "Panorama", "stitch_panorama", "gaussian_weights", "blend_weights",
           "frame_head_angles_deg", "devignette", "panorama_centre", "distance_image", "solve_colour_multipliers",
           "srgb8", "equirect_angles", "equirect_pixel", "sample_panorama", "fill_uncovered", "parallax_misregistration",
           "colour_error", "load_frame", "save_panorama"]

TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True)
class PanoramaParams:
    """Named parameters of :func:`stitch_panorama` (module docstring for the reasons).

    ``height``: panorama rows (width = 2 x height), default 1024 (0.176° per pixel; a frame has
    ~0.11° per pixel at its centre).  ``sigma_deg``: σ of Eq. 3.2 (2.5°, half the frame interval).
    ``blend_radius_sigma``: frames farther than this many σ from a pixel's azimuth are not sampled
    (the radius grows to cover gaps where frames are missing).  ``max_angle_deg``: largest ray
    angle from the optical axis used (vignetting cut-off).  ``vignetting_exponent``: n of cosⁿ.
    ``compensate``: apply Eq. 3.3's α_i.  ``saturation_level``: 8-bit value from which a pixel counts
    as saturated.  ``saturated_weight``: blending weight factor of saturated samples.
    ``seam_strip_deg``: half-width of the strip the seam metric compares.  ``threads``: frames
    warped in parallel (default: CPUs available, at most 4).
    """

    height: int = 1024
    sigma_deg: float = 2.5
    blend_radius_sigma: float = 3.0
    max_angle_deg: float = 65.0
    vignetting_exponent: float = 4.0
    compensate: bool = True
    saturation_level: int = 250
    saturated_weight: float = 1e-6
    seam_strip_deg: float = 1.0
    threads: int | None = None

    def __post_init__(self):
        if int(self.height) < 8:
            raise ValueError(f"panorama height must be >= 8, got {self.height}")
        if not (0 < self.max_angle_deg < 90):
            raise ValueError(f"max_angle_deg must be in (0, 90), got {self.max_angle_deg}")
        if not self.sigma_deg > 0 or not self.blend_radius_sigma > 0:
            raise ValueError("sigma_deg and blend_radius_sigma must be > 0")


@dataclasses.dataclass
class Panorama:
    """A stitched equirectangular panorama (base frame; see module docstring)."""

    linear: np.ndarray              # (H, 2H, 3) float32 linear RGB, 0 where not covered
    coverage: np.ndarray            # (H, 2H) bool: some frame contributed
    saturated: np.ndarray           # (H, 2H) bool: only saturated samples contributed
    alpha: np.ndarray               # (N, 3) Eq. 3.3 multipliers (estimated; applied if params.compensate)
    alpha_residual: np.ndarray      # (3,) RMS residual of the log-domain least squares per channel
    head_angles_deg: np.ndarray     # (N,) frame centres θ_i, sorted, as used
    centre: np.ndarray              # (3,) panorama centre in the scanner-base frame (metres)
    seam_before: float              # seam visibility without compensation
    seam_after: float               # ... of the output (the α_i applied when params.compensate)
    seam_steps_before: np.ndarray   # (P,) per neighbouring pair
    seam_steps_after: np.ndarray
    pairs: np.ndarray               # (P, 2) indices (into head_angles_deg) of the neighbouring pairs
    depth_aware: bool
    params: PanoramaParams
    frame_exposure: np.ndarray | None = None   # (N,) from frame meta where known (NaN otherwise)
    frame_wb_gains: np.ndarray | None = None   # (N, 3)
    linear_uncompensated: np.ndarray | None = None
    seconds: float = 0.0

    @property
    def height(self) -> int:
        return int(self.linear.shape[0])

    @property
    def width(self) -> int:
        return int(self.linear.shape[1])

    def srgb8(self, gain: float = 1.0) -> np.ndarray:
        """8-bit sRGB (H, W, 3) RGB of ``gain`` x the linear image (uncovered pixels black)."""
        return srgb8(self.linear, gain)

    def summary(self) -> dict:
        """JSON-ready figures of the stitch."""
        return {"width": self.width, "height": self.height, "frames": int(len(self.head_angles_deg)),
                "coverage_fraction": float(self.coverage.mean()),
                "coverage_elevation_deg": _coverage_elevation(self.coverage),
                "alpha": self.alpha.tolist(), "alpha_residual": self.alpha_residual.tolist(),
                "alpha_log_product": np.log(self.alpha).sum(axis=0).tolist(),
                "seam_visibility_before": self.seam_before, "seam_visibility_after": self.seam_after,
                "depth_aware": self.depth_aware, "seconds": self.seconds,
                "centre_base_m": self.centre.tolist()}


def _coverage_elevation(coverage: np.ndarray, fraction: float = 0.99) -> list[float]:
    """[lowest, highest] elevation (deg) between which every row is covered to ``fraction``."""
    h = coverage.shape[0]
    _, el = equirect_directions(2 * h, h)
    full = coverage.mean(axis=1) >= fraction
    if not full.any():
        return [0.0, 0.0]
    mid = h // 2
    if not full[mid]:
        return [0.0, 0.0]
    top = mid
    while top > 0 and full[top - 1]:
        top -= 1
    bot = mid
    while bot < h - 1 and full[bot + 1]:
        bot += 1
    return [float(np.degrees(el[bot])), float(np.degrees(el[top]))]


# ----------------------------------------------------------------------------------- helpers
_SRGB_LUT = None


def _srgb_lut() -> np.ndarray:
    global _SRGB_LUT
    if _SRGB_LUT is None:
        x = np.arange(256, dtype=np.float64) / 255.0
        _SRGB_LUT = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    return _SRGB_LUT


def srgb8(linear, gain: float = 1.0) -> np.ndarray:
    """Linear RGB (any shape, ..., 3) to 8-bit sRGB (IEC 61966-2-1), clipped to [0, 1] first.

    A table over the 16-bit quantised value, evaluated at each bin's centre, is within 0.05 LSB of
    the exact curve (the camera model encodes its frames the same way) and ~10x faster than pow.
    """
    global _ENC_LUT
    if _ENC_LUT is None:
        t = (np.arange(_ENC_N + 1) + 0.5) / _ENC_N
        v = np.where(t <= 0.0031308, 12.92 * t, 1.055 * np.power(t, 1 / 2.4) - 0.055)
        _ENC_LUT = np.rint(np.clip(v, 0, 1) * 255).astype(np.uint8)
        _ENC_LUT[-1] = 255
    x = np.asarray(linear, dtype=np.float32) * np.float32(gain)
    x = np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=0.0)
    np.clip(x, 0.0, 1.0, out=x)
    return _ENC_LUT[(x * _ENC_N).astype(np.int32)]


_ENC_N = 65535
_ENC_LUT = None


def _wrap(a):
    """Angles (radians) wrapped to (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), TWO_PI)


def gaussian_weights(azimuth_rad, centres_rad, sigma_rad: float) -> np.ndarray:
    """Eq. 3.2: ``w_i(θ) = exp(−(θ − θ_i)² / σ²)`` for azimuths (M,) and frame centres (N,) -> (N, M).

    The difference is wrapped to (−π, π] (a pixel at 359° is 2° from a frame at 1°).  Note the
    thesis' form: σ² in the denominator, not 2σ².
    """
    d = _wrap(np.asarray(azimuth_rad, dtype=np.float64)[None, :] - np.asarray(centres_rad, dtype=np.float64)[:, None])
    return np.exp(-(d * d) / (sigma_rad * sigma_rad))


def blend_weights(azimuth_rad, centres_rad, sigma_rad: float) -> np.ndarray:
    """Normalised blending weights of Eq. 3.1, ``w_i / Σ_j w_j`` (N, M): they sum to 1 per azimuth."""
    w = gaussian_weights(azimuth_rad, centres_rad, sigma_rad)
    s = w.sum(axis=0, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(s > 0, w / s, 0.0)


def frame_head_angles_deg(frames) -> np.ndarray:
    """Head angle of each frame from its meta: ``head_angle_deg`` (the servo's), else the target."""
    out = []
    for k, (_, meta) in enumerate(frames):
        v = meta.get("head_angle_deg")
        if v is None:
            v = meta.get("target_angle_deg")
        if v is None:
            raise ValueError(f"frame {meta.get('index', k)} has no head_angle_deg in its metadata")
        out.append(float(v))
    return np.asarray(out, dtype=np.float64)


def panorama_centre(calibration) -> np.ndarray:
    """The panorama's centre of projection in the base frame: the axis at the camera's height."""
    off = np.asarray(calibration.camera.offset_m, dtype=np.float64)
    return np.array([0.0, 0.0, float(off[2])])


def load_frame(image) -> np.ndarray:
    """An RGB uint8 frame from a path (PNG, read with OpenCV) or an array."""
    if isinstance(image, np.ndarray):
        img = image
    else:
        import cv2
        bgr = cv2.imread(os.fspath(image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read frame image {image}")
        img = bgr[..., ::-1]
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"frame must be HxWx3 uint8 RGB, got {img.shape} {img.dtype}")
    return img


def devignette(image, calibration, max_angle_deg: float = 65.0, exponent: float = 4.0):
    """One frame's linear values with the cos⁴ vignetting removed: (float32 (H, W, 3), valid (H, W)).

    ``srgb_decode(I) / cos^n θ`` with θ each pixel's ray angle
    (:func:`~quake_addon.scanner.calibration.ray_angles`); pixels beyond ``max_angle_deg`` are
    invalid (0).  The stitcher does the same on the warped samples (dividing by the cos⁴ of the
    ray it projected); this full-frame form is for inspection and tests.
    """
    from ..scanner.calibration import ray_angles
    img = load_frame(image)
    theta = ray_angles(calibration)
    valid = theta <= math.radians(max_angle_deg)
    v = np.cos(np.minimum(theta, math.radians(max_angle_deg))) ** exponent
    lin = _srgb_lut()[img] / v[..., None].astype(np.float32)
    lin[~valid] = 0.0
    return lin, valid


def equirect_angles(directions) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth θ, elevation φ) of base-frame directions (..., 3): what :func:`equirect_pixel`
    turns into pixels, computed once where the same directions are looked up in images of
    several heights (the two arctangents are most of the cost)."""
    d = np.asarray(directions, dtype=np.float64)
    return np.arctan2(d[..., 1], d[..., 0]), np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))


def equirect_pixel(directions, height: int, *, angles=None) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (column x, row y) of base-frame directions (..., 3) in a (height, 2·height) equirect.

    Inverse of :func:`~quake_addon.preprocess.range_geometry.equirect_directions`: pixel
    centres at integers, x = (π − θ) W / 2π − 0.5 (wraps modulo W), y = (π/2 − φ) H / π − 0.5.
    ``angles``: the directions' :func:`equirect_angles`, when already known.
    """
    w = 2 * height
    az, el = equirect_angles(directions) if angles is None else angles
    x = np.mod((np.pi - az) * (w / TWO_PI) - 0.5, w)
    x = np.where(x >= w, x - w, x)        # -ε mod w can round to w itself
    y = (np.pi / 2 - el) * (height / np.pi) - 0.5
    return x, y


def fill_uncovered(image: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """Copy of an equirect image whose uncovered polar caps repeat each column's nearest covered row.

    For looking up colours of points the camera never saw (the ceiling straight above, the floor
    straight below the scanner): they get the colour at the edge of the covered band rather than
    black.  Uncovered columns stay as they are.
    """
    h, w = coverage.shape
    cov = np.asarray(coverage, dtype=bool)
    anyc = cov.any(axis=0)
    first = np.argmax(cov, axis=0)
    last = h - 1 - np.argmax(cov[::-1], axis=0)
    rows = np.arange(h)[:, None]
    idx = np.clip(rows, first[None, :], last[None, :])
    idx = np.where(anyc[None, :], idx, rows)
    cols = np.broadcast_to(np.arange(w)[None, :], (h, w))
    return image[idx, cols]


def sample_panorama(image: np.ndarray, points, centre, *, coverage: np.ndarray | None = None, angles=None):
    """Bilinear lookup of a (H, 2H[, C]) equirect image at the directions of ``points`` from ``centre``.

    ``points`` (..., 3) in the panorama's (base) frame.  Returns (values (..., C) of the image's
    dtype, covered (...) bool — True where the nearest pixel is in ``coverage``; all True without
    one).  Azimuth wraps around; NaN points give zeros and False.  ``angles``: the
    :func:`equirect_angles` of ``points - centre``, when already known.
    """
    import cv2
    img = np.asarray(image)
    h, w = img.shape[:2]
    p = np.asarray(points, dtype=np.float64)
    shape = p.shape[:-1]
    rel = p.reshape(-1, 3) - np.asarray(centre, dtype=np.float64)
    finite = np.isfinite(rel).all(axis=1)
    rel[~finite] = (1.0, 0.0, 0.0)
    if angles is not None:                 # the direction (1, 0, 0) for the non-finite points, as above
        angles = tuple(np.where(finite, np.asarray(a, np.float64).reshape(-1), 0.0) for a in angles)
    x, y = equirect_pixel(rel, h, angles=angles)
    padded = np.concatenate([img[:, -1:], img, img[:, :1]], axis=1)   # wrap one column each side
    # cv2.remap wants maps below 32767 x 32767: lay the N lookups out as rows of 1024
    n = len(rel)
    cols = 1024
    rows_ = max(1, -(-n // cols))
    mx = np.zeros(rows_ * cols, np.float32)
    my = np.zeros(rows_ * cols, np.float32)
    mx[:n] = x + 1.0
    my[:n] = np.clip(y, 0.0, h - 1.0)
    out = cv2.remap(np.ascontiguousarray(padded), mx.reshape(rows_, cols), my.reshape(rows_, cols),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = out.reshape(rows_ * cols, *img.shape[2:])[:n]
    out[~finite] = 0
    if coverage is not None:
        cov = np.asarray(coverage, dtype=bool)[np.clip(np.rint(y), 0, h - 1).astype(int),
                                               np.mod(np.rint(x), w).astype(int)]
    else:
        cov = np.ones(len(rel), dtype=bool)
    cov &= finite
    return out.reshape(*shape, *img.shape[2:]), cov.reshape(shape)


# ------------------------------------------------------------------------------ depth image
def distance_image(points, valid=None, centre=(0.0, 0.0, 0.0), height: int = 256, *,
                   fill_px: int = 8, extend_down: bool = True) -> np.ndarray:
    """Equirect distance image (height, 2·height) float32 metres from ``centre`` of 3D points.

    For the depth-aware warp: every point (e.g. the LRF grid of
    :func:`~quake_addon.preprocess.range_geometry.grid_points`, base frame) is splatted into
    the pixel of its direction from the panorama centre, keeping the nearest (the surface in
    front wins at edges).  Holes of up to ``fill_px`` pixels (dropouts, the gaps between
    scanlines near the horizon at fine resolutions) take the nearest filled pixel's distance; the
    rest (windows, misses) are ``inf`` — treated as far away, i.e. no parallax correction.  With
    ``extend_down`` the unmeasured cone below the scanner is filled by a horizontal plane
    (:func:`_extend_below`).  The default 256 rows (0.7° per pixel) suit a 0.25° x 0.5° LRF grid: parallax
    changes slowly with distance, so a coarse image suffices.
    """
    from scipy.ndimage import distance_transform_edt
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(P).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(-1)
    rel = P[ok] - np.asarray(centre, dtype=np.float64)
    dist = np.linalg.norm(rel, axis=1)
    keep = dist > 1e-6
    rel, dist = rel[keep], dist[keep]
    w = 2 * height
    x, y = equirect_pixel(rel, height)
    col = np.mod(np.rint(x).astype(np.int64), w)
    row = np.clip(np.rint(y).astype(np.int64), 0, height - 1)
    flat = row * w + col
    img = np.full(height * w, np.inf, dtype=np.float64)
    # nearest per pixel (numpy's unbuffered minimum is exact, and ~20x faster than sorting by pixel)
    np.minimum.at(img, flat, dist)
    img = img.reshape(height, w)
    if extend_down:             # before the hole filling, which would smear the lowest row down
        img = _extend_below(img)
    hole = ~np.isfinite(img)
    if hole.any() and (~hole).any() and fill_px > 0:
        # wrap-aware: pad with a copy of the other side's columns
        pad = fill_px
        ext = np.concatenate([img[:, -pad:], img, img[:, :pad]], axis=1)
        eh = ~np.isfinite(ext)
        dt, (ri, ci) = distance_transform_edt(eh, return_indices=True)
        filled = ext[ri, ci]
        ext = np.where(eh & (dt <= fill_px), filled, ext)
        img = ext[:, pad:-pad]
    return img.astype(np.float32)


def _extend_below(img: np.ndarray, smooth_cols: int = 9) -> np.ndarray:
    """Fill the rows below each column's lowest measured pixel by a horizontal plane.

    The LRF's 90° gap points down into the scanner, so nothing is measured within 45° of the
    nadir, yet the camera sees down to 65° below the horizon — the floor (or the table the scanner
    stands on) at 0.5-1.5 m, where parallax is largest.  Below the lowest measured row the surface
    is assumed to continue as the horizontal plane through that pixel's point (its height
    below the centre, z = ρ sin φ, median over ``smooth_cols`` columns against mixed pixels):
    ρ(φ) = z / sin φ.  Columns whose lowest measurement is above the horizon are left alone.
    """
    from scipy.ndimage import median_filter
    h, w = img.shape
    _, phi = equirect_directions(w, h)
    fin = np.isfinite(img)
    has = fin.any(axis=0)
    last = h - 1 - np.argmax(fin[::-1], axis=0)
    z = np.where(has, img[last, np.arange(w)] * np.sin(phi[last]), np.nan)
    z = np.where(phi[last] < -math.radians(10.0), z, np.nan)          # the plane must be below us
    zs = median_filter(np.nan_to_num(z, nan=0.0), size=smooth_cols, mode="wrap")
    zs = np.where(np.isfinite(z), zs, np.nan)
    rows = np.arange(h)[:, None]
    below = (rows > last[None, :]) & np.isfinite(zs)[None, :] & (phi[:, None] < 0) & ~fin
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = zs[None, :] / np.sin(phi)[:, None]
    out = img.copy()
    out[below] = rho[below]
    return out


def _inverse_depth(distance, height: int) -> np.ndarray:
    """Inverse distance (1/m, 0 where unknown or infinite) resampled to the panorama size.

    Parallax is proportional to 1/ρ, so 1/ρ is what is interpolated (and 'far' is simply 0).
    """
    import cv2
    d = np.asarray(distance, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 2 * d.shape[0]:
        raise ValueError(f"distance image must be (h, 2h), got {d.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(np.isfinite(d) & (d > 0), 1.0 / d, 0.0).astype(np.float32)
    if q.shape[0] != height:
        # wrap-aware: resize with one extra column each side, then crop
        pad = 2
        ext = np.concatenate([q[:, -pad:], q, q[:, :pad]], axis=1)
        sx = 2 * height / q.shape[1]
        big = cv2.resize(ext, (int(round(ext.shape[1] * sx)), height), interpolation=cv2.INTER_LINEAR)
        o = int(round(pad * sx))
        q = big[:, o:o + 2 * height]
    return np.ascontiguousarray(q, dtype=np.float32)


# --------------------------------------------------------------------------------- geometry
@dataclasses.dataclass
class _Band:
    """Where one frame lands in the panorama: columns (s, s+n) unwrapped, the rows of the band."""
    index: int
    psi: float
    start: int
    n: int
    w: np.ndarray          # (n,) Eq. 3.2 weights per column
    az: np.ndarray         # (n,) azimuth per column (unwrapped, radians)
    img: np.ndarray | None = None       # (h, n, 3) float32 devignetted linear samples
    valid: np.ndarray | None = None     # (h, n) bool
    sat: np.ndarray | None = None       # (h, n) bool


class _Geometry:
    """Panorama grid + calibration: computes each frame's band and its camera-frame rays."""

    def __init__(self, calibration, height: int, centres_rad: np.ndarray, params: PanoramaParams):
        self.cal = calibration
        self.h = int(height)
        self.w = 2 * self.h
        self.params = params
        self.sigma = math.radians(params.sigma_deg)
        srt = np.sort(np.mod(centres_rad, TWO_PI))
        # Blend radius: 3σ, grown to reach across a missing frame (half the largest gap + σ); the
        # gap between the ends of a partial turn is no missing frame.
        gaps = np.diff(np.concatenate([srt, srt[:1] + TWO_PI])) if srt.size else np.zeros(0)
        if gaps.size and not _is_full_turn(srt):
            gaps = np.delete(gaps, np.argmax(gaps))          # the turn's open side
        base = params.blend_radius_sigma * self.sigma
        self.radius = min(math.pi, max(base, 0.5 * float(gaps.max()) + self.sigma) if gaps.size else base)
        theta, phi = equirect_directions(self.w, self.h)
        self.theta_max = math.radians(params.max_angle_deg)
        margin = math.radians(12.0)     # parallax can push a sample's elevation past the cut-off
        rows = np.nonzero(np.abs(phi) <= min(math.pi / 2, self.theta_max + margin))[0]
        self.r0, self.r1 = int(rows[0]), int(rows[-1]) + 1
        self.phi = phi[self.r0:self.r1]
        self.cos_phi, self.sin_phi = np.cos(self.phi), np.sin(self.phi)
        self.centre = panorama_centre(calibration)
        self.R_hc = np.asarray(calibration.camera.rotation_head_from_camera, dtype=np.float64)
        self.offset = np.asarray(calibration.camera.offset_m, dtype=np.float64)
        self.cam_w, self.cam_h = int(calibration.camera.width), int(calibration.camera.height)

    def band(self, index: int, psi: float) -> _Band:
        w = self.w
        jc = (math.pi - psi) * w / TWO_PI - 0.5
        half = self.radius * w / TWO_PI
        s, e = int(math.ceil(jc - half)), int(math.floor(jc + half))
        cols = np.arange(s, e + 1)
        az = math.pi - TWO_PI * (cols + 0.5) / w
        d = _wrap(az - psi)
        return _Band(index=index, psi=psi, start=s, n=cols.size, w=np.exp(-(d * d) / (self.sigma ** 2)), az=az)

    def rays(self, band: _Band, inv_depth: np.ndarray | None):
        """Camera-frame rays (h, n, 3) of the band's pixels, the ray angle θ_c and the pixel validity.

        ``inv_depth`` (h, n) 1/ρ from the panorama centre (0 = infinitely far) or None.
        """
        ca, sa = np.cos(band.az), np.sin(band.az)
        d = np.empty((self.r1 - self.r0, band.n, 3))
        d[..., 0] = self.cos_phi[:, None] * ca[None, :]
        d[..., 1] = self.cos_phi[:, None] * sa[None, :]
        d[..., 2] = self.sin_phi[:, None]
        rz = rot_z(band.psi)
        if inv_depth is not None:
            # direction of X − C_i with X = c + ρ d:  d + (c − C_i) / ρ  (scaled by 1/ρ)
            cam_centre = rz @ self.offset
            d += inv_depth[..., None] * (self.centre - cam_centre)[None, None, :]
        pc = d @ (rz @ self.R_hc)          # row vectors: R^T v  ==  v @ R
        th = np.arctan2(np.hypot(pc[..., 0], pc[..., 1]), pc[..., 2])
        return pc, th

    def project(self, pc: np.ndarray, th: np.ndarray):
        """Pixels (u, v) float32 of camera-frame rays and whether each is usable."""
        from ..scanner.calibration import project
        uv = project(self.cal, pc.reshape(-1, 3)).reshape(*pc.shape[:-1], 2)
        u, v = uv[..., 0], uv[..., 1]
        ok = (th <= self.theta_max) & np.isfinite(u) & np.isfinite(v)
        with np.errstate(invalid="ignore"):
            ok &= (u >= -0.5) & (u <= self.cam_w - 0.5) & (v >= -0.5) & (v <= self.cam_h - 0.5)
        return u, v, ok

    def band_columns(self, band: _Band) -> np.ndarray:
        return np.mod(np.arange(band.start, band.start + band.n), self.w)


def _runs(start: int, n: int, w: int):
    """(band slice, panorama slice) pieces of the unwrapped columns start..start+n modulo w."""
    out = []
    k = 0
    while k < n:
        col = (start + k) % w
        m = min(n - k, w - col)
        out.append((slice(k, k + m), slice(col, col + m)))
        k += m
    return out


def _warp_frame(geom: _Geometry, band: _Band, image, inv_depth_full, params: PanoramaParams) -> _Band:
    """Sample one frame into its band: devignetted linear RGB, validity, saturation."""
    import cv2
    q = None
    if inv_depth_full is not None:
        q = inv_depth_full[geom.r0:geom.r1][:, geom.band_columns(band)]
    pc, th = geom.rays(band, q)
    u, v, ok = geom.project(pc, th)
    img = load_frame(image)
    h_b = geom.r1 - geom.r0
    band.img = np.zeros((h_b, band.n, 3), np.float32)
    band.valid = ok
    band.sat = np.zeros((h_b, band.n), bool)
    if not ok.any():
        return band
    # Crop the frame to the pixels the band needs (a strip ~1/5 of the frame): linearise only those.
    u0 = max(int(np.floor(u[ok].min())) - 1, 0)
    u1 = min(int(np.ceil(u[ok].max())) + 2, img.shape[1])
    v0 = max(int(np.floor(v[ok].min())) - 1, 0)
    v1 = min(int(np.ceil(v[ok].max())) + 2, img.shape[0])
    crop = np.ascontiguousarray(img[v0:v1, u0:u1])
    lin = _srgb_lut()[crop]
    mx = np.where(ok, u - u0, 0.0).astype(np.float32)
    my = np.where(ok, v - v0, 0.0).astype(np.float32)
    samp = cv2.remap(lin, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    vig = np.cos(np.where(ok, th, 0.0)) ** params.vignetting_exponent
    samp /= vig[..., None].astype(np.float32)
    samp[~ok] = 0.0
    band.img = samp
    satc = (crop.max(axis=2) >= params.saturation_level).astype(np.float32)
    if satc.any():
        band.sat = (cv2.remap(satc, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) > 0) & ok
    return band


# ------------------------------------------------------------------------- Eq. 3.3 solution
def solve_colour_multipliers(pairs, sums_i, sums_j, n_frames: int):
    """Least-squares α (N, 3) of Eq. 3.3 with Π α = 1, and the RMS residual per channel (3,).

    ``pairs`` (P, 2) frame indices (i, j); ``sums_i``, ``sums_j`` (P, 3): Σ w_ij I_i and Σ w_ij I_j
    over the pair's overlap.  Each pair gives ``log α_i − log α_j = log S_j − log S_i``; the last
    row ``Σ log α = 0`` is the normalisation.  Pairs with a non-positive sum are dropped; frames
    no pair reaches get α = 1 (the minimum-norm solution).  The residual is the RMS of the pair
    rows' residuals: how far the loop of neighbouring ratios fails to close (0 for exact data).
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    si = np.asarray(sums_i, dtype=np.float64).reshape(-1, 3)
    sj = np.asarray(sums_j, dtype=np.float64).reshape(-1, 3)
    alpha = np.ones((n_frames, 3))
    resid = np.zeros(3)
    for c in range(3):
        good = (si[:, c] > 0) & (sj[:, c] > 0) & np.isfinite(si[:, c]) & np.isfinite(sj[:, c])
        pr = pairs[good]
        a = np.zeros((len(pr) + 1, n_frames))
        a[np.arange(len(pr)), pr[:, 0]] = 1.0
        a[np.arange(len(pr)), pr[:, 1]] = -1.0
        a[-1, :] = 1.0
        b = np.concatenate([np.log(sj[good, c]) - np.log(si[good, c]), [0.0]])
        x, *_ = np.linalg.lstsq(a, b, rcond=None)
        alpha[:, c] = np.exp(x)
        if len(pr):
            r = a[:-1] @ x - b[:-1]
            resid[c] = float(np.sqrt(np.mean(r * r)))
    return alpha, resid


def _overlap(bi: _Band, bj: _Band, w: int):
    """Local column ranges of the overlap of two bands: (a_i, b_i, offset j − i) or None."""
    d = (bj.start - bi.start) % w
    if d > w // 2:
        d -= w
    a, b = max(0, d), min(bi.n, d + bj.n)
    return (a, b, d) if b > a else None


def _pair_stats(bi: _Band, bj: _Band, w: int, strip_rad: float):
    """Eq. 3.3 sums over the weighted overlap and the seam-strip means of both frames."""
    ov = _overlap(bi, bj, w)
    if ov is None:
        return None
    a, b, d = ov
    Ii, Ij = bi.img[:, a:b], bj.img[:, a - d:b - d]
    m = bi.valid[:, a:b] & bj.valid[:, a - d:b - d] & ~bi.sat[:, a:b] & ~bj.sat[:, a - d:b - d]
    if not m.any():
        return None
    wij = (bi.w[a:b] * bj.w[a - d:b - d])[None, :] * m
    si = np.einsum("hn,hnc->c", wij, Ii, dtype=np.float64)
    sj = np.einsum("hn,hnc->c", wij, Ij, dtype=np.float64)
    # seam strip: columns within ±strip of the azimuth midway between the two frame centres
    mid = bi.psi + _wrap(bj.psi - bi.psi) / 2.0
    strip = np.abs(_wrap(bi.az[a:b] - mid)) <= strip_rad
    ms = m & strip[None, :]
    if ms.sum() < 16:
        mi = mj = None
    else:
        mi = Ii[ms].mean(axis=0, dtype=np.float64)
        mj = Ij[ms].mean(axis=0, dtype=np.float64)
    return si, sj, mi, mj


def _seam_steps(means, alpha, pairs) -> np.ndarray:
    out = []
    for (i, j), (mi, mj) in zip(pairs, means):
        if mi is None:
            out.append(np.nan)
            continue
        x, y = alpha[i] * mi, alpha[j] * mj
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = np.abs(x - y) / (0.5 * (x + y))
        out.append(float(np.nanmean(rel)))
    return np.asarray(out, dtype=np.float64)


def _merge(geom: _Geometry, bands: list[_Band], alpha: np.ndarray, params: PanoramaParams):
    h, w = geom.h, geom.w
    num = np.zeros((h, w, 3), np.float32)
    den = np.zeros((h, w), np.float32)
    den_unsat = np.zeros((h, w), np.float32)
    r0, r1 = geom.r0, geom.r1
    for b in bands:
        wt = b.w[None, :].astype(np.float32) * b.valid
        wu = wt * ~b.sat
        wt = np.where(b.sat, wt * np.float32(params.saturated_weight), wt).astype(np.float32)
        contrib = b.img * (wt[..., None] * alpha[b.index].astype(np.float32)[None, None, :])
        for bs, ps in _runs(b.start, b.n, w):
            num[r0:r1, ps] += contrib[:, bs]
            den[r0:r1, ps] += wt[:, bs]
            den_unsat[r0:r1, ps] += wu[:, bs]
    cov = den > 0
    out = np.zeros_like(num)
    out[cov] = num[cov] / den[cov][:, None]
    return out, cov, cov & (den_unsat <= 0)


# ---------------------------------------------------------------------------------- stitching
def _is_full_turn(psi_sorted: np.ndarray) -> bool:
    if psi_sorted.size < 3:
        return False
    gaps = np.diff(np.concatenate([psi_sorted, psi_sorted[:1] + TWO_PI]))
    return bool(gaps.max() <= 1.5 * np.median(gaps))


def stitch_panorama(frames: Sequence, calibration, params: PanoramaParams | None = None, *,
                    distance: np.ndarray | None = None, keep_uncompensated: bool = False,
                    progress: Callable[[str], None] | None = None, **overrides) -> Panorama:
    """Stitch a spot's frames into an equirectangular panorama (thesis 3.2.2; module docstring).

    Parameters
    ----------
    frames : sequence of (image, meta): image a PNG path or an RGB uint8 array, meta a dict with
        ``head_angle_deg`` (else ``target_angle_deg``) and optionally ``exposure`` / ``wb_gains``
        (only reported, never used: the compensation is estimated from the images).  ``SpotScan.frames``
        has this form.
    calibration : :class:`~quake_addon.scanner.calibration.ScannerCalibration` (fisheye, mount, offset).
    params : :class:`PanoramaParams`; keyword ``overrides`` replace single fields (``height=512``).
    distance : optional (h, 2h) equirect distance image in metres from the panorama centre (any h;
        :func:`distance_image`): enables the depth-aware (parallax-correcting) warp.
    keep_uncompensated : also return the blend without the α_i (for before/after metrics).
    progress : optional callable receiving one-line messages.
    """
    t0 = time.perf_counter()
    params = dataclasses.replace(params or PanoramaParams(), **overrides)
    if len(frames) == 0:
        raise ValueError("no frames to stitch")
    psi_deg = frame_head_angles_deg(frames)
    order = np.argsort(np.mod(psi_deg, 360.0), kind="stable")
    frames = [frames[k] for k in order]
    psi = np.radians(np.mod(psi_deg[order], 360.0))
    n = len(frames)
    geom = _Geometry(calibration, params.height, psi, params)
    inv_depth = _inverse_depth(distance, geom.h) if distance is not None else None

    bands = [geom.band(i, float(psi[i])) for i in range(n)]
    threads = params.threads or max(1, min(4, _cpus()))

    def work(i):
        return _warp_frame(geom, bands[i], frames[i][0], inv_depth, params)

    if threads > 1:
        with ThreadPoolExecutor(threads) as ex:
            bands = list(ex.map(work, range(n)))
    else:
        bands = [work(i) for i in range(n)]
    t_warp = time.perf_counter() - t0
    if progress:
        progress(f"warped {n} frames in {t_warp:.1f} s")

    # neighbouring pairs in azimuth order (+ the wrap pair of a full turn)
    pairs = [(i, i + 1) for i in range(n - 1)]
    if _is_full_turn(psi):
        pairs.append((n - 1, 0))
    strip = math.radians(params.seam_strip_deg)
    stats, used = [], []
    for i, j in pairs:
        s = _pair_stats(bands[i], bands[j], geom.w, strip)
        if s is not None:
            stats.append(s)
            used.append((i, j))
    pairs_arr = np.asarray(used, dtype=np.int64).reshape(-1, 2)
    if stats:
        si = np.array([s[0] for s in stats])
        sj = np.array([s[1] for s in stats])
        alpha, resid = solve_colour_multipliers(pairs_arr, si, sj, n)
    else:
        alpha, resid = np.ones((n, 3)), np.zeros(3)
    means = [(s[2], s[3]) for s in stats]
    ones = np.ones((n, 3))
    steps_before = _seam_steps(means, ones, used)
    alpha_used = alpha if params.compensate else ones
    steps_after = _seam_steps(means, alpha_used, used)      # the seams of the output image
    linear, cov, sat = _merge(geom, bands, alpha_used, params)
    uncomp = None
    if keep_uncompensated:
        uncomp = linear if not params.compensate else _merge(geom, bands, ones, params)[0]

    exposure = np.array([_num(m.get("exposure")) for _, m in frames])
    gains = np.array([_gains(m.get("wb_gains")) for _, m in frames])
    pano = Panorama(linear=linear, coverage=cov, saturated=sat, alpha=alpha, alpha_residual=resid,
                    head_angles_deg=np.degrees(psi), centre=geom.centre, seam_before=_nanmean(steps_before),
                    seam_after=_nanmean(steps_after), seam_steps_before=steps_before, seam_steps_after=steps_after,
                    pairs=pairs_arr, depth_aware=inv_depth is not None, params=params, frame_exposure=exposure,
                    frame_wb_gains=gains, linear_uncompensated=uncomp, seconds=time.perf_counter() - t0)
    if progress:
        progress(f"blended {n} frames ({len(used)} pairs, α residual {resid.max():.4f}), seams "
                 f"{pano.seam_before:.4f} -> {pano.seam_after:.4f}, {pano.seconds:.1f} s")
    return pano


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _num(v) -> float:
    try:
        return float(v) if v is not None else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def _gains(v) -> list[float]:
    if v is None or len(v) != 3:
        return [float("nan")] * 3
    return [_num(x) for x in v]


def _nanmean(a) -> float:
    a = np.asarray(a, dtype=np.float64)
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")


# ---------------------------------------------------------- comparisons with a reference
def parallax_misregistration(calibration, head_angles_deg, height: int, true_distance: np.ndarray,
                             distance: np.ndarray | None = None,
                             params: PanoramaParams | None = None) -> dict:
    """Misregistration of the warp from parallax: with the assumed depth vs the true depth.

    For every panorama pixel and every frame that samples it, the angle between the camera ray
    the warp used (direction only, or the depth-aware ray with ``distance``) and the ray from that
    camera to the true surface point ``c + ρ_true d`` (``true_distance``, (H, 2H) metres from the
    panorama centre, e.g. :func:`~quake_addon.preprocess.evaluation.truth_equirect`'s).  Per pixel
    the angles are averaged with the blending weights.  Returns mean, median, p95 and max in degrees and in panorama pixels, over
    covered pixels with a finite true distance.
    """
    params = dataclasses.replace(params or PanoramaParams(), height=int(height))
    psi = np.radians(np.mod(np.asarray(head_angles_deg, dtype=np.float64), 360.0))
    geom = _Geometry(calibration, params.height, psi, params)
    q_true = _inverse_depth(true_distance, geom.h)
    q_used = _inverse_depth(distance, geom.h) if distance is not None else None
    known = np.isfinite(np.asarray(true_distance)) if np.asarray(true_distance).shape[0] == geom.h else None
    acc = np.zeros((geom.h, geom.w))
    wsum = np.zeros((geom.h, geom.w))
    for i, p in enumerate(psi):
        b = geom.band(i, float(p))
        cols = geom.band_columns(b)
        pc_u, th_u = geom.rays(b, None if q_used is None else q_used[geom.r0:geom.r1][:, cols])
        _, _, ok = geom.project(pc_u, th_u)
        pc_t, _ = geom.rays(b, q_true[geom.r0:geom.r1][:, cols])
        cosang = np.einsum("hnk,hnk->hn", pc_u, pc_t) / (np.linalg.norm(pc_u, axis=2) * np.linalg.norm(pc_t, axis=2))
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        wt = b.w[None, :] * ok
        for bs, ps in _runs(b.start, b.n, geom.w):
            acc[geom.r0:geom.r1, ps] += (wt * ang)[:, bs]
            wsum[geom.r0:geom.r1, ps] += wt[:, bs]
    m = wsum > 0
    if known is not None:
        m &= known
    else:
        m &= q_true > 0
    per = np.degrees(acc[m] / wsum[m])
    px = per * geom.h / 180.0
    if per.size == 0:
        return {"n": 0}
    return {"n": int(per.size), "mean_deg": float(per.mean()), "median_deg": float(np.median(per)),
            "p95_deg": float(np.percentile(per, 95)), "max_deg": float(per.max()),
            "mean_px": float(px.mean()), "median_px": float(np.median(px)), "p95_px": float(np.percentile(px, 95)),
            "max_px": float(px.max()), "depth_aware": distance is not None}


def colour_error(estimate, truth, mask=None) -> dict:
    """Colour error of a linear panorama against linear ground truth after a per-channel gain fit.

    The gain g_c minimises Σ (g_c E_c − T_c)² over ``mask`` (absolute exposure and white balance
    are unobservable, so one global gain per channel is fitted).  Returns ``nmae`` (Σ|gE − T| / ΣT,
    averaged over channels), ``nrmse`` (RMS / mean), the per-channel figures, the gains, and
    ``srgb_mae`` — the mean absolute difference in 8-bit sRGB levels after scaling both so the
    truth's 99th percentile is white — over the n pixels used.
    """
    E = np.asarray(estimate, dtype=np.float64)
    T = np.asarray(truth, dtype=np.float64)
    m = np.isfinite(E).all(axis=-1) & np.isfinite(T).all(axis=-1)
    if mask is not None:
        m &= np.asarray(mask, dtype=bool)
    e, t = E[m], T[m]
    if len(e) == 0:
        return {"n": 0, "nmae": float("nan"), "nrmse": float("nan")}
    g = (e * t).sum(axis=0) / np.maximum((e * e).sum(axis=0), 1e-30)
    d = e * g - t
    nmae_c = np.abs(d).sum(axis=0) / np.maximum(t.sum(axis=0), 1e-30)
    nrmse_c = np.sqrt((d * d).mean(axis=0)) / np.maximum(t.mean(axis=0), 1e-30)
    k = 1.0 / max(float(np.percentile(t, 99)), 1e-12)
    s_mae = float(np.abs(srgb8(e * g * k).astype(np.int16) - srgb8(t * k).astype(np.int16)).mean())
    return {"n": int(len(e)), "nmae": float(nmae_c.mean()), "nrmse": float(nrmse_c.mean()),
            "nmae_per_channel": nmae_c.tolist(), "gains": g.tolist(), "srgb_mae": s_mae}


def save_panorama(pano: Panorama, png_path, npz_path=None) -> None:
    """Write the 8-bit sRGB PNG and (optionally) the float npz, each atomically."""
    import cv2
    from ..atomic import atomic_path
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(pano.srgb8()[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError("PNG encoding of the panorama failed")
    with atomic_path(Path(png_path)) as tmp:
        tmp.write_bytes(buf.tobytes())
    if npz_path is not None:
        with atomic_path(Path(npz_path)) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, linear=pano.linear, coverage=pano.coverage, saturated=pano.saturated,
                         alpha=pano.alpha, alpha_residual=pano.alpha_residual,
                         head_angles_deg=pano.head_angles_deg, centre=pano.centre)
