"""Benchmark: one full-resolution emulated scan spot through the real drivers (not a test).

    .venv/bin/python scripts/bench_scan.py [--preset tiny] [--json]

720 scanlines x 1081 steps + 72 camera frames: servo and LRF emulators on ptys, the real
SCIP 2.0 and Dynamixel drivers, the capture controller and the session writer. Target <= 60 s
on 2 cores. Also times the sensor models alone (LRF casts, one camera frame).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from quake_addon.scanner.calibration import default_calibration  # noqa: E402
from quake_addon.scanner.scan_jobs import parse_spots, run_emulated_scan  # noqa: E402
from quake_addon.scanner.sensors.camera_model import WideAngleCamera  # noqa: E402
from quake_addon.scanner.sensors.lrf_model import UTM30LXModel  # noqa: E402
from quake_addon.scanner.world import build_room, preset_spec  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    room = build_room(preset_spec(args.preset))
    spot = room.scan_spots[0]
    figures = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}",
               "preset": args.preset, "triangles": int(len(room.triangles))}
    t = time.perf_counter()
    UTM30LXModel().scan_many(room, spot, np.arange(720) * np.pi / 360, scan_indices=list(range(720)))
    figures["lrf_model_720_scanlines_s"] = time.perf_counter() - t
    cam = WideAngleCamera(default_calibration())
    t = time.perf_counter()
    cam.capture(room, spot, 0.0, 0)
    figures["camera_model_one_frame_s"] = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        name = spot.name
        xy = f"{spot.location[0]},{spot.location[1]}"
        t = time.perf_counter()
        res = run_emulated_scan(args.preset, xy, Path(tmp) / "session")
        figures["full_spot_through_drivers_s"] = time.perf_counter() - t
        figures["spot"] = res["spots"][0]
        figures["spot"]["name_in_preset"] = name
    figures["target_s"] = 60.0
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for k, v in figures.items():
            print(f"{k:32s} {v:.2f}" if isinstance(v, float) else f"{k:32s} {v}")


if __name__ == "__main__":
    main()
