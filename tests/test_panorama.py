"""Panorama stitching (thesis 3.2.2): servo-angle warp, cos⁴ vignetting, Eq. 3.1-3.3, metrics.

The rendered tests use one full-resolution spot of the tiny virtual room (72 frames, 1280 x 1024,
every 5°) written straight with the sensor models (``session_fixtures``), cached between runs;
the unit tests use synthetic frames on a reduced-size sensor.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from camera_fixtures import white_box
from session_fixtures import FULL_TINY, cached_session, scaled_calibration, session_cache_root
from quake_addon.scanner.calibration import default_calibration, ray_angles
from quake_addon.preprocess import filter_ranges_mm, grid_points
from quake_addon.preprocess.evaluation import truth_equirect
from quake_addon.preprocess.panorama import (PanoramaParams, blend_weights, colour_error, devignette, distance_image,
                                             equirect_angles, equirect_pixel, fill_uncovered, gaussian_weights,
                                             panorama_centre, parallax_misregistration, sample_panorama,
                                             solve_colour_multipliers, srgb8, stitch_panorama)
from quake_addon.preprocess.range_geometry import equirect_directions
from quake_addon.scanner.sensors.camera_model import CameraModelParams, WideAngleCamera, srgb_encode
from quake_addon.scanner.session import ScanSession, load_spot


# ------------------------------------------------------------------------- rendered session
@pytest.fixture(scope="module")
def rendered(request):
    """The full-resolution spot, stitched without and with the depth-aware warp, and its truth."""
    from quake_addon.scanner.world import build_room, load_room_spec
    from quake_addon.scanner.world.generator import ScanSpot

    path = cached_session(session_cache_root(request), **FULL_TINY)
    cal = ScanSession.open(path).calibration()
    scan = load_spot(path, "spot_00")
    filt = filter_ranges_mm(scan.ranges_mm, scan.intensity, intensity_sigma=1100.0, wrap_rows=True)
    P, valid = grid_points(filt, np.radians(scan.head_angle_deg))
    dist = distance_image(P, valid, panorama_centre(cal))
    plain = stitch_panorama(scan.frames, cal, keep_uncompensated=True)
    aware = stitch_panorama(scan.frames, cal, distance=dist, keep_uncompensated=True)
    pt = scan.meta["pose_truth"]
    room = build_room(load_room_spec(path / "room.json"))
    truth = truth_equirect(room, ScanSpot("spot_00", tuple(pt["location"]), pt["yaw"], pt["tilt_roll"],
                                          pt["tilt_pitch"]), cal, plain.height)
    return {"cal": cal, "scan": scan, "plain": plain, "aware": aware, "truth": truth, "distance": dist}


def test_equirect_size_and_coverage(rendered):
    for pano in (rendered["plain"], rendered["aware"]):
        assert pano.linear.shape == (1024, 2048, 3) and pano.linear.dtype == np.float32
        assert pano.width == 2 * pano.height
        assert pano.coverage.shape == (1024, 2048)
        img = pano.srgb8()
        assert img.shape == (1024, 2048, 3) and img.dtype == np.uint8
        lo, hi = pano.summary()["coverage_elevation_deg"]
        print(f"coverage {lo:.1f}..{hi:.1f} deg (depth-aware {pano.depth_aware})")
        assert lo <= -60.0 and hi >= 60.0                     # "except polar regions"
        _, el = equirect_directions(2048, 1024)
        # nothing beyond the vignetting cut-off plus the parallax margin is covered
        assert not pano.coverage[np.abs(np.degrees(el)) > 80].any()
        assert (pano.linear[~pano.coverage] == 0).all()


def test_seam_visibility_drops_after_compensation(rendered):
    for pano in (rendered["plain"], rendered["aware"]):
        print(f"seam visibility {pano.seam_before:.4f} -> {pano.seam_after:.4f} "
              f"(x{pano.seam_before / pano.seam_after:.0f}, depth-aware {pano.depth_aware})")
        assert pano.seam_before > 0.01                        # AE/AWB bands are there to begin with
        assert pano.seam_before >= 5.0 * pano.seam_after      # and compensation removes them
        assert pano.seam_after < 0.003
        assert len(pano.pairs) == 72 and tuple(pano.pairs[-1]) == (71, 0)   # the wrap pair is in


def test_alpha_tracks_exposure_and_gains(rendered):
    pano = rendered["aware"]
    inv = 1.0 / (pano.frame_exposure[:, None] * pano.frame_wb_gains)
    for c in range(3):
        r = np.corrcoef(pano.alpha[:, c], inv[:, c])[0, 1]
        print(f"channel {c}: r(alpha, 1/(e g)) = {r:.5f}")
        assert r > 0.9
        # the normalisation fixes the scale: alpha = (1/(e g)) / geometric mean, closely
        ref = inv[:, c] / np.exp(np.log(inv[:, c]).mean())
        assert np.abs(np.log(pano.alpha[:, c] / ref)).max() < 0.02
    assert np.abs(np.log(pano.alpha).sum(axis=0)).max() < 1e-9           # Π α = 1
    assert pano.alpha_residual.max() < 0.005 and np.all(pano.alpha_residual > 0)


def test_colour_error_against_truth(rendered):
    truth = rendered["truth"]
    out = {}
    for name in ("plain", "aware"):
        pano = rendered[name]
        mask = pano.coverage & ~pano.saturated & ~truth["emissive"] & np.isfinite(truth["distance"])
        after = colour_error(pano.linear, truth["radiance"], mask)
        before = colour_error(pano.linear_uncompensated, truth["radiance"], mask)
        out[name] = (before, after)
        print(f"{name}: colour error before {before['nmae']:.4f} after {after['nmae']:.4f} "
              f"(sRGB MAE {before['srgb_mae']:.2f} -> {after['srgb_mae']:.2f} levels, n {after['n']})")
        assert after["n"] > 1_000_000
        assert after["nmae"] < 0.6 * before["nmae"]
    assert out["aware"][1]["nmae"] < 0.04
    assert out["plain"][1]["nmae"] < 0.10
    assert out["aware"][1]["nmae"] < 0.6 * out["plain"][1]["nmae"]    # parallax correction shows
    # bare albedo would count shading as error: the radiance truth is the fair one
    pano = rendered["aware"]
    mask = pano.coverage & ~pano.saturated & ~truth["emissive"] & np.isfinite(truth["distance"])
    assert colour_error(pano.linear, truth["albedo"], mask)["nmae"] > 3 * out["aware"][1]["nmae"]


def test_depth_aware_warp_reduces_misregistration(rendered):
    pano, cal, truth = rendered["plain"], rendered["cal"], rendered["truth"]
    without = parallax_misregistration(cal, pano.head_angles_deg, pano.height, truth["distance"])
    with_d = parallax_misregistration(cal, pano.head_angles_deg, pano.height, truth["distance"],
                                      rendered["distance"])
    print(f"misregistration direction-only mean {without['mean_px']:.2f} px p95 {without['p95_px']:.2f} px; "
          f"depth-aware mean {with_d['mean_px']:.2f} px p95 {with_d['p95_px']:.2f} px")
    assert without["mean_px"] > 2.0                      # the 5 cm offset at ~1 m: several pixels
    assert with_d["mean_px"] < 0.25 * without["mean_px"]
    assert with_d["p95_px"] < 0.25 * without["p95_px"]
    # exact depth removes it entirely
    exact = parallax_misregistration(cal, pano.head_angles_deg, pano.height, truth["distance"], truth["distance"])
    assert exact["max_deg"] < 1e-4                      # float32 inverse depth


# ------------------------------------------------------------------------------ unit tests
@pytest.fixture(scope="module")
def small_cal():
    return scaled_calibration(default_calibration(seed=0), 0.25)      # 320 x 256, same lens


def _synthetic_frames(cal, gains, angles_deg, level=0.3, vignetting=True):
    """Frames of a uniform scene of linear value ``level`` x gain_i (per channel), vignetted by cos⁴."""
    theta = ray_angles(cal)
    v = np.cos(theta) ** 4 if vignetting else np.ones_like(theta)
    frames = []
    for k, (g, a) in enumerate(zip(gains, angles_deg)):
        lin = level * np.asarray(g, dtype=float)[None, None, :] * v[..., None]
        img = np.rint(srgb_encode(lin) * 255).astype(np.uint8)
        frames.append((img, {"index": k, "head_angle_deg": float(a), "exposure": None, "wb_gains": None}))
    return frames


def test_gaussian_weights_eq_3_2_and_wrap_around():
    sigma = math.radians(2.5)
    az = np.radians([0.0, 2.5, 5.0, 359.0, 181.0])
    w = gaussian_weights(az, np.radians([0.0, 1.0]), sigma)
    assert w.shape == (2, 5)
    assert w[0, 0] == 1.0 and w[0, 1] == pytest.approx(math.exp(-1.0))      # exp(-(Δ/σ)²): σ², not 2σ²
    assert w[0, 2] == pytest.approx(math.exp(-4.0))
    assert w[1, 3] == pytest.approx(math.exp(-(2.0 / 2.5) ** 2))             # 359° is 2° from 1°
    assert w[0, 3] == pytest.approx(math.exp(-(1.0 / 2.5) ** 2))
    assert w[0, 4] == pytest.approx(math.exp(-(179.0 / 2.5) ** 2))


def test_blend_weights_sum_to_one_eq_3_1():
    centres = np.radians(np.arange(72) * 5.0 + 0.3)
    az = np.linspace(-math.pi, math.pi, 3601) + 1e-4        # (off the exact midpoints: no ties)
    bw = blend_weights(az, centres, math.radians(2.5))
    assert np.allclose(bw.sum(axis=0), 1.0)
    raw = gaussian_weights(az, centres, math.radians(2.5))
    assert np.allclose(bw, raw / raw.sum(axis=0, keepdims=True))
    # the dominant frame is the nearest one: boundaries midway between centres
    nearest = np.argmin(np.abs(np.angle(np.exp(1j * (az[None, :] - centres[:, None])))), axis=0)
    assert (np.argmax(bw, axis=0) == nearest).all()


def test_stitch_uniform_scene_is_flat(small_cal):
    """A uniform scene seen through cos⁴ vignetting: devignetting + Eq. 3.1 give a flat panorama."""
    angles = np.arange(72) * 5.0 + 0.05 * np.sin(np.arange(72))      # servo quantisation-like jitter
    frames = _synthetic_frames(small_cal, [(1, 1, 1)] * 72, angles)
    pano = stitch_panorama(frames, small_cal, height=256)
    vals = pano.linear[pano.coverage]
    # 8-bit quantisation at cos⁴(65°) = 0.03 is the only error left
    assert np.abs(vals / 0.3 - 1).max() < 0.03
    assert np.abs(np.median(vals, axis=0) / 0.3 - 1).max() < 0.005
    assert np.allclose(pano.alpha, 1.0, atol=1e-3)
    assert pano.seam_before < 2e-3
    # order of the frames does not matter
    rev = stitch_panorama(frames[::-1], small_cal, height=256)
    assert np.allclose(rev.linear, pano.linear, atol=1e-6)


def test_alpha_recovers_synthetic_gains_and_excludes_saturation(small_cal):
    rng = np.random.default_rng(4)
    gains = np.exp(rng.normal(0, 0.2, (72, 3)))
    gains /= gains.max()                                  # keep below saturation everywhere
    frames = _synthetic_frames(small_cal, gains, np.arange(72) * 5.0)
    # a saturated blob in one frame must not pull its α
    img = frames[10][0].copy()
    img[100:160, 100:220] = 255
    frames[10] = (img, frames[10][1])
    pano = stitch_panorama(frames, small_cal, height=256)
    ref = (1 / gains) / np.exp(np.log(1 / gains).mean(axis=0))
    assert np.abs(np.log(pano.alpha / ref)).max() < 0.01
    assert pano.seam_before > 0.05
    assert pano.seam_after < pano.seam_before / 10
    # compensated, the uniform scene is uniform again: the blob's clipped samples (weight x 1e-6)
    # do not show where the neighbours see the scene unclipped
    level = 0.3 * np.exp(np.log(gains).mean(axis=0))
    vals = pano.linear[pano.coverage & ~pano.saturated]
    assert np.abs(np.median(vals, axis=0) / level - 1).max() < 0.01
    assert np.percentile(np.abs(vals / level - 1), 99.9) < 0.05
    # compensate=False: α still estimated and reported, but not applied
    raw = stitch_panorama(frames, small_cal, height=256, compensate=False, keep_uncompensated=True)
    assert np.allclose(raw.alpha, pano.alpha) and raw.seam_after == raw.seam_before
    assert raw.linear_uncompensated is raw.linear
    assert np.abs(raw.linear[raw.coverage].std(axis=0) / raw.linear[raw.coverage].mean(axis=0)).min() > 0.05


def test_solve_colour_multipliers_exact_and_inconsistent():
    k = np.array([1.0, 2.0, 0.5, 4.0])
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    # frame i reads k_i · x on the same pixels: S_i = k_i, so α_i ∝ 1 / k_i
    si = np.repeat(k[pairs[:, 0], None], 3, axis=1)
    sj = np.repeat(k[pairs[:, 1], None], 3, axis=1)
    alpha, res = solve_colour_multipliers(pairs, si, sj, 4)
    assert np.allclose(alpha[:, 0], (1 / k) / np.exp(np.log(1 / k).mean()))
    assert np.allclose(np.prod(alpha, axis=0), 1.0) and np.all(res < 1e-12)
    # a loop that does not close: least squares spreads it and reports a residual
    sj2 = sj.copy()
    sj2[3] *= 1.1
    alpha2, res2 = solve_colour_multipliers(pairs, si, sj2, 4)
    assert np.allclose(np.prod(alpha2, axis=0), 1.0)
    assert np.all(res2 > 0.01)
    # a frame no pair reaches keeps α = 1 (after normalisation over the others)
    alpha3, _ = solve_colour_multipliers(pairs[:2], si[:2], sj[:2], 4)
    assert np.isfinite(alpha3).all()


def test_vignetting_removal_flattens_uniform_wall():
    cal = scaled_calibration(default_calibration(seed=0), 0.5)
    box = white_box(ambient_only=True)
    params = dataclasses.replace(CameraModelParams(), ambient_irradiance=math.pi * 0.5)   # radiance 0.4
    frame = WideAngleCamera(cal, params).capture(box, box.scan_spots[0], 0.7, 0)
    theta = np.degrees(ray_angles(cal))
    lin, valid = devignette(frame.image, cal, max_angle_deg=60.0)
    assert not valid[theta > 60.0].any() and valid[theta <= 59.9].all()
    raw = (frame.image.astype(np.float64) / 255.0)[..., 1]
    inner = valid & (theta <= 60.0)
    cv_raw = raw[inner].std() / raw[inner].mean()
    g = lin[..., 1][inner]
    cv_flat = g.std() / g.mean()
    # per ring of ray angle: the means agree after removal (the falloff was 16x at 60°)
    rings = [g[(theta[inner] >= a) & (theta[inner] < a + 10)].mean() for a in range(0, 60, 10)]
    print(f"uniform wall: CV raw {cv_raw:.3f} -> devignetted {cv_flat:.4f}; ring means {np.round(rings, 4)}")
    assert cv_raw > 0.3
    assert np.ptp(rings) / np.mean(rings) < 0.02
    assert cv_flat < 0.06                  # shot noise amplified towards 60°, no falloff left


def test_equirect_pixel_round_trip_and_sampling():
    h = 64
    theta, phi = equirect_directions(2 * h, h)
    d = np.stack([np.cos(phi)[:, None] * np.cos(theta)[None, :], np.cos(phi)[:, None] * np.sin(theta)[None, :],
                  np.broadcast_to(np.sin(phi)[:, None], (h, 2 * h))], axis=-1)
    x, y = equirect_pixel(d, h)
    dx = np.mod(x - np.arange(2 * h)[None, :] + h, 2 * h) - h          # column 0 may come back as -ε
    assert np.abs(dx).max() < 1e-9 and (x >= 0).all() and (x < 2 * h).all()
    assert np.allclose(y, np.arange(h)[:, None], atol=1e-9)
    img = (np.arange(h * 2 * h * 3) % 251).reshape(h, 2 * h, 3).astype(np.uint8)
    centre = np.array([0.1, -0.2, 0.3])
    vals, cov = sample_panorama(img, centre + 2.5 * d, centre)
    assert (vals == img).all() and cov.all()
    # between the last and the first column the lookup wraps (blends both)
    p = centre + np.array([-1.0, 1e-9, 0.0])            # azimuth ±180°: the seam of the image
    v, _ = sample_panorama(img.astype(np.float32), p, centre)
    row, f = h // 2, img.astype(np.float64)
    assert np.allclose(v, 0.25 * (f[row - 1, 0] + f[row - 1, -1] + f[row, 0] + f[row, -1]), atol=1e-3)


def test_precomputed_angles_give_the_same_lookups():
    """The texel lookups compute a direction's angles once for images of several heights: the
    same pixels and samples as from the directions, non-finite points included."""
    rng = np.random.default_rng(3)
    centre = np.array([0.2, 0.1, -0.3])
    pts = centre + rng.normal(size=(500, 3))
    pts[7] = np.nan
    rel = pts - centre
    ang = equirect_angles(rel)
    for h in (32, 720):
        for a, b in zip(equirect_pixel(rel, h), equirect_pixel(rel, h, angles=ang)):
            assert np.array_equal(a, b, equal_nan=True)
    img = (np.arange(64 * 128 * 3) % 251).reshape(64, 128, 3).astype(np.float32)
    cov = np.zeros((64, 128), bool)
    cov[10:50] = True
    plain = sample_panorama(img, pts, centre, coverage=cov)
    given = sample_panorama(img, pts, centre, coverage=cov, angles=ang)
    assert np.array_equal(plain[0], given[0]) and np.array_equal(plain[1], given[1])
    assert not given[1][7] and (given[0][7] == 0).all()


def test_fill_uncovered_and_distance_image():
    h = 32
    cov = np.zeros((h, 2 * h), bool)
    cov[8:24] = True
    img = np.zeros((h, 2 * h, 3), np.uint8)
    img[8] = 200
    img[23] = 50
    filled = fill_uncovered(img, cov)
    assert (filled[:8] == 200).all() and (filled[24:] == 50).all() and (filled[8:24] == img[8:24]).all()
    # points on a sphere of radius 2 around the centre: distance image 2 where seen
    rng = np.random.default_rng(0)
    v = rng.normal(size=(200000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    centre = np.array([0.0, 0.0, 0.06])
    D = distance_image(centre + 2.0 * v, None, centre, height=32, extend_down=False)
    assert D.shape == (32, 64)
    assert np.allclose(D[np.isfinite(D)], 2.0, atol=1e-5) and np.isfinite(D).mean() > 0.99
    # the cone below: a horizontal floor 1 m under the centre is continued from the lowest point
    up = v[v[:, 2] > -0.5]
    floor = v[v[:, 2] < -0.7]
    floor = centre + floor * (-1.0 / floor[:, 2:3])                   # on z = centre - 1
    pts = np.concatenate([centre + 2.0 * up, floor[floor[:, 2] > -10]])
    far_cone = pts[np.arctan2(pts[:, 2] - centre[2], np.hypot(pts[:, 0], pts[:, 1])) > math.radians(-55)]
    D2 = distance_image(far_cone, None, centre, height=64)
    _, phi = equirect_directions(128, 64)
    low = phi < math.radians(-60)
    expected = -1.0 / np.sin(phi[low])
    assert np.allclose(D2[low].mean(axis=1), expected, rtol=0.05)


def test_srgb8_matches_exact_curve():
    x = np.linspace(0, 1.2, 100001).astype(np.float32)
    exact = np.rint(srgb_encode(np.clip(x, 0, 1)) * 255).astype(int)
    assert np.abs(srgb8(x).astype(int) - exact).max() <= 1
    assert (srgb8(np.array([np.nan, -1.0, 2.0], np.float32)) == [0, 0, 255]).all()


def test_params_validation(small_cal):
    with pytest.raises(ValueError):
        PanoramaParams(max_angle_deg=95)
    with pytest.raises(ValueError):
        stitch_panorama([], small_cal)
    with pytest.raises(ValueError):
        stitch_panorama([(np.zeros((4, 4, 3), np.uint8), {"index": 0})], small_cal, height=64)
