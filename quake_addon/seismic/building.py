"""The room's storey: the floor motion of a shear building shaken by the ground record.

The thesis (3.5.1) fed the ground record to the room directly, but classrooms and offices are
rarely at ground level, and a building amplifies and lengthens the shaking.  This module turns the
ground acceleration into the absolute acceleration of one floor of a building.

Model, each part with its named parameter (:class:`BuildingModel`):

- **Shear building** of ``storeys`` = N storeys: a lumped mass on each floor above the ground and a
  shear stiffness per storey (the columns between two floors), uniform by default or given as
  relative ``masses`` / ``stiffnesses`` (bottom storey first).  Floors move horizontally only; the
  same model acts in X and in Y (a symmetric plan), the vertical component passes through unchanged
  (columns are axially stiff: vertical periods are a few hundredths of a second).
- **Fundamental period** T1 (``period_s``), or the Japanese building code's estimate (Building
  Standard Law, Enforcement Order Art. 88 with MLIT Notification 1793 of 1980):
  ``T = h (0.02 + 0.01 alpha)``, h the height in m (``storeys`` x ``storey_height_m``), alpha the
  fraction of that height built in steel or wood (``steel_fraction``: 0 for reinforced concrete, 1
  for steel and wood).  The stiffnesses are scaled so that the model's first period is T1.
- **Damping**: ``damping`` = zeta (default by ``kind``: 5 % reinforced concrete and wood, 2 % steel),
  ``damping_model`` "modal" (zeta in every mode: C = M Phi diag(2 zeta omega_n) Phi^T M) or
  "rayleigh" (C = a0 M + a1 K with zeta at modes 1 and 2).
- **Integration**: Newmark's average-acceleration method (gamma = 1/2, beta = 1/4, unconditionally
  stable, no numerical damping) on the relative displacements, M u'' + C u' + K u = -M 1 a_g(t);
  the absolute acceleration of floor j is u_j'' + a_g.

Storeys are counted as in Japan: the room on storey K (1..N) stands on floor K - 1 of the model, so
storey 1 (the ground floor, 1階) moves with the ground and storey N is the top floor under the roof.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import UsageError

KINDS = ("rc", "steel", "wood")
#: damping ratio by structure (commonly used design values)
DEFAULT_DAMPING = {"rc": 0.05, "steel": 0.02, "wood": 0.05}
#: alpha of the code's period formula: share of the height in steel or wood
STEEL_FRACTION = {"rc": 0.0, "steel": 1.0, "wood": 1.0}
#: typical storey heights (m): offices and schools in RC or steel, houses in wood
DEFAULT_STOREY_HEIGHT_M = {"rc": 3.5, "steel": 3.5, "wood": 3.0}
DAMPING_MODELS = ("modal", "rayleigh")


def code_period(height_m: float, steel_fraction: float) -> float:
    """The Japanese building code's fundamental period estimate T = h (0.02 + 0.01 alpha), seconds."""
    return float(height_m) * (0.02 + 0.01 * float(steel_fraction))


