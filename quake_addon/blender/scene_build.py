"""Build a Blender rigid-body scene from a scene model, and write artists' edits back (thesis 3.6).

The room is the inertial frame of thesis 3.1.1: its shell and box colliders
never move; the shaking reaches the objects as a changing gravity
(:mod:`quake_addon.blender.physics`).  What :func:`build_scene` makes:

* collections "Room" (the shell mesh), "Objects" (one mesh per scene-model
  object), "Lights", "Colliders" (every collision shape, hidden in renders);
* the room: one PASSIVE rigid body per ``room.colliders`` box (shape BOX);
* each object: a rigid body whose shape is COMPOUND, built from child
  objects, one per collider part (BOX or CONVEX_HULL), parented to it.
  ACTIVE, or PASSIVE when ``fixed``.

Centre of mass.  Blender's rigid bodies take the object's ORIGIN as the
centre of mass (Bullet gets the object transform as the body transform).  A
scanned object's origin usually sits on its base (scene-model convention), so
using it would make every object unrealistically hard to topple.  Each
Blender object's origin is therefore put at the volume-weighted centroid of
its collider parts (:func:`collider_centre_of_mass`, the density being
uniform); mesh vertices and parts are offset by it.  The offset is stored on
the object (``quake_com``), and scene-model poses are recovered as
``location = origin - R @ com``.  Bullet's inertia for compound and hull
shapes is that of the shape's bounding box (``btCompoundShape``'s
approximation), about the origin.

Parameters chosen on purpose:

* ``collision_margin`` :data:`COLLISION_MARGIN_M` = 2 mm, ``use_margin`` on.
  Blender's default 4 cm would round a 5 cm ornament into a pebble: Bullet
  embeds a box's margin inside the box (the corners get a 2 mm radius, the
  faces stay exact), and a convex hull's surface lies the margin OUTSIDE its
  points (2 mm of extra skin, well inside scan accuracy).  Much below 1 mm
  Bullet's penetration recovery becomes jittery at 120 Hz.
* damping :data:`LINEAR_DAMPING` / :data:`ANGULAR_DAMPING` = 0.01 per second
  (Blender's 0.04 / 0.1 are for game feel).  Air drag on furniture is
  negligible: 0.5 rho Cd A v^2 on a 0.7 kg ornament (A = 0.02 m^2, v = 1 m/s)
  decelerates it by 0.015 m/s^2, 1.5 % of its speed per second; on a 40 kg
  box ten times less.  0.01 /s stays at or below real drag for light objects
  and damps nothing that matters for toppling.
* ``use_deactivation`` off: a sleeping body ignores a sudden change of
  gravity and would never feel the quake (blender-facts.md).
* friction: Bullet multiplies two bodies' values, so each body gets
  sqrt(mu) of its material value mu and a contact gets sqrt(mu_a mu_b), the
  pair rule of docs/scene_model.md (:mod:`quake_addon.scene_model.contact`);
  the material value is also kept as the custom property ``quake_friction``.
  Restitution is the scene model's value (Bullet: the product).

Every object created carries custom properties: ``quake_role`` ("object",
"part", "room_collider", "room_shell", "light", "camera") and ``quake_id``
(scene-model id; for parts the parent's id with ``quake_part`` = index).
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import bpy
import numpy as np

from ..scene_model import (
    BoxCollider, SceneModel, read_mesh_data, resolve_inside, save_scene_model,
)
from ..scene_model.contact import engine_friction, material_friction
from ..geometry import quat_to_matrix, yaw_of

COLLISION_MARGIN_M = 0.002
LINEAR_DAMPING = 0.01
ANGULAR_DAMPING = 0.01
EYE_HEIGHT_M = 1.6           # preview camera above the floor at the first scan spot
COLLECTIONS = ("Room", "Objects", "Lights", "Colliders")
RIGID_BODY_COLLECTION = "RigidBodyWorld"
# Blender names for things that are not scene-model objects contain '.', which ids never do.
SHELL_NAME = "Room.shell"
CAMERA_NAME = "Viewer"


def room_collider_name(k: int) -> str:
    return f"Room.collider.{k:03d}"


def part_name(object_id: str, k: int) -> str:
    return f"{object_id}.part.{k:03d}"


def light_name(light_id: str) -> str:
    return f"Light.{light_id}"


# --------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------
def collider_centre_of_mass(obj) -> np.ndarray:
    """Volume-weighted centroid of an object's collider parts, object space (m).

    Uniform density; overlapping parts count twice, as in the scene model's
    density-to-mass rule.  A hull's centroid is that of its solid (trimesh).
    """
    import trimesh

    total = 0.0
    acc = np.zeros(3)
    for part in obj.colliders:
        if isinstance(part, BoxCollider):
            vol, c = part.volume(), np.asarray(part.center, float)
        else:
            hull = trimesh.convex.convex_hull(np.asarray(part.points, float))
            vol, c = float(hull.volume), np.asarray(hull.center_mass, float)
        total += vol
        acc += vol * c
    return acc / total


def quat_normalised(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


def yaw_deg(q) -> float:
    """Heading (rotation about Z) of a [w, x, y, z] quaternion, degrees."""
    return math.degrees(yaw_of(quat_to_matrix(q)))


_BOX_FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])


def _box_vertices(size) -> np.ndarray:
    half = np.asarray(size, float) / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return signs * half


# --------------------------------------------------------------------------
# bpy helpers
# --------------------------------------------------------------------------
def reset_blender() -> None:
    """Empty factory scene, metric metres, Z up (Blender's native axis)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    units = bpy.context.scene.unit_settings
    units.system = "METRIC"
    units.scale_length = 1.0
    units.length_unit = "METERS"
    units.mass_unit = "KILOGRAMS"


def mesh_from_arrays(name: str, vertices, faces, *, vertex_colors=None, uv=None, face_size: int = 3):
    """A Blender mesh from numpy arrays via ``foreach_set`` (10x faster than from_pydata).

    vertices (N, 3) m; faces (M, face_size) indices; vertex_colors (N, 4)
    uint8 sRGB (a BYTE_COLOR point attribute "Col"); uv (N, 2) per vertex
    (written per face corner as layer "UVMap").
    """
    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, face_size)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.ravel())
    me.loops.add(f.size)
    me.loops.foreach_set("vertex_index", f.ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, f.size, face_size, dtype=np.int32))
    if uv is not None:
        layer = me.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", np.asarray(uv, np.float32)[f.ravel()].ravel())
    if vertex_colors is not None:
        attr = me.color_attributes.new("Col", "BYTE_COLOR", "POINT")
        attr.data.foreach_set("color_srgb", (np.asarray(vertex_colors, np.float32) / 255.0).ravel())
    me.update()
    me.validate(clean_customdata=False)
    return me


