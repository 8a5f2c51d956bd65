"""Checks every log reader makes: one row per sample, and the first non-finite value named by
its row and column (unless the caller reads with `nonfinite_kept`: a filter that masks and
reports them)."""

import contextlib
import contextvars

import numpy as np

# set by `nonfinite_kept`: the readers keep NaN and inf instead of refusing them
_KEEP_NONFINITE = contextvars.ContextVar("keep_nonfinite", default=False)


@contextlib.contextmanager
def nonfinite_kept():
    """Within this block the log readers keep NaN and inf values (`fuse --detect-faults`
    masks and reports them) instead of stopping at the first one."""
    token = _KEEP_NONFINITE.set(True)
    try:
        yield
    finally:
        _KEEP_NONFINITE.reset(token)


def check_orientation(path, n_rows: int, n_cols: int) -> None:
    """A log has one row per sample: more columns than rows (or none) is a transposed or empty
    array, which read as it is would give many channels of a few samples."""
    if n_cols == 0 or n_cols > n_rows:
        raise ValueError(f"{path}: {n_rows} rows of {n_cols} columns; a log has one row per "
                         "sample and one column per channel (transposed?)")


_BLOCK_ROWS = 1 << 18  # rows selected and checked at a time


def _finite_columns(path, data, cols, names, header_rows, rows: str = "") -> np.ndarray:
    """`data[:, cols]` as a C-ordered float64 array, the first non-finite value named by its
    row and column. Blocks of rows: no full-size temporary (a 2.4e7 x 2 log took 6 s to read
    with two whole-array copies and a mask, on a machine where touching new memory is slow);
    an array that already is the result (a CSV's, all columns) is checked, not copied.
    `rows`: what a row is where it is not a file's line ("message": a bag's or ULog's)."""
    whole = cols == list(range(data.shape[1]))
    same = (whole and not isinstance(data, np.memmap) and data.dtype == np.float64
            and data.flags.c_contiguous)
    out = data if same else np.empty((data.shape[0], len(cols)))
    for lo in range(0, data.shape[0], _BLOCK_ROWS):
        block = out[lo:lo + _BLOCK_ROWS]
        if not same:
            block[...] = data[lo:lo + _BLOCK_ROWS] if whole else data[lo:lo + _BLOCK_ROWS][:, cols]
        bad = ~np.isfinite(block)
        if bad.any() and not _KEEP_NONFINITE.get():
            row, col = np.argwhere(bad)[0]
            row += lo
            where = (f"{rows} {row + 1}" if rows else
                     f"data row {row + 1} (file line {row + 1 + header_rows})")
            raise ValueError(f"{path}: non-finite value {block[row - lo, col]} at {where}, "
                             f"column {names[cols[col]]!r}")
    return out
