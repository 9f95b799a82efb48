"""Earthquake record readers against the real records in tests/data/quakes and obspy.

The K-NET/KiK-net reader is compared sample by sample with obspy's
independent implementation (``obspy.io.nied.knet``); header peak values,
published PGAs and hand-parsed values check the others.  Every broken-input
case asserts a RecordError that names the file and says what is wrong.
"""
from __future__ import annotations

import datetime as dt
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from quake_addon.errors import RecordError
from quake_addon.seismic.readers import load_record, read_knet_component, sniff_format
from quake_addon.seismic.record import GAL, STANDARD_GRAVITY, QuakeRecord

obspy = pytest.importorskip("obspy")

DATA = Path(__file__).parent / "data" / "quakes"
KNET_DIR = DATA / "knet_kiknet"
JMA = DATA / "jma_csv" / "AA06EA01.csv"
PEER = DATA / "peer_at2"
OBSPY_KNET = Path(os.path.dirname(obspy.__file__)) / "io" / "nied" / "tests" / "data" / "test.knet"

KNET_STEMS = ["AOM0011801241951", "AOM0051801241951", "AOM0170806140843", "CHB0021412312349"]
KIKNET_SETS = [("AICH040010061330", "surface"), ("NGNH311106302345", "surface"),
               ("NGNH311106302345", "borehole")]
ALL_NIED_FILES = sorted(p for p in KNET_DIR.iterdir()
                        if p.suffix.upper().lstrip(".") in
                        {"NS", "EW", "UD", "NS1", "EW1", "UD1", "NS2", "EW2", "UD2"})
JST = dt.timezone(dt.timedelta(hours=9))


def _ext(sensor):
    return {None: ("NS", "EW", "UD"), "surface": ("NS2", "EW2", "UD2"),
            "borehole": ("NS1", "EW1", "UD1")}[sensor]


def _check_valid(rec):
    assert isinstance(rec, QuakeRecord)
    for a in (rec.ns, rec.ew, rec.ud):
        assert a.dtype == np.float64 and np.all(np.isfinite(a))
    json.dumps(rec.header)          # must be JSON-serialisable
    json.dumps(rec.describe())


# ---------------------------------------------------------------------------
# every real record reads
# ---------------------------------------------------------------------------

def test_there_is_data():
    assert len(ALL_NIED_FILES) == 21
    assert OBSPY_KNET.is_file()


@pytest.mark.parametrize("stem", KNET_STEMS)
def test_knet_stem_reads(stem):
    rec = load_record([KNET_DIR / stem])
    _check_valid(rec)
    assert rec.format == "knet"
    assert rec.station_code == stem[:6]
    assert rec.rate == 100.0
    assert [Path(f).suffix for f in rec.source_files] == [".NS", ".EW", ".UD"]
    assert rec.start_time.utcoffset() == dt.timedelta(hours=9)
    assert set(rec.header["components"]) == {"NS", "EW", "UD"}
    # demeaned: every component has zero mean
    for a in (rec.ns, rec.ew, rec.ud):
        assert abs(a.mean()) < 1e-12


@pytest.mark.parametrize("stem,sensor", KIKNET_SETS)
def test_kiknet_stem_reads(stem, sensor):
    rec = load_record([str(KNET_DIR / stem)], kiknet_sensor=sensor)
    _check_valid(rec)
    assert rec.format == "kiknet"
    assert rec.header["sensor"] == sensor
    assert [Path(f).suffix[1:] for f in rec.source_files] == list(_ext(sensor))
    assert rec.station_code == stem[:6]


def test_kiknet_surface_and_borehole_differ():
    s = load_record([KNET_DIR / "NGNH311106302345"])               # default surface
    b = load_record([KNET_DIR / "NGNH311106302345"], kiknet_sensor="borehole")
    assert s.source_files[0].endswith(".NS2") and b.source_files[0].endswith(".NS1")
    assert not np.allclose(s.ns, b.ns)


