"""The ``quake`` command line: one subcommand per stage, plus the demo.

Every subcommand that produces something accepts ``--json`` and then prints
exactly one JSON object on stdout describing what it wrote; human-readable
text and progress go to stderr.  A user error prints one line naming the file
(or option) and the problem, and exits with status 1 (2 for a malformed
command line); nothing escapes as a traceback (set QUAKE_DEBUG=1 to see one).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from . import __version__
from .errors import QuakeError, UsageError
from .experience.options import DEFAULT_SOUNDS, POSTURES, RENDERS, RULES

EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 70


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line in one line (exit 2)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def add_record_format_args(p: argparse.ArgumentParser) -> None:
    """How to read a record (``--format``, ``--axes``, ``--kiknet-sensor``): every command that reads one."""
    p.add_argument("--format", dest="fmt", choices=["knet", "kiknet", "jma-csv", "peer-at2", "csv"],
                   help="force the record format instead of detecting it")
    p.add_argument("--axes", help="component of each RECORD for one-component formats (AT2), e.g. NS,EW,UD")
    p.add_argument("--kiknet-sensor", choices=["surface", "borehole"], default="surface",
                   help="KiK-net sensor to use when a stem has both (default: surface)")


def add_simulation_args(p: argparse.ArgumentParser) -> None:
    """The rigid-body world's options (``quake build``, ``quake hazard``)."""
    p.add_argument("--fps", type=int, default=60, help="simulation frame rate (default %(default)s)")
    p.add_argument("--substeps", type=int, default=2, help="physics substeps per frame (default %(default)s)")
    p.add_argument("--iterations", type=int, default=100, help="solver iterations (default %(default)s)")
    p.add_argument("--settle", type=float, default=2.0, help="settling time before the shake, s")
    p.add_argument("--stability", type=float, default=10.0, help="rest-check time before the shake, s")


def add_build_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``quake build`` / ``scripts/build.py`` options (they map onto ``ExperienceOptions.from_args``)."""
    p.add_argument("scene", metavar="SCENE", help="scene-model folder (scene.json + meshes)")
    p.add_argument("--quake", nargs="+", required=True, metavar="RECORD",
                   help="earthquake record file(s): K-NET/KiK-net files or stem, JMA CSV, PEER AT2, plain CSV")
    p.add_argument("--duration", type=float, default=120.0, help="seconds of shaking (default %(default)s)")
    _add_motion_args(p, default_window=None)
    p.add_argument("--render", choices=list(RENDERS), default="none",
                   help="none, preview (Workbench 480x540 per eye, 15 fps, + preview.mp4) or final "
                        "(EEVEE 960x1080 per eye, 75 fps)")
    p.add_argument("--frames", metavar="A-B", help="render only output frames A..B of the preset (split jobs)")
    p.add_argument("--layout", choices=["side_by_side", "per_eye"], default="side_by_side",
                   help="stereo frames: one side-by-side PNG or _L/_R PNGs (default %(default)s)")
    p.add_argument("--out", required=True, metavar="EXPERIENCE", help="experience folder")
    p.add_argument("--lead-in", type=float, default=1.0, help="quiet seconds at the experience's start")
    p.add_argument("--posture", choices=list(POSTURES), default="seated", help="viewer posture (default seated)")
    p.add_argument("--eye-height", type=float, default=None, help="eye height above the floor, m "
                                                                  "(default 1.2 seated, 1.6 standing)")
    p.add_argument("--rule", choices=list(RULES), default="plausible",
                   help="collision sound rule: plausible or thesis (Algorithm 2)")
    p.add_argument("--sounds", default=str(DEFAULT_SOUNDS), metavar="DIR", help="collision sound sources")
    p.add_argument("--seed", type=int, default=0, help="seed of the sound rule's random choices")
    p.add_argument("--rebuild", action="store_true", help="rebuild even if EXPERIENCE holds this build")
    p.add_argument("--physics-only", action="store_true",
                   help="stop after the simulation (outcomes, trajectories, .blend, .glb): no viewer, sound or "
                        "frames; what sweeps such as `quake hazard` need")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    add_record_format_args(p)
    add_simulation_args(p)
    return p


def _add_record_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("records", nargs="+", metavar="RECORD",
                   help="record files: K-NET/KiK-net three files or their common stem, a JMA CSV, "
                        "PEER .AT2 files, or a CSV with columns time,NS,EW,UD")
    add_record_format_args(p)


def _add_motion_args(p: argparse.ArgumentParser, default_window: float | None = 120.0) -> None:
    """How the record becomes motion: intensity, window, taper, azimuth, storey (motion, rumble, build)."""
    p.add_argument("--intensity", help="target JMA intensity: a number (6.6) or a class (4, 5-, 5+, 6-, 6+, 7, "
                                       "5弱 ...; a class aims at its middle). Default: the record's own")
    p.add_argument("--window", type=float, default=default_window,
                   help="seconds of strongest shaking to keep (default %(default)s; 0 = whole record)"
                   if default_window is not None else
                   "seconds of strongest shaking to take from the record (default: --duration)")
    p.add_argument("--taper", type=float, default=2.0, help="cosine taper at each end, s (default %(default)s)")
    p.add_argument("--azimuth", type=float, default=0.0,
                   help="compass bearing of the room's +Y axis in degrees (default 0: X=east, Y=north)")
    add_building_args(p)


def add_building_args(p: argparse.ArgumentParser) -> None:
    """The room's storey (``quake motion``, ``quake rumble``, ``quake build``): see seismic/building.py."""
    g = p.add_argument_group("the room's storey (default: on the ground)")
    g.add_argument("--storey", type=int, default=None,
                   help="the room's storey, 1 = the ground floor .. N = the top floor (needs --storeys)")
    g.add_argument("--storeys", type=int, default=None, help="storeys N of the building the room is in")
    g.add_argument("--building", choices=["rc", "steel", "wood"], default="rc",
                   help="structure: reinforced concrete (5 %% damping), steel (2 %%) or wood (5 %%); "
                        "default %(default)s")
    g.add_argument("--period", type=float, default=None,
                   help="fundamental period T1, s (default: the Japanese code's T = h (0.02 + 0.01 alpha), "
                        "3.5 m per storey, 3.0 m in wood)")
    g.add_argument("--damping", type=float, default=None, help="damping ratio, e.g. 0.05 (default by --building)")


