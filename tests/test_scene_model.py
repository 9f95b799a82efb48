"""Scene model: build a realistic room, save, load, and check every validation rule."""
from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from quake_addon.errors import SceneModelError
from quake_addon.scene_model import (
    FORMAT, VERSION, BoxCollider, ConvexHullCollider, CreatedBy, Light, Pose, Provenance,
    Room, ScanSpot, SceneModel, SceneObject, Stage, load_scene_model, read_mesh,
    read_mesh_data, resolve_inside, save_scene_model, write_mesh, write_texture,
    polygon_self_intersections,
)
from quake_addon.geometry import quat_to_matrix

ROOM_W, ROOM_D, ROOM_H = 4.0, 3.0, 2.6


def quat_z(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def box_arrays(extents, center=(0, 0, 0), inward=False):
    m = trimesh.creation.box(extents=extents)
    v = np.asarray(m.vertices) + np.asarray(center)
    f = np.asarray(m.faces)
    return v, (f[:, ::-1] if inward else f)


ORNAMENT_POINTS = [  # an 8 cm wide, 20 cm tall faceted vase, object space (base at z=0)
    [0.04, 0, 0], [-0.04, 0, 0], [0, 0.04, 0], [0, -0.04, 0],
    [0.03, 0, 0.2], [-0.03, 0, 0.2], [0, 0.03, 0.2], [0, -0.03, 0.2],
]


def build_model(folder: Path) -> SceneModel:
    """A 4 x 3 x 2.6 m room with a desk (two boxes) and a convex-hull ornament."""
    folder.mkdir(parents=True, exist_ok=True)
    sv, sf = box_arrays((ROOM_W, ROOM_D, ROOM_H), (ROOM_W / 2, ROOM_D / 2, ROOM_H / 2), inward=True)
    uv = np.column_stack([sv[:, 0] / ROOM_W, sv[:, 1] / ROOM_D])
    write_mesh(folder, "meshes/room_shell.ply", sv, sf, uv=uv)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[..., 0] = 200
    write_texture(folder, "textures/room_shell.png", tex)
    # desk: 1.2 x 0.6 top at 0.72-0.75 m on a 0.4 m wide pedestal; origin on the floor
    top_v, top_f = box_arrays((1.2, 0.6, 0.03), (0, 0, 0.735))
    ped_v, ped_f = box_arrays((0.4, 0.55, 0.72), (0.35, 0, 0.36))
    dv = np.vstack([top_v, ped_v])
    df = np.vstack([top_f, ped_f + len(top_v)])
    write_mesh(folder, "meshes/desk.glb", dv, df, vertex_colors=np.full((len(dv), 3), 0.6))
    hull = trimesh.convex.convex_hull(np.asarray(ORNAMENT_POINTS))
    write_mesh(folder, "meshes/ornament.ply", hull.vertices, hull.faces)

    room = Room(
        frame=[[0, 0], [ROOM_W, 0], [ROOM_W, ROOM_D], [0, ROOM_D]],
        z_min=0.0, z_max=ROOM_H,
        shell_mesh="meshes/room_shell.ply", shell_texture="textures/room_shell.png",
        colliders=[
            BoxCollider(center=[2.0, 1.5, -0.1], size=[4.4, 3.4, 0.2]),       # floor slab
            BoxCollider(center=[-0.1, 1.5, 1.3], size=[0.2, 3.4, 2.6]),       # west wall
        ],
        friction=0.6, restitution=0.1)
    desk = SceneObject(
        id="desk", name="Desk", category="desk", mesh="meshes/desk.glb",
        pose=Pose(location=[1.2, 2.3, 0.0], rotation=quat_z(30)),
        colliders=[BoxCollider(center=[0, 0, 0.735], size=[1.2, 0.6, 0.03]),
                   BoxCollider(center=[0.35, 0, 0.36], size=[0.4, 0.55, 0.72])],
        mass=25.0, friction=0.5, restitution=0.2, source_patches=[3, 7, "s2-14"],
        ground_truth_id="gt_desk_01")
    ornament = SceneObject(
        id="ornament-1", name="Vase", mesh="meshes/ornament.ply",
        pose=Pose(location=[1.0, 2.3, 0.75]),
        colliders=[ConvexHullCollider(points=ORNAMENT_POINTS)],
        density=2400.0, friction=0.4, restitution=0.05)
    return SceneModel(
        room=room,
        lights=[Light(id="ceiling_0", type="area", position=[2.0, 1.5, 2.55],
                      colour=[1.0, 0.96, 0.9], power=60.0, size=0.6)],
        objects=[desk, ornament],
        scan_spots=[ScanSpot(id="spot_0", pose=Pose(location=[2.0, 1.0, 0.0], rotation=quat_z(90)))],
        provenance=Provenance(
            created_by=CreatedBy(tool="test_scene_model", version="0.1.0"),
            created_at="2024-05-01T12:00:00+00:00",
            stages=[Stage(name="room_frame", parameters={"voxel_m": 0.1, "sigma_m": 0.05},
                          metrics={"vertices": 4, "area_m2": 12.0, "method": "moreira"},
                          inputs=["scans/spot_0.npz", "sha256:0f3a"])]))


@pytest.fixture
def scene_dir(tmp_path):
    folder = tmp_path / "scene"
    save_scene_model(build_model(folder), folder)
    return folder


def edit_json(folder: Path, change) -> None:
    path = folder / "scene.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data, indent=2))  # allow_nan: NaN tests write NaN literals


def load_error(folder: Path) -> str:
    with pytest.raises(SceneModelError) as info:
        load_scene_model(folder)
    return str(info.value)


def temp_leftovers(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if ".tmp" in p.name)


# --------------------------------------------------------------------------
# round trip and helpers
# --------------------------------------------------------------------------
def test_round_trip_equal(tmp_path):
    folder = tmp_path / "scene"
    model = build_model(folder)
    scene = save_scene_model(model, folder)
    assert scene == folder / "scene.json"
    loaded = load_scene_model(folder)
    assert loaded == model
    assert load_scene_model(scene) == model          # the scene.json path works too
    # saving what was loaded writes the same bytes
    before = scene.read_bytes()
    save_scene_model(loaded, folder)
    assert scene.read_bytes() == before
    assert temp_leftovers(folder) == []


def test_file_declares_format_units_axis(scene_dir):
    data = json.loads((scene_dir / "scene.json").read_text())
    assert (data["format"], data["version"], data["units"], data["up_axis"]) == (FORMAT, VERSION, "metres", "Z")
    assert data["objects"][0]["colliders"][0]["type"] == "box"
    assert data["objects"][1]["colliders"][0]["type"] == "convex_hull"
    assert "mass" not in data["objects"][1] and data["objects"][1]["density"] == 2400.0
    assert data["lights"][0]["colour"] == [1.0, 0.96, 0.9]


def test_unknown_keys_survive_round_trip(scene_dir, tmp_path):
    def add(d):
        d["artist_notes"] = {"by": "mika", "tags": ["cozy"]}
        d["objects"][0]["blender"] = {"material": "Oak"}
        d["objects"][0]["colliders"][1]["margin"] = 0.004
        d["room"]["colliders"][0]["label"] = "floor"
        d["provenance"]["stages"][0]["duration_s"] = 1.5
    edit_json(scene_dir, add)
    model = load_scene_model(scene_dir)
    assert model.extras == {"artist_notes": {"by": "mika", "tags": ["cozy"]}}
    assert model.objects[0].extras == {"blender": {"material": "Oak"}}
    assert model.objects[0].colliders[1].extras == {"margin": 0.004}
    out = tmp_path / "copy"
    save_scene_model(model, out, copy_files={rel: scene_dir / rel for _, rel in model.files()})
    data = json.loads((out / "scene.json").read_text())
    assert data["artist_notes"]["tags"] == ["cozy"]
    assert data["objects"][0]["blender"] == {"material": "Oak"}
    assert data["objects"][0]["colliders"][1]["margin"] == 0.004
    assert data["room"]["colliders"][0]["label"] == "floor"
    assert data["provenance"]["stages"][0]["duration_s"] == 1.5
    assert load_scene_model(out) == model


def test_helpers(scene_dir):
    model = load_scene_model(scene_dir)
    assert model.object_by_id("desk").name == "Desk"
    with pytest.raises(KeyError, match="chair"):
        model.object_by_id("chair")
    hull_volume = trimesh.convex.convex_hull(np.asarray(ORNAMENT_POINTS)).volume
    orn = model.object_by_id("ornament-1")
    assert orn.mass is None
    assert orn.effective_mass == pytest.approx(2400.0 * hull_volume)
    assert model.total_mass() == pytest.approx(25.0 + 2400.0 * hull_volume)
    assert model.with_computed_masses().object_by_id("ornament-1").mass == pytest.approx(orn.effective_mass)
    desk = model.object_by_id("desk")
    assert desk.collider_volume() == pytest.approx(1.2 * 0.6 * 0.03 + 0.4 * 0.55 * 0.72)
    lo, hi = model.bounds()
    # room colliders stick out below the floor and beyond the west wall
    assert lo == pytest.approx([-0.2, -0.2, -0.2]) and hi[2] == pytest.approx(ROOM_H)
    dlo, dhi = desk.bounds()
    assert dhi[2] == pytest.approx(0.75) and dlo[2] == pytest.approx(0.0)
    assert model.room.floor_area() == pytest.approx(12.0)


def test_pose_rotation_convention():
    pose = Pose(location=[1, 2, 3], rotation=quat_z(90))
    assert pose.apply([[1, 0, 0]])[0] == pytest.approx([1, 3, 3])  # +X turns to +Y
    assert np.allclose(quat_to_matrix([0.0, 1.0, 0.0, 0.0]), np.diag([1, -1, -1]))


def test_numpy_and_list_inputs_compare_equal_after_load(tmp_path):
    folder = tmp_path / "s"
    model = build_model(folder)
    model.objects[0].pose = Pose(location=np.array([1.2, 2.3, 0.0]), rotation=np.array(quat_z(30)))
    save_scene_model(model, folder)
    assert load_scene_model(folder) == model


def test_concave_room_frame_accepted(scene_dir):
    # L-shaped room with a chamfered corner and a redundant collinear vertex
    frame = [[0, 0], [2, 0], [4, 0], [4, 1.5], [2.5, 3], [2, 3], [2, 1.5], [0, 1.5]]
    edit_json(scene_dir, lambda d: d["room"].__setitem__("frame", frame))
    assert load_scene_model(scene_dir).room.frame[2] == (4.0, 0.0)


def test_polygon_self_intersection_helper():
    assert polygon_self_intersections([[0, 0], [1, 0], [1, 1], [0, 1]]) == []
    assert polygon_self_intersections([[0, 0], [1, 1], [1, 0], [0, 1]]) != []       # bow tie
    assert polygon_self_intersections([[0, 0], [2, 0], [1, 0], [1, 1]]) != []       # spike back
    # a vertex touching a non-adjacent edge
    assert polygon_self_intersections([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]]) != []


