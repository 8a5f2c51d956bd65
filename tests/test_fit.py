"""The Allan-variance fit against truth, the slope method, and bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
import gyrojax as gj
from fitting._allan_fit import fit as F  # the fit's stages as fit_allan sees them
from fitting._allan_fit import model as M
from fitting._allan_fit import solve as S

FS = 100.0
FIVE_TERMS = ("Q", "N", "B", "K", "R")


@pytest.fixture(scope="module")
def arw_rrw_log():
    p = gj.NoiseParams(N=jnp.array([0.02, 0.05]), K=jnp.array([2e-3, 5e-4]))
    x = np.asarray(gj.simulate(jax.random.key(3), p, FS, 1 << 20))
    return p, gj.allan_variance(x, FS)


def test_recovers_arw_and_rrw_within_intervals(arw_rrw_log):
    p, av = arw_rrw_log
    fits = fitting.fit_allan(av)
    assert len(fits) == 2
    for i, fit in enumerate(fits):
        assert fit.status == "success"
        assert set(fit.terms) == {"N", "K"}
        for name in ("N", "K"):
            truth = float(getattr(p, name)[i])
            lo, hi = float(getattr(fit.ci_low, name)), float(getattr(fit.ci_high, name))
            assert lo < truth < hi, (name, lo, truth, hi)
        for name in ("Q", "B", "R"):
            assert float(getattr(fit.params, name)) == 0.0 == float(getattr(fit.ci_high, name))
        # whitened residuals of a correct model: chi^2 within 4 sd of its dof
        assert abs(fit.chi2 - fit.dof) < 4 * np.sqrt(2 * fit.dof)


def test_resolves_a_bias_instability_cutoff():
    p = gj.NoiseParams(N=0.01, B=3e-3, f0=0.05, K=1e-5)
    x = np.asarray(gj.simulate(jax.random.key(5), p, FS, 1 << 21))
    fit = fitting.fit_allan(gj.allan_variance(x, FS))
    assert "B" in fit.terms and fit.f0_resolved
    assert float(fit.ci_low.f0) < 0.05 < float(fit.ci_high.f0)
    assert float(fit.ci_low.B) < 3e-3 < float(fit.ci_high.B)


@pytest.mark.parametrize("seed", [98009, 98034])
def test_a_cutoff_far_below_the_curves_minimum_is_found_with_the_terms_given(seed):
    """Two logs of benchmark scenario (b) (the cutoff f0 = 0.1 Hz rolls the bias instability
    off into white noise decades before the random walk rises; the first's minimum lies at
    2600 s). In the first, every start with f0 at 1 / 2600 s fell into a basin with f0 at
    3e-4 Hz, B at 0.4% of the truth and chi^2 446; in the second both starts ran f0 to fs/2
    (chi^2 422). A fit told the terms has no other candidate to recover from that, and kept
    it. The second start's cutoff in the middle of the taus below the minimum finds the first
    (chi^2 45), the extra cutoffs of a fit with few candidates the second (chi^2 30): f0 and
    B within their intervals."""
    p = gj.NoiseParams(N=1e-3, B=2e-3, f0=0.1, K=2e-4)
    log = np.asarray(gj.simulate(jax.random.key(seed), p, 100.0, 1 << 19))
    fit = fitting.fit_allan(gj.allan_variance(log, 100.0), terms=("N", "B", "K"), select=False)
    assert fit.f0_resolved and fit.chi2 < 100
    for name in ("B", "f0"):
        assert float(getattr(fit.ci_low, name)) <= float(getattr(p, name)) <= float(
            getattr(fit.ci_high, name)), name


def test_unresolved_cutoff_is_reported_as_a_bound():
    p = gj.NoiseParams(N=0.01, B=2e-3)  # f0 = inf: the plateau everywhere
    x = np.asarray(gj.simulate(jax.random.key(6), p, FS, 1 << 19))
    fit = fitting.fit_allan(gj.allan_variance(x, FS))
    assert "B" in fit.terms and not fit.f0_resolved
    assert float(fit.params.f0) == np.inf and float(fit.ci_high.f0) == np.inf
    assert 0 < float(fit.ci_low.f0) < FS / 2
    assert float(fit.ci_low.B) < 2e-3 < float(fit.ci_high.B)


def test_forced_terms_are_all_fitted(arw_rrw_log):
    _, av = arw_rrw_log
    fit = fitting.fit_allan(av.channel(0), terms=("N", "B", "K"), select=False)
    assert fit.terms == ("N", "B", "K")


def test_forced_terms_the_log_lacks_collapse_under_a_likelihood_ratio_bound(arw_rrw_log,
                                                                           monkeypatch):
    """Forced terms the log has none of (quantization and a ramp on white noise plus a random
    walk) converge near 0, each with an upper bound where its profile chi-square is z^2 above
    the fit's, to within 5% in value (such a profile is steep: its chi-square rises by 1 to
    50 per unit of ln value). Such a term
    drifts to 0 along a flat direction: its solves used to stop at the step limit and be
    discarded ("no candidate model converged"), and a collapsed term's bound was its
    estimate."""
    _, av = arw_rrw_log
    seen = []
    original = F._profile_intervals

    def spy(theta, cov, mask, y, w, d, chi2, dof, z):
        lo, hi = original(theta, cov, mask, y, w, d, chi2, dof, z)
        seen.append((theta, mask, y, w, d, chi2, max(1.0, chi2 / dof) * z * z, hi))
        return lo, hi

    monkeypatch.setattr(F, "_profile_intervals", spy)
    fit = fitting.fit_allan(av.channel(0), terms=("Q", "N", "K", "R"), select=False)
    assert fit.status == "success" and fit.terms == ("Q", "N", "K", "R")
    (theta, mask, y, w, d, chi2, crit, hi), = seen
    for name in ("Q", "R"):
        i = M.THETA.index(name)
        assert float(getattr(fit.ci_low, name)) == 0.0
        assert float(getattr(fit.params, name)) < float(getattr(fit.ci_high, name)) < np.inf
        excess = []
        for end in (hi[i] - 0.05, hi[i] + 0.05):
            t0 = theta.copy()
            t0[i] = end
            excess.append(float(S._fit_holding(jnp.asarray(t0), jnp.asarray(np.eye(F._N_THETA)[i]),
                                               jnp.asarray(mask), y, w, d)) - chi2)
        assert excess[0] < crit < excess[1], (name, excess, crit)


@pytest.mark.parametrize("discrete, f0, on", [
    (True, 0.3, "11111111"),  # every term, f0 fitted, the Gauss-Markov term with its Tc
    (True, 0.3, "11010000"),  # the plateau off: f0 and B carry no weight
    (True, 0.3, "01111000"),  # B on its plateau
    (True, 80.0, "01110100"),  # f0 above Nyquist (fs / 2 = 50 Hz): the cutoff is clamped there
    (True, 1e-6, "01110100"),  # below the flicker correction's table
    (True, 0.3, "01010011"),  # N + K + Gauss-Markov
    (False, 0.3, "11111111"),  # the continuous-time formulas
])
def test_residual_gradients_match_finite_differences(discrete, f0, on):
    """The model's hand-written Jacobian (`_log_avar_jvp`) against central differences, in
    every branch of the bias-instability bracket, and for the Gauss-Markov term's G and Tc."""
    tau = jnp.logspace(-2, 3, 30)
    d = F._design(tau, FS, discrete)
    mask = jnp.array([float(c) for c in on])
    theta = jnp.log(jnp.array([1e-4, 0.02, 3e-3, 1e-4, 1e-6, f0, 5e-3, 2.0]))
    ln_avar = M._log_avar(theta, mask, d) + 0.01 * jnp.sin(jnp.arange(30.0))
    y = jnp.stack([ln_avar, jnp.geomspace(1e5, 2.0, 30)])  # (ln AVAR, EDF) per tau
    w = jnp.eye(30)
    args = (mask, theta, M._standardise(y), w, d)
    jac = jax.jacfwd(M._penalised)(theta, args)
    np.testing.assert_allclose(jax.jacrev(M._penalised)(theta, args), jac, rtol=1e-12, atol=0)
    for k in range(F._N_THETA):
        h = 1e-6
        e = jnp.zeros(F._N_THETA).at[k].set(h)
        fd = (M._penalised(theta + e, args) - M._penalised(theta - e, args)) / (2 * h)
        # the residuals are weighted up to 1 / sd ~ 300; central differences at h = 1e-6 then
        # carry a rounding error of ~1e-8 absolute, so the bound is relative to the column
        np.testing.assert_allclose(jac[:, k], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max() + 1e-9)


