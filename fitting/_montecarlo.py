"""Vmapped Monte-Carlo over array sizes: many simulated arrays through one compiled filter.

Each run draws one static log and one rate-table log of `max(sizes)` gyros (equicorrelated
white noise and random walks, correlation `rho`). Every array size N uses the first N columns of
the same draws (common random numbers: the size-to-size differences are not swamped by run-to-
run noise), padded to the largest size with the filter's mask, so one compiled function covers
all sizes and runs. The runs of one size share its model and mask, so they also share the
filter's covariance recursion (`shared_gain_rates`): it runs once per size (padded and masked,
vmapped over sizes), and each run carries only its mean, over its own size's rows. Where the
gyros are exchangeable (the same N and K, equicorrelated: every Allan-derived model here), the
fused rate is exactly that of a two-state filter of the array mean (`common_mode_rates`, chosen
by `common_mode_exact`), 2-3x faster again; the tuned models, whose gyros differ, take the
shared-gain recursion. A Gauss-Markov bias term of the gyro (G, Tc) is in every simulated log;
with `markov_states` it is a state of every gyro's filter (the padding's too, masked, so every
size's model has the same states), and the rates come from the shared-gain recursion.

Per run and size:
- the static output's Allan variance, fitted (`fit_allan`, terms N and K, above the filter's
  tracking time constant): the fused angle and rate random walks, against `fused_noise`
  (white floor N_f, and the common-mode growth: the output's AVAR is N_f^2 / tau + g tau / 3,
  so the fused K is sqrt(g), REFERENCE.md section 3);
- the rate-table RMSE of the Allan-derived filter and, with `tune_seconds`, of the filter tuned
  on a separate training log (`tune_filter`, tracking loss), both after the rest period.

Padding is exact: masked gyros contribute nothing, and with correlated noise the padded model's
R and Q_b are block-diagonal (the size's own N x N block, identity for the padding), so whitening
by R's Cholesky factor never mixes a padded column into a present one.

Runs are processed in blocks of `chunk` runs per device: each compiled call takes one block
per device of the mesh (`devices`, `jax.sharding`), and each block's static outputs are fitted
where they were computed, as one batch. Each run's key is the `i`-th of one split of the seed
and a block is always the same runs, so for the same `chunk` the result is the same bit for bit
on one device, on several, or on several processes: XLA's CPU code rounds differently for
another batch shape, and the batched fit stops elsewhere within its tolerance for another
batch, which is why the block, not the call, is the unit. The default `chunk` (8 runs, fewer
where that would pass about 1 GiB of working memory per device) depends on the logs' size
alone, never on the device count.

Under `jax.distributed` (several processes, each with its own devices: `initialize_processes`,
`gyrojax montecarlo --processes N`) the mesh is global: each process simulates, filters and
fits the blocks of its own devices, the inputs are global arrays built from values every
process computes alone (the keys and the models come from the seed), and the per-run results
are gathered with `process_allgather`. A training log's tuning runs in every process alike.
Devices past runs / chunk blocks get padding runs to filter: lower `chunk` to spread few runs
over many devices.
"""

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.multihost_utils import process_allgather
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gyrojax import GyroArrayModel, NoiseParams, allan_variance, fused_noise, rate_table
from gyrojax._args import check_fs, real, whole
from gyrojax._kalman import (
    _filter_scan,
    _sequential_from,
    _update_constants,
    check_at_rest,
    pinned_covariance,
    rest_gain,
)
from gyrojax._noise import check_params
from gyrojax._rate_experiment import at_rest as rest_flags
from gyrojax._simulate import _simulate, correlation_factor

from ._allan_fit import AllanFit, fit_allan
from ._tune import tune_filter

REST_SECONDS = 2.0  # the rate-table logs' default start at rest [s]
# the default block of runs per device: enough to fill a CPU's vector units, few enough that
# 32 runs spread over 4 processes; never derived from the device count (see the docstring)
_DEFAULT_BLOCK = 8
_MIN_STATIC_SAMPLES = 1000  # the static log's Allan fit needs a few decades of tau


