"""NIED K-NET and KiK-net ASCII strong-motion records.

Format reference: NIED, "Format of K-NET/KiK-net ASCII data"
(https://www.kyoshin.bosai.go.jp/kyoshin/man/knetform_en.html), and obspy's
reader ``obspy.io.nied.knet`` which our tests compare against.

One file per component.  Seventeen header lines, each a key padded to 18
columns and its value::

    Origin Time       2018/01/24 19:51:00      (JST)
    Lat. / Long. / Depth. (km) / Mag.          (event)
    Station Code      AOM001
    Station Lat. / Station Long. / Station Height(m)
    Record Time       2018/01/24 19:51:43      (JST; first sample is 15 s earlier)
    Sampling Freq(Hz) 100Hz
    Duration Time(s)  102
    Dir.              N-S       (K-NET: N-S/E-W/U-D; KiK-net: 1..6)
    Scale Factor      3920(gal)/6182761
    Max. Acc. (gal)   4.954     (peak of the *demeaned* samples)
    Last Correction   2018/01/24 19:51:43
    Memo.

followed by integer counts, eight per line.  Acceleration in gal is
``count * numerator / denominator``.  K-NET counts carry a constant offset,
so each component is demeaned (NIED's ``Max. Acc.`` is the demeaned peak;
obspy does not demean).

File extensions: K-NET ``.NS .EW .UD``; KiK-net ``.NS1 .EW1 .UD1`` for the
borehole sensor (Dir. 1, 2, 3) and ``.NS2 .EW2 .UD2`` for the surface one
(Dir. 4, 5, 6).  A file whose header Dir. disagrees with its extension is
refused: the mix-up would swap axes silently.

Times are Japan Standard Time; the record's start time is timezone-aware
(UTC+9) and equals obspy's ``starttime`` (Record Time - 15 s) as an instant.
"""
from __future__ import annotations

import datetime as _dt
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import RecordError
from ..record import GAL, QuakeRecord
from . import as_paths, parse_float, parse_number_block, read_text, short, split_lines

JST = _dt.timezone(_dt.timedelta(hours=9), "JST")

#: The data logger's pre-trigger delay: Record Time is 15 s after the first sample.
RECORD_TIME_DELAY_S = 15.0

#: Header keys in file order.
HEADER_KEYS = (
    "Origin Time", "Lat.", "Long.", "Depth. (km)", "Mag.",
    "Station Code", "Station Lat.", "Station Long.", "Station Height(m)",
    "Record Time", "Sampling Freq(Hz)", "Duration Time(s)", "Dir.",
    "Scale Factor", "Max. Acc. (gal)", "Last Correction", "Memo.",
)


def _key_regex(key: str) -> re.Pattern:
    # Spacing inside keys varies between NIED's documentation ("Max. Acc.(gal)")
    # and the files ("Max. Acc. (gal)"), so any run of spaces matches any other.
    parts = [re.escape(w) for w in key.replace("(", " (").split()]
    return re.compile(r"\s*".join(parts) + r"(?:\s+(.*))?\Z")


# Longest keys first so "Station Lat." is never taken for "Lat.".
_KEY_RES = [(k, _key_regex(k)) for k in sorted(HEADER_KEYS, key=len, reverse=True)]

#: extension -> (component, sensor); sensor None for K-NET.
EXTENSIONS = {
    "NS": ("NS", None), "EW": ("EW", None), "UD": ("UD", None),
    "NS1": ("NS", "borehole"), "EW1": ("EW", "borehole"), "UD1": ("UD", "borehole"),
    "NS2": ("NS", "surface"), "EW2": ("EW", "surface"), "UD2": ("UD", "surface"),
}

#: header Dir. -> (component, sensor)
DIRECTIONS = {
    "N-S": ("NS", None), "E-W": ("EW", None), "U-D": ("UD", None),
    "NS": ("NS", None), "EW": ("EW", None), "UD": ("UD", None),
    "1": ("NS", "borehole"), "2": ("EW", "borehole"), "3": ("UD", "borehole"),
    "4": ("NS", "surface"), "5": ("EW", "surface"), "6": ("UD", "surface"),
}

