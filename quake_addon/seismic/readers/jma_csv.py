"""Japan Meteorological Agency (JMA) strong-motion CSV records.

Format reference: the CSV files of JMA's strong-motion waveform pages
("強震波形", https://www.data.jma.go.jp/eqev/data/kyoshin/jishin/) and the
worked example of the instrumental-intensity computation that ships one
(tests/data/quakes/jma_csv/AA06EA01.csv).

cp932 (Shift_JIS) text.  Seven header lines, often indented by a space::

    SITE CODE= EA0米子市博労町（旧）        ,35.2733,133.3483,  9,7.3,...
     LAT.=    0.0000
     LON.=    0.0000
     SAMPLING RATE= 100Hz
     UNIT  = gal(cm/s/s)
    INITIAL TIME = 2000 10 06 13 30 10
     NS,EW,UD

then one sample per line, three comma-separated values in gal, in the
column order the last header line names.

Quirks handled here:

* In older files SITE CODE holds the code, the station name glued to it, and
  further comma-separated fields starting with latitude and longitude, while
  the LAT./LON. lines say 0.0000.  The code is the leading ASCII
  alphanumeric run ("EA0"); the name is the rest, stripped.  Coordinates come
  from LAT./LON. when they are non-zero, else from SITE CODE; the other SITE
  CODE fields are kept in ``header["site_code_fields"]``.
* Newer files have ``SITE CODE= 61A`` alone and real LAT./LON. values.
* INITIAL TIME is Japan Standard Time (UTC+9).
* A file re-saved as UTF-8 is accepted too (it is unambiguous: cp932
  Japanese text is practically never valid UTF-8); anything that is neither
  is refused rather than read with mangled names.
"""
from __future__ import annotations

import datetime as _dt
import os
import re

from ...errors import RecordError
from ..record import GAL, QuakeRecord
from . import decode_text, parse_float, parse_number_block, read_bytes, short, split_lines
from .knet import JST

_RATE_RE = re.compile(r"([0-9]+(?:\.[0-9]*)?)\s*Hz\Z", re.I)
_CODE_RE = re.compile(r"[A-Za-z0-9]*")
_N_HEADER_MAX = 12

_KEYS = ("SITE CODE", "LAT.", "LON.", "SAMPLING RATE", "UNIT", "INITIAL TIME")


def _decode(data: bytes, path) -> tuple[str, str]:
    if b"\x00" in data and not data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise RecordError("contains binary data (NUL bytes); expected JMA CSV text", path)
    if data.startswith(b"\xef\xbb\xbf"):
        return decode_text(data[3:], path, "utf-8", "JMA CSV"), "utf-8"
    if not data.isascii():
        try:
            return data.decode("utf-8"), "utf-8"
        except UnicodeDecodeError:
            pass
    return decode_text(data, path, "cp932", "JMA CSV (cp932)"), "cp932"


def _norm_key(k: str) -> str:
    return " ".join(k.split()).upper()


