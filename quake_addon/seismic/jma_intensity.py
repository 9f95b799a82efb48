"""JMA instrumental seismic intensity (Japan Meteorological Agency, 1996).

The thesis (4.2.1, Table 4.4) chooses and describes its earthquake sessions by
this intensity; the system uses it to report a record's strength and to scale
records to a requested intensity (``motion.py``).

Method (JMA, "計測震度の算出方法"):

1. Fourier transform each of the three acceleration components (gal).
2. Multiply the spectra by three filters, with f in Hz:
   - period effect  ``F1(f) = sqrt(1 / f)``
   - high cut       ``F2(f) = (1 + 0.694 y^2 + 0.241 y^4 + 0.0557 y^6 + 0.009664 y^8
     + 0.00134 y^10 + 0.000155 y^12)^(-1/2)``, ``y = f / 10 Hz``
   - low cut        ``F3(f) = sqrt(1 - exp(-(f / 0.5 Hz)^3))``
3. Inverse transform and take the vector sum ``|a(t)|`` of the three filtered
   components.
4. Find the level ``a`` that ``|a(t)|`` reaches or exceeds for a total of
   0.3 s (30 samples at 100 Hz: the 30th largest value).
5. ``I = 2 log10(a) + 0.94``.
6. Report ``I`` rounded at the third decimal, then cut to one decimal
   (JMA: "小数第3位を四捨五入し、小数第2位を切り捨て").
7. Class: 0 (< 0.5), 1, 2, 3, 4 (< 4.5), 5- (5弱, < 5.0), 5+ (5強, < 5.5),
   6- (6弱, < 6.0), 6+ (6強, < 6.5), 7 (>= 6.5).

Parameters are named module constants and keyword arguments.  Check:
JMA's own worked example (Yonago, 2000 Tottori-ken Seibu) gives
a = 127.85 gal and I = 5.1; the tests reproduce it within 0.1 %.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from .record import GAL, QuakeRecord

HIGH_CUT_HZ = 10.0
LOW_CUT_HZ = 0.5
EXCEEDANCE_DURATION_S = 0.3
INTENSITY_OFFSET = 0.94

#: (lower bound in tenths of intensity, class name, Japanese name)
CLASS_BOUNDS = (
    (None, "0", "0"),
    (5, "1", "1"),
    (15, "2", "2"),
    (25, "3", "3"),
    (35, "4", "4"),
    (45, "5-", "5弱"),
    (50, "5+", "5強"),
    (55, "6-", "6弱"),
    (60, "6+", "6強"),
    (65, "7", "7"),
)
CLASS_NAMES = tuple(c[1] for c in CLASS_BOUNDS)
#: What people notice indoors at each class, in JMA's own English wording ("Tables explaining the JMA
#: Seismic Intensity Scale", Japan Meteorological Agency, 2009 revision: human perception and behaviour,
#: indoor situation), for the pages people read (the hazard sheet) next to the numbers.
JMA_INDOOR_WORDING = {
    "0": "Imperceptible to people, but recorded by seismometers.",
    "1": "Felt slightly by some people keeping quiet in buildings.",
    "2": "Felt by many people keeping quiet in buildings. Hanging objects such as lamps swing slightly.",
    "3": "Felt by most people in buildings. Dishes in cupboards may rattle occasionally.",
    "4": "Most people are startled. Hanging objects such as lamps swing significantly, and dishes in "
         "cupboards rattle. Unstable ornaments may fall.",
    "5-": "Many people are frightened and feel the need to hold onto something stable. Dishes in cupboards "
          "and items on bookshelves may fall. Unsecured furniture may move.",
    "5+": "Many people find it difficult to walk without holding onto something stable. Dishes in cupboards "
          "and items on bookshelves are more likely to fall. Unsecured furniture may occasionally topple over.",
    "6-": "It is difficult to remain standing. Many unsecured furniture items may move and may topple over. "
          "Doors may become wedged shut.",
    "6+": "It is impossible to remain standing or move without crawling. People may be thrown through the air. "
          "Most unsecured furniture items move and are more likely to topple over.",
    "7": "Most unsecured furniture items move and topple over, or may even be thrown through the air.",
}
_JAPANESE_TO_CLASS = {c[2]: c[1] for c in CLASS_BOUNDS}
_JAPANESE_TO_CLASS.update({"5弱": "5-", "5強": "5+", "6弱": "6-", "6強": "6+",
                           "5 lower": "5-", "5 upper": "5+", "6 lower": "6-", "6 upper": "6+"})


def jma_filter_gain(freq_hz: np.ndarray, high_cut_hz: float = HIGH_CUT_HZ,
                    low_cut_hz: float = LOW_CUT_HZ) -> np.ndarray:
    """Gain of the combined JMA filter F1*F2*F3 at the given frequencies (0 at f = 0)."""
    f = np.asarray(freq_hz, dtype=np.float64)
    gain = np.zeros_like(f)
    pos = f > 0
    fp = f[pos]
    y = fp / high_cut_hz
    y2 = y * y
    high_cut = 1.0 / np.sqrt(1.0 + y2 * (0.694 + y2 * (0.241 + y2 * (0.0557 + y2 * (
        0.009664 + y2 * (0.00134 + y2 * 0.000155))))))
    low_cut = np.sqrt(1.0 - np.exp(-(fp / low_cut_hz) ** 3))
    gain[pos] = np.sqrt(1.0 / fp) * high_cut * low_cut
    return gain


def round_jma(intensity_raw: float) -> float:
    """JMA's reporting rule: round at the third decimal, then cut to one decimal."""
    # round half up at the 3rd decimal; round(.., 9) first so 5.195 (stored as 5.19499..) counts as 5.195
    hundredths = math.floor(round(intensity_raw * 100.0, 9) + 0.5)
    return (hundredths // 10) / 10.0                         # cut (floor) the 2nd decimal


def intensity_class(intensity: float) -> str:
    """Class name ('0' .. '7', with '5-', '5+', '6-', '6+') of a reported intensity."""
    tenths = math.floor(round(intensity * 10.0, 6))
    name = CLASS_NAMES[0]
    for bound, cls, _ in CLASS_BOUNDS[1:]:
        if tenths >= bound:
            name = cls
    return name


def class_japanese(cls: str) -> str:
    for _, c, jp in CLASS_BOUNDS:
        if c == cls:
            return jp
    raise UsageError(f"unknown intensity class {cls!r}")


def class_range(cls: str) -> tuple[float, float]:
    """Intensity interval [low, high) of a class; the open ends are -inf / +inf."""
    cls = normalise_class(cls)
    bounds = [b for b, _, _ in CLASS_BOUNDS]
    i = CLASS_NAMES.index(cls)
    low = -math.inf if bounds[i] is None else bounds[i] / 10.0
    high = math.inf if i + 1 == len(bounds) else bounds[i + 1] / 10.0
    return low, high


def normalise_class(text: str) -> str:
    """Accept '6-', '6 lower', '6弱', '5+' ... and return the canonical class name."""
    t = str(text).strip()
    if t in CLASS_NAMES:
        return t
    if t in _JAPANESE_TO_CLASS:
        return _JAPANESE_TO_CLASS[t]
    raise UsageError(f"unknown JMA intensity class {text!r} (expected one of {', '.join(CLASS_NAMES)}, "
                     "or 5弱/5強/6弱/6強)")


#: Intensity aimed at for a class target: the middle of its interval; the open
#: classes 0 and 7 get a point 0.25 inside their bound.
def class_target(cls: str) -> float:
    low, high = class_range(cls)
    if math.isinf(low):
        return high - 0.25
    if math.isinf(high):
        return low + 0.25
    return 0.5 * (low + high)


@dataclass(frozen=True)
class IntensityResult:
    """Outcome of the JMA computation for one record."""

    intensity: float          # reported one-decimal value
    intensity_raw: float      # 2 log10(a) + 0.94, unrounded
    jma_class: str            # '0' .. '7'
    a_gal: float              # level exceeded for 0.3 s in total (gal)
    pga_gal: dict             # peak |a| per component (NS, EW, UD) and of the vector sum, demeaned raw record
    duration_s: float
    sampling_rate_hz: float
    filtered_vector_sum_gal: np.ndarray  # |a(t)| after the filters (gal), for plots

    def to_json(self) -> dict:
        return {
            "intensity": self.intensity,
            "intensity_raw": round(self.intensity_raw, 6),
            "class": self.jma_class,
            "class_japanese": class_japanese(self.jma_class),
            "a_gal": round(self.a_gal, 6),
            "pga_gal": {k: round(v, 6) for k, v in self.pga_gal.items()},
            "duration_s": self.duration_s,
            "sampling_rate_hz": self.sampling_rate_hz,
        }


def filtered_components(acc_gal: np.ndarray, dt: float, high_cut_hz: float = HIGH_CUT_HZ,
                        low_cut_hz: float = LOW_CUT_HZ) -> np.ndarray:
    """Apply the JMA filter to each column of an (N, 3) acceleration array (gal).

    The record is zero-padded to at least twice its length (next power of two)
    so that the filter's long low-frequency response does not wrap around.
    """
    acc = np.asarray(acc_gal, dtype=np.float64)
    n = acc.shape[0]
    nfft = 1 << int(math.ceil(math.log2(max(2 * n, 2))))
    spectrum = np.fft.rfft(acc, n=nfft, axis=0)
    gain = jma_filter_gain(np.fft.rfftfreq(nfft, dt), high_cut_hz, low_cut_hz)
    return np.fft.irfft(spectrum * gain[:, None], n=nfft, axis=0)[:n]


def level_exceeded_for(values: np.ndarray, dt: float, duration_s: float = EXCEEDANCE_DURATION_S) -> float:
    """Largest level that ``values`` reach or exceed for ``duration_s`` in total.

    With k = round(duration_s / dt) samples, this is the k-th largest value.
    """
    k = max(1, int(round(duration_s / dt)))
    if k > len(values):
        raise UsageError(f"record shorter than the {duration_s} s exceedance duration")
    return float(np.partition(values, len(values) - k)[len(values) - k])


def compute_intensity_array(acc_gal: np.ndarray, dt: float, *, high_cut_hz: float = HIGH_CUT_HZ,
                            low_cut_hz: float = LOW_CUT_HZ,
                            exceedance_duration_s: float = EXCEEDANCE_DURATION_S) -> IntensityResult:
    """JMA intensity of an (N, 3) array of acceleration in gal (columns NS, EW, UD)."""
    acc = np.asarray(acc_gal, dtype=np.float64)
    filtered = filtered_components(acc, dt, high_cut_hz, low_cut_hz)
    vector_sum = np.sqrt(np.einsum("ij,ij->i", filtered, filtered))
    a = level_exceeded_for(vector_sum, dt, exceedance_duration_s)
    raw = 2.0 * math.log10(a) + INTENSITY_OFFSET if a > 0 else -math.inf
    reported = round_jma(raw) if math.isfinite(raw) else -math.inf
    demeaned = acc - acc.mean(axis=0)
    pga = {name: float(np.max(np.abs(demeaned[:, i]))) for i, name in enumerate(("NS", "EW", "UD"))}
    pga["vector"] = float(np.max(np.sqrt(np.einsum("ij,ij->i", demeaned, demeaned))))
    return IntensityResult(
        intensity=reported, intensity_raw=raw,
        jma_class=intensity_class(reported) if math.isfinite(reported) else "0",
        a_gal=a, pga_gal=pga, duration_s=acc.shape[0] * dt, sampling_rate_hz=1.0 / dt,
        filtered_vector_sum_gal=vector_sum)


def compute_intensity(record: QuakeRecord, **parameters) -> IntensityResult:
    """JMA intensity of a record (see module docstring for the method)."""
    return compute_intensity_array(record.stacked() / GAL, record.dt, **parameters)


def plot_intensity(record: QuakeRecord, result: IntensityResult, png_path, long_period=None) -> None:
    """Three components, the filtered vector sum with the level a, and the intensity, as a PNG;
    with ``long_period`` (:class:`~.response_spectrum.LongPeriodResult`) also the absolute velocity
    response spectrum with JMA's long-period class bounds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_path

    t = record.times
    if long_period is None:
        fig, axes = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    else:
        fig = plt.figure(figsize=(11, 12))
        grid = fig.add_gridspec(5, 1, height_ratios=[1, 1, 1, 1, 1.3])
        axes = [fig.add_subplot(grid[0])]
        axes += [fig.add_subplot(grid[k], sharex=axes[0]) for k in (1, 2, 3)]
    for ax, name, data in zip(axes[:3], ("NS", "EW", "UD"), (record.ns, record.ew, record.ud)):
        ax.plot(t, data / GAL, lw=0.6, color="0.2")
        ax.set_ylabel(f"{name} (gal)")
        ax.text(0.01, 0.85, f"PGA {result.pga_gal[name]:.1f} gal", transform=ax.transAxes)
        ax.grid(alpha=0.3)
    ax = axes[3]
    ax.plot(t, result.filtered_vector_sum_gal, lw=0.6, color="tab:blue", label="filtered vector sum |a(t)|")
    ax.axhline(result.a_gal, color="tab:red", lw=1.0,
               label=f"a = {result.a_gal:.2f} gal (exceeded for 0.3 s)")
    ax.set_ylabel("filtered (gal)")
    ax.set_xlabel("time from record start (s)")
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    if long_period is not None:
        from .response_spectrum import CLASS_BOUNDS_CM_S
        ax = fig.add_subplot(grid[4])
        ax.plot(long_period.periods_s, long_period.sva_cm_s, "o-", color="tab:purple", ms=3,
                label="absolute velocity response Sva (5 %, horizontal vector)")
        for k, bound in enumerate(CLASS_BOUNDS_CM_S, start=1):
            ax.axhline(bound, color="0.6", lw=0.8, ls="--")
            ax.text(long_period.periods_s[-1], bound, f" class {k}", va="bottom", ha="right", fontsize=8)
        ax.set_xlabel("natural period (s)")
        ax.set_ylabel("Sva (cm/s)")
        ax.set_title(f"long-period ground motion class {long_period.long_period_class}: max Sva "
                     f"{long_period.max_sva_cm_s:.1f} cm/s at {long_period.period_at_max_s:.1f} s", fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    title = record.station_code or (record.source_files[0] if record.source_files else "record")
    fig.suptitle(f"{title}: JMA instrumental intensity {result.intensity:.1f} "
                 f"(class {result.jma_class}; raw {result.intensity_raw:.3f})")  # DejaVu has no CJK glyphs
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
