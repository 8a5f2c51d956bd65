"""Fault detection and exclusion in the array filter (`gyrojax._faults`)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import gyrojax as gj
from gyrojax import _faults

FS, N_WHITE, K_RRW, Q_OMEGA = 100.0, 0.02, 2e-3, 4.0


def _model(n):
    return gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(n, N_WHITE),
                                                       K=np.full(n, K_RRW)),
                                        FS, Q_OMEGA, bias_sd=0.5, omega_sd=1.0)


def test_thresholds_follow_their_distributions():
    """The outlier threshold is the normal quantile p / 6 (scipy); the CUSUM's is where
    Siegmund's run length is 6 / p, and that run length matches a simulated CUSUM's within
    8% at 600 samples (Siegmund's approximation is within a few % at k = 0.5; 2000 runs give
    the mean to 2.2%); the variance statistic's bounds are its saddlepoint quantiles."""
    p = 1e-6
    t = _faults.FaultTests.for_rate(p)
    assert t.outlier == pytest.approx(stats.norm.isf(p / 6), rel=1e-9)
    assert _faults.siegmund_arl(t.cusum, -_faults.CUSUM_SHIFT) == pytest.approx(6 / p,
                                                                                rel=1e-6)
    # the variance statistic's bounds against its own simulated law at p 1e-3: exceeded
    # 1 / (p / 6) as often as asked, within 35% (4e6 samples give about 670 exceedances in
    # runs of some tens: a spread of about 15%); a gamma law of its mean and variance, the
    # first try, was 1.7x above and 0.45x below
    from scipy.signal import lfilter

    lam = _faults.EWMA_WEIGHT
    chi2 = np.random.default_rng(5).standard_normal(4_000_000) ** 2
    power = lfilter([lam], [1, -(1 - lam)], chi2, zi=[1 - lam])[0][5000:]
    t3 = _faults.FaultTests.for_rate(1e-3)
    assert np.mean(power > t3.high) / (1e-3 / 6) == pytest.approx(1.0, abs=0.35)
    assert np.mean(power < t3.low) / (1e-3 / 6) == pytest.approx(1.0, abs=0.35)
    h = _faults.cusum_threshold(600.0)
    rng = np.random.default_rng(0)
    runs, s, length = 2000, np.zeros(2000), np.zeros(2000)
    alive = np.ones(runs, bool)
    for k in range(1, 20_000):
        s = np.where(alive, np.maximum(s + rng.standard_normal(runs) - _faults.CUSUM_SHIFT,
                                       0.0), s)
        stop = alive & (s > h)
        length[stop] = k
        alive &= ~stop
        if not alive.any():
            break
    assert np.mean(length) == pytest.approx(600.0, rel=0.08)


def test_parity_residuals_match_their_definition():
    """u_i = (e_i - mean of the other reference gyros' e) / its standard deviation under S,
    the O(N^2) form against the explicit averaging matrix, for any reference set."""
    rng = np.random.default_rng(1)
    n = 6
    a = rng.standard_normal((n, n))
    s = a @ a.T + n * np.eye(n)
    e = rng.standard_normal(n)
    for ref in (np.ones(n, bool), np.array([1, 1, 0, 1, 0, 1], bool),
                np.array([0, 1, 0, 0, 0, 0], bool)):
        u, ok = (np.asarray(v) for v in _faults.parity(e, s, ref))
        for i in range(n):
            w = ref.astype(float)
            w[i] = 0.0
            if not w.sum():
                assert not ok[i] and u[i] == 0.0
                continue
            c = -w / w.sum()
            c[i] = 1.0
            assert ok[i]
            assert u[i] == pytest.approx(c @ e / np.sqrt(c @ s @ c), rel=1e-12)


