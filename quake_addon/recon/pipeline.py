"""The reconstruction pipeline (thesis 3.3): preprocessed scans -> scene model, stage by stage.

Stages, in order (``until`` stops after one of them):

``align``   (3.3.2, :mod:`.scan_alignment`): every scan's pose in one frame;
``frame``   (3.3.3, :mod:`.room_frame`): the room frame polygon and height, which also fixes the
            scene's coordinates (walls along X/Y, floor z = 0);
``lights``  (3.3.4, :mod:`.ceiling_lights`): point lights under the ceiling;
``shell``   (3.3.7, Appendix A, :mod:`.shell_texture`, :mod:`.floor_inpainting`): the shell's UV
            atlas and texture from the panoramas, the floor under furniture inpainted.

From ``frame`` on the output folder is a valid scene model (``docs/scene_model.md``): the room
frame, its Z range, an extruded shell mesh (textured from ``shell`` on, grey before) and box
colliders per wall, floor and ceiling, the lights, the scan spots with their poses, and provenance
with every stage's parameters and metrics.

Caching: each stage's result is kept in ``OUT/recon/<stage>.json`` with a key (a hash of the
scans' keys, the stage's parameters, the keys of the stages before it and
:data:`RECON_VERSION`); a stage whose key matches is reused, so re-running with changed light
parameters redoes the lights only.  ``force`` redoes everything.

Atomicity: every file is written to a temporary name and renamed; the shell mesh's file name
carries a hash of its content, and ``scene.json`` is written last, so an interrupted run leaves
the previous scene (and the meshes it names) untouched; meshes no scene names any more are
removed after the new ``scene.json`` is in place.  A lock file serialises runs on one folder.

Plots (``OUT/plots/``): see :mod:`.plots` and :func:`.ceiling_lights.plot_lights`.
``OUT/recon/merged_cloud.ply``: the merged cloud (2 cm average) in the room frame, for viewers.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import math
import os
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .. import __version__
from ..atomic import json_safe, remove_stale_temporaries, write_json_atomic
from ..geometry import apply_transform, convex_hull_2d, matrix_to_quat
from ..preprocess.point_cloud import PointCloud, write_ply
from ..scene_model import (Light, Pose, Provenance, Room, ScanSpot, SceneModel, SceneObject, Stage,
                           extruded_shell_mesh, room_box_colliders, save_scene_model, write_mesh)
from . import STAGES, plots
from .ceiling_lights import LightDetection, LightParams, detect_lights, plot_lights
from .inputs import ReconError, ScanInput, load_scan_inputs
from .room_frame import FrameParams, RoomFrame, extract_room_frame, merge_scans
from .scan_alignment import AlignmentParams, AlignmentResult, align_scans
from .object_collider import ObjectParams, make_object_model, write_object
from .pose_overrides import apply_pose_overrides, load_pose_overrides
from .object_seating import (SeatingParams, add_foot, add_support_surface, carve_overlaps, carve_support,
                             seat_on_support, support_top)
from .patch_extraction import PatchParams, scan_patches
from .shell_texture import ShellTextureParams, plot_shell, texture_shell, write_texture_png
from .stability_linking import LinkParams, link_patches

__all__ = ["RECON_VERSION", "STAGES", "ReconParams", "reconstruct", "stderr_progress"]

#: Bump when a stage's output changes for the same inputs: cached stages are then redone.
RECON_VERSION = 4
TOOL = "quake reconstruct"
CACHE = "recon"
PLOTS = "plots"
OBJECTS = "objects"


@dataclasses.dataclass(frozen=True)
class ReconParams:
    """Every parameter of the reconstruction (each stage's own dataclass, and the room's physics).

    ``room_friction`` / ``room_restitution``: the room colliders' material (the scanner cannot
    measure them; the defaults are those of the virtual rooms' floors); ``collider_thickness_m``:
    thickness of the wall, floor and ceiling slabs (thick enough that nothing tunnels through).
    ``merged_sample_m``: the merged cloud's averaging grid (frame extraction, plots, PLY).
    ``second_process``: extract the scans' patches and make the objects' models in two worker
    processes, and detect the lights and texture the shell in a third one while this one links
    the patches (the same result; :class:`_Workers`, :class:`_RoomStagesJob`), from
    ``second_process_min_scans`` scans on (starting a process and handing it the scans eats
    what a room of two scans would gain) and on a machine of two cores or more.
    """

    alignment: AlignmentParams = AlignmentParams()
    frame: FrameParams = FrameParams()
    lights: LightParams = LightParams()
    shell: ShellTextureParams = ShellTextureParams()
    patches: PatchParams = PatchParams()
    linking: LinkParams = LinkParams.for_patches(PatchParams())
    objects: ObjectParams = ObjectParams()
    seating: SeatingParams = SeatingParams()
    room_friction: float = 0.5
    room_restitution: float = 0.1
    collider_thickness_m: float = 0.25
    merged_sample_m: float = 0.02
    second_process: bool = True
    second_process_min_scans: int = 3


def stderr_progress(line: str) -> None:
    """Default progress sink: one line per step on stderr."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(json_safe(parts), sort_keys=True, default=str).encode()).hexdigest()[:24]


