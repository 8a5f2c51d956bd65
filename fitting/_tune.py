"""Learned noise tuning: the array filter's noise parameters refined by gradient descent through
the filter, on a rate-table log with a known true rate (tracking error) or on the innovations
alone (likelihood).

Parameters are theta = (ln N_1..N_N, ln K_1..K_N, ln q_omega): every iterate is a valid model.

Identifiability. The tracking loss only sees the filter's gains, and the gains are unchanged
when Q, R (and P0, which is held) are scaled together: tracking error fixes ratios, not the
scale. With `loss="tracking"` the first gyro's N is therefore held at its starting value and
the identifiable quantities are the ratios to it (K_i^2 / N_1^2, N_i^2 / N_1^2,
q_omega / N_1^2). The innovation likelihood (`loss="nll"`) fixes the absolute scale as well.
Either way the Hessian of the loss at the optimum says which directions the data constrain:
for the NLL its inverse is the parameters' covariance (Fisher information, the loss being a
log-likelihood); for tracking, directions whose curvature is below 1e-6 of the largest are
flagged as not constrained, and no standard error is given (a curvature-based one was measured
10x too small: the rate errors are strongly correlated and the loss far from quadratic).

Gradients are reverse mode through the scan, checkpointed in chunks of about sqrt(T) steps so
memory grows like sqrt(T), not T.
"""

import itertools
import math
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from gyrojax import GyroArrayModel
from gyrojax._args import real, whole
from gyrojax._kalman import (
    _check_inputs,
    _mv,
    _sequential_update,
    _whitened,
    check_at_rest,
    check_model,
    pin_rate,
)

LOSSES = ("tracking", "nll", "combined")
# A weak log-normal prior centred on the start values [per ln-unit^2 of the loss BFGS sees,
# the tracking MSE over its start value or the NLL per sample]: where the data leave the loss
# flatter than this (a direction they do not constrain), a parameter stays at its start, the
# Allan-derived value, instead of wandering to an arbitrary one (measured with the zero-rate
# update on 100 s logs: q_omega x 9e5 and K_2 x 1e-6, for a loss 1e-4 lower), and BFGS
# converges. Identifiability is judged on the loss without it.
PRIOR_WEIGHT = 1e-6


class TuneResult(eqx.Module):
    """Outcome of `tune_filter`.

    - `model`: the tuned `GyroArrayModel`; `start`: the model it started from.
    - `loss_history` (also `history`): the loss at every evaluation (line-search trials
      included; the last is the Hessian's, at the optimum).
    - `status`: the solver's result ("success" or why not); `steps`: iterations taken.
    - `identifiable`: per parameter name (N_i, K_i, q_omega), whether the data constrain it.
    - `ratios`: the scale-free quantities K_i^2/N_1^2, N_i^2/N_1^2, q_omega/N_1^2, tuned and
      start, with a standard error of ln(ratio) where it is identified.
    - `stderr_log`: standard error of each ln parameter (NaN where held or not identified).
    """

    model: GyroArrayModel
    start: GyroArrayModel
    loss_history: jax.Array
    loss: str = eqx.field(static=True)
    status: str = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    identifiable: dict = eqx.field(static=True)
    stderr_log: dict = eqx.field(static=True)
    ratios: dict = eqx.field(static=True)
    seconds: float = eqx.field(static=True)

    @property
    def history(self) -> jax.Array:
        """`loss_history`: the loss at every evaluation."""
        return self.loss_history

    def comparison(self, unit: str = "u") -> str:
        """A Markdown table: start (Allan-derived) vs tuned, per parameter, with units (rates
        in `unit`, time in s); a parameter the loss holds is marked "held"."""
        units = _units(unit)
        rows = ["| parameter | unit | start | tuned | tuned / start | identified | s.e. of ln |",
                "|---|---|---|---|---|---|---|"]
        for name, a, b in zip(self.names, _flat(self.start), _flat(self.model)):
            se = self.stderr_log[name]
            ident = "held" if self._held(name) else ("yes" if self.identifiable[name] else "no")
            rows.append(f"| {name} | {units[_kind(name)]} | {a:.4g} | {b:.4g} | {b / a:.3g} | "
                        f"{ident} | {'' if not np.isfinite(se) else f'{se:.3g}'} |")
        return "\n".join(rows)

    def ratio_table(self) -> str:
        """A Markdown table of the scale-free ratios (what tracking error can fix)."""
        rows = ["| ratio | unit | start | tuned | tuned / start | s.e. of ln |",
                "|---|---|---|---|---|---|"]
        for label, r in self.ratios.items():
            se = r["stderr_ln"]
            rows.append(f"| {label} | {_RATIO_UNITS[_kind(label)]} | {r['start']:.4g} | "
                        f"{r['tuned']:.4g} | {r['tuned'] / r['start']:.3g} | "
                        f"{'' if not np.isfinite(se) else f'{se:.3g}'} |")
        return "\n".join(rows)

    def _held(self, name: str) -> bool:
        return self.loss == "tracking" and name == "N_1"

    def to_json(self, unit: str = "u") -> dict:
        """Start and tuned value of every parameter with its unit (rates in `unit`, time in
        s), the ratios, identifiability and the solver's outcome; standard JSON (NaN -> null).
        """
        from gyrojax._io import json_number

        units = _units(unit)
        params = {}
        for name, a, b in zip(self.names, _flat(self.start), _flat(self.model)):
            params[name] = {"start": json_number(a), "tuned": json_number(b),
                            "tuned_over_start": json_number(b / a), "unit": units[_kind(name)],
                            "held": self._held(name),
                            "identifiable": bool(self.identifiable[name]),
                            "stderr_ln": json_number(self.stderr_log[name])}
        ratios = {label: {"start": json_number(r["start"]), "tuned": json_number(r["tuned"]),
                          "stderr_ln": json_number(r["stderr_ln"]),
                          "unit": _RATIO_UNITS[_kind(label)]}
                  for label, r in self.ratios.items()}
        loss_unit = {"tracking": f"({unit})^2 (mean squared rate error)",
                     "nll": f"1 per sample (sum of ln s + e^2 / s over the rows, s in ({unit})^2;"
                            " -2 ln L up to a constant)",
                     "combined": "1 (nll + weight x tracking / its start value)"}[self.loss]
        return {"loss": self.loss, "status": self.status, "steps": self.steps,
                "evaluations": int(self.loss_history.shape[0]), "seconds": self.seconds,
                "params": params, "ratios": ratios,
                "loss_history": {"values": [json_number(v) for v in
                                            np.asarray(self.loss_history)],
                                 "unit": loss_unit}}


