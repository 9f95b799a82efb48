"""The experience as glTF that engines and the web player use as it is (thesis 3.6.1, made portable).

Applied to the document Blender's exporter wrote (with the recorded
animation and the OMI physics extensions), in this order:

1. **Area-light stand-ins** (:func:`add_area_light_standins`).  glTF's
   KHR_lights_punctual has no area lights, so Blender's exporter leaves
   their nodes empty and engines show an unlit room.  Each becomes a spot
   light aimed along the panel's normal with ``innerConeAngle`` 0 and
   ``outerConeAngle`` pi/2 and on-axis intensity ``P * 683 / pi`` cd: a
   one-sided Lambertian panel of radiant power P W radiates P/pi W/sr on its
   axis, and 683 lm/W is the conversion Blender's exporter uses for point
   lights (P * 683 / 4pi cd).  three.js fades a spot by
   smoothstep(cos outer, cos inner, cos theta) = 3c^2 - 2c^3, whose integral
   over the hemisphere is pi, as the Lambertian cos theta's is: the stand-in
   emits the panel's flux.
2. **Loader-safe names** (:func:`loader_safe_names`): three.js's loader
   strips ``[ ] . : /`` from node names (``Room.shell`` -> ``Roomshell``),
   so names keep ``[A-Za-z0-9_-]`` only, each other character becomes
   ``_`` and clashes get a number.  The scene-model id stays in ``extras``.
3. **Viewer extras in glTF axes** (:func:`viewer_extras_gltf`).
4. **Audio** (:func:`add_audio_emitter`): KHR_audio_emitter (Khronos
   draft, the successor of OMI_audio_emitter that Godot's and UX3D's
   implementers now write) with one global emitter playing the mixed sound
   (``audio.mp3``, the one format the draft's base spec requires; the
   lossless ``audio.wav`` stays beside it) from animation time 0.
5. **Two physics variants** (:func:`baked_variant`, :func:`live_variant`):

   * ``experience.glb``: every furniture body ``kinematic``, moved by the
     recorded animation (Godot's importer makes AnimatableBody3D nodes that
     follow it instead of fighting it); the room a static body.
   * ``experience_live.glb``: furniture ``dynamic`` with its mass and
     shapes and no animation; the room (colliders, shell, lights, viewer)
     one ``kinematic`` body whose animation is the ground displacement of
     the quake, fixed furniture kinematic bodies moved the same way
     (bolted to the building), so an engine that simulates OMI physics replays the
     earthquake itself (gravity -Y 9.81 m/s^2, the room now moving in the
     world instead of being an accelerated frame).
"""
from __future__ import annotations

import copy
import math
import re

import numpy as np

from .animation import add_translation_channel
from .glb import matrix_to_quat_xyzw, node_index, node_world_matrix, parents, to_gltf_vec

LIGHTS = "KHR_lights_punctual"
AUDIO = "KHR_audio_emitter"
OMI_BODY = "OMI_physics_body"
OMI_SHAPE = "OMI_physics_shape"
ROOM_BODY_NAME = "Room"
LUMENS_PER_WATT = 683.0
_SAFE = re.compile(r"[^A-Za-z0-9_-]")


def _use(doc: dict, ext: str) -> None:
    used = doc.setdefault("extensionsUsed", [])
    if ext not in used:
        used.append(ext)


def _scene(doc: dict) -> dict:
    scenes = doc.setdefault("scenes", [{"nodes": []}])
    return scenes[doc.get("scene", 0)]


# --------------------------------------------------------------------------
# 1. area lights
# --------------------------------------------------------------------------
def area_light_intensity_cd(power_w: float) -> float:
    """On-axis luminous intensity of a one-sided Lambertian panel of radiant power ``power_w``."""
    return float(power_w) * LUMENS_PER_WATT / math.pi


