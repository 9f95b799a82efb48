"""Calibration, wide-angle camera sensor model and camera devices (thesis 3.2.1-3.2.2)."""
from __future__ import annotations

import dataclasses
import json
import math
import time

import cv2
import numpy as np
import pytest

from camera_fixtures import ScanSpot, furnished_room, white_box
from quake_addon.errors import QuakeError
from quake_addon.geometry import rot_x, rot_y, rot_z
from quake_addon.scanner.calibration import (CalibrationError, R_HEAD_FROM_CAMERA_NOMINAL,
                                             default_calibration, load_calibration, pixel_rays, project,
                                             ray_angles, save_calibration, unproject)
from quake_addon.scanner.devices.camera import Camera, CameraError, CameraFrame, OpenCVCamera, VirtualCamera
from quake_addon.scanner.devices.errors import DeviceError
from quake_addon.scanner.sensors.camera_model import (CameraModelParams, WideAngleCamera, shadow_error,
                                                      srgb_decode, srgb_slope)

W, H = 1280, 1024


@pytest.fixture(scope="module")
def cal():
    return default_calibration(seed=0)


@pytest.fixture(scope="module")
def room():
    return furnished_room()


def _deg_from_axis(cal, u, v):
    d = unproject(cal, np.array([u, v], dtype=float))
    return math.degrees(math.acos(d[2]))


# ============================================================== calibration
def test_fitted_fisheye_field_of_view(cal):
    cx, cy = (W - 1) / 2, (H - 1) / 2
    # Outer edges of the image (pixel centres are integers, so the edge is at -0.5 / W-0.5).
    for u in (-0.5, W - 0.5):
        assert _deg_from_axis(cal, u, cy) == pytest.approx(67.5, abs=0.5)
    for v in (-0.5, H - 0.5):
        assert _deg_from_axis(cal, cx, v) == pytest.approx(53.5, abs=0.5)
    for u, v in ((-0.5, -0.5), (W - 0.5, -0.5), (-0.5, H - 0.5), (W - 0.5, H - 0.5)):
        assert _deg_from_axis(cal, u, v) == pytest.approx(82.5, abs=2.0)
    # The same from the cached pixel rays at the outermost pixel centres (half a pixel in).
    theta = np.degrees(ray_angles(cal))
    assert theta[H // 2, 0] == pytest.approx(67.5, abs=0.5)
    assert theta[0, W // 2] == pytest.approx(53.5, abs=0.5)
    assert theta[0, 0] == pytest.approx(82.5, abs=2.0)
    assert theta.min() < 0.1 and np.all(np.diff(theta[H // 2, W // 2:]) > 0)   # monotonic radially
    assert cal.camera.K[0, 0] == pytest.approx(605.0, abs=1.0) and cal.camera.D[2] == cal.camera.D[3] == 0


def test_pixel_rays_unit_cached_readonly(cal):
    r = pixel_rays(cal)
    assert r.shape == (H, W, 3) and r.dtype == np.float32
    assert np.allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-6)
    assert pixel_rays(cal) is r and cal.pixel_rays() is r
    with pytest.raises(ValueError):
        r[0, 0, 0] = 1.0
    c = r[(H - 1) // 2: (H + 1) // 2 + 1, (W - 1) // 2:(W + 1) // 2 + 1]
    assert np.all(c[..., 2] > 0.99999)                                    # the centre looks down z


@pytest.mark.parametrize("backend", ["numpy", "cv2"])
def test_project_unproject_round_trip(cal, backend):
    rng = np.random.default_rng(1)
    px = np.concatenate([rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], size=(20000, 2)),
                         [[-0.5, -0.5], [W - 0.5, H - 0.5], [0, 511.5], [639.5, 511.5]]])
    dirs = unproject(cal, px)
    back = cal.project(dirs * rng.uniform(0.3, 20.0, size=(len(dirs), 1)), backend=backend)
    assert np.abs(back - px).max() < 0.01
    # Projection of the pixel rays reproduces the pixel grid.
    grid = pixel_rays(cal)[::37, ::41].reshape(-1, 3)
    v, u = np.mgrid[0:H:37, 0:W:41]
    assert np.abs(project(cal, grid, backend=backend) - np.stack([u.ravel(), v.ravel()], 1)).max() < 0.01


def test_unproject_agrees_with_cv2_undistort(cal):
    rng = np.random.default_rng(2)
    px = rng.uniform([100, 100], [W - 100, H - 100], size=(5000, 2))
    d = unproject(cal, px)
    n = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), cal.camera.K, cal.camera.D).reshape(-1, 2)
    assert np.allclose(n, d[:, :2] / d[:, 2:], atol=1e-6)


def test_project_behind_and_outside(cal):
    pts = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.05], [0.0, 0.0, 2.0]])
    out = project(cal, pts)
    assert np.isnan(out[1]).all()                     # the centre itself has no pixel
    assert np.hypot(*(out[2] - [639.5, 511.5])) > math.hypot(640, 512)   # 87° lands off the image
    assert out[3] == pytest.approx([639.5, 511.5])
    assert np.isnan(project(cal, pts, backend="cv2")[0]).all()