_RATIO_UNITS = {"N": "1", "K": "1/s^2", "q_omega": "1/s^4"}  # N_i^2, K_i^2, q_omega over N_1^2


def _units(unit: str) -> dict:
    return {"N": f"{unit}/sqrt(Hz)", "K": f"{unit}/s/sqrt(Hz)", "q_omega": f"({unit})^2/s^3"}


def _kind(name: str) -> str:
    """"N", "K" or "q_omega" for a parameter name (N_2) or a ratio label (K_2^2 / N_1^2)."""
    return "q_omega" if name.startswith("q_omega") else name[0]


def _flat(model: GyroArrayModel) -> np.ndarray:
    return np.r_[np.asarray(model.N), np.asarray(model.K), float(model.q_omega)]


def _names(n: int) -> tuple:
    return (*[f"N_{i + 1}" for i in range(n)], *[f"K_{i + 1}" for i in range(n)], "q_omega")


def _with_theta(model: GyroArrayModel, theta):
    n = model.n_gyros
    v = jnp.exp(theta)
    return eqx.tree_at(lambda m: (m.N, m.K, m.q_omega), model, (v[:n], v[n:2 * n], v[2 * n]))


def _structured(model: GyroArrayModel) -> bool:
    """Whether H = [I | 1] can be read directly: uncorrelated white noise, no Gauss-Markov
    states (those take dense rows)."""
    return (not model.markov
            and bool(np.array_equal(np.asarray(model.corr_white), np.eye(model.n_gyros))))