# --------------------------------------------------------------------------
# validation errors: each names the file and the exact field path
# --------------------------------------------------------------------------
def _set(path: str, value):
    """Change data at a dotted/indexed path like objects[0].colliders[1].size."""
    import re
    tokens = re.findall(r"[^.\[\]]+|\[\d+\]", path)

    def change(d):
        node = d
        keys = [int(t[1:-1]) if t.startswith("[") else t for t in tokens]
        for k in keys[:-1]:
            node = node[k]
        if value is _DELETE:
            del node[keys[-1]]
        else:
            node[keys[-1]] = value
    return change


class _Delete:
    """Marker: delete the field (a stable repr keeps test ids equal across xdist workers)."""

    def __repr__(self):
        return "<delete>"


_DELETE = _Delete()
NAN = float("nan")

INVALID_CASES = [
    # (field path edited, new value, field path expected in the message, words expected)
    ("objects[0].name", _DELETE, "objects[0].name", "missing required field"),
    ("room.z_min", _DELETE, "room.z_min", "missing required field"),
    ("provenance", _DELETE, "provenance", "missing required field"),
    ("objects[1].friction", "high", "objects[1].friction", "must be a number, got string"),
    ("objects[0].colliders", {"type": "box"}, "objects[0].colliders", "must be an array, got object"),
    ("objects[0].fixed", "yes", "objects[0].fixed", "must be true or false"),
    ("lights[0].position", [1, 2], "lights[0].position", "array of 3 numbers"),
    ("objects[0].colliders[1].size", [0.4, NAN, 0.72], "objects[0].colliders[1].size", "finite"),
    ("objects[0].mass", float("inf"), "objects[0].mass", "finite"),
    ("objects[0].mass", -3.0, "objects[0].mass", "must be > 0 kg"),
    ("objects[0].mass", 0, "objects[0].mass", "must be > 0 kg"),
    ("objects[1].density", _DELETE, "objects[1].mass", "'mass' (kg) or 'density'"),
    ("objects[1].id", "desk", "objects[1].id", "duplicate id 'desk' (also objects[0].id)"),
    ("objects[0].id", "desk 1", "objects[0].id", "may only contain"),
    ("objects[0].colliders[1].size", [0.4, 0.55, -0.1], "objects[0].colliders[1].size", "> 0"),
    ("objects[0].colliders[0].type", "sphere", "objects[0].colliders[0].type", "unknown collider type"),
    ("objects[1].colliders[0].points", [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]],
     "objects[1].colliders[0].points", "coplanar"),
    ("objects[1].colliders[0].points", [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
     "objects[1].colliders[0].points", "at least 4 points"),
    ("objects[1].colliders[0].points", [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, "up"]],
     "objects[1].colliders[0].points[3]", "must be a number"),
    ("objects[0].pose.rotation", [1, 1, 0, 0], "objects[0].pose.rotation", "unit length"),
    ("room.colliders[1].rotation", [0.5, 0.5, 0.5], "room.colliders[1].rotation", "array of 4 numbers"),
    ("room.colliders[0].type", "convex_hull", "room.colliders[0].type", "must be 'box'"),
    ("room.colliders", [], "room.colliders", "at least one"),
    ("objects[0].restitution", 1.5, "objects[0].restitution", "<= 1"),
    ("room.friction", -0.1, "room.friction", ">= 0"),
    ("lights[0].colour", [1.2, 1, 1], "lights[0].colour", "0..1"),
    ("lights[0].type", "spot", "lights[0].type", "point, area"),
    ("lights[0].power", -5, "lights[0].power", ">= 0 W"),
    ("room.z_max", -1.0, "room.z_max", "above z_min"),
    ("room.frame", [[0, 0], [4, 0]], "room.frame", "at least 3 vertices"),
    ("room.frame", [[0, 0], [0, 3], [4, 3], [4, 0]], "room.frame", "clockwise"),
    ("room.frame", [[0, 0], [4, 3], [4, 0], [0, 3]], "room.frame", "intersects itself"),
    ("room.frame", [[0, 0], [1, 1], [2, 2]], "room.frame", "zero area"),
    ("room.frame", [[0, 0], [4, 0], [4, 3], [0, 3], [0, 0]], "room.frame", "do not repeat the first vertex"),
    ("room.frame", [[0, 0], [4, 0], [4, "3"]], "room.frame[2]", "must be a number"),
    ("units", "feet", "units", "'metres'"),
    ("up_axis", "Y", "up_axis", "'Z'"),
    ("format", "blender-scene", "format", "unknown format"),
    ("version", 2, "version", "written by a newer version"),
    ("version", "1", "version", "must be an integer"),
    ("provenance.created_at", "yesterday", "provenance.created_at", "ISO 8601"),
    ("provenance.created_by.version", _DELETE, "provenance.created_by.version", "missing"),
    ("provenance.stages[0].metrics.area_m2", [1, 2], "provenance.stages[0].metrics.area_m2", "must be a number"),
    ("provenance.stages[0].inputs", ["a.npz", 3], "provenance.stages[0].inputs[1]", "non-empty string"),
    ("objects[0].source_patches", [1, True], "objects[0].source_patches[1]", "integer or a string"),
    ("objects[0].mesh", "meshes/desk.obj", "objects[0].mesh", ".glb or .gltf or .ply"),
    ("room.shell_texture", "textures/room_shell.jpg", "room.shell_texture", ".png"),
    ("objects[0].mesh", "meshes/missing.glb", "objects[0].mesh", "does not exist"),
    ("objects[0].extra_nan", NAN, "objects[0].extra_nan", "not plain JSON"),
]


