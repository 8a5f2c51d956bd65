"""The array model, the Kalman filter, its steady state, the smoother and the fusion variants,
against independent numpy implementations, closed forms and scipy."""

import jax
import numpy as np
import pytest
import scipy.signal
from helpers import extended_precision_filter, numpy_kalman_filter

import gyrojax as gj

FS = 100.0


def _array(n=3, corr=False):
    p = gj.NoiseParams(N=np.linspace(0.01, 0.02, n), K=np.linspace(1e-3, 2e-3, n))
    cw = cb = None
    if corr:
        cw = np.full((n, n), -0.2) + 1.2 * np.eye(n)
        cb = np.full((n, n), 0.3) + 0.7 * np.eye(n)
    return gj.GyroArrayModel.from_noise(p, FS, q_omega=1e-2, corr_white=cw, corr_rrw=cb)


def _log(model, t, seed=0):
    """Static-rate-free truth: omega a random walk, biases random walks with offsets."""
    rng = np.random.default_rng(seed)
    f, q, h, r = (np.asarray(a) for a in model.discrete())
    n = model.n_gyros
    w = rng.multivariate_normal(np.zeros(n + 1), q, size=t)
    x = np.cumsum(w, axis=0) + np.r_[rng.normal(0, 0.5, n), 0.0]
    v = rng.multivariate_normal(np.zeros(n), r, size=t)
    return x[:, n], x @ h.T + v


def test_discretisation_is_exact():
    """Random-walk states: Q dt and R fs; the Gauss-Markov rate: Van Loan equals the closed
    form q tau / 2 (1 - exp(-2 dt / tau)) and Phi = exp(-dt / tau)."""
    m = _array(2)
    f, q, _, r = (np.asarray(a) for a in m.discrete())
    np.testing.assert_allclose(f, np.eye(3))
    np.testing.assert_allclose(np.diagonal(q), np.r_[np.asarray(m.K) ** 2, 1e-2] / FS)
    np.testing.assert_allclose(np.diagonal(r), np.asarray(m.N) ** 2 * FS)
    p = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]))
    gm = gj.GyroArrayModel.from_noise(p, FS, 1e-2, omega_model="gauss_markov", tau_omega=0.5)
    f, q, _, _ = (np.asarray(a) for a in gm.discrete())
    dt = 1 / FS
    np.testing.assert_allclose(f[2, 2], np.exp(-dt / 0.5), rtol=1e-13)
    np.testing.assert_allclose(q[2, 2], 1e-2 * 0.5 / 2 * (1 - np.exp(-2 * dt / 0.5)), rtol=1e-12)
    np.testing.assert_allclose(q[:2, :2], np.diag(np.asarray(p.K) ** 2) * dt, rtol=1e-12)


@pytest.mark.parametrize("corr", [False, True])
def test_filter_equals_an_independent_filter(corr):
    """The rate to 1e-9 relative to its spread; the biases to 1e-9 of theirs too (their common
    mode is ill-conditioned, yet at 2000 steps float64 keeps it)."""
    m = _array(3, corr)
    _, z = _log(m, 2000)
    res = gj.kalman_filter(m, z, full=True)
    xs, ps = numpy_kalman_filter(m, z)
    scale = np.std(xs[:, 3])
    assert np.max(np.abs(np.asarray(res.omega) - xs[:, 3])) < 1e-9 * scale
    assert np.max(np.abs(np.asarray(res.bias) - xs[:, :3])) < 1e-9 * np.std(xs[:, :3])
    np.testing.assert_allclose(res.omega_var, ps[:, 3, 3], rtol=1e-9)
    cov = np.asarray(res.cov)
    np.testing.assert_array_equal(cov, np.swapaxes(cov, 1, 2))  # exactly symmetric
    assert np.linalg.eigvalsh(cov).min() > 0


