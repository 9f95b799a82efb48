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

import json
import struct
from pathlib import Path

import bpy
import numpy as np

from ..atomic import atomic_path
from ..scene_model.contact import material_friction

GLB_MAGIC = 0x46546C67
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
OMI_BODY = "OMI_physics_body"
OMI_SHAPE = "OMI_physics_shape"
ROOM_BODY_NAME = "Room.colliders"


# --------------------------------------------------------------------------
# GLB container
# --------------------------------------------------------------------------
def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, binary chunk) of a GLB file."""
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2:
        raise ValueError("not a glTF 2.0 binary file")
    offset, doc, binary = 12, None, b""
    while offset < length:
        clen, ctype = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8: offset + 8 + clen]
        if ctype == CHUNK_JSON:
            doc = json.loads(chunk.decode("utf-8"))
        elif ctype == CHUNK_BIN:
            binary = bytes(chunk)
        offset += 8 + clen
    if doc is None:
        raise ValueError("GLB without a JSON chunk")
    return doc, binary


def write_glb(doc: dict, binary: bytes) -> bytes:
    """A GLB from a JSON document and a binary chunk (JSON padded with spaces, BIN with zeros)."""
    js = json.dumps(doc, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    js += b" " * (-len(js) % 4)
    out = [struct.pack("<II", len(js), CHUNK_JSON), js]
    if binary:
        binary = binary + b"\0" * (-len(binary) % 4)
        out += [struct.pack("<II", len(binary), CHUNK_BIN), binary]
    body = b"".join(out)
    return struct.pack("<III", GLB_MAGIC, 2, 12 + len(body)) + body


# --------------------------------------------------------------------------
# axis conversion
# --------------------------------------------------------------------------
def to_gltf_vec(v) -> list[float]:
    x, y, z = (float(a) for a in v)
    return [x, z, -y]


def to_gltf_quat(q) -> list[float]:
    """Scene [w, x, y, z] -> glTF [x, y, z, w] in Y-up axes."""
    w, x, y, z = (float(a) for a in q)
    return [x, z, -y, w]


def box_size_gltf(size) -> list[float]:
    sx, sy, sz = (float(a) for a in size)
    return [sx, sz, sy]


# --------------------------------------------------------------------------
# physics extensions
# --------------------------------------------------------------------------
class _Builder:
    def __init__(self, doc: dict, binary: bytes):
        self.doc = doc
        self.bin = bytearray(binary)
        self.shapes: list[dict] = []
        doc.setdefault("nodes", [])
        if not doc.get("buffers"):
            doc["buffers"] = [{"byteLength": 0}]

    def _view(self, data: bytes, target: int | None = None) -> int:
        self.bin += b"\0" * (-len(self.bin) % 4)
        views = self.doc.setdefault("bufferViews", [])
        view = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        self.bin += data
        self.doc["buffers"][0]["byteLength"] = len(self.bin)
        return len(views) - 1

    def hull_mesh(self, name: str, vertices: np.ndarray, faces: np.ndarray) -> int:
        v = np.asarray([to_gltf_vec(p) for p in vertices], dtype=np.float32)
        idx = np.asarray(faces, dtype=np.uint32).ravel()
        acc = self.doc.setdefault("accessors", [])
        acc.append({"bufferView": self._view(v.tobytes(), 34962), "componentType": 5126, "count": len(v),
                    "type": "VEC3", "min": [float(x) for x in v.min(axis=0)],
                    "max": [float(x) for x in v.max(axis=0)]})
        pos = len(acc) - 1
        acc.append({"bufferView": self._view(idx.tobytes(), 34963), "componentType": 5125, "count": len(idx),
                    "type": "SCALAR"})
        meshes = self.doc.setdefault("meshes", [])
        meshes.append({"name": name, "primitives": [{"attributes": {"POSITION": pos}, "indices": len(acc) - 1,
                                                     "mode": 4}]})
        return len(meshes) - 1

    def accessor(self, array: np.ndarray, kind: str, with_bounds: bool = False) -> int:
        a = np.ascontiguousarray(array, dtype=np.float32)
        spec = {"bufferView": self._view(a.tobytes()), "componentType": 5126, "count": int(len(a)), "type": kind}
        if with_bounds:
            flat = a.reshape(len(a), -1)
            spec["min"] = [float(x) for x in flat.min(axis=0)]
            spec["max"] = [float(x) for x in flat.max(axis=0)]
        acc = self.doc.setdefault("accessors", [])
        acc.append(spec)
        return len(acc) - 1

    def shape(self, spec: dict) -> int:
        self.shapes.append(spec)
        return len(self.shapes) - 1

    def node(self, spec: dict) -> int:
        self.doc["nodes"].append(spec)
        return len(self.doc["nodes"]) - 1


def _shape_for_part(b: _Builder, part_ob) -> dict:
    """Shape + collider child node for one Blender collider part (local to its parent)."""
    rb = part_ob.rigid_body
    me = part_ob.data
    verts = np.empty(len(me.vertices) * 3, dtype=np.float32)
    me.vertices.foreach_get("co", verts)
    verts = verts.reshape(-1, 3).astype(np.float64)
    if rb.collision_shape == "BOX":
        size = np.asarray(part_ob.get("quake_box_size", verts.max(axis=0) - verts.min(axis=0)), float)
        centre = (verts.max(axis=0) + verts.min(axis=0)) / 2   # zero for the boxes scene_build makes
        idx = b.shape({"type": "box", "box": {"size": box_size_gltf(size)}})
    else:
        import trimesh
        hull = trimesh.convex.convex_hull(verts)
        idx = b.shape({"type": "convex", "convex": {"mesh": b.hull_mesh(part_ob.name, hull.vertices, hull.faces)}})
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
    b = _Builder(doc, binary)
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
                       "extras": {"quake_friction": friction, "quake_restitution": restitution}})
        sc = doc.setdefault("scenes", [{"nodes": []}])[doc.get("scene", 0)]
        sc.setdefault("nodes", []).append(room)
    doc.setdefault("extensions", {})[OMI_SHAPE] = {"shapes": b.shapes}
    used = doc.setdefault("extensionsUsed", [])
    for ext in (OMI_BODY, OMI_SHAPE):
        if ext not in used:
            used.append(ext)
    if extras:
        doc.setdefault("extras", {}).update(extras)
    if not b.bin:
        doc.pop("buffers", None)
    return doc, bytes(b.bin)


# --------------------------------------------------------------------------
# recorded animation
# --------------------------------------------------------------------------
def needed_keys(values: np.ndarray) -> np.ndarray:
    """Mask of the keys LINEAR interpolation needs: interior keys of runs of equal values are dropped.

    Lossless: between two kept keys with equal values nothing changes.
    """
    n = len(values)
    keep = np.ones(n, dtype=bool)
    if n > 2:
        flat = values.reshape(n, -1)
        same_prev = np.all(flat[1:-1] == flat[:-2], axis=1)
        same_next = np.all(flat[1:-1] == flat[2:], axis=1)
        keep[1:-1] = ~(same_prev & same_next)
    return keep


def add_recorded_animation(doc: dict, binary: bytes, names: list[str], times: np.ndarray, positions: np.ndarray,
                           quaternions: np.ndarray, *, name: str = "Experience") -> tuple[dict, bytes]:
    """One glTF animation from recorded transforms (exact, no re-sampling).

    names (O,) node names; times (T,) s from 0; positions (T, O, 3) and
    quaternions (T, O, 4) [w, x, y, z] in scene axes.  Each node's rest
    transform becomes frame 0; constant channels are left out, constant runs
    inside a channel keep only their end keys (:func:`needed_keys`).
    """
    b = _Builder(doc, binary)
    by_name = {n.get("name"): i for i, n in enumerate(doc["nodes"])}
    times = np.asarray(times, dtype=np.float64)
    t_all = None
    samplers, channels = [], []
    for o, node_name in enumerate(names):
        ni = by_name.get(node_name)
        if ni is None:
            raise ValueError(f"no glTF node named {node_name!r} to animate")
        p = np.asarray(positions[:, o], np.float64)
        q = np.asarray(quaternions[:, o], np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        pg = np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1).astype(np.float32)
        qg = np.stack([q[:, 1], q[:, 3], -q[:, 2], q[:, 0]], axis=1)
        qg = (qg / np.linalg.norm(qg, axis=1, keepdims=True)).astype(np.float32)
        node = doc["nodes"][ni]
        node["translation"] = [float(x) for x in pg[0]]
        node["rotation"] = [float(x) for x in qg[0]]
        node.pop("matrix", None)
        for path, values, kind in (("translation", pg, "VEC3"), ("rotation", qg, "VEC4")):
            if np.all(values == values[0]):
                continue
            keep = needed_keys(values)
            if keep.all():
                if t_all is None:
                    t_all = b.accessor(times, "SCALAR", with_bounds=True)
                t_acc = t_all
            else:
                t_acc = b.accessor(times[keep], "SCALAR", with_bounds=True)
            samplers.append({"input": t_acc, "output": b.accessor(values[keep], kind), "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": ni, "path": path}})
    if channels:
        doc.setdefault("animations", []).append({"name": name, "samplers": samplers, "channels": channels})
    return doc, bytes(b.bin)


# --------------------------------------------------------------------------
# export
# --------------------------------------------------------------------------
def export_glb(path, *, scene=None, extras: dict | None = None, cameras: bool = True,
               recorded: dict | None = None) -> Path:
    """Export the current scene to ``path`` (.glb) with the motion and OMI physics, atomically.

    ``recorded``: ``{"names", "times", "positions", "quaternions"}`` (see
    :func:`add_recorded_animation`): the animation is written from these
    arrays, exactly and fast (Blender's exporter re-samples every frame
    through the dependency graph: 15 objects x 7261 frames took 10-17 s
    against under 1 s).  Without it Blender's exporter writes the keyframed
    animation (``export_animation_mode='SCENE'``, one animation, time 0 at
    the first frame, ``export_optimize_animation_size``).
    ``extras``: JSON added to the document's ``extras`` (e.g. the shake start).
    """
    scene = scene or bpy.context.scene
    path = Path(path)
    with atomic_path(path) as tmp:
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
        tmp.write_bytes(write_glb(doc, binary))
    return path


def validate_glb(path, validator_dir, *, script=None, timeout_s: float = 120.0) -> dict:
    """Run the Khronos glTF Validator (npm ``gltf-validator`` under ``validator_dir``) on a file.

    Returns the validator's report (``issues.numErrors`` etc.).  Needs node.
    """
    import os
    import subprocess

    script = Path(script) if script else Path(__file__).resolve().parents[2] / "scripts" / "validate_gltf.js"
    env = dict(os.environ, NODE_PATH=str(Path(validator_dir) / "node_modules"))
    r = subprocess.run(["node", str(script), str(path)], capture_output=True, text=True, timeout=timeout_s, env=env)
    if r.returncode not in (0, 1) or not r.stdout.strip():
        raise RuntimeError(f"glTF validator failed (exit {r.returncode}): {r.stderr[-2000:]}")
    return json.loads(r.stdout)


__all__ = ["export_glb", "add_physics_extensions", "add_recorded_animation", "needed_keys", "read_glb", "write_glb", "validate_glb", "to_gltf_vec",
           "to_gltf_quat", "box_size_gltf", "OMI_BODY", "OMI_SHAPE"]
