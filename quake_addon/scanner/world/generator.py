"""Virtual room generator: a room spec becomes a triangle world with ground truth.

The stand-in for the thesis' real rooms (3.3.9, Table 3.4): :func:`build_room`
turns a :class:`~.roomspec.RoomSpec` into a :class:`VirtualRoom`, one
triangle soup (room shell with windows, recesses and wall patches; ceiling
light housings with emitting faces; every furniture part placed in the room)
with per-triangle labels (object, material), the furniture as rigid objects
(parts, colliders in object space, pose, mass), the lights and the scan spots
(scanner base poses, geometry in docs/scanner_geometry.md).  The same spec
and seed always give the same arrays.

Sensors see the room only through :meth:`VirtualRoom.cast` (Embree via
open3d, float64-refined, see :mod:`.raycast`).  :meth:`VirtualRoom.write_scene_model`
writes the ground truth as a ``quake-scene-model`` folder plus ``labels.npz``
(per-triangle object ids of the world mesh, to label any sensed point) and
the spec itself.  :func:`auto_spots` picks scan spots by the thesis' operator
rule ("most objects larger than 50 cm covered from multiple directions").

Layout rules checked by :func:`check_layout` (``load_room_spec`` runs it):
every collider inside the footprint and below the ceiling, no two objects
interpenetrating by more than 1 mm (separating-axis test on the convex
collider parts), every piece resting on the floor or inside the support
rectangle it names, scan spots clear of furniture.
"""
from __future__ import annotations

import io
import math
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...atomic import write_bytes_atomic, write_json_atomic
from ...geometry import (convex_hull_2d, distance_to_edges, distance_to_polygon, matrix_to_quat,
                         points_in_polygon, quat_about_z, rot_x, rot_y, rot_z, triangulate_polygon)
from ...scene_model import (Light, Pose, Provenance, Room, SceneModel, SceneObject, Stage,
                            room_box_colliders, save_scene_model, write_mesh)
from ...scene_model import ScanSpot as SceneScanSpot
from .furniture import LIBRARY, ColliderShape, Material, Part, Piece, box_mesh, build_piece, frustum_mesh
from .raycast import OBJECT_LIGHT, OBJECT_MISS, OBJECT_SHELL, RayHits, RayScene, texture_albedo
from .roomspec import FurnitureSpec, OpeningSpec, RoomSpec, RoomSpecError, SurfaceSpec, load_room_spec

TOOL = "quake_addon.scanner.world"
#: Contact properties of the room shell (vinyl/wood floor, plaster walls).
ROOM_FRICTION = 0.5
ROOM_RESTITUTION = 0.1
#: Thickness of the room's collider slabs (floor, ceiling, walls) outside the room.
SHELL_COLLIDER_T = 0.25
#: Interpenetration tolerance of the layout check (m).
PENETRATION_TOL = 1e-3
#: The scanner's body for the "spot is free" check: a box this wide around the
#: axis, from this far below the LRF centre to this far above (thesis: ~30 cm tall).
SCANNER_BODY = (0.24, 0.35, 0.1)


