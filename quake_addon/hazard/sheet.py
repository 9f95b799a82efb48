"""The hazard sheet: ``hazard.html`` (two A4 pages when printed) and its pictures, for teachers and staff.

Page 1: the room from above, each object coloured by the JMA class from
which it is likely to topple, fall or slide (the onset of its fragility
curve, P >= 10 %), the area it reaches or lands on up to 6+ hatched, the
safe places to take cover (nothing reaches them at 6+) in green with
letters; then one row per object: what happens, from which intensity (with
JMA's own words for that class), what to do.

Page 2: the room with the advice followed (the mitigation rerun) and what is
left; the fragility curves with the raw points; JMA's wording for classes
4 to 7; how the sheet was made.  No raw data on the page: the numbers are
in ``hazard.json``.
"""
from __future__ import annotations

import html
import re
from pathlib import Path

import numpy as np

from ..atomic import atomic_path, write_text_atomic
from ..seismic.jma_intensity import JMA_INDOOR_WORDING
from .fragility import probability

#: onset class -> colour (dark = from weak shaking); "7" = only at 7, None = stays in every run
CLASS_COLOURS = {"3": "#5c0a0a", "4": "#8e1b12", "5-": "#c0392b", "5+": "#e8692f", "6-": "#f39c3c",
                 "6+": "#f4cf4f", "7": "#b9cde0", None: "#dedede"}
STATE_COLOURS = {"slide": "#2f6db5", "topple": "#c0392b", "fall": "#222222"}
SHEET_CLASSES = ("4", "5-", "5+", "6-", "6+", "7")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, format="png", bbox_inches="tight", pad_inches=0.05)
    _plt().close(fig)


def _colour(obj: dict) -> str:
    cls = obj.get("onset_class")
    if cls is not None and cls not in CLASS_COLOURS:
        cls = "3" if cls in ("0", "1", "2") else None
    return CLASS_COLOURS[cls]


