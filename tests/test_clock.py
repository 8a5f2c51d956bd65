"""Timestamps: the sample grid under a log's stamps, its jitter, dropouts, repeated messages
and drift (`sample_clock`), on stamps whose truth is known."""

import math

import numpy as np
import pytest

import gyrojax as gj


def _host_stamps(n, fs, rng, *, late=0.7, early=0.3, p_late=0.05, white=0.02, drift_ppm=0.0,
                 drop=()):
    """Stamps of an n-sample grid at fs [Hz] as a host takes them: white jitter (`white`
    periods rms) on every stamp, a fraction `p_late` read late by up to `late` periods or
    early by up to `early` (a late one followed by one on time: intervals of 1.7 then 0.3),
    the sensor's clock `drift_ppm` off the nominal rate, and the grid indices `drop` missing.
    Returns (stamps [s], the grid index of each)."""
    grid = np.delete(np.arange(n), np.asarray(drop, dtype=np.int64))
    period = 1.0 / (fs * (1.0 + drift_ppm * 1e-6))
    e = rng.normal(0.0, white, grid.size)
    odd = rng.random(grid.size) < p_late
    e[odd] += rng.uniform(-early, late, odd.sum())
    return 1.7e9 + period * (grid + e), grid - grid[0]


def test_white_jitter_gives_the_rate_and_the_jitter():
    """Uniform sampling at 200 Hz stamped with white jitter of sd s: each stamp deviates from
    the grid by its own e_i, so the jitter (rms stamp minus grid) is s, with relative sd
    1 / sqrt(2 T) (0.5% here) less the line's 2 fitted numbers; the measured rate is the
    least-squares slope, its relative sd s sqrt(12 / T) / duration. Tolerances: 5 sds."""
    n, fs, s = 20_000, 200.0, 1e-4
    t = 1.7e9 + np.arange(n) / fs + np.random.default_rng(0).normal(0.0, s, n)
    clock = gj.sample_clock(t)
    duration = (n - 1) / fs
    assert abs(clock.measured_rate / fs - 1) < 5 * s * math.sqrt(12 / n) / duration
    assert clock.rate == clock.measured_rate
    assert clock.jitter == pytest.approx(s, rel=5 / math.sqrt(2 * n))
    assert clock.gap_rows == () and clock.segments == [(0, n)] and clock.missing == 0
    assert np.array_equal(clock.grid, np.arange(n)) and clock.present.all()
    assert "no dropouts" in clock.describe()
    # a declared rate within 2% is kept as the rate; the measured one is reported beside it
    declared = gj.sample_clock(t, 201.0)
    assert declared.rate == 201.0 and declared.measured_rate == clock.measured_rate
    assert declared.drift_ppm == pytest.approx((clock.measured_rate / 201.0 - 1) * 1e6)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_host_jitter_is_told_from_dropouts(seed):
    """Host-stamped 250 Hz, 60 s: 5% of the stamps late by up to 0.7 period or early by up to
    0.3 (intervals of 1.7 then 0.3 periods), 2% white jitter on all, single dropouts, a burst
    of 7, dropouts of every 17th sample over 2 s, and the sensor's clock 100 ppm fast. Every
    message gets its own grid index and every missing one is counted: the recovery is exact."""
    rng = np.random.default_rng(seed)
    n, fs = 15_000, 250.0
    drop = np.r_[[1000, 4000, 4003, 9001], 6000 + np.arange(7), 11_000 + 17 * np.arange(30)]
    t, truth = _host_stamps(n, fs, rng, drift_ppm=100.0, drop=drop)
    clock = gj.sample_clock(t, fs)
    assert np.array_equal(clock.grid, truth)
    assert clock.missing == drop.size and clock.grid_samples == n
    assert np.array_equal(np.flatnonzero(~clock.present), np.sort(drop))
    assert clock.repeated_rows == ()
    # the gaps: the first message after each dropout and the samples it lost
    assert clock.gap_samples[:4] == (1, 1, 1, 7)
    assert len(clock.gap_rows) == 3 + 1 + 1 + 30
    assert clock.drift_ppm == pytest.approx(100.0, abs=5.0)
    # jitter, stamp minus grid: sqrt(0.02^2 + 0.05 E[u^2]) periods rms, u ~ U(-0.3, 0.7),
    # E[u^2] = (0.7^3 + 0.3^3) / 3; from ~750 odd stamps its relative sd is ~4%: 20% is 5 sd
    want = math.sqrt(0.02**2 + 0.05 * (0.7**3 + 0.3**3) / 3) / fs
    assert clock.jitter == pytest.approx(want, rel=0.2)
    assert 0.6 / fs < clock.worst < (0.7 + 5 * 0.02) / fs


