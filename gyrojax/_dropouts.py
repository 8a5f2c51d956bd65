"""The Allan variance of a log on its sample grid with dropouts (grid samples without a
message): which windows hold a missing sample, which dropouts are filled, and, per tau,
whether the estimate skips or interpolates. The in-memory and the out-of-core paths both
work from the sorted indices of the missing samples, so a log gives the same numbers either
way.

- `"skip"`: exact and unbiased: only the second differences whose 2m samples are all present
  are summed, and each tau's EDF is that of a gap-free log with as many windows
  (conservative where the windows fall in separate runs, which are less correlated). A tau
  left without a window is left out. A missing sample is given the mean of the present ones,
  so it adds nothing to the mean-removed phase, and the windows over it are masked.
- `"interpolate"`: each dropout of at most MAX_INTERPOLATED samples filled by the straight
  line between its neighbours, then every window used that holds no longer one. The bias
  grows with the fraction p of samples filled; for white rate noise it is -1.5 p of the AVAR
  at m = 1 (a filled sample, the mean of its neighbours, takes 3/4 of the variance from the
  two differences it enters) and +1.5 p at long taus (its neighbours carry its weight:
  variance 4.5 for 3 inside a cluster); the correlated terms, which a straight line follows,
  less (`benchmarks/bench_dropouts.py` measures it). The EDF is a gap-free log's.
- `"auto"`: each tau skips where it keeps at least `_SKIP_KEEPS` of a gap-free log's windows,
  and interpolates where it would keep fewer: periodic dropouts, or one near the middle,
  leave the long taus almost no window.
"""

from typing import NamedTuple

import numpy as np

GAP_METHODS = ("skip", "interpolate", "auto")
# auto: a tau whose windows without a missing sample number fewer than this fraction of a
# gap-free log's takes the interpolated estimate (one dropout in the middle of a log leaves
# the longest taus 2 windows of their T / 2)
_SKIP_KEEPS = 0.5
# dropouts longer than this many samples are never interpolated (a straight line through a
# long pause is no estimate of the rate there)
MAX_INTERPOLATED = 16


class Dropouts(NamedTuple):
    """The missing samples of a grid of `n` samples: `missing`, their sorted int64 indices."""

    n: int
    missing: np.ndarray

    @classmethod
    def from_present(cls, present: np.ndarray) -> "Dropouts":
        """The dropouts of a (T,) bool mask, False at the missing samples."""
        return cls(present.size, np.flatnonzero(~present).astype(np.int64))

    def runs(self) -> tuple[np.ndarray, np.ndarray]:
        """(starts, lengths) of the runs of consecutive missing samples."""
        if not self.missing.size:
            return self.missing, self.missing
        breaks = np.flatnonzero(np.diff(self.missing) != 1) + 1
        first = np.r_[0, breaks].astype(np.int64)
        return self.missing[first], np.diff(np.r_[first, self.missing.size])

    def short_runs(self) -> tuple[np.ndarray, np.ndarray]:
        """(starts, lengths) of the dropouts of at most MAX_INTERPOLATED samples."""
        starts, lengths = self.runs()
        short = lengths <= MAX_INTERPOLATED
        return starts[short], lengths[short]

    def after_fill(self) -> "Dropouts":
        """The samples still missing once the short dropouts are filled."""
        starts, lengths = self.runs()
        long = lengths > MAX_INTERPOLATED
        return Dropouts(self.n, run_indices(starts[long], lengths[long]))

    def clean_windows(self, ms: np.ndarray) -> np.ndarray:
        """For each cluster size m, the windows of 2m samples (k = 0 .. n - 2m) that hold no
        missing sample: sum over the runs of present samples of max(run - 2m + 1, 0)."""
        runs = np.diff(np.r_[-1, self.missing, self.n]) - 1
        return np.array([np.maximum(runs - 2 * m + 1, 0).sum() for m in np.asarray(ms)],
                        dtype=np.int64)

    def free(self, lo: int, length: int) -> np.ndarray:
        """free[k - lo] for k = lo .. lo + length - 1: how many samples from k on are present
        before the next missing one (zero past the grid), the mask `second_difference_sums`
        takes: window k of cluster size m holds no missing sample exactly where
        free >= 2m. Computed in blocks: 4 or 8 bytes a sample, whatever the dropouts."""
        out = np.empty(length, np.int32 if self.n < 2**31 else np.int64)
        i0, i1 = np.searchsorted(self.missing, [lo, lo + length])
        # the missing samples in the range, and the first one after it (or the grid's end)
        ahead = np.append(self.missing[i0:i1],
                          self.missing[i1] if i1 < self.missing.size else self.n)
        for a in range(lo, lo + length, _FREE_BLOCK):
            k = np.arange(a, min(a + _FREE_BLOCK, lo + length), dtype=np.int64)
            nxt = ahead[np.searchsorted(ahead[:-1], k)]
            out[a - lo : a - lo + k.size] = np.maximum(nxt - k, 0)
        return out


