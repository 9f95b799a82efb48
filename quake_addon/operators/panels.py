"""The add-on's panels (3D viewport sidebar, tab "Quake") and File > Import / Export entries.

Every ``draw`` works on an empty scene and on a loaded one (tested).
"""
from __future__ import annotations

import math

import bpy

from . import ops


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Quake"


def _job_box(layout, s, stages):
    if s.job_running and s.job_stage in stages:
        box = layout.box()
        box.label(text=f"{s.job_stage}: {s.job_status}"[:90], icon="TIME")
        box.prop(s, "job_progress", text="", slider=True)
        box.operator(ops.QUAKE_OT_cancel_stage.bl_idname, icon="CANCEL")
    elif s.job_stage in stages and s.job_status:
        layout.label(text=f"last {s.job_stage}: {s.job_status}"[:90])


class QUAKE_PT_scan(_Panel, bpy.types.Panel):
    bl_label = "Scan & Reconstruct"
    bl_idname = "QUAKE_PT_scan"
    bl_order = 0

    def draw(self, context):
        layout, s = self.layout, context.scene.quake
        layout.prop(s, "session_path")
        layout.prop(s, "clouds_path")
        row = layout.row(align=True)
        row.operator(ops.QUAKE_OT_run_stage.bl_idname, text="Preprocess", icon="IMAGE_DATA").stage = "preprocess"
        row.operator(ops.QUAKE_OT_import_scans.bl_idname, icon="POINTCLOUD_DATA")
        row = layout.row(align=True)
        row.prop(s, "recon_until")
        row.prop(s, "recon_force", toggle=True)
        layout.prop(s, "scene_path")
        row = layout.row(align=True)
        row.operator(ops.QUAKE_OT_run_stage.bl_idname, text="Reconstruct", icon="MESH_CUBE").stage = "reconstruct"
        row.operator(ops.QUAKE_OT_fix_scan_pose.bl_idname, icon="ORIENTATION_GLOBAL")
        _job_box(layout, s, ("preprocess", "reconstruct"))


class QUAKE_PT_scene_model(_Panel, bpy.types.Panel):
    bl_label = "Scene Model"
    bl_idname = "QUAKE_PT_scene_model"
    bl_order = 1

    def draw(self, context):
        layout, s = self.layout, context.scene.quake
        layout.prop(s, "scene_path")
        row = layout.row()
        row.operator(ops.QUAKE_OT_load_scene_model.bl_idname, icon="IMPORT")
        row.operator(ops.QUAKE_OT_write_back_scene_model.bl_idname, icon="EXPORT")
        col = layout.column(align=True)
        col.label(text="Touch up the selection:")
        row = col.row(align=True)
        row.operator(ops.QUAKE_OT_merge_objects.bl_idname, text="Merge")
        row.operator(ops.QUAKE_OT_split_object.bl_idname, text="Split")
        row = col.row(align=True)
        row.operator(ops.QUAKE_OT_mark_fixed.bl_idname, text="Fixed").mode = "FIXED"
        row.operator(ops.QUAKE_OT_mark_fixed.bl_idname, text="Room Part").mode = "ROOM"
        row.operator(ops.QUAKE_OT_mark_fixed.bl_idname, text="Free").mode = "FREE"
        row = col.row(align=True)
        row.operator(ops.QUAKE_OT_delete_ghost.bl_idname, icon="GHOST_ENABLED")
        row.operator(ops.QUAKE_OT_retexture_object.bl_idname, icon="TEXTURE")
        _job_box(layout, s, ("retexture",))
        ob = context.active_object
        while ob is not None and ob.get("quake_role") == "part":
            ob = ob.parent
        if ob is not None and ob.get("quake_role") == "object" and ob.rigid_body is not None:
            box = layout.box()
            box.label(text=f"{ob.get('quake_id', ob.name)}", icon="OBJECT_DATA")
            box.prop(ob.rigid_body, "mass")
            box.prop(ob.quake, "friction")
            box.prop(ob.rigid_body, "restitution")
            box.label(text="fixed" if ob.rigid_body.type == "PASSIVE" else "free to move")


