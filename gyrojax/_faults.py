"""Fault detection and exclusion for the array filter (`kalman_filter(fault_detection=True)`).

At every step, before the update, each gyro's innovation is compared with what the other
gyros say: the parity residual r_i = e_i - mean of e_j over the other healthy gyros, where
e = z - H x is the filter's innovation. The common rate and its prediction error cancel in
r_i (a rate-table move is no fault), while a fault of size d in gyro i moves r_i by d and
each other gyro's by d / (N_h - 1) only. For a filter whose model is right, the innovations
are white with covariance S = H P H^T + R, so r_i / sd(r_i) = u_i is N(0, 1) and white, and
three tests on u_i have known false-alarm rates, each given a third of `p_false_alarm`:

- `outlier`: |u_i| > c (a step, a spike, a noise burst): a false alarm with probability p/3
  at every sample, exactly.
- `drift`: a two-sided CUSUM with reference CUSUM_SHIFT (a shift of half a standard deviation
  is let pass), alarming above h: slow faults (a ramp the bias state trails, a small step).
  h is set from Siegmund's approximation of the average run length,
  ARL(h) = (exp(2 k b) - 2 k b - 1) / (2 k^2), b = h + 1.166, to one false alarm in 6 / p
  samples per side; the delay for a shift of d > k standard deviations follows from the
  same formula with k replaced by k - d.
- `noise` / `stuck`: the exponentially weighted mean (weight EWMA_WEIGHT) of u_i^2, whose
  mean is 1, above or below its quantiles p/6 (a weighted sum of chi-square(1) variables:
  the Lugannani-Rice saddlepoint approximation, `ewma_tail`): a noisier gyro, or one whose
  output no longer moves (a stuck gyro's innovation lacks the white noise, u_i^2 about
  1/N).

The first two tests' exclusions start at their rates; the variance statistic's exceedances
come in runs of about its memory, so it starts fewer than its third, and a healthy gyro is
excluded at somewhat less than `p_false_alarm` in all (`benchmarks/bench_faults.py`).

Attribution: one new exclusion per step at most, of the healthy gyro whose statistic lies
furthest beyond its threshold; every gyro's statistics then restart (the faulty one had
moved the others' residuals). Where two healthy gyros are left (an array of two, or a
larger one that has lost the others) the residuals are each other's negatives: a
disagreement is detected but not attributed, and both are flagged (`disagreement`). An
excluded gyro is masked from the update, its tests go on against the healthy gyros (its
CUSUM held below 2h, so it returns soon after a fault ends), and it is admitted again after
READMIT_AFTER consecutive tested samples without an alarm (hysteresis: a stepped gyro comes
back once its bias variance, grown while excluded, takes the step).
Samples that are not finite are masked and reported, never used.
"""

import functools
import math
from statistics import NormalDist
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

CUSUM_SHIFT = 0.5  # k: the CUSUM's reference, in standard deviations of u
EWMA_WEIGHT = 1.0 / 64  # l: the variance statistic's weight (a memory of about 64 samples)
READMIT_AFTER = 256  # samples without an alarm before an excluded gyro is used again
KINDS = ("outlier", "drift", "noise", "stuck", "disagreement")


class FaultTests(NamedTuple):
    """The thresholds of the three tests for a per-gyro, per-sample false-alarm rate."""

    outlier: float  # c
    cusum: float  # h
    low: float  # the variance statistic's lower threshold
    high: float  # and upper one

    @classmethod
    def for_rate(cls, p_false_alarm: float) -> "FaultTests":
        p = float(p_false_alarm)
        if not (0.0 < p < 0.1) or not math.isfinite(p):
            raise ValueError(f"`p_false_alarm` must be a probability in (0, 0.1) (per gyro and "
                             f"sample), got {p_false_alarm!r}")
        return cls(*_thresholds(p))


@functools.lru_cache(maxsize=64)
def _thresholds(p: float) -> tuple:
    # the saddlepoint quantiles take a few tenths of a second: once per rate, not per call
    third = p / 3
    c = NormalDist().inv_cdf(1.0 - third / 2)
    return (c, cusum_threshold(2.0 / third), ewma_quantile(third / 2, upper=False),
            ewma_quantile(third / 2, upper=True))