def test_knet_files_any_order_and_single_component():
    stem = KNET_DIR / "AOM0011801241951"
    ref = load_record([stem])
    for paths in ([f"{stem}.UD", f"{stem}.NS", f"{stem}.EW"], [f"{stem}.EW", f"{stem}.UD", f"{stem}.NS"]):
        rec = load_record(paths)
        assert rec.source_files == ref.source_files
        np.testing.assert_array_equal(rec.ns, ref.ns)
        np.testing.assert_array_equal(rec.ud, ref.ud)
    # one component file given: its siblings are found beside it
    rec = load_record([f"{stem}.EW"])
    np.testing.assert_array_equal(rec.ew, ref.ew)
    # a bare str (not a list) also works
    np.testing.assert_array_equal(load_record(str(stem)).ns, ref.ns)


def test_knet_crlf_and_lowercase_copies(tmp_path):
    ref = load_record([KNET_DIR / "CHB0021412312349"])
    for e in ("NS", "EW", "UD"):
        raw = (KNET_DIR / f"CHB0021412312349.{e}").read_bytes().replace(b"\n", b"\r\n")
        (tmp_path / f"CHB0021412312349.{e.lower()}").write_bytes(raw)
    rec = load_record([tmp_path / "CHB0021412312349"])
    np.testing.assert_array_equal(rec.ns, ref.ns)
    np.testing.assert_array_equal(rec.ud, ref.ud)
    assert rec.start_time == ref.start_time


def test_sniff_formats():
    assert sniff_format([KNET_DIR / "AOM0011801241951"]) == "knet"
    assert sniff_format([JMA]) == "jma-csv"
    assert sniff_format([PEER / "Rinaldi228.AT2"]) == "peer-at2"


# ---------------------------------------------------------------------------
# K-NET / KiK-net against obspy
# ---------------------------------------------------------------------------

def _obspy_trace(path):
    st = obspy.read(str(path), format="KNET")
    assert len(st) == 1
    return st[0]


