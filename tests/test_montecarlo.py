import json
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
import gyrojax as gj
from fitting._montecarlo import (
    _padded_model,
    _stack,
    common_mode_exact,
    common_mode_rates,
    padded_filter,
    shared_gain_rates,
)
from gyrojax._kalman import _filter_scan

FS = 100.0
P = gj.NoiseParams(N=0.01, K=1e-3)


@pytest.mark.parametrize("rho", [0.0, 0.3, -0.2])
def test_padded_filter_equals_the_smaller_array(rho):
    """The padding that lets one compiled function cover every size is exact: an n_max-gyro
    model, masked down to n gyros, gives the n-gyro filter's rate (the correlated case goes
    through the block-diagonal whitening)."""
    n, n_max = 3, 5
    c = np.full((n, n), rho) + (1 - rho) * np.eye(n)
    small = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(n, 0.01), K=np.full(n, 1e-3)),
                                         FS, 1.0, corr_white=c, corr_rrw=c)
    big = _padded_model(n, np.full(n, 0.01), np.full(n, 1e-3), n_max, FS, 1.0, rho)
    z = np.random.default_rng(0).normal(size=(3000, n_max)) * 0.1
    mask = np.broadcast_to(np.arange(n_max) < n, z.shape)
    f, q, h, r = big.discrete()
    xs, pw = _filter_scan(f, q, h, r, big.x0, big.P0, z, mask, False, False, rho == 0.0)
    ref = gj.kalman_filter(small, z[:, :n])
    spread = np.std(np.asarray(ref.omega))
    np.testing.assert_allclose(np.asarray(xs[:, n_max]), np.asarray(ref.omega), rtol=0,
                               atol=1e-11 * spread)
    np.testing.assert_allclose(np.asarray(pw), np.asarray(ref.omega_var), rtol=1e-9)


def _rates(common, models, z, sizes, diagonal_r, block, at_rest=None):
    """The Monte-Carlo's filter of many runs: the exchangeable gyros' two-state reduction
    (`common`) or the shared-gain recursion over every gyro's bias."""
    if common:
        return common_mode_rates(models, z, sizes, block=block, at_rest=at_rest)
    return shared_gain_rates(models, z, sizes, diagonal_r, block=block, at_rest=at_rest)


@pytest.mark.parametrize("common, rho, rest", [
    (False, 0.0, 0), (False, 0.0, 1100), (False, 0.3, 0), (False, 0.3, 1100),
    (True, 0.0, 0), (True, 0.0, 1100), (True, 0.3, 1100), (True, -0.2, 0), (True, -0.2, 1100)])
def test_shared_gains_equal_the_filter_of_each_run(common, rho, rest):
    """`shared_gain_rates` (the covariance recursion once for all runs, a block of steps at a
    time, each size's mean over its own rows) and `common_mode_rates` (the two-state filter of
    the array mean) are the filter of each run and size: equal to `kalman_filter` on the
    unpadded array, run by run, to rounding (1e-11 of the rate's spread), over block joins and
    a part-filled last block, for several sizes at once, with R diagonal (rho = 0) and
    whitened (rho = 0.3, -0.2); with a zero-rate update over a rest that ends in the second
    block too. The padded columns are never read (NaN there changes nothing)."""
    sizes, n_max, runs, steps = (1, 3, 5), 5, 4, 2500
    models = [_padded_model(n, np.full(n, 0.01), np.full(n, 1e-3), n_max, FS, 1.0, rho)
              for n in sizes]
    assert all(common_mode_exact(m, n) for m, n in zip(models, sizes))
    z = np.random.default_rng(1).normal(size=(runs, steps, n_max)) * 0.1
    flags = np.arange(steps) < rest if rest else None
    out = np.asarray(_rates(common, _stack(models), z.transpose(1, 2, 0), sizes, rho == 0.0,
                            1024, flags))
    assert out.shape == (steps, len(sizes), runs)
    if rest:
        assert np.all(out[:rest] == 0.0) and np.all(out[rest:] != 0.0)
    for j, n in enumerate(sizes):
        c = np.full((n, n), rho) + (1 - rho) * np.eye(n)
        small = gj.GyroArrayModel.from_noise(
            gj.NoiseParams(N=np.full(n, 0.01), K=np.full(n, 1e-3)), FS, 1.0, corr_white=c,
            corr_rrw=c)
        for i in range(runs):
            ref = np.asarray(gj.kalman_filter(small, z[i, :, :n], at_rest=flags).omega)
            np.testing.assert_allclose(out[:, j, i], ref, rtol=0, atol=1e-11 * np.std(ref))
    one = _stack(models[:1])
    padding_nan = z[:, :, :1].transpose(1, 2, 0)
    padding_nan = np.concatenate([padding_nan, np.full((steps, n_max - 1, runs), np.nan)], 1)
    alone = np.asarray(_rates(common, one, padding_nan, (1,), rho == 0.0, 1024, flags))
    np.testing.assert_allclose(alone, out[:, :1], rtol=0, atol=1e-12 * np.std(out[:, 0]))


