"""Closed triangle mesh of one reconstructed object: iso-surface of a sum of Gaussian kernels.

Thesis 3.3.8 "Textured Mesh and Collision Shape Generation for Objects" (objects are the patch
clusters of 3.3.6; 3.3.9 discusses the results).  The thesis ignores the normals, places a
Gaussian kernel at every point (Eq. 3.17-3.18)::

    d(p) = sum_i w_i(p),   w_i(p) = exp(-|p_i - p|^2 / sigma^2),   sigma = 2 cm, cut at 3 sigma,

extracts a triangle mesh from an iso-surface of ``d`` ("like metaballs", marching cubes) and
takes the vertex normals as ``-grad d / |grad d|``.  Here, in order:

1. **Object space** (:func:`object_frame`): the origin is the centre of the minimum-area
   rectangle around the points' footprint (XY convex hull, rotating calipers) at the height of
   the object's bottom (:func:`object_bottom`); X runs along the rectangle's longer side.  The
   pose (object -> room) is then a yaw and a translation, and boxes axis-aligned in object space
   hug the object.  When the rectangle along the room frame's axes is at most ``axis_slack``
   bigger, it is taken instead (:func:`footprint_rectangle`): furniture mostly stands along the
   walls, and a footprint with a corner no scan saw tilts the smallest rectangle (a fridge in a
   corner came out turned 44°, its boxes bulging into the counter beside it).
2. **Field** (:func:`kernel_field`): the kernel sum on a regular grid of spacing
   ``voxel_sigmas * sigma`` (1 cm) around the points, every point splatted into the voxels within
   its cut-off.  The kernel factorises per axis, so a point's weights are the outer product of
   three short 1-D Gaussians (the cut is the cube of half-edge 3 sigma; its corners beyond the
   sphere carry less than exp(-9) = 1.2e-4 of a point's peak), vectorised over chunks of points
   and summed with ``numpy.bincount``.  Points falling into one cell of ``voxel / merge_fraction``
   are first merged into their weighted mean with the summed weight (a close-range scan has
   millimetre spacing: its many points then cost what a far one's do; the field moves by a few
   per cent of a kernel at most).
3. **Density normalisation** (beyond the thesis, ``normalise_density``): each kernel is weighted
   by ``1 / max(rho_i pi sigma^2, density_floor * median)``, ``rho_i pi sigma^2`` being the field
   a flat sheet of point ``i``'s local density produces (:func:`sheet_density`: the plain field
   and its gradient at the point give the local density *and* the distance to the sheet's edge,
   so edge points are not mistaken for sparse ones).  The weighted field is then ~1 on every
   scanned surface whatever the scanner's distance and incidence angle; the thesis' plain sum
   with one iso level lets parts scanned at a quarter of the density (far, grazing) fall apart
   and puts denser parts' surfaces farther out.  The floor keeps isolated stray points from being
   boosted into blobs of their own.
4. **Iso level** ``iso_level = 0.5`` of that sheet field: at the straight edge of a sheet of
   points the field is exactly half the sheet value, so a sheet's outline is reproduced without
   shrinking or growing, and a gap narrower than about sigma between two sheets closes.  Around a
   sheet the iso-surface is a closed slab reaching ``sigma sqrt(ln(1 / iso_level))`` (0.83 sigma)
   to either side, so a part seen from one side only (a desk top seen from above) stays a closed
   slab instead of a hole-riddled sheet.
5. **Inward offset** (beyond the thesis, ``offset_inward``; needs normals): the kernels are placed
   that 0.83 sigma *behind* their points (against the normal, which faces the scanner, i.e. out
   of the object), so the slab's outer face lies on the scanned surface and its thickness is
   behind it, where the material is.  Without it every seen face grows outwards by 0.83 sigma
   (1.7 cm), and objects standing on one another (a vase on a desk top) start the simulation
   interpenetrating by that much.
6. **Interior fill** (beyond the thesis, ``fill_interior``): the iso-surface of the kernels alone
   is a thin shell around the *seen* surfaces; a box seen from three sides would be a hollow cup.
   Space is therefore classified: voxels inside the convex hull of the points are solid unless
   *carved* as seen-free.  Rays leave one surface sample per occupied voxel along its normal and
   along ``carve_rays`` directions tilted ``carve_cone_deg`` around it, start where the ray leaves
   its own shell, and carve until they meet another shell, leave the hull, or run
   ``carve_max_m``.  Only samples at least ``carve_min_edge_sigmas`` inside their sheet's edge and
   whose normals agree over 3 x 3 x 3 voxels (``carve_min_coherence``, the norm of the mean unit
   normal) cast rays: estimated normals are unreliable at edges and on noisy grazing returns, and
   one wrong normal carves a tunnel through the unseen inside of a solid.  A voxel crossed by
   ``carve_min_rays`` rays is carved, the carved set is dilated by ``carve_dilate_voxels`` (rays
   are one voxel thin), the solid region is opened by ``open_voxels`` (thin unknown slivers
   between rays go) and joined to the kernel field (``max`` of the field and the solid mask
   smoothed by one voxel, whose 0.5 level is the mask's boundary).  A box becomes solid; the knee
   space of a desk, seen through its front, stays mostly empty.  Without this the mesh is the
   thesis' shell.
7. **Bottom**: the field is zeroed below the object's bottom (the ``bottom_rank``-th lowest point,
   robust to a few stray low returns, and unlike a percentile still at the feet of a desk whose
   legs hold few of its points), and vertices below it are clamped onto it, so the object stands
   flat on its support.
8. **Marching cubes** (``skimage.measure.marching_cubes``, Lewiner) on the zero-bordered grid:
   the surface is closed by construction and oriented outwards (towards decreasing field).
   Components with less than ``min_component_fraction`` of the largest one's area (stray blobs)
   are dropped; holes (none are expected) are filled and the winding is made consistent with
   trimesh, which checks ``is_watertight`` / ``is_winding_consistent``.
9. **Simplification** (:func:`simplify_mesh`) to a triangle budget by quadric edge collapse
   (open3d's ``simplify_quadric_decimation``; not pymeshlab, after which a process can no longer
   load Blender, and reconstruction shares processes with Blender); a result that is no longer
   watertight is retried with 1.5x and 2.5x the budget, at last the unsimplified mesh is kept.
   Budget: ``triangles_per_m2`` of surface clamped to ``[min_triangles, max_triangles]``.  A
   standalone headset's browser rendering at 72 fps handles a few hundred thousand triangles per
   frame including the shadow-map pass, which draws every shadow-casting triangle a second time,
   so about 150 k triangles of scene; with ~20 objects per room (the thesis' rooms have 3-14)
   beside the room shell, 6000 triangles per object keeps the whole scene within that, and
   quadric decimation keeps flat faces flat and edges sharp at that budget.
10. **Normals**: ``-grad d / |grad d|`` of the field the surface was extracted from (central
    differences on the grid, trilinearly interpolated at the final vertices); where the gradient
    vanishes or points inwards (flat bottoms, faces of the fill) the mesh's area-weighted vertex
    normal is used.

Parameters (:class:`MeshParams`, thesis values as defaults where the thesis gives one)
--------------------------------------------------------------------------------------
``sigma_m`` = 0.02 -- kernel standard deviation (m), the thesis' value from the LRF's error model.
``cutoff_sigmas`` = 3.0 -- kernels are cut at this many sigma (thesis).
``voxel_sigmas`` = 0.5 -- grid spacing in sigma (1 cm): two samples per sigma, enough for
marching cubes to follow a surface whose smallest feature is about sigma.
``merge_fraction`` = 1.0 -- points are merged in cells of ``voxel / merge_fraction`` (0: never).
``iso_level`` = 0.5 -- iso level as a fraction of the sheet field (4.).
``normalise_density`` = True, ``density_floor`` = 0.25 -- density normalisation (3.) and the
smallest density, as a fraction of the median, a point is weighted by.
``offset_inward`` = True -- the inward offset (5.).
``fill_interior`` = True, ``carve_rays`` = 8, ``carve_cone_deg`` = 35.0, ``carve_max_m`` = 1.0,
``carve_min_edge_sigmas`` = 1.0, ``carve_min_coherence`` = 0.9, ``carve_min_rays`` = 1,
``carve_dilate_voxels`` = 1, ``open_voxels`` = 2 -- interior fill and free-space carving (6.).
``bottom_rank`` = 20 -- the object's bottom is its 20th-lowest point (7.); ``axis_slack`` = 0.25 --
the room's axes for the object frame when their rectangle is at most 25 % bigger (1.).
``min_component_fraction`` = 0.05 -- smaller components are dropped (8.).
``max_triangles`` = 6000, ``min_triangles`` = 800, ``triangles_per_m2`` = 4000.0 -- the triangle
budget (9.).
``chunk_points`` = 2048 -- points splatted per vectorised chunk (memory ~ chunk x 13^3 x 16 bytes).
``max_grid_cells`` = 400 000 -- the grid is coarsened for large objects so it holds at most this
many voxels (a desk pair at σ/2 would take 1.2 M; time and memory grow with the voxels).

API
---
``object_frame(points, params) -> ObjectFrame`` (yaw, location, footprint size; ``to_local``,
``to_world``); ``min_area_rectangle(points_xy) -> (centre, angle, size)``;
``kernel_field(points, params, *, weights=None, origin=None, shape=None) -> KernelField``;
``sheet_density(points, normals, params, ...)``; ``reconstruct_mesh(points, normals, params) ->
ObjectMesh`` (points and normals in object space): vertices, faces, vertex normals, metrics
(seconds per step, triangle counts before / after simplification, watertightness, volume, area);
``simplify_mesh(vertices, faces, target_faces) -> (vertices, faces, method)``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError

from ..geometry import convex_hull_2d

__all__ = ["MeshParams", "ObjectFrame", "KernelField", "ObjectMesh", "object_frame", "object_bottom",
           "footprint_rectangle", "min_area_rectangle",
           "sheet_density", "kernel_field", "reconstruct_mesh", "simplify_mesh"]


@dataclass(frozen=True)
class MeshParams:
    """Settings of the object mesh (thesis 3.3.8); see the module docstring for each one."""

    sigma_m: float = 0.02
    cutoff_sigmas: float = 3.0
    voxel_sigmas: float = 0.5
    iso_level: float = 0.5
    normalise_density: bool = True
    density_floor: float = 0.25
    offset_inward: bool = True
    fill_interior: bool = True
    carve_rays: int = 8
    carve_cone_deg: float = 35.0
    carve_max_m: float = 1.0
    carve_min_edge_sigmas: float = 1.0
    carve_min_coherence: float = 0.9
    carve_min_rays: int = 1
    carve_dilate_voxels: int = 1
    open_voxels: int = 2
    bottom_rank: int = 20
    axis_slack: float = 0.25
    min_component_fraction: float = 0.05
    merge_fraction: float = 1.0
    max_triangles: int = 6000
    min_triangles: int = 800
    triangles_per_m2: float = 4000.0
    chunk_points: int = 2048
    max_grid_cells: int = 400_000

    def __post_init__(self):
        for name in ("sigma_m", "cutoff_sigmas", "voxel_sigmas", "carve_max_m", "triangles_per_m2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MeshParams.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.iso_level < 1:
            raise ValueError(f"MeshParams.iso_level must be in (0, 1), got {self.iso_level}")
        if not 0 <= self.density_floor <= 1:
            raise ValueError(f"MeshParams.density_floor must be in [0, 1], got {self.density_floor}")
        if self.bottom_rank < 1:
            raise ValueError(f"MeshParams.bottom_rank must be >= 1, got {self.bottom_rank}")
        if self.min_triangles < 4 or self.max_triangles < self.min_triangles:
            raise ValueError("MeshParams needs 4 <= min_triangles <= max_triangles")

    @property
    def voxel_m(self) -> float:
        return self.sigma_m * self.voxel_sigmas

    @property
    def cutoff_m(self) -> float:
        return self.sigma_m * self.cutoff_sigmas

    @property
    def surface_offset_m(self) -> float:
        """Distance of the iso-surface from a flat sheet of points: sigma sqrt(ln(1 / iso))."""
        return self.sigma_m * math.sqrt(math.log(1.0 / self.iso_level))


# ------------------------------------------------------------------------------- object frame
@dataclass(frozen=True)
class ObjectFrame:
    """Object space of one object: ``world = Rz(yaw) @ local + location``.

    ``location``: bottom centre (room frame); ``yaw`` (radians, in (-pi/2, pi/2]): heading of the
    object's X axis (the footprint rectangle's longer side); ``size_xy``: the footprint rectangle's
    edges along the object's X and Y.
    """

    yaw: float
    location: tuple[float, float, float]
    size_xy: tuple[float, float]

    @property
    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def quaternion(self) -> tuple[float, float, float, float]:
        return (math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2))

    def to_local(self, points) -> np.ndarray:
        """Room-frame points (N, 3) -> object space."""
        return (np.asarray(points, np.float64) - np.asarray(self.location)) @ self.rotation

    def to_world(self, points) -> np.ndarray:
        """Object-space points (N, 3) -> room frame."""
        return np.asarray(points, np.float64) @ self.rotation.T + np.asarray(self.location)

    def rotate_to_local(self, directions) -> np.ndarray:
        return np.asarray(directions, np.float64) @ self.rotation


def min_area_rectangle(points_xy) -> tuple[np.ndarray, float, np.ndarray]:
    """Minimum-area rectangle around 2-D points (rotating calipers over the convex hull's edges).

    Returns ``(centre (2,), angle, size (2,))``: the rectangle's first axis is at ``angle``
    (radians) and has length ``size[0] >= size[1]``; ``angle`` in (-pi/2, pi/2].
    """
    p = np.asarray(points_xy, np.float64)[:, :2]
    if len(p) > 64:      # the hull's vertices first (qhull), then the shared helper's ordering
        try:
            p = p[ConvexHull(p).vertices]
        except (QhullError, ValueError):
            pass
    h = convex_hull_2d(p)
    if len(h) < 3:
        lo, hi = p.min(axis=0), p.max(axis=0)
        size = np.maximum(hi - lo, 0.0)
        angle = 0.0 if size[0] >= size[1] else math.pi / 2
        return (lo + hi) / 2, angle, np.sort(size)[::-1]
    e = np.roll(h, -1, axis=0) - h
    ang = np.arctan2(e[:, 1], e[:, 0]) % (math.pi / 2)
    ang = np.unique(np.round(ang, 12))
    c, s = np.cos(ang), np.sin(ang)
    u = h @ np.stack([c, s])               # (H, A): coordinates along each candidate axis
    v = h @ np.stack([-s, c])
    area = (u.max(0) - u.min(0)) * (v.max(0) - v.min(0))
    k = int(np.argmin(area))
    a = float(ang[k])
    su, sv = float(u[:, k].max() - u[:, k].min()), float(v[:, k].max() - v[:, k].min())
    cu, cv = float(u[:, k].max() + u[:, k].min()) / 2, float(v[:, k].max() + v[:, k].min()) / 2
    centre = np.array([cu * math.cos(a) - cv * math.sin(a), cu * math.sin(a) + cv * math.cos(a)])
    if sv > su:
        a += math.pi / 2
        su, sv = sv, su
    a = math.atan2(math.sin(a), math.cos(a))
    if a <= -math.pi / 2 + 1e-12:
        a += math.pi
    elif a > math.pi / 2:
        a -= math.pi
    return centre, a, np.array([su, sv])


def footprint_rectangle(points_xy, axis_slack: float = 0.0) -> tuple[np.ndarray, float, np.ndarray]:
    """:func:`min_area_rectangle`, or the rectangle along the room frame's axes when its area is at
    most ``axis_slack`` (a fraction) bigger; the same ``(centre, angle, size)``."""
    p = np.asarray(points_xy, np.float64)[:, :2]
    centre, angle, size = min_area_rectangle(p)
    lo, hi = p.min(axis=0), p.max(axis=0)
    ext = hi - lo
    if axis_slack > 0 and float(np.prod(ext)) <= (1.0 + axis_slack) * float(np.prod(size)):
        angle = 0.0 if ext[0] >= ext[1] else math.pi / 2
        return (lo + hi) / 2, angle, np.sort(ext)[::-1]
    return centre, angle, size


def object_bottom(points, params: MeshParams = MeshParams()) -> float:
    """Height of the object's bottom: the ``bottom_rank``-th lowest point (robust to a few stray
    low returns, and unlike a percentile it stays at the feet of a desk whose legs hold few
    points)."""
    z = np.asarray(points, np.float64)[:, 2]
    k = min(params.bottom_rank, len(z)) - 1
    return float(np.partition(z, k)[k])


def object_frame(points, params: MeshParams = MeshParams()) -> ObjectFrame:
    """Object space of a point set (room frame): bottom centre of the minimum-area footprint
    rectangle, X along its longer side (see the module docstring, 1.)."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"an object needs at least 4 points (N, 3), got shape {p.shape}")
    centre, angle, size = footprint_rectangle(p[:, :2], params.axis_slack)
    bottom = object_bottom(p, params)
    return ObjectFrame(yaw=float(angle), location=(float(centre[0]), float(centre[1]), bottom),
                       size_xy=(float(size[0]), float(size[1])))


