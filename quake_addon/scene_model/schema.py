"""Scene model: dataclasses, JSON (de)serialisation and validation.

The scene model is the project's central data contract.  One folder holds a
versioned ``scene.json`` and the mesh (glTF ``.glb``/``.gltf`` or ``.ply``)
and texture (``.png``) files it names.  The virtual-room generator writes a
ground-truth one, reconstruction (thesis 3.3.3-3.3.8) writes its own, the
Blender layer builds a physics scene from it, and an artist's edits are
written back to it.

Conventions (fixed, checked on load):

* units are metres, kilograms, watts; ``"units": "metres"``;
* right-handed frame with Z up (``"up_axis": "Z"``), the room frame of the
  thesis (3.3.3): X and Y span the floor, gravity points to -Z;
* quaternions are ``[w, x, y, z]`` (Blender's order), unit length;
* the room (shell mesh, room colliders), lights and scan spots are in the
  room/world frame; each object's mesh and colliders are in OBJECT space and
  the object's ``pose`` carries them into the world (world = R @ local + t);
* paths are relative to the scene folder, with ``/`` separators.

Every class here has ``to_dict()`` (JSON-ready values) and
``from_dict(data, source=None)`` which validates while parsing and raises
:class:`~quake_addon.errors.SceneModelError` naming the source file, the field
path (``objects[3].colliders[0].size``) and what is wrong.  Keys that this
version does not know are kept in each level's ``extras`` dict and written
back unchanged, so tools that add data (an artist's add-on) survive a round
trip.  Checks that need the file system (referenced files exist, paths stay
inside the folder) live in :mod:`quake_addon.scene_model.io`.
"""
from __future__ import annotations

import copy
import datetime as _dt
import json
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import SceneModelError
from ..json_fields import Ctx, relpath_problem  # noqa: F401  (relpath_problem: part of this API)
from ..json_fields import as_dict as _as_dict
from ..json_fields import as_list as _as_list
from ..json_fields import Fields as _Fields
from ..json_fields import is_number as _is_number
from ..json_fields import join as _join
from ..json_fields import json_type as _json_type
from ..json_fields import number as _number
from ..json_fields import vector as _vector
from ..geometry import polygon_signed_area, quat_to_matrix

FORMAT = "quake-scene-model"
VERSION = 1
UNITS = "metres"
UP_AXIS = "Z"
SCENE_FILE = "scene.json"

MESH_SUFFIXES = (".glb", ".gltf", ".ply")
TEXTURE_SUFFIXES = (".png",)

#: Ids become Blender object names and file names; keep them plain.
ID_PATTERN = re.compile(r"[A-Za-z0-9_-]+")

#: Accepted deviation of |q| from 1.  Hand-typed quaternions with 4 decimals
#: ([0.7071, 0, 0, 0.7071]) are off by ~1e-5; anything beyond 1e-3 is a
#: mistake, not rounding.  Consumers normalise before use.
QUAT_TOLERANCE = 1e-3

#: Convex-hull parts thinner than this (m^3) are treated as flat: a physics
#: engine cannot build a stable hull from them.
MIN_HULL_VOLUME = 1e-9

LIGHT_TYPES = ("point", "area")
IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)