def building_from_args(args):
    """(BuildingModel or None, storey) from :func:`add_building_args` options."""
    from .seismic.building import BuildingModel, check_storey
    storeys, storey = getattr(args, "storeys", None), getattr(args, "storey", None)
    if storeys is None:
        if storey not in (None, 1) or getattr(args, "period", None) is not None or \
                getattr(args, "damping", None) is not None:
            raise UsageError("--storey, --period and --damping describe the building the room is in: "
                             "give its number of storeys with --storeys N")
        return None, 1
    model = BuildingModel(storeys=storeys, kind=args.building, period_s=args.period, damping=args.damping)
    if storey is None:
        raise UsageError(f"--storeys {storeys}: say which storey the room is on with --storey K (1..{storeys})")
    return model, check_storey(model, storey)


def _load(args):
    from .seismic.readers import load_record
    axes = [a.strip().upper() for a in args.axes.split(",")] if args.axes else None
    return load_record(args.records, fmt=args.fmt, axes=axes, kiknet_sensor=args.kiknet_sensor)


def _motion_params(args, rate: float = 120.0):
    from .seismic.motion import MotionParameters
    window = None if (args.window is None or args.window == 0) else args.window
    building, storey = building_from_args(args)
    return MotionParameters(intensity=args.intensity, window_s=window, taper_s=args.taper,
                            rate_hz=rate, azimuth_deg=args.azimuth, building=building, storey=storey)


def _emit(args, payload: dict, human: str) -> None:
    if getattr(args, "json", False):
        from .atomic import json_safe
        sys.stdout.write(json.dumps(json_safe(payload), ensure_ascii=False, allow_nan=False) + "\n")
    else:
        sys.stdout.write(human.rstrip("\n") + "\n")


# -- subcommands ---------------------------------------------------------------

