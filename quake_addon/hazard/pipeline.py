"""``quake hazard``: a scene model swept over records and intensities -> fragility curves and the hazard sheet.

Stages (each its own function):

1. :func:`plan` - the scene's bundle and every (record, intensity, repeat)
   run with its cache key (:mod:`.plan`);
2. :func:`.engine.run_sweep` - the runs on Dask distributed (or serially),
   cached in ``HAZARD/runs/``;
3. :func:`analyse` - per object: lognormal fragility curves of slide /
   topple / fall with the raw points (:mod:`.fragility`), where it reaches
   and lands, its shape and advice (:mod:`.advice`); the safe places
   (:mod:`.zones`);
4. mitigation: the objects the advice fixes (anchored, stopped, held
   down) become ``fixed`` in a copy of the scene (``HAZARD/mitigation/scene``),
   swept the same way (``HAZARD/mitigation/runs/``) and analysed: what is left;
5. :func:`.sheet.write_sheet` - ``hazard.html`` with its pictures, and
   ``hazard.json`` (everything above, for machines);
6. :func:`.browser.print_pdf` - ``hazard.pdf``, printed by Chromium.

Truth-blind: only the scene model (reconstructed or not) and the records are read.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from ..atomic import json_safe, write_json_atomic
from ..errors import QuakeError
from .advice import object_advice, object_shape
from .engine import run_sweep
from .fragility import object_fragility
from .plan import Bundle, SweepOptions, make_bundle, plan_runs
from .zones import RoomGrid, ZoneParams, landings, object_reach, run_intensity, safe_places

HAZARD_FORMAT, HAZARD_VERSION = "quake-hazard", 1


def _code_version() -> str:
    from .. import __version__
    return str(__version__)


def plan(scene_folder, records, intensities, options: SweepOptions):
    """(bundle, runs) of a sweep."""
    bundle = make_bundle(scene_folder, records)
    return bundle, plan_runs(bundle, intensities, options, _code_version())


def _model_of(bundle: Bundle):
    """The scene model inside a bundle (read from its scene.json, no files needed)."""
    from ..scene_model.schema import SceneModel
    return SceneModel.from_dict(json.loads(bundle.files["scene/scene.json"]), source="scene.json")


def analyse(bundle: Bundle, results: list[dict], params: ZoneParams = ZoneParams()) -> dict:
    """Fragility, reach, landing and advice per dynamic object, and the safe places (module docstring, stage 3)."""
    model = _model_of(bundle)
    grid = RoomGrid(model.room.frame, params.cell_m)
    lowest = min((r["intensity"] for r in results), default=0.0)
    objects, masks, numbers = [], {}, {}
    # numbered in the scene's order, fixed objects included, so a number means the same object on every map
    for number, obj in enumerate(model.objects, start=1):
        numbers[obj.id] = number
        if obj.fixed:
            continue
        frag = object_fragility(results, obj.id)
        shape = object_shape(obj, float(model.room.z_min))
        move = worst_move(results, obj.id, params.design_intensity)
        masks[obj.id] = object_reach(grid, results, obj.id, params.design_intensity)
        adv = object_advice(shape, frag, move, lowest, params.design_intensity)
        objects.append({"number": number, "id": obj.id, "name": obj.name, "shape": dataclasses.asdict(shape),
                        "shape_words": shape.words(), "fragility": frag, "max_move_m": move["m"], "worst_move": move,
                        "reach_area_m2": round(float(masks[obj.id].sum()) * grid.cell ** 2, 2),
                        "landings": landings(results, obj.id), **adv})
    safe = safe_places(grid, list(masks.values()), params)
    return {"objects": objects, "safe": {k: v for k, v in safe.items() if k != "mask"},
            "fixed_objects": [o.id for o in model.objects if o.fixed], "numbers": numbers, "_grid": grid, "_masks": masks,
            "_safe_mask": safe["mask"], "_model": model}


def worst_move(results: list[dict], object_id: str, design_intensity: float) -> dict:
    """The largest move of an object up to the design intensity; if it stayed there, its first move above.

    {"m": metres (any point of it), "intensity": of that run, "above_design": bool}
    """
    rows = sorted(((run_intensity(r), r["objects"][object_id]) for r in results if object_id in r["objects"]),
                  key=lambda t: t[0])
    within = [(o["max_displacement_m"], i) for i, o in rows if i <= design_intensity]
    best = max(within, default=(0.0, None))
    above = best[0] < 0.02
    if above:
        later = [(o["max_displacement_m"], i) for i, o in rows if i > design_intensity and o["moved"]]
        best = later[0] if later else best
    return {"m": round(float(best[0]), 3), "intensity": best[1], "above_design": bool(above and best[1] is not None)}


def rest_check(results: list[dict], target_mm: float = 1.0) -> dict:
    """The runs' rest checks (no excitation before the shake): the worst, and how many exceeded ``target_mm``.

    A run whose objects creep at rest says less about the shaking; the sheet names them."""
    worst = [float(r.get("rest_max_displacement_mm") or 0.0) for r in results]
    return {"worst_mm": round(max(worst, default=0.0), 3), "target_mm": target_mm,
            "runs_above": int(sum(w >= target_mm for w in worst))}


def mitigated_bundle(bundle: Bundle, fix_ids: list[str]) -> Bundle:
    """The bundle with ``fixed: true`` on the named objects (the mitigation rerun's scene)."""
    data = json.loads(bundle.files["scene/scene.json"])
    for o in data["objects"]:
        if o["id"] in fix_ids:
            o["fixed"] = True
    files = dict(bundle.files)
    files["scene/scene.json"] = (json.dumps(data, indent=1) + "\n").encode()
    return Bundle(files=files, records=dict(bundle.records))


def _sweep(bundle, runs, options, cache, engine_kw, say) -> tuple[list[dict], dict]:
    out = run_sweep(runs, bundle, options, cache, progress=say, **engine_kw)
    if out["failed"]:
        raise QuakeError(f"{len(out['failed'])} of {len(runs)} runs failed (the {len(out['results'])} finished ones "
                         f"are kept in {cache}; rerun to retry): " + "; ".join(out["failed"][:3]))
    return [out["results"][r.key] for r in runs], {k: v for k, v in out.items() if k != "results"}


def run_hazard(scene_folder, records: list[str], intensities: list[float], options: SweepOptions, out_dir, *,
               scheduler: str | None = None, workers: int | None = None, serial: bool = False,
               mitigation: bool = True, pdf: bool = True, title: str | None = None,
               zone_params: ZoneParams = ZoneParams(), progress=print) -> dict:
    """All stages (module docstring); returns the hazard summary (also ``HAZARD/hazard.json``)."""
    from .sheet import write_sheet
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    engine_kw = {"scheduler": scheduler, "workers": workers, "serial": serial}
    bundle, runs = plan(scene_folder, records, intensities, options)
    say(f"hazard: {len(bundle.records)} record(s) x {len(intensities)} intensities x {options.repeats} repeat(s) = "
        f"{len(runs)} runs of {Path(scene_folder)} ({bundle.n_bytes / 1e6:.1f} MB of inputs per worker)")
    results, sweep_info = _sweep(bundle, runs, options, out_dir / "runs", engine_kw, say)
    analysis = analyse(bundle, results, zone_params)
    wall = {"sweep": sweep_info["wall_s"]}
    mit = None
    fix = [o["id"] for o in analysis["objects"] if o["mitigate"]]
    if mitigation and fix:
        mb = mitigated_bundle(bundle, fix)
        mb.unpack(out_dir / "mitigation")           # the mitigated scene, for `quake build` of it
        mruns = plan_runs(mb, intensities, options, _code_version())
        say(f"hazard: mitigation rerun with {len(fix)} object(s) fixed: {', '.join(fix)}")
        mresults, minfo = _sweep(mb, mruns, options, out_dir / "mitigation" / "runs", engine_kw, say)
        mit = {"fixed": fix, "analysis": analyse(mb, mresults, zone_params), "sweep": minfo,
               "scene": str(out_dir / "mitigation" / "scene")}
        wall["mitigation_sweep"] = minfo["wall_s"]
    elif mitigation:
        say("hazard: nothing to mitigate (no object is advised to be fixed)")
    summary = {
        "format": HAZARD_FORMAT, "version": HAZARD_VERSION, "scene": str(scene_folder),
        "records": {name: [Path(r).name for r in rels] for name, rels in bundle.records.items()},
        "intensities": intensities, "options": dataclasses.asdict(options), "runs": len(runs),
        "sweep": sweep_info, "design_intensity": zone_params.design_intensity,
        "rest_check": rest_check(results),
        "zone_parameters": dataclasses.asdict(zone_params),
        "objects": analysis["objects"], "safe": analysis["safe"],
        "mitigation": None if mit is None else {
            "fixed": mit["fixed"], "scene": mit["scene"], "sweep": mit["sweep"], "safe": mit["analysis"]["safe"],
            "objects": mit["analysis"]["objects"]},
        "files": {"html": str(out_dir / "hazard.html"), "pdf": str(out_dir / "hazard.pdf") if pdf else None,
                  "json": str(out_dir / "hazard.json"), "runs": str(out_dir / "runs")},
    }
    t = time.perf_counter()
    write_sheet(out_dir, summary, analysis, mit["analysis"] if mit else None, title=title)
    wall["sheet"] = time.perf_counter() - t
    if pdf:
        from .browser import print_pdf
        t = time.perf_counter()
        summary["pdf"] = print_pdf(out_dir / "hazard.html", out_dir / "hazard.pdf",
                                   screenshot=out_dir / "hazard_screenshot.png")
        wall["pdf"] = time.perf_counter() - t
        say(f"hazard: {out_dir / 'hazard.pdf'} ({summary['pdf']['pages']} page(s))")
    wall["total"] = time.perf_counter() - t0
    summary["wall_s"] = wall
    write_json_atomic(out_dir / "hazard.json", json_safe(summary))
    say(f"hazard: done in {wall['total']:.1f} s: open {out_dir / 'hazard.html'}")
    return summary


__all__ = ["run_hazard", "plan", "analyse", "mitigated_bundle", "rest_check", "worst_move", "HAZARD_FORMAT"]
