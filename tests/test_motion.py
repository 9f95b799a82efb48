"""Record -> simulation motion: scaling, window, axes, resampling, baseline, files."""
import json
import math

import numpy as np
import pytest

from quake_addon.errors import QuakeError, UsageError
from quake_addon.seismic.jma_intensity import compute_intensity_array
from quake_addon.seismic.motion import (
    MotionParameters, enu_to_room, load_motion, make_motion, parse_intensity, prepare_window, resample,
    save_motion, strongest_window)
from quake_addon.seismic.readers import load_record
from quake_addon.seismic.record import GAL, QuakeRecord

from conftest import QUAKES


@pytest.fixture(scope="module")
def yonago():
    return load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])


@pytest.mark.parametrize("target,expected_raw,expected_class", [
    ("6-", 5.75, "6-"), ("4", 4.0, "4"), (6.6, 6.6, "7"), ("5弱", 4.75, "5-"), ("3", 3.0, "3")])
def test_scaled_to_requested_intensity(yonago, target, expected_raw, expected_class):
    m = make_motion(yonago, MotionParameters(intensity=target, rate_hz=120))
    assert m.info["achieved_intensity_raw"] == pytest.approx(expected_raw, abs=1e-6)
    assert m.info["achieved_class"] == expected_class
    # the scale factor follows from the window's own intensity: s = 10^((I_t - I_w)/2)
    predicted = 10 ** ((expected_raw - m.info["record_window_intensity_raw"]) / 2)
    assert m.info["scale_factor"] == pytest.approx(predicted, rel=0.03)
    # the motion's own acceleration, recomputed independently, has that intensity
    check = compute_intensity_array(m.acceleration / GAL, 1 / 120)
    assert check.intensity_raw == pytest.approx(expected_raw, abs=1e-6)


def test_window_covers_strongest_shaking(yonago):
    m = make_motion(yonago, MotionParameters(intensity=None, window_s=120))
    assert m.info["duration_s"] == pytest.approx(120.0, abs=0.01)
    peak_t = np.argmax(np.abs(yonago.ns)) * yonago.dt
    assert m.info["window_start_s"] <= peak_t <= m.info["window_end_s"]
    # the unscaled window keeps the record's intensity (the strongest part is inside)
    assert m.info["achieved_intensity_raw"] == pytest.approx(5.154, abs=0.03)
    assert m.info["scale_factor"] == pytest.approx(1.0, abs=0.03)


def test_short_record_used_whole():
    rec = load_record([QUAKES / "peer_at2" / "Rinaldi228.AT2", QUAKES / "peer_at2" / "Rinaldi318.AT2",
                       QUAKES / "peer_at2" / "RinaldiUP.AT2"])
    m = make_motion(rec, MotionParameters(intensity="6+", window_s=120, rate_hz=60))
    assert m.info["duration_s"] == pytest.approx(rec.duration, abs=0.02)
    assert m.info["window_start_s"] == 0.0


@pytest.mark.parametrize("rate", [60, 120, 240, 480])
def test_baseline_bounded_and_at_rest(yonago, rate):
    m = make_motion(yonago, MotionParameters(intensity="6+", rate_hz=rate))
    assert m.acceleration.shape == (int(120 * rate), 3)
    assert m.info["end_displacement_m"] < 1e-6 and m.info["end_velocity_m_s"] < 1e-6
    assert np.linalg.norm(m.displacement[0]) < 1e-9 and np.linalg.norm(m.velocity[0]) < 1e-9
    assert m.info["pgd_m"] < 2.0           # bounded: no drift to metres
    # velocity and displacement are the integrals of acceleration (consistency for the camera shake)
    dt = 1.0 / rate
    v = np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (m.acceleration[1:] + m.acceleration[:-1]) * dt, axis=0)])
    assert np.max(np.abs(v - m.velocity)) < 1e-3 * np.max(np.abs(m.velocity))


def test_uncorrected_integration_would_drift(yonago):
    """The baseline step is needed: plain double integration of the window drifts far."""
    prep = prepare_window(yonago, MotionParameters(intensity="6+"))
    a = prep.acc_xyz
    v = np.cumsum(a, axis=0) * prep.dt
    d = np.cumsum(v, axis=0) * prep.dt
    m = make_motion(yonago, MotionParameters(intensity="6+"))
    assert np.linalg.norm(d[-1]) > 100 * max(m.info["end_displacement_m"], 1e-6)


