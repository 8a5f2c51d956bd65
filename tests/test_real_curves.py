"""The noise-model fit on measured Allan curves of five real IMUs (tests/data, imu_utils' MIT
curves): real sensors are not the model, and the fit must still follow their data.

Floors (issue 32): on every axis the median |ln(model / measured AVAR)| of `fit_allan` is no
worse than allan-variance's NNLS `estimate_parameters` (all its effects) + 0.01, and at most
0.10 wherever the peer's is. Both are evaluated on the same taus: those the fit used (the
sensor's filtered short taus excluded, `filtered_prefix`), where both models are meant to hold.
"""

from pathlib import Path

import numpy as np
import pytest

import fitting
import gyrojax as gj

DATA = Path(__file__).parent / "data"
CURVES = {
    "adis16448": DATA / "adis16448_gyro_adev.csv",
    "3dm_gx4": DATA / "imu_utils" / "3dm_gx4_gyro_adev.csv",
    "dji_a3": DATA / "imu_utils" / "dji_a3_gyro_adev.csv",
    "dji_n3": DATA / "imu_utils" / "dji_n3_gyro_adev.csv",
    "bmi160": DATA / "imu_utils" / "bmi160_gyro_adev.csv",
}
# imu_utils' own white-noise density of each sensor (its yaml, mean over axes) [rad/s/sqrt(Hz)].
# Its BMI160 value, 1.214e-3, is no density of this curve: the first point (202 deg/h at
# 0.0051 s) is a white noise of 6.9e-5 rad/s/sqrt(Hz) at most, and 1.214e-3 is that density's
# discrete sigma, density * sqrt(fs) (the unit confusion REFERENCE sec. 5 lists): compared as
# 1.214e-3 / sqrt(196.4 Hz) = 8.66e-5.
IMU_UTILS_GYR_N = {"adis16448": 1.858e-4, "dji_a3": 1.092e-4, "dji_n3": 1.073e-4,
                   "bmi160": 1.214e-3 / np.sqrt(1 / 0.005091714049)}


def load(sensor):
    """The curve in deg/s as an AllanVariance: fs from the first tau (one sample), and the
    shortest log the curve allows (2 m_max + 1 samples: the most conservative EDFs)."""
    d = np.loadtxt(CURVES[sensor], delimiter=",", skiprows=1)
    fs = 1.0 / d[0, 0]
    m = np.rint(d[:, 0] * fs)
    return gj.AllanVariance.from_adev(m / fs, d[:, 1:] / 3600.0, fs,
                                      n_samples=2 * int(m[-1]) + 1)


def peer_median(av, c, skip):
    from allan_variance import estimate_parameters

    a = np.asarray(av.avar)[:, c]
    _, pred = estimate_parameters(np.asarray(av.tau), a)
    return float(np.median(np.abs(np.log(pred / a))[skip:]))


@pytest.mark.parametrize("sensor", sorted(CURVES))
def test_fit_follows_every_real_axis(sensor):
    av = load(sensor)
    skip = fitting.filtered_prefix(av)
    fits = fitting.fit_allan(av)
    for c, fit in enumerate(fits):
        tau = np.asarray(av.tau)[skip:]
        model = np.asarray(gj.avar_model(fit.params, tau, fs=av.fs))
        ours = np.abs(np.log(model / np.asarray(av.avar)[skip:, c]))
        assert fit.median_abs_log == pytest.approx(float(np.median(ours)), rel=1e-6)
        assert fit.max_abs_log == pytest.approx(float(ours.max()), rel=1e-6)
        peer = peer_median(av, c, skip)
        assert fit.median_abs_log <= peer + 0.01, (sensor, c, fit.median_abs_log, peer)
        if peer <= 0.10:
            assert fit.median_abs_log <= 0.10, (sensor, c, fit.median_abs_log, peer)
        assert not fit.status.startswith("misfit")
        # a curve that rejects the model's own covariance gets the discrepancy fit, which
        # says so in its status
        if fit.chi2 / fit.dof > 3:
            assert fit.misspecified
        assert fit.misspecified == ("not the curve's" in fit.status)
        for t in fit.terms:
            assert float(getattr(fit.ci_low, t)) < float(getattr(fit.params, t)) < float(
                getattr(fit.ci_high, t))
        assert "N" in fit.terms
    # the white-noise density against the published fits of the same curves: within 1.5x
    # (published fits of one ADIS16448 differ by 1.3x: EuRoC 1.70e-4, imu_utils 1.86e-4,
    # kalibr_allan 1.41e-4 rad/s/sqrt(Hz))
    n = np.mean([fit.to_kalibr("deg/s")["gyroscope_noise_density"] for fit in fits])
    published = IMU_UTILS_GYR_N.get(sensor)
    if published is not None:
        assert 1 / 1.5 < n / published < 1.5, (sensor, n, published)
    if sensor == "adis16448":
        assert 1 / 1.5 < n / 1.6968e-4 < 1.5  # EuRoC's Kalibr calibration
        adis16448_checks(av, fits)


