"""Scan sessions written directly with the sensor models (no pty emulators), for preprocessing tests.

:func:`make_session` captures a virtual room (``build_room(preset_spec(preset))``) the way
``quake scan --emulate`` does — the same session format, the same servo quantisation (4096
positions per turn, the head angle recorded is the servo's), the same sensor models — but calls
``UTM30LXModel.scan_many`` and ``WideAngleCamera.capture`` straight away instead of going through
the emulated devices, which is many times faster.  Spot meta holds the true pose (``pose_truth``),
frame meta the true exposure and white-balance gains the camera model chose.

Frames dominate the cost (about 1 s of CPU per 1280 x 1024 frame), so

- ``camera_scale`` < 1 writes a session whose calibration describes a smaller sensor (the same
  lens and mount, K scaled): everything downstream reads the size from ``calibration.json``, so
  it is a consistent, cheaper session for tests of the pipeline's mechanics;
- :func:`cached_session` keeps one full-resolution session per test run — and, through pytest's
  cache folder, across runs as long as the code that generates it is unchanged (the cache key is a
  hash of the generating sources and the arguments).  A full-resolution spot takes ~70 s to make
  on 2 cores (``workers`` > 1 renders in processes, each with its own room — a ray-casting scene
  must not be shared between threads — but the casts already use every core, so it does not pay).
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
POSITIONS_PER_TURN = 4096


def _head_angles_deg(targets_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Servo positions for target head angles and the angles those positions report."""
    pos = np.mod(np.rint(np.asarray(targets_deg) / 360.0 * POSITIONS_PER_TURN), POSITIONS_PER_TURN).astype(int)
    return pos, pos * 360.0 / POSITIONS_PER_TURN


def scaled_calibration(cal, scale: float):
    """The calibration of the same lens on a sensor ``scale`` times the size (K scaled)."""
    import dataclasses

    if scale == 1.0:
        return cal
    cam = cal.camera
    w, h = int(round(cam.width * scale)), int(round(cam.height * scale))
    k = np.array(cam.K, dtype=float)
    k[0, 0] *= w / cam.width
    k[1, 1] *= h / cam.height
    k[0, 2], k[1, 2] = (w - 1) / 2.0, (h - 1) / 2.0
    k.setflags(write=False)
    return dataclasses.replace(cal, camera=dataclasses.replace(cam, width=w, height=h, K=k))


def _room(preset):
    """The virtual room of a preset name or of a room-spec document (dict)."""
    from quake_addon.scanner.world import build_room, parse_room_spec, preset_spec
    if isinstance(preset, dict):
        return build_room(parse_room_spec(preset, "<test room spec>"))
    return build_room(preset_spec(preset))


_WORKER: dict = {}


def _render_worker(args):
    """Render frames in a worker process (one room and camera per process)."""
    from quake_addon.scanner.calibration import calibration_from_dict
    from quake_addon.scanner.sensors.camera_model import CameraModelParams, WideAngleCamera

    preset, cal_doc, seed, spot_name, params, jobs = args
    key = (json.dumps(preset, sort_keys=True), json.dumps(cal_doc, sort_keys=True), seed,
           json.dumps(params, sort_keys=True))
    if _WORKER.get("key") != key:
        room = _room(preset)
        cam = WideAngleCamera(calibration_from_dict(cal_doc), CameraModelParams(**params), seed=seed)
        _WORKER.update(key=key, room=room, cam=cam)
    room, cam = _WORKER["room"], _WORKER["cam"]
    spot = room.spot(spot_name)
    out = []
    for index, angle_deg in jobs:
        f = cam.capture(room, spot, math.radians(angle_deg), index)
        out.append((index, f.image, f.exposure, list(f.wb_gains)))
    return out