class MonteCarloResult(eqx.Module):
    """What `monte_carlo` measured (units: the rate unit u of `params`, seconds).

    - `sizes`: the array sizes N; `runs`, `rho`, `fs` [Hz]: the settings.
    - `arw` (runs, sizes) [u/sqrt(Hz)], `rrw` (runs, sizes) [u/s/sqrt(Hz)]: the fused angle and
      rate random walks fitted to each static output's Allan variance (NaN where the fit
      dropped K, or failed).
    - `arw_pred`, `rrw_pred` (sizes,): the same from `fused_noise` (rrw: sqrt of the
      common-mode growth, what the output's AVAR shows).
    - `rmse_allan`, `rmse_tuned` (runs, sizes) [u]: rate-table RMSE of the Allan-derived and
      the tuned filter (`rmse_tuned` NaN without tuning); `rmse_raw` (runs,) [u]: one raw gyro.
    - `tuned_q_omega` (sizes,) [u^2/s^3], `tuned_k_ratio` (sizes,): the tuned q_omega and mean
      K_i / K (NaN without tuning); `q_omega` [u^2/s^3]: the Allan-derived filter's.
    - `seconds`: wall time; `n_devices`: devices the runs were sharded over (neither is in
      `to_json`: the same seed and `chunk` give the same JSON on any machine).
    - `markov_states`: whether the filters carried the gyros' Gauss-Markov term as states.
    """

    sizes: tuple = eqx.field(static=True)
    runs: int = eqx.field(static=True)
    rho: float = eqx.field(static=True)
    fs: float = eqx.field(static=True)
    unit: str = eqx.field(static=True)
    arw: np.ndarray
    rrw: np.ndarray
    arw_pred: np.ndarray
    rrw_pred: np.ndarray
    rmse_allan: np.ndarray
    rmse_tuned: np.ndarray
    rmse_raw: np.ndarray
    q_omega: float
    tuned_q_omega: np.ndarray
    tuned_k_ratio: np.ndarray
    seconds: float = eqx.field(static=True)
    n_devices: int = eqx.field(static=True)
    markov_states: bool = eqx.field(static=True, default=False)

    def improvement(self) -> dict:
        """Per size: the mean and standard error over runs of each run's one-gyro / N-gyro
        ratio (paired: the same draws), for the fitted ARW, the fitted RRW and both RMSEs, and
        the predictions sqrt(N) and `fused_noise`'s ratio."""
        one = self.sizes.index(1)

        def ratio(a):
            r = a[:, one:one + 1] / a
            ok = np.isfinite(r)
            k = ok.sum(axis=0)
            rz = np.where(ok, r, 0.0)
            m = np.where(k > 0, rz.sum(axis=0) / np.maximum(k, 1), np.nan)
            dev = np.where(ok, r - m, 0.0)
            se = np.where(k > 1, np.sqrt((dev ** 2).sum(axis=0) / np.maximum(k - 1, 1)
                                         / np.maximum(k, 1)), np.nan)
            return m, se

        out = {"sqrt_n": np.sqrt(np.asarray(self.sizes, float)),
               "arw_pred": self.arw_pred[one] / self.arw_pred,
               "rrw_pred": self.rrw_pred[one] / self.rrw_pred}
        for name in ("arw", "rrw", "rmse_allan", "rmse_tuned"):
            out[name], out[name + "_se"] = ratio(getattr(self, name))
        return out

    def to_json(self) -> dict:
        u = self.unit
        imp = self.improvement()
        rows = []
        for j, n in enumerate(self.sizes):
            rows.append({
                "n_gyros": n,
                "arw_fit_median": {"value": _nanmedian(self.arw[:, j]), "unit": f"{u}/sqrt(Hz)"},
                "arw_predicted": {"value": float(self.arw_pred[j]), "unit": f"{u}/sqrt(Hz)"},
                "rrw_fit_median": {"value": _nanmedian(self.rrw[:, j]), "unit": f"{u}/s/sqrt(Hz)"},
                "rrw_kept": int(np.sum(np.isfinite(self.rrw[:, j]))),
                "rrw_predicted": {"value": float(self.rrw_pred[j]), "unit": f"{u}/s/sqrt(Hz)"},
                "rmse_allan_mean": {"value": float(np.mean(self.rmse_allan[:, j])), "unit": u},
                "rmse_tuned_mean": {"value": _nanmean(self.rmse_tuned[:, j]), "unit": u},
                "tuned_q_omega": {"value": _finite(self.tuned_q_omega[j]), "unit": f"({u})^2/s^3"},
                "improvement": {k: _finite(v[j]) for k, v in imp.items()},
            })
        return {"runs": self.runs, "rho": self.rho, "fs_hz": self.fs, "unit": u,
                "q_omega": {"value": self.q_omega, "unit": f"({u})^2/s^3"},
                "rmse_raw_gyro_mean": {"value": float(np.mean(self.rmse_raw)), "unit": u},
                "gauss_markov_states": self.markov_states, "sizes": rows}

    def table_markdown(self) -> str:
        u = self.unit
        imp = self.improvement()
        lines = [f"rho = {self.rho:g}, {self.runs} runs; improvement = one gyro / N gyros "
                 "(mean +- standard error over runs)", "",
                 f"| N | fused ARW fit [{u}/sqrt(Hz)] | predicted | ARW improvement | sqrt(N) | "
                 f"RRW improvement (fit / predicted) | KF RMSE [{u}] | tuned KF RMSE [{u}] | "
                 "RMSE improvement |", "|---|---|---|---|---|---|---|---|---|"]
        for j, n in enumerate(self.sizes):
            lines.append(
                f"| {n} | {_fmt(_nanmedian(self.arw[:, j]), '.4g')} | {self.arw_pred[j]:.4g} | "
                f"{_fmt(imp['arw'][j], '.3f')} +- {_fmt(imp['arw_se'][j], '.3f')} | "
                f"{imp['sqrt_n'][j]:.3f} | {_fmt(imp['rrw'][j], '.2f')} / "
                f"{imp['rrw_pred'][j]:.2f} | {np.mean(self.rmse_allan[:, j]):.4g} | "
                f"{_fmt(_nanmean(self.rmse_tuned[:, j]), '.4g')} | "
                f"{_fmt(imp['rmse_allan'][j], '.3f')} +- {_fmt(imp['rmse_allan_se'][j], '.3f')} |")
        return "\n".join(lines)


def _fmt(x, spec: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _nanmedian(a):
    a = np.asarray(a)[np.isfinite(a)]
    return float(np.median(a)) if a.size else None


def _nanmean(a):
    a = np.asarray(a)[np.isfinite(a)]
    return float(np.mean(a)) if a.size else None


def check_correlation(rho: float, n_gyros: int, name: str | None = None) -> None:
    """rho gives a positive definite equicorrelation of n_gyros gyros: -1/(n - 1) < rho < 1."""
    low = -1.0 / max(n_gyros - 1, 1)
    real(rho, "rho", "one number (run a list of them one by one)")
    if not low < rho < 1.0:
        raise ValueError(f"{name or f'`rho` = {rho}'} does not give a positive definite "
                         f"correlation for {n_gyros} gyros: it must lie in ({low:.4g}, 1)")


def _equicorrelation(n: int, rho: float) -> np.ndarray:
    return np.full((n, n), rho) + (1.0 - rho) * np.eye(n)


def _padded_model(n_gyros, arw, rrw, n_max, fs, q_omega, rho, markov=None) -> GyroArrayModel:
    """An `n_max`-gyro model whose first `n_gyros` are the array (its own correlation block)
    and the rest padding (identity block, always masked). `markov`: (G, Tc) of a Gauss-Markov
    bias state for every gyro, padding included (so every size's model has the same states),
    or None."""
    c = np.eye(n_max)
    c[:n_gyros, :n_gyros] = _equicorrelation(n_gyros, rho)
    arw = np.resize(np.asarray(arw, float), n_max)
    rrw = np.resize(np.asarray(rrw, float), n_max)
    gm = {} if markov is None else {"G": np.resize(np.asarray(markov[0], float), n_max),
                                    "Tc": np.resize(np.asarray(markov[1], float), n_max)}
    return GyroArrayModel.from_noise(NoiseParams(N=arw, K=rrw, **gm), fs, q_omega,
                                     corr_white=c, corr_rrw=c)


def _global(a, sharding):
    """A global array from one every process holds in full (the keys and models are derived
    from the seed alone): the same call on one host or many (`jax.distributed`)."""
    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])