# --------------------------------------------------------------------------
# small geometry helpers (rotations and areas: quake_addon.geometry)
# --------------------------------------------------------------------------
def polygon_self_intersections(points) -> list[tuple[int, int]]:
    """Pairs of edge indices (edge i runs from vertex i to i+1) that meet.

    Non-adjacent edges may not touch at all; adjacent edges may only share
    their common vertex (a spike that doubles back along the previous edge
    counts as an intersection).  An empty list means the polygon is simple.
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)
    scale = float(np.max(np.ptp(p, axis=0))) or 1.0
    eps = 1e-12 * scale * scale  # orientation values are areas (m^2)

    def orient(o, d, c):  # cross((d - o), (c - o)), broadcasting
        r = (d[..., 0] - o[..., 0]) * (c[..., 1] - o[..., 1]) \
            - (d[..., 1] - o[..., 1]) * (c[..., 0] - o[..., 0])
        return np.where(np.abs(r) <= eps, 0.0, r)

    idx = np.arange(n)
    found: set[tuple[int, int]] = set()
    # Rows in blocks: the pair test is (rows x n); blocks bound the memory
    # for raw concave hulls with thousands of vertices.
    for r0 in range(0, n, 256):
        rows = idx[r0:r0 + 256]
        ai, bi = a[rows][:, None, :], b[rows][:, None, :]
        aj, bj = a[None, :, :], b[None, :, :]
        d1, d2 = orient(aj, bj, ai), orient(aj, bj, bi)
        d3, d4 = orient(ai, bi, aj), orient(ai, bi, bj)
        crosses = (d1 * d2 <= 0) & (d3 * d4 <= 0)
        collinear = (d1 == 0) & (d2 == 0) & (d3 == 0) & (d4 == 0)
        # Collinear segments meet only if their projections on edge i overlap.
        di = bi - ai
        len2 = np.maximum(np.sum(di * di, axis=-1), 1e-300)
        ta = np.sum((aj - ai) * di, axis=-1) / len2
        tb = np.sum((bj - ai) * di, axis=-1) / len2
        overlap = np.maximum(np.minimum(ta, tb), 0.0) <= np.minimum(np.maximum(ta, tb), 1.0)
        meets = np.where(collinear, overlap, crosses)
        ri, cj = rows[:, None], idx[None, :]
        wanted = (cj > ri) & (cj - ri != 1) & ~((ri == 0) & (cj == n - 1))  # non-adjacent, i < j
        for r, j in zip(*np.nonzero(meets & wanted)):
            found.add((int(rows[r]), int(j)))
    # Adjacent edges share vertex v; u and w run from v to their other ends.
    # Collinear and pointing the same way = the boundary runs back over itself.
    u = np.roll(p, 1, axis=0) - p
    w = np.roll(p, -1, axis=0) - p
    cross = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    dot = np.sum(u * w, axis=1)
    for v in np.flatnonzero((np.abs(cross) <= eps) & (dot > 0)):
        i, j = (int(v) - 1) % n, int(v)        # edge into v, edge out of v
        found.add((min(i, j), max(i, j)))
    return sorted(found)


def convex_hull_volume(points) -> float:
    """Volume (m^3) of the convex hull of 3-D points; 0.0 when they are flat."""
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        return 0.0
    try:
        return float(ConvexHull(p).volume)
    except QhullError:  # coplanar / collinear input
        return 0.0


# --------------------------------------------------------------------------
# parsing helpers: each one names the field it is checking
# --------------------------------------------------------------------------
class _Ctx(Ctx):
    error_type = SceneModelError


def _quaternion(ctx: _Ctx, value, fld: str) -> tuple[float, float, float, float]:
    q = _vector(ctx, value, fld, 4, "[w, x, y, z]")
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > QUAT_TOLERANCE:
        raise ctx.error(fld, f"quaternion [w, x, y, z] must have unit length, |q| = {norm:.6g}")
    return q  # type: ignore[return-value]


def _relpath(ctx: _Ctx, value, fld: str, suffixes: tuple[str, ...]) -> str:
    """Syntax of a path relative to the scene folder (the file system is checked in io)."""
    if not isinstance(value, str):
        raise ctx.error(fld, f"must be a path string, got {_json_type(value)}")
    problem = relpath_problem(value)
    if problem:
        raise ctx.error(fld, problem)
    if not value.lower().endswith(suffixes):
        raise ctx.error(fld, f"path {value!r} must end in {' or '.join(suffixes)}")
    return value


def _ident(ctx: _Ctx, fl: _Fields, key: str = "id") -> str:
    value = fl.string(key)
    if not ID_PATTERN.fullmatch(value):
        raise ctx.error(fl.f(key), f"id {value!r} may only contain letters, digits, '_' and '-'")
    return value


def _unique(ctx: _Ctx, items, list_name: str) -> None:
    seen: dict[str, int] = {}
    for i, item in enumerate(items):
        if item.id in seen:
            raise ctx.error(f"{list_name}[{i}].id",
                            f"duplicate id {item.id!r} (also {list_name}[{seen[item.id]}].id)")
        seen[item.id] = i


def _plain(value):
    """JSON-ready copy: tuples -> lists, numpy scalars/arrays -> Python."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _coerce_vec(value):
    """Tuple of floats when value is a plain numeric sequence, else unchanged.

    Lets callers pass lists or numpy arrays while equality with a loaded
    model (which holds tuples) still works; anything odd is left for the
    validator to report.
    """
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)) and all(
            isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)
            for x in value):
        return tuple(float(x) for x in value)
    return value


def _with_extras(cls_name: str, out: dict, extras: dict) -> dict:
    out = _plain(out)
    for k, v in (extras or {}).items():
        if k in out:
            raise SceneModelError(f"{cls_name}.extras key {k!r} clashes with a format field")
        out[k] = copy.deepcopy(_plain(v))
    return out