@pytest.mark.parametrize("edit_path,value,field_path,words", INVALID_CASES,
                         ids=[f"{c[0]}={c[1]!r}"[:60] for c in INVALID_CASES])
def test_invalid_file_rejected_with_field_path(scene_dir, edit_path, value, field_path, words):
    edit_json(scene_dir, _set(edit_path, value))
    msg = load_error(scene_dir)
    assert msg.startswith(f"{scene_dir / 'scene.json'}, field '{field_path}': "), msg
    assert words in msg, msg


def test_newer_version_says_upgrade(scene_dir):
    # even when the rest of the file changed shape in that newer version
    edit_json(scene_dir, lambda d: (d.__setitem__("version", 7), d.pop("room")))
    msg = load_error(scene_dir)
    assert "newer version" in msg and "upgrade" in msg and "field 'version'" in msg


def test_invalid_json_reports_line_and_column(scene_dir):
    (scene_dir / "scene.json").write_text('{\n  "format": "quake-scene-model",\n  "version": 1,,\n}\n')
    msg = load_error(scene_dir)
    assert msg.startswith(f"{scene_dir / 'scene.json'}:3: invalid JSON")
    assert "line 3, column 16" in msg


def test_duplicate_json_key_rejected(scene_dir):
    text = (scene_dir / "scene.json").read_text().replace('"version": 1,', '"version": 1, "version": 1,', 1)
    (scene_dir / "scene.json").write_text(text)
    assert "duplicate key 'version'" in load_error(scene_dir)