def _stack(models):
    return jax.tree.map(lambda *a: jnp.stack(a), *models)


def _tracking_time(model: GyroArrayModel) -> float:
    """The rate estimate's time constant [s], sqrt(white density / q_omega): the output's
    AVAR is the white floor only at taus well above it."""
    return math.sqrt(float(fused_noise(model).N) ** 2 / float(model.q_omega))


def padded_filter(model: GyroArrayModel, z, mask_row, diagonal_r: bool, at_rest=None):
    """The fused rate of a padded model (`_padded_model`) on one log z (T, n_max), gyros
    where `mask_row` is False left out, with the zero-rate update where `at_rest` (T,): the
    per-run reference for `shared_gain_rates`. `diagonal_r` (uncorrelated white noise) takes
    the filter's structured H rows, about 2x faster under `vmap` than the whitened rows."""
    f, q, h, r = model.discrete()
    diagonal_r = diagonal_r and not model.markov  # the structured rows are H = [I | 1]'s
    mask = jnp.broadcast_to(mask_row, z.shape)
    xs, _ = _filter_scan(f, q, h, r, model.x0, model.P0, z, mask, False, False, diagonal_r,
                         at_rest)
    return xs[:, -1]


def _check_many(models, z, sizes, at_rest, block):
    """The many-run filters' `sizes` (a tuple of ints, one per stacked model, each at most
    z's gyro count, in any order) and `at_rest` (`check_at_rest`), or a clear error (so too
    for a `block` that is not a positive int)."""
    sizes = tuple(int(v) for v in sizes)
    n = z.shape[1]
    if len(sizes) != models.x0.shape[0] or not all(1 <= v <= n for v in sizes):
        raise ValueError(f"`sizes` must give one gyro count in 1..{n} per stacked model "
                         f"({models.x0.shape[0]}), got {sizes}")
    if not (isinstance(block, (int, np.integer)) and block >= 1):
        raise ValueError(f"`block` must be a positive int (time steps), got {block!r}")
    return sizes, check_at_rest(at_rest, z.shape[0])


_BLOCK = 256  # time steps whose gains are held at once: sizes x _BLOCK x (N+1) x N floats
# Up to this many gyros the covariance recursion's scalar updates are unrolled into its step:
# vmapped over sizes that was faster for 8 gyros (the whole filter 0.33 against 0.39 s for
# bench_montecarlo.py's 256 runs x 4 sizes, measured before the mean recursion went per
# size), where a lone filter runs faster with a scan over the rows beyond 4
# (`gyrojax._kalman._SMALL`).
_UNROLLED_ROWS = 8


