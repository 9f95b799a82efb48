"""Shared geometry helpers (pure numpy): rotations, quaternions, rigid transforms, 2-D polygons.

Every layer uses these (scanner world and sensors, preprocessing, reconstruction, the scene model,
audio, the Blender layer), so there is one implementation of each.  Conventions: radians,
right-handed axes, Z up; quaternions ``[w, x, y, z]`` (Blender's order) rotating object -> parent;
a rigid transform is a 4 x 4 matrix ``T`` with ``x_parent = T[:3, :3] @ x + T[:3, 3]``; polygons
are ``(K, 2)`` vertex arrays without a repeated closing vertex.

Functions accept scalars or batches where noted (leading ``...`` axes broadcast).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "rot_x", "rot_y", "rot_z", "rot_z_batch", "yaw_of", "rotation_angle",
    "quat_to_matrix", "matrix_to_quat", "quat_about_z",
    "rigid_transform", "invert_transform", "apply_transform", "transform_normals", "fit_rigid_transform",
    "polygon_signed_area", "polygon_area", "points_in_polygon", "distance_to_edges", "signed_distance_to_polygon",
    "distance_to_polygon",
    "polygon_iou", "polygon_min_width", "triangulate_polygon", "convex_hull_2d",
]


# ------------------------------------------------------------------------------------ rotations
def rot_x(a: float) -> np.ndarray:
    """Rotation about +X by ``a`` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation about +Y by ``a`` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation about +Z by ``a`` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_z_batch(angles) -> np.ndarray:
    """(..., 3, 3) rotations about +Z for an array of angles (radians)."""
    a = np.asarray(angles, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    out[..., 2, 2] = 1.0
    return out


def yaw_of(R) -> float:
    """Heading (radians) of a rotation: the angle of its image of +X projected on the XY plane."""
    R = np.asarray(R, dtype=np.float64)
    return math.atan2(R[1, 0], R[0, 0])


def rotation_angle(R) -> np.ndarray | float:
    """Angle (radians) of rotation matrices (..., 3, 3), from their trace (clipped for round-off)."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    out = np.arccos(np.clip(c, -1.0, 1.0))
    return float(out) if np.ndim(out) == 0 else out


# ---------------------------------------------------------------------------------- quaternions
def quat_to_matrix(q) -> np.ndarray:
    """Quaternions ``(..., 4)`` ``[w, x, y, z]`` -> rotation matrices ``(..., 3, 3)`` (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(m) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` ``[w, x, y, z]`` with w >= 0.

    Shepperd's method: of the four algebraically equal candidates the one with the largest pivot
    is used, so the result is accurate for every rotation (angles near 180° included).
    """
    m = np.asarray(m, dtype=np.float64)
    a = m.reshape(-1, 3, 3)
    m00, m01, m02 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2]
    m10, m11, m12 = a[:, 1, 0], a[:, 1, 1], a[:, 1, 2]
    m20, m21, m22 = a[:, 2, 0], a[:, 2, 1], a[:, 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack([
        np.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], axis=1),
        np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=1),
        np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], axis=1),
        np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], axis=1),
    ], axis=1)                                           # (N, 4 candidates, 4)
    k = np.argmax(np.stack([tr, m00, m11, m22], axis=1), axis=1)
    q = cands[np.arange(len(a)), k]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(m.shape[:-2] + (4,))


def quat_about_z(angle: float) -> tuple[float, float, float, float]:
    """The quaternion ``(w, x, y, z)`` of a rotation about +Z by ``angle`` radians."""
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


# ------------------------------------------------------------------------------ rigid transforms
def rigid_transform(R=None, t=None) -> np.ndarray:
    """4 x 4 matrix of rotation ``R`` (identity) followed by translation ``t`` (zero)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def invert_transform(T) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)`` (uses R^T, not a general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def apply_transform(T, points) -> np.ndarray:
    """Points ``(N, 3)`` moved by the rigid transform ``T`` (4 x 4)."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def transform_normals(T, normals) -> np.ndarray:
    """Directions ``(N, 3)`` rotated by the rigid transform ``T`` (no translation); keeps their dtype."""
    n = np.asarray(normals)
    return (n.astype(np.float64) @ np.asarray(T, dtype=np.float64)[:3, :3].T).astype(n.dtype, copy=False)


def fit_rigid_transform(src, dst, weights=None, *, planar: bool = False) -> np.ndarray:
    """Least-squares rigid transform ``T`` with ``T(src) ≈ dst`` (Kabsch / Umeyama, no scale).

    ``planar``: only a rotation about Z and a translation (the ceiling-aligned case), found in
    XY with the Z offset as the weighted mean difference.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    a, b = src - cs, dst - cd
    if planar:
        H = (a[:, :2] * w[:, None]).T @ b[:, :2]
        ang = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
        R = rot_z(ang)
    else:
        H = (a * w[:, None]).T @ b
        U, _, Vt = np.linalg.svd(H)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
        R = Vt.T @ D @ U.T
    return rigid_transform(R, cd - R @ cs)


# -------------------------------------------------------------------------------------- polygons
def polygon_signed_area(points) -> float:
    """Shoelace area of a closed 2-D polygon; positive when counter-clockwise."""
    p = np.asarray(points, dtype=np.float64)
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def polygon_area(points) -> float:
    """Unsigned area of a simple 2-D polygon."""
    return abs(polygon_signed_area(points))


#: points x edges up to which one broadcast over all edges beats a loop over them
_BROADCAST = 1 << 20


def points_in_polygon(points, polygon) -> np.ndarray:
    """Even-odd rule: which of the ``(N, 2)`` points lie inside the ``(K, 2)`` polygon (any orientation).

    Only the points inside the polygon's bounding box are tested; those against every edge at
    once (N x K booleans) when that is small, else one pass per edge (memory O(N), not O(N K)).
    """
    pts = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    x, y = pts[..., 0], pts[..., 1]
    inside = np.zeros(x.shape, dtype=bool)
    if len(poly) == 0 or x.size == 0:
        return inside
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    box = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
    if not box.any():
        return inside
    bx, by = x[box], y[box]
    a, b = poly, np.roll(poly, -1, axis=0)
    a, b = a[a[:, 1] != b[:, 1]], b[a[:, 1] != b[:, 1]]          # horizontal edges cross nothing
    if len(a) * bx.size <= _BROADCAST:
        x1, y1, x2, y2 = a[:, 0, None], a[:, 1, None], b[:, 0, None], b[:, 1, None]
        cross = ((y1 > by) != (y2 > by)) & (bx < x1 + (by - y1) * (x2 - x1) / (y2 - y1))
        res = np.bitwise_xor.reduce(cross, axis=0)
    else:
        res = np.zeros(bx.shape, dtype=bool)
        for (x1, y1), (x2, y2) in zip(a, b):
            res ^= ((y1 > by) != (y2 > by)) & (bx < x1 + (by - y1) * (x2 - x1) / (y2 - y1))
    inside[box] = res
    return inside


def distance_to_edges(points, polygon) -> np.ndarray:
    """Distance from ``(N, 2)`` points to the closed polygon's boundary (every edge at once when
    N x K is small, else one pass per edge)."""
    pts = np.asarray(points, dtype=np.float64)
    poly = np.asarray(polygon, dtype=np.float64)
    best = np.full(len(pts), np.inf)
    n = len(poly)
    if n == 0 or len(pts) == 0:
        return best
    A, B = poly, np.roll(poly, -1, axis=0)
    if n * len(pts) <= _BROADCAST:
        ax, ay = pts[None, :, 0] - A[:, 0, None], pts[None, :, 1] - A[:, 1, None]
        bx, by = (B - A)[:, 0, None], (B - A)[:, 1, None]
        t = np.clip((ax * bx + ay * by) / np.maximum(bx * bx + by * by, 1e-300), 0.0, 1.0)
        dx, dy = ax - t * bx, ay - t * by
        return np.min(np.sqrt(dx * dx + dy * dy), axis=0)
    for a, b in zip(A, B):
        ab = b - a
        ap = pts - a
        t = np.clip((ap @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(ap - t[:, None] * ab, axis=1))
    return best


def signed_distance_to_polygon(points, polygon) -> np.ndarray:
    """Signed distance to the polygon's boundary: negative inside, positive outside."""
    d = distance_to_edges(points, polygon)
    return np.where(points_in_polygon(points, polygon), -d, d)


def distance_to_polygon(points, polygon) -> np.ndarray:
    """Distance from ``(N, 2)`` points to the filled polygon: 0 inside, the boundary distance outside."""
    return np.where(points_in_polygon(points, polygon), 0.0, distance_to_edges(points, polygon))


def polygon_iou(a, b, *, resolution: float | None = None) -> float:
    """Intersection over union of two simple polygons (concave ones too), by rasterisation.

    ``resolution``: pixel size; default 1/2000 of the larger bounding-box edge, which bounds the
    error of the IoU to about 1e-3 for room-sized shapes.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    lo = np.minimum(a.min(axis=0), b.min(axis=0))
    hi = np.maximum(a.max(axis=0), b.max(axis=0))
    res = float(resolution) if resolution else float(max(hi - lo)) / 2000.0
    xs = np.arange(lo[0] + res / 2, hi[0], res)
    ys = np.arange(lo[1] + res / 2, hi[1], res)
    inter = union = 0
    for y0 in range(0, len(ys), 256):                     # rows in blocks: bounded memory
        gx, gy = np.meshgrid(xs, ys[y0:y0 + 256])
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        ia, ib = points_in_polygon(pts, a), points_in_polygon(pts, b)
        inter += int(np.count_nonzero(ia & ib))
        union += int(np.count_nonzero(ia | ib))
    return inter / union if union else 0.0


def _unique_rows_2d(p: np.ndarray) -> np.ndarray:
    """``np.unique(p, axis=0)`` for (N, 2) floats (sorted by x, then y), by one lexsort: the
    row-wise unique views rows as records, several times slower."""
    if len(p) < 2:
        return p.copy()
    q = p[np.lexsort((p[:, 1], p[:, 0]))]
    keep = np.ones(len(q), dtype=bool)
    keep[1:] = (q[1:, 0] != q[:-1, 0]) | (q[1:, 1] != q[:-1, 1])
    return q[keep]


def convex_hull_2d(points) -> np.ndarray:
    """Counter-clockwise convex hull ``(H, 2)`` of 2-D points (Andrew's monotone chain), starting at
    the lowest point in (x, y) order.

    The points strictly inside the polygon of the extreme points in eight directions are dropped
    first (Akl-Toussaint: they cannot be hull vertices, and the chain's Python loop then sees the
    few near the outline; the result is the same)."""
    p = _unique_rows_2d(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    if len(p) < 3:
        return p
    if len(p) > 32:
        x, y = p[:, 0], p[:, 1]
        ext = np.unique([int(np.argmin(x)), int(np.argmin(x + y)), int(np.argmin(y)), int(np.argmax(x - y)),
                         int(np.argmax(x)), int(np.argmax(x + y)), int(np.argmax(y)), int(np.argmin(x - y))])
        c = p[ext].mean(axis=0)
        oct_ = p[ext[np.argsort(np.arctan2(p[ext, 1] - c[1], p[ext, 0] - c[0]), kind="stable")]]
        if len(oct_) >= 3:
            inside = np.ones(len(p), dtype=bool)
            scale = float(np.max(np.abs(p))) + 1.0
            for a, b in zip(oct_, np.roll(oct_, -1, axis=0)):
                cross = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
                inside &= cross > 1e-9 * scale * scale
            p = p[~inside]

    def half(seq):
        out: list = []
        for q in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (q[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(q)
        return out
    lower, upper = half(p), half(p[::-1])
    return np.asarray(lower[:-1] + upper[:-1])


def polygon_min_width(points) -> float:
    """Smallest extent of a point set over all directions (rotating calipers on its convex hull)."""
    h = convex_hull_2d(points)
    if len(h) < 3:
        return 0.0
    e = np.roll(h, -1, axis=0) - h
    L = np.hypot(e[:, 0], e[:, 1])
    ok = L > 0
    if not ok.any():
        return math.inf
    h0, e, L = h[ok], e[ok], L[ok]
    nx, ny = -e[:, 1] / L, e[:, 0] / L                     # each edge's normal, all edges at once
    d = (h[None, :, 0] - h0[:, None, 0]) * nx[:, None] + (h[None, :, 1] - h0[:, None, 1]) * ny[:, None]
    return float(np.min(d.max(axis=1) - d.min(axis=1)))


def triangulate_polygon(poly) -> np.ndarray:
    """Ear-clipping triangulation of a simple CCW polygon: ``(n-2, 3)`` CCW index triples."""
    p = np.asarray(poly, float)
    idx = list(range(len(p)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3:
        m = len(idx)
        for k in range(m):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % m]
            a, b, c = p[i0], p[i1], p[i2]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex or straight: not an ear
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = p[j]
                if cross(a, b, q) >= -1e-12 and cross(b, c, q) >= -1e-12 and cross(c, a, q) >= -1e-12:
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            raise ValueError("polygon could not be triangulated (not simple?)")
        guard += 1
        if guard > 10000:
            raise ValueError("triangulation did not terminate")
    tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int64)