def siegmund_arl(h: float, drift: float) -> float:
    """Siegmund's average run length of a one-sided CUSUM at threshold h on unit-variance
    samples whose mean exceeds the reference by `drift` (negative: no fault)."""
    b = h + 1.166
    if abs(drift) < 1e-9:
        return b * b
    return (math.exp(-2 * drift * b) + 2 * drift * b - 1) / (2 * drift * drift)


def cusum_threshold(arl: float) -> float:
    """The h whose false-alarm ARL (mean 0, reference CUSUM_SHIFT) is `arl` samples."""
    lo, hi = 0.0, 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if siegmund_arl(mid, -CUSUM_SHIFT) < arl else (lo, mid)
    return 0.5 * (lo + hi)


# the EWMA of u^2 is sum_i w_i chi2_1 with w_i = l (1 - l)^i; 60 / l terms hold all but e^-60
_EWMA_WEIGHTS = EWMA_WEIGHT * (1 - EWMA_WEIGHT) ** np.arange(int(60 / EWMA_WEIGHT))


def ewma_tail(x: float, upper: bool) -> float:
    """P(EWMA > x) (`upper`) or P(EWMA < x) of the EWMA of chi-square(1) samples, by the
    Lugannani-Rice saddlepoint approximation on its cumulant generating function
    K(t) = -1/2 sum log(1 - 2 w_i t) (a gamma law of its mean and variance, the first try,
    put 1.7x too much probability above the upper bound at p 1e-3 and 4x at 1e-6)."""
    w = _EWMA_WEIGHTS

    def k1(t):
        return float(np.sum(w / (1 - 2 * w * t)))

    lo, hi = -1e6, 1 / (2 * w.max()) * (1 - 1e-12)  # K'(t) = x, K' increasing
    for _ in range(80):  # 2^-80 of the bracket: t to double precision
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if k1(mid) < x else (lo, mid)
    t = 0.5 * (lo + hi)
    kt = float(-0.5 * np.sum(np.log1p(-2 * w * t)))
    k2 = float(np.sum(2 * w * w / (1 - 2 * w * t) ** 2))
    r = math.copysign(math.sqrt(max(2 * (t * x - kt), 0.0)), t)
    v = t * math.sqrt(k2)
    norm = NormalDist()
    above = 1 - norm.cdf(r) + norm.pdf(r) * (1 / v - 1 / r)
    return above if upper else 1 - above


def ewma_quantile(q: float, upper: bool) -> float:
    """The bound the EWMA of chi-square(1) samples exceeds (`upper`) or falls below with
    probability q (`ewma_tail`, inverted by bisection)."""
    lo, hi = (1.0 + 1e-6, 20.0) if upper else (1e-3, 1.0 - 1e-6)
    for _ in range(60):  # 2^-60 of the bracket: x to double precision
        mid = 0.5 * (lo + hi)
        tail = ewma_tail(mid, upper)
        if upper:
            lo, hi = (mid, hi) if tail > q else (lo, mid)
        else:
            lo, hi = (lo, mid) if tail > q else (mid, hi)
    return 0.5 * (lo + hi)


def innovation_cov(p, r, h=None):
    """S = H P H^T + R; for the array's H = [I | 1] (`h` None, or P without Gauss-Markov
    states) written on P's blocks, without a product."""
    n = r.shape[0]
    if p.shape[0] != n + 1:
        return h @ p @ h.T + r
    cross = p[:n, n]
    return p[:n, :n] + cross[:, None] + cross[None, :] + p[n, n] + r


def parity(e, s, reference):
    """u_i = r_i / sd(r_i) for each gyro, r_i = e_i - the mean of e over the `reference`
    gyros other than i, and whether gyro i has another to be compared with. With a the
    reference's indicator and c_i = sum(a) - a_i, the mean is (a.e - a_i e_i) / c_i and
    var(r_i) = S_ii - 2 ((S a)_i - a_i S_ii) / c_i + (a.S.a - 2 a_i (S a)_i + a_i S_ii) / c_i^2:
    O(N^2) a step, elementwise."""
    a = reference.astype(e.dtype)
    count = jnp.sum(a) - a
    c = jnp.maximum(count, 1.0)
    r = e - (jnp.sum(a * e) - a * e) / c
    var = _residual_var(s, a, c)
    ok = (count > 0) & (var > 0)
    return jnp.where(ok, r / jnp.sqrt(jnp.where(ok, var, 1.0)), 0.0), ok