def test_a_vanished_term_is_recognised():
    """A term that changes chi^2 by under _VANISHED when turned off is vanished; a supported
    one, or a held one, is not."""
    tau = jnp.logspace(-2, 3, 30)
    d = F._design(tau, FS, True)
    mask = jnp.asarray(F._term_mask(("Q", "N", "K")))
    truth = jnp.log(jnp.array([1e-4, 0.02, 1.0, 1e-4, 1.0, 1.0, 1.0, 1.0]))
    y = jnp.stack([M._log_avar(truth, mask, d), jnp.geomspace(1e5, 2.0, 30)])
    w = jnp.eye(30)
    no_hold = jnp.zeros(F._N_THETA)
    assert not bool(S._has_vanished_term(truth, no_hold, mask, y, w, d))
    faded = truth.at[0].set(jnp.log(1e-12))  # Q a 10^-8 of itself: nothing left of it
    assert bool(S._has_vanished_term(faded, no_hold, mask, y, w, d))
    assert not bool(S._has_vanished_term(faded, no_hold.at[0].set(1.0), mask, y, w, d))


def test_fit_model_equals_avar_model():
    """The fit's table-based discrete model is gyrojax.avar_model to 1e-6, the Gauss-Markov
    term included."""
    tau = np.unique(np.rint(np.logspace(0, 5, 40))) / FS
    for f0, g in ((np.inf, 0.0), (0.7, 0.0), (20.0, 0.0), (0.7, 4e-3)):
        p = gj.NoiseParams(Q=1e-4, N=0.02, B=3e-3, K=1e-4, R=1e-6, f0=f0, G=g,
                           Tc=3.0 if g else np.inf)
        mask = jnp.array([1, 1, 1, 1, 1, float(np.isfinite(f0)), float(g > 0), float(g > 0)])
        theta = jnp.log(jnp.array([1e-4, 0.02, 3e-3, 1e-4, 1e-6, f0 if np.isfinite(f0) else 1.,
                                   g or 1.0, 3.0]))
        got = np.exp(np.asarray(M._log_avar(theta, mask, F._design(tau, FS, True))))
        np.testing.assert_allclose(got, gj.avar_model(p, tau, fs=FS), rtol=1e-6)


