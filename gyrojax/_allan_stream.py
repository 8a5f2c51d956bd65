"""Out-of-core Allan variance: logs read from disk in chunks, with memory bounded by the chunk.

Pass 1 reads the log for its mean (and rejects NaN/inf, naming the row and column). Pass 2
writes the mean-removed phase theta to a temporary file. Then, window by window, the cluster
sizes with 2m <= chunk are evaluated by the in-memory kernel on one phase window, and the larger
ones from their three shifted windows. Peak memory is a few chunks, whatever the log length.

A log with dropouts (`present`) keeps the sorted indices of its missing samples in memory
(8 bytes each; rows placed on their `grid`, 16 bytes a row besides); each window's mask of
second differences without one comes from them (`Dropouts.free`), for the small and the
large clusters alike. Filled dropouts read each
chunk with the MAX_INTERPOLATED + 1 samples on either side, so a dropout across a chunk edge
gets the same line as in memory. `gaps="auto"` runs the passes once for the taus that skip
and once for those that interpolate.
"""

import os
import tempfile

import numpy as np

from ._allan_kernel import (
    CHUNK,
    PHASE_BLOCK,
    add_carries,
    exact_mean,
    local_phase,
    phase_rows_empty,
    second_difference_sums,
    subblock_sums,
)
from ._args import first_nonfinite
from ._dropouts import (
    MAX_INTERPOLATED,
    Dropouts,
    check_ends,
    check_grid,
    fill_short,
    plan,
    run_indices,
    set_rows,
)
from ._io import check_orientation
from ._tau_grid import cluster_sizes

DEFAULT_CHUNK = 1 << 20

# A .npy log larger than this as float64 is read out of core (the in-memory path holds a few
# copies of it); a chunk size asks for that at any size.
IN_MEMORY_BYTES = 1 << 30


def npy_shape(path) -> tuple | None:
    """The shape of a .npy file from its header, None where it is not one or cannot be read
    (the reader that follows reports why)."""
    if not str(path).lower().endswith(".npy"):
        return None
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False).shape
    except (ValueError, OSError):
        return None


def reads_out_of_core(shape: tuple | None, chunk_size) -> bool:
    """Whether a log of `shape` (`npy_shape`) is read out of core: a 1-D or 2-D .npy, with a
    chunk size asked for or larger than IN_MEMORY_BYTES as float64."""
    return shape is not None and len(shape) in (1, 2) and (
        chunk_size is not None or 8 * int(np.prod(shape)) > IN_MEMORY_BYTES)


class _NpyFile:
    """Row blocks of a 1-D or 2-D C-ordered `.npy` file, read with plain file I/O (no mmap)."""

    def __init__(self, path, columns=None):
        self.path = os.fspath(path)
        try:
            self._file = open(self.path, "rb")
        except OSError as e:
            raise ValueError(f"cannot open rate log {self.path!r}: {e.strerror}") from None
        try:
            version = np.lib.format.read_magic(self._file)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(self._file)
        except ValueError as e:
            self._file.close()
            raise ValueError(f"{self.path!r} is not a valid .npy file: {e}") from None
        if fortran or len(shape) not in (1, 2) or dtype.kind not in "fiu":
            self._file.close()
            raise ValueError(
                f"{self.path!r}: expected a C-ordered numeric array of shape (T,) or (T, C), "
                f"got shape {shape}, dtype {dtype}, fortran_order={fortran}"
            )
        self.n_rows = shape[0]
        self._width = 1 if len(shape) == 1 else shape[1]
        try:
            if self.n_rows:
                check_orientation(self.path, self.n_rows, self._width)
            self._cols = _column_indices(columns, self._width, self.path)
        except ValueError:
            self._file.close()
            raise
        self.one_d = len(shape) == 1 or (columns is not None and np.ndim(columns) == 0)
        self.n_cols = len(self._cols)
        self.dtype = dtype
        self._offset = self._file.tell()

    def read(self, lo: int, hi: int) -> np.ndarray:
        row_bytes = self._width * self.dtype.itemsize
        self._file.seek(self._offset + lo * row_bytes)
        block = np.fromfile(self._file, dtype=self.dtype, count=(hi - lo) * self._width)
        if block.size != (hi - lo) * self._width:
            raise ValueError(f"{self.path!r} is truncated: rows {lo}..{hi} could not be read")
        block = block.reshape(hi - lo, self._width)
        if self._cols != list(range(self._width)):  # a subset, or a new order
            block = block[:, self._cols]
        return block.astype(np.float64)

    def row_of(self, index: int) -> int:
        return index

    def col_of(self, j: int) -> int:
        """The file's column index of column j of the blocks read."""
        return self._cols[j]

    def close(self):
        self._file.close()


