"""The overlapping Allan-variance kernel: sums of squared second differences of the phase.

For every cluster size m, `S(m) = sum_k (theta_{k+2m} - 2 theta_{k+m} + theta_k)^2` over the
valid k (paper's eq. 4). One pass over the data serves every m: the outer loop walks the phase
in chunks of `CHUNK` samples and the inner loop evaluates every cluster size on that chunk, so
small m re-read the chunk from cache and large m read their two shifted windows once. The chunk
range is split across CPU threads (XLA releases the GIL while it runs).
"""

import math
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

CHUNK = 8192
PHASE_BLOCK = 1 << 16


def _aligned_empty(shape, align: int = 64) -> np.ndarray:
    """A float64 buffer aligned so that `jax.device_put` can use it without copying."""
    n = int(np.prod(shape))
    raw = np.empty(n + align // 8, dtype=np.float64)
    offset = (-raw.ctypes.data % align) // 8
    return raw[offset : offset + n].reshape(shape)


def padded_length(n_samples: int) -> int:
    """The phase buffer length for a log of n_samples: theta_0..theta_T, at least CHUNK zeros,
    rounded up to one of 8 lengths per octave. The kernel is compiled per buffer length, so
    logs of nearby lengths share one compilation (at most 1/8 more memory)."""
    need = n_samples + 1 + CHUNK
    step = 1 << max(need.bit_length() - 4, 0)
    return -(-need // step) * step


def phase_rows_empty(n_channels: int, length: int) -> np.ndarray:
    """An uninitialised channel-major (n_channels, >= length) phase buffer whose every row
    starts aligned (the row length is rounded up to 8 numbers)."""
    return _aligned_empty((n_channels, -(-length // 8) * 8))[:, :length]


def n_threads() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, 8))


def subblock_sums(x: np.ndarray) -> np.ndarray:
    """Column sums of consecutive PHASE_BLOCK-row pieces of `x` (the last may be shorter).

    Column by column: numpy sums a strided column pairwise, and 6x faster than a sum over
    axis 0 of a (PHASE_BLOCK, C) piece, which adds rows one after another."""
    return np.array([[x[lo : lo + PHASE_BLOCK, j].sum() for j in range(x.shape[1])]
                     for lo in range(0, len(x), PHASE_BLOCK)]).reshape(-1, x.shape[1])


def exact_mean(block_sums: np.ndarray, n: int) -> np.ndarray:
    """Column means from sub-block sums, the sums added with `math.fsum` (exactly rounded)."""
    return np.array([math.fsum(col) for col in np.asarray(block_sums).T]) / n


def local_phase(rate: np.ndarray, mean: np.ndarray, out: np.ndarray,
                channel_major: bool = False) -> None:
    """out = cumsum(rate - mean) restarted at every PHASE_BLOCK rows (the carries come later).

    `out` is (T, C) like `rate`, or (C, T) with `channel_major`: the sums are sequential
    either way, so both layouts hold the same numbers."""
    for lo in range(0, len(rate), PHASE_BLOCK):
        hi = min(lo + PHASE_BLOCK, len(rate))
        if not channel_major:
            np.subtract(rate[lo:hi], mean, out=out[lo:hi])
            np.cumsum(out[lo:hi], axis=0, out=out[lo:hi])
        else:
            for j in range(out.shape[0]):  # one contiguous row piece per channel
                np.subtract(rate[lo:hi, j], mean[j], out=out[j, lo:hi])
                np.cumsum(out[j, lo:hi], out=out[j, lo:hi])


def add_carries(out: np.ndarray, carry: np.ndarray) -> np.ndarray:
    """Turn block-local phases into the phase: add the running end value of the blocks before.

    Returns the carry after the last block. In-memory and out-of-core paths run the same
    operations in the same order, so both give bit-identical phases.
    """
    for lo in range(0, len(out), PHASE_BLOCK):
        hi = min(lo + PHASE_BLOCK, len(out))
        last = out[hi - 1].copy()
        out[lo:hi] += carry
        carry = last + carry
    return carry


def phase_rows(rate: np.ndarray, mean: np.ndarray, pad: int, out=None) -> np.ndarray:
    """theta_k = sum_{i<k} (rate_i - mean), k = 0..T, followed by `pad` zeros, channel-major:
    (C, T + 1 + pad) for a (T, C) rate, each row aligned (`out`, if given, is such a buffer
    from `phase_rows_empty`).

    The rate is in the data's unit per sample (no dt): the AVAR is then
    S(m) / (2 m^2 n_terms), free of the sample interval. Block-local cumulative sums run in
    parallel threads; the carries are added in a second parallel pass. The numbers are those
    the out-of-core path writes row-major (`local_phase`, `add_carries`).
    """
    t, c = rate.shape
    theta = phase_rows_empty(c, t + 1 + pad) if out is None else out
    theta[:, 0] = 0.0
    theta[:, t + 1 :] = 0.0
    body = theta[:, 1 : t + 1]
    n_blocks = -(-t // PHASE_BLOCK)
    parts = min(n_threads(), n_blocks)
    edges = (np.linspace(0, n_blocks, parts + 1).astype(np.int64) * PHASE_BLOCK).clip(max=t)
    ranges = list(zip(edges[:-1], edges[1:]))
    _run_threads(lambda lo, hi: local_phase(rate[lo:hi], mean, body[:, lo:hi], True), ranges)
    # carry into each block = sum of the previous blocks' end values, in order
    ends = body[:, PHASE_BLOCK - 1 :: PHASE_BLOCK].T.copy()
    starts = np.zeros((n_blocks, c))
    for j in range(1, n_blocks):
        starts[j] = ends[j - 1] + starts[j - 1]

    def add(lo, hi):
        for j in range(lo // PHASE_BLOCK, -(-hi // PHASE_BLOCK)):
            body[:, j * PHASE_BLOCK : (j + 1) * PHASE_BLOCK] += starts[j][:, None]

    _run_threads(add, ranges)
    return theta


def _run_threads(fn, ranges):
    if len(ranges) == 1:
        return [fn(*ranges[0])]
    out = [None] * len(ranges)
    errors = []

    def work(i, r):
        try:
            out[i] = fn(*r)
        except BaseException as e:  # re-raised in the caller's thread
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i, r)) for i, r in enumerate(ranges)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    return out


def _kernel(theta, ms, n_terms, c_lo, c_hi, covariance: bool, free=None):
    """Partial sums over chunks [c_lo, c_hi) for every m (ms ascending), theta channel-major
    (C, T'). With `free` ((1, T'): the samples present from k on without a missing one), only
    the windows whose 2m samples are all present are summed."""
    n_ch = theta.shape[0]
    cols = jnp.arange(CHUNK)
    acc0 = jnp.zeros((ms.shape[0], n_ch, n_ch) if covariance else (ms.shape[0], n_ch))

    def chunk_body(c, acc):
        k0 = c * CHUNK
        a = lax.dynamic_slice(theta, (0, k0), (n_ch, CHUNK))
        run = None if free is None else lax.dynamic_slice(free, (0, k0), (1, CHUNK))

        def tau_body(i, acc):
            m = ms[i]
            b = lax.dynamic_slice(theta, (0, k0 + m), (n_ch, CHUNK))
            cc = lax.dynamic_slice(theta, (0, k0 + 2 * m), (n_ch, CHUNK))
            valid = (k0 + cols < n_terms[i])[None, :]
            if run is not None:
                valid = valid & (run.astype(m.dtype) >= 2 * m)
            d = jnp.where(valid, cc - 2.0 * b + a, 0.0)
            s = d @ d.T if covariance else jnp.sum(d * d, axis=1)
            return acc.at[i].add(s)

        # ms ascending means n_terms descending: the taus still valid at k0 are a prefix
        n_valid = jnp.sum(k0 < n_terms)
        return lax.fori_loop(0, n_valid, tau_body, acc)

    return lax.fori_loop(c_lo, c_hi, chunk_body, acc0)


_kernel_jit = jax.jit(_kernel, static_argnames="covariance")


def second_difference_sums(
    theta: np.ndarray, ms: np.ndarray, n_terms: np.ndarray, covariance: bool = False,
    free: np.ndarray | None = None,
) -> np.ndarray:
    """S(m) for every m, (n_m, C) (or (n_m, C, C) with `covariance`), from a channel-major
    (C, T') phase buffer padded with at least CHUNK zeros (`phase_rows`).

    `n_terms[i]` is the number of valid k for `ms[i]`; it may be smaller than the buffer allows
    (the out-of-core path uses windows of a longer log). `free` ((T',) from `Dropouts.free`)
    restricts the sums to the windows without a missing sample.
    """
    order = np.argsort(ms, kind="stable")
    ms_sorted = np.asarray(ms, dtype=np.int64)[order]
    nt_sorted = np.asarray(n_terms, dtype=np.int64)[order]
    n_chunks = int(-(-nt_sorted.max() // CHUNK))
    # Balance threads by work: chunk c costs the number of taus still valid at c * CHUNK.
    starts = np.arange(n_chunks, dtype=np.int64) * CHUNK
    cost = np.cumsum((nt_sorted[None, :] > starts[:, None]).sum(axis=1))
    parts = min(n_threads(), n_chunks) if cost[-1] > 64 else 1
    cuts = np.searchsorted(cost, cost[-1] * np.arange(1, parts) / parts)
    edges = np.unique(np.concatenate([[0], cuts, [n_chunks]]))
    # taus padded to a multiple of 16 (cluster size repeated, no terms): one compilation
    # serves tau grids of similar size
    n_pad = -(-len(ms_sorted) // 16) * 16 - len(ms_sorted)
    ms_dev = jnp.asarray(np.pad(ms_sorted, (0, n_pad), mode="edge"))
    nt_dev = jnp.asarray(np.pad(nt_sorted, (0, n_pad)))
    ranges = list(zip(edges[:-1], edges[1:]))
    free_dev = None if free is None else jax.device_put(free[None, :])

    def sums(rows):
        theta_dev = jax.device_put(rows)

        def run(lo, hi):
            out = _kernel_jit(theta_dev, ms_dev, nt_dev, int(lo), int(hi), covariance,
                              free_dev)
            return np.asarray(out.block_until_ready())

        return np.sum(_run_threads(run, ranges), axis=0)

    if covariance or theta.shape[0] == 1:
        total = sums(theta)
    else:
        # one channel at a time: on (C, CHUNK) slices the kernel took 2.3x (two channels) to
        # 4x (three) longer per channel
        total = np.stack([sums(theta[j : j + 1])[:, 0] for j in range(theta.shape[0])], axis=1)
    total = total[: len(ms_sorted)]
    result = np.empty_like(total)
    result[order] = total
    return result