# --------------------------------------------------------------------------
# the dataclasses
# --------------------------------------------------------------------------
@dataclass(kw_only=True)
class Pose:
    """Placement in the room frame: world = R(rotation) @ local + location.

    ``location`` [x, y, z] in metres; ``rotation`` unit quaternion [w, x, y, z].
    """

    location: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float, float] = IDENTITY_QUAT
    extras: dict = field(default_factory=dict)

    KEYS = ("location", "rotation")

    def __post_init__(self):
        self.location = _coerce_vec(self.location)
        self.rotation = _coerce_vec(self.rotation)

    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform from object space to the room frame."""
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(self.rotation)
        m[:3, 3] = self.location
        return m

    def apply(self, points) -> np.ndarray:
        """Transform (N, 3) object-space points into the room frame."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ quat_to_matrix(self.rotation).T + np.asarray(self.location)

    def to_dict(self) -> dict:
        return _with_extras("Pose", {"location": list(self.location),
                                     "rotation": list(self.rotation)}, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "pose") -> "Pose":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        return cls(location=_vector(ctx, fl.get("location"), fl.f("location"), 3),
                   rotation=_quaternion(ctx, fl.get("rotation", required=False, default=list(IDENTITY_QUAT)),
                                        fl.f("rotation")),
                   extras=fl.extras())


@dataclass(kw_only=True)
class BoxCollider:
    """Oriented box: ``center`` [x, y, z] (m), full edge lengths ``size``
    [sx, sy, sz] (m, > 0) along its own axes, ``rotation`` [w, x, y, z].

    In the room frame for ``room.colliders``, in object space for an object's
    parts (the thesis's OBBs for walls/floor/ceiling, AABBs per patch).
    """

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    rotation: tuple[float, float, float, float] = IDENTITY_QUAT
    extras: dict = field(default_factory=dict)

    type = "box"  # class constant, written as "type" (not a dataclass field)
    KEYS = ("type", "center", "size", "rotation")

    def __post_init__(self):
        self.center = _coerce_vec(self.center)
        self.size = _coerce_vec(self.size)
        self.rotation = _coerce_vec(self.rotation)

    def volume(self) -> float:
        sx, sy, sz = self.size
        return float(sx * sy * sz)

    def corners(self) -> np.ndarray:
        """(8, 3) corners in the collider's parent frame."""
        half = np.asarray(self.size) / 2.0
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return (signs * half) @ quat_to_matrix(self.rotation).T + np.asarray(self.center)

    def to_dict(self) -> dict:
        return _with_extras("BoxCollider", {"type": "box", "center": list(self.center),
                                            "size": list(self.size),
                                            "rotation": list(self.rotation)}, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "collider") -> "BoxCollider":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        kind = fl.get("type", required=False, default="box")
        if kind != "box":
            raise ctx.error(fl.f("type"), f"must be 'box' here, got {kind!r}")
        size = _vector(ctx, fl.get("size"), fl.f("size"), 3, "[sx, sy, sz]")
        if not all(s > 0 for s in size):
            raise ctx.error(fl.f("size"), f"every edge length must be > 0 m, got {list(size)}")
        return cls(center=_vector(ctx, fl.get("center"), fl.f("center"), 3),
                   size=size,
                   rotation=_quaternion(ctx, fl.get("rotation", required=False, default=list(IDENTITY_QUAT)),
                                        fl.f("rotation")),
                   extras=fl.extras())


@dataclass(kw_only=True)
class ConvexHullCollider:
    """Convex hull of ``points`` (>= 4, not coplanar), [[x, y, z], ...] in metres,
    object space.  The engine builds the hull; the points need not be its
    vertices only."""

    points: tuple[tuple[float, float, float], ...]
    extras: dict = field(default_factory=dict)

    type = "convex_hull"
    KEYS = ("type", "points")

    def __post_init__(self):
        if isinstance(self.points, np.ndarray):
            self.points = self.points.tolist()
        if isinstance(self.points, (list, tuple)):
            self.points = tuple(_coerce_vec(p) for p in self.points)

    def volume(self) -> float:
        return convex_hull_volume(self.points)

    def corners(self) -> np.ndarray:
        return np.asarray(self.points, dtype=np.float64)

    def to_dict(self) -> dict:
        return _with_extras("ConvexHullCollider", {"type": "convex_hull",
                                                   "points": [list(p) for p in self.points]},
                            self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "collider") -> "ConvexHullCollider":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        kind = fl.get("type")
        if kind != "convex_hull":
            raise ctx.error(fl.f("type"), f"must be 'convex_hull' here, got {kind!r}")
        raw = _as_list(ctx, fl.get("points"), fl.f("points"))
        if len(raw) < 4:
            raise ctx.error(fl.f("points"), f"a convex hull needs at least 4 points, got {len(raw)}")
        pts = tuple(_vector(ctx, p, f"{fl.f('points')}[{k}]", 3) for k, p in enumerate(raw))
        vol = convex_hull_volume(pts)
        if vol <= MIN_HULL_VOLUME:
            raise ctx.error(fl.f("points"),
                            f"points are coplanar or collinear (hull volume {vol:.3g} m^3); "
                            "a convex hull part needs volume")
        return cls(points=pts, extras=fl.extras())


