"""Virtual room world: specs, presets, furniture, layout rules, ray casting, ground truth."""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from quake_addon.errors import QuakeError
from quake_addon.scanner.world import (
    RoomSpecError, ScanSpot, auto_spots, build_room, collider_penetrations, load_room_spec,
    parse_room_spec, preset_document, preset_names, preset_spec, save_room_spec,
)
from quake_addon.scanner.world.furniture import build_piece, mesh_volume, piece_types
from quake_addon.scene_model import load_scene_model, read_mesh, read_mesh_data

PRESETS = ["office", "storage", "bedroom", "dining", "tiny"]


@pytest.fixture(scope="module")
def rooms():
    return {name: build_room(preset_spec(name)) for name in PRESETS}


def empty_doc(w=4.0, d=3.0, h=2.5, **extra):
    doc = {"format": "quake-room-spec", "version": 1, "name": "empty", "footprint": {"rectangle": [w, d]},
           "height": h, "spots": [[w / 2, d / 2]], "scanner": {"tilt_deg": [0.0, 0.0], "yaw_deg": 0.0},
           "materials": {"walls": {"texture": "plain"}, "floor": {"texture": "plain"},
                         "ceiling": {"texture": "plain"}}}
    doc.update(extra)
    return doc


# --------------------------------------------------------------------------
# presets
# --------------------------------------------------------------------------
def test_preset_names():
    assert preset_names() == PRESETS


@pytest.mark.parametrize("name", PRESETS)
def test_preset_builds_watertight(rooms, name):
    room = rooms[name]
    F = len(room.triangles)
    assert room.vertices.dtype == np.float64 and room.vertices.shape[1] == 3
    assert room.triangles.dtype == np.int32 and room.triangle_object.shape == (F,)
    assert room.triangle_material.shape == (F,) and room.triangle_material.max() < len(room.materials)
    for o in room.objects:   # every object owns triangles labelled with its index
        assert np.count_nonzero(room.triangle_object == o.index) > 0
    # closed room: 20k random rays from every spot hit something, inside the bounds
    rng = np.random.default_rng(1)
    lo, hi = room.bounds
    for s in room.scan_spots:
        d = rng.normal(size=(20000, 3))
        h = room.cast(np.asarray(s.location), d)
        assert h.hit.all(), f"{name}/{s.name}: {np.count_nonzero(~h.hit)} rays escaped"
        assert np.all(h.point >= lo - 1e-9) and np.all(h.point <= hi + 1e-9)


def test_office_like_un1(rooms):
    room = rooms["office"]
    poly = room.spec.polygon
    assert np.ptp(poly[:, 0]) == pytest.approx(7.0, abs=0.01)
    assert np.ptp(poly[:, 1]) == pytest.approx(4.0, abs=0.01)
    assert room.spec.height == pytest.approx(2.7)
    assert [li.type for li in room.lights] == ["panel"] * 4
    assert all(li.size == (0.3, 1.2) for li in room.lights)
    assert len(room.objects) >= 12
    assert len(room.scan_spots) == 15
    cats = {o.category for o in room.objects}
    assert {"desk", "chair", "office_chair", "bookshelf", "cabinet", "box", "monitor", "ornament"} <= cats
    # the wall-to-wall distance measured by rays above the furniture: 7 m and 4 m
    h = room.cast(np.array([[3.5, 0.5, 2.4]] * 2), np.array([[1.0, 0, 0], [-1.0, 0, 0]]))
    assert h.t.sum() == pytest.approx(7.0, abs=1e-9)
    h = room.cast(np.array([[6.0, 2.0, 2.4]] * 2), np.array([[0, 1.0, 0], [0, -1.0, 0]]))
    assert h.t.sum() == pytest.approx(4.0, abs=1e-9)


def test_other_presets_like_table_3_4(rooms):
    assert [li.type for li in rooms["storage"].lights] == ["circular"]
    assert rooms["bedroom"].lights == []
    assert rooms["bedroom"].spec.windows and rooms["bedroom"].spec.windows[0].pane_emissive
    assert [li.type for li in rooms["dining"].lights] == ["circular", "circular"]
    assert len(rooms["dining"].spec.wall_patches) >= 2
    for name in ("storage", "bedroom"):
        p = rooms[name].spec.polygon
        assert (np.ptp(p[:, 0]), np.ptp(p[:, 1])) == pytest.approx((3.5, 2.5), abs=0.01)
    tiny = rooms["tiny"]
    assert sorted(o.category for o in tiny.objects) == ["box", "desk", "ornament"]
    assert len(tiny.lights) == 1 and len(tiny.scan_spots) == 2


