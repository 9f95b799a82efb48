"""The add-on's operators: thin calls into the core; long stages run as background jobs (quake_addon.jobs).

Every error, a missing dependency included, becomes one line in Blender's UI
(``self.report``), never a console traceback (:class:`QuakeOperator`).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..errors import QuakeError
from .props import ROOT_PACKAGE, experience_options


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
def one_line_error(exc: BaseException) -> str:
    """What the user reads for an exception: the project's message, the missing module, or the exception."""
    if isinstance(exc, QuakeError):
        return str(exc)
    if isinstance(exc, ImportError):
        name = getattr(exc, "name", None) or str(exc)
        return (f"this needs the Python package {name!r}, which this Blender does not have: install the "
                "extension built for your platform (it bundles it), or set the pipeline command in the "
                "add-on's preferences for the long stages")
    if isinstance(exc, OSError):
        return f"{exc.filename or 'file'}: {exc.strerror or exc}"
    if isinstance(exc, RuntimeError) and str(exc).startswith("Error: "):
        return str(exc)[len("Error: "):].strip()      # an operator we called reported it already
    return f"internal error: {exc.__class__.__name__}: {exc}"


class QuakeOperator:
    """Mixin: ``run(context)`` does the work and returns the info line; any exception is one ERROR line."""

    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            message = self.run(context)
        except Exception as exc:       # noqa: BLE001 - the UI shows one line, whatever went wrong
            self.report({"ERROR"}, one_line_error(exc))
            return {"CANCELLED"}
        if message:
            self.report({"INFO"}, message)
        return {"FINISHED"}


def _abspath(path: str) -> str:
    return bpy.path.abspath(path).strip() if path else ""


def _need(path: str, what: str) -> str:
    p = _abspath(path)
    if not p:
        raise QuakeError(f"choose the {what} first")
    return p


def _record_paths(settings) -> list[str]:
    """The record's files: the first, and the other components' when given (PEER AT2: one file each)."""
    first = _need(settings.record_path, "earthquake record")
    return [first] + [_abspath(p) for p in (settings.record_path_2, settings.record_path_3) if _abspath(p)]


def _load_record(settings):
    from ..seismic.readers import load_record
    from .props import record_format
    return load_record(_record_paths(settings), fmt=record_format(settings), kiknet_sensor=settings.kiknet_sensor)


def _scene_folder(context) -> str:
    return _need(context.scene.quake.scene_path, "scene-model folder")


def _quake_objects(context, selected_only=True) -> list:
    obs = context.selected_objects if selected_only else context.scene.objects
    out = []
    for ob in obs:
        while ob is not None and ob.get("quake_role") == "part":    # a collider part: its object
            ob = ob.parent
        if ob is not None and ob.get("quake_role") == "object" and ob not in out:
            out.append(ob)
    return out


def _clear_quake_objects() -> None:
    """Remove what build_scene made (objects, parts, room, lights, their collections)."""
    for ob in [o for o in bpy.data.objects if o.get("quake_role")]:
        bpy.data.objects.remove(ob, do_unlink=True)
    for col in [c for c in bpy.data.collections if c.get("quake_collection") or c.name.startswith("Quake")]:
        bpy.data.collections.remove(col)


def _rebuild(context, model, folder) -> dict:
    from ..blender.scene_build import build_scene
    _clear_quake_objects()
    built = build_scene(model, folder, reset=False)
    for ob in context.scene.objects:
        if ob.get("quake_role") == "object" and "quake_friction" in ob:
            ob.quake.friction = float(ob["quake_friction"])
    return built


