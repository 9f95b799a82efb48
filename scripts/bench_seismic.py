"""Benchmark of the earthquake input chain (figures for the README; not a test).

    .venv/bin/python scripts/bench_seismic.py [--repeat 7] [--json]

- intensity of a 300 s, 3-component, 100 Hz record (JMA's Yonago record is exactly that); target <= 50 ms
- motion (120 s window, 120 Hz) + rumble (48 kHz WAV samples) for 120 s; target <= 1 s
- record reading, for reference
Reports the median and the best of --repeat runs (wall clock, this machine).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from quake_addon.audio.ground_rumble import rumble_from_record  # noqa: E402
from quake_addon.seismic.jma_intensity import compute_intensity  # noqa: E402
from quake_addon.seismic.motion import MotionParameters, make_motion  # noqa: E402
from quake_addon.seismic.readers import load_record  # noqa: E402

RECORD = ROOT / "samples" / "quakes" / "AA06EA01.csv"


def timed(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return {"median_ms": 1000 * statistics.median(times), "best_ms": 1000 * min(times), "runs": repeat}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rec = load_record([RECORD])
    assert abs(rec.duration - 300.0) < 1e-9 and rec.rate == 100.0
    params = MotionParameters(intensity="6-", window_s=120, rate_hz=120)

    def chain():
        make_motion(rec, params)
        rumble_from_record(rec, params)

    chain()  # warm caches and imports
    figures = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "read_jma_csv_300s": timed(lambda: load_record([RECORD]), args.repeat),
        "intensity_300s_100hz": timed(lambda: compute_intensity(rec), args.repeat),
        "motion_120s_120hz": timed(lambda: make_motion(rec, params), args.repeat),
        "rumble_120s_48khz": timed(lambda: rumble_from_record(rec, params), args.repeat),
        "motion_plus_rumble_120s": timed(chain, args.repeat),
        "targets_ms": {"intensity_300s_100hz": 50, "motion_plus_rumble_120s": 1000},
    }
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        print(figures["machine"])
        for k, v in figures.items():
            if isinstance(v, dict) and "median_ms" in v:
                target = figures["targets_ms"].get(k)
                tail = f"  (target <= {target} ms: {'met' if v['median_ms'] <= target else 'MISSED'})" if target else ""
                print(f"{k:28s} median {v['median_ms']:8.1f} ms  best {v['best_ms']:8.1f} ms{tail}")


if __name__ == "__main__":
    main()