def test_non_object_and_missing_file(tmp_path, scene_dir):
    (scene_dir / "scene.json").write_text("[1, 2]")
    assert "must be an object, got array" in load_error(scene_dir)
    with pytest.raises(SceneModelError, match="no scene.json"):
        load_scene_model(tmp_path / "nowhere")


def test_missing_file_can_be_skipped(scene_dir):
    (scene_dir / "meshes" / "desk.glb").unlink()
    assert "objects[0].mesh" in load_error(scene_dir)
    assert load_scene_model(scene_dir, check_files_exist=False).objects[0].mesh == "meshes/desk.glb"


def test_in_memory_model_validated_before_save(tmp_path):
    folder = tmp_path / "s"
    model = build_model(folder)
    model.objects[0].colliders[1].size = (0.4, 0.0, 0.72)
    with pytest.raises(SceneModelError, match=r"field 'objects\[0\]\.colliders\[1\]\.size'"):
        save_scene_model(model, folder)
    assert not (folder / "scene.json").exists()


# --------------------------------------------------------------------------
# paths must stay inside the folder
# --------------------------------------------------------------------------
@pytest.mark.parametrize("bad,words", [
    ("../x.ply", "'..'"),
    ("meshes/../../x.ply", "'..'"),
    ("/etc/passwd", "absolute path"),
    ("C:/x.ply", "absolute path"),
    ("meshes\\desk.glb", "'/' as the separator"),
    ("", "must not be empty"),
])
def test_path_escapes_rejected_on_load(scene_dir, bad, words):
    (scene_dir.parent / "x.ply").write_bytes((scene_dir / "meshes" / "ornament.ply").read_bytes())
    edit_json(scene_dir, _set("objects[1].mesh", bad))
    msg = load_error(scene_dir)
    assert "field 'objects[1].mesh'" in msg and words in msg, msg