def shared_gain_rates(models: GyroArrayModel, z, sizes, diagonal_r: bool,
                      block: int = _BLOCK, at_rest=None):
    """`padded_filter` on many logs at once, for every size, time-major: `models` the padded
    models stacked (`_stack`, one per size), z (T, n_max, runs) -> rates (T, sizes, runs).
    `sizes` (static): each model's gyro count, the first that many columns of z (the others
    are never read, so padding there may hold anything).

    The filter's covariance and gains depend on the model, the mask and the rest flags, not
    on the data, so the runs share them: the covariance recursion runs once per size (padded
    and masked, vmapped over sizes), a block of steps at a time, and each run carries only its
    mean, the posterior x <- x' + K_k (z_k - H x') with x' = F x (x' = x0 at the first step:
    the carry starts at F^-1 x0, exact for a random-walk rate, where F = I), the runs side by
    side as the columns of one matrix. Gauss-Markov bias states (a padded model has one for
    every gyro or none) are rows of the mean like the biases.
    K_k is the derivative of `padded_filter`'s own update with respect to z_k (the update is
    linear in z), so this is the same filter, to rounding. A padded gyro's column of K_k is
    exactly 0 and its bias never reaches the rate, so each size's mean recursion keeps only
    its own gyros' biases and the rate (N + 1 rows, N columns): the same sums without the
    zero terms, a third of the padded products for sizes 1, 2, 4, 8. Where `at_rest` (T,),
    the zero-rate update follows: x <- x - g_k omega. The rate is read after the update (the
    prediction opens the next step); z is read and the rates written in place, a step at a
    time."""
    sizes, at_rest = _check_many(models, z, sizes, at_rest, block)
    n_steps, n, n_runs = z.shape
    markov = bool(models.markov)
    if models.markov not in ((), tuple(range(n))):
        raise ValueError("the padded models carry a Gauss-Markov state for every gyro or for "
                         f"none (`_padded_model`), got states for gyros {models.markov}")
    d = models.x0.shape[1]  # [b_1..b_n, (g_1..g_n,) omega]
    diagonal_r = diagonal_r and not markov  # the structured rows are H = [I | 1]'s
    masks = jnp.asarray(np.arange(n)[None, :] < np.asarray(sizes)[:, None])
    f, q, h, r = jax.vmap(lambda m: m.discrete())(models)
    # the measurement update's constants per size, outside the recursion
    consts = jax.vmap(lambda h_s, r_s: _update_constants(h_s, r_s, diagonal_r))(h, r)

    fd = jnp.diagonal(f, axis1=1, axis2=2)  # (sizes, d)
    ff = fd[:, :, None] * fd[:, None, :]
    x_zero, z_zero = jnp.zeros(d), jnp.zeros(n)
    # each size's own rows of the state: its gyros' biases (and Gauss-Markov states), the rate
    rows = [np.r_[0:size, n:n + size, d - 1] if markov else np.r_[0:size, n]
            for size in sizes]

    def covariance_step(p, rest_k):  # p (sizes, d, d)
        def one(p_s, q_s, ff_s, mask_s, c):
            update = _sequential_from(c, diagonal_r, _UNROLLED_ROWS)
            gain, p_post = jax.jacfwd(lambda zk: update(x_zero, p_s, zk, mask_s),
                                      has_aux=True)(z_zero)
            if at_rest is None:
                return ff_s * p_post + q_s, gain
            g, keep = rest_gain(p_post, rest_k)
            p_post = pinned_covariance(p_post, rest_k, keep)
            return ff_s * p_post + q_s, (gain, g, keep)

        return jax.vmap(one)(p, q, ff, masks, consts)

    def own(gains):  # a block's gains (block, sizes, ...) -> each size's own rows and columns
        gain = gains if at_rest is None else gains[0]
        out = [gain[:, i][:, rows[i]][:, :, :size] for i, size in enumerate(sizes)]
        if at_rest is None:
            return out
        _, g, keep = gains
        return [(k, g[:, i][:, rows[i]], keep[:, i][:, rows[i]]) for i, k in enumerate(out)]

    fd_own = [fd[i, rows[i]][:, None] for i in range(len(sizes))]

    def mean_step(xs, gains, zk):  # xs: per size (own rows, runs); H = [I | (I |) 1]
        """One step of every size's mean. The carried state is the last step's posterior,
        predicted here, where the prediction fuses into the innovation's kernel (the whole
        filter 3-9% faster than carrying the predicted state, its rates bitwise the same on
        the benchmark's inputs)."""
        new, rates = [], []
        for i, size in enumerate(sizes):
            x = fd_own[i] * xs[i]
            gain = gains[i] if at_rest is None else gains[i][0]
            predicted = x[:size] + x[-1:] + (x[size:2 * size] if markov else 0.0)
            x = x + gain @ (zk[:size] - predicted)
            if at_rest is not None:
                _, g, keep = gains[i]
                x = jnp.where(keep[:, None], x - g[:, None] * x[-1][None, :], 0.0)
            rates.append(x[-1])
            new.append(x)
        return new, jnp.stack(rates)

    def run_block(carry, start, length):
        """`length` steps from `start`: the block's gains, then its means. z is read and the
        rates written in place, step by step (no padded copy of the log or of the rates)."""
        p, xs, out = carry
        rest_b = None if at_rest is None else jax.lax.dynamic_slice_in_dim(at_rest, start,
                                                                           length)
        p, gains = jax.lax.scan(covariance_step, p, rest_b, length=length)
        gains = own(gains)

        def step(k, c):
            xs, out = c
            zk = jax.lax.dynamic_index_in_dim(z, start + k, keepdims=False)
            xs, rates = mean_step(xs, jax.tree.map(lambda a: a[k], gains), zk)
            return xs, jax.lax.dynamic_update_index_in_dim(out, rates, start + k, 0)

        xs, out = jax.lax.fori_loop(0, length, step, (xs, out))
        return p, xs, out

    # the carry is a posterior, predicted as each step opens: F^-1 x0 makes the first step's
    # prediction the prior x0 (F is diagonal, its entries exp(-dt / tau) > 0, and 1 for the
    # random-walk rate every Monte-Carlo model has). Running the first step alone instead
    # traced the block once more (0.3-1 s of compilation per filter).
    xs0 = [jnp.broadcast_to((models.x0[i, rows[i]] / fd_own[i][:, 0])[:, None],
                            (len(rows[i]), n_runs)) for i in range(len(sizes))]
    carry = (models.P0, xs0, jnp.zeros((n_steps, len(sizes), n_runs),
                                       jnp.result_type(z.dtype, fd.dtype)))
    n_full, n_last = divmod(n_steps, block)
    if n_full:  # (a zero-trip loop would still trace a block longer than the log)
        carry = jax.lax.fori_loop(0, n_full, lambda b, c: run_block(c, b * block, block), carry)
    if n_last:
        carry = run_block(carry, n_full * block, n_last)
    return carry[2]


def common_mode_exact(model: GyroArrayModel, n_gyros: int, rtol: float = 1e-12) -> bool:
    """Whether the fused rate of the first `n_gyros` gyros of `model` (concrete, not traced) is
    exactly the two-state filter of their average (`common_mode_rates`): the all-ones vector
    an eigenvector of the bias blocks of Q, R and P0, each bias's cross-covariance with the
    rate in P0 and Q the same, and one bias transition for all. Identical, equicorrelated
    gyros (every `monte_carlo` model before tuning) pass; a tuned model, whose gyros differ,
    does not, nor does a model with Gauss-Markov bias states (the reduction has none).
    `rtol`: relative to each block's largest entry."""
    if model.markov:
        return False
    n = int(n_gyros)
    f, q, _, r = (np.asarray(a) for a in model.discrete())
    p0 = np.asarray(model.P0)

    def even(v, scale):
        return bool(np.all(np.abs(v - v[0]) <= rtol * scale))

    blocks_ok = all(
        even(m[:n, :n].sum(axis=1), np.abs(m[:n, :n]).max() * n) for m in (q, r, p0))
    # a cross-covariance on the scale of the size's own variances (not the padding's)
    cross_ok = all(even(m[:n, -1], math.sqrt(np.abs(np.diagonal(m)[:n]).max() * abs(m[-1, -1])))
                   for m in (q, p0))
    return blocks_ok and cross_ok and even(np.diagonal(f)[:n], 1.0)


