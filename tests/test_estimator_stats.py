"""The covariance of overlapping AVAR estimates against exact linear algebra, closed forms and
Monte Carlo."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gyrojax as gj
from gyrojax._confidence import edf_overlapping
from gyrojax._estimator_stats import _flicker_tail_parts

FS = 1.0
N_SAMPLES = 1 << 15
MS = np.unique(np.rint(np.logspace(0, np.log10(N_SAMPLES // 8), 24))).astype(int)


def _exact_moments(params, ms, n_samples, fs, kappa4=-1.2):
    """E S_m, Cov(S_i, S_j) of S_m = sum_k d_k^2 by dense linear algebra on the simulated
    processes: rate = L xi for independent standard xi, phase x = dt cumsum(rate), d = D_m x;
    Cov(xi^T A xi, xi^T B xi) = 2 tr(A B) + sum_n kappa4_n A_nn B_nn, with the fourth
    cumulant `kappa4` for the quantization's angle errors (uniform: -6/5) and 0 for the
    Gaussian terms."""
    dt = 1.0 / fs
    t = n_samples
    white = np.eye(t) * params.N * np.sqrt(fs)
    walk = np.tril(np.ones((t, t))) * params.K * np.sqrt(dt)
    angle = params.Q * (np.eye(t, t + 1, 1) - np.eye(t, t + 1)) / dt  # differentiated angle
    # the stationary AR(1) Gauss-Markov rate: covariance G^2 phi^|i - j|, factored by eigh
    lag = np.abs(np.subtract.outer(np.arange(t), np.arange(t)))
    gm_cov = float(params.G) ** 2 * np.exp(-lag * dt / float(params.Tc)) if float(
        params.G) > 0 else np.zeros((t, t))
    ev, vec = np.linalg.eigh(gm_cov)
    markov = vec * np.sqrt(np.clip(ev, 0.0, None))
    rate_map = np.hstack([white, walk, angle, markov])
    kurt = np.r_[np.zeros(2 * t), np.full(t + 1, kappa4), np.zeros(t)]  # per column
    x_map = np.vstack([np.zeros(rate_map.shape[1]), np.cumsum(rate_map, axis=0) * dt])
    d_maps = []
    for m in ms:
        n = t + 1 - 2 * m
        d = np.zeros((n, t + 1))
        k = np.arange(n)
        d[k, k], d[k, k + m], d[k, k + 2 * m] = 1.0, -2.0, 1.0
        d_maps.append(d @ x_map)
    mu = params.R * np.asarray(ms, dtype=float) ** 2 * dt**2
    mean = np.array([np.trace(a @ a.T) + a.shape[0] * u**2 for a, u in zip(d_maps, mu)])
    cov = np.empty((len(ms), len(ms)))
    for i, a in enumerate(d_maps):
        for j, b in enumerate(d_maps):
            c = a @ b.T
            cov[i, j] = (2.0 * np.sum(c * c) + 4.0 * mu[i] * mu[j] * c.sum()
                         + np.sum(kurt * np.sum(a * a, 0) * np.sum(b * b, 0)))
    return mean, cov


@pytest.mark.parametrize("quantization, kappa4", [("uniform", -1.2), ("gaussian", 0.0)])
def test_moments_equal_exact_linear_algebra_at_every_length(quantization, kappa4):
    """Quantization, ARW, RRW and ramp are exact for sampled data, at every cluster size up
    to T/2 (where one cluster pair is left): equal to dense linear algebra to 1e-10, with
    the quantization's angle errors uniform (fourth cumulant -6/5 Q^4) or Gaussian. Q is
    large here so that the fourth-cumulant term moves the covariances well beyond the
    tolerance (by up to a third)."""
    params = gj.NoiseParams(Q=0.3, N=0.3, K=0.02, R=0.004)
    n_samples, fs = 60, 2.0
    ms = np.array([1, 2, 3, 5, 8, 13, 20, 27, 30])
    mean, cov = _exact_moments(params, ms, n_samples, fs, kappa4)
    n_terms = n_samples + 1 - 2 * ms
    avar, edf, cov_ln = gj.estimator_covariance(params, ms, n_samples, fs,
                                                quantization=quantization)
    np.testing.assert_allclose(avar, mean / (n_terms * 2 * ms**2 / fs**2), rtol=1e-10)
    np.testing.assert_allclose(edf, 2 * mean**2 / np.diagonal(cov), rtol=1e-10)
    np.testing.assert_allclose(cov_ln, cov / np.outer(mean, mean), rtol=1e-10, atol=1e-14)
    _, cov_other = _exact_moments(params, ms, n_samples, fs, -1.2 - kappa4)
    assert np.max(np.abs(cov_other / cov - 1)) > 0.05  # the term is not lost in the tolerance


@pytest.mark.parametrize("tc", [0.3, 2.5, 40.0, 1e4])
def test_gauss_markov_moments_equal_exact_linear_algebra(tc):
    """The sampled AR(1) rate, from a correlation time below one sample to far beyond the
    log: its core lags and its geometric tails beyond the core (to the log's end) equal
    dense linear algebra to 1e-9, with white noise and a random walk beside it."""
    params = gj.NoiseParams(N=0.2, K=0.01, G=0.5, Tc=tc)
    n_samples, fs = 60, 2.0
    ms = np.array([1, 2, 3, 5, 8, 13, 20, 27, 30])
    mean, cov = _exact_moments(params, ms, n_samples, fs, 0.0)
    n_terms = n_samples + 1 - 2 * ms
    avar, edf, cov_ln = gj.estimator_covariance(params, ms, n_samples, fs)
    np.testing.assert_allclose(avar, mean / (n_terms * 2 * ms**2 / fs**2), rtol=1e-9)
    np.testing.assert_allclose(avar, gj.avar_model(params, ms / fs, fs=fs), rtol=1e-9)
    np.testing.assert_allclose(edf, 2 * mean**2 / np.diagonal(cov), rtol=1e-9)
    np.testing.assert_allclose(cov_ln, cov / np.outer(mean, mean), rtol=1e-9, atol=1e-14)


def test_gauss_markov_at_half_the_log_stays_finite():
    """Cluster sizes up to T/2 with Tc of a few samples: the core reaches the log's end, the
    tail is empty (its exponential, e^(2u m) ~ e^3000 unclamped, must not reach the sums)."""
    n = 1 << 14
    ms = np.array([1, 10, 100, 1000, n // 4, n // 2])
    avar, edf, cov_ln = gj.estimator_covariance(gj.NoiseParams(N=0.01, G=0.003, Tc=0.05), ms,
                                                n, 100.0)
    assert np.all(np.isfinite(np.asarray(cov_ln))) and np.all(np.asarray(edf) > 0)


def test_gauss_markov_of_hours_is_a_random_walk_without_cancellation():
    """Tc of 1e8 samples: the term is a rate random walk with K^2 = 2 G^2 / Tc up to
    tau / Tc (here < 1e-4), with nothing lost to cancellation of its 1 / u^2 parts."""
    fs, tc, g = 1000.0, 1e5, 0.02
    ms = MS[MS < 4000]
    gm = gj.estimator_covariance(gj.NoiseParams(N=1e-3, G=g, Tc=tc), ms, N_SAMPLES, fs)
    rw = gj.estimator_covariance(gj.NoiseParams(N=1e-3, K=np.sqrt(2 * g**2 / tc)), ms,
                                 N_SAMPLES, fs)
    for a, b in zip(gm, rw):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-12)


@pytest.mark.parametrize("params", [gj.NoiseParams(N=0.3), gj.NoiseParams(K=0.01),
                                    gj.NoiseParams(Q=0.1), gj.NoiseParams(N=0.1, K=1e-4),
                                    gj.NoiseParams(N=0.1, G=0.05, Tc=300.0)])
def test_expected_avar_equals_the_exact_discrete_model(params):
    """Two independent forms of the same expectation (the 9-term lag sum of the generalised
    covariance, the closed-form AVAR); the Gauss-Markov one's sum of 9 terms, each up to
    m^3 times the result, rounds to 2e-12."""
    avar, _, _ = gj.estimator_covariance(params, MS, N_SAMPLES, FS)
    rtol = 1e-11 if float(params.G) > 0 else 1e-12
    np.testing.assert_allclose(avar, gj.avar_model(params, MS / FS, fs=FS), rtol=rtol)


@pytest.mark.parametrize("f0", [0.05, 0.3])
def test_flicker_is_the_continuous_band_limited_form(f0):
    """Flicker uses the continuous-time generalised covariance: its expected AVAR equals the
    cosine-integral formula to 1e-9. Sampling adds 13% at m = 1 for f0 = 0.3 fs (0.4% for
    f0 = 0.05 fs), falling below 0.5% from m = 13 on; that is what the weights give up."""
    params = gj.NoiseParams(B=0.02, f0=f0)
    avar, _, _ = gj.estimator_covariance(params, MS, N_SAMPLES, FS)
    np.testing.assert_allclose(avar, gj.avar_model(params, MS / FS), rtol=1e-9)
    sampled = np.asarray(gj.avar_model(params, MS / FS, fs=FS))
    np.testing.assert_allclose(avar[MS >= 13], sampled[MS >= 13], rtol=5e-3)


def test_flicker_kernel_equals_the_sine_cosine_integral_form():
    """The generalised covariance's F(x) = int_0^x (sin^2 u - u^2) / u^3 du, written on sin x
    and cos x, against the closed form through scipy's `sici` over x in [1e-2, 1e10] (each
    branch of the rational approximations and their joins at 2x = 4 and 8) to 1e-14
    absolute (|F| runs from 2e-5 to 23 there; the two differ by at most 1.8e-15, rounding in
    the closed form's cancelling terms), and, independently of Cephes' approximations,
    against quadrature of the integral at a few points."""
    from scipy.integrate import quad
    from scipy.special import sici

    import gyrojax._estimator_stats as es

    x = np.concatenate([np.logspace(-2, 10, 20001), [2.0 - 1e-9, 2.0, 2.0 + 1e-9, 4.0 - 1e-9,
                                                     4.0, 4.0 + 1e-9]])
    cin = np.euler_gamma + np.log(2 * x) - sici(2 * x)[1]
    ref = 1.5 - np.sin(x) ** 2 / (2 * x**2) - np.sin(2 * x) / (2 * x) - cin
    np.testing.assert_allclose(np.asarray(es._flicker_f(x)), ref, rtol=0, atol=1e-14)
    for xi in (0.5, 3.0, 7.0):
        val, _ = quad(lambda u: (np.sin(u) ** 2 - u**2) / u**3, 0.0, xi, epsabs=1e-14,
                      epsrel=1e-13)
        np.testing.assert_allclose(float(es._flicker_f(np.array(xi))), val, rtol=1e-11)


def test_subsampled_lag_sums_match_the_all_integer_sum(monkeypatch):
    """Beyond 513 lags the sums are trapezoid rules; against every integer lag they agree to
    1e-4 on the EDF and correlations, quantization's spikes included."""
    import gyrojax._estimator_stats as es

    params = gj.NoiseParams(Q=2e-3, N=1e-2, B=1e-3, K=1e-4, R=1e-6)
    ms = np.array([1, 10, 100, 300, 1000, 3000])
    _, edf, cov = gj.estimator_covariance(params, ms, 1 << 14, 100.0)
    monkeypatch.setattr(es, "_N_LAGS", 1 << 15)
    _, edf_ref, cov_ref = es.estimator_covariance(params, ms, 1 << 14, 100.0)
    np.testing.assert_allclose(edf, edf_ref, rtol=1e-4)
    sd = np.sqrt(np.diagonal(cov_ref))
    np.testing.assert_allclose(np.asarray(cov) / np.outer(sd, sd), np.asarray(cov_ref) /
                               np.outer(sd, sd), atol=1e-4)


@pytest.mark.parametrize("params,alpha", [(gj.NoiseParams(N=1.0), 0), (gj.NoiseParams(K=1.0), -2)])
def test_edf_agrees_with_sp1065_for_pure_noise(params, alpha):
    """SP 1065's formulas are fits to the same quantity for Gaussian noise: within 10% for
    m << T."""
    _, edf, _ = gj.estimator_covariance(params, MS, N_SAMPLES, FS, quantization="gaussian")
    ref = edf_overlapping(np.full(MS.shape, alpha), N_SAMPLES + 1, MS)
    small = MS < N_SAMPLES // 64
    np.testing.assert_allclose(np.asarray(edf)[small], ref[small], rtol=0.1)


@pytest.mark.slow
@pytest.mark.parametrize("params", [gj.NoiseParams(N=1.0), gj.NoiseParams(K=1.0)])
def test_correlations_match_monte_carlo(params):
    """Correlations of ln AVAR between taus, from 300 simulated logs: the sampling error of a
    correlation is (1 - rho^2) / sqrt(300) <= 0.058; the check allows 4 of them."""
    runs = 300
    keys = jax.random.split(jax.random.key(9), runs)
    logs = np.asarray(jax.vmap(lambda k: gj.simulate(k, params, FS, N_SAMPLES))(keys))
    ln = np.log(np.stack([np.asarray(gj.allan_variance(x, FS, MS / FS).avar) for x in logs]))
    mc = np.corrcoef(ln.T)
    _, _, cov = gj.estimator_covariance(params, MS, N_SAMPLES, FS)
    sd = np.sqrt(np.diagonal(cov))
    model = np.asarray(cov) / np.outer(sd, sd)
    i = 8
    for j in range(i + 1, 18):
        tol = 4 * (1 - model[i, j] ** 2) / np.sqrt(runs) + 0.01
        assert abs(mc[i, j] - model[i, j]) < tol, (MS[i], MS[j], mc[i, j], model[i, j])
    # and the variance of ln AVAR: within 4 standard errors of a variance, sqrt(2/runs)
    np.testing.assert_allclose(ln.var(axis=0, ddof=1)[:16], np.diagonal(cov)[:16],
                               rtol=4 * np.sqrt(2 / runs))


def _spectral_flicker_c(s, m_i, m_j, w):
    """c(s) / (B^2 tau0^2 / pi) = int_0^w 16 sin^2(v m_i / 2) sin^2(v m_j / 2) cos(v s) / v^3
    dv by Gauss-Legendre, 20 nodes per period of the fastest cosine."""
    x, wt = np.polynomial.legendre.leggauss(20)
    panels = int(max(50, w * (np.max(s) + m_i + m_j) / (2 * np.pi) + 1))
    a = np.linspace(0.0, w, panels + 1)
    half = 0.5 * np.diff(a)
    v = (half[:, None] * (x[None] + 1) + a[:-1, None]).ravel()
    weight = (half[:, None] * wt[None]).ravel()
    kernel = weight * 16 * np.sin(v * m_i / 2) ** 2 * np.sin(v * m_j / 2) ** 2 / v**3
    return np.cos(np.outer(s, v)) @ kernel


@pytest.mark.parametrize("f0,ms", [(5.0, [1, 3, 10, 60]), (0.5, [1, 10, 50, 200]),
                                   (50.0, [1, 2, 7, 100])])
def test_flicker_lag_sums_match_the_spectral_integral_at_every_lag(f0, ms):
    """Band-limited flicker plus a ramp, n = 1024 at 100 Hz: E S, and Cov S from the sums
    over every integer lag of N(l) c(l)^2 and N(l) c(l), c from its spectral integral by
    quadrature (independent of the generalised covariance and of the tail's series and cell
    sums). fs / f0 from 2 to 200 puts pairs on both sides of the tail's switch at
    w (m_i + m_j) = 4. EDF and correlations agree to 1e-4 (measured: 1e-5)."""
    ms = np.array(ms)
    n, fs = 1024, 100.0
    params = gj.NoiseParams(B=1e-3, f0=f0, R=3e-4)
    tau0 = 1.0 / fs
    w = 2 * np.pi * min(f0, fs / 2) * tau0
    amp = 1e-3**2 * tau0**2 / np.pi
    n_terms = n + 1 - 2 * ms
    mu = 3e-4 * ms.astype(float) ** 2 * tau0**2
    mean, cov = np.empty(len(ms)), np.empty((len(ms), len(ms)))
    for i, m_i in enumerate(ms):
        for j, m_j in enumerate(ms):
            lags = np.arange(-(n_terms[i] - 1), n_terms[j])
            c = amp * _spectral_flicker_c(np.abs(lags + m_j - m_i), m_i, m_j, w)
            count = np.maximum(0, np.minimum(n_terms[i], n_terms[j] - lags) - np.maximum(0, -lags))
            cov[i, j] = 2 * np.sum(count * c * c) + 4 * mu[i] * mu[j] * np.sum(count * c)
            if i == j:
                mean[i] = n_terms[i] * (c[lags == 0][0] + mu[i] ** 2)
    _, edf, cov_ln = gj.estimator_covariance(params, ms, n, fs)
    np.testing.assert_allclose(edf, 2 * mean**2 / np.diagonal(cov), rtol=1e-4)
    ref = cov / np.outer(mean, mean)
    sd = np.sqrt(np.diagonal(ref))
    np.testing.assert_allclose(np.asarray(cov_ln) / np.outer(sd, sd), ref / np.outer(sd, sd),
                               rtol=0, atol=1e-4)


def _ar1_c(lags, m_i, m_j, g, tc, tau0):
    """c(l) of the sampled AR(1) rate (variance g^2, correlation e^(-tau0 / tc) per sample)
    by brute force: d = tau0 (sum of the rate over [k + m, k + 2m) - over [k, k + m)), so
    c(l) = tau0^2 sum over coefficient pairs of a_p b_q g^2 rho(l + q - p)."""
    rho = np.exp(-tau0 / tc)
    a = np.concatenate([-np.ones(m_i), np.ones(m_i)])
    b = np.concatenate([-np.ones(m_j), np.ones(m_j)])
    pairs = np.convolve(a, b[::-1])  # sum of a_p b_q over p - q = t
    t = np.arange(len(pairs)) - (m_j * 2 - 1)
    return tau0**2 * g**2 * (rho ** np.abs(np.asarray(lags)[:, None] - t[None])) @ pairs


# the largest share of the tail's cross term in a covariance: 2.8e-2, 2.4e-3, 9e-9 (Tc fs = 1:
# there the case checks the Taylor branch's precision, not the cross term)
@pytest.mark.parametrize("f0,tc,ms,crossed", [(5.0, 0.2, [1, 3, 10, 60], True),
                                              (50.0, 10.0, [1, 7, 40, 200], True),
                                              (0.05, 0.01, [1, 7, 40, 200], False)])
def test_flicker_with_a_gauss_markov_term_matches_brute_force_at_every_lag(f0, tc, ms, crossed):
    """Band-limited flicker and a Gauss-Markov rate together: beyond the core c is the sum of
    flicker's tail and the exponential one, so c^2 holds their cross term (left out, EDFs
    were 1.6-2.6% off in the first case). E S and Cov S from every integer lag, flicker's c by
    quadrature of its spectral integral and the AR(1)'s by its coefficients. fs / f0 from 2
    to 2000 (both sides of the tail's Taylor switch), Tc fs from 1 to 1000, n = 1024. EDF and
    correlations to 1e-4, as the flicker test (measured: 3e-5)."""
    ms, n = np.array(ms), 1024
    fs, b, g = 100.0, 1e-3, 2e-3
    tau0 = 1.0 / fs
    w = 2 * np.pi * min(f0, fs / 2) * tau0
    n_terms = n + 1 - 2 * ms
    mean, cov, cross = np.empty(len(ms)), np.empty((len(ms), len(ms))), 0.0
    for i, m_i in enumerate(ms):
        for j, m_j in enumerate(ms):
            lags = np.arange(-(n_terms[i] - 1), n_terms[j])
            c_f = b**2 * tau0**2 / np.pi * _spectral_flicker_c(np.abs(lags + m_j - m_i), m_i,
                                                               m_j, w)
            c_g = _ar1_c(lags, m_i, m_j, g, tc, tau0)
            count = np.maximum(0, np.minimum(n_terms[i], n_terms[j] - lags) - np.maximum(0, -lags))
            cov[i, j] = 2 * np.sum(count * (c_f + c_g) ** 2)
            tail = np.abs(lags - (m_i - m_j)) > 2 * (m_i + m_j)  # beyond the core
            cross = max(cross, abs(4 * np.sum((count * c_f * c_g)[tail])) / cov[i, j])
            if i == j:
                mean[i] = n_terms[i] * (c_f + c_g)[lags == 0][0]
    assert cross > 1e-3 or not crossed  # the tail's cross term is 10x the tolerance
    _, edf, cov_ln = gj.estimator_covariance(gj.NoiseParams(B=b, f0=f0, G=g, Tc=tc), ms, n, fs)
    np.testing.assert_allclose(edf, 2 * mean**2 / np.diagonal(cov), rtol=1e-4)
    ref = cov / np.outer(mean, mean)
    sd = np.sqrt(np.diagonal(ref))
    np.testing.assert_allclose(np.asarray(cov_ln) / np.outer(sd, sd), ref / np.outer(sd, sd),
                               rtol=0, atol=1e-4)


@pytest.mark.parametrize("w,m_i,m_j", [(1e-6, 1, 5e6), (1e-6, 5e6, 3), (1e-4, 1, 5e4),
                                       (1e-3, 5, 5e3), (1e-3, 11, 5e3), (0.3, 1, 20)])
def test_flicker_tail_keeps_its_precision_for_a_tiny_cluster_against_a_large_one(w, m_i, m_j):
    """The tail's c(s) = P + Q sin ws + R cos ws against quadrature of its spectral integral,
    far out (10 to 200 (m_i + m_j)), where P's series is at full precision and the 9 cosine-
    integral tails decide. A cutoff of hours in a long log puts w min(m_i, m_j) near 1e-6:
    there the 9-term form cancelled to errors as large as c itself; the small cluster's
    analytic difference (below w m = 1e-2) keeps 3e-11. Required: 1e-7 of the largest |c|
    (measured: 1e-8 at most, just above the switch)."""
    s = np.unique(np.round(10 * (m_i + m_j) * np.geomspace(1, 20, 60)))
    p, q, r = _flicker_tail_parts(jnp.asarray(s), float(m_i), float(m_j), w)
    c = np.asarray(p + q * jnp.sin(w * s) + r * jnp.cos(w * s))
    ref = _spectral_flicker_c(s, m_i, m_j, w)
    assert np.max(np.abs(c - ref)) < 1e-7 * np.max(np.abs(ref))


@pytest.mark.slow
def test_band_limited_flicker_variances_and_correlations_match_monte_carlo():
    """Flicker alone with its cutoff inside the tau range (f0 = 5 Hz at 100 Hz), 300
    simulated logs. The variance of ln AVAR at every tau within 4 standard errors of a
    sample variance (from the sample's own fourth moment: ln AVAR is skewed at few degrees
    of freedom), and every correlation within 4 sampling errors of a correlation,
    (1 - rho^2) / sqrt(300), plus 0.01.

    Below tau ~ 1 / f0 the flicker rate is smooth and its second differences stay correlated
    out to about fs / f0 lags, far beyond the 2 (m_i + m_j) where the other terms' covariances end:
    without the flicker tail the model's variance was 2x too small at m = 1 here."""
    runs, n, fs = 300, 1 << 15, 100.0
    params = gj.NoiseParams(B=1e-3, f0=5.0)
    keys = jax.random.split(jax.random.key(11), runs)
    logs = np.asarray(jax.vmap(lambda k: gj.simulate(k, params, fs, n))(keys))
    ln = np.log(np.stack([np.asarray(gj.allan_variance(x, fs, MS / fs).avar) for x in logs]))
    _, _, cov = gj.estimator_covariance(params, MS, n, fs)
    model_var = np.diagonal(np.asarray(cov))
    dev = ln - ln.mean(axis=0)
    var = (dev**2).sum(axis=0) / (runs - 1)
    se = np.sqrt(np.maximum((dev**4).mean(axis=0) - var**2, 0.0) / runs)
    assert np.all(np.abs(var - model_var) < 4 * se), np.round(var / model_var, 3)
    sd = np.sqrt(model_var)
    model = np.asarray(cov) / np.outer(sd, sd)
    tol = 4 * (1 - model**2) / np.sqrt(runs) + 0.01
    assert np.all(np.abs(np.corrcoef(ln.T) - model) < tol)


@pytest.mark.slow
def test_variance_at_the_longest_taus_matches_monte_carlo():
    """Var(sigma^2 / E sigma^2) = 2 / edf exactly, out to a single cluster pair. Over 400 logs,
    the check allows 4 standard errors of the sample variance (from the sample's own fourth
    moment); the m << T approximation puts 20% to 50% too much variance at m = T/4 and T/3."""
    runs, n, fs = 400, 1 << 12, 1.0
    params = gj.NoiseParams(N=0.1, K=0.01, R=2e-5)
    ms = np.array([16, 64, 256, 512, 1024, 1536, 2048])
    keys = jax.random.split(jax.random.key(5), runs)
    logs = np.asarray(jax.vmap(lambda k: gj.simulate(k, params, fs, n))(keys))
    est = np.stack([np.asarray(gj.allan_variance(x, fs, ms / fs).avar) for x in logs])
    avar, edf, _ = gj.estimator_covariance(params, ms, n, fs)
    ratio = est / np.asarray(avar)
    edf = np.asarray(edf)
    assert np.all(np.abs(ratio.mean(axis=0) - 1.0) < 4 * np.sqrt(2 / edf / runs))
    dev2 = (ratio - ratio.mean(axis=0)) ** 2
    se = dev2.std(axis=0, ddof=1) / np.sqrt(runs)
    assert np.all(np.abs(dev2.mean(axis=0) - 2 / edf) < 4 * se), (dev2.mean(axis=0), 2 / edf, se)


def test_uniform_quantization_variances_and_correlations_match_monte_carlo():
    """Quantization as `simulate` draws it (uniform angle errors) against 400 simulated logs:
    the variance of ln AVAR at the shortest cluster sizes within 4 standard errors of a
    variance (sqrt(2 / runs)), the correlation of m = 1 and m = 2 within 4 of a correlation
    ((1 - rho^2) / sqrt(runs)). The Gaussian form fails both (its variances 1.44x, its
    correlation 0.40 against 0.14; measured 0.18), which the check confirms, so it can tell
    them apart."""
    runs, n = 400, 1 << 13
    params = gj.NoiseParams(Q=1.0, N=0.1)
    ms = np.array([1, 2, 3, 4, 6])
    keys = jax.random.split(jax.random.key(11), runs)
    logs = np.asarray(jax.vmap(lambda k: gj.simulate(k, params, FS, n))(keys))
    ln = np.log(np.stack([np.asarray(gj.allan_variance(x, FS, ms / FS).avar) for x in logs]))
    var_mc, corr_mc = ln.var(axis=0, ddof=1), np.corrcoef(ln.T)[0, 1]

    def misses(quantization):
        _, _, cov = (np.asarray(a) for a in gj.estimator_covariance(
            params, ms, n, FS, quantization=quantization))
        rho = cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1])
        var_ok = np.abs(var_mc / np.diagonal(cov) - 1) < 4 * np.sqrt(2 / runs)
        corr_ok = abs(corr_mc - rho) < 4 * (1 - rho**2) / np.sqrt(runs)
        return (~var_ok).sum() + (not corr_ok)

    assert misses("uniform") == 0
    assert misses("gaussian") >= 3
