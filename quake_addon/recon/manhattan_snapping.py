"""Partial Manhattan snapping of the room outline (thesis 3.3.3, Eq. 3.13-3.14).

The concave hull of the projected points (:mod:`quake_addon.recon.concave_hull`) is noisy and has
far too many vertices.  The Manhattan-world assumption is enforced only partially, so chamfered
corners survive: the principal axes X', Y' come from the mode of the histogram of edge-normal
directions, a non-uniform grid is formed by clustering the X' and the Y' components of the
vertices independently with 1-D k-means (k chosen by the Akaike Information Criterion under a
Gaussian error model of standard deviation sigma, Eq. 3.13-3.14), each component is snapped to
its nearest grid line when that line is within sigma, and the degeneracies this leaves (repeated
vertices, collinear runs, spikes) are removed.

Three choices go beyond the thesis' text, each because a voxel-grid hull needs it: the mode is
refined by fitting the walls' vertices (short hull edges follow the grid's staircase, not the
wall); only wall coordinates are clustered and snapped (the X' of a vertex on a straight run
along Y', and vice versa), since the other component of a vertex spreads evenly along its wall
and would make the AIC place grid lines everywhere, dragging chamfer vertices onto them and
turning slanted walls into staircases; and corners cut by the grid are restored by meeting the
neighbouring edges.

Functions and their parameters
------------------------------
:func:`principal_axes_angle` ``(polygon, *, bin_deg=1.0, refine=True, axis_tol_deg=22.5,
run_tol_m=0.05)``
    ``bin_deg``: width (degrees) of the bins of the edge-length-weighted histogram of edge-normal
    directions folded modulo 90 degrees, whose mode gives the axes; ``refine``: then fit the
    angle to the walls (straight runs of the outline, cut by Douglas-Peucker at ``run_tol_m``
    metres, whose chord is within ``axis_tol_deg`` degrees of an axis), so that it is neither
    quantised to the bins nor biased by the staircase of a voxel-grid outline.  Returns the
    angle of X' in ``[0, pi/2)``.

:func:`kmeans_1d` ``(values, k, *, iters=100, method="exact")``
    ``k``: number of clusters (capped at the number of distinct values); ``method``: ``"exact"``,
    the optimal clustering by dynamic programming over the sorted values, or ``"lloyd"``,
    Lloyd's iterations from centroids at the ``(i + 1/2) / k`` quantiles; ``iters``: most Lloyd
    iterations.  Both are deterministic.

:func:`kmeans_1d_aic` ``(values, *, sigma=0.05, k_max=None)``
    ``sigma``: standard deviation (m) of the Gaussian error model of Eq. 3.14; ``k_max``: largest
    k tried (default: the number of distinct values, at most 40).  AIC(k) = 2k - 2 ln L with
    L = prod_i N(x_i - x'_i; sigma), x'_i the centroid nearest to x_i (Eq. 3.13-3.14), for the
    exact k-means clustering of every k.

:func:`snap_polygon` ``(polygon, *, sigma=0.05, bin_deg=1.0, k_max=None, spike_deg=20.0,
axis_tol_deg=22.5, refit_edges=True, min_edge_m=None)``
    ``sigma``: the error-model standard deviation, also the snapping distance (a component moves
    to its nearest grid line only if that line is within sigma), the simplification tolerance
    (a vertex closer than sigma to the line through its two neighbours is removed) and, divided
    by 5, the distance under which consecutive vertices are merged; ``bin_deg`` and ``k_max``
    are passed to :func:`principal_axes_angle` and :func:`kmeans_1d_aic`; ``spike_deg``: a
    vertex whose two edges meet at less than this angle (degrees) is a spike and is removed;
    ``axis_tol_deg``: a vertex's X' (Y') is only snapped if one of its own edges is within this
    angle of Y' (X'); also passed to :func:`principal_axes_angle` (with ``run_tol_m = sigma``);
    ``refit_edges``: re-place the final vertices where
    the lines fitted to the vertices each edge replaced meet; ``min_edge_m``: a chain of edges
    shorter than this between two longer edges (a cut corner, a dent) is replaced by the
    meeting point of those edges (default ``4 * sigma``).

Polygons are ``(K, 2)`` counter-clockwise vertex arrays without a repeated closing vertex.
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import polygon_signed_area

__all__ = ["principal_axes_angle", "kmeans_1d", "kmeans_1d_aic", "snap_polygon"]

_HALF_PI = 0.5 * math.pi


# ----------------------------------------------------------------------------- principal axes
def _douglas_peucker_closed(p, tol):
    """Indices (ascending) of the vertices Douglas-Peucker keeps on the closed polygon ``p``."""
    n = len(p)
    far = int(np.argmax(np.hypot(*(p - p[0]).T)))
    keep = {0, far} if far else {0}
    stack = [(0, far), (far, n)] if far else [(0, n)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        a, b = p[i], p[j % n]
        mid = p[i + 1:j]
        d = b - a
        L = math.hypot(d[0], d[1])
        if L > 0:
            dist = np.abs(d[0] * (mid[:, 1] - a[1]) - d[1] * (mid[:, 0] - a[0])) / L
        else:
            dist = np.hypot(*(mid - a).T)
        k = int(np.argmax(dist))
        if dist[k] > tol:
            m = i + 1 + k
            keep.add(m)
            stack += [(i, m), (m, j)]
    return np.array(sorted(keep))


def _runs(p, tol):
    """The straight runs of the closed polygon ``p``: vertex index arrays of its Douglas-Peucker
    segments at tolerance ``tol`` (consecutive runs share their end vertex)."""
    brk = _douglas_peucker_closed(p, tol)
    n = len(p)
    return [np.arange(brk[r], (brk[r + 1] if r + 1 < len(brk) else brk[0] + n) + 1) % n
            for r in range(len(brk))]


def principal_axes_angle(polygon, *, bin_deg: float = 1.0, refine: bool = True,
                         axis_tol_deg: float = 22.5, run_tol_m: float = 0.05) -> float:
    """Angle (radians, ``[0, pi/2)``) of the principal axis X' of a polygon (thesis 3.3.3).

    The outline is cut into straight runs (Douglas-Peucker at ``run_tol_m``; 0: its edges) and
    the mode of the length-weighted histogram of their normal directions folded modulo 90°
    (``bin_deg`` bins) gives the axes; with ``refine`` the angle is then fitted to the vertex
    positions: each run whose chord is within ``axis_tol_deg`` of X' (of Y') and strays at most
    ``2 * run_tol_m`` across it (give or take half a bin in the first round; this leaves
    slanted walls out) is a wall along that axis, and the angle minimising the summed
    squared distances of the wall vertices to lines of that direction (free offset per wall) is
    found in closed form; repeated with the new axes until stable. Refining matters for outlines
    built on a voxel grid, whose short edges follow the grid's staircase rather than the wall,
    so that their directions gather either side of the wall's instead of around it.
    """
    p = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"polygon must be (K >= 2, 2), got shape {p.shape}")
    if not bin_deg > 0:
        raise ValueError(f"bin_deg must be positive, got {bin_deg}")
    if not np.any(np.roll(p, -1, axis=0) != p):
        raise ValueError("polygon has no edge of non-zero length")
    # the straight runs of the outline (Douglas-Peucker segments at run_tol_m; the edges of a
    # clean polygon): on a voxel-grid outline single edges follow the grid's staircase
    runs = _runs(p, run_tol_m) if run_tol_m > 0 else \
        [np.array([i, (i + 1) % len(p)]) for i in range(len(p))]
    chords = np.array([p[r[-1]] - p[r[0]] for r in runs])
    clen = np.hypot(chords[:, 0], chords[:, 1])
    # normal direction = chord direction - 90°, identical modulo 90°
    a = np.mod(np.arctan2(chords[:, 1], chords[:, 0]), _HALF_PI)
    nb = max(1, int(round(90.0 / bin_deg)))
    bw = _HALF_PI / nb
    hist = np.bincount(np.minimum((a / bw).astype(np.int64), nb - 1), weights=clen, minlength=nb)
    ang = (int(np.argmax(hist)) + 0.5) * bw
    if not refine:
        return float(ang)
    scat = [(p[r] - p[r].mean(axis=0)).T @ (p[r] - p[r].mean(axis=0)) for r in runs]
    tol = math.radians(axis_tol_deg)
    for it in range(20):
        rel = np.arctan2(chords[:, 1], chords[:, 0]) - ang
        rel = np.mod(rel + _HALF_PI, math.pi) - _HALF_PI                  # in [-90°, 90°)
        dev = np.minimum(np.abs(rel), _HALF_PI - np.abs(rel))            # from the nearer axis
        # walls along the axes, not slanted ones: the chord strays at most 2 run_tol_m across
        # the axis, give or take the uncertainty of the first estimate (half a bin)
        slack = math.sin(bw / 2) if it == 0 else 0.0
        wall = (dev <= tol) & (clen * (np.sin(dev) - slack) <= 2.0 * run_tol_m)
        S = np.zeros((2, 2))
        for r in np.flatnonzero(wall):
            S += scat[r] if abs(rel[r]) <= _HALF_PI / 2 else -scat[r]    # along X' / along Y'
        if not np.any(S):
            break
        _, vecs = np.linalg.eigh(S)
        nrm = vecs[:, 0]                                      # normal of the X' walls
        new = float(np.mod(math.atan2(-nrm[0], nrm[1]), _HALF_PI))
        step = abs(np.mod(new - ang + _HALF_PI / 2, _HALF_PI) - _HALF_PI / 2)
        ang = new
        if step < 1e-12:
            break
    return 0.0 if ang >= _HALF_PI else float(ang)


# -------------------------------------------------------------------------------- 1-D k-means
def _check_values(values, what):
    x = np.asarray(values, dtype=np.float64).ravel()
    if len(x) == 0:
        raise ValueError(f"{what} needs at least one value")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{what} values must be finite")
    return x


def _exact_dp(xs, k_max):
    """Optimal 1-D k-means of the sorted ``xs`` for every k <= k_max (dynamic programming).

    Returns ``(sse, back)``: ``sse[k - 1]`` the smallest within-cluster sum of squares with k
    contiguous clusters, and ``back[k - 1, j]`` the first index of the last cluster in the best
    k-partition of ``xs[:j + 1]``.  Time O(k_max n^2), memory O(k_max n) (columns in blocks).
    """
    n = len(xs)
    c = xs - xs[n // 2]                              # centred: better conditioned sums
    s1 = np.concatenate([[0.0], np.cumsum(c)])
    s2 = np.concatenate([[0.0], np.cumsum(c * c)])
    i = np.arange(n)

    def cost(jcols):                                 # (n rows i, len(jcols)) segment SSE, i <= j
        j1 = jcols[None, :] + 1
        cnt = j1 - i[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            v = (s2[j1] - s2[i[:, None]]) - (s1[j1] - s1[i[:, None]]) ** 2 / cnt
        return np.where(cnt > 0, np.maximum(v, 0.0), np.inf)

    back = np.zeros((k_max, n), dtype=np.int64)
    sse = np.empty(k_max)
    full = n * n <= (1 << 22)
    cmat = cost(np.arange(n)) if full else None       # all segments at once when it fits
    prev = (cmat[0] if full else cost(np.arange(n))[0]).copy()   # one cluster: xs[0..j]
    sse[0] = prev[-1]
    block = n if full else max(1, (1 << 21) // n)
    for m in range(2, k_max + 1):
        shifted = np.concatenate([[np.inf], prev[:-1]])    # best (m-1)-partition of xs[:i]
        cur = np.full(n, np.inf)
        for j0 in range(0, n, block):
            cols = np.arange(j0, min(n, j0 + block))
            tot = shifted[:, None] + (cmat if full else cost(cols))
            arg = np.argmin(tot, axis=0)
            cur[cols] = tot[arg, np.arange(len(cols))]
            back[m - 1, cols] = arg
        prev = cur
        sse[m - 1] = prev[-1]
    return sse, back


def _centroids_from_dp(xs, back, k):
    """Centroids (ascending) of the best k-partition found by :func:`_exact_dp`."""
    out = []
    j = len(xs) - 1
    for m in range(k, 0, -1):
        i0 = int(back[m - 1, j]) if m > 1 else 0
        out.append(float(np.mean(xs[i0:j + 1])))
        j = i0 - 1
    return np.array(out[::-1])


def kmeans_1d(values, k: int, *, iters: int = 100, method: str = "exact"):
    """Deterministic 1-D k-means.

    ``method="exact"`` (default): the globally optimal clustering by dynamic programming over
    the sorted values (optimal 1-D clusters are contiguous); ``method="lloyd"``: Lloyd's
    iterations (at most ``iters``) from centroids at the ``(i + 1/2) / k`` quantiles, which can
    stop in a local optimum.  ``k`` is capped at the number of distinct values.  Returns
    ``(centroids, labels)``: ascending centroids and, per value, the index of its nearest one.
    """
    x = _check_values(values, "kmeans_1d")
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    xs = np.sort(x)
    k = min(int(k), len(np.unique(xs)))
    if method == "exact":
        _, back = _exact_dp(xs, k)
        c = _centroids_from_dp(xs, back, k)
        return c, _nearest(x, c)
    if method != "lloyd":
        raise ValueError(f"method must be 'exact' or 'lloyd', got {method!r}")
    c = np.quantile(xs, (np.arange(k) + 0.5) / k)
    labels = None
    for _ in range(max(1, int(iters))):
        new = _nearest(xs, c)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        cnt = np.bincount(labels, minlength=k)
        sums = np.bincount(labels, weights=xs, minlength=k)
        c = np.where(cnt > 0, sums / np.maximum(cnt, 1), c)
    c = np.sort(c)
    return c, _nearest(x, c)


def _nearest(x, c):
    """Index of the nearest of the ascending centroids ``c`` for each value of ``x``."""
    return np.searchsorted(0.5 * (c[1:] + c[:-1]), x) if len(c) > 1 else np.zeros(len(x), np.int64)


def kmeans_1d_aic(values, *, sigma: float = 0.05, k_max: int | None = None):
    """1-D k-means with k chosen by the Akaike Information Criterion (thesis Eq. 3.13-3.14).

    For k = 1 .. ``k_max`` (default: number of distinct values, at most 40),
    ``AIC(k) = 2 k - 2 ln L`` with ``L = prod_i N(x_i - x'_i; sigma)`` and ``x'_i`` the centroid
    nearest to ``x_i``, for the optimal k-means clustering (:func:`kmeans_1d`, exact); the k of
    the smallest AIC is kept (the smaller k on ties).  Returns ``(centroids, info)`` with
    ``info = {"k", "aic" (array, entry k - 1 for k clusters), "labels"}``.
    """
    x = _check_values(values, "kmeans_1d_aic")
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    xs = np.sort(x)
    n_distinct = len(np.unique(xs))
    kmx = min(n_distinct, 40) if k_max is None else max(1, min(int(k_max), n_distinct))
    sse, back = _exact_dp(xs, kmx)
    # -2 ln L = sum r^2 / sigma^2 + 2 m ln(sigma sqrt(2 pi)); optimal 1-D clusters assign every
    # value to its nearest centroid, so the partition SSE is the nearest-centroid residual sum.
    const = 2.0 * len(x) * math.log(sigma * math.sqrt(2.0 * math.pi))
    ks = np.arange(1, kmx + 1)
    aic = 2.0 * ks + sse / sigma ** 2 + const
    best = int(np.argmin(aic)) + 1
    c = _centroids_from_dp(xs, back, best)
    return c, {"k": best, "aic": aic, "labels": _nearest(x, c)}


# ---------------------------------------------------------------------------------- snapping
def _rot(p, a):
    c, s = math.cos(a), math.sin(a)
    return p @ np.array([[c, s], [-s, c]])          # row vectors rotated by +a


def _line_dist(p):
    """Distance of every vertex to the line through its two neighbours (to the neighbour if they
    coincide), and the distance between the neighbours."""
    u, w = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
    ch = w - u
    L = np.hypot(ch[:, 0], ch[:, 1])
    cr = np.abs(ch[:, 0] * (p[:, 1] - u[:, 1]) - ch[:, 1] * (p[:, 0] - u[:, 0]))
    return np.where(L > 0, cr / np.maximum(L, 1e-300), np.hypot(*(p - u).T)), L


def _collapse(p):
    """Per edge i (vertex i -> i+1): the point where its two neighbouring edges, extended, meet,
    and how far that moves the outline (distance of the point to edge i); inf where they do not
    meet ahead of both ends or the edge is not at most half as long as each neighbour."""
    a = p
    b = np.roll(p, -1, axis=0)
    da = a - np.roll(p, 1, axis=0)                 # direction of the edge into a
    db = np.roll(p, -2, axis=0) - b                # direction of the edge out of b
    den = da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0]
    ab = b - a
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = (ab[:, 0] * db[:, 1] - ab[:, 1] * db[:, 0]) / den      # x = a + t da
        u = (ab[:, 0] * da[:, 1] - ab[:, 1] * da[:, 0]) / den      # x = b + u db
        ok = np.isfinite(t) & np.isfinite(u) & (t >= 0) & (u <= 0) & (np.abs(den) > 0)
        # only a short edge between two longer ones: their directions are the reliable ones
        la, lb, lab = np.hypot(*da.T), np.hypot(*db.T), np.hypot(*ab.T)
        ok &= 2.0 * lab <= np.minimum(la, lb)
        t = np.where(ok, t, 0.0)
        x = a + t[:, None] * da
        L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
        s = np.clip(np.sum((x - a) * ab, axis=1) / L2, 0.0, 1.0)
        move = np.hypot(*(x - (a + s[:, None] * ab)).T)
        reach = np.maximum(np.hypot(*(x - a).T), np.hypot(*(x - b).T))
    ok &= np.isfinite(move)
    return x, np.where(ok, move, np.inf), np.where(ok, lab, np.inf), np.where(ok, reach, np.inf)


def _short_chain(p, min_edge):
    """The shortest chain of consecutive edges shorter than ``min_edge`` between two longer edges.

    Returns ``(first, count, x)``: the chain runs from vertex ``first`` over ``count`` inner
    vertices to vertex ``first + count + 1``; ``x`` is the meeting point of the two bounding
    edges (they meet ahead of both at more than 20°, within ``min_edge`` of every chain vertex),
    which replaces the chain, or ``None`` when the chain's inner vertices are simply dropped
    (bounding edges nearly parallel, every inner vertex within ``min_edge`` of the new edge).
    ``None`` when there is no such chain.
    """
    n = len(p)
    L = np.hypot(*(np.roll(p, -1, axis=0) - p).T)             # edge i: vertex i -> i + 1
    short = L < min_edge
    if short.all() or not short.any():
        return None
    best = None
    starts = np.flatnonzero(short & ~np.roll(short, 1))       # first short edge of each chain
    for s0 in starts:
        m = 0
        while short[(s0 + m) % n]:
            m += 1                                            # edges s0 .. s0 + m - 1 short
        if m + 2 > n:
            continue
        total = float(L[(s0 + np.arange(m)) % n].sum())
        if best is not None and total >= best[0]:
            continue
        a0, a1 = p[(s0 - 1) % n], p[s0]                       # incoming long edge a0 -> a1
        b0, b1 = p[(s0 + m) % n], p[(s0 + m + 1) % n]         # outgoing long edge b0 -> b1
        chain = p[(s0 + np.arange(m + 1)) % n]
        da, db = a1 - a0, b1 - b0
        den = da[0] * db[1] - da[1] * db[0]
        sin = abs(den) / max(L[(s0 - 1) % n] * L[(s0 + m) % n], 1e-300)
        if sin > math.sin(math.radians(20.0)):
            w = b0 - a1
            t = (w[0] * db[1] - w[1] * db[0]) / den
            u = (w[0] * da[1] - w[1] * da[0]) / den
            x = a1 + t * da
            if t >= 0 and u <= 0 and np.max(np.hypot(*(chain - x).T)) <= min_edge:
                best = (total, ((s0 - 0) % n, m - 1, x))
        elif m >= 2:
            seg = b0 - a1
            sl = max(float(seg @ seg), 1e-300)
            inner = chain[1:-1]
            tt = np.clip((inner - a1) @ seg / sl, 0.0, 1.0)
            if np.max(np.hypot(*(inner - (a1 + tt[:, None] * seg)).T)) <= min_edge:
                best = (total, (s0 % n, m - 1, None))
    return None if best is None else best[1]


def _cleanup(p, rank, sigma, spike_deg, min_edge=0.0):
    """Remove degeneracies until none is left (see :func:`snap_polygon`).

    ``rank``: per vertex, how many of its components were snapped; of two merged vertices the
    one with the higher rank is kept.  Returns the polygon and, per kept vertex, its index in
    ``p`` (a collapsed edge keeps the index of its first vertex).
    """
    merge = sigma / 5.0
    cos_spike = math.cos(math.radians(spike_deg))
    idx = np.arange(len(p))

    def drop(i):
        nonlocal p, rank, idx
        p, rank, idx = np.delete(p, i, axis=0), np.delete(rank, i), np.delete(idx, i)

    while len(p) > 3:
        n = len(p)
        # near-coincident consecutive vertices: merge into the better-snapped one
        nxt = np.roll(p, -1, axis=0)
        gap = np.hypot(*(nxt - p).T)
        if np.any(gap < merge):
            i = int(np.argmin(gap))
            j = (i + 1) % n
            drop(j if rank[i] >= rank[j] else i)
            continue
        dist, chord = _line_dist(p)
        # spikes: the outline leaves a vertex and comes back to (nearly) where it left, or turns
        # back by more than 180° - spike_deg
        du, dw = np.roll(p, 1, axis=0) - p, nxt - p
        cosv = np.sum(du * dw, axis=1) / np.maximum(np.hypot(*du.T) * np.hypot(*dw.T), 1e-300)
        spike = (chord < merge) | (cosv > cos_spike)
        if np.any(spike):
            drop(int(np.flatnonzero(spike)[np.argmax(cosv[spike])]))
            continue
        # drop a vertex (collinear runs, noise along straight and chamfered edges) or collapse a
        # short edge into the meeting point of its neighbours (a corner the voxel grid cut off)
        # if that moves the outline by less than sigma; of those, the one changing the least
        # area first (Visvalingam-Whyatt order), so that a long edge never replaces a corner
        # that a tiny collapse restores.
        if n > 4:
            x, move, elen, reach = _collapse(p)
        else:
            x, move, elen, reach = p, np.full(n, np.inf), np.full(n, np.inf), np.full(n, np.inf)
        area_v = np.where(dist < sigma, 0.5 * dist * chord, np.inf)
        area_e = np.where(move < sigma, 0.5 * np.abs((p[:, 0] - x[:, 0]) * (nxt[:, 1] - x[:, 1])
                                                     - (p[:, 1] - x[:, 1]) * (nxt[:, 0] - x[:, 0])),
                          np.inf)
        i, e = int(np.argmin(area_v)), int(np.argmin(area_e))
        if not (np.isfinite(area_v[i]) or np.isfinite(area_e[e])):
            # nothing within sigma is left: replace a chain of edges shorter than min_edge
            # between two longer edges (a corner the outline cut, a dent: too small to be a
            # chamfer) by the meeting point of those edges, or drop its inner vertices
            ch = _short_chain(p, min_edge) if min_edge > 0 else None
            if ch is None:
                break
            first, count, xnew = ch
            gone = (first + 1 + np.arange(count)) % n       # the chain's inner vertices
            if xnew is not None:
                p = p.copy()
                p[first] = xnew
                gone = np.append(gone, (first + 1 + count) % n)   # ... and its last one
                rank = rank.copy()
                rank[first] = 2
            drop(gone)
            continue
        if area_v[i] <= area_e[e]:
            drop(i)
        else:
            j = (e + 1) % n
            p, rank = p.copy(), rank.copy()
            p[e] = x[e]
            rank[e] = max(rank[e], rank[j])
            drop(j)
    return p, idx


def _refit_edges(out, idx, q, sigma, max_move):
    """Re-place the vertices of the simplified polygon ``out`` (principal frame) as the meeting
    points of lines fitted to the vertices of ``q`` that each edge replaced.

    An edge whose ends differ by less than ``sigma`` in one principal coordinate is a wall along
    that axis and keeps it at the median of its vertices' coordinate (the grid line where they
    were snapped); any other edge (a chamfer) gets the total-least-squares line of the replaced
    vertices strictly inside it (of its two ends if fewer than two).  A vertex whose neighbouring
    lines are nearly parallel, or whose new place is more than ``max_move`` away, stays put.
    """
    m, n = len(out), len(q)
    lines = []
    for t in range(m):
        a, b = int(idx[t]), int(idx[(t + 1) % m])
        inner = np.arange(a + 1, b if b > a else b + n) % n
        A, B = out[t], out[(t + 1) % m]
        d = B - A
        if abs(d[1]) < sigma and abs(d[0]) > abs(d[1]):          # along X': Y' = const
            ys = np.concatenate([q[inner, 1], [A[1], B[1]]])
            lines.append((np.array([0.0, float(np.median(ys))]), np.array([1.0, 0.0])))
        elif abs(d[0]) < sigma and abs(d[1]) > abs(d[0]):        # along Y': X' = const
            xs = np.concatenate([q[inner, 0], [A[0], B[0]]])
            lines.append((np.array([float(np.median(xs)), 0.0]), np.array([0.0, 1.0])))
        else:
            pts = q[inner] if len(inner) >= 2 else np.stack([A, B])
            c = pts.mean(axis=0)
            _, _, vt = np.linalg.svd(pts - c)
            u = vt[0] if np.hypot(*vt[0]) > 0 else d / max(np.hypot(*d), 1e-300)
            lines.append((c, u if u @ d >= 0 else -u))
    res = out.copy()
    for t in range(m):
        (c1, u1), (c2, u2) = lines[t - 1], lines[t]
        den = u1[0] * u2[1] - u1[1] * u2[0]
        if abs(den) < math.sin(math.radians(10.0)):
            continue
        w = c2 - c1
        x = c1 + u1 * ((w[0] * u2[1] - w[1] * u2[0]) / den)
        if np.hypot(*(x - out[t])) <= max_move:
            res[t] = x
    return res


def _is_simple(p, self_intersections) -> bool:
    return len(p) >= 3 and polygon_signed_area(p) > 0 and not self_intersections(p)


def _simplify(q, rank, sigma, spike_deg, min_edge, refit, self_intersections):
    """Degeneracy removal and edge refit of the principal-frame polygon ``q`` (None: not simple)."""
    out, idx = _cleanup(q, rank, sigma, spike_deg, min_edge)
    if refit and len(out) >= 3:
        fit = _refit_edges(out, idx, q, sigma, 2.0 * sigma)
        fit, _ = _cleanup(fit, np.full(len(fit), 2), sigma, spike_deg, min_edge)
        if _is_simple(fit, self_intersections):
            out = fit
    return out if _is_simple(out, self_intersections) else None


def snap_polygon(polygon, *, sigma: float = 0.05, bin_deg: float = 1.0, k_max: int | None = None,
                 spike_deg: float = 20.0, axis_tol_deg: float = 22.5, refit_edges: bool = True,
                 min_edge_m: float | None = None):
    """Partial Manhattan snapping of a room outline (thesis 3.3.3, Eq. 3.13-3.14).

    The vertices are rotated into the principal frame (:func:`principal_axes_angle`); the
    outline is cut into straight runs (Douglas-Peucker at ``sigma``); the X' components of the
    vertices on runs along Y' whose ends differ by at most ``2 * sigma`` in X' (walls) that have
    an edge within ``axis_tol_deg`` of Y' and, likewise, the Y' components of those on walls
    along X' are clustered independently (:func:`kmeans_1d_aic`), and each of them within
    ``sigma`` of its nearest centroid is set to it; other components (along a wall, on chamfers
    and slanted walls) are left as they are. Then the degeneracies are removed until nothing
    changes: consecutive vertices closer than ``sigma / 5`` (the better-snapped one is kept);
    spikes (vertices whose two neighbours are closer than ``sigma / 5``, or whose edges meet at
    less than ``spike_deg`` degrees); vertices closer than ``sigma`` to the line through their
    neighbours (collinear runs, noise along straight and chamfered edges) and short edges whose
    neighbouring edges meet within ``sigma`` of them, the one changing the least area first;
    and, when none of those is left, chains of edges shorter than ``min_edge_m`` between two
    longer edges. With ``refit_edges`` the vertices are finally re-placed where the lines of
    consecutive edges meet (a wall keeps its grid line, a chamfer gets the line fitted to the
    vertices it replaced). If snapping made the outline cross itself, the unsnapped outline is
    simplified instead (``info["fallback"]``).
    Returns ``(snapped, info)``: the CCW simple ``(K, 2)`` polygon and ``{"angle", "grid_x",
    "grid_y" (grid lines in the principal frame), "k_x", "k_y", "aic_x", "aic_y", "n_before",
    "n_after", "n_snapped_x", "n_snapped_y", "fallback"}``.  Raises ``ValueError`` if no simple
    polygon remains.
    """
    from ..scene_model.schema import polygon_self_intersections

    p = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"polygon must be (K >= 3, 2), got shape {p.shape}")
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    if polygon_signed_area(p) < 0:
        p = p[::-1]
    ang = principal_axes_angle(p, bin_deg=bin_deg, axis_tol_deg=axis_tol_deg, run_tol_m=sigma)
    q = _rot(p, -ang)
    # A vertex's X' is a wall coordinate if it lies on a straight run (Douglas-Peucker at sigma)
    # along Y' whose ends are at most 2 sigma apart in X' (one grid line can then be within sigma
    # of both), and one of its own edges is within axis_tol_deg of Y' (a run's end vertex may
    # already be the first of a chamfer); and vice versa.  Only those components are clustered
    # and snapped.
    tan_tol = math.tan(math.radians(min(float(axis_tol_deg), 89.0)))
    e_in = np.abs(q - np.roll(q, 1, axis=0))
    e_out = np.abs(np.roll(q, -1, axis=0) - q)
    wall = np.zeros((len(q), 2), dtype=bool)        # [:, 0]: X' is a wall coordinate
    for r in _runs(q, sigma):
        d = np.abs(q[r[-1]] - q[r[0]])
        for axis in (0, 1):                          # run along the other axis, straight enough
            if d[axis] <= 2.0 * sigma and d[1 - axis] > d[axis]:
                wall[r, axis] = True
    for axis in (0, 1):
        wall[:, axis] &= (e_in[:, axis] <= tan_tol * e_in[:, 1 - axis]) \
            | (e_out[:, axis] <= tan_tol * e_out[:, 1 - axis])
    grids, infos, snapped = [], [], []
    rank = np.zeros(len(q), dtype=np.int64)
    for axis in (0, 1):
        use = wall[:, axis]
        if not np.any(use):
            grids.append(np.zeros(0))
            infos.append({"k": 0, "aic": np.zeros(0)})
            snapped.append(0)
            continue
        c, inf = kmeans_1d_aic(q[use, axis], sigma=sigma, k_max=k_max)
        near = c[_nearest(q[:, axis], c)]
        hit = use & (np.abs(q[:, axis] - near) <= sigma)
        q[hit, axis] = near[hit]
        rank += hit
        grids.append(c)
        infos.append(inf)
        snapped.append(int(hit.sum()))
    min_edge = 4.0 * sigma if min_edge_m is None else float(min_edge_m)
    out = _simplify(q, rank, sigma, spike_deg, min_edge, refit_edges, polygon_self_intersections)
    fallback = out is None
    if fallback:     # snapping folded the outline over itself: simplify the unsnapped one
        out = _simplify(_rot(p, -ang), np.zeros(len(p), np.int64), sigma, spike_deg, min_edge,
                        refit_edges, polygon_self_intersections)
    if out is None:
        raise ValueError(f"snapping left no simple polygon (from {len(p)} vertices)")
    out = _rot(out, ang)
    info = {"angle": ang, "grid_x": grids[0], "grid_y": grids[1],
            "k_x": infos[0]["k"], "k_y": infos[1]["k"],
            "aic_x": infos[0]["aic"], "aic_y": infos[1]["aic"],
            "n_before": int(len(p)), "n_after": int(len(out)),
            "n_snapped_x": snapped[0], "n_snapped_y": snapped[1], "fallback": fallback}
    return np.ascontiguousarray(out), info
