"""The room's storey (issue 14): shear building, Newmark integration, response spectra, JMA's
long-period class: checked against closed forms and an independent Duhamel integration."""
import math

import numpy as np
from scipy.signal import fftconvolve
import pytest

from quake_addon.errors import UsageError
from quake_addon.seismic.building import BuildingModel, code_period, floor_acceleration, newmark_relative
from quake_addon.seismic.readers import load_record
from quake_addon.seismic.record import GAL
from quake_addon.seismic.response_spectrum import (absolute_velocity_spectrum, long_period_class,
                                                   long_period_ground_motion, relative_response)

from conftest import QUAKES


@pytest.mark.parametrize("n", [1, 3, 10, 25])
def test_uniform_shear_building_modes_match_the_closed_form(n):
    b = BuildingModel(storeys=n, period_s=1.2)
    omega, phi = b.modes()
    M, K = b.matrices()
    k, m = K[n - 1, n - 1], M[0, 0]                 # the top floor carries one storey's stiffness
    j = np.arange(1, n + 1)
    closed = 2.0 * np.sqrt(k / m) * np.sin((2 * j - 1) * np.pi / (2 * (2 * n + 1)))
    assert np.allclose(omega, closed, rtol=1e-6, atol=0)
    assert 2 * math.pi / omega[0] == pytest.approx(1.2, rel=1e-9)
    assert np.allclose(phi.T @ M @ phi, np.eye(n), atol=1e-9)


def test_code_period_and_defaults():
    rc = BuildingModel(storeys=10)                  # 35 m of reinforced concrete
    assert rc.fundamental_period_s == pytest.approx(code_period(35.0, 0.0)) == pytest.approx(0.7)
    steel = BuildingModel(storeys=10, kind="steel")
    assert steel.fundamental_period_s == pytest.approx(35.0 * 0.03) and steel.zeta == 0.02
    assert rc.zeta == 0.05


@pytest.mark.parametrize("r", [0.3, 0.7, 1.0, 1.3, 2.0])
@pytest.mark.parametrize("zeta", [0.02, 0.05])
def test_single_storey_reaches_the_damped_oscillator_amplification(r, zeta):
    """Steady state of a one-storey building under a harmonic ground acceleration: the absolute
    acceleration transfer function sqrt(1 + (2 zeta r)^2) / sqrt((1 - r^2)^2 + (2 zeta r)^2)
    (about 1 / (2 zeta) at resonance)."""
    b = BuildingModel(storeys=1, period_s=0.8, damping=zeta)
    dt = 0.004
    f = r / 0.8
    settle = 8.0 / (zeta * 2 * math.pi / 0.8)        # 8 decay time constants
    t = np.arange(0.0, settle + 6.0 / f, dt)
    ag = np.sin(2 * math.pi * f * t)
    absolute = newmark_relative(b, ag, dt)[:, 0, 0] + ag
    amp = np.max(np.abs(absolute[t > settle]))
    expect = math.sqrt((1 + (2 * zeta * r) ** 2) / ((1 - r * r) ** 2 + (2 * zeta * r) ** 2))
    assert amp == pytest.approx(expect, rel=0.01)
    if r == 1.0:
        assert amp == pytest.approx(1 / (2 * zeta), rel=0.01)


def test_rayleigh_damping_gives_zeta_at_the_first_two_modes():
    b = BuildingModel(storeys=6, period_s=0.6, damping_model="rayleigh", damping=0.04)
    omega, phi = b.modes()
    modal = np.diag(phi.T @ b.damping_matrix() @ phi) / (2 * omega)
    assert modal[:2] == pytest.approx([0.04, 0.04], rel=1e-9) and modal[-1] > 0.04


