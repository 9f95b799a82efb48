"""The GLB container, glTF's Y-up axes and a builder that appends binary data (glTF 2.0 spec, 4.4).

Coordinates: glTF is Y up; scene (x, y, z) -> glTF (x, z, -y), the mapping
Blender's exporter uses, applied to vectors, rotations and box sizes (a box's
own Y and Z edges swap).
"""
from __future__ import annotations

import json
import struct

import numpy as np

GLB_MAGIC = 0x46546C67
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

FLOAT = 5126
SHORT = 5122
UNSIGNED_INT = 5125
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, binary chunk) of a GLB file."""
    if len(data) < 12:
        raise ValueError("not a glTF 2.0 binary file (shorter than its header)")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2:
        raise ValueError("not a glTF 2.0 binary file")
    offset, doc, binary = 12, None, b""
    while offset + 8 <= min(length, len(data)):
        clen, ctype = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8: offset + 8 + clen]
        if ctype == CHUNK_JSON:
            doc = json.loads(chunk.decode("utf-8"))
        elif ctype == CHUNK_BIN:
            binary = bytes(chunk)
        offset += 8 + clen
    if doc is None:
        raise ValueError("GLB without a JSON chunk")
    return doc, binary


def write_glb(doc: dict, binary: bytes) -> bytes:
    """A GLB from a JSON document and a binary chunk (JSON padded with spaces, BIN with zeros)."""
    js = json.dumps(doc, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    js += b" " * (-len(js) % 4)
    out = [struct.pack("<II", len(js), CHUNK_JSON), js]
    if binary:
        binary = binary + b"\0" * (-len(binary) % 4)
        out += [struct.pack("<II", len(binary), CHUNK_BIN), binary]
    body = b"".join(out)
    return struct.pack("<III", GLB_MAGIC, 2, 12 + len(body)) + body


# --------------------------------------------------------------------------
# axis conversion
# --------------------------------------------------------------------------
def to_gltf_vec(v) -> list[float]:
    x, y, z = (float(a) for a in v)
    return [x, z, -y]


def to_gltf_vecs(p) -> np.ndarray:
    """(N, 3) scene vectors -> glTF axes."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def to_gltf_quat(q) -> list[float]:
    """Scene [w, x, y, z] -> glTF [x, y, z, w] in Y-up axes."""
    w, x, y, z = (float(a) for a in q)
    return [x, z, -y, w]


def to_gltf_quats(q) -> np.ndarray:
    """(N, 4) scene [w, x, y, z] -> glTF [x, y, z, w], normalised."""
    q = np.asarray(q, np.float64)
    g = np.stack([q[..., 1], q[..., 3], -q[..., 2], q[..., 0]], axis=-1)
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def box_size_gltf(size) -> list[float]:
    sx, sy, sz = (float(a) for a in size)
    return [sx, sz, sy]


