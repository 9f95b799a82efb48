"""Render collision sound events and mix them with the ground rumble (thesis 3.6.2, 3.5.2).

Blender 5.0 sound strips have no pitch property (docs/blender-facts.md), so
the events are rendered here: pitch ``p`` means playing the clip ``p`` times
faster (resampling by 1/p with a band-limited polyphase filter, so a clip
pitched up does not alias), then equal-power panning and the event gain.

Timing.  An event's ``time_s`` is when its clip's *attack* (the library
clip's ``onset``, scaled by 1/p) sounds: sample ``round(time_s · rate)``.
The mixer places every event to within one sample of that (the rounding
itself, half a sample; the pitch ratio is a fraction with denominator <= 64,
off by at most 0.05 % and only in the onset offset, less than a sample for
library clips).

Alignment with the simulation.  Sample 0 is motion time 0, which is
simulation frame 0 (the first recorded frame, ``times[0] = 0`` in
:func:`~quake_addon.audio.impacts.detect_impacts`), and frame ``f`` starts at
sample ``frame_to_sample(f, fps) = round(f · rate / fps)`` computed with
exact rational arithmetic (29.97 fps = 30000/1001 included), so no drift
accumulates over a long recording.  An impact's sound therefore starts
within one video frame of the frame where the motion shows it (the detector's
time lies inside the impact's frames, the mixer adds at most one sample).

Mix.  The rumble is mono, centred at unity (both channels equal to it: a
quiet rumble passes unchanged); collision events are added on top
(``collision_gain_db``); a look-ahead peak limiter keeps every sample at or
below ``ceiling_dbfs`` (-1 dBFS).  It only acts where the sum would exceed
the ceiling: the gain is the required ``ceiling/|x|`` (1 elsewhere), its
moving minimum over ``limiter_hold_ms`` (20 ms) centred on each sample, then
the moving average of that over ``limiter_window_ms`` (5 ms).  Each averaged
gain is a mean of minima whose windows all contain the current sample, so it
never exceeds that sample's requirement: no sample passes the ceiling, and
the gain moves in 5 ms ramps held around peaks instead of clicking or
following the waveform.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Sequence

import numpy as np
from scipy import signal
from scipy.ndimage import minimum_filter1d, uniform_filter1d

from ..errors import QuakeError
from .playback import SoundEvent, pan_gains
from .wav import write_wav

MIX_RATE = 48000
PITCH_DENOMINATOR = 64


def _fps_fraction(fps) -> Fraction:
    if isinstance(fps, Fraction):
        return fps
    f = Fraction(fps).limit_denominator(1001000)
    if f <= 0:
        raise QuakeError(f"frame rate must be positive, got {fps!r}", field="frame_rate")
    return f


def frame_to_sample(frame: int, frame_rate, rate: int = MIX_RATE) -> int:
    """First sample of simulation frame ``frame`` (frame 0 = sample 0), exact: round(f·rate/fps)."""
    x = Fraction(int(frame)) * int(rate) / _fps_fraction(frame_rate)
    return int(math.floor(x + Fraction(1, 2)))


def sample_to_frame(sample: int, frame_rate, rate: int = MIX_RATE) -> int:
    """The frame a sample falls in (inverse of :func:`frame_to_sample`, to the nearest frame)."""
    x = Fraction(int(sample)) * _fps_fraction(frame_rate) / int(rate)
    return int(math.floor(x + Fraction(1, 2)))


def pitch_ratio(pitch: float) -> Fraction:
    """The rational playback speed used for ``pitch`` (denominator <= 64)."""
    if not (pitch > 0 and math.isfinite(pitch)):
        raise QuakeError(f"pitch must be positive and finite, got {pitch!r}", field="pitch")
    return Fraction(pitch).limit_denominator(PITCH_DENOMINATOR)


def pitch_shift(x: np.ndarray, pitch: float) -> np.ndarray:
    """Play ``x`` ``pitch`` times faster: resample by 1/pitch (polyphase, anti-aliased)."""
    r = pitch_ratio(pitch)
    if r == 1:
        return np.asarray(x, dtype=np.float64)
    # Output rate / input rate = 1/r = den/num: upsample by den, downsample by num.
    return signal.resample_poly(np.asarray(x, dtype=np.float64), r.denominator, r.numerator)


@dataclass
class RenderReport:
    events: int = 0
    rendered: int = 0
    outside: int = 0          # events entirely after the end (or before the start)
    truncated: int = 0        # events cut at the start or end
    peak: float = 0.0         # peak |sample| of the collision bus

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def render_events(events: Sequence[SoundEvent], library, duration_s: float, rate: int = MIX_RATE,
                  report: RenderReport | None = None) -> np.ndarray:
    """Stereo (N, 2) float64 collision track, N = round(duration_s·rate).

    Each event's clip is pitch-shifted, scaled by ``gain``, panned (equal
    power) and added so that its attack lands on sample round(time_s·rate).
    """
    if rate != library.rate:
        raise QuakeError(f"library rate {library.rate} Hz differs from the mix rate {rate} Hz")
    n = int(round(float(duration_s) * rate))
    if n < 0:
        raise QuakeError(f"duration must be >= 0, got {duration_s!r}", field="duration_s")
    out = np.zeros((n, 2))
    rep = report if report is not None else RenderReport()
    cache: dict[tuple[str, Fraction], np.ndarray] = {}
    for ev in events:
        rep.events += 1
        clip = library.clip(ev.clip_id)
        r = pitch_ratio(ev.pitch)
        key = (ev.clip_id, r)
        y = cache.get(key)
        if y is None:
            y = cache[key] = pitch_shift(clip.audio, float(r))
        onset_out = int(round(clip.onset / float(r)))
        start = int(round(ev.time_s * rate)) - onset_out
        a, b = max(start, 0), min(start + y.size, n)
        if b <= a:
            rep.outside += 1
            continue
        if a != start or b != start + y.size:
            rep.truncated += 1
        gl, gr = pan_gains(ev.pan)
        seg = y[a - start: b - start] * ev.gain
        out[a:b, 0] += seg * gl
        out[a:b, 1] += seg * gr
        rep.rendered += 1
    rep.peak = float(np.max(np.abs(out))) if out.size else 0.0
    return out


def peak_limit(x: np.ndarray, ceiling: float, rate: int = MIX_RATE, window_ms: float = 5.0,
               hold_ms: float = 20.0) -> tuple[np.ndarray, float]:
    """Look-ahead peak limiter (see the module docstring); returns output and the fraction of
    samples whose gain was reduced."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x.copy(), 0.0
    peak = np.max(np.abs(x), axis=1) if x.ndim == 2 else np.abs(x)
    if peak.max() <= ceiling:
        return x.copy(), 0.0       # nothing to do: bit-exact pass-through
    need = np.minimum(1.0, ceiling / np.maximum(peak, 1e-300))
    w = max(1, int(round(window_ms * 1e-3 * rate)) | 1)     # odd: centred windows
    hw = max(w, int(round(hold_ms * 1e-3 * rate)) | 1)
    held = minimum_filter1d(need, size=hw, mode="nearest")
    # The average over a (ramp) window of minima over centred (hold) windows at least as
    # wide: every minimum's window contains the centre sample, so gain <= need everywhere.
    gain = uniform_filter1d(held, size=w, mode="nearest")
    gain = np.minimum(gain, need)   # guard against float rounding in the running mean
    y = x * (gain[:, None] if x.ndim == 2 else gain)
    return y, float(np.mean(gain < 1.0))