Collider = BoxCollider | ConvexHullCollider


def collider_from_dict(data, source=None, path: str = "collider") -> Collider:
    """Parse an object's collider part, dispatching on ``type``."""
    ctx = _Ctx(source)
    d = _as_dict(ctx, data, path)
    if "type" not in d:
        raise ctx.error(_join(path, "type"), "missing required field ('box' or 'convex_hull')")
    kind = d["type"]
    if kind == "box":
        return BoxCollider.from_dict(d, source, path)
    if kind == "convex_hull":
        return ConvexHullCollider.from_dict(d, source, path)
    raise ctx.error(_join(path, "type"), f"unknown collider type {kind!r}; use 'box' or 'convex_hull'")


@dataclass(kw_only=True)
class Room:
    """The room boundary (thesis 3.3.3 and 3.3.7), in the room frame.

    ``frame``: the room frame polygon, [[x, y], ...] counter-clockwise seen
    from above, >= 3 vertices, simple, first vertex not repeated at the end;
    extruded from ``z_min`` (floor) to ``z_max`` (ceiling), metres.
    ``shell_mesh``/``shell_texture``: appearance of the boundary (textured
    triangle mesh, room frame coordinates).  ``colliders``: boxes whose union
    keeps things inside (floor, ceiling, one per wall section).
    ``friction`` (>= 0) and ``restitution`` (0..1) apply to all of them.
    """

    frame: tuple[tuple[float, float], ...]
    z_min: float
    z_max: float
    shell_mesh: str
    colliders: list[BoxCollider]
    friction: float = 0.5
    restitution: float = 0.0
    shell_texture: str | None = None
    extras: dict = field(default_factory=dict)

    KEYS = ("frame", "z_min", "z_max", "shell_mesh", "shell_texture", "colliders",
            "friction", "restitution")

    def __post_init__(self):
        if isinstance(self.frame, np.ndarray):
            self.frame = self.frame.tolist()
        if isinstance(self.frame, (list, tuple)):
            self.frame = tuple(_coerce_vec(p) for p in self.frame)

    @property
    def height(self) -> float:
        return self.z_max - self.z_min

    def floor_area(self) -> float:
        return polygon_signed_area(self.frame)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min, max) corners of the extruded frame."""
        f = np.asarray(self.frame, dtype=np.float64)
        lo = np.array([f[:, 0].min(), f[:, 1].min(), self.z_min])
        hi = np.array([f[:, 0].max(), f[:, 1].max(), self.z_max])
        return lo, hi

    def files(self) -> list[tuple[str, str]]:
        out = [("room.shell_mesh", self.shell_mesh)]
        if self.shell_texture is not None:
            out.append(("room.shell_texture", self.shell_texture))
        return out

    def to_dict(self) -> dict:
        out = {"frame": [list(p) for p in self.frame], "z_min": self.z_min, "z_max": self.z_max,
               "shell_mesh": self.shell_mesh}
        if self.shell_texture is not None:
            out["shell_texture"] = self.shell_texture
        out.update(colliders=[c.to_dict() for c in self.colliders],
                   friction=self.friction, restitution=self.restitution)
        return _with_extras("Room", out, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "room") -> "Room":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        frame = _frame(ctx, fl.get("frame"), fl.f("frame"))
        z_min = fl.number("z_min")
        z_max = fl.number("z_max")
        if not z_max > z_min:
            raise ctx.error(fl.f("z_max"), f"must be above z_min ({z_min:g} m), got {z_max:g}")
        cols = _as_list(ctx, fl.get("colliders"), fl.f("colliders"))
        if not cols:
            raise ctx.error(fl.f("colliders"), "needs at least one box (the floor)")
        colliders = [BoxCollider.from_dict(c, source, f"{fl.f('colliders')}[{k}]")
                     for k, c in enumerate(cols)]
        texture = fl.get("shell_texture", required=False)
        return cls(frame=frame, z_min=z_min, z_max=z_max,
                   shell_mesh=_relpath(ctx, fl.get("shell_mesh"), fl.f("shell_mesh"), MESH_SUFFIXES),
                   shell_texture=None if texture is None else
                   _relpath(ctx, texture, fl.f("shell_texture"), TEXTURE_SUFFIXES),
                   colliders=colliders,
                   friction=fl.number("friction", ge=0.0),
                   restitution=fl.number("restitution", ge=0.0, le=1.0),
                   extras=fl.extras())


def _frame(ctx: _Ctx, value, fld: str) -> tuple[tuple[float, float], ...]:
    raw = _as_list(ctx, value, fld)
    if len(raw) < 3:
        raise ctx.error(fld, f"a polygon needs at least 3 vertices, got {len(raw)}")
    pts = tuple(_vector(ctx, p, f"{fld}[{k}]", 2) for k, p in enumerate(raw))
    for k in range(len(pts)):
        nxt = (k + 1) % len(pts)
        if pts[k] == pts[nxt]:
            hint = " (do not repeat the first vertex at the end)" if nxt == 0 else ""
            raise ctx.error(fld, f"vertices {k} and {nxt} are the same point{hint}")
    arr = np.asarray(pts)
    extent = float(np.max(np.ptp(arr, axis=0)))
    centred = arr - arr.mean(axis=0)
    # All on one line first: otherwise it would be reported as a spike below.
    if np.linalg.svd(centred, compute_uv=False)[-1] <= 1e-9 * max(extent, 1e-9):
        raise ctx.error(fld, "polygon has zero area (all vertices on one line)")
    hits = polygon_self_intersections(pts)
    if hits:
        i, j = hits[0]
        raise ctx.error(fld, f"polygon intersects itself (edges {i} and {j} meet); "
                             "the room frame must be a simple polygon")
    area = polygon_signed_area(pts)
    if abs(area) <= 1e-9 * max(extent, 1e-9) ** 2:
        raise ctx.error(fld, "polygon has zero area")
    if area < 0:
        raise ctx.error(fld, f"vertices run clockwise (signed area {area:.4g} m^2); "
                             "list them counter-clockwise seen from above")
    return pts


@dataclass(kw_only=True)
class Light:
    """A light (thesis 3.3.4: point lights a few cm below the ceiling).

    ``position`` [x, y, z] m in the room frame, ``colour`` linear [r, g, b] in
    0..1, ``power`` radiant power in W (Blender's light power), ``type``
    "point" or "area".  ``size`` (optional, m): radius of a point light's
    emitting sphere, edge length of a square area light.  ``rotation``
    orients an area light; the identity emits straight down (-Z), which is
    what ceiling lights do.
    """

    id: str
    position: tuple[float, float, float]
    power: float
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    type: str = "point"
    size: float | None = None
    rotation: tuple[float, float, float, float] = IDENTITY_QUAT
    extras: dict = field(default_factory=dict)

    KEYS = ("id", "type", "position", "rotation", "colour", "power", "size")

    def __post_init__(self):
        self.position = _coerce_vec(self.position)
        self.colour = _coerce_vec(self.colour)
        self.rotation = _coerce_vec(self.rotation)

    def to_dict(self) -> dict:
        out = {"id": self.id, "type": self.type, "position": list(self.position),
               "rotation": list(self.rotation), "colour": list(self.colour), "power": self.power}
        if self.size is not None:
            out["size"] = self.size
        return _with_extras("Light", out, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "light") -> "Light":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        ident = _ident(ctx, fl)
        kind = fl.get("type")
        if kind not in LIGHT_TYPES:
            raise ctx.error(fl.f("type"), f"must be one of {', '.join(LIGHT_TYPES)}, got {kind!r}")
        colour = _vector(ctx, fl.get("colour"), fl.f("colour"), 3, "[r, g, b]")
        if not all(0.0 <= c <= 1.0 for c in colour):
            raise ctx.error(fl.f("colour"), f"components must be in 0..1, got {list(colour)}")
        return cls(id=ident, type=kind,
                   position=_vector(ctx, fl.get("position"), fl.f("position"), 3),
                   rotation=_quaternion(ctx, fl.get("rotation", required=False, default=list(IDENTITY_QUAT)),
                                        fl.f("rotation")),
                   colour=colour,
                   power=fl.number("power", ge=0.0, unit="W"),
                   size=fl.number("size", required=False, gt=0.0, unit="m"),
                   extras=fl.extras())


@dataclass(kw_only=True)
class SceneObject:
    """A movable (or fixed) rigid body inside the room (thesis 3.3.6/3.3.8).

    ``mesh`` and ``colliders`` are in OBJECT space; ``pose`` places the
    object in the room frame.  ``colliders`` is a union of parts (boxes and
    convex hulls).  Mass: ``mass`` in kg (> 0) or, when absent, ``density``
    (kg/m^3) x the summed part volumes (overlaps count twice, an
    approximation).  ``friction`` >= 0, ``restitution`` 0..1, ``fixed``
    objects do not move (passive rigid bodies).  ``source_patches`` lists
    the reconstruction patches the object came from; ``ground_truth_id``
    names the matching object of a ground-truth model (evaluation).
    """

    id: str
    name: str
    mesh: str
    colliders: list[Collider]
    pose: Pose = field(default_factory=Pose)
    mass: float | None = None
    density: float | None = None
    friction: float = 0.5
    restitution: float = 0.0
    fixed: bool = False
    texture: str | None = None
    source_patches: list[int | str] = field(default_factory=list)
    category: str | None = None
    ground_truth_id: str | None = None
    extras: dict = field(default_factory=dict)

    KEYS = ("id", "name", "category", "mesh", "texture", "pose", "colliders", "mass", "density",
            "friction", "restitution", "fixed", "source_patches", "ground_truth_id")

    def collider_volume(self) -> float:
        """Sum of the part volumes (m^3), object space."""
        return float(sum(c.volume() for c in self.colliders))

    @property
    def effective_mass(self) -> float:
        """``mass`` when given, else ``density`` x :meth:`collider_volume` (kg)."""
        if self.mass is not None:
            return float(self.mass)
        if self.density is None:
            raise SceneModelError(f"object {self.id!r} has neither mass nor density")
        return float(self.density) * self.collider_volume()

    def world_points(self) -> np.ndarray:
        """Collider corners / hull points carried into the room frame, (N, 3)."""
        local = np.concatenate([c.corners() for c in self.colliders])
        return self.pose.apply(local)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min, max) of the colliders in the room frame."""
        p = self.world_points()
        return p.min(axis=0), p.max(axis=0)

    def files(self, index: int) -> list[tuple[str, str]]:
        out = [(f"objects[{index}].mesh", self.mesh)]
        if self.texture is not None:
            out.append((f"objects[{index}].texture", self.texture))
        return out

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"id": self.id, "name": self.name}
        if self.category is not None:
            out["category"] = self.category
        out["mesh"] = self.mesh
        if self.texture is not None:
            out["texture"] = self.texture
        out["pose"] = self.pose.to_dict()
        out["colliders"] = [c.to_dict() for c in self.colliders]
        if self.mass is not None:
            out["mass"] = self.mass
        if self.density is not None:
            out["density"] = self.density
        out.update(friction=self.friction, restitution=self.restitution, fixed=self.fixed,
                   source_patches=list(self.source_patches))
        if self.ground_truth_id is not None:
            out["ground_truth_id"] = self.ground_truth_id
        return _with_extras("SceneObject", out, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "object") -> "SceneObject":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        ident = _ident(ctx, fl)
        texture = fl.get("texture", required=False)
        parts = _as_list(ctx, fl.get("colliders"), fl.f("colliders"))
        if not parts:
            raise ctx.error(fl.f("colliders"), "needs at least one collider part")
        colliders = [collider_from_dict(c, source, f"{fl.f('colliders')}[{k}]")
                     for k, c in enumerate(parts)]
        mass = fl.number("mass", required=False, gt=0.0, unit="kg")
        density = fl.number("density", required=False, gt=0.0, unit="kg/m^3")
        if mass is None and density is None:
            raise ctx.error(fl.f("mass"), "missing: give 'mass' (kg) or 'density' (kg/m^3)")
        fixed = fl.get("fixed", required=False, default=False)
        if not isinstance(fixed, bool):
            raise ctx.error(fl.f("fixed"), f"must be true or false, got {_json_type(fixed)}")
        patches = _as_list(ctx, fl.get("source_patches", required=False, default=[]),
                           fl.f("source_patches"))
        for k, p in enumerate(patches):
            if isinstance(p, bool) or not isinstance(p, (int, str)):
                raise ctx.error(f"{fl.f('source_patches')}[{k}]",
                                f"must be an integer or a string, got {_json_type(p)}")
        return cls(id=ident, name=fl.string("name"),
                   category=fl.string("category", required=False),
                   mesh=_relpath(ctx, fl.get("mesh"), fl.f("mesh"), MESH_SUFFIXES),
                   texture=None if texture is None else
                   _relpath(ctx, texture, fl.f("texture"), TEXTURE_SUFFIXES),
                   pose=Pose.from_dict(fl.get("pose"), source, fl.f("pose")),
                   colliders=colliders, mass=mass, density=density,
                   friction=fl.number("friction", ge=0.0),
                   restitution=fl.number("restitution", ge=0.0, le=1.0),
                   fixed=fixed, source_patches=list(patches),
                   ground_truth_id=fl.string("ground_truth_id", required=False),
                   extras=fl.extras())


