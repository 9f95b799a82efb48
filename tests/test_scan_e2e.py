"""Scanning end to end: `quake world`, `quake scan --emulate` through the real drivers and ptys,
fault injection, and resuming an interrupted scan without losing or changing a scanline."""
import json

import numpy as np
import pytest

from quake_addon.cli import main
from quake_addon.scanner.devices.errors import DeviceDisconnected, ServoStalled
from quake_addon.scanner.emulators.dynamixel_emulator import ServoFaults
from quake_addon.scanner.emulators.hokuyo_emulator import LRFFaults
from quake_addon.scanner.scan_jobs import run_emulated_scan
from quake_addon.scanner.session import CapturePlan, ScanSession, load_spot
from quake_addon.scene_model import load_scene_model

QUICK = CapturePlan(turn_deg=20.0)      # 40 scanlines, 4 frames: the whole chain, quickly
SPOT = "1.2,1.0"


def test_world_cli(tmp_path, capsys):
    assert main(["world", "tiny", "--out", str(tmp_path / "w"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (tmp_path / "w" / "room.json").exists()
    model = load_scene_model(tmp_path / "w" / "scene")
    assert len(model.objects) == out["objects"] >= 3 and len(model.lights) == out["lights"] == 1


def test_world_bad_argument(tmp_path, capsys):
    assert main(["world", "castle", "--out", str(tmp_path / "w")]) == 1
    err = capsys.readouterr().err
    assert "castle" in err and "preset" in err and err.count("\n") == 1


def test_emulated_scan_cli_json(tmp_path, capsys):
    code = main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", "20", "--out", str(tmp_path / "s"),
                 "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    (spot,) = out["spots"]
    assert spot == {"name": "s01", "status": "complete", "scanlines": 40, "steps_per_scanline": 1081,
                    "camera_frames": 4}
    scan = load_spot(tmp_path / "s", "s01")
    assert scan.intensity.max() <= 2 ** 15
    # the servo's quantisation (4096 per turn) shows in the logged head angles
    assert np.allclose(scan.head_angle_deg, np.round(np.arange(40) * 0.5 / 360 * 4096) * 360 / 4096)
    valid = scan.ranges_mm >= 23
    assert valid.mean() > 0.8                              # a closed room: most beams return
    assert (tmp_path / "s" / "truth" / "scene.json").exists() and (tmp_path / "s" / "calibration.json").exists()


def test_scan_matches_sensor_model_through_the_wire(tmp_path):
    """What arrives through SCIP + pty equals the LRF model's scan at the reached servo position."""
    from quake_addon.scanner.sensors.lrf_model import UTM30LXModel
    from quake_addon.scanner.world import build_room, preset_spec
    run_emulated_scan("tiny", SPOT, tmp_path / "s", plan=CapturePlan(turn_deg=5.0))
    scan = load_spot(tmp_path / "s", "s01")
    room = build_room(preset_spec("tiny"))
    from quake_addon.scanner.scan_jobs import parse_spots
    spot = parse_spots(SPOT, room)[0]
    r, i = UTM30LXModel().scanline(room, spot, np.radians(scan.head_angle_deg[3]), int(scan.servo_position[3]))
    assert np.array_equal(scan.ranges_mm[3], r) and np.array_equal(scan.intensity[3], i)


def test_disconnect_mid_scan_then_resume_loses_and_changes_nothing(tmp_path):
    clean = tmp_path / "clean"
    run_emulated_scan("tiny", SPOT, clean, plan=QUICK)
    broken = tmp_path / "broken"
    with pytest.raises(DeviceDisconnected):
        run_emulated_scan("tiny", SPOT, broken, plan=QUICK, lrf_faults=LRFFaults(disconnect_after_scans=17))
    session = ScanSession.open(broken)
    assert session.spot_status("s01") == "in_progress"
    partial = session.add_spot("s01", QUICK)
    kept = partial.completed_scanlines()
    assert kept == set(range(len(kept))) and 10 <= len(kept) <= 17
    partial.close()
    res = run_emulated_scan("tiny", SPOT, broken, plan=QUICK)          # the same command again resumes
    assert res["this_run"][0]["resumed_from"] == len(kept)
    a, b = load_spot(clean, "s01"), load_spot(broken, "s01")
    assert np.array_equal(a.ranges_mm, b.ranges_mm) and np.array_equal(a.intensity, b.intensity)
    assert len(b.frames) == 4


def test_corrupted_bytes_are_retried(tmp_path):
    res = run_emulated_scan("tiny", SPOT, tmp_path / "s", plan=CapturePlan(turn_deg=5.0),
                            lrf_faults=LRFFaults(corrupt_reply_every=3))
    assert res["spots"][0]["status"] == "complete"


def test_stalled_servo_stops_with_clear_message(tmp_path, capsys):
    code = main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", "20", "--out", str(tmp_path / "s"),
                 "--fault", "servo-stall-at=100"])
    assert code == 1
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]                 # the lines before it are the progress bar
    assert last.startswith("quake scan: error:") and "stall" in last.lower() and "Traceback" not in err
    assert "resume" in last


