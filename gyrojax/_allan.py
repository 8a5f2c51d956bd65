"""Fully overlapping Allan variance and covariance of gyro rate logs (the paper's eq. 4)."""

import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._allan_kernel import (
    exact_mean,
    padded_length,
    phase_rows,
    phase_rows_empty,
    second_difference_sums,
    subblock_sums,
)
from ._allan_stream import streamed_sums
from ._args import check_fs, first_nonfinite, real, whole
from ._confidence import NOISE_TYPES, chi2_bounds, edf_overlapping, noise_alpha
from ._dropouts import (
    GAP_METHODS,
    Dropouts,
    check_ends,
    check_grid,
    fill_short,
    plan,
    set_rows,
)
from ._precision import require_float64
from ._tau_grid import cluster_sizes


class AllanVariance(eqx.Module):
    """The overlapping Allan variance of a rate log, with EDF-based confidence bounds.

    Arrays are over tau (axis 0), with a trailing channel axis for `(T, C)` input.

    **Fields:**

    - `tau`: averaging times [s]; `m`: cluster sizes (tau = m / fs).
    - `avar`: Allan variance [u^2]; `adev` (property): its square root [u].
    - `edf`: equivalent degrees of freedom of each point.
    - `alpha`: the power-law noise exponent each point's EDF assumes (2 quantization,
      0 angle random walk, -1 bias instability, -2 rate random walk).
    - `ci_low`, `ci_high`: chi-square bounds on the AVAR at level `confidence`.
    - `fs` [Hz], `n_samples`, `confidence`: how it was computed (`n_samples` counts the
      grid's samples, missing ones included, for a log with dropouts).
    - `n_missing`: samples missing from the grid (`allan_variance`'s `present`); `filled`:
      (tau,) bool, True where the point is computed with those samples interpolated, False
      where from the windows without a missing sample (None for a log without dropouts);
      `windows`: (tau,) the windows (second differences) each point sums, None where every
      window of a gap-free log is (`window_fraction` says which share of those it has).
    """

    tau: Float[Array, " tau"]
    m: Int[Array, " tau"]
    avar: Float[Array, " tau *channel"]
    edf: Float[Array, " tau *channel"]
    alpha: Int[Array, " tau *channel"]
    ci_low: Float[Array, " tau *channel"]
    ci_high: Float[Array, " tau *channel"]
    fs: float = eqx.field(static=True)
    n_samples: int = eqx.field(static=True)
    confidence: float = eqx.field(static=True)
    filled: Bool[Array, " tau"] | None = None
    n_missing: int = eqx.field(static=True, default=0)
    windows: Int[Array, " tau"] | None = None

    @property
    def window_fraction(self) -> np.ndarray:
        """(tau,) the share of a gap-free log's windows each point sums (1 without dropouts):
        the variance of a point grows about as its inverse."""
        full = self.n_samples + 1 - 2 * np.asarray(self.m)
        return np.ones(full.shape) if self.windows is None else np.asarray(self.windows) / full

    @property
    def adev(self) -> Float[Array, " tau *channel"]:
        return jnp.sqrt(self.avar)

    @property
    def adev_low(self) -> Float[Array, " tau *channel"]:
        return jnp.sqrt(self.ci_low)

    @property
    def adev_high(self) -> Float[Array, " tau *channel"]:
        return jnp.sqrt(self.ci_high)

    @property
    def n_channels(self) -> int:
        return 1 if self.avar.ndim == 1 else self.avar.shape[1]

    @classmethod
    def from_adev(cls, tau, adev, fs: float, n_samples: int, *, confidence: float = 0.683,
                  noise="auto") -> "AllanVariance":
        """An `AllanVariance` from a published or externally computed ADEV curve.

        **Arguments:** `tau` [s] and `adev` [u] (shape `(n_tau,)` or `(n_tau, C)`), the sample
        rate `fs` [Hz] and the log length `n_samples` the curve came from (it sets the EDFs; when
        unknown, `2 * max(m) + 1` is the shortest log consistent with the curve, hence the most
        conservative).
        """
        fs = check_fs(fs)
        n_samples = whole(n_samples, "n_samples", 3, "the log's length, an int of at least 3")
        tau = np.asarray(tau, dtype=np.float64)
        adev = np.asarray(adev, dtype=np.float64)
        if tau.size == 0:
            raise ValueError("`tau` is empty: the curve needs at least one point")
        if tau.ndim != 1 or adev.shape[0] != tau.shape[0] or adev.ndim > 2:
            raise ValueError(f"`tau` must be 1-D and `adev` (n_tau,) or (n_tau, C); got "
                             f"{tau.shape} and {adev.shape}")
        if not (np.all(np.isfinite(adev)) and np.all(adev > 0)):
            raise ValueError("`adev` must be positive and finite")
        ms = np.rint(tau * fs).astype(np.int64)
        if np.any(ms < 1) or np.any(np.diff(ms) <= 0) or 2 * ms.max() > n_samples:
            raise ValueError("`tau` must be increasing multiples of 1/fs no longer than "
                             "n_samples / (2 fs)")
        a2 = adev.reshape(len(tau), -1) ** 2
        n_terms = n_samples + 1 - 2 * ms
        sums = a2 * (2.0 * ms.astype(np.float64) ** 2 * n_terms)[:, None]
        return _finish(sums, ms, int(n_samples), fs, adev.ndim == 1, noise,
                       _check_confidence(confidence))

    def _with(self, per_tau=lambda a: a, per_point=lambda a: a) -> "AllanVariance":
        """A copy with `per_tau` applied to tau and m and `per_point` to the per-tau results."""
        return AllanVariance(
            tau=per_tau(self.tau), m=per_tau(self.m), avar=per_point(self.avar),
            edf=per_point(self.edf), alpha=per_point(self.alpha),
            ci_low=per_point(self.ci_low), ci_high=per_point(self.ci_high),
            fs=self.fs, n_samples=self.n_samples, confidence=self.confidence,
            filled=None if self.filled is None else per_tau(self.filled),
            n_missing=self.n_missing,
            windows=None if self.windows is None else per_tau(self.windows),
        )

    def channel(self, i: int) -> "AllanVariance":
        """The result of one channel of a multi-channel log."""
        if self.avar.ndim == 1:
            if i != 0:
                raise IndexError(f"channel {i} of a single-channel result")
            return self
        n = self.avar.shape[1]
        if whole(i, "i", -n, f"a channel index of the {n}-channel result") >= n:
            raise IndexError(f"channel {i!r} of a {n}-channel result")  # jax would clamp it
        return self._with(per_point=lambda a: a[:, i])

    def taus_from(self, k: int) -> "AllanVariance":
        """The same result without its first `k` taus."""
        return self._with(per_tau=lambda a: a[k:], per_point=lambda a: a[k:])