@pytest.mark.parametrize("n, corr", [(2, False), (3, True)])
def test_filter_matches_an_extended_precision_filter_on_a_long_log(n, corr):
    """20,000 steps, where the common mode's variance has grown 20,000-fold: the rate and the
    biases within 1e-11 of their spread of a long-double Joseph-form filter (measured 1e-13
    to 4e-13; the issue asks 1e-9), with the gain reused once it settles and without. The
    uncorrelated pair switches to its settled gain at step 18,432; the correlated triple's
    gain is still settling at the end."""
    if np.finfo(np.longdouble).eps > 1e-18:
        pytest.skip("numpy's long double is float64 on this platform: no extended reference")
    m = _array(n, corr)
    _, z = _log(m, 20_000, seed=5)
    ref = extended_precision_filter(m, z)
    for res in (gj.kalman_filter(m, z), gj.kalman_filter(m, z, converged_gain=False)):
        assert np.max(np.abs(np.asarray(res.omega) - ref[:, n])) < 1e-11 * np.std(ref[:, n])
        assert np.max(np.abs(np.asarray(res.bias) - ref[:, :n])) < 1e-11 * np.std(ref[:, :n])
    switched = int(gj.kalman_filter(m, z).converged_at) < len(z)
    assert switched != corr


@pytest.mark.parametrize("corr", [False, True])
def test_masked_samples_contribute_nothing(corr):
    m = _array(3, corr)
    _, z = _log(m, 1500, seed=1)
    rng = np.random.default_rng(2)
    mask = rng.random(z.shape) > 0.3
    mask[500:800, 1] = False  # a failed gyro for a while
    z_bad = np.where(mask, z, np.nan)
    res = gj.kalman_filter(m, z_bad, mask)
    xs, _ = numpy_kalman_filter(m, z, mask)
    np.testing.assert_allclose(res.omega, xs[:, 3], atol=1e-9 * np.std(xs[:, 3]))


def test_masked_filter_under_vmap_equals_each_call():
    """`kalman_filter` with a mask, vmapped over logs and masks: each lane is that log's own
    call (padding arrays of different sizes into one compiled function relies on it)."""
    m = _array(3)
    logs = np.stack([_log(m, 800, seed=s)[1] for s in (20, 21, 22)])
    masks = np.ones(logs.shape, bool)
    masks[1, :, 2] = False  # a two-gyro array padded to three
    masks[2, 300:500, 0] = False  # a gyro out for a while
    lanes = jax.vmap(lambda z, k: gj.kalman_filter(m, z, k).omega)(logs, masks)
    for z, k, lane in zip(logs, masks, np.asarray(lanes)):
        np.testing.assert_allclose(lane, np.asarray(gj.kalman_filter(m, z, k).omega),
                                   rtol=0, atol=1e-12 * np.std(lane))


def test_optimal_combination_is_the_minimum_drift_weighting():
    """c = Q_b^-1 1 / (1^T Q_b^-1 1) (correlated random walks): weights summing to 1, and the
    combined rate's drift density c^T Q_b c is the floor 1 / (1^T Q_b^-1 1), below any other
    unit-sum weighting tried."""
    m = _array(3, corr=True)
    _, q, _, _ = (np.asarray(a) for a in m.discrete())
    qb = q[:3, :3]
    c = np.linalg.solve(qb, np.ones(3))
    c /= c.sum()
    w = np.asarray(gj.optimal_combination(m, np.eye(3)))  # row i of z = e_i: the weights
    np.testing.assert_allclose(w, c, rtol=1e-12)
    z = np.random.default_rng(7).normal(size=(50, 3))
    np.testing.assert_allclose(gj.optimal_combination(m, z), z @ c, rtol=1e-12)
    floor = w @ qb @ w
    np.testing.assert_allclose(floor, 1.0 / (np.ones(3) @ np.linalg.solve(qb, np.ones(3))),
                               rtol=1e-12)
    np.testing.assert_allclose(floor * FS, gj.fused_noise(m).drift_psd, rtol=1e-12)
    for other in (np.full(3, 1 / 3), np.array([0.5, 0.3, 0.2]), w + np.array([0.01, -0.01, 0])):
        assert other @ qb @ other > floor


def _rest_flags(t):
    """At rest over the first 300 samples and again for 100 in the middle."""
    k = np.arange(t)
    return (k < 300) | ((k >= 1200) & (k < 1300))


@pytest.mark.parametrize("n, corr, masked", [(2, False, False), (3, False, False),
                                             (3, True, False), (3, True, True)])
