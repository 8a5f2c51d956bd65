"""Simulated gyro error signals with every term of the noise model."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ._args import check_fs, concrete, whole
from ._noise import NoiseParams, check_params
from ._precision import require_float64


def correlation_factor(corr, n_gyros: int, name: str) -> Array:
    """A factor L with L L^T = corr, after checking corr is a valid correlation matrix.

    Semi-definite matrices (perfect correlation) are accepted: the factor comes from an
    eigendecomposition, not a Cholesky.
    """
    c = jnp.asarray(corr, dtype=jnp.float64)
    if c.shape != (n_gyros, n_gyros):
        raise ValueError(f"`{name}` must have shape ({n_gyros}, {n_gyros}), got {c.shape}")
    cn = concrete(c)
    if cn is not None:
        if not np.all(np.isfinite(cn)):
            raise ValueError(f"`{name}` contains NaN or inf")
        if not np.allclose(cn, cn.T, rtol=0, atol=1e-12):
            raise ValueError(f"`{name}` is not symmetric")
        if not np.allclose(np.diag(cn), 1.0, rtol=0, atol=1e-12):
            raise ValueError(f"`{name}` must have ones on its diagonal, got {np.diag(cn)}")
        low = np.linalg.eigvalsh(cn).min()
        if low < -1e-10:
            raise ValueError(
                f"`{name}` is not a valid correlation matrix: it is not positive semi-definite "
                f"(smallest eigenvalue {low:.3g})"
            )
    w, v = jnp.linalg.eigh(c)
    return v * jnp.sqrt(jnp.clip(w, 0.0))


def flicker_noise(key, b, f0, fs, n_samples: int, pad: int) -> Float[Array, " time"]:
    """Exact spectral synthesis of S(f) = b^2 / (2 pi f), 0 < |f| <= f0 (two-sided).

    Independent complex Gaussian bins scaled to the target PSD on a grid `pad` times longer
    than the output, inverse-FFT'd, and the first `n_samples` kept: the padding removes the
    periodic wrap and brings the lowest synthesised frequency to fs / (pad n).
    """
    length = pad * n_samples
    n_bins = length // 2 + 1
    f = jnp.arange(n_bins, dtype=jnp.float64) * (fs / length)
    psd = jnp.where((f > 0) & (f <= f0), b**2 / (2.0 * jnp.pi * jnp.where(f > 0, f, 1.0)), 0.0)
    kr, ki = jax.random.split(key)
    re = jax.random.normal(kr, (n_bins,), dtype=jnp.float64)
    im = jax.random.normal(ki, (n_bins,), dtype=jnp.float64)
    # Each bin carries E|X|^2 = S(f) fs L; the Nyquist bin (even L) is real.
    real_only = (jnp.arange(n_bins) == n_bins - 1) & (length % 2 == 0)
    amplitude = jnp.sqrt(psd * fs * length)
    scale = jnp.where(real_only, 1.0, 1.0 / math.sqrt(2.0)) * amplitude
    spectrum = jax.lax.complex(re * scale, jnp.where(real_only, 0.0, im * scale))
    return jnp.fft.irfft(spectrum, n=length)[:n_samples]


def gauss_markov(key, g, tc, fs, n_samples: int) -> Float[Array, " time"]:
    """The exact AR(1) samples of a first-order Gauss-Markov rate: stationary from the first
    sample (b_0 ~ N(0, G^2)), b_k = phi b_(k-1) + G sqrt(1 - phi^2) w_k, phi = e^(-dt/Tc).
    The linear recursion runs as an associative scan (log depth, not a step per sample)."""
    phi = jnp.exp(-1.0 / (fs * tc))
    w = jax.random.normal(key, (n_samples,), dtype=jnp.float64)
    # sqrt(1 - phi^2) via expm1: phi is within 1e-7 of 1 when Tc is hours at a kHz
    drive = w * (g * jnp.sqrt(-jnp.expm1(-2.0 / (fs * tc))))
    drive = drive.at[0].set(w[0] * g)
    coef = jnp.full((n_samples,), phi).at[0].set(0.0)

    def combine(a, b):  # (a1, b1) then (a2, b2): x -> a2 (a1 x + b1) + b2
        return a[0] * b[0], b[0] * a[1] + b[1]

    return jax.lax.associative_scan(combine, (coef, drive))[1]


@eqx.filter_jit
def _simulate(key, p: NoiseParams, fs, n_samples: int, white_l, rrw_l, flicker: bool, pad: int,
              markov: bool = False):
    n_gyros = p.N.shape[0]
    k_q, k_n, k_b, k_k = jax.random.split(key, 4)
    dt = 1.0 / fs
    # Quantization: white angle error e of variance Q^2 (uniform), differentiated: AVAR 3Q^2/tau^2.
    e = jax.random.uniform(k_q, (n_samples + 1, n_gyros), dtype=jnp.float64, minval=-1, maxval=1)
    quant = jnp.diff(e * (math.sqrt(3.0) * p.Q), axis=0) * fs
    # Angle random walk: white rate noise of density N, discrete sigma N sqrt(fs).
    w = jax.random.normal(k_n, (n_samples, n_gyros), dtype=jnp.float64)
    if white_l is not None:
        w = w @ white_l.T
    white = w * (p.N * jnp.sqrt(fs))
    # Rate random walk: b_k = b_{k-1} + K sqrt(dt) w_k.
    v = jax.random.normal(k_k, (n_samples, n_gyros), dtype=jnp.float64)
    if rrw_l is not None:
        v = v @ rrw_l.T
    rrw = jnp.cumsum(v * (p.K * jnp.sqrt(dt)), axis=0)
    t = jnp.arange(n_samples, dtype=jnp.float64) * dt
    out = quant + white + rrw + t[:, None] * p.R
    if flicker:
        keys = jax.random.split(k_b, n_gyros)
        bi = jax.lax.map(
            lambda a: flicker_noise(a[0], a[1], a[2], fs, n_samples, pad),
            (keys, p.B, p.f0),
        )
        out = out + bi.T
    if markov:
        keys = jax.random.split(jax.random.fold_in(key, 5), n_gyros)
        gm = jax.vmap(lambda k, g, tc: jnp.where(
            g > 0, gauss_markov(k, g, jnp.where(g > 0, tc, 1.0), fs, n_samples), 0.0))(
            keys, p.G, p.Tc)
        out = out + gm.T
    return out


def simulate(
    key: PRNGKeyArray,
    params: NoiseParams,
    fs: float,
    n_samples: int,
    *,
    white_correlation=None,
    rrw_correlation=None,
    flicker_pad: int = 4,
) -> Float[Array, " time *gyro"]:
    """Simulate the gyro error signal (rate minus truth) of the noise model.

    Every term: quantization (a uniform white angle error, differentiated), angle random walk
    (white rate noise), bias instability (flicker rate noise with PSD $B^2/(2\\pi f)$ up to
    $f_0$, by exact spectral synthesis), rate random walk, rate ramp and the first-order
    Gauss-Markov rate (exact AR(1) samples, stationary from the first).

    **Arguments:**

    - `key`: a `jax.random` key.
    - `params`: the noise coefficients in the rate unit `u` wanted for the output; scalar
      fields give one gyro, fields of shape `(n_gyros,)` give one column per gyro.
    - `fs`: sample rate [Hz].
    - `n_samples`: number of samples (a Python int).
    - `white_correlation`, `rrw_correlation`: optional `(n_gyros, n_gyros)` correlation
      matrices between the gyros' white-noise and random-walk drivers.
    - `flicker_pad`: the flicker synthesis grid is this many times the log length.

    **Returns:**

    The error signal [u], shape `(n_samples,)` or `(n_samples, n_gyros)`.
    """
    require_float64()
    n_samples = whole(n_samples, "n_samples", 1, "a Python int >= 1")
    fs = check_fs(fs)
    if int(flicker_pad) < 2:
        raise ValueError(f"`flicker_pad` must be at least 2, got {flicker_pad}")
    shape = params.shape
    if len(shape) > 1:
        raise ValueError(f"`params` fields must be scalars or 1-D (one per gyro), got {shape}")
    check_params(params)
    n_gyros = 1 if shape == () else shape[0]
    p = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n_gyros,)), params.broadcast())
    white_l = None if white_correlation is None else correlation_factor(
        white_correlation, n_gyros, "white_correlation")
    rrw_l = None if rrw_correlation is None else correlation_factor(
        rrw_correlation, n_gyros, "rrw_correlation")
    b = concrete(params.B)
    flicker = b is None or bool(np.any(b > 0))
    g = concrete(params.G)
    markov = g is None or bool(np.any(g > 0))
    out = _simulate(key, p, jnp.asarray(fs, dtype=jnp.float64), int(n_samples), white_l, rrw_l,
                    flicker, int(flicker_pad), markov)
    return out[:, 0] if shape == () else out