def test_calibration_save_load_round_trip(cal, tmp_path):
    p = save_calibration(cal, tmp_path / "calibration.json")
    doc = json.loads(p.read_text())
    assert doc["format"] == "quake-scanner-calibration" and doc["version"] == 1
    assert set(doc) == {"format", "version", "lrf", "camera", "servo"}
    assert doc["camera"]["model"] == "fisheye" and np.array(doc["camera"]["K"]).shape == (3, 3)
    back = load_calibration(p)
    assert back.to_dict() == cal.to_dict()
    assert np.array_equal(back.camera.rotation_head_from_camera, cal.camera.rotation_head_from_camera)
    assert [f.name for f in tmp_path.iterdir()] == ["calibration.json"]      # no temporaries left
    assert default_calibration(seed=0).to_dict() == cal.to_dict()           # seeded: reproducible
    assert default_calibration(seed=1).to_dict() != cal.to_dict()


def _bad(tmp_path, mutate, name="calibration.json"):
    doc = default_calibration().to_dict()
    mutate(doc)
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    assert str(p) in str(e.value) and isinstance(e.value, QuakeError)
    return e.value


def test_calibration_errors(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nope.json")
    p = tmp_path / "broken.json"
    p.write_text('{"format": "quake-scanner-calibration",\n "version": 1,,}')
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    assert e.value.line == 2 and "JSON" in str(e.value)
    assert _bad(tmp_path, lambda d: d.update(format="other")).field == "format"
    assert _bad(tmp_path, lambda d: d.update(version=2)).field == "version"
    assert _bad(tmp_path, lambda d: d["camera"].pop("K")).field == "camera.K"
    assert _bad(tmp_path, lambda d: d["camera"].update(D=[0.1, 0.2])).field == "camera.D"
    assert _bad(tmp_path, lambda d: d["camera"].update(width="1280")).field == "camera.width"
    assert _bad(tmp_path, lambda d: d["camera"].update(model="pinhole")).field == "camera.model"
    assert _bad(tmp_path, lambda d: d["camera"]["K"][0].__setitem__(0, -5.0)).field == "camera.K"
    e = _bad(tmp_path, lambda d: d["camera"].update(rotation_head_from_camera=np.diag([1, 1, -1.0]).tolist()))
    assert e.field == "camera.rotation_head_from_camera" and "rotation" in str(e)
    assert _bad(tmp_path, lambda d: d["lrf"].update(front_step=2000)).field == "lrf.front_step"
    assert _bad(tmp_path, lambda d: d["lrf"].update(offset_m=[0, 0, 1e999])).field == "lrf.offset_m"
    assert _bad(tmp_path, lambda d: d["servo"].pop("zero_position")).field == "servo.zero_position"
    assert _bad(tmp_path, lambda d: d.pop("lrf")).field == "lrf"


def test_portrait_mount_elevation_maps_to_columns(cal):
    """Image x spans elevation (up = small x), image y spans azimuth towards head +y."""
    spot = ScanSpot("s", np.array([0.0, 0.0, 1.0]))
    r, c = cal.camera_pose_world(spot, 0.0)
    def px(elev_deg, az_deg, dist=50.0):
        e, a = math.radians(elev_deg), math.radians(az_deg)
        p = spot.location + dist * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        return project(cal, ((p - c) @ r))[0]
    centre = px(0, 0)
    assert np.hypot(*(centre - [639.5, 511.5])) < 6          # 0.3° mount error ≈ 3 px
    cols = [px(e, 0)[0] for e in range(-60, 61, 10)]
    assert np.all(np.diff(cols) < 0)                         # higher elevation -> smaller column
    assert px(60, 0)[0] < 100 and px(-60, 0)[0] > W - 100    # ±60° elevation near the image ends
    assert abs(px(60, 0)[1] - 511.5) < 10                    # ... on the middle row
    rows = [px(0, a)[1] for a in range(-45, 46, 15)]
    assert np.all(np.diff(rows) > 0)                         # towards head +y -> larger row
    above = px(80, 0)                                        # beyond the 67.5° half-FoV: off image
    assert above[0] < -0.5
    # The nominal mount matrix is the documented one.
    nominal = default_calibration(mount_error_deg=0.0).camera.rotation_head_from_camera
    assert np.array_equal(nominal, R_HEAD_FROM_CAMERA_NOMINAL)
    err = math.degrees(math.acos((np.trace(R_HEAD_FROM_CAMERA_NOMINAL.T @ cal.camera.rotation_head_from_camera) - 1) / 2))
    assert err == pytest.approx(0.3, abs=1e-6)


def test_camera_pose_world_head_angle_90(cal):
    loc = np.array([1.0, 2.0, 1.2])
    cal0 = default_calibration(mount_error_deg=0.0)
    r, c = cal0.camera_pose_world(ScanSpot("s", loc), math.pi / 2)
    assert r @ [0, 0, 1] == pytest.approx([0, 1, 0], abs=1e-12)       # optical axis: world +y
    assert r @ [1, 0, 0] == pytest.approx([0, 0, -1], abs=1e-12)      # image x: down
    assert r @ [0, 1, 0] == pytest.approx([-1, 0, 0], abs=1e-12)      # image y: head +y = world -x
    assert c == pytest.approx(loc + [0.0, 0.05, 0.06], abs=1e-12)
    # With yaw and tilt: the documented composition T(loc)·Rz(yaw)·Ry(pitch)·Rx(roll)·Rz(ψ).
    spot = ScanSpot("t", loc, yaw=0.4, tilt_roll=0.005, tilt_pitch=-0.004)
    r, c = cal.camera_pose_world(spot, math.pi / 2)
    rb = rot_z(0.4) @ rot_y(-0.004) @ rot_x(0.005) @ rot_z(math.pi / 2)
    assert np.allclose(r, rb @ cal.camera.rotation_head_from_camera, atol=1e-12)
    assert np.allclose(c, loc + rb @ cal.camera.offset_m, atol=1e-12)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12) and np.linalg.det(r) == pytest.approx(1.0)
    bearing = math.degrees(math.atan2((r @ [0, 0, 1])[1], (r @ [0, 0, 1])[0]))
    assert bearing == pytest.approx(math.degrees(0.4) + 90.0, abs=0.5)


