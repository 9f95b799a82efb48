"""Touch-up edits of a scene model, for what automation got wrong (the add-on's touch-up tools call these).

* :func:`merge_objects`: two or more objects are one piece of furniture
  (a cabinet's front found as a second object).  The others' meshes and
  collider parts are carried into the first one's object space, masses
  add up, the object is fixed when any part was; a texture becomes vertex
  colours (one texture per object: atlases of several objects are not
  merged).
* :func:`split_object`: one object is several (two desks standing back to
  back).  The mesh's connected pieces become objects; each collider part
  goes with the piece whose bounds hold its centre, a piece without one gets the box
  of its vertices; the mass is shared by collider volume.
* :func:`set_fixed` (bolted, or part of the room: fixed and marked
  ``extras.room_part``), :func:`delete_objects` (a ghost).

Pure numpy + the scene-model I/O; each returns a new validated model and
writes only new mesh files (``save_scene_model`` writes scene.json).
"""
from __future__ import annotations

import copy

import numpy as np

from ..geometry import matrix_to_quat, quat_to_matrix
from .io import read_mesh_data, write_mesh
from .schema import BoxCollider, ConvexHullCollider, SceneModel, SceneModelError, SceneObject


def _object(model: SceneModel, ident: str) -> SceneObject:
    for so in model.objects:
        if so.id == ident:
            return so
    raise SceneModelError(f"no object {ident!r} in the scene model")


def _vertex_colours(folder, so: SceneObject, mesh) -> np.ndarray:
    """(N, 4) uint8 colours of a mesh: its own, else sampled from its texture at the UVs, else grey."""
    n = len(mesh.vertices)
    if mesh.vertex_colors is not None:
        return np.asarray(mesh.vertex_colors, np.uint8)
    if so.texture is not None and mesh.uv is not None:
        from PIL import Image
        from .io import resolve_inside
        with Image.open(resolve_inside(folder, so.texture, field="texture")) as im:
            px = np.asarray(im.convert("RGBA"))
        h, w = px.shape[:2]
        u = np.clip((mesh.uv[:, 0] * (w - 1)).round().astype(int), 0, w - 1)
        v = np.clip(((1.0 - mesh.uv[:, 1]) * (h - 1)).round().astype(int), 0, h - 1)
        return px[v, u]
    return np.full((n, 4), (160, 160, 160, 255), np.uint8)


def _carry_collider(c, m: np.ndarray):
    """A collider part moved by the rigid transform ``m`` (4x4, other object space -> target object space)."""
    r, t = m[:3, :3], m[:3, 3]
    if isinstance(c, BoxCollider):
        rot = matrix_to_quat(r @ quat_to_matrix(c.rotation))
        return BoxCollider(center=tuple(r @ np.asarray(c.center) + t), size=c.size, rotation=tuple(rot),
                           extras=dict(c.extras))
    pts = np.asarray(c.points, float) @ r.T + t
    return ConvexHullCollider(points=tuple(map(tuple, pts)), extras=dict(c.extras))


def merge_objects(model: SceneModel, folder, ids: list[str]) -> SceneModel:
    """One object from ``ids`` (the first keeps its id, name and pose); see the module docstring."""
    if len(ids) < 2 or len(set(ids)) != len(ids):
        raise SceneModelError("merge needs two or more different objects")
    new = copy.deepcopy(model)
    target = _object(new, ids[0])
    others = [_object(new, i) for i in ids[1:]]
    to_target = np.linalg.inv(target.pose.matrix())
    meshes, colours = [], []
    for so in [target, *others]:
        md = read_mesh_data(folder, so.mesh)
        m = to_target @ so.pose.matrix()
        meshes.append((md.vertices @ m[:3, :3].T + m[:3, 3], md.faces))
        colours.append(_vertex_colours(folder, so, md))
        if so is not target:
            target.colliders += [_carry_collider(c, m) for c in so.colliders]
    offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
    verts = np.vstack([v for v, _ in meshes])
    faces = np.vstack([f + o for (_, f), o in zip(meshes, offsets)])
    rel = f"objects/{target.id}-merged.ply"
    write_mesh(folder, rel, verts, faces, vertex_colors=np.vstack(colours))
    total_mass = sum(so.effective_mass for so in [target, *others])
    target.mesh, target.texture = rel, None
    target.mass, target.density = float(total_mass), None
    target.fixed = any(so.fixed for so in [target, *others])
    target.source_patches = [p for so in [target, *others] for p in so.source_patches]
    target.extras = dict(target.extras, merged_from=list(ids))
    new.objects = [so for so in new.objects if so.id not in ids[1:]]
    return new.validate()


