"""What reconstruction reads: the scanner's own view of each spot, nothing the emulator knows.

Reconstruction (thesis 3.3) starts from what preprocessing (3.2) writes per spot:

- ``cloud.ply``: points in the spot's *scanner-base frame* (origin on the rotation axis at the
  LRF's height, Z along the rotation axis), normals facing the scanner, colours from the panorama;
- ``panorama.npz``: the equirectangular linear-RGB panorama (``linear``, ``coverage``,
  ``saturated``) and its projection centre ``centre`` in the base frame;
- ``spot.json``: the marker that the spot is complete (``format``, ``status``, ``version``,
  ``fingerprint`` of its inputs).

Real scans that come as plain point-cloud files (``.ply``, ``.pcd``, e.g. PCL's) are read too; they
have no panorama, often no colours and no normals (normals are then estimated, oriented towards the
sensor at the file's origin).

This module is the only door through which reconstruction reads scan data, and it reads exactly
the files and keys above — the pose of a spot is what alignment (3.3.2) finds, never something
written beside the cloud.  Each input carries a ``key`` (the preprocessing fingerprint and the size
and modification time of every file read, or a content hash for plain files), so a stage whose
inputs have not changed can reuse its cached result.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import QuakeError
from ..preprocess.point_cloud import PointCloud, read_point_cloud

__all__ = ["ReconError", "ScanInput", "load_scan_inputs", "estimate_normals"]

SPOT_FORMAT = "quake-preprocessed-spot"
CLOUD_SUFFIXES = (".ply", ".pcd")


class ReconError(QuakeError):
    """Reconstruction cannot proceed: bad or missing inputs, or a stage that found nothing usable."""


@dataclasses.dataclass
class ScanInput:
    """One scan (spot) as reconstruction sees it.

    ``cloud``: points in the scan's own frame (for spots: the scanner base).  ``origin``: where the
    sensor was in that frame (the panorama centre for spots, the frame origin for files).
    ``folder``: the preprocessed spot folder (None for plain files); ``key``: changes whenever any
    file read changes.
    """

    name: str
    cloud: PointCloud
    origin: np.ndarray
    source: Path
    folder: Path | None
    key: str

    @property
    def has_panorama(self) -> bool:
        return self.folder is not None and (self.folder / "panorama.npz").exists()

    @functools.cached_property
    def panorama(self) -> dict | None:
        """``linear`` (H, 2H, 3) float32, ``coverage`` (H, 2H) bool, ``saturated``, ``centre`` (3,);
        None for scans without one."""
        if not self.has_panorama:
            return None
        path = self.folder / "panorama.npz"
        try:
            with np.load(path) as z:
                out = {k: z[k] for k in ("linear", "coverage", "saturated", "centre") if k in z.files}
        except (OSError, ValueError) as exc:
            raise ReconError(f"cannot read the panorama ({exc})", path) from None
        for k in ("linear", "coverage", "centre"):
            if k not in out:
                raise ReconError(f"panorama has no '{k}' array; run preprocessing again", path)
        lin = out["linear"]
        if lin.ndim != 3 or lin.shape[2] != 3 or lin.shape[1] != 2 * lin.shape[0]:
            raise ReconError(f"panorama 'linear' must be (H, 2H, 3), got {lin.shape}", path)
        return out


def _file_stamp(path: Path) -> str:
    st = path.stat()
    return f"{path.name}:{st.st_size}:{st.st_mtime_ns}"


def _content_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def estimate_normals(cloud: PointCloud, origin, *, radius_m: float = 0.1, max_nn: int = 30) -> PointCloud:
    """The cloud with normals (hybrid radius / k-NN PCA through open3d) turned towards ``origin``."""
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    n = np.asarray(pc.normals)
    flip = np.einsum("ij,ij->i", n, np.asarray(origin, float) - cloud.points) < 0
    n[flip] *= -1
    return PointCloud(cloud.points, cloud.colors, n.astype(np.float32), cloud.labels, cloud.scanline, cloud.step)


def _load_spot_folder(folder: Path) -> ScanInput:
    marker = folder / "spot.json"
    try:
        info = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ReconError(f"cannot read the spot marker ({exc.__class__.__name__}: {exc})", marker) from None
    if not isinstance(info, dict) or info.get("format") != SPOT_FORMAT:
        raise ReconError(f"not a preprocessed spot (format is not {SPOT_FORMAT!r})", marker)
    if info.get("status") != "complete":
        raise ReconError("the spot's preprocessing did not finish; run quake preprocess again", marker)
    cloud_path = folder / "cloud.ply"
    if not cloud_path.exists():
        raise ReconError("no cloud.ply: run quake preprocess again", folder)
    cloud = read_point_cloud(cloud_path)
    if len(cloud) < 100:
        raise ReconError(f"only {len(cloud)} points: nothing to reconstruct from", cloud_path)
    stamps = [str(info.get("fingerprint")), _file_stamp(cloud_path)]
    origin = np.zeros(3)
    pano = folder / "panorama.npz"
    if pano.exists():
        stamps.append(_file_stamp(pano))
        try:
            with np.load(pano) as z:
                origin = np.asarray(z["centre"], dtype=np.float64).reshape(3)
        except (OSError, KeyError, ValueError) as exc:
            raise ReconError(f"cannot read the panorama centre ({exc})", pano) from None
    if cloud.normals is None or not np.any(cloud.normals):
        cloud = estimate_normals(cloud, origin)
    name = str(info.get("spot") or folder.name)
    return ScanInput(name=name, cloud=cloud, origin=origin, source=folder, folder=folder,
                     key=hashlib.sha256("|".join(stamps).encode()).hexdigest()[:32])


def _load_cloud_file(path: Path) -> ScanInput:
    cloud = read_point_cloud(path)
    if len(cloud) < 100:
        raise ReconError(f"only {len(cloud)} points: nothing to reconstruct from", path)
    origin = np.zeros(3)
    if cloud.normals is None or not np.any(cloud.normals):
        cloud = estimate_normals(cloud, origin)
    return ScanInput(name=path.stem, cloud=cloud, origin=origin, source=path, folder=None,
                     key=_content_hash(path)[:32])


def _is_spot_folder(p: Path) -> bool:
    return (p / "spot.json").is_file() and (p / "cloud.ply").exists()


def load_scan_inputs(paths: Sequence) -> list[ScanInput]:
    """The scans named by ``paths``: a preprocessing output folder (every complete spot in it, in
    name order), single preprocessed spot folders, or point-cloud files (``.ply``, ``.pcd``).

    Raises :class:`ReconError` naming the path for anything unusable (missing, unfinished,
    unreadable, fewer than two scans in all is allowed: alignment then has nothing to do).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    scans: list[ScanInput] = []
    for raw in paths:
        p = Path(os.fspath(raw))
        if not p.exists():
            raise ReconError("no such file or folder", p)
        if p.is_dir():
            if _is_spot_folder(p):
                scans.append(_load_spot_folder(p))
                continue
            spots = sorted(q for q in p.iterdir() if q.is_dir() and (q / "spot.json").is_file())
            if not spots:
                raise ReconError("neither a preprocessed spot nor a folder of them (no */spot.json): "
                                 "run quake preprocess SESSION --out THIS_FOLDER first", p)
            scans.extend(_load_spot_folder(q) for q in spots)
        elif p.suffix.lower() in CLOUD_SUFFIXES:
            scans.append(_load_cloud_file(p))
        else:
            raise ReconError(f"not a point cloud ({', '.join(CLOUD_SUFFIXES)}) or a preprocessed spot folder", p)
    if not scans:
        raise ReconError("no scans given")
    names = [s.name for s in scans]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ReconError(f"two scans share the name {dup[0]!r}; give each spot once")
    return scans