def test_dining_l_shape_area(rooms):
    room = rooms["dining"]
    assert len(room.spec.vertices) == 6
    assert room.spec.floor_area() == pytest.approx(6 * 3 - 2.5 * 1.2, abs=1e-9)
    # the floor mesh covers exactly that area
    floor = room.material_index("floor")
    tri = room.triangles[(room.triangle_material == floor) & (room.triangle_object == -1)]
    v = room.vertices[tri]
    on_floor = np.all(np.abs(v[:, :, 2]) < 1e-12, axis=1)
    a = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.sum(a[on_floor, 2]) / 2 == pytest.approx(15.0, abs=1e-9)
    assert np.all(a[on_floor, 2] > 0)   # facing up, into the room


# --------------------------------------------------------------------------
# furniture and layout
# --------------------------------------------------------------------------
MASS_RANGES = {"desk": (15, 60), "table": (15, 50), "chair": (4, 9), "office_chair": (8, 20),
               "bookshelf": (35, 90), "shelf": (8, 40), "cabinet": (25, 90), "wardrobe": (40, 130),
               "fridge": (40, 90), "box": (1, 15), "box_stack": (5, 40), "monitor": (2.5, 9),
               "ornament": (0.3, 1.0), "bed": (40, 150)}


def test_library_masses_and_volumes():
    assert set(piece_types()) == set(MASS_RANGES)
    for kind in piece_types():
        p = build_piece(kind)
        lo, hi = MASS_RANGES[kind]
        assert lo <= p.mass <= hi, f"{kind}: {p.mass:.2f} kg"
        lo_pt = p.collider_points().min(axis=0)
        assert lo_pt[2] == pytest.approx(0.0, abs=1e-12), kind      # origin on the floor
        for part in p.parts:
            vol = mesh_volume(part.vertices, part.triangles)
            assert vol > 0, f"{kind}/{part.name}: inward mesh"
            # solid parts: mass volume = mesh volume; hollow parts use less
            assert part.volume <= vol * (1 + 1e-9) + 1e-12, f"{kind}/{part.name}"


def test_preset_masses_plausible(rooms):
    for room in rooms.values():
        for o in room.objects:
            lo, hi = MASS_RANGES[o.category]
            assert lo <= o.mass <= hi, f"{o.id}: {o.mass:.2f} kg"
    assert 35 <= rooms["office"].object_by_id("bookshelf_1").mass <= 65


def _support_tops(room, obj):
    """z of the tops of other objects' collider parts under obj's footprint."""
    pts = np.vstack(obj.world_collider_points())
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    tops = []
    for other in room.objects:
        if other is obj:
            continue
        for part in other.world_collider_points():
            plo, phi = part[:, :2].min(axis=0), part[:, :2].max(axis=0)
            if np.all(plo < hi) and np.all(lo < phi):
                tops.append(part[:, 2].max())
    return np.asarray(tops)


@pytest.mark.parametrize("name", PRESETS)
def test_objects_rest_on_a_support(rooms, name):
    room = rooms[name]
    for o in room.objects:
        z0 = min(p[:, 2].min() for p in o.world_collider_points())
        if o.support is None:
            assert z0 == pytest.approx(0.0, abs=1e-3), o.id
        else:
            tops = _support_tops(room, o)
            assert np.any(np.abs(tops - z0) <= 1e-3), f"{o.id} at z {z0:.4f}: nothing ends there"
            assert z0 > 0.05


def _inside_depth(hull_eq, pts):
    """How deep each point lies inside a convex hull (negative: outside)."""
    return -np.max(pts @ hull_eq[:, :3].T + hull_eq[:, 3], axis=1)


