"""Pictures and a small HTML report of the earthquake chain (for people, not only numbers)."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_text_atomic


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, png_path) -> None:
    plt = _plt()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def plot_motion(motion, png_path) -> None:
    """Room acceleration, velocity and displacement (X, Y, Z) over the simulation time."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    t = motion.time_s
    for ax, data, label in zip(axes, (motion.acceleration, motion.velocity, motion.displacement),
                               ("acceleration (m/s²)", "velocity (m/s)", "displacement (m)")):
        for k, (name, colour) in enumerate(zip("XYZ", ("tab:red", "tab:green", "tab:blue"))):
            ax.plot(t, data[:, k], lw=0.6, color=colour, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", ncol=3)
    axes[2].set_xlabel("simulation time (s)")
    i = motion.info
    fig.suptitle(f"Room motion at {i['rate_hz']:g} Hz: intensity {i['achieved_intensity']:.1f} "
                 f"(class {i['achieved_class']}), scale x{i['scale_factor']:.3g}; "
                 f"PGD {i['pgd_m']:.3f} m, ends {i['end_displacement_m'] * 1000:.2g} mm from the origin"
                 + (f"\nstorey {i['storey']} of {i['building']['storeys']}: the floor at intensity "
                    f"{i['floor_intensity']:.1f} (class {i['floor_class']}); the ground at {i['achieved_intensity']:.1f}"
                    if i.get("building") else ""))
    fig.tight_layout()
    _save(fig, png_path)


def plot_rumble(audio: np.ndarray, rate: int, figures: dict, png_path) -> None:
    """Rumble waveform (with the limiter ceiling) and its spectrum."""
    plt = _plt()
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(11, 7))
    step = max(1, len(audio) // 200000)          # plot a decimated envelope: 5.8 M points are too many
    t = np.arange(0, len(audio), step) / rate
    ax0.plot(t, audio[::step], lw=0.4, color="0.25")
    ceiling = figures["parameters"]["limiter_ceiling"]
    for y in (ceiling, -ceiling):
        ax0.axhline(y, color="tab:red", lw=0.8, ls="--")
    ax0.set_ylim(-1.05, 1.05)
    ax0.set_xlabel("time (s)")
    ax0.set_ylabel("sample")
    ax0.set_title(f"loudest 3 s: {figures['loudest_rms_dbfs']:.1f} dBFS RMS, peak {figures['peak_dbfs']:.1f} dBFS "
                  f"(limiter ceiling dashed)")
    n = min(len(audio), 1 << 22)
    seg = audio[:n] * np.hanning(n)
    spec = np.abs(np.fft.rfft(seg)) + 1e-12
    f = np.fft.rfftfreq(n, 1.0 / rate)
    keep = (f > 1) & (f < 200)
    ax1.semilogx(f[keep], 20 * np.log10(spec[keep] / spec[keep].max()), lw=0.6)
    ax1.axvline(figures["parameters"]["highpass_hz"], color="tab:orange", ls="--", label="5 Hz high-pass")
    ax1.axvline(20, color="tab:green", ls="--", label="20 Hz: commonly cited hearing limit")
    ax1.set_xlabel("frequency (Hz)")
    ax1.set_ylabel("relative level (dB)")
    ax1.set_ylim(-80, 3)
    ax1.legend(loc="lower left")
    ax1.grid(alpha=0.3, which="both")
    fig.suptitle(f"Ground rumble (thesis Eq. 3.21) at intensity {figures['intensity']:.2f}")
    fig.tight_layout()
    _save(fig, png_path)


def write_html_report(path, title: str, sections: list[tuple[str, str, list[str]]], data: dict) -> None:
    """A self-contained page: per section a heading, a paragraph and images (paths relative to the page)."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "img{max-width:100%;border:1px solid #ccc;margin:.5em 0}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:.3em .6em;text-align:right}"
             "pre{background:#f4f4f4;padding:1em;overflow:auto}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    for heading, text, images in sections:
        parts.append(f"<h2>{html.escape(heading)}</h2>{text}")
        for img in images:
            parts.append(f"<img src='{html.escape(img)}' alt='{html.escape(heading)}'>")
    parts.append("<h2>Data</h2><pre>" + html.escape(json.dumps(data, indent=2, ensure_ascii=False)) + "</pre>")
    parts.append("</body></html>")
    write_text_atomic(Path(path), "\n".join(parts))
