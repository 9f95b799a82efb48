"""Patch extraction from each scan on its own (thesis 3.3.5, Eq. 3.16, Figs. 3.35-3.36).

Objects are cut out of every scan separately, before anything is merged: a merged cloud carries
the ghosting of imperfect alignment (a chair leg twice, a box face doubled), a single scan has
distortion but no ghosts.  Per scan, in the room frame (``room_from_base`` = the frame's
``room_from_aligned`` @ the scan's alignment pose), three steps (:func:`extract_patches`,
:func:`scan_patches` for a :class:`~.inputs.ScanInput`):

1. **Deform the room mesh** (:func:`deform_room_mesh`).  The room frame extruded from the floor
   (z = 0) to the ceiling (:func:`~quake_addon.scene_model.shell.extruded_shell_mesh`), welded and
   refined by longest-edge bisection until no edge is longer than ``edge_m`` (:func:`room_mesh`,
   :func:`subdivide_mesh`: conforming, so it can bend locally without cracks), is moved towards
   the scan's points by gradient descent on Eq. 3.16, J(V) = Σ_p min_q ||p − q||².  The
   derivative is the thesis' approximation: every point is projected onto its nearest triangle
   (open3d ``RaycastingScene.compute_closest_points``, an AABB tree like the thesis' CGAL one,
   giving the triangle and the barycentric coordinates of the foot point) and its residual
   p − q is distributed to the triangle's three vertices with those barycentric weights.  Each
   step moves a vertex by ``step`` times the weighted *mean* of its residuals (the gradient
   divided by the vertex's total weight plus ``prior_weight``: a diagonal preconditioner, so one
   step size suits a vertex under a thousand points and one under three), then smooths the
   displacement field with one Jacobi step of the umbrella Laplacian (weight ``smooth``): a small
   regularisation so that neighbouring vertices move alike and the mesh cannot fold; the rest
   shape is not smoothed, so the room's corners stay sharp.  The points that pull are fixed
   before the first step: those closer to the undeformed mesh than ``capture_m`` whose normal
   agrees with their triangle's inward normal (cosine ≥ ``normal_cos``).  Furniture standing at
   a wall or on the floor (a desk side at right angles to the wall, a box top above the floor)
   therefore does not drag the room inwards, and the mesh cannot creep into furniture by
   capturing more of it as it moves.  What is minimised is the truncated J,
   Σ_p min(d_p, capture_m)² (d_p = capture_m for the points that do not pull); a step that does
   not lower it is retried at half the step size (backtracking, down to 1/64), so the J returned
   per iteration never increases.  The fit runs on the scan averaged on a ``fit_sample_m`` grid
   (bounded time; the walls are planes at that scale).
2. **Reject boundary and exterior points** (:func:`interior_mask`): points closer to the
   deformed ceiling than ``boundary_m`` (the thesis' conservative 15 cm: better to lose inside
   points than to keep boundary ones), to the deformed walls than ``wall_boundary_m``, to the
   deformed floor than ``floor_boundary_m``; points outside the frame polygon, below the floor or
   above the ceiling.
3. **Euclidean clustering** (:func:`euclidean_clusters`, PCL's definition: connected components
   of the graph joining points closer than ``tolerance_m`` = 2 cm) of what is left; clusters of
   fewer than ``min_points`` = 100 points are outliers.  The clusters are the patches, numbered
   by size.  Implemented with ``scipy.spatial.cKDTree.query_pairs`` and
   ``scipy.sparse.csgraph.connected_components`` rather than open3d's ``cluster_dbscan(eps,
   min_points=1)`` (the same components): both enumerate every neighbour pair, the k-d tree in
   one vectorised call, DBSCAN point by point, and the pairs can be filtered before the
   components are taken, which the resting cut below needs.

Beyond the thesis (``PatchParams.thesis()`` switches all of it off):

- ``floor_boundary_m`` (3 cm) and ``wall_boundary_m`` (5 cm) instead of 15 cm everywhere.  The
  floor is a plane that the scanner measures to about a centimetre and that the deformed mesh
  follows closely; with 15 cm every object loses its lowest 15 cm, which is what carries its
  support polygon (feet, casters, the star base of an office chair, the bottom of a box), and
  objects lower than that vanish.  At the walls, 15 cm removes the back of everything that stands
  against one (a desk's back legs, a bed's side), leaving objects whose centre of mass lies
  behind their visible support.  The ceiling keeps 15 cm (lamps hang from it).  ``None`` uses
  ``boundary_m``.
- **Objects resting on a horizontal surface are cut from it** (``separate_resting``).  Euclidean
  clustering joins everything that touches, so a vase on a desk is one patch with the desk and
  physical reasoning could never tell them apart.  Horizontal surfaces (:func:`horizontal_surfaces`:
  connected components, at ``surface_tolerance_m`` (wider than ``tolerance_m``: a desk top seen at
  a grazing angle is sparse), of points whose normal is within ``surface_normal_cos`` of
  vertical, flat to ``surface_max_dz_m`` and at least ``surface_min_area_m2`` big) are found among
  the inside points, outlined by the 2-D convex hull of their points; pieces of one surface at one
  height in one connected component (a board seen left and right of the box that hides its
  middle, :func:`_join_surfaces`) are one surface.  A point
  higher than ``rest_gap_m`` above a surface (above the surface's own noise) and at least
  ``rest_margin_m`` inside its outline *rests on* it, and so does one up to ``rest_rim_m`` outside
  that line that does not pass the surface's height (:func:`_passes_through`: nothing of its own
  component from ``rest_pass_below_m`` to ``rest_pass_depth_m`` below the surface within
  ``rest_pass_xy_m`` in plan); the clustering graph loses the edges from resting points to points
  at or below that height.  What stands on a desk top, a shelf board or a box is thereby its own
  patch, while parts of the same piece that rise at a surface's edge and reach below it (a
  shelf's posts, a chair's backrest on its back legs) stay joined.  The surfaces are kept with the
  patch holding most of their points (``Patch.surfaces``): stability reasoning (3.3.6) uses them
  as support surfaces.
- **Boards seen only from below** (``cut_above_undersides``): a board above the scanner (the
  upper boards of a shelf or bookshelf) shows its underside, never its top, so the box standing on
  it would stay joined to it.  Downward-facing horizontal surfaces (the same test, normals within
  ``surface_normal_cos`` of -z) cut in the same way, what stands on them starting
  ``board_thickness_m`` (the thinnest board) plus ``rest_gap_m`` above the underside; they are no
  support surfaces (their top is unknown): stability reasoning's edge support finds what stands on
  them.
- **Boxes on boxes of another yaw** (``seam_min_deg``, :func:`yaw_seam`): a box standing on a
  box whose lid it hides leaves no surface to cut at, but its side faces turn at the seam between
  them; a cluster whose side points' azimuths (modulo 90 degrees) below and above one height are
  each concentrated and differ by ``seam_min_deg`` or more is cut there (like a gap in plan, along
  z), and the two patches are marked as seen apart (``Patch.apart``: no fusion joins them again).
- **Small things on surfaces** (``small_min_points``): a figure on a desk, 6 cm wide, gives fewer
  than ``min_points`` points in every scan, and the 100-point rule would drop it with the noise.
  Clusters of ``small_min_points`` or more that rest on a surface (``small_rest_fraction`` of their
  points cut from one) are kept as small patches (``Patch.small``), without their points seen
  more than arccos(``small_view_cos``) off their ray (the mixed-pixel veil that trails behind a
  thin thing lies along the rays); stability linking keeps those another scan saw at the same
  place (:func:`~.stability_linking.confirm_small_patches`): noise does not come back from
  another spot.
- ``min_view_cos`` (0: off): inside points whose normal is more than arccos(min_view_cos) from
  their viewing ray are dropped (mixed-pixel veils that bridge neighbouring objects lie along the
  rays; real surfaces seen at grazing angles go with them).

Parameters (:class:`PatchParams`): ``edge_m`` = 0.25, ``iterations`` = 30, ``step`` = 0.5,
``prior_weight`` = 1.0, ``smooth`` = 0.25, ``capture_m`` = 0.10, ``normal_cos`` = 0.7,
``fit_sample_m`` = 0.05, ``boundary_m`` = 0.15, ``wall_boundary_m`` = 0.05, ``floor_boundary_m`` =
0.03, ``min_view_cos`` = 0.0, ``tolerance_m`` = 0.02, ``min_points`` = 100, ``separate_resting`` =
True, ``surface_normal_cos`` = 0.94, ``surface_tolerance_m`` = 0.05, ``surface_max_dz_m`` = 0.02,
``surface_min_area_m2`` = 0.01, ``rest_gap_m`` = 0.03, ``rest_margin_m`` = 0.01, ``rest_rim_m`` = 0.03,
``rest_pass_below_m`` = 0.04, ``rest_pass_depth_m`` = 0.15, ``rest_pass_xy_m`` = 0.02, ``cut_above_undersides``
= True, ``board_thickness_m`` = 0.01, ``seam_min_deg`` = 8, ``seam_side_max_nz`` = 0.3,
``seam_min_concentration`` = 0.7, ``seam_min_side_points`` = 50, ``seam_min_height_m`` = 0.05,
``seam_min_part_points`` = 300, ``small_min_points`` = 15, ``small_view_cos`` = 0.3,
``small_rest_fraction`` = 0.9.
"""
from __future__ import annotations

