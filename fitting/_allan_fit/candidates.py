"""The candidate term sets a fit compares and the starts each is solved from: every
term's tangent to the measured curve, cutoffs and correlation times spread over the taus.

The Gauss-Markov term. A first-order Gauss-Markov rate (G, with its correlation time Tc fitted)
is a candidate beside white noise: what real MEMS gyros show between their white noise and
their drift, a bump on the curve (the ADIS16448's x and y axes: chi^2/dof 20-26 with the five
terms, 1 with it). Tc is kept between the first fitted tau and 10x the last. Below the taus
the term is a white noise to them (N^2 = 2 G^2 Tc) and takes the white noise's place: on the
five real IMUs a Tc of a few ms (a sensor's internal filter) left N 2.5-15x below the published
densities while the curve was followed as well. Above them it is a random walk (K^2 =
2 G^2 / Tc). So a selecting fit leaves a candidate whose Tc is outside the taus to its twin
without G (`_unresolved_markov`); a fit told the terms keeps it with `tc_resolved` False, and
only that combination is told.
"""

import itertools
import math

import jax.numpy as jnp
import numpy as np

from gyrojax._noise import _gm_bracket

from .model import _G, _LN2, _N_THETA, _TC, THETA, _Design


def _term_mask(subset) -> np.ndarray:
    """The mask of a set of term names (f0 not fitted; Tc with G)."""
    base = np.zeros(_N_THETA)
    base[[THETA.index(t) for t in subset]] = 1.0
    base[_TC] = base[_G]
    return base


def _candidate_masks(terms, fit_f0: bool) -> np.ndarray:
    """Every non-empty subset of `terms`, B also with a fitted f0; a Gauss-Markov term only
    beside white noise where N is a candidate (for tau >> Tc it is a white noise itself, and
    no gyro log lacks one): 71 candidates of all six terms instead of 95."""
    masks = []
    for k in range(1, len(terms) + 1):
        for subset in itertools.combinations(terms, k):
            if "G" in subset and "N" in terms and "N" not in subset:
                continue
            base = _term_mask(subset)
            masks.append(base)
            if "B" in subset and fit_f0:
                with_f0 = base.copy()
                with_f0[5] = 1.0
                masks.append(with_f0)
    return np.array(masks)


def _markov_tangent(tau, avar, tc):
    """ln G of the largest Gauss-Markov term of correlation time `tc` under the curve."""
    shape = np.asarray(_gm_bracket(jnp.asarray(np.asarray(tau) / tc)))
    return 0.5 * math.log(float(np.min(np.asarray(avar) / shape)))


def _tangent_start(tau, avar):
    """For each term, the largest coefficient it could have alone without exceeding the data
    anywhere (its tangent to the measured curve), and the tangency tau of the plateau; the
    Gauss-Markov term's correlation time at the curve's minimum (where a bump on a random
    walk's rise shows), as a tau / 1.9 (its ADEV peaks at tau = 1.89 Tc)."""
    t, a = np.asarray(tau), np.asarray(avar)
    q = np.min(np.sqrt(a * t**2 / 3.0))
    n = np.min(np.sqrt(a * t))
    b = np.min(np.sqrt(a * math.pi / (2.0 * _LN2)))
    k = np.min(np.sqrt(3.0 * a / t))
    r = np.min(np.sqrt(2.0 * a / t**2))
    f0 = 1.0 / t[np.argmin(a)]
    tc = t[np.argmin(a)] / 1.9
    g = math.exp(_markov_tangent(t, a, tc))
    return np.log(np.array([q, n, b, k, r, f0, g, tc]))


def _middle_tau(tau, avar) -> float:
    """The geometric middle of the taus below the curve's minimum [s]."""
    t = np.asarray(tau)
    return math.sqrt(t[0] * t[np.argmin(np.asarray(avar))])


def _middle_cutoff(tau, avar) -> float:
    """ln f0 at the geometric middle of the taus below the curve's minimum, 1 / (pi tau)."""
    return -math.log(math.pi * _middle_tau(tau, avar))


# ln Tc within this of the first or last tau counts as outside (a barrier at the first tau
# holds it a few hundredths below)
_EDGE_MARGIN = 0.05


def _unresolved_markov(theta, masks, d: _Design) -> np.ndarray:
    """Which solves (theta's leading axes, masks per problem) have a Gauss-Markov term whose Tc
    is not inside the taus. Below them the term is a white noise to them (N^2 = 2 G^2 Tc): on
    real curves such a term took the white noise's place (a sensor's filter, Tc a few ms),
    leaving N 2.5-15x below the published densities while following the curve as well. Above
    them it is a random walk (K^2 = 2 G^2 / Tc): in simulated logs of ARW + RRW it took K's place
    and its correlations between gyros. Either is the twin without G, which the selection has."""
    tau = np.asarray(d.tau)
    tc = np.asarray(theta)[..., _TC]
    lo, hi = math.log(tau.min()) + _EDGE_MARGIN, math.log(tau.max()) - _EDGE_MARGIN
    outside = (tc < lo) | (tc > hi)
    return (masks[..., _G] > 0.5) & outside