def add_area_light_standins(doc: dict, lights: list[dict]) -> int:
    """Turn the empty nodes of area lights into KHR_lights_punctual spot lights; returns how many.

    ``lights``: ``{"name", "power_w", "colour", "size_m", "direction"}``
    per area light, ``direction`` the world emission direction in scene axes.
    """
    n = 0
    for light in lights:
        ni = node_index(doc, light["name"])
        if ni is None:
            continue
        node = doc["nodes"][ni]
        if LIGHTS in node.get("extensions", {}):
            continue
        defs = doc.setdefault("extensions", {}).setdefault(LIGHTS, {}).setdefault("lights", [])
        defs.append({"name": light["name"], "type": "spot", "color": [float(c) for c in light["colour"]],
                     "intensity": area_light_intensity_cd(light["power_w"]),
                     "spot": {"innerConeAngle": 0.0, "outerConeAngle": math.pi / 2}})
        # aim the node's -Z (glTF's light direction) along the panel normal, in the parent's frame
        d = np.asarray(to_gltf_vec(light["direction"]), float)
        d /= np.linalg.norm(d)
        z = -d
        helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        world_rot = np.stack([x, np.cross(z, x), z], axis=1)
        up = parents(doc)
        parent_rot = node_world_matrix(doc, up[ni])[:3, :3] if ni in up else np.eye(3)
        node["rotation"] = matrix_to_quat_xyzw(parent_rot.T @ world_rot)
        node.pop("matrix", None)
        node.setdefault("extensions", {})[LIGHTS] = {"light": len(defs) - 1}
        node.setdefault("extras", {})["quake_area_light"] = {
            "power_w": float(light["power_w"]), "size_m": light.get("size_m"),
            "note": "spot stand-in for a square area light: on-axis P*683/pi cd, cone pi/2"}
        n += 1
    if n:
        _use(doc, LIGHTS)
    return n


# --------------------------------------------------------------------------
# 2. names
# --------------------------------------------------------------------------
def safe_name(name: str) -> str:
    return _SAFE.sub("_", name) or "node"


def loader_safe_names(doc: dict) -> dict[str, str]:
    """Rename nodes (and meshes, cameras, materials, lights) to names loaders keep; returns old -> new for nodes."""
    mapping: dict[str, str] = {}
    for key in ("nodes", "meshes", "cameras", "materials"):
        seen: set[str] = set()
        for item in doc.get(key, []):
            old = item.get("name")
            if old is None:
                continue
            new = base = safe_name(old)
            k = 1
            while new in seen:
                new, k = f"{base}_{k}", k + 1
            seen.add(new)
            item["name"] = new
            if key == "nodes":
                mapping[old] = new
    seen = set()
    for light in doc.get("extensions", {}).get(LIGHTS, {}).get("lights", []):
        if "name" in light:
            new = base = safe_name(light["name"])
            k = 1
            while new in seen:
                new, k = f"{base}_{k}", k + 1
            seen.add(new)
            light["name"] = new
    return mapping


# --------------------------------------------------------------------------
# 3. viewer extras
# --------------------------------------------------------------------------
def viewer_extras_gltf(viewer: dict) -> dict:
    """The viewer's pose in glTF's axes (Y up): position, forward and up converted; yaw about +Y."""
    out = dict(viewer)
    for key in ("position", "forward", "up"):
        if key in out and out[key] is not None:
            out[key] = to_gltf_vec(out[key])
    out["axes"] = "glTF: +Y up, metres; yaw_deg about +Y from +X"
    return out


# --------------------------------------------------------------------------
# 4. audio
# --------------------------------------------------------------------------
def add_audio_emitter(doc: dict, uri: str, *, duration_s: float | None = None, name: str = "Experience mix") -> None:
    """One global KHR_audio_emitter playing ``uri`` (relative to the glb) once, from animation time 0."""
    ext = doc.setdefault("extensions", {}).setdefault(AUDIO, {"audio": [], "sources": [], "emitters": []})
    ext["audio"].append({"uri": uri, "mimeType": "audio/mpeg" if uri.lower().endswith(".mp3") else "audio/wav"})
    ext["sources"].append({"name": name, "gain": 1.0, "loop": False, "autoplay": True, "audio": len(ext["audio"]) - 1})
    ext["emitters"].append({"name": name, "type": "global", "gain": 1.0, "sources": [len(ext["sources"]) - 1]})
    extras = {"starts_at_animation_time_s": 0.0}
    if duration_s is not None:
        extras["duration_s"] = float(duration_s)
    ext["emitters"][-1]["extras"] = extras
    _scene(doc).setdefault("extensions", {}).setdefault(AUDIO, {"emitters": []})["emitters"].append(
        len(ext["emitters"]) - 1)
    _use(doc, AUDIO)