def test_slope_method_on_an_exact_curve():
    """On noise-free model curves with well separated terms the read-off is close to truth."""
    p = gj.NoiseParams(N=0.01, K=1e-5)
    tau = np.logspace(-2, 5, 71)
    avar = np.asarray(gj.avar_model(p, tau))
    edf = np.full_like(avar, 1e6)
    av = gj.AllanVariance(tau=jnp.asarray(tau), m=jnp.asarray(np.rint(tau * FS)),
                          avar=jnp.asarray(avar), edf=jnp.asarray(edf),
                          alpha=jnp.zeros(71, dtype=int), ci_low=jnp.asarray(avar),
                          ci_high=jnp.asarray(avar), fs=FS, n_samples=10**8, confidence=0.683)
    sm = fitting.slope_method(av)
    assert float(sm.N) == pytest.approx(0.01, rel=0.02)
    assert float(sm.K) == pytest.approx(1e-5, rel=0.05)


def test_datasheet_and_kalibr_views(arw_rrw_log):
    _, av = arw_rrw_log
    fit = fitting.fit_allan(av.channel(0))
    ds = fit.to_datasheet("deg/s")
    value, low, high, unit = ds["N"]
    assert unit == "deg/sqrt(h)" and low < value < high
    assert value == pytest.approx(float(fit.params.N) * 60)
    kal = fit.to_kalibr("deg/s")
    assert kal["gyroscope_noise_density"] == pytest.approx(float(fit.params.N) * np.pi / 180)
    assert kal["gyroscope_random_walk"] == pytest.approx(float(fit.params.K) * np.pi / 180)
    js = fit.to_json("deg/s")
    assert js["N"]["unit"] == "deg/s/sqrt(Hz)" and js["K"]["unit"] == "deg/s/sqrt(s)"


def test_a_told_term_the_data_do_not_support_is_left_out_and_said_so():
    """Told N and K on white noise: K's fit drifts to 0 and its solve never settles. The fit
    selects among the told terms instead of failing, names K in its status and bounds it."""
    truth = gj.NoiseParams(N=0.02)
    x = np.asarray(gj.simulate(jax.random.key(11), truth, FS, 1 << 18))
    fit = fitting.fit_allan(gj.allan_variance(x, FS), terms=("N", "K"), select=False)
    assert fit.terms == ("N",)
    assert "the data do not support K" in fit.status
    assert 0 < float(fit.upper.K) < np.inf
    assert float(fit.ci_low.N) <= 0.02 <= float(fit.ci_high.N)