def _assert_close(ours, theirs, rtol=1e-9):
    scale = max(np.max(np.abs(theirs)), 1e-30)
    np.testing.assert_allclose(ours, theirs, rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("path", ALL_NIED_FILES + [OBSPY_KNET], ids=lambda p: p.name)
def test_component_matches_obspy(path):
    comp = read_knet_component(path)
    tr = _obspy_trace(path)
    theirs_gal = tr.data * tr.stats.calib / GAL          # obspy's calib is m/s^2 per count
    assert comp.samples_gal.size == tr.stats.npts
    _assert_close(comp.samples_gal, theirs_gal)
    _assert_close(comp.demeaned_gal, theirs_gal - theirs_gal.mean())
    assert comp.sampling_rate == tr.stats.sampling_rate
    assert comp.station_code == tr.stats.station
    assert comp.station_lat == tr.stats.knet.stla
    assert comp.station_lon == tr.stats.knet.stlo
    assert comp.start_time.utcoffset() == dt.timedelta(hours=9)
    assert comp.start_time == tr.stats.starttime.datetime.replace(tzinfo=dt.timezone.utc)
    assert comp.max_acc_gal == tr.stats.knet.accmax
    assert tr.stats.channel.startswith(comp.component)


@pytest.mark.parametrize("stem,sensor", [(s, None) for s in KNET_STEMS] + KIKNET_SETS)
def test_record_matches_obspy(stem, sensor):
    rec = load_record([KNET_DIR / stem], kiknet_sensor=sensor or "surface")
    for name, ext in zip(("ns", "ew", "ud"), _ext(sensor)):
        tr = _obspy_trace(KNET_DIR / f"{stem}.{ext}")
        theirs = tr.data * tr.stats.calib / GAL
        ours = getattr(rec, name) / GAL
        # demeaned to demeaned, and the stored offset restores obspy's raw samples
        _assert_close(ours, theirs - theirs.mean())
        offset = rec.header["components"][name.upper()]["offset_removed_gal"]
        _assert_close(ours + offset, theirs)
        assert rec.n_samples == tr.stats.npts
        assert rec.rate == tr.stats.sampling_rate
        assert rec.station_code == tr.stats.station
        assert (rec.latitude, rec.longitude) == (tr.stats.knet.stla, tr.stats.knet.stlo)
        assert rec.start_time == tr.stats.starttime.datetime.replace(tzinfo=dt.timezone.utc)


@pytest.mark.parametrize("path", ALL_NIED_FILES + [OBSPY_KNET], ids=lambda p: p.name)
def test_header_max_acc_is_demeaned_peak(path):
    comp = read_knet_component(path)
    peak = np.max(np.abs(comp.demeaned_gal))
    assert abs(peak - comp.max_acc_gal) <= 0.001
    # ... and not the raw peak, whose offset is far larger in some files
    if abs(comp.mean_gal) > 0.01:
        assert abs(np.max(np.abs(comp.samples_gal)) - comp.max_acc_gal) > 0.001


def test_knet_header_provenance():
    rec = load_record([KNET_DIR / "AOM0011801241951"])
    h = rec.header
    assert h["event"] == {"origin_time": "2018-01-24T19:51:00+09:00", "latitude": 41.0,
                          "longitude": 142.5, "depth_km": 30.0, "magnitude": 6.2}
    ns = h["components"]["NS"]
    assert ns["scale_factor"] == "3920/6182761"
    assert ns["max_acc_gal"] == 4.954
    assert ns["record_time"] == "2018-01-24T19:51:43+09:00"
    assert ns["last_correction"] == "2018-01-24T19:51:43+09:00"
    assert ns["dir"] == "N-S"
    assert rec.start_time == dt.datetime(2018, 1, 24, 19, 51, 28, tzinfo=JST)
    assert abs(ns["max_acc_gal"] - np.max(np.abs(rec.ns)) / GAL) <= 0.001


# ---------------------------------------------------------------------------
# JMA CSV
# ---------------------------------------------------------------------------

def test_jma_csv():
    rec = load_record([JMA])
    _check_valid(rec)
    assert rec.format == "jma-csv"
    assert rec.n_samples == 30000
    assert rec.rate == 100.0
    assert rec.station_code == "EA0"
    assert rec.station_name == "米子市博労町（旧）"
    assert rec.latitude == 35.2733 and rec.longitude == 133.3483
    assert rec.start_time == dt.datetime(2000, 10, 6, 13, 30, 10, tzinfo=JST)
    assert rec.start_time.utcoffset() == dt.timedelta(hours=9)
    np.testing.assert_allclose([rec.ns[0], rec.ew[0], rec.ud[0]],
                               [-0.018 * GAL, 0.0, -0.017 * GAL], rtol=1e-12, atol=1e-15)
    # the last line of the file
    np.testing.assert_allclose([rec.ns[-1], rec.ew[-1], rec.ud[-1]],
                               [0.464 * GAL, 0.223 * GAL, -0.562 * GAL], rtol=1e-12)


def test_jma_csv_utf8_copy_and_reordered_columns(tmp_path):
    text = JMA.read_bytes().decode("cp932")
    p = tmp_path / "utf8.csv"
    p.write_text(text, encoding="utf-8")
    rec = load_record([p])
    assert rec.station_name == "米子市博労町（旧）"
    # columns in another order follow the column line
    lines = text.split("\r\n")
    assert lines[6].strip() == "NS,EW,UD"
    lines[6] = " UD,NS,EW"
    for i in range(7, len(lines)):
        if lines[i]:
            a, b, c = lines[i].split(",")
            lines[i] = ",".join((c, a, b))
    p2 = tmp_path / "reordered.csv"
    p2.write_bytes("\r\n".join(lines).encode("cp932"))
    ref = load_record([JMA])
    rec2 = load_record([p2])
    np.testing.assert_array_equal(rec2.ns, ref.ns)
    np.testing.assert_array_equal(rec2.ud, ref.ud)


# ---------------------------------------------------------------------------
# PEER AT2
# ---------------------------------------------------------------------------

def _at2_values(path):
    lines = Path(path).read_text().splitlines()
    return np.array(" ".join(lines[4:]).split(), dtype=float)


def test_peer_el_centro_single():
    rec = load_record([PEER / "RSN6_IMPVALL.I_I-ELC180.AT2"])
    _check_valid(rec)
    assert rec.format == "peer-at2"
    assert rec.n_samples == 5372 and rec.dt == 0.01
    assert np.max(np.abs(rec.ns)) / STANDARD_GRAVITY == pytest.approx(0.281, rel=0.01)
    # azimuth 180: positive values point south, so NS is minus the file
    np.testing.assert_allclose(rec.ns, -_at2_values(PEER / "RSN6_IMPVALL.I_I-ELC180.AT2")
                               * STANDARD_GRAVITY, rtol=1e-12)
    assert np.all(rec.ew == 0) and np.all(rec.ud == 0)
    assert rec.header["missing_components"] == ["EW", "UD"]
    assert rec.station_name == "El Centro Array #9"


def test_peer_pacoima_single():
    rec = load_record([PEER / "RSN77_SFERN_PUL164.AT2"])
    assert rec.n_samples == 4172 and rec.dt == 0.01
    h = np.hypot(rec.ns, rec.ew) / STANDARD_GRAVITY
    assert np.max(h) == pytest.approx(1.22, rel=0.01)
    # 164 deg is not on an axis: both NS and EW carry it, the perpendicular is missing
    assert rec.header["missing_components"] == ["H254", "UD"]


def test_peer_gilroy_pair():
    rec = load_record([PEER / "RSN763_LOMAP_GIL067.AT2", PEER / "RSN763_LOMAP_GIL337.AT2"])
    assert rec.n_samples == 7999 and rec.dt == 0.005
    assert rec.header["missing_components"] == ["UD"]
    assert np.all(rec.ud == 0)


def test_peer_rinaldi_three_and_rotation():
    files = [PEER / "Rinaldi228.AT2", PEER / "Rinaldi318.AT2", PEER / "RinaldiUP.AT2"]
    rec = load_record(files)
    _check_valid(rec)
    assert rec.n_samples == 1991 and rec.dt == 0.01
    assert rec.header["missing_components"] == []
    h228, h318, up = (_at2_values(f) * STANDARD_GRAVITY for f in files)
    assert np.max(np.abs(h228)) / STANDARD_GRAVITY == pytest.approx(0.874, rel=0.01)
    a, b = math.radians(228), math.radians(318)
    np.testing.assert_allclose(rec.ns, h228 * math.cos(a) + h318 * math.cos(b), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rec.ew, h228 * math.sin(a) + h318 * math.sin(b), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(rec.ud, up)
    # a rotation keeps the horizontal magnitude
    np.testing.assert_allclose(np.hypot(rec.ns, rec.ew), np.hypot(h228, h318), rtol=1e-12)
    # order of the paths does not matter
    rec2 = load_record(files[::-1])
    np.testing.assert_allclose(rec2.ns, rec.ns, rtol=1e-12, atol=1e-15)
    # explicit axes override the metadata (no rotation)
    rec3 = load_record(files, axes=["NS", "EW", "UD"])
    np.testing.assert_array_equal(rec3.ns, h228)
    np.testing.assert_array_equal(rec3.ew, h318)


def _write_at2(path, values, comp="0", dt_s=0.01, station="Test Sta", old=False, npts=None):
    npts = len(values) if npts is None else npts
    line4 = f"{npts:7d}   {dt_s:.5f}   NPTS, DT" if old else f"NPTS= {npts:6d}, DT=   {dt_s:.4f} SEC,"
    rows = [" ".join(f"{v:15.7E}" for v in values[i:i + 5]) for i in range(0, len(values), 5)]
    Path(path).write_text("PEER NGA STRONG MOTION DATABASE RECORD\n"
                          f"Synthetic, 1/1/2000, {station}, {comp}\n"
                          "ACCELERATION TIME SERIES IN UNITS OF G\n"
                          f"{line4}\n" + "\n".join(rows) + "\n")
    return path


def test_peer_pure_ns_synthetic_pair(tmp_path):
    t = np.arange(500) * 0.01
    s = 0.1 * np.sin(2 * np.pi * 1.5 * t)
    # a north-south motion seen by sensors at 30 and 120 deg
    a1, a2 = 30.0, 120.0
    f1 = _write_at2(tmp_path / "SYN030.AT2", s * math.cos(math.radians(a1)), "30")
    f2 = _write_at2(tmp_path / "SYN120.AT2", s * math.cos(math.radians(a2)), "120")
    rec = load_record([f1, f2])
    np.testing.assert_allclose(rec.ns, s * STANDARD_GRAVITY, atol=1e-6)
    np.testing.assert_allclose(rec.ew, 0.0, atol=1e-6)
    # sensors on the axes: no mixing at all
    f3 = _write_at2(tmp_path / "AX000.AT2", s, "0")
    f4 = _write_at2(tmp_path / "AX090.AT2", np.zeros_like(s), "90")
    rec = load_record([f3, f4])
    # %15.7E keeps 8 significant digits
    np.testing.assert_allclose(rec.ns, s * STANDARD_GRAVITY, rtol=1e-7, atol=1e-8)
    assert np.all(rec.ew == 0)


def test_peer_old_line4_form_and_name_azimuth(tmp_path):
    vals = 0.01 * np.cos(np.arange(400) / 10)
    p = _write_at2(tmp_path / "OLD090.AT2", vals, comp="x", old=True)   # azimuth only in name
    rec = load_record([p])
    assert rec.n_samples == 400 and rec.dt == 0.01
    np.testing.assert_allclose(rec.ew, vals * STANDARD_GRAVITY, rtol=1e-7, atol=1e-9)
    assert rec.header["missing_components"] == ["NS", "UD"]
    up = _write_at2(tmp_path / "OLD-UP.AT2", vals, comp="y", old=True)
    assert load_record([up]).header["missing_components"] == ["NS", "EW"]


# ---------------------------------------------------------------------------
# plain CSV
# ---------------------------------------------------------------------------

def test_plain_csv_units_and_forms(tmp_path):
    n = 300
    t = np.arange(n) * 0.01
    a = np.sin(t)
    body = "\n".join(f"{t[i]:.2f},{a[i]:.6f},{2 * a[i]:.6f},{-a[i]:.6f}" for i in range(n))
    p = tmp_path / "gal.csv"
    p.write_text("# synthetic\ntime_s,ns_gal,ew_gal,ud_gal\n" + body + "\n")
    rec = load_record([p])
    _check_valid(rec)
    assert rec.format == "csv" and rec.dt == pytest.approx(0.01) and rec.n_samples == n
    np.testing.assert_allclose(rec.ns, np.round(a, 6) * GAL, rtol=1e-12)
    p2 = tmp_path / "si.csv"
    p2.write_text("t,ud_m_s2,ns_m_s2,ew_m_s2\n" + body + "\n")        # other column order
    rec2 = load_record([p2])
    np.testing.assert_allclose(rec2.ud, np.round(a, 6), rtol=1e-12)
    np.testing.assert_allclose(rec2.ns, np.round(2 * a, 6), rtol=1e-12)
    p3 = tmp_path / "noheader.csv"
    p3.write_text(body + "\n")                                       # default: gal
    np.testing.assert_allclose(load_record([p3]).ns, rec.ns)


# ---------------------------------------------------------------------------
# broken inputs: one RecordError naming the file and saying what is wrong
# ---------------------------------------------------------------------------

def _knet_copy(tmp_path, stem="AOM0011801241951", exts=("NS", "EW", "UD")):
    for e in exts:
        shutil.copy(KNET_DIR / f"{stem}.{e}", tmp_path / f"{stem}.{e}")
    return tmp_path / stem


def _edit_line(path, lineno, new):
    lines = Path(path).read_text().split("\n")
    lines[lineno - 1] = new
    Path(path).write_text("\n".join(lines))


def _raises(paths, *phrases, **kw):
    with pytest.raises(RecordError) as ei:
        load_record(paths, **kw)
    msg = str(ei.value)
    for ph in phrases:
        assert ph in msg, f"{ph!r} not in {msg!r}"
    return msg


@pytest.mark.parametrize("value,phrase", [
    ("abc", "malformed 'Scale Factor'"),
    ("3920(gal)/0", "zero denominator"),
    ("0(gal)/6182761", "zero numerator"),
    ("3920/6182761", "malformed 'Scale Factor'"),
])
def test_bad_scale_factor(tmp_path, value, phrase):
    stem = _knet_copy(tmp_path)
    _edit_line(f"{stem}.EW", 14, f"Scale Factor      {value}")
    _raises([stem], f"{stem.name}.EW:14:", phrase)


def test_non_numeric_sample_names_line(tmp_path):
    stem = _knet_copy(tmp_path)
    _edit_line(f"{stem}.UD", 123, "   13186    13190    13x96    13187    13185    13194    13191    13185 ")
    _raises([stem], f"{stem.name}.UD:123:", "non-numeric sample", "13x96")


def test_non_numeric_jma_sample_names_line(tmp_path):
    data = JMA.read_bytes().split(b"\r\n")
    data[1000 - 1] = b"0.1,zz,0.2"
    p = tmp_path / "bad.csv"
    p.write_bytes(b"\r\n".join(data))
    _raises([p], "bad.csv:1000:", "non-numeric sample")


def test_non_numeric_at2_sample_names_line(tmp_path):
    lines = (PEER / "Rinaldi228.AT2").read_text().split("\n")
    lines[99] = lines[99].replace("E", "Q", 1)
    p = tmp_path / "Rinaldi228.AT2"
    p.write_text("\n".join(lines))
    _raises([p], "Rinaldi228.AT2:100:", "non-numeric sample")


def test_nan_sample_refused(tmp_path):
    lines = (PEER / "Rinaldi228.AT2").read_text().split("\n")
    lines[9] = "  nan  " + lines[9]
    p = tmp_path / "R228.AT2"
    p.write_text("\n".join(lines))
    _raises([p], "R228.AT2:10:", "non-finite sample")


def test_mismatched_sampling_rate(tmp_path):
    stem = _knet_copy(tmp_path)
    _edit_line(f"{stem}.UD", 11, "Sampling Freq(Hz) 200Hz")
    # 200 Hz also disagrees with the 102 s duration: fix that so the rate check is reached
    _edit_line(f"{stem}.UD", 12, "Duration Time(s)  51")
    _raises([stem], f"{stem.name}.UD", "sampling rates differ")


def test_truncated_component(tmp_path):
    stem = _knet_copy(tmp_path)
    lines = Path(f"{stem}.EW").read_text().split("\n")
    Path(f"{stem}.EW").write_text("\n".join(lines[:-3]))        # a few samples lost
    _raises([stem], f"{stem.name}.EW", "different lengths")
    Path(f"{stem}.EW").write_text("\n".join(lines[:400]))       # most of it lost
    _raises([stem], f"{stem.name}.EW", "truncated")


def test_mixed_station(tmp_path):
    stem = _knet_copy(tmp_path)
    shutil.copy(KNET_DIR / "AOM0051801241951.UD", f"{stem}.UD")
    _raises([stem], f"{stem.name}.UD", "mixed stations", "AOM005")


def test_missing_component_file(tmp_path):
    stem = _knet_copy(tmp_path, exts=("NS", "EW"))
    _raises([stem], f"{stem.name}.UD", "missing")
    _raises([f"{stem}.NS"], f"{stem.name}.UD", "missing")
    _raises([f"{stem}.NS", f"{stem}.EW", f"{stem}.UD"], f"{stem.name}.UD", "no such file")
    _raises([tmp_path / "nothing_here"], "nothing_here", "no such file")


def test_duplicate_component(tmp_path):
    stem = _knet_copy(tmp_path)
    shutil.copy(f"{stem}.NS", tmp_path / "copy.NS")
    _raises([f"{stem}.NS", tmp_path / "copy.NS", f"{stem}.UD"], "copy.NS", "duplicate component NS")
    _raises([f"{stem}.NS", f"{stem}.NS", f"{stem}.UD"], f"{stem.name}.NS", "same file is given twice")


def test_wrong_dir(tmp_path):
    stem = _knet_copy(tmp_path)
    _edit_line(f"{stem}.EW", 13, "Dir.              N-S")
    _raises([stem], f"{stem.name}.EW:13:", "Dir.", "extension .EW")
    # KiK-net: Dir. 4 is surface NS, not EW2
    k = _knet_copy(tmp_path, "AICH040010061330", ("NS2", "EW2", "UD2"))
    _edit_line(f"{k}.EW2", 13, "Dir.              4")
    _raises([k], f"{k.name}.EW2:13:", "surface NS", "extension .EW2")
    # a K-NET file claiming a KiK-net direction
    _edit_line(f"{stem}.EW", 13, "Dir.              2")
    _raises([stem], f"{stem.name}.EW:13:", "KiK-net")


def test_mixed_sensors(tmp_path):
    k = _knet_copy(tmp_path, "NGNH311106302345", ("NS1", "EW1", "UD1", "UD2"))
    _raises([f"{k}.NS1", f"{k}.EW1", f"{k}.UD2"], f"{k.name}.UD2", "mixes sensors")


def test_missing_header_key(tmp_path):
    stem = _knet_copy(tmp_path)
    lines = Path(f"{stem}.NS").read_text().split("\n")
    del lines[13]                                               # Scale Factor
    Path(f"{stem}.NS").write_text("\n".join(lines))
    _raises([stem], f"{stem.name}.NS", "missing header key", "Scale Factor")


def test_empty_file(tmp_path):
    stem = _knet_copy(tmp_path)
    Path(f"{stem}.NS").write_bytes(b"")
    _raises([stem], f"{stem.name}.NS", "empty")
    e = tmp_path / "empty.csv"
    e.write_bytes(b"")
    _raises([e], "empty.csv", "empty")
    e2 = tmp_path / "empty.AT2"
    e2.write_bytes(b"")
    _raises([e2], "empty.AT2", "empty")


def test_directory(tmp_path):
    d = tmp_path / "adir.csv"
    d.mkdir()
    _raises([d], "adir.csv", "is a directory")
    _raises([d], "adir.csv", "is a directory", fmt="knet")
    _raises([d], "adir.csv", "is a directory", fmt="peer-at2")


def test_binary_garbage(tmp_path):
    rng = np.random.default_rng(1)
    junk = rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    for name in ("junk.csv", "junk.AT2", "junk.NS", "junk.bin"):
        p = tmp_path / name
        p.write_bytes(junk)
        _raises([p], name)
    p = tmp_path / "junk.AT2"
    _raises([p], "junk.AT2", "binary")


def test_wrong_encoding(tmp_path):
    # JMA CSV saved as UTF-16
    p = tmp_path / "u16.csv"
    p.write_bytes(JMA.read_bytes().decode("cp932").encode("utf-16"))
    _raises([p], "u16.csv", "is UTF-16 text", "JMA CSV")
    # K-NET file with a cp932 (not ASCII/UTF-8) memo
    stem = _knet_copy(tmp_path)
    raw = Path(f"{stem}.NS").read_bytes().replace(b"Memo.             ",
                                                   "Memo.             地震".encode("cp932"))
    Path(f"{stem}.NS").write_bytes(raw)
    _raises([stem], f"{stem.name}.NS:17:", "not valid utf-8")


def test_jma_unit_not_gal(tmp_path):
    p = tmp_path / "kine.csv"
    p.write_bytes(JMA.read_bytes().replace(b"gal(cm/s/s)", b"kine(cm/s)"))
    _raises([p], "kine.csv:5:", "UNIT", "only gal")


def test_jma_missing_key(tmp_path):
    data = JMA.read_bytes().split(b"\r\n")
    del data[3]                                                 # SAMPLING RATE
    p = tmp_path / "norate.csv"
    p.write_bytes(b"\r\n".join(data))
    _raises([p], "norate.csv", "missing JMA CSV header key 'SAMPLING RATE'")


def test_at2_npts_mismatch(tmp_path):
    text = (PEER / "Rinaldi228.AT2").read_text().replace("NPTS=   1991", "NPTS=   1995")
    p = tmp_path / "Rinaldi228.AT2"
    p.write_text(text)
    _raises([p], "Rinaldi228.AT2:4:", "NPTS= 1995", "1991 values")


def test_at2_not_perpendicular_mixed_and_velocity(tmp_path):
    s = 0.01 * np.sin(np.arange(400) / 7)
    f1 = _write_at2(tmp_path / "A000.AT2", s, "0")
    f2 = _write_at2(tmp_path / "A045.AT2", s, "45")
    _raises([f1, f2], "A045.AT2", "not about 90 deg apart")
    f3 = _write_at2(tmp_path / "B000.AT2", s, "0")
    _raises([f1, f3], "B000.AT2", "not about 90 deg apart")           # two at the same azimuth
    f4 = _write_at2(tmp_path / "C090.AT2", s, "90", station="Other Sta")
    _raises([f1, f4], "C090.AT2:2:", "mixed stations")
    f5 = _write_at2(tmp_path / "D090.AT2", s, "90", dt_s=0.02)
    _raises([f1, f5], "D090.AT2:4:", "sampling intervals differ")
    v = tmp_path / "V000.AT2"
    v.write_text(f1.read_text().replace("ACCELERATION", "VELOCITY"))
    _raises([v], "V000.AT2:3:", "velocity")
    _raises([f1, f1.parent / "A000.AT2"], "same file is given twice")
    _raises([f1], "axes has 2 entries", axes=["NS", "EW"])
    _raises([f1], "axis 'Q'", axes=["Q"])
    u1 = _write_at2(tmp_path / "U1.AT2", s, "UP")
    u2 = _write_at2(tmp_path / "U2.AT2", s, "UP")
    _raises([u1, u2], "U2.AT2", "duplicate vertical")


def test_too_short_record_names_file(tmp_path):
    p = _write_at2(tmp_path / "SHORT000.AT2", 0.01 * np.ones(50), "0")     # 0.5 s
    _raises([p], "SHORT000.AT2", "too short")
    p2 = tmp_path / "short.csv"
    p2.write_text("0,1,2,3\n0.01,1,2,3\n0.02,1,2,3\n")
    _raises([p2], "short.csv", "too short")
    # a single-vertical record: source_files[0] is "" but the message still names the file
    u = _write_at2(tmp_path / "SHORT-UP.AT2", 0.01 * np.ones(50), "UP")
    _raises([u], "SHORT-UP.AT2", "too short")


def test_plain_csv_errors(tmp_path):
    p = tmp_path / "uneven.csv"
    p.write_text("time,ns,ew,ud\n" + "\n".join(f"{t},{1},{2},{3}" for t in
                                             [0.0, 0.01, 0.02, 0.031] + [0.04 + 0.01 * i for i in range(400)]))
    _raises([p], "uneven.csv:5:", "not uniformly spaced")
    p2 = tmp_path / "cols.csv"
    p2.write_text("time,ns,ew\n0,1,2\n")
    _raises([p2], "cols.csv:1:", "expected 4 columns")
    p3 = tmp_path / "unit.csv"
    p3.write_text("time,ns_furlong,ew,ud\n0,1,2,3\n")
    _raises([p3], "unit.csv:1:", "unknown acceleration unit")
    p4 = tmp_path / "back.csv"
    p4.write_text("0,1,2,3\n0.01,1,2,3\n0.005,1,2,3\n")
    _raises([p4], "back.csv:3:", "times must increase")


def test_unknown_format_and_arguments(tmp_path):
    p = tmp_path / "notes.txt.xyz"
    p.write_text("hello, this is not a record\n")
    _raises([p], "notes.txt.xyz", "unknown record format")
    _raises([JMA], "unknown format 'seed'", fmt="seed")
    _raises([KNET_DIR / "AOM0011801241951"], "kiknet_sensor", kiknet_sensor="middle")
    _raises([], "no record file")
    _raises([JMA, PEER / "Rinaldi228.AT2"], "different formats")
    _raises([JMA], "axes= applies to PEER AT2 files only", axes=["NS"])
    _raises([KNET_DIR / "AICH040010061330"], "no KiK-net borehole files", kiknet_sensor="borehole")
    # forcing a format on the wrong file is a RecordError too
    _raises([JMA], "AA06EA01.csv", fmt="peer-at2")
    _raises([PEER / "Rinaldi228.AT2"], "Rinaldi228.AT2", fmt="jma-csv")
    _raises([PEER / "Rinaldi228.AT2"], "Rinaldi228.AT2", fmt="csv")
