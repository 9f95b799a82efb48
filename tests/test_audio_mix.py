"""Playback rules (thesis 3.6.2 Algorithm 2 and the plausible rule) and the stereo mixer."""
import math
from fractions import Fraction

import numpy as np
import pytest
import soundfile

from quake_addon.audio.collision_sounds import SoundLibrary, extract_library
from quake_addon.audio.impacts import Impact, detect_impacts
from quake_addon.audio.mixer import (
    RenderReport, frame_to_sample, mix, peak_limit, pitch_shift, render_events, sample_to_frame, write_mix)
from quake_addon.audio.playback import (
    Listener, PlausiblePlaybackRule, SoundEvent, ThesisPlaybackRule, pan_gains, plan_sounds)
from quake_addon.errors import QuakeError

from conftest import SAMPLES

RATE = 48000
CEILING = 10 ** (-1 / 20)


@pytest.fixture(scope="module")
def library():
    return extract_library([SAMPLES / "sounds"])


def _click_clip(lead=2000, tail_s=0.05):
    """Silence, then a unit impulse followed by a short decaying tone: the attack is one sample."""
    t = np.arange(int(tail_s * RATE)) / RATE
    x = np.zeros(lead + t.size)
    x[lead:] = 0.6 * np.exp(-t / 0.01) * np.cos(2 * np.pi * 300 * t)
    x[lead] = 1.0
    return x


@pytest.fixture(scope="module")
def clicks():
    return SoundLibrary.from_signals([("click.wav", _click_clip(), RATE)])


def imp(t, rvel, obj=0, partner=-1, mass=1.0, size=0.15, pos=(0.0, 2.0, 1.6)):
    return Impact(frame=int(t * 60), time_s=t, object_index=obj, partner_index=partner,
                  relative_speed=rvel, position=np.array(pos, float),
                  energy_proxy=0.5 * mass * rvel ** 2, normal_speed=rvel, mass=mass, size=size)


# ------------------------------------------------------------------ thesis rule (Algorithm 2)

def test_thesis_rule_threshold_and_three_percent(library):
    rng = np.random.default_rng(0)
    slow = [imp(0.01 * i, v) for i, v in enumerate(rng.uniform(0.0, 0.0999, 2000))]
    fast = [imp(20 + 0.01 * i, v) for i, v in enumerate(rng.uniform(0.1, 3.0, 4000))]
    plan = plan_sounds(slow + fast, ThesisPlaybackRule(seed=1), library)
    assert plan.report["skipped_below_threshold"] == 2000
    assert all(e.time_s >= 20 for e in plan)                 # nothing below 10 cm/s ever plays
    n, p = 4000, 0.03
    sd = math.sqrt(n * p * (1 - p))
    assert abs(len(plan) - n * p) < 4 * sd                    # binomial(4000, 0.03): 120 +- 43
    assert plan.report["played"] + plan.report["skipped_random_gate"] == 4000
    # Over many seeds the rate converges on p_theta.
    rates = [len(ThesisPlaybackRule(seed=s).plan(fast, library)) / n for s in range(20)]
    assert np.mean(rates) == pytest.approx(0.03, abs=0.003)
    for e in plan:
        assert 0.5 <= e.pitch <= 2.0 and e.pan == 0.0
        src = (slow + fast)[e.impact_index]
        assert e.gain == pytest.approx(min(0.15 * src.relative_speed, 1.0))
        assert e.clip_id in library.ids


def test_thesis_rule_pitch_uniform_and_seeded(library):
    fast = [imp(0.01 * i, 1.0) for i in range(3000)]
    rule = ThesisPlaybackRule(p_theta=1.0, seed=4)
    a, b = rule.plan(fast, library), rule.plan(fast, library)
    assert a == b
    pitches = np.array([e.pitch for e in a])
    assert pitches.mean() == pytest.approx(1.25, abs=0.03)    # uniform on [0.5, 2]
    assert len({e.clip_id for e in a}) == len(library)         # random choice over all sounds
    assert ThesisPlaybackRule(p_theta=1.0, seed=5).plan(fast, library) != a


# ------------------------------------------------------------------ plausible rule

def test_plausible_plays_every_impact_above_threshold(library):
    rng = np.random.default_rng(2)
    speeds = rng.uniform(0.0, 3.0, 500)
    sizes = np.exp(rng.uniform(np.log(0.03), np.log(1.0), 7))
    imps = [imp(0.05 * i, v, obj=i % 7, size=sizes[i % 7]) for i, v in enumerate(speeds)]
    plan = plan_sounds(imps, PlausiblePlaybackRule(seed=0), library)
    assert len(plan) == int(np.sum(speeds >= 0.1))
    assert plan.report["skipped_below_threshold"] == int(np.sum(speeds < 0.1))
    assert plan.report["skipped_random_gate"] == 0
    ids = [e.clip_id for e in plan]
    assert all(a != b for a, b in zip(ids, ids[1:]))           # never the same clip twice in a row
    assert len(set(ids)) >= 12                                 # variety across sizes
    assert [e.time_s for e in plan] == sorted(e.time_s for e in plan)