def test_symlink_out_of_folder_rejected(scene_dir, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "evil.ply").write_bytes((scene_dir / "meshes" / "ornament.ply").read_bytes())
    (scene_dir / "meshes" / "evil.ply").symlink_to(outside / "evil.ply")
    (scene_dir / "linked").symlink_to(outside, target_is_directory=True)
    for rel in ("meshes/evil.ply", "linked/evil.ply"):
        edit_json(scene_dir, _set("objects[1].mesh", rel))
        msg = load_error(scene_dir)
        assert "field 'objects[1].mesh'" in msg and "outside the scene folder" in msg, msg
    # a symlink that stays inside is fine
    (scene_dir / "meshes" / "alias.ply").symlink_to("ornament.ply")
    edit_json(scene_dir, _set("objects[1].mesh", "meshes/alias.ply"))
    assert load_scene_model(scene_dir).objects[1].mesh == "meshes/alias.ply"


def test_escapes_rejected_on_save_and_in_helpers(tmp_path, scene_dir):
    folder = tmp_path / "s"
    model = build_model(folder)
    model.objects[1].mesh = "/etc/passwd.ply"
    with pytest.raises(SceneModelError, match="absolute path"):
        save_scene_model(model, folder)
    assert not (folder / "scene.json").exists()
    model = build_model(folder)
    with pytest.raises(SceneModelError, match="'..'"):
        save_scene_model(model, folder, copy_files={"../stolen.ply": folder / "meshes/ornament.ply"})
    assert not (tmp_path / "stolen.ply").exists()
    with pytest.raises(SceneModelError, match="'..'"):
        write_mesh(folder, "../x.ply", *box_arrays((1, 1, 1)))
    with pytest.raises(SceneModelError, match="absolute"):
        read_mesh(folder, "/etc/passwd")
    with pytest.raises(SceneModelError, match="outside"):
        (folder / "out").symlink_to(tmp_path, target_is_directory=True)
        resolve_inside(folder, "out/x.ply")
    assert resolve_inside(folder, "meshes/desk.glb", must_exist=True) == (folder / "meshes/desk.glb").resolve()


