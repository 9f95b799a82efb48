"""Housner's rigid-block rocking (Housner 1963), the reference the runtime's physics is checked
against (tests/test_physics_validation.py, scripts/rocking_validation.py).

A free rigid block of width ``b`` and height ``h`` on a rigid floor that does not let it slide,
under a horizontal ground acceleration u_g(t), rotates by theta about one base corner:

    theta'' = -p^2 [sin(alpha sgn(theta) - theta) + (u_g / g) cos(alpha sgn(theta) - theta)]

with alpha = atan(b / h), R the half diagonal and p = sqrt(3 g / 4 R) (a rectangular block).  It
starts to rock when |u_g| > g tan(alpha); each impact on the base multiplies theta' by
r = 1 - 1.5 sin^2(alpha) (angular momentum kept about the new corner); it has overturned when
|theta| reaches pi / 2.  :func:`overturns` integrates this for many pulse amplitudes at once
(classic RK4, step ``dt``, the side held over a step); :func:`minimum_overturning_g` is the
smallest overturning amplitude of a one-sine pulse u_g = A sin(2 pi f t), 0 <= t < 1/f (the
pulse of Zhang & Makris 2001), on a grid.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["overturns", "minimum_overturning_g", "G"]

G = 9.81          # the runtime's gravity (m/s^2)


def overturns(amplitudes, frequency_hz: float, b: float, h: float, *, g: float = G, dt: float = 5e-4,
              after_s: float = 5.0) -> np.ndarray:
    """Whether the block overturns under a one-sine pulse of each amplitude (m/s^2), followed by
    ``after_s`` of rest: bool per amplitude."""
    A = np.asarray(amplitudes, dtype=float)
    alpha = math.atan(b / h)
    p2 = 3.0 * g / (4.0 * 0.5 * math.hypot(b, h))
    r = 1.0 - 1.5 * math.sin(alpha) ** 2
    T, onset = 1.0 / frequency_hz, g * math.tan(alpha)
    th, om = np.zeros_like(A), np.zeros_like(A)
    fallen = np.zeros(len(A), dtype=bool)

    def ground(t):
        return A * math.sin(2 * math.pi * frequency_hz * t) if t < T else np.zeros_like(A)

    def rhs(t, theta, side):
        a = side * alpha - theta
        return np.where(side == 0, 0.0, -p2 * (np.sin(a) + ground(t) / g * np.cos(a)))

    for k in range(int(round((T + after_s) / dt))):
        t = k * dt
        u = ground(t)
        side = np.where(th != 0, np.sign(th), np.sign(om))
        side = np.where(side == 0, np.where(np.abs(u) > onset, -np.sign(u), 0.0), side)   # at rest: onset
        k1v, k1x = rhs(t, th, side), om
        k2v, k2x = rhs(t + dt / 2, th + dt / 2 * k1x, side), om + dt / 2 * k1v
        k3v, k3x = rhs(t + dt / 2, th + dt / 2 * k2x, side), om + dt / 2 * k2v
        k4v, k4x = rhs(t + dt, th + dt * k3x, side), om + dt * k3v
        nth = th + dt / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        nom = om + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        impact = (side != 0) & (np.sign(nth) == -side)         # crossed the base: the other corner
        nom, nth = np.where(impact, r * nom, nom), np.where(impact, 0.0, nth)
        fallen |= np.abs(nth) >= math.pi / 2
        th, om = np.where(fallen, math.pi / 2, nth), np.where(fallen, 0.0, nom)
    return fallen


def minimum_overturning_g(frequency_hz: float, b: float, h: float, *, top: float = 2.5, steps: int = 300,
                          g: float = G) -> float:
    """The smallest overturning one-sine amplitude, in g, on a grid of ``steps`` from g b/h up to
    ``top`` times it (``inf`` when none overturns there)."""
    A = g * b / h * np.linspace(1.0, top, steps)[1:]
    fallen = overturns(A, frequency_hz, b, h, g=g)
    return float(A[np.argmax(fallen)] / g) if fallen.any() else math.inf
