"""Room frame extraction (thesis 3.3.3): voxel filter, k-NN concave hull, rejection sampling,
partial Manhattan snapping, on synthetic projected scans of known rooms."""
from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest

from quake_addon.geometry import (
    convex_hull_2d, distance_to_edges, points_in_polygon, polygon_area, polygon_iou,
    polygon_signed_area, rot_z,
)
from quake_addon.recon.concave_hull import concave_hull_knn, room_outline, voxel_filter_2d
from quake_addon.recon.manhattan_snapping import (
    kmeans_1d, kmeans_1d_aic, principal_axes_angle, snap_polygon,
)
from quake_addon.scene_model.schema import polygon_self_intersections


# --------------------------------------------------------------------------------- synthetic scan
def sample_room_scan(poly, *, seed=0, floor_step=0.01, wall_per_m=3000, wall_noise=0.005,
                     n_outliers=40, outlier_min=0.05, outlier_max=0.5):
    """Projected scan of a room with outline ``poly`` (CCW): a jittered ``floor_step`` grid over
    the inside (floor and ceiling), ``wall_per_m`` points per metre of wall with isotropic
    ``wall_noise`` (m), and ``n_outliers`` isolated points ``outlier_min`` .. ``outlier_max``
    outside the walls (seen through windows, in mirrors).  Shuffled, seeded."""
    rng = np.random.default_rng(seed)
    poly = np.asarray(poly, dtype=np.float64)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], floor_step), np.arange(lo[1], hi[1], floor_step))
    g = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(0.0, floor_step, (gx.size, 2))
    parts = [g[points_in_polygon(g, poly)]]
    n = len(poly)
    lengths = np.array([math.dist(poly[i], poly[(i + 1) % n]) for i in range(n)])
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        t = rng.uniform(0.0, 1.0, int(lengths[i] * wall_per_m))
        parts.append(a + t[:, None] * (b - a) + rng.normal(0.0, wall_noise, (len(t), 2)))
    out = []
    while len(out) < n_outliers:
        i = int(rng.choice(n, p=lengths / lengths.sum()))
        a, b = poly[i], poly[(i + 1) % n]
        e = (b - a) / lengths[i]
        out_normal = np.array([e[1], -e[0]])
        q = a + rng.uniform() * (b - a) + out_normal * rng.uniform(outlier_min, outlier_max)
        if not points_in_polygon(q[None], poly)[0] and distance_to_edges(q[None], poly)[0] > 0.04:
            out.append(q)
    parts.append(np.asarray(out).reshape(-1, 2))
    pts = np.concatenate(parts)
    return pts[rng.permutation(len(pts))]


def place(poly, deg=0.0, shift=(0.0, 0.0)):
    """``poly`` rotated by ``deg`` about the origin, then shifted."""
    return np.asarray(poly, float) @ rot_z(math.radians(deg))[:2, :2].T + np.asarray(shift, float)


RECT = np.array([[0, 0], [7, 0], [7, 4], [0, 4]], float)
L_ROOM = np.array([[0, 0], [6, 0], [6, 1.8], [3.5, 1.8], [3.5, 3], [0, 3]], float)  # notch 2.5x1.2
CHAMFERED = np.array([[0, 0], [6.4, 0], [7, 0.6], [7, 4], [0.3, 4], [0, 3.7]], float)  # 0.6 / 0.3 m
ROOMS = {
    "rect": RECT,
    "rotated": place(RECT, 17.0, (1.3, -2.2)),
    "L": L_ROOM,
    "chamfered": CHAMFERED,
}


@pytest.fixture(scope="module")
def frames():
    """Per room: true polygon, points, room_outline + snap_polygon results and their time."""
    out = {}
    for name, poly in ROOMS.items():
        pts = sample_room_scan(poly, seed=7)
        t0 = time.perf_counter()
        hull, hinfo = room_outline(pts, seed=3)
        snapped, sinfo = snap_polygon(hull)
        out[name] = dict(poly=poly, pts=pts, hull=hull, hinfo=hinfo, snapped=snapped,
                         sinfo=sinfo, seconds=time.perf_counter() - t0)
    return out


