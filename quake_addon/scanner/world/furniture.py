"""Parametric furniture library of the virtual room world (thesis 3.3.9, Table 3.4 rooms).

Every piece is built in its own **object space**: metres, Z up, origin at the
centre of its footprint on the surface it stands on (z = 0 is its lowest
point), width along x, depth along y, and its **front facing local -y** (the
side a person uses: the open side of a bookshelf, the screen of a monitor,
the seat front of a chair).  A piece is

* ``parts``: closed triangle meshes (boxes, cylinders, frusta), each with a
  :class:`Material` (colour, IR reflectance at 905 nm, density) and the
  volume of *solid* material it stands for (mass = density x volume);
* ``colliders``: convex parts (oriented boxes or convex hulls) in object
  space whose union is the physics shape;
* ``supports``: horizontal rectangles other pieces may stand on (desk top,
  the free part of each bookshelf compartment), with the free height above.

Hollow or solid (how each mass comes about; the numbers in brackets are the
defaults' masses):

* desk [~35 kg with pedestal]: solid 30 mm particle-board top, square steel
  tube legs (effective density 1200 kg/m^3: a 50 mm tube with 1.5 mm wall is
  ~15 % steel), 15 mm modesty panel, drawer pedestal as a hollow 16 mm box;
* chair [~6 kg]: solid beech-like wood (650 kg/m^3) legs, seat, posts, rest;
* office_chair [~13 kg]: solid nylon spokes, casters; steel gas column
  (effective 3000); foam-on-plywood seat and back (250 / 200 kg/m^3 bulk);
* bookshelf [~55-65 kg with books]: 16 mm boards (600), 3 mm hardboard back,
  books as solid boxes of paper (550 kg/m^3 bulk: air between pages, covers);
  the books are part of the same rigid body (the thesis reconstructs a
  bookshelf with its books as one object);
* shelf (open steel rack) [~20 kg]: angle posts and sheet boards with
  effective densities (the profiles are mostly air);
* cabinet, wardrobe [~50 / ~85 kg]: closed boxes drawn as their outside; mass
  from a hollow shell of the panel thickness (16-18 mm board);
* box [~4 kg]: a cardboard box with contents, bulk density 120 kg/m^3;
* box_stack: 2-4 such boxes glued into one object (stack single boxes with
  ``on`` to get separate bodies);
* monitor [~5 kg]: steel base plate, plastic neck, body at bulk 350 kg/m^3,
  a 2 mm dark glass screen face proud of the bezel whose IR reflectance 0.02
  makes the laser drop out (thesis: monitors come back as holes);
* ornament [0.4-0.9 kg]: a hollow ceramic vase (5 mm wall) or a solid resin
  figure, tall and narrow: unstable on purpose;
* bed [~90 kg]: hollow divan base, foam mattress (60 kg/m^3), headboard;
* table [~28 kg]: solid top and legs;
* fridge [~60 kg]: bulk density 90 kg/m^3 (steel skin, foam, compressor).

Pure numpy; randomness (book sizes, box jitter) comes from the generator
passed in, so a piece is a deterministic function of (params, seed).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from ...geometry import quat_about_z, rot_z

# --------------------------------------------------------------------------
# materials
# --------------------------------------------------------------------------
TEXTURE_KINDS = ("plain", "checker", "wood", "noise")


@dataclass(frozen=True)
class Texture:
    """Procedural texture evaluated at a hit point (see raycast.evaluate_albedo).

    ``kind``: plain | checker | wood | noise; ``scale`` (m): checker square,
    wood ring spacing, noise feature size; ``contrast`` 0..1: how far the
    pattern darkens the base colour; ``colour2``: checker's second colour
    (default: the base colour darkened by ``contrast``).
    """

    kind: str = "plain"
    scale: float = 0.1
    contrast: float = 0.3
    colour2: tuple[float, float, float] | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"kind": self.kind, "scale": self.scale, "contrast": self.contrast}
        if self.colour2 is not None:
            out["colour2"] = list(self.colour2)
        return out


@dataclass(frozen=True)
class Material:
    """A surface/solid material.

    ``rgb`` linear colour 0..1 (what the camera sees), ``ir_reflectance``
    diffuse reflectance at the LRF's 905 nm (what the laser sees),
    ``texture`` (None = plain), ``emissive``: the surface emits light (light
    diffusers, sunlit window panes, bright wall patches), ``density``
    kg/m^3 of the solid it makes (or bulk density, see the module notes),
    ``kind``: wood | metal | plastic | fabric | paper | cardboard | ceramic |
    glass | plaster, which picks friction and restitution.
    """

    name: str
    rgb: tuple[float, float, float]
    ir_reflectance: float
    texture: Texture | None = None
    emissive: bool = False
    density: float = 600.0
    kind: str = "wood"


#: (friction, restitution) per material kind: friction against wood/vinyl
#: floors and shelves (wood on wood 0.4-0.5, steel on wood ~0.35, cardboard
#: ~0.5, rubber-footed plastic ~0.5, fabric ~0.6).
CONTACT = {
    "wood": (0.45, 0.25), "metal": (0.35, 0.2), "plastic": (0.5, 0.2), "fabric": (0.6, 0.05),
    "paper": (0.5, 0.1), "cardboard": (0.5, 0.1), "ceramic": (0.5, 0.15), "glass": (0.4, 0.2),
    "plaster": (0.6, 0.1), "casters": (0.15, 0.1),
}

M_WOOD_LIGHT = Material("wood_light", (0.62, 0.45, 0.28), 0.55, Texture("wood", 0.012, 0.25), density=650.0)
M_WOOD_DARK = Material("wood_dark", (0.33, 0.21, 0.12), 0.45, Texture("wood", 0.015, 0.3), density=650.0)
M_LAMINATE = Material("laminate_white", (0.80, 0.80, 0.76), 0.75, density=650.0)
M_BOARD = Material("board_grey", (0.55, 0.55, 0.52), 0.6, density=600.0)
M_HARDBOARD = Material("hardboard", (0.45, 0.36, 0.26), 0.5, density=900.0)
M_STEEL_TUBE = Material("steel_tube", (0.25, 0.25, 0.27), 0.35, density=1200.0, kind="metal")
M_STEEL_GREY = Material("steel_grey", (0.6, 0.62, 0.64), 0.55, density=1200.0, kind="metal")
M_STEEL_COLUMN = Material("steel_column", (0.5, 0.5, 0.52), 0.5, density=3000.0, kind="metal")
M_STEEL_PLATE = Material("steel_plate", (0.12, 0.12, 0.13), 0.1, density=3000.0, kind="metal")
M_NYLON = Material("nylon_black", (0.04, 0.04, 0.045), 0.08, density=1100.0, kind="plastic")
M_PLASTIC_BLACK = Material("plastic_black", (0.05, 0.05, 0.06), 0.1, density=1100.0, kind="plastic")
M_MONITOR_BODY = Material("monitor_body", (0.06, 0.06, 0.07), 0.1, density=350.0, kind="plastic")
M_SCREEN = Material("screen", (0.015, 0.017, 0.02), 0.02, density=2500.0, kind="glass")
M_FOAM_SEAT = Material("seat_fabric", (0.12, 0.14, 0.22), 0.45, Texture("noise", 0.004, 0.2),
                       density=250.0, kind="fabric")
M_FOAM_BACK = replace(M_FOAM_SEAT, name="back_fabric", density=200.0)
M_CARDBOARD = Material("cardboard", (0.55, 0.40, 0.24), 0.6, Texture("noise", 0.05, 0.15),
                       density=120.0, kind="cardboard")
M_CERAMIC = Material("ceramic", (0.75, 0.78, 0.85), 0.7, density=2300.0, kind="ceramic")
M_RESIN = Material("resin", (0.7, 0.55, 0.3), 0.5, density=1200.0, kind="plastic")
M_MATTRESS = Material("mattress", (0.85, 0.85, 0.88), 0.7, Texture("noise", 0.03, 0.1),
                      density=60.0, kind="fabric")
M_FRIDGE = Material("fridge_white", (0.85, 0.86, 0.85), 0.8, density=90.0, kind="metal")
M_HANDLE = Material("handle_metal", (0.7, 0.7, 0.72), 0.5, density=2700.0, kind="metal")
M_PAPER = Material("book", (0.5, 0.2, 0.2), 0.5, density=550.0, kind="paper")

#: Book cover colours (linear RGB) and their IR reflectances: dark covers
#: reflect little at 905 nm, paper-white spines a lot.
BOOK_COLOURS = [
    ((0.45, 0.06, 0.05), 0.45), ((0.05, 0.12, 0.35), 0.3), ((0.08, 0.25, 0.10), 0.35),
    ((0.75, 0.70, 0.55), 0.7), ((0.03, 0.03, 0.03), 0.08), ((0.60, 0.40, 0.05), 0.55),
    ((0.80, 0.80, 0.78), 0.75), ((0.30, 0.05, 0.30), 0.35),
]


# --------------------------------------------------------------------------
# meshes and shapes
# --------------------------------------------------------------------------
_BOX_CORNERS = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float) / 2
# Outward, counter-clockwise seen from outside.
_BOX_FACES = np.array([
    [0, 2, 3], [0, 3, 1],      # bottom (-z)
    [4, 5, 7], [4, 7, 6],      # top (+z)
    [0, 1, 5], [0, 5, 4],      # -y
    [2, 6, 7], [2, 7, 3],      # +y
    [0, 4, 6], [0, 6, 2],      # -x
    [1, 3, 7], [1, 7, 5],      # +x
], dtype=np.int64)


def box_mesh(size, center=(0.0, 0.0, 0.0), yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Closed box (8 vertices, 12 outward triangles) of full edge lengths ``size``."""
    v = _BOX_CORNERS * np.asarray(size, float)
    if yaw:
        v = v @ rot_z(yaw).T
    return v + np.asarray(center, float), _BOX_FACES.copy()


