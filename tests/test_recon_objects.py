"""Objects from scans (thesis 3.3.5 patch extraction, 3.3.6 stability linking).

Synthetic rooms for the mechanics (mesh refinement and deformation, Euclidean clustering, the
resting cut, linking a desk top seen alone with legs seen from elsewhere), PCL's real scans for the
clustering (the cluster-extraction tutorial's table: five clusters; the stereo mug scan), and the
small preprocessed tiny room of recon_fixtures end to end: three scans -> patches -> objects,
compared with the room's truth through quake_addon.recon.evaluation only.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT
from quake_addon.preprocess.point_cloud import read_point_cloud
from quake_addon.recon import evaluation
from quake_addon.recon.patch_extraction import (Patch, PatchParams, deform_room_mesh, euclidean_clusters,
                                                extract_patches, horizontal_surfaces, room_mesh, scan_patches)
from quake_addon.recon.stability_linking import LinkParams, centre_of_mass, is_stable, link_patches

SCANS = ROOT / "tests" / "data" / "scans"
TRUTH_NAMES = ("pose_truth", "world_from_base", "cloud_world", "room.json", "labels.npz", "truth/")


def box_iou_3d(lo_a, hi_a, lo_b, hi_b) -> float:
    """Intersection over union of two axis-aligned boxes."""
    lo = np.maximum(lo_a, lo_b)
    hi = np.minimum(hi_a, hi_b)
    inter = float(np.prod(np.clip(hi - lo, 0.0, None)))
    union = float(np.prod(np.asarray(hi_a) - lo_a) + np.prod(np.asarray(hi_b) - lo_b)) - inter
    return inter / union if union > 0 else 0.0


def ransac_plane(points, threshold, iterations, rng):
    """Inliers (bool) of the plane with most points within ``threshold`` (seeded, like PCL's SAC)."""
    best, best_n = None, -1
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        inl = np.abs((points - a) @ (n / norm)) <= threshold
        if inl.sum() > best_n:
            best, best_n = inl, int(inl.sum())
    return best


# ------------------------------------------------------------------------------ synthetic rooms
ROOM = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 2.5], [0.0, 2.5]])
HEIGHT = 2.4


def _grid(x0, x1, y0, y1, step):
    gx, gy = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step))
    return gx.ravel(), gy.ravel()


def _plane(axis, value, a0, a1, b0, b1, step, normal):
    """Points on an axis-aligned rectangle with constant ``normal``."""
    u, v = _grid(a0, a1, b0, b1, step)
    w = np.full(len(u), float(value))
    pts = {"x": np.column_stack([w, u, v]), "y": np.column_stack([u, w, v]), "z": np.column_stack([u, v, w])}[axis]
    return pts, np.tile(np.asarray(normal, float), (len(pts), 1))


