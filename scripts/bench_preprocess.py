"""Benchmark of scan preprocessing on one full-resolution spot (figures for docs/preprocessing.md; not a test).

    .venv/bin/python scripts/bench_preprocess.py [--session DIR] [--spot NAME] [--repeat 2] [--json]

One spot of the tiny virtual room as the scanner captures it (720 scanlines x 1081 steps, 72 frames
of 1280 x 1024, thesis 3.2.1), written straight with the sensor models (``tests/session_fixtures``;
cached under ``--cache``, default ``~/.cache/quake_bench``) unless ``--session`` names one.

- time of the pipeline's core (load, trilateral filter, Eq. 3.4 normals, panorama stitching with
  the depth-aware warp, colouring + PLY, writing all artifacts); target <= 20 s on 2 cores;
  median and best of ``--repeat`` forced runs;
- the ground-truth figures of the last run: seam visibility before/after AE/AWB compensation,
  panorama colour error before/after, parallax misregistration with and without the depth-aware
  warp, planar normal errors raw/filtered (and with the thesis' fixed intensity σ = 100), range
  errors, edge migration (edge sharpness: the fraction of points near depth edges moved across).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


from quake_addon.preprocess.pipeline import preprocess_session  # noqa: E402

TARGET_S = 20.0


def _session(args) -> Path:
    if args.session:
        return Path(args.session)
    from session_fixtures import FULL_TINY, cached_session
    return cached_session(Path(args.cache).expanduser(), **FULL_TINY)


def _thesis_sigma_normals(session: Path, spot: str, out: Path) -> dict:
    """Planar normal errors with the thesis' intensity σ used as it is (no noise adaptation)."""
    s = preprocess_session(session, out, spots=[spot], intensity_noise_factor=0.0, progress=None, force=True)
    t = s["spots"][0]["metrics"]["truth"]
    return {"normals_planar_filtered": t["normals_planar_filtered"],
            "edge_migration_filtered": t["edge_migration_filtered"],
            "intensity_sigma_used": s["spots"][0]["metrics"]["filter"]["intensity_sigma_used"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", help="an existing scan session (default: the cached tiny-room spot)")
    ap.add_argument("--spot", default="spot_00")
    ap.add_argument("--cache", default="~/.cache/quake_bench")
    ap.add_argument("--repeat", type=int, default=2, help="forced runs without truth metrics to time")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    session = _session(args)
    make_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="bench_preprocess_") as tmp:
        out = Path(tmp) / "out"
        runs = []
        for _ in range(max(1, args.repeat)):
            s = preprocess_session(session, out, spots=[args.spot], truth_metrics=False, force=True, progress=None)
            runs.append(s["spots"][0]["metrics"]["seconds"])
        s = preprocess_session(session, out, spots=[args.spot], force=True, progress=None)
        m = s["spots"][0]["metrics"]
        thesis = _thesis_sigma_normals(session, args.spot, Path(tmp) / "thesis") if "truth" in m else None
        t_skip = time.perf_counter()
        preprocess_session(session, out, spots=[args.spot], progress=None)
        skip_s = time.perf_counter() - t_skip
    cores = [r["core"] for r in runs]
    stages = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k not in ("total",)}
    t = m.get("truth", {})
    figures = {
        "machine": f"{platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores, "
                   f"Python {platform.python_version()}",
        "session": str(session), "session_seconds": round(make_s, 1), "spot": args.spot,
        "grid": m["grid"], "frames": m["panorama"]["frames"], "points": m["points"],
        "core_seconds": {"median": statistics.median(cores), "best": min(cores), "runs": len(cores),
                         "target": TARGET_S},
        "stage_seconds_median": stages,
        "truth_metrics_seconds": m["seconds"].get("truth"),
        "skip_unchanged_seconds": round(skip_s, 3),
        "panorama": {
            "size": [m["panorama"]["width"], m["panorama"]["height"]],
            "coverage_elevation_deg": m["panorama"]["coverage_elevation_deg"],
            "seam_visibility_before": m["panorama"]["seam_visibility_before"],
            "seam_visibility_after": m["panorama"]["seam_visibility_after"],
            "alpha_residual": m["panorama"]["alpha_residual"],
            "alpha_vs_inverse_exposure_gain_r": m["alpha_vs_inverse_exposure_gain_r"],
        },
        "filter": m["filter"],
    }
    if t:
        figures["truth"] = {
            "colour_error_before": t["panorama_colour_error_before"]["nmae"],
            "colour_error_after": t["panorama_colour_error_after"]["nmae"],
            "colour_error_after_srgb_levels": t["panorama_colour_error_after"]["srgb_mae"],
            "misregistration_direction_only_px": {k: t["panorama_misregistration_direction_only"][k]
                                                  for k in ("mean_px", "median_px", "p95_px", "max_px")},
            "misregistration_depth_aware_px": {k: t["panorama_misregistration_depth_aware"][k]
                                               for k in ("mean_px", "median_px", "p95_px", "max_px")},
            "normals_planar_raw": t["normals_planar_raw"],
            "normals_planar_filtered": t["normals_planar_filtered"],
            "normals_planar_filtered_thesis_sigma_100": thesis["normals_planar_filtered"] if thesis else None,
            "range_error_planar_raw_mm": t["range_error_planar_raw_mm"],
            "range_error_planar_filtered_mm": t["range_error_planar_filtered_mm"],
            "range_error_all_filtered_mm": t["range_error_filtered_mm"],
            "edge_migration_raw": t["edge_migration_raw"],
            "edge_migration_filtered": t["edge_migration_filtered"],
            "edge_migration_filtered_thesis_sigma_100": thesis["edge_migration_filtered"] if thesis else None,
        }
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    c = figures["core_seconds"]
    print(f"machine: {figures['machine']}")
    print(f"spot {args.spot}: grid {figures['grid'][0]} x {figures['grid'][1]}, {figures['frames']} frames, "
          f"{figures['points']} points in the cloud")
    print(f"core pipeline: median {c['median']:.1f} s, best {c['best']:.1f} s of {c['runs']} "
          f"(target <= {TARGET_S:.0f} s) {'OK' if c['median'] <= TARGET_S else 'OVER TARGET'}")
    print("  stages (median s): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items() if k != "core"))
    print(f"  truth metrics: {figures['truth_metrics_seconds']:.1f} s; an unchanged re-run: "
          f"{figures['skip_unchanged_seconds']:.2f} s")
    p = figures["panorama"]
    print(f"panorama {p['size'][0]} x {p['size'][1]}, covered {p['coverage_elevation_deg'][0]:.1f}.."
          f"{p['coverage_elevation_deg'][1]:.1f} deg elevation")
    print(f"  seam visibility {p['seam_visibility_before']:.4f} -> {p['seam_visibility_after']:.4f} "
          f"(x{p['seam_visibility_before'] / p['seam_visibility_after']:.0f}); alpha residual "
          f"{max(p['alpha_residual']):.1e}; r(alpha, 1/(e g)) {min(p['alpha_vs_inverse_exposure_gain_r']):.4f}")
    if t:
        tt = figures["truth"]
        mi, ma = tt["misregistration_direction_only_px"], tt["misregistration_depth_aware_px"]
        print(f"  colour error vs truth (NMAE after a per-channel gain fit) {tt['colour_error_before']:.4f} -> "
              f"{tt['colour_error_after']:.4f} ({tt['colour_error_after_srgb_levels']:.1f} sRGB levels)")
        print(f"  parallax misregistration mean / p95: direction only {mi['mean_px']:.2f} / {mi['p95_px']:.2f} px, "
              f"depth-aware {ma['mean_px']:.2f} / {ma['p95_px']:.2f} px")
        f, r = tt["normals_planar_filtered"], tt["normals_planar_raw"]
        th = tt["normals_planar_filtered_thesis_sigma_100"]
        print(f"normals on planar surfaces, median: raw {r['median_deg']:.1f} deg, filtered {f['median_deg']:.2f} deg "
              f"(intensity sigma {figures['filter']['intensity_sigma_used']:.0f}); thesis sigma 100 as is: "
              f"{th['median_deg']:.1f} deg")
        print(f"range error on planes, rms: raw {tt['range_error_planar_raw_mm']['rms']:.1f} mm, filtered "
              f"{tt['range_error_planar_filtered_mm']['rms']:.2f} mm; all surfaces filtered: rms "
              f"{tt['range_error_all_filtered_mm']['rms']:.1f} mm, p95 {tt['range_error_all_filtered_mm']['p95']:.1f} mm")
        print(f"edge sharpness (points moved across depth edges): raw {tt['edge_migration_raw']:.4f}, filtered "
              f"{tt['edge_migration_filtered']:.4f} (thesis sigma: {tt['edge_migration_filtered_thesis_sigma_100']:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