def _loss_parts(model: GyroArrayModel, z, truth, weight, chunk: int, structured: bool = False,
                rest=None):
    """(sum of weighted squared rate errors, sum of innovation NLL) over the log, by a
    checkpointed two-level scan. z, truth, weight (and the zero-rate flags `rest`, if any)
    are padded to a multiple of `chunk` (padding has weight 0 and is masked out of the
    updates). The NLL is that of the gyros given the rest. `structured` (uncorrelated white
    noise, no Gauss-Markov states) reads H = [I | 1] directly with R's diagonal instead of
    whitened dense rows: the same filter, with a value and gradient 1.5x (tracking) to 2.4x
    (NLL) faster at N = 2 (`benchmarks/bench_tuning.py`), as in `kalman_filter`."""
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
        x, p, sq, nll = carry
        zk, tk, wk = inp[:3]
        mk = jnp.broadcast_to(wk > 0, (n,))
        zw = zk if structured else _mv(li, zk)
        x, p, nll_k = _sequential_update(x, p, zw, mk, hw, r_rows)
        if rest is not None:
            x, p = pin_rate(x, p, inp[3])
        err = x[-1] - tk  # the rate: the last state
        sq = sq + wk * err * err
        nll = nll + jnp.where(wk > 0, nll_k + log_det_r, 0.0)
        return (fd * x, ff * p + q, sq, nll), None

    # Rematerialised per step as well as per block: the backward pass then stores only the
    # carry per step (not the step's ~50 scalar intermediates, each its own buffer and kernel
    # on XLA:CPU) and recomputes the fused forward step. Measured at N = 2, 10^5 steps: value
    # and gradient of the tracking loss (whitened rows) 4.2 us/step against 11 without it.
    step = jax.checkpoint(step)

    @jax.checkpoint
    def block(carry, inp):
        return jax.lax.scan(step, carry, inp)[0], None

    shape = (-1, chunk)
    inputs = (z.reshape(*shape, n), truth.reshape(shape), weight.reshape(shape))
    if rest is not None:
        inputs = (*inputs, rest.reshape(shape))
    zero = jnp.zeros((), z.dtype)
    (_, _, sq, nll), _ = jax.lax.scan(block, (model.x0, model.P0, zero, zero), inputs)
    return sq, nll


def _prepare(model, z, omega_true, burn_in, *, needs_truth: bool, what: str, at_rest=None):
    """The log, truth, weights and zero-rate flags (None without `at_rest`) padded to a
    multiple of the checkpoint chunk (about sqrt(T)), with the chunk, the number of scored
    samples and T."""
    zc, _ = _check_inputs(model, z, None)
    t_len = zc.shape[0]
    at_rest = check_at_rest(at_rest, t_len)
    if omega_true is not None or needs_truth:
        if omega_true is None:
            raise ValueError(f"loss={what!r} needs `omega_true`, the rate table's true rate")
        truth = jnp.asarray(omega_true, jnp.float64)
        if truth.shape != (t_len,) or not bool(jnp.all(jnp.isfinite(truth))):
            raise ValueError(f"`omega_true` must be {t_len} finite values, one per sample")
    else:
        truth = jnp.zeros(t_len)
    what = f"a number of samples in [0, {t_len})"
    if whole(burn_in, "burn_in", 0, what) >= t_len:
        raise ValueError(f"`burn_in` must be {what}, got {burn_in!r}")
    chunk = max(int(math.ceil(math.sqrt(t_len))), 1)
    pad = (-t_len) % chunk
    # a tiny weight keeps the burn-in samples in the updates (mask is weight > 0)
    weight = jnp.where(jnp.arange(t_len) >= burn_in, 1.0, 1e-300)
    zp = jnp.concatenate([zc, jnp.zeros((pad, zc.shape[1]))])
    tp = jnp.concatenate([truth, jnp.zeros(pad)])
    wp = jnp.concatenate([weight, jnp.zeros(pad)])
    rp = None if at_rest is None else jnp.concatenate([at_rest, jnp.zeros(pad, bool)])
    return zp, tp, wp, rp, chunk, float(t_len - burn_in), t_len


def filter_losses(model: GyroArrayModel, z, omega_true=None, *, burn_in: int = 0,
                  at_rest=None) -> dict:
    """The two losses `tune_filter` minimises, for one model: `{"tracking": MSE of the fused
    rate against `omega_true` after `burn_in` samples [u^2] (NaN without a truth), "nll": the
    innovation negative log-likelihood per sample (sum of ln s + e^2 / s over the rows, s in
    u^2: -2 ln L / T up to a constant)}`, with the filter's zero-rate update where `at_rest`
    (as in `kalman_filter`). For exploring loss landscapes."""
    zp, tp, wp, rp, chunk, n_scored, t_len = _prepare(
        model, z, omega_true, burn_in, needs_truth=False, what="tracking", at_rest=at_rest)
    structured = _structured(model)
    sq, nll = _loss_parts_jit(model, zp, tp, wp, chunk, structured, rp)
    return {"tracking": float(sq) / n_scored if omega_true is not None else float("nan"),
            "nll": float(nll) / t_len}


_loss_parts_jit = eqx.filter_jit(_loss_parts)


