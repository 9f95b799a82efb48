"""Touch-up edits of a scene model (merge, split, fixed / room part, delete): geometry and mass kept."""
from __future__ import annotations

import numpy as np
import pytest

import blender_fixtures as bf
from quake_addon.scene_model import load_scene_model, save_scene_model
from quake_addon.scene_model.edits import delete_objects, merge_objects, set_fixed, split_object
from quake_addon.scene_model.io import read_mesh
from quake_addon.scene_model.schema import SceneModelError


@pytest.fixture()
def room(tmp_path):
    folder = tmp_path / "scene"
    bf.build_room_model(folder)
    return folder, load_scene_model(folder)


def _world_mesh(folder, so):
    v, f = read_mesh(folder, so.mesh)
    return so.pose.apply(v), f


def test_merge_keeps_every_part_where_it_was(room):
    folder, model = room
    a, b = model.object_by_id("low_box"), model.object_by_id("vase")
    before_points = np.vstack([a.world_points(), b.world_points()])
    before_mesh = np.vstack([_world_mesh(folder, a)[0], _world_mesh(folder, b)[0]])
    merged = merge_objects(model, folder, ["low_box", "vase"])
    save_scene_model(merged, folder)
    again = load_scene_model(folder)                       # validated, files present
    m = again.object_by_id("low_box")
    assert [o.id for o in again.objects].count("vase") == 0 and len(again.objects) == len(model.objects) - 1
    assert len(m.colliders) == 2 and m.pose.location == a.pose.location
    assert np.allclose(m.world_points(), before_points, atol=1e-9)       # the vase's hull did not move
    assert np.allclose(_world_mesh(folder, m)[0], before_mesh, atol=1e-5)
    assert m.mass == pytest.approx(a.effective_mass + b.effective_mass)
    assert m.extras["merged_from"] == ["low_box", "vase"]
    with pytest.raises(SceneModelError):
        merge_objects(model, folder, ["low_box"])


def test_split_separates_the_cabinet_body_from_its_plinth(room):
    folder, model = room
    cab = model.object_by_id("cabinet")
    split = split_object(model, folder, "cabinet")
    save_scene_model(split, folder)
    again = load_scene_model(folder)
    pieces = [o for o in again.objects if o.extras.get("split_from") == "cabinet"]
    assert [o.id for o in pieces] == ["cabinet_a", "cabinet_b"]
    body, plinth = pieces
    # the body's collider went with the body, the plinth's with the plinth; masses by volume, summing up
    assert body.colliders[0].size == pytest.approx(cab.colliders[0].size)
    assert plinth.colliders[0].size == pytest.approx(cab.colliders[1].size)
    assert body.mass + plinth.mass == pytest.approx(cab.effective_mass)
    assert body.mass / plinth.mass == pytest.approx(cab.colliders[0].volume() / cab.colliders[1].volume())
    assert np.allclose(np.vstack([body.world_points(), plinth.world_points()]), cab.world_points())
    with pytest.raises(SceneModelError, match="one piece"):
        split_object(again, folder, "low_box")


def test_fixed_room_part_and_delete(room):
    folder, model = room
    fixed = set_fixed(model, ["ornament"])
    assert fixed.object_by_id("ornament").fixed and "room_part" not in fixed.object_by_id("ornament").extras
    part = set_fixed(model, ["stack_0"], room_part=True)
    assert part.object_by_id("stack_0").fixed and part.object_by_id("stack_0").extras["room_part"] is True
    loose = set_fixed(part, ["stack_0"], fixed=False)
    assert not loose.object_by_id("stack_0").fixed and "room_part" not in loose.object_by_id("stack_0").extras
    gone = delete_objects(model, ["vase"])
    assert [o.id for o in gone.objects] == [o.id for o in model.objects if o.id != "vase"]
    with pytest.raises(SceneModelError, match="no object"):
        delete_objects(model, ["ghost_9"])
