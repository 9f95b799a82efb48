"""Looking at room surfaces through the scans' panoramas: shared by the light detector (thesis
3.3.4) and the shell texture (3.3.7).

- :func:`view_resolution`: Eq. 3.15 generalised to any surface, in metres of surface per panorama
  pixel: ‖s − p‖ / cos θ · π / H (θ between the ray and the surface normal); on the ceiling
  (n = (0, 0, −1)) it is the thesis' ∂L/∂θ times the panorama's radians per pixel.
- :func:`exposure_gains`: per-scan gains that make the scans' samples of the same texels agree
  (every scan has its own exposure and white balance): least squares over the pairs' median log
  ratios, tied weakly to each scan's own median.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["view_resolution", "exposure_gains"]


def view_resolution(centre, points, normals, panorama_height: int, min_cos: float = 0.0) -> np.ndarray:
    """Metres of surface per panorama pixel at ``points`` seen from ``centre`` (all in one frame):
    ‖s − p‖ / cos θ · π / H, θ the angle between the ray and the surface normal (Eq. 3.15
    generalised: on the ceiling, n = (0, 0, −1), it is Eq. 3.15 times π / H).  ``inf`` where the
    surface faces away from the centre or cos θ ≤ ``min_cos``."""
    s = np.asarray(centre, np.float64).reshape(3)
    p = np.asarray(points, np.float64)
    d = s - p
    dist = np.linalg.norm(d, axis=-1)
    cos = np.einsum("...j,...j->...", d, np.asarray(normals, np.float64)) / np.maximum(dist, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.where(cos > max(min_cos, 1e-9), dist / cos, np.inf)
    return res * (math.pi / panorama_height)


def exposure_gains(values: Sequence, good: Sequence, *, min_common: int = 500, prior_weight: float = 1e-3,
                   min_own: int = 100, fallback: Sequence | None = None) -> np.ndarray:
    """Per-scan gains (n,) that make the scans' samples of the same texels agree.

    ``values``: per scan an (N,) array of positive samples (luminance, or one colour channel) of
    the same N texels; ``good``: per scan the texels it sees well (covered, unsaturated, not
    blocked).  Solves, in the least-squares sense, log g_i − log g_j = median(log v_i − log v_j)
    over the texels both see well (pairs sharing fewer than ``min_common`` are left out), tied with
    weight ``prior_weight`` to each scan's own median log value (over its good texels, or over
    ``fallback[k]`` when it has fewer than ``min_own``), which alone fixes scans that share
    nothing.  Divide a scan's samples by its gain to equalise it.
    """
    n = len(values)
    lv = [np.log(np.maximum(np.asarray(x, np.float64), 1e-6)) for x in values]
    own = np.zeros(n)
    for k in range(n):
        sel = np.asarray(good[k], bool)
        if sel.sum() < min_own and fallback is not None:
            sel = np.asarray(fallback[k], bool)
        own[k] = float(np.median(lv[k][sel])) if sel.any() else 0.0
    rows, rhs, w = [], [], []
    for k in range(n):
        r = np.zeros(n)
        r[k] = 1.0
        rows.append(r)
        rhs.append(own[k])
        w.append(prior_weight)
    for i in range(n):
        for j in range(i + 1, n):
            common = np.asarray(good[i], bool) & np.asarray(good[j], bool)
            if int(common.sum()) < min_common:
                continue
            r = np.zeros(n)
            r[i], r[j] = 1.0, -1.0
            rows.append(r)
            rhs.append(float(np.median(lv[i][common] - lv[j][common])))
            w.append(1.0)
    A = np.array(rows) * np.sqrt(w)[:, None]
    b = np.array(rhs) * np.sqrt(w)
    return np.exp(np.linalg.lstsq(A, b, rcond=None)[0])
