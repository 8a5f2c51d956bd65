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
    w = jnp.ones(len(omega), bool)
    flags = jnp.arange(len(omega)) < 300 if rest else None

    def loss(th, which):
        err, nll = _loss_parts(_with_theta(model, th), jnp.asarray(z), jnp.asarray(omega), w,
                               chunk, structured, flags)
        return jnp.sum(err * err) if which == 0 else jnp.sum(nll)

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
def test_tracking_tuning_needs_a_rest_to_identify_the_ratios():
    """Tracking error fixes ratios only (N_1 is held). On a log without a rest the common mode
    of the biases is never observed, and its error swamps what the parameters change: from a
    start 3-10x off, every ratio is reported not identified and the start's values are kept
    (the chosen candidate holds them all). With 20 s at rest at the start (`at_rest`, and the
    loss's burn-in) the same model's log identifies q_omega / N_1^2 and N_2^2 / N_1^2, and
    they come out within 15% of the truth (the issue's floor; their s.e. of ln is about 0.02
    at this length, and K, not identified, is held at its 10x-off start, which biases them
    by a few percent: `benchmarks/RESULTS.md`)."""
    true, z, omega = _simulated(30_000, seed=2)
    start = gj.GyroArrayModel.from_noise(
        gj.NoiseParams(N=np.asarray(true.N) * np.array([1.0, 3.0]), K=np.asarray(true.K) * 10),
        FS, q_omega=1e-2)
    res = tune_filter(start, z, omega, loss="tracking", burn_in=500)
    assert not res.identifiable["N_1"]  # held: the scale
    assert float(res.model.N[0]) == pytest.approx(float(start.N[0]), rel=1e-12)
    assert not any(res.identifiable.values())
    # held by a prior of weight HOLD_WEIGHT against the loss's pull: within 1% of the start
    # (measured 0.3%), against the 3-10x it started off
    np.testing.assert_allclose(np.r_[res.model.N, res.model.K, res.model.q_omega],
                               np.r_[start.N, start.K, start.q_omega], rtol=1e-2)

    rest = np.arange(30_000) < 2000
    zr, states = true.simulate(2, 30_000)
    w = states[:, -1]
    table = np.where(rest, 0.0, w - w[2000])
    res = tune_filter(start, zr - w[:, None] + table[:, None], table, at_rest=rest,
                      burn_in=2000)
    n1 = float(true.N[0])
    for label, want in (("q_omega / N_1^2", float(true.q_omega) / n1**2),
                        ("N_2^2 / N_1^2", float(true.N[1]) ** 2 / n1**2)):
        name = "q_omega" if label.startswith("q") else "N_2"
        assert res.identifiable[name], (label, res.stderr_log)
        assert abs(np.log(res.ratios[label]["tuned"] / want)) < np.log(1.15), (label, res.ratios)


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
        (dict(validation_every=1), ValueError, "`validation_every` must be 0 .* or an int >= 2"),
        (dict(validation_every=-3), ValueError, "`validation_every` must be 0"),
        (dict(noise_logs=1), ValueError, "`noise_logs` must be 0 or a number of logs >= 2"),
        (dict(bootstrap=1), ValueError, "`bootstrap` must be 0 or a number of refits >= 2"),
        (dict(bootstrap=2.5), TypeError, "`bootstrap` must be 0 or a number of refits"),
        (dict(block_seconds=0.0), ValueError, "`block_seconds` must be a positive duration"),
    ]
    for kwargs, exc, match in cases:
        with pytest.raises(exc, match=match):
            tune_filter(model, z, omega, **kwargs)


def test_structured_rows_match_whitened_rows():
    """The two forms of the update (H = [I | 1] with R's diagonal, and whitened dense rows)
    are one filter: both loss parts agree sample by sample to rounding (1e-10 of each part's
    largest magnitude: a rate error near 0 has no relative precision)."""
    import jax.numpy as jnp

    model, z, omega = _simulated(1000, seed=3)
    w = jnp.ones(len(omega), bool)
    a = _loss_parts(model, jnp.asarray(z), jnp.asarray(omega), w, 40, False)
    b = _loss_parts(model, jnp.asarray(z), jnp.asarray(omega), w, 40, True)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=0,
                                   atol=1e-10 * float(np.abs(x).max()))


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