# --------------------------------------------------------------------------
# earthquake
# --------------------------------------------------------------------------
class QUAKE_OT_record_intensity(QuakeOperator, bpy.types.Operator):
    """Compute the JMA instrumental seismic intensity of the chosen record and show its plot"""

    bl_idname = "quake.record_intensity"
    bl_label = "Compute Intensity"

    def run(self, context):
        from ..seismic.jma_intensity import compute_intensity

        settings = context.scene.quake
        rec = _load_record(settings)
        res = compute_intensity(rec)
        settings.last_intensity = res.intensity
        settings.last_class = res.jma_class
        try:      # the plot needs matplotlib, which a stock Blender lacks: the numbers stand without it
            from ..seismic.jma_intensity import plot_intensity
            png = Path(bpy.app.tempdir or "/tmp") / "quake_intensity.png"
            plot_intensity(rec, res, png)
            img = bpy.data.images.get("Quake intensity")
            if img is None:
                img = bpy.data.images.load(str(png))
                img.name = "Quake intensity"
            else:
                img.filepath = str(png)
                img.reload()
            img.preview_ensure()             # the panel shows the preview; images.load makes none
            settings.plot_image = img.name
        except ImportError:
            settings.plot_image = ""
        return f"JMA intensity {res.intensity:.1f} (class {res.jma_class}), a = {res.a_gal:.2f} gal"


class QUAKE_OT_make_motion(QuakeOperator, bpy.types.Operator):
    """Scale the record to the target intensity and write the simulation motion file"""

    bl_idname = "quake.make_motion"
    bl_label = "Make Motion"

    def run(self, context):
        from ..seismic.motion import MotionParameters, make_motion, save_motion

        settings = context.scene.quake
        if settings.motion_path.startswith("//") and not bpy.data.filepath:
            raise QuakeError("save the .blend first, or choose an absolute motion path (// is relative to the file)")
        rec = _load_record(settings)
        window = {"window_s": settings.window_s} if settings.window_s else {}    # 0: MotionParameters' default
        params = MotionParameters(intensity=settings.target_class, rate_hz=settings.rate_hz,
                                  azimuth_deg=settings.azimuth_deg, **window)
        motion = make_motion(rec, params)
        out = _abspath(settings.motion_path)
        save_motion(motion, out)
        settings.last_intensity = motion.info["achieved_intensity"]
        settings.last_class = motion.info["achieved_class"]
        settings.last_scale_factor = motion.info["scale_factor"]
        return f"wrote {out}: x{motion.info['scale_factor']:.3g} -> intensity {motion.info['achieved_intensity']:.1f}"


# --------------------------------------------------------------------------
# scene model
# --------------------------------------------------------------------------
class QUAKE_OT_load_scene_model(QuakeOperator, bpy.types.Operator):
    """Build the rigid-body scene of a scene-model folder in the current scene (replacing a loaded one)"""

    bl_idname = "quake.load_scene_model"
    bl_label = "Load Scene Model"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context):
        from ..scene_model import load_scene_model
        folder = _scene_folder(context)
        built = _rebuild(context, load_scene_model(folder), folder)
        return f"built {len(built['objects'])} objects and {len(built['lights'])} lights from {folder}"


class QUAKE_OT_import_scene_model(ImportHelper, QuakeOperator, bpy.types.Operator):
    """Import a Quake Room scene model (its scene.json)"""

    bl_idname = "quake.import_scene_model"
    bl_label = "Quake Room Scene Model (scene.json)"
    filename_ext = ".json"
    filter_glob: StringProperty(default="scene.json", options={"HIDDEN"})

    def run(self, context):
        context.scene.quake.scene_path = str(Path(self.filepath).parent)
        return QUAKE_OT_load_scene_model.run(self, context)


class QUAKE_OT_write_back_scene_model(QuakeOperator, bpy.types.Operator):
    """Write the edits made in Blender (poses, masses, friction, fixed, deleted objects, lights) to the scene model"""

    bl_idname = "quake.write_back_scene_model"
    bl_label = "Write Back to Scene Model"

    @classmethod
    def poll(cls, context):
        return any(o.get("quake_role") == "object" for o in context.scene.objects)

    def run(self, context):
        from ..blender.scene_build import write_back
        from ..scene_model import load_scene_model
        folder = _scene_folder(context)
        model = write_back(load_scene_model(folder), folder, save=True)
        return f"wrote {folder}: {len(model.objects)} objects, {len(model.lights)} lights"