def _residual_var(s, a, c):
    diag = jnp.diagonal(s)
    sa = jnp.sum(s * a[None, :], axis=-1)
    return diag - 2 * (sa - a * diag) / c + (jnp.sum(a * sa) - 2 * a * sa + a * diag) / (c * c)


def parity_sd(s):
    """sd(r_i) under S with every gyro present and healthy: constant once the filter's
    covariance has converged (`parity_all`)."""
    n = s.shape[0]
    return jnp.sqrt(_residual_var(s, jnp.ones(n, s.dtype), n - 1.0))


def parity_all(e, sd):
    """`parity` with every gyro present and healthy, given `parity_sd`: O(N) a step."""
    n = e.shape[0]
    return (e - (jnp.sum(e) - e) / (n - 1)) / sd


class Statistics(NamedTuple):
    """The tests' running state per gyro."""

    up: jnp.ndarray  # CUSUM upper
    down: jnp.ndarray  # CUSUM lower
    power: jnp.ndarray  # EWMA of u^2
    clean: jnp.ndarray  # samples since the last alarm (int)
    excluded: jnp.ndarray  # bool

    @classmethod
    def start(cls, n: int) -> "Statistics":
        return cls(jnp.zeros(n), jnp.zeros(n), jnp.ones(n), jnp.zeros(n, jnp.int32),
                   jnp.zeros(n, bool))


def fault_step(stats: Statistics, e, s, present, tests: FaultTests):
    """One step of the tests: the new statistics (their `excluded` the gyros masked from
    this step's update) and the kind code (1 + index in KINDS; 0 none) of each exclusion
    that starts here."""
    healthy = present & ~stats.excluded
    reference = jnp.where(jnp.any(healthy), healthy, present)
    u, testable = parity(e, s, reference)
    return tests_step(stats, u, testable & present, present, tests)


def tests_step(stats: Statistics, u, testable, present, tests: FaultTests):
    """`fault_step` from the normalised residuals u and where they are defined."""
    healthy = present & ~stats.excluded
    # an excluded gyro's CUSUM held below 2h: it goes on alarming while the fault lasts, and
    # comes back within about h / k samples of its end, however long the fault was
    cap = jnp.where(stats.excluded, 2 * tests.cusum, jnp.inf)
    up = jnp.where(testable, jnp.minimum(jnp.maximum(stats.up + u - CUSUM_SHIFT, 0.0), cap),
                   stats.up)
    down = jnp.where(testable,
                     jnp.minimum(jnp.maximum(stats.down - u - CUSUM_SHIFT, 0.0), cap),
                     stats.down)
    power = jnp.where(testable, stats.power + EWMA_WEIGHT * (u * u - stats.power), stats.power)
    outlier, drift, noise, stuck = _ratios(u, up, down, power, tests)
    score = jnp.maximum(jnp.maximum(outlier, drift), jnp.maximum(noise, stuck))
    alarm = testable & (score > 1.0)
    kind = jnp.where(score == outlier, 1, jnp.where(score == drift, 2,
                                                    jnp.where(score == noise, 3, 4)))
    # a new exclusion: the healthy gyro furthest beyond (the first of equal ones); where two
    # healthy gyros are left, their residuals are each other's negatives: both, flagged as a
    # disagreement
    candidate = alarm & healthy
    worst = jnp.argmax(jnp.where(candidate, score, -1.0))  # the first of equal ones
    new = candidate & (jnp.arange(u.shape[0]) == worst)
    two_left = jnp.sum(healthy) == 2
    new = jnp.where(two_left, healthy & jnp.any(candidate), new)
    kind = jnp.where(two_left, len(KINDS), kind)
    restart = jnp.any(new)
    # samples passed: only those where the gyro was tested count towards its return
    clean = jnp.where(alarm | new, 0, jnp.where(testable, stats.clean + 1, stats.clean))
    back = stats.excluded & (clean >= READMIT_AFTER)
    excluded = (stats.excluded & ~back) | new
    stats = Statistics(jnp.where(restart, 0.0, up), jnp.where(restart, 0.0, down),
                       jnp.where(restart, 1.0, power), clean, excluded)
    return stats, jnp.where(new, kind, 0).astype(jnp.int8)