def common_mode_rates(models: GyroArrayModel, z, sizes, block: int = 100, at_rest=None):
    """`shared_gain_rates` for arrays of exchangeable gyros (`common_mode_exact` for every
    size): the same rates, from a filter of two states per size.

    Where every bias block of the model has the all-ones vector as an eigenvector, the
    average bias b = mean(b_i) and the rate are independent of the gyros' differences
    b_i - b (state, noise and prior), and the measurements' differences z_i - mean(z) depend
    on those differences alone. So the filter's rate given all N measurements is its rate
    given their mean, a two-state filter [b, omega] with the one measurement mean(z) = b +
    omega + mean(v): F, Q, P0 and x0 projected onto (mean of the biases, rate), R's mean
    entry (the all-ones quadratic form / N^2). Its covariance recursion is 2 x 2 per size and
    each run's mean two numbers per size: per step a few elementwise kernels over all runs
    and sizes together, against one (N + 1) x N product per size. The zero-rate update pins
    the rate as in the full filter (the differences' block has no covariance with it).

    The gains (T, sizes) come first, from the whole log's covariance recursion; then the means,
    `block` steps at a time: the block's array means computed from z at once (a strided sum
    over the gyros), then its steps."""
    sizes, at_rest = _check_many(models, z, sizes, at_rest, block)
    n_steps, n, n_runs = z.shape
    f, q, _, r = jax.vmap(lambda m: m.discrete())(models)
    # the projection onto (mean of the size's biases, rate)
    avg = np.zeros((len(sizes), 2, n + 1))
    for i, size in enumerate(sizes):
        avg[i, 0, :size] = 1.0 / size
    avg[:, 1, n] = 1.0
    project = lambda m: jnp.einsum("sia,sab,sjb->sij", avg, m, avg)  # noqa: E731
    q2, p2 = project(q), project(models.P0)
    r2 = jnp.einsum("sa,sab,sb->s", avg[:, 0, :n], r, avg[:, 0, :n])
    fd = jnp.stack([f[:, 0, 0], f[:, n, n]])  # (2, sizes): the biases' transition, the rate's
    ff = jnp.einsum("is,js->sij", fd, fd)
    dtype = jnp.result_type(z.dtype, fd.dtype)

    def covariance_step(p, rest_k):  # p (sizes, 2, 2), the prediction; H = [1, 1]
        ph = p[:, :, 0] + p[:, :, 1]
        s = ph[:, 0] + ph[:, 1] + r2
        gain = ph / s[:, None]
        p = p - ph[:, :, None] * ph[:, None, :] / s[:, None, None]
        if at_rest is None:
            return ff * p + q2, gain.T
        g, keep = jax.vmap(rest_gain, (0, None))(p, rest_k)
        p = jax.vmap(pinned_covariance, (0, None, 0))(p, rest_k, keep)
        return ff * p + q2, (gain.T, g.T, keep.T)

    _, gains = jax.lax.scan(covariance_step, p2, at_rest, length=n_steps)

    def array_means(zb):  # (L, n, runs) -> (L, sizes, runs), running sums over the gyros
        zb = zb.astype(dtype)
        total, means, done = None, {}, 0
        for size in sorted(set(sizes)):
            for j in range(done, size):
                total = zb[:, j] if total is None else total + zb[:, j]
            means[size] = total * (1.0 / size)
            done = size
        return jnp.stack([means[size] for size in sizes], axis=1)

    def mean_step(x, inputs):  # x: (bias mean, rate), each (sizes, runs), the prediction
        gk, zk = inputs
        gain = gk if at_rest is None else gk[0]
        innovation = zk - x[0] - x[1]
        x = [x[i] + gain[i][:, None] * innovation for i in range(2)]
        if at_rest is not None:
            _, g, keep = gk
            x = [jnp.where(keep[i][:, None], x[i] - g[i][:, None] * x[1], 0.0)
                 for i in range(2)]
        return [fd[i][:, None] * x[i] for i in range(2)], x[1]

    def run_block(carry, start, length):
        x, out = carry
        zb = array_means(jax.lax.dynamic_slice_in_dim(z, start, length))
        gb = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, length), gains)
        x, rates = jax.lax.scan(mean_step, x, (gb, zb))
        return x, jax.lax.dynamic_update_slice_in_dim(out, rates, start, 0)

    x0 = jnp.einsum("sia,sa->is", avg, models.x0)
    carry = ([jnp.broadcast_to(x0[i][:, None], (len(sizes), n_runs)) for i in range(2)],
             jnp.zeros((n_steps, len(sizes), n_runs), dtype))
    n_full, n_last = divmod(n_steps, block)
    if n_full:
        carry = jax.lax.fori_loop(0, n_full, lambda b, c: run_block(c, b * block, block), carry)
    if n_last:
        carry = run_block(carry, n_full * block, n_last)
    return carry[1]