def check_allan(allan, name: str = "allan") -> None:
    """Refuse what cannot be fitted: not an AllanVariance, taus not positive and ascending,
    an AVAR value that is zero, negative or not finite, or an EDF that is not positive
    (naming the tau index and channel)."""
    if not isinstance(allan, AllanVariance):
        raise TypeError(f"`{name}` must be an AllanVariance (from `allan_variance` or "
                        f"`AllanVariance.from_adev`), got {type(allan).__name__}")
    tau = np.asarray(allan.tau)
    if tau.size == 0 or not (np.all(np.isfinite(tau) & (tau > 0)) and np.all(np.diff(tau) > 0)):
        raise ValueError(f"`{name}.tau` must be positive and ascending, got {tau}")
    for field, values in (("avar", allan.avar), ("edf", allan.edf)):
        v = np.asarray(values)
        bad = ~np.isfinite(v) | (v <= 0)
        if np.any(bad):
            where = np.argwhere(bad)[0]
            at = f"tau index {where[0]} ({tau[where[0]]:g} s)"
            if v.ndim == 2:
                at += f", channel {where[1]}"
            raise ValueError(f"`{name}.{field}` is zero, negative or not finite at {at}; fit "
                             "only positive, finite values")


def _check_confidence(confidence) -> float:
    return real(confidence, "confidence", "a number in (0, 1)", lambda v: 0.0 < v < 1.0)


