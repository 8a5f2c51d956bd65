"""The IEEE Std 952 gyro noise model: parameters, Allan variance and power spectral density.

Everything is in the rate unit `u` of the data (deg/s, rad/s, ...) and seconds:
Q [u s], N [u/sqrt(Hz)] = [u s^0.5], B [u], K [u s^-0.5], R [u/s], f0 [Hz], and a first-order
Gauss-Markov rate G [u] (stationary standard deviation) with correlation time Tc [s].

The Gauss-Markov term is what real MEMS gyros show between their white noise and their drift
(GMWM's staple model, Guerrier et al., JASA 2013): an exponentially correlated rate, autocovariance
G^2 exp(-|t|/Tc), two-sided PSD 2 G^2 Tc / (1 + (2 pi f Tc)^2). Its AVAR (IEEE Std 952 C.2) is
(2 G^2 Tc / tau) [1 - (Tc / 2 tau)(3 - 4 e^(-tau/Tc) + e^(-2 tau/Tc))]: a rate random walk with
K^2 = 2 G^2 / Tc for tau << Tc, white noise with N^2 = 2 G^2 Tc for tau >> Tc, a bump between.
Sampled at dt as the AR(1) process b_k = phi b_(k-1) + G sqrt(1 - phi^2) w_k, phi = e^(-dt/Tc)
(what `simulate` draws), its exact AVAR at cluster size m is, with u = dt / (2 Tc) and
E = 1 - phi^m,

    sigma^2(m) = G^2 [coth(u) / m - E (2 + E) / (4 m^2 sinh^2 u)],

which is the continuous form at tau = m dt plus G^2 [(coth u - 1/u) / m - E (2 + E)
(1 / (4 sinh^2 u) - 1 / (4 u^2)) / m^2]: written that way, neither part cancels.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import sici
from jaxtyping import Array, ArrayLike, Float

from ._args import check_fs, concrete, real_array
from ._precision import require_float64

TERMS = ("Q", "N", "B", "K", "R", "G")
FIELDS = (*TERMS, "f0", "Tc")

# Unit of each parameter, as a template on the rate unit `u`.
PARAM_UNITS = {
    "Q": "{u}*s",
    "N": "{u}/sqrt(Hz)",
    "B": "{u}",
    "K": "{u}/sqrt(s)",
    "R": "{u}/s",
    "G": "{u}",
    "f0": "Hz",
    "Tc": "s",
}


def _as_f64(x):
    try:
        return jnp.asarray(x, dtype=jnp.float64)
    except (TypeError, ValueError):
        raise TypeError(f"NoiseParams fields are numbers or arrays of numbers, got {x!r}") from None


def _g4(x) -> str:
    return f"{x:.4g}"


class NoiseParams(eqx.Module):
    """Coefficients of the gyro noise model, in the data's rate unit `u` and seconds.

    Each field may be a scalar or an array with one entry per gyro/channel; the model
    functions broadcast over them, and the whole object passes through `jit` and `vmap`.

    **Arguments:**

    - `Q`: quantization noise [u s] (AVAR $3Q^2/\\tau^2$).
    - `N`: angle random walk [u/sqrt(Hz)] (AVAR $N^2/\\tau$).
    - `B`: bias instability [u] (ADEV plateau $0.664 B$).
    - `K`: rate random walk [u/sqrt(s)] (AVAR $K^2 \\tau/3$).
    - `R`: rate ramp [u/s] (AVAR $R^2\\tau^2/2$).
    - `f0`: bias-instability cutoff frequency [Hz]; `inf` gives the plateau form.
    - `G`: first-order Gauss-Markov rate, its stationary standard deviation [u].
    - `Tc`: the Gauss-Markov correlation time [s] (inf, the default, only with G = 0).
    """

    Q: Float[Array, " *gyro"] = eqx.field(default=0.0, converter=_as_f64)
    N: Float[Array, " *gyro"] = eqx.field(default=0.0, converter=_as_f64)
    B: Float[Array, " *gyro"] = eqx.field(default=0.0, converter=_as_f64)
    K: Float[Array, " *gyro"] = eqx.field(default=0.0, converter=_as_f64)
    R: Float[Array, " *gyro"] = eqx.field(default=0.0, converter=_as_f64)
    f0: Float[Array, " *gyro"] = eqx.field(default=math.inf, converter=_as_f64)
    G: Float[Array, " *gyro"] = eqx.field(default=0.0, converter=_as_f64)
    Tc: Float[Array, " *gyro"] = eqx.field(default=math.inf, converter=_as_f64)

    def __repr__(self) -> str:
        """The values (equinox's own repr shows only `f64[]`), shapes alone under a trace; G and Tc
        only where G is not 0."""
        values = [concrete(getattr(self, f)) for f in FIELDS]
        if any(v is None for v in values):
            return super().__repr__()
        # the Gauss-Markov pair only where there is one
        markov = bool(np.any(values[FIELDS.index("G")] > 0))
        shown = [f"{f}={v.item():.4g}" if v.ndim == 0 else
                 f"{f}={np.array2string(v, separator=', ', formatter={'float_kind': _g4})}"
                 for f, v in zip(FIELDS, values) if markov or f not in ("G", "Tc")]
        return f"NoiseParams({', '.join(shown)})"

    @property
    def shape(self) -> tuple[int, ...]:
        """The broadcast shape of the fields: () for one gyro, (n_gyros,) for an array."""
        shapes = {f: jnp.shape(getattr(self, f)) for f in FIELDS}
        try:
            return jnp.broadcast_shapes(*shapes.values())
        except ValueError:
            given = ", ".join(f"{f} {s}" for f, s in shapes.items() if s != ())
            raise ValueError(f"NoiseParams fields have shapes that do not broadcast: {given}"
                             ) from None

    def broadcast(self) -> "NoiseParams":
        """The same parameters with every field broadcast to `self.shape`."""
        shape = self.shape
        return NoiseParams(**{f: jnp.broadcast_to(getattr(self, f), shape) for f in FIELDS})

    def select(self, i) -> "NoiseParams":
        """The parameters of gyro `i` (the same object's values for scalar parameters)."""
        p = self.broadcast()
        if p.shape == ():
            return p
        return NoiseParams(**{f: getattr(p, f)[i] for f in FIELDS})

    @staticmethod
    def stack(each) -> "NoiseParams":
        """One `NoiseParams` with an entry per element of `each` (one gyro's each), field by
        field: the inverse of `select`."""
        return NoiseParams(**{f: jnp.stack([getattr(p, f) for p in each]) for f in FIELDS})


def check_params(params, name: str = "params") -> None:
    """Refuse what no noise model is: a field that is NaN, infinite or negative (f0 may be
    inf, the plateau), f0 <= 0, or field shapes that do not broadcast. Traced values (inside
    jit/vmap) are not checked."""
    if not isinstance(params, NoiseParams):
        raise TypeError(f"`{name}` must be a NoiseParams, got {type(params).__name__}")
    params.shape  # noqa: B018  (raises, naming the fields, where shapes do not broadcast)
    for field in FIELDS:
        v = concrete(getattr(params, field))
        if v is None:
            continue
        if field == "f0":
            bad = np.isnan(v) | (v <= 0)
            want = "positive (inf for the plateau)"
        elif field == "Tc":
            bad = np.isnan(v) | (v <= 0)
            want = "positive [s]"
        else:
            bad = ~np.isfinite(v) | (v < 0)
            want = "finite and non-negative"
        if np.any(bad):
            raise ValueError(f"`{name}.{field}` must be {want}, got {v}")
    g, tc = concrete(params.G), concrete(params.Tc)
    if g is not None and tc is not None and np.any(np.broadcast_to(g > 0, np.broadcast_shapes(
            g.shape, tc.shape)) & ~np.isfinite(tc)):
        raise ValueError(f"`{name}.Tc` must be finite where `{name}.G` > 0 (the Gauss-Markov "
                         f"correlation time [s]), got G={g}, Tc={tc}")


def _bias_instability_factor(x: Array) -> Array:
    """The bracket of the cosine-integral BI formula divided by ln 2 (REFERENCE sec. 1).

    Goes from 0 at x = 0 to 1 as x -> inf. Below x = 1e-3 the closed form cancels
    catastrophically, so its Taylor series x^2/2 - x^4/6 is used instead.
    """
    small = x < 1e-3
    xs = jnp.where(small, 1.0, x)  # keep the unused branch finite for gradients
    si2, ci2 = sici(2.0 * xs)
    si4, ci4 = sici(4.0 * xs)
    del si2, si4
    s, c = jnp.sin(xs), jnp.cos(xs)
    closed = math.log(2.0) - s**3 / (2.0 * xs**2) * (s + 4.0 * xs * c) + ci2 - ci4
    series = 0.5 * x**2 - x**4 / 6.0
    return jnp.where(small, series, closed) / math.log(2.0)


def _bi_factor_with_cutoff(f0: Array, tau: Array) -> Array:
    """BI factor for cutoff f0, equal to 1 (the plateau) where f0 is infinite."""
    finite = jnp.isfinite(f0)
    x = jnp.pi * jnp.where(finite, f0, 1.0) * tau
    return jnp.where(finite, _bias_instability_factor(x), 1.0)


def _cin(x: Array) -> Array:
    """Cin(x) = int_0^x (1 - cos t) / t dt = gamma + ln x - Ci(x), with its series near 0."""
    small = x < 1e-2
    xs = jnp.where(small, 1.0, x)
    closed = np.euler_gamma + jnp.log(xs) - sici(xs)[1]
    return jnp.where(small, x**2 / 4.0 - x**4 / 96.0, closed)


# Composite Gauss-Legendre rule on [0, 1]: 32 panels of 64 nodes.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(64)
_NODES = ((np.arange(32)[:, None] + 0.5 * (_GL_X[None, :] + 1.0)) / 32.0).ravel()
_WEIGHTS = np.tile(_GL_W / 64.0, 32)


def _smooth_kernel_part(u: Array) -> Array:
    """(1/sin^2 u - 1/u^2)/u - 1/(3u): smooth on [0, pi/2], ~ u/15 near 0."""
    small = u < 0.05
    us = jnp.where(small, 1.0, u)
    closed = (1.0 / jnp.sin(us) ** 2 - 1.0 / us**2) / us - 1.0 / (3.0 * us)
    return jnp.where(small, u / 15.0 + 2.0 * u**3 / 189.0 + u**5 / 675.0, closed)


def _discrete_bi_excess(m: Array, u0: Array) -> Array:
    """I(m) / m^2: what sampling adds to the band-limited continuous BI bracket.

    The AVAR of sampled data with PSD S(f) = B^2/(2 pi f) on 0 < f <= f0 <= fs/2 is
    (2B^2/pi) int_0^u0 sin^4(m u) / (m^2 u sin^2 u) du, u0 = pi f0 / fs. Splitting
    1/sin^2 u = 1/u^2 + 1/3 + u h(u) leaves the continuous formula, a Cin closed form for the
    1/3, and a smooth remainder integrated by Gauss-Legendre. Beyond m = 256 the remainder's
    oscillating part is below 1e-7 of the total and sin^4 is replaced by its mean 3/8.
    """
    x = m * u0
    cin_part = (4.0 * _cin(2.0 * x) - _cin(4.0 * x)) / 24.0
    u = u0[..., None] * _NODES
    w = u0[..., None] * _WEIGHTS
    osc = jnp.where(m[..., None] <= 256, jnp.sin(m[..., None] * u) ** 4, 0.375)
    smooth_part = jnp.sum(w * osc * _smooth_kernel_part(u), axis=-1)
    return (cin_part + smooth_part) / m**2


def _gm_bracket(x: Array) -> Array:
    """Gauss-Markov AVAR / G^2 at x = tau / Tc, continuous time: (2/x) [1 - E (2 + E) / (2x)],
    E = 1 - e^(-x); below x = 1e-2 (where the bracket cancels to x^2 / 3) its series."""
    small = x < 1e-2
    xs = jnp.where(small, 1.0, x)
    e = -jnp.expm1(-xs)
    closed = (2.0 / xs) * (1.0 - e * (2.0 + e) / (2.0 * xs))
    series = x * (2.0 / 3.0 + x * (-0.5 + x * (7.0 / 30.0 + x * (-1.0 / 12.0))))
    return jnp.where(small, series, closed)


def _gm_discrete_excess(m: Array, u: Array) -> Array:
    """What sampling adds to `_gm_bracket`, per G^2: (coth u - 1/u) / m - E (2 + E)
    (1 / (4 sinh^2 u) - 1 / (4 u^2)) / m^2, u = dt / (2 Tc), E = 1 - e^(-2 m u) (module
    docstring); each difference by its series below u = 1e-2."""
    small = u < 1e-2
    us = jnp.where(small, 1.0, u)
    coth = jnp.where(small, u * (1.0 / 3.0 - u * u / 45.0), 1.0 / jnp.tanh(us) - 1.0 / us)
    csch = jnp.where(small, -1.0 / 12.0 + u * u / 60.0,
                     0.25 / jnp.sinh(us) ** 2 - 0.25 / us**2)
    e = -jnp.expm1(-2.0 * m * u)
    return coth / m - e * (2.0 + e) * csch / m**2


def _gm_avar(g: Array, tc: Array, tau: Array, dt=None) -> Array:
    """The Gauss-Markov term's AVAR [u^2]: continuous time, or sampled at `dt`; 0 where
    G = 0 (whatever Tc, inf included)."""
    on = (g > 0) & jnp.isfinite(tc)
    tcs = jnp.where(on, tc, 1.0)
    out = _gm_bracket(tau / tcs)
    if dt is not None:
        out = out + _gm_discrete_excess(tau / dt, dt / (2.0 * tcs))
    return jnp.where(on, g**2 * out, 0.0)


def avar_model(
    params: NoiseParams, tau: ArrayLike, fs: float | None = None
) -> Float[Array, " tau *gyro"]:
    """The Allan variance of the noise model at averaging times `tau`.

    **Arguments:**

    - `params`: the noise coefficients, scalar or one entry per gyro.
    - `tau`: averaging times [s], shape `(n_tau,)`.
    - `fs`: sample rate [Hz]. When given, the result is the exact Allan variance of *sampled*
      data at cluster sizes $m = \\tau f_s$: the rate random walk gains its discrete-time term
      $K^2 \\tau/3 \\to K^2 \\Delta t (2m^2+1)/(6m)$ (22% in ADEV at m = 1) and the bias
      instability is that of a sampled flicker process band-limited at
      $\\min(f_0, f_s/2)$ (40% above the continuous form at m = 1), and the Gauss-Markov
      term is that of the sampled AR(1) rate. Quantization, white noise and ramp are exact
      either way.

    **Returns:**

    The AVAR [u^2], shape `tau.shape + params.shape`.
    """
    require_float64()
    check_params(params)
    fs = None if fs is None else check_fs(fs)
    tau = real_array(tau, "tau", "positive and finite [s]", lambda v: v > 0)
    dt = None if fs is None else jnp.asarray(1.0 / fs, dtype=jnp.float64)
    return _avar_model(params.broadcast(), tau, dt)


@jax.jit
def _avar_model(p: NoiseParams, tau: Array, dt: Array | None) -> Array:
    """`avar_model` of checked arguments, `dt` = 1 / fs or None (continuous time): one
    compiled program per shape (run eagerly, its few dozen operations were dispatched and
    compiled one by one for every new tau grid)."""
    tau = tau.reshape(tau.shape + (1,) * len(p.shape))
    rrw = p.K**2 * tau / 3.0
    bi_bracket = _bi_factor_with_cutoff(p.f0, tau)
    gm = _gm_avar(p.G, p.Tc, tau, dt)
    if dt is not None:
        # b_k = b_{k-1} + K sqrt(dt) w_k has AVAR K^2 dt (2 m^2 + 1) / (6 m), m = tau / dt
        rrw = rrw + p.K**2 * dt**2 / (6.0 * tau)
        u0 = jnp.pi * jnp.minimum(p.f0, 0.5 / dt) * dt
        m = tau / dt
        bi_bracket = _bias_instability_factor(m * u0) + _discrete_bi_excess(
            m, jnp.broadcast_to(u0, jnp.broadcast_shapes(u0.shape, m.shape))) / math.log(2.0)
    bi = (2.0 * math.log(2.0) / math.pi) * p.B**2 * bi_bracket
    return 3.0 * p.Q**2 / tau**2 + p.N**2 / tau + bi + rrw + p.R**2 * tau**2 / 2.0 + gm


def avar_terms(
    params: NoiseParams, tau: ArrayLike, fs: float | None = None
) -> dict[str, Float[Array, " tau *gyro"]]:
    """The Allan variance of each term of the model on its own, keyed by term name."""
    zero = jnp.zeros_like(params.broadcast().N)
    out = {}
    for term in TERMS:
        fields = {t: (getattr(params, t) if t == term else zero) for t in TERMS}
        out[term] = avar_model(NoiseParams(**fields, f0=params.f0, Tc=params.Tc), tau, fs)
    return out


def psd_model(
    params: NoiseParams, f: ArrayLike, fs: float | None = None
) -> Float[Array, " freq *gyro"]:
    """The two-sided power spectral density of the noise model at frequencies `f`.

    Related to `avar_model` by $\\sigma^2(\\tau) = 4\\int_0^\\infty S(f)
    \\sin^4(\\pi f\\tau)/(\\pi f\\tau)^2\\,df$ (IEEE Std 952).

    **Arguments:**

    - `params`: the noise coefficients.
    - `f`: frequencies [Hz], non-zero.
    - `fs`: sample rate [Hz]; needed only for the quantization term, whose PSD
      $(2\\pi f)^2 Q^2 \\tau_s$ scales with the sample interval $\\tau_s = 1/f_s$.

    **Returns:**

    The PSD [u^2/Hz], shape `f.shape + params.shape`.
    """
    require_float64()
    check_params(params)
    fs = None if fs is None else check_fs(fs)
    f = jnp.abs(real_array(f, "f", "non-zero and finite [Hz]", lambda v: v != 0))
    p = params.broadcast()
    f = f.reshape(f.shape + (1,) * len(p.shape))
    if fs is None:
        quant = eqx.error_if(
            jnp.zeros_like(f * p.Q), jnp.any(p.Q != 0), "psd_model: the Q term needs `fs`"
        )
    else:
        quant = (2.0 * jnp.pi * f) ** 2 * p.Q**2 / jnp.asarray(fs, dtype=jnp.float64)
    bi = jnp.where(f <= p.f0, p.B**2 / (2.0 * jnp.pi * f), 0.0)
    rrw = (p.K / (2.0 * jnp.pi)) ** 2 / f**2
    ramp = p.R**2 / (2.0 * jnp.pi * f) ** 3
    on = (p.G > 0) & jnp.isfinite(p.Tc)
    tc = jnp.where(on, p.Tc, 1.0)
    gm = jnp.where(on, 2.0 * p.G**2 * tc / (1.0 + (2.0 * jnp.pi * f * tc) ** 2), 0.0)
    return quant + p.N**2 + bi + rrw + ramp + gm

