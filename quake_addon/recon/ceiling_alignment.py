"""Partial alignment with the ceiling as a feature (thesis 3.3.2, Eq. 3.5).

A scanner standing on a nearly level floor sees the ceiling from every spot, while walls and floor
are often occluded.  The ceiling plane is found by RANSAC among the *ceiling candidates*

    P_C = { p in P | p_z > max_{p' in P} p'_z - k_margin }                           (Eq. 3.5)

and each cloud is rotated and translated so that its ceiling becomes the plane z = 0 (normal +Z):
after that only a rotation about Z and a translation in XY (3 DoF) remain between the scans.

Parameters (:class:`CeilingParams`):

- ``k_margin_m`` = 0.5: the candidate band below the highest point (thesis: 50 cm, enough to reject
  desks and keep recessed ceiling decoration);
- ``top_percentile`` = 99.9: "the highest point" is taken as this percentile of z, so that one
  stray return above the ceiling (a mixed pixel, a reflection) cannot move the band;
- ``distance_threshold_m`` = 0.02, ``ransac_n`` = 3, ``iterations`` = 1000, ``score_sample`` =
  20000: RANSAC (the parameters of open3d's ``segment_plane``, implemented here on a seeded numpy
  generator because open3d's parallel RANSAC draws its samples in thread order, so the same cloud
  gave planes differing in the fifth decimal from run to run); hypotheses are scored on a fixed
  subset of the band, the inliers are then refitted by least squares (SVD) for a plane that does
  not depend on the three samples;
- ``max_tilt_deg`` = 15, ``min_inlier_fraction`` = 0.3, ``min_inliers`` = 500, ``min_extent_m`` = 1.0:
  what counts as a ceiling.  The plane must be nearly horizontal in the scan's own frame (the
  scanner stands level to within a degree or so), hold this share of the band's points, and span
  this much in both horizontal directions.  A cloud whose band fails (real scans whose sensor never
  looked up, like PCL's room pair) is left as it is, with the reason reported: alignment then solves
  all DoF by ICP for it;
- ``seed``: seeds the RANSAC sampling, so results repeat.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..geometry import rigid_transform

__all__ = ["CeilingParams", "CeilingResult", "detect_ceiling", "ceiling_transform"]


@dataclasses.dataclass(frozen=True)
class CeilingParams:
    k_margin_m: float = 0.5
    top_percentile: float = 99.9
    distance_threshold_m: float = 0.02
    ransac_n: int = 3
    iterations: int = 1000
    max_tilt_deg: float = 15.0
    min_inlier_fraction: float = 0.3
    min_inliers: int = 500
    min_extent_m: float = 1.0
    score_sample: int = 20000
    seed: int = 0


@dataclasses.dataclass
class CeilingResult:
    """The ceiling found in one cloud (or why none was).

    ``normal`` points up (+Z side), ``offset`` is the signed distance of the plane from the origin
    along it (plane: ``normal · p = offset``).  ``transform`` (4 x 4) maps the cloud so that the
    ceiling becomes z = 0; identity when ``found`` is False.
    """

    found: bool
    reason: str
    normal: np.ndarray
    offset: float
    inliers: int
    candidates: int
    rms_m: float
    tilt_deg: float
    transform: np.ndarray

    def summary(self) -> dict:
        return {"found": self.found, "reason": self.reason, "normal": [round(float(v), 6) for v in self.normal],
                "offset_m": round(float(self.offset), 5), "inliers": int(self.inliers),
                "candidates": int(self.candidates), "rms_m": round(float(self.rms_m), 5),
                "tilt_deg": round(float(self.tilt_deg), 4)}


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane (unit normal with n_z >= 0, offset, rms distance)."""
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    if n[2] < 0:
        n = -n
    d = (points - c) @ n
    return n, float(n @ c), float(np.sqrt(np.mean(d * d)))