def test_bad_input():
    av = gj.allan_variance(np.random.default_rng(0).standard_normal(1000), FS)
    with pytest.raises(ValueError, match="`terms`"):
        fitting.fit_allan(av, terms=("N", "X"))
    zero = gj.AllanVariance(tau=av.tau, m=av.m, avar=av.avar.at[3].set(0.0), edf=av.edf,
                            alpha=av.alpha, ci_low=av.ci_low, ci_high=av.ci_high, fs=FS,
                            n_samples=1000, confidence=0.683)
    with pytest.raises(ValueError, match="tau index 3"):
        fitting.fit_allan(zero)
    short = gj.allan_variance(np.random.default_rng(0).standard_normal(4), FS)  # 2 taus
    with pytest.raises(fitting.FitError, match="too few"):
        fitting.fit_allan(short, terms=("N", "K"), select=False)
    assert isinstance(fitting.fit_allan(short, terms=("N", "K"), select=False, throw=False), str)
    # a time column taken for a rate; the length of the other fits here (their compiled shapes)
    ramp = gj.allan_variance(np.arange(1 << 19) / FS, FS)
    with pytest.raises(fitting.FitError, match="rises as tau\\^2 at every tau, a ramp without"):
        fitting.fit_allan(ramp)
    cases = [
        (dict(fs=10.0), ValueError, r"`fs` = 10 Hz does not match the Allan variance's taus"),
        (dict(tau_min=1e6), ValueError, "`tau_min` = 1e\\+06 s leaves no taus"),
        (dict(tau_min=float("nan")), ValueError, "`tau_min` must be a number"),
        (dict(confidence="95%"), TypeError, r"`confidence` must be a number in \(0, 1\)"),
        (dict(confidence=1.5), ValueError, r"`confidence` must be a number in \(0, 1\)"),
        (dict(terms=None), TypeError, "`terms` must be a tuple"),
    ]
    for kwargs, exc, match in cases:
        with pytest.raises(exc, match=match):
            fitting.fit_allan(av, **kwargs)
    with pytest.raises(ValueError, match="unknown rate unit 'dps'"):
        fitting.fit_allan(av).to_json("dps")  # as to_datasheet: not written as a label
    with pytest.raises(ValueError, match="one entry per channel"):
        gj.plot_allan(av, gj.NoiseParams(N=[0.01, 0.02]))
    with pytest.raises(TypeError, match="`allan` must be an AllanVariance"):
        fitting.fit_allan(np.ones(10))
    with pytest.raises(TypeError, match="`allan` must be an AllanVariance"):
        fitting.slope_method(np.ones(10))
    with pytest.raises(ValueError, match="tau index 3"):
        fitting.slope_method(zero)  # it used to return NaN or inf coefficients
    two = gj.allan_variance(np.random.default_rng(1).standard_normal((1000, 2)), FS)
    # every channel by default (it used to read channel 0 alone), each as on its own
    both = fitting.slope_method(two)
    assert both.shape == (2,)
    for c in range(2):
        one = fitting.slope_method(two, c)
        assert float(both.N[c]) == float(one.N) == float(fitting.slope_method(two.channel(c)).N)
    fits = fitting.fit_allan(two)
    gj.plot_allan(two, fits)  # a list of fits, one per channel, and one fit for one channel
    gj.plot_allan(two.channel(1), fits[1])
    with pytest.raises(TypeError, match=r"a fit \(e.g. fitting.AllanFit\) or a list of them"):
        gj.plot_allan(two, "fits")
    nan2 = dataclasses.replace(two, avar=two.avar.at[4, 1].set(np.nan))
    with pytest.raises(ValueError, match="tau index 4 .*, channel 1"):
        fitting.fit_allan(nan2)
    bad_edf = dataclasses.replace(av, edf=av.edf.at[2].set(0.0))
    with pytest.raises(ValueError, match="`allan.edf` is zero"):
        fitting.fit_allan(bad_edf)


def test_array_correlations_from_the_allan_covariance():
    """White-noise correlations come from taus with huge EDF (sampling error ~1e-3, checked to
    0.02); random-walk ones from the few long-tau clusters (a few tens of degrees of freedom:
    standard error ~0.15, checked to 3 of them)."""
    rw = np.array([[1, 0.5, -0.3], [0.5, 1, 0.2], [-0.3, 0.2, 1]])
    rk = np.array([[1, -0.4, 0.6], [-0.4, 1, -0.2], [0.6, -0.2, 1]])
    p = gj.NoiseParams(N=jnp.array([0.02, 0.03, 0.015]), K=jnp.array([2e-3, 1.5e-3, 3e-3]))
    x = np.asarray(gj.simulate(jax.random.key(0), p, FS, 1 << 20, white_correlation=rw,
                               rrw_correlation=rk))
    # the five classic terms: with a Gauss-Markov candidate, the third gyro's random walk,
    # whose last taus flatten by chance, is told as a Gauss-Markov term with Tc = 1150 s (inside
    # the log), K = 0 and no random-walk correlation (issue 32's note)
    fits = fitting.fit_allan(gj.allan_variance(x, FS), terms=FIVE_TERMS)
    cf = fitting.fit_allan_covariance(gj.allan_covariance(x, FS), fits)
    np.testing.assert_allclose(cf.white_correlation, rw, atol=0.02)
    np.testing.assert_allclose(cf.rrw_correlation, rk, atol=0.45)
    assert np.linalg.eigvalsh(np.asarray(cf.rrw_cov)).min() >= -1e-15
    np.testing.assert_allclose(np.diagonal(cf.white_cov), np.asarray(cf.N) ** 2)
    # the covariance of the same log at another rate (its taus 10x longer) is refused: it
    # used to give a white correlation of -0.131 for -0.013
    short = x[:20_000]
    with pytest.raises(ValueError, match=r"`fits\[0\]` was fitted at 100 Hz, `acov` computed "
                       "at 10 Hz"):
        fitting.fit_allan_covariance(gj.allan_covariance(short, FS / 10), fits)
    ac = gj.allan_covariance(short, FS)
    with pytest.raises(ValueError, match="`acov` is not finite at tau index 2, gyros 0 and 1"):
        fitting.fit_allan_covariance(dataclasses.replace(ac, acov=ac.acov.at[2, 0, 1].set(
            np.nan)), fits)
    with pytest.raises(TypeError, match="`fits` must be a list"):
        fitting.fit_allan_covariance(ac, fits[0])
    with pytest.raises(TypeError, match="`acov` must be an AllanCovariance"):
        fitting.fit_allan_covariance(gj.allan_variance(short, FS), fits)


