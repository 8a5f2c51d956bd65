"""The loss's noise: block scores and the expected Hessian in one forward pass, the sandwich
covariance over the blocks and over logs simulated from the tuned model."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._loss import _Logs, _per_sample, _Problem

# A parameter is identified when its standard error of ln(value) is below ln(2) / 2: a change
# by a factor of 2 then moves the training loss by more than the loss's own noise (for a
# quadratic loss, the rise at a step d is d / (2 s.e.) standard deviations of its noise).
IDENTIFIED_SE_LN = math.log(2.0) / 2


@eqx.filter_jit
def _scores(problem: _Problem, phi, w_train):
    """At `phi`: each block's share of the optimised loss differentiated ((blocks,
    parameters)) and the expected Hessian of the training loss (no prior), both from one
    forward-mode pass over the per-sample rate errors e and NLL terms l and their derivatives
    de, dl:
    - tracking: the Gauss-Newton form 2 sum de de^T / n. Under the model the data come from,
      it is the Hessian's expectation: the filter's error is then orthogonal to every
      function of the past samples, e's second derivatives included.
    - NLL: the outer product of the per-sample scores, sum dl dl^T / (2 n) (the information
      identity for l = -2 ln L_t, whose scores are martingale differences);
    - combined: their sum, weighted as the loss."""
    def per_sample(ph):
        out = _per_sample(problem.model_at(ph), problem.logs, problem.structured)
        return out, out[0]

    (de, dl), err = jax.jacfwd(per_sample, has_aux=True)(phi)
    blocks = problem.blocks
    p = phi.shape[0]
    n = blocks.n

    def per_block(values, ids):
        return jax.ops.segment_sum(values, ids, n + 1)[:n]

    sq_ids, nll_ids = blocks.sq_ids.ravel(), blocks.nll_ids.ravel()
    sq_in = (sq_ids < n).astype(err.dtype) * w_train[jnp.minimum(sq_ids, n - 1)]
    nll_in = (nll_ids < n).astype(err.dtype) * w_train[jnp.minimum(nll_ids, n - 1)]
    e, d = err.ravel(), de.reshape(-1, p)
    dlf = dl.reshape(-1, p)
    den_sq = jnp.sum(w_train * blocks.sq_count) * problem.scale
    den_nll = jnp.sum(w_train * blocks.nll_count)
    g_sq = per_block(2.0 * e[:, None] * d, sq_ids) / den_sq
    h_sq = 2.0 * (d * sq_in[:, None]).T @ d / den_sq
    g_nll = per_block(dlf, nll_ids) / den_nll
    h_nll = (dlf * nll_in[:, None]).T @ dlf / (2.0 * den_nll)
    if problem.loss == "tracking":
        return g_sq, h_sq
    if problem.loss == "nll":
        return g_nll, h_nll
    cw = problem.combined_weight
    return g_nll + cw * g_sq, h_nll + cw * h_sq


def _noise(problem, tuned, phi, w_train, noise_logs: int, seed: int):
    """The sandwich covariances of the free ln parameters at `phi` (the training blocks'
    scores with the log's Hessian; and, with `noise_logs`, the gradients over logs simulated
    from `tuned` with their mean Hessian), and each parameter's larger standard error."""
    train = np.asarray(w_train) > 0
    g, hess = _scores(problem, phi, w_train)
    cov, se = _sandwich(np.asarray(g)[train], np.asarray(hess),
                        problem.blocks.log_of[train])
    covs = [cov]
    if noise_logs:
        sim = [_sim_scores(problem, zs, phi, w_train)
               for zs in _simulated(tuned, problem.logs, problem.loss, seed, noise_logs)]
        cov_sim, se_sim = _sandwich(np.stack([np.asarray(g) for g, _ in sim]),
                                    np.mean([np.asarray(h) for _, h in sim], axis=0), None)
        covs.append(cov_sim)
        se = np.maximum(se, se_sim)
    return covs, se


