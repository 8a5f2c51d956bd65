import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import sampled_random_walk_avar

import gyrojax as gj


def _avar_from_psd(params, tau, f_max=np.inf, n_periods=400):
    """sigma^2(tau) = 4 int_0^inf S(f) sin^4(pi f tau)/(pi f tau)^2 df in u = pi f tau, by
    64-point Gauss-Legendre on each interval between zeros of sin (the integrand is smooth
    there), with psd_model evaluated once on all nodes."""
    u_max = min(np.pi * f_max * tau, n_periods * np.pi)
    edges = np.arange(0, int(u_max / np.pi) + 1) * np.pi
    if edges[-1] < u_max:
        edges = np.append(edges, u_max)
    x, w = np.polynomial.legendre.leggauss(64)
    half = 0.5 * np.diff(edges)[:, None]
    u = (edges[:-1, None] + half * (x + 1)).ravel()
    weights = (half * w).ravel()
    s = np.asarray(gj.psd_model(params, u / (np.pi * tau)))
    return float(np.sum(weights * 4.0 * s * np.sin(u) ** 4 / u**2 / (np.pi * tau)))


@pytest.mark.parametrize("tau", [0.01, 1.0, 30.0])
def test_white_noise_avar_matches_its_psd(tau):
    p = gj.NoiseParams(N=0.3)
    # The 1/u^2 tail beyond the last piece adds 4 N^2 (3/8) / (pi tau) / u_max.
    tail = 4 * 0.09 * 0.375 / (np.pi * tau) / (400 * np.pi)
    got = _avar_from_psd(p, tau) + tail
    np.testing.assert_allclose(float(gj.avar_model(p, [tau])[0]), got, rtol=1e-6)


@pytest.mark.parametrize("tau", [0.5, 10.0])
def test_random_walk_avar_matches_its_psd(tau):
    p = gj.NoiseParams(K=0.02)
    np.testing.assert_allclose(float(gj.avar_model(p, [tau])[0]), _avar_from_psd(p, tau),
                               rtol=1e-7)


@pytest.mark.parametrize("f0,tau", [(0.2, 0.1), (0.2, 3.0), (5.0, 0.02), (5.0, 1.0), (1.0, 40.0)])
def test_bias_instability_cosine_integral_form_matches_its_psd(f0, tau):
    p = gj.NoiseParams(B=0.01, f0=f0)
    np.testing.assert_allclose(float(gj.avar_model(p, [tau])[0]),
                               _avar_from_psd(p, tau, f_max=f0), rtol=1e-7)


@pytest.mark.parametrize("tc,tau", [(0.05, 0.01), (2.0, 0.5), (2.0, 4.0), (30.0, 600.0)])
def test_gauss_markov_avar_matches_its_psd(tc, tau):
    """IEEE Std 952's closed form against the spectral integral of 2 G^2 Tc / (1 + (2 pi f
    Tc)^2), whose 1/f^2 tail beyond the last piece is below 1e-8 of the sum here."""
    p = gj.NoiseParams(G=0.02, Tc=tc)
    np.testing.assert_allclose(float(gj.avar_model(p, [tau])[0]),
                               _avar_from_psd(p, tau, n_periods=4000), rtol=1e-6)


def test_gauss_markov_limits():
    """A rate random walk with K^2 = 2 G^2 / Tc for tau << Tc, white noise with N^2 = 2 G^2 Tc
    for tau >> Tc (REFERENCE sec. 8), and no cancellation at tau / Tc = 1e-9."""
    g, tc = 0.03, 50.0
    short = np.array([1e-7, 1e-5, 1e-3]) * tc
    # the next term of the series is -3 x / 4 of the first, x = tau / Tc <= 1e-3
    np.testing.assert_allclose(gj.avar_model(gj.NoiseParams(G=g, Tc=tc), short),
                               2 * g**2 / tc * short / 3, rtol=1e-3)
    long = np.array([1e4, 1e6]) * tc
    np.testing.assert_allclose(gj.avar_model(gj.NoiseParams(G=g, Tc=tc), long),
                               2 * g**2 * tc / long, rtol=2e-4)