def make_session(tmp, preset: str | dict = "tiny", turn_deg: float = 360.0, scanline_step_deg: float = 0.5,
                 frames: bool = True, seed: int = 0, *, frame_step_deg: float = 5.0, spots=None,
                 camera_scale: float = 1.0, camera_params: dict | None = None, workers: int | None = None) -> Path:
    """Write a complete scan session of a virtual room into ``tmp`` (created) and return its path.

    ``preset``: a preset name or a room-spec document (a dict, e.g. a preset's edited copy).
    ``spots``: names of the room's scan spots to capture (default all).  ``frames=False`` writes
    black frames of the calibrated size instead of rendering (a spot is complete only with all its
    frames): for tests that need the LRF data only.  ``camera_params``: :class:`CameraModelParams`
    fields.  ``workers``: processes rendering frames (default 1).
    """
    from quake_addon.scanner.calibration import default_calibration
    from quake_addon.scanner.session import CapturePlan, Scanline, ScanSession
    from quake_addon.scanner.sensors.lrf_model import UTM30LXModel
    from quake_addon.scanner.world import save_room_spec

    tmp = Path(tmp)
    room = _room(preset)
    cal = scaled_calibration(default_calibration(seed=seed), camera_scale)
    label = preset if isinstance(preset, str) else preset.get("name", "room spec")
    source = {"kind": "emulated", "description": f"direct sensor-model session of preset {label}",
              "fingerprint": hashlib.sha256(json.dumps([preset, seed, camera_scale],
                                                       sort_keys=True).encode()).hexdigest()[:16],
              "seed": seed}
    session = ScanSession.create_or_open(tmp, source, cal)
    save_room_spec(room.spec, tmp / "room.json")
    cal = session.calibration()
    lrf = UTM30LXModel(seed=seed)
    plan = CapturePlan(turn_deg=turn_deg, scanline_step_deg=scanline_step_deg, frame_step_deg=frame_step_deg)
    names = [s.name for s in room.scan_spots] if spots is None else list(spots)
    params = dict(camera_params or {})
    # Processes do not pay off: the ray casting already uses every core (72 frames: ~70 s either way).
    n_workers = workers or 1
    for name in names:
        spot = room.spot(name)
        meta = {"pose_truth": {"location": [float(v) for v in spot.location], "yaw": float(spot.yaw),
                               "tilt_roll": float(spot.tilt_roll), "tilt_pitch": float(spot.tilt_pitch)}}
        rec = session.add_spot(name, plan, meta)
        targets = np.arange(plan.n_scanlines) * scanline_step_deg
        pos, head = _head_angles_deg(targets)
        ranges, inten = lrf.scan_many(room, spot, np.radians(head), pos)   # noise keyed by servo position
        for i in range(plan.n_scanlines):
            rec.append_scanline(Scanline(scan_index=i, target_angle_deg=float(targets[i]),
                                         servo_position=int(pos[i]), head_angle_deg=float(head[i]),
                                         head_angle_after_deg=float(head[i]), lrf_timestamp_ms=25 * i,
                                         host_time_s=1.7e9 + 0.05 * i, ranges_mm=ranges[i], intensity=inten[i]))
        f_targets = np.arange(plan.n_frames) * frame_step_deg
        f_pos, f_head = _head_angles_deg(f_targets)
        if frames:
            jobs = [(k, float(f_head[k])) for k in range(plan.n_frames)]
            chunks = [jobs[w::n_workers] for w in range(n_workers)]
            args = [(preset, cal.to_dict(), seed, name, params, c) for c in chunks if c]
            if n_workers > 1 and len(args) > 1:
                with ProcessPoolExecutor(len(args)) as ex:
                    results = [r for part in ex.map(_render_worker, args) for r in part]
            else:
                results = [r for a in args for r in _render_worker(a)]
        else:
            results = [(k, np.zeros((cal.camera.height, cal.camera.width, 3), np.uint8), None, None)
                       for k in range(plan.n_frames)]
        for index, image, exposure, gains in sorted(results, key=lambda r: r[0]):
            rec.write_frame(index, image, {"target_angle_deg": float(f_targets[index]),
                                           "servo_position": int(f_pos[index]),
                                           "head_angle_deg": float(f_head[index]),
                                           "exposure": exposure, "wb_gains": gains,
                                           "timestamp_s": 1.7e9 + 0.5 * index})
        rec.finish({"lrf": "UTM30LXModel", "servo": "quantised 4096", "camera": "WideAngleCamera"})
    return tmp


