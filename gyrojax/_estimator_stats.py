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
  ramp  mu_m = R m^2 tau0^2,
  Gauss-Markov (the sampled AR(1) rate, phi = e^(-2u), u = tau0 / (2 Tc))
      -G^2 tau0^2 [|s| (coth u - u / sinh^2 u) / 2 + psi(2u|s|) / (4 sinh^2 u)],
      psi(y) = e^(-y) - 1 + y - y^2 / 2: the AR(1) phase's -D(s)/2 less the even quadratic
      the second difference annihilates, so that nothing cancels when Tc is hours at a kHz.
All but flicker are exact for sampled data; flicker uses its continuous-time form, whose AVAR
is below the sampled one at the first cluster sizes (13% at m = 1 for f0 = 0.3 fs, under 0.5%
from m = 13), where white noise usually dominates anyway.

The core lag sums run over every integer lag within 2 (m_i + m_j) of the lag where the two
second differences share their centre (every term but flicker ends inside m_i + m_j) or,
beyond 513 lags, by the trapezoid rule on 513 of them: c is a piecewise polynomial in l
there, good to 1e-5 (tested against the all-integer sum). Band-limited flicker goes on:
below tau ~ 1/f0 its rate is smooth and its second differences stay correlated out to
~fs/f0 lags (leaving it out made the shortest taus' variances 2x too small at fs/f0 = 20,
70x at 1000). Differencing G cannot reach there (the 9 terms cancel to (m/l)^4 of G), so
the tail comes from the spectral form of c, as smooth factors of 1, sin and cos of 2 pi f0
tau0 s (s the lag between the two second differences' centres), summed over cells of integer
lags growing 10% at a time out to the log's end: 1e-5 of the sums against quadrature of the
spectral integral at every lag (the test asks 1e-4), for fs/f0 from 2 to 200. A cutoff of
hours in a long log sets the shortest taus against the longest (2 pi f0 tau0 min(m_i, m_j)
down to 1e-6): there the small cluster's second difference of the cosine-integral tails is
taken analytically, as the 9-term form cancels to that squared (errors as large as c
itself at 1e-6).
Quantization's covariance sits on 9 isolated lags and is added there exactly. The
Gauss-Markov term's c decays as e^(-2u|l|) beyond the core (every one of the 9 shifted lags on
one side, where the |s| and psi's polynomial parts cancel): c(l) = -G^2 tau0^2 E_i^2 E_j^2
e^(-2u(l - 2 m_i)) / (4 sinh^2 u), E = 1 - e^(-2u m), and its sums against the piecewise-linear
pair counts are geometric series, added in closed form out to the log's end. Beside flicker,
the tail's c is the sum of the two, and c^2 holds their cross term: flicker's cells (their
factors linear, as above) summed against e^(-2u s) e^(i w s) exactly, by geometric series of
complex ratio (left out, EDFs were 1.6-2.6% off at fs / f0 = 20, Tc fs = 20).

Quantization is the rounding of the angle: its errors u_n are uniform, not Gaussian, and
their fourth cumulant (-6/5 Q^4, kurtosis 1.8 against 3) adds kappa_4 sum_n A^i_n A^j_n to
Cov(S_i, S_j), where A^i_n = sum_k a_kn^2 sums the squared coefficients (1, -2, 1) of u_n in
S_i's second differences: 1, 4, 1 on the three index ranges [p m_i, p m_i + n_i), so the sum
is the 9 overlaps of those ranges. Where quantization dominates it takes a third of the
variance away: the Gaussian form put the shortest taus' variance 1.44x too high and the
correlation of m = 1 and 2 at 0.40, against 0.14 with the term and 0.18 over 400 simulated
logs. Its third cumulant is 0, so the ramp adds nothing to it. `quantization="gaussian"`
leaves it out.
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._noise import NoiseParams, check_params

_N_LAGS = 513
_COEF = np.array([1.0, -2.0, 1.0])
_WEIGHTS = np.outer(_COEF, _COEF).ravel()  # of the 9 terms p, q (p outer)
_STEPS = np.array([-1.0, 0.0, 1.0])  # p - 1 and q - 1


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


def _ci_auxiliary(y):
    """Ci's auxiliary functions f, g for y >= 4: Ci(y) = f(y) sin y - g(y) cos y."""
    z = 1.0 / (y * y)
    near = y < 8.0
    f = jnp.where(near, _poly(_FN4, z) / _poly(_FD4, z), _poly(_FN8, z) / _poly(_FD8, z)) / y
    g = z * jnp.where(near, _poly(_GN4, z) / _poly(_GD4, z), _poly(_GN8, z) / _poly(_GD8, z))
    return f, g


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
    f, g = _ci_auxiliary(yb)
    # Ci(y) = f sin y - g cos y, with sin 2x = 2 s c and cos 2x = 1 - 2 s^2
    cin_high = np.euler_gamma + jnp.log(yb) - (f * 2.0 * s * c - g * (1.0 - 2.0 * s * s))
    closed = 1.5 - s * s / (2.0 * xs**2) - s * c / xs - jnp.where(low, cin_low, cin_high)
    return jnp.where(small, -(x**2) / 6.0 + x**4 / 90.0, closed)


def _band_edge(params: NoiseParams, fs):
    """Flicker's cutoff [Hz] as sampled data see it: the band ends at fs / 2."""
    return jnp.minimum(params.f0, fs / 2.0)


def _gm_u(params: NoiseParams, tau0):
    """u = tau0 / (2 Tc) (1 where there is no Gauss-Markov term, kept finite)."""
    on = (params.G > 0) & jnp.isfinite(params.Tc)
    return jnp.where(on, 0.5 * tau0 / jnp.where(on, params.Tc, 1.0), 1.0), on


def _quarter_csch2(u):
    """1 / (4 sinh^2 u), by its Laurent series below u = 1e-2."""
    small = u < 1e-2
    us = jnp.where(small, 1.0, u)
    return jnp.where(small, 0.25 / u**2 - 1.0 / 12.0 + u * u / 60.0, 0.25 / jnp.sinh(us) ** 2)


def _gauss_markov_cov(params: NoiseParams, a, tau0):
    """The sampled Gauss-Markov rate's part of G(s) at |s| = a (module docstring)."""
    u, on = _gm_u(params, tau0)
    small_u = u < 1e-2
    us = jnp.where(small_u, 1.0, u)
    slope = jnp.where(small_u, u * (1.0 / 3.0 - u * u * (2.0 / 45.0 - u * u * 2.0 / 315.0)),
                      0.5 / jnp.tanh(us) - 0.5 * us / jnp.sinh(us) ** 2)
    inv4s2 = _quarter_csch2(u)
    y = 2.0 * u * a
    small_y = y < 0.1
    ys = jnp.where(small_y, 1.0, y)
    psi = jnp.where(small_y, y**3 * (-1.0 / 6.0 + y * (1.0 / 24.0 + y * (-1.0 / 120.0 + y * (
        1.0 / 720.0 + y * (-1.0 / 5040.0 + y / 40320.0))))), jnp.expm1(-ys) + ys - 0.5 * ys**2)
    return jnp.where(on, -params.G**2 * tau0**2 * (a * slope + psi * inv4s2), 0.0)


def _generalised_cov(params: NoiseParams, s, tau0, fs, with_flicker: bool, with_gm=False):
    """G(s) of the phase [u^2 s^2] at lag s samples (any real s); `with_flicker` False leaves
    out the bias-instability part (for B = 0: its transcendental functions are about 98% of
    the cost), `with_gm` False the Gauss-Markov part."""
    a = jnp.abs(s)
    quant = jnp.where(a == 0, params.Q**2, 0.0)
    white = -0.5 * params.N**2 * tau0 * a
    walk = params.K**2 * tau0**3 * (a**3 - a) / 12.0
    if with_gm:
        walk = walk + _gauss_markov_cov(params, a, tau0)
    if not with_flicker:
        return quant + white + walk
    t = a * tau0
    flicker = -params.B**2 * t**2 / (2.0 * jnp.pi) * _flicker_f(jnp.pi * _band_edge(params, fs) * t)
    return quant + white + walk + flicker


# The flicker tail: lags beyond the core's 2 (m_i + m_j), where every other term's c is 0.
# There c(s) = (B^2 tau0^2 / pi) int_0^w 16 sin^2(v m_i / 2) sin^2(v m_j / 2) cos(v s) / v^3 dv
# (w = 2 pi f0 tau0, s the lag between the two second differences' centres), written as
# P(s) + Q(s) sin ws + R(s) cos ws with P, Q, R smooth, and summed over cells of integer lags
# 1 + 0.1 s wide: in each cell the smooth factors are taken linear (from two points placed
# to give the cell's discrete second moment) and the sines are summed exactly.
_TAIL_GROWTH = 0.1  # 1e-5 of the sums (0.2: 4e-4)
_TAYLOR_TERMS = 6  # powers of v^2 kept in 16 sin^2 sin^2 / v^4 when w (m_i + m_j) <= 4
_WM_TAYLOR = 4.0  # the switch: the series still converge, the 9 tails no longer cancel
_X_SERIES = 3.0  # there, c by its power series in s below w s = 3
_SERIES_TERMS = 14  # 3^28 / 28! < 1e-16
_Y_ASYMPTOTIC = 100.0  # Ci's tail by its asymptotic series beyond
_W_SMALL = 1e-2  # below, a cluster's second difference of the tails is taken analytically
_CI_CELLS = 32  # beyond, s > 21 start, so every shift's w sigma > 164 where w (m_i + m_j) > 4


def _sinc2_coefficients(m_i, m_j):
    """mu_k with 16 sin^2(v m_i / 2) sin^2(v m_j / 2) / v^4 = m_i^2 m_j^2 sum_k mu_k v^(2k):
    the product of the series sinc^2 u = sum_k (-1)^k 2^(2k+1) u^(2k) / (2k+2)!."""
    sinc2 = [(-1) ** k * 2.0 ** (2 * k + 1) / math.factorial(2 * k + 2)
             for k in range(_TAYLOR_TERMS)]
    ui, uj = (0.5 * m_i) ** 2, (0.5 * m_j) ** 2
    return [sum(sinc2[a] * sinc2[k - a] * ui**a * uj ** (k - a) for a in range(k + 1))
            for k in range(_TAYLOR_TERMS)]


def _ci_tail_parts(y):
    """(A, B) with int_y^inf cos u / u^3 du = A sin y + B cos y, y >= 4, along the cells (second
    axis): from Ci = f sin - g cos, A = f / 2 - 1 / 2y and B = 1 / 2y^2 - g / 2, by their
    asymptotic series (Abramowitz & Stegun 5.2.34-35) beyond y = 100, where the differences
    would cancel to 1 / y^2 of f and g; only the first 32 cells can hold y < 100."""
    r = 1.0 / y**2
    a = -r / y * (1.0 + r * (-12.0 + r * (360.0 + r * (-20160.0))))
    b = r * r * (3.0 + r * (-60.0 + r * (2520.0 + r * (-181440.0))))
    near = y[:, :_CI_CELLS]
    yb = jnp.minimum(near, _Y_ASYMPTOTIC)
    f, g = _ci_auxiliary(yb)
    far = near >= _Y_ASYMPTOTIC
    a_near = jnp.where(far, a[:, :_CI_CELLS], 0.5 * f - 0.5 / yb)
    b_near = jnp.where(far, b[:, :_CI_CELLS], 0.5 / yb**2 - 0.5 * g)
    return (jnp.concatenate([a_near, a[:, _CI_CELLS:]], axis=1),
            jnp.concatenate([b_near, b[:, _CI_CELLS:]], axis=1))


def _small_cluster_tails(a, b, sigma, m_i, m_j, w):
    """(Q, R) of the 9 cosine-integral tails where w min(m_i, m_j) < 1e-2, from their (A, B)
    at the shifted lags `sigma` (the 9 shifts first, i's steps outer). There the small
    cluster's second difference cancels to (w m)^2 of its terms, so it is taken analytically:
    with F(sigma) = int_w^inf cos(v sigma) / v^3 dv, F2 = Ci(w sigma) and F4 = -w sin(w sigma) /
    sigma - cos(w sigma) / sigma^2 (its 2nd and 4th derivatives), the difference is
    m^2 F2 + m^4 F4 / 12; the next term is (w m)^4 / 360 of it, 3e-11 at the switch, where the
    9-term form is good to 1e-8. Ci = f sin - g cos with f = 2A + 1/y, g = 1/y^2 - 2B."""
    ex = (...,) + (None,) * (sigma.ndim - 1)
    j_small = m_j <= m_i

    def central(v):  # at the large cluster's 3 steps, the small one's centre
        v = v.reshape((3, 3) + v.shape[1:])
        return jnp.where(j_small, v[:, 1], v[1, :])

    a, b, sig = central(a), central(b), central(sigma)
    shift = jnp.where(j_small, -m_i, m_j) * _STEPS[ex]
    m = jnp.minimum(m_i, m_j)
    y = jnp.maximum(w * sig, 4.0)  # > 4 wherever used; kept finite where not (gradients)
    f, g = 2.0 * a + 1.0 / y, 1.0 / y**2 - 2.0 * b
    u = m**2 * f - m**4 * w / (12.0 * sig)  # on sin(w sigma)
    v = -(m**2) * g - m**4 / (12.0 * sig**2)  # on cos(w sigma)
    co, so = jnp.cos(w * shift), jnp.sin(w * shift)
    q = -jnp.sum(_COEF[ex] * (u * co - v * so), axis=0)
    r = -jnp.sum(_COEF[ex] * (u * so + v * co), axis=0)
    return q, r


def _flicker_tail_parts(s, m_i, m_j, w):
    """(P, Q, R) of c(s) / (B^2 tau0^2 / pi) at lags s > 2 (m_i + m_j) from the centre.

    Where w (m_i + m_j) <= 4, the sinc^2 factors' Taylor series (6 terms; at the switch 5e-5
    of c for equal sizes, 1.7e-3 for m_j = 1, where the tail is a few % of the sums) leaves
    p(v) cos vs to integrate, p an odd polynomial: by parts, exactly, P, Q and R are
    polynomials in 1 / s with p's derivatives at 0 and w for coefficients; below w s = 3,
    where those cancel, c is the power series in s (14 terms), all in P. Beyond,
    each of the 9 shifted terms is split at w: [0, inf) gives the unbanded flicker's smooth
    part, the same P (its asymptotic series in the shifts over s; s > 2 (m_i + m_j) keeps the
    terms 4x apart), and [w, inf) the cosine integral's tail, in closed form per shift
    (a cluster with w m < 1e-2 differenced analytically: `_small_cluster_tails`)."""
    mu = _sinc2_coefficients(m_i, m_j)
    coef = [m_i**2 * m_j**2 * u for u in mu]  # p(v) = sum_k coef_k v^(2k+1)

    def deriv_at_w(j):  # p^(j)(w)
        return sum(coef[k] * math.perm(2 * k + 1, j) * w ** (2 * k + 1 - j)
                   for k in range(_TAYLOR_TERMS) if 2 * k + 1 >= j)

    inv = 1.0 / s
    inv2 = inv * inv
    p_coef = [(-1.0) ** (i + 1) * math.factorial(2 * i + 1) * coef[i] for i in range(_TAYLOR_TERMS)]
    q_coef = [(-1.0) ** i * deriv_at_w(2 * i) for i in range(_TAYLOR_TERMS)]
    r_coef = [(-1.0) ** i * deriv_at_w(2 * i + 1) for i in range(_TAYLOR_TERMS)]
    smooth = _poly(p_coef[::-1], inv2) * inv2
    taylor_q = _poly(q_coef[::-1], inv2) * inv
    taylor_r = _poly(r_coef[::-1], inv2) * inv2
    # c = sum_i (-1)^i s^(2i) / (2i)! E_i, E_i = int_0^w v^(2i) p(v) dv
    e_coef = [(-1.0) ** i / math.factorial(2 * i) * sum(
        coef[k] * w ** (2 * k + 2 * i + 2) / (2 * k + 2 * i + 2) for k in range(_TAYLOR_TERMS))
        for i in range(_SERIES_TERMS)]
    near = w * s < _X_SERIES
    series = _poly(e_coef[::-1], jnp.where(near, s * s, 0.0))
    taylor_p = jnp.where(near, series, smooth)
    taylor_q, taylor_r = jnp.where(near, 0.0, taylor_q), jnp.where(near, 0.0, taylor_r)

    # the 9 terms' [w, inf) parts (cells on the second axis), on sin ws and cos ws
    shifts = (_STEPS[None, :] * m_j - _STEPS[:, None] * m_i).ravel()
    ex = (...,) + (None,) * s.ndim
    sigma = s[None] + shifts[ex]
    a, b = _ci_tail_parts(jnp.maximum(w * sigma, 4.0))
    co, so = jnp.cos(w * shifts)[ex], jnp.sin(w * shifts)[ex]
    c = _WEIGHTS[ex] * sigma**2
    q = -jnp.sum(c * (a * co - b * so), axis=0)
    r = -jnp.sum(c * (a * so + b * co), axis=0)
    # a tiny cluster against a large one: its difference in closed form instead
    q_small, r_small = _small_cluster_tails(a, b, sigma, m_i, m_j, w)
    small = w * jnp.minimum(m_i, m_j) < _W_SMALL
    q, r = jnp.where(small, q_small, q), jnp.where(small, r_small, r)
    taylor = w * (m_i + m_j) <= _WM_TAYLOR
    return (jnp.where(taylor, taylor_p, smooth), jnp.where(taylor, taylor_q, q),
            jnp.where(taylor, taylor_r, r))


def _wave_sums(phi, h):
    """(S0, S1): sum_u e^(i phi u) and sum_u u sin(phi u) over the h integers u centred on 0
    (u = -(h-1)/2 .. (h-1)/2), phi in [-pi, pi]."""
    small = jnp.abs(phi) * h < 0.1  # by the power series in phi (sums of u^2 and u^4)
    hs = jnp.where(small, 1.0, jnp.sin(0.5 * phi))
    u2 = h * (h * h - 1.0) / 12.0
    u4 = h * (h * h - 1.0) * (3.0 * h * h - 7.0) / 240.0
    s0 = jnp.where(small, h - phi**2 * u2 / 2.0 + phi**4 * u4 / 24.0,
                   jnp.sin(0.5 * phi * h) / hs)
    s1 = jnp.where(small, phi * u2 - phi**3 * u4 / 6.0,
                   -(0.5 * h * jnp.cos(0.5 * phi * h) * hs - 0.5 * jnp.sin(0.5 * phi * h)
                     * jnp.cos(0.5 * phi)) / hs**2)
    return s0, s1


def _tail_cells(n_samples: int) -> int:
    """Cells per side that reach the log's last lag from the nearest start, 5, in 32s (each
    count compiles `_moments` once): 128 up to 5e5 samples, 224 up to 2e9."""
    need = math.log(n_samples / 5.0 + 1.0) / math.log1p(_TAIL_GROWTH) + 1.0
    return 32 * math.ceil(need / 32)


def _flicker_tail_sums(params, m_i, m_j, start, stop, lag_of, count, tau0, fs, cells,
                       decay=None):
    """sum N c^2 and sum N c over the integer lag offsets |s| in [start, stop] on one side;
    with `decay` = (lam, ref), also sum N c e^(-lam (|s| - ref)): flicker's part of the cross
    term with the Gauss-Markov c (`_pair_moments`)."""
    w = 2.0 * jnp.pi * _band_edge(params, fs) * tau0
    amp = params.B**2 * tau0**2 / jnp.pi
    k = jnp.arange(cells + 1, dtype=jnp.float64)
    grid = k + start * ((1.0 + _TAIL_GROWTH) ** k - 1.0)  # steps >= 1, geometric far out
    edges = jnp.minimum(start - 0.5 + jnp.round(grid), stop + 0.5)
    h = jnp.maximum(jnp.diff(edges), 0.0)
    safe = jnp.maximum(h, 1.0)
    mid = 0.5 * (edges[1:] + edges[:-1])
    # two points per cell whose mean of any quadratic is its mean over the cell's integers
    delta = jnp.sqrt((safe * safe - 1.0) / 12.0)
    pts = mid[:, None] + jnp.stack([-delta, delta], axis=1)
    pts = jnp.where(h[:, None] > 0, pts, start)  # empty cells: away from s ~ 0 (no overflow)
    p, q, r = _flicker_tail_parts(pts, m_i, m_j, w)
    n = count(lag_of(pts))
    level = jnp.mean(n * (p * p + 0.5 * (q * q + r * r)), axis=1)
    level_c = jnp.mean(n * p, axis=1)

    slope = jnp.where(delta > 0, 0.5 / jnp.where(delta > 0, delta, 1.0), 0.0)

    def wave_basis(phi):
        phi = jnp.where(phi > jnp.pi, phi - 2.0 * jnp.pi, phi)  # same values at integer l
        return _wave_sums(phi, safe) + (jnp.sin(phi * mid), jnp.cos(phi * mid))

    def wave(amp_sin, amp_cos, basis):
        # sum over the cell of a(l) sin(phi l) + b(l) cos(phi l), a and b linear in l
        s0, s1, sn, cs = basis
        a0, a1 = jnp.mean(amp_sin, axis=1), (amp_sin[:, 1] - amp_sin[:, 0]) * slope
        b0, b1 = jnp.mean(amp_cos, axis=1), (amp_cos[:, 1] - amp_cos[:, 0]) * slope
        return s0 * (a0 * sn + b0 * cs) + s1 * (a1 * cs - b1 * sn)

    once, twice = wave_basis(w), wave_basis(2.0 * w)
    sum_sq = (h * level + wave(2.0 * n * p * q, 2.0 * n * p * r, once)
              + wave(n * q * r, 0.5 * n * (r * r - q * q), twice))
    sum_lin = h * level_c + wave(n * q, n * r, once)
    used = h > 0
    sums = (amp**2 * jnp.sum(jnp.where(used, sum_sq, 0.0)),
            amp * jnp.sum(jnp.where(used, sum_lin, 0.0)))
    if decay is None:
        return sums
    lam, ref = decay
    # the smooth factors linear in the cell (as above) against e^(-lam s) e^(i phi s), summed
    # exactly: the exponential can fall by orders of magnitude across one cell
    first = edges[:-1] + 0.5
    centre = 0.5 * (safe - 1.0)  # v = j - centre, j = 0 .. h - 1 from the cell's first lag
    # an empty side can put first - ref near -T / 3: clamped, its exponential stays finite
    # and the masked cells' gradients are 0, not 0 * inf
    after_ref = jnp.maximum(first - ref, 0.0)

    def decaying(amp_lin, phi):
        a0, a1 = jnp.mean(amp_lin, axis=1), (amp_lin[:, 1] - amp_lin[:, 0]) * slope
        z = jax.lax.complex(lam * jnp.ones_like(first), -phi * jnp.ones_like(first))
        s0, s1 = _geometric_sums(z, safe)
        phase = jax.lax.complex(-lam * after_ref, phi * first)
        a0, a1, v0 = (a.astype(z.dtype) for a in (a0, a1, centre))
        return jnp.exp(phase) * (a0 * s0 + a1 * (s1 - v0 * s0))

    # sum of (smooth + q sin + r cos) e^(-lam (s - ref)): the sine's part is an imaginary one
    sum_decay = (jnp.real(decaying(n * p, jnp.zeros_like(w))) + jnp.imag(decaying(n * q, w))
                 + jnp.real(decaying(n * r, w)))
    return sums + (amp * jnp.sum(jnp.where(used, sum_decay, 0.0)),)


def _geometric_sums(lam, n):
    """(sum_j x^j, sum_j j x^j) over j = 0 .. n - 1, x = e^(-lam), n >= 0 (lam real >= 0, or
    complex with Re lam >= 0); by their power series in lam where |lam n| < 1e-2 (the closed
    forms cancel there)."""
    empty = n <= 0
    n = jnp.maximum(n, 0.0).astype(jnp.result_type(lam))
    ln = lam * n
    small = jnp.abs(ln) < 1e-2
    lam_s = jnp.where(small, 1.0, lam)
    ls = lam_s * n
    x = jnp.exp(-lam_s)
    s0_closed = jnp.expm1(-ls) / jnp.expm1(-lam_s)
    s1_closed = x * (1.0 - n * jnp.exp(-lam_s * (n - 1.0)) + (n - 1.0) * jnp.exp(-ls)) / (
        jnp.expm1(-lam_s) ** 2)
    k = n - 1.0  # sums of j^p over j = 0 .. k
    p1, p2 = k * (k + 1.0) / 2.0, k * (k + 1.0) * (2.0 * k + 1.0) / 6.0
    p3, p4 = p1 * p1, k * (k + 1.0) * (2.0 * k + 1.0) * (3.0 * k * k + 3.0 * k - 1.0) / 30.0
    p5 = p1 * p1 * (2.0 * k * k + 2.0 * k - 1.0) / 3.0
    s0_series = n - lam * p1 + lam**2 * p2 / 2.0 - lam**3 * p3 / 6.0 + lam**4 * p4 / 24.0
    s1_series = p1 - lam * p2 + lam**2 * p3 / 2.0 - lam**3 * p4 / 6.0 + lam**4 * p5 / 24.0
    return (jnp.where(empty, 0.0, jnp.where(small, s0_series, s0_closed)),
            jnp.where(empty, 0.0, jnp.where(small, s1_series, s1_closed)))


def _counted_geometric(lam, first, last, n_near, n_far):
    """sum over integer offsets t = first .. last of count(t) e^(-lam (t - first)), where
    count(t) = min(n_near, n_far - t) (the pair counts on one side of the centre)."""
    knee = n_far - n_near  # count is n_near up to here, then falls by one per lag
    a_end = jnp.minimum(last, knee)
    s0, _ = _geometric_sums(lam, a_end - first + 1.0)
    flat = n_near * s0
    b_start = jnp.maximum(first, knee + 1.0)
    s0b, s1b = _geometric_sums(lam, last - b_start + 1.0)
    falling = jnp.exp(-lam * (b_start - first)) * ((n_far - b_start) * s0b - s1b)
    return flat + falling


def _gm_tail_amplitude(params: NoiseParams, m_i, m_j, tau0):
    """(u, A): beyond the core the Gauss-Markov c is A e^(-2u (s - m_i - m_j)) on both sides,
    s the lag's distance from the centre m_i - m_j (module docstring)."""
    u, on = _gm_u(params, tau0)
    e_i, e_j = -jnp.expm1(-2.0 * u * m_i), -jnp.expm1(-2.0 * u * m_j)
    return u, jnp.where(on, -params.G**2 * tau0**2 * e_i**2 * e_j**2 * _quarter_csch2(u), 0.0)


def _gm_tail_sums(params: NoiseParams, m_i, m_j, n_i, n_j, lo, hi, tau0):
    """sum N c^2 and sum N c of the Gauss-Markov term beyond the core [lo, hi] on both sides,
    out to the log's end (module docstring)."""
    u, amp = _gm_tail_amplitude(params, m_i, m_j, tau0)
    total_c2, total_c = 0.0, 0.0
    # + side: lags l = hi + 1 .. n_j - 1, count min(n_i, n_j - l), c = amp e^(-2u (l - 2 m_i));
    # - side: t = -l = -lo + 1 .. n_i - 1, count min(n_j, n_i - t), c = amp e^(-2u (t - 2 m_j))
    for first, last, n_near, n_far, m_own in ((hi + 1.0, n_j - 1.0, n_i, n_j, m_i),
                                              (1.0 - lo, n_i - 1.0, n_j, n_i, m_j)):
        # beyond the kinks first - 2 m_own > m_i + m_j; where the core reached the log's end
        # the tail is empty (and the clamp keeps its unused exponential finite)
        start = jnp.where(last >= first, jnp.exp(-2.0 * u * jnp.maximum(first - 2.0 * m_own,
                                                                          0.0)), 0.0)
        total_c2 = total_c2 + amp**2 * start**2 * _counted_geometric(4.0 * u, first, last,
                                                                    n_near, n_far)
        total_c = total_c + amp * start * _counted_geometric(2.0 * u, first, last, n_near,
                                                            n_far)
    return total_c2, total_c


def _pair_moments(params: NoiseParams, m_i, m_j, n_i, n_j, tau0, fs, with_flicker, cells,
                  with_gm=False):
    """For one pair of cluster sizes: c_ij(0) and the lag sums sum N c^2 and sum N c."""
    reach = 2.0 * (m_i + m_j)
    shift = m_i - m_j  # the lag at which the two second differences share their centre
    lo = jnp.maximum(-(n_i - 1.0), shift - reach)
    hi = jnp.minimum(n_j - 1.0, shift + reach)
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

    def c_smooth(lags):  # c without quantization's
        # the 9 shifted terms as the rows of one (9, lags) array: one copy of G's code to
        # compile (9 copies, summed one by one, took 2x the compile time and ran no faster;
        # a (lags, 3, 3) layout ran 10x slower)
        g = _generalised_cov(smooth, lags[None, :] + offsets.reshape(9, 1), tau0, fs,
                             with_flicker, with_gm)
        return jnp.sum(_WEIGHTS[:, None] * g, axis=0)

    def c_quant(lags):  # quantization's c: Q^2 on the 9 lags p - q alone
        hit = lags[:, None] + offsets.ravel()[None, :] == 0.0
        return params.Q**2 * jnp.sum(jnp.where(hit, _WEIGHTS, 0.0), axis=1)

    def count(lags):
        return jnp.maximum(0.0, jnp.minimum(n_i, n_j - lags) - jnp.maximum(0.0, -lags))

    c = c_smooth(lag)
    sum_c2 = jnp.sum(w * count(lag) * c * c)
    sum_c = jnp.sum(w * count(lag) * c)
    # quantization's covariance lives on the 9 lags p - q alone: added there exactly, each
    # distinct lag once; those lags and lag 0 share one evaluation of the other terms
    spikes = -offsets.ravel()
    once = 1.0 / jnp.sum(jnp.where(spikes[:, None] == spikes[None, :], 1.0, 0.0), axis=1)
    few = jnp.concatenate([spikes, jnp.zeros(1)])
    c_few, q_few = c_smooth(few), c_quant(few)
    c_rest, c_q = c_few[:-1], q_few[:-1]
    n_s = count(spikes) * once
    sum_c2 = sum_c2 + jnp.sum(n_s * c_q * (2.0 * c_rest + c_q))
    sum_c = sum_c + jnp.sum(n_s * c_q)
    if with_gm:  # beyond the core only flicker's and the Gauss-Markov term's c are non-zero
        tail_c2, tail_c = _gm_tail_sums(params, m_i, m_j, n_i, n_j, lo, hi, tau0)
        sum_c2, sum_c = sum_c2 + tail_c2, sum_c + tail_c
    if with_flicker:
        # with a Gauss-Markov term too, the tail's c is the sum of the two: its square holds
        # the cross term 2 N c_flicker c_gm (without it EDFs were 1.6-2.6% off at fs / f0 = 20
        # and Tc fs = 20)
        u_gm, amp_gm = _gm_tail_amplitude(params, m_i, m_j, tau0) if with_gm else (None, None)

        def side_sums(start, stop, side):
            return _flicker_tail_sums(params, m_i, m_j, start, stop, lambda s: shift + side * s,
                                      count, tau0, fs, cells,
                                      (2.0 * u_gm, m_i + m_j) if with_gm else None)

        tails = jax.vmap(side_sums)(
            jnp.stack([hi - shift + 1.0, shift - lo + 1.0]),
            jnp.stack([n_j - 1.0 - shift, n_i - 1.0 + shift]), jnp.asarray([1.0, -1.0]))
        sum_c2, sum_c = sum_c2 + jnp.sum(tails[0]), sum_c + jnp.sum(tails[1])
        if with_gm:
            sum_c2 = sum_c2 + 2.0 * amp_gm * jnp.sum(tails[2])
    return c_few[-1] + q_few[-1], sum_c2, sum_c, _quantization_overlaps(m_i, m_j, n_i, n_j)


def _quantization_overlaps(m_i, m_j, n_i, n_j):
    """sum_n A^i_n A^j_n (module docstring): the weighted overlaps of the index ranges
    [p m_i, p m_i + n_i) and [q m_j, q m_j + n_j), weights 1, 4, 1 in p and in q."""
    steps = jnp.asarray(_STEPS + 1.0)  # p, q = 0, 1, 2
    weights = jnp.asarray(_COEF**2)
    a, b = steps[:, None] * m_i, steps[None, :] * m_j
    overlap = jnp.maximum(0.0, jnp.minimum(a + n_i, b + n_j) - jnp.maximum(a, b))
    return jnp.sum(weights[:, None] * weights[None, :] * overlap)


@functools.partial(jax.jit, static_argnames=("with_flicker", "cells", "with_gm"))
def _moments(params: NoiseParams, m_i, m_j, n_i, n_j, tau0, fs, with_flicker: bool, cells: int,
             with_gm: bool = False):
    def one(args):
        return _pair_moments(params, *args, tau0, fs, with_flicker, cells, with_gm)

    return jax.lax.map(one, (m_i, m_j, n_i, n_j), batch_size=128)


_QUANTIZATION_KAPPA4 = {"uniform": -1.2, "gaussian": 0.0}  # fourth cumulant / Q^4


def estimator_covariance(params: NoiseParams, m, n_samples: int, fs: float, *,
                         quantization: str = "uniform"):
    """Model AVAR, EDF and the covariance of ln(AVAR estimates) at cluster sizes `m`.

    **Arguments:** scalar `params` [u, s], integer cluster sizes `m` (each <= n_samples / 2),
    log length `n_samples` (rate samples), `fs` [Hz]; `quantization`: the distribution of the
    quantization's angle errors, `"uniform"` (the rounding to a step, as `simulate` draws
    them) or `"gaussian"` (every term Gaussian, as SP 1065's EDF formulas assume).

    **Returns:** `(avar, edf, cov_ln)`: the expected AVAR [u^2] (n_tau,), the equivalent degrees
    of freedom 2 E[S]^2 / Var S (n_tau,), and Cov(ln sigma^2_i, ln sigma^2_j) (n_tau, n_tau),
    to first order (delta method).
    """
    check_params(params)
    if quantization not in _QUANTIZATION_KAPPA4:
        raise ValueError(f"`quantization` must be one of {tuple(_QUANTIZATION_KAPPA4)}, got "
                         f"{quantization!r}")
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
    with_gm = isinstance(params.G, jax.core.Tracer) or bool(np.any(np.asarray(params.G)))
    moments = _moments(params, *(jnp.asarray(np.pad(a, (0, pad), mode="edge")) for a in (
        m[iu], m[ju], n_terms[iu], n_terms[ju])), 1.0 / fs, float(fs), with_flicker,
        # no flicker tail: one compile for every length
        _tail_cells(n_samples) if with_flicker else 0, with_gm)
    kappa4 = _QUANTIZATION_KAPPA4[quantization] * params.Q**4
    return _assemble(moments, params.R, kappa4, m, n_terms, 1.0 / fs)


@jax.jit
def _assemble(moments, ramp, kappa4, m, n_terms, tau0):
    """(avar, edf, cov_ln) from the pairs' moments (upper triangle, row by row, padded);
    `kappa4` [phase^4]: the quantization errors' fourth cumulant."""
    n_tau = m.shape[0]
    iu, ju = np.triu_indices(n_tau)
    c0, sum_c2, sum_c, overlaps = (a[:iu.size] for a in moments)
    mu = ramp * m**2 * tau0**2
    diag = iu == ju
    c_diag = jnp.zeros(n_tau).at[iu[diag]].set(c0[diag])
    mean_s = n_terms * (c_diag + mu**2)
    cov_pairs = 2.0 * sum_c2 + 4.0 * mu[iu] * mu[ju] * sum_c + kappa4 * overlaps
    cov_s = jnp.zeros((n_tau, n_tau)).at[iu, ju].set(cov_pairs).at[ju, iu].set(cov_pairs)
    avar = mean_s / (n_terms * 2.0 * m**2 * tau0**2)
    edf = 2.0 * mean_s**2 / jnp.diagonal(cov_s)
    return avar, edf, cov_s / (mean_s[:, None] * mean_s[None, :])
