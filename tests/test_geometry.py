"""Shared geometry helpers (quake_addon.geometry): rotations, quaternions, rigid transforms, polygons."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quake_addon.geometry import (
    apply_transform, convex_hull_2d, distance_to_edges, distance_to_polygon, fit_rigid_transform,
    invert_transform, matrix_to_quat, points_in_polygon, polygon_area, polygon_iou, polygon_min_width,
    polygon_signed_area, quat_about_z, quat_to_matrix, rigid_transform, rot_x, rot_y, rot_z, rot_z_batch,
    rotation_angle, signed_distance_to_polygon, transform_normals, triangulate_polygon, yaw_of,
)

#: Concave L (counter-clockwise): a 4 x 1 bar along x with a 1 x 2 bar on its left end.
L_SHAPE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 1.0], [1.0, 1.0], [1.0, 3.0], [0.0, 3.0]])
L_AREA = 6.0


def chamfered_octagon(w=4.0, d=3.0, c=0.5) -> np.ndarray:
    return np.array([[c, 0], [w - c, 0], [w, c], [w, d - c], [w - c, d], [c, d], [0, d - c], [0, c]], float)


def random_rotations(rng, n) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def half_turns() -> np.ndarray:
    """Rotations by 180° about the axes, two diagonals and a random axis (w = 0 exactly)."""
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [0.3, -0.1, -0.9]], float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return np.column_stack([np.zeros(len(axes)), axes])


def same_rotation_quat(a, b, atol=1e-12) -> bool:
    """q and -q are one rotation."""
    a, b = np.asarray(a), np.asarray(b)
    d = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    return bool(np.all(d <= atol))


# ------------------------------------------------------------------------------------ rotations
@pytest.mark.parametrize("angle", [0.0, 0.3, -1.2, math.pi / 2, math.pi, 2.5])
def test_axis_rotations_are_right_handed_and_orthonormal(angle):
    x, y, z = np.eye(3)
    for R in (rot_x(angle), rot_y(angle), rot_z(angle)):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-15) and np.isclose(np.linalg.det(R), 1.0)
    q = math.radians(90)
    assert np.allclose(rot_x(q) @ y, z) and np.allclose(rot_y(q) @ z, x) and np.allclose(rot_z(q) @ x, y)
    assert np.allclose(rot_z(angle) @ rot_z(-angle), np.eye(3), atol=1e-15)


def test_rot_z_batch_matches_rot_z():
    angles = np.random.default_rng(0).uniform(-7, 7, size=(3, 4))
    batch = rot_z_batch(angles)
    assert batch.shape == (3, 4, 3, 3)
    for idx in np.ndindex(angles.shape):
        assert np.array_equal(batch[idx], rot_z(float(angles[idx])))
    assert rot_z_batch(0.7).shape == (3, 3) and np.array_equal(rot_z_batch(0.7), rot_z(0.7))
    assert rot_z_batch([]).shape == (0, 3, 3)


def test_yaw_of_and_rotation_angle():
    for a in (-3.0, -0.5, 0.0, 1.0, 3.1):
        assert yaw_of(rot_z(a)) == pytest.approx(a, abs=1e-12)
        assert yaw_of(rot_z(a) @ rot_y(0.01) @ rot_x(-0.02)) == pytest.approx(a, abs=1e-3)   # a small tilt
        assert rotation_angle(rot_x(a)) == pytest.approx(abs(a), abs=1e-7)
    assert isinstance(rotation_angle(np.eye(3)), float) and rotation_angle(np.eye(3)) == 0.0
    angles = np.array([0.1, 1.0, 2.0, math.pi])
    R = np.stack([rot_y(a) for a in angles])
    assert np.allclose(rotation_angle(R), angles, atol=1e-7)
    # round-off beyond [-1, 1] in the trace does not give NaN
    assert rotation_angle(np.eye(3) * (1 + 1e-15)) == 0.0


# ---------------------------------------------------------------------------------- quaternions
def test_quat_to_matrix_matches_axis_rotations_and_normalises():
    for a in (0.4, -2.0, math.pi):
        c, s = math.cos(a / 2), math.sin(a / 2)
        assert np.allclose(quat_to_matrix([c, s, 0, 0]), rot_x(a), atol=1e-15)
        assert np.allclose(quat_to_matrix([c, 0, s, 0]), rot_y(a), atol=1e-15)
        assert np.allclose(quat_to_matrix([c, 0, 0, s]), rot_z(a), atol=1e-15)
        assert np.allclose(quat_to_matrix(quat_about_z(a)), rot_z(a), atol=1e-15)
        assert np.allclose(quat_to_matrix(np.array([c, 0, 0, s]) * 3.7), rot_z(a), atol=1e-15)   # not unit
    assert np.allclose(quat_to_matrix([0.0, 1.0, 0.0, 0.0]), np.diag([1, -1, -1]))
    assert quat_to_matrix([1, 0, 0, 0]).shape == (3, 3)


def test_quaternion_round_trip_in_batches():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(5, 7, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[q[..., 0] < 0] *= -1                              # the canonical sign matrix_to_quat returns
    R = quat_to_matrix(q)
    assert R.shape == (5, 7, 3, 3)
    assert np.allclose(np.einsum("...ji,...jk->...ik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    back = matrix_to_quat(R)
    assert back.shape == (5, 7, 4)
    assert np.all(back[..., 0] >= 0) and np.allclose(np.linalg.norm(back, axis=-1), 1.0)
    assert np.allclose(back, q, atol=1e-12)
    # and matrix -> quaternion -> matrix
    M = random_rotations(rng, 200)
    assert np.allclose(quat_to_matrix(matrix_to_quat(M)), M, atol=1e-12)
    assert matrix_to_quat(np.eye(3)).shape == (4,) and np.allclose(matrix_to_quat(np.eye(3)), [1, 0, 0, 0])


def test_quaternion_round_trip_at_180_degrees():
    q = half_turns()
    R = quat_to_matrix(q)
    assert np.allclose(rotation_angle(R), math.pi)
    back = matrix_to_quat(R)
    assert np.allclose(np.abs(back[:, 0]), 0.0, atol=1e-12)
    assert same_rotation_quat(back, q)
    assert np.allclose(quat_to_matrix(back), R, atol=1e-12)
    # nearly 180°: still accurate (the trace-based formula alone loses precision there)
    for eps in (1e-4, 1e-7, 1e-10):
        for axis in q[:, 1:]:
            a = math.pi - eps
            qq = np.concatenate([[math.cos(a / 2)], math.sin(a / 2) * axis])
            assert same_rotation_quat(matrix_to_quat(quat_to_matrix(qq)), qq, atol=1e-12)


# ------------------------------------------------------------------------------ rigid transforms
def test_invert_apply_and_compose_transforms():
    rng = np.random.default_rng(2)
    Rs = random_rotations(rng, 5)
    ts = rng.normal(size=(5, 3))
    T = np.stack([rigid_transform(R, t) for R, t in zip(Rs, ts)])
    assert np.array_equal(rigid_transform(), np.eye(4))
    assert np.array_equal(rigid_transform(t=[1, 2, 3])[:3, 3], [1, 2, 3])
    inv = invert_transform(T)                          # batched
    assert inv.shape == (5, 4, 4)
    assert np.allclose(inv @ T, np.eye(4), atol=1e-12) and np.allclose(T @ inv, np.eye(4), atol=1e-12)
    assert np.allclose(inv[2], np.linalg.inv(T[2]), atol=1e-12)
    p = rng.normal(size=(50, 3))
    # composition: (T1 T0) p = T1 (T0 p)
    assert np.allclose(apply_transform(T[1] @ T[0], p), apply_transform(T[1], apply_transform(T[0], p)), atol=1e-12)
    assert np.allclose(apply_transform(inv[0], apply_transform(T[0], p)), p, atol=1e-12)
    assert np.allclose(apply_transform(T[3], p), p @ Rs[3].T + ts[3])
    # normals rotate, do not translate, and keep their dtype
    n = (rng.normal(size=(10, 3))).astype(np.float32)
    out = transform_normals(T[4], n)
    assert out.dtype == np.float32 and np.allclose(out, n @ Rs[4].T, atol=1e-6)
    assert np.allclose(transform_normals(rigid_transform(t=[5, 5, 5]), n), n)


@pytest.mark.parametrize("planar", [False, True])
def test_fit_rigid_transform_recovers_exactly(planar):
    rng = np.random.default_rng(3)
    R = rot_z(2.2) if planar else random_rotations(rng, 1)[0]
    T_true = rigid_transform(R, [0.7, -1.3, 0.25])
    src = rng.uniform(-3, 3, size=(40, 3))
    dst = apply_transform(T_true, src)
    T = fit_rigid_transform(src, dst, planar=planar)
    assert np.allclose(T, T_true, atol=1e-10)
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    # zero weights switch outliers off
    bad = dst.copy()
    bad[:5] += 10.0
    w = np.ones(len(src))
    w[:5] = 0.0
    assert np.allclose(fit_rigid_transform(src, bad, w, planar=planar), T_true, atol=1e-10)


def test_fit_rigid_transform_is_a_proper_rotation_for_mirrored_looking_data():
    """Flat point sets are where a plain SVD can return a reflection; the fit must not."""
    rng = np.random.default_rng(4)
    src = np.column_stack([rng.uniform(-1, 1, size=(30, 2)), np.zeros(30)])
    T_true = rigid_transform(rot_x(0.4) @ rot_z(1.0), [1, 2, 3])
    T = fit_rigid_transform(src, apply_transform(T_true, src))
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    assert np.allclose(apply_transform(T, src), apply_transform(T_true, src), atol=1e-10)


@pytest.mark.parametrize("planar", [False, True])
def test_fit_rigid_transform_with_noise(planar):
    rng = np.random.default_rng(5)
    R = rot_z(-0.8) if planar else rot_z(0.5) @ rot_y(0.3) @ rot_x(-0.2)
    T_true = rigid_transform(R, [2.0, 0.5, -0.1])
    src = rng.uniform(-4, 4, size=(2000, 3))
    sigma = 0.005
    dst = apply_transform(T_true, src) + rng.normal(scale=sigma, size=src.shape)
    T = fit_rigid_transform(src, dst, planar=planar)
    err_angle = rotation_angle(T[:3, :3].T @ R)
    err_t = np.linalg.norm(T[:3, 3] - T_true[:3, 3])
    # the estimate's spread: ~sigma / sqrt(N) for the centroid, ~sigma / (sqrt(N) * extent) for angles
    assert err_angle < 5e-4 and err_t < 2e-3
    if planar:
        assert np.allclose(T[2, :3], [0, 0, 1]) and np.allclose(T[:3, 2], [0, 0, 1])


# -------------------------------------------------------------------------------------- polygons
def test_signed_area_orientation():
    assert polygon_signed_area(L_SHAPE) == pytest.approx(L_AREA)
    assert polygon_signed_area(L_SHAPE[::-1]) == pytest.approx(-L_AREA)
    assert polygon_area(L_SHAPE[::-1]) == pytest.approx(L_AREA)
    assert polygon_area(chamfered_octagon()) == pytest.approx(12.0 - 4 * 0.125)


@pytest.mark.parametrize("poly", [L_SHAPE, L_SHAPE[::-1]], ids=["ccw", "cw"])
def test_points_in_concave_polygon_either_orientation(poly):
    pts = np.array([[0.5, 2.0], [2.0, 0.5], [3.9, 0.9], [0.1, 2.9],          # inside (both arms)
                    [2.0, 2.0], [1.5, 1.5], [5.0, 0.5], [-1.0, 1.0], [0.5, 3.5], [2.0, -0.1]])   # outside
    expect = np.array([True] * 4 + [False] * 6)
    assert np.array_equal(points_in_polygon(pts, poly), expect)
    # a single point and a grid of points broadcast
    assert bool(points_in_polygon((0.5, 0.5), poly)) and not bool(points_in_polygon((2.0, 2.0), poly))
    g = np.stack(np.meshgrid(np.linspace(-0.5, 4.5, 11), np.linspace(-0.5, 3.5, 9)), axis=-1)
    inside = points_in_polygon(g, poly)
    assert inside.shape == (9, 11)
    # the grid cells inside, by the L's definition
    x, y = g[..., 0], g[..., 1]
    truth = ((x > 0) & (x < 4) & (y > 0) & (y < 1)) | ((x > 0) & (x < 1) & (y > 0) & (y < 3))
    on_edge = np.isclose(x, 0) | np.isclose(x, 1) | np.isclose(x, 4) | np.isclose(y, 0) | np.isclose(y, 1) \
        | np.isclose(y, 3)
    assert np.array_equal(inside[~on_edge], truth[~on_edge])


@pytest.mark.parametrize("poly", [L_SHAPE, L_SHAPE[::-1]], ids=["ccw", "cw"])
def test_signed_distance_signs_and_values(poly):
    pts = np.array([[0.5, 2.0], [3.0, 0.5], [2.0, 2.0], [5.0, 0.5], [0.0, 1.5], [-1.0, -1.0]])
    d = signed_distance_to_polygon(pts, poly)
    assert d[0] == pytest.approx(-0.5) and d[1] == pytest.approx(-0.5)      # inside: negative
    assert d[2] == pytest.approx(1.0) and d[3] == pytest.approx(1.0)        # outside: positive
    assert d[4] == pytest.approx(0.0, abs=1e-12)                            # on the boundary
    assert d[5] == pytest.approx(math.sqrt(2))                              # nearest: the corner
    assert np.allclose(np.abs(d), distance_to_edges(pts, poly))
    assert np.allclose(distance_to_polygon(pts, poly), np.maximum(d, 0.0))


def test_polygon_iou():
    rect = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    assert polygon_iou(rect, rect) == pytest.approx(1.0, abs=1e-12)
    assert polygon_iou(L_SHAPE, L_SHAPE[::-1]) == pytest.approx(1.0, abs=1e-12)
    assert polygon_iou(rect, rect + [5.0, 0.0]) == 0.0
    dx, dy = 0.5, 0.25
    inter = (2 - dx) * (1 - dy)
    expect = inter / (2 * 2.0 - inter)
    assert polygon_iou(rect, rect + [dx, dy]) == pytest.approx(expect, abs=2e-3)
    box = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])
    assert polygon_iou(L_SHAPE, box) == pytest.approx(L_AREA / 12.0, abs=2e-3)
    assert polygon_iou(box, L_SHAPE) == pytest.approx(polygon_iou(L_SHAPE, box), abs=1e-12)


def test_polygon_min_width_of_a_rotated_rectangle():
    rect = np.array([[-1.5, -0.6], [1.5, -0.6], [1.5, 0.6], [-1.5, 0.6]])
    for a in (0.0, 0.3, 1.1, -2.0):
        R = rot_z(a)[:2, :2]
        pts = rect @ R.T + [3.0, -1.0]
        assert polygon_min_width(pts) == pytest.approx(1.2, abs=1e-12)
        # interior points do not change it
        inner = np.random.default_rng(6).uniform(-0.5, 0.5, size=(50, 2)) @ R.T + [3.0, -1.0]
        assert polygon_min_width(np.vstack([pts, inner])) == pytest.approx(1.2, abs=1e-12)
    assert polygon_min_width(L_SHAPE) == pytest.approx(3.0)               # its hull: 3 tall, 4 wide, 11/sqrt(13) across
    assert polygon_min_width([[0, 0], [1, 1], [2, 2]]) == 0.0             # collinear: no width


@pytest.mark.parametrize("poly", [L_SHAPE, chamfered_octagon(), np.array([[0, 0], [1, 0], [0, 1]], float)],
                         ids=["L", "octagon", "triangle"])
def test_triangulation_covers_the_polygon(poly):
    tri = triangulate_polygon(poly)
    n = len(poly)
    assert tri.shape == (n - 2, 3) and tri.dtype == np.int64
    assert set(np.unique(tri)) == set(range(n))
    areas = np.array([polygon_signed_area(poly[t]) for t in tri])
    assert np.all(areas > 0)                                    # all counter-clockwise, none degenerate
    assert areas.sum() == pytest.approx(polygon_area(poly), rel=1e-12)
    # every triangle's centroid is inside the polygon (no ear across the notch)
    assert np.all(points_in_polygon(poly[tri].mean(axis=1), poly))


def test_convex_hull_2d():
    rng = np.random.default_rng(7)
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    pts = np.vstack([rng.uniform(0.01, 1.99, size=(200, 2)), square, [[1.0, 0.0], [2.0, 1.0]]])  # + edge points
    hull = convex_hull_2d(rng.permutation(pts))
    assert len(hull) == 4 and polygon_signed_area(hull) == pytest.approx(4.0)         # CCW, collinear dropped
    assert {tuple(p) for p in hull} == {tuple(p) for p in square}
    hull_l = convex_hull_2d(L_SHAPE)
    assert polygon_signed_area(hull_l) > 0 and len(hull_l) == 5                      # the notch corner goes
    cloud = rng.normal(size=(500, 2))
    h = convex_hull_2d(cloud)
    assert polygon_signed_area(h) > 0
    assert np.all(signed_distance_to_polygon(cloud, h) <= 1e-12)
    assert len(convex_hull_2d([[0, 0], [1, 1], [2, 2]])) < 3
