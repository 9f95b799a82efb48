"""The pose-invariant similarity d_inv of two ceiling-aligned scans (thesis 3.3.2, Eq. 3.6-3.12).

Both clouds are binned into voxels of edge ``s``; over the M voxels occupied by both,

    d(P1, P2) = 1/M · Σ_i [ k_n (1 − N(V1_i) · N(V2_i)) + k_c ‖C(V1_i) − C(V2_i)‖ ]       (Eq. 3.6)

with N the normalised sum of the voxel's normals (Eq. 3.7), C its mean colour (Eq. 3.8, 0..255)
and V the voxel's points (Eq. 3.9).  Eq. 3.6 as printed adds ``k_n N1 · N2``, which grows as the
normals *agree* and so would reward misalignment; the distance used here is its evident intent,
``k_n (1 − N1 · N2)`` (0 for equal normals).  Eq. 3.7 as printed sums the point *positions*; the
text ("comparing average colors and normals") and the symbol N say normals, as used here.

Pose invariance: A centres a cloud on the centre of its axis-aligned bounding box (Eq. 3.11), E
makes ``k_rot`` copies rotated about Z by 2πk/k_rot (Eq. 3.10), and

    d_inv(P1, P2) = min_{P2' ∈ E(P2)} d(A(P1), A(P2'))                                  (Eq. 3.12)

whose arg-min gives the coarse transform T_{2→1}: P1 ≈ R_k P2 + (c(P1) − c(R_k P2)).

Parameters (:class:`SimilarityParams`): ``voxel_m`` s = 0.15, ``k_n`` = 5, ``k_c`` = 0.01,
``k_rot`` = 60 (thesis values); ``sample_m`` = 0.05: each cloud is first averaged on a 5 cm grid
(points, normals and colours), which evens out the scanner's density (dense near the spot,
sparse far away) and makes the 60 rotations cheap; ``bbox_percentile`` = 0.5: the bounding box
spans the 0.5th to 99.5th percentile per axis, so a few stray returns (mixed pixels, reflections)
cannot move the centre (0 = the plain min/max box); ``min_overlap_voxels`` = 20: fewer common
voxels than this count as no match (d = ∞), so two clouds cannot look alike by sharing a handful of
voxels; ``candidates`` = 3 and ``candidate_separation`` = 3 (rotation steps): besides the arg-min,
the next-best rotations that are not its neighbours are kept as hypotheses.  Where d_inv is not
discriminative (no colours, normals estimated from sparse real scans, much clutter seen through
doors and windows) the arg-min can be a wrong rotation while a runner-up is right; fine alignment
then refines each hypothesis and keeps the one with the best ICP fitness.

The rotated, centred and binned copies of every cloud are computed once and compared with every
other cloud, so the all-pairs matrix costs N · k_rot binnings plus N² · k_rot sorted-key lookups;
two halves of the rotations can run in two processes (:func:`similarity_block`).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import invert_transform, rigid_transform, rot_z_batch

__all__ = ["SimilarityParams", "VoxelFeatures", "voxel_features", "similarity_distance", "downsample",
           "centre_of", "similarity_block", "similarity_matrix"]

_BIAS = 1 << 20            # voxel indices within ±2^20 (±157 km at 15 cm) pack into one int64


@dataclasses.dataclass(frozen=True)
class SimilarityParams:
    voxel_m: float = 0.15
    k_n: float = 5.0
    k_c: float = 0.01
    k_rot: int = 60
    sample_m: float = 0.05
    bbox_percentile: float = 0.5
    min_overlap_voxels: int = 20
    candidates: int = 3
    candidate_separation: int = 3


@dataclasses.dataclass
class VoxelFeatures:
    """Per occupied voxel (sorted by ``keys``): the normalised normal sum and the mean colour."""

    keys: np.ndarray
    normal: np.ndarray
    colour: np.ndarray | None


def _keys(points: np.ndarray, s: float) -> np.ndarray:
    ijk = np.floor(points / s).astype(np.int64) + _BIAS
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def voxel_features(points, normals, colours, voxel_m: float) -> VoxelFeatures:
    """Eq. 3.7-3.9: bin the points into voxels of edge ``voxel_m``; per voxel N and C."""
    keys = _keys(np.asarray(points, dtype=np.float64), voxel_m)
    uk, inv = np.unique(keys, return_inverse=True)
    n = _sums(inv, len(uk), normals)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    c = None
    if colours is not None:
        c = _sums(inv, len(uk), colours) / np.bincount(inv, minlength=len(uk))[:, None]
    return VoxelFeatures(uk, n, c)


def _sums(inv: np.ndarray, m: int, values) -> np.ndarray:
    """Per-group column sums of (N, C) values (bincount: much faster than np.add.at)."""
    v = np.asarray(values, dtype=np.float64)
    return np.stack([np.bincount(inv, weights=v[:, c], minlength=m) for c in range(v.shape[1])], axis=1)


def similarity_distance(a: VoxelFeatures, b: VoxelFeatures, params: SimilarityParams = SimilarityParams()):
    """Eq. 3.6 over the voxels both occupy: (d, M).  d = ∞ below ``min_overlap_voxels``."""
    # both key lists are sorted and unique: b's keys looked up in a's (intersect1d's indices, in
    # the same order, without sorting both lists together)
    ia = np.searchsorted(a.keys, b.keys)
    hit = a.keys[np.minimum(ia, max(len(a.keys) - 1, 0))] == b.keys if len(a.keys) else np.zeros(len(b.keys), bool)
    ib = np.flatnonzero(hit)
    ia = ia[ib]
    m = len(ia)
    if m < max(1, params.min_overlap_voxels):
        return float("inf"), m
    term = params.k_n * (1.0 - np.einsum("ij,ij->i", a.normal[ia], b.normal[ib]))
    if params.k_c and a.colour is not None and b.colour is not None:
        term = term + params.k_c * np.linalg.norm(a.colour[ia] - b.colour[ib], axis=1)
    return float(term.mean()), m


def downsample(points, normals, colours, sample_m: float):
    """Average points, normals and colours on a ``sample_m`` grid (deterministic, sorted by cell)."""
    pts = np.asarray(points, dtype=np.float64)
    if not sample_m:
        return pts, np.asarray(normals, dtype=np.float64), None if colours is None else np.asarray(colours, float)
    uk, inv, cnt = np.unique(_keys(pts, sample_m), return_inverse=True, return_counts=True)

    def mean(a):
        return _sums(inv, len(uk), a) / cnt[:, None]
    p = mean(pts)
    n = mean(np.asarray(normals, dtype=np.float64))
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    c = None if colours is None else mean(np.asarray(colours, dtype=np.float64))
    return p, n, c


def centre_of(points: np.ndarray, percentile: float = 0.5, sample: int = 8000) -> np.ndarray:
    """Eq. 3.11's centre(P): the centre of the axis-aligned bounding box (robust to ``percentile``;
    the percentiles from an evenly strided subset of at most about ``sample`` points)."""
    if percentile > 0:
        sub = points[::max(1, len(points) // sample)]
        lo, hi = np.percentile(sub, [percentile, 100.0 - percentile], axis=0)
    else:
        lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2.0


def similarity_block(samples, first: int, stop: int, params: SimilarityParams = SimilarityParams()):
    """Eq. 3.6 for every pair (i < j) and the rotations k = first .. stop - 1 of the second cloud
    (Eq. 3.10, 3.12): ``(d (n, n, m), common voxels (n, n, m), centres (n, m, 3), base centres
    (n, 3), base voxels (n,))`` with m = stop - first, ``centres[j, k]`` the centre of cloud j's
    k-th rotated copy (Eq. 3.11) and the unrotated clouds' centres and voxel counts.  ``samples``:
    the clouds as :func:`downsample` gave them.  Blocks of rotations are independent: the worker
    processes split them (their results are tiny, the binned copies are not)."""
    n, m, s = len(samples), stop - first, params.voxel_m
    R = rot_z_batch(2.0 * np.pi * np.arange(first + 1, stop + 1) / params.k_rot)       # k = 1..k_rot
    base_centre = np.array([centre_of(p, params.bbox_percentile) for p, _, _ in samples]).reshape(n, 3)
    base = [voxel_features(p - ci, nn, c, s) for (p, nn, c), ci in zip(samples, base_centre)]
    d = np.full((n, n, m), np.inf)
    common = np.zeros((n, n, m), dtype=np.int64)
    centres = np.zeros((n, m, 3))
    for j, (p, nn, c) in enumerate(samples):
        for k in range(m):
            pk, nk = p @ R[k].T, nn @ R[k].T
            centres[j, k] = centre_of(pk, params.bbox_percentile)
            fjk = voxel_features(pk - centres[j, k], nk, c, s)
            for i in range(j):
                d[i, j, k], common[i, j, k] = similarity_distance(base[i], fjk, params)
    return d, common, centres, base_centre, np.array([len(b.keys) for b in base], dtype=np.int64)


def similarity_matrix(clouds, params: SimilarityParams = SimilarityParams(), progress=None, workers=None):
    """d_inv for every pair of ceiling-aligned clouds and the arg-min transforms.

    ``clouds``: a list of (points, normals, colours or None).  Returns ``(D, T, overlap,
    candidates)``: the symmetric D (n, n) with D[i, j] = d_inv(P_i, P_j) for i < j (Eq. 3.12
    rotates the second cloud), T (n, n, 4, 4) with P_i ≈ T[i, j] · P_j (T[j, i] its inverse), the
    number of common voxels of each chosen match, and per ordered pair the transforms of the
    ``candidates`` best rotations at least ``candidate_separation`` steps apart (the arg-min
    first), which the fine alignment tries in turn.  ``workers``: a ``map(fn, jobs) -> results``
    that runs :func:`similarity_block` jobs elsewhere (two blocks of rotations), or None (here).
    """
    n = len(clouds)
    K = params.k_rot
    angles = 2.0 * np.pi * np.arange(1, K + 1) / K     # k = 1..k_rot (Eq. 3.10)
    R = rot_z_batch(angles)
    samples = [downsample(*cloud, params.sample_m) for cloud in clouds]
    if workers is not None and K > 1:
        half = K // 2
        blocks = workers(similarity_block, [(samples, 0, half, params), (samples, half, K, params)])
    else:
        blocks = [similarity_block(samples, 0, K, params)]
    dist = np.concatenate([b[0] for b in blocks], axis=2)
    common = np.concatenate([b[1] for b in blocks], axis=2)
    centres = np.concatenate([b[2] for b in blocks], axis=1)
    if progress:
        progress(f"similarity: {n} clouds x {K} rotations binned and compared")
    base_centre, base_voxels = blocks[0][3], blocks[0][4]
    D = np.full((n, n), np.inf)
    T = np.tile(np.eye(4), (n, n, 1, 1))
    M = np.zeros((n, n), dtype=np.int64)
    candidates: dict[tuple[int, int], list[np.ndarray]] = {}
    for i in range(n):
        ci = base_centre[i]
        D[i, i], M[i, i] = 0.0, base_voxels[i]
        for j in range(i + 1, n):
            dk, mk = dist[i, j], common[i, j]
            order = [k for k in np.argsort(dk, kind="stable") if np.isfinite(dk[k])]
            if not order:
                continue
            k = order[0]
            D[i, j] = D[j, i] = dk[k]
            M[i, j] = M[j, i] = mk[k]
            T[i, j] = rigid_transform(R[k], ci - centres[j, k])
            T[j, i] = invert_transform(T[i, j])
            # the next-best rotations that are not neighbours of a better one: hypotheses for ICP
            picked: list[int] = []
            for k in order:
                if all(min(abs(k - q), K - abs(k - q)) >= params.candidate_separation for q in picked):
                    picked.append(k)
                if len(picked) >= params.candidates:
                    break
            cand = [rigid_transform(R[k], ci - centres[j, k]) for k in picked]
            candidates[(i, j)] = cand
            candidates[(j, i)] = [invert_transform(c) for c in cand]
    return D, T, M, candidates
