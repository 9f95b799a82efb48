"""Point clouds of (point, colour, normal): the 3D format of the scan data (thesis 3.2.3).

"A pertinent format is a point cloud with colors and normals": P and N of the native grid become
one point per valid measurement (:func:`from_grid`), coloured from the RGB panorama by the caller.

Files:

- :func:`write_ply` writes binary little-endian PLY — ``double x y z``, ``float nx ny nz``,
  ``uchar red green blue`` and, when present, ``int label scanline step`` — atomically (temporary
  file beside the target, then rename).  open3d, Blender's PLY importer, MeshLab and CloudCompare
  read it; readers that do not know the int properties skip them.
- :func:`read_point_cloud` reads ``.ply`` (binary directly, ascii through open3d) and ``.pcd``
  through open3d, including PCL's ascii / binary / binary_compressed files and organised clouds
  (NaN and infinite points are dropped).  A missing, empty, truncated or malformed file raises one
  :class:`PointCloudError` naming the file — never a traceback from deep inside, never a silently
  empty cloud.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import QuakeError

__all__ = ["PointCloud", "PointCloudError", "from_grid", "write_ply", "read_point_cloud"]


class PointCloudError(QuakeError):
    """A point-cloud file is missing, empty, truncated or malformed."""


def _opt(a, dtype, n, name, width=None):
    if a is None:
        return None
    a = np.asarray(a)
    if width is not None:
        a = a.reshape(-1, width) if a.size == n * width else a
        if a.shape != (n, width):
            raise ValueError(f"{name} must be ({n}, {width}), got {a.shape}")
    else:
        a = a.reshape(-1)
        if a.shape != (n,):
            raise ValueError(f"{name} must have {n} entries, got {a.shape}")
    return np.ascontiguousarray(a, dtype=dtype)


@dataclass
class PointCloud:
    """Points (N, 3) float64 metres, optional colours (N, 3) uint8, normals (N, 3) float32, and
    optional per-point ints: ``labels`` (segment / object ids), ``scanline`` and ``step`` (where on
    the native grid the point was measured)."""

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    labels: np.ndarray | None = None
    scanline: np.ndarray | None = None
    step: np.ndarray | None = None

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.size == 0:
            pts = pts.reshape(0, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {np.shape(self.points)}")
        self.points = np.ascontiguousarray(pts)
        n = len(pts)
        if self.colors is not None:
            c = np.asarray(self.colors)
            if np.issubdtype(c.dtype, np.floating):   # [0, 1] floats, as open3d keeps them
                c = np.clip(np.rint(c * 255.0), 0, 255)
            self.colors = _opt(c, np.uint8, n, "colors", 3)
        self.normals = _opt(self.normals, np.float32, n, "normals", 3)
        self.labels = _opt(self.labels, np.int32, n, "labels")
        self.scanline = _opt(self.scanline, np.int32, n, "scanline")
        self.step = _opt(self.step, np.int32, n, "step")

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, index) -> "PointCloud":
        """The points selected by a boolean mask or an index array, with all their attributes."""
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return PointCloud(self.points[index], pick(self.colors), pick(self.normals), pick(self.labels),
                          pick(self.scanline), pick(self.step))

    def to_open3d(self):
        """An ``open3d.geometry.PointCloud`` with the points, normals and colours."""
        import open3d as o3d
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        if self.normals is not None:
            pc.normals = o3d.utility.Vector3dVector(self.normals.astype(np.float64))
        if self.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64) / 255.0)
        return pc


def from_grid(P, valid, normals=None, colors=None, *, labels=None) -> PointCloud:
    """One point per valid pixel of a native (K, steps) grid, in scanline-major order.

    ``P`` (K, steps, 3) metres, ``valid`` (K, steps); ``normals`` (K, steps, 3) with NaN where a
    normal is invalid (written as (0, 0, 0), the PLY convention for "no normal"); ``colors``
    (K, steps, 3) uint8 looked up from the RGB panorama; ``labels`` (K, steps) ints.  The grid
    position of every point is kept in ``scanline`` / ``step``.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise ValueError(f"points must be a (K, steps, 3) grid, got {P.shape}")
    mask = np.asarray(valid, dtype=bool) & np.isfinite(P).all(axis=2)
    rows, cols = np.nonzero(mask)
    n = None
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32)[rows, cols]
        n[~np.isfinite(n).all(axis=1)] = 0.0
    c = None if colors is None else np.asarray(colors)[rows, cols]
    lab = None if labels is None else np.asarray(labels)[rows, cols]
    return PointCloud(P[rows, cols], c, n, lab, rows, cols)


# --------------------------------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_dtype(cloud: PointCloud) -> list:
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if cloud.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if cloud.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name, arr in (("label", cloud.labels), ("scanline", cloud.scanline), ("step", cloud.step)):
        if arr is not None:
            fields.append((name, "<i4"))
    return fields