def _duhamel_velocity(acc, dt, period, zeta, refine=8):
    """Relative velocity by direct convolution with the oscillator's impulse response (the input
    linearly interpolated ``refine`` times finer, trapezoidal quadrature)."""
    n = len(acc)
    tf = np.arange((n - 1) * refine + 1) * dt / refine
    af = np.interp(tf, np.arange(n) * dt, acc)
    w = 2 * math.pi / period
    wd = w * math.sqrt(1 - zeta * zeta)
    h = dt / refine
    # u(t) = -1/wd int a(s) e^{-zeta w (t-s)} sin(wd (t-s)) ds ; v = du/dt
    g = np.exp(-zeta * w * tf) * (np.cos(wd * tf) - zeta * w / wd * np.sin(wd * tf))
    conv = fftconvolve(af, g)[:len(tf)] * h
    conv -= 0.5 * h * (af * g[0] + af[0] * g)          # trapezoid: half weight at both ends
    v = -conv
    return v[::refine]


def test_velocity_response_equals_duhamel_integration_for_a_sinusoid():
    dt = 0.01
    t = np.arange(0, 40, dt)
    acc = 0.8 * np.sin(2 * math.pi * 0.4 * t) * np.minimum(1, t / 5)
    for period in (1.6, 2.5, 4.0, 7.8):
        _, v = relative_response(acc, dt, period, 0.05)
        ref = _duhamel_velocity(acc, dt, period, 0.05)
        assert np.max(np.abs(v - ref)) <= 0.01 * np.max(np.abs(ref))


def test_spectrum_of_a_recorded_motion_equals_duhamel_within_one_percent():
    rec = load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])
    horiz = rec.stacked()[:, :2] / GAL                      # NS, EW in m/s^2
    horiz = horiz - horiz.mean(axis=0)
    periods, sva = absolute_velocity_spectrum(horiz, rec.dt, periods_s=[1.6, 3.0, 5.0, 7.8])
    vg = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (horiz[1:] + horiz[:-1]) * rec.dt, axis=0)])
    for period, got in zip(periods, sva):
        ref = np.column_stack([_duhamel_velocity(horiz[:, c], rec.dt, period, 0.05) for c in range(2)]) + vg
        assert got == pytest.approx(np.max(np.linalg.norm(ref, axis=1)), rel=0.01)


def test_long_period_class_bounds_and_a_record():
    assert [long_period_class(v) for v in (4.9, 5.0, 14.9, 15, 49, 50, 99, 100, 300)] == [0, 1, 1, 2, 2, 3, 3, 4, 4]
    rec = load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])
    res = long_period_ground_motion(rec.stacked()[:, :2], rec.dt)
    assert 1.6 <= res.period_at_max_s <= 7.8 and res.max_sva_cm_s == pytest.approx(res.sva_cm_s.max())
    assert res.long_period_class == long_period_class(res.max_sva_cm_s)


def test_upper_floors_shake_more_than_lower_ones():
    rec = load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])
    acc = np.column_stack([rec.stacked()[:, 1], rec.stacked()[:, 0], rec.stacked()[:, 2]]) / GAL
    b = BuildingModel(storeys=10)
    peaks = [np.max(np.abs(floor_acceleration(b, k, acc, rec.dt)[:, :2])) for k in (1, 4, 7, 10)]
    assert peaks[0] == pytest.approx(np.max(np.abs(acc[:, :2])))          # the ground floor is the ground
    assert peaks[0] < peaks[1] < peaks[3]
    z = floor_acceleration(b, 10, acc, rec.dt)[:, 2]
    assert np.array_equal(z, acc[:, 2])                                    # vertical passed through


@pytest.mark.parametrize("kw, expect", [
    (dict(storeys=0), "--storeys"), (dict(storeys=3, kind="brick"), "--building"),
    (dict(storeys=3, period_s=-1.0), "--period"), (dict(storeys=3, damping=1.5), "--damping"),
    (dict(storeys=2, masses=(1.0,)), "masses")])
def test_bad_building_parameters(kw, expect):
    with pytest.raises(UsageError, match=expect):
        BuildingModel(**kw)


