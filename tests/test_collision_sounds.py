"""Collision sound extraction (thesis 3.4): splitting heuristic on real clips, library I/O, figure."""
import json
import shutil

import numpy as np
import pytest
import soundfile

from quake_addon.audio.collision_sounds import (
    LIBRARY_RATE, SoundLibrary, SplitParameters, extract_library, normalised_level, plot_split,
    smoothed_level, split_clip, to_mono_48k)
from quake_addon.audio.wav import read_audio
from quake_addon.errors import QuakeError

from conftest import SAMPLES

SOUNDS = SAMPLES / "sounds"
CLIPS = sorted(SOUNDS.rglob("*.ogg"))
RATE = LIBRARY_RATE
P = SplitParameters()
W = P.window(RATE)


def _mono(path):
    data, rate = read_audio(path)
    return to_mono_48k(data, rate)


def _assert_cuts(x, hits):
    """Every hit's cut points are where the normalised level crosses the thresholds."""
    level, top = normalised_level(x, RATE)
    assert top > 0
    for h in hits:
        assert 0 <= h.start <= h.onset < h.end <= x.size
        assert level[h.start:h.end].max() > P.peak_level            # contains a collision peak
        if h.start > 0:
            # The quiet 10 ms window [start, start + w) is below the silence level; the level
            # rises through it right after.
            assert level[h.start + W - 1] < P.silence_level <= level[h.start + W]
            assert h.onset >= h.start + W
        # The attack: the first sample from there at 10 % of the hit's peak.
        seg = np.abs(x[h.start:h.end])
        assert abs(x[h.onset]) >= P.attack_fraction * seg.max()
        first_peak = h.start + int(np.argmax(level[h.start:h.end] > P.peak_level))
        quiet_before = np.flatnonzero(level[:first_peak] < P.silence_level)
        lead_from = int(quiet_before[-1]) + 1 if quiet_before.size else 0      # the level crossing
        assert lead_from == (h.start + W if h.start > 0 else lead_from)
        assert np.all(np.abs(x[lead_from:h.onset]) < P.attack_fraction * seg.max())
        if h.end < x.size:
            assert level[h.end - 1] < P.silence_level <= level[h.end - 2]
        # Between the cuts the level never drops to silence (one sound, not two).
        inner = level[lead_from:h.end - 1]
        assert np.all(inner >= P.silence_level)


def test_bundled_clips_present_with_licenses():
    assert len(CLIPS) == 22
    assert (SOUNDS / "README.md").exists()
    assert (SOUNDS / "minetest_cc0" / "minetest_default_README_licenses.txt").exists()
    assert len(list((SOUNDS / "kenney_starterkits_cc0").glob("LICENSE_*.md"))) == 2


@pytest.mark.parametrize("path", CLIPS, ids=[p.name for p in CLIPS])
def test_every_real_clip_yields_hits_cut_at_thresholds(path):
    x = _mono(path)
    hits = split_clip(x, RATE)
    assert len(hits) >= 1
    _assert_cuts(x, hits)
    for h in hits:
        assert h.peak > 0 and 0 < h.rms <= h.peak
        assert 100 < h.spectral_centroid_hz < RATE / 2
        assert h.duration_s == pytest.approx((h.end - h.start) / RATE)


def test_real_clips_concatenated_with_gaps_split_back():
    """Three real recordings, levelled and separated by 150 ms of silence: exactly three hits,
    each starting in the silence before its clip and ending before the next one."""
    names = ["default_dug_metal.1.ogg", "City-Builder_removal-a.ogg", "default_dig_choppy.2.ogg"]
    parts, starts = [], []
    gap = np.zeros(int(0.15 * RATE))
    pos = gap.size
    for n in names:
        x = _mono(next(p for p in CLIPS if p.name == n))
        x = x / smoothed_level(x, RATE).max()          # equal loudest-10-ms level
        parts += [gap, x]
        starts.append(pos)
        pos += gap.size + x.size
    parts.append(gap)
    sig = np.concatenate(parts) * 0.2
    hits = split_clip(sig, RATE)
    assert len(hits) == 3
    _assert_cuts(sig, hits)
    for h, s0, n in zip(hits, starts, names):
        alone = split_clip(_mono(next(p for p in CLIPS if p.name == n)), RATE)[0]
        # The clip's own hit, shifted to where it was placed (within the 10 ms lead-in).
        assert s0 - W <= h.start <= s0 + alone.onset
        assert abs(h.onset - (s0 + alone.onset)) <= W
        assert h.end <= s0 + alone.end + W


def test_three_synthetic_decaying_hits():
    rng = np.random.default_rng(3)
    n = int(1.5 * RATE)
    x = np.zeros(n)
    onsets = [int(0.1 * RATE), int(0.6 * RATE), int(1.1 * RATE)]
    for k, (o, amp) in enumerate(zip(onsets, (0.9, 0.6, 0.75))):
        t = np.arange(int(0.25 * RATE)) / RATE
        burst = amp * np.exp(-t / 0.03) * (np.sin(2 * np.pi * (400 + 300 * k) * t) + 0.3 * rng.standard_normal(t.size))
        x[o:o + t.size] += burst
    hits = split_clip(x, RATE)
    assert len(hits) == 3
    _assert_cuts(x, hits)
    for h, o in zip(hits, onsets):
        assert h.start < o <= h.onset <= o + 48      # the attack is found within 1 ms
        # Exponential decay from 0.9 to 1 % of the loudest level takes ~ 0.03 s * ln(100): ends in time.
        assert o + 0.08 * RATE < h.end < o + 0.25 * RATE


