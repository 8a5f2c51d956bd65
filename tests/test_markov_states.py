"""Gauss-Markov bias states in the array model and its filters, against closed forms and a
textbook numpy filter."""

import types

import numpy as np
import pytest
from helpers import numpy_kalman_filter

import gyrojax as gj

FS = 100.0
DT = 1.0 / FS


def _params():
    """Three gyros, the second and third with a Gauss-Markov term (Tc 2 s and 10 s)."""
    return gj.NoiseParams(N=np.array([0.01, 0.015, 0.02]), K=np.array([1e-3, 2e-3, 1.5e-3]),
                          G=np.array([0.0, 0.05, 0.02]), Tc=np.array([np.inf, 2.0, 10.0]))


def _model(**kw):
    return gj.GyroArrayModel.from_noise(_params(), FS, q_omega=1e-2, **kw)


def test_markov_states_are_discretised_exactly():
    """State [b_1 b_2 b_3, g_2 g_3, omega]; Phi = exp(-dt / Tc) and the stationary variance
    G^2 (1 - exp(-2 dt / Tc)) per step for each g (the exact AR(1)); the biases' and the
    rate's random walks K^2 dt and q_omega dt; H = [I | S | 1]; the prior puts each g at its
    stationary variance G^2. Without `markov_states` the model is the N/K one."""
    m = _model()
    assert m.markov == (1, 2) and m.n_states == 6
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    g, tc = np.array([0.05, 0.02]), np.array([2.0, 10.0])
    np.testing.assert_allclose(np.diagonal(f), np.r_[1, 1, 1, np.exp(-DT / tc), 1], rtol=1e-13)
    np.testing.assert_allclose(np.diagonal(q)[3:5], g ** 2 * (1 - np.exp(-2 * DT / tc)),
                               rtol=1e-12)
    np.testing.assert_allclose(np.diagonal(q)[[0, 1, 2, 5]],
                               np.r_[np.array([1e-3, 2e-3, 1.5e-3]) ** 2, 1e-2] * DT, rtol=1e-12)
    assert np.count_nonzero(q - np.diag(np.diagonal(q))) == 0
    np.testing.assert_array_equal(h, [[1, 0, 0, 0, 0, 1], [0, 1, 0, 1, 0, 1],
                                      [0, 0, 1, 0, 1, 1]])
    np.testing.assert_allclose(np.diagonal(np.asarray(m.P0))[3:5], g ** 2)
    plain = _model(markov_states=False)
    assert plain.markov == () and plain.n_states == 4


def test_markov_states_from_a_fit_and_bad_input():
    """An AllanFit's G and Tc become a state only where the fit kept the term."""
    p = _params()
    fits = [types.SimpleNamespace(params=p.select(i), terms=terms, upper=p.select(i))
            for i, terms in enumerate([("N", "K"), ("N", "K", "G"), ("N", "K")])]
    m = gj.GyroArrayModel.from_noise(fits, FS, 1e-2)
    assert m.markov == (1,) and m.n_states == 5
    with pytest.raises(ValueError, match="gyro 1's Gauss-Markov term needs G >= 0"):
        gj.GyroArrayModel.from_noise(gj.NoiseParams(N=p.N, K=p.K, G=np.array([0, -1.0, 0]),
                                                    Tc=p.Tc), FS, 1e-2)
    with pytest.raises(ValueError, match="a finite Tc > 0"):
        gj.GyroArrayModel.from_noise(gj.NoiseParams(N=p.N, K=p.K, G=p.G), FS, 1e-2)
    with pytest.raises(ValueError, match=r"the state is \[b_1 .. b_3, g_2, g_3, omega\]"):
        _model(P0=np.eye(4))


def test_filter_with_markov_states_equals_an_independent_filter():
    """On a log drawn from the model itself: the rate to 1e-9 of its spread, each gyro's
    whole bias (b_i + g_i) to 1e-9 of theirs, the rate's variance to 1e-9 relative; the same
    through the sequential update of a stacked measurement and under fault detection's
    full recursion (no fault: the same filter)."""
    m = _model()
    z, states = m.simulate(0, 2000)
    xs, ps = numpy_kalman_filter(m, z)
    res = gj.kalman_filter(m, z, full=True)
    spread = np.std(xs[:, -1])
    assert np.max(np.abs(np.asarray(res.omega) - xs[:, -1])) < 1e-9 * spread
    whole = xs[:, :3] + xs[:, 3:5] @ np.asarray(m.discrete()[2])[:, 3:5].T
    assert np.max(np.abs(np.asarray(res.bias) - whole)) < 1e-9 * np.std(whole)
    np.testing.assert_allclose(res.omega_var, ps[:, -1, -1], rtol=1e-9)
    plain = gj.kalman_filter(m, z)
    np.testing.assert_allclose(plain.omega, res.omega, rtol=0, atol=1e-12 * spread)
    detect = gj.kalman_filter(m, z, fault_detection=True, p_false_alarm=1e-9)
    assert not np.asarray(detect.excluded).any()
    np.testing.assert_allclose(detect.omega, res.omega, rtol=0, atol=1e-12 * spread)