@pytest.mark.parametrize("name", PRESETS)
def test_objects_do_not_interpenetrate(rooms, name):
    from scipy.spatial import ConvexHull

    room = rooms[name]
    assert collider_penetrations(room) == []
    # independent check: random points inside every part of one object lie no
    # deeper than 1 mm inside any part of another (hull half-spaces)
    rng = np.random.default_rng(0)
    parts = [(o.index, p) for o in room.objects for p in o.world_collider_points()]
    hulls = [ConvexHull(p).equations for _, p in parts]
    for i, (oi, pi) in enumerate(parts):
        w = rng.dirichlet(np.ones(len(pi)) * 0.3, size=400)
        samples = np.vstack([w @ pi, pi])
        for j, (oj, pj) in enumerate(parts):
            if oi == oj:
                continue
            if np.any(pi.min(axis=0) > pj.max(axis=0)) or np.any(pj.min(axis=0) > pi.max(axis=0)):
                continue
            depth = _inside_depth(hulls[j], samples).max()
            assert depth <= 1e-3, f"{room.objects[oi].id} enters {room.objects[oj].id} by {depth * 1000:.1f} mm"


def test_office_ornaments_on_bookshelves(rooms):
    room = rooms["office"]
    orn = [o for o in room.objects if o.category == "ornament"]
    assert len(orn) == 3 and all(o.support and o.support.startswith("bookshelf") for o in orn)
    for o in orn:
        lo, hi = o.world_bounds()
        ext = hi - lo
        assert ext[2] > 2 * max(ext[0], ext[1])          # tall and narrow: unstable
        assert 0.3 <= o.mass <= 1.0
    shelf = room.object_by_id("bookshelf_1")
    assert len(shelf.parts) > 30                           # books are parts of the bookshelf


# --------------------------------------------------------------------------
# ray casting against analytic expectations
# --------------------------------------------------------------------------
def test_raycast_analytic():
    room = build_room(empty_doc())
    # straight up from the room centre: the ceiling at height - z
    h = room.cast(np.array([2.0, 1.5, 1.0]), np.array([[0.0, 0.0, 1.0]]))
    assert h.t[0] == pytest.approx(1.5, abs=1e-12)
    assert h.object_index[0] == -1 and room.materials[h.material[0]].name == "ceiling"
    assert h.normal[0] == pytest.approx([0, 0, -1]) and h.cos_incidence[0] == pytest.approx(1.0)
    # horizontal rays to the walls at known distances, from an awkward origin
    o = np.array([[1.2345678901, 1.1, 1.3]] * 4)
    d = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    h = room.cast(o, d)
    assert np.abs(h.t - [4 - 1.2345678901, 1.2345678901, 1.9, 1.1]).max() < 1e-6
    assert np.abs(h.t - [4 - 1.2345678901, 1.2345678901, 1.9, 1.1]).max() < 1e-12   # float64 refinement
    assert np.allclose(h.normal, -d)
    # 60 degrees off the floor normal: cos 0.5, hit point on the floor
    d60 = np.array([[math.sin(math.radians(60)), 0.0, -math.cos(math.radians(60))]])
    h = room.cast(np.array([1.0, 1.5, 0.5]), d60)
    assert h.cos_incidence[0] == pytest.approx(0.5, abs=1e-12)
    assert h.point[0, 2] == pytest.approx(0.0, abs=1e-12) and h.t[0] == pytest.approx(1.0, abs=1e-12)
    # plain materials: albedo = colour; IR reflectance from the material
    assert h.albedo[0] == pytest.approx(room.materials[h.material[0]].rgb, abs=1e-6)
    assert h.ir_reflectance[0] == room.materials[h.material[0]].ir_reflectance
    # a miss (from outside, looking away): inf, -3, NaN point
    h = room.cast(np.array([[10.0, 10.0, 1.0]]), np.array([[1.0, 0, 0]]))
    assert np.isinf(h.t[0]) and h.triangle[0] == -1 and h.object_index[0] == -3 and h.material[0] == -1
    assert np.isnan(h.point[0]).all() and not h.emissive[0] and h.cos_incidence[0] == 0


