"""Out-of-core Allan variance: logs read from disk in chunks, with memory bounded by the chunk.

Pass 1 reads the log for its mean (and rejects NaN/inf, naming the row and column). Pass 2
writes the mean-removed phase theta to a temporary file. Then, window by window, the cluster
sizes with 2m <= chunk are evaluated by the in-memory kernel on one phase window, and the larger
ones from their three shifted windows. Peak memory is a few chunks, whatever the log length.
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
from ._io import check_orientation
from ._tau_grid import cluster_sizes

DEFAULT_CHUNK = 1 << 20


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

    def close(self):
        pass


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


def _open(rate, columns):
    if isinstance(rate, np.memmap):
        return _MemmapSource(rate, columns)
    return _NpyFile(rate, columns)


def streamed_sums(rate, fs, taus, chunk_size, finish, columns=None, progress=None):
    """Out-of-core counterpart of the in-memory path of `allan_variance`, on `columns` of
    the log (all by default); `progress(fraction)` is called after every chunk of the three
    passes."""
    block = DEFAULT_CHUNK if chunk_size is None else check_chunk_size(chunk_size)
    source = _open(rate, columns)
    phase = None
    try:
        n, c = source.n_rows, source.n_cols
        if n == 0:
            raise ValueError(f"rate log {source.path!r} is empty")
        ms = cluster_sizes(taus, n, fs)
        n_terms = n + 1 - 2 * ms
        total = 2 * n + int(n_terms.max())  # samples the three passes walk

        def done(samples):
            if progress is not None:
                progress(min(samples / total, 1.0))

        # Pass 1: the mean (the same sub-block sums as the in-memory path).
        block_sums = []
        for lo in range(0, n, block):
            x = source.read(lo, min(lo + block, n))
            where = first_nonfinite(x, lo)
            if where is not None:
                raise ValueError(
                    f"rate log {source.path!r} contains NaN or inf at data row {where[0] + 1} "
                    f"(index {where[0]}), column index {where[1]}"
                )
            block_sums.append(subblock_sums(x))
            done(lo + x.shape[0])
        mean = exact_mean(np.concatenate(block_sums), n)

        # Pass 2: the mean-removed phase, to disk, the numbers `phase_rows` makes.
        phase = _PhaseFile(c)
        phase.append(np.zeros((1, c)))
        carry = np.zeros(c)
        for lo in range(0, n, block):
            x = source.read(lo, min(lo + block, n))
            theta = np.empty_like(x)
            local_phase(x, mean, theta)
            carry = add_carries(theta, carry)
            phase.append(theta)
            done(n + lo + x.shape[0])

        small = 2 * ms <= block
        sums = np.zeros((ms.size, c))
        window = block + 2 * int(ms[small].max(initial=0)) + CHUNK
        rows = phase_rows_empty(c, window)  # the kernel reads the window channel-major
        for k0 in range(0, int(n_terms.max()), block):
            local = np.clip(n_terms - k0, 0, block)
            theta = phase.read(k0, window)
            if np.any(small & (local > 0)):
                np.copyto(rows, theta.T)
                sums[small] += second_difference_sums(rows, ms[small], local[small])
            # the larger clusters from their two shifted windows and this block's start
            for i in np.flatnonzero(~small & (local > 0)):
                m, length = int(ms[i]), int(local[i])
                d = phase.read(k0 + m, length)
                d *= -2.0
                d += phase.read(k0 + 2 * m, length)
                d += theta[:length]
                # BLAS: a reduction over the long axis of a (length, C) array adds C numbers
                # at a time, 2x slower
                sums[i] += np.diagonal(d.T @ d)
            done(2 * n + k0 + block)
        return finish(sums, ms, n, fs, source.one_d)
    finally:
        source.close()
        if phase is not None:
            phase.close()
