"""Equivalent degrees of freedom and chi-square confidence bounds for Allan variances.

EDFs are the NIST SP 1065 (Riley 2008) Table 5 formulas for the fully overlapping AVAR, one per
power-law noise type $S_y(f) \\propto f^\\alpha$. Each tau's type is read from the local log-log
slope $\\mu$ of the measured AVAR ($\\mu = -\\alpha - 1$): quantization and white phase noise
($\\mu \\approx -2$, $\\alpha = 2$), angle random walk ($\\mu \\approx -1$, $\\alpha = 0$),
bias instability ($\\mu \\approx 0$, $\\alpha = -1$), rate random walk and steeper
($\\mu \\ge 1$, $\\alpha = -2$; a ramp gets the random-walk EDF, the smallest of the set).
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import ndtri
from jax.scipy.stats import chi2

# Power-law exponents alpha of S_y(f) and the noise each stands for in a gyro log.
NOISE_TYPES = {2: "white phase (quantization)", 0: "white rate (ARW)",
               -1: "flicker rate (bias instability)", -2: "random-walk rate (RRW)"}
_NAMED = {"quantization": 2, "arw": 0, "white": 0, "bias_instability": -1, "flicker": -1,
          "rrw": -2, "random_walk": -2}


def edf_overlapping(alpha: np.ndarray, n_phase: int, m: np.ndarray) -> np.ndarray:
    """NIST SP 1065 Table 5 EDF of the overlapping AVAR.

    **Arguments:**

    - `alpha`: noise exponent per tau (2, 0, -1 or -2).
    - `n_phase`: number of phase (integrated-rate) points, T + 1 for T rate samples (or one
      per tau, broadcast against `m`: a log with dropouts counts, per tau, the phase points of
      a gap-free log with as many windows).
    - `m`: cluster size per tau.
    """
    n = np.asarray(n_phase, dtype=np.float64)
    m = np.asarray(m, dtype=np.float64)
    alpha = np.broadcast_to(np.asarray(alpha), np.broadcast_shapes(np.shape(alpha), m.shape))
    m = np.broadcast_to(m, alpha.shape)
    # every formula is evaluated for every tau (np.select picks one): on a 2-sample log the
    # random-walk one divides by zero where another is picked, and all are clipped below
    with np.errstate(divide="ignore", invalid="ignore"):
        white_pm = (n + 1) * (n - 2 * m) / (2 * (n - m))
        white_fm = (3 * (n - 1) / (2 * m) - 2 * (n - 2) / n) * (4 * m**2) / (4 * m**2 + 5)
        flicker_fm = np.where(m == 1, 2 * (n - 2) / (2.3 * n - 4.9),
                              5 * n**2 / (4 * m * (n + 3 * m)))
        rw_fm = (n - 2) / (m * (n - 3) ** 2) * ((n - 1) ** 2 - 3 * m * (n - 1) + 4 * m**2)
    edf = np.select([alpha == 2, alpha == 0, alpha == -1], [white_pm, white_fm, flicker_fm], rw_fm)
    # The formulas are asymptotic; one AVAR term can never carry more than one degree of
    # freedom per independent cluster pair, nor less than one.
    n_terms = n - 2 * m
    return np.clip(edf, 1.0, np.maximum(n_terms, 1.0))


def alpha_from_slope(tau: np.ndarray, avar: np.ndarray) -> np.ndarray:
    """Noise exponent per tau from the local log-log slope of the AVAR (axis 0 is tau).

    The slope is a least-squares line through each tau and its neighbours (a window of up to
    five points, about half a decade on the default grid), rounded to the nearest type, and
    the type never returns to a whiter one at a longer tau (a bias-instability roll-off then
    keeps the flicker EDF, 17% below the white one: the conservative side).
    """
    lt = np.log(np.asarray(tau, dtype=np.float64))
    la = np.log(np.maximum(np.asarray(avar, dtype=np.float64), np.finfo(np.float64).tiny))
    n = lt.shape[0]
    if n == 1:
        return np.zeros(la.shape, dtype=np.int64)
    slopes = np.empty_like(la)
    for i in range(n):
        lo, hi = max(0, i - 2), min(n, i + 3)
        x = lt[lo:hi] - lt[lo:hi].mean()
        y = la[lo:hi] - la[lo:hi].mean(axis=0)
        slopes[i] = np.tensordot(x, y, axes=(0, 0)) / np.sum(x * x)
    mu = np.clip(np.rint(slopes), -2, 1).astype(np.int64)
    alpha = np.where(mu <= -2, 2, -mu - 1)
    # A sum of power laws has a log-log slope that only rises with tau, so the type can only
    # get redder: at the last taus, where a few clusters make the slope noise, this keeps a
    # chance dip from reading as white phase noise (whose EDF there is n / 2, not ~1).
    return np.minimum.accumulate(alpha, axis=0)


def noise_alpha(spec, tau, avar) -> np.ndarray:
    """Resolve the `noise` argument of `allan_variance` into an alpha per tau (and channel)."""
    if isinstance(spec, str):
        if spec == "auto":
            return alpha_from_slope(tau, avar)
        key = spec.lower()
        if key not in _NAMED:
            raise ValueError(
                f"`noise` must be 'auto', one of {sorted(_NAMED)}, or an array of alphas; "
                f"got {spec!r}"
            )
        return np.full(np.shape(avar), _NAMED[key], dtype=np.int64)
    given = np.asarray(spec)
    if given.dtype.kind not in "iuf" or not np.all(np.isin(given, list(NOISE_TYPES))):
        raise ValueError(f"`noise` alphas must be among {sorted(NOISE_TYPES)}, got {spec!r}")
    try:
        return np.broadcast_to(given.astype(np.int64), np.shape(avar))
    except ValueError:
        raise ValueError(f"`noise` must be one alpha or one per tau (and channel), shape "
                         f"{np.shape(avar)}; got shape {given.shape}") from None


_WH_DF = 1e4  # above this, Wilson-Hilferty is within 1e-6 of the exact quantile


@jax.jit
def chi2_ppf(q: jax.Array, df: jax.Array) -> jax.Array:
    """Quantile of the chi-square distribution.

    Bisection on the exact CDF up to df = 1e4; above, the Wilson-Hilferty cube-root normal
    approximation, whose relative error there is below 1e-6 for q in [5e-4, 1 - 5e-4] (its
    cost does not grow with df, unlike the incomplete gamma function's).
    """
    q, df = jnp.broadcast_arrays(jnp.asarray(q, jnp.float64), jnp.asarray(df, jnp.float64))
    df_exact = jnp.minimum(df, _WH_DF)
    # chi2 quantiles for q in (1e-12, 1 - 1e-12) lie inside [0, df + 40 sqrt(df) + 100]
    lo = jnp.zeros_like(df_exact)
    hi = df_exact + 40.0 * jnp.sqrt(df_exact) + 100.0

    def step(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = chi2.cdf(mid, df_exact) < q
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 64, step, (lo, hi))
    h = 2.0 / (9.0 * df)
    wilson_hilferty = df * (1.0 - h + ndtri(q) * jnp.sqrt(h)) ** 3
    return jnp.where(df > _WH_DF, wilson_hilferty, 0.5 * (lo + hi))


def chi2_bounds(avar, edf, confidence: float):
    """Two-sided chi-square interval `edf s^2 / chi2_{1-a/2} <= sigma^2 <= edf s^2 / chi2_{a/2}`."""
    a = 1.0 - confidence
    edf = np.asarray(edf, np.float64)
    # both quantiles of every (tau, channel) in one call, padded to a power of two: curves of
    # different lengths and channel counts share a few compiled `chi2_ppf` (one per shape was
    # 0.9 s each), at most twice the elements (its bisection costs per element: a floor of
    # 256 made a 4-tau curve's bounds 30x slower)
    flat = edf.ravel()
    size = 1 << max(2 * flat.size - 1, 1).bit_length()
    df = np.ones(size)
    df[:flat.size] = df[flat.size:2 * flat.size] = flat
    q = np.full(size, 0.5)
    q[:flat.size], q[flat.size:2 * flat.size] = 1.0 - a / 2, a / 2
    quantiles = np.asarray(chi2_ppf(jnp.asarray(q), jnp.asarray(df)))
    upper_q = quantiles[:flat.size].reshape(edf.shape)
    lower_q = quantiles[flat.size:2 * flat.size].reshape(edf.shape)
    avar = np.asarray(avar, np.float64)
    return edf * avar / upper_q, edf * avar / lower_q
