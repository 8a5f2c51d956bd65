"""Statistics of the overlapping AVAR estimator under a noise model, from its spectrum.

For Gaussian noise with rate PSD S(nu) (nu in cycles per sample), the second differences of the
phase at cluster size m are the rate filtered by H_m, |H_m(nu)|^2 = 4 sin^4(pi m nu)/sin^2(pi nu).
With E_m = int |H_m|^2 S dnu and M_ij = int |H_i|^2 |H_j|^2 S^2 dnu (Parseval on the
cross-covariance of the two second-difference sequences), the estimates sigma^2_i from n_i terms
have, for m << T,

    E[sigma^2_i] = E_i / (2 m_i^2),
    Cov(ln sigma^2_i, ln sigma^2_j) = 2 M_ij / (max(n_i, n_j) E_i E_j),

so edf_i = n_i E_i^2 / M_ii (Greenhall's spectral EDF). This is what the fit uses to weight
correlated neighbouring taus. The integrals run on a log-spaced frequency grid; where a cluster's
filter oscillates faster than the grid resolves, sin^4 is replaced by its mean 3/8.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._noise import NoiseParams

_N_GRID = 4000


def rate_psd_per_sample(params: NoiseParams, nu, fs):
    """Two-sided PSD of the sampled rate, in u^2 per (cycle/sample), of the simulated processes:
    differentiated white angle (Q), white rate (N), band-limited flicker (B, f0), sampled random
    walk (K). The ramp is deterministic and carries no variance."""
    dt = 1.0 / fs
    s2 = jnp.sin(jnp.pi * nu) ** 2
    quant = params.Q**2 * fs**2 * 4.0 * s2
    white = params.N**2 * fs
    flicker = jnp.where(nu * fs <= jnp.minimum(params.f0, fs / 2),
                        params.B**2 / (2.0 * jnp.pi * nu), 0.0)
    walk = params.K**2 * dt / (4.0 * s2)
    return quant + white + flicker + walk


def _grid(n_samples: int):
    lo = math.log(1e-3 / n_samples)
    x = np.linspace(lo, math.log(0.5), _N_GRID)
    nu = np.exp(x)
    w = np.full(_N_GRID, (x[1] - x[0])) * nu  # trapezoid in ln(nu): dnu = nu dln(nu)
    w[0] *= 0.5
    w[-1] *= 0.5
    # the grid's resolution in nu at each point, for deciding when to average sin^4
    step = nu * (x[1] - x[0])
    return nu, w, step


@jax.jit
def _moments(params: NoiseParams, m, nu, w, step, fs):
    s = rate_psd_per_sample(params, nu, fs)
    phase = jnp.pi * m[:, None] * nu[None, :]
    fast = m[:, None] * step[None, :] > 0.2
    sin4 = jnp.where(fast, 0.375, jnp.sin(phase) ** 4)
    a = 4.0 * sin4 / jnp.sin(jnp.pi * nu)[None, :] ** 2
    # the grid covers (0, 1/2]; the integrands are even in nu, hence the factors 2
    e = 2.0 * (a @ (s * w))
    mm = 2.0 * ((a * (s * s * w)[None, :]) @ a.T)
    return e, mm


def estimator_covariance(params: NoiseParams, m, n_samples: int, fs: float):
    """Model AVAR, EDF and the covariance of ln(AVAR estimates) at cluster sizes `m`.

    **Arguments:** scalar `params` [u, s], cluster sizes `m`, log length `n_samples`, `fs` [Hz].

    **Returns:** `(avar, edf, cov_ln)`: the expected AVAR [u^2] (n_tau,), the equivalent degrees
    of freedom (n_tau,), and Cov(ln sigma^2_i, ln sigma^2_j) (n_tau, n_tau).
    """
    m = jnp.asarray(m, dtype=jnp.float64)
    nu, w, step = (jnp.asarray(a) for a in _grid(n_samples))
    e, mm = _moments(params, m, nu, w, step, jnp.asarray(fs, dtype=jnp.float64))
    n_terms = n_samples + 1 - 2.0 * m
    cov = 2.0 * mm / (jnp.maximum(n_terms[:, None], n_terms[None, :]) * e[:, None] * e[None, :])
    edf = n_terms * e**2 / jnp.diagonal(mm)
    return e / (2.0 * m**2), edf, cov