def test_two_peaks_without_silence_between_are_one_sound():
    t = np.arange(int(0.5 * RATE)) / RATE
    env = np.exp(-t / 0.05) + np.where(t > 0.06, np.exp(-(t - 0.06) / 0.05), 0)
    x = np.concatenate([np.zeros(2000), env * np.sin(2 * np.pi * 500 * t), np.zeros(9000)])
    hits = split_clip(x, RATE)
    assert len(hits) == 1


def test_silence_and_tiny_noise_give_no_hit():
    assert split_clip(np.zeros(RATE), RATE) == []
    assert split_clip(np.zeros(0), RATE) == []
    assert split_clip(1e-7 * np.random.default_rng(0).standard_normal(RATE), RATE) == []


def test_thresholds_are_parameters():
    """A higher silence level shortens the hits; the thesis defaults are the documented ones."""
    assert (P.smoothing_ms, P.peak_level, P.silence_level, P.fade_ms) == (10.0, 0.5, 0.01, 2.0)
    x = _mono(next(p for p in CLIPS if p.name == "default_dug_metal.1.ogg"))
    long = split_clip(x, RATE)[0]
    short = split_clip(x, RATE, silence_level=0.1)[0]
    assert short.end < long.end


def test_bad_and_missing_files_raise_naming_the_file(tmp_path):
    bad = tmp_path / "broken_clip.ogg"
    bad.write_bytes(b"OggS but not really" * 10)
    with pytest.raises(QuakeError, match="broken_clip.ogg"):
        extract_library([bad])
    with pytest.raises(QuakeError, match="no_such_clip.wav"):
        extract_library([tmp_path / "no_such_clip.wav"])
    silent = tmp_path / "silent.wav"
    soundfile.write(str(silent), np.zeros(4800, dtype=np.float32), 48000)
    with pytest.raises(QuakeError, match="no collision sound"):
        extract_library([silent])
    lib = extract_library([silent], allow_empty=True)
    assert len(lib) == 0 and lib.skipped == ["silent.wav"]


@pytest.fixture(scope="module")
def library():
    return extract_library([SOUNDS])


def test_library_from_real_clips(library):
    assert len(library) >= len(CLIPS)
    assert library.rate == 48000
    assert {c.source for c in library} == {p.name for p in CLIPS}
    for c in library:
        assert c.audio.dtype == np.float32 and c.audio.ndim == 1
        assert np.max(np.abs(c.audio)) == pytest.approx(1.0, abs=1e-6)
        assert 0 <= c.onset < c.audio.size
        assert abs(c.audio[0]) < 0.05 and abs(c.audio[-1]) < 0.05      # faded edges
    cents = [library.clip(i).hit.spectral_centroid_hz for i in library.ids_by_centroid()]
    assert cents == sorted(cents) and cents[-1] > 2 * cents[0]


def test_library_order_does_not_depend_on_input_order(library):
    shuffled = list(CLIPS)
    np.random.default_rng(1).shuffle(shuffled)
    other = extract_library(shuffled)
    assert other.ids == library.ids
    for a, b in zip(library, other):
        assert np.array_equal(a.audio, b.audio)


def test_library_save_load_roundtrip(library, tmp_path):
    folder = tmp_path / "lib"
    library.save(folder)
    doc = json.loads((folder / "library.json").read_text())
    assert doc["format"] == "quake-collision-sounds" and doc["sample_rate"] == 48000
    assert not list(folder.rglob("*.tmp*"))
    again = SoundLibrary.load(folder)
    assert again.ids == library.ids
    for a, b in zip(library, again):
        assert np.array_equal(a.audio, b.audio)
        assert a.hit == b.hit and a.source == b.source
    # Re-saving a smaller library removes the clips the new JSON does not name.
    SoundLibrary(library.clips[:3]).save(folder)
    assert len(list((folder / "clips").glob("*.wav"))) == 3
    assert SoundLibrary.load(folder).ids == library.ids[:3]


def test_library_load_detects_tampering(library, tmp_path):
    folder = tmp_path / "lib"
    SoundLibrary(library.clips[:2]).save(folder)
    wav = sorted((folder / "clips").glob("*.wav"))[0]
    data, rate = soundfile.read(str(wav), dtype="float32")
    soundfile.write(str(wav), data * 0.5, rate, subtype="FLOAT")
    with pytest.raises(QuakeError, match=wav.name):
        SoundLibrary.load(folder)
    with pytest.raises(QuakeError, match="library.json"):
        SoundLibrary.load(tmp_path / "nowhere")


def test_plot_split_writes_png(tmp_path):
    x = _mono(CLIPS[0])
    out = plot_split(x, RATE, tmp_path / "split.png", title=CLIPS[0].name)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
