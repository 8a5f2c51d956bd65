"""Noise-model identification from an Allan variance: weighted nonlinear least squares in log
space with optimistix, automatic term selection, and parameter uncertainty.

The fit minimises || W (ln model(theta) + b - ln avar) / s ||^2 over
theta = ln(Q, N, B, K, R, f0), where b = psi(edf/2) - ln(edf/2) and s^2 = psi'(edf/2) are the
mean and variance of ln(chi^2_edf / edf): at the long taus, with few degrees of freedom, the log
of an AVAR estimate is biased low (by 0.37 at edf = 3), not just noisy, and leaving that out
biases the long-tau terms (K, R) low.

Weights and the correlation between taus. Stage 1 uses each tau's EDF from the measured curve
(`AllanVariance.edf`) and treats taus as independent, to get a first model. Overlapping AVAR
estimates at neighbouring taus are strongly correlated (0.6 for white noise at a tau ratio of
1.8, still 0.4 for a rate random walk at a ratio of 10), so stage 2 recomputes, under the
stage-1 model, the exact EDF and correlation matrix of the estimates for this log length
(`gyrojax.estimator_covariance`) and refits with W the inverse Cholesky factor of that
correlation: a generalised least-squares fit whose whitened residuals are close to independent
N(0, 1), so chi-square, the information criterion and the parameter covariance (J^T J)^-1 are
honest. Where the best model still leaves chi^2/dof > 1 (real sensors are not the model), the
covariance is scaled by chi^2/dof.

Term selection: every non-empty subset of the requested terms (bias instability both as a plateau
and with a fitted cutoff f0) is fitted under one `vmap`, and the subset with the lowest BIC wins.
The stage-2 weights belong to one model, so when the pick under them is a different model, the
weights are recomputed under that one (and so on, a few rounds at most), and the models that
supplied weights are compared by their Gaussian likelihood under their own covariance
(chi^2 + ln det + penalty), among the self-consistent ones (each the pick under its own
weights) where there are any. Without this, an overfitted stage-1 pick (taus treated as
independent) could weigh the long taus wrongly for every candidate and drop a true random walk.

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

When the model is not the curve's. GLS under the covariance of a model that is not the truth
weighs differences between taus over their level: with correlations of 0.99 between
neighbours, a fit can run above every data point around the minimum and still score well
(on the DJI A3 x axis the GLS fit missed the curve by a factor 30 in AVAR, chi^2/dof 1.3e5).
The GLS residuals, whitened, should be independent N(0, 1): their chi-square beyond the 99.9%
point of chi^2_dof, or fewer sign runs than a one-sided 0.1% Wald-Wolfowitz test allows, rejects
the model (`misspecified`). The fit is then redone with independent weights 1 / (sd_i^2 + t^2):
sd_i the ln AVAR's own sampling error, t^2 a model discrepancy shared by all taus, estimated by
Paule-Mandel (sum e_i^2 / (sd_i^2 + t^2) = n - k, the heterogeneity estimator of
meta-analysis), every candidate refitted and re-selected by the information criterion at the
pick's t^2 until the pick and t^2 settle. Where the discrepancy dominates, the weights are
uniform in ln AVAR and the fit stays close to every tau (the median |ln(model / AVAR)| of the
five real IMUs' 15 axes went from 0.02-3.5 to 0.02-0.04); where the model fits, t^2 = 0 and the
weights are the estimates' own. Its intervals are Wald intervals from the sandwich covariance
(J^T J)^-1 J^T S J (J^T J)^-1 of the whitened Jacobian J, with S the covariance of the ln AVAR
errors: the estimates' own correlated sampling errors (`estimator_covariance` under the fitted
model) plus the discrepancy, t^2 with a correlation exp(-|ln tau_i - ln tau_j| / l) whose
length l comes from the residuals' lag-one correlation (a discrepancy is a bump over a decade,
not independent from tau to tau). A curve still missed by a median of more than 0.25 in ln AVAR
gets a "misfit" status instead of a line drawn above the data.
"""

import dataclasses
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.scipy.special import digamma, ndtri, polygamma
from jaxtyping import Array, Float

from gyrojax import AllanVariance, NoiseParams, estimator_covariance, units
from gyrojax._allan import check_allan
from gyrojax._args import check_fs, real
from gyrojax._confidence import chi2_ppf
from gyrojax._io import json_number
from gyrojax._noise import (
    FIELDS,
    PARAM_UNITS,
    TERMS,
    _bias_instability_factor,
    _discrete_bi_excess,
    _gm_bracket,
    _gm_discrete_excess,
)

PARAMS = FIELDS
# The fitted vector theta is ln of these; a mask of the same length says what is on. Tc is on
# wherever G is (a Gauss-Markov term is its pair).
THETA = ("Q", "N", "B", "K", "R", "f0", "G", "Tc")
_N_THETA = len(THETA)
_TERM_IDX = tuple(THETA.index(t) for t in TERMS)  # the terms' places in theta
_F0, _G, _TC = THETA.index("f0"), THETA.index("G"), THETA.index("Tc")
_LN2 = math.log(2.0)
_PRIOR_SD = 20.0  # ln units: a weak prior that only keeps unsupported terms finite
_N_U = 96  # grid of the discrete flicker correction in ln(u0)


class FitError(RuntimeError):
    """A fit that cannot be done or did not converge (with `throw=True`)."""


class _Design(eqx.Module):
    """What the model needs of the data, precomputed once per tau grid."""

    tau: Array
    m: Array
    dt: Array
    discrete: bool = eqx.field(static=True)
    log_u: Array  # grid of ln(u0), u0 = pi min(f0, fs/2) / fs
    excess: Array  # discrete flicker correction I(m, u0) / m^2 on that grid, (n_tau, n_u)
    # a cutoff below 1 / (pi tau_max) puts every tau on the flicker's tau^2 flank, where B and
    # f0 trade off along a ramp-like curve: the fit keeps f0 above it
    log_f0_min: Array
    log_tc_range: Array  # ln Tc the fit keeps within: the first fitted tau to 10x the last


@jax.jit
def _excess_table(m, log_u):
    """The discrete flicker correction on the ln(u0) grid, (n_tau, n_u): one compiled program
    (run eagerly, each of its operations was dispatched and compiled on its own: 7 s on a
    process's first fit, 2 s on each later one)."""
    u = jnp.exp(log_u)
    return jax.vmap(lambda uu: _discrete_bi_excess(m, jnp.full_like(m, uu)), out_axes=1)(u)


def _design(tau, fs, discrete: bool) -> _Design:
    tau = jnp.asarray(tau, jnp.float64)
    dt = jnp.asarray(1.0 / fs, jnp.float64)
    m = tau / dt
    log_u = jnp.linspace(math.log(0.5 * math.pi * 1e-6), math.log(0.5 * math.pi), _N_U)
    if discrete:
        excess = _excess_table(m, log_u)
    else:
        excess = jnp.zeros((m.shape[0], _N_U))
    return _Design(tau=tau, m=m, dt=dt, discrete=discrete, log_u=log_u, excess=excess,
                   log_f0_min=-jnp.log(jnp.pi * jnp.max(tau)),
                   log_tc_range=jnp.log(jnp.stack([jnp.min(tau), 10.0 * jnp.max(tau)])))


def _params_from_theta(theta, mask) -> NoiseParams:
    """mask (ordered as THETA): which terms are on, whether f0 is fitted (else the plateau)."""
    v = jnp.exp(theta)
    on = mask > 0.5
    return NoiseParams(Q=jnp.where(on[0], v[0], 0.0), N=jnp.where(on[1], v[1], 0.0),
                       B=jnp.where(on[2], v[2], 0.0), K=jnp.where(on[3], v[3], 0.0),
                       R=jnp.where(on[4], v[4], 0.0), f0=jnp.where(on[5], v[5], jnp.inf),
                       G=jnp.where(on[6], v[6], 0.0), Tc=jnp.where(on[6], v[7], jnp.inf))