def corner_errors(true_poly, got):
    """Distance from every true corner to the nearest vertex of ``got``."""
    d = np.linalg.norm(np.asarray(true_poly)[:, None, :] - np.asarray(got)[None, :, :], axis=2)
    return d.min(axis=1)


def assert_valid_polygon(p):
    assert p.ndim == 2 and p.shape[1] == 2 and len(p) >= 3
    assert polygon_signed_area(p) > 0, "not counter-clockwise"
    assert polygon_self_intersections(p) == [], "not simple"
    assert not np.allclose(p[0], p[-1]), "repeated closing vertex"


# ---------------------------------------------------------------------------------- voxel filter
def test_voxel_filter_means_order_and_thresholds():
    pts = np.array([[0.01, 0.01], [0.03, 0.05], [0.05, 0.09],      # cell (0, 0)
                    [0.15, 0.02],                                  # cell (1, 0)
                    [0.02, 0.31], [0.04, 0.33]])                   # cell (0, 3)
    f = voxel_filter_2d(pts, 0.1)
    np.testing.assert_allclose(f, [[0.03, 0.05], [0.03, 0.32], [0.15, 0.02]])  # X index, then Y
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(voxel_filter_2d(pts[rng.permutation(6)], 0.1), f)
    np.testing.assert_allclose(voxel_filter_2d(np.c_[pts, np.ones(6)], 0.1), f)   # Z ignored
    np.testing.assert_allclose(voxel_filter_2d(pts, 0.1, min_points=2),
                               [[0.03, 0.05], [0.03, 0.32]])
    np.testing.assert_allclose(voxel_filter_2d(pts, 0.1, min_fraction=1.5), [[0.03, 0.05]])
    with pytest.raises(ValueError):
        voxel_filter_2d(pts, 0.0)


# ------------------------------------------------------------------------------------- the rooms
def test_rectangle_room(frames):
    r = frames["rect"]
    assert_valid_polygon(r["snapped"])
    assert len(r["snapped"]) == 4
    assert corner_errors(r["poly"], r["snapped"]).max() <= 0.03
    assert polygon_iou(r["poly"], r["snapped"]) >= 0.99
    assert r["sinfo"]["n_before"] == len(r["hull"]) > 50 and r["sinfo"]["n_after"] == 4
    assert r["sinfo"]["k_x"] == 2 and r["sinfo"]["k_y"] == 2          # one grid line per wall
    assert_valid_polygon(r["hull"])
    # the hull holds every filtered point except the sparse ones it leaves out
    filt = voxel_filter_2d(r["pts"], 0.1, min_fraction=0.05)
    inside = points_in_polygon(filt, r["hull"]) | (distance_to_edges(filt, r["hull"]) < 1e-9)
    assert inside.mean() > 0.999
    info = r["hinfo"]
    assert info["tries"] >= 1 and info["k"] >= 3 and info["n_vertices"] == len(r["hull"])
    assert info["n_filtered"] == len(filt) and info["min_width"] >= 1.0
    assert np.isclose(np.linalg.norm(info["direction"]), 1.0) and info["start"].shape == (2,)


def test_rotated_translated_room(frames):
    r = frames["rotated"]
    assert_valid_polygon(r["snapped"])
    assert len(r["snapped"]) == 4
    assert corner_errors(r["poly"], r["snapped"]).max() <= 0.03
    assert polygon_iou(r["poly"], r["snapped"]) >= 0.99
    for ang in (principal_axes_angle(r["hull"]), r["sinfo"]["angle"]):
        assert 0.0 <= ang < math.pi / 2
        assert abs((math.degrees(ang) - 17.0 + 45.0) % 90.0 - 45.0) <= 0.5


