"""The virtual gyro: a static array log's fused output characterised beside its gyros."""

import json

import jax
import numpy as np
import pytest

import fitting
import gyrojax as gj
from gyrojax import NoiseParams

FS = 100.0
N_ARRAY = np.array([3e-3, 4e-3, 5e-3, 3.5e-3])  # [deg/s/sqrt(Hz)]
K_ARRAY = np.full(4, 2e-4)  # [deg/s/s/sqrt(Hz)]


def _static_log(n_samples, seed=0, b=None):
    p = NoiseParams(N=N_ARRAY, K=K_ARRAY, **({} if b is None else {"B": b}))
    return np.asarray(gj.simulate(jax.random.key(seed), p, FS, n_samples)) + 4e-3  # Earth rate


def test_static_q_omega_sets_the_rate_bandwidth():
    """rate_bandwidth inverts static_q_omega: the closed form sqrt(q) / (2 pi N_f)."""
    params = NoiseParams(N=N_ARRAY, K=K_ARRAY)
    for bw in (None, 3.0):
        q = gj.static_q_omega(params, FS, bw)
        model = gj.GyroArrayModel.from_noise(params, FS, q)
        want = gj._fusion.STATIC_BANDWIDTH_FS * FS if bw is None else bw
        assert gj.rate_bandwidth(model) == pytest.approx(want, rel=1e-12)
        n_f = 1.0 / np.sqrt(np.sum(N_ARRAY ** -2.0))
        assert q == pytest.approx((2 * np.pi * want * n_f) ** 2, rel=1e-12)
        assert gj.static_q_omega(model, FS, bw) == pytest.approx(q, rel=1e-12)
    with pytest.raises(ValueError, match="bandwidth"):
        gj.static_q_omega(params, FS, -1.0)


def test_the_static_bandwidth_passes_the_rate_unfiltered():
    """The fused output at static_q_omega has the Allan deviation of the unfiltered
    combination (the same filter with q_omega 10^6 times larger, on the same samples) within
    0.2% at every tau, and the white floor N_f / sqrt(tau) within three of the estimate's
    standard errors; a bandwidth of 0.02 fs, as for motion, bends the first tau far below it,
    which this comparison would catch."""
    z = _static_log(2 ** 17)
    params = NoiseParams(N=N_ARRAY, K=K_ARRAY)
    n_f = 1.0 / np.sqrt(np.sum(N_ARRAY ** -2.0))

    def fused_adev(q):
        model = gj.GyroArrayModel.from_noise(params, FS, q)
        omega = np.asarray(gj.kalman_filter(model, z).omega)[2000:]
        return gj.allan_variance(omega, FS, taus=np.arange(1, 11) / FS, confidence=0.683)

    q = gj.static_q_omega(params, FS)
    at_static, unfiltered = fused_adev(q), fused_adev(1e6 * q)
    np.testing.assert_allclose(np.asarray(at_static.adev), np.asarray(unfiltered.adev),
                               rtol=2e-3)
    tau, adev = np.asarray(at_static.tau), np.asarray(at_static.adev)
    sigma = 0.5 * (np.asarray(at_static.adev_high) - np.asarray(at_static.adev_low))
    assert np.all(np.abs(adev - n_f / np.sqrt(tau)) < 3 * sigma)
    motion = fused_adev(gj.static_q_omega(params, FS, 0.02 * FS))
    assert float(motion.adev[0]) < 0.5 * n_f / np.sqrt(tau[0])


