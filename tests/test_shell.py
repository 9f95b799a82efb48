"""Room shell from the frame polygon (quake_addon.scene_model.shell): box colliders and the extruded mesh."""
from __future__ import annotations

import numpy as np
import pytest

from quake_addon.geometry import distance_to_edges, points_in_polygon, polygon_area, quat_to_matrix
from quake_addon.scene_model import BoxCollider, extruded_shell_mesh, room_box_colliders

RECT = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])
L_SHAPE = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 2.0], [2.0, 2.0], [2.0, 4.0], [0.0, 4.0]])
Z_MIN, Z_MAX = 0.1, 2.6
SHAPES = pytest.mark.parametrize("poly", [RECT, L_SHAPE], ids=["rectangle", "L"])


def _face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(n, axis=1)
    return n / np.linalg.norm(n, axis=1, keepdims=True), area


def _inside_box(box: BoxCollider, pts) -> np.ndarray:
    local = (np.asarray(pts) - np.asarray(box.center)) @ quat_to_matrix(box.rotation)
    return np.all(np.abs(local) <= np.asarray(box.size) / 2, axis=1)


def _solid(boxes, pts) -> np.ndarray:
    out = np.zeros(len(pts), bool)
    for b in boxes:
        out |= _inside_box(b, pts)
    return out


def _perimeter(poly) -> float:
    return float(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).sum())


# ------------------------------------------------------------------------------------- the mesh
@SHAPES
@pytest.mark.parametrize("orientation", ["ccw", "cw"])
def test_shell_mesh_parts_areas_and_inward_normals(poly, orientation):
    p = poly if orientation == "ccw" else poly[::-1].copy()
    n = len(p)
    v, f, uv, part = extruded_shell_mesh(p, Z_MIN, Z_MAX)
    assert v.shape[1] == 3 and f.shape[1] == 3 and uv.shape == (len(v), 2) and part.shape == (len(f),)
    assert np.issubdtype(f.dtype, np.integer) and np.issubdtype(part.dtype, np.integer)
    assert f.min() >= 0 and f.max() < len(v)
    # one quad per wall, the floor and ceiling triangulated (n - 2 triangles each)
    counts = np.bincount(part, minlength=n + 2)
    assert len(counts) == n + 2 and np.all(counts[:n] == 2) and counts[n] == counts[n + 1] == n - 2
    nrm, area = _face_normals(v, f)
    assert np.all(area > 1e-9)
    height = Z_MAX - Z_MIN
    assert area.sum() == pytest.approx(_perimeter(p) * height + 2 * polygon_area(p), rel=1e-12)
    assert area[part == n].sum() == pytest.approx(polygon_area(p)) and \
        area[part == n + 1].sum() == pytest.approx(polygon_area(p))
    for i in range(n):
        assert area[part == i].sum() == pytest.approx(np.linalg.norm(p[(i + 1) % n] - p[i]) * height)
    # normals look into the room: walls horizontal, towards the inside; floor up; ceiling down
    assert np.allclose(nrm[part == n], [0, 0, 1]) and np.allclose(nrm[part == n + 1], [0, 0, -1])
    walls = part < n
    assert np.allclose(nrm[walls, 2], 0.0)
    centroids = v[f[walls]].mean(axis=1)
    ahead = centroids[:, :2] + 0.05 * nrm[walls, :2]
    behind = centroids[:, :2] - 0.05 * nrm[walls, :2]
    assert np.all(points_in_polygon(ahead, p)) and not np.any(points_in_polygon(behind, p))
    # floor at z_min, ceiling at z_max, walls span both
    assert np.allclose(v[f[part == n]][..., 2], Z_MIN) and np.allclose(v[f[part == n + 1]][..., 2], Z_MAX)
    assert v[:, 2].min() == Z_MIN and v[:, 2].max() == Z_MAX