# --------------------------------------------------------------------------
# public records
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class ScanSpot:
    """Where the scanner stands (docs/scanner_geometry.md).

    ``location`` (x, y, z): the LRF's optical centre on the rotation axis,
    room frame (z = scanner height); ``yaw``: world bearing of head angle 0
    (rad); ``tilt_roll``, ``tilt_pitch`` (rad): the base's small tilt.
    World-from-base = T(location) . Rz(yaw) . Ry(pitch) . Rx(roll).
    """

    name: str
    location: tuple[float, float, float]
    yaw: float = 0.0
    tilt_roll: float = 0.0
    tilt_pitch: float = 0.0

    def rotation(self) -> np.ndarray:
        """3x3 world-from-base rotation Rz(yaw) Ry(pitch) Rx(roll)."""
        return rot_z(self.yaw) @ rot_y(self.tilt_pitch) @ rot_x(self.tilt_roll)

    def world_from_base(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation()
        m[:3, 3] = self.location
        return m

    def quaternion(self) -> tuple[float, float, float, float]:
        return tuple(float(x) for x in matrix_to_quat(self.rotation()))


@dataclass(frozen=True)
class RoomLight:
    """A ceiling light: ``position`` = centre of its emitting (bottom) face,
    ``size`` = (width, length) of a panel or (2r, 2r) of a circular lamp,
    ``yaw`` (rad) of a panel's length axis from +x, ``thickness`` of the
    housing, linear ``colour`` and ``power`` (W)."""

    id: str
    type: str
    position: tuple[float, float, float]
    colour: tuple[float, float, float]
    power: float
    size: tuple[float, float]
    yaw: float = 0.0
    thickness: float = 0.05

    @property
    def radius(self) -> float:
        return self.size[0] / 2


@dataclass
class RoomObject:
    """A furniture-scale rigid body of the ground truth.

    ``index`` (its value in ``triangle_object``), ``id``/``name``/``category``,
    ``parts`` (object-space meshes with materials), ``colliders`` (object
    space), ``location`` + ``yaw`` (the pose: world = Rz(yaw) local +
    location), ``mass`` (kg, density x solid volume per part), ``fixed``,
    ``support`` (id it stands on, None: floor) and ``support_level``.
    """

    index: int
    id: str
    name: str
    category: str
    parts: list[Part]
    colliders: list[ColliderShape]
    location: tuple[float, float, float]
    yaw: float
    mass: float
    friction: float
    restitution: float
    fixed: bool = False
    support: str | None = None
    support_level: int | None = None
    piece: Piece | None = field(default=None, repr=False)

    @property
    def rotation(self) -> np.ndarray:
        return rot_z(self.yaw)

    @property
    def pose(self) -> Pose:
        return Pose(location=self.location, rotation=quat_about_z(self.yaw))

    def to_world(self, local: np.ndarray) -> np.ndarray:
        return np.asarray(local, float) @ self.rotation.T + np.asarray(self.location)

    def world_collider_points(self) -> list[np.ndarray]:
        return [self.to_world(c.corner_points()) for c in self.colliders]

    def world_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        p = np.vstack(self.world_collider_points())
        return p.min(axis=0), p.max(axis=0)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Object-space (vertices, triangles, per-vertex rgb) of all parts."""
        vs, fs, cs = [], [], []
        off = 0
        for p in self.parts:
            vs.append(p.vertices)
            fs.append(p.triangles + off)
            cs.append(np.broadcast_to(p.material.rgb, (len(p.vertices), 3)))
            off += len(p.vertices)
        return np.vstack(vs), np.vstack(fs), np.vstack(cs)


# --------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------
@dataclass
class _Convex:
    """A convex collider part in the room frame, ready for separating-axis tests."""

    points: np.ndarray
    normals: np.ndarray
    edges: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    owner: int


def _unique_dirs(v: np.ndarray) -> np.ndarray:
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    # canonical sign: first clearly non-zero component positive
    first = np.argmax(np.abs(v) > 1e-9, axis=1)
    sign = np.sign(v[np.arange(len(v)), first])
    v = v * sign[:, None]
    _, keep = np.unique(np.round(v, 6), axis=0, return_index=True)
    return v[np.sort(keep)]


def _convex(points: np.ndarray, owner: int) -> _Convex:
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    normals = _unique_dirs(hull.equations[:, :3])
    s = hull.simplices
    e = np.vstack([points[s[:, 1]] - points[s[:, 0]], points[s[:, 2]] - points[s[:, 1]],
                   points[s[:, 0]] - points[s[:, 2]]])
    e = e[np.linalg.norm(e, axis=1) > 1e-9]
    return _Convex(points, normals, _unique_dirs(e), points.min(axis=0), points.max(axis=0), owner)


def penetration_depth(a: _Convex, b: _Convex) -> float:
    """Minimum overlap of the projections over all separating-axis candidates (m).

    Negative or zero: the parts are apart or touching; positive: they
    interpenetrate by (at least) that much along the best axis.
    """
    cr = np.cross(a.edges[:, None, :], b.edges[None, :, :]).reshape(-1, 3)
    ln = np.linalg.norm(cr, axis=1)
    axes = np.vstack([a.normals, b.normals, cr[ln > 1e-6] / ln[ln > 1e-6, None]])
    pa, pb = a.points @ axes.T, b.points @ axes.T
    overlap = np.minimum(pa.max(axis=0), pb.max(axis=0)) - np.maximum(pa.min(axis=0), pb.min(axis=0))
    return float(overlap.min())


def _quad(p0, p1, p2, p3, inward) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles for a planar quad (p0..p3 around it), wound to face ``inward``."""
    v = np.array([p0, p1, p2, p3], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.cross(v[1] - v[0], v[2] - v[0])
    if np.dot(n, inward) < 0:
        f = f[:, ::-1]
    return v, f


# --------------------------------------------------------------------------
# layout: pieces placed in the room
# --------------------------------------------------------------------------
@dataclass
class PlacedPiece:
    spec_index: int
    spec: FurnitureSpec
    piece: Piece
    location: tuple[float, float, float]
    yaw: float
    material: Material

    def to_world(self, local):
        return np.asarray(local, float) @ rot_z(self.yaw).T + np.asarray(self.location)


def _rng(seed: int, *keys) -> np.random.Generator:
    words = [int(seed)] + [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng(words)


def _main_material(f: FurnitureSpec) -> Material:
    base = LIBRARY[f.type].material
    changes = {}
    if f.colour is not None:
        changes["rgb"] = tuple(f.colour)
    if f.ir_reflectance is not None:
        changes["ir_reflectance"] = f.ir_reflectance
    if f.density is not None:
        changes["density"] = f.density
    if f.texture is not None:
        changes["texture"] = f.texture
    if changes:
        return replace(base, name=f"{f.id}_{base.name}", **changes)
    return base


def _err(spec: RoomSpec, fld: str, msg: str) -> RoomSpecError:
    return RoomSpecError(msg, path=spec.source, field=fld)


def place_furniture(spec: RoomSpec) -> list[PlacedPiece]:
    """Build every piece and put it where the spec says (z from its support)."""
    placed: list[PlacedPiece] = []
    by_id: dict[str, PlacedPiece] = {}
    for k, f in enumerate(spec.furniture):
        mat = _main_material(f)
        piece = build_piece(f.type, f.params, mat, _rng(spec.seed, "furniture", f.id))
        yaw = math.radians(f.yaw_deg)
        z = 0.0
        if f.on is not None:
            sup = by_id[f.on]
            levels = {s.level: s for s in sup.piece.supports}
            if not levels:
                raise _err(spec, f"furniture[{k}].on", f"{f.on!r} ({sup.spec.type}) has no surface to stand on")
            level = max(levels) if f.level is None else f.level
            if level not in levels:
                raise _err(spec, f"furniture[{k}].level",
                           f"{f.on!r} has no free support level {level}; levels: {sorted(levels)}")
            s = levels[level]
            z = sup.location[2] + s.z
            # the piece's footprint must lie on the support rectangle
            pts = piece.collider_points() @ rot_z(yaw).T + np.array([f.x, f.y, z])
            local = (pts - np.asarray(sup.location)) @ rot_z(sup.yaw)
            tol = 2e-3
            if (local[:, 0].min() < s.x0 - tol or local[:, 0].max() > s.x1 + tol
                    or local[:, 1].min() < s.y0 - tol or local[:, 1].max() > s.y1 + tol):
                raise _err(spec, f"furniture[{k}]",
                           f"{f.id!r} does not fit on level {level} of {f.on!r}: its footprint leaves the "
                           f"support rectangle x {s.x0:.3f}..{s.x1:.3f}, y {s.y0:.3f}..{s.y1:.3f} "
                           f"(support's object space)")
            height = float(local[:, 2].max() - (s.z))
            if height > s.clearance + tol:
                raise _err(spec, f"furniture[{k}]",
                           f"{f.id!r} is {height:.3f} m tall but level {level} of {f.on!r} has "
                           f"{s.clearance:.3f} m free above it")
        p = PlacedPiece(k, f, piece, (float(f.x), float(f.y), float(z)), yaw, mat)
        placed.append(p)
        by_id[f.id] = p
    return placed


def _scanner_body(spot_xy, height) -> np.ndarray:
    w, below, above = SCANNER_BODY
    return box_mesh((w, w, below + above), (spot_xy[0], spot_xy[1], height + (above - below) / 2))[0]


def check_layout(spec: RoomSpec) -> list[PlacedPiece]:
    """Place the furniture and check the layout rules (module docstring); RoomSpecError otherwise."""
    placed = place_furniture(spec)
    poly = spec.polygon
    convexes: list[_Convex] = []
    for p in placed:
        fld = f"furniture[{p.spec_index}]"
        for c in p.piece.colliders:
            pts = p.to_world(c.corner_points())
            inside = points_in_polygon(pts[:, :2], poly)
            dist = distance_to_edges(pts[:, :2], poly)
            bad = ~inside & (dist > PENETRATION_TOL)
            if np.any(bad):
                j = int(np.argmax(np.where(bad, dist, -1)))
                raise _err(spec, fld, f"{p.spec.id!r} ({p.spec.type}) extends outside the footprint by "
                                      f"{dist[j] * 1000:.0f} mm at ({pts[j, 0]:.3f}, {pts[j, 1]:.3f})")
            if pts[:, 2].max() > spec.height - 0.005:
                raise _err(spec, fld, f"{p.spec.id!r} reaches {pts[:, 2].max():.3f} m, into the "
                                      f"{spec.height:g} m ceiling")
            convexes.append(_convex(pts, p.spec_index))
    # ceiling lights are part of the shell: furniture must not poke into them
    for li, light in enumerate(spec.lights):
        outline = light.outline()
        pts = np.vstack([np.column_stack([outline, np.full(len(outline), spec.height - light.thickness)]),
                         np.column_stack([outline, np.full(len(outline), spec.height)])])
        lc = _convex(pts, -1)
        for c in convexes:
            if np.all(c.hi > lc.lo) and np.all(lc.hi > c.lo) and penetration_depth(c, lc) > PENETRATION_TOL:
                raise _err(spec, f"furniture[{c.owner}]", f"{spec.furniture[c.owner].id!r} runs into "
                                                          f"light {light.id!r}")
    # pairwise: broad phase on bounding boxes, then separating axes
    n = len(convexes)
    if n > 1:
        lo = np.array([c.lo for c in convexes])
        hi = np.array([c.hi for c in convexes])
        owner = np.array([c.owner for c in convexes])
        ov = np.all((lo[:, None, :] < hi[None, :, :] - PENETRATION_TOL)
                    & (lo[None, :, :] < hi[:, None, :] - PENETRATION_TOL), axis=2)
        ov &= owner[:, None] < owner[None, :]
        for i, j in zip(*np.nonzero(ov)):
            depth = penetration_depth(convexes[i], convexes[j])
            if depth > PENETRATION_TOL:
                a, b = spec.furniture[owner[i]], spec.furniture[owner[j]]
                raise _err(spec, f"furniture[{owner[j]}]",
                           f"{b.id!r} ({b.type}) interpenetrates {a.id!r} ({a.type}) by {depth * 1000:.0f} mm")
    if not isinstance(spec.spots, str):
        for k, s in enumerate(spec.spots):
            body = _convex(_scanner_body((s.x, s.y), spec.scanner.height), -1)
            for c in convexes:
                if np.all(c.hi > body.lo) and np.all(body.hi > c.lo) and penetration_depth(c, body) > 0:
                    raise _err(spec, f"spots[{k}]",
                               f"the scanner at ({s.x:g}, {s.y:g}, {spec.scanner.height:g}) would stand inside "
                               f"{spec.furniture[c.owner].id!r}")
    return placed


def collider_penetrations(room: "VirtualRoom") -> list[tuple[str, str, float]]:
    """Every pair of objects whose colliders interpenetrate by > 1 mm: (id_a, id_b, depth)."""
    convexes = [_convex(pts, o.index) for o in room.objects for pts in o.world_collider_points()]
    out = []
    for i in range(len(convexes)):
        for j in range(i + 1, len(convexes)):
            a, b = convexes[i], convexes[j]
            if a.owner == b.owner or not (np.all(a.hi > b.lo) and np.all(b.hi > a.lo)):
                continue
            d = penetration_depth(a, b)
            if d > PENETRATION_TOL:
                out.append((room.objects[a.owner].id, room.objects[b.owner].id, d))
    return out


# --------------------------------------------------------------------------
# the shell
# --------------------------------------------------------------------------
class _Mesh:
    """Accumulates world triangles with per-triangle object and material labels."""

    def __init__(self):
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.obj: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.n = 0

    def add(self, v, f, obj: int, mat) -> None:
        v = np.asarray(v, float)
        f = np.asarray(f, np.int64)
        self.v.append(v)
        self.f.append(f + self.n)
        self.obj.append(np.full(len(f), obj, np.int32))
        self.mat.append(np.broadcast_to(np.asarray(mat, np.int32), (len(f),)).copy())
        self.n += len(v)

    def arrays(self):
        return (np.vstack(self.v), np.vstack(self.f).astype(np.int32), np.concatenate(self.obj),
                np.concatenate(self.mat))


class _Materials:
    def __init__(self):
        self.items: list[Material] = []
        self.index: dict[Material, int] = {}

    def __call__(self, m: Material) -> int:
        if m not in self.index:
            name = m.name
            if any(x.name == name for x in self.items):  # same name, different values
                name = f"{name}_{len(self.items)}"
                m2 = replace(m, name=name)
                self.index[m] = len(self.items)
                self.items.append(m2)
                return self.index[m]
            self.index[m] = len(self.items)
            self.items.append(m)
        return self.index[m]


def _surface_material(name: str, s: SurfaceSpec, emissive=False, kind="plaster") -> Material:
    return Material(name, tuple(s.colour), s.ir_reflectance, s.texture, emissive, 0.0, kind)


def _build_walls(spec: RoomSpec, mesh: _Mesh, mats: _Materials) -> None:
    H = spec.height
    poly = spec.polygon
    n = len(poly)
    wall_m = mats(_surface_material("wall", spec.walls))
    floor_m = mats(_surface_material("floor", spec.floor, kind="wood"))
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        L = float(np.linalg.norm(b - a))
        e2 = (b - a) / L
        e = np.array([e2[0], e2[1], 0.0])
        inward = np.array([-e2[1], e2[0], 0.0])
        base = np.array([a[0], a[1], 0.0])
        zax = np.array([0.0, 0.0, 1.0])

        def P(u, v, depth=0.0):
            return base + u * e + v * zax - depth * inward

        rects = []  # (u0, u1, v0, v1, kind, payload)
        for o in spec.windows + spec.recesses:
            if o.wall == i:
                rects.append((o.offset, o.offset + o.width, o.sill, o.sill + o.height, "opening", o))
        for k, pt in enumerate(spec.wall_patches):
            if pt.wall == i:
                rects.append((pt.offset, pt.offset + pt.width, pt.sill, pt.sill + pt.height, "patch", (k, pt)))
        us = sorted({0.0, L, *[r[0] for r in rects], *[r[1] for r in rects]})
        vs = sorted({0.0, H, *[r[2] for r in rects], *[r[3] for r in rects]})
        for u0, u1 in zip(us[:-1], us[1:]):
            for v0, v1 in zip(vs[:-1], vs[1:]):
                uc, vc = (u0 + u1) / 2, (v0 + v1) / 2
                owner = next((r for r in rects if r[0] <= uc <= r[1] and r[2] <= vc <= r[3]), None)
                if owner is not None and owner[4] == "opening":
                    continue
                m = wall_m
                if owner is not None:
                    k, pt = owner[5]
                    m = mats(Material(f"wall_patch_{k}", tuple(pt.colour), pt.ir_reflectance, None,
                                      pt.emissive, 0.0, "plaster"))
                v, f = _quad(P(u0, v0), P(u1, v0), P(u1, v1), P(u0, v1), inward)
                mesh.add(v, f, OBJECT_SHELL, m)
        # reveals and backs of openings
        for r in rects:
            if r[4] != "opening":
                continue
            o: OpeningSpec = r[5]
            u0, u1, v0, v1, d = r[0], r[1], r[2], r[3], o.depth
            sill_m = floor_m if v0 <= 1e-9 else wall_m
            for (q, nrm, m) in (
                ((P(u0, v0), P(u1, v0), P(u1, v0, d), P(u0, v0, d)), zax, sill_m),        # sill, faces up
                ((P(u0, v1), P(u1, v1), P(u1, v1, d), P(u0, v1, d)), -zax, wall_m),       # lintel, faces down
                ((P(u0, v0), P(u0, v1), P(u0, v1, d), P(u0, v0, d)), e, wall_m),          # left jamb
                ((P(u1, v0), P(u1, v1), P(u1, v1, d), P(u1, v0, d)), -e, wall_m),         # right jamb
            ):
                v, f = _quad(*q, nrm)
                mesh.add(v, f, OBJECT_SHELL, m)
            if o.kind == "window":
                pane = o.pane
                back_m = mats(Material(f"window_pane_w{i}_{u0:.2f}", tuple(pane.colour), pane.ir_reflectance,
                                       pane.texture, o.pane_emissive, 0.0, "glass"))
            else:
                back_m = wall_m
            v, f = _quad(P(u0, v0, d), P(u1, v0, d), P(u1, v1, d), P(u0, v1, d), inward)
            mesh.add(v, f, OBJECT_SHELL, back_m)


def _build_floor_ceiling(spec: RoomSpec, mesh: _Mesh, mats: _Materials) -> None:
    poly = spec.polygon
    tri = triangulate_polygon(poly)
    fv = np.column_stack([poly, np.zeros(len(poly))])
    mesh.add(fv, tri, OBJECT_SHELL, mats(_surface_material("floor", spec.floor, kind="wood")))
    cv = np.column_stack([poly, np.full(len(poly), spec.height)])
    mesh.add(cv, tri[:, ::-1], OBJECT_SHELL, mats(_surface_material("ceiling", spec.ceiling)))


HOUSING = Material("light_housing", (0.9, 0.9, 0.9), 0.8, None, False, 0.0, "metal")


def _build_lights(spec: RoomSpec, mesh: _Mesh, mats: _Materials) -> list[RoomLight]:
    out = []
    H = spec.height
    house_m = mats(HOUSING)
    for ls in spec.lights:
        emit = mats(Material(f"{ls.id}_diffuser", tuple(ls.colour), 0.6, None, True, 0.0, "plastic"))
        th = ls.thickness
        if ls.type == "panel":
            yaw = math.radians(ls.yaw_deg)
            v, f = box_mesh((ls.length, ls.width, th), (ls.x, ls.y, H - th / 2), yaw)
            # faces 0, 1 of box_mesh are the bottom (-z): the diffuser
            mesh.add(v, f[:2], OBJECT_LIGHT, emit)
            mesh.add(v, f[4:], OBJECT_SHELL, house_m)   # sides (top lies on the ceiling)
            size = (ls.width, ls.length)
        else:
            yaw = 0.0
            segs = 24
            v, f = frustum_mesh(ls.radius, ls.radius, th, H - th, (ls.x, ls.y), segs)
            kinds = np.tile([0, 0, 1, 2], segs)  # side, side, bottom, top (frustum_mesh order)
            mesh.add(v, f[kinds == 1], OBJECT_LIGHT, emit)
            mesh.add(v, f[kinds == 0], OBJECT_SHELL, house_m)
            size = (2 * ls.radius, 2 * ls.radius)
        out.append(RoomLight(ls.id, ls.type, (ls.x, ls.y, H - th), tuple(ls.colour), ls.power, size, yaw, th))
    return out


# --------------------------------------------------------------------------
# the room
# --------------------------------------------------------------------------
@dataclass
class VirtualRoom:
    """A built virtual room (see module docstring and docs/room_spec.md).

    Arrays: ``vertices`` (V, 3) float64, ``triangles`` (F, 3) int32,
    ``triangle_object`` (F,) int32 (index into ``objects``; -1 shell, -2 a
    light's emitting face), ``triangle_material`` (F,) int32 (into
    ``materials``).  ``objects``: :class:`RoomObject`; ``lights``:
    :class:`RoomLight`; ``scan_spots``: :class:`ScanSpot`; ``bounds``: (lo, hi).
    """

    spec: RoomSpec
    vertices: np.ndarray
    triangles: np.ndarray
    triangle_object: np.ndarray
    triangle_material: np.ndarray
    materials: list[Material]
    objects: list[RoomObject]
    lights: list[RoomLight]
    scan_spots: list[ScanSpot]
    auto_spot_coverage: float | None = None
    _scene: RayScene | None = field(default=None, repr=False, compare=False)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def height(self) -> float:
        return self.spec.height

    def object_by_id(self, ident: str) -> RoomObject:
        for o in self.objects:
            if o.id == ident:
                return o
        raise KeyError(f"no object {ident!r} (ids: {', '.join(o.id for o in self.objects)})")

    def spot(self, name: str) -> ScanSpot:
        for s in self.scan_spots:
            if s.name == name:
                return s
        raise KeyError(f"no scan spot {name!r}")

    def material_index(self, name: str) -> int:
        for i, m in enumerate(self.materials):
            if m.name == name:
                return i
        raise KeyError(name)

    # -- ray casting --------------------------------------------------------
    @property
    def scene(self) -> RayScene:
        if self._scene is None:
            self._scene = RayScene(self.vertices, self.triangles)
            mats = self.materials
            self._mat_ir = np.array([m.ir_reflectance for m in mats], np.float64)
            self._mat_emissive = np.array([m.emissive for m in mats], bool)
            self._mat_rgb = np.array([m.rgb for m in mats], np.float32)
            self._mat_textured = np.array([m.texture is not None and m.texture.kind != "plain" for m in mats])
            self._obj_R = np.array([o.rotation for o in self.objects] or np.zeros((0, 3, 3)))
            self._obj_t = np.array([o.location for o in self.objects] or np.zeros((0, 3)))
        return self._scene

    def cast(self, origins, directions, *, with_albedo: bool = True, chunk: int | None = None) -> RayHits:
        """Cast N rays (``origins`` (N, 3) or (3,), ``directions`` (N, 3), any
        length, normalised here) and return :class:`RayHits`.

        ``with_albedo=False`` skips the texture evaluation (the LRF needs
        only geometry and IR reflectance); ``albedo`` is then zero.
        """
        scene = self.scene
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        norm = np.sqrt(np.einsum("ij,ij->i", d, d))
        if not (np.all(norm > 0) and np.all(np.isfinite(norm))):
            raise ValueError("ray directions must be finite and non-zero")
        if len(norm) and np.max(np.abs(norm - 1.0)) > 1e-15:
            d = d / norm[:, None]
        o = np.asarray(origins, np.float64)
        o = o.reshape(3) if o.size == 3 else o.reshape(-1, 3)
        t, tri, normal, dn = scene.intersect_full(o, d, chunk or (1 << 20))
        hit = tri >= 0
        all_hit = bool(hit.all())
        safe = tri if all_hit else np.where(hit, tri, 0)
        with np.errstate(invalid="ignore"):   # misses: inf * 0 -> NaN, replaced below
            point = o + t[:, None] * d
        # face normal turned against the ray (in place: intersect_full's array is ours)
        np.negative(normal, out=normal, where=(dn > 0)[:, None])
        cos_inc = np.abs(dn)
        obj = np.take(self.triangle_object, safe)
        mat = np.take(self.triangle_material, safe)
        ir = np.take(self._mat_ir, mat)
        emissive = np.take(self._mat_emissive, mat)
        if with_albedo:
            albedo = np.take(self._mat_rgb, mat, axis=0)
            textured = np.take(self._mat_textured, mat) & hit
            if np.any(textured):
                tidx = np.flatnonzero(textured)
                p = point[tidx]
                ob = obj[tidx]
                on_obj = ob >= 0
                if np.any(on_obj):   # texture space of furniture: object space
                    oi = ob[on_obj]
                    p[on_obj] = np.einsum("ni,nij->nj", p[on_obj] - self._obj_t[oi], self._obj_R[oi])
                tm = mat[tidx]
                for m in np.unique(tm):
                    sel = tm == m
                    mm = self.materials[m]
                    albedo[tidx[sel]] = texture_albedo(mm.texture, mm.rgb, p[sel])
        else:
            albedo = np.zeros((len(t), 3), np.float32)
        if not all_hit:
            miss = ~hit
            point[miss] = np.nan
            normal[miss] = 0.0
            cos_inc[miss] = 0.0
            obj[miss] = OBJECT_MISS
            mat[miss] = -1
            ir[miss] = 0.0
            emissive[miss] = False
            albedo[miss] = 0.0
        return RayHits(t=t, point=point, normal=normal, triangle=tri, object_index=obj, material=mat,
                       albedo=albedo, ir_reflectance=ir, emissive=emissive, cos_incidence=cos_inc)

    # -- ground truth -------------------------------------------------------
    def shell_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles, per-vertex rgb) of the shell and light fixtures, room frame."""
        sel = self.triangle_object < 0
        tris = self.triangles[sel]
        used, inv = np.unique(tris, return_inverse=True)
        v = self.vertices[used]
        f = inv.reshape(-1, 3)
        rgb = np.zeros((len(v), 3))
        # colour each vertex by a material of a triangle using it (vertices are per part)
        mat = self.triangle_material[sel]
        for k in range(3):
            rgb[f[:, k]] = np.array([self.materials[m].rgb for m in mat])
        return v, f, rgb

    def labels(self) -> dict[str, np.ndarray]:
        """Arrays written to labels.npz (see docs/room_spec.md)."""
        return {
            "vertices": self.vertices, "triangles": self.triangles,
            "triangle_object": self.triangle_object, "triangle_material": self.triangle_material,
            "object_ids": np.array([o.id for o in self.objects], dtype=np.str_),
            "material_names": np.array([m.name for m in self.materials], dtype=np.str_),
            "material_rgb": np.array([m.rgb for m in self.materials], dtype=np.float64).reshape(-1, 3),
            "material_ir_reflectance": np.array([m.ir_reflectance for m in self.materials], dtype=np.float64),
            "material_emissive": np.array([m.emissive for m in self.materials], dtype=bool),
        }

    def scene_model(self) -> SceneModel:
        """The ground-truth scene model (without writing files)."""
        from ... import __version__

        colliders = room_box_colliders(self.spec.polygon, 0.0, self.spec.height, SHELL_COLLIDER_T)
        room = Room(frame=tuple(map(tuple, self.spec.vertices)), z_min=0.0, z_max=self.spec.height,
                    shell_mesh="meshes/room_shell.ply", colliders=colliders,
                    friction=ROOM_FRICTION, restitution=ROOM_RESTITUTION)
        lights = []
        for li in self.lights:
            if li.type == "panel":
                lights.append(Light(id=li.id, type="area", position=li.position, power=li.power,
                                    colour=li.colour, size=math.sqrt(li.size[0] * li.size[1]),
                                    rotation=quat_about_z(li.yaw),
                                    extras={"virtual_room": {"shape": "rectangle", "width": li.size[0],
                                                             "length": li.size[1]}}))
            else:
                lights.append(Light(id=li.id, type="point", position=li.position, power=li.power,
                                    colour=li.colour, size=li.radius,
                                    extras={"virtual_room": {"shape": "disc", "radius": li.radius}}))
        objects = []
        for o in self.objects:
            objects.append(SceneObject(
                id=o.id, name=o.name, category=o.category, mesh=f"meshes/{o.id}.ply", pose=o.pose,
                colliders=[c.to_scene() for c in o.colliders], mass=round(o.mass, 6),
                friction=o.friction, restitution=o.restitution, fixed=o.fixed, ground_truth_id=o.id,
                extras={"virtual_room": {"type": o.category, "support": o.support,
                                         "support_level": o.support_level, "object_index": o.index}}))
        spots = [SceneScanSpot(id=s.name, pose=Pose(location=s.location, rotation=s.quaternion()),
                               extras={"virtual_room": {"yaw_deg": math.degrees(s.yaw),
                                                        "tilt_roll_deg": math.degrees(s.tilt_roll),
                                                        "tilt_pitch_deg": math.degrees(s.tilt_pitch)}})
                 for s in self.scan_spots]
        metrics = {"triangles": int(len(self.triangles)), "objects": len(self.objects),
                   "lights": len(self.lights), "scan_spots": len(self.scan_spots),
                   "total_mass_kg": round(float(sum(o.mass for o in self.objects)), 3),
                   "floor_area_m2": round(self.spec.floor_area(), 6)}
        if self.auto_spot_coverage is not None:
            metrics["auto_spot_coverage"] = round(self.auto_spot_coverage, 4)
        stage = Stage(name="virtual_room", parameters={"seed": self.spec.seed, "spec": self.spec.to_dict()},
                      metrics=metrics)
        return SceneModel(room=room, provenance=Provenance.new(TOOL, __version__, [stage]), lights=lights,
                          objects=objects, scan_spots=spots,
                          extras={"virtual_room": {"labels": "labels.npz", "room_spec": "room_spec.json",
                                                   "ground_truth": True}})

    def write_scene_model(self, folder) -> Path:
        """Write the ground-truth scene model folder; return the scene.json path.

        Files: ``scene.json``, ``meshes/room_shell.ply`` (shell and light
        fixtures, vertex colours), ``meshes/<object id>.ply`` (object space),
        ``labels.npz`` (per-triangle labels of the world mesh) and
        ``room_spec.json`` (the spec it was built from).
        """
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        v, f, rgb = self.shell_mesh()
        write_mesh(folder, "meshes/room_shell.ply", v, f, vertex_colors=np.clip(rgb, 0, 1))
        for o in self.objects:
            ov, of, oc = o.mesh()
            write_mesh(folder, f"meshes/{o.id}.ply", ov, of, vertex_colors=np.clip(oc, 0, 1))
        buf = io.BytesIO()
        np.savez_compressed(buf, **self.labels())
        write_bytes_atomic(folder / "labels.npz", buf.getvalue())
        write_json_atomic(folder / "room_spec.json", self.spec.to_dict())
        return save_scene_model(self.scene_model(), folder)


def _spot_pose(spec: RoomSpec, k: int, name: str, x: float, y: float, yaw_deg, tilt_deg) -> ScanSpot:
    rng = _rng(spec.seed, "spot", name)
    r_yaw, r_mag, r_dir = rng.uniform(0, 360), rng.uniform(0.2, 0.5), rng.uniform(0, 2 * math.pi)
    if yaw_deg is None:
        yaw_deg = spec.scanner.yaw_deg if spec.scanner.yaw_deg is not None else r_yaw
    if tilt_deg is None:
        t = spec.scanner.tilt_deg
        if isinstance(t, tuple):
            tilt_deg = t
        else:
            mag = r_mag if t is None else float(t)
            tilt_deg = (mag * math.cos(r_dir), mag * math.sin(r_dir))
    return ScanSpot(name, (float(x), float(y), float(spec.scanner.height)), math.radians(yaw_deg),
                    math.radians(tilt_deg[0]), math.radians(tilt_deg[1]))


def build_room(spec) -> VirtualRoom:
    """Build the virtual room of a spec (a RoomSpec, a dict, or a path to one)."""
    spec = load_room_spec(spec) if not isinstance(spec, RoomSpec) else spec
    placed = check_layout(spec)
    mesh = _Mesh()
    mats = _Materials()
    _build_floor_ceiling(spec, mesh, mats)
    _build_walls(spec, mesh, mats)
    lights = _build_lights(spec, mesh, mats)
    objects: list[RoomObject] = []
    counts: dict[str, int] = {}
    for p in placed:
        f = p.spec
        counts[f.type] = counts.get(f.type, 0) + 1
        piece = p.piece
        R = rot_z(p.yaw)
        for part in piece.parts:
            mesh.add(part.vertices @ R.T + np.asarray(p.location), part.triangles, len(objects), mats(part.material))
        friction = piece.friction if f.friction is None else f.friction
        restitution = piece.restitution if f.restitution is None else f.restitution
        objects.append(RoomObject(
            index=len(objects), id=f.id, name=f"{LIBRARY[f.type].label} {counts[f.type]}", category=f.type,
            parts=piece.parts, colliders=piece.colliders, location=p.location, yaw=p.yaw,
            mass=piece.mass, friction=friction, restitution=restitution, support=f.on,
            support_level=(None if f.on is None else
                           (f.level if f.level is not None else
                            max(s.level for s in next(q for q in placed if q.spec.id == f.on).piece.supports))),
            piece=piece))
    v, tr, to, tm = mesh.arrays()
    room = VirtualRoom(spec=spec, vertices=v, triangles=tr, triangle_object=to, triangle_material=tm,
                       materials=list(mats.items), objects=objects, lights=lights, scan_spots=[])
    if isinstance(spec.spots, str):
        room.scan_spots, room.auto_spot_coverage = auto_spots(room)
    else:
        room.scan_spots = [_spot_pose(spec, k, s.name, s.x, s.y, s.yaw_deg, s.tilt_deg)
                           for k, s in enumerate(spec.spots)]
    return room


# --------------------------------------------------------------------------
# automatic scan spots (thesis 3.3.9's operator rule)
# --------------------------------------------------------------------------
def _object_samples(room: VirtualRoom, obj: RoomObject, n: int, rng) -> np.ndarray:
    """n points on the object's surface (area-weighted), 2 mm off the surface."""
    sel = np.flatnonzero(room.triangle_object == obj.index)
    tri = room.triangles[sel]
    a, b, c = (room.vertices[tri[:, k]] for k in range(3))
    cr = np.cross(b - a, c - a)
    area = np.linalg.norm(cr, axis=1) / 2
    k = rng.choice(len(sel), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    p = (1 - s)[:, None] * a[k] + (s * (1 - r2))[:, None] * b[k] + (s * r2)[:, None] * c[k]
    nrm = cr[k] / np.linalg.norm(cr[k], axis=1, keepdims=True)
    return p + 0.002 * nrm


def _xy_hull(points: np.ndarray) -> np.ndarray:
    """CCW convex hull of the points seen from above (degenerate, a thin object: its bounding rectangle)."""
    xy = points[:, :2]
    hull = convex_hull_2d(xy)
    if len(hull) >= 3:
        return hull
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])


def large_objects(room: VirtualRoom, min_size: float = 0.5) -> list[RoomObject]:
    """Objects whose largest bounding-box edge exceeds ``min_size`` (m)."""
    out = []
    for o in room.objects:
        lo, hi = o.world_bounds()
        if float(np.max(hi - lo)) > min_size:
            out.append(o)
    return out


def spot_visibility(room: VirtualRoom, points: np.ndarray, objects: list[RoomObject],
                    samples: int = 48, seed: int = 0) -> np.ndarray:
    """Fraction of each object's surface samples visible from each point: (P, O)."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, float).reshape(-1, 3)
    out = np.zeros((len(pts), len(objects)))
    for j, o in enumerate(objects):
        s = _object_samples(room, o, samples, rng)
        d = s[None, :, :] - pts[:, None, :]
        dist = np.linalg.norm(d, axis=2)
        hits = room.cast(np.repeat(pts, samples, axis=0), d.reshape(-1, 3), with_albedo=False)
        ok = (hits.object_index == o.index) & (hits.t >= dist.reshape(-1) - 0.01)
        out[:, j] = ok.reshape(len(pts), samples).mean(axis=1)
    return out


def coverage(bearings: list[list[float]], min_separation_deg: float = 30.0) -> float:
    """Fraction of objects whose view bearings include two more than min_separation apart."""
    if not bearings:
        return 1.0
    ok = 0
    for b in bearings:
        b = np.asarray(b)
        if len(b) >= 2:
            diff = np.abs((b[:, None] - b[None, :] + 180.0) % 360.0 - 180.0)
            ok += bool(np.any(diff > min_separation_deg))
    return ok / len(bearings)


def default_spot_count(spec: RoomSpec) -> int:
    """Spots for ``"spots": "auto"`` without a count: one per 2 m^2 of floor, 2..15."""
    return int(min(15, max(2, round(spec.floor_area() / 2.0))))


def auto_spots(room: VirtualRoom, n: int | None = None, *, grid: float = 0.25, furniture_clearance: float = 0.4,
               wall_clearance: float = 0.3, min_spacing: float = 0.6, min_size: float = 0.5,
               min_visible: float = 0.1, min_separation_deg: float = 30.0,
               samples: int = 48) -> tuple[list[ScanSpot], float]:
    """Choose ``n`` scan spots by the thesis' operator rule; return (spots, coverage).

    ``n`` defaults to the spec's ``{"auto": n}`` count or :func:`default_spot_count`.

    Candidates: a ``grid`` of floor positions inside the footprint, at least
    ``wall_clearance`` from the walls and ``furniture_clearance`` from every
    object's footprint, at scanner height.  An object (largest edge >
    ``min_size``) is *seen* from a candidate when >= ``min_visible`` of its
    surface samples are hit first by rays from there.  Greedy: each step adds
    the candidate (>= ``min_spacing`` from the chosen ones) that most raises
    (objects seen from two bearings > ``min_separation_deg`` apart, then the
    number of views, then total visible surface).  ``coverage``: the final
    fraction of large objects seen from two such bearings.
    """
    spec = room.spec
    if n is None:
        n = spec.auto_spot_count or default_spot_count(spec)
    poly = spec.polygon
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    gx = np.arange(lo[0] + grid / 2, hi[0], grid)
    gy = np.arange(lo[1] + grid / 2, hi[1], grid)
    cand = np.array([(x, y) for x in gx for y in gy])
    keep = points_in_polygon(cand, poly) & (distance_to_edges(cand, poly) >= wall_clearance)
    for o in room.objects:
        hull = _xy_hull(np.vstack(o.world_collider_points()))
        keep &= distance_to_polygon(cand, hull) >= furniture_clearance
    cand = cand[keep]
    if len(cand) == 0:
        raise RoomSpecError("no free floor space for automatic scan spots (0.4 m from furniture)",
                            path=spec.source, field="spots")
    z = spec.scanner.height
    c3 = np.column_stack([cand, np.full(len(cand), z)])
    objs = large_objects(room, min_size)
    vis = spot_visibility(room, c3, objs, samples) if objs else np.zeros((len(cand), 0))
    seen = vis >= min_visible
    centres = np.array([(lambda b: (b[0] + b[1]) / 2)(o.world_bounds())[:2] for o in objs]).reshape(-1, 2)
    bearing = np.degrees(np.arctan2(cand[:, None, 1] - centres[None, :, 1],
                                    cand[:, None, 0] - centres[None, :, 0]))   # (C, O)
    chosen: list[int] = []

    def score(sel: list[int]) -> tuple:
        if not objs:
            return (0, 0, 0.0)
        covered, views = 0, 0
        for j in range(len(objs)):
            b = [bearing[i, j] for i in sel if seen[i, j]]
            views += min(len(b), 3)
            if len(b) >= 2:
                arr = np.asarray(b)
                diff = np.abs((arr[:, None] - arr[None, :] + 180.0) % 360.0 - 180.0)
                covered += bool(np.any(diff > min_separation_deg))
        return (covered, views, float(vis[sel].sum()))

    for _ in range(min(n, len(cand))):
        best, best_s = None, None
        for i in range(len(cand)):
            if i in chosen or any(np.linalg.norm(cand[i] - cand[j]) < min_spacing for j in chosen):
                continue
            s = score(chosen + [i])
            if best_s is None or s > best_s:
                best, best_s = i, s
        if best is None:
            break
        chosen.append(best)
    bearings = [[bearing[i, j] for i in chosen if seen[i, j]] for j in range(len(objs))]
    cov = coverage(bearings, min_separation_deg)
    spots = [_spot_pose(spec, k, f"spot_{k:02d}", cand[i, 0], cand[i, 1], None, None)
             for k, i in enumerate(chosen)]
    return spots, cov