def test_l_shaped_room(frames):
    r = frames["L"]
    assert_valid_polygon(r["snapped"])
    assert len(r["snapped"]) == 6
    assert corner_errors(r["poly"], r["snapped"]).max() <= 0.03
    assert polygon_iou(r["poly"], r["snapped"]) >= 0.98


def test_chamfered_room_keeps_chamfers(frames):
    r = frames["chamfered"]
    s = r["snapped"]
    assert_valid_polygon(s)
    assert len(s) == 6
    assert corner_errors(r["poly"], s).max() <= 0.03
    near = np.linalg.norm(r["poly"][:, None] - s[None], axis=2).argmin(axis=1)
    assert len(set(near.tolist())) == 6
    for i, j in ((1, 2), (5, 0)):                    # the 0.6 m and the 0.3 m chamfer
        true_len = math.dist(r["poly"][i], r["poly"][j])
        assert abs(math.dist(s[near[i]], s[near[j]]) - true_len) <= 0.05


def test_slanted_wall_stays_slanted():
    # partial Manhattan: a wall 14 degrees off the axes is neither snapped nor turned into steps
    trapezoid = np.array([[0, 0], [6, 0], [5, 4], [0, 4]], float)
    hull, _ = room_outline(sample_room_scan(trapezoid, seed=2), seed=2)
    s, info = snap_polygon(hull)
    assert_valid_polygon(s)
    assert len(s) == 4 and corner_errors(trapezoid, s).max() <= 0.03
    assert abs(math.degrees(info["angle"]) % 90.0 - 0.0) < 0.5 or \
        abs(math.degrees(info["angle"]) % 90.0 - 90.0) < 0.5


def test_room_outline_is_fast_enough(frames):
    # a loose guard against accidental quadratic blow-ups (3e5 raw points, ~3e3 filtered)
    assert max(r["seconds"] for r in frames.values()) < 10.0


# ---------------------------------------------------------------------------- rejection sampling
def test_rejection_sampling_skips_outlier_clusters():
    # dense reflections outside the room survive even the plain thesis filter; hulls started in
    # them span less than 1 m and are rejected (later starts come from outside them) until a
    # start on the room's boundary is drawn
    rng = np.random.default_rng(5)
    pts = sample_room_scan(RECT, seed=5, n_outliers=0)
    centres = [[8.3, 1.0], [8.3, 3.0], [3.5, -1.3], [3.5, 5.3], [-1.3, 2.0], [8.0, -1.0],
               [-1.0, 5.0]]
    blobs = [c + rng.normal(0.0, 0.1, (2000, 2)) for c in centres]
    hull, info = room_outline(np.concatenate([pts, *blobs]), seed=1, min_cell_fraction=0.0)
    assert info["tries"] >= 3
    assert all("spans only" in why for why in info["rejected"])
    snapped, _ = snap_polygon(hull)
    assert len(snapped) == 4 and corner_errors(RECT, snapped).max() <= 0.03


def test_room_outline_rejects_a_narrow_strip():
    rng = np.random.default_rng(2)
    strip = rng.uniform([0.0, 0.0], [4.0, 0.5], (40000, 2))
    with pytest.raises(ValueError, match="spans only"):
        room_outline(strip, min_span_m=1.0, max_tries=5)
    with pytest.raises(ValueError, match="no acceptable hull in 1 tries"):
        room_outline(strip, min_span_m=1.0, max_tries=1)
    hull, info = room_outline(strip, min_span_m=0.3)        # a wider tolerance accepts it
    assert 0.3 <= info["min_width"] < 0.5