# --------------------------------------------------------------------------
# atomic, validate-first saving
# --------------------------------------------------------------------------
def test_failed_save_leaves_old_file_byte_identical(scene_dir):
    scene = scene_dir / "scene.json"
    before = scene.read_bytes()
    model = load_scene_model(scene_dir)
    bad = copy.deepcopy(model)
    bad.objects[0].mass = -1.0
    with pytest.raises(SceneModelError, match=r"objects\[0\]\.mass"):
        save_scene_model(bad, scene_dir)
    bad = copy.deepcopy(model)
    bad.objects[0].mesh = "meshes/not_written_yet.glb"
    with pytest.raises(SceneModelError, match="does not exist"):
        save_scene_model(bad, scene_dir)
    bad = copy.deepcopy(model)
    bad.extras = {"oops": float("nan")}
    with pytest.raises(SceneModelError, match="not plain JSON"):
        save_scene_model(bad, scene_dir)
    bad = copy.deepcopy(model)
    bad.objects[0].extras = {"mass": 3}
    with pytest.raises(SceneModelError, match="clashes"):
        save_scene_model(bad, scene_dir)
    assert scene.read_bytes() == before
    assert temp_leftovers(scene_dir) == []
    # a valid change replaces the file, still without leftovers
    model.objects[0].mass = 30.0
    save_scene_model(model, scene_dir)
    assert json.loads(scene.read_text())["objects"][0]["mass"] == 30.0
    assert temp_leftovers(scene_dir) == []


def test_save_copies_files(tmp_path, scene_dir):
    model = load_scene_model(scene_dir)
    model.objects[0].mesh = "assets/desk_v2.glb"
    out = tmp_path / "edited"
    copies = {rel: scene_dir / rel for _, rel in load_scene_model(scene_dir).files()}
    copies["assets/desk_v2.glb"] = scene_dir / "meshes/desk.glb"
    save_scene_model(model, out, copy_files=copies)
    assert (out / "assets/desk_v2.glb").read_bytes() == (scene_dir / "meshes/desk.glb").read_bytes()
    assert load_scene_model(out) == model
    with pytest.raises(SceneModelError, match="does not exist"):
        save_scene_model(model, tmp_path / "e2", copy_files={"meshes/a.ply": tmp_path / "nope.ply"})