# ------------------------------------------------------------------------------------ the field
def _edge_table():
    """r(u) = exp(-u^2) / (sqrt(pi) erfc(-u)) on a grid of u (see :func:`sheet_density`)."""
    from scipy.special import erfc

    u = np.linspace(-1.5, 4.0, 1101)
    r = np.exp(-u * u) / (math.sqrt(math.pi) * erfc(-u))
    return u, r, erfc


def sheet_density(points, normals, params: MeshParams = MeshParams(), *, origin=None,
                  shape=None, return_edge_distance: bool = False):
    """Per point, the plain field a flat sheet of the point's local density would produce
    (``rho pi sigma^2``), corrected for the point's distance to the sheet's edge.

    The plain field ``D0 = d(p_i)`` and its gradient give the kernel-weighted first moment of the
    neighbours, ``D1 = sigma^2 / 2 grad d(p_i)``, of which the part in the surface's tangent
    plane (``normals``; all of it without) is used.  For a point at ``u`` sigma inside the
    straight edge of a sheet of density ``rho``: ``D0 = rho pi sigma^2 erfc(-u) / 2`` and
    ``|D1| / (sigma D0) = exp(-u^2) / (sqrt(pi) erfc(-u))``; the second gives ``u``, the first
    then ``rho pi sigma^2``.  A plain neighbour count halves at an edge; normalising by it would
    boost the edges and grow every sheet by about half a sigma.  With
    ``return_edge_distance``: ``(density, u)``, ``u`` the estimated distance to the nearest edge
    in sigma (large inside a sheet, ~0 on its edge, negative beyond).
    """
    p = np.asarray(points, np.float64)
    plain = kernel_field(p, params, weights=np.ones(len(p)), origin=origin, shape=shape)
    h = plain.spacing
    d0 = _trilinear(plain.values, plain.origin, h, p)
    grad = np.stack(np.gradient(plain.values, h), axis=-1)
    d1 = _trilinear(grad, plain.origin, h, p) * (params.sigma_m ** 2 / 2)
    if normals is not None:
        n = np.asarray(normals, np.float64)
        d1 = d1 - np.einsum("ij,ij->i", d1, n)[:, None] * n
    ratio = np.linalg.norm(d1, axis=1) / np.maximum(d0 * params.sigma_m, 1e-300)
    u_tab, r_tab, erfc = _edge_table()
    # r decreases with u: interpolate on the reversed table; clamp to the table's range
    u = np.interp(ratio, r_tab[::-1], u_tab[::-1])
    dens = 2.0 * d0 / erfc(-u)
    return (dens, u) if return_edge_distance else dens