def test_zero_rate_update_equals_an_independent_filter(n, corr, masked):
    """`at_rest`: the filter conditioned on omega = 0 there equals the numpy filter with a
    noise-free rate row stacked into those updates (1e-9 of the spread, as without rest);
    the entry-wise update (N = 2), the array form (N = 3), whitened rows and the joint
    update with a mask all take it. At rest the rate is exactly 0 with variance 0."""
    m = _array(n, corr)
    _, z = _log(m, 2000, seed=11)
    flags = _rest_flags(len(z))
    mask = np.random.default_rng(4).random(z.shape) > 0.2 if masked else None
    res = gj.kalman_filter(m, z, mask, at_rest=flags, full=True)
    xs, ps = numpy_kalman_filter(m, z, mask, flags)
    omega = np.asarray(res.omega)
    assert np.all(omega[flags] == 0.0) and np.all(np.asarray(res.omega_var)[flags] == 0.0)
    assert np.max(np.abs(omega - xs[:, n])) < 1e-9 * np.std(xs[:, n])
    assert np.max(np.abs(np.asarray(res.bias) - xs[:, :n])) < 1e-9 * np.std(xs[:, :n])
    np.testing.assert_allclose(res.omega_var[~flags], ps[~flags, n, n], rtol=1e-9)
    cov = np.asarray(res.cov)
    np.testing.assert_array_equal(cov, np.swapaxes(cov, 1, 2))
    assert np.linalg.eigvalsh(cov[~flags]).min() > 0
    # the fast output path (no full state) gives the same rate and variance
    lean = gj.kalman_filter(m, z, mask, at_rest=flags)
    np.testing.assert_allclose(lean.omega, omega, rtol=0, atol=1e-12 * np.std(omega))
    np.testing.assert_allclose(lean.omega_var, res.omega_var, rtol=1e-12, atol=0)


def test_zero_rate_update_variance_is_honest_and_smaller():
    """Arrays simulated from the model, at rest for their first 2 s (omega = 0 exactly
    there, then its random walk): 3 s after the rest, over 400 independent logs, the rate
    error of the filter with the zero-rate update has the variance it reports (mean of
    e^2 / omega_var is chi-square(400) / 400: 99.9% interval [0.78, 1.25]). Without the
    update the filter lets the rate wander over the rest, which it did not: it over-states
    its variance (measured 0.74-0.78 over three seeds) and its actual error is larger
    (measured 1.34-1.62x in mean square; asserted above 1.07x, 4 bootstrap standard errors
    (0.085) below the 1.41x of this seed)."""
    m = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.array([0.01, 0.02]),
                                                    K=np.array([1e-3, 2e-3])), FS, 1e-2)
    t, rest, runs = 600, 200, 400
    flags = np.arange(t) < rest
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    rng = np.random.default_rng(12)
    x0 = rng.normal(0, np.sqrt(np.diag(np.asarray(m.P0))), size=(runs, 3))
    x0[:, 2] = 0.0
    walk = rng.multivariate_normal(np.zeros(3), q, size=(runs, t))
    walk[:, :rest, 2] = 0.0  # the rate holds still over the rest
    x = x0[:, None, :] + np.cumsum(walk, axis=1)
    z = x @ h.T + rng.multivariate_normal(np.zeros(2), r, size=(runs, t))
    k = rest + 300
    ratios = {}
    for pinned in (False, True):
        run = jax.jit(jax.vmap(lambda zz, p=pinned: gj.kalman_filter(
            m, zz, at_rest=flags if p else None)))
        res = run(z)
        e = np.asarray(res.omega)[:, k] - x[:, k, 2]
        var = np.asarray(res.omega_var)[:, k]
        ratios[pinned] = (np.mean(e ** 2 / var), np.mean(e ** 2))
    assert 0.78 < ratios[True][0] < 1.25, ratios
    assert ratios[False][0] < 1.0, ratios
    assert ratios[False][1] > 1.07 * ratios[True][1], ratios