def _as_rate_matrix(rate, name: str) -> tuple[np.ndarray, bool]:
    """(T, C) float64 numpy view of the input and whether it was 1-D."""
    x = np.asarray(rate)
    if x.dtype.kind not in "fiu":
        raise TypeError(f"`{name}` must be a real numeric array, got dtype {x.dtype}")
    if x.ndim not in (1, 2):
        raise ValueError(f"`{name}` must have shape (T,) or (T, C), got {x.shape}")
    one_d = x.ndim == 1
    x = x.reshape(x.shape[0], -1) if not one_d else x[:, None]
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ValueError(f"`{name}` is empty (shape {np.shape(rate)})")
    x = np.ascontiguousarray(x, dtype=np.float64)
    where = first_nonfinite(x)
    if where is not None:
        raise ValueError(
            f"`{name}` contains NaN or inf at row {where[0]}, column {where[1]}; "
            "remove or interpolate the gap first"
        )
    return x, one_d


def _finish(sums, ms, n_samples, fs, one_d, noise, confidence, n_terms=None,
            filled=None, n_missing=0) -> AllanVariance:
    """The AllanVariance from the sums S(m); `n_terms` the windows each sum holds (default
    all of a gap-free log), which also set the EDF (that of a gap-free log with as many)."""
    if n_terms is None:
        n_terms = n_samples + 1 - 2 * ms
    avar = sums / (2.0 * ms.astype(np.float64) ** 2 * n_terms)[:, None]
    if not np.all(np.isfinite(avar)):
        raise ValueError("the Allan variance overflows float64: the rates are too large (scale "
                         "them to another unit)")
    tau = ms / fs
    alpha = noise_alpha(noise, tau, avar)
    edf = edf_overlapping(alpha, (n_terms + 2 * ms)[:, None], ms[:, None])
    low, high = chi2_bounds(avar, edf, confidence)
    squeeze = (lambda a: a[:, 0]) if one_d else (lambda a: a)
    return AllanVariance(
        tau=jnp.asarray(tau), m=jnp.asarray(ms), avar=jnp.asarray(squeeze(avar)),
        edf=jnp.asarray(squeeze(edf)), alpha=jnp.asarray(squeeze(alpha)),
        ci_low=jnp.asarray(squeeze(low)), ci_high=jnp.asarray(squeeze(high)),
        fs=fs, n_samples=int(n_samples), confidence=confidence,
        filled=None if filled is None else jnp.asarray(filled), n_missing=int(n_missing),
        windows=None if filled is None else jnp.asarray(n_terms),
    )