@pytest.mark.parametrize("rho, rest", [(0.0, 0), pytest.param(0.3, 1100,
                                                                marks=pytest.mark.slow)])
def test_shared_gains_with_gauss_markov_states_equal_the_filter_of_each_run(rho, rest):
    """With a Gauss-Markov bias state for every gyro (G 0.02, Tc 5 s: X = [b, g, omega]),
    `shared_gain_rates` is `kalman_filter` on each unpadded array with its states, run by
    run, to rounding (1e-11 of the rate's spread), with R diagonal and whitened, with a
    rest; the exchangeable-gyro reduction, which has no such state, is not chosen for it."""
    sizes, n_max, runs, steps = (1, 3, 5), 5, 3, 2500
    gm = (0.02, 5.0)
    models = [_padded_model(n, np.full(n, 0.01), np.full(n, 1e-3), n_max, FS, 1.0, rho, gm)
              for n in sizes]
    assert models[0].markov == tuple(range(n_max))
    assert not any(common_mode_exact(m, n) for m, n in zip(models, sizes))
    z = np.random.default_rng(4).normal(size=(runs, steps, n_max)) * 0.1
    flags = np.arange(steps) < rest if rest else None
    out = np.asarray(shared_gain_rates(_stack(models), z.transpose(1, 2, 0), sizes,
                                       rho == 0.0, 1024, flags))
    for j, n in enumerate(sizes):
        c = np.full((n, n), rho) + (1 - rho) * np.eye(n)
        small = gj.GyroArrayModel.from_noise(
            gj.NoiseParams(N=np.full(n, 0.01), K=np.full(n, 1e-3), G=np.full(n, gm[0]),
                           Tc=np.full(n, gm[1])), FS, 1.0, corr_white=c, corr_rrw=c)
        assert small.n_states == 2 * n + 1
        for i in range(runs):
            ref = np.asarray(gj.kalman_filter(small, z[i, :, :n], at_rest=flags).omega)
            np.testing.assert_allclose(out[:, j, i], ref, rtol=0, atol=1e-11 * np.std(ref))