# --------------------------------------------------------------------------
# 5. physics variants
# --------------------------------------------------------------------------
def body_nodes(doc: dict, motion_type: str | None = None) -> list[int]:
    out = []
    for i, n in enumerate(doc.get("nodes", [])):
        motion = n.get("extensions", {}).get(OMI_BODY, {}).get("motion")
        if motion is not None and (motion_type is None or motion.get("type") == motion_type):
            out.append(i)
    return out


def gather_room(doc: dict, room_node_names: list[str]) -> int | None:
    """Make the room body node the parent of the room's shell, lights and camera nodes; returns its index.

    The room body (static, with the collider children) is renamed
    :data:`ROOM_BODY_NAME`; the named nodes leave the scene root and become
    its children, so moving the room moves everything fixed to it.
    """
    room = next((i for i in body_nodes(doc, "static") if doc["nodes"][i].get("extras", {}).get("quake_room")), None)
    if room is None:
        return None
    doc["nodes"][room]["name"] = ROOM_BODY_NAME
    roots = _scene(doc).setdefault("nodes", [])
    up = parents(doc)
    for name in room_node_names:
        ni = node_index(doc, name)
        if ni is None or ni == room or ni in up:
            continue
        if ni in roots:
            roots.remove(ni)
        doc["nodes"][room].setdefault("children", []).append(ni)
    return room


def baked_variant(doc: dict) -> dict:
    """Furniture bodies become ``kinematic`` (moved by the animation); mass and shapes stay for reference."""
    out = copy.deepcopy(doc)
    for i in body_nodes(out, "dynamic"):
        out["nodes"][i]["extensions"][OMI_BODY]["motion"]["type"] = "kinematic"
    out.setdefault("extras", {}).setdefault("quake", {})["physics"] = (
        "baked: furniture bodies are kinematic and follow the recorded animation; the room is static "
        "(an inertial frame: the simulation ran with the effective gravity g - a_room)")
    return out


def live_variant(doc: dict, binary: bytes, room: int, times, room_displacement) -> tuple[dict, bytes]:
    """Furniture ``dynamic`` without animation; the room ``kinematic``, translated by the ground displacement.

    ``times`` (T,) s from the experience start; ``room_displacement`` (T, 3)
    m in scene axes (zero before the shaking starts).
    """
    out = copy.deepcopy(doc)
    dynamic = set(body_nodes(out, "dynamic")) | set(body_nodes(out, "kinematic"))
    for i in dynamic:
        out["nodes"][i]["extensions"][OMI_BODY]["motion"]["type"] = "dynamic"
    for anim in out.get("animations", []):
        keep = [c for c in anim["channels"] if c["target"]["node"] not in dynamic]
        used = sorted({c["sampler"] for c in keep})
        remap = {s: k for k, s in enumerate(used)}
        anim["samplers"] = [anim["samplers"][s] for s in used]
        anim["channels"] = [{"sampler": remap[c["sampler"]], "target": c["target"]} for c in keep]
    out["nodes"][room]["extensions"][OMI_BODY]["motion"] = {"type": "kinematic"}
    # lossless: an engine differentiates the track twice (velocity, acceleration), so dropped keys would show
    out, binary = add_translation_channel(out, binary, room, times, room_displacement, tolerance_m=0.0)
    # fixed furniture (bolted, built in) is fastened to the building: kinematic too, moving with the ground
    disp = np.asarray(room_displacement, float)
    for i in body_nodes(out, "static"):
        if i == room:
            continue
        node = out["nodes"][i]
        node["extensions"][OMI_BODY]["motion"] = {"type": "kinematic"}
        node.setdefault("extras", {})["quake_fixed"] = True
        x, y, z = node.get("translation", [0.0, 0.0, 0.0])
        rest_scene = np.array([x, -z, y])                           # glTF -> scene axes
        out, binary = add_translation_channel(out, binary, i, times, rest_scene[None] + disp, tolerance_m=0.0)
    out["animations"] = [a for a in out.get("animations", []) if a["channels"]]
    _prune_unused(out)
    binary = compact_binary(out, binary)
    q = out.setdefault("extras", {}).setdefault("quake", {})
    q["physics"] = ("live: furniture bodies are dynamic (mass, shapes, extras quake_friction / quake_restitution: "
                    "a contact's friction is the geometric mean of its two bodies' values, its restitution the "
                    "product); the room and the fixed furniture are kinematic bodies animated with the ground "
                    "displacement; gravity -Y 9.81 m/s^2")
    q["note"] = "animation time 0 = experience start; the room moves with the ground, simulate the furniture"
    return out, binary