def allan_variance(
    rate,
    fs: float,
    taus="log",
    *,
    confidence: float = 0.683,
    noise="auto",
    chunk_size: int | None = None,
    columns=None,
    progress=None,
    present=None,
    gaps: str = "auto",
    grid=None,
) -> AllanVariance:
    """Fully overlapping Allan variance of a rate log (Cho & Kwag 2021, eq. 4).

    The mean rate is removed before the float64 cumulative sum (a biased rate would otherwise
    bury the fluctuations in rounding), every cluster size is evaluated in one compiled pass,
    and memory stays O(T).

    **Arguments:**

    - `rate`: rate samples, shape `(T,)` or `(T, C)`, in any rate unit `u` (float32 accepted).
      A path to a `.npy` file or an `np.memmap` is read out of core, in chunks.
    - `fs`: sample rate [Hz].
    - `taus`: `"octave"`, `"decade"`, `"log"` (about 10 per decade, the default), `"all"`,
      or an array of averaging times [s] (rounded to whole cluster sizes).
    - `confidence`: two-sided level of `ci_low`/`ci_high` (default 68.3%, "1 sigma").
    - `noise`: the noise type each tau's EDF assumes: `"auto"` (from the local slope of the
      measured curve), a name (`"quantization"`, `"arw"`, `"bias_instability"`, `"rrw"`), or
      alphas per tau.
    - `chunk_size`: samples per read for out-of-core input (peak memory is a few times this).
    - `columns`: for out-of-core input, the 0-based columns to read (an int gives a
      single-channel result); default all.
    - `progress`: for out-of-core input, called with the fraction done (0..1) after every
      chunk read (a 10^9-sample log takes minutes).
    - `present`: for a log with dropouts, (T,) bool, False at the grid samples that have no
      message (`SampleClock.present`; their values in `rate` are ignored and may be NaN).
    - `gaps`: how a log with dropouts is analysed: `"skip"` (exact: the windows without a
      missing sample), `"interpolate"` (dropouts of at most MAX_INTERPOLATED samples filled
      by a straight line; biased by about 1.5 x the fraction filled at white noise) or
      `"auto"` (skip where a tau keeps half of its windows, else interpolate);
      `gyrojax._dropouts` says how far each is exact. Out of core, `present` may be an
      `np.memmap` (read in chunks).
    - `grid`: instead of `present`, for a log of messages as they came: each row's sample
      index on the sensor's grid (`SampleClock.grid`; -1 for a row left out). The rows are
      placed on the grid, the samples no row lands on missing; out of core too, where the
      rows are placed chunk by chunk.

    **Returns:**

    An `AllanVariance` (AVAR in u^2, tau in s).
    """
    require_float64()
    fs = check_fs(fs)
    confidence = _check_confidence(confidence)
    if gaps not in GAP_METHODS:
        raise ValueError(f"`gaps` must be one of {list(GAP_METHODS)}, got {gaps!r}")
    if grid is not None and present is not None:
        raise ValueError("give `present` (a log already on its grid) or `grid` (the rows' "
                         "places on it), not both")
    if isinstance(rate, (str, os.PathLike)) or isinstance(rate, np.memmap):
        def finish(*sums, **dropouts):
            return _finish(*sums, noise, confidence, **dropouts)

        return streamed_sums(rate, fs, taus, chunk_size, finish, columns, progress, present,
                             gaps, grid)
    if columns is not None or progress is not None:
        raise ValueError("`columns` and `progress` are for a .npy path or memmap read out of "
                         "core; index an in-memory array directly")
    if grid is not None:
        rate, present = _on_grid(rate, grid)
    if present is not None:
        return _with_dropouts(rate, fs, taus, present, gaps, noise, confidence)
    x, one_d = _as_rate_matrix(rate, "rate")
    n = x.shape[0]
    ms = cluster_sizes(taus, n, fs)
    sums = _sums(x, exact_mean(subblock_sums(x), n), ms, n + 1 - 2 * ms)
    return _finish(sums, ms, n, fs, one_d, noise, confidence)


def _sums(x, mean, ms, n_terms, free=None) -> np.ndarray:
    """S(m) of each channel of (T, C) `x`, one channel's phase at a time: the channels' sums
    are independent, and a log of C channels needs one phase buffer instead of C."""
    n = x.shape[0]
    theta = phase_rows_empty(1, padded_length(n))
    sums = np.empty((ms.size, x.shape[1]))
    for j in range(x.shape[1]):
        phase_rows(x[:, j : j + 1], mean[j : j + 1], padded_length(n) - n - 1, out=theta)
        sums[:, j] = second_difference_sums(theta, ms, n_terms, free=free)[:, 0]
    return sums


def _with_dropouts(rate, fs, taus, present, gaps, noise, confidence) -> AllanVariance:
    """The Allan variance of a log on a grid with missing samples; `gyrojax._dropouts` says
    what each of `gaps` does and how far it is exact."""
    present = np.asarray(present)
    n = np.shape(rate)[0] if np.ndim(rate) else 0
    if present.dtype != bool or present.shape != (n,):
        raise ValueError(f"`present` must be a (T,) bool mask of the rate's {n} samples, got "
                         f"{present.dtype} {present.shape}")
    # the missing samples' values are ignored: zeros, so that a NaN there is no error
    x, one_d = _as_rate_matrix(np.where(present.reshape((n,) + (1,) * (np.ndim(rate) - 1)),
                                        rate, 0), "rate")
    drops = Dropouts.from_present(present)
    if drops.missing.size == 0:
        return allan_variance(x[:, 0] if one_d else x, fs, taus, confidence=confidence,
                              noise=noise)
    check_ends(drops)
    ms = cluster_sizes(taus, n, fs)
    chosen = plan(drops, ms, gaps)
    sums = np.zeros((ms.size, x.shape[1]))
    for fill in (False, True):
        which = chosen.keep & (chosen.use_fill == fill)
        if np.any(which):
            sums[which] = _sums_with_dropouts(x, drops, fill, ms[which])
    keep = chosen.keep
    return _finish(sums[keep], ms[keep], n, fs, one_d, noise, confidence,
                   chosen.n_terms[keep], chosen.use_fill[keep], drops.missing.size)