@pytest.mark.parametrize("common", [False, True])
@pytest.mark.parametrize("steps, rest", [(0, 0), (1, 0), (3, 2), (4, 0), (5, 2), (9, 6)])
def test_shared_gains_at_the_block_boundaries(steps, rest, common):
    """The first step's mean starts from the prior, later ones from the last posterior, over
    whole blocks and a part-filled last one: every split of a short log into blocks of 4 (a
    last block only, of one step and of three, exactly one block, one and a bit, two and a
    bit) equals the padded filter run by run, to rounding, with and without a rest (a rest
    in a log shorter than a block used to fail at trace time). An empty log gives an empty
    result. The prior mean differs from gyro to gyro: the two-state reduction needs that only
    of the covariances (a bias difference's prior never reaches the rate)."""
    sizes, n_max, runs = (1, 2), 2, 3
    # a Gauss-Markov rate (F != I) and a nonzero prior mean, so that starting the first step
    # from F x0 instead of x0 is seen (with a random-walk rate F = I hides it)
    model = gj.GyroArrayModel.from_noise(
        gj.NoiseParams(N=np.full(n_max, 0.01), K=np.full(n_max, 1e-3)), FS, 1.0,
        omega_model="gauss_markov", tau_omega=5.0 / FS)
    model = eqx.tree_at(lambda m: m.x0, model, model.x0 + np.array([0.05, -0.02, 0.03]))
    assert common_mode_exact(model, 2)
    stacked = _stack([model] * len(sizes))  # uncorrelated: one padded model for every size
    z = np.random.default_rng(2).normal(size=(steps, n_max, runs)) * 0.1
    flags = np.arange(steps) < rest if rest else None
    out = np.asarray(_rates(common, stacked, z, sizes, True, 4, flags))
    assert out.shape == (steps, len(sizes), runs)
    masks = np.arange(n_max)[None, :] < np.asarray(sizes)[:, None]
    for j in range(len(sizes)):
        model = jax.tree.map(lambda a: a[j], stacked)
        for i in range(runs):
            ref = np.asarray(padded_filter(model, z[:, :, i], jnp.asarray(masks[j]), True,
                                           at_rest=flags))
            np.testing.assert_allclose(out[:, j, i], ref, rtol=0, atol=1e-13)


@pytest.mark.parametrize("common", [False, True])
def test_shared_gains_name_bad_sizes_and_flags(common):
    models = _stack([_padded_model(n, np.full(n, 0.01), np.full(n, 1e-3), 3, FS, 1.0, 0.0)
                     for n in (1, 3)])
    z = np.zeros((100, 3, 2))
    for sizes in ((1, 4), (1,), (0, 3)):
        with pytest.raises(ValueError, match="`sizes` must give one gyro count in 1..3"):
            _rates(common, models, z, sizes, True, 100)
    with pytest.raises(ValueError, match="`at_rest` must be a boolean array of shape"):
        _rates(common, models, z, (1, 3), True, 100, np.zeros(99, bool))
    with pytest.raises(ValueError, match="`block` must be a positive int"):
        _rates(common, models, z, (1, 3), True, 0)


def test_common_mode_sizes_in_any_order():
    """Each size's array mean is its own: sizes out of order and repeated give the rates of
    the sorted call (they once shared one running sum in the order given)."""
    sizes, n_max = (4, 1, 2, 2), 4
    models = {n: _padded_model(n, np.full(n, 0.01), np.full(n, 1e-3), n_max, FS, 1.0, 0.2)
              for n in set(sizes)}
    z = np.random.default_rng(4).normal(size=(300, n_max, 3)) * 0.1
    out = np.asarray(common_mode_rates(_stack([models[n] for n in sizes]), z, sizes))
    ref = np.asarray(shared_gain_rates(_stack([models[n] for n in sizes]), z, sizes, False))
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-11 * np.std(ref))