def tests_block(stats: Statistics, u, tests: FaultTests):
    """`tests_step` over a block of steps (L, N), for a block that starts with every gyro
    healthy and present: the statistics at its end, and whether any test alarmed in it (then
    the block must be run again step by step: its first alarm excludes a gyro). Without an
    exclusion the recursions are elementwise, so they run as a loop of their own with one
    small kernel a step, beside the filter's (on XLA:CPU a few times cheaper than the
    tests inside the filter's step, and than cumulative sums over the block)."""
    def step(c, uk):
        up, down, power, worst = c
        up = jnp.maximum(up + uk - CUSUM_SHIFT, 0.0)
        down = jnp.maximum(down - uk - CUSUM_SHIFT, 0.0)
        power = power + EWMA_WEIGHT * (uk * uk - power)
        ratios = _ratios(uk, up, down, power, tests)
        worst = jnp.maximum(jnp.maximum(worst, jnp.maximum(ratios[0], ratios[1])),
                            jnp.maximum(ratios[2], ratios[3]))
        return (up, down, power, worst), None

    start = (stats.up, stats.down, stats.power, jnp.zeros_like(stats.power))
    (up, down, power, worst), _ = jax.lax.scan(step, start, u)
    end = Statistics(up, down, power, stats.clean + u.shape[0], stats.excluded)
    return end, jnp.any(worst > 1.0)


def _ratios(u, up, down, power, tests: FaultTests):
    """How far beyond its threshold each test is (> 1: an alarm), per gyro: outlier, drift,
    noise, stuck. Written elementwise, so a step's tests stay one fused loop."""
    return (jnp.abs(u) / tests.outlier, jnp.maximum(up, down) / tests.cusum,
            power / tests.high, tests.low / jnp.maximum(power, 1e-300))


def fault_events(excluded: np.ndarray, started: np.ndarray, nonfinite: np.ndarray) -> list:
    """The runs of exclusion per gyro as dicts (gyro, start, end exclusive, kind), and the
    runs of samples that were not finite (kind "nonfinite"), in order of start."""
    events = []
    for kind_of, mask in ((lambda j, a: KINDS[int(started[a, j]) - 1], excluded),
                          (lambda j, a: "nonfinite", nonfinite)):
        for j in range(mask.shape[1]):
            edges = np.flatnonzero(np.diff(np.r_[0, mask[:, j].astype(np.int8), 0]))
            for a, b in zip(edges[::2], edges[1::2]):
                events.append({"gyro": j, "start": int(a), "end": int(b),
                               "kind": kind_of(j, a)})
    return sorted(events, key=lambda ev: (ev["start"], ev["gyro"]))


FAULT_KINDS = ("step", "ramp", "stuck", "noise", "nan")


def inject_fault(z, gyro: int, start: int, kind: str, size: float = 0.0, *,
                 length: int | None = None, fs: float | None = None, seed=0) -> np.ndarray:
    """A copy of the (T, N) log `z` [u] with a fault on column `gyro` from sample `start`,
    for `length` samples (to the end by default), to test a detection with:

    - `"step"`: `size` [u] added; `"ramp"`: `size` [u/s] times the time since `start`
      (needs `fs` [Hz]); `"stuck"`: the output held at its value at `start`;
    - `"noise"`: white noise of standard deviation `size` [u] added (`seed`: an int or a
      `np.random.Generator`); `"nan"`: NaN samples.
    """
    z = np.array(z, dtype=np.float64, copy=True)
    if z.ndim != 2 or not 0 <= gyro < z.shape[1] or not 0 <= start < z.shape[0]:
        raise ValueError(f"`gyro` and `start` must index the (T, N) log, got {gyro}, {start} "
                         f"for shape {z.shape}")
    stop = z.shape[0] if length is None else min(start + int(length), z.shape[0])
    span = slice(start, stop)
    if kind == "step":
        z[span, gyro] += size
    elif kind == "ramp":
        if fs is None:
            raise ValueError("a ramp needs `fs` [Hz]: its `size` is a rate of change [u/s]")
        z[span, gyro] += size * np.arange(stop - start) / fs
    elif kind == "stuck":
        z[span, gyro] = z[start, gyro]
    elif kind == "noise":
        z[span, gyro] += size * np.random.default_rng(seed).standard_normal(stop - start)
    elif kind == "nan":
        z[span, gyro] = np.nan
    else:
        raise ValueError(f"`kind` must be one of {list(FAULT_KINDS)}, got {kind!r}")
    return z