def test_the_issue_log_pattern_late_then_on_time_is_jitter():
    """The pattern a host-stamped USB IMU log shows: an interval of 1.66 periods followed by
    one of 0.34 (a message stamped late, the next on time) is no dropout; an interval of
    exactly 2 periods is one."""
    t = np.arange(1000) * 4e-3
    t[[100, 300, 700]] += 0.66 * 4e-3  # stamped late
    t = np.delete(t, [500])  # a dropout
    clock = gj.sample_clock(t)
    assert clock.gap_rows == (500,) and clock.missing == 1
    assert clock.worst == pytest.approx(0.66 * 4e-3, rel=0.01)


def test_slowly_varying_drift_is_tracked():
    """A sensor clock that wanders (+-200 ppm over the log, as with temperature) moves the
    stamps by many periods from any straight grid: no sample is missing, and the drift is not
    jitter. The rate's spread over the log's tenths comes out near its true +-200 ppm."""
    n, fs = 200_000, 500.0
    k = np.arange(n)
    ppm = 200e-6 * np.sin(2 * np.pi * k / n)
    t = np.cumsum(np.r_[0.0, (1 + ppm[1:]) / fs]) + np.random.default_rng(4).normal(
        0, 0.01 / fs, n)
    clock = gj.sample_clock(t, fs)
    assert clock.missing == 0 and np.array_equal(clock.grid, k)
    assert clock.jitter < 0.02 / fs
    assert 250 < clock.rate_spread_ppm < 400


def test_repeated_messages_are_left_out():
    """A message logged twice (same stamp, the next on time) takes no grid sample: it is
    listed and left out; a stamp repeated once by jitter alone (the next message on its own
    grid time) is a message of its own."""
    t = np.arange(2000) / 100.0
    t = np.insert(t, 800, t[799])  # message 799 logged twice
    clock = gj.sample_clock(t)
    assert clock.repeated_rows == (800,) and clock.missing == 0
    assert clock.grid[800] == -1 and clock.grid[801] == 800 and clock.grid_samples == 2000
    assert "1 repeated or out-of-order message(s) left out" in clock.describe()


def test_dropouts_rows_and_the_longest_stretch():
    t = np.arange(1000) / 50.0
    t = np.delete(t, np.r_[300:310, 800])  # 10 samples, then 1, missing
    clock = gj.sample_clock(t)
    assert clock.gap_rows == (300, 790)  # the first sample after each gap
    assert clock.gap_samples == (10, 1)
    assert clock.gap_seconds == pytest.approx((11 / 50.0, 2 / 50.0))
    assert clock.missing == 11
    assert clock.segments == [(0, 300), (300, 790), (790, 989)]
    assert clock.longest() == (300, 790)
    assert clock.measured_rate == pytest.approx(50.0, rel=1e-12)
    assert clock.jitter < 1e-12
    doc = clock.to_json()
    assert doc["gaps"][0] == {"row": 300, "samples": 10, "seconds": pytest.approx(0.22)}
    assert doc["missing_samples"] == 11 and doc["grid_samples"] == 1000
    assert doc["rate"]["unit"] == "Hz"
    # an interval of 1.4 x nominal then on-time ones is the stamps' clock shifting by 0.4 of a
    # period (a time-sync correction), not a missing sample
    t2 = np.r_[np.arange(100), 100.4 + np.arange(100)] / 10.0
    assert gj.sample_clock(t2).gap_rows == ()


