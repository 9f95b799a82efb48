"""Collision shapes, mass and the whole object model of one reconstructed object.

Thesis 3.3.8 "Textured Mesh and Collision Shape Generation for Objects": "The collision shape of
an object can be calculated as a union of AABBs, one AABB from each patch of the cluster."  The
thesis notes that this shape is larger than the object (overlapping neighbours can destabilise
the start of a simulation) and redundant (boxes inside boxes), and accepts both at its scale.
This module makes:

(a) **AABB union** (:func:`aabb_union`, the thesis' shape): one box per patch, axis-aligned in
    the object's frame (whose axes are the footprint's principal axes, so the boxes hug the
    object), each edge at least ``min_box_m`` (a patch of a flat face has no thickness); boxes
    that lie inside another box are dropped (``drop_contained``; the thesis' redundancy).
(b) **Convex decomposition** (:func:`convex_decomposition`, beyond the thesis): CoACD
    (approximate convex decomposition with collision-aware concavity and tree search, PyPI
    ``coacd``) of the closed object mesh, first simplified to ``coacd_max_triangles`` (the
    decomposition's cost grows with the mesh, its accuracy is bounded by the concavity threshold
    anyway), into at most ``max_parts`` convex hulls of at most ``max_hull_points`` points each
    (Bullet's convex-hull shapes are fastest with few vertices).  Neighbouring parts whose joint
    hull adds less than ``merge_tolerance`` of their volume are merged (CoACD cuts noisy flat
    faces into slabs).  When CoACD is not installed or fails, the single convex hull of the mesh
    is used.  The mesh lies on the scanned surface (its kernels sit half an iso offset inside the
    points, see :mod:`.object_mesh`), so these parts do not make objects overlap the way the
    AABB union does.
(c) **Mass** (:func:`estimate_mass`): materials are unknown to the system (thesis 3.4), so mass
    = an effective density x a reference volume, the density by a size class of the object.
    Furniture is mostly air: what matters is mass per *bounding* volume, which varies far less
    between objects of one size than the solid fraction does.  The reference volume is the
    object-space bounding box of the mesh (``volume_basis = "bounds"``, robust to unseen parts
    and to how the interior was filled) or the summed convex parts / the mesh volume.  Classes
    by bounding volume (``MassParams``), with the reasoning for their effective densities:

    * ``small`` (< 0.01 m^3: vases, ornaments, books, lamps, small boxes): 350 kg/m^3 -- a
      ceramic vase (2300 kg/m^3 material, 5 mm wall) fills its box to ~15 %, a book
      (paper ~800 kg/m^3) almost fully, a cup or a lamp far less;
    * ``medium`` (0.01-0.15 m^3: cardboard boxes, monitors, chairs, bins): 120 kg/m^3 -- a
      packed cardboard box is 100-300 kg/m^3 of its box, a monitor ~100, a chair's frame
      ~40;
    * ``large`` (> 0.15 m^3: desks, shelves, cabinets, beds): 80 kg/m^3 -- a desk of 30-40 kg
      in ~0.5 m^3, an empty wardrobe of ~85 kg in ~1.2 m^3, a filled bookshelf more.

    Friction and restitution: ``friction`` 0.5 (wood, cardboard, plastic and ceramic on wood or
    vinyl are 0.35-0.6), ``restitution`` 0.15 (furniture barely bounces; ceramic and wood
    0.1-0.25).

:func:`make_object_model` runs the whole of 3.3.8 for one object (frame, mesh, texture,
colliders, mass) and :func:`write_object` writes its files into a scene-model folder and returns
the :class:`~quake_addon.scene_model.SceneObject`.

Parameters
----------
:class:`ColliderParams`: ``min_box_m`` = 0.01 (thinnest box edge; the LRF's noise is a few mm),
``drop_contained`` = True, ``coacd`` = True, ``coacd_threshold`` = 0.1 (CoACD's concavity
threshold, relative to the object's size; CoACD's default 0.05 is meant for clean CAD meshes and
cuts the centimetre bumps of a scanned flat face into slabs), ``max_parts`` = 16 (Bullet's cost
grows with the parts per body; a desk or a chair needs 5-10), ``max_hull_points`` = 64 (points
per hull, CoACD's ``max_ch_vertex`` with ``decimate``), ``coacd_max_triangles`` = 2000 (the mesh
CoACD sees), ``coacd_resolution`` = 500 (its sampling resolution), ``coacd_mcts_iterations`` =
20, ``coacd_mcts_nodes`` = 8, ``coacd_mcts_depth`` = 2 (its tree search effort, below its
defaults of 2000 / 150 / 20 / 3: at this threshold the parts hardly change and the time drops
several-fold), ``merge_tolerance`` = 0.05 (joint-hull excess allowed when merging parts),
``seed`` = 0 (CoACD's seed: the same mesh gives the same parts).

:class:`MassParams`: ``classes`` = ((0.01, "small", 350.0), (0.15, "medium", 120.0),
(inf, "large", 80.0)) as (upper bound of the bounding volume m^3, name, kg/m^3),
``volume_basis`` = "bounds".

:class:`ObjectParams`: ``mesh`` (:class:`~.object_mesh.MeshParams`), ``texture``
(:class:`~.object_texture.TextureParams`), ``collider``, ``mass``, ``friction`` = 0.5,
``restitution`` = 0.15, ``sample_m`` = 0.005 (the mesh and the texture are made from the points
averaged on this grid; 0 = every point), ``collider_method`` = "aabb_union" (what :func:`write_object` writes, and
the only one computed; "convex" for the CoACD parts).  The default is chosen by the 10 s rest
check in Blender on the tiny room's reconstruction (``scripts/bench_recon.py`` repeats it): the
thesis' boxes rest to 0.002 mm, while with the CoACD parts a box seated on the floor tipped 40°
while settling and the worst object still moved 9.6 mm afterwards.

API
---
``make_object_model(points, normals, colours, patches, params=ObjectParams()) -> ObjectModel``;
``write_object(folder, object_id, model, *, name=None, category=None, collider_method=None,
mesh_format="glb", source_patches=()) -> SceneObject``; ``aabb_union(points, patches, params)``;
``convex_decomposition(vertices, faces, params) -> (parts, info)``;
``estimate_mass(vertices, faces, colliders, params) -> (mass, density, size_class, volume)``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ..scene_model import (ID_PATTERN, BoxCollider, ConvexHullCollider, Pose, SceneObject, write_mesh,
                           write_texture)
from .object_mesh import MeshParams, ObjectFrame, object_frame, reconstruct_mesh, simplify_mesh
from .object_texture import TextureParams, make_texture
from .pose_invariant_similarity import downsample

__all__ = ["ColliderParams", "MassParams", "ObjectParams", "ObjectModel", "aabb_union",
           "convex_decomposition", "estimate_mass", "make_object_model", "write_object",
           "coacd_version"]

COLLIDER_METHODS = ("convex", "aabb_union")


@dataclass(frozen=True)
class ColliderParams:
    """Settings of the collision shapes (thesis 3.3.8); see the module docstring."""

    min_box_m: float = 0.01
    drop_contained: bool = True
    coacd: bool = True
    coacd_threshold: float = 0.1
    max_parts: int = 16
    max_hull_points: int = 64
    coacd_max_triangles: int = 2000
    coacd_resolution: int = 500
    coacd_mcts_iterations: int = 20
    coacd_mcts_nodes: int = 8
    coacd_mcts_depth: int = 2
    merge_tolerance: float = 0.05
    seed: int = 0

    def __post_init__(self):
        if not self.min_box_m > 0:
            raise ValueError(f"ColliderParams.min_box_m must be > 0, got {self.min_box_m}")
        if self.max_parts < 1 or self.max_hull_points < 4:
            raise ValueError("ColliderParams needs max_parts >= 1 and max_hull_points >= 4")


@dataclass(frozen=True)
class MassParams:
    """Effective densities by size class (see the module docstring, (c))."""

    classes: tuple = ((0.01, "small", 350.0), (0.15, "medium", 120.0), (math.inf, "large", 80.0))
    volume_basis: str = "bounds"

    def __post_init__(self):
        if self.volume_basis not in ("bounds", "colliders", "mesh"):
            raise ValueError(f"MassParams.volume_basis must be bounds, colliders or mesh, got {self.volume_basis!r}")
        bounds = [c[0] for c in self.classes]
        if not self.classes or bounds != sorted(bounds) or any(c[2] <= 0 for c in self.classes):
            raise ValueError("MassParams.classes: (upper volume, name, density > 0) in increasing volume")

    def size_class(self, bounding_volume: float) -> tuple[str, float]:
        for upper, name, density in self.classes:
            if bounding_volume < upper:
                return name, float(density)
        return self.classes[-1][1], float(self.classes[-1][2])


@dataclass(frozen=True)
class ObjectParams:
    """Everything :func:`make_object_model` uses (see the module docstring)."""

    mesh: MeshParams = field(default_factory=MeshParams)
    texture: TextureParams = field(default_factory=TextureParams)
    collider: ColliderParams = field(default_factory=ColliderParams)
    mass: MassParams = field(default_factory=MassParams)
    friction: float = 0.5
    restitution: float = 0.15
    collider_method: str = "aabb_union"
    sample_m: float = 0.005

    def __post_init__(self):
        if self.collider_method not in COLLIDER_METHODS:
            raise ValueError(f"ObjectParams.collider_method must be one of {COLLIDER_METHODS}, "
                             f"got {self.collider_method!r}")
        if self.friction < 0 or not 0 <= self.restitution <= 1:
            raise ValueError("ObjectParams: friction >= 0 and restitution in [0, 1]")


@dataclass
class ObjectModel:
    """One reconstructed object, everything in OBJECT space except ``pose``.

    ``vertices`` (V, 3), ``faces`` (F, 3), ``normals`` (V, 3) and ``uv`` (V, 2, bottom-left
    origin) after xatlas' vertex split along chart seams (``vertex_map`` gives each vertex's
    index in the closed, unsplit mesh ``closed_vertices``); ``texture`` (H, W, 3) uint8 (row 0
    at the top); ``pose`` object -> room (a yaw and a translation); ``frame`` the same as an
    :class:`~.object_mesh.ObjectFrame`; ``colliders``: parts per method ("aabb_union",
    "convex"); ``mass`` (kg) = ``density`` x ``reference_volume``; ``size_class``;
    ``friction``, ``restitution``; ``metrics``: seconds per step, triangle counts, checks.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    vertex_map: np.ndarray
    closed_vertices: np.ndarray
    closed_faces: np.ndarray
    texture: np.ndarray
    pose: Pose
    frame: ObjectFrame
    colliders: dict
    mass: float
    density: float
    size_class: str
    reference_volume: float
    friction: float
    restitution: float
    collider_method: str = "aabb_union"
    metrics: dict = field(default_factory=dict)

    @property
    def triangle_count(self) -> int:
        return int(len(self.faces))

    def to_world(self, local) -> np.ndarray:
        return self.pose.apply(local)


