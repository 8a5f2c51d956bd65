"""Levenberg-Marquardt solves (optimistix) for batches of (start, candidate, channel)
problems under one `vmap`, in small batches with one compiled shape, continued in further
passes where they stop at the step limit; and the same solves with a term held, for the
profile intervals and bounds.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

from .model import _N_THETA, _TERM_IDX, _Design, _penalised, _standardise, _whitened

# Tolerances of 1e-6 on the step in ln parameters and on the residuals: fits match those at
# 1e-8 to 1e-7 relative (in benchmark logs of all three scenarios, and chi^2 to 1e-5), far
# inside their statistical error, with a quarter fewer steps (median 39 against 54).
_SOLVER = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)


# Levenberg-Marquardt steps per pass, and passes. Under vmap a batch of solves runs until its
# slowest member stops, and the slowest (a term drifting to 0 along a flat direction) take
# 4-8x the median's ~40 steps: so every solve gets one pass, and only the ones still running
# continue, from where they stopped, in small batches of their own. Passes of 50 steps (not
# 100) leave twice the solves for the later passes and are still 13% faster in all.
_STEPS = 50


_PASSES = 8


# Batches of 4 solves: on XLA:CPU a batch's cost is its size times its slowest member's steps,
# and the later passes and profiles often hold a few solves (a batch of 64 was mostly
# padding). Warm fits 1.15-2x faster than in batches of 64 on 2 CPU cores; 4 beat 1, 2, 8, 16
# and 32 too (benchmarks/RESULTS.md). Tuned on CPU: an accelerator, with its fixed cost per
# call, may want larger batches.
_FLAT_BATCH = 4


def _residuals_and_jacobian(theta, mask, y, w, d: _Design):
    ys = _standardise(y)
    return (_whitened(theta, mask, ys, w, d),
            jax.jacfwd(lambda t: _whitened(t, mask, ys, w, d))(theta))


def _outcome(sol, r) -> tuple[Array, Array]:
    """(converged with finite residuals, stopped at the step limit) of one solve."""
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(r))
    # not RESULTS.max_steps_reached, which optimistix inherits from lineax (a linear solve's):
    # it never matched, so no solve was continued and every one at the limit was discarded
    return ok, sol.result == optx.RESULTS.nonlinear_max_steps_reached


# A term whose removal changes chi^2 by less than this has vanished from the fit: far below
# any decision the fit makes with chi^2 (a term's BIC penalty is ln n_tau >= 2, an interval's
# critical value z^2 >= 1).
_VANISHED = 1e-3


def _has_vanished_term(theta, hold, mask, y, w, d: _Design):
    """Whether a fitted (on, not held) term no longer matters: turning it off changes chi^2
    by less than _VANISHED. Such a solve is a smaller model's with a term drifting to 0
    along a flat direction, held only by the weak prior; Levenberg-Marquardt's damping makes
    that drift last hundreds of steps."""
    ys = _standardise(y)
    r = _whitened(theta, mask, ys, w, d)
    chi2 = jnp.sum(r * r)

    def change_without(i):
        r_i = _whitened(theta, mask.at[i].set(0.0), ys, w, d)
        return jnp.abs(jnp.sum(r_i * r_i) - chi2)

    idx = jnp.asarray(_TERM_IDX)
    free = (mask[idx] > 0.5) & (hold[idx] < 0.5)
    return jnp.any(free & (jax.vmap(change_without)(idx) < _VANISHED))


_has_vanished_terms = eqx.filter_jit(jax.vmap(_has_vanished_term,
                                              in_axes=(0, 0, 0, 0, 0, None)))


def _batches(idx):
    """`idx` (rows of index tuples) in batches of _FLAT_BATCH: (rows, padded key), the last
    batch padded by repeating its first row, so that every batch has one compiled shape."""
    for lo in range(0, len(idx), _FLAT_BATCH):
        rows = idx[lo:lo + _FLAT_BATCH]
        pad = np.concatenate([rows, np.repeat(rows[:1], _FLAT_BATCH - len(rows), 0)])
        yield rows, tuple(pad.T)


def _continue_passes(out, anchor, problem, solve, n_more, solved=True):
    """Run further passes on the problems of `out` (arrays whose leading axes index them,
    last iterate first, the step-limit flag last) that stopped at the step limit, in
    batches of _FLAT_BATCH. `problem(key)` gives the per-problem arguments after (start,
    anchor), (hold, mask, y, w, d), for `key`, a tuple of index arrays (one per leading
    axis); `solve` is the vmapped pass. A problem with a vanished term is not continued: it
    stays unconverged with the last pass's values (in the fit, the smaller model without that
    term stands for it; a profile point keeps that pass's chi^2). `solved=False`: `out`
    holds the starts, every one still to be solved, and none is checked before its first
    pass."""
    more = out[-1]
    for k in range(n_more):
        if solved or k:
            for rows, key in _batches(np.argwhere(more)):
                stop = np.asarray(_has_vanished_terms(jnp.asarray(out[0][key]), *problem(key)))
                more[tuple(rows.T)] &= ~stop[:len(rows)]
        todo = np.argwhere(more)
        if todo.size == 0:
            break
        for rows, key in _batches(todo):
            res = solve(jnp.asarray(out[0][key]), jnp.asarray(anchor[key]), *problem(key))
            for a, v in zip(out, res):
                a[tuple(rows.T)] = np.asarray(v)[:len(rows)]
        more = out[-1]
    return out


_residuals_and_jacobians = eqx.filter_jit(jax.vmap(_residuals_and_jacobian,
                                                   in_axes=(0, 0, 0, 0, None)))


def _solve_flat(start, anchor, hold, mask, y, w, d):
    """One pass for a batch of problems: the held-term pass (with nothing held: one compiled
    solver for the fit and every profile), then the residuals and Jacobian."""
    theta, chi2, ok, more = _profile(start, anchor, hold, mask, y, w, d)
    r, jac = _residuals_and_jacobians(theta, mask, y, w, d)
    return theta, chi2, r, jac, ok, more


def _solve_all(theta0, masks, y, w, d):
    """Every channel (y, w) x every problem (theta0 row, mask) from theta0, to convergence or
    _PASSES passes, in batches of _FLAT_BATCH that mix channels: one compiled solver shape
    for any number of channels (a (channels x problems) vmap compiled anew, 6-15 s, for
    every channel count). (theta, chi2, r, jac, ok) as numpy arrays, channels first."""
    anchor = np.asarray(theta0)
    n_ch, n_prob = anchor.shape[:2]
    n_pad = y.shape[-1]
    out = [anchor.copy(), np.full((n_ch, n_prob), np.inf), np.zeros((n_ch, n_prob, n_pad)),
           np.zeros((n_ch, n_prob, n_pad, _N_THETA)), np.zeros((n_ch, n_prob), bool),
           np.ones((n_ch, n_prob), bool)]
    masks_np = np.asarray(masks)
    # a problem identical to an earlier one of its channel (a fit with few candidates repeats
    # its nested start in every extra start slot) is solved once and copied
    rows = np.concatenate([anchor, np.broadcast_to(masks_np, anchor.shape)], axis=-1)
    first = np.empty((n_ch, n_prob), int)
    for c in range(n_ch):
        _, idx, inv = np.unique(rows[c], axis=0, return_index=True, return_inverse=True)
        first[c] = idx[inv.ravel()]
    out[-1] = first == np.arange(n_prob)

    def problem(key):
        c, j = key
        return jnp.zeros((len(j), _N_THETA)), jnp.asarray(masks_np[j]), y[c], w[c], d

    out = _continue_passes(out, anchor, problem, _solve_flat, _PASSES, solved=False)
    return [a[np.arange(n_ch)[:, None], first] for a in out[:5]]


def _holding_pass(start, anchor, hold, mask, y, w, d):
    """One pass of the fit with the coordinates where `hold` is 1 held at anchor's values:
    (last iterate, chi^2, converged, stopped at the step limit)."""
    ys = _standardise(y)  # outside the solver's loop

    def res(t, args):
        return _penalised(jnp.where(hold > 0.5, anchor, t), (mask, anchor, ys, w, d))

    sol = optx.least_squares(res, _SOLVER, start, max_steps=_STEPS, throw=False)
    r = _whitened(jnp.where(hold > 0.5, anchor, sol.value), mask, ys, w, d)
    return sol.value, jnp.sum(r * r), *_outcome(sol, r)


def _fit_holding(theta0, hold, mask, y, w, d):
    """chi^2 of the best fit with the coordinates where `hold` is 1 held at theta0's values:
    one problem, all passes, unbatched (the reference the tests check profiles against;
    the fit's profiles go through `_profile_batch`)."""
    start = theta0
    for _ in range(_PASSES):
        start, chi2, _, more = _holding_pass(start, theta0, hold, mask, y, w, d)
        if not bool(more):
            break
    return chi2


# every problem its own weights: one compiled solver for the profiles and for the fit's
# continued passes (which mix channels)
_profile = eqx.filter_jit(jax.vmap(_holding_pass, in_axes=(0, 0, 0, 0, 0, 0, None)))


def _profile_batch(thetas, holds, masks, y, w, d) -> np.ndarray:
    """What `_fit_holding` gives, for a list of problems, in batches of _FLAT_BATCH (as the
    fit's passes: `_continue_passes`), so that every profile of a fit shares the fit's one
    compiled solver shape. All share one channel's `y` and `w` (the solver takes them per
    problem, as the fit's continued passes mix channels)."""
    thetas, holds, masks = (np.asarray(a, dtype=float) for a in (thetas, holds, masks))
    n = len(thetas)
    out = [thetas.copy(), np.full(n, np.inf), np.zeros(n, bool), np.ones(n, bool)]

    def problem(key):
        (i,) = key
        return (jnp.asarray(holds[i]), jnp.asarray(masks[i]),
                jnp.broadcast_to(y, (len(i), *y.shape)), jnp.broadcast_to(w, (len(i), *w.shape)),
                d)

    return _continue_passes(out, thetas, problem, _profile, _PASSES, solved=False)[1]
