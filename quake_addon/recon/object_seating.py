"""Seating the reconstructed objects on what holds them (thesis 3.3.6's promise: stable at rest).

Patch extraction (3.3.5) cuts every point within a few centimetres of the floor (and of a
supporting top), so a desk's legs, a chair's casters and a vase's foot end short of the surface
they stand on: built as they are, objects drop a few centimetres when the simulation starts and a
small one can bounce off its support before the quake begins.  Two corrections, both in the
object's own space (poses are a yaw and a translation, so "down" is −Z there too):

- :func:`seat_on_support`: the gap between an object's lowest collider point and its support
  height (0 for the floor, the supporting top's height otherwise) is closed by stretching the
  bottom ``band_m`` of the colliders and of the mesh down onto the surface (a linear fade: the
  lowest points move by the whole gap, points ``band_m`` higher not at all), so legs reach the
  floor and nothing else changes; the points within ``flat_m`` of the lowest land exactly on the
  surface, so the foot is flat and does not rock.  An object that reaches into its support is
  lifted instead (and its foot flattened the same way).
  Gaps over ``max_gap_m`` are left alone and reported (something else is wrong there).
- :func:`add_foot`: a thin box under the object covering its mesh's footprint within
  ``foot_band_m`` of its bottom: what it really stands on, even where the scans saw only one leg
  reach the floor (it would rock onto the others when the simulation starts).
- :func:`add_support_surface`: the supporting object gets a thin box (``thickness_m``) under the
  supported object's footprint, its top at the support height: the supporter's surface there was
  hidden by the very object standing on it, so its mesh and convex parts may have a hole exactly
  where they must hold it.
- :func:`carve_support`: the supporter's box parts give way to what stands on it inside them.  A
  box on a shelf's lowest board lies inside the box of the shelf's patch (the thesis' per-patch
  AABBs fill a shelf's open levels), so the two would start interpenetrating and be thrown apart;
  each box part that overlaps the supported object's collider box, grown by ``clearance_m`` in
  plan and above it, from the support height up, is replaced by the up to six boxes of the part
  around that hole.  :func:`carve_overlaps` does the same for objects neither of which holds the
  other (the larger collider box gives way): a vase inside the per-patch box of a sparse
  neighbour, a chair pushed under a desk's block.

Parameters (:class:`SeatingParams`): ``max_gap_m`` = 0.10, ``band_m`` = 0.05, ``flat_m`` = 0.005,
``foot_band_m`` = 0.25,
``thickness_m`` = 0.02,
``margin_m`` = 0.01 (the support box grows beyond the footprint by this much), ``clearance_m`` = 0.01.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import quat_to_matrix
from ..scene_model import BoxCollider

__all__ = ["SeatingParams", "seat_on_support", "add_foot", "support_top", "add_support_surface", "carve_support",
           "carve_overlaps"]


@dataclasses.dataclass(frozen=True)
class SeatingParams:
    max_gap_m: float = 0.10
    band_m: float = 0.05
    flat_m: float = 0.005
    foot_band_m: float = 0.25
    thickness_m: float = 0.02
    margin_m: float = 0.01
    clearance_m: float = 0.01


def _lowest(parts) -> float:
    lows = []
    for c in parts:
        if isinstance(c, BoxCollider):
            lows.append(c.center[2] - c.size[2] / 2)
        else:
            lows.append(float(np.min(np.asarray(c.points)[:, 2])))
    return min(lows)


def _stretch(z: np.ndarray, lowest: float, gap: float, band: float, flat: float = 0.0) -> np.ndarray:
    """Move heights in [lowest, lowest + band] down by gap x (1 - (z - lowest) / band); those
    within ``flat`` of the lowest land exactly on the surface (a flat foot does not rock)."""
    w = np.clip(1.0 - (z - lowest) / band, 0.0, 1.0)
    out = z - gap * w
    out[z <= lowest + flat] = lowest - gap
    return out


def _stretch_parts(parts, lowest: float, gap: float, band: float, flat: float) -> list:
    out = []
    for c in parts:
        if isinstance(c, BoxCollider):
            bottom, top = c.center[2] - c.size[2] / 2, c.center[2] + c.size[2] / 2
            nb = float(_stretch(np.array([bottom]), lowest, gap, band, flat)[0])
            out.append(dataclasses.replace(c, center=(c.center[0], c.center[1], (nb + top) / 2),
                                           size=(c.size[0], c.size[1], top - nb)))
        else:
            p = np.array(c.points, dtype=np.float64)
            p[:, 2] = _stretch(p[:, 2], lowest, gap, band, flat)
            out.append(dataclasses.replace(c, points=tuple(map(tuple, p))))
    return out


def seat_on_support(model, support_height: float, params: SeatingParams = SeatingParams()) -> dict:
    """Close the gap between the object's bottom and its support (module docstring), in place.

    ``model``: an :class:`~.object_collider.ObjectModel`; ``support_height``: room-frame height of
    the surface it rests on.  Returns what was done: ``gap_m`` (positive: it floated), ``action``.
    """
    h = float(support_height) - float(model.pose.location[2])           # object space
    lowest = _lowest(model.colliders[model.collider_method])
    gap = lowest - h
    if gap < 0:            # reaches into its support: lift it (the pose), then flatten its foot
        loc = np.asarray(model.pose.location, dtype=np.float64) + (0.0, 0.0, -gap)
        model.pose = dataclasses.replace(model.pose, location=tuple(float(v) for v in loc))
        h, action = h - gap, "lifted"
    else:
        action = "stretched"
    if gap > params.max_gap_m:
        return {"gap_m": float(gap), "action": "left (gap too large)"}
    band, flat = max(params.band_m, 1e-3), params.flat_m
    # every collider set and the mesh from its own lowest point (they need not end at the same height)
    model.colliders = {k: _stretch_parts(v, _lowest(v), max(_lowest(v) - h, 0.0), band, flat) if v else v
                       for k, v in model.colliders.items()}
    for name in ("vertices", "closed_vertices"):
        v = np.array(getattr(model, name), dtype=np.float64)
        low = float(v[:, 2].min())
        v[:, 2] = _stretch(v[:, 2], low, max(low - h, 0.0), band, flat)
        setattr(model, name, v)
    return {"gap_m": float(gap), "action": action}


def add_foot(model, support_height: float, params: SeatingParams = SeatingParams()) -> BoxCollider | None:
    """Give a seated object a thin box at its support covering what it stands on, in place.

    The box spans the object-space rectangle of its mesh within ``foot_band_m`` of its bottom and
    is ``thickness_m`` high, its underside on the support.  Why: the parts of a piece of furniture
    that reach the floor are often seen only in part (a desk's far leg, the plinth of a pedestal
    behind a chair), and an object that touches its support at one corner rocks onto the rest
    when the simulation starts; the scanned footprint near the bottom is what it really stands on.
    Returns the box (None when the object has no mesh near its bottom).
    """
    h = float(support_height) - float(model.pose.location[2])
    v = np.asarray(model.closed_vertices, dtype=np.float64)
    low = v[v[:, 2] <= v[:, 2].min() + params.foot_band_m]
    if len(low) < 3:
        return None
    lo, hi = low[:, :2].min(axis=0), low[:, :2].max(axis=0)
    if np.any(hi - lo < 1e-3):
        return None
    box = BoxCollider(center=((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, h + params.thickness_m / 2),
                      size=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), params.thickness_m))
    model.colliders = {k: list(v_) + [box] for k, v_ in model.colliders.items()}
    return box


def support_top(supporter, footprint_room: np.ndarray, bottom: float, reach_m: float = 0.05,
                below_m: float = 0.10) -> float | None:
    """Height (room frame) of the supporter's collider top under a footprint: the highest top of
    its parts that overlap the footprint's box and end no more than ``reach_m`` above ``bottom``
    (the supported object's lowest point) and no more than ``below_m`` below it (a shelf's lower
    board under a box on a higher one is not what holds it); None when no part is there."""
    R = quat_to_matrix(supporter.pose.rotation)
    t = np.asarray(supporter.pose.location, dtype=np.float64)
    lo, hi = footprint_room.min(axis=0), footprint_room.max(axis=0)
    best = None
    for c in supporter.colliders[supporter.collider_method]:
        pts = np.asarray(c.corners() if isinstance(c, BoxCollider) else c.points, dtype=np.float64) @ R.T + t
        plo, phi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        if np.any(phi < lo) or np.any(plo > hi):
            continue
        top = float(pts[:, 2].max())
        if bottom - below_m <= top <= bottom + reach_m and (best is None or top > best):
            best = top
    return best


def add_support_surface(supporter, footprint_room: np.ndarray, support_height: float,
                        params: SeatingParams = SeatingParams()) -> BoxCollider:
    """Add a thin box to every collider set of ``supporter`` under a footprint (room frame, (K, 2))
    with its top at ``support_height``; returns the box (supporter's object space)."""
    R = quat_to_matrix(supporter.pose.rotation)
    t = np.asarray(supporter.pose.location, dtype=np.float64)
    pts = np.column_stack([footprint_room, np.full(len(footprint_room), support_height)])
    local = (pts - t) @ R                                                # room -> object space
    lo, hi = local[:, :2].min(axis=0) - params.margin_m, local[:, :2].max(axis=0) + params.margin_m
    top = float(local[0, 2])
    box = BoxCollider(center=((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, top - params.thickness_m / 2),
                      size=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), params.thickness_m))
    supporter.colliders = {k: list(v) + [box] for k, v in supporter.colliders.items()}
    return box


