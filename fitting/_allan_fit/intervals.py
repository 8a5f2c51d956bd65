"""Parameter uncertainty of a fit: likelihood-ratio (profile) intervals of the kept terms,
Wald intervals for f0, the covariance of the ln parameters, upper bounds on dropped terms
(from the fit that adds each back) and the lower bound of an unresolved cutoff f0. These are
conditional on the selected term set; `select._selection_widened` widens them where the
selection hesitates.
"""

import math

import jax.numpy as jnp
import numpy as np

from gyrojax import NoiseParams
from gyrojax._confidence import chi2_ppf
from gyrojax._noise import TERMS

from .model import _G, _N_THETA, _TC, _TERM_IDX, THETA
from .solve import _profile_batch


def _interval(theta, cov, active, z):
    sd = np.sqrt(np.clip(np.diagonal(cov), 0.0, None))
    return np.where(active, theta - z * sd, theta), np.where(active, theta + z * sd, theta)


# profile points either side of the estimate, in units of the Wald half-width z * sd: dense
# where a quadratic profile crosses (at 1), sparse out to where a term is nearly unresolved
_PROFILE_STEPS = np.array([0.25, 0.5, 0.75, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0, 3.0, 5.0, 8.0])


_REFINE = 6  # profile points added inside a wide gap where the crossing fell


_PROFILE_SD_CAP = 1.0  # ln units: the grid then reaches a factor e^(8 z) = 6e6 either side


def _profile_intervals(theta, cov, mask, y, w, d, chi2, dof, z):
    """Likelihood-ratio intervals of the kept terms' ln values: where the profile chi-square
    (the term held, the others refitted) rises z^2 above the fit's (scaled by chi^2/dof where
    that is above 1, as the covariance is). The Wald interval theta +- z sd assumes a chi-square
    quadratic in ln value; a weakly determined term's (a random walk seen in the last few
    taus) rises much more slowly towards small values than towards large ones, and the Wald
    interval then misses the truth on the low side of an estimate that came out high. f0 keeps
    its Wald interval. Returns (low, high) ln-parameter vectors; a term whose profile never
    crosses on the low side (it could be 0) gets -inf there."""
    active = mask > 0.5
    lo, hi = _interval(theta, cov, active, z)
    kept = [i for i in _TERM_IDX if active[i]]
    if not kept:
        return lo, hi
    # a term that collapsed towards 0 is flat in ln value (sd in the hundreds): its grid is
    # spaced as if its sd were _PROFILE_SD_CAP, or every point would lie beyond exp's range
    half = z * np.clip(np.sqrt(np.clip(np.diagonal(cov), 0.0, None)), 1e-6, _PROFILE_SD_CAP)

    def profile(points):  # [(term, signed offset in half-widths)] -> excess chi^2 at each
        thetas, holds = [], []
        for i, o in points:
            t0 = theta.copy()
            t0[i] += o * half[i]
            thetas.append(t0)
            holds.append(np.eye(_N_THETA)[i])
        row = _profile_batch(thetas, holds, [mask] * len(thetas), y, w, d) - chi2
        return np.where(np.isfinite(row), row, np.inf)

    crit = z * z * max(1.0, chi2 / dof)
    sides = [(i, sign) for i in kept for sign in (-1.0, 1.0)]
    excess = profile([(i, sign * s) for i, sign in sides for s in _PROFILE_STEPS])
    grids = {side: (_PROFILE_STEPS, e) for side, e in zip(sides, excess.reshape(len(sides), -1))}
    # a crossing in one of the grid's wide gaps (a steep, far from quadratic profile: a term
    # seen in the last few taus, or one that collapsed) is placed again from _REFINE points
    # inside the gap
    gaps = {}
    for side, (steps, e) in grids.items():
        cross = np.flatnonzero(e > crit)
        if cross.size and np.isfinite(e[cross[0]]):
            s0 = 0.0 if cross[0] == 0 else steps[cross[0] - 1]
            if steps[cross[0]] - s0 > 0.2:
                gaps[side] = np.linspace(s0, steps[cross[0]], _REFINE + 2)[1:-1]
    if gaps:
        fine = profile([(i, sign * s) for (i, sign), pts in gaps.items() for s in pts])
        for k, (side, pts) in enumerate(gaps.items()):
            steps, e = grids[side]
            order = np.argsort(np.concatenate([steps, pts]))
            grids[side] = (np.concatenate([steps, pts])[order],
                           np.concatenate([e, fine[k * _REFINE:(k + 1) * _REFINE]])[order])
    for (i, sign), (steps, e) in grids.items():
        bounds = lo if sign < 0 else hi
        step = _first_crossing(e, steps, crit, origin=0.0)
        if step is None:
            bounds[i] = -np.inf if sign < 0 else theta[i] + steps[-1] * half[i]
        else:
            bounds[i] = theta[i] + sign * step * half[i]
    return lo, hi