def test_healthy_gyros_are_excluded_at_the_rate_asked_for():
    """On a log drawn from the filter's own model (4 gyros, 60,000 samples) with p 1e-3, the
    exclusions that start per sample of a gyro that was healthy and testable are within 2x of
    p (the floor): the outlier test's third exactly, the CUSUM's by Siegmund's run length,
    and the variance statistic's fewer, as its exceedances come in runs (about 0.6-0.7 p
    overall; 150 expected events: a Poisson spread of 8%)."""
    p, n, t_len = 1e-3, 4, 60_000
    z, _ = _model(n).simulate(2, t_len)
    r = gj.kalman_filter(_model(n), z, fault_detection=True, p_false_alarm=p)
    excluded = np.asarray(r.excluded)
    starts = np.sum(np.asarray(r.fault_started) > 0)
    healthy_samples = np.sum(~np.vstack([np.zeros((1, n), bool), excluded[:-1]]))
    rate = starts / healthy_samples
    assert p / 2 < rate < 2 * p, rate
    # at this p two gyros are sometimes out at once; the two left are then flagged together
    valid = np.asarray(r.valid)
    assert np.all(np.isfinite(np.asarray(r.omega)[valid])) and valid.mean() > 0.99


_FAULTS = {"step": (0.3, None), "ramp": (0.02, None), "stuck": (0.0, None),
           "noise": (10 * N_WHITE * np.sqrt(FS), 2000), "nan": (0.0, 300)}  # (size, length)


@pytest.mark.parametrize(("kind", "found", "within"), [
    ("step", {"outlier", "drift"}, 100),
    ("ramp", {"drift"}, 3000),
    ("stuck", {"drift", "stuck"}, 1000),
    ("noise", {"noise", "outlier"}, 50),
    ("nan", {"nonfinite"}, 0),
])
def test_each_kind_of_fault_is_found_on_its_gyro(kind, found, within):
    """Four gyros on a moving rate with a rest first (`at_rest`), a fault on gyro 2 from
    sample 10,000: the first event after it is on gyro 2, of the kind expected, within the
    delay given (a step of 0.3 u is 1.3 standard deviations of its residual, 0.23 u here:
    the CUSUM's ground); no other gyro is left out for more than its
    re-admission time; the fused rate after it is within 10% (RMSE) of a filter given only the
    healthy gyros (the floor), and NaN samples never reach it."""
    n, t_len, at, gyro = 4, 20_000, 10_000, 2
    rest = np.arange(t_len) < 1000
    omega = np.where(rest, 0.0, 20 * np.sin(2 * np.pi * np.arange(t_len) / FS / 8))
    z, x = _model(n).simulate(4, t_len, omega=omega)
    size, length = _FAULTS[kind]
    bad = gj.inject_fault(z, gyro, at, kind, size, length=length, fs=FS, seed=3)
    r = gj.kalman_filter(_model(n), bad, fault_detection=True, at_rest=rest)
    events = r.faults()
    after = [ev for ev in events if ev["start"] >= at]
    assert after and after[0]["gyro"] == gyro and after[0]["kind"] in found, events
    assert after[0]["start"] - at <= within, events
    others = [ev for ev in events if ev["gyro"] != gyro]
    assert all(ev["end"] - ev["start"] <= _faults.READMIT_AFTER + 50 for ev in others), events
    healthy = [j for j in range(n) if j != gyro]
    ref = gj.kalman_filter(_model(n - 1), z[:, healthy], at_rest=rest)
    err = lambda w: np.sqrt(np.mean((np.asarray(w)[at:] - omega[at:]) ** 2))  # noqa: E731
    assert np.all(np.isfinite(np.asarray(r.omega)))
    assert err(r.omega) <= 1.10 * err(ref.omega), (err(r.omega), err(ref.omega))


