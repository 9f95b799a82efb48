"""Blender UI layer: properties (:mod:`.props`), operators (:mod:`.ops`), panels and menus (:mod:`.panels`).

Modelled on Blender's glTF add-on and Molecular Nodes: the format and
pipeline logic lives in plain Python packages, each UI module exports a
``CLASSES`` tuple, and :func:`register` loops over them.  Imported by
``quake_addon.register()`` only.
"""
from __future__ import annotations

import bpy

from . import ops, panels, props

CLASSES = props.CLASSES + ops.CLASSES + panels.CLASSES

# the names the first version of the add-on exported (scripts use them)
QUAKE_PG_settings = props.QUAKE_PG_settings
QUAKE_OT_record_intensity = ops.QUAKE_OT_record_intensity
QUAKE_OT_make_motion = ops.QUAKE_OT_make_motion
QUAKE_OT_load_scene_model = ops.QUAKE_OT_load_scene_model
QUAKE_OT_write_back_scene_model = ops.QUAKE_OT_write_back_scene_model


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    props.register_properties()
    panels.register_menus()


def unregister():
    panels.unregister_menus()
    props.unregister_properties()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