def _on_grid(rate, grid) -> tuple[np.ndarray, np.ndarray]:
    """The rows of `rate` placed on their `grid` samples (NaN where none), and `present`."""
    x, one_d = _as_rate_matrix(rate, "rate")  # every row finite, the ones left out too
    rows, at = check_grid(grid, x.shape[0])
    placed = np.full((int(at[-1]) + 1, x.shape[1]), np.nan)
    placed[at] = x[rows]
    present = np.zeros(placed.shape[0], bool)
    present[at] = True
    return placed[:, 0] if one_d else placed, present


def _sums_with_dropouts(x, drops: Dropouts, fill: bool, ms) -> np.ndarray:
    """S(m) over the windows without a missing sample, the short dropouts first filled where
    `fill`; `x` is zero at the missing samples. The out-of-core path makes the same phase."""
    n = x.shape[0]
    x = x.copy()
    if fill:
        fill_short(x, 0, *drops.short_runs())
    gone = drops.after_fill() if fill else drops
    mean = exact_mean(subblock_sums(x), n - gone.missing.size)
    set_rows(x, 0, gone.missing, mean)  # a missing sample adds nothing to the phase
    free = gone.free(0, padded_length(n)) if gone.missing.size else None
    return _sums(x, mean, ms, n + 1 - 2 * ms, free)


class AllanCovariance(eqx.Module):
    """The overlapping Allan covariance of a multi-gyro log.

    **Fields:** `tau` [s], `m`, `acov` [u^2] of shape `(n_tau, n, n)`, `fs` [Hz], `n_samples`.
    The diagonal `acov[:, i, i]` is gyro i's Allan variance.
    """

    tau: Float[Array, " tau"]
    m: Int[Array, " tau"]
    acov: Float[Array, " tau gyro gyro"]
    fs: float = eqx.field(static=True)
    n_samples: int = eqx.field(static=True)

    @property
    def correlation(self) -> Float[Array, " tau gyro gyro"]:
        """The Allan correlation acov_ij / sqrt(acov_ii acov_jj) at each tau; NaN (undefined)
        in the row and column of a channel whose Allan variance is 0 there, a constant one."""
        d = jnp.sqrt(jnp.diagonal(self.acov, axis1=1, axis2=2))
        return self.acov / (d[:, :, None] * d[:, None, :])


def allan_covariance(rates, fs: float, taus="log") -> AllanCovariance:
    """Overlapping Allan covariance of `(T, n)` rates: eq. (4) with the product of gyro i's
    and gyro j's second differences in place of the square.

    **Arguments:** as `allan_variance` (`rates` must be 2-D).

    **Returns:** an `AllanCovariance` with `acov` of shape `(n_tau, n, n)` [u^2].
    """
    require_float64()
    fs = check_fs(fs)
    if np.ndim(rates) != 2:
        raise ValueError(f"`rates` must have shape (T, n), got {np.shape(rates)}")
    x, _ = _as_rate_matrix(rates, "rates")
    n = x.shape[0]
    ms = cluster_sizes(taus, n, fs, "`rates`")
    theta = phase_rows(x, exact_mean(subblock_sums(x), n), padded_length(n) - n - 1)
    del x
    n_terms = n + 1 - 2 * ms
    sums = second_difference_sums(theta, ms, n_terms, covariance=True)
    acov = sums / (2.0 * ms.astype(np.float64) ** 2 * n_terms)[:, None, None]
    return AllanCovariance(
        tau=jnp.asarray(ms / fs), m=jnp.asarray(ms), acov=jnp.asarray(acov), fs=fs, n_samples=n
    )


__all__ = ["AllanVariance", "AllanCovariance", "allan_variance", "allan_covariance",
           "cluster_sizes", "NOISE_TYPES"]