@SHAPES
def test_shell_mesh_has_sharp_edges_and_planar_uvs(poly):
    n = len(poly)
    v, f, uv, part = extruded_shell_mesh(poly, Z_MIN, Z_MAX)
    # no vertex is used by two parts
    owner = np.full(len(v), -1)
    for k, face in enumerate(f):
        for idx in face:
            assert owner[idx] in (-1, part[k])
            owner[idx] = part[k]
    assert np.all(owner >= 0)                                  # and none is unused
    # walls: (arc length along the perimeter, z - z_min); continuous from wall to wall
    lengths = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
    start = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    for i in range(n):
        idx = np.unique(f[part == i])
        assert len(idx) == 4
        assert np.allclose(uv[idx, 1], v[idx, 2] - Z_MIN)
        # u grows along the wall from vertex i
        along = np.linalg.norm(v[idx, :2] - poly[i], axis=1)
        assert np.allclose(uv[idx, 0], start[i] + along)
    assert uv[:, 0].max() == pytest.approx(_perimeter(poly))
    # floor and ceiling: (x, y) - the polygon's minimum corner, metres
    for k in (n, n + 1):
        idx = np.unique(f[part == k])
        assert np.allclose(uv[idx], v[idx, :2] - poly.min(axis=0))


def test_shell_mesh_rejects_a_degenerate_polygon():
    with pytest.raises(ValueError):
        extruded_shell_mesh([[0, 0], [1, 1], [2, 2]], 0.0, 1.0)
    with pytest.raises(ValueError):
        extruded_shell_mesh([[0, 0], [1, 1]], 0.0, 1.0)


# -------------------------------------------------------------------------------- the colliders
@SHAPES
@pytest.mark.parametrize("orientation", ["ccw", "cw"])
def test_colliders_enclose_the_room_without_entering_it(poly, orientation):
    p = poly if orientation == "ccw" else poly[::-1].copy()
    t = 0.25
    boxes = room_box_colliders(p, Z_MIN, Z_MAX, t)
    n = len(p)
    assert len(boxes) == n + 2 and all(isinstance(b, BoxCollider) for b in boxes)
    floor, ceiling = boxes[0], boxes[1]
    assert floor.center[2] == pytest.approx(Z_MIN - t / 2) and floor.size[2] == pytest.approx(t)
    assert ceiling.center[2] == pytest.approx(Z_MAX + t / 2) and ceiling.size[2] == pytest.approx(t)
    # a point just outside each wall (mid-wall, and near both ends) is inside some collider
    zc = (Z_MIN + Z_MAX) / 2
    for i in range(n):
        a, b = p[i], p[(i + 1) % n]
        e = (b - a) / np.linalg.norm(b - a)
        for s in (0.02, 0.5, 0.98):
            q = a + s * (b - a)
            out = np.array([e[1], -e[0]]) if points_in_polygon(q + 0.01 * np.array([-e[1], e[0]]), p) \
                else np.array([-e[1], e[0]])
            x = np.array([*(q + 0.05 * out), zc])
            assert _solid(boxes, x[None])[0], (i, s)
            assert _inside_box(boxes[2 + i], x[None])[0]              # by that wall's own slab
    # below the floor and above the ceiling, over the room
    xy = np.array([p.mean(axis=0)])
    assert _inside_box(floor, np.array([[*xy[0], Z_MIN - 0.05]]))[0]
    assert _inside_box(ceiling, np.array([[*xy[0], Z_MAX + 0.05]]))[0]
    # nothing of the inside is solid; a skin of t all around the outside is
    rng = np.random.default_rng(0)
    lo, hi = p.min(axis=0) - 0.3, p.max(axis=0) + 0.3
    xy = rng.uniform(lo, hi, size=(30000, 2))
    z = rng.uniform(Z_MIN - 0.1, Z_MAX + 0.1, size=len(xy))
    pts = np.column_stack([xy, z])
    solid = _solid(boxes, pts)
    dist = distance_to_edges(xy, p)
    inside = points_in_polygon(xy, p) & (z > Z_MIN + 1e-3) & (z < Z_MAX - 1e-3) & (dist > 1e-3)
    assert inside.sum() > 1000 and not np.any(solid & inside)
    skin = ~points_in_polygon(xy, p) & (dist > 1e-3) & (dist < t - 1e-3) & (z > Z_MIN) & (z < Z_MAX)
    assert skin.sum() > 100 and np.all(solid[skin])


def test_room_box_colliders_match_the_generator():
    """The virtual-room generator's ground-truth scene model uses these colliders."""
    from quake_addon.scanner.world import build_room, preset_spec
    from quake_addon.scanner.world.generator import SHELL_COLLIDER_T

    room = build_room(preset_spec("tiny"))
    got = [c.to_dict() for c in room.scene_model().room.colliders]
    want = [c.to_dict() for c in room_box_colliders(room.spec.polygon, 0.0, room.spec.height, SHELL_COLLIDER_T)]
    assert got == want
