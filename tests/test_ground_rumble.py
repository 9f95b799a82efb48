"""Ground rumble (thesis 3.5.2): double integration, high-pass, gain law, no clipping, WAV."""
import numpy as np
import pytest
import soundfile

from quake_addon.audio.ground_rumble import (
    RumbleParameters, double_integrate_fd, highpass_fd, loudest_rms, make_rumble, rumble_from_record,
    soft_limit, upsample_audio)
from quake_addon.audio.wav import write_wav
from quake_addon.errors import QuakeError
from quake_addon.seismic.motion import MotionParameters, make_motion
from quake_addon.seismic.readers import load_record

from conftest import QUAKES


@pytest.fixture(scope="module")
def yonago():
    return load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])


def test_double_integration_closed_form():
    """a = A sin(wt) integrates twice to -A/w^2 sin(wt) (steady state, away from the ends)."""
    rate, f, amp = 100.0, 8.0, 2.0
    t = np.arange(12000) / rate
    env = np.hanning(len(t))          # smooth ends: velocity and displacement return to rest
    a = amp * np.sin(2 * np.pi * f * t) * env
    d = double_integrate_fd(a[:, None], 1 / rate)[:, 0]
    w = 2 * np.pi * f
    mid = slice(4000, 8000)
    assert np.allclose(d[mid], -amp / w ** 2 * np.sin(w * t[mid]) * env[mid], atol=amp / w ** 2 * 0.01)


def test_highpass_5hz_response():
    rate = 100.0
    t = np.arange(20000) / rate
    for f, expected in ((1.0, (1 + 5 ** 8) ** -0.5), (5.0, 2 ** -0.5), (20.0, (1 + 0.25 ** 8) ** -0.5)):
        x = np.sin(2 * np.pi * f * t)
        y = highpass_fd(x, 1 / rate, 5.0, 4)
        mid = slice(5000, 15000)
        assert np.std(y[mid]) / np.std(x[mid]) == pytest.approx(expected, rel=0.02, abs=1e-4)


def test_upsampling_keeps_level_and_band():
    rate = 100.0
    t = np.arange(3000) / rate
    x = 0.3 * np.sin(2 * np.pi * 30 * t)
    y = upsample_audio(x, rate, 48000)
    assert len(y) == 3000 * 480
    assert loudest_rms(y, 48000, 3.0) == pytest.approx(0.3 / np.sqrt(2), rel=0.01)
    spec = np.abs(np.fft.rfft(y[48000:48000 * 21]))
    f = np.fft.rfftfreq(48000 * 20, 1 / 48000)
    assert spec[f > 200].max() < 1e-3 * spec.max()      # no images in the audible band


@pytest.mark.parametrize("target", ["3", "4", "5-", "5+", "6-", "6+", "7"])
def test_gain_law_and_no_clipping(yonago, target):
    audio, fig = rumble_from_record(yonago, MotionParameters(intensity=target))
    p = RumbleParameters()
    assert len(audio) == 120 * 48000
    assert np.max(np.abs(audio)) <= p.limiter_ceiling + 1e-6 < 1.0
    expected = min(max(p.reference_dbfs + p.db_per_intensity * (fig["intensity"] - 4), p.min_dbfs), p.max_dbfs)
    assert fig["target_loudest_rms_dbfs"] == pytest.approx(expected)
    assert fig["loudest_rms_dbfs"] == pytest.approx(expected, abs=1.0)   # limiter takes at most ~1 dB


def test_intensity_4_audible_and_louder_with_intensity(yonago):
    levels = {}
    for target in ("4", "5+", "7"):
        _, fig = rumble_from_record(yonago, MotionParameters(intensity=target))
        levels[target] = fig
    assert levels["4"]["loudest_rms_dbfs"] >= -17.0
    assert levels["4"]["audible_band_loudest_rms_dbfs"] > -50.0
    assert levels["4"]["loudest_rms_dbfs"] < levels["5+"]["loudest_rms_dbfs"] < levels["7"]["loudest_rms_dbfs"]
    assert levels["7"]["peak_dbfs"] <= -0.99


def test_rumble_aligned_with_motion(yonago):
    """Same window as the motion: the rumble's loudest second is where the motion shakes most."""
    params = MotionParameters(intensity="6-")
    audio, fig = rumble_from_record(yonago, params)
    m = make_motion(yonago, params)
    assert fig["window_start_s"] == m.info["window_start_s"]
    assert len(audio) / 48000 == pytest.approx(m.duration_s, abs=1 / 120)
    env_audio = np.array([np.sqrt(np.mean(audio[i * 48000:(i + 1) * 48000] ** 2)) for i in range(120)])
    env_motion = np.array([np.sqrt(np.mean(m.displacement[i * 120:(i + 1) * 120] ** 2)) for i in range(120)])
    assert np.corrcoef(env_audio, env_motion)[0, 1] > 0.3
    assert abs(int(np.argmax(env_audio)) - int(np.argmax(np.sqrt(np.mean(
        m.acceleration.reshape(120, 120, 3) ** 2, axis=(1, 2)))))) <= 5


def test_soft_limiter():
    x = np.linspace(-3, 3, 10001)
    y = soft_limit(x, 0.5, 0.9)
    assert np.max(np.abs(y)) < 0.9
    assert np.array_equal(y[np.abs(x) <= 0.5], x[np.abs(x) <= 0.5])
    assert np.all(np.diff(y) >= 0)


def test_wav_written_atomically_and_readable(tmp_path, yonago):
    audio, _ = rumble_from_record(yonago, MotionParameters(intensity="5-", window_s=20))
    path = write_wav(tmp_path / "rumble.wav", audio, 48000)
    data, rate = soundfile.read(str(path))
    assert rate == 48000 and len(data) == len(audio)
    assert not list(tmp_path.glob(".*tmp*"))
    with pytest.raises(QuakeError, match="clip"):
        write_wav(tmp_path / "loud.wav", np.array([0.0, 1.5]), 48000)
    assert not (tmp_path / "loud.wav").exists()


def test_silent_record_gives_silence():
    acc = np.zeros((1000, 3))
    audio, fig = make_rumble(acc, 0.01, intensity=float("-inf"))
    assert np.all(audio == 0) and fig["loudest_rms_dbfs"] is None
