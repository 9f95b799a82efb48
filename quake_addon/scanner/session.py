"""Scan sessions on disk: everything a capture produced, resumable, nothing lost (thesis 3.2.1).

Layout (documented for users in ``docs/scan_session.md``)::

    SESSION/
      session.json                 format "quake-scan-session", version, source, spot list
      calibration.json             scanner calibration (quake_addon.scanner.calibration)
      room.json                    (emulated sessions) the room spec that was scanned
      spots/<name>/spot.json       plan, devices, status ("in_progress" | "complete"), pose hint
      spots/<name>/scanlines.journal   append-only journal while capturing (see below)
      spots/<name>/scanlines.npz   the compacted scanlines, written once the spot is complete
      spots/<name>/frames/frame_NNNN.png + frame_NNNN.json   camera frames and their metadata

Nothing a user captured is lost or mistaken for complete:

- Each scanline is appended to ``scanlines.journal`` as one self-checking record
  (magic, length, CRC-32) of fixed size, flushed to the OS at once, fsynced every
  ``FSYNC_EVERY`` records.  A process killed half-way leaves at most one torn
  record at the end; :meth:`SpotRecorder.open` detects it by its length,
  truncates it, and capture resumes at the first missing scanline.  A whole record
  that fails its check (a bad sector, a stray write) is skipped and every record
  after it kept; its scanline is captured again (``damaged_records`` says how many).
- A frame's PNG is written to a temporary name and renamed; its JSON sidecar is
  written last the same way, so a frame counts only once both exist.
- ``scanlines.npz`` and ``spot.json`` with status "complete" are written
  atomically after everything else; a spot without them is incomplete.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..atomic import atomic_path, write_json_atomic
from ..errors import QuakeError
from ..json_fields import Ctx, Fields, as_dict, as_list, json_type, relpath_problem
from ..json_fields import loads as json_loads

SESSION_FORMAT = "quake-scan-session"
SESSION_VERSION = 1
STEPS = 1081
FSYNC_EVERY = 40
_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")

# journal record: header, then ranges and intensity as uint32 (STEPS each), then CRC-32 of all before
_MAGIC = b"QSL1"
_HEADER = struct.Struct("<4sIiidqd")  # magic, payload length, scan_index, servo_position, target_deg, lrf_ms, host_s
_HEADER2 = struct.Struct("<dd")       # head_angle_deg (from present position), head_angle_after_deg
_PAYLOAD = 2 * STEPS * 4
_RECORD = _HEADER.size + _HEADER2.size + _PAYLOAD + 4


class SessionError(QuakeError):
    """A scan session folder is missing, malformed, or does not match the request."""


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


@dataclass
class Scanline:
    scan_index: int
    target_angle_deg: float
    servo_position: int
    head_angle_deg: float
    head_angle_after_deg: float
    lrf_timestamp_ms: int
    host_time_s: float
    ranges_mm: np.ndarray
    intensity: np.ndarray

    def pack(self) -> bytes:
        ranges = np.asarray(self.ranges_mm, dtype="<u4")
        inten = np.asarray(self.intensity if self.intensity is not None else np.zeros(STEPS), dtype="<u4")
        if ranges.shape != (STEPS,) or inten.shape != (STEPS,):
            raise SessionError(f"scanline {self.scan_index} has {ranges.shape} ranges; {STEPS} steps expected")
        body = (_HEADER.pack(_MAGIC, _PAYLOAD, self.scan_index, self.servo_position, self.target_angle_deg,
                             self.lrf_timestamp_ms, self.host_time_s)
                + _HEADER2.pack(self.head_angle_deg, self.head_angle_after_deg)
                + ranges.tobytes() + inten.tobytes())
        return body + struct.pack("<I", zlib.crc32(body))

    @classmethod
    def unpack(cls, rec: bytes) -> "Scanline | None":
        if len(rec) != _RECORD:
            return None
        body, crc = rec[:-4], struct.unpack("<I", rec[-4:])[0]
        if zlib.crc32(body) != crc:
            return None
        magic, length, idx, pos, target, lrf_ms, host_s = _HEADER.unpack_from(body, 0)
        if magic != _MAGIC or length != _PAYLOAD:
            return None
        head, head_after = _HEADER2.unpack_from(body, _HEADER.size)
        off = _HEADER.size + _HEADER2.size
        ranges = np.frombuffer(body, dtype="<u4", count=STEPS, offset=off).astype(np.int32)
        inten = np.frombuffer(body, dtype="<u4", count=STEPS, offset=off + STEPS * 4).astype(np.int32)
        return cls(idx, target, pos, head, head_after, lrf_ms, host_s, ranges, inten)


def read_journal(path: Path) -> tuple[list[Scanline], int, int]:
    """Valid records of a journal, the byte length of its whole records, and how many whole
    records are damaged (bad magic, length or CRC).

    Records have a fixed size, so a damaged record is skipped and the ones after it are still
    read; only a torn tail (a record cut short by a killed process) ends the journal.
    """
    out: list[Scanline] = []
    whole = damaged = 0
    with open(path, "rb") as fh:
        while True:
            rec = fh.read(_RECORD)
            if len(rec) < _RECORD:
                break
            whole += _RECORD
            line = Scanline.unpack(rec)
            if line is None:
                damaged += 1
                continue
            out.append(line)
    return out, whole, damaged


@dataclass
class CapturePlan:
    """What one spot's capture takes (thesis 3.2.1: scanline every 0.5°, frame every 5°, full turn)."""

    turn_deg: float = 360.0
    scanline_step_deg: float = 0.5
    frame_step_deg: float = 5.0

    @property
    def n_scanlines(self) -> int:
        return int(round(self.turn_deg / self.scanline_step_deg))

    @property
    def n_frames(self) -> int:
        return int(round(self.turn_deg / self.frame_step_deg))

    @property
    def scanlines_per_frame(self) -> int:
        return max(1, int(round(self.frame_step_deg / self.scanline_step_deg)))

    def to_dict(self) -> dict:
        return {"turn_deg": self.turn_deg, "scanline_step_deg": self.scanline_step_deg,
                "frame_step_deg": self.frame_step_deg, "n_scanlines": self.n_scanlines, "n_frames": self.n_frames}

    @classmethod
    def from_dict(cls, d, source=None, path: str = "plan") -> "CapturePlan":
        """A plan read from a spot.json; one :class:`SessionError` naming the field if it is malformed."""
        fl = Fields(Ctx(source, SessionError), d, path, ("turn_deg", "scanline_step_deg", "frame_step_deg",
                                                          "n_scanlines", "n_frames"))
        plan = cls(turn_deg=fl.number("turn_deg", gt=0, le=360, unit="deg"),
                   scanline_step_deg=fl.number("scanline_step_deg", gt=0, le=360, unit="deg"),
                   frame_step_deg=fl.number("frame_step_deg", gt=0, le=360, unit="deg"))
        if not 1 <= plan.n_scanlines <= 100_000:
            raise SessionError(f"{plan.n_scanlines} scanlines per spot is not a plan", source, field=path)
        return plan


