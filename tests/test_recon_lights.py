"""Ceiling light detection (thesis 3.3.4, ``quake_addon.recon.ceiling_lights``).

One cheap emulated session of the tiny room (two spots, 1° scanlines, a frame every 5°, a
quarter-size sensor, 256-row panoramas), preprocessed once per module; the detector gets the true
poses and the true frame (evaluation code reads them), as the production pipeline gets its own.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from session_fixtures import make_session
from quake_addon.geometry import apply_transform
from quake_addon.preprocess.pipeline import preprocess_session
from quake_addon.preprocess.range_geometry import equirect_directions
from quake_addon.recon.ceiling_lights import LightParams, detect_lights, plot_lights
from quake_addon.recon.evaluation import TrueLight, light_precision_recall, true_lights, true_spot_poses
from quake_addon.recon.inputs import load_scan_inputs
from quake_addon.scanner.world import load_room_spec


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lights")
    session = make_session(tmp / "session", preset="tiny", turn_deg=360, scanline_step_deg=1.0,
                           frame_step_deg=5.0, camera_scale=0.25)
    clouds = tmp / "clouds"
    preprocess_session(session, clouds, panorama_height=256, truth_metrics=False, progress=None)
    scans = load_scan_inputs([clouds])
    truth = true_spot_poses(clouds)
    spec = load_room_spec(session / "room.json")
    return {"scans": scans, "poses": [truth[s.name] for s in scans], "polygon": np.asarray(spec.polygon),
            "z_max": float(spec.height), "lights": true_lights(session / "room.json")}


@dataclasses.dataclass
class FakeScan:
    """A ScanInput look-alike whose panorama can be edited."""

    name: str
    cloud: object
    panorama: dict | None

    @property
    def has_panorama(self) -> bool:
        return self.panorama is not None


def test_tiny_room_one_light(tiny, tmp_path):
    det = detect_lights(tiny["scans"], tiny["poses"], tiny["polygon"], tiny["z_max"])
    assert len(det.lights) == 1
    light = det.lights[0]
    pr = light_precision_recall([li["position"][:2] for li in det.lights], tiny["lights"])
    assert pr["precision"] == 1.0 and pr["recall"] == 1.0
    true = tiny["lights"][0]
    assert math.hypot(light["position"][0] - true[0], light["position"][1] - true[1]) < 0.10
    assert light["position"][2] == pytest.approx(tiny["z_max"] - LightParams().drop_m)
    assert light["shape"] == "disc" and abs(light["size"] - true[3]) < 0.06
    assert 10.0 <= light["power_w"] <= 200.0
    ny, nx = det.grid["shape"]
    assert det.ceiling_image.shape == (ny, nx, 3) and det.ceiling_image.dtype == np.float32
    assert det.mask.shape == det.source.shape == (ny, nx)
    assert set(np.unique(det.source)) <= {-1, 0, 1} and det.chosen_scan is None
    # exposure normalisation: the ceiling from either scan has the same median brightness
    lum = det.ceiling_image @ np.array([0.2126, 0.7152, 0.0722])
    meds = [np.median(lum[(det.source == k) & ~det.mask]) for k in (0, 1)]
    assert meds[0] == pytest.approx(meds[1], rel=0.1)
    assert det.metrics["lights_found"] == 1 and det.metrics["seconds"] > 0
    out = tmp_path / "lights.png"
    plot_lights(det, tiny["polygon"], out)
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"


def _panorama_rays(scan, T):
    """(panorama dict copy, its linear image copy, every pixel's ray direction in the room frame,
    the camera centre in the room frame) of a scan posed by ``T``."""
    pano = dict(scan.panorama)
    lin = pano["linear"].copy()
    h = lin.shape[0]
    theta, phi = equirect_directions(2 * h, h)
    th, ph = np.meshgrid(theta, phi)
    d = np.stack([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)], axis=-1).reshape(-1, 3)
    return pano, lin, d @ T[:3, :3].T, apply_transform(T, pano["centre"].reshape(1, 3))[0]


def _paint_wall_patch(scan, T, x_wall, y_range, z_range, value):
    """A copy of the scan with a bright patch painted where its camera sees the wall x = x_wall."""
    pano, lin, d_room, s = _panorama_rays(scan, T)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (x_wall - s[0]) / d_room[:, 0]
    hit = s + t[:, None] * d_room
    on = (t > 0) & (hit[:, 1] >= y_range[0]) & (hit[:, 1] <= y_range[1]) \
        & (hit[:, 2] >= z_range[0]) & (hit[:, 2] <= z_range[1])
    lin.reshape(-1, 3)[on] = value
    pano["linear"] = lin
    return FakeScan(scan.name, scan.cloud, pano), int(on.sum())


def test_bright_wall_patch_rejected_by_laser(tiny):
    """A frame 1 m too long puts the wall x = 2.5 inside it: a bright patch just below the ceiling on
    that wall projects onto the (non-existent) ceiling beyond it; the laser says it is a wall."""
    poly = tiny["polygon"].copy()
    x_wall = poly[:, 0].max()
    poly[poly[:, 0] == x_wall, 0] = x_wall + 1.0
    painted = []
    for s, T in zip(tiny["scans"], tiny["poses"]):
        fake, n = _paint_wall_patch(s, T, x_wall, (0.7, 1.3), (2.15, 2.36), 40.0)
        assert n > 0
        painted.append(fake)
    beyond = lambda xy: xy[0] > x_wall + 0.02                                    # noqa: E731

    off = detect_lights(painted, tiny["poses"], poly, tiny["z_max"], LightParams(laser_check=False))
    xs = off.grid["origin"][0] + (np.arange(off.grid["shape"][1]) + 0.5) * off.grid["texel"]
    bright_beyond = int(off.mask[:, xs > x_wall + 0.02].sum())
    assert bright_beyond > 100                                      # the patch is in the projection
    assert any(beyond(li["position"]) for li in off.lights)         # ... and without the laser, a lamp

    det = detect_lights(painted, tiny["poses"], poly, tiny["z_max"])
    assert not any(beyond(li["position"]) for li in det.lights)
    laser = [r for r in det.rejected if r["reason"] == "laser" and beyond(r["position"])]
    assert laser and sum(r["area_m2"] for r in laser) / det.grid["texel"] ** 2 > 0.5 * bright_beyond
    assert det.metrics["rejected_laser"] >= len(laser)
    # the real lamp is still found
    pr = light_precision_recall([li["position"][:2] for li in det.lights], tiny["lights"])
    assert pr["recall"] == 1.0 and pr["precision"] == 1.0


def _paint_ceiling_disc(scan, T, centre, radius, z, factor):
    """A copy of the scan whose panorama has a disc on the ceiling plane ``factor`` times the ceiling's
    median brightness there (not saturated: a sunlit or pale patch, not a lamp)."""
    pano, lin, d_room, s = _panorama_rays(scan, T)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - s[2]) / d_room[:, 2]
    hit = s + t[:, None] * d_room
    up = t > 0
    on = up & (np.hypot(hit[:, 0] - centre[0], hit[:, 1] - centre[1]) <= radius)
    flat = lin.reshape(-1, 3)
    ring = up & (np.hypot(hit[:, 0] - centre[0], hit[:, 1] - centre[1]) <= 3 * radius) & ~on
    flat[on] = factor * np.median(flat[ring], axis=0)
    pano["linear"] = lin
    return FakeScan(scan.name, scan.cloud, pano), int(on.sum())


def test_a_pale_ceiling_patch_is_not_a_lamp(tiny):
    """A lamp emits: the camera, exposed for the room, clips it.  A disc only four times as bright as
    the ceiling around it (the brightest blotch of a dark room's ceiling, as in the bedroom preset
    with no lamp, where 60 % of the maximum is that blotch: here the threshold is lowered to let
    it through) passes the threshold, the size and the shape tests, and is rejected as ``dim``;
    the real lamp is still found."""
    lamp = tiny["lights"][0]
    centre = (lamp[0] + 0.8 if lamp[0] < 1.2 else lamp[0] - 0.8, lamp[1])
    painted = []
    for s, T in zip(tiny["scans"], tiny["poses"]):
        fake, n = _paint_ceiling_disc(s, T, centre, 0.12, tiny["z_max"], 4.0)
        assert n > 0
        painted.append(fake)
    near = lambda xy: math.hypot(xy[0] - centre[0], xy[1] - centre[1]) < 0.1      # noqa: E731
    low = dict(threshold_fraction=0.005, min_contrast=1.5)
    off = detect_lights(painted, tiny["poses"], tiny["polygon"], tiny["z_max"], LightParams(emitter_check=False,
                                                                                         **low))
    assert any(near(li["position"]) for li in off.lights)          # without the emitter test: a lamp
    det = detect_lights(painted, tiny["poses"], tiny["polygon"], tiny["z_max"], LightParams(**low))
    assert not any(near(li["position"]) for li in det.lights)
    assert any(r["reason"] == "dim" and near(r["position"]) for r in det.rejected)
    pr = light_precision_recall([li["position"][:2] for li in det.lights], tiny["lights"])
    assert pr["precision"] == 1.0 and pr["recall"] == 1.0
    assert det.lights[0]["saturated_fraction"] > 0.5


def test_thesis_single_panorama_mode(tiny):
    det = detect_lights(tiny["scans"], tiny["poses"], tiny["polygon"], tiny["z_max"], LightParams(composite=False))
    # Eq. 3.15: spot_00 stands nearer the middle of the room, so its projection is the sharper one
    assert det.chosen_scan == "spot_00" and det.metrics["mode"] == "single"
    assert det.metrics["mean_resolution_mm_spot_00"] < det.metrics["mean_resolution_mm_spot_01"]
    assert set(np.unique(det.source)) <= {-1, 0}
    thesis = detect_lights(tiny["scans"], tiny["poses"], tiny["polygon"], tiny["z_max"], LightParams.thesis())
    assert thesis.chosen_scan == "spot_00" and thesis.metrics["rejected"] == 0
    assert set(np.unique(thesis.source)) <= {-1, 0}


def test_scans_without_panorama_are_skipped(tiny):
    a, b = tiny["scans"]
    lines: list[str] = []
    det = detect_lights([FakeScan(a.name, a.cloud, None), b], tiny["poses"], tiny["polygon"], tiny["z_max"],
                        progress=lines.append)
    assert any(a.name in ln and "no panorama" in ln for ln in lines)
    assert det.metrics["scans_skipped"] == 1 and det.scan_names == [b.name]
    assert set(np.unique(det.source)) <= {-1, 0}
    none = detect_lights([FakeScan(s.name, s.cloud, None) for s in tiny["scans"]], tiny["poses"],
                         tiny["polygon"], tiny["z_max"])
    assert none.lights == [] and "panorama" in none.metrics["reason"]


def test_light_precision_recall():
    panel = TrueLight(2.0, 1.0, 2.35, 0.62, type="panel", length=1.2, width=0.3, yaw=0.0)
    disc = TrueLight(5.0, 1.0, 2.35, 0.2)
    # along the panel 0.7 m from its centre is inside (0.6 + 0.15); across it 0.35 m is not (0.15 + 0.15)
    r = light_precision_recall([[2.7, 1.0], [2.0, 1.35], [5.3, 1.1], [5.1, 1.0]], [panel, disc])
    assert (r["tp"], r["fp"], r["fn"]) == (2, 2, 0)
    assert {(m[0], m[1]) for m in r["matches"]} == {(0, 0), (3, 1)}
    assert r["precision"] == 0.5 and r["recall"] == 1.0
    turned = TrueLight(2.0, 1.0, 2.35, 0.62, type="panel", length=1.2, width=0.3, yaw=math.pi / 2)
    assert light_precision_recall([[2.0, 1.7]], [turned])["tp"] == 1
    assert light_precision_recall([[2.7, 1.0]], [turned])["tp"] == 0
    empty = light_precision_recall(np.zeros((0, 2)), [])
    assert empty["precision"] == 1.0 and empty["recall"] == 1.0
