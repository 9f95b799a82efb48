"""Impacts from recorded trajectories: analytic drops and collisions, resting and sliding
contacts on a shaking floor, and a substepped (Bullet-like) simulation with known contacts."""
import math

import numpy as np
import pytest

from quake_addon.audio.impacts import ROOM, ImpactParameters, RoomGeometry, angular_velocity, detect_impacts
from quake_addon.errors import QuakeError
from quake_addon.geometry import quat_to_matrix

G = 9.81
HALF = 0.1
BOX = np.array([[-HALF] * 3, [HALF] * 3])


def _identity(T, O):
    q = np.zeros((T, O, 4))
    q[..., 0] = 1.0
    return q


def bounce_height(t, h, e):
    """Analytic drop from height h (bottom face above the floor) with restitution e.
    Returns the height of the bottom face and the list of (impact time, impact speed)."""
    events = []
    ts, v = math.sqrt(2 * h / G), math.sqrt(2 * G * h)
    segs = [(0.0, h, 0.0)]
    while v > 1e-4 and len(events) < 200:
        events.append((ts, v))
        segs.append((ts, 0.0, e * v))
        ts, v = ts + 2 * e * v / G, e * v
    rest_from = ts
    z = np.zeros_like(t)
    starts = np.array([s[0] for s in segs])
    for i, ti in enumerate(t):
        if ti >= rest_from:
            continue
        t0, z0, v0 = segs[np.searchsorted(starts, ti, side="right") - 1]
        tau = ti - t0
        z[i] = max(z0 + v0 * tau - 0.5 * G * tau * tau, 0.0)
    return z, events


def shaking(T, fps, amp=3.0, seed=0):
    """A horizontal room acceleration (m/s^2) of a few Hz: an earthquake-like shaking."""
    t = np.arange(T) / fps
    rng = np.random.default_rng(seed)
    a = np.zeros((T, 3))
    for f in (0.9, 1.7, 2.9, 4.3):
        ph = rng.uniform(0, 2 * np.pi, 2)
        a[:, 0] += amp / 2 * np.sin(2 * np.pi * f * t + ph[0])
        a[:, 1] += amp / 3 * np.sin(2 * np.pi * f * t + ph[1])
    return a


@pytest.mark.parametrize("fps", [60, 120])
def test_box_dropped_from_half_a_metre(fps):
    """0.5 m drop, restitution 0.3: impacts at the predicted times, speeds sqrt(2 g h) within 5 %."""
    T = int(2.0 * fps)
    t = np.arange(T) / fps
    z, truth = bounce_height(t, 0.5, 0.3)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = HALF + z
    imps = detect_impacts(t, pos, _identity(T, 1), [2.0], boxes=BOX[None], room=RoomGeometry(floor_z=0.0))
    audible = [i for i in imps if i.relative_speed >= 0.1]
    expected = [(ts, v) for ts, v in truth if v >= 0.1]        # 3.13, 0.94, 0.28 m/s
    assert len(expected) == 3 and len(audible) == 3
    for imp, (ts, v) in zip(audible[:2], expected[:2]):
        assert imp.partner_index == ROOM and imp.surface == "floor"
        assert abs(imp.time_s - ts) < 0.5 / fps
        assert imp.relative_speed == pytest.approx(v, rel=0.05)
        assert imp.normal_speed == pytest.approx(v, rel=0.05)
        assert imp.position[2] == pytest.approx(0.0, abs=0.005)
        assert imp.energy_proxy == pytest.approx(0.5 * 2.0 * imp.relative_speed ** 2)
    assert audible[0].relative_speed == pytest.approx(math.sqrt(2 * G * 0.5), rel=0.01)
    # The third bounce is tangled with the box coming to rest: within a frame, speed roughly.
    assert abs(audible[2].time_s - expected[2][0]) <= 1.0 / fps
    assert audible[2].relative_speed == pytest.approx(expected[2][1], rel=0.25)
    # Nothing after it comes to rest; no impact before the first contact.
    assert all(i.time_s < truth[-1][0] + 2.0 / fps for i in imps)
    assert imps[0].time_s == pytest.approx(truth[0][0], abs=0.5 / fps)


def test_sphere_first_cut_without_boxes():
    fps, T = 60, 60
    t = np.arange(T) / fps
    z, truth = bounce_height(t, 0.5, 0.3)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = 0.15 + z
    imps = detect_impacts(t, pos, _identity(T, 1), [1.0], size=[0.15])
    assert imps[0].surface == "floor"
    assert imps[0].relative_speed == pytest.approx(truth[0][1], rel=0.05)