def read_jma_csv(path: str | os.PathLike) -> QuakeRecord:
    """Read a JMA strong-motion CSV file (gal -> m/s^2)."""
    path = os.fspath(path)
    text, encoding = _decode(read_bytes(path), path)
    lines = split_lines(text)
    if not any(ln.strip() for ln in lines):
        raise RecordError("file holds only white space", path)

    hv: dict[str, str] = {}
    where: dict[str, int] = {}
    columns = None
    first_data = None
    for i, line in enumerate(lines[:_N_HEADER_MAX]):
        s = line.strip()
        if not s:
            continue
        if "=" in s:
            k, v = s.split("=", 1)
            k = _norm_key(k)
            if k not in _KEYS:
                raise RecordError(f"unknown JMA CSV header key {short(k)}", path, i + 1)
            if k in hv:
                raise RecordError(f"header key '{k}' appears twice", path, i + 1)
            hv[k] = v.strip()
            where[k] = i + 1
            continue
        names = [c.strip().upper() for c in s.split(",")]
        if sorted(names) == ["EW", "NS", "UD"]:
            columns = names
            first_data = i + 1
            break
        raise RecordError(f"not a JMA CSV header line: {short(s)} (expected 'KEY= value' or 'NS,EW,UD')",
                          path, i + 1)
    if columns is None:
        if not hv:
            raise RecordError("not a JMA CSV file: no 'SITE CODE=' header", path, 1)
        raise RecordError("JMA CSV header has no 'NS,EW,UD' column line", path)
    for k in ("SITE CODE", "SAMPLING RATE", "UNIT", "INITIAL TIME"):
        if k not in hv:
            raise RecordError(f"missing JMA CSV header key '{k}'", path)

    # -- station ------------------------------------------------------------
    site_fields = [f.strip() for f in hv["SITE CODE"].split(",")]
    code = _CODE_RE.match(site_fields[0]).group()
    name = site_fields[0][len(code):].strip()
    if not code:
        raise RecordError(f"SITE CODE has no station code: {short(site_fields[0])}", path,
                          where["SITE CODE"])

    def coord(key, idx, lim):
        v = None
        if key in hv:
            v = parse_float(hv[key], path, where[key], f"'{key}'")
            if v == 0.0:
                v = None            # 0.0000 means "see SITE CODE" in older files
        if v is None and len(site_fields) > idx and site_fields[idx]:
            v = parse_float(site_fields[idx], path, where["SITE CODE"], f"SITE CODE field {idx + 1}")
        if v is not None and abs(v) > lim:
            raise RecordError(f"station {key[:3].lower()} {v:g} is out of range", path,
                              where.get(key, where["SITE CODE"]))
        return v

    lat = coord("LAT.", 1, 90)
    lon = coord("LON.", 2, 360)

    # -- sampling, unit, time -----------------------------------------------
    m = _RATE_RE.match(hv["SAMPLING RATE"])
    if not m or float(m.group(1)) <= 0:
        raise RecordError(f"SAMPLING RATE must look like '100Hz', got {short(hv['SAMPLING RATE'])}",
                          path, where["SAMPLING RATE"])
    rate = float(m.group(1))
    unit = hv["UNIT"]
    if not re.match(r"gal\b", unit.strip(), re.I):
        raise RecordError(f"UNIT is {short(unit)}; only gal (cm/s/s) is supported", path, where["UNIT"])
    parts = hv["INITIAL TIME"].split()
    try:
        if len(parts) != 6:
            raise ValueError
        y, mo, d, hh, mi = (int(p) for p in parts[:5])
        sec = float(parts[5])
        if not (0 <= sec < 61):
            raise ValueError
        start = _dt.datetime(y, mo, d, hh, mi, tzinfo=JST) + _dt.timedelta(seconds=sec)
    except (ValueError, OverflowError):
        raise RecordError(f"INITIAL TIME must be 'YYYY MM DD hh mm ss', got {short(hv['INITIAL TIME'])}",
                          path, where["INITIAL TIME"]) from None

    # -- samples ------------------------------------------------------------
    data = parse_number_block(lines[first_data:], first_data + 1, path, sep=",", ncols=3)
    if data.shape[0] == 0:
        raise RecordError("no samples after the header", path)
    comp = {c: data[:, j] * GAL for j, c in enumerate(columns)}

    header = {
        "site_code": hv["SITE CODE"],
        "site_code_fields": site_fields[1:],
        "lat_line": hv.get("LAT."),
        "lon_line": hv.get("LON."),
        "sampling_rate_hz": rate,
        "unit": unit,
        "initial_time": hv["INITIAL TIME"],
        "time_zone": "JST (UTC+9)",
        "columns": columns,
        "encoding": encoding,
    }
    return QuakeRecord(
        ns=comp["NS"], ew=comp["EW"], ud=comp["UD"], dt=1.0 / rate, start_time=start,
        station_code=code, station_name=name, latitude=lat, longitude=lon,
        source_files=(path, path, path), format="jma-csv", header=header)