def test_laser_fault(tmp_path, capsys):
    code = main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", "5", "--out", str(tmp_path / "s"),
                 "--fault", "laser-fault"])
    assert code == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "laser" in last.lower() and last.startswith("quake scan: error:")


def test_bad_scan_arguments(tmp_path, capsys):
    assert main(["scan", "--out", str(tmp_path / "s")]) == 1
    assert "--lrf" in capsys.readouterr().err
    assert main(["scan", "--emulate", "tiny", "--spots", "1,2;x", "--out", str(tmp_path / "s")]) == 1
    assert "--spots" in capsys.readouterr().err
    assert main(["scan", "--emulate", "tiny", "--turn", "7", "--out", str(tmp_path / "s")]) == 1
    assert "--turn" in capsys.readouterr().err
    assert main(["scan", "--emulate", "tiny", "--fault", "gremlins", "--out", str(tmp_path / "s")]) == 1
    assert "unknown fault" in capsys.readouterr().err


def test_other_room_into_same_session_refused(tmp_path, capsys):
    run_emulated_scan("tiny", SPOT, tmp_path / "s", plan=CapturePlan(turn_deg=5.0))
    assert main(["scan", "--emulate", "storage", "--turn", "5", "--out", str(tmp_path / "s")]) == 1
    assert "another source" in capsys.readouterr().err


# -- the fault matrix (issue 11): every fault the CLI offers, then a resume, gives the clean session --
MATRIX_TURN = "10"                       # 20 scanlines, 2 frames
TIME_ARRAYS = {"lrf_timestamp_ms", "host_time_s"}          # when, not what: differ between any two runs
TIME_KEYS = {"timestamp_s", "head_stopped_s", "device_time_ms"}


def _scan_cli(out, *extra):
    return main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", MATRIX_TURN, "--out", str(out), *extra])


def _session_arrays(path):
    import cv2
    folder = path / "spots" / "s01"
    with np.load(folder / "scanlines.npz") as z:
        arrays = {k: z[k] for k in z.files if k not in TIME_ARRAYS}
    frames = {}
    for meta in sorted((folder / "frames").glob("frame_*.json")):
        doc = {k: v for k, v in json.loads(meta.read_text()).items() if k not in TIME_KEYS}
        frames[meta.stem] = (doc, cv2.imread(str(meta.with_suffix(".png")), cv2.IMREAD_UNCHANGED))
    return arrays, frames


@pytest.fixture(scope="module")
def clean_matrix_session(tmp_path_factory):
    out = tmp_path_factory.mktemp("matrix") / "clean"
    assert _scan_cli(out) == 0
    return _session_arrays(out)


def _fault_cases():
    from quake_addon.cli import SCAN_FAULTS
    from quake_addon.scanner.calibration import default_calibration
    zero = default_calibration(seed=0).servo.zero_position
    values = {"lrf-disconnect-after": "7", "lrf-corrupt-every": "3", "lrf-hardware-fault-after": "7",
              "servo-stall-at": str((zero + 60) % 4096)}
    assert set(values) | {"laser-fault", "servo-overload"} == set(SCAN_FAULTS)   # a new fault needs a case
    return [name + (f"={values[name]}" if name in values else "") for name in SCAN_FAULTS]


