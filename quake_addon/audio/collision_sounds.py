"""Collision sound extraction from recorded clips (thesis 3.4, Eqs. 3.19-3.20).

Recorded clips ("hit", "drop", "place" sounds) contain one or more collisions
and silent gaps.  The thesis' heuristic splits them into individual collision
sounds:

* level ``L = |s| * b`` with ``b`` a box of width ``alpha`` = ``smoothing_ms``
  (10 ms), i.e. ``L(t)`` is the mean of ``|s|`` over ``[t - alpha, t]`` (the
  convolution with a box on ``[0, alpha]`` is a *trailing* mean);
* regions where ``L > peak_level`` (0.5) contain collision peaks;
* from each peak region, ``L`` is searched backward and forward until it falls
  below ``silence_level`` (0.01, "inaudible"); the span between is one sound.

Normalisation (what "0.5" and "0.01" are relative to).  The thesis takes
``s`` in [-1, 1] and absolute thresholds.  Real clips are mastered at any
level (the bundled ones reach L = 0.03 ... 0.54), so absolute thresholds
would find nothing in most of them.  Here the *clip* is divided by the
maximum of its level, ``s_n = s / max(L)``: the loudest 10 ms of the clip
has mean absolute amplitude 1, the peak threshold is 6 dB and the silence
threshold 40 dB below that.  (Only the thresholds use ``s_n``; the hits keep
the clip's own scale for their ``peak``/``rms`` figures.)  A clip whose
level never exceeds ``absolute_floor`` (1e-5, -100 dBFS) is silence: no hits.

Cut points, exactly: going backward from a peak region, the first index
``i`` with ``L[i] < silence_level`` has a quiet trailing window
``[i - w + 1, i]`` (w = window in samples); the hit starts at that window's
first sample, ``start = i - w + 1``, so the whole quiet window (and not a
few ms of the attack) is kept.  Going forward, the first ``j`` with
``L[j] < silence_level`` ends the hit: ``end = j + 1`` (exclusive), again
keeping the quiet window ``[j - w + 1, j]``.  Hence
``L[start + w - 1] < silence_level <= L[start + w]`` and
``L[end - 1] < silence_level <= L[end - 2]`` unless the cut is clamped to a
clip edge.  Peak regions whose searches meet without silence in between are
one sound.  ``onset`` is the attack, which the mixer puts on the impact time
(rather than the quiet lead-in): the first sample at or after the level
crossing (``start + w``, or the clip's start if it starts loud) whose
magnitude reaches ``attack_fraction`` (10 %) of the hit's peak — some clips
have a soft lead-in (a whoosh, scraping) of up to 15 ms before the
transient that should coincide with the visible impact.

Edges: each extracted sound gets a raised-cosine fade of ``fade_ms``
(2 ms) at both ends.  Where the cut lies in silence it changes nothing
audible; where a clip is clamped at its edge (several bundled clips start or
end loud) it removes the step that would click.

The library (:class:`SoundLibrary`) holds every hit as mono float32 at
48 kHz, scaled so its peak |sample| is 1 (a playback gain is then the peak
amplitude of the played sound), with features (peak, RMS, spectral
centroid, duration) for choosing sounds that match an object
(:mod:`.playback`).  It is saved as a folder of WAVs plus ``library.json``;
the JSON names content-hashed WAV files and is written last, atomically, so a
reader sees either the old or the new library, never a mixture.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy import signal

from ..atomic import atomic_path, write_json_atomic
from ..errors import QuakeError
from .wav import read_audio, write_wav

LIBRARY_RATE = 48000
LIBRARY_FORMAT = "quake-collision-sounds"
LIBRARY_VERSION = 1


@dataclass(frozen=True)
class SplitParameters:
    """Parameters of the thesis 3.4 splitting heuristic (defaults = thesis values)."""
    smoothing_ms: float = 10.0       # alpha, width of the box window b (Eq. 3.20)
    peak_level: float = 0.5          # L > this: a region containing a collision peak
    silence_level: float = 0.01      # L < this: inaudible, the search stops
    fade_ms: float = 2.0             # raised-cosine fade at both cut edges
    absolute_floor: float = 1e-5     # max(L) below this (-100 dBFS): the clip is silent
    attack_fraction: float = 0.1     # onset: first sample at this fraction of the hit's peak

    def window(self, rate: float) -> int:
        return max(1, int(round(self.smoothing_ms * 1e-3 * rate)))


@dataclass(frozen=True)
class Hit:
    """One collision sound inside a clip; sample indices refer to the analysed signal."""
    start: int                    # first sample (inclusive)
    end: int                      # last sample + 1 (exclusive)
    peak: float                   # max |s| inside the hit, clip's own scale
    rms: float                    # RMS inside the hit, clip's own scale
    spectral_centroid_hz: float   # magnitude-weighted mean frequency of the hit
    duration_s: float
    onset: int = 0                # attack sample (absolute index, start <= onset < end)


def smoothed_level(samples: np.ndarray, rate: float, smoothing_ms: float = 10.0) -> np.ndarray:
    """Eq. 3.19: L = |s| * b, the trailing mean of |s| over ``smoothing_ms`` (same length as s).

    Before the first sample the signal counts as zero, so L ramps up over the
    first window of a clip that starts loud.
    """
    x = np.abs(np.asarray(samples, dtype=np.float64))
    w = max(1, int(round(smoothing_ms * 1e-3 * rate)))
    c = np.concatenate([np.zeros(w), np.cumsum(x)])
    # L[i] = (sum of x[i-w+1 .. i]) / w, computed from the running sum.
    return (c[w:] - c[:-w]) / w


def normalised_level(samples: np.ndarray, rate: float, params: SplitParameters | None = None
                     ) -> tuple[np.ndarray, float]:
    """The level divided by its maximum (so max = 1), and that maximum (0 for silence)."""
    p = params or SplitParameters()
    level = smoothed_level(samples, rate, p.smoothing_ms)
    top = float(level.max()) if level.size else 0.0
    if top < p.absolute_floor:
        return np.zeros_like(level), 0.0
    return level / top, top


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a boolean array as (first, last+1) pairs."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def spectral_centroid(x: np.ndarray, rate: float) -> float:
    """Magnitude-weighted mean frequency (Hz) of a Hann-windowed segment; 0 for silence."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 2:
        return 0.0
    mag = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    f = np.fft.rfftfreq(x.size, 1.0 / rate)
    total = mag.sum()
    return float((f * mag).sum() / total) if total > 0 else 0.0