# ------------------------------------------------------------------------------------ caching
_SOURCES = ["quake_addon/scanner/world", "quake_addon/scanner/sensors", "quake_addon/scanner/calibration.py",
            "quake_addon/scanner/session.py", "tests/session_fixtures.py"]


def _code_hash() -> str:
    h = hashlib.sha256()
    for rel in _SOURCES:
        p = ROOT / rel
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p]
        for f in files:
            h.update(str(f.relative_to(ROOT)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


_MEMO: dict = {}


def cached_session(cache_root, **kwargs) -> Path:
    """A session of ``make_session(**kwargs)``, made once and kept under ``cache_root``.

    The folder name is a hash of the generating code and the arguments, so a change to the world,
    the sensor models, the session format or this module makes a new one (and removes the
    sessions of other code, which can never be used again).
    A lock file serialises concurrent test processes (pytest-xdist); the session is built in a
    temporary folder and renamed into place, so an interrupted build is never mistaken for one.
    Treat the result as read-only: copy it (:func:`copy_session`) before changing anything.
    """
    code = _code_hash()[:8]
    key = f"{code}-" + hashlib.sha256(json.dumps(sorted(kwargs.items()), default=str).encode()).hexdigest()[:12]
    if key in _MEMO and _MEMO[key].exists():
        return _MEMO[key]
    root = Path(cache_root)
    root.mkdir(parents=True, exist_ok=True)
    target = root / f"session-{key}"
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for old in root.glob(".building-*"):   # builds run under the lock: these were killed
            shutil.rmtree(old, ignore_errors=True)
        for old in root.glob("session-*"):     # made by other code: never valid again (~150 MB each)
            if not old.name.startswith(f"session-{code}-"):
                shutil.rmtree(old, ignore_errors=True)
        if not (target / ".complete").exists():
            shutil.rmtree(target, ignore_errors=True)
            work = Path(tempfile.mkdtemp(prefix=".building-", dir=root))
            try:
                make_session(work / "s", **kwargs)
                (work / "s" / ".complete").write_text(json.dumps(kwargs, default=str))
                os.replace(work / "s", target)
            finally:
                shutil.rmtree(work, ignore_errors=True)
    _MEMO[key] = target
    return target


def copy_session(src, dst) -> Path:
    """A private copy of a (cached) session: frames are hard links where possible (their files are
    only ever replaced by rename, never rewritten in place), everything else is copied."""
    src, dst = Path(src), Path(dst)

    def link_or_copy(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)
    shutil.copytree(src, dst, copy_function=link_or_copy, ignore=shutil.ignore_patterns(".complete"))
    # small files a test may edit in place: real copies
    for p in dst.rglob("*.json"):
        data = p.read_bytes()
        p.unlink()
        p.write_bytes(data)
    return dst


def session_cache_root(request) -> Path:
    """pytest's cache folder (kept between runs) or, with the cache disabled, a per-run temp folder.

    The per-run folder is shared by the run's xdist workers (their base temp folders' parent), so
    ``cached_session``'s lock makes each session once per run, not once per worker."""
    cache = getattr(request.config, "cache", None)
    if cache is not None:
        return Path(cache.mkdir("quake_scan_sessions"))
    base = request.getfixturevalue("tmp_path_factory").getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    root = base / "quake_scan_sessions"
    root.mkdir(parents=True, exist_ok=True)
    return root


FULL_TINY = dict(preset="tiny", turn_deg=360.0, scanline_step_deg=0.5, frame_step_deg=5.0, seed=0,
                 spots=["spot_00"])
