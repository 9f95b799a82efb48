"""quake hazard: sweep planning, lognormal fragility fitting, zones and advice, the Dask engine (a 2-worker
LocalCluster equals a serial run; a worker killed mid-run loses and duplicates nothing), and the hazard sheet
printed by Debian's Chromium through Playwright.

The sweep runs the standard test room (tests/blender_fixtures.py) shaken by the real Yonago record
(JMA's worked example) for a few seconds: every run is a real ``quake build --physics-only`` child process.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

import blender_fixtures as bf
from conftest import ROOT

from quake_addon.errors import UsageError
from quake_addon.hazard import fragility as fr
from quake_addon.hazard.advice import Shape, object_advice
from quake_addon.hazard.engine import run_sweep
from quake_addon.hazard.plan import SweepOptions, make_bundle, parse_intensities, plan_runs, repeat_azimuths
from quake_addon.hazard.zones import RoomGrid, ZoneParams, safe_places

# one xdist worker runs this module, so the serial reference sweep (module fixture) is made once
pytestmark = pytest.mark.xdist_group("hazard")

RECORD = str(bf.JMA_RECORD)
INTENSITIES = [4.4, 6.5]
OPTIONS = SweepOptions(duration_s=5.0, stability_s=2.0, settle_s=1.0, repeats=2, seed=3)


# --------------------------------------------------------------------------- planning
def test_intensity_grid_and_lists():
    grid = parse_intensities("4:7:0.25")
    assert len(grid) == 13 and grid[0] == 4.0 and grid[-1] == 7.0
    assert parse_intensities("5,6-,6+") == [5.0, 5.75, 6.25]
    for bad in ("7:4:0.5", "4:7:0", "4:7", "nine", "2:9:1"):
        with pytest.raises(UsageError):
            parse_intensities(bad)


def test_run_keys_are_stable_and_distinct(tmp_path):
    bf.build_room_model(tmp_path / "scene")
    (tmp_path / "scene" / "notes.txt").write_text("not part of the model")
    bundle = make_bundle(tmp_path / "scene", [RECORD])
    assert "scene/notes.txt" not in bundle.files and "scene/scene.json" in bundle.files
    assert bundle.records == {"AA06EA01": ["records/AA06EA01/AA06EA01.csv"]}
    a = plan_runs(bundle, INTENSITIES, OPTIONS, "x")
    assert [r.key for r in a] == [r.key for r in plan_runs(bundle, INTENSITIES, OPTIONS, "x")]
    assert len({r.key for r in a}) == len(a) == 4
    longer = plan_runs(bundle, INTENSITIES, SweepOptions(duration_s=6.0, stability_s=2.0, settle_s=1.0,
                                                         repeats=2, seed=3), "x")
    assert not {r.key for r in a} & {r.key for r in longer}
    az = repeat_azimuths("AA06EA01", 4, seed=1)
    assert all(90 * k <= a_ < 90 * (k + 1) for k, a_ in enumerate(az))
    assert repeat_azimuths("AA06EA01", 1, seed=0) == [0.0]


# --------------------------------------------------------------------------- fragility
def test_lognormal_fit_recovers_a_known_curve():
    rng = np.random.default_rng(7)
    median_i, beta = 5.7, 0.35
    sigma_i = 2 * beta / math.log(10)
    grid = np.repeat(np.arange(4.0, 7.01, 0.25), 60)
    p = fr._phi((grid - median_i) / sigma_i)
    fit = fr.fit_lognormal(grid, rng.random(len(grid)) < p)
    assert abs(fit["median"] - median_i) < 0.05
    assert abs(fit["beta"] - beta) / beta < 0.15
    assert abs(fit["median_a_gal"] - fr.a_of_intensity(median_i)) / fr.a_of_intensity(median_i) < 0.1
    assert fit["onset"] < fit["median"] and fit["median_class"] == "6-"
    assert np.isclose(fr.probability(fit, [fit["median"]])[0], 0.5)


def test_fit_of_separated_never_and_always_outcomes():
    grid = np.arange(4.0, 7.01, 0.25)
    sep = fr.fit_lognormal(grid, grid >= 5.5)
    assert 5.25 < sep["median"] < 5.5 and sep["beta"] == pytest.approx(fr.BETA_MIN, rel=1e-3)
    assert fr.fit_lognormal(grid, np.zeros(len(grid), bool))["reached"] == "never"
    always = fr.fit_lognormal(grid, np.ones(len(grid), bool))
    assert always["reached"] == "always" and always["median"] is None
    assert fr.probability(always, [4.0])[0] == 1.0


# --------------------------------------------------------------------------- zones and advice
def test_safe_places_avoid_every_reach_area():
    grid = RoomGrid([[0, 0], [4, 0], [4, 3], [0, 3]], 0.05)
    left = grid.polygon_mask([[0, 0], [2.2, 0], [2.2, 3], [0, 3]])
    safe = safe_places(grid, [left], ZoneParams())
    assert len(safe["places"]) == 1 and safe["places"][0]["name"] == "A"
    x, y = safe["places"][0]["centre"]
    assert x > 2.2 + ZoneParams().min_radius_m and 0 < y < 3
    assert not (safe["mask"] & left).any()
    # clearance: no safe cell within clearance_m of the reach area
    assert grid.centres[safe["mask"].ravel()][:, 0].min() >= 2.2 + ZoneParams().clearance_m - grid.cell
    everything = grid.polygon_mask([[-1, -1], [5, -1], [5, 4], [-1, 4]])
    assert safe_places(grid, [everything], ZoneParams())["places"] == []


def _frag(topple=None, slide=None, fall=None):
    def one(onset):
        if onset is None:
            return {"reached": "never", "onset": None, "median": None}
        return {"reached": "sometimes", "onset": onset, "median": onset + 0.3}
    return {"topple": one(topple), "slide": one(slide), "fall": one(fall)}


def test_advice_follows_shape_and_curves():
    move = {"m": 0.8, "intensity": 6.0, "above_design": False}
    shelf = object_advice(Shape(1.8, 0.3, 0.9, 0.0, 40.0), _frag(topple=5.2), move, 4.0)
    assert shelf["risk"] == "topple" and shelf["onset_class"] == "5+" and shelf["mitigate"]
    assert "Anchor it to the wall" in shelf["advice"][0]["text"] and shelf["advice"][0]["from_class"] == "5+"
    assert any("fall zone" in a["text"] for a in shelf["advice"])
    vase = object_advice(Shape(0.3, 0.1, 0.1, 1.6, 1.0), _frag(fall=4.6), move, 4.0)
    assert "move it low" in vase["advice"][0]["text"] and vase["risk"] == "fall"
    desk = object_advice(Shape(0.72, 0.7, 1.4, 0.0, 40.0), _frag(slide=5.8), move, 4.0)
    assert "stoppers" in desk["advice"][0]["text"] and desk["mitigate"] and desk["advice"][0]["kind"] == "stoppers"
    chair = object_advice(Shape(0.9, 0.5, 0.5, 0.0, 6.0), _frag(slide=5.8), move, 4.0)
    assert not chair["mitigate"] and chair["advice"][0]["kind"] == "slides"
    calm = object_advice(Shape(0.5, 0.5, 0.5, 0.0, 30.0), _frag(), move, 4.0)
    assert calm["risk"] == "none" and calm["advice"][0]["from"] is None and not calm["mitigate"]
    late = object_advice(Shape(1.8, 0.3, 0.9, 0.0, 40.0), _frag(topple=6.8), move, 4.0)
    assert not late["mitigate"] and late["onset_class"] == "7"


# --------------------------------------------------------------------------- the engine (real builds)
@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """The test room's bundle, its 4 runs and their serial results (the reference)."""
    tmp = tmp_path_factory.mktemp("hazard")
    saved = os.environ.get("QUAKE_HAZARD_WORKDIR")
    os.environ["QUAKE_HAZARD_WORKDIR"] = str(tmp / "work")       # inherited by the cluster's workers
    bf.build_room_model(tmp / "scene")
    bundle = make_bundle(tmp / "scene", [RECORD])
    runs = plan_runs(bundle, INTENSITIES, OPTIONS, "test")
    serial = run_sweep(runs, bundle, OPTIONS, tmp / "serial", serial=True, progress=None)
    assert not serial["failed"], serial["failed"]
    yield {"tmp": tmp, "bundle": bundle, "runs": runs, "serial": serial["results"]}
    if saved is None:
        os.environ.pop("QUAKE_HAZARD_WORKDIR", None)
    else:
        os.environ["QUAKE_HAZARD_WORKDIR"] = saved