class _TouchUp(QuakeOperator):
    """Write the Blender edits back, apply one scene-model edit, save, rebuild the scene.

    No UNDO flag: the edit is saved to scene.json at once, which Ctrl+Z could not take back.
    """

    bl_options = {"REGISTER"}
    min_objects = 1

    @classmethod
    def poll(cls, context):
        return len(_quake_objects(context)) >= cls.min_objects

    def edit(self, model, folder, ids):
        raise NotImplementedError

    def run(self, context):
        from ..blender.scene_build import write_back
        from ..scene_model import load_scene_model, save_scene_model
        folder = _scene_folder(context)
        obs = _quake_objects(context)
        active = context.active_object
        while active is not None and active.get("quake_role") == "part":
            active = active.parent
        if active in obs:                         # the active object first: it is the one kept
            obs.remove(active)
            obs.insert(0, active)
        ids = [ob["quake_id"] for ob in obs]
        if len(ids) < self.min_objects:
            raise QuakeError(f"select {self.min_objects} or more scene-model objects")
        model = write_back(load_scene_model(folder), folder, save=False)
        new, message = self.edit(model, folder, ids)
        save_scene_model(new, folder)
        _rebuild(context, new, folder)
        return message


class QUAKE_OT_merge_objects(_TouchUp, bpy.types.Operator):
    """Merge the selected objects into the active one (one piece of furniture found as several)"""

    bl_idname = "quake.merge_objects"
    bl_label = "Merge Objects"
    min_objects = 2

    def edit(self, model, folder, ids):
        from ..scene_model.edits import merge_objects
        return merge_objects(model, folder, ids), f"merged {', '.join(ids[1:])} into {ids[0]}"


class QUAKE_OT_split_object(_TouchUp, bpy.types.Operator):
    """Split the active object into its mesh's connected pieces (several pieces of furniture found as one)"""

    bl_idname = "quake.split_object"
    bl_label = "Split Object"

    def edit(self, model, folder, ids):
        from ..scene_model.edits import split_object
        new = split_object(model, folder, ids[0])
        pieces = [o.id for o in new.objects if o.extras.get("split_from") == ids[0]]
        return new, f"split {ids[0]} into {', '.join(pieces)}"


class QUAKE_OT_mark_fixed(_TouchUp, bpy.types.Operator):
    """Mark the selected objects fixed (bolted down) or part of the room, or free them again"""

    bl_idname = "quake.mark_fixed"
    bl_label = "Mark Fixed"
    mode: EnumProperty(name="As", items=[("FIXED", "Fixed", "bolted down: does not move"),
                                        ("ROOM", "Part of the Room", "built in: fixed and marked as the room's"),
                                        ("FREE", "Free", "a loose object again")], default="FIXED")

    def edit(self, model, folder, ids):
        from ..scene_model.edits import set_fixed
        new = set_fixed(model, ids, fixed=self.mode != "FREE", room_part=self.mode == "ROOM")
        return new, f"{', '.join(ids)}: {self.mode.lower()}"


class QUAKE_OT_delete_ghost(_TouchUp, bpy.types.Operator):
    """Delete the selected objects from the scene model (ghosts of people or doors that moved during the scan)"""

    bl_idname = "quake.delete_ghost"
    bl_label = "Delete Ghost"

    def edit(self, model, folder, ids):
        from ..scene_model.edits import delete_objects
        return delete_objects(model, ids), f"deleted {', '.join(ids)} (their mesh files are kept)"


# --------------------------------------------------------------------------
# scans: the preprocessed spots, and scan poses fixed by hand
# --------------------------------------------------------------------------
SCAN_COLLECTION = "Quake scans"
MAX_SCAN_POINTS = 150_000


def _points_node_group():
    """Geometry nodes "Mesh to Points": loose vertices are invisible in object mode, points are not."""
    ng = bpy.data.node_groups.get("Quake scan points")
    if ng is None:
        ng = bpy.data.node_groups.new("Quake scan points", "GeometryNodeTree")
        ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
        ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
        gin, gout = ng.nodes.new("NodeGroupInput"), ng.nodes.new("NodeGroupOutput")
        to_points = ng.nodes.new("GeometryNodeMeshToPoints")
        to_points.inputs["Radius"].default_value = 0.006
        ng.links.new(gin.outputs[0], to_points.inputs["Mesh"])
        ng.links.new(to_points.outputs["Points"], gout.inputs[0])
    return ng