def split_clip(samples: np.ndarray, rate: float, params: SplitParameters | None = None,
               **overrides) -> list[Hit]:
    """Split a mono clip into collision sounds (thesis 3.4).  See the module docstring.

    ``samples``: (N,) float (multichannel input is averaged to mono).
    Keyword overrides (``smoothing_ms``, ``peak_level``, ``silence_level``,
    ``fade_ms``) replace fields of ``params``.
    """
    p = params or SplitParameters()
    if overrides:
        p = SplitParameters(**{**asdict(p), **overrides})
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim == 2:
        s = s.mean(axis=1)
    if s.ndim != 1:
        raise QuakeError(f"split_clip needs (N,) or (N, C) samples, got shape {s.shape}")
    n = s.size
    if n == 0:
        return []
    level, top = normalised_level(s, rate, p)
    if top == 0.0:
        return []
    w = p.window(rate)
    quiet = level < p.silence_level
    quiet_idx = np.flatnonzero(quiet)
    hits: list[Hit] = []
    cur_end = -1
    for a, b in _runs(level > p.peak_level):
        if a < cur_end:
            continue  # this peak lies inside the previous sound: no silence between them
        # Backward: the last quiet index before the peak region.
        k = np.searchsorted(quiet_idx, a) - 1
        last_quiet = int(quiet_idx[k]) if k >= 0 else -1
        start = max(0, last_quiet - w + 1)
        onset = last_quiet + 1        # the level rises through silence_level here: the attack
        # Forward: the first quiet index after the peak region.
        k = np.searchsorted(quiet_idx, b)
        end = int(quiet_idx[k]) + 1 if k < quiet_idx.size else n
        # The next peak region starts after this end, so its backward search stops at or
        # after end - 1: neighbouring hits share at most one quiet window, never sound.
        cur_end = end
        seg = s[start:end]
        # The attack: the first sample after the level crossing that reaches attack_fraction
        # of the hit's peak (a soft lead-in before the transient does not count).
        mag = np.abs(s[onset:end])
        loud = np.flatnonzero(mag >= p.attack_fraction * mag.max()) if mag.size else []
        onset = onset + int(loud[0]) if len(loud) else onset
        hits.append(Hit(start=start, end=end, peak=float(np.max(np.abs(seg))),
                        rms=float(np.sqrt(np.mean(seg * seg))),
                        spectral_centroid_hz=spectral_centroid(seg, rate),
                        duration_s=(end - start) / rate, onset=onset))
    return hits