def _strip(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "wall_s"}


def test_serial_runs_are_physical(sweep):
    weak = [r for r in sweep["serial"].values() if r["intensity"] == 4.4]
    strong = [r for r in sweep["serial"].values() if r["intensity"] == 6.5]
    assert all(r["achieved_class"] == "4" and r["counts"]["toppled"] + r["counts"]["fell"] == 0 for r in weak)
    assert all(r["achieved_class"] == "7" for r in strong)
    # the tall thin ornament (b/h = 0.125) goes over at 7 in at least one direction; the heavy low box does not
    assert any(r["objects"]["ornament"]["toppled"] or r["objects"]["ornament"]["fell"] for r in strong)
    assert not any(r["objects"]["low_box"]["toppled"] for r in strong)
    assert "counter" not in strong[0]["objects"]                 # fixed: not a subject of the sweep
    for r in strong:
        o = r["objects"]["ornament"]
        assert len(o["swept"]) >= 3 and len(o["footprint_end"]) >= 3


def test_local_cluster_equals_serial_and_resumes(sweep):
    cache = sweep["tmp"] / "cluster"
    out = run_sweep(sweep["runs"], sweep["bundle"], OPTIONS, cache, workers=2, progress=None)
    assert out["engine"] == "local" and out["workers"] == 2 and out["computed"] == 4 and not out["failed"]
    assert {k: _strip(v) for k, v in out["results"].items()} == {k: _strip(v) for k, v in sweep["serial"].items()}
    again = run_sweep(sweep["runs"], sweep["bundle"], OPTIONS, cache, workers=2, progress=None)
    assert again["computed"] == 0 and again["cached"] == 4 and again["results"] == out["results"]
    # a half-written cache file (a crash while writing) is recomputed, not trusted
    key = sweep["runs"][0].key
    (cache / f"{key}.json").write_text('{"format": "quake-hazard-run", "ver')
    healed = run_sweep(sweep["runs"], sweep["bundle"], OPTIONS, cache, serial=True, progress=None)
    assert healed["computed"] == 1 and _strip(healed["results"][key]) == _strip(sweep["serial"][key])