@pytest.mark.parametrize("jitter_m", [5e-5, 1e-4])
def test_box_resting_on_shaking_floor_makes_no_impact(jitter_m):
    """Resting in the room frame (it moves with the floor) plus white jitter in position and
    orientation, while the room shakes at up to ~5 m/s^2: no impact at all.  The resting
    contact's support (-g_eff dt, 0.16 m/s per frame at 60 fps) must not count."""
    fps, T = 60, 600
    t = np.arange(T) / fps
    rng = np.random.default_rng(7)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = HALF
    pos += rng.normal(0, jitter_m, pos.shape)
    q = _identity(T, 1)
    q[..., 1:] += rng.normal(0, jitter_m, (T, 1, 3))
    a = shaking(T, fps)
    imps = detect_impacts(t, pos, q, [1.0], boxes=BOX[None], a_room=a)
    assert len(imps) == 0, [(i.time_s, i.relative_speed) for i in imps]
    # The plain |dv - g_eff dt| test would fire on every frame: show that it is really resting
    # contact the detector is rejecting, not an empty input.
    dv = np.diff(np.diff(pos[:, 0], axis=0), axis=0) * fps
    g_eff = np.array([0, 0, -G]) - a
    plain = np.linalg.norm(dv - g_eff[1:-1] / fps, axis=1)
    assert np.mean(plain > 0.05) > 0.95


def test_approach_guard_alone_rejects_jitter_spikes():
    """With the noise floor switched off, jitter spikes pass the velocity test but not the
    approach test: the report counts them as candidates that did not approach."""
    fps, T = 60, 600
    t = np.arange(T) / fps
    rng = np.random.default_rng(11)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = HALF
    pos += rng.normal(0, 5e-5, pos.shape)
    imps = detect_impacts(t, pos, _identity(T, 1), [1.0], boxes=BOX[None], a_room=shaking(T, fps),
                          noise_sigmas=0.0, dv_threshold=0.02)
    assert len(imps) == 0
    assert imps.report["candidates"] > 0
    assert imps.report["not_approaching"] + imps.report["not_pushed_apart"] == imps.report["candidates"]


def test_box_sliding_at_constant_speed_makes_no_impact():
    fps, T = 60, 300
    t = np.arange(T) / fps
    rng = np.random.default_rng(5)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 0] = -1.0 + 0.6 * t
    pos[:, 0, 1] = 0.2 * t
    pos[:, 0, 2] = HALF
    pos += rng.normal(0, 5e-5, pos.shape)
    room = RoomGeometry(floor_z=0.0, polygon=np.array([[-3, -3], [3, -3], [3, 3], [-3, 3]]))
    imps = detect_impacts(t, pos, _identity(T, 1), [1.0], boxes=BOX[None], a_room=shaking(T, fps, seed=2),
                          room=room)
    assert len(imps) == 0


def test_two_boxes_collide_mid_air():
    """Both in free fall, closing horizontally at 3.1 m/s; restitution 0.5: one impact, right partner."""
    fps, T = 60, 40
    t = np.arange(T) / fps
    m1, m2, e = 1.0, 3.0, 0.5
    va, vb = 2.1, -1.0
    tc = (1.0 - 2 * HALF) / (va - vb)
    u = (m1 * va + m2 * vb) / (m1 + m2)
    va2, vb2 = u - e * m2 / (m1 + m2) * (va - vb), u + e * m1 / (m1 + m2) * (va - vb)
    pos = np.zeros((T, 2, 3))
    pos[:, 0, 0] = np.where(t < tc, -0.5 + va * t, -0.5 + va * tc + va2 * (t - tc))
    pos[:, 1, 0] = np.where(t < tc, 0.5 + vb * t, 0.5 + vb * tc + vb2 * (t - tc))
    pos[:, 1, 1] = 0.03
    pos[:, :, 2] = (2.5 - 0.5 * G * t * t)[:, None]
    imps = detect_impacts(t, pos, _identity(T, 2), [m1, m2], boxes=np.stack([BOX, BOX]))
    assert len(imps) == 1
    imp = imps[0]
    assert {imp.object_index, imp.partner_index} == {0, 1}
    assert imp.object_index == 0            # the lighter body, whose velocity jumps more
    assert imp.surface == "object"
    assert imp.time_s == pytest.approx(tc, abs=0.5 / fps)
    assert imp.relative_speed == pytest.approx(va - vb, rel=0.05)
    assert imp.normal == pytest.approx([-1, 0, 0], abs=1e-6)
    mu = m1 * m2 / (m1 + m2)
    assert imp.energy_proxy == pytest.approx(0.5 * mu * imp.relative_speed ** 2)
    assert imps.report["pair_duplicates"] == 1