def test_raycast_objects_and_lights(rooms):
    room = rooms["tiny"]
    light = room.lights[0]
    z = 1.0
    h = room.cast(np.array([light.position[0], light.position[1], z]), np.array([[0, 0, 1.0]]))
    assert h.object_index[0] == -2 and h.emissive[0]
    assert h.t[0] == pytest.approx(room.spec.height - light.thickness - z, abs=1e-9)
    # the box: a ray aimed at its centre from a spot hits it, on its collider's surface
    box = room.object_by_id("box_1")
    lo, hi = box.world_bounds()
    c = (lo + hi) / 2
    s = np.asarray(room.scan_spots[1].location)
    h = room.cast(s, (c - s)[None])
    assert h.object_index[0] == box.index
    assert np.all(h.point[0] >= lo - 1e-6) and np.all(h.point[0] <= hi + 1e-6)
    # the desk top seen from above: its top face at 0.72 m
    desk = room.object_by_id("desk_1")
    h = room.cast(np.array([1.3, 1.5, 1.2]), np.array([[0, 0, -1.0]]))
    assert h.object_index[0] == desk.index and h.point[0, 2] == pytest.approx(0.72, abs=1e-9)


def test_textures_vary():
    doc = empty_doc(materials={"floor": {"colour": [0.8, 0.8, 0.8],
                                         "texture": {"kind": "checker", "scale": 0.5, "contrast": 0.5}},
                               "walls": {"texture": {"kind": "noise", "scale": 0.05, "contrast": 0.3}}})
    room = build_room(doc)
    x = np.linspace(0.1, 3.9, 200)
    o = np.column_stack([x, np.full_like(x, 1.5), np.full_like(x, 1.0)])
    h = room.cast(o, np.tile([0, 0, -1.0], (len(x), 1)))
    values = np.unique(np.round(h.albedo[:, 0], 4))
    assert values.tolist() == pytest.approx([0.4, 0.8], abs=1e-4)
    cells = np.floor(x / 0.5 + 0.2531).astype(int) % 2
    assert len(np.unique(h.albedo[cells == 0, 0])) == 1      # one colour per checker parity
    h = room.cast(np.array([2.0, 1.5, 1.0]), np.column_stack([np.ones(200), np.zeros(200), np.linspace(-0.5, 0.5, 200)]))
    assert np.std(h.albedo[:, 0]) > 0.005 and h.albedo.max() <= 1.0 and h.albedo.min() >= 0.0
    h2 = room.cast(np.array([2.0, 1.5, 1.0]), np.column_stack([np.ones(200), np.zeros(200), np.linspace(-0.5, 0.5, 200)]),
                   with_albedo=False)
    assert np.all(h2.albedo == 0) and np.array_equal(h2.t, h.t)


def test_raycast_throughput(rooms, capsys):
    room = rooms["office"]
    rng = np.random.default_rng(0)
    n = 1_000_000
    d = rng.normal(size=(n, 3))
    o = np.asarray(room.scan_spots[7].location)
    room.cast(o, d[:100])
    best = {}
    for key, kw in (("albedo", {}), ("geometry only", {"with_albedo": False})):
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            room.cast(o, d, **kw)
            ts.append(time.perf_counter() - t0)
        best[key] = n / min(ts)
    with capsys.disabled():
        print(f"\n[raycast] office ({len(room.triangles)} triangles): "
              f"{best['albedo'] / 1e6:.2f} M rays/s with albedo, "
              f"{best['geometry only'] / 1e6:.2f} M rays/s geometry only")
    # the target is >= 2 M rays/s on an idle 2-core machine; a loose floor for shared CI
    assert best["geometry only"] > 0.4e6