def test_plausible_heavier_objects_sound_lower(library):
    light = [imp(0.1 * i, 1.0, obj=0, mass=0.3, size=0.05) for i in range(50)]
    heavy = [imp(0.1 * i + 0.05, 1.0, obj=1, mass=8.0, size=0.5) for i in range(50)]
    plan = plan_sounds(light + heavy, PlausiblePlaybackRule(seed=3), library)
    p_light = [e.pitch for e in plan if e.object_index == 0]
    p_heavy = [e.pitch for e in plan if e.object_index == 1]
    assert len(p_light) == len(p_heavy) == 50
    assert max(p_heavy) < min(p_light)
    rule = PlausiblePlaybackRule()
    assert rule.base_pitch(8.0, 0.5) < rule.base_pitch(1.0, 0.2) < rule.base_pitch(0.125, 0.05)
    assert rule.base_pitch(8.0, 0.5) == pytest.approx(0.5)     # 8^(-1/3)
    # Larger objects get duller clips (lower spectral centroid).
    cent = {c.clip_id: c.hit.spectral_centroid_hz for c in library}
    c_light = np.mean([cent[e.clip_id] for e in plan if e.object_index == 0])
    c_heavy = np.mean([cent[e.clip_id] for e in plan if e.object_index == 1])
    assert c_heavy < 0.7 * c_light


def test_plausible_pans_by_direction_and_attenuates_with_distance(library):
    lis = Listener(position=(0, 0, 1.6), forward=(0, 1, 0))
    left = imp(0.0, 1.0, pos=(-2.0, 0.0, 1.6))
    right = imp(0.5, 1.0, obj=1, pos=(2.0, 0.0, 1.6))
    ahead_far = imp(1.0, 1.0, obj=2, pos=(0.0, 4.0, 1.6))
    ahead_near = imp(1.5, 1.0, obj=3, pos=(0.0, 2.0, 1.6))
    plan = plan_sounds([left, right, ahead_far, ahead_near], PlausiblePlaybackRule(seed=0), library, lis)
    ev = {e.object_index: e for e in plan}
    assert ev[0].pan == pytest.approx(-1.0) and ev[1].pan == pytest.approx(1.0)
    gl, gr = pan_gains(ev[0].pan)
    assert gl == pytest.approx(1.0) and gr == pytest.approx(0.0, abs=1e-12)
    assert abs(ev[2].pan) < 1e-9
    assert ev[2].gain == pytest.approx(ev[3].gain / 2)           # 1/r: twice as far, half
    # Turning round swaps the sides.
    back = plan_sounds([left], PlausiblePlaybackRule(seed=0), library, Listener(forward=(0, -1, 0)))
    assert back[0].pan == pytest.approx(1.0)
    l, r = pan_gains(0.0)
    assert l * l + r * r == pytest.approx(1.0) and l == pytest.approx(r)


def test_plausible_gain_law_and_compressor(library):
    rule = PlausiblePlaybackRule(spatialize=False)
    g = [rule.impact_gain(imp(0, v, mass=m)) for v, m in ((0.2, 1.0), (1.0, 1.0), (3.0, 1.0), (3.0, 50.0))]
    assert g == sorted(g)                                      # louder with speed and mass
    assert max(g) <= 10 ** (-3 / 20) + 1e-12                   # ceiling -3 dBFS
    # Below the compressor threshold the gain is k_e * rvel * sqrt(m / m_ref).
    quiet = imp(0, 0.2, mass=0.25)
    assert rule.impact_gain(quiet) == pytest.approx(0.15 * 0.2 * 0.5)
    # Above it, 1/ratio of the level increase: +9.54 dB in gives +3.18 dB out.
    a, b = rule.compress(0.2), rule.compress(0.2 * 3)
    assert 20 * math.log10(b / a) == pytest.approx(20 * math.log10(3) / 3, rel=1e-6)


def test_plausible_refractory_and_determinism(library):
    imps = [imp(1.0, 1.0), imp(1.01, 1.0), imp(1.05, 1.0), imp(1.01, 1.0, obj=1)]
    rule = PlausiblePlaybackRule(seed=9)
    plan = plan_sounds(imps, rule, library)
    assert plan.report["skipped_refractory"] == 1              # the 10 ms repeat of one pair
    assert len(plan) == 3
    assert plan_sounds(imps, rule, library) == plan
    many = [imp(0.1 * i, 1.0, obj=i % 3) for i in range(60)]
    assert plan_sounds(many, PlausiblePlaybackRule(seed=1), library) != plan_sounds(many, PlausiblePlaybackRule(seed=2), library)


