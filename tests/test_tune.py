"""Learned tuning through the filter: gradients against finite differences, and recovery of the
identifiable quantities from logs simulated from the filter's own model."""

import numpy as np
import pytest

import fitting
import gyrojax as gj
from fitting import tune_filter
from fitting._tune import _loss_parts, _with_theta

FS = 100.0


def _simulated(t, seed=0, q_omega=1e-1):
    p = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]))
    true = gj.GyroArrayModel.from_noise(p, FS, q_omega=q_omega)
    rng = np.random.default_rng(seed)
    f, q, h, r = (np.asarray(a) for a in true.discrete())
    x = np.cumsum(rng.multivariate_normal(np.zeros(3), q, size=t), 0)
    x[:, :2] += rng.normal(0, 0.5, 2)
    z = x @ h.T + rng.multivariate_normal(np.zeros(2), r, size=t)
    return true, z, x[:, 2]


@pytest.mark.parametrize("structured, rest", [(False, False), (True, False), (True, True)])
def test_gradients_match_finite_differences(structured, rest):
    """Reverse mode through the checkpointed scan against central differences in float64:
    relative 1e-5 (the differences' own truncation error at step 1e-5 is ~1e-10), for the
    whitened dense rows and for the structured H = [I | 1] rows, and through the zero-rate
    update of a rest period."""
    import jax
    import jax.numpy as jnp

    model, z, omega = _simulated(2500)
    chunk = 50
    theta = jnp.log(jnp.r_[model.N, model.K, model.q_omega]) + 0.3
    w = jnp.ones(len(omega))
    flags = jnp.arange(len(omega)) < 300 if rest else None

    def loss(th, which):
        sq, nll = _loss_parts(_with_theta(model, th), jnp.asarray(z), jnp.asarray(omega), w,
                              chunk, structured, flags)
        return sq if which == 0 else nll

    for which in (0, 1):
        g = np.asarray(jax.grad(loss)(theta, which))
        h = 1e-5
        fd = np.array([(loss(theta.at[i].add(h), which) - loss(theta.at[i].add(-h), which))
                       / (2 * h) for i in range(len(theta))])
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())


def test_nll_tuning_recovers_the_model_it_was_simulated_from():
    """Started 3-10x off, the innovation likelihood recovers the absolute N_i and q_omega
    within 4 of its reported standard errors; K, which 2 x 10^4 steps barely see, must come out
    either within 4 standard errors or flagged as not identified."""
    true, z, _ = _simulated(20_000, seed=1)
    start = gj.GyroArrayModel.from_noise(
        gj.NoiseParams(N=np.asarray(true.N) * np.array([1 / 3, 3.0]),
                       K=np.asarray(true.K) * 10), FS, q_omega=1e-2)
    res = tune_filter(start, z, loss="nll")
    assert res.status == "success" and isinstance(res.model, gj.GyroArrayModel)
    assert res.history is res.loss_history and res.history.shape[0] > 1
    tuned = np.r_[res.model.N, res.model.K, res.model.q_omega]
    truth = np.r_[true.N, true.K, true.q_omega]
    for name, a, b in zip(res.names, tuned, truth):
        se = res.stderr_log[name]
        if name.startswith("K") and not res.identifiable[name]:
            continue
        assert res.identifiable[name], name
        assert abs(np.log(a / b)) < 4 * se, (name, a, b, se)


@pytest.mark.slow
def test_tracking_tuning_moves_the_identifiable_ratios_towards_the_truth():
    """Tracking error fixes ratios only (N_1 is held). From a start 3-10x off, the tuned
    q_omega / N_1^2 and N_2^2 / N_1^2 are closer to the truth than the start, and the loss
    falls. (No standard error is claimed for tracking; see `fitting._tune`.)"""
    true, z, omega = _simulated(30_000, seed=2)
    start = gj.GyroArrayModel.from_noise(
        gj.NoiseParams(N=np.asarray(true.N) * np.array([1.0, 3.0]), K=np.asarray(true.K) * 10),
        FS, q_omega=1e-2)
    res = tune_filter(start, z, omega, loss="tracking", burn_in=500)
    assert not res.identifiable["N_1"]  # held: the scale
    assert float(res.model.N[0]) == pytest.approx(float(start.N[0]), rel=1e-12)
    assert res.loss_history[-1] < 0.9 * res.loss_history[0]
    n1 = float(true.N[0])
    for label, want in (("q_omega / N_1^2", float(true.q_omega) / n1**2),
                        ("N_2^2 / N_1^2", float(true.N[1]) ** 2 / n1**2)):
        r = res.ratios[label]
        assert abs(np.log(r["tuned"] / want)) < abs(np.log(r["start"] / want)), (label, r)