def test_the_converged_gain_gives_the_full_recursions_results():
    """On a log with every gyro (60,000 samples, so the gain converges after about 15,000),
    a noise burst (excluded, then admitted again: the gain settles anew) and a later step
    (a fixed-gain chunk run again with the full step): the exclusions are the full
    recursion's exactly, the fused rate and its variance to rounding."""
    model = _model(4)
    z, _ = model.simulate(12, 60_000)
    z = gj.inject_fault(z, 1, 24_000, "noise", 2.0, length=500, seed=2)
    z = gj.inject_fault(z, 3, 50_000, "step", 0.5)
    fast = gj.kalman_filter(model, z, fault_detection=True)
    full = gj.kalman_filter(model, z, fault_detection=True, converged_gain=False)
    assert np.array_equal(np.asarray(fast.excluded), np.asarray(full.excluded))
    assert np.array_equal(np.asarray(fast.fault_started), np.asarray(full.fault_started))
    assert [ev["gyro"] for ev in full.faults()] == [1, 3]
    np.testing.assert_allclose(fast.omega, full.omega, rtol=0,
                               atol=1e-12 * float(np.std(np.asarray(full.omega))))
    np.testing.assert_allclose(fast.omega_var, full.omega_var, rtol=1e-9)


def test_the_converged_gain_with_correlated_gyros_leaves_the_faulty_one_out():
    """Correlated white noise (rho 0.3): a whitened row mixes the gyros, so an excluded
    gyro must leave the update jointly (leaving its row out of the sequential update once let
    its stepped samples into the others'). The converged path's exclusions are the full
    recursion's exactly, and its rates the same to rounding, before and after the step."""
    n = 4
    c = np.full((n, n), 0.3) + 0.7 * np.eye(n)
    model = gj.GyroArrayModel.from_noise(gj.NoiseParams(N=np.full(n, N_WHITE),
                                                        K=np.full(n, K_RRW)),
                                         FS, Q_OMEGA, bias_sd=0.5, omega_sd=1.0,
                                         corr_white=c)
    z, _ = model.simulate(13, 40_000)
    z = gj.inject_fault(z, 2, 30_000, "step", 1.0)
    fast = gj.kalman_filter(model, z, fault_detection=True)
    full = gj.kalman_filter(model, z, fault_detection=True, converged_gain=False)
    assert np.array_equal(np.asarray(fast.excluded), np.asarray(full.excluded))
    assert [ev["gyro"] for ev in full.faults()] == [2]
    np.testing.assert_allclose(fast.omega, full.omega, rtol=0,
                               atol=1e-11 * float(np.std(np.asarray(full.omega))))


def test_the_tests_over_a_block_are_the_step_by_steps():
    """`tests_block` (the tests as a loop of their own over a chunk in which every gyro
    starts healthy) gives `tests_step`'s statistics at the block's end exactly, and says
    whether any step alarmed: on healthy residuals (no alarm), and with one outlier, one
    drift and one lasting variance change put in (each an alarm, as step by step)."""
    tests = _faults.FaultTests.for_rate(1e-6)
    n, length = 5, 1024
    rng = np.random.default_rng(8)
    present = np.ones(n, bool)
    start = _faults.Statistics(rng.uniform(0, 2, n), rng.uniform(0, 2, n),
                               rng.uniform(0.9, 1.1, n), np.full(n, 7, np.int32),
                               np.zeros(n, bool))

    def by_step(u):
        stats, alarm = start, False
        for uk in u:
            before = stats
            stats, new = _faults.tests_step(stats, uk, present, present, tests)
            alarm |= bool(np.any(np.asarray(new)))
            if alarm:
                return before, True
        return stats, False

    healthy = rng.standard_normal((length, n))
    spiked, drifting, noisy = healthy.copy(), healthy.copy(), healthy.copy()
    spiked[400, 2] = 6.0
    drifting[300:, 1] += 1.5
    noisy[200:, 4] *= 3.0
    for u, alarmed in ((healthy, False), (spiked, True), (drifting, True), (noisy, True)):
        end, alarm = _faults.tests_block(start, jnp.asarray(u), tests)
        want, want_alarm = by_step(u)
        assert bool(alarm) == want_alarm == alarmed
        if not alarmed:
            for got, ref in zip(end, want):
                np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


