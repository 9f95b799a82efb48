"""Reading and writing scene-model folders: scene.json, meshes, textures.

A scene-model folder is self-contained: ``scene.json`` plus the files it
names, all addressed by paths relative to the folder.  Every path goes
through :func:`resolve_inside`, which refuses absolute paths, ``..`` and
symlinks that lead out of the folder, so a scene file from elsewhere cannot
make the pipeline read or overwrite files outside its folder.

Meshes: ``.ply`` holds scene coordinates as they are (Z up, metres).
``.glb``/``.gltf`` follow the glTF 2.0 convention (Y up): :func:`write_mesh`
stores a scene point (x, y, z) as glTF (x, z, -y) and :func:`read_mesh`
undoes it, the same mapping Blender's glTF exporter and importer use, so a
GLB written here opens upright in Blender and in any glTF viewer.  UVs use
the bottom-left origin of Blender/OpenGL in the API (trimesh flips V for
glTF files).  All writes are atomic (temporary file + rename).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from .. import json_fields
from ..atomic import atomic_path, write_json_atomic
from ..errors import SceneModelError
from .schema import SCENE_FILE, SceneModel, relpath_problem

WRITABLE_MESH_SUFFIXES = (".ply", ".glb")

# glTF is Y up, the scene is Z up.  Both maps are proper rotations (det +1),
# so triangle winding (and with it the outward normals) is preserved.
_SCENE_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_GLTF_TO_SCENE = _SCENE_TO_GLTF.T


class MeshData(NamedTuple):
    """A triangle mesh as read from a scene-model folder.

    vertices: (N, 3) float64 metres (scene frame for PLY and glTF alike);
    faces: (M, 3) int64 vertex indices, counter-clockwise seen from outside;
    vertex_colors: (N, 4) uint8 RGBA or None; uv: (N, 2) float64 or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None
    uv: np.ndarray | None


# --------------------------------------------------------------------------
# paths
# --------------------------------------------------------------------------
def resolve_inside(folder: str | os.PathLike, relpath: str, *, must_exist: bool = False,
                   field: str | None = None, source: str | os.PathLike | None = None) -> Path:
    """The real path of ``relpath`` inside ``folder``; SceneModelError if it leaves it.

    Refused: empty, absolute, ``\\``-separated or ``..`` paths, and paths
    whose resolved location (symlinks followed) is outside the folder.  With
    ``must_exist`` the file must exist and be a regular file.  Errors name
    ``source`` (default: the folder) and ``field``.
    """
    where = source if source is not None else folder
    if not isinstance(relpath, str):
        raise SceneModelError(f"path must be a string, got {type(relpath).__name__}", where, field=field)
    problem = relpath_problem(relpath)
    if problem:
        raise SceneModelError(problem, where, field=field)
    root = Path(folder).resolve()
    real = (root / relpath).resolve()
    if not real.is_relative_to(root):
        raise SceneModelError(f"path {relpath!r} resolves to {real}, outside the scene folder "
                              f"{root} (a symlink pointing out?)", where, field=field)
    if must_exist:
        if not real.exists():
            raise SceneModelError(f"referenced file {relpath!r} does not exist in {root}", where, field=field)
        if not real.is_file():
            raise SceneModelError(f"referenced path {relpath!r} is not a regular file", where, field=field)
    return real


def check_files(model: SceneModel, folder: str | os.PathLike,
                source: str | os.PathLike | None = None) -> None:
    """Every file the model names exists inside ``folder``."""
    for fld, rel in model.files():
        resolve_inside(folder, rel, must_exist=True, field=fld, source=source)


def scene_json_path(folder_or_scene_json: str | os.PathLike) -> Path:
    """``folder/scene.json`` for a folder, the path itself for a file."""
    p = Path(folder_or_scene_json)
    return p / SCENE_FILE if p.is_dir() else p


