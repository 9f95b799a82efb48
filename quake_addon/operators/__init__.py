"""Blender UI layer: operators, panels and properties only; each operator is a
thin call into the layers below.  Imported by ``quake_addon.register()`` only.

Like Molecular Nodes and the glTF add-on, the classes are collected in one
``CLASSES`` tuple that :func:`register` loops over.
"""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, FloatProperty, PointerProperty, StringProperty

from ..errors import QuakeError


_INTENSITY_ITEMS = [(c, c, f"JMA class {c}") for c in ("3", "4", "5-", "5+", "6-", "6+", "7")]


class QUAKE_PG_settings(bpy.types.PropertyGroup):
    """Per-scene settings and the last results of the earthquake chain."""

    record_path: StringProperty(name="Record", subtype="FILE_PATH",
                                description="Earthquake record: K-NET/KiK-net file or stem, JMA CSV, PEER AT2, CSV")
    target_class: EnumProperty(name="Target", items=_INTENSITY_ITEMS, default="4",
                               description="JMA intensity class to scale the record to")
    motion_path: StringProperty(name="Motion", subtype="FILE_PATH", default="//motion.npz",
                                description="Where to write the simulation motion (.npz)")
    rate_hz: FloatProperty(name="Rate", default=120.0, min=60.0, max=480.0, description="Simulation rate (Hz)")
    last_intensity: FloatProperty(name="Intensity", default=float("nan"))
    last_class: StringProperty(name="Class", default="")
    last_scale_factor: FloatProperty(name="Scale", default=float("nan"))
    scene_path: StringProperty(name="Scene Model", subtype="DIR_PATH",
                               description="Scene-model folder (scene.json + meshes) to load and write back")


def _record_paths(settings) -> list[str]:
    path = bpy.path.abspath(settings.record_path).strip()
    if not path:
        raise QuakeError("choose an earthquake record first")
    return [path]


class _QuakeOperator:
    """Mixin: ``run(context)`` does the work and returns the info line; user errors
    (QuakeError, OSError) become one ERROR report instead of a traceback."""

    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            message = self.run(context)
        except QuakeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except OSError as exc:
            self.report({"ERROR"}, f"{exc.filename or 'file'}: {exc.strerror or exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, message)
        return {"FINISHED"}


def _scene_folder(context) -> str:
    folder = bpy.path.abspath(context.scene.quake.scene_path).strip()
    if not folder:
        raise QuakeError("choose a scene-model folder first")
    return folder


class QUAKE_OT_record_intensity(_QuakeOperator, bpy.types.Operator):
    """Compute the JMA instrumental seismic intensity of the chosen record"""

    bl_idname = "quake.record_intensity"
    bl_label = "Compute Intensity"

    def run(self, context):
        from ..seismic.jma_intensity import compute_intensity
        from ..seismic.readers import load_record

        settings = context.scene.quake
        res = compute_intensity(load_record(_record_paths(settings)))
        settings.last_intensity = res.intensity
        settings.last_class = res.jma_class
        return f"JMA intensity {res.intensity:.1f} (class {res.jma_class}), a = {res.a_gal:.2f} gal"


class QUAKE_OT_make_motion(_QuakeOperator, bpy.types.Operator):
    """Scale the record to the target intensity and write the simulation motion file"""

    bl_idname = "quake.make_motion"
    bl_label = "Make Motion"

    def run(self, context):
        from ..seismic.motion import MotionParameters, make_motion, save_motion
        from ..seismic.readers import load_record

        settings = context.scene.quake
        rec = load_record(_record_paths(settings))
        motion = make_motion(rec, MotionParameters(intensity=settings.target_class, rate_hz=settings.rate_hz))
        out = bpy.path.abspath(settings.motion_path)
        save_motion(motion, out)
        settings.last_intensity = motion.info["achieved_intensity"]
        settings.last_class = motion.info["achieved_class"]
        settings.last_scale_factor = motion.info["scale_factor"]
        return f"wrote {out}: x{motion.info['scale_factor']:.3g} -> intensity {motion.info['achieved_intensity']:.1f}"


class QUAKE_OT_load_scene_model(_QuakeOperator, bpy.types.Operator):
    """Build the rigid-body scene of a scene-model folder in the current (empty) scene"""

    bl_idname = "quake.load_scene_model"
    bl_label = "Load Scene Model"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context):
        from ..blender.scene_build import build_scene
        from ..scene_model import load_scene_model

        folder = _scene_folder(context)
        built = build_scene(load_scene_model(folder), folder, reset=False)
        return f"built {len(built['objects'])} objects and {len(built['lights'])} lights from {folder}"


class QUAKE_OT_write_back_scene_model(_QuakeOperator, bpy.types.Operator):
    """Write the edits made in Blender (poses, masses, friction, deleted objects, lights) back to the scene model"""

    bl_idname = "quake.write_back_scene_model"
    bl_label = "Write Back to Scene Model"

    def run(self, context):
        from ..blender.scene_build import write_back
        from ..scene_model import load_scene_model

        folder = _scene_folder(context)
        model = write_back(load_scene_model(folder), folder, save=True)
        return f"wrote {folder}: {len(model.objects)} objects, {len(model.lights)} lights"


class QUAKE_PT_earthquake(bpy.types.Panel):
    bl_label = "Earthquake"
    bl_idname = "QUAKE_PT_earthquake"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Quake"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.quake
        layout.prop(settings, "record_path")
        layout.operator(QUAKE_OT_record_intensity.bl_idname)
        if settings.last_class:
            layout.label(text=f"Intensity {settings.last_intensity:.1f} (class {settings.last_class})")
        layout.separator()
        layout.prop(settings, "target_class")
        layout.prop(settings, "rate_hz")
        layout.prop(settings, "motion_path")
        layout.operator(QUAKE_OT_make_motion.bl_idname)
        layout.separator()
        layout.prop(settings, "scene_path")
        row = layout.row()
        row.operator(QUAKE_OT_load_scene_model.bl_idname)
        row.operator(QUAKE_OT_write_back_scene_model.bl_idname)


CLASSES = (QUAKE_PG_settings, QUAKE_OT_record_intensity, QUAKE_OT_make_motion, QUAKE_OT_load_scene_model,
           QUAKE_OT_write_back_scene_model, QUAKE_PT_earthquake)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.quake = PointerProperty(type=QUAKE_PG_settings)


def unregister():
    del bpy.types.Scene.quake
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
