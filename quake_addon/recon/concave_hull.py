"""Room outline from the projected scan: 2-D voxel filter and k-nearest-neighbours concave hull.

Thesis 3.3.3 "Room Frame Extraction".  The merged point cloud is projected onto the XY plane,
thinned by a 2-D voxel filter (every occupied cell is replaced by the mean of its points, which
equalises the density and decimates the sparse outliers seen through windows and in mirrors),
and the outline of the dense region is carved out with the concave hull of Moreira & Santos
(2007, "Concave hull: a k-nearest neighbours approach for the computation of the region occupied
by a set of points").  Because that hull depends on its starting point, the start is chosen by
rejection sampling: the extreme filtered point in a random direction starts a hull, which is
accepted only if it spans at least ``min_span_m`` in every direction.  The accepted hull is then
regularised by :mod:`quake_addon.recon.manhattan_snapping`.

Beyond the thesis' text, :func:`room_outline` drops the sparsest filter cells by default (an
extreme point in a random direction is nearly always an isolated outlier otherwise, and a hull
started there cannot leave it out), asks Moreira's all-points-inside test only of the points
near the hull (the far ones are what the carved-out region rejects), caps the walk so that one
which fails to close cannot spiral through the whole room, draws later starts from outside
the hulls already rejected, and fills the one-cell dents the walk leaves on a near-regular
grid.

Functions and their parameters
------------------------------
:func:`voxel_filter_2d` ``(points_xy, voxel_m=0.10, *, min_points=1, min_fraction=0.0)``
    ``voxel_m``: cell edge (m) of the square grid (cells are aligned with the origin);
    ``min_points``: cells holding fewer points are dropped; ``min_fraction``: cells holding
    fewer than this fraction of the median occupied-cell count are dropped.  The defaults keep
    every occupied cell (the filter exactly as the thesis describes it).

:func:`concave_hull_knn` ``(points, k=3, *, start=None, direction=None, k_max=None,
require_all_inside=True, ignore_beyond=None, max_vertices=None)``
    ``k``: number of nearest remaining points considered at each step (at least 3);
    ``start``: index of the first hull point (default: the lowest-Y point, lowest X on ties);
    ``direction``: outward direction at the start, i.e. the direction in which ``start`` is the
    extreme point (default -Y for the default start, else from the centroid towards the start);
    ``k_max``: largest ``k`` tried before giving up (default: the number of distinct points);
    ``require_all_inside``: Moreira's acceptance test, every point inside or on the hull, else
    the walk is retried with ``k + 1`` (``False``: the first closed hull is kept);
    ``ignore_beyond``: points farther than this (m) from the hull are exempt from that test
    (default: none are); ``max_vertices``: a walk growing past this many vertices counts as
    stuck (default: no limit).

:func:`room_outline` ``(points_xy, *, voxel_m=0.10, k=3, min_span_m=1.0, max_tries=20, seed=0,
k_max=None, min_cell_fraction=0.05, inside_margin_m=None, dent_m=None)``
    ``voxel_m``: voxel filter cell (m); ``k``: initial hull ``k``; ``min_span_m``: a hull whose
    smallest width (over all directions) is below this is rejected; ``max_tries``: number of
    random starting directions tried; ``seed``: seed of the ``numpy.random.Generator`` drawing
    them; ``k_max``: largest hull ``k`` per try (default ``k + 8``); ``min_cell_fraction``:
    passed to :func:`voxel_filter_2d` as ``min_fraction`` (0 gives the plain thesis filter,
    which keeps isolated outlier cells); ``inside_margin_m``: the hull must contain every
    filtered point within this distance of it (``ignore_beyond``; default ``2 * voxel_m``);
    ``dent_m``: reflex hull vertices whose neighbours are closer than this are dropped (default
    ``1.5 * voxel_m``).

All polygons are ``(H, 2)`` counter-clockwise vertex arrays without a repeated closing vertex.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import distance_to_edges, points_in_polygon, polygon_min_width, polygon_signed_area

__all__ = ["voxel_filter_2d", "concave_hull_knn", "room_outline"]


# ------------------------------------------------------------------------------- voxel filter
def voxel_filter_2d(points_xy, voxel_m: float = 0.10, *, min_points: int = 1,
                    min_fraction: float = 0.0) -> np.ndarray:
    """2-D voxel filter (thesis 3.3.3): each occupied ``voxel_m`` cell becomes its points' mean.

    ``points_xy``: ``(N, 2)`` (extra columns, e.g. Z, are ignored; non-finite rows are dropped).
    Cells with fewer than ``max(min_points, min_fraction * median count)`` points are dropped
    (defaults: none).  Returns ``(M, 2)`` means ordered by cell (X index, then Y index), so the
    output is deterministic for a given input set.
    """
    if voxel_m <= 0:
        raise ValueError(f"voxel_m must be positive, got {voxel_m}")
    p = np.asarray(points_xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"points_xy must be (N, 2), got shape {p.shape}")
    p = p[:, :2]
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return np.zeros((0, 2))
    ij = np.floor(p / voxel_m).astype(np.int64)
    ij -= ij.min(axis=0)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    _, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel()
    counts = np.bincount(inv)
    means = np.stack([np.bincount(inv, weights=p[:, 0]), np.bincount(inv, weights=p[:, 1])],
                     axis=1) / counts[:, None]
    threshold = max(float(min_points), float(min_fraction) * float(np.median(counts)))
    return means[counts >= threshold]


# ------------------------------------------------------------------------------ concave hull
def _orient(o, a, b, eps):
    """cross(a - o, b - o) with broadcasting; |values| <= eps read as exactly 0."""
    r = (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) \
        - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])
    return np.where(np.abs(r) <= eps, 0.0, r)


def _hits(p, cands, A, B, eps):
    """(C,) bool: segment p -> cands[c] meets any segment A[i] -> B[i] (touching counts)."""
    if len(A) == 0:
        return np.zeros(len(cands), dtype=bool)
    P = p[None, None, :]
    Q = cands[:, None, :]
    a, b = A[None, :, :], B[None, :, :]
    d1, d2 = _orient(a, b, P, eps), _orient(a, b, Q, eps)
    d3, d4 = _orient(P, Q, a, eps), _orient(P, Q, b, eps)
    cross = (d1 * d2 <= 0) & (d3 * d4 <= 0)
    col = (d1 == 0) & (d2 == 0)
    if np.any(col):  # collinear pairs meet only where their projections overlap
        dq = Q - P
        L2 = np.maximum(np.sum(dq * dq, axis=-1), 1e-300)
        ta = np.sum((a - P) * dq, axis=-1) / L2
        tb = np.sum((b - P) * dq, axis=-1) / L2
        overlap = np.maximum(np.minimum(ta, tb), 0.0) <= np.minimum(np.maximum(ta, tb), 1.0)
        cross = np.where(col, overlap, cross)
    return np.any(cross, axis=1)


def _folds_back(v, u, w, eps):
    """Edges v->u and v->w (sharing v) are collinear and point the same way (a zero-width spike)."""
    du, dw = u - v, w - v
    c = du[..., 0] * dw[..., 1] - du[..., 1] * dw[..., 0]
    return (np.abs(c) <= eps) & (np.sum(du * dw, axis=-1) > 0)


def _knn_walk(P, tree, k, start, d0, eps, max_vertices):
    """One run of Moreira & Santos' walk: ``(hull indices into P, None)`` or ``(None, reason)``."""
    n = len(P)
    avail = np.ones(n, dtype=bool)
    avail[start] = False
    hull = [start]
    d = d0
    first = start
    while True:
        if len(hull) == 4:               # step 5 of the paper: the first point may close the hull
            avail[first] = True
        cur = hull[-1]
        p = P[cur]
        kq = min(n, k + 8)
        while True:                      # k nearest among the remaining points
            _, idx = tree.query(p, k=kq)
            idx = np.atleast_1d(idx)
            idx = idx[(idx < n)]
            idx = idx[avail[idx]]
            if len(idx) >= k or kq >= n:
                break
            kq = min(n, kq * 2)
        cand = idx[:k]
        if len(cand) == 0:
            return None, "no point left"
        e = P[cand] - p
        theta = np.arctan2(d[0] * e[:, 1] - d[1] * e[:, 0], d @ e.T)   # CCW turn from d
        phi = theta + math.pi                                        # CCW sweep from -d
        phi[phi <= 1e-12] = 2 * math.pi                              # straight back: last
        order = np.lexsort((np.hypot(e[:, 0], e[:, 1]), phi))         # largest right turn first
        cand = cand[order]
        H = P[np.asarray(hull)]
        m = len(H)
        closing = cand == first
        # non-adjacent hull edges: (H[i], H[i+1]) for i in 0..m-3; edge 0 is adjacent to `first`
        bad = np.zeros(len(cand), dtype=bool)
        if m >= 3:
            A, B = H[:m - 2], H[1:m - 1]
            bad[~closing] = _hits(p, P[cand[~closing]], A, B, eps)
            if np.any(closing):
                bad[closing] = _hits(p, P[cand[closing]], A[1:], B[1:], eps) \
                    | _folds_back(P[first], p, H[1], eps)
        if m >= 2:                        # the new edge may not fold back onto the last one
            bad |= _folds_back(p, H[-2], P[cand], eps)
        ok = np.flatnonzero(~bad)
        if len(ok) == 0:
            return None, "every candidate made the hull cross itself"
        nxt = int(cand[ok[0]])
        if nxt == first:
            return hull, None
        if len(hull) >= max_vertices:
            return None, f"more than max_vertices = {max_vertices} vertices"
        step = P[nxt] - p
        d = step / math.hypot(step[0], step[1])
        hull.append(nxt)
        avail[nxt] = False


