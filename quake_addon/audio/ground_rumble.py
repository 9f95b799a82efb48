"""Ground-shaking ("rumble") sound from an acceleration record (thesis 3.5.2, Eq. 3.21).

Physical approach of the thesis, without artificial harmonics: the sound is
proportional to the sum of the three displacement components,

    s(t) ∝ sum_i ∫∫ a_i dt dt,

computed in the frequency domain with the gain ``G(ω) = -1/ω²`` (DC set to 0),
followed by a 5 Hz high-pass (``highpass_hz``; a zero-phase Butterworth
magnitude ``1/sqrt(1 + (f_c/f)^(2n))``, ``highpass_order`` n = 4) that removes
the large inaudible part, then resampling to 48 kHz (``sample_rate``).

Loudness is set on purpose (the thesis' participants often did not hear the
rumble).  Gain law: the RMS level of the loudest ``loudness_window_s`` (3 s)
is set to

    L(I) = reference_dbfs + db_per_intensity * (I - reference_intensity)
         = -16 dBFS + 3.5 dB * (I - 4),

where I is the JMA intensity of the same (windowed, scaled) acceleration, and
clamped to [``min_dbfs``, ``max_dbfs``] = [-40, -6] dBFS.  One intensity unit is
a factor 10^0.5 in acceleration (10 dB), so 3.5 dB per unit compresses the
physical range into the playable one.  Most of the rumble's energy lies at
5-20 Hz, which people barely hear; what they hear is its 20-50 Hz part, about
28 dB below the total.  On headphones whose full scale is 100 dB SPL (the
thesis' ATH-ANC9), an intensity-4 record plays at -16 dBFS (84 dB SPL) with its
audible band near 56 dB SPL, above the hearing threshold there (about 45-60 dB
SPL at 30-50 Hz, ISO 226); intensity 7 plays at -6 dBFS.
Peaks above ``limiter_threshold`` are rounded off by a soft (tanh) limiter whose
output never exceeds ``limiter_ceiling`` (-1 dBFS), so nothing clips.  Short
fades (``fade_s``) avoid clicks at the ends.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import signal

from ..seismic.jma_intensity import compute_intensity_array
from ..seismic.record import GAL


@dataclass
class RumbleParameters:
    highpass_hz: float = 5.0
    highpass_order: int = 4
    sample_rate: int = 48000
    reference_intensity: float = 4.0
    reference_dbfs: float = -16.0
    db_per_intensity: float = 3.5
    min_dbfs: float = -40.0
    max_dbfs: float = -6.0
    loudness_window_s: float = 3.0
    limiter_threshold: float = 0.5
    limiter_ceiling: float = 10 ** (-1.0 / 20.0)
    fade_s: float = 0.05


def _filter_centred(x: np.ndarray, dt: float, gain_of_f) -> np.ndarray:
    """Apply a real frequency-domain gain (a function of f > 0; DC is set to 0) along axis 0.

    The signal sits in the middle of a zero-padded frame at least four times
    its length, so whatever the DFT's periodicity wraps around lands far from it.
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    nfft = 1 << int(math.ceil(math.log2(max(4 * n, 2))))
    front = (nfft - n) // 2
    padded = np.zeros((nfft,) + x.shape[1:])
    padded[front:front + n] = x
    spec = np.fft.rfft(padded, axis=0)
    f = np.fft.rfftfreq(nfft, dt)
    gain = np.zeros_like(f)
    gain[1:] = gain_of_f(f[1:])
    shape = (-1,) + (1,) * (x.ndim - 1)
    return np.fft.irfft(spec * gain.reshape(shape), n=nfft, axis=0)[front:front + n]


