"""The OMI physics extensions (omigroup/gltf-extensions, the version Godot 4 reads), written from plain data.

* ``OMI_physics_body`` on each body node: ``motion`` ``{"type": "dynamic",
  "mass", "linearVelocity": [0,0,0], "angularVelocity": [0,0,0],
  "centerOfMass": [0,0,0]}`` (the node origin IS the centre of mass, see
  scene_build), or ``{"type": "static"}`` for fixed objects; one child node
  per collider part with ``{"collider": {"shape": i}}``.  One room node holds
  the room's box colliders as a static body (``extras.quake_room``).
* ``OMI_physics_shape`` at document level: ``{"type": "box", "box":
  {"size": [...]}}`` and ``{"type": "convex", "convex": {"mesh": m}}``; hull
  meshes are appended to the binary chunk (positions + indices), referenced
  by the shapes only.
* friction and restitution travel in each body node's ``extras``
  (``quake_friction``, ``quake_restitution``; OMI has no material yet): the
  material values (docs/scene_model.md: a contact's coefficient is the
  geometric mean of its two bodies' values).

Bodies come as dicts (the Blender layer gathers them from the scene,
``blender/export_gltf.physics_bodies``): ``{"node", "id", "type": "dynamic" |
"static", "mass", "friction", "restitution", "parts": [part...]}``; a part is
``{"name", "kind": "box" | "convex", "size" (box, scene axes), "vertices"
(convex: points in the part's frame, scene axes), "translation",
"rotation" [w, x, y, z]}`` relative to its body.  The room is ``{"parts",
"friction", "restitution"}`` with parts in the room frame.
"""
from __future__ import annotations

import numpy as np

from .glb import GlbBuilder, box_size_gltf, to_gltf_quat, to_gltf_vec, to_gltf_vecs

OMI_BODY = "OMI_physics_body"
OMI_SHAPE = "OMI_physics_shape"
ROOM_BODY_NAME = "Room.colliders"   # renamed "Room" once it holds the shell, lights and camera


def _part_node(b: GlbBuilder, shapes: list, part: dict) -> int:
    if part["kind"] == "box":
        shapes.append({"type": "box", "box": {"size": box_size_gltf(part["size"])}})
    else:
        import trimesh
        hull = trimesh.convex.convex_hull(np.asarray(part["vertices"], float))
        shapes.append({"type": "convex", "convex": {"mesh": b.mesh(part["name"], to_gltf_vecs(hull.vertices),
                                                                   hull.faces)}})
    node = {"name": part["name"], "extensions": {OMI_BODY: {"collider": {"shape": len(shapes) - 1}}}}
    t = np.asarray(part.get("translation", (0, 0, 0)), float)
    q = np.asarray(part.get("rotation", (1, 0, 0, 0)), float)
    if np.any(np.abs(t) > 0):
        node["translation"] = to_gltf_vec(t)
    if np.any(np.abs(q - [1, 0, 0, 0]) > 0):
        node["rotation"] = to_gltf_quat(q / np.linalg.norm(q))
    return b.node(node)


def add_omi_physics(doc: dict, binary: bytes, bodies: list[dict], room: dict | None = None, *,
                    extras: dict | None = None) -> tuple[dict, bytes]:
    """Add OMI_physics_body / OMI_physics_shape for ``bodies`` (on their existing nodes) and ``room``."""
    b = GlbBuilder(doc, binary)
    shapes: list = []
    by_name = {n.get("name"): i for i, n in enumerate(doc["nodes"])}
    for body in bodies:
        ni = by_name.get(body["node"])
        if ni is None:
            continue
        if body["type"] == "dynamic":
            motion = {"type": "dynamic", "mass": float(body["mass"]), "linearVelocity": [0.0, 0.0, 0.0],
                      "angularVelocity": [0.0, 0.0, 0.0], "centerOfMass": [0.0, 0.0, 0.0]}
        else:
            motion = {"type": "static"}
        node = doc["nodes"][ni]
        node.setdefault("extensions", {})[OMI_BODY] = {"motion": motion}
        node.setdefault("extras", {}).update(quake_id=body["id"], quake_friction=float(body["friction"]),
                                             quake_restitution=float(body["restitution"]))
        for part in body["parts"]:
            child = _part_node(b, shapes, part)
            doc["nodes"][ni].setdefault("children", []).append(child)
    if room and room.get("parts"):
        children = [_part_node(b, shapes, part) for part in room["parts"]]
        node = b.node({"name": ROOM_BODY_NAME, "children": children,
                       "extensions": {OMI_BODY: {"motion": {"type": "static"}}},
                       "extras": {"quake_room": True, "quake_friction": float(room["friction"]),
                                  "quake_restitution": float(room["restitution"])}})
        sc = doc.setdefault("scenes", [{"nodes": []}])[doc.get("scene", 0)]
        sc.setdefault("nodes", []).append(node)
    doc.setdefault("extensions", {})[OMI_SHAPE] = {"shapes": shapes}
    used = doc.setdefault("extensionsUsed", [])
    for ext in (OMI_BODY, OMI_SHAPE):
        if ext not in used:
            used.append(ext)
    if extras:
        doc.setdefault("extras", {}).update(extras)
    return b.finish()


__all__ = ["add_omi_physics", "OMI_BODY", "OMI_SHAPE", "ROOM_BODY_NAME"]