def _box_minus(lo: np.ndarray, hi: np.ndarray, hlo: np.ndarray, hhi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The axis-aligned box [lo, hi] without [hlo, hhi], as at most six disjoint boxes."""
    if np.any(hhi <= lo) or np.any(hlo >= hi):
        return [(lo, hi)]
    out = []
    lo, hi = lo.copy(), hi.copy()
    for axis in (2, 0, 1):                      # slabs below / above, then left / right, front / back
        if hlo[axis] > lo[axis]:
            b = hi.copy()
            b[axis] = hlo[axis]
            out.append((lo.copy(), b))
            lo[axis] = hlo[axis]
        if hhi[axis] < hi[axis]:
            a = lo.copy()
            a[axis] = hhi[axis]
            out.append((a, hi.copy()))
            hi[axis] = hhi[axis]
    return [(a, b) for a, b in out if np.all(b - a > 1e-4)]


def _room_corners(model) -> np.ndarray:
    """Corners (room frame) of every collider part of ``model``'s own method."""
    R, t = quat_to_matrix(model.pose.rotation), np.asarray(model.pose.location, dtype=np.float64)
    pts = [np.asarray(c.corners() if isinstance(c, BoxCollider) else c.points, dtype=np.float64)
           for c in model.colliders[model.collider_method]]
    return np.vstack(pts) @ R.T + t if pts else np.zeros((0, 3))


def _carve(holder, inner, bottom: float | None, params: SeatingParams) -> int:
    """Replace ``holder``'s box parts overlapping ``inner``'s collider box (grown by
    ``clearance_m``; from ``bottom`` (room frame) up when given) by the boxes around it."""
    corners = _room_corners(inner)
    if len(corners) == 0:
        return 0
    Rs, ts = quat_to_matrix(holder.pose.rotation), np.asarray(holder.pose.location, dtype=np.float64)
    local = (corners - ts) @ Rs                                          # room -> holder space
    g = params.clearance_m
    hlo, hhi = local.min(axis=0) - g, local.max(axis=0) + g
    if bottom is not None:
        hlo[2] = float(bottom) - float(ts[2])
    replaced = 0
    new_sets = {}
    for name, parts in holder.colliders.items():
        out = []
        for c in parts:
            if not isinstance(c, BoxCollider) or not np.allclose(np.abs(c.rotation), (1.0, 0.0, 0.0, 0.0), atol=1e-9):
                out.append(c)
                continue
            ctr, half = np.asarray(c.center, dtype=np.float64), np.asarray(c.size, dtype=np.float64) / 2
            pieces = _box_minus(ctr - half, ctr + half, hlo, hhi)
            if len(pieces) == 1 and np.allclose(pieces[0][0], ctr - half) and np.allclose(pieces[0][1], ctr + half):
                out.append(c)
                continue
            replaced += 1
            out.extend(BoxCollider(center=tuple(float(v) for v in (a + b) / 2), size=tuple(float(v) for v in b - a))
                       for a, b in pieces)
        new_sets[name] = out
    holder.colliders = new_sets
    return replaced


def carve_support(supporter, supported, support_height: float, params: SeatingParams = SeatingParams()) -> int:
    """Remove from the supporter's box parts the room its supported object takes (module
    docstring), from the support height up, in place, in every collider set.  Returns the number
    of parts replaced."""
    return _carve(supporter, supported, support_height, params)


def carve_overlaps(models: dict, related: set, params: SeatingParams = SeatingParams()) -> dict[str, int]:
    """Objects that are neither's support and whose collider boxes overlap (a box inside the
    per-patch box of a sparse neighbour, a chair under a desk's block) would start
    interpenetrating: the one with the larger collider box gives way to the other, its box parts
    replaced by the boxes around the other's (grown by ``clearance_m``).  ``models``: id ->
    model; ``related``: frozensets of ids of supporter and supported.  Returns, per id, the
    number of its parts replaced."""
    ids = sorted(models)
    box = {}
    for i in ids:
        c = _room_corners(models[i])
        if len(c):
            box[i] = (c.min(axis=0), c.max(axis=0))
    out: dict[str, int] = {}
    for k, a in enumerate(ids):
        for b in ids[k + 1:]:
            if a not in box or b not in box or frozenset((a, b)) in related:
                continue
            lo, hi = np.maximum(box[a][0], box[b][0]), np.minimum(box[a][1], box[b][1])
            if np.any(hi - lo <= 0):
                continue
            va, vb = (float(np.prod(box[x][1] - box[x][0])) for x in (a, b))
            holder, inner = (a, b) if (va, a) >= (vb, b) else (b, a)
            n = _carve(models[holder], models[inner], None, params)
            if n:
                out[holder] = out.get(holder, 0) + n
    return out