class SpotRecorder:
    """Writes one spot's data; reopening an interrupted spot resumes it."""

    def __init__(self, folder: Path, name: str, plan: CapturePlan, meta: dict):
        self.folder = folder
        self.name = name
        self.plan = plan
        self.meta = meta
        self.journal_path = folder / "scanlines.journal"
        self.frames_dir = folder / "frames"
        self._journal = None
        self._since_sync = 0
        self._done: set[int] = set()
        self.damaged_records = 0       # whole journal records that failed their check on opening

    # -- opening / resuming ---------------------------------------------------
    @classmethod
    def open(cls, session: "ScanSession", name: str, plan: CapturePlan, meta: dict | None = None) -> "SpotRecorder":
        check_spot_name(name, session.path)
        folder = session.path / "spots" / name
        spot_json = folder / "spot.json"
        if spot_json.exists():
            info = read_spot_info(session.path, name)
            old_plan = CapturePlan.from_dict(info["plan"], spot_json)
            if old_plan.to_dict() != plan.to_dict():
                raise SessionError(f"spot {name!r} was started with another plan ({old_plan.to_dict()}); "
                                   "use a new session or the same plan", spot_json)
            meta = {**info.get("meta", {}), **(meta or {})}
            started = info.get("started_at") or _now()
        else:
            started = _now()
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "frames").mkdir(exist_ok=True)
        rec = cls(folder, name, plan, meta or {})
        rec._started = started
        if not (folder / "scanlines.npz").exists():
            rec._write_spot_json("in_progress")
        rec._recover()
        return rec

    def _recover(self) -> None:
        if self.journal_path.exists():
            lines, whole, self.damaged_records = read_journal(self.journal_path)
            size = self.journal_path.stat().st_size
            if whole != size:  # torn tail of a killed capture: drop it, keep every whole scanline
                with open(self.journal_path, "r+b") as fh:
                    fh.truncate(whole)
            # a damaged record stays in the journal (skipped when read): its scanline is missing
            # and captured again, appended after the others
            self._done = {l.scan_index for l in lines if 0 <= l.scan_index < self.plan.n_scanlines}
        elif (self.folder / "scanlines.npz").exists():
            self._done = set(range(self.plan.n_scanlines))

    # -- state ------------------------------------------------------------------
    @property
    def complete(self) -> bool:
        return (self.folder / "scanlines.npz").exists() and _read_json(self.folder / "spot.json").get(
            "status") == "complete"

    def completed_scanlines(self) -> set[int]:
        return set(self._done)

    def missing_scanlines(self) -> list[int]:
        return [i for i in range(self.plan.n_scanlines) if i not in self._done]

    def has_frame(self, index: int) -> bool:
        return (self.frames_dir / f"frame_{index:04d}.json").exists() and \
            (self.frames_dir / f"frame_{index:04d}.png").exists()

    def missing_frames(self) -> list[int]:
        return [i for i in range(self.plan.n_frames) if not self.has_frame(i)]

    # -- writing ----------------------------------------------------------------
    def append_scanline(self, line: Scanline) -> None:
        if line.scan_index in self._done:
            return
        if self._journal is None:
            self._journal = open(self.journal_path, "ab")
        self._journal.write(line.pack())
        self._journal.flush()          # in the OS now: survives the process being killed
        self._since_sync += 1
        if self._since_sync >= FSYNC_EVERY:
            os.fsync(self._journal.fileno())
            self._since_sync = 0
        self._done.add(line.scan_index)

    def write_frame(self, index: int, image: np.ndarray, meta: dict) -> None:
        import cv2
        png = self.frames_dir / f"frame_{index:04d}.png"
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise SessionError(f"frame {index}: expected an HxWx3 uint8 RGB image, got {img.shape} {img.dtype}")
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise SessionError(f"frame {index}: PNG encoding failed", png)
        with atomic_path(png) as tmp:
            tmp.write_bytes(buf.tobytes())
        write_json_atomic(png.with_suffix(".json"), {"index": index, "height": img.shape[0], "width": img.shape[1],
                                                     **meta})

    def close(self) -> None:
        if self._journal is not None:
            self._journal.flush()
            os.fsync(self._journal.fileno())
            self._journal.close()
            self._journal = None

    def finish(self, devices: dict | None = None) -> Path:
        """Compact the journal into scanlines.npz and mark the spot complete (only if nothing is missing)."""
        self.close()
        missing_l, missing_f = self.missing_scanlines(), self.missing_frames()
        if missing_l or missing_f:
            raise SessionError(f"spot {self.name!r} is incomplete: {len(missing_l)} scanlines and "
                               f"{len(missing_f)} frames missing", self.folder)
        lines, _, _ = read_journal(self.journal_path)
        by_index = {l.scan_index: l for l in lines}
        ordered = [by_index[i] for i in range(self.plan.n_scanlines)]
        npz = self.folder / "scanlines.npz"
        with atomic_path(npz) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh,
                         scan_index=np.array([l.scan_index for l in ordered], dtype=np.int32),
                         target_angle_deg=np.array([l.target_angle_deg for l in ordered]),
                         servo_position=np.array([l.servo_position for l in ordered], dtype=np.int32),
                         head_angle_deg=np.array([l.head_angle_deg for l in ordered]),
                         head_angle_after_deg=np.array([l.head_angle_after_deg for l in ordered]),
                         lrf_timestamp_ms=np.array([l.lrf_timestamp_ms for l in ordered], dtype=np.int64),
                         host_time_s=np.array([l.host_time_s for l in ordered]),
                         ranges_mm=np.stack([l.ranges_mm for l in ordered]).astype(np.int32),
                         intensity=np.stack([l.intensity for l in ordered]).astype(np.int32))
        if devices:
            self.meta["devices"] = devices
        self._write_spot_json("complete")
        self.journal_path.unlink(missing_ok=True)  # its content is in scanlines.npz now
        return npz

    def _write_spot_json(self, status: str) -> None:
        info = {"name": self.name, "status": status, "plan": self.plan.to_dict(), "meta": self.meta,
                "started_at": getattr(self, "_started", _now())}
        if status == "complete":
            info["completed_at"] = _now()
        write_json_atomic(self.folder / "spot.json", info)


