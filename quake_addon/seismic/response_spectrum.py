"""Absolute velocity response spectrum and JMA's long-period ground-motion class (長周期地震動階級).

JMA grades long-period ground motion, which shakes tall buildings for minutes, by the largest
absolute velocity response ``Sva`` of a damped single-degree-of-freedom oscillator (damping
``DAMPING`` = 5 %) over the natural periods ``PERIOD_RANGE_S`` = 1.6 .. 7.8 s (0.2 s steps, JMA's
grid), the two horizontal components combined as a vector at each instant:

    class 1: 5 <= Sva < 15 cm/s   (indoor people notice, hanging things swing)
    class 2: 15 <= Sva < 50 cm/s  (hard to walk, hanging things swing strongly)
    class 3: 50 <= Sva < 100 cm/s (hard to stand, furniture not fixed may move or topple)
    class 4: Sva >= 100 cm/s      (impossible to stand, most furniture not fixed moves or topples)
    class 0: below 5 cm/s

The oscillator is integrated exactly for ground acceleration that is linear between samples (the
first-order-hold discretisation of its state equations, ``scipy.signal.cont2discrete``), one linear
recursive filter per period; the absolute velocity is the relative velocity plus the ground velocity
(the trapezoidal integral of the acceleration, exact for the same piecewise-linear input).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

DAMPING = 0.05
PERIOD_RANGE_S = (1.6, 7.8)
PERIOD_STEP_S = 0.2
#: lower Sva bounds (cm/s) of classes 1..4
CLASS_BOUNDS_CM_S = (5.0, 15.0, 50.0, 100.0)
CLASS_WORDS = {
    0: "no long-period shaking to speak of",
    1: "people indoors notice it; blinds and hanging objects swing",
    2: "hard to walk; hanging objects swing strongly; things may fall from shelves",
    3: "hard to stand; furniture that is not fixed may move or topple",
    4: "impossible to stand or move without crawling; most furniture that is not fixed moves or topples",
}


def _sdof_filter(period_s: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact (first-order-hold) discrete filters from ground acceleration to relative displacement
    and relative velocity of the oscillator u'' + 2 zeta w u' + w^2 u = -a_g."""
    w = 2.0 * math.pi / period_s
    a = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta * w]])
    b = np.array([[0.0], [-1.0]])
    c = np.eye(2)
    d = np.zeros((2, 1))
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), dt, method="foh")
    num, den = signal.ss2tf(ad, bd, cd, dd)
    return num[0], num[1], den, ad


def relative_response(acc: np.ndarray, dt: float, period_s: float, zeta: float = DAMPING):
    """Relative displacement and velocity (same shape as ``acc``, along axis 0) of the oscillator."""
    num_u, num_v, den, _ = _sdof_filter(period_s, zeta, dt)
    acc = np.asarray(acc, float)
    return signal.lfilter(num_u, den, acc, axis=0), signal.lfilter(num_v, den, acc, axis=0)


def ground_velocity(acc: np.ndarray, dt: float) -> np.ndarray:
    acc = np.asarray(acc, float)
    v = np.zeros_like(acc)
    v[1:] = np.cumsum(0.5 * (acc[1:] + acc[:-1]) * dt, axis=0)
    return v


def spectrum_periods(period_range_s=PERIOD_RANGE_S, step_s: float = PERIOD_STEP_S) -> np.ndarray:
    lo, hi = period_range_s
    return np.round(np.arange(lo, hi + step_s / 2, step_s), 6)


def absolute_velocity_spectrum(acc_horizontal: np.ndarray, dt: float, periods_s=None, zeta: float = DAMPING):
    """Sva(T) in the units of acc x s: the largest norm over time of the absolute velocity vector
    of the horizontal components (``acc_horizontal`` (N,) or (N, 2))."""
    acc = np.asarray(acc_horizontal, float)
    if acc.ndim == 1:
        acc = acc[:, None]
    periods = spectrum_periods() if periods_s is None else np.asarray(periods_s, float)
    vg = ground_velocity(acc, dt)
    out = np.empty(len(periods))
    for k, period in enumerate(periods):
        _, v_rel = relative_response(acc, dt, float(period), zeta)
        out[k] = float(np.max(np.linalg.norm(v_rel + vg, axis=1)))
    return periods, out


@dataclass
class LongPeriodResult:
    periods_s: np.ndarray
    sva_cm_s: np.ndarray
    max_sva_cm_s: float
    period_at_max_s: float
    long_period_class: int

    @property
    def words(self) -> str:
        return CLASS_WORDS[self.long_period_class]

    def to_json(self) -> dict:
        return {"long_period_class": self.long_period_class, "max_sva_cm_s": self.max_sva_cm_s,
                "period_at_max_s": self.period_at_max_s, "damping": DAMPING,
                "periods_s": [float(p) for p in self.periods_s], "sva_cm_s": [float(v) for v in self.sva_cm_s],
                "description": self.words}


def long_period_class(max_sva_cm_s: float) -> int:
    return int(sum(max_sva_cm_s >= b for b in CLASS_BOUNDS_CM_S))


def long_period_ground_motion(acc_horizontal_m_s2: np.ndarray, dt: float) -> LongPeriodResult:
    """JMA's long-period ground-motion class of the two horizontal components (m/s^2, (N, 2))."""
    periods, sva_m_s = absolute_velocity_spectrum(acc_horizontal_m_s2, dt)
    sva = sva_m_s * 100.0                                   # cm/s, JMA's unit
    k = int(np.argmax(sva))
    return LongPeriodResult(periods_s=periods, sva_cm_s=sva, max_sva_cm_s=float(sva[k]),
                            period_at_max_s=float(periods[k]), long_period_class=long_period_class(float(sva[k])))


__all__ = ["DAMPING", "PERIOD_RANGE_S", "CLASS_BOUNDS_CM_S", "CLASS_WORDS", "relative_response",
           "absolute_velocity_spectrum", "spectrum_periods", "long_period_class", "long_period_ground_motion",
           "LongPeriodResult"]