def plot_room_map(analysis: dict, path: Path, title: str) -> None:
    """The room from above: objects by onset class, reach areas, landings, safe places (module docstring)."""
    plt = _plt()
    from matplotlib.patches import Patch, Polygon
    from ..geometry import convex_hull_2d
    model, grid = analysis["_model"], analysis["_grid"]
    frame = np.asarray(model.room.frame, float)
    span = frame.max(axis=0) - frame.min(axis=0)
    fig, ax = plt.subplots(figsize=(7.2, max(3.6, min(7.5, 7.2 * span[1] / max(span[0], 1e-6) + 0.9))))
    ax.add_patch(Polygon(frame, closed=True, facecolor="#fbfaf7", edgecolor="#333333", linewidth=2.2, zorder=0))
    safe = analysis["_safe_mask"]
    if safe.any():
        rgba = np.zeros(safe.shape + (4,))
        rgba[safe] = (0.2, 0.65, 0.3, 0.45)
        ax.imshow(rgba, origin="lower", extent=grid.extent, interpolation="nearest", zorder=1)
    by_id = {o.id: o for o in model.objects}
    for o in analysis["objects"]:
        colour = _colour(o)
        reach = analysis["_masks"][o["id"]]
        if o["max_move_m"] > 0.005 and reach.any():
            ax.contourf(grid.xs, grid.ys, reach.astype(float), levels=[0.5, 1.5], colors="none", hatches=["////"],
                        zorder=2)
            ax.contour(grid.xs, grid.ys, reach.astype(float), levels=[0.5], colors=[colour], linewidths=1.2,
                       linestyles="--", zorder=2)
        hull = convex_hull_2d(np.asarray(by_id[o["id"]].world_points(), float)[:, :2])
        ax.add_patch(Polygon(hull, closed=True, facecolor=colour, edgecolor="#222222", linewidth=0.8, zorder=3))
        for land in o["landings"]:
            ax.plot(*land["xy"], marker="x" if (land["toppled"] or land["fell"]) else ".", color="#222222",
                    markersize=4, alpha=0.6, zorder=4)
        c = hull.mean(axis=0)
        ax.text(c[0], c[1], str(o["number"]), ha="center", va="center", fontsize=10, fontweight="bold", zorder=5,
                color="white" if colour in (CLASS_COLOURS["3"], CLASS_COLOURS["4"], CLASS_COLOURS["5-"]) else "black")
    for oid in analysis["fixed_objects"]:
        hull = convex_hull_2d(np.asarray(by_id[oid].world_points(), float)[:, :2])
        ax.add_patch(Polygon(hull, closed=True, facecolor="#9aa5ad", edgecolor="#222222", hatch="xx", linewidth=0.8,
                             zorder=2.5))      # below the objects that may stand on it
        c = hull.mean(axis=0)
        ax.text(c[0], c[1], f"{analysis['numbers'][oid]}", ha="center", va="center", fontsize=10,
                fontweight="bold", zorder=5, bbox={"facecolor": "white", "edgecolor": "none", "pad": 1})
    for p in analysis["safe"]["places"]:
        ax.text(*p["centre"], p["name"], ha="center", va="center", fontsize=13, fontweight="bold", color="#145a24",
                zorder=6, bbox={"boxstyle": "circle", "facecolor": "white", "edgecolor": "#145a24"})
    pad = 0.15
    ax.set_xlim(frame[:, 0].min() - pad, frame[:, 0].max() + pad)
    ax.set_ylim(frame[:, 1].min() - pad, frame[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.set_title(title, fontsize=11)
    handles = [Patch(facecolor=CLASS_COLOURS[c], edgecolor="#222222", label=f"from {c}") for c in SHEET_CLASSES]
    handles += [Patch(facecolor=CLASS_COLOURS[None], edgecolor="#222222", label="stays"),
                Patch(facecolor="white", edgecolor="#555555", hatch="////", label="reaches (up to 6+)"),
                Patch(facecolor=(0.2, 0.65, 0.3, 0.45), label="safe place")]
    if analysis["fixed_objects"]:
        handles.append(Patch(facecolor="#9aa5ad", edgecolor="#222222", hatch="xx", label="fixed"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False,
              title="topples, falls or slides", title_fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_fragility(groups: list[list[dict]], path: Path) -> None:
    """Fragility curves (slide, topple, fall) of each row of the sheet (every member of a group drawn), with the
    fraction of runs at each intensity as dots."""
    plt = _plt()
    n = max(1, len(groups))
    cols = min(3 if n <= 6 else 4, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.5 * cols + 0.4, 1.6 * rows + 0.6), squeeze=False, sharex=True,
                             sharey=True)
    targets = sorted({p["target"] for g in groups for o in g for p in o["fragility"]["slide"]["points"]}) or [4., 7.]
    xs = np.linspace(min(targets) - 0.25, max(targets) + 0.25, 200)
    for ax, group in zip(axes.ravel(), groups):
        for k, o in enumerate(group):
            for state, colour in STATE_COLOURS.items():
                fit = o["fragility"][state]
                ax.plot(xs, probability(fit, xs), color=colour, linewidth=1.3 if len(group) == 1 else 0.9,
                        alpha=1.0 if len(group) == 1 else 0.75, label=state if k == 0 else None)
                pts = fit["points"]
                ax.scatter([p["intensity"] for p in pts], [p["reached"] / p["runs"] for p in pts], s=9,
                           color=colour, alpha=0.6, zorder=3)
        for lo in (4.5, 5.0, 5.5, 6.0, 6.5):
            ax.axvline(lo, color="#cccccc", linewidth=0.6, zorder=0)
        ax.set_title(f"{_numbers(group)}: {_group_name(group)}", fontsize=8)
        ax.set_ylim(-0.04, 1.04)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(groups):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("JMA intensity", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("probability", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper left", frameon=False)
    fig.tight_layout()
    _save(fig, path)


def _esc(text) -> str:
    return html.escape(str(text))


#: JMA's English names of the split classes
CLASS_ENGLISH = {"5-": "5 Lower", "5+": "5 Upper", "6-": "6 Lower", "6+": "6 Upper"}


def _class_phrase(cls: str | None) -> str:
    if cls is None:
        return "—"
    return f"{cls}" + (f" ({CLASS_ENGLISH[cls]})" if cls in CLASS_ENGLISH else "")


def _needs_row(o: dict) -> bool:
    return o["onset"] is not None


def _stem(name: str) -> str:
    return re.sub(r"[\s_]*\d+$", "", str(name)).strip() or str(name)


def _similar(a: dict, b: dict) -> bool:
    """Same kind of piece: same name stem, height within 20 %, mass within 30 %."""
    ha, hb, ma, mb = a["shape"]["height_m"], b["shape"]["height_m"], a["shape"]["mass_kg"], b["shape"]["mass_kg"]
    return (_stem(a["name"]) == _stem(b["name"]) and abs(ha - hb) <= 0.2 * max(ha, hb)
            and abs(ma - mb) <= 0.3 * max(ma, mb))


def object_groups(objects: list[dict]) -> list[list[dict]]:
    """Rows of the sheet: similar objects with the same advice from the same class share one, by class then number."""
    order = {c: k for k, c in enumerate(("0", "1", "2", "3") + SHEET_CLASSES)}
    groups: list[list[dict]] = []
    for o in objects:
        if not _needs_row(o):
            continue
        kinds = tuple(a["kind"] for a in o["advice"])
        for g in groups:
            if (g[0]["onset_class"] == o["onset_class"] and tuple(a["kind"] for a in g[0]["advice"]) == kinds
                    and _similar(g[0], o)):
                g.append(o)
                break
        else:
            groups.append([o])
    return sorted(groups, key=lambda g: (order.get(g[0]["onset_class"], 99), g[0]["number"]))


def _ranges(numbers: list[int]) -> str:
    """1, 2, 3, 5, 7, 8, 9 -> '1–3, 5, 7–9'."""
    out, run = [], []
    for n in sorted(numbers):
        if run and n == run[-1] + 1:
            run.append(n)
            continue
        if run:
            out.append(f"{run[0]}–{run[-1]}" if len(run) > 2 else ", ".join(map(str, run)))
        run = [n]
    if run:
        out.append(f"{run[0]}–{run[-1]}" if len(run) > 2 else ", ".join(map(str, run)))
    return ", ".join(out)


def _numbers(group: list[dict]) -> str:
    return _ranges([o["number"] for o in group])


def _group_name(group: list[dict]) -> str:
    if len(group) == 1:
        return group[0]["name"]
    stem = _stem(group[0]["name"])
    return f"{stem} ({len(group)})" if stem else ", ".join(o["name"] for o in group)


def _span(values: list[float], classes: list[str]) -> str:
    lo, hi = min(values), max(values)
    c_lo, c_hi = classes[values.index(lo)], classes[values.index(hi)]
    if hi - lo < 0.05:
        return f"{lo:.1f} ({c_lo})"
    return f"{lo:.1f}–{hi:.1f} ({c_lo}{'' if c_lo == c_hi else '–' + c_hi})"


def _what_happens(group: list[dict]) -> str:
    parts = []
    for state, verb in (("topple", "topples"), ("fall", "falls"), ("slide", "slides")):
        fits = [o["fragility"][state] for o in group]
        medians = [f for f in fits if f.get("median") is not None]
        always = sum(f["reached"] == "always" for f in fits)
        if always == len(fits):
            parts.append(f"{verb} in every run")
        elif medians:
            who = "" if len(medians) == len(fits) else f" ({len(medians)} of {len(fits)})"
            parts.append(f"{verb} in half the quakes at {_span([f['median'] for f in medians], [f['median_class'] for f in medians])}{who}")
    return "; ".join(parts) or "stays in place in every run"


def _object_rows(objects: list[dict]) -> str:
    """Rows of the objects that move, grouped by the class from which they matter, JMA's words in each group."""
    rows, current = [], object()
    for group in object_groups(objects):
        cls = group[0]["onset_class"]
        if cls != current:
            current = cls
            rows.append(f"<tr class='cls'><td colspan='4' style='border-left: 6mm solid "
                        f"{CLASS_COLOURS.get(cls, '#ddd')}'><b>From intensity {_esc(_class_phrase(cls))}</b> "
                        f"<span class='jma'>JMA: “{_esc(JMA_INDOOR_WORDING.get(cls, ''))}”</span></td></tr>")
        worst = max(group, key=lambda o: o["max_move_m"])       # the group's advice quotes its worst case
        # "from" only where an advice starts at another class than the row's heading
        adv = "".join(f"<li>{_esc(a['text'])}" + (f" <span class='from'>from {_esc(_class_phrase(a['from_class']))}"
                                                 "</span>" if a["from_class"] not in (None, cls) else "") + "</li>"
                      for a in worst["advice"])
        shape = group[0]["shape_words"] if len(group) == 1 else "each about " + group[0]["shape_words"]
        rows.append(f"<tr><td class='num' style='background:{_colour(group[0])}'>{_numbers(group)}</td>"
                    f"<td><b>{_esc(_group_name(group))}</b><br><span class='small'>{_esc(shape)}</span></td>"
                    f"<td>{_esc(_what_happens(group))}</td><td><ul>{adv}</ul></td></tr>")
    return "".join(rows)


def _calm_words(objects: list[dict]) -> str:
    calm = [o for o in objects if not _needs_row(o)]
    if not calm:
        return ""
    return ("<p>Stayed in place in every run, nothing to do: "
            + ", ".join(f"{o['number']} ({_esc(o['name'])})" for o in calm) + ".</p>")


def _headline(objects: list[dict], design: float = 6.49, design_class: str = "6+") -> str:
    over = sum(o["overturn_onset"] is not None and o["overturn_onset"] <= design for o in objects)
    slide = sum(o["slide_onset"] is not None and o["slide_onset"] <= design for o in objects)
    at = f"at intensity {design_class} ({CLASS_ENGLISH.get(design_class, design_class)}) or weaker"
    if not over and not slide:
        return f"None of the {len(objects)} pieces of furniture in this room slides, topples or falls {at}."
    return (f"Of the {len(objects)} pieces of furniture in this room, {over} can topple or fall and {slide} can "
            f"slide {at}.")


def _safe_words(safe: dict) -> str:
    if not safe["places"]:
        return ("<b>No place in this room stays clear of every object up to 6+.</b> Follow the advice below, then "
                "look at the second page: the room with the advice followed.")
    items = "".join(f"<li><b>{p['name']}</b>: around x = {p['centre'][0]:.1f} m, y = {p['centre'][1]:.1f} m "
                    f"({p['area_m2']:.1f} m² of free floor)</li>" for p in safe["places"])
    return ("Places to take cover, which nothing reached in any run up to 6+ (green on the map): "
            f"<ul>{items}</ul>")


def _mitigation_words(summary: dict, mit: dict | None) -> str:
    m = summary.get("mitigation")
    if not m:
        return "<p>No object needs fixing: the advice asks for nothing to be anchored or stopped.</p>"
    names = "objects " + _ranges([o["number"] for o in summary["objects"] if o["id"] in m["fixed"]])
    left = [o for o in m["objects"] if o["onset"] is not None and o["onset"] < 6.5]
    left_words = ("nothing else topples, falls or slides up to 6+" if not left else
                  "still moving up to 6+: " + ", ".join(f"{o['number']} ({o['name']}, {o['risk']} from "
                                                        f"{o['onset_class']})" for o in left))
    return (f"<p>The same earthquakes again with the advice followed: {_esc(names)} fixed (anchored, stopped or held "
            f"down). Then {_esc(left_words)}. Free floor nothing reaches: {summary['safe']['safe_area_m2']:.1f} m² → "
            f"<b>{m['safe']['safe_area_m2']:.1f} m²</b> of {m['safe']['room_area_m2']:.1f} m².</p>")


def _rest_words(summary: dict) -> str:
    rc = summary.get("rest_check") or {}
    if not rc.get("runs_above"):
        return ""
    return (f" In {rc['runs_above']} run(s) an object crept by {rc['worst_mm']:.1f} mm before any shaking (more "
            f"than {rc['target_mm']:g} mm): read those objects' results with care.")


def _curves_section(any_moving: bool) -> str:
    if not any_moving:
        return ""
    return ("<div class='keep'><h2>How likely, at each intensity</h2><p>The lines give the chance that each object slides, topples or "
            "falls at an intensity (lognormal fragility curves); the dots are the share of the simulated quakes in "
            "which it did.</p><img class='curves' src='fragility.png' alt='fragility curves'></div>")


CSS = """
@page { size: A4; margin: 11mm 12mm; }
body { font-family: "DejaVu Sans", Arial, sans-serif; font-size: 9.5pt; color: #1b1b1b; max-width: 190mm;
       margin: 0 auto; }
h1 { font-size: 17pt; margin: 0 0 2mm 0; } h2 { font-size: 12.5pt; margin: 4mm 0 1.5mm 0; }
p { margin: 1.2mm 0; } ul { margin: 0.5mm 0 0.5mm 4mm; padding-left: 3mm; }
.keep { page-break-inside: avoid; }
img { max-width: 100%; display: block; margin: 1mm auto; }
img.map { max-width: 165mm; max-height: 70mm; }
img.map2 { max-width: 110mm; max-height: 50mm; }
img.curves { max-width: 180mm; max-height: 64mm; }
table { border-collapse: collapse; width: 100%; font-size: 8.2pt; page-break-inside: auto; }
tr { page-break-inside: avoid; }
th, td { border: 1px solid #bbbbbb; padding: 0.6mm 1.2mm; vertical-align: top; text-align: left; }
th { background: #eeeeee; } tr.cls td { background: #f6f6f6; } td.num { text-align: center; font-weight: bold; width: 6mm; }
.small, .jma { font-size: 7.6pt; color: #444444; } .from { font-size: 7.6pt; color: #7a1010; white-space: nowrap; }
.lead { font-size: 10.5pt; } .note { font-size: 7pt; color: #555555; }
"""


def write_sheet(out_dir: Path, summary: dict, analysis: dict, mitigated: dict | None, title: str | None = None) -> Path:
    """Write hazard.html and its pictures into ``out_dir``; returns the HTML path."""
    out_dir = Path(out_dir)
    name = title or Path(summary["scene"]).resolve().name
    plot_room_map(analysis, out_dir / "hazard_map.png", f"{name}: what moves, and where to take cover")
    moving = object_groups(analysis["objects"])
    if moving:
        plot_fragility(moving, out_dir / "fragility.png")
    if mitigated is not None:
        plot_room_map(mitigated, out_dir / "hazard_map_mitigated.png", f"{name}, with the advice followed")
    records = ", ".join(summary["records"])
    ints = summary["intensities"]
    runs = summary["runs"]
    reps = summary["options"]["repeats"]
    page1 = f"""
<div>
<h1>Earthquake hazard sheet: {_esc(name)}</h1>
<p class="lead">What the furniture of this room does in an earthquake, and what to do about it.
{_esc(_headline(analysis['objects']))}</p>
<img class="map" src="hazard_map.png" alt="the room from above">
<p>{_safe_words(analysis['safe'])}</p>
<h2>Each piece of furniture</h2>
<table><colgroup><col style="width:8mm"><col style="width:40mm"><col style="width:52mm"><col></colgroup>
<tr><th>#</th><th>object</th><th>what the simulated quakes did</th><th>what to do</th></tr>
{_object_rows(analysis['objects'])}</table>
{_calm_words(analysis['objects'])}
</div>"""
    page2 = f"""
<div>
<div class="keep"><h2>With the advice followed</h2>
{_mitigation_words(summary, mitigated)}
{'<img class="map2" src="hazard_map_mitigated.png" alt="the room with the advice followed">' if mitigated is not None else ''}
</div>
{_curves_section(bool(moving))}
<p class="note">How this sheet was made: the room's scene model was shaken in a physics simulation
{runs} times: {len(summary['records'])} recorded earthquake(s) ({_esc(records)}) scaled to {len(ints)} intensities
from {min(ints):g} to {max(ints):g}{f', each from {reps} directions' if reps > 1 else ''}, {summary['options']['duration_s']:g} s
of the strongest shaking each. An object “slides” when its base moves more than 2 cm, “topples” when it ends tilted
more than 45°, “falls” when it drops by more than half its height or its lowest point drops more than 5 cm.
The words of each class are the Japan Meteorological Agency's (“Tables explaining the JMA Seismic Intensity
Scale”).{_rest_words(summary)} Simulations are a guide, not a guarantee: secure what the sheet marks, and keep
ways out clear.</p>
</div>"""
    doc = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>Hazard sheet: {_esc(name)}</title>"
           f"<style>{CSS}</style></head><body>{page1}{page2}</body></html>\n")
    path = out_dir / "hazard.html"
    write_text_atomic(path, doc)
    return path


__all__ = ["write_sheet", "plot_room_map", "plot_fragility", "object_groups", "CLASS_COLOURS"]