class QUAKE_PT_earthquake(_Panel, bpy.types.Panel):
    bl_label = "Earthquake"
    bl_idname = "QUAKE_PT_earthquake"
    bl_order = 2

    def draw(self, context):
        layout, s = self.layout, context.scene.quake
        layout.prop(s, "record_path")
        col = layout.column(align=True)
        col.prop(s, "record_path_2")
        col.prop(s, "record_path_3")
        row = layout.row(align=True)
        row.prop(s, "record_format", text="")
        row.prop(s, "kiknet_sensor", text="")
        layout.operator(ops.QUAKE_OT_record_intensity.bl_idname, icon="GRAPH")
        if s.last_class:
            layout.label(text=f"Intensity {s.last_intensity:.1f} (class {s.last_class})"
                         + (f", scale x{s.last_scale_factor:.3g}" if not math.isnan(s.last_scale_factor) else ""))
        img = bpy.data.images.get(s.plot_image) if s.plot_image else None
        if img is not None and img.preview is not None:
            layout.template_icon(icon_value=img.preview.icon_id, scale=8.0)
        layout.prop(s, "target_class")
        row = layout.row(align=True)
        row.prop(s, "duration_s")
        row.prop(s, "window_s")
        layout.prop(s, "azimuth_deg")
        row = layout.row(align=True)
        row.prop(s, "rate_hz")
        row.prop(s, "motion_path", text="")
        layout.operator(ops.QUAKE_OT_make_motion.bl_idname)


class QUAKE_UL_impacts(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.label(text=f"{item.time_s:6.2f} s")
        row.label(text=item.objects)
        row.label(text=f"{item.speed:.2f} m/s")
        row.operator(ops.QUAKE_OT_jump_to_impact.bl_idname, text="", icon="PLAY").index = index


class QUAKE_PT_experience(_Panel, bpy.types.Panel):
    bl_label = "Experience"
    bl_idname = "QUAKE_PT_experience"
    bl_order = 3

    def draw(self, context):
        layout, s = self.layout, context.scene.quake
        layout.prop(s, "experience_path")
        row = layout.row(align=True)
        row.prop(s, "posture", text="")
        row.prop(s, "rule", text="")
        row = layout.row(align=True)
        row.prop(s, "fps")
        row.prop(s, "seed")
        layout.prop(s, "sounds_path")
        layout.operator(ops.QUAKE_OT_run_stage.bl_idname, text="Build Experience", icon="PHYSICS").stage = "build"
        _job_box(layout, s, ("build",))
        layout.operator(ops.QUAKE_OT_load_experience.bl_idname, icon="SCENE_DATA")
        if len(s.impacts):
            layout.label(text=f"{len(s.impacts)} impacts (click to go to the frame):")
            layout.template_list("QUAKE_UL_impacts", "", s, "impacts", s, "impact_index", rows=4)
        row = layout.row(align=True)
        row.operator("screen.animation_play", text="Play", icon="PLAY")
        row.operator("screen.frame_jump", text="", icon="REW").end = False


class QUAKE_PT_render(_Panel, bpy.types.Panel):
    bl_label = "Render & Export"
    bl_idname = "QUAKE_PT_render"
    bl_order = 4
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout, s = self.layout, context.scene.quake
        layout.prop(s, "render")
        row = layout.row(align=True)
        row.prop(s, "frame_start")
        row.prop(s, "frame_end")
        layout.operator(ops.QUAKE_OT_run_stage.bl_idname, text="Render Stereo Frames", icon="RENDER_ANIMATION"
                        ).stage = "render"
        _job_box(layout, s, ("render",))
        layout.operator(ops.QUAKE_OT_mixdown.bl_idname, icon="SOUND")
        layout.operator(ops.QUAKE_OT_export_gltf.bl_idname, text="Export glTF (OMI physics)", icon="EXPORT")


def menu_import(self, context):
    self.layout.operator(ops.QUAKE_OT_import_scene_model.bl_idname, text="Quake Room Scene Model (scene.json)")


def menu_export(self, context):
    self.layout.operator(ops.QUAKE_OT_export_gltf.bl_idname, text="Quake Room glTF with physics (.glb)")


CLASSES = (QUAKE_PT_scan, QUAKE_PT_scene_model, QUAKE_PT_earthquake, QUAKE_UL_impacts, QUAKE_PT_experience,
           QUAKE_PT_render)
PANELS = (QUAKE_PT_scan, QUAKE_PT_scene_model, QUAKE_PT_earthquake, QUAKE_PT_experience, QUAKE_PT_render)


def register_menus():
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.types.TOPBAR_MT_file_export.append(menu_export)


def unregister_menus():
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
