"""Throughput benchmark of `quake hazard`: runs per minute on Dask distributed with 1 and 2 workers.

The same runs (one record, ``--runs`` intensities from 5 to 6.75, ``--duration``
s of shaking of the ``office`` preset's 18 objects) are made three ways, each
into an empty cache so nothing is reused: serially (no Dask: the reference),
then on a LocalCluster of each ``--workers`` count (the cluster's start-up
included, as a user waits for it).  Prints runs per minute and the speed-up
over 1 worker; writes ``bench.json`` into ``--out``.

    .venv/bin/python scripts/bench_hazard.py [--preset office] [--runs 8] [--duration 10] [--workers 1,2]
        [--out out/bench_hazard] [--json]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="office")
    ap.add_argument("--record", default=str(ROOT / "samples/quakes/AA06EA01.csv"))
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--no-serial", action="store_true", help="skip the serial reference")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_hazard")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from quake_addon.hazard.engine import run_sweep
    from quake_addon.hazard.plan import SweepOptions, make_bundle, plan_runs
    a.out.mkdir(parents=True, exist_ok=True)
    from quake_addon.scanner.scan_jobs import world_scene
    world = world_scene(a.preset, a.out / f"world_{a.preset}").parent
    step = 1.75 / max(1, a.runs - 1)
    intensities = [round(5.0 + k * step, 4) for k in range(a.runs)]
    options = SweepOptions(duration_s=a.duration)
    bundle = make_bundle(world / "scene", [a.record])
    runs = plan_runs(bundle, intensities, options, "bench")
    say = lambda m: print("  " + m, file=sys.stderr, flush=True)   # noqa: E731
    rows = []
    configs = ([("serial", None)] if not a.no_serial else []) + [("dask", int(w)) for w in a.workers.split(",")]
    reference = None
    for kind, workers in configs:
        cache = a.out / f"cache_{kind}_{workers or 1}"
        shutil.rmtree(cache, ignore_errors=True)
        t = time.perf_counter()
        out = run_sweep(runs, bundle, options, cache, serial=(kind == "serial"), workers=workers, progress=say)
        wall = time.perf_counter() - t
        if out["failed"]:
            raise SystemExit(f"bench_hazard: runs failed: {out['failed'][:2]}")
        same = None
        strip = {k: {f: v for f, v in r.items() if f != "wall_s"} for k, r in out["results"].items()}
        if reference is None:
            reference = strip
        else:
            same = strip == reference
        per_run = sum(r["wall_s"] for r in out["results"].values()) / len(runs)
        rows.append({"engine": kind, "workers": workers or 1, "runs": len(runs), "wall_s": round(wall, 1),
                     "runs_per_min": round(60.0 * len(runs) / wall, 2), "mean_run_s": round(per_run, 1),
                     "equal_to_first": same})
        print(f"{kind:6s} workers={workers or 1}: {len(runs)} runs in {wall:.1f} s = {rows[-1]['runs_per_min']:.2f} "
              f"runs/min (mean run {per_run:.1f} s){'' if same is None else ', results equal: ' + str(same)}",
              flush=True)
    dask_rows = [r for r in rows if r["engine"] == "dask"]
    one = next((r for r in dask_rows if r["workers"] == 1), None)
    for r in dask_rows:
        r["speedup_vs_1_worker"] = round(r["runs_per_min"] / one["runs_per_min"], 2) if one else None
    result = {"preset": a.preset, "record": Path(a.record).name, "duration_s": a.duration,
              "intensities": intensities, "rows": rows}
    (a.out / "bench.json").write_text(json.dumps(result, indent=1))
    if a.json:
        print(json.dumps(result))
    for r in dask_rows:
        print(f"speed-up with {r['workers']} worker(s) over 1: {r['speedup_vs_1_worker']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