_SET_EXT = {None: ("NS", "EW", "UD"), "borehole": ("NS1", "EW1", "UD1"),
            "surface": ("NS2", "EW2", "UD2")}

_SCALE_RE = re.compile(r"([0-9]+(?:\.[0-9]*)?)\s*\(\s*gal\s*\)\s*/\s*([0-9]+(?:\.[0-9]*)?)\Z", re.I)
_RATE_RE = re.compile(r"([0-9]+(?:\.[0-9]*)?)\s*Hz\Z", re.I)


@dataclass
class KnetComponent:
    """One K-NET/KiK-net component file, as read (samples not demeaned).

    Attributes:
        path: the file.
        component: "NS", "EW" or "UD".
        sensor: None for K-NET, "surface" or "borehole" for KiK-net.
        samples_gal: counts times the scale factor (gal), offset still in.
        counts: the raw integer counts (as float64).
        header: the raw header values, key -> string (keys as in
            :data:`HEADER_KEYS`).
        station_code, station_lat, station_lon, station_height_m: station.
        sampling_rate: Hz.
        record_time: the header's Record Time (JST, aware).
        start_time: time of the first sample, record_time - 15 s.
        scale_numerator, scale_denominator: "num(gal)/den"; scale_factor the
            same as written, "num/den".
        max_acc_gal: the header's Max. Acc. (gal).
        event: origin time (ISO string), latitude, longitude, depth_km, magnitude.
        last_correction: ISO string (JST).
        duration_s: the header's Duration Time(s).
        memo: the Memo. text.
    """

    path: str
    component: str
    sensor: str | None
    samples_gal: np.ndarray
    counts: np.ndarray
    header: dict
    station_code: str
    station_lat: float
    station_lon: float
    station_height_m: float
    sampling_rate: float
    record_time: _dt.datetime
    start_time: _dt.datetime
    scale_numerator: float
    scale_denominator: float
    max_acc_gal: float
    event: dict = field(default_factory=dict)
    last_correction: str = ""
    duration_s: float = 0.0
    memo: str = ""
    scale_factor: str = ""

    @property
    def network(self) -> str:
        return "knet" if self.sensor is None else "kiknet"

    @property
    def mean_gal(self) -> float:
        return float(np.mean(self.samples_gal))

    @property
    def demeaned_gal(self) -> np.ndarray:
        return self.samples_gal - np.mean(self.samples_gal)


def _sensor_label(component: str, sensor: str | None) -> str:
    return component if sensor is None else f"{sensor} {component}"


def _parse_time(value: str, path, line: int, key: str) -> _dt.datetime:
    try:
        t = _dt.datetime.strptime(value.strip(), "%Y/%m/%d %H:%M:%S")
    except ValueError:
        raise RecordError(f"'{key}' is not a date 'YYYY/MM/DD hh:mm:ss': {short(value)}",
                          path, line) from None
    return t.replace(tzinfo=JST)


def _parse_header(lines: list[str], path) -> tuple[dict, dict, int]:
    """Header key -> value and key -> line number; index of the first data line."""
    values: dict[str, str] = {}
    where: dict[str, int] = {}
    for i, line in enumerate(lines):
        if i >= 40:
            break
        lineno = i + 1
        s = line.strip()
        for key, rx in _KEY_RES:
            m = rx.match(s)
            if m:
                break
        else:
            missing = [k for k in HEADER_KEYS if k not in values]
            hint = f" (missing header key '{missing[0]}'?)" if missing else ""
            raise RecordError(f"not a K-NET/KiK-net header line: {short(s)}{hint}", path, lineno)
        if key in values:
            raise RecordError(f"header key '{key}' appears twice", path, lineno)
        values[key] = (m.group(1) or "").strip()
        where[key] = lineno
        if key == "Memo.":
            missing = [k for k in HEADER_KEYS if k not in values]
            if missing:
                raise RecordError("missing header key(s): " + ", ".join(f"'{k}'" for k in missing),
                                  path, lineno)
            return values, where, i + 1
    raise RecordError("no 'Memo.' line ending the K-NET/KiK-net header", path)


