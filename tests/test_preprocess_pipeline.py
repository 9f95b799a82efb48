"""Session preprocessing pipeline (thesis 3.2.2-3.2.3): outputs, accuracy against the virtual room's
truth, idempotence / incremental runs, interrupted runs, loading, real PCD scans.

The accuracy tests run the pipeline once on the full-resolution tiny spot (720 scanlines x 1081
steps, 72 frames of 1280 x 1024; cached by ``session_fixtures``); the bookkeeping tests use a
cheap two-spot session (1° scanlines, a frame every 10°, a quarter-size sensor).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from session_fixtures import FULL_TINY, cached_session, copy_session, make_session, session_cache_root
from quake_addon.preprocess import evaluation
from quake_addon.preprocess import pipeline as pl
from quake_addon.preprocess import read_point_cloud
from quake_addon.preprocess.pipeline import (PreprocessError, PreprocessParams, load_clouds, load_preprocessed_spot,
                                             preprocess_session, spot_fingerprint)

SCANS = Path(__file__).resolve().parent / "data" / "scans"
SMALL = dict(preset="tiny", scanline_step_deg=1.0, frame_step_deg=10.0, camera_scale=0.25, seed=0)
FAST = dict(panorama_height=256, view_height=180, truth_metrics=False)


@pytest.fixture(scope="module")
def full(request, tmp_path_factory):
    src = cached_session(session_cache_root(request), **FULL_TINY)
    out = tmp_path_factory.mktemp("preprocessed")
    lines: list[str] = []
    t0 = time.perf_counter()
    summary = preprocess_session(src, out, progress=lines.append)
    return {"src": src, "out": out, "summary": summary, "lines": lines, "seconds": time.perf_counter() - t0}


@pytest.fixture(scope="module")
def small_src(request):
    return cached_session(session_cache_root(request), **SMALL)


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if ".tmp" in p.name]


# ------------------------------------------------------------------------------- full spot
def test_outputs_written_and_cloud_readable_by_open3d(full):
    import open3d as o3d
    folder = full["out"] / "spot_00"
    info = json.loads((folder / "spot.json").read_text())
    assert info["status"] == "complete" and info["frame"] == "scanner-base" and len(info["fingerprint"]) == 64
    for name in pl.ARTIFACTS + ("cloud_world.ply", "spot.json"):
        assert (folder / name).stat().st_size > 0, name
    assert not _temporaries(full["out"])
    pc = o3d.io.read_point_cloud(str(folder / "cloud.ply"))
    n = info["points"]
    assert len(pc.points) == n > 300_000
    assert pc.has_colors() and pc.has_normals()
    pts, nrm = np.asarray(pc.points), np.asarray(pc.normals)
    has_n = np.linalg.norm(nrm, axis=1) > 0.5
    assert has_n.mean() > 0.9 and np.allclose(np.linalg.norm(nrm[has_n], axis=1), 1.0, atol=1e-4)
    # normals face the scanner (the LRF centre is the base origin)
    assert (np.einsum("ij,ij->i", nrm[has_n], pts[has_n]) < 0).mean() > 0.999
    cols = np.asarray(pc.colors)
    assert cols.std(axis=0).min() > 0.02                      # real colours, not a constant
    # the panorama and the views
    pano = cv2.imread(str(folder / "panorama.png"))
    assert pano.shape == (1024, 2048, 3)
    for name in ("distance.png", "intensity.png", "normals.png"):
        assert cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED).shape[:2] == (720, 1440)
    with np.load(folder / "range_grid.npz") as z:
        assert z["ranges_mm"].shape == (720, 1081) and z["normals"].shape == (720, 1081, 3)
        assert z["valid"].sum() > 0.95 * 720 * 1081
        assert int(z["cloud_mask"].sum()) == n


def test_normals_on_planar_surfaces_filtered_vs_raw(full):
    t = full["summary"]["spots"][0]["metrics"]["truth"]
    f, r = t["normals_planar_filtered"], t["normals_planar_raw"]
    re_f, re_r = t["range_error_planar_filtered_mm"], t["range_error_planar_raw_mm"]
    print(f"planar normals: raw median {r['median_deg']:.1f} deg, filtered {f['median_deg']:.2f} deg "
          f"(mean {f['mean_deg']:.2f}, p95 {f['p95_deg']:.1f}, n {f['n']})")
    print(f"range error on planes: raw rms {re_r['rms']:.1f} mm, filtered rms {re_f['rms']:.2f} mm; all "
          f"surfaces filtered rms {t['range_error_filtered_mm']['rms']:.1f} mm (mixed pixels at edges), "
          f"median |e| {t['range_error_filtered_mm']['mae']:.2f} mm")
    print(f"edge migration raw {t['edge_migration_raw']:.4f}, filtered {t['edge_migration_filtered']:.4f}")
    assert f["n"] > 200_000
    assert f["median_deg"] <= 3.0
    assert r["median_deg"] >= 5 * f["median_deg"]            # raw is much worse (Fig. 3.18 vs 3.20)
    assert re_f["rms"] < 0.3 * re_r["rms"] and abs(re_f["mean"]) < 1.0
    assert t["edge_migration_filtered"] < 0.03


def test_panorama_metrics_recorded(full):
    m = full["summary"]["spots"][0]["metrics"]
    p, t = m["panorama"], m["truth"]
    print(f"seams {p['seam_visibility_before']:.4f} -> {p['seam_visibility_after']:.4f}; colour error "
          f"{t['panorama_colour_error_before']['nmae']:.4f} -> {t['panorama_colour_error_after']['nmae']:.4f}; "
          f"misregistration {t['panorama_misregistration_direction_only']['mean_px']:.2f} px -> "
          f"{t['panorama_misregistration_depth_aware']['mean_px']:.2f} px")
    assert p["seam_visibility_before"] >= 5 * p["seam_visibility_after"]
    assert min(m["alpha_vs_inverse_exposure_gain_r"]) > 0.9
    assert t["panorama_colour_error_after"]["nmae"] < 0.04
    assert t["panorama_misregistration_depth_aware"]["mean_px"] < 0.25 * \
        t["panorama_misregistration_direction_only"]["mean_px"]
    assert m["filter"]["intensity_sigma_used"] > m["filter"]["intensity_sigma"]     # noise-adapted
    on_disk = json.loads((full["out"] / "spot_00" / "metrics.json").read_text())
    assert on_disk["points"] == m["points"]


def test_world_cloud_sits_in_the_room(full):
    spot = load_preprocessed_spot(full["out"], "spot_00")
    base, world = spot.cloud, evaluation.world_cloud(spot)
    M = evaluation.world_from_base(spot)
    assert np.allclose(world.points, base.points @ M[:3, :3].T + M[:3, 3], atol=1e-9)
    floor = (world.normals[:, 2] > 0.98) & (world.points[:, 2] < 0.3)
    ceiling = (world.normals[:, 2] < -0.98) & (world.points[:, 2] > 2.0)
    assert floor.sum() > 1000 and ceiling.sum() > 1000
    assert abs(np.median(world.points[floor, 2])) < 0.003                   # floor at z = 0
    assert abs(np.median(world.points[ceiling, 2]) - 2.4) < 0.003            # tiny room: 2.4 m high


def test_point_colours_come_from_the_right_surfaces(full):
    """Colours registered with the geometry: the wooden floor is brown, the walls are grey."""
    spot = load_preprocessed_spot(full["out"], "spot_00")
    w = evaluation.world_cloud(spot)
    c = w.colors.astype(float)
    floor = (w.normals[:, 2] > 0.98) & (w.points[:, 2] < 0.05)
    wall = (np.abs(w.normals[:, 2]) < 0.1) & (w.points[:, 2] > 1.2) & (w.points[:, 2] < 1.8)
    f, g = c[floor].mean(axis=0), c[wall].mean(axis=0)
    print(f"mean colour floor {np.round(f)}, walls {np.round(g)}")
    assert f[0] - f[2] > 25                   # brown: red well above blue
    assert abs(g[0] - g[2]) < 15              # grey walls
    assert spot.metrics["colour_covered_fraction"] > 0.75


def test_progress_lines_per_stage(full):
    lines = full["lines"]
    for stage in ("load", "filter", "normals", "panorama", "cloud", "write", "truth", "done"):
        assert any(line.startswith("preprocess spot_00: " + stage) for line in lines), stage
    print("\n".join(lines))
    s = full["summary"]["spots"][0]
    core = s["metrics"]["seconds"]["core"]
    print(f"spot_00: {s['points']} points, core stages {core:.1f} s, with truth metrics {s['seconds']:.1f} s")


def test_load_preprocessed_spot_and_clouds(full):
    spot = load_preprocessed_spot(full["out"], "spot_00")
    assert spot.panorama["linear"].shape == (1024, 2048, 3) and spot.panorama["coverage"].dtype == bool
    assert spot.panorama_srgb.shape == (1024, 2048, 3)
    assert spot.grid["ranges_mm"].shape == (720, 1081)
    assert np.allclose(np.prod(spot.panorama["alpha"], axis=0), 1.0)
    folder = full["out"] / "spot_00"
    pcds = sorted(SCANS.glob("*.pcd"))
    assert len(pcds) >= 2
    clouds = load_clouds([folder, folder / "cloud.ply", *pcds])
    assert len(clouds[0]) == len(clouds[1]) == spot.info["points"]
    assert np.array_equal(clouds[0].points, clouds[1].points)
    for path, cloud in zip(pcds, clouds[2:]):
        ref = read_point_cloud(path)                      # the same code path as our PLYs
        assert len(cloud) == len(ref) > 1000 and np.array_equal(cloud.points, ref.points)
    world = load_clouds([folder], frame="world")[0]
    assert len(world) == len(clouds[0])
    with pytest.raises(PreprocessError):
        load_clouds([SCANS])                               # a folder that is no preprocessed spot
    with pytest.raises(PreprocessError):
        load_preprocessed_spot(full["out"], "spot_99")


# ------------------------------------------------------------------------- bookkeeping
def test_idempotent_and_incremental(small_src, tmp_path):
    sess = copy_session(small_src, tmp_path / "session")
    out = tmp_path / "out"
    t0 = time.perf_counter()
    s1 = preprocess_session(sess, out, progress=None, **FAST)
    first = time.perf_counter() - t0
    assert [s["skipped"] for s in s1["spots"]] == [False, False]
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.parent != out}

    t0 = time.perf_counter()
    lines: list[str] = []
    s2 = preprocess_session(sess, out, progress=lines.append, **FAST)
    second = time.perf_counter() - t0
    print(f"first run {first:.1f} s, second run {second:.2f} s")
    assert [s["skipped"] for s in s2["spots"]] == [True, True]
    assert all("up to date" in line for line in lines)
    assert second < 2.0 and second < first / 3
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp                # nothing rewritten
    assert s2["spots"][0]["metrics"]["points"] == s1["spots"][0]["points"]

    # touching a frame's timestamp only: the content hash is the same, nothing to redo
    png = sess / "spots" / "spot_01" / "frames" / "frame_0003.png"
    os.utime(png, None)
    assert [s["skipped"] for s in preprocess_session(sess, out, progress=None, **FAST)["spots"]] == [True, True]
    # changing a frame re-runs that spot only (replace, do not write in place: the copy shares
    # the cached session's frames by hard links)
    img = cv2.imread(str(png))
    img[100:110, 100:110] = 255 - img[100:110, 100:110]
    tmp = png.with_name("new.png")
    cv2.imwrite(str(tmp), img)
    os.replace(tmp, png)
    s3 = preprocess_session(sess, out, progress=None, **FAST)
    assert [s["skipped"] for s in s3["spots"]] == [True, False]
    assert (out / "spot_00" / "cloud.ply").stat().st_mtime_ns == stamp[out / "spot_00" / "cloud.ply"]
    assert (out / "spot_01" / "cloud.ply").stat().st_mtime_ns != stamp[out / "spot_01" / "cloud.ply"]
    # other parameters: another fingerprint
    fp = json.loads((out / "spot_00" / "spot.json").read_text())["fingerprint"]
    assert spot_fingerprint(sess, "spot_00", PreprocessParams(panorama_height=256, view_height=180)) == fp
    assert spot_fingerprint(sess, "spot_00", PreprocessParams(panorama_height=128, view_height=180)) != fp
    # force redoes everything
    assert [s["skipped"] for s in preprocess_session(sess, out, progress=None, force=True, spots=["spot_00"],
                                                     **FAST)["spots"]] == [False]
    assert not _temporaries(out)
    assert json.loads((out / "summary.json").read_text())["spots"][0]["spot"] == "spot_00"


def test_interrupted_run_leaves_no_half_written_artifact(small_src, tmp_path, monkeypatch):
    sess = copy_session(small_src, tmp_path / "session")
    out = tmp_path / "out"
    preprocess_session(sess, out, spots=["spot_00"], progress=None, **FAST)
    # the next run is killed half-way through the spot, while the range grid is being written
    real_savez = np.savez

    def dying_savez(fh, **arrays):
        if "ranges_mm" not in arrays:
            return real_savez(fh, **arrays)
        fh.write(b"PK\x03\x04 half of a file")
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(pl.np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        preprocess_session(sess, out, spots=["spot_00"], progress=None, force=True, **FAST)
    monkeypatch.setattr(pl.np, "savez", real_savez)
    folder = out / "spot_00"
    assert not (folder / "spot.json").exists()              # not marked done
    assert not _temporaries(out)                            # the torn write went with its temporary
    with np.load(folder / "range_grid.npz") as z:           # the file there is the old, complete one
        assert z["ranges_mm"].shape == (360, 1081)
    with pytest.raises(PreprocessError):
        load_preprocessed_spot(out, "spot_00")
    # a process killed by a signal leaves its temporary behind: the next run removes it
    stale = folder / ".cloud.ply.abc123.tmp.ply"
    stale.write_bytes(b"ply\nhalf")
    s = preprocess_session(sess, out, spots=["spot_00"], progress=None, **FAST)
    assert s["spots"][0]["skipped"] is False
    assert not stale.exists() and not _temporaries(out)
    assert load_preprocessed_spot(out, "spot_00").info["status"] == "complete"


def test_incomplete_spots(small_src, tmp_path):
    sess = copy_session(small_src, tmp_path / "session")
    sj = sess / "spots" / "spot_01" / "spot.json"
    info = json.loads(sj.read_text())
    info["status"] = "in_progress"
    sj.write_text(json.dumps(info))
    out = tmp_path / "out"
    s = preprocess_session(sess, out, progress=None, **FAST)
    assert [(x["spot"], x["skipped"]) for x in s["spots"]] == [("spot_00", False), ("spot_01", True)]
    assert s["spots"][1]["reason"] == "in_progress"
    with pytest.raises(PreprocessError, match="in_progress"):
        preprocess_session(sess, out, spots=["spot_01"], progress=None, **FAST)
    with pytest.raises(PreprocessError, match="room.json"):
        (sess / "room.json").unlink()
        preprocess_session(sess, out, truth_metrics=True, panorama_height=256, progress=None)


def test_half_turn_session(tmp_path):
    """A half turn (no wrap pair, no wrap of the scanline rows) goes through as well."""
    sess = make_session(tmp_path / "s", "tiny", 180.0, 2.0, spots=["spot_01"], frame_step_deg=10.0,
                        camera_scale=0.25)
    s = preprocess_session(sess, tmp_path / "out", progress=None, **FAST)
    m = s["spots"][0]["metrics"]
    assert m["full_turn"] is False and m["grid"] == [90, 1081]
    assert m["panorama"]["frames"] == 18 and 0.3 < m["panorama"]["coverage_fraction"] < 0.5
    assert m["panorama"]["seam_visibility_after"] < m["panorama"]["seam_visibility_before"]
    # a half turn keeps both half-planes: together they see all around
    assert m["points"] > 0.95 * 90 * 1081 * m["valid_fraction"]
    spot = load_preprocessed_spot(tmp_path / "out", "spot_01")
    assert len(spot.cloud) == m["points"]