def test_plausible_no_sound_for_resting_box_on_shaking_floor(library):
    """End to end: a box resting on a shaking floor (with jitter) makes no impact and no sound."""
    fps, T = 60, 600
    t = np.arange(T) / fps
    rng = np.random.default_rng(0)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = 0.1
    pos += rng.normal(0, 5e-5, pos.shape)
    q = np.zeros((T, 1, 4))
    q[..., 0] = 1
    a = np.zeros((T, 3))
    a[:, 0] = 3 * np.sin(2 * np.pi * 1.5 * t)
    imps = detect_impacts(t, pos, q, [1.0], boxes=np.array([[[-0.1] * 3, [0.1] * 3]]), a_room=a)
    assert len(plan_sounds(imps, PlausiblePlaybackRule(), library)) == 0


# ------------------------------------------------------------------ mixer

def test_frame_sample_alignment_exact():
    assert frame_to_sample(7200, 60) == 7200 * 800
    assert frame_to_sample(1, 75) == 640
    n = 36000
    assert frame_to_sample(n, 30000 / 1001) == round(Fraction(n) * 48000 * 1001 / 30000)
    assert frame_to_sample(n, Fraction(30000, 1001)) == 57657600
    for f in (0, 1, 59, 1000, 7199):
        assert sample_to_frame(frame_to_sample(f, 60), 60) == f


@pytest.mark.parametrize("pitch", [1.0, 2.0, 0.5, 1.37])
def test_events_land_at_the_exact_sample(clicks, pitch):
    """The clip's attack sample (its onset, scaled by 1/pitch) lands on round(time * rate)."""
    clip = clicks.clips[0]
    assert clip.onset > 0
    y = pitch_shift(clip.audio, pitch)
    o = int(round(clip.onset / pitch))
    times = [0.25, 0.5 + 1 / 60, 1.23456]
    events = [SoundEvent(tt, clip.clip_id, pitch, 0.5, 0.0, 0) for tt in times]
    out = render_events(events, clicks, 2.0)
    assert out.shape == (96000, 2)
    g = 0.5 * math.sqrt(0.5)                                   # gain x centre pan
    for tt in times:
        k = int(round(tt * RATE))
        assert np.allclose(out[k - o:k - o + y.size, 0], g * y, atol=1e-12)
        assert np.all(out[k - o - 500:k - o, 0] == 0)
        if pitch == 1.0:
            assert out[k, 0] == pytest.approx(g * clip.audio[clip.onset])


@pytest.mark.parametrize("pitch", [2.0, 0.5, 1.37, 0.73])
def test_pitch_shift_keeps_time_zero(pitch):
    """Resampling keeps sample 0 at time 0: an impulse at i comes out at i / pitch (+-1)."""
    x = np.zeros(4000)
    x[1000] = 1.0
    y = pitch_shift(x, pitch)
    assert abs(int(np.argmax(np.abs(y))) - 1000 / pitch) <= 1.0


def test_pitch_shift_changes_length_and_frequency():
    t = np.arange(RATE) / RATE
    x = np.sin(2 * np.pi * 440 * t)
    y = pitch_shift(x, 2.0)
    assert y.size == RATE // 2
    f = np.fft.rfftfreq(y.size, 1 / RATE)[np.argmax(np.abs(np.fft.rfft(y)))]
    assert f == pytest.approx(880, abs=3)
    with pytest.raises(QuakeError):
        pitch_shift(x, 0.0)


