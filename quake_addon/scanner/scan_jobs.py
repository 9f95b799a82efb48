"""The scanning stages behind ``quake world`` and ``quake scan`` (emulated or real device).

``world``: room spec or preset -> ``DIR/room.json`` + ``DIR/scene/`` (the ground-truth scene model).
``scan --emulate``: the emulated scanner (``emulated_rig``) captures every spot through the real
drivers into a scan session; ``scan --lrf/--servo/--camera``: the same capture on hardware.
A session interrupted by any failure resumes when the same command runs again.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

from ..errors import UsageError
from .capture import ProgressBar, capture_spot
from .session import CapturePlan, ScanSession

PLAN = CapturePlan()


def resolve_room_spec(arg: str):
    """A preset name (office, storage, bedroom, dining, tiny) or a room-spec file."""
    from .world import load_room_spec, preset_names, preset_spec
    if arg in preset_names():
        return preset_spec(arg)
    path = Path(arg)
    if not path.exists():
        raise UsageError(f"{arg}: neither a preset ({', '.join(preset_names())}) nor an existing room-spec file")
    return load_room_spec(path)


def run_world(spec_arg: str, out: Path) -> dict:
    from .world import build_room, save_room_spec
    spec = resolve_room_spec(spec_arg)
    room = build_room(spec)
    out.mkdir(parents=True, exist_ok=True)
    save_room_spec(spec, out / "room.json")
    scene_json = room.write_scene_model(out / "scene")
    return {"room_spec": str(out / "room.json"), "scene": str(scene_json.parent if scene_json.is_file() else scene_json),
            "objects": len(room.objects), "lights": len(room.lights), "scan_spots": len(room.scan_spots),
            "triangles": int(len(room.triangles))}


def world_scene(spec_arg: str, out: Path) -> Path:
    """The ground-truth scene-model folder of a preset or room spec under ``out`` (made once, then reused)."""
    out = Path(out)
    if not (out / "scene" / "scene.json").is_file():
        run_world(spec_arg, out)
    return out / "scene"


def parse_spots(arg: str | None, room):
    """'auto', 'x,y;x,y;...' (metres, at the spec's scanner height) or None (the spec's own spots)."""
    from .world import auto_spots
    from .world.generator import ScanSpot
    if arg is None:
        return list(room.scan_spots)
    if arg == "auto":
        spots, _coverage = auto_spots(room)
        return list(spots)
    template = room.scan_spots[0] if room.scan_spots else None
    height = float(template.location[2]) if template is not None else 1.0
    spots = []
    for k, part in enumerate(p for p in arg.split(";") if p.strip()):
        try:
            x, y = (float(v) for v in part.split(","))
        except ValueError:
            raise UsageError(f"--spots: {part!r} is not 'x,y' (metres); use 'auto' or 'x,y;x,y;...'") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise UsageError(f"--spots: {part!r} is not finite")
        spots.append(ScanSpot(name=f"s{k + 1:02d}", location=(x, y, height), yaw=0.0,
                              tilt_roll=template.tilt_roll if template else 0.0,
                              tilt_pitch=template.tilt_pitch if template else 0.0))
    if not spots:
        raise UsageError("--spots: no spot given")
    for spot in spots:
        _check_spot_in_room(spot, room)
    return spots


SPOT_WALL_CLEARANCE_M = 0.05    # the tripod's half width: a head closer than this stands in the wall


def _check_spot_in_room(spot, room) -> None:
    """A spot given by hand must stand on the room's floor, off the walls and out of the furniture."""
    import numpy as np
    from ..geometry import distance_to_edges, points_in_polygon
    from .world.generator import _xy_hull
    xy = np.array([spot.location[:2]], dtype=float)
    where = f"--spots: {spot.location[0]:g},{spot.location[1]:g}"
    poly = room.spec.polygon
    if not points_in_polygon(xy, poly)[0]:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        raise UsageError(f"{where} is outside the room's floor plan (x {lo[0]:g}..{hi[0]:g}, "
                         f"y {lo[1]:g}..{hi[1]:g} m)")
    if distance_to_edges(xy, poly)[0] < SPOT_WALL_CLEARANCE_M:
        raise UsageError(f"{where} is closer than {SPOT_WALL_CLEARANCE_M * 100:g} cm to a wall")
    z = float(spot.location[2])
    for obj in room.objects:
        pts = np.vstack(obj.world_collider_points())
        if pts[:, 2].min() <= z <= pts[:, 2].max() and points_in_polygon(xy, _xy_hull(pts))[0]:
            raise UsageError(f"{where} puts the scanner head inside {obj.name} at {z:g} m height")


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_emulated_scan(spec_arg: str, spots_arg: str | None, out: Path, *, seed: int = 0, servo_protocol: int = 1,
                      lrf_faults=None, servo_faults=None, plan: CapturePlan = PLAN, log=None) -> dict:
    from .calibration import default_calibration
    from .devices.dynamixel_servo import DynamixelServo
    from .devices.hokuyo_scip import HokuyoLRF
    from .emulated_rig import EmulatedScanner
    from .world import build_room, save_room_spec

    spec = resolve_room_spec(spec_arg)
    room = build_room(spec)
    spots = parse_spots(spots_arg, room)
    spec_dict = spec.to_dict()
    source = {"kind": "emulated", "description": f"emulated scanner in room {spec_arg}",
              "fingerprint": _fingerprint({"spec": spec_dict, "seed": seed}), "seed": seed}
    session = ScanSession.create_or_open(out, source, default_calibration(seed=seed))
    if not (out / "room.json").exists():
        save_room_spec(spec, out / "room.json")
    if not (out / "truth" / "scene.json").exists():
        room.write_scene_model(out / "truth")
    calibration = session.calibration()
    results = []
    for spot in spots:
        meta = {"pose_truth": {"location": [float(v) for v in spot.location], "yaw": float(spot.yaw),
                               "tilt_roll": float(spot.tilt_roll), "tilt_pitch": float(spot.tilt_pitch)}}
        rec = session.add_spot(spot.name, plan, meta)
        if rec.complete:
            results.append({"name": spot.name, "status": "complete", "skipped": True})
            continue
        with EmulatedScanner(room, spot, calibration, seed=seed, servo_protocol=servo_protocol,
                             lrf_faults=lrf_faults, servo_faults=servo_faults) as rig:
            with HokuyoLRF(rig.lrf_port) as lrf, DynamixelServo(rig.servo_port, protocol=servo_protocol) as servo:
                servo.ping()               # (entering HokuyoLRF already ran the SCIP connect sequence)
                try:
                    res = capture_spot(rec, lrf, servo, rig.camera, zero_position=rig.zero_position,
                                       progress=ProgressBar(f"spot {spot.name}"))
                finally:
                    rec.close()
        results.append({"name": spot.name, "status": "complete", "skipped": False, "seconds": res.seconds,
                        "resumed_from": res.resumed_from, "max_angle_error_deg": res.max_angle_error_deg,
                        "recaptured": res.recaptured})
    return summarise_session(out, results)


