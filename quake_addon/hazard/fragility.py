"""Lognormal fragility curves of furniture from a sweep's runs (the form of FEMA P-58, fitted as in Baker 2015).

A fragility curve gives the probability that an object reaches a damage
state (here: ``slide``, ``topple``, ``fall``, the outcome flags of a build)
at a shaking intensity.  The intensity measure is JMA's acceleration value
``a`` (gal) behind the instrumental intensity, ``I = 2 log10 a + 0.94``
(thesis 3.5.1): ``a`` is a ratio-scale quantity like the PGA or Sa of FEMA
P-58, so the curve is lognormal in it,

    P(state | a) = Phi( ln(a / theta) / beta ),

with median ``theta`` and logarithmic standard deviation ``beta``.  In
intensity units this is a normal curve with median ``I50 = 2 log10 theta +
0.94`` and standard deviation ``2 beta / ln 10``; results carry both.

Fitting: maximum likelihood over the individual runs (Bernoulli outcomes at
each run's achieved intensity), J. W. Baker, "Efficient analytical fragility
function fitting using dynamic structural analysis", Earthquake Spectra
31(1), 2015.  Where the outcomes are perfectly separated (every run below
some intensity stays, every run above it fails) the likelihood wants beta =
0; ``BETA_MIN`` bounds it (the grid's step is what the data can resolve).
A state never reached (or always reached) in the sweep has no median: the
result says so (``"median": None, "reached": "never" | "always"``).
"""
from __future__ import annotations

import math

import numpy as np

from ..seismic.jma_intensity import INTENSITY_OFFSET, intensity_class

STATES = ("slide", "topple", "fall")
#: outcome flag of a build for each damage state (recording.object_outcomes)
STATE_FLAG = {"slide": "slid", "topple": "toppled", "fall": "fell"}
#: bounds of beta (ln units of a); 0.05 is a sixth of the 0.25 intensity step of the default grid
BETA_MIN, BETA_MAX = 0.05, 2.0
#: probability at which a state "starts to matter" (the sheet's onset intensity)
ONSET_PROBABILITY = 0.1


def a_of_intensity(intensity) -> np.ndarray:
    """JMA acceleration value a (gal) of an instrumental intensity."""
    return 10.0 ** ((np.asarray(intensity, float) - INTENSITY_OFFSET) / 2.0)


def intensity_of_a(a) -> np.ndarray:
    return 2.0 * np.log10(np.asarray(a, float)) + INTENSITY_OFFSET


def _phi(x):
    from scipy.special import ndtr
    return ndtr(x)


def fit_lognormal(intensities, exceeded) -> dict:
    """Maximum-likelihood lognormal fragility of one damage state (module docstring).

    Args:
        intensities: achieved instrumental intensity of each run.
        exceeded: whether the state was reached in that run.
    """
    from scipy.optimize import minimize
    from scipy.special import log_ndtr
    x = np.log(a_of_intensity(intensities))
    y = np.asarray(exceeded, bool)
    n, k = int(len(y)), int(y.sum())
    out = {"runs": n, "reached_runs": k, "median": None, "median_a_gal": None, "beta": None, "sigma_intensity": None,
           "onset": None, "reached": "sometimes"}
    if n == 0 or k == 0:
        out["reached"] = "never"
        return out
    if k == n:
        out["reached"] = "always"
        return out

    def nll(p):
        mu, beta = p[0], math.exp(p[1])
        z = (x - mu) / beta
        return -float(np.sum(log_ndtr(z[y])) + np.sum(log_ndtr(-z[~y])))

    # start: the median between the highest run that stayed and the lowest that did not, a moderate beta
    mu0 = 0.5 * (float(x[y].min()) + float(x[~y].max()))
    best = minimize(nll, x0=[mu0, math.log(0.3)], method="L-BFGS-B",
                    bounds=[(float(x.min()) - 3.0, float(x.max()) + 3.0), (math.log(BETA_MIN), math.log(BETA_MAX))])
    mu, beta = float(best.x[0]), float(math.exp(best.x[1]))
    median = float(intensity_of_a(math.exp(mu)))
    sigma_i = 2.0 * beta / math.log(10.0)
    from scipy.special import ndtri
    onset = median + sigma_i * float(ndtri(ONSET_PROBABILITY))
    out.update(median=round(median, 3), median_a_gal=round(math.exp(mu), 2), beta=round(beta, 4),
               sigma_intensity=round(sigma_i, 4), onset=round(onset, 3), median_class=intensity_class(median),
               onset_class=intensity_class(onset), log_likelihood=round(-float(best.fun), 4))
    return out


def probability(fit: dict, intensity) -> np.ndarray:
    """P(state) of a fitted curve at the given intensities (0 / 1 for states never / always reached)."""
    i = np.asarray(intensity, float)
    if fit.get("median") is None:
        return np.full(i.shape, 1.0 if fit.get("reached") == "always" else 0.0)
    return _phi((i - fit["median"]) / fit["sigma_intensity"])


def raw_points(intensities, targets, exceeded) -> list[dict]:
    """The observed fractions per target intensity: [{"intensity" (mean achieved), "target", "runs", "reached"}]."""
    ach, tgt, y = np.asarray(intensities, float), np.asarray(targets, float), np.asarray(exceeded, bool)
    out = []
    for t in sorted(set(tgt.tolist())):
        m = tgt == t
        out.append({"target": t, "intensity": round(float(ach[m].mean()), 3), "runs": int(m.sum()),
                    "reached": int(y[m].sum())})
    return out


def object_fragility(runs: list[dict], object_id: str) -> dict:
    """Fragility curves and raw points of every state for one object over a sweep's run results."""
    rows = [(r["achieved_intensity_raw"] if r.get("achieved_intensity_raw") is not None else r["achieved_intensity"],
             r["intensity"], r["objects"][object_id]) for r in runs if object_id in r["objects"]]
    ach = [a for a, _, _ in rows]
    tgt = [t for _, t, _ in rows]
    out = {}
    for state in STATES:
        flag = STATE_FLAG[state]
        reached = [bool(o[flag]) for _, _, o in rows]
        out[state] = dict(fit_lognormal(ach, reached), points=raw_points(ach, tgt, reached))
    return out


__all__ = ["fit_lognormal", "probability", "object_fragility", "raw_points", "a_of_intensity", "intensity_of_a",
           "STATES", "STATE_FLAG", "BETA_MIN", "ONSET_PROBABILITY"]
