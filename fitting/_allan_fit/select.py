"""Term selection: every non-empty subset of the requested terms (bias instability both as a plateau
and with a fitted cutoff f0) is fitted under one `vmap`, and the subset with the lowest BIC wins.
The stage-2 weights belong to one model, so when the pick under them is a different model, the
weights are recomputed under that one (and so on, a few rounds at most), and the models that
supplied weights are compared by their Gaussian likelihood under their own covariance
(chi^2 + ln det + penalty), among the self-consistent ones (each the pick under its own
weights) where there are any. Without this, an overfitted stage-1 pick (taus treated as
independent) could weigh the long taus wrongly for every candidate and drop a true random walk.

This module: each candidate's best start, the pick by information criterion, the model
average over every candidate (Buckland et al. 1997), and the selected fit's intervals widened
by the same unconditional standard error. A selected model's interval is conditional on the
selection: where the data hesitate between term sets that place a parameter differently, it
covers less than it claims (Tc of a Gauss-Markov term at 100 s, a random walk beyond it
described as K, a plateau B or a ramp from log to log: 84% for 95% intervals, 88% widened;
`benchmarks/RESULTS.md`). A Gauss-Markov pick without K is also stretched to the fit that adds
K back (`_rate_walk_widened`; 94% in those 50 logs, 92% in 200). The estimate itself keeps
the selection's bias there: ln Tc +0.055 (s.e. 0.016) at 100 s, unbiased (+0.010) told N, G, K.
"""

import math

import numpy as np

from .intervals import _PROFILE_SD_CAP, _param_cov
from .model import _G, _K, _N_THETA, _TC, _TERM_IDX


def _better_start(chi2, ok, nc):
    """Each candidate's best start: its index among the starts x nc solves (candidate m's
    starts are m, m + nc, ...) and its chi^2, inf where no start converged. Works on the last
    axis, so on one channel or on all."""
    c2 = np.where(ok, chi2, np.inf)
    first = np.argmin(c2.reshape(c2.shape[:-1] + (-1, nc)), axis=-2)  # ties: the earlier
    pick = first * nc + np.arange(nc)
    return pick, np.take_along_axis(c2, pick, axis=-1)


