"""A log's sampling from its timestamps: the sensor's sample grid under the stamps.

Host-stamped logs (USB and serial IMUs, ROS drivers, RealSense) stamp each message when the
host reads it, not when the sensor sampled it: a message read late gets an interval of 1.7
periods and the next one of 0.3. Counting every long interval as a dropout throws such a log
away; a dropout is instead a sample index with no message. `sample_clock` recovers that grid:

1. The stamps' offset from a gap-free grid at the median interval, in periods:
   `level_j = (t_j - t_0) / P - j`. Jitter moves single stamps; a dropout of s samples raises
   the level by s for every later message, and a repeated message lowers it by one.
2. A step is where the level of the `_STEP_WINDOW` messages after a point differs from that
   of the ones before by half a period or more, the level of 8 messages being their second
   smallest offset (host stamps run late, in runs: a median of 8 sat late among them). Its
   size is the whole number of periods between the levels around it, and its place the one
   that fits best (L1, an early stamp counting twice); bursts, and dropouts a few samples
   apart, are placed by a dynamic programme over whole-period level paths. Slow clock drift
   moves the level by ppm per message, far below a step in any window, so the grid follows
   drift of any size.
3. Each message's count of missing samples is the steps before it, checked against its own
   stamp once the period is refitted (least squares over that grid) and the drift taken out
   (a low quantile of the offsets over blocks of `_DRIFT_BLOCK` messages): a stamp more than
   a quarter period beyond the jitter a sample's stamp has (0.3 early, 0.7 late) takes the
   count it gives itself. Messages that repeat a grid index (repeated or out-of-order ones)
   are left out and listed. The jitter is each stamp's deviation from the grid after the
   drift, and the drift the spread of the rate over the log's tenths.
"""

import math

import equinox as eqx
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ._args import real

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
# Largest relative difference allowed between a declared rate and the timestamps' own: clock
# drift between a sensor and its logger is ppm to 0.1%; a wrong unit or rate is far beyond.
RATE_TOLERANCE = 0.02
# Largest fraction of the grid that may be missing: dropouts, even periodic ones (one sample
# in 17), leave most of it; stamps that leave more are not a sensor's grid (batches?).
MAX_MISSING_FRACTION = 0.5
# Most intervals that may be zero: a repeated message is rare, while a logger that stamps
# samples in batches repeats every stamp of the batch.
MAX_REPEATED_FRACTION = 0.01
_STEP_WINDOW = 8  # messages on each side of a step whose level it is judged by
# The level of those messages: the second smallest offset of the 8. Host stamps run late, by
# up to most of a period, in runs: the median of 8 sits late then and a cluster of late
# stamps moved it by half a period (a step that was none); the second smallest is an
# on-time stamp unless 7 of the 8 are late, and one early stamp does not move it.
_LEVEL_RANK = 1
_EARLY = 0.3  # [periods] a stamp may run early of its sample (late: up to 1 - _EARLY)
_SLACK = 0.25  # [periods] beyond that, a stamp's own count overrules its steps
_EDGE = 0.25  # [periods] of a whole step a change near either end may lack and count
_DRIFT_BLOCK = 1024  # messages over which the stamps' mean offset (drift) is taken as constant
_LEVEL_BLOCK = 1 << 18  # rows per block of the running levels (bounds their memory)


