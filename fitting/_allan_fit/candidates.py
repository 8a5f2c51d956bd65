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

from .model import _F0, _G, _K, _LN2, _N_THETA, _TC, THETA, _Design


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
                with_f0[_F0] = 1.0
                masks.append(with_f0)
    return np.array(masks)


def _markov_twins(masks, m) -> list[int]:
    """The candidates a Gauss-Markov term in candidate `m` is confused with: `m` without it
    (beside white noise, it is one more white noise where Tc is short), and with a random
    walk in its place (where Tc is long). [] where `m` has no G."""
    masks = np.asarray(masks)
    if masks[m, _G] < 0.5:
        return []
    without = masks[m].copy()
    without[[_G, _TC]] = 0.0
    walk = without.copy()
    walk[_K] = 1.0
    return [int(i) for twin in (walk, without)
            for i in np.flatnonzero(np.all(masks == twin, axis=1))[:1]]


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


# ln Tc within this above the first tau counts as below it (a barrier at the first tau holds it
# a few hundredths below)
_EDGE_MARGIN = 0.05
# the two-sided 95% Wald interval of ln Tc must lie inside the taus for a selecting fit to
# place the term: a fixed level, so that the selection does not move with `confidence`
_TC_PLACED_Z = 1.959963984540054
# and the turn-over must show: the ADEV peak (at 1.89 Tc) and half a decade of its decline
# below the last tau, for Tc at the upper end of that interval
_TURNOVER = math.log(1.89) + 0.5 * math.log(10.0)


def _unresolved_markov(theta, masks, d: _Design, jac, chi2, n_tau) -> np.ndarray:
    """Which solves (theta's leading axes, masks per problem) have a Gauss-Markov term whose Tc
    the data do not place inside the taus. Below them the term is a white noise to them (N^2 =
    2 G^2 Tc): on real curves such a term took the white noise's place (a sensor's filter, Tc
    a few ms), leaving N 2.5-15x below the published densities while following the curve as
    well. Above them it is a random walk (K^2 = 2 G^2 / Tc). Either is the twin without G,
    which the selection has.

    From the solves' whitened Jacobians (`jac`, `chi2`, `n_tau`): the whole 95% Wald interval
    of ln Tc must be inside the taus, and at its upper end the turn-over must show: the ADEV
    peak (tau = 1.89 Tc) and half a decade of its decline before the last tau. Short of that
    the bump is a random walk whose last few estimates (1-3 degrees of freedom each) came out
    low, and the Gaussian likelihood can still prefer the term, whose covariance claims those
    estimates are more precise. On simulated ARW + RRW logs, with the estimate alone inside
    the taus a G took K's place in 9 of 50 logs (K's RMSE 0.35 against 0.08 without G)."""
    tau = np.asarray(d.tau)
    tc = np.asarray(theta)[..., _TC]
    lo, hi = math.log(tau.min()) + _EDGE_MARGIN, math.log(tau.max()) - _TURNOVER
    on = np.asarray(masks) > 0.5
    j = np.asarray(jac) * on[..., None, :]
    broken = ~np.all(np.isfinite(j), axis=(-1, -2))  # a failed solve (not ok anyway)
    j = np.where(broken[..., None, None], 0.0, j)
    with np.errstate(invalid="ignore", over="ignore"):
        cov = np.linalg.pinv(np.swapaxes(j, -1, -2) @ j)
        dof = np.maximum(n_tau - on.sum(-1), 1)
        scale = np.maximum(1.0, np.asarray(chi2) / dof)
        half = _TC_PLACED_Z * np.sqrt(np.clip(cov[..., _TC, _TC] * scale, 0.0, None))
    half = np.where(np.isfinite(half) & ~broken, half, np.inf)
    outside = (tc - half < lo) | (tc + half > hi)
    return on[..., _G] & outside
