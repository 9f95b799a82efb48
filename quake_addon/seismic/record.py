"""One record type for every earthquake-record format.

A :class:`QuakeRecord` holds three orthogonal ground-acceleration components
in m/s^2 (north-south, east-west, up-down), their common sampling interval,
the start time, the station and the files it came from.  Readers for each
format (``quake_addon.seismic.readers``) produce it; intensity, motion and
rumble consume it.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field

import numpy as np

from ..errors import RecordError

GAL = 0.01            # 1 gal = 1 cm/s^2 = 0.01 m/s^2
STANDARD_GRAVITY = 9.80665  # m/s^2, the "g" of PEER AT2 files

#: Shortest record accepted: JMA's 0.3 s level and its 0.5 Hz low-cut need
#: several seconds of signal to mean anything.
MIN_DURATION_S = 2.0

COMPONENTS = ("NS", "EW", "UD")


@dataclass(frozen=True)
class QuakeRecord:
    """Three-component strong-motion record, SI units.

    Attributes:
        ns, ew, ud: acceleration (m/s^2), 1-D float64 arrays of equal length;
            ns positive to the north, ew positive to the east, ud positive up.
        dt: sampling interval (s).
        start_time: time of the first sample, timezone-aware when the format
            says which zone (K-NET/KiK-net and JMA: JST, UTC+9), else naive or None.
        station_code, station_name: as given by the file (may be empty).
        latitude, longitude: station coordinates in degrees, None if unknown.
        source_files: the files the record was read from, in NS, EW, UD order.
        format: reader that produced it ("knet", "kiknet", "jma-csv",
            "peer-at2", "csv").
        header: per-format metadata kept for provenance (scale factors,
            header peak values, event data ...); JSON-serialisable values.
    """

    ns: np.ndarray
    ew: np.ndarray
    ud: np.ndarray
    dt: float
    start_time: _dt.datetime | None = None
    station_code: str = ""
    station_name: str = ""
    latitude: float | None = None
    longitude: float | None = None
    source_files: tuple[str, ...] = ()
    format: str = ""
    header: dict = field(default_factory=dict)

    def __post_init__(self):
        where = self.source_files[0] if self.source_files else None
        arrays = {}
        for name in ("ns", "ew", "ud"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim != 1:
                raise RecordError(f"component {name.upper()} is not a 1-D series", where)
            if not np.all(np.isfinite(a)):
                raise RecordError(f"component {name.upper()} contains non-finite samples", where)
            arrays[name] = a
            object.__setattr__(self, name, a)
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise RecordError(
                "components have different lengths: "
                + ", ".join(f"{k.upper()} {v}" for k, v in lengths.items()), where)
        if not (isinstance(self.dt, (int, float)) and np.isfinite(self.dt) and self.dt > 0):
            raise RecordError(f"sampling interval must be a positive number, got {self.dt!r}", where)
        object.__setattr__(self, "dt", float(self.dt))
        if self.duration < MIN_DURATION_S:
            raise RecordError(
                f"record is too short: {self.n_samples} samples = {self.duration:.3f} s "
                f"(at least {MIN_DURATION_S:g} s needed)", where)

    # -- derived quantities -------------------------------------------------
    @property
    def n_samples(self) -> int:
        return len(self.ns)

    @property
    def rate(self) -> float:
        """Sampling rate (Hz)."""
        return 1.0 / self.dt

    @property
    def duration(self) -> float:
        """Length of the record (s): number of samples times dt."""
        return self.n_samples * self.dt

    @property
    def times(self) -> np.ndarray:
        """Time of each sample from the first one (s)."""
        return np.arange(self.n_samples) * self.dt

    def stacked(self) -> np.ndarray:
        """(N, 3) array in NS, EW, UD order (m/s^2)."""
        return np.column_stack([self.ns, self.ew, self.ud])

    def with_components(self, ns, ew, ud, dt: float | None = None, **changes) -> "QuakeRecord":
        """A copy with other samples (and optionally another dt or metadata)."""
        kw = dict(ns=ns, ew=ew, ud=ud, dt=self.dt if dt is None else dt,
                  start_time=self.start_time, station_code=self.station_code,
                  station_name=self.station_name, latitude=self.latitude,
                  longitude=self.longitude, source_files=self.source_files,
                  format=self.format, header=dict(self.header))
        kw.update(changes)
        return QuakeRecord(**kw)

    def describe(self) -> dict:
        """JSON-serialisable summary (no samples)."""
        return {
            "format": self.format,
            "station_code": self.station_code,
            "station_name": self.station_name,
            "latitude": self.latitude,
            "longitude": self.longitude,
            "start_time": self.start_time.isoformat() if self.start_time else None,
            "sampling_rate_hz": self.rate,
            "n_samples": self.n_samples,
            "duration_s": self.duration,
            "source_files": list(self.source_files),
        }