# ------------------------------------------------------------------------------- (a) AABB union
def aabb_union(points_local, patches: Sequence, params: ColliderParams = ColliderParams()) -> list[BoxCollider]:
    """The thesis' collision shape: one axis-aligned box per patch (object space).

    ``patches``: index arrays into ``points_local``; empty patches are skipped.  Without
    patches the whole object is one box.
    """
    p = np.asarray(points_local, np.float64)
    groups = [np.asarray(ix, np.int64) for ix in patches if len(ix)] or [np.arange(len(p))]
    lo = np.array([p[g].min(axis=0) for g in groups])
    hi = np.array([p[g].max(axis=0) for g in groups])
    centre = (lo + hi) / 2
    size = np.maximum(hi - lo, params.min_box_m)
    lo, hi = centre - size / 2, centre + size / 2
    keep = np.ones(len(groups), bool)
    if params.drop_contained and len(groups) > 1:
        order = np.argsort(-np.prod(size, axis=1))              # big first: a box inside a kept one goes
        for a_pos, a in enumerate(order):
            if not keep[a]:
                continue
            for b in order[a_pos + 1:]:
                if keep[b] and np.all(lo[b] >= lo[a] - 1e-9) and np.all(hi[b] <= hi[a] + 1e-9):
                    keep[b] = False
    return [BoxCollider(center=tuple(centre[k]), size=tuple(size[k])) for k in np.flatnonzero(keep)]