import dataclasses
import functools
import heapq
import time
from typing import Callable, Sequence

import numpy as np

from ..geometry import apply_transform, convex_hull_2d, points_in_polygon, signed_distance_to_polygon, \
    transform_normals
from ..scene_model.shell import extruded_shell_mesh
from .pose_invariant_similarity import downsample

__all__ = ["PatchParams", "Surface", "Patch", "ScanView", "subdivide_mesh", "room_mesh", "deform_room_mesh",
           "interior_mask", "euclidean_clusters", "horizontal_surfaces", "extract_patches", "scan_patches",
           "blind_edge", "valleys", "valleys_of_histogram"]


@dataclasses.dataclass(frozen=True)
class PatchParams:
    """Parameters of 3.3.5 (module docstring)."""

    edge_m: float = 0.25
    iterations: int = 30
    tol: float = 1e-4
    step: float = 0.5
    prior_weight: float = 1.0
    smooth: float = 0.25
    capture_m: float = 0.10
    normal_cos: float = 0.7
    fit_sample_m: float = 0.05
    boundary_m: float = 0.15
    wall_boundary_m: float | None = 0.05
    floor_boundary_m: float | None = 0.03
    min_view_cos: float = 0.0
    tolerance_m: float = 0.02
    min_points: int = 100
    separate_resting: bool = True
    surface_normal_cos: float = 0.94
    surface_tolerance_m: float = 0.05
    surface_max_dz_m: float = 0.02
    surface_min_area_m2: float = 0.01
    rest_gap_m: float = 0.03
    rest_margin_m: float = 0.01
    rest_rim_m: float = 0.03
    rest_pass_below_m: float = 0.04
    rest_pass_depth_m: float = 0.15
    rest_pass_xy_m: float = 0.02
    cut_above_undersides: bool = True
    board_thickness_m: float = 0.01
    blind_margin_deg: float = 1.0
    range_tolerance: float = 2.0
    range_min_cos: float = 1.0
    range_max_m: float = 0.08
    range_normal_cos: float = 0.8
    range_coplanar: float = 1.0
    valley_ratio: float = 0.2
    valley_bin_m: float = 0.01
    valley_width_m: float = 0.02
    valley_flank_m: float = 0.08
    valley_min_density: float = 20.0
    valley_min_points: int = 300
    seam_min_deg: float = 8.0
    seam_side_max_nz: float = 0.3
    seam_min_concentration: float = 0.7
    seam_min_side_points: int = 50
    seam_min_height_m: float = 0.05
    seam_min_part_points: int = 300
    small_min_points: int = 15
    small_view_cos: float = 0.3
    small_rest_fraction: float = 0.9
    view_az_deg: float = 1.0
    view_el_deg: float = 0.5
    density_range_m: float = 0.0

    @classmethod
    def thesis(cls) -> "PatchParams":
        """The thesis' method: 15 cm from the whole boundary, no cut between resting objects, no
        grazing filter."""
        return cls(wall_boundary_m=None, floor_boundary_m=None, separate_resting=False, cut_above_undersides=False,
                   seam_min_deg=0.0, small_min_points=0)


@dataclasses.dataclass
class Surface:
    """A horizontal, upward-facing surface of a patch: ``height`` (median z), ``polygon`` (its
    convex hull in XY, CCW), ``area_m2`` (of the 2 cm cells its points occupy), ``n_points``."""

    height: float
    polygon: np.ndarray
    area_m2: float
    n_points: int


@dataclasses.dataclass
class ScanView:
    """What one scan saw in every direction: the nearest return per direction bin, so that a point
    of the room can be classified as *seen free* (the scan's rays in its direction all went
    beyond it), occupied or unseen (:meth:`free`).  Bins of ``az_step`` x ``el_step`` (rad) in the
    scan's base frame (origin on the rotation axis, Z along it), ``ranges`` (n_el, n_az) the
    smallest range in each (inf: no return); ``room_from_base`` the scan's pose in the room frame.
    The bins are coarser than the scanner's steps, and the nearest return of a bin counts: a point
    behind anything the bin saw is not free (conservative)."""

    room_from_base: np.ndarray
    az_step: float
    el_step: float
    el0: float
    ranges: np.ndarray

    @classmethod
    def from_scan(cls, base_points, room_from_base, az_step_deg: float = 1.0, el_step_deg: float = 0.5) -> "ScanView":
        p = np.asarray(base_points, dtype=np.float64)
        r = np.linalg.norm(p, axis=1)
        ok = r > 1e-6
        p, r = p[ok], r[ok]
        az = np.arctan2(p[:, 1], p[:, 0])
        el = np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0))
        a_step, e_step = np.radians(az_step_deg), np.radians(el_step_deg)
        el0 = float(el.min()) if len(el) else -np.pi / 2
        n_az = int(np.ceil(2 * np.pi / a_step))
        n_el = int(np.floor((np.pi / 2 - el0) / e_step)) + 1
        ia = np.clip(np.floor((az + np.pi) / a_step).astype(np.int64), 0, n_az - 1)
        ie = np.clip(np.floor((el - el0) / e_step).astype(np.int64), 0, n_el - 1)
        ranges = np.full(n_el * n_az, np.inf, dtype=np.float32)
        np.minimum.at(ranges, ie * n_az + ia, r.astype(np.float32))
        ranges = ranges.reshape(n_el, n_az)
        # a direction counts as seen through only if its neighbours are too: the rays are discrete,
        # and what lies between two of them (a leg between two scan lines) was not seen
        grown = ranges.copy()
        for de in (-1, 0, 1):
            for da in (-1, 0, 1):
                sh = np.roll(ranges, da, axis=1)
                if de:
                    sh = np.roll(sh, de, axis=0)
                    sh[0 if de > 0 else -1, :] = np.inf
                grown = np.minimum(grown, sh)
        return cls(np.asarray(room_from_base, dtype=np.float64), float(a_step), float(e_step), el0, grown)

    def free(self, points, margin_m: float = 0.03) -> np.ndarray:
        """(N,) bool: the room-frame ``points`` that this scan saw through (every return in their
        direction bin at least ``margin_m`` beyond them)."""
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = self.room_from_base
        p = (q - T[:3, 3]) @ T[:3, :3]
        r = np.linalg.norm(p, axis=1)
        az = np.arctan2(p[:, 1], p[:, 0])
        el = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0))
        n_el, n_az = self.ranges.shape
        ia = np.clip(np.floor((az + np.pi) / self.az_step).astype(np.int64), 0, n_az - 1)
        ie = np.floor((el - self.el0) / self.el_step).astype(np.int64)
        inside = (ie >= 0) & (ie < n_el)
        out = np.zeros(len(q), dtype=bool)
        out[inside] = self.ranges[ie[inside], ia[inside]] > r[inside] + margin_m
        return out