def test_nearest_correlation_repairs_an_invalid_matrix():
    bad = np.array([[1.0, 0.9, -0.9], [0.9, 1.0, 0.9], [-0.9, 0.9, 1.0]])
    fixed = fitting.nearest_correlation(bad)
    assert np.linalg.eigvalsh(fixed).min() >= -1e-10
    np.testing.assert_allclose(np.diagonal(fixed), 1.0)
    good = np.array([[1.0, 0.3], [0.3, 1.0]])
    np.testing.assert_allclose(fitting.nearest_correlation(good), good)


def test_dropped_terms_get_an_upper_bound():
    """A log too short for its rate random walk drops K but bounds it from above, and the
    bound holds the truth."""
    p = gj.NoiseParams(N=0.02, K=3e-5)  # RRW crosses ARW at 3 N^2 / K^2 = 1.3e6 s
    x = np.asarray(gj.simulate(jax.random.key(8), p, FS, 1 << 17))
    fit = fitting.fit_allan(gj.allan_variance(x, FS))
    assert "K" not in fit.terms and float(fit.params.K) == 0.0
    assert 3e-5 < float(fit.upper.K) < np.inf
    assert float(fit.upper.N) == float(fit.ci_high.N)
    js = fit.to_json("deg/s")
    assert js["K"]["kept"] is False and js["K"]["upper"] == pytest.approx(float(fit.upper.K))
    assert js["f0"]["value"] is None  # standard JSON: no Infinity


def test_model_average(arw_rrw_log):
    """With one candidate the average is that fit; with selection, a strongly supported model
    dominates and the average stays within its interval, with the truth inside the averaged
    intervals; a term the selection dropped gets an averaged interval from 0."""
    p, av = arw_rrw_log
    one = fitting.fit_allan(av.channel(0), terms=("N", "K"), select=False)
    for t in ("N", "K"):
        assert float(getattr(one.averaged, t)) == pytest.approx(float(getattr(one.params, t)),
                                                                rel=1e-12)
    # the five classic terms: with a Gauss-Markov candidate, a long Tc inside the log is a
    # random walk's twin that shares its weight (issue 32's note), and K's average falls below
    # the selected fit's interval
    fit = fitting.fit_allan(av.channel(0), terms=FIVE_TERMS)
    for t in ("N", "K"):
        a = float(getattr(fit.averaged, t))
        assert float(getattr(fit.ci_low, t)) < a < float(getattr(fit.ci_high, t))
        assert float(getattr(fit.averaged_low, t)) < float(getattr(p, t)[0]) < float(
            getattr(fit.averaged_high, t))
    for t in ("Q", "B", "R"):  # dropped: an interval from 0 that holds the average
        a = float(getattr(fit.averaged, t))
        assert float(getattr(fit.averaged_low, t)) == 0.0 <= a <= float(
            getattr(fit.averaged_high, t))


def test_selection_widened_interval_is_buckland_about_the_selected_estimate():
    """The selected fit's interval stretched by Buckland's unconditional standard error over
    the candidates with the parameter, taken about the selected estimate with the selected
    model's variance, over its own; unchanged where the selected model carries the weight or
    the others agree with it, whatever their own variances."""
    from fitting._allan_fit.select import _selection_widened

    n = M._N_THETA
    on_a, on_b = np.zeros(n, bool), np.zeros(n, bool)
    on_a[[1, 3]] = True  # N + K
    on_b[[1, 2]] = True  # N + B
    theta = np.zeros(n)
    theta[1], theta[3] = -3.0, -8.0
    lo, hi = theta - 0.2, theta + 0.3  # an asymmetric (profile) interval
    ln = np.stack([theta, theta + np.where(on_b, 0.4, 0.0)])
    var = np.stack([np.where(on_a, 0.01, 0.0), np.where(on_b, 0.04, 0.0)])
    active = np.stack([on_a, on_b])
    w = np.array([0.7, 0.3])
    lo_w, hi_w = _selection_widened(theta, lo, hi, on_a, (w, ln, var, active))
    # N is in both: se_u = 0.7 sqrt(0.01) + 0.3 sqrt(0.01 + 0.4^2), over se = 0.1
    stretch = (0.7 * 0.1 + 0.3 * np.sqrt(0.01 + 0.16)) / 0.1
    assert lo_w[1] == pytest.approx(theta[1] - 0.2 * stretch, rel=1e-12)
    assert hi_w[1] == pytest.approx(theta[1] + 0.3 * stretch, rel=1e-12)
    # K only in the selected model: unchanged (whether it is there is `upper`'s question)
    assert (lo_w[3], hi_w[3]) == (lo[3], hi[3])
    # the other model carrying no weight, or agreeing with any variance: unchanged
    for w2, ln2, var2 in ((np.array([1.0, 0.0]), ln, var),
                          (w, np.stack([theta, theta]), np.stack([var[0], var[0] * 1e4]))):
        lo2, hi2 = _selection_widened(theta, lo, hi, on_a, (w2, ln2, var2, active))
        np.testing.assert_array_equal(lo2, lo)
        np.testing.assert_array_equal(hi2, hi)


