"""Hostile and malformed session files (issue 11): paths cannot leave the session or the output folder,
and every malformed document is one line naming the file and the field, never an internal error."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quake_addon.cli import main
from quake_addon.errors import QuakeError
from quake_addon.scanner.calibration import default_calibration
from quake_addon.scanner.session import CapturePlan, ScanSession, SessionError, load_spot

from test_session import SMALL, line, source


def small_session(root: Path) -> Path:
    """A complete 20-scanline, 2-frame spot ``s01`` (valid documents, random ranges)."""
    s = ScanSession.create_or_open(root, source(), default_calibration())
    rec = s.add_spot("s01", SMALL)
    for i in range(SMALL.n_scanlines):
        rec.append_scanline(line(i))
    img = np.zeros((8, 10, 3), np.uint8)
    for f in range(SMALL.n_frames):
        rec.write_frame(f, img, {"head_angle_deg": 5.0 * f, "exposure": 1.0, "wb_gains": [1, 1, 1]})
    rec.finish()
    return root


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return small_session(tmp_path_factory.mktemp("hostile") / "template")


def _edit(path: Path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _preprocess_fails(session: Path, out: Path, capsys) -> str:
    code = main(["preprocess", str(session), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1, err
    assert err.count("\n") == 1 and "internal error" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("field, value, expect", [
    ("spots", ["../../escape"], "spots[0]"),
    ("spots", ["/etc"], "spots[0]"),
    ("calibration", "../outside.json", "'..'"),
    ("calibration", "/etc/passwd", "absolute path"),
])
def test_paths_in_session_json_cannot_leave_the_session(template, tmp_path, capsys, field, value, expect):
    """Issue 11: a crafted session.json made `quake preprocess` read outside the session and write
    outside --out."""
    session = tmp_path / "s"
    shutil.copytree(template, session)
    (tmp_path / "outside.json").write_text(json.dumps({}))
    _edit(session / "session.json", lambda d: d.__setitem__(field, value))
    out = tmp_path / "deep" / "out"
    err = _preprocess_fails(session, out, capsys)
    assert "session.json" in err and expect in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["outside.json", "s"] + (["deep"] if out.exists() else [])
    assert not (tmp_path / "escape").exists()


def test_a_calibration_link_leading_outside_is_refused(template, tmp_path, capsys):
    session = tmp_path / "s"
    shutil.copytree(template, session)
    (tmp_path / "elsewhere.json").write_text((session / "calibration.json").read_text())
    (session / "calibration.json").unlink()
    (session / "calibration.json").symlink_to(tmp_path / "elsewhere.json")
    err = _preprocess_fails(session, tmp_path / "out", capsys)
    assert "outside the session folder" in err


def test_preprocess_spots_option_names_are_checked(template, tmp_path, capsys):
    code = main(["preprocess", str(template), "--out", str(tmp_path / "out"), "--spots", "../x"])
    err = capsys.readouterr().err
    assert code == 1 and "spot name '../x'" in err and err.count("\n") == 1


def _npz_without(key):
    def change(folder: Path):
        npz = folder / "spots" / "s01" / "scanlines.npz"
        with np.load(npz) as z:
            data = {k: z[k] for k in z.files if k != key}
        with open(npz, "wb") as fh:
            np.savez(fh, **data)
    return change


def _spot(change):
    return lambda folder: _edit(folder / "spots" / "s01" / "spot.json", change)


@pytest.mark.parametrize("name, change, expect", [
    ("source a string", lambda f: _edit(f / "session.json", lambda d: d.__setitem__("source", "x")),
     "field 'source': must be an object"),
    ("spots not a list", lambda f: _edit(f / "session.json", lambda d: d.__setitem__("spots", "s01")),
     "field 'spots': must be an array"),
    ("version a string", lambda f: _edit(f / "session.json", lambda d: d.__setitem__("version", "1")),
     "field 'version'"),
    ("spot.json without plan", _spot(lambda d: d.pop("plan")), "field 'plan': missing required field"),
    ("turn_deg not a number", _spot(lambda d: d["plan"].__setitem__("turn_deg", "ten")),
     "field 'plan.turn_deg': must be a number"),
    ("meta a list", _spot(lambda d: d.__setitem__("meta", [])), "field 'meta': must be an object"),
    ("status unknown", _spot(lambda d: d.__setitem__("status", "done")), "field 'status'"),
    ("npz without ranges_mm", _npz_without("ranges_mm"), "field 'ranges_mm': array missing"),
    ("frame angle a string", lambda f: _edit(f / "spots" / "s01" / "frames" / "frame_0001.json",
                                             lambda d: d.__setitem__("head_angle_deg", "north")),
     "frame_0001.json, field 'head_angle_deg': must be a number"),
])
def test_malformed_session_files_are_one_line(template, tmp_path, capsys, name, change, expect):
    """Issue 11: each of these was "internal error" (exit 70)."""
    session = tmp_path / "s"
    shutil.copytree(template, session)
    change(session)
    err = _preprocess_fails(session, tmp_path / "out", capsys)
    assert expect in err, (name, err)


def test_deeply_nested_room_spec_is_one_line(tmp_path, capsys):
    """Issue 11: a 100 000-level nested room spec raised RecursionError."""
    spec = tmp_path / "deep.json"
    spec.write_text('{"name": "deep", "x": ' + "[" * 100_000 + "]" * 100_000 + "}")
    code = main(["world", str(spec), "--out", str(tmp_path / "w")])
    err = capsys.readouterr().err
    assert code == 1 and "nested deeper than" in err and err.count("\n") == 1 and "deep.json" in err
    spec.write_text('{"name": "deep", "x": ' + "[" * 300 + "]" * 300 + "}")     # under the parser's limit
    assert main(["world", str(spec), "--out", str(tmp_path / "w")]) == 1
    assert "nested deeper than" in capsys.readouterr().err


# -- fuzzing: random JSON where the documents' fields are -------------------------------------------
JSON = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
                    | st.text(max_size=12),
                    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6),
                                                                                      children, max_size=4),
                    max_leaves=12)
SESSION_KEYS = ["format", "version", "source", "calibration", "spots"]
SPOT_KEYS = ["name", "status", "plan", "meta"]
PLAN_KEYS = ["turn_deg", "scanline_step_deg", "frame_step_deg"]


@pytest.fixture(scope="module")
def fuzz_root(template, tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(doc=st.sampled_from(["session", "spot", "plan"]), key=st.sampled_from(SESSION_KEYS + SPOT_KEYS + PLAN_KEYS),
       value=JSON, drop=st.booleans())
def test_fuzzed_session_documents_load_or_fail_with_one_clear_error(template, fuzz_root, doc, key, value, drop):
    session = fuzz_root / "s"
    if session.exists():
        shutil.rmtree(session)
    shutil.copytree(template, session)
    path = session / ("session.json" if doc == "session" else "spots/s01/spot.json")
    d = json.loads(path.read_text())
    target = d["plan"] if doc == "plan" else d
    if drop:
        target.pop(key, None)
    else:
        target[key] = value
    path.write_text(json.dumps(d))
    try:
        s = ScanSession.open(session)
        for name in s.info["spots"]:
            if s.spot_status(name) == "complete":
                scan = load_spot(session, name)
                assert scan.ranges_mm.shape == (CapturePlan.from_dict(json.loads(
                    (session / "spots" / name / "spot.json").read_text())["plan"]).n_scanlines, 1081)
        s.calibration()
    except QuakeError as exc:
        assert isinstance(exc, SessionError) or "calibration" in str(exc).lower()
        assert str(exc).startswith(str(session)) and "\n" not in str(exc)
