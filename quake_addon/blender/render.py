"""Stereo frames and the preview video of an experience (thesis 3.6, 4.2.1: DK2, 960x1080 per eye, 75 fps).

Presets (:data:`PRESETS`):

* ``none``: nothing is rendered.
* ``preview``: Workbench, 480x540 per eye, 15 fps, FXAA, world-space
  studio light ("rim.sl") with shadows and cavity (room corners and edges
  read), texture colours (vertex-coloured objects show their mean colour).  Workbench was measured much faster
  than EEVEE here (docs/rendering.md): about 0.28 s against about 6 s per
  stereo frame at this size (EEVEE at one sample), on 2 CPU cores.
* ``final``: EEVEE, 960x1080 per eye, 75 fps (the DK2's rate, the vendor's
  minimum against VR sickness), 32 samples, the scene's lights, soft shadows.

Output frames.  An output frame ``k`` (1, 2, ...) of a preset shows
experience time ``t = (k - 1) / preset.fps``, i.e. scene frame
``1 + t * scene_fps`` (a sub-frame when the rates differ: the recorded
motion is keyed LINEAR, so in-between frames are exact interpolations).
The file name depends on ``k`` alone: ``frame_000001.png`` (side by side,
left eye on the left, width = 2 x eye width) or ``frame_000001_L.png`` /
``frame_000001_R.png`` (per eye).  Each file is rendered under a hidden
temporary name and renamed, so a killed job leaves no half-written frame.
A frame range therefore splits into independent jobs: any set of workers
can render disjoint (or overlapping: the images are identical) ranges
from copies of the same ``experience.blend`` and their folders merge by
copying (docs/rendering.md).

The preview video (:func:`make_preview_video`) is made by Blender's own
FFmpeg output from the frames and the mixed sound in a separate scene's
sequencer: MPEG-4 container, H.264 video, AAC audio at 48 kHz stereo.
"""
from __future__ import annotations

import math
import os
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import bpy
import numpy as np

from ..errors import QuakeError, UsageError

LAYOUTS = ("side_by_side", "per_eye")
FRAME_PATTERN = "frame_{:06d}"
_FRAME_RE = re.compile(r"^frame_(\d{6})(_[LR])?\.png$")
VIDEO_SCENE = "Quake.preview_video"
PREVIEW_STUDIO_LIGHT = "rim.sl"


@dataclass(frozen=True)
class RenderPreset:
    name: str
    engine: str                 # Blender engine identifier
    eye_width: int
    eye_height: int
    fps: int
    samples: int                # EEVEE TAA samples; Workbench: anti-aliasing ('FXAA' or a sample count)
    antialias: str = "FXAA"
    folder: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    "preview": RenderPreset("preview", "BLENDER_WORKBENCH", 480, 540, 15, 1, "FXAA", "frames/preview"),
    "final": RenderPreset("final", "BLENDER_EEVEE", 960, 1080, 75, 32, "", "frames/final"),
}
RENDER_CHOICES = ("none", "preview", "final")


def get_preset(preset) -> RenderPreset | None:
    if isinstance(preset, RenderPreset):
        return preset
    if preset in (None, "none"):
        return None
    if preset not in PRESETS:
        raise UsageError(f"--render must be one of {', '.join(RENDER_CHOICES)}, got {preset!r}")
    return PRESETS[preset]


def parse_frames(text: str | None) -> tuple[int, int] | None:
    """'A-B' (or 'A') -> (A, B), 1-based inclusive output frame numbers; None -> None."""
    if text is None or text == "":
        return None
    m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", str(text))
    if not m:
        raise UsageError(f"--frames must look like START-END (e.g. 1-300), got {text!r}")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) else a
    if a < 1 or b < a:
        raise UsageError(f"--frames {text}: need 1 <= START <= END")
    return a, b


def output_frame_count(scene_frames: int, scene_fps: float, out_fps: float) -> int:
    """Output frames covering scene frames 1..scene_frames (duration (n-1)/scene_fps)."""
    dur = (scene_frames - 1) / float(scene_fps)
    return int(math.floor(dur * out_fps + 1e-9)) + 1


