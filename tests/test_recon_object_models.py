"""Object models of thesis 3.3.8: closed mesh, texture, colliders, mass (recon/object_*.py).

Inputs are made the way a scan sees an object: a grid of laser rays (0.25-0.3° steps, as the
LRF's) from two or three scanner positions is cast into the virtual tiny room, the hits on one
object are kept, 2.5 mm of range noise is added, normals are estimated from the noisy points
(PCA, oriented towards the scanner, as preprocessing does) and colours are the albedo in 8-bit
sRGB.  Patches are the 2 cm Euclidean clusters of each scan (thesis 3.3.5).  The generator's
ground truth (object boxes, albedo, masses) is used only to check the results.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, cKDTree

from quake_addon.preprocess.panorama import srgb8
from quake_addon.recon import object_collider as oc
from quake_addon.recon.object_collider import (ColliderParams, ObjectParams, aabb_union, convex_decomposition,
                                                 make_object_model, write_object)
from quake_addon.recon.object_mesh import (MeshParams, kernel_field, min_area_rectangle, object_frame,
                                           reconstruct_mesh, sheet_density)
from quake_addon.scanner.world import build_room, preset_spec
from quake_addon.scene_model import SceneObject, read_mesh_data

# scanner positions per object (room frame): in front and to the sides, 1-1.4 m high
SCANS = {
    "desk_1": ([(1.0, 0.8, 1.0), (1.9, 1.2, 1.0), (0.3, 0.9, 1.4)], 0.3),
    "vase_1": ([(1.0, 0.8, 1.0), (0.2, 1.3, 1.2), (0.9, 1.9, 1.3)], 0.25),
    "box_1": ([(1.0, 0.8, 1.0), (1.9, 1.2, 1.0), (2.45, 1.0, 1.3)], 0.25),
}
TIMES: dict[str, dict] = {}


def scan_object(room, obj_id, origins, step_deg=0.25, noise_m=0.0025, seed=0):
    """Points, normals, colours and patches of one object as the scanner sees it."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    obj = room.object_by_id(obj_id)
    lo, hi = obj.world_bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts, nrm, col, patches = [], [], [], []
    offset = 0
    for o in origins:
        o = np.asarray(o, float)
        v = corners - o
        az = np.arctan2(v[:, 1], v[:, 0])
        el = np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1]))
        daz = (az - az[0] + np.pi) % (2 * np.pi) - np.pi
        st = math.radians(step_deg)
        A, E = np.meshgrid(az[0] + np.arange(daz.min() - st, daz.max() + st, st),
                           np.arange(el.min() - st, el.max() + st, st))
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        hits = room.cast(o, d)
        sel = (hits.object_index == obj.index) & np.isfinite(hits.t)
        p = o + (hits.t[sel] + rng.normal(0, noise_m, sel.sum()))[:, None] * d[sel]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.03, max_nn=20))
        pc.orient_normals_towards_camera_location(o)
        pairs = cKDTree(p).query_pairs(0.02, output_type="ndarray")
        graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
        n_comp, label = connected_components(graph, directed=False)
        sizes = np.bincount(label, minlength=n_comp)
        patches += [np.flatnonzero(label == k) + offset for k in np.flatnonzero(sizes >= 100)]
        pts.append(p)
        nrm.append(np.asarray(pc.normals).copy())
        col.append(srgb8(hits.albedo[sel]))
        offset += len(p)
    return np.vstack(pts), np.vstack(nrm), np.vstack(col), patches


@pytest.fixture(scope="module")
def room():
    return build_room(preset_spec("tiny"))


@pytest.fixture(scope="module")
def scans(room):
    return {k: scan_object(room, k, origins, step) for k, (origins, step) in SCANS.items()}


@pytest.fixture(scope="module")
def models(scans):
    import time

    out = {}
    for k, (p, n, c, patches) in scans.items():
        t = time.perf_counter()
        out[k] = make_object_model(p, n, c, patches, ObjectParams(collider_method="convex"))   # both kinds
        TIMES[k] = {"seconds": time.perf_counter() - t, "points": len(p),
                    "triangles_marching_cubes": out[k].metrics["triangles_marching_cubes"],
                    "triangles": out[k].metrics["triangles"], "convex_parts": out[k].metrics["convex_parts"],
                    "convex_s": out[k].metrics["seconds"]["convex_s"]}
    return out


