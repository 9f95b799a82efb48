"""Room specification (``quake-room-spec`` version 1): what a virtual room contains.

A JSON (or TOML) document describing a room for the virtual world that
stands in for the thesis' real rooms (3.3.9, Table 3.4): the footprint
polygon and height, wall/floor/ceiling materials (colour, IR reflectance at
the LRF's 905 nm, procedural texture), windows and recesses in the walls,
ceiling lights (long fluorescent panels, circular lamps), bright wall patches
(the re3 dining room's false lights), furniture from the parametric library
(:mod:`.furniture`) with poses, the scan spots and the scanner's height and
base tilt, and a seed.  The format is documented field by field in
``docs/room_spec.md``.

:func:`load_room_spec` validates everything and raises :class:`RoomSpecError`
naming the file and the field (``furniture[3].params.width``); with
``check_layout`` (default) it also builds the furniture and checks the layout:
pieces inside the footprint, not interpenetrating, standing on what they say
they stand on, spots in free space.  :meth:`RoomSpec.to_dict` gives the
canonical document back and :func:`save_room_spec` writes it atomically.
"""
from __future__ import annotations

import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ... import json_fields
from ...json_fields import json_type as _type
from ...atomic import write_json_atomic
from ...errors import QuakeError
from ...geometry import distance_to_edges, points_in_polygon, polygon_signed_area
from ...scene_model import ID_PATTERN, polygon_self_intersections
from .furniture import LIBRARY, TEXTURE_KINDS, PieceParamError, Texture, check_params

FORMAT = "quake-room-spec"
VERSION = 1

LIGHT_TYPES = ("panel", "circular")


class RoomSpecError(QuakeError):
    """A room specification is invalid (the message names the file and field)."""


# --------------------------------------------------------------------------
# the dataclasses
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class SurfaceSpec:
    """Colour (linear RGB 0..1), IR reflectance (0..1, at 905 nm), texture."""

    colour: tuple[float, float, float]
    ir_reflectance: float
    texture: Texture | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"colour": list(self.colour), "ir_reflectance": self.ir_reflectance}
        if self.texture is not None:
            out["texture"] = self.texture.to_dict()
        return out


DEFAULT_WALLS = SurfaceSpec((0.78, 0.77, 0.74), 0.8, Texture("noise", 0.02, 0.06))
DEFAULT_FLOOR = SurfaceSpec((0.42, 0.30, 0.19), 0.5, Texture("wood", 0.04, 0.3))
DEFAULT_CEILING = SurfaceSpec((0.85, 0.85, 0.84), 0.85, Texture("noise", 0.03, 0.04))
DEFAULT_PANE = SurfaceSpec((0.95, 0.93, 0.88), 0.05)   # sunlit curtain / sky behind glass


@dataclass
class OpeningSpec:
    """A window or recess in wall ``wall`` (wall i runs from footprint vertex
    i to i+1): ``offset`` along the wall from vertex i, ``width``, ``height``,
    ``sill`` (bottom above the floor), ``depth`` (how far the wall is set
    back).  A window's back is a glass ``pane`` (emissive when ``pane_emissive``:
    a bright, sunlit pane; low IR reflectance: the laser mostly drops out on
    glass); a recess's back is plain wall."""

    kind: str
    wall: int
    offset: float
    width: float
    height: float
    sill: float
    depth: float
    pane: SurfaceSpec | None = None
    pane_emissive: bool = True

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"wall": self.wall, "offset": self.offset, "width": self.width,
                               "height": self.height, "sill": self.sill, "depth": self.depth}
        if self.kind == "window":
            out["pane"] = (self.pane or DEFAULT_PANE).to_dict()
            out["pane_emissive"] = self.pane_emissive
        return out


@dataclass
class LightSpec:
    """A ceiling light: ``type`` panel (``width`` x ``length``, ``length``
    along its yaw) or circular (``radius``); centre (``x``, ``y``), housing
    ``thickness`` below the ceiling, emitting ``colour`` and ``power`` (W)."""

    id: str
    type: str
    x: float
    y: float
    width: float = 0.0
    length: float = 0.0
    radius: float = 0.0
    yaw_deg: float = 0.0
    colour: tuple[float, float, float] = (1.0, 0.97, 0.92)
    power: float = 40.0
    thickness: float = 0.05

    def half_extents(self) -> tuple[float, float]:
        return (self.length / 2, self.width / 2) if self.type == "panel" else (self.radius, self.radius)

    def outline(self) -> np.ndarray:
        """Corner points (panel) or a 16-gon (circular) of the light's footprint."""
        if self.type == "panel":
            hx, hy = self.length / 2, self.width / 2
            local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        else:
            a = np.arange(16) * 2 * math.pi / 16
            local = self.radius * np.column_stack([np.cos(a), np.sin(a)])
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return local @ np.array([[c, s], [-s, c]]) + [self.x, self.y]

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"id": self.id, "type": self.type, "x": self.x, "y": self.y}
        if self.type == "panel":
            out.update(width=self.width, length=self.length, yaw_deg=self.yaw_deg)
        else:
            out["radius"] = self.radius
        out.update(colour=list(self.colour), power=self.power, thickness=self.thickness)
        return out


