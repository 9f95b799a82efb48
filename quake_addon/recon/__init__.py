"""Reconstruction (thesis 3.3): scan alignment, room frame, ceiling lights, patches,
objects with physical-stability reasoning, textured meshes and collision shapes.

Pure Python (numpy/open3d/opencv/scikit-image/trimesh/xatlas); never imports bpy.
Writes a scene model (``quake_addon.scene_model``).
"""


#: The reconstruction stages in order (``quake reconstruct --until``); defined here, without
#: importing the stages themselves, so the command line can list them cheaply.
STAGES = ("align", "frame", "lights", "shell", "objects")
