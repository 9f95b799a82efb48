"""Plain CSV records: ``time, NS, EW, UD``.

This is the project's own hand-editable exchange format (no external
reference).  UTF-8 (or ASCII) text:

* ``#`` starts a comment line; blank lines are ignored.
* An optional header row names the columns and their units, e.g.
  ``time_s,ns_gal,ew_gal,ud_gal`` or ``t,ns_m_s2,ew_m_s2,ud_m_s2`` or
  ``time (s), NS [g], EW [g], UD [g]``.  With a header the columns may come
  in any order.  Without one the order is time, NS, EW, UD.
* Acceleration units: ``gal`` (= cm/s^2, also written ``cm_s2``, ``cm/s^2``),
  ``m_s2`` (also ``m/s2``, ``m/s^2``), or ``g`` (9.80665 m/s^2).
  **The default, when a column has no unit (or there is no header), is gal.**
  Time units: ``s`` (default) or ``ms``.
* Separator: comma; a file without commas may use semicolons, tabs or spaces.
* Times must be strictly increasing and uniformly spaced (every step within
  1e-6 relative of the mean step); the mean step is the record's dt.  The
  first time is kept in ``header["time_offset_s"]``; the start time is unknown
  (None).
"""
from __future__ import annotations

import os
import re

import numpy as np

from ...errors import RecordError
from ..record import GAL, STANDARD_GRAVITY, QuakeRecord
from . import parse_number_block, read_text, short, split_lines

#: Relative tolerance on the time step.
DT_RTOL = 1e-6

_NAMES = {
    "time": "time", "t": "time", "times": "time", "sec": "time", "seconds": "time",
    "ns": "NS", "n": "NS", "north": "NS", "n-s": "NS",
    "ew": "EW", "e": "EW", "east": "EW", "e-w": "EW",
    "ud": "UD", "up": "UD", "u": "UD", "z": "UD", "v": "UD", "vertical": "UD", "u-d": "UD",
}
_ACC_UNITS = {
    "gal": GAL, "cm/s2": GAL, "cm/s^2": GAL, "cm/s/s": GAL, "cm_s2": GAL, "cms2": GAL,
    "m/s2": 1.0, "m/s^2": 1.0, "m/s/s": 1.0, "m_s2": 1.0, "ms2": 1.0, "mps2": 1.0,
    "g": STANDARD_GRAVITY,
}
_TIME_UNITS = {"s": 1.0, "sec": 1.0, "ms": 1e-3}
_COL_RE = re.compile(r"([a-z]+(?:-[a-z]+)?)(?:[\s_]*[\[(]?\s*([^\])]*?)\s*[\])]?)?\Z")


def _parse_column(label: str, path, line: int) -> tuple[str, float]:
    lab = label.strip().strip('"\'').strip().lower()
    # Long labels are junk; refusing them also bounds the regex's work.
    m = _COL_RE.match(lab) if len(lab) <= 40 else None
    if not m or m.group(1) not in _NAMES:
        raise RecordError(f"unknown column {short(label)}; expected time, NS, EW, UD", path, line)
    col = _NAMES[m.group(1)]
    unit = (m.group(2) or "").replace(" ", "")
    if col == "time":
        if unit and unit not in _TIME_UNITS:
            raise RecordError(f"unknown time unit {short(unit)} in column {short(label)} "
                              "(s or ms)", path, line)
        return col, _TIME_UNITS.get(unit, 1.0)
    if unit and unit not in _ACC_UNITS:
        raise RecordError(f"unknown acceleration unit {short(unit)} in column {short(label)} "
                          "(gal, m_s2 or g)", path, line)
    return col, _ACC_UNITS.get(unit, GAL)


def _is_number_row(fields: list[str]) -> bool:
    try:
        for f in fields:
            float(f)
    except ValueError:
        return False
    return True


def read_plain_csv(path: str | os.PathLike) -> QuakeRecord:
    """Read a ``time, NS, EW, UD`` CSV file (default unit gal) into m/s^2."""
    path = os.fspath(path)
    lines = split_lines(read_text(path, "utf-8", "CSV (UTF-8)"))
    body = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise RecordError("CSV file has no data rows", path)
    first_no, first = body[0]
    sep = "," if "," in first else ";" if ";" in first else "\t" if "\t" in first else None
    fields = first.strip().split(sep) if sep else first.split()
    if sep and len(fields) == 5 and not fields[-1].strip():
        fields.pop()                    # tolerate a trailing separator
    if len(fields) != 4:
        raise RecordError(f"expected 4 columns (time, NS, EW, UD), found {len(fields)}: {short(first)}",
                          path, first_no)
    if _is_number_row(fields):
        cols = [("time", 1.0), ("NS", GAL), ("EW", GAL), ("UD", GAL)]
        header_line = None
    else:
        cols = [_parse_column(f, path, first_no) for f in fields]
        names = [c for c, _ in cols]
        if sorted(names) != ["EW", "NS", "UD", "time"]:
            raise RecordError(f"header must name time, NS, EW and UD once each, got {short(first)}",
                              path, first_no)
        header_line = first.strip()
        body = body[1:]
    if not body:
        raise RecordError("CSV file has no data rows", path)

    # Parse row by row to keep each row's own line number in messages.
    rows = np.empty((len(body), 4))
    linenos = [no for no, _ in body]
    # group consecutive lines so parse_number_block can report exact lines
    start = 0
    while start < len(body):
        end = start
        while end + 1 < len(body) and body[end + 1][0] == body[end][0] + 1:
            end += 1
        chunk = [ln for _, ln in body[start:end + 1]]
        rows[start:end + 1] = parse_number_block(chunk, body[start][0], path, sep=sep, ncols=4)
        start = end + 1

    data = {}
    for j, (name, factor) in enumerate(cols):
        data[name] = rows[:, j] * factor
    t = data["time"]
    if t.size < 2:
        raise RecordError("CSV record needs at least two rows to know the time step", path)
    steps = np.diff(t)
    if not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0)))
        raise RecordError(f"times must increase: {t[k]:g} then {t[k + 1]:g}", path, linenos[k + 1])
    dt = (t[-1] - t[0]) / (t.size - 1)
    dev = np.abs(steps - dt)
    if np.max(dev) > DT_RTOL * dt:
        k = int(np.argmax(dev))
        raise RecordError(f"times are not uniformly spaced: step {steps[k]:.9g} s vs mean {dt:.9g} s "
                          f"(tolerance {DT_RTOL:g} relative)", path, linenos[k + 1])
    header = {
        "columns": header_line,
        "units_m_s2_per_unit": {name: f for name, f in cols if name != "time"},
        "time_offset_s": float(t[0]),
        "separator": sep or "whitespace",
    }
    return QuakeRecord(ns=data["NS"], ew=data["EW"], ud=data["UD"], dt=float(dt), start_time=None,
                       source_files=(path, path, path), format="csv", header=header)