def _box(lo, hi, step, faces="all"):
    """Points on the faces of a box (outward normals), bottom excluded."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    parts = [_plane("z", z1, x0, x1, y0, y1, step, (0, 0, 1)),
             _plane("x", x0, y0, y1, z0, z1, step, (-1, 0, 0)), _plane("x", x1, y0, y1, z0, z1, step, (1, 0, 0)),
             _plane("y", y0, x0, x1, z0, z1, step, (0, -1, 0)), _plane("y", y1, x0, x1, z0, z1, step, (0, 1, 0))]
    if faces != "all":
        parts = [parts[i] for i in faces]
    return np.vstack([p for p, _ in parts]), np.vstack([n for _, n in parts])


def _room_shell(step=0.04, shift_x0=0.0):
    """Floor, ceiling and walls of ROOM (the wall x = 0 moved by ``shift_x0``), normals inwards."""
    parts = [_plane("z", 0.0, 0, 3, 0, 2.5, step, (0, 0, 1)), _plane("z", HEIGHT, 0, 3, 0, 2.5, step, (0, 0, -1)),
             _plane("x", shift_x0, 0, 2.5, 0, HEIGHT, step, (1, 0, 0)),
             _plane("x", 3.0, 0, 2.5, 0, HEIGHT, step, (-1, 0, 0)),
             _plane("y", 0.0, 0, 3, 0, HEIGHT, step, (0, 1, 0)), _plane("y", 2.5, 0, 3, 0, HEIGHT, step, (0, -1, 0))]
    return np.vstack([p for p, _ in parts]), np.vstack([n for _, n in parts])


def _desk(step=0.01, top=True, legs=True, x0=1.0, y0=1.0):
    """A 1.0 x 0.6 m desk, top at 0.72 (3 cm thick), 5 cm legs at the corners."""
    parts = []
    if top:
        parts.append(_box((x0, y0, 0.69), (x0 + 1.0, y0 + 0.6, 0.72), step))
    if legs:
        for lx in (x0, x0 + 0.95):
            for ly in (y0, y0 + 0.55):
                parts.append(_box((lx, ly, 0.0), (lx + 0.05, ly + 0.05, 0.69), step, faces=(1, 2, 3, 4)))
    return np.vstack([p for p, _ in parts]), np.vstack([n for _, n in parts])


def _patch(points, normals, scan, index=0):
    p = Patch(scan=scan, index=index, points=np.asarray(points, float), normals=np.asarray(normals, np.float32),
              colours=None)
    p.surfaces = horizontal_surfaces(p.points, p.normals)[0]
    return p


# ----------------------------------------------------------------------------- 3.3.5 mechanics
def test_room_mesh_is_refined_conforming_and_faces_inwards():
    v, f, part = room_mesh(ROOM, HEIGHT, 0.25)
    e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=2)
    assert e.max() <= 0.25 + 1e-9
    edges = np.sort(np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert np.all(count == 2)                                      # closed, no T-junctions
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    inward = np.array([1.5, 1.25, HEIGHT / 2]) - v[f].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", n, inward) > 0)
    assert set(np.unique(part)) == {0, 1, 2}


def test_deformation_follows_a_moved_wall_and_J_decreases():
    pts, nrm = _room_shell(shift_x0=0.04)                         # the real wall is 4 cm inside the frame
    v, f, part = room_mesh(ROOM, HEIGHT, 0.25)
    vd, J = deform_room_mesh(v, f, pts, PatchParams(), normals=nrm)
    assert len(J) > 5 and np.all(np.diff(J) <= 1e-12) and J[-1] < 0.5 * J[0]
    on_wall = np.abs(v[:, 0]) < 1e-9
    middle = on_wall & (v[:, 1] > 0.3) & (v[:, 1] < 2.2) & (v[:, 2] > 0.3) & (v[:, 2] < HEIGHT - 0.3)
    assert np.median(vd[middle, 0]) == pytest.approx(0.04, abs=0.01)
    far = np.abs(v[:, 0] - 3.0) < 1e-9
    assert np.max(np.abs(vd[far, 0] - 3.0)) < 0.01                # the other walls stay


def test_furniture_does_not_drag_the_walls():
    room, rn = _room_shell()
    box, bn = _box((0.06, 1.0, 0.0), (0.66, 2.0, 2.0), 0.02)     # a wardrobe 6 cm from the wall x = 0
    v, f, _ = room_mesh(ROOM, HEIGHT, 0.25)
    vd, J = deform_room_mesh(v, f, np.vstack([room, box]), PatchParams(), normals=np.vstack([rn, bn]))
    assert np.max(np.linalg.norm(vd - v, axis=1)) < 0.03


def test_euclidean_clusters_is_pcls_definition_with_deterministic_labels():
    line = lambda x0, n, step: np.column_stack([x0 + step * np.arange(n), np.zeros(n), np.zeros(n)])  # noqa: E731
    pts = np.vstack([line(0.0, 150, 0.0199),            # one chain (every gap < 2 cm)
                     line(10.0, 200, 0.0199),           # the largest
                     line(20.0, 60, 0.0199), line(20.0 + 59 * 0.0199 + 0.0201, 60, 0.0199),  # gap just over 2 cm
                     line(30.0, 150, 0.0199)])          # same size as the first: later index, later label
    lab = euclidean_clusters(pts, 0.02, 100)
    assert lab[150] == 0 and lab[0] == 1 and lab[-1] == 2    # by size, then first index
    assert np.all(lab[350:470] == -1)                     # two chains of 60: below min_points
    assert len(set(lab[lab >= 0])) == 3
    assert np.all(euclidean_clusters(pts, 0.0202, 100)[350:470] == 3)   # joined at a larger tolerance


def test_touching_pieces_are_cut_at_a_gap_in_plan():
    """Two desk tops side by side whose 2 cm gap holds a few stray points (mixed pixels) make one
    Euclidean cluster; in plan the gap is a narrow window with few points between dense flanks:
    the cluster is cut there, and a single top (no gap) is not cut."""
    from quake_addon.recon.patch_extraction import _split_at_valleys
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0.0, 1.2, 6000), rng.uniform(0.00, 0.60, 6000), np.full(6000, 0.72)])
    b = np.column_stack([rng.uniform(0.0, 1.2, 6000), rng.uniform(0.62, 1.22, 6000), np.full(6000, 0.72)])
    bridge = np.column_stack([rng.uniform(0.0, 1.2, 20), rng.uniform(0.60, 0.62, 20), np.full(20, 0.72)])
    pts = np.vstack([a, b, bridge])
    params = PatchParams()
    lab = euclidean_clusters(pts, 0.02, 100)
    assert lab.max() == 0                                   # one cluster through the bridge

    def recluster(sel, axis, at):
        def keep(pr):
            return (pts[sel[pr[:, 0]], axis] - at) * (pts[sel[pr[:, 1]], axis] - at) >= 0
        return euclidean_clusters(pts[sel], 0.02, 1, keep_pairs=keep)

    cut = _split_at_valleys(pts, lab, params, recluster)
    assert cut.max() == 1
    ya, yb = pts[cut == 0, 1], pts[cut == 1, 1]
    assert (ya.max() <= 0.62 and yb.min() >= 0.60) or (yb.max() <= 0.62 and ya.min() >= 0.60)
    assert min(len(ya), len(yb)) >= 6000
    one = euclidean_clusters(a, 0.02, 100)
    assert _split_at_valleys(a, one, params, lambda sel, axis, at: euclidean_clusters(
        a[sel], 0.02, 1, keep_pairs=lambda pr: (a[sel[pr[:, 0]], axis] - at) * (a[sel[pr[:, 1]], axis] - at) >= 0)
    ).max() == 0


def test_table_scene_gives_pcls_five_clusters():
    cloud = read_point_cloud(SCANS / "table_scene_lms400_downsampled.pcd")
    pts = cloud.points.astype(np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rng = np.random.default_rng(0)
    for _ in range(2):                                    # the table and the floor
        pts = pts[~ransac_plane(pts, 0.01, 200, rng)]
    lab = euclidean_clusters(pts, 0.02, 100)
    sizes = np.bincount(lab[lab >= 0])
    assert len(sizes) == 5
    assert 1386 in sizes                                   # the tutorial's second cluster, exactly
    assert np.all(np.diff(sizes) <= 0)


def test_mug_scan_gives_the_mug():
    from quake_addon.recon.pose_invariant_similarity import downsample
    cloud = read_point_cloud(SCANS / "table_scene_mug_stereo_textured.pcd")
    pts = cloud.points.astype(np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rest = pts[~ransac_plane(pts, 0.01, 200, np.random.default_rng(0))]     # the table
    rest = downsample(rest, np.zeros_like(rest), None, 0.005)[0]             # bounded work: 5 mm average
    lab = euclidean_clusters(rest, 0.02, 100)
    boxes = [(rest[lab == k].min(axis=0), rest[lab == k].max(axis=0)) for k in range(lab.max() + 1)]
    mugs = [(lo, hi) for lo, hi in boxes if lo[2] < 1.0 and np.all(hi - lo < 0.16) and np.all(hi - lo > 0.06)]
    assert len(boxes) >= 4 and len(mugs) == 1              # the mug, alone, near the camera


def test_objects_resting_on_a_surface_are_cut_from_it_and_linked_onto_it():
    room, rn = _room_shell()
    desk, dn = _desk(x0=1.0, y0=1.0)
    box, bn = _box((1.4, 1.2, 0.72), (1.6, 1.4, 0.92), 0.01)           # a box on the desk
    pts, nrm = np.vstack([room, desk, box]), np.vstack([rn, dn, bn])
    patches = extract_patches(pts, nrm, None, ROOM, HEIGHT, scan="s0")
    assert len(patches) == 2
    joined = extract_patches(pts, nrm, None, ROOM, HEIGHT, PatchParams(separate_resting=False), scan="s0")
    assert len(joined) == 1
    res = link_patches(patches, ROOM, HEIGHT)
    assert len(res.objects) == 2
    desk_obj, box_obj = sorted(res.objects, key=lambda o: -len(o.points))
    assert desk_obj.support == "floor" and box_obj.support == desk_obj.id
    assert box_obj.support_height == pytest.approx(0.72, abs=0.01)
    assert is_stable(box_obj.points, [desk_obj], ROOM) and not is_stable(box_obj.points, [], ROOM)


def _figure_view(origin, centre=(1.3, 1.3), radius=0.03, z0=0.72, height=0.2, step=0.015):
    """The half of a 6 cm x 20 cm figure (a cylinder) that faces ``origin``, sampled as sparsely
    as a scan 1.5 m away does (under 100 points above the resting cut), normals outwards, and the
    mixed-pixel veil trailing 2-12 cm behind each silhouette edge along the rays (normals across
    the rays)."""
    o = np.asarray(origin, float)
    toward = np.arctan2(o[1] - centre[1], o[0] - centre[0])
    angles = toward + np.arange(-np.pi / 2 + step / radius / 2, np.pi / 2, step / radius)
    zs = np.arange(z0 + step / 2, z0 + height, step)
    a, z = np.meshgrid(angles, zs)
    n = np.column_stack([np.cos(a.ravel()), np.sin(a.ravel()), np.zeros(a.size)])
    pts = np.column_stack([centre[0] + radius * n[:, 0], centre[1] + radius * n[:, 1], z.ravel()])
    veil, vn = [], []
    for edge in (angles[0], angles[-1]):
        e = np.array([centre[0] + radius * np.cos(edge), centre[1] + radius * np.sin(edge)])
        ray = e - o[:2]
        ray /= np.linalg.norm(ray)
        for zz in zs[::3]:
            for d in (0.02, 0.05, 0.08, 0.12):
                veil.append([e[0] + d * ray[0], e[1] + d * ray[1], zz])
                vn.append([-ray[1], ray[0], 0.0])
    return np.vstack([pts, veil]), np.vstack([n, vn])


def test_a_small_figure_seen_from_two_spots_is_an_object_and_from_one_is_not():
    # a figure on a desk gives fewer than 100 points in every scan (the bedroom's and the office's
    # figures): kept as a small patch where it rests on a surface, without its veil; two scans
    # that saw it at the same place make it an object standing on the desk, one scan does not
    room, rn = _room_shell()
    desk, dn = _desk(x0=1.0, y0=1.0)
    views = {}
    for scan, origin in (("a", (1.3, 0.2, 1.0)), ("b", (0.2, 1.4, 1.0))):
        fig, fn = _figure_view(origin)
        views[scan] = extract_patches(np.vstack([room, desk, fig]), np.vstack([rn, dn, fn]), None, ROOM, HEIGHT,
                                      scan=scan, origin=np.array(origin))
        small = [q for q in views[scan] if q.small]
        assert len(views[scan]) == 2 and len(small) == 1 and 15 <= len(small[0].points) < 100
        d = np.linalg.norm(small[0].points[:, :2] - (1.3, 1.3), axis=1)
        assert d.max() < 0.035 and small[0].points[:, 2].min() > 0.75      # the figure, not its veil
        off = extract_patches(np.vstack([room, desk, fig]), np.vstack([rn, dn, fn]), None, ROOM, HEIGHT,
                              PatchParams(small_min_points=0), scan=scan, origin=np.array(origin))
        assert len(off) == 1                                # the thesis' 100-point rule alone
    res = link_patches(views["a"] + views["b"], ROOM, HEIGHT)
    assert len(res.objects) == 2 and res.metrics["small_unconfirmed"] == 0
    desk_obj, fig_obj = sorted(res.objects, key=lambda o: -len(o.points))
    assert fig_obj.support == desk_obj.id and {k[0] for k in fig_obj.patches} == {"a", "b"}
    assert fig_obj.support_height == pytest.approx(0.72, abs=0.01)
    one = link_patches(views["a"], ROOM, HEIGHT)
    assert len(one.objects) == 1 and one.metrics["small_unconfirmed"] == 1


def _shelf_with_box(step=0.01):
    """A 0.9 x 0.4 m open shelf (posts at the corners, boards at 0.10-0.12 and 0.66-0.68) with a
    0.4 x 0.3 x 0.3 m box on its lower board; the board is seen only left and right of the box
    (what a box leaves in view), the box's bottom edge joins the board there."""
    parts = [_box((x, y, 0.0), (x + 0.03, y + 0.03, 1.2), step, faces=(1, 2, 3, 4))
             for x in (0.35, 1.22) for y in (1.07, 1.44)]
    parts.append(_plane("z", 0.12, 0.86, 1.22, 1.07, 1.47, step, (0, 0, 1)))           # lower board, right part
    parts.append(_plane("z", 0.12, 0.38, 0.44, 1.07, 1.47, step, (0, 0, 1)))           # and left part
    parts.append(_plane("y", 1.07, 0.38, 1.22, 0.10, 0.12, step, (0, -1, 0)))          # its front edge
    parts.append(_box((0.38, 1.07, 0.66), (1.22, 1.47, 0.68), step, faces=(0, 3)))     # upper board
    shelf = (np.vstack([q for q, _ in parts]), np.vstack([n for _, n in parts]))
    box = _box((0.45, 1.12, 0.12), (0.85, 1.42, 0.42), step)
    return shelf, box


