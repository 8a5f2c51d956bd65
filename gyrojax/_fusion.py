"""What fusing N gyros can achieve, the paper's fusion variants, and the baselines.

Analytic limits (REFERENCE sec. 3): the fused rate's white-noise floor 1 / (1^T R^-1 1), its
drift floor q* = 1 / (1^T Q_b^-1 1), and the growth rate q_omega q* / (q_omega + q*) of the
variance of the rate error, which the unobservable common mode makes unbounded.

Fusion variants, one interface (`fuse`):
- "measurement": all gyros stacked into one update (`kalman_filter`).
- "weighted": the measurements combined first into one information vector H^T R^-1 z with
  information H^T R^-1 H (Gan & Harris method II), then one information-form update. With one
  state shared by all gyros this is algebraically the stacked update, so the two coincide to
  rounding; here H^T R^-1 H is singular (the common mode), which the information form handles
  and a combined "measurement" (H^T R^-1 H)^-1 H^T R^-1 z could not.
- "track": a filter per gyro on its own [b_i, omega], the N rate estimates then fused by their
  variances (track-to-track fusion ignoring cross-covariances). Each local filter sees one gyro
  and cannot tell its bias from the rate, and the common rate makes the local errors
  correlated, so this is suboptimal: it does not coincide with the other two.

The rate's bandwidth. In steady state the filter of a random-walk rate of PSD q_omega seen
through white noise of density N_f is a first-order low-pass with corner
f_c = sqrt(q_omega) / (2 pi N_f) [Hz] (`rate_bandwidth`): q_omega trades the rate's noise
against its lag. A static log, by which a gyro is characterised, wants the fused output to be a
gyro sampled at fs like its inputs, with the rate unfiltered: `static_q_omega` puts f_c at
STATIC_BANDWIDTH_FS = 5 fs, ten times the Nyquist frequency (the first tau's Allan deviation
within about 0.1% of the unfiltered combination's, measured in `tests/test_virtual_gyro.py`).
The bias estimates, which take each gyro's drift out against the others, do not depend on
q_omega; the common drift no array can see stays in the output, at the drift floor.

Baselines: one gyro, the plain average, the optimal fixed linear combination
c = Q_b^-1 1 / (1^T Q_b^-1 1) (minimum drift), and a causal Butterworth low-pass filter.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._args import check_fs, real, whole
from ._array_model import GyroArrayModel
from ._kalman import (
    FilterResult,
    _check_inputs,
    _gyro_biases,
    check_at_rest,
    check_model,
    kalman_filter,
    pin_rate,
)

FUSION_METHODS = ("measurement", "weighted", "track")
STATIC_BANDWIDTH_FS = 5.0  # [fs]: a static log's rate bandwidth, ten times Nyquist


class FusedNoise(eqx.Module):
    """Predicted noise of the fused rate (units: the model's rate unit u, seconds).

    - `white_var` [u^2]: per-sample white-noise floor 1 / (1^T R_d^-1 1).
    - `N` [u/sqrt(Hz)]: the equivalent angle random walk of the fused rate.
    - `drift_psd` [u^2/s^3]: q* = 1 / (1^T Q_b^-1 1); `K` = sqrt(q*) [u/s/sqrt(Hz)],
      its equivalent rate random walk.
    - `drift_growth` [u^2/s]: d Var(omega_hat - omega) / dt = q_omega q* / (q_omega + q*).
    - `weights_white`, `weights_drift`: the combinations attaining each floor.
    """

    white_var: jax.Array
    N: jax.Array
    drift_psd: jax.Array
    K: jax.Array
    drift_growth: jax.Array
    weights_white: jax.Array
    weights_drift: jax.Array


def fused_noise(model: GyroArrayModel) -> FusedNoise:
    """The analytic limits of fusing `model`'s gyros (see the module docstring). Gauss-Markov
    bias states leave them as they are: being stationary, they add a bump between the white
    floor (short taus) and the random-walk drift floor (long taus), which are the limits."""
    check_model(model)
    _, qc, _, rc = model.continuous()
    n = model.n_gyros
    ones = jnp.ones(n)
    rinv1 = jnp.linalg.solve(rc, ones)
    qinv1 = jnp.linalg.solve(qc[:n, :n], ones)
    white_c = 1.0 / (ones @ rinv1)
    q_star = 1.0 / (ones @ qinv1)
    return FusedNoise(white_var=white_c * model.fs, N=jnp.sqrt(white_c), drift_psd=q_star,
                      K=jnp.sqrt(q_star),
                      drift_growth=model.q_omega * q_star / (model.q_omega + q_star),
                      weights_white=rinv1 * white_c, weights_drift=qinv1 * q_star)


def rate_bandwidth(model: GyroArrayModel) -> float:
    """The corner frequency [Hz] of the filter's rate estimate, sqrt(q_omega) / (2 pi N_f) with
    N_f the fused white floor (`fused_noise`): above fs / 2 the rate passes unfiltered."""
    return float(jnp.sqrt(model.q_omega) / (2.0 * jnp.pi * fused_noise(model).N))


def static_q_omega(params, fs: float, bandwidth: float | None = None) -> float:
    """The q_omega [u^2/s^3] that gives the rate the corner frequency `bandwidth` [Hz]
    (default STATIC_BANDWIDTH_FS fs: unfiltered, for a static log), for the gyros of `params`
    (what `GyroArrayModel.from_noise` takes, or a `GyroArrayModel`)."""
    fs = check_fs(fs)
    bandwidth = STATIC_BANDWIDTH_FS * fs if bandwidth is None else real(
        bandwidth, "bandwidth", "a positive frequency [Hz]", lambda v: v > 0)
    probe = params if isinstance(params, GyroArrayModel) else GyroArrayModel.from_noise(
        params, fs, q_omega=1.0)
    return float((2.0 * jnp.pi * bandwidth * fused_noise(probe).N) ** 2)


def static_prior(n_gyros: int, bias_sd: float = 10.0, omega_sd: float = 1e3,
                 markov_sd=()) -> np.ndarray:
    """The prior covariance P0 [u^2] of a static log's filter: the biases' differences unknown
    (`bias_sd` each), their mean taken as 0, and the rate's level unknown (`omega_sd`);
    `markov_sd`: the stationary standard deviation G [u] of each Gauss-Markov state, in the
    model's state order (`GyroArrayModel.markov`), its prior.

    The mean bias and the rate are one unobservable sum, split by the prior alone. With the
    rate unfiltered (`static_q_omega`) and the biases' default prior, the mean bias would take
    a share of the first samples' noise and keep it as an offset for good; pinned, the fused
    output keeps the gyros' mean bias 1^T b / n, as any gyro's output keeps its own."""
    n = whole(n_gyros, "n_gyros", 1, "a positive number of gyros")
    bias_sd, omega_sd = (real(v, name, "a positive prior standard deviation [u]", lambda v: v > 0)
                         for name, v in (("bias_sd", bias_sd), ("omega_sd", omega_sd)))
    g = np.asarray(markov_sd, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(g) & (g > 0)):
        raise ValueError(f"`markov_sd` must hold positive standard deviations [u], got {g}")
    mean = np.full((n, n), 1.0 / n)
    p0 = np.zeros((n + g.size + 1, n + g.size + 1))
    # 1e-6 of the variance along the mean: positive definite, far below the rate's per step
    p0[:n, :n] = bias_sd ** 2 * (np.eye(n) - mean + 1e-6 * mean)
    p0[n:-1, n:-1] = np.diag(g ** 2)
    p0[-1, -1] = omega_sd ** 2
    return p0


def optimal_combination(model: GyroArrayModel, z):
    """The minimum-drift fixed combination of the raw rates, c^T z_k per sample [u]."""
    z, _ = _check_inputs(model, z, None)
    return z @ fused_noise(model).weights_drift


def butterworth_sos(order: int, cutoff: float, fs: float) -> np.ndarray:
    """Digital Butterworth low-pass as second-order sections (rows b0 b1 b2 a0 a1 a2), by the
    bilinear transform with pre-warped cutoff [Hz]; unit gain at DC."""
    if not (isinstance(order, int | np.integer) and order >= 1):
        raise ValueError(f"`order` must be a positive integer, got {order!r}")
    fs = check_fs(fs)
    cutoff = real(cutoff, "cutoff", f"in (0, fs/2) = (0, {fs / 2:g}) Hz",
                  lambda v: 0.0 < v < fs / 2)
    warped = 2.0 * fs * math.tan(math.pi * cutoff / fs)
    k = np.arange(order)
    poles = warped * np.exp(1j * math.pi * (2 * k + order + 1) / (2 * order))
    zp = (2.0 * fs + poles) / (2.0 * fs - poles)
    sections = []
    upper = sorted([p for p in zp if p.imag > 1e-14], key=lambda p: -abs(p))
    for p in upper:
        a = np.array([1.0, -2.0 * p.real, abs(p) ** 2])
        b = np.array([1.0, 2.0, 1.0])
        sections.append(np.r_[b * a.sum() / b.sum(), a])
    real_poles = [p.real for p in zp if abs(p.imag) <= 1e-14]
    for p in real_poles:  # the one real pole of an odd order
        a = np.array([1.0, -p, 0.0])
        b = np.array([1.0, 1.0, 0.0])
        sections.append(np.r_[b * a.sum() / b.sum(), a])
    return np.array(sections)


@jax.jit
def _sosfilt(sos, x):
    def section(x, s):
        b, a = s[:3], s[3:]

        def step(w, xk):  # transposed direct form II
            y = b[0] * xk + w[0]
            w = jnp.stack([b[1] * xk - a[1] * y + w[1], b[2] * xk - a[2] * y])
            return w, y

        # start at rest at the first sample's level (no start-up transient from zero)
        w0 = jnp.stack([x[0] * (b[1:].sum() - a[1:].sum()), x[0] * (b[2] - a[2])])
        _, y = jax.lax.scan(step, w0, x)
        return y, None

    y, _ = jax.lax.scan(section, x, sos)
    return y


def lowpass(x, cutoff: float, fs: float, order: int = 2):
    """Causal Butterworth low-pass of a 1-D signal [u], started at rest at its first value."""
    sos = jnp.asarray(butterworth_sos(order, cutoff, fs))
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"`x` must be a non-empty 1-D signal, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"`x` is not finite at sample {int(np.argmin(np.isfinite(x)))}: a "
                         "recursive filter would spread it over everything after")
    return _sosfilt(sos, jnp.asarray(x))


def _track_filters(model: GyroArrayModel, z, mask, at_rest=None):
    """A [b_i, omega] filter per gyro, then variance-weighted fusion of the rates. The gyros
    run one after another (the 2-state filter compiles once for all of them)."""
    n = model.n_gyros
    idx = np.arange(n)

    def local(i):
        keep = [i] + ([n + model.markov.index(i)] if i in model.markov else []) + [-1]
        sub = GyroArrayModel(
            N=model.N[i][None], K=model.K[i][None], q_omega=model.q_omega,
            corr_white=jnp.eye(1), corr_rrw=jnp.eye(1), x0=model.x0[jnp.array(keep)],
            P0=model.P0[jnp.ix_(jnp.array(keep), jnp.array(keep))],
            tau_omega=model.tau_omega, fs=model.fs, omega_model=model.omega_model,
            G=None if model.G is None else model.G[i][None],
            Tc=None if model.Tc is None else model.Tc[i][None],
            markov=(0,) if i in model.markov else ())
        return kalman_filter(sub, z[:, i:i + 1], mask[:, i:i + 1], at_rest=at_rest)

    res = [local(i) for i in idx]
    var = jnp.stack([r.omega_var for r in res], axis=1)
    pinned = jnp.any(var == 0.0, axis=1)  # at rest every local rate is 0, with variance 0
    w = 1.0 / jnp.where(pinned[:, None], 1.0, var)
    omega = jnp.sum(w * jnp.stack([r.omega for r in res], axis=1), axis=1) / w.sum(axis=1)
    bias = jnp.stack([r.bias[:, 0] for r in res], axis=1)
    return FilterResult(omega=jnp.where(pinned, 0.0, omega),
                        omega_var=jnp.where(pinned, 0.0, 1.0 / w.sum(axis=1)), bias=bias)


@eqx.filter_jit
def _information_scan(f, q, h, r, x0, p0, z, at_rest):
    info = h.T @ jnp.linalg.solve(r, h)
    n1 = f.shape[0]

    def step(carry, inp):
        x, p = carry
        zk, rest_k = inp
        # combined first: one information vector and matrix for all gyros
        y_meas = h.T @ jnp.linalg.solve(r, zk)
        y_prior = jnp.linalg.solve(p, x)
        ppost = jnp.linalg.inv(jnp.linalg.inv(p) + info)
        ppost = 0.5 * (ppost + ppost.T)
        x = ppost @ (y_prior + y_meas)
        if at_rest is not None:
            x, ppost = pin_rate(x, ppost, rest_k)
        return (f @ x, f @ ppost @ f.T + q), (x, ppost[n1 - 1, n1 - 1])

    _, out = jax.lax.scan(step, (x0, p0), (z, at_rest))
    return out


def fuse(model: GyroArrayModel, z, method: str = "measurement", mask=None, *,
         at_rest=None) -> FilterResult:
    """Fuse an array log by one of `FUSION_METHODS` (see the module docstring); `mask` and
    `at_rest` (the zero-rate update) as in `kalman_filter`."""
    if method not in FUSION_METHODS:
        raise ValueError(f"`method` must be one of {FUSION_METHODS}, got {method!r}")
    if method == "measurement":
        return kalman_filter(model, z, mask, at_rest=at_rest)
    zc, m = _check_inputs(model, z, mask)
    at_rest = check_at_rest(at_rest, zc.shape[0])
    if method == "track":
        return _track_filters(model, zc, m, at_rest)
    if mask is not None:
        raise ValueError("the weighted-measurement variant takes no mask")
    f, q, h, r = model.discrete()
    xs, pw = _information_scan(f, q, h, r, model.x0, model.P0, zc, at_rest)
    return FilterResult(omega=xs[:, -1], omega_var=pw, bias=_gyro_biases(xs, h))