def cmd_intensity(args) -> int:
    from .seismic.jma_intensity import class_japanese, compute_intensity, plot_intensity
    from .seismic.response_spectrum import long_period_ground_motion
    rec = _load(args)
    res = compute_intensity(rec)
    horizontal = rec.stacked()[:, :2]
    long_period = long_period_ground_motion(horizontal - horizontal.mean(axis=0), rec.dt)
    payload = res.to_json()          # non-finite values (a silent record) become null in _emit
    payload["record"] = rec.describe()
    payload["long_period"] = long_period.to_json()
    if args.plot:
        plot_intensity(rec, res, args.plot, long_period=long_period)
        payload["plot"] = str(args.plot)
    pga = ", ".join(f"{k} {v:.1f}" for k, v in res.pga_gal.items())
    jp = class_japanese(res.jma_class)
    cls = res.jma_class + (f" / {jp}" if jp != res.jma_class else "")
    human = (f"{rec.station_code or Path(rec.source_files[0]).name}: JMA intensity {res.intensity:.1f} "
             f"(class {cls}), raw {res.intensity_raw:.3f}\n"
             f"  a(0.3 s) = {res.a_gal:.2f} gal; PGA (gal): {pga}; duration {res.duration_s:.1f} s\n"
             f"  long-period ground motion class {long_period.long_period_class} (長周期地震動階級): Sva "
             f"{long_period.max_sva_cm_s:.1f} cm/s at {long_period.period_at_max_s:.1f} s; {long_period.words}"
             + (f"\n  plot: {args.plot}" if args.plot else ""))
    _emit(args, payload, human)
    return 0


def cmd_motion(args) -> int:
    from .seismic.motion import make_motion, save_motion
    rec = _load(args)
    motion = make_motion(rec, _motion_params(args, args.rate))
    npz, sidecar = save_motion(motion, args.out)
    payload = {"motion": str(npz), "sidecar": str(sidecar), **{k: motion.info[k] for k in (
        "scale_factor", "target_intensity", "achieved_intensity", "achieved_intensity_raw", "achieved_class",
        "window_start_s", "window_end_s", "duration_s", "n_frames", "rate_hz", "pga_m_s2", "pgv_m_s", "pgd_m",
        "end_displacement_m", "end_velocity_m_s", "storey", "building", "ground_intensity", "floor_intensity",
        "floor_class")}}
    if args.plot:
        from .report import plot_motion
        plot_motion(motion, args.plot)
        payload["plot"] = str(args.plot)
    i = motion.info
    human = (f"wrote {npz} and {sidecar}: {i['n_frames']} frames at {i['rate_hz']:g} Hz ({i['duration_s']:.1f} s, "
             f"window {i['window_start_s']:.2f}-{i['window_end_s']:.2f} s of the record)\n"
             f"  scale factor {i['scale_factor']:.4g}; achieved intensity {i['achieved_intensity']:.1f} "
             f"(class {i['achieved_class']}, raw {i['achieved_intensity_raw']:.3f})\n"
             f"  PGA {i['pga_m_s2']:.3f} m/s², PGV {i['pgv_m_s']:.3f} m/s, PGD {i['pgd_m']:.3f} m")
    if i.get("building"):
        b = i["building"]
        human += (f"\n  storey {i['storey']} of {b['storeys']} ({b['kind']}, T1 {b['fundamental_period_s']:.2f} s, "
                  f"damping {b['damping']:.0%}): the floor shakes at intensity {i['floor_intensity']:.1f} "
                  f"(class {i['floor_class']}), the ground at {i['ground_intensity']:.1f}")
    _emit(args, payload, human)
    return 0


def cmd_rumble(args) -> int:
    from .audio.ground_rumble import RumbleParameters, rumble_from_record
    from .audio.wav import write_wav
    rec = _load(args)
    rp = RumbleParameters()
    if args.level_db is not None:
        rp.reference_dbfs = args.level_db
    audio, fig = rumble_from_record(rec, _motion_params(args), rp)
    out = Path(args.out)
    if out.suffix.lower() != ".wav":
        raise UsageError(f"{out}: the rumble is written as WAV; give a path ending in .wav")
    write_wav(out, audio, rp.sample_rate)
    payload = {"rumble": str(out), **{k: v for k, v in fig.items() if k not in ("parameters", "record")}}
    if args.plot:
        from .report import plot_rumble
        plot_rumble(audio, rp.sample_rate, fig, args.plot)
        payload["plot"] = str(args.plot)
    human = (f"wrote {out}: {fig['duration_s']:.1f} s at {rp.sample_rate} Hz; loudest 3 s at "
             f"{fig['loudest_rms_dbfs']:.1f} dBFS RMS (target {fig['target_loudest_rms_dbfs']:.1f}), "
             f"peak {fig['peak_dbfs']:.1f} dBFS; audible band (>= 20 Hz) {fig['audible_band_loudest_rms_dbfs']:.1f} dBFS")
    _emit(args, payload, human)
    return 0


