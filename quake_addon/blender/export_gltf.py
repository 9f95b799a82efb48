"""The experience as glTF: Blender's exporter plus what it cannot write (thesis 3.6.1).

Blender's glTF exporter writes the meshes, materials, point lights
(KHR_lights_punctual; it has no area lights, so those become empty nodes)
and the preview camera; the collider helper objects are hidden in renders and
left out (``use_renderable``).  Everything else is plain Python in
``quake_addon/gltf/`` and only fed from the scene here:

* the motion, ONE animation written from the recorded arrays
  (:mod:`quake_addon.gltf.animation`: tolerance-bounded keys, int16
  rotations, 20x faster than the exporter's per-frame re-sampling); the
  exporter's own animation when no recording is passed;
* the OMI physics extensions from :func:`physics_bodies`
  (:mod:`quake_addon.gltf.physics`: bodies, collider shapes, masses, the
  material friction and restitution in ``extras``);
* spot stand-ins for the area lights (:func:`area_lights`), the room as one
  body holding shell, lights and camera, the baked variant, loader-safe names
  (:mod:`quake_addon.gltf.experience`).

Coordinates: glTF is Y up; scene (x, y, z) -> glTF (x, z, -y), the
exporter's own mapping (:mod:`quake_addon.gltf.glb`).
"""
from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ..atomic import atomic_path
from ..gltf.animation import add_recorded_animation, needed_keys
from ..gltf.experience import add_area_light_standins, baked_variant, gather_room, loader_safe_names
from ..gltf.validator import validate_glb  # noqa: F401  (re-exported)
from ..gltf.glb import read_glb, to_gltf_quat, to_gltf_vec, write_glb  # noqa: F401  (re-exported)
from ..gltf.physics import OMI_BODY, OMI_SHAPE, add_omi_physics  # noqa: F401  (OMI_* re-exported)
from ..scene_model.contact import material_friction



def _part(part_ob) -> dict:
    """One Blender collider part as plain data for :func:`quake_addon.gltf.physics.add_omi_physics`."""
    me = part_ob.data
    verts = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", verts)
    verts = verts.reshape(-1, 3).astype(np.float64)
    q = np.array(part_ob.rotation_quaternion, dtype=float)
    rot = np.array(part_ob.rotation_quaternion.to_matrix(), dtype=float)
    if part_ob.rigid_body.collision_shape == "BOX":
        size = np.asarray(part_ob.get("quake_box_size", verts.max(axis=0) - verts.min(axis=0)), float)
        centre = (verts.max(axis=0) + verts.min(axis=0)) / 2   # zero for the boxes scene_build makes
        return {"name": part_ob.name, "kind": "box", "size": size.tolist(),
                "translation": (np.array(part_ob.location, dtype=float) + rot @ centre).tolist(), "rotation": q.tolist()}
    return {"name": part_ob.name, "kind": "convex", "vertices": verts, "translation": list(part_ob.location),
            "rotation": q.tolist()}


def physics_bodies(scene) -> tuple[list[dict], dict | None]:
    """(bodies, room) of ``scene`` as plain data (see :mod:`quake_addon.gltf.physics`)."""
    bodies = []
    for ob in scene.objects:
        if ob.get("quake_role") != "object" or ob.rigid_body is None:
            continue
        rb = ob.rigid_body
        parts = sorted((c for c in ob.children if c.get("quake_role") == "part" and c.rigid_body is not None),
                       key=lambda c: int(c.get("quake_part", 0)))
        bodies.append({"node": ob.name, "id": ob["quake_id"], "type": "dynamic" if rb.type == "ACTIVE" else "static",
                       "mass": float(rb.mass), "friction": material_friction(rb.friction),
                       "restitution": float(rb.restitution), "parts": [_part(p) for p in parts]})
    room_parts = sorted((o for o in scene.objects if o.get("quake_role") == "room_collider" and o.rigid_body),
                        key=lambda o: int(o.get("quake_part", 0)))
    room = None
    if room_parts:
        room = {"parts": [_part(p) for p in room_parts], "friction": material_friction(room_parts[0].rigid_body.friction),
                "restitution": float(room_parts[0].rigid_body.restitution)}
    return bodies, room


def add_physics_extensions(doc: dict, binary: bytes, *, scene=None, extras: dict | None = None) -> tuple[dict, bytes]:
    """Add OMI_physics_body / OMI_physics_shape for the objects and room colliders of ``scene``."""
    bodies, room = physics_bodies(scene or bpy.context.scene)
    return add_omi_physics(doc, binary, bodies, room, extras=extras)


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
           "to_gltf_quat", "physics_bodies", "OMI_BODY", "OMI_SHAPE"]