# ---------------------------------------------------------------------- (b) convex decomposition
def coacd_version() -> str | None:
    """Installed CoACD version, None when it is not installed."""
    try:
        from importlib.metadata import version

        return version("coacd")
    except Exception:  # noqa: BLE001 - not installed or no metadata
        return None


def _import_coacd():
    """CoACD, imported after open3d: CoACD first and open3d afterwards fails to load open3d
    ("ImportError: std::bad_cast", a C++ runtime clash of the two wheels)."""
    try:
        import open3d  # noqa: F401
    except ImportError:  # pragma: no cover - open3d is a dependency
        pass
    import coacd

    coacd.set_log_level("error")
    return coacd


def _hull_points(points, cap: int) -> np.ndarray | None:
    """Vertices of the convex hull of ``points``, at most ``cap`` of them (farthest-point
    subset of the hull's vertices: a hull inside the full one); None if degenerate."""
    p = np.asarray(points, np.float64)
    try:
        hull = ConvexHull(p)
    except (QhullError, ValueError):
        return None
    v = p[hull.vertices]
    if len(v) > cap:
        chosen = [int(np.argmax(np.linalg.norm(v - v.mean(axis=0), axis=1)))]
        d = np.linalg.norm(v - v[chosen[0]], axis=1)
        while len(chosen) < cap:
            k = int(np.argmax(d))
            chosen.append(k)
            d = np.minimum(d, np.linalg.norm(v - v[k], axis=1))
        v = v[chosen]
    try:
        if ConvexHull(v).volume <= 1e-9:
            return None
    except (QhullError, ValueError):
        return None
    return v


