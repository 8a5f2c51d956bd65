"""The spectral covariance of overlapping AVAR estimates against closed forms and Monte Carlo."""

import jax
import numpy as np
import pytest

import gyrojax as gj
from gyrojax._confidence import edf_overlapping

FS = 1.0
N_SAMPLES = 1 << 15
MS = np.unique(np.rint(np.logspace(0, np.log10(N_SAMPLES // 8), 24))).astype(int)


@pytest.mark.parametrize("params", [gj.NoiseParams(N=0.3), gj.NoiseParams(K=0.01),
                                    gj.NoiseParams(B=0.02, f0=0.05), gj.NoiseParams(Q=0.1),
                                    gj.NoiseParams(N=0.1, B=0.01, K=1e-4)])
def test_expected_avar_equals_the_exact_discrete_model(params):
    """The log-grid integrals are good to 0.2% (the flicker cutoff falls between grid points)."""
    avar, _, _ = gj.estimator_covariance(params, MS, N_SAMPLES, FS)
    np.testing.assert_allclose(avar, gj.avar_model(params, MS / FS, fs=FS), rtol=2e-3)


@pytest.mark.parametrize("params,alpha", [(gj.NoiseParams(N=1.0), 0), (gj.NoiseParams(K=1.0), -2)])
def test_edf_agrees_with_sp1065_for_pure_noise(params, alpha):
    """SP 1065's formulas are fits to the same quantity: within 10% for m << T."""
    _, edf, _ = gj.estimator_covariance(params, MS, N_SAMPLES, FS)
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
