"""The simulator against the analytic model.

Each check averages the overlapping AVAR of R independent logs (vmap over keys) and compares
it with `avar_model(..., fs)` at every octave tau; the tolerance is 4 standard errors of that
mean, computed from the spread of the R estimates themselves (the estimates at one tau are
independent across seeds, so the mean is close to normal). Taus stop at T/16, where every
estimate still has dozens of degrees of freedom.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gyrojax as gj

FS = 100.0
T = 1 << 15
RUNS = 48


def _mean_avar_and_se(params, **kw):
    keys = jax.random.split(jax.random.key(7), RUNS)
    logs = np.asarray(jax.vmap(lambda k: gj.simulate(k, params, FS, T, **kw))(keys))
    ms = 2 ** np.arange(0, int(np.log2(T // 16)) + 1)
    est = np.stack([np.asarray(gj.allan_variance(x, FS, ms / FS).avar) for x in logs])
    return ms / FS, est.mean(axis=0), est.std(axis=0, ddof=1) / np.sqrt(RUNS)


CASES = {
    "quantization": gj.NoiseParams(Q=2e-3),
    "white": gj.NoiseParams(N=0.05),
    "flicker_plateau": gj.NoiseParams(B=0.01),
    "flicker_cutoff": gj.NoiseParams(B=0.01, f0=1.5),
    "random_walk": gj.NoiseParams(K=0.004),
    "combined": gj.NoiseParams(Q=3e-4, N=0.02, B=0.004, K=0.002, R=2e-5, f0=8.0),
    "gauss_markov_short": gj.NoiseParams(N=0.01, G=0.02, Tc=0.05),
    "gauss_markov_long": gj.NoiseParams(N=0.01, G=0.005, Tc=30.0),
}


def test_gauss_markov_samples_are_stationary_ar1():
    """From the first sample on: variance G^2 at every time and lag-k correlation phi^k over
    many logs (standard errors ~ 1/sqrt(2000): tolerance 4 of them)."""
    g, tc, n = 0.3, 0.2, 64
    keys = jax.random.split(jax.random.key(3), 2000)
    x = np.asarray(jax.vmap(lambda k: gj.simulate(k, gj.NoiseParams(G=g, Tc=tc), FS, n))(keys))
    np.testing.assert_allclose(x.var(axis=0)[[0, 1, 31, 63]], g**2, rtol=4 * np.sqrt(2 / 2000))
    phi = np.exp(-1 / (FS * tc))
    for k in (1, 5, 20):
        r = np.mean(x[:, 0] * x[:, k]) / g**2
        assert abs(r - phi**k) < 4 / np.sqrt(2000), (k, r, phi**k)


@pytest.mark.parametrize("name", sorted(CASES))
def test_simulated_avar_matches_discrete_model(name):
    params = CASES[name]
    tau, mean, se = _mean_avar_and_se(params)
    model = np.asarray(gj.avar_model(params, tau, fs=FS))
    z = (mean - model) / se
    assert np.all(np.abs(z) < 4.0), dict(zip(tau.tolist(), np.round(z, 2).tolist()))


def test_discrete_form_is_needed_at_small_m():
    """At m = 1 the random walk's continuous AVAR is 1/1.5 of the discrete one: the simulator
    must side with the discrete form by far more than its standard error."""
    params = CASES["random_walk"]
    tau, mean, se = _mean_avar_and_se(params)
    continuous = float(gj.avar_model(params, tau[:1])[0])
    assert (mean[0] - continuous) / se[0] > 20


def test_rate_ramp_is_deterministic():
    x = np.asarray(gj.simulate(jax.random.key(0), gj.NoiseParams(R=0.01), FS, 4000))
    np.testing.assert_allclose(x, 0.01 * np.arange(4000) / FS, rtol=1e-14, atol=1e-16)


def test_shapes_vmap_and_correlation():
    p = gj.NoiseParams(N=jnp.array([0.1, 0.2, 0.3]), K=0.01)
    x = gj.simulate(jax.random.key(1), p, FS, 1000)
    assert x.shape == (1000, 3) and x.dtype == jnp.float64
    keys = jax.random.split(jax.random.key(2), 5)
    batch = jax.vmap(lambda k: gj.simulate(k, p, FS, 1000))(keys)
    assert batch.shape == (5, 1000, 3)
    np.testing.assert_allclose(batch[1], gj.simulate(keys[1], p, FS, 1000))
    # vmap over parameters: each row of N simulated with the same key
    ns = jnp.array([0.1, 0.4])
    by_param = jax.vmap(lambda n: gj.simulate(keys[0], gj.NoiseParams(N=n), FS, 500))(ns)
    np.testing.assert_allclose(by_param[1], 4 * by_param[0], rtol=1e-12)


def test_correlated_white_noise_has_the_requested_correlation():
    rho = np.array([[1.0, -0.6], [-0.6, 1.0]])
    p = gj.NoiseParams(N=jnp.array([0.1, 0.3]))
    x = np.asarray(gj.simulate(jax.random.key(3), p, FS, 200_000, white_correlation=rho))
    r = np.corrcoef(x.T)[0, 1]
    # standard error of a sample correlation: (1 - rho^2) / sqrt(n) = 1.4e-3
    assert abs(r + 0.6) < 4 * (1 - 0.36) / np.sqrt(200_000)
    acov = gj.allan_covariance(x, FS, "octave")
    np.testing.assert_allclose(np.asarray(acov.correlation)[:6, 0, 1], -0.6, atol=0.05)


def test_correlated_random_walk_has_rrw_allan_covariance():
    rho = np.array([[1.0, 0.8], [0.8, 1.0]])
    k = jnp.array([0.01, 0.02])
    keys = jax.random.split(jax.random.key(4), 16)
    logs = jax.vmap(lambda kk: gj.simulate(kk, gj.NoiseParams(K=k), FS, T,
                                           rrw_correlation=rho))(keys)
    tau = np.array([1.0, 4.0])
    ac = np.mean([np.asarray(gj.allan_covariance(np.asarray(x), FS, tau).acov) for x in logs],
                 axis=0)
    # AC_ij(tau) = Q_ij tau / 3 (+ the discrete term), Q_ij = rho K_i K_j
    want = 0.8 * 0.01 * 0.02 * (tau / 3 + 1 / (6 * FS**2 * tau))
    np.testing.assert_allclose(ac[:, 0, 1], want, rtol=0.2)


@pytest.mark.parametrize(
    "corr,match",
    [
        (np.array([[1.0, 0.5], [0.4, 1.0]]), "not symmetric"),
        (np.array([[2.0, 0.5], [0.5, 1.0]]), "ones on its diagonal"),
        (np.array([[1.0, 0.9, -0.9], [0.9, 1.0, 0.9], [-0.9, 0.9, 1.0]]), "semi-definite"),
        (np.eye(3), r"shape \(2, 2\)"),
    ],
)
def test_invalid_correlation_is_rejected(corr, match):
    with pytest.raises(ValueError, match=match):
        n_gyros = 3 if match == "semi-definite" else 2
        gj.simulate(jax.random.key(0), gj.NoiseParams(N=jnp.ones(n_gyros)), FS, 100,
                    white_correlation=corr)


def test_bad_arguments():
    with pytest.raises(ValueError, match="`fs`"):
        gj.simulate(jax.random.key(0), gj.NoiseParams(N=1.0), -1.0, 100)
    with pytest.raises(ValueError, match="`params.N` must be finite and non-negative"):
        gj.simulate(jax.random.key(0), gj.NoiseParams(N=-1.0), 100.0, 100)
    with pytest.raises(TypeError, match="`n_samples`"):
        gj.simulate(jax.random.key(0), gj.NoiseParams(N=1.0), 100.0, 10.5)