def test_rate_walk_widened_spans_the_fit_with_the_random_walk_added_back():
    """A Gauss-Markov pick without K: G's and Tc's intervals span the Wald intervals of the
    candidate that adds K back, from its better start (its covariance (J^T J)^-1, diagonal
    by construction, scaled by chi^2/dof above 1; a standard error capped at
    _PROFILE_SD_CAP); the others, and every other case (K kept, K not asked for, the nested
    fit failed or its Tc outside the taus), are left as they were."""
    from fitting._allan_fit.intervals import _PROFILE_SD_CAP
    from fitting._allan_fit.select import _rate_walk_widened

    n, n_tau, z = M._N_THETA, 20, 1.96
    tau = np.geomspace(1.0, 1e4, n_tau)
    ng, nkg = np.zeros(n), np.zeros(n)
    ng[[M.THETA.index(t) for t in ("N", "G", "Tc")]] = 1.0
    nkg[[M.THETA.index(t) for t in ("N", "K", "G", "Tc")]] = 1.0
    masks = np.stack([ng, nkg])
    feasible = np.array([True, True])
    g, tc = M.THETA.index("G"), M.THETA.index("Tc")

    def nested(tc_scale):
        """(theta, J) of the N + K + G start: J's column i is scale_i e_i."""
        theta_k = np.zeros(n)
        theta_k[[1, 3, g, tc]] = -5.0, -11.0, -7.2, np.log(90.0)
        scale = np.zeros(n)
        scale[[1, 3, g, tc]] = 50.0, 2.0, 10.0, tc_scale
        jac_k = np.zeros((n_tau, n))
        for row, i in enumerate([1, 3, g, tc]):
            jac_k[row, i] = scale[i]
        return theta_k, jac_k, scale

    def fitted(theta_k, jac_k):
        """Two starts per candidate (slot s of candidate m at s * 2 + m): N + K + G's better
        one (chi^2 24, over 16 dof) in the second slot, a worse one with another Tc and no
        curvature in the first."""
        other = np.where(np.arange(n) == tc, np.log(50.0), theta_k)
        return (np.stack([np.zeros(n), other, np.zeros(n), theta_k]),
                np.array([30.0, 40.0, 31.0, 24.0]), np.ones(4, bool),
                np.stack([np.zeros((n_tau, n)), np.zeros((n_tau, n)), np.zeros((n_tau, n)),
                          jac_k]))

    theta = np.zeros(n)
    theta[[1, g, tc]] = -5.0, -7.0, np.log(130.0)
    lo, hi = theta - 0.1, theta + 0.1
    requested = np.ones(n, bool)
    scaled = 24.0 / (n_tau - 4)
    for tc_scale in (4.0, 0.5):  # Tc's sd sqrt(1.5) / 4 = 0.31; sqrt(1.5) / 0.5, capped at 1
        theta_k, jac_k, scale = nested(tc_scale)
        lo_w, hi_w = _rate_walk_widened(lo, hi, ng, requested, fitted(theta_k, jac_k), masks,
                                        feasible, n_tau, z, tau)
        for i in (g, tc):
            half = z * min(np.sqrt(scaled) / scale[i], _PROFILE_SD_CAP)
            assert lo_w[i] == pytest.approx(min(lo[i], theta_k[i] - half), rel=1e-12)
            assert hi_w[i] == pytest.approx(max(hi[i], theta_k[i] + half), rel=1e-12)
        assert lo_w[tc] < lo[tc] and lo_w[g] < lo[g]  # widened on the side the nested fit lies
        assert (lo_w[1], hi_w[1]) == (lo[1], hi[1])
    no_k = requested.copy()
    no_k[3] = False
    theta_k, jac_k, _ = nested(4.0)
    good = fitted(theta_k, jac_k)
    beyond = fitted(np.where(np.arange(n) == tc, np.log(2e4), theta_k), jac_k)
    failed = (good[0], good[1], np.array([True, False, True, False]), good[3])  # both starts
    for args in ((lo, hi, nkg, requested, good), (lo, hi, ng, no_k, good),
                 (lo, hi, ng, requested, beyond), (lo, hi, ng, requested, failed)):
        lo2, hi2 = _rate_walk_widened(*args, masks, feasible, n_tau, z, tau)
        np.testing.assert_array_equal(lo2, lo)
        np.testing.assert_array_equal(hi2, hi)


