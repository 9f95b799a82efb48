"""Range-grid preprocessing (thesis 3.2.3): geometry, trilateral filter, normals, point clouds.

Synthetic scans are ray-cast analytically (a box room seen from inside, a box 0.5 m in front of a
wall, a thin pole and a thin shelf board for depth edges) through the same beam model as the
scanner, with 10 mm Gaussian range noise, intensity noise, dropouts (error codes) and a window that
returns nothing.  Real PCL files check the readers.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from quake_addon.errors import QuakeError
from quake_addon.preprocess import (DMIN_MM, PointCloud, beam_directions, edge_migration, equirect_view,
                                    filter_ranges_mm, from_grid, front_half_mask, gaussian_range_filter,
                                    grid_normals, grid_points, is_full_turn, normal_angle_errors,
                                    normal_image, range_errors, ray_origins, read_point_cloud,
                                    spot_pose_matrix, trilateral_filter, write_ply)

SCANS = Path(__file__).resolve().parent / "data" / "scans"

# ------------------------------------------------------------------------------ synthetic scene
ROOM = ((-2.0, 3.0), (-2.5, 2.0), (0.0, 2.6))
ROOM_ALBEDO = (0.5, 0.9, 0.7, 0.75, 0.8, 0.65)          # floor, ceiling, x-, x+, y-, y+ walls
OBJECTS = [  # id, min corner, max corner, albedo
    (6, (2.0, -0.5, 0.0), (2.5, 0.5, 1.0), 0.3),        # box 0.5 m in front of the x+ wall
    (7, (1.0, 1.0, 0.0), (1.04, 1.04, 2.6), 0.2),       # thin pole, floor to ceiling (~3 scanlines wide)
    (8, (-2.0, -1.0, 1.50), (-1.6, 0.5, 1.53), 0.45),   # thin shelf board on the x- wall (~3 steps)
]
POSE = {"location": (0.3, -0.2, 1.2), "yaw": 0.4, "tilt": (0.004, -0.006)}
NOISE_M = 0.010
INTENSITY_NOISE = 30.0


def _cast(o, d):
    """Nearest hit of rays (o, d) in the scene: distance, normal facing the ray, object id, face id."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
    shape = d.shape[:-1]
    t_best = np.full(shape, np.inf)
    normal = np.zeros(d.shape)
    oid = np.full(shape, -1)
    face = np.full(shape, -1)
    albedo = np.zeros(shape)
    faces_of_axis = {0: (2, 3), 1: (4, 5), 2: (0, 1)}
    for ax in range(3):  # the room, from inside: where each ray leaves the box
        lo, hi = ROOM[ax]
        with np.errstate(invalid="ignore"):
            t = np.where(d[..., ax] > 0, (hi - o[..., ax]) * inv[..., ax], (lo - o[..., ax]) * inv[..., ax])
        t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
        better = t < t_best
        fid = np.where(d[..., ax] > 0, faces_of_axis[ax][1], faces_of_axis[ax][0])
        t_best = np.where(better, t, t_best)
        oid = np.where(better, fid, oid)
        face = np.where(better, fid, face)
        albedo = np.where(better, np.asarray(ROOM_ALBEDO)[fid], albedo)
        n = np.zeros(d.shape)
        n[..., ax] = -np.sign(d[..., ax])
        normal = np.where(better[..., None], n, normal)
    for bid, lo, hi, a in OBJECTS:  # solid boxes: slab test, where each ray enters
        tn = np.full(shape, -np.inf)
        tf = np.full(shape, np.inf)
        nax = np.zeros(shape, int)
        for ax in range(3):
            with np.errstate(invalid="ignore", divide="ignore"):
                t1 = (lo[ax] - o[..., ax]) * inv[..., ax]
                t2 = (hi[ax] - o[..., ax]) * inv[..., ax]
            tmin = np.minimum(t1, t2)
            nax = np.where(tmin > tn, ax, nax)
            tn = np.maximum(tn, tmin)
            tf = np.minimum(tf, np.maximum(t1, t2))
        hit = (tn <= tf) & (tn > 0) & (tn < t_best)
        dn = np.take_along_axis(d, nax[..., None], -1)[..., 0]
        n = np.zeros(d.shape)
        np.put_along_axis(n, nax[..., None], -np.sign(dn)[..., None], -1)
        t_best = np.where(hit, tn, t_best)
        oid = np.where(hit, bid, oid)
        face = np.where(hit, bid * 10 + nax * 2 + (dn > 0), face)
        normal = np.where(hit[..., None], n, normal)
        albedo = np.where(hit, a, albedo)
    return t_best, normal, oid, face, albedo


