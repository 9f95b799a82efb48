"""Preset rooms modelled on the thesis' four scanned scenes (3.3.9, Tables 3.4 and 3.5).

========  =====  =================  ==========================  ================================
preset    like   size               ceiling lights              contents
========  =====  =================  ==========================  ================================
office    un1    7 x 4 m, 2.7 m     4 long fluorescent panels   4 desks, 2 monitors, 2 office
                                                                chairs, 2 chairs, 2 bookshelves
                                                                (3 ornaments on them), cabinet,
                                                                box, box stack; 15 scan spots
storage   re1    3.5 x 2.5 m, 2.4   1 circular                  2 steel shelves with boxes, box
                                                                stack, boxes; 5 spots
bedroom   re2    3.5 x 2.5 m, 2.4   0 (sunlit window)           bed, desk, chair, wardrobe, box;
                                                                5 spots
dining    re3    L 6 x 3 m, 2.4     2 circular + 3 bright wall  table, 4 chairs, cabinet, fridge,
                                    patches (false lights)      box, vase; 7 spots
tiny      -      2.5 x 2 m, 2.4     1 circular                  desk, box, ornament; 2 spots
========  =====  =================  ==========================  ================================

Every preset is a plain room-spec document (``preset_document``), so it can
be saved, edited and loaded like any other spec.  Wall numbering for the
rectangles: 0 south (y = 0), 1 east (x = w), 2 north (y = d), 3 west (x = 0).
"""
from __future__ import annotations

import copy

from .roomspec import FORMAT, VERSION, RoomSpec, parse_room_spec


def _doc(name, description, footprint, height, furniture, spots, **extra) -> dict:
    d = {"format": FORMAT, "version": VERSION, "name": name, "description": description, "seed": 1,
         "footprint": footprint, "height": height, "furniture": furniture, "spots": spots}
    d.update(extra)
    return d


_OFFICE = _doc(
    "office", "University office like the thesis' un1: 7 x 4 m, four long fluorescent panels, "
              "desks with monitors, chairs, bookshelves with books and ornaments, a cabinet, boxes.",
    {"rectangle": [7.0, 4.0]}, 2.7,
    [
        {"type": "desk", "id": "desk_1", "x": 1.0, "y": 3.65},
        {"type": "desk", "id": "desk_2", "x": 2.4, "y": 3.65, "params": {"pedestal": False}},
        {"type": "desk", "id": "desk_3", "x": 4.2, "y": 2.31, "yaw_deg": 180},
        {"type": "desk", "id": "desk_4", "x": 4.2, "y": 1.69},
        {"type": "monitor", "id": "monitor_1", "x": 1.0, "y": 3.75, "on": "desk_1"},
        {"type": "monitor", "id": "monitor_2", "x": 4.0, "y": 1.8, "on": "desk_4"},
        {"type": "office_chair", "id": "office_chair_1", "x": 1.0, "y": 2.95, "yaw_deg": 180},
        {"type": "office_chair", "id": "office_chair_2", "x": 4.2, "y": 1.0, "yaw_deg": 180,
         "colour": [0.25, 0.06, 0.05]},
        {"type": "chair", "id": "chair_1", "x": 4.0, "y": 2.95},
        {"type": "chair", "id": "chair_2", "x": 2.4, "y": 2.95, "yaw_deg": 180},
        {"type": "bookshelf", "id": "bookshelf_1", "x": 0.17, "y": 1.2, "yaw_deg": 90},
        {"type": "bookshelf", "id": "bookshelf_2", "x": 0.17, "y": 2.3, "yaw_deg": 90,
         "params": {"book_fill": [0.7, 0.6, 0.5, 0.4, 0.2]}, "colour": [0.3, 0.2, 0.12]},
        {"type": "ornament", "id": "vase_1", "x": 0.17, "y": 1.25, "on": "bookshelf_1", "level": 3},
        {"type": "ornament", "id": "figure_1", "x": 0.15, "y": 1.45, "on": "bookshelf_1", "level": 4,
         "params": {"shape": "figure", "radius": 0.03, "height": 0.22, "top_ratio": 0.5},
         "colour": [0.7, 0.55, 0.3], "density": 1200},
        {"type": "ornament", "id": "vase_2", "x": 0.17, "y": 2.3, "on": "bookshelf_2",
         "params": {"radius": 0.05, "height": 0.3}, "colour": [0.2, 0.35, 0.6]},
        {"type": "cabinet", "id": "cabinet_1", "x": 6.755, "y": 3.4, "yaw_deg": -90},
        {"type": "box", "id": "box_1", "x": 6.75, "y": 3.4, "on": "cabinet_1", "yaw_deg": 80,
         "params": {"width": 0.45, "depth": 0.35, "height": 0.25}},
        {"type": "box_stack", "id": "box_stack_1", "x": 6.4, "y": 0.4},
    ],
    [[0.9, 0.7], [2.2, 0.6], [3.3, 0.5], [5.2, 0.6], [6.2, 1.4], [0.9, 1.75], [2.3, 1.7],
     [3.15, 2.0], [5.3, 2.0], [6.1, 2.6], [1.75, 2.55], [3.2, 3.3], [5.3, 3.3], [4.8, 0.9],
     [2.7, 2.45]],
    lights=[{"type": "panel", "x": x, "y": y, "width": 0.3, "length": 1.2, "power": 45.0}
            for x in (2.0, 5.0) for y in (1.2, 2.8)],
    windows=[{"wall": 1, "offset": 0.9, "width": 1.4, "height": 1.3, "sill": 0.9}],
    recesses=[{"wall": 0, "offset": 0.3, "width": 0.9, "height": 2.05, "sill": 0.0, "depth": 0.15}],
    materials={"floor": {"colour": [0.35, 0.36, 0.38], "ir_reflectance": 0.45,
                         "texture": {"kind": "checker", "scale": 0.5, "contrast": 0.12}}},
)