def test_a_box_in_a_shelf_is_cut_from_the_board_it_hides():
    (shelf, sn), (box, bn) = _shelf_with_box()
    room, rn = _room_shell()
    pts, nrm = np.vstack([room, shelf, box]), np.vstack([rn, sn, bn])
    patches = extract_patches(pts, nrm, None, ROOM, HEIGHT, scan="s0")
    boxes = [q for q in patches if np.all(q.points[:, 2] > 0.13)]
    assert len(boxes) == 1                                   # the box on its own ...
    lo, hi = boxes[0].points.min(axis=0), boxes[0].points.max(axis=0)
    assert np.allclose(lo[:2], (0.45, 1.12), atol=0.011) and np.allclose(hi, (0.85, 1.42, 0.42), atol=0.011)
    # ... because the two pieces of the board are one surface, whose outline reaches under the box
    board = [sf for q in patches for sf in q.surfaces if abs(sf.height - 0.12) < 0.01]
    assert len(board) == 1 and board[0].polygon[:, 0].min() <= 0.39 and board[0].polygon[:, 0].max() >= 1.21
    # the shelf stays one piece: its posts pass the boards' heights
    assert sum(1 for q in patches if q.points[:, 2].min() < 0.05) == 1


def _high_shelf_with_box(step=0.01):
    """A 0.9 x 0.4 m steel shelf whose top board (1.78-1.80 m) is above the scanner: seen from
    below (its underside and front edge), never from above; a 0.35 x 0.3 x 0.2 m box stands on it,
    its front face seen, its bottom edge joined to the board's front edge."""
    parts = [_box((x, y, 0.0), (x + 0.03, y + 0.03, 1.8), step, faces=(1, 2, 3, 4))
             for x in (0.35, 1.22) for y in (1.07, 1.44)]
    parts.append(_plane("z", 1.78, 0.38, 1.22, 1.07, 1.47, step, (0, 0, -1)))          # the board's underside
    parts.append(_plane("y", 1.07, 0.38, 1.22, 1.78, 1.80, step, (0, -1, 0)))          # and its front edge
    parts.append(_plane("z", 1.00, 0.38, 1.22, 1.07, 1.47, step, (0, 0, 1)))           # a lower board, seen from above
    parts.append(_plane("y", 1.07, 0.38, 1.22, 0.98, 1.00, step, (0, -1, 0)))
    shelf = (np.vstack([q for q, _ in parts]), np.vstack([n for _, n in parts]))
    box = _box((0.6, 1.07, 1.80), (0.95, 1.37, 2.0), step, faces=(1, 2, 3))             # front and sides
    return shelf, box


