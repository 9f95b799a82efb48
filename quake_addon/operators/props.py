"""The add-on's properties: per-scene settings (mapping onto the CLI's options), per-object physics, preferences.

:func:`experience_options` turns the scene settings into the same
:class:`~quake_addon.experience.options.ExperienceOptions` the command line
builds, so the UI and ``quake build`` cannot disagree.
"""
from __future__ import annotations

import math

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)

INTENSITY_ITEMS = [(c, c, f"JMA class {c}") for c in ("3", "4", "5-", "5+", "6-", "6+", "7")]
ROOT_PACKAGE = __package__.rpartition(".")[0]        # "quake_addon" or "bl_ext.<repo>.quake_addon"


class QUAKE_AP_preferences(bpy.types.AddonPreferences):
    """Where the pipeline runs the long stages (scan preprocessing, reconstruction, builds)."""

    bl_idname = ROOT_PACKAGE

    pipeline: StringProperty(
        name="Pipeline command", subtype="FILE_PATH", default="",
        description="The `quake` command of an installed Quake Room pipeline (e.g. .../quake-room/.venv/bin/quake); "
                    "empty: `quake` on PATH, or this Blender's Python when it has the pipeline's packages")

    def draw(self, context):
        self.layout.prop(self, "pipeline")
        self.layout.label(text="Long stages run as this command in a child process; the UI stays responsive.")


class QUAKE_PG_impact(bpy.types.PropertyGroup):
    """One impact of the experience (impacts.json): when, who, how hard."""

    frame: IntProperty(name="Frame")
    time_s: FloatProperty(name="Time", unit="TIME_ABSOLUTE")
    objects: StringProperty(name="Objects")
    speed: FloatProperty(name="Speed", description="Normal approach speed, m/s")
    energy: FloatProperty(name="Energy", description="Kinetic energy lost, J")


def _set_friction(self, context):
    ob = self.id_data
    ob["quake_friction"] = float(self.friction)
    if ob.rigid_body is not None:
        ob.rigid_body.friction = math.sqrt(max(self.friction, 0.0))   # Bullet multiplies the pair's values


class QUAKE_PG_object(bpy.types.PropertyGroup):
    """A scene-model object's material friction (the contact's is the pair's geometric mean)."""

    friction: FloatProperty(name="Friction (material)", min=0.0, max=2.0, default=0.5, update=_set_friction,
                            description="Coulomb coefficient of the object's material; Bullet gets its square root")