@pytest.mark.slow
def test_the_virtual_gyros_datasheet_holds_the_predicted_floors():
    """On a static log of white noise and rate random walk (the array model's own noise) the
    fused output's fitted N covers the predicted white floor N_f and its K the drift floor
    K_f (95% intervals, one fixed seed: a miss 1 time in 20 for each), N about
    sqrt(sum (N_best/N_i)^2) times below the best gyro's; every gyro's fit covers its own
    N. The JSON and the plot carry them."""
    z = _static_log(400_000, seed=3)
    params = NoiseParams(N=N_ARRAY, K=K_ARRAY)
    model = gj.GyroArrayModel.from_noise(params, FS, gj.static_q_omega(params, FS))
    vg = fitting.virtual_gyro(model, z, names=["a", "b", "c", "d"])
    assert vg.names == ("a", "b", "c", "d", "fused")
    assert vg.skip == min(gj.settling_steps(model), len(z) // 10)
    fused = vg.fused_fit
    assert isinstance(fused, fitting.AllanFit) and {"N", "K"} <= set(fused.terms)
    n_f, k_f = float(vg.predicted.N), float(vg.predicted.K)
    assert n_f == pytest.approx(1.0 / np.sqrt(np.sum(N_ARRAY ** -2.0)), rel=1e-12)
    assert float(fused.ci_low.N) <= n_f <= float(fused.ci_high.N)
    assert float(fused.ci_low.K) <= k_f <= float(fused.ci_high.K)
    for fit, n_i in zip(vg.fits[:-1], N_ARRAY):
        assert float(fit.ci_low.N) <= n_i <= float(fit.ci_high.N)
    assert vg.white_gain() == pytest.approx(N_ARRAY.min() / n_f, rel=0.02)
    doc = json.loads(json.dumps(vg.to_json("deg/s")))
    assert doc["predicted"]["N"] == {"value": n_f, "unit": "deg/s/sqrt(Hz)"}
    assert doc["predicted"]["N_datasheet"]["unit"] == "deg/sqrt(h)"
    assert doc["rate_bandwidth"] == {"value": pytest.approx(5 * FS), "unit": "Hz",
                                     "unfiltered": True}
    assert set(doc["curves"]) == {"a", "b", "c", "d", "fused"}
    assert doc["curves"]["fused"]["datasheet"]["N"]["unit"] == "deg/sqrt(h)"
    assert len(doc["allan_deviation"]["fused"]) == len(doc["allan_deviation"]["tau_s"])
    table = vg.table("deg/s")
    assert table.splitlines()[-2].startswith("| fused |")
    assert "predicted floor" in table.splitlines()[-1]
    fig = fitting.plot_virtual_gyro(vg, "deg/s")
    assert len(fig.axes[0].lines) >= 4 + 4


def test_virtual_gyro_bad_input():
    z = _static_log(3000)
    params = NoiseParams(N=N_ARRAY, K=K_ARRAY)
    model = gj.GyroArrayModel.from_noise(params, FS, gj.static_q_omega(params, FS))
    with pytest.raises(ValueError, match="`names` must name the 4 gyros"):
        fitting.virtual_gyro(model, z, names=["a"])
    with pytest.raises(ValueError, match=r"`fused` must have shape \(3000,\)"):
        fitting.virtual_gyro(model, z, fused=np.zeros(10))
    with pytest.raises(ValueError, match="`skip` must leave at least half"):
        fitting.virtual_gyro(model, z, skip=2000)
    flat = z.copy()
    flat[:, 2] = 0.5
    with pytest.raises(ValueError, match="gyro 'gyro 2' is constant"):
        fitting.virtual_gyro(model, flat)
    mask = np.ones(z.shape, bool)
    mask[:, 1] = False
    mask[:50, 1] = True
    with pytest.raises(ValueError, match="samples with every gyro present"):
        fitting.virtual_gyro(model, z, mask)


def test_the_motion_statistic_tells_a_static_log_from_a_moving_one():
    """`motion_statistic` without motion: 0 on average, its standard error the scatter of S
    over 200 logs (within 15%: the spread of a standard deviation from 200 draws is 5%, the
    block estimate's own 9% averaged over them), and `shows_motion` on at most 3 of 200
    static logs (3 standard errors: 0.13% each; white and low-passed noise of unequal
    gyros). A random-walk rate gives q_omega dt (the mean over 200 logs within 3 of its
    standard errors), and the paper's rate table shows motion at once."""
    from gyrojax import _rate_experiment as rx

    rng = np.random.default_rng(7)
    sd = np.array([1.0, 1.5, 2.0])
    stats, ses, moving = [], [], 0
    for k in range(200):
        w = rng.normal(size=(20_000, 3)) * sd
        if k % 2:  # a sensor's internal low-pass correlates its noise over a few samples
            w = np.column_stack([np.asarray(gj.lowpass(w[:, i], 20.0, FS, 1))
                                 for i in range(3)])
        s, se = rx.motion_statistic(w)
        stats.append(s)
        ses.append(se)
        moving += rx.shows_motion(w)
    stats, ses = np.array(stats), np.array(ses)
    assert moving <= 3
    for part in (slice(0, None, 2), slice(1, None, 2)):
        assert abs(stats[part].mean()) < 3 * stats[part].std() / np.sqrt(100)
        assert np.mean(ses[part]) == pytest.approx(np.std(stats[part]), rel=0.15)
    q_dt = 0.05
    walks = [rx.motion_statistic(rng.normal(size=(20_000, 3)) * sd
                                 + np.cumsum(rng.normal(0, np.sqrt(q_dt), 20_000))[:, None])[0]
             for _ in range(200)]
    assert abs(np.mean(walks) - q_dt) < 3 * np.std(walks) / np.sqrt(200)
    z = np.asarray(gj.rate_table("paper", FS, 6.0).rate)[:, None] + rng.normal(size=(600, 2))
    assert rx.shows_motion(z)
    assert not rx.shows_motion(rng.normal(size=(20_000, 2)))
    too_short = rng.normal(size=(4000, 2))  # under 64 blocks of 4 x 17 products: can't tell
    assert np.isnan(rx.motion_statistic(too_short)[0]) and rx.shows_motion(too_short)


def test_the_static_prior_keeps_the_gyros_mean_bias_in_the_output():
    """With static_prior the fused output of a static log sits at the rate plus the gyros'
    mean bias, as one gyro's output would: its mean equals the raw samples' mean within 3
    standard errors of the mean (the fused white noise over sqrt(T)). The filter's default
    prior, a log starting at rest, hands that level (0.1 u) and a share of the first samples'
    noise to the biases instead: the output then misses it by far more, which this
    comparison catches. P0 itself: the differences
    bias_sd^2 (1 - 1/n) each, the mean 1e-6 bias_sd^2 / n, the rate omega_sd^2."""
    bias = np.array([0.1, -0.05, 0.02, 0.3])
    z = _static_log(2 ** 16, seed=2) + bias
    params = NoiseParams(N=N_ARRAY, K=K_ARRAY)
    q = gj.static_q_omega(params, FS)
    p0 = gj.static_prior(4, bias_sd=2.0, omega_sd=5.0)
    ones = np.ones(4) / 4
    assert ones @ p0[:4, :4] @ ones == pytest.approx(4e-6 / 4, rel=1e-9)
    np.testing.assert_allclose(np.diagonal(p0), [4 * (0.75 + 1e-6 / 4)] * 4 + [25.0])
    model = gj.GyroArrayModel.from_noise(params, FS, q, P0=gj.static_prior(4))
    omega = np.asarray(gj.kalman_filter(model, z).omega)[1000:]
    se = float(gj.fused_noise(model).N) * np.sqrt(FS) / np.sqrt(omega.size)
    assert abs(omega.mean() - z[1000:].mean()) < 3 * se
    at_rest = gj.GyroArrayModel.from_noise(params, FS, q)
    missed = np.asarray(gj.kalman_filter(at_rest, z).omega)[1000:].mean() - z[1000:].mean()
    assert abs(missed) > 100 * se
    with pytest.raises(ValueError, match="n_gyros"):
        gj.static_prior(0)