def test_common_mode_exact_tells_exchangeable_gyros():
    """The two-state reduction is exact only where the all-ones vector is an eigenvector of
    every bias block: identical gyros with an equicorrelation (any rho) pass, and so does a
    larger padded model's first n; one gyro's N or K 1% off, a correlation whose rows sum
    differently, a prior with unequal bias variances, or a bias prior correlated with the
    rate's for one gyro only, fail."""
    def model(n=3, arw=(0.01,) * 3, rrw=(1e-3,) * 3, corr=None, p0=None):
        return gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.array(arw), K=np.array(rrw)),
                                            FS, 1.0, corr_white=corr, corr_rrw=corr, P0=p0)

    assert common_mode_exact(model(), 3)
    assert common_mode_exact(model(corr=np.full((3, 3), -0.3) + 1.3 * np.eye(3)), 3)
    assert common_mode_exact(_padded_model(2, np.full(2, 0.01), np.full(2, 1e-3), 5, FS, 1.0,
                                           0.4), 2)
    assert not common_mode_exact(model(arw=(0.01, 0.0101, 0.01)), 3)
    assert not common_mode_exact(model(rrw=(1e-3, 1e-3, 1.01e-3)), 3)
    assert common_mode_exact(model(arw=(0.01, 0.01, 0.02)), 2)  # only the first two count
    uneven = np.array([[1.0, 0.3, 0.0], [0.3, 1.0, 0.3], [0.0, 0.3, 1.0]])
    assert not common_mode_exact(model(corr=uneven), 3)
    assert not common_mode_exact(model(p0=np.diag([100.0, 100.0, 90.0, 1e-6])), 3)
    p0 = np.diag([100.0, 100.0, 100.0, 1e-6])
    p0[0, 3] = p0[3, 0] = 1e-3
    assert not common_mode_exact(model(p0=p0), 3)
    p0[1, 3] = p0[3, 1] = p0[2, 3] = p0[3, 2] = 1e-3  # the same for every gyro: exact again
    assert common_mode_exact(model(p0=p0), 3)
    # an uneven cross term is measured against the size's own variances, not the padding's
    p0 = np.diag([100.0, 100.0, 1e14, 1e14, 1e14, 1e-6])
    p0[0, 5] = p0[5, 0] = 5e-3
    wide = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(5, 0.01), K=np.full(5, 1e-3)),
                                        FS, 1.0, P0=p0)
    assert not common_mode_exact(wide, 2)


def test_compiled_chunk_equals_the_filter_run_by_run():
    """`monte_carlo`'s compiled chunk (each run's draws, the two-state and the shared-gain
    filters for every size at their default blocks, the RMSEs) against `padded_filter` run by
    run and size by size on the same draws: the static outputs (runs, sizes, T) to rounding,
    over a part-filled last block, and both rate-table RMSEs."""
    import jax
    import jax.numpy as jnp

    from fitting._montecarlo import _make_chunk, padded_filter
    from gyrojax._simulate import _simulate, correlation_factor

    sizes, n_max, rho, n_static, rest = [1, 2, 3], 3, 0.3, 700, 50
    models = [_padded_model(n, np.full(n, 0.01), np.full(n, 1e-3), n_max, FS, 1.0, rho)
              for n in sizes]
    masks = np.arange(n_max)[None, :] < np.asarray(sizes)[:, None]
    lchol = correlation_factor(np.full((n_max, n_max), rho) + (1 - rho) * np.eye(n_max),
                               n_max, "rho")
    p_sim = jax.tree.map(lambda a: jnp.full(n_max, a), P.broadcast())
    truth = jnp.asarray(np.sin(np.arange(400) / 30.0))
    fs = jnp.asarray(FS)
    # the Allan-derived models through the two-state reduction, the "tuned" (the same) through
    # the shared-gain recursion
    chunk = _make_chunk(p_sim, fs, n_static, truth, lchol, lchol, False, False, rest, sizes,
                        tuned=True, common_mode=(True, False))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    out_static, ra, rt, rr = (np.asarray(a) for a in chunk(keys, _stack(models), _stack(models)))
    assert out_static.shape == (2, len(sizes), n_static)

    def rmse(e):
        return np.sqrt(np.mean(np.asarray(e)[rest:] ** 2))

    by_size = jax.jit(jax.vmap(lambda m, mr, x, flags: padded_filter(m, x, mr, False, flags),
                               in_axes=(0, 0, None, None)))
    table_rest = np.arange(truth.shape[0]) < rest  # the rate-table logs' zero-rate update
    for r, key in enumerate(keys):
        k_static, k_rate = jax.random.split(key)
        static = _simulate(k_static, p_sim, fs, n_static, lchol, lchol, False, 2)
        z = truth[:, None] + _simulate(k_rate, p_sim, fs, truth.shape[0], lchol, lchol, False, 2)
        assert rr[r] == pytest.approx(rmse(z[:, 0] - truth), rel=1e-12)
        ref_static = np.asarray(by_size(_stack(models), jnp.asarray(masks), static, None))
        ref_rate = np.asarray(by_size(_stack(models), jnp.asarray(masks), z, table_rest))
        for s in range(len(sizes)):
            np.testing.assert_allclose(out_static[r, s], ref_static[s], rtol=0,
                                       atol=1e-11 * np.std(ref_static[s]))
            assert ra[r, s] == pytest.approx(rmse(ref_rate[s] - truth), rel=1e-10)
            assert rt[r, s] == pytest.approx(rmse(ref_rate[s] - truth), rel=1e-10)