def make_scan(K=720, seed=1):
    """A full-turn synthetic spot: raw ranges (mm, with codes), intensity, and the ground truth."""
    rng = np.random.default_rng(seed)
    psi = np.radians(np.arange(K) * 360.0 / K) + rng.normal(0, np.radians(0.03), K)  # servo jitter, measured
    M = spot_pose_matrix(POSE)
    dirs = beam_directions(psi) @ M[:3, :3].T
    origins = ray_origins(psi, POSE)
    t, normal, oid, face, albedo = _cast(np.broadcast_to(origins[:, None, :], dirs.shape), dirs)
    cos_inc = np.abs(np.einsum("ijk,ijk->ij", normal, dirs))
    inten = albedo * 12000 * (0.3 + 0.7 * cos_inc) / (1 + 0.1 * t * t) + rng.normal(0, INTENSITY_NOISE, t.shape)
    inten = np.clip(np.rint(inten), 0, 2 ** 15).astype(np.int32)
    ranges = np.rint((t + rng.normal(0, NOISE_M, t.shape)) * 1000).astype(np.int32)
    P_true = origins[:, None, :] + dirs * t[..., None]
    window = (face == 3) & (np.abs(P_true[..., 1] - 1.2) < 0.4) & (np.abs(P_true[..., 2] - 1.5) < 0.5)
    invalid = (rng.random(t.shape) < 0.01) | window
    ranges[invalid] = rng.integers(0, 6, int(invalid.sum()))   # error codes 1..5 (and 0)
    inten[window] = 0
    return {"psi": psi, "ranges": ranges, "intensity": inten, "true_m": t, "P_true": P_true, "normal": normal,
            "oid": oid, "face": face, "invalid": invalid, "window": window, "origins": origins}


@pytest.fixture(scope="module")
def scan():
    return make_scan()


@pytest.fixture(scope="module")
def processed(scan):
    psi, origins = scan["psi"], scan["origins"]
    assert is_full_turn(psi)
    raw_valid = scan["ranges"] >= DMIN_MM
    t0, c0 = time.perf_counter(), time.process_time()
    tri_mm = filter_ranges_mm(scan["ranges"], scan["intensity"], wrap_rows=True)
    t_tri = (time.perf_counter() - t0, time.process_time() - c0)
    t0, c0 = time.perf_counter(), time.process_time()
    tri0_mm = filter_ranges_mm(scan["ranges"], scan["intensity"], wrap_rows=True, order=0)
    t_tri0 = (time.perf_counter() - t0, time.process_time() - c0)
    gauss_m = gaussian_range_filter(np.where(raw_valid, scan["ranges"] * 1e-3, np.nan), raw_valid, wrap_rows=True)
    out = {"time_order1": t_tri, "time_order0": t_tri0, "raw_valid": raw_valid, "tri_mm": tri_mm}
    for name, rng_mm in (("raw", scan["ranges"]), ("tri", tri_mm), ("tri0", tri0_mm), ("gauss", gauss_m * 1e3)):
        P, valid = grid_points(rng_mm, psi, POSE)
        N, nvalid = grid_normals(P, valid, origins, wrap_rows=True)
        out[name] = {"P": P, "valid": valid, "N": N, "nvalid": nvalid,
                     "range_m": np.linalg.norm(P - origins[:, None, :], axis=2)}
    planar = np.zeros(scan["face"].shape, bool)
    for fid in np.unique(scan["face"]):  # away from every crease, edge and hole by 4 px
        planar |= binary_erosion((scan["face"] == fid) & ~scan["invalid"], np.ones((9, 9), bool))
    out["planar"] = planar
    return out