def test_intervals_are_likelihood_ratio_bounds(arw_rrw_log, monkeypatch):
    """Each kept term's interval ends where its profile chi-square (the term held there, the
    others refitted under the fit's weights) is z^2 above the fit's: checked by refitting at
    both ends. Tolerance 5% of z^2: the crossing is interpolated linearly between profile
    points 0.1 Wald half-widths apart near the quadratic crossing, and a convex profile's
    linear-interpolation error there is under 1%. For the ARW, determined to 0.1%, the profile
    is quadratic and the interval is the Wald one."""
    _, av = arw_rrw_log
    seen = []
    original = F._profile_intervals

    def spy(theta, cov, mask, y, w, d, chi2, dof, z):
        lo, hi = original(theta, cov, mask, y, w, d, chi2, dof, z)
        seen.append((theta, cov, mask, y, w, d, chi2, dof, z, lo, hi))
        return lo, hi

    widened = []
    original_widened = F._selection_widened

    def spy_widened(*args):
        out = original_widened(*args)
        widened.append(out)
        return out

    monkeypatch.setattr(F, "_profile_intervals", spy)
    monkeypatch.setattr(F, "_selection_widened", spy_widened)
    fit = fitting.fit_allan(av.channel(0))
    (theta, cov, mask, y, w, d, chi2, dof, z, lo, hi), = seen
    (lo_fit, hi_fit), = widened  # the profile interval, widened by the selection's uncertainty
    crit = z * z * max(1.0, chi2 / dof)
    for name in fit.terms:
        i = M.THETA.index(name)
        hold = np.zeros(F._N_THETA)
        hold[i] = 1.0
        for end in (lo[i], hi[i]):
            t0 = theta.copy()
            t0[i] = end
            excess = float(S._fit_holding(jnp.asarray(t0), jnp.asarray(hold), jnp.asarray(mask),
                                          y, w, d)) - chi2
            assert excess == pytest.approx(crit, rel=0.05), (name, end, excess, crit)
        assert lo_fit[i] <= lo[i] and hi_fit[i] >= hi[i]
        np.testing.assert_allclose(float(getattr(fit.ci_low, name)), np.exp(lo_fit[i]))
        np.testing.assert_allclose(float(getattr(fit.ci_high, name)), np.exp(hi_fit[i]))
    i_n = M.THETA.index("N")
    half = z * np.sqrt(cov[i_n, i_n])
    np.testing.assert_allclose([theta[i_n] - lo[i_n], hi[i_n] - theta[i_n]], half, rtol=0.02)


def test_fit_is_the_pick_under_its_own_weights(monkeypatch):
    """The stage-2 weights come from one model; the fit must be a model that those weights,
    its own, also pick: no model one term away (started nested, from the fit with the added
    term at 1/10 of its tangent value) has a lower BIC under them. The log is one of
    benchmark (b) (seed 1000 ord('b') + 22) where the fit used to keep N + B, whose own
    weights favoured N + B + K by 16 in BIC, with B 6% high and an interval that missed the
    truth."""
    p = gj.NoiseParams(N=1e-3, B=2e-3, f0=0.1, K=2e-4)
    x = np.asarray(gj.simulate(jax.random.key(1000 * ord("b") + 22), p, FS, 1 << 19))
    av = gj.allan_variance(x, FS)
    seen = []
    original = F._profile_intervals

    def spy(theta, cov, mask, y, w, d, chi2, dof, z):
        seen.append((theta, mask, y, w, d, chi2))
        return original(theta, cov, mask, y, w, d, chi2, dof, z)

    monkeypatch.setattr(F, "_profile_intervals", spy)
    fit = fitting.fit_allan(av)
    (theta, mask, y, w, d, chi2), = seen
    assert set(fit.terms) == {"N", "B", "K"} and fit.f0_resolved
    assert float(fit.ci_low.B) < 2e-3 < float(fit.ci_high.B)
    penalty = np.log(len(np.asarray(av.tau)))
    tangent = F._tangent_start(np.asarray(av.tau), np.asarray(av.avar))
    tenth = tangent + np.log(0.1)
    bic = chi2 + mask.sum() * penalty
    for i in range(F._N_THETA):
        if i == F._TC:
            continue  # on and off with G
        other = mask.copy()
        other[i] = 1.0 - other[i]
        if other[2] < 0.5:
            other[5] = 0.0  # no cutoff without the bias instability
        other[F._TC] = other[F._G]
        if np.array_equal(other, mask):
            continue
        start = np.where(mask > 0.5, theta, tenth)
        start[5] = theta[5] if mask[5] > 0.5 else tangent[5]
        start[F._TC] = theta[F._TC] if mask[F._G] > 0.5 else tangent[F._TC]
        c2 = float(S._fit_holding(jnp.asarray(start), jnp.zeros(F._N_THETA), jnp.asarray(other),
                                  y, w, d))
        assert bic <= c2 + other.sum() * penalty, M.THETA[i]