class SampleClock(eqx.Module):
    """What a log's timestamps say about its sampling: the sensor's grid under the stamps.

    - `rate` [Hz]: the declared rate where one was given, else `measured_rate`.
    - `measured_rate` [Hz]: the sensor's rate by the stamps' clock (the grid's slope).
    - `n_samples`: timestamps read (messages).
    - `grid`: (n_samples,) int64, each message's sample index on the grid (0 for the first),
      -1 for a message left out (`repeated_rows`).
    - `jitter` [s]: rms of stamp minus grid time, after the drift; `worst` [s] the largest.
    - `gap_rows`: the 0-based row of the first message after each dropout;
      `gap_samples` the grid samples missing there, `gap_seconds` [s] the stamps' interval.
    - `repeated_rows`: rows of messages that step back on the grid (a repeated message, or
      one out of order), left out.
    - `drift_ppm`: the measured rate against the declared one [ppm] (0 without one);
      `rate_spread_ppm`: the largest minus the smallest rate over the log's tenths [ppm].
    """

    rate: float
    measured_rate: float
    n_samples: int
    grid: np.ndarray
    jitter: float
    worst: float
    gap_rows: tuple[int, ...]
    gap_samples: tuple[int, ...]
    gap_seconds: tuple[float, ...]
    repeated_rows: tuple[int, ...] = ()
    drift_ppm: float = 0.0
    rate_spread_ppm: float = 0.0

    @property
    def grid_samples(self) -> int:
        """The grid's length: first to last message, present and missing samples."""
        return int(self.grid.max()) + 1

    @property
    def missing(self) -> int:
        """Grid samples without a message."""
        return self.grid_samples - int(np.count_nonzero(self.grid >= 0))

    @property
    def present(self) -> np.ndarray:
        """(grid_samples,) bool: the grid samples a message fills."""
        out = np.zeros(self.grid_samples, bool)
        out[self.grid[self.grid >= 0]] = True
        return out

    @property
    def segments(self) -> list[tuple[int, int]]:
        """The stretches without a dropout as 0-based (start, stop) rows, stop exclusive."""
        edges = [0, *self.gap_rows, self.n_samples]
        return list(zip(edges[:-1], edges[1:]))

    def longest(self) -> tuple[int, int]:
        """The longest stretch without a dropout (the first of equal ones), as `segments`
        gives it, counted in grid samples."""
        def length(s):
            rows = self.grid[s[0]:s[1]]
            rows = rows[rows >= 0]
            return 0 if not rows.size else rows[-1] - rows[0] + 1
        return max(self.segments, key=length)

    def describe(self) -> str:
        gaps = ("no dropouts" if not self.gap_rows else
                f"{self.missing:,} sample(s) missing in {len(self.gap_rows):,} dropout(s)")
        repeated = (f", {len(self.repeated_rows):,} repeated or out-of-order message(s) left "
                    "out" if self.repeated_rows else "")
        return (f"timestamps: {self.measured_rate:.7g} Hz, jitter {_seconds(self.jitter)} rms "
                f"({_seconds(self.worst)} at most), {gaps}{repeated}")

    def to_json(self) -> dict:
        return {"rate": {"value": self.rate, "unit": "Hz"},
                "measured_rate": {"value": self.measured_rate, "unit": "Hz"},
                "drift": {"value": self.drift_ppm, "unit": "ppm"},
                "rate_spread": {"value": self.rate_spread_ppm, "unit": "ppm"},
                "n_samples": self.n_samples,
                "grid_samples": self.grid_samples,
                "missing_samples": self.missing,
                "jitter_rms": {"value": self.jitter, "unit": "s"},
                "jitter_max": {"value": self.worst, "unit": "s"},
                "gaps": [{"row": r, "samples": n, "seconds": s} for r, n, s in
                         zip(self.gap_rows, self.gap_samples, self.gap_seconds)],
                "repeated_rows": list(self.repeated_rows)}


def _seconds(x: float) -> str:
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6)):
        if x >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x / 1e-9:.3g} ns" if x >= 1e-9 else "< 1 ns"