def _hull_volume(points) -> float:
    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return 0.0


def _merge_parts(parts: list[np.ndarray], tol: float, cap: int) -> list[np.ndarray]:
    """Greedily merge pairs whose joint hull is within ``tol`` of their summed volume."""
    parts = [np.asarray(p, np.float64) for p in parts]
    vols = [_hull_volume(p) for p in parts]
    merged = True
    while merged and len(parts) > 1:
        merged = False
        best = None
        for i in range(len(parts)):
            for j in range(i + 1, len(parts)):
                joint = np.vstack([parts[i], parts[j]])
                hv = _hull_volume(joint)
                excess = hv / max(vols[i] + vols[j], 1e-12) - 1.0
                if excess <= tol and (best is None or excess < best[0]):
                    best = (excess, i, j, joint, hv)
        if best is not None:
            _, i, j, joint, hv = best
            pts = _hull_points(joint, cap)
            if pts is not None:
                parts[i], vols[i] = pts, _hull_volume(pts)
                del parts[j], vols[j]
                merged = True
    return parts


def convex_decomposition(vertices, faces, params: ColliderParams = ColliderParams()):
    """Convex parts of a closed mesh (object space): ``(list[ConvexHullCollider], info)``.

    ``info``: ``method`` ("coacd" or "single_hull"), ``parts``, ``seconds``, ``coacd_version``,
    ``error`` (why CoACD was not used, when it was not).
    """
    t0 = time.perf_counter()
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    info: dict = {"coacd_version": coacd_version()}
    parts: list[np.ndarray] = []
    if params.coacd:
        try:
            coacd = _import_coacd()
            sv, sf, _ = simplify_mesh(v, f, params.coacd_max_triangles)
            out = coacd.run_coacd(coacd.Mesh(sv, sf), threshold=params.coacd_threshold,
                                  max_convex_hull=params.max_parts, preprocess_mode="off",
                                  resolution=params.coacd_resolution,
                                  mcts_nodes=params.coacd_mcts_nodes,
                                  mcts_iterations=params.coacd_mcts_iterations,
                                  mcts_max_depth=params.coacd_mcts_depth, merge=True,
                                  decimate=True, max_ch_vertex=params.max_hull_points,
                                  seed=params.seed)
            for pv, _pf in out:
                pts = _hull_points(pv, params.max_hull_points)
                if pts is not None:
                    parts.append(pts)
            if params.merge_tolerance > 0:
                parts = _merge_parts(parts, params.merge_tolerance, params.max_hull_points)
            info["method"] = "coacd"
        except Exception as exc:  # noqa: BLE001 - ImportError, or CoACD failing on a mesh
            info["error"] = f"{type(exc).__name__}: {exc}"
            parts = []
    if not parts:
        pts = _hull_points(v, params.max_hull_points)
        if pts is None:
            raise ValueError("the mesh has no volume: no convex hull collider can be made")
        parts = [pts]
        info["method"] = "single_hull"
    info["parts"] = len(parts)
    info["seconds"] = round(time.perf_counter() - t0, 4)
    return [ConvexHullCollider(points=p) for p in parts], info