class _Cache:
    """``OUT/recon/<stage>.json`` holding ``{"key": ..., "result": ...}``."""

    def __init__(self, root: Path, force: bool):
        self.root, self.force = root, force

    def get(self, stage: str, key: str):
        p = self.root / f"{stage}.json"
        if self.force or not p.exists():
            return None
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return None
        return d.get("result") if d.get("key") == key else None

    def put(self, stage: str, key: str, result: dict) -> None:
        write_json_atomic(self.root / f"{stage}.json", json_safe({"key": key, "stage": stage, "result": result}))


# ------------------------------------------------------------------------------- scene model
def _spot_pose(T: np.ndarray) -> Pose:
    q = matrix_to_quat(T[:3, :3])
    return Pose(location=tuple(float(v) for v in T[:3, 3]), rotation=tuple(float(v) for v in q))


def _stage(name: str, params, metrics: dict, inputs: list[str]) -> Stage:
    flat = {k: v for k, v in metrics.items() if isinstance(v, (bool, int, float, str)) and
            not (isinstance(v, float) and not math.isfinite(v))}
    return Stage(name=name, parameters=json_safe(dataclasses.asdict(params)), metrics=flat, inputs=inputs)


def _untextured_shell(out: Path, frame: RoomFrame) -> dict:
    """The extruded shell with grey vertex colours (until the shell stage textures it)."""
    v, f, uv, part = extruded_shell_mesh(frame.polygon, 0.0, frame.height)
    v = np.round(v, 6)                     # micrometres: the name below hashes them
    digest = hashlib.sha256(np.ascontiguousarray(v).tobytes() + np.ascontiguousarray(f).tobytes()).hexdigest()[:12]
    mesh = f"meshes/room_shell_{digest}.ply"
    write_mesh(out, mesh, v, f, vertex_colors=np.full((len(v), 3), 0.8), uv=uv)
    return {"mesh": mesh, "texture": None, "untextured": True}


def _write_scene(out: Path, scans: Sequence[ScanInput], align: AlignmentResult, frame: RoomFrame,
                 lights: LightDetection | None, shell: dict, objects: dict | None, params: ReconParams,
                 scan_inputs: list[str], stage_metrics: dict) -> Path:
    room = Room(frame=frame.polygon, z_min=0.0, z_max=frame.height, shell_mesh=shell["mesh"],
                shell_texture=shell.get("texture"),
                colliders=room_box_colliders(frame.polygon, 0.0, frame.height, params.collider_thickness_m),
                friction=params.room_friction, restitution=params.room_restitution,
                extras={"reconstruction": {"untextured": bool(shell.get("untextured")),
                                           "face_part": "wall k = 0..n-1, floor n, ceiling n+1"}})
    spots = []
    for k, s in enumerate(scans):
        T = frame.room_from_aligned @ align.poses[k]
        extra = {"ceiling_found": bool(align.ceilings[k]["found"])}
        if s.name in align.suspicious:
            extra["suspicious"] = align.suspicious[s.name]
        spots.append(ScanSpot(id=s.name, pose=_spot_pose(T), extras={"reconstruction": extra}))
    light_list = []
    if lights is not None:
        for li in lights.lights:
            light_list.append(Light(id=li["id"], type="point", position=tuple(li["position"]),
                                    power=float(li["power_w"]), colour=(1.0, 1.0, 1.0), size=float(li["size"]),
                                    extras={"reconstruction": {k: li[k] for k in ("area_m2", "shape", "extent")
                                                               if k in li}}))
    stages = [_stage("alignment", params.alignment, align.metrics(), scan_inputs),
              _stage("room_frame", params.frame, frame.metrics, ["recon/align.json"])]
    if lights is not None:
        stages.append(_stage("ceiling_lights", params.lights, lights.metrics, ["recon/frame.json"]))
    if "shell" in stage_metrics:
        stages.append(_stage("shell_texture", params.shell, stage_metrics["shell"], ["recon/frame.json"]))
    scene_objects = []
    if objects is not None:
        for name, prm in (("patch_extraction", params.patches), ("stability_linking", params.linking),
                          ("object_models", params.objects)):
            stages.append(_stage(name, prm, objects["metrics"].get(name, {}), ["recon/frame.json"]))
        scene_objects = [SceneObject.from_dict(d) for d in objects["objects"]]
    model = SceneModel(room=room, provenance=Provenance.new(TOOL, __version__, stages), lights=light_list,
                       objects=scene_objects, scan_spots=spots,
                       extras={"reconstruction": {
                           "suspicious_edges": [e for e in align.edges if e.get("flags")],
                           "merged_cloud": f"{CACHE}/merged_cloud.ply", "plots": f"{PLOTS}/"}})
    scene = save_scene_model(model, out)
    named = {rel for _, rel in model.files()}
    for folder, pattern in (("meshes", "room_shell_*"), ("textures", "room_shell_*")):   # no scene names them now
        for old in (out / folder).glob(pattern):
            if f"{folder}/{old.name}" not in named:
                old.unlink(missing_ok=True)
    keep = objects["folder"] if objects is not None else None
    for old in (out / OBJECTS).glob("*"):
        if old.is_dir() and f"{OBJECTS}/{old.name}" != keep:
            shutil.rmtree(old, ignore_errors=True)
    return scene


