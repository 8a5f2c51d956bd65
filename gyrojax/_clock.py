"""A log's sampling from its timestamps: the rate, the jitter, and the gaps that would make a
cumsum-based Allan variance (or a filter stepping at a fixed rate) silently wrong."""

import math

import equinox as eqx
import numpy as np

from ._args import real

TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
# Largest relative difference allowed between a declared rate and the timestamps' own: clock
# drift between a sensor and its logger is ppm to 0.1%; a wrong unit or rate is far beyond.
RATE_TOLERANCE = 0.02
# Most intervals that may be gaps: dropouts are rare, while a logger that stamps samples in
# batches makes every k-th interval long (and the short ones give a rate k times too high).
MAX_GAP_FRACTION = 0.01


class SampleClock(eqx.Module):
    """What a log's timestamps say about its sampling.

    - `rate` [Hz]: the declared rate where one was given, else `measured_rate`.
    - `measured_rate` [Hz]: intervals per second over the intervals that are not gaps.
    - `n_samples`: timestamps read.
    - `jitter` [s]: rms deviation of those intervals from 1 / `measured_rate`; `worst` [s]
      the largest.
    - `gap_rows`: the 0-based row of the first sample after each gap (an interval longer
      than `gap` times the nominal one); `gap_seconds` [s] each gap's interval.
    """

    rate: float
    measured_rate: float
    n_samples: int
    jitter: float
    worst: float
    gap_rows: tuple[int, ...]
    gap_seconds: tuple[float, ...]

    @property
    def segments(self) -> list[tuple[int, int]]:
        """The gap-free stretches as 0-based (start, stop) rows, stop exclusive."""
        edges = [0, *self.gap_rows, self.n_samples]
        return list(zip(edges[:-1], edges[1:]))

    def longest(self) -> tuple[int, int]:
        """The longest gap-free stretch (the first of equal ones), as `segments` gives it."""
        return max(self.segments, key=lambda s: s[1] - s[0])

    @property
    def missing(self) -> int:
        """Samples missing in the gaps, at the nominal rate."""
        return sum(max(round(g * self.rate) - 1, 1) for g in self.gap_seconds)

    def describe(self) -> str:
        gaps = ("no gaps" if not self.gap_rows else
                f"{len(self.gap_rows)} gap(s), about {self.missing:,} sample(s) missing")
        return (f"timestamps: {self.measured_rate:.6g} Hz, jitter {_seconds(self.jitter)} rms "
                f"({_seconds(self.worst)} at most), {gaps}")

    def to_json(self) -> dict:
        return {"rate": {"value": self.rate, "unit": "Hz"},
                "measured_rate": {"value": self.measured_rate, "unit": "Hz"},
                "n_samples": self.n_samples,
                "jitter_rms": {"value": self.jitter, "unit": "s"},
                "jitter_max": {"value": self.worst, "unit": "s"},
                "gaps": [{"row": r, "seconds": s} for r, s in zip(self.gap_rows,
                                                                   self.gap_seconds)]}


def _seconds(x: float) -> str:
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6)):
        if x >= scale:
            return f"{x / scale:.3g} {unit}"
    return f"{x / 1e-9:.3g} ns" if x >= 1e-9 else "< 1 ns"


def sample_clock(t, rate=None, *, time_unit: str = "s", gap: float = 1.5,
                 name: str = "timestamps", rows: str = "data row") -> SampleClock:
    """The sampling of a log from its timestamps.

    **Arguments:**

    - `t`: (T,) timestamps, one per sample, in `time_unit` (`"s"`, `"ms"`, `"us"`, `"ns"`);
      any origin (epoch times are fine: only differences are used).
    - `rate`: the declared sample rate [Hz], checked against the timestamps (within 2%);
      None to take the measured one.
    - `gap`: an interval longer than `gap` times the nominal interval (1 / `rate`, or the
      median interval) is a gap: samples are missing there.
    - `name`: how errors name `t` (a file and column).
    - `rows`: how errors name a sample, numbered from 1 ("message" for a bag's).

    **Returns:** a `SampleClock`. Timestamps that repeat or go backwards, are not finite, or
    number fewer than two raise a ValueError naming the row (1-based data rows).
    """
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time unit must be one of {list(TIME_UNITS)}, got {time_unit!r}")
    gap = real(gap, "gap", "a factor above 1", lambda v: v > 1.0)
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
    back = np.flatnonzero(dt <= 0)
    if len(back):
        i = back[0]
        raise ValueError(
            f"{name}: timestamps must increase, but {rows} {i + 2} has {t[i + 1].item()!r} "
            f"after {t[i].item()!r} (" + (
                "out of order: --sort-stamps reads them in timestamp order" if dt[i] < 0 else
                "a logger that stamps batches of samples repeats times: give the rate and "
                "leave the timestamps out") + ")")
    median_rate = 1.0 / float(np.median(dt))
    if rate is not None:
        rate = real(rate, "rate", "a positive rate [Hz]", lambda v: v > 0)
        _check_rate(median_rate, rate, time_unit, name)
    nominal = 1.0 / (rate if rate is not None else median_rate)
    is_gap = dt > gap * nominal
    if np.mean(is_gap) > MAX_GAP_FRACTION:
        raise ValueError(
            f"{name}: {int(np.sum(is_gap)):,} of the {dt.size:,} intervals are longer than "
            f"{gap:g} x the nominal {_seconds(nominal)}: the timestamps are uneven (a logger "
            "stamping samples in batches?), not a log with a few dropouts. If the samples "
            "themselves are evenly spaced, give the rate and leave the timestamps out")
    kept = dt[~is_gap]
    measured = kept.size / float(np.sum(kept))
    if rate is not None:
        _check_rate(measured, rate, time_unit, name)
    dev = kept - 1.0 / measured
    rows = np.flatnonzero(is_gap) + 1
    return SampleClock(rate=float(rate if rate is not None else measured),
                       measured_rate=float(measured), n_samples=int(t.shape[0]),
                       jitter=float(math.sqrt(np.mean(dev * dev))),
                       worst=float(np.max(np.abs(dev))),
                       gap_rows=tuple(int(r) for r in rows),
                       gap_seconds=tuple(float(s) for s in dt[is_gap]))


def _check_rate(measured, rate, time_unit, name):
    if abs(measured / rate - 1.0) <= RATE_TOLERANCE:
        return
    hint = ""
    for unit, scale in TIME_UNITS.items():
        if unit != time_unit and abs(measured * TIME_UNITS[time_unit] / scale / rate - 1) < 0.1:
            hint = f" (are the timestamps in {unit}?)"
    raise ValueError(f"{name}: the timestamps give {measured:.6g} Hz but the rate is {rate:g} "
                     f"Hz{hint}")