def tune_filter(model: GyroArrayModel, z, omega_true=None, loss: str = "tracking", *,
                burn_in: int = 0, at_rest=None, combined_weight: float = 1.0,
                max_steps: int = 200, rtol: float = 1e-7, atol: float = 1e-9,
                verbose: bool = False) -> TuneResult:
    """Refine `model`'s N_i, K_i and q_omega by BFGS (optimistix) through the Kalman filter
    (Gauss-Markov bias states, where the model has them, are held at their G and Tc).

    **Arguments:**

    - `model`: the starting model (from the Allan fit: `GyroArrayModel.from_noise`).
    - `z`: (T, N) rate-table log [u]; `omega_true`: (T,) the table's true rate [u] (needed
      for "tracking" and "combined").
    - `loss`: "tracking" (mean squared rate error after `burn_in` samples; fixes ratios only,
      so N_1 is held), "nll" (innovation negative log-likelihood per sample; no truth needed,
      fixes the scale), or "combined" (nll + `combined_weight` x tracking / its start value).
    - `at_rest`: optional (T,) booleans where the table is known to be at rest: the filter
      takes its zero-rate update there (as `kalman_filter`), in the loss as in use.
    - `verbose`: print the loss as it goes (on stderr).

    BFGS minimises the loss plus a weak log-normal prior centred on the start,
    `PRIOR_WEIGHT` x sum (ln value - ln start)^2: directions the log does not constrain stay
    at their start values instead of drifting along the flat loss. `history` and the
    identifiability analysis use the loss alone.
    """
    if loss not in LOSSES:
        raise ValueError(f"`loss` must be one of {LOSSES}, got {loss!r}")
    check_model(model)
    rtol, atol = (real(v, name, "a positive tolerance", lambda v: v > 0)
                  for name, v in (("rtol", rtol), ("atol", atol)))
    combined_weight = real(combined_weight, "combined_weight", "a finite number >= 0",
                           lambda v: v >= 0)
    max_steps = whole(max_steps, "max_steps", 1, "a positive int")
    data = _prepare(model, z, omega_true, burn_in, needs_truth=loss != "nll", what=loss,
                    at_rest=at_rest)
    zp, tp, wp, rp, chunk, n_scored, t_len = data
    n = model.n_gyros
    free = np.ones(2 * n + 1, bool)
    if loss == "tracking":
        free[0] = False  # the scale: tracking error cannot fix it
    structured = _structured(model)
    history = []
    call = next(_CALLS)
    _HISTORIES[call] = (history, verbose)
    t0 = time.perf_counter()
    try:
        sol, theta, hess = _solve(model, (zp, tp, wp, rp), jnp.float64(n_scored),
                                  jnp.float64(t_len), jnp.float64(combined_weight),
                                  jnp.float64(PRIOR_WEIGHT),
                                  jnp.int64(call), loss=loss, chunk=chunk,
                                  structured=structured, free=tuple(free.tolist()),
                                  max_steps=max_steps, rtol=rtol, atol=atol)
        hess = np.asarray(hess)
    finally:
        jax.effects_barrier()  # every evaluation's callback has run (also after an error)
        del _HISTORIES[call]
    seconds = time.perf_counter() - t0
    status = "success" if sol.result == optx.RESULTS.successful else str(sol.result)
    names = _names(n)
    stderr = {k: np.nan for k in names}
    ident = {k: False for k in names}
    ev, vec = np.linalg.eigh(0.5 * (hess + hess.T))
    good = ev > 1e-6 * max(ev.max(), 1e-300)
    if loss == "nll":
        scale = 1.0 / t_len  # the loss is the NLL per sample: Fisher = T x Hessian / 2 ...
        cov = (vec[:, good] / (ev[good] / scale * 0.5)) @ vec[:, good].T
    else:
        # A curvature-based spread of the tracking loss is not a trustworthy uncertainty (the
        # rate errors are strongly correlated and the loss is far from quadratic in ln K):
        # measured, it came out 10x too small. Only identifiability is reported.
        cov = np.full((len(ev), len(ev)), np.nan)
    # a parameter is constrained when it has no weight along an unconstrained direction
    weak = np.sum(vec[:, ~good] ** 2, axis=1) if (~good).any() else np.zeros(len(ev))
    for j, i in enumerate(np.flatnonzero(free)):
        ident[names[i]] = bool(weak[j] < 1e-2)
        if ident[names[i]] and np.isfinite(cov[j, j]):
            stderr[names[i]] = float(np.sqrt(max(cov[j, j], 0.0)))
    tuned = _with_theta(model, theta)
    ratios = _ratios(model, tuned, names, stderr, ident, free, cov)
    return TuneResult(model=tuned, start=model, loss_history=jnp.asarray(history), loss=loss,
                      status=status, steps=int(sol.stats["num_steps"]), names=names,
                      identifiable=ident, stderr_log=stderr, ratios=ratios, seconds=seconds)


