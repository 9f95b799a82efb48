"""Patch linking with physical stability reasoning (thesis 3.3.6, Algorithm 1, Figs. 3.37-3.39).

The patches of all scans (3.3.5), in the room frame after alignment, are grouped into clusters
such that every cluster is physically stable and distant patches stay apart; the stable clusters
are the interior objects (:func:`link_patches`).

**IsStable(cluster)** (:func:`is_stable`): the cluster's centre of mass lies over its support
polygon, up to ``com_tolerance_m``, and it is not a sheet.

- *Centre of mass* (:func:`centre_of_mass`): the mean of the centres of the ``voxel_m`` (2 cm)
  voxels its points occupy, each voxel once even when several scans saw it: the visible surface
  weighted by area.  The thesis averages the points, which weighs a surface near a scanner (dense)
  many times more than a distant one and counts twice what two scans both saw.
- *Support polygon* (:func:`support_polygon`): the 2-D convex hull of
  (a) its points near the floor: z ≤ ``floor_gap_m`` + ``floor_tol_m`` (patch extraction removed
  everything within ``floor_gap_m`` of the floor, so "near" starts there);
  (b) its points resting on a *support surface* of another stable cluster: the upward-facing
  horizontal surfaces patch extraction found (:func:`~.patch_extraction.horizontal_surfaces`:
  desk tops, shelf boards, box lids — a robust "top": not the highest points of the cluster, so a
  box in a bookshelf rests on the board under it).  A point rests on a surface when it lies at
  most ``surface_below_m`` below it and ``surface_margin_m`` inside its outline; only points up to
  ``surface_above_m`` above it are contacts, and only if at least ``min_contact_points`` points,
  and ``min_rise_ratio`` times as many as there are contacts, rise higher (else the "resting"
  points are the surface itself, seen again from another scan: a desk top that one spot saw on
  its own does not rest on the desk top);
  (c) *edge support*, for surfaces that no scan sees from above (a shelf board above the
  scanner): a cluster whose bottom (1st percentile of z) is above ``floor_gap_m`` +
  ``floor_tol_m``, not lower than ``unseen_band_m`` below its scanner, whose centre of mass is
  inside the plan footprint of another stable cluster, and which stands at the height of at least
  ``min_top_points`` *top points* of it (points with nothing of their own cluster within
  ``top_clear_m`` above them in their ``top_cell_m`` column: the upper edge of a board, the top of
  a cabinet) within ``edge_reach_m`` of its own outline — from ``edge_below_m`` below to
  ``edge_above_m`` above its bottom — rests on it with its lowest ``surface_above_m``, if it
  rises above them as in (b); a top point between the scanner and the object and above the scanner
  hides the object's foot, so the bottom seen may lie higher by as much as the sight line over that
  point rises up to the object (at most ``shadow_max_m``: a vase on a wardrobe seen from below);
  (d) when it has contacts of (a)-(c): its points within ``wall_contact_m`` of a wall in plan.
  The floor between an object and the wall it stands against is never seen, and patch extraction
  cut a band along the walls away, so a bed against two walls shows support only along its free
  side; its footprint is taken to reach the wall.
  Fewer than three hull points or no area support nothing.
- ``com_tolerance_m``: the support polygon seen is only part of the real one (the far and the
  occluded bottom edges are missing), so a box seen from one corner, whose centre of mass lies
  near the diagonal of its visible corner triangle, is stable.
- *Sheets* (``min_width_m``): a cluster whose plan footprint is narrower than this is one face of
  something seen on its own (a strip of a wardrobe's front between two scan lines, a leg seen
  edge-on), not a free-standing object: unstable, so it is linked.
- Stability through (b) and (c) needs the cluster below to be stable first: it is a fixed point,
  found by propagation from the floor up.

**Linking** (Algorithm 1): every patch starts as its own cluster; an action links an unstable
cluster u to another cluster c when c ∪ u is stable, at the cost MinDistance(c, u) (the smallest
distance between their points, on the points averaged on the ``voxel_m`` grid, by k-d tree); the
cheapest action is applied, and so on until none is left; unstable clusters are dropped.
Beyond the thesis: with ``held_parts``, each unstable side of an action must lie over the other
one — its centre of mass within ``com_tolerance_m`` of the other's plan footprint — otherwise any
floating piece is absorbed by the nearest large stable object, whose centre of mass hardly moves
(an office chair's seat, whose column was not seen, by the desk beside it rather than by its own
base below it).  A contact at height h counts only for a cluster that does not reach more than
``edge_below_m`` below h (a desk seen from one spot does not hang on the vase that stands on the
same desk seen from another).  Only pairs
closer than ``search_radius_m`` are considered (the thesis lists every pair).  The near-ceiling
heuristic: a patch whose top is within ``ceiling_band_m`` of the ceiling is near-ceiling; an
action involving a near-ceiling cluster with MinDistance above ``max_link_m`` is rejected
(mis-estimated ceiling remnants are not glued onto furniture; unstable, they are dropped).

**Blind support** (``blind_support``): points at the lower edge of their scan's field of view
(:func:`~.patch_extraction.blind_edge`) count as floor contacts: below them that scan saw nothing,
so the object's foot may be there.  Not for a patch that rests on another patch's support surface
(contacts of (b)): a box on a shelf's lower board, seen at the edge of a scanner's view, stands on
the board, not on an unseen floor.

**View splits** (``view_split``, beyond the thesis, :func:`split_by_views`, before linking): a
resting view — a patch of one scan that rests on a support surface of another patch of the same
scan, so patch extraction cut it there, or on the top of a board seen from below, or that stands
by edge support (c) on another patch of its scan — splits the patches of other scans that still hold the
same object joined to its support (a box in a shelf seen where mixed pixels join its bottom edge
to the board): their points inside the box of what the resting view shows above its surface
(grown by ``view_split_grow_m``), with what joins them above that surface inside its outline (the
far side the resting view did not see), become a patch of their own when they cover
``view_split_cover`` of its voxels.
Without it, one joined view makes fusion swallow the box into the shelf.

**Small things** (beyond the thesis, :func:`confirm_small_patches`, before the view splits): the
small patches of patch extraction (a figure on a desk, under the 100-point minimum in every scan)
are kept where other scans saw them too (``small_confirm`` of the points of one within
``small_confirm_m`` of another's, ``small_min_scans`` scans, ``small_min_total`` points in all),
and each such group starts as one cluster; a small patch touches its surface with its points up to
``small_contact_m`` above it (patch extraction cut it ``rest_gap_m`` above the surface).  A cluster
of small patches only is within ``fuse_near_m`` of most things around it (the books beside a
figure): its *view* share counts its voxels within ``small_near_m`` of the other's.

**Fusion** (beyond the thesis): Algorithm 1 never joins two stable clusters, yet one object seen
from several spots usually gives a stable cluster per spot (a desk with its legs from each side),
and linking alone reports each.  Two stable clusters S (the smaller, by voxels) and L are fused,
the pair with the highest score first, when their union is stable and one of these holds:

- *view*: they touch (MinDistance ≤ ``fuse_max_gap_m``) and at least ``fuse_near`` of S's voxels
  lie within ``fuse_near_m`` of L's (S shows surfaces that L shows too);
- *footprint*: they touch and at least ``fuse_footprint`` of either one's voxels lie, in plan,
  inside the other's convex footprint (S is a part inside L's outline, or the reverse);
- *cover*: S (within ``search_radius_m``) is at least ``fuse_cover`` covered from above by L
  (its ``cover_cell_m`` columns, grown by one, have L's points above S's top): a leg or pedestal
  under a desk top whose connection was not seen;
- *same top*: they touch and have support surfaces at the same height (``surface_same_dz_m``)
  whose outlines touch: one desk top seen in two parts;
- *side by side*: they touch, both rest on one third cluster at one height, and no scan saw
  through the space their union spans (at most 1 - ``fuse_hidden`` of it seen free): the front of
  a box on a high board seen from one spot, its side from another.

Two clusters holding patches of one scan that patch extraction cut apart at a yaw seam
(``Patch.apart``: a box on a box of another yaw, which the footprint rule would fuse) are never
fused.  A *gap* vetoes every fusion: along one of the room frame's axes, the union's points show a window
at most ``gap_ratio`` as dense as its flanks (through every height), with ``gap_side`` of each
cluster's points on its own side (two desks back to back whose tops are 2 cm apart: each is stable,
their tops are at one height, and views bridge them).  At the end, what one of two such objects
holds beyond the gap, alongside the other (a strip of the neighbour's top a scan joined to its own
view), is cut from its patch and given to the other.

except when S rests on L (contacts of (b) or (c) on L's patches, and the floor alone does not
hold S; edge contacts alone, at the height of a surface of a third cluster that S rests on too, or
of a third cluster that both rest on at that height (L not held by the floor), are standing beside
L on it, not on L: two views of one box on a counter, or on a cabinet whose top no scan saw): then only a
*view* with at least ``fuse_view`` of S near L fuses (the same books seen
again), so a vase on a desk, which some scan saw joined to the desk top, is not swallowed by the
desk.  Voxel overlap, not distance: distinct objects that touch (a chair at a desk, a box beside a
bed) share only their contact line.  Linking and fusion alternate until neither changes anything.

Speed: per patch, once: the points averaged on the ``voxel_m`` grid (k-d tree, voxel keys,
AABB), the hulls of its floor and wall contacts and of its plan footprint, its top points, its
contacts with every other patch.  MinDistance is computed once per pair whose AABBs are within
``search_radius_m`` and kept as the minimum when clusters merge.  IsStable of a union uses the
cached hulls (the hull of a union is the hull of the hulls' vertices) and the union of voxel keys;
the validity of an action is cached until one of its clusters, or a cluster it could rest on,
changes; the cheapest valid action is found by walking the candidates in order of cost; fusion
statistics are cached per pair of cluster versions.

Parameters (:class:`LinkParams`): ``voxel_m`` = 0.02, ``floor_gap_m`` = 0.03 (must equal
``PatchParams.floor_boundary_m``), ``floor_tol_m`` = 0.05, ``com_tolerance_m`` = 0.10,
``surface_below_m`` = 0.01, ``surface_above_m`` = 0.04, ``surface_margin_m`` = 0.02
(= ``PatchParams.rest_margin_m``), ``wall_contact_m`` = 0.10, ``min_contact_points`` = 3,
``min_rise_ratio`` = 0.5, ``min_width_m`` = 0.03, ``top_cell_m`` = 0.03, ``top_clear_m`` = 0.05,
``edge_below_m`` = 0.03, ``edge_above_m`` = 0.02, ``edge_reach_m`` = 0.15, ``min_top_points`` = 5,
``unseen_band_m`` = 0.2, ``shadow_max_m`` = 0.10, ``edge_support`` = True, ``held_parts`` = True, ``search_radius_m`` = 0.3,
``ceiling_band_m`` = 0.4,
``max_link_m`` = 0.05, ``fuse_max_gap_m`` = 0.03, ``fuse_near_m`` = 0.03, ``fuse_near`` = 0.3,
``fuse_footprint`` = 0.6, ``fuse_view`` = 0.8, ``fuse_cover`` = 0.8, ``cover_cell_m`` = 0.05,
``surface_same_dz_m`` = 0.02, ``gap_ratio`` = 0.2, ``gap_side`` = 0.85, ``fuse`` = True, ``blind_support`` = True, ``fuse_hidden`` = 0.8,
``view_split`` = True, ``view_split_grow_m`` = 0.02, ``view_split_cover`` = 0.5, ``view_split_min_points``
= 50, ``view_split_below`` = 0.1, ``small_confirm_m`` = 0.03, ``small_confirm`` = 0.3, ``small_min_scans`` = 2,
``small_min_total`` = 50, ``small_contact_m`` = 0.07, ``small_near_m`` = 0.01.  :meth:`LinkParams.thesis` is Algorithm 1 as printed.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import numpy as np

from ..geometry import (convex_hull_2d, distance_to_edges, distance_to_polygon, points_in_polygon, polygon_area,
                        polygon_min_width, signed_distance_to_polygon)
from .object_mesh import footprint_rectangle
from .patch_extraction import Patch, PatchParams, Surface, euclidean_clusters, valleys_of_histogram

__all__ = ["LinkParams", "confirm_small_patches", "LinkedObject", "LinkResult", "centre_of_mass", "support_polygon", "is_stable",
           "split_by_views", "link_patches"]

_BIAS = 1 << 20


@dataclasses.dataclass(frozen=True)
class LinkParams:
    """Parameters of 3.3.6 (module docstring)."""

    voxel_m: float = 0.02
    floor_gap_m: float = 0.03
    floor_tol_m: float = 0.05
    com_tolerance_m: float = 0.10
    surface_below_m: float = 0.01
    surface_above_m: float = 0.04
    surface_margin_m: float = 0.02
    wall_contact_m: float = 0.10
    min_contact_points: int = 3
    min_rise_ratio: float = 0.5
    min_width_m: float = 0.03
    top_cell_m: float = 0.03
    top_clear_m: float = 0.05
    edge_below_m: float = 0.03
    edge_above_m: float = 0.02
    edge_reach_m: float = 0.15
    min_top_points: int = 5
    unseen_band_m: float = 0.2
    shadow_max_m: float = 0.10
    gap_ratio: float = 0.2
    gap_side: float = 0.85
    edge_support: bool = True
    held_parts: bool = True
    search_radius_m: float = 0.3
    ceiling_band_m: float = 0.4
    max_link_m: float = 0.05
    fuse_max_gap_m: float = 0.03
    fuse_near_m: float = 0.03
    fuse_near: float = 0.3
    fuse_footprint: float = 0.6
    fuse_view: float = 0.8
    fuse_cover: float = 0.8
    cover_cell_m: float = 0.05
    surface_same_dz_m: float = 0.02
    fuse: bool = True
    blind_support: bool = True
    fuse_hidden: float = 0.8
    view_split: bool = True
    view_split_grow_m: float = 0.02
    view_split_cover: float = 0.5
    view_split_min_points: int = 50
    view_split_below: float = 0.1
    small_confirm_m: float = 0.03
    small_confirm: float = 0.3
    small_min_scans: int = 2
    small_min_total: int = 50
    small_contact_m: float = 0.07
    small_near_m: float = 0.01

    @classmethod
    def thesis(cls, floor_gap_m: float = 0.15) -> "LinkParams":
        """Algorithm 1 as printed (support polygons from the floor and from seen support surfaces
        only, exact centre-of-mass test, no sheets rule, no held parts, no fusion), for
        comparison; ``floor_gap_m``: patch extraction's floor distance (the thesis' 15 cm)."""
        return cls(floor_gap_m=floor_gap_m, com_tolerance_m=0.0, wall_contact_m=-1.0, min_width_m=0.0,
                   edge_support=False, held_parts=False, fuse=False, view_split=False)

    @classmethod
    def for_patches(cls, patch_params, **changes) -> "LinkParams":
        """These parameters with the floor gap and the resting margin of patch extraction's
        ``patch_params`` (:class:`~.patch_extraction.PatchParams`), then ``changes``."""
        gap = patch_params.boundary_m if patch_params.floor_boundary_m is None else patch_params.floor_boundary_m
        return dataclasses.replace(cls(floor_gap_m=float(gap), surface_margin_m=float(patch_params.rest_margin_m)),
                                   **changes)


@dataclasses.dataclass
class LinkedObject:
    """A stable cluster of patches: an interior object (room frame).

    ``support``: ``"floor"`` or the id of the object it rests on (the one under most of its
    contact points, when the floor alone does not hold it); ``supports``: everything whose
    contacts are part of its support polygon; ``support_height``: the height it stands at (0 on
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
    patch_points: list[int] = dataclasses.field(default_factory=list)   # points of each of ``patches``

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


_EMPTY = np.zeros((0, 2))
_CELL_STRIDE = 1 << 32


def _nearest_within(tree, lo, hi, points: np.ndarray, r: float) -> np.ndarray:
    """Distance from each of ``points`` to the nearest point of ``tree`` (whose points lie in the
    box ``lo``..``hi``), inf beyond ``r``; the points farther than ``r`` from that box are not
    looked up (they are inf either way), which spares most of a large cluster's points."""
    near = np.all((points >= np.asarray(lo)[:3] - r) & (points <= np.asarray(hi)[:3] + r), axis=1)
    out = np.full(len(points), np.inf)
    if np.any(near):
        out[near] = tree.query(points[near], k=1, distance_upper_bound=r)[0]
    return out


def _cell_keys(xy: np.ndarray, s: float) -> np.ndarray:
    ij = np.floor(np.asarray(xy, dtype=np.float64) / s).astype(np.int64) + (1 << 30)
    return ij[:, 0] * _CELL_STRIDE + ij[:, 1]


def _hull(xy) -> np.ndarray:
    """Convex hull (CCW) of 2-D points rounded to 5 mm (bounded work; the hull of a union is the
    hull of the parts' hulls, so the rounding is the same however the points are grouped)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return _EMPTY
    g = np.round(xy / 0.005).astype(np.int64)
    lo = g.min(axis=0)
    span = int(g[:, 1].max() - lo[1]) + 1
    key = np.unique((g[:, 0] - lo[0]) * span + (g[:, 1] - lo[1]))   # sorted by column, then row
    g = np.column_stack([key // span + lo[0], key % span + lo[1]])
    if len(g) > 64:
        # every hull vertex is the lowest or highest point of its column: keep only those
        first = np.ones(len(g), dtype=bool)
        first[1:] = g[1:, 0] != g[:-1, 0]
        last = np.ones(len(g), dtype=bool)
        last[:-1] = first[1:]
        g = g[first | last]
    return convex_hull_2d(g * 0.005)


def _min_area_rectangle(hull: np.ndarray, axis_slack: float = 0.1) -> np.ndarray:
    """The rectangle (4 x 2, CCW) of :func:`.object_mesh.footprint_rectangle` around a convex
    polygon: the smallest, or the one along the room frame's axes when that is at most
    ``axis_slack`` bigger.  The plan extent of a top whose corner was not seen."""
    h = np.asarray(hull, dtype=np.float64)
    if len(h) < 3:
        return h
    centre, angle, size = footprint_rectangle(h, axis_slack)
    u = np.array([np.cos(angle), np.sin(angle)]) * size[0] / 2
    v = np.array([-np.sin(angle), np.cos(angle)]) * size[1] / 2
    return np.array([centre - u - v, centre + u - v, centre + u + v, centre - u + v])


def _com_inside(com: np.ndarray, support_xy: np.ndarray, tol: float, footprint=None,
                min_width: float = 0.0) -> tuple[bool, np.ndarray]:
    hull = _hull(support_xy)
    if len(hull) < 3 or polygon_area(hull) <= 1e-8:
        return False, hull
    if footprint is not None and polygon_min_width(footprint) < min_width:
        return False, hull
    return bool(signed_distance_to_polygon(np.asarray(com, float)[None, :2], hull)[0] <= tol), hull


def centre_of_mass(points, voxel_m: float = 0.02) -> np.ndarray:
    """Mean of the centres of the voxels the points occupy (each voxel once: area-weighted)."""
    return _centres(np.unique(_keys(np.asarray(points, dtype=np.float64), voxel_m)), voxel_m).mean(axis=0)


def _floor_contacts(points: np.ndarray, params: LinkParams) -> np.ndarray:
    return points[points[:, 2] <= params.floor_gap_m + params.floor_tol_m, :2]


def _wall_contacts(points: np.ndarray, polygon, params: LinkParams) -> np.ndarray:
    if polygon is None:
        return _EMPTY
    xy = points[:, :2]
    return xy[distance_to_edges(xy, polygon) <= params.wall_contact_m]


def _surface_contacts(points: np.ndarray, s: Surface, params: LinkParams) -> np.ndarray:
    """XY of the points resting on ``s``: in its height band, ``surface_margin_m`` inside its
    outline, and only if at least ``min_contact_points`` points there, and ``min_rise_ratio`` times
    as many as in the band, rise above the band (else these points are mostly the surface itself,
    seen again from another scan)."""
    z = points[:, 2]
    lo, hi = s.polygon.min(axis=0) + params.surface_margin_m, s.polygon.max(axis=0) - params.surface_margin_m
    idx = np.flatnonzero((z >= s.height - params.surface_below_m) & np.all(points[:, :2] > lo, axis=1) &
                         np.all(points[:, :2] < hi, axis=1))
    if len(idx) < params.min_contact_points:
        return _EMPTY
    idx = idx[signed_distance_to_polygon(points[idx, :2], s.polygon) < -params.surface_margin_m]
    above = z[idx] > s.height + params.surface_above_m
    n_above = int(np.count_nonzero(above))
    if n_above < params.min_contact_points or n_above < params.min_rise_ratio * (len(idx) - n_above):
        return _EMPTY
    return points[idx[~above], :2]


def _top_points(points: np.ndarray, params: LinkParams) -> np.ndarray:
    """The points with nothing of their own object within ``top_clear_m`` above them in their
    ``top_cell_m`` column: the top of a desk, the upper edge of a shelf board seen from below."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return pts.reshape(0, 3)
    cell = np.floor(pts[:, :2] / params.top_cell_m).astype(np.int64)
    order = np.lexsort((pts[:, 2], cell[:, 1], cell[:, 0]))
    c, z = cell[order], pts[order, 2]
    same_next = np.zeros(len(order), dtype=bool)
    same_next[:-1] = np.all(c[1:] == c[:-1], axis=1)
    gap = np.full(len(order), np.inf)
    gap[:-1] = np.where(same_next[:-1], z[1:] - z[:-1], np.inf)
    return pts[order[gap > params.top_clear_m]]


def _edge_contacts(points: np.ndarray, com: np.ndarray, tops: np.ndarray, footprint: np.ndarray,
                   params: LinkParams, origin=None) -> tuple[np.ndarray, float]:
    """XY of an object's bottom and its height when it stands at the height of ``tops`` (the top
    points of another object whose plan ``footprint`` holds its centre of mass) within
    ``edge_reach_m`` of its own plan outline — a support surface seen edge-on or from below (a vase
    on a shelf board above the scanner).  Empty when it does not, or when it does not rise above
    that height (the same top seen again).  With the scanner's ``origin`` (one scan's patch), a top
    point between the scanner and the object, above the scanner, hides the object's foot: its
    bottom may then be as high as the sight line over that point reaches at the object."""
    pts = np.asarray(points, dtype=np.float64)
    z0 = float(np.percentile(pts[:, 2], 1))
    if z0 <= params.floor_gap_m + params.floor_tol_m or len(tops) < params.min_top_points or len(footprint) < 3:
        return _EMPTY, z0
    if signed_distance_to_polygon(np.asarray(com, float)[None, :2], footprint)[0] > 0:
        return _EMPTY, z0
    below = np.full(len(tops), params.edge_below_m)
    if origin is not None and len(tops):
        o = np.asarray(origin, dtype=np.float64).reshape(3)
        d_top = np.linalg.norm(tops[:, :2] - o[:2], axis=1)
        d_obj = float(np.linalg.norm(np.asarray(com, float)[:2] - o[:2]))
        rise = (tops[:, 2] - o[2]) * (d_obj - d_top) / np.maximum(d_top, 1e-6)
        below += np.where((tops[:, 2] > o[2]) & (d_top < d_obj), np.clip(rise, 0.0, params.shadow_max_m), 0.0)
    t = tops[(tops[:, 2] >= z0 - below) & (tops[:, 2] <= z0 + params.edge_above_m)]
    if len(t) < params.min_top_points:
        return _EMPTY, z0
    own = _hull(pts[:, :2])
    if len(own) < 3 or np.count_nonzero(signed_distance_to_polygon(t[:, :2], own) <= params.edge_reach_m) \
            < params.min_top_points:
        return _EMPTY, z0
    band = pts[:, 2] <= z0 + params.surface_above_m
    n_band = int(np.count_nonzero(band))
    if len(pts) - n_band < max(params.min_contact_points, params.min_rise_ratio * n_band):
        return _EMPTY, z0
    return pts[band, :2], float(np.median(t[:, 2]))


def support_polygon(points, supports: Sequence = (), frame_polygon=None,
                    params: LinkParams = LinkParams()) -> np.ndarray:
    """The support polygon (CCW hull, (K, 2)) of an object's points (module docstring): its points
    near the floor, those resting on the support surfaces (``.surfaces``) or standing at the top
    points of the objects ``supports`` (anything with ``.points`` and ``.surfaces``, e.g.
    :class:`LinkedObject`) and, when it has either, its points near the walls of
    ``frame_polygon``."""
    pts = np.asarray(points, dtype=np.float64)
    parts = [_floor_contacts(pts, params)]
    com = centre_of_mass(pts, params.voxel_m)
    for o in supports:
        found = False
        for s in o.surfaces:
            c = _surface_contacts(pts, s, params)
            if len(c) >= params.min_contact_points:
                parts.append(c)
                found = True
        if not found:
            rep = _voxel_means(np.asarray(o.points, dtype=np.float64), params.voxel_m)
            c, _ = _edge_contacts(pts, com, _top_points(rep, params), _hull(rep[:, :2]), params)
            if len(c) >= params.min_contact_points:
                parts.append(c)
    if len(parts) > 1 or len(parts[0]) >= params.min_contact_points:
        parts.append(_wall_contacts(pts, frame_polygon, params))
    return _hull(np.vstack(parts))


def is_stable(points, supports: Sequence = (), frame_polygon=None, params: LinkParams = LinkParams()) -> bool:
    """IsStable of Algorithm 1 for one object: not a sheet (plan footprint at least
    ``min_width_m`` wide) and its :func:`centre_of_mass` within ``com_tolerance_m`` of its
    :func:`support_polygon` (floor, walls and the objects ``supports`` it may rest on)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return False
    return _com_inside(centre_of_mass(pts, params.voxel_m), support_polygon(pts, supports, frame_polygon, params),
                       params.com_tolerance_m, _hull(pts[:, :2]), params.min_width_m)[0]


# ------------------------------------------------------------------------------------ linking
@dataclasses.dataclass
class _Cluster:
    id: int
    members: list
    keys: np.ndarray
    com: np.ndarray
    floor_hull: np.ndarray
    n_floor: int
    wall_hull: np.ndarray
    footprint: np.ndarray
    near_ceiling: bool
    version: int = 0


class _Linker:
    def __init__(self, patches: Sequence[Patch], frame_polygon, height: float, params: LinkParams):
        from scipy.spatial import cKDTree
        self.p, self.height, self.patches = params, float(height), list(patches)
        self.polygon = None if frame_polygon is None else np.asarray(frame_polygon, dtype=np.float64)
        n = len(self.patches)
        self.rep, self.trees, self.lo, self.hi = [], [], np.zeros((n, 3)), np.zeros((n, 3))
        self.clusters: dict[int, _Cluster] = {}
        self.owner = np.arange(n)                            # patch -> cluster id
        self._ctree: dict[int, tuple] = {}
        self._extent: dict[int, tuple] = {}
        self._fuse_cache: dict[tuple, tuple[float, float]] = {}
        self._rests_cache: dict[tuple, frozenset] = {}
        self._score_cache: dict[tuple[int, int], tuple] = {}
        self._gap_params = PatchParams(valley_ratio=params.gap_ratio)
        self.gaps: dict[tuple[int, int], tuple[int, float, bool]] = {}   # (S, L) -> (axis, position, S below it)
        views = {}
        for pa in self.patches:
            v = getattr(pa, "view", None)
            if v is not None:
                views.setdefault(id(v), v)
        self.views = [views[k] for k in sorted(views, key=lambda k: min(
            i for i, pa in enumerate(self.patches) if id(getattr(pa, "view", None)) == k))]
        self.zlow = np.zeros(n)
        for i, pa in enumerate(self.patches):
            pts = np.asarray(pa.points, dtype=np.float64)
            self.zlow[i] = float(np.percentile(pts[:, 2], 1))
            rep = _voxel_means(pts, params.voxel_m)
            self.rep.append(rep)
            self.trees.append(cKDTree(rep))
            self.lo[i], self.hi[i] = pts.min(axis=0), pts.max(axis=0)
            keys = np.unique(_keys(pts, params.voxel_m))
            floor = _floor_contacts(pts, params)
            self.clusters[i] = _Cluster(i, [i], keys, _centres(keys, params.voxel_m).mean(axis=0), _hull(floor),
                                        len(floor), _hull(_wall_contacts(rep, self.polygon, params)), _hull(rep[:, :2]),
                                        bool(self.hi[i, 2] >= self.height - params.ceiling_band_m))
        # contacts: patch p rests on a surface of patch q (q != p): (hull, count, surface height)
        self.contacts: list[dict[int, tuple]] = [dict() for _ in range(n)]
        self.rests_on_me: list[set[int]] = [set() for _ in range(n)]
        # a small patch starts where patch extraction cut it from its surface (rest_gap_m above it):
        # its contact band reaches small_contact_m
        small_params = dataclasses.replace(params, surface_above_m=max(params.surface_above_m, params.small_contact_m))
        for q, pq in enumerate(self.patches):
            for s in pq.surfaces:
                slo, shi = s.polygon.min(axis=0), s.polygon.max(axis=0)
                zlo, zhi = s.height - params.surface_below_m, s.height + small_params.surface_above_m
                cand = np.flatnonzero((self.lo[:, 2] <= zhi) & (self.hi[:, 2] >= zlo) &
                                      np.all(self.lo[:, :2] <= shi, axis=1) & np.all(self.hi[:, :2] >= slo, axis=1))
                for p in cand:
                    if p == q:
                        continue
                    pp = self.patches[p]
                    if not pp.small and self.lo[p, 2] > s.height + params.surface_above_m:
                        continue
                    c = _surface_contacts(np.asarray(pp.points, dtype=np.float64), s,
                                          small_params if pp.small else params)
                    if len(c) < params.min_contact_points:
                        continue
                    prev = self.contacts[p].get(q)
                    if prev is None:
                        self.contacts[p][q] = (_hull(c), len(c), s.height, "surface")
                    else:
                        self.contacts[p][q] = (_hull(np.vstack([prev[0], c])), prev[1] + len(c),
                                               s.height if len(c) > prev[1] else prev[2], "surface")
                    self.rests_on_me[q].add(int(p))
        # the lower edge of a scan's view holds what it meets like the floor, unless the patch rests
        # on a surface another patch saw (a box on a shelf board seen at the edge of the view)
        for i, pa in enumerate(self.patches if params.blind_support else ()):
            if getattr(pa, "blind", None) is None or not np.any(pa.blind) or self.contacts[i]:
                continue
            C = self.clusters[i]
            floor = np.vstack([C.floor_hull, np.asarray(pa.points, dtype=np.float64)[np.asarray(pa.blind, dtype=bool), :2]])
            C.floor_hull, C.n_floor = _hull(floor), C.n_floor + int(np.count_nonzero(pa.blind))
        # edge contacts: p stands at the height of q's top points (q's support surface not seen)
        self.tops = [_top_points(r, params) for r in self.rep]
        reach = params.edge_reach_m
        for p in range(n if params.edge_support else 0):
            z0 = self.lo[p, 2]
            origin = self.patches[p].origin
            if z0 <= params.floor_gap_m + params.floor_tol_m or \
                    (origin is not None and z0 < float(origin[2]) - params.unseen_band_m):
                continue
            cand = np.flatnonzero((self.lo[:, 2] <= z0 + params.edge_above_m) &
                                  (self.hi[:, 2] >= z0 - params.edge_below_m) &
                                  np.all(self.lo[:, :2] <= self.hi[p, :2] + reach, axis=1) &
                                  np.all(self.hi[:, :2] >= self.lo[p, :2] - reach, axis=1))
            for q in cand:
                if q == p or q in self.contacts[p]:
                    continue
                c, h = _edge_contacts(np.asarray(self.patches[p].points, dtype=np.float64),
                                      self.clusters[p].com, self.tops[q], self.clusters[q].footprint, params,
                                      origin=origin)
                if len(c) >= params.min_contact_points:
                    self.contacts[p][int(q)] = (_hull(c), len(c), h, "edge")
                    self.rests_on_me[int(q)].add(p)
        # MinDistance of every pair whose boxes are within the search radius
        r = params.search_radius_m
        gap = np.maximum(0.0, np.maximum(self.lo[:, None, :] - self.hi[None, :, :],
                                         self.lo[None, :, :] - self.hi[:, None, :]))
        box_d = np.linalg.norm(gap, axis=2)
        self.dist: dict[tuple[int, int], float] = {}
        for a, b in zip(*np.nonzero(np.triu(box_d <= r, k=1))):
            a, b = int(a), int(b)
            small, big = (a, b) if len(self.rep[a]) <= len(self.rep[b]) else (b, a)
            m = _nearest_within(self.trees[big], self.lo[big], self.hi[big], self.rep[small], r)
            if len(m) and np.isfinite(m.min()):
                self.dist[(a, b)] = float(m.min())
        self.stable: set[int] = set()
        self.valid_cache: dict[tuple, bool] = {}
        self.actions: list[dict] = []
        self.evaluations = 0

    # -- stability
    def _support(self, members, exclude: set[int], floor_hull, n_floor, wall_hull, stable=None):
        """Support points of a cluster of ``members`` (hull vertices) and the supporting clusters.

        A contact at height ``zs`` counts only if the cluster does not reach more than
        ``edge_below_m`` below it: what reaches under a surface does not rest on it (a desk seen
        from one spot does not hang on the vase standing on the same desk seen from another)."""
        stable = self.stable if stable is None else stable
        parts, partners = [floor_hull], {}
        z_low = min(self.zlow[m] for m in members)
        for p in members:
            for q, (h, cnt, zs, _) in self.contacts[p].items():
                o = int(self.owner[q])
                if o in stable and o not in exclude and z_low >= zs - self.p.edge_below_m:
                    parts.append(h)
                    w = partners.get(o, (0, 0.0, 0))
                    partners[o] = (w[0] + cnt, zs if cnt > w[2] else w[1], max(cnt, w[2]))
        if n_floor >= self.p.min_contact_points or len(parts) > 1:
            parts.append(wall_hull)
        return np.vstack(parts), partners

    def _partners_key(self, members, exclude: set[int]) -> tuple:
        out = set()
        for p in members:
            for q in self.contacts[p]:
                o = int(self.owner[q])
                if o in self.stable and o not in exclude:
                    out.add((o, self.clusters[o].version))
        return tuple(sorted(out))

    def _stable(self, com, support, footprint):
        return _com_inside(com, support, self.p.com_tolerance_m, footprint, self.p.min_width_m)

    def _cluster_stable(self, c: _Cluster) -> bool:
        pts, _ = self._support(c.members, {c.id}, c.floor_hull, c.n_floor, c.wall_hull)
        return self._stable(c.com, pts, c.footprint)[0]

    def _union(self, a: _Cluster, b: _Cluster):
        keys = np.union1d(a.keys, b.keys)
        return (keys, _centres(keys, self.p.voxel_m).mean(axis=0), _hull(np.vstack([a.floor_hull, b.floor_hull])),
                a.n_floor + b.n_floor, _hull(np.vstack([a.wall_hull, b.wall_hull])),
                _hull(np.vstack([a.footprint, b.footprint])))

    def _union_stable(self, a: _Cluster, b: _Cluster) -> bool:
        members = a.members + b.members
        exclude = {a.id, b.id}
        key = (a.id, a.version, b.id, b.version, self._partners_key(members, exclude))
        hit = self.valid_cache.get(key)
        if hit is not None:
            return hit
        self.evaluations += 1
        _, com, floor, n_floor, wall, foot = self._union(a, b)
        pts, _ = self._support(members, exclude, floor, n_floor, wall)
        ok, hull = self._stable(com, pts, foot)
        if ok and self.p.held_parts:
            # every unstable part must lie over what it is linked to: its centre of mass over the
            # other one's plan footprint
            for c, other in ((a, b), (b, a)):
                if c.id not in self.stable and (len(other.footprint) < 3 or signed_distance_to_polygon(
                        c.com[None, :2], other.footprint)[0] > self.p.com_tolerance_m):
                    ok = False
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

    def _merge(self, a: int, b: int, kind: str, cost: float, stable: bool = True, **extra):
        """Cluster b into cluster a (a keeps its id; the result is stable, or when not ``stable``
        is tested)."""
        A, B = self.clusters[a], self.clusters.pop(b)
        A.keys, A.com, A.floor_hull, A.n_floor, A.wall_hull, A.footprint = self._union(A, B)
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
                             "patches": [self.patches[i].key for i in B.members], **extra})
        if not stable:
            self.stable.discard(a)
            self._propagate({a})
            if a not in self.stable:
                return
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
                    into, frm = (b, a) if (b in self.stable and a not in self.stable) else (a, b)
                    self._merge(into, frm, "link", d)
                    n += 1
                    done = True
                    break
            if not done:
                return n

    # -- fusion
    def _tree(self, cid: int):
        """(k-d tree, points, plan footprint, cover grid) of a cluster's points, each 2 cm voxel
        once (cached per version).  The cover grid: sorted ``cover_cell_m`` column keys and the
        highest point in each."""
        from scipy.spatial import cKDTree
        c = self.clusters[cid]
        hit = self._ctree.get(cid)
        if hit is None or hit[0] != c.version:
            pts = np.vstack([self.rep[m] for m in c.members])
            if len(c.members) > 1:
                pts = _voxel_means(pts, self.p.voxel_m)        # each voxel once, however many scans saw it
            cells = _cell_keys(pts[:, :2], self.p.cover_cell_m)
            order = np.lexsort((pts[:, 2], cells))
            last = np.ones(len(order), dtype=bool)
            last[:-1] = cells[order][1:] != cells[order][:-1]
            hit = (c.version, cKDTree(pts), pts, _hull(pts[:, :2]), (cells[order][last], pts[order][last, 2]))
            self._ctree[cid] = hit
        return hit[1:]

    def _plan_extent(self, cid: int) -> np.ndarray:
        """The rectangle around a cluster's plan footprint (:func:`_min_area_rectangle`), cached
        per version like :meth:`_tree` (fusion asks for it once per pair and round)."""
        c = self.clusters[cid]
        hit = self._extent.get(cid)
        if hit is None or hit[0] != c.version:
            hit = (c.version, _min_area_rectangle(self._tree(cid)[2]))
            self._extent[cid] = hit
        return hit[1]

    def _rests_on(self, small: _Cluster, big: _Cluster) -> tuple[set[str], bool]:
        """The kinds of contact (``surface``, ``edge``) by which ``small`` rests on ``big``, when the
        floor alone does not hold it (else the empty set: two views of a bookshelf whose books rest
        on each other's boards do not rest on each other); and whether that answer depends on the
        two clusters alone (not on which third clusters are stable now)."""
        ck = (small.id, small.version, big.id, big.version)
        kinds = self._rests_cache.get(ck)
        if kinds is None:
            bigm = set(big.members)
            kinds = self._rests_cache[ck] = frozenset(
                self.contacts[p][q][3] for p in small.members for q in self.contacts[p] if q in bigm)
        if not kinds or self._floor_holds(small):
            return set(), True
        if kinds != {"edge"}:
            return set(kinds), True
        # standing beside it on one surface (the bottom edge of a view of the same box is a "top"
        # at the counter's height), not on it: both rest on a third cluster there
        bigm = set(big.members)
        h_big = [self.contacts[p][q][2] for p in small.members for q in self.contacts[p] if q in bigm]
        h_other = [self.contacts[p][q][2] for p in small.members for q in self.contacts[p]
                   if q not in bigm and self.contacts[p][q][3] == "surface"]
        tol = self.p.edge_below_m + self.p.edge_above_m

        def beside(heights):
            return bool(heights) and all(min(abs(h - o) for o in heights) <= tol for h in h_big)
        if beside(h_other):                 # more heights only make it more so: settled
            return set(), True
        # or on the edge of a board no scan saw from above, which big stands on too: that depends
        # on which clusters are stable now
        return (set() if beside(h_other + self._common_rest(small, big, off_floor=True)) else {"edge"}), False

    def _fuse_stats(self, S: _Cluster, L: _Cluster, touching: bool) -> tuple[float, float, float]:
        """(near, footprint, cover) of the smaller S against L (module docstring), cached; near and
        footprint only for touching clusters."""
        ck = (S.id, S.version, L.id, L.version)
        hit = self._fuse_cache.get(ck)
        if hit is None:
            _, spts, sfoot, _ = self._tree(S.id)
            ltree, lpts, lfoot, (lkeys, ltop) = self._tree(L.id)
            near = foot = 0.0
            if touching:
                # a small thing is within fuse_near_m of all that stands around it: it is another
                # view of L only where L's voxels are its own (small_near_m)
                small = all(self.patches[m].small for m in S.members)
                r = self.p.small_near_m if small else self.p.fuse_near_m
                dd = _nearest_within(ltree, lpts.min(axis=0), lpts.max(axis=0), spts, r)
                near = float(np.mean(np.isfinite(dd)))
                foot = max(float(np.mean(points_in_polygon(spts[:, :2], lfoot))) if len(lfoot) >= 3 else 0.0,
                           float(np.mean(points_in_polygon(lpts[:, :2], sfoot))) if len(sfoot) >= 3 else 0.0)
            cover = 0.0
            top = float(spts[:, 2].max())
            if top < float(ltop.max()):
                cs = self.p.cover_cell_m
                sk = np.unique(_cell_keys(spts[:, :2], cs))
                best = np.full(len(sk), -np.inf)
                for dx in (-1, 0, 1):
                    for dy in (-1, 0, 1):
                        q = sk + dx * _CELL_STRIDE + dy
                        i = np.clip(np.searchsorted(lkeys, q), 0, len(lkeys) - 1)
                        best = np.maximum(best, np.where(lkeys[i] == q, ltop[i], -np.inf))
                cover = float(np.mean(best > top))
            hit = (near, foot, cover)
            self._fuse_cache[ck] = hit
        return hit

    def _hidden_under(self, S: _Cluster, L: _Cluster) -> float:
        """How much of S stands hidden under L: 0 unless S lies (``fuse_footprint`` of its voxels)
        inside L's plan extent (the smallest rectangle around its footprint: a desk top whose
        corner no scan saw still covers the leg there), below L's top; then the fraction of S's ``cover_cell_m`` columns
        whose space from S's top up to L's top (in the column and its neighbours, else L's typical
        top) no scan saw through (fewer than two samples, every ``voxel_m``, seen free by any scan:
        :meth:`~.patch_extraction.ScanView.free`).  A leg whose connection to the desk top above
        it was hidden from every scan scores 1, a box under a table whose top some scan saw over
        scores low.  0 without scan views."""
        if not self.views:
            return 0.0
        ck = ("hidden", S.id, S.version, L.id, L.version)
        hit = self._fuse_cache.get(ck)
        if hit is not None:
            return hit
        p = self.p
        _, spts, _, (skeys, stop) = self._tree(S.id)
        _, lpts, lfoot, (lkeys, ltop) = self._tree(L.id)
        out = 0.0
        if len(lfoot) >= 3 and float(stop.max()) < float(np.percentile(ltop, 90)) and \
                float(np.mean(points_in_polygon(spts[:, :2], self._plan_extent(L.id)))) >= p.fuse_footprint:
            typical = float(np.percentile(ltop, 90))
            best = np.full(len(skeys), -np.inf)
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    q = skeys + dx * _CELL_STRIDE + dy
                    i = np.clip(np.searchsorted(lkeys, q), 0, len(lkeys) - 1)
                    best = np.maximum(best, np.where(lkeys[i] == q, ltop[i], -np.inf))
            target = np.where(best > stop, best, typical)
            # the xy of S's highest point in each column
            cells = _cell_keys(spts[:, :2], p.cover_cell_m)
            order = np.lexsort((spts[:, 2], cells))
            last = np.ones(len(order), dtype=bool)
            last[:-1] = cells[order][1:] != cells[order][:-1]
            xy = spts[order][last, :2]
            samples, owner = [], []
            for k in range(len(skeys)):
                zs = np.arange(stop[k] + p.fuse_max_gap_m, target[k] - p.fuse_max_gap_m, p.voxel_m)
                if len(zs):
                    samples.append(np.column_stack([np.repeat(xy[k:k + 1], len(zs), axis=0), zs]))
                    owner.append(np.full(len(zs), k))
            if samples:
                smp, own = np.vstack(samples), np.concatenate(owner)
                free = np.zeros(len(smp), dtype=bool)
                for v in self.views:
                    free |= v.free(smp, p.fuse_max_gap_m)
                seen = np.bincount(own[free], minlength=len(skeys))
                out = float(np.mean(seen < 2))
            else:
                out = 1.0                                      # S reaches L's top: nothing between
        self._fuse_cache[ck] = out
        return out

    def _same_top(self, S: _Cluster, L: _Cluster) -> bool:
        """Whether S and L have support surfaces at the same height (within ``surface_same_dz_m``)
        that touch in plan: one top seen in two parts (the two ends of a desk top seen from
        different spots)."""
        ck = ("top", S.id, S.version, L.id, L.version)
        if ck in self._fuse_cache:
            return self._fuse_cache[ck]
        self._fuse_cache[ck] = False
        ss = [x for m in S.members for x in self.patches[m].surfaces]
        ls = [x for m in L.members for x in self.patches[m].surfaces]
        for a in ss:
            for b in ls:
                if abs(a.height - b.height) > self.p.surface_same_dz_m:
                    continue
                g = self.p.fuse_max_gap_m
                if np.any(a.polygon.min(axis=0) > b.polygon.max(axis=0) + g) or \
                        np.any(b.polygon.min(axis=0) > a.polygon.max(axis=0) + g):
                    continue
                gap = min(float(np.min(distance_to_polygon(a.polygon, b.polygon))),
                          float(np.min(distance_to_polygon(b.polygon, a.polygon))))
                if gap <= g:
                    self._fuse_cache[ck] = True
                    return True
        return False

    def _rest_heights(self, C: _Cluster, other: _Cluster) -> dict[int, list[float]]:
        """The heights at which C rests on each stable cluster but itself and ``other``."""
        out: dict[int, list[float]] = {}
        for m in C.members:
            for q, (_, _, zs, _) in self.contacts[m].items():
                o = int(self.owner[q])
                if o in self.stable and o not in (C.id, other.id):
                    out.setdefault(o, []).append(zs)
        return out

    def _floor_holds(self, C: _Cluster) -> bool:
        """Whether C is stable on the floor (and walls) alone (cached: it depends on C alone)."""
        ck = ("floor", C.id, C.version)
        hit = self._fuse_cache.get(ck)
        if hit is None:
            pts, _ = self._support(C.members, {C.id}, C.floor_hull, C.n_floor, C.wall_hull, stable=set())
            hit = self._fuse_cache[ck] = bool(self._stable(C.com, pts, C.footprint)[0])
        return hit

    def _common_rest(self, S: _Cluster, L: _Cluster, off_floor: bool = False) -> list[float]:
        """The heights at which S rests on a third stable cluster that L rests on at the same
        height (within ``edge_below_m`` + ``edge_above_m``); none when ``off_floor`` and the floor
        holds L (a bookshelf touching another view of itself at a board does not stand on it)."""
        if off_floor and self._floor_holds(L):
            return []
        hs, hl = self._rest_heights(S, L), self._rest_heights(L, S)
        tol = self.p.edge_below_m + self.p.edge_above_m
        return [a for o in hs if o in hl for a in hs[o] if min(abs(a - b) for b in hl[o]) <= tol]

    def _side_by_side(self, S: _Cluster, L: _Cluster) -> bool:
        """Whether S and L are two views of one object standing on a third cluster (its front seen
        from one spot, its side from another): both rest on the same stable cluster at one height
        (within ``edge_below_m`` + ``edge_above_m``), and no scan saw through the space their
        union's plan hull spans between the higher of their bottoms and the lower of their tops
        (at most 1 - ``fuse_hidden`` of samples every 2 ``voxel_m`` seen free).  Needs scan views."""
        if not self.views:
            return False
        ck = ("side", S.id, S.version, L.id, L.version)
        hit = self._fuse_cache.get(ck)
        if hit is not None:
            return hit
        p = self.p

        out = bool(self._common_rest(S, L))
        if out:
            lo = np.maximum(self.lo[S.members].min(axis=0), self.lo[L.members].min(axis=0))
            hi = np.minimum(self.hi[S.members].max(axis=0), self.hi[L.members].max(axis=0))
            hull = _hull(np.vstack([S.footprint, L.footprint]))
            step = 2.0 * p.voxel_m
            zs = np.arange(lo[2] + p.fuse_max_gap_m, hi[2] - p.fuse_max_gap_m, step)
            hlo, hhi = hull.min(axis=0), hull.max(axis=0)
            gx, gy = np.meshgrid(np.arange(hlo[0], hhi[0], step) + step / 2, np.arange(hlo[1], hhi[1], step) + step / 2)
            xy = np.column_stack([gx.ravel(), gy.ravel()])
            xy = xy[points_in_polygon(xy, hull)] if len(hull) >= 3 else xy[:0]
            if len(zs) and len(xy):
                smp = np.column_stack([np.repeat(xy, len(zs), axis=0), np.tile(zs, len(xy))])
                free = np.zeros(len(smp), dtype=bool)
                for v in self.views:
                    free |= v.free(smp, p.fuse_max_gap_m)
                out = float(np.mean(free)) <= 1.0 - p.fuse_hidden
        self._fuse_cache[ck] = out
        return out

    def _histogram(self, C: _Cluster, axis: int) -> tuple[np.ndarray, int]:
        """The cluster's points counted per ``valley_bin_m`` along ``axis``: (counts, first bin),
        summed from its patches' (cached per patch and per cluster version)."""
        ck = ("hist", C.id, C.version, axis)
        hit = self._fuse_cache.get(ck)
        if hit is not None:
            return hit
        b = self._gap_params.valley_bin_m
        parts = []
        for m in C.members:
            key = ("phist", m, axis)
            ph = self._fuse_cache.get(key)
            if ph is None:
                k = np.floor(np.asarray(self.patches[m].points[:, axis], dtype=np.float64) / b).astype(np.int64)
                ph = (np.bincount(k - int(k.min())).astype(np.float64), int(k.min()))
                self._fuse_cache[key] = ph
            parts.append(ph)
        out = _add_histograms(parts)
        self._fuse_cache[ck] = out
        return out

    def _seen_apart(self, S: _Cluster, L: _Cluster) -> bool:
        """Whether a scan cut a patch of S from a patch of L at a yaw seam (``Patch.apart``): a box
        on a box of another yaw, which every footprint rule would fuse."""
        ks, kl = {self.patches[q].key for q in S.members}, {self.patches[q].key for q in L.members}
        return any(self.patches[p].apart & kl for p in S.members) or \
            any(self.patches[q].apart & ks for q in L.members)

    def _gap_between(self, S: _Cluster, L: _Cluster) -> bool:
        """Whether a gap in plan separates S and L (two desks back to back, their tops 2 cm apart):
        along one of the room frame's axes, a window of the union's points whose density is at most
        ``gap_ratio`` of its flanks' (:func:`~.patch_extraction.valleys`, every height at once)
        with at least ``gap_side`` of S's points on one side and of L's on the other.  Such a gap
        vetoes every fusion: one object seen in parts has no gap where its parts meet."""
        if self.p.gap_ratio <= 0:
            return False
        ck = ("gap", S.id, S.version, L.id, L.version)
        hit = self._fuse_cache.get(ck)
        if hit is not None:
            return hit
        out = False
        for axis in (0, 1):
            (hs, ks), (hl, kl) = self._histogram(S, axis), self._histogram(L, axis)
            h, k0 = _add_histograms([(hs, ks), (hl, kl)])
            b = self._gap_params.valley_bin_m
            cs, cl = (ks + _median_bin(hs)) * b, (kl + _median_bin(hl)) * b
            for _, x in valleys_of_histogram(h, k0, self._gap_params):
                if not min(cs, cl) < x < max(cs, cl):
                    continue
                cut = int(round(x / b))                   # the first bin above the gap's middle
                s_below = float(hs[:max(0, cut - ks)].sum()) / float(hs.sum())
                l_below = float(hl[:max(0, cut - kl)].sum()) / float(hl.sum())
                s_side, l_side = (s_below, 1.0 - l_below) if cs < x else (1.0 - s_below, l_below)
                if s_side >= self.p.gap_side and l_side >= self.p.gap_side:
                    out = True
                    self.gaps[(S.id, L.id)] = (axis, float(x), cs < x)
                    break
            if out:
                break
        self._fuse_cache[ck] = out
        return out

    def cut_at_gaps(self, kept) -> int:
        """Move what each of two objects kept apart by a gap holds beyond it (a strip of the
        neighbour's top that one scan's patch joined to its own) to the other: the patch is split at
        the gap.  Returns the number of patches split."""
        n = 0
        for (a, b), (axis, x, a_below) in sorted(self.gaps.items()):
            if a not in kept or b not in kept:
                continue
            for mine, other, below in ((a, b, a_below), (b, a, not a_below)):
                olo = self.lo[self.clusters[other].members].min(axis=0)
                ohi = self.hi[self.clusters[other].members].max(axis=0)
                for m in list(self.clusters[mine].members):
                    P = self.patches[m]
                    pts = np.asarray(P.points, dtype=np.float64)
                    across = 1 - axis                         # beyond the gap, alongside the other object
                    far = ((pts[:, axis] < x) != below) & (pts[:, across] >= olo[across]) & \
                        (pts[:, across] <= ohi[across])
                    if not np.any(far) or np.all(far):
                        continue
                    index = 1 + max(q.index for q in self.patches if q.scan == P.scan)
                    self.patches[m], part = _split_patch(P, far, index)
                    self.patches.append(part)
                    self.clusters[other].members.append(len(self.patches) - 1)
                    n += 1
        return n

    def fuse(self) -> int:
        """Merge stable clusters where one is a view or a part of the other (module docstring);
        returns the number of fusions."""
        n = 0
        while True:
            best = None
            for (a, b), d in self._fuse_candidates():
                if a not in self.stable or b not in self.stable:
                    continue
                found = self._fuse_score(a, b, d)
                if found is None or (best is not None and found[0] <= best[0]):
                    continue
                score, l_id, s_id, near, foot, cover, hidden_only = found
                S, L = self.clusters[s_id], self.clusters[l_id]
                if not self._union_stable(self.clusters[a], self.clusters[b]):
                    continue
                if not hidden_only and (self._seen_apart(S, L) or self._gap_between(S, L)):
                    continue
                best = (score, l_id, s_id, near, foot, cover)
            if best is None:
                return n
            _, into, frm, near, foot, cover = best
            self._merge(into, frm, "fuse", 0.0, near=round(near, 4), footprint=round(foot, 4), cover=round(cover, 4))
            n += 1

    def _fuse_score(self, a: int, b: int, d: float):
        """Whether the stable clusters a and b, MinDistance d apart, may fuse by the rules of the
        module docstring before the vetoes: None, or (score >= 1, L's id, S's id, near, footprint,
        cover, whether only the hidden-under rule applies).  Kept per pair while both clusters and d
        stay as they are and the answer does not depend on the third clusters (the fusion loop
        asks for every pair again after each merge)."""
        A, B = self.clusters[a], self.clusters[b]
        state = (A.version, B.version, d)
        hit = self._score_cache.get((a, b))
        if hit is not None and hit[0] == state:
            return hit[1]
        p = self.p
        S, L = (A, B) if (len(A.keys), -A.id) <= (len(B.keys), -B.id) else (B, A)
        rests, steady = self._rests_on(S, L)
        touching = d <= p.fuse_max_gap_m
        out = None
        if d > p.search_radius_m:                   # only a part hidden under the other
            if not rests and p.fuse_hidden <= 1.0:
                score = self._hidden_under(S, L) / p.fuse_hidden
                if score >= 1.0:
                    out = (score, L.id, S.id, 0.0, 0.0, 0.0, True)
        elif touching or not rests:
            near, foot, cover = self._fuse_stats(S, L, touching)
            if not (rests and near < p.fuse_view):  # resting on L, S must be a view of L's surfaces
                score = max(near / p.fuse_near if touching else 0.0,
                            foot / p.fuse_footprint if touching else 0.0,
                            cover / p.fuse_cover if not rests else 0.0)
                if score < 1.0 and touching and not rests and (self._same_top(S, L) or self._side_by_side(S, L)):
                    score = 1.0
                if score < 1.0 and not rests and p.fuse_hidden <= 1.0:
                    score = max(score, self._hidden_under(S, L) / p.fuse_hidden)
                if score >= 1.0:
                    out = (score, L.id, S.id, near, foot, cover, False)
        if steady:
            self._score_cache[(a, b)] = (state, out)
        return out

    def _fuse_candidates(self):
        """The pairs of stable clusters that fusion looks at, with their MinDistance: those within
        ``search_radius_m``, and (at infinite distance) those that overlap in plan with one below
        the other's top (a leg under a desk top, its upper part unseen)."""
        out = dict(self.dist)
        if self.views and self.p.fuse_hidden <= 1.0:
            ids = sorted(c for c in self.stable if c in self.clusters)
            if len(ids) > 1:
                lo = np.array([self.lo[self.clusters[c].members].min(axis=0) for c in ids])
                hi = np.array([self.hi[self.clusters[c].members].max(axis=0) for c in ids])
                ov = np.all((lo[:, None, :2] <= hi[None, :, :2]) & (hi[:, None, :2] >= lo[None, :, :2]), axis=2)
                for i, j in zip(*np.nonzero(np.triu(ov, k=1))):
                    k = (ids[i], ids[j])
                    if k not in out:
                        out[k] = np.inf
        return sorted(out.items())

    # -- result
    def final_supports(self) -> dict[int, tuple]:
        """Per stable cluster, by propagation from the floor up over the final clusters only:
        (support cluster id or None for the floor, supporting ids, support polygon, height)."""
        done: dict[int, tuple] = {}
        order = sorted(self.stable)
        changed = True
        while changed:
            changed = False
            for cid in order:
                if cid in done:
                    continue
                c = self.clusters[cid]
                floor_only, _ = self._support(c.members, {cid}, c.floor_hull, c.n_floor, c.wall_hull, stable=set())
                ok, hull = self._stable(c.com, floor_only, c.footprint)
                if ok:
                    done[cid] = (None, [], hull, 0.0)
                    changed = True
                    continue
                pts, partners = self._support(c.members, {cid}, c.floor_hull, c.n_floor, c.wall_hull,
                                              stable=set(done))
                if not partners:
                    continue
                ok, hull = self._stable(c.com, pts, c.footprint)
                if ok:
                    main = max(partners, key=lambda o: (partners[o][0], -o))
                    done[cid] = (main, sorted(partners), hull, float(partners[main][1]))
                    changed = True
        return done


def split_by_views(patches: Sequence[Patch], params: LinkParams = LinkParams()) -> list[Patch]:
    """Spread the resting cuts of one scan to the others (beyond the thesis; module docstring).

    A *resting view* Q is a patch that rests on a support surface of another patch of its own
    scan (contacts as in (b), its lowest points at the surface and at most ``view_split_below`` of
    them lower: a few of the box below that mixed pixels joined to it): patch extraction cut it
    from what it stands on there.  Another
    scan's patch P that holds the same object still joined to its support (mixed pixels at the
    edge where a box meets a shelf board, the board's strip beside the box unseen) is split: its
    points inside the bounding box of Q's points higher than ``view_split_grow_m`` above that
    surface, grown by ``view_split_grow_m`` in plan and at the top, and what joins them above that
    height inside the surface's outline (:func:`_grow_on_surface`: the far side Q did not see),
    become a patch of their own when they cover at least ``view_split_cover`` of
    Q's voxels (within ``fuse_near_m``) and both parts keep ``view_split_min_points`` points.  The
    new part is numbered after the scan's last patch; the surfaces go with the part holding their
    centre.  Returns the patches (the input when nothing splits)."""
    from scipy.spatial import cKDTree
    out = list(patches)
    if not params.view_split or len(out) < 2:
        return out
    by_scan: dict[str, list[Patch]] = {}
    for pa in out:
        by_scan.setdefault(pa.scan, []).append(pa)
    resting = []
    for Q in out:
        qp = np.asarray(Q.points, dtype=np.float64)
        qlo, qhi = qp.min(axis=0), qp.max(axis=0)
        for R in by_scan[Q.scan]:
            if R is Q:
                continue
            held = [s for s in R.surfaces + R.unseen_tops
                    if np.mean(qp[:, 2] < s.height - params.surface_below_m) <= params.view_split_below
                    and np.percentile(qp[:, 2], 1) <= s.height + params.surface_above_m
                    and np.all(s.polygon.min(axis=0) <= qhi[:2]) and np.all(s.polygon.max(axis=0) >= qlo[:2])
                    and len(_surface_contacts(qp, s, params)) >= params.min_contact_points]
            if held:
                resting.append((Q, max(held, key=lambda s: s.height)))
                break
        else:
            edge = _edge_resting(Q, [R for R in by_scan[Q.scan] if R is not Q], params)
            if edge is not None:
                resting.append((Q, edge))
    next_index = {scan: max(pa.index for pa in ps) + 1 for scan, ps in by_scan.items()}
    g = params.view_split_grow_m
    for Q, surface in resting:
        height = surface.height
        qp = np.asarray(Q.points, dtype=np.float64)
        qp = qp[qp[:, 2] > height + g]                  # what rises above the surface it rests on
        if len(qp) < params.view_split_min_points:
            continue
        lo, hi = qp.min(axis=0) - g, qp.max(axis=0) + g
        lo[2] = height + g
        qvox = _voxel_means(qp, params.voxel_m)
        for i in range(len(out)):
            P = out[i]
            if P.scan == Q.scan:
                continue
            pp = np.asarray(P.points, dtype=np.float64)
            if np.any(pp.min(axis=0) > hi) or np.any(pp.max(axis=0) < lo):
                continue
            inside = np.all((pp >= lo) & (pp <= hi), axis=1)
            n_in = int(np.count_nonzero(inside))
            if n_in < params.view_split_min_points or len(pp) - n_in < params.view_split_min_points:
                continue
            d, _ = cKDTree(pp[inside]).query(qvox, k=1, distance_upper_bound=params.fuse_near_m)
            if np.mean(np.isfinite(d)) < params.view_split_cover:
                continue
            if surface.n_points:                         # a surface seen: take what joins the view above it
                inside = _grow_on_surface(pp, inside, surface, height + g, params)
            if len(pp) - int(np.count_nonzero(inside)) < params.view_split_min_points:
                continue
            if _holds_a_board(pp[inside], P.unseen_tops, height, params):
                continue
            out[i], part = _split_patch(P, inside, next_index[P.scan])
            next_index[P.scan] += 1
            out.append(part)
    return out


def _add_histograms(parts) -> tuple[np.ndarray, int]:
    """The sum of histograms ``(counts, first bin)`` over a common range: (counts, first bin)."""
    k0 = min(k for _, k in parts)
    h = np.zeros(max(k + len(c) for c, k in parts) - k0)
    for c, k in parts:
        h[k - k0:k - k0 + len(c)] += c
    return h, k0


def _median_bin(h: np.ndarray) -> float:
    """The (fractional) bin index of the median of a histogram."""
    c = np.cumsum(h)
    return float(np.searchsorted(c, c[-1] / 2.0)) + 0.5


def _edge_resting(Q: Patch, others: Sequence[Patch], params: LinkParams) -> Surface | None:
    """The top ``Q`` stands at by edge support (c) on another patch of its own scan, as a
    :class:`Surface` with no points (its height, the supporter's plan footprint), or None."""
    if not params.edge_support:
        return None
    qp = np.asarray(Q.points, dtype=np.float64)
    z0 = float(np.percentile(qp[:, 2], 1))
    if z0 <= params.floor_gap_m + params.floor_tol_m or \
            (Q.origin is not None and z0 < float(Q.origin[2]) - params.unseen_band_m):
        return None
    qlo, qhi = qp.min(axis=0), qp.max(axis=0)
    com = centre_of_mass(qp, params.voxel_m)
    reach = params.edge_reach_m
    for R in others:
        rp = np.asarray(R.points, dtype=np.float64)
        rlo, rhi = rp.min(axis=0), rp.max(axis=0)
        if rlo[2] > z0 + params.edge_above_m or rhi[2] < z0 - params.edge_below_m - params.shadow_max_m or \
                np.any(rlo[:2] > qhi[:2] + reach) or np.any(rhi[:2] < qlo[:2] - reach):
            continue
        rep = _voxel_means(rp, params.voxel_m)
        foot = _hull(rep[:, :2])
        c, h = _edge_contacts(qp, com, _top_points(rep, params), foot, params, origin=Q.origin)
        if len(c) >= params.min_contact_points:
            return Surface(height=float(h), polygon=foot, area_m2=0.0, n_points=0)
    return None


def _holds_a_board(points: np.ndarray, boards: Sequence[Surface], above: float, params: LinkParams) -> bool:
    """Whether ``points`` hold a board seen from below higher than ``above``: at least a third of
    its outline's ``voxel_m`` cells at its height.  What would be split off would then be the
    shelf's next board with the books under it, its own structure, not something standing on it."""
    cell = params.voxel_m
    for b in boards:
        if b.height <= above + 2 * params.surface_above_m:
            continue
        band = points[(points[:, 2] >= b.height - 0.03) & (points[:, 2] <= b.height + 0.01)]
        if len(band) == 0:
            continue
        band = band[points_in_polygon(band[:, :2], b.polygon)]
        cells = len(np.unique(np.floor(band[:, :2] / cell).astype(np.int64), axis=0)) if len(band) else 0
        if cells * cell * cell >= b.area_m2 / 3.0:
            return True
    return False


def _grow_on_surface(points: np.ndarray, seed: np.ndarray, surface: Surface, z0: float,
                     params: LinkParams) -> np.ndarray:
    """``seed`` and what joins it (``voxel_m``) among the points above ``z0`` and
    ``surface_margin_m`` inside the surface's outline: the rest of the object that the resting view
    did not see (its far side), not the supporter's parts that rise at the outline's edge."""
    cand = np.flatnonzero(points[:, 2] > z0)
    if len(cand) == 0:
        return seed
    cand = cand[signed_distance_to_polygon(points[cand, :2], surface.polygon) < -params.surface_margin_m]
    cand = np.union1d(cand, np.flatnonzero(seed))
    lab = euclidean_clusters(points[cand], params.voxel_m, 1)
    keep = np.isin(lab, np.unique(lab[seed[cand]]))
    out = seed.copy()
    out[cand[keep]] = True
    return out


def _split_patch(P: Patch, inside: np.ndarray, index: int) -> tuple[Patch, Patch]:
    """(the rest of P, its ``inside`` points as patch ``index``), per-point arrays split alike."""
    def take(a, m):
        return None if a is None else np.asarray(a)[m]
    lo, hi = P.points[inside].min(axis=0), P.points[inside].max(axis=0)
    mine = [s for s in P.surfaces if lo[2] <= s.height <= hi[2] and
            np.all(lo[:2] <= s.polygon.mean(axis=0)) and np.all(s.polygon.mean(axis=0) <= hi[:2])]
    rest = dataclasses.replace(P, points=P.points[~inside], normals=P.normals[~inside], apart=set(P.apart),
                               colours=take(P.colours, ~inside), blind=take(P.blind, ~inside),
                               surfaces=[s for s in P.surfaces if all(s is not m for m in mine)])
    part = dataclasses.replace(P, index=index, points=P.points[inside], normals=P.normals[inside],
                               colours=take(P.colours, inside), blind=take(P.blind, inside), surfaces=mine,
                               unseen_tops=[], apart=set(P.apart))
    return rest, part


def confirm_small_patches(patches: Sequence[Patch], params: LinkParams = LinkParams()
                          ) -> tuple[list[Patch], list[list[tuple[str, int]]], list[tuple[str, int]]]:
    """Keep the small patches (``Patch.small``: a figure on a desk, under the per-scan 100-point
    minimum in every scan) that other scans saw too: small patches of different scans are joined
    when ``small_confirm`` of either one's points lie within ``small_confirm_m`` of the other's;
    a group is kept when it spans ``small_min_scans`` scans and holds ``small_min_total`` points
    (noise, and the veil behind a thing, does not come back from another spot at the same place).
    Returns (the patches kept, the groups kept as lists of keys, the keys of the small patches
    dropped)."""
    from scipy.spatial import cKDTree
    small = [k for k, p in enumerate(patches) if p.small]
    if not small:
        return list(patches), [], []
    trees = {k: cKDTree(patches[k].points) for k in small}
    lo = {k: patches[k].points.min(axis=0) for k in small}
    hi = {k: patches[k].points.max(axis=0) for k in small}
    parent = {k: k for k in small}

    def root(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k
    r = float(params.small_confirm_m)
    for i, a in enumerate(small):
        for b in small[i + 1:]:
            if patches[a].scan == patches[b].scan or np.any(lo[a] > hi[b] + r) or np.any(lo[b] > hi[a] + r):
                continue
            near_a = np.mean(trees[b].query(patches[a].points, k=1, distance_upper_bound=r)[0] <= r)
            near_b = np.mean(trees[a].query(patches[b].points, k=1, distance_upper_bound=r)[0] <= r)
            if max(near_a, near_b) >= params.small_confirm:
                parent[root(a)] = root(b)
    groups: dict[int, list[int]] = {}
    for k in small:
        groups.setdefault(root(k), []).append(k)
    keep, kept_groups = set(), []
    for g in groups.values():
        if len({patches[k].scan for k in g}) >= params.small_min_scans and \
                sum(len(patches[k].points) for k in g) >= params.small_min_total:
            keep.update(g)
            kept_groups.append(sorted(patches[k].key for k in g))
    kept = [p for k, p in enumerate(patches) if not p.small or k in keep]
    return kept, sorted(kept_groups), sorted(patches[k].key for k in small if k not in keep)


def link_patches(patches: Sequence[Patch], frame_polygon, height: float, params: LinkParams = LinkParams(),
                 progress=None) -> LinkResult:
    """Algorithm 1 with the extensions of the module docstring on the patches of all scans (room
    frame); ``frame_polygon`` (K, 2) and ``height``: the room frame (walls for the wall contacts,
    ceiling for the near-ceiling heuristic; ``frame_polygon`` None: no wall contacts).

    Objects are numbered ``object_00`` ... by decreasing size (occupied voxels)."""
    t0 = time.perf_counter()
    patches, small_groups, small_dropped = confirm_small_patches(patches, params)
    n_in = len(patches)
    patches = split_by_views(patches, params)
    L = _Linker(patches, frame_polygon, height, params)
    index = {p.key: i for i, p in enumerate(L.patches)}
    for g in small_groups:                  # one small thing's views from several spots: one cluster
        first = [index[k] for k in g if k in index]
        for m in first[1:]:
            a, b = int(L.owner[first[0]]), int(L.owner[m])
            if a != b:
                L._merge(a, b, "small", 0.0, stable=False)
    t_prep = time.perf_counter() - t0
    L._propagate()
    initially_stable = len(L.stable)
    links = fusions = rounds = 0
    while True:
        rounds += 1
        a = L.link()
        b = L.fuse() if params.fuse else 0
        links, fusions = links + a, fusions + b
        if b == 0:
            break
    t_link = time.perf_counter() - t0 - t_prep
    sup = L.final_supports()
    gap_cuts = L.cut_at_gaps(set(sup))
    kept = sorted(sup, key=lambda c: (-len(L.clusters[c].keys), min(L.clusters[c].members)))
    ids = {c: f"object_{k:02d}" for k, c in enumerate(kept)}
    out = []
    for c in kept:
        C = L.clusters[c]
        ps = sorted((L.patches[i] for i in C.members), key=lambda p: p.key)
        main, partners, hull, h = sup[c]
        cols = None if any(p.colours is None for p in ps) else np.vstack([p.colours for p in ps])
        out.append(LinkedObject(
            id=ids[c], points=np.vstack([p.points for p in ps]).astype(np.float64),
            normals=np.vstack([p.normals for p in ps]), colours=cols, patches=[p.key for p in ps],
            support="floor" if main is None else ids[main], supports=[ids[o] for o in partners],
            support_height=h, centre_of_mass=np.asarray(C.com, dtype=np.float64), support_polygon=hull,
            surfaces=[s for p in ps for s in p.surfaces], patch_points=[len(p.points) for p in ps]))
    dropped = sorted([L.patches[i].key for c in L.clusters if c not in sup for i in L.clusters[c].members]
                     + small_dropped)
    metrics = {"patches": len(L.patches), "view_splits": len(L.patches) - n_in, "initially_stable": initially_stable,
               "small_patches": sum(p.small for p in L.patches) + len(small_dropped),
               "small_unconfirmed": len(small_dropped),
               "links": links, "fusions": fusions, "gap_cuts": gap_cuts,
               "rounds": rounds, "objects": len(out), "dropped_patches": len(dropped),
               "unsupported_at_the_end": len(L.stable) - len(sup), "stability_evaluations": L.evaluations,
               "seconds_prepare": round(t_prep, 3), "seconds_link": round(t_link, 3),
               "seconds": round(time.perf_counter() - t0, 3)}
    if progress:
        progress(f"link: {len(L.patches)} patches -> {len(out)} objects ({links} links, {fusions} fusions, "
                 f"{len(dropped)} patches dropped, {metrics['seconds']:.1f} s)")
    return LinkResult(out, dropped, L.actions, metrics)