def cmd_scene_check(args) -> int:
    from .scene_model import load_scene_model
    from .scene_model.schema import VERSION
    model = load_scene_model(args.scene)
    payload = {"scene": str(args.scene), "objects": len(model.objects), "lights": len(model.lights),
               "scan_spots": len(model.scan_spots), "version": VERSION,
               "total_mass_kg": model.total_mass()}
    _emit(args, payload, f"{args.scene}: valid scene model v{VERSION}: {len(model.objects)} objects, "
                         f"{len(model.lights)} lights, {len(model.scan_spots)} scan spots")
    return 0


#: `quake scan --fault NAME[=N]`: name -> (device, field of LRFFaults / ServoFaults, None for a switch or
#: the (lowest, highest) integer N, what N means)
SCAN_FAULTS = {
    "lrf-disconnect-after": ("lrf", "disconnect_after_scans", (0, None), "scans before the cable is cut"),
    "lrf-corrupt-every": ("lrf", "corrupt_reply_every", (1, None), "every N-th scan reply damaged"),
    "lrf-hardware-fault-after": ("lrf", "hardware_fault_after_scans", (0, None), "scans before the fault"),
    "laser-fault": ("lrf", "laser_fault", None, ""),
    "servo-stall-at": ("servo", "stall_at_position", (0, 4095), "servo position (0-4095)"),
    "servo-overload": ("servo", "overload_error", None, ""),
}


def _parse_faults(items):
    """--fault NAME[=VALUE] options of `quake scan --emulate` (fault injection for drills and tests)."""
    from .scanner.emulators.dynamixel_emulator import ServoFaults
    from .scanner.emulators.hokuyo_emulator import LRFFaults
    lrf, servo = {}, {}
    names = {k: ({"lrf": lrf, "servo": servo}[dev], fld, bounds, meaning)
             for k, (dev, fld, bounds, meaning) in SCAN_FAULTS.items()}
    for item in items or []:
        key, eq, value = item.partition("=")
        if key not in names:
            raise UsageError(f"--fault {item!r}: unknown fault (known: {', '.join(names)})")
        target, field, bounds, meaning = names[key]
        if bounds is None:
            if eq:
                raise UsageError(f"--fault {item!r}: {key} is a switch and takes no value; leave the option "
                                 "out to scan without it")
            target[field] = True
            continue
        try:
            number = int(value)
        except ValueError:
            raise UsageError(f"--fault {item!r}: {key} needs an integer value N ({meaning})") from None
        low, high = bounds
        if number < low or (high is not None and number > high):
            span = f"{low}..{high}" if high is not None else f"{low} or more"
            raise UsageError(f"--fault {item!r}: N must be {span} ({meaning})")
        target[field] = number
    return (LRFFaults(**lrf) if lrf else None), (ServoFaults(**servo) if servo else None)


def _plan(args):
    from .scanner.session import CapturePlan
    if not (0 < args.turn <= 360) or abs(args.turn / 5.0 - round(args.turn / 5.0)) > 1e-9:
        raise UsageError(f"--turn must be a multiple of 5 degrees in (0, 360], got {args.turn:g}")
    return CapturePlan(turn_deg=args.turn)


def cmd_world(args) -> int:
    from .scanner.scan_jobs import run_world
    res = run_world(args.room, Path(args.out))
    _emit(args, res, f"wrote {res['room_spec']} and the ground-truth scene model {res['scene']}: "
                     f"{res['objects']} objects, {res['lights']} lights, {res['scan_spots']} scan spots")
    return 0


def cmd_scan(args) -> int:
    from .scanner.devices.errors import DeviceError
    try:
        return _cmd_scan(args)
    except DeviceError as exc:
        from .scanner.session import holds_captured_scanlines
        if holds_captured_scanlines(Path(args.out)):
            raise QuakeError(f"{exc}; every completed scanline is kept: fix the device and run the same "
                             "command again to resume") from None
        raise QuakeError(f"{exc}; nothing was captured: fix the device and run the command again") from None