def concave_hull_knn(points, k: int = 3, *, start: int | None = None, direction=None,
                     k_max: int | None = None, require_all_inside: bool = True,
                     ignore_beyond: float | None = None,
                     max_vertices: int | None = None) -> np.ndarray:
    """k-nearest-neighbours concave hull (Moreira & Santos 2007), thesis 3.3.3.

    Starting at ``start`` (default: the lowest-Y point), each step moves to the candidate among
    the ``k`` nearest remaining points that makes the largest right-hand turn without making the
    hull cross itself; the first point becomes a candidate again after three steps and the hull
    is closed when it is chosen.  When the walk gets stuck, or (``require_all_inside``) a point
    ends outside the hull (points on the boundary count as inside, within a small tolerance),
    it is retried with ``k + 1``; ``ignore_beyond`` (m) exempts from that test the points
    farther than it from the hull (isolated points that are not part of the region carved out).
    A walk that grows past ``max_vertices`` vertices counts as stuck (default: no limit).
    ``direction``: the outward direction at ``start``; ``k_max``: the largest ``k`` tried
    (default: the number of distinct points).  Duplicate points are ignored.  Returns the
    ``(H, 2)`` counter-clockwise hull; raises ``ValueError`` when no hull is found up to
    ``k_max`` or there are fewer than 3 distinct (non-collinear) points.
    """
    return _concave_hull(points, k, start, direction, k_max, require_all_inside, ignore_beyond,
                         max_vertices)[0]


