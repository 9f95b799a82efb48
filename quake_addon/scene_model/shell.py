"""The room shell from its frame polygon: box colliders and an extruded mesh (pure numpy, no bpy).

A room of the scene model is a prism: the frame polygon (``room.frame``, counter-clockwise seen
from above) extruded from ``z_min`` (the floor) to ``z_max`` (the ceiling).  Two things are made
from it here, for whoever writes a scene model (the virtual-room generator, reconstruction):

* :func:`room_box_colliders`: the thesis' oriented boxes for the floor, the ceiling and the walls
  (3.3.7), all *outside* the room, so objects are stopped at its surfaces and nothing of the room's
  inside is solid;
* :func:`extruded_shell_mesh`: a plain triangle mesh of the prism whose faces look into the room,
  with a planar UV parametrisation in metres (for a texture or a baked panorama).

Clockwise polygons are accepted too; the outputs then refer to the polygon's own vertex and edge
order (wall ``i`` runs from vertex ``i`` to vertex ``i + 1``) and still face into the room.
"""
from __future__ import annotations

import math

import numpy as np

from ..geometry import polygon_signed_area, quat_about_z, triangulate_polygon
from .schema import BoxCollider

__all__ = ["room_box_colliders", "extruded_shell_mesh"]


def _frame(polygon) -> tuple[np.ndarray, float]:
    """The ``(n, 2)`` polygon as float64 and its orientation (+1 counter-clockwise, -1 clockwise)."""
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ValueError(f"room polygon must be (n >= 3, 2), got shape {poly.shape}")
    area = polygon_signed_area(poly)
    if area == 0.0:
        raise ValueError("room polygon has zero area")
    return poly, (1.0 if area > 0 else -1.0)


def room_box_colliders(polygon, z_min: float, z_max: float, thickness: float) -> list[BoxCollider]:
    """Floor and ceiling slabs and one slab outside each wall (thesis 3.3.7's OBBs), room frame.

    The floor slab spans ``[z_min - thickness, z_min]`` and the ceiling slab ``[z_max, z_max +
    thickness]`` over the polygon's bounding box grown by ``thickness``; wall ``i`` (vertex ``i`` to
    ``i + 1``) gets a slab ``thickness`` thick just outside it, from ``z_min - thickness`` to ``z_max +
    thickness``, extended by ``thickness`` past each convex corner so the corners are closed.  At a
    reflex corner the extension would reach into the room; the neighbouring wall's slab closes it.
    Returns ``[floor, ceiling, wall 0, wall 1, ...]``.
    """
    poly, orient = _frame(polygon)
    t = float(thickness)
    z0, z1 = float(z_min), float(z_max)
    lo, hi = poly.min(axis=0) - t, poly.max(axis=0) + t
    c = (lo + hi) / 2
    sz = hi - lo
    out = [BoxCollider(center=(c[0], c[1], z0 - t / 2), size=(sz[0], sz[1], t)),
           BoxCollider(center=(c[0], c[1], z1 + t / 2), size=(sz[0], sz[1], t))]
    n = len(poly)
    d = np.roll(poly, -1, axis=0) - poly                          # edge i: vertex i -> i + 1
    turn = orient * (np.roll(d, 1, axis=0)[:, 0] * d[:, 1] - np.roll(d, 1, axis=0)[:, 1] * d[:, 0])
    convex = turn > 0                                             # at vertex i (edges i-1, i)
    for i in range(n):
        a = poly[i]
        L = float(np.linalg.norm(d[i]))
        e = d[i] / L
        out_n = orient * np.array([e[1], -e[0]])
        ext0 = t if convex[i] else 0.0
        ext1 = t if convex[(i + 1) % n] else 0.0
        mid_u = (L + ext1 - ext0) / 2
        centre2 = a + e * mid_u + out_n * (t / 2)
        yaw = math.atan2(e[1], e[0])
        out.append(BoxCollider(center=(centre2[0], centre2[1], (z0 + z1) / 2),
                               size=(L + ext0 + ext1, t, z1 - z0 + 2 * t), rotation=quat_about_z(yaw)))
    return out


def extruded_shell_mesh(polygon, z_min: float, z_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                        np.ndarray]:
    """The room's frame extruded from ``z_min`` to ``z_max`` as a triangle mesh seen from inside.

    Returns ``(vertices (V, 3) float64, faces (F, 3) int64, uv (V, 2) float64, face_part (F,) int64)``:

    * one quad (two triangles, four vertices of its own) per wall, then the floor and the ceiling
      (the polygon's vertices at ``z_min`` and ``z_max``, triangulated by ear clipping); no vertex is
      shared between parts, so every edge of the shell is sharp;
    * every face's normal (right-hand rule on its vertex order) points into the room: walls
      towards the inside, the floor up, the ceiling down;
    * ``uv`` in metres per part: walls ``(arc length along the perimeter from vertex 0, z -
      z_min)``; floor and ceiling ``(x, y)`` minus the polygon's minimum corner;
    * ``face_part``: wall index ``0 .. n-1`` (wall ``i`` runs from vertex ``i`` to ``i + 1``), ``n``
      for the floor, ``n + 1`` for the ceiling.
    """
    poly, orient = _frame(polygon)
    n = len(poly)
    z0, z1 = float(z_min), float(z_max)
    b = np.roll(poly, -1, axis=0)
    length = np.linalg.norm(b - poly, axis=1)
    s0 = np.concatenate([[0.0], np.cumsum(length)[:-1]])          # arc length at each wall's start

    # walls: vertices a0, b0, b1, a1 per edge; (a0, b0, b1) winds outwards for a CCW polygon
    wv = np.stack([np.column_stack([poly, np.full(n, z0)]), np.column_stack([b, np.full(n, z0)]),
                   np.column_stack([b, np.full(n, z1)]), np.column_stack([poly, np.full(n, z1)])], axis=1)
    wuv = np.stack([np.column_stack([s0, np.zeros(n)]), np.column_stack([s0 + length, np.zeros(n)]),
                    np.column_stack([s0 + length, np.full(n, z1 - z0)]),
                    np.column_stack([s0, np.full(n, z1 - z0)])], axis=1)
    quad = np.array([[0, 2, 1], [0, 3, 2]]) if orient > 0 else np.array([[0, 1, 2], [0, 2, 3]])
    wf = (quad[None] + 4 * np.arange(n)[:, None, None]).reshape(-1, 3)

    # floor and ceiling: the CCW triangulation faces up
    if orient > 0:
        tri = triangulate_polygon(poly)
    else:
        tri = (n - 1) - triangulate_polygon(poly[::-1])             # CCW in the reversed order
    flat_uv = poly - poly.min(axis=0)
    nw = 4 * n
    vertices = np.vstack([wv.reshape(-1, 3), np.column_stack([poly, np.full(n, z0)]),
                          np.column_stack([poly, np.full(n, z1)])])
    faces = np.vstack([wf, tri + nw, tri[:, ::-1] + nw + n]).astype(np.int64)
    uv = np.vstack([wuv.reshape(-1, 2), flat_uv, flat_uv])
    face_part = np.concatenate([np.repeat(np.arange(n), 2), np.full(len(tri), n), np.full(len(tri), n + 1)])
    return vertices, faces, uv, face_part.astype(np.int64)