def write_ply(cloud: PointCloud, path, comment: str | None = None) -> Path:
    """Write ``cloud`` as binary little-endian PLY, atomically; returns the path."""
    path = Path(path)
    fields = _ply_dtype(cloud)
    data = np.empty(len(cloud), dtype=fields)
    data["x"], data["y"], data["z"] = cloud.points.T
    if cloud.normals is not None:
        data["nx"], data["ny"], data["nz"] = cloud.normals.T
    if cloud.colors is not None:
        data["red"], data["green"], data["blue"] = cloud.colors.T
    for name, arr in (("label", cloud.labels), ("scanline", cloud.scanline), ("step", cloud.step)):
        if arr is not None:
            data[name] = arr
    names = {"<f8": "double", "<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by quake_addon"]
    if comment:
        header += [f"comment {line}" for line in str(comment).splitlines()]
    header.append(f"element vertex {len(cloud)}")
    header += [f"property {names[t]} {n}" for n, t in fields]
    header.append("end_header")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(data.tobytes())
    return path


def _read_header_lines(path: Path, magic_end: bytes, max_bytes: int = 1 << 16):
    """Header lines (text) and the byte offset after them; None if ``magic_end`` never appears."""
    with open(path, "rb") as fh:
        head = fh.read(max_bytes)
    lines, pos = [], 0
    while pos < len(head):
        nl = head.find(b"\n", pos)
        if nl < 0:
            return None, None
        line = head[pos:nl].rstrip(b"\r")
        pos = nl + 1
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            return None, None
        lines.append(text)
        if text.strip().split(" ")[0] == magic_end.decode():
            return lines, pos
    return None, None


def _read_ply(path: Path) -> PointCloud:
    with open(path, "rb") as fh:
        magic = fh.read(5)
    if not (magic.startswith(b"ply\n") or magic == b"ply\r\n"):
        raise PointCloudError("not a PLY file (it does not start with 'ply')", path)
    lines, offset = _read_header_lines(path, b"end_header")
    if lines is None:
        raise PointCloudError("corrupt PLY header (no 'end_header' line)", path)
    fmt, elements = None, []
    for ln in lines[1:]:
        tok = ln.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3 and tok[2].isdigit():
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append((tok[-1], None))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise PointCloudError(f"corrupt PLY header line {ln!r}", path)
        elif tok[0] != "end_header":
            raise PointCloudError(f"corrupt PLY header line {ln!r}", path)
    vert = next((e for e in elements if e[0] == "vertex"), None)
    if vert is None or vert[1] == 0:
        raise PointCloudError("PLY file contains no points", path)
    names = [p[0] for p in vert[2]]
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudError("PLY vertices have no x, y, z properties", path)
    before = elements[:elements.index(vert)]
    simple = fmt in ("binary_little_endian", "binary_big_endian") and all(
        t is not None for e in before + [vert] for _, t in e[2])
    if not simple:  # ascii, or list properties before the vertices: open3d parses those
        return _read_with_open3d(path, vert[1])
    end = "<" if fmt == "binary_little_endian" else ">"
    skip = sum(e[1] * sum(np.dtype(t).itemsize for _, t in e[2]) for e in before)
    dtype = np.dtype([(n, end + t) for n, t in vert[2]])
    need = offset + skip + vert[1] * dtype.itemsize
    size = path.stat().st_size
    if size < need:
        raise PointCloudError(f"truncated PLY file: {size} bytes, {need} expected for {vert[1]} points", path)
    data = np.fromfile(path, dtype=dtype, count=vert[1], offset=offset + skip)
    pts = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
    normals = colors = None
    if {"nx", "ny", "nz"} <= set(names):
        normals = np.stack([data["nx"], data["ny"], data["nz"]], axis=1)
    for trio in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if set(trio) <= set(names):
            c = np.stack([data[k] for k in trio], axis=1)
            colors = c.astype(np.float64) if np.issubdtype(c.dtype, np.floating) else c
            break
    extra = {k: (data[k] if k in names else None) for k in ("label", "scanline", "step")}
    keep = np.isfinite(pts).all(axis=1)
    cloud = PointCloud(pts, colors, normals, extra["label"], extra["scanline"], extra["step"])
    cloud = cloud if keep.all() else cloud.subset(keep)
    if len(cloud) == 0:
        raise PointCloudError("PLY file contains no finite points", path)
    return cloud


