"""PEER NGA strong-motion ``.AT2`` acceleration files.

Format reference: PEER Ground Motion Database, "NGA-West2 flatfile and time
series format" (https://ngawest2.berkeley.edu/), and the older PEER
Strong Motion Database format.  One component per file, ASCII::

    PEER NGA STRONG MOTION DATABASE RECORD
    Northridge-01, 1/17/1994, Rinaldi Receiving Sta, 228
    ACCELERATION TIME SERIES IN UNITS OF G
    NPTS=   1991, DT=   .0100 SEC,   ...
    -.2556093E-02  -.2534838E-02 ...        (values in g, any number per line)

Line 2 is "event, date, station, component"; the component is an azimuth in
degrees clockwise from north (``228``) or a vertical code (``UP``, ``DWN``,
``V``).  The older format writes line 4 as ``3930   0.01000   NPTS, DT``;
both forms are accepted.  Values are multiplied by g = 9.80665 m/s^2.

Which axis a file is:

1. ``axes`` given by the caller (parallel to ``paths``): "NS", "EW", "UD", or
   an azimuth in degrees.
2. Otherwise the component field of header line 2 (it travels with the data,
   so a renamed file cannot fool it), and when that is not an azimuth or a
   vertical code, the file name: a stem ending in UP/UD/V/DWN/VER is
   vertical, a trailing number is the azimuth (``ELC180``, ``GIL067``,
   ``Rinaldi228``).

Horizontal components at azimuth ``a`` are rotated onto north/east:
``NS += h cos a``, ``EW += h sin a``.  Two horizontals must be about 90 deg
apart.  Fewer than three files are allowed (PEER often publishes a single
horizontal): the unrecorded components are zero and are listed in
``header["missing_components"]``: "UD", "NS"/"EW" when a single horizontal
lies along an axis, else "H<azimuth>" for the unrecorded horizontal
direction.  A record with no component at all is an error.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from ...errors import RecordError
from ..record import STANDARD_GRAVITY, QuakeRecord
from . import as_paths, parse_float, parse_number_block, read_text, short, split_lines

#: Two horizontals may deviate this much from perpendicular (degrees).
PERPENDICULAR_TOLERANCE_DEG = 5.0

_NGA_RE = re.compile(r"\s*NPTS\s*=\s*([0-9]+)\s*,?\s*DT\s*=\s*([0-9.EeDd+-]+)\s*(?:SEC|S)?\b", re.I)
_OLD_RE = re.compile(r"\s*([0-9]+)\s+([0-9.EeDd+-]+)(?:\s|,|\Z)")
_VERTICAL = ("UP", "UD", "V", "DWN", "DN", "VER", "VERT", "Z")
_NAME_VERT_RE = re.compile(r"(?:UP|UD|DWN|VER|V)\Z", re.I)
_NAME_AZ_RE = re.compile(r"(?<![0-9])([0-9]{1,3})\Z")
_AXIS_NAMES = {"NS": "NS", "N": "NS", "EW": "EW", "E": "EW", "UD": "UD", "UP": "UD", "Z": "UD",
               "V": "UD", "VER": "UD", "DWN": "UD"}


def looks_like_at2(head: str) -> bool:
    """Whether the first bytes of a file look like a PEER AT2 header (for sniffing)."""
    lines = head.split("\n")[:4]
    if len(lines) < 4:
        return False
    return ("PEER" in lines[0].upper() or "UNITS OF G" in lines[2].upper()) and bool(
        _NGA_RE.match(lines[3]) or _OLD_RE.match(lines[3]))


def _azimuth_of(token: str) -> float | None:
    t = token.strip()
    if re.fullmatch(r"[+-]?[0-9]+(?:\.[0-9]*)?", t):
        a = float(t)
        if -360 <= a <= 360:
            return a % 360.0
    return None


class _Comp:
    """One AT2 file as read."""

    def __init__(self, path: str):
        self.path = path
        text = read_text(path, "utf-8", "PEER AT2 (ASCII)")
        lines = split_lines(text)
        if len(lines) < 4:
            raise RecordError(f"PEER AT2 header needs 4 lines, file has {len(lines)}", path)
        self.title, self.info, self.kind, l4 = (ln.strip() for ln in lines[:4])
        up = self.kind.upper()
        if "ACCEL" not in up:
            what = "velocity" if "VELOC" in up else "displacement" if "DISPL" in up else "not acceleration"
            raise RecordError(f"line 3 says {short(self.kind)} ({what}); an AT2 acceleration "
                              "file is expected", path, 3)
        m = re.search(r"UNITS\s+OF\s+(\S+)", up)
        if not m or m.group(1) != "G":
            raise RecordError(f"line 3 {short(self.kind)} does not give units of G", path, 3)
        m = _NGA_RE.match(l4) or _OLD_RE.match(l4)
        if not m:
            raise RecordError(f"line 4 must be 'NPTS= n, DT= x SEC' (or 'n dt'), got {short(l4)}", path, 4)
        self.npts = int(m.group(1))
        self.dt = parse_float(m.group(2).replace("D", "E").replace("d", "e"), path, 4, "DT")
        if self.dt <= 0:
            raise RecordError(f"DT must be positive, got {self.dt:g}", path, 4)
        self.filter_info = l4
        values = parse_number_block(lines[4:], 5, path)
        if values.size != self.npts:
            raise RecordError(f"header says NPTS= {self.npts} but the file holds {values.size} values",
                              path, 4)
        if values.size == 0:
            raise RecordError("no samples after the header", path)
        self.g = values
        fields = [f.strip() for f in self.info.split(",")]
        self.header_component = fields[-1] if len(fields) >= 2 else ""
        # "event, date, station, comp": the station is what must agree between files.
        self.station = ", ".join(fields[2:-1]) if len(fields) >= 4 else ""
        self.event = ", ".join(fields[:2]) if len(fields) >= 4 else ""
        self.site_key = ", ".join(fields[:-1]) if len(fields) >= 2 else self.info

    def axis_from_metadata(self) -> tuple[str, float | None]:
        """("UD", None) or ("H", azimuth), from header line 2, else the file name."""
        hc = self.header_component.upper()
        if hc in _VERTICAL:
            return "UD", None
        if hc in ("N", "NS", "NORTH"):
            return "H", 0.0
        if hc in ("E", "EW", "EAST"):
            return "H", 90.0
        a = _azimuth_of(hc)
        if a is not None:
            return "H", a
        stem = Path(self.path).name
        if stem.upper().endswith(".AT2"):
            stem = stem[:-4]
        m = _NAME_AZ_RE.search(stem)
        if m and int(m.group(1)) <= 360:
            return "H", float(m.group(1)) % 360.0
        if _NAME_VERT_RE.search(stem):
            return "UD", None
        raise RecordError(
            f"cannot tell the direction of this component: header line 2 ends with "
            f"{short(self.header_component)} and the file name has no azimuth or UP/V/DWN "
            "suffix; pass axes=", self.path, 2)


def _cos_sin(a: float) -> tuple[float, float]:
    # Exact values on the axes: a 180 deg file must give EW = 0, not 1e-16 * h.
    q = a / 90.0
    if q == int(q):
        return [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(q) % 4]
    r = math.radians(a)
    return math.cos(r), math.sin(r)


def _axis_from_user(value, path) -> tuple[str, float | None]:
    s = str(value).strip().upper()
    if s in _AXIS_NAMES:
        ax = _AXIS_NAMES[s]
        return ("UD", None) if ax == "UD" else ("H", 0.0 if ax == "NS" else 90.0)
    a = _azimuth_of(s)
    if a is None:
        raise RecordError(f"axis {value!r} is not NS, EW, UD or an azimuth in degrees", path)
    return "H", a


def read_peer_at2(paths, *, axes=None) -> QuakeRecord:
    """Read one to three PEER AT2 files of one station (g -> m/s^2, rotated to NS/EW)."""
    paths = as_paths(paths)
    if len(paths) > 3:
        raise RecordError(f"a PEER record is at most three component files, got {len(paths)}", paths[0])
    if axes is not None:
        if isinstance(axes, str):
            axes = [axes]
        axes = list(axes)
        if len(axes) != len(paths):
            raise RecordError(f"axes has {len(axes)} entries for {len(paths)} files", paths[0])
    seen = set()
    for p in paths:
        key = os.path.realpath(p)
        if key in seen:
            raise RecordError("the same file is given twice", p)
        seen.add(key)
    comps = [_Comp(p) for p in paths]
    first = comps[0]
    for c in comps[1:]:
        if c.site_key != first.site_key:
            raise RecordError(f"mixed stations/events: {Path(first.path).name} is {short(first.site_key, 60)}, "
                              f"{Path(c.path).name} is {short(c.site_key, 60)}", c.path, 2)
        if abs(c.dt - first.dt) > 1e-9 * first.dt:
            raise RecordError(f"sampling intervals differ: {Path(first.path).name} DT= {first.dt:g}, "
                              f"{Path(c.path).name} DT= {c.dt:g}", c.path, 4)
        if c.npts != first.npts:
            raise RecordError(f"components have different lengths: {Path(first.path).name} NPTS= "
                              f"{first.npts}, {Path(c.path).name} NPTS= {c.npts}", c.path, 4)

    roles = [(_axis_from_user(axes[i], c.path) if axes is not None else c.axis_from_metadata())
             for i, c in enumerate(comps)]
    verticals = [c for c, r in zip(comps, roles) if r[0] == "UD"]
    horizontals = [(c, r[1]) for c, r in zip(comps, roles) if r[0] == "H"]
    if len(verticals) > 1:
        raise RecordError(f"duplicate vertical component: {Path(verticals[0].path).name} and "
                          f"{Path(verticals[1].path).name}", verticals[1].path)
    if len(horizontals) > 2:
        raise RecordError("more than two horizontal components: "
                          + ", ".join(Path(c.path).name for c, _ in horizontals), horizontals[2][0].path)
    if len(horizontals) == 2:
        (c1, a1), (c2, a2) = horizontals
        sep = (a2 - a1) % 180.0
        if abs(sep - 90.0) > PERPENDICULAR_TOLERANCE_DEG:
            word = "duplicate horizontal component" if sep in (0.0,) else "horizontal components not perpendicular"
            raise RecordError(f"{word}: {Path(c1.path).name} at {a1:g} deg and {Path(c2.path).name} at "
                              f"{a2:g} deg are not about 90 deg apart", c2.path)

    n = first.npts
    ns = np.zeros(n)
    ew = np.zeros(n)
    ud = np.zeros(n)
    info = []
    files = {"NS": None, "EW": None, "UD": None}
    for c, a in horizontals:
        co, si = _cos_sin(a)
        acc = c.g * STANDARD_GRAVITY
        ns += co * acc
        ew += si * acc
        info.append({"file": Path(c.path).name, "role": "horizontal", "azimuth_deg": a,
                     "npts": c.npts, "dt": c.dt, "header_component": c.header_component,
                     "line4": c.filter_info})
    for c in verticals:
        ud = c.g * STANDARD_GRAVITY
        files["UD"] = c.path
        info.append({"file": Path(c.path).name, "role": "vertical", "azimuth_deg": None,
                     "npts": c.npts, "dt": c.dt, "header_component": c.header_component,
                     "line4": c.filter_info})

    missing = []
    if len(horizontals) == 1:
        c, a = horizontals[0]
        co, si = _cos_sin(a)
        if si == 0.0:
            missing.append("EW")
        elif co == 0.0:
            missing.append("NS")
        else:
            missing.append(f"H{(a + 90.0) % 360.0:03.0f}")
    elif not horizontals:
        missing += ["NS", "EW"]
    if not verticals:
        missing.append("UD")

    # source_files in NS, EW, UD order: the horizontal nearest each axis.
    for axis, (cx, sx) in (("NS", (1.0, 0.0)), ("EW", (0.0, 1.0))):
        best = None
        for c, a in horizontals:
            co, si = _cos_sin(a)
            w = abs(co * cx + si * sx)
            if w > 1e-12 and (best is None or w > best[0]):
                best = (w, c.path)
        files[axis] = best[1] if best else None
    if len(horizontals) == 2 and files["NS"] == files["EW"]:   # both at 45 deg
        files["NS"], files["EW"] = horizontals[0][0].path, horizontals[1][0].path
    # An unrecorded component has "" here.
    source = tuple(files[k] or "" for k in ("NS", "EW", "UD"))

    header = {
        "title": first.title,
        "event": first.event,
        "station": first.station,
        "units": "g",
        "components": info,
        "missing_components": missing,
        "axes_from": "caller" if axes is not None else "metadata",
    }
    try:
        return QuakeRecord(ns=ns, ew=ew, ud=ud, dt=first.dt, start_time=None, station_code="",
                           station_name=first.station, latitude=None, longitude=None,
                           source_files=source, format="peer-at2", header=header)
    except RecordError as e:
        if e.path:
            raise
        # QuakeRecord names source_files[0], which is "" when NS was not recorded.
        raise RecordError(e.reason, first.path) from None
