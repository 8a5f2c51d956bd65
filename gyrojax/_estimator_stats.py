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

from ._noise import NoiseParams

_N_LAGS = 513
_COEF = np.array([1.0, -2.0, 1.0])


# Rational approximations of Ci from Cephes (sici.c, as in scipy and jax.scipy.special.sici):
# the series part below 4, the auxiliary functions f, g on (4, 8) and beyond
_CN = [2.02524002389102268789E-11, -1.35249504915790756375E-8, 3.59325051419993077021E-6,
       -4.74007206873407909465E-4, 2.89159652607555242092E-2, -1.00000000000000000080E0]
_CD = [4.07746040061880559506E-12, 3.06780997581887812692E-9, 1.23210355685883423679E-6,
       3.17442024775032769882E-4, 5.10028056236446052392E-2, 4.00000000000000000080E0]
_FN4 = [4.23612862892216586994E0, 5.45937717161812843388E0, 1.62083287701538329132E0,
        1.67006611831323023771E-1, 6.81020132472518137426E-3, 1.08936580650328664411E-4,
        5.48900223421373614008E-7]
_FD4 = [1, 8.16496634205391016773E0, 7.30828822505564552187E0, 1.86792257950184183883E0,
        1.78792052963149907262E-1, 7.01710668322789753610E-3, 1.10034357153915731354E-4,
        5.48900252756255700982E-7]
_GN4 = [8.71001698973114191777E-2, 6.11379109952219284151E-1, 3.97180296392337498885E-1,
        7.48527737628469092119E-2, 5.38868681462177273157E-3, 1.61999794598934024525E-4,
        1.97963874140963632189E-6, 7.82579040744090311069E-9]
_GD4 = [1, 1.64402202413355338886E0, 6.66296701268987968381E-1, 9.88771761277688796203E-2,
        6.22396345441768420760E-3, 1.73221081474177119497E-4, 2.02659182086343991969E-6,
        7.82579218933534490868E-9]
_FN8 = [4.55880873470465315206E-1, 7.13715274100146711374E-1, 1.60300158222319456320E-1,
        1.16064229408124407915E-2, 3.49556442447859055605E-4, 4.86215430826454749482E-6,
        3.20092790091004902806E-8, 9.41779576128512936592E-11, 9.70507110881952024631E-14]
_FD8 = [1.0, 9.17463611873684053703E-1, 1.78685545332074536321E-1, 1.22253594771971293032E-2,
        3.58696481881851580297E-4, 4.92435064317881464393E-6, 3.21956939101046018377E-8,
        9.43720590350276732376E-11, 9.70507110881952025725E-14]
_GN8 = [6.97359953443276214934E-1, 3.30410979305632063225E-1, 3.84878767649974295920E-2,
        1.71718239052347903558E-3, 3.48941165502279436777E-5, 3.47131167084116673800E-7,
        1.70404452782044526189E-9, 3.85945925430276600453E-12, 3.14040098946363334640E-15]
_GD8 = [1.0, 1.68548898811011640017E0, 4.87852258695304967486E-1, 4.67913194259625806320E-2,
        1.90284426674399523638E-3, 3.68475504442561108162E-5, 3.57043223443740838771E-7,
        1.72693748966316146736E-9, 3.87830166023954706752E-12, 3.14040098946363335242E-15]


def _poly(c, t):
    """Horner's rule, highest power first."""
    acc = jnp.full_like(t, c[0])
    for a in c[1:]:
        acc = acc * t + a
    return acc


def _flicker_f(x):
    """F(x) = int_0^x (sin^2 u - u^2) / u^3 du = 3/2 - sin^2 x / (2x^2) - sin 2x / (2x) -
    Cin(2x), with its series below x = 1e-2. Cin(2x) is written on sin x and cos x (one sin,
    one cos, one log per value): 2.2x faster than through `sici`, which also computes Si and
    its own sin, cos and log, and the same to 2e-15."""
    small = x < 1e-2
    xs = jnp.where(small, 1.0, x)
    s, c = jnp.sin(xs), jnp.cos(xs)
    y = 2.0 * xs
    low = y <= 4.0
    t = jnp.where(low, y * y, 1.0)
    cin_low = -t * _poly(_CN, t) / _poly(_CD, t)  # Ci's series less gamma + ln y
    yb = jnp.where(low, 8.0, y)
    z = 1.0 / (yb * yb)
    near = yb < 8.0
    f = jnp.where(near, _poly(_FN4, z) / _poly(_FD4, z), _poly(_FN8, z) / _poly(_FD8, z)) / yb
    g = z * jnp.where(near, _poly(_GN4, z) / _poly(_GD4, z), _poly(_GN8, z) / _poly(_GD8, z))
    # Ci(y) = f sin y - g cos y, with sin 2x = 2 s c and cos 2x = 1 - 2 s^2
    cin_high = np.euler_gamma + jnp.log(yb) - (f * 2.0 * s * c - g * (1.0 - 2.0 * s * s))
    closed = 1.5 - s * s / (2.0 * xs**2) - s * c / xs - jnp.where(low, cin_low, cin_high)
    return jnp.where(small, -(x**2) / 6.0 + x**4 / 90.0, closed)


def _generalised_cov(params: NoiseParams, s, tau0, fs, with_flicker: bool):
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
    f0 = jnp.minimum(params.f0, fs / 2.0)  # sampled data: the band ends at fs / 2
    flicker = -params.B**2 * t**2 / (2.0 * jnp.pi) * _flicker_f(jnp.pi * f0 * t)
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
    # different lengths share one compiled `_moments` (the cheap assembly compiles per length)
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