def import_scans(context, clouds: str, scene_folder: str | None) -> list:
    """One point object per preprocessed spot (its cloud.ply, every k-th point), placed at the scene model's
    scan pose when there is one; the panoramas as images."""
    import numpy as np
    from ..preprocess.point_cloud import read_point_cloud
    clouds = Path(clouds)
    spots = sorted(p for p in clouds.iterdir() if (p / "cloud.ply").is_file()) if clouds.is_dir() else []
    if not spots:
        raise QuakeError("no preprocessed spots (spot folders with cloud.ply) here", clouds)
    poses = {}
    if scene_folder and (Path(scene_folder) / "scene.json").is_file():
        from ..scene_model import load_scene_model
        poses = {sp.id: sp.pose for sp in load_scene_model(scene_folder).scan_spots}
    col = bpy.data.collections.get(SCAN_COLLECTION) or bpy.data.collections.new(SCAN_COLLECTION)
    col["quake_collection"] = True
    if col.name not in context.scene.collection.children:
        context.scene.collection.children.link(col)
    made = []
    for spot in spots:
        name = spot.name
        old = next((o for o in bpy.data.objects if o.get("quake_role") == "scan_spot" and o.get("quake_id") == name),
                   None)
        if old is not None:
            bpy.data.objects.remove(old, do_unlink=True)
        cloud = read_point_cloud(spot / "cloud.ply")
        step = max(1, len(cloud.points) // MAX_SCAN_POINTS)
        pts = np.asarray(cloud.points[::step], np.float32)
        me = bpy.data.meshes.new(f"Scan {name}")
        me.vertices.add(len(pts))
        me.vertices.foreach_set("co", pts.ravel())
        if cloud.colors is not None:
            c = np.asarray(cloud.colors[::step], np.float32)
            c = c / 255.0 if c.max() > 1.0 else c
            attr = me.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
            attr.data.foreach_set("color", np.column_stack([c[:, :3], np.ones(len(c), np.float32)]).ravel())
        me.update()
        ob = bpy.data.objects.new(f"Scan {name}", me)
        ob["quake_role"], ob["quake_id"] = "scan_spot", name
        ob.rotation_mode = "QUATERNION"
        if name in poses:
            ob.location, ob.rotation_quaternion = poses[name].location, poses[name].rotation
        ob.modifiers.new("Points", "NODES").node_group = _points_node_group()
        col.objects.link(ob)
        pano = spot / "panorama.png"
        if pano.is_file() and bpy.data.images.get(f"Panorama {name}") is None:
            bpy.data.images.load(str(pano)).name = f"Panorama {name}"
        made.append(ob)
    return made


class QUAKE_OT_import_scans(QuakeOperator, bpy.types.Operator):
    """Show the preprocessed spots: each spot's point cloud (at its reconstructed pose) and its panorama"""

    bl_idname = "quake.import_scans"
    bl_label = "Import Scans"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context):
        s = context.scene.quake
        obs = import_scans(context, _need(s.clouds_path, "clouds folder"), _abspath(s.scene_path))
        return f"imported {len(obs)} spots into the '{SCAN_COLLECTION}' collection"


class QUAKE_OT_fix_scan_pose(QuakeOperator, bpy.types.Operator):
    """Keep the selected scans where you moved them (an alignment the automation got wrong), then reconstruct
    the stages after the alignment with it"""

    bl_idname = "quake.fix_scan_pose"
    bl_label = "Fix Scan Pose"
    rerun: BoolProperty(name="Reconstruct", default=True, description="Re-run the reconstruction afterwards")

    @classmethod
    def poll(cls, context):
        return any(o.get("quake_role") == "scan_spot" for o in context.selected_objects)

    def run(self, context):
        import numpy as np
        from ..recon.pose_overrides import set_pose_override
        folder = _scene_folder(context)
        fixed = []
        for ob in context.selected_objects:
            if ob.get("quake_role") == "scan_spot":
                set_pose_override(folder, ob["quake_id"], np.array(ob.matrix_world, dtype=float))
                fixed.append(ob["quake_id"])
        message = f"stored the pose of {', '.join(fixed)} in {folder}/recon/pose_overrides.json"
        if self.rerun:
            mode = "INVOKE_DEFAULT" if context.window is not None else "EXEC_DEFAULT"
            bpy.ops.quake.run_stage(mode, stage="reconstruct")
            message += "; reconstructing"
        return message