class _MemmapSource:
    """Row blocks of an `np.memmap` (reads go through the page cache)."""

    def __init__(self, mm: np.memmap, columns=None):
        if mm.ndim not in (1, 2) or mm.dtype.kind not in "fiu":
            raise ValueError(f"`rate` memmap must be numeric (T,) or (T, C), got {mm.shape}")
        self.path = getattr(mm, "filename", "memmap")
        self._mm = mm if mm.ndim == 2 else mm[:, None]
        self._cols = _column_indices(columns, self._mm.shape[1], self.path)
        self.one_d = mm.ndim == 1 or (columns is not None and np.ndim(columns) == 0)
        self.n_rows, self.n_cols = self._mm.shape[0], len(self._cols)

    def read(self, lo: int, hi: int) -> np.ndarray:
        block = self._mm[lo:hi]
        if self._cols != list(range(self._mm.shape[1])):
            block = block[:, self._cols]
        return np.array(block, dtype=np.float64)

    def row_of(self, index: int) -> int:
        return index

    def col_of(self, j: int) -> int:
        return self._cols[j]

    def close(self):
        pass


class _OnGrid:
    """A source's rows placed on the sensor's sample grid: grid sample g holds the row whose
    `grid` index (`SampleClock.grid`) is g, and NaN where no row is (a dropout, which
    `dropouts` lists). Rows at -1 (repeated or out-of-order messages) are left out, but
    checked as every row is. Holds 16 bytes a row (the rows placed and their samples)."""

    def __init__(self, source, grid):
        self._source, self.path, self.one_d = source, source.path, source.one_d
        self.n_cols = source.n_cols
        self._rows, self._at = check_grid(grid, source.n_rows)
        self.n_rows = int(self._at[-1]) + 1

    def dropouts(self) -> Dropouts:
        """The grid samples no row lands on."""
        before = np.r_[-1, self._at]
        gap = np.diff(before) - 1
        return Dropouts(self.n_rows, run_indices(before[:-1][gap > 0] + 1, gap[gap > 0]))

    def read(self, lo: int, hi: int) -> np.ndarray:
        i0, i1 = np.searchsorted(self._at, [lo, hi])
        out = np.full((hi - lo, self.n_cols), np.nan)
        if i1 > i0:
            r0, r1 = int(self._rows[i0]), int(self._rows[i1 - 1]) + 1
            block = self._source.read(r0, r1)
            where = first_nonfinite(block, r0)  # the rows left out among them too
            if where is not None:
                raise ValueError(nonfinite_message(self.path, where[0], self.col_of(where[1])))
            out[self._at[i0:i1] - lo] = block[self._rows[i0:i1] - r0]
        return out

    def row_of(self, index: int) -> int:
        """The source row at grid sample `index`."""
        return int(self._rows[np.searchsorted(self._at, index)])

    def col_of(self, j: int) -> int:
        return self._source.col_of(j)

    def close(self):
        self._source.close()


def nonfinite_message(path, row: int, column: int) -> str:
    return (f"rate log {path!r} contains NaN or inf at data row {row + 1} (index {row}), "
            f"column index {column}")


class _PhaseFile:
    """The phase theta_0..theta_T (plus zero padding) of a log, in a temporary file."""

    def __init__(self, n_cols: int):
        self.n_cols = n_cols
        self._file = tempfile.TemporaryFile()
        self.n_rows = 0

    def append(self, rows: np.ndarray):
        try:
            self._file.write(np.ascontiguousarray(rows, dtype=np.float64).tobytes())
        except OSError as e:
            raise OSError(f"cannot write the temporary phase file: {e.strerror}") from None
        self.n_rows += rows.shape[0]

    def read(self, lo: int, length: int) -> np.ndarray:
        """Rows lo..lo+length, zero-filled past the end."""
        hi = min(lo + length, self.n_rows)
        got = np.empty((0, self.n_cols))
        if hi > lo:
            self._file.seek(lo * self.n_cols * 8)
            got = np.fromfile(self._file, dtype=np.float64, count=(hi - lo) * self.n_cols)
            got = got.reshape(hi - lo, self.n_cols)
        if hi - lo == length:
            return got
        out = np.zeros((length, self.n_cols))
        out[: got.shape[0]] = got
        return out

    def close(self):
        self._file.close()