# --------------------------------------------------------------------------
# node transforms
# --------------------------------------------------------------------------
def quat_xyzw_to_matrix(q) -> np.ndarray:
    x, y, z, w = (float(a) for a in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat_xyzw(m) -> list[float]:
    """Rotation matrix -> unit quaternion [x, y, z, w] (Shepperd's method), w >= 0."""
    m = np.asarray(m, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = v + [(m[k, j] - m[j, k]) / s]
    q = np.asarray(q) / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return [float(x) for x in q]


def node_local_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T    # glTF stores column-major
    m = np.eye(4)
    m[:3, :3] = quat_xyzw_to_matrix(node.get("rotation", [0, 0, 0, 1])) @ np.diag(node.get("scale", [1, 1, 1]))
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def parents(doc: dict) -> dict[int, int]:
    """Child node index -> parent node index."""
    return {c: i for i, n in enumerate(doc.get("nodes", [])) for c in n.get("children", [])}


def node_world_matrix(doc: dict, index: int) -> np.ndarray:
    up = parents(doc)
    m = node_local_matrix(doc["nodes"][index])
    while index in up:
        index = up[index]
        m = node_local_matrix(doc["nodes"][index]) @ m
    return m


def node_index(doc: dict, name: str) -> int | None:
    return next((i for i, n in enumerate(doc.get("nodes", [])) if n.get("name") == name), None)


class GlbBuilder:
    """Appends buffer views, accessors, meshes and nodes to a document and its binary chunk."""

    def __init__(self, doc: dict, binary: bytes):
        self.doc = doc
        self.bin = bytearray(binary)
        doc.setdefault("nodes", [])
        if not doc.get("buffers"):
            doc["buffers"] = [{"byteLength": 0}]

    def view(self, data: bytes, target: int | None = None) -> int:
        self.bin += b"\0" * (-len(self.bin) % 4)
        views = self.doc.setdefault("bufferViews", [])
        view = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        self.bin += data
        self.doc["buffers"][0]["byteLength"] = len(self.bin)
        return len(views) - 1

    def accessor(self, array: np.ndarray, kind: str, with_bounds: bool = False, *, normalized_short: bool = False,
                 target: int | None = None) -> int:
        """An accessor of float32 values, or of normalised int16 (``normalized_short``: values in [-1, 1])."""
        if normalized_short:
            a = np.ascontiguousarray(np.round(np.clip(array, -1, 1) * 32767), dtype=np.int16)
            spec = {"componentType": SHORT, "normalized": True}
        else:
            a = np.ascontiguousarray(array, dtype=np.float32)
            spec = {"componentType": FLOAT}
        spec = {"bufferView": self.view(a.tobytes(), target), **spec, "count": int(len(a)), "type": kind}
        if with_bounds:
            flat = a.reshape(len(a), -1)
            spec["min"] = [float(x) for x in flat.min(axis=0)]
            spec["max"] = [float(x) for x in flat.max(axis=0)]
        acc = self.doc.setdefault("accessors", [])
        acc.append(spec)
        return len(acc) - 1

    def mesh(self, name: str, vertices_gltf: np.ndarray, faces: np.ndarray) -> int:
        """A triangle mesh (positions in glTF axes, uint32 indices) referenced by nothing yet."""
        v = np.asarray(vertices_gltf, dtype=np.float32)
        pos = self.accessor(v, "VEC3", with_bounds=True, target=ARRAY_BUFFER)
        idx = np.asarray(faces, dtype=np.uint32).ravel()
        acc = self.doc.setdefault("accessors", [])
        acc.append({"bufferView": self.view(idx.tobytes(), ELEMENT_ARRAY_BUFFER), "componentType": UNSIGNED_INT,
                    "count": len(idx), "type": "SCALAR"})
        meshes = self.doc.setdefault("meshes", [])
        meshes.append({"name": name, "primitives": [{"attributes": {"POSITION": pos}, "indices": len(acc) - 1,
                                                     "mode": 4}]})
        return len(meshes) - 1

    def node(self, spec: dict) -> int:
        self.doc["nodes"].append(spec)
        return len(self.doc["nodes"]) - 1

    def finish(self) -> tuple[dict, bytes]:
        if not self.bin:
            self.doc.pop("buffers", None)
        return self.doc, bytes(self.bin)


def read_accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    """The values of a (non-sparse) accessor as float64 (normalised integers scaled back)."""
    acc = doc["accessors"][index]
    dtype = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
             5126: np.float32}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc["type"]]
    view = doc["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    item = np.dtype(dtype).itemsize * width
    stride = view.get("byteStride", item)
    raw = np.frombuffer(binary, dtype=np.uint8, count=stride * (acc["count"] - 1) + item, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(acc["count"], item), strides=(stride, 1))
    out = np.ascontiguousarray(rows).view(dtype).reshape(acc["count"], width).astype(np.float64)
    if acc.get("normalized"):
        out = np.maximum(out / float(np.iinfo(dtype).max), -1.0)
    return out[:, 0] if width == 1 else out