@dataclass
class BuildingModel:
    """A shear building (module docstring); ``None`` fields take the defaults of ``kind``."""

    storeys: int
    kind: str = "rc"
    period_s: float | None = None           # None: the code's estimate
    damping: float | None = None            # None: DEFAULT_DAMPING[kind]
    damping_model: str = "modal"
    storey_height_m: float | None = None    # None: DEFAULT_STOREY_HEIGHT_M[kind]
    steel_fraction: float | None = None     # None: STEEL_FRACTION[kind]
    masses: tuple[float, ...] | None = None        # relative, bottom floor first; None: uniform
    stiffnesses: tuple[float, ...] | None = None   # relative, bottom storey first; None: uniform

    def __post_init__(self):
        if isinstance(self.storeys, bool) or not isinstance(self.storeys, (int, np.integer)) or \
                not 1 <= int(self.storeys) <= 200:
            raise UsageError(f"--storeys must be a whole number of storeys, 1..200, got {self.storeys!r}")
        self.storeys = int(self.storeys)
        if self.kind not in KINDS:
            raise UsageError(f"--building must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.damping_model not in DAMPING_MODELS:
            raise UsageError(f"damping model must be one of {', '.join(DAMPING_MODELS)}, got {self.damping_model!r}")
        if self.period_s is not None and not (math.isfinite(self.period_s) and 0.02 <= self.period_s <= 20.0):
            raise UsageError(f"--period must be a fundamental period of 0.02..20 s, got {self.period_s:g}")
        if self.damping is not None and not (math.isfinite(self.damping) and 0.0 <= self.damping < 1.0):
            raise UsageError(f"--damping is a ratio of critical damping in [0, 1), e.g. 0.05; got {self.damping:g}")
        if self.storey_height_m is not None and not (math.isfinite(self.storey_height_m) and
                                                     1.0 <= self.storey_height_m <= 20.0):
            raise UsageError(f"storey height must be 1..20 m, got {self.storey_height_m:g}")
        if self.steel_fraction is not None and not (0.0 <= self.steel_fraction <= 1.0):
            raise UsageError(f"steel fraction must be in [0, 1], got {self.steel_fraction:g}")
        for name in ("masses", "stiffnesses"):
            values = getattr(self, name)
            if values is None:
                continue
            values = tuple(float(v) for v in values)
            if len(values) != self.storeys or not all(math.isfinite(v) and v > 0 for v in values):
                raise UsageError(f"{name} must be {self.storeys} positive numbers (bottom first), got {values}")
            setattr(self, name, values)

    # -- derived values ----------------------------------------------------------------------------
    @property
    def zeta(self) -> float:
        return DEFAULT_DAMPING[self.kind] if self.damping is None else float(self.damping)

    @property
    def height_m(self) -> float:
        h = DEFAULT_STOREY_HEIGHT_M[self.kind] if self.storey_height_m is None else float(self.storey_height_m)
        return self.storeys * h

    @property
    def fundamental_period_s(self) -> float:
        if self.period_s is not None:
            return float(self.period_s)
        alpha = STEEL_FRACTION[self.kind] if self.steel_fraction is None else float(self.steel_fraction)
        return code_period(self.height_m, alpha)

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Mass and stiffness matrices (N x N, unit total scale: masses in units of the mean floor
        mass), stiffness scaled so that the first period is :attr:`fundamental_period_s`."""
        n = self.storeys
        m = np.ones(n) if self.masses is None else np.asarray(self.masses, float)
        k = np.ones(n) if self.stiffnesses is None else np.asarray(self.stiffnesses, float)
        K = np.zeros((n, n))
        for i in range(n):                      # storey i joins floor i - 1 (the ground for i = 0) and floor i
            K[i, i] += k[i]
            if i > 0:
                K[i - 1, i - 1] += k[i]
                K[i - 1, i] -= k[i]
                K[i, i - 1] -= k[i]
        M = np.diag(m)
        omega1 = math.sqrt(_eig(M, K)[0][0])
        target = 2.0 * math.pi / self.fundamental_period_s
        return M, K * (target / omega1) ** 2

    def modes(self) -> tuple[np.ndarray, np.ndarray]:
        """Circular frequencies (ascending, rad/s) and mass-normalised mode shapes (columns)."""
        M, K = self.matrices()
        lam, phi = _eig(M, K)
        return np.sqrt(lam), phi

    def damping_matrix(self) -> np.ndarray:
        M, K = self.matrices()
        omega, phi = self.modes()
        z = self.zeta
        if self.damping_model == "rayleigh" and len(omega) > 1:
            w1, w2 = omega[0], omega[1]
            a0 = z * 2.0 * w1 * w2 / (w1 + w2)
            a1 = z * 2.0 / (w1 + w2)
            return a0 * M + a1 * K
        # classical (modal) damping: Phi^T C Phi = diag(2 zeta omega)
        return M @ phi @ np.diag(2.0 * z * omega) @ phi.T @ M

    def describe(self) -> dict:
        out = {k: v for k, v in asdict(self).items()}
        omega, _ = self.modes()
        out.update(model="shear building", fundamental_period_s=self.fundamental_period_s, damping=self.zeta,
                   height_m=self.height_m, periods_s=[float(2 * math.pi / w) for w in omega[:5]],
                   period_rule="given" if self.period_s is not None else "T = h (0.02 + 0.01 alpha) (Japanese code)")
        return out


def _eig(M: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Generalised eigenproblem K phi = lambda M phi (M diagonal): ascending lambda, phi^T M phi = I."""
    d = 1.0 / np.sqrt(np.diag(M))
    lam, y = np.linalg.eigh(d[:, None] * K * d[None, :])
    return lam, d[:, None] * y


def check_storey(model: BuildingModel, storey: int) -> int:
    if isinstance(storey, bool) or not isinstance(storey, (int, np.integer)) or not 1 <= storey <= model.storeys:
        raise UsageError(f"--storey must be 1..{model.storeys} (1 = the ground floor, {model.storeys} = the top "
                         f"floor of a {model.storeys}-storey building), got {storey!r}")
    return int(storey)


def newmark_relative(model: BuildingModel, ground_acc: np.ndarray, dt: float) -> np.ndarray:
    """Relative floor accelerations (T, N, C) for ground accelerations ``ground_acc`` (T, C), each
    column C an independent horizontal component: Newmark average acceleration, at rest at t = 0."""
    a_g = np.asarray(ground_acc, float)
    if a_g.ndim == 1:
        a_g = a_g[:, None]
    M, K = model.matrices()
    C = model.damping_matrix()
    n = model.storeys
    steps, comps = a_g.shape
    gamma, beta = 0.5, 0.25
    k_eff = K + gamma / (beta * dt) * C + M / (beta * dt * dt)
    k_inv = np.linalg.inv(k_eff)
    A = M / (beta * dt) + gamma / beta * C                       # multiplies the velocity
    B = M / (2.0 * beta) + dt * (gamma / (2.0 * beta) - 1.0) * C  # multiplies the acceleration
    m1 = M @ np.ones(n)
    u = np.zeros((n, comps))
    v = np.zeros((n, comps))
    a = np.zeros((n, comps))
    out = np.zeros((steps, n, comps))
    # a(0) from equilibrium with u = v = 0
    a = np.linalg.solve(M, -np.outer(m1, a_g[0]))
    out[0] = a
    for i in range(1, steps):
        dp = -np.outer(m1, a_g[i] - a_g[i - 1]) + A @ v + B @ a
        du = k_inv @ dp
        dv = gamma / (beta * dt) * du - gamma / beta * v + dt * (1.0 - gamma / (2.0 * beta)) * a
        da = du / (beta * dt * dt) - v / (beta * dt) - a / (2.0 * beta)
        u += du
        v += dv
        a += da
        out[i] = a
    return out


def floor_acceleration(model: BuildingModel, storey: int, acc_xyz: np.ndarray, dt: float) -> np.ndarray:
    """Absolute acceleration (T, 3) of the floor the room on ``storey`` stands on; X and Y go through
    the building, Z passes through (module docstring)."""
    storey = check_storey(model, storey)
    acc = np.asarray(acc_xyz, float)
    if storey == 1:
        return acc.copy()
    rel = newmark_relative(model, acc[:, :2], dt)[:, storey - 2, :]
    out = acc.copy()
    out[:, :2] += rel
    return out


__all__ = ["BuildingModel", "KINDS", "DEFAULT_DAMPING", "code_period", "check_storey", "newmark_relative",
           "floor_acceleration"]