def _make_chunk(p_sim, fs, n_static, truth, white_l, rrw_l, flicker, diagonal_r, rest, sizes,
                *, tuned: bool, common_mode=(False, False), markov: bool = False):
    """The compiled chunk of runs for the array sizes `sizes` (static); without `tuned` (no
    tuning: the tuned models are the Allan-derived ones) their rate-table filter is not run a
    second time. `common_mode` (static): whether the Allan-derived and the tuned models'
    rates come from `common_mode_rates` (exchangeable gyros, `common_mode_exact`) instead of
    `shared_gain_rates`. `markov`: the logs have the gyros' Gauss-Markov terms."""
    def simulate(key):
        k_static, k_rate = jax.random.split(key)
        static = _simulate(k_static, p_sim, fs, n_static, white_l, rrw_l, flicker, 2, markov)
        z = truth[:, None] + _simulate(k_rate, p_sim, fs, truth.shape[0], white_l, rrw_l,
                                       flicker, 2, markov)
        return static, z

    # the filters know the rate-table log's rest (a zero-rate update); the static logs are
    # filtered without one, as their output's Allan variance is the fused noise to measure
    table_rest = rest_flags(truth.shape[0], rest)

    def rmse(est):  # (T, ...) -> (...)
        e = (est - truth.reshape((-1,) + (1,) * (est.ndim - 1)))[rest:]
        return jnp.sqrt(jnp.mean(e * e, axis=0))

    def chunk(keys, models, tuned_models):
        # time-major, runs last: the layout the shared-gain filter scans
        static, z = jax.vmap(simulate, out_axes=-1)(keys)

        def rates(m, common, logs, flags=None):  # (T, sizes, runs)
            if common:
                return common_mode_rates(m, logs, sizes, at_rest=flags)
            return shared_gain_rates(m, logs, sizes, diagonal_r, at_rest=flags)

        allan_common, tuned_common = common_mode
        rmse_allan = rmse(rates(models, allan_common, z, table_rest))
        rmse_tuned = (rmse(rates(tuned_models, tuned_common, z, table_rest)) if tuned
                      else rmse_allan)
        return (rates(models, allan_common, static).transpose(2, 1, 0), rmse_allan.T,
                rmse_tuned.T, rmse(z[:, 0]))

    return jax.jit(chunk)


def check_settings(params, fs, sizes, runs, rho, static_seconds, rate_seconds, rest_seconds,
                   tune_seconds):
    """`monte_carlo`'s settings checked (also before `gyrojax montecarlo --processes` starts
    its processes): the sorted sizes with 1, runs, fs and the four durations, as numbers."""
    if not isinstance(params, NoiseParams) or params.shape != ():
        raise ValueError("`params` must be one gyro's NoiseParams (scalar fields): every gyro "
                         "of the simulated arrays shares it")
    check_params(params)
    if not (float(params.N) > 0 and float(params.K) > 0):
        raise ValueError(f"`params` needs N > 0 and K > 0 (the filter's model), got N = "
                         f"{float(params.N)}, K = {float(params.K)}")
    try:
        sizes = sorted({int(s) for s in sizes} | {1})
    except (TypeError, ValueError):
        raise ValueError(f"`sizes` must be positive integers, got {sizes!r}") from None
    if sizes[0] < 1:
        raise ValueError(f"`sizes` must be positive integers, got {sizes}")
    n_max = sizes[-1]
    runs = whole(runs, "runs", 1, "a positive integer")
    check_correlation(rho, n_max)
    fs = check_fs(fs)
    static_seconds, rate_seconds, rest_seconds = (
        real(v, name, "a positive number", lambda v: v > 0)
        for name, v in (("static_seconds", static_seconds), ("rate_seconds", rate_seconds),
                        ("rest_seconds", rest_seconds)))
    tune_seconds = real(tune_seconds, "tune_seconds", "a number >= 0 (0: no tuning)",
                        lambda v: v >= 0)
    if rest_seconds >= rate_seconds:
        raise ValueError(f"`rest_seconds` ({rest_seconds}) must be shorter than "
                         f"`rate_seconds` ({rate_seconds})")
    if 0 < tune_seconds <= rest_seconds:
        raise ValueError(f"`tune_seconds` ({tune_seconds}) must be longer than "
                         f"`rest_seconds` ({rest_seconds}), which starts the training log")
    if static_seconds * fs < _MIN_STATIC_SAMPLES:
        raise ValueError(f"`static_seconds` ({static_seconds}) must give at least "
                         f"{_MIN_STATIC_SAMPLES} samples at {fs:g} Hz, for the output's "
                         "Allan fit")
    return sizes, runs, fs, static_seconds, rate_seconds, rest_seconds, tune_seconds