class QUAKE_OT_retexture_object(QuakeOperator, bpy.types.Operator):
    """Re-bake the active object's texture for its mesh as it is now (after a merge, a split or mesh edits),
    from the reconstruction's merged cloud, as a background job"""

    bl_idname = "quake.retexture_object"
    bl_label = "Re-bake Texture"

    @classmethod
    def poll(cls, context):
        return len(_quake_objects(context)) == 1

    def run(self, context):
        import numpy as np
        from ..scene_model import write_mesh
        folder = _scene_folder(context)
        ob = _quake_objects(context)[0]
        me = ob.data
        v = np.empty(len(me.vertices) * 3, np.float64)
        me.vertices.foreach_get("co", v)
        v = v.reshape(-1, 3) + np.asarray(ob.get("quake_com", (0.0, 0.0, 0.0)), float)   # scene-model object space
        me.calc_loop_triangles()
        f = np.empty(len(me.loop_triangles) * 3, np.int64)
        me.loop_triangles.foreach_get("vertices", f)
        ident = str(ob["quake_id"])          # the scene is rebuilt when the job ends: keep the id, not the object
        from ..blender.scene_build import write_back
        from ..scene_model import load_scene_model
        write_back(load_scene_model(folder), folder, save=True)      # the reload after the job keeps the edits
        path = write_mesh(folder, f"objects/{ident}-edited.ply", v, f.reshape(-1, 3))
        mode = "INVOKE_DEFAULT" if context.window is not None else "EXEC_DEFAULT"
        bpy.ops.quake.run_stage(mode, stage="retexture",
                                extra_args=json.dumps(["--object", ident, "--mesh", str(path)]))
        return f"re-baking {ident}'s texture"


# --------------------------------------------------------------------------
# background stages
# --------------------------------------------------------------------------
def stage_job_argv(context, stage: str, extra: list[str] | None = None) -> list[str]:
    """The pipeline arguments of ``stage`` from the scene settings."""
    from ..jobs import stage_argv
    s = context.scene.quake
    if stage == "preprocess":
        return stage_argv("preprocess", inputs=[_need(s.session_path, "scan session")],
                          out=_need(s.clouds_path, "clouds folder"))
    if stage == "reconstruct":
        extra = ["--until", s.recon_until] + (["--force"] if s.recon_force else [])
        return stage_argv("reconstruct", inputs=[_need(s.clouds_path, "clouds folder")],
                          out=_need(s.scene_path, "scene-model folder"), extra=extra)
    if stage == "retexture":
        return stage_argv("retexture", inputs=[_need(s.scene_path, "scene-model folder")], out="in place",
                          extra=extra or [])
    render = s.render if stage == "render" else "none"
    options = experience_options(s, render=render)
    return stage_argv(stage, inputs=[_need(s.scene_path, "scene-model folder"), *_record_paths(s)],
                      out=_need(s.experience_path, "experience folder"), extra=options.to_argv())


def _pipeline_prefix(context) -> list[str]:
    from ..jobs import pipeline_command
    prefs = context.preferences.addons.get(ROOT_PACKAGE)
    configured = prefs.preferences.pipeline if prefs is not None else ""
    return pipeline_command(configured)