def fade_edges(x: np.ndarray, rate: float, fade_ms: float) -> np.ndarray:
    """Raised-cosine fade-in and fade-out of ``fade_ms`` (at most a quarter of the length each)."""
    y = np.array(x, dtype=np.float64)
    n = min(int(round(fade_ms * 1e-3 * rate)), y.size // 4)
    if n > 0:
        ramp = 0.5 * (1 - np.cos(np.pi * (np.arange(n) + 0.5) / n))
        y[:n] *= ramp
        y[y.size - n:] *= ramp[::-1]
    return y


def to_mono_48k(data: np.ndarray, rate: int, target: int = LIBRARY_RATE) -> np.ndarray:
    """Average channels, then band-limited polyphase resampling to ``target`` Hz."""
    x = np.asarray(data, dtype=np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if int(rate) == int(target):
        return x
    ratio = Fraction(int(target), int(rate))
    return signal.resample_poly(x, ratio.numerator, ratio.denominator)


# --------------------------------------------------------------------------- library

@dataclass
class LibraryClip:
    """One extracted collision sound, ready to play (mono float32, peak 1)."""
    clip_id: str
    source: str                  # file name (or label) of the clip it was cut from
    source_start_s: float        # where the hit starts in the source clip (48 kHz timeline)
    hit: Hit
    audio: np.ndarray = field(repr=False)
    rate: int = LIBRARY_RATE

    @property
    def onset(self) -> int:
        """Attack sample inside ``audio``."""
        return self.hit.onset - self.hit.start

    def features(self) -> dict:
        h = self.hit
        return {"peak": h.peak, "rms": h.rms, "spectral_centroid_hz": h.spectral_centroid_hz,
                "duration_s": h.duration_s}


class SoundLibrary:
    """Extracted collision sounds in a deterministic order (source name, then time in the source)."""

    def __init__(self, clips: Sequence[LibraryClip], rate: int = LIBRARY_RATE,
                 params: SplitParameters | None = None, skipped: Sequence[str] = ()):
        self.clips = list(clips)
        self.rate = int(rate)
        self.params = params or SplitParameters()
        self.skipped = list(skipped)      # sources that gave no hit
        self._by_id = {c.clip_id: c for c in self.clips}
        if len(self._by_id) != len(self.clips):
            raise QuakeError("duplicate clip ids in the sound library")

    def __len__(self) -> int:
        return len(self.clips)

    def __iter__(self):
        return iter(self.clips)

    @property
    def ids(self) -> list[str]:
        return [c.clip_id for c in self.clips]

    def clip(self, clip_id: str) -> LibraryClip:
        try:
            return self._by_id[clip_id]
        except KeyError:
            raise QuakeError(f"no clip '{clip_id}' in the sound library") from None

    def ids_by_centroid(self) -> list[str]:
        """Clip ids from the lowest to the highest spectral centroid (ties by id)."""
        return [c.clip_id for c in sorted(self.clips, key=lambda c: (c.hit.spectral_centroid_hz, c.clip_id))]

    # -- construction
    @classmethod
    def from_signals(cls, items: Iterable[tuple[str, np.ndarray, int]],
                     params: SplitParameters | None = None) -> "SoundLibrary":
        """Split (name, samples, rate) items; order by name so the result does not depend on input order."""
        p = params or SplitParameters()
        clips: list[LibraryClip] = []
        skipped: list[str] = []
        used: set[str] = set()
        for name, data, rate in sorted(items, key=lambda it: it[0]):
            x = to_mono_48k(data, rate)
            hits = split_clip(x, LIBRARY_RATE, p)
            if not hits:
                skipped.append(name)
                continue
            stem = _safe_stem(name)
            for k, h in enumerate(hits):
                cid = f"{stem}-{k:02d}"
                n = 2
                while cid in used:
                    cid = f"{stem}-{k:02d}-{n}"
                    n += 1
                used.add(cid)
                seg = fade_edges(x[h.start:h.end], LIBRARY_RATE, p.fade_ms)
                peak = float(np.max(np.abs(seg)))
                audio = (seg / peak if peak > 0 else seg).astype(np.float32)
                clips.append(LibraryClip(cid, name, h.start / LIBRARY_RATE, h, audio))
        return cls(clips, LIBRARY_RATE, p, skipped)

    # -- persistence
    def save(self, folder) -> Path:
        """Write ``folder/clips/<id>-<hash>.wav`` (32-bit float) and then ``folder/library.json``."""
        folder = Path(folder)
        (folder / "clips").mkdir(parents=True, exist_ok=True)
        entries = []
        for c in self.clips:
            data = np.ascontiguousarray(c.audio, dtype=np.float32)
            digest = hashlib.sha256(data.tobytes()).hexdigest()
            rel = f"clips/{c.clip_id}-{digest[:12]}.wav"
            target = folder / rel
            if not target.exists():
                write_wav(target, data, self.rate, subtype="FLOAT")
            entries.append({"id": c.clip_id, "file": rel, "sha256": digest, "n_samples": int(data.size),
                            "source": c.source, "source_start_s": c.source_start_s, "hit": asdict(c.hit)})
        doc = {"format": LIBRARY_FORMAT, "version": LIBRARY_VERSION, "sample_rate": self.rate,
               "parameters": asdict(self.params), "skipped_sources": self.skipped, "clips": entries}
        write_json_atomic(folder / "library.json", doc)
        # Files the new JSON no longer names are stale: remove them only now.
        keep = {e["file"] for e in entries}
        for f in (folder / "clips").glob("*.wav"):
            if f"clips/{f.name}" not in keep:
                f.unlink(missing_ok=True)
        return folder / "library.json"

    @classmethod
    def load(cls, folder) -> "SoundLibrary":
        folder = Path(folder)
        jpath = folder / "library.json"
        try:
            doc = json.loads(jpath.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise QuakeError("sound library not found (no library.json)", jpath) from None
        except (OSError, ValueError) as exc:
            raise QuakeError(f"cannot read sound library ({exc})", jpath) from None
        if not isinstance(doc, dict) or doc.get("format") != LIBRARY_FORMAT:
            raise QuakeError(f"not a {LIBRARY_FORMAT} file", jpath)
        if doc.get("version") != LIBRARY_VERSION:
            raise QuakeError(f"unsupported library version {doc.get('version')!r}", jpath, field="version")
        rate = doc.get("sample_rate")
        params = SplitParameters(**doc.get("parameters", {}))
        clips = []
        for i, e in enumerate(doc.get("clips", [])):
            try:
                wav = folder / e["file"]
                hit = Hit(**e["hit"])
                cid, src, s0 = e["id"], e["source"], float(e["source_start_s"])
            except (KeyError, TypeError) as exc:
                raise QuakeError(f"malformed clip entry ({exc})", jpath, field=f"clips[{i}]") from None
            data, r = read_audio(wav)
            audio = data[:, 0].astype(np.float32)
            if r != rate or audio.size != e.get("n_samples"):
                raise QuakeError(f"clip does not match library.json (rate {r}, {audio.size} samples)", wav)
            if hashlib.sha256(np.ascontiguousarray(audio).tobytes()).hexdigest() != e.get("sha256"):
                raise QuakeError("clip content does not match its sha256 in library.json", wav)
            clips.append(LibraryClip(cid, src, s0, hit, audio, int(rate)))
        return cls(clips, int(rate), params, doc.get("skipped_sources", []))

    def summary(self) -> dict:
        cents = [c.hit.spectral_centroid_hz for c in self.clips]
        return {"n_clips": len(self.clips), "sources": sorted({c.source for c in self.clips}),
                "skipped_sources": self.skipped,
                "centroid_hz_range": [min(cents), max(cents)] if cents else None,
                "total_s": float(sum(c.audio.size for c in self.clips) / self.rate)}


def _safe_stem(name: str) -> str:
    stem = Path(name).name
    for suf in (".ogg", ".wav", ".flac", ".OGG", ".WAV", ".FLAC"):
        if stem.endswith(suf):
            stem = stem[: -len(suf)]
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem) or "clip"


def extract_library(paths: Iterable, params: SplitParameters | None = None,
                    allow_empty: bool = False) -> SoundLibrary:
    """Read clips (any libsndfile format), make them mono 48 kHz, split them (thesis 3.4).

    Paths may be files or folders (searched for .ogg/.wav/.flac, recursively).
    Order: by file name, then by the hit's time, whatever order paths come in.
    A file that cannot be read raises :class:`QuakeError` naming it.  No hit
    at all raises too, unless ``allow_empty``.
    """
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files.extend(sorted(f for f in p.rglob("*") if f.suffix.lower() in (".ogg", ".wav", ".flac")))
        else:
            files.append(p)
    items = []
    # Sorted by (name, path) here; from_signals sorts stably by name, so files of the same
    # name in different folders keep a fixed order too.
    for f in sorted(files, key=lambda f: (f.name, str(f))):
        data, rate = read_audio(f)
        if data.shape[0] == 0:
            raise QuakeError("sound file has no samples", f)
        items.append((f.name, data, rate))
    lib = SoundLibrary.from_signals(items, params)
    if not len(lib) and not allow_empty:
        raise QuakeError("no collision sound found in " + ", ".join(str(f) for f in files))
    return lib


# --------------------------------------------------------------------------- figure

def plot_split(samples: np.ndarray, rate: float, path, hits: Sequence[Hit] | None = None,
               params: SplitParameters | None = None, title: str | None = None, ax_pair=None) -> Path | None:
    """A figure like the thesis' Fig. 3.53: waveform with green boxes around the hits,
    and the normalised level L (log scale) with the two thresholds.

    ``path``: PNG written atomically (None with ``ax_pair`` given: draw only).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    p = params or SplitParameters()
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim == 2:
        s = s.mean(axis=1)
    if hits is None:
        hits = split_clip(s, rate, p)
    level, top = normalised_level(s, rate, p)
    t = np.arange(s.size) / rate
    own = ax_pair is None
    if own:
        fig, ax_pair = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    ax_w, ax_l = ax_pair
    ax_w.plot(t, s, lw=0.5, color="0.2")
    amp = max(float(np.max(np.abs(s))) if s.size else 1.0, 1e-9) * 1.05
    for h in hits:
        ax_w.add_patch(Rectangle((h.start / rate, -amp), (h.end - h.start) / rate, 2 * amp,
                                 fill=False, ec="tab:green", lw=1.5))
        ax_w.axvline(h.onset / rate, color="tab:green", lw=0.6, ls=":")
    ax_w.set_ylim(-amp, amp)
    ax_w.set_ylabel("s")
    if title:
        ax_w.set_title(title, fontsize=9)
    ax_l.semilogy(t, np.maximum(level, 1e-4), lw=0.8, color="tab:blue", label="L / max L")
    ax_l.axhline(p.peak_level, color="tab:red", lw=0.8, ls="--", label=f"peak {p.peak_level}")
    ax_l.axhline(p.silence_level, color="tab:orange", lw=0.8, ls="--", label=f"silence {p.silence_level}")
    for h in hits:
        ax_l.axvspan(h.start / rate, h.end / rate, color="tab:green", alpha=0.15)
    ax_l.set_ylim(1e-4, 2)
    for ax in (ax_w, ax_l):
        ax.set_xlim(0.0, max(s.size / rate, 1e-6))
    ax_l.set_xlabel("time (s)")
    ax_l.set_ylabel("level")
    ax_l.legend(fontsize=6, loc="upper right")
    if own:
        fig.tight_layout()
        if path is None:
            plt.close(fig)
            return None
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
        plt.close(fig)
        return Path(path)
    return None


def plot_library_splits(paths: Sequence, path, params: SplitParameters | None = None) -> Path:
    """All clips of ``paths`` (files) in one PNG, one waveform/level pair per clip."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = sorted((Path(p) for p in paths), key=lambda f: f.name)
    cols = 2
    rows = math.ceil(len(files) / cols)
    fig, axes = plt.subplots(2 * rows, cols, figsize=(11, 2.6 * rows), squeeze=False,
                             gridspec_kw={"height_ratios": [1.3, 1.0] * rows})
    for i, f in enumerate(files):
        r, c = 2 * (i // cols), i % cols
        data, rate = read_audio(f)
        x = to_mono_48k(data, rate)
        hits = split_clip(x, LIBRARY_RATE, params)
        plot_split(x, LIBRARY_RATE, None, hits, params, f"{f.name}: {len(hits)} hit(s)",
                   ax_pair=(axes[r, c], axes[r + 1, c]))
    for j in range(len(files), rows * cols):
        r, c = 2 * (j // cols), j % cols
        axes[r, c].axis("off")
        axes[r + 1, c].axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=60)
    plt.close(fig)
    return Path(path)