def test_a_box_on_a_board_seen_only_from_below_is_cut_from_it_and_rests_on_the_shelf():
    (shelf, sn), (box, bn) = _high_shelf_with_box()
    room, rn = _room_shell()
    pts, nrm = np.vstack([room, shelf, box]), np.vstack([rn, sn, bn])
    joined = extract_patches(pts, nrm, None, ROOM, HEIGHT, PatchParams(cut_above_undersides=False), scan="s0")
    assert len(joined) == 1                                   # without the cut: one piece
    patches = extract_patches(pts, nrm, None, ROOM, HEIGHT, scan="s0")
    boxes = [q for q in patches if q.points[:, 2].min() > 1.8]
    assert len(boxes) == 1 and len(patches) == 2              # the box on its own, the shelf one piece
    lo, hi = boxes[0].points.min(axis=0), boxes[0].points.max(axis=0)
    assert lo[2] == pytest.approx(1.83, abs=0.011) and hi[2] == pytest.approx(2.0, abs=0.011)
    assert np.allclose(lo[:2], (0.6, 1.07), atol=0.011) and np.allclose(hi[:2], (0.95, 1.37), atol=0.011)
    res = link_patches(patches, ROOM, HEIGHT)                 # the box stands on the board's edge
    assert len(res.objects) == 2
    shelf_obj, box_obj = sorted(res.objects, key=lambda o: -len(o.points))
    assert box_obj.support == shelf_obj.id and box_obj.support_height == pytest.approx(1.8, abs=0.03)