@dataclass
class PatchSpec:
    """A bright rectangle on a wall (same placement fields as an opening):
    sunlight or reflections that look like lights to the camera (thesis
    3.3.9, re3).  ``emissive`` patches render as light sources."""

    wall: int
    offset: float
    width: float
    height: float
    sill: float
    colour: tuple[float, float, float] = (1.0, 0.98, 0.92)
    ir_reflectance: float = 0.8
    emissive: bool = True

    def to_dict(self) -> dict:
        return {"wall": self.wall, "offset": self.offset, "width": self.width, "height": self.height,
                "sill": self.sill, "colour": list(self.colour), "ir_reflectance": self.ir_reflectance,
                "emissive": self.emissive}


@dataclass
class FurnitureSpec:
    """One piece: library ``type``, ``id``, origin (``x``, ``y``) in the room
    frame (the piece's footprint centre), ``yaw_deg`` (0: its front faces
    -y), ``on`` (id of an earlier piece it stands on; None: the floor) and
    that piece's support ``level`` (None: the top), type ``params``, and
    overrides of its main material and contact properties."""

    type: str
    id: str
    x: float
    y: float
    yaw_deg: float = 0.0
    on: str | None = None
    level: int | None = None
    params: dict = field(default_factory=dict)
    colour: tuple[float, float, float] | None = None
    ir_reflectance: float | None = None
    density: float | None = None
    texture: Texture | None = None
    friction: float | None = None
    restitution: float | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"type": self.type, "id": self.id, "x": self.x, "y": self.y,
                               "yaw_deg": self.yaw_deg}
        for key in ("on", "level"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.params:
            out["params"] = json.loads(json.dumps(self.params))
        if self.colour is not None:
            out["colour"] = list(self.colour)
        for key in ("ir_reflectance", "density", "friction", "restitution"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.texture is not None:
            out["texture"] = self.texture.to_dict()
        return out


@dataclass
class SpotSpec:
    """A scan spot: (``x``, ``y``) on the floor plan, ``name``; ``yaw_deg``
    and ``tilt_deg`` [roll, pitch] (None: from the scanner defaults/seed)."""

    name: str
    x: float
    y: float
    yaw_deg: float | None = None
    tilt_deg: tuple[float, float] | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"name": self.name, "x": self.x, "y": self.y}
        if self.yaw_deg is not None:
            out["yaw_deg"] = self.yaw_deg
        if self.tilt_deg is not None:
            out["tilt_deg"] = list(self.tilt_deg)
        return out


@dataclass
class ScannerSpec:
    """Scanner placement defaults: LRF centre ``height`` (m above the floor;
    1.0 = on a desk or tripod), base ``tilt_deg`` (None: a random tilt of
    0.2-0.5 degrees in a random direction per spot; a number: that magnitude
    in a random direction; [roll, pitch]: exactly that), base ``yaw_deg``
    (None: random per spot, as an operator sets it down)."""

    height: float = 1.0
    tilt_deg: float | tuple[float, float] | None = None
    yaw_deg: float | None = None

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"height": self.height}
        if self.tilt_deg is not None:
            out["tilt_deg"] = list(self.tilt_deg) if isinstance(self.tilt_deg, tuple) else self.tilt_deg
        if self.yaw_deg is not None:
            out["yaw_deg"] = self.yaw_deg
        return out