@pytest.mark.slow
def test_monte_carlo_simulates_the_gauss_markov_term():
    """A Gauss-Markov term of `params` is in the simulated logs (it was once dropped): one raw
    gyro's mean square error is N^2 fs + G^2 + the random walk's K^2 t at the scored samples'
    mean t (6 s: 6e-6). Tolerance: 25%, about 3.5 standard errors of the mean square over 16
    runs of 8 s scored at Tc 0.5 s (G^2's part: relative variance 2 Tc / T per run, 8.8% over
    the runs, 7% of the total; the white part's is far smaller); without the term it would be
    0.2 of the truth. The filters carry the states (`markov_states`), or not."""
    p = gj.NoiseParams(N=0.01, K=1e-3, G=0.2, Tc=0.5)
    for states in (True, False):
        res = fitting.monte_carlo(p, FS, sizes=(2,), runs=16, static_seconds=10.0,
                                  rate_seconds=10.0, markov_states=states)
        assert res.markov_states is states and res.to_json()["gauss_markov_states"] is states
    expected = 0.01 ** 2 * FS + 0.2 ** 2 + 1e-3 ** 2 * 6.0
    assert np.mean(res.rmse_raw ** 2) == pytest.approx(expected, rel=0.25)


@pytest.mark.slow  # statistical, 30 s
def test_monte_carlo_improvement_follows_fused_noise():
    """The fitted ARW of the fused static output improves with N as `fused_noise` says.

    Tolerance: 4 standard errors of the mean over the runs (the runs are independent), plus 2%
    of the prediction: `fused_noise` gives the output's asymptotic white floor, and at the
    fitted taus the filter's bias tracking still takes a little of it (measured 0.4-1.2% low
    with these N and K and 16 runs; 0.1% for the AM-GYRO V02 of the README's Monte-Carlo,
    whose K is far smaller)."""
    res = fitting.monte_carlo(P, FS, sizes=(2, 4), runs=6, static_seconds=200.0,
                              rate_seconds=8.0)
    assert res.sizes == (1, 2, 4)  # one gyro is always there: improvements are relative to it
    imp = res.improvement()
    assert np.all(np.isfinite(res.arw))
    tol = 4 * imp["arw_se"] + 0.02 * imp["arw_pred"]
    assert np.all(np.abs(imp["arw"] - imp["arw_pred"]) <= tol), (imp["arw"], imp["arw_pred"])
    np.testing.assert_allclose(imp["arw_pred"], np.sqrt([1, 2, 4]), rtol=1e-9)
    # rate table: the filter's q_omega (from the profile's increments) is large enough that
    # it follows the gyros sample by sample, so its error is the fused white noise and the
    # RMSE improves as the white floor does; with the zero-rate update over the rest no run
    # keeps an offset of its own (measured 1.436 +- 0.023 and 2.000 +- 0.036 here). The same
    # tolerance as the ARW's: 4 standard errors plus 2%.
    tol = 4 * imp["rmse_allan_se"] + 0.02 * imp["arw_pred"]
    assert np.all(np.abs(imp["rmse_allan"] - imp["arw_pred"]) <= tol), imp["rmse_allan"]
    assert np.all(np.isnan(res.rmse_tuned))  # no tuning asked
    doc = res.to_json()
    json.dumps(doc)
    assert doc["sizes"][1]["arw_predicted"]["unit"] == "u/sqrt(Hz)"
    assert "| 4 |" in res.table_markdown()