@dataclass(kw_only=True)
class ScanSpot:
    """Where the scanner stood for one scan (room frame); ``pose`` is the
    scanner's base pose (rotation about Z is its heading)."""

    id: str
    pose: Pose
    extras: dict = field(default_factory=dict)

    KEYS = ("id", "pose")

    def to_dict(self) -> dict:
        return _with_extras("ScanSpot", {"id": self.id, "pose": self.pose.to_dict()}, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "scan_spot") -> "ScanSpot":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        return cls(id=_ident(ctx, fl), pose=Pose.from_dict(fl.get("pose"), source, fl.f("pose")),
                   extras=fl.extras())


@dataclass(kw_only=True)
class CreatedBy:
    """The program that wrote the model: ``tool`` name and its ``version``."""

    tool: str
    version: str
    extras: dict = field(default_factory=dict)

    KEYS = ("tool", "version")

    def to_dict(self) -> dict:
        return _with_extras("CreatedBy", {"tool": self.tool, "version": self.version}, self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "provenance.created_by") -> "CreatedBy":
        fl = _Fields(_Ctx(source), data, path, cls.KEYS)
        return cls(tool=fl.string("tool"), version=fl.string("version"), extras=fl.extras())


def _json_value(ctx: _Ctx, value, fld: str):
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ctx.error(fld, f"must be plain JSON data with finite numbers ({exc})") from None
    return copy.deepcopy(value)