def test_integer_epoch_nanoseconds_keep_their_resolution():
    """Differences are taken before scaling: an int64 epoch in ns (1.7e18, beyond float64's
    integer range) still gives the exact rate."""
    t = np.int64(1_700_000_000_000_000_000) + np.arange(5000, dtype=np.int64) * 2_500_000
    clock = gj.sample_clock(t, time_unit="ns")
    assert clock.measured_rate == pytest.approx(400.0, rel=1e-13) and clock.jitter < 1e-12


@pytest.mark.parametrize(("t", "kwargs", "match"), [
    (np.r_[0.0, 0.1, 0.1, 0.3, 0.3, 0.5], {}, r"must increase, but data row 3 has 0.1 after "
                                              r"0.1, and 2 of the 5 .*stamps batches"),
    (np.r_[np.arange(10), 4.0, 11 + np.arange(10)] * 0.1, {},
     r"data row 11 has 0.4 after 0.9 \(out of order: --sort-stamps"),
    (np.r_[0.0, np.nan, 0.2], {}, r"non-finite timestamp nan at data row 2"),
    (np.r_[0.0], {}, r"1 timestamp\(s\); the rate needs at least two"),
    (np.arange(100) * 1.0, {"rate": 1000.0}, r"give 1 Hz but the rate is 1000 Hz \(are the "
                                            r"timestamps in ms\?\)"),
    (np.arange(100) * 1e-3, {"rate": 900.0}, r"give 1000 Hz but the rate is 900 Hz$"),
    (np.arange(100) * 1.0, {"time_unit": "min"}, r"time unit must be one of"),
    (np.ones((3, 2)), {}, r"one numeric column of timestamps"),
    # unsigned integers: the difference 15 - 30 must not wrap round to a 4e9 gap
    (np.array([0, 10, 20, 30, 15, 40], np.uint32), {"time_unit": "ms"},
     r"data row 5 has 15 after 30"),
    # epoch nanoseconds printed in full, not as 1.7e+18 after 1.7e+18
    (np.int64(1_700_000_000_000_000_000) + np.array([0, 10, 10, 20, 20]), {"time_unit": "ns"},
     r"data row 3 has 1700000000000000010 after 1700000000000000010"),
    # samples stamped in bursts of 4 a grid's length apart: most of the median interval's
    # grid would be empty
    ((np.arange(4000) // 4) * 0.04 + (np.arange(4000) % 4) * 1e-4, {},
     r"leave .* of .* samples of their grid .* empty: they are uneven \(a logger stamping "
     r"samples in batches\?\)"),
])
def test_bad_timestamps_are_named(t, kwargs, match):
    with pytest.raises(ValueError, match=match):
        gj.sample_clock(t, name="log.csv: column 't'", **kwargs)


@pytest.mark.parametrize("seed", range(5))
def test_runs_of_late_stamps_are_no_dropouts(seed):
    """Dense late stamps: 20% of them up to 0.7 period late, or half of them up to 0.6, in a
    log without a dropout. A median of 8 levels sits late among them, and a cluster of late
    stamps once read as a step (a message dropped as repeated, the rest a sample off); the
    levels are judged by the second smallest of 8, an on-time stamp unless 7 are late."""
    rng = np.random.default_rng(seed)
    for share, late in ((0.2, 0.7), (0.5, 0.6)):
        t = np.arange(20_000) + rng.uniform(0, late, 20_000) * (rng.random(20_000) < share)
        clock = gj.sample_clock(t)
        assert clock.missing == 0 and clock.repeated_rows == ()
        assert np.array_equal(clock.grid, np.arange(20_000))
        assert abs(clock.measured_rate - 1.0) < 1e-6
