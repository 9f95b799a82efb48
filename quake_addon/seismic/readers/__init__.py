"""Earthquake record readers: one entry point, :func:`load_record`, for every format.

Supported formats (``fmt`` names):

``"knet"`` / ``"kiknet"``
    NIED K-NET and KiK-net ASCII, one file per component (``.NS .EW .UD``;
    KiK-net ``.NS1 .EW1 .UD1`` borehole, ``.NS2 .EW2 .UD2`` surface).
    See :mod:`.knet`.
``"jma-csv"``
    Japan Meteorological Agency strong-motion CSV (cp932 text, three
    components in gal).  See :mod:`.jma_csv`.
``"peer-at2"``
    PEER NGA ``.AT2`` files (one component per file, units g).
    See :mod:`.peer_at2`.
``"csv"``
    A plain CSV of ``time, NS, EW, UD`` written by hand or by another tool.
    See :mod:`.plain_csv`.

Every reader returns a :class:`~quake_addon.seismic.record.QuakeRecord` in
m/s^2 and reports every problem with the input as one
:class:`~quake_addon.errors.RecordError` that names the file (and the line
where one applies).  No other exception type escapes :func:`load_record` for
bad input: the fuzz tests (``tests/test_readers_fuzz.py``) hold it to that.

This module also holds the small text helpers the format modules share
(reading a file safely, decoding, parsing rows of numbers with line numbers).
They are defined *before* the format modules are imported at the bottom, so
``from . import read_text`` inside those modules works whichever module is
imported first.
"""
from __future__ import annotations

import math
import os
import stat
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ...errors import RecordError
from ..record import QuakeRecord

__all__ = [
    "load_record", "sniff_format", "FORMATS",
    "read_knet", "read_knet_component", "KnetComponent",
    "read_jma_csv", "read_peer_at2", "read_plain_csv",
]

#: Names accepted by ``load_record(fmt=...)``.
FORMATS = ("knet", "kiknet", "jma-csv", "peer-at2", "csv")

_FMT_ALIASES = {
    "knet": "knet", "k-net": "knet", "kiknet": "kiknet", "kik-net": "kiknet",
    "jma-csv": "jma-csv", "jma": "jma-csv", "jma_csv": "jma-csv",
    "peer-at2": "peer-at2", "peer": "peer-at2", "at2": "peer-at2", "peer_at2": "peer-at2",
    "csv": "csv", "plain-csv": "csv",
}

#: Refuse files larger than this: the biggest real strong-motion file is a few
#: MB; a multi-GB "record" is a wrong path, and reading it would look like a hang.
MAX_FILE_BYTES = 256 * 1024 * 1024


# ---------------------------------------------------------------------------
# shared helpers (used by the format modules)
# ---------------------------------------------------------------------------