@dataclass
class RoomSpec:
    """A validated room specification (see docs/room_spec.md)."""

    name: str
    footprint: dict
    vertices: tuple[tuple[float, float], ...]
    height: float
    walls: SurfaceSpec = DEFAULT_WALLS
    floor: SurfaceSpec = DEFAULT_FLOOR
    ceiling: SurfaceSpec = DEFAULT_CEILING
    windows: list[OpeningSpec] = field(default_factory=list)
    recesses: list[OpeningSpec] = field(default_factory=list)
    lights: list[LightSpec] = field(default_factory=list)
    wall_patches: list[PatchSpec] = field(default_factory=list)
    furniture: list[FurnitureSpec] = field(default_factory=list)
    spots: list[SpotSpec] | str = field(default_factory=list)
    auto_spot_count: int | None = None
    scanner: ScannerSpec = field(default_factory=ScannerSpec)
    seed: int = 0
    description: str = ""
    source: str | None = field(default=None, compare=False)

    @property
    def polygon(self) -> np.ndarray:
        return np.asarray(self.vertices, dtype=np.float64)

    def wall_count(self) -> int:
        return len(self.vertices)

    def wall_segment(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        p = self.polygon
        return p[i], p[(i + 1) % len(p)]

    def wall_length(self, i: int) -> float:
        a, b = self.wall_segment(i)
        return float(np.linalg.norm(b - a))

    def floor_area(self) -> float:
        return polygon_signed_area(self.vertices)

    def furniture_by_id(self, ident: str) -> FurnitureSpec:
        for f in self.furniture:
            if f.id == ident:
                return f
        raise KeyError(ident)

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": self.name}
        if self.description:
            out["description"] = self.description
        out.update(seed=self.seed, footprint=json.loads(json.dumps(self.footprint)), height=self.height,
                   materials={"walls": self.walls.to_dict(), "floor": self.floor.to_dict(),
                              "ceiling": self.ceiling.to_dict()},
                   windows=[w.to_dict() for w in self.windows],
                   recesses=[r.to_dict() for r in self.recesses],
                   lights=[x.to_dict() for x in self.lights],
                   wall_patches=[p.to_dict() for p in self.wall_patches],
                   furniture=[f.to_dict() for f in self.furniture],
                   scanner=self.scanner.to_dict())
        if isinstance(self.spots, str):
            out["spots"] = "auto" if self.auto_spot_count is None else {"auto": self.auto_spot_count}
        else:
            out["spots"] = [s.to_dict() for s in self.spots]
        return out


# --------------------------------------------------------------------------
# parsing with field paths
# --------------------------------------------------------------------------
class _Parser:
    def __init__(self, source):
        self.source = source

    def err(self, fld: str, msg: str) -> RoomSpecError:
        return RoomSpecError(msg, path=self.source, field=fld or None)

    def obj(self, v, fld: str, known: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
        if not isinstance(v, dict):
            raise self.err(fld, f"must be an object, got {_type(v)}")
        for k in v:
            if k not in known:
                raise self.err(_j(fld, k), f"unknown field; known here: {', '.join(known)}")
        for k in required:
            if k not in v or v[k] is None:
                raise self.err(_j(fld, k), "missing required field")
        return v

    def num(self, v, fld: str, *, gt=None, ge=None, le=None, lt=None, unit="") -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(fld, f"must be a number, got {_type(v)}")
        x = float(v)
        if not math.isfinite(x):
            raise self.err(fld, f"must be finite, got {x}")
        u = f" {unit}" if unit else ""
        for ok, what, lim in ((gt is None or x > gt, ">", gt), (ge is None or x >= ge, ">=", ge),
                              (le is None or x <= le, "<=", le), (lt is None or x < lt, "<", lt)):
            if not ok:
                raise self.err(fld, f"must be {what} {lim:g}{u}, got {x:g}")
        return x

    def integer(self, v, fld: str, lo=None, hi=None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(fld, f"must be an integer, got {_type(v)}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
            raise self.err(fld, f"must be {rng}, got {v}")
        return int(v)

    def vec(self, v, fld: str, n: int, what="") -> tuple[float, ...]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            got = f"{len(v)} values" if isinstance(v, (list, tuple)) else _type(v)
            raise self.err(fld, f"must be an array of {n} numbers {what}, got {got}".replace("  ", " "))
        return tuple(self.num(x, f"{fld}[{k}]") for k, x in enumerate(v))

    def colour(self, v, fld: str) -> tuple[float, float, float]:
        c = self.vec(v, fld, 3, "[r, g, b]")
        if not all(0.0 <= x <= 1.0 for x in c):
            raise self.err(fld, f"colour components must be in 0..1 (linear RGB), got {list(c)}")
        return c  # type: ignore[return-value]

    def fraction(self, v, fld: str) -> float:
        return self.num(v, fld, ge=0.0, le=1.0)

    def boolean(self, v, fld: str) -> bool:
        if not isinstance(v, bool):
            raise self.err(fld, f"must be true or false, got {_type(v)}")
        return v

    def string(self, v, fld: str) -> str:
        if not isinstance(v, str) or not v.strip():
            raise self.err(fld, f"must be a non-empty string, got {_type(v)}")
        return v

    def ident(self, v, fld: str) -> str:
        s = self.string(v, fld)
        if not ID_PATTERN.fullmatch(s):
            raise self.err(fld, f"id {s!r} may only contain letters, digits, '_' and '-'")
        return s

    def array(self, v, fld: str) -> list:
        if not isinstance(v, (list, tuple)):
            raise self.err(fld, f"must be an array, got {_type(v)}")
        return list(v)

    # -- composite parts ----------------------------------------------------
    def texture(self, v, fld: str) -> Texture | None:
        if v is None:
            return None
        if isinstance(v, str):
            v = {"kind": v}
        d = self.obj(v, fld, ("kind", "scale", "contrast", "colour2"), ("kind",))
        kind = d["kind"]
        if kind not in TEXTURE_KINDS:
            raise self.err(_j(fld, "kind"), f"unknown texture {kind!r}; use one of {', '.join(TEXTURE_KINDS)}")
        if kind == "plain":
            return None
        return Texture(kind, self.num(d.get("scale", 0.1), _j(fld, "scale"), gt=0.0, le=10.0, unit="m"),
                       self.fraction(d.get("contrast", 0.3), _j(fld, "contrast")),
                       None if d.get("colour2") is None else self.colour(d["colour2"], _j(fld, "colour2")))

    def surface(self, v, fld: str, default: SurfaceSpec) -> SurfaceSpec:
        if v is None:
            return default
        d = self.obj(v, fld, ("colour", "ir_reflectance", "texture"))
        return SurfaceSpec(self.colour(d["colour"], _j(fld, "colour")) if "colour" in d else default.colour,
                           self.fraction(d["ir_reflectance"], _j(fld, "ir_reflectance"))
                           if "ir_reflectance" in d else default.ir_reflectance,
                           self.texture(d["texture"], _j(fld, "texture")) if "texture" in d else default.texture)


def _j(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# -- footprint ------------------------------------------------------------
def _footprint(P: _Parser, v, fld="footprint") -> tuple[dict, tuple[tuple[float, float], ...]]:
    d = P.obj(v, fld, ("rectangle", "l_shape", "vertices", "chamfer"))
    shapes = [k for k in ("rectangle", "l_shape", "vertices") if k in d]
    if len(shapes) != 1:
        raise P.err(fld, "give exactly one of 'rectangle' [w, d], 'l_shape' {size, notch, corner} "
                         f"or 'vertices' [[x, y], ...]; got {shapes or 'none'}")
    kind = shapes[0]
    if kind == "rectangle":
        w, dd = P.vec(d["rectangle"], _j(fld, "rectangle"), 2, "[width, depth]")
        for k, x in enumerate((w, dd)):
            if x <= 0:
                raise P.err(f"{fld}.rectangle[{k}]", f"must be > 0 m, got {x:g}")
        pts = [(0.0, 0.0), (w, 0.0), (w, dd), (0.0, dd)]
    elif kind == "l_shape":
        f2 = _j(fld, "l_shape")
        ld = P.obj(d["l_shape"], f2, ("size", "notch", "corner"), ("size", "notch"))
        W, D = P.vec(ld["size"], _j(f2, "size"), 2, "[width, depth]")
        nw, nd = P.vec(ld["notch"], _j(f2, "notch"), 2, "[width, depth]")
        if not (W > 0 and D > 0):
            raise P.err(_j(f2, "size"), f"must be positive, got {[W, D]}")
        if not (0 < nw < W and 0 < nd < D):
            raise P.err(_j(f2, "notch"), f"must be inside the size {[W, D]} and positive, got {[nw, nd]}")
        corner = ld.get("corner", "ne")
        if corner not in ("ne", "nw", "se", "sw"):
            raise P.err(_j(f2, "corner"), f"must be ne, nw, se or sw, got {corner!r}")
        # Notch cut at the north-east corner, then mirrored for the others.
        base = [(0.0, 0.0), (W, 0.0), (W, D - nd), (W - nw, D - nd), (W - nw, D), (0.0, D)]
        mx, my = corner[1] == "w", corner[0] == "s"
        pts = [((W - x) if mx else x, (D - y) if my else y) for x, y in base]
        if mx != my:  # one mirror reverses the orientation
            pts = pts[::-1]
        # Start at the lowest-left vertex for stable wall numbering.
        k0 = min(range(len(pts)), key=lambda i: (pts[i][1], pts[i][0]))
        pts = pts[k0:] + pts[:k0]
    else:
        raw = P.array(d["vertices"], _j(fld, "vertices"))
        pts = [P.vec(p, f"{fld}.vertices[{k}]", 2, "[x, y]") for k, p in enumerate(raw)]
    fld_poly = _j(fld, kind)
    _check_polygon(P, pts, fld_poly)
    if d.get("chamfer") is not None:
        pts = _chamfer(P, pts, d["chamfer"], _j(fld, "chamfer"))
        _check_polygon(P, pts, _j(fld, "chamfer"))
    return d, tuple((float(x), float(y)) for x, y in pts)


def _check_polygon(P: _Parser, pts, fld: str) -> None:
    if len(pts) < 3:
        raise P.err(fld, f"a polygon needs at least 3 vertices, got {len(pts)}")
    for k in range(len(pts)):
        if np.allclose(pts[k], pts[(k + 1) % len(pts)]):
            raise P.err(fld, f"vertices {k} and {(k + 1) % len(pts)} are the same point "
                             "(do not repeat the first vertex at the end)")
    hits = polygon_self_intersections(pts)
    if hits:
        raise P.err(fld, f"polygon intersects itself (edges {hits[0][0]} and {hits[0][1]} meet)")
    area = polygon_signed_area(pts)
    if abs(area) < 0.25:
        raise P.err(fld, f"polygon area {area:.3g} m^2 is too small for a room")
    if area < 0:
        raise P.err(fld, f"vertices run clockwise (signed area {area:.4g} m^2); list them "
                         "counter-clockwise seen from above")
    for k in range(len(pts)):
        a, b = np.asarray(pts[k]), np.asarray(pts[(k + 1) % len(pts)])
        if np.linalg.norm(b - a) < 0.05:
            raise P.err(fld, f"wall {k} is only {np.linalg.norm(b - a) * 1000:.0f} mm long (minimum 50 mm)")


def _chamfer(P: _Parser, pts, v, fld: str):
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        size, corners = P.num(v, fld, gt=0.0, unit="m"), None
    else:
        d = P.obj(v, fld, ("size", "corners"), ("size",))
        size = P.num(d["size"], _j(fld, "size"), gt=0.0, unit="m")
        corners = None if d.get("corners") is None else [
            P.integer(c, f"{fld}.corners[{k}]", 0, len(pts) - 1)
            for k, c in enumerate(P.array(d["corners"], _j(fld, "corners")))]
    p = np.asarray(pts, float)
    n = len(p)
    out = []
    for i in range(n):
        prev, cur, nxt = p[i - 1], p[i], p[(i + 1) % n]
        e_in, e_out = cur - prev, nxt - cur
        convex = e_in[0] * e_out[1] - e_in[1] * e_out[0] > 0
        if (corners is None and convex) or (corners is not None and i in corners):
            if not convex:
                raise P.err(fld, f"corner {i} is not convex; only convex corners can be chamfered")
            li, lo = np.linalg.norm(e_in), np.linalg.norm(e_out)
            if size >= min(li, lo) / 2:
                raise P.err(fld, f"chamfer {size:g} m is too large for corner {i} "
                                 f"(adjacent walls {li:.2f} m and {lo:.2f} m)")
            out += [tuple(cur - e_in / li * size), tuple(cur + e_out / lo * size)]
        else:
            out.append(tuple(cur))
    return out


# -- the rest -------------------------------------------------------------
_TOP_KEYS = ("format", "version", "name", "description", "seed", "footprint", "height", "materials",
             "windows", "recesses", "lights", "wall_patches", "furniture", "spots", "scanner")


def _wall_rect(P: _Parser, d: dict, fld: str, spec_vertices, height) -> tuple[int, float, float, float, float]:
    n = len(spec_vertices)
    wall = P.integer(d["wall"], _j(fld, "wall"), 0, n - 1)
    a, b = np.asarray(spec_vertices[wall]), np.asarray(spec_vertices[(wall + 1) % n])
    length = float(np.linalg.norm(b - a))
    off = P.num(d["offset"], _j(fld, "offset"), ge=0.0, unit="m")
    w = P.num(d["width"], _j(fld, "width"), gt=0.0, unit="m")
    h = P.num(d["height"], _j(fld, "height"), gt=0.0, unit="m")
    sill = P.num(d.get("sill", 0.0), _j(fld, "sill"), ge=0.0, unit="m")
    if off + w > length + 1e-9:
        raise P.err(_j(fld, "width"), f"offset {off:g} + width {w:g} runs past the end of wall {wall} "
                                      f"({length:.3f} m long)")
    if sill + h > height + 1e-9:
        raise P.err(_j(fld, "height"), f"sill {sill:g} + height {h:g} is above the ceiling ({height:g} m)")
    return wall, off, w, h, sill


def parse_room_spec(data: dict, source=None, *, check_layout: bool = True) -> RoomSpec:
    """Validate a room-spec document (already parsed JSON/TOML) into a RoomSpec."""
    P = _Parser(source)
    if not isinstance(data, dict):
        raise P.err("", f"a room spec must be a JSON object, got {_type(data)}")
    if data.get("format") != FORMAT:
        raise P.err("format", f"must be {FORMAT!r}, got {data.get('format')!r}")
    v = data.get("version")
    if isinstance(v, bool) or not isinstance(v, int):
        raise P.err("version", f"must be an integer, got {_type(v)}")
    if v > VERSION:
        raise P.err("version", f"room spec version {v} is newer than this program reads ({VERSION}): "
                               "upgrade quake_addon")
    if v < 1:
        raise P.err("version", f"unknown version {v}")
    P.obj(data, "", _TOP_KEYS, ("footprint", "height"))
    name = P.string(data.get("name", "room"), "name")
    seed = P.integer(data.get("seed", 0), "seed", 0, 2 ** 32 - 1)
    footprint, vertices = _footprint(P, data["footprint"])
    height = P.num(data["height"], "height", gt=1.5, le=10.0, unit="m")
    poly = np.asarray(vertices)
    mats = P.obj(data.get("materials") or {}, "materials", ("walls", "floor", "ceiling"))
    walls = P.surface(mats.get("walls"), "materials.walls", DEFAULT_WALLS)
    floor = P.surface(mats.get("floor"), "materials.floor", DEFAULT_FLOOR)
    ceiling = P.surface(mats.get("ceiling"), "materials.ceiling", DEFAULT_CEILING)

    rects: dict[int, list[tuple[float, float, float, float, str]]] = {}

    def add_rect(wall, off, w, h, sill, fld):
        for (o2, w2, h2, s2, f2) in rects.setdefault(wall, []):
            if off < o2 + w2 - 1e-9 and o2 < off + w - 1e-9 and sill < s2 + h2 - 1e-9 and s2 < sill + h - 1e-9:
                raise P.err(fld, f"overlaps {f2} on wall {wall}")
        rects[wall].append((off, w, h, sill, fld))

    openings = {}
    for key, kind in (("windows", "window"), ("recesses", "recess")):
        out = []
        for k, raw in enumerate(P.array(data.get("windows" if kind == "window" else "recesses") or [], key)):
            fld = f"{key}[{k}]"
            known = ("wall", "offset", "width", "height", "sill", "depth") + \
                (("pane", "pane_emissive") if kind == "window" else ())
            d = P.obj(raw, fld, known, ("wall", "offset", "width", "height"))
            wall, off, w, h, sill = _wall_rect(P, d, fld, vertices, height)
            depth = P.num(d.get("depth", 0.12 if kind == "window" else 0.3), _j(fld, "depth"),
                          gt=0.0, le=2.0, unit="m")
            if off < 0.02 or off + w > float(np.linalg.norm(poly[(wall + 1) % len(poly)] - poly[wall])) - 0.02:
                raise P.err(_j(fld, "offset"), "keep openings at least 20 mm from the wall's ends")
            add_rect(wall, off, w, h, sill, fld)
            pane = P.surface(d.get("pane"), _j(fld, "pane"), DEFAULT_PANE) if kind == "window" else None
            pem = P.boolean(d.get("pane_emissive", True), _j(fld, "pane_emissive")) if kind == "window" else False
            out.append(OpeningSpec(kind, wall, off, w, h, sill, depth, pane, pem))
        openings[kind] = out

    patches = []
    for k, raw in enumerate(P.array(data.get("wall_patches") or [], "wall_patches")):
        fld = f"wall_patches[{k}]"
        d = P.obj(raw, fld, ("wall", "offset", "width", "height", "sill", "colour", "ir_reflectance",
                             "emissive"), ("wall", "offset", "width", "height"))
        wall, off, w, h, sill = _wall_rect(P, d, fld, vertices, height)
        add_rect(wall, off, w, h, sill, fld)
        patches.append(PatchSpec(wall, off, w, h, sill,
                                 P.colour(d.get("colour", [1.0, 0.98, 0.92]), _j(fld, "colour")),
                                 P.fraction(d.get("ir_reflectance", walls.ir_reflectance), _j(fld, "ir_reflectance")),
                                 P.boolean(d.get("emissive", True), _j(fld, "emissive"))))

    lights = []
    for k, raw in enumerate(P.array(data.get("lights") or [], "lights")):
        fld = f"lights[{k}]"
        d = P.obj(raw, fld, ("id", "type", "x", "y", "width", "length", "radius", "yaw_deg", "colour",
                             "power", "thickness"), ("type", "x", "y"))
        kind = d["type"]
        if kind not in LIGHT_TYPES:
            raise P.err(_j(fld, "type"), f"unknown light type {kind!r}; use panel or circular")
        ident = P.ident(d.get("id", f"light_{k}"), _j(fld, "id"))
        if any(x.id == ident for x in lights):
            raise P.err(_j(fld, "id"), f"duplicate light id {ident!r}")
        ls = LightSpec(ident, kind, P.num(d["x"], _j(fld, "x")), P.num(d["y"], _j(fld, "y")),
                       colour=P.colour(d.get("colour", [1.0, 0.97, 0.92]), _j(fld, "colour")),
                       power=P.num(d.get("power", 40.0), _j(fld, "power"), ge=0.0, unit="W"),
                       thickness=P.num(d.get("thickness", 0.05 if kind == "panel" else 0.08),
                                       _j(fld, "thickness"), gt=0.0, le=0.5, unit="m"))
        if kind == "panel":
            for key in ("width", "length"):
                if key not in d:
                    raise P.err(_j(fld, key), "missing required field for a panel light")
            ls.width = P.num(d["width"], _j(fld, "width"), gt=0.0, le=3.0, unit="m")
            ls.length = P.num(d["length"], _j(fld, "length"), gt=0.0, le=5.0, unit="m")
            ls.yaw_deg = P.num(d.get("yaw_deg", 0.0), _j(fld, "yaw_deg"))
            if "radius" in d:
                raise P.err(_j(fld, "radius"), "a panel light has width and length, not a radius")
        else:
            if "radius" not in d:
                raise P.err(_j(fld, "radius"), "missing required field for a circular light")
            ls.radius = P.num(d["radius"], _j(fld, "radius"), gt=0.0, le=2.0, unit="m")
            for key in ("width", "length", "yaw_deg"):
                if key in d:
                    raise P.err(_j(fld, key), "a circular light has a radius only")
        outline = ls.outline()
        if not np.all(points_in_polygon(outline, poly)) or \
                np.min(distance_to_edges(outline, poly)) < 0.01:
            raise P.err(fld, "the light does not fit inside the footprint (10 mm from the walls)")
        if ls.thickness > height - 2.0:
            raise P.err(_j(fld, "thickness"), f"hangs below 2 m in a {height:g} m room")
        for other in lights:  # light housings must not overlap each other
            if _outlines_overlap(outline, other.outline()):
                raise P.err(fld, f"overlaps light {other.id!r}")
        lights.append(ls)

    furniture: list[FurnitureSpec] = []
    for k, raw in enumerate(P.array(data.get("furniture") or [], "furniture")):
        fld = f"furniture[{k}]"
        d = P.obj(raw, fld, ("type", "id", "x", "y", "yaw_deg", "on", "level", "params", "colour",
                             "ir_reflectance", "density", "texture", "friction", "restitution"),
                  ("type", "x", "y"))
        kind = d["type"]
        if not isinstance(kind, str) or kind not in LIBRARY:
            raise P.err(_j(fld, "type"), f"unknown furniture type {kind!r}; known: {', '.join(sorted(LIBRARY))}")
        ident = P.ident(d.get("id", f"{kind}_{k}"), _j(fld, "id"))
        if any(f.id == ident for f in furniture):
            raise P.err(_j(fld, "id"), f"duplicate furniture id {ident!r}")
        params = P.obj(d.get("params") or {}, _j(fld, "params"), tuple(LIBRARY[kind].defaults))
        try:
            check_params(kind, params)
        except PieceParamError as exc:
            raise P.err(f"{fld}.params.{exc.param}", str(exc)) from None
        on = d.get("on")
        if on is not None:
            on = P.ident(on, _j(fld, "on"))
            if not any(f.id == on for f in furniture):
                raise P.err(_j(fld, "on"), f"no earlier furniture with id {on!r} to stand on "
                                           "(list supports before what stands on them)")
        level = d.get("level")
        if level is not None:
            if on is None:
                raise P.err(_j(fld, "level"), "a level needs 'on' (the piece whose level it is)")
            level = P.integer(level, _j(fld, "level"), 0, 50)
        furniture.append(FurnitureSpec(
            type=kind, id=ident, x=P.num(d["x"], _j(fld, "x")), y=P.num(d["y"], _j(fld, "y")),
            yaw_deg=P.num(d.get("yaw_deg", 0.0), _j(fld, "yaw_deg")), on=on, level=level,
            params=json.loads(json.dumps(params)),
            colour=None if d.get("colour") is None else P.colour(d["colour"], _j(fld, "colour")),
            ir_reflectance=None if d.get("ir_reflectance") is None else
            P.fraction(d["ir_reflectance"], _j(fld, "ir_reflectance")),
            density=None if d.get("density") is None else
            P.num(d["density"], _j(fld, "density"), gt=0.0, le=25000.0, unit="kg/m^3"),
            texture=P.texture(d.get("texture"), _j(fld, "texture")),
            friction=None if d.get("friction") is None else P.num(d["friction"], _j(fld, "friction"), ge=0.0, le=2.0),
            restitution=None if d.get("restitution") is None else
            P.fraction(d["restitution"], _j(fld, "restitution"))))

    sc = P.obj(data.get("scanner") or {}, "scanner", ("height", "tilt_deg", "yaw_deg"))
    s_height = P.num(sc.get("height", 1.0), "scanner.height", ge=0.3, unit="m")
    if s_height > height - 0.15:
        raise P.err("scanner.height", f"{s_height:g} m leaves no room below the {height:g} m ceiling")
    tilt = sc.get("tilt_deg")
    if tilt is not None:
        if isinstance(tilt, (list, tuple)):
            tilt = P.vec(tilt, "scanner.tilt_deg", 2, "[roll, pitch]")
            if max(abs(t) for t in tilt) > 10:
                raise P.err("scanner.tilt_deg", "a base tilt above 10 degrees is not a level surface")
        else:
            tilt = P.num(tilt, "scanner.tilt_deg", ge=0.0, le=10.0, unit="deg")
    s_yaw = None if sc.get("yaw_deg") is None else P.num(sc["yaw_deg"], "scanner.yaw_deg")
    scanner = ScannerSpec(s_height, tilt, s_yaw)

    raw_spots = data.get("spots", [])
    auto_n = None
    if raw_spots == "auto" or isinstance(raw_spots, dict):
        if isinstance(raw_spots, dict):
            auto_n = P.integer(P.obj(raw_spots, "spots", ("auto",), ("auto",))["auto"], "spots.auto", 1, 50)
        spots: list[SpotSpec] | str = "auto"
    else:
        spots = []
        for k, raw in enumerate(P.array(raw_spots, "spots")):
            fld = f"spots[{k}]"
            if isinstance(raw, (list, tuple)):
                x, y = P.vec(raw, fld, 2, "[x, y]")
                s = SpotSpec(f"spot_{k:02d}", x, y)
            else:
                d = P.obj(raw, fld, ("name", "x", "y", "yaw_deg", "tilt_deg"), ("x", "y"))
                s = SpotSpec(P.ident(d.get("name", f"spot_{k:02d}"), _j(fld, "name")),
                             P.num(d["x"], _j(fld, "x")), P.num(d["y"], _j(fld, "y")),
                             None if d.get("yaw_deg") is None else P.num(d["yaw_deg"], _j(fld, "yaw_deg")),
                             None if d.get("tilt_deg") is None else P.vec(d["tilt_deg"], _j(fld, "tilt_deg"), 2,
                                                                          "[roll, pitch]"))
            if any(o.name == s.name for o in spots):
                raise P.err(_j(fld, "name"), f"duplicate spot name {s.name!r}")
            if not points_in_polygon((s.x, s.y), poly) or distance_to_edges([[s.x, s.y]], poly)[0] < 0.15:
                raise P.err(fld, f"spot ({s.x:g}, {s.y:g}) is not inside the footprint "
                                 "(at least 0.15 m from every wall)")
            spots.append(s)

    spec = RoomSpec(name=name, footprint=json.loads(json.dumps(footprint)), vertices=vertices, height=height,
                    walls=walls, floor=floor, ceiling=ceiling, windows=openings["window"],
                    recesses=openings["recess"], lights=lights, wall_patches=patches,
                    furniture=furniture, spots=spots, auto_spot_count=auto_n, scanner=scanner, seed=seed,
                    description=str(data.get("description", "")),
                    source=None if source is None else os.fspath(source))
    if check_layout:
        from .generator import check_layout as _check
        _check(spec)
    return spec


def _outlines_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Convex 2-D outlines overlap (separating-axis test)."""
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([-e[:, 1], e[:, 0]])
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(axis=0) <= pb.min(axis=0) + 1e-9) | (pb.max(axis=0) <= pa.min(axis=0) + 1e-9)):
            return False
    return True


def _refuse_duplicates(source):
    def hook(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise RoomSpecError(f"duplicate key {k!r} in a JSON object", source)
            out[k] = v
        return out
    return hook


def load_room_spec(path_or_dict, *, check_layout: bool = True) -> RoomSpec:
    """Load and validate a room spec from a ``.json``/``.toml`` file or a dict.

    Raises RoomSpecError naming the file (when there is one), the field and
    the problem.  ``check_layout`` also builds the furniture and checks the
    layout (see module docstring).
    """
    if isinstance(path_or_dict, RoomSpec):
        return path_or_dict
    if isinstance(path_or_dict, dict):
        json_fields.check_depth(path_or_dict, None, RoomSpecError)
        return parse_room_spec(path_or_dict, None, check_layout=check_layout)
    path = Path(path_or_dict)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RoomSpecError(f"cannot read room spec: {exc.strerror}", path) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise RoomSpecError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", path) from None
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise RoomSpecError(f"invalid TOML: {exc}", path) from None
        except RecursionError:
            raise RoomSpecError(f"nested deeper than {json_fields.MAX_DEPTH} levels: not a room spec", path) from None
    else:
        data = json_fields.loads(text, path, RoomSpecError, object_pairs_hook=_refuse_duplicates(path))
    json_fields.check_depth(data, path, RoomSpecError)
    return parse_room_spec(data, path, check_layout=check_layout)


def save_room_spec(spec: RoomSpec, path: str | os.PathLike) -> Path:
    """Write the spec's canonical JSON document atomically (always JSON)."""
    return write_json_atomic(path, spec.to_dict())