def _bracket(theta5, on5, d: _Design):
    """The bias-instability bracket of `_log_avar` per tau (1 on the plateau) as a function of
    theta5 = ln f0, with f0 fitted where `on5`."""
    if d.discrete:
        f0 = jnp.where(on5, jnp.exp(theta5), jnp.inf)
        u0 = jnp.pi * jnp.minimum(f0, 0.5 / d.dt) * d.dt
        lu = jnp.log(u0)
        # linear interpolation on the uniform ln(u0) grid: one index for every tau's row
        h = d.log_u[1] - d.log_u[0]
        pos = jnp.clip((lu - d.log_u[0]) / h, 0.0, _N_U - 1.0)
        lower = jnp.minimum(jnp.floor(pos), _N_U - 2.0)
        frac = pos - lower
        i = lower.astype(jnp.int32)
        table = d.excess[:, i] * (1.0 - frac) + d.excess[:, i + 1] * frac
        # below the table the correction falls as u0^4 (and is negligible there)
        table = table * jnp.exp(4.0 * jnp.minimum(lu - d.log_u[0], 0.0))
        return _bias_instability_factor(d.m * u0) + table / _LN2
    x = jnp.pi * jnp.where(on5, jnp.exp(theta5), 1.0) * d.tau
    return jnp.where(on5, _bias_instability_factor(x), 1.0)


def _markov_shape(theta7, d: _Design):
    """The Gauss-Markov AVAR / G^2 per tau as a function of theta7 = ln Tc."""
    tc = jnp.exp(theta7)
    shape = _gm_bracket(d.tau / tc)
    if d.discrete:
        shape = shape + _gm_discrete_excess(d.m, d.dt / (2.0 * tc))
    return shape


def _avar_terms(theta, mask, d: _Design, bracket, markov):
    """The six terms of the model AVAR per tau (Q, N, B, K, R, G), (6, n_tau), 0 where a term
    is off."""
    on = mask > 0.5
    q2, n2, b2, k2, r2, g2 = (jnp.where(on[i], jnp.exp(2.0 * theta[i]), 0.0) for i in _TERM_IDX)
    tau = d.tau
    rrw = tau / 3.0 + (d.dt**2 / (6.0 * tau) if d.discrete else 0.0)
    return jnp.stack([3.0 * q2 / tau**2, n2 / tau, (2.0 * _LN2 / jnp.pi) * b2 * bracket,
                      k2 * rrw, r2 * tau**2 / 2.0, g2 * markov])


@jax.custom_jvp
def _log_avar(theta, mask, d: _Design):
    """ln of the model AVAR (the same formulas as `gyrojax.avar_model`, with the discrete
    flicker correction read from a precomputed table instead of integrated per call).

    Differentiable in theta (not in mask or d), by the analytic Jacobian of `_log_avar_jvp`.
    """
    return jnp.log(jnp.sum(_avar_terms(theta, mask, d, _bracket(theta[5], mask[5] > 0.5, d),
                                       _markov_shape(theta[_TC], d)), axis=0))


@_log_avar.defjvp
def _log_avar_jvp(primals, tangents):
    """Each term is exp(2 theta_i) times a function of tau (and of f0 for B), so its column of
    d ln AVAR / d theta is 2 term_i / AVAR, and f0's comes from one JVP of the bracket. The
    Jacobian is built once from the primal values: automatic forward mode, batched over six
    tangents, took 5x the cost of the model itself, and every Levenberg-Marquardt step
    materialises it."""
    theta, mask, d = primals
    on5 = mask[5] > 0.5
    bracket, d_bracket = jax.jvp(lambda t5: _bracket(t5, on5, d), (theta[5],),
                                 (jnp.ones_like(theta[5]),))
    markov, d_markov = jax.jvp(lambda t7: _markov_shape(t7, d), (theta[_TC],),
                               (jnp.ones_like(theta[_TC]),))
    terms = _avar_terms(theta, mask, d, bracket, markov)
    avar = jnp.sum(terms, axis=0)
    b_coeff = (2.0 * _LN2 / jnp.pi) * jnp.where(mask[2] > 0.5, jnp.exp(2.0 * theta[2]), 0.0)
    g_coeff = jnp.where(mask[_G] > 0.5, jnp.exp(2.0 * theta[_G]), 0.0)
    jac = jnp.concatenate([2.0 * terms[:5], (b_coeff * d_bracket)[None], 2.0 * terms[5:],
                           (g_coeff * d_markov)[None]]) / avar  # (8, n_tau), ordered as THETA
    return jnp.log(avar), tangents[0] @ jac


def _fit_residuals(theta, mask, y, w, d: _Design):
    """Whitened residuals of ln AVAR. y = (ln avar, edf) per tau; w whitens their correlation.

    ln of a chi^2_nu / nu variable has mean psi(nu/2) - ln(nu/2) and variance psi'(nu/2): at
    the long taus (few degrees of freedom) the log-AVAR is biased low (by 0.37 at nu = 3), not
    just noisier, and leaving that out biases the long-tau terms (K, R) low.
    """
    half = 0.5 * y[1]
    bias = digamma(half) - jnp.log(half)
    sd = jnp.sqrt(polygamma(1, half))
    return w @ ((_log_avar(theta, mask, d) + bias - y[0]) / sd)


def _residuals(theta, args):
    mask, theta0, y, w, d = args
    prior = (theta - theta0) / _PRIOR_SD
    barrier = jnp.where(mask[5] > 0.5, 1e2 * jnp.maximum(d.log_f0_min - theta[5], 0.0), 0.0)
    # Tc below the taus makes the term a white noise there (it took N's place on real curves),
    # beyond 10x them a random walk whose G and Tc trade off along a flat valley: the fit
    # keeps Tc within reach of the data
    tc_out = jnp.maximum(d.log_tc_range[0] - theta[_TC], 0.0) + jnp.maximum(
        theta[_TC] - d.log_tc_range[1], 0.0)
    tc_barrier = jnp.where(mask[_G] > 0.5, 1e2 * tc_out, 0.0)
    return jnp.concatenate([_fit_residuals(theta, mask, y, w, d), prior, barrier[None],
                            tc_barrier[None]])


# Tolerances of 1e-6 on the step in ln parameters and on the residuals: fits match those at
# 1e-8 to 1e-7 relative (in benchmark logs of all three scenarios, and chi^2 to 1e-5), far
# inside their statistical error, with a quarter fewer steps (median 39 against 54).
_SOLVER = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
# Levenberg-Marquardt steps per pass, and passes. Under vmap a batch of solves runs until its
# slowest member stops, and the slowest (a term drifting to 0 along a flat direction) take
# 4-8x the median's ~40 steps: so every solve gets one pass, and only the ones still running
# continue, from where they stopped, in small batches of their own. Passes of 50 steps (not
# 100) leave twice the solves for the later passes and are still 13% faster in all.
_STEPS = 50
_PASSES = 8
# Batches of 4 solves: on XLA:CPU a batch's cost is its size times its slowest member's steps,
# and the later passes and profiles often hold a few solves (a batch of 64 was mostly
# padding). Warm fits 1.15-2x faster than in batches of 64 on 2 CPU cores; 4 beat 1, 2, 8, 16
# and 32 too (benchmarks/RESULTS.md). Tuned on CPU: an accelerator, with its fixed cost per
# call, may want larger batches.
_FLAT_BATCH = 4


def _residuals_and_jacobian(theta, mask, y, w, d: _Design):
    return (_fit_residuals(theta, mask, y, w, d),
            jax.jacfwd(lambda t: _fit_residuals(t, mask, y, w, d))(theta))


def _outcome(sol, r) -> tuple[Array, Array]:
    """(converged with finite residuals, stopped at the step limit) of one solve."""
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(r))
    # not RESULTS.max_steps_reached, which optimistix inherits from lineax (a linear solve's):
    # it never matched, so no solve was continued and every one at the limit was discarded
    return ok, sol.result == optx.RESULTS.nonlinear_max_steps_reached


