"""The losses `tune_filter` minimises: the filter over one or several logs (checkpointed
scan), the logs cut into time blocks, and the problem one tuning evaluates."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax import GyroArrayModel
from gyrojax._args import whole
from gyrojax._kalman import (
    _check_inputs,
    _mv,
    _sequential_update,
    _whitened,
    check_at_rest,
    pin_rate,
)

LOSSES = ("tracking", "nll", "combined")


def _with_theta(model: GyroArrayModel, theta):
    n = model.n_gyros
    v = jnp.exp(theta)
    return eqx.tree_at(lambda m: (m.N, m.K, m.q_omega), model, (v[:n], v[n:2 * n], v[2 * n]))


def _structured(model: GyroArrayModel) -> bool:
    """Whether H = [I | 1] can be read directly: uncorrelated white noise, no Gauss-Markov
    states (those take dense rows)."""
    return (not model.markov
            and bool(np.array_equal(np.asarray(model.corr_white), np.eye(model.n_gyros))))


def _loss_parts(model: GyroArrayModel, z, truth, valid, chunk: int, structured: bool = False,
                rest=None):
    """Per sample, the rate error (estimate - truth) and the innovation NLL (sum of ln s +
    e^2 / s over the rows, -2 ln L of the gyros given the rest) of the filter over one log, by
    a checkpointed two-level scan; both 0 where not `valid`. z, truth, valid (and the zero-rate
    flags `rest`, if any) are padded to a multiple of `chunk`; padding is not valid and is
    masked out of the updates. `structured` (uncorrelated white noise, no Gauss-Markov
    states) reads H = [I | 1] directly with R's diagonal instead of whitened dense rows: the
    same filter, with a value and gradient 1.5x (tracking) to 2.4x (NLL) faster at N = 2
    (`benchmarks/bench_tuning.py`), as in `kalman_filter`."""
    f, q, h, r = model.discrete()
    if structured:
        hw, li, r_rows, log_det_r = None, None, jnp.diagonal(r), 0.0
    else:
        hw, li = _whitened(h, r)
        r_rows = jnp.ones(h.shape[0])
        log_det_r = -2.0 * jnp.sum(jnp.log(jnp.diagonal(li)))
    fd = jnp.diagonal(f)
    ff = jnp.outer(fd, fd)
    n = model.n_gyros

    def step(carry, inp):
        x, p = carry
        zk, tk, vk = inp[:3]
        mk = jnp.broadcast_to(vk, (n,))
        zw = zk if structured else _mv(li, zk)
        x, p, nll_k = _sequential_update(x, p, zw, mk, hw, r_rows)
        if rest is not None:
            x, p = pin_rate(x, p, inp[3])
        err = x[-1] - tk  # the rate: the last state
        out = (jnp.where(vk, err, 0.0), jnp.where(vk, nll_k + log_det_r, 0.0))
        return (fd * x, ff * p + q), out

    # Rematerialised per step as well as per block: the backward pass then stores only the
    # carry per step (not the step's ~50 scalar intermediates, each its own buffer and kernel
    # on XLA:CPU) and recomputes the fused forward step. Measured at N = 2, 10^5 steps: value
    # and gradient of the tracking loss (whitened rows) 4.2 us/step against 11 without it.
    step = jax.checkpoint(step)

    @jax.checkpoint
    def block(carry, inp):
        return jax.lax.scan(step, carry, inp)

    shape = (-1, chunk)
    inputs = (z.reshape(*shape, n), truth.reshape(shape), valid.reshape(shape))
    if rest is not None:
        inputs = (*inputs, rest.reshape(shape))
    _, (err, nll) = jax.lax.scan(block, (model.x0, model.P0), inputs)
    return err.reshape(-1), nll.reshape(-1)


def _one_log(model, z, omega_true, burn_in, at_rest, *, needs_truth: bool, what: str,
             index=None):
    """One log checked: (z float64, truth, at_rest flags or None, T), or a clear error that
    names the log where there are several."""
    where = "" if index is None else f" (log {index})"
    try:
        zc, _ = _check_inputs(model, z, None)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{err}{where}") from None
    t_len = zc.shape[0]
    try:
        at_rest = check_at_rest(at_rest, t_len)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{err}{where}") from None
    if omega_true is not None or needs_truth:
        if omega_true is None:
            raise ValueError(f"loss={what!r} needs `omega_true`, the rate table's true rate"
                             f"{where}")
        truth = jnp.asarray(omega_true, jnp.float64)
        if truth.shape != (t_len,) or not bool(jnp.all(jnp.isfinite(truth))):
            raise ValueError(f"`omega_true` must be {t_len} finite values, one per sample"
                             f"{where}")
    else:
        truth = jnp.zeros(t_len)
    span = f"a number of samples in [0, {t_len})"
    if whole(burn_in, "burn_in", 0, span) >= t_len:
        raise ValueError(f"`burn_in` must be {span}, got {burn_in!r}{where}")
    return zc, truth, at_rest, t_len


def _as_logs(value, several: bool, name: str):
    """A list of per-log values from one log's value, a list/tuple, or a stacked array."""
    if value is None:
        return None
    if not several:
        return [value]
    if isinstance(value, (list, tuple)):
        return list(value)
    arr = np.asarray(value)
    if arr.ndim < 2:
        raise ValueError(f"`{name}` must hold one entry per log (a list, or an array with the "
                         f"logs on its first axis), got shape {arr.shape}")
    return list(arr)