class _Workers:
    """Two spawned worker processes for one reconstruction's independent jobs: d_inv's halves of the
    rotations, the scans' patches, the objects' models (each job's result depends on its inputs
    alone, so it is the same wherever it runs).  Spawned, not forked (the parent's thread pools do not survive a fork),
    each with one thread per pool (:data:`SECOND_PROCESS_THREADS`: two processes share the two
    cores); the processes start with the first jobs and stay for the next ones.  When none can be
    started, or one dies, :meth:`run` leaves the jobs it could not finish to the caller."""

    def __init__(self, say):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        self.say, self.pool = say, None
        try:
            self.pool = ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn"))
        except OSError as e:
            say(f"no worker processes ({e}); their work here")

    def warm(self) -> None:
        """Start the processes now, each importing the reconstruction (while this one reads and
        levels the scans), so that the first jobs do not wait for them."""
        self.run("workers", _preload, [(), ()], lambda k, pid: None)

    def map(self, what: str, fn, jobs: Sequence[tuple]) -> list:
        """``[fn(*job) for job in jobs]``, in the workers; what they do not deliver, here."""
        out: dict = {}
        self.run(what, fn, jobs, out.__setitem__)
        return [out[k] if k in out else fn(*job) for k, job in enumerate(jobs)]

    def run(self, what: str, fn, jobs: Sequence[tuple], done: Callable[[int, object], None],
            meanwhile: Callable[[], None] | None = None) -> None:
        """``fn(*job)`` for every job in the workers, ``done(k, result)`` for each as it comes back
        (in order); ``meanwhile()`` here while they work.  The jobs not delivered when the
        workers fail are left to the caller."""
        from concurrent.futures.process import BrokenProcessPool
        futures: list = []
        if self.pool is not None:
            try:
                with _thread_environment(SECOND_PROCESS_THREADS):  # the processes start on submit
                    futures = [self.pool.submit(fn, *job) for job in jobs]
            except (OSError, BrokenProcessPool) as e:
                self._failed(what, e)
                futures = []
            except BaseException:
                self.abandon()
                raise
        try:
            if meanwhile is not None:
                meanwhile()
        except BaseException:                           # its error is the caller's: stop the workers, pass it on
            self.abandon()
            raise
        try:
            for k, fut in enumerate(futures):
                done(k, fut.result())
        except (OSError, BrokenProcessPool) as e:
            self._failed(what, e)
        except BaseException:                           # a job's error, an interrupt: stop the others now
            self.abandon()
            raise

    def _failed(self, what: str, e: BaseException) -> None:
        self.say(f"{what}: worker processes failed ({type(e).__name__}); the rest here")
        self.close()

    def close(self) -> None:
        self.pool = _close_pool(self.pool)

    def abandon(self) -> None:
        """Stop the workers at once (their work is not wanted)."""
        self.pool = _terminate_pool(self.pool)


def _preload() -> int:
    """A worker's first job: import what its later jobs need (d_inv, patches, object models)."""
    from . import object_collider, patch_extraction, pose_invariant_similarity  # noqa: F401
    return os.getpid()