def test_a_worker_killed_mid_run_loses_and_duplicates_nothing(sweep):
    from distributed import Client, LocalCluster
    cache = sweep["tmp"] / "killed"
    messages: list[str] = []
    box: dict = {}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=50) as cluster, Client(cluster) as client:
        pids = set(client.run(os.getpid).values())
        th = threading.Thread(target=lambda: box.update(
            run_sweep(sweep["runs"], sweep["bundle"], OPTIONS, cache, client=client, progress=messages.append)))
        th.start()
        victim, build = None, None
        deadline = time.monotonic() + 120
        while victim is None and time.monotonic() < deadline:       # a worker with a build running under it
            for pid in pids:
                try:
                    kids = [c for c in psutil.Process(pid).children() if "build" in c.cmdline()]
                except psutil.NoSuchProcess:
                    continue
                if kids:
                    victim, build = pid, kids[0]
                    break
            time.sleep(0.05)
        assert victim is not None, "no build started on the cluster"
        os.kill(victim, signal.SIGKILL)
        th.join(timeout=300)
        assert not th.is_alive()
        assert not psutil.pid_exists(build.pid) or build.status() == psutil.STATUS_ZOMBIE, \
            "the killed worker's build kept running"
    out = box
    assert not out["failed"] and out["computed"] == 4
    assert sorted(p.name for p in cache.glob("*.json")) == sorted(f"{r.key}.json" for r in sweep["runs"])
    finished = [m for m in messages if m.startswith("hazard: run ")]
    assert len(finished) == 4, finished
    assert {k: _strip(v) for k, v in out["results"].items()} == {k: _strip(v) for k, v in sweep["serial"].items()}