def test_padding_gyros_with_a_mask_equals_the_smaller_array():
    """A 2-gyro array padded to 4 with masked columns gives the 2-gyro filter's rate."""
    p2 = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]))
    p4 = gj.NoiseParams(N=np.array([0.01, 0.02, 0.01, 0.01]), K=np.array([1e-3, 2e-3, 1e-3,
                                                                          1e-3]))
    m2 = gj.GyroArrayModel.from_noise(p2, FS, 1e-2)
    m4 = gj.GyroArrayModel.from_noise(p4, FS, 1e-2)
    _, z = _log(m2, 1000)
    z4 = np.concatenate([z, np.zeros_like(z)], axis=1)
    mask = np.zeros(z4.shape, bool)
    mask[:, :2] = True
    np.testing.assert_allclose(gj.kalman_filter(m4, z4, mask).omega,
                               gj.kalman_filter(m2, z).omega, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("case", ["uncorrelated", "correlated", "gauss_markov", "rest"])
def test_converged_gain_equals_the_recursion_to_the_end(case):
    """`converged_gain` (the default without a mask): once a 1024-step chunk changes the gain
    by less than 4e-15, the filter reuses it. Against the covariance recursion run to every
    step (`converged_gain=False`, itself checked against the numpy filter above): the rate and
    biases to 1e-11 of the rate's spread (measured 1e-13 to 5e-12; the Gauss-Markov rate
    converges slowest, so least exactly), the rate's variance to 1e-10 relative (it keeps
    growing along the common mode, or settles for a Gauss-Markov rate). The switch must have
    happened, and with a rest in the middle of the log only after it."""
    # long enough for the switch (the Gauss-Markov case converges slowest); not whole chunks
    t = {"gauss_markov": 400_001, "correlated": 60_001}.get(case, 30_001)
    if case == "gauss_markov":
        p = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]))
        m = gj.GyroArrayModel.from_noise(p, FS, 1e-2, omega_model="gauss_markov",
                                         tau_omega=2.0)
    else:
        m = _array(2 if case == "rest" else 3, corr=case == "correlated")
    _, z = _log(m, t, seed=5)
    flags = (np.arange(t) >= 15_000) & (np.arange(t) < 15_500) if case == "rest" else None
    ref = gj.kalman_filter(m, z, at_rest=flags, converged_gain=False)
    res = gj.kalman_filter(m, z, at_rest=flags)
    at = int(res.converged_at)
    assert (15_500 if case == "rest" else 0) < at < t
    spread = np.std(np.asarray(ref.omega))
    assert np.max(np.abs(np.asarray(res.omega) - np.asarray(ref.omega))) < 1e-11 * spread
    assert np.max(np.abs(np.asarray(res.bias) - np.asarray(ref.bias))) < 1e-11 * spread
    np.testing.assert_allclose(res.omega_var, ref.omega_var, rtol=1e-10, atol=0)
    # before the switch the two are the same recursion, to rounding
    before = np.abs(np.asarray(res.omega) - np.asarray(ref.omega))[:at]
    assert before.max() < 1e-13 * spread


def test_steady_state_gain_and_growth_match_the_full_filter():
    m = _array(3)
    _, z = _log(m, 40000, seed=3)
    full = gj.kalman_filter(m, z, full=True)
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    pp = np.asarray(full.cov[-2]) + q
    k_full = pp @ h.T @ np.linalg.inv(h @ pp @ h.T + r)
    np.testing.assert_allclose(gj.steady_state_gain(m), k_full, rtol=1e-6, atol=1e-12)
    ss = gj.kalman_filter(m, z, steady_state=True)
    w = gj.settling_steps(m)
    assert w < 40000
    # after the warm-up the fixed-gain recursion follows the full filter to 1e-9 of the
    # rate's spread, and its variance grows at the analytic common-mode rate
    dev = np.abs(np.asarray(ss.omega) - np.asarray(full.omega))[w:]
    assert dev.max() < 1e-9 * np.std(np.asarray(full.omega))
    growth = np.diff(np.asarray(full.omega_var))[-1000:].mean()
    np.testing.assert_allclose(growth, gj.fused_noise(m).drift_growth / FS, rtol=1e-6)
    np.testing.assert_allclose(np.diff(np.asarray(ss.omega_var))[-1], growth, rtol=1e-6)


