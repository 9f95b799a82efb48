"""Alignment of scans (thesis 3.3.2): ceiling feature, d_inv, pose tree, ICP, pose graph.

Measured against the virtual room's ground truth (through the evaluation module only) on a small
preprocessed session of the tiny room with three spots, and on PCL's real room scan pair.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from quake_addon.geometry import (apply_transform, invert_transform, rigid_transform, rot_x, rot_z, rotation_angle,
                                  transform_normals, yaw_of)
from quake_addon.recon.ceiling_alignment import ceiling_transform, detect_ceiling
from quake_addon.recon.evaluation import pose_errors, true_spot_poses
from quake_addon.recon.inputs import ReconError, load_scan_inputs
from quake_addon.recon.pose_invariant_similarity import (SimilarityParams, downsample, similarity_distance,
                                                         similarity_matrix, voxel_features)
from quake_addon.recon.pose_tree import prim_tree, tree_order
from quake_addon.recon.scan_alignment import AlignmentParams, align_scans
from recon_fixtures import recon_clouds
from session_fixtures import session_cache_root

DATA = Path(__file__).parent / "data" / "scans"


@pytest.fixture(scope="module")
def tiny3(request):
    return recon_clouds(session_cache_root(request))


@pytest.fixture(scope="module")
def tiny3_scans(tiny3):
    return load_scan_inputs([tiny3[1]])


@pytest.fixture(scope="module")
def tiny3_alignment(tiny3_scans):
    return align_scans(tiny3_scans)


# ------------------------------------------------------------------------------ ceiling (Eq. 3.5)
def test_ceiling_is_found_level_in_every_emulated_scan(tiny3, tiny3_scans):
    truth = true_spot_poses(tiny3[1])
    for s in tiny3_scans:
        res = detect_ceiling(s.cloud.points)
        assert res.found, res.reason
        # the detected normal is the world's up seen from the tilted base: R^T z
        up_in_base = truth[s.name][:3, :3].T @ np.array([0.0, 0.0, 1.0])
        assert math.degrees(math.acos(min(1.0, float(res.normal @ up_in_base)))) < 0.05
        # the ceiling of the tiny room is 2.4 m above the floor, the LRF 1.0 m: 1.4 m above the LRF
        assert res.offset == pytest.approx(1.4, abs=0.01)
        moved = apply_transform(res.transform, s.cloud.points)
        band = moved[moved[:, 2] > -0.02]
        assert np.median(np.abs(band[:, 2])) < 0.005


def test_ceiling_transform_keeps_heading_and_levels_the_plane():
    n = rot_z(0.7) @ rot_x(0.01) @ np.array([0.0, 0.0, 1.0])
    T = ceiling_transform(n, 2.0)
    assert np.allclose(T[:3, :3] @ n, [0, 0, 1], atol=1e-12)
    p = 2.0 * n + np.cross(n, [1.0, 0.0, 0.0]) * 0.5            # a point on the plane
    assert apply_transform(T, p[None])[0, 2] == pytest.approx(0.0, abs=1e-12)
    assert abs(yaw_of(T[:3, :3])) < 1e-3                         # no turn about Z


def test_a_cloud_without_a_ceiling_is_reported_not_forced():
    # the walls of a room without its ceiling: the top band holds vertical planes only
    rng = np.random.default_rng(3)
    u = rng.uniform(0, 4, 20000)
    z = rng.uniform(-1.0, 1.4, 20000)
    walls = np.concatenate([np.column_stack([u, np.zeros_like(u), z]), np.column_stack([np.full_like(u, 4.0), u, z])])
    res = detect_ceiling(walls)
    assert not res.found and "tilted" in res.reason
    assert np.array_equal(res.transform, np.eye(4))


# ------------------------------------------------------------------------ d_inv (Eq. 3.6-3.12)
def test_similarity_recovers_a_known_turn_and_shift(tiny3_scans):
    s = tiny3_scans[0]
    ceil = detect_ceiling(s.cloud.points)
    p = apply_transform(ceil.transform, s.cloud.points)
    n = transform_normals(ceil.transform, s.cloud.normals).astype(float)
    move = rigid_transform(rot_z(math.radians(132.0)), (0.7, -1.1, 0.0))
    q, nq = apply_transform(move, p), transform_normals(move, n)
    D, T, M, cand = similarity_matrix([(p, n, s.cloud.colors), (q, nq, s.cloud.colors)])
    # T[0, 1] maps the moved copy back: close to the inverse of the move (within the 6° sampling)
    err = invert_transform(move) @ invert_transform(T[0, 1])
    assert math.degrees(rotation_angle(err[:3, :3])) <= 3.01
    assert np.linalg.norm(err[:3, 3]) < 0.3
    assert D[0, 1] == D[1, 0] and np.allclose(T[1, 0], invert_transform(T[0, 1]))
    assert len(cand[(0, 1)]) == 3 and np.allclose(cand[(0, 1)][0], T[0, 1])
    # two blocks of rotations (as two worker processes run them) give the same matrix bit for bit
    jobs = []
    split = similarity_matrix([(p, n, s.cloud.colors), (q, nq, s.cloud.colors)],
                              workers=lambda fn, args: jobs.append(len(args)) or [fn(*a) for a in args])
    assert jobs == [2]
    for a, b in zip((D, T, M), split[:3]):
        assert np.array_equal(a, b)
    assert all(np.array_equal(x, y) for k in cand for x, y in zip(cand[k], split[3][k]))


def test_similarity_distance_is_zero_for_identical_voxels_and_grows_with_disagreement():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 2, (5000, 3))
    n = np.tile([0.0, 0.0, 1.0], (5000, 1))
    c = np.full((5000, 3), 100.0)
    a = voxel_features(p, n, c, 0.15)
    assert similarity_distance(a, a) == (0.0, len(a.keys))
    flipped = voxel_features(p, np.tile([1.0, 0.0, 0.0], (5000, 1)), c + 50, 0.15)
    d, m = similarity_distance(a, flipped)
    assert d == pytest.approx(5.0 * 1.0 + 0.01 * math.sqrt(3 * 50 ** 2))      # k_n (1 - 0) + k_c |ΔC|
    far = voxel_features(p + 100.0, n, c, 0.15)
    assert similarity_distance(a, far)[0] == math.inf                            # no common voxels


def test_downsample_averages_per_cell_deterministically():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.2, 0.2, 0.2]])
    nrm = np.array([[0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0]])
    p, n, c = downsample(pts, nrm, None, 0.05)
    assert len(p) == 2 and np.allclose(p[0], [0.02, 0.02, 0.02])
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0) and c is None


# -------------------------------------------------------------------------------- pose tree
def test_prim_builds_the_minimum_spanning_tree():
    D = np.array([[0, 1, 4, 9], [1, 0, 2, 7], [4, 2, 0, 3], [9, 7, 3, 0]], float)
    edges = prim_tree(D, root=0)
    assert edges == [(0, 1), (1, 2), (2, 3)]
    assert tree_order(edges, 4) == [0, 1, 2, 3]
    D[3, :3] = D[:3, 3] = np.inf
    with pytest.raises(ValueError, match=r"\[3\]"):
        prim_tree(D)


def test_alignment_recovers_the_true_poses(tiny3, tiny3_alignment):
    truth = true_spot_poses(tiny3[1])
    res = tiny3_alignment
    assert len(res.tree_edges) == 2 and len(res.edges) == 3          # two tree edges, one loop closure
    est = dict(zip(res.names, res.poses))
    e = pose_errors(est, truth)
    assert e["max_position_m"] < 0.01 and e["max_rotation_deg"] < 0.1
    tree = pose_errors(dict(zip(res.names, res.tree_poses)), truth)
    assert tree["max_position_m"] < 0.02
    assert not res.suspicious
    assert all(ed["fitness"] > 0.8 for ed in res.edges)
    m = res.metrics()
    assert m["scans"] == 3 and m["ceilings_found"] == 3 and m["suspicious_scans"] == 0


def test_alignment_is_deterministic(tiny3_scans, tiny3_alignment):
    again = align_scans(tiny3_scans)
    assert np.allclose(again.poses, tiny3_alignment.poses, atol=1e-9)


def test_a_scan_that_overlaps_too_little_is_flagged(tiny3_scans):
    # keep only a thin slice of one scan: its edge has a low fitness and is reported
    from quake_addon.preprocess.point_cloud import PointCloud
    import dataclasses
    s = tiny3_scans[1]
    pts = s.cloud.points
    keep = np.abs(pts[:, 1]) < 0.4
    cloud = PointCloud(pts[keep], s.cloud.colors[keep], s.cloud.normals[keep])
    broken = dataclasses.replace(s, cloud=cloud)
    params = AlignmentParams(tree=dataclasses.replace(AlignmentParams().tree, min_fitness=0.97))
    res = align_scans([tiny3_scans[0], broken, tiny3_scans[2]], params)
    assert s.name in res.suspicious
    assert any("fitness" in w for w in res.suspicious[s.name])


def test_inputs_name_what_is_wrong(tmp_path):
    with pytest.raises(ReconError, match="no such file"):
        load_scan_inputs([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReconError, match="quake preprocess"):
        load_scan_inputs([tmp_path / "empty"])
    bad = tmp_path / "spot"
    bad.mkdir()
    (bad / "spot.json").write_text("{not json")
    (bad / "cloud.ply").write_bytes(b"")
    with pytest.raises(ReconError, match="spot.json"):
        load_scan_inputs([bad])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ReconError, match="not a point cloud"):
        load_scan_inputs([tmp_path / "notes.txt"])


# ---------------------------------------------------------------------------- real PCL pair
def test_real_pcl_room_pair_registers_near_the_odometry_guess_and_consistently():
    scans = load_scan_inputs([DATA / "room_scan1.pcd", DATA / "room_scan2.pcd"])
    res = align_scans(scans)
    T21 = invert_transform(res.poses[0]) @ res.poses[1]          # scan 2 into scan 1
    guess = rigid_transform(rot_z(0.6931), (1.794, 0.720, 0.0))   # PCL NDT tutorial's odometry guess
    d = invert_transform(guess) @ T21
    assert math.degrees(rotation_angle(d[:3, :3])) < 5.0
    assert np.linalg.norm(d[:3, 3]) < 1.0
    edge = res.edges[0]
    assert edge["fitness"] > 0.5 and edge["rmse_m"] < 0.05
    back = align_scans(scans[::-1])
    T12 = invert_transform(back.poses[0]) @ back.poses[1]
    loop = T12 @ T21
    assert np.linalg.norm(loop[:3, 3]) < 0.03 and math.degrees(rotation_angle(loop[:3, :3])) < 0.5
