"""Edge-preserving denoising of the LRF distance image D guided by the intensity image R (thesis 3.2.3).

The raw ranges carry a few centimetres of noise, far too much to take normals from neighbouring
points (Eq. 3.4); a Gaussian blur removes the noise but also blurs depth edges, pulling the points of
a thin object towards the wall behind it.  The thesis therefore uses a *trilateral filter* [31] and
takes the edge information from the reflected-infrared intensity image R, which the LRF measures
with the same beam (so it is registered to D exactly, unlike the RGB camera, which is off by a few
pixels).  Thesis parameters: 3 px, 0.2 m, 100 for intensities in [0, 2^15].

Weights (on the native scanline x step grid, never on a resampled image), for q in the (2r+1)^2
window around p, q valid::

    w(p, q) = exp(-|p − q|^2 / 2σs^2) · exp(-(D(p) − D(q))^2 / 2σd^2) · exp(-(R(p) − R(q))^2 / 2σr^2)

with |p − q| in grid pixels (a step is 0.25° of beam angle, a scanline 0.5° of head angle).
Two estimators share these weights (``order``):

- ``order=0``: the weighted mean ``D'(p) = Σ w D(q) / Σ w`` — the filter of [31] as the thesis
  describes it.
- ``order=1`` (default): the weighted least-squares plane ``D(q) ≈ D'(p) + g · (q − p)`` over the
  same window, D'(p) its value at p.  Why: on a wall seen obliquely D has a steep slope across the
  window (centimetres per pixel), and the intensity term makes the weights differ from pixel to
  pixel with the intensity noise; a weighted *mean* of a sloped signal then moves by (weight jitter)
  x (slope), independently at neighbouring pixels, and that noise is what Eq. 3.4's derivatives
  amplify.  Fitting the slope removes it.  On the synthetic room of the tests (10 mm range noise,
  intensity noise σ 30) the median normal error on planes is ~7° with order 0 and ~1.4° with
  order 1 (raw: ~27°; a plain Gaussian: ~1.2°, but it drags 8% of the points near depth edges
  across them, the trilateral filter none).  With noise-free intensities both orders give ~1.3-1.4°.
  Cost: order 1 takes about twice the time of order 0 (~1.5 s of CPU for 720 x 1081).  This is the
  "tilting" idea of Choudhury & Tumblin (below), done by regression instead of a pre-computed
  gradient.

References and what differs:

- [31] of the thesis: S. Oishi, R. Kurazume, Y. Iwashita, T. Hasegawa, "Denoising of Range Images
  using a Trilateral Filter and Belief Propagation", IROS 2011, pp. 2020-2027: a bilateral filter on
  the range image with a third weight on laser reflectivity.  Those are the weights here; their
  belief-propagation inpainting of missing ranges is *not* done — invalid pixels stay invalid.
- P. Choudhury, J. Tumblin, "The Trilateral Filter for High Contrast Images and Meshes",
  EGSR 2003, is a different filter of the same name: a single-image bilateral filter tilted along a
  smoothed gradient with an adaptive neighbourhood.  Here the third term instead comes from a
  second image: a joint (cross) bilateral filter guided by R, with the range term on D kept; only
  the tilt (order 1) is borrowed from them.

Implementation: numpy over the window offsets.  For each offset o the weights of all pixel pairs
(p, p + o) are computed at once on shifted views; since w(p, p+o) = w(p+o, p) each pair is computed
once and accumulated into both pixels.  Row tiles (cache-sized) run in threads (numpy releases the
GIL).  Invalid pixels are set to a far-away distance so that their weight underflows to exactly 0.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .range_geometry import DMIN_MM

__all__ = ["trilateral_filter", "filter_ranges_mm", "gaussian_range_filter", "range_errors", "edge_migration",
           "INTENSITY_MAX"]

INTENSITY_MAX = 2 ** 15      # the intensity range the thesis' sigma of 100 refers to
TILE_ROWS = 96
_FAR = np.float32(1.0e4)     # metres; stands in for invalid distances: its weight is exp(-huge) = 0


def _default_threads() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def _check(distance_m, intensity, valid):
    D = np.asarray(distance_m, dtype=np.float64)
    if D.ndim != 2:
        raise ValueError(f"distance image must be 2D (scanlines, steps), got shape {D.shape}")
    R = np.asarray(intensity, dtype=np.float32) if intensity is not None else None
    if R is not None and R.shape != D.shape:
        raise ValueError(f"intensity shape {R.shape} differs from distance shape {D.shape}")
    v = np.isfinite(D) & (D > 0)
    if R is not None:
        v &= np.isfinite(R)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != D.shape:
            raise ValueError(f"valid mask shape {valid.shape} differs from distance shape {D.shape}")
        v &= valid
    return D, R, v


def _filter_band(D, R, v, r, sigma_s, a, b, order, ridge):
    """Filter one block; returns the filtered distances (garbage where not v).

    Accumulates, per pixel p, weighted moments of the offsets o = q − p and of ΔD = D(q) − D(p)
    (differences keep float32 exact enough).  Order 0: D' = D + ΣwΔD / Σw.  Order 1: the weighted
    least-squares plane ΔD ≈ c + g·o, D' = D + c.
    """
    H, W = D.shape
    f32 = np.float32
    Dw = np.where(v, D, _FAR).astype(f32)
    Rw = np.where(v, R, 0).astype(f32)
    S0 = v.astype(f32)                               # the centre pixel, weight 1, ΔD = 0
    SD = np.zeros((H, W), f32)
    if order:
        Sx, Sy, Sxx, Sxy, Syy, SxD, SyD = (np.zeros((H, W), f32) for _ in range(7))
    vf = v.astype(f32) if a == 0 else None           # without a range term the masks do the work
    t_buf, w_buf, u_buf = (np.empty((H, W), f32) for _ in range(3))
    inv2s2 = 1.0 / (2.0 * sigma_s * sigma_s)
    for dy in range(0, r + 1):
        if dy >= H:
            break
        for dx in range(-r, r + 1):
            if (dy == 0 and dx <= 0) or abs(dx) >= W:
                continue
            h, w = H - dy, W - abs(dx)
            xa = max(0, -dx)
            A = (slice(0, h), slice(xa, xa + w))                  # p
            B = (slice(dy, dy + h), slice(xa + dx, xa + dx + w))  # q = p + (dy, dx)
            t, wt, u = t_buf[:h, :w], w_buf[:h, :w], u_buf[:h, :w]
            np.subtract(Dw[A], Dw[B], out=t)                      # D(p) − D(q)
            np.multiply(t, t, out=wt)
            wt *= f32(-a)
            if b:
                np.subtract(Rw[A], Rw[B], out=u)
                np.multiply(u, u, out=u)
                u *= f32(-b)
                wt += u
            wt += f32(-(dy * dy + dx * dx) * inv2s2)
            np.exp(wt, out=wt)
            if vf is not None:
                wt *= vf[A]
                wt *= vf[B]
            S0[A] += wt
            S0[B] += wt
            np.multiply(wt, t, out=t)                             # w·(D(p) − D(q)) = −w·ΔD seen from p
            SD[A] -= t
            SD[B] += t
            if not order:
                continue
            for coef, acc_a, acc_b, sign_b in ((dx, Sx, Sx, -1), (dy, Sy, Sy, -1), (dx * dx, Sxx, Sxx, 1),
                                               (dx * dy, Sxy, Sxy, 1), (dy * dy, Syy, Syy, 1)):
                if coef:
                    np.multiply(wt, f32(coef), out=u)
                    acc_a[A] += u
                    if sign_b > 0:
                        acc_b[B] += u
                    else:
                        acc_b[B] -= u
            # seen from q the offset is −o and ΔD is −ΔD: o·ΔD is the same for both pixels
            for coef, acc in ((dx, SxD), (dy, SyD)):
                if coef:
                    np.multiply(t, f32(-coef), out=u)
                    acc[A] += u
                    acc[B] += u
    with np.errstate(invalid="ignore", divide="ignore"):
        if not order:
            return Dw + SD / S0
        # solve [[S0, Sx, Sy], [Sx, Sxx+λS0, Sxy], [Sy, Sxy, Syy+λS0]] (c, gx, gy) = (SD, SxD, SyD) for c
        s0 = S0.astype(np.float64)
        sx, sy, sxy = Sx.astype(np.float64), Sy.astype(np.float64), Sxy.astype(np.float64)
        sxx, syy = Sxx + ridge * s0, Syy + ridge * s0
        bd, bx, by = SD.astype(np.float64), SxD.astype(np.float64), SyD.astype(np.float64)
        m00 = sxx * syy - sxy * sxy                   # cofactors of the first column
        m10 = sx * syy - sxy * sy
        m20 = sx * sxy - sxx * sy
        det = s0 * m00 - sx * m10 + sy * m20
        c = (bd * m00 - bx * m10 + by * m20) / det
        fallback = ~(np.abs(det) > 1e-6 * s0 * np.abs(m00)) | ~np.isfinite(c)
        c[fallback] = (bd / s0)[fallback]
        return Dw + c


def _run_bands(D, R, v, r, fn, wrap_rows, threads):
    H = D.shape[0]
    if wrap_rows and H > 2 * r:
        D, R, v = (np.concatenate([x[-r:], x, x[:r]]) for x in (D, R, v))
        off = r
    else:
        off = 0
    # tiles of about TILE_ROWS rows keep the ~12 work arrays of a tile in the CPU cache
    n_tiles = max(1, int(round(H / max(TILE_ROWS, 2 * r))))
    edges = np.linspace(0, H, n_tiles + 1).astype(int)
    n = max(1, min(threads or _default_threads(), n_tiles))
    out = np.empty((H,) + D.shape[1:], dtype=np.float64)

    def work(i):
        lo, hi = edges[i] + off, edges[i + 1] + off           # rows of the (padded) input to keep
        a0, a1 = max(0, lo - r), min(D.shape[0], hi + r)      # with a halo of r rows
        out[edges[i]:edges[i + 1]] = fn(D[a0:a1], R[a0:a1], v[a0:a1])[lo - a0:hi - a0]

    if n == 1:
        for i in range(n_tiles):
            work(i)
    else:
        with ThreadPoolExecutor(n) as pool:
            list(pool.map(work, range(n_tiles)))
    return out


def trilateral_filter(distance_m, intensity, valid=None, *, spatial_sigma_px: float = 3.0,
                      distance_sigma_m: float = 0.2, intensity_sigma: float = 100.0,
                      radius_px: int | None = None, order: int = 1, ridge_px2: float = 0.05,
                      wrap_rows: bool = False, threads: int | None = None) -> np.ndarray:
    """Trilateral filter of a distance image guided by the intensity image (thesis 3.2.3, ref [31]).

    Parameters
    ----------
    distance_m : (K, steps) distances in metres on the native grid (rows = scanlines).
    intensity : (K, steps) reflected intensity R, on the LRF's scale [0, 2^15] (the guide).
    valid : optional (K, steps) bool; pixels that are False, non-finite or <= 0 are invalid.
    spatial_sigma_px : σs of the spatial Gaussian in grid pixels (thesis: 3 px).
    distance_sigma_m : σd of the Gaussian on distance differences (thesis: 0.2 m); ``inf`` drops it.
    intensity_sigma : σr of the Gaussian on intensity differences (thesis: 100 for [0, 2^15]);
        ``inf`` drops the guide (a plain bilateral filter).
    radius_px : window half-size r, the window is (2r+1)^2; default ceil(2 σs) (6 px for 3 px).
    order : 1 fits a weighted plane (default), 0 takes the weighted mean (module docstring).
    ridge_px2 : order 1 only: a small ridge on the slope (px², times the weight sum) that keeps the
        fit stable where the valid neighbours lie on a line; the slope shrinks towards 0 there.
    wrap_rows : the first and last scanlines are neighbours (a full 360° turn,
        see :func:`~quake_addon.preprocess.range_geometry.is_full_turn`).
    threads : row bands filtered in parallel (default: the CPUs available, at most 8).

    Returns float64 metres of the input's shape.  Invalid pixels neither contribute to their
    neighbours nor are filled: their input value is returned unchanged.
    """
    D, R, v = _check(distance_m, intensity, valid)
    if R is None:
        R = np.zeros(D.shape, np.float32)
        intensity_sigma = math.inf
    if not spatial_sigma_px > 0:
        raise ValueError(f"spatial_sigma_px must be > 0, got {spatial_sigma_px}")
    if not (distance_sigma_m > 0 and intensity_sigma > 0):
        raise ValueError("distance_sigma_m and intensity_sigma must be > 0 (inf disables a term)")
    r = int(math.ceil(2.0 * spatial_sigma_px)) if radius_px is None else int(radius_px)
    if r < 0:
        raise ValueError(f"radius_px must be >= 0, got {radius_px}")
    a = 0.0 if math.isinf(distance_sigma_m) else 1.0 / (2.0 * distance_sigma_m ** 2)
    b = 0.0 if math.isinf(intensity_sigma) else 1.0 / (2.0 * intensity_sigma ** 2)
    if r == 0 or not v.any():
        return D.copy()

    if order not in (0, 1):
        raise ValueError(f"order must be 0 (weighted mean) or 1 (weighted plane), got {order}")

    def fn(Db, Rb, vb):
        return _filter_band(Db, Rb, vb, r, spatial_sigma_px, a, b, order, ridge_px2)

    filt = _run_bands(D, R, v, r, fn, wrap_rows, threads)
    out = D.copy()
    out[v] = filt[v]
    return out


def filter_ranges_mm(ranges_mm, intensity, *, dmin_mm: float = DMIN_MM, **kwargs) -> np.ndarray:
    """:func:`trilateral_filter` on raw LRF ranges (mm, error codes < DMIN): float64 mm, codes kept.

    The result can go straight to :func:`~quake_addon.preprocess.range_geometry.grid_points`.
    """
    r = np.asarray(ranges_mm)
    valid = np.isfinite(r) & (r >= dmin_mm)
    d = np.where(valid, r.astype(np.float64) * 1e-3, np.nan)
    f = trilateral_filter(d, intensity, valid, **kwargs)
    return np.where(valid, f * 1e3, r.astype(np.float64))


def gaussian_range_filter(distance_m, valid=None, *, spatial_sigma_px: float = 3.0,
                          radius_px: int | None = None, wrap_rows: bool = False) -> np.ndarray:
    """Plain Gaussian blur of a distance image over its valid pixels (normalised convolution).

    The baseline the thesis rejects because it blurs edges; the same window as
    :func:`trilateral_filter`.  Invalid pixels neither contribute nor are filled.
    """
    from scipy.ndimage import gaussian_filter

    D, _, v = _check(distance_m, None, valid)
    r = int(math.ceil(2.0 * spatial_sigma_px)) if radius_px is None else int(radius_px)
    trunc = max(r, 1) / spatial_sigma_px
    mode = ("wrap", "constant") if wrap_rows else "constant"
    num = gaussian_filter(np.where(v, D, 0.0), spatial_sigma_px, mode=mode, truncate=trunc)
    den = gaussian_filter(v.astype(np.float64), spatial_sigma_px, mode=mode, truncate=trunc)
    out = D.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        out[v] = num[v] / den[v]
    return out


# ------------------------------------------------------------------------------------ metrics
def range_errors(filtered, true, mask=None) -> dict:
    """Statistics of ``filtered − true`` (same units, any shape) over ``mask`` and finite pixels.

    Returns ``{"n", "rms", "mean", "mae", "p95", "max"}`` (mean is the bias; p95 and max of |error|).
    """
    f = np.asarray(filtered, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    ok = np.isfinite(f) & np.isfinite(t)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    e = (f - t)[ok]
    if e.size == 0:
        return {"n": 0, "rms": float("nan"), "mean": float("nan"), "mae": float("nan"),
                "p95": float("nan"), "max": float("nan")}
    ae = np.abs(e)
    return {"n": int(e.size), "rms": float(np.sqrt(np.mean(e * e))), "mean": float(e.mean()),
            "mae": float(ae.mean()), "p95": float(np.percentile(ae, 95)), "max": float(ae.max())}


def edge_migration(filtered_P, true_object_ids, true_P, valid=None, *, origin=(0.0, 0.0, 0.0),
                   band_px: int = 3, window_px: int | None = None, min_jump_m: float = 0.05,
                   return_masks: bool = False):
    """Fraction of the points near depth edges that the filter moved across the edge.

    A depth edge lies between two 4-neighbours of different ``true_object_ids`` whose true
    distances from ``origin`` differ by more than ``min_jump_m``; the points within ``band_px``
    pixels of one are the edge band.  A band point has *migrated* when its filtered position is
    closer to the other surface than to its own: the nearest true point (``true_P``, the noiseless
    grid) of another id within ``window_px`` (default ``band_px + 2``) pixels is nearer than the
    nearest true point of its own id.  A Gaussian blur pulls thin objects and corners into the
    background this way; an edge-preserving filter should not.

    ``filtered_P``, ``true_P``: (K, steps, 3) metres; ``true_object_ids``: (K, steps) ints, < 0 for
    no object; ``valid``: optional mask of the filtered points.  Returns the fraction (0 when there is
    no band), or ``(fraction, band, migrated)`` masks with ``return_masks``.
    """
    fP = np.asarray(filtered_P, dtype=np.float64)
    tP = np.asarray(true_P, dtype=np.float64)
    ids = np.asarray(true_object_ids)
    if fP.shape != tP.shape or fP.shape[:2] != ids.shape or fP.shape[-1] != 3:
        raise ValueError(f"shapes differ: filtered {fP.shape}, true {tP.shape}, ids {ids.shape}")
    ok_t = (ids >= 0) & np.isfinite(tP).all(axis=2)
    ok = ok_t & np.isfinite(fP).all(axis=2)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    dist = np.where(ok_t, np.linalg.norm(tP - np.asarray(origin, dtype=np.float64), axis=2), np.nan)
    H, W = ids.shape
    edge = np.zeros((H, W), dtype=bool)
    with np.errstate(invalid="ignore"):
        for a, b in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                     ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))):
            jump = ok_t[a] & ok_t[b] & (ids[a] != ids[b]) & (np.abs(dist[a] - dist[b]) > min_jump_m)
            edge[a] |= jump
            edge[b] |= jump
    from scipy.ndimage import binary_dilation
    band = binary_dilation(edge, structure=np.ones((2 * band_px + 1,) * 2, bool)) & ok
    rows, cols = np.nonzero(band)
    w = band_px + 2 if window_px is None else int(window_px)
    own = np.full(rows.size, np.inf)
    other = np.full(rows.size, np.inf)
    p = fP[rows, cols]
    my_id = ids[rows, cols]
    for dy in range(-w, w + 1):
        for dx in range(-w, w + 1):
            rr, cc = rows + dy, cols + dx
            inside = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
            rr, cc = np.clip(rr, 0, H - 1), np.clip(cc, 0, W - 1)
            q_ok = inside & ok_t[rr, cc]
            d = np.linalg.norm(p - tP[rr, cc], axis=1)
            d = np.where(q_ok, d, np.inf)
            same = ids[rr, cc] == my_id
            own = np.where(same, np.minimum(own, d), own)
            other = np.where(~same, np.minimum(other, d), other)
    moved = other < own
    migrated = np.zeros((H, W), dtype=bool)
    migrated[rows[moved], cols[moved]] = True
    frac = float(moved.mean()) if rows.size else 0.0
    return (frac, band, migrated) if return_masks else frac
