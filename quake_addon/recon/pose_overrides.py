"""Scan poses fixed by hand (the add-on's "Fix Scan Pose"): the stages after the alignment re-run on them.

When the automatic alignment (thesis 3.3.2) gets a scan wrong, an artist
moves that scan spot in Blender (in the room frame of the scene model) and
the pose is stored in ``OUT/recon/pose_overrides.json``; the pipeline
applies it after the ``align`` stage, and its content joins the alignment's
cache key, so frame, lights, shell and objects are recomputed with it while
the alignment itself is reused.

The room frame depends on the poses (it is fitted to the merged cloud), so
a room-frame pose is turned into the alignment's frame with the room frame
of the reconstruction it was edited in (``recon/frame.json``): the fixed scan
lands where the artist put it, relative to the others, and the new frame is
fitted to the corrected cloud.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..atomic import write_json_atomic
from ..errors import QuakeError

FILE = "pose_overrides.json"
FORMAT = "quake-pose-overrides"


def _path(scene_folder) -> Path:
    return Path(scene_folder) / "recon" / FILE


def load_pose_overrides(scene_folder) -> dict[str, np.ndarray]:
    """{scan name: 4x4 pose in the alignment's frame}; empty without a file."""
    p = _path(scene_folder)
    if not p.is_file():
        return {}
    try:
        d = json.loads(p.read_text())
        if d.get("format") != FORMAT:
            raise ValueError(f"format is {d.get('format')!r}, not {FORMAT!r}")
        out = {str(k): np.asarray(v, float).reshape(4, 4) for k, v in d["aligned_poses"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise QuakeError(f"bad pose overrides ({exc})", p) from None
    return out


def set_pose_override(scene_folder, scan: str, room_pose: np.ndarray) -> Path:
    """Store scan ``scan``'s pose given in the room frame of the current reconstruction (4x4)."""
    folder = Path(scene_folder)
    frame_file = folder / "recon" / "frame.json"
    if not frame_file.is_file():
        raise QuakeError("no room frame yet (run the reconstruction's frame stage first)", folder)
    F = np.asarray(json.loads(frame_file.read_text())["result"]["room_from_aligned"], float)
    aligned = np.linalg.inv(F) @ np.asarray(room_pose, float).reshape(4, 4)
    p = _path(folder)
    current = json.loads(p.read_text()) if p.is_file() else {"format": FORMAT, "version": 1, "aligned_poses": {}}
    current["aligned_poses"][scan] = aligned.tolist()
    return write_json_atomic(p, current)


def clear_pose_overrides(scene_folder) -> bool:
    p = _path(scene_folder)
    if p.is_file():
        p.unlink()
        return True
    return False


def apply_pose_overrides(names: list[str], poses: np.ndarray, overrides: dict[str, np.ndarray]) -> np.ndarray:
    """The alignment's poses with the fixed ones replaced (unknown scan names are an error)."""
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise QuakeError(f"pose overrides name scans that are not in the reconstruction: {', '.join(unknown)}")
    out = np.array(poses, float, copy=True)
    for name, T in overrides.items():
        out[names.index(name)] = T
    return out


__all__ = ["load_pose_overrides", "set_pose_override", "clear_pose_overrides", "apply_pose_overrides", "FILE"]