def _material(name: str, *, image_path: Path | None, use_vertex_colors: bool):
    mat = bpy.data.materials.new(name)
    nt = mat.node_tree
    bsdf = nt.nodes.get("Principled BSDF")
    bsdf.inputs["Roughness"].default_value = 0.7
    if image_path is not None:
        tex = nt.nodes.new("ShaderNodeTexImage")
        img = bpy.data.images.load(str(image_path), check_existing=True)
        img.pack()  # the .blend stays self-contained
        tex.image = img
        nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    elif use_vertex_colors:
        col = nt.nodes.new("ShaderNodeVertexColor")
        col.layer_name = "Col"
        nt.links.new(col.outputs["Color"], bsdf.inputs["Base Color"])
    else:
        bsdf.inputs["Base Color"].default_value = (0.6, 0.6, 0.6, 1.0)
    return mat


def _load_mesh(folder: Path, relpath: str, texture: str | None, name: str, offset=None):
    data = read_mesh_data(folder, relpath)
    verts = data.vertices if offset is None else data.vertices - offset
    me = mesh_from_arrays(name, verts, data.faces, vertex_colors=data.vertex_colors, uv=data.uv)
    image = resolve_inside(folder, texture, must_exist=True, field="texture") if texture and data.uv is not None else None
    me.materials.append(_material(f"{name}.material", image_path=image,
                                  use_vertex_colors=data.vertex_colors is not None))
    return me


