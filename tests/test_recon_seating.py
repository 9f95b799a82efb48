"""Seating reconstructed objects on what holds them (recon/object_seating.py): the supporter's box
parts give way to what stands inside them (a box on a shelf's lower board inside the shelf's
per-patch AABB), and the support height under a box is the board under it, not a lower one."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from quake_addon.geometry import quat_about_z
from quake_addon.recon.object_seating import SeatingParams, carve_support, support_top
from quake_addon.scene_model import BoxCollider, Pose


def _model(parts, location=(0.0, 0.0, 0.0), yaw=0.0):
    return SimpleNamespace(pose=Pose(location=location, rotation=tuple(quat_about_z(yaw))),
                           colliders={"aabb_union": list(parts), "convex_parts": list(parts)},
                           collider_method="aabb_union")


def _bounds(c: BoxCollider, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    from quake_addon.geometry import quat_to_matrix
    w = c.corners() @ quat_to_matrix(pose.rotation).T + np.asarray(pose.location)
    return w.min(axis=0), w.max(axis=0)


def _overlap(a, b) -> float:
    return float(np.prod(np.clip(np.minimum(a[1], b[1]) - np.maximum(a[0], b[0]), 0.0, None)))


def test_a_shelf_box_gives_way_to_the_box_standing_inside_it():
    # the shelf (object space centred at its foot) as one solid box, the room-frame box inside it
    shelf = _model([BoxCollider(center=(0.0, 0.0, 0.9), size=(0.9, 0.4, 1.8)),
                    BoxCollider(center=(0.0, 0.0, 2.5), size=(0.1, 0.1, 0.1))], location=(0.8, 2.27, 0.0))
    box = _model([BoxCollider(center=(0.0, 0.0, 0.15), size=(0.4, 0.3, 0.3))], location=(0.65, 2.27, 0.12),
                 yaw=np.radians(20.0))
    hole_lo, hole_hi = np.array([np.inf] * 3), np.array([-np.inf] * 3)
    for c in box.colliders["aabb_union"]:
        lo, hi = _bounds(c, box.pose)
        hole_lo, hole_hi = np.minimum(hole_lo, lo), np.maximum(hole_hi, hi)
    p = SeatingParams()
    before = sum(float(np.prod(c.size)) for c in shelf.colliders["aabb_union"])
    assert carve_support(shelf, box, 0.12, p) == 2                     # the big part, in both collider sets
    for name, parts in shelf.colliders.items():
        boxes = [_bounds(c, shelf.pose) for c in parts]
        assert all(_overlap(b, (hole_lo, hole_hi)) < 1e-9 for b in boxes), name
        # the rest of the shelf is kept: the old part minus the hole (grown by the clearance in plan
        # and above), and nothing outside the old part
        g = p.clearance_m
        hole = (hole_lo - (g, g, 0.0), hole_hi + g)
        old = (np.array([0.35, 2.07, 0.0]), np.array([1.25, 2.47, 1.8]))
        kept = sum(float(np.prod(c.size)) for c in parts)
        assert abs(kept - (before - _overlap(old, hole))) < 1e-9
        inner = [b for b in boxes if b[1][2] <= 1.8 + 1e-9]
        assert all(np.all(b[0] >= old[0] - 1e-9) and np.all(b[1] <= old[1] + 1e-9) for b in inner)
        assert any(abs(b[1][2] - 2.55) < 1e-9 for b in boxes)          # the other part untouched


def test_nothing_is_carved_from_a_desk_under_a_vase_on_its_top():
    desk = _model([BoxCollider(center=(0.0, 0.0, 0.36), size=(1.0, 0.6, 0.72))], location=(1.5, 1.3, 0.0))
    vase = _model([BoxCollider(center=(0.0, 0.0, 0.1), size=(0.1, 0.1, 0.2))], location=(1.6, 1.3, 0.72))
    assert carve_support(desk, vase, 0.72) == 0
    assert len(desk.colliders["aabb_union"]) == 1


def test_support_top_is_the_board_under_the_box_not_a_lower_one():
    # a shelf of two boards' patches (tops 0.12 and 0.68) and its whole-shelf box
    shelf = _model([BoxCollider(center=(0.0, 0.0, 0.11), size=(0.84, 0.4, 0.02)),
                    BoxCollider(center=(0.0, 0.0, 0.67), size=(0.84, 0.4, 0.02)),
                    BoxCollider(center=(0.0, 0.0, 0.9), size=(0.9, 0.4, 1.8))], location=(0.2, 1.0, 0.0))
    foot = np.array([[0.05, 0.85], [0.35, 0.85], [0.35, 1.15], [0.05, 1.15]])
    assert abs(support_top(shelf, foot, 0.70) - 0.68) < 1e-9
    # the board under the box unseen: the lower board is not what holds it
    shelf.colliders["aabb_union"].pop(1)
    assert support_top(shelf, foot, 0.70, below_m=0.10) is None
    assert abs(support_top(shelf, foot, 0.70, below_m=1.0) - 0.12) < 1e-9


def test_neighbours_that_overlap_give_way_the_larger_box_to_the_smaller():
    from quake_addon.recon.object_seating import carve_overlaps
    # a sparse patch's box on a bookshelf's top and the vase standing inside it, both held by the
    # bookshelf: they would start interpenetrating and be thrown apart
    junk = _model([BoxCollider(center=(0.0, 0.0, 0.18), size=(0.7, 0.2, 0.37))], location=(0.18, 2.35, 1.8),
                  yaw=np.radians(90.0))
    vase = _model([BoxCollider(center=(0.0, 0.0, 0.15), size=(0.1, 0.1, 0.3))], location=(0.16, 2.3, 1.8))
    shelf = _model([BoxCollider(center=(0.0, 0.0, 0.9), size=(0.3, 0.9, 1.8))], location=(0.17, 2.3, 0.0))
    models = {"shelf": shelf, "junk": junk, "vase": vase}
    related = {frozenset(("shelf", "junk")), frozenset(("shelf", "vase"))}
    assert carve_overlaps(models, related) == {"junk": 2}             # both collider sets of the larger one
    v = _bounds(vase.colliders["aabb_union"][0], vase.pose)
    assert all(_overlap(_bounds(c, junk.pose), v) < 1e-12 for c in junk.colliders["aabb_union"])
    assert len(vase.colliders["aabb_union"]) == 1 and len(shelf.colliders["aabb_union"]) == 1
    assert carve_overlaps(models, related) == {}                      # nothing left to do