def monte_carlo(params: NoiseParams, fs: float, q_omega: float | None = None, *,
                sizes=(1, 2, 4, 8, 16), runs: int = 32, rho: float = 0.0,
                static_seconds: float = 600.0,
                rate_seconds: float = 30.0, rest_seconds: float = REST_SECONDS,
                tune_seconds: float = 0.0, chunk: int | None = None, seed: int = 0,
                devices=None, unit: str = "u", progress=None,
                markov_states: bool = True) -> MonteCarloResult:
    """Monte-Carlo of the array filter over seeds and array sizes (see the module docstring).

    **Arguments:**

    - `params`: one gyro type's noise (scalar fields) in the rate unit `unit`; every gyro of
      the simulated arrays has it (quantization, bias instability and ramp included in the
      simulation; the filter models N and K, as the paper's, and a Gauss-Markov term G, Tc as
      a state of every gyro with `markov_states`).
    - `fs` [Hz]; `q_omega` [u^2/s^3]: the Allan-derived filter's rate process noise; default
      from the profile itself, Var(diff(omega)) fs (the random walk with the profile's
      increments).
    - `sizes`: array sizes N (1 is added if missing: improvements are relative to one gyro).
    - `runs`: simulated arrays per size; `rho`: the correlation between gyros of both the white
      noise and the random walks (equicorrelated; must keep the largest array's correlation
      matrix positive definite: rho > -1 / (max(sizes) - 1)).
    - `static_seconds`: length of each static log (Allan fit of the output); `rate_seconds`:
      length of each rate-table log (the paper's profile after `rest_seconds` at rest; the
      RMSEs are scored after the rest).
    - `tune_seconds`: with > 0, each size's filter is also tuned (`tune_filter`, tracking loss)
      on one training rate-table log of this length, drawn apart from the runs.
    - `chunk`: runs per device per compiled call, the block (default 8, fewer where 8 would
      take more than about 1 GiB of working memory per device; at most `runs`); the same
      `chunk` gives the same result bit for bit on any number of devices or processes.
      `devices`: the devices to shard the runs over
      (default all, every process's under `jax.distributed`).
    - `seed`: the base seed; `progress`: optional callable(str) for progress messages.
    - `markov_states`: where `params` has a Gauss-Markov term (G > 0), the filters carry it
      as a state of every gyro (default); False leaves it out of the filters (the logs keep
      it). Their rates then come from the shared-gain recursion over all the states (the
      two-state reduction of exchangeable gyros has no Gauss-Markov state).

    **Returns:**

    A `MonteCarloResult`.
    """
    t_start = time.perf_counter()
    say = progress or (lambda _m: None)
    sizes, runs, fs, static_seconds, rate_seconds, rest_seconds, tune_seconds = (
        check_settings(params, fs, sizes, runs, rho, static_seconds, rate_seconds,
                       rest_seconds, tune_seconds))
    n_max = sizes[-1]
    devices = list(jax.devices() if devices is None else devices)
    n_dev = len(devices)
    if n_dev == 0:
        raise ValueError("`devices` is empty: give at least one JAX device (default: all)")

    n_static = int(round(static_seconds * fs))
    rest = int(round(rest_seconds * fs))
    table = rate_table("paper", fs, rate_seconds - rest_seconds)
    truth = jnp.concatenate([jnp.zeros(rest), table.rate])
    if q_omega is None:
        q_omega = float(np.var(np.diff(np.asarray(truth))) * fs)
    q_omega = real(q_omega, "q_omega", "a positive PSD [u^2/s^3]", lambda v: v > 0)
    arw0, rrw0 = float(params.N), float(params.K)
    simulated_gm = float(params.G) > 0
    gm = (float(params.G), float(params.Tc)) if simulated_gm and markov_states else None
    models = [_padded_model(n, np.full(n, arw0), np.full(n, rrw0), n_max, fs, q_omega, rho,
                            gm) for n in sizes]

    c_all = _equicorrelation(n_max, rho)
    tuned_q = np.full(len(sizes), np.nan)
    tuned_k = np.full(len(sizes), np.nan)
    tuned_models = models
    if tune_seconds > 0:
        tuned_models = []
        k_train = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
        n_train = int(round(tune_seconds * fs))
        train_truth = np.concatenate([np.zeros(rest), np.asarray(
            rate_table("paper", fs, max(tune_seconds - rest_seconds, 1.0 / fs)).rate)])[:n_train]
        for j, n in enumerate(sizes):
            say(f"tuning the {n}-gyro filter on a {tune_seconds:g} s training log")
            p_n = jax.tree.map(lambda a: jnp.full(n, a), params.broadcast())
            c = c_all[:n, :n]
            noise = _simulate(jax.random.fold_in(k_train, n), p_n, jnp.asarray(fs),
                              train_truth.size, correlation_factor(c, n, "rho"),
                              correlation_factor(c, n, "rho"), float(params.B) > 0, 2,
                              simulated_gm)
            own_gm = {} if gm is None else {"G": np.full(n, gm[0]), "Tc": np.full(n, gm[1])}
            start = GyroArrayModel.from_noise(NoiseParams(N=np.full(n, arw0),
                                                          K=np.full(n, rrw0), **own_gm),
                                              fs, q_omega, corr_white=c, corr_rrw=c)
            res = tune_filter(start, train_truth[:, None] + np.asarray(noise), train_truth,
                              burn_in=rest, at_rest=rest_flags(train_truth.size, rest))
            tm = res.model
            tuned_q[j] = float(tm.q_omega)
            tuned_k[j] = float(np.mean(np.asarray(tm.K))) / rrw0
            tuned_models.append(_padded_model(
                n, np.asarray(tm.N), np.asarray(tm.K), n_max, fs, float(tm.q_omega), rho,
                None if gm is None else (np.asarray(tm.G), np.asarray(tm.Tc))))

    lchol = correlation_factor(c_all, n_max, "rho")
    p_sim = jax.tree.map(lambda a: jnp.full(n_max, a), params.broadcast())
    chunk_fn = _make_chunk(p_sim, jnp.asarray(fs), n_static, truth, lchol, lchol,
                           float(params.B) > 0, rho == 0.0, rest, sizes,
                           tuned=tune_seconds > 0,
                           common_mode=tuple(all(common_mode_exact(m, n) for m, n in
                                                 zip(ms, sizes))
                                             for ms in (models, tuned_models)),
                           markov=simulated_gm)
    if chunk is None:
        # simulation (flicker grid 2x, complex) and the outputs dominate: ~64 bytes per
        # sample per gyro and run
        per_run = 64 * n_max * (n_static + truth.shape[0]) + 8 * len(sizes) * n_static
        chunk = max(1, min(_DEFAULT_BLOCK, int(2 ** 30 // per_run)))
    chunk = min(whole(chunk, "chunk", 1, "a positive number of runs per device"), runs)
    per_call = chunk * n_dev
    mesh = Mesh(np.asarray(devices), ("runs",))
    shard = NamedSharding(mesh, PartitionSpec("runs"))
    replicated = NamedSharding(mesh, PartitionSpec())
    chunk_fn = jax.jit(chunk_fn, out_shardings=shard)  # one block per device, in and out
    consts = jax.tree.map(lambda a: _global(a, replicated),
                          (_stack(models), _stack(tuned_models)))
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)

    # the fit of the static output's AVAR: above the slowest size's tracking time constant
    # (the filter low-passes the white floor below it) and after the warm-up transient
    skip = min(n_static // 4, int(round(fs * 20 * max(_tracking_time(m) for m in models))))
    tau_min = 50.0 * max(_tracking_time(m) for m in models)
    # the fits of this process's blocks (NaN elsewhere); gathered from their owners at the end
    arw = np.full((runs, len(sizes)), np.nan)
    rrw = np.full((runs, len(sizes)), np.nan)
    fitted_here = np.zeros(runs, bool)
    rmse_a = np.zeros((runs, len(sizes)))
    rmse_t = np.zeros((runs, len(sizes)))
    rmse_raw = np.zeros(runs)
    n_proc = jax.process_count()
    for lo in range(0, runs, per_call):
        hi = min(lo + per_call, runs)
        k = keys[lo:hi]
        if k.shape[0] < per_call:  # the last call padded to the compiled size, extras dropped
            k = jnp.concatenate([k, jnp.repeat(k[-1:], per_call - k.shape[0], axis=0)])
        say(f"runs {lo + 1}-{hi} of {runs}: simulating and filtering ({n_dev} "
            f"device{'s' if n_dev > 1 else ''}" + (f", {n_proc} processes)" if n_proc > 1
                                                    else ")"))
        out_static, *scores = chunk_fn(_global(k, shard), *consts)
        ra, rt, rr = (np.asarray(process_allgather(a, tiled=True))[:hi - lo] for a in scores)
        rmse_a[lo:hi], rmse_t[lo:hi], rmse_raw[lo:hi] = ra, rt, rr
        say(f"runs {lo + 1}-{hi} of {runs}: fitting the outputs' Allan variances")
        for part in sorted(out_static.addressable_shards,
                           key=lambda p: p.index[0].indices(per_call)[0]):
            b_lo = lo + part.index[0].indices(per_call)[0]  # its block: runs b_lo .. b_hi - 1
            b_hi = min(b_lo + chunk, hi)
            if b_lo >= hi:
                continue  # a block of padding only
            m = b_hi - b_lo
            series = np.asarray(part.data)[:m, :, skip:]  # (m, sizes, T)
            av = allan_variance(series.reshape(m * len(sizes), -1).T, fs)
            fits = fit_allan(av, terms=("N", "K"), tau_min=tau_min, throw=False)
            for i, fit in enumerate(fits):
                r, s = divmod(i, len(sizes))
                if not (isinstance(fit, AllanFit) and fit.status.startswith("success")):
                    continue
                arw[b_lo + r, s] = float(fit.params.N)
                if "K" in fit.terms:
                    rrw[b_lo + r, s] = float(fit.params.K)
            fitted_here[b_lo:b_hi] = True
    if n_proc > 1:  # each run's fit from the process that owns its block
        owner = np.argmax(np.asarray(process_allgather(fitted_here)), axis=0)
        arw, rrw = (np.asarray(process_allgather(a))[owner, np.arange(runs)]
                    for a in (arw, rrw))
    if tune_seconds <= 0:
        rmse_t[:] = np.nan
    preds = [fused_noise(GyroArrayModel.from_noise(
        NoiseParams(N=np.full(n, arw0), K=np.full(n, rrw0)), fs, q_omega,
        corr_white=_equicorrelation(n, rho), corr_rrw=_equicorrelation(n, rho)))
        for n in sizes]
    return MonteCarloResult(
        sizes=tuple(sizes), runs=int(runs), rho=float(rho), fs=float(fs), unit=unit, arw=arw,
        rrw=rrw, arw_pred=np.array([float(p.N) for p in preds]),
        rrw_pred=np.array([math.sqrt(float(p.drift_growth)) for p in preds]),
        rmse_allan=rmse_a, rmse_tuned=rmse_t, rmse_raw=rmse_raw, q_omega=float(q_omega),
        tuned_q_omega=tuned_q, tuned_k_ratio=tuned_k, seconds=time.perf_counter() - t_start,
        n_devices=n_dev, markov_states=gm is not None)


def plot_monte_carlo(results):
    """Improvement over one gyro vs N (fitted ARW, RMSE), with the sqrt(N) line and the
    `fused_noise` curve; one colour per correlation scenario. Returns the figure."""
    import matplotlib.pyplot as plt

    results = results if isinstance(results, (list, tuple)) else [results]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    n_all = sorted({n for r in results for n in r.sizes})
    for ax in axes:
        ax.plot(n_all, np.sqrt(n_all), "k--", lw=1, label="sqrt(N)")
    for i, r in enumerate(results):
        imp = r.improvement()
        colour = f"C{i}"
        label = f"rho = {r.rho:g}"
        axes[0].errorbar(r.sizes, imp["arw"], yerr=1.96 * imp["arw_se"], fmt="o", color=colour,
                         capsize=3, label=f"{label}: fitted ARW")
        axes[0].plot(r.sizes, imp["arw_pred"], "-", color=colour, lw=1,
                     label=f"{label}: fused_noise")
        axes[1].errorbar(r.sizes, imp["rmse_allan"], yerr=1.96 * imp["rmse_allan_se"], fmt="o",
                         color=colour, capsize=3, label=f"{label}: Allan-derived KF")
        if np.any(np.isfinite(imp["rmse_tuned"])):
            axes[1].errorbar(r.sizes, imp["rmse_tuned"], yerr=1.96 * imp["rmse_tuned_se"],
                             fmt="s", mfc="none", color=colour, capsize=3,
                             label=f"{label}: tuned KF")
    axes[0].set_title("Angle random walk of the fused rate")
    axes[1].set_title("Rate-table RMSE")
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_yscale("log", base=2)
        ax.set_xlabel("gyros in the array, N")
        ax.set_ylabel("improvement over one gyro (x)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    runs = results[0].runs
    fig.suptitle(f"Monte-Carlo over array sizes ({runs} runs per size; bars: 95% of the mean)")
    fig.tight_layout()
    return fig