# --------------------------------------------------------------------------
# meshes
# --------------------------------------------------------------------------
def _test_mesh():
    rng = np.random.default_rng(0)
    v, f = box_arrays((0.5, 0.3, 0.2), (1.0, 2.0, 0.1))
    colors = rng.integers(0, 256, size=(len(v), 4), dtype=np.uint8)
    uv = rng.random((len(v), 2))
    return v, f, colors, uv


@pytest.mark.parametrize("rel", ["m/box.ply", "m/box.glb"])
def test_mesh_round_trip(tmp_path, rel):
    v, f, colors, uv = _test_mesh()
    path = write_mesh(tmp_path, rel, v, f, vertex_colors=colors, uv=uv)
    assert path == (tmp_path / rel).resolve()
    assert temp_leftovers(tmp_path) == []
    got = read_mesh_data(tmp_path, rel)
    assert got.vertices.shape == v.shape and np.allclose(got.vertices, v, atol=1e-6)
    assert np.array_equal(got.faces, f)
    assert np.array_equal(got.vertex_colors, colors)
    assert np.allclose(got.uv, uv, atol=1e-6)
    vv, ff = read_mesh(tmp_path, rel)
    assert np.allclose(vv, v, atol=1e-6) and np.array_equal(ff, f)


def test_mesh_geometry_only_and_float_colours(tmp_path):
    v, f, _, _ = _test_mesh()
    write_mesh(tmp_path, "a.ply", v, f)
    got = read_mesh_data(tmp_path, "a.ply")
    assert got.uv is None and np.allclose(got.vertices, v, atol=1e-6)
    write_mesh(tmp_path, "b.glb", v, f, vertex_colors=np.full((len(v), 3), 0.5))
    got = read_mesh_data(tmp_path, "b.glb")
    assert np.all(got.vertex_colors == [128, 128, 128, 255]) and got.uv is None


def test_glb_is_y_up_on_disk(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 2.6]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    write_mesh(tmp_path, "t.glb", v, f)
    raw = trimesh.load(tmp_path / "t.glb", force="mesh", process=False)
    # scene (x, y, z) is glTF (x, z, -y): the 2.6 m point is up the glTF Y axis
    assert np.allclose(raw.vertices, [[0, 0, 0], [1, 0, 0], [0, 0, -1], [0, 2.6, 0]], atol=1e-6)
    assert raw.volume == pytest.approx(trimesh.Trimesh(v, f).volume)  # winding kept
    assert np.allclose(read_mesh(tmp_path, "t.glb")[0], v, atol=1e-6)


def test_open3d_reads_written_ply(tmp_path):
    import open3d as o3d

    v, f, colors, uv = _test_mesh()
    path = write_mesh(tmp_path, "o3d.ply", v, f, vertex_colors=colors, uv=uv)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert np.allclose(np.asarray(mesh.vertices), v, atol=1e-6)
    assert np.array_equal(np.asarray(mesh.triangles), f)
    assert np.allclose(np.asarray(mesh.vertex_colors), colors[:, :3] / 255.0, atol=1e-6)


def test_write_mesh_rejects_bad_arrays(tmp_path):
    v, f, _, _ = _test_mesh()
    with pytest.raises(SceneModelError, match="face indices"):
        write_mesh(tmp_path, "a.ply", v, f + len(v))
    with pytest.raises(SceneModelError, match="non-finite"):
        write_mesh(tmp_path, "a.ply", np.where(v > 1.2, np.nan, v), f)
    with pytest.raises(SceneModelError, match="vertex_colors"):
        write_mesh(tmp_path, "a.ply", v, f, vertex_colors=np.full((len(v), 3), 2.0))
    with pytest.raises(SceneModelError, match=r"use \.ply or \.glb"):
        write_mesh(tmp_path, "a.obj", v, f)
    assert list(tmp_path.iterdir()) == []


def test_documented_example_is_the_test_model(tmp_path):
    doc = (Path(__file__).resolve().parents[1] / "docs" / "scene_model.md").read_text()
    example = doc.split("## Example", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    assert SceneModel.from_dict(json.loads(example), source="docs/scene_model.md") == build_model(tmp_path / "s")