def sample_clock(t, rate=None, *, time_unit: str = "s", name: str = "timestamps",
                 rows: str = "data row") -> SampleClock:
    """The sample grid of a log from its timestamps (the module's docstring says how).

    **Arguments:**

    - `t`: (T,) timestamps, one per message in the order logged, in `time_unit` (`"s"`,
      `"ms"`, `"us"`, `"ns"`); any origin (epoch times are fine: only differences are used).
    - `rate`: the declared sample rate [Hz], checked against the timestamps (within 2%);
      None to take the measured one.
    - `name`: how errors name `t` (a file and column).
    - `rows`: how errors name a message, numbered from 1 ("message" for a bag's).

    **Returns:** a `SampleClock`. Timestamps that are not finite, number fewer than two, go
    back by more than half a period (out of order: sort them first), repeat in batches, or
    leave most of their grid empty raise a ValueError naming the row (1-based).
    """
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time unit must be one of {list(TIME_UNITS)}, got {time_unit!r}")
    t = np.asarray(t)
    if t.ndim != 1 or t.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected one numeric column of timestamps, got shape "
                         f"{t.shape} dtype {t.dtype}")
    if t.shape[0] < 2:
        raise ValueError(f"{name}: {t.shape[0]} timestamp(s); the rate needs at least two")
    bad = np.flatnonzero(~np.isfinite(t)) if t.dtype.kind == "f" else []
    if len(bad):
        raise ValueError(f"{name}: non-finite timestamp {t[bad[0]]} at {rows} {bad[0] + 1}")
    if t.dtype.kind == "u":  # differences of unsigned integers would wrap round
        t = t.astype(np.int64)
    # differences before scaling: epoch nanoseconds keep their resolution
    dt = np.diff(t).astype(np.float64) * TIME_UNITS[time_unit]
    since = np.concatenate([[0.0], np.cumsum(dt)])  # [s] from the first stamp
    positive = dt[dt > 0]
    period = float(np.median(positive)) if positive.size else 0.0
    _check_order(t, dt, period, name, rows)
    if rate is not None:
        rate = real(rate, "rate", "a positive rate [Hz]", lambda v: v > 0)
        _check_rate(1.0 / period, rate, time_unit, name)
    level = since / period - np.arange(t.size)
    grid, repeated = _grid(since, level, _steps(level))
    kept = grid >= 0
    slope, offset = _line(grid[kept], since[kept])
    n_grid = int(grid.max()) + 1
    if n_grid - kept.sum() > MAX_MISSING_FRACTION * n_grid:
        raise ValueError(
            f"{name}: the stamps leave {n_grid - kept.sum():,} of {n_grid:,} samples of their "
            f"grid (one every {_seconds(period)}) empty: they are uneven (a logger stamping "
            "samples in batches?), not a log with dropouts. If the samples themselves are "
            "evenly spaced, give the rate and leave the timestamps out")
    measured = 1.0 / slope
    if rate is not None:
        _check_rate(measured, rate, time_unit, name)
    deviation = since[kept] - (offset + slope * grid[kept])
    deviation -= _drift(deviation)
    # the dropouts as the grid has them (a step back beside a step up leaves no hole)
    rows_kept = np.flatnonzero(kept)
    jumps = np.diff(grid[rows_kept])
    after_gap = np.flatnonzero(jumps > 1)
    gap_rows = rows_kept[after_gap + 1].tolist()
    return SampleClock(
        rate=float(rate if rate is not None else measured), measured_rate=float(measured),
        n_samples=int(t.size), grid=grid,
        jitter=float(math.sqrt(np.mean(deviation * deviation))),
        worst=float(np.max(np.abs(deviation))),
        gap_rows=tuple(int(r) for r in gap_rows),
        gap_samples=tuple(int(j) - 1 for j in jumps[after_gap]),
        gap_seconds=tuple(float(dt[r - 1]) for r in gap_rows),
        repeated_rows=tuple(int(r) for r in repeated),
        drift_ppm=0.0 if rate is None else float((measured / rate - 1.0) * 1e6),
        rate_spread_ppm=_rate_spread(grid[kept], since[kept]))


def _check_order(t, dt, period, name, rows):
    """Refuse stamps that go back by more than half a period (messages out of order, which
    --sort-stamps sorts; a late stamp and an early one next to each other go back by less),
    and stamps repeated in batches (more than MAX_REPEATED_FRACTION of the intervals zero or
    negative: the rate is not in them)."""
    back = np.flatnonzero(dt < -0.5 * period)
    if back.size:
        i = back[0]
        raise ValueError(
            f"{name}: timestamps must increase, but {rows} {i + 2} has {t[i + 1].item()!r} "
            f"after {t[i].item()!r} (out of order: --sort-stamps reads them in timestamp "
            "order)")
    repeated = np.flatnonzero(dt <= 0)
    if period == 0 or repeated.size > max(1.0, MAX_REPEATED_FRACTION * dt.size):
        i = repeated[0]
        raise ValueError(
            f"{name}: timestamps must increase, but {rows} {i + 2} has {t[i + 1].item()!r} "
            f"after {t[i].item()!r}, and {repeated.size:,} of the {dt.size:,} intervals are "
            "not positive (a logger that stamps batches of samples repeats times: give the "
            "rate and leave the timestamps out)")


def _levels(x, h, forward):
    """The `_LEVEL_RANK`-th smallest of x[j : j + h] (`forward`) or of x[j - h : j] for every
    j, x extended by its edge values; in blocks of _LEVEL_BLOCK rows."""
    pad = np.concatenate([np.full(h, x[0]), x, np.full(h, x[-1])])
    windows = sliding_window_view(pad, h)  # windows[i] = pad[i : i + h] = x[i - h : i]
    shift = h if forward else 0
    out = np.empty(x.size)
    for lo in range(0, x.size, _LEVEL_BLOCK):
        hi = min(lo + _LEVEL_BLOCK, x.size)
        block = np.partition(windows[lo + shift:hi + shift], _LEVEL_RANK, axis=1)
        out[lo:hi] = block[:, _LEVEL_RANK]
    return out


