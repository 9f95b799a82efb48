"""The main job on the bundled samples: the earthquake input chain end to end.

Record (JMA's worked-example record of the 2000 Tottori-ken Seibu earthquake at
Yonago, and a K-NET record) -> JMA intensity -> simulation motion scaled to a
requested intensity -> ground-rumble sound; every step writes its artifact and
a picture, and ``report.html`` puts them on one page.  Later stages (scanning,
reconstruction, Blender) extend this job as they land.
"""
from __future__ import annotations

import time
from pathlib import Path

from .atomic import write_json_atomic
from .errors import QuakeError

SAMPLES = Path(__file__).resolve().parent.parent / "samples"
DEMO_RECORD = SAMPLES / "quakes" / "AA06EA01.csv"
DEMO_KNET_STEM = SAMPLES / "quakes" / "AOM0051801241951"
#: JMA's published figures for DEMO_RECORD
JMA_PUBLISHED = {"a_gal": 127.85, "intensity": 5.1}


def run_demo(out: Path, intensity="6-", log=print) -> dict:
    from .audio.ground_rumble import RumbleParameters, rumble_from_record
    from .audio.wav import write_wav
    from .report import plot_motion, plot_rumble, write_html_report
    from .seismic.jma_intensity import class_japanese, compute_intensity, plot_intensity, CLASS_NAMES
    from .seismic.motion import MotionParameters, make_motion, prepare_window, save_motion
    from .seismic.readers import load_record

    if not DEMO_RECORD.exists():
        raise QuakeError("bundled sample record missing (is this a complete clone?)", DEMO_RECORD)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    steps = 6

    def step(i, text):
        log(f"[{i}/{steps}] {text}")

    t0 = time.perf_counter()
    step(1, f"reading {DEMO_RECORD.name} and {DEMO_KNET_STEM.name}.*")
    rec = load_record([DEMO_RECORD])
    knet = load_record([DEMO_KNET_STEM])

    step(2, "JMA instrumental intensity")
    t = time.perf_counter()
    res = compute_intensity(rec)
    timings["intensity_s"] = time.perf_counter() - t
    plot_intensity(rec, res, out / "intensity.png")
    res_knet = compute_intensity(knet)
    plot_intensity(knet, res_knet, out / "intensity_knet.png")

    step(3, "scale factors for every intensity class")
    classes = []
    for cls in CLASS_NAMES[3:]:
        prep = prepare_window(rec, MotionParameters(intensity=cls))
        classes.append({"class": cls, "japanese": class_japanese(cls), "target": prep.target_intensity,
                        "scale_factor": prep.scale_factor})

    step(4, f"simulation motion at intensity {intensity} (120 s window, 120 Hz)")
    params = MotionParameters(intensity=intensity)
    t = time.perf_counter()
    motion = make_motion(rec, params)
    timings["motion_s"] = time.perf_counter() - t
    npz, sidecar = save_motion(motion, out / "motion.npz")
    plot_motion(motion, out / "motion.png")

    step(5, "ground-rumble sound, 48 kHz")
    rp = RumbleParameters()
    t = time.perf_counter()
    audio, fig = rumble_from_record(rec, params, rp)
    timings["rumble_s"] = time.perf_counter() - t
    write_wav(out / "rumble.wav", audio, rp.sample_rate)
    plot_rumble(audio, rp.sample_rate, fig, out / "rumble.png")

    step(6, "report")
    mi = motion.info
    headline = (f"{rec.station_name or rec.station_code}: intensity {res.intensity:.1f} "
                f"(JMA publishes {JMA_PUBLISHED['intensity']}), a = {res.a_gal:.2f} gal "
                f"(JMA: {JMA_PUBLISHED['a_gal']}); scaled x{mi['scale_factor']:.3g} to "
                f"{mi['achieved_intensity']:.1f} (class {mi['achieved_class']})")
    summary = {
        "headline": headline,
        "record": rec.describe(),
        "intensity": res.to_json(),
        "jma_published": JMA_PUBLISHED,
        "knet_record": knet.describe(),
        "knet_intensity": res_knet.to_json(),
        "classes": classes,
        "motion": {k: v for k, v in mi.items() if k not in ("record",)},
        "rumble": {k: v for k, v in fig.items() if k not in ("record", "parameters")},
        "timings_s": timings,
        "files": {
            "intensity_plot": str(out / "intensity.png"),
            "intensity_plot_knet": str(out / "intensity_knet.png"),
            "motion": str(npz), "motion_sidecar": str(sidecar), "motion_plot": str(out / "motion.png"),
            "rumble": str(out / "rumble.wav"), "rumble_plot": str(out / "rumble.png"),
            "report": str(out / "report.html"), "summary": str(out / "summary.json"),
        },
    }
    rows = "".join(f"<tr><td>{c['class']} ({c['japanese']})</td><td>{c['target']:.2f}</td>"
                   f"<td>{c['scale_factor']:.3g}</td></tr>" for c in classes)
    sections = [
        ("JMA instrumental intensity",
         f"<p>{headline}.</p><p>K-NET {knet.station_code}: intensity {res_knet.intensity:.1f} "
         f"(class {res_knet.jma_class}), a = {res_knet.a_gal:.2f} gal.</p>",
         ["intensity.png", "intensity_knet.png"]),
        ("Scale factor for each class",
         "<table><tr><th>class</th><th>aimed at</th><th>scale factor</th></tr>" + rows + "</table>", []),
        ("Simulation motion",
         f"<p>{mi['n_frames']} frames at {mi['rate_hz']:g} Hz, window {mi['window_start_s']:.2f}-"
         f"{mi['window_end_s']:.2f} s of the record; PGA {mi['pga_m_s2']:.2f} m/s², PGV {mi['pgv_m_s']:.3f} m/s, "
         f"PGD {mi['pgd_m']:.3f} m; the room ends {mi['end_displacement_m'] * 1000:.2g} mm from where it started.</p>",
         ["motion.png"]),
        ("Ground rumble",
         f"<p><audio controls src='rumble.wav'></audio></p><p>Loudest 3 s at {fig['loudest_rms_dbfs']:.1f} dBFS RMS, "
         f"peak {fig['peak_dbfs']:.1f} dBFS, audible band (&ge; 20 Hz) {fig['audible_band_loudest_rms_dbfs']:.1f} dBFS.</p>",
         ["rumble.png"]),
    ]
    write_html_report(out / "report.html", "Earthquake chain demo", sections,
                      {k: summary[k] for k in ("intensity", "motion", "rumble", "timings_s")})
    write_json_atomic(out / "summary.json", summary)
    log(f"done in {time.perf_counter() - t0:.1f} s: open {out / 'report.html'}")
    return summary
