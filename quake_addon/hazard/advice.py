"""Plain-language advice per object from its fragility curves and its shape.

The rules follow the usual household guidance in Japan (Tokyo Fire
Department, "家具類の転倒・落下・移動防止対策ハンドブック"; Cabinet Office
"地震に備えて"): tall furniture that topples is anchored to the wall; heavy
things kept up high come down low; heavy things that slide get stoppers or
are fixed; nothing that can topple or slide should reach the bed, the desk
or the way out.  Each piece of advice carries the intensity at which it
starts to matter: the onset of the curve it answers (P >= 10 %), as a JMA
class.

Shape comes from the scene model (truth-blind: the reconstruction's
objects): the height and the narrowest width of the collider bounds seen
from above, the height of the base above the floor (an object resting on
another), the mass.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..seismic.jma_intensity import intensity_class
from .zones import DESIGN_INTENSITY

#: an object is "up high" when its base is this far above the floor (it rests on another object)
ELEVATED_M = 0.1
#: tall: anchor it (height, and slenderness height / narrowest width)
TALL_M, SLENDER_RATIO = 1.0, 2.0
#: heavy: a sliding object of this mass hurts and blocks ways out
HEAVY_KG = 15.0


@dataclass(frozen=True)
class Shape:
    height_m: float
    width_m: float          # narrowest width seen from above
    length_m: float         # widest
    base_m: float           # base above the floor
    mass_kg: float

    def words(self) -> str:
        return (f"{self.length_m:.2f} × {self.width_m:.2f} m, {self.height_m:.2f} m tall, {self.mass_kg:.0f} kg"
                + (f", standing {self.base_m:.2f} m above the floor" if self.base_m > ELEVATED_M else ""))


def object_shape(obj, floor_z: float) -> Shape:
    """:class:`Shape` of a scene-model object at its pose."""
    from ..geometry import convex_hull_2d, polygon_min_width
    pts = np.asarray(obj.world_points(), float)
    hull = convex_hull_2d(pts[:, :2])
    width = polygon_min_width(hull) if len(hull) >= 3 else 0.0
    d = hull[:, None, :] - hull[None, :, :] if len(hull) else np.zeros((1, 1, 2))
    length = float(np.sqrt((d ** 2).sum(-1)).max()) if len(hull) else 0.0
    return Shape(height_m=float(pts[:, 2].max() - pts[:, 2].min()), width_m=float(width), length_m=length,
                 base_m=max(0.0, float(pts[:, 2].min() - floor_z)), mass_kg=float(obj.effective_mass))


def _class_words(intensity: float | None) -> str | None:
    return None if intensity is None else intensity_class(intensity)


def _onset(fit: dict, lowest: float) -> float | None:
    """Intensity at which a state starts to matter; a state reached in every run matters from the lowest."""
    if fit.get("reached") == "always":
        return lowest
    return fit.get("onset")


def distance_words(metres: float) -> str:
    return f"{100 * metres:.0f} cm" if metres < 1.0 else f"{metres:.1f} m"


def _move_words(move: dict) -> str:
    at = move.get("intensity")
    where = f" at {at:.1f}" if move.get("above_design") and at is not None else ""
    return f"up to {distance_words(move['m'])}{where}"


def object_advice(shape: Shape, fragility: dict, move: dict, lowest_intensity: float,
                  design_intensity: float = DESIGN_INTENSITY) -> dict:
    """Risk and advice of one object (``move``: :func:`.pipeline.worst_move`).

    Returns {"risk": "topple" | "fall" | "slide" | "none", "onset": intensity the first risk starts (P >= 10 %),
    "onset_class", "overturn_onset" (topple or fall) and "slide_onset" (None: never),
    "advice": [{"kind", "text", "from", "from_class"}], "mitigate": whether the mitigation rerun fixes it}.
    """
    over = [(s, _onset(fragility[s], lowest_intensity)) for s in ("topple", "fall")]
    over = [(s, i) for s, i in over if i is not None]
    over_state, over_on = min(over, key=lambda t: t[1]) if over else (None, None)
    slide_on = _onset(fragility["slide"], lowest_intensity)
    advice: list[dict] = []

    def add(kind, text, intensity):
        advice.append({"kind": kind, "text": text, "from": round(float(intensity), 2),
                       "from_class": intensity_class(intensity)})

    mitigate = False
    if over_on is not None and over_on <= design_intensity:
        mitigate = True
        verb = "fall" if over_state == "fall" else "topple"
        if shape.base_m > ELEVATED_M:
            add("move_low", f"It can {verb} from {shape.base_m:.1f} m up: move it low, or hold it down "
                "(anti-slip gel, a strap).", over_on)
        elif shape.height_m >= TALL_M or shape.height_m >= SLENDER_RATIO * max(shape.width_m, 1e-6):
            add("anchor", "Anchor it to the wall (L-brackets, straps or a tension pole).", over_on)
            add("fall_zone", f"Keep beds, desks and the way out of its fall zone (it moves {_move_words(move)}; "
                "hatched).", over_on)
        else:
            add("put_away", f"It can {verb}: put it away, or hold it down (anti-slip gel), away from seats and "
                "beds.", over_on)
    if slide_on is not None and slide_on <= design_intensity:
        if shape.mass_kg >= HEAVY_KG:
            mitigate = True
            add("stoppers", f"Heavy, slides {_move_words(move)}: stoppers or anti-slip mats under it, or fix it.",
                slide_on)
        elif not mitigate:
            add("slides", f"Slides {_move_words(move)}: keep it off the way out, away from edges.", slide_on)
    if not advice:
        later = [i for i in (over_on, slide_on) if i is not None]
        if later:
            add("later", "Stays in place up to 6+ in these runs; it moves only at stronger shaking.", min(later))
        else:
            advice.append({"kind": "nothing", "text": "Stayed in place in every run of this sweep: nothing to do.",
                           "from": None, "from_class": None})
    firsts = [(s, i) for s, i in ((over_state, over_on), ("slide", slide_on)) if s and i is not None]
    risk, onset = (min(firsts, key=lambda t: t[1]) if firsts else ("none", None))
    return {"risk": risk, "onset": onset, "onset_class": _class_words(onset), "advice": advice,
            "mitigate": mitigate, "overturn_onset": over_on, "slide_onset": slide_on}


__all__ = ["Shape", "object_shape", "object_advice", "ELEVATED_M", "TALL_M", "HEAVY_KG"]