def _concave_hull(points, k, start, direction, k_max, require_all_inside, ignore_beyond=None,
                  max_vertices=None):
    """:func:`concave_hull_knn`, also returning the ``k`` that produced the hull."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain non-finite values")
    P, inv = np.unique(pts, axis=0, return_inverse=True)
    inv = inv.ravel()
    n = len(P)
    if n < 3:
        raise ValueError(f"concave hull needs at least 3 distinct points, got {n}")
    scale = float(np.max(np.ptp(P, axis=0)))
    sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if sv[1] <= 1e-12 * max(sv[0], 1e-300):
        raise ValueError(f"the {n} points are collinear: no hull")
    if start is None:
        s = int(np.lexsort((P[:, 0], P[:, 1]))[0])
        u = np.array([0.0, -1.0]) if direction is None else np.asarray(direction, float)
    else:
        if not -len(pts) <= int(start) < len(pts):
            raise ValueError(f"start index {start} out of range for {len(pts)} points")
        s = int(inv[int(start)])
        if direction is None:
            u = P[s] - P.mean(axis=0)
            u = u if math.hypot(u[0], u[1]) > 0 else np.array([0.0, -1.0])
        else:
            u = np.asarray(direction, dtype=np.float64)
    nu = math.hypot(u[0], u[1])
    if not nu > 0:
        raise ValueError("direction must be a non-zero 2-vector")
    u = u / nu
    d0 = np.array([-u[1], u[0]])         # walk with the outside (u) on the right: CCW
    k0 = max(3, int(k))
    if n == 3:
        return (P if polygon_signed_area(P) > 0 else P[::-1].copy()), k0
    eps = 1e-12 * scale * scale
    tol = 1e-9 * scale
    k_hi = n if k_max is None else min(int(k_max), n)
    tree = cKDTree(P)
    cap = n + 1 if max_vertices is None else max(3, int(max_vertices))
    kk = k0
    why = "k_max is below k"
    while kk <= k_hi:
        hull, why = _knn_walk(P, tree, min(kk, n - 1), s, d0, eps, cap)
        if hull is not None and len(hull) < 3:
            why = "the hull closed with fewer than 3 vertices"
        elif hull is not None:
            poly = P[np.asarray(hull)]
            if polygon_signed_area(poly) < 0:
                poly = poly[::-1].copy()
            if not require_all_inside:
                return poly, kk
            rest = np.ones(n, dtype=bool)
            rest[hull] = False
            q = P[rest]
            out = ~points_in_polygon(q, poly)
            if np.any(out):
                dq = distance_to_edges(q[out], poly)
                out_far = dq > tol
                if ignore_beyond is not None:
                    out_far &= dq <= ignore_beyond
            if not np.any(out) or not np.any(out_far):
                return poly, kk
            why = f"{int(np.count_nonzero(out_far))} points left outside the hull"
        if kk >= n - 1:
            break
        kk += 1
    raise ValueError(f"no concave hull of {n} points for k = {k0}..{min(kk, k_hi)} "
                     f"(k_max = {k_hi}); last walk: {why}")


# ------------------------------------------------------------------------------- room outline
def _fill_dents(poly, max_chord):
    """Drop reflex vertices whose two neighbours are closer than ``max_chord`` (smallest first).

    On a voxel-filtered grid the k-NN walk sometimes detours through a point one cell inside the
    wall; dropping such a vertex only adds the small triangle outside it, so every point stays
    inside.  A reflex room corner is cut by at most ``max_chord`` (and restored by the snapping).
    Returns the polygon and the number of vertices dropped.
    """
    p = np.asarray(poly, dtype=np.float64)
    scale = float(np.max(np.ptp(p, axis=0))) or 1.0
    eps = 1e-12 * scale * scale
    blocked: set[tuple] = set()
    dropped = 0
    while len(p) > 3:
        u, w = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
        turn = (p[:, 0] - u[:, 0]) * (w[:, 1] - p[:, 1]) - (p[:, 1] - u[:, 1]) * (w[:, 0] - p[:, 0])
        chord = np.hypot(*(w - u).T)
        cand = np.flatnonzero((turn < 0) & (chord < max_chord))
        cand = [int(i) for i in cand[np.argsort(chord[cand])] if tuple(p[i]) not in blocked]
        if not cand:
            break
        i = cand[0]
        n = len(p)
        # the new edge u -> w may not meet any edge other than the two it joins
        others = [j for j in range(n) if j not in ((i - 2) % n, (i - 1) % n, i, (i + 1) % n)]
        A, B = p[others], p[[(j + 1) % n for j in others]]
        if others and _hits(u[i], w[i][None, :], A, B, eps)[0]:
            blocked.add(tuple(p[i]))
            continue
        p = np.delete(p, i, axis=0)
        dropped += 1
    return p, dropped


def _boundary_cells(filt, voxel_m):
    """Number of filtered points whose cell misses one of its 8 neighbouring cells."""
    ij = np.floor(filt / voxel_m).astype(np.int64)
    ij -= ij.min(axis=0) - 1
    w = int(ij[:, 1].max()) + 2
    keys = ij[:, 0] * w + ij[:, 1]
    occupied = np.sort(keys)
    full = np.ones(len(keys), dtype=bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                q = keys + dx * w + dy
                pos = np.minimum(np.searchsorted(occupied, q), len(occupied) - 1)
                full &= occupied[pos] == q
    return int(np.count_nonzero(~full))


def room_outline(points_xy, *, voxel_m: float = 0.10, k: int = 3, min_span_m: float = 1.0,
                 max_tries: int = 20, seed: int = 0, k_max: int | None = None,
                 min_cell_fraction: float = 0.05, inside_margin_m: float | None = None,
                 dent_m: float | None = None):
    """2-D outline of the room from its projected points (thesis 3.3.3), by rejection sampling.

    The points are thinned by :func:`voxel_filter_2d` (cells below ``min_cell_fraction`` of the
    median count dropped); then, up to ``max_tries`` times, a random direction is drawn
    (``numpy.random.default_rng(seed)``), the extreme filtered point in that direction (of those
    outside the hulls rejected so far) starts a :func:`concave_hull_knn` (``k`` .. ``k_max``;
    every filtered point within ``inside_margin_m`` of the hull must end inside it, the points
    farther away are the ones the carved-out region leaves out; a walk with more than twice as
    many vertices as there are boundary cells has spiralled inwards and counts as stuck), its
    one-cell dents are filled (reflex vertices whose neighbours are closer than ``dent_m``), and
    the hull is accepted if :func:`~quake_addon.geometry.polygon_min_width` of it is at least
    ``min_span_m``. Returns ``(polygon, info)``: the CCW hull ``(H, 2)`` and a dict with
    ``tries``, ``k``, ``n_filtered`` (also as ``filtered_points``), ``n_vertices``, ``start``
    (xy), ``direction`` (unit xy), ``min_width``, ``n_dents_filled`` and ``rejected`` (one
    reason per rejected try). Raises ``ValueError`` naming the reasons when no try is accepted.
    """
    filt = voxel_filter_2d(points_xy, voxel_m, min_fraction=min_cell_fraction)
    if len(filt) < 3:
        raise ValueError(f"room outline: only {len(filt)} filtered points (voxel {voxel_m} m)")
    rng = np.random.default_rng(seed)
    kmx = int(k) + 8 if k_max is None else int(k_max)
    # a hull of the filtered cells runs along the boundary cells (an occupied neighbour missing);
    # a walk with twice as many vertices has spiralled inwards, failing to close
    cap = 2 * _boundary_cells(filt, voxel_m) + 16
    margin = 2.0 * voxel_m if inside_margin_m is None else float(inside_margin_m)
    dents = 1.5 * voxel_m if dent_m is None else float(dent_m)
    on_edge = 1e-9 * (float(np.max(np.ptp(filt, axis=0))) or 1.0)
    rejected: list[str] = []
    eligible = np.ones(len(filt), dtype=bool)       # points not yet inside a rejected hull
    for t in range(1, int(max_tries) + 1):
        a = float(rng.uniform(0.0, 2.0 * math.pi))
        u = np.array([math.cos(a), math.sin(a)])
        if not eligible.any():
            rejected.append(f"try {t}: every filtered point lies in a rejected hull")
            break
        cand = np.flatnonzero(eligible)
        s = int(cand[np.argmax(filt[cand] @ u)])
        try:
            poly, k_used = _concave_hull(filt, k, s, u, kmx, True, margin, cap)
        except ValueError as exc:
            rejected.append(f"try {t}: {exc}")
            eligible[s] = False
            continue
        poly, n_dents = _fill_dents(poly, dents)
        w = polygon_min_width(poly)
        if w >= min_span_m:
            return poly, {"tries": t, "k": k_used, "n_filtered": int(len(filt)),
                          "filtered_points": int(len(filt)),
                          "n_vertices": int(len(poly)), "start": filt[s].copy(),
                          "direction": u, "min_width": float(w), "n_dents_filled": n_dents,
                          "rejected": rejected}
        rejected.append(f"try {t}: hull spans only {w:.3f} m < min_span_m = {min_span_m} m")
        # later starts are drawn from outside the rejected hull (and never its start again)
        eligible &= ~points_in_polygon(filt, poly)
        eligible &= distance_to_edges(filt, poly) > on_edge
        eligible[s] = False
    raise ValueError(f"room outline: no acceptable hull in {max_tries} tries "
                     f"({len(filt)} filtered points); " + "; ".join(rejected[-3:]))
