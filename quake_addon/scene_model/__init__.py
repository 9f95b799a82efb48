"""The scene model: the project's central data contract (see docs/scene_model.md).

A folder with a versioned ``scene.json`` and the meshes/textures it names:
room frame and shell, lights, rigid objects with collision shapes, scan
spots and provenance.  Metres, Z up, quaternions [w, x, y, z].  The
virtual-room generator and reconstruction write it, the Blender layer reads
it, an artist's edits are written back.  :mod:`.shell` makes a room's shell
mesh and box colliders from its frame polygon.  Pure Python (no bpy).
"""
from .schema import (  # noqa: F401
    FORMAT, VERSION, UNITS, UP_AXIS, SCENE_FILE, MESH_SUFFIXES, TEXTURE_SUFFIXES,
    ID_PATTERN, IDENTITY_QUAT, LIGHT_TYPES,
    SceneModel, Room, Light, SceneObject, BoxCollider, ConvexHullCollider, Collider,
    Pose, ScanSpot, Provenance, CreatedBy, Stage,
    collider_from_dict, polygon_self_intersections,
    convex_hull_volume, relpath_problem, now_iso,
)
from .io import (  # noqa: F401
    MeshData, load_scene_model, save_scene_model, resolve_inside, check_files,
    scene_json_path, write_mesh, read_mesh, read_mesh_data, write_texture,
)
from .shell import extruded_shell_mesh, room_box_colliders  # noqa: F401
from .contact import engine_friction, material_friction, pair_friction  # noqa: F401