_STORAGE = _doc(
    "storage", "Residential storage room like re1: 3.5 x 2.5 m, one circular light, steel shelves "
               "with boxes.",
    {"rectangle": [3.5, 2.5]}, 2.4,
    [
        {"type": "shelf", "id": "shelf_1", "x": 0.8, "y": 2.27},
        {"type": "shelf", "id": "shelf_2", "x": 0.22, "y": 1.0, "yaw_deg": 90},
        {"type": "box", "id": "box_1", "x": 0.65, "y": 2.27, "on": "shelf_1", "level": 0},
        {"type": "box", "id": "box_2", "x": 1.0, "y": 2.27, "on": "shelf_1", "level": 2,
         "params": {"width": 0.3, "depth": 0.3, "height": 0.25}},
        {"type": "box", "id": "box_3", "x": 0.22, "y": 0.8, "on": "shelf_2", "level": 1, "yaw_deg": 90},
        {"type": "box", "id": "box_4", "x": 0.22, "y": 1.2, "on": "shelf_2", "level": 3, "yaw_deg": 85,
         "params": {"width": 0.35, "depth": 0.3, "height": 0.2}},
        {"type": "box_stack", "id": "box_stack_1", "x": 3.05, "y": 2.1},
        {"type": "box", "id": "box_5", "x": 3.1, "y": 0.3, "params": {"width": 0.5, "depth": 0.4,
                                                                      "height": 0.4}},
        {"type": "box", "id": "box_6", "x": 3.1, "y": 0.3, "on": "box_5", "yaw_deg": 15},
    ],
    [[1.7, 1.2], [2.5, 0.8], [1.2, 0.5], [2.4, 1.9], [1.2, 1.5]],
    lights=[{"type": "circular", "x": 1.75, "y": 1.25, "radius": 0.2, "power": 60.0}],
    materials={"floor": {"colour": [0.5, 0.45, 0.38], "ir_reflectance": 0.5,
                         "texture": {"kind": "noise", "scale": 0.1, "contrast": 0.15}}},
)

_BEDROOM = _doc(
    "bedroom", "Residential bedroom like re2: 3.5 x 2.5 m, no ceiling light, lit by the sun through "
               "a curtained window; bed, desk, chair, wardrobe.",
    {"rectangle": [3.5, 2.5]}, 2.4,
    [
        {"type": "bed", "id": "bed_1", "x": 2.98, "y": 1.02, "params": {"width": 1.0, "length": 2.0}},
        {"type": "desk", "id": "desk_1", "x": 0.7, "y": 2.17, "params": {"width": 1.0, "depth": 0.6}},
        {"type": "chair", "id": "chair_1", "x": 0.7, "y": 1.55, "yaw_deg": 180},
        {"type": "wardrobe", "id": "wardrobe_1", "x": 0.32, "y": 0.6, "yaw_deg": 90},
        {"type": "box", "id": "box_1", "x": 1.9, "y": 2.3, "params": {"width": 0.35, "depth": 0.3,
                                                                      "height": 0.3}},
        {"type": "ornament", "id": "figure_1", "x": 0.35, "y": 2.25, "on": "desk_1",
         "params": {"shape": "figure", "radius": 0.03, "height": 0.2}, "colour": [0.8, 0.8, 0.75]},
    ],
    [[1.4, 1.0], [1.9, 1.6], [1.2, 0.4], [1.6, 2.05], [2.2, 0.35]],
    windows=[{"wall": 1, "offset": 0.25, "width": 1.5, "height": 1.3, "sill": 0.8,
              "pane": {"colour": [1.0, 0.95, 0.82], "ir_reflectance": 0.3}}],
    materials={"walls": {"colour": [0.85, 0.8, 0.7], "ir_reflectance": 0.8},
               "floor": {"colour": [0.55, 0.4, 0.25], "ir_reflectance": 0.55,
                         "texture": {"kind": "wood", "scale": 0.05, "contrast": 0.3}}},
)