# A term whose removal changes chi^2 by less than this has vanished from the fit: far below
# any decision the fit makes with chi^2 (a term's BIC penalty is ln n_tau >= 2, an interval's
# critical value z^2 >= 1).
_VANISHED = 1e-3


def _has_vanished_term(theta, hold, mask, y, w, d: _Design):
    """Whether a fitted (on, not held) term no longer matters: turning it off changes chi^2
    by less than _VANISHED. Such a solve is a smaller model's with a term drifting to 0
    along a flat direction, held only by the weak prior; Levenberg-Marquardt's damping makes
    that drift last hundreds of steps."""
    r = _fit_residuals(theta, mask, y, w, d)
    chi2 = jnp.sum(r * r)

    def change_without(i):
        r_i = _fit_residuals(theta, mask.at[i].set(0.0), y, w, d)
        return jnp.abs(jnp.sum(r_i * r_i) - chi2)

    idx = jnp.asarray(_TERM_IDX)
    free = (mask[idx] > 0.5) & (hold[idx] < 0.5)
    return jnp.any(free & (jax.vmap(change_without)(idx) < _VANISHED))


_has_vanished_terms = eqx.filter_jit(jax.vmap(_has_vanished_term,
                                              in_axes=(0, 0, 0, 0, 0, None)))


def _batches(idx):
    """`idx` (rows of index tuples) in batches of _FLAT_BATCH: (rows, padded key), the last
    batch padded by repeating its first row, so that every batch has one compiled shape."""
    for lo in range(0, len(idx), _FLAT_BATCH):
        rows = idx[lo:lo + _FLAT_BATCH]
        pad = np.concatenate([rows, np.repeat(rows[:1], _FLAT_BATCH - len(rows), 0)])
        yield rows, tuple(pad.T)


def _continue_passes(out, anchor, problem, solve, n_more, solved=True):
    """Run further passes on the problems of `out` (arrays whose leading axes index them,
    last iterate first, the step-limit flag last) that stopped at the step limit, in
    batches of _FLAT_BATCH. `problem(key)` gives the per-problem arguments after (start,
    anchor), (hold, mask, y, w, d), for `key`, a tuple of index arrays (one per leading
    axis); `solve` is the vmapped pass. A problem with a vanished term is not continued: it
    stays unconverged with the last pass's values (in the fit, the smaller model without that
    term stands for it; a profile point keeps that pass's chi^2). `solved=False`: `out`
    holds the starts, every one still to be solved, and none is checked before its first
    pass."""
    more = out[-1]
    for k in range(n_more):
        if solved or k:
            for rows, key in _batches(np.argwhere(more)):
                stop = np.asarray(_has_vanished_terms(jnp.asarray(out[0][key]), *problem(key)))
                more[tuple(rows.T)] &= ~stop[:len(rows)]
        todo = np.argwhere(more)
        if todo.size == 0:
            break
        for rows, key in _batches(todo):
            res = solve(jnp.asarray(out[0][key]), jnp.asarray(anchor[key]), *problem(key))
            for a, v in zip(out, res):
                a[tuple(rows.T)] = np.asarray(v)[:len(rows)]
        more = out[-1]
    return out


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


class AllanFit(eqx.Module):
    """A fitted noise model with its uncertainty.

    **Fields:**

    - `params`, `ci_low`, `ci_high`: estimate and two-sided interval at level `confidence`, as
      `NoiseParams` in the data's rate unit and seconds: likelihood-ratio (profile) intervals
      for the terms, Wald for f0. Terms that were not kept are 0 in all three. When the
      bias-instability cutoff is not resolved, `params.f0` is inf and `ci_low.f0` is its
      lower bound.
    - `upper`: an upper bound on every term: `ci_high` where the term was kept; where it was
      dropped, the upper end of its interval in the fit that adds it back ("K < upper.K": what
      the log still allows).
    - `averaged`, `averaged_low`, `averaged_high`: the model-averaged estimate over every
      candidate term set (weights exp(-BIC / 2); a term a candidate leaves out is 0 there)
      and its interval with the selection uncertainty included (Buckland et al. 1997); f0 as
      in `params`; Tc averaged over the candidates with G. Use it where a term is near the
      edge of detection, or where the selection hesitates between terms.
    - `terms`: the kept terms; `f0_resolved`: whether f0 was fitted; `tc_resolved`: whether
      the Gauss-Markov correlation time lies inside the taus (else G and Tc trade off along
      a random walk's or a white noise's line, and only their product is told).
    - `cov_log`: covariance of ln(Q, N, B, K, R, f0, G, Tc) (zero rows for what was not
      fitted).
    - `status`: `"success"`, `"success (the model is not the curve's ...)"` for a
      misspecified fit, `"misfit: ..."` where even that misses the curve by a median of more
      than 0.25 in ln AVAR, or what went wrong; `chi2`, `dof`: chi-square of the GLS fit under
      the estimates' own covariance (far above `dof`: the model is not the curve's); `bic`:
      chi^2 + penalty under the fit's own weights (the discrepancy fit's where misspecified);
      `residuals`: whitened residuals per tau (about N(0, 1) each when the model fits).
    - `misspecified`: whether the GLS residuals rejected the model (chi^2 or too few sign
      runs, each at 0.1%), so that the fit is the discrepancy fit; `discrepancy`: its model
      discrepancy, the standard deviation in ln AVAR the model leaves unexplained (0 else).
    - `median_abs_log`, `max_abs_log`: the median and largest |ln(model / measured AVAR)| over
      the fitted taus: how closely the curve drawn follows the data.
    - `tau`, `avar`: the data fitted; `fs`, `discrete`: the model form used.
    """

    params: NoiseParams
    ci_low: NoiseParams
    ci_high: NoiseParams
    upper: NoiseParams
    averaged: NoiseParams
    averaged_low: NoiseParams
    averaged_high: NoiseParams
    cov_log: Float[Array, "8 8"]
    residuals: Float[Array, " tau"]
    tau: Float[Array, " tau"]
    avar: Float[Array, " tau"]
    chi2: float = eqx.field(static=True)
    dof: int = eqx.field(static=True)
    bic: float = eqx.field(static=True)
    terms: tuple = eqx.field(static=True)
    f0_resolved: bool = eqx.field(static=True)
    status: str = eqx.field(static=True)
    confidence: float = eqx.field(static=True)
    fs: float = eqx.field(static=True)
    discrete: bool = eqx.field(static=True)
    tc_resolved: bool = eqx.field(static=True, default=False)
    misspecified: bool = eqx.field(static=True, default=False)
    discrepancy: float = eqx.field(static=True, default=0.0)
    median_abs_log: float = eqx.field(static=True, default=math.nan)
    max_abs_log: float = eqx.field(static=True, default=math.nan)

    def quality(self) -> dict:
        """How closely the fitted curve follows the data, JSON-ready: median and largest
        |ln(model / measured AVAR)| [1] over the fitted taus, whether the model was rejected
        as the curve's (misspecified) and its model discrepancy [1, ln AVAR]."""
        return {"median_abs_log_avar": json_number(self.median_abs_log),
                "max_abs_log_avar": json_number(self.max_abs_log),
                "misspecified": self.misspecified,
                "discrepancy_log_avar": json_number(self.discrepancy),
                "describes_curve": not self.status.startswith("misfit")}

    def to_datasheet(self, unit: str) -> dict:
        """Estimate and interval in datasheet units: {name: (value, low, high, unit)}."""
        est, lo, hi = (units.to_datasheet(p, unit) for p in (self.params, self.ci_low,
                                                             self.ci_high))
        return {f: (float(getattr(est, f)), float(getattr(lo, f)), float(getattr(hi, f)),
                    units.DATASHEET_UNITS[f]) for f in PARAMS}

    def to_kalibr(self, unit: str) -> dict:
        """Kalibr's `gyroscope_noise_density` (N) and `gyroscope_random_walk` (K), SI."""
        return {k: float(v) for k, v in units.to_kalibr(self.params, unit).items()}

    def to_json(self, unit: str) -> dict:
        """Value, interval, upper bound and unit of every parameter, in `unit` and seconds.

        Standard JSON: an infinite or undefined number is `null` (an unresolved f0 has value
        and high `null`, its lower bound in `low`, and `"resolved": false`).
        """
        units.rate_factor(unit)  # an unknown unit is an error here too, not a label
        out = {}
        for f in PARAMS:
            out[f] = {"value": json_number(getattr(self.params, f)),
                      "low": json_number(getattr(self.ci_low, f)),
                      "high": json_number(getattr(self.ci_high, f)),
                      "unit": PARAM_UNITS[f].format(u=unit)}
            if f in TERMS:
                out[f]["kept"] = f in self.terms
                out[f]["upper"] = json_number(getattr(self.upper, f))
        out["f0"]["resolved"] = self.f0_resolved
        out["Tc"]["resolved"] = self.tc_resolved
        return out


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