def _cmd_scan(args) -> int:
    from .scanner import scan_jobs
    out = Path(args.out)
    if args.emulate:
        if args.lrf or args.servo or args.camera:
            raise UsageError("--emulate drives emulated devices; leave out --lrf/--servo/--camera")
        if args.seed < 0:
            raise UsageError(f"--seed must be 0 or more, got {args.seed}")
        lrf_faults, servo_faults = _parse_faults(args.fault)
        res = scan_jobs.run_emulated_scan(args.emulate, args.spots, out, seed=args.seed,
                                          servo_protocol=args.servo_protocol,
                                          lrf_faults=lrf_faults, servo_faults=servo_faults, plan=_plan(args))
    else:
        if not (args.lrf and args.servo and args.spot):
            raise UsageError("a device scan needs --lrf PORT --servo PORT --spot NAME (and --camera DEV), "
                             "or use --emulate PRESET|ROOMSPEC")
        if args.fault:
            raise UsageError("--fault works with --emulate only")
        if not args.camera:
            # every spot records a frame every 5 degrees (the panoramas of thesis 3.2.2): a spot
            # without them could never be completed, so refuse before the head moves
            raise UsageError("a device scan needs --camera DEV (a frame every 5 degrees makes the panorama); "
                             "connect the camera and name it, e.g. --camera 0 or --camera /dev/video0")
        res = scan_jobs.run_device_scan(out, args.spot, args.lrf, args.servo, args.camera,
                                        servo_protocol=args.servo_protocol, servo_id=args.servo_id,
                                        servo_baud=args.servo_baud, plan=_plan(args))
    lines = [f"session {res['session']}:"] + [
        f"  {s['name']}: {s['status']}" + (f", {s['scanlines']} scanlines x {s['steps_per_scanline']} steps, "
                                          f"{s['camera_frames']} camera frames" if s["status"] == "complete" else "")
        for s in res["spots"]]
    lines += [f"  {r['name']}: {r['recaptured']} scanline(s) captured again (their journal records were damaged)"
              for r in res["this_run"] if r.get("recaptured")]
    _emit(args, res, "\n".join(lines))
    return 0


def cmd_preprocess(args) -> int:
    from .preprocess.pipeline import preprocess_session
    spots = [x.strip() for x in args.spots.split(",") if x.strip()] if args.spots else None
    res = preprocess_session(Path(args.session), Path(args.out), spots, panorama_height=args.panorama_height,
                             force=args.force, progress=_log)
    lines = [f"preprocessed {args.session} into {args.out}:"]
    for sp in res.get("spots") or []:
        state = "unchanged, skipped" if sp.get("skipped") else f"{sp.get('seconds', 0):.1f} s"
        lines.append(f"  {sp.get('spot')}: {sp.get('points')} points ({state})")
    _emit(args, res, "\n".join(lines))
    return 0


def cmd_reconstruct(args) -> int:
    from .recon.pipeline import reconstruct
    res = reconstruct(args.clouds, Path(args.out), until=args.until, force=args.force, progress=_log)
    lines = [f"reconstructed {len(res['scans'])} scans into {args.out}:"]
    for name, st in res["stages"].items():
        m = st.get("metrics", {})
        what = {"align": lambda: f"{m.get('scans')} scans, {m.get('graph_edges')} pose-graph edges, "
                                 f"{m.get('suspicious_scans')} suspicious",
                "frame": lambda: f"{m.get('vertices')} vertices, {m.get('area_m2')} m², height {m.get('height_m')} m",
                "lights": lambda: f"{m.get('lights_found')} lights",
                "shell": lambda: f"texture {m.get('texture_width')} x {m.get('texture_height')}, "
                                 f"{100 * m.get('inpainted_fraction', 0):.1f} % inpainted",
                "objects": lambda: f"{m.get('objects')} objects"}[name]()
        state = "unchanged, reused" if st.get("reused") else f"{st.get('seconds', 0):.1f} s"
        lines.append(f"  {name}: {what} ({state})")
    for scan, why in res["stages"]["align"].get("suspicious", {}).items():
        lines.append(f"  check the pose of {scan}: {'; '.join(why)}")
    if res.get("scene"):
        lines.append(f"  scene model: {res['scene']}")
    _emit(args, res, "\n".join(lines))
    return 0


def cmd_build(args) -> int:
    from .blender.experience import run_cli
    return run_cli(args, prog="quake build")