def test_steady_state_warm_up_runs_past_the_rest():
    """With `at_rest`, the full filter runs over the rest and the settling after it (an
    explicit `warmup` is counted from the rest's end); the fixed-gain recursion then follows
    the full filter with the same zero-rate update."""
    m = _array(3)
    _, z = _log(m, 40000, seed=3)
    flags = np.arange(40000) < 3000
    full = gj.kalman_filter(m, z, at_rest=flags)
    ss = gj.kalman_filter(m, z, steady_state=True, at_rest=flags)
    w = 3000 + gj.settling_steps(m)
    assert w < 40000
    np.testing.assert_array_equal(np.asarray(ss.omega)[:w], np.asarray(full.omega)[:w])
    dev = np.abs(np.asarray(ss.omega) - np.asarray(full.omega))[w:]
    assert dev.max() < 1e-9 * np.std(np.asarray(full.omega))
    # a warm-up given is counted from the end of the rest: the same filter as the default
    given = gj.kalman_filter(m, z, steady_state=True, at_rest=flags,
                             warmup=gj.settling_steps(m))
    np.testing.assert_array_equal(np.asarray(given.omega), np.asarray(ss.omega))


def test_steady_state_under_jit_takes_an_explicit_warm_up():
    """Under jit the default warm-up (read from the model's values) is unknown: a clear
    error names `warmup`; given one, the traced call is the eager one (to rounding: XLA
    fuses the compiled whole differently)."""
    m = _array(2)
    _, z = _log(m, 5000, seed=4)
    with pytest.raises(ValueError, match="warmup"):
        jax.jit(lambda zz: gj.kalman_filter(m, zz, steady_state=True).omega)(z)
    traced = jax.jit(lambda zz: gj.kalman_filter(m, zz, steady_state=True, warmup=1000).omega)
    eager = np.asarray(gj.kalman_filter(m, z, steady_state=True, warmup=1000).omega)
    np.testing.assert_allclose(np.asarray(traced(z)), eager, rtol=0, atol=1e-12 * np.std(eager))
    # a concrete all-True mask is every sample present under jit too (it used to be read as
    # a traced mask there: the masked path, and steady_state refused it)
    ones = np.ones(z.shape, dtype=bool)
    masked = jax.jit(lambda zz: gj.kalman_filter(m, zz, ones, steady_state=True,
                                                 warmup=1000).omega)
    np.testing.assert_allclose(np.asarray(masked(z)), eager, rtol=0, atol=1e-12 * np.std(eager))


def test_gauss_markov_rate_has_a_steady_state():
    """With a decaying rate the full state is observable: the gain from scipy's DARE solver."""
    import scipy.linalg

    p = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]))
    m = gj.GyroArrayModel.from_noise(p, FS, 1e-2, omega_model="gauss_markov", tau_omega=2.0)
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    pp = scipy.linalg.solve_discrete_are(f.T, h.T, q, r)
    k_ref = pp @ h.T @ np.linalg.inv(h @ pp @ h.T + r)
    np.testing.assert_allclose(gj.steady_state_gain(m), k_ref, rtol=1e-8, atol=1e-14)


@pytest.mark.parametrize("rest", [False, True])
def test_smoother_equals_the_dense_gaussian_posterior(rest):
    """On a short log the RTS smoother's rate equals the posterior mean from the full joint
    Gaussian of states and measurements (one linear solve); with `at_rest`, the rate at those
    samples enters as a measurement of 0 without noise."""
    m = _array(2)
    _, z = _log(m, 60, seed=5)
    flags = (np.arange(60) < 15) | (np.arange(60) == 40) if rest else np.zeros(60, bool)
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    t, n1 = z.shape[0], 3
    # x_k = x0 + sum_{j<k} w_j: the joint covariance of the stacked states
    p0, x0 = np.asarray(m.P0), np.asarray(m.x0)
    cov_x = np.zeros((t * n1, t * n1))
    for i in range(t):
        for j in range(t):
            cov_x[i * n1:(i + 1) * n1, j * n1:(j + 1) * n1] = p0 + min(i, j) * q
    hb = np.kron(np.eye(t), h)
    rb = np.kron(np.eye(t), r)
    obs = z.ravel()
    rate_rows = np.eye(t * n1)[np.flatnonzero(flags) * n1 + 2]
    hb = np.vstack([hb, rate_rows])
    rb = np.pad(rb, ((0, len(rate_rows)), (0, len(rate_rows))))
    obs = np.r_[obs, np.zeros(len(rate_rows))]
    s = hb @ cov_x @ hb.T + rb
    mean = np.tile(x0, t) + cov_x @ hb.T @ np.linalg.solve(s, obs - hb @ np.tile(x0, t))
    sm = gj.rts_smoother(m, z, at_rest=flags if rest else None)
    np.testing.assert_allclose(sm.omega, mean.reshape(t, n1)[:, 2], rtol=1e-7, atol=1e-10)
    if rest:
        assert np.all(np.asarray(sm.omega)[flags] == 0.0)