@dataclass(kw_only=True)
class Stage:
    """One processing stage that contributed to the model.

    ``name``; ``parameters``: the settings it ran with (any JSON);
    ``metrics``: results, name -> number, string or boolean; ``inputs``:
    the artifacts it read (paths or content hashes such as "sha256:...").
    """

    name: str
    parameters: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    inputs: list[str] = field(default_factory=list)
    extras: dict = field(default_factory=dict)

    KEYS = ("name", "parameters", "metrics", "inputs")

    def to_dict(self) -> dict:
        return _with_extras("Stage", ({"name": self.name, "parameters": self.parameters,
                                             "metrics": self.metrics,
                                             "inputs": list(self.inputs)}), self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "stage") -> "Stage":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        params = _as_dict(ctx, fl.get("parameters", required=False, default={}), fl.f("parameters"))
        metrics = _as_dict(ctx, fl.get("metrics", required=False, default={}), fl.f("metrics"))
        for k, v in metrics.items():
            if isinstance(v, bool) or isinstance(v, str):
                continue
            _number(ctx, v, f"{fl.f('metrics')}.{k}")
        inputs = _as_list(ctx, fl.get("inputs", required=False, default=[]), fl.f("inputs"))
        for k, v in enumerate(inputs):
            if not isinstance(v, str) or not v:
                raise ctx.error(f"{fl.f('inputs')}[{k}]",
                                f"must be a non-empty string (path or hash), got {_json_type(v)}")
        return cls(name=fl.string("name"),
                   parameters=_json_value(ctx, params, fl.f("parameters")),
                   metrics=_json_value(ctx, metrics, fl.f("metrics")),
                   inputs=list(inputs), extras=fl.extras())