def test_pan_places_sound_in_one_channel(clicks):
    cid = clicks.ids[0]
    out = render_events([SoundEvent(0.1, cid, 1.0, 0.8, -1.0, 0), SoundEvent(0.5, cid, 1.0, 0.8, 1.0, 0)],
                        clicks, 1.0)
    assert np.max(np.abs(out[:RATE // 3, 1])) < 1e-12 and np.max(np.abs(out[:RATE // 3, 0])) > 0.7
    assert np.max(np.abs(out[RATE // 3:, 0])) < 1e-12 and np.max(np.abs(out[RATE // 3:, 1])) > 0.7


def test_dense_loud_mix_never_exceeds_minus_1_dbfs(library, tmp_path):
    rng = np.random.default_rng(5)
    events = [SoundEvent(float(tt), library.ids[int(rng.integers(len(library)))], float(rng.uniform(0.5, 2)),
                         1.0, float(rng.uniform(-1, 1)), 0) for tt in rng.uniform(0, 3.0, 400)]
    rep = RenderReport()
    coll = render_events(events, library, 3.0, report=rep)
    assert rep.rendered + rep.outside == 400 and rep.peak > 3.0            # far over full scale
    rumble = 0.85 * np.sin(2 * np.pi * 30 * np.arange(3 * RATE) / RATE)
    figures = {}
    out = mix(rumble, coll, RATE, 60, n_frames=180, figures=figures)
    assert out.shape == (3 * RATE, 2) and out.dtype == np.float32
    assert np.max(np.abs(out)) <= CEILING
    assert figures["peak_dbfs"] <= -1.0 and figures["pre_limiter_peak_dbfs"] > 9
    # Written as 16-bit stereo at 48 kHz and read back, still at or below -1 dBFS (+1 LSB).
    fig = write_mix(tmp_path / "mix.wav", rumble, events, library, frame_rate=60, n_frames=180)
    data, rate = soundfile.read(str(tmp_path / "mix.wav"), dtype="float64")
    info = soundfile.info(str(tmp_path / "mix.wav"))
    assert rate == 48000 and info.channels == 2 and info.subtype == "PCM_16" and data.shape == (144000, 2)
    assert np.max(np.abs(data)) <= CEILING + 1 / 32768
    assert fig["collisions"]["rendered"] == rep.rendered


def test_limiter_leaves_quiet_parts_alone():
    x = np.zeros((RATE, 2))
    x[:, 0] = 0.3 * np.sin(2 * np.pi * 200 * np.arange(RATE) / RATE)
    x[RATE // 2, 0] = 3.0                                      # one spike
    y, frac = peak_limit(x, CEILING)
    assert np.max(np.abs(y)) <= CEILING
    far = np.r_[0:RATE // 2 - 2000, RATE // 2 + 2000:RATE]
    assert np.array_equal(y[far], x[far])                     # gain 1 away from the spike
    assert 0 < frac < 0.05


def test_total_length_follows_duration_and_frames(clicks):
    assert render_events([], clicks, 3.5).shape == (168000, 2)
    assert mix(None, np.zeros((10, 2)), RATE, 60, n_frames=210).shape == (168000, 2)
    assert mix(np.zeros(5), None, RATE, 30000 / 1001, n_frames=300).shape == (480480, 2)


def test_rumble_alone_passes_unchanged_when_quiet():
    from quake_addon.audio.ground_rumble import make_rumble
    rng = np.random.default_rng(0)
    dt = 0.01
    acc = np.cumsum(rng.normal(0, 0.3, (3000, 3)), axis=0)
    acc = (acc - acc.mean(axis=0)) * np.hanning(3000)[:, None]
    rumble, _ = make_rumble(acc, dt, intensity=4.0)
    assert np.max(np.abs(rumble)) <= CEILING
    out = mix(rumble, None, RATE, 100, n_frames=3000)
    assert out.shape == (rumble.size, 2)
    assert np.array_equal(out[:, 0], rumble) and np.array_equal(out[:, 1], rumble)
    quiet = np.zeros((rumble.size, 2))
    assert np.array_equal(mix(rumble, quiet, RATE, 100)[:, 0], rumble)


def test_drop_to_wav_end_to_end(library, tmp_path):
    """A box dropped 0.5 m: its impact's sound starts at the impact's sample of the final WAV."""
    fps, T = 60, 90
    t = np.arange(T) / fps
    g = 9.81
    t1 = math.sqrt(2 * 0.5 / g)
    z = np.where(t < t1, 0.5 - 0.5 * g * t * t, 0.0)          # lands dead (no bounce)
    pos = np.zeros((T, 1, 3))
    pos[:, 0, 2] = 0.1 + z
    q = np.zeros((T, 1, 4))
    q[..., 0] = 1
    imps = detect_impacts(t, pos, q, [1.0], boxes=np.array([[[-0.1] * 3, [0.1] * 3]]))
    assert len(imps) == 1
    plan = plan_sounds(imps, PlausiblePlaybackRule(seed=0), library, Listener(position=(0, -2, 0.1)))
    assert len(plan) == 1 and abs(plan[0].pan) < 1e-9
    fig = write_mix(tmp_path / "drop.wav", None, plan, library, frame_rate=fps, n_frames=T,
                    plan_report=plan.report)
    data, _ = soundfile.read(str(tmp_path / "drop.wav"), dtype="float64")
    assert data.shape == (frame_to_sample(T, fps), 2)
    first = int(np.flatnonzero(np.abs(data[:, 0]) > 0.1 * np.max(np.abs(data[:, 0])))[0])
    onset = int(round(imps[0].time_s * RATE))
    assert abs(imps[0].time_s - t1) < 0.5 / fps
    assert onset - 1 <= first <= onset + 1                    # the attack on the impact's sample
    assert fig["plan"]["played"] == 1


def test_render_rejects_unknown_clip_and_rate(clicks):
    with pytest.raises(QuakeError, match="nope"):
        render_events([SoundEvent(0.0, "nope", 1.0, 1.0, 0.0, 0)], clicks, 1.0)
    with pytest.raises(QuakeError, match="rate"):
        render_events([], clicks, 1.0, rate=44100)