def _ransac_plane(points: np.ndarray, params: CeilingParams) -> np.ndarray:
    """Indices of the inliers of the best RANSAC plane (seeded numpy Generator: repeatable).

    Hypotheses from ``ransac_n``-point samples are scored on a fixed random subset of at most
    ``score_sample`` points (the count of a 150k-point band is estimated well by 20k), the winner's
    inliers are then taken from every point.
    """
    rng = np.random.default_rng(params.seed)
    n = len(points)
    sub = points if n <= params.score_sample else points[rng.choice(n, params.score_sample, replace=False)]
    picks = rng.integers(0, n, size=(params.iterations, params.ransac_n))
    a, b, c = points[picks[:, 0]], points[picks[:, 1]], points[picks[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals[ok] /= norm[ok, None]
    offsets = np.einsum("ij,ij->i", normals, a)
    best, best_count = -1, -1
    for k in np.flatnonzero(ok):
        count = int(np.count_nonzero(np.abs(sub @ normals[k] - offsets[k]) <= params.distance_threshold_m))
        if count > best_count:
            best, best_count = k, count
    if best < 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.abs(points @ normals[best] - offsets[best]) <= params.distance_threshold_m)


def ceiling_transform(normal, offset: float) -> np.ndarray:
    """The rigid transform taking the plane ``normal · p = offset`` (normal up) to z = 0.

    The rotation is the smallest one turning ``normal`` onto +Z (about the horizontal axis
    normal x Z), so the heading of the scan is kept; the translation is vertical only.
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, z)
    s, c = float(np.linalg.norm(axis)), float(n @ z)
    if s < 1e-12:
        R = np.eye(3)
    else:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * (K @ K)
    # after the rotation the plane is z = offset (R n = Z and |n| = 1 keep the offset)
    return rigid_transform(R, (0.0, 0.0, -float(offset)))


def detect_ceiling(points: np.ndarray, params: CeilingParams = CeilingParams()) -> CeilingResult:
    """RANSAC on the ceiling candidates of Eq. 3.5, least-squares refit, and the plausibility checks."""
    pts = np.asarray(points, dtype=np.float64)
    none = dict(normal=np.array([0.0, 0.0, 1.0]), offset=0.0, inliers=0, rms_m=float("nan"), tilt_deg=float("nan"),
                transform=np.eye(4))
    top = float(np.percentile(pts[:, 2], params.top_percentile))
    band = pts[(pts[:, 2] > top - params.k_margin_m) & (pts[:, 2] <= top + params.k_margin_m)]
    if len(band) < max(params.min_inliers, params.ransac_n):
        return CeilingResult(False, f"only {len(band)} points within {params.k_margin_m} m of the top",
                             candidates=len(band), **none)
    inl = band[_ransac_plane(band, params)]
    if len(inl) < params.min_inliers:
        return CeilingResult(False, f"the best plane holds only {len(inl)} points", candidates=len(band), **none)
    n, off, rms = _fit_plane(inl)
    # refit once with the inliers of the refined plane (RANSAC's own sample set is noisy)
    d = band @ n - off
    inl = band[np.abs(d) <= params.distance_threshold_m]
    n, off, rms = _fit_plane(inl)
    tilt = math.degrees(math.acos(min(1.0, abs(float(n[2])))))
    frac = len(inl) / len(band)
    reason = ""
    if tilt > params.max_tilt_deg:
        reason = f"the best plane in the top band is tilted {tilt:.1f}° (a wall, not a ceiling)"
    elif frac < params.min_inlier_fraction:
        reason = f"the best plane holds only {100 * frac:.0f} % of the top band"
    else:
        # extent along the plane's own horizontal axes (projected on XY: the plane is near level)
        xy = inl[:, :2]
        span = np.percentile(xy, 99, axis=0) - np.percentile(xy, 1, axis=0)
        if float(span.min()) < params.min_extent_m:
            reason = f"the plane in the top band spans only {float(span.min()):.2f} m"
    if reason:
        return CeilingResult(False, reason, normal=n, offset=off, inliers=len(inl), candidates=len(band),
                             rms_m=rms, tilt_deg=tilt, transform=np.eye(4))
    return CeilingResult(True, "ceiling", normal=n, offset=off, inliers=len(inl), candidates=len(band), rms_m=rms,
                         tilt_deg=tilt, transform=ceiling_transform(n, off))
