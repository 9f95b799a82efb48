"""Collision sound playback rules (thesis 3.6.2, Algorithm 2, and an improved rule).

:class:`ThesisPlaybackRule` is Algorithm 2 as published, called on every
collision event with relative velocity ``rvel``:

* ``rvel < v_theta`` (10 cm/s): nothing;
* otherwise, with probability ``1 - p_theta`` (p_theta = 0.03): nothing;
* else a sound chosen uniformly at random from the library, at a pitch drawn
  uniformly from [0.5, 2] ("RANDOMBETWEEN(0.5, 2)") and volume ``k_v·rvel``
  (capped at ``max_gain``: "the upper limit of the volume is determined by
  the sound interface hardware").  Algorithm 2 says nothing about spatial
  position, so these sounds are centred (pan 0).

The thesis filtered the physics engine's false contacts with the 3 % gate;
its participants then complained (chapter 4, 4.3.2 interviews) that there
were "collision sounds without any visible movement of objects", "too few
types of sound patterns", and that "the collision sounds did not correspond
to the objects in the room" (smaller objects should sound higher).
:class:`PlausiblePlaybackRule` addresses each:

* Every detected impact with ``rvel >= v_theta`` plays: no random gate that
  drops real hits.  False contacts are kept out by the detector instead
  (:mod:`.impacts`: resting and sliding contacts make no impact), and one
  object/partner pair cannot re-trigger within ``min_interval_s`` (30 ms),
  so a rattling contact does not machine-gun.
* Pitch from the object: ``(m / m_ref)^(-1/3)`` (``pitch_exponent``; for one
  density this is 1/size: a body's modal frequencies scale inversely with its
  linear size), clamped to ``pitch_range`` [0.5, 2], times a small random
  detune of ±``pitch_jitter_semitones`` (1 semitone).  Without a mass
  (``mass <= 0``) the bounding radius is used: ``(size / size_ref)^-1``.
* Variety matched to the object: library clips are ranked by spectral
  centroid; an object's size picks a target rank (large -> dull, small ->
  bright: ``q = 0.5 - 0.5·log(size/size_ref)/log(size_span)``, clamped to
  [0, 1]), and the clip is drawn among those within ``match_window`` of it
  (at least ``min_candidates``), never the clip played just before, neither
  globally nor for this object, when another is available.
* Volume from the impact's energy: the amplitude of a struck body grows as
  the square root of the energy it receives, so
  ``gain_in = k_e · sqrt(2·E / m_ref)`` with ``E = ½ μ rvel²`` (the
  detector's ``energy_proxy``; μ the reduced mass) — i.e. ``k_e·rvel·sqrt(μ/m_ref)``.
  A static compressor (gain computer) then maps it: above
  ``compressor_threshold_db`` (-24 dBFS) the level rises only 1/``ratio``
  (1/3) as fast, and nothing exceeds ``max_gain_db`` (-3 dBFS), so a falling
  bookshelf does not drown the room while small taps stay audible.
* Direction: equal-power stereo pan from the azimuth of the impact relative to
  the listener's position and facing (pan = sin(azimuth), -1 left .. +1
  right; left gain cos θ, right gain sin θ with θ = (pan+1)·π/4), and distance
  attenuation ``r_ref / max(r, r_ref)`` (1/r beyond ``r_ref`` = 1 m, never a
  boost nearer).

All randomness comes from ``numpy.random.default_rng(seed)``, created afresh
for every plan: the same impacts, library and seed give the same events.
Gains are linear peak amplitudes (library clips are peak-normalised).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..errors import QuakeError


@dataclass(frozen=True)
class SoundEvent:
    time_s: float          # when the clip's attack must sound (s since motion start)
    clip_id: str
    pitch: float           # playback speed factor (2 = an octave up, half as long)
    gain: float            # linear peak amplitude before panning
    pan: float             # -1 left .. 0 centre .. +1 right (equal-power law)
    object_index: int
    partner_index: int = -1
    impact_index: int = -1


class SoundPlan(list):
    """A list of :class:`SoundEvent` (time order) with ``report``: what played and why not."""

    report: dict

    def rows(self) -> list[dict]:
        """Per-event figures for a summary table or JSON (gain also in dBFS)."""
        return [{"time_s": e.time_s, "clip_id": e.clip_id, "pitch": e.pitch, "gain": e.gain,
                 "gain_dbfs": db(e.gain) if e.gain > 0 else None, "pan": e.pan,
                 "object_index": e.object_index, "partner_index": e.partner_index,
                 "impact_index": e.impact_index} for e in self]


@dataclass(frozen=True)
class Listener:
    """Where the listener is (room frame, m) and which way they face (horizontal direction)."""
    position: tuple = (0.0, 0.0, 1.6)
    forward: tuple = (0.0, 1.0, 0.0)
    up: tuple = (0.0, 0.0, 1.0)

    def azimuth_distance(self, point) -> tuple[float, float]:
        """Azimuth (rad, 0 ahead, +pi/2 right, -pi/2 left) and distance of a point."""
        up = _unit(self.up)
        fwd = np.asarray(self.forward, dtype=np.float64)
        fwd = _unit(fwd - up * np.dot(fwd, up))
        right = np.cross(fwd, up)
        d = np.asarray(point, dtype=np.float64) - np.asarray(self.position, dtype=np.float64)
        dist = float(np.linalg.norm(d))
        dh = d - up * np.dot(d, up)
        if np.linalg.norm(dh) < 1e-9:
            return 0.0, dist     # straight above or below: centre
        return float(math.atan2(np.dot(dh, right), np.dot(dh, fwd))), dist


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if n == 0:
        raise QuakeError("listener direction vectors must be non-zero", field="listener")
    return v / n


def pan_gains(pan: float) -> tuple[float, float]:
    """Equal-power law: (left, right) = (cos θ, sin θ), θ = (pan + 1)·π/4; L² + R² = 1."""
    th = (min(max(pan, -1.0), 1.0) + 1.0) * math.pi / 4.0
    return math.cos(th), math.sin(th)


def db(x: float) -> float:
    return 20.0 * math.log10(x) if x > 0 else -math.inf


def _order(impacts) -> list[int]:
    return sorted(range(len(impacts)), key=lambda i: (impacts[i].time_s, impacts[i].object_index,
                                                      impacts[i].partner_index))


def _new_report(n: int) -> dict:
    return {"impacts": n, "played": 0, "skipped_below_threshold": 0, "skipped_random_gate": 0,
            "skipped_refractory": 0}


@dataclass
class ThesisPlaybackRule:
    """Algorithm 2 of thesis 3.6.2, faithfully (see the module docstring)."""
    v_theta: float = 0.10          # m/s
    p_theta: float = 0.03          # probability that an impact above v_theta plays
    pitch_range: tuple = (0.5, 2.0)
    k_v: float = 0.15              # gain per m/s (the thesis' implementation-dependent k_v)
    max_gain: float = 1.0
    seed: int = 0

    def plan(self, impacts: Sequence, library, listener: Listener | None = None) -> SoundPlan:
        rng = np.random.default_rng(self.seed)
        ids = library.ids
        plan = SoundPlan()
        plan.report = _new_report(len(impacts))
        for i in _order(impacts):
            imp = impacts[i]
            rvel = float(imp.relative_speed)
            if rvel < self.v_theta:
                plan.report["skipped_below_threshold"] += 1
                continue
            if rng.random() >= self.p_theta:          # "with probability 1 - p_theta: do nothing"
                plan.report["skipped_random_gate"] += 1
                continue
            clip = ids[int(rng.integers(len(ids)))]
            pitch = float(rng.uniform(*self.pitch_range))
            gain = min(self.k_v * rvel, self.max_gain)
            plan.append(SoundEvent(float(imp.time_s), clip, pitch, gain, 0.0, int(imp.object_index),
                                   int(imp.partner_index), i))
        plan.report["played"] = len(plan)
        return plan


@dataclass
class PlausiblePlaybackRule:
    """The improved rule (see the module docstring for every law and parameter)."""
    v_theta: float = 0.10                  # m/s, no sound below (as the thesis)
    min_interval_s: float = 0.03           # per object/partner pair
    m_ref: float = 1.0                     # kg: pitch 1 and energy reference
    pitch_exponent: float = -1.0 / 3.0
    size_ref: float = 0.2                  # m, bounding radius of a "medium" object
    size_span: float = 4.0                 # size_ref·span -> dullest clips, /span -> brightest
    pitch_range: tuple = (0.5, 2.0)
    pitch_jitter_semitones: float = 1.0
    match_window: float = 0.25             # in centroid rank quantile
    min_candidates: int = 3
    k_e: float = 0.15                      # gain per m/s of sqrt(2E/m_ref)
    compressor_threshold_db: float = -24.0
    compressor_ratio: float = 3.0
    max_gain_db: float = -3.0
    r_ref: float = 1.0                     # m
    spatialize: bool = True
    seed: int = 0

    # -- the laws, separately testable
    def base_pitch(self, mass: float, size: float) -> float:
        if mass is not None and mass > 0 and math.isfinite(mass):
            p = (mass / self.m_ref) ** self.pitch_exponent
        else:
            p = (max(size, 1e-6) / self.size_ref) ** -1.0
        return float(min(max(p, self.pitch_range[0]), self.pitch_range[1]))

    def target_quantile(self, size: float) -> float:
        q = 0.5 - 0.5 * math.log(max(size, 1e-6) / self.size_ref) / math.log(self.size_span)
        return float(min(max(q, 0.0), 1.0))

    def compress(self, gain_in: float) -> float:
        """Static compressor on a linear gain, with a hard ceiling at ``max_gain_db``."""
        if gain_in <= 0:
            return 0.0
        level = db(gain_in)
        if level > self.compressor_threshold_db:
            level = self.compressor_threshold_db + (level - self.compressor_threshold_db) / self.compressor_ratio
        return float(10 ** (min(level, self.max_gain_db) / 20.0))

    def impact_gain(self, imp) -> float:
        energy = float(getattr(imp, "energy_proxy", 0.0))
        if not (energy > 0 and math.isfinite(energy)):
            energy = 0.5 * float(imp.mass) * float(imp.relative_speed) ** 2
        return self.compress(self.k_e * math.sqrt(2.0 * energy / self.m_ref))

    def plan(self, impacts: Sequence, library, listener: Listener | None = None) -> SoundPlan:
        if not len(library):
            raise QuakeError("the sound library is empty")
        rng = np.random.default_rng(self.seed)
        listener = listener or Listener()
        ranked = library.ids_by_centroid()
        n = len(ranked)
        quant = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
        last_global: str | None = None
        last_by_object: dict[int, str] = {}
        last_time: dict[tuple[int, int], float] = {}
        plan = SoundPlan()
        plan.report = _new_report(len(impacts))
        for i in _order(impacts):
            imp = impacts[i]
            rvel = float(imp.relative_speed)
            if rvel < self.v_theta:
                plan.report["skipped_below_threshold"] += 1
                continue
            pair = (min(imp.object_index, imp.partner_index), max(imp.object_index, imp.partner_index))
            if imp.time_s - last_time.get(pair, -math.inf) < self.min_interval_s:
                plan.report["skipped_refractory"] += 1
                continue
            last_time[pair] = float(imp.time_s)
            # Clip: the ones whose centroid rank is near the object's target, not the last one.
            qt = self.target_quantile(float(imp.size))
            dist = np.abs(quant - qt)
            k = max(self.min_candidates, int(np.sum(dist <= self.match_window)))
            cand = [ranked[j] for j in np.argsort(dist, kind="stable")[:min(k, n)]]
            avoid = {last_global, last_by_object.get(int(imp.object_index))}
            pool = [c for c in cand if c not in avoid] or [c for c in cand if c != last_global] or cand
            clip = pool[int(rng.integers(len(pool)))]
            last_global = clip
            last_by_object[int(imp.object_index)] = clip
            # Pitch: mass law, clamped, detuned a little.
            detune = 2.0 ** (rng.uniform(-1.0, 1.0) * self.pitch_jitter_semitones / 12.0)
            pitch = min(max(self.base_pitch(float(imp.mass), float(imp.size)) * detune,
                            self.pitch_range[0]), self.pitch_range[1])
            gain = self.impact_gain(imp)
            pan = 0.0
            if self.spatialize:
                az, dist_m = listener.azimuth_distance(imp.position)
                pan = math.sin(az)
                gain *= self.r_ref / max(dist_m, self.r_ref)
            plan.append(SoundEvent(float(imp.time_s), clip, float(pitch), float(gain), float(pan),
                                   int(imp.object_index), int(imp.partner_index), i))
        plan.report["played"] = len(plan)
        if plan:
            plan.report["pitch_range"] = [min(e.pitch for e in plan), max(e.pitch for e in plan)]
            plan.report["gain_dbfs_range"] = [db(min(e.gain for e in plan)), db(max(e.gain for e in plan))]
            plan.report["distinct_clips"] = len({e.clip_id for e in plan})
        return plan


def plan_sounds(impacts: Sequence, rule, library, listener: Listener | None = None) -> SoundPlan:
    """Apply a playback rule to impacts (any order in, time order out).  ``report`` counts
    impacts, played, skipped below threshold, skipped by the random gate, skipped as repeats."""
    if not len(library):
        raise QuakeError("the sound library is empty")
    return rule.plan(impacts, library, listener)
