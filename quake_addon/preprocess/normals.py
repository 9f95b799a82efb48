"""Normals of the native point grid, Eq. 3.4 of the thesis (3.2.3), and a colour image of them.

``N(x, y) = normalize(∂P/∂x × ∂P/∂y)`` with x = step and y = scanline, the derivatives taken as
central differences ``P(x+1) − P(x−1)`` on the grid itself (no resampling, no neighbour search).
The derivatives amplify range noise, so P must come from the filtered distances (Figs. 3.18, 3.20).
Near the zenith the scanlines' beams converge, so there the y difference spans more scanlines
(:func:`grid_normals`, ``min_baseline_deg``); within about 1° of the zenith there is no normal.

A normal is invalid (NaN) where the pixel or one of the four neighbours it uses is invalid, where the tangent
vectors degenerate, or across a depth jump.  Depth-jump test, for each of the four neighbours: its
distance from the scanner differs from the pixel's own D by more than
``D · Δ · tan(max_incidence_deg) + jump_floor_m``, Δ being the angle (radians) between the two
beams — i.e. more than a surface seen at ``max_incidence_deg`` (default 85°) from its normal gives;
``jump_floor_m`` (default 0.03 m, three times the raw range noise) keeps noise from counting as a
jump at very short range.  A central difference across such a jump would mix two surfaces.

Normals are oriented towards the scanner: flipped where ``N · (P − origin) > 0``.
"""
from __future__ import annotations

import math
import warnings

import numpy as np

__all__ = ["grid_normals", "normal_image", "normal_angle_errors"]


def _neighbours(a, axis, wrap, k=1):
    """a[i+k] and a[i-k] along axis; out-of-range neighbours are NaN (or wrap around)."""
    if wrap:
        return np.roll(a, -k, axis=axis), np.roll(a, k, axis=axis)
    plus = np.full_like(a, np.nan)
    minus = np.full_like(a, np.nan)
    n = a.shape[axis]
    if k < n:
        idx = lambda sl: tuple(sl if i == axis else slice(None) for i in range(a.ndim))  # noqa: E731
        plus[idx(slice(0, n - k))] = a[idx(slice(k, n))]
        minus[idx(slice(k, n))] = a[idx(slice(0, n - k))]
    return plus, minus


def _difference(P, dist, u, axis, wrap, k, tan_max, floor):
    """Central difference P(i+k) − P(i−k) and whether both neighbours pass the depth-jump test."""
    p_plus, p_minus = _neighbours(P, axis, wrap, k)
    d_plus, d_minus = _neighbours(dist, axis, wrap, k)
    u_plus, u_minus = _neighbours(u, axis, wrap, k)
    t = p_plus - p_minus
    smooth = np.isfinite(t).all(axis=2)
    with np.errstate(invalid="ignore"):
        for d_n, u_n in ((d_plus, u_plus), (d_minus, u_minus)):
            delta = np.linalg.norm(u_n - u, axis=2)               # chord ≈ angle between the beams
            smooth &= np.abs(d_n - dist) <= dist * delta * tan_max + floor
    return t, smooth