_residuals_and_jacobians = eqx.filter_jit(jax.vmap(_residuals_and_jacobian,
                                                   in_axes=(0, 0, 0, 0, None)))


def _solve_flat(start, anchor, hold, mask, y, w, d):
    """One pass for a batch of problems: the held-term pass (with nothing held: one compiled
    solver for the fit and every profile), then the residuals and Jacobian."""
    theta, chi2, ok, more = _profile(start, anchor, hold, mask, y, w, d)
    r, jac = _residuals_and_jacobians(theta, mask, y, w, d)
    return theta, chi2, r, jac, ok, more


def _solve_all(theta0, masks, y, w, d):
    """Every channel (y, w) x every problem (theta0 row, mask) from theta0, to convergence or
    _PASSES passes, in batches of _FLAT_BATCH that mix channels: one compiled solver shape
    for any number of channels (a (channels x problems) vmap compiled anew, 6-15 s, for
    every channel count). (theta, chi2, r, jac, ok) as numpy arrays, channels first."""
    anchor = np.asarray(theta0)
    n_ch, n_prob = anchor.shape[:2]
    n_pad = y.shape[-1]
    out = [anchor.copy(), np.full((n_ch, n_prob), np.inf), np.zeros((n_ch, n_prob, n_pad)),
           np.zeros((n_ch, n_prob, n_pad, _N_THETA)), np.zeros((n_ch, n_prob), bool),
           np.ones((n_ch, n_prob), bool)]
    masks_np = np.asarray(masks)
    # a problem identical to an earlier one of its channel (a fit with few candidates repeats
    # its nested start in every extra start slot) is solved once and copied
    rows = np.concatenate([anchor, np.broadcast_to(masks_np, anchor.shape)], axis=-1)
    first = np.empty((n_ch, n_prob), int)
    for c in range(n_ch):
        _, idx, inv = np.unique(rows[c], axis=0, return_index=True, return_inverse=True)
        first[c] = idx[inv.ravel()]
    out[-1] = first == np.arange(n_prob)

    def problem(key):
        c, j = key
        return jnp.zeros((len(j), _N_THETA)), jnp.asarray(masks_np[j]), y[c], w[c], d

    out = _continue_passes(out, anchor, problem, _solve_flat, _PASSES, solved=False)
    return [a[np.arange(n_ch)[:, None], first] for a in out[:5]]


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


_EIG_FLOOR = 1e-2
_FEW_CANDIDATES = 2  # up to this many candidates (the terms given), _EXTRA_CUTOFFS starts more
_EXTRA_CUTOFFS = 4
_WEIGHT_ROUNDS = 4  # at most this many weight models per fit (almost always 1 or 2)


def _whitening(cov_ln: np.ndarray, edf: np.ndarray) -> tuple[np.ndarray, float]:
    """W with W^T W = P^-1 for the modelled correlation matrix P of the AVAR estimates, and
    the log-determinant of the residuals' covariance (for comparing weight models).

    P's eigenvalues are floored at 1%: neighbouring taus are correlated up to 0.99+ and P
    comes from the fitted, not the true, model, so directions with less variance than that
    would weigh the data by the model's own error.
    """
    sd = np.sqrt(np.diagonal(cov_ln))
    with np.errstate(invalid="ignore", divide="ignore"):  # a noiseless ramp: sd 0, no fit
        corr_model = cov_ln / np.outer(sd, sd)
    if not np.all(np.isfinite(corr_model)):
        return np.full(cov_ln.shape, np.nan), np.inf
    ev, vec = np.linalg.eigh(corr_model)
    ev = np.maximum(ev, _EIG_FLOOR)
    corr = (vec * ev) @ vec.T
    # ln det of the covariance of the whitened log residuals' scale: the floored correlation
    # and the per-tau log-chi^2 standard deviations the residuals are divided by
    logdet = np.sum(np.log(ev)) + np.sum(np.log(np.asarray(polygamma(1, 0.5 * edf))))
    return np.linalg.solve(np.linalg.cholesky(corr), np.eye(len(sd))), float(logdet)


def _bucket(n_tau: int) -> int:
    return 32 * math.ceil(n_tau / 32)


def _pad_y(y, n_pad):
    """(..., 2, n_tau) -> (..., 2, n_pad), the last tau's values repeated (kept finite; their
    weight is zero)."""
    return np.pad(y, [(0, 0)] * (y.ndim - 1) + [(0, n_pad - y.shape[-1])], mode="edge")


def _pad_w(w, n_pad):
    """(..., n_tau, n_tau) whitening -> (..., n_pad, n_pad) with zero rows and columns for the
    padding: the padded taus have zero residuals and contribute nothing."""
    extra = n_pad - w.shape[-1]
    return np.pad(w, [(0, 0)] * (w.ndim - 2) + [(0, extra), (0, extra)])


# Misspecification: the GLS fit's whitened residuals should be N(0, 1) and independent. Its
# chi^2 beyond the 99.9% point of chi^2_dof, or fewer sign runs than a one-sided 0.1% runs test
# allows, says the model is not the curve's: the fit then switches to the discrepancy fit.
_MISFIT_P = 1e-3
_MISFIT_Z = float(ndtri(_MISFIT_P))
_ROBUST_ROUNDS = 4
# A curve whose fitted model misses half of its taus by more than this in ln AVAR (28%, 13% in
# ADEV) is not described by the model: the status says so
_MISFIT_MEDIAN = 0.25


def _runs_z(r) -> float:
    """Wald-Wolfowitz z of the sign runs of `r` (negative: fewer runs than chance)."""
    pos = r > 0
    n1, n2 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n2 == 0:
        return -math.inf
    n = n1 + n2
    runs = 1 + int(np.sum(pos[1:] != pos[:-1]))
    mean = 2.0 * n1 * n2 / n + 1.0
    var = 2.0 * n1 * n2 * (2.0 * n1 * n2 - n) / (n * n * (n - 1.0))
    return (runs - mean) / math.sqrt(max(var, 1e-12))


def _is_misspecified(r, chi2: float, dof: int) -> bool:
    """Whether the GLS fit's whitened residuals `r` reject the model (see _MISFIT_P)."""
    crit = float(chi2_ppf(jnp.asarray(1.0 - _MISFIT_P), jnp.asarray(float(dof))))
    return bool(chi2 > crit or _runs_z(r) < _MISFIT_Z)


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


def _raw_residuals(theta, mask, y, d: _Design, n_tau: int) -> np.ndarray:
    """ln model + E[ln chi^2_nu / nu] - ln avar per tau, unweighted."""
    half = 0.5 * y[1][:n_tau]
    bias = np.asarray(digamma(half) - jnp.log(half))
    model = np.asarray(_log_avar(jnp.asarray(theta), jnp.asarray(mask), d))[:n_tau]
    return model + bias - np.asarray(y[0][:n_tau])


