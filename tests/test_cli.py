"""The quake command line: JSON output, one-line errors, exit codes, entry points."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile

from quake_addon.cli import main

from conftest import QUAKES, ROOT

JMA = str(QUAKES / "jma_csv" / "AA06EA01.csv")
KNET = str(QUAKES / "knet_kiknet" / "AOM0011801241951")


def run(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_intensity_json(capsys, tmp_path):
    code, out, err = run(["intensity", JMA, "--json", "--plot", str(tmp_path / "i.png")], capsys)
    assert code == 0
    payload = json.loads(out)                      # exactly one JSON object on stdout
    assert out.count("\n") == 1
    assert payload["intensity"] == 5.1 and payload["class"] == "5+"
    assert abs(payload["a_gal"] - 127.85) / 127.85 < 1e-3
    assert set(payload["pga_gal"]) == {"NS", "EW", "UD", "vector"}
    assert payload["intensity_raw"] == pytest.approx(5.154, abs=0.001)
    png = (tmp_path / "i.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000


def test_intensity_human(capsys):
    code, out, _ = run(["intensity", KNET], capsys)
    assert code == 0 and "JMA intensity" in out and "AOM001" in out


def test_motion_and_rumble_files(capsys, tmp_path):
    code, out, _ = run(["motion", JMA, "--intensity", "6-", "--window", "60", "--rate", "240",
                        "--out", str(tmp_path / "m.npz"), "--plot", str(tmp_path / "m.png"), "--json"], capsys)
    assert code == 0
    p = json.loads(out)
    assert p["achieved_class"] == "6-" and p["rate_hz"] == 240 and p["n_frames"] == 60 * 240
    z = np.load(tmp_path / "m.npz")
    assert z["acceleration_m_s2"].shape == (60 * 240, 3)
    side = json.loads((tmp_path / "m.json").read_text())
    assert side["scale_factor"] == pytest.approx(p["scale_factor"])
    assert set(side["record"]["source_files"]) == {JMA}
    assert side["window_end_s"] - side["window_start_s"] == pytest.approx(60)

    code, out, _ = run(["rumble", JMA, "--intensity", "6-", "--window", "60", "--out", str(tmp_path / "r.wav"),
                        "--plot", str(tmp_path / "r.png"), "--json"], capsys)
    assert code == 0
    p = json.loads(out)
    data, rate = soundfile.read(str(tmp_path / "r.wav"))
    assert rate == 48000 and len(data) == 60 * 48000 and np.max(np.abs(data)) < 1.0
    assert p["window_start_s"] == side["window_start_s"]


@pytest.mark.parametrize("argv,phrase", [
    (["intensity", "/nonexistent/file.csv"], "/nonexistent/file.csv"),
    (["motion", JMA, "--intensity", "9+", "--out", "x.npz"], "--intensity"),
    (["motion", JMA, "--rate", "1000", "--out", "x.npz"], "--rate"),
    (["rumble", JMA, "--out", "x.mp3"], "x.mp3"),
])
def test_errors_one_line(capsys, argv, phrase, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(argv, capsys)
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and phrase in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())           # nothing half-written


def test_bad_record_content_names_file(capsys, tmp_path):
    bad = tmp_path / "broken.csv"
    bad.write_text("time,NS,EW,UD\n0,1,2,3\n0.01,1,x,3\n")
    code, _, err = run(["intensity", str(bad)], capsys)
    assert code == 1 and "broken.csv" in err and err.count("\n") == 1


def test_unwritable_output(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, _, err = run(["motion", JMA, "--out", str(blocker / "m.npz")], capsys)
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err


def test_usage_error_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["motion", JMA])
    assert e.value.code == 2
    assert "--out" in capsys.readouterr().err


def test_console_script_and_module_agree(tmp_path):
    """`quake` (console script) and `python -m quake_addon` are the same program."""
    exe = Path(sys.executable).parent / "quake"
    a = subprocess.run([str(exe), "intensity", JMA, "--json"], capture_output=True, text=True, timeout=120)
    b = subprocess.run([sys.executable, "-m", "quake_addon", "intensity", JMA, "--json"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert a.returncode == 0 and b.returncode == 0
    assert json.loads(a.stdout) == json.loads(b.stdout)


def test_core_imports_without_bpy():
    """Layering: the core never imports bpy (run in a fresh interpreter)."""
    code = ("import sys; import quake_addon, quake_addon.seismic.motion, quake_addon.audio.ground_rumble, "
            "quake_addon.seismic.readers, quake_addon.cli, quake_addon.scene_model, quake_addon.recon, "
            "quake_addon.scanner; assert 'bpy' not in sys.modules, 'bpy imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr


def test_bpy_imported_only_in_blender_layers():
    offenders = []
    for path in (ROOT / "quake_addon").rglob("*.py"):
        rel = path.relative_to(ROOT / "quake_addon")
        if rel.parts[0] in ("blender", "operators"):
            continue
        text = path.read_text(encoding="utf-8")
        if "import bpy" in text or "from bpy" in text:
            offenders.append(str(rel))
    assert not offenders


def test_demo(capsys, tmp_path):
    code, out, err = run(["demo", "--out", str(tmp_path / "demo"), "--json"], capsys)
    assert code == 0
    s = json.loads(out)
    for key, path in s["files"].items():
        assert Path(path).exists(), key
    assert s["intensity"]["intensity"] == 5.1
    assert s["motion"]["achieved_class"] == "6-"
    assert "[13/13]" in err                                # progress went to stderr
    html = (tmp_path / "demo" / "report.html").read_text()
    assert "motion.png" in html and "rumble.wav" in html and "panorama.png" in html and "frame_" in html
    for picture in ("recon_vs_truth.png", "merged_cloud.png", "objects.png", "shell.png"):
        assert picture in html, picture
    # scanned (two full turns), reconstructed, and the reconstruction shaken: not the ground truth
    assert [sp["scanlines"] for sp in s["scan"]["spots"]] == [720, 720]
    assert all(sp["camera_frames"] == 72 for sp in s["scan"]["spots"])
    errors = s["reconstruction"]["errors"]
    assert errors["frame"]["max_corner_error_m"] < 0.03 and errors["lights"]["recall"] == 1.0
    assert len(errors["objects"]["iou0.25"]["matches"]) == 3             # desk, vase, box
    assert s["experience"]["counts"]["objects"] >= 3 and s["experience"]["impacts"] is not None
    assert s["experience"]["rest_max_displacement_mm"] < 1.0
    assert (tmp_path / "demo" / "experience" / "experience.glb").stat().st_size > 10000
    assert (tmp_path / "demo" / "experience" / "experience_live.glb").is_file()
    # the web player ran the live experience in Chromium, in step with the sound
    player = s["player"]
    assert player["console_errors"] == [] and player["state"]["errors"] == [] and player["state"]["steps"] > 0
    assert player["state"]["syncMaxS"] < 1 / 60 and "player.png" in html and "quake serve" in html
    # the hazard sheet of the reconstructed room: a 2-worker sweep, its rerun with the advice followed, the PDF
    hz = json.loads((tmp_path / "demo" / "hazard" / "hazard.json").read_text())
    assert hz["runs"] == 7 and hz["sweep"]["engine"] == "local" and len(hz["objects"]) == 3
    assert hz["pdf"]["console_errors"] == [] and hz["pdf"]["broken_images"] == [] and 1 <= hz["pdf"]["pages"] <= 2
    assert "hazard/hazard.html" in html and "hazard/hazard.pdf" in html and "hazard_map.png" in html


def test_scene_check(capsys, tmp_path):
    from quake_addon.scene_model import save_scene_model
    from test_scene_model import build_model
    folder = tmp_path / "scene"
    save_scene_model(build_model(folder), folder)
    code, out, _ = run(["scene-check", str(folder), "--json"], capsys)
    assert code == 0
    p = json.loads(out)
    assert p["objects"] == 2 and p["lights"] == 1 and p["total_mass_kg"] > 0
    (folder / "scene.json").write_text('{"format": "quake-scene-model", "version": 1,')
    code, out, err = run(["scene-check", str(folder)], capsys)
    assert code == 1 and "scene.json" in err and err.count("\n") == 1


def test_build_help_does_not_load_bpy():
    code = ("import sys, io, contextlib\nfrom quake_addon.cli import main\n"
            "buf = io.StringIO()\n"
            "with contextlib.redirect_stdout(buf):\n"
            "    try:\n        main(['build', '--help'])\n    except SystemExit as e:\n        assert e.code == 0\n"
            "assert '--quake' in buf.getvalue() and 'bpy' not in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
