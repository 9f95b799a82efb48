"""Invalid floor regions and their synthesis (thesis 3.3.7, Fig. 3.42-3.45).

A panorama projected onto the shell paints every piece of furniture that stands between the
camera and the floor onto the floor ("distorted furnitures", Fig. 3.41).  The thesis finds those
*invalid* texels by comparing, per texel, the distance α the laser measured along the ray with the
distance β to the shell point (Fig. 3.42-3.43: |α − β| large), refines the mask with GrabCut [45]
(Fig. 3.44) because the laser mask is wrong in three ways — the camera and the LRF sit apart, thin
objects (chair legs, cables) are missed, shadows are no distance step — and fills the refined
region by inpainting [46] (Telea; Fig. 3.45).

Here the laser mask comes from the composite of :mod:`.shell_texture`: a texel is invalid when
every scan whose camera covers it has its view blocked (α < β − tol), i.e. no scan sees the floor
itself there, or (``ShellTextureParams.overhang``) when the laser measured furniture above it;
texels no camera covers at all (the polar cap straight below a lone scanner) are
filled too but take no part in GrabCut.  :func:`refine_and_inpaint`, per chart:

1. :func:`grabcut_refine` (with ``grabcut``): the laser mask's invalid texels grown by ``band_m``
   form connected regions; each region (cropped with a ``band_m`` border) gets its own GrabCut
   (``cv2.grabCut``, ``GC_INIT_WITH_MASK``, ``grabcut_iterations`` rounds; local colour models:
   the floor's colour varies across a room): definite foreground the invalid texels farther than
   ``band_m`` inside the mask, probable foreground the rest of it, probable background the valid
   texels within ``band_m`` of it, definite background everything else.  GrabCut can therefore
   move the boundary by at most ``band_m`` either way.  Texels outside the chart (or unseen) take
   the nearest valid texel's colour for GrabCut, so they add nothing foreign to either colour
   model.  Regions with fewer than ``min_class_px`` texels of either class keep the laser mask.
   OpenCV's random generator is seeded per region, so the result does not depend on what ran
   before.
2. Islands of valid texels enclosed by the refined mask, smaller than ``island_m2``
   (:func:`fill_islands`: floor glimpsed between chair legs, or texels GrabCut gave back to the
   floor inside a region), join it: Telea would otherwise spread their colours, often furniture's,
   over the whole hole.  Then the mask is dilated by ``dilate_m`` (the camera/LRF offset, the blur
   of the panorama, the penumbra at an object's foot).
3. ``cv2.inpaint`` with ``INPAINT_TELEA`` and a neighbourhood of ``radius_m`` fills it (and the
   unseen texels); texels outside the chart are masked as well, so only the chart's own valid
   texels feed the fill.

Parameters (:class:`InpaintParams`, defaults in brackets): ``grabcut`` [True],
``grabcut_iterations`` [4], ``band_m`` [0.1], ``min_class_px`` [50], ``dilate_m`` [0.02],
``radius_m`` [0.05], ``island_m2`` [0.1], ``walls`` [True] (refine and fill the walls' invalid
texels as well, where furniture standing against a wall has left its image — it would stay on
the wall when the furniture falls; off, as in the thesis: the walls keep the best view's colour
and only their unseen texels are filled).  The ceiling is never refined: what hangs from it is a
lamp, which the light detector needs to see.

Images are (h, w, 3) uint8 sRGB (what GrabCut and Telea take); masks (h, w) bool; ``texel_m``
converts the metric parameters to texels.
"""
from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["InpaintParams", "grabcut_refine", "fill_islands", "refine_and_inpaint"]


@dataclasses.dataclass(frozen=True)
class InpaintParams:
    grabcut: bool = True
    grabcut_iterations: int = 4
    band_m: float = 0.1
    min_class_px: int = 50
    dilate_m: float = 0.02
    radius_m: float = 0.05
    island_m2: float = 0.1
    walls: bool = True


def _disk(r: int) -> np.ndarray:
    import cv2
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _px(metres: float, texel_m: float) -> int:
    return max(0, int(round(float(metres) / float(texel_m))))


