"""`tune_filter`: BFGS on the training blocks, the noise, the candidates and the choice on
the held-out blocks (the package docstring says why)."""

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
    check_model,
)

from ._loss import LOSSES, _cut_blocks, _prepare, _Problem, _structured, _sums_jit
from ._noise import IDENTIFIED_SE_LN, _long_run_cov, _noise, _sim_values, _simulated, _with_logs
from ._result import TuneResult, _bootstrap_summary, _names, _ratios

# A weak log-normal prior centred on the start values [per ln-unit^2 of the loss BFGS sees,
# the tracking MSE over its start value or the NLL per sample]: where the data leave the loss
# flatter than this (a direction they do not constrain), a parameter stays at its start, the
# Allan-derived value, instead of wandering to an arbitrary one (measured with the zero-rate
# update on 100 s logs: q_omega x 9e5 and K_2 x 1e-6, for a loss 1e-4 lower), and BFGS
# converges. Identifiability is judged on the loss without it.
PRIOR_WEIGHT = 1e-6


def tune_filter(model: GyroArrayModel, z, omega_true=None, loss: str = "tracking", *,
                burn_in: int = 0, at_rest=None, combined_weight: float = 1.0,
                block_seconds: float = 30.0, validation_every: int = 3, noise_logs: int = 8,
                bootstrap: int = 0, seed: int = 0, max_steps: int = 200, rtol: float = 1e-7,
                atol: float = 1e-9, verbose: bool = False) -> TuneResult:
    """Refine `model`'s N_i, K_i and q_omega by BFGS (optimistix) through the Kalman filter
    (Gauss-Markov bias states, where the model has them, are held at their G and Tc), with
    held-out blocks that decide what it keeps, and the parameters the log does not identify held
    at their start.

    **Arguments:**

    - `model`: the starting model (from the Allan fit: `GyroArrayModel.from_noise`).
    - `z`: (T, N) rate-table log [u], or several logs (a list of (T_i, N) arrays, or an
      (L, T, N) array): their losses are summed, sample by sample. `omega_true`: (T,) the
      table's true rate [u] (a list or an (L, T) array for several logs; needed for
      "tracking" and "combined").
    - `loss`: "tracking" (mean squared rate error after `burn_in` samples; fixes ratios only,
      so N_1 is held), "nll" (innovation negative log-likelihood per sample; no truth needed,
      fixes the scale), or "combined" (nll + `combined_weight` x tracking / its start value).
    - `at_rest`: optional (T,) booleans where the table is known to be at rest: the filter
      takes its zero-rate update there (as `kalman_filter`), in the loss as in use.
    - `block_seconds`: the length of the time blocks [s] (shorter where a log would give
      fewer than 12 blocks); `validation_every`: every that-many-th block of each log is
      held out of the training loss and scores the candidates (0: no validation).
    - `noise_logs`: logs simulated from the tuned model (with the log's true rate, rest and
      length) on which the loss's noise is measured, for the standard errors and the
      validation's (0: the blocks' alone; the module docstring says why they are not enough).
    - `bootstrap`: that many refits, each on a log simulated from the tuned model (a
      parametric bootstrap), for intervals and as a check of the identifiability (0: none).
      `seed` seeds the simulations.
    - `verbose`: print the loss as it goes (on stderr).

    The steps (the package docstring, `fitting._tune`, says why): BFGS on the training blocks
    with a weak prior; each parameter's standard error against the loss's noise (sandwich, over
    the blocks and over the simulated logs); where a parameter is not identified, a refit with
    it held at its start; and the candidate chosen on the held-out blocks, the start among
    them: the most conservative one whose validation loss is within one standard error of the
    best.

    **Returns:** a `TuneResult`.
    """
    if loss not in LOSSES:
        raise ValueError(f"`loss` must be one of {LOSSES}, got {loss!r}")
    check_model(model)
    rtol, atol = (real(v, name, "a positive tolerance", lambda v: v > 0)
                  for name, v in (("rtol", rtol), ("atol", atol)))
    combined_weight = real(combined_weight, "combined_weight", "a finite number >= 0",
                           lambda v: v >= 0)
    block_seconds = real(block_seconds, "block_seconds", "a positive duration [s]",
                         lambda v: v > 0)
    validation_every = whole(validation_every, "validation_every", 0,
                             "0 (no validation) or an int >= 2")
    if validation_every == 1:
        raise ValueError("`validation_every` must be 0 (no validation) or an int >= 2 (1 "
                         "would hold out every block)")
    noise_logs = whole(noise_logs, "noise_logs", 0, "0 or a number of logs >= 2")
    if noise_logs == 1:
        raise ValueError("`noise_logs` must be 0 or a number of logs >= 2 (a spread needs two)")
    bootstrap = whole(bootstrap, "bootstrap", 0, "0 or a number of refits >= 2")
    if bootstrap == 1:
        raise ValueError("`bootstrap` must be 0 or a number of refits >= 2")
    max_steps = whole(max_steps, "max_steps", 1, "a positive int")
    seed = whole(seed, "seed", 0, "an int >= 0 (the simulations' seed)")
    logs = _prepare(model, z, omega_true, burn_in, needs_truth=loss != "nll", what=loss,
                    at_rest=at_rest)
    n_scored = sum(t - burn_in for t in logs.lengths)
    length = max(min(int(round(block_seconds * model.fs)), n_scored // MIN_BLOCKS), 1)
    blocks = _cut_blocks(logs, burn_in, length, validation_every)
    train = ~blocks.validation
    if validation_every and (train.sum() < 2 or blocks.validation.sum() < 2):
        raise ValueError(f"the log is too short for validation every {validation_every} "
                         f"blocks: {blocks.n} block(s) of {length} samples; pass a smaller "
                         "`validation_every`, or 0 (gyrojax tune: --validation-every)")
    n = model.n_gyros
    free = np.ones(2 * n + 1, bool)
    if loss == "tracking":
        free[0] = False  # the scale: tracking error cannot fix it
    names = _names(n)
    free_names = [nm for nm, f in zip(names, free) if f]
    problem = _Problem(model, logs, blocks, jnp.float64(1.0), jnp.float64(combined_weight),
                       loss, _structured(model), tuple(free.tolist()))
    w_train = jnp.asarray(train, jnp.float64)
    w_val = jnp.asarray(blocks.validation, jnp.float64)
    phi0 = problem.phi0()
    if loss != "nll":
        # the tracking loss is optimised relative to its start value: in the log's own units
        # it can be ~1e-7 (deg/s, MEMS noise), and BFGS's first step (the raw gradient, from
        # an identity Hessian) would then be below its y tolerance and stop it at once
        sq, _ = _sums_jit(problem, phi0)
        mse0 = float(jnp.sum(w_train * sq) / jnp.sum(w_train * blocks.sq_count))
        problem = eqx.tree_at(lambda p: p.scale, problem, jnp.float64(mse0 if mse0 > 0 else 1))
    history = []
    call = next(_CALLS)
    _HISTORIES[call] = (history, verbose)
    options = dict(max_steps=max_steps, rtol=rtol, atol=atol)
    t0 = time.perf_counter()
    steps = 0

    def say(text):
        if verbose:
            print(f"  [{time.perf_counter() - t0:.1f} s] {text}", file=sys.stderr, flush=True)

    try:
        weak_prior = jnp.full(len(phi0), PRIOR_WEIGHT)
        sol = _solve(problem, phi0, weak_prior, w_train, w_val, jnp.int64(call), **options)
        steps += int(sol.stats["num_steps"])
        phi_hat = sol.value
        tuned_hat = problem.model_at(phi_hat)
        say(f"optimum of the training loss after {steps} BFGS steps; its noise over the "
            f"blocks and on {noise_logs} simulated logs")
        boot = None
        if bootstrap:
            say(f"parametric bootstrap: {bootstrap} refits")
            boot = _bootstrap(problem, tuned_hat, phi0, weak_prior, w_train, bootstrap, seed,
                              options)

        def noise_at(phi):
            """The covariances and standard errors at `phi`; the bootstrap's verdict, where
            one ran, stands at every point."""
            covs, se = _noise(problem, problem.model_at(phi), phi, w_train, noise_logs, seed)
            return covs, se if boot is None else np.maximum(se, boot["se"])

        covs, se = noise_at(phi_hat)
        # The parameters not identified are held at their start one at a time, the least
        # identified first, and the noise measured again at each refit: an optimum that moved
        # one far (K run off) simulates a noisier world than the log's, which would leave
        # nothing identified.
        held = np.zeros(len(phi0), bool)
        phi, fit_result = phi_hat, sol.result
        while (weak := ~held & ~(se < IDENTIFIED_SE_LN)).any():
            worst = int(np.argmax(np.where(weak, np.nan_to_num(se, nan=1e300, posinf=1e300),
                                           -1.0)))
            held[worst] = True
            say(f"{free_names[worst]} not identified (s.e. of ln {se[worst]:.3g}): held at its "
                "start, the rest refitted")
            prior = jnp.where(jnp.asarray(held), HOLD_WEIGHT, PRIOR_WEIGHT)
            s = _solve(problem, jnp.where(jnp.asarray(held), phi0, phi), prior, w_train, w_val,
                       jnp.int64(call), **options)
            steps += int(s.stats["num_steps"])
            phi, fit_result = s.value, s.result
            held_se = se[held]
            covs, se = noise_at(phi)
            se[held] = held_se  # a held parameter keeps the s.e. that held it
        ident = ~held
        # the candidates, the most conservative first: the start; the refit with the
        # parameters not identified held; and the optimum of the training loss, which moves
        # them as well, scored but not eligible then (why: the package docstring)
        candidates = [("start", np.inf, phi0, True, sol.result)]
        if held.any():
            candidates.append(("not identified held at the start", HOLD_WEIGHT, phi, True,
                               fit_result))
        candidates.append(("tuned (weak prior only)", PRIOR_WEIGHT, phi_hat,
                           not held.any(), sol.result))
        if validation_every:
            say(f"{len(candidates)} candidates scored on the held-out blocks")
        table, chosen = _choose(problem, candidates, w_train, w_val, tuned_hat, noise_logs,
                                seed, validated=bool(validation_every))
        say(f"chosen: {table[chosen]['name']}")
    finally:
        jax.effects_barrier()  # every evaluation's callback has run (also after an error)
        del _HISTORIES[call]
    seconds = time.perf_counter() - t0
    # the chosen candidate's solve (the start's: the free optimum's, which judged it)
    result = candidates[chosen][4]
    status = "success" if result == optx.RESULTS.successful else str(result)
    theta = problem.theta(candidates[chosen][2])
    tuned = problem.model_at(candidates[chosen][2])
    stderr = {k: np.nan for k in names}
    identifiable = {k: False for k in names}
    intervals = {}
    for j, name in enumerate(free_names):
        identifiable[name] = bool(ident[j])
        stderr[name] = float(se[j]) if np.isfinite(se[j]) else float("inf")
        centre = float(theta[names.index(name)])
        half = min(1.96 * se[j], 700.0)  # beyond, a bound of 0 or inf
        intervals[name] = (float(np.exp(centre - half)) if half < 700 else 0.0,
                           float(np.exp(centre + half)) if half < 700 else float("inf"))
    ratios = _ratios(model, tuned, names, identifiable, free, covs)
    hist = np.asarray(history, float).reshape(-1, 2)
    return TuneResult(
        model=tuned, start=model, loss_history=jnp.asarray(hist[:, 0]),
        validation_history=jnp.asarray(hist[:, 1]), loss=loss, status=status, steps=steps,
        names=names, identifiable=identifiable, stderr_log=stderr, ratios=ratios,
        seconds=seconds, intervals=intervals, validation=table, chosen=table[chosen]["name"],
        bootstrap=None if boot is None else _bootstrap_summary(boot, free_names),
        blocks={"n": blocks.n, "samples": length, "seconds": length / model.fs,
                "every": validation_every,
                "validation": int(blocks.validation.sum()), "logs": len(logs.lengths)})


MIN_BLOCKS = 12  # blocks per tuning at least (shorter blocks on short logs)


# The prior weight [per ln-unit^2 of the optimised loss: the tracking MSE over its start
# value, or the NLL per sample] that holds a parameter the log does not identify at its
# start: 1e8 times PRIOR_WEIGHT, far above the loss's curvature along such a direction
# (measured 1e-7 to 0.1).
HOLD_WEIGHT = 1e2


# The loss at every evaluation reaches Python through a debug callback: the compiled solve
# passes its call's number, and the callback appends to that call's history. `_solve` is
# compiled once per problem shape and option set, not per `tune_filter` call (a closure per
# call recompiled the solver and the Hessian each time: 9 s of a 10 s tuning on 400 samples).
_HISTORIES = {}


_CALLS = itertools.count()


def _record(call, train, val):
    entry = _HISTORIES.get(int(call))
    if entry is None:  # its call was interrupted and has returned
        return
    history, verbose = entry
    history += [float(train), float(val)]
    if verbose:
        print(f"  evaluation {len(history) // 2:4d}: loss {float(train):.8g}, held-out "
              f"{float(val):.8g}", file=sys.stderr, flush=True)


def _minimise(problem: _Problem, phi_init, prior, w, w_val, call, *, max_steps, rtol, atol):
    """BFGS on the loss over the blocks `w` plus `sum(prior * (phi - phi0)^2)`, from
    `phi_init`; with a call number, every evaluation's training and held-out loss is
    recorded."""
    phi0 = problem.phi0()

    def penalised(phi, _):
        sums = problem.sums(phi)
        value = problem.value(sums, w)
        if call is not None:
            jax.debug.callback(_record, call, value, problem.value(sums, w_val))
        return problem.optimised(value) + jnp.sum(prior * (phi - phi0) ** 2)

    return optx.minimise(penalised, optx.BFGS(rtol=rtol, atol=atol), phi_init,
                         max_steps=max_steps, throw=False)


_solve = eqx.filter_jit(_minimise)


def _choose(problem, candidates, w_train, w_val, tuned, noise_logs: int, seed: int,
            validated: bool):
    """Score each candidate (name, prior weight, phi, eligible, solver result) on the
    held-out blocks; among the eligible ones choose the first (the most conservative) whose
    validation loss exceeds the best eligible one's by at most one standard error of the
    difference: the larger of its spreads over the held-out blocks (long-run) and over logs
    simulated from the tuned model. Without validation, the last eligible one."""
    blocks = problem.blocks
    rows, parts = [], []
    for name, lam, phi, eligible, _ in candidates:
        sums = _sums_jit(problem, phi)
        rows.append({"name": name, "prior_weight": float(lam), "eligible": bool(eligible),
                     "train_loss": float(problem.value(sums, w_train)),
                     "validation_loss": (float(problem.value(sums, w_val)) if validated
                                         else float("nan"))})
        parts.append(np.asarray(problem.parts(sums, w_val))[blocks.validation])
    ok = [i for i, c in enumerate(candidates) if c[3]]
    if not validated:
        for row in rows:
            row.update(validation_se=float("nan"), within_noise=False, chosen=False)
        rows[ok[-1]]["chosen"] = True
        return rows, ok[-1]
    best = min(ok, key=lambda i: rows[i]["validation_loss"])
    unit = float(problem.optimised(1.0))  # the parts are in the optimised loss's unit
    log_of = blocks.log_of[blocks.validation]
    phis = jnp.stack([c[2] for c in candidates])
    sims = np.array([np.asarray(_sim_values(problem, zs, phis, w_val))
                     for zs in _simulated(tuned, problem.logs, problem.loss, seed, noise_logs)])
    for i, (row, p) in enumerate(zip(rows, parts)):
        var = float(_long_run_cov((p - parts[best])[:, None], log_of)[0, 0])
        if len(sims) > 1:
            var = max(var, float(np.var(sims[:, i] - sims[:, best], ddof=1)))
        row["validation_se"] = math.sqrt(max(var, 0.0)) / unit
        row["within_noise"] = bool(row["validation_loss"] - rows[best]["validation_loss"]
                                   <= row["validation_se"])
    chosen = next(i for i in ok if rows[i]["within_noise"])
    for i, row in enumerate(rows):
        row["chosen"] = i == chosen
    return rows, chosen


def _bootstrap(problem, tuned, phi0, prior, w_train, replicates: int, seed: int, options):
    """Refits from the start, as the tuning itself, each on a set of logs simulated from the
    tuned model (draws of their own, not the noise's), four at a time side by side
    (vmapped). Returns the converged refits' ln parameters, their standard deviation and
    which converged."""
    phis, ok = [], []
    batch = []
    draws = _simulated(tuned, problem.logs, problem.loss, seed, replicates, stream=1)
    for k, zs in enumerate(draws):
        batch.append(zs)
        if len(batch) == 4 or k == replicates - 1:
            sols = _bootstrap_solve(problem, jnp.stack(batch), phi0, prior, w_train,
                                    **options)
            phis.append(np.asarray(sols.value))
            ok.append(np.asarray(sols.result == optx.RESULTS.successful))
            batch = []
    phis, ok = np.concatenate(phis), np.concatenate(ok)
    if ok.sum() < 2:  # no spread to measure: nothing is confirmed
        return {"phi": phis, "se": np.full(phis.shape[1], np.inf), "converged": ok}
    return {"phi": phis[ok], "se": np.std(phis[ok], axis=0, ddof=1), "converged": ok}


@eqx.filter_jit
def _bootstrap_solve(problem, zs, phi_init, prior, w_train, *, max_steps, rtol, atol):
    return jax.vmap(lambda z: _minimise(_with_logs(problem, z), phi_init, prior, w_train,
                                        w_train, None, max_steps=max_steps, rtol=rtol,
                                        atol=atol))(zs)