def _yawed_box(centre, size, yaw_deg, z0, step, rng):
    """The top and four sides of a box of ``size`` (w, d, h) standing at ``z0``, turned by
    ``yaw_deg``, its normals jittered by about 3 degrees (scan normals are not exact)."""
    w, d, h = size
    pts, nrm = _box((-w / 2, -d / 2, z0), (w / 2, d / 2, z0 + h), step)
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    nrm = nrm @ R.T + rng.normal(0.0, 0.05, nrm.shape)
    return pts @ R.T + np.array([centre[0], centre[1], 0.0]), nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def test_a_box_on_a_box_of_another_yaw_is_cut_at_the_seam():
    # storage's box on a box: the upper one, turned 15 degrees, hides the lower one's lid (no
    # surface to cut at); their side faces turn at the seam, where the patch is cut.  One tall box,
    # or a stack of two at one yaw, stays whole.
    rng = np.random.default_rng(5)
    room, rn = _room_shell()
    lower = _yawed_box((1.5, 1.2), (0.5, 0.4, 0.4), 0.0, 0.0, 0.01, rng)
    lower = (lower[0][lower[1][:, 2] < 0.9], lower[1][lower[1][:, 2] < 0.9])      # its lid hidden
    upper = _yawed_box((1.5, 1.2), (0.45, 0.35, 0.3), 15.0, 0.4, 0.01, rng)
    pts, nrm = np.vstack([room, lower[0], upper[0]]), np.vstack([rn, lower[1], upper[1]])
    joined = extract_patches(pts, nrm, None, ROOM, HEIGHT, PatchParams(seam_min_deg=0.0), scan="s0")
    assert len(joined) == 1
    patches = extract_patches(pts, nrm, None, ROOM, HEIGHT, scan="s0")
    assert len(patches) == 2
    low, high = sorted(patches, key=lambda q: q.points[:, 2].min())
    assert low.points[:, 2].max() == pytest.approx(0.4, abs=0.015)
    assert high.points[:, 2].min() == pytest.approx(0.4, abs=0.015)
    res = link_patches(patches, ROOM, HEIGHT)                 # the upper box rests on the lower one
    assert len(res.objects) == 2
    floor_obj, top_obj = sorted(res.objects, key=lambda o: o.points[:, 2].min())
    assert top_obj.support == floor_obj.id
    same = _yawed_box((1.5, 1.2), (0.5, 0.4, 0.3), 0.0, 0.4, 0.01, rng)            # same yaw on top
    pts = np.vstack([room, lower[0], same[0]])
    assert len(extract_patches(pts, np.vstack([rn, lower[1], same[1]]), None, ROOM, HEIGHT, scan="s0")) == 1