def _read_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise SessionError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionError(f"cannot read JSON ({exc})", path) from None
    data = json_loads(text, path, SessionError)
    if not isinstance(data, dict):
        raise SessionError(f"expected a JSON object, got {json_type(data)}", path)
    return data


def check_spot_name(name, source=None, field: str | None = None) -> str:
    """A spot name is a folder name inside the session (and the preprocessed folder): 1-64 letters,
    digits, '_' or '-', so no name can point outside them."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        shown = name if isinstance(name, str) else json_type(name)
        raise SessionError(f"spot name {shown!r} must be 1-64 letters, digits, '_' or '-'", source, field=field)
    return name


def _session_info(data, sj: Path) -> dict:
    """session.json checked field by field (the documents of ``docs/scan_session.md``)."""
    ctx = Ctx(sj, SessionError)
    fl = Fields(ctx, data, "", ())
    if fl.data.get("format") != SESSION_FORMAT:
        raise SessionError(f"not a scan session (format {fl.data.get('format')!r})", sj)
    version = fl.data.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ctx.error("version", f"must be a positive integer, got {version!r}")
    if version > SESSION_VERSION:
        raise SessionError(f"session version {version} is newer than this program reads "
                           f"({SESSION_VERSION}); upgrade", sj)
    if "source" in fl.data:
        src = as_dict(ctx, fl.data["source"], "source")
        for key in ("kind", "description", "fingerprint"):
            if key in src and not isinstance(src[key], str):
                raise ctx.error(f"source.{key}", f"must be a string, got {json_type(src[key])}")
    calibration = fl.data.get("calibration", "calibration.json")
    problem = relpath_problem(calibration, "session folder")
    if problem:
        raise ctx.error("calibration", problem)
    spots = as_list(ctx, fl.get("spots"), "spots")
    for k, name in enumerate(spots):
        check_spot_name(name, sj, f"spots[{k}]")
    if len(set(spots)) != len(spots):
        raise ctx.error("spots", "names a spot twice")
    return fl.data


def read_spot_info(session_path, name: str) -> dict:
    """spots/<name>/spot.json checked: name, status, plan and meta."""
    check_spot_name(name, Path(session_path) / "session.json")
    sj = Path(session_path) / "spots" / name / "spot.json"
    info = _read_json(sj)
    ctx = Ctx(sj, SessionError)
    status = info.get("status", "in_progress")
    if status not in ("in_progress", "complete"):
        raise ctx.error("status", f"must be \"in_progress\" or \"complete\", got {status!r}")
    info["status"] = status
    if "plan" not in info:
        raise ctx.error("plan", "missing required field")
    CapturePlan.from_dict(info["plan"], sj)
    info["meta"] = as_dict(ctx, info.get("meta", {}), "meta")
    return info


def _inside(root: Path, relpath: str, source, field: str) -> Path:
    """``root / relpath`` after the spelling rule, also refusing a symbolic link that leaves ``root``."""
    problem = relpath_problem(relpath, "session folder")
    if problem:
        raise SessionError(problem, source, field=field)
    path = root / relpath
    try:
        outside = not path.resolve().is_relative_to(root.resolve())
    except OSError as exc:
        raise SessionError(f"cannot resolve {relpath!r} ({exc})", source, field=field) from None
    if outside:
        raise SessionError(f"{relpath!r} leads outside the session folder", source, field=field)
    return path


class ScanSession:
    """A session folder: create it, or open an existing one to add or resume spots."""

    def __init__(self, path: Path, info: dict):
        self.path = Path(path)
        self.info = info

    @classmethod
    def create_or_open(cls, path, source: dict, calibration=None) -> "ScanSession":
        """Open ``path`` if it holds a session of the same source; create it otherwise."""
        path = Path(path)
        sj = path / "session.json"
        if sj.exists():
            s = cls.open(path)
            theirs = s.info.get("source", {})
            if theirs.get("fingerprint") != source.get("fingerprint"):
                raise SessionError("this folder holds a session of another source "
                                   f"({theirs.get('description')}); choose a new --out", sj)
            return s
        if path.exists() and any(path.iterdir()):
            raise SessionError("folder exists and is not a scan session; choose an empty or new folder", path)
        path.mkdir(parents=True, exist_ok=True)
        info = {"format": SESSION_FORMAT, "version": SESSION_VERSION, "created_at": _now(), "source": source,
                "calibration": "calibration.json", "spots": []}
        if calibration is not None:
            from .calibration import save_calibration
            save_calibration(calibration, path / "calibration.json")
        write_json_atomic(sj, info)
        return cls(path, info)

    @classmethod
    def open(cls, path) -> "ScanSession":
        path = Path(path)
        sj = path / "session.json"
        return cls(path, _session_info(_read_json(sj), sj))

    @property
    def calibration_path(self) -> Path:
        """The calibration file named by session.json (inside the session folder)."""
        return _inside(self.path, self.info.get("calibration", "calibration.json"), self.path / "session.json",
                       "calibration")

    def add_spot(self, name: str, plan: CapturePlan, meta: dict | None = None) -> SpotRecorder:
        rec = SpotRecorder.open(self, name, plan, meta)
        if name not in self.info["spots"]:
            self.info["spots"].append(name)
            write_json_atomic(self.path / "session.json", self.info)
        return rec

    def calibration(self):
        from .calibration import load_calibration
        return load_calibration(self.calibration_path)

    def spot_status(self, name: str) -> str:
        check_spot_name(name, self.path / "session.json")
        sj = self.path / "spots" / name / "spot.json"
        if not sj.exists():
            return "missing"
        return read_spot_info(self.path, name)["status"]


def holds_captured_scanlines(path) -> bool:
    """Whether a (possibly interrupted) session folder holds at least one captured scanline."""
    spots = Path(path) / "spots"
    if not spots.is_dir():
        return False
    for folder in spots.iterdir():
        journal = folder / "scanlines.journal"
        if (folder / "scanlines.npz").exists() or (journal.exists() and journal.stat().st_size >= _RECORD):
            return True
    return False


@dataclass
class SpotScan:
    """A complete spot, loaded for preprocessing: the LRF grid on its native (scanline x step) layout."""

    name: str
    ranges_mm: np.ndarray          # (K, 1081) int32, codes < DMIN kept as sent
    intensity: np.ndarray          # (K, 1081) int32
    head_angle_deg: np.ndarray     # (K,) from the servo's present position
    servo_position: np.ndarray
    target_angle_deg: np.ndarray
    lrf_timestamp_ms: np.ndarray
    frames: list = field(default_factory=list)   # list of (png path, metadata dict)
    meta: dict = field(default_factory=dict)


#: scanlines.npz: array name -> (dtype kind, per-scanline shape)
_NPZ_ARRAYS = {"scan_index": ("i", ()), "target_angle_deg": ("f", ()), "servo_position": ("i", ()),
               "head_angle_deg": ("f", ()), "head_angle_after_deg": ("f", ()), "lrf_timestamp_ms": ("i", ()),
               "host_time_s": ("f", ()), "ranges_mm": ("i", (STEPS,)), "intensity": ("i", (STEPS,))}


def _frame_meta(path: Path) -> dict:
    """A frame's JSON sidecar checked: the head angle it was grabbed at, exposure and gains."""
    from ..json_fields import is_number, number, vector
    meta = _read_json(path)
    ctx = Ctx(path, SessionError)
    index = meta.get("index")
    if not isinstance(index, int) or isinstance(index, bool) or index < 0:
        raise ctx.error("index", f"must be a frame number (0 or more), got {index!r}")
    angle = "head_angle_deg" if meta.get("head_angle_deg") is not None else "target_angle_deg"
    if meta.get(angle) is None:
        raise ctx.error("head_angle_deg", "missing required field")
    number(ctx, meta[angle], angle)
    if meta.get("exposure") is not None:
        number(ctx, meta["exposure"], "exposure", gt=0)
    if meta.get("wb_gains") is not None:
        vector(ctx, meta["wb_gains"], "wb_gains", 3, "[R, G, B]")
    for key in ("timestamp_s", "head_stopped_s"):
        if key in meta and meta[key] is not None and not is_number(meta[key]):
            raise ctx.error(key, f"must be a number, got {json_type(meta[key])}")
    return meta


