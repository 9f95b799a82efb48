"""Scene models and motions for the Blender runtime tests (pure Python, no bpy).

``build_room_model``: a 4 x 3 x 2.6 m room (floor, ceiling, four walls as box
colliders) with a heavy low box, a tall thin ornament (0.05 x 0.05 x 0.4 m),
a stack of three boxes, a two-part cabinet, a fixed built-in counter and a
convex-hull vase standing on the low box.  ``build_slide_model``: the same room with two 0.3 m cubes of
materials 0.04 and 0.64 on a floor of friction 1.0: contact coefficients 0.2 and 0.8 by the
pair rule sqrt(mu_a mu_b) (docs/scene_model.md).

Motions: ``quake_motion`` scales the real record ``AA06EA01.csv`` to a JMA
intensity over a 20 s window; ``constant_push_motion`` is a constant
horizontal room acceleration (the analytic sliding check).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh

from quake_addon.scene_model import (
    BoxCollider, ConvexHullCollider, CreatedBy, Light, Pose, Provenance, Room, ScanSpot,
    SceneModel, SceneObject, save_scene_model, write_mesh, write_texture,
)
from quake_addon.seismic.motion import MOTION_FORMAT, MOTION_VERSION, Motion, MotionParameters, make_motion, save_motion

ROOM_W, ROOM_D, ROOM_H = 4.0, 3.0, 2.6
ORNAMENT_SIZE = (0.05, 0.05, 0.4)
VASE_POINTS = [  # a faceted 10 cm vase, 18 cm tall, object space (base at z=0)
    [0.05, 0, 0], [-0.05, 0, 0], [0, 0.05, 0], [0, -0.05, 0],
    [0.035, 0.035, 0.18], [-0.035, 0.035, 0.18], [0.035, -0.035, 0.18], [-0.035, -0.035, 0.18],
]
JMA_RECORD = Path(__file__).resolve().parent / "data" / "quakes" / "jma_csv" / "AA06EA01.csv"


def quat_z(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def box_arrays(extents, center=(0, 0, 0), inward=False):
    m = trimesh.creation.box(extents=extents)
    v = np.asarray(m.vertices) + np.asarray(center, float)
    f = np.asarray(m.faces)
    return v, (f[:, ::-1] if inward else f)


def _room(folder: Path, friction: float) -> Room:
    sv, sf = box_arrays((ROOM_W, ROOM_D, ROOM_H), (ROOM_W / 2, ROOM_D / 2, ROOM_H / 2), inward=True)
    uv = np.column_stack([sv[:, 0] / ROOM_W, sv[:, 1] / ROOM_D])
    write_mesh(folder, "meshes/room_shell.ply", sv, sf, uv=uv)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[..., 0], tex[..., 1], tex[..., 2] = 200, 190, 170
    write_texture(folder, "textures/room_shell.png", tex)
    t = 0.2  # slab / wall thickness, outside the room volume
    W, D, H = ROOM_W, ROOM_D, ROOM_H
    colliders = [
        BoxCollider(center=[W / 2, D / 2, -t / 2], size=[W + 2 * t, D + 2 * t, t]),      # floor
        BoxCollider(center=[W / 2, D / 2, H + t / 2], size=[W + 2 * t, D + 2 * t, t]),  # ceiling
        BoxCollider(center=[-t / 2, D / 2, H / 2], size=[t, D + 2 * t, H]),              # west
        BoxCollider(center=[W + t / 2, D / 2, H / 2], size=[t, D + 2 * t, H]),           # east
        BoxCollider(center=[W / 2, -t / 2, H / 2], size=[W, t, H]),                      # south
        BoxCollider(center=[W / 2, D + t / 2, H / 2], size=[W, t, H]),                   # north
    ]
    return Room(frame=[[0, 0], [W, 0], [W, D], [0, D]], z_min=0.0, z_max=H,
                shell_mesh="meshes/room_shell.ply", shell_texture="textures/room_shell.png",
                colliders=colliders, friction=friction, restitution=0.1)


def _box_object(folder: Path, ident: str, name: str, size, location, *, mass=None, density=None,
                friction=0.6, restitution=0.05, rotation=(1.0, 0.0, 0.0, 0.0), colour=None,
                fixed=False) -> SceneObject:
    """A box with its origin at the centre of its base (as scanned furniture sits on the floor)."""
    v, f = box_arrays(size, (0, 0, size[2] / 2))
    rel = f"meshes/{ident}.ply"
    rgb = None if colour is None else np.tile(np.asarray(colour, float), (len(v), 1))
    write_mesh(folder, rel, v, f, vertex_colors=rgb)
    return SceneObject(id=ident, name=name, mesh=rel, pose=Pose(location=location, rotation=rotation),
                       colliders=[BoxCollider(center=[0, 0, size[2] / 2], size=size)],
                       mass=mass, density=density, friction=friction, restitution=restitution, fixed=fixed)


def _provenance(tool: str) -> Provenance:
    return Provenance(created_by=CreatedBy(tool=tool, version="0.1.0"), created_at="2024-05-01T12:00:00+00:00")


def build_room_model(folder: Path) -> SceneModel:
    """The standard test room (see module docstring); saved to ``folder``; returns the model."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    objs = [
        _box_object(folder, "low_box", "Heavy low box", (0.6, 0.4, 0.3), [1.0, 1.0, 0.0], mass=40.0,
                    friction=0.6, colour=(0.5, 0.3, 0.2)),
        _box_object(folder, "ornament", "Tall thin ornament", ORNAMENT_SIZE, [2.6, 1.0, 0.0],
                    density=700.0, friction=0.5, colour=(0.9, 0.9, 0.2)),
    ]
    # a stack of three boxes, slightly smaller going up
    z = 0.0
    for k, (sx, sz) in enumerate([(0.4, 0.25), (0.35, 0.2), (0.3, 0.15)]):
        objs.append(_box_object(folder, f"stack_{k}", f"Stack box {k}", (sx, sx, sz), [1.0, 2.2, z],
                                mass=4.0 - k, friction=0.5, rotation=quat_z(5 * k)))
        z += sz
    # cabinet: body + plinth (two parts), rotated 90 degrees against the east wall
    cab_body = BoxCollider(center=[0, 0, 0.95], size=[0.9, 0.45, 1.7])
    cab_plinth = BoxCollider(center=[0, 0, 0.05], size=[0.86, 0.41, 0.1])
    bv, bf = box_arrays(cab_body.size, cab_body.center)
    pv, pf = box_arrays(cab_plinth.size, cab_plinth.center)
    write_mesh(folder, "meshes/cabinet.glb", np.vstack([bv, pv]), np.vstack([bf, pf + len(bv)]),
               vertex_colors=np.full((len(bv) + len(pv), 3), 0.7))
    objs.append(SceneObject(id="cabinet", name="Cabinet", category="cabinet", mesh="meshes/cabinet.glb",
                            pose=Pose(location=[ROOM_W - 0.3, 1.8, 0.0], rotation=quat_z(90)),
                            colliders=[cab_body, cab_plinth], mass=60.0, friction=0.5, restitution=0.05))
    # built-in counter: a fixed (passive) body
    objs.append(_box_object(folder, "counter", "Built-in counter", (0.8, 0.6, 0.9), [2.2, 2.6, 0.0], mass=80.0,
                            friction=0.5, fixed=True, colour=(0.3, 0.3, 0.35)))
    hull = trimesh.convex.convex_hull(np.asarray(VASE_POINTS, float))
    write_mesh(folder, "meshes/vase.ply", hull.vertices, hull.faces)
    objs.append(SceneObject(id="vase", name="Vase", mesh="meshes/vase.ply",
                            pose=Pose(location=[0.9, 1.0, 0.3]),  # on top of the low box
                            colliders=[ConvexHullCollider(points=VASE_POINTS)],
                            density=1500.0, friction=0.5, restitution=0.1))
    model = SceneModel(
        room=_room(folder, friction=0.8),
        lights=[Light(id="ceiling_0", type="point", position=[2.0, 1.5, 2.5], colour=[1.0, 0.96, 0.9],
                      power=200.0, size=0.1),
                Light(id="panel_0", type="area", position=[1.0, 1.0, 2.58], colour=[1.0, 1.0, 1.0],
                      power=60.0, size=0.6)],
        objects=objs,
        scan_spots=[ScanSpot(id="spot_0", pose=Pose(location=[2.0, 0.5, 0.0], rotation=quat_z(90)))],
        provenance=_provenance("blender_fixtures"))
    save_scene_model(model, folder)
    return model