def test_azimuth_mapping():
    n = 1000
    t = np.arange(n) * 0.01
    north = np.sin(2 * np.pi * t)
    xyz = enu_to_room(ew=np.zeros(n), ns=north, ud=np.zeros(n), azimuth_deg=0)
    assert np.allclose(xyz[:, 1], north) and np.allclose(xyz[:, 0], 0)
    # room +Y pointing east: north shaking appears along -X
    xyz = enu_to_room(ew=np.zeros(n), ns=north, ud=np.zeros(n), azimuth_deg=90)
    assert np.allclose(xyz[:, 0], -north) and np.allclose(xyz[:, 1], 0, atol=1e-12)
    xyz = enu_to_room(ew=north, ns=np.zeros(n), ud=np.zeros(n), azimuth_deg=90)
    assert np.allclose(xyz[:, 1], north)


def test_ew_ns_ud_to_xyz_in_make_motion():
    n = 6000
    t = np.arange(n) * 0.01
    s = np.sin(2 * np.pi * 2.0 * t) * np.hanning(n)
    rec = QuakeRecord(ns=np.zeros(n), ew=s, ud=0.5 * s, dt=0.01)
    m = make_motion(rec, MotionParameters(intensity=None, window_s=None, rate_hz=100))
    rms = np.sqrt(np.mean(m.acceleration ** 2, axis=0))
    assert rms[0] > 0 and rms[1] < 1e-3 * rms[0] and rms[2] == pytest.approx(0.5 * rms[0], rel=0.01)


def test_resampling_antialias():
    """Downsampling 200 Hz -> 60 Hz removes a 45 Hz tone (it would alias to 15 Hz) and keeps 5 Hz."""
    rate = 200.0
    t = np.arange(4000) / rate
    low = np.sin(2 * np.pi * 5 * t)
    high = np.sin(2 * np.pi * 45 * t)
    x = np.column_stack([low + high, low, high])
    y = resample(x, rate, 60.0)
    core = slice(60, len(y) - 60)
    assert np.std(y[core, 2]) < 0.01
    assert np.std(y[core, 1]) == pytest.approx(np.std(low), rel=0.02)


def test_strongest_window_picks_energy():
    acc = np.zeros((10000, 3))
    acc[7000:7500, 0] = 1.0
    i0, i1 = strongest_window(acc, 0.01, 20.0)
    assert i1 - i0 == 2000 and i0 <= 7000 and i1 >= 7500


def test_save_load_roundtrip(tmp_path, yonago):
    m = make_motion(yonago, MotionParameters(intensity="5+", rate_hz=120))
    npz, sidecar = save_motion(m, tmp_path / "motion.npz")
    info = json.loads(sidecar.read_text())
    assert info["format"] == "quake-motion" and info["scale_factor"] == pytest.approx(m.info["scale_factor"])
    assert info["record"]["source_files"][0].endswith("AA06EA01.csv")
    back = load_motion(npz)
    assert np.array_equal(back.acceleration, m.acceleration) and back.rate_hz == 120
    assert not list(tmp_path.glob(".*tmp*"))


def test_deterministic(yonago):
    a = make_motion(yonago, MotionParameters(intensity="6-"))
    b = make_motion(yonago, MotionParameters(intensity="6-"))
    assert np.array_equal(a.acceleration, b.acceleration)


def test_load_motion_errors(tmp_path):
    with pytest.raises(QuakeError, match="not found"):
        load_motion(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(QuakeError, match="bad.npz.*cannot read"):
        load_motion(bad)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(QuakeError, match="missing"):
        load_motion(tmp_path / "other.npz")


@pytest.mark.parametrize("value", ["8+", "abc", "", "99", "nan"])
def test_bad_intensity_values(value):
    with pytest.raises(UsageError):
        parse_intensity(value)


@pytest.mark.parametrize("kw", [dict(rate_hz=30), dict(rate_hz=1000), dict(window_s=0.5), dict(taper_s=-1)])
def test_bad_parameters(yonago, kw):
    with pytest.raises(UsageError):
        make_motion(yonago, MotionParameters(intensity="4", **kw))


def test_parse_intensity_forms():
    assert parse_intensity("6.6")[0] == 6.6
    assert parse_intensity(5.0)[0] == 5.0
    assert parse_intensity("6+")[0] == pytest.approx(6.25)
    assert parse_intensity("6強")[0] == pytest.approx(6.25)
    assert math.isclose(parse_intensity("0")[0], 0.25)