@pytest.mark.parametrize("m", [1, 2, 7, 100])
@pytest.mark.parametrize("tc_samples", [0.3, 5.0, 1e6])
def test_discrete_gauss_markov_is_the_sampled_ar1(m, tc_samples):
    """The exact AVAR of the AR(1) samples, from their structure function D(n) = dt^2 G^2
    [n + 2 sum_k (n - k) phi^k] summed term by term: 4 D(m) - D(2m) over 2 m^2 dt^2. At m = 1
    it is G^2 (1 - phi)."""
    fs, g = 50.0, 0.4
    dt, tc = 1 / fs, tc_samples / fs
    phi = math.exp(-dt / tc)

    def d(n):
        k = np.arange(1, n)
        return dt**2 * g**2 * (n + 2 * math.fsum((n - k) * phi**k))

    exact = (4 * d(m) - d(2 * m)) / (2 * m**2 * dt**2)
    got = float(gj.avar_model(gj.NoiseParams(G=g, Tc=tc), [m * dt], fs=fs)[0])
    # the brute-force sum itself rounds at 1e-16 of D(m) ~ (Tc / dt) of the result
    np.testing.assert_allclose(got, exact, rtol=1e-12 * max(1.0, tc_samples / 1e3))
    if m == 1:
        np.testing.assert_allclose(got, g**2 * (1 - phi), rtol=1e-12 * max(1, tc_samples))


def test_bias_instability_limits():
    b = 0.05
    plateau = 2 * math.log(2) / math.pi * b**2
    tau = np.logspace(-6, 4, 41)
    inf_form = np.asarray(gj.avar_model(gj.NoiseParams(B=b), tau))
    np.testing.assert_allclose(inf_form, plateau, rtol=1e-14)
    np.testing.assert_allclose(np.sqrt(plateau) / b, 0.664, atol=5e-4)
    finite = np.asarray(gj.avar_model(gj.NoiseParams(B=b, f0=1.0), tau))
    assert finite[-1] == pytest.approx(plateau, rel=1e-3)
    # tau << 1/f0: the bracket goes as x^2/2 (x = pi f0 tau); across the series switch at
    # x = 1e-3 both branches agree with it
    x = np.pi * tau[:15]
    np.testing.assert_allclose(finite[:15], plateau * (x**2 / 2 - x**4 / 6) / math.log(2),
                               rtol=1e-8)
    assert np.all(np.diff(finite) > 0)


def test_closed_form_terms():
    tau = np.array([0.1, 1.0, 7.0])
    p = gj.NoiseParams(Q=1e-3, N=0.2, K=0.03, R=1e-4)
    want = 3 * 1e-6 / tau**2 + 0.04 / tau + 9e-4 * tau / 3 + 1e-8 * tau**2 / 2
    np.testing.assert_allclose(np.asarray(gj.avar_model(p, tau)), want, rtol=1e-14)


@pytest.mark.parametrize("m", [1, 2, 3, 7])
def test_discrete_random_walk_is_exact(m):
    fs, k = 50.0, 0.4
    want = sampled_random_walk_avar(m, k, 1 / fs)
    got = float(gj.avar_model(gj.NoiseParams(K=k), [m / fs], fs=fs)[0])
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # m = 1: the continuous form is 22% low in ADEV (REFERENCE sec. 1)
    if m == 1:
        cont = float(gj.avar_model(gj.NoiseParams(K=k), [m / fs])[0])
        assert np.sqrt(cont / got) == pytest.approx(np.sqrt(2 / 3), rel=1e-12)


