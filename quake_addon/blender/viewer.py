"""The viewer's stereo HMD camera in Blender (thesis 3.6.3); placement and head motion are bpy-free.

:mod:`quake_addon.experience.viewer` places the viewer and models the head's
lag behind the floor (pure numpy); :func:`apply_viewer` makes the camera.
Blender cameras look along local -Z with +Y up.  100 degrees horizontal
field of view per eye (the DK2's nominal 100 degrees), interocular 64 mm
(the adult mean), PARALLEL convergence: an HMD shows each eye its own
image through parallel optics, so the eye cameras must be parallel; toe-in
would make vertical parallax, off-axis would converge at a distance the
display does not have.
"""
from __future__ import annotations

import math

import numpy as np

from ..experience.viewer import CAMERA_NAME, CLIP_START_M, HFOV_DEG, INTEROCULAR_M, ViewerPose, camera_quaternion


def apply_viewer(scene, pose: ViewerPose, offsets=None, frames=None, *, hfov_deg: float = HFOV_DEG,
                 interocular_m: float = INTEROCULAR_M):
    """Create or reuse the "Viewer" camera at ``pose``, keyframe the head shake, set up HMD stereo.

    ``offsets`` (N, 3) m are added to the eye point at ``frames`` (N,)
    (experience frame numbers) as LINEAR location keys; None: no keys.
    Returns the camera object (also ``scene.camera``).
    """
    import bpy
    from .physics import set_fcurve

    cam = bpy.data.objects.get(CAMERA_NAME)
    if cam is None or cam.type != "CAMERA":
        cd = bpy.data.cameras.new(CAMERA_NAME)
        cam = bpy.data.objects.new(CAMERA_NAME, cd)
        scene.collection.objects.link(cam)
    elif cam.name not in scene.objects:
        scene.collection.objects.link(cam)
    cam["quake_role"] = "camera"
    cam["quake_id"] = "viewer"
    cam["quake_posture"] = pose.posture
    cd = cam.data
    cd.type = "PERSP"
    cd.lens_unit = "FOV"
    cd.sensor_fit = "HORIZONTAL"
    cd.angle = math.radians(hfov_deg)
    cd.clip_start = CLIP_START_M
    cd.clip_end = 100.0
    cd.stereo.convergence_mode = "PARALLEL"
    cd.stereo.interocular_distance = float(interocular_m)
    cd.stereo.pivot = "CENTER"
    cam.rotation_mode = "QUATERNION"
    cam.rotation_quaternion = [float(x) for x in camera_quaternion(pose.forward, pose.up)]
    cam.location = [float(x) for x in pose.position]
    if cam.animation_data is not None:
        cam.animation_data_clear()
    if offsets is not None:
        offsets = np.asarray(offsets, dtype=np.float64)
        frames = np.asarray(frames, dtype=np.float64)
        if offsets.shape != (len(frames), 3):
            from ..errors import QuakeError
            raise QuakeError(f"offsets must be ({len(frames)}, 3), got {offsets.shape}", field="offsets")
        cam.animation_data_create()
        action = bpy.data.actions.new(f"{CAMERA_NAME}.head")
        cam.animation_data.action = action
        loc = np.asarray(pose.position, float)[None] + offsets
        for axis in range(3):
            fc = action.fcurve_ensure_for_datablock(cam, "location", index=axis, group_name="Head shake")
            set_fcurve(fc, frames.astype(np.float32), loc[:, axis])
    scene.camera = cam
    r = scene.render
    r.use_multiview = True
    r.views_format = "STEREO_3D"
    return cam


__all__ = ["apply_viewer"]
