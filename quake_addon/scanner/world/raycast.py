"""Ray casting against a virtual room: Embree (open3d RaycastingScene) plus float64 refinement.

The sensor models (LRF: thesis 3.2.1, Table 3.2; camera: Table 3.1) see the
virtual room only through :meth:`RayScene.intersect` and the
:class:`RayHits` record built from it.  open3d intersects in float32; the hit
distance is then recomputed in float64 from the hit triangle's plane
(``t = n . (v0 - o) / n . d``), so a horizontal ray to a wall 2 m away comes
back right to ~1e-12 m instead of float32's ~1e-7, and a ray origin like
x = 3.5 + 1e-9 is not rounded away.

Procedural textures (plain, checker, wood, noise) are evaluated at the hit
point: in object space for furniture (so a texture moves with its object)
and in room coordinates for the shell.  Noise comes from a fixed, seeded
64^3 lattice (trilinear, two octaves): cheap enough for camera-sized ray
counts.

Measured on the 2-core development machine (open3d-cpu 0.20, office preset,
3.5 k triangles, 1 M random rays from a scan spot, best of 3, the machine
shared with other jobs): ~15 M rays/s for the bare Embree query, ~5.5 M
rays/s for ``VirtualRoom.cast(..., with_albedo=False)`` and ~2.0-2.5 M rays/s
for the full cast with textures; two to four times less while the cores are
busy (``tests/test_world.py::test_raycast_throughput`` prints the numbers).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Rays per open3d call: bounds the float32 staging buffers (~ 40 B/ray).
CHUNK_RAYS = 1 << 20

OBJECT_SHELL = -1
OBJECT_LIGHT = -2
OBJECT_MISS = -3


@dataclass
class RayHits:
    """What N rays hit (numpy arrays of length N).

    ``t``: distance along the unit direction (m), inf on a miss; ``point``
    (N, 3) hit point (NaN on a miss); ``normal`` (N, 3) geometric face
    normal turned against the ray (0 on a miss); ``triangle`` index into the
    room mesh (-1 miss); ``object_index`` index into ``VirtualRoom.objects``,
    -1 room shell, -2 a light's emitting face, -3 miss; ``material`` index
    into ``VirtualRoom.materials`` (-1 miss); ``albedo`` (N, 3) linear RGB
    0..1 with the texture evaluated (0 on a miss, or when casting without
    albedo); ``ir_reflectance`` at 905 nm; ``emissive`` bool;
    ``cos_incidence`` = |cos| of the angle between ray and normal (0 miss).
    """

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

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0

    def __len__(self) -> int:
        return len(self.t)

    def reshape(self, *shape) -> "RayHits":
        """The same hits with the leading axis reshaped (e.g. to (rows, cols))."""
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.reshape(*shape, *v.shape[1:])
        return RayHits(**out)


class RayScene:
    """An Embree scene over one triangle soup, built once and reused.

    ``vertices`` (V, 3) float64, ``triangles`` (F, 3) int.  Thread safety:
    open3d's cast uses all cores itself; do not share one RayScene between
    Python threads casting at once.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        import open3d as o3d

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.triangles = np.ascontiguousarray(triangles, dtype=np.int64)
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        length = np.linalg.norm(n, axis=1)
        if np.any(length <= 0):
            bad = int(np.flatnonzero(length <= 0)[0])
            raise ValueError(f"triangle {bad} is degenerate (zero area)")
        self.normals = n / length[:, None]     # unit, from the winding (outward for closed parts)
        self.v0 = a
        self.plane_c = np.einsum("ij,ij->i", self.normals, a)   # n . v0 per triangle
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                  o3d.core.Tensor(self.triangles.astype(np.uint32)))
        self._o3d = o3d

    def intersect(self, origins: np.ndarray, directions: np.ndarray,
                  chunk: int = CHUNK_RAYS) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,) float64 inf on miss, triangle (N,) int64 -1 on miss).

        ``directions`` must be unit vectors (``t`` is then a distance).
        """
        t, tri, _, _ = self.intersect_full(origins, directions, chunk)
        return t, tri

    def intersect_full(self, origins: np.ndarray, directions: np.ndarray, chunk: int = CHUNK_RAYS):
        """(t, triangle, face normal (N, 3) as wound, n . d): the cast plus
        what the caller needs to orient normals (misses: t inf, triangle -1,
        normal of triangle 0, n . d of it)."""
        o = np.asarray(origins, dtype=np.float64)
        d = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
        n = len(d)
        single = o.size == 3
        o = o.reshape(-1, 3)
        if not single and len(o) != n:
            raise ValueError(f"{len(o)} origins for {n} directions")
        if n == 0:
            return np.empty(0), np.empty(0, np.int64), np.empty((0, 3)), np.empty(0)
        parts = []
        rays = np.empty((min(chunk, n), 6), dtype=np.float32)
        if single:
            rays[:, :3] = o[0]
            # plane offset relative to the one origin, per triangle: num = n . (v0 - o)
            num_tri = self.plane_c - self.normals @ o[0]
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            r = rays[: e - s]
            if not single:
                r[:, :3] = o[s:e]
            r[:, 3:] = d[s:e]
            ans = self._scene.cast_rays(self._o3d.core.Tensor.from_numpy(r))
            prim = ans["primitive_ids"].numpy()
            tri = prim.astype(np.int64)
            miss = prim == 0xFFFFFFFF
            any_miss = bool(miss.any())
            if any_miss:
                tri[miss] = 0
            nn = np.take(self.normals, tri, axis=0)
            dn = np.einsum("ij,ij->i", nn, d[s:e])
            if single:
                num = np.take(num_tri, tri)
            else:
                num = np.take(self.plane_c, tri) - np.einsum("ij,ij->i", nn, o[s:e])
            t32 = ans["t_hit"].numpy().astype(np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                t_ref = num / dn
            # float64 plane distance (module docstring); keep Embree's answer in
            # numerical corner cases (grazing rays) where the two disagree.
            good = np.abs(t_ref - t32) <= 1e-3 + 1e-4 * np.abs(t32)
            t = np.where(good, t_ref, t32)
            if any_miss:
                t[miss] = np.inf
                tri[miss] = -1
            parts.append((t, tri, nn, dn))
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(4))

    def count(self) -> int:
        return len(self.triangles)


# --------------------------------------------------------------------------
# procedural textures
# --------------------------------------------------------------------------
_LATTICE_N = 64
_L = np.random.default_rng(20240501).random((_LATTICE_N,) * 3).astype(np.float32)
# Padded by one in each axis (periodic copy) so corner i + 1 needs no wrap.
_LATTICE = np.pad(_L, ((0, 1), (0, 1), (0, 1)), mode="wrap").ravel()
_S1 = _LATTICE_N + 1
_S2 = _S1 * _S1


def value_noise(p: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] at (N, 3) points (lattice spacing 1, period 64)."""
    p = np.asarray(p, dtype=np.float32)
    fl = np.floor(p)
    f = p - fl
    u = f * f * (3.0 - 2.0 * f)
    i = fl.astype(np.int32) & (_LATTICE_N - 1)
    b = i[:, 0] * _S2 + i[:, 1] * _S1 + i[:, 2]
    L = _LATTICE
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]

    def lerp(a, c, w):
        return a + (c - a) * w

    x0 = lerp(lerp(L[b], L[b + 1], uz), lerp(L[b + _S1], L[b + _S1 + 1], uz), uy)
    b2 = b + _S2
    x1 = lerp(lerp(L[b2], L[b2 + 1], uz), lerp(L[b2 + _S1], L[b2 + _S1 + 1], uz), uy)
    return lerp(x0, x1, ux)