# --------------------------------------------------------------------------
# scene.json
# --------------------------------------------------------------------------
def _refuse_duplicate_keys(source):
    def hook(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                # json keeps the last silently; two values for one field is a mistake.
                raise SceneModelError(f"duplicate key {k!r} in a JSON object", source)
            out[k] = v
        return out
    return hook


def load_scene_model(folder_or_scene_json: str | os.PathLike, *, check_files_exist: bool = True) -> SceneModel:
    """Read and validate a scene model (the folder or its scene.json).

    Raises SceneModelError naming the file, the field path and the problem:
    invalid JSON (with line and column), unknown format or newer version,
    missing fields, wrong types, non-finite numbers, out-of-range values,
    duplicate ids, paths leaving the folder and (unless
    ``check_files_exist`` is False) referenced files that do not exist.
    """
    scene = scene_json_path(folder_or_scene_json)
    if not scene.is_file():
        raise SceneModelError(f"no {SCENE_FILE} found (not a scene-model folder?)", scene)
    try:
        text = scene.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SceneModelError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", scene) from None
    except OSError as exc:
        raise SceneModelError(f"cannot read: {exc.strerror}", scene) from None
    # NaN/Infinity parse to floats here and are refused with their field path below.
    data = json_fields.loads(text, scene, SceneModelError, object_pairs_hook=_refuse_duplicate_keys(scene))
    model = SceneModel.from_dict(data, source=scene)
    if check_files_exist:
        check_files(model, scene.parent, source=scene)
    return model


def save_scene_model(model: SceneModel, folder: str | os.PathLike, *,
                     copy_files: Mapping[str, str | os.PathLike] | None = None,
                     check_files_exist: bool = True) -> Path:
    """Validate ``model`` and write ``folder/scene.json`` atomically; return its path.

    Nothing is written unless the model is valid: on any error the previous
    scene.json (if any) is left byte-identical.  ``copy_files`` maps
    relative paths in the folder to source files to copy there first (each
    copy atomic), e.g. ``{"meshes/desk.glb": "/tmp/recon/desk.glb"}``.
    Every file the model names must then exist in the folder (unless
    ``check_files_exist`` is False).
    """
    folder = Path(folder)
    scene = folder / SCENE_FILE
    validated = model.validate(source=scene)
    copies: list[tuple[Path, Path]] = []
    for rel, src in (copy_files or {}).items():
        dest = resolve_inside(folder, rel, field=f"copy_files[{rel!r}]", source=scene)
        src = Path(src)
        if not src.is_file():
            raise SceneModelError(f"source file {src} to copy to {rel!r} does not exist",
                                  scene, field=f"copy_files[{rel!r}]")
        copies.append((src, dest))
    for fld, rel in validated.files():
        target = resolve_inside(folder, rel, field=fld, source=scene)
        coming = any(dest == target for _, dest in copies)
        if check_files_exist and not coming and not target.is_file():
            raise SceneModelError(f"referenced file {rel!r} does not exist in {folder.resolve()} "
                                  "(write it first or pass it in copy_files)", scene, field=fld)
    for src, dest in copies:
        if dest.exists() and os.path.samefile(src, dest):
            continue
        with atomic_path(dest) as tmp:
            shutil.copyfile(src, tmp)
    write_json_atomic(scene, validated.to_dict())
    return scene


# --------------------------------------------------------------------------
# meshes and textures
# --------------------------------------------------------------------------
def _mesh_arrays(vertices, faces, vertex_colors, uv, where, relpath):
    def err(msg):
        return SceneModelError(f"mesh {relpath!r}: {msg}", where)

    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise err(f"vertices must be a non-empty (N, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise err("vertices contain non-finite values")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise err(f"faces must be a non-empty (M, 3) integer array, got shape {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise err(f"face indices must be in 0..{len(v) - 1}, got {f.min()}..{f.max()}")
    rgba = None
    if vertex_colors is not None:
        c = np.asarray(vertex_colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise err(f"vertex_colors must be (N, 3) or (N, 4) with N = {len(v)}, got {c.shape}")
        if np.issubdtype(c.dtype, np.integer):
            if c.min() < 0 or c.max() > 255:
                raise err("integer vertex_colors must be in 0..255")
            c8 = c.astype(np.uint8)
        else:
            c = c.astype(np.float64)
            if not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 1:
                raise err("float vertex_colors must be finite and in 0..1")
            c8 = np.round(c * 255).astype(np.uint8)
        rgba = c8 if c8.shape[1] == 4 else np.column_stack([c8, np.full(len(v), 255, np.uint8)])
    t = None
    if uv is not None:
        t = np.asarray(uv, dtype=np.float64)
        if t.shape != (len(v), 2) or not np.all(np.isfinite(t)):
            raise err(f"uv must be a finite (N, 2) array with N = {len(v)}, got {t.shape}")
    return v, f.astype(np.int64), rgba, t


def write_mesh(folder: str | os.PathLike, relpath: str, vertices, faces,
               vertex_colors=None, uv=None) -> Path:
    """Write a triangle mesh to ``folder/relpath`` (.ply binary or .glb), atomically.

    vertices (N, 3) in metres, scene frame (for an object: object space);
    faces (M, 3) indices; vertex_colors (N, 3|4) floats 0..1 or uint8;
    uv (N, 2), bottom-left origin.  The vertex order is kept as given.
    Returns the written path.
    """
    import trimesh

    target = resolve_inside(folder, relpath, field="mesh")
    suffix = target.suffix.lower()
    if suffix not in WRITABLE_MESH_SUFFIXES:
        raise SceneModelError(f"cannot write mesh {relpath!r}: use .ply or .glb "
                              "(.gltf needs side files)", folder, field="mesh")
    v, f, rgba, t = _mesh_arrays(vertices, faces, vertex_colors, uv, folder, relpath)
    if suffix == ".ply":
        mesh = trimesh.Trimesh(v, f, process=False,
                               vertex_colors=rgba)
        if t is not None:
            # trimesh writes vertex attributes named s/t, the usual PLY UV names
            # (read by Blender's and open3d's importers).
            mesh.vertex_attributes["s"] = t[:, 0].astype(np.float32)
            mesh.vertex_attributes["t"] = t[:, 1].astype(np.float32)
        data = mesh.export(file_type="ply", encoding="binary")
    else:
        vg = v @ _SCENE_TO_GLTF.T
        if t is not None:
            visual = trimesh.visual.TextureVisuals(uv=t)
            if rgba is not None:  # exported as COLOR_0 next to TEXCOORD_0
                visual.vertex_attributes["color"] = rgba
            mesh = trimesh.Trimesh(vg, f, process=False, visual=visual)
        else:
            mesh = trimesh.Trimesh(vg, f, process=False, vertex_colors=rgba)
        data = mesh.export(file_type="glb")
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return target


def read_mesh_data(folder: str | os.PathLike, relpath: str) -> MeshData:
    """Read a mesh (.ply, .glb, .gltf) from the folder, with colours and UVs if present.

    All glTF nodes are merged with their transforms applied; glTF's Y-up
    coordinates are converted to the scene's Z up.
    """
    import trimesh

    path = resolve_inside(folder, relpath, must_exist=True, field="mesh")
    suffix = path.suffix.lower()
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise SceneModelError(f"cannot read mesh {relpath!r}: {exc}", folder, field="mesh") from None
    if isinstance(loaded, trimesh.Scene):
        # Merge the nodes ourselves: trimesh's own merge drops vertex colours
        # stored next to UVs.
        parts = []
        for node in loaded.graph.nodes_geometry:
            transform, name = loaded.graph[node]
            geom = loaded.geometry[name]
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                parts.append((geom, np.asarray(transform, dtype=np.float64)))
    elif isinstance(loaded, trimesh.Trimesh):
        parts = [(loaded, np.eye(4))]
    else:
        parts = []
    if not parts or not any(len(g.faces) for g, _ in parts):
        raise SceneModelError(f"mesh {relpath!r} holds no triangles", folder, field="mesh")
    verts, faces, colours, uvs = [], [], [], []
    offset = 0
    for geom, transform in parts:
        v = np.asarray(geom.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
        f = np.asarray(geom.faces, dtype=np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:  # a mirroring node flips the winding
            f = f[:, ::-1]
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
        colours.append(_vertex_colours(geom))
        uv = getattr(geom.visual, "uv", None)
        uvs.append(None if uv is None or len(uv) != len(v) else np.asarray(uv, dtype=np.float64)[:, :2])
    v = np.concatenate(verts)
    if suffix in (".glb", ".gltf"):
        v = v @ _GLTF_TO_SCENE.T
    # Colours / UVs only when every part has them: a partial array would misalign.
    colors = None if any(c is None for c in colours) else np.concatenate(colours)
    uv = None if any(u is None for u in uvs) else np.concatenate(uvs)
    return MeshData(v, np.concatenate(faces), colors, uv)


def _vertex_colours(mesh) -> np.ndarray | None:
    visual = mesh.visual
    if visual.kind == "vertex":
        c = visual.vertex_colors
    elif "color" in getattr(visual, "vertex_attributes", {}):
        c = visual.vertex_attributes["color"]          # glTF COLOR_0 beside TEXCOORD_0
    elif "color" in mesh.vertex_attributes:
        c = mesh.vertex_attributes["color"]            # PLY colours beside s/t
    else:
        return None
    c = np.asarray(c)
    if c.ndim != 2 or len(c) != len(mesh.vertices) or c.shape[1] not in (3, 4):
        return None
    if not np.issubdtype(c.dtype, np.integer):  # normalised floats (glTF float colours)
        c = np.round(np.clip(c, 0, 1) * 255)
    c = c.astype(np.uint8)
    if c.shape[1] == 3:
        c = np.column_stack([c, np.full(len(c), 255, np.uint8)])
    return c


def read_mesh(folder: str | os.PathLike, relpath: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float64, faces (M, 3) int64) of a mesh in the folder."""
    m = read_mesh_data(folder, relpath)
    return m.vertices, m.faces


def write_texture(folder: str | os.PathLike, relpath: str, image) -> Path:
    """Write an (H, W, 3|4) image (uint8, or floats in 0..1) as PNG, atomically.

    Row 0 is the top of the image (V = 1 in UV terms), as in any image file.
    """
    from PIL import Image

    target = resolve_inside(folder, relpath, field="texture")
    if target.suffix.lower() != ".png":
        raise SceneModelError(f"texture {relpath!r} must be a .png", folder, field="texture")
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise SceneModelError(f"texture {relpath!r}: image must be (H, W, 3|4), got {a.shape}", folder)
    if np.issubdtype(a.dtype, np.integer):
        if a.min() < 0 or a.max() > 255:
            raise SceneModelError(f"texture {relpath!r}: integer pixels must be in 0..255", folder)
    else:
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
            raise SceneModelError(f"texture {relpath!r}: float pixels must be finite and in 0..1", folder)
        a = np.round(a * 255)
    a = a.astype(np.uint8)
    with atomic_path(target) as tmp:
        Image.fromarray(a, "RGBA" if a.shape[2] == 4 else "RGB").save(tmp, format="PNG")
    return target
