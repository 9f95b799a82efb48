"""WAV writing and reading for every sound the project makes (48 kHz, atomic)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile

from ..atomic import atomic_path
from ..errors import QuakeError


def write_wav(path, samples: np.ndarray, sample_rate: int, subtype: str = "PCM_16") -> Path:
    """Write mono (N,) or multichannel (N, C) float samples in [-1, 1] to a WAV atomically."""
    x = np.asarray(samples, dtype=np.float32)
    if not np.all(np.isfinite(x)):
        raise QuakeError("refusing to write non-finite audio samples", path)
    if np.max(np.abs(x), initial=0.0) > 1.0:
        raise QuakeError("audio would clip (|sample| > 1); apply a limiter first", path)
    with atomic_path(path) as tmp:
        soundfile.write(str(tmp), x, int(sample_rate), subtype=subtype, format="WAV")
    return Path(path)


def write_mp3(path, samples: np.ndarray, sample_rate: int, *, bitrate_mode: str = "VARIABLE",
              compression: float = 0.4) -> Path:
    """Write float samples in [-1, 1] as MPEG Layer III (libsndfile's LAME encoder), atomically.

    For players and engines that want a compressed file (KHR_audio_emitter's
    base format is audio/mpeg).  ``compression`` 0 (best) .. 1 (smallest).
    """
    x = np.asarray(samples, dtype=np.float32)
    if not np.all(np.isfinite(x)):
        raise QuakeError("refusing to write non-finite audio samples", path)
    with atomic_path(path, suffix=".mp3") as tmp:
        with soundfile.SoundFile(str(tmp), "w", samplerate=int(sample_rate), channels=1 if x.ndim == 1 else x.shape[1],
                                 format="MP3", subtype="MPEG_LAYER_III", compression_level=float(compression),
                                 bitrate_mode=bitrate_mode) as f:
            f.write(x)
    return Path(path)


def read_audio(path) -> tuple[np.ndarray, int]:
    """Read any libsndfile format (WAV, Ogg Vorbis, FLAC) as float32 (N, C) and its rate."""
    try:
        data, rate = soundfile.read(str(path), dtype="float32", always_2d=True)
    except FileNotFoundError:
        raise QuakeError("sound file not found", path) from None
    except Exception as exc:
        raise QuakeError(f"cannot read sound file ({exc})", path) from None
    return data, int(rate)
