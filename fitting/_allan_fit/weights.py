"""Weights and the correlation between taus. Stage 1 uses each tau's EDF from the measured curve
(`AllanVariance.edf`) and treats taus as independent, to get a first model. Overlapping AVAR
estimates at neighbouring taus are strongly correlated (0.6 for white noise at a tau ratio of
1.8, still 0.4 for a rate random walk at a ratio of 10), so stage 2 recomputes, under the
stage-1 model, the exact EDF and correlation matrix of the estimates for this log length
(`gyrojax.estimator_covariance`) and refits with W the inverse Cholesky factor of that
correlation: a generalised least-squares fit whose whitened residuals are close to independent
N(0, 1), so chi-square, the information criterion and the parameter covariance (J^T J)^-1 are
honest. Where the best model still leaves chi^2/dof > 1 (real sensors are not the model), the
covariance is scaled by chi^2/dof.

This module: the whitening of the estimates' covariance and the padding of the tau grid
to a multiple of 32 (logs of different lengths share one compiled fit).
"""

import math

import numpy as np
from jax.scipy.special import polygamma

_EIG_FLOOR = 1e-2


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