def scene_frame_of(k: int, scene_fps: float, out_fps: float) -> tuple[int, float]:
    """Scene frame (integer, subframe in [0, 1)) shown by output frame ``k``."""
    s = 1.0 + (k - 1) * float(scene_fps) / float(out_fps)
    f = int(math.floor(s + 1e-9))
    sub = s - f
    return f, (0.0 if sub < 1e-9 else float(sub))


def frame_files(out_dir, k: int, *, stereo: bool = True, layout: str = "side_by_side") -> list[Path]:
    """Deterministic file names of output frame ``k``."""
    out_dir = Path(out_dir)
    stem = FRAME_PATTERN.format(k)
    if stereo and layout == "per_eye":
        return [out_dir / f"{stem}_L.png", out_dir / f"{stem}_R.png"]
    return [out_dir / f"{stem}.png"]


# --------------------------------------------------------------------------
# scene set-up
# --------------------------------------------------------------------------
def _mean_vertex_colour(me) -> tuple | None:
    attr = me.color_attributes.get("Col") if hasattr(me, "color_attributes") else None
    if attr is None or not len(attr.data):
        return None
    buf = np.empty(len(attr.data) * 4, dtype=np.float32)
    attr.data.foreach_get("color_srgb", buf)
    return tuple(float(x) for x in buf.reshape(-1, 4).mean(axis=0))


def _workbench_colours(scene) -> None:
    """Viewport colours for Workbench's texture mode: vertex-coloured materials show their mean colour."""
    for ob in scene.objects:
        if ob.type != "MESH" or ob.hide_render:
            continue
        col = _mean_vertex_colour(ob.data)
        if col is None:
            continue
        for mat in ob.data.materials:
            if mat is None:
                continue
            has_image = mat.node_tree is not None and any(n.type == "TEX_IMAGE" for n in mat.node_tree.nodes)
            if not has_image:
                srgb = np.asarray(col[:3])
                lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
                mat.diffuse_color = (*[float(x) for x in lin], 1.0)


def configure_scene(scene, preset: RenderPreset, *, stereo: bool = True, layout: str = "side_by_side") -> None:
    """Engine, resolution, stereo layout and PNG output of ``preset`` (frame timing is render_frames')."""
    if layout not in LAYOUTS:
        raise UsageError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    r = scene.render
    r.engine = preset.engine
    r.resolution_x, r.resolution_y = preset.eye_width, preset.eye_height
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.use_border = False
    r.film_transparent = False
    r.use_motion_blur = False
    r.frame_map_old = r.frame_map_new = 100        # time stays the scene's; sub-frames do the mapping
    ims = r.image_settings
    ims.media_type = "IMAGE"
    ims.file_format = "PNG"
    ims.color_mode = "RGB"
    ims.color_depth = "8"
    ims.compression = 15
    r.use_file_extension = True
    r.use_multiview = bool(stereo)
    if stereo:
        r.views_format = "STEREO_3D"
        if layout == "side_by_side":
            ims.views_format = "STEREO_3D"
            s3d = ims.stereo_3d_format
            s3d.display_mode = "SIDEBYSIDE"
            s3d.use_sidebyside_crosseyed = False
            s3d.use_squeezed_frame = False
        else:
            ims.views_format = "INDIVIDUAL"
    if preset.engine == "BLENDER_WORKBENCH":
        sh = scene.display.shading
        sh.light = "STUDIO"
        sh.studio_light = PREVIEW_STUDIO_LIGHT
        sh.use_world_space_lighting = True       # lit from fixed room directions, not from the camera
        sh.color_type = "TEXTURE"
        sh.show_specular_highlight = False
        sh.show_shadows = False                  # stencil shadows differed between the eyes
        sh.show_cavity = True
        sh.cavity_type = "BOTH"                  # room corners and edges read
        sh.show_object_outline = False
        scene.display.render_aa = preset.antialias or "FXAA"
        _workbench_colours(scene)
    else:
        e = scene.eevee
        e.taa_render_samples = int(preset.samples)
        e.use_shadows = True
        e.use_raytracing = True                  # screen-space reflections / indirect light
        e.use_shadow_jitter_viewport = False


