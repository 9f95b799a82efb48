"""Textured shell and floor inpainting (thesis 3.3.7, Appendix A: ``quake_addon.recon.shell_texture``,
``quake_addon.recon.floor_inpainting``).

Input: the small preprocessed session of the tiny room with three spots (``recon_fixtures``: a
desk with a vase on it and a box on the floor), reconstructed up to the room frame by the
pipeline.  The texture is measured against the virtual room's truth (only here, never in the
modules): every texel is mapped into the world by ``evaluation.frame_alignment``, the surface's
albedo and irradiance there are ray-cast (:func:`shell_truth`), and a floor texel's colour is
called a *furniture colour* when it is farther from the floor's expected colour than the floor's own
reproduction noise and closer to some furniture material (:func:`furniture_colour`).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from recon_fixtures import recon_clouds
from session_fixtures import session_cache_root
from quake_addon.geometry import apply_transform, transform_normals
from quake_addon.recon.evaluation_shell import (cielab, fit_exposure, furniture_colour, furniture_materials,
                                                 part_measure, recon_inputs, shell_truth, srgb_decode, world_truth)
from quake_addon.recon.floor_inpainting import InpaintParams, grabcut_refine, refine_and_inpaint
from quake_addon.recon.inputs import load_scan_inputs
from quake_addon.recon.panorama_views import exposure_gains, view_resolution
from quake_addon.recon.shell_texture import (ShellTextureParams, _skyline_pack, atlas_metrics, make_atlas,
                                             planar_charts, plot_shell, rasterise_atlas, texture_shell,
                                             write_texture_png)
from quake_addon.scene_model.shell import extruded_shell_mesh


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def tiny3(request):
    return recon_clouds(session_cache_root(request))


@pytest.fixture(scope="module")
def textured(tiny3, tmp_path_factory):
    from quake_addon.recon.pipeline import reconstruct
    session, clouds = tiny3
    out = tmp_path_factory.mktemp("shell") / "scene"
    reconstruct([clouds], out, until="frame", progress=None)
    scans, poses, polygon, height = recon_inputs(out, clouds)
    lines = []
    st = texture_shell(scans, poses, polygon, height, ShellTextureParams(), progress=lines.append)
    room, X, cams = world_truth(st, scans, poses, clouds, session / "room.json")
    truth = shell_truth(st, room, X, cams)
    return {"st": st, "room": room, "X": X, "truth": truth, "lines": lines, "polygon": polygon, "height": height,
            "scans": scans, "poses": poses}


# ------------------------------------------------------------------------------------------ atlas
def _l_room():
    return np.array([[0, 0], [6, 0], [6, 3], [2.5, 3], [2.5, 1.2], [0, 1.2]], float)


def test_planar_charts_are_the_flat_parts():
    poly = _l_room()
    v, f, _, part = extruded_shell_mesh(poly, 0.0, 2.4)
    chart = planar_charts(v, f)
    assert len(np.unique(chart)) == len(poly) + 2                  # one per wall, floor, ceiling
    for p in np.unique(part):
        assert len(np.unique(chart[part == p])) == 1


def test_skyline_pack_disjoint_and_inside():
    rng = np.random.default_rng(3)
    sizes = [tuple(int(x) for x in rng.integers(3, 40, 2)) for _ in range(25)]
    side = int(math.ceil(math.sqrt(sum(w * h for w, h in sizes)) * 1.4))
    pos = _skyline_pack(sizes, side, True)
    assert pos is not None
    occ = np.zeros((side, side), int)
    for (w, h), (x, y, rot) in zip(sizes, pos):
        if rot:
            w, h = h, w
        assert 0 <= x and x + w <= side and 0 <= y and y + h <= side
        occ[y:y + h, x:x + w] += 1
    assert occ.max() == 1
    assert _skyline_pack([(10, 10)], 9, True) is None


@pytest.mark.parametrize("method", ["planar", "xatlas"])
def test_atlas_uvs_in_unit_square_and_charts_disjoint(method):
    poly = _l_room()
    v, f, _, part = extruded_shell_mesh(poly, 0.0, 2.4)
    p = ShellTextureParams(uv_method=method, texel_m=0.02)
    atlas = make_atlas(v, f, part, p)
    assert atlas.uv.min() >= 0.0 and atlas.uv.max() <= 1.0
    assert len(atlas.faces) == len(f) and np.array_equal(atlas.face_part, part)
    ras = rasterise_atlas(atlas)
    # every face keeps its 3-D points: the texel points lie on their part's plane
    P = ras["points"]
    assert np.allclose(P[ras["part"] == len(poly), 2], 0.0) and np.allclose(P[ras["part"] == len(poly) + 1, 2], 2.4)
    m = atlas_metrics(atlas)
    area = 2 * abs(0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])) \
        + 2.4 * np.sum(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1))
    assert len(P) * atlas.texel_m ** 2 == pytest.approx(area, rel=0.05)
    if method == "planar":
        assert m["charts"] == len(poly) + 2 and m["flat_seams"] == 0
        assert m["stretch_max"] == pytest.approx(1.0) and m["density_spread"] == pytest.approx(1.0)
        assert atlas.width == atlas.height and atlas.texel_m == 0.02
        # Appendix A: the charts' boxes (with their margins) do not overlap
        occ = np.zeros((atlas.height, atlas.width), int)
        for c in atlas.charts:
            occ[c["y"]:c["y"] + c["h"], c["x"]:c["x"] + c["w"]] += 1
        assert occ.max() == 1
        # texels of different charts are at least two margins apart
        from scipy.ndimage import distance_transform_edt
        for c in np.unique(ras["chart"]):
            mine = np.zeros(occ.shape, bool)
            mine[ras["rows"][ras["chart"] == c], ras["cols"][ras["chart"] == c]] = True
            others = (ras["face"] >= 0) & ~mine
            assert distance_transform_edt(~mine)[others].min() >= 2 * p.margin_px
    else:
        assert m["stretch_max"] < 1.05


def test_texel_cap_grows_the_texel():
    poly = _l_room()
    v, f, _, part = extruded_shell_mesh(poly, 0.0, 2.4)
    atlas = make_atlas(v, f, part, ShellTextureParams(texel_m=0.005, max_size=512))
    assert atlas.width <= 512 and atlas.texel_m > 0.005


def test_view_resolution_is_eq_3_15_on_the_ceiling():
    from quake_addon.recon.ceiling_lights import ceiling_resolution
    s = np.array([1.0, 2.0, 1.0])
    p = np.array([[0.3, 1.0, 2.4], [2.0, 3.5, 2.4], [1.0, 2.0, 2.4]])
    r = view_resolution(s, p, np.tile([0, 0, -1.0], (3, 1)), 512)
    assert np.allclose(r, ceiling_resolution(s, p, 512))
    assert np.isinf(view_resolution(s, p[:1], np.array([[0, 0, 1.0]]), 512)).all()   # facing away


def test_exposure_gains_recover_ratios():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.1, 1.0, 5000)
    true = np.array([1.0, 2.0, 0.5])
    vals = [base * g * rng.lognormal(0, 0.02, base.size) for g in true]
    good = [np.ones(base.size, bool), base > 0.3, base < 0.8]
    g = exposure_gains(vals, good)
    assert np.allclose(g / g[0], true / true[0], rtol=0.02)


def test_grabcut_refine_and_telea_fill():
    rng = np.random.default_rng(1)
    img = np.clip(rng.normal(150, 4, (120, 160, 3)), 0, 255).astype(np.uint8)
    img[40:80, 50:100] = (40, 60, 200)                          # a blue "box" image on a grey floor
    truth = np.zeros((120, 160), bool)
    truth[40:80, 50:100] = True
    laser = np.zeros_like(truth)
    laser[44:80, 54:100] = True                                  # the laser mask, 4 px off
    dom = np.ones_like(truth)
    p = InpaintParams(band_m=0.08, dilate_m=0.0)
    ref = grabcut_refine(img, laser, dom, p, 0.01)
    assert (ref ^ truth).sum() < 0.3 * (laser ^ truth).sum()
    out, final, _ = refine_and_inpaint(img, laser, np.zeros_like(truth), dom, p, 0.01)
    assert final[truth].all()
    assert np.abs(out[truth].astype(float) - 150).max() < 25    # filled with the floor's grey


# ------------------------------------------------------------------------------------------ the room
def test_texture_shape_and_masks(textured, tmp_path):
    st = textured["st"]
    H, W = st.texture.shape[:2]
    assert st.texture.dtype == np.uint8 and st.texture.shape[2] == 3
    assert st.uv.min() >= 0 and st.uv.max() <= 1 and len(st.uv) == len(st.vertices)
    for a in (st.part, st.source, st.invalid_laser, st.invalid_grabcut, st.inpainted, st.alpha_beta):
        assert a.shape == (H, W)
    assert set(np.unique(st.source)) <= {-1, 0, 1, 2}
    m = st.metrics
    assert m["texels"] == len(st.points) and m["seconds"] > 0 and 0 < m["invalid_fraction"] < 0.5
    assert m["unseen_fraction"] < 0.01
    assert 0.0 < m["inpainted_fraction_walls"] < 0.2
    assert m["inpainted_fraction_ceiling"] == 0.0
    assert any("invalid" in line for line in textured["lines"])
    png = tmp_path / "plot.png"
    plot_shell(st, png)
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 20_000
    tex = tmp_path / "tex.png"
    write_texture_png(st, tex)
    import cv2
    back = cv2.imread(str(tex))[:, :, ::-1]
    assert np.array_equal(back, st.texture)


def test_wall_and_floor_colours_match_materials(textured):
    st, tr = textured["st"], textured["truth"]
    k = fit_exposure(st, tr, range(st.n_walls + 1))
    c = srgb_decode(st.texture[st.rows, st.cols])
    pred = k * tr["albedo"] * tr["E"] / math.pi
    ref = tr["free"] & tr["hit_shell"] & ~tr["source_furniture"] & ~tr["inpainted"]
    for name, sel in (("floor", tr["part"] == st.floor_part), ("walls", tr["part"] < st.n_walls)):
        s = sel & ref
        ratio = np.median(c[s], axis=0) / np.median(pred[s], axis=0)
        assert np.all(np.abs(ratio - 1) < 0.12), (name, ratio)
        # and per texel: CIELAB difference to the expected colour
        d = np.linalg.norm(cielab(c[s]) - cielab(pred[s]), axis=1)
        assert np.median(d) < 6, (name, np.median(d))


def test_floor_under_the_desk_invalid_and_inpainted(textured):
    st, tr, room = textured["st"], textured["truth"], textured["room"]
    fl = tr["part"] == st.floor_part
    desk = room.object_by_id("desk_1")
    lo, hi = desk.world_bounds()
    q = tr["q"]
    under = (fl & (q[:, 0] > lo[0] + 0.05) & (q[:, 0] < hi[0] - 0.05) & (q[:, 1] > lo[1] + 0.05)
             & (q[:, 1] < hi[1] - 0.05))
    assert under.sum() > 1000
    assert st.invalid_laser[st.rows[under], st.cols[under]].mean() > 0.9
    assert tr["inpainted"][under].mean() > 0.95
    k = fit_exposure(st, tr, [st.floor_part])
    m = part_measure(st, tr, room, k)
    assert m["colour_raw_near"] > 0.05                            # the raw projection does show furniture
    # no more furniture colour left than the measure finds on floor far from any furniture (its noise)
    assert m["colour_final_near"] < 0.03 and m["colour_final"] < m["colour_reference"] + 0.01
    assert m["geometric_kept"] < 0.005


def test_a_black_texture_leaves_the_floor_measure_undefined_not_zero(textured):
    # a room without lamps photographs black: no texel to fit the exposure on, so the furniture
    # colour fraction is not measured (the bedroom reported 0.0 % from a median of nothing)
    st, tr = textured["st"], textured["truth"]
    dark = dataclasses.replace(st, texture=np.zeros_like(st.texture))
    assert fit_exposure(dark, tr, [st.floor_part]) is None
    assert fit_exposure(st, tr, [st.floor_part]) is not None


def test_box_image_removed_from_the_floor(textured):
    st, tr = textured["st"], textured["truth"]
    box = textured["room"].object_by_id("box_1")
    lo, hi = box.world_bounds()
    q = tr["q"]
    fl = tr["part"] == st.floor_part
    around = fl & tr["free"] & (q[:, 0] > lo[0] - 0.6) & (q[:, 0] < hi[0] + 0.6) & (q[:, 1] > lo[1] - 0.6) \
        & (q[:, 1] < hi[1] + 0.6)
    shows_box = np.zeros(len(q), bool)
    # texels whose colour (before inpainting) came from a ray that meets the box
    shows_box[around] = tr["source_furniture"][around]
    assert shows_box.sum() > 200                                  # the projection painted the box there
    assert tr["inpainted"][shows_box].mean() > 0.97
    furn = [tuple(p.material.rgb) for p in box.parts]
    k = fit_exposure(st, tr, [st.floor_part])
    col, _ = furniture_colour(st.texture[st.rows[around], st.cols[around]], tr["albedo"][around], tr["E"][around],
                              tr["E_open"][around], k, furn, tau=12.0)
    assert col.mean() < 0.03


def test_walls_behind_furniture_inpainted_only_with_the_option(textured, tiny3):
    """The desk stands against a wall: its image on the wall behind it is removed with
    ``inpaint.walls`` (default) and kept without (the thesis)."""
    st, tr, room = textured["st"], textured["truth"], textured["room"]
    walls = range(st.n_walls)
    k = fit_exposure(st, tr, walls)
    on = part_measure(st, tr, room, k, walls)
    assert on["occluded_texels"] > 2000
    assert on["occluded_colour_raw"] > 0.2 and on["occluded_colour_final"] < min(0.15, on["occluded_colour_raw"] / 3)
    assert on["colour_final"] < on["colour_reference"] + 0.01
    scans = textured["scans"]
    p = ShellTextureParams()
    off = texture_shell(scans, textured["poses"], textured["polygon"], textured["height"],
                        dataclasses.replace(p, inpaint=dataclasses.replace(p.inpaint, walls=False)))
    assert off.metrics["inpainted_fraction_walls"] == 0.0
    assert np.array_equal(off.texture[st.part == st.floor_part], st.texture[st.part == st.floor_part])
    wall = np.isin(tr["part"], list(walls))
    assert np.array_equal(off.texture[st.rows[wall], st.cols[wall]], off.texture_raw[st.rows[wall], st.cols[wall]])