@dataclasses.dataclass
class Patch:
    """A piece of one object's surface seen from one scan (room frame)."""

    scan: str
    index: int
    points: np.ndarray                 # (n, 3) float64
    normals: np.ndarray                # (n, 3) float32, towards the scanner
    colours: np.ndarray | None         # (n, 3) uint8
    surfaces: list[Surface] = dataclasses.field(default_factory=list)
    # boards above the scanner, seen from below: their underside's outline at the height where what
    # stands on them starts (underside + ``board_thickness_m``); no support surfaces (their top is unseen)
    unseen_tops: list[Surface] = dataclasses.field(default_factory=list)
    origin: np.ndarray | None = None   # the scanner (sensor origin) in the room frame
    blind: np.ndarray | None = None    # (n,) bool: at the lower edge of the scanner's field of view
    view: ScanView | None = None       # what the scan saw (shared by the scan's patches)
    # the keys of patches of the same scan cut from this one at a yaw seam (:func:`yaw_seam`)
    apart: set = dataclasses.field(default_factory=set)
    # fewer than ``min_points`` points: a small thing resting on a surface, kept only where another
    # scan saw it too (:func:`~.stability_linking.confirm_small_patches`)
    small: bool = False

    @property
    def key(self) -> tuple[str, int]:
        return (self.scan, self.index)


# ------------------------------------------------------------------------------------ the mesh
def _edge_key(a: int, b: int) -> tuple[int, int]:
    return (a, b) if a < b else (b, a)


def subdivide_mesh(vertices, faces, edge_m: float, face_part=None):
    """Longest-edge bisection until no edge is longer than ``edge_m``.

    The longest edge of the whole mesh is split at its midpoint, and with it both triangles that
    share it (the mesh stays conforming: no T-junctions; the triangles' shapes stay bounded).
    Duplicate vertices are welded first (the shell's parts have their own).  Returns
    ``(vertices (V, 3), faces (F, 3), face_part (F,))``; face orientation is kept.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    part = np.zeros(len(f), np.int64) if face_part is None else np.asarray(face_part, np.int64)
    _, first, inv = np.unique(np.round(v, 9), axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)                                     # keep the input's vertex order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    V = [tuple(p) for p in v[np.sort(first)]]
    F = [list(t) for t in rank[inv.reshape(-1)][f]]
    P = list(part)
    edges: dict[tuple[int, int], set[int]] = {}
    for fi, t in enumerate(F):
        for k in range(3):
            edges.setdefault(_edge_key(t[k], t[(k + 1) % 3]), set()).add(fi)

    def length(e):
        a, b = V[e[0]], V[e[1]]
        return ((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2) ** 0.5

    heap = [(-length(e), e) for e in edges if length(e) > edge_m]
    heapq.heapify(heap)
    while heap:
        _, e = heapq.heappop(heap)
        fs = edges.pop(e, None)
        if fs is None:
            continue
        a, b = e
        m = len(V)
        V.append(tuple((np.asarray(V[a]) + np.asarray(V[b])) / 2))
        edges[(a, m)] = set()
        edges[(b, m)] = set()
        for fi in sorted(fs):
            t = F[fi]
            k = next(k for k in range(3) if _edge_key(t[k], t[(k + 1) % 3]) == e)
            p, q, c = t[k], t[(k + 1) % 3], t[(k + 2) % 3]
            nf = len(F)
            F[fi] = [p, m, c]
            F.append([m, q, c])
            P.append(P[fi])
            qc = edges[_edge_key(q, c)]
            qc.discard(fi)
            qc.add(nf)
            edges[_edge_key(p, m)].add(fi)
            edges[_edge_key(m, q)].add(nf)
            edges[_edge_key(m, c)] = {fi, nf}
            if length((m, c)) > edge_m:
                heapq.heappush(heap, (-length((m, c)), _edge_key(m, c)))
        for h in ((a, m), (b, m)):
            if length(h) > edge_m:
                heapq.heappush(heap, (-length(h), h))
    return np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64), np.asarray(P, dtype=np.int64)


def room_mesh(polygon, height: float, edge_m: float = 0.25):
    """The room frame as a refined triangle mesh seen from inside: ``(vertices, faces, part)`` with
    part 0 = walls, 1 = floor, 2 = ceiling.  The same frame gives the same mesh for every scan: it
    is made once (cached by the frame's bytes) and copied."""
    poly = np.ascontiguousarray(polygon, dtype=np.float64)
    v, f, part = _room_mesh_cached(poly.tobytes(), poly.shape, float(height), float(edge_m))
    return v.copy(), f.copy(), part.copy()


@functools.lru_cache(maxsize=8)
def _room_mesh_cached(poly_bytes: bytes, shape: tuple, height: float, edge_m: float):
    poly = np.frombuffer(poly_bytes, dtype=np.float64).reshape(shape)
    v, f, _, fp = extruded_shell_mesh(poly, 0.0, height)
    n = len(poly)
    part = np.where(fp == n, 1, np.where(fp == n + 1, 2, 0))
    return subdivide_mesh(v, f, edge_m, part)


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-15)