# --------------------------------------------------------------------------
# ground truth on disk
# --------------------------------------------------------------------------
def test_scene_model_round_trip(rooms, tmp_path):
    room = rooms["office"]
    scene_json = room.write_scene_model(tmp_path / "truth")
    m = load_scene_model(scene_json)
    assert len(m.objects) == len(room.objects) and len(m.lights) == len(room.lights)
    assert len(m.scan_spots) == len(room.scan_spots)
    assert [o.id for o in m.objects] == [o.id for o in room.objects]
    assert m.room.frame == tuple(tuple(p) for p in room.spec.vertices)
    assert (m.room.z_min, m.room.z_max) == (0.0, 2.7)
    assert m.total_mass() == pytest.approx(sum(o.mass for o in room.objects), rel=1e-6)
    assert all(not o.fixed for o in m.objects)
    assert all(0.1 <= o.friction <= 0.7 and 0 <= o.restitution <= 1 for o in m.objects)
    assert m.extras["virtual_room"]["labels"] == "labels.npz"
    assert m.provenance.stages[0].name == "virtual_room"
    # each object's mesh (object space) posed by scene.json equals its world triangles
    for so, ro in zip(m.objects, room.objects):
        v, f = read_mesh(tmp_path / "truth", so.mesh)
        world = so.pose.apply(v)[f]
        mine = room.vertices[room.triangles[room.triangle_object == ro.index]]
        assert world.shape == mine.shape and np.allclose(world, mine, atol=1e-9)
        assert so.colliders[0].to_dict()["type"] in ("box", "convex_hull")
    for ss, rs in zip(m.scan_spots, room.scan_spots):
        assert ss.id == rs.name and ss.pose.location == pytest.approx(rs.location)
        from quake_addon.geometry import quat_to_matrix
        assert np.allclose(quat_to_matrix(ss.pose.rotation), rs.rotation(), atol=1e-9)
    shell = read_mesh_data(tmp_path / "truth", m.room.shell_mesh)
    assert shell.vertex_colors is not None
    assert len(shell.faces) == np.count_nonzero(room.triangle_object < 0)
    # labels.npz: the world mesh and its per-triangle object ids
    lab = np.load(tmp_path / "truth" / "labels.npz")
    assert np.array_equal(lab["triangle_object"], room.triangle_object)
    assert np.array_equal(lab["triangles"], room.triangles) and np.array_equal(lab["vertices"], room.vertices)
    assert lab["object_ids"].tolist() == [o.id for o in m.objects]
    assert len(lab["material_names"]) == len(room.materials)
    spec2 = load_room_spec(tmp_path / "truth" / "room_spec.json")
    assert spec2 == room.spec


# --------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------
def test_determinism():
    a, b = build_room(preset_spec("office")), build_room(preset_spec("office"))
    for key in ("vertices", "triangles", "triangle_object", "triangle_material"):
        assert np.array_equal(getattr(a, key), getattr(b, key))
    assert a.scan_spots == b.scan_spots
    c = build_room(preset_spec("office", seed=7))
    assert not np.array_equal(a.vertices.shape, c.vertices.shape) or not np.array_equal(a.vertices, c.vertices)
    assert [s.yaw for s in a.scan_spots] != [s.yaw for s in c.scan_spots]
    tilts = [math.degrees(math.hypot(s.tilt_roll, s.tilt_pitch)) for s in a.scan_spots]
    assert all(0.2 <= t <= 0.5 for t in tilts)


# --------------------------------------------------------------------------
# spec files and validation
# --------------------------------------------------------------------------
def test_spec_round_trip_json_and_toml(tmp_path):
    spec = preset_spec("dining")
    path = save_room_spec(spec, tmp_path / "dining.json")
    again = load_room_spec(path)
    assert again == spec and again.to_dict() == spec.to_dict()
    toml = tmp_path / "r.toml"
    toml.write_text('''
format = "quake-room-spec"
version = 1
name = "toml_room"
height = 2.5
spots = [[1.0, 1.0], [2.0, 1.2]]

[footprint]
rectangle = [3.0, 2.5]
chamfer = {size = 0.3, corners = [2]}

[[lights]]
type = "panel"
x = 1.5
y = 1.25
width = 0.3
length = 1.2

[[furniture]]
type = "box"
x = 2.5
y = 0.4
''')
    spec = load_room_spec(toml)
    assert spec.name == "toml_room" and len(spec.vertices) == 5
    assert spec.floor_area() == pytest.approx(3.0 * 2.5 - 0.3 * 0.3 / 2)
    room = build_room(spec)
    assert len(room.objects) == 1 and len(room.scan_spots) == 2


