"""Preprocessed scan sessions for the reconstruction tests (small, made once per test run).

:func:`recon_clouds` writes a session of a virtual room straight from the sensor models
(:func:`session_fixtures.make_session`: 1° scanlines instead of 0.5°, frames at a quarter of the
sensor's size) and preprocesses it (256-row panoramas): a complete, consistent input for
reconstruction that takes seconds per spot instead of a minute.  The default room is the tiny
preset with a third scan spot, so that alignment has a pose graph (three scans, one loop) to
optimise.  The room's ground truth stays in the session folder (``room.json``) and beside the
clouds (the preprocessing's evaluation outputs), where only evaluation code may look.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from session_fixtures import _code_hash, make_session

TINY3_SPOTS = [{"name": "spot_00", "x": 1.0, "y": 0.8}, {"name": "spot_01", "x": 1.9, "y": 1.2},
               {"name": "spot_02", "x": 0.5, "y": 0.75}]


def tiny3_spec() -> dict:
    """The tiny preset with three scan spots."""
    from quake_addon.scanner.world import preset_document
    doc = preset_document("tiny")
    doc["spots"] = [dict(s) for s in TINY3_SPOTS]
    return doc


def _build(target: Path, room, spots, seed: int) -> None:
    from quake_addon.preprocess.pipeline import preprocess_session
    work = Path(tempfile.mkdtemp(prefix=".building-", dir=target.parent))
    try:
        session = make_session(work / "session", preset=room, turn_deg=360.0, scanline_step_deg=1.0,
                               frame_step_deg=5.0, camera_scale=0.25, spots=spots, seed=seed)
        preprocess_session(session, work / "clouds", panorama_height=256, view_height=128, progress=None)
        (work / ".complete").write_text("ok")
        os.replace(work, target)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def recon_clouds(cache_root, room=None, spots=None, seed: int = 0) -> tuple[Path, Path]:
    """(session folder, preprocessed clouds folder) of ``room`` (default: :func:`tiny3_spec`), made once.

    Keyed by the generating code and the arguments; a lock serialises pytest-xdist workers.  Treat
    both folders as read-only (copy them to change anything).
    """
    room = tiny3_spec() if room is None else room
    key = hashlib.sha256(json.dumps([_code_hash(), room, spots, seed], sort_keys=True,
                                    default=str).encode()).hexdigest()[:16]
    root = Path(cache_root)
    root.mkdir(parents=True, exist_ok=True)
    target = root / f"recon-{key}"
    with open(root / ".recon-lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (target / ".complete").exists():
            shutil.rmtree(target, ignore_errors=True)
            _build(target, room, spots, seed)
    return target / "session", target / "clouds"