@pytest.mark.parametrize("loss", ["tracking", "nll", "combined"])
def test_scores_are_the_blocks_shares_differentiated(loss):
    """The block scores from the one forward pass (per sample 2 e de for tracking, dl for
    the NLL, summed per block) equal the block shares differentiated directly (jacfwd of
    the shares) to rounding (1e-9 relative), and the expected Hessian (Gauss-Newton, outer
    products of the NLL's scores) is symmetric positive definite."""
    import jax
    import jax.numpy as jnp

    from fitting import _tune as tu

    true, z, omega = _simulated(3000, seed=4)
    logs = tu._prepare(true, z, omega, 200, needs_truth=True, what="tracking")
    blocks = tu._cut_blocks(logs, 200, 200, 3)
    free = (loss != "tracking", True, True, True, True)
    problem = tu._Problem(true, logs, blocks, jnp.float64(2.5), jnp.float64(0.7), loss, True,
                          free)
    w = jnp.asarray(~blocks.validation, jnp.float64)
    phi = problem.phi0() + 0.2
    g, hess = tu._scores(problem, phi, w)
    want = jax.jacfwd(lambda p: problem.parts(problem.sums(p), w))(phi)
    np.testing.assert_allclose(np.asarray(g), np.asarray(want), rtol=1e-9,
                               atol=1e-9 * float(np.abs(want).max()))
    hess = np.asarray(hess)
    np.testing.assert_allclose(hess, hess.T, rtol=1e-12)
    assert np.linalg.eigvalsh(hess).min() > 0


def test_long_run_covariance_against_its_definition():
    """`_long_run_cov` against the Bartlett-window sum written out: lags within one log only
    (a block of the next log is not its neighbour), and the sample covariance of one row for
    independent rows."""
    from fitting._tune import _long_run_cov

    rng = np.random.default_rng(0)
    x = rng.normal(size=(14, 2))
    log_of = np.array([0] * 8 + [1] * 6)
    c = x - x.mean(0)
    m = int(np.floor(4 * (14 / 100) ** (2 / 9)))
    want = c.T @ c
    for lag in range(1, m + 1):
        for t in range(lag, 14):
            if log_of[t] == log_of[t - lag]:
                g = np.outer(c[t], c[t - lag])
                want += (1 - lag / (m + 1)) * (g + g.T)
    want *= 14 / 13
    np.testing.assert_allclose(_long_run_cov(x, log_of), want, rtol=1e-12)
    np.testing.assert_allclose(_long_run_cov(x, None), np.cov(x.T), rtol=1e-12)


def test_several_logs_are_one_loss():
    """Logs given as a list (of different lengths) and the losses of each: `filter_losses`
    over the list is the sample-weighted mean of the logs' own; an (L, T, N) array and a
    list of the same logs give the same tuning, bit for bit."""
    true, z1, o1 = _simulated(900, seed=5)
    _, z2, o2 = _simulated(600, seed=6)
    a = fitting.filter_losses(true, z1, o1, burn_in=100)
    b = fitting.filter_losses(true, z2, o2, burn_in=100)
    both = fitting.filter_losses(true, [z1, z2], [o1, o2], burn_in=100)
    assert both["tracking"] == pytest.approx((800 * a["tracking"] + 500 * b["tracking"]) / 1300,
                                             rel=1e-12)
    assert both["nll"] == pytest.approx((900 * a["nll"] + 600 * b["nll"]) / 1500, rel=1e-12)
    assert np.isnan(fitting.filter_losses(true, [z1, z2], [None, None])["tracking"])
    _, z3, o3 = _simulated(900, seed=7)
    kw = dict(burn_in=100, max_steps=5, noise_logs=2)
    r1 = tune_filter(true, [z1, z3], [o1, o3], **kw)
    r2 = tune_filter(true, np.stack([z1, z3]), np.stack([o1, o3]), **kw)
    np.testing.assert_array_equal(np.asarray(r1.loss_history), np.asarray(r2.loss_history))
    assert r1.blocks["logs"] == 2 and r1.blocks["n"] >= 12
    with pytest.raises(ValueError, match=r"\(log 1\)"):
        tune_filter(true, [z1, z3[:, :1]], [o1, o3], **kw)
    with pytest.raises(ValueError, match="`omega_true` has 1 entries for 2 logs"):
        tune_filter(true, [z1, z3], [o1], **kw)