def grid_normals(P, valid=None, origin=(0.0, 0.0, 0.0), *, wrap_rows: bool = False,
                 max_incidence_deg: float = 85.0, jump_floor_m: float = 0.03,
                 min_baseline_deg: float = 0.5, max_row_stride: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a (K, steps, 3) point grid by Eq. 3.4: (N float32 (K, steps, 3), valid (K, steps)).

    Parameters
    ----------
    P : points in metres (NaN where invalid), from
        :func:`~quake_addon.preprocess.range_geometry.grid_points` on filtered ranges.
    valid : optional mask; defaults to the finite points.
    origin : the scanner position (3,), or per scanline (K, 3) / per pixel (K, steps, 3), e.g. from
        :func:`~quake_addon.preprocess.range_geometry.ray_origins`.
    wrap_rows : the first and last scanlines are neighbours (a full 360° turn).
    max_incidence_deg, jump_floor_m : the depth-jump test (module docstring).
    min_baseline_deg, max_row_stride : near the zenith (α → 0) the beams of neighbouring scanlines
        converge (their separation is sin α · 0.5°) and ∂P/∂y degenerates into range noise along the
        beam.  There the y difference spans ±k scanlines, k per step the smallest that puts the two
        beams ``min_baseline_deg`` apart, as far as the x difference's (2 x 0.25°): k = 1 for |α|
        above 30°, 2 down to 14.5°, ...; steps that would need more than ``max_row_stride`` get no
        normal (|α| below ~0.9°).  On the synthetic room this brings the median error of the
        ceiling at 1-3° from the zenith from 22° (k = 1) to 5°.

    Invalid normals are NaN.  The orientation faces the scanner.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise ValueError(f"points must be a (K, steps, 3) grid, got shape {P.shape}")
    ok = np.isfinite(P).all(axis=2)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    P = np.where(ok[..., None], P, np.nan)
    o = np.asarray(origin, dtype=np.float64)
    if o.ndim == 2:
        o = o[:, None, :]
    rel = P - o
    dist = np.linalg.norm(rel, axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = rel / dist[..., None]
    tan_max = math.tan(math.radians(max_incidence_deg))

    tx, smooth_x = _difference(P, dist, u, 1, False, 1, tan_max, jump_floor_m)
    ok &= smooth_x
    # y: the row stride per step from the typical beam separation of adjacent scanlines
    K, W = dist.shape
    if K > 1:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)      # all-invalid columns
            sep = np.nanmedian(np.linalg.norm(u[1:] - u[:-1], axis=2), axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            need = np.ceil(math.radians(min_baseline_deg) / (2.0 * np.maximum(sep, 1e-12)))
        need = np.where(np.isnan(sep), 1, np.minimum(need, max_row_stride + 1))   # NaN: no valid pixel
        stride = np.maximum(need, 1).astype(np.int64)
    else:
        stride = np.ones(W, dtype=np.int64)
    ty = np.full_like(P, np.nan)
    smooth_y = np.zeros(ok.shape, dtype=bool)
    for k in np.unique(stride[stride <= max_row_stride]):
        cols = stride == k
        t, sm = _difference(P[:, cols], dist[:, cols], u[:, cols], 0, wrap_rows, int(k), tan_max, jump_floor_m)
        ty[:, cols] = t
        smooth_y[:, cols] = sm
    ok &= smooth_y
    n = np.cross(tx, ty)
    norm = np.linalg.norm(n, axis=2)
    scale = np.linalg.norm(tx, axis=2) * np.linalg.norm(ty, axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok &= norm > 1e-9 * scale
        n = n / norm[..., None]
        flip = np.einsum("ijk,ijk->ij", n, rel) > 0
    n[flip] *= -1.0
    n[~ok] = np.nan
    return n.astype(np.float32), ok


def normal_image(normals, valid=None, background=(0, 0, 0)) -> np.ndarray:
    """Colour-coded normals for inspection (thesis Figs. 3.18/3.20): XYZ → RGB, (n + 1) / 2 · 255.

    Returns (K, steps, 3) uint8 on the native grid; invalid normals get ``background``.  Show it as a
    panorama with :func:`~quake_addon.preprocess.range_geometry.equirect_view`.
    """
    n = np.asarray(normals, dtype=np.float64)
    ok = np.isfinite(n).all(axis=-1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    img = np.empty(n.shape, dtype=np.uint8)
    img[...] = np.asarray(background, dtype=np.uint8)
    img[ok] = np.clip(np.rint((n[ok] + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return img


def normal_angle_errors(normals, true_normals, mask=None, *, oriented: bool = True) -> np.ndarray:
    """Angles in degrees between estimated and true normals, for the pixels in ``mask`` (1D array).

    Pixels where either normal is not finite are left out (so the count says how many normals the
    estimate produced).  ``oriented=False`` ignores the sign (angle to the nearer of ±n).
    """
    n = np.asarray(normals, dtype=np.float64)
    t = np.asarray(true_normals, dtype=np.float64)
    ok = np.isfinite(n).all(axis=-1) & np.isfinite(t).all(axis=-1)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    a, b = n[ok], t[ok]
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    dot = np.einsum("ij,ij->i", a, b)
    if not oriented:
        dot = np.abs(dot)
    return np.degrees(np.arccos(np.clip(dot, -1.0, 1.0)))