def test_lrf_and_servo_conventions(cal):
    a = np.degrees(cal.lrf.step_angles())
    assert a[0] == -135.0 and a[540] == 0.0 and a[-1] == 135.0 and len(a) == 1081
    assert cal.lrf.directions_head()[540] == pytest.approx([0, 0, 1])
    assert cal.servo.angle_from_position(1024) == pytest.approx(math.pi / 2)
    assert cal.servo.position_from_angle(math.pi / 2) == 1024
    assert cal.servo.position_from_angle(-0.001) == 4095


# ============================================================== camera model
def _params(**kw):
    return dataclasses.replace(CameraModelParams(), **kw)


def test_cos4_vignetting_on_uniform_white_wall(cal):
    box = white_box(ambient_only=True)
    p = _params(auto_exposure=False, auto_white_balance=False, noise=False, fixed_exposure=1.0,
                ambient_irradiance=math.pi)          # radiance = albedo 0.8 everywhere
    cam = WideAngleCamera(cal, p)
    f = cam.capture(box, box.scan_spots[0], 0.3, 0, keep_linear=True)
    lin = f.linear[..., 1]
    theta = ray_angles(cal)
    centre = lin[H // 2, W // 2]
    assert centre == pytest.approx(0.8, rel=1e-3)
    for (v, u) in [(H // 2, 0), (0, W // 2), (0, 0), (H - 1, W - 1), (300, 200), (800, 1100)]:
        assert lin[v, u] / centre == pytest.approx(math.cos(theta[v, u]) ** 4, rel=0.05)
    ratio = lin / (centre * np.cos(theta) ** 4)
    assert np.abs(ratio - 1).max() < 0.05
    # ... and in the 8-bit image at the 53.5° edge (cos⁴ = 0.126): decode and compare.
    img_ratio = srgb_decode(f.image[0, W // 2, 1]) / srgb_decode(f.image[H // 2, W // 2, 1])
    assert img_ratio == pytest.approx(math.cos(theta[0, W // 2]) ** 4, rel=0.05)
    # Vignetting off: flat.
    flat = WideAngleCamera(cal, dataclasses.replace(p, vignetting=False)).capture(box, box.scan_spots[0], 0.3, 0)
    assert flat.image.min() == flat.image.max()


def test_auto_exposure_brighter_light_same_level_lower_exposure(cal):
    cam = WideAngleCamera(cal)
    dim, bright = furnished_room(light_power=20.0, window=False), furnished_room(light_power=80.0, window=False)
    spot = dim.scan_spots[0]
    fd, fb = cam.capture(dim, spot, 1.0, 3), cam.capture(bright, spot, 1.0, 3)
    assert fb.exposure == pytest.approx(fd.exposure / 4.0, rel=1e-4)
    assert fb.image.mean() == pytest.approx(fd.image.mean(), rel=0.01)
    assert 40 < fd.image.mean() < 160                              # a sensible mid-grey level
    fixed = WideAngleCamera(cal, _params(auto_exposure=False, fixed_exposure=fd.exposure))
    assert fixed.capture(bright, spot, 1.0, 3).image.mean() > 1.5 * fd.image.mean()  # AE off: brighter


def test_auto_exposure_darkens_views_of_a_window(cal):
    """A bright window in view is metered and the rest of the image comes out darker."""
    cam = WideAngleCamera(cal)
    with_w, without = furnished_room(window=True), furnished_room(window=False)
    spot = ScanSpot("w", np.array([0.0, 0.0, 1.2]))                 # head angle 0 looks at the window (+x)
    a, b = cam.capture(with_w, spot, 0.0, 0), cam.capture(without, spot, 0.0, 0)
    assert a.exposure < 0.8 * b.exposure
    alb = cam.true_albedo_image(with_w, spot, 0.0)
    rad = cam.true_radiance_image(with_w, spot, 0.0)
    not_window = ~((alb == 1.0).all(-1) & (rad.sum(-1) > 0))
    assert (~not_window).mean() > 0.05
    assert a.image[not_window].mean() < 0.9 * b.image[not_window].mean()


def test_auto_white_balance_compensates_warm_light(cal):
    cam = WideAngleCamera(cal)
    warm = (1.0, 0.6, 0.3)
    f = cam.capture(white_box(light_colour=warm), white_box().scan_spots[0], 0.0, 0)
    g = np.array(f.wb_gains)
    assert g[1] == 1.0 and g[0] < 1.0 < g[2]
    assert g * np.array(warm) == pytest.approx(np.full(3, 0.6), rel=0.03)  # gains undo the light colour
    m = f.image.reshape(-1, 3).mean(0)
    assert np.ptp(m) < 3.0                                                  # neutral after AWB
    e, gains = cam.true_exposure(white_box(light_colour=warm), white_box().scan_spots[0], 0.0)
    assert (e, gains) == (f.exposure, f.wb_gains)                          # what capture recorded
    _, neutral = cam.true_exposure(white_box(), white_box().scan_spots[0], 0.0)
    assert neutral == pytest.approx((1.0, 1.0, 1.0), abs=0.01)
    off = WideAngleCamera(cal, _params(auto_white_balance=False)).capture(
        white_box(light_colour=warm), white_box().scan_spots[0], 0.0, 0)
    mo = off.image.reshape(-1, 3).mean(0)
    assert mo[0] > mo[1] + 20 > mo[2] + 40                                  # AWB off: orange image


def test_sensor_noise_statistics_match_the_model(cal):
    box = white_box(light_power=60.0)
    spot = box.scan_spots[0]
    cam = WideAngleCamera(cal)
    a, b = cam.capture(box, spot, 0.0, 10), cam.capture(box, spot, 0.0, 11)
    assert a.exposure == b.exposure and a.wb_gains == b.wb_gains       # AE/AWB meter the noise-free view
    clean = WideAngleCamera(cal, _params(noise=False)).capture(box, spot, 0.0, 10, keep_linear=True)
    g = np.array(a.wb_gains)
    sl = (slice(H // 2 - 40, H // 2 + 40), slice(W // 2 - 40, W // 2 + 40))
    lin = clean.linear[sl]                                   # = g · S, the noise-free signal
    raw = lin / g
    assert 0.05 < lin.mean() < 0.9                           # not clipped, not black
    sigma_8 = 255.0 * srgb_slope(lin) * g * cam.noise_sigma(raw)
    predicted = np.sqrt(np.mean(sigma_8 ** 2) + 1.0 / 12.0)  # + 8-bit quantisation
    diff = a.image[sl].astype(float) - b.image[sl].astype(float)
    measured = diff.std() / math.sqrt(2.0)
    assert measured == pytest.approx(predicted, rel=0.1)
    assert measured > 1.0                                    # the noise is really there
    # Noise-free output equals the mean of the noisy frames (no bias beyond quantisation).
    assert (a.image[sl].astype(float).mean() - clean.image[sl].astype(float).mean()) == pytest.approx(0, abs=0.3)


def test_capture_is_deterministic(cal, room):
    spot = room.scan_spots[0]
    a = WideAngleCamera(cal, seed=5).capture(room, spot, 0.7, 4)
    b = WideAngleCamera(cal, seed=5).capture(room, spot, 0.7, 4)
    c = WideAngleCamera(cal, seed=6).capture(room, spot, 0.7, 4)
    assert np.array_equal(a.image, b.image) and a.exposure == b.exposure and a.wb_gains == b.wb_gains
    assert not np.array_equal(a.image, c.image) and a.exposure == c.exposure
    assert a.image.shape == (H, W, 3) and a.image.dtype == np.uint8
    assert (a.frame_index, a.spot_name, a.head_angle_rad) == (4, spot.name, 0.7)


def test_lights_are_bright_and_misses_black(cal, room):
    cam = WideAngleCamera(cal)
    spot = room.scan_spots[0]
    # Head at -0.3 rad: a ceiling panel (1.4 m above, ~0.8 m away) is in view.
    r, c = cal.camera_pose_world(spot, -0.3)
    hits = room.cast(c, pixel_rays(cal).reshape(-1, 3) @ r.T.astype(np.float32))
    lamp = (hits.object_index == -2).reshape(H, W)
    assert lamp.mean() > 0.001
    f = cam.capture(room, spot, -0.3, 0)
    assert f.image[lamp].mean() > 240
    # From outside the room, looking away from it: every ray misses -> black.
    outside = ScanSpot("out", np.array([10.0, 0.0, 1.2]))
    assert not cam.true_radiance_image(room, outside, 0.0).any()
    assert not cam.true_albedo_image(room, outside, 0.0).any()


def test_reduced_resolution_shadows_error_and_shadows_exist(cal, room):
    spot = room.scan_spots[0]
    cam = WideAngleCamera(cal)
    err, with_shadow, full = shadow_error(cam, room, spot, 4.0, return_images=True)
    assert err["mean_abs_rel"] < 2e-3 and err["fraction_over_1pct"] < 2e-3
    no_shadow = WideAngleCamera(cal, _params(shadows=False)).true_radiance_image(room, spot, 4.0)
    darker = (full.sum(-1) < 0.9 * no_shadow.sum(-1)).mean()
    print(f"\nshadowed fraction {darker:.4f}; reduced-resolution (1/{cam.params.shadow_scale}) "
          f"shadow error {err}")
    assert darker > 0.02                                   # the boxes cast visible shadows
    assert np.all(with_shadow <= no_shadow + 1e-6)


def _seam_check(cal, room, spot, psi_a_deg, n=4000):
    """A world point seen in frame i lands in frame i+1 (5° on) with the same true albedo,
    and after undoing exposure, white balance and vignetting both frames agree (Eq. 3.3)."""
    cam = WideAngleCamera(cal)
    psi_a, psi_b = math.radians(psi_a_deg), math.radians(psi_a_deg + 5.0)
    rng = np.random.default_rng(3)
    v, u = rng.integers(0, H, n), rng.integers(0, W, n)
    r_a, c_a = cal.camera_pose_world(spot, psi_a)
    r_b, c_b = cal.camera_pose_world(spot, psi_b)
    ha = room.cast(np.broadcast_to(c_a, (n, 3)), pixel_rays(cal)[v, u].astype(float) @ r_a.T)
    ok_a = np.isfinite(ha.t)
    pts = ha.point.astype(float)
    pb = project(cal, (pts - c_b) @ r_b)
    inside = ok_a & np.all(np.isfinite(pb), 1) & (pb[:, 0] >= 0) & (pb[:, 0] <= W - 1) \
        & (pb[:, 1] >= 0) & (pb[:, 1] <= H - 1)
    assert inside.sum() > 0.75 * n                          # 107° azimuth FoV, 5° apart: wide overlap
    ub, vb = np.rint(pb[inside, 0]).astype(int), np.rint(pb[inside, 1]).astype(int)
    # Frame b's ray through the projected (sub-pixel) position meets the same world point ...
    hb = room.cast(np.broadcast_to(c_b, (len(ub), 3)), unproject(cal, pb[inside]) @ r_b.T)
    gap = np.linalg.norm(hb.point - pts[inside], axis=1)
    assert np.median(gap) < 1e-3 and (gap < 0.01).mean() > 0.97
    # ... and its ray through the nearest pixel centre sees the same albedo (silhouettes aside).
    hc = room.cast(np.broadcast_to(c_b, (len(ub), 3)), pixel_rays(cal)[vb, ub].astype(float) @ r_b.T)
    same = np.all(np.abs(hc.albedo - ha.albedo[inside]) < 0.02, axis=1)
    assert same.mean() > 0.95
    # Decoded radiance agrees once exposure, WB gains and cos⁴ are divided out.
    fa, fb = cam.capture(room, spot, psi_a, 8), cam.capture(room, spot, psi_b, 9)
    vig = cam.vignetting
    ia, ib = fa.image[v[inside], u[inside]], fb.image[vb, ub]
    la = srgb_decode(ia) / (fa.exposure * np.array(fa.wb_gains) * vig[v[inside], u[inside], None])
    lb = srgb_decode(ib) / (fb.exposure * np.array(fb.wb_gains) * vig[vb, ub, None])
    good = same & np.all((ia > 50) & (ia < 230) & (ib > 50) & (ib < 230), 1)
    assert good.sum() > 150
    ratio = la[good].sum(0) / lb[good].sum(0)
    assert ratio == pytest.approx(np.ones(3), rel=0.03)
    return fa, fb


def test_frames_5_degrees_apart_overlap_consistently(cal, room):
    _seam_check(cal, room, room.scan_spots[0], 40.0)


def test_render_speed(cal, room):
    cam = WideAngleCamera(cal)
    spot = room.scan_spots[0]
    t0 = time.perf_counter()
    for i in range(2):
        cam.capture(room, spot, math.radians(5 * i), i)
    per_frame = (time.perf_counter() - t0) / 2
    print(f"\nseconds per 1280x1024 frame (stand-in room, 2 lights): {per_frame:.3f}")
    assert per_frame < 4.0


# ============================================================== the real virtual rooms
@pytest.fixture(scope="module")
def world():
    return pytest.importorskip("quake_addon.scanner.world")


def _view_of_a_light(cal, room):
    """(spot, head angle °) looking at the light with the lowest elevation above 15° (a
    light beyond the 67.5° half field of view, straight overhead, is never seen)."""
    best = None
    for spot in room.scan_spots:
        r_wb = rot_z(spot.yaw) @ rot_y(spot.tilt_pitch) @ rot_x(spot.tilt_roll)
        for light in room.lights:
            d = r_wb.T @ (np.asarray(light.position, float) - np.asarray(spot.location, float))
            elev = math.degrees(math.atan2(d[2], math.hypot(d[0], d[1])))
            if elev > 15.0 and (best is None or elev < best[0]):
                # head +x along the light's bearing, 2.5° back so it sits in both seam frames
                best = (elev, spot, (math.degrees(math.atan2(d[1], d[0])) - 2.5) % 360.0)
    assert best is not None and best[0] < 64.0, "no light within the camera's elevation range"
    return best[1], best[2]


@pytest.mark.parametrize("preset", ["tiny", "office"])
def test_world_preset_frames(cal, world, preset):
    room = world.build_room(world.preset_spec(preset))
    spot, psi_deg = _view_of_a_light(cal, room)
    cam = WideAngleCamera(cal)
    t0 = time.perf_counter()
    fa, fb = _seam_check(cal, room, spot, psi_deg)
    print(f"\n{preset}: {(time.perf_counter() - t0) / 2:.3f} s per frame incl. the seam check's casts "
          f"({len(room.triangles)} triangles, {len(room.lights)} lights)")
    p = CameraModelParams()
    for f in (fa, fb):
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        assert 20 < f.image.mean() < 200
        assert p.ae_min < f.exposure < p.ae_max
        assert all(0.5 < g < 2.0 for g in f.wb_gains)
    # The light's emitting face is in view and saturated (the brightest thing in the room).
    r, c = cal.camera_pose_world(spot, math.radians(psi_deg))
    hits = room.cast(c, pixel_rays(cal).reshape(-1, 3).astype(float) @ r.T, with_albedo=False)
    lamp = (hits.object_index == world.OBJECT_LIGHT).reshape(H, W)
    assert lamp.sum() > 50
    assert np.median(fa.image[lamp].max(-1)) >= 250
    assert fa.image[~lamp].mean() < 0.8 * fa.image[lamp].mean()


# ============================================================== devices
def _write_video(path, n=4, size=(W, H)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    assert w.isOpened()
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[..., 0] = 200                      # BGR: blue 200
        img[..., 1] = 40 * i                   # green ramps with the frame index
        img[..., 2] = 10                       # red 10
        w.write(img)
    w.release()


def test_opencv_camera_on_a_video_file(tmp_path):
    path = tmp_path / "scan.avi"
    _write_video(path, n=4)
    cam = OpenCVCamera(str(path), retry_delay_s=0.0)
    assert isinstance(cam, Camera)
    with cam:
        assert (cam.width, cam.height) == (W, H) and cam.backend
        frames = [cam.grab() for _ in range(4)]
        for i, f in enumerate(frames):
            assert isinstance(f, CameraFrame) and f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
            m = f.image.reshape(-1, 3).mean(0)
            assert m == pytest.approx([10, 40 * i, 200], abs=6)          # RGB order
            assert f.exposure is None and f.wb_gains is None              # a file reports no controls
            assert f.frame_index == i
        assert frames[1].timestamp_s >= frames[0].timestamp_s
        assert cam.settings() == {"exposure": None, "auto_exposure": None, "wb_temperature": None, "auto_wb": None}
        with pytest.raises(CameraError) as e:                              # end of the video
            cam.grab()
        assert str(path) in str(e.value) and "4 attempts" in str(e.value)
        assert cam.identity()["device"] == str(path)
    assert not cam.is_open


def test_opencv_camera_retries_a_failed_grab(tmp_path):
    path = tmp_path / "one.avi"
    _write_video(path, n=2, size=(320, 256))
    cam = OpenCVCamera(path.as_posix(), width=320, height=256, retry_delay_s=0.0)
    cam.open()

    class Flaky:
        def __init__(self, cap, fails):
            self.cap, self.fails, self.calls = cap, fails, 0

        def read(self):
            self.calls += 1
            if self.calls <= self.fails:
                return False, None
            return self.cap.read()

        def __getattr__(self, name):
            return getattr(self.cap, name)

    cam._cap = Flaky(cam._cap, 3)
    f = cam.grab()                                       # 3 failures, the 4th attempt succeeds
    assert f.image.shape == (256, 320, 3) and cam._cap.calls == 4
    cam._cap.calls, cam._cap.fails = 0, 4
    with pytest.raises(CameraError, match="after 4 attempts"):
        cam.grab()
    cam.close()


class QueuedCamera:
    """A stand-in for ``cv2.VideoCapture`` on a V4L2 camera: while the head turned it queued frames
    (numbered 1..4, exposed in motion); a frame taken now is numbered 100 and up.  ``buffers``:
    how many frames the driver keeps (``CAP_PROP_BUFFERSIZE``, settable when ``settable``)."""

    def __init__(self, settable: bool):
        import cv2
        self.cv2, self.settable = cv2, settable
        self.queue = [1, 2, 3, 4]
        self.fresh = 100

    def isOpened(self):
        return True

    def getBackendName(self):
        return "V4L2"

    def set(self, prop, value):
        if prop == self.cv2.CAP_PROP_BUFFERSIZE and self.settable:
            self.queue = self.queue[-int(value):]
            return True
        return False

    def get(self, prop):
        if prop == self.cv2.CAP_PROP_BUFFERSIZE:
            return 1 if self.settable else 4
        if prop == self.cv2.CAP_PROP_POS_MSEC:
            return 12345.0
        return -1.0

    def _next(self):
        if self.queue:
            return self.queue.pop(0)
        self.fresh += 1
        return self.fresh

    def grab(self):
        self._next()
        return True

    def read(self):
        return True, np.full((4, 6, 3), self._next(), np.uint8)

    def release(self):
        pass


@pytest.mark.parametrize("settable", [True, False])
def test_opencv_camera_does_not_return_a_frame_queued_while_the_head_moved(monkeypatch, settable):
    """Issue 11: V4L2 queues frames, and one read returned a frame older than the head's stop."""
    import cv2
    monkeypatch.setattr(cv2, "VideoCapture", lambda dev: QueuedCamera(settable))
    cam = OpenCVCamera(0, retry_delay_s=0.0)
    with cam:
        frame = cam.grab()
    assert frame.image[0, 0, 0] >= 100                 # exposed after the grab was asked for
    assert frame.info["device_time_ms"] == 12345.0


def test_opencv_camera_errors(tmp_path):
    missing = tmp_path / "missing.avi"
    with pytest.raises(CameraError) as e:
        OpenCVCamera(str(missing)).open()
    assert str(missing) in str(e.value) and isinstance(e.value, DeviceError) and isinstance(e.value, QuakeError)
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video")
    with pytest.raises(CameraError, match="cannot open"):
        OpenCVCamera(str(junk)).open()
    with pytest.raises(CameraError, match="99"):
        OpenCVCamera(99).open()
    with pytest.raises(CameraError, match="not open"):
        OpenCVCamera(str(junk)).grab()


def test_virtual_camera_renders_at_the_servo_angle(cal, room):
    angles = iter([0.0, math.radians(5.0)])
    clock = iter([10.0, 10.5])
    model = WideAngleCamera(cal, seed=2)
    cam = VirtualCamera(room, room.scan_spots[0], model, lambda: next(angles), clock=lambda: next(clock))
    assert isinstance(cam, Camera) and (cam.width, cam.height) == (W, H)
    with pytest.raises(CameraError, match="not open"):
        cam.grab()
    with cam:
        f0, f1 = cam.grab(), cam.grab()
    assert f0.head_angle_rad == 0.0 and f1.head_angle_rad == pytest.approx(math.radians(5.0))
    assert (f0.frame_index, f1.frame_index, f0.timestamp_s, f1.timestamp_s) == (0, 1, 10.0, 10.5)
    ref = model.capture(room, room.scan_spots[0], math.radians(5.0), 1)
    assert np.array_equal(f1.image, ref.image) and f1.exposure == ref.exposure and f1.wb_gains == ref.wb_gains
    assert cam.exposure == f1.exposure and cam.identity()["type"] == "VirtualCamera"
    json.dumps({"exposure": f1.exposure, "wb_gains": list(f1.wb_gains)})     # what the session records

    def broken():
        raise OSError("servo gone")
    bad = VirtualCamera(room, room.scan_spots[0], model, broken)
    bad.open()
    with pytest.raises(CameraError, match="head angle"):
        bad.grab()


def test_a_missing_camera_is_one_line_without_opencv_warnings(capfd):
    """Issue 11: `--camera 99` let OpenCV print backend warnings before our error."""
    with pytest.raises(CameraError, match="99"):
        OpenCVCamera(99).open()
    out, err = capfd.readouterr()
    assert "WARN" not in err and "ERROR" not in err and out == ""