def test_box_struck_while_resting_on_floor_names_the_striker():
    """A box resting on the floor is hit from the side: its partner is the other box, not the floor."""
    fps, T = 60, 60
    t = np.arange(T) / fps
    va, tc = 2.0, 0.3
    pos = np.zeros((T, 2, 3))
    pos[:, :, 2] = HALF
    pos[:, 0, 0] = np.where(t < tc, -0.8 + va * t, -0.8 + va * tc + 0.2 * (t - tc))          # striker
    pos[:, 1, 0] = np.where(t < tc, -0.8 + va * tc + 2 * HALF, -0.8 + va * tc + 2 * HALF + 1.8 * (t - tc))
    imps = detect_impacts(t, pos, _identity(T, 2), [1.0, 1.0], boxes=np.stack([BOX, BOX]))
    assert len(imps) == 1
    assert {imps[0].object_index, imps[0].partner_index} == {0, 1}
    assert imps[0].relative_speed == pytest.approx(va, rel=0.05)


def test_box_hits_a_wall():
    fps, T = 60, 60
    t = np.arange(T) / fps
    v0 = 1.5
    tw = (1.0 - HALF) / v0 + 0.004
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 0] = np.where(t < tw, v0 * (t - 0.004), (1.0 - HALF) - 0.3 * (t - tw))
    pos[:, 0, 2] = HALF
    room = RoomGeometry(floor_z=0.0, polygon=np.array([[-2, -2], [1, -2], [1, 2], [-2, 2]]))
    imps = detect_impacts(t, pos, _identity(T, 1), [1.0], boxes=BOX[None], room=room)
    assert len(imps) == 1
    assert imps[0].surface == "wall" and imps[0].partner_index == ROOM
    assert imps[0].normal == pytest.approx([-1, 0, 0])
    assert imps[0].relative_speed == pytest.approx(v0, rel=0.05)
    assert imps[0].time_s == pytest.approx(tw, abs=0.5 / fps)


def test_rocking_box_lands_on_its_raised_edge():
    """A box rocking about one bottom edge falls back flat: the impact is mostly rotational; its
    contact is the landing edge (closing at omega * width), not the pivot edge (at rest)."""
    fps, T = 60, 30
    t = np.arange(T) / fps
    hx, hz, w0, phi0, e = 0.1, 0.2, 2.0, 0.3, 0.3
    tc = phi0 / w0 + 0.003
    phi = np.where(t < tc, phi0 - w0 * (t - 0.003), -e * w0 * (t - tc))
    pos, q = np.zeros((T, 1, 3)), np.zeros((T, 1, 4))
    for i, ph in enumerate(phi):
        pivot = np.array([hx, 0, -hz]) if ph >= 0 else np.array([-hx, 0, -hz])   # object space
        q[i, 0] = [math.cos(ph / 2), 0, math.sin(ph / 2), 0]
        pos[i, 0] = np.array([pivot[0], 0, 0]) - quat_to_matrix(q[i, 0]) @ pivot
    box = np.array([[-hx, -0.1, -hz], [hx, 0.1, hz]])
    imps = detect_impacts(t, pos, q, [1.0], boxes=box[None])
    assert len(imps) == 1
    assert imps[0].surface == "floor"
    assert imps[0].time_s == pytest.approx(tc, abs=0.5 / fps)
    assert imps[0].normal_speed == pytest.approx(w0 * 2 * hx, rel=0.08)
    assert imps[0].position[0] == pytest.approx(-hx, abs=0.01)


def test_spinning_box_in_free_flight_makes_no_impact():
    fps, T = 60, 40
    t = np.arange(T) / fps
    w = np.array([3.0, -7.0, 11.0])
    ang = np.linalg.norm(w) * t
    q = np.zeros((T, 1, 4))
    q[:, 0, 0] = np.cos(ang / 2)
    q[:, 0, 1:] = np.sin(ang / 2)[:, None] * (w / np.linalg.norm(w))
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = 3.0 - 0.5 * G * t * t
    pos[:, 0, 0] = 0.7 * t
    omega = angular_velocity(q, t)
    assert omega[5, 0] == pytest.approx(w, rel=1e-6)
    assert detect_impacts(t, pos, q, [1.0], boxes=BOX[None]) == []


def test_quaternion_convention():
    """(w, x, y, z), object -> room: 90 degrees about z maps x to y."""
    s = math.sqrt(0.5)
    R = quat_to_matrix(np.array([s, 0, 0, s]))
    assert R @ np.array([1.0, 0, 0]) == pytest.approx([0, 1, 0])


# ---------------------------------------------------------------- Bullet-like simulation