def frustum_mesh(r_bottom: float, r_top: float, height: float, z0: float = 0.0,
                 center_xy=(0.0, 0.0), segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Closed cone frustum (cylinder when the radii match) standing on z0."""
    a = np.arange(segments) * 2 * math.pi / segments
    ring = np.column_stack([np.cos(a), np.sin(a)])
    cx, cy = center_xy
    bottom = np.column_stack([cx + r_bottom * ring[:, 0], cy + r_bottom * ring[:, 1], np.full(segments, z0)])
    top = np.column_stack([cx + r_top * ring[:, 0], cy + r_top * ring[:, 1], np.full(segments, z0 + height)])
    v = np.vstack([bottom, top, [[cx, cy, z0]], [[cx, cy, z0 + height]]])
    cb, ct = 2 * segments, 2 * segments + 1
    f = []
    for i in range(segments):
        j = (i + 1) % segments
        f += [[i, j, segments + j], [i, segments + j, segments + i]]   # side
        f += [[cb, j, i]]                                               # bottom, facing -z
        f += [[ct, segments + i, segments + j]]                         # top, facing +z
    return v, np.asarray(f, dtype=np.int64)


def frustum_volume(r_bottom: float, r_top: float, height: float) -> float:
    return math.pi * height / 3.0 * (r_bottom ** 2 + r_bottom * r_top + r_top ** 2)


def mesh_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Enclosed volume of a closed, outward-oriented triangle mesh (divergence theorem)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6.0)


@dataclass
class Part:
    """One mesh of a piece: object-space ``vertices``/``triangles``, its
    ``material`` and the ``volume`` (m^3) of solid material it stands for."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    material: Material
    volume: float

    @property
    def mass(self) -> float:
        return self.material.density * self.volume


@dataclass
class ColliderShape:
    """A convex collider part in object space: ``kind`` "box" (``center``,
    full ``size``, ``yaw`` about z) or "hull" (``points``)."""

    kind: str
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    points: np.ndarray | None = None

    def corner_points(self) -> np.ndarray:
        """(N, 3) points whose convex hull is the part, object space."""
        if self.kind == "box":
            return box_mesh(self.size, self.center, self.yaw)[0]
        return np.asarray(self.points, float)

    def to_scene(self):
        """The scene-model collider (BoxCollider / ConvexHullCollider)."""
        from ...scene_model import BoxCollider, ConvexHullCollider

        if self.kind == "box":
            return BoxCollider(center=tuple(float(c) for c in self.center),
                               size=tuple(float(s) for s in self.size),
                               rotation=quat_about_z(self.yaw))
        return ConvexHullCollider(points=[tuple(float(c) for c in p) for p in self.points])

    def volume(self) -> float:
        if self.kind == "box":
            return float(np.prod(self.size))
        from scipy.spatial import ConvexHull
        return float(ConvexHull(self.points).volume)


@dataclass
class SupportSurface:
    """A horizontal rectangle [x0, x1] x [y0, y1] at height ``z`` (object
    space) that other pieces may stand on; ``clearance``: free height above
    (inf on top of a piece); ``level``: 0 = lowest."""

    level: int
    z: float
    x0: float
    x1: float
    y0: float
    y1: float
    clearance: float = math.inf


@dataclass
class Piece:
    """A built piece of furniture in object space."""

    type: str
    parts: list[Part]
    colliders: list[ColliderShape]
    supports: list[SupportSurface] = field(default_factory=list)
    friction: float = 0.45
    restitution: float = 0.2

    @property
    def mass(self) -> float:
        return float(sum(p.mass for p in self.parts))

    def collider_points(self) -> np.ndarray:
        return np.vstack([c.corner_points() for c in self.colliders])

    def extent(self) -> np.ndarray:
        p = self.collider_points()
        return p.max(axis=0) - p.min(axis=0)


class PieceParamError(ValueError):
    """A parameter of a piece is unknown or out of range (``param`` names it)."""

    def __init__(self, param: str, message: str):
        self.param = param
        super().__init__(message)


# --------------------------------------------------------------------------
# a small builder used by every piece
# --------------------------------------------------------------------------
class _Builder:
    def __init__(self):
        self.parts: list[Part] = []
        self.colliders: list[ColliderShape] = []
        self.supports: list[SupportSurface] = []

    def box(self, name, size, center, material, *, collide=True, volume=None, yaw=0.0):
        v, f = box_mesh(size, center, yaw)
        vol = float(np.prod(size)) if volume is None else float(volume)
        self.parts.append(Part(name, v, f, material, vol))
        if collide:
            self.colliders.append(ColliderShape("box", tuple(map(float, center)),
                                                tuple(map(float, size)), float(yaw)))

    def frustum(self, name, r0, r1, h, z0, material, *, center_xy=(0.0, 0.0), collide=True,
                volume=None, segments=16):
        v, f = frustum_mesh(r0, r1, h, z0, center_xy, segments)
        # the polygonal prism's own volume: mass matches what is drawn and collides
        vol = mesh_volume(v, f) if volume is None else float(volume)
        self.parts.append(Part(name, v, f, material, vol))
        if collide:
            self.colliders.append(ColliderShape("hull", points=v[: 2 * segments].copy()))

    def piece(self, kind, contact="wood") -> Piece:
        fr, rest = CONTACT[contact]
        return Piece(kind, self.parts, self.colliders, self.supports, fr, rest)


def _hollow_box_volume(w, d, h, t) -> float:
    inner = max(w - 2 * t, 0) * max(d - 2 * t, 0) * max(h - 2 * t, 0)
    return w * d * h - inner


# --------------------------------------------------------------------------
# the pieces: each takes (params dict with defaults filled, main material, rng)
# --------------------------------------------------------------------------
def _desk(p, mat, rng) -> Piece:
    w, d, h, tt, leg = p["width"], p["depth"], p["height"], p["top_thickness"], p["leg"]
    b = _Builder()
    b.box("top", (w, d, tt), (0, 0, h - tt / 2), mat)
    lh = h - tt
    xs = [-w / 2 + leg / 2 + 0.02, w / 2 - leg / 2 - 0.02]
    ys = [-d / 2 + leg / 2 + 0.02, d / 2 - leg / 2 - 0.02]
    ped_w = 0.4
    if p["pedestal"]:
        # Drawer pedestal on the right (+x), hollow 16 mm box; legs on the left only.
        pw, pd, ph = ped_w, d - 0.06, lh
        b.box("pedestal", (pw, pd, ph), (w / 2 - pw / 2 - 0.01, 0, ph / 2), mat,
              volume=_hollow_box_volume(pw, pd, ph, 0.016))
        b.box("handle_0", (0.12, 0.01, 0.015), (w / 2 - pw / 2 - 0.01, -pd / 2 - 0.005, ph * 0.8),
              M_HANDLE, collide=False)
        xs = xs[:1]
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            b.box(f"leg_{i}{j}", (leg, leg, lh), (x, y, lh / 2), M_STEEL_TUBE)
    # Modesty panel at the back: 15 mm, hanging 0.3 m below the top.
    pw = w - 2 * (leg + 0.03) - (ped_w if p["pedestal"] else 0.0)
    px = (-w / 2 + leg + 0.03 + pw / 2)
    b.box("modesty_panel", (pw, 0.015, 0.3), (px, d / 2 - 0.03, lh - 0.15 - 0.005), mat)
    b.supports.append(SupportSurface(0, h, -w / 2, w / 2, -d / 2, d / 2))
    return b.piece("desk")


def _table(p, mat, rng) -> Piece:
    w, d, h, tt, leg = p["width"], p["depth"], p["height"], p["top_thickness"], p["leg"]
    b = _Builder()
    b.box("top", (w, d, tt), (0, 0, h - tt / 2), mat)
    lh = h - tt
    for i, x in enumerate([-w / 2 + leg / 2 + 0.05, w / 2 - leg / 2 - 0.05]):
        for j, y in enumerate([-d / 2 + leg / 2 + 0.05, d / 2 - leg / 2 - 0.05]):
            b.box(f"leg_{i}{j}", (leg, leg, lh), (x, y, lh / 2), mat)
    b.supports.append(SupportSurface(0, h, -w / 2, w / 2, -d / 2, d / 2))
    return b.piece("wood")


def _chair(p, mat, rng) -> Piece:
    sw, sd, sh, bh, leg = p["seat_width"], p["seat_depth"], p["seat_height"], p["back_height"], p["leg"]
    st = 0.03
    b = _Builder()
    lh = sh - st
    for i, x in enumerate([-sw / 2 + leg / 2, sw / 2 - leg / 2]):
        for j, y in enumerate([-sd / 2 + leg / 2, sd / 2 - leg / 2]):
            b.box(f"leg_{i}{j}", (leg, leg, lh), (x, y, lh / 2), mat)
    b.box("seat", (sw, sd, st), (0, 0, sh - st / 2), mat)
    # The back posts continue the back legs (+y) above the seat.
    for i, x in enumerate([-sw / 2 + leg / 2, sw / 2 - leg / 2]):
        b.box(f"post_{i}", (leg, leg, bh), (x, sd / 2 - leg / 2, sh + bh / 2), mat)
    rest_h = min(0.15, bh * 0.5)
    b.box("backrest", (sw - 2 * leg, 0.02, rest_h), (0, sd / 2 - leg / 2, sh + bh - rest_h / 2 - 0.01), mat)
    b.supports.append(SupportSurface(0, sh, -sw / 2, sw / 2, -sd / 2, sd / 2 - leg))
    return b.piece("wood")


def _office_chair(p, mat, rng) -> Piece:
    r, sh = p["base_radius"], p["seat_height"]
    sw, sd = p["seat_width"], p["seat_depth"]
    b = _Builder()
    caster_r, caster_h = 0.025, 0.05
    spoke_z0 = caster_h
    hull_pts = []
    for k in range(5):
        a = k * 2 * math.pi / 5 + math.pi / 2
        c, s = math.cos(a), math.sin(a)
        L = r - caster_r
        b.box(f"spoke_{k}", (L, 0.05, 0.04), (c * L / 2, s * L / 2, spoke_z0 + 0.02), M_NYLON,
              collide=False, yaw=a)
        b.frustum(f"caster_{k}", caster_r, caster_r, caster_h, 0.0, M_NYLON,
                  center_xy=(c * L, s * L), collide=False, segments=8)
        for dz in (0.0, spoke_z0 + 0.04):
            for q in range(3):  # the caster's outline and the spoke tip, both heights
                aa = a + (q - 1) * math.pi / 4
                hull_pts.append([c * L + caster_r * math.cos(aa), s * L + caster_r * math.sin(aa), dz])
    hub_r = 0.05
    b.frustum("hub", hub_r, hub_r, 0.06, spoke_z0 - 0.01, M_NYLON, collide=False, segments=12)
    # One convex hull for the five-star base (the engine cannot take the
    # concave star; the hull is the disc it rolls on).
    b.colliders.append(ColliderShape("hull", points=np.asarray(hull_pts)))
    col_z0 = spoke_z0 + 0.05
    seat_t = 0.08
    col_h = sh - seat_t - col_z0
    b.frustum("column", 0.025, 0.025, col_h, col_z0, M_STEEL_COLUMN, segments=12)
    seat_mat = mat
    b.box("seat", (sw, sd, seat_t), (0, 0, sh - seat_t / 2), seat_mat)
    bh = p["back_height"]
    b.box("back_bar", (0.05, 0.04, 0.22), (0, sd / 2 + 0.01, sh - 0.02), M_STEEL_COLUMN,
          volume=0.05 * 0.04 * 0.22)
    back_mat = replace(seat_mat, name=seat_mat.name + "_back", density=M_FOAM_BACK.density)
    b.box("back", (sw - 0.04, 0.06, bh), (0, sd / 2 + 0.05, sh + 0.08 + bh / 2), back_mat)
    return b.piece("office_chair", contact="casters")


def _book_row(b: _Builder, rng, x0, x1, z, y_front, depth_max, height_max, name) -> float:
    """Stand books from x0 towards x1; return where the row ends."""
    x = x0
    k = 0
    lo, hi = None, None
    while True:
        bw = rng.uniform(0.015, 0.04)
        if x + bw > x1:
            break
        bh = min(height_max - 0.01, rng.uniform(0.17, 0.27))
        bd = min(depth_max, rng.uniform(0.12, 0.18))
        colour, ir = BOOK_COLOURS[int(rng.integers(len(BOOK_COLOURS)))]
        m = replace(M_PAPER, name=f"book_{colour[0]:.2f}_{colour[1]:.2f}_{colour[2]:.2f}",
                    rgb=colour, ir_reflectance=ir)
        c = (x + bw / 2, y_front + bd / 2, z + bh / 2)
        b.box(f"{name}_{k}", (bw, bd, bh), c, m, collide=False)
        lo = np.minimum(lo, [x, y_front, z]) if lo is not None else np.array([x, y_front, z])
        hi = np.maximum(hi, [x + bw, y_front + bd, z + bh]) if hi is not None \
            else np.array([x + bw, y_front + bd, z + bh])
        x += bw + 0.0005  # a hair between books so their boxes never overlap
        k += 1
    if lo is not None:
        # One collider box per row of books: the books move with the shelf.
        b.colliders.append(ColliderShape("box", tuple((lo + hi) / 2), tuple(hi - lo)))
        return float(hi[0])
    return x0


def _bookshelf(p, mat, rng) -> Piece:
    w, d, h, n, t = p["width"], p["depth"], p["height"], int(p["levels"]), p["thickness"]
    fill = p["book_fill"]
    if isinstance(fill, (int, float)):
        fill = [float(fill)] * n
    if len(fill) != n:
        raise PieceParamError("book_fill", f"needs {n} fractions (one per level), got {len(fill)}")
    b = _Builder()
    back_t = 0.003
    for i, x in enumerate([-w / 2 + t / 2, w / 2 - t / 2]):
        b.box(f"side_{i}", (t, d, h), (x, 0, h / 2), mat)
    iw = w - 2 * t
    clear = (h - (n + 1) * t) / n
    if clear < 0.12:
        raise PieceParamError("levels", f"{n} levels leave only {clear:.3f} m per compartment")
    for k in range(n + 1):
        z = k * (clear + t)
        b.box(f"board_{k}", (iw, d - back_t, t), (0, -back_t / 2, z + t / 2), mat)
    b.box("back", (w, back_t, h), (0, d / 2 - back_t / 2, h / 2), M_HARDBOARD, collide=False)
    b.colliders.append(ColliderShape("box", (0, d / 2 - back_t / 2, h / 2), (w, back_t, h)))
    y_front = -d / 2 + 0.015
    for k in range(n):
        z = k * (clear + t) + t
        x0 = -iw / 2 + 0.002
        x_end = x0
        f = float(fill[k])
        if not 0.0 <= f <= 1.0:
            raise PieceParamError("book_fill", f"fractions must be in 0..1, got {f}")
        if f > 0 and p["books"]:
            x_end = _book_row(b, rng, x0, x0 + f * (iw - 0.004), z, y_front,
                              d - back_t - 0.02, clear, f"book_l{k}")
        free_x0 = x_end + 0.01 if x_end > x0 else -iw / 2
        if iw / 2 - free_x0 > 0.05:
            b.supports.append(SupportSurface(k, z, free_x0, iw / 2, -d / 2, d / 2 - back_t, clear))
    b.supports.append(SupportSurface(n, h, -w / 2, w / 2, -d / 2, d / 2))
    return b.piece("wood")


def _shelf(p, mat, rng) -> Piece:
    """Open steel rack: four angle posts and sheet-steel boards."""
    w, d, h, n = p["width"], p["depth"], p["height"], int(p["levels"])
    post = 0.03
    board_t = 0.02
    b = _Builder()
    for i, x in enumerate([-w / 2 + post / 2, w / 2 - post / 2]):
        for j, y in enumerate([-d / 2 + post / 2, d / 2 - post / 2]):
            # angle profile 30x30x2 mm: ~13 % of its box is steel -> 1000 kg/m^3
            b.box(f"post_{i}{j}", (post, post, h), (x, y, h / 2), replace(mat, density=1000.0))
    zs = np.linspace(0.1, h - board_t, n)
    iw = w - 2 * post
    for k, z in enumerate(zs):
        # a 0.6 mm sheet folded to 20 mm: ~5 % steel -> 400 kg/m^3
        b.box(f"board_{k}", (iw, d, board_t), (0, 0, z + board_t / 2), replace(mat, density=400.0))
        clearance = (zs[k + 1] - z - board_t) if k + 1 < n else math.inf
        b.supports.append(SupportSurface(k, float(z + board_t), -iw / 2, iw / 2, -d / 2, d / 2, clearance))
    return b.piece("shelf", "metal")


def _closed_box(kind, p, mat, rng, handles: int, contact="wood") -> Piece:
    w, d, h = p["width"], p["depth"], p["height"]
    t = p.get("thickness", 0.0)
    b = _Builder()
    vol = _hollow_box_volume(w, d, h, t) if t > 0 else None
    b.box("body", (w, d, h), (0, 0, h / 2), mat, volume=vol)
    for k in range(handles):
        x = (k - (handles - 1) / 2) * 0.08 if handles > 1 else w * 0.35
        b.box(f"handle_{k}", (0.015, 0.02, 0.25), (x, -d / 2 - 0.01, h * 0.55), M_HANDLE, collide=False)
    b.supports.append(SupportSurface(0, h, -w / 2, w / 2, -d / 2, d / 2))
    return b.piece(kind, contact)


def _cabinet(p, mat, rng) -> Piece:
    return _closed_box("cabinet", p, mat, rng, handles=2)


def _wardrobe(p, mat, rng) -> Piece:
    return _closed_box("wardrobe", p, mat, rng, handles=2)


def _fridge(p, mat, rng) -> Piece:
    w, d, h = p["width"], p["depth"], p["height"]
    b = _Builder()
    b.box("body", (w, d, h), (0, 0, h / 2), mat)
    # Freezer/fridge door gap as a dark strip proud of the front, and a handle.
    b.box("door_gap", (w * 0.98, 0.002, 0.008), (0, -d / 2 - 0.001, h * 0.62), M_PLASTIC_BLACK,
          collide=False, volume=0.0)
    b.box("handle", (0.02, 0.03, 0.5), (w * 0.4, -d / 2 - 0.015, h * 0.35), M_HANDLE, collide=False)
    b.supports.append(SupportSurface(0, h, -w / 2, w / 2, -d / 2, d / 2))
    return b.piece("fridge", "metal")


def _box(p, mat, rng) -> Piece:
    w, d, h = p["width"], p["depth"], p["height"]
    b = _Builder()
    b.box("box", (w, d, h), (0, 0, h / 2), mat)
    # Packing tape across the top (no mass, no collider).
    tape = replace(mat, name=mat.name + "_tape", rgb=(0.7, 0.6, 0.4), ir_reflectance=0.7, texture=None)
    # (a box stacked on top sits on the box itself: the 0.5 mm tape is visual only)
    b.box("tape", (min(0.05, w / 4), d + 0.002, 0.0005), (0, 0, h + 0.00025), tape, collide=False, volume=0.0)
    b.supports.append(SupportSurface(0, h, -w / 2, w / 2, -d / 2, d / 2))
    return b.piece("cardboard", "cardboard")


def _box_stack(p, mat, rng) -> Piece:
    w, d, h, n, jit = p["width"], p["depth"], p["height"], int(p["count"]), p["jitter"]
    b = _Builder()
    z = 0.0
    for k in range(n):
        dx, dy = (rng.uniform(-jit, jit, 2) if k else (0.0, 0.0))
        yaw = math.radians(rng.uniform(-4, 4)) if k else 0.0
        bw, bd = w * (1 - 0.08 * k), d * (1 - 0.08 * k)
        b.box(f"box_{k}", (bw, bd, h), (dx, dy, z + h / 2), mat, yaw=yaw)
        z += h
    b.supports.append(SupportSurface(0, z, -w * 0.3, w * 0.3, -d * 0.3, d * 0.3))
    return b.piece("box_stack", "cardboard")


def _monitor(p, mat, rng) -> Piece:
    w, ph, dep, sh = p["width"], p["height"], p["depth"], p["stand_height"]
    b = _Builder()
    base = (0.22, 0.18, 0.012)
    b.box("base", base, (0, 0, base[2] / 2), M_STEEL_PLATE)
    body_y = 0.04
    neck_top = sh + ph * 0.5
    b.box("neck", (0.05, 0.025, neck_top - base[2]), (0, body_y + dep / 2 + 0.0125, base[2] + (neck_top - base[2]) / 2),
          M_PLASTIC_BLACK, volume=0.05 * 0.025 * (neck_top - base[2]) * 0.5)
    b.box("body", (w, dep, ph), (0, body_y, sh + ph / 2), mat)
    bezel = p["bezel"]
    # The dark glass face, 2 mm proud of the bezel so it is what the beam meets.
    b.box("screen", (w - 2 * bezel, 0.002, ph - 2 * bezel), (0, body_y - dep / 2 - 0.001, sh + ph / 2),
          M_SCREEN, collide=False)
    b.colliders[-1:] = [ColliderShape("box", (0, body_y - 0.001, sh + ph / 2), (w, dep + 0.002, ph))]
    return b.piece("monitor", "plastic")


def _ornament(p, mat, rng) -> Piece:
    r, h = p["radius"], p["height"]
    b = _Builder()
    if p["shape"] == "vase":
        rt = r * p["top_ratio"]
        wall = p["wall"]
        v_out = frustum_volume(r, rt, h)
        v_in = frustum_volume(max(r - wall, 0), max(rt - wall, 0), max(h - wall, 0))
        b.frustum("vase", r, rt, h, 0.0, mat, volume=v_out - v_in)
    elif p["shape"] == "figure":
        b.frustum("figure", r, r * p["top_ratio"], h, 0.0, mat)
    else:
        raise PieceParamError("shape", f"must be 'vase' or 'figure', got {p['shape']!r}")
    return b.piece("ornament", "ceramic")


def _bed(p, mat, rng) -> Piece:
    w, L, h, mt, hb = p["width"], p["length"], p["height"], p["mattress"], p["headboard_height"]
    b = _Builder()
    base_h = h - mt
    hb_t = 0.025
    bl = L - hb_t   # the headboard closes the +y end; base and mattress end at it
    yc = -hb_t / 2
    b.box("base", (w, bl, base_h), (0, yc, base_h / 2), mat, volume=_hollow_box_volume(w, bl, base_h, 0.015))
    b.box("mattress", (w - 0.02, bl - 0.02, mt), (0, yc, base_h + mt / 2), M_MATTRESS)
    b.box("headboard", (w, hb_t, hb), (0, L / 2 - hb_t / 2, hb / 2), mat)
    b.supports.append(SupportSurface(0, h, -w / 2, w / 2, -L / 2, L / 2 - 0.05))
    return b.piece("fabric", "fabric")


@dataclass(frozen=True)
class PieceType:
    """A library entry: builder, default parameters, default main material,
    human-readable name and category."""

    name: str
    build: Callable[[dict, Material, np.random.Generator], Piece]
    defaults: dict
    material: Material
    label: str


LIBRARY: dict[str, PieceType] = {t.name: t for t in [
    PieceType("desk", _desk, {"width": 1.2, "depth": 0.6, "height": 0.72, "top_thickness": 0.03,
                              "leg": 0.05, "pedestal": True}, M_LAMINATE, "Desk"),
    PieceType("table", _table, {"width": 1.4, "depth": 0.8, "height": 0.72, "top_thickness": 0.03,
                                "leg": 0.06}, M_WOOD_LIGHT, "Table"),
    PieceType("chair", _chair, {"seat_width": 0.42, "seat_depth": 0.42, "seat_height": 0.45,
                                "back_height": 0.4, "leg": 0.03}, M_WOOD_DARK, "Chair"),
    PieceType("office_chair", _office_chair, {"base_radius": 0.33, "seat_height": 0.47,
                                              "seat_width": 0.48, "seat_depth": 0.46,
                                              "back_height": 0.5}, M_FOAM_SEAT, "Office chair"),
    PieceType("bookshelf", _bookshelf, {"width": 0.9, "depth": 0.3, "height": 1.8, "levels": 5,
                                        "thickness": 0.016, "books": True,
                                        "book_fill": [0.6, 0.55, 0.45, 0.3, 0.0]}, M_WOOD_LIGHT,
              "Bookshelf"),
    PieceType("shelf", _shelf, {"width": 0.9, "depth": 0.4, "height": 1.8, "levels": 4},
              M_STEEL_GREY, "Steel shelf"),
    PieceType("cabinet", _cabinet, {"width": 0.8, "depth": 0.45, "height": 1.8, "thickness": 0.016},
              M_BOARD, "Cabinet"),
    PieceType("wardrobe", _wardrobe, {"width": 1.0, "depth": 0.6, "height": 2.0, "thickness": 0.018},
              M_WOOD_DARK, "Wardrobe"),
    PieceType("fridge", _fridge, {"width": 0.6, "depth": 0.65, "height": 1.7}, M_FRIDGE, "Fridge"),
    PieceType("box", _box, {"width": 0.4, "depth": 0.3, "height": 0.3}, M_CARDBOARD, "Box"),
    PieceType("box_stack", _box_stack, {"width": 0.45, "depth": 0.35, "height": 0.3, "count": 3,
                                        "jitter": 0.03}, M_CARDBOARD, "Box stack"),
    PieceType("monitor", _monitor, {"width": 0.55, "height": 0.33, "depth": 0.05, "stand_height": 0.1,
                                    "bezel": 0.015}, M_MONITOR_BODY, "Monitor"),
    PieceType("ornament", _ornament, {"shape": "vase", "radius": 0.045, "height": 0.25,
                                      "top_ratio": 0.65, "wall": 0.005}, M_CERAMIC, "Ornament"),
    PieceType("bed", _bed, {"width": 1.0, "length": 2.0, "height": 0.5, "mattress": 0.2,
                            "headboard_height": 0.9}, M_WOOD_LIGHT, "Bed"),
]}

#: Parameters that are not lengths/counts (checked by type instead of > 0).
_FLAG_PARAMS = {"pedestal", "books"}
_CHOICE_PARAMS = {"shape": ("vase", "figure")}
_LIST_PARAMS = {"book_fill"}
_COUNT_PARAMS = {"levels": (1, 12), "count": (1, 6)}
_ZERO_OK = {"jitter", "bezel", "wall", "stand_height"}
_FRACTION_PARAMS = {"top_ratio"}


def piece_types() -> list[str]:
    return sorted(LIBRARY)


def check_params(kind: str, params: dict | None) -> dict:
    """Defaults filled in and every value checked; PieceParamError names the bad one."""
    if kind not in LIBRARY:
        raise KeyError(kind)
    lib = LIBRARY[kind]
    out = dict(lib.defaults)
    for key, value in (params or {}).items():
        if key not in lib.defaults:
            raise PieceParamError(key, f"unknown parameter for {kind!r}; known: {', '.join(sorted(lib.defaults))}")
        if key in _FLAG_PARAMS:
            if not isinstance(value, bool):
                raise PieceParamError(key, f"must be true or false, got {value!r}")
        elif key in _CHOICE_PARAMS:
            if value not in _CHOICE_PARAMS[key]:
                raise PieceParamError(key, f"must be one of {', '.join(_CHOICE_PARAMS[key])}, got {value!r}")
        elif key in _LIST_PARAMS:
            vals = value if isinstance(value, list) else [value]
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1 for v in vals):
                raise PieceParamError(key, f"must be a fraction 0..1 or a list of them, got {value!r}")
        elif key in _COUNT_PARAMS:
            lo, hi = _COUNT_PARAMS[key]
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
                raise PieceParamError(key, f"must be an integer {lo}..{hi}, got {value!r}")
        else:
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise PieceParamError(key, f"must be a number, got {value!r}")
            if key in _FRACTION_PARAMS and not 0 < value <= 1:
                raise PieceParamError(key, f"must be in (0, 1], got {value}")
            if key in _ZERO_OK and not 0 <= value <= 5:
                raise PieceParamError(key, f"must be a length 0..5 m, got {value}")
            if key not in _ZERO_OK and not 0 < value <= 10:
                raise PieceParamError(key, f"must be a length in (0, 10] m, got {value}")
        out[key] = value
    return out


def build_piece(kind: str, params: dict | None = None, material: Material | None = None,
                rng: np.random.Generator | None = None) -> Piece:
    """Build a library piece in object space.

    ``material``: the piece's main material (defaults to the library's, e.g.
    white laminate for desks); secondary parts (legs, screen, books, handles)
    keep their own.  Raises KeyError for an unknown type and PieceParamError
    for a bad parameter.
    """
    p = check_params(kind, params)
    lib = LIBRARY[kind]
    rng = rng if rng is not None else np.random.default_rng(0)
    piece = lib.build(p, material or lib.material, rng)
    piece.type = kind
    return piece
