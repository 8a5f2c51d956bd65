"""Exact statistics of the overlapping AVAR estimator under a noise model, for any log length.

The AVAR at cluster size m is S_m / (2 m^2 tau0^2 n_m), S_m = sum_k d_k^2 over the n_m = T + 1 - 2m
second differences d_k = x_{k+2m} - 2 x_{k+m} + x_k of the phase x. For Gaussian noise with a
deterministic ramp (d_k = mu_m + noise), with c_ij(l) = Cov(d^i_k, d^j_{k+l}),

    E[S_i]         = n_i (c_ii(0) + mu_i^2),
    Cov(S_i, S_j)  = 2 sum_l N_ij(l) c_ij(l)^2 + 4 mu_i mu_j sum_l N_ij(l) c_ij(l),

where N_ij(l) counts the index pairs (k, k + l) inside both sums: the exact finite-length
counts, which matter at the longest taus, where a log holds only a few clusters (the usual
m << T approximation puts 30% too much variance there and none of the ramp's signal).

Each c_ij(l) is a 9-term combination of the phase's generalised covariance G(s), which exists
for every term because d annihilates constants and linear trends:
  quantization  Q^2 [s = 0],          angle random walk  -N^2 tau0 |s| / 2,
  rate random walk  K^2 tau0^3 (|s|^3 - |s|) / 12 (exact for the sampled walk),
  bias instability  -(B^2 t^2 / 2 pi) F(pi f0 t), t = |s| tau0,
      F(x) = 3/2 - sin^2 x / (2x^2) - sin 2x / (2x) - Cin(2x)   (continuous-time flicker),
  ramp  mu_m = R m^2 tau0^2.
All but flicker are exact for sampled data; flicker uses its continuous-time form, whose AVAR
is below the sampled one at the first cluster sizes (13% at m = 1 for f0 = 0.3 fs, under 0.5%
from m = 13), where white noise usually dominates anyway.

Lag sums run over every integer lag where c can be non-zero (|l| < 2(m_i + m_j), flicker's tail
included to that range) or, beyond 513 lags, by the trapezoid rule on 513 of them: c is a
piecewise polynomial in l there, good to 1e-5 (tested against the all-integer sum).
Quantization's covariance sits on 9 isolated lags and is added there exactly.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._noise import NoiseParams, _cin

_N_LAGS = 513
_COEF = np.array([1.0, -2.0, 1.0])


def _flicker_f(x):
    """F(x) = int_0^x (sin^2 u - u^2) / u^3 du, with its series below x = 1e-2."""
    small = x < 1e-2
    xs = jnp.where(small, 1.0, x)
    closed = (1.5 - jnp.sin(xs) ** 2 / (2.0 * xs**2) - jnp.sin(2.0 * xs) / (2.0 * xs)
              - _cin(2.0 * xs))
    return jnp.where(small, -(x**2) / 6.0 + x**4 / 90.0, closed)


def _generalised_cov(params: NoiseParams, s, tau0, fs, with_flicker: bool = True):
    """G(s) of the phase [u^2 s^2] at lag s samples (any real s); `with_flicker` False leaves
    out the bias-instability part (for B = 0: its transcendental functions are about 98% of
    the cost)."""
    a = jnp.abs(s)
    quant = jnp.where(a == 0, params.Q**2, 0.0)
    white = -0.5 * params.N**2 * tau0 * a
    walk = params.K**2 * tau0**3 * (a**3 - a) / 12.0
    if not with_flicker:
        return quant + white + walk
    t = a * tau0
    f0 = jnp.minimum(params.f0, fs / 2.0)
    safe_t = jnp.where(t > 0, t, 1.0)
    plateau = params.B**2 * t**2 / (2.0 * jnp.pi) * jnp.log(safe_t)
    cut = -params.B**2 * t**2 / (2.0 * jnp.pi) * _flicker_f(
        jnp.pi * jnp.where(jnp.isfinite(f0), f0, 1.0) * t)
    flicker = jnp.where(t > 0, jnp.where(jnp.isfinite(f0), cut, plateau), 0.0)
    return quant + white + walk + flicker


def _pair_moments(params: NoiseParams, m_i, m_j, n_i, n_j, tau0, fs, with_flicker):
    """For one pair of cluster sizes: c_ij(0) and the lag sums sum N c^2 and sum N c."""
    reach = 2.0 * (m_i + m_j)
    lo = jnp.maximum(-(n_i - 1.0), -reach)
    hi = jnp.minimum(n_j - 1.0, reach)
    span = hi - lo
    step = jnp.maximum(span / (_N_LAGS - 1), 1.0)
    idx = jnp.arange(_N_LAGS, dtype=jnp.float64)
    lag = lo + step * idx
    last = jnp.floor(span / step + 1e-9)
    # trapezoid weights; on an integer grid (step 1) every weight is 1
    w = jnp.where(idx <= last, step, 0.0)
    w = jnp.where((idx == 0) | (idx == last), w - 0.5 * (step - 1.0), w)
    offsets = (jnp.asarray([0.0, 1.0, 2.0])[None, :] * m_j
               - jnp.asarray([0.0, 1.0, 2.0])[:, None] * m_i)  # q - p, (3, 3)

    smooth = eqx.tree_at(lambda pr: pr.Q, params, jnp.zeros_like(params.Q))

    def c_at(pr, lags):
        # the 9 terms summed one by one: XLA fuses them into one loop over the lags, where a
        # (lags, 3, 3) array and its reduction ran 10x slower
        total = jnp.zeros_like(lags)
        for p in range(3):
            for q in range(3):
                g = _generalised_cov(pr, lags + offsets[p, q], tau0, fs, with_flicker)
                total = total + _COEF[p] * _COEF[q] * g
        return total

    def count(lags):
        return jnp.maximum(0.0, jnp.minimum(n_i, n_j - lags) - jnp.maximum(0.0, -lags))

    c = c_at(smooth, lag)
    sum_c2 = jnp.sum(w * count(lag) * c * c)
    sum_c = jnp.sum(w * count(lag) * c)
    # quantization's covariance lives on the 9 lags p - q alone: added there exactly, each
    # distinct lag once
    spikes = -offsets.ravel()
    once = 1.0 / jnp.sum(jnp.where(spikes[:, None] == spikes[None, :], 1.0, 0.0), axis=1)
    c_rest = c_at(smooth, spikes)
    c_full = c_at(params, spikes)
    n_s = count(spikes) * once
    sum_c2 = sum_c2 + jnp.sum(n_s * (c_full**2 - c_rest**2))
    sum_c = sum_c + jnp.sum(n_s * (c_full - c_rest))
    c0 = c_at(params, jnp.zeros(1))[0]
    return c0, sum_c2, sum_c


@functools.partial(jax.jit, static_argnames="with_flicker")
def _moments(params: NoiseParams, m_i, m_j, n_i, n_j, tau0, fs, with_flicker: bool):
    def one(args):
        return _pair_moments(params, *args, tau0, fs, with_flicker)

    return jax.lax.map(one, (m_i, m_j, n_i, n_j), batch_size=128)


def estimator_covariance(params: NoiseParams, m, n_samples: int, fs: float):
    """Model AVAR, EDF and the covariance of ln(AVAR estimates) at cluster sizes `m`.

    **Arguments:** scalar `params` [u, s], integer cluster sizes `m` (each <= n_samples / 2),
    log length `n_samples` (rate samples), `fs` [Hz].

    **Returns:** `(avar, edf, cov_ln)`: the expected AVAR [u^2] (n_tau,), the equivalent degrees
    of freedom 2 E[S]^2 / Var S (n_tau,), and Cov(ln sigma^2_i, ln sigma^2_j) (n_tau, n_tau),
    to first order (delta method).
    """
    m = np.rint(np.asarray(m, dtype=np.float64))
    if np.any(m < 1) or np.any(2 * m > n_samples):
        raise ValueError(f"cluster sizes must lie in [1, {n_samples // 2}], got "
                         f"{m.min():g}..{m.max():g}")
    n_tau = m.shape[0]
    iu, ju = np.triu_indices(n_tau)
    n_terms = n_samples + 1.0 - 2.0 * m
    # the pairs padded to a multiple of 512 (repeating the last, dropped after): tau grids of
    # different lengths share one compiled function
    pad = (-iu.size) % 512
    with_flicker = isinstance(params.B, jax.core.Tracer) or bool(np.any(np.asarray(params.B)))
    moments = _moments(params, *(jnp.asarray(np.pad(a, (0, pad), mode="edge")) for a in (
        m[iu], m[ju], n_terms[iu], n_terms[ju])), 1.0 / fs, float(fs), with_flicker)
    return _assemble(moments, params.R, m, n_terms, 1.0 / fs)


@jax.jit
def _assemble(moments, ramp, m, n_terms, tau0):
    """(avar, edf, cov_ln) from the pairs' moments (upper triangle, row by row, padded)."""
    n_tau = m.shape[0]
    iu, ju = np.triu_indices(n_tau)
    c0, sum_c2, sum_c = (a[:iu.size] for a in moments)
    mu = ramp * m**2 * tau0**2
    diag = iu == ju
    c_diag = jnp.zeros(n_tau).at[iu[diag]].set(c0[diag])
    mean_s = n_terms * (c_diag + mu**2)
    cov_pairs = 2.0 * sum_c2 + 4.0 * mu[iu] * mu[ju] * sum_c
    cov_s = jnp.zeros((n_tau, n_tau)).at[iu, ju].set(cov_pairs).at[ju, iu].set(cov_pairs)
    avar = mean_s / (n_terms * 2.0 * m**2 * tau0**2)
    edf = 2.0 * mean_s**2 / jnp.diagonal(cov_s)
    return avar, edf, cov_s / (mean_s[:, None] * mean_s[None, :])