def hazard_options(args):
    """:class:`~quake_addon.hazard.plan.SweepOptions` from the ``quake hazard`` options."""
    import dataclasses
    from .hazard.plan import SweepOptions
    building, storey = building_from_args(args)
    axes = tuple(a.strip().upper() for a in args.axes.split(",")) if args.axes else None
    return SweepOptions(duration_s=args.duration, window_s=args.window, fps=args.fps, substeps=args.substeps,
                        iterations=args.iterations, settle_s=args.settle, stability_s=args.stability,
                        repeats=args.repeats, seed=args.seed, record_format=args.fmt, axes=axes,
                        kiknet_sensor=args.kiknet_sensor,
                        building=dataclasses.asdict(building) if building is not None else None, storey=storey)


def cmd_hazard(args) -> int:
    from .hazard.pipeline import run_hazard
    from .hazard.plan import parse_intensities
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    options = hazard_options(args)
    options.validate()
    summary = run_hazard(args.scene, args.records, parse_intensities(args.intensities), options, args.out,
                         scheduler=args.scheduler, workers=args.workers, serial=args.serial,
                         mitigation=not args.no_mitigation, pdf=not args.no_pdf, title=args.title, progress=_log)
    risky = [o for o in summary["objects"] if o["onset"] is not None and o["onset"] < 6.5]
    human = (f"wrote {args.out}: {summary['runs']} runs ({summary['sweep']['computed']} computed, "
             f"{summary['sweep']['cached']} cached); {len(risky)} of {len(summary['objects'])} objects slide, topple "
             f"or fall up to 6+; {len(summary['safe']['places'])} safe place(s); open "
             f"{summary['files']['html']}" + (f" or {summary['files']['pdf']}" if summary['files']['pdf'] else ""))
    _emit(args, {k: summary[k] for k in ("files", "runs", "sweep", "safe", "mitigation", "wall_s")} |
          {"objects": [{k: o[k] for k in ("id", "name", "risk", "onset", "onset_class", "mitigate")}
                       for o in summary["objects"]]}, human)
    return 0


def cmd_retexture(args) -> int:
    from .recon.object_retexture import retexture_object
    res = retexture_object(args.scene, args.object, mesh_file=args.mesh, reach_m=args.reach)
    _emit(args, res, f"{args.scene}: {args.object} re-baked from {res['points']:,} cloud points: {res['texture']} "
                     f"({res['metrics'].get('width')}x{res['metrics'].get('height')} texels)")
    return 0


def cmd_serve(args) -> int:
    from .player import make_server, player_url
    server = make_server(args.experience, host=args.host, port=args.port, quiet=not args.verbose)
    _log(f"serving {args.experience} with the web player (Ctrl-C stops):\n"
         f"  baked: {player_url(server)}\n  live physics: {player_url(server, 'live')}")
    if args.open:
        import webbrowser
        webbrowser.open(player_url(server))
    try:
        server.serve_forever()
    finally:
        server.server_close()
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo
    from .stdio import stdout_to_stderr
    with stdout_to_stderr():     # Blender's render and exporter messages: keep stdout for our result
        summary = run_demo(Path(args.out), intensity=args.intensity, log=_log)
    human = "\n".join([f"demo written to {args.out}:"] + [f"  {k}: {v}" for k, v in summary["files"].items()]
                      + [f"  {summary['headline']}"])
    _emit(args, summary, human)
    return 0