def _scan_patches_of(scans, poses, frame: RoomFrame, params: ReconParams, say,
                     workers: _Workers | None = None, meanwhile: Callable[[], None] | None = None) -> list[list]:
    """Every scan's patches (3.3.5), in the scans' order: in the ``workers`` when there are (the
    scans handed over without their cached panoramas; ``meanwhile()`` here while they work), else
    here after ``meanwhile()``; what the workers did not deliver is done here (the same result
    either way)."""
    t0 = time.perf_counter()
    found: list = [None] * len(scans)

    def done(k: int, result) -> None:
        found[k] = result
        say(f"patches: {scans[k].name}: {len(result)} ({sum(f is not None for f in found)}/{len(scans)}, "
            f"{time.perf_counter() - t0:.1f} s)")
    if workers is not None:
        workers.run("patches", scan_patches, [(dataclasses.replace(scan), np.asarray(T), frame.polygon, frame.height,
                                               params.patches) for scan, T in zip(scans, poses)], done, meanwhile)
    elif meanwhile is not None:
        meanwhile()
    for k, (scan, T) in enumerate(zip(scans, poses)):
        if found[k] is None:
            done(k, scan_patches(scan, T, frame.polygon, frame.height, params.patches))
    return found


def _model_jobs(objects, params: ReconParams) -> list[tuple]:
    """:func:`make_object_model`'s arguments per object: an object's points are its patches'
    points, one after the other (index ranges per patch)."""
    jobs = []
    for obj in objects:
        bounds = np.cumsum([0] + list(obj.patch_points))
        per_patch = [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        jobs.append((obj.points, obj.normals, obj.colours, per_patch, params.objects))
    return jobs


def _model_cost(obj, params: ObjectParams) -> float:
    """A rough measure of an object's model work: its kernel field's voxels (the grid is capped)
    and its points (the texture's colours)."""
    m = params.mesh
    cells = float(np.prod(np.ptp(obj.points, axis=0) + 2 * (m.cutoff_m + m.voxel_m))) / m.voxel_m ** 3
    return min(cells, float(m.max_grid_cells)) + len(obj.points)


def _object_models(objects, params: ReconParams, say, workers: _Workers | None = None,
                   meanwhile: Callable[[], None] | None = None) -> dict:
    """Thesis 3.3.8 for every object (:func:`make_object_model`), the costliest first so that
    neither worker waits for the other at the end: in the ``workers`` when there are, else here
    in two threads (the fields, marching cubes and decimation mostly run outside the GIL).  Each
    object's model is computed alone, so the result does not depend on where."""
    t0 = time.perf_counter()
    order = sorted(objects, key=lambda o: (-_model_cost(o, params.objects), o.id))
    jobs = _model_jobs(order, params)
    models: dict = {}

    def done(k: int, model) -> None:
        models[order[k].id] = model
        say(f"objects: {order[k].id}: {len(order[k].points):,} points, {model.triangle_count} triangles "
            f"({len(models)}/{len(order)}, {time.perf_counter() - t0:.1f} s)")
    if workers is not None and len(order) > 1:
        workers.run("objects", make_object_model, jobs, done, meanwhile)
    elif meanwhile is not None:
        meanwhile()
    rest = [k for k, obj in enumerate(order) if obj.id not in models]
    with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as pool:
        for k, model in zip(rest, pool.map(lambda k: make_object_model(*jobs[k]), rest)):
            done(k, model)
    return models


def _close_pool(pool) -> None:
    """Shut a process pool down when its work is done (None: nothing to do); returns None."""
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def _terminate_pool(pool) -> None:
    """Stop a process pool's workers at once (their work is not wanted); returns None."""
    if pool is None:
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        proc.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def _workers_for(params: ReconParams, n_scans: int, say):
    """:class:`_Workers` for one reconstruction when ``params.second_process`` holds for these
    scans (else None): closed at the end, stopped at once on an error or an interrupt."""
    workers = _Workers(say) if _use_second_process(params, n_scans) else None
    try:
        yield workers
    except BaseException:
        if workers is not None:
            workers.abandon()
        raise
    if workers is not None:
        workers.close()


def _use_second_process(params: ReconParams, n_scans: int) -> bool:
    return bool(params.second_process and (os.cpu_count() or 1) >= 2 and n_scans >= params.second_process_min_scans)


def _objects_stage(out: Path, key: str, scans, poses, frame: RoomFrame, params: ReconParams, say,
                   background: np.ndarray, after_patches: Callable[[], None] | None = None,
                   workers: _Workers | None = None, meanwhile: Callable[[], None] | None = None) -> dict:
    """Thesis 3.3.5 (patches per scan), 3.3.6 (stable clusters of all scans' patches), 3.3.8 (mesh,
    texture, collider, mass per object), written into ``OBJECTS/<key>/`` (a new folder per result,
    so the scene in place keeps its files until the new scene.json replaces it).  ``after_patches``
    is called once the patches are made (the lights and shell start beside the rest); ``workers``
    make the patches and the models when given, ``meanwhile()`` runs here while they make the
    patches (the plots of the stages before)."""
    t0 = time.perf_counter()
    patches = [p for found in _scan_patches_of(scans, poses, frame, params, say, workers, meanwhile) for p in found]
    t_patches = time.perf_counter() - t0
    if after_patches is not None:
        after_patches()
    t1 = time.perf_counter()
    link = link_patches(patches, frame.polygon, frame.height, params.linking, progress=say)
    t_link = time.perf_counter() - t1
    t2 = time.perf_counter()
    models = _object_models(link.objects, params, say, workers,
                            meanwhile=lambda: plots.plot_objects(link.objects, background, out / PLOTS / "objects.png"))
    folder = f"{OBJECTS}/{key[:12]}"
    staging = out / folder
    shutil.rmtree(staging, ignore_errors=True)
    seating = {}
    # lowest first: a box is then seated on a desk that already stands on the floor, at the height
    # of the desk's own collider top under the box, and the desk gets a surface there
    for obj in sorted(link.objects, key=lambda o: o.support_height):
        height = 0.0
        if obj.support != "floor" and obj.support in models:
            footprint = convex_hull_2d(obj.points[:, :2])
            top = support_top(models[obj.support], footprint, float(obj.points[:, 2].min()),
                              below_m=params.seating.max_gap_m)
            height = obj.support_height if top is None else top
            add_support_surface(models[obj.support], footprint, height, params.seating)
        seating[obj.id] = seat_on_support(models[obj.id], height, params.seating)
        add_foot(models[obj.id], height, params.seating)
        if obj.support != "floor" and obj.support in models:
            seating[obj.id]["carved_parts"] = carve_support(models[obj.support], models[obj.id], height,
                                                            params.seating)
    related = {frozenset((o.id, o.support)) for o in link.objects if o.support != "floor"}
    for oid, n in carve_overlaps(models, related, params.seating).items():
        seating[oid]["carved_for_neighbours"] = n
    written = []
    for k, obj in enumerate(link.objects):
        model = models[obj.id]
        so = write_object(staging, obj.id, model, name=f"object {k + 1}",
                          source_patches=[f"{scan}:{index}" for scan, index in obj.patches])
        so.mesh, so.texture = f"{folder}/{so.mesh}", (f"{folder}/{so.texture}" if so.texture else None)
        so.extras.setdefault("reconstruction", {}).update(support=obj.support, seating=seating[obj.id])
        written.append(so.to_dict())
    t_models = time.perf_counter() - t2
    metrics = {"patch_extraction": {"patches": len(patches), "scans": len(scans), "seconds": round(t_patches, 3)},
               "stability_linking": dict(link.metrics, seconds=round(t_link, 3)),
               "object_models": {"objects": len(written), "seconds": round(t_models, 3)}}
    return {"folder": folder, "objects": written, "metrics": metrics,
            "dropped_patches": [f"{s}:{i}" for s, i in link.dropped]}


def _room_stages(scans, poses, polygon, height: float, lights: LightParams | None,
                 shell: ShellTextureParams | None, progress, out: Path, shell_name: str | None) -> dict:
    """The stages that need only the aligned scans and the frame: the ceiling lights (3.3.4) when
    ``lights``, the shell texture (3.3.7) when ``shell``; ``{stage: (result, seconds)}``.  Their
    files are written here too (the plots, the shell's mesh ``meshes/<shell_name>.ply`` and
    texture ``textures/<shell_name>.png``), each atomically."""
    polygon = np.asarray(polygon, dtype=np.float64)
    done = {}
    if lights is not None:
        t0 = time.perf_counter()
        found = detect_lights(scans, poses, polygon, height, lights, progress=progress)
        done["lights"] = (found, time.perf_counter() - t0)
        plot_lights(found, polygon, out / PLOTS / "lights.png")
    if shell is not None:
        t0 = time.perf_counter()
        st = texture_shell(scans, poses, polygon, height, shell, progress=progress)
        done["shell"] = (st, time.perf_counter() - t0)
        write_mesh(out, f"meshes/{shell_name}.ply", np.round(st.vertices, 6), st.faces, uv=st.uv)
        write_texture_png(st, out / "textures" / f"{shell_name}.png")
        plot_shell(st, out / PLOTS / "shell.png")
    return done


def _room_stages_in_process(inputs, poses, polygon, height: float, lights, shell, out: Path,
                            shell_name: str | None, loud: bool) -> dict:
    """:func:`_room_stages` in a process of its own: the scans read again from ``inputs``."""
    return _room_stages(load_scan_inputs(inputs), poses, polygon, height, lights, shell,
                        stderr_progress if loud else None, out, shell_name)


#: thread pools of the second process (OpenBLAS, OpenMP): it shares the machine with this process,
#: whose own pools use every core; spinning pools of two processes on the same cores waste time
SECOND_PROCESS_THREADS = 1
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _thread_environment(threads: int | None):
    """Within the block, the thread-count variables a spawned process reads at its start are
    ``threads`` (unless ``None``); afterwards they are as before."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES} if threads is not None else {}
    os.environ.update({k: str(threads) for k in saved})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _RoomStagesJob:
    """The lights and the shell (:func:`_room_stages`), in a second process while this one makes
    the objects when ``beside`` (``ReconParams.second_process``): given the alignment and the
    frame they do not depend on the objects, each is mostly one core's work, and the result is
    the one a serial run gives (the same code on the same inputs).  Spawned, not forked (the
    parent's thread pools do not survive a fork); when no process can be started, or it dies,
    the same work runs here, serially."""

    def __init__(self, inputs, scans, poses, frame: RoomFrame, lights: LightParams | None,
                 shell: ShellTextureParams | None, say, loud: bool, beside: bool, out: Path, shell_name: str | None):
        self.beside, self._done, self._pool, self._future = beside, None, None, None
        self._args = ([np.asarray(T) for T in poses], np.asarray(frame.polygon), float(frame.height), lights, shell)
        self._outputs = (Path(out), shell_name)
        self._scans, self._say = scans, say
        if beside:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor
            try:
                self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
                with _thread_environment(SECOND_PROCESS_THREADS):      # the process starts on submit
                    self._future = self._pool.submit(_room_stages_in_process, inputs, *self._args, *self._outputs,
                                                     loud)
                say(f"{' and '.join(n for n, p in (('lights', lights), ('shell', shell)) if p is not None)}: "
                    "in a second process while the objects are made")
            except OSError as e:                        # no process to be had: do it here
                say(f"no second process ({e}); lights and shell here")
                self._shutdown()
                self.beside = False
            except BaseException:                       # interrupted while starting it: leave nothing running
                self.abandon()
                raise
        if self._future is None:
            self._here()

    def _here(self) -> None:
        self._done = _room_stages(self._scans, *self._args, self._say, *self._outputs)

    def _shutdown(self) -> None:
        self._pool = _close_pool(self._pool)

    def abandon(self) -> None:
        """Stop the second process now (this process failed; its work is not wanted)."""
        self._pool = _terminate_pool(self._pool)
        self._future = None

    def result(self) -> dict:
        """``{stage: (result, its own seconds)}`` for the stages asked for."""
        if self._future is not None:
            from concurrent.futures.process import BrokenProcessPool
            try:
                self._done = self._future.result()
            except BrokenProcessPool:
                # the second process could not start (a __main__ it cannot import again, such as a
                # script read from stdin) or died: the same work here
                self._say("lights and shell: the second process failed; doing them here")
                self.beside = False
                self._here()
            finally:
                self._future = None
                self._shutdown()
        return self._done


def _objects(out: Path, frame: RoomFrame, params: ReconParams, align: AlignmentResult, scans, cache,
             summary: dict, say, shown, k_frame: str, k_align: str,
             after_patches: Callable[[], None] | None = None, workers: _Workers | None = None,
             meanwhile: Callable[[], None] | None = None) -> dict:
    """The objects stage (3.3.5-3.3.8), reused when its key matches; ``after_patches`` is called
    once the patches are made, or at once when the stage is reused."""
    t0 = time.perf_counter()
    k_obj = _key("objects", RECON_VERSION, dataclasses.asdict(params.patches), dataclasses.asdict(params.linking),
                 dataclasses.asdict(params.objects), dataclasses.asdict(params.seating), k_frame, k_align)
    cached = cache.get("objects", k_obj)
    if cached is not None and (out / cached["folder"]).is_dir():
        objects = cached
        say(f"objects: unchanged, reusing {out / cached['folder']}")
        if meanwhile is not None:
            meanwhile()
        if after_patches is not None:
            after_patches()
    else:
        cached = None
        objects = _objects_stage(out, k_obj, scans, [frame.room_from_aligned @ W for W in align.poses],
                                 frame, params, say, shown, after_patches, workers, meanwhile)
        cache.put("objects", k_obj, objects)
    summary["stages"]["objects"] = {"reused": cached is not None, "seconds": round(time.perf_counter() - t0, 3),
                                    "metrics": {"objects": len(objects["objects"]),
                                                **{f"{k}_s": v.get("seconds") for k, v in
                                                   objects["metrics"].items()}}}
    return objects


# ---------------------------------------------------------------------------------- the stages
def _refuse_while_a_worker_starts() -> None:
    """A spawned worker imports the main script again; a script that calls :func:`reconstruct`
    outside ``if __name__ == "__main__":`` would have the worker start a second reconstruction of
    the same folder, which waits for the folder's lock that its parent holds while the parent waits
    for the worker: a hang.  Refused at once instead (the parent then does the workers' jobs)."""
    import multiprocessing
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise ReconError("reconstruct() was called while a worker process imported the main script: "
                         "call it under `if __name__ == \"__main__\":` (the worker processes import the "
                         "script again); this run's work is done without them")


def reconstruct(inputs, out_dir, *, until: str | None = None, params: ReconParams = ReconParams(),
                force: bool = False, progress: Callable[[str], None] | None = stderr_progress) -> dict:
    """Run the stages up to ``until`` on the scans named by ``inputs`` into ``out_dir`` (module docstring).

    ``inputs``: a preprocessing output folder, spot folders or point-cloud files
    (:func:`~.inputs.load_scan_inputs`).  Returns a summary (also written to
    ``OUT/recon/summary.json``): per stage whether it was reused, its seconds and metrics; the
    scene path when one was written.
    """
    _refuse_while_a_worker_starts()
    until = STAGES[-1] if until is None else until
    if until not in STAGES:
        raise ReconError(f"--until must be one of {', '.join(STAGES)}, got {until!r}")
    say = progress or (lambda _line: None)
    t_all = time.perf_counter()
    out = Path(out_dir)
    scans = load_scan_inputs(inputs)
    out.mkdir(parents=True, exist_ok=True)
    (out / CACHE).mkdir(exist_ok=True)
    (out / PLOTS).mkdir(exist_ok=True)
    summary: dict = {"out": str(out), "scans": [s.name for s in scans], "stages": {}}
    scan_inputs = [f"{s.name}: {s.source} (key {s.key})" for s in scans]
    input_key = _key([(s.name, s.key) for s in scans])
    with open(out / ".lock", "w") as lock, _workers_for(params, len(scans), say) as workers:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for d in (out, out / CACHE, out / PLOTS, out / "meshes", out / "textures", out / OBJECTS):
            remove_stale_temporaries(d)
        cache = _Cache(out / CACHE, force)

        # -- align
        t0 = time.perf_counter()
        k_align = _key("align", RECON_VERSION, dataclasses.asdict(params.alignment), input_key)
        cached = cache.get("align", k_align)
        if cached is not None:
            align = AlignmentResult.from_dict(cached)
            say(f"align: inputs unchanged, reusing {out / CACHE / 'align.json'}")
        else:
            if len(scans) < 2:
                say("align: one scan only: nothing to align")
            if workers is not None:
                workers.warm()
            align = align_scans(scans, params.alignment, progress=say,
                                workers=None if workers is None else lambda fn, jobs: workers.map("d_inv", fn, jobs))
            cache.put("align", k_align, align.to_dict())
        summary["stages"]["align"] = {"reused": cached is not None, "seconds": round(time.perf_counter() - t0, 3),
                                      "metrics": align.metrics(), "suspicious": align.suspicious}
        overrides = load_pose_overrides(out)
        if overrides:     # poses fixed by hand: the later stages see them (and their key)
            align = dataclasses.replace(align, poses=apply_pose_overrides(align.names, align.poses, overrides))
            k_align = _key(k_align, {k: v.round(9).tolist() for k, v in sorted(overrides.items())})
            summary["stages"]["align"]["fixed_by_hand"] = sorted(overrides)
            say(f"align: pose(s) fixed by hand: {', '.join(sorted(overrides))} ({out / CACHE / 'pose_overrides.json'})")

        t0 = time.perf_counter()
        merged, colours, scan_index = merge_scans(scans, align.poses, params.merged_sample_m)
        say(f"merge: {len(merged):,} points after a {100 * params.merged_sample_m:.0f} cm average "
            f"({time.perf_counter() - t0:.1f} s)")

        frame = None
        if STAGES.index(until) >= STAGES.index("frame"):
            t0 = time.perf_counter()
            k_frame = _key("frame", RECON_VERSION, dataclasses.asdict(params.frame), params.merged_sample_m, k_align)
            cached = cache.get("frame", k_frame)
            if cached is not None:
                frame = RoomFrame.from_dict(cached)
                say(f"frame: unchanged, reusing {out / CACHE / 'frame.json'}")
            else:
                frame = extract_room_frame(merged, params.frame, progress=say)
                cache.put("frame", k_frame, frame.to_dict())
            summary["stages"]["frame"] = {"reused": cached is not None,
                                          "seconds": round(time.perf_counter() - t0, 3), "metrics": frame.metrics}

        F = frame.room_from_aligned if frame is not None else np.eye(4)
        shown = apply_transform(F, merged)

        def draw_and_write_the_cloud():
            plots.plot_similarity(align, out / PLOTS / "similarity.png")
            if frame is not None:
                plots.plot_room_frame(frame, out / PLOTS / "room_frame.png")
            plots.plot_pose_tree(align, merged, out / PLOTS / "pose_tree.png", F,
                                 frame.polygon if frame is not None else None)
            plots.plot_merged_cloud(shown, colours, scan_index, out / PLOTS / "merged_cloud.png", align.names)
            write_ply(PointCloud(shown, colours), out / CACHE / "merged_cloud.ply",
                      comment=f"quake reconstruct: merged cloud, {'room' if frame is not None else 'alignment'} frame")

        # lights and shell need only the alignment and the frame: in a second process beside linking
        # and the models when the objects are made there, else here before them
        lights = shell = room_job = light_params = shell_params = k_lights = k_shell = shell_name = None
        if frame is not None and STAGES.index(until) >= STAGES.index("lights"):
            k_lights = _key("lights", RECON_VERSION, dataclasses.asdict(params.lights), k_frame, k_align)
            cached = cache.get("lights", k_lights)
            if cached is not None:
                lights = LightDetection.from_dict(cached)
                say(f"lights: unchanged, reusing {out / CACHE / 'lights.json'}")
                summary["stages"]["lights"] = {"reused": True, "seconds": 0.0, "metrics": lights.metrics}
            else:
                light_params = params.lights
        if frame is not None and STAGES.index(until) >= STAGES.index("shell"):
            k_shell = _key("shell", RECON_VERSION, dataclasses.asdict(params.shell), k_frame, k_align)
            shell_name = f"room_shell_{k_shell[:12]}"          # its mesh's and texture's file names
            cached = cache.get("shell", k_shell)
            if cached is not None and all((out / cached[k]).exists() for k in ("mesh", "texture")):
                shell = cached
                say(f"shell: unchanged, reusing {out / cached['texture']}")
                summary["stages"]["shell"] = {"reused": True, "seconds": 0.0, "metrics": shell["metrics"]}
            else:
                shell_params = params.shell
        with_objects = frame is not None and STAGES.index(until) >= STAGES.index("objects")
        beside = _use_second_process(params, len(scans)) and with_objects
        if not with_objects:                    # else while the workers make the patches
            draw_and_write_the_cloud()

        def start_room_job():
            nonlocal room_job
            if light_params is not None or shell_params is not None:
                room_job = _RoomStagesJob(inputs, scans, [frame.room_from_aligned @ W for W in align.poses], frame,
                                          light_params, shell_params, say, progress is not None, beside, out,
                                          shell_name)

        stage_metrics: dict = {}
        objects = None
        try:
            if not beside:                      # here and now, before the objects (not timed with them)
                start_room_job()
            if with_objects:
                # the patches first, on both cores; then the lights and shell beside linking and models
                objects = _objects(out, frame, params, align, scans, cache, summary, say, shown, k_frame, k_align,
                                   after_patches=start_room_job if beside else None, workers=workers,
                                   meanwhile=draw_and_write_the_cloud)
        except BaseException:
            if room_job is not None:            # an error here: the lights and shell are not wanted
                room_job.abandon()
            raise
        if room_job is not None:
            done = room_job.result()
            where = {"in_second_process": room_job.beside}
            if "lights" in done:
                lights, seconds = done["lights"]
                cache.put("lights", k_lights, lights.to_dict())
                summary["stages"]["lights"] = {"reused": False, **where, "seconds": round(seconds, 3),
                                               "metrics": lights.metrics}
            if "shell" in done:
                st, seconds = done["shell"]
                shell = {"mesh": f"meshes/{shell_name}.ply", "texture": f"textures/{shell_name}.png",
                         "metrics": st.metrics}
                cache.put("shell", k_shell, shell)
                summary["stages"]["shell"] = {"reused": False, **where, "seconds": round(seconds, 3),
                                              "metrics": shell["metrics"]}
        if shell is not None:
            stage_metrics["shell"] = shell["metrics"]
        summary["stages"] = {k: summary["stages"][k] for k in STAGES if k in summary["stages"]}
        if frame is not None:
            scene = _write_scene(out, scans, align, frame, lights, shell or _untextured_shell(out, frame), objects,
                                 params, scan_inputs, stage_metrics)
            summary["scene"] = str(scene)
            say(f"scene: {scene} ({len(frame.polygon)}-vertex frame, "
                f"{0 if lights is None else len(lights.lights)} lights, {len(scans)} scan spots)")
        summary["plots"] = sorted(str(p) for p in (out / PLOTS).glob("*.png"))
        summary["seconds"] = round(time.perf_counter() - t_all, 3)
        write_json_atomic(out / CACHE / "summary.json", json_safe(summary))
    return summary