class _Logs(eqx.Module):
    """The logs stacked and padded to one length (a multiple of the checkpoint chunk):
    z (L, T, N), truth and valid (L, T), rest (L, T) or None; per log its length."""

    z: jax.Array
    truth: jax.Array
    valid: jax.Array
    rest: jax.Array | None
    lengths: tuple = eqx.field(static=True)
    chunk: int = eqx.field(static=True)


def _prepare(model, z, omega_true, burn_in, *, needs_truth: bool, what: str, at_rest=None):
    """The logs (one (T, N) array, or several: a list or an (L, T, N) array, with
    `omega_true` and `at_rest` given the same way) checked and stacked (`_Logs`)."""
    # a list of logs, not a log written as a list of rows
    several = ((isinstance(z, (list, tuple)) and len(z) > 0 and np.ndim(z[0]) == 2)
               or np.ndim(z) == 3)
    zs = _as_logs(z, several, "z")
    if not zs:
        raise ValueError("`z` holds no log")
    truths = _as_logs(omega_true, several, "omega_true") or [None] * len(zs)
    rests = _as_logs(at_rest, several, "at_rest") or [None] * len(zs)
    for name, vals in (("omega_true", truths), ("at_rest", rests)):
        if len(vals) != len(zs):
            raise ValueError(f"`{name}` has {len(vals)} entries for {len(zs)} logs")
    logs = [_one_log(model, zi, ti, burn_in, ri, needs_truth=needs_truth, what=what,
                     index=i if several else None)
            for i, (zi, ti, ri) in enumerate(zip(zs, truths, rests))]
    lengths = tuple(int(lg[3]) for lg in logs)
    t_max = max(lengths)
    chunk = max(int(math.ceil(math.sqrt(t_max))), 1)
    t_pad = -(-t_max // chunk) * chunk
    any_rest = any(lg[2] is not None for lg in logs)

    def pad(a, fill=0.0):
        return jnp.concatenate([a, jnp.full((t_pad - a.shape[0], *a.shape[1:]), fill,
                                            a.dtype)])

    zp = jnp.stack([pad(lg[0]) for lg in logs])
    tp = jnp.stack([pad(lg[1]) for lg in logs])
    vp = jnp.stack([pad(jnp.ones(lg[3], bool), False) for lg in logs])
    rp = (jnp.stack([pad(jnp.zeros(lg[3], bool) if lg[2] is None else lg[2], False)
                     for lg in logs]) if any_rest else None)
    return _Logs(zp, tp, vp, rp, lengths, chunk)


def filter_losses(model: GyroArrayModel, z, omega_true=None, *, burn_in: int = 0,
                  at_rest=None) -> dict:
    """The two losses `tune_filter` minimises, for one model: `{"tracking": MSE of the fused
    rate against `omega_true` after `burn_in` samples [u^2] (NaN without a truth), "nll": the
    innovation negative log-likelihood per sample (sum of ln s + e^2 / s over the rows, s in
    u^2: -2 ln L / T up to a constant)}`, with the filter's zero-rate update where `at_rest`
    (as in `kalman_filter`). For exploring loss landscapes. Several logs (a list, or arrays
    with the logs on the first axis) give the losses over all of them."""
    truths = omega_true if isinstance(omega_true, (list, tuple)) else [omega_true]
    has_truth = omega_true is not None and any(t is not None for t in truths)
    logs = _prepare(model, z, omega_true, burn_in, at_rest=at_rest, what="tracking",
                    needs_truth=has_truth)
    err, nll = _per_sample_jit(model, logs, _structured(model))
    sq = err * err
    scored = jnp.arange(logs.z.shape[1]) >= burn_in
    n_scored = sum(t - burn_in for t in logs.lengths)
    return {"tracking": (float(jnp.sum(jnp.where(scored, sq, 0.0))) / n_scored
                         if has_truth else float("nan")),
            "nll": float(jnp.sum(nll)) / sum(logs.lengths)}


def _per_sample(model, logs: _Logs, structured: bool):
    """`_loss_parts` over every log: (L, T) rate errors and NLL terms."""
    if logs.rest is None:
        return jax.vmap(lambda z, t, v: _loss_parts(model, z, t, v, logs.chunk, structured))(
            logs.z, logs.truth, logs.valid)
    return jax.vmap(lambda z, t, v, r: _loss_parts(model, z, t, v, logs.chunk, structured, r))(
        logs.z, logs.truth, logs.valid, logs.rest)


_per_sample_jit = eqx.filter_jit(_per_sample)


class _Blocks(eqx.Module):
    """The scored samples of every log cut into time blocks, the unit of validation, of the
    loss's sampling noise and of the bootstrap.

    - `sq_ids`, `nll_ids`: (L, T) the block of each sample for the tracking loss (after the
      burn-in) and for the NLL (the burn-in joins its log's first block); `n` for none.
    - `sq_count`, `nll_count`: samples per block; `validation`: (n,) held-out blocks;
      `log_of`: each block's log (blocks are numbered in time order within a log).
    """

    sq_ids: jax.Array
    nll_ids: jax.Array
    sq_count: jax.Array
    nll_count: jax.Array
    held_out: tuple = eqx.field(static=True)
    logs_of: tuple = eqx.field(static=True)
    n: int = eqx.field(static=True)

    @property
    def validation(self) -> np.ndarray:
        return np.asarray(self.held_out, bool)

    @property
    def log_of(self) -> np.ndarray:
        return np.asarray(self.logs_of, int)


def _cut_blocks(logs: _Logs, burn_in: int, length: int, every: int) -> _Blocks:
    """Blocks of `length` samples from each log's `burn_in` on (the last block of a log takes
    the remainder); every `every`-th block of a log held out (none for 0)."""
    t_pad = logs.z.shape[1]
    sq_ids, nll_ids, log_of, validation = [], [], [], []
    total = 0
    for i, t_len in enumerate(logs.lengths):
        n_b = max((t_len - burn_in) // length, 1)
        t = np.arange(t_pad)
        local = np.minimum((t - burn_in) // length, n_b - 1)
        ids = np.where((t >= burn_in) & (t < t_len), total + local, -1)
        nll = np.where((t < burn_in), total, ids)
        sq_ids.append(ids)
        nll_ids.append(nll)
        log_of += [i] * n_b
        validation += [every > 0 and j % every == every - 1 for j in range(n_b)]
        total += n_b
    sq_ids, nll_ids = (np.where(np.stack(a) < 0, total, np.stack(a)) for a in (sq_ids, nll_ids))
    count = [np.bincount(a.ravel(), minlength=total + 1)[:total] for a in (sq_ids, nll_ids)]
    return _Blocks(jnp.asarray(sq_ids), jnp.asarray(nll_ids), jnp.asarray(count[0], float),
                   jnp.asarray(count[1], float), tuple(validation), tuple(log_of), total)


def _block_sums(model, logs: _Logs, blocks: _Blocks, structured: bool):
    """(sum of squared rate errors, sum of NLL terms) in every block."""
    err, nll = _per_sample(model, logs, structured)
    n = blocks.n
    return (jax.ops.segment_sum((err * err).ravel(), blocks.sq_ids.ravel(), n + 1)[:n],
            jax.ops.segment_sum(nll.ravel(), blocks.nll_ids.ravel(), n + 1)[:n])


class _Problem(eqx.Module):
    """What one tuning evaluates: the start model, the logs, their blocks and the loss's
    constants (`scale`: the tracking MSE at the start on the training blocks, which the
    optimiser divides by; `combined_weight`)."""

    model: GyroArrayModel
    logs: _Logs
    blocks: _Blocks
    scale: jax.Array
    combined_weight: jax.Array
    loss: str = eqx.field(static=True)
    structured: bool = eqx.field(static=True)
    free: tuple = eqx.field(static=True)

    def theta(self, phi=None):
        """Every ln parameter, the free ones set to `phi` (None: the start's)."""
        m = self.model
        theta0 = jnp.log(jnp.concatenate([m.N, m.K, m.q_omega[None]]))
        return theta0 if phi is None else theta0.at[np.flatnonzero(self.free)].set(phi)

    def phi0(self):
        """The free ln parameters at the start."""
        return self.theta()[np.flatnonzero(self.free)]

    def model_at(self, phi) -> GyroArrayModel:
        """The start model with the free parameters at `phi`."""
        return _with_theta(self.model, self.theta(phi))

    def sums(self, phi):
        return _block_sums(self.model_at(phi), self.logs, self.blocks, self.structured)

    def value(self, sums, w):
        """The loss as documented over the blocks weighted `w` (0 / 1 / bootstrap counts):
        tracking MSE [u^2], NLL per sample, or NLL + weight x MSE / its start value."""
        sq, nll = sums
        mse = jnp.sum(w * sq) / jnp.sum(w * self.blocks.sq_count)
        per = jnp.sum(w * nll) / jnp.sum(w * self.blocks.nll_count)
        return {"tracking": mse, "nll": per,
                "combined": per + self.combined_weight * mse / self.scale}[self.loss]

    def parts(self, sums, w):
        """Each block's share of the optimised loss (the value over `scale` for tracking), the
        denominators fixed by the blocks `w`: they sum to it over those blocks."""
        sq, nll = sums
        mse = sq / (jnp.sum(w * self.blocks.sq_count) * self.scale)
        per = nll / jnp.sum(w * self.blocks.nll_count)
        return {"tracking": mse, "nll": per,
                "combined": per + self.combined_weight * mse}[self.loss]

    def optimised(self, value):
        return value / self.scale if self.loss == "tracking" else value


_sums_jit = eqx.filter_jit(lambda problem, phi: problem.sums(phi))