def adis16448_checks(av, fits):
    """The ADIS16448's curve (its fit shared with the floors above, the costliest in the
    suite): the filtered short taus are excluded, a Gauss-Markov term describes the rest, and
    N lands near the published values (datasheet 0.66 deg/sqrt(h), EuRoC's Kalibr
    calibration 1.6968e-4 rad/s/sqrt(Hz) = 0.583 deg/sqrt(h))."""
    assert fitting.filtered_prefix(av) >= 1
    tau, adev = np.asarray(av.tau), np.sqrt(np.asarray(av.avar))
    for c, fit in enumerate(fits):
        assert "excluded: internal filtering" in fit.status
        assert {"N", "B"} <= set(fit.terms)
        assert 0.45 < fit.to_datasheet("deg/s")["N"][0] < 0.75
        # a Gauss-Markov term describes the bump of the x axis (chi^2/dof 20 with the five terms
        # alone); it is kept only where the curve shows its turn-over, with its Tc resolved
        if c == 0:
            assert "G" in fit.terms
        if "G" in fit.terms:
            assert fit.tc_resolved
        b = fit.to_datasheet("deg/s")["B"]
        assert b[1] < b[0] < b[2]
        # the fitted curve sits at the measured minimum (it used to run above every point
        # around it, B 1.5-2x the plateau the data show), within 15% in ADEV; with a
        # Gauss-Markov term beside it the bias instability is part of that minimum, so B alone
        # stays at or below the plateau's value, minimum / 0.664
        model = np.sqrt(np.asarray(gj.avar_model(fit.params, tau, fs=av.fs)))
        assert 1 / 1.15 < model.min() / adev[:, c].min() < 1.15
        assert b[0] <= 1.1 * adev[:, c].min() * 3600 / 0.664


@pytest.mark.parametrize("sensor", sorted(CURVES))
def test_slope_method_is_sane_on_real_curves(sensor):
    """The read-off no longer lines up a random walk with the plateau (it missed the ADIS16448
    x axis by a median of 11 in ln AVAR): every axis within a median of 1.0 (a factor 1.6 in
    ADEV), and no term above its tangent to the curve."""
    av = load(sensor)
    skip = fitting.filtered_prefix(av)
    sm = fitting.slope_method(av)
    tau = np.asarray(av.tau)[skip:]
    for c in range(3):
        p = sm.select(c)
        miss = np.log(np.asarray(gj.avar_model(p, tau)) / np.asarray(av.avar)[skip:, c])
        assert np.median(np.abs(miss)) < 1.0, (sensor, c, np.median(np.abs(miss)))
        for t in ("Q", "N", "K", "R"):
            alone = gj.NoiseParams(**{t: float(getattr(p, t))})
            assert np.all(np.asarray(gj.avar_model(alone, tau)) <= np.asarray(
                av.avar)[skip:, c] * (1 + 1e-9))