@pytest.mark.parametrize("rest", [False, True])
def test_fusion_variants(rest):
    """Stacked and weighted-measurement fusion coincide; track-to-track fusion does not and
    is worse on the rate. All three take the zero-rate update: 0 at rest, with variance 0."""
    m = _array(3)
    omega, z = _log(m, 6000, seed=6)
    flags = None
    if rest:  # the simulated rate held at 0 over the first 500 samples
        flags = np.arange(6000) < 500
        z = z - omega[:, None] + np.where(flags, 0.0, omega - omega[500])[:, None]
        omega = np.where(flags, 0.0, omega - omega[500])
    a, b, c = (gj.fuse(m, z, meth, at_rest=flags) for meth in gj.FUSION_METHODS)
    if rest:
        for res in (a, b, c):
            assert np.all(np.asarray(res.omega)[flags] == 0.0)
            assert np.all(np.asarray(res.omega_var)[flags] == 0.0)
            assert np.all(np.isfinite(np.asarray(res.omega)))
    np.testing.assert_allclose(a.omega, b.omega, atol=1e-9 * np.std(omega))
    np.testing.assert_allclose(a.omega_var, b.omega_var, rtol=1e-8)
    err_a = np.sqrt(np.mean((np.asarray(a.omega) - omega)[1000:] ** 2))
    err_c = np.sqrt(np.mean((np.asarray(c.omega) - omega)[1000:] ** 2))
    assert err_c > 1.05 * err_a