def test_determinism():
    pts = sample_room_scan(L_ROOM, seed=11)
    a_hull, a_info = room_outline(pts, seed=4)
    b_hull, b_info = room_outline(pts.copy(), seed=4)
    np.testing.assert_array_equal(a_hull, b_hull)
    np.testing.assert_array_equal(a_info["start"], b_info["start"])
    assert a_info["tries"] == b_info["tries"] and a_info["k"] == b_info["k"]
    sa, ia = snap_polygon(a_hull)
    sb, ib = snap_polygon(b_hull)
    np.testing.assert_array_equal(sa, sb)
    assert ia["angle"] == ib["angle"]
    np.testing.assert_array_equal(ia["aic_x"], ib["aic_x"])
    np.testing.assert_array_equal(sample_room_scan(L_ROOM, seed=11), pts)


# ---------------------------------------------------------------------------------- concave hull
C_SHAPE = np.array([[0, 0], [4, 0], [4, 1.2], [1, 1.2], [1, 2.8], [4, 2.8], [4, 4], [0, 4]], float)


def c_shape_points(seed=0):
    rng = np.random.default_rng(seed)
    inner = rng.uniform(0, 4, (6000, 2))
    inner = inner[points_in_polygon(inner, C_SHAPE)][:2400]
    edge = []
    for i in range(len(C_SHAPE)):
        a, b = C_SHAPE[i], C_SHAPE[(i + 1) % len(C_SHAPE)]
        t = np.arange(0.0, 1.0, 0.05 / math.dist(a, b))
        edge.append(a + t[:, None] * (b - a))
    return np.concatenate([inner, *edge])


def test_concave_hull_follows_the_concavity():
    pts = c_shape_points()
    assert 2500 < len(pts) < 3500
    t0 = time.perf_counter()
    hull = concave_hull_knn(pts, 3)
    elapsed = time.perf_counter() - t0
    assert_valid_polygon(hull)
    true_area = polygon_area(C_SHAPE)
    assert abs(polygon_area(hull) - true_area) <= 0.05 * true_area
    assert polygon_area(hull) < 0.8 * polygon_area(convex_hull_2d(pts))
    inside = points_in_polygon(pts, hull) | (distance_to_edges(pts, hull) <= 1e-7)
    assert inside.all()                                    # Moreira's acceptance test
    assert elapsed < 5.0                                   # loose: well under a second normally
    # the hull's vertices are input points
    assert np.all(np.min(np.linalg.norm(hull[:, None] - pts[None], axis=2), axis=1) == 0)


def test_concave_hull_start_and_errors():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], float)
    h = concave_hull_knn(sq, 3)
    assert_valid_polygon(h)
    assert polygon_area(h) == pytest.approx(1.0)
    h2 = concave_hull_knn(sq, 3, start=2, direction=(1, 1))
    assert polygon_area(h2) == pytest.approx(1.0) and tuple(h2[0]) == (1.0, 1.0)
    tri = concave_hull_knn(np.array([[0, 0], [0, 1], [1, 0]], float))
    assert polygon_signed_area(tri) > 0
    with pytest.raises(ValueError, match="at least 3"):
        concave_hull_knn(np.array([[0, 0], [1, 1], [1, 1]], float))
    with pytest.raises(ValueError, match="collinear"):
        concave_hull_knn(np.c_[np.arange(5.0), np.arange(5.0)])
    # a ring of points with one point far inside: Moreira's test can't be met with tiny k_max
    ring = np.c_[np.cos(np.linspace(0, 2 * np.pi, 40, endpoint=False)),
                 np.sin(np.linspace(0, 2 * np.pi, 40, endpoint=False))]
    spiky = np.vstack([ring, [[3.0, 0.0]]])
    with pytest.raises(ValueError, match="k_max"):
        concave_hull_knn(spiky, 3, k_max=4)
    h3 = concave_hull_knn(spiky, 3)
    assert points_in_polygon(np.array([[0.0, 0.0]]), h3)[0]
    assert np.any(np.all(h3 == [3.0, 0.0], axis=1))