def check_chunk_size(chunk_size, name: str = "`chunk_size`") -> int:
    """The samples per read, a positive multiple of PHASE_BLOCK (the phase's block size)."""
    block = int(chunk_size)
    if block < PHASE_BLOCK or block % PHASE_BLOCK:
        raise ValueError(f"{name} must be a positive multiple of {PHASE_BLOCK} samples, got "
                         f"{chunk_size}")
    return block


def _column_indices(columns, width: int, path) -> list[int]:
    """0-based column indices (an int, or a sequence of them) of a log `width` columns wide."""
    if columns is None:
        return list(range(width))
    cols = [columns] if np.ndim(columns) == 0 else list(columns)
    bad = [c for c in cols if isinstance(c, bool) or not isinstance(c, (int, np.integer))
           or not -width <= c < width]
    if bad or not cols:
        raise ValueError(f"{path!r}: `columns` must be 0-based indices of its {width} "
                         f"column(s), got {columns!r}")
    return [int(c) % width for c in cols]


def read_column(path, column: int, block: int = DEFAULT_CHUNK) -> np.ndarray:
    """One column of a .npy log as float64, read in blocks (the others never in memory)."""
    source = _NpyFile(path, column)
    try:
        out = np.empty(source.n_rows)
        for lo in range(0, source.n_rows, block):
            hi = min(lo + block, source.n_rows)
            out[lo:hi] = source.read(lo, hi)[:, 0]
        return out
    finally:
        source.close()


def _open(rate, columns):
    if isinstance(rate, np.memmap):
        return _MemmapSource(rate, columns)
    return _NpyFile(rate, columns)


def streamed_sums(rate, fs, taus, chunk_size, finish, columns=None, progress=None,
                  present=None, gaps="auto", grid=None):
    """Out-of-core counterpart of the in-memory path of `allan_variance`, on `columns` of
    the log (all by default), with the grid samples `present` marks (a (T,) bool array or
    memmap), or the rows placed on the `grid`, where given; `progress(fraction)` is called
    after every chunk of the passes."""
    block = DEFAULT_CHUNK if chunk_size is None else check_chunk_size(chunk_size)
    source = _open(rate, columns)
    try:
        if source.n_rows == 0:
            raise ValueError(f"rate log {source.path!r} is empty")
        if grid is not None:
            source = _OnGrid(source, grid)
        n = source.n_rows
        ms = cluster_sizes(taus, n, fs)
        drops = (source.dropouts() if grid is not None else
                 None if present is None else _read_present(present, n, block))
        if drops is None or drops.missing.size == 0:
            return finish(_streamed(source, ms, block, progress), ms, n, fs, source.one_d)
        check_ends(drops)
        chosen = plan(drops, ms, gaps)
        sums = np.zeros((ms.size, source.n_cols))
        variants = [fill for fill in (False, True)
                    if np.any(chosen.keep & (chosen.use_fill == fill))]
        for i, fill in enumerate(variants):
            which = chosen.keep & (chosen.use_fill == fill)
            part = None if progress is None else (
                lambda f, i=i: progress((i + f) / len(variants)))
            sums[which] = _streamed(source, ms[which], block, part, drops, fill)
        keep = chosen.keep
        return finish(sums[keep], ms[keep], n, fs, source.one_d, n_terms=chosen.n_terms[keep],
                      filled=chosen.use_fill[keep], n_missing=drops.missing.size)
    finally:
        source.close()


def _read_present(present, n: int, block: int) -> Dropouts:
    """The missing samples of a (T,) bool `present` (an array or memmap, read in blocks)."""
    if not isinstance(present, np.ndarray):  # a memmap is one
        present = np.asarray(present)
    if present.dtype.kind != "b" or present.shape != (n,):
        raise ValueError(f"`present` must be a (T,) bool mask of the rate's {n} samples, got "
                         f"{present.dtype} {present.shape}")
    missing = [lo + np.flatnonzero(~np.asarray(present[lo : lo + block]))
               for lo in range(0, n, block)]
    return Dropouts(n, np.concatenate(missing).astype(np.int64))