def _better_feasible_start(chi2, ok, feasible):
    """`_better_start` among the candidates with enough taus (`feasible`, one per candidate)."""
    nc = len(feasible)
    return _better_start(chi2, ok & np.tile(feasible, chi2.shape[-1] // nc), nc)


def _select(chi2, ok, feasible, k_free, penalty):
    """Best start per candidate, then the candidate with the lowest chi^2 + penalty * k."""
    pick, c2 = _better_feasible_start(chi2, ok, feasible)
    bic = c2 + k_free * penalty
    best = pick[np.arange(len(pick)), np.argmin(bic, axis=1)]
    return best, bic.min(axis=1)


def _candidates(theta, chi2, ok, jac, masks, feasible, k_free, penalty, n_tau):
    """Every candidate's BIC weight exp(-BIC / 2), normalised (the BIC's approximation to its
    posterior probability), and, for those with weight above 1e-8, its best start's ln
    parameters, their conditional variances and which it fits, each (nc, _N_THETA)."""
    nc = len(k_free)
    pick, c2_best = _better_feasible_start(chi2, ok, feasible)
    bic = c2_best + k_free * penalty
    w = np.where(np.isfinite(bic), np.exp(-0.5 * (bic - np.min(bic))), 0.0)
    w = w / w.sum()
    ln, var_ln = np.zeros((nc, _N_THETA)), np.zeros((nc, _N_THETA))
    active = np.zeros((nc, _N_THETA), bool)
    for m in np.flatnonzero(w > 1e-8):
        j = pick[m]
        active[m] = masks[j] > 0.5
        var_ln[m, active[m]] = np.diagonal(_param_cov(jac[j], active[m], c2_best[m], n_tau)[0])
        ln[m] = theta[j]
    return w, ln, var_ln, active


def _model_average(cands, z):
    """The candidates (`_candidates`) averaged: the averaged coefficients (a term a candidate
    leaves out counts as 0 there) and an interval from Buckland et al. (1997)'s unconditional
    standard error sum_m w_m sqrt(Var_m + (v_m - v_avg)^2), which carries the selection
    uncertainty the selected model's interval leaves out. Linear scale, clipped at 0. The
    Gauss-Markov correlation time, which only candidates with G have, is averaged over those
    (their weights renormalised): the last of the returned (mean, low, high) triples, None
    where no candidate with G carries weight."""
    w, ln, var_ln, active = cands
    idx = [*_TERM_IDX, _TC]
    vals = np.where(active[:, idx], np.exp(ln[:, idx]), 0.0)
    var = vals**2 * var_ln[:, idx]

    def buckland(w, vals, var):
        mean = w @ vals
        se = w @ np.sqrt(var + (vals - mean) ** 2)
        return mean, np.maximum(mean - z * se, 0.0), mean + z * se

    terms = buckland(w, vals[:, :-1], var[:, :-1])
    w_tc = np.where(active[:, _TC], w, 0.0)
    if w_tc.sum() <= 1e-8:
        return terms, None
    return terms, buckland(w_tc / w_tc.sum(), vals[:, -1], var[:, -1])


def _selection_widened(theta, lo, hi, on, cands):
    """The selected fit's interval (ln scale, `lo`/`hi` about `theta`) widened by the selection's
    uncertainty: each half-width times se_u / se, se the selected model's conditional standard
    error of the ln parameter and se_u = sum_m w_m sqrt(se^2 + (ln v_m - ln v_sel)^2) over the
    candidates with that parameter (their weights renormalised): Buckland et al. (1997)'s
    unconditional standard error about the selected estimate, with each candidate's own
    variance taken as the selected model's. The candidates' own Wald variances are left out:
    where a term is barely determined in a candidate (sd of ln B 133 in one) they are no
    variance at all and blew a well-determined interval up e^5-fold. se_u >= se, equal where
    one model carries the weight or the others agree with it; where the data hesitate between
    models that place a parameter differently (a random walk beyond a Gauss-Markov bump as K,
    as a plateau B or as a ramp: the selected intervals covered Tc in 84% of simulated logs)
    it spans them. Terms and Tc; not f0. Whether a term is there at all is `upper`'s and
    `averaged`'s."""
    w, ln, var_ln, active = cands
    lo, hi = np.array(lo, float), np.array(hi, float)
    sel = np.flatnonzero(np.all(active == on, axis=1) & (w > 1e-8))
    if not len(sel):
        return lo, hi
    s = sel[0]
    for i in [*_TERM_IDX, _TC]:
        has = active[:, i] & (w > 1e-8)
        if not on[i] or var_ln[s, i] <= 0.0 or has.sum() < 2:
            continue
        w_i = w[has] / w[has].sum()
        stretch = w_i @ np.sqrt(1.0 + (ln[has, i] - theta[i]) ** 2 / var_ln[s, i])
        lo[i] = theta[i] - stretch * (theta[i] - lo[i])
        hi[i] = theta[i] + stretch * (hi[i] - theta[i])
    return lo, hi


def _rate_walk_widened(lo, hi, mask, requested, fitted, masks, feasible, n_tau, z, tau):
    """A Gauss-Markov pick without the rate random walk: G's and Tc's intervals (ln scale)
    widened to span the Wald intervals of the candidate that adds K back (under the pick's
    weights, as every candidate is solved), where K was requested and that candidate
    converged with Tc inside the taus.

    Below Tc a Gauss-Markov term rises as a rate random walk does, so where K is weak in a
    log (it crosses the bump near the longest taus) a model without it lets Tc lengthen to
    take K's rise, and it wins by a wide margin (in one log of 50 at Tc = 100 s, N + G beat
    N + K + G by 38). The pick's interval, conditional on there being no K, then misses
    the truth on the low side, and the selection's weights, which give the nested model
    almost none, do not widen it (`_selection_widened`). The nested model holds the pick, so
    it describes the log whether K is there or not (the fit told N, G, K, with its own
    weights and profile intervals, covered Tc in 98% of those logs, against 88% selected);
    spanning both keeps the pick's estimate and takes in what the data still allow with K
    (Tc then covered in 94%, `benchmarks/RESULTS.md`). Where K is truly absent, the nested
    fit drives K to 0 and its Tc is the pick's, so little changes. The nested candidate's
    standard errors are capped at `_PROFILE_SD_CAP` in ln units: where K trades off with Tc
    along a nearly flat direction, pinv's variance is no variance at all (as the
    candidates' own variances in `_selection_widened`). Not applied to a misspecified fit,
    whose sandwich intervals already carry the discrepancy.

    `fitted` is (theta, chi2, ok, jac) of every start of every candidate, `masks` the
    candidates' (nc, _N_THETA). The estimate is left as the selection made it."""
    if not (mask[_G] > 0.5 and mask[_K] < 0.5 and requested[_K]):
        return lo, hi
    want = np.array(mask, float)
    want[_K] = 1.0
    match = np.flatnonzero(np.all(np.asarray(masks) == want, axis=1) & feasible)
    if not match.size:
        return lo, hi
    theta_all, chi2_all, ok_all, jac_all = fitted
    pick, c2 = _better_start(chi2_all, ok_all, len(masks))
    m = match[0]
    j = pick[m]
    theta_k = np.asarray(theta_all[j], float)
    if not (np.isfinite(c2[m]) and tau[0] <= np.exp(theta_k[_TC]) <= tau[-1]):
        return lo, hi
    on = want > 0.5
    var = np.zeros(_N_THETA)
    var[on] = np.diagonal(_param_cov(jac_all[j], on, c2[m], n_tau)[0])
    lo, hi = np.array(lo, float), np.array(hi, float)
    for i in (_G, _TC):
        if not np.isfinite(var[i]):
            continue
        half = z * min(math.sqrt(max(var[i], 0.0)), _PROFILE_SD_CAP)
        lo[i] = min(lo[i], theta_k[i] - half)
        hi[i] = max(hi[i], theta_k[i] + half)
    return lo, hi