def _closest(v: np.ndarray, f: np.ndarray, pts32: np.ndarray):
    """Nearest point on the mesh for every query point: (foot points, triangle ids, uv)."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    r = scene.compute_closest_points(o3d.core.Tensor(pts32))
    return (r["points"].numpy().astype(np.float64), r["primitive_ids"].numpy().astype(np.int64),
            r["primitive_uvs"].numpy().astype(np.float64))


def _umbrella(f: np.ndarray, nv: int):
    """Sparse row-normalised adjacency (mean of the neighbours) of the mesh's vertices."""
    from scipy.sparse import coo_matrix
    e = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    A = coo_matrix((np.ones(len(i)), (i, j)), shape=(nv, nv)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    A = A.multiply(1.0 / np.maximum(deg, 1)[:, None]).tocsr()
    return A


def deform_room_mesh(vertices, faces, points, params: PatchParams = PatchParams(), *, normals=None):
    """Eq. 3.16 by preconditioned gradient descent (module docstring, step 1).

    ``vertices`` (V, 3) and ``faces`` (F, 3) of the room mesh (faces facing into the room),
    ``points`` (N, 3) of one scan in the room frame, ``normals`` (N, 3) facing the scanner or None
    (then every point within ``capture_m`` pulls).  The fit uses the points averaged on a
    ``params.fit_sample_m`` grid.  Returns ``(deformed vertices (V, 3), J per iteration)``:
    ``J[0]`` for the input mesh, then one value per accepted step (non-increasing, truncated Eq.
    3.16 over the averaged points).
    """
    V0 = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.zeros_like(pts) if normals is None else np.asarray(normals, dtype=np.float64)
    if params.fit_sample_m:
        pts, nrm, _ = downsample(pts, nrm, None, params.fit_sample_m)
    use_normals = normals is not None
    P32 = pts.astype(np.float32)
    cap2 = float(params.capture_m) ** 2
    A = _umbrella(f, len(V0))

    # the points that pull: near the undeformed mesh, normal agreeing with the nearest triangle's
    q, prim, uv0 = _closest(V0, f, P32)
    pull = np.einsum("ij,ij->i", pts - q, pts - q) < cap2
    if use_normals:
        pull &= np.einsum("ij,ij->i", nrm, _face_normals(V0, f)[prim]) >= params.normal_cos
    pts, P32 = pts[pull], P32[pull]
    first = (q[pull], prim[pull], uv0[pull])        # the undeformed mesh's answer for them, kept
    rest = float(np.count_nonzero(~pull)) * cap2
    if len(pts) == 0:                                   # nothing near the room's surfaces: nothing to fit
        return V0.copy(), np.array([rest])

    def evaluate(V, closest=None):
        q, prim, uv = _closest(V, f, P32) if closest is None else closest
        r = pts - q
        d2 = np.einsum("ij,ij->i", r, r)
        ok = np.ones(len(pts), dtype=bool)
        J = float(np.sum(np.minimum(d2, cap2))) + rest
        return J, ok, r, prim, uv

    D = np.zeros_like(V0)
    J, ok, r, prim, uv = evaluate(V0, first)
    history = [J]
    alpha = float(params.step)
    for _ in range(int(params.iterations)):
        w = np.column_stack([1.0 - uv[ok, 0] - uv[ok, 1], uv[ok, 0], uv[ok, 1]])
        tri = f[prim[ok]]
        rr = r[ok]
        num = np.zeros_like(V0)
        den = np.zeros(len(V0))
        for k in range(3):
            den += np.bincount(tri[:, k], weights=w[:, k], minlength=len(V0))
            for c in range(3):
                num[:, c] += np.bincount(tri[:, k], weights=w[:, k] * rr[:, c], minlength=len(V0))
        g = num / (den + float(params.prior_weight))[:, None]
        accepted = False
        while alpha > params.step / 64:
            Dn = D + alpha * g
            Dn = Dn + float(params.smooth) * (A @ Dn - Dn)
            Jn, okn, rn, primn, uvn = evaluate(V0 + Dn)
            if Jn <= J:
                gain = J - Jn
                D, J, ok, r, prim, uv = Dn, Jn, okn, rn, primn, uvn
                history.append(J)
                accepted = gain >= float(params.tol) * history[0]
                break
            alpha *= 0.5
        if not accepted:
            break
    return V0 + D, np.asarray(history)


# ------------------------------------------------------------------------ boundary and exterior
def _boundaries(params: PatchParams) -> tuple[float, float, float]:
    """Rejection distance from the walls, the floor and the ceiling (part 0, 1, 2)."""
    b = float(params.boundary_m)
    return (b if params.wall_boundary_m is None else float(params.wall_boundary_m),
            b if params.floor_boundary_m is None else float(params.floor_boundary_m), b)


def interior_mask(points, vertices, faces, part, polygon, height: float,
                  params: PatchParams = PatchParams()) -> tuple[np.ndarray, dict]:
    """Which points are inside the room, away from its (deformed) boundary (step 2).

    ``part`` per face: 0 walls, 1 floor, 2 ceiling (:func:`room_mesh`).  Returns the mask and the
    counts of the reasons points were rejected (``exterior``, ``boundary``).  One closest-point
    query on the whole mesh decides almost every point (its distance to the nearest part is its
    distance to the mesh; the distance to any other part is at least that); only points farther
    from their nearest part than that part's limit but nearer than another part's limit are
    queried again against that part (the same result as one query per part, a third of the work).
    """
    pts = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    part = np.asarray(part)
    exterior = ~points_in_polygon(pts[:, :2], polygon) | (pts[:, 2] < 0.0) | (pts[:, 2] > float(height))
    boundary = np.zeros(len(pts), dtype=bool)
    cand = np.flatnonzero(~exterior)
    limits = np.asarray(_boundaries(params), dtype=np.float64)
    if len(cand) and len(f):
        q, prim, _ = _closest(v, f, pts[cand].astype(np.float32))
        d = np.linalg.norm(pts[cand] - q, axis=1)
        nearest = part[prim]
        hit = d < limits[nearest]
        for k, limit in enumerate(limits):
            sel = part == k
            again = np.flatnonzero(~hit & (nearest != k) & (d < limit))
            if not np.any(sel) or len(again) == 0:
                continue
            qk, _, _ = _closest(v, f[sel], pts[cand[again]].astype(np.float32))
            hit[again[np.linalg.norm(pts[cand[again]] - qk, axis=1) < limit]] = True
        boundary[cand[hit]] = True
    keep = ~exterior & ~boundary
    return keep, {"exterior": int(np.count_nonzero(exterior)),
                  "boundary": int(np.count_nonzero(boundary & ~exterior))}


# ----------------------------------------------------------------------------------- clustering
def euclidean_clusters(points, tolerance: float = 0.02, min_points: int = 100, max_points: int | None = None,
                       *, keep_pairs: Callable[[np.ndarray], np.ndarray] | None = None, radii=None,
                       normals=None, normal_cos: float = -1.0, coplanar: float = 1.0,
                       weights=None) -> np.ndarray:
    """PCL's Euclidean cluster extraction: labels (N,) of the connected components of the graph that
    joins every two points closer than ``tolerance`` (≤, as PCL's radius search), -1 for points in
    components of fewer than ``min_points`` (or more than ``max_points``) points.

    Labels are deterministic: 0 is the largest cluster, ties broken by the smallest point index.
    Implementation: ``scipy.spatial.cKDTree.query_pairs`` and ``scipy.sparse.csgraph.
    connected_components``; ``keep_pairs`` (pairs (M, 2) -> bool (M,)) may drop edges before the
    components are taken (used to cut resting objects from their support).

    Beyond PCL: ``radii`` (N,), per point, a larger tolerance (a point is then also joined to every
    point within its own radius: two points are joined when closer than the larger of their radii
    and ``tolerance``), for the sparse far part of a scan; ``weights`` (N,): a component is also kept
    when its weights sum to at least ``min_points`` (the area its points stand for, in units of a
    point at the reference density).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    tree = cKDTree(pts)
    pairs = tree.query_pairs(float(tolerance), output_type="ndarray")
    if radii is not None:
        r = np.asarray(radii, dtype=np.float64)
        far = np.flatnonzero(r > float(tolerance))
        if len(far):
            i, j = _neighbours_within(tree, pts, far, r[far])
            extra = np.column_stack([np.minimum(i, j), np.maximum(i, j)])[i != j]
            if normals is not None and normal_cos > -1.0 and len(extra):
                # only neighbours on one smooth surface: normals alike, each in the other's plane
                nn = np.asarray(normals, dtype=np.float64)
                a, b = extra[:, 0], extra[:, 1]
                dv = pts[b] - pts[a]
                dl = np.linalg.norm(dv, axis=1)
                ok = (np.einsum("ij,ij->i", nn[a], nn[b]) >= normal_cos) & \
                    (np.abs(np.einsum("ij,ij->i", nn[a], dv)) <= coplanar * dl) & \
                    (np.abs(np.einsum("ij,ij->i", nn[b], dv)) <= coplanar * dl)
                extra = extra[ok]
            if len(extra):
                # unique pairs, lexicographic: one int64 key per pair sorts ~10x faster than rows
                key = np.unique(np.concatenate([pairs.reshape(-1, 2) @ np.array([n, 1], dtype=np.int64),
                                                extra @ np.array([n, 1], dtype=np.int64)]))
                pairs = np.column_stack([key // n, key % n])
    if keep_pairs is not None and len(pairs):
        pairs = pairs[keep_pairs(pairs)]
    pairs = pairs.reshape(-1, 2)
    g = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=True, connection="weak")
    sizes = np.bincount(comp)
    first = np.full(len(sizes), n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    ok = sizes >= int(min_points)
    if weights is not None:
        ok |= np.bincount(comp, weights=np.asarray(weights, dtype=np.float64), minlength=len(sizes)) >= min_points
    if max_points is not None:
        ok &= sizes <= int(max_points)
    kept = np.flatnonzero(ok)
    kept = kept[np.lexsort((first[kept], -sizes[kept]))]
    relabel = np.full(len(sizes), -1, dtype=np.int64)
    relabel[kept] = np.arange(len(kept))
    return relabel[comp]


def _neighbours_within(tree, pts: np.ndarray, which: np.ndarray, radii: np.ndarray, k: int = 32):
    """Every pair (i, j) with i in ``which`` and point j within ``radii`` of it (j = i included):
    ``tree.query_ball_point`` as arrays.  The ``k`` nearest in one vectorised query answer every
    point whose k-th nearest lies beyond its radius; the few others are asked for all of theirs."""
    k = min(k, len(pts))
    bound = np.nextafter(float(np.max(radii)), np.inf) if len(radii) else 0.0      # the radius itself counts
    d, nb = tree.query(pts[which], k=k, distance_upper_bound=bound)
    d, nb = d.reshape(len(which), k), nb.reshape(len(which), k)
    inside = d <= radii[:, None]
    full = inside[:, -1]                      # maybe more than k within the radius: ask for all
    rows, cols = np.nonzero(inside & ~full[:, None])
    i, j = [which[rows]], [nb[rows, cols]]
    if np.any(full):
        more = tree.query_ball_point(pts[which[full]], radii[full], return_sorted=False)
        cnt = np.fromiter((len(x) for x in more), dtype=np.int64, count=len(more))
        i.append(np.repeat(which[full], cnt))
        j.append(np.fromiter((q for x in more for q in x), dtype=np.int64, count=int(cnt.sum())))
    return np.concatenate(i), np.concatenate(j)


def angular_step(points, origin, sample: int = 5000) -> float:
    """The scanner's angular sampling step (rad) seen in a scan: the median angle from a point's
    direction to its 4th nearest neighbour's (a grid with steps dv < dh has two neighbours at dv,
    then two at dh: the coarser step).  Deterministic (every k-th point)."""
    from scipy.spatial import cKDTree
    d = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64).reshape(1, 3)
    r = np.linalg.norm(d, axis=1)
    d = d[r > 1e-6] / r[r > 1e-6, None]
    if len(d) < 10:
        return 0.0
    sub = d[::max(1, len(d) // sample)]
    dist, _ = cKDTree(d).query(sub, k=min(5, len(d)))
    return float(2.0 * np.arcsin(np.clip(np.median(dist[:, -1]) / 2.0, 0.0, 1.0)))


def horizontal_surfaces(points, normals, params: PatchParams = PatchParams(), *,
                        facing: int = 1) -> tuple[list[Surface], list[np.ndarray]]:
    """Upward-facing horizontal surfaces among ``points`` (desk tops, shelf boards, box lids), or
    with ``facing`` = -1 downward-facing ones (the undersides of boards above the scanner).

    Points whose normal is within ``surface_normal_cos`` of +z (-z) are clustered (``tolerance_m``);
    a cluster whose z spread (5th to 95th percentile) is at most ``surface_max_dz_m`` and whose
    occupied 2 cm cells cover at least ``surface_min_area_m2`` is a surface.  Returns the surfaces
    and, for each, the indices of its points.
    """
    pts = np.asarray(points, dtype=np.float64)
    up = np.flatnonzero(float(facing) * np.asarray(normals, dtype=np.float64)[:, 2] >= params.surface_normal_cos)
    if len(up) < 10:
        return [], []
    cell = 0.02
    lab = euclidean_clusters(pts[up], params.surface_tolerance_m, 10)
    out, members = [], []
    for k in range(int(lab.max()) + 1 if len(lab) else 0):
        idx = up[lab == k]
        z = pts[idx, 2]
        lo, mid, hi = np.percentile(z, [5, 50, 95])
        if hi - lo > params.surface_max_dz_m:
            continue
        cells = np.unique(np.floor(pts[idx, :2] / cell).astype(np.int64), axis=0)
        area = len(cells) * cell * cell
        if area < params.surface_min_area_m2:
            continue
        hull = convex_hull_2d(np.unique(np.round(pts[idx, :2] / 0.005), axis=0) * 0.005)
        if len(hull) < 3:
            continue
        out.append(Surface(height=float(mid), polygon=hull, area_m2=float(area), n_points=int(len(idx))))
        members.append(idx)
    return out, members


def _passes_through(points: np.ndarray, idx: np.ndarray, height: float, comp: np.ndarray,
                    params: PatchParams) -> np.ndarray:
    """Which of the points ``idx`` at a surface's rim belong to something that passes its height
    (a shelf's post, a chair's back bar): points of their own component (``comp``) from ``rest_pass_below_m`` to ``rest_pass_depth_m`` below the
    surface lie within ``rest_pass_xy_m`` of them in plan.  A box standing on a board, at its
    edge, has only the board under it."""
    from scipy.spatial import cKDTree
    z = points[:, 2]
    below = np.flatnonzero((z < height - params.rest_pass_below_m) & (z >= height - params.rest_pass_depth_m))
    out = np.zeros(len(idx), dtype=bool)
    if len(below) == 0 or len(idx) == 0:
        return out
    tree = cKDTree(points[below, :2])
    for k, nb in enumerate(tree.query_ball_point(points[idx, :2], params.rest_pass_xy_m)):
        out[k] = bool(nb) and bool(np.any(comp[below[nb]] == comp[idx[k]]))
    return out


def _join_surfaces(points: np.ndarray, surfaces: list[Surface], members: list[np.ndarray], comp: np.ndarray,
                   params: PatchParams) -> tuple[list[Surface], list[np.ndarray]]:
    """Join the pieces of one surface that what stands on it split: a box on a shelf board hides
    the board behind it, and the board may be seen as two pieces, left and right of the box, whose
    outlines do not contain the box.  Pieces at the same height (within ``surface_max_dz_m``) of
    one connected component (``comp``: labels of the clustering graph before the cut, the board
    joined to itself through its edge and the shelf's posts) become one surface, outlined by the
    hull of all of them."""
    if len(surfaces) < 2:
        return surfaces, members
    owner = [int(np.bincount(comp[m]).argmax()) for m in members]
    order = sorted(range(len(surfaces)), key=lambda k: (owner[k], surfaces[k].height, k))
    groups: list[list[int]] = []
    for k in order:
        g = groups[-1] if groups else None
        if g is not None and owner[g[0]] == owner[k] and \
                surfaces[k].height - surfaces[g[0]].height <= params.surface_max_dz_m:
            g.append(k)
        else:
            groups.append([k])
    out, out_members = [], []
    for g in sorted(groups, key=min):
        if len(g) == 1:
            out.append(surfaces[g[0]])
            out_members.append(members[g[0]])
            continue
        idx = np.sort(np.concatenate([members[k] for k in g]))
        hull = convex_hull_2d(np.unique(np.concatenate([surfaces[k].polygon for k in g]), axis=0))
        out.append(Surface(height=float(np.median(points[idx, 2])), polygon=hull,
                           area_m2=float(sum(surfaces[k].area_m2 for k in g)), n_points=int(len(idx))))
        out_members.append(idx)
    return out, out_members


class _RestingCut:
    """``keep_pairs`` for :func:`euclidean_clusters`: drop the edges between a point resting on a
    surface (higher than ``rest_gap_m`` above it, ``rest_margin_m`` inside its outline) and a point
    at or below that height.

    The first call must get the whole clustering graph: its components join the pieces of one
    surface (:func:`_join_surfaces`) before the cut is made; ``surfaces`` / ``members`` are the
    joined ones from then on.  Later calls (on parts of the graph) apply the same cut."""

    def __init__(self, points: np.ndarray, surfaces: list[Surface], members: list[np.ndarray], params: PatchParams,
                 undersides: Sequence[Surface] = ()):
        self.points, self.surfaces, self.members, self.params = points, surfaces, members, params
        self.undersides = list(undersides)
        self.masks: list | None = None

    def _prepare(self, pairs: np.ndarray) -> None:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
        n = len(self.points)
        g = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        comp = connected_components(g, directed=True, connection="weak")[1]
        self.surfaces, self.members = _join_surfaces(self.points, self.surfaces, self.members, comp, self.params)
        z = self.points[:, 2]
        self.masks = []
        # a board seen only from below: what stands on it starts one board thickness above its underside
        cuts = [(s, s.height, s.height + self.params.rest_gap_m) for s in self.surfaces] + \
            [(u, u.height, u.height + self.params.board_thickness_m + self.params.rest_gap_m) for u in self.undersides]
        self.under_above = {}
        for k, (s, s_height, cut_z) in enumerate(cuts):
            cand = np.flatnonzero(z > cut_z)
            rim = self.params.rest_rim_m
            lo, hi = s.polygon.min(axis=0) - rim, s.polygon.max(axis=0) + rim
            xy = self.points[cand, :2]
            cand = cand[np.all((xy > lo) & (xy < hi), axis=1)]
            above = np.zeros(n, dtype=bool)
            if len(cand):
                d = signed_distance_to_polygon(self.points[cand, :2], s.polygon)
                above[cand[d < -self.params.rest_margin_m]] = True
                edge = cand[(d >= -self.params.rest_margin_m) & (d < rim)]
                if len(edge):
                    above[edge[~_passes_through(self.points, edge, s_height, comp, self.params)]] = True
            if np.any(above):
                self.masks.append((above, z <= cut_z))
                if k >= len(self.surfaces):
                    self.under_above[k - len(self.surfaces)] = (above, cut_z)

    def structural_undersides(self, lab: np.ndarray, under_members: Sequence[np.ndarray]) -> set[int]:
        """The undersides whose cut made a piece (a component wholly above the cut, ``lab`` the
        labels after it) that holds most of another underside: the next board of a bookshelf with
        the books under it is the bookshelf's own structure, not something standing on the board
        below (a box on a board does not show a board's underside)."""
        bad = set()
        z = self.points[:, 2]
        for k, (above, cut_z) in self.under_above.items():
            for piece in np.unique(lab[above & (lab >= 0)]):
                sel = lab == piece
                if z[sel].min() <= cut_z:
                    continue
                if any(j != k and np.mean(sel[m]) >= 0.5 for j, m in enumerate(under_members)):
                    bad.add(k)
                    break
        return bad

    def resting(self) -> np.ndarray:
        """Which points rest on a surface or a board seen from below (after the first call)."""
        out = np.zeros(len(self.points), dtype=bool)
        for above, _ in self.masks or ():
            out |= above
        return out

    def __call__(self, pairs: np.ndarray) -> np.ndarray:
        if self.masks is None:
            self._prepare(pairs)
        ok = np.ones(len(pairs), dtype=bool)
        i, j = pairs[:, 0], pairs[:, 1]
        for above, low in self.masks:
            ok &= ~((above[i] & low[j]) | (above[j] & low[i]))
        return ok


def valleys(coord: np.ndarray, params: PatchParams) -> list[tuple[float, float]]:
    """Gaps across a cluster along one axis, best first: ``(ratio, position)`` of each window of
    ``valley_width_m`` whose points per ``valley_bin_m`` are fewest in its neighbourhood relative
    to the flanks of ``valley_flank_m`` on both sides (each at least ``valley_min_density`` per
    bin, each side of the cut holding at least ``valley_min_points``), ratio at most
    ``valley_ratio``."""
    b = params.valley_bin_m
    k = np.floor(coord / b).astype(np.int64)
    k0 = int(k.min())
    return valleys_of_histogram(np.bincount(k - k0).astype(np.float64), k0, params)


def valleys_of_histogram(h: np.ndarray, k0: int, params: PatchParams) -> list[tuple[float, float]]:
    """:func:`valleys` of the points counted per ``valley_bin_m`` bin, ``h[i]`` the count of bin
    ``k0 + i`` (bin k spans [k, k + 1) x ``valley_bin_m``): histograms of parts add up."""
    b = params.valley_bin_m
    w = max(1, int(round(params.valley_width_m / b)))
    f = max(1, int(round(params.valley_flank_m / b)))
    if len(h) < 2 * f + w:
        return []
    c = np.concatenate([[0.0], np.cumsum(h)])
    i = np.arange(f, len(h) - f - w + 1)
    win = (c[i + w] - c[i]) / w
    flank = np.minimum((c[i] - c[i - f]) / f, (c[i + w + f] - c[i + w]) / f)
    ok = (flank >= params.valley_min_density) & (c[i] >= params.valley_min_points) & \
        (c[-1] - c[i + w] >= params.valley_min_points)
    ratio = np.where(ok, win / np.maximum(flank, 1e-9), np.inf)
    out = []
    for j in np.argsort(ratio, kind="stable"):
        if ratio[j] > params.valley_ratio:
            break
        if any(abs(int(j) - o) < w + f for o, _, _ in out):   # one cut per gap
            continue
        out.append((int(j), float(ratio[j]), (k0 + i[j] + w / 2.0) * b))
    return [(r, x) for _, r, x in out]


def _labels_by_size(groups: list[np.ndarray], n: int) -> np.ndarray:
    """Labels (n,) of index groups: 0 the largest, ties by the smallest index; -1 elsewhere."""
    res = np.full(n, -1, dtype=np.int64)
    for k, q in enumerate(sorted(groups, key=lambda q: (-len(q), int(q.min())))):
        res[q] = k
    return res


def _split_at_valleys(points: np.ndarray, lab: np.ndarray, params: PatchParams, recluster):
    """Pieces of furniture that touch (two desks back to back, 2 cm apart) are one Euclidean
    cluster; in plan, along one of the room frame's axes, the cluster then shows a gap: a narrow
    window with almost no points between two dense flanks, through every height (one object is
    never hollow across its whole height and depth).  Each cluster is cut at its best gap that
    separates it (the edges crossing the plane dropped, ``recluster(indices, axis, position)``),
    and its parts again, until none separates at a gap whose density is at most ``valley_ratio`` of
    its flanks'.  Returns the new labels (0 the largest, ties by the smallest point index; -1
    kept)."""
    groups = [np.flatnonzero(lab == k) for k in range(int(lab.max()) + 1)]
    out = []
    while groups:
        sel = groups.pop()
        parts = None
        if len(sel) >= 2 * params.valley_min_points:
            cands = sorted((r, axis, x) for axis in (0, 1) for r, x in valleys(points[sel, axis], params))
            for _, axis, x in cands:
                sub = recluster(sel, axis, x)
                found = [sel[sub == k] for k in range(int(sub.max()) + 1)]
                found = [q for q in found if len(q) >= params.min_points]
                if len(found) >= 2:
                    parts = found
                    break
        if parts is None:
            out.append(sel)
        else:
            groups.extend(parts)
    return _labels_by_size(out, len(points))


def yaw_seam(points: np.ndarray, normals: np.ndarray, params: PatchParams) -> float | None:
    """The height at which a cluster's side faces turn: a box standing on a box of another yaw (no
    lid left visible between them, so no surface cuts them apart) has side faces of one azimuth
    below the seam and of another above it.  Side points (|normal z| <= ``seam_side_max_nz``) give
    their normal's azimuth modulo 90 degrees (a box's four faces alike), averaged as the unit vector
    of four times the angle; the seam is the height that splits them into a lower and an upper part
    whose resultant lengths add up most (the circular version of Otsu's threshold; heights at least
    ``seam_min_height_m`` from the side points' lowest and highest, each part at least
    ``seam_min_side_points`` points).  It is returned when both parts are concentrated (resultant
    length per point at least ``seam_min_concentration``: faces of one box, not a round vase or a
    chair's legs) and their mean azimuths differ by at least ``seam_min_deg``; else None."""
    nrm = np.asarray(normals, dtype=np.float64)
    side = np.abs(nrm[:, 2]) <= params.seam_side_max_nz
    m = int(params.seam_min_side_points)
    if np.count_nonzero(side) < 2 * m:
        return None
    z = np.asarray(points, dtype=np.float64)[side, 2]
    ang = 4.0 * np.arctan2(nrm[side, 1], nrm[side, 0])
    order = np.argsort(z, kind="stable")
    z, c, s = z[order], np.cos(ang[order]), np.sin(ang[order])
    cc, cs = np.cumsum(c), np.cumsum(s)
    n = len(z)
    k = np.arange(m, n - m + 1)                         # lower part: the k lowest side points
    k = k[(z[k - 1] < z[k]) & (z[k] - z[0] >= params.seam_min_height_m) &
          (z[-1] - z[k - 1] >= params.seam_min_height_m)]
    if len(k) == 0:
        return None
    lo = np.hypot(cc[k - 1], cs[k - 1])
    hi = np.hypot(cc[-1] - cc[k - 1], cs[-1] - cs[k - 1])
    j = int(np.argmax(lo + hi))
    kk = int(k[j])
    if lo[j] / kk < params.seam_min_concentration or hi[j] / (n - kk) < params.seam_min_concentration:
        return None
    a = np.arctan2(cs[kk - 1], cc[kk - 1])
    b = np.arctan2(cs[-1] - cs[kk - 1], cc[-1] - cc[kk - 1])
    turn = abs(np.degrees(np.angle(np.exp(1j * (a - b))))) / 4.0
    return 0.5 * float(z[kk - 1] + z[kk]) if turn >= params.seam_min_deg else None


def _split_at_seams(points: np.ndarray, normals: np.ndarray, lab: np.ndarray, params: PatchParams, recluster):
    """Each cluster cut at its :func:`yaw_seam` (the edges crossing the seam's height dropped,
    ``recluster(indices, 2, height)``), and its parts again, while a seam separates it into parts of
    at least ``min_points`` (and ``seam_min_part_points`` each side of the seam: a desk leg's few
    faces below its apron are no box).  Returns the new labels (as :func:`_split_at_valleys`) and the cuts
    made, each as (the indices below the seam, those above it)."""
    groups = [np.flatnonzero(lab == k) for k in range(int(lab.max()) + 1)]
    out, cuts = [], []
    while groups:
        sel = groups.pop()
        at = yaw_seam(points[sel], normals[sel], params)
        parts = None
        if at is not None:
            sub = recluster(sel, 2, at)
            found = [sel[sub == k] for k in range(int(sub.max()) + 1)]
            found = [q for q in found if len(q) >= params.min_points]
            z = points[sel, 2]
            enough = min(np.count_nonzero(z <= at), np.count_nonzero(z > at)) >= params.seam_min_part_points
            parts = found if len(found) >= 2 and enough else None
        if parts is None:
            out.append(sel)
        else:
            groups.extend(parts)
            cuts.append((sel[z <= at], sel[z > at]))
    return _labels_by_size(out, len(points)), cuts


def view_cosine(points, normals, origin) -> np.ndarray:
    """|cos| of the angle between each point's normal and its ray from ``origin`` (1 face-on, 0
    grazing: the mixed-pixel veils between objects lie along the rays)."""
    ray = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64).reshape(1, 3)
    cos = np.abs(np.einsum("ij,ij->i", ray, np.asarray(normals, dtype=np.float64)))
    return cos / np.maximum(np.linalg.norm(ray, axis=1), 1e-9)


def _small_resting(points: np.ndarray, normals: np.ndarray, small_lab: np.ndarray, resting: np.ndarray, origin,
                   params: PatchParams) -> list[np.ndarray]:
    """The clusters under ``min_points`` that are small things standing on a surface: at least
    ``small_rest_fraction`` of their points rest on one (``resting``), and of those, the points
    seen at least ``small_view_cos`` face-on (the mixed-pixel veil trailing behind a figure lies
    along the rays), ``small_min_points`` or more.  Each as the indices of its points."""
    out = []
    cos = view_cosine(points, normals, origin) if origin is not None and params.small_view_cos > 0 else None
    order = np.argsort(small_lab, kind="stable")
    bounds = np.searchsorted(small_lab[order], np.arange(int(small_lab.max()) + 2))
    for k in range(int(small_lab.max()) + 1):
        sel = order[bounds[k]:bounds[k + 1]]
        if len(sel) == 0 or np.mean(resting[sel]) < params.small_rest_fraction:
            continue
        if cos is not None:
            sel = sel[cos[sel] >= params.small_view_cos]
        if len(sel) >= params.small_min_points:
            out.append(np.sort(sel))
    return out


# ------------------------------------------------------------------------------------- patches
def extract_patches(points, normals, colours, frame_polygon, height: float, params: PatchParams = PatchParams(),
                    *, scan: str = "", origin=None, sensor=None, blind=None,
                    info: dict | None = None) -> list[Patch]:
    """The patches of one scan (thesis 3.3.5): ``points`` (N, 3), ``normals`` (N, 3, facing the
    scanner), ``colours`` (N, 3) uint8 or None, all in the room frame; ``frame_polygon`` (K, 2) and
    ``height`` of the room frame.  ``info``, when a dict, receives the counts, J per iteration and
    the seconds of each step.  Patches are numbered by size (0 the largest), the small ones
    (``Patch.small``) after the others."""
    t0 = time.perf_counter()
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float32)
    poly = np.asarray(frame_polygon, dtype=np.float64)
    v, f, part = room_mesh(poly, height, params.edge_m)
    vd, J = deform_room_mesh(v, f, pts, params, normals=nrm)
    t1 = time.perf_counter()
    keep, reasons = interior_mask(pts, vd, f, part, poly, height, params)
    if params.min_view_cos > 0 and origin is not None:
        grazing = keep & (view_cosine(pts, nrm, origin) < params.min_view_cos)
        reasons["grazing"] = int(np.count_nonzero(grazing))
        keep &= ~grazing
    idx = np.flatnonzero(keep)
    ip, inrm = pts[idx], nrm[idx]
    t2 = time.perf_counter()
    surfaces, members = horizontal_surfaces(ip, inrm, params) if params.separate_resting else ([], [])
    undersides, under_members = horizontal_surfaces(ip, inrm, params, facing=-1) \
        if params.separate_resting and params.cut_above_undersides else ([], [])
    cut = _RestingCut(ip, surfaces, members, params, undersides) if surfaces or undersides else None
    radii = weights = None
    centre = sensor if sensor is not None else origin
    step = 0.0
    if centre is not None and (params.range_tolerance > 0 or params.density_range_m > 0):
        rng = np.linalg.norm(ip - np.asarray(centre, dtype=np.float64).reshape(1, 3), axis=1)
        if params.range_tolerance > 0:
            step = angular_step(pts, centre)
            ray = (ip - np.asarray(centre, dtype=np.float64).reshape(1, 3)) / np.maximum(rng, 1e-9)[:, None]
            cos = np.abs(np.einsum("ij,ij->i", ray, inrm.astype(np.float64)))
            radii = np.clip(params.range_tolerance * step * rng / np.maximum(cos, params.range_min_cos),
                            params.tolerance_m, params.range_max_m)
        if params.density_range_m > 0:
            weights = (rng / params.density_range_m) ** 2
    # small things resting on a surface are kept apart from the outliers (fewer than min_points):
    # one clustering down to small_min_points; its clusters of min_points or more are the patches
    # (the same labels a clustering with min_points gives: labels are ordered by size)
    keep_small = params.small_min_points > 0 and weights is None and cut is not None

    def cluster(keep_pairs):
        lab = euclidean_clusters(ip, params.tolerance_m, params.small_min_points if keep_small else params.min_points,
                                 keep_pairs=keep_pairs, radii=radii, normals=inrm, normal_cos=params.range_normal_cos,
                                 coplanar=params.range_coplanar, weights=weights)
        if not keep_small:
            return lab, lab[:0]
        sizes = np.bincount(lab[lab >= 0])
        n_big = int(np.count_nonzero(sizes >= params.min_points))
        return np.where(lab < n_big, lab, -1), np.where(lab >= n_big, lab - n_big, -1)
    lab, small_lab = cluster(cut)
    bad = cut.structural_undersides(lab, under_members) if undersides else set()
    if bad:
        undersides = [u for k, u in enumerate(undersides) if k not in bad]
        under_members = [m for k, m in enumerate(under_members) if k not in bad]
        cut = _RestingCut(ip, surfaces, members, params, undersides) if surfaces or undersides else None
        lab, small_lab = cluster(cut)
    def recluster(sel, axis, at):                      # the clusters of ``sel`` cut by the plane x[axis] = at
        def keep(pr):
            ok = (ip[sel[pr[:, 0]], axis] - at) * (ip[sel[pr[:, 1]], axis] - at) >= 0
            return ok & cut(sel[pr]) if cut is not None else ok
        return euclidean_clusters(ip[sel], params.tolerance_m, 1, keep_pairs=keep,
                                  radii=None if radii is None else radii[sel], normals=inrm[sel],
                                  normal_cos=params.range_normal_cos, coplanar=params.range_coplanar)
    if params.valley_ratio > 0 and len(lab):
        lab = _split_at_valleys(ip, lab, params, recluster)
    seams = []
    if params.seam_min_deg > 0 and len(lab):
        lab, seams = _split_at_seams(ip, inrm, lab, params, recluster)
    if cut is not None:
        surfaces, members = cut.surfaces, cut.members
    patches = []
    for k in range(int(lab.max()) + 1 if len(lab) else 0):
        sel = np.flatnonzero(lab == k)
        g = idx[sel]
        patches.append(Patch(scan=scan, index=k, points=pts[g], normals=nrm[g],
                             colours=None if colours is None else np.asarray(colours)[g],
                             origin=None if origin is None else np.asarray(origin, dtype=np.float64).reshape(3),
                             blind=None if blind is None else np.asarray(blind, dtype=bool)[g]))
    if len(small_lab) and small_lab.max() >= 0:
        resting = cut.resting() if cut is not None else np.zeros(len(ip), dtype=bool)
        for sel in _small_resting(ip, inrm, small_lab, resting, origin, params):
            g = idx[sel]
            patches.append(Patch(scan=scan, index=len(patches), points=pts[g], normals=nrm[g],
                                 colours=None if colours is None else np.asarray(colours)[g],
                                 origin=None if origin is None else np.asarray(origin, dtype=np.float64).reshape(3),
                                 blind=None if blind is None else np.asarray(blind, dtype=bool)[g], small=True))
    for below, above in seams:                          # what a seam cut apart stays apart
        for a in set(lab[below].tolist()) - {-1}:
            for b in set(lab[above].tolist()) - {-1}:
                patches[a].apart.add((scan, b))
                patches[b].apart.add((scan, a))
    def holder(m):                                      # the patch holding most of a surface's points
        lm = lab[m]
        lm = lm[lm >= 0]
        return int(np.bincount(lm).argmax()) if len(lm) else None
    for s, m in zip(surfaces, members):
        if (k := holder(m)) is not None:
            patches[k].surfaces.append(s)
    for u, m in zip(undersides, under_members):
        if (k := holder(m)) is not None:
            patches[k].unseen_tops.append(dataclasses.replace(u, height=u.height + params.board_thickness_m))
    t3 = time.perf_counter()
    if info is not None:
        info.update({"points": int(len(pts)), "interior": int(len(idx)), **reasons,
                     "clustered": int(np.count_nonzero(lab >= 0)), "patches": len(patches),
                     "surfaces": len(surfaces), "undersides": len(undersides), "mesh_vertices": int(len(v)),
                     "mesh_faces": int(len(f)),
                     "J": J.tolist(), "max_shift_m": float(np.max(np.linalg.norm(vd - v, axis=1))),
                     "seconds_deform": round(t1 - t0, 3), "seconds_reject": round(t2 - t1, 3),
                     "seconds_cluster": round(t3 - t2, 3), "angular_step_deg": round(float(np.degrees(step)), 4)})
    return patches


