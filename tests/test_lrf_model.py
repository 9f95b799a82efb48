"""Hokuyo UTM-30LX sensor model over virtual rooms: geometry, noise, mixed pixels, dropouts,
intensity, error codes, determinism, speed."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from quake_addon.scanner.sensors.lrf_model import (
    ERR_MEASUREMENT, ERR_NO_OBJECT, ERR_OUT_OF_RANGE, ERR_TOO_NEAR, LRFModelParams, UTM30LXModel,
)
from quake_addon.scanner.world import ScanSpot, build_room, preset_spec

DMIN = 23


def room_doc(w, d, h=2.6, furniture=(), spots=None, yaw=0.0, walls=None):
    doc = {"format": "quake-room-spec", "version": 1, "name": "lrf_test", "footprint": {"rectangle": [w, d]},
           "height": h, "furniture": list(furniture), "spots": spots or [[w / 2, d / 2]],
           "scanner": {"tilt_deg": [0.0, 0.0], "yaw_deg": yaw},
           "materials": {"walls": {"colour": [0.8, 0.8, 0.8], "ir_reflectance": 0.8, "texture": "plain"}}}
    if walls:
        doc["materials"]["walls"].update(walls)
    return doc


@pytest.fixture(scope="module")
def model():
    return UTM30LXModel(seed=3)


@pytest.fixture(scope="module")
def corridor():
    """17 x 3 m: from the spot, the west wall is 2 m away and the east wall 15 m."""
    return build_room(room_doc(17.0, 3.0, spots=[[2.0, 1.5]]))


@pytest.fixture(scope="module")
def office():
    return build_room(preset_spec("office"))


# --------------------------------------------------------------------------
# geometry
# --------------------------------------------------------------------------
def test_step_angles_and_directions(model):
    a = model.step_angles()
    assert a.shape == (1081,)
    assert a[540] == 0.0 and a[0] == pytest.approx(-math.radians(135)) and a[-1] == pytest.approx(math.radians(135))
    assert np.allclose(np.diff(a), math.radians(0.25))
    spot = ScanSpot("s", (1.0, 2.0, 1.0), yaw=math.radians(30))
    d = model.beam_directions_world(spot, 0.0)
    assert d[540] == pytest.approx([0, 0, 1])
    assert d[900] == pytest.approx([math.cos(math.radians(30)), math.sin(math.radians(30)), 0], abs=1e-12)
    d = model.beam_directions_world(spot, math.pi / 2)      # head turned 90 deg: +x head = world yaw + 90
    assert d[900] == pytest.approx([-math.sin(math.radians(30)), math.cos(math.radians(30)), 0], abs=1e-12)
    assert d[180] == pytest.approx([math.sin(math.radians(30)), -math.cos(math.radians(30)), 0], abs=1e-12)
    o, d2 = model.beam_rays_world(spot, math.pi / 2)
    assert np.allclose(o, [1, 2, 1]) and np.allclose(d2, d)
    # the tilt: world-from-base = Rz(yaw) Ry(pitch) Rx(roll); straight up leans with it
    tilted = ScanSpot("t", (0, 0, 1), tilt_roll=0.0, tilt_pitch=math.radians(0.5))
    assert model.beam_directions_world(tilted, 0.0)[540] == pytest.approx(
        [math.sin(math.radians(0.5)), 0, math.cos(math.radians(0.5))], abs=1e-12)
    # LRF offset from the axis turns with the head
    m = UTM30LXModel(LRFModelParams(lrf_offset=(0.02, 0.0, 0.05)))
    o = m.beam_origins_world(spot, math.pi / 2)
    assert o[0] == pytest.approx([1 - 0.02 * math.sin(math.radians(30)), 2 + 0.02 * math.cos(math.radians(30)), 1.05])


def test_half_turn_covers_all_but_the_cone_below(model):
    spot = ScanSpot("s", (0, 0, 0), yaw=0.3)
    psi = np.arange(360) * math.radians(0.5)                 # 0 .. 179.5 deg
    beams = np.vstack([model.beam_directions_world(spot, p) for p in psi])
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    down = np.degrees(np.arccos(np.clip(-q[:, 2], -1, 1)))   # angle from straight down
    from scipy.spatial import cKDTree
    chord, _ = cKDTree(beams).query(q)                        # nearest beam direction
    best = np.degrees(2 * np.arcsin(np.clip(chord / 2, 0, 1)))
    assert np.all(best[down > 45.5] < 0.3)                    # covered: within a step / scan spacing
    assert np.all(best[down < 44.0] > 0.9)                    # the 45 deg cone below stays unseen


# --------------------------------------------------------------------------
# range noise (Table 3.2: sigma 10 mm to 10 m, 30 mm beyond)
# --------------------------------------------------------------------------
def _wall_errors(model, room, spot, psis, alpha_lo, alpha_hi, want_range):
    alpha = np.degrees(model.step_angles())
    sel = (alpha >= alpha_lo) & (alpha <= alpha_hi)
    errs = []
    ranges, _ = model.scan_many(room, spot, psis)
    for k, p in enumerate(psis):
        t, obj = model.true_ranges(room, spot, p)
        ok = sel & (ranges[k] >= DMIN) & (obj == -1) & (np.abs(t - want_range) < 1.0)
        errs.append(ranges[k][ok] / 1000.0 - t[ok])
    return np.concatenate(errs)


def test_noise_flat_wall_2m_and_15m(model, corridor):
    spot = corridor.scan_spots[0]
    psis = np.radians(np.arange(-5, 5.01, 0.5))
    near = _wall_errors(model, corridor, spot, psis, -93.5, -86.5, 2.0)     # alpha < 0: head -x: west wall
    far = _wall_errors(model, corridor, spot, psis, 86.5, 93.5, 15.0)        # alpha > 0: east wall
    assert len(near) > 500 and len(far) > 500
    assert np.std(near) == pytest.approx(0.010, rel=0.2)
    assert np.std(far) == pytest.approx(0.030, rel=0.2)
    assert abs(np.mean(near)) < 0.002 and abs(np.mean(far)) < 0.005


# --------------------------------------------------------------------------
# mixed pixels at depth edges
# --------------------------------------------------------------------------
def _ghosts(model, room, spot, psis, alpha_mask=None):
    """Readings > 5 cm from every true range in their 3 x 3 neighbourhood (steps x scans)."""
    ranges, _ = model.scan_many(room, spot, psis)
    t = np.array([model.true_ranges(room, spot, p)[0] for p in psis])
    K, N = t.shape
    out, spreads = [], []
    for k in range(1, K - 1):
        for s in range(1, N - 1):
            if ranges[k, s] < DMIN or (alpha_mask is not None and not alpha_mask[s]):
                continue
            nb = t[k - 1:k + 2, s - 1:s + 2].ravel()
            nb = nb[np.isfinite(nb)]
            m = ranges[k, s] / 1000.0
            if np.all(np.abs(m - nb) > 0.05):
                out.append((k, s))
                spreads.append(nb.max() - nb.min())
    return out, np.asarray(spreads)


def test_mixed_pixels_only_at_depth_edges(model):
    # a cabinet 2 m in front of the scanner, the wall 1.2 m behind it
    doc = room_doc(6.0, 4.5, furniture=[{"type": "cabinet", "id": "cab", "x": 3.0, "y": 3.25}],
                   spots=[[3.0, 1.0]], yaw=90.0)
    room = build_room(doc)
    spot = room.scan_spots[0]
    alpha = np.degrees(model.step_angles())
    psis = np.radians(np.arange(-16, 16.01, 0.5))             # across both vertical edges
    ghosts, spreads = _ghosts(model, room, spot, psis, alpha_mask=(alpha > 40) & (alpha < 110))
    assert len(ghosts) >= 5
    assert np.all(spreads > 0.1)                               # every ghost sits on a depth edge
    # a flat wall (the south wall, 1 m behind the scanner): no ghosts at all
    flat, _ = _ghosts(model, room, spot, np.radians(np.arange(165, 195.01, 0.5)),
                      alpha_mask=(alpha > 50) & (alpha < 110))
    assert flat == []
    # ghosts need the beam footprint: a 1-ray model makes none
    single = UTM30LXModel(LRFModelParams(sub_rays=1), seed=3)
    none, _ = _ghosts(single, room, spot, psis, alpha_mask=(alpha > 40) & (alpha < 110))
    assert none == []


# --------------------------------------------------------------------------
# dropouts and intensity
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def monitor_room():
    doc = room_doc(4.0, 4.0, furniture=[{"type": "desk", "id": "desk", "x": 2.0, "y": 3.55},
                                        {"type": "monitor", "id": "mon", "x": 2.0, "y": 3.6, "on": "desk"}],
                   spots=[[2.0, 2.2]], yaw=90.0)
    return build_room(doc)


def test_monitor_screen_drops_out(model, monitor_room):
    room = monitor_room
    spot = room.scan_spots[0]
    screen = room.material_index("screen")
    psis = np.radians(np.arange(-14, 14.01, 0.5))
    ranges, inten = model.scan_many(room, spot, psis)
    on_screen = np.array([model.true_hits(room, spot, p).material == screen for p in psis])
    assert on_screen.sum() > 500
    codes = ranges[on_screen] < DMIN
    assert codes.mean() >= 0.9
    assert set(np.unique(ranges[on_screen][codes])) <= {ERR_MEASUREMENT}
    # the white wall around it comes back
    wall = np.array([model.true_hits(room, spot, p).object_index == -1 for p in psis])
    assert (ranges[wall] >= DMIN).mean() > 0.98


def test_intensity_lower_for_dark_far_and_glancing(model, corridor, monitor_room):
    # far: the same wall material at 2 m and at 15 m, normal incidence
    spot = corridor.scan_spots[0]
    r, i = model.scanline(corridor, spot, 0.0, 0)
    a = np.degrees(model.step_angles())
    near = i[(np.abs(a + 90) < 2) & (r >= DMIN)]
    far = i[(np.abs(a - 90) < 2) & (r >= DMIN)]
    assert far.mean() < 0.3 * near.mean()
    # glancing: end wall at 6 m (normal) vs the side wall at 6 m range (cos 0.25)
    room = build_room(room_doc(12.0, 3.0, spots=[[6.0, 1.5]]))
    s = room.scan_spots[0]
    end_i, side_i = [], []
    for p in np.radians(np.arange(-3, 3.01, 0.5)):
        r, i = model.scanline(room, s, p, 0)
        hits = model.true_hits(room, s, p)
        ok = (r >= DMIN) & (np.abs(hits.t - 6.0) < 0.2)
        end_i.append(i[ok & (hits.cos_incidence > 0.95)])
    for p in np.radians(np.arange(13.0, 16.01, 0.5)):   # horizontal rays 14.5 deg off +x meet y = 3 at 6 m
        r, i = model.scanline(room, s, p, 0)
        hits = model.true_hits(room, s, p)
        side = (np.abs(hits.point[:, 1] - 3.0) < 1e-6) | (np.abs(hits.point[:, 1]) < 1e-6)
        ok = (r >= DMIN) & (np.abs(hits.t - 6.0) < 0.2) & side
        side_i.append(i[ok])
    end_i, side_i = np.concatenate(end_i), np.concatenate(side_i)
    assert len(end_i) > 10 and len(side_i) > 10
    assert side_i.mean() < 0.5 * end_i.mean()
    # dark: the monitor's screen against the white wall beside it (similar ranges)
    room = monitor_room
    s = room.scan_spots[0]
    screen = room.material_index("screen")
    dark, bright = [], []
    for p in np.radians(np.arange(-20, 20.01, 1.0)):
        r, i = model.scanline(room, s, p, 0)
        hits = model.true_hits(room, s, p)
        dark.append(i[hits.material == screen])
        bright.append(i[(hits.object_index == -1) & (hits.t < 2.0) & (r >= DMIN)])
    assert np.concatenate(dark).mean() < 0.1 * np.concatenate(bright).mean()
    # the noise-free model is monotonic in each factor
    e = model.expected_intensity
    assert e(0.8, 2.0) > e(0.8, 4.0) > e(0.8, 8.0) and e(0.8, 2.0) > e(0.2, 2.0) > e(0.02, 2.0)
    p = model.detection_probability
    assert p(0.8, 2.0) > 0.97 and p(0.02, 2.0) < 0.05 and p(0.8 * 0.05, 2.0) < p(0.8 * 0.5, 2.0)
    # data sheet: white to 30 m, 10 % reflectance to 10 m (detected about half of the time there)
    assert p(0.9, 30.0) == pytest.approx(0.5, abs=0.01) and p(0.1, 10.0) == pytest.approx(0.47, abs=0.03)


# --------------------------------------------------------------------------
# error codes
# --------------------------------------------------------------------------
def test_ranges_below_dmin_are_error_codes(model, office):
    spot = office.scan_spots[3]
    ranges, inten = model.scan_many(office, spot, np.arange(0, 360, 2.0) * math.pi / 180)
    low = ranges[ranges < 100]
    assert set(np.unique(low)) <= {1, 2, 3, 4, 5}
    assert np.all((ranges >= 100) | (ranges < DMIN))           # nothing between 23 mm and 0.1 m
    assert ranges.max() <= 30000 and inten.min() >= 0 and inten.max() <= 2 ** 15
    assert np.count_nonzero(ranges == ERR_MEASUREMENT) > 0     # dark things drop out


def test_too_near_no_object_and_out_of_range(model):
    room = build_room(room_doc(4.0, 3.0))
    # a hand-placed scanner 5 cm from the west wall: steps hitting it are "too near"
    spot = ScanSpot("near", (0.05, 1.5, 1.0))
    r, _ = model.scanline(room, spot, 0.0, 0)
    t, _ = model.true_ranges(room, spot, 0.0)
    assert np.all(r[t < 0.095] == ERR_TOO_NEAR) and np.count_nonzero(t < 0.095) > 10
    # outside the room looking away (alpha > 0 points to +x, away from it): nothing comes back
    spot = ScanSpot("out", (20.0, 1.5, 1.0))
    r, i = model.scanline(room, spot, 0.0, 0)
    away = model.step_angles() > 0.01
    assert np.all(r[away] == ERR_NO_OBJECT) and np.all(i[away] == 0)
    assert np.count_nonzero(r[~away] >= DMIN) > 10                # the room's outside, behind
    # a wall at 29.99 m: readings pushed past DMAX by noise say "out of range";
    # beyond 30 m there is no object
    long_room = build_room(room_doc(30.5, 3.0, spots=[[0.51, 1.5]]))
    s = long_room.scan_spots[0]
    ranges, _ = model.scan_many(long_room, s, np.radians(np.arange(-0.5, 0.51, 0.125)))
    a = np.degrees(model.step_angles())
    far = ranges[:, np.abs(a - 90) < 0.6]                     # true ranges 29.990 .. 29.992 m
    assert np.count_nonzero(far == ERR_OUT_OF_RANGE) > 0
    assert np.all((far == ERR_OUT_OF_RANGE) | (far == ERR_MEASUREMENT) | (far >= 29800))
    beyond = build_room(room_doc(31.0, 3.0, spots=[[0.5, 1.5]]))
    r, _ = model.scanline(beyond, beyond.scan_spots[0], 0.0, 0)
    assert np.all(r[np.abs(a - 90) < 1.0] == ERR_NO_OBJECT)


# --------------------------------------------------------------------------
# determinism and speed
# --------------------------------------------------------------------------
def test_determinism(model, office):
    spot = office.scan_spots[0]
    psis = np.radians([0.0, 0.5, 1.0, 90.0])
    r1, i1 = model.scan_many(office, spot, psis, [10, 11, 12, 190])
    r2, i2 = model.scan_many(office, spot, psis, [10, 11, 12, 190])
    assert np.array_equal(r1, r2) and np.array_equal(i1, i2)
    for k, (p, idx) in enumerate(zip(psis, [10, 11, 12, 190])):   # scanline == row of scan_many
        r, i = model.scanline(office, spot, p, idx)
        assert r.dtype == np.int32 and i.dtype == np.int32 and r.shape == (1081,)
        assert np.array_equal(r, r1[k]) and np.array_equal(i, i1[k])
    assert not np.array_equal(model.scanline(office, spot, 0.0, 11)[0], r1[0])          # index matters
    assert not np.array_equal(UTM30LXModel(seed=4).scanline(office, spot, 0.0, 10)[0], r1[0])
    other = office.scan_spots[1]
    assert not np.array_equal(model.scanline(office, ScanSpot(other.name, spot.location, spot.yaw,
                                                              spot.tilt_roll, spot.tilt_pitch), 0.0, 10)[0], r1[0])
    # a head angle per step (turning during the scan) equal to the scalar gives the same scan
    per_step = np.full((1, 1081), psis[1])
    r3, _ = model.scan_many(office, spot, per_step, [11])
    assert np.array_equal(r3[0], r1[1])


def test_full_spot_time(model, office, capsys):
    spot = office.scan_spots[7]
    psis = np.arange(720) * math.radians(0.5)
    t0 = time.perf_counter()
    ranges, inten = model.scan_many(office, spot, psis)
    dt = time.perf_counter() - t0
    valid = ranges >= DMIN
    with capsys.disabled():
        print(f"\n[lrf] full spot 720 x 1081 (x {model.params.sub_rays} sub-rays) in {dt:.2f} s; "
              f"{valid.mean() * 100:.1f} % valid, codes {np.bincount(ranges[~valid], minlength=6)[1:].tolist()}")
    assert ranges.shape == (720, 1081) and dt < 60.0
    assert valid.mean() > 0.95