# ---------------------------------------------------------------------------------- (c) mass
def estimate_mass(vertices, faces, colliders, params: MassParams = MassParams(), *, mesh_volume=None):
    """``(mass kg, density kg/m^3, size class, reference volume m^3)`` (module docstring, (c))."""
    v = np.asarray(vertices, np.float64)
    bounds_volume = float(np.prod(np.maximum(v.max(axis=0) - v.min(axis=0), 1e-6)))
    size_class, density = params.size_class(bounds_volume)
    if params.volume_basis == "bounds":
        ref = bounds_volume
    elif params.volume_basis == "colliders":
        ref = float(sum(c.volume() for c in colliders))
    else:
        if mesh_volume is None:
            import trimesh

            mesh_volume = float(trimesh.Trimesh(v, np.asarray(faces), process=False).volume)
        ref = float(mesh_volume)
    ref = max(ref, 1e-9)
    return density * ref, density, size_class, ref


# ------------------------------------------------------------------------------ the whole object
def make_object_model(points, normals, colours, patches: Sequence = (),
                      params: ObjectParams = ObjectParams()) -> ObjectModel:
    """Thesis 3.3.8 for one object (a patch cluster, room frame): see the module docstring.

    ``points`` (N, 3) m, ``normals`` (N, 3) facing the scanner that saw each point (or None),
    ``colours`` (N, 3) uint8, ``patches``: per-patch index arrays into the points.
    """
    t0 = time.perf_counter()
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4 or not np.all(np.isfinite(p)):
        raise ValueError(f"points must be a finite (N >= 4, 3) array, got shape {p.shape}")
    col = np.asarray(colours)
    if col.shape[0] != len(p):
        raise ValueError(f"colours must have one row per point ({len(p)}), got {col.shape}")
    n = None if normals is None else np.asarray(normals, np.float64)
    if n is not None and n.shape != p.shape:
        raise ValueError(f"normals must be (N, 3) like the points, got {n.shape}")
    # the mesh and the texture from the points averaged on a ``sample_m`` grid: overlapping scans
    # repeat every surface many times over, the kernels (σ = 2 cm) cannot tell, and the cost is linear
    # in the points (the boxes of the AABB union still come from every point); the object's frame
    # (origin at its bottom) from the same averaged points, so the mesh stands exactly on z = 0
    if params.sample_m and n is not None:
        a_pts, a_nrm, a_col = downsample(p, n, col.astype(np.float64), params.sample_m)
        a_col = np.clip(np.rint(a_col), 0, 255).astype(np.uint8)
    else:
        a_pts, a_nrm, a_col = p, n, col
    frame = object_frame(a_pts, params.mesh)
    local = frame.to_local(p)
    m_pts, m_col = frame.to_local(a_pts), a_col
    m_nrm = None if a_nrm is None else frame.rotate_to_local(a_nrm)
    t_frame = time.perf_counter() - t0

    mesh = reconstruct_mesh(m_pts, m_nrm, params.mesh)
    tex = make_texture(mesh.vertices, mesh.faces, m_pts, m_col, params.texture)

    t1 = time.perf_counter()
    boxes = aabb_union(local, patches, params.collider)
    t_aabb = time.perf_counter() - t1
    # the convex decomposition only when it is the collider written (CoACD takes seconds per object)
    if params.collider_method == "convex":
        hulls, hull_info = convex_decomposition(mesh.vertices, mesh.faces, params.collider)
    else:
        hulls, hull_info = [], {"method": "not computed", "seconds": 0.0}
    colliders = {"aabb_union": boxes, "convex": hulls}
    mass, density, size_class, ref = estimate_mass(
        mesh.vertices, mesh.faces, colliders[params.collider_method], params.mass,
        mesh_volume=mesh.metrics.get("volume_m3"))
    total = time.perf_counter() - t0
    metrics = {
        "points": int(len(p)),
        "patches": int(len(patches)),
        "triangles_marching_cubes": mesh.metrics["triangles_marching_cubes"],
        "triangles": int(len(tex.faces)),
        "vertices": int(len(tex.uv)),
        "watertight": mesh.metrics["watertight"],
        "winding_consistent": mesh.metrics["winding_consistent"],
        "mesh_volume_m3": mesh.metrics["volume_m3"],
        "mesh_area_m2": mesh.metrics["area_m2"],
        "texture_size": [int(tex.texture.shape[1]), int(tex.texture.shape[0])],
        "aabb_boxes": len(boxes),
        "convex_parts": len(hulls),
        "convex_method": hull_info.get("method"),
        "coacd_version": hull_info.get("coacd_version"),
        "size_class": size_class,
        "seconds": {"frame_s": round(t_frame, 4), **{f"mesh_{k}": v for k, v in mesh.metrics["seconds"].items()},
                    **{f"texture_{k}": v for k, v in tex.metrics["seconds"].items()},
                    "aabb_union_s": round(t_aabb, 4), "convex_s": hull_info["seconds"],
                    "total_s": round(total, 4)},
        "mesh": mesh.metrics,
        "texture": tex.metrics,
        "convex": hull_info,
    }
    return ObjectModel(vertices=mesh.vertices[tex.vertex_map], faces=tex.faces,
                       normals=mesh.normals[tex.vertex_map], uv=tex.uv, vertex_map=tex.vertex_map,
                       closed_vertices=mesh.vertices, closed_faces=mesh.faces, texture=tex.texture,
                       pose=Pose(location=frame.location, rotation=frame.quaternion), frame=frame,
                       colliders=colliders, mass=float(mass), density=float(density),
                       size_class=size_class, reference_volume=float(ref),
                       friction=float(params.friction), restitution=float(params.restitution),
                       collider_method=params.collider_method, metrics=metrics)


