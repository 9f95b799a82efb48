"""A small stand-in virtual room for the camera tests (same ``cast`` signature as the world's).

A box room (inward facing shell, object index -1) with coloured boxes on the floor,
optional ceiling panel lights (emissive quads, object index -2) and an optional
emissive window quad on a wall.  Ray casting is open3d's RaycastingScene; the result is a
``RayHits`` with the fields of ``quake_addon.scanner.world``'s API.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d


@dataclasses.dataclass
class Material:
    name: str
    albedo: tuple
    ir_reflectance: float = 0.5
    emissive: bool = False


@dataclasses.dataclass
class Light:
    position: np.ndarray
    colour: np.ndarray
    power: float
    type: str = "panel"
    size: float = 0.6


@dataclasses.dataclass
class ScanSpot:
    name: str
    location: np.ndarray
    yaw: float = 0.0
    tilt_roll: float = 0.0
    tilt_pitch: float = 0.0


@dataclasses.dataclass
class RayHits:
    t: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    object_index: np.ndarray
    material: np.ndarray
    albedo: np.ndarray
    ir_reflectance: np.ndarray
    emissive: np.ndarray
    cos_incidence: np.ndarray


def _quad(p0, u, v):
    """Two triangles of the parallelogram p0, p0+u, p0+u+v, p0+v."""
    p0, u, v = (np.asarray(a, dtype=float) for a in (p0, u, v))
    verts = np.array([p0, p0 + u, p0 + u + v, p0 + v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def _box(lo, hi):
    m = o3d.geometry.TriangleMesh.create_box(*(np.asarray(hi, float) - np.asarray(lo, float)))
    m.translate(np.asarray(lo, dtype=float))
    return np.asarray(m.vertices), np.asarray(m.triangles)


class StandInRoom:
    """Box room ``size`` = (x, y, z) metres with its floor corner at (-x/2, -y/2, 0).

    ``walls`` : albedo of the shell (one material for all six faces unless ``wall_albedos``
    gives six: floor, ceiling, -x, +x, -y, +y).  ``objects``: list of (lo, hi, albedo) boxes.
    ``lights``: list of :class:`Light` (panels get an emissive quad at their position).
    ``window``: (centre, width, height) on the +x wall or None.
    """

    def __init__(self, size=(5.0, 4.0, 2.6), wall_albedo=(0.7, 0.7, 0.7), wall_albedos=None,
                 objects=(), lights=(), window=None, spots=None):
        sx, sy, sz = size
        self.size = np.array(size, dtype=float)
        x0, y0 = -sx / 2, -sy / 2
        self.materials: list[Material] = []
        self.lights = list(lights)
        verts, tris, mat, objs = [], [], [], []

        def add(v, t, m, o):
            base = sum(len(a) for a in verts)
            verts.append(v)
            tris.append(t + base)
            mat.extend([m] * len(t))
            objs.extend([o] * len(t))

        def material(name, albedo, emissive=False):
            self.materials.append(Material(name, tuple(albedo), 0.5, emissive))
            return len(self.materials) - 1

        albs = wall_albedos or [wall_albedo] * 6
        faces = [((x0, y0, 0), (sx, 0, 0), (0, sy, 0)),           # floor
                 ((x0, y0, sz), (sx, 0, 0), (0, sy, 0)),          # ceiling
                 ((x0, y0, 0), (0, sy, 0), (0, 0, sz)),           # -x wall
                 ((-x0, y0, 0), (0, sy, 0), (0, 0, sz)),          # +x wall
                 ((x0, y0, 0), (sx, 0, 0), (0, 0, sz)),           # -y wall
                 ((x0, -y0, 0), (sx, 0, 0), (0, 0, sz))]          # +y wall
        for i, (p0, u, v) in enumerate(faces):
            add(*_quad(p0, u, v), material(f"shell{i}", albs[i]), -1)
        for k, (lo, hi, alb) in enumerate(objects):
            add(*_box(lo, hi), material(f"object{k}", alb), k)
        for light in self.lights:
            if light.type in ("panel", "circular"):
                s = light.size
                p0 = np.asarray(light.position, float) - (s / 2, s / 2, 0)
                add(*_quad(p0, (s, 0, 0), (0, s, 0)), material("light", light.colour, True), -2)
        if window is not None:
            (cy, cz), w, h = window
            p0 = (-x0 - 1e-3, cy - w / 2, cz - h / 2)
            add(*_quad(p0, (0, w, 0), (0, 0, h)), material("window", (1.0, 1.0, 1.0), True), -1)
        self._mat = np.array(mat)
        self._obj = np.array(objs)
        self._albedo = np.array([m.albedo for m in self.materials], dtype=np.float32)
        self._emissive = np.array([m.emissive for m in self.materials])
        self._ir = np.array([m.ir_reflectance for m in self.materials], dtype=np.float32)
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.concatenate(verts).astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.concatenate(tris).astype(np.int32))
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(mesh)
        self.scan_spots = spots if spots is not None else [ScanSpot("spot0", np.array([0.0, 0.0, 1.2]))]

    def cast(self, origins, directions) -> RayHits:
        d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        o = np.asarray(origins, dtype=np.float32)
        o = np.broadcast_to(o.reshape(3), d.shape) if o.size == 3 else o.reshape(-1, 3)
        res = self._scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, d], 1))))
        t = res["t_hit"].numpy()
        prim = res["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        tri = np.where(hit, prim, -1)
        n = res["primitive_normals"].numpy()
        cos = -np.einsum("ij,ij->i", n, d)
        n = np.where((cos < 0)[:, None], -n, n)          # oriented against the ray
        cos = np.abs(cos)
        m = np.where(hit, self._mat[np.where(hit, prim, 0)], -1)
        obj = np.where(hit, self._obj[np.where(hit, prim, 0)], -3)
        mm = np.where(hit, m, 0)
        albedo = np.where(hit[:, None], self._albedo[mm], 0.0).astype(np.float32)
        point = np.where(hit[:, None], o + d * np.where(hit, t, 0)[:, None], np.nan).astype(np.float32)
        return RayHits(t=t, point=point, normal=n.astype(np.float32), triangle=tri, object_index=obj,
                       material=m, albedo=albedo, ir_reflectance=np.where(hit, self._ir[mm], 0.0),
                       emissive=hit & self._emissive[mm], cos_incidence=np.where(hit, cos, 0.0))


def white_box(light_power=None, light_colour=(1.0, 1.0, 1.0), ambient_only=False, size=(6.0, 6.0, 6.0)):
    """A uniform white room; with ``ambient_only`` it has no lights (uniform radiance)."""
    lights = [] if ambient_only else [Light(np.array([0.0, 0.0, size[2] - 0.01]), np.array(light_colour),
                                            light_power or 60.0, "panel", 0.6)]
    return StandInRoom(size=size, wall_albedo=(0.8, 0.8, 0.8), lights=lights,
                       spots=[ScanSpot("centre", np.array([0.0, 0.0, size[2] / 2]))])


def furnished_room(light_power=40.0, light_colour=(1.0, 0.95, 0.9), window=True):
    """A 5 x 4 x 2.6 m room with a red and a blue box, two panel lights and a window."""
    objects = [((1.0, 0.5, 0.0), (1.8, 1.3, 0.8), (0.7, 0.1, 0.1)),
               ((-1.8, -1.5, 0.0), (-1.0, -0.9, 1.1), (0.1, 0.2, 0.7)),
               ((0.3, -1.2, 0.7), (0.9, -0.6, 0.75), (0.5, 0.4, 0.2))]        # a thin table top
    lights = [Light(np.array([0.8, 0.0, 2.59]), np.array(light_colour), light_power, "panel", 0.6),
              Light(np.array([-1.2, 0.5, 2.59]), np.array(light_colour), light_power, "panel", 0.6)]
    spots = [ScanSpot("a", np.array([0.0, 0.0, 1.2]), yaw=0.3, tilt_roll=0.004, tilt_pitch=-0.003),
             ScanSpot("b", np.array([-0.5, 0.8, 1.0]), yaw=-1.0)]
    return StandInRoom(size=(5.0, 4.0, 2.6),
                       wall_albedos=[(0.45, 0.35, 0.25), (0.85, 0.85, 0.85), (0.75, 0.72, 0.65),
                                     (0.75, 0.72, 0.65), (0.6, 0.7, 0.6), (0.75, 0.72, 0.65)],
                       objects=objects, lights=lights,
                       window=((0.0, 1.4), 1.2, 1.0) if window else None, spots=spots)