def _long_run_cov(x: np.ndarray, log_of) -> np.ndarray:
    """Covariance of the sum of the rows of x (blocks in time order, `log_of` each row's
    log): the rows centred, with a Bartlett (Newey-West) window over neighbouring blocks of
    one log, since the filter's state carries errors from block to block. `log_of` None:
    independent rows (one per simulated log), the covariance of one row."""
    x = x - x.mean(axis=0)
    if log_of is None:
        return x.T @ x / max(len(x) - 1, 1)
    m = int(max(1, math.floor(4 * (len(x) / 100) ** (2 / 9))))
    cov = x.T @ x
    for lag in range(1, m + 1):
        same = log_of[lag:] == log_of[:-lag]
        gamma = (x[lag:] * same[:, None]).T @ x[:-lag]
        cov += (1 - lag / (m + 1)) * (gamma + gamma.T)
    return cov * len(x) / max(len(x) - 1, 1)


def _sandwich(g: np.ndarray, hess: np.ndarray, log_of):
    """The covariance of the free ln parameters, H^-1 J H^-1, and each one's standard error
    (inf along a direction of no positive curvature). J: the long-run covariance of the
    training blocks' scores (rows g, `log_of` their logs), or with `log_of` None the
    covariance of the training loss's gradient over simulated logs (rows g)."""
    ev, vec = np.linalg.eigh(0.5 * (hess + hess.T))
    good = ev > 1e-12 * max(ev.max(), 1e-300)
    h_inv = (vec[:, good] / ev[good]) @ vec[:, good].T
    cov = h_inv @ _long_run_cov(g, log_of) @ h_inv
    flat = np.sum(vec[:, ~good] ** 2, axis=1) > 1e-2
    se = np.where(flat, np.inf, np.sqrt(np.maximum(np.diagonal(cov), 0.0)))
    return cov, se


def _simulated(model, logs: _Logs, loss: str, seed: int, count: int, stream: int = 0):
    """`count` sets of logs drawn from `model` (`GyroArrayModel.simulate`), each like the real
    ones: their lengths and padding, their true rate (for the NLL, the model's own rate
    random walk, at 0 where at rest and walking on from 0 after). Yields (L, T, N) arrays,
    one set at a time; `stream` separates draws for different uses (the noise, the
    bootstrap) under one seed."""
    t_pad = logs.z.shape[1]
    for s in range(count):
        zs = []
        for i, t_len in enumerate(logs.lengths):
            rng = np.random.default_rng([seed, stream, s, i])
            if loss == "nll":
                z, x = model.simulate(rng, t_len)
                if logs.rest is not None:
                    rate = x[:, -1]
                    z = z - (rate - _rested(rate, np.asarray(logs.rest[i, :t_len])))[:, None]
            else:
                z, _ = model.simulate(rng, t_len, omega=np.asarray(logs.truth[i, :t_len]))
            zs.append(np.pad(z, ((0, t_pad - t_len), (0, 0))))
        yield jnp.asarray(np.stack(zs))


def _rested(rate: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """A rate path held at 0 where `rest`, and walking on from 0 with the same steps after
    each rest (before the first, as it was)."""
    last = np.maximum.accumulate(np.where(rest, np.arange(len(rate)), -1))
    return np.where(last >= 0, rate - rate[np.maximum(last, 0)], rate)


def _with_logs(problem: _Problem, z) -> _Problem:
    return eqx.tree_at(lambda p: p.logs.z, problem, z)


@eqx.filter_jit
def _sim_scores(problem, z, phi, w_train):
    """The gradient of the optimised training loss at `phi` on the logs `z`, and its Hessian
    (`_scores`: Gauss-Newton for tracking)."""
    g, hess = _scores(_with_logs(problem, z), phi, w_train)
    return jnp.sum(w_train[:, None] * g, axis=0), hess


@eqx.filter_jit
def _sim_values(problem, z, phis, w_val):
    """The optimised validation loss of each candidate `phis` on the logs `z`."""
    p = _with_logs(problem, z)
    return jax.lax.map(lambda ph: jnp.sum(w_val * p.parts(p.sums(ph), w_val)), phis)