@pytest.mark.slow
def test_sharded_over_four_devices_equals_one_device_and_any_chunking():
    """The runs axis sharded over 4 (forced host) devices, one block of `chunk` runs each per
    call, gives the single-device result with the same `chunk` bit for bit: the same blocks
    (7 runs in blocks of 2, the last one padded and on the last device), compiled and fitted
    alike. Another chunking (3 runs per block, the last block padded)
    agrees to rounding in the filtered results (1e-12: XLA's CPU code rounds another batch
    shape differently) and to 1e-5 relative in the fitted ARWs: the vmapped fit of a batch
    of another size takes other solver paths through its two stages and stops elsewhere
    within its tolerance (measured 3.5e-6), a thousandth of the estimate's own standard
    error."""
    script = textwrap.dedent("""
        import json, sys
        import jax, numpy as np
        import gyrojax as gj, fitting
        assert len(jax.devices()) == 4, jax.devices()
        p = gj.NoiseParams(N=0.01, K=1e-3)
        kw = dict(sizes=(2,), runs=7, static_seconds=40.0, rate_seconds=4.0)
        one = fitting.monte_carlo(p, 100.0, devices=jax.devices()[:1], chunk=2, **kw)
        four = fitting.monte_carlo(p, 100.0, chunk=2, **kw)
        other = fitting.monte_carlo(p, 100.0, devices=jax.devices()[:1], chunk=3, **kw)
        assert four.n_devices == 4 and one.n_devices == 1
        assert json.dumps(one.to_json()) == json.dumps(four.to_json())
        for name in ("rmse_allan", "rmse_raw", "arw", "rrw"):
            np.testing.assert_array_equal(getattr(one, name), getattr(four, name), name)
        for name, rtol in (("rmse_allan", 1e-12), ("rmse_raw", 1e-12), ("arw", 1e-5)):
            a, b = getattr(one, name), getattr(other, name)
            assert np.allclose(a, b, rtol=rtol, atol=0, equal_nan=True), (
                name, np.nanmax(np.abs(a / b - 1)))
        print("ok")
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-3000:]


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="one gyro"):
        fitting.monte_carlo(gj.NoiseParams(N=[0.01, 0.01], K=[1e-3, 1e-3]), FS)
    with pytest.raises(ValueError, match="positive definite"):
        fitting.monte_carlo(P, FS, sizes=(1, 16), rho=-0.1)
    with pytest.raises(ValueError, match="runs"):
        fitting.monte_carlo(P, FS, runs=0)
    with pytest.raises(ValueError, match="sizes"):
        fitting.monte_carlo(P, FS, sizes=(0, 2))
    with pytest.raises(ValueError, match="rest_seconds"):
        fitting.monte_carlo(P, FS, rate_seconds=1.0, rest_seconds=2.0)
    with pytest.raises(ValueError, match="K > 0"):
        fitting.monte_carlo(gj.NoiseParams(N=0.01), FS)
    cases = [
        (dict(tune_seconds=float("nan")), "`tune_seconds` must be a number >= 0"),
        (dict(tune_seconds=-1.0), "`tune_seconds` must be a number >= 0"),
        (dict(tune_seconds=1.0), "`tune_seconds` .* must be longer than `rest_seconds`"),
        (dict(static_seconds=1e-9), "`static_seconds` .* must give at least 1000 samples"),
        (dict(devices=[]), "`devices` is empty"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            fitting.monte_carlo(P, FS, **kwargs)
    with pytest.raises(TypeError, match="`rho` must be one number"):
        fitting.monte_carlo(P, FS, rho=[0.0, 0.3])
    with pytest.raises(TypeError, match="`q_omega` must be a positive PSD"):
        fitting.monte_carlo(P, FS, "auto")
    for field in ("Q", "R", "B"):
        with pytest.raises(ValueError, match=f"`params.{field}` must be finite"):
            fitting.monte_carlo(gj.NoiseParams(N=0.01, K=1e-3, **{field: np.nan}), FS)