def _write(tmp_path, doc, name="bad.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def _expect(tmp_path, doc, field, words):
    p = _write(tmp_path, doc)
    with pytest.raises(RoomSpecError) as e:
        load_room_spec(p)
    msg = str(e.value)
    assert isinstance(e.value, QuakeError)
    assert str(p) in msg and e.value.path == str(p), msg
    assert e.value.field == field, msg
    assert f"field '{field}'" in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_spec_errors_name_file_and_field(tmp_path):
    doc = empty_doc()
    doc["footprint"] = {"vertices": [[0, 0], [4, 3], [4, 0], [0, 3]]}           # bow tie
    _expect(tmp_path, doc, "footprint.vertices", ["intersects itself"])
    doc["footprint"] = {"vertices": [[0, 0], [0, 3], [4, 3], [4, 0]]}           # clockwise
    _expect(tmp_path, doc, "footprint.vertices", ["clockwise"])
    doc = empty_doc(furniture=[{"type": "sofa", "x": 1, "y": 1}])
    _expect(tmp_path, doc, "furniture[0].type", ["unknown furniture type 'sofa'", "bookshelf"])
    doc = empty_doc(furniture=[{"type": "desk", "x": 0.3, "y": 1.5}])            # 1.2 m desk at x 0.3
    _expect(tmp_path, doc, "furniture[0]", ["outside the footprint", "desk_0"])
    doc = empty_doc(furniture=[{"type": "desk", "x": 2, "y": 2, "params": {"width": -1}}])
    _expect(tmp_path, doc, "furniture[0].params.width", ["must be"])
    doc = empty_doc(furniture=[{"type": "desk", "x": 2, "y": 2, "params": {"colour": 1}}])
    _expect(tmp_path, doc, "furniture[0].params.colour", ["unknown field"])
    doc = empty_doc(furniture=[{"type": "box", "x": 1, "y": 1}, {"type": "box", "x": 1.2, "y": 1.1}])
    _expect(tmp_path, doc, "furniture[1]", ["interpenetrates", "box_0"])
    doc = empty_doc(furniture=[{"type": "box", "x": 1, "y": 1, "on": "desk_9"}])
    _expect(tmp_path, doc, "furniture[0].on", ["no earlier furniture"])
    doc = empty_doc(furniture=[{"type": "box", "x": 1, "y": 1}, {"type": "ornament", "x": 1.3, "y": 1, "on": "box_0"}])
    _expect(tmp_path, doc, "furniture[1]", ["does not fit"])
    doc = empty_doc(furniture=[{"type": "desk", "x": 2, "y": 1.5}])               # spot inside the desk
    _expect(tmp_path, doc, "spots[0]", ["inside", "desk_0"])
    doc = empty_doc(spots=[[9, 9]])
    _expect(tmp_path, doc, "spots[0]", ["not inside the footprint"])
    doc = empty_doc(windows=[{"wall": 4, "offset": 0.5, "width": 1, "height": 1}])
    _expect(tmp_path, doc, "windows[0].wall", ["0..3"])
    doc = empty_doc(windows=[{"wall": 0, "offset": 3.5, "width": 1, "height": 1}])
    _expect(tmp_path, doc, "windows[0].width", ["past the end of wall 0"])
    doc = empty_doc(lights=[{"type": "panel", "x": 0.2, "y": 1.5, "width": 0.3, "length": 1.2}])
    _expect(tmp_path, doc, "lights[0]", ["does not fit"])
    doc = empty_doc(heigth=2.5)
    _expect(tmp_path, doc, "heigth", ["unknown field"])
    doc = empty_doc()
    doc["version"] = 2
    _expect(tmp_path, doc, "version", ["upgrade"])
    p = tmp_path / "broken.json"
    p.write_text('{"format": "quake-room-spec",\n "version": 1,,}')
    with pytest.raises(RoomSpecError, match="invalid JSON") as e:
        load_room_spec(p)
    assert e.value.line == 2 and str(p) in str(e.value)


def test_spec_from_dict_and_presets_are_documents():
    doc = preset_document("tiny")
    doc["furniture"][2]["x"] = 2.4     # a 0.4 m box at x 2.4 pokes out of the 2.5 m room
    with pytest.raises(RoomSpecError) as e:
        parse_room_spec(doc)
    assert e.value.field == "furniture[2]" and "outside the footprint" in str(e.value)
    assert load_room_spec(preset_document("tiny")) == preset_spec("tiny")


def test_window_recess_and_patch_geometry():
    doc = empty_doc(windows=[{"wall": 0, "offset": 1.0, "width": 1.0, "height": 1.0, "sill": 0.8}],
                    recesses=[{"wall": 1, "offset": 0.5, "width": 0.9, "height": 2.0, "sill": 0.0, "depth": 0.2}],
                    wall_patches=[{"wall": 2, "offset": 1.0, "width": 0.5, "height": 0.4, "sill": 1.8}])
    room = build_room(doc)
    o = np.array([2.0, 1.5, 1.3])
    # through the window opening: the pane 0.12 m behind the wall plane, emissive, low IR
    h = room.cast(o, np.array([[-0.5, -1.5, 0.0]]))   # towards (1.5, 0, 1.3), inside the window
    assert h.t[0] == pytest.approx(math.hypot(0.5, 1.5) * (1.62 / 1.5), abs=1e-9)
    assert h.emissive[0] and h.ir_reflectance[0] == pytest.approx(0.05)
    # into the recess on the east wall: 0.2 m deeper than the wall
    h = room.cast(np.array([2.0, 1.0, 1.3]), np.array([[1.0, 0.0, 0.0]]))
    assert h.t[0] == pytest.approx(2.2, abs=1e-9) and not h.emissive[0]
    # the patch on the north wall: bright, emissive, in the wall plane
    h = room.cast(np.array([2.75, 1.5, 2.0]), np.array([[0.0, 1.0, 0.0]]))   # wall 2 runs from x 4 to 0
    assert h.t[0] == pytest.approx(1.5, abs=1e-9) and h.emissive[0]
    # watertight still
    d = np.random.default_rng(3).normal(size=(20000, 3))
    assert room.cast(o, d).hit.all()


# --------------------------------------------------------------------------
# automatic spots
# --------------------------------------------------------------------------
def test_auto_spots_office(rooms):
    room = rooms["office"]
    spots, cov = auto_spots(room, 15)
    assert len(spots) == 15 and cov >= 0.8
    assert all(isinstance(s, ScanSpot) and s.location[2] == pytest.approx(1.0) for s in spots)
    from quake_addon.geometry import distance_to_polygon
    from quake_addon.scanner.world.generator import _xy_hull
    xy = np.array([s.location[:2] for s in spots])
    for o in room.objects:
        assert np.all(distance_to_polygon(xy, _xy_hull(np.vstack(o.world_collider_points()))) >= 0.4 - 1e-9)
    # "spots": "auto" in a spec uses it
    doc = preset_document("storage")
    doc["spots"] = {"auto": 3}
    r = build_room(doc)
    assert len(r.scan_spots) == 3 and r.auto_spot_coverage is not None


def _inside_box(box, pts):
    from quake_addon.geometry import quat_to_matrix
    local = (pts - np.asarray(box.center)) @ quat_to_matrix(box.rotation)
    return np.all(np.abs(local) <= np.asarray(box.size) / 2, axis=1)


@pytest.mark.parametrize("footprint", [{"l_shape": {"size": [6.0, 3.0], "notch": [2.5, 1.2]}},
                                       {"l_shape": {"size": [5.0, 4.0], "notch": [2.0, 1.5], "corner": "sw"}},
                                       {"rectangle": [4.0, 3.0], "chamfer": 0.5}])
def test_room_colliders_close_the_room_without_entering_it(footprint):
    from quake_addon.geometry import distance_to_edges, points_in_polygon
    from quake_addon.scanner.world.generator import SHELL_COLLIDER_T
    from quake_addon.scene_model import room_box_colliders

    doc = empty_doc(footprint=footprint, spots=[])
    spec = parse_room_spec(doc)
    boxes = room_box_colliders(spec.polygon, 0.0, spec.height, SHELL_COLLIDER_T)
    poly = spec.polygon
    rng = np.random.default_rng(0)
    lo, hi = poly.min(axis=0) - 0.3, poly.max(axis=0) + 0.3
    xy = rng.uniform(lo, hi, size=(40000, 2))
    z = rng.uniform(-0.1, spec.height + 0.1, size=40000)
    pts = np.column_stack([xy, z])
    inside = points_in_polygon(xy, poly) & (z > 0.001) & (z < spec.height - 0.001)
    dist = distance_to_edges(xy, poly)
    solid = np.zeros(len(pts), bool)
    for b in boxes:
        solid |= _inside_box(b, pts)
    assert not np.any(solid & inside & (dist > 0.001))               # nothing of the room is solid
    outside = ~points_in_polygon(xy, poly) & (dist > 0.001) & (dist < 0.2)
    assert np.all(solid[outside & (z > 0) & (z < spec.height)])         # a 0.2 m skin all around
    assert np.all(solid[(z < -0.001) & (dist < 0.2)]) and np.all(solid[(z > spec.height + 0.001) & (dist < 0.2)])
