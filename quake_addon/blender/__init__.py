"""Blender layer: turns the project's artifacts into Blender data and back.

Only this package and ``quake_addon.operators`` import bpy.  Scene building,
rigid bodies, the inertial force, baking, recording, rendering and export
live here (thesis 3.6); they read the scene model (``quake_addon.scene_model``)
and the motion file (``quake_addon.seismic.motion``).
"""