# --------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------
def render_frames(scene, out_dir, preset, frame_range: tuple[int, int] | None = None, *, stereo: bool = True,
                  layout: str = "side_by_side", progress=None) -> dict:
    """Render output frames ``frame_range`` (1-based, inclusive; default all) of ``preset`` as PNG.

    ``scene`` must have a camera (``viewer.apply_viewer``).  Returns figures:
    preset, frames rendered, range, files, wall time, seconds per frame,
    frames per second, output size.  Frames past the experience's end are
    an error; see the module docstring for names and timing.
    """
    preset = get_preset(preset)
    if preset is None:
        return {"preset": "none", "frames": 0}
    if scene.camera is None:
        raise QuakeError("the scene has no camera to render from")
    say = progress or (lambda msg: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene_fps = scene.render.fps / scene.render.fps_base
    scene_frames = scene.frame_end - scene.frame_start + 1
    total = output_frame_count(scene_frames, scene_fps, preset.fps)
    first, last = frame_range if frame_range is not None else (1, total)
    if first < 1 or last < first:
        raise UsageError(f"frame range {first}-{last}: need 1 <= START <= END")
    if last > total:
        raise UsageError(f"frame range {first}-{last} goes past the experience's last {preset.name} frame "
                         f"{total} ({preset.fps} fps)")
    configure_scene(scene, preset, stereo=stereo, layout=layout)
    files: list[str] = []
    walls = []
    t0 = time.perf_counter()
    for k in range(first, last + 1):
        f, sub = scene_frame_of(k, scene_fps, preset.fps)
        scene.frame_set(scene.frame_start - 1 + f, subframe=sub)
        stem = FRAME_PATTERN.format(k)
        tmp_stem = f".{stem}.{os.getpid()}.tmp"
        scene.render.filepath = str(out_dir / f"{tmp_stem}.png")
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True, scene=scene.name)
        walls.append(time.perf_counter() - t)
        for final in frame_files(out_dir, k, stereo=stereo, layout=layout):
            suffix = final.name[len(stem):]                # ".png", "_L.png", "_R.png"
            tmp = out_dir / f"{tmp_stem}{suffix}"
            if not tmp.is_file():
                raise QuakeError(f"Blender wrote no {tmp.name} for frame {k}", out_dir)
            os.replace(tmp, final)
            files.append(str(final))
        if (k - first) % 25 == 0 or k == last:
            say(f"render {preset.name}: frame {k}/{last} ({walls[-1]:.2f} s)")
    scene.frame_set(scene.frame_start)
    wall = time.perf_counter() - t0
    n = last - first + 1
    steady = walls[1:] if len(walls) > 1 else walls     # the first frame pays the engine start-up
    spf = float(np.mean(steady)) if steady else 0.0
    width = preset.eye_width * (2 if stereo and layout == "side_by_side" else 1)
    return {"preset": preset.name, "engine": preset.engine, "frames": n, "range": [first, last],
            "total_frames": total, "fps": preset.fps, "stereo": bool(stereo), "layout": layout,
            "image_size": [width, preset.eye_height], "eye_size": [preset.eye_width, preset.eye_height],
            "samples": preset.samples, "folder": str(out_dir), "files": files, "wall_s": wall,
            "first_frame_s": walls[0] if walls else None, "s_per_frame": spf,
            "frames_per_s": (1.0 / spf) if spf > 0 else None}


# --------------------------------------------------------------------------
# preview video
# --------------------------------------------------------------------------
def _frame_list(frames) -> list[Path]:
    if isinstance(frames, (str, os.PathLike)) and Path(frames).is_dir():
        found = []
        for p in sorted(Path(frames).iterdir()):
            m = _FRAME_RE.match(p.name)
            if m and m.group(2) is None:
                found.append(p)
        return found
    return [Path(p) for p in frames]


def _frame_number(path: Path) -> int | None:
    m = _FRAME_RE.match(path.name)
    return int(m.group(1)) if m else None