def _first_crossing(excess, steps, crit, origin):
    """Where a profile's excess chi-square (at increasing `steps`) first rises above `crit`,
    interpolated from the step before, or from `origin` (excess 0 there) when the first step
    already crosses; None when it never does. The interpolation is linear in sqrt(excess),
    the signed-root profile, which is exact for a quadratic profile; linear in the excess
    itself, a steeply convex one (a collapsed term's, rising 0.9 -> 53 over 2 ln units)
    put the bound 0.4 ln units short. A step whose refit failed (excess inf) counts as
    crossed at that step itself: no evidence puts the bound closer."""
    bad = np.flatnonzero(excess > crit)
    if bad.size == 0:
        return None
    j = bad[0]
    if not np.isfinite(excess[j]):
        return steps[j]
    s0, e0 = (origin, 0.0) if j == 0 else (steps[j - 1], max(excess[j - 1], 0.0))
    r0, r1 = math.sqrt(e0), math.sqrt(excess[j])
    return s0 + (steps[j] - s0) * (math.sqrt(crit) - r0) / (r1 - r0)


def _param_cov(jac, active, chi2, n_tau):
    """Covariance of the fitted ln-parameters, (J^T J)^-1 of the whitened residuals, scaled
    by chi^2/dof where the model fits worse than chance; and the degrees of freedom."""
    j = jac[:, active]
    dof = max(n_tau - int(active.sum()), 1)
    return np.linalg.pinv(j.T @ j) * max(1.0, chi2 / dof), dof


def _upper_bounds(theta, mask, requested, y, w, d, chi2, dof, z, start, high) -> NoiseParams:
    """Upper confidence bounds of every term: `ci_high` for the kept ones; for a term the
    selection dropped, a profile bound: the largest value of that term, added to the kept set
    and held while the others refit, whose chi-square stays within z^2 of the selected fit
    (scaled by chi^2/dof where that is above 1, as the intervals are). A term near zero is
    flat in ln space, so a Wald bound there would be meaningless."""
    values = {t: float(getattr(high, t)) for t in TERMS}
    for i in _TERM_IDX:
        if mask[i] < 0.5 and not requested[i]:
            values[THETA[i]] = np.nan
    # only the requested terms are profiled: the others were never candidates
    dropped = [i for i in _TERM_IDX if mask[i] < 0.5 and requested[i]]
    if not dropped:
        return NoiseParams(**values, f0=float(high.f0), Tc=float(high.Tc))
    crit = z * z * max(1.0, chi2 / dof)
    # from 10^-5 to 10^4 times the largest value the term could have alone, judged by the
    # measured curve: one low, one-cluster estimate at the longest tau can put that value
    # (the tangent start) far below what the other taus allow, so the grid reaches far above
    grid = np.linspace(-5.0, 4.0, 37) * math.log(10.0)  # x1.78 steps, crossing interpolated
    thetas, masks, holds = [], [], []
    for i in dropped:
        want = mask.copy()
        want[i] = 1.0
        hold = np.zeros(_N_THETA)
        hold[i] = 1.0
        if i == _G:  # the added Gauss-Markov term's Tc is fitted with the rest, from its start
            want[_TC] = 1.0
        for g in grid:
            t0 = theta.copy()
            t0[i] = start[i] + g
            if i == _G:
                t0[_TC] = start[_TC]
            thetas.append(t0)
            masks.append(want)
            holds.append(hold)
    prof = _profile_batch(thetas, holds, masks, y, w, d).reshape(len(dropped), -1)
    for row, i in zip(prof, dropped):
        excess = np.where(np.isfinite(row), row - chi2, np.inf)
        lnv = _first_crossing(excess, grid, crit, origin=grid[0])
        # never excluded on the grid: no bound
        values[THETA[i]] = math.inf if lnv is None else float(np.exp(start[i] + lnv))
    return NoiseParams(**values, f0=float(high.f0), Tc=float(high.Tc))


def _f0_lower_bound(theta, mask, y, w, d, chi2_plateau, confidence, tau, fs):
    """Smallest f0 whose profile chi-square stays within the chi2_1 quantile of the best fit."""
    crit = float(chi2_ppf(jnp.asarray(confidence), jnp.asarray(1.0)))
    hi = fs / 2 if d.discrete else 100.0 / float(np.min(tau))
    grid = np.geomspace(0.01 / float(np.max(tau)), hi, 40)
    masks = np.tile(mask, (len(grid), 1))
    masks[:, 5] = 1.0
    theta0 = np.tile(theta, (len(grid), 1))
    theta0[:, 5] = np.log(grid)
    holds = np.zeros_like(masks)
    holds[:, 5] = 1.0
    chi2 = _profile_batch(theta0, holds, masks, y, w, d)
    ok = chi2 - chi2_plateau <= crit
    return float(grid[np.argmax(ok)]) if ok.any() else float(hi)