def _discrepancy_variance(e, sd, n_free: int) -> float:
    """Paule-Mandel's between-point variance t^2: sum e^2 / (sd^2 + t^2) = n - k (0 where the
    sampling errors alone explain the residuals). The standard estimator of a heterogeneity
    term in meta-analysis; monotone in t^2, so bisected in ln t^2."""
    target = max(len(e) - n_free, 1)

    def q(t2):
        return float(np.sum(e * e / (sd * sd + t2)))

    if q(0.0) <= target:
        return 0.0
    lo, hi = -40.0, math.log(float(np.max(e * e)) + 1e-300) + 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if q(math.exp(mid)) > target else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def _discrepancy_weights(sd, t2, n_pad):
    """The whitening of the discrepancy fit: residuals / sqrt(sd^2 + t^2), as W of
    `_fit_residuals` (which divides by sd first)."""
    return _pad_w(np.diag(sd / np.sqrt(sd * sd + t2)), n_pad)


def _discrepancy_correlation(e, v, log_tau):
    """The model discrepancy's correlation between taus, exp(-|ln tau_i - ln tau_j| / l), with
    l from the lag-one correlation of the standardised residuals (their runs)."""
    z = e / np.sqrt(v)
    rho = float(np.corrcoef(z[:-1], z[1:])[0, 1]) if len(z) > 2 else 0.0
    step = float(np.mean(np.diff(log_tau))) if len(z) > 1 else 1.0
    ell = step / -math.log(min(max(rho, 1e-3), 0.999))
    return np.exp(-np.abs(np.subtract.outer(log_tau, log_tau)) / ell)


def _sandwich_cov(jac, active, v, cov_ln, t2, corr_delta):
    """Covariance of the discrepancy fit's ln-parameters: (J^T J)^-1 J^T S J (J^T J)^-1 with J
    the whitened Jacobian and S the whitened covariance of the ln AVAR errors, the estimates'
    own (cov_ln, correlated between taus) plus the discrepancy's (t^2, correlated as
    corr_delta)."""
    j = jac[:, active]
    a_inv = np.linalg.pinv(j.T @ j)
    scale = 1.0 / np.sqrt(v)
    s = (cov_ln + t2 * corr_delta) * np.outer(scale, scale)
    return a_inv @ (j.T @ s @ j) @ a_inv


