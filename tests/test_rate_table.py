import numpy as np
import pytest

import gyrojax as gj


def _fine_integral(rate_fn, t_end, n=2_000_001):
    t = np.linspace(0, t_end, n)
    r = rate_fn(t)
    return np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(t))])[-1]


def test_paper_profile_swings_plus_minus_30_deg_at_30_deg_per_s():
    tab = gj.rate_table("paper", 1000.0, 20.0, rate=30.0, amplitude=30.0, acceleration=300.0)
    rate, angle = np.asarray(tab.rate), np.asarray(tab.angle)
    assert rate.shape == angle.shape == (20_000,)
    assert rate.max() == pytest.approx(30.0) and rate.min() == pytest.approx(-30.0)
    assert angle.max() == pytest.approx(30.0, abs=1e-9)
    assert angle.min() == pytest.approx(-30.0, abs=1e-9)
    # finite acceleration: the rate never changes by more than a * dt per sample
    assert np.max(np.abs(np.diff(rate))) <= 300.0 / 1000.0 + 1e-12
    # the angle is the integral of the rate: compare with the trapezoid rule on the grid
    trap = angle[0] + np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) / 1000.0)])
    np.testing.assert_allclose(angle, trap, atol=1e-6)


def test_paper_profile_rejects_impossible_acceleration():
    with pytest.raises(ValueError, match="acceleration"):
        gj.rate_table("paper", 100.0, 10.0, rate=30.0, amplitude=30.0, acceleration=10.0)


def test_sinusoid_and_constant_are_exact():
    tab = gj.rate_table("sinusoid", 200.0, 7.3, rate=5.0, frequency=0.7)
    t = np.asarray(tab.t)
    np.testing.assert_allclose(tab.rate, 5.0 * np.sin(2 * np.pi * 0.7 * t), atol=1e-13)
    want = _fine_integral(lambda s: 5.0 * np.sin(2 * np.pi * 0.7 * s), t[-1])
    assert float(tab.angle[-1]) == pytest.approx(want, abs=1e-9)
    const = gj.rate_table("constant", 10.0, 3.0, rate=2.5)
    np.testing.assert_allclose(const.angle, 2.5 * np.asarray(const.t), rtol=1e-15)


def test_steps_hold_each_level():
    tab = gj.rate_table("steps", 100.0, 3.0, levels=[1.0, -2.0, 4.0], dwell=1.0)
    rate, angle = np.asarray(tab.rate), np.asarray(tab.angle)
    np.testing.assert_array_equal(rate[[0, 99, 100, 199, 200, 299]], [1, 1, -2, -2, 4, 4])
    assert angle[100] == pytest.approx(1.0) and angle[200] == pytest.approx(-1.0)


def test_bad_durations_and_levels_are_refused():
    for duration in (float("inf"), float("nan"), -1.0):
        with pytest.raises(ValueError, match="`duration` must be a positive, finite"):
            gj.rate_table("constant", 100.0, duration)
    with pytest.raises(TypeError, match="`duration` must be a positive, finite"):
        gj.rate_table("constant", 100.0, "long")
    with pytest.raises(ValueError, match="shorter than one sample"):
        gj.rate_table("paper", 100.0, 0.001)
    with pytest.raises(ValueError, match="`levels` must be a non-empty"):
        gj.rate_table("steps", 100.0, 5.0, levels=[])


def test_user_array_and_errors():
    tab = gj.rate_table("array", 10.0, values=[0.0, 1.0, 1.0, 3.0])
    np.testing.assert_allclose(tab.angle, [0.0, 0.05, 0.15, 0.35])
    with pytest.raises(ValueError, match="`profile`"):
        gj.rate_table("zigzag", 10.0, 1.0)
    with pytest.raises(ValueError, match="`fs`"):
        gj.rate_table("constant", 0.0, 1.0)
    with pytest.raises(ValueError, match="`values`"):
        gj.rate_table("array", 10.0, values=[1.0, np.nan])


@pytest.mark.parametrize("profile", ["paper", "sinusoid", "steps", "constant"])
def test_rest_starts_the_log_and_the_profile_follows(profile):
    """`rest` s at rate 0 and the profile's starting angle, then the profile itself, sample
    for sample as without rest, the total length still `duration`."""
    plain = gj.rate_table(profile, 200.0, 18.0)
    rested = gj.rate_table(profile, 200.0, 20.0, rest=2.0)
    assert rested.rate.shape == (4000,) and float(rested.t[-1]) == pytest.approx(3999 / 200.0)
    np.testing.assert_array_equal(rested.rate[:400], 0.0)
    np.testing.assert_array_equal(rested.angle[:400], plain.angle[0])
    np.testing.assert_array_equal(rested.rate[400:], plain.rate)
    np.testing.assert_array_equal(rested.angle[400:], plain.angle)
    with pytest.raises(ValueError, match="leaves no time for the profile"):
        gj.rate_table(profile, 200.0, 2.0, rest=2.0)
    with pytest.raises(ValueError, match="`rest` must be a number of seconds >= 0"):
        gj.rate_table(profile, 200.0, 20.0, rest=-1.0)
    with pytest.raises(ValueError, match="start `values` with zeros"):
        gj.rate_table("array", 200.0, values=[0.0, 1.0], rest=1.0)