def double_integrate_fd(acc: np.ndarray, dt: float, highpass_hz: float | None = None,
                        highpass_order: int = 4) -> np.ndarray:
    """Displacement of each column by the frequency-domain gain -1/ω² (DC set to 0).

    A finite record that does not end exactly at rest integrates, in the DFT's
    periodic world, to a sawtooth whose jump sits at the frame boundary.  The
    record is therefore placed in the middle of a zero-padded frame four times
    its length, so the jump lies far from it; the optional zero-phase high-pass
    (applied in the same frame, before cropping) then removes the sawtooth's
    slow ramp, and the jump's short transient never reaches the record.
    """
    def gain(f):
        g = -1.0 / (2.0 * np.pi * f) ** 2
        if highpass_hz is not None:
            g = g * _butterworth_highpass_magnitude(f, highpass_hz, highpass_order)
        return g
    return _filter_centred(acc, dt, gain)


def _butterworth_highpass_magnitude(f: np.ndarray, cutoff_hz: float, order: int) -> np.ndarray:
    return 1.0 / np.sqrt(1.0 + (cutoff_hz / f) ** (2 * order))


def highpass_fd(x: np.ndarray, dt: float, cutoff_hz: float, order: int) -> np.ndarray:
    """Zero-phase Butterworth high-pass applied as a magnitude in the frequency domain."""
    return _filter_centred(x, dt, lambda f: _butterworth_highpass_magnitude(f, cutoff_hz, order))


def rumble_signal(acc_xyz: np.ndarray, dt: float, params: RumbleParameters | None = None) -> np.ndarray:
    """Unscaled rumble at the record's rate: summed displacement, high-passed (Eq. 3.21)."""
    p = params or RumbleParameters()
    acc = np.asarray(acc_xyz, dtype=np.float64).sum(axis=1)   # the transforms are linear: sum first
    return double_integrate_fd(acc, dt, p.highpass_hz, p.highpass_order)


#: First stage of the upsampling: a proper polyphase FIR up to this rate, then
#: linear interpolation, whose images (around multiples of 4 kHz) lie >= 70 dB
#: below a signal that has nothing above 50-100 Hz.
INTERMEDIATE_RATE = 4000


def upsample_audio(x: np.ndarray, rate_in: float, rate_out: int) -> np.ndarray:
    """Band-limited upsampling to ``rate_out`` (fast for the 480x of 100 Hz -> 48 kHz)."""
    from fractions import Fraction
    n_out = int(round(len(x) * rate_out / rate_in))
    mid = INTERMEDIATE_RATE if rate_in < INTERMEDIATE_RATE < rate_out else rate_out
    ratio = Fraction(mid / rate_in).limit_denominator(10000)
    y = signal.resample_poly(x, ratio.numerator, ratio.denominator)
    if mid == rate_out:
        return y[:n_out]
    t_mid = np.arange(len(y)) / mid
    return np.interp(np.arange(n_out) / rate_out, t_mid, y)


def loudest_rms(x: np.ndarray, rate: float, window_s: float) -> float:
    w = max(1, min(len(x), int(round(window_s * rate))))
    c = np.concatenate([[0.0], np.cumsum(x * x)])
    return float(math.sqrt(max(np.max(c[w:] - c[:-w]) / w, 0.0)))


def soft_limit(x: np.ndarray, threshold: float, ceiling: float) -> np.ndarray:
    """Identity below ``threshold``; above it a tanh curve with slope 1 there, tending to ``ceiling``."""
    mag = np.abs(x)
    over = mag > threshold
    out = x.copy()
    span = ceiling - threshold
    out[over] = np.sign(x[over]) * (threshold + span * np.tanh((mag[over] - threshold) / span))
    return out


def target_dbfs(intensity: float, p: RumbleParameters) -> float:
    level = p.reference_dbfs + p.db_per_intensity * (intensity - p.reference_intensity)
    return float(min(max(level, p.min_dbfs), p.max_dbfs))