def test_a_cluster_started_with_the_dask_commands(sweep, tmp_path):
    """The documented remote set-up: `dask scheduler` + `dask worker ADDRESS --nthreads 1` as separate
    processes; the worker unpacks the bundle into its own folder and the results come back through Dask."""
    dask = str(Path(sys.executable).parent / "dask")
    info = tmp_path / "scheduler.json"
    remote = tmp_path / "worker_disk"
    env = dict(os.environ, QUAKE_HAZARD_WORKDIR=str(remote))
    procs = [subprocess.Popen([dask, "scheduler", "--port", "0", "--no-dashboard", "--scheduler-file", str(info)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        deadline = time.monotonic() + 60
        while not info.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(info.read_text())["address"]
        procs.append(subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--no-dashboard",
                                       "--local-directory", str(tmp_path / "dask_tmp")],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        runs = sweep["runs"][:2]
        out = run_sweep(runs, sweep["bundle"], OPTIONS, tmp_path / "cache", scheduler=address, progress=None)
    finally:
        for p in procs[::-1]:
            p.terminate()
            p.wait(timeout=60)
    assert out["engine"] == address and out["workers"] == 1 and out["computed"] == 2 and not out["failed"]
    assert {k: _strip(v) for k, v in out["results"].items()} == {r.key: _strip(sweep["serial"][r.key]) for r in runs}
    assert (remote / "bundles" / sweep["bundle"].sha256[:16] / "scene" / "scene.json").is_file()
    assert list((remote / "runs").iterdir()) == []            # each run's build folder is gone


def test_scheduler_address_is_checked(sweep, tmp_path, monkeypatch):
    from quake_addon.errors import QuakeError
    from quake_addon.hazard import engine
    monkeypatch.setattr(engine, "SCHEDULER_TIMEOUT_S", 2.0)
    with pytest.raises(UsageError, match="tcp://"):
        run_sweep(sweep["runs"][:1], sweep["bundle"], OPTIONS, tmp_path, scheduler="localhost:1", progress=None)
    with pytest.raises(QuakeError, match="cannot reach the Dask scheduler"):
        run_sweep(sweep["runs"][:1], sweep["bundle"], OPTIONS, tmp_path / "b", scheduler="tcp://127.0.0.1:9",
                  progress=None)


# --------------------------------------------------------------------------- the sheet, in a real browser
def test_hazard_sheet_prints_in_chromium(sweep):
    from quake_addon.hazard.browser import print_pdf
    from quake_addon.hazard.pipeline import analyse, rest_check
    from quake_addon.hazard.sheet import write_sheet
    out = sweep["tmp"] / "sheet"
    out.mkdir()
    results = [sweep["serial"][r.key] for r in sweep["runs"]]
    analysis = analyse(sweep["bundle"], results)
    by_id = {o["id"]: o for o in analysis["objects"]}
    assert by_id["ornament"]["risk"] in ("topple", "fall") and by_id["ornament"]["fragility"]["topple"]["runs"] == 4
    assert "counter" not in by_id and analysis["numbers"]["counter"] > 0
    summary = {"scene": "test room", "records": {"AA06EA01": ["AA06EA01.csv"]}, "intensities": INTENSITIES,
               "runs": 4, "options": {"repeats": 2, "duration_s": 5.0}, "objects": analysis["objects"],
               "safe": analysis["safe"], "mitigation": None, "rest_check": rest_check(results)}
    assert summary["rest_check"]["runs_above"] == 0 and summary["rest_check"]["worst_mm"] < 1.0
    html_path = write_sheet(out, summary, analysis, None, title="Test room")
    text = html_path.read_text()
    assert "{" not in text.split("</style>")[1], "raw data on the page"
    assert "JMA: “" in text and ("Anchor" in text or "move it low" in text or "put it away" in text)
    seen = print_pdf(html_path, out / "hazard.pdf", screenshot=out / "shot.png")
    assert seen["console_errors"] == [] and seen["broken_images"] == [] and seen["images"] >= 2
    assert 1 <= seen["pages"] <= 2
    assert (out / "hazard.pdf").read_bytes()[:5] == b"%PDF-"
    import matplotlib.image as mpimg
    shot = mpimg.imread(out / "shot.png")
    assert shot.shape[0] > 800 and float(shot[..., :3].std()) > 0.05      # not a blank page


def test_cli_reports_bad_input_in_one_line(tmp_path):
    quake = [sys.executable, "-m", "quake_addon", "hazard"]
    bad = subprocess.run(quake + [str(tmp_path), "--records", RECORD, "--out", str(tmp_path / "h")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "scene.json" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bf.build_room_model(tmp_path / "scene")
    grid = subprocess.run(quake + [str(tmp_path / "scene"), "--records", RECORD, "--intensities", "7:4:1",
                                   "--out", str(tmp_path / "h")], capture_output=True, text=True, timeout=60)
    assert grid.returncode == 1 and "--intensities" in grid.stderr and "Traceback" not in grid.stderr
    rec = subprocess.run(quake + [str(tmp_path / "scene"), "--records", str(tmp_path / "nope.csv"),
                                  "--out", str(tmp_path / "h")], capture_output=True, text=True, timeout=60)
    assert rec.returncode == 1 and "nope.csv" in rec.stderr and len(rec.stderr.strip().splitlines()) == 1


def test_physics_only_build_writes_the_outcomes_and_no_media(tmp_path):
    bf.build_room_model(tmp_path / "scene")
    cmd = [sys.executable, "-m", "quake_addon", "build", str(tmp_path / "scene"), "--quake", RECORD,
           "--intensity", "5", "--duration", "2", "--settle", "0.5", "--stability", "1", "--physics-only",
           "--json", "--out", str(tmp_path / "x")]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    payload = json.loads(r.stdout)
    assert payload["counts"]["dynamic"] == 7 and payload["quake"]["achieved_class"] == "5+"
    made = {p.name for p in (tmp_path / "x").iterdir()}
    assert {"summary.json", "trajectories.npz", "experience.blend", "motion.npz"} <= made
    assert not made & {"audio.wav", "sound_library", "frames"}
    refused = subprocess.run(cmd[:-2] + ["--render", "preview", "--out", str(tmp_path / "y")], capture_output=True,
                             text=True, timeout=120)
    assert refused.returncode == 1 and "--physics-only" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