def test_two_gyros_flag_both_where_they_disagree():
    """With two gyros a disagreement cannot be attributed: a noise burst on one flags both
    (`disagreement`), the output is marked invalid (NaN) while neither is used, and both are
    used again once the burst has passed (after the re-admission time)."""
    z, _ = _model(2).simulate(5, 12_000)
    z[6000:6500, 1] += 10 * N_WHITE * np.sqrt(FS) * np.random.default_rng(6).standard_normal(500)
    r = gj.kalman_filter(_model(2), z, fault_detection=True)
    events = [ev for ev in r.faults() if ev["start"] >= 5900]
    assert {ev["gyro"] for ev in events} == {0, 1}
    assert {ev["kind"] for ev in events} == {"disagreement"}
    valid = np.asarray(r.valid)
    first = min(ev["start"] for ev in events)
    assert 6000 <= first < 6050 and not valid[first]
    assert np.isnan(np.asarray(r.omega)[first]) and np.isnan(np.asarray(r.omega_var)[first])
    assert valid[-1000:].all() and np.all(np.isfinite(np.asarray(r.omega)[-1000:]))


def test_two_gyros_left_of_three_are_flagged_together():
    """Three gyros, one NaN throughout (dead): a step on another leaves two whose residuals
    are each other's negatives, so both are flagged (`disagreement`), never the healthy one
    alone, and the output is invalid while neither is used."""
    z, _ = _model(3).simulate(13, 8000)
    z[:, 2] = np.nan
    z = gj.inject_fault(z, 0, 4000, "step", 1.0)
    r = gj.kalman_filter(_model(3), z, fault_detection=True)
    flagged = [ev for ev in r.faults() if ev["kind"] != "nonfinite"]
    assert {ev["gyro"] for ev in flagged} == {0, 1}
    assert {ev["kind"] for ev in flagged} == {"disagreement"}
    assert all(4000 <= ev["start"] < 4050 for ev in flagged)
    assert not np.asarray(r.valid)[4100:].any()


def test_a_short_fault_is_let_back_soon_after_it_ends():
    """A 1000-sample step of 2.3 residual sd on one of four gyros: excluded within tens of
    samples, and back within READMIT_AFTER plus the CUSUM's drain from its 2h cap (about
    2h / k = 55 samples) of the fault's end, not a multiple of the fault's length."""
    z, _ = _model(4).simulate(14, 12_000)
    z = gj.inject_fault(z, 1, 5000, "step", 0.5, length=1000)
    r = gj.kalman_filter(_model(4), z, fault_detection=True)
    (ev,) = [e for e in r.faults() if e["gyro"] == 1]
    assert 5000 <= ev["start"] < 5050
    assert 6000 < ev["end"] <= 6000 + _faults.READMIT_AFTER + 150, ev


def test_detection_under_jit_and_vmap_with_masks_and_rest():
    """Three logs vmapped (and jitted) give each log's own result; a user mask is not a fault
    (no event, never excluded), and samples at rest are valid."""
    model = _model(3)
    zs = np.stack([model.simulate(s, 3000)[0] for s in range(3)])
    zs[1, 1500:, 0] += 0.5
    mask = np.ones(zs.shape, bool)
    mask[:, 100:200, 2] = False
    rest = np.arange(3000) < 300

    def run(z, m):
        r = gj.kalman_filter(model, z, m, fault_detection=True, at_rest=rest)
        return r.omega, r.excluded, r.fault_started

    batched = jax.jit(jax.vmap(run))(zs, mask)
    for i in range(3):
        one = gj.kalman_filter(model, zs[i], mask[i], fault_detection=True, at_rest=rest)
        np.testing.assert_allclose(batched[0][i], one.omega, rtol=1e-12, atol=1e-12)
        assert np.array_equal(batched[1][i], one.excluded)
        assert not np.asarray(one.excluded)[100:200, 2].any()
        assert not np.asarray(one.nonfinite).any()
        assert np.asarray(one.valid)[rest].all()
    assert np.asarray(batched[1][1])[1500:1600, 0].any()
    whole = jax.vmap(lambda z, m: gj.kalman_filter(model, z, m, fault_detection=True))(zs, mask)
    with pytest.raises(ValueError, match="holds a batch"):
        whole.faults()
    assert jax.tree.map(lambda a: a[1], whole).faults()[0]["gyro"] == 0