def test_a_cut_seen_from_one_spot_splits_the_joined_view_of_another():
    (shelf, sn), (box, bn) = _shelf_with_box()
    board = shelf[:, 2] <= 0.125
    a_shelf, a_box = _patch(shelf, sn, "a"), _patch(box[box[:, 2] > 0.15], bn[box[:, 2] > 0.15], "a", 1)
    a_shelf.surfaces = [s for s in horizontal_surfaces(shelf, sn)[0]]
    from quake_addon.recon.patch_extraction import Surface
    a_shelf.surfaces.append(Surface(height=0.12, polygon=np.array([[0.38, 1.07], [1.22, 1.07], [1.22, 1.47],
                                                                   [0.38, 1.47]]), area_m2=0.3, n_points=100))
    joined = _patch(np.vstack([shelf, box]), np.vstack([sn, bn]), "b")  # mixed pixels join them in scan b
    a_box.blind = a_box.points[:, 2] < 0.2                              # at the lower edge of scan a's view
    assert board.any()
    on = link_patches([a_shelf, a_box, joined], ROOM, HEIGHT)
    off = link_patches([a_shelf, a_box, joined], ROOM, HEIGHT,
                       dataclasses.replace(LinkParams.for_patches(PatchParams()), view_split=False))
    assert len(off.objects) == 1                             # the joined view swallows the box
    assert len(on.objects) == 2 and on.metrics["view_splits"] == 1
    shelf_obj, box_obj = sorted(on.objects, key=lambda o: -len(o.points))
    assert box_obj.support == shelf_obj.id and box_obj.support_height == pytest.approx(0.12, abs=0.025)
    w = box_obj.points
    assert np.all(w[:, 2] > 0.13) and np.all(w[:, 0] > 0.42) and np.all(w[:, 0] < 0.88)
    assert sorted(k[0] for k in box_obj.patches) == ["a", "b"]
    assert sum(box_obj.patch_points) == len(box_obj.points)


@pytest.mark.parametrize("top, faces", [(0.9, "all"), (1.8, (1, 2, 3, 4))], ids=["counter", "unseen_top"])
def test_two_views_of_a_box_on_a_counter_fuse_though_one_sees_its_front_only(top, faces):
    # on a counter (its top seen) and on a 1.8 m cabinet whose top no scan saw (the office's box
    # on cabinet_1): there both views stand on the cabinet by edge support, and the front view's
    # bottom strip is a "top" the other view stands on too: side by side on one edge, not stacked
    counter, cn = _box((1.0, 0.05, 0.0), (2.6, 0.5, top), 0.01, faces=faces)
    box, bn = _box((1.35, 0.12, top), (1.65, 0.38, top + 0.2), 0.01)
    # scan a: the front of the box with the strip of counter top in front of it, cut from the counter
    front = box[:, 1] <= 0.2
    edge, en = _plane("z", top, 1.35, 1.65, 0.09, 0.11, 0.01, (0, 0, 1))
    a_front = _patch(np.vstack([box[front], edge]), np.vstack([bn[front], en]), "a", 1)
    # scan b: the whole box
    patches = [_patch(counter, cn, "a"), a_front, _patch(box, bn, "b"), _patch(counter, cn, "b", 1)]
    res = link_patches(patches, ROOM, HEIGHT)
    boxes = [o for o in res.objects if o.points[:, 2].min() > top - 0.05]
    assert len(boxes) == 1 and ("a", 1) in boxes[0].patches and {k[0] for k in boxes[0].patches} == {"a", "b"}
    assert boxes[0].support != "floor" and len(res.objects) == 2