class QUAKE_PG_settings(bpy.types.PropertyGroup):
    """Per-scene settings and the last results of the pipeline."""

    # earthquake
    record_path: StringProperty(name="Record", subtype="FILE_PATH",
                                description="Earthquake record: K-NET/KiK-net file or stem, JMA CSV, PEER AT2, CSV")
    record_path_2: StringProperty(name="Component 2", subtype="FILE_PATH",
                                  description="A second component file (PEER AT2 records come one file per component)")
    record_path_3: StringProperty(name="Component 3", subtype="FILE_PATH", description="A third component file")
    record_format: EnumProperty(name="Format", default="auto", description="How to read the record",
                                items=[("auto", "Detect", "detect the format"), ("knet", "K-NET", ""),
                                       ("kiknet", "KiK-net", ""), ("jma-csv", "JMA CSV", ""),
                                       ("peer-at2", "PEER AT2", ""), ("csv", "CSV", "time,NS,EW,UD")])
    kiknet_sensor: EnumProperty(name="Sensor", default="surface", description="KiK-net sensor when both are there",
                                items=[("surface", "Surface", ""), ("borehole", "Borehole", "")])
    target_class: EnumProperty(name="Target", items=INTENSITY_ITEMS, default="4",
                               description="JMA intensity class to scale the record to")
    window_s: FloatProperty(name="Window", default=0.0, min=0.0, unit="TIME_ABSOLUTE",
                            description="Seconds of strongest shaking to take from the record (0: the duration)")
    duration_s: FloatProperty(name="Duration", default=30.0, min=1.0, max=600.0, unit="TIME_ABSOLUTE",
                              description="Seconds of shaking in the experience")
    azimuth_deg: FloatProperty(name="Azimuth", default=0.0, min=-360.0, max=360.0,
                               description="Compass bearing of the room's +Y axis, degrees")
    motion_path: StringProperty(name="Motion", subtype="FILE_PATH", default="//motion.npz",
                                description="Where to write the simulation motion (.npz)")
    rate_hz: FloatProperty(name="Rate", default=120.0, min=60.0, max=480.0, description="Simulation rate (Hz)")
    last_intensity: FloatProperty(name="Intensity", default=float("nan"))
    last_class: StringProperty(name="Class", default="")
    last_scale_factor: FloatProperty(name="Scale", default=float("nan"))
    plot_image: StringProperty(name="Plot", default="", description="Image datablock of the record's plot")
    # folders of the stages
    session_path: StringProperty(name="Scan Session", subtype="DIR_PATH", description="quake scan output")
    clouds_path: StringProperty(name="Clouds", subtype="DIR_PATH", description="quake preprocess output")
    scene_path: StringProperty(name="Scene Model", subtype="DIR_PATH",
                               description="Scene-model folder (scene.json + meshes) to load and write back")
    experience_path: StringProperty(name="Experience", subtype="DIR_PATH", description="quake build output")
    recon_until: EnumProperty(name="Until", default="objects", description="Last reconstruction stage to run",
                              items=[(s, s.title(), f"stop after the {s} stage")
                                     for s in ("align", "frame", "lights", "shell", "objects")])
    recon_force: BoolProperty(name="Force", description="Recompute stages whose inputs did not change")
    # experience options (ExperienceOptions)
    posture: EnumProperty(name="Posture", items=[("seated", "Seated", ""), ("standing", "Standing", "")])
    rule: EnumProperty(name="Sounds", items=[("plausible", "Plausible", "pair-aware playback rule"),
                                             ("thesis", "Thesis", "thesis Algorithm 2")])
    fps: IntProperty(name="FPS", default=60, min=24, max=240)
    seed: IntProperty(name="Seed", default=0, min=0)
    sounds_path: StringProperty(name="Sounds", subtype="DIR_PATH", default="",
                                description="Collision sound sources (empty: the pipeline's bundled ones)")
    render: EnumProperty(name="Render", items=[("preview", "Preview", "Workbench 480x540 per eye, 15 fps"),
                                               ("final", "Final", "EEVEE 960x1080 per eye, 75 fps")])
    frame_start: IntProperty(name="From", default=1, min=1)
    frame_end: IntProperty(name="To", default=0, min=0, description="0: to the end")
    # background job
    job_stage: StringProperty(name="Stage")
    job_status: StringProperty(name="Status")
    job_progress: FloatProperty(name="Progress", subtype="FACTOR", min=0.0, max=1.0)
    job_running: BoolProperty(name="Running", description="Reset when a file is loaded (no job survives it)")
    job_cancel: BoolProperty(name="Cancel requested")
    # the experience's impacts
    impacts: CollectionProperty(type=QUAKE_PG_impact)
    impact_index: IntProperty(name="Impact", default=0)


def experience_options(settings, *, render: str = "none"):
    """The scene settings as ExperienceOptions (validated)."""
    from ..experience.options import ExperienceOptions
    from ..experience.options import DEFAULT_SOUNDS
    frames = None
    if render != "none" and settings.frame_end:
        frames = (settings.frame_start, settings.frame_end)
    sounds = bpy.path.abspath(settings.sounds_path).strip() if settings.sounds_path else str(DEFAULT_SOUNDS)
    return ExperienceOptions(intensity=settings.target_class, duration_s=settings.duration_s,
                             window_s=settings.window_s or None, azimuth_deg=settings.azimuth_deg,
                             fps=settings.fps, posture=settings.posture, rule=settings.rule, seed=settings.seed,
                             sounds_dir=sounds, record_format=record_format(settings),
                             kiknet_sensor=settings.kiknet_sensor, render=render, frames=frames).validate()


def record_format(settings) -> str | None:
    return None if settings.record_format == "auto" else settings.record_format


CLASSES = (QUAKE_AP_preferences, QUAKE_PG_impact, QUAKE_PG_object, QUAKE_PG_settings)


@bpy.app.handlers.persistent
def reset_jobs(*_args):
    """A job is a child process of the session that started it: none survives loading a file."""
    for scene in bpy.data.scenes:
        if hasattr(scene, "quake"):
            scene.quake.job_running = False
            scene.quake.job_cancel = False


def register_properties():
    bpy.types.Scene.quake = PointerProperty(type=QUAKE_PG_settings)
    bpy.types.Object.quake = PointerProperty(type=QUAKE_PG_object)
    bpy.app.handlers.load_post.append(reset_jobs)


def unregister_properties():
    if reset_jobs in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(reset_jobs)
    del bpy.types.Object.quake
    del bpy.types.Scene.quake
