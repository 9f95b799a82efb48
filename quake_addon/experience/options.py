"""One set of options for an experience build: the CLI, scripts, hazard runs and the Blender UI share it.

``quake build``'s flags (``cli.add_build_args``), the add-on's properties
(``operators/props.py``) and scripts map onto :class:`ExperienceOptions`;
``blender.experience.build_experience`` takes one.  Defaults follow thesis
4.2.1 (two-minute sessions) and the runtime's measured settings
(docs/rendering.md, docs/scene_model.md).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UsageError

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SOUNDS = REPO_ROOT / "samples" / "sounds"
RULES = ("plausible", "thesis")
POSTURES = ("seated", "standing")
RENDERS = ("none", "preview", "final")
LAYOUTS = ("side_by_side", "per_eye")


@dataclass
class ExperienceOptions:
    """Everything a build needs besides the scene folder, the records and the output folder.

    Motion: ``intensity`` (JMA number or class; None keeps the record's),
    ``duration_s`` of shaking, ``window_s`` (the strongest window of that
    length; None: ``duration_s``), ``taper_s``, ``azimuth_deg`` (compass
    bearing of the room's +Y), the record's reading (``record_format``,
    ``axes``, ``kiknet_sensor``) and storey (``building``, ``storey``).
    Simulation: ``fps``, ``substeps``, ``iterations``, ``settle_s``,
    ``stability_s`` (the rest check), ``lead_in_s``.  Viewer: ``posture``,
    ``eye_height`` (None: 1.2 m seated, 1.6 m standing).  Sound: ``rule``
    ("plausible" or the thesis' Algorithm 2), ``sounds_dir``, ``seed``.
    Frames: ``render`` ("none", "preview", "final"), ``frames`` ((a, b) or
    "A-B"), ``layout``.  ``physics_only`` stops after the simulation.
    """

    intensity: str | float | None = None
    duration_s: float = 120.0
    window_s: float | None = None
    taper_s: float = 2.0
    azimuth_deg: float = 0.0
    record_format: str | None = None
    axes: list[str] | None = None
    kiknet_sensor: str = "surface"
    building: object | None = None          # seismic.building.BuildingModel
    storey: int = 1
    fps: int = 60
    substeps: int = 2
    iterations: int = 100
    settle_s: float = 2.0
    stability_s: float = 10.0
    lead_in_s: float = 1.0
    posture: str = "seated"
    eye_height: float | None = None
    rule: str = "plausible"
    sounds_dir: str = str(DEFAULT_SOUNDS)
    seed: int = 0
    render: str = "none"
    frames: object = None
    layout: str = "side_by_side"
    physics_only: bool = False
    extras: dict = field(default_factory=dict)

    #: fields that do not change what is simulated or heard (a build can be reused across them)
    OUTPUT_ONLY = ("render", "frames", "layout", "extras")

    def validate(self) -> "ExperienceOptions":
        """Raise a one-line UsageError (named after the CLI flag) for the first bad option."""
        def bad(flag, msg):
            raise UsageError(f"{flag} {msg}")
        if self.rule not in RULES:
            bad("--rule", f"must be one of {', '.join(RULES)}, got {self.rule!r}")
        if self.posture not in POSTURES:
            bad("--posture", f"must be one of {', '.join(POSTURES)}, got {self.posture!r}")
        if self.render not in RENDERS:
            bad("--render", f"must be one of {', '.join(RENDERS)}, got {self.render!r}")
        if self.layout not in LAYOUTS:
            bad("--layout", f"must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if not (self.duration_s and self.duration_s > 0):
            bad("--duration", f"must be positive, got {self.duration_s!r}")
        if self.window_s is not None and self.window_s < 0:
            bad("--window", f"must not be negative, got {self.window_s!r}")
        if self.fps < 1 or self.substeps < 1 or self.iterations < 1:
            bad("--fps/--substeps/--iterations", "must be at least 1")
        if self.settle_s < 0 or self.stability_s < 0 or self.lead_in_s < 0:
            bad("--settle/--stability/--lead-in", "must not be negative")
        if self.eye_height is not None and not 0.3 <= self.eye_height <= 2.5:
            bad("--eye-height", f"must be between 0.3 and 2.5 m, got {self.eye_height!r}")
        if self.physics_only and self.render != "none":
            bad("--physics-only", f"builds no viewer to render from: use --render none, not {self.render!r}")
        return self

    def fingerprint_dict(self) -> dict:
        """The options that define the build (JSON-safe), as recorded in summary.json ``options``."""
        out = {}
        for f in dataclasses.fields(self):
            if f.name in self.OUTPUT_ONLY:
                continue
            v = getattr(self, f.name)
            if f.name == "building":
                v = dataclasses.asdict(v) if v is not None else None
            elif f.name == "sounds_dir":
                v = str(Path(v).resolve())
            out[f.name] = v
        out["version"] = 1
        return out

    def replace(self, **changes) -> "ExperienceOptions":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_args(cls, args) -> "ExperienceOptions":
        """From ``cli.add_build_args`` options (argparse namespace)."""
        from ..cli import building_from_args
        building, storey = building_from_args(args)
        axes = [a.strip().upper() for a in args.axes.split(",")] if args.axes else None
        return cls(intensity=args.intensity, duration_s=args.duration, window_s=(args.window or None),
                   taper_s=args.taper, azimuth_deg=args.azimuth, record_format=args.fmt, axes=axes,
                   kiknet_sensor=args.kiknet_sensor, building=building, storey=storey, fps=args.fps,
                   substeps=args.substeps, iterations=args.iterations, settle_s=args.settle,
                   stability_s=args.stability, lead_in_s=args.lead_in, posture=args.posture,
                   eye_height=args.eye_height, rule=args.rule, sounds_dir=args.sounds, seed=args.seed,
                   render=args.render, frames=args.frames, layout=args.layout, physics_only=args.physics_only)

    def to_argv(self) -> list[str]:
        """The ``quake build`` flags that reproduce these options (background jobs of the add-on)."""
        argv = ["--duration", f"{self.duration_s:g}", "--taper", f"{self.taper_s:g}",
                "--azimuth", f"{self.azimuth_deg:g}", "--fps", str(self.fps), "--substeps", str(self.substeps),
                "--iterations", str(self.iterations), "--settle", f"{self.settle_s:g}",
                "--stability", f"{self.stability_s:g}", "--lead-in", f"{self.lead_in_s:g}",
                "--posture", self.posture, "--rule", self.rule,
                "--seed", str(self.seed), "--render", self.render, "--layout", self.layout,
                "--kiknet-sensor", self.kiknet_sensor]
        if Path(self.sounds_dir).resolve() != DEFAULT_SOUNDS.resolve():
            # the default is the pipeline's own (its samples/sounds): an installed add-on has no such folder
            argv += ["--sounds", str(self.sounds_dir)]
        if self.intensity is not None:
            argv += ["--intensity", str(self.intensity)]
        if self.window_s:
            argv += ["--window", f"{self.window_s:g}"]
        if self.record_format:
            argv += ["--format", self.record_format]
        if self.axes:
            argv += ["--axes", ",".join(self.axes)]
        if self.eye_height is not None:
            argv += ["--eye-height", f"{self.eye_height:g}"]
        if self.frames:
            a, b = self.frames if not isinstance(self.frames, str) else self.frames.split("-")
            argv += ["--frames", f"{int(a)}-{int(b)}"]
        if self.building is not None:
            b = self.building
            argv += ["--storeys", str(b.storeys), "--storey", str(self.storey), "--building", b.kind]
            if b.period_s is not None:
                argv += ["--period", f"{b.period_s:g}"]
            if b.damping is not None:
                argv += ["--damping", f"{b.damping:g}"]
        if self.physics_only:
            argv.append("--physics-only")
        return argv


__all__ = ["ExperienceOptions", "DEFAULT_SOUNDS", "RULES", "POSTURES", "RENDERS", "LAYOUTS"]