def read_knet_component(path: str | os.PathLike) -> KnetComponent:
    """Read one K-NET/KiK-net component file (samples in gal, *not* demeaned)."""
    path = os.fspath(path)
    text = read_text(path, "utf-8", "K-NET/KiK-net ASCII")
    if not text.strip():
        raise RecordError("file holds only white space", path)
    lines = split_lines(text)
    if not lines[0].strip().startswith("Origin"):
        raise RecordError(f"not a K-NET/KiK-net file: first line is {short(lines[0].strip())}, "
                          "expected 'Origin Time ...'", path, 1)
    hv, where, first_data = _parse_header(lines, path)

    def num(key, lo=None, hi=None):
        v = parse_float(hv[key], path, where[key], f"'{key}'")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise RecordError(f"'{key}' = {v:g} is out of range [{lo:g}, {hi:g}]", path, where[key])
        return v

    origin = _parse_time(hv["Origin Time"], path, where["Origin Time"], "Origin Time")
    event = {
        "origin_time": origin.isoformat(),
        "latitude": num("Lat.", -90, 90),
        "longitude": num("Long.", -180, 360),
        "depth_km": num("Depth. (km)", -20, 1000),
        "magnitude": num("Mag.", -5, 12),
    }
    code = hv["Station Code"].split()[0] if hv["Station Code"].split() else ""
    if not code or not (code.isascii() and code.isalnum()):
        raise RecordError(f"'Station Code' is missing or not alphanumeric: {short(hv['Station Code'])}",
                          path, where["Station Code"])
    st_lat = num("Station Lat.", -90, 90)
    st_lon = num("Station Long.", -180, 360)
    st_h = num("Station Height(m)", -12000, 9000)
    record_time = _parse_time(hv["Record Time"], path, where["Record Time"], "Record Time")
    try:
        start_time = record_time - _dt.timedelta(seconds=RECORD_TIME_DELAY_S)
    except OverflowError:
        raise RecordError("'Record Time' is out of range", path, where["Record Time"]) from None

    m = _RATE_RE.match(hv["Sampling Freq(Hz)"])
    if not m or float(m.group(1)) <= 0:
        raise RecordError(f"'Sampling Freq(Hz)' must look like '100Hz', got {short(hv['Sampling Freq(Hz)'])}",
                          path, where["Sampling Freq(Hz)"])
    rate = float(m.group(1))
    duration = num("Duration Time(s)", 0, 1e7)

    d = hv["Dir."].strip()
    if d not in DIRECTIONS:
        raise RecordError(f"'Dir.' must be N-S, E-W, U-D (K-NET) or 1..6 (KiK-net), got {short(d)}",
                          path, where["Dir."])
    component, sensor = DIRECTIONS[d]
    ext = Path(path).suffix.upper().lstrip(".")
    if ext in EXTENSIONS and EXTENSIONS[ext] != (component, sensor):
        ec, es = EXTENSIONS[ext]
        raise RecordError(
            f"header 'Dir.' {d} means {_sensor_label(component, sensor)} "
            f"({'K-NET' if sensor is None else 'KiK-net'}), but the file extension .{ext} "
            f"means {_sensor_label(ec, es)}", path, where["Dir."])

    sf = hv["Scale Factor"]
    m = _SCALE_RE.match(sf)
    if not m:
        raise RecordError(f"malformed 'Scale Factor' {short(sf)}; expected like '3920(gal)/6182761'",
                          path, where["Scale Factor"])
    numer, denom = float(m.group(1)), float(m.group(2))
    scale_text = f"{m.group(1)}/{m.group(2)}"   # as written, for provenance
    if denom == 0:
        raise RecordError(f"'Scale Factor' {short(sf)} has a zero denominator", path, where["Scale Factor"])
    if numer == 0:
        # would turn every sample into a silent zero
        raise RecordError(f"'Scale Factor' {short(sf)} has a zero numerator", path, where["Scale Factor"])
    max_acc = num("Max. Acc. (gal)", 0, 1e6)
    last_corr = _parse_time(hv["Last Correction"], path, where["Last Correction"], "Last Correction")

    counts = parse_number_block(lines[first_data:], first_data + 1, path, integer=True)
    if counts.size == 0:
        raise RecordError("no samples after the header", path)
    # Duration Time(s) is whole seconds: a count off by more than one second
    # of samples means a truncated or padded file.
    expected = duration * rate
    if duration > 0 and abs(counts.size - expected) > rate:
        raise RecordError(
            f"{counts.size} samples, but 'Duration Time(s)' {duration:g} s at {rate:g} Hz "
            f"means about {expected:.0f} (truncated file?)", path)
    samples = counts * (numer / denom)
    return KnetComponent(
        path=path, component=component, sensor=sensor, samples_gal=samples, counts=counts,
        header=dict(hv), station_code=code, station_lat=st_lat, station_lon=st_lon,
        station_height_m=st_h, sampling_rate=rate, record_time=record_time,
        start_time=start_time, scale_numerator=numer, scale_denominator=denom,
        max_acc_gal=max_acc, event=event, last_correction=last_corr.isoformat(),
        duration_s=duration, memo=hv["Memo."], scale_factor=scale_text)


