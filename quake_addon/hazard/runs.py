"""One run of a fragility sweep, as a worker does it: an independent ``quake build --physics-only``.

bpy is not thread-safe and keeps state between builds, so every run is a
fresh Python process (``python -m quake_addon build ...``) in a folder of its
own on the worker's local disk; the worker unpacks the sweep's
:class:`~.plan.Bundle` there once, runs the build, reads its
``summary.json`` and ``trajectories.npz`` and returns a small JSON-able
result (:func:`run_result`), then deletes the folder.  Nothing but that
result comes back, so workers on other machines need no shared filesystem.
If the worker dies, the build process dies with it (Linux parent-death
signal), so a retried run never races a stray one.

Per dynamic object a result holds the outcome flags of the build (moved /
slid / toppled / fell, see ``recording.object_outcomes``), its largest
move, where it ended (``final_xy``), its footprint at the start and the end
(convex hulls of its collider bounds' corners seen from above) and the area
it swept over the whole run (the convex hull of those corners over every
``SWEEP_FRAME_STEP``-th frame).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import QuakeError
from .plan import Bundle, RunSpec, SweepOptions

#: every how many frames the swept area samples the bodies' corners (60 fps: 30 samples a second)
SWEEP_FRAME_STEP = 2
#: format tag of a run result (the cache files HAZARD/runs/<key>.json)
RESULT_FORMAT = "quake-hazard-run"
RESULT_VERSION = 1


class RunFailed(QuakeError):
    """A build of the sweep ended with an error (its message names the run and the build's last words)."""


def work_root() -> Path:
    """Where a worker unpacks bundles and runs builds: ``$QUAKE_HAZARD_WORKDIR`` or the system temp folder."""
    root = os.environ.get("QUAKE_HAZARD_WORKDIR") or Path(tempfile.gettempdir()) / f"quake-hazard-{os.getuid()}"
    return Path(root)


def _die_with_parent() -> None:        # preexec_fn: the build ends when its worker ends
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except OSError:
        pass


def build_command(spec: RunSpec, bundle: Bundle, options: SweepOptions, folder: Path, out: Path) -> list[str]:
    """The ``quake build`` command line of one run (records and scene inside the unpacked bundle)."""
    records = [str(folder / rel) for rel in bundle.records[spec.record]]
    return [sys.executable, "-m", "quake_addon", "build", str(folder / "scene"), "--quake", *records,
            "--intensity", repr(float(spec.intensity)), "--azimuth", repr(float(spec.azimuth_deg)),
            "--render", "none", "--physics-only", "--json", "--out", str(out), *options.build_flags()]


def _hull(points_xy: np.ndarray) -> list[list[float]]:
    from ..geometry import convex_hull_2d
    return [[round(float(x), 4), round(float(y), 4)] for x, y in convex_hull_2d(points_xy)]


def _corners_xy(positions, quaternions, lo, hi) -> np.ndarray:
    """World x, y of the 8 corners of the box [lo, hi] (centre-of-mass frame) at each pose: (T, 8, 2)."""
    from ..geometry import quat_to_matrix
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    R = np.array([quat_to_matrix(q) for q in quaternions])                    # (T, 3, 3)
    world = np.einsum("tij,cj->tci", R, corners) + positions[:, None, :]
    return world[:, :, :2]


def run_result(spec: RunSpec, summary: dict, trajectories: dict, wall_s: float) -> dict:
    """The compact result of one build (module docstring)."""
    ids = [str(x) for x in trajectories["object_ids"]]
    pos, quat = np.asarray(trajectories["positions"]), np.asarray(trajectories["quaternions"])
    lo, hi = np.asarray(trajectories["bounds_min"]), np.asarray(trajectories["bounds_max"])
    by_id = {o["id"]: o for o in summary["objects"]}
    objects = {}
    for o, oid in enumerate(ids):
        if not bool(trajectories["dynamic"][o]):
            continue
        frames = np.unique(np.r_[np.arange(0, len(pos), SWEEP_FRAME_STEP), len(pos) - 1])
        xy = _corners_xy(pos[frames, o], quat[frames, o], lo[o], hi[o])
        s = by_id[oid]
        objects[oid] = {
            "name": s.get("name"), "mass_kg": s.get("mass_kg"), "height_m": s.get("height_m"),
            "moved": bool(s["moved"]), "slid": bool(s["slid"]), "toppled": bool(s["toppled"]),
            "fell": bool(s["fell"]), "max_displacement_m": float(s["max_displacement_m"]),
            "max_tilt_deg": float(s["max_tilt_deg"]),
            "final_xy": [round(float(v), 4) for v in pos[-1, o, :2]], "final_z": round(float(pos[-1, o, 2]), 4),
            "footprint_start": _hull(xy[0]), "footprint_end": _hull(xy[-1]), "swept": _hull(xy.reshape(-1, 2)),
        }
    q = summary["quake"]
    return {"format": RESULT_FORMAT, "version": RESULT_VERSION, **spec.to_dict(),
            "achieved_intensity": q.get("achieved_intensity"), "achieved_intensity_raw": q.get("achieved_intensity_raw"),
            "achieved_class": q.get("achieved_class"), "floor_intensity": q.get("floor_intensity"),
            "pga_m_s2": q.get("pga_m_s2"), "rest_max_displacement_mm": summary.get("rest_max_displacement_mm"),
            "counts": summary.get("counts"), "objects": objects, "wall_s": round(wall_s, 3)}


def run_one(spec: RunSpec, bundle: Bundle, options: SweepOptions) -> dict:
    """Unpack ``bundle`` (once per host), run the build of ``spec`` in a fresh process, return its result."""
    t0 = time.perf_counter()
    root = work_root()
    folder = bundle.unpack(root / "bundles" / bundle.sha256[:16])
    (root / "runs").mkdir(parents=True, exist_ok=True)
    out = Path(tempfile.mkdtemp(prefix=f"{spec.key}.", dir=root / "runs"))
    try:
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        proc = subprocess.run(build_command(spec, bundle, options, folder, out), capture_output=True, text=True,
                              env=env, preexec_fn=_die_with_parent)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise RunFailed(f"run {spec.record} at intensity {spec.intensity:g} (repeat {spec.repeat}) failed: {last}")
        summary = json.loads((out / "summary.json").read_text())
        with np.load(out / "trajectories.npz") as z:
            traj = {k: z[k] for k in ("object_ids", "positions", "quaternions", "bounds_min", "bounds_max",
                                      "dynamic")}
        return run_result(spec, summary, traj, time.perf_counter() - t0)
    finally:
        shutil.rmtree(out, ignore_errors=True)


__all__ = ["run_one", "run_result", "build_command", "work_root", "RunFailed", "RESULT_FORMAT"]