def test_kalibr_values_never_write_a_zero_noise_density():
    """Kalibr divides by the noise density: an unresolved N enters at its upper bound, or,
    without one, at the largest white noise the shortest tau allows, sqrt(AVAR tau)."""
    from types import SimpleNamespace

    from fitting._report import kalibr_values

    def fit(n_upper):
        return SimpleNamespace(
            terms=("K",), upper=gj.NoiseParams(N=n_upper, K=1e-3), tau=np.array([0.01, 1.0]),
            avar=np.array([4e-4, 1e-6]),
            to_kalibr=lambda u: {"gyroscope_noise_density": 0.0, "gyroscope_random_walk": 1.0})

    k = kalibr_values(fit(np.nan), "deg/s")
    assert k["gyroscope_noise_density"] == pytest.approx(np.sqrt(4e-4 * 0.01) * np.pi / 180)
    assert "N not resolved by this log: the largest value the shortest tau allows" in k["note"]
    k = kalibr_values(fit(0.5), "deg/s")
    assert k["gyroscope_noise_density"] == pytest.approx(0.5 * np.pi / 180)


def _log_with_dropouts(seed):
    """White noise (N 0.01 u/sqrt(Hz) at 100 Hz), one sample in 9 missing over its first half:
    `skip` leaves the taus 17-90% of their windows."""
    rng = np.random.default_rng(seed)
    n = 100_000
    present = np.ones(n, bool)
    present[1000:50_000:9] = False
    return gj.allan_variance(0.1 * rng.standard_normal(n), 100.0, present=present,
                             gaps="skip")


def test_a_log_with_dropouts_weighs_each_tau_by_the_windows_it_sums():
    """Where `skip` leaves a tau a fraction f of its windows, the fit takes that point's
    variance 1 / f as large and its EDF f as large (`_estimates_covariance`, against
    `estimator_covariance` itself); a curve without dropouts keeps its weights."""
    gap = _log_with_dropouts(3)
    kept = gap.window_fraction
    assert np.all((kept > 0.1) & (kept < 0.9))
    params = gj.NoiseParams(N=0.01)
    tau = np.asarray(gap.tau)
    edf, cov = F._estimates_covariance(params, gap, tau, 100.0)
    _, edf0, cov0 = gj.estimator_covariance(params, tau * 100.0, gap.n_samples, 100.0)
    np.testing.assert_allclose(edf, np.asarray(edf0) * kept, rtol=1e-12)
    np.testing.assert_allclose(cov, np.asarray(cov0) / np.sqrt(np.outer(kept, kept)),
                               rtol=1e-12)
    whole = gj.allan_variance(np.ones(10) + np.arange(10) % 3, 100.0)
    assert whole.windows is None and np.all(whole.window_fraction == 1.0)
    edf_w, cov_w = F._estimates_covariance(params, whole, np.asarray(whole.tau), 100.0)
    _, edf_w0, cov_w0 = gj.estimator_covariance(params, np.asarray(whole.m), 10, 100.0)
    assert np.array_equal(edf_w, edf_w0) and np.array_equal(cov_w, cov_w0)


@pytest.mark.slow
def test_the_fit_of_a_log_with_dropouts_is_calibrated():
    """The chi-square of the N fit on 8 logs with dropouts (`_log_with_dropouts`, 40 degrees
    of freedom each): weighted by the windows each tau sums, its mean over the logs is below
    1 + 2.5 sd of that mean (sd sqrt(2 / 40 / 8) = 0.079: 1.2) and above 0.5 (conservative,
    as the windows kept in runs apart are less correlated than the gap-free log's); weighted
    as a gap-free log, the skipped taus' scatter reads as misfit (mean above 1.2)."""
    ratios = []
    for seed in range(8):
        gap = _log_with_dropouts(seed)
        naive = dataclasses.replace(gap, windows=None)
        ratios.append([(f.chi2 / f.dof) for f in (fitting.fit_allan(a, fs=100.0, terms=("N",))
                                                  for a in (gap, naive))])
    weighted, as_gap_free = np.mean(ratios, axis=0)
    assert 0.5 < weighted < 1.2, ratios
    assert as_gap_free > 1.2, ratios