def make_preview_video(frames, audio_wav, out_mp4, *, fps: int = PRESETS["preview"].fps,
                       start_time_s: float | None = None, crf: str = "MEDIUM") -> dict:
    """An MP4 (H.264 + AAC 48 kHz stereo) of side-by-side frames with the mixed sound, written atomically.

    ``frames``: a folder (its ``frame_NNNNNN.png`` files), a list of PNG
    paths (consecutive output frames at ``fps``), or a scene, whose whole
    preview is rendered first (into ``frames/preview`` beside the video).  The sound is placed so
    that ``start_time_s`` of it (default: the first frame's time, from its
    number) plays with the first frame; the video is as long as the frames.
    Works in a separate scene, so the experience scene is left untouched.
    """
    if isinstance(frames, bpy.types.Scene):     # render its preview frames first, next to the video
        folder = Path(out_mp4).parent / PRESETS["preview"].folder
        info = render_frames(frames, folder, PRESETS["preview"])
        frames, fps = info["files"], PRESETS["preview"].fps
    paths = _frame_list(frames)
    if not paths:
        raise QuakeError("no frames for the preview video", frames if isinstance(frames, (str, Path)) else None)
    folder = paths[0].parent
    if any(p.parent != folder for p in paths):
        raise QuakeError("preview frames must lie in one folder")
    if start_time_s is None:
        k0 = _frame_number(paths[0])
        start_time_s = (k0 - 1) / fps if k0 else 0.0
    img = bpy.data.images.load(str(paths[0]), check_existing=False)
    width, height = int(img.size[0]), int(img.size[1])
    bpy.data.images.remove(img)
    if width % 2 or height % 2:
        raise QuakeError(f"H.264 needs even frame sizes, got {width}x{height}")
    out_mp4 = Path(out_mp4)
    out_mp4.parent.mkdir(parents=True, exist_ok=True)
    old = bpy.data.scenes.get(VIDEO_SCENE)
    if old is not None:
        bpy.data.scenes.remove(old)
    sc = bpy.data.scenes.new(VIDEO_SCENE)
    t0 = time.perf_counter()
    try:
        se = sc.sequence_editor_create()
        strip = se.strips.new_image("frames", str(paths[0]), channel=1, frame_start=1)
        for p in paths[1:]:
            strip.elements.append(p.name)
        n = len(paths)
        if audio_wav is not None:
            snd = se.strips.new_sound("sound", str(audio_wav), channel=2,
                                      frame_start=1 - int(round(start_time_s * fps)))
            snd.volume = 1.0
        r = sc.render
        r.fps, r.fps_base = int(fps), 1.0
        sc.frame_start, sc.frame_end = 1, n
        r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
        r.use_sequencer = True
        r.use_compositing = False
        r.use_multiview = False
        ims = r.image_settings
        ims.media_type = "VIDEO"
        ims.file_format = "FFMPEG"
        ff = r.ffmpeg
        ff.format = "MPEG4"
        ff.codec = "H264"
        ff.constant_rate_factor = crf
        ff.ffmpeg_preset = "GOOD"
        ff.gopsize = int(fps)
        ff.audio_codec = "AAC" if audio_wav is not None else "NONE"
        ff.audio_channels = "STEREO"
        ff.audio_mixrate = 48000
        ff.audio_bitrate = 192
        r.use_file_extension = False
        tmp = out_mp4.with_name(f".{out_mp4.stem}.{os.getpid()}.tmp.mp4")
        r.filepath = str(tmp)
        bpy.ops.render.render(animation=True, scene=sc.name)
        if not tmp.is_file():
            raise QuakeError("Blender wrote no video", tmp)
        os.replace(tmp, out_mp4)
    finally:
        bpy.data.scenes.remove(sc)
    return {"path": str(out_mp4), "frames": n, "fps": int(fps), "size": [width, height], "duration_s": n / fps,
            "audio": str(audio_wav) if audio_wav is not None else None, "audio_start_s": float(start_time_s),
            "container": "MPEG4", "video_codec": "H264", "audio_codec": "AAC" if audio_wav is not None else None,
            "bytes": out_mp4.stat().st_size, "wall_s": time.perf_counter() - t0}


__all__ = ["RenderPreset", "PRESETS", "RENDER_CHOICES", "LAYOUTS", "get_preset", "parse_frames",
           "output_frame_count", "scene_frame_of", "frame_files", "configure_scene", "render_frames",
           "make_preview_video"]
