"""The experience as one .glb: meshes, baked motion, lights, camera, physics shapes (thesis 3.6.1).

Blender's glTF exporter writes the meshes, materials, lights
(KHR_lights_punctual; it has no area lights, so those become empty nodes)
and the preview camera; the collider helper objects are hidden in renders and
left out (``use_renderable``).  The motion is ONE glTF animation (a player
starts every object together), time 0 = the first frame of the experience.
By default it is written here from the recorded arrays
(:func:`add_recorded_animation`: exact, lossless key dropping for objects at
rest, 20x faster than the exporter's per-frame re-sampling); the exporter's
own animation (``export_animation_mode='SCENE'``,
``export_optimize_animation_size``) is used when no recording is passed.

glTF carries no physics, so the GLB's JSON chunk is then rewritten to add
the OMI physics extensions (omigroup/gltf-extensions, the version Godot 4
reads):

* ``OMI_physics_body`` on each object node: ``motion`` ``{"type":
  "dynamic", "mass", "linearVelocity": [0,0,0], "angularVelocity": [0,0,0],
  "centerOfMass": [0,0,0]}`` (the node origin IS the centre of mass, see
  scene_build), or ``{"type": "static"}`` for fixed objects; one child node
  per collider part with ``{"collider": {"shape": i}}``.  A room node holds
  the room's box colliders as a static body.
* ``OMI_physics_shape`` at document level: ``{"type": "box", "box":
  {"size": [...]}}`` and ``{"type": "convex", "convex": {"mesh": m}}``; hull
  meshes are appended to the binary chunk (positions + indices), referenced
  by the shapes only.
* friction and restitution travel in each body node's ``extras``
  (``quake_friction``, ``quake_restitution``; OMI has no material yet):
  the material values (docs/scene_model.md: a contact's coefficient is the
  geometric mean of its two bodies' values), not Bullet's sqrt of them.

Coordinates: glTF is Y up; scene (x, y, z) -> glTF (x, z, -y), the
exporter's own mapping, applied to part offsets, rotations and box sizes
(a box's own Y and Z edges swap).
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ..atomic import atomic_path
from ..gltf.animation import add_recorded_animation, needed_keys
from ..gltf.experience import add_area_light_standins, baked_variant, gather_room, loader_safe_names
from ..gltf.validator import validate_glb  # noqa: F401  (re-exported)
from ..gltf.glb import (GlbBuilder, box_size_gltf, read_glb, to_gltf_quat, to_gltf_vec, to_gltf_vecs, write_glb)
from ..scene_model.contact import material_friction

OMI_BODY = "OMI_physics_body"
OMI_SHAPE = "OMI_physics_shape"
ROOM_BODY_NAME = "Room.colliders"   # renamed "Room" once it holds the shell, lights and camera


def _shape(b: GlbBuilder, spec: dict) -> int:
    b.shapes.append(spec)
    return len(b.shapes) - 1


def _shape_for_part(b: GlbBuilder, part_ob) -> dict:
    """Shape + collider child node for one Blender collider part (local to its parent)."""
    rb = part_ob.rigid_body
    me = part_ob.data
    verts = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", verts)
    verts = verts.reshape(-1, 3).astype(np.float64)
    if rb.collision_shape == "BOX":
        size = np.asarray(part_ob.get("quake_box_size", verts.max(axis=0) - verts.min(axis=0)), float)
        centre = (verts.max(axis=0) + verts.min(axis=0)) / 2   # zero for the boxes scene_build makes
        idx = _shape(b, {"type": "box", "box": {"size": box_size_gltf(size)}})
    else:
        import trimesh
        hull = trimesh.convex.convex_hull(verts)
        idx = _shape(b, {"type": "convex", "convex": {"mesh": b.mesh(part_ob.name, to_gltf_vecs(hull.vertices), hull.faces)}})
        centre = np.zeros(3)
    q = np.array(part_ob.rotation_quaternion, dtype=float)
    rot = np.array(part_ob.rotation_quaternion.to_matrix(), dtype=float)
    t = np.array(part_ob.location, dtype=float) + rot @ centre
    node = {"name": part_ob.name, "extensions": {OMI_BODY: {"collider": {"shape": idx}}}}
    if np.any(np.abs(t) > 0):
        node["translation"] = to_gltf_vec(t)
    if np.any(np.abs(q - [1, 0, 0, 0]) > 0):
        node["rotation"] = to_gltf_quat(q / np.linalg.norm(q))
    return node


def add_physics_extensions(doc: dict, binary: bytes, *, scene=None, extras: dict | None = None) -> tuple[dict, bytes]:
    """Add OMI_physics_body / OMI_physics_shape for the objects and room colliders of ``scene``."""
    scene = scene or bpy.context.scene
    b = GlbBuilder(doc, binary)
    b.shapes = []
    by_name = {n.get("name"): i for i, n in enumerate(doc["nodes"])}
    for ob in scene.objects:
        if ob.get("quake_role") != "object" or ob.rigid_body is None:
            continue
        ni = by_name.get(ob.name)
        if ni is None:
            continue
        node = doc["nodes"][ni]
        rb = ob.rigid_body
        if rb.type == "ACTIVE":
            motion = {"type": "dynamic", "mass": float(rb.mass), "linearVelocity": [0.0, 0.0, 0.0],
                      "angularVelocity": [0.0, 0.0, 0.0], "centerOfMass": [0.0, 0.0, 0.0]}
        else:
            motion = {"type": "static"}
        node.setdefault("extensions", {})[OMI_BODY] = {"motion": motion}
        node.setdefault("extras", {}).update(quake_id=ob["quake_id"], quake_friction=material_friction(rb.friction),
                                             quake_restitution=float(rb.restitution))
        parts = sorted((c for c in ob.children if c.get("quake_role") == "part" and c.rigid_body is not None),
                       key=lambda c: int(c.get("quake_part", 0)))
        for part in parts:
            child = b.node(_shape_for_part(b, part))
            doc["nodes"][ni].setdefault("children", []).append(child)
    room_parts = sorted((o for o in scene.objects if o.get("quake_role") == "room_collider" and o.rigid_body),
                        key=lambda o: int(o.get("quake_part", 0)))
    if room_parts:
        children = []
        for part in room_parts:
            children.append(b.node(_shape_for_part(b, part)))   # room colliders are in the room frame
        friction = material_friction(room_parts[0].rigid_body.friction)
        restitution = float(room_parts[0].rigid_body.restitution)
        room = b.node({"name": ROOM_BODY_NAME, "children": children,
                       "extensions": {OMI_BODY: {"motion": {"type": "static"}}},
                       "extras": {"quake_room": True, "quake_friction": friction,
                                  "quake_restitution": restitution}})
        sc = doc.setdefault("scenes", [{"nodes": []}])[doc.get("scene", 0)]
        sc.setdefault("nodes", []).append(room)
    doc.setdefault("extensions", {})[OMI_SHAPE] = {"shapes": b.shapes}
    used = doc.setdefault("extensionsUsed", [])
    for ext in (OMI_BODY, OMI_SHAPE):
        if ext not in used:
            used.append(ext)
    if extras:
        doc.setdefault("extras", {}).update(extras)
    return b.finish()


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------
def area_lights(scene) -> list[dict]:
    """The scene's area lights as plain data for :func:`quake_addon.gltf.experience.add_area_light_standins`."""
    out = []
    for ob in scene.objects:
        if ob.type != "LIGHT" or ob.data.type != "AREA":
            continue
        rot = np.array(ob.matrix_world.to_3x3().normalized(), dtype=float)
        out.append({"name": ob.name, "power_w": float(ob.data.energy), "colour": [float(c) for c in ob.data.color],
                    "size_m": float(ob.data.size), "direction": [float(x) for x in rot @ [0.0, 0.0, -1.0]]})
    return out