def _fill_from(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """``image`` with the pixels outside ``known`` replaced by the nearest known pixel's colour."""
    from scipy.ndimage import distance_transform_edt
    if known.all() or not known.any():
        return image.copy()
    _, (ri, ci) = distance_transform_edt(~known, return_indices=True)
    return image[ri, ci]


def grabcut_refine(image: np.ndarray, invalid: np.ndarray, domain: np.ndarray, params: InpaintParams,
                   texel_m: float, exclude: np.ndarray | None = None) -> np.ndarray:
    """The laser mask ``invalid`` refined by GrabCut within ``band_m`` of its boundary (module doc).

    ``domain``: the chart's texels; ``exclude``: texels that take no part (unseen).  Returns the
    refined mask (bool, inside ``domain``).
    """
    import cv2
    inv = np.asarray(invalid, bool) & domain
    if not inv.any():
        return inv
    exclude = np.zeros_like(inv) if exclude is None else (np.asarray(exclude, bool) & domain)
    valid = domain & ~inv & ~exclude
    if not valid.any():
        return inv
    img = np.array(image, dtype=np.uint8)
    other = ~(valid | inv)
    img[other] = _fill_from(img, valid)[other]
    band = max(1, _px(params.band_m, texel_m))
    grow = cv2.dilate(inv.astype(np.uint8), _disk(band)).astype(bool) & domain & ~exclude
    deep = cv2.erode(inv.astype(np.uint8), _disk(band), borderValue=1).astype(bool) & inv
    role = np.full(inv.shape, cv2.GC_BGD, np.uint8)
    role[grow & ~inv] = cv2.GC_PR_BGD
    role[inv] = cv2.GC_PR_FGD
    role[deep] = cv2.GC_FGD
    n_lab, lab = cv2.connectedComponents(grow.astype(np.uint8), connectivity=8)
    out = inv.copy()
    h, w = inv.shape
    for k in range(1, n_lab):
        rr, cc = np.nonzero(lab == k)
        r0, r1 = max(rr.min() - band, 0), min(rr.max() + band + 1, h)
        c0, c1 = max(cc.min() - band, 0), min(cc.max() + band + 1, w)
        gc = role[r0:r1, c0:c1].copy()
        fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        if fg.sum() < params.min_class_px or (~fg).sum() < params.min_class_px:
            continue
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(k)                   # GrabCut's k-means starts from OpenCV's global RNG
        try:
            cv2.grabCut(np.ascontiguousarray(img[r0:r1, c0:c1]), gc, None, bgd, fgd,
                        int(params.grabcut_iterations), cv2.GC_INIT_WITH_MASK)
        except cv2.error:                   # degenerate colour models: keep the laser mask
            continue
        sel = lab[r0:r1, c0:c1] == k
        res = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        out[r0:r1, c0:c1][sel] = res[sel]
    return out & domain


def fill_islands(mask: np.ndarray, domain: np.ndarray, max_px: float) -> np.ndarray:
    """``mask`` with every island of non-mask texels of ``domain`` that lies inside the mask (does not
    touch the image border nor a texel outside ``domain``) and has fewer than ``max_px`` texels
    added to it."""
    import cv2
    free = (domain & ~mask).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(free, connectivity=4)
    if n <= 1:
        return mask
    h, w = mask.shape
    outside = np.pad(~domain, 1, constant_values=True)
    near_out = cv2.dilate(outside.astype(np.uint8), np.ones((3, 3), np.uint8))[1:-1, 1:-1].astype(bool)
    touching = np.zeros(n, bool)
    touching[np.unique(lab[near_out & (lab > 0)])] = True
    small = stats[:, cv2.CC_STAT_AREA] < max_px
    fill = small & ~touching
    fill[0] = False
    return mask | fill[lab]


def refine_and_inpaint(image: np.ndarray, invalid: np.ndarray, unseen: np.ndarray, domain: np.ndarray,
                       params: InpaintParams, texel_m: float, *, grabcut: bool = True):
    """Refine (GrabCut), dilate and fill (Telea) the invalid texels of one chart (module doc).

    ``image`` (h, w, 3) uint8; ``invalid``: the laser mask; ``unseen``: texels no camera covers
    (filled, not refined); ``domain``: the chart's texels.  ``grabcut=False`` skips the refinement
    and the dilation (the unseen texels alone are then filled).  Returns (filled image,
    the filled mask, the refined mask before dilation).
    """
    import cv2
    domain = np.asarray(domain, bool)
    inv = np.asarray(invalid, bool) & domain
    uns = np.asarray(unseen, bool) & domain
    if grabcut:
        grab = grabcut_refine(image, inv, domain, params, texel_m, exclude=uns) if params.grabcut else inv
        grab = fill_islands(grab, domain & ~uns, params.island_m2 / (texel_m * texel_m))
        r = _px(params.dilate_m, texel_m)
        dil = cv2.dilate(grab.astype(np.uint8), _disk(r)).astype(bool) if r > 0 and grab.any() else grab
        final = (dil | uns) & domain
    else:
        grab = np.zeros_like(inv)
        final = uns.copy()
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    if not final.any():
        return out, final, grab
    hole = final | ~domain
    if hole.all():
        return out, final, grab
    radius = max(1, _px(params.radius_m, texel_m))
    filled = cv2.inpaint(out, hole.astype(np.uint8), radius, cv2.INPAINT_TELEA)
    out[final] = filled[final]
    return out, final, grab