_DINING = _doc(
    "dining", "Residential dining room and kitchen like re3: L-shaped, 6 x 3 m, two circular lights "
              "and bright wall patches the light detector may take for lights.",
    {"l_shape": {"size": [6.0, 3.0], "notch": [2.5, 1.2]}}, 2.4,
    [
        {"type": "table", "id": "table_1", "x": 1.6, "y": 1.5},
        {"type": "chair", "id": "chair_1", "x": 1.2, "y": 0.85, "yaw_deg": 180},
        {"type": "chair", "id": "chair_2", "x": 2.0, "y": 0.85, "yaw_deg": 180},
        {"type": "chair", "id": "chair_3", "x": 1.2, "y": 2.15},
        {"type": "chair", "id": "chair_4", "x": 2.0, "y": 2.15},
        {"type": "cabinet", "id": "cabinet_1", "x": 0.25, "y": 2.3, "yaw_deg": 90,
         "params": {"width": 0.9, "depth": 0.45, "height": 1.2}, "colour": [0.6, 0.45, 0.3]},
        {"type": "ornament", "id": "vase_1", "x": 0.25, "y": 2.1, "on": "cabinet_1"},
        {"type": "fridge", "id": "fridge_1", "x": 5.6, "y": 0.4, "yaw_deg": -90},
        {"type": "cabinet", "id": "kitchen_cabinet", "x": 4.4, "y": 0.25, "yaw_deg": 180,
         "params": {"width": 1.6, "depth": 0.45, "height": 0.9}, "colour": [0.85, 0.85, 0.8]},
        {"type": "box", "id": "box_1", "x": 4.1, "y": 0.25, "on": "kitchen_cabinet",
         "params": {"width": 0.3, "depth": 0.25, "height": 0.2}},
    ],
    [[2.9, 1.0], [4.5, 1.1], [1.6, 0.35], [0.6, 1.35], [2.8, 2.3], [1.6, 2.7], [5.4, 1.3]],
    lights=[{"type": "circular", "x": 1.6, "y": 1.5, "radius": 0.25, "power": 60.0},
            {"type": "circular", "x": 4.6, "y": 0.9, "radius": 0.2, "power": 50.0}],
    wall_patches=[{"wall": 5, "offset": 0.8, "width": 0.6, "height": 0.4, "sill": 1.9},
                  {"wall": 0, "offset": 2.6, "width": 0.5, "height": 0.35, "sill": 2.0},
                  {"wall": 4, "offset": 0.3, "width": 0.7, "height": 0.3, "sill": 2.05}],
    windows=[{"wall": 4, "offset": 1.4, "width": 1.2, "height": 1.0, "sill": 1.0, "pane_emissive": True}],
)

_TINY = _doc(
    "tiny", "A tiny test room: 2.5 x 2 m, one light, a desk with an ornament, a box; two spots.",
    {"rectangle": [2.5, 2.0]}, 2.4,
    [
        {"type": "desk", "id": "desk_1", "x": 0.9, "y": 1.65},
        {"type": "ornament", "id": "vase_1", "x": 0.6, "y": 1.7, "on": "desk_1"},
        {"type": "box", "id": "box_1", "x": 2.1, "y": 0.35},
    ],
    [[1.0, 0.8], [1.9, 1.2]],
    lights=[{"type": "circular", "x": 1.25, "y": 1.0, "radius": 0.18, "power": 40.0}],
)

_PRESETS = {"office": _OFFICE, "storage": _STORAGE, "bedroom": _BEDROOM, "dining": _DINING, "tiny": _TINY}


def preset_names() -> list[str]:
    return list(_PRESETS)


def preset_document(name: str) -> dict:
    """The preset's room-spec document (a fresh copy to edit)."""
    if name not in _PRESETS:
        raise KeyError(f"unknown room preset {name!r}; presets: {', '.join(_PRESETS)}")
    return copy.deepcopy(_PRESETS[name])


def preset_spec(name: str, *, seed: int | None = None) -> RoomSpec:
    """The validated RoomSpec of a preset (``seed`` overrides the preset's)."""
    doc = preset_document(name)
    if seed is not None:
        doc["seed"] = seed
    return parse_room_spec(doc, f"<preset {name}>")