def room_node_names(scene) -> list[str]:
    """Names of the nodes fixed to the room (shell, lights, cameras): children of the room body in the glTF."""
    return [ob.name for ob in scene.objects if ob.get("quake_role") in ("room_shell", "light", "camera")]


def export_glb_document(*, scene=None, extras: dict | None = None, cameras: bool = True,
                        recorded: dict | None = None) -> tuple[dict, bytes]:
    """The current scene as a glTF document and binary chunk: meshes, motion, lights, OMI physics.

    ``recorded``: ``{"names", "times", "positions", "quaternions"}`` (see
    :func:`quake_addon.gltf.animation.add_recorded_animation`): the animation
    is written from these arrays, fast and within stated tolerances
    (Blender's exporter re-samples every frame through the dependency graph:
    15 objects x 7261 frames took 10-17 s against under 1 s).  Without it
    Blender's exporter writes the keyframed animation
    (``export_animation_mode='SCENE'``, one animation, time 0 at the first
    frame, ``export_optimize_animation_size``).  ``extras``: JSON added to
    the document's ``extras`` (e.g. the shake start).  Area lights get spot
    stand-ins; the room body (``Room``) holds the shell, lights and cameras
    (:func:`quake_addon.gltf.experience.gather_room`); names are still
    Blender's.
    """
    import tempfile

    scene = scene or bpy.context.scene
    with tempfile.TemporaryDirectory(prefix="quake-glb-") as tmp_dir:
        tmp = Path(tmp_dir) / "export.glb"
        bpy.ops.export_scene.gltf(
            filepath=str(tmp), export_format="GLB", use_renderable=True, export_yup=True,
            export_animations=recorded is None, export_animation_mode="SCENE",
            export_anim_scene_split_object=False, export_frame_range=True, export_anim_slide_to_zero=True,
            export_force_sampling=True, export_optimize_animation_size=True, export_lights=True,
            export_cameras=cameras, export_extras=False, export_apply=False)
        doc, binary = read_glb(tmp.read_bytes())
    if recorded is not None:
        doc, binary = add_recorded_animation(doc, binary, list(recorded["names"]), recorded["times"],
                                             recorded["positions"], recorded["quaternions"])
    doc, binary = add_physics_extensions(doc, binary, scene=scene, extras=extras)
    add_area_light_standins(doc, area_lights(scene))
    gather_room(doc, room_node_names(scene))
    return doc, binary


def write_glb_file(path, doc: dict, binary: bytes) -> Path:
    """Write a GLB atomically (a reader never sees half a file)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(write_glb(doc, binary))
    return path


def export_glb(path, *, scene=None, extras: dict | None = None, cameras: bool = True,
               recorded: dict | None = None) -> Path:
    """Export the current scene to ``path`` (.glb): the baked variant with loader-safe names, atomically.

    See :func:`export_glb_document`; the furniture bodies are ``kinematic``
    (they follow the animation, :func:`quake_addon.gltf.experience.baked_variant`).
    """
    doc, binary = export_glb_document(scene=scene, extras=extras, cameras=cameras, recorded=recorded)
    doc = baked_variant(doc)
    loader_safe_names(doc)
    return write_glb_file(path, doc, binary)


__all__ = ["export_glb", "export_glb_document", "write_glb_file", "area_lights", "add_physics_extensions",
           "add_recorded_animation", "needed_keys", "read_glb", "write_glb", "validate_glb", "to_gltf_vec",
           "to_gltf_quat", "box_size_gltf", "OMI_BODY", "OMI_SHAPE"]