def test_bad_storey():
    with pytest.raises(UsageError, match="--storey must be 1..10"):
        floor_acceleration(BuildingModel(storeys=10), 11, np.zeros((5, 3)), 0.01)


def test_quake_motion_on_a_storey_records_building_and_both_intensities(tmp_path, capsys):
    """The scale factor and target stay the ground's; the floor's intensity follows from the building."""
    import json
    from quake_addon.cli import main
    rec = str(QUAKES / "jma_csv" / "AA06EA01.csv")
    assert main(["motion", rec, "--intensity", "6-", "--out", str(tmp_path / "g.npz")]) == 0
    assert main(["motion", rec, "--intensity", "6-", "--storeys", "10", "--storey", "8",
                 "--out", str(tmp_path / "f.npz")]) == 0
    out = capsys.readouterr().out
    assert "storey 8 of 10" in out
    ground = json.loads((tmp_path / "g.json").read_text())
    floor = json.loads((tmp_path / "f.json").read_text())
    assert floor["achieved_intensity"] == ground["achieved_intensity"] == 5.7
    assert floor["scale_factor"] == pytest.approx(ground["scale_factor"], rel=1e-6)
    assert floor["storey"] == 8 and floor["building"]["storeys"] == 10 and floor["building"]["kind"] == "rc"
    assert floor["building"]["fundamental_period_s"] == pytest.approx(0.7)
    assert floor["floor_intensity"] > floor["ground_intensity"] + 0.3
    assert ground["floor_intensity"] == ground["ground_intensity"] and ground["building"] is None
    assert floor["pga_m_s2"] > 1.5 * ground["pga_m_s2"]


def test_the_rumble_follows_the_floor():
    from quake_addon.audio.ground_rumble import rumble_from_record
    from quake_addon.seismic.motion import MotionParameters
    rec = load_record([QUAKES / "jma_csv" / "AA06EA01.csv"])
    _, on_ground = rumble_from_record(rec, MotionParameters(intensity="5-", window_s=40.0))
    _, up = rumble_from_record(rec, MotionParameters(intensity="5-", window_s=40.0,
                                                     building=BuildingModel(storeys=10), storey=10))
    assert up["intensity"] > on_ground["intensity"] + 0.3


@pytest.mark.parametrize("argv, expect", [
    (["--storey", "3"], "--storeys N"), (["--storeys", "5"], "--storey K"),
    (["--storeys", "5", "--storey", "6"], "--storey must be 1..5"), (["--period", "1.0"], "--storeys N"),
    (["--storeys", "5", "--storey", "2", "--damping", "2"], "--damping")])
def test_storey_options_are_one_line(tmp_path, capsys, argv, expect):
    from quake_addon.cli import main
    code = main(["motion", str(QUAKES / "jma_csv" / "AA06EA01.csv"), *argv, "--out", str(tmp_path / "m.npz")])
    err = capsys.readouterr().err
    assert code == 1 and expect in err and err.count("\n") == 1, err


def test_quake_build_passes_the_storey_to_the_experience(monkeypatch):
    from quake_addon.blender import experience
    seen = {}
    monkeypatch.setattr(experience, "build_experience", lambda scene, records, out, options, **kw: seen.update(
        options=options) or {})
    args = experience.build_parser().parse_args(["scene", "--quake", "r.csv", "--out", "x", "--storeys", "12",
                                                 "--storey", "9", "--building", "steel", "--damping", "0.03"])
    experience.run_args(args)
    opt = seen["options"]
    assert opt.storey == 9 and opt.building.storeys == 12 and opt.building.kind == "steel"
    assert opt.building.zeta == 0.03
    args = experience.build_parser().parse_args(["scene", "--quake", "r.csv", "--out", "x"])
    experience.run_args(args)
    assert seen["options"].building is None and seen["options"].storey == 1