def make_rumble(acc_xyz: np.ndarray, dt: float, params: RumbleParameters | None = None,
                intensity: float | None = None) -> tuple[np.ndarray, dict]:
    """Rumble samples (float32 in [-1, 1], ``sample_rate``) and a dict of figures.

    ``acc_xyz``: (N, 3) room acceleration in m/s^2 at interval ``dt`` — pass the
    same windowed and scaled acceleration the simulation uses, so sound and
    motion line up sample for sample (sample 0 = motion time 0).
    ``intensity``: the JMA intensity driving the gain law (computed if None).
    """
    p = params or RumbleParameters()
    if intensity is None:
        intensity = compute_intensity_array(np.asarray(acc_xyz) / GAL, dt).intensity_raw
    s = rumble_signal(acc_xyz, dt, p)
    src_rate = 1.0 / dt
    # Levels are measured at the record's rate: band-limited resampling keeps them.
    level = loudest_rms(s, src_rate, p.loudness_window_s)
    goal_db = target_dbfs(float(intensity), p) if math.isfinite(intensity) else p.min_dbfs
    gain = (10 ** (goal_db / 20.0)) / level if level > 0 else 0.0
    audible_rms = loudest_rms(highpass_fd(s * gain, dt, 20.0, 4), src_rate, p.loudness_window_s)
    audio = upsample_audio(s * gain, src_rate, p.sample_rate)
    audio = soft_limit(audio, p.limiter_threshold, p.limiter_ceiling)
    fade = min(int(p.fade_s * p.sample_rate), len(audio) // 2)
    if fade > 0:
        ramp = 0.5 * (1 - np.cos(np.pi * np.arange(fade) / fade))
        audio[:fade] *= ramp
        audio[len(audio) - fade:] *= ramp[::-1]
    figures = {
        "intensity": float(intensity),
        "gain": float(gain),
        "target_loudest_rms_dbfs": goal_db,
        "loudest_rms_dbfs": _dbfs(loudest_rms(audio, p.sample_rate, p.loudness_window_s)),
        "peak_dbfs": _dbfs(float(np.max(np.abs(audio))) if len(audio) else 0.0),
        "audible_band_loudest_rms_dbfs": _dbfs(audible_rms),
        "limited_fraction": float(np.mean(np.abs(audio) > p.limiter_threshold)) if len(audio) else 0.0,
        "sample_rate": p.sample_rate,
        "duration_s": len(audio) / p.sample_rate,
        "parameters": asdict(p),
    }
    return audio.astype(np.float32), figures


def _dbfs(x: float) -> float | None:
    """Level in dBFS; None for silence (JSON has no -inf)."""
    return float(20 * math.log10(x)) if x > 0 else None


def rumble_from_record(record, motion_params, params: RumbleParameters | None = None) -> tuple[np.ndarray, dict]:
    """Rumble for the same window, scale and axes as :func:`~quake_addon.seismic.motion.make_motion`.

    The acceleration is baseline-corrected first (at the record's own rate, so
    the content up to its Nyquist frequency is kept) and tapered again: its
    displacement then starts and ends at rest, and the frequency-domain double
    integration has no step at the window ends to turn into a click.
    """
    from ..seismic.motion import baseline_correct, cosine_taper, prepare_window

    prep = prepare_window(record, motion_params)
    acc, _, _ = baseline_correct(prep.acc_xyz, prep.dt, motion_params.baseline_highpass_hz,
                                 int(motion_params.baseline_highpass_order),
                                 int(motion_params.baseline_poly_degree))
    # The correction leaves a tiny step (~0.03 gal) at the window ends; taper it away
    # again, or the 5 Hz high-pass turns it into a click at the end.
    ramp = max(1, int(round(max(motion_params.taper_s, 0.5) / prep.dt)))
    acc = acc * cosine_taper(acc.shape[0], ramp)[:, None]
    intensity = prep.target_intensity if prep.target_intensity is not None else prep.window_intensity_raw
    # up in a building the room shakes with its floor: the rumble's level follows the floor's
    # intensity (the ground's plus the building's amplification; 0 on the ground)
    intensity += prep.floor_amplification
    audio, figures = make_rumble(acc, prep.dt, params, intensity)
    figures.update({
        "record": record.describe(),
        "scale_factor": prep.scale_factor,
        "window_start_s": prep.start_s,
        "target_intensity": prep.target_intensity,
    })
    return audio, figures