def test_fused_noise_closed_forms():
    """Equal gyros: floor r / N; equicorrelated biases: q (1 + (N-1) rho) / N."""
    n, rho = 4, -0.2
    p = gj.NoiseParams(N=np.full(n, 0.01), K=np.full(n, 1e-3))
    cb = np.full((n, n), rho) + (1 - rho) * np.eye(n)
    fn = gj.fused_noise(gj.GyroArrayModel.from_noise(p, FS, 1e-2, corr_rrw=cb))
    np.testing.assert_allclose(fn.N, 0.01 / np.sqrt(n), rtol=1e-12)
    np.testing.assert_allclose(fn.drift_psd, 1e-6 * (1 + (n - 1) * rho) / n, rtol=1e-12)
    np.testing.assert_allclose(fn.weights_drift, np.full(n, 1 / n), rtol=1e-12)
    q_star = float(fn.drift_psd)
    np.testing.assert_allclose(fn.drift_growth, 1e-2 * q_star / (1e-2 + q_star), rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("n, rho, steady", [
    (1, 0.0, True), (2, 0.0, True), (4, 0.0, True), (8, 0.0, True),
    (2, -0.5, True), (4, -0.25, True), (4, 0.5, True), (8, -0.1, True), (8, 0.4, True),
    (2, -0.5, False), (4, 0.5, False), (8, 0.0, False)])
def test_filter_output_allan_variance_matches_fused_noise(n, rho, steady):
    """A static array (omega = 0): the fused rate's AVAR is the fused white floor N_f^2 / tau
    plus the common-mode walk growth tau / 3, past the filter's settling, for the
    steady-state filter and the full one, uncorrelated and correlated gyros (white-noise
    correlation rho, random-walk rho / 2). Each tau's truth must lie in its 99.9% chi-square
    interval (6 taus: a false failure under 1% per case)."""
    fs, t = 100.0, 1 << 19
    p = gj.NoiseParams(N=np.full(n, 0.02), K=np.full(n, 2e-3))
    cw = np.full((n, n), rho) + (1 - rho) * np.eye(n)
    cb = np.full((n, n), rho / 2) + (1 - rho / 2) * np.eye(n)
    m = gj.GyroArrayModel.from_noise(p, fs, q_omega=1e-3, corr_white=cw, corr_rrw=cb)
    rng = np.random.default_rng(10 + n)
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    bias = np.cumsum(rng.multivariate_normal(np.zeros(n), q[:n, :n], size=t), axis=0)
    z = bias + rng.multivariate_normal(np.zeros(n), r, size=t)
    out = np.asarray(gj.kalman_filter(m, z, steady_state=steady).omega)
    fn = gj.fused_noise(m)
    w = gj.settling_steps(m)
    taus = np.geomspace(max(20 * w / 10, 1.0) / fs, t / fs / 20, 6)
    av = gj.allan_variance(out[w:], fs, taus, confidence=0.999)
    pred = float(fn.N) ** 2 / av.tau + float(fn.drift_growth) * av.tau / 3
    assert np.all((np.asarray(av.ci_low) <= pred) & (pred <= np.asarray(av.ci_high))), (
        np.asarray(av.avar) / pred)


def test_butterworth_matches_scipy():
    x = np.random.default_rng(0).normal(size=3000)
    for order in (1, 2, 3, 5):
        ref = scipy.signal.butter(order, 3.0, fs=FS, output="sos")
        # the same filter (sections may come in another order)
        _, h_ours = scipy.signal.sosfreqz(gj.butterworth_sos(order, 3.0, FS), 512, fs=FS)
        _, h_ref = scipy.signal.sosfreqz(ref, 512, fs=FS)
        np.testing.assert_allclose(h_ours, h_ref, atol=1e-12)
        zi = scipy.signal.sosfilt_zi(ref) * x[0]
        np.testing.assert_allclose(gj.lowpass(x, 3.0, FS, order),
                                   scipy.signal.sosfilt(ref, x, zi=zi)[0], atol=1e-12)


def test_bad_input_is_named():
    m = _array(2)
    with pytest.raises(ValueError, match="shape"):
        gj.kalman_filter(m, np.zeros((10, 3)))
    z = np.zeros((10, 2))
    z[4, 1] = np.nan
    with pytest.raises(ValueError, match="row 4, column 1"):
        gj.kalman_filter(m, z)
    with pytest.raises(ValueError, match="positive definite"):
        gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.ones(2), K=np.ones(2)), FS, 1.0,
                                     corr_white=np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="at least one"):
        gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.zeros(0), K=np.zeros(0)), FS, 1.0)
    with pytest.raises(ValueError, match="N > 0"):
        gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.array([0.01, -0.01]), K=np.ones(2)),
                                     FS, 1.0)
    with pytest.raises(ValueError, match="rate random walk K > 0"):
        gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.ones(2)), FS, 1.0)
    with pytest.raises(ValueError, match="mask"):
        gj.kalman_filter(m, z, np.ones((10, 2), bool), steady_state=True)
    with pytest.raises(ValueError, match="cutoff"):
        gj.butterworth_sos(2, 60.0, FS)
    for flags in (np.ones(9, bool), np.ones(10), np.ones((10, 2), bool)):
        with pytest.raises(ValueError, match=r"`at_rest` must be a boolean array of shape "
                                             r"\(10,\)"):
            gj.kalman_filter(m, np.zeros((10, 2)), at_rest=flags)
    with pytest.raises(ValueError, match="`at_rest`"):
        gj.fuse(m, np.zeros((10, 2)), "track", at_rest=np.ones(3, bool))