def now_iso() -> str:
    """Current UTC time as ISO 8601 with offset, to the second."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


@dataclass(kw_only=True)
class Provenance:
    """Who made the model and how: ``created_by``, ``created_at`` (ISO 8601,
    preferably with a UTC offset) and the ``stages`` that produced it, in
    order."""

    created_by: CreatedBy
    created_at: str = field(default_factory=now_iso)
    stages: list[Stage] = field(default_factory=list)
    extras: dict = field(default_factory=dict)

    KEYS = ("created_by", "created_at", "stages")

    @classmethod
    def new(cls, tool: str, version: str, stages=()) -> "Provenance":
        return cls(created_by=CreatedBy(tool=tool, version=version), stages=list(stages))

    def to_dict(self) -> dict:
        return _with_extras("Provenance", {"created_by": self.created_by.to_dict(),
                                           "created_at": self.created_at,
                                           "stages": [s.to_dict() for s in self.stages]},
                            self.extras)

    @classmethod
    def from_dict(cls, data, source=None, path: str = "provenance") -> "Provenance":
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, path, cls.KEYS)
        created_at = fl.string("created_at")
        try:
            _dt.datetime.fromisoformat(created_at)
        except ValueError:
            raise ctx.error(fl.f("created_at"),
                            f"must be an ISO 8601 time like 2024-05-01T12:00:00+00:00, got {created_at!r}") from None
        stages = _as_list(ctx, fl.get("stages", required=False, default=[]), fl.f("stages"))
        return cls(created_by=CreatedBy.from_dict(fl.get("created_by"), source, fl.f("created_by")),
                   created_at=created_at,
                   stages=[Stage.from_dict(s, source, f"{fl.f('stages')}[{k}]")
                           for k, s in enumerate(stages)],
                   extras=fl.extras())


@dataclass(kw_only=True)
class SceneModel:
    """A whole scene: room, lights, objects, scan spots and provenance.

    The format constants (``format``, ``version``, ``units``, ``up_axis``)
    are not fields: a model in memory is always the current version in
    metres with Z up; they are written by :meth:`to_dict` and checked by
    :meth:`from_dict`.
    """

    room: Room
    provenance: Provenance
    lights: list[Light] = field(default_factory=list)
    objects: list[SceneObject] = field(default_factory=list)
    scan_spots: list[ScanSpot] = field(default_factory=list)
    extras: dict = field(default_factory=dict)

    KEYS = ("format", "version", "units", "up_axis", "provenance", "room", "lights", "objects",
            "scan_spots")

    # -- look-ups and derived quantities ---------------------------------
    def object_by_id(self, object_id: str) -> SceneObject:
        """The object with this id; KeyError naming the known ids otherwise."""
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"no object {object_id!r} in the scene model "
                       f"(ids: {', '.join(o.id for o in self.objects) or 'none'})")

    def light_by_id(self, light_id: str) -> Light:
        for light in self.lights:
            if light.id == light_id:
                return light
        raise KeyError(f"no light {light_id!r} in the scene model")

    def total_mass(self, include_fixed: bool = True) -> float:
        """Sum of the objects' effective masses (kg)."""
        return float(sum(o.effective_mass for o in self.objects if include_fixed or not o.fixed))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (min, max) corners in the room frame enclosing the
        extruded room frame, the room colliders, every object's colliders
        (posed) and the lights."""
        lo, hi = self.room.bounds()
        pts = [lo[None], hi[None]] + [c.corners() for c in self.room.colliders]
        pts += [o.world_points() for o in self.objects]
        pts += [np.asarray([light.position]) for light in self.lights]
        allp = np.concatenate(pts)
        return allp.min(axis=0), allp.max(axis=0)

    def files(self) -> list[tuple[str, str]]:
        """Every referenced file as (field path, relative path)."""
        out = self.room.files()
        for i, o in enumerate(self.objects):
            out += o.files(i)
        return out

    def with_computed_masses(self) -> "SceneModel":
        """A copy where every object without ``mass`` gets density x volume."""
        m = copy.deepcopy(self)
        for o in m.objects:
            if o.mass is None:
                o.mass = o.effective_mass
        return m

    # -- (de)serialisation -------------------------------------------------
    def to_dict(self) -> dict:
        out = {"format": FORMAT, "version": VERSION, "units": UNITS, "up_axis": UP_AXIS,
               "provenance": self.provenance.to_dict(), "room": self.room.to_dict(),
               "lights": [x.to_dict() for x in self.lights],
               "objects": [x.to_dict() for x in self.objects],
               "scan_spots": [x.to_dict() for x in self.scan_spots]}
        return _with_extras("SceneModel", out, self.extras)

    @classmethod
    def from_dict(cls, data, source=None) -> "SceneModel":
        """Parse and validate a scene.json document (``source``: its path, for messages)."""
        ctx = _Ctx(source)
        fl = _Fields(ctx, data, "", cls.KEYS)
        check_format_version(ctx, fl.data)
        for key, want in (("units", UNITS), ("up_axis", UP_AXIS)):
            got = fl.get(key)
            if got != want:
                raise ctx.error(key, f"must be {want!r} (the only value this format allows), got {got!r}")
        provenance = Provenance.from_dict(fl.get("provenance"), source, "provenance")
        room = Room.from_dict(fl.get("room"), source, "room")
        lists = {}
        for key, parse in (("lights", Light.from_dict), ("objects", SceneObject.from_dict),
                           ("scan_spots", ScanSpot.from_dict)):
            raw = _as_list(ctx, fl.get(key, required=False, default=[]), key)
            lists[key] = [parse(x, source, f"{key}[{k}]") for k, x in enumerate(raw)]
            _unique(ctx, lists[key], key)
        return cls(provenance=provenance, room=room, extras=fl.extras(), **lists)

    def validate(self, source=None) -> "SceneModel":
        """Check the in-memory model by the rules a file is read with.

        Returns the normalised equivalent (what loading the saved file gives);
        raises SceneModelError naming the field otherwise.
        """
        return SceneModel.from_dict(self.to_dict(), source)


def check_format_version(ctx: _Ctx, data: dict) -> None:
    """Format and version come first: a newer file must say "upgrade" rather
    than trip over a field it renamed."""
    if "format" not in data:
        raise ctx.error("format", f"missing: not a scene model (expected \"format\": \"{FORMAT}\")")
    if data["format"] != FORMAT:
        raise ctx.error("format", f"unknown format {data['format']!r}; expected {FORMAT!r}")
    if "version" not in data:
        raise ctx.error("version", "missing required field")
    v = data["version"]
    if not isinstance(v, int) or isinstance(v, bool):
        raise ctx.error("version", f"must be an integer, got {_json_type(v)}")
    if v > VERSION:
        raise ctx.error("version", f"scene model was written by a newer version (format version {v}); "
                                   f"this program reads version {VERSION}: upgrade quake_addon")
    if v < 1:
        raise ctx.error("version", f"unknown version {v}; this program reads version {VERSION}")