def split_object(model: SceneModel, folder, ident: str, *, min_fraction: float = 0.005) -> SceneModel:
    """The connected pieces of ``ident``'s mesh as separate objects (ids ``<id>_a``, ``<id>_b``, ...).

    Pieces with fewer than ``min_fraction`` of the faces (and fewer than 4)
    are crumbs of the reconstruction: they join the piece nearest to them.
    """
    import trimesh
    new = copy.deepcopy(model)
    so = _object(new, ident)
    md = read_mesh_data(folder, so.mesh)
    mesh = trimesh.Trimesh(md.vertices, md.faces, process=False)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    groups = sorted((np.flatnonzero(labels == k) for k in np.unique(labels)), key=len, reverse=True)
    small = max(4, int(min_fraction * len(md.faces)))
    pieces = [g for g in groups if len(g) >= small]
    for crumb in (g for g in groups if len(g) < small):
        if not pieces:
            break
        c = md.vertices[md.faces[crumb].ravel()].mean(axis=0)
        near = int(np.argmin([np.min(np.linalg.norm(md.vertices[md.faces[p].ravel()] - c, axis=1)) for p in pieces]))
        pieces[near] = np.concatenate([pieces[near], crumb])
    if len(pieces) < 2:
        raise SceneModelError(f"object {ident!r} is one piece: nothing to split (cut it in Blender first)")
    colours = _vertex_colours(folder, so, md)
    centres = []
    parts = []
    for p in pieces:
        vids = np.unique(md.faces[p])
        centres.append(md.vertices[vids])
        remap = -np.ones(len(md.vertices), int)
        remap[vids] = np.arange(len(vids))
        parts.append((md.vertices[vids], remap[md.faces[p]], colours[vids]))
    # each collider part goes with the piece whose bounding box is nearest its centre (inside: 0), the
    # smaller box on a tie (a part inside a shelf's box but also inside a box on it goes with the box)
    owner = [[] for _ in pieces]
    boxes = [(v.min(axis=0), v.max(axis=0)) for v in centres]
    for c in so.colliders:
        centre = np.asarray(c.corners(), float).mean(axis=0)
        key = [(float(np.linalg.norm(np.maximum(0, np.maximum(lo - centre, centre - hi)))),
                float(np.prod(hi - lo))) for lo, hi in boxes]
        owner[min(range(len(key)), key=key.__getitem__)].append(c)
    volumes = []
    for k, (v, _f, _c) in enumerate(parts):
        if not owner[k]:
            lo, hi = v.min(axis=0), v.max(axis=0)
            owner[k] = [BoxCollider(center=tuple((lo + hi) / 2), size=tuple(np.maximum(hi - lo, 0.01)))]
        volumes.append(sum(c.volume() for c in owner[k]))
    mass = so.effective_mass
    out = []
    for k, (v, f, c) in enumerate(parts):
        piece = copy.deepcopy(so)
        piece.id = f"{so.id}_{chr(ord('a') + k)}" if k < 26 else f"{so.id}_{k}"
        piece.name = f"{so.name} ({chr(ord('a') + k)})" if k < 26 else f"{so.name} ({k})"
        rel = f"objects/{piece.id}.ply"
        write_mesh(folder, rel, v, f, vertex_colors=c)
        piece.mesh, piece.texture, piece.colliders = rel, None, owner[k]
        piece.mass, piece.density = float(mass * volumes[k] / sum(volumes)), None
        piece.extras = dict(so.extras, split_from=so.id)
        piece.ground_truth_id = None
        out.append(piece)
    at = [o.id for o in new.objects].index(ident)
    new.objects = new.objects[:at] + out + new.objects[at + 1:]
    return new.validate()


def set_fixed(model: SceneModel, ids: list[str], *, fixed: bool = True, room_part: bool = False) -> SceneModel:
    """Objects bolted down (``fixed``) or part of the room (fixed and ``extras.room_part``)."""
    new = copy.deepcopy(model)
    for ident in ids:
        so = _object(new, ident)
        so.fixed = bool(fixed or room_part)
        so.extras = {k: v for k, v in so.extras.items() if k != "room_part"}
        if room_part:
            so.extras["room_part"] = True
    return new.validate()


def delete_objects(model: SceneModel, ids: list[str]) -> SceneModel:
    """Remove objects (ghosts) from the model; their files stay (nothing a user made is deleted)."""
    new = copy.deepcopy(model)
    for ident in ids:
        _object(new, ident)
    new.objects = [so for so in new.objects if so.id not in set(ids)]
    return new.validate()


__all__ = ["merge_objects", "split_object", "set_fixed", "delete_objects"]