def scan_patches(scan, room_from_base, frame_polygon, height: float, params: PatchParams = PatchParams(),
                 *, info: dict | None = None) -> list[Patch]:
    """:func:`extract_patches` of a :class:`~.inputs.ScanInput` whose pose in the room frame is
    ``room_from_base`` (4 x 4; = ``frame.room_from_aligned @ align.poses[k]``)."""
    T = np.asarray(room_from_base, dtype=np.float64)
    cloud = scan.cloud
    pts = apply_transform(T, cloud.points)
    nrm = transform_normals(T, np.asarray(cloud.normals, dtype=np.float32))
    origin = apply_transform(T, np.asarray(scan.origin, dtype=np.float64).reshape(1, 3))[0]
    blind = blind_edge(cloud.points, params.blind_margin_deg) if params.blind_margin_deg > 0 else None
    out = extract_patches(pts, nrm, cloud.colors, frame_polygon, height, params, scan=scan.name, origin=origin,
                          sensor=T[:3, 3].copy(), blind=blind, info=info)
    if params.view_az_deg > 0 and out:
        view = ScanView.from_scan(cloud.points, T, params.view_az_deg, params.view_el_deg)
        for p in out:
            p.view = view
    return out


def blind_edge(base_points, margin_deg: float = 1.0, quantile: float = 5e-4) -> np.ndarray:
    """Which points of a scan (in its own base frame: origin on the rotation axis, Z along it) lie
    at the lower edge of the scanner's field of view: elevation within ``margin_deg`` of the lowest
    elevation seen (its ``quantile``: the floor seen all around at the edge of the field of view
    forms a full ring there, a stray return below it does not move it).  Everything below such a
    point, at the same plan position, is steeper still and was never seen."""
    p = np.asarray(base_points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    return el <= float(np.quantile(el, quantile)) + float(margin_deg)