_FREE_BLOCK = 1 << 20


def run_indices(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The indices of the runs (starts, lengths), concatenated."""
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return (np.repeat(starts, lengths) + offsets).astype(np.int64)


def fill_short(x: np.ndarray, lo: int, starts: np.ndarray, lengths: np.ndarray) -> None:
    """Fill, in place, the rows of (R, C) `x` (grid rows lo .. lo + R - 1) that lie in the
    runs (starts, lengths; in order) whose two neighbours are rows of `x`, by the straight
    line between those neighbours. The arithmetic depends on grid indices only, so a run gets
    the same numbers from any window that holds it."""
    i0, i1 = np.searchsorted(starts, [lo + 1, lo + len(x)])  # the runs that may fit
    s, n = starts[i0:i1], lengths[i0:i1]
    inside = s + n < lo + len(x)
    s, n = s[inside], n[inside]
    at = run_indices(s, n)
    left, right = np.repeat(s - 1, n), np.repeat(s + n, n)
    w = ((at - left) / (right - left))[:, None]
    a, b = x[left - lo], x[right - lo]
    x[at - lo] = a + w * (b - a)


def check_grid(grid, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """(the rows placed, their grid samples), int64, from `grid` (`SampleClock.grid`: each
    of the n_rows rows' sample index, -1 for a row left out), or a clear error."""
    grid = np.asarray(grid)
    if grid.shape != (n_rows,) or grid.dtype.kind not in "iu":
        raise ValueError(f"`grid` must be the (T,) integer grid index of each of the {n_rows} "
                         f"rows (-1 for one left out), got {grid.dtype} {grid.shape}")
    grid = grid.astype(np.int64)
    rows = np.flatnonzero(grid >= 0)
    at = grid[rows]
    if not at.size or np.any(np.diff(at) <= 0):
        raise ValueError("`grid` must place at least one row, and its rows (those not -1) on "
                         "increasing grid samples (`SampleClock.grid`)")
    return rows, at


class Plan(NamedTuple):
    """Per cluster size: `use_fill` (the interpolated estimate), `n_terms` (the windows its
    sum holds), `keep` (it has one)."""

    use_fill: np.ndarray
    n_terms: np.ndarray
    keep: np.ndarray


def plan(dropouts: Dropouts, ms: np.ndarray, gaps: str) -> Plan:
    """Which estimate each cluster size takes, and its windows (the module's docstring)."""
    full = dropouts.n + 1 - 2 * ms
    kept = dropouts.clean_windows(ms)
    filled = dropouts.after_fill()
    can_fill = filled.missing.size < dropouts.missing.size
    kept_filled = filled.clean_windows(ms)
    use_fill = (np.zeros(ms.size, bool) if gaps == "skip" or not can_fill else
                np.ones(ms.size, bool) if gaps == "interpolate" else
                (kept < _SKIP_KEEPS * full) & (kept_filled > kept))
    n_terms = np.where(use_fill, kept_filled, kept)
    keep = n_terms > 0
    if not np.any(keep):
        raise ValueError(f"every window of every tau holds a missing sample "
                         f"({dropouts.missing.size:,} of the log's samples are missing, in "
                         "dropouts too long to interpolate): analyse a stretch without them")
    return Plan(use_fill, n_terms, keep)


def check_ends(dropouts: Dropouts) -> None:
    """A log starts and ends with a message: its first and last grid samples are present."""
    if dropouts.missing.size and (dropouts.missing[0] == 0
                                  or dropouts.missing[-1] == dropouts.n - 1):
        raise ValueError("`present` must be True at the first and last sample (a log starts "
                         "and ends with a message; a `grid` starts at 0)")


def set_rows(x: np.ndarray, lo: int, missing: np.ndarray, value) -> None:
    """Set, in place, the rows of `x` (grid rows lo .. lo + len(x) - 1) that are `missing`."""
    i0, i1 = np.searchsorted(missing, [lo, lo + len(x)])
    x[missing[i0:i1] - lo] = value