# The loss at every evaluation reaches Python through a debug callback: the compiled solve
# passes its call's number, and the callback appends to that call's history. `_solve` is
# compiled once per problem shape and option set, not per `tune_filter` call (a closure per
# call recompiled the solver and the Hessian each time: 9 s of a 10 s tuning on 400 samples).
_HISTORIES = {}
_CALLS = itertools.count()


def _record(call, value):
    entry = _HISTORIES.get(int(call))
    if entry is None:  # its call was interrupted and has returned
        return
    history, verbose = entry
    history.append(float(value))
    if verbose:
        print(f"  evaluation {len(history):4d}: loss {float(value):.8g}", file=sys.stderr,
              flush=True)


@eqx.filter_jit
def _solve(model, data, n_scored, t_len, combined_weight, prior_weight, call, *, loss, chunk,
           structured, free, max_steps, rtol, atol):
    """BFGS on the penalised loss from `model`'s values, and the Hessian at the optimum (in
    the free ln parameters) of what BFGS sees without the prior: the loss, the tracking MSE
    relative to its start value. Returns (solution, every ln parameter at the optimum,
    Hessian). The numbers that may change between calls of one shape (lengths, weights, the
    call number) are traced, not baked in."""
    zp, tp, wp, rp = data
    theta0 = jnp.log(jnp.concatenate([model.N, model.K, model.q_omega[None]]))
    free_idx = np.flatnonzero(np.asarray(free))

    def parts(phi):
        sq, nll = _loss_parts(_with_theta(model, theta0.at[free_idx].set(phi)), zp, tp, wp,
                              chunk, structured, rp)
        return sq / n_scored, nll / t_len

    # The tracking loss is optimised relative to its start value: in the log's own units it
    # can be ~1e-7 (deg/s, MEMS noise), and BFGS's first step (the raw gradient, from an
    # identity Hessian) would then be below its y tolerance and stop it at once.
    phi0 = theta0[free_idx]  # the start: the free parameters' Allan-derived values
    if loss == "nll":
        mse0 = jnp.float64(1.0)
    else:
        mse0 = parts(phi0)[0]
        mse0 = jnp.where(mse0 > 0, mse0, 1.0)

    def objective(phi, _):
        mse, nll = parts(phi)
        value = {"tracking": mse, "nll": nll,
                 "combined": nll + combined_weight * mse / mse0}[loss]
        # the loss as documented (for tracking, the MSE in u^2)
        jax.debug.callback(_record, call, value)
        return value / mse0 if loss == "tracking" else value

    def penalised(phi, args):
        return objective(phi, args) + prior_weight * jnp.sum((phi - phi0) ** 2)

    sol = optx.minimise(penalised, optx.BFGS(rtol=rtol, atol=atol), phi0,
                        max_steps=max_steps, throw=False)
    return (sol, theta0.at[free_idx].set(sol.value),
            jax.hessian(lambda p: objective(p, None))(sol.value))


def _ratios(start, tuned, names, stderr, ident, free, cov):
    """Scale-free quantities relative to N_1^2, start and tuned, with s.e. of ln(ratio)."""
    n = start.n_gyros
    a, b = _flat(start), _flat(tuned)
    pos = {i: j for j, i in enumerate(np.flatnonzero(free))}
    out = {}
    for i in range(1, 2 * n + 1):
        name = names[i]
        label = f"{name}^2 / N_1^2"
        va, vb = a[i] ** 2 / a[0] ** 2, b[i] ** 2 / b[0] ** 2
        if name == "q_omega":
            label, va, vb = "q_omega / N_1^2", a[i] / a[0] ** 2, b[i] / b[0] ** 2
        w = np.zeros(len(pos))
        if i in pos:
            w[pos[i]] = 1.0 if name == "q_omega" else 2.0
        if 0 in pos:
            w[pos[0]] -= 2.0
        se = float(np.sqrt(max(w @ cov @ w, 0.0))) if ident[name] else float("nan")
        se = se if np.isfinite(se) else float("nan")
        out[label] = {"start": float(va), "tuned": float(vb), "stderr_ln": se}
    return out
