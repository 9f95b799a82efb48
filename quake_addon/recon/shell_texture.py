"""Textured room shell (thesis 3.3.7 and Appendix A): UV atlas of the shell, colour from the panoramas.

The room shell is the frame polygon extruded from the floor (z = 0) to the ceiling
(:func:`~quake_addon.scene_model.shell.extruded_shell_mesh`: one quad per wall, the floor and the
ceiling triangulated, no vertex shared between parts).  The thesis parametrises it by its own
method (Appendix A), projects *one* equirectangular image onto it and synthesises the floor where
furniture was projected onto it (3.3.7, Fig. 3.41-3.45; here :mod:`.floor_inpainting`).

UV atlas (:func:`make_atlas`)
-----------------------------
``uv_method="planar"`` (default): Appendix A.  The dual graph of the mesh (faces adjacent when they
share an edge, vertices welded by position) loses every edge whose two faces' normals differ by
more than ``coplanar_deg``; each connected component is a chart of coplanar triangles, laid flat
in its plane without distortion (axes: for upright charts u horizontal and v up, for floor and
ceiling u along x, so the texture reads as seen from inside the room).  Each chart's axis-aligned
box plus ``margin_px`` texels on every side is packed greedily (skyline, bottom-left, tallest first,
90° turns allowed with ``rotate_charts``) into a square whose side starts at the square root of the
mesh's area (in texels) and grows by ``grow`` until every box fits; the square is scaled to
[0, 1]².  A texel is exactly ``texel_m`` square on every chart.  If the square would exceed
``max_size`` texels the texel grows until it fits (``ShellTexture.texel_m`` is the size used).
``uv_method="xatlas"``: the xatlas library (charts by its own cost function, packed at
``1 / texel_m`` texels per metre with ``margin_px`` padding, charts turned with
``rotate_charts``).  :func:`atlas_metrics` measures either (texel stretch, wasted area, seams).

UV convention: bottom-left origin (the scene model's); texture row 0 is v = 1.  Texel (row r,
column c) has its centre at u = (c + ½) / W, v = 1 − (r + ½) / H.

Colour (:func:`texture_shell`)
------------------------------
Every texel whose centre lies in a face gets its 3-D point on the shell and the face's normal
(into the room).  Each scan with a panorama looks at every texel (:func:`scan_view`):

* *coverage*: the panorama's ``coverage`` (not the polar caps) shrunk by ``coverage_erode_px``
  pixels (a bilinear lookup at its edge would blend in the black cap: dark rings on the floor), and
  the texel facing the camera at more than ``min_cos`` (cosine of the incidence angle);
* *resolution* (Eq. 3.15 generalised, :func:`view_resolution`): metres of surface per panorama
  pixel, ``‖s − p‖ / cos θ · π / H`` (θ the incidence angle; on the ceiling this is Eq. 3.15);
* *laser test* (Fig. 3.42): α, the distance the scan's own laser measured along the ray (a
  distance image of its cloud from the panorama centre, ``depth_height`` rows, holes of up to
  ``depth_fill_px`` pixels filled, and with ``extend_down`` the LRF's blind cone below the scanner,
  which the camera sees, continued by the horizontal plane of each column's lowest measurement),
  against β = ‖s − p‖, the distance to the shell point.  The view is *blocked* when α < β − tol
  (something stands in front of the shell there), tol = ``visibility_tol_m`` plus the depth span of
  one distance-image pixel (β · π / ``depth_height`` · tan θ); a surface *behind* the shell
  (α > β + tol: a window pane, a recess, a door opening) or no return is not blocked — the camera
  sees what the boundary looks like there.

Every texel takes the view with the best resolution among the scans that cover it and are not
blocked (a saturated sample counting ``saturated_penalty`` times worse); a texel that every
covering scan sees blocked takes the best covering view and is *invalid* (behind furniture from
everywhere); a texel no scan covers is *unseen*.  With ``overhang`` a floor texel is invalid as well
where the laser measured something above it (:func:`overhang_mask`: the floor under a desk top,
a bed, a chair seat, which the cameras may see between the legs, but dark in the furniture's
shadow — a shadow that would stay behind when the furniture moves).  With ``equalise_exposure``
each scan's panorama is divided by a gain (:func:`exposure_gains`: the least-squares agreement of
the median log ratios on the texels two scans both see unblocked, unsaturated and at the shell,
pairs sharing fewer than ``gain_min_common`` texels left out, every ``gain_subsample``-th texel
used; per colour channel with ``per_channel_gains``, else on the luminance), the gains normalised
to a geometric mean of 1 (the panoramas' own exposure is kept).  The linear composite is encoded
as 8-bit sRGB.

Then :func:`~.floor_inpainting.refine_and_inpaint` (``params.inpaint``): on the floor chart(s)
and, with ``inpaint.walls`` (default), the walls, the invalid texels are refined by GrabCut,
dilated and filled by Telea inpainting; unseen texels are inpainted on every chart.  Finally texels outside
the faces but within ``margin_px`` of a chart take the nearest texel's colour (no dark seams
under bilinear filtering and mip-mapping).

Parameters (:class:`ShellTextureParams`, defaults in brackets):

- atlas: ``uv_method`` ["planar"], ``texel_m`` [0.01], ``max_size`` [8192], ``margin_px`` [4],
  ``coplanar_deg`` [0.5], ``rotate_charts`` [True], ``grow`` [1.01];
- views: ``min_cos`` [0.05], ``coverage_erode_px`` [2], ``visibility_tol_m`` [0.05],
  ``depth_height`` [720] (the LRF's 0.25° step), ``depth_fill_px`` [4], ``extend_down`` [True],
  ``saturated_penalty`` [4];
- exposure: ``equalise_exposure`` [True], ``per_channel_gains`` [True], ``gain_min_common`` [500],
  ``gain_subsample`` [3];
- floor under furniture: ``overhang`` [True], ``overhang_min_m`` [0.05], ``overhang_ceiling_m``
  [0.3], ``overhang_cell_m`` [0.02], ``overhang_close_m`` [0.04];
- ``inpaint``: :class:`~.floor_inpainting.InpaintParams`.

Coordinates: the room frame (Z up, floor z = 0).  Truth-blind: reads the scans (clouds in their
base frames, panoramas), the poses and the frame only.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Sequence

import numpy as np

from ..geometry import apply_transform, invert_transform
from .floor_inpainting import InpaintParams, refine_and_inpaint
from .panorama_views import exposure_gains, view_resolution

__all__ = ["ShellTextureParams", "Atlas", "ShellTexture", "planar_charts", "make_atlas", "atlas_metrics",
           "rasterise_atlas", "view_resolution", "exposure_gains", "scan_view", "overhang_mask", "texture_shell",
           "plot_shell",
           "write_texture_png", "LUMA"]

LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
UV_METHODS = ("planar", "xatlas")


@dataclasses.dataclass(frozen=True)
class ShellTextureParams:
    uv_method: str = "planar"
    texel_m: float = 0.01
    max_size: int = 8192
    margin_px: int = 4
    coplanar_deg: float = 0.5
    rotate_charts: bool = True
    grow: float = 1.01
    min_cos: float = 0.05
    coverage_erode_px: int = 2
    visibility_tol_m: float = 0.05
    depth_height: int = 720
    depth_fill_px: int = 4
    extend_down: bool = True
    saturated_penalty: float = 4.0
    equalise_exposure: bool = True
    per_channel_gains: bool = True
    gain_min_common: int = 500
    gain_subsample: int = 3
    overhang: bool = True
    overhang_min_m: float = 0.05
    overhang_ceiling_m: float = 0.3
    overhang_cell_m: float = 0.02
    overhang_close_m: float = 0.04
    inpaint: InpaintParams = InpaintParams()

    def __post_init__(self):
        if self.uv_method not in UV_METHODS:
            raise ValueError(f"uv_method must be one of {', '.join(UV_METHODS)}, got {self.uv_method!r}")
        if not self.texel_m > 0:
            raise ValueError(f"texel_m must be > 0, got {self.texel_m}")
        if self.max_size < 16:
            raise ValueError(f"max_size must be at least 16, got {self.max_size}")


# ------------------------------------------------------------------------------------------ atlas
@dataclasses.dataclass
class Atlas:
    """A UV-mapped mesh: ``vertices`` (V, 3), ``faces`` (F, 3), ``uv`` (V, 2) in [0, 1] (bottom-left
    origin), ``face_part`` (F,) (the shell's part of each face), ``face_chart`` (F,), the texture
    size ``width`` x ``height`` texels, ``texel_m`` (metres per texel on the surface), ``method``,
    ``charts``: per chart its box in texels (``x``, ``y`` top-left column/row including the margin,
    ``w``, ``h``) and ``rotated`` (planar method; xatlas charts have none)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_part: np.ndarray
    face_chart: np.ndarray
    width: int
    height: int
    texel_m: float
    method: str
    charts: list = dataclasses.field(default_factory=list)


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (right-hand rule) and areas of the faces."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n, axis=1)
    return n / np.maximum(area2, 1e-300)[:, None], 0.5 * area2


def _weld(vertices: np.ndarray, weld_m: float = 1e-6) -> np.ndarray:
    """Index of each vertex's position class (vertices closer than ``weld_m`` share one)."""
    key = np.round(np.asarray(vertices, np.float64) / weld_m).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    return inv.reshape(-1)


def _edge_pairs(vertices: np.ndarray, faces: np.ndarray):
    """Pairs of faces sharing an edge of the welded mesh: (face i, face j, welded vertex a, b)."""
    w = _weld(vertices)[faces]
    e = np.concatenate([w[:, [0, 1]], w[:, [1, 2]], w[:, [2, 0]]])
    e.sort(axis=1)
    f = np.tile(np.arange(len(faces)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, f = e[order], f[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    i = np.flatnonzero(same)
    return f[i], f[i + 1], e[i, 0], e[i, 1]


def planar_charts(vertices, faces, coplanar_deg: float = 0.5) -> np.ndarray:
    """Appendix A's charts: chart index (F,) of every face — the connected components of the dual
    graph after removing the edges whose faces' normals differ by more than ``coplanar_deg``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n, _ = _face_normals(v, f)
    fi, fj, _, _ = _edge_pairs(v, f)
    keep = np.einsum("ij,ij->i", n[fi], n[fj]) >= math.cos(math.radians(coplanar_deg))
    g = coo_matrix((np.ones(int(keep.sum())), (fi[keep], fj[keep])), shape=(len(f), len(f)))
    _, lab = connected_components(g, directed=False)
    return lab.astype(np.int64)


def _chart_axes(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes (U, V) with U x V = n: upright planes u horizontal, v up; flat ones u along x."""
    if abs(n[2]) < 0.9:
        U = np.cross([0.0, 0.0, 1.0], n)
    else:
        U = np.array([1.0, 0.0, 0.0]) - n[0] * n
    U /= np.linalg.norm(U)
    return U, np.cross(n, U)


def _skyline_pack(sizes: list, side: int, rotate: bool):
    """Greedy skyline packing of boxes (w, h) into a side x side square, tallest first, each at
    the lowest (then leftmost) place it fits.  Returns [(x, y, rotated)] or None."""
    order = sorted(range(len(sizes)), key=lambda k: (-max(sizes[k]), -sizes[k][0] * sizes[k][1], k))
    sky = [[0, 0, side]]                     # segments (x, y, width): rows filled from the top
    out = [None] * len(sizes)
    for k in order:
        w0, h0 = sizes[k]
        best = None
        for rot in ((False, True) if rotate and w0 != h0 else (False,)):
            w, h = (h0, w0) if rot else (w0, h0)
            if w > side or h > side:
                continue
            for i, (x, _, _) in enumerate(sky):
                if x + w > side:
                    break
                y, j, reach = 0, i, x
                while reach < x + w:
                    y = max(y, sky[j][1])
                    reach = sky[j][0] + sky[j][2]
                    j += 1
                if y + h <= side and (best is None or (y, x) < (best[0], best[1])):
                    best = (y, x, rot, w, h)
        if best is None:
            return None
        y, x, rot, w, h = best
        out[k] = (x, y, rot)
        new = []
        for sx, sy, sw in sky:               # cut the segments the box covers, insert its top
            if sx + sw <= x or sx >= x + w:
                new.append([sx, sy, sw])
                continue
            if sx < x:
                new.append([sx, sy, x - sx])
            if sx + sw > x + w:
                new.append([x + w, sy, sx + sw - x - w])
        new.append([x, y + h, w])
        new.sort()
        merged = [new[0]]
        for s in new[1:]:
            if s[1] == merged[-1][1] and merged[-1][0] + merged[-1][2] == s[0]:
                merged[-1][2] += s[2]
            else:
                merged.append(s)
        sky = merged
    return out


def _planar_atlas(vertices, faces, face_part, params: ShellTextureParams) -> Atlas:
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    chart = planar_charts(v, f, params.coplanar_deg)
    normals, areas = _face_normals(v, f)
    m = int(params.margin_px)
    infos = []
    for c in range(int(chart.max()) + 1):
        fc = np.flatnonzero(chart == c)
        n = (normals[fc] * areas[fc, None]).sum(axis=0)
        n /= np.linalg.norm(n)
        U, V = _chart_axes(n)
        vids = np.unique(f[fc])
        o = v[vids[0]]
        s = (v[vids] - o) @ U
        t = (v[vids] - o) @ V
        infos.append(dict(faces=fc, vids=vids, s=s, t=t, smin=s.min(), tmin=t.min(),
                          es=s.max() - s.min(), et=t.max() - t.min()))
    total = float(areas.sum())
    texel = float(params.texel_m)
    for _ in range(64):
        sizes = [(int(math.ceil(ci["es"] / texel - 1e-9)) + 2 * m, int(math.ceil(ci["et"] / texel - 1e-9)) + 2 * m)
                 for ci in infos]
        sizes = [(max(w, 1 + 2 * m), max(h, 1 + 2 * m)) for w, h in sizes]
        side = max(int(math.ceil(math.sqrt(total) / texel)), max(max(s) for s in sizes), 1)
        while True:
            pos = _skyline_pack(sizes, side, params.rotate_charts)
            if pos is not None:
                break
            side = max(side + 1, int(math.ceil(side * params.grow)))
        if side <= params.max_size:
            break
        texel *= side / params.max_size * 1.001
    else:
        raise ValueError("cannot fit the shell's charts into the maximum texture size")
    verts, uvs, new_faces, fparts, fcharts, charts = [], [], [], [], [], []
    base = 0
    for c, (ci, (x0, y0, rot), (w, h)) in enumerate(zip(infos, pos, sizes)):
        ds = (ci["s"] - ci["smin"]) / texel
        dt = (ci["t"] - ci["tmin"]) / texel
        if rot:
            col, row = x0 + m + dt, y0 + m + ds
        else:
            col, row = x0 + m + ds, y0 + m + (ci["et"] / texel - dt)
        remap = np.full(len(v), -1, np.int64)
        remap[ci["vids"]] = base + np.arange(len(ci["vids"]))
        verts.append(v[ci["vids"]])
        uvs.append(np.column_stack([col / side, 1.0 - row / side]))
        new_faces.append(remap[f[ci["faces"]]])
        fparts.append(np.asarray(face_part)[ci["faces"]])
        fcharts.append(np.full(len(ci["faces"]), c))
        charts.append({"x": int(x0), "y": int(y0), "w": int(w), "h": int(h), "rotated": bool(rot),
                       "faces": len(ci["faces"])})
        base += len(ci["vids"])
    order = np.argsort(np.concatenate([ci["faces"] for ci in infos]), kind="stable")   # input face order
    return Atlas(vertices=np.vstack(verts), faces=np.vstack(new_faces)[order], uv=np.vstack(uvs),
                 face_part=np.concatenate(fparts)[order].astype(np.int64),
                 face_chart=np.concatenate(fcharts)[order].astype(np.int64), width=side, height=side,
                 texel_m=texel, method="planar", charts=charts)


def _xatlas_atlas(vertices, faces, face_part, params: ShellTextureParams) -> Atlas:
    import xatlas

    from .xatlas_lifetime import new_atlas, retire
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    texel = float(params.texel_m)
    atlas = None
    for _ in range(64):
        if atlas is not None:
            retire(atlas)
        atlas = new_atlas()
        atlas.add_mesh(v.astype(np.float32), f.astype(np.uint32))
        pack = xatlas.PackOptions()
        pack.texels_per_unit = 1.0 / texel
        pack.padding = int(params.margin_px)
        pack.bilinear = True
        pack.rotate_charts = bool(params.rotate_charts)
        atlas.generate(xatlas.ChartOptions(), pack)
        if max(atlas.width, atlas.height) <= params.max_size and atlas.atlas_count == 1:
            break
        texel *= max(atlas.width, atlas.height, params.max_size + 1) / params.max_size * 1.001
    vmap, idx, uv = atlas[0]
    idx = np.asarray(idx, np.int64).reshape(-1, 3)
    vmap = np.asarray(vmap, np.int64)
    if len(idx) != len(f) or not np.allclose(v[vmap[idx]], v[f]):
        raise RuntimeError("xatlas changed the face order")
    _, vchart = atlas.get_mesh_vertex_assignment(0)
    width, height = int(atlas.width), int(atlas.height)
    retire(atlas)
    del atlas
    return Atlas(vertices=v[vmap], faces=idx, uv=np.asarray(uv, np.float64), face_part=np.asarray(face_part, np.int64),
                 face_chart=np.asarray(vchart, np.int64)[idx[:, 0]], width=width, height=height,
                 texel_m=texel, method="xatlas", charts=[])


def make_atlas(vertices, faces, face_part, params: ShellTextureParams = ShellTextureParams()) -> Atlas:
    """The UV atlas of a mesh by ``params.uv_method`` (module doc)."""
    if params.uv_method == "xatlas":
        return _xatlas_atlas(vertices, faces, face_part, params)
    return _planar_atlas(vertices, faces, face_part, params)


def atlas_metrics(atlas: Atlas, coplanar_deg: float = 0.5) -> dict:
    """How good a UV atlas is.

    ``stretch_max``: the largest ratio of the two singular values of a face's surface-to-texel map
    (1: no shear or anisotropy); ``density_spread``: largest over smallest texel density (texels per
    m²) among the faces (1: every texel is the same size on the surface); ``texel_m_mean``: the
    area-weighted texel size; ``wasted``: share of the texture outside every face; ``charts``;
    ``seams`` / ``seam_length_m``: mesh edges (vertices welded by position) cut in UV, and
    ``flat_seams`` / ``flat_seam_length_m`` those between coplanar faces (a seam across a flat wall
    or floor, where filtering can show it).
    """
    v, f, uv = atlas.vertices, atlas.faces, atlas.uv
    px = np.column_stack([uv[:, 0] * atlas.width, (1.0 - uv[:, 1]) * atlas.height])
    a, b, c = (v[f[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    n, area3 = _face_normals(v, f)
    x = e1 / np.maximum(np.linalg.norm(e1, axis=1), 1e-300)[:, None]
    y = np.cross(n, x)
    # 2-D surface coordinates of the edges, then the Jacobian texel <- surface
    S = np.stack([np.stack([np.einsum("ij,ij->i", e1, x), np.einsum("ij,ij->i", e2, x)], 1),
                  np.stack([np.einsum("ij,ij->i", e1, y), np.einsum("ij,ij->i", e2, y)], 1)], 1)
    pa, pb, pc = (px[f[:, k]] for k in range(3))
    T = np.stack([pb - pa, pc - pa], axis=2)                 # (F, 2, 2) columns: texel edges
    ok = area3 > 1e-12
    J = np.einsum("nij,njk->nik", T[ok], np.linalg.inv(S[ok]))
    sv = np.linalg.svd(J, compute_uv=False)
    stretch = sv[:, 0] / np.maximum(sv[:, 1], 1e-300)
    density = sv[:, 0] * sv[:, 1]                              # texels per m²
    uv_area = 0.5 * np.abs(np.cross(pb - pa, pc - pa))
    fi, fj, va, vb = _edge_pairs(atlas.vertices, f)
    # the UV of each edge's end points in either face
    wv = _weld(v)

    def edge_uv(face, wa):
        k = np.argmax(wv[f[face]] == wa[:, None], axis=1)
        return px[f[face, k]]

    cut = ~(np.all(np.isclose(edge_uv(fi, va), edge_uv(fj, va), atol=1e-6), axis=1)
            & np.all(np.isclose(edge_uv(fi, vb), edge_uv(fj, vb), atol=1e-6), axis=1))
    flat = np.einsum("ij,ij->i", n[fi], n[fj]) >= math.cos(math.radians(coplanar_deg))
    wpos = np.zeros((wv.max() + 1, 3))
    wpos[wv] = v
    length = np.linalg.norm(wpos[va] - wpos[vb], axis=1)
    w = area3[ok] / area3[ok].sum()
    return {"method": atlas.method, "width": int(atlas.width), "height": int(atlas.height),
            "texel_m": float(atlas.texel_m), "charts": int(len(np.unique(atlas.face_chart))),
            "stretch_max": float(stretch.max()), "density_spread": float(density.max() / density.min()),
            "texel_m_mean": float(np.sum(w / np.sqrt(density))),
            "wasted": float(1.0 - uv_area.sum() / (atlas.width * atlas.height)),
            "seams": int(cut.sum()), "seam_length_m": float(length[cut].sum()),
            "flat_seams": int((cut & flat).sum()), "flat_seam_length_m": float(length[cut & flat].sum())}


def rasterise_atlas(atlas: Atlas) -> dict:
    """The texels whose centre lies in a face: ``face`` (H, W) int (−1: none), and for those texels
    (row-major order) ``rows``, ``cols``, ``points`` (N, 3) on the surface, ``normals`` (N, 3),
    ``part``, ``chart``."""
    H, W = atlas.height, atlas.width
    v, f, uv = atlas.vertices, atlas.faces, atlas.uv
    px = np.column_stack([uv[:, 0] * W, (1.0 - uv[:, 1]) * H])
    face = np.full((H, W), -1, np.int64)
    for k in range(len(f)):
        p = px[f[k]]
        c0, c1 = max(int(math.floor(p[:, 0].min() - 0.5)), 0), min(int(math.ceil(p[:, 0].max() - 0.5)), W - 1)
        r0, r1 = max(int(math.floor(p[:, 1].min() - 0.5)), 0), min(int(math.ceil(p[:, 1].max() - 0.5)), H - 1)
        if c1 < c0 or r1 < r0:
            continue
        cc, rr = np.meshgrid(np.arange(c0, c1 + 1) + 0.5, np.arange(r0, r1 + 1) + 0.5)
        lam = _barycentric(p, cc.ravel(), rr.ravel())
        if lam is None:
            continue
        inside = np.all(lam >= -1e-7, axis=1).reshape(cc.shape)
        sub = face[r0:r1 + 1, c0:c1 + 1]
        sub[inside & (sub < 0)] = k
    rows, cols = np.nonzero(face >= 0)
    fk = face[rows, cols]
    lam = np.zeros((len(fk), 3))
    for k in np.unique(fk):
        sel = fk == k
        lam[sel] = _barycentric(px[f[k]], cols[sel] + 0.5, rows[sel] + 0.5)
    pts = np.einsum("nk,nkj->nj", lam, v[f[fk]])
    normals, _ = _face_normals(v, f)
    return {"face": face, "rows": rows, "cols": cols, "points": pts, "normals": normals[fk],
            "part": atlas.face_part[fk], "chart": atlas.face_chart[fk]}


def _barycentric(tri: np.ndarray, x: np.ndarray, y: np.ndarray):
    (x0, y0), (x1, y1), (x2, y2) = tri
    d = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
    if abs(d) < 1e-12:
        return None
    l0 = ((y1 - y2) * (x - x2) + (x2 - x1) * (y - y2)) / d
    l1 = ((y2 - y0) * (x - x2) + (x0 - x2) * (y - y2)) / d
    return np.column_stack([l0, l1, 1.0 - l0 - l1])


# ------------------------------------------------------------------------------------------ views
def _extend_down(D: np.ndarray, smooth_cols: int = 9) -> np.ndarray:
    """A distance image (h, 2h) whose blind cone below the scanner (below each column's lowest
    measured pixel, if that lies more than 10° below the horizon) continues as the horizontal
    plane through that pixel's point (its height: the median over ``smooth_cols`` measured
    columns, ignoring unmeasured ones)."""
    import warnings

    from ..preprocess.range_geometry import equirect_directions
    h, w = D.shape
    _, phi = equirect_directions(w, h)
    fin = np.isfinite(D)
    has = fin.any(axis=0)
    last = h - 1 - np.argmax(fin[::-1], axis=0)
    z = np.where(has & (phi[last] < -math.radians(10.0)), D[last, np.arange(w)] * np.sin(phi[last]), np.nan)
    k = smooth_cols // 2
    win = np.lib.stride_tricks.sliding_window_view(np.concatenate([z[w - k:], z, z[:k]]), 2 * k + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        zs = np.where(np.isfinite(z), np.nanmedian(win, axis=1), np.nan)
    rows = np.arange(h)[:, None]
    below = (rows > last[None, :]) & np.isfinite(zs)[None, :] & (phi[:, None] < 0) & ~fin
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = zs[None, :] / np.sin(phi)[:, None]
    out = D.copy()
    out[below] = rho[below]
    return out


def scan_view(scan, room_from_base, points, normals, params: ShellTextureParams = ShellTextureParams()) -> dict:
    """One scan's look at surface points (N, 3) with normals (N, 3), room frame (module doc).

    Returns ``rgb`` (N, 3) float32 linear, ``covered``, ``sat``, ``res`` (m per pixel, inf where not
    covered), ``alpha`` (laser distance along the ray, inf: no return), ``beta`` (distance to the
    point), ``tol``, ``blocked`` (α < β − tol), ``at_shell`` (|α − β| ≤ tol).
    """
    from ..preprocess.panorama import distance_image, equirect_angles, equirect_pixel, sample_panorama
    T = np.asarray(room_from_base, np.float64)
    pano = scan.panorama
    lin = np.asarray(pano["linear"], np.float32)
    H = lin.shape[0]
    centre = np.asarray(pano["centre"], np.float64).reshape(3)
    P_base = apply_transform(invert_transform(T), points)
    cov_img = np.asarray(pano["coverage"], bool)
    if params.coverage_erode_px > 0:         # bilinear lookups at the edge would blend in the black cap
        import cv2
        r = int(params.coverage_erode_px)
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        cov_img = cv2.erode(np.pad(cov_img, ((0, 0), (r, r)), mode="wrap").astype(np.uint8), k,
                            borderValue=1)[:, r:-r].astype(bool) & cov_img
    rel = P_base - centre
    ang = equirect_angles(rel)              # one pair of arctangents for the three image sizes below
    rgb, covered = sample_panorama(lin, P_base, centre, coverage=cov_img, angles=ang)
    s_room = apply_transform(T, centre[None])[0]
    res = view_resolution(s_room, points, normals, H, params.min_cos)
    covered &= np.isfinite(res)
    sat_img = pano.get("saturated")
    if sat_img is not None:
        x, y = equirect_pixel(rel, H, angles=ang)
        sat = np.asarray(sat_img, bool)[np.clip(np.rint(y), 0, H - 1).astype(np.int64),
                                        np.mod(np.rint(x), 2 * H).astype(np.int64)]
    else:
        sat = np.zeros(len(points), bool)
    hd = int(params.depth_height)
    D = distance_image(scan.cloud.points, None, centre, hd, fill_px=params.depth_fill_px, extend_down=False)
    if params.extend_down:
        D = _extend_down(D)
    xd, yd = equirect_pixel(rel, hd, angles=ang)
    alpha = D[np.clip(np.rint(yd), 0, hd - 1).astype(np.int64), np.mod(np.rint(xd), 2 * hd).astype(np.int64)]
    beta = np.linalg.norm(rel, axis=1)
    cos = np.clip(np.einsum("ij,ij->i", s_room - points, normals) / np.maximum(beta, 1e-12), 0.05, 1.0)
    tol = params.visibility_tol_m + beta * (math.pi / hd) * np.sqrt(1.0 - cos ** 2) / cos
    finite = np.isfinite(alpha)
    blocked = finite & (alpha < beta - tol)
    at_shell = finite & (np.abs(alpha - beta) <= tol)
    return {"rgb": rgb.astype(np.float32), "covered": covered, "sat": sat, "res": res.astype(np.float64),
            "alpha": alpha.astype(np.float32), "beta": beta.astype(np.float32), "tol": tol.astype(np.float32),
            "blocked": blocked, "at_shell": at_shell}


def overhang_mask(clouds_room: Sequence, polygon, height: float, xy, params: ShellTextureParams) -> np.ndarray:
    """Which floor points ``xy`` (M, 2) have something the laser measured above them.

    Points of the clouds (room frame) between ``overhang_min_m`` above the floor and
    ``overhang_ceiling_m`` below the ceiling, farther than ``visibility_tol_m`` inside the frame
    (not the walls), are counted on a grid of ``overhang_cell_m`` cells; cells with two or more are
    occupied, closed by ``overhang_close_m`` (the gaps between scan lines).  The floor under a desk
    top, a bed or a chair seat is then invalid even where a camera sees it between the legs: it
    lies in the furniture's shadow, which would stay on the floor when the furniture moves.
    """
    import cv2

    from ..geometry import signed_distance_to_polygon
    poly = np.asarray(polygon, np.float64)
    cell = float(params.overhang_cell_m)
    lo = poly.min(axis=0)
    nx = max(1, int(math.ceil((poly[:, 0].max() - lo[0]) / cell)))
    ny = max(1, int(math.ceil((poly[:, 1].max() - lo[1]) / cell)))
    counts = np.zeros(nx * ny, np.int64)
    for P in clouds_room:
        P = np.asarray(P, np.float64)
        sel = (P[:, 2] >= params.overhang_min_m) & (P[:, 2] <= height - params.overhang_ceiling_m)
        Q = P[sel]
        if not len(Q):
            continue
        Q = Q[signed_distance_to_polygon(Q[:, :2], poly) <= -params.visibility_tol_m]
        i = np.floor((Q[:, 0] - lo[0]) / cell).astype(np.int64)
        j = np.floor((Q[:, 1] - lo[1]) / cell).astype(np.int64)
        ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        counts += np.bincount(j[ok] * nx + i[ok], minlength=nx * ny)
    occ = (counts >= 2).reshape(ny, nx).astype(np.uint8)
    r = int(round(params.overhang_close_m / cell))
    if r > 0:
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, disk)
    q = np.asarray(xy, np.float64)
    i = np.clip(np.floor((q[:, 0] - lo[0]) / cell).astype(np.int64), 0, nx - 1)
    j = np.clip(np.floor((q[:, 1] - lo[1]) / cell).astype(np.int64), 0, ny - 1)
    return occ[j, i].astype(bool)


# ------------------------------------------------------------------------------------------ texture
@dataclasses.dataclass
class ShellTexture:
    """What :func:`texture_shell` made.

    Mesh: ``vertices`` (V, 3), ``faces`` (F, 3), ``uv`` (V, 2) (bottom-left origin), ``face_part``
    (F,) (wall k = 0..n−1, floor n, ceiling n + 1, as :func:`extruded_shell_mesh`).  ``texture``
    (H, W, 3) uint8 sRGB, final; ``texture_raw``: before inpainting.  Per texel (H, W): ``part``
    (−1: no face), ``chart``, ``source`` (index into ``scan_names`` of the scan its colour comes
    from, −1: none), ``alpha_beta`` (α − β of that view, m; NaN without laser distance),
    ``invalid_laser`` (blocked in every covering view, unseen, or on the floor under an overhang:
    the mask before GrabCut), ``unseen`` (no scan covers it),
    ``invalid_grabcut`` (the laser mask refined by GrabCut, on the inpainted charts),
    ``inpainted`` (what was filled: refined, dilated, plus unseen).  ``points`` (N, 3) and
    ``rows`` / ``cols``: the 3-D point of every texel inside a face.  ``texel_m``: the texel size
    used; ``atlas``: :func:`atlas_metrics`; ``metrics``: flat numbers; ``gains`` (scans, 3).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_part: np.ndarray
    texture: np.ndarray
    texture_raw: np.ndarray
    part: np.ndarray
    chart: np.ndarray
    source: np.ndarray
    alpha_beta: np.ndarray
    invalid_laser: np.ndarray
    unseen: np.ndarray
    invalid_grabcut: np.ndarray
    inpainted: np.ndarray
    points: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    texel_m: float
    n_walls: int
    scan_names: list
    gains: np.ndarray
    atlas: dict
    metrics: dict

    @property
    def floor_part(self) -> int:
        return self.n_walls

    @property
    def ceiling_part(self) -> int:
        return self.n_walls + 1


def _say(progress, line: str) -> None:
    if progress:
        progress(line)


def _nearest_fill(image: np.ndarray, known: np.ndarray, max_px: float | None = None) -> np.ndarray:
    """``image`` with every unknown pixel (within ``max_px`` of a known one) taking the nearest
    known pixel's value."""
    from scipy.ndimage import distance_transform_edt
    if known.all() or not known.any():
        return image
    dt, (ri, ci) = distance_transform_edt(~known, return_indices=True)
    out = image[ri, ci]
    if max_px is not None:
        far = dt > max_px
        out[far] = image[far]
    return out


def texture_shell(scans: Sequence, room_from_base: Sequence, polygon, height: float,
                  params: ShellTextureParams = ShellTextureParams(),
                  progress: Callable[[str], None] | None = None) -> ShellTexture:
    """The textured shell of a room from its scans (module doc).

    ``scans``: :class:`~quake_addon.recon.inputs.ScanInput` (anything with ``name``, ``cloud.points``
    in its base frame, ``has_panorama`` and ``panorama``); ``room_from_base``: a 4 x 4 per scan;
    ``polygon``: the room frame (K, 2), counter-clockwise; ``height``: the ceiling (floor z = 0).
    Scans without a panorama are skipped; with none left every texel is unseen (grey).
    """
    from ..preprocess.panorama import srgb8
    from ..scene_model.shell import extruded_shell_mesh
    t0 = time.perf_counter()
    if len(scans) != len(room_from_base):
        raise ValueError(f"{len(scans)} scans but {len(room_from_base)} poses")
    polygon = np.asarray(polygon, np.float64)
    v0, f0, _, part0 = extruded_shell_mesh(polygon, 0.0, float(height))
    n_walls = len(polygon)
    atlas = make_atlas(v0, f0, part0, params)
    am = atlas_metrics(atlas, params.coplanar_deg)
    ras = rasterise_atlas(atlas)
    H, W = atlas.height, atlas.width
    P, Nrm = ras["points"], ras["normals"]
    N = len(P)
    _say(progress, f"shell texture: {params.uv_method} atlas {W} x {H} texels of {1000 * atlas.texel_m:.1f} mm, "
                   f"{am['charts']} charts, {N:,} texels on the shell, {100 * am['wasted']:.0f} % wasted")

    used = [(s, np.asarray(T, np.float64)) for s, T in zip(scans, room_from_base)
            if getattr(s, "has_panorama", False) and s.panorama is not None]
    names = [s.name for s, _ in used]
    big = np.inf
    best_key = np.full(N, big)
    best_rgb = np.zeros((N, 3), np.float32)
    best_src = np.full(N, -1, np.int64)
    best_ab = np.full(N, np.nan, np.float32)
    best_blocked = np.ones(N, bool)
    sub = np.arange(0, N, max(1, int(params.gain_subsample)))
    samp, good, cover_sub = [], [], []
    for k, (s, T) in enumerate(used):
        vw = scan_view(s, T, P, Nrm, params)
        cov = vw["covered"]
        key = vw["res"] * np.where(vw["sat"], params.saturated_penalty, 1.0) + np.where(vw["blocked"], 1e6, 0.0)
        key = np.where(cov, key, big)
        better = key < best_key
        best_key[better] = key[better]
        best_rgb[better] = vw["rgb"][better]
        best_src[better] = k
        ab = vw["alpha"] - vw["beta"]
        best_ab[better] = np.where(np.isfinite(ab[better]), ab[better], np.nan)
        best_blocked[better] = vw["blocked"][better]
        samp.append(vw["rgb"][sub])
        good.append((cov & ~vw["sat"] & vw["at_shell"])[sub])
        cover_sub.append(cov[sub])
        _say(progress, f"shell texture: {s.name}: {int(cov.sum()):,} texels covered, "
                       f"{int((cov & ~vw['blocked']).sum()):,} not blocked")
        del vw
    seen = best_src >= 0
    invalid = seen & best_blocked
    unseen = ~seen
    floor_part = n_walls
    on_floor = ras["part"] == floor_part
    overhang = np.zeros(N, bool)
    if params.overhang and used:
        clouds = [apply_transform(T, s.cloud.points) for s, T in used]
        overhang[on_floor] = overhang_mask(clouds, polygon, float(height), P[on_floor, :2], params)
        del clouds
        invalid |= overhang & seen

    # exposure equalisation: per channel (or luminance), geometric mean 1
    n_s = len(used)
    gains = np.ones((max(n_s, 0), 3))
    if n_s > 1 and params.equalise_exposure:
        if params.per_channel_gains:
            for ch in range(3):
                gains[:, ch] = exposure_gains([x[:, ch] for x in samp], good, min_common=params.gain_min_common,
                                              fallback=cover_sub)
        else:
            g = exposure_gains([x @ LUMA for x in samp], good, min_common=params.gain_min_common,
                               fallback=cover_sub)
            gains[:] = g[:, None]
        gains /= np.exp(np.mean(np.log(gains), axis=0, keepdims=True))
    del samp, good, cover_sub
    rgb = best_rgb
    if n_s:
        rgb = best_rgb / gains[np.maximum(best_src, 0)].astype(np.float32)
    rgb[unseen] = 0.0

    def img(values, fill, dtype):
        out = np.full((H, W) + np.shape(values)[1:], fill, dtype=dtype)
        out[ras["rows"], ras["cols"]] = values
        return out

    tex = img(srgb8(rgb), 0, np.uint8)
    unseen_img = img(unseen, False, bool)
    if not n_s:
        tex[unseen_img] = 128
    part_img = img(ras["part"], -1, np.int64)
    chart_img = img(ras["chart"], -1, np.int64)
    invalid_img = img(invalid, False, bool) | unseen_img
    raw = tex.copy()

    # GrabCut + Telea per chart: floor (and walls on request) refined and filled, unseen everywhere
    ip = params.inpaint
    grab_img = np.zeros((H, W), bool)
    filled_img = np.zeros((H, W), bool)
    for c in np.unique(ras["chart"]):
        dom = chart_img == c
        rr, cc = np.nonzero(dom)
        r0, r1, c0, c1 = rr.min(), rr.max() + 1, cc.min(), cc.max() + 1
        p = int(np.bincount(part_img[rr, cc]).argmax())
        refine = p == floor_part or (ip.walls and p < n_walls)
        d = dom[r0:r1, c0:c1]
        inv = (invalid_img[r0:r1, c0:c1] & d) if refine else np.zeros_like(d)
        uns = unseen_img[r0:r1, c0:c1] & d
        if not (inv.any() or uns.any()) or n_s == 0:
            continue
        out, final, grab = refine_and_inpaint(tex[r0:r1, c0:c1], inv & ~uns, uns, d, ip, atlas.texel_m,
                                              grabcut=refine)
        sl = (slice(r0, r1), slice(c0, c1))
        tex[sl][d] = out[d]
        grab_img[sl] |= grab & d
        filled_img[sl] |= final & d
    # margins: the nearest texel's colour, so that filtering does not pull in black
    inside = part_img >= 0
    tex = _nearest_fill(tex, inside, params.margin_px + 1.5)
    raw = _nearest_fill(raw, inside, params.margin_px + 1.5)

    parts = {"floor": ras["part"] == floor_part, "ceiling": ras["part"] == floor_part + 1,
             "walls": ras["part"] < n_walls}
    metrics = {"uv_method": params.uv_method, "texture_width": int(W), "texture_height": int(H),
               "texel_m": float(atlas.texel_m), "texels": int(N), "scans_used": n_s,
               "scans_skipped": len(scans) - n_s,
               "invalid_fraction": float((invalid | unseen).mean()) if N else 0.0,
               "unseen_fraction": float(unseen.mean()) if N else 0.0,
               "overhang_fraction_floor": float(overhang[on_floor].mean()) if on_floor.any() else 0.0,
               "inpainted_fraction": float(filled_img.sum() / max(N, 1))}
    for name, sel in parts.items():
        if sel.any():
            metrics[f"invalid_fraction_{name}"] = float((invalid | unseen)[sel].mean())
            metrics[f"inpainted_fraction_{name}"] = float(filled_img[ras["rows"][sel], ras["cols"][sel]].mean())
    for k, nm in enumerate(names):
        metrics[f"gain_{nm}"] = float(np.exp(np.mean(np.log(gains[k])))) if n_s else 1.0
        metrics[f"texels_from_{nm}"] = int((best_src == k).sum())
    metrics.update({f"atlas_{k}": v for k, v in am.items() if k not in ("method", "width", "height", "texel_m")})
    metrics["seconds"] = time.perf_counter() - t0
    _say(progress, f"shell texture: {100 * metrics['invalid_fraction']:.1f} % of the texels invalid "
                   f"(floor {100 * metrics.get('invalid_fraction_floor', 0):.1f} %), "
                   f"{100 * metrics['inpainted_fraction']:.1f} % inpainted, {metrics['seconds']:.1f} s")
    return ShellTexture(vertices=atlas.vertices, faces=atlas.faces, uv=atlas.uv, face_part=atlas.face_part,
                        texture=tex, texture_raw=raw, part=part_img, chart=chart_img,
                        source=img(best_src, -1, np.int64), alpha_beta=img(best_ab, np.nan, np.float32),
                        invalid_laser=invalid_img, unseen=unseen_img, invalid_grabcut=grab_img,
                        inpainted=filled_img, points=P, rows=ras["rows"], cols=ras["cols"],
                        texel_m=float(atlas.texel_m), n_walls=n_walls, scan_names=names, gains=gains,
                        atlas=am, metrics=metrics)


def write_texture_png(shell: ShellTexture, path) -> None:
    """The final texture as an 8-bit sRGB PNG, written atomically."""
    import cv2

    from ..atomic import atomic_path
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(shell.texture[:, :, ::-1])):
            raise OSError(f"cannot write {path}")


def _part_box(shell: ShellTexture, part: int):
    rr, cc = np.nonzero(shell.part == part)
    if not len(rr):
        return None
    return slice(rr.min(), rr.max() + 1), slice(cc.min(), cc.max() + 1)


def plot_shell(shell: ShellTexture, path) -> None:
    """PNG for people: the texture atlas; the floor before and after inpainting; the floor's masks
    (valid, laser-invalid, GrabCut's changes, dilation and unseen); |α − β| of the chosen view
    (Fig. 3.43); the scan every texel's colour comes from."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from ..atomic import atomic_path

    fig = plt.figure(figsize=(20, 10))
    gs = fig.add_gridspec(2, 5)
    ax = fig.add_subplot(gs[:, 0:2])
    ax.imshow(shell.texture, interpolation="nearest")
    m = shell.metrics
    ax.set_title(f"atlas ({m.get('uv_method')}) {shell.texture.shape[1]} x {shell.texture.shape[0]}, "
                 f"{1000 * shell.texel_m:.0f} mm texels, {100 * m.get('invalid_fraction', 0):.1f} % invalid, "
                 f"{100 * m.get('inpainted_fraction', 0):.1f} % inpainted")
    ax.axis("off")
    axes = [fig.add_subplot(gs[r, c]) for r in (0, 1) for c in (2, 3, 4)]
    box = _part_box(shell, shell.floor_part)
    if box is not None:
        dom = shell.part[box] == shell.floor_part
        axes[0].imshow(shell.texture_raw[box], interpolation="nearest")
        axes[0].set_title("floor: composite of the panoramas")
        axes[1].imshow(shell.texture[box], interpolation="nearest")
        axes[1].set_title("floor: inpainted")
        code = np.zeros(dom.shape, np.int64)
        code[dom] = 1
        lz, gc, fi = shell.invalid_laser[box] & dom, shell.invalid_grabcut[box] & dom, shell.inpainted[box] & dom
        code[fi] = 5
        code[lz & ~gc] = 2
        code[gc & ~lz] = 3
        code[lz & gc] = 4
        cmap = ListedColormap(["white", "tab:green", "tab:orange", "tab:blue", "tab:red", "gold"])
        axes[3].imshow(code, cmap=cmap, vmin=-0.5, vmax=5.5, interpolation="nearest")
        axes[3].set_title("mask: green valid, red invalid (laser and GrabCut),\norange laser only, blue GrabCut only, "
                          "gold dilation / unseen / islands", fontsize=8)
        ab = np.where(dom, np.abs(shell.alpha_beta[box]), np.nan)
        im = axes[4].imshow(np.minimum(ab, 0.5), cmap="magma", vmin=0, vmax=0.5, interpolation="nearest")
        fig.colorbar(im, ax=axes[4], fraction=0.03, label="m")
        axes[4].set_title("floor: |α − β| of the chosen view (Fig. 3.43)")
        n = max(len(shell.scan_names), 1)
        src = np.where(dom, shell.source[box], -1).astype(float)
        src[src < 0] = np.nan
        im = axes[2].imshow(src, cmap="tab20" if n > 10 else "tab10", vmin=-0.5, vmax=(20 if n > 10 else 10) - 0.5,
                            interpolation="nearest")
        axes[2].set_title("floor: source scan of each texel")
    lines = [f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}" for k, v in m.items()
             if not k.startswith(("gain_", "texels_from_"))]
    axes[5].text(0, 1, "\n".join(lines[:30]), va="top", family="monospace", fontsize=7)
    for a in axes:
        a.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