# ---------------------------------------------------------------------------
# finding the three files
# ---------------------------------------------------------------------------

def _sibling(stem: str, ext: str) -> str | None:
    for e in (ext, ext.lower()):
        p = f"{stem}.{e}"
        if os.path.isfile(p):
            return p
    return None


def stem_candidates(stem: str) -> dict:
    """Sensor set (None, "borehole", "surface") -> {component: path} found beside ``stem``."""
    found = {}
    for sensor, exts in _SET_EXT.items():
        files = {EXTENSIONS[e][0]: p for e in exts if (p := _sibling(stem, e))}
        if files:
            found[sensor] = files
    return found


def _complete_set(stem: str, sensor: str | None, given: str) -> list[str]:
    out = []
    for e in _SET_EXT[sensor]:
        p = _sibling(stem, e)
        if p is None:
            raise RecordError(f"component file {Path(stem).name}.{e} is missing "
                              f"(K-NET/KiK-net needs NS, EW and UD files)", given)
        out.append(p)
    return out


def resolve_paths(paths, kiknet_sensor: str = "surface") -> list[str]:
    """The three component files meant by ``paths`` (three files, one of them, or their stem)."""
    paths = as_paths(paths)
    if len(paths) == 3:
        return paths
    if len(paths) != 1:
        raise RecordError(f"a K-NET/KiK-net record is three component files (NS, EW, UD) "
                          f"or their common stem; got {len(paths)} paths", paths[0])
    p = paths[0]
    if os.path.isdir(p):
        raise RecordError("is a directory, not a record file", p)
    if os.path.exists(p):
        ext = Path(p).suffix.upper().lstrip(".")
        if ext not in EXTENSIONS:
            raise RecordError("a K-NET/KiK-net record needs three component files "
                              "(NS, EW, UD); only this one was given", p)
        stem = p[: -len(ext) - 1]
        return _complete_set(stem, EXTENSIONS[ext][1], p)
    sets = stem_candidates(p)
    if not sets:
        raise RecordError("no such file, nor component files .NS/.EW/.UD, .NS1/.EW1/.UD1 or "
                          ".NS2/.EW2/.UD2 with this stem", p)
    if None in sets:
        if len(sets) > 1:
            raise RecordError("both K-NET (.NS) and KiK-net (.NS1/.NS2) files have this stem; "
                              "give the three files explicitly", p)
        return _complete_set(p, None, p)
    if kiknet_sensor in sets:
        return _complete_set(p, kiknet_sensor, p)
    other = next(iter(sets))
    raise RecordError(f"no KiK-net {kiknet_sensor} files ({', '.join(_SET_EXT[kiknet_sensor])}) "
                      f"with this stem; only {other} files exist", p)


