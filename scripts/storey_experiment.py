"""Does furniture topple more on upper storeys?  The trend of the surveys, with our building model.

After the 1995 Kobe earthquake the Fire and Disaster Management Agency's survey found furniture
toppled in roughly 20 % of rooms on low floors, 40 % on middle floors and over 60 % on upper floors.
This experiment puts a room (default: the ``office`` preset of ``quake world``) on storeys of a
shear building (default: 10 storeys of reinforced concrete, the code's period) and shakes the
ground with real records scaled to JMA intensities (default 6- and 6+); each case is one
``quake build --render none`` in its own process (bpy is not thread-safe), ``--workers`` at a time.
Per case: the share of the room's furniture that toppled or fell, and the floor's own intensity.

Writes into ``--out``: ``results.json``, ``storey_table.md`` (storey x intensity, the mean over the
records, next to the survey's shares) and ``storey_trend.png``.

    .venv/bin/python scripts/storey_experiment.py [--preset office] [--storeys 10]
        [--floors 1,2,4,6,8,10] [--intensities 6-,6+] [--duration 60] [--workers 2] [--out out/storey]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QUAKES = ROOT / "tests" / "data" / "quakes"
#: name -> (record files, extra options): a crustal M7.3 near its fault (2000 Tottori-ken Seibu, Yonago),
#: a K-NET record (2018 Aomori), the near-fault velocity pulse of Rinaldi (1994 Northridge)
RECORDS = {
    "yonago": ([QUAKES / "jma_csv" / "AA06EA01.csv"], []),
    "knet_aom005": ([ROOT / "samples" / "quakes" / "AOM0051801241951"], []),
    "rinaldi": ([QUAKES / "peer_at2" / n for n in ("Rinaldi318.AT2", "Rinaldi228.AT2", "RinaldiUP.AT2")],
                ["--axes", "NS,EW,UD"]),
}
#: FDMA survey after the 1995 Kobe earthquake: share of rooms with toppled furniture
SURVEY = {"low": 0.2, "middle": 0.4, "upper": 0.6}


def band(storey: int, storeys: int) -> str:
    third = storeys / 3.0
    return "low" if storey <= third else ("middle" if storey <= 2 * third else "upper")


def run_case(scene: Path, record: str, storey: int, intensity: str, a, out: Path) -> dict:
    files, extra = RECORDS[record]
    case = out / "runs" / f"{record}_{intensity}_s{storey:02d}"
    cmd = [str(ROOT / ".venv" / "bin" / "quake"), "build", str(scene), "--quake", *map(str, files), *extra,
           "--intensity", intensity, "--duration", str(a.duration), "--render", "none",
           "--storeys", str(a.storeys), "--storey", str(storey), "--building", a.building, "--out", str(case)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {proc.stderr.strip().splitlines()[-1]}")
    summary = json.loads((case / "summary.json").read_text())
    objs = [o for o in summary["objects"] if o.get("dynamic")]
    toppled = [o["id"] for o in objs if o.get("toppled") or o.get("fell")]
    q = summary["quake"]
    return {"record": record, "intensity": intensity, "storey": storey, "band": band(storey, a.storeys),
            "objects": len(objs), "toppled": len(toppled), "share_toppled": len(toppled) / max(len(objs), 1),
            "toppled_ids": toppled, "slid": sum(bool(o.get("slid")) for o in objs),
            "ground_intensity": q.get("achieved_intensity"), "floor_intensity": q.get("floor_intensity"),
            "floor_class": q.get("floor_class"), "pga_m_s2": q.get("pga_m_s2"),
            "seconds": round(time.perf_counter() - t, 1)}


def table(rows: list[dict], floors: list[int], intensities: list[str], storeys: int) -> str:
    lines = ["| storey | band | " + " | ".join(f"{i}: toppled (floor intensity)" for i in intensities)
             + " | survey (Kobe 1995) |", "|---|---|" + "---|" * len(intensities) + "---|"]
    for k in floors:
        cells = []
        for i in intensities:
            sel = [r for r in rows if r["storey"] == k and r["intensity"] == i]
            share = sum(r["share_toppled"] for r in sel) / len(sel)
            fi = sum(r["floor_intensity"] for r in sel) / len(sel)
            cells.append(f"{share:.0%} ({fi:.1f})")
        b = band(k, storeys)
        lines.append(f"| {k} | {b} | " + " | ".join(cells) + f" | {SURVEY[b]:.0%} of rooms |")
    return "\n".join(lines) + "\n"


def chart(rows: list[dict], floors: list[int], intensities: list[str], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(intensities), figsize=(5.5 * len(intensities), 4.5), sharey=True)
    axes = [axes] if len(intensities) == 1 else list(axes)
    for ax, inten in zip(axes, intensities):
        for rec in sorted({r["record"] for r in rows}):
            sel = sorted((r for r in rows if r["intensity"] == inten and r["record"] == rec), key=lambda r: r["storey"])
            ax.plot([r["storey"] for r in sel], [100 * r["share_toppled"] for r in sel], "o-", lw=1, ms=4, label=rec)
        mean = [100 * sum(r["share_toppled"] for r in rows if r["intensity"] == inten and r["storey"] == k)
                / max(1, sum(1 for r in rows if r["intensity"] == inten and r["storey"] == k)) for k in floors]
        ax.plot(floors, mean, "k-", lw=2.5, label="mean of the records")
        ax.set_title(f"ground intensity {inten}")
        ax.set_xlabel("storey (1 = ground floor)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("furniture toppled or fallen (%)")
    axes[0].legend(fontsize=8)
    fig.suptitle("Toppled furniture by storey (survey after Kobe 1995: ~20 / 40 / 60 % of rooms, low / middle / upper)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="office")
    ap.add_argument("--storeys", type=int, default=10)
    ap.add_argument("--building", default="rc", choices=["rc", "steel", "wood"])
    ap.add_argument("--floors", default="1,2,4,6,8,10", help="storeys to put the room on")
    ap.add_argument("--intensities", default="6-,6+")
    ap.add_argument("--records", default=",".join(RECORDS), help=f"of {', '.join(RECORDS)}")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of shaking per run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "storey")
    a = ap.parse_args(argv)
    floors = [int(x) for x in a.floors.split(",")]
    intensities = a.intensities.split(",")
    records = a.records.split(",")
    from quake_addon.scanner.scan_jobs import world_scene
    world = world_scene(a.preset, a.out / f"world_{a.preset}").parent
    cases = [(r, k, i) for r in records for i in intensities for k in floors]
    t0 = time.perf_counter()
    done = []
    with ThreadPoolExecutor(max_workers=a.workers) as pool:
        futures = [pool.submit(run_case, world / "scene", r, k, i, a, a.out) for r, k, i in cases]
        for n, fut in enumerate(futures, 1):
            row = fut.result()
            done.append(row)
            print(f"[{n}/{len(cases)}] {row['record']} {row['intensity']} storey {row['storey']}: "
                  f"{row['toppled']}/{row['objects']} toppled, floor intensity {row['floor_intensity']}", flush=True)
    md = table(done, floors, intensities, a.storeys)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "results.json").write_text(json.dumps({"preset": a.preset, "storeys": a.storeys, "building": a.building,
                                                    "duration_s": a.duration, "rows": done,
                                                    "seconds": round(time.perf_counter() - t0, 1)}, indent=1))
    (a.out / "storey_table.md").write_text(md)
    chart(done, floors, intensities, a.out / "storey_trend.png")
    print(md)
    print(f"{len(cases)} runs in {time.perf_counter() - t0:.0f} s; {a.out / 'storey_trend.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
