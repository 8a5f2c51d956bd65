"""Timestamps: the rate, jitter and gaps of a log (`sample_clock`)."""

import math

import numpy as np
import pytest

import gyrojax as gj


def test_rate_and_jitter_of_jittered_timestamps():
    """Uniform sampling at 200 Hz stamped with white jitter of sd s: the measured rate is
    (T - 1) / (t_last - t_first), off by (e_last - e_first) / duration, sd sqrt(2) s /
    duration; each interval deviates by e_(i+1) - e_i, rms sqrt(2) s. Neighbouring intervals
    correlate by -1/2 (an MA(1) series), so the sample variance has relative sd
    sqrt(2 (1 + 2/4) / (T - 1)) and the rms half that, sqrt(3 / (4 (T - 1))) (0.6% here).
    Tolerances: 5 of those sds."""
    n, fs, s = 20_000, 200.0, 1e-4
    t = 1.7e9 + np.arange(n) / fs + np.random.default_rng(0).normal(0.0, s, n)
    clock = gj.sample_clock(t)
    duration = (n - 1) / fs
    assert abs(clock.measured_rate / fs - 1) < 5 * math.sqrt(2) * s / duration
    assert clock.rate == clock.measured_rate
    assert clock.jitter == pytest.approx(math.sqrt(2) * s, rel=5 * math.sqrt(3 / (4 * (n - 1))))
    assert clock.gap_rows == () and clock.segments == [(0, n)] and clock.missing == 0
    assert "no gaps" in clock.describe()
    # a declared rate within 2% is kept as the rate; the measured one is reported beside it
    declared = gj.sample_clock(t, 201.0)
    assert declared.rate == 201.0 and declared.measured_rate == clock.measured_rate


def test_gaps_rows_and_the_longest_stretch():
    t = np.arange(1000) / 50.0
    t = np.delete(t, np.r_[300:310, 800])  # 10 samples, then 1, missing
    clock = gj.sample_clock(t)
    assert clock.gap_rows == (300, 790)  # the first sample after each gap
    assert clock.gap_seconds == pytest.approx((11 / 50.0, 2 / 50.0))
    assert clock.missing == 11
    assert clock.segments == [(0, 300), (300, 790), (790, 989)]
    assert clock.longest() == (300, 790)
    assert clock.measured_rate == pytest.approx(50.0, rel=1e-12)
    assert clock.jitter < 1e-12
    doc = clock.to_json()
    assert doc["gaps"][0]["row"] == 300 and doc["rate"]["unit"] == "Hz"
    # an interval of 1.4 x nominal is not a gap at the default threshold, and is at 1.3
    t2 = np.r_[np.arange(100), 100.4 + np.arange(100)] / 10.0
    assert gj.sample_clock(t2).gap_rows == ()
    assert gj.sample_clock(t2, gap=1.3).gap_rows == (100,)


def test_integer_epoch_nanoseconds_keep_their_resolution():
    """Differences are taken before scaling: an int64 epoch in ns (1.7e18, beyond float64's
    integer range) still gives the exact rate."""
    t = np.int64(1_700_000_000_000_000_000) + np.arange(5000, dtype=np.int64) * 2_500_000
    clock = gj.sample_clock(t, time_unit="ns")
    assert clock.measured_rate == 400.0 and clock.jitter == 0.0


@pytest.mark.parametrize(("t", "kwargs", "match"), [
    (np.r_[0.0, 0.1, 0.1, 0.3], {}, r"must increase, but data row 3 has 0.1 after 0.1 "
                                    r".*stamps batches"),
    (np.r_[0.0, 0.2, 0.1, 0.3], {}, r"data row 3 has 0.1 after 0.2"),
    (np.r_[0.0, np.nan, 0.2], {}, r"non-finite timestamp nan at data row 2"),
    (np.r_[0.0], {}, r"1 timestamp\(s\); the rate needs at least two"),
    (np.arange(100) * 1.0, {"rate": 1000.0}, r"give 1 Hz but the rate is 1000 Hz \(are the "
                                            r"timestamps in ms\?\)"),
    (np.arange(100) * 1e-3, {"rate": 900.0}, r"give 1000 Hz but the rate is 900 Hz$"),
    (np.arange(100) * 1.0, {"time_unit": "min"}, r"time unit must be one of"),
    (np.arange(100) * 1.0, {"gap": 1.0}, r"`gap` must be a factor above 1"),
    (np.ones((3, 2)), {}, r"one numeric column of timestamps"),
    # unsigned integers: the difference 15 - 20 must not wrap round to a 4e9 gap
    (np.array([0, 10, 20, 15, 30], np.uint32), {"time_unit": "ms"}, r"data row 4 has 15 after 20"),
    # epoch nanoseconds printed in full, not as 1.7e+18 after 1.7e+18
    (np.int64(1_700_000_000_000_000_000) + np.array([0, 10, 10, 20]), {"time_unit": "ns"},
     r"data row 3 has 1700000000000000010 after 1700000000000000010"),
    # stamped in pairs: the short intervals alone would give a rate 100x too high
    ((np.arange(2001) // 2) * 0.01 + (np.arange(2001) % 2) * 1e-4, {},
     r"1,000 of the 2,000 intervals are longer .* uneven \(a logger stamping samples in "
     r"batches\?\)"),
])
def test_bad_timestamps_are_named(t, kwargs, match):
    with pytest.raises(ValueError, match=match):
        gj.sample_clock(t, name="log.csv: column 't'", **kwargs)