def _streamed(source, ms, block, progress, drops=None, fill=False) -> np.ndarray:
    """S(m) of every channel, in three passes over `source`. With `drops`, over the windows
    without a missing sample, the short dropouts filled first where `fill` (as
    `_allan._sums_with_dropouts` does in memory, to the same phase)."""
    n, c = source.n_rows, source.n_cols
    n_terms = n + 1 - 2 * ms
    total = 2 * n + int(n_terms.max())  # samples the three passes walk
    gone = None if drops is None else drops.after_fill() if fill else drops
    short = drops.short_runs() if fill else None
    margin = MAX_INTERPOLATED + 1 if fill else 0  # a filled dropout's neighbours

    def done(samples):
        if progress is not None:
            progress(min(samples / total, 1.0))

    def grid_rows(lo, hi, gone_value=None):
        """Rows lo..hi of the log as analysed: the short dropouts filled (`fill`), the
        missing samples `gone_value`, or 0 and checked for NaN in pass 1 (None)."""
        a, b = max(lo - margin, 0), min(hi + margin, n)
        x = source.read(a, b)
        if drops is not None:
            set_rows(x, a, drops.missing, 0.0)  # their values are ignored (NaN allowed)
        if gone_value is None:
            where = first_nonfinite(x, a)
            if where is not None:
                raise ValueError(nonfinite_message(source.path, source.row_of(where[0]),
                                                   source.col_of(where[1])))
        if fill:
            fill_short(x, a, *short)
        x = x[lo - a : hi - a]
        if gone is not None and gone_value is not None:
            set_rows(x, lo, gone.missing, gone_value)
        return x

    # Pass 1: the mean (the same sub-block sums as the in-memory path).
    block_sums = []
    for lo in range(0, n, block):
        x = grid_rows(lo, min(lo + block, n))
        block_sums.append(subblock_sums(x))
        done(lo + x.shape[0])
    mean = exact_mean(np.concatenate(block_sums), n - (0 if gone is None else gone.missing.size))

    # Pass 2: the mean-removed phase, to disk, the numbers `phase_rows` makes.
    phase = _PhaseFile(c)
    try:
        phase.append(np.zeros((1, c)))
        carry = np.zeros(c)
        for lo in range(0, n, block):
            x = grid_rows(lo, min(lo + block, n), mean)
            theta = np.empty_like(x)
            local_phase(x, mean, theta)
            carry = add_carries(theta, carry)
            phase.append(theta)
            done(n + lo + x.shape[0])
        return _phase_sums(phase, ms, n_terms, block, gone,
                           lambda k0: done(2 * n + k0 + block))
    finally:
        phase.close()


def _phase_sums(phase, ms, n_terms, block, gone, done) -> np.ndarray:
    """S(m) from the phase file, window by window: the cluster sizes with 2m <= block by the
    in-memory kernel on one phase window, the larger ones from their three shifted windows;
    only the windows without a sample of `gone` where given."""
    small = 2 * ms <= block
    sums = np.zeros((ms.size, phase.n_cols))
    window = block + 2 * int(ms[small].max(initial=0)) + CHUNK
    rows = phase_rows_empty(phase.n_cols, window)  # the kernel reads the window channel-major
    masked = gone is not None and gone.missing.size > 0
    for k0 in range(0, int(n_terms.max()), block):
        local = np.clip(n_terms - k0, 0, block)
        theta = phase.read(k0, window)
        free = gone.free(k0, window) if masked else None
        if np.any(small & (local > 0)):
            np.copyto(rows, theta.T)
            sums[small] += second_difference_sums(rows, ms[small], local[small], free=free)
        # the larger clusters from their two shifted windows and this block's start
        for i in np.flatnonzero(~small & (local > 0)):
            m, length = int(ms[i]), int(local[i])
            d = phase.read(k0 + m, length)
            d *= -2.0
            d += phase.read(k0 + 2 * m, length)
            d += theta[:length]
            if masked:
                d[free[:length] < 2 * m] = 0.0
            # BLAS: a reduction over the long axis of a (length, C) array adds C numbers
            # at a time, 2x slower
            sums[i] += np.diagonal(d.T @ d)
        done(k0)
    return sums