@dataclass
class KernelField:
    """The field on a grid: ``values[i, j, k]`` at ``origin + (i, j, k) * spacing``.

    ``weights``: the per-point kernel weights used (1 for the thesis' plain sum);
    ``sheet_value``: the field a flat sheet of points produces, the unit of
    ``MeshParams.iso_level`` (1 for density-normalised weights; :func:`reconstruct_mesh` sets the
    median sheet density for the plain sum).
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float
    weights: np.ndarray
    sheet_value: float

    def centres(self, idx) -> np.ndarray:
        return self.origin + np.asarray(idx, np.float64) * self.spacing


def kernel_field(points, params: MeshParams = MeshParams(), *, weights=None, origin=None,
                 shape=None) -> KernelField:
    """Sum of Gaussian kernels (Eq. 3.17-3.18) at the points, on a grid (see module docstring, 2.-3.).

    ``weights``: per-point kernel weights (default 1: the thesis' plain sum);
    ``origin``/``shape``: the grid (default: the points' bounds padded by the cut-off + 2 voxels).
    """
    p = np.asarray(points, np.float64)
    h, sigma = params.voxel_m, params.sigma_m
    sheet = 1.0
    if weights is None:
        weights = np.ones(len(p))
    weights = np.asarray(weights, np.float64)
    pad = params.cutoff_m + 2 * h
    if origin is None:
        origin = p.min(axis=0) - pad
    origin = np.asarray(origin, np.float64)
    if shape is None:
        shape = tuple(int(x) for x in np.ceil((p.max(axis=0) + pad - origin) / h) + 1)
    shape = tuple(int(s) for s in shape)
    q_all, w_all = _merge_points(p, weights, origin, h / params.merge_fraction) \
        if params.merge_fraction > 0 else (p, weights)
    r = int(math.ceil(params.cutoff_m / h))
    offs = np.arange(-r, r + 1)
    acc = np.zeros(int(np.prod(shape)), np.float64)
    strides = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    shape_a = np.array(shape, np.int64)
    cut2 = params.cutoff_m ** 2
    inv_s2 = 1.0 / sigma ** 2
    for s in range(0, len(q_all), params.chunk_points):
        q = q_all[s:s + params.chunk_points]
        wq = w_all[s:s + params.chunk_points]
        base = np.rint((q - origin) / h).astype(np.int64)                   # (M, 3)
        idx = base[:, :, None] + offs[None, None, :]                        # (M, 3, R)
        d = origin[None, :, None] + idx * h - q[:, :, None]                 # (M, 3, R)
        d2 = d * d
        g = np.exp(-d2 * inv_s2) * (d2 <= cut2)                             # 1-D kernels, cut per axis
        valid = (idx >= 0) & (idx < shape_a[None, :, None])
        g *= valid
        idx = np.clip(idx, 0, shape_a[None, :, None] - 1) * strides[None, :, None]
        w = (wq[:, None, None, None] * g[:, 0, :, None, None] * g[:, 1, None, :, None]
             * g[:, 2, None, None, :])                                      # (M, R, R, R)
        flat = idx[:, 0, :, None, None] + idx[:, 1, None, :, None] + idx[:, 2, None, None, :]
        acc += np.bincount(flat.ravel(), weights=w.ravel(), minlength=acc.size)
        del w, flat
    return KernelField(values=acc.reshape(shape), origin=origin, spacing=h, weights=weights,
                       sheet_value=sheet)


def _merge_points(points, weights, origin, cell: float):
    """Points falling into one ``cell`` (a fraction of a voxel) merged into their weighted mean
    with the summed weight: the kernel sum moves by at most (cell / sigma)^2 / 8 relative, and a
    close-range scan (millimetre spacing) costs what a far one does."""
    key = np.floor((points - origin) / cell).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    if len(uniq) == len(points):
        return points, weights
    wsum = np.bincount(inv, weights=weights)
    safe = np.where(wsum > 0, wsum, 1.0)
    pos = np.stack([np.bincount(inv, weights=weights * points[:, k]) for k in range(3)], 1) / safe[:, None]
    return pos, wsum


def _trilinear(grid: np.ndarray, origin, spacing, pts) -> np.ndarray:
    """Trilinear interpolation of ``grid`` (X, Y, Z[, C]) at points (N, 3); clamped at the edges."""
    f = (np.asarray(pts, np.float64) - origin) / spacing
    shape = np.array(grid.shape[:3])
    f = np.clip(f, 0, shape - 1.000001)
    i0 = np.floor(f).astype(np.int64)
    t = f - i0
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((t[:, 0] if dx else 1 - t[:, 0]) * (t[:, 1] if dy else 1 - t[:, 1])
                     * (t[:, 2] if dz else 1 - t[:, 2]))
                v = grid[i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz]
                out = out + (w[:, None] * v if v.ndim == 2 else w * v)
    return out


# ----------------------------------------------------------------------------- interior fill
def _hull_mask(points, origin, spacing, shape) -> np.ndarray:
    """Voxels whose centres lie inside the convex hull of the points.

    The hull is convex, so each vertical column of voxels meets it in one interval: its ends are
    the tightest of the facet planes facing up and down over the column's (x, y), and vertical
    facets bound the columns themselves.
    """
    mask = np.zeros(shape, bool)
    try:
        eq = ConvexHull(points).equations              # a x + b y + c z + d <= 0 inside
    except (QhullError, ValueError):
        return mask
    x = origin[0] + np.arange(shape[0]) * spacing
    y = origin[1] + np.arange(shape[1]) * spacing
    z = origin[2] + np.arange(shape[2]) * spacing
    X, Y = np.meshgrid(x, y, indexing="ij")
    xy = np.stack([X.ravel(), Y.ravel()], 1)
    lin = xy @ eq[:, :2].T + eq[:, 3]                  # (C, F)
    c = eq[:, 2]
    eps = 1e-9
    up, down, flat = c > eps, c < -eps, np.abs(c) <= eps
    zhi = np.min(-lin[:, up] / c[up], axis=1) if up.any() else np.full(len(xy), np.inf)
    zlo = np.max(-lin[:, down] / c[down], axis=1) if down.any() else np.full(len(xy), -np.inf)
    ok = np.all(lin[:, flat] <= eps, axis=1) if flat.any() else np.ones(len(xy), bool)
    inside = (z[None, :] >= zlo[:, None]) & (z[None, :] <= zhi[:, None]) & ok[:, None]
    return inside.reshape(shape)


def _ray_directions(normals, n_tilted: int, cone_deg: float) -> np.ndarray:
    """(S, 1 + n_tilted, 3): each normal and ``n_tilted`` directions at ``cone_deg`` around it."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    if n_tilted <= 0:
        return n[:, None, :]
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(n, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    phi = 2 * math.pi * np.arange(n_tilted) / n_tilted
    ca, sa = math.cos(math.radians(cone_deg)), math.sin(math.radians(cone_deg))
    tilted = (ca * n[:, None, :] + sa * (np.cos(phi)[None, :, None] * u[:, None, :]
                                         + np.sin(phi)[None, :, None] * v[:, None, :]))
    return np.concatenate([n[:, None, :], tilted], axis=1)


def _carve(shell: np.ndarray, hull: np.ndarray, points, normals, origin, spacing,
           params: MeshParams) -> np.ndarray:
    """Seen-free voxels: rays from one surface sample per occupied voxel (see module docstring, 5.)."""
    shape = np.array(shell.shape)
    key = np.floor((points - origin) / spacing).astype(np.int64)
    flat = np.ravel_multi_index(key.T, shell.shape)
    uniq, inv = np.unique(flat, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    start = np.stack([np.bincount(inv, weights=points[:, k]) for k in range(3)], 1) / cnt[:, None]
    nsum = np.stack([np.bincount(inv, weights=normals[:, k]) for k in range(3)], 1)
    # Normal coherence over the 3 x 3 x 3 voxels around each sample: |mean of the unit normals|.
    # Edges, corners and noisy grazing returns have incoherent (estimated) normals, and one
    # wrong normal would carve a tunnel through the unseen inside of a solid.
    grids = np.zeros((4,) + shell.shape, np.float32)
    for k in range(3):
        grids[k].ravel()[uniq] = nsum[:, k]
    grids[3].ravel()[uniq] = cnt
    box = [ndimage.uniform_filter(g, size=3, mode="constant") for g in grids]
    coh = (np.sqrt(sum(b.ravel()[uniq] ** 2 for b in box[:3])) / np.maximum(box[3].ravel()[uniq], 1e-12))
    ok = (np.linalg.norm(nsum, axis=1) > 1e-9) & (coh >= params.carve_min_coherence)
    start, nsum = start[ok], nsum[ok]
    dirs = _ray_directions(nsum, params.carve_rays, params.carve_cone_deg)      # (S, D, 3)
    D = dirs.shape[1]
    o = np.repeat(start, D, axis=0)
    d = dirs.reshape(-1, 3)
    step = spacing
    n_steps = int(math.ceil(params.carve_max_m / step)) + 1
    shell_f, hull_f = shell.ravel(), hull.ravel()
    hits = np.zeros(shell.size, np.int32)
    stride = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    exited = np.zeros(len(o), bool)
    active = np.arange(len(o))
    for k in range(n_steps):
        if not len(active):
            break
        vi = np.rint((o[active] + (k * step) * d[active] - origin) / spacing).astype(np.int64)
        inside = np.all((vi >= 0) & (vi < shape), axis=1)
        fl = np.clip(vi, 0, shape - 1) @ stride
        occ = shell_f[fl] & inside
        inh = hull_f[fl] & inside
        ex = exited[active] | ~occ
        # leave the own shell first, then carve until another shell, the hull's end or the grid's
        stop = ex & (occ | ~inh)
        carve = ex & ~stop
        np.add.at(hits, fl[carve], 1)
        exited[active] = ex
        # rays still inside their own shell after 3 sigma never leave it: drop them too
        keep = ~stop & (ex | (k * step < params.cutoff_m))
        active = active[keep]
    carved = (hits >= params.carve_min_rays).reshape(shell.shape)
    if params.carve_dilate_voxels > 0:      # rays are one voxel thin: close the gaps between them
        carved = ndimage.binary_dilation(carved, iterations=params.carve_dilate_voxels) & ~shell
    return carved


# ------------------------------------------------------------------------------------ the mesh
@dataclass
class ObjectMesh:
    """A closed, outward-oriented triangle mesh in object space.

    ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64, ``normals`` (V, 3) unit vertex normals
    from the field's gradient; ``metrics``: seconds per step, triangle counts, checks.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    metrics: dict = field(default_factory=dict)


def _triangle_budget(area: float, params: MeshParams) -> int:
    return int(min(params.max_triangles, max(params.min_triangles, round(area * params.triangles_per_m2))))


def _clean(mesh, min_fraction: float):
    """Drop small components, fill holes, make the winding consistent and outward."""
    import trimesh

    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        areas = np.array([p.area for p in parts])
        parts = [p for p, a in zip(parts, areas) if a >= min_fraction * areas.max()]
        mesh = trimesh.util.concatenate(parts)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return mesh


def simplify_mesh(vertices, faces, target_faces: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Quadric edge-collapse decimation to about ``target_faces`` triangles (open3d).

    Not pymeshlab: a process that imported pymeshlab can no longer load Blender (two Embree
    builds), and reconstruction and the Blender runtime share processes (the demo, the add-on).
    Returns ``(vertices, faces, method)``.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) <= target_faces:
        return v, f, "none"
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    m = m.simplify_quadric_decimation(int(target_faces))
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64), "open3d"


def reconstruct_mesh(points, normals=None, params: MeshParams = MeshParams()) -> ObjectMesh:
    """Closed mesh of an object's points (object space, Z up; see the module docstring).

    ``normals`` (N, 3), facing the scanner that saw each point, give the tangent planes of the
    density estimate, the inward offset (5.) and the free-space carving of the interior fill
    (6.); without them the kernels sit on the points and the whole convex hull is filled.
    Raises ValueError for fewer than 4 points or a field that never reaches the iso level.
    """
    import trimesh
    from skimage.measure import marching_cubes

    times: dict[str, float] = {}
    t0 = time.perf_counter()
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"an object needs at least 4 points (N, 3), got shape {p.shape}")
    bottom = object_bottom(p, params)
    # a coarser grid for large objects: at most ``max_grid_cells`` voxels (time and memory are linear
    # in them; a 2.4 m desk pair at σ/2 would be 1.2 M)
    ext = np.ptp(p, axis=0) + 2 * (params.cutoff_m + params.voxel_m)
    h_cap = float(np.prod(ext) / params.max_grid_cells) ** (1.0 / 3.0)
    if h_cap > params.voxel_m:
        params = dataclasses.replace(params, voxel_sigmas=h_cap / params.sigma_m)
    h = params.voxel_m
    pad = params.cutoff_m + 2 * h
    # Put a voxel layer exactly on the bottom so that zeroing below it cuts the field there.
    lo = p.min(axis=0) - pad
    lo[2] = bottom - h * math.ceil((bottom - lo[2]) / h)
    n_unit = None
    if normals is not None and len(normals) == len(p):
        n = np.asarray(normals, np.float64)
        nn = np.linalg.norm(n, axis=1, keepdims=True)
        n_unit = np.where(nn > 1e-12, n / np.maximum(nn, 1e-12), 0.0)
    kernels_at = p
    if params.offset_inward and n_unit is not None:
        kernels_at = p - params.surface_offset_m * n_unit
    shape = tuple(int(x) for x in np.ceil((p.max(axis=0) + pad - lo) / h) + 1)
    dens, edge_u = sheet_density(p, n_unit, params, origin=lo, shape=shape, return_edge_distance=True)
    med = float(np.median(dens))
    if params.normalise_density:
        weights, sheet = 1.0 / np.maximum(dens, params.density_floor * med), 1.0
    else:
        weights, sheet = np.ones(len(p)), med
    fld = kernel_field(kernels_at, params, weights=weights, origin=lo, shape=shape)
    fld.sheet_value = sheet
    times["field_s"] = time.perf_counter() - t0
    iso = params.iso_level
    values = fld.values / fld.sheet_value
    k_bottom = int(round((bottom - fld.origin[2]) / h))

    t1 = time.perf_counter()
    filled_fraction = 0.0
    if params.fill_interior:
        shell = values >= iso
        hull = _hull_mask(p, fld.origin, h, values.shape)
        if n_unit is not None:
            src = edge_u >= params.carve_min_edge_sigmas
            carved = _carve(shell, hull, p[src], n_unit[src], fld.origin, h, params)
        else:
            carved = np.zeros_like(hull)
        solid = hull & ~carved
        if params.open_voxels > 0:
            st = ndimage.generate_binary_structure(3, 1)
            solid = ndimage.binary_opening(solid, st, iterations=params.open_voxels)
        filled_fraction = float(solid.sum() / max(hull.sum(), 1))
        values = np.maximum(values, ndimage.gaussian_filter(solid.astype(np.float32), 1.0))
    values[:, :, :k_bottom] = 0.0
    values[[0, -1], :, :] = 0.0
    values[:, [0, -1], :] = 0.0
    values[:, :, -1] = 0.0
    times["fill_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    if not values.max() > iso:
        raise ValueError("the kernel field never reaches the iso level: too few points for a surface")
    verts, faces, _, _ = marching_cubes(values, level=iso, spacing=(h, h, h),
                                        gradient_direction="descent", allow_degenerate=False)
    verts = verts + fld.origin
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh = _clean(mesh, params.min_component_fraction)
    mc_faces = len(mesh.faces)
    times["marching_cubes_s"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    target = _triangle_budget(float(mesh.area), params)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    method = "none"
    out = mesh
    for tgt in (target, int(target * 1.5), int(target * 2.5)):
        sv, sf, method = simplify_mesh(v, f, tgt)
        cand = _clean(trimesh.Trimesh(sv, sf, process=False), params.min_component_fraction)
        if cand.is_watertight and cand.is_winding_consistent and cand.volume > 0:
            out = cand
            break
    else:
        method = "none (simplified meshes were not watertight)"
    times["simplify_s"] = time.perf_counter() - t3

    t4 = time.perf_counter()
    vv = np.asarray(out.vertices, np.float64).copy()
    vv[:, 2] = np.maximum(vv[:, 2], bottom)
    out = trimesh.Trimesh(vv, np.asarray(out.faces), process=False)
    grad = np.stack(np.gradient(values, h), axis=-1)
    g = _trilinear(grad, fld.origin, h, vv)
    nrm = -g
    gn = np.linalg.norm(nrm, axis=1)
    mesh_n = np.asarray(out.vertex_normals, np.float64)
    use_field = (gn > 1e-6) & (np.einsum("ij,ij->i", nrm, mesh_n) > 0.0)
    nrm = np.where(use_field[:, None], nrm / np.maximum(gn, 1e-12)[:, None], mesh_n)
    times["normals_s"] = time.perf_counter() - t4
    times["total_s"] = time.perf_counter() - t0

    metrics = {
        "points": int(len(p)),
        "grid_shape": [int(s) for s in values.shape],
        "voxel_m": h,
        "iso_level": iso,
        "filled_fraction_of_hull": filled_fraction,
        "triangles_marching_cubes": int(mc_faces),
        "triangle_budget": int(target),
        "triangles": int(len(out.faces)),
        "vertices": int(len(out.vertices)),
        "simplification": method,
        "watertight": bool(out.is_watertight),
        "winding_consistent": bool(out.is_winding_consistent),
        "volume_m3": float(out.volume) if out.is_watertight else float("nan"),
        "area_m2": float(out.area),
        "normals_from_field_fraction": float(use_field.mean()) if len(use_field) else 0.0,
        "seconds": {k: round(v_, 4) for k, v_ in times.items()},
    }
    return ObjectMesh(vertices=np.asarray(out.vertices, np.float64), faces=np.asarray(out.faces, np.int64),
                      normals=nrm, metrics=metrics)
