"""When the model is not the curve's. GLS under the covariance of a model that is not the truth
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

import math
import statistics

import jax.numpy as jnp
import numpy as np
from jax.scipy.special import digamma

from gyrojax._confidence import chi2_ppf

from .model import _Design, _log_avar_compiled
from .weights import _pad_w

# Misspecification: the GLS fit's whitened residuals should be N(0, 1) and independent. Its
# chi^2 beyond the 99.9% point of chi^2_dof, or fewer sign runs than a one-sided 0.1% runs test
# allows, says the model is not the curve's: the fit then switches to the discrepancy fit.
_MISFIT_P = 1e-3


_MISFIT_Z = statistics.NormalDist().inv_cdf(_MISFIT_P)  # stdlib: no compile at import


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


def _raw_residuals(theta, mask, y, d: _Design, n_tau: int) -> np.ndarray:
    """ln model + E[ln chi^2_nu / nu] - ln avar per tau, unweighted."""
    half = 0.5 * y[1][:n_tau]
    bias = np.asarray(digamma(half) - jnp.log(half))
    model = np.asarray(_log_avar_compiled(jnp.asarray(theta), jnp.asarray(mask), d))[:n_tau]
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
    `model._whitened` (which divides by sd first)."""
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