def read_bytes(path: str | os.PathLike) -> bytes:
    """Contents of a regular, non-empty file, or a RecordError saying why not."""
    p = os.fspath(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise RecordError("no such file", p) from None
    except OSError as e:
        raise RecordError(f"cannot access file: {e.strerror or e}", p) from None
    if stat.S_ISDIR(st.st_mode):
        raise RecordError("is a directory, not a record file", p)
    if not stat.S_ISREG(st.st_mode):
        # FIFOs, devices and sockets would block or never end on read.
        raise RecordError("is not a regular file", p)
    if st.st_size == 0:
        raise RecordError("file is empty", p)
    if st.st_size > MAX_FILE_BYTES:
        raise RecordError(f"file is too large for a record ({st.st_size} bytes)", p)
    try:
        with open(p, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise RecordError(f"cannot read file: {e.strerror or e}", p) from None
    if not data:
        raise RecordError("file is empty", p)
    return data


def decode_text(data: bytes, path, encoding: str = "utf-8", what: str = "text") -> str:
    """Decode strictly; NUL bytes or undecodable bytes are a RecordError.

    A UTF-8 byte-order mark is dropped.  ``what`` names the expected content
    in the message (e.g. "K-NET ASCII").
    """
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise RecordError(f"is UTF-16 text; expected {what} text (re-save it as {encoding})", path)
    if b"\x00" in data:
        raise RecordError(f"contains binary data (NUL bytes); expected {what} text", path)
    if data.startswith(b"\xef\xbb\xbf") and encoding.replace("-", "").lower() in ("utf8", "ascii"):
        data = data[3:]
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise RecordError(
            f"is not valid {encoding} text (byte 0x{data[e.start]:02x} at offset {e.start}); "
            f"expected {what} text", path, line) from None


def read_text(path, encoding: str = "utf-8", what: str = "text") -> str:
    """:func:`read_bytes` then :func:`decode_text`."""
    return decode_text(read_bytes(path), path, encoding, what)


def split_lines(text: str) -> list[str]:
    """Lines without their ``\\n``/``\\r\\n`` ends.

    Unlike ``str.splitlines`` this breaks on ``\\n`` only, so line numbers agree
    with editors and ``grep -n`` even when a file holds stray form feeds.
    """
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [ln[:-1] if ln.endswith("\r") else ln for ln in lines]


def short(s: str, n: int = 40) -> str:
    """repr of a (possibly long) offending token for a message."""
    return repr(s if len(s) <= n else s[:n] + "...")


def parse_float(token: str, path, line: int | None, what: str) -> float:
    """A finite decimal number, else a RecordError naming ``what``."""
    t = token.strip()
    # float() would also take "nan", "inf", "1_0" and non-ASCII digits.
    if not t or not t.isascii() or "_" in t:
        raise RecordError(f"{what} is not a number: {short(token)}", path, line)
    try:
        v = float(t)
    except ValueError:
        raise RecordError(f"{what} is not a number: {short(token)}", path, line) from None
    if not math.isfinite(v):
        raise RecordError(f"{what} is not a finite number: {short(token)}", path, line)
    return v


def _bad_token(tok: str, integer: bool) -> bool:
    if not tok or not tok.isascii() or "_" in tok:
        return True
    try:
        v = int(tok) if integer else float(tok)
    except ValueError:
        return True
    return not integer and not math.isfinite(v)


def _fast_number_block(lines, integer, sep, ncols):
    """Vectorised parse of a clean block, or None to let the slow path find the fault."""
    text = "\n".join(lines)
    # numpy's str->number conversion is Python's: it would take "1_0",
    # non-ASCII digits and (for floats) nan/inf, so screen those first.
    if not text.isascii() or "_" in text:
        return None
    dtype = np.int64 if integer else np.float64
    try:
        if ncols is None:
            toks = text.split(sep) if sep else text.split()
            arr = np.array(toks, dtype=dtype)
        else:
            rows = [ln.split(sep) if sep else ln.split() for ln in lines if ln.strip()]
            if sep:
                rows = [r[:-1] if len(r) == ncols + 1 and not r[-1].strip() else r for r in rows]
            if any(len(r) != ncols for r in rows):
                return None
            arr = np.array([t for r in rows for t in r], dtype=dtype).reshape(-1, ncols)
    except (ValueError, OverflowError):
        return None
    if integer:
        if arr.size and np.max(np.abs(arr)) > 2 ** 31:
            return None
        return arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        return None
    return arr


def parse_number_block(lines: Sequence[str], first_line: int, path, *, integer: bool = False,
                       sep: str | None = None, ncols: int | None = None,
                       what: str = "sample") -> np.ndarray:
    """Parse rows of numbers into float64 (flat, or ``(n, ncols)`` when ncols is given).

    ``lines[i]`` is line ``first_line + i`` of the file; blank lines are skipped.
    ``sep=None`` splits on white space.  With ``integer`` every token must be
    a base-10 integer (K-NET counts).  Any bad token is a RecordError with its
    line number; ``nan``/``inf`` are refused (a reader must never pass them on).
    A trailing empty field (``1,2,3,``) is tolerated when ``sep`` is given.
    """
    fast = _fast_number_block(lines, integer, sep, ncols)
    if fast is not None:
        return fast
    # Slow path: only reached when something is wrong (or unusual); it walks
    # the lines to name the first bad one.
    conv = int if integer else float
    values: list = []
    for i, raw in enumerate(lines):
        s = raw.strip()
        if not s:
            continue
        toks = s.split(sep) if sep else s.split()
        if sep and ncols is not None and len(toks) == ncols + 1 and not toks[-1].strip():
            toks.pop()
        lineno = first_line + i
        if ncols is not None and len(toks) != ncols:
            raise RecordError(f"expected {ncols} values, found {len(toks)}: {short(s)}", path, lineno)
        if not s.isascii() or "_" in s:
            bad = next((t for t in toks if _bad_token(t.strip(), integer)), s)
            raise RecordError(f"non-numeric {what} {short(bad)}", path, lineno)
        try:
            row = [conv(t) for t in toks]
        except ValueError:
            bad = next((t for t in toks if _bad_token(t.strip(), integer)), s)
            raise RecordError(f"non-numeric {what} {short(bad)}", path, lineno) from None
        if integer:
            if any(abs(v) > 2 ** 31 for v in row):
                raise RecordError(f"{what} count out of range (|count| > 2^31): {short(s)}",
                                  path, lineno)
        elif not all(math.isfinite(v) for v in row):
            raise RecordError(f"non-finite {what} in {short(s)}", path, lineno)
        if ncols is None:
            values.extend(row)
        else:
            values.append(row)
    arr = np.array(values, dtype=np.float64)
    if ncols is not None:
        arr = arr.reshape(-1, ncols)
    return arr


def as_paths(paths) -> list[str]:
    """Accept one path or an iterable of paths; return a list of str."""
    if isinstance(paths, (str, bytes, os.PathLike)):
        paths = [paths]
    try:
        out = [os.fsdecode(p) if isinstance(p, bytes) else os.fspath(p) for p in paths]
    except TypeError:
        raise RecordError(f"paths must be file names, got {paths!r}") from None
    if not out:
        raise RecordError("no record file given")
    for p in out:
        if not p:
            raise RecordError("empty file name given")
        if "\x00" in p:
            raise RecordError("file name contains a NUL character", repr(p))
    return out


# ---------------------------------------------------------------------------
# format modules (after the helpers: they import them from here)
# ---------------------------------------------------------------------------

from . import knet as _knet  # noqa: E402
from . import peer_at2 as _peer  # noqa: E402
from .knet import KnetComponent, read_knet, read_knet_component  # noqa: E402,F401
from .jma_csv import read_jma_csv  # noqa: E402,F401
from .peer_at2 import read_peer_at2  # noqa: E402,F401
from .plain_csv import read_plain_csv  # noqa: E402,F401


def _head(path: str, n: int = 4096) -> str:
    """First bytes of a file as text, leniently decoded (sniffing only)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(n)
    except OSError:
        return ""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return data.decode("utf-16", errors="replace")
    return data.decode("cp932", errors="replace")


def _sniff_one(path: str) -> str:
    p = Path(path)
    # os.path (not Path) tests: they answer False instead of raising for
    # over-long or otherwise unusable names.
    if os.path.isdir(path):
        raise RecordError("is a directory, not a record file", path)
    if not os.path.exists(path):
        if _knet.stem_candidates(path):
            return "knet"
        raise RecordError("no such file (nor K-NET/KiK-net component files with this stem)", path)
    ext = p.suffix.upper().lstrip(".")
    if ext in _knet.EXTENSIONS:
        return "knet"
    if ext == "AT2":
        return "peer-at2"
    head = _head(path)
    first = head.lstrip().split("\n", 1)[0] if head.strip() else ""
    if head.startswith("Origin Time"):
        return "knet"
    if "SITE CODE" in first.upper():
        return "jma-csv"
    if _peer.looks_like_at2(head):
        return "peer-at2"
    if ext in ("CSV", "TXT", "DAT", "TSV"):
        if not head.strip():
            read_bytes(path)            # reports "empty" / other access problems
        return "csv"
    read_bytes(path)                    # an empty or unreadable file says so
    raise RecordError(
        "unknown record format (not K-NET/KiK-net, JMA CSV, PEER AT2 or plain CSV); "
        "pass fmt= to force one", path)


def sniff_format(paths) -> str:
    """The format name of ``paths`` from file extensions and content."""
    paths = as_paths(paths)
    found = {p: _sniff_one(p) for p in paths}
    kinds = set(found.values())
    if len(kinds) > 1:
        raise RecordError("files are of different formats: "
                          + ", ".join(f"{Path(p).name} ({k})" for p, k in found.items()), paths[0])
    return kinds.pop()


def load_record(paths: str | os.PathLike | Iterable[str | os.PathLike], *,
                fmt: str | None = None, axes: list[str] | None = None,
                kiknet_sensor: str = "surface") -> QuakeRecord:
    """Read an earthquake record in any supported format.

    Args:
        paths: the file(s) the user gave: three K-NET/KiK-net component files
            (any order), one of them, or their common stem; one JMA CSV or
            plain CSV file; one to three PEER AT2 files.
        fmt: force a format (one of :data:`FORMATS`); by default it is sniffed
            from the extensions and the first bytes of the files.
        axes: PEER AT2 only: the component of each path, parallel to
            ``paths`` ("NS", "EW", "UD" or an azimuth in degrees).
        kiknet_sensor: with a KiK-net stem that has both sensor sets, which one
            to read: "surface" (``*2``) or "borehole" (``*1``).

    Returns:
        A :class:`QuakeRecord` in m/s^2.

    Raises:
        RecordError: for every problem with the arguments or the files.
    """
    paths = as_paths(paths)
    if kiknet_sensor not in ("surface", "borehole"):
        raise RecordError(f"kiknet_sensor must be 'surface' or 'borehole', got {kiknet_sensor!r}")
    if fmt is None:
        kind = sniff_format(paths)
    else:
        if not isinstance(fmt, str) or fmt.strip().lower() not in _FMT_ALIASES:
            raise RecordError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
        kind = _FMT_ALIASES[fmt.strip().lower()]
    if axes is not None and kind != "peer-at2":
        raise RecordError(f"axes= applies to PEER AT2 files only, not to {kind}", paths[0])
    if kind in ("knet", "kiknet"):
        return read_knet(paths, kiknet_sensor=kiknet_sensor)
    if kind == "peer-at2":
        return read_peer_at2(paths, axes=axes)
    if len(paths) != 1:
        raise RecordError(f"a {kind} record is one file, got {len(paths)} files", paths[0])
    if kind == "jma-csv":
        return read_jma_csv(paths[0])
    return read_plain_csv(paths[0])