@pytest.mark.parametrize(("n", "kwargs", "match"), [
    (1, {}, "needs at least 2 gyros"),
    (3, {"p_false_alarm": 0.0}, r"`p_false_alarm` must be a probability in \(0, 0.1\)"),
    (3, {"p_false_alarm": 0.5}, r"`p_false_alarm` must be a probability"),
    (3, {"steady_state": True}, "not with `steady_state` or `full`"),
    (3, {"full": True}, "not with `steady_state` or `full`"),
])
def test_bad_fault_detection_options(n, kwargs, match):
    with pytest.raises(ValueError, match=match):
        gj.kalman_filter(_model(n), np.zeros((50, n)), fault_detection=True, **kwargs)


def test_injected_faults_are_what_they_say():
    """`inject_fault`: each kind changes only its gyro, from its start, as stated; bad
    arguments are named."""
    z = np.random.default_rng(8).standard_normal((100, 3))
    step = gj.inject_fault(z, 1, 40, "step", 0.5)
    np.testing.assert_allclose(step - z, np.where((np.arange(100) >= 40)[:, None]
                                                  & (np.arange(3) == 1), 0.5, 0.0),
                               rtol=0, atol=1e-15)
    ramp = gj.inject_fault(z, 2, 50, "ramp", 2.0, fs=10.0, length=20)
    np.testing.assert_allclose((ramp - z)[50:70, 2], 0.2 * np.arange(20))
    assert np.array_equal(ramp[70:], z[70:]) and np.array_equal(ramp[:, :2], z[:, :2])
    assert np.all(gj.inject_fault(z, 0, 10, "stuck")[10:, 0] == z[10, 0])
    assert np.isnan(gj.inject_fault(z, 0, 10, "nan", length=5)[10:15, 0]).all()
    noisy = gj.inject_fault(z, 0, 0, "noise", 100.0)
    assert np.std(noisy[:, 0] - z[:, 0]) == pytest.approx(100.0, rel=0.3)
    for args, match in (((3, 0, "step"), "must index"), ((0, 0, "ramp", 1.0), "needs `fs`"),
                        ((0, 0, "spike"), "`kind` must be one of")):
        with pytest.raises(ValueError, match=match):
            gj.inject_fault(z, *args)


def test_faults_need_the_detection():
    """No faults without the detection, and its probability is refused without it rather
    than ignored."""
    r = gj.kalman_filter(_model(3), np.zeros((50, 3)))
    assert r.excluded is None
    with pytest.raises(ValueError, match="without `fault_detection`"):
        r.faults()
    with pytest.raises(ValueError, match="pass `fault_detection=True` with it"):
        gj.kalman_filter(_model(3), np.zeros((50, 3)), p_false_alarm=1e-4)


def test_simulated_logs_follow_the_model():
    """`GyroArrayModel.simulate`: the white noise of z minus the states has the model's
    variance N^2 fs (within 3%: 6e4 samples give 0.6%), and the bias increments K^2 / fs."""
    model = _model(3)
    z, x = model.simulate(7, 20_000)
    assert z.shape == (20_000, 3) and x.shape == (20_000, 4)
    white = z - x[:, :3] - x[:, 3:]
    assert np.var(white) == pytest.approx(N_WHITE ** 2 * FS, rel=0.03)
    assert np.var(np.diff(x[:, :3], axis=0)) == pytest.approx(K_RRW ** 2 / FS, rel=0.03)