SLIDE_FLOOR_FRICTION = 1.0
SLIDE_CONTACTS = {"slider_low": 0.2, "slider_high": 0.8}       # the pair coefficients the test expects
SLIDE_FRICTIONS = {k: mu ** 2 / SLIDE_FLOOR_FRICTION for k, mu in SLIDE_CONTACTS.items()}   # materials


def build_slide_model(folder: Path) -> SceneModel:
    """Two 0.3 m cubes (10 kg) with frictions 0.04 / 0.64 near the east wall, floor friction 1.0
    (contacts 0.2 / 0.8)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    objs = [_box_object(folder, ident, ident, (0.3, 0.3, 0.3), [3.3, y, 0.0], mass=10.0, friction=mu,
                        restitution=0.0)
            for (ident, mu), y in zip(SLIDE_FRICTIONS.items(), (0.8, 2.2))]
    model = SceneModel(room=_room(folder, friction=SLIDE_FLOOR_FRICTION), objects=objs,
                       provenance=_provenance("blender_fixtures"))
    save_scene_model(model, folder)
    return model


def quake_motion(path: Path, intensity: str, window_s: float = 20.0, rate_hz: float = 60.0) -> Path:
    """The JMA record scaled to ``intensity`` over its strongest ``window_s``, saved as npz."""
    from quake_addon.seismic.readers import load_record

    record = load_record([JMA_RECORD])
    motion = make_motion(record, MotionParameters(intensity=intensity, window_s=window_s, rate_hz=rate_hz))
    save_motion(motion, path)
    return Path(path)


def acceleration_motion(path: Path, accel, rate_hz: float, record: str) -> Path:
    """The room acceleration ``accel`` (N, 3) m/s^2 sampled at ``rate_hz`` saved as a motion npz
    (velocity and displacement by summation)."""
    acc = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
    n, dt = len(acc), 1.0 / rate_hz
    vel = np.cumsum(acc, axis=0) * dt
    disp = np.cumsum(vel, axis=0) * dt
    info = {"format": MOTION_FORMAT, "version": MOTION_VERSION, "record": record,
            "scale_factor": 1.0, "achieved_intensity": None, "achieved_class": None,
            "target_intensity": None, "duration_s": n * dt, "n_frames": n, "rate_hz": rate_hz,
            "pga_m_s2": float(np.max(np.linalg.norm(acc, axis=1), initial=0.0))}
    save_motion(Motion(time_s=np.arange(n) * dt, acceleration=acc, velocity=vel, displacement=disp,
                       rate_hz=rate_hz, info=info), path)
    return Path(path)


def constant_push_motion(path: Path, accel=(3.0, 0.0, 0.0), push_s: float = 1.0, total_s: float = 2.0,
                         rate_hz: float = 60.0) -> Path:
    """Room acceleration ``accel`` (m/s^2) for ``push_s``, then zero until ``total_s``; saved as npz."""
    acc = np.zeros((int(round(total_s * rate_hz)), 3))
    acc[:int(round(push_s * rate_hz))] = accel
    return acceleration_motion(path, acc, rate_hz, "synthetic constant push")


def sine_pulse_motion(path: Path, amplitude: float, frequency_hz: float, after_s: float = 4.0,
                      rate_hz: float = 60.0) -> Path:
    """One full sine of room acceleration along +x, ``amplitude`` sin(2 pi f t) for 0 <= t < 1/f
    (the one-sine pulse of rocking studies), then ``after_s`` of rest; sampled at the frame rate
    (the runtime applies one value per frame: the sample at t = j / rate)."""
    n_pulse = int(round(rate_hz / frequency_hz))
    t = np.arange(n_pulse + int(round(after_s * rate_hz))) / rate_hz
    acc = np.zeros((len(t), 3))
    acc[:n_pulse, 0] = amplitude * np.sin(2 * np.pi * frequency_hz * t[:n_pulse])
    return acceleration_motion(path, acc, rate_hz, f"one-sine pulse {amplitude:.4g} m/s2 at {frequency_hz:g} Hz")


def build_block_model(folder: Path, size=(0.3, 0.5, 1.8), *, floor_friction: float = 1.0,
                      block_friction: float = 1.0, mass: float = 100.0, restitution: float = 0.0,
                      floor_tilt_deg: float = 0.0, blocks: int = 1, block_frictions=None) -> SceneModel:
    """A free rigid block (or ``blocks`` of them, 0.8 m apart along y, with ``block_frictions``) on the
    room's floor, restitution ``restitution`` everywhere; ``floor_tilt_deg``: the floor slab turned
    about y (its +x end down) with the blocks standing on it, turned alike."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    room = _room(folder, friction=floor_friction)
    room.restitution = restitution
    tilt = math.radians(floor_tilt_deg)
    q = (math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0)      # about +y: +x goes down, the normal to +x
    floor = room.colliders[0]
    floor.rotation = q
    top = np.asarray(floor.center) + np.array([math.sin(tilt), 0.0, math.cos(tilt)]) * floor.size[2] / 2
    frictions = list(block_frictions) if block_frictions is not None else [block_friction] * blocks
    objs = []
    for k, mu in enumerate(frictions):
        y = ROOM_D / 2 + 0.8 * (k - (len(frictions) - 1) / 2)
        where = top + np.array([0.0, y - top[1], 0.0005])
        objs.append(_box_object(folder, f"block_{k}", f"block {k}", size, where.tolist(), mass=mass,
                                friction=mu, restitution=restitution, rotation=q))
    model = SceneModel(room=room, objects=objs, provenance=_provenance("blender_fixtures"))
    save_scene_model(model, folder)
    return model