@pytest.mark.parametrize("f0", [np.inf, 40.0])
@pytest.mark.parametrize("m", [1, 2, 5, 30, 400])
def test_discrete_bias_instability_matches_sampled_spectrum(f0, m):
    """Sampled flicker: (2B^2/pi) int_0^u0 sin^4(mu)/(m^2 u sin^2 u) du, u0 = pi min(f0,fs/2)/fs."""
    fs, b = 100.0, 0.02
    u0 = np.pi * min(f0, fs / 2) / fs
    # 64-point Gauss-Legendre on each of 4m pieces (sin^4(mu) has m/2 periods on [0, pi/2])
    edges = np.linspace(0, u0, 4 * m + 1)
    x, w = np.polynomial.legendre.leggauss(64)
    half = 0.5 * np.diff(edges)[:, None]
    u = (edges[:-1, None] + half * (x + 1)).ravel()
    integral = np.sum((half * w).ravel() * np.sin(m * u) ** 4 / (m * m * u * np.sin(u) ** 2))
    want = 2 * b**2 / np.pi * integral
    got = float(gj.avar_model(gj.NoiseParams(B=b, f0=f0), [m / fs], fs=fs)[0])
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_gradients_match_finite_differences():
    tau = jnp.array([0.003, 0.2, 5.0, 300.0])

    def loss(v):
        p = gj.NoiseParams(Q=v[0], N=v[1], B=v[2], K=v[3], R=v[4], f0=v[5])
        return jnp.sum(jnp.log(gj.avar_model(p, tau, fs=400.0)))

    v = jnp.array([2e-4, 0.05, 0.01, 0.003, 1e-5, 0.7])
    g = jax.grad(loss)(v)
    assert np.all(np.isfinite(g))
    for i in range(v.size):
        h = 1e-6 * v[i]
        fd = (loss(v.at[i].add(h)) - loss(v.at[i].add(-h))) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-6)


def test_vector_params_and_vmap_agree():
    p = gj.NoiseParams(N=jnp.array([0.1, 0.2, 0.3]), K=jnp.array([0.01, 0.0, 0.02]), B=0.005)
    tau = jnp.logspace(-2, 3, 9)
    batch = gj.avar_model(p, tau, fs=100.0)
    assert batch.shape == (9, 3)
    mapped = jax.vmap(lambda q: gj.avar_model(q, tau, fs=100.0), out_axes=1)(p.broadcast())
    np.testing.assert_allclose(batch, mapped, rtol=1e-14)
    for i in range(3):
        np.testing.assert_allclose(batch[:, i], gj.avar_model(p.select(i), tau, fs=100.0))
    # stack is select's inverse, field by field (B broadcast to one entry per gyro)
    again = gj.NoiseParams.stack([p.select(i) for i in range(3)])
    for f in ("Q", "N", "B", "K", "R", "f0"):
        np.testing.assert_array_equal(getattr(again, f), getattr(p.broadcast(), f))


def test_psd_model_terms():
    f = np.array([0.01, 1.0, 30.0])
    p = gj.NoiseParams(Q=1e-3, N=0.2, B=0.01, K=0.03, R=1e-4, f0=2.0)
    fs = 100.0
    want = ((2 * np.pi * f) ** 2 * 1e-6 / fs + 0.04 + np.where(f <= 2.0, 1e-4 / (2 * np.pi * f), 0)
            + (0.03 / (2 * np.pi)) ** 2 / f**2 + 1e-8 / (2 * np.pi * f) ** 3)
    np.testing.assert_allclose(np.asarray(gj.psd_model(p, f, fs=fs)), want, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(gj.psd_model(p, -f, fs=fs)), want, rtol=1e-14)


def test_gauss_markov_psd_and_params():
    p = gj.NoiseParams(G=0.1, Tc=2.0)
    f = np.array([1e-4, 1 / (2 * np.pi * 2.0), 10.0])
    np.testing.assert_allclose(gj.psd_model(p, f), 2 * 0.01 * 2.0 / (1 + (2 * np.pi * f * 2.0)
                                                                    ** 2), rtol=1e-14)
    with pytest.raises(ValueError, match="Tc` must be finite where"):
        gj.avar_model(gj.NoiseParams(G=0.1), [1.0])
    with pytest.raises(ValueError, match="Tc` must be positive"):
        gj.avar_model(gj.NoiseParams(G=0.1, Tc=-1.0), [1.0])
    # G = 0 with any Tc is no term at all
    np.testing.assert_array_equal(gj.avar_model(gj.NoiseParams(N=0.1, Tc=3.0), [1.0, 2.0]),
                                  gj.avar_model(gj.NoiseParams(N=0.1), [1.0, 2.0]))


