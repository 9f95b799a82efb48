"""Patch linking with physical stability reasoning (thesis 3.3.6, Algorithm 1, Figs. 3.37-3.39).

The patches of all scans (3.3.5), in the room frame after alignment, are grouped into clusters
such that every cluster is physically stable and distant patches stay apart; the stable clusters
are the interior objects.

**IsStable(cluster)**: the cluster's centre of mass falls inside its support polygon (the zero
moment point criterion of a static body).

- *Centre of mass*: the mean of the centres of the ``voxel_m`` (2 cm) voxels its points occupy,
  each voxel once even when several scans saw it.  This weighs the visible surface by area (the
  thesis averages the points, which weighs a surface near a scanner, where points are dense, many
  times more than a distant one, and counts a surface twice where two scans overlap).
- *Support polygon*: the 2-D convex hull of the cluster's points near the floor (z ≤
  ``floor_gap_m`` + ``floor_tol_m``: patch extraction removed everything within ``floor_gap_m`` of
  the floor, so "near" starts there) together with its points that rest on a *support surface of
  another stable cluster*.  Support surfaces are the upward-facing horizontal surfaces found by
  patch extraction (:func:`~.patch_extraction.horizontal_surfaces`: desk tops, shelf boards, box
  lids; not merely the highest points, so a box inside a bookshelf rests on the board under it);
  a point rests on one when it lies between ``surface_below_m`` below and ``surface_above_m``
  above it and at least ``surface_margin_m`` inside its outline (the same rule by which patch
  extraction cut resting objects from their support).  This is the extension the thesis needs for
  a box on a desk: the desk must be stable first, so stability is a fixed point, found by
  propagation from the floor up (a cluster becomes stable as soon as what it needs is).
  A hull of fewer than three points or of no area supports nothing.

**Linking** (Algorithm 1): every patch starts as its own cluster; an action links an unstable
cluster u to another cluster c when c ∪ u is stable, at the cost MinDistance(c, u) (the smallest
distance between their points, on the points averaged on the ``voxel_m`` grid, by k-d tree); the
cheapest action is applied, and so on until none is left; unstable clusters are dropped.
The near-ceiling heuristic: a patch whose top is within ``ceiling_band_m`` of the ceiling is
near-ceiling; an action involving a near-ceiling cluster with MinDistance above ``max_link_m`` is
rejected (so mis-estimated ceiling remnants are not glued onto furniture; unstable, they are
dropped).  Only pairs closer than ``search_radius_m`` are considered at all (beyond the thesis,
which lists every pair: a patch that only something farther away would stabilise is not part
of it).

**Fusion** (beyond the thesis): Algorithm 1 never joins two stable clusters, yet one object seen
from two spots often gives a stable cluster per spot (a desk with its legs from each side, a leg
on its own), and linking alone would report it twice.  Two stable clusters are fused when their
occupied ``fuse_voxel_m`` (3 cm) voxels overlap, either by intersection over union ≥
``fuse_iou`` (two views of the same surfaces) or by the intersection covering at least
``fuse_contain`` of the smaller one (a part seen on its own: a leg, the front of a shelf), the
latter unless the smaller one rests on the larger (a vase on a desk that one scan saw joined to
the desk top must not be swallowed by the desk).  Voxel overlap and not distance: distinct objects
that touch (two desks pushed together, a chair at a desk) share only the voxels along the contact,
a few percent of either, while two views of one object share the voxels of every surface both
saw.  Fused clusters must be stable; pairs are fused in order of decreasing overlap.  Linking and
fusion alternate until neither changes anything (a fused object can stabilise more patches).

Speed: per patch the points are averaged on the ``voxel_m`` grid once (k-d tree, voxel keys, AABB,
the hull of its floor contacts, the hull of its contacts with every other patch's surfaces);
MinDistance is computed once per pair whose AABBs are within ``search_radius_m`` and merged as
the minimum when clusters merge; IsStable of a union uses the cached hulls (the hull of a union is
the hull of the hulls' vertices) and the union of voxel keys; validity of an action is cached
until one of its clusters or a cluster it could rest on changes.

Parameters (:class:`LinkParams`): ``voxel_m`` = 0.02, ``floor_gap_m`` = 0.03 (must equal
``PatchParams.floor_boundary_m``, or its ``boundary_m`` when that is None), ``floor_tol_m`` = 0.03,
``surface_below_m`` = 0.01, ``surface_above_m`` = 0.04, ``surface_margin_m`` = 0.02,
``search_radius_m`` = 0.3, ``ceiling_band_m`` = 0.4, ``max_link_m`` = 0.05, ``fuse_voxel_m`` = 0.03,
``fuse_iou`` = 0.25, ``fuse_contain`` = 0.5, ``fuse_max_gap_m`` = 0.03 (clusters farther apart are
never fused), ``min_contact_points`` = 3.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import numpy as np

from ..geometry import convex_hull_2d, points_in_polygon, polygon_area, signed_distance_to_polygon
from .patch_extraction import Patch, Surface

__all__ = ["LinkParams", "LinkedObject", "LinkResult", "centre_of_mass", "support_polygon", "is_stable",
           "link_patches"]

_BIAS = 1 << 20


@dataclasses.dataclass(frozen=True)
class LinkParams:
    """Parameters of 3.3.6 (module docstring)."""

    voxel_m: float = 0.02
    floor_gap_m: float = 0.03
    floor_tol_m: float = 0.03
    surface_below_m: float = 0.01
    surface_above_m: float = 0.04
    surface_margin_m: float = 0.02
    search_radius_m: float = 0.3
    ceiling_band_m: float = 0.4
    max_link_m: float = 0.05
    fuse_voxel_m: float = 0.03
    fuse_iou: float = 0.25
    fuse_contain: float = 0.5
    fuse_max_gap_m: float = 0.03
    min_contact_points: int = 3


@dataclasses.dataclass
class LinkedObject:
    """A stable cluster of patches: an interior object (room frame).

    ``support``: ``"floor"`` or the id of the object it rests on (the one carrying most of its
    contact points when the floor alone does not hold it); ``supports``: every object whose
    surfaces are part of its support polygon; ``support_height``: the height it stands at (0 for
    the floor, else the supporting surface's); ``surfaces``: its own support surfaces."""

    id: str
    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray | None
    patches: list[tuple[str, int]]
    support: str
    supports: list[str]
    support_height: float
    centre_of_mass: np.ndarray
    support_polygon: np.ndarray
    surfaces: list[Surface]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(axis=0), self.points.max(axis=0)


@dataclasses.dataclass
class LinkResult:
    objects: list[LinkedObject]
    dropped: list[tuple[str, int]]         # patches of clusters that never became stable
    actions: list[dict]                    # every link and fusion, in order
    metrics: dict


# ----------------------------------------------------------------------------------- helpers
def _keys(points: np.ndarray, s: float) -> np.ndarray:
    ijk = np.floor(np.asarray(points, dtype=np.float64) / s).astype(np.int64) + _BIAS
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def _centres(keys: np.ndarray, s: float) -> np.ndarray:
    k = np.asarray(keys, dtype=np.int64)
    ijk = np.stack([(k >> 42) & 0x1FFFFF, (k >> 21) & 0x1FFFFF, k & 0x1FFFFF], axis=1) - _BIAS
    return (ijk + 0.5) * s


def _voxel_means(points: np.ndarray, s: float) -> np.ndarray:
    _, inv, cnt = np.unique(_keys(points, s), return_inverse=True, return_counts=True)
    return np.stack([np.bincount(inv, weights=points[:, c]) for c in range(3)], axis=1) / cnt[:, None]


def _hull(xy) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return xy
    return convex_hull_2d(np.unique(np.round(xy, 4), axis=0))


def _com_inside(com_xy: np.ndarray, support_xy: np.ndarray) -> tuple[bool, np.ndarray]:
    hull = _hull(support_xy)
    if len(hull) < 3 or polygon_area(hull) <= 1e-8:
        return False, hull
    return bool(points_in_polygon(np.asarray(com_xy, float)[None, :2], hull)[0]), hull


def centre_of_mass(points, voxel_m: float = 0.02) -> np.ndarray:
    """Mean of the centres of the voxels the points occupy (each voxel once: area-weighted)."""
    return _centres(np.unique(_keys(np.asarray(points, dtype=np.float64), voxel_m)), voxel_m).mean(axis=0)


def _floor_contacts(points: np.ndarray, params: LinkParams) -> np.ndarray:
    return points[points[:, 2] <= params.floor_gap_m + params.floor_tol_m, :2]


def _surface_contacts(points: np.ndarray, s: Surface, params: LinkParams) -> np.ndarray:
    z = points[:, 2]
    band = np.flatnonzero((z >= s.height - params.surface_below_m) & (z <= s.height + params.surface_above_m))
    if len(band) == 0:
        return np.zeros((0, 2))
    xy = points[band, :2]
    lo, hi = s.polygon.min(axis=0), s.polygon.max(axis=0)
    xy = xy[np.all((xy > lo) & (xy < hi), axis=1)]
    if len(xy) == 0:
        return xy
    return xy[signed_distance_to_polygon(xy, s.polygon) < -params.surface_margin_m]


def support_polygon(points, surfaces: Sequence[Surface] = (), params: LinkParams = LinkParams()) -> np.ndarray:
    """The support polygon (CCW hull, (K, 2)) of an object's points: its points near the floor and
    those resting on any of ``surfaces`` (the support surfaces of the objects below it)."""
    pts = np.asarray(points, dtype=np.float64)
    parts = [_floor_contacts(pts, params)]
    for s in surfaces:
        c = _surface_contacts(pts, s, params)
        if len(c) >= params.min_contact_points:
            parts.append(c)
    return _hull(np.vstack(parts))


def is_stable(points, surfaces: Sequence[Surface] = (), params: LinkParams = LinkParams()) -> bool:
    """IsStable of Algorithm 1 for one object: its centre of mass (:func:`centre_of_mass`) inside
    its :func:`support_polygon` (floor plus the given support surfaces of other objects)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return False
    hull = support_polygon(pts, surfaces, params)
    if len(hull) < 3 or polygon_area(hull) <= 1e-8:
        return False
    return bool(points_in_polygon(centre_of_mass(pts, params.voxel_m)[None, :2], hull)[0])


# ------------------------------------------------------------------------------------ linking
class _Cluster:
    __slots__ = ("id", "members", "keys", "fkeys", "com", "floor_hull", "near_ceiling", "version")

    def __init__(self, cid, members, keys, fkeys, com, floor_hull, near_ceiling):
        self.id, self.members, self.keys, self.fkeys = cid, members, keys, fkeys
        self.com, self.floor_hull, self.near_ceiling, self.version = com, floor_hull, near_ceiling, 0


class _Linker:
    def __init__(self, patches: Sequence[Patch], height: float, params: LinkParams):
        from scipy.spatial import cKDTree
        self.p, self.params, self.patches = params, height, list(patches)
        n = len(self.patches)
        self.rep, self.trees, self.lo, self.hi = [], [], np.zeros((n, 3)), np.zeros((n, 3))
        self.clusters: dict[int, _Cluster] = {}
        self.owner = np.arange(n)                            # patch -> cluster id
        for i, pa in enumerate(self.patches):
            pts = np.asarray(pa.points, dtype=np.float64)
            rep = _voxel_means(pts, params.voxel_m)
            self.rep.append(rep)
            self.trees.append(cKDTree(rep))
            self.lo[i], self.hi[i] = pts.min(axis=0), pts.max(axis=0)
            keys = np.unique(_keys(pts, params.voxel_m))
            self.clusters[i] = _Cluster(i, [i], keys, np.unique(_keys(pts, params.fuse_voxel_m)),
                                        _centres(keys, params.voxel_m).mean(axis=0),
                                        _hull(_floor_contacts(pts, params)),
                                        bool(self.hi[i, 2] >= height - params.ceiling_band_m))
        # contacts: patch p rests on a surface of patch q (q != p): hull of those points
        self.contacts: list[dict[int, np.ndarray]] = [dict() for _ in range(n)]
        self.rests_on_me: list[set[int]] = [set() for _ in range(n)]
        for q, pq in enumerate(self.patches):
            for s in pq.surfaces:
                slo, shi = s.polygon.min(axis=0), s.polygon.max(axis=0)
                zlo, zhi = s.height - params.surface_below_m, s.height + params.surface_above_m
                cand = np.flatnonzero((self.lo[:, 2] <= zhi) & (self.hi[:, 2] >= zlo) &
                                      np.all(self.lo[:, :2] <= shi, axis=1) & np.all(self.hi[:, :2] >= slo, axis=1))
                for p in cand:
                    if p == q:
                        continue
                    c = _surface_contacts(np.asarray(self.patches[p].points, dtype=np.float64), s, params)
                    if len(c) < params.min_contact_points:
                        continue
                    prev = self.contacts[p].get(q)
                    self.contacts[p][q] = _hull(c if prev is None else np.vstack([prev, c]))
                    self.rests_on_me[q].add(p)
        # MinDistance of every pair whose boxes are within the search radius
        r = params.search_radius_m
        gap = np.maximum(0.0, np.maximum(self.lo[:, None, :] - self.hi[None, :, :],
                                         self.lo[None, :, :] - self.hi[:, None, :]))
        box_d = np.linalg.norm(gap, axis=2)
        self.dist: dict[tuple[int, int], float] = {}
        for a, b in zip(*np.nonzero(np.triu(box_d <= r, k=1))):
            a, b = int(a), int(b)
            small, big = (a, b) if len(self.rep[a]) <= len(self.rep[b]) else (b, a)
            d, _ = self.trees[big].query(self.rep[small], k=1, distance_upper_bound=r)
            m = float(np.min(d))
            if np.isfinite(m):
                self.dist[(a, b)] = m
        self.stable: set[int] = set()
        self.valid_cache: dict[tuple, bool] = {}
        self.actions: list[dict] = []
        self.evaluations = 0

    # -- stability
    def _support_points(self, members, exclude: set[int], floor_hull) -> list[np.ndarray]:
        parts = [floor_hull]
        for p in members:
            for q, h in self.contacts[p].items():
                o = int(self.owner[q])
                if o in self.stable and o not in exclude:
                    parts.append(h)
        return parts

    def _partners(self, members, exclude: set[int]) -> tuple:
        out = set()
        for p in members:
            for q in self.contacts[p]:
                o = int(self.owner[q])
                if o in self.stable and o not in exclude:
                    out.add((o, self.clusters[o].version))
        return tuple(sorted(out))

    def _cluster_stable(self, c: _Cluster) -> bool:
        return _com_inside(c.com, np.vstack(self._support_points(c.members, {c.id}, c.floor_hull)))[0]

    def _union(self, a: _Cluster, b: _Cluster):
        keys = np.union1d(a.keys, b.keys)
        com = _centres(keys, self.p.voxel_m).mean(axis=0)
        floor = _hull(np.vstack([a.floor_hull, b.floor_hull]))
        return keys, com, floor

    def _union_stable(self, a: _Cluster, b: _Cluster) -> bool:
        members = a.members + b.members
        exclude = {a.id, b.id}
        key = (a.id, a.version, b.id, b.version, self._partners(members, exclude))
        hit = self.valid_cache.get(key)
        if hit is not None:
            return hit
        self.evaluations += 1
        keys, com, floor = self._union(a, b)
        ok = _com_inside(com, np.vstack(self._support_points(members, exclude, floor)))[0]
        self.valid_cache[key] = ok
        return ok

    def _propagate(self, seeds=None):
        """Grow the stable set to its fixed point (floor first, then what rests on stable ones)."""
        todo = sorted(self.clusters) if seeds is None else sorted(seeds)
        while todo:
            nxt = set()
            for cid in todo:
                c = self.clusters.get(cid)
                if c is None or cid in self.stable:
                    continue
                if self._cluster_stable(c):
                    self.stable.add(cid)
                    for p in c.members:
                        nxt.update(int(self.owner[x]) for x in self.rests_on_me[p])
            todo = sorted(nxt - self.stable)

    def _merge(self, a: int, b: int, kind: str, cost: float):
        """Cluster b into cluster a (a keeps its id)."""
        A, B = self.clusters[a], self.clusters.pop(b)
        A.keys, A.com, A.floor_hull = self._union(A, B)
        A.fkeys = np.union1d(A.fkeys, B.fkeys)
        A.members = A.members + B.members
        A.near_ceiling = A.near_ceiling or B.near_ceiling
        A.version += 1
        self.owner[B.members] = a
        self.stable.discard(b)
        for (x, y) in [k for k in self.dist if b in k]:
            d = self.dist.pop((x, y))
            o = y if x == b else x
            if o == a:
                continue
            k = (min(a, o), max(a, o))
            self.dist[k] = min(self.dist.get(k, np.inf), d)
        self.actions.append({"kind": kind, "into": a, "from": b, "cost": round(float(cost), 5),
                             "patches": [self.patches[i].key for i in B.members]})
        self.stable.add(a)
        seeds = set()
        for p in A.members:
            seeds.update(int(self.owner[x]) for x in self.rests_on_me[p])
        self._propagate(seeds - self.stable)

    def link(self) -> int:
        """Algorithm 1 until no action is left; returns the number of links."""
        n = 0
        while True:
            cands = sorted((d, a, b) for (a, b), d in self.dist.items()
                           if not (a in self.stable and b in self.stable))
            done = False
            for d, a, b in cands:
                A, B = self.clusters[a], self.clusters[b]
                if d > self.p.max_link_m and (A.near_ceiling or B.near_ceiling):
                    continue
                if self._union_stable(A, B):
                    # the unstable one goes into the other (into the stable one when there is one)
                    into, frm = (a, b) if a in self.stable else (b, a) if b in self.stable else (a, b)
                    self._merge(into, frm, "link", d)
                    n += 1
                    done = True
                    break
            if not done:
                return n

    def _rests_on(self, small: _Cluster, big: _Cluster) -> bool:
        bigm = set(big.members)
        return any(q in bigm for p in small.members for q in self.contacts[p])

    def fuse(self) -> int:
        """Merge stable clusters whose voxels overlap (module docstring); returns the number of fusions."""
        n = 0
        while True:
            best = None
            for (a, b), d in self.dist.items():
                if d > self.p.fuse_max_gap_m or a not in self.stable or b not in self.stable:
                    continue
                A, B = self.clusters[a], self.clusters[b]
                inter = len(np.intersect1d(A.fkeys, B.fkeys, assume_unique=True))
                if inter == 0:
                    continue
                iou = inter / (len(A.fkeys) + len(B.fkeys) - inter)
                small, big = (A, B) if len(A.fkeys) <= len(B.fkeys) else (B, A)
                contain = inter / len(small.fkeys)
                ok = iou >= self.p.fuse_iou or (contain >= self.p.fuse_contain and not self._rests_on(small, big))
                if not ok:
                    continue
                score = (max(iou, contain), -a, -b)
                if best is not None and score <= best[0]:
                    continue
                if not self._union_stable(A, B):
                    continue
                best = (score, a, b, iou, contain)
            if best is None:
                return n
            _, a, b, iou, contain = best
            into, frm = (a, b) if len(self.clusters[a].keys) >= len(self.clusters[b].keys) else (b, a)
            self._merge(into, frm, "fuse", max(iou, contain))
            self.actions[-1].update({"iou": round(iou, 4), "contain": round(contain, 4)})
            n += 1


def _final_supports(objs: list[dict], params: LinkParams):
    """Support of every object by propagation from the floor: (order of becoming stable, support,
    supports, support polygon, height) per object; None for one that is not stable."""
    n = len(objs)
    result: list = [None] * n
    stable: list[int] = []
    changed = True
    while changed:
        changed = False
        for i, o in enumerate(objs):
            if result[i] is not None:
                continue
            pts = o["points"]
            com = o["com"]
            floor = _floor_contacts(pts, params)
            ok, hull = _com_inside(com, floor)
            if ok:
                result[i] = ("floor", ["floor"], hull, 0.0)
                stable.append(i)
                changed = True
                continue
            parts, weights, used = [floor], {}, []
            for j in stable:
                for s in objs[j]["surfaces"]:
                    c = _surface_contacts(pts, s, params)
                    if len(c) >= params.min_contact_points:
                        parts.append(c)
                        weights[j] = weights.get(j, 0) + len(c)
                        used.append((j, s.height, len(c)))
            if not weights:
                continue
            ok, hull = _com_inside(com, np.vstack(parts))
            if ok:
                main = max(weights, key=lambda j: (weights[j], -j))
                h = max((u for u in used if u[0] == main), key=lambda u: u[2])[1]
                sup = (["floor"] if len(floor) else []) + [f"#{j}" for j in sorted(weights)]
                result[i] = (f"#{main}", sup, hull, float(h))
                stable.append(i)
                changed = True
    return result


def link_patches(patches: Sequence[Patch], height: float, params: LinkParams = LinkParams(),
                 progress=None) -> LinkResult:
    """Algorithm 1 with the extensions of the module docstring on the patches of all scans (room
    frame); ``height``: the room frame's ceiling height (for the near-ceiling heuristic).

    Objects are numbered ``object_00`` ... by decreasing size (occupied voxels)."""
    t0 = time.perf_counter()
    L = _Linker(patches, height, params)
    t_prep = time.perf_counter() - t0
    L._propagate()
    initially_stable = len(L.stable)
    links = fusions = 0
    rounds = 0
    while True:
        rounds += 1
        a = L.link()
        b = L.fuse()
        links, fusions = links + a, fusions + b
        if b == 0:
            break
    t_link = time.perf_counter() - t0 - t_prep
    kept = sorted(L.stable, key=lambda c: (-len(L.clusters[c].keys), min(L.clusters[c].members)))
    dropped = sorted(L.patches[i].key for c in L.clusters if c not in L.stable for i in L.clusters[c].members)
    objs = []
    for c in kept:
        C = L.clusters[c]
        mem = sorted(C.members, key=lambda i: L.patches[i].key)
        ps = [L.patches[i] for i in mem]
        pts = np.vstack([p.points for p in ps]).astype(np.float64)
        objs.append({"points": pts, "com": C.com, "members": mem,
                     "surfaces": [s for p in ps for s in p.surfaces]})
    sup = _final_supports(objs, params)
    out = []
    ids = {}
    order = [i for i in range(len(objs)) if sup[i] is not None]
    for k, i in enumerate(order):
        ids[f"#{i}"] = f"object_{k:02d}"
    for i in order:
        o = objs[i]
        ps = [L.patches[m] for m in o["members"]]
        cols = None if any(p.colours is None for p in ps) else np.vstack([p.colours for p in ps])
        main, supports, hull, h = sup[i]
        out.append(LinkedObject(id=ids[f"#{i}"], points=o["points"], normals=np.vstack([p.normals for p in ps]),
                                colours=cols, patches=[p.key for p in ps], support=ids.get(main, main),
                                supports=[ids.get(s, s) for s in supports], support_height=h,
                                centre_of_mass=np.asarray(o["com"], float), support_polygon=hull,
                                surfaces=o["surfaces"]))
    unsupported = [objs[i]["members"] for i in range(len(objs)) if sup[i] is None]
    for mem in unsupported:
        dropped.extend(L.patches[m].key for m in mem)
    metrics = {"patches": len(L.patches), "initially_stable": initially_stable, "links": links, "fusions": fusions,
               "rounds": rounds, "objects": len(out), "dropped_patches": len(dropped),
               "unsupported_after_fusion": len(unsupported), "candidate_pairs": len(L.dist) + links + fusions,
               "stability_evaluations": L.evaluations, "seconds_prepare": round(t_prep, 3),
               "seconds_link": round(t_link, 3), "seconds": round(time.perf_counter() - t0, 3)}
    if progress:
        progress(f"link: {len(L.patches)} patches -> {len(out)} objects ({links} links, {fusions} fusions, "
                 f"{len(dropped)} patches dropped, {metrics['seconds']:.1f} s)")
    return LinkResult(out, sorted(dropped), L.actions, metrics)