class QUAKE_OT_run_stage(bpy.types.Operator):
    """Run a pipeline stage in the background (progress in the status bar, Cancel in the Quake tab stops it)"""

    bl_idname = "quake.run_stage"
    bl_label = "Run Stage"
    stage: EnumProperty(name="Stage", items=[("preprocess", "Preprocess", "panoramas, filtered ranges, clouds"),
                                            ("reconstruct", "Reconstruct", "scene model from the clouds"),
                                            ("build", "Build Experience", "simulation, sound, viewer, glTF"),
                                            ("render", "Render", "stereo frames of the built experience"),
                                            ("retexture", "Re-bake Texture", "one object's texture from the cloud")])
    extra_args: StringProperty(name="Extra arguments", default="", options={"HIDDEN"},
                               description="JSON list of further arguments of the stage")
    load_result: BoolProperty(name="Load result", default=True,
                              description="Load the scene model / experience when the stage is done")

    _job = None
    _timer = None

    @classmethod
    def poll(cls, context):
        return not context.scene.quake.job_running

    def _start(self, context):
        from ..jobs import Job
        extra = json.loads(self.extra_args) if self.extra_args else None
        tail = stage_job_argv(context, self.stage, extra)    # the user's inputs first: their errors first
        argv = _pipeline_prefix(context) + tail
        s = context.scene.quake
        s.job_stage, s.job_status, s.job_progress, s.job_running, s.job_cancel = self.stage, "starting", 0.0, True, False
        return Job(argv, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def _finish(self, context, job) -> set:
        s = context.scene.quake
        s.job_running = False
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        if job.cancelled:
            s.job_status = "cancelled"
            self.report({"WARNING"}, f"{self.stage}: cancelled after {job.elapsed_s:.0f} s")
            return {"CANCELLED"}
        if job.returncode != 0:
            s.job_status = job.error_line()
            self.report({"ERROR"}, f"{self.stage}: {job.error_line()}")
            return {"CANCELLED"}
        s.job_progress, s.job_status = 1.0, f"done in {job.elapsed_s:.0f} s"
        message = f"{self.stage}: done in {job.elapsed_s:.0f} s"
        if self.load_result:
            try:
                if self.stage in ("reconstruct", "retexture"):
                    message += "; " + QUAKE_OT_load_scene_model.run(self, context)
                elif self.stage in ("build", "render"):
                    message += "; " + load_experience(context, _abspath(s.experience_path))
            except Exception as exc:     # noqa: BLE001
                self.report({"ERROR"}, one_line_error(exc))
                return {"CANCELLED"}
        self.report({"INFO"}, message)
        return {"FINISHED"}

    def execute(self, context):
        """Blocking (scripts, tests, background Blender): start, wait, finish."""
        try:
            job = self._start(context)
        except Exception as exc:     # noqa: BLE001
            context.scene.quake.job_running = False
            self.report({"ERROR"}, one_line_error(exc))
            return {"CANCELLED"}
        job.wait()
        return self._finish(context, job)

    def invoke(self, context, event):
        try:
            self._job = self._start(context)
        except Exception as exc:     # noqa: BLE001
            context.scene.quake.job_running = False
            self.report({"ERROR"}, one_line_error(exc))
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.25, window=context.window)
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        s = context.scene.quake
        if s.job_cancel:                 # the Cancel button (Esc belongs to the other tools in the viewport)
            self._job.cancel()
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        running = self._job.poll()
        s.job_progress, s.job_status = self._job.fraction, self._job.status
        context.window_manager.progress_update(int(1000 * self._job.fraction))
        if context.workspace is not None:
            context.workspace.status_text_set(f"Quake {self.stage}: {self._job.status}  (Cancel in the Quake tab)")
        for area in context.screen.areas if context.screen else []:
            if area.type == "VIEW_3D":
                area.tag_redraw()
        if running:
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()
        return self._finish(context, self._job)


class QUAKE_OT_cancel_stage(bpy.types.Operator):
    """Stop the running background stage"""

    bl_idname = "quake.cancel_stage"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return context.scene.quake.job_running

    def execute(self, context):
        context.scene.quake.job_cancel = True
        return {"FINISHED"}


