"""Re-bake one object's texture (thesis 3.3.8) after an artist edited its mesh, from the reconstruction's cloud.

The objects stage textures each object from its own points; after a touch-up
(a merge, a split, a mesh fixed in Blender) those no longer match the mesh.
This takes the mesh as it is now (the scene model's file, or one exported
from Blender), the points of ``SCENE/recon/merged_cloud.ply`` (room frame,
2 cm average, the colours the scans saw) within ``reach_m`` of the object's
surface, carries them into object space and runs the same atlas and
kernel-weighted colouring (:func:`.object_texture.make_texture`).  The new
mesh (with the atlas' UVs) and texture get new file names; the scene model
names them; the old files stay.

Parameters: ``reach_m`` = 0.06 (the colour kernel's 3 sigma: points farther
from the surface add nothing), the :class:`~.object_texture.TextureParams`.
"""
from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np

from ..errors import QuakeError
from ..preprocess.point_cloud import read_point_cloud
from ..scene_model import load_scene_model, save_scene_model, write_mesh
from ..scene_model.io import read_mesh, write_texture
from .object_texture import TextureParams, make_texture

MERGED_CLOUD = Path("recon") / "merged_cloud.ply"
REACH_M = 0.06


def retexture_object(scene_folder, object_id: str, *, mesh_file=None, reach_m: float = REACH_M,
                     params: TextureParams = TextureParams(), save: bool = True) -> dict:
    """Re-bake ``object_id``'s texture; returns {"mesh", "texture", "points", "metrics"}."""
    from scipy.spatial import cKDTree
    folder = Path(scene_folder)
    model = load_scene_model(folder)
    try:
        so = model.object_by_id(object_id)
    except KeyError as exc:
        raise QuakeError(str(exc).strip("'\""), folder) from None
    cloud_path = folder / MERGED_CLOUD
    if not cloud_path.is_file():
        raise QuakeError("no merged cloud (recon/merged_cloud.ply): reconstruct the scene first", folder)
    if mesh_file is not None:
        mesh_path = Path(mesh_file)
        v, f = read_mesh(mesh_path.parent, mesh_path.name)
    else:
        v, f = read_mesh(folder, so.mesh)
    cloud = read_point_cloud(cloud_path)
    if cloud.colors is None:
        raise QuakeError("the merged cloud has no colours", cloud_path)
    world = so.pose.apply(v)
    # the cloud's points near the surface: a kd-tree over surface samples (vertices and face centres)
    samples = np.vstack([world, world[f].mean(axis=1)])
    d, _ = cKDTree(samples).query(cloud.points, k=1, distance_upper_bound=reach_m + 0.05)
    near = np.isfinite(d) & (d <= reach_m)
    if near.sum() < 10:
        raise QuakeError(f"object {object_id!r}: only {int(near.sum())} cloud points near its surface", folder)
    R = np.asarray(so.pose.matrix())
    local = (np.asarray(cloud.points[near], float) - R[:3, 3]) @ R[:3, :3]
    tex = make_texture(v, f, local, np.asarray(cloud.colors[near]), params)
    digest = hashlib.sha256(tex.texture.tobytes()[:1 << 20] + np.asarray(v).tobytes()).hexdigest()[:10]
    mesh_rel = f"meshes/{object_id}_rebaked_{digest}.glb"
    tex_rel = f"textures/{object_id}_rebaked_{digest}.png"
    write_mesh(folder, mesh_rel, np.asarray(v, float)[tex.vertex_map], tex.faces, uv=tex.uv)
    write_texture(folder, tex_rel, tex.texture)
    if save:
        new = copy.deepcopy(model)
        target = new.object_by_id(object_id)
        target.mesh, target.texture = mesh_rel, tex_rel
        target.extras = dict(target.extras, rebaked={"points": int(near.sum()), "reach_m": reach_m,
                                                     "from": str(MERGED_CLOUD)})
        save_scene_model(new.validate(), folder)
    return {"mesh": mesh_rel, "texture": tex_rel, "points": int(near.sum()), "metrics": tex.metrics}


__all__ = ["retexture_object", "REACH_M"]