# ------------------------------------------------------------------------------------- k-means
def test_kmeans_1d_aic_picks_the_number_of_clusters():
    rng = np.random.default_rng(1)
    three = np.concatenate([rng.normal(0.0, 0.01, 30), rng.normal(1.0, 0.01, 12),
                            rng.normal(2.5, 0.01, 6)])
    c, info = kmeans_1d_aic(three, sigma=0.05)
    assert info["k"] == 3
    np.testing.assert_allclose(c, [0.0, 1.0, 2.5], atol=0.01)
    assert len(info["aic"]) == min(40, len(np.unique(three))) and np.argmin(info["aic"]) == 2
    assert np.array_equal(np.bincount(info["labels"]), [30, 12, 6])
    one = rng.normal(3.0, 0.01, 25)
    c1, info1 = kmeans_1d_aic(one)
    assert info1["k"] == 1 and abs(c1[0] - one.mean()) < 1e-12
    assert kmeans_1d_aic([2.0])[1]["k"] == 1


def test_kmeans_1d_exact_and_lloyd():
    rng = np.random.default_rng(3)
    for _ in range(60):
        x = np.round(rng.normal(0, 1, int(rng.integers(1, 8))), 2)
        k = int(rng.integers(1, len(x) + 1))
        c, lab = kmeans_1d(x, k)
        assert np.all(np.diff(c) > 0) and np.array_equal(lab, np.abs(x[:, None] - c).argmin(1))
        xs, kk = np.sort(x), min(k, len(np.unique(x)))
        best = min(sum(((s - s.mean()) ** 2).sum() for s in np.split(xs, cuts))
                   for cuts in itertools.combinations(range(1, len(x)), kk - 1))
        assert ((x - c[lab]) ** 2).sum() == pytest.approx(best, abs=1e-12)
        cl, ll = kmeans_1d(x, k, method="lloyd")
        assert ((x - cl[ll]) ** 2).sum() >= best - 1e-12
        np.testing.assert_array_equal(kmeans_1d(x, k, method="lloyd")[0], cl)
    with pytest.raises(ValueError):
        kmeans_1d([1.0, 2.0], 0)
    with pytest.raises(ValueError):
        kmeans_1d([1.0, 2.0], 1, method="nope")


# ------------------------------------------------------------------------------------- snapping
def test_principal_axes_angle_is_not_quantised():
    for deg in (0.0, 17.3, 44.9, 63.21, 89.7):
        p = place(L_ROOM, deg)
        got = math.degrees(principal_axes_angle(p))
        assert abs((got - deg + 45.0) % 90.0 - 45.0) < 1e-6
        assert 0.0 <= got < 90.0
    coarse = math.degrees(principal_axes_angle(place(RECT, 17.3), refine=False))
    assert coarse == pytest.approx(17.5)                 # the bare histogram mode: bin centre


def test_snap_polygon_on_a_noisy_dense_outline():
    rng = np.random.default_rng(4)
    # L_ROOM walked at 5 cm steps (clockwise input), 8 mm vertex noise, rotated 30°
    pts = []
    for i in range(len(L_ROOM)):
        a, b = L_ROOM[i], L_ROOM[(i + 1) % len(L_ROOM)]
        t = np.arange(0.0, 1.0, 0.05 / math.dist(a, b))
        pts.append(a + t[:, None] * (b - a))
    noisy = place(np.concatenate(pts) + rng.normal(0.0, 0.008, (sum(map(len, pts)), 2)), 30.0)
    s, info = snap_polygon(noisy[::-1])
    assert_valid_polygon(s)
    assert len(s) == 6 and info["n_after"] == 6 and not info["fallback"]
    assert corner_errors(place(L_ROOM, 30.0), s).max() <= 0.02
    assert info["k_x"] == 3 and info["k_y"] == 3
    # edges are exactly parallel to the principal axes after snapping
    e = np.roll(s, -1, axis=0) - s
    rel = (np.degrees(np.arctan2(e[:, 1], e[:, 0])) - math.degrees(info["angle"])) % 90.0
    assert np.all(np.minimum(rel, 90.0 - rel) < 1e-6)
    with pytest.raises(ValueError):
        snap_polygon(noisy[:2])