# --------------------------------------------------------------------------
# experience
# --------------------------------------------------------------------------
def load_experience(context, folder: str) -> str:
    """Append the experience's scene from experience.blend, make it current, list its impacts."""
    folder = Path(folder)
    blend = folder / "experience.blend"
    if not blend.is_file():
        raise QuakeError("no experience.blend: build the experience first", folder)
    settings_before = {k: getattr(context.scene.quake, k) for k in ("record_path", "scene_path", "experience_path",
                                                                   "target_class", "duration_s")}
    with bpy.data.libraries.load(str(blend), link=False) as (src, dst):
        dst.scenes = list(src.scenes[:1])
    scene = dst.scenes[0]
    scene.name = f"Experience {folder.name}"
    if context.window is not None:
        context.window.scene = scene
    for k, v in settings_before.items():
        setattr(scene.quake, k, v)
    n = fill_impacts(scene, folder)
    audio = folder / "audio.wav"
    has_strip = scene.sequence_editor is not None and any(
        st.type == "SOUND" for st in scene.sequence_editor.strips_all)
    if audio.is_file() and not has_strip:
        from ..blender.experience import add_sound_strip
        add_sound_strip(scene, audio)
    return f"loaded {scene.name}: {scene.frame_end - scene.frame_start + 1} frames, {n} impacts"


def fill_impacts(scene, folder) -> int:
    path = Path(folder) / "impacts.json"
    scene.quake.impacts.clear()
    if not path.is_file():
        return 0
    data = json.loads(path.read_text())
    for row in data.get("impacts", []):
        item = scene.quake.impacts.add()
        item.frame, item.time_s = int(row["frame"]), float(row["time_s"])
        item.objects = f"{row['object']} / {row['partner']}"
        item.speed, item.energy = float(row.get("normal_speed", 0.0)), float(row.get("energy", 0.0))
    return len(scene.quake.impacts)


class QUAKE_OT_load_experience(QuakeOperator, bpy.types.Operator):
    """Load the built experience (its scene, the mixed sound as a strip, the impacts)"""

    bl_idname = "quake.load_experience"
    bl_label = "Load Experience"

    def run(self, context):
        return load_experience(context, _need(context.scene.quake.experience_path, "experience folder"))


class QUAKE_OT_jump_to_impact(bpy.types.Operator):
    """Go to the frame of an impact"""

    bl_idname = "quake.jump_to_impact"
    bl_label = "Go to Impact"
    index: IntProperty(default=-1)

    @classmethod
    def poll(cls, context):
        return len(context.scene.quake.impacts) > 0

    def execute(self, context):
        s = context.scene.quake
        i = self.index if self.index >= 0 else s.impact_index
        if not 0 <= i < len(s.impacts):
            self.report({"ERROR"}, f"no impact {i}")
            return {"CANCELLED"}
        context.scene.frame_set(s.impacts[i].frame)
        s.impact_index = i
        return {"FINISHED"}


class QUAKE_OT_mixdown(ExportHelper, QuakeOperator, bpy.types.Operator):
    """Write the scene's sound (the experience's mix strip) to a WAV file"""

    bl_idname = "quake.mixdown"
    bl_label = "Audio Mixdown"
    filename_ext = ".wav"

    def run(self, context):
        bpy.ops.sound.mixdown(filepath=self.filepath, container="WAV", codec="PCM", format="S16")
        return f"wrote {self.filepath}"


class QUAKE_OT_export_gltf(ExportHelper, QuakeOperator, bpy.types.Operator):
    """Export the scene as glTF with the OMI physics extensions (the baked variant: bodies follow the animation)"""

    bl_idname = "quake.export_gltf"
    bl_label = "Quake Room glTF (.glb, OMI physics)"
    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb", options={"HIDDEN"})

    def run(self, context):
        from ..blender.export_gltf import export_glb
        path = export_glb(self.filepath, scene=context.scene)
        return f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)"


CLASSES = (QUAKE_OT_record_intensity, QUAKE_OT_make_motion, QUAKE_OT_load_scene_model, QUAKE_OT_import_scene_model,
           QUAKE_OT_import_scans, QUAKE_OT_fix_scan_pose, QUAKE_OT_retexture_object,
           QUAKE_OT_write_back_scene_model, QUAKE_OT_merge_objects, QUAKE_OT_split_object, QUAKE_OT_mark_fixed,
           QUAKE_OT_delete_ghost, QUAKE_OT_run_stage, QUAKE_OT_cancel_stage, QUAKE_OT_load_experience,
           QUAKE_OT_jump_to_impact, QUAKE_OT_mixdown, QUAKE_OT_export_gltf)