def _link(obj, collection) -> None:
    collection.objects.link(obj)


def _rigid_body(obj, rbw_collection, *, body_type: str, shape: str):
    """Give ``obj`` a rigid body (linking to the world's collection creates it)."""
    rbw_collection.objects.link(obj)
    rb = obj.rigid_body
    rb.type = body_type
    rb.collision_shape = shape
    rb.use_margin = True
    rb.collision_margin = COLLISION_MARGIN_M
    rb.use_deactivation = False
    rb.linear_damping = LINEAR_DAMPING
    rb.angular_damping = ANGULAR_DAMPING
    return rb


def ensure_rigidbody_world(scene):
    if scene.rigidbody_world is None:
        with bpy.context.temp_override(scene=scene):
            bpy.ops.rigidbody.world_add()
    rbw = scene.rigidbody_world
    if rbw.collection is None:
        rbw.collection = bpy.data.collections.new(RIGID_BODY_COLLECTION)
    return rbw


# --------------------------------------------------------------------------
# build
# --------------------------------------------------------------------------
def build_scene(model: SceneModel, folder, *, camera: bool = True, reset: bool = True) -> dict:
    """Reset Blender and build the rigid-body scene of ``model`` (its files in ``folder``).

    ``reset``: start from an empty factory scene (``read_factory_settings``,
    which also unregisters add-ons and clears handlers: right for the CLI and
    scripts).  From an add-on operator pass ``reset=False`` and call it in an
    empty scene.

    Returns a dict: ``objects`` {id: Blender object (origin at the centre of
    mass)}, ``parts`` {id: [collider child objects]}, ``com`` {id: (3,)
    centre of mass in object space}, ``dynamic_ids`` (ids of ACTIVE bodies
    in model order), ``room_shell``, ``room_colliders`` [objects],
    ``lights`` {id: object}, ``camera`` (object or None), ``collections``
    {name: collection}.  Thesis 3.6.1: the scene a game engine would run.
    """
    folder = Path(folder)
    if reset:
        reset_blender()
    scene = bpy.context.scene
    cols = {}
    for name in COLLECTIONS:
        col = bpy.data.collections.new(name)
        scene.collection.children.link(col)
        cols[name] = col
    cols["Colliders"].hide_render = True
    rbw = ensure_rigidbody_world(scene)
    rbc = rbw.collection

    # room shell (visual only) and its passive box colliders
    room = model.room
    shell = bpy.data.objects.new(SHELL_NAME, _load_mesh(folder, room.shell_mesh, room.shell_texture, SHELL_NAME))
    shell["quake_role"] = "room_shell"
    _link(shell, cols["Room"])
    room_colliders = []
    for k, box in enumerate(room.colliders):
        name = room_collider_name(k)
        ob = bpy.data.objects.new(name, mesh_from_arrays(name, _box_vertices(box.size), _BOX_FACES, face_size=4))
        ob.rotation_mode = "QUATERNION"
        ob.location = box.center
        ob.rotation_quaternion = quat_normalised(box.rotation)
        ob.display_type = "WIRE"
        ob.hide_render = True
        ob["quake_role"] = "room_collider"
        ob["quake_part"] = k
        ob["quake_box_size"] = [float(x) for x in box.size]
        _link(ob, cols["Colliders"])
        rb = _rigid_body(ob, rbc, body_type="PASSIVE", shape="BOX")
        rb.friction = engine_friction(room.friction)
        ob["quake_friction"] = float(room.friction)
        rb.restitution = room.restitution
        room_colliders.append(ob)

    objects, parts, coms, dynamic_ids = {}, {}, {}, []
    for so in model.objects:
        com = collider_centre_of_mass(so)
        me = _load_mesh(folder, so.mesh, so.texture, so.id, offset=com)
        ob = bpy.data.objects.new(so.id, me)
        ob.rotation_mode = "QUATERNION"
        q = quat_normalised(so.pose.rotation)
        ob.location = np.asarray(so.pose.location, float) + quat_to_matrix(q) @ com
        ob.rotation_quaternion = q
        ob["quake_role"] = "object"
        ob["quake_id"] = so.id
        ob["quake_com"] = [float(x) for x in com]
        _link(ob, cols["Objects"])
        rb = _rigid_body(ob, rbc, body_type="PASSIVE" if so.fixed else "ACTIVE", shape="COMPOUND")
        rb.mass = so.effective_mass
        rb.friction = engine_friction(so.friction)
        ob["quake_friction"] = float(so.friction)
        rb.restitution = so.restitution
        children = []
        for k, part in enumerate(so.colliders):
            name = part_name(so.id, k)
            if isinstance(part, BoxCollider):
                pm = mesh_from_arrays(name, _box_vertices(part.size), _BOX_FACES, face_size=4)
                shape, loc, rot = "BOX", np.asarray(part.center, float) - com, quat_normalised(part.rotation)
            else:
                import trimesh
                hull = trimesh.convex.convex_hull(np.asarray(part.points, float))
                pm = mesh_from_arrays(name, np.asarray(hull.vertices) - com, hull.faces)
                shape, loc, rot = "CONVEX_HULL", np.zeros(3), np.array([1.0, 0, 0, 0])
            ch = bpy.data.objects.new(name, pm)
            ch.parent = ob        # parent inverse stays identity: local = parent frame
            ch.rotation_mode = "QUATERNION"
            ch.location = loc
            ch.rotation_quaternion = rot
            ch.display_type = "WIRE"
            ch.hide_render = True
            ch["quake_role"] = "part"
            ch["quake_id"] = so.id
            ch["quake_part"] = k
            if isinstance(part, BoxCollider):
                ch["quake_box_size"] = [float(x) for x in part.size]   # exact, the mesh is float32
            _link(ch, cols["Colliders"])
            crb = _rigid_body(ch, rbc, body_type=rb.type, shape=shape)
            crb.friction, crb.restitution = engine_friction(so.friction), so.restitution
            children.append(ch)
        objects[so.id], parts[so.id], coms[so.id] = ob, children, com
        if not so.fixed:
            dynamic_ids.append(so.id)

    lights = {}
    for light in model.lights:
        ld = bpy.data.lights.new(light_name(light.id), "AREA" if light.type == "area" else "POINT")
        ld.energy = light.power
        ld.color = light.colour
        if light.type == "area":
            ld.shape = "SQUARE"
            ld.size = light.size if light.size is not None else 0.5
        elif light.size is not None:
            ld.shadow_soft_size = light.size
        lo = bpy.data.objects.new(light_name(light.id), ld)
        lo.rotation_mode = "QUATERNION"
        lo.location = light.position
        lo.rotation_quaternion = quat_normalised(light.rotation)
        lo["quake_role"] = "light"
        lo["quake_id"] = light.id
        _link(lo, cols["Lights"])
        lights[light.id] = lo

    cam = None
    if camera and model.scan_spots:
        spot = model.scan_spots[0]
        cd = bpy.data.cameras.new(CAMERA_NAME)
        cd.lens = 18.0
        cam = bpy.data.objects.new(CAMERA_NAME, cd)
        cam.location = (spot.pose.location[0], spot.pose.location[1], room.z_min + EYE_HEIGHT_M)
        # Blender cameras look along local -Z; X by 90 degrees looks along +Y, then turn to the spot's +X.
        cam.rotation_euler = (math.pi / 2, 0.0, math.radians(yaw_deg(spot.pose.rotation) - 90.0))
        cam["quake_role"] = "camera"
        cam["quake_id"] = spot.id
        scene.collection.objects.link(cam)
        scene.camera = cam

    return {"objects": objects, "parts": parts, "com": coms, "dynamic_ids": dynamic_ids,
            "room_shell": shell, "room_colliders": room_colliders, "lights": lights, "camera": cam,
            "collections": cols}