def test_a_view_split_takes_the_far_side_the_resting_view_did_not_see():
    from quake_addon.recon.patch_extraction import Surface
    from quake_addon.recon.stability_linking import _grow_on_surface
    counter, _ = _box((1.0, 0.05, 0.0), (2.6, 0.5, 0.9), 0.01)
    box, _ = _box((1.35, 0.12, 0.9), (1.65, 0.38, 1.1), 0.01)
    pts = np.vstack([counter, box])
    top = Surface(height=0.9, polygon=np.array([[1.0, 0.05], [2.6, 0.05], [2.6, 0.5], [1.0, 0.5]]), area_m2=0.7,
                  n_points=100)
    seed = np.zeros(len(pts), dtype=bool)
    seed[len(counter):] = box[:, 1] <= 0.2                  # what the resting view saw: the box's front
    grown = _grow_on_surface(pts, seed, top, 0.92, LinkParams())
    assert np.all(grown[len(counter):][box[:, 2] > 0.92])   # the whole box above the cut ...
    assert not np.any(grown[:len(counter)])                 # ... and nothing of the counter


def test_desk_top_seen_alone_links_with_legs_seen_from_elsewhere():
    top, tn = _desk(top=True, legs=False)
    legs, ln = _desk(top=False, legs=True)
    patches = [_patch(top, tn, "spot_a"), _patch(legs, ln, "spot_b")]
    assert not is_stable(top) and is_stable(legs)
    res = link_patches(patches, ROOM, HEIGHT)
    assert len(res.objects) == 1 and res.dropped == []
    assert sorted(res.objects[0].patches) == [("spot_a", 0), ("spot_b", 0)]
    assert res.metrics["links"] == 1


def test_two_views_of_one_desk_fuse_and_neighbours_stay_apart():
    d1, n1 = _desk(x0=0.3, y0=0.3)
    legs = d1[:, 2] < 0.69
    front = legs | (d1[:, 1] < 0.75)                        # view A: the legs and the front of the top
    back = legs | (d1[:, 1] > 0.45)                         # view B: the legs and the back of the top
    d2, n2 = _desk(x0=1.35, y0=0.3)                         # a second desk 5 cm to the right
    patches = [_patch(d1[front], n1[front], "a"), _patch(d1[back], n1[back], "b"), _patch(d2, n2, "a", 1)]
    assert all(is_stable(p.points) for p in patches)      # each view stands on its own: linking cannot join them
    res = link_patches(patches, ROOM, HEIGHT)
    assert sorted(len(o.patches) for o in res.objects) == [1, 2]
    assert [a["kind"] for a in res.actions] == ["fuse"]


def test_two_desks_back_to_back_stay_two_objects():
    # two desks 3 cm apart, tops at one height, seen apart by every scan but one, whose strip of
    # mixed pixels joins their tops; touching (fuse_max_gap_m 4 cm here), the "same top" rule
    # alone makes one desk of them: the gap in plan keeps them apart and the strip is cut at it
    a, an = _desk(x0=1.0, y0=1.0)
    b, bn = _desk(x0=1.0, y0=1.63)
    strip, sn = _plane("z", 0.72, 1.4, 1.5, 1.5, 1.73, 0.01, (0, 0, 1))
    patches = [_patch(a, an, "s0"), _patch(b, bn, "s1"), _patch(a, an, "s2"), _patch(b, bn, "s2", index=1),
               _patch(strip, sn, "s3")]
    params = LinkParams(fuse_max_gap_m=0.04)
    res = link_patches(patches, ROOM, HEIGHT, params)
    assert len(res.objects) == 2 and res.metrics["gap_cuts"] == 1
    spans = sorted((o.points[:, 1].min(), o.points[:, 1].max()) for o in res.objects)
    assert spans[0][0] == pytest.approx(1.0, abs=0.011) and spans[0][1] == pytest.approx(1.6, abs=0.011)
    assert spans[1][0] == pytest.approx(1.63, abs=0.011) and spans[1][1] == pytest.approx(2.23, abs=0.011)
    fused = link_patches(patches, ROOM, HEIGHT, dataclasses.replace(params, gap_ratio=0.0))
    assert len(fused.objects) == 1                               # without the gap rule: one object


def test_edge_support_sees_past_the_occluding_top_edge():
    # a vase 12 cm behind the front edge of a 1.2 m cabinet, seen from a scanner at 1.0 m, 1.5 m in
    # front: the edge hides its lowest 1.6 cm, so its bottom seen is above the cabinet's top
    from quake_addon.recon.stability_linking import _edge_contacts
    params = LinkParams()
    cabinet_top = np.column_stack([np.full(46, 0.475), np.linspace(1.85, 2.75, 46), np.full(46, 1.2)])
    footprint = np.array([[0.025, 1.85], [0.475, 1.85], [0.475, 2.75], [0.025, 2.75]])
    z = np.arange(1.236, 1.45, 0.005)
    ang = np.linspace(-np.pi / 2, np.pi / 2, 12)
    vase = np.array([[0.31 + 0.045 * np.cos(t), 2.1 + 0.045 * np.sin(t), h] for h in z for t in ang])
    com = centre_of_mass(vase)
    origin = np.array([1.975, 2.1, 1.0])
    assert len(_edge_contacts(vase, com, cabinet_top, footprint, params)[0]) == 0
    contacts, height = _edge_contacts(vase, com, cabinet_top, footprint, params, origin=origin)
    assert len(contacts) >= params.min_contact_points and height == pytest.approx(1.2)


