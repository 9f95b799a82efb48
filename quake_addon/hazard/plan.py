"""The runs of a fragility sweep: (record, intensity, repeat) triples, their cache keys and their inputs.

A sweep shakes one scene model with every record at every intensity of a
grid, ``repeats`` times each.  Repeat ``k`` of ``K`` turns the record's
horizontal components to another azimuth (the direction the waves come from
is not known for a room; ``azimuth = 360 k / K + u`` with ``u`` drawn once per
(record, repeat) from ``seed`` in ``[0, 360 / K)``), so K repeats sample the
record-to-record *and* the direction variability that fragility curves
describe.  Repeat 0 of an unseeded K = 1 sweep is the record as recorded.

Everything a run needs travels in a :class:`Bundle` (the scene model's files
and the record files as bytes), so workers on other machines need no shared
filesystem; a run's cache key hashes the bundle's content and every option.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import QuakeError, UsageError

#: default intensity grid of ``quake hazard`` (JMA instrumental intensity, start:stop:step, inclusive)
DEFAULT_INTENSITIES = "4:7:0.25"
#: JMA intensity the grid may not leave (the scale's range in practice; 7 is open above)
INTENSITY_RANGE = (0.5, 7.5)


def parse_intensities(text: str) -> list[float]:
    """``"4:7:0.25"`` (start:stop:step, stop included) or ``"5,5.5,6-"`` (numbers or JMA classes)."""
    from ..seismic.jma_intensity import class_target, normalise_class
    t = str(text).strip()
    values: list[float]
    try:
        if ":" in t:
            parts = [float(x) for x in t.split(":")]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if not step > 0 or stop < start:
                raise UsageError(f"--intensities {text!r}: need START <= STOP and STEP > 0")
            n = int(math.floor((stop - start) / step + 1e-9)) + 1
            values = [round(start + i * step, 6) for i in range(n)]
        else:
            values = []
            for item in t.split(","):
                item = item.strip()
                if re.fullmatch(r"[0-7](\.\d+)?", item):
                    values.append(float(item))
                else:
                    values.append(class_target(normalise_class(item)))
    except ValueError:
        raise UsageError(f"--intensities {text!r}: expected START:STOP:STEP (e.g. {DEFAULT_INTENSITIES}) or a "
                         "comma list of intensities or classes (e.g. 5,5.5,6-)") from None
    lo, hi = INTENSITY_RANGE
    bad = [v for v in values if not lo <= v <= hi]
    if bad or not values:
        raise UsageError(f"--intensities {text!r}: intensities must lie in {lo:g}..{hi:g}, got {bad or 'none'}")
    return sorted(set(values))


@dataclass(frozen=True)
class SweepOptions:
    """What every run of a sweep shares (``quake build`` options; see blender/experience.py)."""
    duration_s: float = 20.0          # seconds of the strongest shaking of each record
    window_s: float | None = None
    fps: int = 60
    substeps: int = 2
    iterations: int = 100
    settle_s: float = 2.0
    stability_s: float = 10.0
    repeats: int = 1
    seed: int = 0
    record_format: str | None = None
    axes: tuple[str, ...] | None = None
    kiknet_sensor: str = "surface"
    building: dict | None = None      # BuildingModel fields, or None: the room on the ground
    storey: int = 1

    def validate(self) -> None:
        if not self.duration_s > 0:
            raise UsageError(f"--duration must be positive, got {self.duration_s!r}")
        if not (isinstance(self.repeats, int) and 1 <= self.repeats <= 100):
            raise UsageError(f"--repeats must be 1..100, got {self.repeats!r}")

    def build_flags(self) -> list[str]:
        """The ``quake build`` flags of these options."""
        f = ["--duration", repr(float(self.duration_s)), "--fps", str(self.fps), "--substeps", str(self.substeps),
             "--iterations", str(self.iterations), "--settle", repr(float(self.settle_s)),
             "--stability", repr(float(self.stability_s)), "--kiknet-sensor", self.kiknet_sensor]
        if self.window_s:
            f += ["--window", repr(float(self.window_s))]
        if self.record_format:
            f += ["--format", self.record_format]
        if self.axes:
            f += ["--axes", ",".join(self.axes)]
        if self.building:
            b = self.building
            f += ["--storeys", str(b["storeys"]), "--storey", str(self.storey), "--building", b["kind"]]
            if b.get("period_s") is not None:
                f += ["--period", repr(float(b["period_s"]))]
            if b.get("damping") is not None:
                f += ["--damping", repr(float(b["damping"]))]
        return f


@dataclass(frozen=True)
class Bundle:
    """Files a run reads, by relative path: ``scene/...`` (scene.json and the files it names), ``records/...``."""
    files: dict = field(default_factory=dict)       # relative path -> bytes
    records: dict = field(default_factory=dict)     # record name -> [relative paths of its files]

    @property
    def sha256(self) -> str:
        h = hashlib.sha256()
        for rel in sorted(self.files):
            h.update(rel.encode() + b"\0" + hashlib.sha256(self.files[rel]).digest())
        h.update(json.dumps(self.records, sort_keys=True).encode())
        return h.hexdigest()

    @property
    def n_bytes(self) -> int:
        return sum(len(b) for b in self.files.values())

    def unpack(self, folder: Path) -> Path:
        """Write the files under ``folder`` (once: an unpacked bundle is kept by its hash); returns folder."""
        folder = Path(folder)
        done = folder / ".unpacked"
        if done.is_file() and done.read_text() == self.sha256:
            return folder
        from ..atomic import write_bytes_atomic, write_text_atomic
        for rel, data in self.files.items():
            write_bytes_atomic(folder / rel, data)
        write_text_atomic(done, self.sha256)
        return folder


def _record_files(item: str) -> list[Path]:
    """The files of one ``--records`` item: a file, a K-NET/KiK-net stem, or files joined with ','."""
    out: list[Path] = []
    for part in item.split(","):
        p = Path(part)
        if p.is_file():
            out.append(p)
            continue
        comps = sorted(q for q in p.parent.glob(p.name + ".*") if q.is_file())
        if not comps:
            raise QuakeError("no such record file or K-NET/KiK-net stem", p)
        out += comps
    return out


def record_name(item: str) -> str:
    """Short name of a record item (its first file's stem), unique within a sweep by :func:`make_bundle`."""
    return Path(item.split(",")[0]).name.split(".")[0] or "record"


def make_bundle(scene_folder, records: list[str]) -> Bundle:
    """Read the scene model (only the files it names) and the record files into a :class:`Bundle`."""
    from ..scene_model import load_scene_model
    scene_folder = Path(scene_folder)
    if not (scene_folder / "scene.json").is_file():
        raise QuakeError("not a scene-model folder (no scene.json)", scene_folder)
    model = load_scene_model(scene_folder)
    files = {"scene/scene.json": (scene_folder / "scene.json").read_bytes()}
    for _, rel in model.files():
        files[f"scene/{rel}"] = (scene_folder / rel).read_bytes()
    names: dict = {}
    if not records:
        raise UsageError("--records: give at least one earthquake record")
    for item in records:
        name = record_name(item)
        base, k = name, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        rels = []
        for p in _record_files(item):
            rel = f"records/{name}/{p.name}"
            files[rel] = p.read_bytes()
            rels.append(rel)
        # a K-NET stem is passed to the build as the stem (its reader joins the components)
        names[name] = rels if ("," in item or Path(item).is_file()) else [f"records/{name}/{Path(item).name}"]
    return Bundle(files=files, records=names)


@dataclass(frozen=True)
class RunSpec:
    """One independent run of a sweep."""
    record: str
    intensity: float
    repeat: int
    azimuth_deg: float
    key: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def repeat_azimuths(record: str, repeats: int, seed: int) -> list[float]:
    """Azimuth of each repeat of ``record`` (module docstring); repeat 0 of K = 1, seed 0 is 0 degrees."""
    if repeats == 1 and seed == 0:
        return [0.0]
    digest = hashlib.sha256(f"{seed}:{record}".encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    step = 360.0 / repeats
    return [round(float(k * step + rng.uniform(0.0, step)), 3) for k in range(repeats)]


def plan_runs(bundle: Bundle, intensities: list[float], options: SweepOptions, code_version: str) -> list[RunSpec]:
    """Every (record, intensity, repeat) of the sweep with its cache key, in a fixed order."""
    options.validate()
    # repeats and seed only choose the azimuths, which are in the key: a run shared by two sweeps is made once
    shared = {k: v for k, v in dataclasses.asdict(options).items() if k not in ("repeats", "seed")}
    base = {"bundle": bundle.sha256, "options": shared, "code_version": code_version}
    runs = []
    for record in bundle.records:
        for repeat, az in enumerate(repeat_azimuths(record, options.repeats, options.seed)):
            for inten in intensities:
                ident = dict(base, record=record, intensity=float(inten), azimuth_deg=az)
                key = hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:20]
                runs.append(RunSpec(record=record, intensity=float(inten), repeat=repeat, azimuth_deg=az, key=key))
    return runs


__all__ = ["parse_intensities", "SweepOptions", "Bundle", "make_bundle", "RunSpec", "plan_runs", "repeat_azimuths",
           "record_name", "DEFAULT_INTENSITIES"]