OBJECTS = list(SCANS)


# ------------------------------------------------------------------------------------- units
def test_kernel_field_of_one_point_is_the_gaussian():
    prm = MeshParams()
    p = np.array([[0.0123, -0.0047, 0.0031]])
    f = kernel_field(p, prm, origin=np.array([-0.1, -0.1, -0.1]), shape=(21, 21, 21))
    idx = np.stack(np.meshgrid(*[np.arange(21)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = f.origin + idx * f.spacing
    r2 = np.sum((x - p[0]) ** 2, axis=1)
    want = np.exp(-r2 / prm.sigma_m ** 2)
    # the cut is the 3-sigma cube: everything inside the 3-sigma sphere is exact
    inside = r2 <= (3 * prm.sigma_m) ** 2
    assert np.allclose(f.values.reshape(-1)[inside], want[inside], atol=1e-12)
    assert np.all(f.values.reshape(-1)[~inside] <= math.exp(-9) + 1e-12)


def test_sheet_density_is_edge_corrected():
    """A flat 20 x 20 cm sheet at 4 mm spacing: rho pi sigma^2 everywhere, edges included."""
    g = np.arange(0.0, 0.2001, 0.004)
    X, Y = np.meshgrid(g, g)
    p = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    prm = MeshParams()
    dens = sheet_density(p, n, prm, origin=p.min(0) - 0.08,
                         shape=tuple(int(s) for s in np.ceil((np.ptp(p, 0) + 0.16) / prm.voxel_m) + 1))
    want = math.pi * prm.sigma_m ** 2 / 0.004 ** 2
    edge = (np.minimum.reduce([p[:, 0], p[:, 1], 0.2 - p[:, 0], 0.2 - p[:, 1]]) < 0.005)
    corner = (np.minimum(p[:, 0], 0.2 - p[:, 0]) < 0.03) & (np.minimum(p[:, 1], 0.2 - p[:, 1]) < 0.03)
    assert np.median(dens) == pytest.approx(want, rel=0.03)
    assert np.median(dens[edge & ~corner]) == pytest.approx(want, rel=0.15)   # a plain count halves


def test_min_area_rectangle_of_a_rotated_rectangle():
    rng = np.random.default_rng(1)
    a = math.radians(25.0)
    local = rng.uniform([-0.6, -0.2], [0.6, 0.2], (2000, 2))
    local = np.vstack([local, [[-0.6, -0.2], [0.6, -0.2], [0.6, 0.2], [-0.6, 0.2]]])
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    pts = local @ R.T + [2.0, 1.0]
    centre, angle, size = min_area_rectangle(pts)
    assert angle == pytest.approx(a, abs=1e-6)
    assert size == pytest.approx([1.2, 0.4], abs=1e-6)
    assert centre == pytest.approx([2.0, 1.0], abs=1e-6)


def test_object_frame_keeps_the_room_axes_for_a_footprint_with_a_missing_corner():
    # a 0.6 x 0.6 m cabinet with two opposite corners unseen (35 cm triangles cut off): the seen
    # footprint's smallest rectangle is turned 45° and only 17 % smaller than the room-axis one
    rng = np.random.default_rng(2)
    xy = rng.uniform(0.0, 0.6, (4000, 2))
    xy = xy[np.abs(xy[:, 0] - xy[:, 1]) <= 0.25]
    pts = np.column_stack([xy, rng.uniform(0.0, 1.7, len(xy))])
    _, angle, _ = min_area_rectangle(xy)
    assert abs(abs(math.degrees(angle)) - 45.0) < 2.0          # the smallest rectangle is turned
    f = object_frame(pts)
    assert min(abs(f.yaw), abs(abs(f.yaw) - math.pi / 2)) < 1e-9  # the object frame is the room's
    assert f.location[:2] == pytest.approx([0.3, 0.3], abs=0.01)
    assert object_frame(pts, MeshParams(axis_slack=0.0)).yaw == pytest.approx(angle)


def test_object_frame_follows_a_turned_object(scans):
    p = scans["box_1"][0]
    smallest = MeshParams(axis_slack=0.0)          # the minimum-area rectangle, no room-axis preference
    f0 = object_frame(p, smallest)
    yaw = 0.5
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    f1 = object_frame((p - [2.1, 0.35, 0]) @ R.T + [1.0, 1.0, 0.0], smallest)
    d = (f1.yaw - f0.yaw - yaw + math.pi / 2) % math.pi - math.pi / 2
    assert abs(d) < 1e-6
    assert f1.size_xy == pytest.approx(f0.size_xy, abs=1e-9)
    assert f0.size_xy[0] >= f0.size_xy[1]


def test_thesis_plain_shell_is_closed(scans):
    """The thesis' method as printed (plain sum, no offset, no fill) still gives a closed mesh."""
    import trimesh

    p, n, _, _ = scans["vase_1"]
    fr = object_frame(p)
    prm = MeshParams(normalise_density=False, offset_inward=False, fill_interior=False)
    m = reconstruct_mesh(fr.to_local(p), fr.rotate_to_local(n), prm)
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0


# ------------------------------------------------------------------------------------- meshes
@pytest.mark.parametrize("oid", OBJECTS)
def test_mesh_closed_oriented_and_simplified(models, oid):
    import trimesh

    m = models[oid]
    closed = trimesh.Trimesh(m.closed_vertices, m.closed_faces, process=False)
    assert closed.is_watertight and closed.is_winding_consistent
    assert closed.volume > 0                                   # outward: positive volume
    # the UV-split mesh is the same surface: its faces map onto the closed mesh's faces
    assert np.array_equal(np.sort(m.vertex_map[m.faces], axis=1), np.sort(m.closed_faces, axis=1))
    assert np.allclose(m.vertices, m.closed_vertices[m.vertex_map])
    assert m.metrics["triangles"] <= MeshParams().max_triangles
    assert m.metrics["triangles_marching_cubes"] > m.metrics["triangles"]
    # vertex normals are unit and point outwards (agree with the faces' normals)
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-6)
    assert np.mean(np.einsum("ij,ij->i", m.normals, closed.vertex_normals[m.vertex_map]) > 0.5) > 0.95


@pytest.mark.parametrize("oid", OBJECTS)
def test_mesh_matches_true_box(room, models, oid):
    m = models[oid]
    world = m.pose.apply(m.closed_vertices)
    lo, hi = room.object_by_id(oid).world_bounds()
    assert np.all(np.abs(world.min(0) - lo) < 0.025), (world.min(0), lo)
    assert np.all(np.abs(world.max(0) - hi) < 0.025), (world.max(0), hi)


def test_mesh_volumes(room, models):
    lo, hi = room.object_by_id("box_1").world_bounds()
    assert models["box_1"].metrics["mesh_volume_m3"] == pytest.approx(np.prod(hi - lo), rel=0.15)
    # the desk is a top, legs and a pedestal: well below its box, well above its top alone
    lo, hi = room.object_by_id("desk_1").world_bounds()
    ratio = models["desk_1"].metrics["mesh_volume_m3"] / np.prod(hi - lo)
    assert 0.2 < ratio < 0.6


@pytest.mark.parametrize("oid", OBJECTS)
def test_points_lie_on_the_mesh(scans, models, oid):
    import open3d as o3d

    m = models[oid]
    local = m.frame.to_local(scans[oid][0])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(m.closed_vertices.astype(np.float32)),
                        o3d.core.Tensor(m.closed_faces.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(local.astype(np.float32))).numpy()
    assert np.median(dist) < 0.006
    assert np.percentile(dist, 95) < 0.015


@pytest.mark.parametrize("oid", OBJECTS)
def test_pose_round_trip_and_object_space(scans, models, oid):
    m = models[oid]
    p = scans[oid][0]
    assert np.max(np.linalg.norm(m.pose.apply(m.frame.to_local(p)) - p, axis=1)) < 1e-3
    w, x, y, z = m.pose.rotation
    assert x == 0.0 and y == 0.0 and w * w + z * z == pytest.approx(1.0)
    v = m.closed_vertices
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)          # origin at the bottom ...
    assert np.all(np.abs((v[:, :2].min(0) + v[:, :2].max(0)) / 2) < 0.015)   # ... centre
    size = v.max(0) - v.min(0)
    assert size[0] >= size[1] - 0.01                               # X along the longer side


# ------------------------------------------------------------------------------------ texture
@pytest.mark.parametrize("oid", OBJECTS)
def test_texture_colours(room, scans, models, oid):
    m = models[oid]
    tex = m.texture
    assert tex.dtype == np.uint8 and tex.ndim == 3 and tex.shape[2] == 3
    assert not np.any(np.all(tex == 0, axis=2))                    # no black texels, no black seams
    colours = scans[oid][2].astype(float)
    assert np.abs(tex.reshape(-1, 3).mean(0) - colours.mean(0)).max() < 12
    obj = room.object_by_id(oid)
    main = max(obj.parts, key=lambda part: len(part.triangles)).material
    assert np.abs(tex.reshape(-1, 3).mean(0) - srgb8(np.array(main.rgb))).max() < 25
    # the UVs address the right texels: the texel under each face centre has the colour of the
    # points next to it (bilinear lookup, row 0 at the top = V 1)
    H, W = tex.shape[:2]
    uvc = m.uv[m.faces].mean(axis=1)
    col_px = np.clip(np.rint(uvc[:, 0] * W - 0.5).astype(int), 0, W - 1)
    row_px = np.clip(np.rint((1.0 - uvc[:, 1]) * H - 0.5).astype(int), 0, H - 1)
    sampled = tex[row_px, col_px].astype(float)
    centres = m.vertices[m.faces].mean(axis=1)
    _, nn = cKDTree(m.frame.to_local(scans[oid][0])).query(centres, k=8)
    near = colours[nn].mean(axis=1)
    assert np.median(np.abs(sampled - near).max(axis=1)) < 10


# ---------------------------------------------------------------------------------- colliders
@pytest.mark.parametrize("oid", OBJECTS)
def test_aabb_union_covers_the_points(scans, models, oid):
    m = models[oid]
    boxes = m.colliders["aabb_union"]
    assert 1 <= len(boxes) <= len(scans[oid][3])
    local = m.frame.to_local(scans[oid][0])
    inside = np.zeros(len(local), bool)
    for b in boxes:
        assert b.rotation == (1.0, 0.0, 0.0, 0.0) and min(b.size) >= ColliderParams().min_box_m - 1e-12
        c, s = np.asarray(b.center), np.asarray(b.size)
        inside |= np.all(np.abs(local - c) <= s / 2 + 1e-9, axis=1)
    patch_points = np.unique(np.concatenate(scans[oid][3]))
    assert inside[patch_points].all()


@pytest.mark.parametrize("oid", OBJECTS)
def test_convex_parts_contain_the_points(scans, models, oid):
    m = models[oid]
    parts = m.colliders["convex"]
    prm = ColliderParams()
    assert 1 <= len(parts) <= prm.max_parts
    local = m.frame.to_local(scans[oid][0])
    best = np.full(len(local), np.inf)
    for part in parts:
        pts = np.asarray(part.points)
        assert 4 <= len(pts) <= prm.max_hull_points and part.volume() > 1e-9
        eq = ConvexHull(pts).equations
        best = np.minimum(best, np.max(local @ eq[:, :3].T + eq[:, 3], axis=1))
    assert np.mean(best <= 0.01) >= 0.95
    if oid == "box_1":
        assert len(parts) <= 2                                      # a box is (nearly) convex


def test_coacd_is_used_and_fallback_works(models, monkeypatch):
    assert models["desk_1"].metrics["convex_method"] == "coacd"
    assert models["desk_1"].metrics["coacd_version"] == "1.0.14"
    assert models["desk_1"].metrics["convex_parts"] >= 3            # top, legs, pedestal
    m = models["vase_1"]
    parts, info = convex_decomposition(m.closed_vertices, m.closed_faces, ColliderParams(coacd=False))
    assert info["method"] == "single_hull" and len(parts) == 1

    def broken():
        raise ImportError("no coacd here")

    monkeypatch.setattr(oc, "_import_coacd", broken)
    parts, info = convex_decomposition(m.closed_vertices, m.closed_faces)
    assert info["method"] == "single_hull" and "no coacd here" in info["error"]
    assert len(np.asarray(parts[0].points)) <= ColliderParams().max_hull_points


def test_aabb_union_drops_contained_boxes():
    p = np.array([[0, 0, 0], [1, 1, 1], [0.2, 0.2, 0.2], [0.4, 0.4, 0.4], [2, 2, 2], [2.5, 2.0, 2.0]], float)
    boxes = aabb_union(p, [np.array([0, 1]), np.array([2, 3]), np.array([4, 5])])
    assert len(boxes) == 2
    assert boxes[1].size == pytest.approx((0.5, 0.01, 0.01))        # thin patch: min_box_m
    assert len(aabb_union(p, [np.array([0, 1]), np.array([2, 3])], ColliderParams(drop_contained=False))) == 2


@pytest.mark.parametrize("oid", OBJECTS)
def test_mass_plausible(room, models, oid):
    m = models[oid]
    true = room.object_by_id(oid).mass
    assert m.mass > 0 and 0.5 * true < m.mass < 2.0 * true, (m.mass, true)
    assert m.size_class == {"desk_1": "large", "vase_1": "small", "box_1": "medium"}[oid]
    assert m.friction == 0.5 and m.restitution == 0.15


# ---------------------------------------------------------------------------------- writing
@pytest.mark.parametrize("method", ["convex", "aabb_union"])
def test_write_object(models, tmp_path, method):
    m = models["box_1"]
    obj = write_object(tmp_path, "box-1", m, name="Box", category="box", collider_method=method,
                       source_patches=[0, 1, 2])
    again = SceneObject.from_dict(obj.to_dict(), source=str(tmp_path))        # validates
    assert again.mesh == "meshes/box-1.glb" and again.texture == "textures/box-1.png"
    assert again.mass == pytest.approx(m.mass) and again.source_patches == [0, 1, 2]
    assert all(c.type == ("box" if method == "aabb_union" else "convex_hull") for c in again.colliders)
    md = read_mesh_data(tmp_path, obj.mesh)
    assert np.allclose(md.vertices, m.vertices, atol=1e-6)
    assert np.array_equal(md.faces, m.faces)
    assert np.allclose(md.uv, m.uv, atol=1e-6)
    from PIL import Image

    assert np.array_equal(np.asarray(Image.open(tmp_path / obj.texture).convert("RGB")), m.texture)
    assert np.allclose(again.pose.apply(m.closed_vertices), m.to_world(m.closed_vertices))
    with pytest.raises(ValueError):
        write_object(tmp_path, "bad id", m)


def test_params_are_frozen_and_checked():
    with pytest.raises(Exception):
        MeshParams().sigma_m = 0.01
    with pytest.raises(ValueError):
        MeshParams(iso_level=1.5)
    with pytest.raises(ValueError):
        ObjectParams(collider_method="spheres")


def test_report_times(models, capsys):
    """Not a check: prints time per object and triangle counts (run with -s to see them)."""
    with capsys.disabled():
        for k, t in TIMES.items():
            print(f"\n{k}: {t['points']} points, {t['seconds']:.2f} s, triangles {t['triangles_marching_cubes']}"
                  f" -> {t['triangles']}, convex parts {t['convex_parts']} ({t['convex_s']:.2f} s)")
    assert set(TIMES) == set(OBJECTS)


def test_xatlas_atlases_are_destroyed_only_after_they_settled(monkeypatch):
    """xatlas' destructor can miss a worker thread that is just going to sleep and hang in join()
    (seen in a full test run); an atlas is therefore kept alive SETTLE_S after its last use."""
    from quake_addon.recon import object_texture, xatlas_lifetime
    import trimesh
    sphere = trimesh.creation.icosphere(2, radius=0.2)
    xatlas_lifetime.release_settled(now=float("inf"))
    vmap, faces, uv, w, h, _ = object_texture.atlas(sphere.vertices, sphere.faces)
    assert len(faces) == len(sphere.faces) and w > 0 and h > 0
    assert xatlas_lifetime.retired_count() >= 1                  # not destroyed on return
    later = __import__("time").monotonic() + xatlas_lifetime.SETTLE_S
    assert xatlas_lifetime.release_settled(now=later) == 0         # destroyed once settled