# --------------------------------------------------------------------------------------- PCD
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def _pcd_header(path: Path) -> dict:
    lines, offset = _read_header_lines(path, b"DATA")
    if lines is None:
        raise PointCloudError("not a PCD file or corrupt header (no 'DATA' line in its header)", path)
    h = {}
    for ln in lines:
        tok = ln.strip().split()
        if not tok or tok[0].startswith("#"):
            continue
        if tok[0] not in _PCD_KEYS:
            raise PointCloudError(f"corrupt PCD header line {ln!r}", path)
        h[tok[0]] = tok[1:]
    try:
        fields = h["FIELDS"]
        size = [int(x) for x in h["SIZE"]]
        count = [int(x) for x in h.get("COUNT", ["1"] * len(fields))]
        width, height = int(h["WIDTH"][0]), int(h.get("HEIGHT", ["1"])[0])
        points = int(h.get("POINTS", [str(width * height)])[0])
        data = h["DATA"][0].lower()
        types = h["TYPE"]
    except (KeyError, IndexError, ValueError) as exc:
        raise PointCloudError(f"corrupt PCD header ({exc.__class__.__name__}: {exc})", path) from None
    if not (len(fields) == len(size) == len(types) == len(count)):
        raise PointCloudError("corrupt PCD header: FIELDS, SIZE, TYPE and COUNT differ in length", path)
    if not {"x", "y", "z"} <= set(fields):
        raise PointCloudError(f"PCD file has no x, y, z fields (fields: {' '.join(fields)})", path)
    if data not in ("ascii", "binary", "binary_compressed"):
        raise PointCloudError(f"unknown PCD DATA type {data!r}", path)
    if points <= 0:
        raise PointCloudError("PCD file contains no points", path)
    if points != width * height:
        raise PointCloudError(f"corrupt PCD header: POINTS {points} != WIDTH x HEIGHT {width * height}", path)
    point_size = sum(s * c for s, c in zip(size, count))
    remaining = path.stat().st_size - offset
    if data == "binary" and remaining < points * point_size:
        raise PointCloudError(f"truncated PCD file: {remaining} bytes of point data, "
                              f"{points * point_size} expected for {points} points", path)
    if data == "binary_compressed":
        with open(path, "rb") as fh:
            fh.seek(offset)
            sizes = np.frombuffer(fh.read(8), dtype="<u4")
        if sizes.size != 2:
            raise PointCloudError("truncated PCD file: the compressed block is missing", path)
        comp, raw = int(sizes[0]), int(sizes[1])
        if raw != points * point_size:
            raise PointCloudError(f"corrupt PCD file: compressed block holds {raw} bytes, "
                                  f"{points * point_size} expected for {points} points", path)
        if remaining - 8 < comp:
            raise PointCloudError(f"truncated PCD file: {remaining - 8} of {comp} compressed bytes present", path)
    if data == "ascii":  # open3d fills missing or unparsable ascii values with zeros: check them here
        with open(path, "rb") as fh:
            fh.seek(offset)
            tokens = fh.read().split()
        expected = points * sum(count)
        if len(tokens) != expected:
            raise PointCloudError(f"corrupt or truncated PCD ascii data: {len(tokens)} values, {expected} "
                                  f"expected for {points} points", path)
        try:
            np.array(tokens).astype(np.float64)
        except ValueError:
            raise PointCloudError("corrupt PCD ascii data: a value is not a number", path) from None
    return {"points": points, "data": data, "width": width, "height": height, "fields": fields}


def _read_with_open3d(path: Path, expected: int) -> PointCloud:
    import open3d as o3d
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    n = len(pc.points)
    if n == 0:
        raise PointCloudError(f"no finite points could be read (header announces {expected}): "
                              "corrupt point data, or every point is NaN", path)
    if n > expected:
        raise PointCloudError(f"corrupt file: {n} points read, header announces {expected}", path)
    colors = np.asarray(pc.colors) if pc.has_colors() else None
    normals = np.asarray(pc.normals) if pc.has_normals() else None
    return PointCloud(np.asarray(pc.points), colors, normals)


def read_point_cloud(path) -> PointCloud:
    """Read a ``.ply`` or ``.pcd`` point cloud; :class:`PointCloudError` (naming the file) if unusable.

    PCD files (PCL's ascii / binary / binary_compressed, organised or not) are checked here — header
    fields, point count, data size against the file's size — and then decoded by open3d; NaN and
    infinite points (the holes of an organised cloud) are dropped, so ``len(cloud)`` may be below the
    header's POINTS.  Colours come back as uint8, normals as float32 where the file has them.
    """
    path = Path(os.fspath(path))
    if not path.exists():
        raise PointCloudError("file not found", path)
    if not path.is_file():
        raise PointCloudError("not a file", path)
    try:
        size = path.stat().st_size
        if size == 0:
            raise PointCloudError("empty file (0 bytes)", path)
        suffix = path.suffix.lower()
        if suffix == ".ply":
            return _read_ply(path)
        if suffix == ".pcd":
            h = _pcd_header(path)
            return _read_with_open3d(path, h["points"])
        raise PointCloudError(f"unknown point-cloud format {path.suffix!r} (expected .ply or .pcd)", path)
    except PointCloudError:
        raise
    except (OSError, ValueError, MemoryError) as exc:
        raise PointCloudError(f"cannot read point cloud ({exc.__class__.__name__}: {exc})", path) from None