def fbm(p: np.ndarray, octaves: int = 2) -> np.ndarray:
    """Fractal sum of ``octaves`` noise octaves, in [0, 1]."""
    p = np.asarray(p, dtype=np.float32)
    total = np.zeros(len(p), np.float32)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        total += amp * value_noise(p * (2.0 ** k) + 17.31 * k)
        norm += amp
        amp *= 0.5
    return total / norm


def texture_albedo(texture, rgb, p: np.ndarray) -> np.ndarray:
    """(N, 3) albedo of one material's texture at (N, 3) texture-space points."""
    rgb = np.asarray(rgb, np.float32)
    n = len(p)
    if texture is None or texture.kind == "plain" or n == 0:
        return np.broadcast_to(rgb, (n, 3)).astype(np.float32)
    q = np.asarray(p, np.float32) / np.float32(texture.scale)
    c = np.float32(texture.contrast)
    if texture.kind == "checker":
        # A quarter-cell shift keeps planes at round coordinates (z = 0) off cell borders.
        s = np.floor(q + 0.2531).astype(np.int64).sum(axis=1) & 1
        second = np.asarray(texture.colour2, np.float32) if texture.colour2 is not None else rgb * (1 - c)
        return np.where(s[:, None] == 1, second, rgb).astype(np.float32)
    if texture.kind == "wood":
        # Rings around the local x axis (grain along x), wobbled by noise;
        # planks: a per-plank brightness from the noise lattice.
        wob = value_noise(q * np.float32([0.05, 0.8, 0.8]))
        r = np.sqrt(q[:, 1] ** 2 + q[:, 2] ** 2) + 2.0 * wob
        ring = 0.5 + 0.5 * np.sin(2 * np.pi * r)
        plank = value_noise(np.column_stack([q[:, 0] * 0.0, np.floor(q[:, 1] / 4.0) * 7.0,
                                             np.floor(q[:, 2] / 4.0) * 7.0]))
        shade = 1.0 - c * (0.6 * ring ** 3 + 0.4 * plank)
        return np.clip(rgb[None, :] * shade[:, None], 0.0, 1.0).astype(np.float32)
    if texture.kind == "noise":
        v = fbm(q, 2)
        shade = 1.0 + c * (2.0 * v - 1.0)
        return np.clip(rgb[None, :] * shade[:, None], 0.0, 1.0).astype(np.float32)
    raise ValueError(f"unknown texture kind {texture.kind!r}")