def test_floating_near_ceiling_patch_is_dropped():
    desk, dn = _desk()
    ceiling_junk, cn = _box((1.2, 1.1, 2.2), (1.5, 1.3, 2.25), 0.02)  # mis-estimated ceiling remnant
    res = link_patches([_patch(desk, dn, "a"), _patch(ceiling_junk, cn, "a", 1)], ROOM, HEIGHT)
    assert len(res.objects) == 1 and res.dropped == [("a", 1)]


def test_centre_of_mass_counts_each_voxel_once():
    dense, _ = _plane("z", 0.5, 0, 0.5, 0, 1, 0.002, (0, 0, 1))     # near the scanner: dense
    sparse, _ = _plane("z", 0.5, 0.5, 1.0, 0, 1, 0.019, (0, 0, 1))  # far: sparse
    c = centre_of_mass(np.vstack([dense, sparse, dense]))          # the dense half twice (two scans)
    assert c[0] == pytest.approx(0.5, abs=0.02)
    assert np.vstack([dense, sparse])[:, 0].mean() < 0.3           # the plain mean is far off


def test_modules_are_truth_blind():
    for name in ("patch_extraction.py", "stability_linking.py"):
        src = (ROOT / "quake_addon" / "recon" / name).read_text(encoding="utf-8")
        for bad in TRUTH_NAMES + ("from .evaluation", "evaluation import", "recon.evaluation"):
            assert bad not in src, (name, bad)


# -------------------------------------------------------------------------- the tiny room end to end
@pytest.fixture(scope="module")
def tiny3_objects(request, tmp_path_factory):
    from recon_fixtures import recon_clouds
    from session_fixtures import session_cache_root

    from quake_addon.recon.inputs import load_scan_inputs
    from quake_addon.recon.pipeline import reconstruct
    from quake_addon.recon.room_frame import RoomFrame
    from quake_addon.recon.scan_alignment import AlignmentResult
    import json

    session, clouds = recon_clouds(session_cache_root(request))
    out = tmp_path_factory.mktemp("objects") / "scene"
    reconstruct([clouds], out, until="frame", progress=None)
    align = AlignmentResult.from_dict(json.loads((out / "recon" / "align.json").read_text())["result"])
    frame = RoomFrame.from_dict(json.loads((out / "recon" / "frame.json").read_text())["result"])
    scans = load_scan_inputs([clouds])
    poses, patches, infos = {}, [], []
    for k, s in enumerate(scans):
        poses[s.name] = frame.room_from_aligned @ align.poses[k]
        info = {}
        patches += scan_patches(s, poses[s.name], frame.polygon, frame.height, info=info)
        infos.append(info)
    result = link_patches(patches, frame.polygon, frame.height)
    world_from_recon = evaluation.frame_alignment(poses, evaluation.true_spot_poses(clouds))
    return session, frame, patches, infos, result, world_from_recon


def test_tiny_room_J_decreases_in_every_scan(tiny3_objects):
    _, _, patches, infos, _, _ = tiny3_objects
    for info in infos:
        J = np.asarray(info["J"])
        assert len(J) > 1 and np.all(np.diff(J) <= 1e-9) and J[-1] < J[0]
        assert info["patches"] >= 1 and info["interior"] < info["points"]
    assert all(p.origin is not None for p in patches)


def test_tiny_room_gives_desk_vase_and_box(tiny3_objects):
    from quake_addon.geometry import apply_transform
    from quake_addon.scanner.world import build_room, load_room_spec

    session, frame, patches, _, result, X = tiny3_objects
    room = build_room(load_room_spec(Path(session) / "room.json"))
    truth = {o.id: o.world_bounds() for o in room.objects}
    assert sorted(truth) == ["box_1", "desk_1", "vase_1"]
    assert len(result.objects) == 3
    match = {}
    for o in result.objects:
        w = apply_transform(X, o.points)
        ious = {k: box_iou_3d(w.min(axis=0), w.max(axis=0), lo, hi) for k, (lo, hi) in truth.items()}
        best = max(ious, key=ious.get)
        assert ious[best] >= 0.25, ious
        match[best] = o
    assert sorted(match) == ["box_1", "desk_1", "vase_1"]
    assert match["vase_1"].support == match["desk_1"].id
    assert match["desk_1"].support == "floor" and match["box_1"].support == "floor"
    byid = {o.id: o for o in result.objects}
    for o in result.objects:
        below = [byid[s] for s in o.supports if s in byid]
        assert is_stable(o.points, below, frame.polygon), o.id
        assert o.colours is not None and len(o.colours) == len(o.points) == len(o.normals)
    assert sum(len(o.patches) for o in result.objects) + len(result.dropped) == len(patches)