# ------------------------------------------------------------------------------ geometry
def test_beam_directions_follow_the_documented_frames():
    psi = np.radians([0.0, 90.0, 30.0])
    d = beam_directions(psi)
    assert d.shape == (3, 1081, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(d[:, 540], [[0, 0, 1]] * 3, atol=1e-12)           # α = 0: straight up
    np.testing.assert_allclose(d[0, 540 + 360], [1, 0, 0], atol=1e-12)           # α = +90° towards head +x
    np.testing.assert_allclose(d[1, 540 + 360], [0, 1, 0], atol=1e-12)           # head turned 90° about z
    np.testing.assert_allclose(d[0, 540 - 360], [-1, 0, 0], atol=1e-12)          # α = −90°
    a = math.radians(135.0)
    np.testing.assert_allclose(d[2, 1080], [math.sin(a) * math.cos(psi[2]), math.sin(a) * math.sin(psi[2]),
                                            math.cos(a)], atol=1e-12)


def test_grid_points_pose_offset_and_error_codes():
    psi = np.radians([0.0, 45.0])
    ranges = np.full((2, 1081), 2000, dtype=np.int32)
    ranges[0, :6] = [0, 1, 2, 3, 4, 5]
    ranges[1, 10] = 22
    ranges[1, 11] = 23
    pose = {"location": (1.0, 2.0, 0.5), "yaw": 0.3, "roll": 0.01, "pitch": -0.02}
    off = (0.01, 0.02, 0.03)
    P, valid = grid_points(ranges, psi, pose, lrf_offset=off)
    assert P.shape == (2, 1081, 3) and valid.shape == (2, 1081)
    assert not valid[0, :6].any() and not valid[1, 10] and valid[1, 11]
    assert np.isnan(P[~valid]).all() and np.isfinite(P[valid]).all()
    assert valid.sum() == 2 * 1081 - 7
    # one point by hand: T · Rz(yaw) · Ry(pitch) · Rx(roll) · Rz(ψ) · (offset + r · (sin α, 0, cos α))
    s, k = 1, 700
    alpha = (k - 540) * 2 * math.pi / 1440
    cz, sz = math.cos(psi[s]), math.sin(psi[s])
    head = np.array(off) + 2.0 * np.array([math.sin(alpha), 0.0, math.cos(alpha)])
    base = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ head
    y, p, r = 0.3, -0.02, 0.01
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    np.testing.assert_allclose(P[s, k], Rz @ Ry @ Rx @ base + [1.0, 2.0, 0.5], atol=1e-12)
    # the other ways to give the same pose
    for other in (((1.0, 2.0, 0.5), 0.3, 0.01, -0.02), spot_pose_matrix(pose),
                  {"location": (1.0, 2.0, 0.5), "yaw_deg": math.degrees(0.3), "tilt": (0.01, -0.02)}):
        np.testing.assert_allclose(grid_points(ranges, psi, other, lrf_offset=off)[0][valid], P[valid], atol=1e-12)
    np.testing.assert_allclose(ray_origins(psi, pose, off)[s], Rz @ Ry @ Rx @ (
        np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ off) + [1.0, 2.0, 0.5], atol=1e-12)


def test_equirect_view_nearest_lookup_and_half_plane_choice():
    K = 720
    psi = np.radians(np.arange(K) * 0.5)
    rows, steps = np.meshgrid(np.arange(K), np.arange(1081), indexing="ij")
    code = rows * 10000 + steps + 1                      # 0 = nothing
    img = equirect_view(code, psi, width=720, height=360)
    assert img.shape == (360, 720)
    seen = img[img > 0]
    assert ((seen - 1) % 10000 >= 540).all()             # a full turn: the front half-plane only
    assert (img[-40:] == 0).all()                        # the cone below the scanner is never seen
    # the pixel looking along azimuth θ, elevation φ shows scanline ψ ≈ θ, step 540 + (90° − φ)/0.25°
    theta, phi = math.radians(60.25), math.radians(20.25)
    u = int((math.pi - theta) / (2 * math.pi) * 720) % 720
    v = int((math.pi / 2 - phi) / math.pi * 360)
    val = int(img[v, u]) - 1
    assert abs(val // 10000 * 0.5 - 60.25) <= 0.5
    assert abs((val % 10000 - 540) * 0.25 - (90 - 20.25)) <= 0.5
    # a half turn: the other azimuths come from the back half-plane
    half = equirect_view(code[:360], psi[:360], width=720, height=360)
    got = half[half > 0] - 1
    assert ((got % 10000) < 540).any() and ((got % 10000) >= 540).any()
    assert (half[:265] > 0).all() and (half[275:] == 0).all()    # elevations −45° .. 90° seen
    # colour images pass through
    rgb = equirect_view(np.dstack([code % 256] * 3).astype(np.uint8), psi, 64, 32)
    assert rgb.shape == (32, 64, 3) and rgb.dtype == np.uint8
    assert front_half_mask(psi)[:, 540:].all() and not front_half_mask(psi)[:, :540].any()
    assert front_half_mask(psi[:360]).all()


# ------------------------------------------------------------------------------ filter quality
def test_normals_planar_error_raw_vs_filtered(processed, scan):
    planar = processed["planar"]
    med = {}
    for name in ("raw", "tri", "tri0", "gauss"):
        e = normal_angle_errors(processed[name]["N"], scan["normal"], planar)
        assert e.size > 0.9 * planar.sum()
        med[name] = float(np.median(e))
    print(f"\nmedian normal error on planes: raw {med['raw']:.2f} deg, trilateral {med['tri']:.2f} deg "
          f"(order 0: {med['tri0']:.2f} deg), Gaussian {med['gauss']:.2f} deg")
    assert med["raw"] > 10.0
    assert med["tri"] <= 3.0
    assert med["tri"] < med["raw"] / 5


def test_filter_does_not_blur_edges(processed, scan):
    mig = {name: edge_migration(processed[name]["P"], scan["oid"], scan["P_true"], processed[name]["valid"],
                                origin=POSE["location"]) for name in ("raw", "tri", "tri0", "gauss")}
    print(f"\nedge migration: raw {mig['raw']:.4f}, trilateral {mig['tri']:.4f} (order 0: {mig['tri0']:.4f}), "
          f"Gaussian {mig['gauss']:.4f}")
    assert mig["tri"] < 0.02
    assert mig["tri0"] < 0.02
    assert mig["gauss"] > 0.03
    assert mig["tri"] < 0.2 * mig["gauss"]
    # and the thin pole keeps its depth: its filtered points stay within 3 cm of the truth
    pole = (scan["oid"] == 7) & processed["raw_valid"]
    err = np.abs(processed["tri"]["range_m"][pole] - scan["true_m"][pole])
    gerr = np.abs(processed["gauss"]["range_m"][pole] - scan["true_m"][pole])
    assert np.percentile(err, 95) < 0.03 < np.percentile(gerr, 95)


def test_filter_lowers_range_error(processed, scan):
    valid = processed["raw_valid"]
    raw = range_errors(processed["raw"]["range_m"], scan["true_m"], valid)
    tri = range_errors(processed["tri"]["range_m"], scan["true_m"], valid)
    planar = range_errors(processed["tri"]["range_m"], scan["true_m"], processed["planar"])
    print(f"\nrange RMS: raw {raw['rms'] * 1e3:.2f} mm, trilateral {tri['rms'] * 1e3:.2f} mm "
          f"(on planes {planar['rms'] * 1e3:.2f} mm, bias {planar['mean'] * 1e3:+.2f} mm)")
    assert raw["n"] == tri["n"] == int(valid.sum())
    assert 0.009 < raw["rms"] < 0.011
    assert tri["rms"] < 0.5 * raw["rms"]
    assert planar["rms"] < 0.003 and abs(planar["mean"]) < 0.002


def test_invalid_pixels_stay_invalid_and_do_not_leak(processed, scan):
    valid = processed["raw_valid"]
    tri_mm = processed["tri_mm"]
    np.testing.assert_array_equal(tri_mm[~valid], scan["ranges"][~valid])        # codes kept as sent
    np.testing.assert_array_equal(processed["tri"]["valid"], valid)
    assert not processed["tri"]["nvalid"][~valid].any()
    # without range and intensity terms only the mask keeps the codes (≈ 0 m) out of their neighbours
    D = np.where(valid, scan["ranges"] * 1e-3, 0.0)
    spatial_only = trilateral_filter(D, scan["intensity"], valid, distance_sigma_m=np.inf,
                                     intensity_sigma=np.inf, wrap_rows=True)
    near = ~binary_erosion(~scan["window"], np.ones((7, 7), bool), border_value=1) & ~scan["window"]
    only_wall = binary_erosion(scan["face"] == 3, np.ones((13, 13), bool))   # no other surface in reach
    rim = near & only_wall & valid
    assert rim.sum() > 100
    err = np.abs(spatial_only[rim] - scan["true_m"][rim])
    assert err.max() < 0.02
    np.testing.assert_array_equal(spatial_only[~valid], 0.0)
    # a tiny grid: the value under an invalid pixel has no influence at all
    rng = np.random.default_rng(3)
    small = 2.0 + 0.01 * rng.standard_normal((9, 9))
    inten = np.full((9, 9), 1000.0)
    mask = np.ones((9, 9), bool)
    mask[4, 4] = False
    a = trilateral_filter(np.where(mask, small, 0.003), inten, mask)
    b = trilateral_filter(np.where(mask, small, 2.0), inten, mask)
    assert a[4, 4] == 0.003 and b[4, 4] == 2.0
    np.testing.assert_array_equal(a[mask], b[mask])
    g = gaussian_range_filter(np.where(mask, small, 0.003), mask)
    assert g[4, 4] == 0.003 and abs(g[4, 3] - 2.0) < 0.05


def test_normals_face_the_scanner_and_stop_at_depth_jumps(processed, scan):
    tri = processed["tri"]
    N, ok, P = tri["N"], tri["nvalid"], tri["P"]
    rel = P - scan["origins"][:, None, :]
    assert (np.einsum("ijk,ijk->ij", N[ok][None], rel[ok][None]) < 0).all()
    assert np.isnan(N[~ok]).all()
    assert ok[processed["planar"]].mean() > 0.97
    # pixels whose neighbour lies on another object 0.2 m or more away get no normal
    jump = np.zeros(ok.shape, bool)
    d = scan["true_m"]
    for a, b in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                 ((slice(0, -1), slice(None)), (slice(1, None), slice(None)))):
        j = (scan["oid"][a] != scan["oid"][b]) & (np.abs(d[a] - d[b]) > 0.2)
        jump[a] |= j
        jump[b] |= j
    jump &= processed["raw_valid"]
    assert jump.sum() > 500
    assert ok[jump].mean() < 0.05
    # mirrored grid (steps reversed): the cross product flips, the orientation still faces the scanner
    Nm, okm = grid_normals(P[:, ::-1], tri["valid"][:, ::-1], scan["origins"], wrap_rows=True)
    np.testing.assert_allclose(Nm[okm], N[:, ::-1][okm], atol=1e-5)


def test_normal_image_colours():
    N = np.array([[[0, 0, 1], [1, 0, 0], [np.nan, np.nan, np.nan]]], dtype=np.float32)
    img = normal_image(N)
    assert img.dtype == np.uint8 and img.shape == (1, 3, 3)
    assert img[0, 0].tolist() == [128, 128, 255] and img[0, 1].tolist() == [255, 128, 128]
    assert img[0, 2].tolist() == [0, 0, 0]


def test_metric_helpers_on_known_values():
    n = np.array([[0, 0, 1], [0, 0, 1], [0, 0, -1], [np.nan, 0, 0]], float)
    t = np.array([[0, 0, 1], [1, 0, 0], [0, 0, 1], [0, 0, 1]], float)
    np.testing.assert_allclose(normal_angle_errors(n, t), [0, 90, 180], atol=1e-9)
    np.testing.assert_allclose(normal_angle_errors(n, t, oriented=False), [0, 90, 0], atol=1e-9)
    np.testing.assert_allclose(normal_angle_errors(n, t, np.array([1, 0, 1, 1], bool)), [0, 180], atol=1e-9)
    r = range_errors(np.array([1.0, 2.0, np.nan, 4.5]), np.array([1.0, 1.5, 3.0, 4.0]))
    assert r["n"] == 3 and r["max"] == 0.5 and abs(r["rms"] - math.sqrt(0.5 / 3)) < 1e-12
    assert abs(r["mean"] - 1 / 3) < 1e-12
    # a two-surface grid: columns < 10 at 1 m, the rest at 2 m; move two near-edge points across
    H, W = 5, 20
    z = np.where(np.arange(W) < 10, 1.0, 2.0)[None, :].repeat(H, 0)
    P_true = np.stack([np.broadcast_to(np.arange(W) * 0.01, (H, W)), np.broadcast_to(np.arange(H)[:, None] * 0.01,
                                                                                      (H, W)), z], axis=2)
    ids = np.where(np.arange(W) < 10, 0, 1)[None, :].repeat(H, 0)
    moved = P_true.copy()
    moved[2, 9, 2] = 1.8     # closer to the far surface now
    moved[3, 11, 2] = 1.6    # 0.4 m moved but still nearer its own surface
    frac, band, mig = edge_migration(moved, ids, P_true, band_px=2, return_masks=True)
    assert band.sum() == H * 6 and mig.sum() == 1 and mig[2, 9]
    assert frac == pytest.approx(1 / (H * 6))
    assert edge_migration(P_true, ids, P_true) == 0.0


def test_filter_runtime_full_grid(processed):
    """(h) printed, not asserted: the whole 720 x 1081 grid."""
    (w1, c1), (w0, c0) = processed["time_order1"], processed["time_order0"]
    print(f"\ntrilateral filter on 720 x 1081 with {len(os.sched_getaffinity(0))} CPUs (load average "
          f"{os.getloadavg()[0]:.1f}): order 1 {w1:.2f} s wall / {c1:.2f} s CPU, "
          f"order 0 {w0:.2f} s wall / {c0:.2f} s CPU")


# ------------------------------------------------------------------------------ point clouds, PLY
def test_from_grid_and_ply_round_trip_through_open3d(processed, scan, tmp_path):
    import open3d as o3d
    tri = processed["tri"]
    sl = slice(0, 60)
    colors = np.dstack([np.clip(scan["intensity"][sl] // 40, 0, 255)] * 3).astype(np.uint8)
    colors[..., 1] = 7
    cloud = from_grid(tri["P"][sl], tri["valid"][sl], tri["N"][sl], colors, labels=scan["oid"][sl])
    n = int(tri["valid"][sl].sum())
    assert len(cloud) == n and cloud.points.dtype == np.float64 and cloud.normals.dtype == np.float32
    assert cloud.colors.dtype == np.uint8 and cloud.labels.dtype == np.int32
    missing = ~tri["nvalid"][sl][tri["valid"][sl]]
    assert missing.any() and (cloud.normals[missing] == 0).all()       # "no normal" is written as 0
    rows, cols = np.nonzero(tri["valid"][sl])
    np.testing.assert_array_equal(cloud.scanline, rows)
    np.testing.assert_array_equal(cloud.step, cols)

    path = tmp_path / "spot.ply"
    path.write_bytes(b"old")
    write_ply(cloud, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spot.ply"]   # no temporary left behind
    data = path.read_bytes()
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    header = data[:data.index(b"end_header\n") + 11]
    assert b"element vertex %d\n" % n in header
    assert len(data) == len(header) + n * (3 * 8 + 3 * 4 + 3 + 3 * 4)

    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == n
    np.testing.assert_array_equal(np.asarray(pc.points), cloud.points)
    np.testing.assert_allclose(np.asarray(pc.normals), cloud.normals, atol=1e-7)
    np.testing.assert_array_equal(np.rint(np.asarray(pc.colors) * 255).astype(np.uint8), cloud.colors)

    back = read_point_cloud(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.normals, cloud.normals)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_array_equal(back.labels, cloud.labels)
    np.testing.assert_array_equal(back.step, cloud.step)

    bare = PointCloud(cloud.points[:10])
    write_ply(bare, tmp_path / "bare.ply")
    assert len(o3d.io.read_point_cloud(str(tmp_path / "bare.ply")).points) == 10
    b2 = read_point_cloud(tmp_path / "bare.ply")
    assert b2.normals is None and b2.colors is None and len(b2) == 10
    (tmp_path / "cut.ply").write_bytes(data[:len(data) // 2])
    with pytest.raises(QuakeError, match="cut.ply.*truncated"):
        read_point_cloud(tmp_path / "cut.ply")
    (tmp_path / "nohdr.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n")
    with pytest.raises(QuakeError, match="nohdr.ply.*end_header"):
        read_point_cloud(tmp_path / "nohdr.ply")


@pytest.mark.parametrize("ascii_", [False, True])
def test_ply_written_by_open3d_reads_back(tmp_path, ascii_):
    import open3d as o3d
    rng = np.random.default_rng(2)
    pts = rng.random((300, 3))
    nrm = rng.normal(size=(300, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    col = rng.integers(0, 256, (300, 3)) / 255.0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.normals = o3d.utility.Vector3dVector(nrm)
    pc.colors = o3d.utility.Vector3dVector(col)
    path = tmp_path / "o3d.ply"
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii_)
    cloud = read_point_cloud(path)
    np.testing.assert_allclose(cloud.points, pts, atol=1e-6)
    np.testing.assert_allclose(cloud.normals, nrm, atol=1e-5)
    np.testing.assert_array_equal(cloud.colors, np.rint(col * 255).astype(np.uint8))


# ------------------------------------------------------------------------------ real PCD files
@pytest.mark.parametrize("name, count", [("table_scene_lms400_downsampled.pcd", 41049),
                                         ("room_scan1.pcd", 112586)])
def test_real_pcl_files_load(name, count):
    cloud = read_point_cloud(SCANS / name)
    assert len(cloud) == count
    assert np.isfinite(cloud.points).all()
    assert np.ptp(cloud.points, axis=0).max() > 1.0          # metres of real scene, not zeros


def test_organised_pcd_with_nans_and_colours():
    cloud = read_point_cloud(SCANS / "table_scene_mug_stereo_textured.pcd")
    assert 0 < len(cloud) < 307200
    assert len(cloud) == 209280                               # 97,920 NaN points dropped
    assert np.isfinite(cloud.points).all()
    assert cloud.colors is not None and cloud.colors.dtype == np.uint8 and cloud.colors.shape == (len(cloud), 3)
    assert cloud.colors.std() > 5                              # a textured scene, not one flat colour


def test_binary_pcd_round_trip_via_open3d(tmp_path):
    import open3d as o3d
    src = read_point_cloud(SCANS / "table_scene_lms400_downsampled.pcd")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src.points))
    path = tmp_path / "binary.pcd"
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=False, compressed=False)
    assert b"DATA binary\n" in path.read_bytes()[:400]
    np.testing.assert_allclose(read_point_cloud(path).points, src.points, atol=1e-6)


def _corrupt_cases(tmp_path):
    room = (SCANS / "room_scan1.pcd").read_bytes()
    ascii_ = (SCANS / "table_scene_lms400_downsampled.pcd").read_bytes()
    data_at = room.index(b"DATA binary_compressed\n") + 23
    a_at = ascii_.index(b"DATA ascii\n") + 11
    first = ascii_[a_at:ascii_.index(b"\n", a_at)]
    import open3d as o3d
    binary = tmp_path / "bin_src.pcd"
    o3d.io.write_point_cloud(str(binary), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.random.default_rng(0).random((500, 3)))), write_ascii=False)
    b = binary.read_bytes()
    binary.unlink()
    return {
        "empty.pcd": (b"", "empty"),
        "garbage.pcd": (bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)), "header"),
        "compressed_cut.pcd": (room[:len(room) // 2], "truncated"),
        "compressed_header_only.pcd": (room[:data_at], "truncated"),
        "compressed_scrambled.pcd": (room[:data_at + 8] + bytes(x ^ 0x5A for x in room[data_at + 8:data_at + 4000])
                                     + room[data_at + 4000:], "corrupt"),
        "binary_cut.pcd": (b[:len(b) - 100], "truncated"),
        "ascii_cut.pcd": (ascii_[:len(ascii_) // 3], "truncated"),
        "ascii_word.pcd": (ascii_[:a_at] + first.replace(b" ", b" x", 1) + ascii_[a_at + len(first):], "not a number"),
        "no_points.pcd": (b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                          b"WIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA ascii\n", "no points"),
        "no_xyz.pcd": (b"VERSION 0.7\nFIELDS a b\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\n"
                       b"DATA ascii\n1 2\n", "x, y, z"),
        "all_nan.pcd": (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
                        b"POINTS 2\nDATA ascii\nnan nan nan\nnan nan nan\n", "NaN"),
        "bad_header.pcd": (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\n"
                           b"DATA ascii\n1 2 3\n", "corrupt PCD header"),
    }


def test_corrupt_empty_and_missing_pcd_raise_one_clear_error(tmp_path):
    for name, (data, reason) in _corrupt_cases(tmp_path).items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(QuakeError) as info:
            read_point_cloud(path)
        msg = str(info.value)
        assert str(path) in msg and reason.lower() in msg.lower(), (name, msg)
    with pytest.raises(QuakeError, match="missing.pcd: file not found"):
        read_point_cloud(tmp_path / "missing.pcd")
    with pytest.raises(QuakeError, match="not a file"):
        read_point_cloud(tmp_path)
    (tmp_path / "cloud.xyz").write_text("1 2 3\n")
    with pytest.raises(QuakeError, match="cloud.xyz.*unknown point-cloud format"):
        read_point_cloud(tmp_path / "cloud.xyz")
