"""Where furniture goes in a sweep, and the safe places left: rasters of the room seen from above.

* Reach of an object: the union, over the runs up to a design intensity
  (default the top of class 6+), of the area it swept (the convex hull of
  its corners over the run, :mod:`.runs`), always including where it
  stands.  Toppling bookshelves and sliding desks cover their fall and
  slide zones this way.
* Landing: where it ended in each run (centre and end footprint).
* Safe places: floor cells inside the room that no object stands on or
  reaches, at least ``clearance_m`` from every reach area, in regions with
  room for a crouching person (a disc of ``min_radius_m``).  They are where
  to take cover, as JMA's and Japan's Cabinet Office guidance say: away
  from things that topple, slide or fall.

The grid has ``cell_m`` cells over the room frame's bounding box.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: intensity up to which a place must stay clear to be called safe: the top of class 6+
DESIGN_INTENSITY = 6.49


@dataclass(frozen=True)
class ZoneParams:
    cell_m: float = 0.05
    clearance_m: float = 0.2          # kept from every reach area (things bounce, the grid is coarse)
    min_radius_m: float = 0.35        # a crouching adult covers about 0.7 m x 0.7 m
    design_intensity: float = DESIGN_INTENSITY


class RoomGrid:
    """Cell centres over the room frame's bounding box and the mask of cells inside the room."""

    def __init__(self, frame, cell_m: float):
        from ..geometry import points_in_polygon
        self.frame = np.asarray(frame, float)
        self.cell = float(cell_m)
        lo, hi = self.frame.min(axis=0), self.frame.max(axis=0)
        self.xs = np.arange(lo[0] + self.cell / 2, hi[0], self.cell)
        self.ys = np.arange(lo[1] + self.cell / 2, hi[1], self.cell)
        gx, gy = np.meshgrid(self.xs, self.ys)
        self.centres = np.stack([gx.ravel(), gy.ravel()], axis=1)
        self.shape = gx.shape
        self.inside = points_in_polygon(self.centres, self.frame).reshape(self.shape)
        self.extent = (lo[0], lo[0] + len(self.xs) * self.cell, lo[1], lo[1] + len(self.ys) * self.cell)

    def polygon_mask(self, polygon) -> np.ndarray:
        from ..geometry import points_in_polygon
        p = np.asarray(polygon, float)
        if len(p) < 3:
            return np.zeros(self.shape, bool)
        lo, hi = p.min(axis=0), p.max(axis=0)
        near = ((self.centres >= lo - self.cell) & (self.centres <= hi + self.cell)).all(axis=1)
        m = np.zeros(len(self.centres), bool)
        m[near] = points_in_polygon(self.centres[near], p)
        # a sliver thinner than a cell still marks the cells it passes through
        ij = ((p - [self.extent[0], self.extent[2]]) / self.cell).astype(int)
        mask = m.reshape(self.shape)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < self.shape[0])
        mask[ij[ok, 1], ij[ok, 0]] = True
        return mask


def object_reach(grid: RoomGrid, runs: list[dict], object_id: str, design_intensity: float) -> np.ndarray:
    """Cells the object stands on or reaches in the runs up to ``design_intensity`` (module docstring)."""
    mask = np.zeros(grid.shape, bool)
    for r in runs:
        o = r["objects"].get(object_id)
        if o is None:
            continue
        mask |= grid.polygon_mask(o["footprint_start"])
        if o["moved"] and run_intensity(r) <= design_intensity:
            mask |= grid.polygon_mask(o["swept"])
    return mask


def run_intensity(r: dict) -> float:
    """The intensity a run reached (its target where a result lacks it)."""
    return float(r["achieved_intensity"] if r.get("achieved_intensity") is not None else r["intensity"])


def landings(runs: list[dict], object_id: str) -> list[dict]:
    """Where the object ended in each run it moved in: {"xy", "intensity", "toppled", "fell", "slid"}."""
    out = []
    for r in runs:
        o = r["objects"].get(object_id)
        if o is not None and o["moved"]:
            out.append({"xy": o["final_xy"], "intensity": run_intensity(r), "toppled": o["toppled"], "fell": o["fell"],
                        "slid": o["slid"]})
    return out


def safe_places(grid: RoomGrid, reach_masks: list[np.ndarray], params: ZoneParams, max_places: int = 4) -> dict:
    """Safe cells and the largest safe regions, each with its centre (the deepest point) and area."""
    from scipy import ndimage
    danger = np.zeros(grid.shape, bool)
    for m in reach_masks:
        danger |= m
    # distance (m) of each cell from danger and from outside the room
    free = grid.inside & ~danger
    d_danger = ndimage.distance_transform_edt(~danger) * grid.cell if danger.any() else np.full(grid.shape, np.inf)
    # padded: the grid is the room's bounding box, so a rectangular room has no outside cell to measure from
    d_wall = ndimage.distance_transform_edt(np.pad(grid.inside, 1))[1:-1, 1:-1] * grid.cell
    clear = free & (d_danger >= params.clearance_m)
    # regions holding a disc of min_radius_m clear of danger + clearance and inside the room
    room_for = np.minimum(d_danger - params.clearance_m, d_wall)
    core = clear & (room_for >= params.min_radius_m)
    labels, n = ndimage.label(clear)
    places = []
    for lab in range(1, n + 1):
        region = labels == lab
        if not (core & region).any():
            continue
        depth = np.where(region, room_for, -np.inf)
        k = int(np.argmax(depth))
        places.append({"centre": [round(float(v), 3) for v in grid.centres[k]],
                       "area_m2": round(float(region.sum()) * grid.cell ** 2, 2),
                       "room_for_m": round(float(depth.ravel()[k]), 2), "label_index": lab})
    places.sort(key=lambda p: -p["area_m2"])
    places = places[:max_places]
    keep = np.isin(labels, [p.pop("label_index") for p in places])
    for i, p in enumerate(places):
        p["name"] = "ABCDEFGH"[i]
    room_area = float(grid.inside.sum()) * grid.cell ** 2
    return {"mask": keep, "places": places, "safe_area_m2": round(float(keep.sum()) * grid.cell ** 2, 2),
            "danger_area_m2": round(float((danger & grid.inside).sum()) * grid.cell ** 2, 2),
            "room_area_m2": round(room_area, 2)}


__all__ = ["RoomGrid", "ZoneParams", "object_reach", "landings", "safe_places", "run_intensity", "DESIGN_INTENSITY"]
