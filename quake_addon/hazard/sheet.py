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


def plot_fragility(objects: list[dict], path: Path) -> None:
    """Fragility curves (slide, topple, fall) of each object with the fraction of runs at each intensity."""
    plt = _plt()
    n = max(1, len(objects))
    cols = min(3 if n <= 6 else 4 if n <= 12 else 5, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.5 * cols + 0.4, 1.6 * rows + 0.6), squeeze=False, sharex=True,
                             sharey=True)
    targets = sorted({p["target"] for o in objects for p in o["fragility"]["slide"]["points"]}) or [4.0, 7.0]
    xs = np.linspace(min(targets) - 0.25, max(targets) + 0.25, 200)
    for ax, o in zip(axes.ravel(), objects):
        for state, colour in STATE_COLOURS.items():
            fit = o["fragility"][state]
            ax.plot(xs, probability(fit, xs), color=colour, linewidth=1.4, label=state)
            pts = fit["points"]
            ax.scatter([p["intensity"] for p in pts], [p["reached"] / p["runs"] for p in pts], s=10, color=colour,
                       alpha=0.7, zorder=3)
        for lo in (4.5, 5.0, 5.5, 6.0, 6.5):
            ax.axvline(lo, color="#cccccc", linewidth=0.6, zorder=0)
        ax.set_title(f"{o['number']}: {o['name']}", fontsize=8)
        ax.set_ylim(-0.04, 1.04)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(objects):]:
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


def _what_happens(o: dict) -> str:
    frag = o["fragility"]
    parts = []
    for state, verb in (("topple", "topples"), ("fall", "falls"), ("slide", "slides")):
        f = frag[state]
        if f["reached"] == "always":
            parts.append(f"{verb} in every run")
        elif f.get("median") is not None:
            parts.append(f"{verb} in half the quakes at {f['median']:.1f} ({f['median_class']})")
    return "; ".join(parts) or "stays in place in every run"


def _needs_row(o: dict) -> bool:
    return o["onset"] is not None


def _object_rows(objects: list[dict]) -> str:
    """Rows of the objects that move, grouped by the class from which they matter, JMA's words in each group."""
    rows = []
    order = {c: k for k, c in enumerate(("0", "1", "2", "3") + SHEET_CLASSES)}
    groups: dict = {}
    for o in objects:
        if _needs_row(o):
            groups.setdefault(o["onset_class"], []).append(o)
    for cls in sorted(groups, key=lambda c: order.get(c, 99)):
        rows.append(f"<tr class='cls'><td colspan='4' style='border-left: 6mm solid {CLASS_COLOURS.get(cls, '#ddd')}'>"
                    f"<b>From intensity {_esc(_class_phrase(cls))}</b> <span class='jma'>JMA: "
                    f"“{_esc(JMA_INDOOR_WORDING.get(cls, ''))}”</span></td></tr>")
        for o in groups[cls]:
            adv = "".join(f"<li>{_esc(a['text'])}" + (f" <span class='from'>from {_esc(_class_phrase(a['from_class']))}"
                                                     "</span>" if a["from_class"] else "") + "</li>"
                          for a in o["advice"])
            rows.append(f"<tr><td class='num' style='background:{_colour(o)}'>{o['number']}</td>"
                        f"<td><b>{_esc(o['name'])}</b><br><span class='small'>{_esc(o['shape_words'])}</span></td>"
                        f"<td>{_esc(_what_happens(o))}</td><td><ul>{adv}</ul></td></tr>")
    return "".join(rows)


def _calm_words(objects: list[dict]) -> str:
    calm = [o for o in objects if not _needs_row(o)]
    if not calm:
        return ""
    return ("<p>Stayed in place in every run, nothing to do: "
            + ", ".join(f"{o['number']} ({_esc(o['name'])})" for o in calm) + ".</p>")


