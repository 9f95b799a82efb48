"""JMA instrumental intensity: JMA's worked example, closed-form sinusoids, rounding and classes."""
import math

import numpy as np
import pytest

from quake_addon.seismic.jma_intensity import (
    class_range, class_target, compute_intensity, compute_intensity_array, intensity_class,
    jma_filter_gain, normalise_class, round_jma)
from quake_addon.seismic.record import GAL, QuakeRecord
from quake_addon.errors import UsageError

from conftest import QUAKES


def test_jma_worked_example_yonago():
    """JMA's own example (2000 Tottori-ken Seibu, Yonago): a = 127.85 gal, I = 5.1."""
    from quake_addon.seismic.readers import load_record
    rec = load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])
    res = compute_intensity(rec)
    assert abs(res.a_gal - 127.85) / 127.85 < 1e-3
    assert res.intensity == 5.1
    assert res.jma_class == "5+"
    assert 5.10 <= res.intensity_raw < 5.2


def _circular(freq, amp_gal, duration=120.0, rate=100.0, ramp=10.0):
    """Horizontal circular motion: |a(t)| is constant, so its filtered level is amp * gain(freq)."""
    t = np.arange(int(duration * rate)) / rate
    env = np.ones_like(t)
    r = int(ramp * rate)
    env[:r] = 0.5 * (1 - np.cos(np.pi * np.arange(r) / r))
    env[-r:] = env[:r][::-1]
    ns = amp_gal * np.cos(2 * np.pi * freq * t) * env
    ew = amp_gal * np.sin(2 * np.pi * freq * t) * env
    return np.column_stack([ns, ew, np.zeros_like(t)])


@pytest.mark.parametrize("freq", [0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0])
def test_sinusoid_closed_form(freq):
    amp = 100.0
    acc = _circular(freq, amp)
    res = compute_intensity_array(acc, 0.01)
    expected_a = amp * float(jma_filter_gain(np.array([freq]))[0])
    expected_i = 2 * math.log10(expected_a) + 0.94
    assert abs(res.intensity_raw - expected_i) < 0.01, (res.intensity_raw, expected_i)
    assert abs(res.a_gal - expected_a) / expected_a < 0.005


def test_filter_gains_at_known_points():
    g = jma_filter_gain(np.array([0.0, 0.5, 1.0, 10.0]))
    assert g[0] == 0.0
    # at 1 Hz: F1 = 1, F3 = sqrt(1 - e^-8), F2 from the polynomial at y = 0.1
    y2 = 0.01
    f2 = (1 + 0.694 * y2 + 0.241 * y2 ** 2 + 0.0557 * y2 ** 3 + 0.009664 * y2 ** 4 + 0.00134 * y2 ** 5
          + 0.000155 * y2 ** 6) ** -0.5
    assert g[2] == pytest.approx(f2 * math.sqrt(1 - math.exp(-8)), rel=1e-12)
    f2_10 = (1 + 0.694 + 0.241 + 0.0557 + 0.009664 + 0.00134 + 0.000155) ** -0.5
    assert g[3] == pytest.approx(math.sqrt(0.1) * f2_10 * math.sqrt(1 - math.exp(-8000)), rel=1e-12)
    assert g[1] == pytest.approx(math.sqrt(2) * math.sqrt(1 - math.exp(-1)) *
                                 (1 + 0.694 * 0.0025 + 0.241 * 0.0025 ** 2) ** -0.5, rel=1e-4)


def test_vector_sum_uses_all_three_components():
    acc = _circular(2.0, 100.0)
    ud = acc.copy()
    ud[:, 2] = acc[:, 0]          # add vertical shaking: level grows by up to sqrt(2)
    assert compute_intensity_array(ud, 0.01).a_gal > compute_intensity_array(acc, 0.01).a_gal * 1.3


def test_scaling_moves_intensity_by_two_log10():
    acc = _circular(1.0, 50.0)
    a = compute_intensity_array(acc, 0.01).intensity_raw
    b = compute_intensity_array(acc * 10, 0.01).intensity_raw
    assert b - a == pytest.approx(2.0, abs=1e-9)


@pytest.mark.parametrize("raw,reported", [
    (5.153849, 5.1), (5.195, 5.2), (5.1949, 5.1), (4.4999, 4.5), (4.494, 4.4), (6.0, 6.0),
    (0.0, 0.0), (-0.04, -0.1), (6.649, 6.6), (6.995, 7.0)])
def test_jma_rounding(raw, reported):
    assert round_jma(raw) == pytest.approx(reported)


@pytest.mark.parametrize("value,cls", [
    (-1.0, "0"), (0.4, "0"), (0.5, "1"), (1.4, "1"), (1.5, "2"), (2.5, "3"), (3.4, "3"), (3.5, "4"),
    (4.4, "4"), (4.5, "5-"), (4.9, "5-"), (5.0, "5+"), (5.4, "5+"), (5.5, "6-"), (5.9, "6-"),
    (6.0, "6+"), (6.4, "6+"), (6.5, "7"), (7.2, "7")])
def test_classes(value, cls):
    assert intensity_class(value) == cls


def test_class_names_and_targets():
    assert normalise_class("6弱") == "6-" and normalise_class("5強") == "5+"
    assert class_range("6-") == (5.5, 6.0)
    assert class_target("6-") == pytest.approx(5.75)
    assert class_target("7") == pytest.approx(6.75)
    assert class_target("4") == pytest.approx(4.0)
    with pytest.raises(UsageError, match="unknown JMA intensity class"):
        normalise_class("8+")


def test_zero_record_has_no_intensity_but_no_crash():
    rec = QuakeRecord(ns=np.zeros(1000), ew=np.zeros(1000), ud=np.zeros(1000), dt=0.01)
    res = compute_intensity(rec)
    assert res.a_gal == 0.0 and res.intensity == -math.inf and res.jma_class == "0"


def test_pga_per_component_matches_samples():
    from quake_addon.seismic.readers import load_record
    rec = load_record([QUAKES / "knet_kiknet" / "AOM0051801241951"])
    res = compute_intensity(rec)
    for name, data in zip(("NS", "EW", "UD"), (rec.ns, rec.ew, rec.ud)):
        assert res.pga_gal[name] == pytest.approx(np.max(np.abs(data - data.mean())) / GAL, rel=1e-9)
    assert res.pga_gal["vector"] >= max(res.pga_gal[c] for c in ("NS", "EW", "UD"))