def _prune_unused(doc: dict) -> None:
    """Drop accessors and buffer views nothing refers to any more (the validator warns about them)."""
    used_acc: set[int] = set()
    for a in doc.get("animations", []):
        for s in a["samplers"]:
            used_acc |= {s["input"], s["output"]}
    for m in doc.get("meshes", []):
        for p in m["primitives"]:
            used_acc |= set(p.get("attributes", {}).values())
            if "indices" in p:
                used_acc.add(p["indices"])
            for t in p.get("targets", []):
                used_acc |= set(t.values())
    for s in doc.get("skins", []):
        if "inverseBindMatrices" in s:
            used_acc.add(s["inverseBindMatrices"])
    accessors = doc.get("accessors", [])
    keep = [i for i in range(len(accessors)) if i in used_acc]
    remap = {old: new for new, old in enumerate(keep)}
    doc["accessors"] = [accessors[i] for i in keep]
    for a in doc.get("animations", []):
        for s in a["samplers"]:
            s["input"], s["output"] = remap[s["input"]], remap[s["output"]]
    for m in doc.get("meshes", []):
        for p in m["primitives"]:
            p["attributes"] = {k: remap[v] for k, v in p.get("attributes", {}).items()}
            if "indices" in p:
                p["indices"] = remap[p["indices"]]
            if "targets" in p:
                p["targets"] = [{k: remap[v] for k, v in t.items()} for t in p["targets"]]
    for s in doc.get("skins", []):
        if "inverseBindMatrices" in s:
            s["inverseBindMatrices"] = remap[s["inverseBindMatrices"]]
    # buffer views: accessors, images, and any extension that names one (kept: audio, meshopt, ...)
    used_views = {a["bufferView"] for a in doc["accessors"] if "bufferView" in a}
    used_views |= {im["bufferView"] for im in doc.get("images", []) if "bufferView" in im}
    for a in doc.get("extensions", {}).get(AUDIO, {}).get("audio", []):
        if "bufferView" in a:
            used_views.add(a["bufferView"])
    views = doc.get("bufferViews", [])
    keep_v = [i for i in range(len(views)) if i in used_views]
    vmap = {old: new for new, old in enumerate(keep_v)}
    doc["bufferViews"] = [views[i] for i in keep_v]
    for a in doc["accessors"]:
        if "bufferView" in a:
            a["bufferView"] = vmap[a["bufferView"]]
    for im in doc.get("images", []):
        if "bufferView" in im:
            im["bufferView"] = vmap[im["bufferView"]]
    for a in doc.get("extensions", {}).get(AUDIO, {}).get("audio", []):
        if "bufferView" in a:
            a["bufferView"] = vmap[a["bufferView"]]


def compact_binary(doc: dict, binary: bytes) -> bytes:
    """Rewrite the binary chunk with only the buffer views still referenced (after pruning)."""
    b = bytearray()
    for v in doc.get("bufferViews", []):
        b += b"\0" * (-len(b) % 4)
        start = v.get("byteOffset", 0)
        chunk = binary[start:start + v["byteLength"]]
        v["byteOffset"] = len(b)
        b += chunk
    if doc.get("buffers"):
        doc["buffers"][0]["byteLength"] = len(b)
    return bytes(b)


__all__ = ["add_area_light_standins", "area_light_intensity_cd", "loader_safe_names", "safe_name",
           "viewer_extras_gltf", "add_audio_emitter", "gather_room", "baked_variant", "live_variant",
           "compact_binary", "body_nodes", "ROOM_BODY_NAME", "LIGHTS", "AUDIO", "OMI_BODY", "OMI_SHAPE"]
