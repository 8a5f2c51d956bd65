"""The noise model in the fitted coordinates: theta = ln(Q, N, B, K, R, f0, G, Tc) and a mask
of what is on, the exact sampled-data (or continuous) ln AVAR of each term on a tau grid,
and the residuals the solvers minimise.

The fit minimises || W (ln model(theta) + b - ln avar) / s ||^2 over
theta = ln(Q, N, B, K, R, f0, G, Tc), where b = psi(edf/2) - ln(edf/2) and s^2 = psi'(edf/2) are the
mean and variance of ln(chi^2_edf / edf): at the long taus, with few degrees of freedom, the log
of an AVAR estimate is biased low (by 0.37 at edf = 3), not just noisy, and leaving that out
biases the long-tau terms (K, R) low.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.special import digamma, polygamma
from jaxtyping import Array

from gyrojax import NoiseParams
from gyrojax._noise import (
    FIELDS,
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


_K, _F0, _G, _TC = (THETA.index(t) for t in ("K", "f0", "G", "Tc"))


_LN2 = math.log(2.0)


_PRIOR_SD = 20.0  # ln units: a weak prior that only keeps unsupported terms finite


_N_U = 96  # grid of the discrete flicker correction in ln(u0)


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


# `_log_avar` outside a trace (residuals and misfit of a finished fit): compiled, as
# op-by-op it took 0.25 s a call
_log_avar_compiled = eqx.filter_jit(_log_avar)


def _standardise(y):
    """y = (ln avar, edf) per tau as (ln avar - E[ln chi^2_nu / nu], its sd), nu the edf: what
    the residuals subtract and divide by, computed once per problem (not in every
    Levenberg-Marquardt step: psi' alone cost more than the model). The mean is
    psi(nu/2) - ln(nu/2), the variance psi'(nu/2) (the module docstring says why).
    """
    half = 0.5 * y[1]
    return jnp.stack([y[0] - (digamma(half) - jnp.log(half)), jnp.sqrt(polygamma(1, half))])


def _whitened(theta, mask, ys, w, d: _Design):
    """Whitened residuals of ln AVAR from standardised data ys (`_standardise`); w whitens
    their correlation."""
    return w @ ((_log_avar(theta, mask, d) - ys[0]) / ys[1])


def _penalised(theta, args):
    """The residuals a solve minimises, from standardised data: the whitened residuals, the
    weak prior about theta0, and the barriers on f0 and Tc."""
    mask, theta0, ys, w, d = args
    prior = (theta - theta0) / _PRIOR_SD
    barrier = jnp.where(mask[5] > 0.5, 1e2 * jnp.maximum(d.log_f0_min - theta[5], 0.0), 0.0)
    # Tc below the taus makes the term a white noise there (it took N's place on real curves),
    # beyond 10x them a random walk whose G and Tc trade off along a flat valley: the fit
    # keeps Tc within reach of the data
    tc_out = jnp.maximum(d.log_tc_range[0] - theta[_TC], 0.0) + jnp.maximum(
        theta[_TC] - d.log_tc_range[1], 0.0)
    tc_barrier = jnp.where(mask[_G] > 0.5, 1e2 * tc_out, 0.0)
    return jnp.concatenate([_whitened(theta, mask, ys, w, d), prior, barrier[None],
                            tc_barrier[None]])