def load_spot(session_path, name: str) -> SpotScan:
    """A complete spot, every file checked: one :class:`SessionError` naming the file and field."""
    session_path = Path(session_path)
    folder = session_path / "spots" / name
    sj = folder / "spot.json"
    info = read_spot_info(session_path, name)
    if info.get("status") != "complete":
        raise SessionError(f"spot {name!r} is not complete (status {info.get('status')!r}); resume the scan first", sj)
    plan = CapturePlan.from_dict(info["plan"], sj)
    npz = folder / "scanlines.npz"
    try:
        with np.load(npz, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:
        raise SessionError(f"cannot read scanlines ({exc.__class__.__name__}: {exc})", npz) from None
    k = plan.n_scanlines
    for key, (kind, shape) in _NPZ_ARRAYS.items():
        if key not in data:
            raise SessionError("array missing", npz, field=key)
        arr = data[key]
        if arr.shape != (k, *shape):
            raise SessionError(f"shape must be {(k, *shape)} (the plan's {k} scanlines), got {arr.shape}", npz,
                               field=key)
        if arr.dtype.kind not in ("iu" if kind == "i" else "fiu"):
            raise SessionError(f"must hold {'integers' if kind == 'i' else 'numbers'}, got {arr.dtype}", npz,
                               field=key)
        if kind == "f" and not np.isfinite(arr).all():
            raise SessionError("holds a value that is not finite", npz, field=key)
    frames = []
    for meta_path in sorted((folder / "frames").glob("frame_*.json")):
        png = meta_path.with_suffix(".png")
        if png.exists():
            frames.append((png, _frame_meta(meta_path)))
    return SpotScan(name=name, ranges_mm=data["ranges_mm"], intensity=data["intensity"],
                    head_angle_deg=data["head_angle_deg"], servo_position=data["servo_position"],
                    target_angle_deg=data["target_angle_deg"], lrf_timestamp_ms=data["lrf_timestamp_ms"],
                    frames=frames, meta=info.get("meta", {}))