def test_bad_input():
    model, z, omega = _simulated(200)
    with pytest.raises(ValueError, match="omega_true"):
        tune_filter(model, z, loss="tracking")
    with pytest.raises(ValueError, match="loss"):
        tune_filter(model, z, omega, loss="mse")
    with pytest.raises(ValueError, match="200 finite values"):
        tune_filter(model, z, omega[:10])
    cases = [
        (dict(rtol=-1.0), ValueError, "`rtol` must be a positive tolerance"),
        (dict(atol=float("nan")), ValueError, "`atol` must be a positive tolerance"),
        (dict(max_steps=0), ValueError, "`max_steps` must be a positive int"),
        (dict(loss="combined", combined_weight=float("nan")), ValueError, "`combined_weight`"),
        (dict(burn_in=10.5), TypeError, "`burn_in` must be a number of samples"),
        (dict(burn_in="2s"), TypeError, "`burn_in` must be a number of samples"),
        (dict(burn_in=200), ValueError, r"`burn_in` must be a number of samples in \[0, 200\)"),
        (dict(at_rest=np.ones(20, bool)), ValueError, r"`at_rest` must be a boolean array of "
                                                      r"shape \(200,\)"),
    ]
    for kwargs, exc, match in cases:
        with pytest.raises(exc, match=match):
            tune_filter(model, z, omega, **kwargs)


def test_structured_rows_match_whitened_rows():
    """The two forms of the update (H = [I | 1] with R's diagonal, and whitened dense rows)
    are one filter: both loss parts agree to rounding (1e-10 relative)."""
    import jax.numpy as jnp

    model, z, omega = _simulated(1000, seed=3)
    w = jnp.ones(len(omega))
    a = _loss_parts(model, jnp.asarray(z), jnp.asarray(omega), w, 40, False)
    b = _loss_parts(model, jnp.asarray(z), jnp.asarray(omega), w, 40, True)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10)


@pytest.mark.parametrize("rest, markov", [(False, False), (True, False), (False, True)])
def test_filter_losses_match_kalman_filter(rest, markov):
    """`filter_losses` against a direct evaluation: the tracking MSE from `kalman_filter`'s
    rate, the NLL from the innovations of a plain numpy filter on the same matrices; with a
    rest period, that filter conditions on omega = 0 there after each update (the NLL of the
    gyros given the rest); with a Gauss-Markov state on the second gyro (dense H rows)."""
    rng = np.random.default_rng(3)
    p = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]),
                       **({"G": np.array([0.0, 0.05]), "Tc": np.array([np.inf, 1.0])}
                          if markov else {}))
    model = gj.GyroArrayModel.from_noise(p, 100.0, q_omega=0.5)
    t = 500
    truth = np.cumsum(rng.normal(0, 0.07, t))
    flags = np.arange(t) < (80 if rest else 0)
    truth = np.where(flags, 0.0, truth)
    z = truth[:, None] + rng.normal(0, 0.1, (t, 2))
    at_rest = flags if rest else None
    got = fitting.filter_losses(model, z, truth, burn_in=50, at_rest=at_rest)
    omega = np.asarray(gj.kalman_filter(model, z, at_rest=at_rest).omega)
    np.testing.assert_allclose(got["tracking"], np.mean((omega - truth)[50:] ** 2), rtol=1e-10)
    f, q, h, r = (np.asarray(a) for a in model.discrete())
    x, pc, nll = np.asarray(model.x0), np.asarray(model.P0), 0.0
    for zk, still in zip(z, flags):
        s = h @ pc @ h.T + r
        e = zk - h @ x
        nll += np.linalg.slogdet(s)[1] + e @ np.linalg.solve(s, e)
        k = pc @ h.T @ np.linalg.inv(s)
        x, pc = x + k @ e, (np.eye(len(x)) - k @ h) @ pc
        if still:  # condition on the rate's entry (the last) being 0
            g = pc[:, -1] / pc[-1, -1]
            x, pc = x - g * x[-1], pc - np.outer(g, pc[-1])
        x, pc = f @ x, f @ pc @ f.T + q
    np.testing.assert_allclose(got["nll"], nll / t, rtol=1e-9)
    assert np.isnan(fitting.filter_losses(model, z)["tracking"])