# --------------------------------------------------------------------------
# write back
# --------------------------------------------------------------------------
POSE_TOLERANCE_M = 1e-5       # Blender stores float32: ~1e-7 m at room scale; ignore round-off
ROTATION_TOLERANCE = 1e-5     # quaternion component
VALUE_RTOL = 1e-5             # mass, friction, restitution (float32 relative precision ~6e-8)


def _changed(a: float, b: float, rtol: float = VALUE_RTOL) -> bool:
    return abs(a - b) > rtol * max(abs(a), abs(b), 1e-9)


def write_back(model: SceneModel, folder, *, save: bool = True) -> SceneModel:
    """The scene model with the artist's edits in the current Blender scene; saved atomically.

    Taken from Blender (objects found by their ``quake_id``): an object's pose
    (its world transform, converted back from the centre-of-mass origin; not
    for objects carrying recorded animation, whose current transform is a
    frame of the quake), its rigid-body mass, friction, restitution and type
    (PASSIVE = fixed), a light's position, power and colour.  Objects and
    lights deleted in Blender are removed.  Differences below float32
    round-off are ignored, so an untouched scene writes back the same model.
    ``save``: write ``folder/scene.json`` via ``save_scene_model`` (validated,
    atomic).
    """
    bpy.context.view_layer.update()   # world matrices of edited objects are stale until evaluated
    new = copy.deepcopy(model)
    by_id = {}
    lights_by_id = {}
    for ob in bpy.data.objects:
        role = ob.get("quake_role")
        if role == "object":
            by_id[ob["quake_id"]] = ob
        elif role == "light":
            lights_by_id[ob["quake_id"]] = ob
    kept = []
    for so in new.objects:
        ob = by_id.get(so.id)
        if ob is None:
            continue  # deleted by the artist
        kept.append(so)
        animated = ob.animation_data is not None and ob.animation_data.action is not None
        if not animated:
            rot = quat_normalised(np.array(ob.matrix_world.to_quaternion(), dtype=float))
            com = np.asarray(ob.get("quake_com", [0.0, 0.0, 0.0]), float)
            loc = np.array(ob.matrix_world.translation, dtype=float) - quat_to_matrix(rot) @ com
            old_rot = quat_normalised(so.pose.rotation)
            if np.dot(rot, old_rot) < 0:
                rot = -rot
            if np.max(np.abs(loc - np.asarray(so.pose.location))) > POSE_TOLERANCE_M:
                so.pose.location = tuple(float(x) for x in loc)
            if np.max(np.abs(rot - old_rot)) > ROTATION_TOLERANCE:
                so.pose.rotation = tuple(float(x) for x in rot / np.linalg.norm(rot))
        rb = ob.rigid_body
        if rb is not None:
            if _changed(rb.mass, so.effective_mass):
                so.mass = float(rb.mass)
            if _changed(material_friction(rb.friction), so.friction):
                so.friction = material_friction(rb.friction)
            if _changed(rb.restitution, so.restitution):
                so.restitution = float(rb.restitution)
            so.fixed = rb.type == "PASSIVE"
    new.objects = kept
    lights = []
    for light in new.lights:
        lo = lights_by_id.get(light.id)
        if lo is None:
            continue
        lights.append(light)
        pos = np.array(lo.matrix_world.translation, dtype=float)
        if np.max(np.abs(pos - np.asarray(light.position))) > POSE_TOLERANCE_M:
            light.position = tuple(float(x) for x in pos)
        if _changed(lo.data.energy, light.power):
            light.power = float(lo.data.energy)
        colour = np.array(lo.data.color, dtype=float)
        if np.max(np.abs(colour - np.asarray(light.colour))) > 1e-5:
            light.colour = tuple(float(x) for x in colour)
    new.lights = lights
    new = new.validate()
    if save:
        save_scene_model(new, folder)
    return new


__all__ = ["build_scene", "write_back", "collider_centre_of_mass", "mesh_from_arrays", "reset_blender",
           "ensure_rigidbody_world", "yaw_deg", "COLLISION_MARGIN_M", "LINEAR_DAMPING", "ANGULAR_DAMPING",
           "room_collider_name", "part_name", "light_name"]