def mix(rumble_mono: np.ndarray | None, collisions_stereo: np.ndarray | None, rate: int = MIX_RATE,
        frame_rate=None, n_frames: int | None = None, collision_gain_db: float = 0.0,
        ceiling_dbfs: float = -1.0, limiter_window_ms: float = 5.0, limiter_hold_ms: float = 20.0,
        figures: dict | None = None) -> np.ndarray:
    """(N, 2) float32 mix: rumble centred at unity + collisions, limited to ``ceiling_dbfs``.

    Both inputs start at sample 0 = frame 0.  N is the longer input, or exactly
    ``frame_to_sample(n_frames, frame_rate)`` when ``n_frames`` is given
    (shorter inputs are zero-padded, longer ones cut).
    """
    parts = []
    if rumble_mono is not None:
        r = np.asarray(rumble_mono, dtype=np.float64)
        if r.ndim != 1:
            raise QuakeError(f"rumble must be mono (N,), got shape {r.shape}", field="rumble")
        parts.append(np.repeat(r[:, None], 2, axis=1))
    if collisions_stereo is not None:
        c = np.asarray(collisions_stereo, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 2:
            raise QuakeError(f"collisions must be stereo (N, 2), got shape {c.shape}", field="collisions")
        parts.append(c * 10 ** (collision_gain_db / 20.0))
    if n_frames is not None:
        if frame_rate is None:
            raise QuakeError("n_frames needs frame_rate", field="frame_rate")
        n = frame_to_sample(n_frames, frame_rate, rate)
    else:
        n = max((p.shape[0] for p in parts), default=0)
    out = np.zeros((n, 2))
    for p in parts:
        m = min(n, p.shape[0])
        out[:m] += p[:m]
    if not np.all(np.isfinite(out)):
        raise QuakeError("mix contains non-finite samples")
    ceiling = 10 ** (ceiling_dbfs / 20.0)
    pre_peak = float(np.max(np.abs(out))) if out.size else 0.0
    out, limited = peak_limit(out, ceiling, rate, limiter_window_ms, limiter_hold_ms)
    # float32 rounding must not step over the ceiling either.
    out32 = out.astype(np.float32)
    over = np.abs(out32) > np.float32(ceiling)
    if over.any():
        out32[over] = np.sign(out32[over]) * np.nextafter(np.float32(ceiling), np.float32(0))
    if figures is not None:
        figures.update({
            "samples": int(n), "rate": int(rate), "duration_s": n / rate,
            "pre_limiter_peak_dbfs": _dbfs(pre_peak),
            "peak_dbfs": _dbfs(float(np.max(np.abs(out32))) if n else 0.0),
            "ceiling_dbfs": ceiling_dbfs, "limited_fraction": limited,
        })
    return out32


def _dbfs(x: float):
    return float(20 * math.log10(x)) if x > 0 else None


def write_mix(path, rumble_mono: np.ndarray | None, events: Sequence[SoundEvent], library,
              frame_rate, n_frames: int | None = None, duration_s: float | None = None,
              rate: int = MIX_RATE, plan_report: dict | None = None, **mix_kwargs) -> dict:
    """Render, mix and write a 48 kHz stereo 16-bit WAV (atomically); returns the figures.

    Length: exactly ``n_frames`` simulation frames if given, else ``duration_s``,
    else the rumble's length.
    """
    if n_frames is not None:
        n = frame_to_sample(n_frames, frame_rate, rate)
    elif duration_s is not None:
        n = int(round(duration_s * rate))
    elif rumble_mono is not None:
        n = len(rumble_mono)
    else:
        raise QuakeError("write_mix needs n_frames, duration_s or a rumble to know its length")
    rep = RenderReport()
    coll = render_events(events, library, n / rate, rate, rep)
    figures: dict = {}
    out = mix(rumble_mono, coll, rate, frame_rate, None, figures=figures, **mix_kwargs)
    if out.shape[0] != n:   # the rumble was longer or shorter than the frames: fit it
        fit = np.zeros((n, 2), dtype=np.float32)
        m = min(n, out.shape[0])
        fit[:m] = out[:m]
        out = fit
        figures["samples"] = n
        figures["duration_s"] = n / rate
    write_wav(path, out, rate, subtype="PCM_16")
    figures["collisions"] = rep.as_dict()
    figures["collisions"]["peak_dbfs"] = _dbfs(rep.peak)
    if plan_report is not None:
        figures["plan"] = plan_report
    figures["path"] = str(path)
    figures["frame_rate"] = float(_fps_fraction(frame_rate))
    return figures