def _headline(objects: list[dict], design_class: str = "6+") -> str:
    over = sum(o["risk"] in ("topple", "fall") and o["onset"] is not None and o["onset"] < 6.5 for o in objects)
    slide = sum(o["risk"] == "slide" and o["onset"] is not None and o["onset"] < 6.5 for o in objects)
    at = f"at intensity {design_class} ({CLASS_ENGLISH.get(design_class, design_class)}) or weaker"
    if not over and not slide:
        return f"None of the {len(objects)} pieces of furniture in this room slides, topples or falls {at}."
    return (f"Of the {len(objects)} pieces of furniture in this room, {over} can topple or fall and {slide} "
            f"{'more ' if over else ''}can slide {at}.")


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
    names = ", ".join(f"{o['number']} ({o['name']})" for o in summary["objects"] if o["id"] in m["fixed"])
    left = [o for o in m["objects"] if o["onset"] is not None and o["onset"] < 6.5]
    left_words = ("nothing else topples, falls or slides up to 6+" if not left else
                  "still moving up to 6+: " + ", ".join(f"{o['number']} ({o['name']}, {o['risk']} from "
                                                        f"{o['onset_class']})" for o in left))
    return (f"<p>The same earthquakes again with the advice followed: {_esc(names)} fixed (anchored, stopped or held "
            f"down). Then {_esc(left_words)}. Free floor nothing reaches: {summary['safe']['safe_area_m2']:.1f} m² → "
            f"<b>{m['safe']['safe_area_m2']:.1f} m²</b> of {m['safe']['room_area_m2']:.1f} m².</p>")


def _curves_section(any_moving: bool) -> str:
    if not any_moving:
        return ""
    return ("<div class='keep'><h2>How likely, at each intensity</h2><p>The lines give the chance that each object slides, topples or "
            "falls at an intensity (lognormal fragility curves); the dots are the share of the simulated quakes in "
            "which it did.</p><img class='curves' src='fragility.png' alt='fragility curves'></div>")


CSS = """
@page { size: A4; margin: 11mm 12mm; }
body { font-family: "DejaVu Sans", Arial, sans-serif; font-size: 10.5pt; color: #1b1b1b; max-width: 190mm;
       margin: 0 auto; }
h1 { font-size: 17pt; margin: 0 0 2mm 0; } h2 { font-size: 12.5pt; margin: 4mm 0 1.5mm 0; }
p { margin: 1.2mm 0; } ul { margin: 0.5mm 0 0.5mm 4mm; padding-left: 3mm; }
.keep { page-break-inside: avoid; }
img { max-width: 100%; display: block; margin: 1mm auto; }
img.map { max-width: 165mm; max-height: 92mm; }
img.map2 { max-width: 130mm; max-height: 75mm; }
img.curves { max-width: 180mm; max-height: 95mm; }
table { border-collapse: collapse; width: 100%; font-size: 8.6pt; page-break-inside: auto; }
tr { page-break-inside: avoid; }
th, td { border: 1px solid #bbbbbb; padding: 1mm 1.5mm; vertical-align: top; text-align: left; }
th { background: #eeeeee; } tr.cls td { background: #f6f6f6; } td.num { text-align: center; font-weight: bold; width: 6mm; }
.small, .jma { font-size: 7.6pt; color: #444444; } .from { font-size: 7.6pt; color: #7a1010; white-space: nowrap; }
.lead { font-size: 11.5pt; } .note { font-size: 7.8pt; color: #555555; }
"""


def write_sheet(out_dir: Path, summary: dict, analysis: dict, mitigated: dict | None, title: str | None = None) -> Path:
    """Write hazard.html and its pictures into ``out_dir``; returns the HTML path."""
    out_dir = Path(out_dir)
    name = title or Path(summary["scene"]).resolve().name
    plot_room_map(analysis, out_dir / "hazard_map.png", f"{name}: what moves, and where to take cover")
    moving = [o for o in analysis["objects"] if _needs_row(o)]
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
<table><tr><th>#</th><th>object</th><th>what the simulated quakes did</th><th>what to do</th></tr>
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
Scale”). Simulations are a guide, not a guarantee: secure what the sheet marks, and keep ways out clear.</p>
</div>"""
    doc = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>Hazard sheet: {_esc(name)}</title>"
           f"<style>{CSS}</style></head><body>{page1}{page2}</body></html>\n")
    path = out_dir / "hazard.html"
    write_text_atomic(path, doc)
    return path


__all__ = ["write_sheet", "plot_room_map", "plot_fragility", "CLASS_COLOURS"]