def test_psd_quantization_needs_fs():
    with pytest.raises(Exception, match="needs `fs`"):
        gj.psd_model(gj.NoiseParams(Q=1e-3), np.array([1.0]))


def test_avar_terms_sum_to_model():
    p = gj.NoiseParams(Q=1e-3, N=0.2, B=0.01, K=0.03, R=1e-4, f0=2.0)
    tau = np.logspace(-2, 3, 7)
    terms = gj.avar_terms(p, tau, fs=100.0)
    np.testing.assert_allclose(sum(terms.values()), gj.avar_model(p, tau, fs=100.0), rtol=1e-13)


@pytest.mark.parametrize("call,exc,match", [
    (lambda: gj.avar_model(gj.NoiseParams(N=np.nan), [1.0]), ValueError,
     "`params.N` must be finite and non-negative"),
    (lambda: gj.avar_model(gj.NoiseParams(N=-0.01), [1.0]), ValueError, "`params.N`"),
    (lambda: gj.avar_model(gj.NoiseParams(B=1.0, f0=-1.0), [1.0]), ValueError,
     r"`params.f0` must be positive \(inf for the plateau\)"),
    (lambda: gj.avar_model(gj.NoiseParams(N=1.0), [0.0, 1.0]), ValueError,
     "`tau` must be positive and finite"),
    (lambda: gj.avar_model(gj.NoiseParams(N=1.0), [1.0], fs=0.0), ValueError, "`fs`"),
    (lambda: gj.psd_model(gj.NoiseParams(N=1.0), [0.0]), ValueError, "non-zero"),
    (lambda: gj.avar_model(gj.NoiseParams(N=[1.0, 2.0], K=[1.0, 2.0, 3.0]), [1.0]), ValueError,
     r"do not broadcast: N \(2,\), K \(3,\)"),
    (lambda: gj.NoiseParams(N="abc"), TypeError, "numbers or arrays of numbers"),
    (lambda: gj.estimator_covariance(gj.NoiseParams(N=np.inf), [1, 10], 4000, 100.0),
     ValueError, "`params.N`"),
])
def test_what_no_noise_model_is_is_refused(call, exc, match):
    """NaN, infinite or negative coefficients, a non-positive cutoff or tau, and fields of
    shapes that do not broadcast: an error naming the field, not NaN or a negative AVAR."""
    with pytest.raises(exc, match=match):
        call()


def test_traced_params_are_not_checked():
    """Under jit the values are unknown: the checks let tracers through."""
    f = jax.jit(lambda n: gj.avar_model(gj.NoiseParams(N=n), jnp.array([1.0, 4.0])))
    np.testing.assert_allclose(f(2.0), [4.0, 1.0])


def test_noise_params_print_their_values():
    """A notebook's `print(params)` shows numbers (equinox's repr shows only f64[]), and under
    a trace, where there are none, the shapes."""
    p = gj.NoiseParams(N=np.array([0.01, 0.0234567]), K=2e-5)
    assert repr(p) == "NoiseParams(Q=0, N=[0.01, 0.02346], B=0, K=2e-05, R=0, f0=inf)"
    seen = []
    jax.jit(lambda q: seen.append(repr(q)) or q.N)(p)
    assert [" ".join(r.split()) for r in seen] == [
        "NoiseParams( Q=f64[], N=f64[2], B=f64[], K=f64[], R=f64[], f0=f64[], G=f64[], Tc=f64[] )"]
    # the Gauss-Markov pair is shown where there is one
    assert repr(gj.NoiseParams(N=0.1, G=0.02, Tc=30.0)) == (
        "NoiseParams(Q=0, N=0.1, B=0, K=0, R=0, G=0.02, f0=inf, Tc=30)")