def _log(msg: str) -> None:
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="quake", description=__doc__.split("\n\n")[0])
    p.add_argument("--version", action="version", version=f"quake {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("intensity", help="JMA instrumental seismic intensity of a record")
    _add_record_args(s)
    s.add_argument("--plot", metavar="PNG", help="draw components, filtered vector sum and level a")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_intensity)

    s = sub.add_parser("motion", help="record -> simulation motion (scaled, windowed, resampled, baseline-corrected)")
    _add_record_args(s)
    _add_motion_args(s)
    s.add_argument("--rate", type=float, default=120.0, help="simulation rate in Hz, 60-480 (default %(default)s)")
    s.add_argument("--out", required=True, metavar="NPZ", help="motion file (.npz; a .json sidecar is written beside)")
    s.add_argument("--plot", metavar="PNG", help="draw room acceleration, velocity and displacement")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_motion)

    s = sub.add_parser("rumble", help="record -> ground-rumble sound (thesis 3.5.2), 48 kHz WAV")
    _add_record_args(s)
    _add_motion_args(s)
    s.add_argument("--level-db", type=float, default=None,
                   help="loudest-3 s RMS level at intensity 4 in dBFS (default -16; 3.5 dB per intensity unit)")
    s.add_argument("--out", required=True, metavar="WAV")
    s.add_argument("--plot", metavar="PNG", help="draw the waveform and its spectrum")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_rumble)

    s = sub.add_parser("scene-check", help="validate a scene model folder (scene.json and the files it names)")
    s.add_argument("scene", metavar="SCENE")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_scene_check)

    s = sub.add_parser("world", help="room spec or preset -> DIR/room.json + DIR/scene/ (ground-truth scene model)")
    s.add_argument("room", metavar="PRESET|ROOMSPEC", help="office, storage, bedroom, dining, tiny, or a room-spec file")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_world)

    s = sub.add_parser("scan", help="capture scan spots into a session (emulated scanner or the real device); "
                                    "re-run the same command to resume an interrupted scan")
    s.add_argument("--emulate", metavar="PRESET|ROOMSPEC", help="emulate the scanner in a virtual room")
    s.add_argument("--spots", help="with --emulate: 'auto', or 'x,y;x,y;...' in metres (default: the room spec's)")
    s.add_argument("--seed", type=int, default=0, help="seed of the emulated sensors' noise (default 0)")
    s.add_argument("--fault", action="append", metavar="NAME[=N]",
                   help="with --emulate: inject a fault (lrf-disconnect-after=N, lrf-corrupt-every=N, "
                        "lrf-hardware-fault-after=N, laser-fault, servo-stall-at=POS, servo-overload)")
    s.add_argument("--lrf", metavar="PORT", help="Hokuyo serial port (SCIP 2.0), e.g. /dev/ttyACM0")
    s.add_argument("--servo", metavar="PORT", help="Dynamixel serial port, e.g. /dev/ttyUSB0")
    s.add_argument("--servo-protocol", type=int, choices=[1, 2], default=1)
    s.add_argument("--servo-id", type=int, default=1)
    s.add_argument("--servo-baud", type=int, default=1_000_000)
    s.add_argument("--camera", metavar="DEV", help="OpenCV camera: device index or path")
    s.add_argument("--spot", metavar="NAME", help="device scan: name of this scan spot")
    s.add_argument("--turn", type=float, default=360.0,
                   help="degrees of head rotation per spot (default 360, as the thesis; smaller for quick checks)")
    s.add_argument("--out", required=True, metavar="SESSION")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_scan)

    s = sub.add_parser("preprocess", help="scan session -> per spot: panorama, filtered range grid, normals, "
                                          "point cloud (thesis 3.2.2-3.2.3); skips spots whose inputs did not change")
    s.add_argument("session", metavar="SESSION")
    s.add_argument("--spots", help="comma-separated spot names (default: every complete spot)")
    s.add_argument("--panorama-height", type=int, default=1024, help="equirectangular height (width = 2x)")
    s.add_argument("--force", action="store_true", help="redo spots even if their inputs did not change")
    s.add_argument("--out", required=True, metavar="CLOUDS")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_preprocess)

    from .recon import STAGES as RECON_STAGES
    s = sub.add_parser("reconstruct", help="preprocessed scans -> scene model (thesis 3.3): alignment, room frame, "
                                           "ceiling lights; each stage cached and reused while its inputs are unchanged")
    s.add_argument("clouds", nargs="+", metavar="CLOUDS",
                   help="a quake preprocess output folder, preprocessed spot folders, or point-cloud files (.ply, .pcd)")
    s.add_argument("--out", required=True, metavar="SCENE", help="scene-model folder to write (plots in SCENE/plots)")
    s.add_argument("--until", choices=list(RECON_STAGES), default=None,
                   help="stop after this stage (default: all of them)")
    s.add_argument("--force", action="store_true", help="redo every stage even if its inputs did not change")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=cmd_reconstruct)

    s = sub.add_parser("build", help="scene model + record -> experience: simulation, sound, viewer, "
                                     "stereo frames, glTF (thesis 3.6)")
    add_build_args(s)
    s.set_defaults(func=cmd_build)

    from .hazard.plan import DEFAULT_INTENSITIES
    s = sub.add_parser("hazard", help="fragility sweep of a scene model over records and intensities on Dask "
                                      "distributed -> per-object fragility curves, safe places, hazard.html/.pdf")
    s.add_argument("scene", metavar="SCENE", help="scene-model folder (reconstructed or from `quake world`)")
    s.add_argument("--records", nargs="+", required=True, metavar="R",
                   help="earthquake records, one run set each: a file (JMA CSV, K-NET/KiK-net file, CSV), a "
                        "K-NET/KiK-net stem, or the files of one record joined with ',' (PEER AT2 components)")
    s.add_argument("--intensities", default=DEFAULT_INTENSITIES,
                   help="JMA intensities: START:STOP:STEP, stop included (default %(default)s), or a list "
                        "like 5,5.5,6- (classes aim at their middle)")
    s.add_argument("--repeats", type=int, default=1,
                   help="runs per record and intensity, each from another direction (azimuth; default 1)")
    s.add_argument("--seed", type=int, default=0, help="seed of the repeats' azimuths (default 0)")
    s.add_argument("--out", required=True, metavar="HAZARD", help="output folder (runs cache, sheet, JSON)")
    s.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="a running Dask scheduler (`dask scheduler`, `dask worker ADDRESS --nthreads 1`); "
                        "default: a LocalCluster on this machine")
    s.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: one per core)")
    s.add_argument("--serial", action="store_true", help="no Dask: the runs one after another (for comparison)")
    s.add_argument("--duration", type=float, default=20.0,
                   help="seconds of the strongest shaking per run (default %(default)s)")
    s.add_argument("--window", type=float, default=None, help="record window, s (default: --duration)")
    add_record_format_args(s)
    add_simulation_args(s)
    s.add_argument("--no-mitigation", action="store_true", help="skip the rerun with the advised objects fixed")
    s.add_argument("--no-pdf", action="store_true", help="write hazard.html only (no Chromium needed)")
    s.add_argument("--title", help="the room's name on the sheet (default: the scene folder's name)")
    s.add_argument("--json", action="store_true")
    add_building_args(s)
    s.set_defaults(func=cmd_hazard)

    s = sub.add_parser("retexture", help="re-bake one object's texture from the reconstruction's merged cloud "
                                         "(after its mesh was edited)")
    s.add_argument("scene", metavar="SCENE", help="scene-model folder made by quake reconstruct")
    s.add_argument("--object", required=True, help="the object's id")
    s.add_argument("--mesh", help="the edited mesh (.glb/.ply, object space; default: the scene model's)")
    s.add_argument("--reach", type=float, default=0.06, help="cloud points this near the surface count, m")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_retexture)

    s = sub.add_parser("serve", help="serve an experience folder with the web player (three.js + WebXR, "
                                     "baked or live physics) on local HTTP")
    s.add_argument("experience", metavar="EXPERIENCE", help="experience folder (quake build --out)")
    s.add_argument("--port", type=int, default=8000, help="TCP port (default %(default)s; 0: any free port)")
    s.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default %(default)s; 0.0.0.0 for other machines)")
    s.add_argument("--open", action="store_true", help="open the player in the default browser")
    s.add_argument("--verbose", action="store_true", help="log every request")
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("demo", help="run the main job on the bundled samples, writing plots and a report")
    s.add_argument("--out", default="out/demo", help="output folder (default %(default)s)")
    s.add_argument("--intensity", default="6-", help="target intensity of the demo shaking (default %(default)s)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except QuakeError as exc:
        sys.stderr.write(f"quake {args.command}: error: {exc}\n")
        return EXIT_ERROR
    except KeyboardInterrupt:
        sys.stderr.write(f"quake {args.command}: interrupted\n")
        return 130
    except BrokenPipeError:
        return EXIT_ERROR
    except OSError as exc:  # disk full, permission denied, missing folder ...
        where = exc.filename if exc.filename else "output"
        sys.stderr.write(f"quake {args.command}: error: {where}: {exc.strerror or exc}\n")
        return EXIT_ERROR
    except Exception as exc:  # a bug of ours: still one line, with a way to see more
        if os.environ.get("QUAKE_DEBUG"):
            raise
        sys.stderr.write(f"quake {args.command}: internal error: {exc.__class__.__name__}: {exc} "
                         "(set QUAKE_DEBUG=1 for a traceback; please report it)\n")
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