def test_bad_model_arguments_and_signals_are_named():
    p = gj.NoiseParams(N=[0.01, 0.02], K=[1e-3, 2e-3])
    build = gj.GyroArrayModel.from_noise
    cases = [
        (lambda: build(p, FS, 1.0, corr_white=[[1, np.nan], [np.nan, 1]]), ValueError,
         "`corr_white` must be an array of finite numbers"),
        (lambda: build(gj.NoiseParams(N=np.ones((2, 2)) * 0.01, K=1e-3), FS, 1.0), ValueError,
         "one N and one K per gyro"),
        (lambda: build(p, FS, "auto"), TypeError, "`q_omega` must be a positive PSD"),
        (lambda: build(p, FS, None), TypeError, "`q_omega` must be a positive PSD"),
        (lambda: build(p, FS, 1.0, bias_sd=np.nan), ValueError, "`bias_sd` must be a positive"),
        (lambda: build(p, FS, 1.0, omega_sd=0.0), ValueError, "`omega_sd` must be a positive"),
        (lambda: build(p, FS, 1.0, x0=[np.nan, 0, 0]), ValueError,
         "`x0` must be an array of finite numbers"),
        (lambda: build(p, FS, 1.0, P0=np.diag([np.inf, 1, 1])), ValueError,
         "`P0` must be an array of finite numbers"),
        (lambda: build(p, FS, 1.0, corr_rrw="identity"), TypeError,
         "`corr_rrw` must be an array of finite numbers"),
        (lambda: build(p, FS, 1.0, P0=[[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]), ValueError,
         "`P0` must be symmetric"),
        (lambda: gj.kalman_filter(p, np.zeros((10, 2))), TypeError,
         "`model` must be a GyroArrayModel"),
        (lambda: gj.fused_noise(p), TypeError, "`model` must be a GyroArrayModel"),
        (lambda: gj.kalman_filter(_array(2), np.full((10, 2), "a")), TypeError, "`z` must"),
        (lambda: gj.kalman_filter(_array(2), np.zeros((10, 2), bool)), TypeError,
         "real numbers"),
        (lambda: gj.kalman_filter(_array(2), np.zeros((10, 2)), steady_state=True, warmup=-5),
         ValueError, "`warmup` must be a positive"),
        (lambda: gj.optimal_combination(_array(2), np.zeros((10, 3))), ValueError, "shape"),
        (lambda: build(p, FS, 1.0, corr_white=[[1, 0.3], [0.2, 1]]), ValueError,
         "`corr_white` must be symmetric"),
        (lambda: build(p, FS, 1.0, corr_rrw=[[2, 0.3], [0.3, 2]]), ValueError,
         "`corr_rrw` must have a unit diagonal"),
        (lambda: build(p, FS, -1.0), ValueError, "`q_omega` must be a positive PSD"),
        (lambda: gj.kalman_filter(_array(2), np.zeros((10, 2)), np.ones((9, 2), bool)),
         ValueError, r"`mask` must be a boolean array of shape \(10, 2\)"),
        (lambda: gj.kalman_filter(_array(2), np.zeros((10, 2)), np.ones((10, 2))), ValueError,
         "`mask` must be a boolean array"),
        (lambda: gj.kalman_filter(_array(2), np.zeros((10, 2)), at_rest=np.ones(9, bool)),
         ValueError, r"`at_rest` must be a boolean array of shape \(10,\)"),
        (lambda: gj.lowpass(np.r_[0.0, np.nan, 1.0], 5.0, FS), ValueError,
         "not finite at sample 1"),
        (lambda: gj.lowpass(np.zeros(0), 5.0, FS), ValueError, "non-empty 1-D"),
        (lambda: gj.lowpass(np.zeros(10), 5.0, np.nan), ValueError, "`fs`"),
    ]
    for call, exc, match in cases:
        with pytest.raises(exc, match=match):
            call()


def test_from_allan_fits_uses_the_upper_bound_of_a_dropped_k():
    import fitting

    p = gj.NoiseParams(N=np.array([0.02, 0.02]), K=np.array([2e-3, 3e-5]))
    x = np.asarray(gj.simulate(jax.random.key(3), p, FS, 1 << 17))
    fits = fitting.fit_allan(gj.allan_variance(x, FS), terms=("N", "K"))
    m = gj.GyroArrayModel.from_noise(fits, FS, 1e-2)
    for i, fit in enumerate(fits):
        k = fit.params.K if "K" in fit.terms else fit.upper.K
        assert float(m.K[i]) == pytest.approx(float(k))
    assert np.all(np.asarray(m.K) > 0)
