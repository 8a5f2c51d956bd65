"""The averaging times of an Allan variance: whole cluster sizes m (tau = m / fs) on a named
grid or from given seconds, up to half the log."""

import math

import numpy as np


def cluster_sizes(taus, n_samples: int, fs: float, name: str = "`rate`") -> np.ndarray:
    """Cluster sizes m for a named grid or an array of averaging times [s].

    Named grids run from m = 1 to m = floor(T / 2), the largest cluster with one term:
    `"octave"` (powers of 2), `"decade"` (1, 2, 4 x 10^k), `"log"` (about 10 per decade),
    `"all"` (every m; its cost grows as T^2). Arrays are rounded to whole cluster sizes,
    then sorted with duplicates removed.
    """
    m_max = n_samples // 2
    if m_max < 1:
        raise ValueError(f"{name} has {n_samples} sample(s); at least 2 are needed")
    if isinstance(taus, str):
        if taus == "octave":
            ms = 2 ** np.arange(int(math.log2(m_max)) + 1)
        elif taus == "decade":
            ms = np.array([b * 10**k for k in range(int(math.log10(m_max)) + 1) for b in (1, 2, 4)])
        elif taus == "log":
            decades = math.log10(m_max)
            ms = np.rint(np.logspace(0, decades, max(2, int(round(10 * decades)) + 1)))
        elif taus == "all":
            ms = np.arange(1, m_max + 1)
        else:
            raise ValueError(
                f"`taus` must be 'octave', 'decade', 'log', 'all' or an array of seconds; "
                f"got {taus!r}"
            )
        ms = ms[(ms >= 1) & (ms <= m_max)]
        return np.unique(ms.astype(np.int64))
    try:
        tau = np.atleast_1d(np.asarray(taus, dtype=np.float64))
    except (TypeError, ValueError):
        raise TypeError(f"`taus` must be a grid name or an array of seconds, got {taus!r}"
                        ) from None
    if tau.ndim != 1 or tau.size == 0:
        raise ValueError(f"`taus` must be a non-empty 1-D array of seconds, got shape {tau.shape}")
    if not np.all(np.isfinite(tau)):
        raise ValueError("`taus` contains NaN or inf")
    lo, hi = 1.0 / fs, m_max / fs
    bad = (tau < lo * (1 - 1e-9)) | (tau > hi * (1 + 1e-9))
    if np.any(bad):
        raise ValueError(
            f"`taus` has {int(bad.sum())} value(s) outside [1/fs, T/(2 fs)] = [{lo:g}, {hi:g}] s "
            f"for {n_samples} samples at {fs:g} Hz: {tau[bad][:5].tolist()}"
        )
    return np.unique(np.clip(np.rint(tau * fs), 1, m_max).astype(np.int64))