def _fit_all(allan, masks, fs, d, confidence, criterion):
    tau = np.asarray(allan.tau)
    avar = np.asarray(allan.avar).reshape(len(tau), -1).T  # (C, n_tau)
    edf = np.asarray(allan.edf).reshape(len(tau), -1).T
    n_ch, n_tau = avar.shape
    n_pad = d.tau.shape[0]
    penalty = {"bic": math.log(n_tau), "aic": 2.0}[criterion]
    k_free = masks.sum(axis=1)  # the terms, f0 where fitted, Tc with G
    # when selecting, a Gauss-Markov candidate whose Tc is outside the taus is its white-noise
    # or random-walk twin and is left to that one; told the terms, it stands, unresolved
    exclude_unresolved_markov = len(masks) > _FEW_CANDIDATES
    feasible = k_free + 1 <= n_tau
    if not feasible.any():
        raise FitError(f"{n_tau} taus are too few to fit any candidate model")
    # Starts per candidate and channel. Stage 1: each term at 1/2 and 1/10 of its tangent
    # value (and, with few candidates, more cutoffs). Stage 2: stage 1's solution and the
    # nested start (see below), in the same number of solves.
    start = np.stack([_tangent_start(tau, a) for a in avar])  # (C, 8)
    # the two starts' cutoffs: at the curve's minimum, and at the geometric middle of the taus
    # below it. A cutoff of 0.1 Hz put the minimum of one log at 2600 s (the bias instability
    # rolled off into white noise long before the random walk rose): every start from
    # 1/2600 s fell into a basin with f0 at 3e-4 Hz (chi^2 446 against 45 at the truth), and
    # a fit told the terms had no other candidate to recover from it.
    cutoffs = [start[:, 5], np.array([_middle_cutoff(tau, a) for a in avar])]
    # the Gauss-Markov correlation times likewise: at the curve's minimum and at the middle
    # of the taus below it (each with G at its tangent for that Tc)
    times = [np.exp(start[:, _TC]), np.array([_middle_tau(tau, a) for a in avar]) / 1.9]
    scales = [0.5, 0.1]
    if len(masks) <= _FEW_CANDIDATES:
        # with the terms given there are no other candidates to lead the weights to a better
        # basin (in another log of (b) both starts ran f0 to fs/2, chi^2 422 against 30):
        # more cutoffs, spread over the taus, at a small cost with so few candidates
        for t_k in np.geomspace(tau[0], tau[-1], _EXTRA_CUTOFFS):
            cutoffs.append(np.full(n_ch, -math.log(math.pi * t_k)))
            times.append(np.full(n_ch, t_k / 1.9))
            scales.append(0.5)
    scaled = []
    for scale, f0, tc in zip(scales, cutoffs, times):
        s_k = start + math.log(scale)
        s_k[:, 5] = f0
        s_k[:, _TC] = np.log(tc)
        s_k[:, _G] = [_markov_tangent(tau, a, t) + math.log(scale) for a, t in zip(avar, tc)]
        scaled.append(np.repeat(s_k[:, None], len(masks), 1))
    theta0 = np.concatenate(scaled, axis=1)
    all_masks = jnp.asarray(np.tile(masks, (len(scales), 1)))

    def run(w, y, theta0, masks_run=all_masks):
        theta, chi2, r, jac, ok = _solve_all(jnp.asarray(theta0), masks_run, y, w, d)
        if exclude_unresolved_markov:
            ok = ok & ~_unresolved_markov(theta, np.asarray(masks_run), d)
        best, bic = _select(chi2, ok, feasible, k_free, penalty)
        return dict(best=best, bic=bic, theta=theta, chi2=chi2, ok=ok, r=r, jac=jac)

    # Stage 1: each tau on its own, with the EDF of the measured curve's noise type.
    y = jnp.asarray(_pad_y(np.stack([np.log(avar), edf], axis=1), n_pad))  # (C, 2, n_pad)
    w_diag = jnp.asarray(_pad_w(np.broadcast_to(np.eye(n_tau), (n_ch, n_tau, n_tau)), n_pad))
    first = run(w_diag, y, theta0)
    all_masks_np = np.asarray(all_masks)
    nc = len(masks)
    # Stage 2: GLS under the exact EDFs and correlations of the estimates for one model, at
    # first stage 1's pick. Those weights depend on the model, and a wrong one (stage 1 treats
    # the taus as independent and can overfit the long taus) misweighs every candidate, so the
    # weight model is iterated: while the pick is not a model the weights already came from,
    # the weights are recomputed under it. Each weight model is scored under its own
    # covariance by the Gaussian likelihood of the ln AVAR estimates plus the penalty,
    # chi^2 + ln det Cov + k penalty. The fit is the best-scoring self-consistent one: a
    # weight model that is also the pick under its own weights. One whose own weights prefer
    # another model (in logs of benchmark (b), N + B, whose weights favour N + B + K by 16 in
    # BIC) can still score best, as its covariance is smaller at the long taus; only when no
    # weight model is self-consistent is the best of all taken.
    warm = theta0.copy()
    stage1 = np.take_along_axis(first["theta"], _better_start(first["chi2"], first["ok"], nc)[0][
        ..., None], axis=1)  # each candidate's best stage-1 solution
    warm[:, :nc] = np.where(np.isfinite(stage1), stage1, theta0[:, :nc])
    # The nested start: the weight model's own fit, with the terms it lacks at 1/10 of their
    # tangent value. Starts from the tangent values alone can all fall into a basin where a
    # rising term took over the curve (K large, B and f0 collapsed: chi^2 536 against 44 in a
    # log of benchmark (b)), and the better model then never gets its own weights.
    tenth = scaled[1][:, 0]  # stage 1's second start: each term at 1/10 of its tangent value
    ch = np.arange(n_ch)
    model = [int(first["best"][c] % nc) if np.isfinite(first["bic"][c]) else None
             for c in range(n_ch)]
    model_theta = first["theta"][ch, first["best"]]
    # channel -> {candidate: (score, iteration, self-consistent)}
    scored = [{} for _ in range(n_ch)]
    # channel -> (padded W, padded y, ln det) under its current weight model; a channel whose
    # model did not change keeps its weights (estimator_covariance is the costly part)
    weights = [(np.asarray(w_diag[c]), np.asarray(y[c]), 0.0) if model[c] is None else None
               for c in range(n_ch)]
    rounds = []
    for it in range(_WEIGHT_ROUNDS):
        for c in range(n_ch):
            if weights[c] is not None:
                continue
            p1 = _params_from_theta(jnp.asarray(model_theta[c]), jnp.asarray(masks[model[c]]))
            _, edf_model, cov_ln = estimator_covariance(p1, tau * fs, allan.n_samples, fs)
            w_c, logdet = _whitening(np.asarray(cov_ln), np.asarray(edf_model))
            weights[c] = (_pad_w(w_c, n_pad),
                          _pad_y(np.stack([np.log(avar[c]), np.asarray(edf_model)]), n_pad),
                          logdet)
        w_gls, y_gls, logdet = zip(*weights)
        for c in range(n_ch):
            if model[c] is not None:
                on = masks[model[c]] > 0.5
                warm[c, nc:] = np.where(on, model_theta[c], tenth[c])
        out = run(jnp.asarray(np.stack(w_gls)), jnp.asarray(np.stack(y_gls)), warm)
        out["w"], out["y"] = w_gls, y_gls
        rounds.append(out)
        settled = True
        for c in range(n_ch):
            if model[c] is None:
                continue
            m = model[c]
            own = _better_start(out["chi2"][c], out["ok"][c], nc)[1][m]
            new_pick = int(out["best"][c] % nc)
            scored[c].setdefault(m, (own + logdet[c] + k_free[m] * penalty, it, new_pick == m))
            if np.isfinite(out["bic"][c]) and new_pick not in scored[c]:
                model[c], model_theta[c] = new_pick, out["theta"][c, out["best"][c]]
                weights[c] = None
                settled = False
        if settled:
            break
    # each channel's fit: its best-scoring (self-consistent) weight model, from the round that
    # used its weights
    chosen = []
    for c in range(n_ch):
        finite = {m: v for m, v in scored[c].items() if np.isfinite(v[0])}
        if not finite:
            chosen.append((0, int(rounds[0]["best"][c])))
            continue
        finite = {m: v for m, v in finite.items() if v[2]} or finite
        m, (_, it, _) = min(finite.items(), key=lambda kv: kv[1][0])
        pick, _ = _better_start(rounds[it]["chi2"][c], rounds[it]["ok"][c], nc)
        chosen.append((it, int(pick[m])))

    def from_chosen(key):
        return np.stack([rounds[it][key][c] for c, (it, _) in enumerate(chosen)])

    best = np.array([b for _, b in chosen])
    theta_all, chi2_all, ok_all, jac_all = (from_chosen(k) for k in ("theta", "chi2", "ok", "jac"))
    theta, chi2, r, jac = (a[ch, best] for a in (theta_all, chi2_all, from_chosen("r"), jac_all))
    chi2 = np.where(ok_all[ch, best], chi2, np.inf)
    w_gls, y = jnp.asarray(from_chosen("w")), jnp.asarray(from_chosen("y"))
    # Misspecified channels: refit every candidate with independent weights 1 / (sd^2 + t^2),
    # t^2 the model discrepancy (Paule-Mandel) of the pick, until pick and t^2 settle
    gls_chi2 = chi2.copy()
    dof_gls = [max(n_tau - int(k_free[best[c] % nc]), 1) for c in range(n_ch)]
    mis = [bool(np.isfinite(chi2[c])) and _is_misspecified(r[c][:n_tau], chi2[c], dof_gls[c])
           for c in range(n_ch)]
    t2 = np.zeros(n_ch)
    w_fit = np.asarray(w_gls).copy()
    mis_ch = [c for c in range(n_ch) if mis[c]]
    if mis_ch:
        sd = {c: np.sqrt(np.asarray(polygamma(1, 0.5 * np.asarray(y[c][1][:n_tau]))))
              for c in mis_ch}
        for c in mis_ch:
            e = _raw_residuals(theta[c], all_masks_np[best[c]], y[c], d, n_tau)
            t2[c] = _discrepancy_variance(e, sd[c], int(k_free[best[c] % nc]))
        # one start per candidate, its best GLS solution: the discrepancy fit moves the
        # weights, not the basins, and half the solves
        def best_starts():
            return np.stack([np.take_along_axis(theta_all[c], _better_start(
                chi2_all[c], ok_all[c], nc)[0][:, None], axis=0) for c in mis_ch])

        starts = best_starts()
        for _ in range(_ROBUST_ROUNDS):
            w_r = np.stack([_discrepancy_weights(sd[c], t2[c], n_pad) for c in mis_ch])
            out = run(jnp.asarray(w_r), y[np.asarray(mis_ch)], starts, jnp.asarray(masks))
            settled = True
            for k, c in enumerate(mis_ch):
                b = int(out["best"][k])  # < nc: candidate b, the first start slot's mask
                e = _raw_residuals(out["theta"][k, b], all_masks_np[b], y[c], d, n_tau)
                new_t2 = _discrepancy_variance(e, sd[c], int(k_free[b % nc]))
                if b % nc != best[c] % nc or abs(new_t2 - t2[c]) > 1e-2 * max(t2[c], 1e-12):
                    settled = False
                best[c], t2[c] = b, new_t2
                # in the first start slot; the other slots hold no solution
                chi2_all[c] = np.inf
                ok_all[c] = False
                theta_all[c, :nc], chi2_all[c, :nc], ok_all[c, :nc], jac_all[c, :nc] = (
                    out["theta"][k], out["chi2"][k], out["ok"][k], out["jac"][k])
                theta[c], chi2[c], r[c], jac[c] = (out["theta"][k, b], out["chi2"][k, b],
                                                   out["r"][k, b], out["jac"][k, b])
            starts = best_starts()
            if settled:
                break
        # the weights the profiles and bounds below refit under: the final t^2's
        for c in mis_ch:
            w_fit[c] = _discrepancy_weights(sd[c], t2[c], n_pad)
    w_gls = jnp.asarray(w_fit)
    bic = chi2 + k_free[best % nc] * penalty  # under the fit's own weights
    requested = masks.max(axis=0) > 0.5
    z = float(ndtri(0.5 + confidence / 2.0))
    fits = []
    for c in range(n_ch):
        if not np.isfinite(chi2[c]):
            slope = np.diff(np.log(avar[c])) / np.diff(np.log(tau))
            why = (": its Allan variance rises as tau^2 at every tau, a ramp without noise (a "
                   "time or counter column?)" if np.allclose(slope, 2.0, atol=1e-6) else "")
            fits.append(FitError(f"channel {c}: no candidate model converged{why}"))
            continue
        mask = all_masks_np[best[c]]
        active = mask > 0.5
        cov_active, dof = _param_cov(jac[c], active, chi2[c], n_tau)
        cov = np.zeros((_N_THETA, _N_THETA))
        if mis[c]:
            # intervals of the discrepancy fit: Wald, from the sandwich covariance under the
            # estimates' own correlation and the discrepancy's
            p_c = _params_from_theta(jnp.asarray(theta[c]), jnp.asarray(mask))
            _, _, cov_ln = estimator_covariance(p_c, tau * fs, allan.n_samples, fs)
            sd_c = sd[c]
            v = sd_c * sd_c + t2[c]
            e = _raw_residuals(theta[c], mask, y[c], d, n_tau)
            corr_delta = _discrepancy_correlation(e, v, np.log(tau))
            cov_active = _sandwich_cov(np.asarray(jac[c])[:n_tau], active, v,
                                       np.asarray(cov_ln), t2[c], corr_delta)
            cov[np.ix_(active, active)] = cov_active
            lo, hi = _interval(theta[c], cov, active, z)
        else:
            cov[np.ix_(active, active)] = cov_active
            lo, hi = _profile_intervals(theta[c], cov, mask, y[c], w_gls[c], d, chi2[c], dof, z)
        m_j = jnp.asarray(mask)
        est, low, high = (_params_from_theta(jnp.asarray(t), m_j) for t in (theta[c], lo, hi))
        f0_resolved = bool(active[5]) and not (d.discrete and hi[5] >= math.log(fs / 2))
        if not f0_resolved and active[2]:
            bound = _f0_lower_bound(theta[c], mask, y[c], w_gls[c], d, chi2[c], confidence,
                                    tau, fs)
            est = eqx.tree_at(lambda p: p.f0, est, jnp.asarray(jnp.inf))
            low = eqx.tree_at(lambda p: p.f0, low, jnp.asarray(bound))
            high = eqx.tree_at(lambda p: p.f0, high, jnp.asarray(jnp.inf))
            cov[5, :] = cov[:, 5] = 0.0
        # Tc is resolved where the data bracket it: the estimate inside the taus and its
        # interval finite (a Tc beyond them makes the term a random walk or a white noise)
        tc_resolved = bool(active[_G]) and bool(
            tau[0] <= float(est.Tc) <= tau[-1] and np.isfinite(hi[_TC]) and np.isfinite(lo[_TC]))
        upper = _upper_bounds(theta[c], mask, requested, y[c], w_gls[c], d, chi2[c], dof, z,
                              start[c], high)
        averaged, tc_averaged = _model_average(
            theta_all[c], chi2_all[c], ok_all[c], jac_all[c], all_masks_np, feasible, k_free,
            penalty, n_tau, z)
        if tc_averaged is None:  # no candidate with G carries weight: Tc as in params
            tc_averaged = (est.Tc, low.Tc, high.Tc)
        avg, avg_low, avg_high = (NoiseParams(**dict(zip(TERMS, v)), f0=float(f), Tc=float(t))
                                  for v, f, t in zip(averaged, (est.f0, low.f0, high.f0),
                                                     tc_averaged))
        log_miss = np.abs(np.asarray(_log_avar(jnp.asarray(theta[c]), m_j, d))[:n_tau]
                          - np.log(avar[c]))
        med, worst = float(np.median(log_miss)), float(np.max(log_miss))
        status = "success"
        if mis[c]:
            status = (f"success (the model is not the curve's: chi^2/dof {gls_chi2[c]:.3g}/"
                      f"{dof_gls[c]} under the estimates' own covariance; fitted with "
                      f"independent weights and a model discrepancy of {math.sqrt(t2[c]):.2g} "
                      f"in ln AVAR, sandwich intervals)")
        if med > _MISFIT_MEDIAN:
            status = (f"misfit: the model misses the curve by a median {med:.2f} (largest "
                      f"{worst:.2f}) in ln AVAR; no combination of the terms "
                      f"{'+'.join(TERMS)} describes it")
        fits.append(AllanFit(
            params=est, ci_low=low, ci_high=high, upper=upper, averaged=avg,
            averaged_low=avg_low, averaged_high=avg_high, cov_log=jnp.asarray(cov),
            residuals=jnp.asarray(r[c][:n_tau]), tau=jnp.asarray(tau),
            avar=jnp.asarray(avar[c]),
            chi2=float(gls_chi2[c]), dof=dof, bic=float(bic[c]),
            terms=tuple(t for t, i in zip(TERMS, _TERM_IDX) if active[i]),
            f0_resolved=f0_resolved, tc_resolved=tc_resolved,
            status=status, confidence=confidence, fs=fs, discrete=d.discrete,
            misspecified=mis[c], discrepancy=math.sqrt(t2[c]), median_abs_log=med,
            max_abs_log=worst))
    return fits