def _steps(level) -> list[tuple[int, int]]:
    """(row, size) of every whole-period step of `level`: the first row at the new level and
    the periods it rose (a dropout) or fell (a repeated message)."""
    h = _STEP_WINDOW
    n = level.size
    forward, backward = _levels(level, h, True), _levels(level, h, False)
    candidates = np.flatnonzero(np.abs(forward - backward) >= 0.5)
    candidates = candidates[candidates > 0]
    if not candidates.size:
        return []
    breaks = np.flatnonzero(np.diff(candidates) > 1) + 1
    firsts = candidates[np.r_[0, breaks]]
    lasts = candidates[np.r_[breaks - 1, candidates.size - 1]]
    # the levels before and after a run of candidate rows: the medians of the h rows on
    # either side of it
    before = backward[firsts]
    after = forward[np.minimum(lasts + 1, n - 1)]
    lo, hi = np.maximum(firsts - h, 0), np.minimum(lasts + h + 1, n)
    # runs whose windows overlap share the level between them: the sizes then add up to the
    # whole change (a dropout next to a repeated message)
    close = np.flatnonzero(lo[1:] < hi[:-1]) + 1
    before[close] = after[close - 1]
    # within h messages of an end one side is a few stamps only, and a late or early one
    # there could pass for a step: a change counts from 1 - _EDGE periods on (a last stamp
    # 0.7 late is no dropout, one 0.2 early after a missing sample is one; a first interval
    # of 9 periods is 8 samples missing)
    near_end = (firsts - h < 0) | (lasts + h + 1 > n)
    change = after - before
    size = np.where(near_end, np.floor(change + _EDGE) * (change > 0)
                    + np.ceil(change - _EDGE) * (change < 0), np.rint(change)).astype(np.int64)
    # one step each: a single dropout or repeat, or a long pause (not searched for two)
    single = (np.abs(size) == 1) | (np.abs(size) > 2 * h)
    steps = list(zip(_place_single(level, lo[single], hi[single], before[single],
                                   size[single]).tolist(), size[single].tolist()))
    for k in np.flatnonzero(~single & (size != 0)).tolist():
        steps += [(int(lo[k]) + p, s) for p, s in _place(level[lo[k]:hi[k]] - before[k],
                                                          int(size[k]))]
    return sorted(steps)


