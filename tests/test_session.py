"""Scan sessions: journal records, torn tails, resume after a kill, completeness, clear errors."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from quake_addon.scanner.session import (
    CapturePlan, Scanline, ScanSession, SessionError, load_spot, read_journal, STEPS)

from conftest import ROOT

SMALL = CapturePlan(turn_deg=10.0, scanline_step_deg=0.5, frame_step_deg=5.0)   # 20 scanlines, 2 frames


def line(i):
    rng = np.random.default_rng(i)
    return Scanline(scan_index=i, target_angle_deg=i * 0.5, servo_position=int(i * 5.69), head_angle_deg=i * 0.5,
                    head_angle_after_deg=i * 0.5, lrf_timestamp_ms=1000 + 25 * i, host_time_s=1.0 * i,
                    ranges_mm=rng.integers(0, 30000, STEPS), intensity=rng.integers(0, 2 ** 15, STEPS))


def source(fp="abc"):
    return {"kind": "test", "fingerprint": fp, "description": "unit test"}


def test_record_roundtrip_and_crc():
    a = line(3)
    rec = a.pack()
    b = Scanline.unpack(rec)
    assert b.scan_index == 3 and np.array_equal(b.ranges_mm, a.ranges_mm) and np.array_equal(b.intensity, a.intensity)
    broken = bytearray(rec)
    broken[100] ^= 0xFF
    assert Scanline.unpack(bytes(broken)) is None


def test_complete_spot(tmp_path):
    s = ScanSession.create_or_open(tmp_path / "sess", source())
    rec = s.add_spot("s01", SMALL, {"pose_hint": [1, 2, 1]})
    for i in range(20):
        rec.append_scanline(line(i))
    img = np.zeros((8, 10, 3), np.uint8)
    img[2, 3] = (255, 0, 0)
    for f in range(2):
        rec.write_frame(f, img, {"exposure": 1.5, "wb_gains": [1, 1, 1], "head_angle_deg": 5.0 * f})
    with pytest.raises(SessionError):
        load_spot(s.path, "s01")                      # not complete until finished
    rec.finish({"lrf": {"SERI": "H0001"}})
    assert s.spot_status("s01") == "complete"
    spot = load_spot(s.path, "s01")
    assert spot.ranges_mm.shape == (20, STEPS)
    assert np.array_equal(spot.ranges_mm[7], line(7).ranges_mm)
    assert len(spot.frames) == 2 and spot.frames[0][1]["exposure"] == 1.5
    import cv2
    back = cv2.cvtColor(cv2.imread(str(spot.frames[0][0])), cv2.COLOR_BGR2RGB)
    assert tuple(back[2, 3]) == (255, 0, 0)
    assert not (s.path / "spots" / "s01" / "scanlines.journal").exists()
    assert not list((s.path / "spots" / "s01").rglob(".*tmp*"))


def test_finish_refuses_incomplete(tmp_path):
    s = ScanSession.create_or_open(tmp_path / "sess", source())
    rec = s.add_spot("s01", SMALL)
    for i in range(5):
        rec.append_scanline(line(i))
    with pytest.raises(SessionError, match="15 scanlines and 2 frames missing"):
        rec.finish()


def test_torn_tail_is_dropped_and_resumed(tmp_path):
    s = ScanSession.create_or_open(tmp_path / "sess", source())
    rec = s.add_spot("s01", SMALL)
    for i in range(6):
        rec.append_scanline(line(i))
    rec.close()
    with open(rec.journal_path, "ab") as fh:      # a capture killed in the middle of a write
        fh.write(line(6).pack()[:1234])
    rec2 = ScanSession.open(s.path).add_spot("s01", SMALL)
    assert rec2.completed_scanlines() == set(range(6))
    assert rec2.missing_scanlines() == list(range(6, 20))
    lines, good, damaged = read_journal(rec2.journal_path)
    assert len(lines) == 6 and os.path.getsize(rec2.journal_path) == good and damaged == 0


def test_one_damaged_record_does_not_discard_the_later_ones(tmp_path):
    """Issue 11: a bad record in the middle of the journal dropped every valid record after it."""
    s = ScanSession.create_or_open(tmp_path / "sess", source())
    rec = s.add_spot("s01", SMALL)
    for i in range(8):
        rec.append_scanline(line(i))
    rec.close()
    raw = bytearray(rec.journal_path.read_bytes())
    size = len(raw) // 8
    raw[3 * size + 500] ^= 0xFF                   # scanline 3's record: a flipped byte
    rec.journal_path.write_bytes(bytes(raw))
    rec2 = ScanSession.open(s.path).add_spot("s01", SMALL)
    assert rec2.completed_scanlines() == {0, 1, 2, 4, 5, 6, 7}
    assert rec2.damaged_records == 1 and rec2.missing_scanlines()[0] == 3
    for i in rec2.missing_scanlines():
        rec2.append_scanline(line(i))                 # captured again: scanline 3 and 8..19
    img = np.zeros((8, 10, 3), np.uint8)
    for f in range(2):
        rec2.write_frame(f, img, {"head_angle_deg": 5.0 * f})
    rec2.finish()
    spot = load_spot(s.path, "s01")
    assert all(np.array_equal(spot.ranges_mm[i], line(i).ranges_mm) for i in range(20))


def test_killed_process_loses_no_completed_scanline(tmp_path):
    """SIGKILL a writer mid-capture: every scanline it reported complete is on disk after reopening."""
    sess = tmp_path / "sess"
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r}); sys.path.insert(0, {str(ROOT / 'tests')!r})
        from quake_addon.scanner.session import ScanSession, CapturePlan
        from test_session import line, source
        s = ScanSession.create_or_open({str(sess)!r}, source())
        rec = s.add_spot("s01", CapturePlan(turn_deg=360.0))
        for i in range(720):
            rec.append_scanline(line(i))
            print(i, flush=True)
            time.sleep(0.002)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    reported = -1
    deadline = time.time() + 60
    while reported < 150 and time.time() < deadline:
        reported = int(p.stdout.readline())
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    rec = ScanSession.open(sess).add_spot("s01", CapturePlan(turn_deg=360.0))
    done = rec.completed_scanlines()
    assert set(range(reported + 1)) <= done          # nothing reported as written is lost
    assert done == set(range(len(done)))              # and the journal holds no holes


def test_session_errors(tmp_path):
    with pytest.raises(SessionError, match="session.json: file not found"):
        ScanSession.open(tmp_path / "nothing")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("hi")
    with pytest.raises(SessionError, match="not a scan session"):
        ScanSession.create_or_open(tmp_path / "other", source())
    s = ScanSession.create_or_open(tmp_path / "sess", source("one"))
    with pytest.raises(SessionError, match="another source"):
        ScanSession.create_or_open(tmp_path / "sess", source("two"))
    with pytest.raises(SessionError, match="spot name"):
        s.add_spot("../evil", SMALL)
    s.add_spot("s01", SMALL)
    with pytest.raises(SessionError, match="another plan"):
        s.add_spot("s01", CapturePlan(turn_deg=20.0))
    info = json.loads((s.path / "session.json").read_text())
    info["version"] = 99
    (s.path / "session.json").write_text(json.dumps(info))
    with pytest.raises(SessionError, match="newer"):
        ScanSession.open(s.path)