def run_device_scan(out: Path, spot_name: str, lrf_port: str, servo_port: str, camera_dev: str | None, *,
                    servo_protocol: int = 1, servo_id: int = 1, servo_baud: int = 1_000_000,
                    lrf_baud: int = 115200, plan: CapturePlan = PLAN) -> dict:
    from .calibration import default_calibration
    from .devices.camera import OpenCVCamera
    from .devices.dynamixel_servo import DynamixelServo
    from .devices.hokuyo_scip import HokuyoLRF

    with HokuyoLRF(lrf_port, baudrate=lrf_baud) as lrf, \
            DynamixelServo(servo_port, dxl_id=servo_id, protocol=servo_protocol, baudrate=servo_baud) as servo:
        model = servo.ping()               # (entering HokuyoLRF already ran the SCIP connect sequence)
        source = {"kind": "device", "description": f"scanner LRF {lrf.version.get('SERI', '?')}",
                  "fingerprint": _fingerprint({"lrf": lrf.version.get("SERI"), "servo_model": model})}
        session = ScanSession.create_or_open(out, source, default_calibration())
        calibration = session.calibration()
        rec = session.add_spot(spot_name, plan, {"devices": {"lrf": lrf.version, "servo_model": model}})
        camera = None
        if camera_dev is not None:
            camera = OpenCVCamera(int(camera_dev) if camera_dev.isdigit() else camera_dev)
            camera.open()
        result = {"name": spot_name, "status": "complete", "skipped": rec.complete}
        try:
            if not rec.complete:
                res = capture_spot(rec, lrf, servo, camera, zero_position=calibration.servo.zero_position,
                                   progress=ProgressBar(f"spot {spot_name}"))
                result.update(seconds=res.seconds, resumed_from=res.resumed_from,
                              max_angle_error_deg=res.max_angle_error_deg, recaptured=res.recaptured)
        finally:
            rec.close()
            if camera is not None:
                camera.close()
    return summarise_session(out, [result])


def summarise_session(out: Path, results: list[dict]) -> dict:
    from .session import load_spot
    session = ScanSession.open(out)
    spots = []
    for name in session.info["spots"]:
        status = session.spot_status(name)
        entry = {"name": name, "status": status}
        if status == "complete":
            s = load_spot(out, name)
            entry.update(scanlines=int(s.ranges_mm.shape[0]), steps_per_scanline=int(s.ranges_mm.shape[1]),
                         camera_frames=len(s.frames))
        spots.append(entry)
    return {"session": str(out), "spots": spots, "this_run": results}