def _model_average(theta, chi2, ok, jac, masks, feasible, k_free, penalty, n_tau, z):
    """Every candidate model weighted by exp(-BIC / 2) (the BIC's approximation to its
    posterior probability): the averaged coefficients (a term a candidate leaves out counts as
    0 there) and an interval from Buckland et al. (1997)'s unconditional standard error
    sum_m w_m sqrt(Var_m + (v_m - v_avg)^2), which carries the selection uncertainty the
    selected model's interval leaves out. Linear scale, clipped at 0. The Gauss-Markov
    correlation time, which only candidates with G have, is averaged over those (their
    weights renormalised): the last of the returned (mean, low, high) triples, None where
    no candidate with G carries weight."""
    nc = len(k_free)
    pick, c2_best = _better_feasible_start(chi2, ok, feasible)
    bic = c2_best + k_free * penalty
    w = np.where(np.isfinite(bic), np.exp(-0.5 * (bic - np.min(bic))), 0.0)
    w = w / w.sum()
    idx = [*_TERM_IDX, _TC]
    vals, var = np.zeros((nc, len(idx))), np.zeros((nc, len(idx)))
    for m in np.flatnonzero(w > 1e-8):
        j = pick[m]
        active = masks[j] > 0.5
        var_ln = np.zeros(_N_THETA)
        var_ln[active] = np.diagonal(_param_cov(jac[j], active, c2_best[m], n_tau)[0])
        v = np.where(active[idx], np.exp(theta[j][idx]), 0.0)
        vals[m], var[m] = v, v**2 * var_ln[idx]

    def buckland(w, vals, var):
        mean = w @ vals
        se = w @ np.sqrt(var + (vals - mean) ** 2)
        return mean, np.maximum(mean - z * se, 0.0), mean + z * se

    terms = buckland(w, vals[:, :-1], var[:, :-1])
    w_tc = np.where(masks[pick][:, _TC] > 0.5, w, 0.0)
    if w_tc.sum() <= 1e-8:
        return terms, None
    return terms, buckland(w_tc / w_tc.sum(), vals[:, -1], var[:, -1])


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


def _holding_pass(start, anchor, hold, mask, y, w, d):
    """One pass of the fit with the coordinates where `hold` is 1 held at anchor's values:
    (last iterate, chi^2, converged, stopped at the step limit)."""
    def res(t, args):
        return _residuals(jnp.where(hold > 0.5, anchor, t), (mask, anchor, y, w, d))

    sol = optx.least_squares(res, _SOLVER, start, max_steps=_STEPS, throw=False)
    r = _fit_residuals(jnp.where(hold > 0.5, anchor, sol.value), mask, y, w, d)
    return sol.value, jnp.sum(r * r), *_outcome(sol, r)


def _fit_holding(theta0, hold, mask, y, w, d):
    """chi^2 of the best fit with the coordinates where `hold` is 1 held at theta0's values:
    one problem, all passes, unbatched (the reference the tests check profiles against;
    the fit's profiles go through `_profile_batch`)."""
    start = theta0
    for _ in range(_PASSES):
        start, chi2, _, more = _holding_pass(start, theta0, hold, mask, y, w, d)
        if not bool(more):
            break
    return chi2


# every problem its own weights: one compiled solver for the profiles and for the fit's
# continued passes (which mix channels)
_profile = eqx.filter_jit(jax.vmap(_holding_pass, in_axes=(0, 0, 0, 0, 0, 0, None)))