def simulate_box(a_room_fn, duration, fps=60, substeps=10, e=0.3, mu=0.5, rest_speed=0.05):
    """A non-rotating box on the floor of a shaking room, in the room frame: semi-implicit
    Euler with substeps (as Bullet), gravity set once per frame (as the add-on's
    frame_change_pre handler), restitution e above rest_speed and none below, Coulomb
    friction.  Returns times, positions, a_room per frame and the true impacts
    [(time, normal approach speed, relative speed)]."""
    h = 1.0 / (fps * substeps)
    n = int(round(duration * fps)) + 1
    x = np.array([0.0, 0.0, HALF])
    v = np.zeros(3)
    pos, acc, truth = np.zeros((n, 3)), np.zeros((n, 3)), []
    pos[0], acc[0] = x, a_room_fn(0.0)
    for f in range(1, n):
        g_eff = np.array([0, 0, -G]) - a_room_fn((f - 1) / fps)
        for s in range(substeps):
            v = v + g_eff * h
            x = x + v * h
            if x[2] < HALF:
                vn = v[2]
                if vn < 0:
                    if -vn > max(0.03, -g_eff[2] * h * 1.5):     # not the per-substep support
                        truth.append(((f - 1) / fps + (s + 1) * h, -vn, float(np.linalg.norm(v))))
                    jn = -vn * (1 + (e if -vn > rest_speed else 0.0))
                    v[2] += jn
                    sp = np.linalg.norm(v[:2])
                    if sp > 0:
                        v[:2] -= v[:2] / sp * min(sp, mu * jn)
                x[2] = HALF
        pos[f], acc[f] = x, a_room_fn(f / fps)
    return np.arange(n) / fps, pos, acc, truth


def test_simulated_stick_slip_on_horizontal_shaking_makes_no_impact():
    """Friction-limited sliding back and forth (6 m/s^2 against mu g = 4.9 m/s^2), never leaving
    the floor: the simulation has no impact and the detector finds none."""
    def a_fn(t):
        return np.array([6 * np.sin(2 * np.pi * 1.3 * t) + 3 * np.sin(2 * np.pi * 3.1 * t),
                         4 * np.sin(2 * np.pi * 0.9 * t + 1), 0.0])
    t, pos, acc, truth = simulate_box(a_fn, 20.0)
    assert truth == []
    assert np.sum(np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)) > 1.0   # it really slides
    imps = detect_impacts(t, pos[:, None], _identity(len(t), 1), [2.0], boxes=BOX[None], a_room=acc)
    assert len(imps) == 0


def test_simulated_vertical_shaking_lift_off_and_landing():
    """Vertical shaking beyond g throws the box up; every landing above 0.5 m/s is found within
    one frame with its relative speed within 10 %, and every reported impact is a real one."""
    def a_fn(t):
        return np.array([4 * np.sin(2 * np.pi * 1.3 * t), 0.0, 13 * np.sin(2 * np.pi * 2.0 * t) * (t > 1)])
    fps = 60
    t, pos, acc, truth = simulate_box(a_fn, 10.0, fps=fps)
    imps = detect_impacts(t, pos[:, None], _identity(len(t), 1), [2.0], boxes=BOX[None], a_room=acc)
    tt = np.array([a for a, _, _ in truth])
    landings = [(a, vn, vr) for a, vn, vr in truth if vn >= 0.5]
    assert len(landings) >= 15
    for a, vn, vr in landings:
        near = [i for i in imps if abs(i.time_s - a) <= 1.0 / fps]
        assert len(near) == 1, (a, [(i.time_s, i.relative_speed) for i in imps])
        assert near[0].relative_speed == pytest.approx(vr, rel=0.10)
    for i in imps:
        assert np.min(np.abs(tt - i.time_s)) <= 1.0 / fps


def test_bad_inputs_raise():
    t = np.arange(10) / 60
    pos = np.zeros((10, 1, 3))
    with pytest.raises(QuakeError, match="quaternions"):
        detect_impacts(t, pos, np.zeros((10, 2, 4)), [1.0], size=[0.1])
    with pytest.raises(QuakeError, match="increasing"):
        detect_impacts(t[::-1], pos, _identity(10, 1), [1.0], size=[0.1])
    with pytest.raises(QuakeError, match="a_room"):
        detect_impacts(t, pos, _identity(10, 1), [1.0], size=[0.1], a_room=np.zeros((9, 3)))
    with pytest.raises(QuakeError, match="size"):
        detect_impacts(t, pos, _identity(10, 1), [1.0])
    assert detect_impacts(t[:2], pos[:2], _identity(2, 1), [1.0], size=[0.1]) == []


def test_parameters_are_documented_defaults():
    p = ImpactParameters()
    assert p.dv_threshold == 0.05 and p.merge_frames == 2 and p.min_approach_speed == 0.03