@pytest.mark.parametrize("fault", _fault_cases())
def test_every_fault_then_a_resume_gives_the_clean_session(tmp_path, capsys, clean_matrix_session, fault):
    out = tmp_path / "s"
    first = _scan_cli(out, "--fault", fault)
    err = capsys.readouterr().err
    if first != 0:
        last = err.strip().splitlines()[-1]
        assert last.startswith("quake scan: error:") and "Traceback" not in err, err
    assert _scan_cli(out) == 0                      # the device fixed: the same command resumes
    arrays, frames = _session_arrays(out)
    clean_arrays, clean_frames = clean_matrix_session
    assert arrays.keys() == clean_arrays.keys()
    for key in clean_arrays:
        assert np.array_equal(arrays[key], clean_arrays[key]), (fault, key)
    assert frames.keys() == clean_frames.keys()
    for name, (doc, pixels) in clean_frames.items():
        assert frames[name][0] == doc and np.array_equal(frames[name][1], pixels), (fault, name)
    if first == 0:                                  # one uninterrupted run: the sensor's clock only moves on
        with np.load(out / "spots" / "s01" / "scanlines.npz") as z:
            assert (np.diff(z["lrf_timestamp_ms"]) > 0).all()


def test_bad_fault_values_and_seed_are_one_line(tmp_path, capsys):
    """Issue 11: `servo-overload=0` still injected, `lrf-corrupt-every=-1` corrupted every reply,
    `--seed -1` was an internal error, and a spot outside the room "completed"."""
    for args, expect in [(["--fault", "servo-overload=0"], "takes no value"),
                         (["--fault", "lrf-corrupt-every=-1"], "1 or more"),
                         (["--fault", "lrf-corrupt-every=0"], "1 or more"),
                         (["--fault", "servo-stall-at=5000"], "0..4095"),
                         (["--seed", "-1"], "--seed must be 0 or more")]:
        code = main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", "5", "--out", str(tmp_path / "s"), *args])
        err = capsys.readouterr().err
        assert code == 1 and expect in err and err.count("\n") == 1, (args, err)
    for spots, expect in [("99,99", "outside the room's floor plan"), ("0.01,1.0", "to a wall")]:
        code = main(["scan", "--emulate", "tiny", "--spots", spots, "--turn", "5", "--out", str(tmp_path / "s")])
        err = capsys.readouterr().err
        assert code == 1 and expect in err and err.count("\n") == 1, (spots, err)
    assert not (tmp_path / "s").exists()            # refused before anything was written


def test_device_errors_say_resume_only_when_something_was_captured(tmp_path, capsys):
    """Issue 11: after a device error the CLI always said "every completed scanline is kept ...
    resume", even when nothing was captured; and a device scan without --camera could never finish."""
    code = main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", "5", "--out", str(tmp_path / "s"),
                 "--fault", "laser-fault"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 1 and "nothing was captured" in last and "resume" not in last
    code = main(["scan", "--emulate", "tiny", "--spots", SPOT, "--turn", "5", "--out", str(tmp_path / "t"),
                 "--fault", "lrf-disconnect-after=3"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 1 and "every completed scanline is kept" in last and "resume" in last
    code = main(["scan", "--lrf", "/dev/null", "--servo", "/dev/null", "--spot", "s01", "--out", str(tmp_path / "u")])
    err = capsys.readouterr().err
    assert code == 1 and "--camera" in err and err.count("\n") == 1 and not (tmp_path / "u").exists()


def test_a_damaged_journal_record_is_captured_again_and_said(tmp_path, capsys, clean_matrix_session):
    out = tmp_path / "s"
    assert _scan_cli(out, "--fault", "lrf-disconnect-after=12") == 1
    journal = out / "spots" / "s01" / "scanlines.journal"
    raw = bytearray(journal.read_bytes())
    from quake_addon.scanner.session import _RECORD
    assert len(raw) // _RECORD >= 8
    raw[4 * _RECORD + 300] ^= 0xFF                       # scanline 4's record damaged on disk
    journal.write_bytes(bytes(raw))
    capsys.readouterr()
    assert _scan_cli(out) == 0
    assert "s01: 1 scanline(s) captured again" in capsys.readouterr().out
    arrays, _ = _session_arrays(out)
    for key, clean in clean_matrix_session[0].items():
        assert np.array_equal(arrays[key], clean), key