def _profile_batch(thetas, holds, masks, y, w, d) -> np.ndarray:
    """What `_fit_holding` gives, for a list of problems, in batches of _FLAT_BATCH (as the
    fit's passes: `_continue_passes`), so that every profile of a fit shares the fit's one
    compiled solver shape. All share one channel's `y` and `w` (the solver takes them per
    problem, as the fit's continued passes mix channels)."""
    thetas, holds, masks = (np.asarray(a, dtype=float) for a in (thetas, holds, masks))
    n = len(thetas)
    out = [thetas.copy(), np.full(n, np.inf), np.zeros(n, bool), np.ones(n, bool)]

    def problem(key):
        (i,) = key
        return (jnp.asarray(holds[i]), jnp.asarray(masks[i]),
                jnp.broadcast_to(y, (len(i), *y.shape)), jnp.broadcast_to(w, (len(i), *w.shape)),
                d)

    return _continue_passes(out, thetas, problem, _profile, _PASSES, solved=False)[1]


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


def filtered_prefix(allan: AllanVariance) -> int:
    """Number of leading taus bent by a sensor's internal low-pass filter.

    Below a filter's time constant white noise averages less than N^2/tau: the ADEV curve starts
    shallower than the -1/2 slope and only then steepens to it (no model term is shallower than
    -1/2 at the shortest taus while steeper ones follow). The leading taus whose local slope
    is above -0.4, when a slope of -0.4 or steeper follows within the first decade, are those.
    """
    tau = np.asarray(allan.tau)
    la = np.log(np.asarray(allan.avar).reshape(len(tau), -1)).mean(axis=1)
    if len(tau) < 4:
        return 0
    slope = np.gradient(la, np.log(tau)) / 2.0  # ADEV slope
    decade = tau <= 10.0 * tau[0]
    steep = np.flatnonzero((slope <= -0.4) & decade)
    if steep.size == 0 or steep[0] == 0:
        return 0
    return int(steep[0])


def _without_vanished(fit, allan, channel, terms, fs, d, confidence, criterion, fit_f0):
    """A fit told its terms whose every solve failed, redone by selecting among subsets of
    those terms. A told term the data do not support at all (a random walk that never rises
    above the other terms within the log) drifts towards 0 along a flat direction, and its
    solve is stopped unconverged (`_continue_passes`): the smaller model stands for it, and
    told the terms there was none. The status names the terms left out; `upper` bounds them."""
    if not (isinstance(fit, FitError) and "no candidate model converged" in str(fit)
            and len(terms) > 1):
        return fit
    one = allan.channel(channel) if np.ndim(allan.avar) == 2 else allan
    try:
        redo = _fit_all(one, _candidate_masks(terms, fit_f0), fs, d, confidence, criterion)[0]
    except FitError:
        return fit
    if not isinstance(redo, AllanFit):
        return fit
    left = [t for t in terms if t not in redo.terms]
    if not left:
        return redo
    note = (f"told {', '.join(terms)}: the data do not support {', '.join(left)} (its fit "
            "drifted to 0), so the terms were selected among those told; `upper` bounds it")
    rest = redo.status[len("success"):].strip().removeprefix("(").removesuffix(")")
    if redo.status.startswith("success"):
        status = f"success ({note}{'; ' + rest if rest else ''})"
    else:
        status = f"{redo.status} ({note})"
    return dataclasses.replace(redo, status=status)


def fit_allan(
    allan: AllanVariance,
    terms=("Q", "N", "B", "K", "R", "G"),
    fs: float | None = None,
    *,
    select: bool = True,
    tau_min="auto",
    criterion: str = "bic",
    fit_f0: bool = True,
    continuous: bool = False,
    confidence: float = 0.95,
    throw: bool = True,
):
    """Fit the Allan-variance noise model to a measured Allan variance.

    **Arguments:**

    - `allan`: an `AllanVariance` (one or several channels).
    - `terms`: the candidate terms. With `select=True` (default) every subset is fitted and the
      one with the lowest BIC kept; with `select=False` exactly these terms are fitted (where
      the data do not support one of them at all, its fit drifting to 0, the fit selects
      among the told terms instead of failing and its status names the term left out).
    - `fs`: sample rate [Hz] of the discrete-time model; default `allan.fs`.
    - `criterion`: the information criterion of the term selection, `"bic"` (penalty ln n_tau
      per parameter) or `"aic"` (2 per parameter: keeps weakly supported terms more often).
    - `tau_min`: shortest tau [s] to fit; `"auto"` drops the taus bent by a sensor's internal
      filter (`filtered_prefix`), `None` fits every tau.
    - `fit_f0`: also try the bias instability with a fitted cutoff f0.
    - `continuous`: fit the continuous-time formulas instead of the exact sampled-data ones.
    - `confidence`: level of the parameter intervals (default 95%).
    - `throw`: raise `FitError` on a failed fit (else report it in `status`).

    **Returns:**

    An `AllanFit`, or a list of them (one per channel) for a multi-channel `allan`.
    """
    check_allan(allan)
    fs = check_fs(allan.fs if fs is None else fs)
    m = np.asarray(allan.tau) * fs
    if np.any(np.abs(m - np.round(m)) > 1e-6 * m) or np.any(m < 0.5):
        raise ValueError(f"`fs` = {fs:g} Hz does not match the Allan variance's taus (tau * fs "
                         f"must be whole cluster sizes; it was computed at {allan.fs:g} Hz)")
    if isinstance(terms, str) or not isinstance(terms, (tuple, list)):
        raise TypeError(f"`terms` must be a tuple of names from {TERMS}, got {terms!r}")
    terms = tuple(terms)
    bad = [t for t in terms if t not in TERMS]
    if bad or not terms:
        raise ValueError(f"`terms` must be a non-empty subset of {TERMS}, got {terms}")
    confidence = real(confidence, "confidence", "a number in (0, 1)", lambda v: 0 < v < 1)
    if criterion not in ("bic", "aic"):
        raise ValueError(f"`criterion` must be 'bic' or 'aic', got {criterion!r}")
    if select:
        masks = _candidate_masks(terms, fit_f0)
    else:
        full = _term_mask(terms)
        masks = [full]
        if fit_f0 and "B" in terms:
            with_f0 = full.copy()
            with_f0[_F0] = 1.0
            masks.append(with_f0)
        masks = np.array(masks)
    skip = 0
    if tau_min == "auto":
        skip = filtered_prefix(allan)
    elif tau_min is not None:
        tau_min = real(tau_min, "tau_min", "a number of seconds or 'auto'")
        skip = int(np.searchsorted(np.asarray(allan.tau), float(tau_min) * (1 - 1e-9)))
        if skip >= len(allan.tau):
            raise ValueError(f"`tau_min` = {tau_min:g} s leaves no taus (the longest is "
                             f"{float(allan.tau[-1]):g} s)")
    why = "internal filtering" if tau_min == "auto" else "tau_min"
    if skip:
        allan = allan.taus_from(skip)
    # the tau grid padded to a multiple of 32 (repeating the last tau, with zero weight): logs
    # of different lengths share one compiled fit
    n_pad = _bucket(len(allan.tau))
    d = _design(np.pad(np.asarray(allan.tau), (0, n_pad - len(allan.tau)), mode="edge"), fs,
                not continuous)
    try:
        fits = _fit_all(allan, masks, fs, d, confidence, criterion)
    except FitError as e:
        fits = [e] * allan.n_channels
    if not select:
        fits = [_without_vanished(fit, allan, i, terms, fs, d, confidence, criterion, fit_f0)
                for i, fit in enumerate(fits)]
    for i, fit in enumerate(fits):
        if skip and isinstance(fit, AllanFit):
            note = f"{skip} short taus below {float(allan.tau[0]):g} s excluded: {why}"
            if fit.status == "success":
                status = f"success ({note})"
            elif fit.status.startswith("success ("):
                status = f"success ({note}; {fit.status[len('success ('):]}"
            else:
                status = f"{fit.status} ({note})"
            fits[i] = dataclasses.replace(fit, status=status)
        if isinstance(fit, FitError):
            if throw:
                raise fit
            fits[i] = fit.args[0]
    return fits if np.ndim(allan.avar) == 2 else fits[0]