# ---------------------------------------------------------------------------
# the record
# ---------------------------------------------------------------------------

def read_knet(paths, *, kiknet_sensor: str = "surface") -> QuakeRecord:
    """Read a three-component K-NET or KiK-net record (demeaned, m/s^2)."""
    files = resolve_paths(paths, kiknet_sensor)
    seen = set()
    for f in files:
        key = os.path.realpath(f)
        if key in seen:
            raise RecordError("the same file is given twice", f)
        seen.add(key)
    comps = [read_knet_component(f) for f in files]
    by = {}
    for c in comps:
        if c.component in by:
            raise RecordError(f"duplicate component {c.component}: {Path(by[c.component].path).name} "
                              f"and {Path(c.path).name}", c.path)
        by[c.component] = c
    for name in ("NS", "EW", "UD"):
        if name not in by:
            raise RecordError(f"component {name} is missing (got "
                              + ", ".join(sorted(by)) + ")", files[0])
    ns = by["NS"]
    for c in comps:
        if c.sensor != ns.sensor:
            raise RecordError(f"mixes sensors: {Path(ns.path).name} is "
                              f"{ns.sensor or 'K-NET'}, {Path(c.path).name} is {c.sensor or 'K-NET'}",
                              c.path)
        if c.station_code != ns.station_code:
            raise RecordError(f"mixed stations: {Path(ns.path).name} is station {ns.station_code}, "
                              f"{Path(c.path).name} is station {c.station_code}", c.path)
        if c.sampling_rate != ns.sampling_rate:
            raise RecordError(f"sampling rates differ: {Path(ns.path).name} {ns.sampling_rate:g} Hz, "
                              f"{Path(c.path).name} {c.sampling_rate:g} Hz", c.path)
        if c.samples_gal.size != ns.samples_gal.size:
            raise RecordError(f"components have different lengths: {Path(ns.path).name} "
                              f"{ns.samples_gal.size} samples, {Path(c.path).name} "
                              f"{c.samples_gal.size} samples", c.path)
        if c.record_time != ns.record_time:
            raise RecordError(f"record times differ: {Path(ns.path).name} {ns.header['Record Time']}, "
                              f"{Path(c.path).name} {c.header['Record Time']}", c.path)

    order = [by["NS"], by["EW"], by["UD"]]
    header = {
        "network": ns.network,
        "sensor": ns.sensor,
        "event": dict(ns.event),
        "station_height_m": ns.station_height_m,
        "record_time": ns.record_time.isoformat(),
        "sampling_rate_hz": ns.sampling_rate,
        "time_zone": "JST (UTC+9)",
        "demeaned": True,
        "components": {},
    }
    data = {}
    for c in order:
        mean = c.mean_gal
        data[c.component] = (c.samples_gal - mean) * GAL
        header["components"][c.component] = {
            "file": Path(c.path).name,
            "dir": c.header["Dir."],
            "scale_factor": c.scale_factor,
            "scale_numerator": c.scale_numerator,
            "scale_denominator": c.scale_denominator,
            "max_acc_gal": c.max_acc_gal,
            "offset_removed_gal": mean,
            "record_time": c.record_time.isoformat(),
            "last_correction": c.last_correction,
            "duration_s": c.duration_s,
            "memo": c.memo,
        }
    return QuakeRecord(
        ns=data["NS"], ew=data["EW"], ud=data["UD"], dt=1.0 / ns.sampling_rate,
        start_time=ns.start_time, station_code=ns.station_code, station_name="",
        latitude=ns.station_lat, longitude=ns.station_lon,
        source_files=tuple(c.path for c in order), format=ns.network, header=header)