def _place_single(level, lo, hi, before, size):
    """The row of each single step (of `size` periods: one, or a long pause), all at once, on
    the rows [lo, hi) of each: the row that fits best (L1, an early stamp counting twice), in
    blocks of about 2^22 numbers."""
    rows = np.empty(lo.size, np.int64)
    if not lo.size:
        return rows
    width = int((hi - lo).max())
    block = max(1, (1 << 22) // width)
    at = np.arange(width)
    for k in range(0, lo.size, block):
        sl = slice(k, k + block)
        idx = lo[sl, None] + at[None, :]
        valid = idx < hi[sl, None]
        seg = level[np.minimum(idx, level.size - 1)] - before[sl, None]
        stay = np.cumsum(np.where(valid, _misfit(seg), 0.0), axis=1)
        move = np.cumsum(np.where(valid, _misfit(seg - size[sl, None]), 0.0), axis=1)
        # the step at row p = 1 .. len - 1: rows before p stay, rows from p move
        cost = stay[:, :-1] + (move[:, -1:] - move[:, :-1])
        cost = np.where(valid[:, 1:], cost, np.inf)
        rows[sl] = lo[sl] + 1 + np.argmin(cost, axis=1)
    return rows


_STEP_COST = 0.5  # [periods] of misfit a further step must remove to be placed


def _place(seg, size) -> list[tuple[int, int]]:
    """Where in `seg` (levels less the level before) a burst of `size` periods falls
    (2 <= |size| <= 2 _STEP_WINDOW: a burst, or dropouts a few samples apart), as [(row in
    seg, step)], the steps adding up to `size`: the monotone whole-period level path that
    fits best (L1, an early stamp counting twice), each step after the first costing
    _STEP_COST (the message between two single dropouts sits a whole period off either
    level). Single steps are placed by `_place_single`."""
    # dynamic programming over (row, level), levels 0 .. |size| in the step's direction, in
    # plain floats: the segments are a few dozen rows and levels
    sign = 1 if size > 0 else -1
    seg = [float(v) for v in seg]
    levels = [sign * v for v in range(abs(size) + 1)]

    def misfit(r):
        return r if r >= 0 else -2.0 * r

    cost = [misfit(seg[0])] + [math.inf] * abs(size)
    came = []
    for r in seg[1:]:
        best, best_at, new, back = math.inf, -1, [], []
        for v, c in enumerate(cost):  # from level v itself, or a step from the best below
            rise = best + _STEP_COST
            if rise < c:
                new.append(rise + misfit(r - levels[v]))
                back.append(best_at)
            else:
                new.append(c + misfit(r - levels[v]))
                back.append(v)
            if c < best:
                best, best_at = c, v
        cost = new
        came.append(back)
    path = [abs(size)]
    for back in reversed(came):
        path.append(back[path[-1]])
    path = path[::-1]
    return [(i, sign * (path[i] - path[i - 1])) for i in range(1, len(seg))
            if path[i] != path[i - 1]]


def _misfit(r):
    """The cost of a stamp `r` periods after its grid time: |r|, twice that for an early one.
    A host stamps a message when it reads it, so stamps run late (transport delays) far more
    than early: a stamp 0.6 period after one grid time and 0.4 before the next belongs to the
    first (a message read late just before a dropout)."""
    return np.where(r >= 0, r, -2.0 * r)


def _grid(since, level, steps):
    """Each row's grid index, and the rows left out (messages that repeat a grid index already
    taken: a repeated message, or one out of order).

    The steps give each row's missing samples before it, with them the period (the
    stamps' least-squares slope over the grid: the median interval is off by 1e-4 under
    jitter, a tenth of a period per 1000 rows) and the stamps' slow offset from that grid
    (the drift: a low quantile of the offsets over blocks of _DRIFT_BLOCK rows, where
    on-time stamps are). A row whose stamp then sits more than _SLACK beyond the jitter a
    sample's stamp has (_EARLY early, 1 - _EARLY late) takes the count its own stamp gives:
    rows next to several dropouts, which the steps may place a row off."""
    n = level.size
    shift = np.zeros(n, np.int64)
    for row, size in steps:
        shift[row] += size
    counted = np.cumsum(shift)
    rows = np.arange(n, dtype=np.int64)
    slope, start = _line(rows + counted, since)
    level = (since - start) / slope - rows  # against the refined period
    offset = _drift(level - counted, quantile=25)
    off = level - offset - counted
    wrong = (off >= 1.0 - _EARLY + _SLACK) | (off < -_EARLY - _SLACK)
    missing = counted + np.where(wrong, np.floor(off + _EARLY), 0.0).astype(np.int64)
    grid = rows + missing
    # a step back of s at row p: rows p .. p + s - 1 repeat indices of earlier rows
    taken = np.maximum.accumulate(grid)
    repeated = np.flatnonzero(np.r_[False, grid[1:] <= taken[:-1]])
    grid[repeated] = -1
    kept = np.flatnonzero(grid >= 0)
    grid[kept] -= grid[kept[0]]
    return grid, repeated


def _line(x, y):
    """Least-squares slope and intercept of y over x (centred, for precision)."""
    xm, ym = x.mean(), y.mean()
    dx = x - xm
    slope = float(np.dot(dx, y - ym) / np.dot(dx, dx))
    return slope, float(ym - slope * xm)


def _drift(deviation, quantile=50):
    """The stamps' slow offset from the straight grid (clock drift that varies over the log):
    the `quantile` (percent) of the deviations in each block of _DRIFT_BLOCK messages,
    interpolated between blocks; one block's for a shorter log."""
    if deviation.size < 2 * _DRIFT_BLOCK:
        return np.full_like(deviation, np.percentile(deviation, quantile))
    whole = deviation.size // _DRIFT_BLOCK * _DRIFT_BLOCK  # the rest joins the last block
    levels = np.percentile(deviation[:whole].reshape(-1, _DRIFT_BLOCK), quantile, axis=1)
    centres = (np.arange(levels.size) + 0.5) * _DRIFT_BLOCK - 0.5
    return np.interp(np.arange(deviation.size), centres, levels)


def _rate_spread(grid, since) -> float:
    """Largest minus smallest rate [ppm of the mean rate] over the log's tenths (each fitted
    as a line); 0 for a log shorter than ten drift blocks."""
    if grid.size < 10 * _DRIFT_BLOCK:
        return 0.0
    parts = np.array_split(np.arange(grid.size), 10)
    rates = np.array([1.0 / _line(grid[p], since[p])[0] for p in parts])
    return float((rates.max() - rates.min()) / rates.mean() * 1e6)


def _check_rate(measured, rate, time_unit, name):
    if abs(measured / rate - 1.0) <= RATE_TOLERANCE:
        return
    hint = ""
    for unit, scale in TIME_UNITS.items():
        if unit != time_unit and abs(measured * TIME_UNITS[time_unit] / scale / rate - 1) < 0.1:
            hint = f" (are the timestamps in {unit}?)"
    raise ValueError(f"{name}: the timestamps give {measured:.6g} Hz but the rate is {rate:g} "
                     f"Hz{hint}")