def test_validation_and_identifiability_in_the_result():
    """On a short log from the true model (a start the data cannot improve on beyond their
    noise): every candidate's held-out loss and its standard error are reported, the chosen
    one is within one standard error of the best eligible one, and no candidate less
    conservative than the chosen one was needed; the intervals contain the tuned values; the
    JSON carries the validation and the blocks."""
    true, z, omega = _simulated(6000, seed=8)
    res = tune_filter(true, z, omega, burn_in=300, max_steps=30)
    rows = res.validation
    assert rows[0]["name"] == "start" and rows[-1]["name"].startswith("tuned")
    best = min(r["validation_loss"] for r in rows if r["eligible"])
    chosen = [r for r in rows if r["chosen"]]
    assert len(chosen) == 1 and chosen[0]["name"] == res.chosen and chosen[0]["eligible"]
    assert chosen[0]["validation_loss"] - best <= chosen[0]["validation_se"]
    first = next(i for i, r in enumerate(rows) if r["within_noise"] and r["eligible"])
    assert rows[first]["chosen"]
    # the optimum that moves a parameter the log does not identify is not eligible
    assert rows[-1]["eligible"] == all(res.identifiable[k] for k in res.names if k != "N_1")
    assert res.validation_history.shape == res.loss_history.shape
    for name, (lo, hi) in res.intervals.items():
        value = float(np.r_[res.model.N, res.model.K, res.model.q_omega][res.names.index(name)])
        assert lo <= value <= hi, name
    doc = res.to_json("deg/s")
    assert doc["validation"]["chosen"] == res.chosen
    assert len(doc["validation"]["candidates"]) == len(rows)
    assert doc["blocks"]["validation"] >= 2 and doc["bootstrap"] is None
    assert "held-out loss" in res.validation_table()


def test_a_rested_rate_walks_on_from_zero():
    """The NLL's simulated logs hold the rate at 0 over a rest and let it walk on from 0 with
    the same steps (no jump at the rest's end): against a loop written out."""
    from fitting._tune._noise import _rested

    rng = np.random.default_rng(1)
    rate = np.cumsum(rng.normal(size=40))
    rest = np.zeros(40, bool)
    rest[5:9] = rest[20:22] = True
    want = rate.copy()
    for t in range(40):
        if rest[t]:
            want[t] = 0.0
        elif t > 0 and (rest[:t]).any():
            want[t] = want[t - 1] + rate[t] - rate[t - 1]
    np.testing.assert_allclose(_rested(rate, rest), want, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_the_combined_loss_with_a_gauss_markov_state_and_a_bootstrap():
    """End to end on a model with a Gauss-Markov state (dense rows): the combined loss
    without validation (the last eligible candidate kept), a two-refit bootstrap; and a log
    written as a list of rows is one log."""
    p = gj.NoiseParams(N=np.array([0.01, 0.02]), K=np.array([1e-3, 2e-3]),
                       G=np.array([0.0, 0.05]), Tc=np.array([np.inf, 1.0]))
    model = gj.GyroArrayModel.from_noise(p, FS, q_omega=0.1)
    z, states = model.simulate(9, 2400)
    res = tune_filter(model, z, states[:, -1], loss="combined", validation_every=0,
                      bootstrap=2, noise_logs=2, max_steps=10)
    assert res.blocks["validation"] == 0
    last = max(i for i, r in enumerate(res.validation) if r["eligible"])
    assert [r["chosen"] for r in res.validation] == [i == last
                                                     for i in range(len(res.validation))]
    assert res.bootstrap["replicates"] == 2 and set(res.bootstrap["params"]) == set(
        res.intervals)
    doc = res.to_json("deg/s")
    assert doc["bootstrap"]["replicates"] == 2
    assert "bootstrap 95%" in res.comparison("deg/s")
    one = fitting.filter_losses(model, z[:300].tolist(), states[:300, -1].tolist())
    assert one == fitting.filter_losses(model, z[:300], states[:300, -1])
