"""Texture of one reconstructed object: UV atlas and kernel-weighted point colours.

Thesis 3.3.8 "Textured Mesh and Collision Shape Generation for Objects": colouring the vertices
would need too many of them for the VR frame rate, so the mesh gets a texture.  "First, UV
mapping of the mesh is calculated.  By using the inverse of UV mapping, 3D positions of each pixel
in the texture can be determined.  From these positions, pixels are colored by weighted average
color of points similar to Eq. (3.17)."  Here:

1. **Atlas**: xatlas (``xatlas.Atlas``, the library behind ``xatlas.parametrize``, whose pack
   options set the texel density and the padding) cuts the mesh into charts, flattens and packs
   them into one atlas at ``1 / texel_m`` texels per metre; when that atlas would be larger than
   ``max_size`` texels on a side the density is lowered until it fits.  xatlas splits the
   vertices along chart seams: the result's vertex ``k`` is the input's ``vertex_map[k]``.
2. **Texel positions**: every UV triangle is rasterised at texel centres (vectorised over all
   triangles' bounding boxes); a covered texel's 3-D position is the barycentric combination of
   its triangle's corners.
3. **Colours**: a covered texel takes the Gaussian-weighted mean (``exp(-r^2 / sigma^2)``, the
   kernel of Eq. 3.18) of the colours of its ``k_neighbours`` nearest points within
   ``cutoff_sigmas * sigma`` (kd-tree; a truncation of the thesis' sum over all points within
   3 sigma, which at the scanner's millimetre spacing holds hundreds of points per texel and
   changes the mean by little); a texel with no point that near (a face nobody saw, such as an
   object's bottom) takes its nearest point's colour.  Colours are averaged as they are stored
   (8-bit sRGB).
4. **Dilation**: the ``dilate_texels`` rings of texels around every chart take the mean of their
   covered neighbours, so bilinear filtering and mip-mapping never blend in the background; the
   rest of the atlas gets the object's mean colour (no black seams at any mip level).

Parameters (:class:`TextureParams`)
-----------------------------------
``texel_m`` = 0.01
    texel edge on the surface (m): half the colour kernel's sigma.  A kernel-weighted colour
    (sigma = 2 cm) holds no detail finer than about sigma, so texels of sigma / 2 sample it
    fully (5 mm texels, the scanner's point spacing at 1-2 m, are four times as many texels of
    the same picture).
``max_size`` = 2048
    largest atlas edge (texels); WebGL 2 guarantees 2048, and ~20 such textures stay within a
    headset's texture memory.
``padding`` = 4
    texels between charts in the atlas (xatlas ``PackOptions.padding``).
``dilate_texels`` = 4
    rings of texels filled around each chart (step 4).
``sigma_m`` = 0.02, ``cutoff_sigmas`` = 3.0
    the colour kernel (thesis: the same Gaussian as the mesh field, 2 cm, cut at 3 sigma).
``k_neighbours`` = 16
    points averaged per texel (step 3).

API
---
:func:`make_texture` ``(vertices, faces, points, colours, params) -> ObjectTexture``: ``uv``
(V', 2) per split vertex, bottom-left origin (the scene model's convention), ``faces`` (F, 3) into
the split vertices, ``vertex_map`` (V',) into the input vertices, ``texture`` (H, W, 3) uint8
(row 0 at the top, V = 1), ``metrics`` (seconds, texture size, coverage).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["TextureParams", "ObjectTexture", "make_texture", "atlas", "texel_positions", "dilate"]


@dataclass(frozen=True)
class TextureParams:
    """Settings of the object texture (thesis 3.3.8); see the module docstring for each one."""

    texel_m: float = 0.01
    max_size: int = 2048
    padding: int = 4
    dilate_texels: int = 4
    sigma_m: float = 0.02
    cutoff_sigmas: float = 3.0
    k_neighbours: int = 16

    def __post_init__(self):
        if not self.texel_m > 0 or not self.sigma_m > 0 or not self.cutoff_sigmas > 0:
            raise ValueError("TextureParams: texel_m, sigma_m and cutoff_sigmas must be > 0")
        if self.max_size < 16 or self.k_neighbours < 1 or self.padding < 0 or self.dilate_texels < 0:
            raise ValueError("TextureParams: max_size >= 16, k_neighbours >= 1, padding and "
                             "dilate_texels >= 0")


@dataclass
class ObjectTexture:
    """UV-mapped mesh topology and its texture (see the module docstring, API)."""

    uv: np.ndarray
    faces: np.ndarray
    vertex_map: np.ndarray
    texture: np.ndarray
    metrics: dict = field(default_factory=dict)


def atlas(vertices, faces, params: TextureParams = TextureParams()):
    """xatlas atlas of the mesh: ``(vertex_map, faces, uv_pixels (V', 2), width, height)``.

    ``uv_pixels`` are in atlas texels, x to the right and y down the image rows.
    """
    import xatlas

    from .xatlas_lifetime import new_atlas, retire

    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.uint32)
    area = float(np.sum(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)) / 2)
    tpu = 1.0 / params.texel_m
    # a packed atlas is ~70 % charts: start below the cap, shrink if xatlas still overshoots
    est = math.sqrt(max(area, 1e-12) * tpu * tpu / 0.7)
    if est > params.max_size:
        tpu *= params.max_size / est
    at = None
    for _ in range(6):
        if at is not None:
            retire(at)
        at = new_atlas()
        at.add_mesh(v, f)
        po = xatlas.PackOptions()
        po.padding = int(params.padding)
        po.texels_per_unit = float(tpu)
        po.resolution = 0
        po.bilinear = True
        po.bruteForce = False
        at.generate(pack_options=po)
        w, h = int(at.width), int(at.height)
        if max(w, h) <= params.max_size and at.atlas_count == 1:
            break
        tpu *= 0.95 * params.max_size / max(w, h, 1)
    vmap, ind, uv = at[0]
    retire(at)
    del at
    uv_px = np.asarray(uv, np.float64) * np.array([w, h], np.float64)
    return np.asarray(vmap, np.int64), np.asarray(ind, np.int64), uv_px, w, h, float(tpu)


def texel_positions(vertices, faces, uv_px, width: int, height: int):
    """Rasterise the UV triangles at texel centres.

    Returns ``(rows, cols, positions (T, 3))`` of the covered texels (a texel on a shared edge is
    listed once per triangle; the last one wins when written).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    t = uv_px[f]                                                  # (F, 3, 2)
    lo = np.floor(t.min(axis=1) - 0.5).astype(np.int64)
    hi = np.ceil(t.max(axis=1) - 0.5).astype(np.int64)
    lo = np.clip(lo, 0, [width - 1, height - 1])
    hi = np.clip(hi, 0, [width - 1, height - 1])
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    counts = nx * ny
    fid = np.repeat(np.arange(len(f)), counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    local = np.arange(counts.sum()) - start
    cx = lo[fid, 0] + local % nx[fid]
    cy = lo[fid, 1] + local // nx[fid]
    px, py = cx + 0.5, cy + 0.5
    a, b, c = t[fid, 0], t[fid, 1], t[fid, 2]
    e0, e1 = b - a, c - a
    den = e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    qx, qy = px - a[:, 0], py - a[:, 1]
    l1 = (qx * e1[:, 1] - qy * e1[:, 0]) / den
    l2 = (e0[:, 0] * qy - e0[:, 1] * qx) / den
    l0 = 1.0 - l1 - l2
    eps = -1e-6
    inside = ok & (l0 >= eps) & (l1 >= eps) & (l2 >= eps)
    fid, l0, l1, l2 = fid[inside], l0[inside], l1[inside], l2[inside]
    pos = (l0[:, None] * v[f[fid, 0]] + l1[:, None] * v[f[fid, 1]] + l2[:, None] * v[f[fid, 2]])
    return cy[inside], cx[inside], pos


def dilate(image: np.ndarray, covered: np.ndarray, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Grow the covered texels by ``rings`` rings, each new texel the mean of its covered
    8-neighbours; returns the image and the grown coverage."""
    img = image.astype(np.float64).copy()
    cov = covered.copy()
    H, W = cov.shape
    for _ in range(rings):
        acc = np.zeros_like(img)
        cnt = np.zeros((H, W))
        pad_i = np.pad(img * cov[..., None], ((1, 1), (1, 1), (0, 0)))
        pad_c = np.pad(cov.astype(np.float64), 1)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                acc += pad_i[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
                cnt += pad_c[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        grow = ~cov & (cnt > 0)
        if not grow.any():
            break
        img[grow] = acc[grow] / cnt[grow, None]
        cov = cov | grow
    return img, cov


def make_texture(vertices, faces, points, colours, params: TextureParams = TextureParams(),
                 tree: cKDTree | None = None) -> ObjectTexture:
    """UV atlas and texture of a mesh from coloured points (both in the same frame).

    ``colours``: (N, 3) uint8 (or floats 0..1) per point.  See the module docstring.
    """
    t0 = time.perf_counter()
    p = np.asarray(points, np.float64)
    col = np.asarray(colours)
    col = (col.astype(np.float64) if np.issubdtype(col.dtype, np.integer)
           else np.clip(col.astype(np.float64), 0, 1) * 255.0)[:, :3]
    vmap, f_new, uv_px, W, H, tpu = atlas(vertices, faces, params)
    t1 = time.perf_counter()
    v_new = np.asarray(vertices, np.float64)[vmap]
    rows, cols, pos = texel_positions(v_new, f_new, uv_px, W, H)
    t2 = time.perf_counter()
    tree = cKDTree(p) if tree is None else tree
    k = min(params.k_neighbours, len(p))
    cutoff = params.cutoff_sigmas * params.sigma_m
    d, idx = tree.query(pos, k=k, distance_upper_bound=cutoff, workers=-1)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    valid = np.isfinite(d)
    w = np.where(valid, np.exp(-(np.where(valid, d, 0.0) / params.sigma_m) ** 2), 0.0)
    idx_safe = np.where(valid, idx, 0)
    wsum = w.sum(axis=1)
    rgb = np.einsum("tk,tkc->tc", w, col[idx_safe]) / np.maximum(wsum, 1e-300)[:, None]
    none_near = wsum <= 0
    if none_near.any():
        _, nn = tree.query(pos[none_near], k=1, workers=-1)
        rgb[none_near] = col[nn]
    image = np.zeros((H, W, 3), np.float64)
    covered = np.zeros((H, W), bool)
    image[rows, cols] = rgb
    covered[rows, cols] = True
    t3 = time.perf_counter()
    image, grown = dilate(image, covered, params.dilate_texels)
    image[~grown] = col.mean(axis=0)
    tex = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    uv = np.column_stack([uv_px[:, 0] / W, 1.0 - uv_px[:, 1] / H])
    t4 = time.perf_counter()
    metrics = {"width": int(W), "height": int(H), "texels_per_m": tpu,
               "covered_fraction": float(covered.mean()),
               "texels_without_near_point_fraction": float(none_near.mean()) if len(none_near) else 0.0,
               "charts_vertices": int(len(vmap)),
               "seconds": {"atlas_s": round(t1 - t0, 4), "raster_s": round(t2 - t1, 4),
                           "colour_s": round(t3 - t2, 4), "dilate_s": round(t4 - t3, 4),
                           "total_s": round(t4 - t0, 4)}}
    return ObjectTexture(uv=uv, faces=f_new, vertex_map=vmap, texture=tex, metrics=metrics)