@pytest.mark.slow
def test_steady_state_with_markov_states_matches_the_recursion():
    """The converged gain (observable part from the DARE on [b + 1 omega, g], the rate's from
    its cross-covariance) against a numpy Riccati recursion run 80,000 steps; the growth of
    the rate's variance against the recursion's; the fixed-gain filter after its warm-up
    within 1e-6 of the full filter (whose gain is that far from its limit there); the reused
    converged gain (the default on a long log) within 1e-11 of the recursion run to the end."""
    m = _model()
    f, q, h, r = (np.asarray(a) for a in m.discrete())
    p = np.asarray(m.P0).copy()
    for _ in range(80_000):  # the numpy Riccati recursion: gain 1e-9, growth 2e-7 from the limit
        gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
        last = p[-1, -1]
        p = f @ (p - gain @ h @ p) @ f.T + q
        p = 0.5 * (p + p.T)
    growth = p[-1, -1] - last
    k = np.asarray(gj.steady_state_gain(m))
    assert np.max(np.abs(k - gain)) < 1e-8 * np.max(np.abs(gain))
    t = 80_000  # past the warm-up: the slowest observable mode (g against b) takes 56,700
    z, _ = m.simulate(3, t)
    full = gj.kalman_filter(m, z, full=True)
    ss = gj.kalman_filter(m, z, steady_state=True)
    np.testing.assert_allclose(np.diff(np.asarray(ss.omega_var))[-1], growth, rtol=1e-6)
    w = gj.settling_steps(m)
    assert w < t
    spread = np.std(np.asarray(full.omega))
    # the full filter's own gain is still 1e-6 from its limit where the warm-up ends
    assert np.max(np.abs(np.asarray(ss.omega) - np.asarray(full.omega))[w:]) < 1e-6 * spread
    t = 200_001  # the gain settles to 4e-15 at about 150,000 steps here
    z, _ = m.simulate(4, t)
    ref = gj.kalman_filter(m, z, converged_gain=False)
    res = gj.kalman_filter(m, z)
    spread = np.std(np.asarray(ref.omega))
    assert 0 < int(res.converged_at) < t
    assert np.max(np.abs(np.asarray(res.omega) - np.asarray(ref.omega))) < 1e-11 * spread
    assert np.max(np.abs(np.asarray(res.bias) - np.asarray(ref.bias))) < 1e-11 * spread


def test_simulated_markov_states_have_their_law():
    """`GyroArrayModel.simulate`'s g: stationary variance G^2 and lag-1 autocorrelation
    exp(-dt / Tc), each within 4 of its standard errors (an AR(1)'s variance estimate has
    relative s.e. sqrt(2 (1 + phi^2) / ((1 - phi^2) T)), its lag-1 coefficient
    sqrt((1 - phi^2) / T)); z = H x + v."""
    m = _model()
    t = 400_000
    z, x = m.simulate(11, t)
    for j, (g, tc) in enumerate([(0.05, 2.0), (0.02, 10.0)]):
        gj_ = x[:, 3 + j]
        phi = np.exp(-DT / tc)
        se_var = g ** 2 * np.sqrt(2 * (1 + phi ** 2) / ((1 - phi ** 2) * t))
        assert abs(np.var(gj_) - g ** 2) < 4 * se_var
        rho = np.corrcoef(gj_[:-1], gj_[1:])[0, 1]
        assert abs(rho - phi) < 4 * np.sqrt((1 - phi ** 2) / t)
    h = np.asarray(m.discrete()[2])
    resid = z - x @ h.T
    np.testing.assert_allclose(np.std(resid, axis=0), np.asarray(m.N) * np.sqrt(FS), rtol=0.01)


@pytest.mark.slow
def test_fault_detection_with_markov_states_excludes_a_stepped_gyro():
    """A bias step of 20 white-noise sd on one gyro of four is excluded within a few samples,
    with the Gauss-Markov states in the parity residual (S = H P H^T + R)."""
    p = gj.NoiseParams(N=np.full(4, 0.01), K=np.full(4, 1e-3), G=np.array([0.05, 0, 0.05, 0]),
                       Tc=np.array([5.0, np.inf, 5.0, np.inf]))
    m = gj.GyroArrayModel.from_noise(p, FS, 1e-2)
    z, _ = m.simulate(2, 6000)
    bad = gj.inject_fault(z, 2, 3000, "step", 20 * 0.01 * np.sqrt(FS))
    res = gj.kalman_filter(m, bad, fault_detection=True)
    excluded = np.asarray(res.excluded)
    assert excluded[3000:3020, 2].any() and not excluded[:3000].any()
    assert not excluded[:, [0, 1, 3]].any()


@pytest.mark.slow
def test_fusion_variants_carry_the_markov_states():
    """The weighted-measurement variant is the stacked update in information form, so with
    the Gauss-Markov states too it equals the filter to rounding; the track-to-track variant
    gives each local filter its own gyro's state (finite, and its biases each gyro's own)."""
    m = _model()
    z, _ = m.simulate(5, 1500)
    ref = gj.kalman_filter(m, z)
    weighted = gj.fuse(m, z, "weighted")
    spread = np.std(np.asarray(ref.omega))
    np.testing.assert_allclose(weighted.omega, ref.omega, rtol=0, atol=1e-8 * spread)
    np.testing.assert_allclose(weighted.bias, ref.bias, rtol=0, atol=1e-8 * spread)
    track = gj.fuse(m, z, "track")
    assert np.all(np.isfinite(np.asarray(track.omega))) and track.bias.shape == (1500, 3)
