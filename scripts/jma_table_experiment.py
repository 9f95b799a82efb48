"""Physical plausibility against the JMA intensity table (thesis Table 4.5).

Shakes a test room (default: the ``office`` preset of ``quake world``: desks,
monitors, chairs, bookshelves with ornaments, a tall cabinet with a box on
top, a box stack) with a real record scaled to JMA intensities 3 .. 7 and
reports, per intensity, what moved / slid / toppled / fell, next to the JMA
table's descriptions.  Writes ``results.json``, ``jma_table.md`` (markdown
rows) and ``jma_table.png`` (objects x intensities, coloured by outcome)
into ``--out``.

    .venv/bin/python scripts/jma_table_experiment.py [--preset office]
        [--record samples/quakes/AA06EA01.csv] [--duration 30] [--out out/jma_table]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

INTENSITIES = ["3", "4", "5-", "5+", "6-", "6+", "7"]
# JMA intensity table (indoor situation), abridged as in the thesis Table 4.5
JMA = {
    "3": "Dishes in cupboards may rattle; nothing moves.",
    "4": "Hanging objects swing; unstable ornaments may fall.",
    "5-": "Dishes and books may fall; unsecured furniture may move, unstable pieces may topple.",
    "5+": "Many dishes and books fall; unsecured furniture may topple.",
    "6-": "Many unsecured pieces of furniture move and some topple.",
    "6+": "Most unsecured furniture moves, and more of it topples.",
    "7": "Most unsecured furniture moves and topples; some may be thrown.",
}
LEVELS = ["none", "moved", "slid", "toppled", "fell"]
COLOURS = ["#f0f0f0", "#ffe08a", "#f6a04d", "#d9482b", "#7a1010"]


def outcome(o: dict) -> str:
    for k in ("fell", "toppled", "slid", "moved"):
        if o.get(k):
            return k
    return "none"


def run(preset: str, records: list[str], duration: float, out: Path, rebuild: bool) -> dict:
    from quake_addon.blender.experience import build_experience
    from quake_addon.experience.options import ExperienceOptions
    from quake_addon.scanner.scan_jobs import world_scene
    world = world_scene(preset, out / f"world_{preset}").parent
    res = {}
    tag = Path(records[0]).stem
    for inten in INTENSITIES:
        t = time.perf_counter()
        s = build_experience(world / "scene", records, out / f"{tag}_{inten}",
                             ExperienceOptions(intensity=inten, duration_s=duration), progress=None, rebuild=rebuild)
        objs = [o for o in s["objects"] if o["dynamic"]]
        res[inten] = {"achieved": s["quake"]["achieved_intensity"], "pga_m_s2": s["quake"]["pga_m_s2"],
                      "counts": s["counts"], "rest_mm": s["rest_max_displacement_mm"],
                      "solver_iterations": s["simulation"]["solver_iterations"],
                      "objects": {o["id"]: outcome(o) for o in objs},
                      "max_disp_m": {o["id"]: o["max_displacement_m"] for o in objs},
                      "wall_s": time.perf_counter() - t}
        c = s["counts"]
        print(f"  {tag} {inten}: I={res[inten]['achieved']} PGA={res[inten]['pga_m_s2']:.2f} m/s2  moved {c['moved']} "
              f"slid {c['slid']} toppled {c['toppled']} fell {c['fell']}  ({res[inten]['wall_s']:.0f} s)", flush=True)
    return res


def markdown(res: dict, tag: str) -> str:
    lines = [f"| JMA | achieved | PGA m/s² | moved | slid | toppled | fell | names (toppled / fell) | JMA table |",
             "|---|---|---|---|---|---|---|---|---|"]
    for inten in INTENSITIES:
        r = res[inten]
        c = r["counts"]
        top = [k for k, v in r["objects"].items() if v == "toppled"]
        fell = [k for k, v in r["objects"].items() if v == "fell"]
        slid = [k for k, v in r["objects"].items() if v == "slid"]
        names = ", ".join(top) or "-"
        names += " / " + (", ".join(fell) or "-")
        if slid:
            names += f"; slid: {', '.join(slid)}"
        lines.append(f"| {inten} | {r['achieved']} | {r['pga_m_s2']:.2f} | {c['moved']} | {c['slid']} | {c['toppled']} "
                     f"| {c['fell']} | {names} | {JMA[inten]} |")
    return f"Record `{tag}`, dynamic objects: {res[INTENSITIES[0]]['counts']['dynamic']}\n\n" + "\n".join(lines) + "\n"


def chart(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    import numpy as np
    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n + 1.5, 6), squeeze=False)
    for ax, (tag, res) in zip(axes[0], results.items()):
        ids = list(res[INTENSITIES[0]]["objects"])
        grid = np.array([[LEVELS.index(res[i]["objects"][o]) for i in INTENSITIES] for o in ids])
        ax.imshow(grid, cmap=ListedColormap(COLOURS), vmin=0, vmax=len(LEVELS) - 1, aspect="auto")
        ax.set_xticks(range(len(INTENSITIES)), INTENSITIES)
        ax.set_yticks(range(len(ids)), ids, fontsize=8)
        ax.set_xlabel("JMA intensity")
        ax.set_title(tag, fontsize=10)
        ax.set_xticks(np.arange(-.5, len(INTENSITIES)), minor=True)
        ax.set_yticks(np.arange(-.5, len(ids)), minor=True)
        ax.grid(which="minor", color="white", linewidth=1)
        ax.tick_params(which="minor", length=0)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in COLOURS]
    fig.legend(handles, LEVELS, loc="lower center", ncol=len(LEVELS), frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="office")
    ap.add_argument("--record", action="append", help="record file or stem (repeatable: one run each); "
                    "default samples/quakes/AA06EA01.csv")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of the strongest shaking (default 30)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "jma_table")
    ap.add_argument("--rebuild", action="store_true")
    a = ap.parse_args(argv)
    records = a.record or [str(ROOT / "samples/quakes/AA06EA01.csv")]
    a.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for rec in records:
        print(f"{rec}: {a.preset}, {a.duration:g} s")
        results[Path(rec).stem] = run(a.preset, [rec], a.duration, a.out, a.rebuild)
    md = "\n".join(markdown(r, t) for t, r in results.items())
    print(md)
    (a.out / "jma_table.md").write_text(md)
    (a.out / "results.json").write_text(json.dumps(results, indent=1))
    chart(results, a.out / "jma_table.png")
    print(f"wrote {a.out / 'jma_table.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