def write_object(folder, object_id: str, model: ObjectModel, *, name: str | None = None,
                 category: str | None = None, collider_method: str | None = None,
                 mesh_format: str = "glb", source_patches: Sequence = ()) -> SceneObject:
    """Write ``meshes/<id>.<mesh_format>`` (with UVs) and ``textures/<id>.png`` into a scene-model
    folder (through :func:`~quake_addon.scene_model.write_mesh` / ``write_texture``) and return
    the object's :class:`~quake_addon.scene_model.SceneObject` (pose, colliders of
    ``collider_method`` (default: the model's), ``mass``, friction, restitution).  The vertex
    normals are not written (the formats' readers recompute them); the scene object's
    ``extras["reconstruction"]`` records the size class, density and a few metrics.
    """
    if not isinstance(object_id, str) or not ID_PATTERN.fullmatch(object_id):
        raise ValueError(f"object id {object_id!r} must match [A-Za-z0-9_-]+")
    method = collider_method or model.collider_method
    if method not in COLLIDER_METHODS:
        raise ValueError(f"collider_method must be one of {COLLIDER_METHODS}, got {method!r}")
    if mesh_format not in ("glb", "ply"):
        raise ValueError(f"mesh_format must be 'glb' or 'ply', got {mesh_format!r}")
    folder = Path(folder)
    mesh_rel = f"meshes/{object_id}.{mesh_format}"
    tex_rel = f"textures/{object_id}.png"
    write_mesh(folder, mesh_rel, model.vertices, model.faces, uv=model.uv)
    write_texture(folder, tex_rel, model.texture)
    m = model.metrics
    extras = {"reconstruction": {
        "size_class": model.size_class, "density_kg_m3": model.density,
        "reference_volume_m3": model.reference_volume, "collider_method": method,
        "triangles": m.get("triangles"), "triangles_marching_cubes": m.get("triangles_marching_cubes"),
        "watertight": m.get("watertight"), "convex_method": m.get("convex_method"),
        "seconds": m.get("seconds", {}).get("total_s")}}
    return SceneObject(id=object_id, name=name or object_id, category=category, mesh=mesh_rel,
                       texture=tex_rel, pose=Pose(location=model.pose.location, rotation=model.pose.rotation),
                       colliders=list(model.colliders[method]), mass=model.mass,
                       friction=model.friction, restitution=model.restitution,
                       source_patches=list(source_patches), extras=extras)
